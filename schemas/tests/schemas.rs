//! The file format: golden CDR bytes, ROS 2 schema text, and MCAP writing and reading.

use flexrec_schemas::builtin_interfaces::Time;
use flexrec_schemas::geometry_msgs::{
    Point, PointStamped, Quaternion, Transform, TransformStamped, Vector3,
};
use flexrec_schemas::mcap_io::{
    Attachment, Compression, FileEvent, McapReader, McapWriter, Qos, ReadFilter, WriterOptions,
};
use flexrec_schemas::std_msgs::Header;
use flexrec_schemas::summary::FileSummary;
use flexrec_schemas::tf2_msgs::TFMessage;
use flexrec_schemas::{Error, RosMessage, cdr, registry};
use std::collections::BTreeMap;
use std::path::Path;

fn f64s(values: &[f64]) -> Vec<u8> {
    values.iter().flat_map(|v| v.to_le_bytes()).collect()
}

#[test]
fn golden_time() {
    let bytes = cdr::encode(&Time { sec: 1, nanosec: 2 }).unwrap();
    assert_eq!(bytes, [0, 1, 0, 0, 1, 0, 0, 0, 2, 0, 0, 0]);
}

#[test]
fn golden_point_stamped_pads_doubles_to_eight_bytes_after_the_header() {
    let msg = PointStamped {
        header: Header {
            stamp: Time { sec: 1, nanosec: 2 },
            frame_id: "w".into(),
        },
        point: Point {
            x: 1.0,
            y: 2.0,
            z: 3.0,
        },
    };
    let mut expected = vec![
        0, 1, 0, 0, 1, 0, 0, 0, 2, 0, 0, 0, 2, 0, 0, 0, b'w', 0, 0, 0,
    ];
    expected.extend(f64s(&[1.0, 2.0, 3.0]));
    assert_eq!(cdr::encode(&msg).unwrap(), expected);
}

#[test]
fn golden_tf_message_sequence_of_structs() {
    let msg = TFMessage {
        transforms: vec![TransformStamped {
            header: Header {
                stamp: Time { sec: 5, nanosec: 6 },
                frame_id: "a".into(),
            },
            child_frame_id: "b".into(),
            transform: Transform {
                translation: Vector3 {
                    x: 1.0,
                    y: 2.0,
                    z: 3.0,
                },
                rotation: Quaternion {
                    x: 0.0,
                    y: 0.0,
                    z: 0.0,
                    w: 1.0,
                },
            },
        }],
    };
    let mut expected = vec![0, 1, 0, 0];
    expected.extend([1, 0, 0, 0, 5, 0, 0, 0, 6, 0, 0, 0, 2, 0, 0, 0, b'a', 0]);
    expected.extend([0, 0, 2, 0, 0, 0, b'b', 0, 0, 0, 0, 0, 0, 0]);
    expected.extend(f64s(&[1.0, 2.0, 3.0, 0.0, 0.0, 0.0, 1.0]));
    let bytes = cdr::encode(&msg).unwrap();
    assert_eq!(bytes.len(), 4 + 88);
    assert_eq!(bytes, expected);
    assert_eq!(cdr::decode::<TFMessage>(&bytes).unwrap(), msg);
}

#[test]
fn big_endian_payloads_decode_too() {
    let be = [0u8, 0, 0, 0, 0, 0, 0, 1, 0, 0, 0, 2];
    assert_eq!(
        cdr::decode::<Time>(&be).unwrap(),
        Time { sec: 1, nanosec: 2 }
    );
}

#[test]
fn bad_payloads_get_clear_errors() {
    assert!(matches!(
        cdr::decode::<Time>(&[0, 1]),
        Err(Error::CdrTooShort { len: 2 })
    ));
    assert!(matches!(
        cdr::decode::<Time>(&[0, 2, 0, 0, 1, 0, 0, 0, 2, 0, 0, 0]),
        Err(Error::CdrEncapsulation { kind: 2 })
    ));
    let err = cdr::decode::<PointStamped>(&[0, 1, 0, 0, 1, 0, 0, 0]).unwrap_err();
    assert!(
        err.to_string().contains("geometry_msgs/msg/PointStamped"),
        "{err}"
    );
}

#[test]
fn schema_text_lists_every_dependency_after_a_rule() {
    let text = registry::schema_text("sensor_msgs/msg/CameraInfo").unwrap();
    let rule = "=".repeat(80);
    let blocks: Vec<&str> = text.split(&format!("{rule}\n")).collect();
    assert!(blocks[0].starts_with("std_msgs/Header header\n"));
    let deps: Vec<&str> = blocks[1..]
        .iter()
        .map(|b| b.lines().next().unwrap())
        .collect();
    assert_eq!(
        deps,
        [
            "MSG: std_msgs/Header",
            "MSG: builtin_interfaces/Time",
            "MSG: sensor_msgs/RegionOfInterest"
        ]
    );
    assert!(!text.contains(&"=".repeat(81)));
    // Constants are not dependencies; transitive ones are listed once.
    let cloud = registry::schema_text("sensor_msgs/msg/PointCloud2").unwrap();
    assert_eq!(cloud.matches("MSG: builtin_interfaces/Time").count(), 1);
    assert!(cloud.contains("MSG: sensor_msgs/PointField\nuint8 INT8    = 1"));
    let status =
        registry::schema_text(flexrec_schemas::flexrec_msgs::StreamStatus::TYPE_NAME).unwrap();
    assert!(status.contains("MSG: flexrec_msgs/StreamCounters"));
    assert!(matches!(
        registry::schema_text("nope_msgs/msg/X"),
        Err(Error::UnknownType(_))
    ));
}

fn write_test_file(path: &Path, options: WriterOptions) -> u64 {
    let mut w = McapWriter::create(path, options).unwrap();
    let points = w
        .add_topic::<PointStamped>("/points", Qos::Reliable)
        .unwrap();
    let tf = w
        .add_topic::<TFMessage>("/tf_static", Qos::Latched)
        .unwrap();
    assert_eq!(
        w.add_topic::<PointStamped>("/points", Qos::Reliable)
            .unwrap()
            .channel_id(),
        points.channel_id()
    );
    assert!(w.add_topic::<TFMessage>("/points", Qos::Reliable).is_err());
    w.write(&tf, 1_000, 1_000, &TFMessage::default()).unwrap();
    let mut values = BTreeMap::new();
    values.insert("object".to_string(), "sponge".to_string());
    w.add_metadata("flexrec.session", &values).unwrap();
    w.attach(&Attachment {
        name: "calibration.json".into(),
        media_type: "application/json".into(),
        log_time_ns: 1,
        create_time_ns: 2,
        data: b"{}".to_vec(),
    })
    .unwrap();
    for i in 0..1_000u64 {
        // Sequence 500 is missing: a gap of one.
        let seq = if i < 500 { i } else { i + 1 } as u32;
        let msg = PointStamped {
            header: Header::new(i as i64, "world"),
            point: Point {
                x: i as f64,
                y: 0.5,
                z: -1.0,
            },
        };
        w.write_with_sequence(&points, seq, 1_000_000_000 + i * 10_000_000, 42 + i, &msg)
            .unwrap();
    }
    w.finish().unwrap();
    1_001
}

#[test]
fn writer_and_reader_mirror_each_other() {
    for compression in [Compression::Zstd, Compression::Lz4, Compression::None] {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("t.mcap");
        write_test_file(
            &path,
            WriterOptions::new()
                .compression(compression)
                .chunk_size(4096),
        );
        let reader = McapReader::open(&path).unwrap();
        let typed: Vec<_> = reader
            .typed::<PointStamped>("/points")
            .unwrap()
            .collect::<Result<_, _>>()
            .unwrap();
        assert_eq!(typed.len(), 1_000);
        let (raw, msg) = &typed[700];
        assert_eq!(msg.point.x, 700.0);
        assert_eq!(raw.sequence, 701);
        assert_eq!(raw.log_time_ns, 1_000_000_000 + 700 * 10_000_000);
        assert_eq!(raw.publish_time_ns, 742);
        assert_eq!(raw.channel.type_name(), "geometry_msgs/msg/PointStamped");
        assert!(raw.channel.metadata["offered_qos_profiles"].contains("reliability: 1"));
        // Decoding as the wrong type names the topic.
        let err = raw.decode::<TFMessage>().unwrap_err();
        assert!(err.to_string().contains("/points"), "{err}");
        // Time range filter: [2 s, 3 s) holds messages 100..200.
        let window: Vec<_> = reader
            .messages(
                ReadFilter::new()
                    .topics(["/points"])
                    .start_ns(2_000_000_000)
                    .end_ns(3_000_000_000),
            )
            .unwrap()
            .collect::<Result<_, _>>()
            .unwrap();
        assert_eq!(window.len(), 100);
        assert_eq!(window[0].log_time_ns, 2_000_000_000);
    }
}

#[test]
fn images_read_back_share_their_chunk_and_decode_as_the_owned_types() {
    use flexrec_schemas::sensor_msgs::{CompressedImage, Image};
    for compression in [Compression::Zstd, Compression::Lz4, Compression::None] {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("images.mcap");
        let mut w = McapWriter::create(
            &path,
            WriterOptions::new()
                .compression(compression)
                .chunk_size(1 << 20),
        )
        .unwrap();
        let raw = w.add_topic::<Image>("/depth", Qos::Reliable).unwrap();
        let jpeg = w
            .add_topic::<CompressedImage>("/color", Qos::Reliable)
            .unwrap();
        for i in 0..20u32 {
            let image = Image {
                header: Header::new(i64::from(i), "cam_depth_optical"),
                height: 3,
                width: 5 + i,
                encoding: "16UC1".into(),
                is_bigendian: 0,
                step: 2 * (5 + i),
                data: (0..6 * (5 + i)).map(|b| (b * 7 + i) as u8).collect(),
            };
            w.write(&raw, u64::from(i) * 10, 0, &image).unwrap();
            let encoded = CompressedImage {
                header: Header::new(i64::from(i), "cam_color_optical"),
                format: "jpeg".into(),
                data: vec![i as u8; 1 + i as usize],
            };
            w.write(&jpeg, u64::from(i) * 10 + 1, 0, &encoded).unwrap();
        }
        w.finish().unwrap();

        let messages: Vec<_> = McapReader::open(&path)
            .unwrap()
            .messages(ReadFilter::new())
            .unwrap()
            .collect::<Result<_, _>>()
            .unwrap();
        assert_eq!(messages.len(), 40, "{compression:?}");
        for m in &messages {
            if m.channel.topic == "/depth" {
                let owned: Image = m.decode().unwrap();
                let shared = m.decode_image().unwrap();
                assert_eq!(
                    (
                        &shared.header,
                        shared.height,
                        shared.width,
                        &shared.encoding,
                        shared.is_bigendian,
                        shared.step,
                        &shared.data[..]
                    ),
                    (
                        &owned.header,
                        owned.height,
                        owned.width,
                        &owned.encoding,
                        owned.is_bigendian,
                        owned.step,
                        &owned.data[..]
                    ),
                    "{compression:?}"
                );
                // The pixels are a part of the payload, not a copy of it.
                let payload = m.data.as_ptr_range();
                assert!(payload.contains(&shared.data.as_ptr()), "{compression:?}");
                // The wrong type names the topic.
                let err = m.decode_compressed_image().unwrap_err();
                assert!(err.to_string().contains("/depth"), "{err}");
            } else {
                let owned: CompressedImage = m.decode().unwrap();
                let shared = m.decode_compressed_image().unwrap();
                assert_eq!(shared.header, owned.header);
                assert_eq!(shared.format, owned.format);
                assert_eq!(&shared.data[..], &owned.data[..]);
                assert!(m.data.as_ptr_range().contains(&shared.data.as_ptr()));
            }
        }
        // One chunk: every payload lies in the one buffer the chunk was read into, in file order.
        let starts: Vec<usize> = messages.iter().map(|m| m.data.as_ptr() as usize).collect();
        let span = starts[39] - starts[0];
        assert!(
            starts.windows(2).all(|w| w[0] < w[1]) && span < 8 << 10,
            "{compression:?}: payloads not in one chunk buffer: {starts:?}"
        );
    }
}

#[test]
fn summary_counts_rates_gaps_metadata_and_attachments() {
    let dir = tempfile::tempdir().unwrap();
    for with_summary in [true, false] {
        let path = dir.path().join(format!("s{with_summary}.mcap"));
        write_test_file(&path, WriterOptions::new().summary(with_summary));
        let s = FileSummary::read(&McapReader::open(&path).unwrap(), |_| {}).unwrap();
        assert_eq!(s.profile, "ros2");
        assert_eq!(s.message_count, 1_001);
        let points = s.topic("/points").unwrap();
        assert_eq!(points.message_count, 1_000);
        assert_eq!(points.sequence_gaps, 1);
        assert!((points.rate_hz - 100.0).abs() < 1e-9, "{}", points.rate_hz);
        assert_eq!(
            s.topic("/tf_static").unwrap().type_name,
            "tf2_msgs/msg/TFMessage"
        );
        assert_eq!(s.metadata["flexrec.session"]["object"], "sponge");
        assert_eq!(s.attachments[0].name, "calibration.json");
        assert!(s.finalized);
    }
}

#[test]
fn a_stream_with_pauses_reports_its_device_rate_and_its_mean_rate_apart() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("pauses.mcap");
    let mut w = McapWriter::create(&path, WriterOptions::new()).unwrap();
    let points = w
        .add_topic::<PointStamped>("/robot/points", Qos::Reliable)
        .unwrap();
    // Two sequences of 2 s at 120 Hz, 1 s apart (as between the sequences of a session).
    let period_ns = 1_000_000_000 / 120;
    let mut t = 5_000_000_000u64;
    for k in 0..480u64 {
        if k == 240 {
            t += 1_000_000_000;
        }
        w.write(&points, t, t, &PointStamped::default()).unwrap();
        t += period_ns;
    }
    w.finish().unwrap();
    let s = FileSummary::read(&McapReader::open(&path).unwrap(), |_| {}).unwrap();
    let p = s.topic("/robot/points").unwrap();
    assert!(
        (p.rate_hz - 120.0).abs() < 0.01,
        "device rate {}",
        p.rate_hz
    );
    let span_s = (479 * period_ns + 1_000_000_000) as f64 * 1e-9;
    assert!(
        (p.mean_rate_hz - 479.0 / span_s).abs() < 0.01,
        "mean {}",
        p.mean_rate_hz
    );
    assert!(p.mean_rate_hz < 100.0, "{}", p.mean_rate_hz);
}

#[test]
fn truncated_file_says_where_it_breaks_and_recovers() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("full.mcap");
    write_test_file(&path, WriterOptions::new().chunk_size(8192));
    let bytes = std::fs::read(&path).unwrap();
    let cut = dir.path().join("cut.mcap");
    std::fs::write(&cut, &bytes[..bytes.len() * 2 / 3]).unwrap();

    let err = FileSummary::read(&McapReader::open(&cut).unwrap(), |_| {}).unwrap_err();
    let text = err.to_string();
    assert!(text.contains("cut.mcap"), "{text}");
    assert!(text.contains("truncated"), "{text}");
    assert!(text.contains("flexrec recover"), "{text}");
    let Error::Corrupt {
        messages, offset, ..
    } = err
    else {
        panic!("{err:?}")
    };
    assert!(messages > 300 && messages < 1_001, "{messages}");
    assert!(offset > 0 && offset <= bytes.len() as u64);

    let fixed = dir.path().join("fixed.mcap");
    let report = flexrec_schemas::mcap_io::recover(&cut, &fixed, WriterOptions::new()).unwrap();
    assert_eq!(report.messages, messages);
    assert!(report.stopped.unwrap().contains("truncated"));
    let s = FileSummary::read(&McapReader::open(&fixed).unwrap(), |_| {}).unwrap();
    assert!(s.finalized);
    assert_eq!(s.message_count, messages);
    assert_eq!(s.metadata["flexrec.session"]["object"], "sponge");
}

#[test]
fn recover_copies_foreign_types_and_encodings_as_they_are() {
    // A truncated file from another tool: a JSON channel without a schema, a protobuf-schema
    // channel, and a ROS 2 type flexrec does not know.
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("foreign.mcap");
    {
        let mut w = mcap::WriteOptions::new()
            .chunk_size(Some(4096))
            .create(std::io::BufWriter::new(
                std::fs::File::create(&path).unwrap(),
            ))
            .unwrap();
        let json = w
            .add_channel(0, "/notes", "json", &BTreeMap::new())
            .unwrap();
        let proto_schema = w
            .add_schema("demo.Pose", "protobuf", b"\x0a\x04demo")
            .unwrap();
        let proto = w
            .add_channel(proto_schema, "/pose_pb", "protobuf", &BTreeMap::new())
            .unwrap();
        let ros_schema = w
            .add_schema("lab_msgs/msg/Gripper", "ros2msg", b"float64 width\n")
            .unwrap();
        let ros = w
            .add_channel(ros_schema, "/gripper", "cdr", &BTreeMap::new())
            .unwrap();
        for i in 0..400u64 {
            for (channel, data) in [
                (json, format!("{{\"i\":{i}}}").into_bytes()),
                (proto, vec![8, i as u8]),
                (
                    ros,
                    [0u8, 1, 0, 0]
                        .into_iter()
                        .chain((i as f64).to_le_bytes())
                        .collect(),
                ),
            ] {
                let header = mcap::records::MessageHeader {
                    channel_id: channel,
                    sequence: i as u32,
                    log_time: 1_000 + i * 1_000_000,
                    publish_time: 1_000 + i * 1_000_000,
                };
                w.write_to_known_channel(&header, &data).unwrap();
            }
        }
        w.finish().unwrap();
    }
    let bytes = std::fs::read(&path).unwrap();
    let cut = dir.path().join("cut.mcap");
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
    let fixed = dir.path().join("fixed.mcap");
    let report = flexrec_schemas::mcap_io::recover(&cut, &fixed, WriterOptions::new()).unwrap();
    assert!(report.messages > 300, "{report:?}");
    // Every channel keeps its encoding and schema, every message its bytes.
    let original: Vec<_> = McapReader::open(&path)
        .unwrap()
        .messages(ReadFilter::new())
        .unwrap()
        .map(|m| m.unwrap())
        .collect();
    let recovered: Vec<_> = McapReader::open(&fixed)
        .unwrap()
        .messages(ReadFilter::new())
        .unwrap()
        .map(|m| m.unwrap())
        .collect();
    assert_eq!(recovered.len() as u64, report.messages);
    for (a, b) in original.iter().zip(&recovered) {
        assert_eq!(
            (
                &a.channel.topic,
                &a.channel.message_encoding,
                a.channel.type_name()
            ),
            (
                &b.channel.topic,
                &b.channel.message_encoding,
                b.channel.type_name()
            )
        );
        assert_eq!(
            a.channel.schema.as_ref().map(|s| (&s.encoding, &s.data)),
            b.channel.schema.as_ref().map(|s| (&s.encoding, &s.data))
        );
        assert_eq!(
            (a.sequence, a.log_time_ns, &a.data),
            (b.sequence, b.log_time_ns, &b.data)
        );
    }
}

#[test]
fn garbage_is_rejected_with_the_file_name() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("junk.mcap");
    std::fs::write(&path, b"this is not an mcap file at all").unwrap();
    let err = McapReader::open(&path).unwrap_err().to_string();
    assert!(
        err.contains("junk.mcap") && err.contains("not an MCAP file"),
        "{err}"
    );
    let missing = McapReader::open(dir.path().join("missing.mcap"))
        .unwrap_err()
        .to_string();
    assert!(missing.contains("missing.mcap"), "{missing}");

    // Valid start, corrupted chunk in the middle.
    let good = dir.path().join("good.mcap");
    write_test_file(&good, WriterOptions::new().chunk_size(8192));
    let mut bytes = std::fs::read(&good).unwrap();
    // Flip bytes across the data section: chunk contents, their CRCs or record lengths.
    let len = bytes.len();
    for b in bytes[len / 4..len / 2].iter_mut().step_by(97) {
        *b ^= 0xA5;
    }
    let bad = dir.path().join("flipped.mcap");
    std::fs::write(&bad, &bytes).unwrap();
    let reader = McapReader::open(&bad).unwrap();
    let mut events = reader.events().unwrap();
    let mut failed = None;
    for e in &mut events {
        if let Err(e) = e {
            failed = Some(e);
            break;
        }
    }
    let err = failed
        .expect("a flipped chunk must not read cleanly")
        .to_string();
    assert!(
        err.contains("flipped.mcap") && err.contains("at byte"),
        "{err}"
    );
}

#[test]
fn events_come_in_file_order() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("o.mcap");
    write_test_file(&path, WriterOptions::new());
    let reader = McapReader::open(&path).unwrap();
    let kinds: Vec<&str> = reader
        .events()
        .unwrap()
        .map(|e| match e.unwrap() {
            FileEvent::Header { .. } => "header",
            FileEvent::Channel(_) => "channel",
            FileEvent::Message(_) => "message",
            FileEvent::Metadata { .. } => "metadata",
            FileEvent::Attachment(_) => "attachment",
            FileEvent::DataEnd => "end",
        })
        .collect();
    assert_eq!(kinds[0], "header");
    assert_eq!(kinds.iter().filter(|k| **k == "message").count(), 1_001);
    assert_eq!(*kinds.last().unwrap(), "end");
}

/// The fuzz corpora (`fuzz/corpus/`) run through the fuzz targets' entry functions: every input
/// the fuzzer kept (and every crash it found, kept as an input) still returns without a panic.
#[test]
fn fuzz_corpora_of_the_file_readers_run_without_a_panic() {
    use flexrec_schemas::fuzz;
    for (target, entry) in [
        ("mcap_summary", fuzz::mcap_summary as fn(&[u8])),
        ("mcap_recover", fuzz::mcap_recover),
        ("mcap_doctor", fuzz::mcap_doctor),
        ("cdr", fuzz::cdr),
    ] {
        assert!(fuzz::replay_corpus(target, entry) > 0);
    }
}

/// Builders of hand-made MCAP records for the fuzzer's regressions.
mod craft {
    pub const MAGIC: &[u8; 8] = b"\x89MCAP0\r\n";

    pub fn record(op: u8, body: &[u8]) -> Vec<u8> {
        let mut r = vec![op];
        r.extend_from_slice(&(body.len() as u64).to_le_bytes());
        r.extend_from_slice(body);
        r
    }

    pub fn string(s: &str) -> Vec<u8> {
        let mut b = (s.len() as u32).to_le_bytes().to_vec();
        b.extend_from_slice(s.as_bytes());
        b
    }

    pub fn header() -> Vec<u8> {
        record(0x01, &[string("ros2"), string("craft")].concat())
    }

    pub fn schema_and_channel() -> Vec<u8> {
        let mut s = 1u16.to_le_bytes().to_vec();
        s.extend(string("geometry_msgs/msg/Point"));
        s.extend(string("ros2msg"));
        s.extend(string("float64 x\nfloat64 y\nfloat64 z\n"));
        let mut c = 1u16.to_le_bytes().to_vec();
        c.extend(1u16.to_le_bytes());
        c.extend(string("/p"));
        c.extend(string("cdr"));
        c.extend(0u32.to_le_bytes());
        [record(0x03, &s), record(0x04, &c)].concat()
    }

    pub fn message(seq: u32, t: u64) -> Vec<u8> {
        let mut m = 1u16.to_le_bytes().to_vec();
        m.extend(seq.to_le_bytes());
        m.extend(t.to_le_bytes());
        m.extend(t.to_le_bytes());
        m.extend([0, 1, 0, 0]);
        m.extend([0u8; 24]);
        record(0x05, &m)
    }

    /// An uncompressed chunk holding `records` as they are (no CRC).
    pub fn chunk(records: &[u8]) -> Vec<u8> {
        let mut c = 0u64.to_le_bytes().to_vec();
        c.extend(u64::MAX.to_le_bytes());
        c.extend((records.len() as u64).to_le_bytes());
        c.extend(0u32.to_le_bytes());
        c.extend(string(""));
        c.extend((records.len() as u64).to_le_bytes());
        c.extend_from_slice(records);
        record(0x06, &c)
    }
}

/// Fuzzer regression (mcap_summary, mcap_doctor, align_input: out of memory): a string field
/// whose length prefix claims 4 GiB made the `mcap` crate reserve 4 GiB before finding the
/// record too short. Every reader now refuses it by the record's size, naming the string.
#[test]
fn a_string_length_past_its_record_is_an_error_without_reserving_it() {
    use flexrec_schemas::mcap_io::{check_record_strings, parse_record};
    // A metadata record: name claiming 0xFFFFFFF0 bytes.
    let mut body = 0xFFFF_FFF0u32.to_le_bytes().to_vec();
    body.extend_from_slice(b"flexrec.session");
    body.extend(0u32.to_le_bytes());
    let err = parse_record(0x0C, &body).expect_err("refused");
    assert!(err.contains("claims 4294967280 bytes"), "{err}");
    assert!(check_record_strings(0x0C, &body).is_err());
    // In a channel's metadata map, in a schema's name, in a chunk's compression.
    let mut channel = vec![1, 0, 1, 0];
    channel.extend(craft::string("/p"));
    channel.extend(craft::string("cdr"));
    channel.extend(16u32.to_le_bytes());
    channel.extend(0x7FFF_FFFFu32.to_le_bytes());
    channel.extend([0u8; 12]);
    assert!(parse_record(0x04, &channel).unwrap_err().contains("claims"));
    assert!(
        parse_record(0x03, &[1, 0, 255, 255, 255, 255])
            .unwrap_err()
            .contains("claims")
    );
    let mut chunk = vec![0u8; 28];
    chunk.extend(u32::MAX.to_le_bytes());
    assert!(parse_record(0x06, &chunk).unwrap_err().contains("claims"));
    // Good records still parse; a record cut inside its fixed fields is the parser's error.
    assert!(parse_record(0x01, &[craft::string("ros2"), craft::string("x")].concat()).is_ok());
    assert!(
        !parse_record(0x0D, &[0u8; 3])
            .unwrap_err()
            .contains("claims")
    );

    // The file readers name it.
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("claims.mcap");
    let bytes = [
        &craft::MAGIC[..],
        &craft::header(),
        &craft::record(0x0C, &body),
    ]
    .concat();
    std::fs::write(&path, &bytes).unwrap();
    let err = FileSummary::read(&McapReader::open(&path).unwrap(), |_| {})
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("claims.mcap") && err.contains("claims 4294967280"),
        "{err}"
    );
    let report = flexrec_schemas::doctor::doctor(&path).unwrap();
    let at = (8 + craft::header().len()) as u64;
    assert!(
        report
            .problems
            .iter()
            .any(|p| p.offset == at && p.what.contains("claims")),
        "{:?}",
        report.problems
    );
    let out = dir.path().join("recovered.mcap");
    let r = flexrec_schemas::mcap_io::recover(&path, &out, WriterOptions::new()).unwrap();
    assert!(r.stopped.unwrap().contains("claims"));
}

/// Fuzzer regression (mcap_summary: `attempt to subtract with overflow` in the `mcap` crate's
/// linear reader): a record inside an uncompressed chunk whose length runs past the chunk. The
/// reader opens chunks itself now and says so, at the chunk.
#[test]
fn a_record_running_past_its_chunk_is_an_error_naming_the_chunk() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("overrun.mcap");
    let mut inner = craft::message(0, 10);
    // The message claims 40 bytes more than the chunk holds.
    let n = u64::from_le_bytes(inner[1..9].try_into().unwrap()) + 40;
    inner[1..9].copy_from_slice(&n.to_le_bytes());
    let bytes = [
        &craft::MAGIC[..],
        &craft::header(),
        &craft::schema_and_channel(),
        &craft::chunk(&craft::message(0, 5)),
        &craft::chunk(&inner),
        &craft::message(1, 20),
        &craft::message(2, 30),
    ]
    .concat();
    std::fs::write(&path, &bytes).unwrap();
    let reader = McapReader::open(&path).unwrap();
    let mut messages = 0;
    let mut error = None;
    for e in reader.events().unwrap() {
        match e {
            Ok(FileEvent::Message(m)) => {
                assert_eq!(m.log_time_ns, 5, "nothing after the damage is read");
                messages += 1;
            }
            Ok(_) => {}
            Err(e) => error = Some(e.to_string()),
        }
    }
    assert_eq!(messages, 1);
    let error = error.expect("an error");
    assert!(
        error.contains("overrun.mcap") && error.contains("runs past the end of its chunk"),
        "{error}"
    );
    // A good uncompressed chunk, then messages outside chunks: all read.
    let good = dir.path().join("good.mcap");
    std::fs::write(
        &good,
        [
            &craft::MAGIC[..],
            &craft::header(),
            &craft::schema_and_channel(),
            &craft::chunk(&[craft::message(0, 5), craft::message(1, 6)].concat()),
            &craft::message(2, 30),
        ]
        .concat(),
    )
    .unwrap();
    // (No footer: the file is unfinished, which the reader says after the last message.)
    let n = McapReader::open(&good)
        .unwrap()
        .messages(ReadFilter::new())
        .unwrap()
        .map_while(|m| m.ok().map(|m| m.sequence))
        .collect::<Vec<_>>();
    assert_eq!(n, vec![0, 1, 2]);
}

/// Fuzzer regression (mcap_summary: 1.2 GB resident for a 90 KB input): a record claiming up to
/// 1 GiB in a small file made the reader allocate its buffer for it. Reads are bounded by what
/// the file holds, and the record is reported as truncated.
#[test]
fn a_record_longer_than_its_file_is_truncated_without_buffering_its_length() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("long.mcap");
    let mut claim = craft::record(0x0C, &[0u8; 16]);
    claim[1..9].copy_from_slice(&((1u64 << 30) - 1).to_le_bytes());
    std::fs::write(
        &path,
        [&craft::MAGIC[..], &craft::header(), &claim].concat(),
    )
    .unwrap();
    let err = FileSummary::read(&McapReader::open(&path).unwrap(), |_| {})
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("long.mcap") && err.contains("truncated"),
        "{err}"
    );
}

/// Fuzzer regression (mcap_summary: out of memory): a summary record that runs into the footer
/// was left to the `mcap` crate's summary reader unchecked, and a string in it claiming 4 GiB
/// was reserved before the record ran out. The check now covers every record up to the end of
/// the file.
#[test]
fn a_summary_record_running_into_the_footer_has_its_strings_checked() {
    let mut file = [
        &craft::MAGIC[..],
        &craft::header(),
        &craft::record(0x0F, &[0; 4]),
    ]
    .concat();
    let summary_start = file.len() as u64;
    // A channel whose topic claims 0xFFFF_FFF0 bytes; its record's length reaches one byte into
    // the footer that follows.
    let mut channel = vec![1, 0, 1, 0];
    channel.extend(0xFFFF_FFF0u32.to_le_bytes());
    channel.extend(b"/p");
    let body_len = channel.len() as u64 + 1;
    file.push(0x04);
    file.extend(body_len.to_le_bytes());
    file.extend(&channel);
    let mut footer = vec![0x02];
    footer.extend(20u64.to_le_bytes());
    footer.extend(summary_start.to_le_bytes());
    footer.extend(0u64.to_le_bytes());
    footer.extend(0u32.to_le_bytes());
    file.extend(&footer);
    file.extend(craft::MAGIC);
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("into-footer.mcap");
    std::fs::write(&path, &file).unwrap();
    let err = flexrec_schemas::tools::overview(&path)
        .expect_err("refused")
        .to_string();
    assert!(
        err.contains("into-footer.mcap") && err.contains("claims 4294967280 bytes"),
        "{err}"
    );
    // The fuzzer's own input, kept in the corpus.
    let found =
        flexrec_schemas::fuzz::corpus_dir("mcap_summary").join("oom-summary-record-into-footer");
    let err = flexrec_schemas::tools::overview(&found)
        .expect_err("refused")
        .to_string();
    assert!(err.contains("claims"), "{err}");
}

/// A tmpfs of `size` mounted at `dir` for the test's life (CI runs as root).
struct Tmpfs(std::path::PathBuf);

impl Tmpfs {
    fn mount(dir: std::path::PathBuf, size: &str) -> Self {
        std::fs::create_dir_all(&dir).unwrap();
        let status = std::process::Command::new("mount")
            .args(["-t", "tmpfs", "-o"])
            .arg(format!("size={size}"))
            .arg("tmpfs")
            .arg(&dir)
            .status()
            .expect("running mount");
        assert!(status.success(), "mounting a tmpfs needs root");
        Self(dir)
    }
}

impl Drop for Tmpfs {
    fn drop(&mut self) {
        let _ = std::process::Command::new("umount").arg(&self.0).status();
    }
}

/// Bytes that no compression shrinks, from a counter-based generator.
fn noise(seed: u64, n: usize) -> Vec<u8> {
    let mut x = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    (0..n)
        .map(|_| {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            x as u8
        })
        .collect()
}

#[test]
fn a_disk_filling_keeps_every_chunk_intact_and_the_metadata_written_last() {
    use flexrec_schemas::mcap_chunked::{ChunkedOptions, ChunkedWriter};
    use flexrec_schemas::sensor_msgs::CompressedImage;
    let dir = tempfile::tempdir().unwrap();
    // Chunk sizes against message sizes: chunks that stay in the writer's buffer, chunks larger
    // than it, and a last record (the metadata) that may or may not fit in what is left.
    for (case, (chunk_kib, message_bytes, compression)) in [
        (64, 3_000, Compression::None),
        (256, 9_000, Compression::Lz4),
        (1024, 40_000, Compression::None),
        (2048, 150_000, Compression::Zstd),
        (16, 700, Compression::None),
    ]
    .into_iter()
    .enumerate()
    {
        let disk = Tmpfs::mount(dir.path().join(format!("disk{case}")), "3m");
        let path = disk.0.join("full.mcap");
        let mut w =
            ChunkedWriter::create(&path, ChunkedOptions::new().chunk_size(chunk_kib * 1024))
                .unwrap();
        let a = w
            .add_topic::<CompressedImage>("/a", Qos::BestEffort, compression)
            .unwrap();
        let b = w
            .add_topic::<CompressedImage>("/b", Qos::Reliable, Compression::Lz4)
            .unwrap();
        let mut first = BTreeMap::new();
        first.insert("object".to_string(), "sponge".to_string());
        w.add_metadata("flexrec.session", &first).unwrap();
        let mut written = 0u64;
        let mut i = 0i64;
        while w.disk_full().is_none() {
            assert!(i < 100_000, "case {case}: the disk never filled");
            for (channel, n) in [(a, message_bytes), (b, message_bytes / 3 + 17)] {
                let msg = CompressedImage {
                    header: Header::new(i, "cam"),
                    format: "jpeg".into(),
                    data: noise(
                        (i as u64) << 1 | channel as u64,
                        n + (i as usize * 37) % 500,
                    ),
                };
                w.write(channel, 1_000 + i as u64, i as u64, &msg).unwrap();
                written += 1;
            }
            if i % 10 == 9 {
                w.flush().unwrap();
            }
            i += 1;
        }
        // A writer finding the disk full writes its final counts (a few KiB) and finishes.
        let last: BTreeMap<String, String> = (0..200)
            .map(|k| (format!("stream.{k:03}"), "x".repeat(40)))
            .collect();
        w.settle(std::time::Duration::from_secs(10)).unwrap();
        let counted = w.disk_full().unwrap();
        w.add_metadata("flexrec.stream_status", &last).unwrap();
        let report = w.finish().unwrap();
        let full = report.disk_full.expect("the report says the disk filled");
        // The first cut made room for the end: what the writer counted before its final
        // metadata is what the file holds.
        assert_eq!(
            (counted.kept_messages, &counted.lost_messages),
            (full.kept_messages, &full.lost_messages),
            "case {case}"
        );
        assert_eq!(report.file_bytes, std::fs::metadata(&path).unwrap().len());
        assert!(full.kept_messages > 0 && full.lost_total() > 0, "{full:?}");
        assert_eq!(full.kept_messages + full.lost_total(), written, "{full:?}");
        // Every chunk kept reads back with its CRC, through this crate and through the `mcap`
        // crate, and both metadata records are there.
        let d = flexrec_schemas::doctor::doctor(&path).unwrap();
        assert!(d.is_clean() && d.finalized, "case {case}: {d:?}");
        assert_eq!(d.messages, full.kept_messages, "case {case}");
        let reader = McapReader::open(&path).unwrap();
        let read: Vec<_> = reader
            .messages(ReadFilter::new())
            .unwrap()
            .collect::<Result<_, _>>()
            .unwrap();
        assert_eq!(read.len() as u64, full.kept_messages);
        let s = FileSummary::read(&reader, |_| {}).unwrap();
        assert_eq!(s.metadata["flexrec.session"], first, "case {case}");
        assert_eq!(s.metadata["flexrec.stream_status"], last, "case {case}");
        let bytes = std::fs::read(&path).unwrap();
        let stream = mcap::MessageStream::new_with_options(
            &bytes,
            mcap::read::Options::ValidateChunkCrcs.into(),
        )
        .unwrap();
        assert_eq!(stream.count() as u64, full.kept_messages, "case {case}");
    }
}
