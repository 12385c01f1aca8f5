//! The `flexrec` command line, run as a user runs it.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn flexrec() -> Command {
    Command::new(env!("CARGO_BIN_EXE_flexrec"))
}

/// Runs `cmd` and prints the command and its output, so a failure explains itself.
fn run(cmd: &mut Command) -> Output {
    let shown = format!("{cmd:?}");
    let out = cmd
        .output()
        .unwrap_or_else(|e| panic!("could not start {shown}: {e}"));
    eprintln!(
        "$ {shown}\n--- exit: {}\n--- stdout:\n{}\n--- stderr:\n{}",
        out.status,
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

fn sample() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../sample-logs/flexrec-sample.mcap")
}

#[test]
fn info_lists_every_sample_topic_with_type_count_and_rate() {
    let out = run(flexrec().arg("info").arg(sample()));
    assert!(out.status.success());
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(text.contains("profile:     ros2"));
    assert!(text.contains("TC 10:00:00:00"), "start timecode missing");
    for (topic, ty, count, rate) in
        flexrec_schemas::sample::SAMPLE_TOPICS
            .iter()
            .map(|(t, ty, hz)| {
                (
                    *t,
                    *ty,
                    if *hz == 0.0 {
                        1
                    } else {
                        (hz * 2.0).round() as u64
                    },
                    *hz,
                )
            })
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
        assert_eq!(cols[4], "0", "{line}: gaps");
    }
    assert!(text.contains("flexrec.session:") && text.contains("calibration.json"));
}

#[test]
fn info_json_is_machine_readable() {
    let out = run(flexrec().args(["info", "--json"]).arg(sample()));
    assert!(out.status.success());
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("valid JSON");
    assert_eq!(v["profile"], "ros2");
    assert_eq!(v["message_count"], 1423);
    assert_eq!(v["start_timecode"], "10:00:00:00");
    assert_eq!(
        v["topics"].as_array().unwrap().len(),
        flexrec_schemas::sample::SAMPLE_TOPICS.len()
    );
    assert_eq!(v["metadata"]["flexrec.session"]["object"], "sample_ball");
}

#[test]
fn info_on_a_truncated_file_explains_and_recover_fixes_it() {
    let dir = tempfile::tempdir().unwrap();
    let bytes = std::fs::read(sample()).unwrap();
    let cut = dir.path().join("cut.mcap");
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
    let out = run(flexrec().arg("info").arg(&cut));
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("cut.mcap") && err.contains("at byte") && err.contains("flexrec recover"),
        "{err}"
    );
    assert!(!err.contains("panicked"), "{err}");

    let fixed = dir.path().join("fixed.mcap");
    let out = run(flexrec().arg("recover").arg(&cut).arg("-o").arg(&fixed));
    assert!(out.status.success());
    let out = run(flexrec().args(["info", "--json"]).arg(&fixed));
    assert!(out.status.success());
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["finalized"], true);
    assert!(v["message_count"].as_u64().unwrap() > 100);
}

#[test]
fn info_on_a_missing_or_foreign_file_names_it() {
    let dir = tempfile::tempdir().unwrap();
    let junk = dir.path().join("notes.txt");
    std::fs::write(&junk, "hello").unwrap();
    for path in [junk, dir.path().join("absent.mcap")] {
        let out = run(flexrec().arg("info").arg(&path));
        assert!(!out.status.success());
        let err = String::from_utf8_lossy(&out.stderr);
        let name = path.file_name().unwrap().to_string_lossy().to_string();
        assert!(err.contains(&name) && !err.contains("panicked"), "{err}");
    }
}

#[test]
fn sample_log_regenerates_byte_for_byte() {
    let dir = tempfile::tempdir().unwrap();
    let out_path = dir.path().join("s.mcap");
    let out = run(flexrec().arg("sample-log").arg("-o").arg(&out_path));
    assert!(out.status.success());
    assert_eq!(
        std::fs::read(&out_path).unwrap(),
        std::fs::read(sample()).unwrap()
    );
}

#[test]
fn rrd_options_without_an_rrd_file_are_refused_with_the_fix() {
    for option in [
        &["--rrd-compression", "off"][..],
        &["--rrd-uncompressed"][..],
    ] {
        let out = run(flexrec()
            .arg("replay")
            .arg(sample())
            .arg("--connect")
            .arg("rerun+http://127.0.0.1:1/proxy")
            .args(option));
        assert!(!out.status.success(), "{option:?} accepted");
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(stderr.contains("give --rrd OUT.rrd"), "{stderr}");
    }
    let out = run(flexrec().arg("replay").arg(sample()).args([
        "--rrd",
        "x.rrd",
        "--rrd-compression",
        "zstd",
    ]));
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("auto, lz4 or off"));
}
