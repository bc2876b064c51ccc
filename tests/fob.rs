//! Flock of Birds: codec against the spec's worked example and hand-computed
//! values, property tests (random bytes, round trips, resync), and the
//! driver against the pseudo-terminal emulator with its failure modes.

use emcal::core::pose::{Pose, pose_from_parts};
use emcal::core::sample::Sample;
use emcal::devices::fob::codec::{
    Command, CommandDecoder, Decoded, Hemisphere, PositionRange, PqRecord, Reading, RecordDecoder,
    RecordFormat, RecordLayout, RotationConvention, error_message, pack_word, param, unpack_word,
};
use emcal::devices::fob::emulator::{EmulatorConfig, Fault, FobEmulator};
use emcal::devices::fob::{FobMode, FobOptions, FobTracker};
use emcal::devices::{DeviceError, Tracker};
use proptest::prelude::*;
use std::time::{Duration, Instant};

const WORKED: [u8; 15] = [
    0x80, 0x10, 0x00, 0x78, 0x00, 0x02, 0x20, 0x2d, 0x00, 0x00, 0x20, 0x2d, 0x00, 0x00, 0x02,
];
const GROUP: RecordLayout = RecordLayout {
    button: false,
    group: true,
};

#[test]
fn worked_example_decodes_to_the_stated_values() {
    let _serial = crate::common::serial_devices();
    let r = PqRecord::decode(&WORKED, GROUP).unwrap();
    assert_eq!(r.position, [8192, -4096, 1024]);
    assert_eq!(r.quaternion, [23168, 0, 23168, 0]);
    assert_eq!(r.address, Some(2));
    let v = Reading::from_record(&r, PositionRange::Inches36);
    for (got, want) in v.position_mm.iter().zip([228.6, -114.3, 28.575]) {
        assert!((got - want).abs() < 1e-9, "{got} vs {want}");
    }
    for (got, want) in v.quaternion.iter().zip([0.70703, 0.0, 0.70703, 0.0]) {
        assert!((got - want).abs() < 1e-5, "{got} vs {want}");
    }
    // and back to the same bytes
    assert_eq!(r.encode(GROUP), WORKED.to_vec());
    // 72 in range doubles the positions
    let v72 = Reading::from_record(&r, PositionRange::Inches72);
    assert!((v72.position_mm[0] - 457.2).abs() < 1e-9);
}

#[test]
fn worked_example_through_the_streaming_decoder_one_byte_at_a_time() {
    let _serial = crate::common::serial_devices();
    let mut d = RecordDecoder::new(GROUP);
    let mut out = Vec::new();
    // garbage first (no phasing bit), then the record byte by byte
    d.feed(&[0x12, 0x7F, 0x00], 0usize, &mut out);
    for (i, b) in WORKED.iter().enumerate() {
        d.feed(&[*b], i + 1, &mut out);
    }
    assert_eq!(out.len(), 2, "{out:?}");
    assert_eq!(out[0], Decoded::Skipped(3));
    match &out[1] {
        Decoded::Record { record, tag, offset } => {
            assert_eq!(record.position[0], 8192);
            assert_eq!(*tag, 1, "tag of the chunk holding the first byte");
            assert_eq!(*offset, 0);
        }
        other => panic!("{other:?}"),
    }
}

#[test]
fn bit_layout_by_hand() {
    let _serial = crate::common::serial_devices();
    // -4 = 0xFFFC: all 14 bits set.
    assert_eq!(pack_word(-4), [0x7F, 0x7F]);
    assert_eq!(unpack_word(0x7F, 0x7F), -4);
    // the phasing bit is ignored in decoding
    assert_eq!(unpack_word(0xFF, 0x7F), -4);
    // most negative
    assert_eq!(unpack_word(0x00, 0x40), -32768);
    assert_eq!(pack_word(-32768), [0x00, 0x40]);
}

#[test]
fn commands_are_the_documented_bytes() {
    let _serial = crate::common::serial_devices();
    let enc = |c: Command| c.encode().unwrap();
    assert_eq!(enc(Command::Point), vec![0x42]);
    assert_eq!(enc(Command::Stream), vec![0x40]);
    assert_eq!(enc(Command::Format(RecordFormat::PositionQuaternion)), vec![0x5D]);
    assert_eq!(
        enc(Command::Hemisphere(Hemisphere::Upper)),
        vec![0x4C, 0x0C, 0x01]
    );
    assert_eq!(enc(Command::Hemisphere(Hemisphere::Left)), vec![0x4C, 0x06, 0x01]);
    assert_eq!(
        enc(Command::change_word(param::POSITION_SCALING, 1)),
        vec![0x50, 0x03, 0x01, 0x00]
    );
    assert_eq!(enc(Command::Examine(param::ERROR_CODE)), vec![0x4F, 0x0A]);
    assert_eq!(enc(Command::ToFbb(1)), vec![0xF1]);
    assert!(Command::ToFbb(0).encode().is_err());
    assert!(
        Command::Change {
            parameter: 3,
            data: vec![1]
        }
        .encode()
        .is_err()
    );
    assert!(Command::Examine(99).encode().is_err());
    assert_eq!(error_message(32), "receiver saturated");
    assert_eq!(error_message(6), "invalid RS-232 command");
}

#[test]
fn garbage_inside_a_record_loses_only_that_record() {
    let _serial = crate::common::serial_devices();
    let layout = RecordLayout::default();
    let rec = |x: i16| PqRecord {
        position: [x, 0, 0],
        quaternion: [32764, 0, 0, 0],
        ..Default::default()
    };
    let a = rec(400).encode(layout);
    let b = rec(800).encode(layout);
    let c = rec(1200).encode(layout);
    let mut bytes = a.clone();
    bytes.extend_from_slice(&b[..5]); // b is cut short ...
    bytes.extend_from_slice(&c); // ... by the phasing byte of c
    let mut d = RecordDecoder::new(layout);
    let mut out = Vec::new();
    d.feed(&bytes, (), &mut out);
    let xs: Vec<i16> = out
        .iter()
        .filter_map(|o| match o {
            Decoded::Record { record, .. } => Some(record.position[0]),
            _ => None,
        })
        .collect();
    assert_eq!(xs, vec![400, 1200]);
    assert!(out.contains(&Decoded::Skipped(5)));
}

fn word() -> impl Strategy<Value = i16> {
    (-8192i16..=8191).prop_map(|s| s * 4)
}

fn record() -> impl Strategy<Value = PqRecord> {
    (
        proptest::array::uniform3(word()),
        proptest::array::uniform4(word()),
    )
        .prop_map(|(position, quaternion)| PqRecord {
            position,
            quaternion,
            button: None,
            address: None,
        })
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(256))]

    #[test]
    fn random_bytes_never_panic(bytes in proptest::collection::vec(any::<u8>(), 0..400),
                                cut in proptest::collection::vec(1usize..40, 1..20)) {
        for layout in [RecordLayout::default(), GROUP, RecordLayout { button: true, group: true }] {
            let mut d = RecordDecoder::new(layout);
            let mut out = Vec::new();
            let mut rest: &[u8] = &bytes;
            let mut i = 0;
            while !rest.is_empty() {
                let k = cut[i % cut.len()].min(rest.len());
                d.feed(&rest[..k], i, &mut out);
                rest = &rest[k..];
                i += 1;
            }
            for o in &out {
                if let Decoded::Record { record, .. } = o {
                    let r = Reading::from_record(record, PositionRange::Inches36);
                    let _ = r.to_pose(RotationConvention::default());
                }
            }
            let _ = PqRecord::decode(&bytes, layout);
        }
        let mut c = CommandDecoder::new();
        let _ = c.push(&bytes);
    }

    #[test]
    fn records_round_trip_through_bytes(r in record(), addr in 0u8..128, button in 0u8..128) {
        for (layout, rr) in [
            (RecordLayout::default(), r),
            (GROUP, PqRecord { address: Some(addr), ..r }),
            (RecordLayout { button: true, group: true }, PqRecord { address: Some(addr), button: Some(button), ..r }),
        ] {
            let bytes = rr.encode(layout);
            prop_assert_eq!(bytes.len(), layout.record_len());
            prop_assert_eq!(bytes[0] & 0x80, 0x80);
            prop_assert!(bytes[1..].iter().all(|b| b & 0x80 == 0));
            prop_assert_eq!(PqRecord::decode(&bytes, layout).unwrap(), rr);
        }
    }

    /// A stream of records with short garbage bursts (shorter than a record,
    /// so no fake record can form) between them, cut into random chunks:
    /// every record comes out, in order, with nothing invented.
    #[test]
    fn stream_with_garbage_between_records_loses_nothing(
        recs in proptest::collection::vec(record(), 1..30),
        garbage in proptest::collection::vec(proptest::collection::vec(any::<u8>(), 0..13), 30),
        cut in proptest::collection::vec(1usize..50, 1..10),
    ) {
        let layout = RecordLayout::default();
        let mut bytes = Vec::new();
        for (r, g) in recs.iter().zip(&garbage) {
            bytes.extend_from_slice(g);
            bytes.extend(r.encode(layout));
        }
        let mut d = RecordDecoder::new(layout);
        let mut out = Vec::new();
        let mut rest: &[u8] = &bytes;
        let mut i = 0;
        while !rest.is_empty() {
            let k = cut[i % cut.len()].min(rest.len());
            d.feed(&rest[..k], i, &mut out);
            rest = &rest[k..];
            i += 1;
        }
        let got: Vec<PqRecord> = out.iter().filter_map(|o| match o {
            Decoded::Record { record, .. } => Some(*record),
            _ => None,
        }).collect();
        prop_assert_eq!(got, recs);
    }

    /// Quantisation error of pose -> bird words -> pose is within half a step.
    #[test]
    fn poses_survive_quantisation(x in -900.0f64..900.0, y in -900.0f64..900.0, z in -900.0f64..900.0,
                                  q in proptest::array::uniform4(-1.0f64..1.0)) {
        let n = q.iter().map(|v| v * v).sum::<f64>().sqrt();
        prop_assume!(n > 0.1);
        let pose = pose_from_parts([x, y, z], q.map(|v| v / n)).unwrap();
        for conv in [RotationConvention::TransmitterToSensor, RotationConvention::SensorToTransmitter] {
            let rec = Reading::from_pose(&pose, conv).to_record(PositionRange::Inches36).unwrap();
            let back = Reading::from_record(&rec, PositionRange::Inches36).to_pose(conv).unwrap();
            let step = PositionRange::Inches36.resolution_mm();
            prop_assert!((back.translation.vector - pose.translation.vector).amax() <= step / 2.0 + 1e-9);
            prop_assert!(back.rotation.angle_to(&pose.rotation) < 1e-3);
        }
    }
}

#[test]
fn rotation_convention_transmitter_to_sensor_is_the_inverse_rotation() {
    let _serial = crate::common::serial_devices();
    // 90 deg about z: receiver x axis points along transmitter y.
    let h = std::f64::consts::FRAC_PI_4;
    let pose = pose_from_parts([1.0, 2.0, 3.0], [h.cos(), 0.0, 0.0, h.sin()]).unwrap();
    let r = Reading::from_pose(&pose, RotationConvention::TransmitterToSensor);
    // The bird reports the inverse rotation: -90 deg about z.
    assert!((r.quaternion[0] - h.cos()).abs() < 1e-12);
    assert!((r.quaternion[3] + h.sin()).abs() < 1e-12);
    assert_eq!(r.position_mm, [1.0, 2.0, 3.0]);
}

// ---------------------------------------------------------------- transport

fn fast_options() -> FobOptions {
    FobOptions {
        reset_hold: Duration::ZERO,
        reset_settle: Duration::ZERO,
        reply_timeout: Duration::from_millis(300),
        quiet: Duration::from_millis(20),
        silence_timeout: Duration::from_millis(250),
        max_reconnects: 3,
        reconnect_backoff: Duration::from_millis(10),
        ..FobOptions::default()
    }
}

/// A sweep of poses inside the range (deterministic).
fn poses(n: usize, scale_mm: f64) -> Vec<Pose> {
    (0..n)
        .map(|i| {
            let t = i as f64 * 0.05;
            let a = 0.3 * t;
            let axis = nalgebra::Vector3::new(t.cos(), t.sin(), 0.5).normalize();
            let q = nalgebra::UnitQuaternion::from_axis_angle(&nalgebra::Unit::new_normalize(axis), a);
            pose_from_parts(
                [scale_mm * t.sin(), -scale_mm * 0.5 * t.cos(), 100.0 + 10.0 * t],
                [q.w, q.i, q.j, q.k],
            )
            .unwrap()
        })
        .collect()
}

struct Run {
    samples: Vec<Sample>,
    warnings: Vec<String>,
    error: Option<DeviceError>,
}

/// Read until every queued pose was served and as many samples arrived as
/// records were put on the wire, an error ended the stream, or `limit`
/// passed (an upper bound only).
/// `before` samples were already received by earlier calls.
fn read_all(t: &mut FobTracker, emu: &FobEmulator, before: usize, limit: Duration) -> Run {
    let deadline = Instant::now() + limit;
    let mut run = Run {
        samples: vec![],
        warnings: vec![],
        error: None,
    };
    loop {
        let r = t.read();
        run.warnings.extend(t.take_warnings());
        match r {
            Ok(s) => run.samples.extend(s),
            Err(e) => {
                run.error = Some(e);
                break;
            }
        }
        let done = emu.queued() == 0 && before + run.samples.len() >= emu.served().len();
        if done || Instant::now() >= deadline {
            break;
        }
    }
    run
}

/// Read until the stream ends with an error (or `limit`).
fn read_to_error(t: &mut FobTracker, limit: Duration) -> Run {
    let deadline = Instant::now() + limit;
    let mut run = Run {
        samples: vec![],
        warnings: vec![],
        error: None,
    };
    while Instant::now() < deadline {
        let r = t.read();
        run.warnings.extend(t.take_warnings());
        match r {
            Ok(s) => run.samples.extend(s),
            Err(e) => {
                run.error = Some(e);
                break;
            }
        }
    }
    run
}

fn assert_same_poses(got: &[Sample], want: &[Pose], range: PositionRange) {
    assert_eq!(got.len(), want.len(), "sample count");
    let step = range.resolution_mm();
    for (i, (s, p)) in got.iter().zip(want).enumerate() {
        let d = (s.tool_in_device.translation.vector - p.translation.vector).amax();
        assert!(d <= step / 2.0 + 1e-9, "sample {i}: position off by {d} mm");
        let a = s.tool_in_device.rotation.angle_to(&p.rotation);
        assert!(a < 1e-3, "sample {i}: rotation off by {a} rad");
        assert!(s.valid);
    }
}

/// `want` appears in `served` in order (other records, e.g. replies to
/// `B` during recovery, may sit between).
fn assert_subsequence(want: &[Pose], served: &[Pose]) {
    let mut it = served.iter();
    for (i, p) in want.iter().enumerate() {
        assert!(it.any(|s| s == p), "pushed pose {i} never served");
    }
}

/// The driver delivered exactly what went on the wire, and that includes
/// every pose pushed.
fn assert_nothing_lost(run: &Run, emu: &FobEmulator, want: &[Pose], range: PositionRange) {
    let served = emu.served();
    assert_same_poses(&run.samples, &served, range);
    assert_subsequence(want, &served);
    let frames: Vec<u64> = run.samples.iter().map(|s| s.frame.unwrap()).collect();
    assert_eq!(frames, (1..=run.samples.len() as u64).collect::<Vec<u64>>());
    assert!(run.samples.windows(2).all(|w| w[0].t_host_s <= w[1].t_host_s));
}

#[test]
fn streams_the_served_poses_with_frames_and_ordered_timestamps() {
    let _serial = crate::common::serial_devices();
    let emu = FobEmulator::start(EmulatorConfig::default()).unwrap();
    let opts = FobOptions {
        hemisphere: Hemisphere::Lower,
        ..fast_options()
    };
    let mut t = FobTracker::open(emu.path(), &opts).unwrap();
    assert_eq!(t.revision(), Some((3, 67)));
    assert_eq!(emu.hemisphere(), Some(Hemisphere::Lower));
    let t0 = emcal::devices::host_time_s();
    let want = poses(300, 400.0);
    emu.push_poses(want.clone());
    let run = read_all(&mut t, &emu, 0, Duration::from_secs(10));
    let t1 = emcal::devices::host_time_s();
    assert!(run.error.is_none(), "{:?}", run.error);
    // the reply to the opening `B` (identity) comes first, then the sweep
    assert_eq!(run.samples.len(), want.len() + 1);
    assert_same_poses(&run.samples[1..], &want, PositionRange::Inches36);
    assert_nothing_lost(&run, &emu, &want, PositionRange::Inches36);
    // Stamps are backed off by the line time of the bytes after each
    // record's first byte in its chunk: never more than all bytes sent.
    let line_s = (want.len() * 14) as f64 * 10.0 / f64::from(opts.baud_rate);
    assert!(
        run.samples[1..]
            .iter()
            .all(|s| s.t_host_s >= t0 - line_s && s.t_host_s <= t1)
    );
    assert!(
        run.warnings.iter().all(|w| !w.contains("garbage")),
        "{:?}",
        run.warnings
    );
    let cmds = emu.commands();
    assert!(cmds.contains(&Command::Format(RecordFormat::PositionQuaternion)));
    assert!(cmds.contains(&Command::change_word(param::POSITION_SCALING, 0)));
    assert_eq!(cmds.last(), Some(&Command::Stream));
    assert_eq!(emu.bad_commands(), 0);
    let st = t.status();
    assert!(st.connected);
    assert_eq!(
        st.tools_visible,
        vec![(emcal::core::sample::Tool::Receiver, true)]
    );
    t.shutdown();
}

#[test]
fn long_range_and_point_mode() {
    let _serial = crate::common::serial_devices();
    let emu = FobEmulator::start(EmulatorConfig::default()).unwrap();
    let opts = FobOptions {
        range: PositionRange::Inches72,
        mode: FobMode::Point,
        ..fast_options()
    };
    let mut t = FobTracker::open(emu.path(), &opts).unwrap();
    assert!(
        emu.commands()
            .contains(&Command::change_word(param::POSITION_SCALING, 1))
    );
    assert!(!emu.commands().contains(&Command::Stream));
    // 1500 mm is beyond the standard range but inside 72 in.
    let want = poses(40, 1500.0);
    assert!(want.iter().any(|p| p.translation.vector.x.abs() > 1000.0));
    emu.push_poses(want.clone());
    let run = read_all(&mut t, &emu, 0, Duration::from_secs(10));
    assert!(run.error.is_none(), "{:?}", run.error);
    assert_nothing_lost(&run, &emu, &want, PositionRange::Inches72);
}

#[test]
fn garbage_mid_stream_is_skipped_and_no_sample_is_lost() {
    let _serial = crate::common::serial_devices();
    let emu = FobEmulator::start(EmulatorConfig::default()).unwrap();
    let mut t = FobTracker::open(emu.path(), &fast_options()).unwrap();
    let want = poses(120, 300.0);
    let mut rng_state = 12345u32;
    for chunk in want.chunks(10) {
        // 1..=13 bytes of line noise, phasing bits included
        rng_state = rng_state.wrapping_mul(1_103_515_245).wrapping_add(12345);
        let len = 1 + (rng_state >> 16) as usize % 13;
        let noise: Vec<u8> = (0..len)
            .map(|k| (rng_state >> (k % 24)) as u8 | ((k as u8 & 1) << 7))
            .collect();
        emu.inject(Fault::Garbage(noise));
        emu.push_poses(chunk.to_vec());
    }
    let run = read_all(&mut t, &emu, 0, Duration::from_secs(10));
    assert!(run.error.is_none(), "{:?}", run.error);
    assert_nothing_lost(&run, &emu, &want, PositionRange::Inches36);
    assert!(
        run.warnings.iter().any(|w| w.contains("garbage")),
        "{:?}",
        run.warnings
    );
}

#[test]
fn silence_is_recovered_without_losing_samples() {
    let _serial = crate::common::serial_devices();
    let emu = FobEmulator::start(EmulatorConfig::default()).unwrap();
    let mut t = FobTracker::open(emu.path(), &fast_options()).unwrap();
    let want = poses(100, 300.0);
    emu.push_poses(want[..50].to_vec());
    let mut run = read_all(&mut t, &emu, 0, Duration::from_secs(10));
    emu.inject(Fault::Silence);
    emu.push_poses(want[50..].to_vec());
    let more = read_all(&mut t, &emu, run.samples.len(), Duration::from_secs(10));
    assert!(more.error.is_none(), "{:?}", more.error);
    assert!(
        more.warnings.iter().any(|w| w.contains("no data")),
        "{:?}",
        more.warnings
    );
    run.samples.extend(more.samples);
    assert_nothing_lost(&run, &emu, &want, PositionRange::Inches36);
}

#[test]
fn recoverable_error_code_is_reported_in_words_and_tracking_resumes() {
    let _serial = crate::common::serial_devices();
    let emu = FobEmulator::start(EmulatorConfig::default()).unwrap();
    let mut t = FobTracker::open(emu.path(), &fast_options()).unwrap();
    let want = poses(60, 200.0);
    emu.push_poses(want[..30].to_vec());
    let mut run = read_all(&mut t, &emu, 0, Duration::from_secs(10));
    emu.inject(Fault::Error(32));
    emu.push_poses(want[30..].to_vec());
    let more = read_all(&mut t, &emu, run.samples.len(), Duration::from_secs(10));
    assert!(more.error.is_none(), "{:?}", more.error);
    assert!(
        more.warnings
            .iter()
            .any(|w| w.contains("error 32: receiver saturated")),
        "{:?}",
        more.warnings
    );
    run.samples.extend(more.samples);
    assert_nothing_lost(&run, &emu, &want, PositionRange::Inches36);
}

#[test]
fn fatal_error_code_ends_the_stream_with_a_clear_message_after_the_samples() {
    let _serial = crate::common::serial_devices();
    let emu = FobEmulator::start(EmulatorConfig::default()).unwrap();
    let mut t = FobTracker::open(emu.path(), &fast_options()).unwrap();
    let want = poses(20, 200.0);
    emu.push_poses(want.clone());
    assert!(emu.wait_queue_empty(Duration::from_secs(5)));
    emu.inject(Fault::Error(4));
    let run = read_to_error(&mut t, Duration::from_secs(10));
    let e = run.error.as_ref().expect("stream should end");
    assert!(matches!(e, DeviceError::Device(_)), "{e}");
    assert!(
        e.to_string().contains("transmitter EEPROM configuration corrupt"),
        "{e}"
    );
    assert_nothing_lost(&run, &emu, &want, PositionRange::Inches36);
}

#[test]
fn port_closing_mid_stream_keeps_every_sample_then_reports() {
    let _serial = crate::common::serial_devices();
    let emu = FobEmulator::start(EmulatorConfig::default()).unwrap();
    let mut t = FobTracker::open(emu.path(), &fast_options()).unwrap();
    let want = poses(80, 250.0);
    emu.push_poses(want.clone());
    // What reached the host before the cable is pulled must all be kept
    // (bytes still inside the pseudo-terminal when it closes are flushed
    // by the kernel, as a real unplug loses what is on the wire).
    let mut run = read_all(&mut t, &emu, 0, Duration::from_secs(10));
    emu.inject(Fault::ClosePort);
    let end = read_to_error(&mut t, Duration::from_secs(10));
    run.samples.extend(end.samples);
    run.warnings.extend(end.warnings);
    let e = end.error.as_ref().expect("stream should end");
    assert!(matches!(e, DeviceError::Closed(_)), "{e}");
    assert!(
        e.to_string().contains("gave up after 3 reconnect attempts"),
        "{e}"
    );
    assert_nothing_lost(&run, &emu, &want, PositionRange::Inches36);
    assert!(
        run.warnings.iter().any(|w| w.contains("reconnect")),
        "{:?}",
        run.warnings
    );
    assert!(!t.status().connected);
    // and the stream stays ended
    assert!(t.read().is_err());
}

#[test]
fn muted_bird_leads_to_reconnect_which_succeeds_once_it_answers() {
    let _serial = crate::common::serial_devices();
    let emu = FobEmulator::start(EmulatorConfig::default()).unwrap();
    let opts = FobOptions {
        max_reconnects: 1000,
        ..fast_options()
    };
    let mut t = FobTracker::open(emu.path(), &opts).unwrap();
    let want = poses(40, 250.0);
    emu.push_poses(want[..20].to_vec());
    let mut run = read_all(&mut t, &emu, 0, Duration::from_secs(10));
    emu.inject(Fault::Mute);
    // read until the driver says a reconnect failed
    let deadline = Instant::now() + Duration::from_secs(10);
    let mut seen_failed = false;
    while !seen_failed && Instant::now() < deadline {
        run.samples.extend(t.read().unwrap());
        let w = t.take_warnings();
        seen_failed = w.iter().any(|w| w.contains("reconnect 1 failed"));
        run.warnings.extend(w);
    }
    assert!(seen_failed, "{:?}", run.warnings);
    assert!(!t.status().connected);
    emu.inject(Fault::Unmute);
    emu.push_poses(want[20..].to_vec());
    let more = read_all(&mut t, &emu, run.samples.len(), Duration::from_secs(10));
    assert!(more.error.is_none(), "{:?}", more.error);
    assert!(
        more.warnings.iter().any(|w| w.contains("reconnected")),
        "{:?}",
        more.warnings
    );
    run.samples.extend(more.samples);
    assert_nothing_lost(&run, &emu, &want, PositionRange::Inches36);
}

#[test]
fn open_errors_are_clear() {
    let _serial = crate::common::serial_devices();
    let e = FobTracker::open("/dev/does-not-exist-fob", &fast_options())
        .err()
        .unwrap();
    assert!(e.to_string().contains("/dev/does-not-exist-fob"), "{e}");
    let emu = FobEmulator::start(EmulatorConfig::default()).unwrap();
    emu.inject(Fault::Mute);
    let e = FobTracker::open(emu.path(), &fast_options()).err().unwrap();
    assert!(e.to_string().contains("no reply from the bird"), "{e}");
    assert!(e.to_string().contains("baud rate"), "{e}");
}

#[test]
fn paced_stream_is_stamped_on_arrival() {
    let _serial = crate::common::serial_devices();
    let emu = FobEmulator::start(EmulatorConfig {
        rate_hz: Some(100.0),
        ..EmulatorConfig::default()
    })
    .unwrap();
    let mut t = FobTracker::open(emu.path(), &fast_options()).unwrap();
    let want = poses(30, 100.0);
    emu.push_poses(want.clone());
    let run = read_all(&mut t, &emu, 0, Duration::from_secs(10));
    assert!(run.error.is_none(), "{:?}", run.error);
    assert_nothing_lost(&run, &emu, &want, PositionRange::Inches36);
    // 29 periods of 10 ms; the emulator may burst at most 50 ms to catch up
    let s = &run.samples[1..];
    let span = s[s.len() - 1].t_host_s - s[0].t_host_s;
    assert!(
        span >= 0.29 - 0.05,
        "span {span} s: stamps must follow arrival, not reading"
    );
}

#[test]
fn runs_on_the_device_stream_thread_and_reports_closing() {
    let _serial = crate::common::serial_devices();
    use emcal::devices::{DeviceEvent, spawn_stream};
    let emu = FobEmulator::start(EmulatorConfig::default()).unwrap();
    let t = FobTracker::open(emu.path(), &fast_options()).unwrap();
    let h = spawn_stream(Box::new(t), 16, std::sync::Arc::new(|| {}));
    let want = poses(50, 100.0);
    emu.push_poses(want.clone());
    let mut got = Vec::new();
    let deadline = Instant::now() + Duration::from_secs(10);
    while got.len() < want.len() + 1 && Instant::now() < deadline {
        if let Ok(DeviceEvent::Samples(s)) = h.events.recv_timeout(Duration::from_secs(1)) {
            got.extend(s);
        }
    }
    assert_same_poses(&got, &emu.served(), PositionRange::Inches36);
    emu.inject(Fault::ClosePort);
    let mut closed = None;
    while closed.is_none() && Instant::now() < deadline {
        match h.events.recv_timeout(Duration::from_secs(1)) {
            Ok(DeviceEvent::Closed(m)) => closed = Some(m),
            Ok(DeviceEvent::Samples(s)) => got.extend(s),
            _ => {}
        }
    }
    let m = closed.expect("Closed event").unwrap_or_default();
    assert!(m.contains("Flock of Birds"), "{m}");
    h.stop();
}

// ---------------------------------------------------------------- measurement rate, faults, unplug (issue 10)

#[test]
fn point_mode_records_each_measurement_once() {
    let _serial = crate::common::serial_devices();
    // the bird measures at 100 Hz; polling faster returns the same measurement
    let emu = FobEmulator::start(EmulatorConfig {
        measure_hz: Some(100.0),
        ..EmulatorConfig::default()
    })
    .unwrap();
    let opts = FobOptions {
        mode: FobMode::Point,
        ..fast_options()
    };
    let mut t = FobTracker::open(emu.path(), &opts).unwrap();
    let _ = t.read().unwrap(); // the record in flight at start-up
    let want = poses(60, 200.0);
    emu.push_poses(want.clone());
    let deadline = Instant::now() + Duration::from_secs(10);
    let mut got: Vec<Sample> = Vec::new();
    while emu.queued() > 0 && Instant::now() < deadline {
        got.extend(t.read().unwrap());
    }
    got.extend(t.read().unwrap());
    let polls = emu.commands().iter().filter(|c| **c == Command::Point).count();
    // share of samples that repeat the previous measurement
    let repeats = got
        .windows(2)
        .filter(|w| w[0].tool_in_device.translation.vector == w[1].tool_in_device.translation.vector)
        .count();
    let share = repeats as f64 / got.len().max(1) as f64;
    assert!(
        share <= 0.02,
        "{repeats} of {} samples repeat a measurement",
        got.len()
    );
    // every measurement the bird put on the wire is recorded; a measurement
    // no poll arrived for (a loaded host may stall a poll) never reached the
    // driver and is not its to record
    let step = PositionRange::Inches36.resolution_mm();
    let served = emu.served();
    let on_wire: Vec<&Pose> = want
        .iter()
        .filter(|p| {
            served
                .iter()
                .any(|s| s.translation.vector == p.translation.vector)
        })
        .collect();
    let recorded = on_wire
        .iter()
        .filter(|p| {
            got.iter()
                .any(|s| (s.tool_in_device.translation.vector - p.translation.vector).amax() <= step)
        })
        .count();
    eprintln!(
        "fob point mode: {repeats} of {} samples repeat a measurement; {} of 60 measurements polled, {recorded} of them recorded; {polls} polls",
        got.len(),
        on_wire.len()
    );
    assert!(
        !on_wire.is_empty(),
        "no measurement reached the wire ({polls} polls)"
    );
    assert_eq!(
        recorded,
        on_wire.len(),
        "measurements the bird sent were not recorded ({polls} polls)"
    );
    // time stamps move on with the measurements
    assert!(got.windows(2).all(|w| w[1].t_host_s > w[0].t_host_s));
}

#[test]
fn garbage_bursts_are_counted_and_their_log_rate_limited() {
    let _serial = crate::common::serial_devices();
    let emu = FobEmulator::start(EmulatorConfig::default()).unwrap();
    let mut t = FobTracker::open(emu.path(), &fast_options()).unwrap();
    let want = poses(200, 300.0);
    let started = Instant::now();
    let served_at_start = emu.served().len();
    for (k, chunk) in want.chunks(4).enumerate() {
        // 7-bit line noise (no phasing bit): one burst before every 4th record
        emu.inject(Fault::Garbage(vec![0x11, 0x22, 0x33, 0x44, 0x55]));
        emu.push_poses(chunk.to_vec());
        // one burst at a time (the emulator would merge queued ones)
        assert!(emu.wait_served(served_at_start + 4 * (k + 1), Duration::from_secs(5)));
    }
    let run = read_all(&mut t, &emu, 0, Duration::from_secs(10));
    let secs = started.elapsed().as_secs_f64();
    assert!(run.error.is_none(), "{:?}", run.error);
    assert_nothing_lost(&run, &emu, &want, PositionRange::Inches36);
    let counted = t
        .status()
        .faults
        .iter()
        .find(|(k, _)| k == "garbage")
        .map_or(0, |(_, n)| *n);
    assert!(
        (50..=100).contains(&counted),
        "{counted} garbage reports for 50 bursts"
    );
    let lines = run.warnings.iter().filter(|w| w.contains("garbage")).count();
    assert!(
        lines as f64 <= (secs + 1.0) * 4.0,
        "{lines} garbage lines in {secs:.1} s"
    );
    assert_eq!(
        run.warnings
            .iter()
            .filter(|w| w.contains("garbage (first of this kind)"))
            .count(),
        1
    );
}

#[test]
fn an_unplug_longer_than_2_s_is_waited_out_and_tracking_resumes() {
    let _serial = crate::common::serial_devices();
    use emcal::devices::{DeviceEvent, spawn_stream};
    let dir = tempfile::tempdir().unwrap();
    let link = dir.path().join("ttyFOB");
    let first = FobEmulator::start(EmulatorConfig::default()).unwrap();
    std::os::unix::fs::symlink(first.path(), &link).unwrap();
    let opts = FobOptions {
        max_reconnects: FobOptions::default().max_reconnects, // until stopped
        reconnect_backoff: FobOptions::default().reconnect_backoff,
        ..fast_options()
    };
    let t = FobTracker::open(link.to_str().unwrap(), &opts).unwrap();
    let h = spawn_stream(Box::new(t), 16, std::sync::Arc::new(|| {}));
    let before = poses(30, 100.0);
    first.push_poses(before.clone());
    let mut got: Vec<Sample> = Vec::new();
    let mut messages: Vec<String> = Vec::new();
    let deadline = Instant::now() + Duration::from_secs(30);
    let event = |got: &mut Vec<Sample>, messages: &mut Vec<String>| match h
        .events
        .recv_timeout(Duration::from_millis(100))
    {
        Ok(DeviceEvent::Samples(s)) => got.extend(s),
        Ok(DeviceEvent::Status(s)) => messages.push(s.message),
        Ok(DeviceEvent::Closed(why)) => panic!("the stream ended: {why:?}"),
        _ => {}
    };
    while got.len() < before.len() + 1 {
        assert!(Instant::now() < deadline, "only {} samples", got.len());
        event(&mut got, &mut messages);
    }
    first.inject(Fault::ClosePort);
    while !messages.iter().any(|m| m.starts_with("reconnecting")) {
        assert!(Instant::now() < deadline, "never reconnecting: {messages:?}");
        event(&mut got, &mut messages);
    }
    let unplugged = Instant::now();
    std::fs::remove_file(&link).unwrap();
    drop(first);
    while unplugged.elapsed() < Duration::from_millis(2500) {
        event(&mut got, &mut messages);
    }
    let second = FobEmulator::start(EmulatorConfig::default()).unwrap();
    std::os::unix::fs::symlink(second.path(), &link).unwrap();
    let after = poses(60, 150.0)[30..].to_vec();
    second.push_poses(after.clone());
    let step = PositionRange::Inches36.resolution_mm();
    let has = |got: &[Sample], p: &Pose| {
        got.iter()
            .any(|s| (s.tool_in_device.translation.vector - p.translation.vector).amax() <= step)
    };
    while !after.iter().all(|p| has(&got, p)) {
        assert!(Instant::now() < deadline, "tracking never resumed: {messages:?}");
        event(&mut got, &mut messages);
    }
    h.stop();
    assert!(before.iter().chain(&after).all(|p| has(&got, p)));
    let attempts = messages
        .iter()
        .filter(|m| m.starts_with("reconnecting ("))
        .count();
    assert!(attempts >= 3, "{messages:?}");
    assert!(
        messages.last().is_some_and(|m| m.starts_with("tracking")),
        "{messages:?}"
    );
}

/// Poses of the samples of one tool.
fn of_tool(samples: &[Sample], tool: emcal::core::sample::Tool) -> Vec<Sample> {
    samples.iter().filter(|s| s.tool == tool).cloned().collect()
}

#[test]
fn a_second_bird_on_the_fbb_is_the_witness_in_group_mode() {
    use emcal::core::sample::Tool;
    let _serial = crate::common::serial_devices();
    let emu = FobEmulator::start(EmulatorConfig {
        witness_address: Some(2),
        ..EmulatorConfig::default()
    })
    .unwrap();
    let opts = FobOptions {
        hemisphere: Hemisphere::Lower,
        witness_address: Some(2),
        fbb_settle: Duration::ZERO,
        ..fast_options()
    };
    let mut t = FobTracker::open(emu.path(), &opts).unwrap();
    // both birds configured, each addressed with RS232 TO FBB
    assert_eq!(emu.hemisphere_of(1), Some(Hemisphere::Lower));
    assert_eq!(emu.hemisphere_of(2), Some(Hemisphere::Lower));
    // the rod sweeps while the witness sits still (tracker noise only)
    let rod = poses(200, 400.0);
    let still: Vec<Pose> = poses(150, 2.0)
        .into_iter()
        .map(|p| {
            pose_from_parts(
                [p.translation.x - 150.0, p.translation.y, 120.0],
                [1.0, 0.0, 0.0, 0.0],
            )
            .unwrap()
        })
        .collect();
    emu.push_poses(rod.clone());
    emu.push_witness_poses(still.clone());
    let deadline = Instant::now() + Duration::from_secs(10);
    let mut samples = vec![];
    let mut warnings = vec![];
    while Instant::now() < deadline {
        samples.extend(t.read().unwrap());
        warnings.extend(t.take_warnings());
        let wire = emu.served().len() + emu.served_witness().len();
        if emu.queued() == 0 && samples.len() + 1 >= wire {
            break;
        }
    }
    // (read once the stream runs: the emulator has decoded every command)
    let cmds = emu.commands();
    let at = |c: &Command| cmds.iter().position(|x| x == c).unwrap_or(usize::MAX);
    let auto = Command::Change {
        parameter: param::FBB_AUTO_CONFIG,
        data: vec![2],
    };
    let group = Command::Change {
        parameter: param::GROUP_MODE,
        data: vec![1],
    };
    assert!(at(&auto) < at(&group) && at(&group) < cmds.len(), "{cmds:?}");
    let format = Command::Format(RecordFormat::PositionQuaternion);
    let to_witness = cmds
        .windows(2)
        .any(|w| w[0] == Command::ToFbb(2) && w[1] == format);
    assert!(to_witness, "{cmds:?}");
    assert_eq!(cmds.last(), Some(&Command::Stream));
    let receiver = of_tool(&samples, Tool::Receiver);
    let witness = of_tool(&samples, Tool::Witness);
    // every witness record as served, in order, with its own frames
    assert_eq!(emu.served_witness(), still);
    assert_same_poses(&witness, &still, PositionRange::Inches36);
    let frames: Vec<u64> = witness.iter().map(|s| s.frame.unwrap()).collect();
    assert_eq!(frames, (1..=still.len() as u64).collect::<Vec<_>>());
    // every rod record pushed (the reply to the opening `B`, sent before
    // group mode, is dropped)
    assert_same_poses(&receiver, &rod, PositionRange::Inches36);
    assert!(samples.windows(2).all(|w| w[0].t_host_s <= w[1].t_host_s));
    assert!(warnings.iter().all(|w| !w.contains("garbage")), "{warnings:?}");
    assert_eq!(
        t.status().tools_visible,
        vec![(Tool::Receiver, true), (Tool::Witness, true)]
    );
    // a record from a bird nobody configured is dropped and said
    let mut stray = Reading::from_pose(&rod[0], RotationConvention::default())
        .to_record(PositionRange::Inches36)
        .unwrap();
    stray.address = Some(5);
    emu.inject(Fault::Garbage(stray.encode(GROUP)));
    emu.push_poses(rod[..3].to_vec());
    let mut more = vec![];
    let deadline = Instant::now() + Duration::from_secs(5);
    while more.len() < 3 && Instant::now() < deadline {
        more.extend(t.read().unwrap());
        warnings.extend(t.take_warnings());
    }
    assert_eq!(more.len(), 3, "{more:?}");
    assert!(more.iter().all(|s| s.tool == Tool::Receiver));
    assert!(
        warnings.iter().any(|w| w.contains("FBB address 5")),
        "{warnings:?}"
    );
    t.shutdown();
}

#[test]
fn a_witness_bird_the_flock_lacks_is_refused_naming_its_address() {
    let _serial = crate::common::serial_devices();
    let emu = FobEmulator::start(EmulatorConfig::default()).unwrap();
    let opts = FobOptions {
        witness_address: Some(3),
        fbb_settle: Duration::ZERO,
        ..fast_options()
    };
    let e = FobTracker::open(emu.path(), &opts).err().unwrap().to_string();
    assert!(e.contains("FBB address 3") && e.contains("not accessible"), "{e}");
    // and a point-mode flock is refused before the port is touched
    let opts = FobOptions {
        mode: FobMode::Point,
        ..opts
    };
    let e = FobTracker::open("/nonexistent/port", &opts)
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("mode=stream"), "{e}");
}
