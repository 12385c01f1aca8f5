//! Reliability: `doctor` on damaged files, `recover` and `doctor` agreeing, a full disk, and
//! sessions killed anywhere (the crash harness), checked with the outside readers.

use super::sample;
use flexrec_integration::{Harness, repo_file, session_lock};
use std::path::{Path, PathBuf};
use std::process::Command;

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

fn doctor_json(h: &Harness, file: &Path) -> (i32, serde_json::Value) {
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
    assert_eq!(v["messages"], 1423);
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
    damaged[stats_at + 9..stats_at + 17].copy_from_slice(&(count + 1).to_le_bytes());
    let file = h.path("stats.mcap");
    std::fs::write(&file, &damaged).unwrap();
    let (code, v) = doctor_json(&h, &file);
    assert_eq!(code, 1, "{}", h.report());
    let found = problems(&v);
    assert!(
        found
            .iter()
            .any(|(o, w)| *o == stats_at as u64 && w.contains("1424 messages")),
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

/// The small-camera configuration of the session tests (64x48 everywhere).
fn small_config(h: &Harness) -> PathBuf {
    let mut toml = String::new();
    for (name, depth) in [
        ("kinect_0", true),
        ("kinect_1", true),
        ("d405_0", true),
        ("d405_1", true),
        ("mvs_0", false),
        ("mvs_1", false),
    ] {
        toml.push_str(&format!("[cameras.{name}]\nwidth = 64\nheight = 48\n"));
        if depth {
            toml.push_str("depth_width = 64\ndepth_height = 48\n");
        }
    }
    let path = h.path("small.toml");
    std::fs::write(&path, toml).unwrap();
    path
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
    // The final stream status records the full disk and what was not written.
    let info = h.run(h.flexrec().arg("info").arg(&out_file));
    let text = String::from_utf8_lossy(&info.stdout);
    assert!(text.contains("disk_full: "), "{text}");
    assert!(text.contains("disk_full_lost./robot/ee_pose"), "{text}");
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
    assert!(out.status.success(), "{}", h.report());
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
        if p["target"] == "session" {
            assert!(
                // Up to ~9 s when the kill falls in the devices' start-up (creating reliable
                // publishers waits for the writer's acknowledgement before the loop checks
                // its parent); 0.1-0.2 s once streaming.
                p["processes_gone_s"].as_f64().unwrap() < 12.0,
                "orphaned devices took too long: {p:#}"
            );
        }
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
fn stream_status(info: &serde_json::Value) -> std::collections::BTreeMap<String, [u64; 4]> {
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

#[test]
fn a_slow_disk_drops_camera_samples_counted_and_never_robot_or_timecode_samples() {
    let h = Harness::new(
        "a_slow_disk_drops_camera_samples_counted_and_never_robot_or_timecode_samples",
    );
    // 212x120 cameras (about 12 MB/s of images in all) onto a disk writing 2 MB/s; 1 MiB chunks
    // so the backlog drains in a few seconds at the end.
    let mut toml = String::from("[writer]\nchunk_size_mib = 1\n");
    for (name, depth) in [
        ("kinect_0", true),
        ("kinect_1", true),
        ("d405_0", true),
        ("d405_1", true),
        ("mvs_0", false),
        ("mvs_1", false),
    ] {
        toml.push_str(&format!("[cameras.{name}]\nwidth = 212\nheight = 120\n"));
        if depth {
            toml.push_str("depth_width = 212\ndepth_height = 120\n");
        }
    }
    let config = h.path("slow.toml");
    std::fs::write(&config, toml).unwrap();
    let file = h.path("slow.mcap");
    let published = h.path("published");
    let _guard = session_lock();
    let out = h.output(
        h.flexrec()
            .env(SLOW_DISK_ENV, "2000000")
            .args(["session", "--duration", "3", "--config"])
            .arg(&config)
            .arg("--published-log")
            .arg(&published)
            .arg("--out")
            .arg(&file),
    );
    assert!(out.status.success(), "{}", h.report());
    let (code, v) = doctor_json(&h, &file);
    assert_eq!(code, 0, "{v:#}\n{}", h.report());
    let info: serde_json::Value = serde_json::from_slice(
        &h.run(h.flexrec().args(["info", "--json"]).arg(&file))
            .stdout,
    )
    .expect("info --json");
    let in_file: std::collections::BTreeMap<String, u64> = info["topics"]
        .as_array()
        .unwrap()
        .iter()
        .map(|t| {
            (
                t["topic"].as_str().unwrap().to_string(),
                t["message_count"].as_u64().unwrap(),
            )
        })
        .collect();
    let status = stream_status(&info);
    let is_camera_image = |t: &str| t.contains("image_raw") || t.contains("image_rect_raw");
    let mut camera_drops = 0;
    for (topic, [published, received, transport_dropped, writer_dropped]) in &status {
        let kept = in_file.get(topic).copied().unwrap_or(0);
        // Every drop is counted: what the bus lost, what the writer refused, the rest is in
        // the file.
        assert_eq!(
            received + transport_dropped,
            *published,
            "{topic}: {status:?}"
        );
        assert_eq!(received - writer_dropped, kept, "{topic}: {status:?}");
        if is_camera_image(topic) {
            camera_drops += transport_dropped + writer_dropped;
        } else {
            assert_eq!(
                (*transport_dropped, *writer_dropped),
                (0, 0),
                "{topic} lost samples on a slow disk: {status:?}"
            );
        }
    }
    assert!(
        camera_drops > 0,
        "a 2 MB/s disk under 12 MB/s of images dropped nothing: {status:?}"
    );
    // Against what the devices published (out of band): every robot and timecode sample is in
    // the file.
    let mut sent: std::collections::BTreeMap<String, u64> = Default::default();
    for entry in std::fs::read_dir(&published).unwrap() {
        let text = std::fs::read_to_string(entry.unwrap().path()).unwrap();
        for line in text.lines() {
            let topic = line.split('\t').next().unwrap();
            *sent.entry(topic.to_string()).or_default() += 1;
        }
    }
    for topic in [
        "/robot/ee_pose",
        "/robot/wrench",
        "/robot/contact",
        "/tf",
        "/ltc/timecode",
    ] {
        assert!(sent[topic] > 80, "{topic}: {sent:?}");
        assert_eq!(in_file.get(topic), sent.get(topic), "{topic}");
    }
}
