//! `flexrec session`, the main job: start every device process of the lab, record their streams
//! into one MCAP file, and stop cleanly when they finish, fail or are interrupted.

use crate::document::SessionDocument;
use crate::launcher::{DeviceLauncher, JoinRecord, LaunchSpec, RunningDevice};
use crate::streams::DeviceKind;
use crate::writer::{RecordOptions, RecordReport, RecordStats, record};
use crate::{RecorderError, Result};
use flexrec_schemas::mcap_io::SESSION_METADATA;
use flexrec_sim::World;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, SystemTime, UNIX_EPOCH};

/// Options of a capture session.
#[derive(Debug, Clone)]
pub struct SessionOptions {
    document: SessionDocument,
    out: PathBuf,
    truth: Option<PathBuf>,
    realtime: bool,
    max_restarts: u32,
    start_lead: Duration,
    link_status: Option<crate::writer::LinkStatus>,
    linked_devices: Vec<DeviceKind>,
    live: Option<std::sync::Arc<std::sync::Mutex<Option<flexrec_schemas::live::LiveTap>>>>,
}

impl SessionOptions {
    /// A session of `document` written to `out`.
    pub fn new(document: SessionDocument, out: impl Into<PathBuf>) -> Self {
        Self {
            document,
            out: out.into(),
            truth: None,
            realtime: true,
            max_restarts: 0,
            start_lead: Duration::from_secs(2),
            link_status: None,
            linked_devices: Vec::new(),
            live: None,
        }
    }
    /// A live tap over the document's streams, in their order (the topics of
    /// [`record_options`]): the writer offers it every sample it has written
    /// ([`RecordOptions::live_tap`]). Default: none.
    pub fn live_tap(mut self, tap: flexrec_schemas::live::LiveTap) -> Self {
        self.live = Some(std::sync::Arc::new(std::sync::Mutex::new(Some(tap))));
        self
    }
    /// Devices that run on another host, whose streams a link's downlink publishes here: the
    /// writer takes them as lossless ([`RecordOptions::lossless_topics`]), so the downlink
    /// hands on what it carries, bursts after an outage included, only as fast as the writer
    /// takes it, and the sending host's spool holds the rest. Default: none.
    pub fn linked_devices(mut self, devices: impl IntoIterator<Item = DeviceKind>) -> Self {
        self.linked_devices = devices.into_iter().collect();
        self
    }
    /// How long after the launch the devices start streaming (the session's LTC start), time
    /// for every process to build its world; devices on other hosts need longer. Default: 2 s.
    pub fn start_lead(mut self, lead: Duration) -> Self {
        self.start_lead = lead;
        self
    }
    /// Entries added to the file's final stream status, filled while recording (the remote
    /// hosts' link figures, [`crate::remote::RemoteHosts::link_status`]). Default: none.
    pub fn link_status(mut self, status: Option<crate::writer::LinkStatus>) -> Self {
        self.link_status = status;
        self
    }
    /// Also write the ground truth as JSON to this file (never into the recording). Default: none.
    pub fn truth(mut self, path: Option<PathBuf>) -> Self {
        self.truth = path;
        self
    }
    /// Pace devices to wall-clock time. Default: true.
    pub fn realtime(mut self, realtime: bool) -> Self {
        self.realtime = realtime;
        self
    }
    /// Restart a device process that dies during the session, at most `n` times per device:
    /// the new process joins the running session ([`crate::device::DeviceOptions::join`]), its
    /// streams resume with their numbering continuing, and the outage is recorded. Only for a
    /// session paced to wall-clock time. Default: 0 (a device that dies stays down).
    pub fn restart_devices(mut self, n: u32) -> Self {
        self.max_restarts = n;
        self
    }
    /// The session document.
    pub fn document(&self) -> &SessionDocument {
        &self.document
    }
}

/// How a session ended.
#[derive(Debug)]
pub struct SessionReport {
    /// The writer's report.
    pub record: RecordReport,
    /// Devices that exited with an error and did not come back, with their exit status.
    pub failed_devices: Vec<(DeviceKind, String)>,
    /// External devices the session started that exited with an error, with their exit status.
    pub failed_external: Vec<(String, String)>,
    /// Devices that died and came back (restarted by the session, or joined again by hand),
    /// with how they had ended; their outages are in `record.outages`.
    pub recovered_devices: Vec<(DeviceKind, String)>,
    /// The output file.
    pub out: PathBuf,
    /// Wall-clock instant the devices were told to start streaming (the session's LTC start),
    /// ns since the Unix epoch.
    pub stream_start_unix_ns: i64,
    /// Lab time the session covers (its LTC start to its end; for an interrupted session, to
    /// its last recorded sample), s.
    pub lab_s: f64,
}

/// A device publishes a frame once it has rendered it, after the instant it is due: one frame
/// period (30 Hz) of slack at the end of a session still counts as keeping up.
pub const ON_TIME_SLACK_S: f64 = 1.0 / 30.0;

impl SessionReport {
    /// Wall time from the start of streaming until the last sample recorded was published, s.
    pub fn streaming_wall_s(&self) -> Option<f64> {
        self.record
            .stats
            .last_publish_unix_ns
            .map(|t| (t - self.stream_start_unix_ns) as f64 * 1e-9)
            .filter(|s| *s > 0.0)
    }

    /// Lab seconds recorded per wall-clock second of publishing, the last sample counted on
    /// time when published within [`ON_TIME_SLACK_S`] of the end: at least 1 when every device
    /// kept up with its schedule, below 1 when the devices fell behind (each sample's timestamps
    /// stay exact, only later), above 1 for a session run as fast as possible. `None` without a
    /// sample.
    pub fn realtime_factor(&self) -> Option<f64> {
        self.streaming_wall_s()
            .map(|w| self.lab_s / (w - ON_TIME_SLACK_S).max(1e-9))
    }

    /// Samples lost on the bus or by the writer, over all topics.
    pub fn dropped(&self) -> u64 {
        self.record
            .stats
            .streams
            .iter()
            .map(|s| s.transport_dropped + s.writer_dropped)
            .sum()
    }
}

fn unix_now_ns() -> i64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_nanos() as i64)
        .unwrap_or(0)
}

/// The writer's options for recording `doc` from bus domain `domain` into `out`: the document's
/// streams, chunk policy, metadata, attachments and static transforms.
pub fn record_options(
    doc: &SessionDocument,
    worlds: &[World],
    out: impl Into<PathBuf>,
    domain: &str,
) -> RecordOptions {
    let mut options = RecordOptions::from_topics(out, domain, doc.record_topics())
        .report_other_topics(!doc.external.is_empty())
        .chunk_policy(doc.writer)
        .metadata(SESSION_METADATA, doc.session_metadata())
        .tf_static(doc.plan.ltc_start_ns(), doc.static_transforms.clone());
    for a in doc.attachments(worlds, unix_now_ns().max(0) as u64) {
        options = options.attachment(a);
    }
    options
}

/// Removes what earlier sessions whose processes all died (killed, crashed) left of their bus
/// domains in `/dev/shm` and iceoryx2's directory, and says how much that freed.
pub fn clean_stale_bus_domains() {
    match crate::bus_cleanup() {
        Ok(c) if c.files_removed > 0 => tracing::info!(
            "removed {} files ({:.1} MB) of bus domains whose processes are gone ({} dead nodes)",
            c.files_removed,
            c.bytes_freed as f64 / 1e6,
            c.dead_nodes
        ),
        Ok(_) => {}
        Err(e) => tracing::warn!("cleaning up stale bus domains: {e}"),
    }
}

/// Free bytes of the file system holding `path` (its directory), if the OS says.
pub fn free_bytes(path: &std::path::Path) -> Option<u64> {
    let dir = match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
        _ => PathBuf::from("."),
    };
    let st = rustix::fs::statvfs(&dir).ok()?;
    Some(st.f_bavail.saturating_mul(st.f_frsize))
}

/// Warns when the planned session may not fit on the output's file system.
fn warn_if_short_of_space(doc: &SessionDocument, out: &std::path::Path) {
    let (planned, Some(free)) = (doc.planned_bytes(), free_bytes(out)) else {
        return;
    };
    if planned > free {
        tracing::warn!(
            "{}: the planned session writes about {:.1} MB and the file system has {:.1} MB free; if it fills, the recording stops there with a finalized file",
            out.display(),
            planned as f64 / 1e6,
            free as f64 / 1e6
        );
    }
}

/// Runs the session: launches the devices through `launcher`, records until they finish, writes
/// the file. `worlds` are the document's (as [`SessionDocument::resolve`] returned them).
pub fn run_session(
    opts: &SessionOptions,
    worlds: &[World],
    launcher: &dyn DeviceLauncher,
    stop: &AtomicBool,
    progress: impl FnMut(&RecordStats) + Send,
) -> Result<SessionReport> {
    let doc = &opts.document;
    if let Some(path) = &opts.truth {
        let truths: Vec<_> = worlds
            .iter()
            .map(|w| w.ground_truth(&flexrec_sim::truth::TruthOptions::default()))
            .collect();
        let json = serde_json::to_vec(&truths).map_err(|e| RecorderError::Io {
            path: path.clone(),
            source: e.into(),
        })?;
        std::fs::write(path, json).map_err(|source| RecorderError::Io {
            path: path.clone(),
            source,
        })?;
    }
    clean_stale_bus_domains();
    warn_if_short_of_space(doc, &opts.out);
    let devices_finished = std::sync::Arc::new(AtomicBool::new(false));
    let device_failures: crate::writer::DeviceFailures = Default::default();
    let domain = format!(
        "flexrec_{}_{}",
        std::process::id(),
        unix_now_ns() % 1_000_000
    );
    let device_restarts: crate::writer::DeviceFailures = Default::default();
    let newest_samples = crate::writer::NewestSamples::default();
    let linked_topics = opts
        .linked_devices
        .iter()
        .flat_map(|k| doc.streams_of(*k))
        .map(|s| s.topic);
    let joined: crate::writer::JoinedTopics = Default::default();
    let record_opts = record_options(doc, worlds, &opts.out, &domain)
        .joined(joined.clone())
        .lossless_topics(linked_topics)
        .sources_finished(devices_finished.clone())
        .device_failures(device_failures.clone())
        .device_restarts(device_restarts.clone())
        .newest_samples(newest_samples.clone())
        .link_status(opts.link_status.clone());
    let live = opts
        .live
        .as_ref()
        .and_then(|slot| slot.lock().unwrap_or_else(|e| e.into_inner()).take());
    let record_opts = match live {
        Some(tap) => record_opts.live_tap(tap),
        None => record_opts,
    };
    let document = doc.to_json();
    let max_restarts = if opts.realtime { opts.max_restarts } else { 0 };

    // Devices start streaming a little later, once every process has built its world.
    let wall_start = unix_now_ns() + opts.start_lead.as_nanos() as i64;
    // What a device restarted by hand needs to join (`flexrec device KIND --join`).
    let mut join = match serde_json::from_slice(&document) {
        Ok(document) => Some(JoinRecord {
            pid: std::process::id(),
            domain: domain.clone(),
            wall_start_unix_ns: wall_start,
            realtime: opts.realtime,
            out: opts.out.clone(),
            document,
            resume: Default::default(),
            contract_version: flexrec_bus::DEVICE_CONTRACT_VERSION.to_string(),
        }),
        Err(e) => {
            tracing::warn!("no join record for restarted devices: {e}");
            None
        }
    };
    let join_path = match join.as_ref().map(|j| j.write()) {
        Some(Ok(path)) => {
            tracing::debug!("join record {}", path.display());
            Some(path)
        }
        Some(Err(e)) => {
            tracing::warn!("no join record for restarted devices: {e}");
            None
        }
        None => None,
    };
    if join_path.is_none() && !doc.external.is_empty() {
        JoinRecord::remove(&domain);
        return Err(RecorderError::Device {
            device: doc.external[0].name.clone(),
            reason:
                "the session could not write its join record, which external devices find it by"
                    .into(),
        });
    }
    let record_thread = std::thread::Builder::new().name("writer".into());
    std::thread::scope(|scope| -> Result<SessionReport> {
        let writer = record_thread
            .spawn_scoped(scope, move || record(record_opts, stop, progress))
            .map_err(|e| RecorderError::Device {
                device: "writer".into(),
                reason: e.to_string(),
            })?;
        // Give the writer a moment to create its subscriptions before the devices look for it.
        std::thread::sleep(Duration::from_millis(200));
        let mut children: Vec<(DeviceKind, Box<dyn RunningDevice>)> = Vec::new();
        for kind in doc.devices.iter().copied() {
            let spec = LaunchSpec {
                kind,
                document: &document,
                domain: &domain,
                wall_start_unix_ns: wall_start,
                realtime: opts.realtime,
                join: false,
            };
            match launcher.launch(&spec) {
                Ok(child) => children.push((kind, child)),
                Err(e) => {
                    abort(&mut children, &mut [], &devices_finished, writer, &domain);
                    return Err(e);
                }
            }
        }
        let mut external = Vec::new();
        for d in &doc.external {
            match start_external(d, join_path.as_deref()) {
                Ok(Some(child)) => external.push(ExternalChild {
                    name: d.name.clone(),
                    child,
                    running: true,
                }),
                Ok(None) => tracing::info!(
                    "waiting up to {:.0} s for device {} to join by itself",
                    d.join_timeout_s,
                    d.name
                ),
                Err(e) => {
                    abort(
                        &mut children,
                        &mut external,
                        &devices_finished,
                        writer,
                        &domain,
                    );
                    return Err(e);
                }
            }
        }
        let launched = std::time::Instant::now();
        let mut waiting_for: Vec<&crate::external::ExternalDevice> = doc.external.iter().collect();
        let session_end = std::time::Instant::now()
            + opts.start_lead
            + Duration::from_nanos((doc.end_ltc_ns - doc.plan.ltc_start_ns()).max(0) as u64);
        let mut failed_external = Vec::new();
        let mut failed = Vec::new();
        let mut restarted: Vec<(DeviceKind, String)> = Vec::new();
        let mut running: Vec<bool> = vec![true; children.len()];
        // Wait for the devices; restart one that dies (if asked to); if the session is stopped,
        // stop them too.
        while running.iter().any(|r| *r) || external.iter().any(|c| c.running) {
            // Every external device joins in time (each of its topics has had its publisher),
            // or the session ends with an error naming it.
            let joined_now = joined.lock().map(|j| j.clone()).unwrap_or_default();
            waiting_for.retain(|d| d.topics.iter().any(|t| !joined_now.contains_key(&t.topic)));
            if let Some(late) = waiting_for
                .iter()
                .find(|d| launched.elapsed() > d.join_timeout())
                .filter(|_| !stop.load(Ordering::Relaxed))
            {
                let missing: Vec<&str> = late
                    .topics
                    .iter()
                    .filter(|t| !joined_now.contains_key(&t.topic))
                    .map(|t| t.topic.as_str())
                    .collect();
                tracing::error!(
                    "device {} did not join within {:.0} s (no publisher on {}): ending the session",
                    late.name,
                    late.join_timeout_s,
                    missing.join(", ")
                );
                abort(
                    &mut children,
                    &mut external,
                    &devices_finished,
                    writer,
                    &domain,
                );
                return Err(RecorderError::DeviceJoin {
                    device: late.name.clone(),
                    timeout_s: late.join_timeout_s,
                    missing: missing.join(", "),
                });
            }
            for c in external.iter_mut().filter(|c| c.running) {
                match c.child.try_wait() {
                    Ok(Some(status)) => {
                        c.running = false;
                        if !status.success() && !stop.load(Ordering::Relaxed) {
                            tracing::error!("device {} exited with {status}", c.name);
                            if let Ok(mut f) = device_failures.lock() {
                                f.push((c.name.clone(), status.to_string()));
                            }
                            failed_external.push((c.name.clone(), status.to_string()));
                        }
                    }
                    Ok(None) if stop.load(Ordering::Relaxed) || writer.is_finished() => {
                        tracing::info!("stopping device {}", c.name);
                        c.kill();
                    }
                    // The session's schedule is over and the device has had its grace period.
                    Ok(None) if std::time::Instant::now() > session_end + EXTERNAL_GRACE => {
                        tracing::warn!(
                            "device {} is still running {:.0} s after the session's end: stopping it",
                            c.name,
                            EXTERNAL_GRACE.as_secs_f64()
                        );
                        c.kill();
                    }
                    Ok(None) => {}
                    Err(e) => {
                        tracing::error!("device {}: {e}", c.name);
                        c.running = false;
                    }
                }
            }
            for (i, (kind, child)) in children.iter_mut().enumerate() {
                if !running[i] {
                    continue;
                }
                match child.try_wait() {
                    Ok(Some(exit)) => {
                        if exit.success || stop.load(Ordering::Relaxed) {
                            running[i] = false;
                            continue;
                        }
                        // Where its streams stand in the file, for the process that joins
                        // again (restarted here, or by hand).
                        if let Some(j) = join.as_mut() {
                            let topics: Vec<String> =
                                doc.streams_of(*kind).into_iter().map(|s| s.topic).collect();
                            j.resume
                                .insert(kind.to_string(), settled_resume(&newest_samples, &topics));
                            if let Err(e) = j.write() {
                                tracing::warn!("updating the join record: {e}");
                            }
                        }
                        let restarts = restarted.iter().filter(|(k, _)| k == kind).count();
                        if restarts < max_restarts as usize && !writer.is_finished() {
                            tracing::warn!(
                                "device {kind} exited with {}: restarting it ({} of at most {max_restarts}); it joins the running session",
                                exit.status,
                                restarts + 1
                            );
                            let spec = LaunchSpec {
                                kind: *kind,
                                document: &document,
                                domain: &domain,
                                wall_start_unix_ns: wall_start,
                                realtime: opts.realtime,
                                join: true,
                            };
                            match launcher.launch(&spec) {
                                Ok(c) => {
                                    *child = c;
                                    if let Ok(mut r) = device_restarts.lock() {
                                        r.push((kind.to_string(), exit.status.clone()));
                                    }
                                    restarted.push((*kind, exit.status));
                                    continue;
                                }
                                Err(e) => tracing::error!("restarting device {kind}: {e}"),
                            }
                        }
                        tracing::error!("device {kind} exited with {}", exit.status);
                        if let Ok(mut f) = device_failures.lock() {
                            f.push((kind.to_string(), exit.status.clone()));
                        }
                        failed.push((*kind, exit.status));
                        running[i] = false;
                    }
                    Ok(None) if stop.load(Ordering::Relaxed) => {
                        tracing::info!("stopping device {kind}");
                        child.kill();
                        running[i] = false;
                    }
                    // The writer ended early (full disk, write error): nothing records the
                    // devices any more.
                    Ok(None) if writer.is_finished() => {
                        tracing::info!("the writer has stopped: stopping device {kind}");
                        child.kill();
                        running[i] = false;
                    }
                    Ok(None) => {}
                    Err(e) => {
                        failed.push((*kind, e.to_string()));
                        running[i] = false;
                    }
                }
            }
            std::thread::sleep(Duration::from_millis(50));
        }
        devices_finished.store(true, Ordering::Relaxed);
        let record = writer.join().map_err(|_| RecorderError::Device {
            device: "writer".into(),
            reason: "writer thread panicked".into(),
        });
        // Every process of the session is gone: nothing of its bus domain is needed any more.
        match flexrec_bus::BusDomain::new(&domain).map(|d| flexrec_bus::remove_domain_files(&d)) {
            Ok(Ok(c)) if c.alive_nodes > 0 => {
                tracing::warn!(
                    domain,
                    alive = c.alive_nodes,
                    "bus domain still in use, left in place"
                )
            }
            Ok(Ok(_)) => {}
            Ok(Err(e)) | Err(e) => tracing::warn!(domain, "cleaning up the bus domain: {e}"),
        }
        JoinRecord::remove(&domain);
        let record = record??;
        // A device that failed but whose streams resumed afterwards (joined again by hand)
        // came back.
        let resumed = |kind: DeviceKind| {
            doc.streams_of(kind)
                .into_iter()
                .any(|s| record.outages.iter().any(|o| o.topic == s.topic))
        };
        let (mut recovered, failed): (Vec<_>, Vec<_>) =
            failed.into_iter().partition(|(k, _)| resumed(*k));
        recovered.extend(
            restarted
                .into_iter()
                .filter(|(k, _)| !failed.iter().any(|(f, _)| f == k)),
        );
        let planned_lab_s = (doc.end_ltc_ns - doc.plan.ltc_start_ns()) as f64 * 1e-9;
        // An interrupted session covers the lab time up to its last recorded sample.
        let lab_s = match (record.interrupted, record.stats.last_log_time_ns) {
            (true, Some(last)) => {
                ((last - doc.plan.ltc_start_ns()) as f64 * 1e-9).clamp(0.0, planned_lab_s)
            }
            _ => planned_lab_s,
        };
        Ok(SessionReport {
            record,
            failed_devices: failed,
            failed_external,
            recovered_devices: recovered,
            out: opts.out.clone(),
            stream_start_unix_ns: wall_start,
            lab_s,
        })
    })
}

/// How long an external device the session started may run on after the session's planned end
/// before the session ends it.
pub const EXTERNAL_GRACE: Duration = Duration::from_secs(10);

/// An external device process the session started.
/// Ends a session that cannot go on: stops every device process started so far, lets the
/// writer end with what it has, and removes the join record.
fn abort<T>(
    children: &mut [(DeviceKind, Box<dyn RunningDevice>)],
    external: &mut [ExternalChild],
    devices_finished: &AtomicBool,
    writer: std::thread::ScopedJoinHandle<'_, T>,
    domain: &str,
) {
    for (_, c) in children {
        c.kill();
    }
    for c in external {
        c.kill();
    }
    devices_finished.store(true, Ordering::Relaxed);
    let _ = writer.join();
    JoinRecord::remove(domain);
}

struct ExternalChild {
    name: String,
    child: std::process::Child,
    running: bool,
}

impl ExternalChild {
    fn kill(&mut self) {
        if self.running {
            let _ = self.child.kill();
            let _ = self.child.wait();
            self.running = false;
        }
    }
}

/// Starts external device `d` when it has a command: in its working directory, with
/// [`crate::external::SESSION_ENV`] naming the session's join record `join` and
/// [`crate::external::DEVICE_ENV`] its name. `None` for a device that joins by itself.
fn start_external(
    d: &crate::external::ExternalDevice,
    join: Option<&Path>,
) -> Result<Option<std::process::Child>> {
    let Some(command) = &d.command else {
        return Ok(None);
    };
    let mut cmd = std::process::Command::new(&command[0]);
    cmd.args(&command[1..])
        .env(crate::external::DEVICE_ENV, &d.name)
        .stdin(std::process::Stdio::null());
    if let Some(join) = join {
        cmd.env(crate::external::SESSION_ENV, join);
    }
    if let Some(dir) = &d.workdir {
        cmd.current_dir(dir);
    }
    tracing::info!("starting device {}: {}", d.name, command.join(" "));
    cmd.spawn().map(Some).map_err(|e| RecorderError::Device {
        device: d.name.clone(),
        reason: format!(
            "could not start {:?}{}: {e}",
            command[0],
            d.workdir
                .as_ref()
                .map(|w| format!(" in {}", w.display()))
                .unwrap_or_default()
        ),
    })
}

/// Refuses a session whose planned size (with a tenth as margin) does not fit where `out` goes.
pub fn check_disk_space(doc: &SessionDocument, out: &Path) -> Result<()> {
    let needed = doc.planned_bytes() as f64 * 1.1;
    let Some(free) = free_bytes(out) else {
        return Ok(());
    };
    let free = free as f64;
    if needed > free {
        return Err(RecorderError::DiskSpace {
            path: out.to_path_buf(),
            needed_gb: needed / 1e9,
            free_gb: free / 1e9,
        });
    }
    Ok(())
}

/// The newest sample of each of `topics` in the file once the writer has taken what a dead
/// publisher left in shared memory: the table stops changing (for 100 ms; at most 1 s).
fn settled_resume(
    newest: &crate::writer::NewestSamples,
    topics: &[String],
) -> std::collections::BTreeMap<String, crate::launcher::ResumeAfter> {
    let now = || {
        topics
            .iter()
            .filter_map(|t| newest.get(t).map(|n| (t.clone(), n)))
            .collect::<std::collections::BTreeMap<_, _>>()
    };
    let deadline = std::time::Instant::now() + Duration::from_secs(1);
    let mut last = now();
    let mut stable_since = std::time::Instant::now();
    while std::time::Instant::now() < deadline {
        std::thread::sleep(Duration::from_millis(20));
        let next = now();
        if next != last {
            last = next;
            stable_since = std::time::Instant::now();
        } else if stable_since.elapsed() >= Duration::from_millis(100) {
            break;
        }
    }
    last
}
