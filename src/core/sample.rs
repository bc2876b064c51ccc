//! Timestamped tracker samples and recordings: what every device produces
//! and what every calibration step consumes.

use crate::core::pose::{Pose, interpolate};
use serde::{Deserialize, Serialize};

/// Which tracker a sample comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Device {
    /// The EM tracker (receiver pose in the transmitter frame).
    Magnetic,
    /// The optical tracker (marker poses in the camera frame).
    Optical,
}

/// Which tool a sample is of.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Tool {
    /// EM receiver coil on the rod (device `magnetic`).
    Receiver,
    /// Optical marker fixed on the field generator (device `optical`).
    Generator,
    /// Optical marker on the rod carrying the receiver (device `optical`).
    Stylus,
    /// A second EM receiver fixed to the table beside the volume (device
    /// `magnetic`, optional): its reading, recorded at calibration, is
    /// watched by the stale-calibration alarm (`core::alarm`).
    Witness,
}

impl Device {
    pub fn as_str(self) -> &'static str {
        match self {
            Device::Magnetic => "magnetic",
            Device::Optical => "optical",
        }
    }
}

impl Tool {
    /// Every tool, in the order files and messages list them.
    pub const ALL: [Tool; 4] = [Tool::Receiver, Tool::Generator, Tool::Stylus, Tool::Witness];
    /// The tools' names, for messages ("receiver, generator, stylus or witness").
    pub const NAMES: &'static str = "receiver, generator, stylus or witness";

    pub fn as_str(self) -> &'static str {
        match self {
            Tool::Receiver => "receiver",
            Tool::Generator => "generator",
            Tool::Stylus => "stylus",
            Tool::Witness => "witness",
        }
    }

    /// The tool named `name` (as [`Self::as_str`] writes it, any case).
    pub fn parse(name: &str) -> Option<Tool> {
        Self::ALL
            .into_iter()
            .find(|t| t.as_str().eq_ignore_ascii_case(name.trim()))
    }

    /// The device that observes this tool.
    pub fn device(self) -> Device {
        match self {
            Tool::Receiver | Tool::Witness => Device::Magnetic,
            Tool::Generator | Tool::Stylus => Device::Optical,
        }
    }
}

/// One pose reading of one tool by one device.
#[derive(Debug, Clone, PartialEq)]
pub struct Sample {
    pub device: Device,
    pub tool: Tool,
    /// Host timestamp in seconds, taken as close to the wire as possible.
    pub t_host_s: f64,
    /// False when the device flagged the reading (missing tool, out of
    /// volume, invalid EM sample); `pose` is then meaningless.
    pub valid: bool,
    /// The tool frame expressed in the device frame (mm).
    pub tool_in_device: Pose,
    /// Device frame counter, when the device reports one.
    pub frame: Option<u64>,
}

/// A time series of one tool: its valid and invalid readings, sorted by
/// timestamp (as [`Recording::stream`] returns it), ready for interpolation.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Stream {
    pub t_s: Vec<f64>,
    pub valid: Vec<bool>,
    pub poses: Vec<Pose>,
}

impl Stream {
    pub fn len(&self) -> usize {
        self.t_s.len()
    }
    pub fn is_empty(&self) -> bool {
        self.t_s.is_empty()
    }

    /// The pose at time `t_s`, interpolated between the two readings that
    /// bracket it; None when either is invalid, they are more than
    /// `max_bracket_s` apart, or `t_s` lies outside the stream.
    pub fn at(&self, t_s: f64, max_bracket_s: f64) -> Option<Pose> {
        let (a, w) = self.bracket(t_s, max_bracket_s)?;
        Some(match self.poses.get(a + 1) {
            Some(b) => interpolate(&self.poses[a], b, w),
            None => self.poses[a],
        })
    }

    /// The readings [`Self::at`] interpolates between at `t_s`: the index
    /// `a` of the one before and the weight `w` in [0, 1) of the one after
    /// (`pose = (1 - w) * poses[a] + w * poses[a + 1]`; `w` = 0 exactly on
    /// a reading, also the last one). None where `at` gives None.
    pub fn bracket(&self, t_s: f64, max_bracket_s: f64) -> Option<(usize, f64)> {
        let j = self.t_s.partition_point(|&t| t <= t_s);
        if j == 0 || j >= self.t_s.len() {
            // exactly on the last reading is still usable
            let last = self.t_s.len().checked_sub(1)?;
            return (j == self.t_s.len() && self.t_s[last] == t_s && self.valid[last]).then_some((last, 0.0));
        }
        let (a, b) = (j - 1, j);
        let dt = self.t_s[b] - self.t_s[a];
        if !self.valid[a] || !self.valid[b] || dt > max_bracket_s || dt <= 0.0 {
            return None;
        }
        Some((a, (t_s - self.t_s[a]) / dt))
    }
}

/// Samples of all devices and tools of one acquisition, in arrival order
/// (rows of different devices interleave in time).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Recording {
    pub samples: Vec<Sample>,
}

impl Recording {
    /// The readings of one tool, sorted by timestamp. The sort is stable,
    /// so readings with equal timestamps keep their recorded order (and a
    /// recording whose tool rows are already in time order, as the
    /// recording format requires, comes back in that order); a NaN
    /// timestamp sorts last.
    pub fn stream(&self, tool: Tool) -> Stream {
        let mut readings: Vec<&Sample> = self.samples.iter().filter(|x| x.tool == tool).collect();
        readings.sort_by(|a, b| a.t_host_s.total_cmp(&b.t_host_s));
        Stream {
            t_s: readings.iter().map(|x| x.t_host_s).collect(),
            valid: readings.iter().map(|x| x.valid).collect(),
            poses: readings.iter().map(|x| x.tool_in_device).collect(),
        }
    }

    /// Number of samples of `tool`, and how many of them are valid.
    pub fn count(&self, tool: Tool) -> (usize, usize) {
        self.samples
            .iter()
            .filter(|x| x.tool == tool)
            .fold((0, 0), |(n, v), x| (n + 1, v + usize::from(x.valid)))
    }
}

/// Mean position of the valid, finite receiver readings of `recordings`
/// (transmitter frame, mm); None when there is none.
pub fn receiver_centroid_mm<'a>(recordings: impl IntoIterator<Item = &'a Recording>) -> Option<[f64; 3]> {
    let mut sum_mm = [0.0; 3];
    let mut n = 0usize;
    let readings = recordings.into_iter().flat_map(|r| &r.samples);
    for s in readings.filter(|s| s.tool == Tool::Receiver && s.valid) {
        let t = s.tool_in_device.translation.vector;
        if t.iter().all(|x| x.is_finite()) {
            for (a, sum) in sum_mm.iter_mut().enumerate() {
                *sum += t[a];
            }
            n += 1;
        }
    }
    (n > 0).then(|| sum_mm.map(|s| s / n as f64))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::pose::pose_from_parts;

    fn reading(t_host_s: f64, valid: bool, x_mm: f64) -> Sample {
        Sample {
            device: Device::Optical,
            tool: Tool::Stylus,
            t_host_s,
            valid,
            tool_in_device: pose_from_parts([x_mm, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0]).unwrap(),
            frame: None,
        }
    }

    #[test]
    fn a_stream_is_sorted_by_time_and_equal_stamps_keep_their_order() {
        let mut samples = vec![
            reading(0.2, true, 3.0),
            reading(0.0, true, 1.0),
            reading(0.1, true, 2.0),
            reading(0.1, false, 4.0),
        ];
        samples.insert(
            2,
            Sample {
                tool: Tool::Generator,
                ..reading(0.05, true, 9.0)
            },
        );
        let s = Recording { samples }.stream(Tool::Stylus);
        assert_eq!(s.t_s, vec![0.0, 0.1, 0.1, 0.2]);
        assert_eq!(s.valid, vec![true, true, false, true]);
        let x: Vec<f64> = s.poses.iter().map(|p| p.translation.x).collect();
        assert_eq!(x, vec![1.0, 2.0, 4.0, 3.0]);
    }

    #[test]
    fn the_receiver_centroid_averages_valid_finite_readings_over_recordings() {
        let receiver = |x_mm: f64, valid: bool| Sample {
            device: Device::Magnetic,
            tool: Tool::Receiver,
            ..reading(0.0, valid, x_mm)
        };
        let mut nan = receiver(0.0, true);
        nan.tool_in_device.translation.x = f64::NAN;
        let a = Recording {
            samples: vec![
                receiver(1.0, true),
                receiver(100.0, false),
                reading(0.0, true, 50.0),
                nan,
            ],
        };
        let b = Recording {
            samples: vec![receiver(2.0, true), receiver(6.0, true)],
        };
        assert_eq!(receiver_centroid_mm([&a, &b]), Some([3.0, 0.0, 0.0]));
        assert_eq!(receiver_centroid_mm([&a]), Some([1.0, 0.0, 0.0]));
        assert_eq!(receiver_centroid_mm(std::iter::empty()), None);
    }

    #[test]
    fn interpolation_stays_inside_valid_brackets() {
        let s = Recording {
            samples: vec![
                reading(0.0, true, 0.0),
                reading(0.1, true, 10.0),
                reading(0.3, true, 30.0),
                reading(0.35, false, 0.0),
            ],
        }
        .stream(Tool::Stylus);
        let x = |t: f64, max_bracket_s: f64| s.at(t, max_bracket_s).map(|p| p.translation.x);
        assert!((x(0.025, 0.15).unwrap() - 2.5).abs() < 1e-12);
        // 0.1-0.3 s is wider than the bracket allowed
        assert_eq!(x(0.2, 0.15), None);
        assert!((x(0.2, 0.25).unwrap() - 20.0).abs() < 1e-12);
        // next to an invalid reading, and outside the stream
        assert_eq!(x(0.32, 0.15), None);
        assert_eq!(x(-0.01, 0.15), None);
        assert_eq!(x(0.4, 0.15), None);
    }
}
