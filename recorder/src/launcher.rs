//! How a session starts its device processes: a small interface, so the library never names a
//! command-line flag. The `flexrec` binary implements [`DeviceLauncher`] by running itself as
//! `flexrec device`, handing the session document on standard input; a remote host will be a
//! launcher that serves the document over the network.

use crate::Result;
use crate::streams::DeviceKind;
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
