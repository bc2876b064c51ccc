//! Trackers that produce timestamped [`Sample`]s: the simulated hybrid rig,
//! recordings replayed as live devices, and real devices (NDI Combined API,
//! Ascension Flock of Birds, OpenIGTLink). Each real protocol has a codec that
//! does no I/O (`codec.rs`) and a transport (`mod.rs`).
//!
//! Every tracker is driven the same way: [`spawn_stream`] runs it on its own
//! thread and hands its [`DeviceEvent`]s over a bounded channel, calling a
//! waker (the GUI's `request_repaint`) whenever something arrives.

pub mod fob;
pub mod igtl;
pub mod ndi;
pub mod open;
pub mod replay;
pub mod sim;

pub use crate::core::sample::{Device, Recording, Sample, Tool};

/// The host clock every device of this process stamps its samples with
/// (NDI and Flock of Birds replies, OpenIGTLink arrivals): seconds since
/// the Unix epoch, the wall clock read once at the first call and a
/// monotonic clock counting from there. One clock for every device, so
/// streams from different devices share one time base, and an NTP step or
/// slew during a session cannot shift one stream against another (which
/// would read as latency).
pub fn host_time_s() -> f64 {
    use std::sync::OnceLock;
    use std::time::{Instant, SystemTime, UNIX_EPOCH};
    static ANCHOR: OnceLock<(Instant, f64)> = OnceLock::new();
    let (at, unix_s) = ANCHOR.get_or_init(|| {
        let unix_s = SystemTime::now()
            .duration_since(UNIX_EPOCH)
            .map(|d| d.as_secs_f64())
            .unwrap_or(0.0);
        (Instant::now(), unix_s)
    });
    unix_s + at.elapsed().as_secs_f64()
}

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{Receiver, SyncSender, TrySendError, sync_channel};
use std::thread::JoinHandle;

/// Live state of one device, for the set-up screen and status lines.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct DeviceStatus {
    pub connected: bool,
    /// Measured sample rate over the last second (Hz).
    pub rate_hz: f64,
    /// Tools this device reports, and whether each was seen valid lately.
    pub tools_visible: Vec<(Tool, bool)>,
    /// Human-readable state, e.g. "tracking", "reconnecting (2/5)".
    pub message: String,
    /// Faults seen since the device was opened, by kind ("bad body CRC",
    /// "garbage burst", ...), with counts; see [`FaultLog`].
    pub faults: Vec<(String, u64)>,
}

/// What a device thread reports.
#[derive(Debug, Clone, PartialEq)]
pub enum DeviceEvent {
    Samples(Vec<Sample>),
    Status(DeviceStatus),
    /// Something went wrong but the device keeps trying (bad CRC, garbage).
    Warning(String),
    /// The device stopped for good (unplugged, port closed, end of replay).
    Closed(Option<String>),
}

/// Why a tracker could not deliver.
#[derive(Debug, thiserror::Error)]
pub enum DeviceError {
    #[error("{0}")]
    Io(#[from] std::io::Error),
    #[error("protocol: {0}")]
    Protocol(String),
    #[error("device reported: {0}")]
    Device(String),
    #[error("device stopped: {0}")]
    Closed(String),
}

/// A source of samples. `read` blocks for at most about 100 ms.
pub trait Tracker: Send {
    /// Short human-readable name, e.g. "NDI Polaris on /dev/ttyUSB1".
    fn describe(&self) -> String;
    /// Next readings; `Ok(vec![])` on a quiet timeout. A recoverable problem
    /// is `Ok` plus a warning in [`Tracker::take_warnings`]; `Err` ends the stream.
    fn read(&mut self) -> Result<Vec<Sample>, DeviceError>;
    /// Warnings gathered since the last call (CRC errors, resyncs, ...).
    fn take_warnings(&mut self) -> Vec<String> {
        Vec::new()
    }
    /// Current status, polled about once per second by the stream thread.
    fn status(&self) -> DeviceStatus;
    /// Stop tracking and release the device (best effort).
    fn shutdown(&mut self) {}
}

/// Counts faults by kind and keeps their log lines few: the first
/// occurrence of a kind is named in full, then at most
/// [`FaultLog::LINES_PER_WINDOW`] lines per kind per
/// [`FaultLog::WINDOW`]; what was held back is summed up in the next line
/// of that kind ("... (and 812 more in the last 1.0 s)") or by
/// [`FaultLog::flush`]. Memory is bounded by the number of kinds, which
/// are static names chosen by the driver.
#[derive(Debug, Default, Clone)]
pub struct FaultLog {
    kinds: Vec<FaultKind>,
    /// Lines without the "(first of this kind)" mark (for event logs).
    plain: bool,
}

#[derive(Debug, Clone)]
struct FaultKind {
    name: &'static str,
    count: u64,
    window_start: std::time::Instant,
    lines_in_window: u32,
    held_back: u64,
}

impl FaultLog {
    /// Lines per kind per window.
    pub const LINES_PER_WINDOW: u32 = 3;
    pub const WINDOW: std::time::Duration = std::time::Duration::from_secs(1);

    pub fn new() -> FaultLog {
        FaultLog::default()
    }

    /// A limiter for ordinary events (connections, ...): same limits, the
    /// lines are written as given.
    pub fn plain() -> FaultLog {
        FaultLog {
            kinds: Vec::new(),
            plain: true,
        }
    }

    /// Count one fault of `kind`; push a line to `out` unless the kind has
    /// used up its lines for this window (`detail` is only built when it is
    /// written).
    pub fn note(&mut self, kind: &'static str, detail: impl FnOnce() -> String, out: &mut Vec<String>) {
        self.note_n(kind, 1, detail, out);
    }

    /// As [`FaultLog::note`] for `n` faults at once (e.g. bytes of one burst).
    pub fn note_n(
        &mut self,
        kind: &'static str,
        n: u64,
        detail: impl FnOnce() -> String,
        out: &mut Vec<String>,
    ) {
        let now = std::time::Instant::now();
        let plain = self.plain;
        let k = match self.kinds.iter().position(|k| k.name == kind) {
            Some(i) => &mut self.kinds[i],
            None => {
                self.kinds.push(FaultKind {
                    name: kind,
                    count: 0,
                    window_start: now,
                    lines_in_window: 0,
                    held_back: 0,
                });
                let i = self.kinds.len() - 1;
                &mut self.kinds[i]
            }
        };
        let first = k.count == 0;
        k.count += n;
        if now.duration_since(k.window_start) >= Self::WINDOW {
            k.window_start = now;
            k.lines_in_window = 0;
        }
        if k.lines_in_window >= Self::LINES_PER_WINDOW {
            k.held_back += n;
            return;
        }
        k.lines_in_window += 1;
        let mut line = if plain {
            detail()
        } else if first {
            format!("{kind} (first of this kind): {}", detail())
        } else {
            format!("{kind}: {}", detail())
        };
        if k.held_back > 0 {
            line.push_str(&format!(" (and {} more not shown)", k.held_back));
            k.held_back = 0;
        }
        out.push(line);
    }

    /// Report what was held back in windows that are over.
    pub fn flush(&mut self, out: &mut Vec<String>) {
        let now = std::time::Instant::now();
        for k in &mut self.kinds {
            if k.held_back > 0 && now.duration_since(k.window_start) >= Self::WINDOW {
                out.push(format!(
                    "{}: {} more not shown ({} so far)",
                    k.name, k.held_back, k.count
                ));
                k.held_back = 0;
                k.window_start = now;
                k.lines_in_window = 1;
            }
        }
    }

    /// How many faults of `kind` were noted.
    pub fn count(&self, kind: &str) -> u64 {
        self.kinds.iter().find(|k| k.name == kind).map_or(0, |k| k.count)
    }

    /// Every kind seen, with its count, in order of first occurrence.
    pub fn counts(&self) -> Vec<(String, u64)> {
        self.kinds.iter().map(|k| (k.name.to_string(), k.count)).collect()
    }
}

/// Called from device threads whenever events are queued (e.g. egui's
/// `Context::request_repaint`).
pub type Waker = Arc<dyn Fn() + Send + Sync>;

/// A running device thread.
pub struct StreamHandle {
    pub events: Receiver<DeviceEvent>,
    stop: Arc<AtomicBool>,
    join: Option<JoinHandle<()>>,
}

impl StreamHandle {
    /// Ask the thread to stop and wait for it.
    pub fn stop(mut self) {
        self.stop_in_place();
    }
    /// Ask the thread to stop, wait for it, and hand back every event it
    /// had queued or sent while stopping (samples are kept; the last event
    /// is its final [`DeviceStatus`], with the fault counts).
    pub fn finish(mut self) -> Vec<DeviceEvent> {
        self.stop.store(true, Ordering::Relaxed);
        let mut out = Vec::new();
        if let Some(j) = self.join.take() {
            while !j.is_finished() {
                match self.events.recv_timeout(std::time::Duration::from_millis(5)) {
                    Ok(ev) => out.push(ev),
                    Err(std::sync::mpsc::RecvTimeoutError::Timeout) => {}
                    Err(std::sync::mpsc::RecvTimeoutError::Disconnected) => break,
                }
            }
            let _ = j.join();
        }
        out.extend(self.events.try_iter());
        out
    }

    fn stop_in_place(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        // Drain so a thread blocked on a full channel can see the flag.
        while self.events.try_recv().is_ok() {}
        if let Some(j) = self.join.take() {
            let _ = j.join();
        }
    }
}

impl Drop for StreamHandle {
    fn drop(&mut self) {
        self.stop_in_place();
    }
}

/// Run `tracker` on its own thread. Events go over a channel bounded to
/// `capacity` messages; when it is full the thread waits (samples are never
/// dropped) while still honouring a stop request.
pub fn spawn_stream(mut tracker: Box<dyn Tracker>, capacity: usize, waker: Waker) -> StreamHandle {
    let (tx, rx) = sync_channel(capacity.max(1));
    let stop = Arc::new(AtomicBool::new(false));
    let stop_t = stop.clone();
    let join = std::thread::Builder::new()
        .name(format!("device: {}", tracker.describe()))
        .spawn(move || {
            let send = |ev: DeviceEvent| send_blocking(&tx, ev, &stop_t, &waker);
            let mut last_status = std::time::Instant::now();
            let first = tracker.status();
            let mut last_message = first.message.clone();
            if !send(DeviceEvent::Status(first)) {
                return;
            }
            loop {
                if stop_t.load(Ordering::Relaxed) {
                    tracker.shutdown();
                    for w in tracker.take_warnings() {
                        let _ = tx.try_send(DeviceEvent::Warning(w));
                    }
                    // the final counts, for a summary (dropped if nobody has room)
                    let _ = tx.try_send(DeviceEvent::Status(tracker.status()));
                    return;
                }
                let result = tracker.read();
                for w in tracker.take_warnings() {
                    if !send(DeviceEvent::Warning(w)) {
                        return;
                    }
                }
                match result {
                    Ok(samples) => {
                        if !samples.is_empty() && !send(DeviceEvent::Samples(samples)) {
                            return;
                        }
                    }
                    Err(e) => {
                        tracker.shutdown();
                        let _ = send(DeviceEvent::Status(tracker.status()));
                        let _ = send(DeviceEvent::Closed(Some(e.to_string())));
                        return;
                    }
                }
                // once a second, and at once when the state changes
                // ("tracking" -> "reconnecting (1)" -> ...)
                let status = tracker.status();
                if last_status.elapsed() >= std::time::Duration::from_secs(1)
                    || status.message != last_message
                {
                    last_status = std::time::Instant::now();
                    last_message.clone_from(&status.message);
                    if !send(DeviceEvent::Status(status)) {
                        return;
                    }
                }
            }
        })
        .ok();
    StreamHandle {
        events: rx,
        stop,
        join,
    }
}

/// Send, waiting while the channel is full; false if the receiver is gone
/// or a stop was requested.
fn send_blocking(
    tx: &SyncSender<DeviceEvent>,
    mut ev: DeviceEvent,
    stop: &AtomicBool,
    waker: &Waker,
) -> bool {
    loop {
        match tx.try_send(ev) {
            Ok(()) => {
                waker();
                return true;
            }
            Err(TrySendError::Disconnected(_)) => return false,
            Err(TrySendError::Full(back)) => {
                if stop.load(Ordering::Relaxed) {
                    return false;
                }
                ev = back;
                waker();
                std::thread::park_timeout(std::time::Duration::from_millis(2));
            }
        }
    }
}
