//! The writer end to end: samples published on the bus (in this process, as a device would)
//! land in the file with their sequence numbers, times and payloads; the file carries the session
//! document, its hash, the calibration and the static transforms; the writer's counters add up.

use flexrec_bus::{BusDomain, IoxTransport, Publisher, SampleTimes, Transport};
use flexrec_integration::{Harness, wait_until};
use flexrec_recorder::bench::bench_document;
use flexrec_recorder::document::{DOCUMENT_ATTACHMENT, SessionDocument};
use flexrec_recorder::session::record_options;
use flexrec_recorder::writer::record;
use flexrec_schemas::flexrec_msgs::{Contact, StreamCounters, StreamStatus};
use flexrec_schemas::geometry_msgs::{Wrench, WrenchStamped};
use flexrec_schemas::mcap_io::{
    DEVICE_CONTRACT_METADATA, FileEvent, McapReader, ReadFilter, SESSION_METADATA,
    STREAM_STATUS_METADATA,
};
use flexrec_schemas::std_msgs::Header;
use flexrec_schemas::tf2_msgs::TFMessage;
use flexrec_schemas::{cdr, topics};
use std::collections::BTreeMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

const SAMPLES: u64 = 300;

fn wrench(i: u64) -> WrenchStamped {
    let mut w = Wrench::default();
    w.force.z = i as f64 * 0.01;
    WrenchStamped {
        header: Header::new(1_000 + i as i64, "world"),
        wrench: w,
    }
}

fn contact(i: u64) -> Contact {
    Contact {
        header: Header::new(1_000 + i as i64, "world"),
        in_contact: i.is_multiple_of(2),
        normal_force_n: i as f64,
        ..Contact::default()
    }
}

#[test]
fn published_samples_land_in_the_file_with_their_sequence_times_and_the_document() {
    let h = Harness::new("writer_round_trip");
    let (doc, worlds) = bench_document(Some(1.0), 0).expect("the bench document resolves");
    let domain = format!("flexrec_wtest_{}", std::process::id());
    let out = h.path("rec.mcap");
    let finished = Arc::new(AtomicBool::new(false));
    // The writer's counters every 20 ms: the test waits on them for what the writer has seen.
    let options = record_options(&doc, &worlds, &out, &domain)
        .sources_finished(finished.clone())
        .join_timeout(Duration::from_secs(60))
        .status_period(Duration::from_millis(20));
    let counters: Mutex<Vec<StreamCounters>> = Mutex::new(Vec::new());
    let writer_sees = |what: &str, holds: &dyn Fn(&StreamCounters) -> bool| {
        wait_until(Duration::from_secs(60), what, || {
            let c = counters.lock().unwrap_or_else(|e| e.into_inner());
            [topics::robot::WRENCH.name(), topics::robot::CONTACT.name()]
                .iter()
                .all(|t| c.iter().any(|s| s.topic == *t && holds(s)))
        })
    };
    let stop = AtomicBool::new(false);
    let t0 = doc.plan.ltc_start_ns();
    let report = std::thread::scope(|s| {
        let writer = std::thread::Builder::new()
            .name("writer".into())
            .spawn_scoped(s, || {
                record(options, &stop, |stats| {
                    *counters.lock().unwrap_or_else(|e| e.into_inner()) = stats.streams.clone();
                })
            })
            .expect("writer thread");
        // A device: two of the robot PC's streams, published as it publishes them.
        let bus = IoxTransport::new(&BusDomain::new(&domain).expect("domain"), "robot-pc")
            .expect("transport");
        let spec = |name: &str| {
            doc.streams
                .iter()
                .find(|st| st.topic == name)
                .expect("a stream of the document")
                .bus_topic()
                .expect("a valid topic")
        };
        let mut wrenches = bus
            .publisher(&spec(topics::robot::WRENCH.name()))
            .expect("publisher");
        let mut contacts = bus
            .publisher(&spec(topics::robot::CONTACT.name()))
            .expect("publisher");
        wait_until(
            Duration::from_secs(60),
            "the writer to subscribe to both topics",
            || wrenches.receivers() > 0 && contacts.receivers() > 0,
        );
        writer_sees("the writer to see both publishers join", &|s| s.alive);
        for i in 0..SAMPLES {
            let times =
                SampleTimes::device(5_000 + i as i64).with_log_time(t0 + i as i64 * 8_333_333);
            wrenches
                .publish_bytes(&cdr::encode(&wrench(i)).expect("encode"), times)
                .expect("publish");
            contacts
                .publish_bytes(&cdr::encode(&contact(i)).expect("encode"), times)
                .expect("publish");
        }
        for p in [&wrenches, &contacts] {
            assert_eq!(p.stats().sent_without_receiver, 0, "{:?}", p.topic());
        }
        writer_sees(
            &format!("the writer to receive the {SAMPLES} samples of each topic"),
            &|s| s.received == SAMPLES,
        );
        drop((wrenches, contacts));
        finished.store(true, Ordering::Relaxed);
        writer.join().expect("writer thread")
    })
    .expect("the writer finishes");
    h.note(format!("report: {:?}", report.stats.streams));
    assert!(!report.interrupted);

    let reader = McapReader::open(&out).expect("the file opens");
    // Every sample, in order, with its sequence number, log and publish time and payload.
    for topic in [topics::robot::WRENCH.name(), topics::robot::CONTACT.name()] {
        let msgs: Vec<_> = reader
            .messages(ReadFilter::new().topics([topic]))
            .expect("read")
            .collect::<Result<_, _>>()
            .expect("every record reads");
        assert_eq!(msgs.len() as u64, SAMPLES, "{topic}");
        for (i, m) in msgs.iter().enumerate() {
            let i = i as u64;
            assert_eq!(u64::from(m.sequence), i, "{topic}");
            assert_eq!(m.log_time_ns, (t0 + i as i64 * 8_333_333) as u64, "{topic}");
            assert_eq!(m.publish_time_ns, 5_000 + i, "{topic}");
            if topic == topics::robot::WRENCH.name() {
                assert_eq!(m.decode::<WrenchStamped>().expect("decodes"), wrench(i));
            } else {
                assert_eq!(m.decode::<Contact>().expect("decodes"), contact(i));
            }
        }
    }
    // The writer's own records: per-second status, static transforms, metadata, attachments.
    let statuses: Vec<StreamStatus> = reader
        .messages(ReadFilter::new().topics([topics::STREAM_STATUS.name()]))
        .expect("read")
        .map(|m| m.expect("reads").decode().expect("decodes"))
        .collect();
    assert!(!statuses.is_empty(), "no /flexrec/stream_status message");
    let tf: Vec<TFMessage> = reader
        .messages(ReadFilter::new().topics([topics::TF_STATIC.name()]))
        .expect("read")
        .map(|m| m.expect("reads").decode().expect("decodes"))
        .collect();
    assert_eq!(tf, vec![doc.static_transforms.clone()]);
    let mut metadata: BTreeMap<String, BTreeMap<String, String>> = BTreeMap::new();
    let mut attachments = BTreeMap::new();
    for event in reader.events().expect("events") {
        match event.expect("reads") {
            FileEvent::Metadata { name, values } => {
                metadata.insert(name, values);
            }
            FileEvent::Attachment(a) => {
                attachments.insert(a.name.clone(), a.data);
            }
            _ => {}
        }
    }
    let session = &metadata[SESSION_METADATA];
    assert_eq!(session["config_hash"], doc.config_hash());
    assert_eq!(session["object"], "sponge");
    let attached = SessionDocument::from_json(&attachments[DOCUMENT_ATTACHMENT], "the attachment")
        .expect("the attached document parses");
    assert_eq!(attached, doc);
    assert_eq!(attached.config_hash(), session["config_hash"]);
    let calibration: serde_json::Value =
        serde_json::from_slice(&attachments["calibration.json"]).expect("calibration JSON");
    assert_eq!(calibration, doc.calibration);
    assert!(attachments.contains_key("template_sponge.obj"));
    // The device contract the samples arrived by (docs/device-contract.md).
    let contract = &metadata[DEVICE_CONTRACT_METADATA];
    assert_eq!(contract["version"], flexrec_bus::DEVICE_CONTRACT_VERSION);
    assert_eq!(
        contract["sample_header"],
        "flexrec_bus::header::SampleHeader (48 bytes)"
    );
    assert_eq!(contract["session_document"], "flexrec-session/1");
    // The final counters: what was published was received, nothing lost.
    let status = &metadata[STREAM_STATUS_METADATA];
    h.note(format!("{STREAM_STATUS_METADATA}: {status:?}"));
    for topic in [topics::robot::WRENCH.name(), topics::robot::CONTACT.name()] {
        let line = status
            .get(topic)
            .unwrap_or_else(|| panic!("no counters of {topic} in {status:?}"));
        let field = |name: &str| -> u64 {
            line.split_whitespace()
                .find_map(|kv| kv.strip_prefix(&format!("{name}=")))
                .and_then(|n| n.parse().ok())
                .unwrap_or_else(|| panic!("{topic}: no {name} in {line:?}"))
        };
        assert_eq!(
            [
                field("published"),
                field("received"),
                field("gaps"),
                field("transport_dropped"),
                field("writer_dropped"),
            ],
            [SAMPLES, SAMPLES, 0, 0, 0],
            "{topic}: {line}"
        );
    }
}

/// The fuzz corpora (`fuzz/corpus/`) of the session configuration and of bus sample headers
/// run through the fuzz targets' entry functions without a panic.
#[test]
fn fuzz_corpora_of_configurations_and_bus_samples_run_without_a_panic() {
    use flexrec_recorder::fuzz;
    for (target, entry) in [
        ("session_config", fuzz::session_config as fn(&[u8])),
        ("bus_sample", fuzz::bus_sample),
    ] {
        assert!(flexrec_schemas::fuzz::replay_corpus(target, entry) > 0);
    }
}

/// The seeds of the `link_handshake` corpus are the launches, reports and keys
/// `flexrec_recorder::fuzz::link_handshake_seeds` writes (`FLEXREC_WRITE_FUZZ_SEEDS=1` writes
/// them there); the whole corpus runs through the target without a panic; a host accepts the
/// recorder's own launches and refuses every forged one naming what is wrong, before it acts on
/// any size in it.
#[test]
fn fuzz_corpus_of_the_link_handshake_runs_and_forged_launches_are_refused() {
    use flexrec_recorder::streams::DeviceKind;
    let seeds = flexrec_recorder::fuzz::link_handshake_seeds();
    flexrec_schemas::fuzz::check_seeds("link_handshake", &seeds);
    let n = flexrec_schemas::fuzz::replay_corpus(
        "link_handshake",
        flexrec_recorder::fuzz::link_handshake,
    );
    assert!(n >= seeds.len());
    let seed = |name: &str| &seeds.iter().find(|(n, _)| n == name).expect(name).1[1..];
    for host in DeviceKind::ALL {
        let launch = seed(&format!("launch-{host}"));
        assert!(
            flexrec_recorder::fuzz::read_launch(launch, host).expect("the recorder's launch"),
            "{host}"
        );
        if host != DeviceKind::KinectPc {
            assert!(!flexrec_recorder::fuzz::read_launch(launch, DeviceKind::KinectPc).unwrap());
        }
    }
    for (name, names) in [
        ("launch-forged-sequences", "sequences"),
        ("launch-forged-stream-size", "`streams`"),
        ("launch-forged-camera-size", "`rig`"),
        ("launch-forged-session-name", "**"),
    ] {
        let started = std::time::Instant::now();
        let err = flexrec_recorder::fuzz::read_launch(seed(name), DeviceKind::KinectPc)
            .expect_err(name)
            .to_string();
        assert!(err.contains(names), "{name}: {err}");
        assert!(
            started.elapsed() < std::time::Duration::from_secs(30),
            "{name}: {:?}",
            started.elapsed()
        );
    }
}

#[test]
fn a_device_refuses_to_join_a_session_run_as_fast_as_possible() {
    // Joining means passing over what was due before now; a session run as fast as possible has
    // no such now, and the device would send its streams again from their start.
    let (doc, _worlds) = bench_document(Some(1.0), 0).expect("a document");
    let options = flexrec_recorder::device::DeviceOptions::new(
        flexrec_recorder::streams::DeviceKind::LtcReader,
        doc,
        "flexrec_test_join_fast",
    )
    .realtime(false)
    .join(true);
    let err = flexrec_recorder::device::run_device(&options, &AtomicBool::new(false))
        .expect_err("joining a --fast session");
    let text = err.to_string();
    assert!(
        text.contains("ltc-reader") && text.contains("--fast"),
        "{text}"
    );
}
