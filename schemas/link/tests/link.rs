//! The link between zenoh sessions of this process on the loopback, with the real iceoryx2 bus
//! on both ends: samples cross with their headers unchanged, and what is not a sample (or whose
//! payload is not its topic's message, is larger than the topic carries, or claims a length it
//! does not decode to) is counted and skipped while the link goes on. Over mutual TLS with an
//! access list, only the invited certificate name publishes into the session: a stranger with
//! a certificate of the same CA and a peer without any certificate are refused and counted.
//! The other tests choose plain TCP explicitly (`insecure`).

use flexrec_bus::{
    BusDomain, BusEvent, IoxTransport, Publisher, QosClass, Receiver, SampleHeader, SampleTimes,
    TopicSpec, Transport,
};
use flexrec_link::zenoh::Wait;
use flexrec_link::{Downlink, LinkCompression, LinkConfig, LinkTopic, TlsFiles, Uplink, wire};
use flexrec_schemas::{cdr, geometry_msgs, sensor_msgs, std_msgs};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .expect("a free port")
        .port()
}

/// Two sessions connected over plain TCP, chosen explicitly: (listening, connecting).
fn sessions() -> (flexrec_link::zenoh::Session, flexrec_link::zenoh::Session) {
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let a = LinkConfig::new()
        .insecure(true)
        .listen(&endpoint)
        .open()
        .expect("listen");
    let b = LinkConfig::new()
        .insecure(true)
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
        // The uplink creates its bus receiver in its own thread: wait until it is there, then
        // the start-up handshake returns once it has attached, so nothing published after it
        // is missed. (Asserted after the scope: a panic here would wait for the uplink forever.)
        let deadline = Instant::now() + Duration::from_secs(30);
        while publisher.receivers() == 0 && Instant::now() < deadline {
            std::thread::sleep(Duration::from_millis(5));
        }
        let acks = flexrec_bus::handshake(&[&publisher], 1, Duration::from_secs(10));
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
        (up.join().expect("uplink thread").expect("uplink"), acks)
    });
    let (report, acks) = report;
    assert_eq!(
        acks.expect("handshake"),
        1,
        "the uplink never attached to the device's publisher"
    );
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
    // The foreign sample came from another publisher, so it may be counted after the last good
    // one arrived: wait for the live figures to hold every sample sent.
    let live = downlink.live_figures();
    let deadline = Instant::now() + Duration::from_secs(10);
    loop {
        let f = live.lock().expect("figures").clone();
        if f.samples + f.malformed + f.duplicates + f.unknown_topic >= 11
            || Instant::now() > deadline
        {
            break;
        }
        std::thread::sleep(Duration::from_millis(10));
    }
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

/// Runs `openssl` with `args` in `dir`, panicking with its output when it fails.
fn openssl(dir: &std::path::Path, args: &[&str]) {
    let out = std::process::Command::new("openssl")
        .current_dir(dir)
        .args(args)
        .output()
        .expect("openssl (from .ci/setup)");
    assert!(
        out.status.success(),
        "openssl {}: {}",
        args.join(" "),
        String::from_utf8_lossy(&out.stderr)
    );
}

/// A CA `ca` in `dir` and, for each of `names`, a certificate of that common name signed by it
/// (for 127.0.0.1) and its key: `<name>.pem`, `<name>.key`.
fn certificates(dir: &std::path::Path, ca: &str, names: &[&str]) {
    let (ca_key, ca_pem) = (format!("{ca}.key"), format!("{ca}.pem"));
    let ca_subject = format!("/CN={ca}");
    openssl(
        dir,
        &[
            "req",
            "-x509",
            "-newkey",
            "rsa:2048",
            "-nodes",
            "-days",
            "2",
            "-keyout",
            &ca_key,
            "-out",
            &ca_pem,
            "-subj",
            &ca_subject,
        ],
    );
    for name in names {
        let (key, csr, pem, ext) = (
            format!("{name}.key"),
            format!("{name}.csr"),
            format!("{name}.pem"),
            format!("{name}.ext"),
        );
        let subject = format!("/CN={name}");
        openssl(
            dir,
            &[
                "req", "-newkey", "rsa:2048", "-nodes", "-keyout", &key, "-out", &csr, "-subj",
                &subject,
            ],
        );
        std::fs::write(
            dir.join(&ext),
            "subjectAltName=IP:127.0.0.1\nbasicConstraints=CA:FALSE\nkeyUsage=digitalSignature,keyEncipherment\nextendedKeyUsage=serverAuth,clientAuth\n",
        )
        .expect("write the extensions");
        openssl(
            dir,
            &[
                "x509",
                "-req",
                "-in",
                &csr,
                "-CA",
                &ca_pem,
                "-CAkey",
                &ca_key,
                "-CAcreateserial",
                "-days",
                "2",
                "-out",
                &pem,
                "-extfile",
                &ext,
            ],
        );
    }
}

fn tls_files(dir: &std::path::Path, ca: &str, name: &str) -> TlsFiles {
    TlsFiles {
        root_ca: dir.join(format!("{ca}.pem")),
        cert: dir.join(format!("{name}.pem")),
        key: dir.join(format!("{name}.key")),
    }
}

/// Waits until `done()` or `limit` passed; returns whether it became true.
fn wait_until(limit: Duration, mut done: impl FnMut() -> bool) -> bool {
    let deadline = Instant::now() + limit;
    while !done() {
        if Instant::now() >= deadline {
            return false;
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    true
}

#[test]
fn plain_tcp_needs_the_explicit_choice_and_tls_its_files() {
    let err = LinkConfig::new()
        .listen("tcp/127.0.0.1:7447")
        .open()
        .map(|_| ())
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("tcp/127.0.0.1:7447") && err.contains("--insecure"),
        "{err}"
    );
    let err = LinkConfig::new()
        .connect("tls/127.0.0.1:7447")
        .open()
        .map(|_| ())
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("tls/127.0.0.1:7447") && err.contains("tls_cert"),
        "{err}"
    );
}

/// The recorder admits the certificate name `kinect-pc`. A stranger with a certificate of the
/// same CA named `stranger` connects and publishes on the session's keys, and so does a peer
/// with the CA but no certificate of its own: the bus sees the invited host's samples only, the
/// stranger is refused by name and address, and the peer without a certificate is refused in
/// the handshake, counted.
#[test]
fn only_the_invited_certificate_name_publishes_into_the_session() {
    use tracing_subscriber::Layer;
    use tracing_subscriber::layer::SubscriberExt;
    // The test's output shows the link's warnings (the refusals among them).
    let _ = tracing::subscriber::set_global_default(
        tracing_subscriber::registry()
            .with(flexrec_link::handshake_refusals_layer())
            .with(
                tracing_subscriber::fmt::layer()
                    .with_test_writer()
                    .with_filter(tracing_subscriber::filter::LevelFilter::WARN),
            ),
    );
    let dir = tempfile::tempdir().expect("scratch directory");
    certificates(dir.path(), "labca", &["recorder", "kinect-pc", "stranger"]);
    let endpoint = format!("tls/127.0.0.1:{}", free_port());
    let recorder_config = LinkConfig::new()
        .listen(&endpoint)
        .tls(Some(tls_files(dir.path(), "labca", "recorder")))
        .admit(["kinect-pc"]);
    let recorder = recorder_config.open().expect("listen");
    let watch = flexrec_link::PeerWatch::start(&recorder, &recorder_config).expect("watch");
    let topic = TopicSpec::new("/robot/ee_pose", QosClass::Reliable { depth: 8 }).expect("topic");
    let near = domain("acl");
    let writer = IoxTransport::new(&near, "writer").expect("bus");
    let mut receiver = writer
        .receiver(std::slice::from_ref(&topic))
        .expect("receiver");
    let prefix = "flexrec/t3/kinect-pc/data";
    let downlink = Downlink::start(
        &recorder,
        prefix,
        &near,
        "link-kinect-pc",
        &[LinkTopic {
            spec: topic.clone(),
            type_name: "geometry_msgs/msg/PoseStamped".into(),
            max_bytes: 4096,
        }],
        Duration::from_secs(10),
    )
    .expect("downlink");
    let key = format!("{prefix}/robot/ee_pose");
    let pose = |seq: u64| {
        let payload = cdr::encode(&geometry_msgs::PoseStamped {
            header: std_msgs::Header::new(seq as i64, "base"),
            ..Default::default()
        })
        .expect("encode");
        wire::encode(
            &SampleHeader {
                seq,
                device_time_ns: seq as i64,
                ..Default::default()
            },
            &payload,
        )
    };
    let peer = |name: &str| {
        LinkConfig::new()
            .connect(&endpoint)
            .tls(Some(tls_files(dir.path(), "labca", name)))
            .open()
            .expect("connect")
    };

    // The stranger: a certificate of the lab's CA, a name the session does not invite.
    let stranger = peer("stranger");
    assert!(
        wait_until(Duration::from_secs(20), || !watch.refused().is_empty()),
        "the stranger's link never came"
    );
    let refused = watch.refused();
    assert_eq!(refused.len(), 1, "{refused:?}");
    assert_eq!(refused[0].name.as_deref(), Some("stranger"), "{refused:?}");
    assert!(
        refused[0].address.starts_with("tls/127.0.0.1:"),
        "{refused:?}"
    );
    let stranger_pub = stranger.declare_publisher(key.clone()).wait().expect("pub");
    // The session's subscriber is never declared to it: it sees no one to publish to.
    assert!(
        !stranger_pub
            .matching_status()
            .wait()
            .expect("status")
            .matching()
    );
    // A peer without a certificate: the lab's CA to check the recorder, nothing to show.
    let mut bare = flexrec_link::zenoh::Config::default();
    for (k, v) in [
        ("mode", "\"peer\"".to_string()),
        ("scouting/multicast/enabled", "false".into()),
        ("connect/endpoints", format!("[\"{endpoint}\"]")),
        (
            "transport/link/tls/root_ca_certificate",
            format!("\"{}\"", dir.path().join("labca.pem").display()),
        ),
        ("transport/link/tls/verify_name_on_connect", "false".into()),
    ] {
        bare.insert_json5(k, &v).expect("config");
    }
    let bare = flexrec_link::zenoh::open(bare).wait().expect("open");
    assert!(
        wait_until(
            Duration::from_secs(20),
            || flexrec_link::handshake_refusals() > 0
        ),
        "the peer without a certificate was not refused in the handshake"
    );

    // The invited host, then the stranger and the peer without a certificate publishing on the
    // same key with sequence numbers the host never reaches.
    let kinect = peer("kinect-pc");
    let publisher = kinect.declare_publisher(key.clone()).wait().expect("pub");
    assert!(
        wait_until(Duration::from_secs(20), || publisher
            .matching_status()
            .wait()
            .expect("status")
            .matching()),
        "the invited host never saw the session's subscriber"
    );
    for seq in 0..3 {
        stranger
            .put(key.clone(), pose(100 + seq))
            .wait()
            .expect("put");
        bare.put(key.clone(), pose(200 + seq)).wait().expect("put");
        publisher.put(pose(seq)).wait().expect("put");
    }
    stranger.put(key.clone(), pose(103)).wait().expect("put");
    // The host's last sample comes after everything the others sent.
    publisher.put(pose(3)).wait().expect("put");
    let got = receive(&mut receiver, 4, Duration::from_secs(10));
    let seqs: Vec<u64> = got.iter().map(|(h, _)| h.seq).collect();
    assert_eq!(seqs, vec![0, 1, 2, 3], "only the invited host's samples");
    let f = downlink.finish().expect("finish");
    assert_eq!(
        (f.samples, f.malformed, f.duplicates, f.unknown_topic),
        (4, 0, 0, 0),
        "{f:?}"
    );
    // The stranger came once and was refused once; the invited host was admitted.
    assert_eq!(watch.refused().len(), 1, "{:?}", watch.refused());
    assert_eq!(watch.admitted(), 1);
    drop((receiver, writer));
    flexrec_bus::remove_domain_files(&near).expect("clean the bus domain");
}

/// The seeds of the `link_wire` corpus are the samples `flexrec_link::fuzz::seeds` encodes
/// (`FLEXREC_WRITE_FUZZ_SEEDS=1` writes them there), and the whole corpus (seeds, what the
/// fuzzer grew, the inputs that made it fail) runs through the target's entry function without
/// a panic.
#[test]
fn fuzz_corpus_of_the_link_wire_format_runs_without_a_panic() {
    let seeds = flexrec_link::fuzz::seeds();
    assert!(seeds.len() > 20, "{} seeds", seeds.len());
    flexrec_schemas::fuzz::check_seeds("link_wire", &seeds);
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
