//! The simulated hybrid rig: a smooth, non-polynomial distortion field
//! (transmitter dipoles, a metal plate's image, an induced dipole, solved
//! for position and orientation like a DC tracker), optical and EM noise per
//! Table 1 of the paper, latency, rates, jitter, drift, drop-outs, errors in
//! the fixed transforms, a free-hand hand model and the sweep patterns A-E.
//! Seeded and reproducible. Writes the same recordings as real devices.

use crate::core::coverage::TargetVolume;
use crate::core::hybrid::Setup;
use crate::core::pose::Pose;
use crate::core::sample::{Recording, Sample};

/// The paper's sweep patterns (Fig. 8): A one straight line ... E dense.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, clap::ValueEnum)]
pub enum Pattern {
    A,
    B,
    C,
    D,
    E,
}

/// Kind of dedicated latency recording.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LatencyKind {
    /// Fast varied motion with the metal removed (no distortion).
    MetalFree,
    /// Quick back-and-forth strokes inside the distorted volume.
    InPlace,
}

/// Everything about the simulated rig; `Default` is the paper's set-up.
#[derive(Debug, Clone, PartialEq)]
pub struct SimOptions {
    pub seed: u64,
    /// EM latency relative to optical (s); 0.028 by default.
    pub latency_s: f64,
    /// EM clock drift (ppm), per `ClockCorrection`'s convention; 0 by default.
    pub drift_ppm: f64,
    pub em_rate_hz: f64,
    pub optical_rate_hz: f64,
    /// The target volume in the transmitter frame.
    pub volume: TargetVolume,
}

/// The simulator's truth grid: what the EM tracker reports at each static
/// node (averaged like a careful static measurement) and the true pose.
#[derive(Debug, Clone, PartialEq)]
pub struct TruthGrid {
    pub measured: Vec<Pose>,
    pub truth: Vec<Pose>,
}

/// A simulated hybrid rig (field, metal, trackers, fixed transforms).
pub struct Rig {
    _private: (),
}

impl Rig {
    pub fn new(_options: &SimOptions) -> Self {
        todo!("devices::sim::Rig::new")
    }
    /// The fixed transforms as the user calibrated them (with small errors).
    pub fn nominal_setup(&self) -> Setup {
        todo!()
    }
    /// One free-hand calibration sweep; `t_host_s` starts at `t0_s`.
    pub fn sweep(&self, _pattern: Pattern, _speed_mm_s: f64, _seed: u64, _t0_s: f64) -> Recording {
        todo!()
    }
    /// A dedicated latency recording.
    pub fn latency_recording(&self, _kind: LatencyKind, _seed: u64, _t0_s: f64) -> Recording {
        todo!()
    }
    /// Static grid for evaluation.
    pub fn truth_grid(&self, _spacing_mm: f64) -> TruthGrid {
        todo!()
    }
    /// Endless time-ordered samples of an operator sweeping with `pattern`
    /// (repeating), for live simulated devices; `t_host_s` starts at `t0_s`.
    pub fn live(
        &self,
        _pattern: Pattern,
        _speed_mm_s: f64,
        _seed: u64,
        _t0_s: f64,
    ) -> Box<dyn Iterator<Item = Sample> + Send> {
        todo!()
    }
}
