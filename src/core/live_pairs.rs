//! Hybrid pairs of a live stream, as the fit builds them
//! ([`crate::core::hybrid::build_pairs`]): each valid magnetic sample
//! waits until the optical samples that bracket its instant on the optical
//! clock (its stamp mapped through the latency and drift) have arrived, and
//! is then paired with the optical truth of the receiver interpolated there.
//! Samples without a usable bracket (the rod occluded, a gap wider than
//! `max_bracket_s`) give no pair. Used by the wizard's verify step and by
//! `serve`'s stale-calibration alarm.

use crate::core::clock::ClockCorrection;
use crate::core::hybrid::{OpticalStreams, Pair, Setup};
use crate::core::sample::{Device, Recording, Sample, Tool};
use std::collections::VecDeque;

/// Optical history kept for interpolation (s of sample time).
pub const OPTICAL_HISTORY_S: f64 = 2.0;
/// Magnetic samples held back at most while no optical data arrive; older
/// ones are dropped.
pub const MAX_PENDING: usize = 1000;

/// The pairing state of a live stream.
#[derive(Debug, Clone, Default)]
pub struct LivePairing {
    window: Recording,
    pending: VecDeque<Sample>,
}

impl LivePairing {
    /// Feed samples of both devices (any order within a batch); returns the
    /// pairs that became complete, in magnetic time order. `max_bracket_s`
    /// as [`crate::core::hybrid::HybridOptions::max_bracket_s`].
    pub fn push(
        &mut self,
        samples: &[Sample],
        setup: &Setup,
        clock: &ClockCorrection,
        max_bracket_s: f64,
    ) -> Vec<Pair> {
        for s in samples {
            match s.device {
                Device::Optical => self.window.samples.push(s.clone()),
                Device::Magnetic if s.valid && s.tool == Tool::Receiver => self.pending.push_back(s.clone()),
                Device::Magnetic => {}
            }
        }
        let latest_optical = self
            .window
            .samples
            .iter()
            .filter(|s| s.tool == Tool::Stylus)
            .map(|s| s.t_host_s)
            .fold(f64::NEG_INFINITY, f64::max);
        self.window
            .samples
            .retain(|s| latest_optical - s.t_host_s <= OPTICAL_HISTORY_S);
        while self.pending.len() > MAX_PENDING {
            self.pending.pop_front();
        }
        let mut out = Vec::new();
        let Ok(optical) = OpticalStreams::from_recording(&self.window) else {
            return out;
        };
        while let Some(m) = self.pending.front() {
            let t_o = clock.magnetic_to_optical_s(m.t_host_s);
            if t_o > latest_optical {
                break; // wait for the optical data that brackets it
            }
            let Some(m) = self.pending.pop_front() else { break };
            if let Some((truth, _)) = optical.truth_at(setup, t_o, max_bracket_s) {
                out.push(Pair {
                    t_s: m.t_host_s,
                    measured: m.tool_in_device,
                    truth,
                    // (indices into a sliding window: not comparable between calls)
                    optical_frame: f64::NAN,
                });
            }
        }
        out
    }
}
