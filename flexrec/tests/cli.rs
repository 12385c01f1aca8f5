//! The `flexrec` command line, run as a user runs it.

use flexrec_integration::Harness;
use std::path::{Path, PathBuf};

#[path = "cli/live.rs"]
mod live;
#[path = "cli/reliability.rs"]
mod reliability;
#[path = "cli/screen.rs"]
mod screen;
#[path = "cli/tools.rs"]
mod tools;

fn sample() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../sample-logs/flexrec-sample.mcap")
}

/// Messages of a sample topic at `hz` (0: once) over the sample's duration.
fn sample_topic_count(hz: f64) -> u64 {
    use flexrec_schemas::sample::SAMPLE_DURATION_NS;
    if hz == 0.0 {
        1
    } else {
        (hz * SAMPLE_DURATION_NS as f64 / 1e9).round() as u64
    }
}

/// Messages in the sample file: every topic's count, from the sample's topic list.
fn sample_message_count() -> u64 {
    flexrec_schemas::sample::SAMPLE_TOPICS
        .iter()
        .map(|(_, _, hz)| sample_topic_count(*hz))
        .sum()
}

#[test]
fn info_lists_every_sample_topic_with_type_count_and_rate() {
    let h = Harness::new("info_lists_every_sample_topic_with_type_count_and_rate");
    let out = h.output(h.flexrec().arg("info").arg(sample()));
    assert!(out.status.success());
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(text.contains("profile:     ros2"));
    assert!(text.contains("TC 10:00:00:00"), "start timecode missing");
    for (topic, ty, count, rate) in flexrec_schemas::sample::SAMPLE_TOPICS
        .iter()
        .map(|(t, ty, hz)| (*t, *ty, sample_topic_count(*hz), *hz))
    {
        let line = text
            .lines()
            .find(|l| l.split_whitespace().next() == Some(topic))
            .unwrap_or_else(|| panic!("no line for {topic}"));
        let cols: Vec<&str> = line.split_whitespace().collect();
        assert_eq!(cols[1], ty, "{line}");
        assert_eq!(cols[2].parse::<u64>().unwrap(), count, "{line}");
        let measured: f64 = cols[3].parse().unwrap();
        assert!(
            (measured - rate).abs() <= rate * 0.02,
            "{line}: rate {measured} vs {rate}"
        );
        let mean: f64 = cols[4].parse().unwrap();
        assert!(
            (mean - rate).abs() <= rate * 0.02,
            "{line}: mean rate {mean} vs {rate}"
        );
        assert_eq!(cols[5], "0", "{line}: gaps");
    }
    assert!(text.contains("flexrec.session:") && text.contains("calibration.json"));
}

#[test]
fn info_json_is_machine_readable() {
    let h = Harness::new("info_json_is_machine_readable");
    let out = h.output(h.flexrec().args(["info", "--json"]).arg(sample()));
    assert!(out.status.success());
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("valid JSON");
    assert_eq!(v["profile"], "ros2");
    assert_eq!(v["message_count"], sample_message_count());
    assert_eq!(v["start_timecode"], "10:00:00:00");
    assert_eq!(
        v["topics"].as_array().unwrap().len(),
        flexrec_schemas::sample::SAMPLE_TOPICS.len()
    );
    assert_eq!(v["metadata"]["flexrec.session"]["object"], "sample_ball");
}

#[test]
fn info_on_a_truncated_file_explains_and_recover_fixes_it() {
    let h = Harness::new("info_on_a_truncated_file_explains_and_recover_fixes_it");
    let dir = tempfile::tempdir().unwrap();
    let bytes = std::fs::read(sample()).unwrap();
    let cut = dir.path().join("cut.mcap");
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
    let out = h.output(h.flexrec().arg("info").arg(&cut));
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("cut.mcap") && err.contains("at byte") && err.contains("flexrec recover"),
        "{err}"
    );
    assert!(!err.contains("panicked"), "{err}");

    let fixed = dir.path().join("fixed.mcap");
    let out = h.output(h.flexrec().arg("recover").arg(&cut).arg("-o").arg(&fixed));
    assert!(out.status.success());
    let out = h.output(h.flexrec().args(["info", "--json"]).arg(&fixed));
    assert!(out.status.success());
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["finalized"], true);
    assert!(v["message_count"].as_u64().unwrap() > 100);
}

#[test]
fn info_on_a_missing_or_foreign_file_names_it() {
    let h = Harness::new("info_on_a_missing_or_foreign_file_names_it");
    let dir = tempfile::tempdir().unwrap();
    let junk = dir.path().join("notes.txt");
    std::fs::write(&junk, "hello").unwrap();
    for path in [junk, dir.path().join("absent.mcap")] {
        let out = h.output(h.flexrec().arg("info").arg(&path));
        assert!(!out.status.success());
        let err = String::from_utf8_lossy(&out.stderr);
        let name = path.file_name().unwrap().to_string_lossy().to_string();
        assert!(err.contains(&name) && !err.contains("panicked"), "{err}");
    }
}

#[test]
fn sample_log_regenerates_byte_for_byte() {
    let h = Harness::new("sample_log_regenerates_byte_for_byte");
    let dir = tempfile::tempdir().unwrap();
    let out_path = dir.path().join("s.mcap");
    let out = h.output(h.flexrec().arg("sample-log").arg("-o").arg(&out_path));
    assert!(out.status.success());
    assert_eq!(
        std::fs::read(&out_path).unwrap(),
        std::fs::read(sample()).unwrap()
    );
}

#[test]
fn rrd_options_without_an_rrd_file_are_refused_with_the_fix() {
    let h = Harness::new("rrd_options_without_an_rrd_file_are_refused_with_the_fix");
    for option in [
        &["--rrd-compression", "off"][..],
        &["--rrd-uncompressed"][..],
    ] {
        let out = h.output(
            h.flexrec()
                .arg("replay")
                .arg(sample())
                .arg("--connect")
                .arg("rerun+http://127.0.0.1:1/proxy")
                .args(option),
        );
        assert!(!out.status.success(), "{option:?} accepted");
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(stderr.contains("give --rrd OUT.rrd"), "{stderr}");
    }
    let out = h.output(h.flexrec().arg("replay").arg(sample()).args([
        "--rrd",
        "x.rrd",
        "--rrd-compression",
        "zstd",
    ]));
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("auto, lz4 or off"));
}

use flexrec_integration::SMALL_RIG_TOML as SMALL_RIG;

fn session_metadata(h: &Harness, file: &Path) -> serde_json::Value {
    let out = h.run(h.flexrec().args(["info", "--json"]).arg(file));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("valid JSON");
    v["metadata"]["flexrec.session"].clone()
}

fn written_hash(stdout: &[u8]) -> String {
    let text = String::from_utf8_lossy(stdout);
    text.split("config_hash ")
        .nth(1)
        .and_then(|r| r.split(')').next())
        .unwrap_or_else(|| panic!("no config_hash in {text}"))
        .to_string()
}

#[test]
fn a_recording_carries_its_session_document_and_records_the_same_session_again() {
    let h = Harness::new("session_document");
    let _one = flexrec_integration::session_lock();
    std::fs::write(
        h.path("small.toml"),
        format!("[session]\nobject = \"foam_dice\"\nseed = 3\nsequences = 1\nduration_s = 0.6\n{SMALL_RIG}"),
    )
    .expect("write config");
    h.run(h.flexrec().args([
        "session",
        "--fast",
        "--config",
        "small.toml",
        "-o",
        "a.mcap",
    ]));
    let a = session_metadata(&h, &h.path("a.mcap"));
    h.note(format!("a.mcap flexrec.session: {a}"));
    let hash = a["config_hash"].as_str().expect("config_hash").to_string();
    assert_eq!(hash.len(), 16);
    assert_eq!(a["ltc_fps"], "30");
    assert_eq!(a["simulated"], "true");
    assert_eq!(a["object"], "foam_dice");
    assert_eq!(a["document"], "session.json");

    // The recording as configuration: the same document, the same hash, the same file content.
    h.run(
        h.flexrec()
            .args(["session", "--fast", "--config", "a.mcap", "-o", "b.mcap"]),
    );
    let b = session_metadata(&h, &h.path("b.mcap"));
    assert_eq!(b["config_hash"], a["config_hash"], "{b}");
    let out = h.run(h.flexrec().args(["info", "--json", "a.mcap"]));
    let ta: serde_json::Value = serde_json::from_slice(&out.stdout).expect("json");
    let out = h.run(h.flexrec().args(["info", "--json", "b.mcap"]));
    let tb: serde_json::Value = serde_json::from_slice(&out.stdout).expect("json");
    assert_eq!(ta["start_ns"], tb["start_ns"]);
    for (x, y) in ta["topics"]
        .as_array()
        .expect("topics")
        .iter()
        .zip(tb["topics"].as_array().expect("topics"))
    {
        assert_eq!(x["topic"], y["topic"]);
        if x["topic"] == "/flexrec/stream_status" {
            // The recorder's own status goes out once per second of the recorder's wall clock,
            // so its count follows how long the (unthrottled, `--fast`) session took to run.
            assert!(x["message_count"].as_u64() >= Some(1), "{x}");
            assert!(y["message_count"].as_u64() >= Some(1), "{y}");
            continue;
        }
        assert_eq!(x["message_count"], y["message_count"], "{}", x["topic"]);
    }

    // The document on its own: written without recording, read back as the configuration.
    let out =
        h.run(
            h.flexrec()
                .args(["session", "--config", "a.mcap", "--write-plan", "plan.json"]),
        );
    assert_eq!(written_hash(&out.stdout), hash);
    let out = h.run(h.flexrec().args([
        "session",
        "--config",
        "plan.json",
        "--write-plan",
        "again.json",
    ]));
    assert_eq!(written_hash(&out.stdout), hash);

    // Any camera, clock or writer setting changes the hash.
    let mut changed = std::collections::BTreeSet::new();
    for (what, extra) in [
        ("clock", vec!["--kinect-clock-drift-ppm", "100"]),
        ("screen", vec!["--screen-latency-ms", "30"]),
        ("seed", vec!["--seed", "4"]),
    ] {
        let mut cmd = h.flexrec();
        cmd.args(["session", "--config", "a.mcap", "--write-plan", "x.json"])
            .args(&extra);
        let other = written_hash(&h.run(&mut cmd).stdout);
        assert_ne!(other, hash, "{what} did not change the hash");
        changed.insert(other);
    }
    // Control: the original file with the recording's LTC start gives the recording's hash.
    let out = h.run(h.flexrec().args([
        "session",
        "--config",
        "small.toml",
        "--ltc-start-ns",
        &plan_start(&h),
        "--write-plan",
        "control.json",
    ]));
    assert_eq!(written_hash(&out.stdout), hash);
    for (what, toml) in [
        (
            "camera",
            format!(
                "[session]\nobject = \"foam_dice\"\nseed = 3\nsequences = 1\nduration_s = 0.6\n{}",
                SMALL_RIG.replacen("width = 212", "width = 200", 1)
            ),
        ),
        (
            "writer",
            format!(
                "[session]\nobject = \"foam_dice\"\nseed = 3\nsequences = 1\nduration_s = 0.6\n[writer]\ncompression_depth = \"zstd\"\n{SMALL_RIG}"
            ),
        ),
    ] {
        std::fs::write(h.path("other.toml"), toml).expect("write");
        // The same LTC start as the recording, so only the named setting differs.
        let out = h.run(h.flexrec().args([
            "session",
            "--config",
            "other.toml",
            "--ltc-start-ns",
            &plan_start(&h),
            "--write-plan",
            "y.json",
        ]));
        let other = written_hash(&out.stdout);
        assert_ne!(other, hash, "{what} did not change the hash");
        assert!(
            changed.insert(other),
            "{what}: hash collides with another change"
        );
    }
}

/// The LTC start of `plan.json` (the reproduced plan), as the command line takes it.
fn plan_start(h: &Harness) -> String {
    let doc: serde_json::Value =
        serde_json::from_slice(&std::fs::read(h.path("plan.json")).expect("plan.json"))
            .expect("json");
    doc["plan"]["ltc_start_ns"].to_string()
}

#[test]
fn bad_session_documents_and_configurations_are_refused_naming_the_file() {
    let h = Harness::new("bad_documents");
    std::fs::write(
        h.path("broken.json"),
        "{\"format\": \"flexrec-session/1\", \"plan\": 3}",
    )
    .expect("write");
    let err = h.run_failing(h.flexrec().args(["session", "--config", "broken.json"]));
    assert!(
        err.contains("broken.json") && !err.contains("panicked"),
        "{err}"
    );
    std::fs::write(h.path("typo.toml"), "[session]\nobjekt = \"sponge\"\n").expect("write");
    let err = h.run_failing(h.flexrec().args(["session", "--config", "typo.toml"]));
    assert!(err.contains("typo.toml") && err.contains("objekt"), "{err}");
    let err = h.run_failing(h.flexrec().args(["session", "--config"]).arg(sample()));
    assert!(err.contains("session.json"), "{err}");
    let err = h.run_failing(h.flexrec().args(["session", "--sequences", "0"]));
    assert!(err.contains("sequences"), "{err}");
    let err = h.run_failing(h.flexrec().args([
        "device",
        "kinect-pc",
        "--plan",
        "absent.json",
        "--domain",
        "d",
    ]));
    assert!(err.contains("absent.json"), "{err}");
}

#[test]
fn a_drop_session_document_has_no_robot_pc_and_the_robot_pc_refuses_it() {
    let h = Harness::new("drop_document");
    let out = h.run(h.flexrec().args([
        "session",
        "--protocol",
        "drop",
        "--object",
        "plush_moon",
        "--write-plan",
        "drop.json",
    ]));
    assert!(String::from_utf8_lossy(&out.stdout).contains("config_hash"));
    let doc: serde_json::Value =
        serde_json::from_slice(&std::fs::read(h.path("drop.json")).expect("drop.json"))
            .expect("json");
    assert_eq!(
        doc["devices"],
        serde_json::json!(["kinect-pc", "ltc-reader", "mvs"])
    );
    let err = h.run_failing(h.flexrec().args([
        "device",
        "robot-pc",
        "--plan",
        "drop.json",
        "--domain",
        "drop-document-test",
    ]));
    assert!(
        err.contains("device robot-pc: not part of this drop session (its devices: kinect-pc, ltc-reader, mvs)")
            && !err.contains("robot-pc: device robot-pc"),
        "{err}"
    );
}

#[test]
fn a_session_that_does_not_fit_its_disk_is_refused_with_the_options_that_shrink_it() {
    let h = Harness::new("disk_space");
    // A 64 MiB filesystem of its own (tmpfs; needs root, as CI has).
    let mount = h.path("small-disk");
    std::fs::create_dir(&mount).expect("mkdir");
    let mounted = std::process::Command::new("mount")
        .args(["-t", "tmpfs", "-o", "size=64m", "tmpfs"])
        .arg(&mount)
        .status()
        .is_ok_and(|s| s.success());
    if !mounted {
        flexrec_integration::skip_unless_ci("disk_space", "mounting a tmpfs needs root");
        return;
    }
    struct Unmount(std::path::PathBuf);
    impl Drop for Unmount {
        fn drop(&mut self) {
            let _ = std::process::Command::new("umount").arg(&self.0).status();
        }
    }
    let _unmount = Unmount(mount.clone());
    let out = mount.join("s.mcap");
    let err = h.run_failing(
        h.flexrec()
            .args(["session", "--object", "sponge", "--sequences", "1", "-o"])
            .arg(&out),
    );
    for needle in [
        "the session needs about",
        "GB free",
        "--duration",
        "--sequences",
        "recorder/configs/small.toml",
    ] {
        assert!(err.contains(needle), "{needle} missing from: {err}");
    }
    assert!(!out.exists(), "a refused session writes no file");
    // The small configuration fits (its planned size is printed first).
    let out = h.run(
        h.flexrec()
            .args(["session", "--fast", "--duration", "1", "--config"])
            .arg(flexrec_integration::repo_file(
                "recorder/configs/small.toml",
            ))
            .arg("-o")
            .arg(mount.join("small.mcap")),
    );
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("planned file size about"),
        "no planned size printed"
    );
}
