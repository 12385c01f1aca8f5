//! Integration tests of the flexrec bus over iceoryx2: across processes, drop accounting, liveness, domains.
//!
//! Tests that need a second process start this test binary again with `FLEXREC_BUS_TEST_ROLE` set and only
//! the `peer_process_entry` test selected; that test then plays the requested publisher role.

use std::ops::ControlFlow;
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicU32, Ordering};
use std::time::{Duration, Instant};

use anyhow::{Context, bail, ensure};
use flexrec_bus::{
    BusDomain, BusError, BusEvent, IoxReceiver, IoxTransport, Publisher, QosClass, Receiver,
    SampleHeader, SampleTimes, TopicSpec, Transport,
};

const ROLE_ENV: &str = "FLEXREC_BUS_TEST_ROLE";
const FRAME_TOPIC: &str = "/kinect_0/color/image_raw";
const TICK_TOPIC: &str = "/kinect_0/heartbeat";
const MAX_FRAME: usize = 3 * 1024 * 1024;

fn unique_domain(test: &str) -> BusDomain {
    static N: AtomicU32 = AtomicU32::new(0);
    let n = N.fetch_add(1, Ordering::Relaxed);
    BusDomain::new(&format!("t{}_{n}_{test}", std::process::id())).unwrap()
}

fn frame_topic() -> TopicSpec {
    TopicSpec::new(FRAME_TOPIC, QosClass::Reliable { depth: 4 })
        .unwrap()
        .initial_max_len(64 * 1024)
}

fn tick_topic() -> TopicSpec {
    TopicSpec::new(TICK_TOPIC, QosClass::BestEffort { depth: 8 }).unwrap()
}

/// Payload length of sample `seq` in the cross-process stream: small, medium and frame-sized samples,
/// including empty ones and the 3 MiB maximum.
fn frame_len(seq: u64) -> usize {
    match seq % 10 {
        0 => 0,
        1 => 1,
        2 => MAX_FRAME,
        3 => 1280 * 720 * 3,
        4 => 1_500_000,
        _ => ((seq * 7919 * 131) % 1_600_000) as usize,
    }
}

fn frame_byte(seq: u64, i: usize) -> u8 {
    (seq as usize)
        .wrapping_mul(31)
        .wrapping_add(i)
        .wrapping_mul(2654435761) as u8
        ^ (i >> 8) as u8
}

fn frame_times(seq: u64) -> SampleTimes {
    let t = SampleTimes::device(seq as i64 * 1000 - 5).with_user_flags(seq as u16);
    if seq.is_multiple_of(2) {
        t.with_log_time(seq as i64 * 7)
    } else {
        t
    }
}

fn spawn_peer(role: &str) -> anyhow::Result<Child> {
    Command::new(std::env::current_exe()?)
        .args([
            "--exact",
            "peer_process_entry",
            "--nocapture",
            "--test-threads=1",
        ])
        .env(ROLE_ENV, role)
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .spawn()
        .context("spawning the peer process")
}

fn wait_for_receiver(publisher: &impl Publisher) -> anyhow::Result<()> {
    let deadline = Instant::now() + Duration::from_secs(20);
    while publisher.receivers() == 0 {
        ensure!(Instant::now() < deadline, "no receiver connected");
        std::thread::sleep(Duration::from_millis(2));
    }
    Ok(())
}

/// The publisher roles of the peer process.
fn run_role(role: &str) -> anyhow::Result<()> {
    let parts: Vec<&str> = role.split(':').collect();
    match parts.as_slice() {
        ["frames", domain, count] => {
            let transport = IoxTransport::new(&BusDomain::new(domain)?, "kinect_0")?;
            let mut publisher = transport.publisher(&frame_topic())?;
            wait_for_receiver(&publisher)?;
            let count: u64 = count.parse()?;
            let mut scratch = Vec::with_capacity(MAX_FRAME);
            for seq in 0..count {
                let len = frame_len(seq);
                // All three publish paths, in turn.
                let sent = match seq % 3 {
                    0 => publisher.publish_with(len, frame_times(seq), |buf| {
                        for (i, b) in buf.iter_mut().enumerate() {
                            *b = frame_byte(seq, i);
                        }
                    })?,
                    1 => {
                        scratch.clear();
                        scratch.extend((0..len).map(|i| frame_byte(seq, i)));
                        publisher.publish_bytes(&scratch, frame_times(seq))?
                    }
                    _ => publisher.publish_with_writer(len + 4096, frame_times(seq), |w| {
                        use std::io::Write;
                        scratch.clear();
                        scratch.extend((0..len).map(|i| frame_byte(seq, i)));
                        for chunk in scratch.chunks(10_000) {
                            w.write_all(chunk)?;
                        }
                        Ok(())
                    })?,
                };
                ensure!(sent == seq, "publisher returned seq {sent}, expected {seq}");
            }
            Ok(())
        }
        ["ticks_forever", domain, rest @ ..] => {
            let transport = IoxTransport::new(&BusDomain::new(domain)?, "kinect_0")?;
            let mut publisher = transport.publisher(&tick_topic())?;
            for seq in 0.. {
                publisher.publish_bytes(&u64::to_le_bytes(seq), SampleTimes::device(seq as i64))?;
                // `ticks_forever:DOMAIN:FILE` says when every resource of the peer exists.
                if seq == 0
                    && let [ready] = rest
                {
                    std::fs::write(ready, b"publishing")?;
                }
                std::thread::sleep(Duration::from_millis(5));
            }
            Ok(())
        }
        _ => bail!("unknown role {role:?}"),
    }
}

#[test]
fn peer_process_entry() {
    // Without the role variable this is the ordinary test run: the role is played only in peer processes.
    if let Ok(role) = std::env::var(ROLE_ENV)
        && let Err(e) = run_role(&role)
    {
        eprintln!("peer role {role:?} failed: {e:#}");
        std::process::exit(2);
    }
}

#[test]
fn cross_process_samples_arrive_intact() -> anyhow::Result<()> {
    let domain = unique_domain("frames");
    let transport = IoxTransport::new(&domain, "writer")?;
    let mut receiver = transport.receiver(&[frame_topic()])?;
    const COUNT: u64 = 120;
    let mut child = spawn_peer(&format!("frames:{}:{COUNT}", domain.name()))?;

    let mut next = 0u64;
    let mut failures = Vec::new();
    let (mut joined, mut left, mut died) = (Vec::new(), Vec::new(), 0);
    let deadline = Instant::now() + Duration::from_secs(60);
    while next < COUNT && Instant::now() < deadline {
        receiver.wait(Duration::from_millis(100), |event| match event {
            BusEvent::Sample {
                topic,
                header,
                payload,
            } => {
                // The publish wall time cannot be predicted; it must be recent and is taken as is.
                let now_ns = std::time::SystemTime::now()
                    .duration_since(std::time::UNIX_EPOCH)
                    .map(|d| d.as_nanos() as i64)
                    .unwrap_or(0);
                if !(now_ns - 120_000_000_000..=now_ns).contains(&header.publish_wall_ns) {
                    failures.push(format!(
                        "seq {next}: publish wall time {} is not recent",
                        header.publish_wall_ns
                    ));
                }
                let expected_header = SampleHeader {
                    payload_len: frame_len(next) as u64,
                    publish_wall_ns: header.publish_wall_ns,
                    ..frame_times(next)
                        .with_user_flags(next as u16)
                        .header_for_test(next)
                };
                if topic != 0 || header != expected_header {
                    failures.push(format!(
                        "seq {next}: header {header:?}, expected {expected_header:?}"
                    ));
                }
                let len_ok = payload.len() == frame_len(next);
                let bytes_ok = payload
                    .iter()
                    .enumerate()
                    .all(|(i, b)| *b == frame_byte(next, i));
                if !len_ok || !bytes_ok {
                    failures.push(format!(
                        "seq {next}: payload of {} bytes differs",
                        payload.len()
                    ));
                }
                next += 1;
            }
            BusEvent::PublisherJoined { peer, .. } => joined.push(peer),
            BusEvent::PublisherLeft { peer, .. } => left.push(peer),
            BusEvent::PublisherDied { .. } => died += 1,
            BusEvent::Tick => {}
        })?;
    }
    let status = child.wait()?;
    ensure!(status.success(), "peer failed: {status}");
    ensure!(failures.is_empty(), "{failures:#?}");
    ensure!(next == COUNT, "received {next} of {COUNT} samples");

    // The publisher left when the peer exited; the receiver notices on its next liveness check.
    receiver.check_liveness(|event| match event {
        BusEvent::PublisherJoined { peer, .. } => joined.push(peer),
        BusEvent::PublisherLeft { peer, .. } => left.push(peer),
        BusEvent::PublisherDied { .. } => died += 1,
        _ => {}
    })?;
    ensure!(
        joined.len() == 1 && joined[0].node_name == "kinect_0",
        "joined: {joined:?}"
    );
    ensure!(
        joined[0].pid == Some(child.id() as i32),
        "joined: {joined:?}"
    );
    ensure!(left == joined && died == 0, "left {left:?}, died {died}");

    let stats = &receiver.stats()[0];
    assert_eq!(stats.topic, FRAME_TOPIC);
    assert_eq!(stats.received, COUNT);
    assert_eq!(stats.published_seen, COUNT);
    assert_eq!(
        (stats.gaps, stats.missed_at_start, stats.dropped()),
        (0, 0, 0)
    );
    let bytes: u64 = (0..COUNT).map(|s| frame_len(s) as u64).sum();
    assert_eq!(stats.bytes, bytes);
    assert_eq!(stats.publishers_alive, 0);
    Ok(())
}

/// Rebuilds the header the publisher stamps, from the same times (the crate builds it privately).
trait HeaderForTest {
    fn header_for_test(&self, seq: u64) -> SampleHeader;
}

impl HeaderForTest for SampleTimes {
    fn header_for_test(&self, seq: u64) -> SampleHeader {
        SampleHeader {
            seq,
            device_time_ns: self.device_time_ns,
            log_time_ns: self.log_time_ns.unwrap_or(0),
            payload_len: 0,
            flags: (u32::from(self.user_flags) << 16)
                | (u32::from(self.log_time_ns.is_some()) * flexrec_bus::FLAG_LOG_TIME_VALID),
            source_seq: 0,
            publish_wall_ns: 0,
        }
    }
}

#[test]
fn reliable_stream_with_slow_receiver_loses_nothing() -> anyhow::Result<()> {
    let domain = unique_domain("reliable");
    let spec = TopicSpec::new("/ur5/joint_states", QosClass::Reliable { depth: 8 })?;
    let writer = IoxTransport::new(&domain, "writer")?;
    let mut receiver = writer.receiver(std::slice::from_ref(&spec))?;
    let device = IoxTransport::new(&domain, "ur5")?;
    let mut publisher = device.publisher(&spec)?;
    const COUNT: u64 = 300;
    let sender = std::thread::Builder::new()
        .name("ur5-publisher".into())
        .spawn(move || -> Result<(u64, Duration), BusError> {
            let start = Instant::now();
            for seq in 0..COUNT {
                publisher.publish_bytes(&seq.to_le_bytes(), SampleTimes::device(seq as i64))?;
            }
            Ok((publisher.stats().published, start.elapsed()))
        })?;

    let mut seqs = Vec::new();
    let deadline = Instant::now() + Duration::from_secs(30);
    while (seqs.len() as u64) < COUNT && Instant::now() < deadline {
        receiver.wait(Duration::from_millis(100), |event| {
            if let BusEvent::Sample {
                header, payload, ..
            } = event
            {
                // A slow consumer: 1 ms per sample, far slower than the publisher.
                std::thread::sleep(Duration::from_millis(1));
                assert_eq!(payload, header.seq.to_le_bytes());
                seqs.push(header.seq);
            }
        })?;
    }
    let (published, send_time) = sender.join().expect("publisher thread panicked")?;
    assert_eq!(published, COUNT);
    assert_eq!(seqs, (0..COUNT).collect::<Vec<_>>());
    let stats = &receiver.stats()[0];
    assert_eq!((stats.received, stats.dropped()), (COUNT, 0));
    // The publisher was held back by the full queue rather than dropping: it could not finish before the
    // receiver had taken all but `depth` samples at 1 ms each.
    assert!(
        send_time >= Duration::from_millis(COUNT - 8 - 20),
        "publisher finished in {send_time:?}: it did not wait for the receiver"
    );
    Ok(())
}

#[test]
fn best_effort_stream_with_stalled_receiver_counts_drops_exactly() -> anyhow::Result<()> {
    let domain = unique_domain("besteffort");
    let spec = TopicSpec::new(
        "/kinect_1/depth/image_raw",
        QosClass::BestEffort { depth: 4 },
    )?
    .initial_max_len(1024);
    let writer = IoxTransport::new(&domain, "writer")?;
    let mut receiver = writer.receiver(std::slice::from_ref(&spec))?;
    let device = IoxTransport::new(&domain, "kinect_1")?;
    let mut publisher = device.publisher(&spec)?;

    let mut got = Vec::new();
    let take = |receiver: &mut IoxReceiver, got: &mut Vec<u64>| -> anyhow::Result<()> {
        receiver.poll(|event| {
            if let BusEvent::Sample { header, .. } = event {
                got.push(header.seq);
            }
        })?;
        Ok(())
    };
    publisher.publish_bytes(&[1; 1000], SampleTimes::device(0))?;
    take(&mut receiver, &mut got)?;
    assert_eq!(got, [0]);

    // The receiver stalls while the camera keeps going; the camera must never block.
    const MORE: u64 = 250;
    for i in 1..=MORE {
        publisher.publish_with(1000, SampleTimes::device(i as i64), |buf| buf.fill(i as u8))?;
    }
    take(&mut receiver, &mut got)?;
    assert_eq!(
        got,
        [0, MORE - 3, MORE - 2, MORE - 1, MORE],
        "the newest 4 survive"
    );

    let published = publisher.stats().published;
    let stats = &receiver.stats()[0];
    assert_eq!(published, MORE + 1);
    assert_eq!(stats.published_seen, published);
    assert_eq!(stats.received, 5);
    assert_eq!(stats.dropped(), published - stats.received);
    assert_eq!(
        (stats.gaps, stats.gap_events, stats.missed_at_start),
        (MORE - 4, 1, 0)
    );
    assert_eq!(stats.queue_capacity, 4);
    assert_eq!(stats.queue_high_water, 4);
    Ok(())
}

#[test]
fn killed_publisher_process_is_reported_dead() -> anyhow::Result<()> {
    let domain = unique_domain("kill");
    let transport =
        IoxTransport::new(&domain, "writer")?.liveness_interval(Duration::from_millis(50));
    let mut receiver = transport.receiver(&[tick_topic()])?;
    let mut child = spawn_peer(&format!("ticks_forever:{}", domain.name()))?;
    let pid = child.id() as i32;

    let mut samples = 0u64;
    let mut joined = None;
    let mut died = None;
    let mut killed_at = None;
    let start = Instant::now();
    let end = receiver.run(|event| {
        match event {
            BusEvent::Sample {
                payload, header, ..
            } => {
                assert_eq!(payload, header.seq.to_le_bytes());
                samples += 1;
            }
            BusEvent::PublisherJoined { peer, .. } => joined = Some(peer),
            BusEvent::PublisherDied { topic, peer } => {
                assert_eq!(topic, 0);
                died = Some(peer);
                return ControlFlow::Break(());
            }
            _ => {}
        }
        if samples >= 20 && killed_at.is_none() {
            child.kill().expect("killing the peer");
            killed_at = Some(Instant::now());
        }
        if start.elapsed() > Duration::from_secs(30) {
            return ControlFlow::Break(());
        }
        ControlFlow::Continue(())
    })?;
    let _ = child.wait();
    assert_eq!(end, flexrec_bus::RunEnd::Stopped);
    let joined = joined.context("publisher never reported as joined")?;
    let died = died.context("publisher death never reported")?;
    assert_eq!(joined.node_name, "kinect_0");
    assert_eq!(died.node_name, "kinect_0");
    assert_eq!(died.pid, Some(pid));
    let latency = killed_at.expect("killed").elapsed();
    assert!(
        latency < Duration::from_secs(5),
        "death noticed after {latency:?}"
    );
    let stats = &receiver.stats()[0];
    assert_eq!((stats.publishers_died, stats.publishers_alive), (1, 0));
    assert!(stats.received >= 20);

    // Cleaning up: nothing is touched while a node of the domain lives; once the last one is
    // gone, nothing of the domain is left in /dev/shm, not even what the killed process held.
    let prefix = domain.file_prefix();
    let in_shm = || -> usize {
        std::fs::read_dir("/dev/shm")
            .map(|d| {
                d.flatten()
                    .filter(|e| e.file_name().to_string_lossy().starts_with(&prefix))
                    .count()
            })
            .unwrap_or(0)
    };
    let busy = flexrec_bus::remove_domain_files(&domain)?;
    assert!(busy.alive_nodes >= 1, "{busy:?}");
    assert_eq!(busy.files_removed, 0, "{busy:?}");
    drop(receiver);
    drop(transport);
    let cleaned = flexrec_bus::remove_domain_files(&domain)?;
    assert_eq!(cleaned.alive_nodes, 0, "{cleaned:?}");
    assert!(cleaned.files_removed > 0, "{cleaned:?}");
    assert_eq!(in_shm(), 0, "files of {} left in /dev/shm", domain.name());
    Ok(())
}

#[test]
fn sessions_with_different_domains_do_not_see_each_other() -> anyhow::Result<()> {
    let a = unique_domain("iso_a");
    let b = unique_domain("iso_b");
    let spec = tick_topic();
    let writer_a = IoxTransport::new(&a, "writer")?;
    let writer_b = IoxTransport::new(&b, "writer")?;
    let mut recv_a = writer_a.receiver(std::slice::from_ref(&spec))?;
    let mut recv_b = writer_b.receiver(std::slice::from_ref(&spec))?;
    let device_a = IoxTransport::new(&a, "kinect_0")?;
    let mut publisher = device_a.publisher(&spec)?;
    assert_eq!(
        publisher.receivers(),
        1,
        "only domain a's receiver is connected"
    );
    for seq in 0..6u64 {
        publisher.publish_bytes(&seq.to_le_bytes(), SampleTimes::device(0))?;
    }
    let (mut got_a, mut got_b, mut events_b) = (0, 0, 0);
    for _ in 0..3 {
        recv_a.wait(Duration::from_millis(50), |e| {
            if matches!(e, BusEvent::Sample { .. }) {
                got_a += 1
            }
        })?;
        recv_b.wait(Duration::from_millis(50), |_| events_b += 1)?;
    }
    recv_b.check_liveness(|_| events_b += 1)?;
    got_b += recv_b.stats()[0].received;
    assert_eq!(got_a, 6);
    assert_eq!((got_b, events_b), (0, 0));
    assert_eq!(recv_a.stats()[0].publishers_alive, 1);
    assert_eq!(recv_b.stats()[0].publishers_alive, 0);
    Ok(())
}

/// CPU time of the calling thread, from /proc (utime + stime, in clock ticks of normally 10 ms).
fn thread_cpu_ticks() -> anyhow::Result<u64> {
    let stat = std::fs::read_to_string("/proc/thread-self/stat")?;
    let after_comm = stat.rsplit_once(')').context("stat format")?.1;
    let fields: Vec<&str> = after_comm.split_whitespace().collect();
    // Fields after the command name start at field 3 (state); utime is field 14, stime 15.
    Ok(fields[11].parse::<u64>()? + fields[12].parse::<u64>()?)
}

#[test]
fn idle_receiver_sleeps_instead_of_spinning() -> anyhow::Result<()> {
    let domain = unique_domain("idle");
    let transport =
        IoxTransport::new(&domain, "writer")?.liveness_interval(Duration::from_millis(100));
    let mut receiver = transport.receiver(&[frame_topic(), tick_topic()])?;
    let before = thread_cpu_ticks()?;
    let start = Instant::now();
    let mut ticks = 0;
    receiver.run(|event| {
        if matches!(event, BusEvent::Tick) {
            ticks += 1;
        }
        if start.elapsed() >= Duration::from_secs(2) {
            ControlFlow::Break(())
        } else {
            ControlFlow::Continue(())
        }
    })?;
    let used = thread_cpu_ticks()? - before;
    assert!(ticks >= 10, "only {ticks} liveness ticks in 2 s");
    // A spinning loop would use about 200 ticks in 2 s; a sleeping one rounds to 0-2.
    assert!(used <= 4, "idle receiver used {used} CPU ticks in 2 s");
    Ok(())
}

#[test]
fn writer_errors_send_nothing_and_name_the_topic() -> anyhow::Result<()> {
    let domain = unique_domain("werr");
    let spec = tick_topic();
    let writer = IoxTransport::new(&domain, "writer")?;
    let mut receiver = writer.receiver(std::slice::from_ref(&spec))?;
    let device = IoxTransport::new(&domain, "dev")?;
    let mut publisher = device.publisher(&spec)?;
    let err = publisher
        .publish_with_writer(8, SampleTimes::device(0), |w| {
            use std::io::Write;
            w.write_all(&[0; 20])
        })
        .unwrap_err();
    assert!(
        matches!(err, BusError::Serialize { max_len: 8, .. }),
        "{err:?}"
    );
    assert!(err.to_string().contains(TICK_TOPIC), "{err}");
    // In-place serialisation of fewer bytes than loaned carries exactly the bytes written.
    let seq = publisher.publish_with_writer(64, SampleTimes::device(0), |w| {
        use std::io::Write;
        w.write_all(b"cdr")
    })?;
    assert_eq!(seq, 0, "the failed sample consumed no sequence number");
    let mut payloads = Vec::new();
    receiver.wait(Duration::from_millis(500), |e| {
        if let BusEvent::Sample { payload, .. } = e {
            payloads.push(payload.to_vec());
        }
    })?;
    assert_eq!(payloads, [b"cdr".to_vec()]);
    Ok(())
}

#[test]
fn mismatched_qos_on_one_topic_is_a_typed_error() -> anyhow::Result<()> {
    let domain = unique_domain("qos");
    let writer = IoxTransport::new(&domain, "writer")?;
    let _receiver = writer.receiver(&[TopicSpec::new(
        "/ati/wrench",
        QosClass::Reliable { depth: 16 },
    )?])?;
    let device = IoxTransport::new(&domain, "ati")?;
    let err = device
        .publisher(&TopicSpec::new(
            "/ati/wrench",
            QosClass::BestEffort { depth: 16 },
        )?)
        .unwrap_err();
    assert!(matches!(err, BusError::ServiceMismatch(_)), "{err:?}");
    let msg = err.to_string();
    assert!(
        msg.contains("/ati/wrench")
            && msg.contains("delivery policy reliable")
            && msg.contains("needs best effort")
            && msg.contains("--domain"),
        "{msg}"
    );
    // A deeper queue than the existing service holds names both depths.
    let err = device
        .publisher(&TopicSpec::new(
            "/ati/wrench",
            QosClass::Reliable { depth: 512 },
        )?)
        .unwrap_err();
    let msg = err.to_string();
    assert!(
        msg.contains("receiver queue depth 16") && msg.contains("needs 512"),
        "{msg}"
    );
    Ok(())
}

#[test]
fn an_announcement_reaches_listeners_that_start_before_and_after_it() -> anyhow::Result<()> {
    let domain = unique_domain("announce");
    let early = IoxTransport::new(&domain, "early")?.announcement_listener("play")?;
    let player = IoxTransport::new(&domain, "player")?;
    let text = vec![7u8; 300_000];
    let announcer = player.announce("play", &text)?;
    assert_eq!(announcer.listeners(), 1);
    assert_eq!(early.try_take()?.as_deref(), Some(&text[..]));
    assert_eq!(early.try_take()?, None, "an announcement is taken once");
    let late_transport = IoxTransport::new(&domain, "late")?;
    let late = late_transport.announcement_listener("play")?;
    assert_eq!(announcer.listeners(), 2);
    announcer.refresh()?;
    assert_eq!(late.try_take()?.as_deref(), Some(&text[..]));
    // Without a refresh, the announcer's own thread hands it over.
    let later = late_transport.announcement_listener("play")?;
    let deadline = Instant::now() + Duration::from_secs(20);
    let got = loop {
        if let Some(got) = later.try_take()? {
            break got;
        }
        ensure!(Instant::now() < deadline, "the later listener got nothing");
        std::thread::sleep(Duration::from_millis(5));
    };
    assert_eq!(got, text);
    let err = late_transport.announce("play", b"x").unwrap_err();
    assert!(
        err.to_string().contains("another process announces play"),
        "{err}"
    );
    Ok(())
}

/// Receives from `receiver` until `done` holds for the sequence numbers and payloads received so
/// far, or fails after a deadline.
fn receive_until(
    receiver: &mut IoxReceiver,
    got: &mut Vec<(u64, Vec<u8>)>,
    done: impl Fn(&[(u64, Vec<u8>)]) -> bool,
) -> anyhow::Result<()> {
    let deadline = Instant::now() + Duration::from_secs(20);
    while !done(got) {
        ensure!(
            Instant::now() < deadline,
            "timed out; received {:?}",
            got.iter().map(|s| s.0).collect::<Vec<_>>()
        );
        receiver.wait(Duration::from_millis(100), |event| {
            if let BusEvent::Sample {
                header, payload, ..
            } = event
            {
                got.push((header.seq, payload.to_vec()));
            }
        })?;
    }
    Ok(())
}

#[test]
fn a_latched_topic_reaches_late_receivers_and_early_ones_exactly_once() -> anyhow::Result<()> {
    let domain = unique_domain("latched");
    let spec = TopicSpec::new("/tf_static", QosClass::Reliable { depth: 8 })?
        .max_subscribers(3)
        .latched(1)?;
    let rig = IoxTransport::new(&domain, "rig")?;
    let mut publisher = rig.publisher(&spec)?;
    let early_transport = IoxTransport::new(&domain, "early")?;
    let mut early = early_transport.receiver(std::slice::from_ref(&spec))?;
    let seqs = |got: &[(u64, Vec<u8>)]| got.iter().map(|s| s.0).collect::<Vec<_>>();
    let payload = |seq: u64| format!("static transforms, version {seq}").into_bytes();
    publisher.publish_bytes(&payload(0), SampleTimes::device(0))?;
    let mut early_got = Vec::new();
    receive_until(&mut early, &mut early_got, |g| !g.is_empty())?;

    // Subscribed after the only sample, and the publisher sends nothing more: the history
    // reaches it all the same.
    let late_transport = IoxTransport::new(&domain, "late")?;
    let mut late = late_transport.receiver(std::slice::from_ref(&spec))?;
    let mut late_got = Vec::new();
    receive_until(&mut late, &mut late_got, |g| !g.is_empty())?;
    assert_eq!(late_got, vec![(0, payload(0))]);

    // The next sample reaches both once; a duplicate of the first would be queued before it.
    publisher.publish_bytes(&payload(1), SampleTimes::device(1))?;
    receive_until(&mut early, &mut early_got, |g| g.iter().any(|s| s.0 == 1))?;
    receive_until(&mut late, &mut late_got, |g| g.iter().any(|s| s.0 == 1))?;
    assert_eq!(early_got, vec![(0, payload(0)), (1, payload(1))]);
    assert_eq!(seqs(&late_got), vec![0, 1]);

    // A history of one: a receiver subscribing now gets the newest sample only.
    let third_transport = IoxTransport::new(&domain, "third")?;
    let mut third = third_transport.receiver(std::slice::from_ref(&spec))?;
    let mut third_got = Vec::new();
    receive_until(&mut third, &mut third_got, |g| !g.is_empty())?;
    publisher.publish_bytes(&payload(2), SampleTimes::device(2))?;
    receive_until(&mut third, &mut third_got, |g| g.iter().any(|s| s.0 == 2))?;
    assert_eq!(third_got, vec![(1, payload(1)), (2, payload(2))]);
    receive_until(&mut early, &mut early_got, |g| g.iter().any(|s| s.0 == 2))?;
    assert_eq!(seqs(&early_got), vec![0, 1, 2]);
    assert_eq!(early.stats()[0].gaps, 0);
    assert_eq!(third.stats()[0].gaps, 0);

    // A volatile topic keeps nothing for a receiver that subscribes after a sample.
    let volatile = TopicSpec::new("/tf", QosClass::Reliable { depth: 8 })?;
    let mut volatile_publisher = rig.publisher(&volatile)?;
    volatile_publisher.publish_bytes(&payload(0), SampleTimes::device(0))?;
    let mut volatile_late = late_transport.receiver(std::slice::from_ref(&volatile))?;
    volatile_publisher.publish_bytes(&payload(1), SampleTimes::device(1))?;
    let mut volatile_got = Vec::new();
    receive_until(&mut volatile_late, &mut volatile_got, |g| {
        g.iter().any(|s| s.0 == 1)
    })?;
    assert_eq!(seqs(&volatile_got), vec![1]);
    Ok(())
}

#[test]
fn a_latched_topic_and_a_volatile_service_of_the_same_name_are_told_apart() -> anyhow::Result<()> {
    let domain = unique_domain("latched_qos");
    let volatile = TopicSpec::new("/tf_static", QosClass::Reliable { depth: 512 })?;
    let latched = volatile.clone().latched(1)?;
    // A process that created the topic without a history: a latched publisher cannot keep its
    // sample there, and says so.
    let old = IoxTransport::new(&domain, "old_build")?;
    let _volatile_receiver = old.receiver(std::slice::from_ref(&volatile))?;
    let player = IoxTransport::new(&domain, "player")?;
    let err = player.publisher(&latched).unwrap_err();
    assert!(matches!(err, BusError::ServiceMismatch(_)), "{err:?}");
    let msg = err.to_string();
    assert!(
        msg.contains("/tf_static")
            && msg.contains("history (samples kept for late receivers) 0")
            && msg.contains("needs 1"),
        "{msg}"
    );
    // The other way round, a receiver that asks for no history opens a latched topic (and gets
    // the history all the same).
    let other = unique_domain("latched_open");
    let rig = IoxTransport::new(&other, "rig")?;
    let mut publisher = rig.publisher(&latched)?;
    publisher.publish_bytes(b"rig", SampleTimes::device(0))?;
    let reader = IoxTransport::new(&other, "reader")?;
    let mut receiver = reader.receiver(std::slice::from_ref(&volatile))?;
    let mut got = Vec::new();
    receive_until(&mut receiver, &mut got, |g| !g.is_empty())?;
    assert_eq!(got, vec![(0, b"rig".to_vec())]);
    Ok(())
}

#[test]
fn publishers_wait_for_receivers_that_subscribe_after_them() -> anyhow::Result<()> {
    let domain = unique_domain("late_receiver");
    let spec = TopicSpec::new("/ur5/pose", QosClass::Reliable { depth: 2 })?;
    let device = IoxTransport::new(&domain, "ur5")?;
    let mut publisher = device.publisher(&spec)?;
    assert_eq!(flexrec_bus::receiver_nodes(&[&publisher]), 0);
    assert_eq!(
        flexrec_bus::handshake(&[&publisher], 1, Duration::from_millis(50))?,
        0,
        "nobody acknowledges an empty domain"
    );
    const COUNT: u64 = 100;
    let writer = IoxTransport::new(&domain, "writer")?;
    let mut receiver = writer.receiver(std::slice::from_ref(&spec))?;
    let receiving = std::thread::Builder::new()
        .name("bus-receiver".into())
        .spawn(move || -> Result<Vec<u64>, BusError> {
            let mut seqs = Vec::new();
            let start = Instant::now();
            receiver.run(|event| {
                if let BusEvent::Sample { header, .. } = event {
                    seqs.push(header.seq);
                }
                if seqs.len() as u64 == COUNT || start.elapsed() > Duration::from_secs(20) {
                    ControlFlow::Break(())
                } else {
                    ControlFlow::Continue(())
                }
            })?;
            Ok(seqs)
        })?;
    assert_eq!(flexrec_bus::receiver_nodes(&[&publisher]), 1);
    assert_eq!(
        flexrec_bus::handshake(&[&publisher], 1, Duration::from_secs(5))?,
        1
    );
    // Attached: sending at full speed into the two-sample queue loses nothing.
    for seq in 0..COUNT {
        publisher.publish_bytes(
            &seq.to_le_bytes(),
            SampleTimes::device(0).with_source_seq(7),
        )?;
    }
    let seqs = receiving.join().expect("receiver thread panicked")?;
    assert_eq!(seqs, (0..COUNT).collect::<Vec<_>>());
    assert_eq!(publisher.stats().delivery_timeouts, 0);
    Ok(())
}

#[test]
fn reliable_publisher_gives_up_on_a_wedged_receiver_after_the_block_timeout() -> anyhow::Result<()>
{
    let domain = unique_domain("wedged");
    // Long enough that scheduling delays on a loaded machine stay small against it.
    let timeout = Duration::from_millis(500);
    let spec =
        TopicSpec::new("/timecode/ltc", QosClass::Reliable { depth: 2 })?.block_timeout(timeout);
    let writer = IoxTransport::new(&domain, "writer")?;
    let mut receiver = writer.receiver(std::slice::from_ref(&spec))?;
    let device = IoxTransport::new(&domain, "ltc")?;
    let mut publisher = device.publisher(&spec)?;
    let mut seqs = Vec::new();
    let mut take = |receiver: &mut IoxReceiver| -> anyhow::Result<()> {
        receiver.poll(|e| {
            if let BusEvent::Sample { header, .. } = e {
                seqs.push(header.seq)
            }
        })?;
        Ok(())
    };
    // The receiver attaches to the new publisher on its next drain.
    take(&mut receiver)?;
    let start = Instant::now();
    for seq in 0..5u64 {
        publisher.publish_bytes(&seq.to_le_bytes(), SampleTimes::device(0))?;
    }
    let blocked = start.elapsed();
    // Two fit the queue; the third waited the block timeout and was given up, the next two were given up
    // at once (three waits would take at least three timeouts).
    assert_eq!(publisher.stats().delivery_timeouts, 3);
    assert!(
        blocked >= timeout && blocked < timeout * 5 / 2,
        "{blocked:?}"
    );
    take(&mut receiver)?;
    // The receiver took samples again: the next full queue makes the publisher wait again.
    publisher.publish_bytes(&5u64.to_le_bytes(), SampleTimes::device(0))?;
    publisher.publish_bytes(&6u64.to_le_bytes(), SampleTimes::device(0))?;
    let start = Instant::now();
    publisher.publish_bytes(&7u64.to_le_bytes(), SampleTimes::device(0))?;
    assert!(start.elapsed() >= timeout, "{:?}", start.elapsed());
    assert_eq!(publisher.stats().delivery_timeouts, 4);
    take(&mut receiver)?;
    assert_eq!(seqs, [0, 1, 5, 6]);
    let stats = &receiver.stats()[0];
    assert_eq!((stats.gaps, stats.dropped()), (3, 3));
    Ok(())
}

#[test]
fn reliable_publisher_starting_at_full_speed_loses_nothing() -> anyhow::Result<()> {
    let domain = unique_domain("startup");
    let spec = TopicSpec::new("/ur5/wrench", QosClass::Reliable { depth: 2 })?;
    let writer = IoxTransport::new(&domain, "writer")?;
    let mut receiver = writer.receiver(std::slice::from_ref(&spec))?;
    const COUNT: u64 = 200;
    let receiving = std::thread::Builder::new()
        .name("bus-receiver".into())
        .spawn(move || -> Result<Vec<u64>, BusError> {
            let mut seqs = Vec::new();
            let start = Instant::now();
            receiver.run(|event| {
                if let BusEvent::Sample { header, .. } = event {
                    seqs.push(header.seq);
                }
                if seqs.len() as u64 == COUNT || start.elapsed() > Duration::from_secs(20) {
                    ControlFlow::Break(())
                } else {
                    ControlFlow::Continue(())
                }
            })?;
            Ok(seqs)
        })?;
    // The receiver has not attached to this publisher yet (its thread may not even run yet);
    // creating it waits for the attach, so sending at full speed right away must not overflow
    // the two-sample queue.
    let device = IoxTransport::new(&domain, "ur5")?;
    let mut publisher = device.publisher(&spec)?;
    for seq in 0..COUNT {
        publisher.publish_bytes(&seq.to_le_bytes(), SampleTimes::device(0))?;
    }
    let seqs = receiving.join().expect("receiver thread panicked")?;
    assert_eq!(seqs, (0..COUNT).collect::<Vec<_>>());
    assert_eq!(publisher.stats().delivery_timeouts, 0);
    Ok(())
}

/// Files named with `prefix` in `/dev/shm` and iceoryx2's directories.
fn domain_files(prefix: &str) -> usize {
    let root = std::path::PathBuf::from("/tmp/iceoryx2");
    let mut dirs = vec![
        std::path::PathBuf::from("/dev/shm"),
        root.clone(),
        root.join("services"),
        root.join("nodes"),
    ];
    if let Ok(entries) = std::fs::read_dir(root.join("nodes")) {
        dirs.extend(entries.flatten().map(|e| e.path()));
    }
    dirs.iter()
        .filter_map(|d| std::fs::read_dir(d).ok())
        .flat_map(|entries| entries.flatten())
        .filter(|e| e.file_name().to_string_lossy().starts_with(prefix))
        .count()
}

#[test]
fn stale_domains_of_killed_processes_are_removed_and_live_ones_kept() -> anyhow::Result<()> {
    // A domain whose only process was killed (as a killed session leaves it), and a live domain
    // whose name extends the dead one's (so its files carry the dead domain's prefix too).
    let dead = unique_domain("stale");
    let live = BusDomain::new(&format!("{}_live", dead.name()))?;
    let live_transport = IoxTransport::new(&live, "writer")?;
    let mut live_receiver = live_transport.receiver(&[tick_topic()])?;
    let ready = std::env::temp_dir().join(format!("{}.ready", dead.name()));
    let mut child = spawn_peer(&format!(
        "ticks_forever:{}:{}",
        dead.name(),
        ready.display()
    ))?;
    let deadline = Instant::now() + Duration::from_secs(20);
    while !ready.exists() {
        ensure!(Instant::now() < deadline, "the peer never published");
        std::thread::sleep(Duration::from_millis(20));
    }
    child.kill()?;
    child.wait()?;
    std::fs::remove_file(&ready)?;
    let live_before = domain_files(&live.file_prefix());
    let dead_before = domain_files(&dead.file_prefix()) - live_before;
    ensure!(dead_before > 0, "the killed peer left no files");

    let cleaned = flexrec_bus::remove_stale_domains()?;
    let dead_after = domain_files(&dead.file_prefix()) - domain_files(&live.file_prefix());
    ensure!(
        dead_after == 0,
        "{dead_after} of {dead_before} files of the killed domain left ({cleaned:?})"
    );
    ensure!(cleaned.dead_nodes >= 1, "{cleaned:?}");
    ensure!(cleaned.files_removed >= dead_before, "{cleaned:?}");
    ensure!(
        domain_files(&live.file_prefix()) == live_before,
        "files of the live domain were removed"
    );
    // The live domain still works.
    let publisher_transport = IoxTransport::new(&live, "kinect_0")?;
    let mut publisher = publisher_transport.publisher(&tick_topic())?;
    publisher.publish_bytes(&7u64.to_le_bytes(), SampleTimes::device(7))?;
    let mut got = 0;
    let until = Instant::now() + Duration::from_secs(5);
    while got == 0 && Instant::now() < until {
        live_receiver.wait(Duration::from_millis(50), |e| {
            if matches!(e, BusEvent::Sample { .. }) {
                got += 1;
            }
        })?;
    }
    ensure!(
        got == 1,
        "the live domain stopped working after the cleanup"
    );
    drop(publisher);
    drop(publisher_transport);
    drop(live_receiver);
    drop(live_transport);
    flexrec_bus::remove_domain_files(&live)?;
    Ok(())
}

/// Sample headers are written by another process: a header claiming more payload than its
/// loaned slice is skipped and counted `malformed`, never read past the slice; sequence numbers
/// anywhere in `u64` (a jump to the end, a restart after a publisher left) are counted, never
/// overflow.
#[test]
fn sample_headers_from_another_process_are_checked_before_use() {
    use flexrec_bus::SampleHeader;
    use flexrec_bus::fuzz::{SAMPLE_BYTES, header_bytes, samples};
    let sample = |origin: u8, seq: u64, payload_len: u64, slice: u16| {
        let mut b = vec![origin];
        b.extend_from_slice(&header_bytes(&SampleHeader {
            seq,
            payload_len,
            ..SampleHeader::default()
        }));
        b.extend_from_slice(&slice.to_le_bytes());
        assert_eq!(b.len(), SAMPLE_BYTES);
        b
    };
    let mut input = Vec::new();
    for s in [
        sample(1, 0, 10, 16),
        sample(1, 1, 17, 16), // claims more than it carries
        sample(1, 2, u64::MAX, 16),
        sample(1, 3, 16, 16),
        sample(1, u64::MAX, 4, 16), // the end of the sequence space
        sample(0x81, 0, 4, 16),     // the publisher left and came back: starts again
        sample(2, u64::MAX, 4, 16), // a new publisher starting at the end
    ] {
        input.extend(s);
    }
    let mut delivered = Vec::new();
    let stats = samples(&input, |h, payload| delivered.push((h.seq, payload.len())));
    assert_eq!(stats.malformed, 2);
    assert_eq!(
        delivered,
        vec![(0, 10), (3, 16), (u64::MAX, 4), (0, 4), (u64::MAX, 4)]
    );
    assert_eq!(stats.received, 5);
    assert!(stats.gaps >= 2, "{stats:?}");
}
