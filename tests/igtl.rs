//! OpenIGTLink: the spec's CRC-64 check values and worked examples, codec
//! round trips and malformed input, the streaming decoder under random
//! chunking and random bytes, the server with several and slow clients, and
//! both directions against a third-party peer (pyigtl).

use emcal::core::pose::{Pose, pose_from_parts};
use emcal::core::sample::Tool;
use emcal::devices::Tracker;
use emcal::devices::igtl::codec::{
    Body, CodecError, Decoder, HEADER_SIZE, HeaderVersion, Message, Status, Timestamp, TrackingElement,
    Transform, crc64, decode_message,
};
use emcal::devices::igtl::{CorrectedPose, IgtlClock, IgtlOptions, IgtlServer, IgtlTracker, ServerOptions};
use proptest::prelude::*;
use std::io::{BufRead, BufReader, Read, Write};
use std::net::{SocketAddr, TcpStream};
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::sync::mpsc::{Receiver, channel};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

fn hex(s: &str) -> Vec<u8> {
    let digits: String = s.chars().filter(|c| c.is_ascii_hexdigit()).collect();
    (0..digits.len())
        .step_by(2)
        .map(|i| u8::from_str_radix(&digits[i..i + 2], 16).unwrap())
        .collect()
}

/// The spec's v1 example (header dump + 48-byte body).
fn spec_v1_example() -> Vec<u8> {
    let mut b = hex("00 01 54 52 41 4e 53 46 4f 52 4d 00 00 00 53 74
         79 6c 75 73 54 6f 54 72 61 63 6b 65 72 00 00 00
         00 00 65 53 f1 00 80 00 00 00 00 00 00 00 00 00
         00 30 dc d2 8e 1f 46 e9 e6 f7");
    b.extend(hex(
        "3f800000 00000000 00000000 00000000 3f800000 00000000 00000000 00000000 3f800000 41200000 \
         41a00000 41f00000",
    ));
    b
}

/// The spec's v3 example with metadata TransformStatus=OK (whole message).
fn spec_v3_example() -> Vec<u8> {
    hex("00 02 54 52 41 4e 53 46 4f 52 4d 00 00 00 53 74
         79 6c 75 73 54 6f 54 72 61 63 6b 65 72 00 00 00
         00 00 65 53 f1 00 80 00 00 00 00 00 00 00 00 00
         00 57 e4 4c a1 55 e3 61 31 78 00 0c 00 0a 00 00
         00 11 00 00 00 00 3f 80 00 00 00 00 00 00 00 00
         00 00 00 00 00 00 3f 80 00 00 00 00 00 00 00 00
         00 00 00 00 00 00 3f 80 00 00 41 20 00 00 41 a0
         00 00 41 f0 00 00 00 01 00 0f 00 03 00 00 00 02
         54 72 61 6e 73 66 6f 72 6d 53 74 61 74 75 73 4f
         4b")
}

fn example_transform() -> Transform {
    Transform {
        elements: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0, 10.0, 20.0, 30.0],
    }
}

#[test]
fn crc64_check_values_from_the_spec() {
    assert_eq!(crc64(b"123456789"), 0x6C40_DF5F_0B49_7347);
    assert_eq!(crc64(&[]), 0);
    let v1 = spec_v1_example();
    assert_eq!(crc64(&v1[HEADER_SIZE..]), 0xDCD2_8E1F_46E9_E6F7);
    let v3 = spec_v3_example();
    assert_eq!(crc64(&v3[HEADER_SIZE..]), 0xE44C_A155_E361_3178);
}

#[test]
fn worked_example_v1_transform_encodes_and_decodes() {
    let ts = Timestamp::from_secs_f64(1_700_000_000.5);
    assert_eq!((ts.seconds(), ts.fraction()), (0x6553_F100, 0x8000_0000));
    let m = Message::v1("StylusToTracker", ts, Body::Transform(example_transform()));
    let bytes = m.encode().unwrap();
    assert_eq!(bytes, spec_v1_example());
    let back = decode_message(&spec_v1_example()).unwrap();
    assert_eq!(back, m);
    let pose = match back.body {
        Body::Transform(t) => t.to_pose().unwrap(),
        other => panic!("{other:?}"),
    };
    assert_eq!(pose.translation.vector.as_slice(), &[10.0, 20.0, 30.0]);
    assert!(pose.rotation.angle() < 1e-12);
}

#[test]
fn worked_example_v3_transform_with_metadata() {
    let m = Message {
        version: HeaderVersion::V2,
        device_name: "StylusToTracker".into(),
        timestamp: Timestamp::from_secs_f64(1_700_000_000.5),
        message_id: 0,
        metadata: vec![("TransformStatus".into(), "OK".into())],
        body: Body::Transform(example_transform()),
    };
    let bytes = m.encode().unwrap();
    assert_eq!(bytes.len(), HEADER_SIZE + 87);
    assert_eq!(bytes, spec_v3_example());
    let back = decode_message(&spec_v3_example()).unwrap();
    assert_eq!(back.meta("TransformStatus"), Some("OK"));
    assert_eq!(back, m);
}

fn decode_all(bytes: &[u8], cap: usize, chunks: &[usize]) -> Vec<Result<Message, CodecError>> {
    let mut d = Decoder::new(cap);
    let mut out = Vec::new();
    let mut at = 0;
    let mut i = 0;
    while at < bytes.len() {
        let n = chunks
            .get(i % chunks.len().max(1))
            .copied()
            .unwrap_or(bytes.len())
            .max(1);
        let end = (at + n).min(bytes.len());
        d.push(&bytes[at..end]);
        at = end;
        i += 1;
        while let Some(r) = d.next_message() {
            out.push(r);
        }
    }
    out
}

#[test]
fn malformed_messages_are_rejected_clearly_and_the_stream_goes_on() {
    let good = spec_v1_example();
    // bad CRC: flip one body byte
    let mut bad_crc = good.clone();
    bad_crc[HEADER_SIZE + 3] ^= 0x01;
    // wrong size: a TRANSFORM with a 44-byte body (CRC right)
    let mut short = good[..HEADER_SIZE].to_vec();
    let body = &good[HEADER_SIZE..HEADER_SIZE + 44];
    short[42..50].copy_from_slice(&44u64.to_be_bytes());
    short[50..58].copy_from_slice(&crc64(body).to_be_bytes());
    short.extend_from_slice(body);
    // unknown type with a 5-byte body
    let mut unknown = good[..HEADER_SIZE].to_vec();
    unknown[2..14].copy_from_slice(b"FOOBAR\0\0\0\0\0\0");
    unknown[42..50].copy_from_slice(&5u64.to_be_bytes());
    unknown[50..58].copy_from_slice(&crc64(b"hello").to_be_bytes());
    unknown.extend_from_slice(b"hello");

    let stream: Vec<u8> = [&bad_crc[..], &good, &short, &good, &unknown, &good].concat();
    let out = decode_all(&stream, 1024, &[7, 1, 100]);
    assert_eq!(out.len(), 6);
    match &out[0] {
        Err(e @ CodecError::BadCrc { .. }) => {
            assert!(!e.is_fatal());
            assert!(e.to_string().contains("CRC-64 mismatch"), "{e}");
        }
        other => panic!("{other:?}"),
    }
    match &out[2] {
        Err(e @ CodecError::BadBody { .. }) => assert!(e.to_string().contains("expected 48"), "{e}"),
        other => panic!("{other:?}"),
    }
    match &out[4] {
        Err(e @ CodecError::UnknownType { .. }) => assert!(e.to_string().contains("FOOBAR"), "{e}"),
        other => panic!("{other:?}"),
    }
    for i in [1, 3, 5] {
        assert!(out[i].is_ok(), "message {i}: {:?}", out[i]);
    }

    // a bad header version desynchronises the stream: fatal
    let mut bad_version = good.clone();
    bad_version[1] = 7;
    let out = decode_all(&[&bad_version[..], &good].concat(), 1024, &[1000]);
    assert_eq!(out.len(), 1);
    assert!(matches!(&out[0], Err(e @ CodecError::BadVersion(7)) if e.is_fatal()));
}

#[test]
fn huge_declared_bodies_are_skipped_without_allocating_them() {
    let good = spec_v1_example();
    let mut huge = good[..HEADER_SIZE].to_vec();
    huge[2..14].copy_from_slice(b"IMAGE\0\0\0\0\0\0\0");
    let declared: u64 = 3 * 1024 * 1024;
    huge[42..50].copy_from_slice(&declared.to_be_bytes());
    let mut d = Decoder::new(64 * 1024);
    d.push(&huge);
    let e = d.next_message().unwrap().unwrap_err();
    assert!(
        matches!(
            e,
            CodecError::BodyTooLarge {
                declared: 3145728,
                cap: 65536,
                ..
            }
        ),
        "{e}"
    );
    assert!(e.to_string().contains("over the 65536-byte cap"), "{e}");
    // the body arrives in 1 KiB pieces and is dropped on arrival
    let piece = vec![0xAAu8; 1024];
    for _ in 0..declared / 1024 {
        d.push(&piece);
        assert!(d.next_message().is_none());
        assert!(d.buffered() <= 2048, "buffered {}", d.buffered());
    }
    d.push(&good);
    assert!(d.next_message().unwrap().is_ok());

    // a declared size near 2^64 must not allocate or overflow either
    let mut absurd = good[..HEADER_SIZE].to_vec();
    absurd[42..50].copy_from_slice(&u64::MAX.to_be_bytes());
    let mut d = Decoder::default();
    d.push(&absurd);
    // (a TRANSFORM that size is a corrupt header: fatal, not skipped)
    assert!(matches!(
        d.next_message(),
        Some(Err(CodecError::AbsurdBody { .. }))
    ));
    assert!(d.is_broken());
    d.push(&[0u8; 4096]);
    assert!(d.next_message().is_none());
    assert!(d.buffered() == 0);
}

#[test]
fn status_tdata_and_queries_round_trip() {
    let ts = Timestamp::from_secs_f64(1_234.75);
    let elems = vec![
        TrackingElement {
            name: "StylusToTracker".into(),
            kind: 2,
            transform: example_transform(),
        },
        TrackingElement {
            name: "GeneratorToTrackerXY".into(), // exactly 20 bytes: no terminator
            kind: 2,
            transform: Transform::IDENTITY,
        },
    ];
    let bodies = vec![
        Body::Status(Status {
            code: 13,
            subcode: -5,
            error_name: "INVALID".into(),
            message: "receiver not ready".into(),
        }),
        Body::TrackingData(elems),
        Body::StartTrackingData {
            resolution_ms: 50,
            coordinate_name: "Tracker".into(),
        },
        Body::StopTrackingData,
        Body::RtsTrackingData { status: 0 },
        Body::Get {
            suffix: "TRANS".into(),
        },
    ];
    let sizes = [30 + 18 + 1, 140, 36, 0, 1, 0];
    for (body, size) in bodies.into_iter().zip(sizes) {
        let m = Message::v1("Dev", ts, body);
        let bytes = m.encode().unwrap();
        assert_eq!(bytes.len(), HEADER_SIZE + size, "{:?}", m.body);
        assert_eq!(u64::from_be_bytes(bytes[42..50].try_into().unwrap()), size as u64);
        assert_eq!(decode_message(&bytes).unwrap(), m);
    }
    // a TDATA body that is not a multiple of 70 bytes
    let mut t = Message::v1("T", ts, Body::TrackingData(vec![])).encode().unwrap();
    t.extend_from_slice(&[0u8; 69]);
    t[42..50].copy_from_slice(&69u64.to_be_bytes());
    let c = crc64(&t[HEADER_SIZE..]);
    t[50..58].copy_from_slice(&c.to_be_bytes());
    let e = decode_message(&t).unwrap_err();
    assert!(e.to_string().contains("not a multiple of 70"), "{e}");
    // names that do not fit are refused when encoding, not truncated
    let long = Message::v1("ThisNameIsLongerThan20", ts, Body::StopTrackingData);
    assert!(matches!(long.encode(), Err(CodecError::Encode(_))));
    let mut meta_v1 = Message::v1("A", ts, Body::StopTrackingData);
    meta_v1.metadata.push(("k".into(), "v".into()));
    assert!(meta_v1.encode().is_err());
}

fn arb_name(max: usize) -> impl Strategy<Value = String> {
    proptest::string::string_regex(&format!("[A-Za-z0-9_]{{0,{max}}}")).unwrap()
}

fn arb_body() -> impl Strategy<Value = Body> {
    let f = proptest::num::f32::NORMAL | proptest::num::f32::ZERO;
    let tr = proptest::array::uniform12(f).prop_map(|elements| Transform { elements });
    prop_oneof![
        tr.clone().prop_map(Body::Transform),
        (any::<u16>(), any::<i64>(), arb_name(20), "[ -~]{0,40}").prop_map(
            |(code, subcode, error_name, message)| {
                Body::Status(Status {
                    code,
                    subcode,
                    error_name,
                    message,
                })
            }
        ),
        proptest::collection::vec((arb_name(20), any::<u8>(), tr), 0..4).prop_map(|v| {
            Body::TrackingData(
                v.into_iter()
                    .map(|(name, kind, transform)| TrackingElement {
                        name,
                        kind,
                        transform,
                    })
                    .collect(),
            )
        }),
        (any::<i32>(), arb_name(32)).prop_map(|(resolution_ms, coordinate_name)| Body::StartTrackingData {
            resolution_ms,
            coordinate_name
        }),
        any::<u8>().prop_map(|status| Body::RtsTrackingData { status }),
        arb_name(6).prop_map(|s| Body::Get {
            suffix: format!("X{s}")
        }),
    ]
}

fn arb_message() -> impl Strategy<Value = Message> {
    (
        any::<bool>(),
        arb_name(20),
        any::<u64>(),
        any::<u32>(),
        proptest::collection::vec((arb_name(12), "\\PC{0,12}"), 0..3),
        arb_body(),
    )
        .prop_map(|(v2, device_name, ts, id, meta, body)| Message {
            version: if v2 { HeaderVersion::V2 } else { HeaderVersion::V1 },
            device_name,
            timestamp: Timestamp(ts),
            message_id: if v2 { id } else { 0 },
            metadata: if v2 { meta } else { vec![] },
            body,
        })
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 200, ..ProptestConfig::default() })]

    #[test]
    fn messages_round_trip_through_any_chunking(
        msgs in proptest::collection::vec(arb_message(), 1..6),
        chunks in proptest::collection::vec(1usize..200, 1..8),
    ) {
        let bytes: Vec<u8> = msgs.iter().flat_map(|m| m.encode().unwrap()).collect();
        let out = decode_all(&bytes, 1 << 20, &chunks);
        let out: Vec<Message> = out.into_iter().map(|r| r.unwrap()).collect();
        prop_assert_eq!(out, msgs);
    }

    #[test]
    fn random_bytes_never_panic(
        bytes in proptest::collection::vec(any::<u8>(), 0..600),
        chunks in proptest::collection::vec(1usize..64, 1..5),
    ) {
        let _ = decode_all(&bytes, 256, &chunks);
        let _ = decode_message(&bytes);
    }

    #[test]
    fn random_bodies_behind_valid_headers_never_panic(
        v2 in any::<bool>(),
        type_idx in 0usize..8,
        body in proptest::collection::vec(any::<u8>(), 0..300),
    ) {
        let types = ["TRANSFORM", "STATUS", "TDATA", "STT_TDATA", "STP_TDATA", "RTS_TDATA", "GET_TRANS", "IMAGE"];
        let mut h = vec![0u8, if v2 { 2 } else { 1 }];
        let mut t = types[type_idx].as_bytes().to_vec();
        t.resize(12, 0);
        h.extend(t);
        h.extend([0u8; 20]);
        h.extend(0u64.to_be_bytes());
        h.extend((body.len() as u64).to_be_bytes());
        h.extend(crc64(&body).to_be_bytes());
        h.extend(&body);
        let _ = decode_message(&h);
        let _ = decode_all(&h, 1 << 10, &[13]);
    }
}

// ---------------------------------------------------------------- server

fn capture_log() -> (emcal::devices::igtl::server::LogFn, Arc<Mutex<Vec<String>>>) {
    let lines = Arc::new(Mutex::new(Vec::new()));
    let l2 = lines.clone();
    (
        Arc::new(move |s: &str| l2.lock().unwrap().push(s.to_string())),
        lines,
    )
}

fn test_server(queue: usize) -> (IgtlServer, Arc<Mutex<Vec<String>>>) {
    let (log, lines) = capture_log();
    let server = IgtlServer::bind(ServerOptions {
        bind: SocketAddr::from(([127, 0, 0, 1], 0)),
        queue_capacity: queue,
        log,
        ..ServerOptions::default()
    })
    .unwrap();
    (server, lines)
}

fn test_pose(i: usize) -> Pose {
    let a = 0.01 * i as f64;
    let (s, c) = (0.5 * a).sin_cos();
    pose_from_parts([i as f64, -0.5 * i as f64, 250.0], [c, 0.0, s * 0.6, s * 0.8]).unwrap()
}

/// Read messages from a raw socket until `n` TRANSFORMs (or `deadline`).
fn read_transforms(s: &mut TcpStream, n: usize, deadline: Instant) -> Vec<Message> {
    read_transforms_until(s, deadline, |got| got.len() >= n)
}

/// Read the TRANSFORMs (other messages skipped) from a raw socket until
/// `done` holds for those read so far, the peer closes, or `deadline`.
fn read_transforms_until(
    s: &mut TcpStream,
    deadline: Instant,
    done: impl Fn(&[Message]) -> bool,
) -> Vec<Message> {
    s.set_read_timeout(Some(Duration::from_millis(200))).unwrap();
    let mut d = Decoder::default();
    let mut out = Vec::new();
    let mut buf = [0u8; 8192];
    while !done(&out) && Instant::now() < deadline {
        match s.read(&mut buf) {
            Ok(0) => break,
            Ok(k) => d.push(&buf[..k]),
            Err(_) => continue,
        }
        while let Some(m) = d.next_message() {
            let m = m.unwrap();
            if matches!(m.body, Body::Transform(_)) {
                out.push(m);
            }
        }
    }
    out
}

fn translation_x(m: &Message) -> f32 {
    match &m.body {
        Body::Transform(t) => t.elements[9],
        _ => f32::NAN,
    }
}

#[test]
fn server_serves_several_clients_at_once() {
    let (server, _log) = test_server(1024);
    let mut clients: Vec<TcpStream> = (0..3)
        .map(|_| TcpStream::connect(server.local_addr()).unwrap())
        .collect();
    assert!(server.wait_for_clients(3, Duration::from_secs(10)));
    let n = 200;
    for i in 0..n {
        server.publish(&CorrectedPose {
            t_s: 1000.0 + i as f64 * 0.025,
            valid: true,
            receiver_in_transmitter: test_pose(i),
            inside: true,
            expected_error_mm: f64::NAN,
        });
    }
    let deadline = Instant::now() + Duration::from_secs(15);
    for c in &mut clients {
        let got = read_transforms(c, n, deadline);
        assert_eq!(got.len(), n);
        for (i, m) in got.iter().enumerate() {
            assert_eq!(m.device_name, "CorrectedReceiver");
            assert_eq!(m.version, HeaderVersion::V1, "no v3 hello, so v1");
            assert_eq!(translation_x(m), i as f32);
            assert!((m.timestamp.to_secs_f64() - (1000.0 + i as f64 * 0.025)).abs() < 1e-6);
        }
    }
}

#[test]
fn slow_client_drops_its_oldest_messages_and_memory_stays_bounded() {
    let cap = 16;
    let (server, log) = test_server(cap);
    let mut fast = TcpStream::connect(server.local_addr()).unwrap();
    let mut slow = TcpStream::connect(server.local_addr()).unwrap();
    assert!(server.wait_for_clients(2, Duration::from_secs(10)));
    // the fast client reads everything on its own thread
    let n: usize = 300_000; // ~32 MB of TRANSFORMs: more than loopback socket buffers hold
    let fast_reader = std::thread::spawn(move || {
        let got = read_transforms(&mut fast, usize::MAX, Instant::now() + Duration::from_secs(20));
        got.iter().map(translation_x).collect::<Vec<f32>>()
    });
    let mut max_queued = 0;
    for i in 0..n {
        server.publish(&CorrectedPose {
            t_s: i as f64,
            valid: true,
            receiver_in_transmitter: Pose::translation(i as f64, 0.0, 0.0),
            inside: true,
            expected_error_mm: f64::NAN,
        });
        if i % 1000 == 0 {
            max_queued = server
                .clients()
                .iter()
                .map(|c| c.queued)
                .max()
                .unwrap_or(0)
                .max(max_queued);
        }
    }
    assert!(max_queued <= cap, "queue grew to {max_queued}");
    let slow_info = server
        .clients()
        .into_iter()
        .max_by_key(|c| c.messages_dropped)
        .unwrap();
    assert!(slow_info.messages_dropped > 0);
    assert!(
        log.lock().unwrap().iter().any(|l| l.contains("too slow")),
        "{:?}",
        log.lock().unwrap()
    );
    // now the slow client reads: it gets far fewer than n, ending with the
    // newest (only TRANSFORMs: the first STATUS may have got through)
    let newest = (n - 1) as f32;
    let xs: Vec<f32> = read_transforms_until(&mut slow, Instant::now() + Duration::from_secs(20), |got| {
        got.last().map(translation_x) == Some(newest)
    })
    .iter()
    .map(translation_x)
    .collect();
    assert_eq!(xs.last(), Some(&((n - 1) as f32)), "the newest pose arrives");
    assert!(xs.len() < n, "slow client got {} of {n}", xs.len());
    assert!(xs.windows(2).all(|w| w[0] < w[1]), "order kept, oldest dropped");
    drop(server); // closes the fast client's connection
    let fast_xs = fast_reader.join().unwrap();
    assert_eq!(fast_xs.last(), Some(&((n - 1) as f32)));
    assert!(fast_xs.windows(2).all(|w| w[0] < w[1]));
}

#[test]
fn server_answers_queries_negotiates_v3_and_rejects_oversized_input() {
    let (server, log) = test_server(64);
    let mut c = TcpStream::connect(server.local_addr()).unwrap();
    assert!(server.wait_for_clients(1, Duration::from_secs(10)));
    // v3 hello (a STATUS with metadata, as Slicer sends), then GET_TRANS
    let hello = Message {
        version: HeaderVersion::V2,
        device_name: "Slicer".into(),
        timestamp: Timestamp(0),
        message_id: 1,
        metadata: vec![("dummy".into(), "x".into())],
        body: Body::Status(Status {
            code: 1,
            subcode: 0,
            error_name: String::new(),
            message: String::new(),
        }),
    };
    c.write_all(&hello.encode().unwrap()).unwrap();
    assert!(server.wait_until(Duration::from_secs(10), |cl| {
        cl.iter().any(|x| x.header_version == 2)
    }));
    server.publish(&CorrectedPose {
        t_s: 5.0,
        valid: true,
        receiver_in_transmitter: test_pose(3),
        inside: false,
        expected_error_mm: f64::NAN,
    });
    let get = Message::v1(
        "",
        Timestamp(0),
        Body::Get {
            suffix: "TRANS".into(),
        },
    );
    c.write_all(&get.encode().unwrap()).unwrap();
    let got = read_transforms(&mut c, 2, Instant::now() + Duration::from_secs(10));
    assert_eq!(got.len(), 2, "the pushed transform and the GET_TRANS answer");
    for m in &got {
        assert_eq!(m.version, HeaderVersion::V2);
        assert_eq!(m.meta("CorrectionStatus"), Some("OUTSIDE"));
        assert_eq!(m.meta("TransformStatus"), Some("OK"));
        assert_eq!(translation_x(m), 3.0);
    }
    // a header declaring a 1 GiB body: logged and disconnected
    let mut huge = Message::v1("X", Timestamp(0), Body::StopTrackingData)
        .encode()
        .unwrap();
    huge[42..50].copy_from_slice(&(1u64 << 30).to_be_bytes());
    c.write_all(&huge).unwrap();
    assert!(server.wait_until(Duration::from_secs(10), |cl| cl.is_empty()));
    c.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
    let mut rest = Vec::new();
    let _ = c.read_to_end(&mut rest); // ends: the server closed the connection
    let log = log.lock().unwrap();
    // STP_TDATA bodies are never big: an absurd size, not a body to skip
    assert!(
        log.iter()
            .any(|l| l.contains("declares an absurd 1073741824-byte body")),
        "{log:?}"
    );
    assert!(
        log.iter().any(|l| l.contains("rejected malformed input")),
        "{log:?}"
    );
}

// ---------------------------------------------------------------- pyigtl peers

fn peer_script(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/peers")
        .join(name)
}

/// True if python3 with pyigtl is available; panics when it is missing and
/// EMCAL_REQUIRE_PEERS=1 (CI), otherwise prints a note.
pub(crate) fn pyigtl_available() -> bool {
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

pub(crate) struct Peer {
    child: Child,
    lines: Receiver<String>,
}

impl Peer {
    pub(crate) fn spawn(script: &str, args: &[String]) -> Peer {
        let mut child = Command::new("python3")
            .arg(peer_script(script))
            .args(args)
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .unwrap();
        Peer {
            lines: line_channel(child.stdout.take().unwrap()),
            child,
        }
    }
    /// Next line, waiting at most until `deadline`.
    pub(crate) fn line(&self, deadline: Instant) -> String {
        let left = deadline.saturating_duration_since(Instant::now());
        self.lines
            .recv_timeout(left)
            .expect("peer did not answer in time")
    }
    /// Lines until "DONE".
    pub(crate) fn until_done(&self, deadline: Instant) -> Vec<String> {
        let mut out = Vec::new();
        loop {
            let l = self.line(deadline);
            if l == "DONE" {
                return out;
            }
            out.push(l);
        }
    }
}

impl Drop for Peer {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

pub(crate) fn line_channel(r: impl Read + Send + 'static) -> Receiver<String> {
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

pub(crate) fn json(l: &str) -> serde_json::Value {
    serde_json::from_str(l).unwrap_or_else(|e| panic!("peer line '{l}': {e}"))
}

fn matrix_of(v: &serde_json::Value) -> [[f64; 4]; 4] {
    let mut m = [[0.0; 4]; 4];
    for (r, row) in v.as_array().unwrap().iter().enumerate() {
        for (c, x) in row.as_array().unwrap().iter().enumerate() {
            m[r][c] = x.as_f64().unwrap();
        }
    }
    m
}

fn assert_pose_matches(pose: &Pose, m: &[[f64; 4]; 4], what: &str) {
    let h = pose.to_homogeneous();
    for r in 0..3 {
        for c in 0..4 {
            let tol = if c == 3 { 1e-4 } else { 1e-6 };
            assert!(
                (h[(r, c)] - m[r][c]).abs() < tol,
                "{what}: element ({r},{c}) {} vs peer {}",
                h[(r, c)],
                m[r][c]
            );
        }
    }
}

#[test]
fn client_records_a_pyigtl_servers_transforms_and_reconnects() {
    if !pyigtl_available() {
        return;
    }
    let deadline = Instant::now() + Duration::from_secs(20);
    let rounds = 4;
    let peer = Peer::spawn(
        "igtl_server_peer.py",
        &[
            "--connections".into(),
            "2".into(),
            "--count".into(),
            rounds.to_string(),
        ],
    );
    let ready = peer.line(deadline);
    let port: u16 = ready.strip_prefix("READY ").expect(&ready).parse().unwrap();
    let options = IgtlOptions {
        clock: IgtlClock::Device,
        ..IgtlOptions::default()
    };
    let mut tracker = IgtlTracker::connect(&format!("127.0.0.1:{port}"), &options).unwrap();
    let expected_n = 2 * rounds * 6;
    let mut samples = Vec::new();
    let mut warnings = Vec::new();
    while samples.len() < expected_n && Instant::now() < deadline {
        samples.extend(tracker.read().unwrap());
        warnings.extend(tracker.take_warnings());
    }
    tracker.shutdown(); // the peer waits for our side to close
    let expected: Vec<serde_json::Value> = peer.until_done(deadline).iter().map(|l| json(l)).collect();
    assert_eq!(expected.len(), expected_n);
    assert_eq!(samples.len(), expected_n, "warnings: {warnings:?}");
    for (i, (s, e)) in samples.iter().zip(&expected).enumerate() {
        let tool = match e["name"].as_str().unwrap() {
            "StylusToTracker" => Tool::Stylus,
            "GeneratorToTracker" => Tool::Generator,
            "ReceiverToTransmitter" => Tool::Receiver,
            other => panic!("{other}"),
        };
        assert_eq!(s.tool, tool, "sample {i}");
        assert_eq!(s.device, tool.device());
        assert_eq!(s.valid, e["valid"].as_bool().unwrap(), "sample {i}");
        let t = e["timestamp"].as_f64().unwrap();
        assert!(
            (s.t_host_s - t).abs() < 1e-6,
            "sample {i}: t {} vs {t}",
            s.t_host_s
        );
        let raw = s.frame.expect("device time stamp kept in frame");
        assert!((raw as f64 / 4_294_967_296.0 - t).abs() < 1e-6);
        if s.valid {
            assert_pose_matches(
                &s.tool_in_device,
                &matrix_of(&e["matrix"]),
                &format!("sample {i}"),
            );
        }
    }
    let w = warnings.join("\n");
    assert!(w.contains("unknown message type 'STRING'"), "{w}");
    assert!(w.contains("'NeedleToTracker' (not mapped"), "{w}");
    assert!(w.contains("reconnected"), "{w}");
}

#[test]
fn pyigtl_clients_decode_the_servers_stream_v1_and_v3() {
    if !pyigtl_available() {
        return;
    }
    let deadline = Instant::now() + Duration::from_secs(20);
    let (server, _log) = test_server(1024);
    let port = server.local_addr().port().to_string();
    let n = 40;
    let v3 = Peer::spawn(
        "igtl_client_peer.py",
        &[
            "--port".into(),
            port.clone(),
            "--count".into(),
            n.to_string(),
            "--hello".into(),
        ],
    );
    let v1 = Peer::spawn(
        "igtl_client_peer.py",
        &["--port".into(), port, "--count".into(), n.to_string()],
    );
    assert_eq!(v3.line(deadline), "CONNECTED");
    assert_eq!(v1.line(deadline), "CONNECTED");
    assert!(server.wait_until(Duration::from_secs(15), |c| c.len() == 2
        && c.iter().filter(|x| x.header_version == 2).count() == 1));
    let poses: Vec<CorrectedPose> = (0..n)
        .map(|i| CorrectedPose {
            t_s: 1_700_000_000.0 + 0.025 * i as f64,
            valid: true,
            receiver_in_transmitter: test_pose(7 * i),
            inside: (i / 10) % 2 == 0,
            // unknown for every 7th pose: no metadata key then
            expected_error_mm: if i % 7 == 3 {
                f64::NAN
            } else {
                0.25 + 0.125 * i as f64
            },
        })
        .collect();
    for p in &poses {
        server.publish(p);
    }
    for (peer, is_v3) in [(&v3, true), (&v1, false)] {
        let lines: Vec<serde_json::Value> = peer.until_done(deadline).iter().map(|l| json(l)).collect();
        let transforms: Vec<_> = lines.iter().filter(|l| l["type"] == "TRANSFORM").collect();
        let statuses = lines.iter().filter(|l| l["type"] == "STATUS").count();
        assert_eq!(transforms.len(), n);
        assert_eq!(
            statuses, 4,
            "one STATUS per inside/outside change (and the first)"
        );
        for (i, (t, p)) in transforms.iter().zip(&poses).enumerate() {
            assert_eq!(t["device"], "CorrectedReceiver");
            assert_pose_matches(
                &p.receiver_in_transmitter,
                &matrix_of(&t["matrix"]),
                &format!("pose {i}"),
            );
            assert!((t["timestamp"].as_f64().unwrap() - p.t_s).abs() < 1e-6);
            if is_v3 {
                assert_eq!(t["header_version"], 2);
                let want = if p.inside { "INSIDE" } else { "OUTSIDE" };
                assert_eq!(t["metadata"]["CorrectionStatus"], want, "pose {i}");
                assert_eq!(t["metadata"]["TransformStatus"], "OK");
                match t["metadata"]["expected_error_mm"].as_str() {
                    Some(v) => assert!(
                        (v.parse::<f64>().unwrap() - p.expected_error_mm).abs() < 1e-3,
                        "pose {i}: {v} vs {}",
                        p.expected_error_mm
                    ),
                    None => assert!(p.expected_error_mm.is_nan(), "pose {i}: no expected_error_mm"),
                }
            } else {
                assert_eq!(t["header_version"], 1);
                assert!(t["metadata"].as_object().unwrap().is_empty());
            }
        }
    }
}

#[test]
fn emcal_serve_streams_corrected_poses_that_pyigtl_decodes() {
    use emcal::core::sample::{Device, Recording, Sample};
    if !pyigtl_available() {
        return;
    }
    let deadline = Instant::now() + Duration::from_secs(20);
    let dir = tempfile::tempdir().unwrap();
    let model_path = dir.path().join("model.json");
    let model = crate::common::write_constant_model(
        &model_path,
        [0.0, 0.0, 250.0],
        [1.5, -2.0, 0.75],
        [0.01, 0.0, -0.02],
    );
    // receiver rows inside and outside the fitted box, one invalid, and
    // optical rows that serve must ignore
    let mut samples = Vec::new();
    for i in 0..30usize {
        let inside = i % 7 != 3;
        let mut pose = test_pose(5 * i);
        pose.translation.vector.x = if inside { -80.0 + 5.0 * i as f64 } else { 180.0 };
        samples.push(Sample {
            device: Device::Magnetic,
            tool: Tool::Receiver,
            t_host_s: 100.0 + 0.025 * i as f64,
            valid: i != 11,
            tool_in_device: pose,
            frame: None,
        });
        samples.push(Sample {
            device: Device::Optical,
            tool: Tool::Stylus,
            t_host_s: 100.0 + 0.025 * i as f64 + 0.01,
            valid: true,
            tool_in_device: Pose::identity(),
            frame: None,
        });
    }
    let rec_path = dir.path().join("rec.csv");
    emcal::io::recording::write_recording(
        &rec_path,
        &Recording {
            samples: samples.clone(),
        },
    )
    .unwrap();
    let valid: Vec<&Sample> = samples
        .iter()
        .filter(|s| s.tool == Tool::Receiver && s.valid)
        .collect();

    let mut serve = Command::new(common_bin())
        .args(["serve", "--model"])
        .arg(&model_path)
        .arg("--magnetic")
        .arg(format!("replay:{}", rec_path.display()))
        .args([
            "--port",
            "0",
            "--wait-clients",
            "1",
            "--replay-speed",
            "0",
            "--header-version",
            "2",
        ])
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let log = line_channel(serve.stderr.take().unwrap());
    let port = loop {
        let l = log
            .recv_timeout(deadline.saturating_duration_since(Instant::now()))
            .expect("serve is listening");
        if let Some(rest) = l.split("listening on 127.0.0.1:").nth(1) {
            break rest.split_whitespace().next().unwrap().to_string();
        }
    };
    let peer = Peer::spawn(
        "igtl_client_peer.py",
        &["--port".into(), port, "--count".into(), valid.len().to_string()],
    );
    assert_eq!(peer.line(deadline), "CONNECTED");
    let lines: Vec<serde_json::Value> = peer.until_done(deadline).iter().map(|l| json(l)).collect();
    let transforms: Vec<_> = lines.iter().filter(|l| l["type"] == "TRANSFORM").collect();
    assert_eq!(transforms.len(), valid.len());
    for (i, (t, s)) in transforms.iter().zip(&valid).enumerate() {
        let c = model.correct(&s.tool_in_device);
        assert_pose_matches(
            &c.receiver_in_transmitter,
            &matrix_of(&t["matrix"]),
            &format!("pose {i}"),
        );
        assert_eq!(
            t["metadata"]["CorrectionStatus"],
            if c.inside { "INSIDE" } else { "OUTSIDE" }
        );
        assert!((t["timestamp"].as_f64().unwrap() - s.t_host_s).abs() < 1e-6);
        // and the correction really moved the pose (the model is not identity)
        let moved =
            (c.receiver_in_transmitter.translation.vector - s.tool_in_device.translation.vector).norm();
        assert!(!c.inside || moved > 1.0, "pose {i} moved {moved} mm");
    }
    let status = serve.wait().unwrap();
    assert!(status.success(), "serve exit {status:?}");
}

fn common_bin() -> PathBuf {
    PathBuf::from(env!("CARGO_BIN_EXE_emcal"))
}

#[test]
fn client_marks_omitted_tdata_tools_and_bad_status_invalid_and_survives_garbage() {
    use std::net::TcpListener;
    let listener = TcpListener::bind("127.0.0.1:0").unwrap();
    let port = listener.local_addr().unwrap().port();
    let ts = |s: f64| Timestamp::from_secs_f64(s);
    let elem = |name: &str, x: f32| TrackingElement {
        name: name.into(),
        kind: 2,
        transform: Transform {
            elements: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0, x, 0.0, 0.0],
        },
    };
    let server = std::thread::spawn(move || {
        // first connection: TDATA with both tools, then only the stylus,
        // then a STATUS "not found" naming the generator, then garbage
        let (mut s, _) = listener.accept().unwrap();
        let mut out = Vec::new();
        out.extend(
            Message::v1(
                "TDATA_2Elem",
                ts(10.0),
                Body::TrackingData(vec![
                    elem("StylusToTracker", 1.0),
                    elem("GeneratorToTracker", 2.0),
                ]),
            )
            .encode()
            .unwrap(),
        );
        out.extend(
            Message::v1(
                "TDATA_1Elem",
                ts(10.25),
                Body::TrackingData(vec![elem("StylusToTracker", 3.0)]),
            )
            .encode()
            .unwrap(),
        );
        out.extend(
            Message::v1(
                "GeneratorToTracker",
                ts(10.5),
                Body::Status(Status {
                    code: 4,
                    subcode: 0,
                    error_name: "NOT_FOUND".into(),
                    message: "marker not visible".into(),
                }),
            )
            .encode()
            .unwrap(),
        );
        out.extend(b"\x00\x09this is not OpenIGTLink at all, just bytes to desynchronise the stream");
        s.write_all(&out).unwrap();
        // the client must drop this connection and come back
        let (mut s2, _) = listener.accept().unwrap();
        s2.write_all(
            &Message::v1(
                "TDATA_1Elem",
                ts(11.0),
                Body::TrackingData(vec![elem("GeneratorToTracker", 4.0)]),
            )
            .encode()
            .unwrap(),
        )
        .unwrap();
        let mut sink = Vec::new();
        let _ = s2.read_to_end(&mut sink);
        let _ = s.read_to_end(&mut sink);
    });
    // PLUS names TDATA frames after their element count (TDATA_<n>Elem), so
    // "omitted" must follow the tools, not the frame's device name
    let options = IgtlOptions {
        clock: IgtlClock::Device,
        announce_v3: false,
        ..IgtlOptions::default()
    };
    let mut t = IgtlTracker::connect(&format!("127.0.0.1:{port}"), &options).unwrap();
    let deadline = Instant::now() + Duration::from_secs(15);
    let mut got = Vec::new();
    let mut warnings = Vec::new();
    while got.len() < 6 && Instant::now() < deadline {
        got.extend(t.read().unwrap());
        warnings.extend(t.take_warnings());
    }
    t.shutdown();
    server.join().unwrap();
    let summary: Vec<(Tool, bool, f64, f64)> = got
        .iter()
        .map(|s| (s.tool, s.valid, s.t_host_s, s.tool_in_device.translation.x))
        .collect();
    assert_eq!(
        summary,
        vec![
            (Tool::Stylus, true, 10.0, 1.0),
            (Tool::Generator, true, 10.0, 2.0),
            (Tool::Stylus, true, 10.25, 3.0),
            (Tool::Generator, false, 10.25, 0.0), // omitted from the frame: not visible
            (Tool::Generator, false, 10.5, 0.0),  // STATUS says not found
            (Tool::Generator, true, 11.0, 4.0),   // after the reconnect
        ],
        "warnings: {warnings:?}"
    );
    let w = warnings.join("\n");
    assert!(w.contains("not OpenIGTLink"), "{w}");
}
