//! Reliability: `doctor` on damaged files, `recover` and `doctor` agreeing, a full disk, and
//! sessions killed anywhere (the crash harness), checked with the outside readers.

use super::{sample, sample_message_count};
use flexrec_integration::{Harness, Lines, repo_file, session_lock, wait_until};
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;

/// A record: (offset, opcode, body length).
type Rec = (usize, u8, usize);

/// The top-level records of an MCAP file's data section: (offset, opcode, body length), up to
/// and including the data-end record; then the summary's.
fn records(bytes: &[u8]) -> (Vec<Rec>, Vec<Rec>) {
    let (mut data, mut summary) = (Vec::new(), Vec::new());
    let footer = bytes.len() - 8 - 29;
    let mut p = 8;
    let mut in_summary = false;
    while p + 9 <= footer {
        let op = bytes[p];
        let n = u64::from_le_bytes(bytes[p + 1..p + 9].try_into().unwrap()) as usize;
        if in_summary {
            summary.push((p, op, n));
        } else {
            data.push((p, op, n));
        }
        in_summary |= op == 0x0F;
        p += 9 + n;
    }
    (data, summary)
}

pub(super) fn doctor_json(h: &Harness, file: &Path) -> (i32, serde_json::Value) {
    let out = h.output(h.flexrec().args(["doctor", "--json"]).arg(file));
    let code = out.status.code().unwrap_or(-1);
    let json = serde_json::from_slice(&out.stdout).unwrap_or(serde_json::Value::Null);
    (code, json)
}

fn problems(v: &serde_json::Value) -> Vec<(u64, String)> {
    v["problems"]
        .as_array()
        .map(|a| {
            a.iter()
                .map(|p| {
                    (
                        p["offset"].as_u64().unwrap_or(u64::MAX),
                        p["what"].as_str().unwrap_or("").to_string(),
                    )
                })
                .collect()
        })
        .unwrap_or_default()
}

#[test]
fn doctor_passes_the_sample_and_names_each_damage_with_its_offset() {
    let h = Harness::new("doctor_passes_the_sample_and_names_each_damage_with_its_offset");
    let bytes = std::fs::read(sample()).unwrap();
    let (code, v) = doctor_json(&h, &sample());
    assert_eq!(code, 0, "{}", h.report());
    assert_eq!(v["clean"], true);
    assert_eq!(v["messages"], sample_message_count());
    assert_eq!(v["finalized"], true);

    let (data, summary) = records(&bytes);
    // A flipped byte inside the first chunk: its CRC (or its decompression) fails, at its offset.
    let (chunk_at, _, chunk_len) = *data.iter().find(|r| r.1 == 0x06).expect("a chunk");
    let mut damaged = bytes.clone();
    damaged[chunk_at + 9 + chunk_len - 100] ^= 0x5A;
    let file = h.path("flipped.mcap");
    std::fs::write(&file, &damaged).unwrap();
    let (code, v) = doctor_json(&h, &file);
    assert_eq!(code, 1, "{}", h.report());
    let found = problems(&v);
    assert!(
        found
            .iter()
            .any(|(o, w)| *o == chunk_at as u64 && w.contains("chunk")),
        "no chunk problem at byte {chunk_at}: {found:?}"
    );
    assert!(
        found.iter().any(|(_, w)| w.contains("data section CRC")),
        "the data CRC must catch it too: {found:?}"
    );

    // The statistics record counting one message too many: the summary disagrees with the data.
    let (stats_at, _, _) = *summary.iter().find(|r| r.1 == 0x0B).expect("statistics");
    let mut damaged = bytes.clone();
    let count = u64::from_le_bytes(damaged[stats_at + 9..stats_at + 17].try_into().unwrap());
    assert_eq!(
        count,
        sample_message_count(),
        "the statistics' message count"
    );
    damaged[stats_at + 9..stats_at + 17].copy_from_slice(&(count + 1).to_le_bytes());
    let file = h.path("stats.mcap");
    std::fs::write(&file, &damaged).unwrap();
    let (code, v) = doctor_json(&h, &file);
    assert_eq!(code, 1, "{}", h.report());
    let found = problems(&v);
    assert!(
        found
            .iter()
            .any(|(o, w)| *o == stats_at as u64 && w.contains(&format!("{} messages", count + 1))),
        "statistics mismatch not named at byte {stats_at}: {found:?}"
    );
    assert!(
        found.iter().any(|(_, w)| w.contains("summary CRC")),
        "{found:?}"
    );

    // A chunk index pointing one byte off.
    let (ci_at, _, _) = *summary.iter().find(|r| r.1 == 0x08).expect("chunk index");
    let mut damaged = bytes.clone();
    let field = ci_at + 9 + 16;
    let start = u64::from_le_bytes(damaged[field..field + 8].try_into().unwrap());
    damaged[field..field + 8].copy_from_slice(&(start + 1).to_le_bytes());
    let file = h.path("index.mcap");
    std::fs::write(&file, &damaged).unwrap();
    let (code, v) = doctor_json(&h, &file);
    assert_eq!(code, 1);
    assert!(
        problems(&v)
            .iter()
            .any(|(o, w)| *o == ci_at as u64 && w.contains("no chunk starts")),
        "{:?}",
        problems(&v)
    );

    // A record whose length runs past the end of the file.
    let (meta_at, _, _) = *data.iter().find(|r| r.1 == 0x0C).expect("metadata");
    let mut damaged = bytes.clone();
    damaged[meta_at + 1..meta_at + 9].copy_from_slice(&(u64::MAX / 2).to_le_bytes());
    let file = h.path("length.mcap");
    std::fs::write(&file, &damaged).unwrap();
    let (code, v) = doctor_json(&h, &file);
    assert_eq!(code, 1);
    assert!(
        problems(&v)
            .iter()
            .any(|(o, w)| *o == meta_at as u64 && w.contains("claims")),
        "{:?}",
        problems(&v)
    );

    // Not MCAP, or missing: unreadable, exit 2, naming the file.
    let junk = h.path("notes.txt");
    std::fs::write(&junk, "hello, not a recording").unwrap();
    for file in [junk, h.path("absent.mcap")] {
        let out = h.output(h.flexrec().arg("doctor").arg(&file));
        assert_eq!(out.status.code(), Some(2), "{}", h.report());
        let err = String::from_utf8_lossy(&out.stderr);
        let name = file.file_name().unwrap().to_string_lossy().to_string();
        assert!(err.contains(&name) && !err.contains("panicked"), "{err}");
    }
}

#[test]
fn a_truncated_file_is_unfinished_for_doctor_and_clean_once_recovered() {
    let h = Harness::new("a_truncated_file_is_unfinished_for_doctor_and_clean_once_recovered");
    let bytes = std::fs::read(sample()).unwrap();
    // Cut inside the header, inside chunks, at a record boundary, inside the summary.
    let (data, _) = records(&bytes);
    let boundary = data[data.len() / 2].0;
    for (i, cut) in [
        40,
        bytes.len() / 3,
        boundary,
        bytes.len() * 2 / 3,
        bytes.len() - 50,
    ]
    .into_iter()
    .enumerate()
    {
        let file = h.path(&format!("cut{i}.mcap"));
        std::fs::write(&file, &bytes[..cut]).unwrap();
        let (code, v) = doctor_json(&h, &file);
        assert_eq!(code, 1, "cut at {cut}: {}", h.report());
        assert!(!problems(&v).is_empty());
        let fixed = h.path(&format!("fixed{i}.mcap"));
        h.run(h.flexrec().arg("recover").arg(&file).arg("-o").arg(&fixed));
        let (code, v) = doctor_json(&h, &fixed);
        assert_eq!(code, 0, "recovered cut at {cut}: {v:#}\n{}", h.report());
        assert_eq!(v["finalized"], true);
    }
}

/// A session configuration `name` in the test's directory: `head`, then every camera (and its
/// depth) at `width` x `height`.
pub(super) fn camera_config(
    h: &Harness,
    name: &str,
    head: &str,
    width: u32,
    height: u32,
) -> PathBuf {
    let mut toml = String::from(head);
    for (camera, depth) in [
        ("kinect_0", true),
        ("kinect_1", true),
        ("d405_0", true),
        ("d405_1", true),
        ("mvs_0", false),
        ("mvs_1", false),
    ] {
        toml.push_str(&format!(
            "[cameras.{camera}]\nwidth = {width}\nheight = {height}\n"
        ));
        if depth {
            toml.push_str(&format!("depth_width = {width}\ndepth_height = {height}\n"));
        }
    }
    let path = h.path(name);
    std::fs::write(&path, toml).unwrap();
    path
}

/// The small-camera configuration of the session tests (64x48 everywhere).
fn small_config(h: &Harness) -> PathBuf {
    camera_config(h, "small.toml", "", 64, 48)
}

fn check_with_outside_readers(h: &Harness, file: &Path) {
    let out = h.output(
        h.python()
            .arg(repo_file("tests/python/check_mcap.py"))
            .arg(file),
    );
    assert!(
        out.status.success(),
        "outside readers refused {}: {}",
        file.display(),
        h.report()
    );
}

/// A tmpfs of `size` mounted at `dir` for the test's life.
struct Tmpfs(PathBuf);

impl Tmpfs {
    fn mount(dir: PathBuf, size: &str) -> Self {
        std::fs::create_dir_all(&dir).unwrap();
        let status = Command::new("mount")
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
        let _ = Command::new("umount").arg(&self.0).status();
    }
}

#[test]
fn a_disk_filling_mid_session_ends_it_with_a_finalized_file_and_one_message() {
    let h =
        Harness::new("a_disk_filling_mid_session_ends_it_with_a_finalized_file_and_one_message");
    let config = small_config(&h);
    let disk = Tmpfs::mount(h.path("disk"), "3m");
    let out_file = disk.0.join("session.mcap");
    let _guard = session_lock();
    let out = h.output(
        h.flexrec()
            // Past the start-up refusal: this test fills the disk on purpose.
            .args([
                "session",
                "--skip-space-check",
                "--duration",
                "3",
                "--config",
            ])
            .arg(&config)
            .arg("--out")
            .arg(&out_file),
    );
    assert_eq!(out.status.code(), Some(1), "{}", h.report());
    let err = String::from_utf8_lossy(&out.stderr);
    // The free-space check warned at the start.
    assert!(err.contains("MB free"), "{err}");
    let errors: Vec<&str> = err.lines().filter(|l| l.starts_with("error:")).collect();
    assert_eq!(errors.len(), 1, "{err}");
    let line = errors[0];
    assert!(
        line.contains("session.mcap")
            && line.contains("no space left on device")
            && line.contains("messages written before the disk filled")
            && line.contains(" MB"),
        "{line}"
    );
    assert_eq!(
        line.matches("No space left").count() + line.matches("no space left").count(),
        1,
        "the OS message repeated: {line}"
    );
    let (code, v) = doctor_json(&h, &out_file);
    assert_eq!(code, 0, "{v:#}\n{}", h.report());
    assert_eq!(v["finalized"], true);
    let kept = v["messages"].as_u64().unwrap();
    assert!(kept > 100, "only {kept} messages kept");
    assert!(line.contains(&format!("the {kept} messages")), "{line}");
    // The final stream status records the full disk and what was not written: every sample
    // the writer received is in the file or counted as lost to the full disk.
    let info: serde_json::Value = serde_json::from_slice(
        &h.run(h.flexrec().args(["info", "--json"]).arg(&out_file))
            .stdout,
    )
    .expect("info --json");
    let meta = &info["metadata"]["flexrec.stream_status"];
    assert!(
        meta["disk_full"]
            .as_str()
            .is_some_and(|s| s.contains("not written")),
        "{meta:#}"
    );
    let kept_per_topic = messages_per_topic(&info);
    let mut lost_total = 0;
    for (topic, [_, received, _, writer_dropped]) in stream_status_of_every_topic(&info, []) {
        let lost = meta[format!("disk_full_lost.{topic}")]
            .as_str()
            .map_or(0, |n| n.parse::<u64>().unwrap());
        let kept = kept_per_topic.get(&topic).copied().unwrap_or(0);
        assert_eq!(received - writer_dropped, kept + lost, "{topic}: {meta:#}");
        lost_total += lost;
    }
    assert!(lost_total > 0, "{meta:#}");
    // The error's count adds the recorder's own status messages that did not fit.
    let in_line: u64 = line
        .split(" messages that did not fit")
        .next()
        .and_then(|head| head.rsplit(' ').next())
        .and_then(|n| n.parse().ok())
        .unwrap_or_else(|| panic!("no count of lost messages in {line}"));
    assert!(in_line >= lost_total, "{lost_total} lost per topic: {line}");
    check_with_outside_readers(&h, &out_file);
}

#[test]
fn sessions_killed_anywhere_recover_without_loss_and_leave_nothing_behind() {
    let h = Harness::new("sessions_killed_anywhere_recover_without_loss_and_leave_nothing_behind");
    let dir = h.path("crash");
    let json = h.path("crash.json");
    let _guard = session_lock();
    let out = h.output(
        h.flexrec()
            .args([
                "bench",
                "crash",
                "--kills",
                "20",
                "--seed",
                "15",
                "--duration",
                "3",
            ])
            .arg("--keep")
            .arg("--dir")
            .arg(&dir)
            .arg("--json")
            .arg(&json),
    );
    let table = String::from_utf8_lossy(&out.stdout).to_string();
    h.note(table.clone());
    // The bench's verdict includes a speed target (how soon the processes end after a kill),
    // which a loaded machine can miss: the bench must have run to its verdict, and the kill
    // points below are checked one by one.
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        out.status.success() || err.contains("target(s) missed"),
        "{}",
        h.report()
    );
    let v: serde_json::Value =
        serde_json::from_slice(&std::fs::read(&json).unwrap()).expect("the bench's JSON");
    let points = v["kill_points"].as_array().expect("kill points");
    assert_eq!(points.len(), 20);
    let sessions = points.iter().filter(|p| p["target"] == "session").count();
    assert!(
        (3..=17).contains(&sessions),
        "{sessions} of 20 kills hit the session: {table}"
    );
    for p in points {
        assert_eq!(p["recoverable"], true, "{p:#}");
        assert_eq!(
            p["doctor_problems"].as_array().map(Vec::len),
            Some(0),
            "{p:#}"
        );
        assert!(p["worst_loss_s"].as_f64().unwrap() <= 1.0, "{p:#}");
        assert_eq!(p["leftover_processes"], 0, "{p:#}");
        assert_eq!(p["leftover_files"], 0, "{p:#}");
        assert!(p["published"].as_u64().unwrap() > 0, "{p:#}");
        // Every process ended by itself within the bench's deadline (`leftover_processes`
        // above); how fast (`processes_gone_s`: about 0.1-0.2 s once streaming, up to ~9 s when
        // the kill falls in the devices' start-up) is a figure of `flexrec bench crash`, which
        // a loaded machine stretches, not a bound of this test.
        assert!(p["processes_gone_s"].as_f64().is_some(), "{p:#}");
        check_with_outside_readers(&h, Path::new(p["recovered"].as_str().unwrap()));
    }
}

#[test]
fn doctor_and_recover_never_panic_on_mutated_files() {
    let h = Harness::new("doctor_and_recover_never_panic_on_mutated_files");
    let bytes = std::fs::read(sample()).unwrap();
    let (data, summary) = records(&bytes);
    let starts: Vec<usize> = data.iter().chain(&summary).map(|r| r.0).collect();
    let mut rng = flexrec_base::SplitMix64::new(15);
    for i in 0..120 {
        let mut m = bytes.clone();
        match i % 4 {
            // Random bytes anywhere.
            0 => {
                for _ in 0..1 + rng.next_below(8) {
                    let at = rng.next_below(m.len() as u64) as usize;
                    m[at] = rng.next_u64() as u8;
                }
            }
            // A record's opcode or length field.
            1 => {
                let at = starts[rng.next_below(starts.len() as u64) as usize];
                let field = at + rng.next_below(9) as usize;
                m[field] = rng.next_u64() as u8;
            }
            // A record's body fields (counts, offsets, string lengths).
            2 => {
                let at = starts[rng.next_below(starts.len() as u64) as usize] + 9;
                for _ in 0..4 {
                    let field = at + rng.next_below(24) as usize;
                    if field < m.len() {
                        m[field] = rng.next_u64() as u8;
                    }
                }
            }
            // Cut anywhere, then a random tail.
            _ => {
                let cut = rng.next_below(m.len() as u64) as usize;
                m.truncate(cut);
                for _ in 0..rng.next_below(64) {
                    m.push(rng.next_u64() as u8);
                }
            }
        }
        let file = h.path("m.mcap");
        std::fs::write(&file, &m).unwrap();
        let out = h.output(h.flexrec().arg("doctor").arg(&file));
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(
            matches!(out.status.code(), Some(0..=2)) && !err.contains("panicked"),
            "doctor on mutation {i}: {}",
            h.report()
        );
        let fixed = h.path("fixed.mcap");
        let out = h.output(h.flexrec().arg("recover").arg(&file).arg("-o").arg(&fixed));
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(
            matches!(out.status.code(), Some(0..=1)) && !err.contains("panicked"),
            "recover on mutation {i}: {}",
            h.report()
        );
        if out.status.success() {
            // Whatever recover wrote is a valid file.
            let out = h.output(h.flexrec().arg("doctor").arg(&fixed));
            assert_eq!(out.status.code(), Some(0), "mutation {i}: {}", h.report());
        }
    }
}

/// `flexrec_recorder::writer::SLOW_DISK_ENV`: the file thread writes at most this many bytes/s.
const SLOW_DISK_ENV: &str = "FLEXREC_SLOW_DISK_BYTES_PER_S";

/// Per topic, the counters of the final `flexrec.stream_status` record (`published=90 ...`).
/// Messages per topic in the file, from `flexrec info --json`.
pub(super) fn messages_per_topic(
    info: &serde_json::Value,
) -> std::collections::BTreeMap<String, u64> {
    info["topics"]
        .as_array()
        .expect("info --json lists the topics")
        .iter()
        .map(|t| {
            (
                t["topic"].as_str().unwrap().to_string(),
                t["message_count"].as_u64().unwrap(),
            )
        })
        .collect()
}

/// [`stream_status`] of a recording, which must count every topic the file holds a message of
/// (but the writer's own `/tf_static` and `/flexrec/stream_status`) and every topic of `sent`:
/// a zero-drop check over the counters then cannot pass for a topic they leave out.
fn stream_status_of_every_topic<'a>(
    info: &serde_json::Value,
    sent: impl IntoIterator<Item = &'a String>,
) -> std::collections::BTreeMap<String, [u64; 4]> {
    use flexrec_schemas::topics::{STREAM_STATUS, TF_STATIC};
    let status = stream_status(info);
    let mut topics: Vec<String> = messages_per_topic(info).into_keys().collect();
    topics.extend(sent.into_iter().cloned());
    for topic in &topics {
        assert!(
            status.contains_key(topic)
                || *topic == TF_STATIC.name()
                || *topic == STREAM_STATUS.name(),
            "{topic} has messages but no counters in flexrec.stream_status: {:#}",
            info["metadata"]["flexrec.stream_status"]
        );
    }
    status
}

pub(super) fn stream_status(
    info: &serde_json::Value,
) -> std::collections::BTreeMap<String, [u64; 4]> {
    let status = info["metadata"]["flexrec.stream_status"]
        .as_object()
        .expect("a flexrec.stream_status record");
    let mut out = std::collections::BTreeMap::new();
    for (topic, v) in status {
        let Some(text) = v.as_str().filter(|_| topic.starts_with('/')) else {
            continue;
        };
        let field = |name: &str| {
            text.split_whitespace()
                .find_map(|kv| kv.strip_prefix(&format!("{name}=")))
                .and_then(|n| n.parse::<u64>().ok())
                .unwrap_or_else(|| panic!("{topic}: no {name} in {text:?}"))
        };
        out.insert(
            topic.clone(),
            [
                field("published"),
                field("received"),
                field("transport_dropped"),
                field("writer_dropped"),
            ],
        );
    }
    out
}

/// What a session on a slow disk left: per topic its published, received and dropped
/// counts (`flexrec.stream_status`), the messages in the file, and what the devices published
/// (their out-of-band logs).
struct SlowDiskSession {
    status: std::collections::BTreeMap<String, [u64; 4]>,
    in_file: std::collections::BTreeMap<String, u64>,
    sent: std::collections::BTreeMap<String, u64>,
    info: serde_json::Value,
    /// The session's real-time factor, from its `real time: N.NNx` line.
    realtime_factor: f64,
}

/// Records a `duration_s` session of 212x120 cameras (about 12 MB/s of images in all) onto a
/// disk writing `disk_bytes_per_s`, with 1 MiB chunks so the backlog drains in a few seconds at
/// the end; `extra` are more `flexrec session` options. Checks the file with `doctor` and that
/// every drop is counted: what the bus lost, what the writer refused, the rest is in the file.
fn slow_disk_session(
    h: &Harness,
    disk_bytes_per_s: u64,
    duration_s: &str,
    extra: &[&str],
) -> SlowDiskSession {
    let config = camera_config(h, "slow.toml", "[writer]\nchunk_size_mib = 1\n", 212, 120);
    let file = h.path("slow.mcap");
    let published = h.path("published");
    let _guard = session_lock();
    let out = h.output(
        h.flexrec()
            .env(SLOW_DISK_ENV, disk_bytes_per_s.to_string())
            .args(["session", "--duration", duration_s, "--config"])
            .arg(&config)
            .args(extra)
            .arg("--published-log")
            .arg(&published)
            .arg("--out")
            .arg(&file),
    );
    assert!(out.status.success(), "{}", h.report());
    let (code, v) = doctor_json(h, &file);
    assert_eq!(code, 0, "{v:#}\n{}", h.report());
    let info: serde_json::Value = serde_json::from_slice(
        &h.run(h.flexrec().args(["info", "--json"]).arg(&file))
            .stdout,
    )
    .expect("info --json");
    let mut sent: std::collections::BTreeMap<String, u64> = Default::default();
    for entry in std::fs::read_dir(&published).unwrap() {
        let text = std::fs::read_to_string(entry.unwrap().path()).unwrap();
        for line in text.lines() {
            let topic = line.split('\t').next().unwrap();
            *sent.entry(topic.to_string()).or_default() += 1;
        }
    }
    assert!(
        !sent.is_empty(),
        "the devices logged nothing in {}",
        published.display()
    );
    let in_file = messages_per_topic(&info);
    let status = stream_status_of_every_topic(&info, sent.keys());
    for (topic, [published, received, transport_dropped, writer_dropped]) in &status {
        let kept = in_file.get(topic).copied().unwrap_or(0);
        assert_eq!(
            received + transport_dropped,
            *published,
            "{topic}: {status:?}"
        );
        assert_eq!(received - writer_dropped, kept, "{topic}: {status:?}");
    }
    let stdout = String::from_utf8_lossy(&out.stdout);
    let realtime_factor = stdout
        .lines()
        .find_map(|l| l.strip_prefix("real time: "))
        .and_then(|l| l.split('x').next())
        .and_then(|f| f.parse().ok())
        .unwrap_or_else(|| panic!("no real-time line in {stdout}"));
    SlowDiskSession {
        status,
        in_file,
        sent,
        info,
        realtime_factor,
    }
}

#[test]
fn a_slow_disk_drops_camera_samples_counted_and_never_robot_or_timecode_samples() {
    let h = Harness::new(
        "a_slow_disk_drops_camera_samples_counted_and_never_robot_or_timecode_samples",
    );
    // `--realtime`: the cameras behave as real ones, best effort.
    let s = slow_disk_session(&h, 2_000_000, "3", &["--realtime"]);
    assert_eq!(
        s.info["metadata"]["flexrec.session"]["bus_policy"], "realtime",
        "{:#}",
        s.info["metadata"]
    );
    let is_camera_image = |t: &str| t.contains("image_raw") || t.contains("image_rect_raw");
    let mut camera_drops = 0;
    for (topic, [_, _, transport_dropped, writer_dropped]) in &s.status {
        if is_camera_image(topic) {
            camera_drops += transport_dropped + writer_dropped;
        } else {
            assert_eq!(
                (*transport_dropped, *writer_dropped),
                (0, 0),
                "{topic} lost samples on a slow disk: {:?}",
                s.status
            );
        }
    }
    assert!(
        camera_drops > 0,
        "a 2 MB/s disk under 12 MB/s of images dropped nothing: {:?}",
        s.status
    );
    // Against what the devices published (out of band): every robot and timecode sample is in
    // the file.
    for topic in [
        "/robot/ee_pose",
        "/robot/wrench",
        "/robot/contact",
        "/tf",
        "/ltc/timecode",
    ] {
        assert!(s.sent[topic] > 80, "{topic}: {:?}", s.sent);
        assert_eq!(s.in_file.get(topic), s.sent.get(topic), "{topic}");
    }
}

#[test]
fn a_simulated_session_on_a_slow_disk_takes_longer_and_drops_nothing() {
    let h = Harness::new("a_simulated_session_on_a_slow_disk_takes_longer_and_drops_nothing");
    // The session that drops camera images with --realtime (the test above), without it: the
    // devices wait for the writer.
    let s = slow_disk_session(&h, 2_000_000, "3", &[]);
    assert_eq!(
        s.info["metadata"]["flexrec.session"]["bus_policy"], "lossless",
        "{:#}",
        s.info["metadata"]
    );
    for (topic, [_, _, transport_dropped, writer_dropped]) in &s.status {
        assert_eq!(
            (*transport_dropped, *writer_dropped),
            (0, 0),
            "{topic}: {:?}\n{}",
            s.status,
            h.report()
        );
    }
    // Every sample every device published is in the file, the cameras' included.
    assert!(s.sent.len() >= s.status.len(), "{:?}", s.sent);
    for (topic, n) in &s.sent {
        assert_eq!(s.in_file.get(topic), Some(n), "{topic}: {:?}", s.in_file);
    }
    assert!(
        s.sent["/kinect_0/rgb/image_raw/compressed"] >= 89,
        "{:?}",
        s.sent
    );
    // It fell behind real time, and said so: 36 MB of images do not fit a 2 MB/s disk in 3 s,
    // and the writer took them only as fast as its file did.
    assert!(
        s.realtime_factor < 0.9,
        "{}x real time on a disk slower than the images\n{}",
        s.realtime_factor,
        h.report()
    );
}

/// Per topic, the sequence numbers of the messages in `file` in log-time order, read by the
/// Python `mcap` reader.
fn sequences(h: &Harness, file: &Path) -> std::collections::BTreeMap<String, Vec<u64>> {
    let script = "import json,sys\nfrom mcap.reader import make_reader\nout={}\n\
                  with open(sys.argv[1],'rb') as f:\n    \
                  for s,c,m in make_reader(f).iter_messages(log_time_order=True):\n        \
                  out.setdefault(c.topic,[]).append(m.sequence)\n\
                  print(json.dumps(out))";
    let out = h.run(h.python().args(["-c", script]).arg(file));
    serde_json::from_slice(&out.stdout).expect("sequences as JSON")
}

/// The pid of `flexrec device KIND` started by process `parent`, once it is running.
fn device_pid(parent: u32, kind: &str) -> Option<u32> {
    let out = Command::new("pgrep")
        .args(["-P", &parent.to_string(), "-f", &format!("device {kind}")])
        .output()
        .ok()?;
    String::from_utf8_lossy(&out.stdout)
        .lines()
        .next()?
        .trim()
        .parse()
        .ok()
}

/// Waits until `path` has at least `lines` lines (a device's published log), up to 60 s.
fn wait_for_lines(path: &Path, lines: usize) {
    wait_until(
        Duration::from_secs(60),
        &format!("{} to reach {lines} lines", path.display()),
        || std::fs::read_to_string(path).map_or(0, |t| t.lines().count()) >= lines,
    );
}

/// Checks a session whose Kinect PC was killed and came back: a clean file, the Kinect topics
/// numbered on across the outage with exactly the missing samples as their one gap, the outage
/// and the restart recorded, every other stream whole.
fn check_resumed_kinect_session(h: &Harness, file: &Path, published: &Path, restarted: bool) {
    let (code, v) = doctor_json(h, file);
    assert_eq!(code, 0, "{v:#}\n{}", h.report());
    check_with_outside_readers(h, file);
    let info: serde_json::Value =
        serde_json::from_slice(&h.run(h.flexrec().args(["info", "--json"]).arg(file)).stdout)
            .expect("info --json");
    let meta = &info["metadata"]["flexrec.stream_status"];
    if restarted {
        let r = meta["restarted.kinect-pc"].as_str().unwrap_or_default();
        assert!(r.starts_with("1 time(s)"), "{meta:#}");
    }
    let status = stream_status_of_every_topic(&info, []);
    let seqs = sequences(h, file);
    let sent = std::fs::read_to_string(published.join("kinect-pc.tsv")).unwrap();
    let mut outages = 0;
    for topic in [
        "/kinect_0/rgb/image_raw/compressed",
        "/kinect_1/depth/image_raw",
    ] {
        let s = &seqs[topic];
        // Numbered on: strictly increasing, one jump.
        assert!(s.windows(2).all(|w| w[0] < w[1]), "{topic}: {s:?}");
        let jumps: Vec<(u64, u64)> = s
            .windows(2)
            .filter(|w| w[1] > w[0] + 1)
            .map(|w| (w[0], w[1]))
            .collect();
        assert_eq!(jumps.len(), 1, "{topic}: {s:?}");
        let (before, after) = jumps[0];
        let lost = after - before - 1;
        // What the writer recorded: the outage with its duration, and the same count as drops.
        let outage = meta[format!("outage.{topic}")].as_str().unwrap_or_default();
        assert!(
            outage.contains(&format!("lost={lost} ")),
            "{topic}: {outage:?}"
        );
        let duration: f64 = outage
            .split_whitespace()
            .find_map(|kv| kv.strip_prefix("duration_s="))
            .and_then(|d| d.parse().ok())
            .unwrap_or_else(|| panic!("{topic}: no duration in {outage:?}"));
        // 30 Hz frames: the outage spans the missing frames and one period more.
        assert!(
            (duration - (lost + 1) as f64 / 30.0).abs() < 0.02,
            "{topic}: {lost} lost over {duration} s"
        );
        let [published_n, received, transport_dropped, _] = status[topic];
        assert_eq!(transport_dropped, lost, "{topic}: {status:?}");
        assert_eq!(received + transport_dropped, published_n, "{topic}");
        // Everything the two processes sent is in the file, nothing twice.
        let sent_seqs: Vec<u64> = sent
            .lines()
            .filter(|l| l.split('\t').next() == Some(topic))
            .map(|l| l.split('\t').nth(1).unwrap().parse().unwrap())
            .collect();
        let in_file: Vec<u64> = s.clone();
        let mut sent_sorted = sent_seqs.clone();
        sent_sorted.sort();
        // Samples the killed process published in its last instant may not have reached the
        // writer; every other one did.
        let missing: Vec<&u64> = sent_sorted
            .iter()
            .filter(|q| !in_file.contains(q))
            .collect();
        assert!(
            missing.len() <= 2,
            "{topic}: sent {missing:?} not in the file"
        );
        outages += 1;
    }
    assert_eq!(outages, 2);
    for (topic, [_, _, transport_dropped, writer_dropped]) in &status {
        if !topic.starts_with("/kinect_") {
            assert_eq!((*transport_dropped, *writer_dropped), (0, 0), "{topic}");
        }
    }
}

/// Starts `session` (a `flexrec session` command, with its own options) for 6 s of lab time
/// with `config`, recording to `file` with the devices' published logs in `published`; SIGKILLs
/// the Kinect PC one second into its streaming and returns the running session and the lines of
/// its standard error. 6 s stay inside the first sequence (6.1 s; a second of no frames
/// follows it), so the outage's duration is its missing frames' periods. The session runs in
/// real time and the Kinect PC that comes back (restarted, or joined by hand) skips to the
/// session's time of now (on a loaded machine, behind the wall clock by the lag its predecessor
/// had): it needs lab time left to stream in, which its start-up eats, so the kill comes
/// early.
fn session_killing_the_kinect_pc(
    h: &Harness,
    mut session: Command,
    config: &Path,
    file: &Path,
    published: &Path,
) -> (std::process::Child, Lines) {
    let mut session = session
        .args(["--duration", "6", "--config"])
        .arg(config)
        .arg("--published-log")
        .arg(published)
        .arg("--out")
        .arg(file)
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let stderr = Lines::read(
        "the session's standard error",
        session.stderr.take().expect("piped"),
    );
    // One second into streaming (30 Kinect frames of 4 topics each, two cameras).
    wait_for_lines(&published.join("kinect-pc.tsv"), 8 * 30);
    let pid = device_pid(session.id(), "kinect-pc").expect("the Kinect PC's process");
    h.note(format!("killing the Kinect PC, pid {pid}"));
    assert!(
        Command::new("kill")
            .args(["-9", &pid.to_string()])
            .status()
            .unwrap()
            .success()
    );
    (session, stderr)
}

#[test]
fn a_device_killed_mid_session_is_restarted_and_its_streams_resume_numbered_on() {
    let h =
        Harness::new("a_device_killed_mid_session_is_restarted_and_its_streams_resume_numbered_on");
    let config = small_config(&h);
    let file = h.path("restarted.mcap");
    let published = h.path("published");
    let _guard = session_lock();
    let mut cmd = h.flexrec();
    cmd.arg("session").arg("--restart-devices");
    let (session, stderr) = session_killing_the_kinect_pc(&h, cmd, &config, &file, &published);
    let out = session.wait_with_output().unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout).to_string();
    h.note(stdout.clone());
    h.note(stderr.all().join("\n"));
    assert!(out.status.success(), "{}", h.report());
    assert!(stdout.contains("came back"), "{stdout}");
    assert!(
        stdout.contains("outage on /kinect_0/rgb/image_raw/compressed"),
        "{stdout}"
    );
    check_resumed_kinect_session(&h, &file, &published, true);
}

#[test]
fn a_device_joined_by_hand_resumes_a_running_session() {
    let h = Harness::new("a_device_joined_by_hand_resumes_a_running_session");
    let config = small_config(&h);
    let file = h.path("joined.mcap");
    let published = h.path("published");
    let _guard = session_lock();
    // Join records go to $TMPDIR: this test's own, so no other session is found.
    let tmp = h.path("tmp");
    std::fs::create_dir_all(&tmp).unwrap();
    // Nothing to join: the error says so.
    let nothing_to_join = || {
        let err =
            h.run_failing(
                h.flexrec()
                    .env("TMPDIR", &tmp)
                    .args(["device", "kinect-pc", "--join"]),
            );
        assert!(err.contains("no flexrec session is running"), "{err}");
    };
    nothing_to_join();
    let mut cmd = h.flexrec();
    cmd.env("TMPDIR", &tmp).arg("session");
    let (session, stderr) = session_killing_the_kinect_pc(&h, cmd, &config, &file, &published);
    // The lab's engineer sees the session report the device gone and starts it again by hand:
    // it finds the session on its own.
    stderr.wait_for_line(
        Duration::from_secs(60),
        "the session's report that the Kinect PC exited",
        |l| l.contains("device kinect-pc exited with"),
    );
    let joined = h.output(
        h.flexrec()
            .env("TMPDIR", &tmp)
            .args(["device", "kinect-pc", "--join", "--published-log"])
            .arg(published.join("kinect-pc.tsv")),
    );
    assert!(joined.status.success(), "{}", h.report());
    let out = session.wait_with_output().unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout).to_string();
    h.note(stdout.clone());
    h.note(stderr.all().join("\n"));
    assert!(out.status.success(), "{}", h.report());
    assert!(stdout.contains("came back"), "{stdout}");
    check_resumed_kinect_session(&h, &file, &published, false);
    // The session is over: its join record is gone.
    nothing_to_join();
}
