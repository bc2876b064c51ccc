//! Calibration pairs in the transmitter frame (`docs/METHOD.md` section 1,
//! "Frames and calibration pairs"): for every valid magnetic sample, the
//! optical truth of the same receiver at the same instant,
//! `receiver_in_transmitter_true = (generator_marker_in_camera * transmitter_in_generator_marker)^-1
//!     * stylus_marker_in_camera * receiver_in_stylus_marker`,
//! with the optical poses interpolated at the magnetic time mapped onto the
//! optical clock. Samples whose optical neighbours are missing or too far
//! apart in time are dropped, never interpolated across.

use crate::core::clock::ClockCorrection;
use crate::core::pose::Pose;
use crate::core::sample::{Recording, Stream, Tool};

/// The two fixed transforms of the rig, calibrated beforehand.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Setup {
    /// `T_om_mt`: the EM transmitter frame in the generator's optical marker frame.
    pub transmitter_in_generator_marker: Pose,
    /// `T_om'_mr`: the EM receiver frame in the rod's optical marker frame.
    pub receiver_in_stylus_marker: Pose,
}

/// How well the two fixed transforms are known: standard errors (1 sigma,
/// 3-D totals: translation in mm, rotation angle in degrees), as the rig
/// step reports them ([`crate::core::handeye::RigReport`]).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SetupUncertainty {
    pub transmitter_sigma_mm: f64,
    pub transmitter_sigma_deg: f64,
    pub receiver_sigma_mm: f64,
    pub receiver_sigma_deg: f64,
}

impl SetupUncertainty {
    /// Largest standard error accepted (mm or deg): beyond, the set-up is
    /// not calibrated but guessed.
    pub const MAX_SIGMA: f64 = 100.0;

    /// Every sigma finite, >= 0 and at most [`Self::MAX_SIGMA`].
    pub fn is_valid(&self) -> bool {
        [
            self.transmitter_sigma_mm,
            self.transmitter_sigma_deg,
            self.receiver_sigma_mm,
            self.receiver_sigma_deg,
        ]
        .iter()
        .all(|v| v.is_finite() && (0.0..=Self::MAX_SIGMA).contains(v))
    }

    /// RMS position error these errors put into the optical truth of a
    /// receiver at `p_mm` (transmitter frame), the same for every pair
    /// there, so no held-out point can show it: the transmitter's
    /// translation, its rotation about the transmitter's origin (lever
    /// `|p|`; an isotropic rotation error moves a point by 2/3 of its
    /// variance times `|p|^2`) and the receiver's offset in the stylus
    /// marker (its rotation moves the receiver's orientation, not its
    /// position): `sqrt(st^2 + sr^2 + 2/3 (s_theta |p|)^2)`.
    pub fn position_rms_mm(&self, p_mm: [f64; 3]) -> f64 {
        let lever2 = p_mm.iter().map(|v| v * v).sum::<f64>();
        let theta = self.transmitter_sigma_deg.to_radians();
        (self.transmitter_sigma_mm.powi(2)
            + self.receiver_sigma_mm.powi(2)
            + 2.0 / 3.0 * theta * theta * lever2)
            .sqrt()
    }
}

/// One calibration datum, both poses of the receiver in the transmitter frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pair {
    /// Magnetic host timestamp (s).
    pub t_s: f64,
    /// What the EM tracker reported (distorted).
    pub measured: Pose,
    /// What the optical tracker says it was (truth).
    pub truth: Pose,
    /// Where `truth` lies among the optical stylus readings: the index of
    /// the reading before it plus the weight of the one after (`k + w`,
    /// `truth ~ (1 - w) o_k + w o_k+1`), so that the pairs that measure
    /// the noise share no optical reading
    /// ([`crate::core::selection::pair_noise_rms`]). NaN when not
    /// known (pairs read from a file; such pairs compare unequal to
    /// themselves with `==`: compare times and poses instead).
    pub optical_frame: f64,
}

#[derive(Debug, Clone, PartialEq)]
pub struct HybridOptions {
    /// Largest time between the two optical samples that bracket a magnetic
    /// sample; wider gaps are not interpolated across (s).
    pub max_bracket_s: f64,
}

impl Default for HybridOptions {
    fn default() -> Self {
        Self { max_bracket_s: 0.1 }
    }
}

#[derive(Debug, Clone, Default, PartialEq)]
pub struct HybridPairs {
    pub pairs: Vec<Pair>,
    /// Magnetic samples that were valid but had no usable optical bracket.
    pub dropped: usize,
    /// Magnetic samples flagged invalid by the device.
    pub invalid: usize,
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum HybridError {
    #[error("the recording has no {0} samples")]
    MissingTool(&'static str),
    #[error("no magnetic sample has optical data on both sides within {0} s")]
    NoPairs(f64),
}

/// The optical truth of the receiver in the transmitter frame from the two
/// marker poses (`docs/METHOD.md` section 1: the transmitter-frame form of paper eqs. 3-5).
pub fn receiver_in_transmitter_from_optical(
    setup: &Setup,
    generator_marker_in_camera: &Pose,
    stylus_marker_in_camera: &Pose,
) -> Pose {
    (generator_marker_in_camera * setup.transmitter_in_generator_marker).inverse()
        * stylus_marker_in_camera
        * setup.receiver_in_stylus_marker
}

/// The two optical streams of a recording, sorted, for repeated
/// interpolation (e.g. while searching over latencies).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct OpticalStreams {
    pub generator: Stream,
    pub stylus: Stream,
}

impl OpticalStreams {
    pub fn from_recording(recording: &Recording) -> Result<Self, HybridError> {
        let generator = recording.stream(Tool::Generator);
        let stylus = recording.stream(Tool::Stylus);
        if generator.t_s.is_empty() {
            return Err(HybridError::MissingTool("optical generator"));
        }
        if stylus.t_s.is_empty() {
            return Err(HybridError::MissingTool("optical stylus"));
        }
        Ok(Self { generator, stylus })
    }

    /// Optical truth of the receiver (transmitter frame) at optical time `t_optical_s`.
    pub fn receiver_in_transmitter_at(
        &self,
        setup: &Setup,
        t_optical_s: f64,
        max_bracket_s: f64,
    ) -> Option<Pose> {
        self.truth_at(setup, t_optical_s, max_bracket_s).map(|(p, _)| p)
    }

    /// [`Self::receiver_in_transmitter_at`] with the stylus reading it was
    /// interpolated at ([`Pair::optical_frame`]).
    pub fn truth_at(&self, setup: &Setup, t_optical_s: f64, max_bracket_s: f64) -> Option<(Pose, f64)> {
        let g = self.generator.at(t_optical_s, max_bracket_s)?;
        let s = self.stylus.at(t_optical_s, max_bracket_s)?;
        let (k, w) = self.stylus.bracket(t_optical_s, max_bracket_s)?;
        Some((receiver_in_transmitter_from_optical(setup, &g, &s), k as f64 + w))
    }
}

/// Build the calibration pairs of a recording.
pub fn build_pairs(
    recording: &Recording,
    setup: &Setup,
    clock: &ClockCorrection,
    options: &HybridOptions,
) -> Result<HybridPairs, HybridError> {
    let optical = OpticalStreams::from_recording(recording)?;
    let magnetic = recording.stream(Tool::Receiver);
    if magnetic.t_s.is_empty() {
        return Err(HybridError::MissingTool("magnetic receiver"));
    }
    let mut out = HybridPairs::default();
    for i in 0..magnetic.t_s.len() {
        if !magnetic.valid[i] {
            out.invalid += 1;
            continue;
        }
        let t_m = magnetic.t_s[i];
        match optical.truth_at(setup, clock.magnetic_to_optical_s(t_m), options.max_bracket_s) {
            Some((truth, optical_frame)) => out.pairs.push(Pair {
                t_s: t_m,
                measured: magnetic.poses[i],
                truth,
                optical_frame,
            }),
            None => out.dropped += 1,
        }
    }
    if out.pairs.is_empty() {
        return Err(HybridError::NoPairs(options.max_bracket_s));
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::pose::pose_from_parts;
    use crate::core::sample::Sample;

    fn sample(tool: Tool, t: f64, valid: bool, x: f64) -> Sample {
        Sample {
            device: tool.device(),
            tool,
            t_host_s: t,
            valid,
            tool_in_device: pose_from_parts([x, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0]).unwrap(),
            frame: None,
        }
    }

    #[test]
    fn pairs_interpolate_at_the_shifted_time_and_never_across_gaps() {
        let id = Pose::identity();
        let setup = Setup {
            transmitter_in_generator_marker: id,
            receiver_in_stylus_marker: id,
        };
        let mut samples = vec![];
        // stylus moves x = 100 t (mm), sampled every 50 ms; reading at 0.30 s is invalid
        for k in 0..10 {
            let t = 0.05 * k as f64;
            samples.push(sample(Tool::Stylus, t, k != 6, 100.0 * t));
            samples.push(sample(Tool::Generator, t, true, 0.0));
        }
        // magnetic at 0.125 s (lag 25 ms -> optical 0.100), and 0.3 s (bracket invalid)
        samples.push(sample(Tool::Receiver, 0.125, true, 0.0));
        samples.push(sample(Tool::Receiver, 0.3 + 0.025, true, 0.0));
        samples.push(sample(Tool::Receiver, 0.2, false, 0.0));
        let rec = Recording { samples };
        let pairs = build_pairs(
            &rec,
            &setup,
            &ClockCorrection::from_latency_s(0.025),
            &HybridOptions::default(),
        )
        .unwrap();
        assert_eq!(pairs.pairs.len(), 1);
        assert_eq!((pairs.dropped, pairs.invalid), (1, 1));
        assert!((pairs.pairs[0].truth.translation.x - 10.0).abs() < 1e-9);
    }

    #[test]
    fn a_missing_tool_is_named() {
        let rec = Recording {
            samples: vec![sample(Tool::Receiver, 0.0, true, 0.0)],
        };
        let id = Pose::identity();
        let setup = Setup {
            transmitter_in_generator_marker: id,
            receiver_in_stylus_marker: id,
        };
        let err = build_pairs(&rec, &setup, &ClockCorrection::ZERO, &HybridOptions::default()).unwrap_err();
        assert_eq!(err, HybridError::MissingTool("optical generator"));
    }
}
