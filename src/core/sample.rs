//! Timestamped tracker samples and recordings: what every device produces
//! and what every calibration step consumes.

use crate::core::pose::Pose;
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
    pub fn as_str(self) -> &'static str {
        match self {
            Tool::Receiver => "receiver",
            Tool::Generator => "generator",
            Tool::Stylus => "stylus",
        }
    }
    /// The device that observes this tool.
    pub fn device(self) -> Device {
        match self {
            Tool::Receiver => Device::Magnetic,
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

/// A time series of one tool: valid and invalid readings in time order.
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
}

/// Samples of all devices and tools of one acquisition, in arrival order
/// (rows of different devices interleave in time).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Recording {
    pub samples: Vec<Sample>,
}

impl Recording {
    /// The readings of one tool, in the order they were recorded.
    pub fn stream(&self, tool: Tool) -> Stream {
        let mut s = Stream::default();
        for x in self.samples.iter().filter(|x| x.tool == tool) {
            s.t_s.push(x.t_host_s);
            s.valid.push(x.valid);
            s.poses.push(x.tool_in_device);
        }
        s
    }

    /// Number of samples of `tool`, and how many of them are valid.
    pub fn count(&self, tool: Tool) -> (usize, usize) {
        self.samples
            .iter()
            .filter(|x| x.tool == tool)
            .fold((0, 0), |(n, v), x| (n + 1, v + usize::from(x.valid)))
    }
}
