//! `flexrec filter`, `cat`, `merge` and `replay --topics/--start/--end`, run on the sample log and
//! a short simulated session, their outputs read back by flexrec's reader and the outside readers.

use super::{SMALL_RIG, sample};
use flexrec_integration::Harness;
use flexrec_schemas::geometry_msgs::PoseStamped;
use flexrec_schemas::mcap_io::{Attachment, FileEvent, McapReader, McapWriter, Qos, WriterOptions};
use flexrec_schemas::std_msgs::Header;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// A message as compared: topic, sequence, log time, publish time, payload.
type Msg = (String, u32, u64, u64, Vec<u8>);
/// The messages of each topic without the topic: sequence, log time, publish time, payload.
type ByTopic = BTreeMap<String, Vec<(u32, u64, u64, Vec<u8>)>>;

/// Everything a file holds, read with flexrec's reader.
#[derive(Debug, Default)]
struct Contents {
    messages: Vec<Msg>,
    /// (topic, schema name) of every channel.
    channels: Vec<(String, String)>,
    metadata: Vec<(String, BTreeMap<String, String>)>,
    attachments: Vec<(String, String, Vec<u8>)>,
}

fn read(path: &Path) -> Contents {
    let reader = McapReader::open(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let mut c = Contents::default();
    for event in reader.events().expect("events") {
        match event.unwrap_or_else(|e| panic!("{}: {e}", path.display())) {
            FileEvent::Channel(ch) => c
                .channels
                .push((ch.topic.clone(), ch.type_name().to_string())),
            FileEvent::Message(m) => c.messages.push((
                m.channel.topic.clone(),
                m.sequence,
                m.log_time_ns,
                m.publish_time_ns,
                m.data.to_vec(),
            )),
            FileEvent::Metadata { name, values } => c.metadata.push((name, values)),
            FileEvent::Attachment(a) => c.attachments.push((a.name, a.media_type, a.data)),
            _ => {}
        }
    }
    c
}

impl Contents {
    /// Messages per topic in (log time, sequence) order.
    fn by_topic(&self) -> ByTopic {
        let mut map = ByTopic::new();
        for (t, s, l, p, d) in &self.messages {
            map.entry(t.clone())
                .or_default()
                .push((*s, *l, *p, d.clone()));
        }
        for v in map.values_mut() {
            v.sort_by_key(|(s, l, _, _)| (*l, *s));
        }
        map
    }
    fn metadata_without(&self, names: &[&str]) -> Vec<(String, BTreeMap<String, String>)> {
        let mut v: Vec<_> = self
            .metadata
            .iter()
            .filter(|(n, _)| !names.contains(&n.as_str()))
            .cloned()
            .collect();
        v.sort();
        v
    }
    fn record(&self, name: &str) -> &BTreeMap<String, String> {
        &self
            .metadata
            .iter()
            .find(|(n, _)| n == name)
            .unwrap_or_else(|| panic!("no {name} record"))
            .1
    }
    fn start_ns(&self) -> u64 {
        self.messages.iter().map(|m| m.2).min().expect("messages")
    }
}

/// The per-topic message counts both outside readers (Python `mcap` + `mcap-ros2-support`,
/// `rosbags`) decode, which must equal flexrec's.
fn assert_outside_readers_decode(h: &Harness, file: &Path, contents: &Contents) {
    let checker = Path::new(env!("CARGO_MANIFEST_DIR")).join("../tests/python/check_mcap.py");
    let out = h.run(h.python().arg(checker).arg(file));
    let decoded: serde_json::Value = serde_json::from_slice(&out.stdout).expect("checker JSON");
    let mut expected: BTreeMap<String, u64> = BTreeMap::new();
    for m in &contents.messages {
        *expected.entry(m.0.clone()).or_default() += 1;
    }
    for reader in ["mcap_ros2", "rosbags"] {
        for (topic, n) in &expected {
            assert_eq!(
                decoded[reader][topic].as_u64(),
                Some(*n),
                "{reader} on {topic} of {}",
                file.display()
            );
        }
    }
}

/// A short simulated session (small cameras): live-capture chunks, every attachment and
/// metadata record a recording has.
fn session(h: &Harness, name: &str) -> PathBuf {
    let _one = flexrec_integration::session_lock();
    std::fs::write(
        h.path("small.toml"),
        format!("[session]\nobject = \"foam_dice\"\nseed = 5\nsequences = 1\nduration_s = 0.5\n{SMALL_RIG}"),
    )
    .expect("write config");
    h.run(
        h.flexrec()
            .args(["session", "--fast", "--config", "small.toml", "-o"])
            .arg(name),
    );
    h.path(name)
}

#[test]
fn filter_by_topic_regex_and_timecode_window_keeps_exactly_the_expected_messages() {
    let h = Harness::new("filter_by_topic_regex_and_timecode_window");
    let input = read(&sample());
    let start = input.start_ns(); // 10:00:00:00 exactly

    // Topics: an include and an exclude pattern.
    h.run(h.flexrec().arg("filter").arg(sample()).args([
        "-o",
        "robot.mcap",
        "--topics",
        "^/robot/",
        "--exclude",
        "stick",
    ]));
    let robot = read(&h.path("robot.mcap"));
    let keep = |t: &str| t.starts_with("/robot/") && !t.contains("stick");
    let expected: Vec<&Msg> = input.messages.iter().filter(|m| keep(&m.0)).collect();
    assert_eq!(robot.messages.iter().collect::<Vec<_>>(), expected);
    assert_eq!(expected.len(), 3 * 240);
    let mut topics: Vec<&str> = robot.channels.iter().map(|c| c.0.as_str()).collect();
    topics.sort_unstable();
    assert_eq!(
        topics,
        ["/robot/contact", "/robot/ee_pose", "/robot/wrench"],
        "only the kept topics' channels"
    );
    assert_eq!(robot.attachments, input.attachments);
    assert_eq!(
        robot.metadata_without(&["flexrec.filter"]),
        input.metadata_without(&[])
    );
    let rec = robot.record("flexrec.filter");
    assert_eq!(rec["source"], "flexrec-sample.mcap");
    assert_eq!(rec["topics"], "^/robot/");
    assert_eq!(rec["exclude"], "stick");
    assert_eq!(rec["messages_written"], "720");
    assert_outside_readers_decode(&h, &h.path("robot.mcap"), &robot);

    // A timecode window and the same window in seconds give the same messages: those in
    // [start + 0.5 s, start + 1 s), plus the latched /tf_static from before it.
    h.run(h.flexrec().arg("filter").arg(sample()).args([
        "-o",
        "tc.mcap",
        "--start",
        "10:00:00:15",
        "--end",
        "10:00:01:00",
    ]));
    h.run(
        h.flexrec()
            .arg("filter")
            .arg(sample())
            .args(["-o", "s.mcap", "--start", "0.5", "--end", "1"]),
    );
    let (lo, hi) = (start + 500_000_000, start + 1_000_000_000);
    let expected: Vec<&Msg> = input
        .messages
        .iter()
        .filter(|m| (lo..hi).contains(&m.2) || (m.0 == "/tf_static" && m.2 < lo))
        .collect();
    assert!(expected.iter().any(|m| m.0 == "/tf_static"));
    let tc = read(&h.path("tc.mcap"));
    assert_eq!(tc.messages.iter().collect::<Vec<_>>(), expected);
    assert_eq!(read(&h.path("s.mcap")).messages, tc.messages);
    let rec = tc.record("flexrec.filter");
    assert_eq!(rec["start_ns"], lo.to_string());
    assert_eq!(rec["end_ns"], hi.to_string());
    assert_eq!(tc.attachments, input.attachments);
    assert_outside_readers_decode(&h, &h.path("tc.mcap"), &tc);

    // Without the latched topics' earlier messages.
    h.run(h.flexrec().arg("filter").arg(sample()).args([
        "-o",
        "strict.mcap",
        "--start",
        "0.5",
        "--end",
        "1",
        "--no-latched",
    ]));
    let strict = read(&h.path("strict.mcap"));
    let expected: Vec<&Msg> = input
        .messages
        .iter()
        .filter(|m| (lo..hi).contains(&m.2))
        .collect();
    assert_eq!(strict.messages.iter().collect::<Vec<_>>(), expected);
}

#[test]
fn a_merge_of_two_halves_equals_the_file_and_a_file_merged_with_itself_drops_every_copy() {
    let h = Harness::new("merge_of_two_halves");
    let file = session(&h, "s.mcap");
    let original = read(&file);
    let names: Vec<&str> = original.attachments.iter().map(|a| a.0.as_str()).collect();
    for name in ["calibration.json", "session.json", "template_foam_dice.obj"] {
        assert!(names.contains(&name), "the session has {name}: {names:?}");
    }
    let span = original.messages.iter().map(|m| m.2).max().unwrap() - original.start_ns();
    let half = format!("{:.3}", span as f64 * 0.5e-9);
    h.run(
        h.flexrec()
            .arg("filter")
            .arg(&file)
            .args(["-o", "a.mcap", "--end", &half]),
    );
    h.run(
        h.flexrec()
            .arg("filter")
            .arg(&file)
            .args(["-o", "b.mcap", "--start", &half]),
    );
    let (a, b) = (read(&h.path("a.mcap")), read(&h.path("b.mcap")));
    assert!(!a.messages.is_empty() && !b.messages.is_empty());
    assert_eq!(a.attachments, original.attachments);
    assert_eq!(b.attachments, original.attachments);

    let out = h.run(
        h.flexrec()
            .args(["merge", "b.mcap", "a.mcap", "-o", "m.mcap"]),
    );
    let text = String::from_utf8_lossy(&out.stdout);
    let merged = read(&h.path("m.mcap"));
    // Same messages per topic: counts, sequences, log and publish times, payload bytes.
    assert_eq!(merged.by_topic(), original.by_topic());
    assert_eq!(merged.messages.len(), original.messages.len());
    // In log-time order.
    assert!(merged.messages.windows(2).all(|w| w[0].2 <= w[1].2));
    // Same metadata and attachments (the halves' filter records folded into flexrec.merge).
    assert_eq!(
        merged.metadata_without(&["flexrec.merge"]),
        original.metadata_without(&[])
    );
    let mut got = merged.attachments.clone();
    let mut want = original.attachments.clone();
    got.sort();
    want.sort();
    assert_eq!(got, want);
    let rec = merged.record("flexrec.merge");
    assert_eq!(rec["source.0"], "b.mcap");
    assert_eq!(rec["source.1"], "a.mcap");
    assert_eq!(
        rec["source.1.flexrec.filter.end_ns"],
        a.record("flexrec.filter")["end_ns"]
    );
    // The latched /tf_static is in both halves: its copy is the only duplicate.
    let copies = a.messages.len() + b.messages.len() - original.messages.len();
    assert_eq!(rec["duplicates_dropped"], copies.to_string(), "{text}");
    assert_eq!(rec["conflicts"], "0");
    assert_outside_readers_decode(&h, &h.path("m.mcap"), &merged);

    // A file merged with itself: every message of the second copy is a duplicate.
    let out = h.run(
        h.flexrec()
            .arg("merge")
            .arg(&file)
            .arg(&file)
            .args(["-o", "self.mcap"]),
    );
    let text = String::from_utf8_lossy(&out.stdout);
    let n = original.messages.len();
    assert!(
        text.contains(&format!(
            "{n} messages written of {} read, {n} duplicates dropped",
            2 * n
        )),
        "{text}"
    );
    let twice = read(&h.path("self.mcap"));
    assert_eq!(twice.by_topic(), original.by_topic());
    assert_eq!(
        twice.metadata_without(&["flexrec.merge"]),
        original.metadata_without(&[])
    );
    assert_eq!(twice.attachments.len(), original.attachments.len());
}

/// Writes a small file of `/pose` messages; `tweak` changes the message of one sequence.
fn poses(path: &Path, tweak: Option<u32>, attachment: &[u8]) {
    let mut w = McapWriter::create(path, WriterOptions::new()).expect("create");
    let topic = w
        .add_topic::<PoseStamped>("/pose", Qos::Reliable)
        .expect("topic");
    w.attach(&Attachment {
        name: "calibration.json".into(),
        media_type: "application/json".into(),
        log_time_ns: 0,
        create_time_ns: 0,
        data: attachment.to_vec(),
    })
    .expect("attach");
    for i in 0..10u32 {
        let t = 1_000_000_000 + u64::from(i) * 10_000_000;
        let mut msg = PoseStamped {
            header: Header::new(t as i64, "world"),
            ..Default::default()
        };
        msg.pose.position.x = f64::from(i);
        if tweak == Some(i) {
            msg.pose.position.x += 0.5;
        }
        w.write_with_sequence(&topic, i, t, t, &msg).expect("write");
    }
    w.finish().expect("finish");
}

#[test]
fn merge_conflicts_are_reported_and_force_keeps_the_first() {
    let h = Harness::new("merge_conflicts");
    poses(&h.path("a.mcap"), None, b"{}");
    poses(&h.path("b.mcap"), Some(5), b"{}");
    let err = h.run_failing(
        h.flexrec()
            .args(["merge", "a.mcap", "b.mcap", "-o", "m.mcap"]),
    );
    assert!(
        err.contains("topic /pose sequence 5")
            && err.contains("a.mcap")
            && err.contains("b.mcap")
            && err.contains("--force"),
        "{err}"
    );
    assert!(!h.path("m.mcap").exists(), "no output after a conflict");

    let out = h.run(
        h.flexrec()
            .args(["merge", "a.mcap", "b.mcap", "-o", "m.mcap", "--force"]),
    );
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        text.contains("1 conflicts") && text.contains("topic /pose sequence 5"),
        "{text}"
    );
    let merged = read(&h.path("m.mcap"));
    assert_eq!(
        merged.messages,
        read(&h.path("a.mcap")).messages,
        "the first kept"
    );
    assert_eq!(merged.record("flexrec.merge")["conflicts"], "1");
    assert_eq!(merged.record("flexrec.merge")["duplicates_dropped"], "9");

    // A same-name attachment with other content.
    poses(&h.path("c.mcap"), None, b"{\"other\": 1}");
    let err = h.run_failing(
        h.flexrec()
            .args(["merge", "a.mcap", "c.mcap", "-o", "m2.mcap"]),
    );
    assert!(
        err.contains("attachment calibration.json differs between a.mcap")
            && err.contains("c.mcap"),
        "{err}"
    );

    // One topic with two types.
    let mut w = McapWriter::create(h.path("d.mcap"), WriterOptions::new()).expect("create");
    let t = w
        .add_topic::<flexrec_schemas::geometry_msgs::PointStamped>("/pose", Qos::Reliable)
        .expect("topic");
    w.write(&t, 1_000_000_000, 0, &Default::default())
        .expect("write");
    w.finish().expect("finish");
    let err = h.run_failing(
        h.flexrec()
            .args(["merge", "a.mcap", "d.mcap", "-o", "m3.mcap"]),
    );
    assert!(
        err.contains("topic /pose is geometry_msgs/msg/PoseStamped")
            && err.contains("geometry_msgs/msg/PointStamped"),
        "{err}"
    );
}

#[test]
fn cat_prints_decoded_messages_with_large_arrays_elided_and_json_lines_parse() {
    let h = Harness::new("cat_prints_decoded_messages");
    let input = read(&sample());
    let out = h.run(h.flexrec().arg("cat").arg("--json").arg(sample()));
    let lines: Vec<serde_json::Value> = String::from_utf8_lossy(&out.stdout)
        .lines()
        .map(|l| serde_json::from_str(l).unwrap_or_else(|e| panic!("{e}: {l}")))
        .collect();
    assert_eq!(lines.len(), input.messages.len());
    for (line, m) in lines.iter().zip(&input.messages) {
        assert_eq!(line["topic"], m.0);
        assert_eq!(line["sequence"], m.1);
        assert_eq!(line["log_time_ns"], m.2);
        assert_eq!(line["bytes"], m.4.len());
        assert!(line["message"].is_object(), "decoded: {line}");
    }
    let depth = lines
        .iter()
        .find(|l| l["topic"] == "/cam_depth/image_raw")
        .expect("a depth image");
    let msg = &depth["message"];
    let n = msg["height"].as_u64().unwrap() * msg["step"].as_u64().unwrap();
    assert_eq!(msg["data"], format!("<{n} bytes>"));
    assert_eq!(msg["encoding"], "16UC1");
    let mesh = lines
        .iter()
        .find(|l| l["topic"] == "/object/mesh")
        .expect("a mesh");
    assert!(
        mesh["message"]["vertices"]
            .as_str()
            .is_some_and(|v| v.ends_with(" x geometry_msgs/Point>")),
        "{mesh}"
    );
    let pose = lines
        .iter()
        .find(|l| l["topic"] == "/robot/ee_pose")
        .expect("a pose");
    assert!(pose["message"]["pose"]["orientation"]["w"].is_number());

    // Text, one topic.
    let out = h.run(
        h.flexrec()
            .args(["cat", "--topics", "depth/image"])
            .arg(sample()),
    );
    let text = String::from_utf8_lossy(&out.stdout);
    assert_eq!(text.lines().count(), 20);
    assert!(
        text.lines().all(|l| l.starts_with("/cam_depth/image_raw  ")
            && l.contains("#")
            && l.contains(&format!("data: <{n} bytes>"))),
        "{text}"
    );
}

/// A file flexrec did not write: a foreign CDR type, a protobuf channel, and an Image whose
/// payload is cut short.
fn foreign(path: &Path) {
    let file = std::fs::File::create(path).expect("create");
    let mut w = mcap::WriteOptions::new()
        .profile("ros2")
        .create(std::io::BufWriter::new(file))
        .expect("writer");
    let thing = w
        .add_schema("acme_msgs/msg/Thing", "ros2msg", b"int32 x")
        .expect("schema");
    let thing = w
        .add_channel(thing, "/acme/thing", "cdr", &BTreeMap::new())
        .expect("channel");
    let proto = w
        .add_schema("acme.Reading", "protobuf", b"\x0a\x00")
        .expect("schema");
    let proto = w
        .add_channel(proto, "/acme/reading", "protobuf", &BTreeMap::new())
        .expect("channel");
    let image = w
        .add_schema("sensor_msgs/msg/Image", "ros2msg", b"")
        .expect("schema");
    let image = w
        .add_channel(image, "/camera/image", "cdr", &BTreeMap::new())
        .expect("channel");
    for (i, (channel, data)) in [
        (thing, &[0u8, 1, 0, 0, 7, 0, 0, 0][..]),
        (proto, &[8, 1][..]),
        (image, &[0, 1, 0, 0, 9, 9][..]),
    ]
    .into_iter()
    .enumerate()
    {
        let header = mcap::records::MessageHeader {
            channel_id: channel,
            sequence: 0,
            log_time: 1_000 + i as u64,
            publish_time: 1_000 + i as u64,
        };
        w.write_to_known_channel(&header, data).expect("message");
    }
    w.finish().expect("finish");
}

#[test]
fn foreign_damaged_and_missing_inputs_give_a_clear_error_naming_them() {
    let h = Harness::new("tools_bad_input");
    foreign(&h.path("foreign.mcap"));

    // cat shows foreign types by size and names the topic whose payload does not decode.
    let out = h.output(h.flexrec().args(["cat", "foreign.mcap"]));
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(
        stdout.contains("/acme/thing")
            && stdout
                .contains("<8 bytes: type `acme_msgs/msg/Thing` is not in flexrec's message set>"),
        "{stdout}"
    );
    assert!(
        stdout.contains("/acme/reading") && stdout.contains("`protobuf`"),
        "{stdout}"
    );
    assert!(
        stderr.contains("foreign.mcap") && stderr.contains("/camera/image (1)"),
        "{stderr}"
    );
    assert!(!stderr.contains("panicked"), "{stderr}");
    // filter and merge copy foreign channels byte for byte.
    h.run(h.flexrec().args([
        "filter",
        "foreign.mcap",
        "-o",
        "f.mcap",
        "--exclude",
        "camera",
    ]));
    let f = read(&h.path("f.mcap"));
    assert_eq!(f.messages.len(), 2);
    assert!(
        f.channels
            .contains(&("/acme/reading".into(), "acme.Reading".into()))
    );
    h.run(
        h.flexrec()
            .args(["merge", "foreign.mcap", "f.mcap", "-o", "fm.mcap"]),
    );
    assert_eq!(read(&h.path("fm.mcap")).messages.len(), 3);

    std::fs::write(h.path("notes.txt"), "not a recording").expect("write");
    let bytes = std::fs::read(sample()).expect("sample");
    std::fs::write(h.path("cut.mcap"), &bytes[..bytes.len() / 2]).expect("write");
    let s = sample();
    let s = s.to_str().expect("utf-8 path");
    let cases: Vec<(Vec<&str>, Vec<&str>)> = vec![
        (vec!["cat", "absent.mcap"], vec!["absent.mcap"]),
        (
            vec!["filter", "absent.mcap", "-o", "x.mcap"],
            vec!["absent.mcap"],
        ),
        (
            vec!["merge", s, "absent.mcap", "-o", "x.mcap"],
            vec!["absent.mcap"],
        ),
        (
            vec!["cat", "notes.txt"],
            vec!["notes.txt", "not an MCAP file"],
        ),
        (
            vec!["filter", "notes.txt", "-o", "x.mcap"],
            vec!["notes.txt", "not an MCAP file"],
        ),
        (
            vec!["merge", s, "notes.txt", "-o", "x.mcap"],
            vec!["notes.txt", "not an MCAP file"],
        ),
        (
            vec!["filter", s, "-o", "x.mcap", "--topics", "(robot"],
            vec!["topics", "`(robot`", "regular expression"],
        ),
        (vec!["cat", s, "--topics", "[a-"], vec!["`[a-`"]),
        (
            vec!["replay", s, "--rrd", "x.rrd", "--exclude", "*"],
            vec!["exclude", "`*`"],
        ),
        (
            vec!["filter", s, "-o", "x.mcap", "--start", "5"],
            vec![
                "flexrec-sample.mcap",
                "starts after the last message",
                "+5.000 s",
            ],
        ),
        (
            vec!["filter", s, "-o", "x.mcap", "--end", "09:59:00:00"],
            vec!["flexrec-sample.mcap", "ends at or before the first message"],
        ),
        (
            vec!["filter", s, "-o", "x.mcap", "--start", "1", "--end", "0.5"],
            vec!["window is empty"],
        ),
        (
            vec!["filter", s, "-o", "x.mcap", "--start", "10:00:00:31"],
            vec!["--start", "10:00:00:31"],
        ),
        (
            vec!["filter", s, "-o", "x.mcap", "--end", "soon"],
            vec!["--end", "`soon`"],
        ),
        (
            vec!["replay", s, "--rrd", "x.rrd", "--start", "3"],
            vec!["flexrec-sample.mcap", "starts after the last message"],
        ),
        (vec!["cat", "cut.mcap"], vec!["cut.mcap", "flexrec recover"]),
        (
            vec!["filter", "cut.mcap", "-o", "x.mcap"],
            vec!["cut.mcap", "flexrec recover"],
        ),
        (
            vec!["merge", s, "cut.mcap", "-o", "x.mcap"],
            vec!["cut.mcap", "no summary section", "flexrec recover"],
        ),
        (
            vec!["filter", s, "-o", s],
            vec!["refusing to overwrite", "flexrec-sample.mcap"],
        ),
        (
            vec!["merge", s, "cut.mcap", "-o", "cut.mcap"],
            vec!["refusing to overwrite", "cut.mcap"],
        ),
    ];
    for (args, wanted) in cases {
        let err = h.run_failing(h.flexrec().args(&args));
        for w in &wanted {
            assert!(err.contains(w), "{args:?}: `{w}` not in: {err}");
        }
        assert!(!err.contains("panicked"), "{args:?}: {err}");
        assert!(!h.path("x.mcap").exists(), "{args:?} left an output behind");
    }
    assert_eq!(
        std::fs::read(sample()).expect("sample"),
        bytes,
        "the input is untouched"
    );
}

#[test]
fn replay_takes_the_same_topics_and_window_as_filter() {
    let h = Harness::new("replay_topics_and_window");
    let select = [
        "--topics",
        "^/robot/",
        "--start",
        "10:00:00:15",
        "--end",
        "1.5",
    ];
    h.run(
        h.flexrec()
            .arg("filter")
            .arg(sample())
            .args(["-o", "f.mcap"])
            .args(select),
    );
    let filtered = read(&h.path("f.mcap"));
    assert_eq!(
        filtered.messages.len(),
        4 * 120,
        "4 robot topics, 1 s at 120 Hz"
    );
    // The rerun replay and the plugin pass see the selected messages only.
    let out = h.run(
        h.flexrec()
            .arg("replay")
            .arg(sample())
            .args(["--rrd", "r.rrd", "--plugin", "stiffness", "--out", "p.mcap"])
            .args(select),
    );
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        text.contains(&format!("messages:    {}", filtered.messages.len())),
        "{text}"
    );
    let passed = read(&h.path("p.mcap"));
    let copied: Vec<&Msg> = passed
        .messages
        .iter()
        .filter(|m| !m.0.starts_with("/plugins/"))
        .collect();
    assert_eq!(copied, filtered.messages.iter().collect::<Vec<_>>());
    assert!(h.path("r.rrd").metadata().expect("rrd").len() > 0);
}
