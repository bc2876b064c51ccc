//! NDI Combined API: the codec against the spec's worked examples and
//! property tests, the serial driver against the pty emulator (including its
//! failure modes), and the emulator against NDI's own C API (ndicapi).
// 0.7071 is the spec's literal value; index loops compare parallel arrays.
#![allow(clippy::approx_constant, clippy::needless_range_loop)]

use emcal::core::pose::{Pose, pose_from_parts, pose_to_parts};
use emcal::core::sample::{Device, Sample, Tool};
use emcal::devices::Tracker;
use emcal::devices::ndi::codec::{
    self, Baud, Command, DecodeError, EnableMode, Frame, HandleRecord, HandleState, ReplyDecoder,
    TrackingReply, Transform,
};
use emcal::devices::ndi::emulator::{EmulatedPose, Emulator, EmulatorLog, EmulatorOptions, Fault};
use emcal::devices::ndi::{NdiConfig, NdiTracker, ReplyMode};
use proptest::prelude::*;
use std::collections::BTreeMap;
use std::time::{Duration, Instant};

// ---------------------------------------------------------------- spec examples

#[test]
fn precomputed_command_strings_of_the_spec() {
    let _serial = crate::common::serial_devices();
    let table: [(Command, &[u8]); 12] = [
        (Command::Init, b"INIT:E3A5\r"),
        (Command::Tstart, b"TSTART:5423\r"),
        (Command::Tstop, b"TSTOP:2C14\r"),
        (Command::Tx(0x0801), b"TX:0801C19B\r"),
        (Command::Tx(0x0001), b"TX:0001031A\r"),
        (Command::Bx(0x0801), b"BX:080100EC\r"),
        (Command::Bx(0x0001), b"BX:0001C26D\r"),
        (Command::Phsr(1), b"PHSR:01E03E\r"),
        (Command::Phsr(2), b"PHSR:02E17E\r"),
        (Command::Phsr(3), b"PHSR:0321BF\r"),
        (Command::Phrq, b"PHRQ:*********1****A4C1\r"),
        (
            Command::Comm {
                baud: Baud::B115200,
                handshake: false,
            },
            b"COMM:500000048\r",
        ),
    ];
    for (cmd, wire) in table {
        assert_eq!(
            String::from_utf8_lossy(&cmd.encode()),
            String::from_utf8_lossy(wire),
            "{cmd:?}"
        );
        // and the device side parses it back
        assert_eq!(Command::decode(&wire[..wire.len() - 1]).unwrap(), cmd);
    }
    let back = Command::Comm {
        baud: Baud::B9600,
        handshake: false,
    };
    assert_eq!(back.encode(), b"COMM:000000084\r");
    assert_eq!(codec::frame_command("VER", "0"), b"VER:065EE\r");
    assert_eq!(
        codec::frame_command("GETINFO", "Features.Firmware.Version"),
        b"GETINFO:Features.Firmware.Version0492\r"
    );
    assert_eq!(codec::crc16(b"123456789"), 0xBB3D);
}

const TX_EXAMPLE: &str = "020A+07071+00000+07071+00000+012345-006789-150000+01234000000310001A2B3\n0BMISSING000000310001A2B3\n0000";

const BX_EXAMPLE: [u8; 63] = [
    0xc4, 0xa5, 0x37, 0x00, 0x3b, 0x23, 0x02, 0x0a, 0x01, 0x81, 0x04, 0x35, 0x3f, 0x00, 0x00, 0x00, //
    0x00, 0x81, 0x04, 0x35, 0x3f, 0x00, 0x00, 0x00, 0x00, 0x66, 0xe6, 0xf6, 0x42, 0xae, 0xc7, 0x87, //
    0xc2, 0x00, 0x80, 0xbb, 0xc4, 0x24, 0xb9, 0xfc, 0x3d, 0x31, 0x00, 0x00, 0x00, 0xb3, 0xa2, 0x01, //
    0x00, 0x0b, 0x02, 0x31, 0x00, 0x00, 0x00, 0xb3, 0xa2, 0x01, 0x00, 0x00, 0x00, 0xaf, 0x11,
];

fn assert_example_values(reply: &TrackingReply, tol: f64) {
    assert_eq!(reply.handles.len(), 2);
    assert_eq!(reply.system_status, 0);
    let a = &reply.handles[0];
    assert_eq!(a.handle, 0x0A);
    assert_eq!(a.port_status, 0x31);
    assert_eq!(a.frame, Some(107_187));
    let HandleState::Valid(t) = a.state else {
        panic!("handle 0A should be valid: {a:?}")
    };
    let want_q = [0.7071, 0.0, 0.7071, 0.0];
    let want_t = [123.45, -67.89, -1500.0];
    for i in 0..4 {
        assert!((t.q_wxyz[i] - want_q[i]).abs() < tol, "q {:?}", t.q_wxyz);
    }
    for i in 0..3 {
        assert!(
            (t.translation_mm[i] - want_t[i]).abs() < tol * 100.0,
            "t {:?}",
            t.translation_mm
        );
    }
    assert!((t.error - 0.1234).abs() < tol);
    let b = &reply.handles[1];
    assert_eq!(b.handle, 0x0B);
    assert_eq!(b.state, HandleState::Missing);
    assert_eq!(b.port_status, 0x31);
    assert_eq!(b.frame, Some(107_187));
}

#[test]
fn worked_tx_example_decodes_to_the_stated_values() {
    let _serial = crate::common::serial_devices();
    assert_eq!(TX_EXAMPLE.len(), 102);
    assert_eq!(codec::crc16(TX_EXAMPLE.as_bytes()), 0xEEE1);
    let mut wire = TX_EXAMPLE.as_bytes().to_vec();
    wire.extend_from_slice(b"EEE1\r");
    let mut d = ReplyDecoder::new();
    d.feed(&wire);
    let Some(Ok(Frame::Text(payload))) = d.next_frame() else {
        panic!("no text frame")
    };
    let reply = codec::parse_tx(&payload).unwrap();
    assert_example_values(&reply, 1e-9);
    // encoding the decoded reply gives the spec's bytes back
    assert_eq!(codec::encode_tx_payload(&reply), TX_EXAMPLE);
    assert_eq!(codec::encode_text_reply(TX_EXAMPLE), wire);
}

#[test]
fn worked_bx_example_decodes_to_the_stated_values() {
    let _serial = crate::common::serial_devices();
    assert_eq!(codec::crc16(&BX_EXAMPLE[..4]), 0x233B);
    assert_eq!(codec::crc16(&BX_EXAMPLE[6..61]), 0x11AF);
    let mut d = ReplyDecoder::new();
    // fed byte by byte: a streaming decoder must not need the whole reply at once
    let mut frames = Vec::new();
    for b in BX_EXAMPLE {
        d.feed(&[b]);
        while let Some(f) = d.next_frame() {
            frames.push(f);
        }
    }
    assert_eq!(frames.len(), 1);
    let Ok(Frame::Binary(body)) = &frames[0] else {
        panic!("{frames:?}")
    };
    assert_eq!(body.len(), 55);
    let reply = codec::parse_bx(body).unwrap();
    assert_example_values(&reply, 1e-6);
    let again = codec::encode_binary_reply(&codec::encode_bx_body(&reply));
    assert_eq!(again, BX_EXAMPLE.to_vec());
}

#[test]
fn error_replies_map_to_the_spec_messages() {
    let _serial = crate::common::serial_devices();
    let mut d = ReplyDecoder::new();
    d.feed(b"ERROR016BC2\rOKAYA896\rRESETBE6F\r");
    let mut payloads = Vec::new();
    while let Some(f) = d.next_frame() {
        let Ok(Frame::Text(p)) = f else { panic!("{f:?}") };
        payloads.push(p);
    }
    assert_eq!(payloads, ["ERROR01", "OKAY", "RESET"]);
    assert_eq!(codec::text_status("ERROR01"), codec::TextStatus::Error(1));
    assert_eq!(codec::describe_error(0x01), "ERROR01: invalid command");
    assert_eq!(
        codec::describe_error(0x0D),
        "ERROR0D: no tool assigned to the port handle"
    );
    assert_eq!(
        codec::describe_error(0x06),
        "ERROR06: unable to set up new communication parameters"
    );
    assert_eq!(codec::text_status("OKAY"), codec::TextStatus::Okay);
    assert_eq!(codec::text_status("RESET"), codec::TextStatus::Reset);
    // a bad CRC is reported, and the next good reply still comes through
    d.feed(b"OKAYA897\rOKAYA896\r");
    assert_eq!(d.next_frame(), Some(Err(DecodeError::TextCrc { line_len: 8 })));
    assert_eq!(d.next_frame(), Some(Ok(Frame::Text("OKAY".into()))));
}

#[test]
fn pvwr_sends_a_rom_as_sixteen_64_byte_chunks() {
    let _serial = crate::common::serial_devices();
    let rom: Vec<u8> = b"NDI\0"
        .iter()
        .copied()
        .chain((0..748u32).map(|i| (i * 7) as u8))
        .collect();
    let chunks = codec::pvwr_chunks(&rom).unwrap();
    assert_eq!(chunks.len(), 16);
    assert_eq!(chunks[15].0, 0x03C0);
    let mut image: Vec<u8> = chunks.iter().flat_map(|(_, c)| c.iter().copied()).collect();
    assert!(image[752..].iter().all(|&b| b == 0));
    image.truncate(752);
    assert_eq!(image, rom);
    let cmd = Command::Pvwr {
        handle: 0x0A,
        address: chunks[1].0,
        data: chunks[1].1,
    };
    let wire = cmd.encode();
    // PVWR: hh aaaa + 128 hex chars, upper case, then CRC and CR
    assert!(wire.starts_with(b"PVWR:0A0040"));
    assert_eq!(wire.len(), 5 + 2 + 4 + 128 + 4 + 1);
    assert_eq!(Command::decode(&wire[..wire.len() - 1]).unwrap(), cmd);
    assert!(codec::pvwr_chunks(&[0u8; 1025]).is_err());
}

#[test]
fn phsr_and_phrq_replies() {
    let _serial = crate::common::serial_devices();
    assert_eq!(
        codec::parse_phsr("020A0310B031").unwrap(),
        vec![(0x0A, 0x031), (0x0B, 0x031)]
    );
    assert_eq!(codec::parse_phsr("00").unwrap(), vec![]);
    assert!(codec::parse_phsr("03").is_err());
    assert_eq!(codec::parse_phrq("0A").unwrap(), 0x0A);
    assert!(codec::parse_phrq("XYZ").is_err());
    assert_eq!(
        Command::Pena(0x0A, EnableMode::Dynamic).encode()[..8].to_vec(),
        b"PENA:0AD".to_vec()
    );
    // commands with a bad CRC are refused with ERROR04 by the device side
    assert_eq!(Command::decode(b"INIT:E3A6").unwrap_err().error_code(), 0x04);
    // the space form carries no CRC
    assert_eq!(Command::decode(b"TX 0801").unwrap(), Command::Tx(0x0801));
}

// ---------------------------------------------------------------- properties

fn arb_transform() -> impl Strategy<Value = Transform> {
    (
        prop::array::uniform4(-1.0f64..1.0),
        prop::array::uniform3(-3000.0f64..3000.0),
        0.0f64..2.0,
    )
        .prop_map(|(q, t, e)| Transform {
            q_wxyz: q,
            translation_mm: t,
            error: e,
        })
}

fn arb_record() -> impl Strategy<Value = HandleRecord> {
    (any::<u8>(), 0u8..3, arb_transform(), any::<u32>(), any::<u32>()).prop_map(|(h, kind, t, ps, f)| {
        match kind {
            0 => HandleRecord {
                handle: h,
                state: HandleState::Valid(t),
                port_status: ps,
                frame: Some(f),
            },
            1 => HandleRecord {
                handle: h,
                state: HandleState::Missing,
                port_status: ps,
                frame: Some(f),
            },
            _ => HandleRecord {
                handle: h,
                state: HandleState::Disabled,
                port_status: 0,
                frame: None,
            },
        }
    })
}

fn arb_reply() -> impl Strategy<Value = TrackingReply> {
    (prop::collection::vec(arb_record(), 0..8), any::<u16>()).prop_map(|(handles, s)| TrackingReply {
        handles,
        system_status: s,
    })
}

fn close_replies(a: &TrackingReply, b: &TrackingReply, q_tol: f64, t_tol: f64) -> bool {
    a.system_status == b.system_status
        && a.handles.len() == b.handles.len()
        && a.handles.iter().zip(&b.handles).all(|(x, y)| {
            x.handle == y.handle
                && x.port_status == y.port_status
                && x.frame == y.frame
                && match (&x.state, &y.state) {
                    (HandleState::Valid(p), HandleState::Valid(q)) => {
                        (0..4).all(|i| (p.q_wxyz[i] - q.q_wxyz[i]).abs() <= q_tol)
                            && (0..3).all(|i| (p.translation_mm[i] - q.translation_mm[i]).abs() <= t_tol)
                            && (p.error - q.error).abs() <= q_tol
                    }
                    (s, t) => s == t,
                }
        })
}

fn decode_all(d: &mut ReplyDecoder) -> Vec<Result<Frame, DecodeError>> {
    let mut v = Vec::new();
    while let Some(f) = d.next_frame() {
        v.push(f);
    }
    v
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 256, ..ProptestConfig::default() })]

    #[test]
    fn random_bytes_never_panic(bytes in prop::collection::vec(any::<u8>(), 0..600), cut in 0usize..600) {
        let mut d = ReplyDecoder::new();
        let cut = cut.min(bytes.len());
        d.feed(&bytes[..cut]);
        let mut out = decode_all(&mut d);
        d.feed(&bytes[cut..]);
        out.extend(decode_all(&mut d));
        for f in out.into_iter().flatten() {
            match f {
                Frame::Text(p) => { let _ = codec::parse_tx(&p); let _ = codec::parse_phsr(&p); }
                Frame::Binary(b) => { let _ = codec::parse_bx(&b); }
            }
        }
        let _ = codec::parse_bx(&bytes);
        let _ = codec::parse_tx(&String::from_utf8_lossy(&bytes));
        let _ = Command::decode(&bytes);
        prop_assert!(d.buffered() <= bytes.len());
    }

    #[test]
    fn printable_noise_never_panics_the_text_parsers(s in "[0-9A-F+\\-MISNGDABLE\n]{0,300}") {
        let _ = codec::parse_tx(&s);
        let _ = codec::parse_phsr(&s);
        let _ = codec::parse_phrq(&s);
        let _ = Command::decode(s.as_bytes());
    }

    #[test]
    fn bx_round_trip(reply in arb_reply(), cuts in prop::collection::vec(0usize..400, 0..5)) {
        let wire = codec::encode_binary_reply(&codec::encode_bx_body(&reply));
        let mut d = ReplyDecoder::new();
        let mut cuts = cuts; cuts.sort();
        let mut at = 0;
        let mut frames = Vec::new();
        for c in cuts.into_iter().map(|c| c.min(wire.len())).chain([wire.len()]) {
            if c < at { continue; }
            d.feed(&wire[at..c]);
            at = c;
            frames.extend(decode_all(&mut d));
        }
        prop_assert_eq!(frames.len(), 1);
        let Ok(Frame::Binary(body)) = &frames[0] else { panic!("{:?}", frames) };
        let back = codec::parse_bx(body).unwrap();
        // BX carries f32: relative precision ~6e-8
        prop_assert!(close_replies(&reply, &back, 1e-6, 1e-3), "{:?} vs {:?}", reply, back);
    }

    #[test]
    fn tx_round_trip(reply in arb_reply()) {
        let wire = codec::encode_text_reply(&codec::encode_tx_payload(&reply));
        let mut d = ReplyDecoder::new();
        d.feed(&wire);
        let frames = decode_all(&mut d);
        prop_assert_eq!(frames.len(), 1);
        let Ok(Frame::Text(p)) = &frames[0] else { panic!("{:?}", frames) };
        let back = codec::parse_tx(p).unwrap();
        // TX resolution: 1e-4 (quaternion, error) and 0.01 mm
        prop_assert!(close_replies(&reply, &back, 0.5e-4 + 1e-12, 0.005 + 1e-9), "{:?} vs {:?}", reply, back);
    }

    #[test]
    fn binary_reply_after_garbage_is_recovered(reply in arb_reply(), garbage in prop::collection::vec(any::<u8>(), 0..80)) {
        let mut wire = garbage.clone();
        wire.extend(codec::encode_binary_reply(&codec::encode_bx_body(&reply)));
        let mut d = ReplyDecoder::new();
        d.feed(&wire);
        let frames = decode_all(&mut d);
        let bodies: Vec<&Vec<u8>> = frames.iter().filter_map(|f| match f { Ok(Frame::Binary(b)) => Some(b), _ => None }).collect();
        prop_assert_eq!(bodies.last().copied(), Some(&codec::encode_bx_body(&reply)));
    }

    #[test]
    fn text_reply_after_terminated_garbage_is_recovered(reply in arb_reply(), garbage in prop::collection::vec(any::<u8>(), 0..80)) {
        // garbage that ends in a CR (a broken line) must not eat the next reply
        let mut wire = garbage;
        wire.push(b'\r');
        let payload = codec::encode_tx_payload(&reply);
        wire.extend(codec::encode_text_reply(&payload));
        let mut d = ReplyDecoder::new();
        d.feed(&wire);
        let frames = decode_all(&mut d);
        prop_assert_eq!(frames.last(), Some(&Ok(Frame::Text(payload))));
    }

    #[test]
    fn command_round_trip(h in any::<u8>(), opt in any::<u16>(), addr in 0u16..16, data in prop::array::uniform32(any::<u8>()), which in 0usize..10) {
        let mut chunk = [0u8; 64];
        chunk[..32].copy_from_slice(&data);
        chunk[32..].copy_from_slice(&data);
        let cmd = match which {
            0 => Command::Init,
            1 => Command::Comm { baud: Baud::ALL[usize::from(h) % 9], handshake: h % 2 == 1 },
            2 => Command::Phsr(h % 5),
            3 => Command::Phrq,
            4 => Command::Phf(h),
            5 => Command::Pinit(h),
            6 => Command::Pena(h, EnableMode::Static),
            7 => Command::Pvwr { handle: h, address: addr * 64, data: chunk },
            8 => Command::Tx(opt),
            _ => Command::Bx(opt),
        };
        let wire = cmd.encode();
        prop_assert_eq!(wire.last(), Some(&b'\r'));
        prop_assert_eq!(Command::decode(&wire[..wire.len() - 1]).unwrap(), cmd);
    }
}

// ---------------------------------------------------------------- driver + emulator

fn rom(seed: u8, len: usize) -> Vec<u8> {
    b"NDI\0"
        .iter()
        .copied()
        .chain((4..len).map(|i| (i as u8).wrapping_mul(31).wrapping_add(seed)))
        .collect()
}

fn pose(i: usize, slot: usize) -> Pose {
    let a = 0.05 * i as f64 + slot as f64;
    let (s, c) = (a / 2.0).sin_cos();
    let n = (1.0f64 + 0.25 + 0.04).sqrt();
    pose_from_parts(
        [
            100.0 + 3.0 * i as f64,
            -50.0 + slot as f64 * 40.0,
            -1400.0 + 0.5 * i as f64,
        ],
        [c, s / n, 0.5 * s / n, 0.2 * s / n],
    )
    .unwrap()
}

/// `n` frames for `slots` tools; some frames have a tool missing or out of volume.
fn frames(n: usize, slots: usize) -> Vec<Vec<EmulatedPose>> {
    (0..n)
        .map(|i| {
            (0..slots)
                .map(|s| match (i + s) % 9 {
                    4 => EmulatedPose::Missing,
                    7 => EmulatedPose::OutOfVolume(pose(i, s)),
                    _ => EmulatedPose::Visible(pose(i, s)),
                })
                .collect()
        })
        .collect()
}

fn fast_config(path: &str, device: Device, mode: ReplyMode) -> NdiConfig {
    let mut c = NdiConfig::new(path, device);
    c.mode = mode;
    c.baud = Baud::B921600; // ignored on a pty
    c.reply_timeout = Duration::from_millis(300);
    c.probe_timeout = Duration::from_millis(300);
    c.reset_timeout = Duration::from_millis(100);
    c.silence_timeout = Duration::from_millis(500);
    c.reconnect_attempts = 2;
    c.reconnect_delay = Duration::from_millis(50);
    c.max_frame_step = 1;
    c
}

struct Run {
    samples: Vec<Sample>,
    warnings: Vec<String>,
    error: Option<String>,
}

/// Read until `want` distinct frames per tool arrived, the tracker fails, or 10 s pass.
fn run(tracker: &mut NdiTracker, want_last_frame: u64) -> Run {
    let mut r = Run {
        samples: Vec::new(),
        warnings: Vec::new(),
        error: None,
    };
    let deadline = Instant::now() + Duration::from_secs(10);
    while Instant::now() < deadline {
        let res = tracker.read();
        r.warnings.extend(tracker.take_warnings());
        match res {
            Ok(s) => r.samples.extend(s),
            Err(e) => {
                r.error = Some(e.to_string());
                break;
            }
        }
        if r.samples.iter().any(|s| s.frame == Some(want_last_frame)) {
            break;
        }
    }
    r
}

/// The samples the driver must produce for what the emulator delivered:
/// one per handle and distinct frame, in order.
fn expected_samples(log: &EmulatorLog, tools: &BTreeMap<u8, Tool>) -> Vec<(Tool, u64, bool, Option<Pose>)> {
    let mut last: BTreeMap<u8, u32> = BTreeMap::new();
    let mut out = Vec::new();
    for reply in &log.delivered {
        for rec in &reply.handles {
            let Some(f) = rec.frame else { continue };
            if last.get(&rec.handle) == Some(&f) {
                continue;
            }
            last.insert(rec.handle, f);
            let (valid, pose) = match rec.state {
                HandleState::Valid(t) => (
                    rec.port_status & codec::port_status::OUT_OF_VOLUME == 0,
                    Some(pose_from_parts(t.translation_mm, t.q_wxyz).unwrap()),
                ),
                _ => (false, None),
            };
            out.push((tools[&rec.handle], u64::from(f), valid, pose));
        }
    }
    out
}

fn assert_samples_match(
    got: &[Sample],
    want: &[(Tool, u64, bool, Option<Pose>)],
    device: Device,
    t_tol: f64,
) {
    let got_keys: Vec<(Tool, u64)> = got.iter().map(|s| (s.tool, s.frame.unwrap())).collect();
    let want_keys: Vec<(Tool, u64)> = want.iter().map(|w| (w.0, w.1)).collect();
    assert_eq!(
        got_keys, want_keys,
        "samples (tool, frame) differ from what the emulator delivered"
    );
    for (s, w) in got.iter().zip(want) {
        assert_eq!(s.device, device);
        assert_eq!(s.valid, w.2, "validity of {:?} frame {}", w.0, w.1);
        if let Some(p) = w.3 {
            let (ta, qa) = pose_to_parts(&s.tool_in_device);
            let (tb, qb) = pose_to_parts(&p);
            for i in 0..3 {
                assert!((ta[i] - tb[i]).abs() < t_tol, "{ta:?} vs {tb:?}");
            }
            for i in 0..4 {
                assert!((qa[i] - qb[i]).abs() < 2e-4, "{qa:?} vs {qb:?}");
            }
        }
    }
    // host timestamps never go backwards
    assert!(got.windows(2).all(|w| w[0].t_host_s <= w[1].t_host_s));
}

fn polaris(opts: EmulatorOptions, mode: ReplyMode) -> (Emulator, NdiTracker, Vec<u8>, Vec<u8>) {
    let emu = Emulator::start(opts).unwrap();
    let (stylus_rom, generator_rom) = (rom(1, 752), rom(2, 600));
    let mut cfg = fast_config(emu.path(), Device::Optical, mode);
    cfg.passive_tools = vec![
        (Tool::Stylus, stylus_rom.clone()),
        (Tool::Generator, generator_rom.clone()),
    ];
    let tracker = NdiTracker::open(cfg).unwrap();
    (emu, tracker, stylus_rom, generator_rom)
}

fn polaris_tools() -> BTreeMap<u8, Tool> {
    BTreeMap::from([(0x0A, Tool::Stylus), (0x0B, Tool::Generator)])
}

#[test]
fn polaris_bx_initialises_uploads_roms_and_tracks_every_frame() {
    let _serial = crate::common::serial_devices();
    let n = 30;
    let opts = EmulatorOptions {
        frames: frames(n, 2),
        first_frame: 1000,
        rms_error: 0.12,
        ..EmulatorOptions::default()
    };
    let (emu, mut tracker, stylus_rom, generator_rom) = polaris(opts, ReplyMode::Binary);
    assert_eq!(
        tracker.handle_tools(),
        vec![(0x0A, Tool::Stylus), (0x0B, Tool::Generator)]
    );
    let r = run(&mut tracker, 1000 + n as u64 - 1);
    assert_eq!(r.error, None);
    tracker.shutdown();
    let log = emu.stop();
    // the .rom files arrived intact, zero-padded to 1 KiB
    let mut s = stylus_rom.clone();
    s.resize(1024, 0);
    let mut g = generator_rom.clone();
    g.resize(1024, 0);
    assert_eq!(log.roms.get(&0x0A), Some(&s));
    assert_eq!(log.roms.get(&0x0B), Some(&g));
    assert_eq!(log.baud, 9600, "shutdown must put the device back to 9600");
    assert!(
        log.commands.iter().any(|c| c.starts_with("COMM:6")),
        "COMM to 921600 sent"
    );
    assert!(log.commands.iter().any(|c| c.starts_with("TSTOP")));
    let want = expected_samples(&log, &polaris_tools());
    assert_eq!(want.len(), 2 * n);
    assert_samples_match(&r.samples, &want, Device::Optical, 1e-3);
    // missing and out-of-volume frames are there, as invalid samples
    assert!(r.samples.iter().filter(|s| !s.valid).count() >= 2 * n / 9 * 2 - 2);
    assert!(r.warnings.is_empty(), "{:?}", r.warnings);
}

#[test]
fn polaris_tx_gives_the_same_samples_at_tx_resolution() {
    let _serial = crate::common::serial_devices();
    let n = 20;
    let opts = EmulatorOptions {
        frames: frames(n, 2),
        max_baud: Some(57_600),
        ..EmulatorOptions::default()
    };
    let (emu, mut tracker, _, _) = polaris(opts, ReplyMode::Text);
    let r = run(&mut tracker, n as u64 - 1);
    assert_eq!(r.error, None);
    let log = emu.stop();
    // COMM fell back from 921600 to the fastest rate the device accepts
    assert_eq!(log.baud, 57_600);
    assert!(log.commands.iter().any(|c| c.starts_with("TX:0801")));
    let want = expected_samples(&log, &polaris_tools());
    assert_samples_match(&r.samples, &want, Device::Optical, 0.006);
}

#[test]
fn aurora_wired_sensor_becomes_the_magnetic_receiver() {
    let _serial = crate::common::serial_devices();
    let n = 15;
    let opts = EmulatorOptions {
        wired_handles: 1,
        frames: frames(n, 1),
        ..EmulatorOptions::default()
    };
    let emu = Emulator::start(opts).unwrap();
    let mut cfg = fast_config(emu.path(), Device::Magnetic, ReplyMode::Binary);
    cfg.wired_tools = vec![Tool::Receiver];
    let mut tracker = NdiTracker::open(cfg).unwrap();
    assert_eq!(tracker.handle_tools(), vec![(0x01, Tool::Receiver)]);
    let r = run(&mut tracker, n as u64 - 1);
    assert_eq!(r.error, None);
    let log = emu.stop();
    assert!(log.commands.iter().any(|c| c.starts_with("PINIT:01")));
    assert!(log.commands.iter().any(|c| c.starts_with("PENA:01D")));
    let want = expected_samples(&log, &BTreeMap::from([(0x01, Tool::Receiver)]));
    assert_samples_match(&r.samples, &want, Device::Magnetic, 1e-3);
}

#[test]
fn a_second_aurora_sensor_is_the_witness_receiver_and_none_is_no_warning() {
    use emcal::devices::open::{ndi_config, parse_spec};
    let _serial = crate::common::serial_devices();
    let n = 15;
    for sensors in [2, 1] {
        let opts = EmulatorOptions {
            wired_handles: sensors,
            frames: frames(n, sensors),
            ..EmulatorOptions::default()
        };
        let emu = Emulator::start(opts).unwrap();
        // the tools `emcal record --magnetic ndi:PORT` assigns, with the test's timeouts
        let spec = parse_spec(&format!("ndi:{}", emu.path())).unwrap();
        let mut cfg = ndi_config(&spec, Device::Magnetic, &[]).unwrap();
        let fast = fast_config(emu.path(), Device::Magnetic, ReplyMode::Binary);
        (cfg.reply_timeout, cfg.probe_timeout, cfg.reset_timeout) =
            (fast.reply_timeout, fast.probe_timeout, fast.reset_timeout);
        let mut tracker = NdiTracker::open(cfg).unwrap();
        let tools = BTreeMap::from_iter(
            [(0x01, Tool::Receiver), (0x02, Tool::Witness)]
                .into_iter()
                .take(sensors),
        );
        assert_eq!(
            tracker.handle_tools(),
            tools.clone().into_iter().collect::<Vec<_>>()
        );
        let r = run(&mut tracker, n as u64 - 1);
        assert_eq!(r.error, None);
        // no "no port handle found for: witness" on a rig without one
        assert!(r.warnings.is_empty(), "{sensors} sensor(s): {:?}", r.warnings);
        let log = emu.stop();
        let want = expected_samples(&log, &tools);
        assert_samples_match(&r.samples, &want, Device::Magnetic, 1e-3);
        assert_eq!(
            r.samples.iter().any(|s| s.tool == Tool::Witness),
            sensors == 2,
            "{sensors} sensor(s)"
        );
    }
}

#[test]
fn bad_crc_error_replies_garbage_and_drops_are_survived_and_reported() {
    let _serial = crate::common::serial_devices();
    let n = 25;
    let opts = EmulatorOptions {
        frames: frames(n, 2),
        faults: vec![
            (3, Fault::BadCrc),
            (5, Fault::Error(0x05)),
            (7, Fault::Garbage(vec![0x00, 0xC4, 0x17, b'Q', b'Z', 0xFF, b'\n'])),
            (8, Fault::Garbage(b"xx\r".to_vec())),
            (10, Fault::SkipFrames(3)),
        ],
        ..EmulatorOptions::default()
    };
    let (emu, mut tracker, _, _) = polaris(opts, ReplyMode::Binary);
    let r = run(&mut tracker, n as u64 - 1);
    assert_eq!(r.error, None);
    let log = emu.stop();
    let want = expected_samples(&log, &polaris_tools());
    // frame 3 was corrupted; the ERROR reply at command 5 consumed no frame,
    // so command 10 would have served frame 9: frames 9..11 were skipped
    let frames_got: Vec<u64> = r
        .samples
        .iter()
        .filter(|s| s.tool == Tool::Stylus)
        .map(|s| s.frame.unwrap())
        .collect();
    let expect: Vec<u64> = (0..n as u64)
        .filter(|f| *f != 3 && !(9..12).contains(f))
        .collect();
    assert_eq!(frames_got, expect);
    assert_samples_match(&r.samples, &want, Device::Optical, 1e-3);
    let all = r.warnings.join("\n");
    assert!(all.contains("bad body CRC"), "{all}");
    assert!(all.contains("ERROR05: time-out on command execution"), "{all}");
    assert!(all.contains("garbage"), "{all}");
    assert!(all.contains("bad CRC on a 2-byte text reply"), "{all}");
    assert!(
        all.contains("stylus: 1 frame(s) dropped between frames 2 and 4"),
        "{all}"
    );
    assert!(
        all.contains("3 frame(s) dropped between frames 8 and 12"),
        "{all}"
    );
}

#[test]
fn short_silence_leads_to_a_reconnect_and_no_repeated_or_lost_frames() {
    let _serial = crate::common::serial_devices();
    let n = 20;
    let opts = EmulatorOptions {
        frames: frames(n, 2),
        faults: vec![(6, Fault::Silent(Duration::from_millis(900)))],
        ..EmulatorOptions::default()
    };
    let (emu, mut tracker, _, _) = polaris(opts, ReplyMode::Binary);
    let r = run(&mut tracker, n as u64 - 1);
    assert_eq!(r.error, None, "{:?}", r.warnings);
    let log = emu.stop();
    assert!(log.inits >= 2, "the driver re-initialised the device");
    let all = r.warnings.join("\n");
    assert!(all.contains("device silent"), "{all}");
    assert!(all.contains("reconnected"), "{all}");
    let want = expected_samples(&log, &polaris_tools());
    assert_samples_match(&r.samples, &want, Device::Optical, 1e-3);
    let stylus: Vec<u64> = r
        .samples
        .iter()
        .filter(|s| s.tool == Tool::Stylus)
        .map(|s| s.frame.unwrap())
        .collect();
    assert_eq!(stylus, (0..n as u64).collect::<Vec<_>>());
}

#[test]
fn a_device_gone_silent_for_good_is_reported_and_earlier_samples_kept() {
    let _serial = crate::common::serial_devices();
    let opts = EmulatorOptions {
        frames: frames(30, 2),
        faults: vec![(8, Fault::SilentForever)],
        ..EmulatorOptions::default()
    };
    let (emu, mut tracker, _, _) = polaris(opts, ReplyMode::Binary);
    let r = run(&mut tracker, 1000);
    let err = r.error.expect("the tracker must give up");
    assert!(err.contains("device silent"), "{err}");
    assert!(err.contains("2 reconnect attempt(s) failed"), "{err}");
    let log = emu.stop();
    let want = expected_samples(&log, &polaris_tools());
    assert_eq!(want.len(), 16);
    assert_samples_match(&r.samples, &want, Device::Optical, 1e-3);
}

#[test]
fn the_port_closing_mid_stream_is_reported_and_earlier_samples_kept() {
    let _serial = crate::common::serial_devices();
    let opts = EmulatorOptions {
        frames: frames(30, 2),
        faults: vec![(5, Fault::ClosePort)],
        ..EmulatorOptions::default()
    };
    let (emu, mut tracker, _, _) = polaris(opts, ReplyMode::Text);
    let r = run(&mut tracker, 1000);
    let err = r.error.expect("the tracker must give up");
    assert!(err.contains("reconnect attempt(s) failed"), "{err}");
    assert!(err.contains("serial port"), "{err}");
    let log = emu.stop();
    assert!(log.closed);
    let want = expected_samples(&log, &polaris_tools());
    assert_eq!(want.len(), 10);
    assert_samples_match(&r.samples, &want, Device::Optical, 0.006);
}

#[test]
fn stream_thread_delivers_samples_then_a_closed_event() {
    let _serial = crate::common::serial_devices();
    use emcal::devices::{DeviceEvent, spawn_stream};
    let opts = EmulatorOptions {
        frames: frames(12, 2),
        faults: vec![(12, Fault::ClosePort)],
        ..EmulatorOptions::default()
    };
    let (emu, tracker, _, _) = polaris(opts, ReplyMode::Binary);
    let handle = spawn_stream(Box::new(tracker), 8, std::sync::Arc::new(|| {}));
    let mut samples = Vec::new();
    let closed = loop {
        match handle
            .events
            .recv_timeout(Duration::from_secs(10))
            .expect("event")
        {
            DeviceEvent::Samples(s) => samples.extend(s),
            DeviceEvent::Closed(why) => break why,
            _ => {}
        }
    };
    assert!(closed.unwrap_or_default().contains("reconnect attempt(s) failed"));
    let log = emu.stop();
    assert_eq!(samples.len(), 24);
    assert_samples_match(
        &samples,
        &expected_samples(&log, &polaris_tools()),
        Device::Optical,
        1e-3,
    );
}

#[test]
fn refused_rom_is_a_clear_error() {
    let _serial = crate::common::serial_devices();
    let emu = Emulator::start(EmulatorOptions {
        frames: frames(2, 1),
        ..EmulatorOptions::default()
    })
    .unwrap();
    let mut cfg = fast_config(emu.path(), Device::Optical, ReplyMode::Binary);
    cfg.passive_tools = vec![(Tool::Stylus, vec![0u8; 2000])];
    let err = NdiTracker::open(cfg)
        .err()
        .expect("too big a .rom must fail")
        .to_string();
    assert!(err.contains("at most 1024"), "{err}");
    let mut cfg = fast_config("/dev/does-not-exist-emcal", Device::Optical, ReplyMode::Binary);
    cfg.passive_tools = vec![(Tool::Stylus, rom(1, 100))];
    let err = NdiTracker::open(cfg).err().expect("no port").to_string();
    assert!(
        err.contains("cannot open serial port /dev/does-not-exist-emcal"),
        "{err}"
    );
}

#[test]
fn real_time_replay_gives_one_sample_per_frame_stamped_on_arrival() {
    let _serial = crate::common::serial_devices();
    // 40 frames at 50 Hz, due 0.3 s after a shared origin; polls before that
    // see the pre-roll (all tools missing, frame number first_frame - 1).
    let times: Vec<f64> = (0..40).map(|i| 0.3 + 0.02 * i as f64).collect();
    let origin = Instant::now();
    let origin_host_s = emcal::devices::host_time_s();
    let opts = EmulatorOptions {
        frames: frames(40, 2),
        frame_times_s: Some(times.clone()),
        origin: Some(origin),
        first_frame: 1,
        ..EmulatorOptions::default()
    };
    let (emu, mut tracker, _, _) = polaris(opts, ReplyMode::Binary);
    let r = run(&mut tracker, 40);
    assert_eq!(r.error, None);
    drop(emu);
    let stylus: Vec<&Sample> = r.samples.iter().filter(|s| s.tool == Tool::Stylus).collect();
    let frames_seen: Vec<u64> = stylus.iter().map(|s| s.frame.unwrap()).collect();
    // every frame exactly once, after at most one pre-roll sample (frame 0)
    let start = usize::from(frames_seen.first() == Some(&0));
    assert_eq!(frames_seen[start..], (1..=40).collect::<Vec<u64>>()[..]);
    // the host stamp of each frame follows its schedule: never early, and
    // late only by the poll round trip
    let mut lag_ms: Vec<f64> = stylus[start..]
        .iter()
        .map(|s| (s.t_host_s - origin_host_s - times[(s.frame.unwrap() - 1) as usize]) * 1e3)
        .collect();
    lag_ms.sort_by(f64::total_cmp);
    eprintln!(
        "arrival lag: min {:.3} ms, median {:.3} ms, max {:.3} ms",
        lag_ms[0], lag_ms[20], lag_ms[39]
    );
    assert!(
        lag_ms[0] > -0.5,
        "a frame was stamped before it was due: {lag_ms:?}"
    );
    // Upper bounds only (the poll round trip grows with machine load):
    // generous enough for a shared 2-core box, far below a frame period
    // mistake or a stamp taken at the wrong place.
    assert!(lag_ms[20] < 20.0, "median lag {} ms", lag_ms[20]);
    assert!(lag_ms[39] < 250.0, "max lag {} ms", lag_ms[39]);
}

// ---------------------------------------------------------------- ndicapi peer

#[test]
fn ndicapi_parses_the_emulators_bx_and_tx_replies() {
    let _serial = crate::common::serial_devices();
    let require = std::env::var("EMCAL_REQUIRE_PEERS").is_ok_and(|v| v == "1");
    let have = std::process::Command::new("python3")
        .args(["-c", "import ndicapy"])
        .status()
        .is_ok_and(|s| s.success());
    if !have {
        assert!(
            !require,
            "EMCAL_REQUIRE_PEERS=1 but the python module ndicapy (pip ndicapi) is missing"
        );
        eprintln!("note: ndicapi (python3 -m pip install ndicapi) not installed; peer test skipped");
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let roms = [rom(1, 752), rom(2, 300)];
    let mut rom_paths = Vec::new();
    for (i, r) in roms.iter().enumerate() {
        let p = dir.path().join(format!("tool{i}.rom"));
        std::fs::write(&p, r).unwrap();
        rom_paths.push(p);
    }
    let n = 12;
    let emu = Emulator::start(EmulatorOptions {
        frames: frames(n, 2),
        first_frame: 5000,
        rms_error: 0.25,
        ..EmulatorOptions::default()
    })
    .unwrap();
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/peers/ndicapi_peer.py");
    let out = std::process::Command::new("python3")
        .arg(script)
        .arg(emu.path())
        .arg("6") // BX polls, then as many TX polls
        .args(&rom_paths)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "peer failed: {stderr}");
    let log = emu.stop();
    // ndicapi uploaded the .rom files itself: the emulator got the same bytes
    for (i, r) in roms.iter().enumerate() {
        let mut want = r.clone();
        want.resize(1024, 0);
        assert_eq!(log.roms.get(&(0x0A + i as u8)), Some(&want), "rom {i}");
    }
    assert_eq!(log.delivered.len(), 12);
    let stdout = String::from_utf8_lossy(&out.stdout);
    let lines: Vec<serde_json::Value> = stdout
        .lines()
        .filter(|l| l.starts_with('{'))
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(lines.len(), 12, "{stdout}");
    for (k, (line, sent)) in lines.iter().zip(&log.delivered).enumerate() {
        let binary = k < 6;
        assert_eq!(line["kind"], if binary { "BX" } else { "TX" });
        let tol_t = if binary { 1e-3 } else { 0.006 };
        let tol_q = if binary { 1e-6 } else { 0.6e-4 };
        for rec in &sent.handles {
            let h = &line["handles"][format!("{}", rec.handle)];
            assert_eq!(
                h["port_status"].as_u64(),
                Some(u64::from(rec.port_status)),
                "{line}"
            );
            assert_eq!(h["frame"].as_u64(), rec.frame.map(u64::from), "{line}");
            match rec.state {
                HandleState::Valid(t) => {
                    let v: Vec<f64> = h["transform"]
                        .as_array()
                        .unwrap()
                        .iter()
                        .map(|x| x.as_f64().unwrap())
                        .collect();
                    assert_eq!(v.len(), 8, "{line}");
                    for i in 0..4 {
                        assert!((v[i] - t.q_wxyz[i]).abs() < tol_q, "q {v:?} vs {t:?}");
                    }
                    for i in 0..3 {
                        assert!((v[4 + i] - t.translation_mm[i]).abs() < tol_t, "t {v:?} vs {t:?}");
                    }
                    assert!((v[7] - t.error).abs() < tol_q, "err {v:?}");
                }
                HandleState::Missing => assert_eq!(h["transform"], "MISSING", "{line}"),
                HandleState::Disabled => assert_eq!(h["transform"], "DISABLED", "{line}"),
            }
        }
    }
}

// ---------------------------------------------------------------- faults, counted and rate-limited (issue 10)

/// A Polaris emulator with both passive tools and a tracker on it, the
/// driver's settings adjusted by `tune`.
fn polaris_tuned(opts: EmulatorOptions, tune: impl FnOnce(&mut NdiConfig)) -> (Emulator, NdiTracker) {
    let emu = Emulator::start(opts).unwrap();
    let mut cfg = fast_config(emu.path(), Device::Optical, ReplyMode::Binary);
    cfg.passive_tools = vec![(Tool::Stylus, rom(1, 752)), (Tool::Generator, rom(2, 600))];
    tune(&mut cfg);
    let tracker = NdiTracker::open(cfg).unwrap();
    (emu, tracker)
}

fn fault_count(t: &NdiTracker, kind: &str) -> u64 {
    t.status()
        .faults
        .iter()
        .find(|(k, _)| k == kind)
        .map_or(0, |(_, n)| *n)
}

/// Lines mentioning `kind` must stay within the limiter's budget: a few per
/// second (plus one "more not shown" line per second).
fn assert_rate_limited(warnings: &[String], kind: &str, secs: f64) {
    let lines = warnings.iter().filter(|w| w.contains(kind)).count();
    let budget = ((secs + 1.0) * 4.0).ceil() as usize;
    assert!(
        lines <= budget,
        "{lines} lines about {kind} in {secs:.1} s (budget {budget})"
    );
    let named = warnings
        .iter()
        .filter(|w| w.contains(&format!("{kind} (first of this kind)")))
        .count();
    assert_eq!(named, 1, "{kind} named once: {warnings:?}");
}

#[test]
fn one_bad_header_crc_in_40_replies_loses_at_most_3_percent_of_frames() {
    let _serial = crate::common::serial_devices();
    // frames due in real time at 60 Hz (a Polaris Vega's rate); every 40th
    // reply has a bad header CRC
    let n = 240;
    let opts = EmulatorOptions {
        frames: frames(n, 2),
        frame_times_s: Some((0..n).map(|i| i as f64 / 60.0).collect()),
        faults: (0..40_000)
            .filter(|i| i % 40 == 20)
            .map(|i| (i, Fault::BadHeaderCrc))
            .collect(),
        ..EmulatorOptions::default()
    };
    let (emu, mut tracker) = polaris_tuned(opts, |c| {
        c.reply_timeout = Duration::from_secs(2); // ndicapi's, as in the report
        c.silence_timeout = Duration::from_secs(3);
    });
    let started = Instant::now();
    let r = run(&mut tracker, n as u64 - 1);
    let secs = started.elapsed().as_secs_f64();
    assert_eq!(r.error, None);
    let log = emu.stop();
    let polls = log.commands.iter().filter(|c| c.starts_with("BX")).count();
    let bad_headers = (0..polls.min(40_000)).filter(|i| i % 40 == 20).count() as u64;
    assert!(bad_headers >= 5, "only {polls} polls");
    let frames_got: std::collections::BTreeSet<u64> = r
        .samples
        .iter()
        .filter(|s| s.tool == Tool::Stylus)
        .filter_map(|s| s.frame)
        .filter(|f| *f < n as u64)
        .collect();
    let first = *frames_got.first().unwrap();
    let due = n as u64 - first;
    let lost = due - frames_got.len() as u64;

    assert!(
        lost as f64 <= 0.03 * due as f64,
        "{lost} of {due} frames lost ({bad_headers} bad headers in {polls} polls)"
    );
    eprintln!("bad header CRCs: {lost} of {due} frames lost, {bad_headers} bad headers in {polls} polls");
    let counted = fault_count(&tracker, "bad header CRC");
    assert!(
        counted + 1 >= bad_headers && counted <= bad_headers,
        "{counted} counted, {bad_headers} sent"
    );
    assert_rate_limited(&r.warnings, "bad header CRC", secs);
}

#[test]
fn bad_body_crcs_and_garbage_bursts_are_counted_rate_limited_and_repeats_reinitialise() {
    let _serial = crate::common::serial_devices();
    let n = 600;
    let mut faults: Vec<(usize, Fault)> = (10..25).map(|i| (i, Fault::BadCrc)).collect();
    faults.extend((100..400).filter(|i| i % 3 == 0).map(|i| (i, Fault::BadCrc)));
    faults.extend([450, 460, 470].map(|i| (i, Fault::Garbage(vec![0xFF; 200]))));
    let opts = EmulatorOptions {
        frames: frames(n, 2),
        faults,
        ..EmulatorOptions::default()
    };
    // (a long silence timeout: only the corrupted replies may re-initialise)
    let (emu, mut tracker) = polaris_tuned(opts, |c| c.silence_timeout = Duration::from_secs(5));
    let started = Instant::now();
    let r = run(&mut tracker, n as u64 - 1);
    let secs = started.elapsed().as_secs_f64();
    assert_eq!(r.error, None);
    let log = emu.stop();
    // 10 corrupted replies in a row re-initialised the device, once
    assert_eq!(log.inits, 2, "{:?}", r.warnings);
    assert_eq!(fault_count(&tracker, "repeated faults"), 1);
    // the 15 + 100 corrupted replies, each counted once
    assert_eq!(fault_count(&tracker, "bad body CRC"), 115);
    // 3 bursts of 200 bytes: 3 garbage reports (6 if a read splits them), not 600
    let bursts = fault_count(&tracker, "garbage");
    assert!((3..=6).contains(&bursts), "{:?}", tracker.status().faults);
    assert!(
        r.warnings.iter().any(|w| w.contains("burst of 200 byte(s)")),
        "{:?}",
        r.warnings
    );
    assert_rate_limited(&r.warnings, "bad body CRC", secs);
    assert_rate_limited(&r.warnings, "garbage", secs);
    // nothing delivered intact was lost
    let want = expected_samples(&log, &polaris_tools());
    assert_samples_match(&r.samples, &want, Device::Optical, 1e-3);
}

#[test]
fn an_unplug_longer_than_2_s_is_waited_out_and_tracking_resumes() {
    let _serial = crate::common::serial_devices();
    use emcal::devices::{DeviceEvent, spawn_stream};
    let dir = tempfile::tempdir().unwrap();
    let link = dir.path().join("ttyNDI");
    let first = Emulator::start(EmulatorOptions {
        frames: frames(20, 2),
        faults: vec![(20, Fault::ClosePort)],
        ..EmulatorOptions::default()
    })
    .unwrap();
    std::os::unix::fs::symlink(first.path(), &link).unwrap();
    let mut cfg = fast_config(link.to_str().unwrap(), Device::Optical, ReplyMode::Binary);
    cfg.passive_tools = vec![(Tool::Stylus, rom(1, 752)), (Tool::Generator, rom(2, 600))];
    let defaults = NdiConfig::new("x", Device::Optical);
    cfg.reconnect_attempts = defaults.reconnect_attempts; // until stopped
    cfg.reconnect_delay = defaults.reconnect_delay;
    cfg.reconnect_delay_max = defaults.reconnect_delay_max;
    let handle = spawn_stream(
        Box::new(NdiTracker::open(cfg).unwrap()),
        8,
        std::sync::Arc::new(|| {}),
    );
    let mut samples: Vec<Sample> = Vec::new();
    let mut messages: Vec<String> = Vec::new();
    let deadline = Instant::now() + Duration::from_secs(30);
    let event = |samples: &mut Vec<Sample>, messages: &mut Vec<String>| match handle
        .events
        .recv_timeout(Duration::from_millis(100))
    {
        Ok(DeviceEvent::Samples(s)) => samples.extend(s),
        Ok(DeviceEvent::Status(s)) => messages.push(s.message),
        Ok(DeviceEvent::Closed(why)) => panic!("the stream ended: {why:?}"),
        _ => {}
    };
    while !messages.iter().any(|m| m.starts_with("reconnecting")) {
        assert!(Instant::now() < deadline, "never reconnecting: {messages:?}");
        event(&mut samples, &mut messages);
    }
    // unplugged: the port is gone for 2.5 s
    let unplugged = Instant::now();
    std::fs::remove_file(&link).unwrap();
    drop(first);
    while unplugged.elapsed() < Duration::from_millis(2500) {
        event(&mut samples, &mut messages);
    }
    let second = Emulator::start(EmulatorOptions {
        frames: frames(20, 2),
        first_frame: 1000,
        ..EmulatorOptions::default()
    })
    .unwrap();
    std::os::unix::fs::symlink(second.path(), &link).unwrap();
    while !samples.iter().any(|s| s.frame == Some(1019)) {
        assert!(Instant::now() < deadline, "tracking never resumed: {messages:?}");
        event(&mut samples, &mut messages);
    }
    handle.stop();
    let frames_of = |tool: Tool| -> Vec<u64> {
        samples
            .iter()
            .filter(|s| s.tool == tool)
            .filter_map(|s| s.frame)
            .collect()
    };
    let want: Vec<u64> = (0..20).chain(1000..1020).collect();
    assert_eq!(frames_of(Tool::Stylus), want);
    assert_eq!(frames_of(Tool::Generator), want);
    // the status said so while it waited, with the attempt number
    let attempts: Vec<&String> = messages
        .iter()
        .filter(|m| m.starts_with("reconnecting ("))
        .collect();
    assert!(attempts.len() >= 3, "{messages:?}");
    assert_eq!(
        messages.last().map(String::as_str),
        Some("tracking"),
        "{messages:?}"
    );
}
