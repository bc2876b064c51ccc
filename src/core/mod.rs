//! Pure numerics and data types of the calibration: poses, samples, the
//! hybrid pairs, the clock mapping and latency estimation, polynomial
//! distortion models, cross validation and coverage. No I/O, no GUI, and
//! no thread outlives a call: the only threads are scoped ones, joined
//! before the call returns (the latency search's two, `temporal::search`;
//! the inverse field's nodes, `inverse_field`).

pub mod alarm;
pub mod basis;
pub mod calibration;
pub mod clock;
pub mod coverage;
pub mod displacement;
pub mod distortion;
pub mod handeye;
pub mod hybrid;
pub mod inverse_field;
pub mod live_pairs;
pub mod model;
pub mod pose;
pub mod robust;
pub mod sample;
pub mod selection;
pub mod spline;
pub mod temporal;
pub mod variance;
