//! An NDI Combined API device emulator on a pseudo-terminal, for tests and
//! demos: it answers the initialisation sequence (INIT, COMM, PHSR, PHRQ,
//! PVWR, PINIT, PENA, TSTART/TSTOP) and serves BX/TX replies with the poses
//! it is given, with injectable failure modes (bad CRC, ERROR replies,
//! garbage bytes, silence, the port closing, dropped frames).
//!
//! Tools are "slots": first the wired handles (0x01, 0x02, ... present at
//! power-up, like Aurora sensors), then the passive handles in the order
//! they were requested with PHRQ (0x0A, 0x0B, ...). Every tracking command
//! serves the next frame (or, with [`EmulatorOptions::frame_times_s`], the
//! frame due at the current time); after the last frame the last one is
//! repeated with the same frame number.

use super::codec::{self, Command, HandleRecord, HandleState, TrackingReply, Transform, port_status};
use crate::core::pose::{Pose, pose_to_parts};
use crate::core::sample::{Device, Recording, Tool};
use serialport::{SerialPort, TTYPort};
use std::collections::BTreeMap;
use std::io::{ErrorKind, Read, Write};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// What one tool slot shows in one frame.
#[derive(Debug, Clone, PartialEq)]
pub enum EmulatedPose {
    Visible(Pose),
    /// Seen, but outside the characterised volume (port status 0x40).
    OutOfVolume(Pose),
    Missing,
    Disabled,
}

/// A failure to inject at a given tracking command (0-based count of
/// BX/TX commands answered while tracking).
#[derive(Debug, Clone, PartialEq)]
pub enum Fault {
    /// Send the reply with a corrupted CRC (the frame is consumed).
    BadCrc,
    /// Send a BX reply with a corrupted header CRC (the frame is consumed;
    /// for TX the same as [`Fault::BadCrc`]).
    BadHeaderCrc,
    /// Answer `ERRORxx` instead (the frame is not consumed).
    Error(u8),
    /// Send these bytes before the reply.
    Garbage(Vec<u8>),
    /// Ignore this and every command for a while.
    Silent(Duration),
    /// Never answer again (the port stays open).
    SilentForever,
    /// Close the pseudo-terminal (like unplugging the device).
    ClosePort,
    /// Skip this many frames before serving (a drop on the device side).
    SkipFrames(u32),
}

/// How the emulated device behaves.
#[derive(Debug, Clone, Default)]
pub struct EmulatorOptions {
    /// Wired handles present at power-up (Aurora sensors).
    pub wired_handles: usize,
    /// Frames, each a pose per slot (missing slots are reported MISSING).
    pub frames: Vec<Vec<EmulatedPose>>,
    /// Faults by tracking-command index.
    pub faults: Vec<(usize, Fault)>,
    /// Frame number of frame 0.
    pub first_frame: u32,
    /// If set, frame `i` becomes current `frame_times_s[i]` seconds after
    /// TSTART (or after `origin`) for a real-time replay; before frame 0 is
    /// due every tool is reported MISSING with frame number
    /// `first_frame - 1`. Otherwise every poll serves the next frame.
    pub frame_times_s: Option<Vec<f64>>,
    /// Shared time origin of `frame_times_s`, so several emulators replay
    /// one session in step.
    pub origin: Option<Instant>,
    /// COMM to a faster rate than this answers ERROR06.
    pub max_baud: Option<u32>,
    /// RMS error reported with every transform.
    pub rms_error: f64,
}

/// What the emulator saw and sent.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct EmulatorLog {
    /// Every command line received (without its CR).
    pub commands: Vec<String>,
    /// Tracking replies that went out intact, in order.
    pub delivered: Vec<TrackingReply>,
    /// SROM image per passive handle as uploaded with PVWR.
    pub roms: BTreeMap<u8, Vec<u8>>,
    /// Host rate requested by the last accepted COMM.
    pub baud: u32,
    /// Number of INIT commands accepted.
    pub inits: usize,
    /// Whether the emulated port has been closed.
    pub closed: bool,
}

/// A running emulator; dropping it closes the pseudo-terminal.
pub struct Emulator {
    path: String,
    log: Arc<Mutex<EmulatorLog>>,
    stop: Arc<AtomicBool>,
    join: Option<JoinHandle<()>>,
}

impl Emulator {
    /// Open a pseudo-terminal pair and serve on its master side.
    pub fn start(options: EmulatorOptions) -> std::io::Result<Emulator> {
        let (mut master, slave) = TTYPort::pair().map_err(std::io::Error::other)?;
        // The master must not leak into child processes (another test's
        // `emcal` would keep the device "plugged in" after ClosePort).
        set_cloexec(&master)?;
        set_cloexec(&slave)?;
        let path = slave
            .name()
            .ok_or_else(|| std::io::Error::other("pseudo-terminal has no name"))?;
        master
            .set_timeout(Duration::from_millis(10))
            .map_err(std::io::Error::other)?;
        let log = Arc::new(Mutex::new(EmulatorLog {
            baud: 9600,
            ..EmulatorLog::default()
        }));
        let stop = Arc::new(AtomicBool::new(false));
        let (log_t, stop_t) = (log.clone(), stop.clone());
        let join = std::thread::Builder::new()
            .name("ndi emulator".into())
            .spawn(move || {
                // Keep the slave open so the master never sees a hang-up
                // while the driver closes and reopens the port.
                let _slave = slave;
                let mut dev = DeviceState::new(options);
                serve(&mut master, &mut dev, &log_t, &stop_t);
                if let Ok(mut l) = log_t.lock() {
                    l.closed = true;
                }
            })?;
        Ok(Emulator {
            path,
            log,
            stop,
            join: Some(join),
        })
    }

    /// Path of the device side (open this as the serial port).
    pub fn path(&self) -> &str {
        &self.path
    }

    /// A copy of the log so far.
    pub fn log(&self) -> EmulatorLog {
        self.log.lock().map(|l| l.clone()).unwrap_or_default()
    }

    /// Stop serving, close the port and return the log.
    pub fn stop(mut self) -> EmulatorLog {
        self.shut();
        self.log()
    }

    fn shut(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(j) = self.join.take() {
            let _ = j.join();
        }
    }
}

impl Drop for Emulator {
    fn drop(&mut self) {
        self.shut();
    }
}

fn set_cloexec(port: &TTYPort) -> std::io::Result<()> {
    use std::os::fd::AsRawFd;
    let fd = port.as_raw_fd();
    // SAFETY: fcntl on a descriptor we own; no memory is passed.
    let flags = unsafe { libc::fcntl(fd, libc::F_GETFD) };
    if flags < 0 || unsafe { libc::fcntl(fd, libc::F_SETFD, flags | libc::FD_CLOEXEC) } < 0 {
        return Err(std::io::Error::last_os_error());
    }
    Ok(())
}

/// Frames for one device of a recording: samples with the same timestamp
/// form one frame; `slot_tools` gives the tool of each slot. Returns the
/// frame times relative to the first and the frames.
pub fn frames_from_recording(
    recording: &Recording,
    device: Device,
    slot_tools: &[Tool],
) -> (Vec<f64>, Vec<Vec<EmulatedPose>>) {
    let mut times: Vec<f64> = Vec::new();
    let mut frames: Vec<Vec<EmulatedPose>> = Vec::new();
    let mut filled: Vec<bool> = Vec::new();
    for s in recording.samples.iter().filter(|s| s.device == device) {
        let Some(slot) = slot_tools.iter().position(|t| *t == s.tool) else {
            continue;
        };
        let same_time = times.last().is_some_and(|t| (s.t_host_s - t).abs() < 1e-9);
        if !same_time || filled.get(slot).copied().unwrap_or(true) {
            times.push(s.t_host_s);
            frames.push(vec![EmulatedPose::Missing; slot_tools.len()]);
            filled = vec![false; slot_tools.len()];
        }
        if let (Some(f), Some(done)) = (frames.last_mut(), filled.get_mut(slot)) {
            f[slot] = if s.valid {
                EmulatedPose::Visible(s.tool_in_device)
            } else {
                EmulatedPose::Missing
            };
            *done = true;
        }
    }
    let t0 = times.first().copied().unwrap_or(0.0);
    (times.into_iter().map(|t| t - t0).collect(), frames)
}

#[derive(Debug, Clone)]
struct HandleSlot {
    slot: usize,
    wired: bool,
    rom: Vec<u8>,
    rom_written: bool,
    initialized: bool,
    enabled: bool,
}

struct DeviceState {
    options: EmulatorOptions,
    initialized: bool,
    tracking: bool,
    handles: BTreeMap<u8, HandleSlot>,
    next_passive: u8,
    tracking_index: usize,
    frame_index: usize,
    started: Option<Instant>,
    silent_until: Option<Instant>,
    silent_forever: bool,
}

/// What to do after a command.
enum Action {
    Reply(Vec<u8>),
    Nothing,
    Close,
}

impl DeviceState {
    fn new(options: EmulatorOptions) -> Self {
        let mut s = DeviceState {
            options,
            initialized: false,
            tracking: false,
            handles: BTreeMap::new(),
            next_passive: 0x0A,
            tracking_index: 0,
            frame_index: 0,
            started: None,
            silent_until: None,
            silent_forever: false,
        };
        s.reset_handles();
        s
    }

    fn reset_handles(&mut self) {
        self.handles.clear();
        for i in 0..self.options.wired_handles {
            self.handles.insert(
                (i + 1) as u8,
                HandleSlot {
                    slot: i,
                    wired: true,
                    rom: Vec::new(),
                    rom_written: false,
                    initialized: false,
                    enabled: false,
                },
            );
        }
        self.next_passive = 0x0A;
    }

    fn silent(&mut self) -> bool {
        if self.silent_forever {
            return true;
        }
        match self.silent_until {
            Some(t) if Instant::now() < t => true,
            Some(_) => {
                self.silent_until = None;
                false
            }
            None => false,
        }
    }

    fn handle(&mut self, line: &[u8], log: &Mutex<EmulatorLog>) -> Action {
        if let Ok(mut l) = log.lock() {
            l.commands.push(String::from_utf8_lossy(line).into_owned());
        }
        if self.silent() {
            return Action::Nothing;
        }
        let ok = || Action::Reply(codec::encode_text_reply("OKAY"));
        let err = |code: u8| Action::Reply(codec::encode_text_reply(&format!("ERROR{code:02X}")));
        let cmd = match Command::decode(line) {
            Ok(c) => c,
            Err(e) => return err(e.error_code()),
        };
        if !self.initialized && cmd != Command::Init {
            return err(0x10);
        }
        match cmd {
            Command::Init => {
                self.initialized = true;
                self.tracking = false;
                self.reset_handles();
                if let Ok(mut l) = log.lock() {
                    l.inits += 1;
                    l.roms.clear();
                }
                ok()
            }
            Command::Comm { baud, .. } => {
                if self.options.max_baud.is_some_and(|m| baud.rate() > m) {
                    return err(0x06);
                }
                if let Ok(mut l) = log.lock() {
                    l.baud = baud.rate();
                }
                ok()
            }
            Command::Phsr(filter) => {
                let list: Vec<(u8, u16)> = self
                    .handles
                    .iter()
                    .filter(|(_, h)| {
                        let occupied = h.wired || h.rom_written;
                        match filter {
                            codec::phsr::TO_FREE => false,
                            codec::phsr::TO_INIT => occupied && !h.initialized,
                            codec::phsr::TO_ENABLE => h.initialized && !h.enabled,
                            codec::phsr::ENABLED => h.enabled,
                            _ => true,
                        }
                    })
                    .map(|(n, h)| {
                        let status = u16::from(h.wired || h.rom_written)
                            | if h.initialized { 0x10 } else { 0 }
                            | if h.enabled { 0x20 } else { 0 };
                        (*n, status)
                    })
                    .collect();
                Action::Reply(codec::encode_text_reply(&codec::encode_phsr(&list)))
            }
            Command::Phrq => {
                if self.next_passive > 0x12 {
                    return err(0x2D);
                }
                let h = self.next_passive;
                self.next_passive += 1;
                let slot = self.options.wired_handles + usize::from(h - 0x0A);
                self.handles.insert(
                    h,
                    HandleSlot {
                        slot,
                        wired: false,
                        rom: vec![0; codec::ROM_IMAGE_BYTES],
                        rom_written: false,
                        initialized: false,
                        enabled: false,
                    },
                );
                Action::Reply(codec::encode_text_reply(&format!("{h:02X}")))
            }
            Command::Phf(h) => match self.handles.get(&h) {
                Some(s) if !s.wired => {
                    self.handles.remove(&h);
                    ok()
                }
                Some(_) => ok(),
                None => err(0x2B),
            },
            Command::Pvwr {
                handle,
                address,
                data,
            } => {
                let Some(h) = self.handles.get_mut(&handle) else {
                    return err(0x2B);
                };
                let at = usize::from(address);
                let Some(dst) = h.rom.get_mut(at..at + data.len()) else {
                    return err(0x23);
                };
                dst.copy_from_slice(&data);
                h.rom_written = true;
                let rom = h.rom.clone();
                if let Ok(mut l) = log.lock() {
                    l.roms.insert(handle, rom);
                }
                ok()
            }
            Command::Pinit(handle) => match self.handles.get_mut(&handle) {
                None => err(0x2B),
                Some(h) if !h.wired && !h.rom_written => err(0x0D),
                Some(_) if self.tracking => err(0x0C),
                Some(h) => {
                    h.initialized = true;
                    ok()
                }
            },
            Command::Pena(handle, _) => match self.handles.get_mut(&handle) {
                None => err(0x2B),
                Some(h) if !h.initialized => err(0x0E),
                Some(h) => {
                    h.enabled = true;
                    ok()
                }
            },
            Command::Tstart => {
                if self.tracking {
                    return err(0x0C);
                }
                self.tracking = true;
                self.started = Some(Instant::now());
                ok()
            }
            Command::Tstop => {
                self.tracking = false;
                ok()
            }
            Command::Tx(option) | Command::Bx(option) => {
                if !self.tracking {
                    return err(0x0C);
                }
                let binary = matches!(cmd, Command::Bx(_));
                self.tracking_reply(binary, option, log)
            }
        }
    }

    fn tracking_reply(&mut self, binary: bool, option: u16, log: &Mutex<EmulatorLog>) -> Action {
        let index = self.tracking_index;
        self.tracking_index += 1;
        let faults: Vec<Fault> = self
            .options
            .faults
            .iter()
            .filter(|(i, _)| *i == index)
            .map(|(_, f)| f.clone())
            .collect();
        let mut prefix = Vec::new();
        let mut corrupt = false;
        let mut corrupt_header = false;
        for f in &faults {
            match f {
                Fault::Error(code) => {
                    return Action::Reply(codec::encode_text_reply(&format!("ERROR{code:02X}")));
                }
                Fault::Silent(d) => {
                    self.silent_until = Some(Instant::now() + *d);
                    return Action::Nothing;
                }
                Fault::SilentForever => {
                    self.silent_forever = true;
                    return Action::Nothing;
                }
                Fault::ClosePort => return Action::Close,
                Fault::SkipFrames(n) => self.frame_index += *n as usize,
                Fault::Garbage(g) => prefix.extend_from_slice(g),
                Fault::BadCrc => corrupt = true,
                Fault::BadHeaderCrc => corrupt_header = true,
            }
        }
        let n_frames = self.options.frames.len();
        let mut pre_roll = false;
        let idx = match (&self.options.frame_times_s, self.options.origin.or(self.started)) {
            (Some(times), Some(t0)) => {
                let el = Instant::now().saturating_duration_since(t0).as_secs_f64();
                match times.iter().rposition(|t| *t <= el) {
                    Some(i) => i,
                    None => {
                        pre_roll = true;
                        0
                    }
                }
            }
            _ => self.frame_index,
        };
        let idx = idx.min(n_frames.saturating_sub(1));
        if self.options.frame_times_s.is_none() {
            // Past the end the last frame is repeated with its frame number.
            self.frame_index = (self.frame_index + 1).min(n_frames);
        }
        let (frame_number, frame) = if pre_roll {
            (self.options.first_frame.wrapping_sub(1), None)
        } else {
            (
                self.options.first_frame.wrapping_add(idx as u32),
                self.options.frames.get(idx),
            )
        };
        let report_oov = option & codec::OPTION_OUT_OF_VOLUME != 0;
        let base = port_status::TOOL_IN_PORT | port_status::INITIALIZED | port_status::ENABLED;
        let handles: Vec<HandleRecord> = self
            .handles
            .iter()
            .filter(|(_, h)| h.enabled)
            .map(|(n, h)| {
                let pose = frame
                    .and_then(|f| f.get(h.slot))
                    .cloned()
                    .unwrap_or(EmulatedPose::Missing);
                let transform = |p: &Pose| {
                    let (t, q) = pose_to_parts(p);
                    Transform {
                        q_wxyz: q,
                        translation_mm: t,
                        error: self.options.rms_error,
                    }
                };
                let (state, status) = match &pose {
                    EmulatedPose::Visible(p) => (HandleState::Valid(transform(p)), base),
                    EmulatedPose::OutOfVolume(p) if report_oov => (
                        HandleState::Valid(transform(p)),
                        base | port_status::OUT_OF_VOLUME,
                    ),
                    EmulatedPose::OutOfVolume(_) => (HandleState::Missing, base | port_status::OUT_OF_VOLUME),
                    EmulatedPose::Missing => (HandleState::Missing, base),
                    EmulatedPose::Disabled => (HandleState::Disabled, 0),
                };
                let disabled = matches!(state, HandleState::Disabled);
                HandleRecord {
                    handle: *n,
                    state,
                    port_status: status,
                    frame: if disabled { None } else { Some(frame_number) },
                }
            })
            .collect();
        let reply = TrackingReply {
            handles,
            system_status: 0,
        };
        let mut bytes = if binary {
            codec::encode_binary_reply(&codec::encode_bx_body(&reply))
        } else {
            codec::encode_text_reply(&codec::encode_tx_payload(&reply))
        };
        if corrupt_header && binary && bytes.len() > 4 {
            bytes[4] ^= 0x5A;
        } else if corrupt || corrupt_header {
            // Flip bits of the CRC (last two bytes for BX; a CRC digit for TX).
            let n = bytes.len();
            if binary {
                if let Some(b) = bytes.last_mut() {
                    *b ^= 0x5A;
                }
            } else if n >= 2 {
                bytes[n - 2] = if bytes[n - 2] == b'0' { b'1' } else { b'0' };
            }
        } else if let Ok(mut l) = log.lock() {
            l.delivered.push(reply);
        }
        prefix.extend_from_slice(&bytes);
        Action::Reply(prefix)
    }
}

fn serve(master: &mut TTYPort, dev: &mut DeviceState, log: &Mutex<EmulatorLog>, stop: &AtomicBool) {
    let mut line: Vec<u8> = Vec::new();
    let mut buf = [0u8; 4096];
    while !stop.load(Ordering::Relaxed) {
        let n = match master.read(&mut buf) {
            Ok(n) => n,
            Err(e) if e.kind() == ErrorKind::TimedOut || e.kind() == ErrorKind::Interrupted => continue,
            Err(_) => return,
        };
        for &b in &buf[..n] {
            if b != codec::CR {
                if line.len() < 4096 {
                    line.push(b);
                }
                continue;
            }
            let cmd = std::mem::take(&mut line);
            match dev.handle(&cmd, log) {
                Action::Reply(bytes) => {
                    if master.write_all(&bytes).is_err() {
                        return;
                    }
                }
                Action::Nothing => {}
                Action::Close => return,
            }
        }
    }
}
