//! The PokeFlex lab as every flexrec crate names it: its machines, its cameras, their frames and
//! the poking stick. The simulator, the devices, replay, the aligner and the export all take these
//! names from here.

use serde::{Deserialize, Serialize};
use std::fmt;
use std::str::FromStr;

/// Length of the transparent acrylic poking stick from the end-effector flange to its tip, m
/// (the stick tip is `ee_pose * (0, 0, STICK_LENGTH_M)`).
pub const STICK_LENGTH_M: f64 = 0.192;
/// Radius of the poking stick, m.
pub const STICK_RADIUS_M: f64 = 0.010;

/// The world frame: metres, right-handed, `z` up, origin on the table top under the object.
pub const WORLD_FRAME: &str = "world";
/// The end-effector (flange) frame the D405s and the stick are mounted on.
pub const EE_FRAME: &str = "ee";

/// The machines of the lab, one OS process each.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum DeviceKind {
    /// Robot PC: end-effector pose, wrench, contact at 120 Hz; two eye-in-hand D405 RGB-D at 30 Hz;
    /// its clock follows LTC.
    RobotPc,
    /// Kinect PC: two hardware-synced Azure Kinect RGB-D at 30 Hz, on its own free-running clock.
    KinectPc,
    /// LTC reader: decodes the sync box's linear timecode audio.
    LtcReader,
    /// Volumetric capture system: LTC-locked cameras and ground-truth meshes.
    Mvs,
}

impl DeviceKind {
    /// All devices of a session.
    pub const ALL: [DeviceKind; 4] = [
        DeviceKind::RobotPc,
        DeviceKind::KinectPc,
        DeviceKind::LtcReader,
        DeviceKind::Mvs,
    ];

    /// The name on the command line and in files, e.g. `robot-pc`.
    pub fn as_str(self) -> &'static str {
        match self {
            DeviceKind::RobotPc => "robot-pc",
            DeviceKind::KinectPc => "kinect-pc",
            DeviceKind::LtcReader => "ltc-reader",
            DeviceKind::Mvs => "mvs",
        }
    }

    /// The cameras this machine runs.
    pub fn cameras(self) -> &'static [CameraId] {
        match self {
            DeviceKind::RobotPc => &[CameraId::D405_0, CameraId::D405_1],
            DeviceKind::KinectPc => &[CameraId::Kinect0, CameraId::Kinect1],
            DeviceKind::Mvs => &[CameraId::Mvs0, CameraId::Mvs1],
            DeviceKind::LtcReader => &[],
        }
    }

    /// Whether the machine decodes LTC and stamps its samples on the LTC timebase online (robot
    /// PC, LTC reader) or is LTC-locked (capture system); the Kinect PC does neither.
    pub fn on_ltc(self) -> bool {
        self != DeviceKind::KinectPc
    }
}

impl fmt::Display for DeviceKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// A name that is not a device or camera of the lab.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown {what} `{name}` (the lab has {known})")]
pub struct UnknownName {
    /// `device` or `camera`.
    pub what: &'static str,
    /// The name given.
    pub name: String,
    /// The names the lab has, comma-separated.
    pub known: String,
}

impl FromStr for DeviceKind {
    type Err = UnknownName;
    fn from_str(s: &str) -> Result<Self, UnknownName> {
        DeviceKind::ALL
            .into_iter()
            .find(|d| d.as_str() == s)
            .ok_or_else(|| UnknownName {
                what: "device",
                name: s.to_string(),
                known: DeviceKind::ALL.map(|d| d.as_str()).join(", "),
            })
    }
}

/// The three kinds of camera in the PokeFlex lab.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum CameraKind {
    /// Azure Kinect, eye-to-hand RGB-D (colour and time-of-flight depth from separate imagers).
    AzureKinect,
    /// Intel RealSense D405 on the tool, eye-in-hand RGB-D (colour from the left stereo imager,
    /// so colour and depth share intrinsics and pose).
    RealSenseD405,
    /// A colour camera of the LTC-locked multi-view capture system.
    CaptureSystem,
}

/// The six cameras of the lab.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
pub enum CameraId {
    /// Azure Kinect, hardware-sync master, on the Kinect PC.
    Kinect0,
    /// Azure Kinect, hardware-sync subordinate, on the Kinect PC.
    Kinect1,
    /// RealSense D405 on the end-effector mount, on the robot PC.
    D405_0,
    /// Second RealSense D405 on the end-effector mount, on the robot PC.
    D405_1,
    /// Capture-system (MVS) camera, LTC-locked.
    Mvs0,
    /// Second capture-system (MVS) camera, LTC-locked.
    Mvs1,
}

impl CameraId {
    /// All cameras in a fixed order.
    pub const ALL: [CameraId; 6] = [
        CameraId::Kinect0,
        CameraId::Kinect1,
        CameraId::D405_0,
        CameraId::D405_1,
        CameraId::Mvs0,
        CameraId::Mvs1,
    ];

    /// The id used in recordings: `kinect_0`, `kinect_1`, `d405_0`, `d405_1`, `mvs_0`, `mvs_1`.
    pub fn as_str(self) -> &'static str {
        match self {
            CameraId::Kinect0 => "kinect_0",
            CameraId::Kinect1 => "kinect_1",
            CameraId::D405_0 => "d405_0",
            CameraId::D405_1 => "d405_1",
            CameraId::Mvs0 => "mvs_0",
            CameraId::Mvs1 => "mvs_1",
        }
    }

    /// The kind of camera.
    pub fn kind(self) -> CameraKind {
        match self {
            CameraId::Kinect0 | CameraId::Kinect1 => CameraKind::AzureKinect,
            CameraId::D405_0 | CameraId::D405_1 => CameraKind::RealSenseD405,
            CameraId::Mvs0 | CameraId::Mvs1 => CameraKind::CaptureSystem,
        }
    }

    /// The machine that runs the camera.
    pub fn device(self) -> DeviceKind {
        match self.kind() {
            CameraKind::AzureKinect => DeviceKind::KinectPc,
            CameraKind::RealSenseD405 => DeviceKind::RobotPc,
            CameraKind::CaptureSystem => DeviceKind::Mvs,
        }
    }

    /// Whether the camera is one of the two Azure Kinects.
    pub fn is_kinect(self) -> bool {
        self.kind() == CameraKind::AzureKinect
    }

    /// Whether the camera is one of the two end-effector D405s.
    pub fn is_d405(self) -> bool {
        self.kind() == CameraKind::RealSenseD405
    }

    /// Whether the camera belongs to the LTC-locked capture system.
    pub fn is_mvs(self) -> bool {
        self.kind() == CameraKind::CaptureSystem
    }

    /// Whether the camera has a depth stream (Kinect and D405).
    pub fn has_depth(self) -> bool {
        !self.is_mvs()
    }

    /// The colour optical frame, e.g. `kinect_0_color_optical`.
    pub fn color_frame(self) -> String {
        format!("{}_color_optical", self.as_str())
    }

    /// The depth optical frame, e.g. `kinect_0_depth_optical`.
    pub fn depth_frame(self) -> String {
        format!("{}_depth_optical", self.as_str())
    }
}

impl fmt::Display for CameraId {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

impl FromStr for CameraId {
    type Err = UnknownName;
    fn from_str(s: &str) -> Result<Self, UnknownName> {
        CameraId::ALL
            .into_iter()
            .find(|c| c.as_str() == s)
            .ok_or_else(|| UnknownName {
                what: "camera",
                name: s.to_string(),
                known: CameraId::ALL.map(|c| c.as_str()).join(", "),
            })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_round_trip_and_unknown_names_list_the_known() {
        for c in CameraId::ALL {
            assert_eq!(c.as_str().parse::<CameraId>(), Ok(c));
            assert!(c.device().cameras().contains(&c));
        }
        for d in DeviceKind::ALL {
            assert_eq!(d.as_str().parse::<DeviceKind>(), Ok(d));
        }
        let e = "kinect_2".parse::<CameraId>().unwrap_err().to_string();
        assert!(e.contains("kinect_2") && e.contains("mvs_1"), "{e}");
        assert_eq!(
            serde_json::to_string(&DeviceKind::KinectPc).expect("json"),
            "\"kinect-pc\""
        );
    }
}
