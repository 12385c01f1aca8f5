//! The simulated cameras: intrinsics with an optional Brown-Conrady lens model, ROS `CameraInfo`
//! data, mounts (fixed in the world or riding on the end effector) and the default six-camera rig.
//!
//! Frames: every camera pose is given as `world_from_camera` in the optical convention (z forward,
//! x right, y down). Pixel coordinates follow OpenCV/ROS: integer coordinates are pixel centres,
//! `(0, 0)` is the centre of the top-left pixel.

use nalgebra::{Isometry3, Point2, Point3, Translation3, UnitQuaternion, Vector3};

use crate::error::SimError;
use crate::scene::{CameraId, SceneLayout, look_at_opencv};

/// Radial-tangential (Brown-Conrady, ROS `plumb_bob`) lens distortion coefficients.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct BrownConrady {
    /// First radial coefficient.
    pub k1: f64,
    /// Second radial coefficient.
    pub k2: f64,
    /// First tangential coefficient.
    pub p1: f64,
    /// Second tangential coefficient.
    pub p2: f64,
    /// Third radial coefficient.
    pub k3: f64,
}

impl BrownConrady {
    /// Applies the distortion to normalised image coordinates `(x, y) = (X/Z, Y/Z)`.
    pub fn distort(&self, x: f64, y: f64) -> (f64, f64) {
        let r2 = x * x + y * y;
        let radial = 1.0 + r2 * (self.k1 + r2 * (self.k2 + r2 * self.k3));
        let xd = x * radial + 2.0 * self.p1 * x * y + self.p2 * (r2 + 2.0 * x * x);
        let yd = y * radial + self.p1 * (r2 + 2.0 * y * y) + 2.0 * self.p2 * x * y;
        (xd, yd)
    }

    /// Inverts [`BrownConrady::distort`] by fixed-point iteration (converges for mild distortion,
    /// the regime this simulator uses). Returns `None` if it has not converged to 1e-12.
    pub fn undistort(&self, xd: f64, yd: f64) -> Option<(f64, f64)> {
        let (mut x, mut y) = (xd, yd);
        for _ in 0..200 {
            let r2 = x * x + y * y;
            let radial = 1.0 + r2 * (self.k1 + r2 * (self.k2 + r2 * self.k3));
            let dx = 2.0 * self.p1 * x * y + self.p2 * (r2 + 2.0 * x * x);
            let dy = self.p1 * (r2 + 2.0 * y * y) + 2.0 * self.p2 * x * y;
            let nx = (xd - dx) / radial;
            let ny = (yd - dy) / radial;
            let step = (nx - x).abs().max((ny - y).abs());
            x = nx;
            y = ny;
            if step < 1e-12 {
                return Some((x, y));
            }
        }
        None
    }
}

/// A lens model: ideal pinhole or pinhole with Brown-Conrady distortion.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub enum Distortion {
    /// Distortion-free pinhole.
    None,
    /// Brown-Conrady (`plumb_bob`) distortion.
    BrownConrady(BrownConrady),
}

/// Pinhole intrinsics of one image stream.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Intrinsics {
    /// Image width, pixels.
    pub width: u32,
    /// Image height, pixels.
    pub height: u32,
    /// Focal length along x, pixels.
    pub fx: f64,
    /// Focal length along y, pixels.
    pub fy: f64,
    /// Principal point x, pixels.
    pub cx: f64,
    /// Principal point y, pixels.
    pub cy: f64,
    /// Lens distortion.
    pub distortion: Distortion,
}

impl Intrinsics {
    /// Checks that the intrinsics describe a usable camera; `stream` names it in errors
    /// (e.g. `"kinect_0.color"`).
    pub fn validate(&self, stream: &str) -> Result<(), SimError> {
        let bad = |field: &'static str, value: f64, message: &str| SimError::InvalidConfig {
            field,
            value: format!("{value} ({stream})"),
            message: message.to_string(),
        };
        if self.width == 0 || self.width > 8192 {
            return Err(bad(
                "camera width",
                f64::from(self.width),
                "must be 1..=8192 pixels",
            ));
        }
        if self.height == 0 || self.height > 8192 {
            return Err(bad(
                "camera height",
                f64::from(self.height),
                "must be 1..=8192 pixels",
            ));
        }
        for (field, v) in [("camera fx", self.fx), ("camera fy", self.fy)] {
            if !(v.is_finite() && v > 0.0) {
                return Err(bad(field, v, "focal length must be finite and positive"));
            }
        }
        for (field, v) in [("camera cx", self.cx), ("camera cy", self.cy)] {
            if !v.is_finite() {
                return Err(bad(field, v, "principal point must be finite"));
            }
        }
        if let Distortion::BrownConrady(d) = self.distortion {
            for (field, v) in [
                ("camera k1", d.k1),
                ("camera k2", d.k2),
                ("camera p1", d.p1),
                ("camera p2", d.p2),
                ("camera k3", d.k3),
            ] {
                if !(v.is_finite() && v.abs() < 1.0) {
                    return Err(bad(
                        field,
                        v,
                        "distortion coefficients must be finite and below 1 in magnitude",
                    ));
                }
            }
            // The renderer inverts the lens model per pixel; make sure that works at the corners.
            let (w, h) = (f64::from(self.width - 1), f64::from(self.height - 1));
            for (u, v) in [(0.0, 0.0), (w, 0.0), (0.0, h), (w, h)] {
                let ok = self
                    .pixel_to_ray(u, v)
                    .and_then(|r| self.project(&Point3::from(r)))
                    .is_some_and(|p| (p.x - u).abs() < 1e-3 && (p.y - v).abs() < 1e-3);
                if !ok {
                    return Err(bad(
                        "camera distortion",
                        d.k1,
                        "lens model is not invertible at the image corners",
                    ));
                }
            }
        }
        Ok(())
    }

    /// Projects a point in the camera optical frame (metres) to pixel coordinates through the lens
    /// model. Returns `None` for points at or behind the camera (z <= 1 mm).
    pub fn project(&self, p_camera: &Point3<f64>) -> Option<Point2<f64>> {
        if p_camera.z <= 1e-3 {
            return None;
        }
        let x = p_camera.x / p_camera.z;
        let y = p_camera.y / p_camera.z;
        let (xd, yd) = match self.distortion {
            Distortion::None => (x, y),
            Distortion::BrownConrady(d) => d.distort(x, y),
        };
        Some(Point2::new(self.fx * xd + self.cx, self.fy * yd + self.cy))
    }

    /// The undistorted normalised ray `(x, y, 1)` through pixel `(u, v)`, or `None` if the lens
    /// model cannot be inverted there.
    pub fn pixel_to_ray(&self, u: f64, v: f64) -> Option<Vector3<f64>> {
        let xd = (u - self.cx) / self.fx;
        let yd = (v - self.cy) / self.fy;
        let (x, y) = match self.distortion {
            Distortion::None => (xd, yd),
            Distortion::BrownConrady(d) => d.undistort(xd, yd)?,
        };
        Some(Vector3::new(x, y, 1.0))
    }

    /// Deprojects pixel `(u, v)` with optical-axis depth `depth_m` to a point in the camera frame.
    pub fn deproject(&self, u: f64, v: f64, depth_m: f64) -> Option<Point3<f64>> {
        self.pixel_to_ray(u, v).map(|r| Point3::from(r * depth_m))
    }

    /// The ROS `sensor_msgs/CameraInfo` content for this stream (monocular: `R = I`, `P = [K | 0]`).
    pub fn camera_info(&self) -> CameraInfo {
        let d = match self.distortion {
            Distortion::None => vec![0.0; 5],
            Distortion::BrownConrady(b) => vec![b.k1, b.k2, b.p1, b.p2, b.k3],
        };
        CameraInfo {
            width: self.width,
            height: self.height,
            distortion_model: "plumb_bob".to_string(),
            d,
            k: [self.fx, 0.0, self.cx, 0.0, self.fy, self.cy, 0.0, 0.0, 1.0],
            r: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
            p: [
                self.fx, 0.0, self.cx, 0.0, 0.0, self.fy, self.cy, 0.0, 0.0, 0.0, 1.0, 0.0,
            ],
        }
    }
}

/// Everything a ROS `sensor_msgs/CameraInfo` carries besides the header.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct CameraInfo {
    /// Image width, pixels.
    pub width: u32,
    /// Image height, pixels.
    pub height: u32,
    /// `"plumb_bob"` (D = k1, k2, p1, p2, k3; all zero for a distortion-free lens).
    pub distortion_model: String,
    /// Distortion coefficients.
    pub d: Vec<f64>,
    /// Row-major 3x3 camera matrix.
    pub k: [f64; 9],
    /// Row-major 3x3 rectification matrix.
    pub r: [f64; 9],
    /// Row-major 3x4 projection matrix.
    pub p: [f64; 12],
}

/// The three kinds of camera in the PokeFlex lab, named by the lab's catalogue.
pub use flexrec_schemas::lab::CameraKind;

/// Where a camera is fixed.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Mount {
    /// Fixed in the lab: `world_from_camera` (colour optical frame).
    World(Isometry3<f64>),
    /// Riding on the tool: `end_effector_from_camera` (colour optical frame).
    EndEffector(Isometry3<f64>),
}

impl Mount {
    /// The colour optical frame in the world given the current end-effector pose.
    pub fn world_from_camera(&self, world_from_end_effector: &Isometry3<f64>) -> Isometry3<f64> {
        match self {
            Mount::World(p) => *p,
            Mount::EndEffector(p) => world_from_end_effector * p,
        }
    }

    /// Whether the camera moves with the end effector.
    pub fn is_moving(&self) -> bool {
        matches!(self, Mount::EndEffector(_))
    }
}

/// Depth sensor model: intrinsics, pose relative to the colour camera, range and noise.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct DepthSensor {
    /// Depth image intrinsics.
    pub intrinsics: Intrinsics,
    /// Pose of the depth optical frame in the colour optical frame.
    pub color_from_depth: Isometry3<f64>,
    /// Nearest valid depth, metres.
    pub min_range_m: f64,
    /// Farthest valid depth, metres.
    pub max_range_m: f64,
    /// Noise standard deviation at zero range, metres.
    pub noise_sigma_0_m: f64,
    /// Range-dependent noise: `sigma(z) = noise_sigma_0_m + noise_sigma_z2_per_m * z^2`.
    pub noise_sigma_z2_per_m: f64,
    /// A pixel is invalid when the cosine between surface normal and viewing ray is below this.
    pub min_incidence_cos: f64,
    /// A pixel is invalid when a 4-neighbour's depth differs by more than this fraction of its depth
    /// (flying-pixel filter at depth edges).
    pub edge_jump_fraction: f64,
}

impl DepthSensor {
    /// Standard deviation of the depth noise at range `z_m`, metres.
    pub fn noise_sigma_m(&self, z_m: f64) -> f64 {
        self.noise_sigma_0_m + self.noise_sigma_z2_per_m * z_m * z_m
    }
}

/// One simulated camera: a colour stream, an optional depth stream, a mount and an exposure.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Camera {
    /// Which camera.
    pub id: CameraId,
    /// Device kind.
    pub kind: CameraKind,
    /// Colour stream intrinsics.
    pub color: Intrinsics,
    /// Depth stream, if the device has one.
    pub depth: Option<DepthSensor>,
    /// Mount of the colour optical frame.
    pub mount: Mount,
    /// Exposure time of one frame, nanoseconds.
    pub exposure_ns: u64,
    /// Frame rate the device streams at, Hz.
    pub frame_rate_hz: f64,
}

impl Camera {
    /// Checks the camera's parameters.
    pub fn validate(&self) -> Result<(), SimError> {
        let id = self.id.as_str();
        self.color.validate(&format!("{id}.color"))?;
        let bad = |field: &'static str, value: f64, message: &str| SimError::InvalidConfig {
            field,
            value: format!("{value} ({id})"),
            message: message.to_string(),
        };
        if let Some(d) = &self.depth {
            d.intrinsics.validate(&format!("{id}.depth"))?;
            if !(d.min_range_m > 0.0 && d.min_range_m < d.max_range_m) {
                return Err(bad(
                    "depth min_range_m",
                    d.min_range_m,
                    "must be positive and below max_range_m",
                ));
            }
            if !(d.noise_sigma_0_m >= 0.0 && d.noise_sigma_z2_per_m >= 0.0) {
                return Err(bad(
                    "depth noise sigma",
                    d.noise_sigma_0_m,
                    "noise coefficients must be non-negative",
                ));
            }
            if !(0.0..1.0).contains(&d.min_incidence_cos) {
                return Err(bad(
                    "depth min_incidence_cos",
                    d.min_incidence_cos,
                    "must be in [0, 1)",
                ));
            }
            if !d.edge_jump_fraction.is_finite() || d.edge_jump_fraction <= 0.0 {
                return Err(bad(
                    "depth edge_jump_fraction",
                    d.edge_jump_fraction,
                    "must be positive",
                ));
            }
        }
        if self.exposure_ns == 0 || self.exposure_ns > 1_000_000_000 {
            return Err(bad(
                "camera exposure_ns",
                self.exposure_ns as f64,
                "must be 1 ns ..= 1 s",
            ));
        }
        if !(self.frame_rate_hz > 0.0 && self.frame_rate_hz <= 1000.0) {
            return Err(bad(
                "camera frame_rate_hz",
                self.frame_rate_hz,
                "must be in (0, 1000]",
            ));
        }
        Ok(())
    }

    /// Colour optical frame in the world given the end-effector pose (ignored by fixed cameras).
    pub fn world_from_color(&self, world_from_end_effector: &Isometry3<f64>) -> Isometry3<f64> {
        self.mount.world_from_camera(world_from_end_effector)
    }

    /// Depth optical frame in the world, if the camera has a depth stream.
    pub fn world_from_depth(
        &self,
        world_from_end_effector: &Isometry3<f64>,
    ) -> Option<Isometry3<f64>> {
        self.depth
            .as_ref()
            .map(|d| self.world_from_color(world_from_end_effector) * d.color_from_depth)
    }

    /// ROS `CameraInfo` of the colour stream.
    pub fn color_camera_info(&self) -> CameraInfo {
        self.color.camera_info()
    }

    /// ROS `CameraInfo` of the depth stream, if any.
    pub fn depth_camera_info(&self) -> Option<CameraInfo> {
        self.depth.as_ref().map(|d| d.intrinsics.camera_info())
    }
}

/// Azure Kinect colour intrinsics at 1280x720 with mild Brown-Conrady distortion.
pub fn kinect_color_intrinsics() -> Intrinsics {
    Intrinsics {
        width: 1280,
        height: 720,
        fx: 606.0,
        fy: 605.5,
        cx: 638.2,
        cy: 366.8,
        distortion: Distortion::BrownConrady(BrownConrady {
            k1: 0.072,
            k2: -0.061,
            p1: 0.0006,
            p2: -0.0004,
            k3: 0.012,
        }),
    }
}

/// Azure Kinect NFOV-unbinned depth intrinsics at 640x576 with mild Brown-Conrady distortion.
pub fn kinect_depth_intrinsics() -> Intrinsics {
    Intrinsics {
        width: 640,
        height: 576,
        fx: 504.2,
        fy: 504.4,
        cx: 321.5,
        cy: 329.7,
        distortion: Distortion::BrownConrady(BrownConrady {
            k1: 0.051,
            k2: -0.032,
            p1: 0.0003,
            p2: 0.0002,
            k3: 0.004,
        }),
    }
}

/// Azure Kinect depth sensor model: ToF, 0.5-3.86 m, about 1.2 mm noise at 1 m.
pub fn kinect_depth_sensor() -> DepthSensor {
    DepthSensor {
        intrinsics: kinect_depth_intrinsics(),
        // The depth imager sits 32 mm beside the colour imager and is tilted 6 degrees down.
        color_from_depth: Isometry3::from_parts(
            Translation3::new(-0.032, -0.002, 0.004),
            UnitQuaternion::from_axis_angle(&Vector3::x_axis(), (-6.0f64).to_radians()),
        ),
        min_range_m: 0.5,
        max_range_m: 3.86,
        noise_sigma_0_m: 0.0005,
        noise_sigma_z2_per_m: 0.0008,
        min_incidence_cos: 0.12,
        edge_jump_fraction: 0.03,
    }
}

/// RealSense D405 intrinsics at 848x480 (colour and depth come from the same imager).
pub fn d405_intrinsics() -> Intrinsics {
    Intrinsics {
        width: 848,
        height: 480,
        fx: 432.5,
        fy: 432.5,
        cx: 423.6,
        cy: 240.8,
        distortion: Distortion::None,
    }
}

/// RealSense D405 depth model: stereo, 7-50 cm optimum (valid to 1 m), error growing with z^2.
pub fn d405_depth_sensor() -> DepthSensor {
    DepthSensor {
        intrinsics: d405_intrinsics(),
        color_from_depth: Isometry3::identity(),
        min_range_m: 0.07,
        max_range_m: 1.0,
        noise_sigma_0_m: 0.0001,
        noise_sigma_z2_per_m: 0.004,
        min_incidence_cos: 0.15,
        edge_jump_fraction: 0.04,
    }
}

/// Capture-system colour camera intrinsics (1280x720, narrower field of view, distortion-free).
pub fn capture_system_intrinsics() -> Intrinsics {
    Intrinsics {
        width: 1280,
        height: 720,
        fx: 1100.0,
        fy: 1100.0,
        cx: 639.5,
        cy: 359.5,
        distortion: Distortion::None,
    }
}

/// Default Kinect colour exposure, nanoseconds (`ClockConfig::kinect_color_exposure_ns`).
pub const KINECT_EXPOSURE_NS: u64 = 8_000_000;
/// Default D405 exposure, nanoseconds (the clock model's default, `ClockConfig::d405_exposure_ns`).
pub const D405_EXPOSURE_NS: u64 = 4_000_000;
/// Default capture-system exposure, nanoseconds (`ClockConfig::mvs_exposure_ns`).
pub const CAPTURE_SYSTEM_EXPOSURE_NS: u64 = 5_000_000;

/// JPEG quality of the cameras' on-board encoders.
pub const ONBOARD_JPEG_QUALITY: u8 = 90;

/// Encodes an rgb8 image as the cameras' on-board MJPEG encoders deliver colour (Kinect and
/// capture system): baseline JPEG at [`ONBOARD_JPEG_QUALITY`], 4:2:2 chroma (16 x 8 pixel MCUs)
/// and a restart marker after every row of MCUs, as hardware encoders write them so that a
/// damaged row does not spoil the rest of the frame. (It also lets a reader decode only the rows
/// it needs.) Appends to `out`. The encoder is [`crate::jpeg`].
pub fn encode_onboard_jpeg(
    rgb8: &[u8],
    width: u32,
    height: u32,
    out: &mut Vec<u8>,
) -> Result<(), SimError> {
    crate::jpeg::encode_rgb_422(rgb8, width, height, ONBOARD_JPEG_QUALITY, out)
}

/// Offset of the Kinects' eyes from the object rest position (x mirrored for `kinect_1`), metres.
/// Closer than the layout's placement hint so the sync screen is at least 120 px wide in colour.
pub const KINECT_EYE_OFFSET_M: [f64; 3] = [0.62, -0.50, 0.45];

/// The default six-camera rig for a layout, in [`CameraId::ALL`] order: the Kinects on opposing
/// sides of the object aimed at the layout's Kinect target, the D405s on the layout's tool mounts,
/// the capture-system cameras at the layout's placement hints.
pub fn default_rig(layout: &SceneLayout) -> Result<Vec<Camera>, SimError> {
    let hint = |id: CameraId| {
        layout
            .camera_hint(id)
            .ok_or_else(|| SimError::InvalidConfig {
                field: "scene layout cameras",
                value: id.as_str().to_string(),
                message: "the layout has no placement hint for this camera".to_string(),
            })
    };
    let object = layout.object_rest_pose * Point3::origin();
    let mut rig = Vec::with_capacity(6);
    for id in CameraId::ALL {
        let camera = match id {
            CameraId::Kinect0 | CameraId::Kinect1 => {
                let sign = if id == CameraId::Kinect0 { 1.0 } else { -1.0 };
                let [dx, dy, dz] = KINECT_EYE_OFFSET_M;
                let eye = object + Vector3::new(sign * dx, dy, dz);
                Camera {
                    id,
                    kind: CameraKind::AzureKinect,
                    color: kinect_color_intrinsics(),
                    depth: Some(kinect_depth_sensor()),
                    mount: Mount::World(look_at_opencv(eye, hint(id)?.look_at_world)),
                    exposure_ns: KINECT_EXPOSURE_NS,
                    frame_rate_hz: 30.0,
                }
            }
            CameraId::D405_0 | CameraId::D405_1 => {
                let index = usize::from(id == CameraId::D405_1);
                Camera {
                    id,
                    kind: CameraKind::RealSenseD405,
                    color: d405_intrinsics(),
                    depth: Some(d405_depth_sensor()),
                    mount: Mount::EndEffector(layout.d405_mount[index]),
                    exposure_ns: D405_EXPOSURE_NS,
                    frame_rate_hz: 30.0,
                }
            }
            CameraId::Mvs0 | CameraId::Mvs1 => Camera {
                id,
                kind: CameraKind::CaptureSystem,
                color: capture_system_intrinsics(),
                depth: None,
                mount: Mount::World(hint(id)?.world_from_camera),
                exposure_ns: CAPTURE_SYSTEM_EXPOSURE_NS,
                frame_rate_hz: 30.0,
            },
        };
        camera.validate()?;
        rig.push(camera);
    }
    Ok(rig)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn distortion_round_trips_across_the_image() {
        for intr in [
            kinect_color_intrinsics(),
            kinect_depth_intrinsics(),
            d405_intrinsics(),
        ] {
            intr.validate("test").unwrap();
            for (u, v) in [
                (0.0, 0.0),
                (100.5, 600.0),
                (640.0, 360.0),
                (f64::from(intr.width - 1), f64::from(intr.height - 1)),
            ] {
                let p = intr.deproject(u, v, 1.7).unwrap();
                assert!((p.z - 1.7).abs() < 1e-12);
                let q = intr.project(&p).unwrap();
                assert!(
                    (q.x - u).abs() < 1e-6 && (q.y - v).abs() < 1e-6,
                    "{u},{v} -> {q:?}"
                );
            }
        }
        // Mild: the corner of the Kinect colour image moves by a few pixels only, outward.
        let k = kinect_color_intrinsics();
        let ideal = Intrinsics {
            distortion: Distortion::None,
            ..k
        };
        let p = Point3::new(-0.9, -0.5, 1.0);
        let (a, b) = (k.project(&p).unwrap(), ideal.project(&p).unwrap());
        assert!(
            (a - b).norm() > 1.0 && (a - b).norm() < 80.0,
            "{}",
            (a - b).norm()
        );
    }

    #[test]
    fn invalid_intrinsics_name_the_field() {
        let mut k = kinect_color_intrinsics();
        k.fx = -3.0;
        let e = k.validate("kinect_0.color").unwrap_err().to_string();
        assert!(
            e.contains("fx") && e.contains("kinect_0.color") && e.contains("-3"),
            "{e}"
        );
        let mut k = kinect_color_intrinsics();
        k.distortion = Distortion::BrownConrady(BrownConrady {
            k1: 0.9,
            k2: 0.9,
            p1: 0.0,
            p2: 0.0,
            k3: 0.9,
        });
        assert!(k.validate("x").is_err());
    }

    #[test]
    fn kinect_screen_and_object_are_in_view() {
        let layout = SceneLayout::default();
        let rig = default_rig(&layout).unwrap();
        let object = layout.object_rest_pose * Point3::new(0.0, 0.0, 0.07);
        for cam in rig.iter().filter(|c| !c.mount.is_moving()) {
            let pose = cam.world_from_color(&Isometry3::identity());
            let px: Vec<_> = layout
                .screen
                .corners_world()
                .iter()
                .map(|c| cam.color.project(&(pose.inverse() * c)).unwrap())
                .collect();
            for p in &px {
                assert!(
                    p.x > 0.0
                        && p.y > 0.0
                        && p.x < f64::from(cam.color.width)
                        && p.y < f64::from(cam.color.height),
                    "{}: corner {p:?}",
                    cam.id
                );
            }
            let width = px.iter().map(|p| p.x).fold(f64::MIN, f64::max)
                - px.iter().map(|p| p.x).fold(f64::MAX, f64::min);
            assert!(width >= 120.0, "{}: screen {width:.0} px wide", cam.id);
            let o = cam.color.project(&(pose.inverse() * object)).unwrap();
            assert!(
                o.x > 100.0
                    && o.x < f64::from(cam.color.width) - 100.0
                    && o.y > 100.0
                    && o.y < f64::from(cam.color.height) - 100.0,
                "{}: object at {o:?}",
                cam.id
            );
            if let Some(d) = cam.world_from_depth(&Isometry3::identity()) {
                let o = cam
                    .depth
                    .unwrap()
                    .intrinsics
                    .project(&(d.inverse() * object))
                    .unwrap();
                assert!(
                    o.x > 50.0 && o.x < 590.0 && o.y > 50.0 && o.y < 526.0,
                    "{} depth: object at {o:?}",
                    cam.id
                );
            }
        }
    }
}
