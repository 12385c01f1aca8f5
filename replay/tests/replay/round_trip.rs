//! `flexrec play` into `flexrec record --from-play` (and into a plain `flexrec record`), with the
//! real binary: both start orders, at the recorded rate and four times it, and a looped playback
//! of two passes. The copy must hold
//! every message of the source (count, sequence numbers, payload bytes, log and publish times),
//! its metadata and attachments plus a `flexrec.replay` record, nothing dropped, and one clock.

use anyhow::{Context, Result, bail, ensure};
use flexrec_integration::{Harness, venv_tool};
use flexrec_schemas::mcap_io::{Attachment, FileEvent, McapReader, qos_of};
use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::io::BufRead;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicU32, Ordering};
use std::time::{Duration, Instant};

/// The smallest lab the simulator renders: every camera at 16x16, one second of one poke.
const TINY_SESSION: &str = "[session]\nobject = \"foam_dice\"\nseed = 3\nsequences = 1\nduration_s = 1.0\n\
[cameras.kinect_0]\nwidth = 16\nheight = 16\ndepth_width = 16\ndepth_height = 16\n\
[cameras.kinect_1]\nwidth = 16\nheight = 16\ndepth_width = 16\ndepth_height = 16\n\
[cameras.d405_0]\nwidth = 16\nheight = 16\ndepth_width = 16\ndepth_height = 16\n\
[cameras.d405_1]\nwidth = 16\nheight = 16\ndepth_width = 16\ndepth_height = 16\n\
[cameras.mvs_0]\nwidth = 16\nheight = 16\n[cameras.mvs_1]\nwidth = 16\nheight = 16\n";

/// The writer's own delivery counters: every recording writes its own, so they are not copied.
const STATUS: &str = "/flexrec/stream_status";

fn tiny_session(h: &Harness) -> Result<PathBuf> {
    let _one_at_a_time = flexrec_integration::session_lock();
    std::fs::write(h.path("tiny.toml"), TINY_SESSION)?;
    let out = h.output(h.flexrec().args([
        "session",
        "--fast",
        "--config",
        "tiny.toml",
        "-o",
        "source.mcap",
    ]));
    if !out.status.success() {
        eprintln!("{}", h.report());
        bail!("the source session failed");
    }
    Ok(h.path("source.mcap"))
}

fn unique_domain(test: &str) -> String {
    static N: AtomicU32 = AtomicU32::new(0);
    format!(
        "rt_{test}_{}_{}",
        std::process::id(),
        N.fetch_add(1, Ordering::Relaxed)
    )
}

/// One message as compared: sequence, log time, publish time, payload.
type Record = (u32, u64, u64, Vec<u8>);

/// What a file holds, as the round trip compares it.
#[derive(Debug, Default)]
struct Contents {
    /// Per topic, its messages in file order.
    topics: BTreeMap<String, Vec<Record>>,
    /// Per topic, the recorded QoS.
    qos: BTreeMap<String, String>,
    /// Metadata records by name.
    metadata: BTreeMap<String, BTreeMap<String, String>>,
    /// Attachments in file order.
    attachments: Vec<Attachment>,
}

fn contents(file: &Path) -> Result<Contents> {
    let mut c = Contents::default();
    for event in McapReader::open(file)?.events()? {
        match event? {
            FileEvent::Message(m) => {
                c.qos
                    .entry(m.channel.topic.clone())
                    .or_insert_with(|| format!("{:?}", qos_of(&m.channel)));
                c.topics.entry(m.channel.topic.clone()).or_default().push((
                    m.sequence,
                    m.log_time_ns,
                    m.publish_time_ns,
                    m.data.to_vec(),
                ));
            }
            FileEvent::Metadata { name, values } => {
                c.metadata.insert(name, values);
            }
            FileEvent::Attachment(a) => c.attachments.push(a),
            _ => {}
        }
    }
    Ok(c)
}

/// Waits until `child`'s standard error has printed a line containing `needle` (an empty
/// `needle` does not wait); the lines go on being collected into the returned handle's buffer.
fn wait_for_line(
    child: &mut Child,
    needle: &str,
    timeout: Duration,
) -> Result<std::thread::JoinHandle<Vec<String>>> {
    let wait = !needle.is_empty();
    let needle = needle.to_string();
    wait_for_line_where(
        child,
        move |line| wait && line.contains(&needle),
        wait,
        timeout,
    )
}

/// Waits (when `wait`) until `child`'s standard error has printed a line for which `found`
/// holds; the lines go on being collected into the returned handle's buffer.
fn wait_for_line_where(
    child: &mut Child,
    found: impl Fn(&str) -> bool + Send + 'static,
    wait: bool,
    timeout: Duration,
) -> Result<std::thread::JoinHandle<Vec<String>>> {
    let stderr = child.stderr.take().context("stderr not piped")?;
    let (tx, rx) = std::sync::mpsc::channel();
    let reader = std::thread::Builder::new()
        .name("child-stderr".into())
        .spawn(move || {
            let mut lines = Vec::new();
            let mut told = false;
            for line in std::io::BufReader::new(stderr)
                .lines()
                .map_while(|l| l.ok())
            {
                if !told && found(&line) {
                    told = true;
                    let _ = tx.send(());
                }
                lines.push(line);
            }
            lines
        })?;
    if wait {
        rx.recv_timeout(timeout)
            .context("the child never printed what it waits for")?;
    }
    Ok(reader)
}

/// Which process starts first.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Order {
    RecordFirst,
    PlayFirst,
}

/// Plays `source` into `flexrec record --from-play` and returns the copy, the recorder's and
/// the player's standard output.
fn round_trip(
    h: &Harness,
    source: &Path,
    order: Order,
    play_args: &[&str],
    name: &str,
) -> Result<(PathBuf, String, String)> {
    let _one_at_a_time = flexrec_integration::session_lock();
    let domain = unique_domain(name);
    let copy = h.path(&format!("{name}.mcap"));
    let record_cmd = || {
        let mut cmd = h.flexrec();
        cmd.args(["record", "--from-play", "--domain", &domain, "-o"])
            .arg(&copy)
            .stdout(Stdio::piped())
            .stderr(Stdio::piped());
        cmd
    };
    let play_cmd = |wait: bool| {
        let mut cmd = h.flexrec();
        cmd.arg("play").arg(source).args(["--domain", &domain]);
        if wait {
            cmd.args(["--wait-for-subscribers", "1"]);
        }
        cmd.args(play_args)
            .stdout(Stdio::piped())
            .stderr(Stdio::piped());
        cmd
    };
    let started = Instant::now();
    let (recorder, recorder_log, player, player_log) = match order {
        Order::RecordFirst => {
            // The player's default waits for a recorder that listens for its announcement.
            let mut recorder = record_cmd().spawn()?;
            let recorder_log = wait_for_line(
                &mut recorder,
                "waiting for flexrec play",
                Duration::from_secs(30),
            )?;
            let mut player = play_cmd(false).spawn()?;
            let player_log = wait_for_line(&mut player, "", Duration::from_secs(30))?;
            (recorder, recorder_log, player, player_log)
        }
        Order::PlayFirst => {
            let mut player = play_cmd(true).spawn()?;
            let player_log = wait_for_line(
                &mut player,
                "waiting for 1 subscriber",
                Duration::from_secs(30),
            )?;
            let mut recorder = record_cmd().spawn()?;
            let recorder_log = wait_for_line(&mut recorder, "", Duration::from_secs(30))?;
            (recorder, recorder_log, player, player_log)
        }
    };
    let player = player.wait_with_output()?;
    let recorder = recorder.wait_with_output()?;
    let player_stdout = String::from_utf8_lossy(&player.stdout).to_string();
    let recorder_stdout = String::from_utf8_lossy(&recorder.stdout).to_string();
    let logs = format!(
        "play {play_args:?} ({order:?}): {}\n{player_stdout}{}\nrecord: {}\n{recorder_stdout}{}",
        player.status,
        player_log.join().unwrap_or_default().join("\n"),
        recorder.status,
        recorder_log.join().unwrap_or_default().join("\n"),
    );
    h.note(logs.clone());
    eprintln!(
        "{name}: round trip in {:.1} s",
        started.elapsed().as_secs_f64()
    );
    if !(player.status.success() && recorder.status.success()) {
        eprintln!("{}", h.report());
        bail!("play or record failed:\n{logs}");
    }
    Ok((copy, recorder_stdout, player_stdout))
}

/// The per-topic messages of `source` played `passes` times (its status topic left out).
fn expected_topics(source: &Contents, passes: usize) -> BTreeMap<String, Vec<Record>> {
    source
        .topics
        .iter()
        .filter(|(t, _)| *t != STATUS)
        .map(|(t, m)| {
            (
                t.clone(),
                std::iter::repeat_n(m, passes).flatten().cloned().collect(),
            )
        })
        .collect()
}

/// Checks the copy against the source played `passes` times at `rate`.
fn check_copy(
    h: &Harness,
    source: &Contents,
    copy_file: &Path,
    rate: &str,
    passes: usize,
) -> Result<()> {
    let copy = contents(copy_file)?;
    let expected = expected_topics(source, passes);
    check_messages(source, &copy, passes)?;
    check_metadata(h, source, &copy, copy_file, rate, passes, &expected)
}

/// Checks that `copy` holds every message of `source` played `passes` times, each once and as
/// it was (sequence, log and publish time, payload), with the source's QoS per topic.
fn check_messages(source: &Contents, copy: &Contents, passes: usize) -> Result<()> {
    let expected = expected_topics(source, passes);
    let got: BTreeMap<String, Vec<Record>> = copy
        .topics
        .iter()
        .filter(|(t, _)| *t != STATUS)
        .map(|(t, m)| (t.clone(), m.clone()))
        .collect();
    ensure!(
        got.keys().eq(expected.keys()),
        "topics differ: {:?} vs {:?}",
        got.keys().collect::<Vec<_>>(),
        expected.keys().collect::<Vec<_>>()
    );
    for (topic, want) in &expected {
        let have = &got[topic];
        ensure!(
            have.len() == want.len(),
            "{topic}: {} messages, the source played {passes}x has {}",
            have.len(),
            want.len()
        );
        for (i, (a, b)) in have.iter().zip(want).enumerate() {
            ensure!(
                (a.0, a.1, a.2) == (b.0, b.1, b.2) && a.3 == b.3,
                "{topic} message {i}: (seq {}, log {}, publish {}, {} bytes) != source (seq {}, log {}, publish {}, {} bytes)",
                a.0,
                a.1,
                a.2,
                a.3.len(),
                b.0,
                b.1,
                b.2,
                b.3.len()
            );
        }
        ensure!(
            copy.qos[topic] == source.qos[topic],
            "{topic}: QoS {} != source {}",
            copy.qos[topic],
            source.qos[topic]
        );
    }
    Ok(())
}

/// The rest of [`check_copy`]: metadata, attachments, delivery counters, one clock, `flexrec
/// info` and the outside readers.
fn check_metadata(
    h: &Harness,
    source: &Contents,
    copy: &Contents,
    copy_file: &Path,
    rate: &str,
    passes: usize,
    expected: &BTreeMap<String, Vec<Record>>,
) -> Result<()> {
    // Metadata: the source's (but its delivery counters), plus the replay record.
    for (name, values) in &source.metadata {
        if name == "flexrec.stream_status" {
            continue;
        }
        ensure!(
            copy.metadata.get(name) == Some(values),
            "metadata {name}: {:?} != source {values:?}",
            copy.metadata.get(name)
        );
    }
    let replay = copy
        .metadata
        .get("flexrec.replay")
        .context("no flexrec.replay record")?;
    ensure!(replay["source"].ends_with("source.mcap"), "{replay:?}");
    ensure!(replay["rate"] == rate, "{replay:?}");
    ensure!(replay["passes"] == passes.to_string(), "{replay:?}");
    let (first, last) = {
        let all = source.topics.values().flatten().map(|m| m.1);
        (all.clone().min().unwrap_or(0), all.max().unwrap_or(0))
    };
    ensure!(
        replay["first_log_time_ns"] == first.to_string()
            && replay["last_log_time_ns"] == last.to_string(),
        "{replay:?}"
    );
    // Attachments: the same files, byte for byte.
    ensure!(
        copy.attachments.len() == source.attachments.len()
            && copy
                .attachments
                .iter()
                .zip(&source.attachments)
                .all(|(a, b)| a == b),
        "attachments differ: {:?} vs {:?}",
        copy.attachments.iter().map(|a| &a.name).collect::<Vec<_>>(),
        source
            .attachments
            .iter()
            .map(|a| &a.name)
            .collect::<Vec<_>>()
    );
    // Nothing dropped on the replay's bus hop, every sample received.
    let status = &copy.metadata["flexrec.stream_status"];
    for (topic, want) in expected {
        let line = status
            .get(topic)
            .with_context(|| format!("no status for {topic}"))?;
        ensure!(
            line.contains(&format!("received={} ", want.len()))
                && line.contains("gaps=0 transport_dropped=0 writer_dropped=0"),
            "{topic}: {line}"
        );
    }
    // One clock: the recorder's own status messages lie on the data's timebase.
    let own = copy
        .topics
        .get(STATUS)
        .context("no stream status messages")?;
    ensure!(
        own.iter().all(|m| m.1 >= first && m.1 <= last),
        "stream status stamped outside the data's span {first}..{last}: {:?}",
        own.iter().map(|m| m.1).collect::<Vec<_>>()
    );
    // `flexrec info` shows the source's span and counts.
    let info = h.run(h.flexrec().args(["info", "--json"]).arg(copy_file));
    let info: serde_json::Value = serde_json::from_slice(&info.stdout)?;
    ensure!(
        info["start_ns"] == first && info["end_ns"] == last,
        "info span {} .. {} != source {first} .. {last}",
        info["start_ns"],
        info["end_ns"]
    );
    for t in info["topics"].as_array().context("topics")? {
        let topic = t["topic"].as_str().unwrap_or_default();
        if let Some(want) = expected.get(topic) {
            ensure!(t["message_count"] == want.len(), "info {topic}: {t}");
        }
    }
    // The outside readers decode every message of the copy.
    let out = h.run(
        Command::new(venv_tool("python"))
            .arg(concat!(
                env!("CARGO_MANIFEST_DIR"),
                "/../tests/python/check_mcap.py"
            ))
            .arg(copy_file),
    );
    let report: serde_json::Value = serde_json::from_slice(&out.stdout).with_context(|| {
        format!(
            "check_mcap.py printed {}",
            String::from_utf8_lossy(&out.stdout)
        )
    })?;
    ensure!(
        report["errors"].as_array().is_some_and(|e| e.is_empty()),
        "outside readers: {}",
        report["errors"]
    );
    for reader in ["mcap_ros2", "rosbags"] {
        for (topic, want) in expected {
            ensure!(
                report[reader][topic] == want.len(),
                "outside reader {reader}: {topic} {} != {}",
                report[reader][topic],
                want.len()
            );
        }
    }
    Ok(())
}

#[test]
fn a_played_session_records_back_whole_in_both_orders_at_rate_1_and_4() -> Result<()> {
    let h = Harness::new("play_record_round_trip");
    let source_file = tiny_session(&h)?;
    let source = contents(&source_file)?;
    let messages: usize = expected_topics(&source, 1).values().map(Vec::len).sum();
    ensure!(messages > 500, "the source holds only {messages} messages");
    for (order, rate) in [
        (Order::RecordFirst, "1"),
        (Order::PlayFirst, "4"),
        (Order::PlayFirst, "1"),
        (Order::RecordFirst, "4"),
    ] {
        let name = format!("{order:?}_rate{rate}").to_lowercase();
        let (copy, recorder_stdout, _) =
            round_trip(&h, &source_file, order, &["--rate", rate], &name)?;
        ensure!(
            recorder_stdout.contains(" 0 dropped)"),
            "{name}: {recorder_stdout}"
        );
        check_copy(&h, &source, &copy, rate, 1).with_context(|| format!("{name}: {copy:?}"))?;
        eprintln!("{name}: {messages} messages round-tripped, 0 dropped");
    }
    Ok(())
}

#[test]
fn a_looped_playback_records_both_passes_without_a_loss_at_the_wrap() -> Result<()> {
    let h = Harness::new("play_loop_round_trip");
    let source_file = tiny_session(&h)?;
    let source = contents(&source_file)?;
    let (copy, recorder_stdout, player_stdout) = round_trip(
        &h,
        &source_file,
        Order::PlayFirst,
        &["--rate", "4", "--loop", "--passes", "2"],
        "loop",
    )?;
    ensure!(player_stdout.contains("in 2 pass(es)"), "{player_stdout}");
    ensure!(recorder_stdout.contains(" 0 dropped)"), "{recorder_stdout}");
    // Both passes whole; the bus sequence went on across the wrap (no gap, nothing missed at
    // the start of the second pass), while the file keeps the recorded sequence numbers.
    check_copy(&h, &source, &copy, "4", 2)
}

/// Sends SIGINT to `child` (how a user stops `flexrec record` and a holding `flexrec play`).
fn interrupt(child: &Child) -> Result<()> {
    let status = Command::new("kill")
        .args(["-INT", &child.id().to_string()])
        .status()?;
    ensure!(status.success(), "kill -INT {} failed", child.id());
    Ok(())
}

/// The `N` of a recorder's progress line (`... MB, N messages, D dropped`).
fn messages_in_progress_line(line: &str) -> Option<u64> {
    let before = line
        .split(" messages, ")
        .next()
        .filter(|b| b.len() < line.len())?;
    before.rsplit(' ').next()?.parse().ok()
}

/// A plain `flexrec record` (no plan, no `--from-play`) and `flexrec play`, in both orders at
/// the recorded rate and twice it: every played message is recorded once and as it was, the
/// single latched `/tf_static` included (a session's writer writes that topic itself, so the
/// catalogue of a plain recorder did not hold it before it was marked latched there), with the
/// transient-local QoS of the source.
#[test]
fn a_plain_recorder_records_every_played_message_once_in_both_orders_at_rate_1_and_2() -> Result<()>
{
    let h = Harness::new("play_into_plain_record");
    let source_file = tiny_session(&h)?;
    let source = contents(&source_file)?;
    ensure!(
        source.topics.get("/tf_static").map(Vec::len) == Some(1),
        "the source holds no single /tf_static"
    );
    ensure!(
        source
            .qos
            .get("/tf_static")
            .is_some_and(|q| q.contains("Latched")),
        "the source's /tf_static is not latched: {:?}",
        source.qos.get("/tf_static")
    );
    for (order, rate) in [
        (Order::RecordFirst, "2"),
        (Order::PlayFirst, "1"),
        (Order::PlayFirst, "2"),
        (Order::RecordFirst, "1"),
    ] {
        let name = format!("plain_{order:?}_rate{rate}").to_lowercase();
        let _one_at_a_time = flexrec_integration::session_lock();
        let domain = unique_domain(&name);
        let copy_file = h.path(&format!("{name}.mcap"));
        let record_cmd = || {
            let mut cmd = h.flexrec();
            cmd.args(["record", "--domain", &domain, "-o"])
                .arg(&copy_file)
                .stdout(Stdio::piped())
                .stderr(Stdio::piped());
            cmd
        };
        // The player waits for the recorder's receiver and its handshake, whenever it attaches.
        let play_cmd = || {
            let mut cmd = h.flexrec();
            cmd.arg("play")
                .arg(&source_file)
                .args(["--domain", &domain, "--rate", rate])
                .args(["--wait-for-subscribers", "1"])
                .stdout(Stdio::piped())
                .stderr(Stdio::piped());
            cmd
        };
        let (recorder, recorder_log, player) = match order {
            Order::RecordFirst => {
                let mut recorder = record_cmd().spawn()?;
                let log = wait_for_line(&mut recorder, "no session plan", Duration::from_secs(30))?;
                (recorder, log, play_cmd().output()?)
            }
            Order::PlayFirst => {
                let mut player = play_cmd().spawn()?;
                let player_log = wait_for_line(
                    &mut player,
                    "waiting for 1 subscriber",
                    Duration::from_secs(30),
                )?;
                let mut recorder = record_cmd().spawn()?;
                let log = wait_for_line(&mut recorder, "", Duration::from_secs(30))?;
                let mut out = player.wait_with_output()?;
                out.stderr = player_log
                    .join()
                    .unwrap_or_default()
                    .join("\n")
                    .into_bytes();
                (recorder, log, out)
            }
        };
        interrupt(&recorder)?;
        let recorded = recorder.wait_with_output()?;
        let recorder_stdout = String::from_utf8_lossy(&recorded.stdout).to_string();
        let logs = format!(
            "{name}: play: {}\n{}{}\nrecord: {}\n{recorder_stdout}{}",
            player.status,
            String::from_utf8_lossy(&player.stdout),
            String::from_utf8_lossy(&player.stderr),
            recorded.status,
            recorder_log.join().unwrap_or_default().join("\n"),
        );
        h.note(logs.clone());
        ensure!(
            player.status.success() && recorded.status.success(),
            "play or record failed:\n{logs}"
        );
        ensure!(
            recorder_stdout.contains(" 0 dropped)"),
            "{name}: {recorder_stdout}"
        );
        let copy = contents(&copy_file)?;
        check_messages(&source, &copy, 1).with_context(|| format!("{name}\n{logs}"))?;
        let messages: usize = expected_topics(&source, 1).values().map(Vec::len).sum();
        eprintln!("{name}: {messages} messages recorded once each, /tf_static included");
    }
    Ok(())
}

/// Recorders that start after `flexrec play --hold` has published everything still get the
/// latched `/tf_static`, once, from the bus's history (ROS 2 transient local), and nothing of
/// the volatile topics, whose samples went by before they subscribed: a plain `flexrec record`
/// and a `flexrec record --from-play`, which also gets the player's announcement late. At the
/// recorded rate and twice it.
#[test]
fn recorders_started_after_playback_get_the_latched_static_transforms_once() -> Result<()> {
    let h = Harness::new("late_recorder_latched");
    let source_file = tiny_session(&h)?;
    let source = contents(&source_file)?;
    let tf_static = source
        .topics
        .get("/tf_static")
        .filter(|m| m.len() == 1)
        .context("the source holds no single /tf_static")?
        .clone();
    for rate in ["1", "2"] {
        let name = format!("late_rate{rate}");
        let _one_at_a_time = flexrec_integration::session_lock();
        let domain = unique_domain(&name);
        // Nobody subscribed: the player plays at once, then holds.
        let mut player = h
            .flexrec()
            .arg("play")
            .arg(&source_file)
            .args(["--domain", &domain, "--rate", rate, "--hold"])
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()?;
        let player_log = wait_for_line(
            &mut player,
            "holding the latched topics",
            Duration::from_secs(60),
        )?;
        let mut recorders = Vec::new();
        for (kind, extra) in [("plain", None), ("from_play", Some("--from-play"))] {
            let file = h.path(&format!("{name}_{kind}.mcap"));
            let mut cmd = h.flexrec();
            cmd.arg("record")
                .args(extra)
                .args(["--domain", &domain, "-o"]);
            let mut recorder = cmd
                .arg(&file)
                .stdout(Stdio::piped())
                .stderr(Stdio::piped())
                .spawn()?;
            // Its progress line counts a message written: the history reached it.
            let log = wait_for_line_where(
                &mut recorder,
                |line| messages_in_progress_line(line).is_some_and(|n| n > 0),
                true,
                Duration::from_secs(60),
            )
            .with_context(|| format!("{name}: the {kind} recorder wrote nothing"))?;
            recorders.push((kind, file, recorder, log));
        }
        let mut logs = String::new();
        let mut ok = true;
        let mut files = Vec::new();
        for (kind, file, recorder, log) in recorders {
            interrupt(&recorder)?;
            let out = recorder.wait_with_output()?;
            ok &= out.status.success();
            let _ = write!(
                logs,
                "record {kind}: {}\n{}{}\n",
                out.status,
                String::from_utf8_lossy(&out.stdout),
                log.join().unwrap_or_default().join("\n")
            );
            files.push((kind, file));
        }
        interrupt(&player)?;
        let played = player.wait_with_output()?;
        let _ = write!(
            logs,
            "play: {}\n{}{}",
            played.status,
            String::from_utf8_lossy(&played.stdout),
            player_log.join().unwrap_or_default().join("\n")
        );
        h.note(format!("{name}:\n{logs}"));
        ensure!(
            ok && played.status.success(),
            "{name}: play or record failed:\n{logs}"
        );
        for (kind, file) in &files {
            let copy = contents(file)?;
            let got = copy.topics.get("/tf_static").cloned().unwrap_or_default();
            ensure!(
                got == tf_static,
                "{name} {kind}: /tf_static {:?} != the source's {:?}\n{logs}",
                got.iter()
                    .map(|m| (m.0, m.1, m.3.len()))
                    .collect::<Vec<_>>(),
                tf_static
                    .iter()
                    .map(|m| (m.0, m.1, m.3.len()))
                    .collect::<Vec<_>>()
            );
            ensure!(
                copy.qos
                    .get("/tf_static")
                    .is_some_and(|q| q.contains("Latched")),
                "{name} {kind}: /tf_static recorded as {:?}",
                copy.qos.get("/tf_static")
            );
            let others: Vec<(&String, usize)> = copy
                .topics
                .iter()
                .filter(|(t, _)| *t != "/tf_static" && *t != STATUS)
                .map(|(t, m)| (t, m.len()))
                .collect();
            ensure!(
                others.is_empty(),
                "{name} {kind}: volatile topics published before it subscribed reached it: {others:?}"
            );
            let status = copy
                .metadata
                .get("flexrec.stream_status")
                .and_then(|s| s.get("/tf_static"))
                .with_context(|| format!("{name} {kind}: no status for /tf_static"))?;
            ensure!(
                status.contains("received=1 ") && status.contains("gaps=0 "),
                "{name} {kind}: {status}"
            );
            if *kind == "from_play" {
                ensure!(
                    copy.metadata.contains_key("flexrec.replay")
                        && copy.attachments.len() == source.attachments.len(),
                    "{name}: the late --from-play recorder missed the announcement"
                );
            }
            eprintln!("{name} {kind}: /tf_static once from the history, nothing else");
        }
    }
    Ok(())
}
