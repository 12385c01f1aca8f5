//! `--live`: a Foxglove WebSocket client that is not flexrec's (tests/python/live_client.py,
//! the `websockets` package speaking `foxglove.sdk.v1`, decoding with rosbags through the
//! schemas it was sent) watches a running session; hostile and stalled clients do not touch
//! the recording.

use super::reliability::{camera_config, doctor_json, messages_per_topic, stream_status};
use flexrec_integration::{Harness, Lines, repo_file, session_lock, skip_unless_ci};
use std::io::Read;
use std::path::Path;
use std::process::{Child, ChildStdin, Stdio};
use std::time::Duration;

const WAIT: Duration = Duration::from_secs(120);

/// The live client in `mode`, its standard output read line by line, its standard input held
/// (closing it ends the client).
fn client(h: &Harness, mode: &str, url: &str, extra: &[&str]) -> (Child, Lines, ChildStdin) {
    let mut child = h
        .python()
        .arg(repo_file("tests/python/live_client.py"))
        .args([mode, url])
        .args(extra)
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .expect("the live client starts");
    let lines = Lines::read(
        &format!("the {mode} client's standard output"),
        child.stdout.take().expect("piped"),
    );
    let stdin = child.stdin.take().expect("piped");
    (child, lines, stdin)
}

fn exits_ok(h: &Harness, mut child: Child, what: &str) {
    let status = child.wait().expect("the client ends");
    assert!(
        status.success(),
        "the {what} client failed ({status})\n{}",
        h.report()
    );
}

fn info_json(h: &Harness, file: &Path) -> serde_json::Value {
    serde_json::from_slice(&h.run(h.flexrec().args(["info", "--json"]).arg(file)).stdout)
        .expect("info --json")
}

/// The session's options of both runs: the small rig, one poke sequence of a few seconds.
fn session_cmd(h: &Harness, config: &Path, out: &Path) -> std::process::Command {
    let mut cmd = h.flexrec();
    cmd.args(["session", "--duration", "14", "--seed", "7", "--config"])
        .arg(config)
        .arg("--out")
        .arg(out);
    cmd
}

#[test]
fn a_foxglove_client_watches_a_session_live_and_the_recording_loses_nothing() {
    let h =
        Harness::new("a_foxglove_client_watches_a_session_live_and_the_recording_loses_nothing");
    if !flexrec_integration::venv().join("bin/python").exists() {
        skip_unless_ci(
            "a_foxglove_client_watches_a_session_live_and_the_recording_loses_nothing",
            "the outside-reader virtualenv (bash .ci/setup)",
        );
        return;
    }
    let config = camera_config(&h, "live.toml", "", 160, 120);
    let live_file = h.path("live.mcap");
    let plain_file = h.path("plain.mcap");
    let _guard = session_lock();

    let mut session = session_cmd(&h, &config, &live_file)
        .args(["--live", "127.0.0.1:0", "--live-clients", "2"])
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .expect("the session starts");
    let stdout = Lines::read(
        "the session's standard output",
        session.stdout.take().expect("piped"),
    );
    let line = stdout.wait_for_line(WAIT, "the live view's address", |l| {
        l.starts_with("live view: ws://")
    });
    let url = line
        .trim_start_matches("live view: ")
        .split_whitespace()
        .next()
        .expect("an address")
        .to_string();
    let addr = url.trim_start_matches("ws://").to_string();
    h.note(format!("live view at {url}"));

    // A client that reads everything holds one of the two places; the decoding client the other.
    let (holder, holder_out, holder_in) = client(&h, "hold", &url, &[]);
    holder_out.wait_for_line(WAIT, "the holder subscribed", |l| l.starts_with("holding"));
    let (decoder, decoder_out, decoder_in) = client(
        &h,
        "decode",
        &url,
        &[
            "--topic",
            "/robot/wrench",
            "--topic",
            "/d405_0/color/image_raw",
            "--topic",
            "/kinect_0/depth/image_raw",
            "--topic",
            "/kinect_0/rgb/image_raw/compressed",
            "--latched",
            "/tf_static",
            "--latched",
            "/flexrec/calibration",
            "--latched",
            "/flexrec/template_mesh",
            "--timeout",
            "90",
        ],
    );
    let decoded =
        decoder_out.wait_for_line(WAIT, "the decoded messages", |l| l.starts_with("decoded "));
    let decoded: serde_json::Value =
        serde_json::from_str(decoded.trim_start_matches("decoded ")).expect("JSON");
    h.note(format!("decoded: {decoded:#}"));

    // Both places are taken: a third connection is refused at once, with a reason.
    let mut third = std::net::TcpStream::connect(&addr).expect("the gate accepts");
    third
        .set_read_timeout(Some(Duration::from_secs(30)))
        .unwrap();
    let mut refusal = String::new();
    let _ = third.read_to_string(&mut refusal);
    assert!(
        refusal.starts_with("HTTP/1.1 503") && refusal.contains("too many clients"),
        "a third client got {refusal:?}\n{}",
        h.report()
    );
    drop(holder_in);
    drop(decoder_in);
    exits_ok(&h, holder, "hold");
    exits_ok(&h, decoder, "decode");

    // Garbage, then a client that subscribes to everything and never reads again, while the
    // session records.
    let (garbage, garbage_out, _garbage_in) = client(&h, "garbage", &url, &[]);
    let said = garbage_out.wait_for_line(WAIT, "the garbage sent", |l| l.starts_with("garbage"));
    h.note(said);
    exits_ok(&h, garbage, "garbage");
    let (mut staller, staller_out, staller_in) = client(&h, "stall", &url, &[]);
    staller_out.wait_for_line(WAIT, "the staller subscribed", |l| {
        l.starts_with("stalling")
    });

    let status = session.wait().expect("the session ends");
    drop(staller_in);
    let _ = staller.kill();
    let _ = staller.wait();
    let lines = stdout.all();
    h.note(lines.join("\n"));
    assert!(status.success(), "the live session failed\n{}", h.report());
    let summary = lines
        .iter()
        .find(|l| l.starts_with("live view:") && l.contains("client(s) served"))
        .unwrap_or_else(|| panic!("no live summary line\n{}", h.report()));
    assert!(summary.contains("1 refused"), "{summary}");

    // What the client decoded, with the schemas it was sent.
    let topics = &decoded["topics"];
    let wrench = &topics["/robot/wrench"];
    assert_eq!(wrench["schema_name"], "geometry_msgs/msg/WrenchStamped");
    assert_eq!(wrench["schema_encoding"], "ros2msg");
    assert_eq!(wrench["encoding"], "cdr");
    let force = wrench["message"]["force"].as_array().expect("a force");
    assert!(
        force.iter().all(|f| f.as_f64().is_some_and(f64::is_finite)),
        "{wrench}"
    );
    let image = &topics["/d405_0/color/image_raw"]["message"];
    assert_eq!(image["encoding"], "rgb8", "{image}");
    assert_eq!(
        (image["width"].as_u64(), image["height"].as_u64()),
        (Some(160), Some(120))
    );
    assert_eq!(image["data_len"].as_u64(), Some(160 * 120 * 3), "{image}");
    assert_eq!(image["step"].as_u64(), Some(160 * 3), "{image}");
    let depth = &topics["/kinect_0/depth/image_raw"]["message"];
    assert_eq!(depth["encoding"], "16UC1", "{depth}");
    assert_eq!(
        depth["data_len"].as_u64(),
        depth["step"]
            .as_u64()
            .zip(depth["height"].as_u64())
            .map(|(s, h)| s * h),
        "{depth}"
    );
    let jpeg = &topics["/kinect_0/rgb/image_raw/compressed"]["message"];
    assert_eq!(
        (jpeg["jpeg_soi"].as_bool(), jpeg["jpeg_eoi"].as_bool()),
        (Some(true), Some(true)),
        "{jpeg}"
    );
    let tf = &topics["/tf_static"]["message"];
    assert!(tf["transforms"].as_u64().unwrap_or(0) >= 6, "{tf}");
    let calibration = &topics["/flexrec/calibration"]["message"];
    assert!(
        calibration["cameras"]["kinect_0"].is_object(),
        "{calibration}"
    );
    assert_eq!(
        topics["/flexrec/template_mesh"]["schema_name"],
        "foxglove.SceneUpdate"
    );
    assert!(
        topics["/flexrec/template_mesh"]["bytes"]
            .as_u64()
            .unwrap_or(0)
            > 1000
    );
    let advertised: Vec<&str> = decoded["advertised"]
        .as_array()
        .unwrap()
        .iter()
        .filter_map(|t| t.as_str())
        .collect();
    assert!(advertised.contains(&"/mvs/mesh/scene"), "{advertised:?}");

    // The recording: clean, nothing dropped, the tap's counts apart in flexrec.live.
    let (code, doctor) = doctor_json(&h, &live_file);
    assert_eq!(code, 0, "{doctor:#}\n{}", h.report());
    let live_info = info_json(&h, &live_file);
    for (topic, [published, received, bus, writer]) in stream_status(&live_info) {
        assert_eq!((bus, writer), (0, 0), "{topic} dropped\n{}", h.report());
        assert_eq!(published, received, "{topic}\n{}", h.report());
    }
    let record = live_info["metadata"]["flexrec.live"]
        .as_object()
        .unwrap_or_else(|| panic!("no flexrec.live record\n{}", h.report()));
    assert_eq!(record["clients_refused"], "1", "{record:?}");
    assert!(
        record["clients_served"]
            .as_str()
            .and_then(|n| n.parse::<u64>().ok())
            >= Some(4)
    );
    let wrench_tap = record["/robot/wrench"]
        .as_str()
        .expect("per-topic counters");
    assert!(
        wrench_tap.contains("forwarded=") && !wrench_tap.contains("forwarded=0 "),
        "{wrench_tap}"
    );

    // The same session without a live view: the same messages.
    let plain = h.output(session_cmd(&h, &config, &plain_file).stdout(Stdio::null()));
    assert!(plain.status.success(), "{}", h.report());
    let plain_info = info_json(&h, &plain_file);
    // Every recorded stream; not the writer's own status messages, one per second of wall
    // time, whose count follows how long each session took on this machine.
    let data = |info: &serde_json::Value| {
        let mut m = messages_per_topic(info);
        m.remove("/flexrec/stream_status");
        m
    };
    let (with, without) = (data(&live_info), data(&plain_info));
    assert_eq!(
        with,
        without,
        "message counts with and without --live\n{}",
        h.report()
    );
}

/// `flexrec play --live`: the played file's topics and attachments, as a session's.
#[test]
fn play_serves_the_played_file_live() {
    let h = Harness::new("play_serves_the_played_file_live");
    if !flexrec_integration::venv().join("bin/python").exists() {
        skip_unless_ci(
            "play_serves_the_played_file_live",
            "the outside-reader virtualenv (bash .ci/setup)",
        );
        return;
    }
    let mut play = h
        .flexrec()
        .args([
            "play",
            "--loop",
            "--wait-for-subscribers",
            "0",
            "--live",
            "127.0.0.1:0",
            "--domain",
        ])
        .arg(format!("live_play_{}", std::process::id()))
        .arg(super::sample())
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .expect("play starts");
    let stdout = Lines::read("play's standard output", play.stdout.take().expect("piped"));
    let line = stdout.wait_for_line(WAIT, "the live view's address", |l| {
        l.starts_with("live view: ws://")
    });
    let url = line
        .trim_start_matches("live view: ")
        .split_whitespace()
        .next()
        .expect("an address")
        .to_string();
    let (decoder, decoder_out, decoder_in) = client(
        &h,
        "decode",
        &url,
        &[
            "--topic",
            "/robot/wrench",
            "--latched",
            "/tf_static",
            "--timeout",
            "60",
        ],
    );
    let decoded =
        decoder_out.wait_for_line(WAIT, "the decoded messages", |l| l.starts_with("decoded "));
    h.note(decoded.clone());
    drop(decoder_in);
    exits_ok(&h, decoder, "decode");
    interrupt(&mut play);
    let status = play.wait().expect("play ends");
    let lines = stdout.all();
    h.note(lines.join("\n"));
    assert!(
        status.success(),
        "play failed on Ctrl-C ({status})\n{}",
        h.report()
    );
    assert!(
        lines.iter().any(|l| l.contains("client(s) served")),
        "no live summary\n{}",
        h.report()
    );
    let decoded: serde_json::Value =
        serde_json::from_str(decoded.trim_start_matches("decoded ")).expect("JSON");
    assert_eq!(
        decoded["topics"]["/robot/wrench"]["schema_name"],
        "geometry_msgs/msg/WrenchStamped"
    );
    assert!(decoded["topics"]["/tf_static"]["message"]["transforms"].as_u64() > Some(0));
}

/// SIGINT, as Ctrl-C.
fn interrupt(child: &mut Child) {
    let sent = std::process::Command::new("kill")
        .args(["-INT", &child.id().to_string()])
        .status()
        .is_ok_and(|s| s.success());
    if !sent {
        let _ = child.kill();
    }
}
