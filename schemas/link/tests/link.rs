//! The link between two zenoh sessions of this process over TCP on the loopback, with the real
//! iceoryx2 bus on both ends: samples cross with their headers unchanged, and what is not a
//! sample (or whose payload is not its topic's message, is larger than the topic carries, or
//! claims a length it does not decode to) is counted and skipped while the link goes on.

use flexrec_bus::{
    BusDomain, BusEvent, IoxTransport, Publisher, QosClass, Receiver, SampleHeader, SampleTimes,
    TopicSpec, Transport,
};
use flexrec_link::zenoh::Wait;
use flexrec_link::{Downlink, LinkCompression, LinkConfig, LinkTopic, Uplink, wire};
use flexrec_schemas::{cdr, geometry_msgs, sensor_msgs, std_msgs};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

/// Two connected sessions: (listening, connecting).
fn sessions() -> (flexrec_link::zenoh::Session, flexrec_link::zenoh::Session) {
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .expect("a free port")
        .port();
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let a = LinkConfig::new().listen(&endpoint).open().expect("listen");
    let b = LinkConfig::new()
        .connect(&endpoint)
        .open()
        .expect("connect");
    (a, b)
}

fn domain(tag: &str) -> BusDomain {
    BusDomain::new(&format!("fxlink_{}_{tag}", std::process::id())).expect("domain")
}

/// A small 16-bit depth image filled with `i`, CDR-encoded.
fn depth_image(i: u8) -> Vec<u8> {
    let width = 500 + u32::from(i);
    cdr::encode(&sensor_msgs::Image {
        header: std_msgs::Header::new(i64::from(i), "kinect_0_depth"),
        height: 1,
        width,
        encoding: "16UC1".into(),
        is_bigendian: 0,
        step: 2 * width,
        data: vec![i; 2 * width as usize],
    })
    .expect("encode")
}

/// Receives from `receiver` until `n` samples arrived or `limit` passed.
fn receive(
    receiver: &mut impl Receiver,
    n: usize,
    limit: Duration,
) -> Vec<(SampleHeader, Vec<u8>)> {
    let start = Instant::now();
    let mut got = Vec::new();
    while got.len() < n && start.elapsed() < limit {
        receiver
            .wait(Duration::from_millis(50), |e| {
                if let BusEvent::Sample {
                    header, payload, ..
                } = e
                {
                    got.push((header, payload.to_vec()));
                }
            })
            .expect("receive");
    }
    got
}

#[test]
fn a_device_sample_crosses_the_link_with_its_header_and_payload_unchanged() {
    let (recorder, host) = sessions();
    let topic = TopicSpec::new("/kinect_0/depth/image_raw", QosClass::Reliable { depth: 8 })
        .expect("topic")
        .initial_max_len(4096);
    let (far, near) = (domain("far"), domain("near"));
    // The recorder's end: a writer-like receiver, then the downlink publishing to it.
    let writer = IoxTransport::new(&near, "writer").expect("bus");
    let mut receiver = writer
        .receiver(std::slice::from_ref(&topic))
        .expect("receiver");
    let downlink = Downlink::start(
        &recorder,
        "flexrec/t1/kinect-pc/data",
        &near,
        "link-kinect-pc",
        &[LinkTopic {
            spec: topic.clone(),
            type_name: "sensor_msgs/msg/Image".into(),
            max_bytes: 4096,
        }],
        Duration::from_secs(10),
    )
    .expect("downlink");
    // The device's host: the uplink, then a device publishing on that host's bus.
    let uplink = Uplink::declare(
        &host,
        "flexrec/t1/kinect-pc/data",
        std::slice::from_ref(&topic),
    )
    .expect("uplink");
    uplink
        .wait_matched(Duration::from_secs(10))
        .expect("matched");
    let host_bus = IoxTransport::new(&far, "uplink").expect("bus");
    let device_bus = IoxTransport::new(&far, "kinect-pc").expect("bus");
    let stop = AtomicBool::new(false);
    let done = AtomicBool::new(false);
    let report = std::thread::scope(|scope| {
        let up =
            scope.spawn(|| uplink.run(&host_bus, &stop, &|| done.load(Ordering::Relaxed), 1 << 20));
        let mut publisher = device_bus.publisher(&topic).expect("publisher");
        let deadline = Instant::now() + Duration::from_secs(10);
        while publisher.receivers() == 0 && Instant::now() < deadline {
            std::thread::sleep(Duration::from_millis(5));
        }
        std::thread::sleep(Duration::from_millis(200));
        for i in 0..3u8 {
            let payload = depth_image(i);
            publisher
                .publish_bytes(
                    &payload,
                    SampleTimes::device(1_000 + i as i64).with_log_time(7_000 + i as i64),
                )
                .expect("publish");
        }
        done.store(true, Ordering::Relaxed);
        up.join().expect("uplink thread").expect("uplink")
    });
    assert_eq!(report.samples, 3, "{report:?}");
    let got = receive(&mut receiver, 3, Duration::from_secs(10));
    assert_eq!(got.len(), 3, "samples received over the link");
    for (i, (header, payload)) in got.iter().enumerate() {
        assert_eq!(header.seq, i as u64);
        assert_eq!(header.device_time_ns, 1_000 + i as i64);
        assert_eq!(header.log_time_ns(), Some(7_000 + i as i64));
        assert_eq!(payload, &depth_image(i as u8));
    }
    // The live figures, as the writer puts them on /flexrec/stream_status.
    let live = downlink
        .live_figures()
        .lock()
        .expect("figures")
        .counters("kinect-pc");
    assert_eq!((live.host.as_str(), live.samples), ("kinect-pc", 3));
    assert!(live.bytes > 3 * 1000, "{live:?}");
    assert!(live.latency_p50_ms.is_finite() && live.latency_p50_ms >= 0.0);
    assert!(
        live.outage_start.is_empty() && live.silent_s == 0.0,
        "{live:?}"
    );
    let figures = downlink.finish().expect("finish");
    assert_eq!(figures.samples, 3);
    assert_eq!(figures.malformed, 0);
    assert!(figures.latency_ms(0.99).is_some());
    drop((receiver, writer, host_bus, device_bus));
    for d in [&far, &near] {
        let r = flexrec_bus::remove_domain_files(d).expect("clean the bus domain");
        assert_eq!(r.alive_nodes, 0, "{r:?}");
    }
}

#[test]
fn malformed_and_foreign_samples_are_counted_and_the_link_goes_on() {
    let (recorder, peer) = sessions();
    let topic = TopicSpec::new("/robot/ee_pose", QosClass::Reliable { depth: 8 }).expect("topic");
    let near = domain("bad");
    let writer = IoxTransport::new(&near, "writer").expect("bus");
    let mut receiver = writer
        .receiver(std::slice::from_ref(&topic))
        .expect("receiver");
    let prefix = "flexrec/t2/robot-pc/data";
    let downlink = Downlink::start(
        &recorder,
        prefix,
        &near,
        "link-robot-pc",
        &[LinkTopic {
            spec: topic.clone(),
            type_name: "geometry_msgs/msg/PoseStamped".into(),
            max_bytes: 4096,
        }],
        Duration::from_secs(10),
    )
    .expect("downlink");
    let key = format!("{prefix}/robot/ee_pose");
    let publisher = peer
        .declare_publisher(key.clone())
        .wait()
        .expect("publisher");
    let deadline = Instant::now() + Duration::from_secs(10);
    while !publisher
        .matching_status()
        .wait()
        .expect("status")
        .matching()
        && Instant::now() < deadline
    {
        std::thread::sleep(Duration::from_millis(10));
    }
    let pose = cdr::encode(&geometry_msgs::PoseStamped {
        header: std_msgs::Header::new(42, "base"),
        ..Default::default()
    })
    .expect("encode");
    let sample = |seq: u64, payload: &[u8]| {
        wire::encode(
            &SampleHeader {
                seq,
                device_time_ns: 42,
                ..Default::default()
            },
            payload,
        )
    };
    let good = |seq: u64| sample(seq, &pose);
    let mut bad_magic = good(1);
    bad_magic[..4].copy_from_slice(b"JUNK");
    // What a hostile peer sends: a zstd payload claiming 4 GiB in front of four bytes, an LZ4
    // payload claiming less than it decodes to, one cut short, and an uncompressed payload
    // larger than the topic carries (4096 bytes).
    let compressed = |seq: u64, c: LinkCompression| {
        let mut out = Vec::new();
        let header = SampleHeader {
            seq,
            ..Default::default()
        };
        wire::encode_into(&header, &pose, c, &mut out);
        out
    };
    let mut bomb = compressed(2, LinkCompression::Zstd);
    bomb.truncate(wire::HEADER_LEN);
    bomb.extend_from_slice(&u32::MAX.to_le_bytes());
    bomb.extend_from_slice(&[0x28, 0xB5, 0x2F, 0xFD]);
    let mut lying = compressed(3, LinkCompression::Lz4);
    lying[wire::HEADER_LEN..wire::HEADER_LEN + 4].copy_from_slice(&4u32.to_le_bytes());
    let mut cut = compressed(3, LinkCompression::Zstd);
    cut.truncate(cut.len() - 3);
    let oversized = sample(3, &vec![0u8; 5000]);
    // A short one, one with another magic, the hostile four, one whose payload is not a
    // PoseStamped (a right header and encapsulation, then four bytes), a good one, its
    // duplicate, one on a topic the link does not carry, and a good one again.
    publisher.put(vec![1u8, 2, 3]).wait().expect("put");
    publisher.put(bad_magic).wait().expect("put");
    for hostile in [bomb, lying, cut, oversized] {
        publisher.put(hostile).wait().expect("put");
    }
    publisher
        .put(sample(4, b"\x00\x01\x00\x00pose"))
        .wait()
        .expect("put");
    publisher.put(good(5)).wait().expect("put");
    publisher.put(good(5)).wait().expect("put");
    peer.put(format!("{prefix}/robot/unknown"), good(0))
        .wait()
        .expect("put");
    publisher.put(good(6)).wait().expect("put");
    let got = receive(&mut receiver, 2, Duration::from_secs(10));
    let seqs: Vec<u64> = got.iter().map(|(h, _)| h.seq).collect();
    assert_eq!(seqs, vec![5, 6], "only the good samples reach the bus");
    assert_eq!(got[0].1, pose);
    // Give the downlink a moment to count what came last.
    std::thread::sleep(Duration::from_millis(200));
    let f = downlink.finish().expect("finish");
    assert_eq!(
        (f.samples, f.malformed, f.duplicates, f.unknown_topic),
        (2, 7, 1, 1),
        "{f:?}"
    );
    // The sequence numbers the bus saw start at 5: the receiver counts the five before as
    // missed.
    assert_eq!(
        receiver.stats()[0].missed_at_start,
        5,
        "{:?}",
        receiver.stats()[0]
    );
    drop((receiver, writer));
    flexrec_bus::remove_domain_files(&near).expect("clean the bus domain");
}

/// The seeds of the `link_wire` corpus are the samples `flexrec_link::fuzz::seeds` encodes
/// (`FLEXREC_WRITE_FUZZ_SEEDS=1` writes them there), and the whole corpus (seeds, what the
/// fuzzer grew, the inputs that made it fail) runs through the target's entry function without
/// a panic.
#[test]
fn fuzz_corpus_of_the_link_wire_format_runs_without_a_panic() {
    let dir = flexrec_schemas::fuzz::corpus_dir("link_wire");
    let seeds = flexrec_link::fuzz::seeds();
    assert!(seeds.len() > 20, "{} seeds", seeds.len());
    for (name, data) in &seeds {
        let path = dir.join(format!("seed-{name}"));
        if std::env::var_os("FLEXREC_WRITE_FUZZ_SEEDS").is_some() {
            std::fs::create_dir_all(&dir).expect("corpus directory");
            std::fs::write(&path, data).expect("write a seed");
        }
        let committed = std::fs::read(&path).unwrap_or_else(|e| {
            panic!(
                "{}: {e} (FLEXREC_WRITE_FUZZ_SEEDS=1 writes it)",
                path.display()
            )
        });
        assert!(
            &committed == data,
            "{} is not what the encoder writes",
            path.display()
        );
    }
    let n = flexrec_schemas::fuzz::replay_corpus("link_wire", flexrec_link::fuzz::link_wire);
    assert!(n >= seeds.len());
    // The honest seeds are accepted, the hostile ones refused: the corpus reaches both sides.
    let accepted = |name: &str| {
        let data = &seeds.iter().find(|(n, _)| n == name).expect(name).1;
        let max = flexrec_link::fuzz::MAX_LENS[usize::from(data[0] & 7)];
        wire::decode(&data[1..], max).is_ok()
    };
    for honest in [
        "depth-none",
        "depth-lz4",
        "depth-zstd",
        "pose-zstd",
        "timecode-lz4",
    ] {
        assert!(accepted(honest), "{honest}");
    }
    for hostile in [
        "depth-zstd-4gib",
        "depth-lz4-less",
        "bomb-zstd",
        "bomb-lz4",
        "depth-none-cut44",
    ] {
        assert!(!accepted(hostile), "{hostile}");
    }
}
