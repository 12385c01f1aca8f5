//! Outside readers (Python `mcap` + `mcap-ros2-support`, `rosbags`, the `rerun` CLI) open flexrec's
//! files and decode every message to the values flexrec wrote.
//!
//! The readers come from the virtualenv `.ci/setup` creates (`$FLEXREC_VENV`, default
//! `/var/tmp/flexrec-venv`).

use anyhow::{Context, Result, bail};
use flexrec_integration::{SMALL_RIG_TOML, flexrec_bin, session_lock, venv_tool};
use flexrec_schemas::RosMessage;
use flexrec_schemas::geometry_msgs::{Point, Vector3};
use flexrec_schemas::mcap_io::{McapWriter, Qos, TapRecord, WriterOptions};
use flexrec_schemas::std_msgs::Header;
use serde_json::Value;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::{Arc, Mutex};

fn checker() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("python/check_mcap.py")
}

/// Runs `cmd`; the printed output says everything needed to debug a failure.
fn run(cmd: &mut Command) -> Output {
    flexrec_integration::run_logged(cmd)
}

/// Replaces uint8[] payloads longer than 32 bytes by `sha256:<hex>`, as the checker does.
fn normalize(value: &mut Value) {
    use sha2::Digest;
    match value {
        Value::Object(map) => {
            for (key, v) in map.iter_mut() {
                if matches!(key.as_str(), "data" | "vertex_colors")
                    && let Value::Array(items) = v
                    && items.len() > 32
                {
                    let bytes: Vec<u8> = items
                        .iter()
                        .map(|b| b.as_u64().unwrap_or(0) as u8)
                        .collect();
                    *v = Value::String(format!("sha256:{:x}", sha2::Sha256::digest(&bytes)));
                } else {
                    normalize(v);
                }
            }
        }
        Value::Array(items) => items.iter_mut().for_each(normalize),
        _ => {}
    }
}

fn expected_line(r: TapRecord) -> String {
    let mut msg = r.value;
    normalize(&mut msg);
    serde_json::json!({
        "topic": r.topic, "type": r.type_name, "sequence": r.sequence,
        "log_time": r.log_time_ns, "publish_time": r.publish_time_ns, "msg": msg,
    })
    .to_string()
}

/// A tap collecting expected-value lines.
fn collector() -> (Arc<Mutex<Vec<String>>>, flexrec_schemas::mcap_io::Tap) {
    let lines = Arc::new(Mutex::new(Vec::new()));
    let sink = lines.clone();
    (
        lines,
        Box::new(move |r| sink.lock().expect("tap lock").push(expected_line(r))),
    )
}

fn write_expected(dir: &Path, lines: &[String]) -> Result<PathBuf> {
    let path = dir.join("expected.jsonl");
    let mut f = std::fs::File::create(&path)?;
    for l in lines {
        writeln!(f, "{l}")?;
    }
    Ok(path)
}

fn check(file: &Path, expected: &Path) -> Output {
    run(Command::new(venv_tool("python"))
        .arg(checker())
        .arg(file)
        .arg(expected))
}

fn sample_with_expected(dir: &Path) -> Result<(PathBuf, PathBuf)> {
    let file = dir.join("sample.mcap");
    let (lines, tap) = collector();
    let out = std::fs::File::create(&file)?;
    flexrec_schemas::sample::write_sample_tapped(std::io::BufWriter::new(out), Some(tap))?
        .flush()?;
    let expected = write_expected(dir, &lines.lock().expect("lock"))?;
    Ok((file, expected))
}

#[test]
fn python_readers_decode_every_sample_message_to_the_written_values() -> Result<()> {
    let dir = tempfile::tempdir()?;
    let (file, expected) = sample_with_expected(dir.path())?;
    let out = check(&file, &expected);
    assert!(
        out.status.success(),
        "outside readers disagree with flexrec (see output above)"
    );
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        stdout.contains("rosbags: 1423 messages decoded"),
        "{stdout}"
    );
    assert!(stdout.contains("OK: 1423 messages match"), "{stdout}");
    Ok(())
}

#[test]
fn committed_sample_log_is_what_the_generator_writes() -> Result<()> {
    let committed =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../sample-logs/flexrec-sample.mcap");
    let committed =
        std::fs::read(&committed).with_context(|| format!("reading {}", committed.display()))?;
    let regenerated =
        flexrec_schemas::sample::write_sample(std::io::Cursor::new(Vec::new()))?.into_inner();
    assert!(
        committed.len() < 5 << 20,
        "sample log is {} bytes, must stay under 5 MB",
        committed.len()
    );
    assert!(
        committed == regenerated,
        "sample-logs/flexrec-sample.mcap is stale: run `cargo run -p flexrec -- sample-log`"
    );
    Ok(())
}

/// `flexrec_msgs/Contact` with the force encoded as float32 instead of float64 (size changes).
#[derive(Debug, serde::Serialize, serde::Deserialize)]
struct ContactForceAsF32 {
    header: Header,
    in_contact: bool,
    point: Point,
    normal: Vector3,
    normal_force_n: f32,
}

impl RosMessage for ContactForceAsF32 {
    const TYPE_NAME: &'static str = "flexrec_msgs/msg/Contact";
}

/// `flexrec_msgs/Contact` with the force encoded as int64 (same size, wrong value).
#[derive(Debug, serde::Serialize, serde::Deserialize)]
struct ContactForceAsI64 {
    header: Header,
    in_contact: bool,
    point: Point,
    normal: Vector3,
    normal_force_n: i64,
}

impl RosMessage for ContactForceAsI64 {
    const TYPE_NAME: &'static str = "flexrec_msgs/msg/Contact";
}

/// Writes five contacts through `flip` (one field encoded wrongly), expects the right values.
fn write_flipped<M: RosMessage>(
    dir: &Path,
    flip: impl Fn(&flexrec_schemas::flexrec_msgs::Contact) -> M,
) -> Result<(PathBuf, PathBuf)> {
    let file = dir.join("flipped.mcap");
    let mut writer = McapWriter::create(&file, WriterOptions::new())?;
    let topic = writer.add_topic::<M>("/robot/contact", Qos::Reliable)?;
    let mut lines = Vec::new();
    for i in 0..5u32 {
        let right = flexrec_schemas::flexrec_msgs::Contact {
            header: Header::new(1_000 + i64::from(i), "world"),
            in_contact: true,
            point: Point {
                x: 0.1,
                y: 0.2,
                z: 0.3,
            },
            normal: Vector3 {
                x: 1.0,
                y: 0.0,
                z: 0.0,
            },
            normal_force_n: 2.5 + f64::from(i),
        };
        writer.write(&topic, 1_000 + u64::from(i), 7, &flip(&right))?;
        lines.push(expected_line(TapRecord {
            topic: "/robot/contact".into(),
            type_name: "flexrec_msgs/msg/Contact".into(),
            sequence: i,
            log_time_ns: 1_000 + u64::from(i),
            publish_time_ns: 7,
            value: serde_json::to_value(&right)?,
        }));
    }
    writer.finish()?;
    Ok((file, write_expected(dir, &lines)?))
}

#[test]
fn python_readers_catch_a_field_encoded_wrongly() -> Result<()> {
    let dir = tempfile::tempdir()?;
    let (file, expected) = write_flipped(dir.path(), |c| ContactForceAsF32 {
        header: c.header.clone(),
        in_contact: c.in_contact,
        point: c.point,
        normal: c.normal,
        normal_force_n: c.normal_force_n as f32,
    })?;
    let out = check(&file, &expected);
    let stderr = String::from_utf8_lossy(&out.stderr);
    if out.status.success() {
        bail!("the checker accepted a file whose normal_force_n is float32 instead of float64");
    }
    assert!(
        stderr.contains("mcap-ros2 /robot/contact#0: decoding"),
        "{stderr}"
    );
    assert!(
        stderr.contains("rosbags /robot/contact#0: decoding"),
        "{stderr}"
    );

    let (file, expected) = write_flipped(dir.path(), |c| ContactForceAsI64 {
        header: c.header.clone(),
        in_contact: c.in_contact,
        point: c.point,
        normal: c.normal,
        normal_force_n: c.normal_force_n as i64,
    })?;
    let out = check(&file, &expected);
    let stderr = String::from_utf8_lossy(&out.stderr);
    if out.status.success() {
        bail!("the checker accepted a file whose normal_force_n is int64 instead of float64");
    }
    assert!(
        stderr.contains("mcap-ros2 /robot/contact#0.normal_force_n:"),
        "{stderr}"
    );
    assert!(
        stderr.contains("rosbags /robot/contact#0.normal_force_n:"),
        "{stderr}"
    );
    Ok(())
}

#[test]
fn rerun_converts_the_sample_and_sees_images_pinholes_points_and_transforms() -> Result<()> {
    let dir = tempfile::tempdir()?;
    let (file, _) = sample_with_expected(dir.path())?;
    let rrd = dir.path().join("sample.rrd");
    let rerun = venv_tool("rerun");
    let out = run(Command::new(&rerun)
        .args(["mcap", "convert"])
        .arg(&file)
        .arg("-o")
        .arg(&rrd));
    assert!(out.status.success(), "rerun mcap convert failed");
    let out = run(Command::new(&rerun).args(["rrd", "verify"]).arg(&rrd));
    assert!(out.status.success(), "rerun rrd verify failed");
    let out = run(Command::new(&rerun).args(["rrd", "print"]).arg(&rrd));
    assert!(out.status.success(), "rerun rrd print failed");
    let printed = String::from_utf8_lossy(&out.stdout);
    for (archetype, entity) in [
        ("EncodedImage:blob", "/cam_color/image_raw/compressed"),
        ("Image:buffer", "/cam_rgbd/color/image_raw"),
        ("DepthImage:buffer", "/cam_depth/image_raw"),
        ("Pinhole:image", "/cam_color/camera_info"),
        ("Points3D:positions", "/cam_rgbd/depth/points"),
        ("Transform3D:translation", "/tf"),
    ] {
        assert!(
            printed.contains(archetype),
            "rerun shows no {archetype} (expected on {entity})"
        );
    }
    Ok(())
}

fn info_json(file: &Path) -> Value {
    let out = run(Command::new(flexrec_bin())
        .args(["info", "--json"])
        .arg(file));
    assert!(
        out.status.success(),
        "flexrec info failed on {}",
        file.display()
    );
    serde_json::from_slice(&out.stdout).expect("flexrec info --json prints JSON")
}

/// Nominal rate of a session topic, Hz.
fn nominal_rate(topic: &str) -> Option<f64> {
    match topic {
        "/tf_static" | "/flexrec/stream_status" => None,
        t if t.starts_with("/robot/") || t == "/tf" => Some(120.0),
        _ => Some(30.0),
    }
}

#[test]
fn a_short_session_records_every_stream_at_its_rate_and_opens_in_outside_readers() -> Result<()> {
    let _one = session_lock();
    let dir = tempfile::tempdir()?;
    let file = dir.path().join("session.mcap");
    let out = run(Command::new(flexrec_bin())
        .args([
            "session",
            "--object",
            "foam_dice",
            "--sequences",
            "1",
            "--duration",
            "3",
            "--seed",
            "7",
        ])
        .arg("-o")
        .arg(&file));
    assert!(out.status.success(), "flexrec session failed");
    let info = info_json(&file);
    assert_eq!(info["finalized"], true);
    let topics = info["topics"].as_array().expect("topics");
    assert!(topics.len() >= 27, "{} topics", topics.len());
    for t in topics {
        let name = t["topic"].as_str().unwrap_or_default();
        assert_eq!(t["sequence_gaps"], 0, "{name}: gaps");
        if let Some(rate) = nominal_rate(name) {
            let measured = t["rate_hz"].as_f64().unwrap_or(0.0);
            assert!(
                (measured - rate).abs() <= 0.02 * rate,
                "{name}: {measured} Hz, expected {rate} Hz +-2%"
            );
        }
    }
    let status = topics
        .iter()
        .find(|t| t["topic"] == "/flexrec/stream_status")
        .expect("StreamStatus topic");
    assert!(status["message_count"].as_u64().unwrap_or(0) >= 2);
    let final_status = info["metadata"]["flexrec.stream_status"]
        .as_object()
        .expect("final stream status");
    for (topic, line) in final_status {
        let line = line.as_str().unwrap_or_default();
        if topic.starts_with('/') {
            assert!(
                line.contains("gaps=0 transport_dropped=0 writer_dropped=0"),
                "{topic}: {line}"
            );
        }
    }
    assert!(
        info["attachments"]
            .as_array()
            .unwrap()
            .iter()
            .any(|a| a["name"] == "calibration.json")
    );
    assert_eq!(info["metadata"]["flexrec.session"]["object"], "foam_dice");

    // Outside readers decode every message.
    let out = run(Command::new(venv_tool("python")).arg(checker()).arg(&file));
    assert!(
        out.status.success(),
        "outside readers failed to decode the session"
    );
    let decoded: Value = serde_json::from_slice(&out.stdout)?;
    for t in topics {
        let name = t["topic"].as_str().unwrap_or_default();
        for reader in ["mcap_ros2", "rosbags"] {
            assert_eq!(
                decoded[reader][name], t["message_count"],
                "{reader} on {name}"
            );
        }
    }
    // rerun converts it and sees the cameras, images and clouds.
    let rrd = dir.path().join("session.rrd");
    let rerun = venv_tool("rerun");
    assert!(
        run(Command::new(&rerun)
            .args(["mcap", "convert"])
            .arg(&file)
            .arg("-o")
            .arg(&rrd))
        .status
        .success()
    );
    let out = run(Command::new(&rerun).args(["rrd", "print"]).arg(&rrd));
    let printed = String::from_utf8_lossy(&out.stdout);
    for archetype in [
        "EncodedImage:blob",
        "Image:buffer",
        "DepthImage:buffer",
        "Pinhole:image",
        "Transform3D:translation",
    ] {
        assert!(printed.contains(archetype), "rerun shows no {archetype}");
    }
    Ok(())
}

/// A configuration file in `dir` with the default rig's cameras shrunk (`SMALL_RIG_TOML`).
fn small_rig_config(dir: &Path) -> Result<PathBuf> {
    let config = dir.join("small.toml");
    std::fs::write(&config, SMALL_RIG_TOML)?;
    Ok(config)
}

fn wait_with_timeout(
    child: &mut std::process::Child,
    limit: std::time::Duration,
) -> std::process::ExitStatus {
    let start = std::time::Instant::now();
    loop {
        if let Some(status) = child.try_wait().expect("wait") {
            return status;
        }
        if start.elapsed() > limit {
            let _ = child.kill();
            panic!("process did not finish within {limit:?}");
        }
        std::thread::sleep(std::time::Duration::from_millis(100));
    }
}

#[test]
fn killing_a_device_keeps_the_recording_going_and_records_the_gap() -> Result<()> {
    let _one = session_lock();
    let dir = tempfile::tempdir()?;
    let file = dir.path().join("killed.mcap");
    // The rig's devices and rates with small images: a 16 s full-size session needs 3.5 GB of
    // disk, more than a CI machine's temporary directory may have.
    let config = small_rig_config(dir.path())?;
    let published = dir.path().join("published");
    let mut session = Command::new(flexrec_bin())
        .args(["session", "--config"])
        .arg(&config)
        .args(["--object", "sponge", "--sequences", "3", "--duration", "16"])
        .arg("--published-log")
        .arg(&published)
        .arg("-o")
        .arg(&file)
        .stdout(std::process::Stdio::null())
        .spawn()?;
    let pattern = format!("device kinect-pc --domain flexrec_{}_", session.id());
    // Let the Kinects stream for 2 s of lab time (60 frames), then kill the Kinect PC without
    // warning.
    flexrec_integration::wait_for_published(
        &published.join("kinect-pc.tsv"),
        "/kinect_0/rgb/image_raw/compressed",
        60,
        std::time::Duration::from_secs(120),
    );
    let killed = run(Command::new("pkill").args(["-KILL", "-f", &pattern]));
    assert!(
        killed.status.success(),
        "no kinect-pc process matched {pattern}"
    );
    let status = wait_with_timeout(&mut session, std::time::Duration::from_secs(180));
    // A device died: the session says so in its exit status, and the file is still valid.
    assert_eq!(status.code(), Some(1), "session exited with {status}");
    let info = info_json(&file);
    assert_eq!(info["finalized"], true);
    let status = info["metadata"]["flexrec.stream_status"]
        .as_object()
        .expect("final status");
    assert!(
        status.keys().any(|k| k.starts_with("died.kinect-pc")),
        "death not recorded: {status:?}"
    );
    let count = |topic: &str| {
        info["topics"]
            .as_array()
            .unwrap()
            .iter()
            .find(|t| t["topic"] == topic)
            .map(|t| t["message_count"].as_u64().unwrap())
            .unwrap_or(0)
    };
    // The capture system and the robot PC run to the end (120 Hz against 30 Hz), the Kinects stop.
    let (kinect, mvs, robot) = (
        count("/kinect_0/rgb/image_raw/compressed"),
        count("/mvs/mesh"),
        count("/robot/ee_pose"),
    );
    assert!(
        mvs > 300,
        "the capture system should run to the end, got {mvs} frames"
    );
    assert!(
        robot.abs_diff(4 * mvs) <= 8,
        "robot {robot} samples against {mvs} capture frames"
    );
    assert!(
        kinect > 0 && kinect + 30 < mvs,
        "the Kinect streams should stop early: {kinect} of {mvs} frames"
    );
    Ok(())
}

#[test]
fn sigint_to_the_session_leaves_a_finalized_file() -> Result<()> {
    let _one = session_lock();
    let dir = tempfile::tempdir()?;
    let file = dir.path().join("interrupted.mcap");
    let config = small_rig_config(dir.path())?;
    let mut session = Command::new(flexrec_bin())
        .args(["session", "--config"])
        .arg(&config)
        .args(["--object", "plush_moon", "--sequences", "2"])
        .arg("--published-log")
        .arg(dir.path().join("published"))
        .arg("-o")
        .arg(&file)
        .stdout(std::process::Stdio::piped())
        .spawn()?;
    // Interrupt once the robot PC has streamed 3 s of lab time (360 poses), whatever the load.
    flexrec_integration::wait_for_published(
        &dir.path().join("published/robot-pc.tsv"),
        "/robot/ee_pose",
        360,
        std::time::Duration::from_secs(120),
    );
    assert!(
        run(Command::new("kill").args(["-INT", &session.id().to_string()]))
            .status
            .success()
    );
    let status = wait_with_timeout(&mut session, std::time::Duration::from_secs(60));
    let mut printed = String::new();
    std::io::Read::read_to_string(&mut session.stdout.take().expect("stdout"), &mut printed)?;
    eprintln!("--- session stdout:\n{printed}");
    assert!(
        status.success(),
        "session exited with {status} after SIGINT"
    );
    // The closing line counts the lab time recorded up to the stop, not the planned 14.8 s.
    let line = printed
        .lines()
        .find(|l| l.starts_with("real time:"))
        .expect("the session prints its real-time factor");
    let lab_s: f64 = line
        .split('(')
        .nth(1)
        .and_then(|r| r.split(" s of lab time").next())
        .and_then(|v| v.parse().ok())
        .unwrap_or_else(|| panic!("no lab time in {line:?}"));
    assert!(lab_s > 1.0 && lab_s < 12.0, "{line}");
    let info = info_json(&file);
    assert_eq!(info["finalized"], true);
    assert_eq!(
        info["metadata"]["flexrec.stream_status"]["interrupted"],
        "true"
    );
    assert!(info["message_count"].as_u64().unwrap() > 100);
    // No device process outlives the session.
    let left = Command::new("pgrep")
        .args(["-f", &format!("--domain flexrec_{}_", session.id())])
        .output()?;
    assert!(
        !left.status.success(),
        "device processes outlived the session: {}",
        String::from_utf8_lossy(&left.stdout)
    );
    Ok(())
}

/// `flexrec align`: Kinect clocks from the sync screen, checked against the simulator's truth.
mod align {
    use super::*;
    use flexrec_schemas::flexrec_msgs::Scalars;
    use flexrec_schemas::mcap_io::{
        ALIGNMENT_METADATA, Attachment, FileEvent, McapReader, ReadFilter,
    };
    use flexrec_schemas::sensor_msgs::{CameraInfo, CompressedImage};
    use flexrec_schemas::topics::ALIGNMENT_RESIDUALS;
    use std::collections::HashMap;

    /// Records a 2 s session with a known Kinect clock error; returns (file, truth JSON).
    fn record(dir: &Path, offset_s: &str, drift_ppm: &str) -> (PathBuf, Value) {
        let file = dir.join("in.mcap");
        let truth = dir.join("truth.json");
        let out = run(Command::new(flexrec_bin())
            .args([
                "session",
                "--object",
                "sponge",
                "--sequences",
                "1",
                "--duration",
                "2",
                "--fast",
            ])
            .args([
                "--kinect-clock-offset",
                offset_s,
                "--kinect-clock-drift-ppm",
                drift_ppm,
            ])
            .arg("--truth")
            .arg(&truth)
            .arg("-o")
            .arg(&file));
        assert!(out.status.success(), "flexrec session failed");
        let t: Value =
            serde_json::from_slice(&std::fs::read(&truth).expect("truth")).expect("truth JSON");
        (file, t)
    }

    /// `flexrec align INPUT -o OUTPUT --json`: its report.
    fn align_json(input: &Path, output: &Path) -> Result<Value> {
        let out = run(Command::new(flexrec_bin())
            .arg("align")
            .arg(input)
            .arg("-o")
            .arg(output)
            .arg("--json"));
        assert!(out.status.success(), "flexrec align failed");
        Ok(serde_json::from_slice(&out.stdout)?)
    }

    /// True mid-exposure LTC of each Kinect colour frame, by its device timestamp.
    fn kinect_truth(truth: &Value) -> HashMap<i64, i64> {
        let worlds = truth.as_array().expect("truth is a list of sequences");
        let mut out = HashMap::new();
        for w in worlds {
            for f in w["frames"].as_array().expect("frames") {
                let cam = f["camera"].as_str().unwrap_or("");
                if cam.starts_with("Kinect") && f["stream"] == "Color" {
                    out.insert(
                        f["device_timestamp_ns"].as_i64().expect("device ts"),
                        f["mid_exposure_ltc_ns"].as_i64().expect("mid"),
                    );
                }
            }
        }
        out
    }

    /// A lab monitor is no LTC-locked 240 Hz panel: at 144 Hz on its own clock (80 ppm fast),
    /// with its own phase, latency, jitter and a latency prediction by the screen program, the
    /// aligner fits the display's refresh timeline from the capture-system frames and still
    /// places every Kinect frame on its true LTC instant.
    #[test]
    fn a_free_running_144_hz_display_is_fitted_and_the_kinect_frames_land_on_their_true_instants()
    -> Result<()> {
        let dir = tempfile::tempdir()?;
        let config = dir.path().join("screen.toml");
        std::fs::write(
            &config,
            "[session]\nobject = \"sponge\"\nsequences = 1\nduration_s = 3.0\n\
             kinect_clock_offset_s = -2.4\nkinect_clock_drift_ppm = -180.0\n\
             [screen]\nrefresh_hz = 144\nclock_ppm = 80.0\nphase = 0.37\nlatency_ms = 18.0\n\
             predicted_latency_ms = 11.0\njitter_us = 30\n",
        )?;
        let (input, truth_path) = (dir.path().join("in.mcap"), dir.path().join("truth.json"));
        let out = run(Command::new(flexrec_bin())
            .args(["session", "--fast", "--config"])
            .arg(&config)
            .arg("--truth")
            .arg(&truth_path)
            .arg("-o")
            .arg(&input));
        assert!(out.status.success(), "flexrec session failed");
        let truth: Value = serde_json::from_slice(&std::fs::read(&truth_path)?)?;
        // The recording says what the screen program knows: the marker rate and its prediction,
        // not the display's true clock.
        let calibration = McapReader::open(&input)?
            .attachment("calibration.json")?
            .context("calibration.json attachment")?;
        let calibration: Value = serde_json::from_slice(&calibration.data)?;
        let screen = &calibration["sync_screen"];
        assert_eq!(screen["marker_rate_hz"], 144, "{screen}");
        assert_eq!(screen["predicted_latency_ms"], 11.0, "{screen}");
        assert!(screen.get("clock_ppm").is_none(), "{screen}");

        let output = dir.path().join("out.mcap");
        let report = align_json(&input, &output)?;
        assert_eq!(report["marker_rate_hz"], 144, "{report}");
        assert_eq!(
            report["display_delay_method"], "display-timeline",
            "{report}"
        );
        let tl = &report["display_timeline"];
        let ppm = tl["refresh_ppm"].as_f64().context("refresh_ppm")?;
        assert!(
            (ppm - 80.0).abs() < 10.0,
            "display clock {ppm} ppm, truly 80: {tl}"
        );
        assert_eq!(report["method"], "sub-frame", "{report}");
        let drift = report["drift_ppm"].as_f64().context("drift_ppm")?;
        assert!((drift + 180.0).abs() < 10.0, "drift {drift} ppm: {report}");

        let truth_by_device = kinect_truth(&truth);
        let mut errors_ns = Vec::new();
        for m in McapReader::open(&output)?.messages(ReadFilter::new())? {
            let m = m?;
            if m.channel.topic.starts_with("/kinect_")
                && m.channel.topic.ends_with("/rgb/image_raw/compressed")
            {
                let mid = truth_by_device
                    .get(&(m.publish_time_ns as i64))
                    .context("raw Kinect time not in the truth")?;
                errors_ns.push((m.log_time_ns as i64 - mid).abs());
            }
        }
        errors_ns.sort_unstable();
        assert!(
            errors_ns.len() >= 150,
            "{} Kinect colour frames",
            errors_ns.len()
        );
        let (median, worst) = (
            errors_ns[errors_ns.len() / 2],
            errors_ns[errors_ns.len() - 1],
        );
        assert!(
            median < 300_000 && worst < 1_000_000,
            "Kinect frame errors: median {median} ns, worst {worst} ns: {report}"
        );
        Ok(())
    }

    #[test]
    fn aligned_kinect_frames_land_on_their_true_ltc_instants_and_the_rest_is_copied() -> Result<()>
    {
        let dir = tempfile::tempdir()?;
        let (input, truth) = record(dir.path(), "1.75", "320");
        let recorded = info_json(&input);
        assert!(
            recorded["topics"]
                .as_array()
                .expect("topics")
                .iter()
                .any(|t| t["topic"] == "/kinect_0/rgb/image_raw/compressed"),
            "the session recorded no Kinect colour frames"
        );
        let before = std::fs::read(&input)?;
        let output = dir.path().join("out.mcap");
        let report = align_json(&input, &output)?;
        assert_eq!(std::fs::read(&input)?, before, "the input must not change");
        // The residual plot next to the output, read by Pillow: its title, axis labels (with
        // units), legend and the fit's numbers are drawn where the layout puts them.
        let png = output.with_extension("align.png");
        assert!(png.exists(), "residual plot next to the output");
        let out = run(Command::new(venv_tool("python"))
            .arg(Path::new(env!("CARGO_MANIFEST_DIR")).join("python/png_ink.py"))
            .arg(&png)
            .args([
                "title=0.2,0.0,0.8,0.07",
                "x_label=0.35,0.92,0.65,0.98",
                "y_label=0.0,0.2,0.03,0.8",
                "fit_numbers=0.73,0.1,0.98,0.26",
                "legend=0.08,0.8,0.36,0.88",
                "plot_area=0.3,0.3,0.6,0.6",
            ]));
        let ink: Value = serde_json::from_slice(&out.stdout)?;
        assert_eq!(
            (ink["width"].as_u64(), ink["height"].as_u64()),
            (Some(1400), Some(650))
        );
        for region in ["title", "x_label", "y_label", "fit_numbers", "legend"] {
            let share = ink["share"][region].as_f64().unwrap_or(0.0);
            assert!(share > 0.003, "no text drawn in the plot's {region}: {ink}");
        }

        // Offset and drift against the truth, within the reported 95% intervals.
        let clock = &truth[0]["clocks"]["kinect_clock"];
        let true_offset_s = clock["offset_ns"].as_f64().expect("offset") * 1e-9;
        let ci = report["offset_ci95_s"].as_array().expect("ci");
        let (lo, hi) = (ci[0].as_f64().unwrap(), ci[1].as_f64().unwrap());
        assert!(
            lo <= true_offset_s && true_offset_s <= hi,
            "offset {true_offset_s} outside [{lo}, {hi}]"
        );
        let offset_s = report["offset_s"].as_f64().unwrap();
        assert!(
            (offset_s - true_offset_s).abs() < 0.013,
            "offset {offset_s} vs {true_offset_s}"
        );
        // The screen's sub-frame marker changes at every 240 Hz refresh: every Kinect exposure
        // (8 ms) spans a change, so the fit is always sub-frame.
        assert_eq!(report["method"], "sub-frame", "{report}");
        let drift = report["drift_ppm"].as_f64().unwrap();
        assert!((drift - 320.0).abs() < 10.0, "drift {drift}");

        // Every Kinect colour frame: log time = header stamp = LTC near the truth; raw time kept.
        let truth_by_device = kinect_truth(&truth);
        let reader = McapReader::open(&output)?;
        let mut checked = 0;
        let mut worst_ns = 0i64;
        for m in reader.messages(ReadFilter::new())? {
            let m = m?;
            let topic = m.channel.topic.clone();
            if topic.starts_with("/kinect_") && topic.ends_with("/rgb/image_raw/compressed") {
                let img: CompressedImage = m.decode()?;
                assert_eq!(
                    img.header.stamp.to_ns() as u64,
                    m.log_time_ns,
                    "{topic}: stamp = log time"
                );
                let mid = truth_by_device
                    .get(&(m.publish_time_ns as i64))
                    .with_context(|| {
                        format!(
                            "{topic}: raw Kinect time {} not in the truth",
                            m.publish_time_ns
                        )
                    })?;
                worst_ns = worst_ns.max((m.log_time_ns as i64 - mid).abs());
                checked += 1;
            } else if topic.starts_with("/kinect_") && topic.ends_with("camera_info") {
                let info: CameraInfo = m.decode()?;
                assert_eq!(
                    info.header.stamp.to_ns() as u64,
                    m.log_time_ns,
                    "{topic}: stamp = log time"
                );
            }
        }
        assert!(checked >= 100, "{checked} Kinect colour frames");
        let bound_ns = 500_000;
        assert!(
            worst_ns < bound_ns,
            "worst Kinect frame error {worst_ns} ns ({})",
            report["method"]
        );

        // Everything else is unchanged: same topics and counts, plus the residuals topic and the
        // alignment record.
        let (a, b) = (info_json(&input), info_json(&output));
        let counts = |v: &Value| -> Vec<(String, u64)> {
            v["topics"]
                .as_array()
                .unwrap()
                .iter()
                .map(|t| {
                    (
                        t["topic"].as_str().unwrap_or("").to_string(),
                        t["message_count"].as_u64().unwrap_or(0),
                    )
                })
                .collect()
        };
        let residual_count = report["frames_decoded"].as_u64().expect("frames_decoded");
        let mut expected = counts(&a);
        expected.push((ALIGNMENT_RESIDUALS.name().to_string(), residual_count));
        let mut got = counts(&b);
        expected.sort();
        got.sort();
        assert_eq!(got, expected);

        // The residuals topic holds the fit: its inlier RMS is the reported one.
        let mut sum_sq = 0.0;
        let mut inliers = 0u32;
        let mut cameras = std::collections::BTreeSet::new();
        for m in McapReader::open(&output)?
            .messages(ReadFilter::new().topics([ALIGNMENT_RESIDUALS.name()]))?
        {
            let m = m?;
            let s: Scalars = m.decode()?;
            assert_eq!(s.header.stamp.to_ns() as u64, m.log_time_ns);
            cameras.insert(s.header.frame_id.clone());
            if s.get("inlier") == Some(1.0) {
                let r = s.get("residual_ms").context("residual_ms")?;
                sum_sq += r * r;
                inliers += 1;
            }
        }
        let rms = (sum_sq / inliers.max(1) as f64).sqrt();
        let reported = report["residual_rms_ms"].as_f64().expect("residual_rms_ms");
        assert!(
            (rms - reported).abs() <= 0.01 * reported + 1e-6,
            "residual RMS {rms} ms from the topic, {reported} ms reported"
        );
        assert_eq!(
            cameras.into_iter().collect::<Vec<_>>(),
            ["kinect_0", "kinect_1"]
        );

        // Replay shows the residuals and where the screen is in each static colour camera.
        let rrd = dir.path().join("aligned.rrd");
        let out = run(Command::new(flexrec_bin())
            .arg("replay")
            .arg(&output)
            .arg("--rrd")
            .arg(&rrd)
            .arg("--no-clouds"));
        assert!(out.status.success(), "replay of the aligned file failed");
        let printed = run(Command::new(venv_tool("rerun"))
            .args(["rrd", "print"])
            .arg(&rrd));
        assert!(printed.status.success());
        let printed = String::from_utf8_lossy(&printed.stdout);
        for entity in [
            "/plots/alignment/kinect_0/residual_ms",
            "/plots/alignment/kinect_1/residual_ms",
            "/world/kinect_0_color_optical/image/sync_screen",
            "/world/kinect_1_color_optical/image/sync_screen",
            "/session/flexrec.alignment",
        ] {
            assert!(printed.contains(entity), "rerun shows no {entity}");
        }
        let mut found = None;
        for ev in McapReader::open(&output)?.events()? {
            if let FileEvent::Metadata { name, values } = ev?
                && name == ALIGNMENT_METADATA
            {
                found = Some(values);
            }
        }
        let md = found.context("flexrec.alignment record")?;
        for key in [
            "offset_s",
            "drift_ppm",
            "offset_sigma_s",
            "residual_rms_ms",
            "inlier_share",
            "frames_used",
            "method_version",
        ] {
            assert!(md.contains_key(key), "alignment record lacks {key}");
        }

        // Aligning the aligned file is refused and writes nothing.
        let again = dir.path().join("again.mcap");
        let out = run(Command::new(flexrec_bin())
            .arg("align")
            .arg(&output)
            .arg("-o")
            .arg(&again));
        assert!(!out.status.success());
        assert!(String::from_utf8_lossy(&out.stderr).contains("already aligned"));
        assert!(!again.exists());

        // A file without Kinect streams (but with the calibration) is a clear error.
        let mut calibration = None;
        for ev in McapReader::open(&input)?.events()? {
            if let FileEvent::Attachment(a) = ev?
                && a.name == "calibration.json"
            {
                calibration = Some(a);
            }
        }
        let calibration: Attachment = calibration.context("calibration attachment")?;
        let bare = dir.path().join("bare.mcap");
        let mut w = McapWriter::create(&bare, WriterOptions::default())?;
        let topic = w.add_topic::<Point>("/probe/point", Qos::Reliable)?;
        w.write(
            &topic,
            1_000,
            1_000,
            &Point {
                x: 1.0,
                y: 2.0,
                z: 3.0,
            },
        )?;
        w.attach(&calibration)?;
        w.finish()?;
        let none = dir.path().join("none.mcap");
        let out = run(Command::new(flexrec_bin())
            .arg("align")
            .arg(&bare)
            .arg("-o")
            .arg(&none));
        assert!(!out.status.success());
        assert!(String::from_utf8_lossy(&out.stderr).contains("no Kinect colour stream"));
        assert!(!none.exists());
        Ok(())
    }
}

#[test]
fn a_config_file_selects_devices_and_writer_and_bad_keys_are_named() -> Result<()> {
    let dir = tempfile::tempdir()?;
    let config = dir.path().join("lab.toml");
    std::fs::write(
        &config,
        "[session]\nobject = \"foam_dice\"\nsequences = 1\nduration_s = 1.5\n[devices]\nmvs = false\nkinect_pc = false\n[writer]\ncompression = \"zstd\"\ncompression_raw_image = \"lz4\"\ncompression_depth = \"none\"\nchunk_size_mib = 2\n[cameras.d405_0]\nwidth = 424\nheight = 240\nrate_hz = 15\n",
    )?;
    let file = dir.path().join("configured.mcap");
    let out = run(Command::new(flexrec_bin())
        .args(["session", "--fast", "--config"])
        .arg(&config)
        .arg("-o")
        .arg(&file));
    assert!(out.status.success(), "session with a config file failed");
    let info = info_json(&file);
    let topics: Vec<&str> = info["topics"]
        .as_array()
        .unwrap()
        .iter()
        .filter_map(|t| t["topic"].as_str())
        .collect();
    assert!(
        topics.contains(&"/robot/ee_pose") && topics.contains(&"/ltc/timecode"),
        "{topics:?}"
    );
    assert!(
        !topics
            .iter()
            .any(|t| t.starts_with("/mvs") || t.starts_with("/kinect")),
        "{topics:?}"
    );
    assert_eq!(info["metadata"]["flexrec.session"]["object"], "foam_dice");
    // As fast as possible, every stream still arrives complete (1.5 s of lab time).
    let count = |topic: &str| {
        info["topics"]
            .as_array()
            .unwrap()
            .iter()
            .find(|t| t["topic"] == topic)
            .and_then(|t| t["message_count"].as_u64())
            .unwrap_or(0)
    };
    assert_eq!(count("/ltc/timecode"), 45, "timecode frames");
    assert_eq!(count("/robot/ee_pose"), 180, "robot samples");
    assert_eq!(count("/d405_1/color/image_raw"), 45, "D405 frames at 30 Hz");
    // d405_0 runs at 15 Hz and 424x240 as configured: every other frame, scaled intrinsics.
    assert_eq!(count("/d405_0/color/image_raw"), 23, "D405 frames at 15 Hz");
    let reader = flexrec_schemas::mcap_io::McapReader::open(&file)?;
    for m in reader.typed::<flexrec_schemas::sensor_msgs::Image>("/d405_0/color/image_raw")? {
        let (_, image) = m?;
        assert_eq!((image.width, image.height), (424, 240));
        assert_eq!(image.data.len(), 424 * 240 * 3);
    }
    for m in
        reader.typed::<flexrec_schemas::sensor_msgs::CameraInfo>("/d405_0/color/camera_info")?
    {
        let (_, info) = m?;
        assert_eq!((info.width, info.height), (424, 240));
        assert!((info.k[0] - 432.5 * 0.5).abs() < 1e-6, "fx {}", info.k[0]);
    }
    // The outside reader (CRCs checked) sees each class in chunks of its configured compression:
    // raw colour lz4, depth uncompressed, the rest zstd.
    let script = [
        "import sys, json, collections",
        "from mcap.reader import make_reader",
        "from mcap.stream_reader import StreamReader",
        "from mcap.records import Chunk, MessageIndex",
        "topics = {c.id: c.topic for c in make_reader(open(sys.argv[1], 'rb'), validate_crcs=True).get_summary().channels.values()}",
        "seen = collections.defaultdict(set); last = None",
        "for r in StreamReader(open(sys.argv[1], 'rb'), emit_chunks=True, validate_crcs=True).records:",
        "    if isinstance(r, Chunk): last = r.compression",
        "    elif isinstance(r, MessageIndex): seen[topics[r.channel_id]].add(last)",
        "print(json.dumps({t: sorted(c) for t, c in seen.items()}))",
    ]
    .join("\n");
    let out = run(Command::new(venv_tool("python"))
        .args(["-c", &script])
        .arg(&file));
    assert!(
        out.status.success(),
        "outside reader failed on the per-class chunks"
    );
    let by_topic: Value = serde_json::from_slice(&out.stdout)?;
    assert_eq!(
        by_topic["/d405_0/color/image_raw"],
        serde_json::json!(["lz4"])
    );
    assert_eq!(
        by_topic["/d405_1/depth/image_rect_raw"],
        serde_json::json!([""])
    );
    assert_eq!(by_topic["/robot/ee_pose"], serde_json::json!(["zstd"]));
    assert_eq!(
        by_topic["/d405_0/color/camera_info"],
        serde_json::json!(["zstd"])
    );
    // Every message decodes in the outside readers.
    let out = run(Command::new(venv_tool("python")).arg(checker()).arg(&file));
    assert!(
        out.status.success(),
        "outside readers failed to decode the configured session"
    );

    std::fs::write(&config, "[session]\nobjekt = \"foam_dice\"\n")?;
    let out = run(Command::new(flexrec_bin())
        .args(["session", "--config"])
        .arg(&config));
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("lab.toml") && err.contains("objekt") && !err.contains("panicked"),
        "{err}"
    );
    for (bad, key) in [
        (
            "[cameras.d405_0]\nrate_hz = 7\n",
            "[cameras.d405_0] rate_hz",
        ),
        ("[cameras.kinect_9]\nwidth = 640\n", "[cameras.kinect_9]"),
        (
            "[cameras.mvs_0]\ndepth_width = 640\n",
            "[cameras.mvs_0] depth_width",
        ),
        (
            "[cameras.kinect_0]\nheight = 5\n",
            "[cameras.kinect_0] height",
        ),
    ] {
        std::fs::write(&config, bad)?;
        let out = run(Command::new(flexrec_bin())
            .args(["session", "--config"])
            .arg(&config)
            .arg("-o")
            .arg(dir.path().join("never.mcap")));
        assert!(!out.status.success(), "{bad} accepted");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(
            err.contains(key) && !err.contains("panicked"),
            "{bad}: {err}"
        );
    }
    Ok(())
}

/// Both protocols as whole sessions: every object dropped, one object of each shape class poked,
/// each file read back by the outside readers; a drop file aligned and replayed into rerun.
mod protocols {
    use flexrec_integration::{Harness, SMALL_RIG_TOML, repo_file, session_lock};
    use serde_json::Value;
    use std::path::Path;

    /// Nominal release height of a drop (the lowest point above the support), m.
    const DROP_HEIGHT_M: f64 = 2.0;

    /// Every object of the table with its shape class (`D`, `DxH`, `L`, `LxWxH`).
    fn objects() -> Vec<(String, String)> {
        let csv = repo_file("recorder/sim/data/pokeflex_objects.csv");
        let text = std::fs::read_to_string(&csv).expect("the object table");
        text.lines()
            .filter(|l| !l.starts_with('#') && !l.starts_with("name,"))
            .filter_map(|l| {
                let mut f = l.split(',');
                Some((f.next()?.to_string(), f.nth(1)?.to_string()))
            })
            .collect()
    }

    fn info(h: &Harness, file: &str) -> Value {
        let out = h.run(h.flexrec().args(["info", "--json", file]));
        serde_json::from_slice(&out.stdout).expect("flexrec info --json prints JSON")
    }

    fn topic<'a>(info: &'a Value, name: &str) -> Option<&'a Value> {
        info["topics"]
            .as_array()
            .and_then(|t| t.iter().find(|t| t["topic"] == name))
    }

    /// The outside readers decode every message of `file`: their counts per topic equal
    /// `flexrec info`'s.
    fn outside_readers_decode_all(h: &Harness, file: &str, info: &Value) {
        let out = h.run(
            h.python()
                .arg(Path::new(env!("CARGO_MANIFEST_DIR")).join("python/check_mcap.py"))
                .arg(file),
        );
        let decoded: Value = serde_json::from_slice(&out.stdout).expect("checker JSON");
        for t in info["topics"].as_array().expect("topics") {
            let name = t["topic"].as_str().unwrap_or_default();
            for reader in ["mcap_ros2", "rosbags"] {
                assert_eq!(
                    decoded[reader][name], t["message_count"],
                    "{file}: {reader} on {name}"
                );
            }
        }
    }

    /// A clean finished session: finalized, no gaps and no drops on any stream.
    fn assert_clean(file: &str, info: &Value) {
        assert_eq!(info["finalized"], true, "{file}");
        for t in info["topics"].as_array().expect("topics") {
            assert_eq!(t["sequence_gaps"], 0, "{file}: {} gaps", t["topic"]);
        }
        for (topic, line) in info["metadata"]["flexrec.stream_status"]
            .as_object()
            .expect("final stream status")
        {
            let line = line.as_str().unwrap_or_default();
            if topic.starts_with('/') {
                assert!(
                    line.contains("gaps=0 transport_dropped=0 writer_dropped=0"),
                    "{file}: {topic}: {line}"
                );
            }
        }
    }

    #[test]
    fn every_object_drops_in_a_session_without_a_robot_and_its_mesh_falls_and_rests() {
        let h = Harness::new("drop_matrix");
        let _one = session_lock();
        std::fs::write(
            h.path("small.toml"),
            format!("[session]\nsequences = 1\n{SMALL_RIG_TOML}"),
        )
        .expect("write config");
        let objects = objects();
        assert_eq!(objects.len(), 18, "the object table");
        for (object, shape) in &objects {
            let file = format!("{object}.mcap");
            let out = h.run(h.flexrec().args([
                "session",
                "--fast",
                "--config",
                "small.toml",
                "--protocol",
                "drop",
                "--object",
                object,
                "-o",
                &file,
            ]));
            let stderr = String::from_utf8_lossy(&out.stderr);
            assert!(
                stderr.contains("robot PC and its eye-in-hand D405s are not started"),
                "{object}: the session says why the robot PC is absent"
            );
            let info = info(&h, &file);
            assert_clean(&file, &info);
            let session = &info["metadata"]["flexrec.session"];
            assert_eq!(session["protocol"], "drop", "{object}");
            assert_eq!(session["devices"], "kinect-pc,ltc-reader,mvs", "{object}");
            let names: Vec<&str> = info["topics"]
                .as_array()
                .expect("topics")
                .iter()
                .filter_map(|t| t["topic"].as_str())
                .collect();
            assert!(
                !names
                    .iter()
                    .any(|t| t.starts_with("/robot") || t.starts_with("/d405") || *t == "/tf"),
                "{object} ({shape}): a drop records no robot streams: {names:?}"
            );
            for t in [
                "/mvs/mesh",
                "/mvs_0/image_raw/compressed",
                "/kinect_0/rgb/image_raw/compressed",
                "/kinect_1/depth/image_raw",
                "/ltc/timecode",
            ] {
                assert!(names.contains(&t), "{object}: no {t} in {names:?}");
            }
            // The capture system at 60 Hz; the Kinects and the LTC reader at 30 Hz.
            for (t, hz) in [
                ("/mvs/mesh", 60.0),
                ("/mvs_1/image_raw/compressed", 60.0),
                ("/kinect_0/rgb/image_raw/compressed", 30.0),
                ("/ltc/timecode", 30.0),
            ] {
                let rate = topic(&info, t).expect(t)["rate_hz"].as_f64().unwrap_or(0.0);
                assert!((rate - hz).abs() < 0.02 * hz, "{object}: {t} at {rate} Hz");
            }

            // The ground-truth mesh, read by an outside reader: 60 Hz, its lowest point falls by
            // the drop height onto the support and rests there.
            let out = h.run(
                h.python()
                    .arg(Path::new(env!("CARGO_MANIFEST_DIR")).join("python/mesh_heights.py"))
                    .arg(&file),
            );
            let m: Value = serde_json::from_slice(&out.stdout).expect("mesh_heights JSON");
            let z: Vec<f64> = m["lowest_z_m"]
                .as_array()
                .expect("heights")
                .iter()
                .filter_map(Value::as_f64)
                .collect();
            let interval = m["median_interval_ms"].as_f64().unwrap_or(0.0);
            assert!(
                (interval - 1000.0 / 60.0).abs() < 0.05,
                "{object}: mesh every {interval} ms"
            );
            assert!(z.len() >= 100, "{object}: {} meshes", z.len());
            let start = z[0];
            let lowest = z.iter().copied().fold(f64::INFINITY, f64::min);
            let tail = &z[z.len() - 10..];
            let (tail_min, tail_max) = tail
                .iter()
                .fold((f64::INFINITY, f64::NEG_INFINITY), |a, v| {
                    (a.0.min(*v), a.1.max(*v))
                });
            h.note(format!(
                "{object}: lowest point {start:.3} m at the start, {lowest:.4} m lowest, last ten {tail_min:.4}..{tail_max:.4} m"
            ));
            assert!(
                (start - lowest - DROP_HEIGHT_M).abs() < 0.1 * DROP_HEIGHT_M,
                "{object}: fell {:.3} m, expected about {DROP_HEIGHT_M} m",
                start - lowest
            );
            assert!(
                tail_max - tail_min < 0.002 && tail_max.abs() < 0.01,
                "{object}: not at rest on the support at the end: {tail:?}"
            );
            outside_readers_decode_all(&h, &file, &info);
            std::fs::remove_file(h.path(&file)).expect("remove");
        }
    }

    #[test]
    fn poke_sessions_of_each_shape_class_record_the_robot_and_a_drop_file_aligns_and_replays() {
        let h = Harness::new("protocol_flow");
        let _one = session_lock();
        std::fs::write(
            h.path("small.toml"),
            format!("[session]\nsequences = 1\n{SMALL_RIG_TOML}"),
        )
        .expect("write config");
        let objects = objects();
        let mut classes = std::collections::BTreeSet::new();
        for (object, shape) in &objects {
            if !classes.insert(shape.clone()) {
                continue;
            }
            let file = format!("poke-{object}.mcap");
            h.run(h.flexrec().args([
                "session",
                "--fast",
                "--config",
                "small.toml",
                "--object",
                object,
                "--duration",
                "1.5",
                "-o",
                &file,
            ]));
            let info = info(&h, &file);
            assert_clean(&file, &info);
            assert_eq!(
                info["metadata"]["flexrec.session"]["devices"], "robot-pc,kinect-pc,ltc-reader,mvs",
                "{object}"
            );
            for (t, hz) in [
                ("/robot/wrench", 120.0),
                ("/robot/ee_pose", 120.0),
                ("/d405_0/color/image_raw", 30.0),
                ("/mvs/mesh", 30.0),
            ] {
                let rate = topic(&info, t).expect(t)["rate_hz"].as_f64().unwrap_or(0.0);
                assert!((rate - hz).abs() < 0.02 * hz, "{object}: {t} at {rate} Hz");
            }
            outside_readers_decode_all(&h, &file, &info);
        }
        assert_eq!(classes.len(), 4, "shape classes {classes:?}");

        // A drop file through the offline chain: align (the sync screen is in the Kinect and
        // capture-system frames as in a poke; at full resolution, where its digits are legible),
        // then replay into rerun.
        h.run(h.flexrec().args([
            "session",
            "--fast",
            "--sequences",
            "1",
            "--protocol",
            "drop",
            "--object",
            "plush_octopus",
            "-o",
            "drop.mcap",
        ]));
        let out =
            h.run(
                h.flexrec()
                    .args(["align", "drop.mcap", "-o", "drop.aligned.mcap", "--json"]),
            );
        let fit: Value = serde_json::from_slice(&out.stdout).expect("align --json");
        h.note(format!("align: {fit}"));
        let aligned = info(&h, "drop.aligned.mcap");
        assert!(
            aligned["metadata"]["flexrec.alignment"].is_object(),
            "no alignment record: {}",
            aligned["metadata"]
        );
        outside_readers_decode_all(&h, "drop.aligned.mcap", &aligned);
        h.run(
            h.flexrec()
                .args(["replay", "drop.aligned.mcap", "--rrd", "drop.rrd"]),
        );
        h.run(
            h.flexrec()
                .args(["replay", "poke-foam_dice.mcap", "--rrd", "poke.rrd"]),
        );
        let print = |rrd: &str| {
            let out = h.run(
                std::process::Command::new(flexrec_integration::venv_tool("rerun"))
                    .current_dir(h.dir())
                    .args(["rrd", "print", "-vvv", rrd]),
            );
            String::from_utf8_lossy(&out.stdout).into_owned()
        };
        let drop = print("drop.rrd");
        let poke = print("poke.rrd");
        // The poke shows the robot: its entities and its plots.
        for needle in [
            "/world/wrench",
            "/plots/force",
            "[force (N)]",
            "/world/mesh",
        ] {
            assert!(poke.contains(needle), "the poke replay has no {needle}");
        }
        // The drop shows the falling mesh, the Kinects and the capture system, and nothing of a
        // robot that is not there.
        for needle in [
            "/world/mesh",
            "/world/kinect_0_depth_optical/cloud",
            "[scene]",
        ] {
            assert!(drop.contains(needle), "the drop replay has no {needle}");
        }
        for absent in [
            "/world/wrench",
            "/world/ee",
            "/plots/force",
            "[force (N)]",
            "[torque (N m)]",
            // Entity and view names, not a bare "d405": `rrd print -vvv` prints random ids in
            // hex, which may hold those four characters.
            "d405_",
        ] {
            assert!(
                !drop.contains(absent),
                "the drop replay shows {absent}, which a drop does not have"
            );
        }
    }
}

/// What a person sees: the rerun viewer from the pinned wheel renders a replayed session under
/// Xvfb (mesa's software Vulkan), in flexrec's layout, with the 3D view framed on the object.
mod viewer {
    use flexrec_integration::{Harness, SMALL_RIG_TOML, session_lock, venv_tool};
    use serde_json::Value;
    use std::path::Path;
    use std::process::{Child, Command, Stdio};
    use std::time::{Duration, Instant};

    /// An Xvfb display for the test's lifetime.
    struct Display {
        child: Child,
        name: String,
    }

    impl Display {
        fn start() -> Self {
            let n = 90 + std::process::id() % 100;
            let name = format!(":{n}");
            let child = Command::new("Xvfb")
                .args([
                    name.as_str(),
                    "-screen",
                    "0",
                    "1920x1200x24",
                    "-nolisten",
                    "tcp",
                ])
                .stdout(Stdio::null())
                .stderr(Stdio::null())
                .spawn()
                .expect("Xvfb (Debian xvfb, installed by .ci/setup)");
            let socket = format!("/tmp/.X11-unix/X{n}");
            let deadline = Instant::now() + Duration::from_secs(10);
            while !Path::new(&socket).exists() {
                assert!(Instant::now() < deadline, "Xvfb did not open {socket}");
                std::thread::sleep(Duration::from_millis(50));
            }
            Self { child, name }
        }
    }

    impl Drop for Display {
        fn drop(&mut self) {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }

    #[test]
    fn the_viewer_renders_a_replay_in_the_layout_framed_on_the_object() {
        let h = Harness::new("screenshot");
        {
            let _one = session_lock();
            std::fs::write(
                h.path("small.toml"),
                format!("[session]\nsequences = 1\nduration_s = 2.0\n{SMALL_RIG_TOML}"),
            )
            .expect("write config");
            // The Kinect clock on LTC, so every stream is at the viewer's time cursor.
            h.run(h.flexrec().args([
                "session",
                "--fast",
                "--config",
                "small.toml",
                "--object",
                "sponge",
                "--kinect-clock-offset",
                "0",
                "--kinect-clock-drift-ppm",
                "0",
                "-o",
                "s.mcap",
            ]));
        }
        h.run(h.flexrec().args(["replay", "s.mcap", "--rrd", "s.rrd"]));

        // The layout the blueprint declares.
        let out = h.run(
            Command::new(venv_tool("rerun"))
                .current_dir(h.dir())
                .args(["rrd", "print", "-vvv", "s.rrd"]),
        );
        let printed = String::from_utf8_lossy(&out.stdout);
        for view in [
            "[scene]",
            "[kinect_0_color_optical]",
            "[kinect_1_depth_optical]",
            "[d405_0_color_optical]",
            "[mvs_1_color_optical]",
            "[force (N)]",
            "[torque (N m)]",
        ] {
            assert!(
                printed.contains(view),
                "the blueprint declares no view {view}"
            );
        }
        assert!(printed.contains("EyeControls3D"), "the 3D view has no eye");

        let display = Display::start();
        let shot = h.path("shot.png");
        let mut viewer = Command::new(venv_tool("rerun"));
        viewer
            .current_dir(h.dir())
            .env("DISPLAY", &display.name)
            .env_remove("WAYLAND_DISPLAY")
            // A fresh viewer: no blueprint remembered from an earlier run of the app.
            .env("HOME", h.dir())
            .env("XDG_DATA_HOME", h.path("xdg-data"))
            .env("XDG_CONFIG_HOME", h.path("xdg-config"))
            .args(["--screenshot-to"])
            .arg(&shot)
            .args(["--window-size", "1600x1000", "s.rrd"]);
        // The pinned viewer (0.36.3) saves the screenshot, then panics while shutting down
        // ("Failed to take store hub from the Viewer"): its exit status says nothing about the
        // picture, its log and the file do.
        let out = h.output(&mut viewer);
        let log = String::from_utf8_lossy(&out.stderr).into_owned()
            + &String::from_utf8_lossy(&out.stdout);
        assert!(
            log.contains("Screenshot saved to") && shot.exists(),
            "the viewer wrote no screenshot"
        );
        let out = h.run(
            h.python()
                .arg(Path::new(env!("CARGO_MANIFEST_DIR")).join("python/png_ink.py"))
                .arg(&shot)
                // The ground-truth mesh's colour (200, 120, 60) in the middle of the 3D view.
                .arg("object=0.1,0.15,0.45,0.55:200,120,60,40")
                .arg("whole=0,0,1,1")
                .args(PLOTS_AND_SCENE),
        );
        let v: Value = serde_json::from_slice(&out.stdout).expect("png_ink JSON");
        h.note(format!("screenshot: {v}"));
        assert!(
            v["distinct_colours"].as_u64().unwrap_or(0) > 50,
            "the screenshot is blank: {v}"
        );
        let object = v["share"]["object"].as_f64().unwrap_or(0.0);
        assert!(
            object > 0.01,
            "the 3D view does not show the object large enough: {object} of its middle is the mesh colour"
        );

        // Everything arrived: a viewer fed live by `replay --connect`, photographed through its
        // own screenshot API once its picture stops changing. The plots have their lines and the
        // 3D view its coloured point clouds (a large file's early picture has neither yet).
        let port = 19_000 + std::process::id() % 1000;
        let url = format!("rerun+http://127.0.0.1:{port}/proxy");
        let mut live = Command::new(venv_tool("rerun"));
        live.current_dir(h.dir())
            .env("DISPLAY", &display.name)
            .env_remove("WAYLAND_DISPLAY")
            .env("HOME", h.path("live-home"))
            .env("XDG_DATA_HOME", h.path("live-home/data"))
            .env("XDG_CONFIG_HOME", h.path("live-home/config"))
            .args(["--port", &port.to_string(), "--window-size", "1600x1000"])
            .stdout(Stdio::null())
            .stderr(Stdio::null());
        let viewer = Viewer(live.spawn().expect("start the rerun viewer"));
        let shot_tool = Path::new(env!("CARGO_MANIFEST_DIR")).join("python/viewer_shot.py");
        h.run(
            h.python()
                .arg(&shot_tool)
                .arg(&url)
                .arg(h.path("ready.png"))
                .args(["--timeout", "60", "--interval", "1"]),
        );
        h.run(h.flexrec().args(["replay", "s.mcap", "--connect", &url]));
        let out = h.run(
            h.python()
                .arg(&shot_tool)
                .arg(&url)
                .arg(h.path("loaded.png")),
        );
        h.note(format!(
            "viewer_shot: {}",
            String::from_utf8_lossy(&out.stdout)
        ));
        drop(viewer);
        let out = h.run(
            h.python()
                .arg(Path::new(env!("CARGO_MANIFEST_DIR")).join("python/png_ink.py"))
                .arg(h.path("loaded.png"))
                .args(PLOTS_AND_SCENE)
                .arg("object=0.1,0.15,0.45,0.55:200,120,60,40"),
        );
        let loaded: Value = serde_json::from_slice(&out.stdout).expect("png_ink JSON");
        h.note(format!("loaded screenshot: {loaded}"));
        for plot in ["force", "torque"] {
            let lines = loaded["share"][plot].as_f64().unwrap_or(0.0);
            assert!(
                lines > 0.003,
                "the {plot} plot draws no lines: {lines} of it is coloured"
            );
        }
        // The table beside the object: nothing but the Kinects' coloured points lands there.
        let clouds = loaded["share"]["table"].as_f64().unwrap_or(0.0);
        assert!(
            clouds > 0.005,
            "the 3D view shows no coloured point clouds on the table: {clouds} of it is coloured"
        );
        let object = loaded["share"]["object"].as_f64().unwrap_or(0.0);
        assert!(
            object > 0.01,
            "the loaded 3D view lost the object: {object}"
        );
    }

    /// Regions of the 1600x1000 layout, as `png_ink.py` boxes: the inside of the force and
    /// torque plots and a patch of table in the 3D view, counting coloured pixels.
    const PLOTS_AND_SCENE: [&str; 3] = [
        "force=0.02,0.585,0.13,0.82:saturated",
        "torque=0.16,0.585,0.27,0.82:saturated",
        "table=0.08,0.33,0.25,0.5:saturated",
    ];

    /// A viewer process, killed when the test ends either way.
    struct Viewer(Child);

    impl Drop for Viewer {
        fn drop(&mut self) {
            let _ = self.0.kill();
            let _ = self.0.wait();
        }
    }
}

/// Sessions across hosts: the Kinect PC in a network namespace of its own, joined to the
/// recorder's by a veth link, its streams carried over zenoh.
mod multi_host {
    use flexrec_integration::{Harness, TwoHosts, session_lock};
    use serde_json::Value;
    use std::path::Path;
    use std::process::{Child, Stdio};
    use std::time::{Duration, Instant};

    /// A harness, the session lock, the two hosts, and `rig.toml` holding `config`.
    fn two_hosts(
        name: &str,
        config: &str,
    ) -> (Harness, std::sync::MutexGuard<'static, ()>, TwoHosts) {
        let h = Harness::new(name);
        let lock = session_lock();
        let hosts = TwoHosts::new();
        std::fs::write(h.path("rig.toml"), config).expect("write config");
        (h, lock, hosts)
    }

    /// The plain TCP endpoint of the tests of cuts and kills, chosen explicitly (`--insecure`
    /// on both ends: the two namespaces exist on this machine only).
    fn endpoint(hosts: &TwoHosts) -> String {
        format!("tcp/{}:7447", hosts.addrs[0])
    }

    /// `flexrec host kinect-pc --connect ENDPOINT` on the remote host.
    fn start_host(h: &Harness, hosts: &TwoHosts) -> Child {
        start_host_with(h, hosts, &[])
    }

    /// [`start_host`] with more options.
    fn start_host_with(h: &Harness, hosts: &TwoHosts, extra: &[&str]) -> Child {
        let mut cmd = hosts.command(1, flexrec_integration::flexrec_bin());
        cmd.current_dir(h.dir())
            .args([
                "host",
                "kinect-pc",
                "--insecure",
                "--connect",
                &endpoint(hosts),
                "--wait-s",
                "90",
            ])
            .args(["--published-log", REMOTE_PUBLISHED])
            .args(extra)
            .stdout(Stdio::piped())
            .stderr(Stdio::piped());
        h.note(format!("started in the background: {cmd:?}"));
        cmd.spawn().expect("start flexrec host")
    }

    /// Where the remote host's devices log what they publish (`flexrec host --published-log`),
    /// in the test's directory.
    const REMOTE_PUBLISHED: &str = "published-remote";

    /// Waits for the host process (at most `limit`), notes its output, returns whether it
    /// succeeded.
    fn finish_host(h: &Harness, mut child: Child, limit: Duration) -> bool {
        let start = Instant::now();
        while child.try_wait().expect("wait").is_none() {
            if start.elapsed() > limit {
                let _ = child.kill();
                break;
            }
            std::thread::sleep(Duration::from_millis(100));
        }
        let out = child.wait_with_output().expect("host output");
        h.note(format!(
            "--- flexrec host exited with {}\n--- stdout:\n{}\n--- stderr:\n{}",
            out.status,
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        ));
        out.status.success()
    }

    fn session_cmd(h: &Harness, hosts: &TwoHosts, out: &str) -> std::process::Command {
        let mut cmd = session_cmd_at(h, hosts, &endpoint(hosts), "60", out);
        cmd.arg("--insecure");
        cmd
    }

    /// `flexrec session` of `rig.toml` on the recorder's host with the Kinect PC remote,
    /// listening on `endpoint`, waiting `timeout_s` for the host.
    fn session_cmd_at(
        h: &Harness,
        hosts: &TwoHosts,
        endpoint: &str,
        timeout_s: &str,
        out: &str,
    ) -> std::process::Command {
        let mut cmd = hosts.command(0, flexrec_integration::flexrec_bin());
        cmd.current_dir(h.dir()).args([
            "session",
            "--config",
            "rig.toml",
            "--remote",
            "kinect-pc",
            "--listen",
            endpoint,
            "--remote-timeout-s",
            timeout_s,
            "-o",
            out,
        ]);
        cmd
    }

    fn info(h: &Harness, file: &str) -> Value {
        let out = h.run(h.flexrec().args(["info", "--json", file]));
        serde_json::from_slice(&out.stdout).expect("flexrec info --json prints JSON")
    }

    fn count(info: &Value, topic: &str) -> u64 {
        info["topics"]
            .as_array()
            .and_then(|t| t.iter().find(|t| t["topic"] == topic))
            .and_then(|t| t["message_count"].as_u64())
            .unwrap_or(0)
    }

    /// A figure `name=value` of a `key=value ...` status line.
    fn figure(line: &str, name: &str) -> Option<f64> {
        line.split_whitespace()
            .find_map(|kv| kv.strip_prefix(&format!("{name}=")))
            .and_then(|v| v.parse().ok())
    }

    /// The default rig, every camera at its full size, with the Kinect PC across a link
    /// shaped to 1 Gbit/s both ways.
    #[test]
    fn a_session_with_the_kinect_pc_on_another_host_records_every_stream_and_aligns() {
        let (h, _one, hosts) =
            two_hosts("two_hosts", "[session]\nsequences = 1\nduration_s = 3.0\n");
        hosts.shape(0, "1gbit");
        hosts.shape(1, "1gbit");
        let host = start_host(&h, &hosts);
        let session = h.output(session_cmd(&h, &hosts, "two.mcap").args(["--truth", "truth.json"]));
        let host_ok = finish_host(&h, host, Duration::from_secs(60));
        if !session.status.success() || !host_ok {
            panic!("{}", h.report());
        }
        let printed = String::from_utf8_lossy(&session.stdout);
        let info = info(&h, "two.mcap");
        assert_eq!(info["finalized"], true);
        let topics = info["topics"].as_array().expect("topics");
        assert!(
            topics.len() >= 27,
            "{} topics\n{}",
            topics.len(),
            h.report()
        );
        for t in topics {
            let name = t["topic"].as_str().unwrap_or_default();
            assert_eq!(t["sequence_gaps"], 0, "{name}: gaps\n{}", h.report());
        }
        // Nothing dropped on any stream, on the bus or by the writer.
        let status = &info["metadata"]["flexrec.stream_status"];
        for t in topics {
            let name = t["topic"].as_str().unwrap_or_default();
            if let Some(line) = status[name].as_str() {
                for counter in ["transport_dropped", "writer_dropped"] {
                    assert_eq!(figure(line, counter), Some(0.0), "{name}: {line}");
                }
            }
        }
        // The Kinect PC's streams came over the link at their rate: 3 s at 30 Hz.
        for topic in [
            "/kinect_0/rgb/image_raw/compressed",
            "/kinect_1/rgb/image_raw/compressed",
            "/kinect_0/depth/image_raw",
            "/kinect_1/depth/camera_info",
        ] {
            let n = count(&info, topic);
            assert!(n.abs_diff(90) <= 2, "{topic}: {n} messages\n{}", h.report());
        }
        assert!(count(&info, "/robot/ee_pose").abs_diff(360) <= 4);
        let status = &info["metadata"]["flexrec.stream_status"];
        let link = status["link.kinect-pc"]
            .as_str()
            .unwrap_or_else(|| panic!("no link figures in {status}\n{}", h.report()));
        let kinect_messages: u64 = topics
            .iter()
            .filter(|t| {
                t["topic"]
                    .as_str()
                    .is_some_and(|n| n.starts_with("/kinect_"))
            })
            .map(|t| t["message_count"].as_u64().unwrap_or(0))
            .sum();
        assert_eq!(
            figure(link, "samples"),
            Some(kinect_messages as f64),
            "{link}"
        );
        assert_eq!(figure(link, "malformed"), Some(0.0), "{link}");
        assert!(
            figure(link, "latency_p99_ms").is_some_and(|ms| ms > 0.0),
            "{link}"
        );
        assert!(printed.contains("link.kinect-pc: samples="), "{printed}");
        // Plain TCP was an explicit choice: warned about at the start, recorded in the file.
        let stderr = String::from_utf8_lossy(&session.stderr);
        assert!(
            stderr.contains("plain TCP on tcp/") && stderr.contains("--insecure"),
            "{stderr}"
        );
        let record = &info["metadata"]["flexrec.link"];
        assert!(
            record["security"]
                .as_str()
                .is_some_and(|s| s.starts_with("insecure")),
            "{record}"
        );
        assert_eq!(record["hosts"], "kinect-pc", "{record}");

        // The outside readers decode it all.
        let out = h.run(
            h.python()
                .arg(Path::new(env!("CARGO_MANIFEST_DIR")).join("python/check_mcap.py"))
                .arg("two.mcap"),
        );
        let decoded: Value = serde_json::from_slice(&out.stdout).expect("checker JSON");
        for t in topics {
            let name = t["topic"].as_str().unwrap_or_default();
            for reader in ["mcap_ros2", "rosbags"] {
                assert_eq!(
                    decoded[reader][name], t["message_count"],
                    "{reader} on {name}"
                );
            }
        }
        // And align puts the remote Kinect frames on the LTC timebase, as for one host.
        let out =
            h.run(
                h.flexrec()
                    .args(["align", "two.mcap", "-o", "two.aligned.mcap", "--json"]),
            );
        let report: Value = serde_json::from_slice(&out.stdout).expect("align JSON");
        let truth: Value =
            serde_json::from_slice(&std::fs::read(h.path("truth.json")).expect("truth"))
                .expect("truth JSON");
        let true_offset_s = truth[0]["clocks"]["kinect_clock"]["offset_ns"]
            .as_f64()
            .expect("offset")
            * 1e-9;
        let offset_s = report["offset_s"].as_f64().expect("offset_s");
        assert!(
            (offset_s - true_offset_s).abs() < 0.013,
            "align on the two-host file: offset {offset_s} s against the true {true_offset_s} s: {report}"
        );
    }

    #[test]
    fn the_remote_device_process_killed_is_recorded_dead_and_the_rest_records_on() {
        let (h, _one, hosts) = two_hosts(
            "two_hosts_kill",
            &format!(
                "[session]\nsequences = 2\nduration_s = 8.0\n{}",
                flexrec_integration::SMALL_RIG_TOML
            ),
        );
        // Once the remote device streams, kill it without warning.
        let (out, host_ok, killed) =
            session_with_event(&h, &hosts, "killed.mcap", &[], &mut |pattern| {
                h.output(std::process::Command::new("pkill").args(["-KILL", "-f", pattern]))
                    .status
                    .success()
            });
        assert!(killed, "the remote device never ran\n{}", h.report());
        assert_eq!(out.status.code(), Some(1), "{}", h.report());
        assert!(
            !host_ok,
            "the host should report its device's death\n{}",
            h.report()
        );
        let info = info(&h, "killed.mcap");
        assert_eq!(info["finalized"], true);
        let status = &info["metadata"]["flexrec.stream_status"];
        assert!(
            status["died.kinect-pc"].as_str().is_some(),
            "death not recorded: {status}\n{}",
            h.report()
        );
        let (kinect, mvs) = (
            count(&info, "/kinect_0/rgb/image_raw/compressed"),
            count(&info, "/mvs/mesh"),
        );
        let robot = count(&info, "/robot/ee_pose");
        assert!(
            mvs > 150 && robot.abs_diff(4 * mvs) <= 8,
            "the capture system and the robot run to the end: {mvs} frames, {robot} poses\n{}",
            h.report()
        );
        assert!(
            kinect > 0 && kinect + 30 < mvs,
            "the Kinect streams stop early: {kinect} of {mvs}\n{}",
            h.report()
        );
    }

    /// Starts the session of `rig.toml` with the Kinect PC remote, waits until the remote
    /// device has streamed for a while, runs `event` (given a `pgrep -f` pattern of the remote
    /// device's process) and waits for both ends; returns the session's output, whether the
    /// host succeeded, and what `event` returned (false too when the device never ran).
    fn session_with_event(
        h: &Harness,
        hosts: &TwoHosts,
        out: &str,
        extra: &[&str],
        event: &mut dyn FnMut(&str) -> bool,
    ) -> (std::process::Output, bool, bool) {
        let host = start_host_with(h, hosts, extra);
        let pattern = format!("device kinect-pc --domain flexrec_{}_", host.id());
        let session = session_cmd(h, hosts, out)
            .args(extra)
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .expect("start the session");
        // The device builds its world and streams from the session's start (5 s after the
        // launch for remote hosts): the event comes once it has streamed 3 s of lab time.
        let log = h.dir().join(REMOTE_PUBLISHED).join("kinect-pc.tsv");
        let topic = "/kinect_0/rgb/image_raw/compressed";
        let deadline = Instant::now() + Duration::from_secs(90);
        let mut done = false;
        while Instant::now() < deadline {
            if flexrec_integration::published_count(&log, topic) >= 90 {
                done = event(&pattern);
                break;
            }
            std::thread::sleep(Duration::from_millis(50));
        }
        let out = session.wait_with_output().expect("session output");
        h.note(format!(
            "--- session exited with {}\n--- stdout:\n{}\n--- stderr:\n{}",
            out.status,
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        ));
        let host_ok = finish_host(h, host, Duration::from_secs(60));
        (out, host_ok, done)
    }

    /// [`session_with_event`] taking the link down for `cut` and bringing it back.
    fn session_with_a_cut(
        h: &Harness,
        hosts: &TwoHosts,
        out: &str,
        extra: &[&str],
        cut: Duration,
    ) -> (std::process::Output, bool) {
        let (out, host_ok, cut_done) = session_with_event(h, hosts, out, extra, &mut |_| {
            h.note(format!("link down for {cut:?}"));
            hosts.set_link(1, false);
            std::thread::sleep(cut);
            hosts.set_link(1, true);
            h.note("link up");
            true
        });
        assert!(cut_done, "the remote device never ran\n{}", h.report());
        (out, host_ok)
    }

    #[test]
    fn a_link_down_for_5_s_mid_session_loses_no_sample_and_records_the_outage() {
        let (h, _one, hosts) = two_hosts(
            "two_hosts_cut",
            &format!(
                "[session]\nsequences = 3\nduration_s = 12.0\n[remote]\ncompression_depth = \"lz4\"\n{}",
                flexrec_integration::SMALL_RIG_TOML
            ),
        );
        let (out, host_ok) =
            session_with_a_cut(&h, &hosts, "cut.mcap", &[], Duration::from_secs(5));
        assert!(out.status.success() && host_ok, "{}", h.report());
        let info = info(&h, "cut.mcap");
        assert_eq!(info["finalized"], true);
        for t in info["topics"].as_array().expect("topics") {
            let name = t["topic"].as_str().unwrap_or_default();
            assert_eq!(t["sequence_gaps"], 0, "{name}: gaps\n{}", h.report());
        }
        // Every Kinect frame arrived: as many as the capture system's (both 30 Hz, the same
        // sequences), and each stream's published count is its received count.
        let n = count(&info, "/kinect_0/rgb/image_raw/compressed");
        let mvs = count(&info, "/mvs_0/image_raw/compressed");
        assert!(
            n > 300 && n.abs_diff(mvs) <= 2,
            "{n} Kinect frames against {mvs} capture-system frames\n{}",
            h.report()
        );
        let status = &info["metadata"]["flexrec.stream_status"];
        for t in info["topics"].as_array().expect("topics") {
            let name = t["topic"].as_str().unwrap_or_default();
            if let Some(line) = status[name].as_str() {
                assert_eq!(
                    figure(line, "published"),
                    figure(line, "received"),
                    "{name}: {line}"
                );
            }
        }
        let status = &info["metadata"]["flexrec.stream_status"];
        let link = status["link.kinect-pc"].as_str().unwrap_or_default();
        assert_eq!(figure(link, "outages"), Some(1.0), "{link}\n{}", h.report());
        // The depth images crossed LZ4-compressed and were written as the device sent them:
        // fewer bytes on the link than the Kinect topics hold in the file.
        let kinect_bytes: f64 = info["topics"]
            .as_array()
            .expect("topics")
            .iter()
            .filter(|t| {
                t["topic"]
                    .as_str()
                    .is_some_and(|n| n.starts_with("/kinect_"))
            })
            .filter_map(|t| t["bytes"].as_f64())
            .sum();
        let link_bytes = figure(link, "bytes").unwrap_or(f64::MAX);
        assert!(
            link_bytes < 0.95 * kinect_bytes,
            "{link_bytes} bytes on the link against {kinect_bytes} in the file"
        );
        let outage_s: f64 = link
            .split("outage_list=")
            .nth(1)
            .and_then(|l| l.split('s').next())
            .and_then(|v| v.parse().ok())
            .unwrap_or(0.0);
        assert!(
            (4.5..9.0).contains(&outage_s),
            "the outage lasted {outage_s} s: {link}"
        );
        // The same figures live, in every /flexrec/stream_status message of the file: the
        // silence shows while the link is down, the outage is listed once it is back, and the
        // last message holds what the final status holds.
        let statuses = stream_statuses(&h.path("cut.mcap"));
        let links: Vec<_> = statuses
            .iter()
            .filter_map(|s| s.links.iter().find(|l| l.host == "kinect-pc"))
            .collect();
        assert!(
            links.len() + 3 >= statuses.len() && links.len() > 10,
            "{} of {} status messages carry the Kinect PC's link",
            links.len(),
            statuses.len()
        );
        assert!(
            links.windows(2).all(|w| w[0].samples <= w[1].samples),
            "the link's sample count goes back: {links:?}"
        );
        let silent = links.iter().map(|l| l.silent_s).fold(0.0, f64::max);
        assert!(
            (2.0..9.0).contains(&silent),
            "the longest silence on the live status was {silent} s"
        );
        let last = links.last().expect("a link entry");
        assert_eq!(last.outage_duration_s.len(), 1, "{last:?}");
        assert_eq!(last.outage_start.len(), 1, "{last:?}");
        assert!(
            (last.outage_duration_s[0] - outage_s).abs() < 0.01,
            "{last:?}"
        );
        assert_eq!(
            Some(last.samples as f64),
            figure(link, "samples"),
            "{last:?}"
        );
        assert_eq!(Some(last.bytes as f64), figure(link, "bytes"), "{last:?}");
        assert!(
            last.latency_p99_ms.is_finite() && last.malformed == 0,
            "{last:?}"
        );
        assert_eq!(last.silent_s, 0.0, "{last:?}");
    }

    /// Every `/flexrec/stream_status` message of `file`, decoded.
    fn stream_statuses(file: &Path) -> Vec<flexrec_schemas::flexrec_msgs::StreamStatus> {
        use flexrec_schemas::mcap_io::{McapReader, ReadFilter};
        let reader = McapReader::open(file).expect("open the file");
        reader
            .messages(ReadFilter::new().topics([flexrec_schemas::topics::STREAM_STATUS.name()]))
            .expect("read")
            .map(|m| m.expect("reads").decode().expect("decodes"))
            .collect()
    }

    #[test]
    fn a_cut_longer_than_the_link_buffer_counts_the_gaps_and_the_session_goes_on() {
        let (h, _one, hosts) = two_hosts(
            "two_hosts_long_cut",
            &format!(
                "[session]\nsequences = 3\nduration_s = 14.0\n{}",
                flexrec_integration::SMALL_RIG_TOML
            ),
        );
        // A 1 s spool against a 5 s cut: the spool overflows (gaps), while the zenoh session
        // outlives the cut (its lease is at least 10 s; TCP's backed-off retransmission after a
        // 5 s cut comes by about 6 s), so the host is not lost and its streams go on. With an 8 s
        // cut the retransmission could come after the lease, the session would close and the
        // host be recorded lost instead: that is another test.
        let (out, _host_ok) = session_with_a_cut(
            &h,
            &hosts,
            "long.mcap",
            &["--link-buffer-s", "1"],
            Duration::from_secs(5),
        );
        let info = info(&h, "long.mcap");
        assert_eq!(info["finalized"], true, "{}", h.report());
        let gaps = |prefix: &str| -> u64 {
            info["topics"]
                .as_array()
                .expect("topics")
                .iter()
                .filter(|t| t["topic"].as_str().is_some_and(|n| n.starts_with(prefix)))
                .map(|t| t["sequence_gaps"].as_u64().unwrap_or(0))
                .sum()
        };
        assert!(gaps("/kinect_") > 0, "no gap counted\n{}", h.report());
        assert_eq!(gaps("/robot/"), 0, "{}", h.report());
        assert_eq!(gaps("/mvs/"), 0, "{}", h.report());
        // The session went on to its end: the capture system's 14 s.
        let (mvs, robot) = (count(&info, "/mvs/mesh"), count(&info, "/robot/ee_pose"));
        assert!(
            mvs > 300 && robot.abs_diff(4 * mvs) <= 8,
            "{mvs} capture frames, {robot} poses\n{}",
            h.report()
        );
        let status = &info["metadata"]["flexrec.stream_status"];
        let kinect = status["/kinect_0/rgb/image_raw/compressed"]
            .as_str()
            .unwrap_or_default();
        assert!(
            figure(kinect, "gaps").is_some_and(|g| g > 0.0),
            "the gap is in the stream status: {kinect}"
        );
        let _ = out;
    }

    /// A CA, and a certificate with its key signed by it for each of `leaves` (name, IP), made
    /// by the `openssl` command line in `dir`.
    fn certificates(h: &Harness, ca: &str, leaves: &[(&str, &str)]) {
        h.run(
            std::process::Command::new("openssl")
                .current_dir(h.dir())
                .args([
                    "req",
                    "-x509",
                    "-newkey",
                    "rsa:2048",
                    "-nodes",
                    "-days",
                    "2",
                    "-keyout",
                    &format!("{ca}.key"),
                    "-out",
                    &format!("{ca}.pem"),
                    "-subj",
                    &format!("/CN={ca}"),
                ]),
        );
        for (name, ip) in leaves {
            h.run(
                std::process::Command::new("openssl")
                    .current_dir(h.dir())
                    .args([
                        "req",
                        "-newkey",
                        "rsa:2048",
                        "-nodes",
                        "-keyout",
                        &format!("{name}.key"),
                        "-out",
                        &format!("{name}.csr"),
                        "-subj",
                        &format!("/CN={name}"),
                    ]),
            );
            std::fs::write(
                h.path(&format!("{name}.ext")),
                format!(
                    "subjectAltName=IP:{ip}\nbasicConstraints=CA:FALSE\nkeyUsage=digitalSignature,keyEncipherment\nextendedKeyUsage=serverAuth,clientAuth\n"
                ),
            )
            .expect("write extensions");
            h.run(
                std::process::Command::new("openssl")
                    .current_dir(h.dir())
                    .args([
                        "x509",
                        "-req",
                        "-in",
                        &format!("{name}.csr"),
                        "-CA",
                        &format!("{ca}.pem"),
                        "-CAkey",
                        &format!("{ca}.key"),
                        "-CAcreateserial",
                        "-days",
                        "2",
                        "-out",
                        &format!("{name}.pem"),
                        "-extfile",
                        &format!("{name}.ext"),
                    ]),
            );
        }
    }

    fn zenoh_table(ca: &str, name: &str) -> String {
        format!(
            "[zenoh]\ntls_root_ca = \"{ca}.pem\"\ntls_cert = \"{name}.pem\"\ntls_key = \"{name}.key\"\n"
        )
    }

    /// `flexrec host kinect-pc --config CONFIG --connect ENDPOINT` on the remote host, waiting
    /// `wait_s` for its launch.
    fn tls_host(
        h: &Harness,
        hosts: &TwoHosts,
        config: &str,
        endpoint: &str,
        wait_s: &str,
    ) -> Child {
        let mut cmd = hosts.command(1, flexrec_integration::flexrec_bin());
        cmd.current_dir(h.dir())
            .args([
                "host",
                "kinect-pc",
                "--config",
                config,
                "--connect",
                endpoint,
            ])
            .args(["--wait-s", wait_s])
            .stdout(Stdio::piped())
            .stderr(Stdio::piped());
        h.note(format!("started in the background: {cmd:?}"));
        cmd.spawn().expect("start flexrec host")
    }

    /// Stops a host process that has no session to run (its launch never came) and returns
    /// what it printed, noted in the report.
    fn stop_host(h: &Harness, mut child: Child) -> String {
        let _ = child.kill();
        let out = child.wait_with_output().expect("host output");
        let printed = format!(
            "{}{}",
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        );
        h.note(format!(
            "--- refused host stopped ({})\n{printed}",
            out.status
        ));
        printed
    }

    /// The lab's CA with certificates for the recorder, the invited Kinect PC (`kinect-pc`, the
    /// name the session invites by default) and a stranger, and the configurations using them:
    /// `rig.toml` (the recorder's, small rig, 3 s), `kinect.toml`, `stranger.toml`.
    fn lab_certificates(h: &Harness, hosts: &TwoHosts) {
        certificates(
            h,
            "labca",
            &[
                ("recorder", &hosts.addrs[0]),
                ("kinect-pc", &hosts.addrs[1]),
                ("stranger", &hosts.addrs[1]),
            ],
        );
        std::fs::write(
            h.path("rig.toml"),
            format!(
                "[session]\nsequences = 1\nduration_s = 3.0\n{}{}",
                zenoh_table("labca", "recorder"),
                flexrec_integration::SMALL_RIG_TOML
            ),
        )
        .expect("write config");
        std::fs::write(h.path("kinect.toml"), zenoh_table("labca", "kinect-pc")).expect("write");
        std::fs::write(h.path("stranger.toml"), zenoh_table("labca", "stranger")).expect("write");
    }

    /// The invited host's streams are in `info` once each: the link forwarded exactly the
    /// Kinect messages the file holds, and none twice (a second `flexrec host kinect-pc` that
    /// got the launch would stream the same sequence numbers again, counted as duplicates).
    fn only_the_invited_host_streamed(h: &Harness, info: &Value) {
        let n = count(info, "/kinect_0/depth/image_raw");
        assert!(
            n.abs_diff(90) <= 2,
            "{n} Kinect depth frames\n{}",
            h.report()
        );
        let topics = info["topics"].as_array().expect("topics");
        for t in topics {
            let name = t["topic"].as_str().unwrap_or_default();
            assert_eq!(t["sequence_gaps"], 0, "{name}: gaps\n{}", h.report());
        }
        let kinect_messages: u64 = topics
            .iter()
            .filter(|t| {
                t["topic"]
                    .as_str()
                    .is_some_and(|n| n.starts_with("/kinect_"))
            })
            .map(|t| t["message_count"].as_u64().unwrap_or(0))
            .sum();
        let link = info["metadata"]["flexrec.stream_status"]["link.kinect-pc"]
            .as_str()
            .unwrap_or_default();
        assert_eq!(
            figure(link, "samples"),
            Some(kinect_messages as f64),
            "{link}"
        );
        assert_eq!(figure(link, "duplicates"), Some(0.0), "{link}");
        assert_eq!(figure(link, "unknown_topic"), Some(0.0), "{link}");
        assert_eq!(figure(link, "malformed"), Some(0.0), "{link}");
    }

    #[test]
    fn a_session_over_tls_records_and_a_host_with_another_ca_gets_nothing() {
        let h = Harness::new("two_hosts_tls");
        let _one = session_lock();
        let hosts = TwoHosts::new();
        certificates(
            &h,
            "labca",
            &[("recorder", &hosts.addrs[0]), ("kinect", &hosts.addrs[1])],
        );
        certificates(&h, "otherca", &[("rogue", &hosts.addrs[1])]);
        // The Kinect PC's certificate is named `kinect`, not its host name: the recorder's
        // configuration maps the host to it.
        std::fs::write(
            h.path("rig.toml"),
            format!(
                "[session]\nsequences = 1\nduration_s = 3.0\n{}[zenoh.certificate_names]\nkinect-pc = [\"kinect\"]\n{}",
                zenoh_table("labca", "recorder"),
                flexrec_integration::SMALL_RIG_TOML
            ),
        )
        .expect("write config");
        std::fs::write(h.path("kinect.toml"), zenoh_table("labca", "kinect")).expect("write");
        std::fs::write(h.path("rogue.toml"), zenoh_table("otherca", "rogue")).expect("write");
        let tls = format!("tls/{}:7448", hosts.addrs[0]);
        let session = |out: &str, timeout_s: &str| session_cmd_at(&h, &hosts, &tls, timeout_s, out);

        // Plain TCP without the explicit choice is refused at once, naming the endpoint.
        let tcp = format!("tcp/{}:7449", hosts.addrs[0]);
        let err = h.run_failing(&mut session_cmd_at(&h, &hosts, &tcp, "5", "tcp.mcap"));
        assert!(
            err.contains(&tcp) && err.contains("--insecure"),
            "{err}\n{}",
            h.report()
        );
        assert!(!h.path("tcp.mcap").exists(), "{}", h.report());

        // With certificates of the lab's CA on both ends: a session as over TCP.
        let kinect = tls_host(&h, &hosts, "kinect.toml", &tls, "60");
        let out = h.output(&mut session("tls.mcap", "60"));
        let kinect_ok = finish_host(&h, kinect, Duration::from_secs(60));
        assert!(out.status.success() && kinect_ok, "{}", h.report());
        let info = info(&h, "tls.mcap");
        only_the_invited_host_streamed(&h, &info);
        let record = &info["metadata"]["flexrec.link"];
        assert!(
            record["security"]
                .as_str()
                .is_some_and(|s| s.starts_with("mutual TLS")),
            "{record}"
        );
        assert_eq!(record["invited.kinect-pc"], "kinect", "{record}");
        assert_eq!(record["refused"], "0", "{record}");

        // A host whose certificate comes from another CA is refused in the TLS handshake: the
        // session never sees it (and names it missing), the host never gets its launch.
        let rogue = tls_host(&h, &hosts, "rogue.toml", &tls, "12");
        let err = h.run_failing(&mut session("rogue.mcap", "8"));
        let rogue_ok = finish_host(&h, rogue, Duration::from_secs(30));
        assert!(
            err.contains("no remote host connected") && err.contains("kinect-pc"),
            "{err}\n{}",
            h.report()
        );
        assert!(!rogue_ok, "the rogue host ran\n{}", h.report());
        assert!(!h.path("rogue.mcap").exists(), "{}", h.report());
    }

    /// A stranger with a certificate of the lab's CA, named `stranger`, runs `flexrec host
    /// kinect-pc` beside the invited Kinect PC: it would fetch the launch and stream the same
    /// topics if it were admitted. The session refuses it by name (logged with its address,
    /// counted in `flexrec.link`), and the file holds the invited host's streams only.
    #[test]
    fn a_stranger_with_a_certificate_of_the_lab_ca_is_refused_and_nothing_of_it_is_recorded() {
        let h = Harness::new("two_hosts_stranger");
        let _one = session_lock();
        let hosts = TwoHosts::new();
        lab_certificates(&h, &hosts);
        let tls = format!("tls/{}:7448", hosts.addrs[0]);
        let stranger = tls_host(&h, &hosts, "stranger.toml", &tls, "120");
        let kinect = tls_host(&h, &hosts, "kinect.toml", &tls, "60");
        let out = h.output(&mut session_cmd_at(&h, &hosts, &tls, "60", "stranger.mcap"));
        let kinect_ok = finish_host(&h, kinect, Duration::from_secs(60));
        let stranger_said = stop_host(&h, stranger);
        assert!(out.status.success() && kinect_ok, "{}", h.report());
        let stderr = String::from_utf8_lossy(&out.stderr);
        let refused_at = format!("refused peer stranger@tls/{}:", hosts.addrs[1]);
        assert!(stderr.contains(&refused_at), "{stderr}\n{}", h.report());
        assert!(
            !stranger_said.contains("sent up the link")
                && !stranger_said.contains("starting for session"),
            "the stranger got the launch: {stranger_said}"
        );
        let info = info(&h, "stranger.mcap");
        assert_eq!(info["finalized"], true);
        only_the_invited_host_streamed(&h, &info);
        let record = &info["metadata"]["flexrec.link"];
        assert!(
            record["refused"]
                .as_str()
                .and_then(|n| n.parse::<u64>().ok())
                .is_some_and(|n| n >= 1),
            "{record}\n{}",
            h.report()
        );
        let peers = record["refused_peers"].as_str().unwrap_or_default();
        assert!(
            peers
                .split(',')
                .all(|p| p.starts_with(&format!("stranger@tls/{}:", hosts.addrs[1]))),
            "{record}"
        );
        assert_eq!(record["invited.kinect-pc"], "kinect-pc", "{record}");
        assert_eq!(record["admitted"], "1", "{record}");
    }

    /// Beside the invited Kinect PC, `flexrec host kinect-pc` over plain TCP to the session's
    /// TLS port (no TLS, so no certificate) and a TLS client that shows no certificate
    /// (`openssl s_client`): both are refused in the handshake (logged, counted in
    /// `flexrec.link`), and the file holds the invited host's streams only.
    #[test]
    fn a_peer_without_a_certificate_is_refused_and_nothing_of_it_is_recorded() {
        let h = Harness::new("two_hosts_no_certificate");
        let _one = session_lock();
        let hosts = TwoHosts::new();
        lab_certificates(&h, &hosts);
        let port = "7448";
        let tls = format!("tls/{}:{port}", hosts.addrs[0]);
        let mut plain = hosts.command(1, flexrec_integration::flexrec_bin());
        plain
            .current_dir(h.dir())
            .args(["host", "kinect-pc", "--insecure", "--wait-s", "120"])
            .args(["--connect", &format!("tcp/{}:{port}", hosts.addrs[0])])
            .stdout(Stdio::piped())
            .stderr(Stdio::piped());
        h.note(format!("started in the background: {plain:?}"));
        let plain = plain.spawn().expect("start flexrec host");
        let kinect = tls_host(&h, &hosts, "kinect.toml", &tls, "60");
        let session = session_cmd_at(&h, &hosts, &tls, "60", "bare.mcap")
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .expect("start the session");
        // A TLS client with the lab's CA and no certificate, until it reaches the listener.
        let deadline = Instant::now() + Duration::from_secs(40);
        let mut reached = false;
        while !reached && Instant::now() < deadline {
            let out = hosts
                .command(1, "openssl")
                .current_dir(h.dir())
                .args([
                    "s_client",
                    "-connect",
                    &format!("{}:{port}", hosts.addrs[0]),
                ])
                .args(["-CAfile", "labca.pem"])
                .stdin(Stdio::null())
                .output()
                .expect("openssl s_client");
            let said = String::from_utf8_lossy(&out.stdout).to_string()
                + &String::from_utf8_lossy(&out.stderr);
            reached = said.contains("CONNECTED(");
            if reached {
                h.note(format!(
                    "--- openssl s_client without a certificate:\n{said}"
                ));
            } else {
                std::thread::sleep(Duration::from_millis(200));
            }
        }
        assert!(
            reached,
            "the session's listener never answered\n{}",
            h.report()
        );
        let out = session.wait_with_output().expect("session output");
        h.note(format!(
            "--- session exited with {}\n--- stdout:\n{}\n--- stderr:\n{}",
            out.status,
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        ));
        let kinect_ok = finish_host(&h, kinect, Duration::from_secs(60));
        let plain_said = stop_host(&h, plain);
        assert!(out.status.success() && kinect_ok, "{}", h.report());
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(
            stderr.contains("peer sent no certificates"),
            "the handshake refusal of the client without a certificate is not logged\n{}",
            h.report()
        );
        assert!(
            !plain_said.contains("sent up the link")
                && !plain_said.contains("starting for session"),
            "the plain TCP host got the launch: {plain_said}"
        );
        let info = info(&h, "bare.mcap");
        assert_eq!(info["finalized"], true);
        only_the_invited_host_streamed(&h, &info);
        let record = &info["metadata"]["flexrec.link"];
        // At least the TLS client and one try of the plain TCP host; no link was opened for
        // either, so none is among the peers refused by name.
        assert!(
            record["handshake_refused"]
                .as_str()
                .and_then(|n| n.parse::<u64>().ok())
                .is_some_and(|n| n >= 2),
            "{record}\n{}",
            h.report()
        );
        assert_eq!(record["refused"], "0", "{record}");
        assert_eq!(record["admitted"], "1", "{record}");
    }
}

/// A host of a multi-host session gone bad: while the real remote host streams, a peer on that
/// host's network sends junk on its data keys (decompression bombs, lengths that lie, samples
/// cut short; `flexrec-hostile-peer`). Real processes in two network namespaces.
mod hostile_peer {
    use flexrec_integration::{Harness, TwoHosts, session_lock};
    use serde_json::Value;
    use std::collections::BTreeMap;
    use std::process::{Child, Command, Stdio};
    use std::time::{Duration, Instant};

    /// The options of `flexrec session` and `flexrec host` that let the link run on plain TCP
    /// (the endpoints here are `tcp/`): the explicit choice. Without the certificates of mutual
    /// TLS there is no access list, so the hostile peer reaches the session's keys, as an
    /// invited host gone bad would.
    const PLAIN_TCP: &[&str] = &["--insecure"];

    /// Junk samples the hostile peer sends, and over how long from the launch, s: the remote
    /// device streams from about 5 s after its launch for the session's 10 s, so the junk
    /// overlaps its streams and ends well before them (the downlink counts until the host
    /// reports its device's end).
    const JUNK: usize = 3000;
    const JUNK_SPREAD_S: &str = "8";

    /// How much more the recording process may hold at its peak with the hostile peer than
    /// without, KiB: what the junk is allowed to cost. Refused claims cost nothing; a bomb
    /// claiming a topic's largest message costs that message once; the downlink's inbox holds
    /// at most `flexrec_link::INBOX_BYTES` (64 MiB) of samples waiting to be checked, which a
    /// peer sending faster than the checks may fill; 32 MiB more for one decompression buffer
    /// and the allocator's slack. Measured here: +15 MiB and +67 MiB in two runs (the clean
    /// run's own peak varies by about 30 MiB from run to run).
    const HOSTILE_EXTRA_KIB: u64 = ((flexrec_link::INBOX_BYTES as u64) >> 10) + (32 << 10);

    /// What one session of the Kinect PC on the remote host gave.
    struct Run {
        info: Value,
        /// The session's `link.kinect-pc` figures.
        link: String,
        /// The recording process's peak resident memory (`VmHWM`), KiB.
        peak_kib: u64,
        /// The session's log.
        log: String,
        /// What the hostile peer says it sent, per kind (`sent` the total).
        sent: BTreeMap<String, u64>,
    }

    fn endpoint(hosts: &TwoHosts) -> String {
        format!("tcp/{}:7447", hosts.addrs[0])
    }

    /// The process `ip netns exec` runs as `child` (it execs in place; a forking `ip` has it
    /// as its child).
    fn recording_pid(child: &Child) -> u32 {
        let pid = child.id();
        let comm = std::fs::read_to_string(format!("/proc/{pid}/comm")).unwrap_or_default();
        if comm.trim() == "flexrec" {
            return pid;
        }
        std::fs::read_to_string(format!("/proc/{pid}/task/{pid}/children"))
            .ok()
            .and_then(|c| c.split_whitespace().next().and_then(|p| p.parse().ok()))
            .unwrap_or(pid)
    }

    /// `VmHWM` of process `pid`, KiB (`None` once it is gone or not yet `flexrec`).
    fn vm_hwm_kib(pid: u32) -> Option<u64> {
        let comm = std::fs::read_to_string(format!("/proc/{pid}/comm")).ok()?;
        if comm.trim() != "flexrec" {
            return None;
        }
        std::fs::read_to_string(format!("/proc/{pid}/status"))
            .ok()?
            .lines()
            .find_map(|l| l.strip_prefix("VmHWM:"))
            .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
    }

    fn log_to(h: &Harness, cmd: &mut Command, name: &str) {
        let file = std::fs::File::create(h.path(name)).expect("a log file");
        cmd.stdout(file.try_clone().expect("log file")).stderr(file);
    }

    fn read(h: &Harness, name: &str) -> String {
        std::fs::read_to_string(h.path(name)).unwrap_or_default()
    }

    /// Waits for `child` (at most `limit`), killing it past that; whether it succeeded.
    fn finish(mut child: Child, limit: Duration) -> bool {
        let start = Instant::now();
        loop {
            if let Some(status) = child.try_wait().expect("wait") {
                return status.success();
            }
            if start.elapsed() > limit {
                let _ = child.kill();
                let _ = child.wait();
                return false;
            }
            std::thread::sleep(Duration::from_millis(100));
        }
    }

    /// One session of `rig.toml` with the Kinect PC on the remote host, and with the hostile
    /// peer on that host's network when `hostile`.
    fn session(h: &Harness, out: &str, hostile: bool) -> Run {
        let hosts = TwoHosts::new();
        let endpoint = endpoint(&hosts);
        let tag = out.trim_end_matches(".mcap");
        let mut host = hosts.command(1, flexrec_integration::flexrec_bin());
        host.current_dir(h.dir())
            .args([
                "host",
                "kinect-pc",
                "--connect",
                &endpoint,
                "--wait-s",
                "90",
            ])
            .args(PLAIN_TCP);
        log_to(h, &mut host, &format!("{tag}.host.log"));
        h.note(format!("started in the background: {host:?}"));
        let host = host.spawn().expect("start flexrec host");
        let mut session = hosts.command(0, flexrec_integration::flexrec_bin());
        session
            .current_dir(h.dir())
            .args(["session", "--config", "rig.toml", "--remote", "kinect-pc"])
            .args(["--listen", &endpoint, "--remote-timeout-s", "60", "-o", out])
            .args(PLAIN_TCP);
        log_to(h, &mut session, &format!("{tag}.session.log"));
        h.note(format!("started in the background: {session:?}"));
        let mut session = session.spawn().expect("start the session");
        let peer = hostile.then(|| {
            let mut peer = hosts.command(1, env!("CARGO_BIN_EXE_flexrec-hostile-peer"));
            peer.current_dir(h.dir())
                .args([&endpoint, "kinect-pc", &JUNK.to_string(), JUNK_SPREAD_S])
                .stdout(Stdio::piped())
                .stderr(Stdio::piped());
            h.note(format!("started in the background: {peer:?}"));
            peer.spawn().expect("start the hostile peer")
        });
        // The peak of the recording process, read until it ends (VmHWM only grows).
        let mut peak_kib = 0;
        let start = Instant::now();
        let session_ok = loop {
            if let Some(status) = session.try_wait().expect("wait") {
                break status.success();
            }
            if let Some(kib) = vm_hwm_kib(recording_pid(&session)) {
                peak_kib = peak_kib.max(kib);
            }
            if start.elapsed() > Duration::from_secs(240) {
                let _ = session.kill();
                let _ = session.wait();
                break false;
            }
            std::thread::sleep(Duration::from_millis(20));
        };
        let host_ok = finish(host, Duration::from_secs(60));
        let mut sent = BTreeMap::new();
        if let Some(peer) = peer {
            let out = peer.wait_with_output().expect("the hostile peer's output");
            let stdout = String::from_utf8_lossy(&out.stdout).to_string();
            h.note(format!(
                "--- hostile peer exited with {}\n--- stdout:\n{stdout}\n--- stderr:\n{}",
                out.status,
                String::from_utf8_lossy(&out.stderr)
            ));
            assert!(out.status.success(), "{}", h.report());
            for line in stdout.lines() {
                if let Some((k, v)) = line.split_once('=') {
                    sent.insert(k.to_string(), v.parse().expect("a count"));
                }
            }
        }
        let log = read(h, &format!("{tag}.session.log"));
        h.note(format!(
            "--- {tag}: session ok {session_ok}, host ok {host_ok}, peak {peak_kib} KiB\n--- session log:\n{log}\n--- host log:\n{}",
            read(h, &format!("{tag}.host.log"))
        ));
        assert!(session_ok && host_ok, "{}", h.report());
        let out = h.run(h.flexrec().args(["info", "--json", out]));
        let info: Value = serde_json::from_slice(&out.stdout).expect("flexrec info --json");
        let link = info["metadata"]["flexrec.stream_status"]["link.kinect-pc"]
            .as_str()
            .unwrap_or_else(|| panic!("no link figures\n{}", h.report()))
            .to_string();
        assert!(peak_kib > 0, "no VmHWM read\n{}", h.report());
        Run {
            info,
            link,
            peak_kib,
            log,
            sent,
        }
    }

    /// Message count and sequence gaps of every Kinect topic.
    fn kinect_topics(info: &Value) -> BTreeMap<String, (u64, u64)> {
        info["topics"]
            .as_array()
            .expect("topics")
            .iter()
            .filter_map(|t| {
                let name = t["topic"].as_str()?;
                name.starts_with("/kinect_").then(|| {
                    (
                        name.to_string(),
                        (
                            t["message_count"].as_u64().unwrap_or(0),
                            t["sequence_gaps"].as_u64().unwrap_or(u64::MAX),
                        ),
                    )
                })
            })
            .collect()
    }

    /// A figure `name=value` of a `key=value ...` status line.
    fn figure(line: &str, name: &str) -> Option<u64> {
        line.split_whitespace()
            .find_map(|kv| kv.strip_prefix(&format!("{name}=")))
            .and_then(|v| v.parse().ok())
    }

    #[test]
    fn a_hostile_peer_on_the_link_costs_no_honest_message_and_bounded_memory() {
        let h = Harness::new("hostile_peer");
        let _one = session_lock();
        std::fs::write(
            h.path("rig.toml"),
            format!(
                "[session]\nsequences = 2\nduration_s = 10.0\n{}",
                flexrec_integration::SMALL_RIG_TOML
            ),
        )
        .expect("write config");
        let clean = session(&h, "clean.mcap", false);
        let hostile = session(&h, "hostile.mcap", true);
        h.note(format!(
            "peak resident memory of the recording process: {} KiB without the hostile peer, {} KiB with it",
            clean.peak_kib, hostile.peak_kib
        ));
        println!(
            "recording process VmHWM: {} KiB clean, {} KiB with {} junk samples",
            clean.peak_kib, hostile.peak_kib, JUNK
        );
        // Every honest message is in the file: the same Kinect messages as without the peer,
        // every sequence number (no gap), and every one came over the link.
        let (want, got) = (kinect_topics(&clean.info), kinect_topics(&hostile.info));
        assert!(want.len() >= 4, "{want:?}\n{}", h.report());
        assert_eq!(got, want, "{}", h.report());
        for (topic, (count, gaps)) in &got {
            assert!(
                *count >= 250 && *gaps == 0,
                "{topic}: {count} messages, {gaps} gaps"
            );
        }
        let kinect_messages: u64 = got.values().map(|(n, _)| n).sum();
        assert_eq!(
            figure(&hostile.link, "samples"),
            Some(kinect_messages),
            "{}",
            hostile.link
        );
        assert_eq!(figure(&clean.link, "malformed"), Some(0), "{}", clean.link);
        // Every junk sample was refused and counted as malformed, none taken for another
        // topic or a duplicate.
        assert_eq!(
            hostile.sent.get("sent"),
            Some(&(JUNK as u64)),
            "{}",
            h.report()
        );
        assert_eq!(
            figure(&hostile.link, "malformed"),
            Some(JUNK as u64),
            "{}\n{}",
            hostile.link,
            h.report()
        );
        for counter in ["unknown_topic", "duplicates"] {
            assert_eq!(figure(&hostile.link, counter), Some(0), "{}", hostile.link);
        }
        // Logged with the host's link and the topic's key: the first ones each, the rest as
        // counts.
        let logged: Vec<&str> = hostile
            .log
            .lines()
            .filter(|l| {
                l.contains("downlink link-kinect-pc: ") && l.contains("/kinect-pc/data/kinect_")
            })
            .collect();
        assert!(
            logged
                .iter()
                .filter(|l| l.contains("skipped and counted"))
                .count()
                >= 5,
            "{}",
            h.report()
        );
        assert!(
            logged
                .iter()
                .any(|l| l.contains("more samples skipped and counted")),
            "{}",
            h.report()
        );
        // The memory the junk cost the recording process.
        assert!(
            hostile.peak_kib <= clean.peak_kib + HOSTILE_EXTRA_KIB,
            "peak {} KiB with the hostile peer, {} KiB without\n{}",
            hostile.peak_kib,
            clean.peak_kib,
            h.report()
        );
    }
}
