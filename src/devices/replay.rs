//! A recording played back as live devices (for the wizard's "replay a file"
//! choice, the simulated trackers, and tests).
//!
//! [`Replay`] is a [`Tracker`] over a time-ordered sample source (a
//! [`Recording`], or an endless iterator such as `devices::sim::Rig::live`),
//! paced in real time (the GUI) or as fast as the reader takes them
//! (headless runs and tests: no sleeping, a virtual clock). A scripted replay
//! ([`Replay::scripted`]) has its source switched from outside through a
//! [`ScriptHandle`], which is how a simulated operator acts out what the
//! wizard asks for (strokes, a sweep, holding still).

use crate::core::sample::{Device, Recording, Sample, Tool};
use crate::devices::{DeviceError, DeviceStatus, Tracker};
use std::collections::VecDeque;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::mpsc::{Receiver, Sender, channel};
use std::time::{Duration, Instant};

/// A time-ordered source of samples.
pub type SampleSource = Box<dyn Iterator<Item = Sample> + Send>;

/// How fast a replay delivers.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Pacing {
    /// Sample `t_host_s` differences are honoured against the wall clock.
    RealTime,
    /// Samples are handed over as fast as they are read (virtual clock).
    AsFastAsPossible,
}

/// Shared progress of a replay, readable from other threads.
#[derive(Debug, Default)]
pub struct ReplayProgress {
    last_t_bits: AtomicU64,
    delivered: AtomicUsize,
    finished_segments: AtomicUsize,
}

impl ReplayProgress {
    /// Timestamp of the last sample handed out (s); 0 before any.
    pub fn last_t_s(&self) -> f64 {
        f64::from_bits(self.last_t_bits.load(Ordering::Acquire))
    }
    /// Samples handed out so far.
    pub fn delivered(&self) -> usize {
        self.delivered.load(Ordering::Acquire)
    }
    /// Sources played to their end. A source's end is only counted on the
    /// read after its last samples were returned, so once a stream thread
    /// has seen this count go up, all of that source's samples are already
    /// in its channel.
    pub fn finished_segments(&self) -> usize {
        self.finished_segments.load(Ordering::Acquire)
    }
}

/// Switches the source of a scripted replay.
#[derive(Clone)]
pub struct ScriptHandle {
    tx: Sender<SampleSource>,
    pub progress: Arc<ReplayProgress>,
}

impl ScriptHandle {
    /// Play `source` from now on (replacing whatever was playing). Returns
    /// false if the replay is gone.
    pub fn play(&self, source: SampleSource) -> bool {
        self.tx.send(source).is_ok()
    }
    /// Stop playing: the device stays connected but quiet.
    pub fn idle(&self) -> bool {
        self.play(Box::new(std::iter::empty()))
    }
}

/// A replayed (or scripted, simulated) tracker.
pub struct Replay {
    name: String,
    pacing: Pacing,
    source: Option<SampleSource>,
    next: Option<Sample>,
    /// Wall instant and sample time of the first sample of the current source.
    anchor: Option<(Instant, f64)>,
    control: Option<Receiver<SampleSource>>,
    /// End the stream (Err Closed) when the source runs out.
    end_when_exhausted: bool,
    batch: usize,
    progress: Arc<ReplayProgress>,
    /// Wall times of recent deliveries for the status rate.
    recent: VecDeque<Instant>,
    last_valid: [(Tool, Option<f64>); 3],
    latest_t_s: f64,
}

impl Replay {
    fn base(name: impl Into<String>, pacing: Pacing) -> Self {
        Self {
            name: name.into(),
            pacing,
            source: None,
            next: None,
            anchor: None,
            control: None,
            end_when_exhausted: false,
            batch: 64,
            progress: Arc::new(ReplayProgress::default()),
            recent: VecDeque::new(),
            last_valid: [
                (Tool::Receiver, None),
                (Tool::Generator, None),
                (Tool::Stylus, None),
            ],
            latest_t_s: f64::NEG_INFINITY,
        }
    }

    /// Play `recording` once, then end the stream.
    pub fn recording(name: impl Into<String>, recording: Recording, pacing: Pacing) -> Self {
        Self::source(name, Box::new(recording.samples.into_iter()), pacing)
    }

    /// Play any time-ordered source, then end the stream.
    pub fn source(name: impl Into<String>, source: SampleSource, pacing: Pacing) -> Self {
        let mut r = Self::base(name, pacing);
        r.source = Some(source);
        r.end_when_exhausted = true;
        r
    }

    /// A replay that never ends by itself; its source is switched through
    /// the returned handle (quiet until the first `play`).
    pub fn scripted(name: impl Into<String>, pacing: Pacing) -> (Self, ScriptHandle) {
        let (tx, rx) = channel();
        let mut r = Self::base(name, pacing);
        r.control = Some(rx);
        let handle = ScriptHandle {
            tx,
            progress: r.progress.clone(),
        };
        (r, handle)
    }

    /// Samples handed over per read when pacing is as fast as possible.
    pub fn with_batch(mut self, batch: usize) -> Self {
        self.batch = batch.max(1);
        self
    }

    pub fn progress(&self) -> Arc<ReplayProgress> {
        self.progress.clone()
    }

    fn take_control(&mut self, wait: Duration) {
        let Some(rx) = &self.control else { return };
        let got = if wait.is_zero() {
            rx.try_recv().ok()
        } else {
            rx.recv_timeout(wait).ok()
        };
        // Only the newest request counts.
        let mut latest = got;
        while let Ok(s) = rx.try_recv() {
            latest = Some(s);
        }
        if let Some(s) = latest {
            self.source = Some(s);
            self.next = None;
            self.anchor = None;
        }
    }

    fn pull(&mut self) -> Option<Sample> {
        if let Some(s) = self.next.take() {
            return Some(s);
        }
        self.source.as_mut()?.next()
    }

    fn deliver(&mut self, out: &[Sample]) {
        let now = Instant::now();
        for s in out {
            self.recent.push_back(now);
            if s.t_host_s > self.latest_t_s {
                self.latest_t_s = s.t_host_s;
            }
            if s.valid
                && let Some(slot) = self.last_valid.iter_mut().find(|(t, _)| *t == s.tool)
            {
                slot.1 = Some(s.t_host_s);
            }
        }
        while self
            .recent
            .front()
            .is_some_and(|&t| now.duration_since(t) > Duration::from_secs(1))
        {
            self.recent.pop_front();
        }
        if let Some(last) = out.last() {
            self.progress
                .last_t_bits
                .store(last.t_host_s.to_bits(), Ordering::Release);
            self.progress.delivered.fetch_add(out.len(), Ordering::AcqRel);
        }
    }

    /// The source ran dry.
    fn exhausted(&mut self) -> Result<Vec<Sample>, DeviceError> {
        self.source = None;
        self.anchor = None;
        self.progress.finished_segments.fetch_add(1, Ordering::AcqRel);
        if self.end_when_exhausted {
            return Err(DeviceError::Closed("end of replay".into()));
        }
        Ok(Vec::new())
    }
}

impl Tracker for Replay {
    fn describe(&self) -> String {
        self.name.clone()
    }

    fn read(&mut self) -> Result<Vec<Sample>, DeviceError> {
        if self.source.is_none() {
            // Quiet: wait (bounded) for a new source.
            if self.control.is_none() {
                return self.exhausted();
            }
            self.take_control(Duration::from_millis(50));
            if self.source.is_none() {
                return Ok(Vec::new());
            }
        } else {
            self.take_control(Duration::ZERO);
        }
        let mut out = Vec::new();
        match self.pacing {
            Pacing::AsFastAsPossible => {
                while out.len() < self.batch {
                    match self.pull() {
                        Some(s) => out.push(s),
                        None => break,
                    }
                }
                if out.is_empty() {
                    return self.exhausted();
                }
            }
            Pacing::RealTime => loop {
                let Some(s) = self.pull() else {
                    if out.is_empty() {
                        return self.exhausted();
                    }
                    break;
                };
                let (wall0, t0) = *self.anchor.get_or_insert((Instant::now(), s.t_host_s));
                let due = wall0 + Duration::from_secs_f64((s.t_host_s - t0).max(0.0));
                let now = Instant::now();
                if due > now && out.is_empty() {
                    // Pacing (not test timing): wait for the sample's time, at most 50 ms.
                    std::thread::sleep((due - now).min(Duration::from_millis(50)));
                }
                if due <= Instant::now() {
                    out.push(s);
                    if out.len() >= 4096 {
                        break;
                    }
                } else {
                    self.next = Some(s);
                    break;
                }
            },
        }
        self.deliver(&out);
        Ok(out)
    }

    fn status(&self) -> DeviceStatus {
        let visible = |t: Option<f64>| t.is_some_and(|t| self.latest_t_s - t <= 0.5);
        DeviceStatus {
            connected: true,
            rate_hz: self.recent.len() as f64,
            tools_visible: self
                .last_valid
                .iter()
                .map(|&(tool, t)| (tool, visible(t)))
                .collect(),
            message: if self.source.is_some() {
                "streaming".into()
            } else {
                "idle".into()
            },
            faults: Vec::new(),
        }
    }
}

/// The devices a recording holds samples of (for labels).
pub fn devices_in(recording: &Recording) -> Vec<Device> {
    let mut d: Vec<Device> = recording.samples.iter().map(|s| s.device).collect();
    d.sort();
    d.dedup();
    d
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::pose::Pose;

    fn rec(n: usize, dt: f64) -> Recording {
        Recording {
            samples: (0..n)
                .map(|k| Sample {
                    device: Device::Magnetic,
                    tool: Tool::Receiver,
                    t_host_s: k as f64 * dt,
                    valid: true,
                    tool_in_device: Pose::identity(),
                    frame: Some(k as u64),
                })
                .collect(),
        }
    }

    #[test]
    fn fast_replay_delivers_everything_in_order_then_ends() {
        let mut r = Replay::recording("r", rec(1000, 0.01), Pacing::AsFastAsPossible).with_batch(100);
        let mut got = Vec::new();
        loop {
            match r.read() {
                Ok(s) => got.extend(s),
                Err(DeviceError::Closed(_)) => break,
                Err(e) => panic!("{e}"),
            }
        }
        assert_eq!(got.len(), 1000);
        assert!(
            got.windows(2)
                .all(|w| w[0].frame.unwrap() + 1 == w[1].frame.unwrap())
        );
        assert_eq!(r.progress().finished_segments(), 1);
        assert_eq!(r.progress().delivered(), 1000);
    }

    #[test]
    fn a_scripted_replay_switches_sources_and_counts_their_ends() {
        let (mut r, h) = Replay::scripted("s", Pacing::AsFastAsPossible);
        assert!(r.read().unwrap().is_empty());
        assert!(h.play(Box::new(rec(10, 0.1).samples.into_iter())));
        let first = r.read().unwrap();
        assert_eq!(first.len(), 10);
        // the end is counted on the next read, after the samples were handed out
        assert_eq!(h.progress.finished_segments(), 0);
        assert!(r.read().unwrap().is_empty());
        assert_eq!(h.progress.finished_segments(), 1);
        assert!((h.progress.last_t_s() - 0.9).abs() < 1e-12);
    }

    #[test]
    fn real_time_replay_does_not_run_ahead_of_the_clock() {
        // 200 samples over 2 s: the first read (<= ~50 ms) must not deliver them all.
        let mut r = Replay::recording("rt", rec(200, 0.01), Pacing::RealTime);
        let start = Instant::now();
        let first = r.read().unwrap();
        let elapsed = start.elapsed().as_secs_f64();
        assert!(!first.is_empty());
        let last_t = first.last().unwrap().t_host_s;
        assert!(
            last_t <= elapsed + 0.02,
            "delivered up to {last_t} s after {elapsed} s"
        );
    }
}
