//! `flexrec bench crash`: kill anywhere, recover, check.
//!
//! Each kill point starts a short `flexrec session` (small cameras; every device logs what it
//! publishes, out of band, with `--published-log`), sends SIGKILL to the session process (the
//! writer with it) or to one of its device processes at a seeded random instant, waits for the
//! orphans to end by themselves, runs `flexrec recover`, and checks the recovered file:
//! `doctor`-clean (no corrupt or duplicate message), and holding every sample a device published
//! more than a second before the kill (a best-effort camera sample may be missing only as a
//! counted drop: a sequence gap with later samples of its stream in the file). Afterwards no
//! process of the session may be left and, once stale domains are cleaned (what the next
//! session does at its start), no file of its bus domain.

use crate::document::SessionDocument;
use crate::launcher::process_running as running;
use crate::{RecorderError, Result};
use flexrec_base::SplitMix64;
use flexrec_base::bench::{Figure, Report, Target};
use flexrec_schemas::mcap_io::{McapReader, ReadFilter};
use std::collections::{BTreeMap, HashMap, HashSet};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

/// Options of [`crash_bench`].
#[derive(Debug, Clone)]
pub struct CrashOptions {
    exe: PathBuf,
    dir: PathBuf,
    kills: usize,
    seed: u64,
    duration_s: f64,
    keep: bool,
}

impl CrashOptions {
    /// Kill points run with the `flexrec` executable `exe`, in the work directory `dir`.
    pub fn new(exe: impl Into<PathBuf>, dir: impl Into<PathBuf>) -> Self {
        Self {
            exe: exe.into(),
            dir: dir.into(),
            kills: 20,
            seed: 0,
            duration_s: 4.0,
            keep: false,
        }
    }
    /// Kill points. Default: 20.
    pub fn kills(mut self, n: usize) -> Self {
        self.kills = n.max(1);
        self
    }
    /// Seed of the kill targets and instants (and of the sessions). Default: 0.
    pub fn seed(mut self, seed: u64) -> Self {
        self.seed = seed;
        self
    }
    /// Lab time of each session, seconds. Default: 4.
    pub fn duration_s(mut self, s: f64) -> Self {
        self.duration_s = s.max(1.0);
        self
    }
    /// Keep each kill point's files (`kill-N/`: the killed recording, the recovered one, the
    /// published logs) instead of removing them once checked. Default: false.
    pub fn keep(mut self, keep: bool) -> Self {
        self.keep = keep;
        self
    }
}

/// One kill point's outcome.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct KillPoint {
    /// Its number.
    pub index: usize,
    /// What was killed: `session` or a device name.
    pub target: String,
    /// When, seconds after the session process started.
    pub at_s: f64,
    /// The recovered file (kept only with [`CrashOptions::keep`]).
    pub recovered: PathBuf,
    /// Whether `flexrec recover` succeeded.
    pub recoverable: bool,
    /// Messages in the recovered file.
    pub messages: u64,
    /// Samples the devices logged as published.
    pub published: u64,
    /// Published samples missing from the file as counted drops (best-effort sequence gaps).
    pub dropped: u64,
    /// Published samples missing otherwise.
    pub lost: u64,
    /// How long before the kill the oldest lost sample was published, seconds (0: none lost).
    pub worst_loss_s: f64,
    /// Problems `doctor` found in the recovered file.
    pub doctor_problems: Vec<String>,
    /// Seconds from the kill until the last process of the session had ended.
    pub processes_gone_s: Option<f64>,
    /// Processes of the session still running when given up on.
    pub leftover_processes: usize,
    /// Files of the session's bus domain (and its join record) left after the stale-domain
    /// cleanup.
    pub leftover_files: usize,
}

impl KillPoint {
    /// Whether the point passed: recoverable, clean, nothing lost older than a second, nothing
    /// left behind.
    pub fn passed(&self) -> bool {
        self.recoverable
            && self.doctor_problems.is_empty()
            && self.worst_loss_s <= 1.0
            && self.leftover_processes == 0
            && self.leftover_files == 0
    }
}

const CAMERAS: &[(&str, bool)] = &[
    ("kinect_0", true),
    ("kinect_1", true),
    ("d405_0", true),
    ("d405_1", true),
    ("mvs_0", false),
    ("mvs_1", false),
];

fn io(path: &Path) -> impl Fn(std::io::Error) -> RecorderError + '_ {
    move |source| RecorderError::Io {
        path: path.to_path_buf(),
        source,
    }
}

fn unix_now_ns() -> i64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos() as i64)
        .unwrap_or(0)
}

/// The device processes started by `parent`: (pid, device name).
fn devices_of(parent: u32) -> Vec<(u32, String)> {
    let mut found = Vec::new();
    let Ok(entries) = std::fs::read_dir("/proc") else {
        return found;
    };
    for e in entries.flatten() {
        let Some(pid) = e.file_name().to_str().and_then(|s| s.parse::<u32>().ok()) else {
            continue;
        };
        let Ok(stat) = std::fs::read_to_string(format!("/proc/{pid}/stat")) else {
            continue;
        };
        let ppid = stat
            .rsplit_once(')')
            .and_then(|(_, rest)| rest.split_whitespace().nth(1))
            .and_then(|p| p.parse::<u32>().ok());
        if ppid != Some(parent) {
            continue;
        }
        let cmdline = std::fs::read(format!("/proc/{pid}/cmdline")).unwrap_or_default();
        let args: Vec<String> = cmdline
            .split(|b| *b == 0)
            .map(|a| String::from_utf8_lossy(a).into_owned())
            .collect();
        if let Some(i) = args.iter().position(|a| a == "device") {
            found.push((pid, args.get(i + 1).cloned().unwrap_or_default()));
        }
    }
    found
}

/// Files named with `prefix` in `/dev/shm` and iceoryx2's directories.
fn domain_files(prefix: &str) -> usize {
    let root = PathBuf::from("/tmp/iceoryx2");
    let mut dirs = vec![
        PathBuf::from("/dev/shm"),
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

/// One published-log line: (topic, sequence, publish wall time ns).
fn read_published(dir: &Path) -> Result<Vec<(String, u32, i64)>> {
    let mut out = Vec::new();
    let Ok(entries) = std::fs::read_dir(dir) else {
        return Ok(out);
    };
    for e in entries.flatten() {
        let path = e.path();
        let text = std::fs::read_to_string(&path).map_err(io(&path))?;
        for line in text.lines() {
            let f: Vec<&str> = line.split('\t').collect();
            // A device killed mid-line leaves a partial last line: not a logged sample.
            if f.len() != 4 {
                continue;
            }
            let (Ok(seq), Ok(wall)) = (f[1].parse::<u64>(), f[2].parse::<i64>()) else {
                continue;
            };
            out.push((f[0].to_string(), seq as u32, wall));
        }
    }
    Ok(out)
}

/// Whether any device's published log in `dir` has a line yet (they flush every 100 ms).
fn any_published(dir: &Path) -> bool {
    std::fs::read_dir(dir).is_ok_and(|entries| {
        entries
            .flatten()
            .any(|e| e.metadata().is_ok_and(|m| m.len() > 0))
    })
}

/// Runs the kill points; `progress` sees each as it ends.
pub fn crash_bench(
    opts: &CrashOptions,
    progress: &mut dyn FnMut(&KillPoint),
) -> Result<(Report, Vec<KillPoint>)> {
    std::fs::create_dir_all(&opts.dir).map_err(io(&opts.dir))?;
    let config = opts.dir.join("crash.toml");
    let mut toml = String::new();
    for (name, depth) in CAMERAS {
        toml.push_str(&format!("[cameras.{name}]\nwidth = 64\nheight = 48\n"));
        if *depth {
            toml.push_str("depth_width = 64\ndepth_height = 48\n");
        }
    }
    std::fs::write(&config, toml).map_err(io(&config))?;
    let mut rng = SplitMix64::new(opts.seed);
    let mut points = Vec::new();
    for index in 0..opts.kills {
        let point = kill_point(opts, &config, index, &mut rng)?;
        progress(&point);
        points.push(point);
    }
    Ok((report(opts, &points), points))
}

fn kill_point(
    opts: &CrashOptions,
    config: &Path,
    index: usize,
    rng: &mut SplitMix64,
) -> Result<KillPoint> {
    let dir = opts.dir.join(format!("kill-{index}"));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).map_err(io(&dir))?;
    let out = dir.join("session.mcap");
    let published_dir = dir.join("published");
    let log = dir.join("session.log");
    let log_file = std::fs::File::create(&log).map_err(io(&log))?;
    let started = Instant::now();
    let mut child = Command::new(&opts.exe)
        .args(["--log", "warn", "session", "--duration"])
        .arg(opts.duration_s.to_string())
        .arg("--seed")
        .arg((opts.seed.wrapping_add(index as u64) % 1000).to_string())
        .arg("--config")
        .arg(config)
        .arg("--out")
        .arg(&out)
        .arg("--published-log")
        .arg(&published_dir)
        .stdout(Stdio::from(log_file.try_clone().map_err(io(&log))?))
        .stderr(Stdio::from(log_file))
        .env_remove("FLEXREC_LOG")
        .spawn()
        .map_err(io(&opts.exe))?;
    let session_pid = child.id();
    // Devices stream from their first published sample (about 2.2 s after the start on a
    // quiet machine, seconds later on a loaded one, whose devices take longer to build their
    // worlds) until the lab time has passed: the kill falls in that span, drawn from when the
    // devices' published logs show the first sample.
    let span = opts.duration_s + 0.4;
    let after_first_s = 0.2 + rng.next_f64() * span;
    let kill_session = rng.next_below(2) == 0;
    let pick = rng.next_u64();
    let streaming = Instant::now() + Duration::from_secs(60);
    while !any_published(&published_dir) && Instant::now() < streaming {
        if let Ok(Some(_)) = child.try_wait() {
            break;
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    let first = Instant::now();
    while first.elapsed().as_secs_f64() < after_first_s {
        if let Ok(Some(_)) = child.try_wait() {
            break;
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    let devices = devices_of(session_pid);
    let (target_pid, target) = if kill_session || devices.is_empty() {
        (session_pid, "session".to_string())
    } else {
        let (pid, name) = &devices[(pick % devices.len() as u64) as usize];
        (*pid, name.clone())
    };
    let kill_ns = unix_now_ns();
    let killed_at = Instant::now();
    if let Some(pid) = rustix::process::Pid::from_raw(target_pid as i32) {
        let _ = rustix::process::kill_process(pid, rustix::process::Signal::KILL);
    }
    let mut point = KillPoint {
        index,
        target: target.clone(),
        at_s: killed_at.duration_since(started).as_secs_f64(),
        ..KillPoint::default()
    };
    // Every process of the session ends by itself: the session after a device kill (it
    // records the rest), the devices after a session kill (they notice their parent is gone).
    let give_up = killed_at + Duration::from_secs_f64(opts.duration_s + 60.0);
    let mut pids: Vec<u32> = devices.iter().map(|(p, _)| *p).collect();
    pids.push(session_pid);
    loop {
        let _ = child.try_wait();
        if pids.iter().all(|p| !running(*p)) {
            point.processes_gone_s = Some(killed_at.elapsed().as_secs_f64());
            break;
        }
        if Instant::now() > give_up {
            point.leftover_processes = pids.iter().filter(|p| running(**p)).count();
            for p in pids.iter().filter(|p| running(**p)) {
                if let Some(pid) = rustix::process::Pid::from_raw(*p as i32) {
                    let _ = rustix::process::kill_process(pid, rustix::process::Signal::KILL);
                }
            }
            break;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    let _ = child.wait();
    // What the next session does at its start (bus domains, and the join record a killed
    // session leaves).
    let _ = crate::bus_cleanup();
    let join_records = std::fs::read_dir(crate::launcher::JoinRecord::dir())
        .map(|entries| {
            entries
                .flatten()
                .filter(|e| {
                    e.file_name()
                        .to_string_lossy()
                        .starts_with(&format!("flexrec_{session_pid}_"))
                })
                .count()
        })
        .unwrap_or(0);
    point.leftover_files = domain_files(&format!("flexrec_flexrec_{session_pid}_")) + join_records;

    let recovered = dir.join("recovered.mcap");
    point.recovered = recovered.clone();
    let status = Command::new(&opts.exe)
        .args(["--log", "warn", "recover"])
        .arg(&out)
        .arg("-o")
        .arg(&recovered)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .map_err(io(&opts.exe))?;
    point.recoverable = status.success();
    if point.recoverable {
        check_recovered(&mut point, &recovered, &published_dir, kill_ns)?;
    }
    if !opts.keep && point.passed() {
        let _ = std::fs::remove_dir_all(&dir);
    }
    Ok(point)
}

fn check_recovered(
    point: &mut KillPoint,
    recovered: &Path,
    published_dir: &Path,
    kill_ns: i64,
) -> Result<()> {
    let report = flexrec_schemas::doctor::doctor(recovered)?;
    point.doctor_problems = report.problems.iter().map(|p| p.to_string()).collect();
    let reader = McapReader::open(recovered)?;
    let droppable: HashMap<String, bool> = match reader.attachment("session.json")? {
        Some(a) => SessionDocument::from_json(&a.data, "session.json")?
            .streams
            .iter()
            .map(|s| (s.topic.clone(), s.droppable()))
            .collect(),
        None => HashMap::new(),
    };
    let mut seqs: HashMap<String, HashSet<u32>> = HashMap::new();
    let mut newest: HashMap<String, u32> = HashMap::new();
    for m in reader.messages(ReadFilter::new())? {
        let m = m?;
        point.messages += 1;
        let topic = m.channel.topic.clone();
        let n = newest.entry(topic.clone()).or_insert(m.sequence);
        *n = (*n).max(m.sequence);
        if !seqs.entry(topic).or_default().insert(m.sequence) {
            point.doctor_problems.push(format!(
                "{}: sequence {} twice",
                m.channel.topic, m.sequence
            ));
        }
    }
    let mut oldest_lost: Option<i64> = None;
    for (topic, seq, wall) in read_published(published_dir)? {
        point.published += 1;
        if seqs.get(&topic).is_some_and(|s| s.contains(&seq)) {
            continue;
        }
        let later = newest.get(&topic).is_some_and(|n| *n > seq);
        if droppable.get(&topic).copied().unwrap_or(false) && later {
            point.dropped += 1;
        } else if wall < kill_ns {
            point.lost += 1;
            oldest_lost = Some(oldest_lost.map_or(wall, |o| o.min(wall)));
        }
    }
    point.worst_loss_s = oldest_lost.map_or(0.0, |w| (kill_ns - w) as f64 * 1e-9);
    Ok(())
}

fn report(opts: &CrashOptions, points: &[KillPoint]) -> Report {
    let mut report = Report::new("flexrec bench crash: SIGKILL anywhere, recover, check");
    let n = points.len() as f64;
    let s = report.section("kill points");
    s.text(format!(
        "{} kill points, seed {}, {:.1} s sessions (64x48 cameras), work directory {}",
        points.len(),
        opts.seed,
        opts.duration_s,
        opts.dir.display()
    ));
    s.text(format!(
        "{:>4}  {:<10} {:>6}  {:>8} {:>9} {:>7} {:>5} {:>7}  {:>6}  {:>5} {:>5}  verdict",
        "#",
        "killed",
        "at s",
        "messages",
        "published",
        "dropped",
        "lost",
        "loss s",
        "gone s",
        "procs",
        "files"
    ));
    for p in points {
        s.text(format!(
            "{:>4}  {:<10} {:>6.2}  {:>8} {:>9} {:>7} {:>5} {:>7.3}  {:>6}  {:>5} {:>5}  {}",
            p.index,
            p.target,
            p.at_s,
            p.messages,
            p.published,
            p.dropped,
            p.lost,
            p.worst_loss_s,
            p.processes_gone_s
                .map_or("-".to_string(), |g| format!("{g:.2}")),
            p.leftover_processes,
            p.leftover_files,
            if p.passed() {
                "ok".to_string()
            } else if !p.recoverable {
                "NOT RECOVERABLE".to_string()
            } else if let Some(d) = p.doctor_problems.first() {
                format!("CORRUPT: {d}")
            } else {
                "FAILED".to_string()
            }
        ));
    }
    let mut by_target: BTreeMap<&str, usize> = BTreeMap::new();
    for p in points {
        *by_target.entry(p.target.as_str()).or_default() += 1;
    }
    s.text(format!(
        "targets: {}",
        by_target
            .iter()
            .map(|(t, k)| format!("{t} {k}"))
            .collect::<Vec<_>>()
            .join(", ")
    ));
    let s = report.section("verdict");
    let recoverable = points.iter().filter(|p| p.recoverable).count() as f64;
    s.figure(
        Figure::new("recoverable", recoverable / n * 100.0, "%").target(Target::AtLeast(100.0)),
    );
    let worst = points.iter().map(|p| p.worst_loss_s).fold(0.0, f64::max);
    s.figure(Figure::new("worst loss before the kill", worst, "s").target(Target::AtMost(1.0)));
    let corrupt = points
        .iter()
        .filter(|p| !p.doctor_problems.is_empty())
        .count() as f64;
    s.figure(Figure::new("corrupt files", corrupt, "").target(Target::AtMost(0.0)));
    let leftovers = points
        .iter()
        .map(|p| p.leftover_files + p.leftover_processes)
        .sum::<usize>() as f64;
    s.figure(
        Figure::new("leftover processes and bus files", leftovers, "").target(Target::AtMost(0.0)),
    );
    let gone = points
        .iter()
        .filter_map(|p| p.processes_gone_s)
        .fold(0.0, f64::max);
    s.figure(
        Figure::new("slowest end of the session's processes after a kill", gone, "s")
            .target(Target::AtMost(opts.duration_s + 10.0))
            .note("a killed device's session records to its end; orphans of a killed session end within 0.1 s of noticing"),
    );
    report
}
