//! Criterion benches of OpenIGTLink: the added delay of `emcal serve` per
//! pose (from `IgtlServer::publish` to the bytes arriving at a client on
//! loopback, an upper bound on "pose in to bytes written"), and the codec's
//! encode and streaming-decode costs.
#![allow(clippy::unwrap_used, clippy::expect_used)]
use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use emcal::core::pose::pose_from_parts;
use emcal::devices::igtl::codec::{
    Body, Decoder, HEADER_SIZE, Message, TRANSFORM_SIZE, Timestamp, Transform,
};
use emcal::devices::igtl::{CorrectedPose, IgtlServer, ServerOptions};
use std::hint::black_box;
use std::io::Read;
use std::net::{SocketAddr, TcpStream};
use std::sync::Arc;
use std::time::Duration;

fn pose(i: u64) -> CorrectedPose {
    let a = 1e-3 * i as f64;
    CorrectedPose {
        t_s: 1_700_000_000.0 + 0.025 * i as f64,
        valid: true,
        receiver_in_transmitter: pose_from_parts([a, -a, 250.0], [a.cos(), 0.0, 0.0, a.sin()]).unwrap(),
        inside: true,
        expected_error_mm: f64::NAN,
    }
}

fn serve_latency(c: &mut Criterion) {
    let server = IgtlServer::bind(ServerOptions {
        bind: SocketAddr::from(([127, 0, 0, 1], 0)),
        log: Arc::new(|_: &str| {}),
        ..ServerOptions::default()
    })
    .unwrap();
    let mut client = TcpStream::connect(server.local_addr()).unwrap();
    client.set_nodelay(true).unwrap();
    client.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
    assert!(server.wait_for_clients(1, Duration::from_secs(5)));
    let mut buf = vec![0u8; 4096];
    // the first pose also carries a STATUS (state change); read it all
    server.publish(&pose(0));
    assert!(server.flush(Duration::from_secs(5)));
    let _ = client.read(&mut buf).unwrap();
    let msg = HEADER_SIZE + TRANSFORM_SIZE;
    let mut i = 1;
    c.bench_function("igtl serve: publish -> bytes at client (loopback)", |b| {
        b.iter(|| {
            server.publish(&pose(i));
            i += 1;
            client.read_exact(&mut buf[..msg]).unwrap();
        })
    });
}

fn codec(c: &mut Criterion) {
    let m = Message::v1(
        "CorrectedReceiver",
        Timestamp::from_secs_f64(1_700_000_000.25),
        Body::Transform(Transform::from_pose(&pose(7).receiver_in_transmitter)),
    );
    c.bench_function("igtl encode TRANSFORM", |b| {
        b.iter(|| black_box(&m).encode().unwrap())
    });
    let one = m.encode().unwrap();
    let stream: Vec<u8> = (0..1000).flat_map(|_| one.iter().copied()).collect();
    let mut g = c.benchmark_group("igtl decode");
    g.throughput(Throughput::Elements(1000));
    g.bench_function("1000 TRANSFORMs in 4 KiB chunks", |b| {
        b.iter(|| {
            let mut d = Decoder::default();
            let mut n = 0;
            for chunk in stream.chunks(4096) {
                d.push(chunk);
                while let Some(r) = d.next_message() {
                    n += usize::from(r.is_ok());
                }
            }
            assert_eq!(n, 1000);
        })
    });
    g.finish();
}

criterion_group!(benches, serve_latency, codec);
criterion_main!(benches);
