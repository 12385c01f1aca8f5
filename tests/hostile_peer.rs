//! A peer of a multi-host session gone bad, for the hostile-peer tests: it connects to the
//! recording host's link as an invited host would, fetches the launch of `HOST` (as that host
//! does, learning the session and its streams), and sends junk on the host's data keys while the
//! real host streams: decompression bombs, lengths that lie (in the wire form and inside the
//! message), payloads larger than the topic carries, and samples cut short.
//!
//! `flexrec-hostile-peer ENDPOINT HOST SAMPLES SECONDS` sends `SAMPLES` of them, round-robin
//! over the kinds and the host's topics, spread over `SECONDS` from the moment the recording
//! host subscribes to the host's keys, then prints `sent=N` and one `KIND=N` line per kind and
//! exits 0.

use flexrec_link::wire::{self, LinkCompression};
use flexrec_link::zenoh::Wait;
use flexrec_link::{LinkConfig, zenoh};
use flexrec_schemas::{cdr, sensor_msgs, std_msgs};
use std::collections::BTreeMap;
use std::time::{Duration, Instant};

/// A stream of the launched host, as the launch's session document lists it.
struct Stream {
    topic: String,
    type_name: String,
    max_bytes: usize,
}

/// The kinds of junk, in the order they are sent.
const KINDS: [&str; 10] = [
    "claims_4gib_zstd",
    "claims_4gib_lz4",
    "bomb_zstd_honest_claim",
    "bomb_zstd_claims_topic_max",
    "bomb_lz4_claims_topic_max",
    "length_less_than_payload",
    "length_more_than_payload",
    "larger_than_topic",
    "cut_short",
    "cdr_length_lies",
];

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let [_, endpoint, host, samples, seconds] = &args[..] else {
        eprintln!("usage: flexrec-hostile-peer ENDPOINT HOST SAMPLES SECONDS");
        std::process::exit(2);
    };
    let samples: usize = samples.parse().expect("SAMPLES is a count");
    let seconds: f64 = seconds.parse().expect("SECONDS is a number");
    // Plain TCP, as the session under test runs it (`--insecure`): no certificate is needed.
    let session = LinkConfig::new()
        .connect(endpoint)
        .insecure(true)
        .open()
        .unwrap_or_else(|e| panic!("{e}"));
    let (domain, streams) = fetch_launch(&session, host);
    eprintln!(
        "hostile peer: session {domain}, {} streams of {host}",
        streams.len()
    );
    let prefix = format!("flexrec/{domain}/{host}/data");
    let publishers: Vec<_> = streams
        .iter()
        .map(|s| {
            let key = flexrec_link::topic_key(&prefix, &s.topic).expect("a key");
            session
                .declare_publisher(key)
                .congestion_control(zenoh::qos::CongestionControl::Block)
                .wait()
                .expect("a publisher")
        })
        .collect();
    // The recording host's downlink subscribes to the host's keys once it launched the host.
    let deadline = Instant::now() + Duration::from_secs(60);
    while !publishers.iter().all(|p| {
        p.matching_status()
            .wait()
            .map(|m| m.matching())
            .unwrap_or(false)
    }) {
        assert!(
            Instant::now() < deadline,
            "no subscriber on {prefix} within 60 s"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    let mut sent: BTreeMap<&str, usize> = BTreeMap::new();
    let start = Instant::now();
    for i in 0..samples {
        // Paced: sample `i` leaves at its share of the spread.
        let due = start + Duration::from_secs_f64(seconds * i as f64 / samples as f64);
        std::thread::sleep(due.saturating_duration_since(Instant::now()));
        let kind = KINDS[i % KINDS.len()];
        let t = (i / KINDS.len()) % streams.len();
        let bytes = junk(kind, &streams[t], i as u64);
        publishers[t].put(bytes).wait().expect("put");
        *sent.entry(kind).or_default() += 1;
    }
    println!("sent={samples}");
    for (kind, n) in &sent {
        println!("{kind}={n}");
    }
    // Let the last samples leave before the session closes.
    std::thread::sleep(Duration::from_millis(500));
    let _ = session.close().wait();
}

/// The session's bus domain and `host`'s streams, from the launch the recording host offers.
fn fetch_launch(session: &zenoh::Session, host: &str) -> (String, Vec<Stream>) {
    let key = format!("flexrec/launch/{host}");
    let deadline = Instant::now() + Duration::from_secs(90);
    loop {
        let replies = session
            .get(&key)
            .timeout(Duration::from_millis(500))
            .wait()
            .expect("a query");
        while let Ok(reply) = replies.recv() {
            let Ok(sample) = reply.result() else { continue };
            let launch: serde_json::Value =
                serde_json::from_slice(&sample.payload().to_bytes()).expect("a launch");
            let domain = launch["session"].as_str().expect("a session").to_string();
            let streams = launch["document"]["streams"]
                .as_array()
                .expect("streams")
                .iter()
                .filter(|s| s["device"] == host)
                .map(|s| Stream {
                    topic: s["topic"].as_str().expect("topic").to_string(),
                    type_name: s["type_name"].as_str().expect("type").to_string(),
                    max_bytes: s["max_bytes"].as_u64().expect("max_bytes") as usize,
                })
                .collect();
            return (domain, streams);
        }
        assert!(Instant::now() < deadline, "no launch of {host} within 90 s");
        std::thread::sleep(Duration::from_millis(100));
    }
}

/// One sample of junk of `kind` for `stream`. Its sequence number is near the end of `u64`: a
/// sample that got through would make every honest one after it a duplicate.
fn junk(kind: &str, stream: &Stream, i: u64) -> Vec<u8> {
    let header = flexrec_bus::SampleHeader {
        seq: u64::MAX - i,
        device_time_ns: 1,
        log_time_ns: 1,
        publish_wall_ns: flexrec_bus::wall_now_ns(),
        ..Default::default()
    };
    let max = stream.max_bytes;
    let encoded = |payload: &[u8], c: LinkCompression| {
        let mut out = Vec::new();
        wire::encode_into(&header, payload, c, &mut out);
        out
    };
    let claim = |mut bytes: Vec<u8>, claimed: u32| {
        bytes[wire::HEADER_LEN..wire::HEADER_LEN + 4].copy_from_slice(&claimed.to_le_bytes());
        bytes
    };
    // A message of the topic's type, where the type is an image (the link's large messages).
    let image = || {
        cdr::encode(&sensor_msgs::Image {
            header: std_msgs::Header::new(1, "junk"),
            height: 1,
            width: 64,
            encoding: "mono8".into(),
            step: 64,
            data: vec![7; 64],
            ..Default::default()
        })
        .expect("an image encodes")
    };
    match kind {
        "claims_4gib_zstd" => claim(encoded(&[1, 2, 3, 4], LinkCompression::Zstd), u32::MAX),
        "claims_4gib_lz4" => claim(encoded(&[1, 2, 3, 4], LinkCompression::Lz4), u32::MAX),
        // 256 MiB of zeros in some kilobytes, claimed as it is.
        "bomb_zstd_honest_claim" => bomb(&header, 256 << 20, None),
        // 64 MiB of zeros claimed as the topic's largest message: decoding stops past it.
        "bomb_zstd_claims_topic_max" => bomb(&header, 64 << 20, Some(max as u32)),
        "bomb_lz4_claims_topic_max" => claim(
            encoded(&vec![0; 2 * max + 4096], LinkCompression::Lz4),
            max as u32,
        ),
        "length_less_than_payload" => {
            let payload = image();
            claim(
                encoded(&payload, LinkCompression::Lz4),
                payload.len() as u32 / 2,
            )
        }
        "length_more_than_payload" => {
            let payload = image();
            claim(
                encoded(&payload, LinkCompression::Zstd),
                2 * payload.len() as u32,
            )
        }
        "larger_than_topic" => encoded(&vec![0; max + 1], LinkCompression::None),
        "cut_short" => {
            let payload = image();
            let bytes = encoded(&payload, LinkCompression::Zstd);
            match i / KINDS.len() as u64 % 3 {
                0 => bytes[..wire::HEADER_LEN - 3].to_vec(),
                1 => bytes[..wire::HEADER_LEN + 2].to_vec(),
                _ => bytes[..bytes.len() - 4].to_vec(),
            }
        }
        "cdr_length_lies" => {
            // The wire form is right; inside, an image's data claims 2 GiB, or (every other
            // type of a host's streams starts with a header too) the header's frame id does.
            let payload = if stream.type_name == "sensor_msgs/msg/Image" {
                let mut payload = image();
                let at = payload.len() - 64 - 4;
                payload[at..at + 4].copy_from_slice(&(1u32 << 31).to_le_bytes());
                payload
            } else {
                let mut payload = vec![0, 1, 0, 0];
                payload.extend_from_slice(&[0; 8]);
                payload.extend_from_slice(&(1u32 << 31).to_le_bytes());
                payload.extend_from_slice(b"junk");
                payload
            };
            encoded(&payload, LinkCompression::None)
        }
        other => unreachable!("{other}"),
    }
}

/// A zstd bomb: `zeros` zero bytes compressed, claiming `claimed` (default: the truth).
fn bomb(header: &flexrec_bus::SampleHeader, zeros: usize, claimed: Option<u32>) -> Vec<u8> {
    thread_local! {
        static PACKED: std::cell::RefCell<BTreeMap<usize, Vec<u8>>> = Default::default();
    }
    let packed = PACKED.with(|p| {
        p.borrow_mut()
            .entry(zeros)
            .or_insert_with(|| zstd::bulk::compress(&vec![0; zeros], 1).expect("zstd"))
            .clone()
    });
    let mut out = wire::encode(header, &[]);
    out[44] = 2;
    out.extend_from_slice(&claimed.unwrap_or(zeros as u32).to_le_bytes());
    out.extend_from_slice(&packed);
    out
}
