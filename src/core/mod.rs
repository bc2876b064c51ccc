//! Pure numerics and data types of the calibration: poses, samples, the
//! hybrid pairs, latency estimation, polynomial distortion models, cross
//! validation and coverage. No I/O, no threads, no GUI.

pub mod basis;
pub mod calibration;
pub mod clock;
pub mod coverage;
pub mod hybrid;
pub mod model;
pub mod pose;
pub mod robust;
pub mod sample;
pub mod selection;
pub mod spline;
pub mod temporal;
