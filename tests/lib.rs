//! The test harness every flexrec integration-test binary shares: where the `flexrec` binary and
//! the outside readers are, and a [`Harness`] that runs commands in a scratch directory and,
//! when a test fails, prints every command it ran with its exit status and output and the files
//! the directory holds. The tests across crates and against outside readers live in `tests/`.

use std::cell::RefCell;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::{Mutex, MutexGuard};

/// The `flexrec` binary of this build (next to the test binary's `deps/` directory), built by
/// `cargo test --workspace`.
pub fn flexrec_bin() -> PathBuf {
    if let Some(bin) = option_env!("CARGO_BIN_EXE_flexrec") {
        return PathBuf::from(bin);
    }
    let exe = std::env::current_exe().expect("the test binary has a path");
    let bin = exe
        .parent()
        .and_then(Path::parent)
        .map(|d| d.join("flexrec"))
        .expect("the test binary sits in the target directory");
    assert!(
        bin.exists(),
        "{} is missing: run the tests with `cargo test --workspace` (it builds the binary)",
        bin.display()
    );
    bin
}

/// The virtualenv of outside readers `.ci/setup` creates (`$FLEXREC_VENV`, default
/// `/var/tmp/flexrec-venv`).
pub fn venv() -> PathBuf {
    std::env::var_os("FLEXREC_VENV")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from("/var/tmp/flexrec-venv"))
}

/// A tool of the virtualenv (`python`, `rerun`, ...), which must exist.
pub fn venv_tool(name: &str) -> PathBuf {
    let tool = venv().join("bin").join(name);
    assert!(
        tool.exists(),
        "{} is missing: run `bash .ci/setup` to create the virtualenv of outside readers (or set FLEXREC_VENV)",
        tool.display()
    );
    tool
}

/// A file of the repository, by its path from the workspace root.
pub fn repo_file(path: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..").join(path)
}

/// `[cameras.*]` settings that shrink every camera of the rig (resolutions only; rates, poses and
/// sensor models stay), so a test session renders quickly. Append to a configuration file.
pub const SMALL_RIG_TOML: &str = "[cameras.kinect_0]\nwidth = 320\nheight = 180\ndepth_width = 160\ndepth_height = 144\n\
[cameras.kinect_1]\nwidth = 320\nheight = 180\ndepth_width = 160\ndepth_height = 144\n\
[cameras.d405_0]\nwidth = 212\nheight = 120\ndepth_width = 212\ndepth_height = 120\n\
[cameras.d405_1]\nwidth = 212\nheight = 120\ndepth_width = 212\ndepth_height = 120\n\
[cameras.mvs_0]\nwidth = 320\nheight = 180\n[cameras.mvs_1]\nwidth = 320\nheight = 180\n";

/// A test whose prerequisite `missing` is absent: in CI (`CI=true`, where `.ci/setup` installs
/// every prerequisite) that is a failure, never a pass; elsewhere the skip is printed as
/// `skipped: ...` in the test's output, so it is seen. Returns so the caller can `return`.
pub fn skip_unless_ci(test: &str, missing: &str) {
    if std::env::var("CI").is_ok_and(|v| v == "true") {
        panic!("{test}: {missing}, and CI=true: .ci/setup should have provided it");
    }
    println!("skipped: {test}: {missing}");
    eprintln!("skipped: {test}: {missing}");
}

/// How often [`wait_for`] and [`wait_until`] look again.
const POLL: std::time::Duration = std::time::Duration::from_millis(20);

/// Polls `condition` until it gives a value and returns it, or fails the test saying it waited
/// `timeout` for `what`. The timeout is a bound for a machine under load, not a figure: set it
/// generously (tens of seconds) and let the event end the wait.
pub fn wait_for<T>(
    timeout: std::time::Duration,
    what: &str,
    mut condition: impl FnMut() -> Option<T>,
) -> T {
    let deadline = std::time::Instant::now() + timeout;
    loop {
        if let Some(v) = condition() {
            return v;
        }
        assert!(
            std::time::Instant::now() < deadline,
            "waited {timeout:?} for {what}"
        );
        std::thread::sleep(POLL);
    }
}

/// [`wait_for`] a condition that holds or not.
pub fn wait_until(timeout: std::time::Duration, what: &str, mut condition: impl FnMut() -> bool) {
    wait_for(timeout, what, || condition().then_some(()));
}

/// How many samples of `topic` a device's published log (`--published-log`: one line per
/// sample, topic first, tab-separated) holds so far; 0 while the file is not there. The device
/// flushes it every 100 ms, so this lags what it published by at most that.
pub fn published_count(log: &Path, topic: &str) -> usize {
    std::fs::read_to_string(log)
        .map(|text| {
            text.lines()
                .filter(|l| l.split('\t').next() == Some(topic))
                .count()
        })
        .unwrap_or(0)
}

/// Waits (at most `timeout`) until a device's published log holds `n` samples of `topic`: the
/// device has streamed that long, whatever the load of the machine.
pub fn wait_for_published(log: &Path, topic: &str, n: usize, timeout: std::time::Duration) {
    wait_until(
        timeout,
        &format!("{n} samples of {topic} in {}", log.display()),
        || published_count(log, topic) >= n,
    );
}

/// The lines a child process writes to one of its pipes, read by a thread of their own (so the
/// child never blocks on a full pipe) and kept: to wait for one (a status line that says the
/// process reached a point), and for the failure report.
#[derive(Debug)]
pub struct Lines {
    name: String,
    shared: std::sync::Arc<(Mutex<LinesSoFar>, std::sync::Condvar)>,
    reader: Option<std::thread::JoinHandle<()>>,
}

#[derive(Debug, Default)]
struct LinesSoFar {
    lines: Vec<String>,
    closed: bool,
}

impl Lines {
    /// Reads `pipe` (a child's `stdout` or `stderr`, taken from it) line by line; `name` says
    /// which in messages.
    pub fn read(name: &str, pipe: impl std::io::Read + Send + 'static) -> Self {
        use std::io::BufRead as _;
        let shared =
            std::sync::Arc::new((Mutex::new(LinesSoFar::default()), std::sync::Condvar::new()));
        let reader = {
            let shared = shared.clone();
            std::thread::spawn(move || {
                let (state, changed) = &*shared;
                for line in std::io::BufReader::new(pipe).lines().map_while(Result::ok) {
                    state
                        .lock()
                        .unwrap_or_else(|e| e.into_inner())
                        .lines
                        .push(line);
                    changed.notify_all();
                }
                state.lock().unwrap_or_else(|e| e.into_inner()).closed = true;
                changed.notify_all();
            })
        };
        Self {
            name: name.to_string(),
            shared,
            reader: Some(reader),
        }
    }

    /// Waits for the first line for which `matches` holds and returns it; fails the test saying
    /// it waited for `what` (and showing the lines so far) when `timeout` passes first or the
    /// pipe closes without such a line.
    pub fn wait_for_line(
        &self,
        timeout: std::time::Duration,
        what: &str,
        matches: impl Fn(&str) -> bool,
    ) -> String {
        let deadline = std::time::Instant::now() + timeout;
        let (state, changed) = &*self.shared;
        let mut s = state.lock().unwrap_or_else(|e| e.into_inner());
        loop {
            if let Some(line) = s.lines.iter().find(|l| matches(l)) {
                return line.clone();
            }
            let now = std::time::Instant::now();
            assert!(
                !s.closed,
                "{} closed before {what}; its lines:\n{}",
                self.name,
                s.lines.join("\n")
            );
            assert!(
                now < deadline,
                "waited {timeout:?} on {} for {what}; its lines:\n{}",
                self.name,
                s.lines.join("\n")
            );
            s = changed
                .wait_timeout(s, deadline - now)
                .unwrap_or_else(|e| e.into_inner())
                .0;
        }
    }

    /// Every line so far.
    pub fn so_far(&self) -> Vec<String> {
        let (state, _) = &*self.shared;
        state
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .lines
            .clone()
    }

    /// Every line, once the pipe has closed (the child has exited).
    pub fn all(mut self) -> Vec<String> {
        if let Some(reader) = self.reader.take() {
            let _ = reader.join();
        }
        self.so_far()
    }
}

/// Sessions record one at a time within a test binary (concurrent device processes on two cores
/// would each fall far behind their pacing); hold the guard while recording.
pub fn session_lock() -> MutexGuard<'static, ()> {
    static LOCK: Mutex<()> = Mutex::new(());
    LOCK.lock().unwrap_or_else(|e| e.into_inner())
}

/// Runs `cmd` and prints the command line, its exit status and its output (the test runner
/// shows what a test printed when it fails).
pub fn run_logged(cmd: &mut Command) -> Output {
    let shown = format!("{cmd:?}");
    let out = cmd
        .output()
        .unwrap_or_else(|e| panic!("could not start {shown}: {e}"));
    eprintln!("{}", describe(&shown, &out));
    out
}

fn describe(shown: &str, out: &Output) -> String {
    format!(
        "$ {shown}\n--- exit: {}\n--- stdout:\n{}\n--- stderr:\n{}",
        out.status,
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    )
}

/// One test's scratch directory and the log of the commands it ran.
#[derive(Debug)]
pub struct Harness {
    name: String,
    dir: tempfile::TempDir,
    log: RefCell<Vec<String>>,
}

impl Harness {
    /// A fresh scratch directory for the test `name`.
    pub fn new(name: &str) -> Self {
        let dir = tempfile::Builder::new()
            .prefix(&format!("flexrec-{name}-"))
            .tempdir()
            .expect("a temporary directory");
        Self {
            name: name.to_string(),
            dir,
            log: RefCell::new(Vec::new()),
        }
    }

    /// The scratch directory.
    pub fn dir(&self) -> &Path {
        self.dir.path()
    }

    /// A path in the scratch directory.
    pub fn path(&self, name: &str) -> PathBuf {
        self.dir.path().join(name)
    }

    /// The `flexrec` binary as a command, run in the scratch directory.
    pub fn flexrec(&self) -> Command {
        let mut cmd = Command::new(flexrec_bin());
        cmd.current_dir(self.dir());
        cmd
    }

    /// The virtualenv's Python as a command, run in the scratch directory.
    pub fn python(&self) -> Command {
        let mut cmd = Command::new(venv_tool("python"));
        cmd.current_dir(self.dir());
        cmd
    }

    /// Runs `cmd` and logs it with its output; returns the output whatever the exit status.
    pub fn output(&self, cmd: &mut Command) -> Output {
        let shown = format!("{cmd:?}");
        let out = cmd
            .output()
            .unwrap_or_else(|e| panic!("could not start {shown}: {e}"));
        self.log.borrow_mut().push(describe(&shown, &out));
        out
    }

    /// Runs `cmd`, which must succeed (the test fails with the report otherwise).
    pub fn run(&self, cmd: &mut Command) -> Output {
        let out = self.output(cmd);
        assert!(
            out.status.success(),
            "{}: command failed: {cmd:?} ({})",
            self.name,
            out.status
        );
        out
    }

    /// Runs `cmd`, which must fail; returns its standard error.
    pub fn run_failing(&self, cmd: &mut Command) -> String {
        let out = self.output(cmd);
        assert!(
            !out.status.success(),
            "{}: command succeeded but should have failed: {cmd:?}",
            self.name
        );
        String::from_utf8_lossy(&out.stderr).into_owned()
    }

    /// Adds a line to the failure report (values a test compared, a note).
    pub fn note(&self, line: impl Into<String>) {
        self.log.borrow_mut().push(line.into());
    }

    /// Every command and note so far, and the scratch directory's files with their sizes.
    pub fn report(&self) -> String {
        let mut out = format!("=== {} ===\n", self.name);
        for entry in self.log.borrow().iter() {
            out.push_str(entry);
            out.push('\n');
        }
        out.push_str(&format!("--- files in {}:\n", self.dir().display()));
        let mut files = Vec::new();
        list_files(self.dir(), &mut files);
        files.sort();
        for (path, len) in files {
            out.push_str(&format!("  {} ({len} bytes)\n", path.display()));
        }
        out
    }
}

fn list_files(dir: &Path, out: &mut Vec<(PathBuf, u64)>) {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return;
    };
    for e in entries.flatten() {
        let path = e.path();
        if path.is_dir() {
            list_files(&path, out);
        } else {
            out.push((path, e.metadata().map(|m| m.len()).unwrap_or(0)));
        }
    }
}

impl Drop for Harness {
    fn drop(&mut self) {
        if std::thread::panicking() {
            eprintln!("{}", self.report());
        }
    }
}

/// Two hosts on this machine (network namespaces joined by a veth pair), from the link crate.
pub use flexrec_link::netns::TwoHosts;
