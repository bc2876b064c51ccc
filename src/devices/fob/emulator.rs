//! A Flock of Birds emulator on a pseudo-terminal, for tests: it speaks the
//! bird side of the protocol (commands in, POSITION/QUATERNION records out),
//! serves the poses it is given, and can misbehave on request (garbage
//! bytes, silence, a muted link, error codes, closing the port).
//!
//! The driver opens [`FobEmulator::path`] like a real serial port. Poses are
//! served from a queue: in stream mode one record per queued pose (paced at
//! `rate_hz` if set, else as fast as the line takes them); a `B` (POINT)
//! answers with the next queued pose, or repeats the last one when the queue
//! is empty, as a bird reports its current pose. Every record put on the
//! wire is logged ([`FobEmulator::served`]) so tests can check that none was lost.
//!
//! A flock of two: with [`EmulatorConfig::witness_address`] a second bird
//! sits on the Flock of Birds Bus at that address, carrying a witness
//! receiver with its own queue ([`FobEmulator::push_witness_poses`]). It
//! answers FBB AUTO-CONFIG, GROUP MODE, FLOCK SYSTEM STATUS and commands
//! addressed to it with RS232 TO FBB; with GROUP MODE on, every record ends
//! with its bird's FBB address and both birds stream (one record each per
//! tick), as a real flock does.

use super::codec::{
    Command, CommandDecoder, Hemisphere, PositionRange, Reading, RecordFormat, RecordLayout,
    RotationConvention, param,
};
use crate::core::pose::Pose;
use serialport::{SerialPort, TTYPort};
use std::collections::VecDeque;
use std::io::{Read, Write};
use std::sync::mpsc::{Receiver, Sender, channel};
use std::sync::{Arc, Condvar, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// Misbehaviour to inject.
#[derive(Debug, Clone, PartialEq)]
pub enum Fault {
    /// Send these bytes before the next record.
    Garbage(Vec<u8>),
    /// Stop streaming (as if the stream were lost) until the next `@`.
    Silence,
    /// Ignore every command and send nothing until [`Fault::Unmute`], which
    /// brings the bird back in point mode.
    Mute,
    Unmute,
    /// Set the ERROR CODE and stop streaming (a bird halting on an error);
    /// the code is cleared when examined.
    Error(u8),
    /// Close the pseudo-terminal and stop the emulator.
    ClosePort,
}

/// Settings of the emulated bird.
#[derive(Debug, Clone, PartialEq)]
pub struct EmulatorConfig {
    /// Range the bird scales positions for (the driver's POSITION SCALING
    /// command changes it, as on a real bird).
    pub range: PositionRange,
    pub rotation: RotationConvention,
    /// Stream pacing; `None` = as fast as the line takes records.
    pub rate_hz: Option<f64>,
    /// Point mode like a real bird: it measures at this rate (one queued
    /// pose per measurement, from the first `B` after poses were queued)
    /// and `B` answers the latest measurement, so polling faster returns
    /// the same measurement again. Also what MEASUREMENT RATE COUNT reports
    /// (CRYSTAL SPEED 25 MHz). `None` = every `B` takes the next pose.
    pub measure_hz: Option<f64>,
    /// Software revision reported by `O 1`.
    pub revision: (u8, u8),
    /// FBB address of a second bird with a witness receiver (the master,
    /// address 1, carries the rod's receiver); `None`: a standalone bird.
    pub witness_address: Option<u8>,
}

impl Default for EmulatorConfig {
    fn default() -> Self {
        Self {
            range: PositionRange::Inches36,
            rotation: RotationConvention::default(),
            rate_hz: None,
            measure_hz: None,
            revision: (3, 67),
            witness_address: None,
        }
    }
}

/// What the emulator saw and did, shared with the test.
#[derive(Debug, Default)]
struct Shared {
    served: Vec<Pose>,
    served_witness: Vec<Pose>,
    commands: Vec<Command>,
    bad_commands: usize,
    hemisphere: Option<Hemisphere>,
    /// Hemisphere last set per FBB address.
    hemispheres: Vec<(u8, Hemisphere)>,
    /// Queued and not yet served, both birds together.
    queued: usize,
}

enum Control {
    Push(Vec<Pose>),
    PushWitness(Vec<Pose>),
    Fault(Fault),
    Stop,
}

/// A running emulator.
pub struct FobEmulator {
    path: String,
    tx: Sender<Control>,
    shared: Arc<(Mutex<Shared>, Condvar)>,
    join: Option<JoinHandle<()>>,
}

impl FobEmulator {
    /// Open a pseudo-terminal pair and start the bird.
    pub fn start(config: EmulatorConfig) -> std::io::Result<Self> {
        let (master, slave) = TTYPort::pair().map_err(std::io::Error::other)?;
        let path = slave
            .name()
            .ok_or_else(|| std::io::Error::other("pseudo-terminal has no name"))?;
        let (tx, rx) = channel();
        let shared = Arc::new((Mutex::new(Shared::default()), Condvar::new()));
        let sh = shared.clone();
        let join = std::thread::Builder::new()
            .name("fob emulator".into())
            .spawn(move || {
                let mut bird = Bird::new(config, master, slave, sh);
                bird.run(rx);
            })?;
        Ok(Self {
            path,
            tx,
            shared,
            join: Some(join),
        })
    }

    /// Path of the port the driver opens.
    pub fn path(&self) -> &str {
        &self.path
    }

    /// Queue poses (receiver in transmitter, mm) to serve.
    pub fn push_poses(&self, poses: impl IntoIterator<Item = Pose>) {
        let v: Vec<Pose> = poses.into_iter().collect();
        if let Ok(mut s) = self.shared.0.lock() {
            s.queued += v.len();
        }
        let _ = self.tx.send(Control::Push(v));
    }

    /// Queue poses for the witness bird (its receiver in the transmitter).
    pub fn push_witness_poses(&self, poses: impl IntoIterator<Item = Pose>) {
        let v: Vec<Pose> = poses.into_iter().collect();
        if let Ok(mut s) = self.shared.0.lock() {
            s.queued += v.len();
        }
        let _ = self.tx.send(Control::PushWitness(v));
    }

    /// Poses of every witness record put on the wire so far, in order.
    pub fn served_witness(&self) -> Vec<Pose> {
        self.shared
            .0
            .lock()
            .map(|s| s.served_witness.clone())
            .unwrap_or_default()
    }

    /// Hemisphere last set for the bird at FBB address `address`.
    pub fn hemisphere_of(&self, address: u8) -> Option<Hemisphere> {
        self.shared.0.lock().ok().and_then(|s| {
            s.hemispheres
                .iter()
                .rev()
                .find(|(a, _)| *a == address)
                .map(|(_, h)| *h)
        })
    }

    pub fn inject(&self, fault: Fault) {
        let _ = self.tx.send(Control::Fault(fault));
    }

    /// Poses of every record put on the wire so far, in order.
    pub fn served(&self) -> Vec<Pose> {
        self.shared.0.lock().map(|s| s.served.clone()).unwrap_or_default()
    }

    /// Commands received so far (valid ones), in order.
    pub fn commands(&self) -> Vec<Command> {
        self.shared
            .0
            .lock()
            .map(|s| s.commands.clone())
            .unwrap_or_default()
    }

    /// Number of bytes/commands the emulator could not parse.
    pub fn bad_commands(&self) -> usize {
        self.shared.0.lock().map(|s| s.bad_commands).unwrap_or_default()
    }

    /// Hemisphere last set by the host.
    pub fn hemisphere(&self) -> Option<Hemisphere> {
        self.shared.0.lock().ok().and_then(|s| s.hemisphere)
    }

    /// Poses queued and not yet served.
    pub fn queued(&self) -> usize {
        self.shared.0.lock().map(|s| s.queued).unwrap_or_default()
    }

    /// Wait until at least `n` records were served, or `timeout` passes
    /// (an upper bound, not a delay). True if reached.
    pub fn wait_served(&self, n: usize, timeout: Duration) -> bool {
        let (m, cv) = &*self.shared;
        let Ok(guard) = m.lock() else { return false };
        cv.wait_timeout_while(guard, timeout, |s| s.served.len() < n)
            .map(|(g, _)| g.served.len() >= n)
            .unwrap_or(false)
    }

    /// Wait until every queued pose has been served.
    pub fn wait_queue_empty(&self, timeout: Duration) -> bool {
        let (m, cv) = &*self.shared;
        let Ok(guard) = m.lock() else { return false };
        cv.wait_timeout_while(guard, timeout, |s| s.queued > 0)
            .map(|(g, _)| g.queued == 0)
            .unwrap_or(false)
    }
}

impl Drop for FobEmulator {
    fn drop(&mut self) {
        let _ = self.tx.send(Control::Stop);
        if let Some(j) = self.join.take() {
            let _ = j.join();
        }
    }
}

struct Bird {
    config: EmulatorConfig,
    master: Option<TTYPort>,
    _slave: Option<TTYPort>,
    shared: Arc<(Mutex<Shared>, Condvar)>,
    decoder: CommandDecoder,
    queue: VecDeque<Pose>,
    last: Pose,
    /// The witness bird's queue and last pose.
    witness_queue: VecDeque<Pose>,
    witness_last: Pose,
    /// GROUP MODE on: records end with their bird's address, both stream.
    group_mode: bool,
    /// FBB address the next command goes to (RS232 TO FBB), else the master.
    target: Option<u8>,
    streaming: bool,
    muted: bool,
    format: Option<RecordFormat>,
    error_code: u8,
    garbage: Vec<u8>,
    next_due: Instant,
    /// Point-mode measurement clock: start and measurements taken.
    measure_t0: Option<Instant>,
    measured: u64,
}

impl Bird {
    fn new(
        config: EmulatorConfig,
        master: TTYPort,
        slave: TTYPort,
        shared: Arc<(Mutex<Shared>, Condvar)>,
    ) -> Self {
        Self {
            config,
            master: Some(master),
            _slave: Some(slave),
            shared,
            decoder: CommandDecoder::new(),
            queue: VecDeque::new(),
            last: Pose::identity(),
            witness_queue: VecDeque::new(),
            witness_last: Pose::identity(),
            group_mode: false,
            target: None,
            streaming: false,
            muted: false,
            format: None,
            error_code: 0,
            garbage: Vec::new(),
            next_due: Instant::now(),
            measure_t0: None,
            measured: 0,
        }
    }

    fn run(&mut self, rx: Receiver<Control>) {
        let mut buf = [0u8; 256];
        loop {
            loop {
                match rx.try_recv() {
                    Ok(Control::Push(v)) => self.queue.extend(v),
                    Ok(Control::PushWitness(v)) => self.witness_queue.extend(v),
                    Ok(Control::Fault(f)) => self.fault(f),
                    Ok(Control::Stop) | Err(std::sync::mpsc::TryRecvError::Disconnected) => return,
                    Err(std::sync::mpsc::TryRecvError::Empty) => break,
                }
            }
            let busy = self.streaming && !self.muted && self.has_queued();
            let Some(master) = self.master.as_mut() else {
                // Port closed: only wait for Stop.
                match rx.recv() {
                    Ok(Control::Stop) | Err(_) => return,
                    Ok(_) => continue,
                }
            };
            let wait = if busy {
                self.next_due
                    .saturating_duration_since(Instant::now())
                    .min(Duration::from_millis(5))
            } else {
                Duration::from_millis(5)
            };
            let _ = master.set_timeout(wait.max(Duration::from_micros(100)));
            match master.read(&mut buf) {
                Ok(n) if n > 0 => {
                    let cmds = self.decoder.push(&buf[..n]);
                    for c in cmds {
                        self.command(c);
                    }
                }
                _ => {}
            }
            if self.streaming && !self.muted && self.has_queued() && Instant::now() >= self.next_due {
                if let Some(p) = self.queue.pop_front() {
                    self.send_record(p, true);
                }
                if self.group_mode
                    && let Some(p) = self.witness_queue.pop_front()
                {
                    self.send_witness_record(p, true);
                }
                if let Some(hz) = self.config.rate_hz {
                    self.next_due = self.next_due.max(Instant::now() - Duration::from_millis(50))
                        + Duration::from_secs_f64(1.0 / hz.max(1e-3));
                }
            }
        }
    }

    fn fault(&mut self, f: Fault) {
        match f {
            Fault::Garbage(g) => self.garbage.extend(g),
            Fault::Silence => self.streaming = false,
            Fault::Mute => self.muted = true,
            Fault::Unmute => {
                // Back from a hang in point mode, as after a reset.
                self.muted = false;
                self.streaming = false;
            }
            Fault::Error(code) => {
                self.error_code = code;
                self.streaming = false;
            }
            Fault::ClosePort => {
                self.master = None;
                self._slave = None;
            }
        }
    }

    fn command(&mut self, c: Result<Command, super::codec::CommandError>) {
        if self.muted {
            return;
        }
        let c = match c {
            Ok(c) => c,
            Err(_) => {
                self.error_code = 6;
                if let Ok(mut s) = self.shared.0.lock() {
                    s.bad_commands += 1;
                }
                return;
            }
        };
        if let Ok(mut s) = self.shared.0.lock() {
            s.commands.push(c.clone());
        }
        // RS232 TO FBB addresses the command after it; others go to the master
        if let Command::ToFbb(a) = c {
            self.target = Some(a);
            return;
        }
        let target = self.target.take().unwrap_or(1);
        if target != 1 && Some(target) != self.config.witness_address {
            // no bird there: a real master reports an FBB error
            self.error_code = 13;
            return;
        }
        match c {
            Command::Point => {
                self.streaming = false;
                if let Some(hz) = self.config.measure_hz {
                    self.measure(hz);
                    self.send_record(self.last, false);
                    return;
                }
                match self.queue.pop_front() {
                    Some(p) => self.send_record(p, true),
                    None => self.send_record(self.last, false),
                }
                if self.group_mode && self.config.witness_address.is_some() {
                    match self.witness_queue.pop_front() {
                        Some(p) => self.send_witness_record(p, true),
                        None => self.send_witness_record(self.witness_last, false),
                    }
                }
            }
            Command::Stream => {
                self.streaming = true;
                self.next_due = Instant::now();
            }
            Command::Format(f) => {
                self.streaming = false;
                self.format = Some(f);
                if f != RecordFormat::PositionQuaternion {
                    // Only POSITION/QUATERNION is emulated.
                    self.error_code = 6;
                }
            }
            Command::Examine(p) => {
                self.streaming = false;
                let reply = self.examine(p);
                self.write(&reply);
            }
            Command::Change { parameter, data } => {
                if parameter == param::GROUP_MODE {
                    self.group_mode = data.first() == Some(&1);
                }
                if parameter == param::POSITION_SCALING {
                    self.config.range = match data.first() {
                        Some(1) => PositionRange::Inches72,
                        _ => PositionRange::Inches36,
                    };
                }
            }
            Command::Hemisphere(h) => {
                if let Ok(mut s) = self.shared.0.lock() {
                    if target == 1 {
                        s.hemisphere = Some(h);
                    }
                    s.hemispheres.push((target, h));
                }
            }
            Command::Run | Command::Sleep | Command::FbbReset | Command::ToFbb(_) => {}
        }
    }

    /// Take the measurements due by now (one queued pose each) into `last`.
    fn measure(&mut self, hz: f64) {
        let now = Instant::now();
        if self.queue.is_empty() {
            // idle: the clock restarts with the next poses
            self.measure_t0 = None;
            return;
        }
        let t0 = *self.measure_t0.get_or_insert_with(|| {
            self.measured = 0;
            now
        });
        let due = (now.duration_since(t0).as_secs_f64() * hz) as u64 + 1;
        while self.measured < due {
            let Some(p) = self.queue.pop_front() else { break };
            self.last = p;
            self.measured += 1;
            if let Ok(mut s) = self.shared.0.lock() {
                s.queued = s.queued.saturating_sub(1);
            }
        }
        self.shared.1.notify_all();
    }

    fn examine(&mut self, p: u8) -> Vec<u8> {
        let (n, _) = super::codec::parameter_len(p).unwrap_or((1, 1));
        let mut v = vec![0u8; n];
        match p {
            param::SOFTWARE_REVISION => {
                v[0] = self.config.revision.0;
                v[1] = self.config.revision.1;
            }
            param::ERROR_CODE => {
                v[0] = std::mem::take(&mut self.error_code);
            }
            param::EXPANDED_ERROR_CODE => {
                v[0] = std::mem::take(&mut self.error_code);
            }
            param::POSITION_SCALING => {
                v[0] = u8::from(self.config.range == PositionRange::Inches72);
            }
            param::CRYSTAL_SPEED => v[0] = 25,
            param::FLOCK_SYSTEM_STATUS => {
                // accessible, running, with a receiver: the master and the witness bird
                for (a, byte) in (1u8..).zip(v.iter_mut()) {
                    if a == 1 || Some(a) == self.config.witness_address {
                        *byte = 0x80 | 0x40 | 0x20;
                    }
                }
            }
            param::MEASUREMENT_RATE_COUNT => {
                // invert rate = 1000 / (4 (n 8 / c) / 1000 + 0.3) for c = 25 MHz
                let hz = self.config.measure_hz.unwrap_or(103.3);
                let n = ((1000.0 / hz - 0.3) * 1000.0 * 25.0 / 32.0)
                    .round()
                    .clamp(0.0, 65535.0) as u16;
                v[..2].copy_from_slice(&n.to_le_bytes());
            }
            _ => {}
        }
        v
    }

    /// Poses queued for a bird that streams.
    fn has_queued(&self) -> bool {
        !self.queue.is_empty() || (self.group_mode && !self.witness_queue.is_empty())
    }

    fn layout(&self) -> RecordLayout {
        RecordLayout {
            button: false,
            group: self.group_mode,
        }
    }

    /// Put one record of the master (the rod's receiver) on the wire,
    /// after any pending garbage, and log it.
    fn send_record(&mut self, p: Pose, from_queue: bool) {
        let garbage = std::mem::take(&mut self.garbage);
        if !garbage.is_empty() {
            self.write(&garbage);
        }
        if self.send_bird_record(1, p, from_queue) {
            self.last = p;
        }
    }

    /// The witness bird's record (group mode), logged as such.
    fn send_witness_record(&mut self, p: Pose, from_queue: bool) {
        if let Some(address) = self.config.witness_address
            && self.send_bird_record(address, p, from_queue)
        {
            self.witness_last = p;
        }
    }

    /// Encode `p` as a record of the bird at `address` (the address byte
    /// only in group mode), log it as served (before writing: the driver
    /// may decode it before we return) and write it. False when the pose
    /// has no record (out of range): nothing is written.
    fn send_bird_record(&mut self, address: u8, p: Pose, from_queue: bool) -> bool {
        let reading = Reading::from_pose(&p, self.config.rotation);
        let record = reading.to_record(self.config.range);
        let (m, cv) = &*self.shared;
        if let Ok(mut s) = m.lock() {
            if record.is_ok() {
                if address == 1 {
                    s.served.push(p);
                } else {
                    s.served_witness.push(p);
                }
            }
            if from_queue {
                s.queued = s.queued.saturating_sub(1);
            }
        }
        cv.notify_all();
        let Ok(mut record) = record else {
            return false;
        };
        record.address = Some(address);
        self.write(&record.encode(self.layout()));
        true
    }

    fn write(&mut self, bytes: &[u8]) {
        let Some(master) = self.master.as_mut() else {
            return;
        };
        let _ = master.set_timeout(Duration::from_millis(500));
        let mut rest = bytes;
        let deadline = Instant::now() + Duration::from_secs(5);
        while !rest.is_empty() && Instant::now() < deadline {
            match master.write(rest) {
                Ok(n) => rest = rest.get(n..).unwrap_or_default(),
                Err(e) if e.kind() == std::io::ErrorKind::TimedOut => {}
                Err(_) => return,
            }
        }
    }
}
