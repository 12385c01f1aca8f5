//! Outside readers (Python `mcap` + `mcap-ros2-support`, `rosbags`, the `rerun` CLI) open flexrec's
//! files and decode every message to the values flexrec wrote.
//!
//! The readers come from the virtualenv `.ci/setup` creates (`$FLEXREC_VENV`, default
//! `/var/tmp/flexrec-venv`).

use anyhow::{Context, Result, bail};
use flexrec_schemas::RosMessage;
use flexrec_schemas::geometry_msgs::{Point, Vector3};
use flexrec_schemas::mcap_io::{McapWriter, Qos, TapRecord, WriterOptions};
use flexrec_schemas::std_msgs::Header;
use serde_json::Value;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::{Arc, Mutex};

fn venv() -> PathBuf {
    std::env::var_os("FLEXREC_VENV")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from("/var/tmp/flexrec-venv"))
}

fn venv_tool(name: &str) -> PathBuf {
    let tool = venv().join("bin").join(name);
    assert!(
        tool.exists(),
        "{} is missing: run `bash .ci/setup` to create the virtualenv of outside readers",
        tool.display()
    );
    tool
}

fn checker() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("python/check_mcap.py")
}

/// Runs `cmd`; the returned output says everything needed to debug a failure.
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
        stdout.contains("rosbags: 1403 messages decoded"),
        "{stdout}"
    );
    assert!(stdout.contains("OK: 1403 messages match"), "{stdout}");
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
