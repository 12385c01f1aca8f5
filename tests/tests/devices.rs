//! A lab's own devices in a session: Python drivers built on `recorder/python/flexrec_device`
//! (the official `iceoryx2` wheel, `rosbags` CDR) declared in the session configuration,
//! started by the session or joining by themselves, recorded by the real writer; the outside
//! readers decode what they published.
//!
//! The Python comes from the virtualenv `.ci/setup` creates (`$FLEXREC_VENV`).

use flexrec_integration::{Harness, Lines, repo_file, session_lock, skip_unless_ci, venv};
use serde_json::Value;
use std::collections::BTreeMap;
use std::path::PathBuf;
use std::process::{Command, Stdio};
use std::time::Duration;

/// The package's source directory, put on `PYTHONPATH` (the tests run the package in the tree,
/// not an installed copy).
fn package_src() -> PathBuf {
    repo_file("recorder/python/flexrec_device/src")
}

fn example(name: &str) -> String {
    repo_file(&format!("recorder/python/flexrec_device/examples/{name}"))
        .display()
        .to_string()
}

fn python() -> String {
    venv().join("bin/python").display().to_string()
}

/// Whether the virtualenv has the device package's dependencies; prints why not (and fails in
/// CI) when it has not.
fn have_python_devices(test: &str) -> bool {
    let ok = Command::new(python())
        .args(["-c", "import iceoryx2, rosbags, numpy, mcap_ros2"])
        .status()
        .is_ok_and(|s| s.success());
    if !ok {
        skip_unless_ci(
            test,
            "the virtualenv lacks iceoryx2==0.10.0, rosbags, numpy or mcap-ros2-support (bash .ci/setup)",
        );
    }
    ok
}

/// A session of the LTC reader alone (no renderers taking the two cores) plus `devices`
/// (`[[device]]` tables), `duration_s` of lab time.
fn config(h: &Harness, duration_s: f64, devices: &str) -> PathBuf {
    let path = h.path("session.toml");
    let text = format!(
        "[session]\nobject = \"sponge\"\nsequences = 1\nduration_s = {duration_s:.1}\n\
         [devices]\nrobot_pc = false\nkinect_pc = false\nmvs = false\nltc_reader = true\n{devices}"
    );
    std::fs::write(&path, text).expect("write the configuration");
    path
}

fn session(h: &Harness, config: &PathBuf, out: &str) -> Command {
    let mut cmd = h.flexrec();
    cmd.args(["session", "--config"])
        .arg(config)
        .args(["--out", out])
        .env("PYTHONPATH", package_src());
    cmd
}

fn info_json(h: &Harness, file: &str) -> Value {
    let out = h.run(h.flexrec().args(["info", "--json", file]));
    serde_json::from_slice(&out.stdout).expect("flexrec info --json prints JSON")
}

fn topic<'a>(info: &'a Value, name: &str) -> &'a Value {
    info["topics"]
        .as_array()
        .and_then(|t| t.iter().find(|t| t["topic"] == name))
        .unwrap_or_else(|| panic!("topic {name} in {info}"))
}

fn status(info: &Value) -> BTreeMap<String, String> {
    info["metadata"]["flexrec.stream_status"]
        .as_object()
        .expect("a stream status record")
        .iter()
        .map(|(k, v)| (k.clone(), v.as_str().unwrap_or_default().to_string()))
        .collect()
}

/// What the outside readers decode of `topics` in `file` (`tests/python/check_devices.py`).
fn outside_readers(h: &Harness, file: &str, topics: &[&str]) -> Value {
    let out = h.run(
        h.python()
            .arg(repo_file("tests/python/check_devices.py"))
            .arg(file)
            .args(topics),
    );
    serde_json::from_slice(&out.stdout).expect("the checker prints JSON")
}

const CAMERA_AND_FORCE: &str = "\
[[device]]\nname = \"lab-camera\"\nexternal = true\ncommand = [\"PYTHON\", \"CAMERA\"]\n\
[[device.topic]]\ntopic = \"/lab_camera/image_raw\"\ntype = \"sensor_msgs/msg/Image\"\nclass = \"never-drop\"\nrate_hz = 30\nmax_bytes = 2768896\n\
[[device]]\nname = \"ft-sensor\"\nexternal = true\ncommand = [\"PYTHON\", \"FORCE\"]\n\
[[device.topic]]\ntopic = \"/ft_sensor/wrench\"\ntype = \"geometry_msgs/msg/WrenchStamped\"\nclass = \"never-drop\"\nrate_hz = 1000\n";

#[test]
fn a_python_camera_and_force_sensor_record_every_message_and_outside_readers_decode_them() {
    let test = "python_camera_and_force_sensor";
    if !have_python_devices(test) {
        return;
    }
    let _lock = session_lock();
    let h = Harness::new(test);
    let devices = CAMERA_AND_FORCE
        .replace("PYTHON", &python())
        .replace("CAMERA", &example("camera.py"))
        .replace("FORCE", &example("force_sensor.py"));
    let cfg = config(&h, 3.0, &devices);
    let run = h.output(&mut session(&h, &cfg, "devices.mcap"));
    let stdout = String::from_utf8_lossy(&run.stdout);
    assert!(run.status.success(), "{}", h.report());
    // 3 s of lab time: events k / rate before the end.
    let (frames, wrenches) = (90u64, 3000u64);
    assert!(
        stdout.contains(&format!(
            "lab-camera: {frames} frames on /lab_camera/image_raw, last sequence {}",
            frames - 1
        )) && stdout.contains(&format!(
            "ft-sensor: {wrenches} samples on /ft_sensor/wrench, last sequence {}",
            wrenches - 1
        )),
        "the devices say what they published\n{}",
        h.report()
    );
    let info = info_json(&h, "devices.mcap");
    for (name, n, ty) in [
        ("/lab_camera/image_raw", frames, "sensor_msgs/msg/Image"),
        (
            "/ft_sensor/wrench",
            wrenches,
            "geometry_msgs/msg/WrenchStamped",
        ),
    ] {
        let t = topic(&info, name);
        assert_eq!(
            (t["message_count"].as_u64(), t["sequence_gaps"].as_u64()),
            (Some(n), Some(0)),
            "{name}: {t}\n{}",
            h.report()
        );
        assert_eq!(t["type_name"], ty);
        let s = status(&info);
        assert_eq!(
            s.get(name).map(String::as_str),
            Some(
                format!(
                    "published={n} received={n} gaps=0 transport_dropped=0 writer_dropped=0 alive=false"
                )
                .as_str()
            ),
            "{s:?}"
        );
        assert!(
            !s.keys()
                .any(|k| k.starts_with("died.") || k.starts_with("rejected.")),
            "{s:?}"
        );
    }
    assert_eq!(
        info["metadata"]["flexrec.device_contract"]["version"],
        flexrec_bus::DEVICE_CONTRACT_VERSION
    );
    let read = outside_readers(
        &h,
        "devices.mcap",
        &["/lab_camera/image_raw", "/ft_sensor/wrench"],
    );
    for (name, n) in [
        ("/lab_camera/image_raw", frames),
        ("/ft_sensor/wrench", wrenches),
    ] {
        let r = &read[name];
        assert_eq!(
            (
                r["mcap_count"].as_u64(),
                r["rosbags_count"].as_u64(),
                r["gapless_from_0"].as_bool(),
                r["stamp_is_log_time"].as_bool()
            ),
            (Some(n), Some(n), Some(true), Some(true)),
            "{name}: {}",
            serde_json::json!({"first": r["first_seq"], "last": r["last_seq"]})
        );
    }
    assert_eq!(
        read["/lab_camera/image_raw"]["image"],
        serde_json::json!([1280, 720, "rgb8", 1280 * 720 * 3])
    );
    // The force sensor's last value, z = -9.81 + 0.1 t at t = 2.999 s.
    let z = read["/ft_sensor/wrench"]["last_force_z"]
        .as_f64()
        .unwrap_or(0.0);
    assert!((z - (-9.81 + 0.2999)).abs() < 1e-9, "{z}");
    h.run(h.flexrec().args(["doctor", "devices.mcap"]));
    // The replay logs the camera's frames to rerun like a built-in camera's.
    let replay = h.run(
        h.flexrec()
            .args(["replay", "devices.mcap", "--rrd", "devices.rrd"]),
    );
    let replay = String::from_utf8_lossy(&replay.stdout);
    assert!(
        replay
            .lines()
            .any(|l| l.starts_with("rerun:") && l.contains(&format!(" {frames} images"))),
        "{replay}"
    );
}

#[test]
fn a_device_killed_mid_session_is_recorded_as_dead_and_the_rest_keeps_recording() {
    let test = "killed_python_device";
    if !have_python_devices(test) {
        return;
    }
    let _lock = session_lock();
    let h = Harness::new(test);
    let devices = "[[device]]\nname = \"ft-sensor\"\nexternal = true\njoin_timeout_s = 60\n\
        [[device.topic]]\ntopic = \"/ft_sensor/wrench\"\ntype = \"geometry_msgs/msg/WrenchStamped\"\nclass = \"never-drop\"\nrate_hz = 1000\n";
    let cfg = config(&h, 6.0, devices);
    let mut session = session(&h, &cfg, "killed.mcap")
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("start the session");
    let session_out = Lines::read("session stdout", session.stdout.take().expect("stdout"));
    let session_err = Lines::read("session stderr", session.stderr.take().expect("stderr"));
    // The device joins by itself: it finds the running session that declares it.
    let mut device = Command::new(python())
        .arg(example("force_sensor.py"))
        .args(["--name", "ft-sensor"])
        .env("PYTHONPATH", package_src())
        .current_dir(h.dir())
        .stdout(Stdio::piped())
        .spawn()
        .expect("start the device");
    let device_out = Lines::read("device stdout", device.stdout.take().expect("stdout"));
    device_out.wait_for_line(Duration::from_secs(60), "1000 samples published", |l| {
        l == "ft-sensor: 1000 samples"
    });
    device.kill().expect("kill the device");
    let _ = device.wait();
    let exit = session.wait().expect("the session ends");
    let (out, err) = (session_out.all(), session_err.all());
    h.note(format!(
        "session {exit}\n{}\n{}",
        out.join("\n"),
        err.join("\n")
    ));
    assert!(
        !exit.success() && exit.code() == Some(1),
        "a session whose device died says so: {exit}\n{}",
        h.report()
    );
    assert!(
        out.iter()
            .any(|l| l.contains("device ft-sensor died (noticed on /ft_sensor/wrench)")),
        "{}",
        h.report()
    );
    let info = info_json(&h, "killed.mcap");
    assert_eq!(info["finalized"], true);
    let s = status(&info);
    assert_eq!(
        s.get("died.ft-sensor").map(String::as_str),
        Some("noticed on /ft_sensor/wrench"),
        "{s:?}"
    );
    let wrench = s.get("/ft_sensor/wrench").expect("the wrench's status");
    assert!(wrench.ends_with("alive=false"), "{wrench}");
    let n = topic(&info, "/ft_sensor/wrench")["message_count"]
        .as_u64()
        .unwrap_or(0);
    assert!((1000..6000).contains(&n), "{n} wrenches before the kill");
    // The LTC reader went on to the end: 6 s at 30 Hz, none lost.
    let ltc = topic(&info, "/ltc/timecode");
    assert_eq!(
        (ltc["message_count"].as_u64(), ltc["sequence_gaps"].as_u64()),
        (Some(180), Some(0)),
        "{ltc}"
    );
}

#[test]
fn a_device_that_never_joins_ends_the_session_with_an_error_naming_it() {
    let test = "device_never_joins";
    let _lock = session_lock();
    let h = Harness::new(test);
    let devices = "[[device]]\nname = \"ghost-sensor\"\nexternal = true\njoin_timeout_s = 3\n\
        [[device.topic]]\ntopic = \"/ghost/wrench\"\ntype = \"geometry_msgs/msg/WrenchStamped\"\nclass = \"bounded\"\nrate_hz = 100\n";
    let cfg = config(&h, 20.0, devices);
    let out = h.output(&mut session(&h, &cfg, "ghost.mcap"));
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{}", h.report());
    assert!(
        stderr.contains(
            "device ghost-sensor did not join the session within 3 s: no publisher on /ghost/wrench"
        ),
        "{}",
        h.report()
    );
    // What the other devices recorded until then is a finalized file.
    let info = info_json(&h, "ghost.mcap");
    assert_eq!(info["finalized"], true);
    assert!(
        topic(&info, "/ltc/timecode")["message_count"]
            .as_u64()
            .is_some_and(|n| n < 20 * 30)
    );
}

#[test]
fn bad_input_from_a_device_is_refused_counted_and_never_written() {
    let test = "bad_device_input";
    if !have_python_devices(test) {
        return;
    }
    let _lock = session_lock();
    let h = Harness::new(test);
    let devices = format!(
        "[[device]]\nname = \"bad-device\"\nexternal = true\ncommand = [\"{}\", \"{}\", \"bad-device\", \"/bad/point\"]\n\
        [[device.topic]]\ntopic = \"/bad/point\"\ntype = \"geometry_msgs/msg/PointStamped\"\nclass = \"never-drop\"\nrate_hz = 100\n",
        python(),
        repo_file("tests/python/bad_device.py").display()
    );
    let cfg = config(&h, 4.0, &devices);
    let run = h.output(&mut session(&h, &cfg, "bad.mcap"));
    assert!(run.status.success(), "{}", h.report());
    let stdout = String::from_utf8_lossy(&run.stdout);
    let sent: Value = stdout
        .lines()
        .find(|l| l.starts_with("{\"valid\""))
        .and_then(|l| serde_json::from_str(l).ok())
        .unwrap_or_else(|| panic!("the device's report\n{}", h.report()));
    assert!(
        sent["unknown_name_refused"].as_str().is_some_and(|e| e
            .contains("declares no device 'no-such-device'")
            && e.contains("bad-device")),
        "{sent}"
    );
    let impostor = sent["impostor"].as_u64().unwrap_or(0);
    assert!(impostor > 0, "{sent}");
    // The file holds exactly the valid samples.
    let read = outside_readers(&h, "bad.mcap", &["/bad/point"]);
    assert_eq!(
        read["/bad/point"]["sequences"],
        sent["valid"],
        "{}",
        h.report()
    );
    assert_eq!(read["/bad/point"]["rosbags_count"].as_u64(), Some(15));
    let s = status(&info_json(&h, "bad.mcap"));
    assert_eq!(
        s.get("rejected./bad/point").map(String::as_str),
        Some(format!("malformed=4 out_of_order=1 unknown_device={impostor}").as_str()),
        "{s:?}"
    );
    assert_eq!(
        s.get("unknown_device.impostor").map(String::as_str),
        Some("/bad/point"),
        "{s:?}"
    );
    assert_eq!(
        s.get("unknown_topic./bad/undeclared").map(String::as_str),
        Some("bad-device"),
        "{s:?}"
    );
    // The other streams are untouched.
    assert!(
        s.get("/ltc/timecode")
            .is_some_and(|v| v.starts_with("published=120 received=120 gaps=0")),
        "{s:?}"
    );
    let stderr = String::from_utf8_lossy(&run.stderr);
    for reason in ["malformed", "out_of_order", "unknown_device"] {
        assert!(
            stderr
                .lines()
                .any(|l| l.contains(&format!("sample refused ({reason})"))
                    && l.contains("bad-device")
                    && l.contains("/bad/point")),
            "a refusal ({reason}) is logged with device and topic\n{}",
            h.report()
        );
    }
}

/// The first fenced block of `lang` after `heading` in the README.
fn readme_block(heading: &str, lang: &str) -> String {
    let readme = std::fs::read_to_string(repo_file("README.md")).expect("README.md");
    let section = &readme[readme.find(heading).expect("the README section")..];
    let open = format!("```{lang}\n");
    let start = section.find(&open).expect("the block") + open.len();
    let end = start + section[start..].find("```").expect("the block's end");
    section[start..end].to_string()
}

#[test]
fn the_readme_example_of_an_own_device_records() {
    let test = "readme_own_device";
    if !have_python_devices(test) {
        return;
    }
    let _lock = session_lock();
    let h = Harness::new(test);
    let toml = readme_block("## Your own devices", "toml")
        .replace("\"python3\"", &format!("{:?}", python()));
    // Only the LTC reader beside it, so that the renderers do not take the two cores.
    let cfg = h.path("my.toml");
    std::fs::write(
        &cfg,
        format!("{toml}\n[devices]\nrobot_pc = false\nkinect_pc = false\nmvs = false\n"),
    )
    .expect("write my.toml");
    std::fs::write(
        h.path("my_sensor.py"),
        readme_block("## Your own devices", "python"),
    )
    .expect("write my_sensor.py");
    let run = h.output(&mut session(&h, &cfg, "my.mcap"));
    assert!(run.status.success(), "{}", h.report());
    let info = info_json(&h, "my.mcap");
    let t = topic(&info, "/my_sensor/wrench");
    assert_eq!(
        (t["message_count"].as_u64(), t["sequence_gaps"].as_u64()),
        (Some(500), Some(0)),
        "{t}\n{}",
        h.report()
    );
}

/// The Python package states the contract of this build: its version and the header's iceoryx2
/// type name are the Rust side's, and it pins the iceoryx2 wheel of the crate's release.
#[test]
fn the_python_package_speaks_this_builds_device_contract() {
    let read = |path: &str| std::fs::read_to_string(repo_file(path)).expect(path);
    let init = read("recorder/python/flexrec_device/src/flexrec_device/__init__.py");
    let bus = read("recorder/python/flexrec_device/src/flexrec_device/_bus.py");
    assert!(
        init.contains(&format!(
            "CONTRACT_VERSION = \"{}\"",
            flexrec_bus::DEVICE_CONTRACT_VERSION
        )),
        "flexrec_device.CONTRACT_VERSION is not {}",
        flexrec_bus::DEVICE_CONTRACT_VERSION
    );
    assert!(
        bus.contains(&format!(
            "SAMPLE_HEADER_TYPE_NAME = \"{}\"",
            flexrec_bus::SAMPLE_HEADER_TYPE_NAME
        )),
        "the Python header's type name is not {}",
        flexrec_bus::SAMPLE_HEADER_TYPE_NAME
    );
    assert_eq!(
        flexrec_bus::sample_header_type_name(),
        flexrec_bus::SAMPLE_HEADER_TYPE_NAME
    );
    let pyproject = read("recorder/python/flexrec_device/pyproject.toml");
    let lock = read("Cargo.lock");
    let iceoryx2 = lock
        .split("[[package]]")
        .find(|p| p.contains("name = \"iceoryx2\"\n"))
        .and_then(|p| p.lines().find_map(|l| l.strip_prefix("version = ")))
        .map(|v| v.trim_matches('"').to_string())
        .expect("iceoryx2 in Cargo.lock");
    assert!(
        pyproject.contains(&format!("\"iceoryx2=={iceoryx2}\"")),
        "the package pins the wheel of the crate's release, {iceoryx2}"
    );
}
