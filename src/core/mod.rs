//! Pure numerics and data types of the calibration: poses, samples, the
//! hybrid pairs, the clock mapping and latency estimation, polynomial
//! distortion models, cross validation and coverage. No I/O, no GUI, and
//! no thread outlives a call: the only threads are the latency search's
//! two scoped ones (`temporal::search`), joined before it returns.

pub mod alarm;
pub mod basis;
pub mod calibration;
pub mod clock;
pub mod coverage;
pub mod displacement;
pub mod distortion;
pub mod handeye;
pub mod hybrid;
pub mod live_pairs;
pub mod model;
pub mod pose;
pub mod robust;
pub mod sample;
pub mod selection;
pub mod spline;
pub mod temporal;
