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
            if !send(DeviceEvent::Status(tracker.status())) {
                return;
            }
            loop {
                if stop_t.load(Ordering::Relaxed) {
                    tracker.shutdown();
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
                        let _ = send(DeviceEvent::Closed(Some(e.to_string())));
                        return;
                    }
                }
                if last_status.elapsed() >= std::time::Duration::from_secs(1) {
                    last_status = std::time::Instant::now();
                    if !send(DeviceEvent::Status(tracker.status())) {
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
