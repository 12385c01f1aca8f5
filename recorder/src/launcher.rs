//! How a session starts its device processes: a small interface, so the library never names a
//! command-line flag. The `flexrec` binary implements [`DeviceLauncher`] by running itself as
//! `flexrec device`, handing the session document on standard input; for devices on other hosts,
//! [`crate::remote::RemoteLauncher`] serves the document over the link.

use crate::document::SessionDocument;
use crate::streams::DeviceKind;
use crate::{RecorderError, Result};
use std::path::{Path, PathBuf};
use std::time::Duration;

/// What a launched device is told: the session document and how to join this session's bus.
#[derive(Debug, Clone, Copy)]
pub struct LaunchSpec<'a> {
    /// The machine to stand in for.
    pub kind: DeviceKind,
    /// The serialized [`crate::document::SessionDocument`].
    pub document: &'a [u8],
    /// The session's bus domain.
    pub domain: &'a str,
    /// Wall-clock instant (ns since the Unix epoch) of the session's LTC start, so every device
    /// runs in step.
    pub wall_start_unix_ns: i64,
    /// Pace to wall-clock time (false: as fast as possible).
    pub realtime: bool,
    /// The session is already streaming: a restarted device joins it
    /// ([`crate::device::DeviceOptions::join`]).
    pub join: bool,
}

/// How a device process ended.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct DeviceExit {
    /// Whether it ended successfully.
    pub success: bool,
    /// Its exit status, as the OS says it.
    pub status: String,
}

/// A running device process.
pub trait RunningDevice: Send {
    /// How it ended, if it has.
    fn try_wait(&mut self) -> Result<Option<DeviceExit>>;
    /// Ends it at once.
    fn kill(&mut self);
    /// Waits until it ends.
    fn wait(&mut self) -> Result<DeviceExit> {
        loop {
            if let Some(exit) = self.try_wait()? {
                return Ok(exit);
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }
}

/// Starts device processes.
pub trait DeviceLauncher: Sync {
    /// Starts the device of `spec`.
    fn launch(&self, spec: &LaunchSpec<'_>) -> Result<Box<dyn RunningDevice>>;
}

/// A device running as a child process of this one.
impl RunningDevice for std::process::Child {
    fn try_wait(&mut self) -> Result<Option<DeviceExit>> {
        let status =
            std::process::Child::try_wait(self).map_err(|e| crate::RecorderError::Device {
                device: format!("process {}", self.id()),
                reason: e.to_string(),
            })?;
        Ok(status.map(|s| DeviceExit {
            success: s.success(),
            status: s.to_string(),
        }))
    }
    fn kill(&mut self) {
        let _ = std::process::Child::kill(self);
        let _ = std::process::Child::wait(self);
    }
}

/// What a device needs to join a running session (`flexrec device KIND --join`): the session
/// process leaves one in [`JoinRecord::dir`] while it runs and removes it when it ends; the
/// record of a killed session is recognised by its dead process and removed by the next one.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct JoinRecord {
    /// The session process.
    pub pid: u32,
    /// The session's bus domain.
    pub domain: String,
    /// Wall-clock instant of the session's LTC start, ns since the Unix epoch.
    pub wall_start_unix_ns: i64,
    /// Whether the devices pace themselves to wall-clock time.
    pub realtime: bool,
    /// The file being recorded.
    pub out: PathBuf,
    /// The session document.
    pub document: serde_json::Value,
    /// Per device that died: where its streams stood in the file, so that the device started
    /// again resumes after them ([`ResumeAfter`]). Filled when the session notices the death.
    #[serde(default)]
    pub resume: std::collections::BTreeMap<String, std::collections::BTreeMap<String, ResumeAfter>>,
    /// The device contract the session speaks ([`flexrec_bus::DEVICE_CONTRACT_VERSION`]): a
    /// device of another contract version refuses to join.
    #[serde(default)]
    pub contract_version: String,
}

/// The newest sample the writer received on one topic: a device that joins again numbers on
/// after `seq`, and it runs as far behind wall-clock pacing as its predecessor did when it
/// published that sample (`publish_wall_ns` against the sample's schedule), so on a machine
/// that runs the session slower than real time it resumes where the session is, not where the
/// wall clock is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct ResumeAfter {
    /// Bus sequence number of the newest sample received.
    pub seq: u64,
    /// When its publisher sent it, ns since the Unix epoch (the sample header's
    /// `publish_wall_ns`).
    pub publish_wall_ns: i64,
}

impl JoinRecord {
    /// Where running sessions leave their records: `$TMPDIR/flexrec-sessions`.
    pub fn dir() -> PathBuf {
        std::env::temp_dir().join("flexrec-sessions")
    }

    /// The record file of the session on bus domain `domain`.
    pub fn path_of(domain: &str) -> PathBuf {
        Self::dir().join(format!("{domain}.json"))
    }

    /// Writes the record (atomically: a joining device never reads half of it); returns its
    /// path.
    pub fn write(&self) -> Result<PathBuf> {
        let dir = Self::dir();
        let io = |path: &Path, source| RecorderError::Io {
            path: path.to_path_buf(),
            source,
        };
        std::fs::create_dir_all(&dir).map_err(|e| io(&dir, e))?;
        let path = Self::path_of(&self.domain);
        let tmp = path.with_extension("json.tmp");
        let json = serde_json::to_vec(self).map_err(|e| io(&tmp, e.into()))?;
        std::fs::write(&tmp, json).map_err(|e| io(&tmp, e))?;
        std::fs::rename(&tmp, &path).map_err(|e| io(&path, e))?;
        Ok(path)
    }

    /// The record of the session on bus domain `domain`, if it has one on this host.
    pub fn of_domain(domain: &str) -> Option<JoinRecord> {
        let bytes = std::fs::read(Self::path_of(domain)).ok()?;
        serde_json::from_slice(&bytes).ok()
    }

    /// Where the recording holds the streams of device `kind` that died (see
    /// [`JoinRecord::resume`]); empty for a device that has not died.
    pub fn resume_of(&self, kind: DeviceKind) -> std::collections::BTreeMap<String, ResumeAfter> {
        self.resume.get(kind.as_str()).cloned().unwrap_or_default()
    }

    /// Removes the record of the session on `domain` (nothing if there is none).
    pub fn remove(domain: &str) {
        let _ = std::fs::remove_file(Self::path_of(domain));
    }

    /// The session document it carries.
    pub fn session_document(&self) -> Result<SessionDocument> {
        let bytes = serde_json::to_vec(&self.document).map_err(|e| RecorderError::Document {
            source_name: format!("join record of {}", self.domain),
            reason: e.to_string(),
        })?;
        SessionDocument::from_json(&bytes, &format!("join record of {}", self.domain))
    }

    /// The records of the sessions running now (their process alive), oldest first; records of
    /// dead sessions are removed on the way.
    pub fn running() -> Vec<(PathBuf, JoinRecord)> {
        let Ok(entries) = std::fs::read_dir(Self::dir()) else {
            return Vec::new();
        };
        let mut out = Vec::new();
        for e in entries.flatten() {
            let path = e.path();
            if path.extension().is_none_or(|x| x != "json") {
                continue;
            }
            let record = std::fs::read(&path)
                .ok()
                .and_then(|b| serde_json::from_slice::<JoinRecord>(&b).ok());
            match record {
                Some(r) if process_running(r.pid) => out.push((path, r)),
                // A killed session's record, or one that is not a record at all.
                _ => {
                    let _ = std::fs::remove_file(&path);
                }
            }
        }
        out.sort_by_key(|(_, r)| r.wall_start_unix_ns);
        out
    }

    /// The running session `selector` names (its bus domain, its process id, or the path of its
    /// record), or the only one running when `selector` is `None`.
    pub fn find(selector: Option<&str>) -> Result<JoinRecord> {
        let err = |reason: String| RecorderError::Join {
            dir: Self::dir(),
            reason,
        };
        if let Some(path) = selector.map(Path::new).filter(|p| p.is_file()) {
            let bytes = std::fs::read(path).map_err(|source| RecorderError::Io {
                path: path.to_path_buf(),
                source,
            })?;
            return serde_json::from_slice(&bytes)
                .map_err(|e| err(format!("{}: not a join record: {e}", path.display())));
        }
        let running = Self::running();
        let list = || {
            running
                .iter()
                .map(|(_, r)| format!("{} (pid {}, writing {})", r.domain, r.pid, r.out.display()))
                .collect::<Vec<_>>()
                .join(", ")
        };
        match selector {
            Some(sel) => running
                .iter()
                .find(|(_, r)| r.domain == sel || r.pid.to_string() == sel)
                .map(|(_, r)| r.clone())
                .ok_or_else(|| {
                    err(format!(
                        "no running session is {sel:?}; running: {}",
                        if running.is_empty() {
                            "none".into()
                        } else {
                            list()
                        }
                    ))
                }),
            None => match running.len() {
                0 => Err(err(
                    "no flexrec session is running on this host (start one with flexrec session)"
                        .into(),
                )),
                1 => Ok(running[0].1.clone()),
                _ => Err(err(format!(
                    "{} sessions are running, name one with --join DOMAIN: {}",
                    running.len(),
                    list()
                ))),
            },
        }
    }
}

/// Whether process `pid` still runs (on Linux, from `/proc/PID/stat`; a zombie has ended).
pub(crate) fn process_running(pid: u32) -> bool {
    match std::fs::read_to_string(format!("/proc/{pid}/stat")) {
        Ok(stat) => stat
            .rsplit_once(')')
            .and_then(|(_, rest)| rest.split_whitespace().next())
            .is_some_and(|state| state != "Z" && state != "X"),
        Err(_) => false,
    }
}
