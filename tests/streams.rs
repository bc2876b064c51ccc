//! Streams under abuse (issue 10, items 1-5): `serve` against clients
//! that connect and close at once, never read or trickle bytes, and a pyigtl
//! client that speaks v2 only in a STRING; the OpenIGTLink client against a
//! socket fault injector (an upstream declaring a 4 GiB body, an upstream
//! inventing device names forever); and a bounded soak of `emcal serve`
//! with 50 mixed clients and a misbehaving upstream.

use emcal::core::pose::{Pose, pose_from_parts};
use emcal::devices::Tracker;
use emcal::devices::igtl::codec::{Body, Decoder, Message, Status, Timestamp, Transform};
use emcal::devices::igtl::{CorrectedPose, IgtlOptions, IgtlServer, IgtlTracker, ServerOptions};
use std::io::{BufRead, BufReader, Read, Write};
use std::net::{SocketAddr, TcpListener, TcpStream};
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::{Receiver, channel};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

// ---------------------------------------------------------------- helpers

fn server(max_clients: usize) -> (IgtlServer, Arc<Mutex<Vec<String>>>) {
    let lines = Arc::new(Mutex::new(Vec::new()));
    let l2 = lines.clone();
    let server = IgtlServer::bind(ServerOptions {
        bind: SocketAddr::from(([127, 0, 0, 1], 0)),
        max_clients,
        log: Arc::new(move |s: &str| l2.lock().unwrap().push(s.to_string())),
        ..ServerOptions::default()
    })
    .unwrap();
    (server, lines)
}

fn pose(i: usize) -> Pose {
    let a = 0.002 * i as f64;
    pose_from_parts(
        [-50.0 + (i % 1000) as f64 * 0.1, 20.0, 250.0],
        [(a / 2.0).cos(), 0.0, 0.0, (a / 2.0).sin()],
    )
    .unwrap()
}

fn corrected(i: usize) -> CorrectedPose {
    CorrectedPose {
        t_s: 1_700_000_000.0 + 0.01 * i as f64,
        valid: true,
        receiver_in_transmitter: pose(i),
        inside: true,
        expected_error_mm: f64::NAN,
    }
}

/// `ReceiverToTransmitter` as it arrives: DEVICE_NAME holds 20 bytes.
const RECEIVER: &str = "ReceiverToTransmitte";

fn transform_bytes(name: &str, i: usize) -> Vec<u8> {
    Message::v1(
        name,
        Timestamp::from_secs_f64(1_700_000_000.0 + 0.01 * i as f64),
        Body::Transform(Transform::from_pose(&pose(i))),
    )
    .encode()
    .unwrap()
}

/// A TRANSFORM header declaring a 4 GiB body (and no body).
fn absurd_header() -> Vec<u8> {
    let mut h = transform_bytes(RECEIVER, 0)[..58].to_vec();
    h[42..50].copy_from_slice(&(4u64 << 30).to_be_bytes());
    h
}

/// Read from `s` until a TRANSFORM arrives, the peer closes, or `deadline`.
fn first_transform(s: &mut TcpStream, deadline: Instant) -> Option<Message> {
    first_transform_with(s, &mut Decoder::default(), deadline)
}

/// [`first_transform`] with a decoder that lives across calls, so a message
/// split across two calls is not lost (a fresh decoder would start in the
/// middle of it and never find the next header).
fn first_transform_with(s: &mut TcpStream, d: &mut Decoder, deadline: Instant) -> Option<Message> {
    s.set_read_timeout(Some(Duration::from_millis(50))).unwrap();
    let mut buf = [0u8; 4096];
    while Instant::now() < deadline {
        match s.read(&mut buf) {
            Ok(0) => return None,
            Ok(k) => d.push(&buf[..k]),
            Err(_) => continue,
        }
        while let Some(m) = d.next_message() {
            if let Ok(m) = m
                && matches!(m.body, Body::Transform(_))
            {
                return Some(m);
            }
        }
    }
    None
}

/// A socket fault injector playing an OpenIGTLink server: each accepted
/// connection runs `script(connection_index, stream)`; `false` ends it.
struct Upstream {
    port: u16,
    stop: Arc<AtomicBool>,
    join: Option<JoinHandle<()>>,
}

impl Upstream {
    fn start(script: impl Fn(usize, &mut TcpStream) -> bool + Send + 'static) -> Upstream {
        let listener = TcpListener::bind("127.0.0.1:0").unwrap();
        listener.set_nonblocking(true).unwrap();
        let port = listener.local_addr().unwrap().port();
        let stop = Arc::new(AtomicBool::new(false));
        let st = stop.clone();
        let join = std::thread::spawn(move || {
            let mut index = 0;
            while !st.load(Ordering::Relaxed) {
                match listener.accept() {
                    Ok((mut s, _)) => {
                        s.set_nonblocking(false).unwrap();
                        s.set_write_timeout(Some(Duration::from_secs(5))).unwrap();
                        let go_on = script(index, &mut s);
                        index += 1;
                        if !go_on {
                            return;
                        }
                    }
                    // polling the stop flag, not a timing assumption
                    Err(_) => std::thread::sleep(Duration::from_millis(5)),
                }
            }
        });
        Upstream {
            port,
            stop,
            join: Some(join),
        }
    }
}

impl Drop for Upstream {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(j) = self.join.take() {
            let _ = j.join();
        }
    }
}

/// Hold a connection open until the peer closes it (or `limit`).
fn wait_for_close(s: &mut TcpStream, limit: Duration) {
    let deadline = Instant::now() + limit;
    s.set_read_timeout(Some(Duration::from_millis(50))).unwrap();
    let mut buf = [0u8; 1024];
    while Instant::now() < deadline {
        match s.read(&mut buf) {
            Ok(0) => return,
            Ok(_) => {}
            Err(e)
                if matches!(
                    e.kind(),
                    std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                ) => {}
            Err(_) => return,
        }
    }
}

fn line_channel(r: impl Read + Send + 'static) -> Receiver<String> {
    let (tx, rx) = channel();
    std::thread::spawn(move || {
        for l in BufReader::new(r).lines() {
            let Ok(l) = l else { break };
            if tx.send(l).is_err() {
                break;
            }
        }
    });
    rx
}

/// Peak resident set of a running process (kB), from /proc.
fn vm_hwm_kb(pid: u32) -> Option<u64> {
    let s = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    s.lines()
        .find(|l| l.starts_with("VmHWM:"))?
        .split_whitespace()
        .nth(1)?
        .parse()
        .ok()
}

// ---------------------------------------------------------------- serve: slots

#[test]
fn fast_connect_close_cycles_leak_no_slot() {
    let (server, log) = server(16);
    let addr = server.local_addr();
    for _ in 0..2000 {
        if let Ok(s) = TcpStream::connect(addr) {
            drop(s);
        }
    }
    // every one of them is gone again (bounded wait)
    assert!(
        server.wait_until(Duration::from_secs(10), |c| c.is_empty()),
        "clients left registered: {}",
        server.clients().len()
    );
    // (the accept queue may still hold some of them: publish until the
    // newcomer is registered, within a bound)
    // (a newcomer that meets 16 of those still registered is refused, the
    // connection closed: a client then connects again, as Slicer does)
    let mut c = TcpStream::connect(addr).unwrap();
    let deadline = Instant::now() + Duration::from_secs(20);
    let mut m = None;
    let mut d = Decoder::default();
    let mut refusals = 0;
    while m.is_none() && Instant::now() < deadline {
        server.publish(&corrected(1));
        m = first_transform_with(&mut c, &mut d, Instant::now() + Duration::from_millis(100));
        let mut probe = [0u8; 1];
        c.set_nonblocking(true).unwrap();
        let closed = matches!(c.peek(&mut probe), Ok(0));
        c.set_nonblocking(false).unwrap();
        if m.is_none() && closed {
            refusals += 1;
            c = TcpStream::connect(addr).unwrap();
            d = Decoder::default();
        }
    }
    eprintln!("new client served after {refusals} refusal(s)");
    assert!(
        m.is_some(),
        "a new client after 2000 cycles got nothing; {} clients; log tail {:?}",
        server.clients().len(),
        log.lock().unwrap().iter().rev().take(8).collect::<Vec<_>>()
    );
    // the connection log was rate-limited: 4000 events, a handful of lines
    let lines = log.lock().unwrap().len();
    assert!(lines < 200, "{lines} log lines for 2000 connections");
}

#[test]
fn stalled_clients_cannot_hold_every_slot() {
    let (server, log) = server(16);
    let addr = server.local_addr();
    // one well-behaved reader
    let mut good = TcpStream::connect(addr).unwrap();
    good.set_read_timeout(Some(Duration::from_millis(20))).unwrap();
    // 8 clients that never read
    let never_read: Vec<TcpStream> = (0..8).map(|_| TcpStream::connect(addr).unwrap()).collect();
    // 7 slowloris clients: a valid STATUS message, one byte every 200 ms
    let status = Message::v1(
        "Loris",
        Timestamp(0),
        Body::Status(Status {
            code: 1,
            subcode: 0,
            error_name: String::new(),
            message: "slowly".into(),
        }),
    )
    .encode()
    .unwrap();
    let stop = Arc::new(AtomicBool::new(false));
    let loris: Vec<JoinHandle<()>> = (0..7)
        .map(|_| {
            let stop = stop.clone();
            let status = status.clone();
            let mut s = TcpStream::connect(addr).unwrap();
            std::thread::spawn(move || {
                for b in status.iter().cycle().take(300) {
                    if stop.load(Ordering::Relaxed) || s.write_all(&[*b]).is_err() {
                        return;
                    }
                    std::thread::sleep(Duration::from_millis(200)); // the attack's pace
                }
            })
        })
        .collect();
    assert!(server.wait_for_clients(16, Duration::from_secs(5)));
    // stream enough for the non-readers' buffers to fill, the good one reading along
    let mut good_bytes = 0usize;
    let mut buf = vec![0u8; 1 << 16];
    for i in 0..6000 {
        server.publish(&corrected(i));
        if i % 50 == 0 {
            while let Ok(n) = good.read(&mut buf) {
                if n == 0 {
                    break;
                }
                good_bytes += n;
            }
        }
    }
    // all slots are taken; a newcomer must still be served (a bound, well
    // under the minute the slowloris clients take to finish their messages)
    let deadline = Instant::now() + Duration::from_secs(20);
    let mut newcomer = None;
    let mut c = TcpStream::connect(addr).unwrap();
    c.set_read_timeout(Some(Duration::from_millis(100))).unwrap();
    let mut d = Decoder::default();
    let mut buf = [0u8; 4096];
    while newcomer.is_none() && Instant::now() < deadline {
        server.publish(&corrected(7000));
        match c.read(&mut buf) {
            Ok(0) => {
                // refused: try again
                c = TcpStream::connect(addr).unwrap();
                c.set_read_timeout(Some(Duration::from_millis(100))).unwrap();
                d = Decoder::default();
            }
            Ok(k) => d.push(&buf[..k]),
            Err(_) => {}
        }
        while let Some(m) = d.next_message() {
            if matches!(
                m,
                Ok(Message {
                    body: Body::Transform(_),
                    ..
                })
            ) {
                newcomer = Some(());
            }
        }
    }
    stop.store(true, Ordering::Relaxed);
    for j in loris {
        let _ = j.join();
    }
    drop(never_read);
    assert!(
        newcomer.is_some(),
        "no slot for a newcomer; log: {:?}",
        log.lock().unwrap()
    );
    assert!(good_bytes > 0);
    // the good client was not the one evicted
    server.publish(&corrected(7001));
    good.set_read_timeout(Some(Duration::from_millis(200))).unwrap();
    assert!(
        first_transform(&mut good, Instant::now() + Duration::from_secs(5)).is_some(),
        "the reading client lost its slot"
    );
    let log = log.lock().unwrap().join("\n");
    assert!(log.contains("evicted") || log.contains("unfinished"), "{log}");
}

// ---------------------------------------------------------------- serve: header version

fn pyigtl_available() -> bool {
    let ok = Command::new("python3")
        .args(["-c", "import pyigtl"])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .is_ok_and(|s| s.success());
    if !ok {
        if std::env::var("EMCAL_REQUIRE_PEERS").as_deref() == Ok("1") {
            panic!("pyigtl is required (EMCAL_REQUIRE_PEERS=1) but `python3 -c 'import pyigtl'` fails");
        }
        eprintln!("note: pyigtl not installed; skipping the OpenIGTLink peer test");
    }
    ok
}

fn peer_script(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/peers")
        .join(name)
}

#[test]
fn a_v2_string_from_pyigtl_raises_the_clients_header_version() {
    if !pyigtl_available() {
        return;
    }
    let deadline = Instant::now() + Duration::from_secs(20);
    let (server, _log) = server(16);
    let n = 5;
    let mut child: Child = Command::new("python3")
        .arg(peer_script("igtl_client_peer.py"))
        .args([
            "--port",
            &server.local_addr().port().to_string(),
            "--count",
            &n.to_string(),
            "--hello-string",
        ])
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .unwrap();
    let lines = line_channel(child.stdout.take().unwrap());
    let next = |d: Instant| {
        lines
            .recv_timeout(d.saturating_duration_since(Instant::now()))
            .unwrap()
    };
    assert_eq!(next(deadline), "CONNECTED");
    let raised = server.wait_until(Duration::from_secs(10), |c| {
        c.len() == 1 && c[0].header_version == 2
    });
    if !raised {
        let _ = child.kill();
    }
    assert!(
        raised,
        "a v2 STRING did not raise the header version: {:?}",
        server.clients()
    );
    for i in 0..n {
        server.publish(&corrected(i));
    }
    let mut transforms = Vec::new();
    loop {
        let l = next(deadline);
        if l == "DONE" {
            break;
        }
        let v: serde_json::Value = serde_json::from_str(&l).unwrap();
        if v["type"] == "TRANSFORM" {
            transforms.push(v);
        }
    }
    let _ = child.wait();
    assert_eq!(transforms.len(), n);
    for t in &transforms {
        assert_eq!(t["header_version"], 2);
        assert_eq!(t["metadata"]["CorrectionStatus"], "INSIDE");
        assert_eq!(t["metadata"]["TransformStatus"], "OK");
    }
}

// ---------------------------------------------------------------- client: absurd upstream

#[test]
fn an_upstream_declaring_a_4_gib_body_is_named_and_recording_goes_on() {
    let up = Upstream::start(|index, s| {
        match index {
            0 => {
                for i in 0..20 {
                    let _ = s.write_all(&transform_bytes(RECEIVER, i));
                }
                let _ = s.write_all(&absurd_header());
                // what follows on this connection is out of step for the receiver
                for i in 20..40 {
                    let _ = s.write_all(&transform_bytes(RECEIVER, i));
                }
                wait_for_close(s, Duration::from_secs(10));
                true
            }
            _ => {
                for i in 100..130 {
                    let _ = s.write_all(&transform_bytes(RECEIVER, i));
                }
                wait_for_close(s, Duration::from_secs(10));
                false
            }
        }
    });
    let options = IgtlOptions::default();
    let mut t = IgtlTracker::connect(&format!("127.0.0.1:{}", up.port), &options).unwrap();
    let mut got = Vec::new();
    let mut warnings = Vec::new();
    let deadline = Instant::now() + Duration::from_secs(10);
    let want_last = pose(129).translation.vector.x;
    while Instant::now() < deadline
        && !got.iter().any(|s: &emcal::core::sample::Sample| {
            (s.tool_in_device.translation.vector.x - want_last).abs() < 1e-3
        })
    {
        got.extend(t.read().unwrap());
        warnings.extend(t.take_warnings());
    }
    let status = t.status();
    t.shutdown();
    drop(up);
    let xs: Vec<f64> = got
        .iter()
        .map(|s| s.tool_in_device.translation.vector.x)
        .collect();
    let want: Vec<f64> = (0..20)
        .chain(100..130)
        .map(|i| pose(i).translation.vector.x)
        .collect();
    assert_eq!(xs.len(), want.len(), "samples: {xs:?}; warnings: {warnings:?}");
    for (a, b) in xs.iter().zip(&want) {
        assert!((a - b).abs() < 1e-3, "{a} vs {b}");
    }
    let w = warnings.join("\n");
    assert!(w.contains("absurd message size (first of this kind)"), "{w}");
    assert!(w.contains("4294967296-byte body"), "{w}");
    assert!(w.contains("reconnect"), "{w}");
    assert!(
        status
            .faults
            .iter()
            .any(|(k, n)| k == "absurd message size" && *n == 1),
        "{:?}",
        status.faults
    );
}

// ---------------------------------------------------------------- client: ever-new names

#[test]
fn ever_new_device_names_keep_record_small_and_its_log_short() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("rec.csv");
    let names = 1_000_000usize;
    let mapped = Arc::new(AtomicU64::new(0));
    let done = Arc::new(AtomicBool::new(false));
    let (m2, d2) = (mapped.clone(), done.clone());
    let up = Upstream::start(move |_, s| {
        let mut batch = Vec::with_capacity(1 << 20);
        for i in 0..names {
            batch.extend(transform_bytes(&format!("Tool{i:08}"), i));
            if i % 100 == 0 {
                batch.extend(transform_bytes(RECEIVER, i));
                m2.fetch_add(1, Ordering::Relaxed);
            }
            if batch.len() > 1 << 19 {
                if s.write_all(&batch).is_err() {
                    return false;
                }
                batch.clear();
            }
        }
        let _ = s.write_all(&batch);
        d2.store(true, Ordering::Relaxed);
        wait_for_close(s, Duration::from_secs(20));
        false
    });
    let mut child = Command::new(env!("CARGO_BIN_EXE_emcal"))
        .args([
            "record",
            "--magnetic",
            &format!("igtl:127.0.0.1:{}", up.port),
            "--out",
        ])
        .arg(&out)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let stderr = line_channel(child.stderr.take().unwrap());
    let deadline = Instant::now() + Duration::from_secs(30);
    let want = names.div_ceil(100);
    let receiver_rows = || {
        std::fs::read_to_string(&out)
            .map(|t| t.lines().filter(|l| l.starts_with("magnetic,receiver,")).count())
            .unwrap_or(0)
    };
    let mut hwm_kb = 0;
    while Instant::now() < deadline && !(done.load(Ordering::Relaxed) && receiver_rows() >= want) {
        hwm_kb = vm_hwm_kb(child.id()).unwrap_or(hwm_kb);
        std::thread::sleep(Duration::from_millis(50)); // polling interval
    }
    hwm_kb = vm_hwm_kb(child.id()).unwrap_or(hwm_kb);
    unsafe { libc::kill(child.id() as libc::pid_t, libc::SIGINT) };
    let status = child.wait().unwrap();
    // every line up to the end of its stderr (the summary is the last)
    let lines: Vec<String> = stderr.iter().collect();
    drop(up);
    assert!(status.success(), "{lines:?}");
    assert_eq!(receiver_rows(), want, "mapped transforms recorded");
    assert_eq!(mapped.load(Ordering::Relaxed) as usize, want);
    // a few lines per second, not one per name
    let unmapped_lines = lines
        .iter()
        .filter(|l| l.contains("unmapped transform name"))
        .count();
    assert!(
        unmapped_lines <= 60,
        "{unmapped_lines} lines: {:?}",
        &lines[..lines.len().min(20)]
    );
    assert!(
        lines
            .iter()
            .any(|l| l.contains("unmapped transform name") && l.contains("faults")),
        "the summary counts them: {:?}",
        lines.last()
    );
    eprintln!(
        "ever-new names: record VmHWM {hwm_kb} kB, {unmapped_lines} lines about unmapped names, {} stderr lines",
        lines.len()
    );
    // 1,000,000 names remembered would take tens of MB
    assert!(hwm_kb > 0 && hwm_kb < 40 * 1024, "record peaked at {hwm_kb} kB");
}

// ---------------------------------------------------------------- soak

/// What one soak client does.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Behaviour {
    Normal,
    SlowReader,
    NeverReads,
    Slowloris,
    RapidReconnect,
    Garbage,
}

#[test]
fn soak_serve_with_50_mixed_clients_and_a_misbehaving_upstream() {
    let dir = tempfile::tempdir().unwrap();
    let model = dir.path().join("model.json");
    crate::common::write_constant_model(&model, [0.0, 0.0, 250.0], [1.0, 0.0, 0.0], [0.0, 0.0, 0.0]);
    // the upstream: 2,000 poses per connection at ~400 Hz, each connection
    // ending in a different fault (absurd size, garbage, unmapped-name flood)
    let poses_per_connection = 2000usize;
    let connections = 3usize;
    let sent = Arc::new(AtomicU64::new(0));
    let go = Arc::new(AtomicBool::new(false));
    let (sent2, go2) = (sent.clone(), go.clone());
    let up = Upstream::start(move |index, s| {
        while !go2.load(Ordering::Relaxed) {
            std::thread::sleep(Duration::from_millis(5)); // waiting for the clients
        }
        for k in 0..poses_per_connection {
            let i = index * poses_per_connection + k;
            let mut bytes = transform_bytes(RECEIVER, i);
            if k % 10 == 0 {
                bytes.extend(transform_bytes(&format!("Noise{i}"), i));
            }
            if s.write_all(&bytes).is_err() {
                return false;
            }
            sent2.fetch_add(1, Ordering::Relaxed);
            if k % 8 == 0 {
                std::thread::sleep(Duration::from_millis(20)); // ~400 poses/s
            }
        }
        let fault = match index {
            0 => absurd_header(),
            1 => b"GARBAGE GARBAGE GARBAGE GARBAGE GARBAGE GARBAGE GARBAGE GARBAGE!".to_vec(),
            _ => Vec::new(),
        };
        let _ = s.write_all(&fault);
        if index + 1 < connections {
            // the peer sees the fault and reconnects
            wait_for_close(s, Duration::from_secs(10));
            true
        } else {
            wait_for_close(s, Duration::from_secs(30));
            false
        }
    });
    let mut serve = Command::new(env!("CARGO_BIN_EXE_emcal"))
        .args(["serve", "--model"])
        .arg(&model)
        .args([
            "--magnetic",
            &format!("igtl:127.0.0.1:{}", up.port),
            "--port",
            "0",
            "--max-clients",
            "56",
        ])
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let log = line_channel(serve.stderr.take().unwrap());
    let deadline = Instant::now() + Duration::from_secs(50);
    let port: u16 = loop {
        let l = log
            .recv_timeout(deadline.saturating_duration_since(Instant::now()))
            .expect("serve is listening");
        if let Some(rest) = l.split("listening on 127.0.0.1:").nth(1) {
            break rest.split_whitespace().next().unwrap().parse().unwrap();
        }
    };
    let addr = SocketAddr::from(([127, 0, 0, 1], port));
    let behaviours: Vec<Behaviour> = (0..50)
        .map(|i| match i % 10 {
            0..=4 => Behaviour::Normal,
            5 => Behaviour::SlowReader,
            6 => Behaviour::NeverReads,
            7 => Behaviour::Slowloris,
            8 => Behaviour::RapidReconnect,
            _ => Behaviour::Garbage,
        })
        .collect();
    let storm_over = Arc::new(AtomicBool::new(false));
    let readers_connected = Arc::new(AtomicU64::new(0));
    let total = connections * poses_per_connection;
    let clients: Vec<JoinHandle<(Behaviour, usize)>> = behaviours
        .iter()
        .map(|&b| {
            let over = storm_over.clone();
            let connected = readers_connected.clone();
            std::thread::spawn(move || soak_client(b, addr, total, &over, &connected))
        })
        .collect();
    // once the reading clients are connected, the upstream goes
    let readers = behaviours
        .iter()
        .filter(|b| matches!(b, Behaviour::Normal | Behaviour::SlowReader))
        .count() as u64;
    while readers_connected.load(Ordering::Relaxed) < readers && Instant::now() < deadline {
        std::thread::sleep(Duration::from_millis(5)); // polling a condition
    }
    go.store(true, Ordering::Relaxed);
    let results: Vec<(Behaviour, usize)> = {
        // normal and slow-reading clients end once they saw every pose or
        // the stream went quiet; the others when the storm is over
        let mut out = Vec::new();
        let mut clients = clients;
        let normal: Vec<JoinHandle<(Behaviour, usize)>> = {
            let (n, rest): (Vec<_>, Vec<_>) = clients
                .drain(..)
                .zip(&behaviours)
                .partition(|(_, b)| matches!(b, Behaviour::Normal | Behaviour::SlowReader));
            clients = rest.into_iter().map(|(j, _)| j).collect();
            n.into_iter().map(|(j, _)| j).collect()
        };
        for j in normal {
            out.push(j.join().unwrap());
        }
        storm_over.store(true, Ordering::Relaxed);
        for j in clients {
            out.push(j.join().unwrap());
        }
        out
    };
    let hwm_kb = vm_hwm_kb(serve.id());
    // after the storm a new client is served: GET_TRANS answered (bounded wait)
    let mut fresh = TcpStream::connect(addr).unwrap();
    let get = Message::v1(
        "",
        Timestamp(0),
        Body::Get {
            suffix: "TRANS".into(),
        },
    )
    .encode()
    .unwrap();
    fresh.write_all(&get).unwrap();
    let answered = first_transform(&mut fresh, Instant::now() + Duration::from_secs(1));
    let _ = serve.kill();
    let _ = serve.wait();
    let serve_log: Vec<String> = log.try_iter().collect();
    drop(up);
    let sent = sent.load(Ordering::Relaxed) as usize;
    assert_eq!(sent, total, "the upstream sent everything");
    for (b, n) in &results {
        if *b == Behaviour::Normal {
            assert!(
                *n as f64 >= 0.95 * sent as f64,
                "a normal client got {n} of {sent} poses; serve log tail: {:?}",
                &serve_log[serve_log.len().saturating_sub(20)..]
            );
        }
    }
    assert!(answered.is_some(), "a new client after the storm was not served");
    let hwm_kb = hwm_kb.expect("serve's /proc status");
    assert!(hwm_kb < 50 * 1024, "serve peaked at {hwm_kb} kB");
    assert!(
        serve_log.iter().filter(|l| l.contains("absurd")).count() >= 1,
        "{serve_log:?}"
    );
    eprintln!(
        "soak: serve VmHWM {hwm_kb} kB; normal clients got {:?} of {sent}; {} log lines",
        results
            .iter()
            .filter(|(b, _)| *b == Behaviour::Normal)
            .map(|(_, n)| *n)
            .collect::<Vec<_>>(),
        serve_log.len()
    );
}

/// Run one soak client; returns how many TRANSFORMs it decoded.
fn soak_client(
    b: Behaviour,
    addr: SocketAddr,
    total: usize,
    storm_over: &AtomicBool,
    connected: &AtomicU64,
) -> (Behaviour, usize) {
    let deadline = Instant::now() + Duration::from_secs(40);
    let mut got = 0usize;
    match b {
        Behaviour::Normal | Behaviour::SlowReader => {
            let Ok(mut s) = TcpStream::connect(addr) else {
                return (b, 0);
            };
            connected.fetch_add(1, Ordering::Relaxed);
            s.set_read_timeout(Some(Duration::from_millis(100))).unwrap();
            let mut d = Decoder::default();
            let mut buf = vec![0u8; if b == Behaviour::SlowReader { 256 } else { 1 << 16 }];
            let mut quiet_since = Instant::now();
            while Instant::now() < deadline && got < total {
                match s.read(&mut buf) {
                    Ok(0) => break,
                    Ok(k) => {
                        d.push(&buf[..k]);
                        quiet_since = Instant::now();
                    }
                    Err(_) => {
                        // the stream is over once nothing came for 5 s after data
                        if got > 0 && quiet_since.elapsed() > Duration::from_secs(5) {
                            break;
                        }
                    }
                }
                while let Some(m) = d.next_message() {
                    if matches!(
                        m,
                        Ok(Message {
                            body: Body::Transform(_),
                            ..
                        })
                    ) {
                        got += 1;
                    }
                }
                if b == Behaviour::SlowReader {
                    std::thread::sleep(Duration::from_millis(2)); // a slow consumer
                }
            }
        }
        Behaviour::NeverReads => {
            let s = TcpStream::connect(addr);
            while !storm_over.load(Ordering::Relaxed) && Instant::now() < deadline {
                std::thread::sleep(Duration::from_millis(50));
            }
            drop(s);
        }
        Behaviour::Slowloris => {
            let header = absurd_header();
            while !storm_over.load(Ordering::Relaxed) && Instant::now() < deadline {
                let Ok(mut s) = TcpStream::connect(addr) else {
                    continue;
                };
                for byte in &header[..40] {
                    if storm_over.load(Ordering::Relaxed) || s.write_all(&[*byte]).is_err() {
                        break;
                    }
                    std::thread::sleep(Duration::from_millis(200)); // the attack's pace
                }
            }
        }
        Behaviour::RapidReconnect => {
            let mut n = 0;
            while !storm_over.load(Ordering::Relaxed) && Instant::now() < deadline && n < 400 {
                if let Ok(s) = TcpStream::connect(addr) {
                    drop(s);
                }
                n += 1;
                std::thread::sleep(Duration::from_millis(5));
            }
        }
        Behaviour::Garbage => {
            while !storm_over.load(Ordering::Relaxed) && Instant::now() < deadline {
                if let Ok(mut s) = TcpStream::connect(addr) {
                    let _ = s.write_all(&[0xFFu8; 300]);
                    let mut sink = [0u8; 1024];
                    s.set_read_timeout(Some(Duration::from_millis(200))).unwrap();
                    let _ = s.read(&mut sink);
                }
                std::thread::sleep(Duration::from_millis(50));
            }
        }
    }
    (b, got)
}
