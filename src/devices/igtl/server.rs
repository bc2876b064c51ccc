//! OpenIGTLink server that streams corrected receiver poses to any number of
//! clients (3D Slicer, PLUS, scripts) as TRANSFORM messages.
//!
//! - Binds 127.0.0.1 unless told otherwise.
//! - Each client has a bounded queue: a slow client loses its *oldest*
//!   messages (counted and logged), so memory stays bounded and fast
//!   clients are not held back. A client whose socket stays blocked past
//!   the write timeout is dropped.
//! - Header version per client, like PLUS: v1 until the client sends a
//!   header-version-2 message (3D Slicer does on connect), then v3 with
//!   metadata `TransformStatus` = `OK` and `CorrectionStatus` = `INSIDE` /
//!   `OUTSIDE`. Every client also gets a STATUS message (same device name)
//!   whenever the state changes: code 1 with subcode 1 / error name
//!   `INSIDE`, code 1 with subcode 0 / `OUTSIDE`, or code 13 ("device not
//!   ready") / `INVALID` while the EM sample is invalid (no TRANSFORM is sent
//!   for invalid samples, as PLUS does by default). v3 transforms also carry
//!   `expected_error_mm` (the model's expected error of the pose) when known.
//! - [`IgtlServer::publish_status`] sends a STATUS under another device name
//!   (`serve`'s stale-calibration alarm) to every client, and to clients
//!   that connect later with their first pose.
//! - Header version per client is raised from the header of *any* message
//!   the client sends (as PLUS does), whether emcal decodes its type or not.
//! - Incoming messages are decoded with a size cap (64 KiB by default); a
//!   client that declares a bigger body, or sends bytes that are not
//!   OpenIGTLink, is logged and disconnected. `GET_TRANS` gets the latest
//!   transform, `GET_STATUS` the current state, `STT_TDATA` a refusal.
//!
//! Limits that keep misbehaving clients from starving the others (defaults
//! in [`ServerOptions::default`]):
//! - at most `max_clients` (16) at once; a client is registered before its
//!   threads start, so one that closes at once frees its slot at once
//!   (no leak however fast clients connect and close);
//! - a message a client has started must be complete within
//!   `request_timeout` (5 s), else the client is dropped (slowloris);
//! - a client whose socket accepts nothing for `write_timeout` (5 s) is
//!   dropped; its kernel send buffer is limited to [`SEND_BUFFER_BYTES`] so
//!   a client that never reads shows up within seconds, not minutes;
//! - when every slot is taken, a newcomer evicts a *stalled* client (one in
//!   the middle of a message for over [`STALL_AFTER`], or with over
//!   [`STALLED_BACKLOG_BYTES`] unread or over half its queue waiting), the
//!   most stalled first; if every client is healthy the newcomer is refused.
//!   An idle client that reads what it is sent (3D Slicer) is healthy.
//! - connection log lines are rate-limited per kind (a few per second,
//!   with counts of what was held back).

use super::codec::{Body, Decoder, HeaderVersion, Message, STATUS_OK, Status, Timestamp, Transform};
use crate::core::pose::Pose;
use std::collections::VecDeque;
use std::io::{ErrorKind, Read, Write};
use std::net::{Shutdown, SocketAddr, TcpListener, TcpStream};
use std::sync::atomic::{AtomicBool, AtomicU8, AtomicU64, Ordering};
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// Kernel send buffer asked for each client socket (the kernel doubles it).
pub const SEND_BUFFER_BYTES: usize = 64 * 1024;
/// A client this far into a message without finishing it is stalled.
pub const STALL_AFTER: Duration = Duration::from_secs(1);
/// A client with this many bytes sent but not yet read by it is stalled.
pub const STALLED_BACKLOG_BYTES: usize = 32 * 1024;

/// emcal's default serving port (PLUS uses 18944, so emcal can sit beside it).
pub const DEFAULT_SERVE_PORT: u16 = 18945;

/// Where log lines go.
pub type LogFn = Arc<dyn Fn(&str) + Send + Sync>;

/// Which header version clients get.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum VersionPolicy {
    /// v1 until the client sends a v2 message (default, like PLUS).
    #[default]
    Auto,
    /// Always v1 (no metadata).
    V1,
    /// Always v3 with metadata.
    V2,
}

/// Server settings.
#[derive(Clone)]
pub struct ServerOptions {
    pub bind: SocketAddr,
    /// Name of the TRANSFORM (and STATUS) messages. DEVICE_NAME holds 20
    /// bytes: a longer name is truncated there and sent whole as v3
    /// metadata `IGTL_DEVICE_NAME`, as PLUS does.
    pub device_name: String,
    pub version: VersionPolicy,
    /// Messages queued per client before the oldest are dropped.
    pub queue_capacity: usize,
    /// Largest incoming message body accepted from a client.
    pub max_incoming_body: usize,
    pub max_clients: usize,
    /// A client whose socket accepts nothing for this long is dropped.
    pub write_timeout: Duration,
    /// A message a client started sending must be complete within this.
    pub request_timeout: Duration,
    pub log: LogFn,
}

impl Default for ServerOptions {
    fn default() -> Self {
        ServerOptions {
            bind: SocketAddr::from(([127, 0, 0, 1], DEFAULT_SERVE_PORT)),
            device_name: "CorrectedReceiver".into(),
            version: VersionPolicy::Auto,
            queue_capacity: 256,
            max_incoming_body: 64 * 1024,
            max_clients: 16,
            write_timeout: Duration::from_secs(5),
            request_timeout: Duration::from_secs(5),
            log: Arc::new(|line: &str| eprintln!("emcal serve: {line}")),
        }
    }
}

/// One corrected pose to stream.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CorrectedPose {
    /// Time of the EM sample (seconds since the Unix epoch, or the
    /// recording's clock); becomes the OpenIGTLink time stamp.
    pub t_s: f64,
    /// False when the EM sample was invalid (nothing but a STATUS is sent).
    pub valid: bool,
    pub receiver_in_transmitter: Pose,
    /// The pose lies in the region the model was fitted on.
    pub inside: bool,
    /// The model's expected position error of this pose (mm; NaN when
    /// unknown): v3 metadata `expected_error_mm` when finite.
    pub expected_error_mm: f64,
}

/// A STATUS message under its own device name (e.g. `serve`'s
/// stale-calibration alarm): sent to every client when published, and to
/// a client that connects later with the next pose.
#[derive(Debug, Clone, PartialEq)]
pub struct NamedStatus {
    /// DEVICE_NAME (the first 20 bytes; v3 clients also get the whole name
    /// as IGTL_DEVICE_NAME).
    pub device_name: String,
    /// Time stamp (s, as [`CorrectedPose::t_s`]).
    pub t_s: f64,
    pub status: Status,
    /// v3 metadata (header-version-2 clients only).
    pub metadata: Vec<(String, String)>,
}

/// What a client is told about the stream.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum State {
    Inside = 1,
    Outside = 2,
    Invalid = 3,
}

/// A snapshot of one connected client.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ClientInfo {
    pub id: u64,
    pub peer: SocketAddr,
    /// Header version it receives (1 or 2).
    pub header_version: u16,
    pub messages_sent: u64,
    pub messages_dropped: u64,
    pub queued: usize,
}

type Bytes = Arc<[u8]>;

#[derive(Default)]
struct Queue {
    items: VecDeque<Bytes>,
    /// The writer holds messages it has taken but not finished writing.
    writing: bool,
}

struct Client {
    id: u64,
    peer: SocketAddr,
    stream: TcpStream,
    queue: Mutex<Queue>,
    ready: Condvar,
    version: AtomicU8,
    /// Last state announced (0 = none yet).
    state: AtomicU8,
    /// Generation of the last [`NamedStatus`] it was sent (0 = none).
    named_seen: AtomicU64,
    closed: AtomicBool,
    sent: AtomicU64,
    dropped: AtomicU64,
    /// Milliseconds since the server started at which the client began the
    /// message it has not finished (0 = none pending).
    partial_since_ms: AtomicU64,
    /// Same clock: when the queue last overflowed (0 = never).
    last_drop_ms: AtomicU64,
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|p| p.into_inner())
}

/// The latest messages, for `GET_` requests and new state changes.
#[derive(Default, Clone)]
struct Latest {
    transform: Option<(Bytes, Bytes)>,
    state: Option<State>,
    t_s: f64,
}

struct Shared {
    options: ServerOptions,
    clients: Mutex<Vec<Arc<Client>>>,
    /// Notified when clients come and go or a writer goes idle.
    changed: Condvar,
    latest: Mutex<Latest>,
    /// The latest [`NamedStatus`]: generation, v1 and v2 bytes.
    named: Mutex<Option<(u64, Bytes, Bytes)>>,
    stop: AtomicBool,
    next_id: AtomicU64,
    started: Instant,
    /// Rate limiter of the connection log.
    log_limit: Mutex<crate::devices::FaultLog>,
}

impl Shared {
    fn now_ms(&self) -> u64 {
        // +1 so that 0 can mean "none"
        self.started.elapsed().as_millis() as u64 + 1
    }

    /// A log line of `kind`, at most a few per second per kind.
    fn log(&self, kind: &'static str, line: impl FnOnce() -> String) {
        let mut out = Vec::new();
        lock(&self.log_limit).note(kind, line, &mut out);
        for l in out {
            (self.options.log)(&l);
        }
    }

    /// Write the counts of held-back lines whose window is over.
    fn flush_log(&self) {
        let mut out = Vec::new();
        lock(&self.log_limit).flush(&mut out);
        for l in out {
            (self.options.log)(&l);
        }
    }
}

/// A running server. Dropping it disconnects every client.
pub struct IgtlServer {
    shared: Arc<Shared>,
    local_addr: SocketAddr,
    accept: Option<JoinHandle<()>>,
}

impl IgtlServer {
    /// Bind and start accepting clients.
    pub fn bind(options: ServerOptions) -> std::io::Result<IgtlServer> {
        if options.device_name.len() > 20 || !options.device_name.is_ascii() {
            return Err(std::io::Error::new(
                ErrorKind::InvalidInput,
                format!(
                    "device name '{}' must be ASCII of at most 20 bytes",
                    options.device_name
                ),
            ));
        }
        let listener = TcpListener::bind(options.bind)?;
        let local_addr = listener.local_addr()?;
        let shared = Arc::new(Shared {
            options,
            clients: Mutex::new(Vec::new()),
            changed: Condvar::new(),
            latest: Mutex::new(Latest::default()),
            named: Mutex::new(None),
            stop: AtomicBool::new(false),
            next_id: AtomicU64::new(1),
            started: Instant::now(),
            log_limit: Mutex::new(crate::devices::FaultLog::plain()),
        });
        let sh = shared.clone();
        let accept = std::thread::Builder::new()
            .name("igtl accept".into())
            .spawn(move || accept_loop(listener, sh))?;
        Ok(IgtlServer {
            shared,
            local_addr,
            accept: Some(accept),
        })
    }

    pub fn local_addr(&self) -> SocketAddr {
        self.local_addr
    }

    /// Connected clients.
    pub fn clients(&self) -> Vec<ClientInfo> {
        lock(&self.shared.clients)
            .iter()
            .map(|c| ClientInfo {
                id: c.id,
                peer: c.peer,
                header_version: u16::from(c.version.load(Ordering::Relaxed)),
                messages_sent: c.sent.load(Ordering::Relaxed),
                messages_dropped: c.dropped.load(Ordering::Relaxed),
                queued: lock(&c.queue).items.len(),
            })
            .collect()
    }

    /// Wait until at least `n` clients are connected (at most `timeout`).
    pub fn wait_for_clients(&self, n: usize, timeout: Duration) -> bool {
        self.wait_until(timeout, |clients| clients.len() >= n)
    }

    /// Wait until `pred` holds for the client list (at most `timeout`).
    pub fn wait_until(&self, timeout: Duration, pred: impl Fn(&[ClientInfo]) -> bool) -> bool {
        let deadline = Instant::now() + timeout;
        let mut guard = lock(&self.shared.clients);
        loop {
            drop(guard);
            if pred(&self.clients()) {
                return true;
            }
            guard = lock(&self.shared.clients);
            let now = Instant::now();
            if now >= deadline {
                return false;
            }
            // woken on any change; the timeout only bounds the wait
            guard = self
                .shared
                .changed
                .wait_timeout(guard, (deadline - now).min(Duration::from_millis(200)))
                .map(|(g, _)| g)
                .unwrap_or_else(|p| p.into_inner().0);
        }
    }

    /// Wait until every client has written everything queued (at most
    /// `timeout`); true if all were flushed.
    pub fn flush(&self, timeout: Duration) -> bool {
        self.wait_until(timeout, |_| {
            lock(&self.shared.clients).iter().all(|c| {
                let q = lock(&c.queue);
                c.closed.load(Ordering::Relaxed) || (q.items.is_empty() && !q.writing)
            })
        })
    }

    /// Queue one corrected pose for every client. Never blocks on a client.
    pub fn publish(&self, pose: &CorrectedPose) {
        let state = match (pose.valid, pose.inside) {
            (false, _) => State::Invalid,
            (true, true) => State::Inside,
            (true, false) => State::Outside,
        };
        let opts = &self.shared.options;
        let ts = Timestamp::from_secs_f64(pose.t_s);
        let transform = pose.valid.then(|| {
            let tr = Transform::from_pose(&pose.receiver_in_transmitter);
            let v1 = Message::v1(header_name(&opts.device_name), ts, Body::Transform(tr));
            let mut v2 = v1.clone();
            v2.version = HeaderVersion::V2;
            v2.metadata = vec![
                ("TransformStatus".into(), "OK".into()),
                ("CorrectionStatus".into(), state_name(state).into()),
            ];
            if pose.expected_error_mm.is_finite() {
                v2.metadata.push((
                    "expected_error_mm".into(),
                    format!("{:.3}", pose.expected_error_mm),
                ));
            }
            if opts.device_name.len() > 20 {
                v2.metadata
                    .push(("IGTL_DEVICE_NAME".into(), opts.device_name.clone()));
            }
            (encode(&v1), encode(&v2))
        });
        let status = status_messages(&opts.device_name, ts, state);
        {
            let mut latest = lock(&self.shared.latest);
            if let Some(t) = &transform {
                latest.transform = Some(t.clone());
            }
            latest.state = Some(state);
            latest.t_s = pose.t_s;
        }
        self.shared.flush_log();
        let named = lock(&self.shared.named).clone();
        let clients = lock(&self.shared.clients).clone();
        for c in clients {
            if let Some((generation, n1, n2)) = &named {
                send_named(&self.shared, &c, *generation, n1, n2);
            }
            let v2 = c.version.load(Ordering::Relaxed) == 2;
            if c.state.swap(state as u8, Ordering::Relaxed) != state as u8 {
                let bytes = if v2 { &status.1 } else { &status.0 };
                enqueue(&self.shared, &c, bytes.clone());
            }
            if let Some((b1, b2)) = &transform {
                enqueue(&self.shared, &c, if v2 { b2.clone() } else { b1.clone() });
            }
        }
    }
}

impl IgtlServer {
    /// Send a STATUS under its own device name to every client now (and to
    /// later clients with their first pose). Never blocks on a client.
    pub fn publish_status(&self, named: &NamedStatus) {
        let v1 = Message::v1(
            header_name(&named.device_name),
            Timestamp::from_secs_f64(named.t_s),
            Body::Status(named.status.clone()),
        );
        let mut v2 = v1.clone();
        v2.version = HeaderVersion::V2;
        v2.metadata = named.metadata.clone();
        if named.device_name.len() > 20 {
            v2.metadata
                .push(("IGTL_DEVICE_NAME".into(), named.device_name.clone()));
        }
        let (b1, b2) = (encode(&v1), encode(&v2));
        let generation = {
            let mut slot = lock(&self.shared.named);
            let generation = slot.as_ref().map_or(1, |(g, _, _)| g + 1);
            *slot = Some((generation, b1.clone(), b2.clone()));
            generation
        };
        let clients = lock(&self.shared.clients).clone();
        for c in clients {
            send_named(&self.shared, &c, generation, &b1, &b2);
        }
    }
}

/// Queue the named STATUS of `generation` for `c` unless it already has it.
fn send_named(shared: &Shared, c: &Client, generation: u64, v1: &Bytes, v2: &Bytes) {
    if c.named_seen.swap(generation, Ordering::Relaxed) != generation {
        let bytes = if c.version.load(Ordering::Relaxed) == 2 {
            v2
        } else {
            v1
        };
        enqueue(shared, c, bytes.clone());
    }
}

impl Drop for IgtlServer {
    fn drop(&mut self) {
        self.shared.stop.store(true, Ordering::Relaxed);
        // wake the blocking accept
        let _ = TcpStream::connect_timeout(&self.local_addr, Duration::from_millis(200));
        if let Some(j) = self.accept.take() {
            let _ = j.join();
        }
        for c in lock(&self.shared.clients).drain(..) {
            close(&c);
        }
    }
}

/// The DEVICE_NAME field: the first 20 bytes of the name (ASCII, checked at bind).
fn header_name(name: &str) -> &str {
    name.get(..20).unwrap_or(name)
}

fn state_name(s: State) -> &'static str {
    match s {
        State::Inside => "INSIDE",
        State::Outside => "OUTSIDE",
        State::Invalid => "INVALID",
    }
}

fn encode(m: &Message) -> Bytes {
    // names and metadata are ours and valid; an error would be a bug
    m.encode()
        .map(Bytes::from)
        .unwrap_or_else(|_| Bytes::from(Vec::new()))
}

fn status_messages(device: &str, ts: Timestamp, state: State) -> (Bytes, Bytes) {
    let (code, subcode, text) = match state {
        State::Inside => (STATUS_OK, 1, "pose inside the region the model was fitted on"),
        State::Outside => (STATUS_OK, 0, "pose outside the fitted region: correction limited"),
        State::Invalid => (13, 0, "EM sample invalid: no corrected pose"),
    };
    let v1 = Message::v1(
        header_name(device),
        ts,
        Body::Status(Status {
            code,
            subcode,
            error_name: state_name(state).into(),
            message: text.into(),
        }),
    );
    let mut v2 = v1.clone();
    v2.version = HeaderVersion::V2;
    v2.metadata = vec![("CorrectionStatus".into(), state_name(state).into())];
    if device.len() > 20 {
        v2.metadata.push(("IGTL_DEVICE_NAME".into(), device.to_string()));
    }
    (encode(&v1), encode(&v2))
}

fn enqueue(shared: &Shared, c: &Client, bytes: Bytes) {
    if bytes.is_empty() || c.closed.load(Ordering::Relaxed) {
        return;
    }
    let cap = shared.options.queue_capacity.max(1);
    let mut dropped_now = 0u64;
    {
        let mut q = lock(&c.queue);
        while q.items.len() >= cap {
            q.items.pop_front();
            dropped_now += 1;
        }
        q.items.push_back(bytes);
    }
    c.ready.notify_one();
    if dropped_now > 0 {
        c.last_drop_ms.store(shared.now_ms(), Ordering::Relaxed);
        let before = c.dropped.fetch_add(dropped_now, Ordering::Relaxed);
        let after = before + dropped_now;
        // log the first drop, then at every power of two
        if before == 0 || after.ilog2() != before.ilog2() {
            shared.log("slow client", || {
                format!(
                    "client {} ({}) is too slow: dropped its {after} oldest message(s) so far",
                    c.id, c.peer
                )
            });
        }
    }
}

fn close(c: &Client) {
    c.closed.store(true, Ordering::Relaxed);
    let _ = c.stream.shutdown(Shutdown::Both);
    c.ready.notify_all();
}

fn remove(shared: &Shared, c: &Client, why: &str) {
    if !c.closed.swap(true, Ordering::Relaxed) {
        shared.log("client disconnected", || {
            format!("client {} ({}) disconnected: {why}", c.id, c.peer)
        });
    }
    close(c);
    lock(&shared.clients).retain(|x| x.id != c.id);
    shared.changed.notify_all();
}

fn accept_loop(listener: TcpListener, shared: Arc<Shared>) {
    for conn in listener.incoming() {
        if shared.stop.load(Ordering::Relaxed) {
            return;
        }
        shared.flush_log();
        let stream = match conn {
            Ok(s) => s,
            Err(e) => {
                shared.log("accept failed", || format!("accept failed: {e}"));
                if matches!(e.raw_os_error(), Some(23 | 24)) {
                    // out of file descriptors: give closing clients a moment
                    std::thread::sleep(Duration::from_millis(50));
                }
                continue;
            }
        };
        let peer = stream
            .peer_addr()
            .unwrap_or_else(|_| SocketAddr::from(([0, 0, 0, 0], 0)));
        if !make_room(&shared) {
            shared.log("client refused", || {
                format!(
                    "refusing client {peer}: already {} clients, none of them stalled",
                    shared.options.max_clients
                )
            });
            let _ = stream.shutdown(Shutdown::Both);
            continue;
        }
        if let Err(e) = start_client(&shared, stream, peer) {
            shared.log("client failed", || format!("cannot serve client {peer}: {e}"));
        }
    }
}

/// Bytes written to the socket that the peer has not acknowledged yet
/// (Linux `SIOCOUTQ`); None where that cannot be asked.
fn unacked_bytes(stream: &TcpStream) -> Option<usize> {
    #[cfg(target_os = "linux")]
    {
        use std::os::fd::AsRawFd;
        let mut n: libc::c_int = 0;
        // SAFETY: SIOCOUTQ (= TIOCOUTQ) writes one int through the pointer.
        let r = unsafe { libc::ioctl(stream.as_raw_fd(), libc::TIOCOUTQ, &mut n) };
        if r == 0 {
            return usize::try_from(n).ok();
        }
    }
    let _ = stream;
    None
}

fn set_send_buffer(stream: &TcpStream, bytes: usize) {
    #[cfg(unix)]
    {
        use std::os::fd::AsRawFd;
        let v = libc::c_int::try_from(bytes).unwrap_or(libc::c_int::MAX);
        // SAFETY: setsockopt reads one int from the pointer we pass.
        unsafe {
            libc::setsockopt(
                stream.as_raw_fd(),
                libc::SOL_SOCKET,
                libc::SO_SNDBUF,
                (&v as *const libc::c_int).cast(),
                std::mem::size_of::<libc::c_int>() as libc::socklen_t,
            );
        }
    }
    let _ = (stream, bytes);
}

/// How stalled a client is (None = healthy): larger is worse.
fn stall_score(shared: &Shared, c: &Client) -> Option<u64> {
    let now = shared.now_ms();
    let partial = c.partial_since_ms.load(Ordering::Relaxed);
    if partial != 0 && now.saturating_sub(partial) >= STALL_AFTER.as_millis() as u64 {
        // slowloris: worst, and the longer the worse
        return Some(1 << 40 | now.saturating_sub(partial));
    }
    let queued = lock(&c.queue).items.len();
    let unacked = unacked_bytes(&c.stream).unwrap_or(0);
    let dropped_lately = {
        let d = c.last_drop_ms.load(Ordering::Relaxed);
        d != 0 && now.saturating_sub(d) < 10_000
    };
    let half_queue = queued * 2 >= shared.options.queue_capacity.max(2);
    if unacked >= STALLED_BACKLOG_BYTES || half_queue || dropped_lately {
        return Some(unacked as u64 + queued as u64 * 100);
    }
    None
}

/// True if a slot is free, making one by evicting the most stalled client
/// when every slot is taken.
fn make_room(shared: &Shared) -> bool {
    let clients = lock(&shared.clients).clone();
    let live: Vec<&Arc<Client>> = clients
        .iter()
        .filter(|c| !c.closed.load(Ordering::Relaxed))
        .collect();
    if live.len() < shared.options.max_clients {
        return true;
    }
    let worst = live
        .iter()
        .filter_map(|c| stall_score(shared, c).map(|s| (s, *c)))
        .max_by_key(|(s, _)| *s);
    match worst {
        Some((_, c)) => {
            remove(
                shared,
                c,
                "evicted to make room: it was stalled (not reading, or a message left unfinished)",
            );
            true
        }
        None => false,
    }
}

fn start_client(shared: &Arc<Shared>, stream: TcpStream, peer: SocketAddr) -> std::io::Result<()> {
    let _ = stream.set_nodelay(true);
    set_send_buffer(&stream, SEND_BUFFER_BYTES);
    stream.set_write_timeout(Some(shared.options.write_timeout))?;
    stream.set_read_timeout(Some(Duration::from_millis(200)))?;
    let reader = stream.try_clone()?;
    let version = match shared.options.version {
        VersionPolicy::V2 => 2,
        _ => 1,
    };
    let client = Arc::new(Client {
        id: shared.next_id.fetch_add(1, Ordering::Relaxed),
        peer,
        stream,
        queue: Mutex::new(Queue::default()),
        ready: Condvar::new(),
        version: AtomicU8::new(version),
        state: AtomicU8::new(0),
        named_seen: AtomicU64::new(0),
        closed: AtomicBool::new(false),
        sent: AtomicU64::new(0),
        dropped: AtomicU64::new(0),
        partial_since_ms: AtomicU64::new(0),
        last_drop_ms: AtomicU64::new(0),
    });
    shared.log("client connected", || {
        format!("client {} connected from {peer}", client.id)
    });
    // Registered before its threads start: a client that closes at once is
    // removed by its reader after this, never before (which leaked a slot).
    lock(&shared.clients).push(client.clone());
    shared.changed.notify_all();
    let spawned = (|| {
        let (sh, c) = (shared.clone(), client.clone());
        std::thread::Builder::new()
            .name(format!("igtl write {}", client.id))
            .stack_size(256 * 1024)
            .spawn(move || writer_loop(&sh, &c))?;
        let (sh, c) = (shared.clone(), client.clone());
        std::thread::Builder::new()
            .name(format!("igtl read {}", client.id))
            .stack_size(256 * 1024)
            .spawn(move || reader_loop(&sh, &c, reader))?;
        Ok(())
    })();
    if let Err(e) = &spawned {
        remove(shared, &client, &format!("cannot start its threads: {e}"));
    }
    spawned
}

fn writer_loop(shared: &Shared, c: &Client) {
    let mut batch: Vec<Bytes> = Vec::new();
    let mut out: Vec<u8> = Vec::new();
    loop {
        {
            let mut q = lock(&c.queue);
            q.writing = false;
            shared.changed.notify_all();
            while q.items.is_empty() {
                if c.closed.load(Ordering::Relaxed) || shared.stop.load(Ordering::Relaxed) {
                    return;
                }
                q = c
                    .ready
                    .wait_timeout(q, Duration::from_millis(500))
                    .map(|(g, _)| g)
                    .unwrap_or_else(|p| p.into_inner().0);
            }
            batch.extend(q.items.drain(..));
            q.writing = true;
        }
        out.clear();
        for b in &batch {
            out.extend_from_slice(b);
        }
        let n = batch.len() as u64;
        batch.clear();
        if let Err(e) = (&c.stream).write_all(&out) {
            let why = if matches!(e.kind(), ErrorKind::WouldBlock | ErrorKind::TimedOut) {
                format!("socket blocked for over {:?}", shared.options.write_timeout)
            } else {
                format!("write failed: {e}")
            };
            lock(&c.queue).writing = false;
            remove(shared, c, &why);
            return;
        }
        c.sent.fetch_add(n, Ordering::Relaxed);
    }
}

fn reader_loop(shared: &Shared, c: &Client, mut stream: TcpStream) {
    let mut decoder = Decoder::new(shared.options.max_incoming_body);
    let mut buf = vec![0u8; 16 * 1024];
    loop {
        if c.closed.load(Ordering::Relaxed) || shared.stop.load(Ordering::Relaxed) {
            return;
        }
        let n = match stream.read(&mut buf) {
            Ok(0) => return remove(shared, c, "closed by the client"),
            Ok(n) => n,
            Err(e) if crate::devices::igtl::is_quiet_read_error(&e) => 0,
            Err(e) => return remove(shared, c, &format!("read failed: {e}")),
        };
        if n > 0 {
            decoder.push(&buf[..n]);
        }
        while let Some(r) = decoder.next_message() {
            raise_version(shared, c, decoder.last_header_version());
            match r {
                Ok(msg) => handle_request(shared, c, &msg),
                Err(e) => {
                    shared.log("malformed input", || format!("client {} ({}): {e}", c.id, c.peer));
                    if e.is_fatal() || matches!(e, super::codec::CodecError::BodyTooLarge { .. }) {
                        return remove(shared, c, "rejected malformed input");
                    }
                }
            }
        }
        // a header whose body is still coming counts too
        raise_version(shared, c, decoder.last_header_version());
        let now = shared.now_ms();
        if decoder.mid_message() {
            let since = c.partial_since_ms.load(Ordering::Relaxed);
            if since == 0 {
                c.partial_since_ms.store(now, Ordering::Relaxed);
            } else if now.saturating_sub(since) > shared.options.request_timeout.as_millis() as u64 {
                return remove(
                    shared,
                    c,
                    &format!(
                        "a message left unfinished for over {:?} (slowloris?)",
                        shared.options.request_timeout
                    ),
                );
            }
        } else {
            c.partial_since_ms.store(0, Ordering::Relaxed);
        }
    }
}

/// Raise the client to v2 (v3 metadata) when it sends a v2 header.
fn raise_version(shared: &Shared, c: &Client, seen: Option<HeaderVersion>) {
    if seen == Some(HeaderVersion::V2)
        && shared.options.version == VersionPolicy::Auto
        && c.version.swap(2, Ordering::Relaxed) != 2
    {
        shared.log("client speaks v3", || {
            format!("client {} speaks protocol v3: sending metadata", c.id)
        });
    }
}

fn handle_request(shared: &Shared, c: &Client, msg: &Message) {
    raise_version(shared, c, Some(msg.version));
    let v2 = c.version.load(Ordering::Relaxed) == 2;
    match &msg.body {
        Body::Get { suffix } if suffix == "TRANS" => {
            let t = lock(&shared.latest).transform.clone();
            match t {
                Some((b1, b2)) => enqueue(shared, c, if v2 { b2 } else { b1 }),
                None => {
                    // no data yet: an empty-bodied TRANSFORM is not valid, answer with a STATUS
                    let m = Message::v1(
                        header_name(&shared.options.device_name),
                        Timestamp(0),
                        Body::Status(Status {
                            code: 4,
                            subcode: 0,
                            error_name: "NOT_FOUND".into(),
                            message: "no corrected pose yet".into(),
                        }),
                    );
                    enqueue(shared, c, encode(&m));
                }
            }
        }
        Body::Get { suffix } if suffix == "STATUS" => {
            let latest = lock(&shared.latest).clone();
            let state = latest.state.unwrap_or(State::Invalid);
            let (s1, s2) = status_messages(
                &shared.options.device_name,
                Timestamp::from_secs_f64(latest.t_s),
                state,
            );
            enqueue(shared, c, if v2 { s2 } else { s1 });
        }
        Body::StartTrackingData { .. } | Body::StopTrackingData => {
            let m = Message::v1(
                &msg.device_name,
                Timestamp(0),
                Body::RtsTrackingData {
                    status: u8::from(matches!(msg.body, Body::StartTrackingData { .. })),
                },
            );
            enqueue(shared, c, encode(&m));
        }
        _ => {}
    }
}
