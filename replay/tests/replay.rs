//! Replay end to end: sessions recorded by the `flexrec` binary are logged to rerun and checked
//! with the rerun CLI, the stiffness plugin is checked against the object table, damaged input
//! is replayed up to its last good message, and `play` republishes onto the bus.

use anyhow::{Context, Result, bail, ensure};
use flexrec_bus::{BusDomain, BusEvent, IoxTransport, Receiver, Transport};
use flexrec_integration::{Harness, flexrec_bin, venv_tool};
use flexrec_schemas::mcap_io::{FileEvent, McapReader, ReadFilter};
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::time::{Duration, Instant};

#[path = "replay/round_trip.rs"]
mod round_trip;

/// Runs `cmd` in the harness (every command and its output are in the failure report).
fn run_in(cmd: &mut Command, h: &Harness, _expect_failure: bool) -> Output {
    h.output(cmd)
}

/// Runs `cmd`, which must succeed; prints the harness report when it does not.
fn run(cmd: &mut Command, h: &Harness) -> Result<Output> {
    let out = h.output(cmd);
    if !out.status.success() {
        eprintln!("{}", h.report());
    }
    ensure!(out.status.success(), "command failed: {cmd:?}");
    Ok(out)
}

/// Records a simulated session of `object` (one sequence) into the harness directory.
fn record(h: &Harness, object: &str, duration_s: Option<f64>) -> Result<PathBuf> {
    let _one_at_a_time = flexrec_integration::session_lock();
    let file = h.path(&format!("{object}.mcap"));
    let mut cmd = Command::new(flexrec_bin());
    cmd.args([
        "session",
        "--sequences",
        "1",
        "--fast",
        "--seed",
        "1",
        "--object",
        object,
    ])
    .arg("-o")
    .arg(&file);
    if let Some(d) = duration_s {
        cmd.arg("--duration").arg(d.to_string());
    }
    run(&mut cmd, h)?;
    Ok(file)
}

fn metadata(file: &Path, name: &str) -> Result<std::collections::BTreeMap<String, String>> {
    let reader = McapReader::open(file)?;
    for event in reader.events()? {
        if let FileEvent::Metadata { name: n, values } = event?
            && n == name
        {
            return Ok(values);
        }
    }
    bail!("{}: no metadata record {name}", file.display())
}

#[test]
fn replay_to_rrd_passes_rerun_verify_and_holds_every_entity() -> Result<()> {
    let h = Harness::new("replay_to_rrd_passes_rerun_verify_and_holds_every_entity");
    let file = record(&h, "sponge", Some(2.0))?;
    let rrd = h.dir().join("session.rrd");
    let out = run(
        Command::new(flexrec_bin())
            .arg("replay")
            .arg(&file)
            .arg("--rrd")
            .arg(&rrd),
        &h,
    )?;
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(stdout.contains("point clouds"), "{stdout}");
    // `rerun: A images, D depth images, C point clouds (K coloured, P points), M meshes`: every
    // depth image gives a cloud and every cloud is coloured, but for at most the first frame of
    // each of the four cameras (its colour stream may not be known yet). Colour JPEGs and depth
    // images sit in chunks of different compression classes, so this also checks that the
    // pairing does not depend on the two streams arriving together.
    let line = stdout
        .lines()
        .find(|l| l.starts_with("rerun:"))
        .ok_or_else(|| anyhow::anyhow!("no rerun summary in {stdout}"))?;
    let numbers: Vec<u64> = line
        .split(|c: char| !c.is_ascii_digit())
        .filter_map(|w| w.parse().ok())
        .collect();
    let [_images, depth, clouds, coloured, _points, meshes] = numbers[..] else {
        anyhow::bail!("unexpected summary {line}");
    };
    assert!(depth >= 4 && clouds + 4 >= depth, "{line}");
    assert!(coloured + 4 >= clouds, "clouds left uncoloured: {line}");

    let rerun = venv_tool("rerun");
    run(Command::new(&rerun).args(["rrd", "verify"]).arg(&rrd), &h)?;
    // The footer (the chunk index the viewer loads lazily from) indexes every data chunk.
    let stats = run(Command::new(&rerun).args(["rrd", "stats"]).arg(&rrd), &h)?;
    let stats = String::from_utf8_lossy(&stats.stdout).to_string()
        + &String::from_utf8_lossy(&stats.stderr);
    assert!(
        stats.contains("Footer manifest") && stats.contains("num_chunks_indexed"),
        "no footer index: {stats}"
    );
    // Uncompressed, the file verifies too (and is larger: the clouds, meshes and D405 depth
    // images are LZ4-compressed by default).
    let raw = h.dir().join("session-raw.rrd");
    run(
        Command::new(flexrec_bin())
            .arg("replay")
            .arg(&file)
            .arg("--rrd")
            .arg(&raw)
            .args(["--rrd-compression", "off"]),
        &h,
    )?;
    run(Command::new(&rerun).args(["rrd", "verify"]).arg(&raw), &h)?;
    assert!(std::fs::metadata(&raw)?.len() > std::fs::metadata(&rrd)?.len());
    let printed = run(
        Command::new(&rerun)
            .args(["rrd", "print", "--verbose"])
            .arg(&rrd),
        &h,
    )?;
    let printed = String::from_utf8_lossy(&printed.stdout).to_string();
    for archetype in [
        "EncodedImage",
        "Image",
        // Depth images RVL-encoded, decoded by the viewer.
        "EncodedDepthImage",
        "Points3D",
        "Pinhole",
        "Transform3D",
        "Mesh3D",
        "Arrows3D",
        "Scalars",
        "LineStrips3D",
        "ViewCoordinates",
    ] {
        assert!(printed.contains(archetype), "rerun shows no {archetype}");
    }
    for entity in [
        "/world/ee/d405_0_color_optical/image",
        "/world/ee/d405_1_depth_optical/cloud",
        "/world/kinect_0_color_optical/image",
        "/world/kinect_1_depth_optical/image",
        "/world/mvs_0_color_optical/image",
        "/world/ee",
        "/world/mesh",
        "/world/wrench",
        "/world/sync_screen",
        "/world/ee_path",
        "/plots/force/z",
    ] {
        assert!(printed.contains(entity), "rerun shows no entity {entity}");
    }
    // The ground-truth mesh keeps its triangles: the first mesh logs them, every later one its
    // vertex positions alone (the viewer joins the two at each time), so the chunks of
    // `/world/mesh` hold one row of triangle indices and one row of positions per mesh.
    let mesh_chunks: Vec<&str> = printed
        .lines()
        .filter(|l| l.contains(" - /world/mesh - "))
        .collect();
    let rows_of = |line: &str| -> u64 {
        line.split(" with ")
            .nth(1)
            .and_then(|r| r.split(' ').next())
            .and_then(|n| n.parse().ok())
            .unwrap_or(0)
    };
    let with_indices: Vec<&&str> = mesh_chunks
        .iter()
        .filter(|l| l.contains("Mesh3D:triangle_indices"))
        .collect();
    assert!(
        with_indices.len() == 1 && rows_of(with_indices[0]) == 1,
        "triangle indices logged other than once: {with_indices:#?}"
    );
    let position_rows: u64 = mesh_chunks
        .iter()
        .filter(|l| l.contains("Mesh3D:vertex_positions"))
        .map(|l| rows_of(l))
        .sum();
    assert!(
        meshes > 1 && position_rows == meshes,
        "{position_rows} rows of vertex positions for {meshes} meshes: {mesh_chunks:#?}"
    );
    // Every cloud is coloured from its registered colour image: raw rgb8 (D405) and JPEG (Kinect).
    for cloud in [
        "/world/ee/d405_0_depth_optical/cloud",
        "/world/kinect_0_depth_optical/cloud",
        "/world/kinect_1_depth_optical/cloud",
    ] {
        let colors = format!("{cloud}@Points3D:colors");
        assert!(printed.contains(&colors), "rerun shows no {colors}");
    }
    // Chunk headers (-vv) name the timelines.
    let headers = run(
        Command::new(&rerun).args(["rrd", "print", "-vv"]).arg(&rrd),
        &h,
    )?;
    let headers = String::from_utf8_lossy(&headers.stdout);
    for timeline in ["session_time", "device_time", "frame"] {
        assert!(
            headers.contains(timeline),
            "rerun shows no timeline {timeline}"
        );
    }
    Ok(())
}

/// The object table the simulator uses.
fn table_stiffness(object: &str) -> Result<f64> {
    let csv = std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../recorder/sim/data/pokeflex_objects.csv"
    ))?;
    let mut columns: Option<usize> = None;
    for line in csv
        .lines()
        .filter(|l| !l.starts_with('#') && !l.trim().is_empty())
    {
        let cells: Vec<&str> = line.split(',').collect();
        match columns {
            None => {
                columns = cells.iter().position(|c| *c == "stiffness_n_per_m");
            }
            Some(col) if cells[0] == object => {
                return cells[col]
                    .parse()
                    .with_context(|| format!("stiffness of {object}"));
            }
            Some(_) => {}
        }
    }
    bail!("{object} is not in the object table")
}

#[test]
fn stiffness_plugin_recovers_each_objects_stiffness_within_5_percent() -> Result<()> {
    let h = Harness::new("stiffness_plugin_recovers_each_objects_stiffness_within_5_percent");
    let python = venv_tool("python");
    let checker = concat!(env!("CARGO_MANIFEST_DIR"), "/../tests/python/check_mcap.py");
    for object in ["sponge", "foam_dice", "beanbag"] {
        let file = record(&h, object, None)?;
        let out_file = h.dir().join(format!("{object}-stiffness.mcap"));
        let out = run(
            Command::new(flexrec_bin())
                .arg("replay")
                .arg(&file)
                .args(["--plugin", "stiffness", "--out"])
                .arg(&out_file),
            &h,
        )?;
        let expected = table_stiffness(object)?;
        let values = metadata(&out_file, "flexrec.plugin.stiffness")?;
        let estimate: f64 = values
            .get("stiffness_n_per_m")
            .with_context(|| {
                format!(
                    "{object}: no estimate in {values:?}; stdout {}",
                    String::from_utf8_lossy(&out.stdout)
                )
            })?
            .parse()?;
        let error = (estimate - expected).abs() / expected;
        eprintln!(
            "{object}: estimated {estimate:.1} N/m, table {expected} N/m ({:.2} %)",
            error * 100.0
        );
        assert!(
            error < 0.05,
            "{object}: estimated {estimate:.1} N/m, table says {expected} N/m ({:.1} % off)",
            error * 100.0
        );

        // The output file holds the input streams and the plugin's topics, and outside readers
        // decode every message of it.
        let checked = run(Command::new(&python).arg(checker).arg(&out_file), &h)?;
        let counts: serde_json::Value = serde_json::from_slice(&checked.stdout)?;
        let input_ee = McapReader::open(&file)?
            .messages(ReadFilter::new().topics(["/robot/ee_pose"]))?
            .count() as u64;
        for reader in ["mcap_ros2", "rosbags"] {
            let c = &counts[reader];
            assert_eq!(
                c["/robot/ee_pose"].as_u64(),
                Some(input_ee),
                "{reader}: {counts}"
            );
            assert!(
                c["/plugins/stiffness/samples"].as_u64().unwrap_or(0) > 50,
                "{reader}: {counts}"
            );
            assert!(
                c["/plugins/stiffness/estimate"].as_u64().unwrap_or(0) >= 2,
                "{reader}: {counts}"
            );
            assert!(
                c["/plugins/stiffness/scalars"].as_u64().unwrap_or(0) > 50,
                "{reader}: {counts}"
            );
        }
        std::fs::remove_file(&file)?;
        std::fs::remove_file(&out_file)?;
    }
    Ok(())
}

#[test]
fn damaged_input_replays_up_to_the_last_good_message_and_says_so() -> Result<()> {
    let h = Harness::new("damaged_input_replays_up_to_the_last_good_message_and_says_so");
    let file = record(&h, "sponge", Some(1.0))?;
    let bytes = std::fs::read(&file)?;
    let cut = h.dir().join("cut.mcap");
    std::fs::write(&cut, &bytes[..bytes.len() * 6 / 10])?;
    let rrd = h.dir().join("cut.rrd");
    let out = run_in(
        Command::new(flexrec_bin())
            .arg("replay")
            .arg(&cut)
            .arg("--rrd")
            .arg(&rrd),
        &h,
        true,
    );
    assert!(
        !out.status.success(),
        "a truncated file replayed as if complete"
    );
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains("cut.mcap"),
        "the error names no file: {stderr}"
    );
    assert!(
        stderr.contains("last good"),
        "the error does not say where it stopped: {stderr}"
    );
    assert!(
        stderr.contains("truncated"),
        "the error does not say why: {stderr}"
    );
    // What was read is in a valid recording.
    let rerun = venv_tool("rerun");
    run(Command::new(&rerun).args(["rrd", "verify"]).arg(&rrd), &h)?;

    // Not an MCAP file at all.
    let junk = h.dir().join("junk.mcap");
    std::fs::write(&junk, b"definitely not mcap")?;
    let out = run_in(
        Command::new(flexrec_bin())
            .arg("replay")
            .arg(&junk)
            .arg("--rrd")
            .arg(&rrd),
        &h,
        true,
    );
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains("junk.mcap") && stderr.contains("not an MCAP file"),
        "{stderr}"
    );
    Ok(())
}

#[test]
fn play_republishes_onto_the_bus_at_the_recorded_timing() -> Result<()> {
    let h = Harness::new("play_republishes_onto_the_bus_at_the_recorded_timing");
    let file = record(&h, "sponge", Some(1.0))?;
    let topics = ["/robot/ee_pose", "/robot/wrench"];
    let options =
        flexrec_replay::play::PlayOptions::new().topics(topics.map(String::from).to_vec());
    let plan = flexrec_replay::play::plan(&file, &options)?;
    let specs: Vec<_> = topics
        .iter()
        .map(|t| plan.topics[*t].spec.clone())
        .collect();
    let expected: Vec<u64> = McapReader::open(&file)?
        .messages(ReadFilter::new().topics(topics))?
        .map(|m| m.map(|m| m.log_time_ns))
        .collect::<Result<_, _>>()?;

    let domain_name = format!("flexrec_play_test_{}", std::process::id());
    let domain = BusDomain::new(&domain_name)?;
    let transport = IoxTransport::new(&domain, "play_test")?;
    let mut receiver = transport.receiver(&specs)?;
    let child = Command::new(flexrec_bin())
        .arg("play")
        .arg(&file)
        .args(["--domain", &domain_name, "--topics"])
        .args(topics)
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()?;
    // Per sample: its log time and the wall-clock instant play handed it to the bus.
    let mut received: Vec<(u64, i64)> = Vec::new();
    let deadline = Instant::now() + Duration::from_secs(60);
    while received.len() < expected.len() && Instant::now() < deadline {
        receiver.wait(Duration::from_millis(50), |event| {
            if let BusEvent::Sample { header, .. } = event
                && let Some(t) = header.log_time_ns()
            {
                received.push((t as u64, header.publish_wall_ns));
            }
        })?;
    }
    let output = child.wait_with_output()?;
    let stdout = String::from_utf8_lossy(&output.stdout);
    assert!(
        output.status.success(),
        "play failed: {stdout} {}",
        String::from_utf8_lossy(&output.stderr)
    );
    assert!(stdout.contains("timing error"), "{stdout}");
    let mut got: Vec<u64> = received.iter().map(|(t, _)| *t).collect();
    got.sort_unstable();
    let mut want = expected.clone();
    want.sort_unstable();
    assert_eq!(
        got, want,
        "the bus did not carry every recorded sample once"
    );
    // Wall-clock spacing follows the recorded spacing: the least-squares slope of the instants
    // play sent the samples at against their log times is 1 (2 at --rate 0.5, near 0 as fast
    // as possible). A slope over every sample, not the span of two of them, so that the few
    // samples a loaded machine makes late do not decide it.
    let n = received.len() as f64;
    let (t0, w0) = received[0];
    let points: Vec<(f64, f64)> = received
        .iter()
        .map(|(t, w)| {
            (
                (*t as i64 - t0 as i64) as f64 * 1e-9,
                (*w - w0) as f64 * 1e-9,
            )
        })
        .collect();
    let (mean_t, mean_w) = points
        .iter()
        .fold((0.0, 0.0), |(a, b), (t, w)| (a + t / n, b + w / n));
    let (cov, var) = points.iter().fold((0.0, 0.0), |(c, v), (t, w)| {
        (c + (t - mean_t) * (w - mean_w), v + (t - mean_t).powi(2))
    });
    let slope = cov / var;
    let recorded_s = points.iter().map(|p| p.0).fold(f64::MIN, f64::max)
        - points.iter().map(|p| p.0).fold(f64::MAX, f64::min);
    assert!(
        recorded_s > 0.5 && (slope - 1.0).abs() < 0.05,
        "{} samples over {recorded_s:.3} s of log time played at {slope:.4} s of wall clock per \
         s of log time",
        received.len()
    );
    Ok(())
}

/// The rerun executable itself (the venv's `bin/rerun` is a Python wrapper that starts it): a
/// child we can stop by its own id.
fn rerun_cli_binary() -> PathBuf {
    let venv = venv_tool("rerun")
        .parent()
        .and_then(Path::parent)
        .map(Path::to_path_buf)
        .expect("venv dir");
    let lib = venv.join("lib");
    std::fs::read_dir(&lib)
        .ok()
        .into_iter()
        .flatten()
        .filter_map(|e| e.ok())
        .map(|e| e.path().join("site-packages/rerun_sdk/rerun_cli/rerun"))
        .find(|p| p.exists())
        .unwrap_or_else(|| venv.join("bin").join("rerun"))
}

/// Entity paths of an `.rrd` as `rerun rrd print` lists them.
fn rrd_entities(rrd: &Path, h: &Harness) -> Result<std::collections::BTreeSet<String>> {
    let printed = run(
        Command::new(venv_tool("rerun"))
            .args(["rrd", "print"])
            .arg(rrd),
        h,
    )?;
    Ok(String::from_utf8_lossy(&printed.stdout)
        .lines()
        .filter_map(|l| l.split(" - ").nth(1))
        .filter_map(|rest| rest.split_whitespace().next())
        .filter(|e| e.starts_with('/'))
        .map(str::to_string)
        .collect())
}

/// Stops the child (by its id) when dropped.
struct KillOnDrop(std::process::Child);

impl Drop for KillOnDrop {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

#[test]
fn replay_connect_streams_every_entity_to_a_running_rerun_server() -> Result<()> {
    let h = Harness::new("replay_connect_streams_every_entity_to_a_running_rerun_server");
    let sample = Path::new(env!("CARGO_MANIFEST_DIR")).join("../sample-logs/flexrec-sample.mcap");
    // The same pass written to a file is the reference.
    let reference = h.dir().join("reference.rrd");
    run(
        Command::new(flexrec_bin())
            .arg("replay")
            .arg(&sample)
            .arg("--rrd")
            .arg(&reference),
        &h,
    )?;
    // Blueprint entities carry fresh ids each run: compare the recording's entities.
    let is_blueprint =
        |e: &String| e.starts_with("/container/") || e.starts_with("/view/") || e == "/viewport";
    let expected: std::collections::BTreeSet<String> = rrd_entities(&reference, &h)?
        .into_iter()
        .filter(|e| !is_blueprint(e))
        .collect();
    ensure!(
        expected.contains("/world/cam_depth_optical/cloud") && expected.contains("/plots/force/z"),
        "reference replay lacks entities: {expected:?}"
    );

    // A headless rerun gRPC server on loopback that saves what it receives.
    let port = std::net::TcpListener::bind("127.0.0.1:0")?
        .local_addr()?
        .port();
    let saved = h.dir().join("received.rrd");
    let server = KillOnDrop(
        Command::new(rerun_cli_binary())
            .args(["--bind", "127.0.0.1", "--port", &port.to_string(), "--save"])
            .arg(&saved)
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::null())
            .spawn()
            .context("starting the rerun server")?,
    );
    let deadline = Instant::now() + Duration::from_secs(30);
    while std::net::TcpStream::connect(("127.0.0.1", port)).is_err() {
        ensure!(
            Instant::now() < deadline,
            "rerun server never listened on {port}"
        );
        std::thread::sleep(Duration::from_millis(100));
    }
    let url = format!("rerun+http://127.0.0.1:{port}/proxy");
    let out = run(
        Command::new(flexrec_bin())
            .arg("replay")
            .arg(&sample)
            .arg("--connect")
            .arg(&url),
        &h,
    )?;
    assert!(
        String::from_utf8_lossy(&out.stdout).contains("point clouds"),
        "replay --connect printed no summary"
    );
    // The server writes what it received as it arrives; wait until every entity is there.
    let deadline = Instant::now() + Duration::from_secs(30);
    let received = loop {
        let got = if saved.exists() {
            rrd_entities(&saved, &h).unwrap_or_default()
        } else {
            Default::default()
        };
        if got.is_superset(&expected) || Instant::now() > deadline {
            break got;
        }
        std::thread::sleep(Duration::from_millis(250));
    };
    drop(server);
    let missing: Vec<&String> = expected.difference(&received).collect();
    assert!(
        missing.is_empty(),
        "entities logged to the file but not received over gRPC: {missing:?}"
    );
    assert!(
        received.contains("/viewport"),
        "the blueprint did not arrive over gRPC"
    );
    Ok(())
}

/// The fuzz corpus (`fuzz/corpus/replay_input/`) of what `replay` and `play` read runs through
/// the fuzz target's entry function without a panic.
#[test]
fn fuzz_corpus_of_replay_input_runs_without_a_panic() {
    let n =
        flexrec_schemas::fuzz::replay_corpus("replay_input", flexrec_replay::fuzz::replay_input);
    assert!(n > 0);
}

/// A play announcement from another process (`record --from-play` reads it off the bus) that is
/// short, not JSON, of another format or promising more attachment bytes than it carries is an
/// error saying which, never a panic.
#[test]
fn bad_play_announcements_are_refused_saying_what_is_wrong() {
    use flexrec_replay::play::{Announcement, PlayOptions, plan};
    let sample = flexrec_integration::repo_file("sample-logs/flexrec-sample.mcap");
    let p = plan(&sample, &PlayOptions::new()).expect("plan of the sample");
    let good = Announcement::new(&sample, &p, &PlayOptions::new());
    let bytes = good.to_bytes(&p.attachments);
    let (back, attachments) = Announcement::from_bytes(&bytes).expect("a good announcement");
    assert_eq!(back, good);
    assert_eq!(attachments.len(), p.attachments.len());
    let framed = |json: &[u8]| {
        let mut b = (json.len() as u32).to_le_bytes().to_vec();
        b.extend_from_slice(json);
        b
    };
    let mut other = good.clone();
    other.format = 99;
    let other_format = framed(&serde_json::to_vec(&other).unwrap());
    let json_len = u32::from_le_bytes(bytes[..4].try_into().unwrap()) as usize;
    let cut_attachment = bytes[..4 + json_len + 10].to_vec();
    for (case, wanted) in [
        (vec![1u8, 2], "shorter than its length field"),
        (framed(b"{}")[..5].to_vec(), "says 2 bytes of JSON"),
        (framed(b"not json"), "not a play announcement"),
        (other_format, "format 99"),
        (cut_attachment, "calibration.json says"),
    ] {
        let err = Announcement::from_bytes(&case)
            .expect_err("refused")
            .to_string();
        assert!(err.contains(wanted), "`{wanted}` not in: {err}");
    }
}

/// `replay --spawn` on a machine without the viewer: neither on `PATH` nor in the virtualenv, the
/// command fails naming where it looked, what to install and the `--rrd` way around.
#[test]
fn replay_spawn_without_a_viewer_says_where_it_looked_and_what_to_install() {
    let h = Harness::new("replay-spawn-no-viewer");
    let sample = flexrec_integration::repo_file("sample-logs/flexrec-sample.mcap");
    let empty_bin = h.path("bin");
    std::fs::create_dir_all(&empty_bin).expect("a scratch bin directory");
    let venv = h.path("no-venv");
    let err = h.run_failing(
        h.flexrec()
            .arg("replay")
            .arg(&sample)
            .arg("--spawn")
            .env("PATH", &empty_bin)
            .env("FLEXREC_VENV", &venv),
    );
    for part in [
        "no rerun viewer to spawn".to_owned(),
        venv.join("bin/rerun").display().to_string(),
        "pip install rerun-sdk==".to_owned(),
        "--rrd OUT.rrd".to_owned(),
    ] {
        assert!(
            err.contains(&part),
            "{part:?} missing from: {err}\n{}",
            h.report()
        );
    }
}
