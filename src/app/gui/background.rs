//! Work the window must not wait for (reading a file the operator named, a
//! recording of minutes, tool definitions): run on a worker thread, polled
//! once per frame, the window woken when the result is there. A worker that
//! panics reads as an error, never as a crash of the window.

use std::sync::mpsc::{Receiver, TryRecvError, channel};

/// One piece of work running off the UI thread.
pub struct Background<T> {
    rx: Receiver<T>,
    what: String,
}

impl<T: Send + 'static> Background<T> {
    /// Start `work` on its own thread; `what` says in words what it does
    /// (shown while it runs and in errors).
    pub fn spawn(
        ctx: &egui::Context,
        what: impl Into<String>,
        work: impl FnOnce() -> T + Send + 'static,
    ) -> Result<Self, String> {
        let what = what.into();
        let (tx, rx) = channel();
        let ctx = ctx.clone();
        std::thread::Builder::new()
            .name(what.clone())
            .spawn(move || {
                if let Ok(v) = std::panic::catch_unwind(std::panic::AssertUnwindSafe(work)) {
                    let _ = tx.send(v);
                }
                ctx.request_repaint();
            })
            .map_err(|e| format!("{what}: cannot start a worker thread: {e}"))?;
        Ok(Self { rx, what })
    }

    /// The result once there (`Err` when the worker died without one);
    /// `None` while it runs.
    pub fn poll(&self) -> Option<Result<T, String>> {
        match self.rx.try_recv() {
            Ok(v) => Some(Ok(v)),
            Err(TryRecvError::Empty) => None,
            Err(TryRecvError::Disconnected) => Some(Err(format!("{}: the worker failed", self.what))),
        }
    }

    /// What the work is, in words.
    pub fn what(&self) -> &str {
        &self.what
    }
}
