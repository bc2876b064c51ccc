//! Live measures of a capture in progress: hand speed (smoothed, with a short
//! trace), per-tool visibility for drop-out warnings, and per-device sample
//! rates. All on sample time (host timestamps), never on the wall clock, so a
//! replay at any pace gives the same numbers.

use crate::core::sample::{Device, Sample, Tool};
use std::collections::VecDeque;

/// How long the speed trace is (s).
pub const SPEED_TRACE_S: f64 = 10.0;
/// The speed window: displacement over about this long, so EM noise
/// (~1 mm per axis) does not read as speed (s).
const SPEED_WINDOW_S: f64 = 0.25;
/// Time constant of the exponential smoothing of the speed (s).
const SPEED_TAU_S: f64 = 0.3;
/// A tool that has not been seen valid for this long counts as missing (s).
pub const VISIBLE_TIMEOUT_S: f64 = 0.5;

/// Hand speed from the receiver's positions.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct SpeedMeter {
    window: VecDeque<(f64, [f64; 3])>,
    /// Smoothed speed (mm/s); None until enough data.
    pub speed_mm_s: Option<f64>,
    /// (t_s, speed_mm_s) for the last [`SPEED_TRACE_S`] seconds.
    pub trace: VecDeque<(f64, f64)>,
    last_trace_t: f64,
}

impl SpeedMeter {
    /// Feed one valid receiver position.
    pub fn push(&mut self, t_s: f64, p_mm: [f64; 3]) {
        if let Some(&(t_last, _)) = self.window.back()
            && t_s <= t_last
        {
            return;
        }
        self.window.push_back((t_s, p_mm));
        while let Some(&(t0, _)) = self.window.front() {
            if t_s - t0 > SPEED_WINDOW_S && self.window.len() > 2 {
                self.window.pop_front();
            } else {
                break;
            }
        }
        let Some(&(t0, p0)) = self.window.front() else {
            return;
        };
        let dt = t_s - t0;
        if dt < 0.5 * SPEED_WINDOW_S {
            return;
        }
        let d = ((p_mm[0] - p0[0]).powi(2) + (p_mm[1] - p0[1]).powi(2) + (p_mm[2] - p0[2]).powi(2)).sqrt();
        let raw = d / dt;
        let smoothed = match self.speed_mm_s {
            None => raw,
            Some(prev) => {
                let step = self
                    .window
                    .len()
                    .checked_sub(2)
                    .map_or(0.0, |i| t_s - self.window[i].0);
                let alpha = 1.0 - (-step.max(0.0) / SPEED_TAU_S).exp();
                prev + alpha * (raw - prev)
            }
        };
        self.speed_mm_s = Some(smoothed);
        if t_s - self.last_trace_t >= 0.05 || self.trace.is_empty() {
            self.last_trace_t = t_s;
            self.trace.push_back((t_s, smoothed));
            while let Some(&(t0, _)) = self.trace.front() {
                if t_s - t0 > SPEED_TRACE_S {
                    self.trace.pop_front();
                } else {
                    break;
                }
            }
        }
    }

    /// Forget everything (a new capture, or after a pause: the gap is not motion).
    pub fn reset(&mut self) {
        *self = Self::default();
    }
}

/// When each tool was last seen, valid or not, and per-device rates.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Liveness {
    /// Latest sample time of any tool (s).
    pub latest_t_s: Option<f64>,
    /// Per tool: (last seen at, last valid at).
    last: [(Option<f64>, Option<f64>); 4],
    /// Per device: sample times over the last second.
    times: [VecDeque<f64>; 2],
}

fn tool_index(tool: Tool) -> usize {
    match tool {
        Tool::Receiver => 0,
        Tool::Generator => 1,
        Tool::Stylus => 2,
        Tool::Witness => 3,
    }
}

fn device_index(device: Device) -> usize {
    match device {
        Device::Magnetic => 0,
        Device::Optical => 1,
    }
}

impl Liveness {
    pub fn push(&mut self, s: &Sample) {
        let t = s.t_host_s;
        if !t.is_finite() {
            return;
        }
        self.latest_t_s = Some(self.latest_t_s.map_or(t, |l| l.max(t)));
        let slot = &mut self.last[tool_index(s.tool)];
        slot.0 = Some(t);
        if s.valid {
            slot.1 = Some(t);
        }
        let q = &mut self.times[device_index(s.device)];
        if q.back().is_none_or(|&b| t > b) {
            q.push_back(t);
        }
        while let Some(&f) = q.front() {
            if t - f > 1.0 {
                q.pop_front();
            } else {
                break;
            }
        }
    }

    /// Samples per second of a device over the last second of sample time.
    pub fn rate_hz(&self, device: Device) -> f64 {
        let q = &self.times[device_index(device)];
        match (q.front(), q.back()) {
            (Some(a), Some(b)) if b > a && q.len() > 1 => (q.len() - 1) as f64 / (b - a),
            _ => 0.0,
        }
    }

    /// Whether a tool has been seen valid recently (relative to the latest sample of any tool).
    pub fn visible(&self, tool: Tool) -> bool {
        let Some(now) = self.latest_t_s else {
            return false;
        };
        self.last[tool_index(tool)]
            .1
            .is_some_and(|t| now - t <= VISIBLE_TIMEOUT_S)
    }

    /// Whether a tool was seen at all (valid or not) recently.
    pub fn reported(&self, tool: Tool) -> bool {
        let Some(now) = self.latest_t_s else {
            return false;
        };
        self.last[tool_index(tool)]
            .0
            .is_some_and(|t| now - t <= VISIBLE_TIMEOUT_S)
    }

    /// Plain-language drop-out warnings for the current moment.
    pub fn dropouts(&self) -> Vec<String> {
        if self.latest_t_s.is_none() {
            return vec!["No samples from the trackers yet".into()];
        }
        let mut out = Vec::new();
        for (tool, text) in [
            (Tool::Stylus, "Rod marker (stylus) not visible to the camera"),
            (
                Tool::Generator,
                "Field-generator marker not visible to the camera",
            ),
        ] {
            if !self.visible(tool) {
                out.push(text.to_string());
            }
        }
        if !self.visible(Tool::Receiver) {
            if self.reported(Tool::Receiver) {
                out.push("EM samples invalid (receiver out of range or disturbed)".into());
            } else {
                out.push("No EM samples from the receiver".into());
            }
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_steady_motion_reads_its_speed() {
        let mut m = SpeedMeter::default();
        // 40 mm/s along x, sampled at 40 Hz for 3 s
        for k in 0..120 {
            let t = k as f64 / 40.0;
            m.push(t, [40.0 * t, 0.0, 0.0]);
        }
        let v = m.speed_mm_s.unwrap();
        assert!((v - 40.0).abs() < 0.5, "{v}");
        assert!(!m.trace.is_empty());
        assert!(m.trace.back().unwrap().0 - m.trace.front().unwrap().0 <= SPEED_TRACE_S);
    }

    #[test]
    fn rates_and_visibility_follow_sample_time() {
        let mut l = Liveness::default();
        let pose = crate::core::pose::Pose::identity();
        for k in 0..=40 {
            let t = k as f64 / 40.0;
            l.push(&Sample {
                device: Device::Magnetic,
                tool: Tool::Receiver,
                t_host_s: t,
                valid: true,
                tool_in_device: pose,
                frame: None,
            });
            if k % 2 == 0 {
                l.push(&Sample {
                    device: Device::Optical,
                    tool: Tool::Stylus,
                    t_host_s: t,
                    valid: k < 10,
                    tool_in_device: pose,
                    frame: None,
                });
            }
        }
        assert!((l.rate_hz(Device::Magnetic) - 40.0).abs() < 1e-9);
        assert!((l.rate_hz(Device::Optical) - 20.0).abs() < 1e-9);
        assert!(l.visible(Tool::Receiver));
        assert!(!l.visible(Tool::Stylus));
        let d = l.dropouts();
        assert!(d.iter().any(|w| w.contains("stylus")), "{d:?}");
        assert!(d.iter().any(|w| w.contains("generator")), "{d:?}");
        assert!(!d.iter().any(|w| w.contains("EM")), "{d:?}");
    }
}
