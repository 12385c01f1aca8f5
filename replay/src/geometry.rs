//! Poses, the transform tree of a session and depth deprojection.

use flexrec_schemas::geometry_msgs::{Pose, Transform};
use flexrec_schemas::sensor_msgs::{CameraInfo, Image};
use nalgebra::{Isometry3, Point3, Quaternion, Translation3, UnitQuaternion, Vector3};
use std::collections::{HashMap, VecDeque};

/// The stick's length and the root frame, as the lab names them.
pub use flexrec_schemas::lab::{STICK_LENGTH_M, WORLD_FRAME};

/// A ROS pose as an isometry.
pub fn pose_to_isometry(pose: &Pose) -> Isometry3<f64> {
    let p = pose.position;
    let q = pose.orientation;
    Isometry3::from_parts(
        Translation3::new(p.x, p.y, p.z),
        UnitQuaternion::from_quaternion(Quaternion::new(q.w, q.x, q.y, q.z)),
    )
}

/// A ROS transform as an isometry.
pub fn transform_to_isometry(t: &Transform) -> Isometry3<f64> {
    let p = t.translation;
    let q = t.rotation;
    Isometry3::from_parts(
        Translation3::new(p.x, p.y, p.z),
        UnitQuaternion::from_quaternion(Quaternion::new(q.w, q.x, q.y, q.z)),
    )
}

/// Linear interpolation of translation and spherical interpolation of rotation, `s` in `[0, 1]`.
pub fn interpolate(a: &Isometry3<f64>, b: &Isometry3<f64>, s: f64) -> Isometry3<f64> {
    let s = s.clamp(0.0, 1.0);
    let t = a.translation.vector.lerp(&b.translation.vector, s);
    let r = a
        .rotation
        .try_slerp(&b.rotation, s, 1e-9)
        .unwrap_or(a.rotation);
    Isometry3::from_parts(Translation3::from(t), r)
}

/// The stick tip in world coordinates for an end-effector pose.
pub fn stick_tip(ee_in_world: &Isometry3<f64>) -> Point3<f64> {
    ee_in_world * Point3::new(0.0, 0.0, STICK_LENGTH_M)
}

/// The stick axis (end-effector z) in world coordinates.
pub fn stick_axis(ee_in_world: &Isometry3<f64>) -> Vector3<f64> {
    ee_in_world.rotation * Vector3::z()
}

/// A dynamic frame: its parent and its time-ordered samples (session time ns, pose in parent).
type DynamicFrame = (String, VecDeque<(u64, Isometry3<f64>)>);

/// The session's transform tree: static transforms (`/tf_static`) and a time-ordered history of
/// dynamic ones (`/tf`), each as the child's pose in its parent.
#[derive(Debug, Default, Clone)]
pub struct TransformTree {
    statics: HashMap<String, (String, Isometry3<f64>)>,
    dynamics: HashMap<String, DynamicFrame>,
    history_limit: usize,
}

impl TransformTree {
    /// An empty tree keeping at most `history_limit` samples per dynamic frame (minimum 2).
    pub fn new(history_limit: usize) -> Self {
        Self {
            history_limit: history_limit.max(2),
            ..Self::default()
        }
    }

    /// Records a static transform.
    pub fn set_static(&mut self, parent: &str, child: &str, child_in_parent: Isometry3<f64>) {
        self.statics
            .insert(child.to_string(), (parent.to_string(), child_in_parent));
    }

    /// Records a dynamic transform sample at `time_ns` (session timebase).
    pub fn push_dynamic(&mut self, parent: &str, child: &str, time_ns: u64, pose: Isometry3<f64>) {
        let limit = self.history_limit;
        let entry = self
            .dynamics
            .entry(child.to_string())
            .or_insert_with(|| (parent.to_string(), VecDeque::new()));
        entry.0 = parent.to_string();
        if entry.1.back().is_some_and(|(t, _)| *t > time_ns) {
            // Out of order: insert at its place so the history stays sorted.
            let at = entry.1.partition_point(|(t, _)| *t <= time_ns);
            entry.1.insert(at, (time_ns, pose));
        } else {
            entry.1.push_back((time_ns, pose));
        }
        while entry.1.len() > limit {
            entry.1.pop_front();
        }
    }

    /// The parent of `frame`, if known.
    pub fn parent(&self, frame: &str) -> Option<&str> {
        self.statics
            .get(frame)
            .map(|(p, _)| p.as_str())
            .or_else(|| self.dynamics.get(frame).map(|(p, _)| p.as_str()))
    }

    /// Whether `frame`'s chain up to the world is made of static transforms only.
    pub fn is_static_chain(&self, frame: &str) -> bool {
        let mut f = frame;
        for _ in 0..64 {
            if f == WORLD_FRAME {
                return true;
            }
            match self.statics.get(f) {
                Some((parent, _)) => f = parent,
                None => return false,
            }
        }
        false
    }

    /// Whether `frame` is known (as a child, or as the world).
    pub fn knows(&self, frame: &str) -> bool {
        frame == WORLD_FRAME || self.parent(frame).is_some()
    }

    /// `frame`'s pose in its parent at `time_ns`, interpolated between the neighbouring dynamic
    /// samples (held at the ends).
    pub fn local(&self, frame: &str, time_ns: u64) -> Option<Isometry3<f64>> {
        if let Some((_, iso)) = self.statics.get(frame) {
            return Some(*iso);
        }
        let (_, samples) = self.dynamics.get(frame)?;
        let after = samples.partition_point(|(t, _)| *t <= time_ns);
        match (
            after.checked_sub(1).map(|i| &samples[i]),
            samples.get(after),
        ) {
            (Some((ta, a)), Some((tb, b))) => {
                let s = (time_ns - ta) as f64 / (tb - ta).max(1) as f64;
                Some(interpolate(a, b, s))
            }
            (Some((_, a)), None) => Some(*a),
            (None, Some((_, b))) => Some(*b),
            (None, None) => None,
        }
    }

    /// `frame`'s pose in the world at `time_ns`, following parents up to `world`.
    pub fn in_world(&self, frame: &str, time_ns: u64) -> Option<Isometry3<f64>> {
        let mut pose = Isometry3::identity();
        let mut current = frame.to_string();
        for _ in 0..32 {
            if current == WORLD_FRAME {
                return Some(pose);
            }
            pose = self.local(&current, time_ns)? * pose;
            current = self.parent(&current)?.to_string();
        }
        None
    }

    /// The chain of frames from the world down to `frame` (excluding `world`), if complete.
    pub fn chain(&self, frame: &str) -> Option<Vec<String>> {
        let mut chain = Vec::new();
        let mut current = frame.to_string();
        for _ in 0..32 {
            if current == WORLD_FRAME {
                chain.reverse();
                return Some(chain);
            }
            let parent = self.parent(&current)?.to_string();
            chain.push(current);
            current = parent;
        }
        None
    }
}

/// Pinhole intrinsics of a camera stream, pixels.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Intrinsics {
    /// Focal length along x, px.
    pub fx: f64,
    /// Focal length along y, px.
    pub fy: f64,
    /// Principal point x, px.
    pub cx: f64,
    /// Principal point y, px.
    pub cy: f64,
    /// Image width, px.
    pub width: u32,
    /// Image height, px.
    pub height: u32,
}

impl Intrinsics {
    /// From a `CameraInfo` (its `k` matrix); `None` when the focal length is not positive.
    pub fn from_camera_info(info: &CameraInfo) -> Option<Self> {
        let k = info.k;
        (k[0] > 0.0 && k[4] > 0.0 && info.width > 0 && info.height > 0).then_some(Self {
            fx: k[0],
            fy: k[4],
            cx: k[2],
            cy: k[5],
            width: info.width,
            height: info.height,
        })
    }

    /// Projects a camera-frame point to pixel coordinates (`None` behind the camera).
    pub fn project(&self, p: &Point3<f64>) -> Option<(f64, f64)> {
        (p.z > 1e-6).then(|| (self.fx * p.x / p.z + self.cx, self.fy * p.y / p.z + self.cy))
    }
}

/// A point cloud deprojected from one depth image, in the depth camera's optical frame.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct DepthCloud {
    /// Points, m, camera frame.
    pub points_m: Vec<[f32; 3]>,
    /// One colour per point when a registered colour image was available (else empty).
    pub colors_rgb: Vec<[u8; 3]>,
}

/// A borrowed raster: `height` rows of `step` bytes.
#[derive(Debug, Clone, Copy)]
pub struct ImageView<'a> {
    /// Width, px.
    pub width: u32,
    /// Height, px.
    pub height: u32,
    /// Bytes per row.
    pub step: u32,
    /// ROS encoding (`rgb8`, `16UC1`, ...).
    pub encoding: &'a str,
    /// Multi-byte pixels are big-endian.
    pub big_endian: bool,
    /// The pixels.
    pub data: &'a [u8],
}

impl<'a> From<&'a Image> for ImageView<'a> {
    fn from(img: &'a Image) -> Self {
        Self {
            width: img.width,
            height: img.height,
            step: img.step,
            encoding: &img.encoding,
            big_endian: img.is_bigendian != 0,
            data: &img.data,
        }
    }
}

/// A colour image registered to a depth camera: the colour camera's pose in the depth frame,
/// its intrinsics and the `rgb8` pixels.
#[derive(Debug, Clone, Copy)]
pub struct ColorSource<'a> {
    /// Colour optical frame pose in the depth optical frame.
    pub color_in_depth: Isometry3<f64>,
    /// Colour intrinsics.
    pub intrinsics: Intrinsics,
    /// The `rgb8` image.
    pub image: ImageView<'a>,
}

/// Why a depth image could not be deprojected.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct DepthFormatError(pub String);

/// Deprojects every `stride`-th pixel (in both directions) of a `16UC1` depth image in mm, with
/// `intrinsics`, skipping zero (invalid) pixels; colours each point from `color` when given.
/// Distortion is ignored (the images are treated as rectified).
pub fn deproject_depth(
    depth: &ImageView<'_>,
    intrinsics: &Intrinsics,
    stride: usize,
    color: Option<ColorSource<'_>>,
) -> Result<DepthCloud, DepthFormatError> {
    let mut cloud = DepthCloud::default();
    let colored = deproject_into(depth, intrinsics, stride, color, |p, rgb| {
        cloud.points_m.push(p);
        if let Some(rgb) = rgb {
            cloud.colors_rgb.push(rgb);
        }
    })?;
    debug_assert!(!colored || cloud.colors_rgb.len() == cloud.points_m.len());
    Ok(cloud)
}

/// The deprojection of [`deproject_depth`], handing each point (and its colour, when `color`
/// is usable) to `point`; returns whether the points are coloured. With a colour image, points
/// that project outside it are left out.
pub(crate) fn deproject_into(
    depth: &ImageView<'_>,
    intrinsics: &Intrinsics,
    stride: usize,
    color: Option<ColorSource<'_>>,
    mut point: impl FnMut([f32; 3], Option<[u8; 3]>),
) -> Result<bool, DepthFormatError> {
    if depth.encoding != "16UC1" && depth.encoding != "mono16" {
        return Err(DepthFormatError(format!(
            "depth encoding `{}` is not 16UC1",
            depth.encoding
        )));
    }
    let (w, h, step) = (
        depth.width as usize,
        depth.height as usize,
        depth.step as usize,
    );
    if step < 2 * w || depth.data.len() < step * h {
        return Err(DepthFormatError(format!(
            "{}x{} 16UC1 image with step {} needs {} bytes, has {}",
            w,
            h,
            step,
            step * h,
            depth.data.len()
        )));
    }
    let color = color.filter(|c| {
        c.image.encoding == "rgb8"
            && c.image.step as usize >= 3 * c.image.width as usize
            && c.image.data.len() >= c.image.step as usize * c.image.height as usize
    });
    let stride = stride.max(1);
    let big_endian = depth.big_endian;
    // Per column and per row: the ray's x and y at unit depth.
    let xs: Vec<f64> = (0..w)
        .step_by(stride)
        .map(|u| (u as f64 - intrinsics.cx) / intrinsics.fx)
        .collect();
    // Depth frame to colour frame as a matrix, and the colour intrinsics.
    let to_color = color.as_ref().map(|c| {
        let iso = c.color_in_depth.inverse();
        (
            iso.rotation.to_rotation_matrix().into_inner(),
            iso.translation.vector,
        )
    });
    for v in (0..h).step_by(stride) {
        let row = &depth.data[v * step..v * step + 2 * w];
        let y1 = (v as f64 - intrinsics.cy) / intrinsics.fy;
        for (&x1, u) in xs.iter().zip((0..w).step_by(stride)) {
            let bytes = [row[2 * u], row[2 * u + 1]];
            let depth_mm = if big_endian {
                u16::from_be_bytes(bytes)
            } else {
                u16::from_le_bytes(bytes)
            };
            if depth_mm == 0 {
                continue;
            }
            let z = f64::from(depth_mm) * 1e-3;
            let (x, y) = (x1 * z, y1 * z);
            let p = [x as f32, y as f32, z as f32];
            match (&color, &to_color) {
                (Some(c), Some((r, t))) => {
                    let cz = r[(2, 0)] * x + r[(2, 1)] * y + r[(2, 2)] * z + t.z;
                    if cz <= 1e-6 {
                        continue;
                    }
                    let cx = r[(0, 0)] * x + r[(0, 1)] * y + r[(0, 2)] * z + t.x;
                    let cy = r[(1, 0)] * x + r[(1, 1)] * y + r[(1, 2)] * z + t.y;
                    let ci = &c.intrinsics;
                    // The nearest pixel: floor(p + 0.5), inside the image.
                    let pu = ci.fx * cx / cz + ci.cx + 0.5;
                    let pv = ci.fy * cy / cz + ci.cy + 0.5;
                    if !(pu >= 0.0 && pv >= 0.0) {
                        continue;
                    }
                    let (cu, cv) = (pu as u64, pv as u64);
                    if cu >= u64::from(c.image.width) || cv >= u64::from(c.image.height) {
                        continue;
                    }
                    let at = cv as usize * c.image.step as usize + 3 * cu as usize;
                    let px = &c.image.data[at..at + 3];
                    point(p, Some([px[0], px[1], px[2]]));
                }
                _ => point(p, None),
            }
        }
    }
    Ok(color.is_some())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn deprojection_inverts_projection() {
        let intr = Intrinsics {
            fx: 400.0,
            fy: 410.0,
            cx: 31.5,
            cy: 23.5,
            width: 64,
            height: 48,
        };
        let mut data = vec![0u8; 64 * 48 * 2];
        // pixel (40, 10) at 750 mm
        let at = (10 * 64 + 40) * 2;
        data[at..at + 2].copy_from_slice(&750u16.to_le_bytes());
        let img = Image {
            width: 64,
            height: 48,
            step: 128,
            encoding: "16UC1".into(),
            data,
            ..Image::default()
        };
        let cloud = deproject_depth(&ImageView::from(&img), &intr, 1, None).expect("deproject");
        assert_eq!(cloud.points_m.len(), 1);
        let p = cloud.points_m[0];
        let (u, v) = intr
            .project(&Point3::new(p[0] as f64, p[1] as f64, p[2] as f64))
            .expect("in front");
        assert!(
            (u - 40.0).abs() < 1e-3 && (v - 10.0).abs() < 1e-3,
            "{u} {v}"
        );
        assert!((p[2] - 0.75).abs() < 1e-6);
    }

    #[test]
    fn transform_tree_interpolates_and_chains() {
        let mut tree = TransformTree::new(16);
        tree.push_dynamic("world", "ee", 0, Isometry3::translation(0.0, 0.0, 0.0));
        tree.push_dynamic("world", "ee", 100, Isometry3::translation(1.0, 0.0, 0.0));
        tree.set_static("ee", "cam", Isometry3::translation(0.0, 2.0, 0.0));
        let p = tree.in_world("cam", 25).expect("chain");
        assert!((p.translation.vector - Vector3::new(0.25, 2.0, 0.0)).norm() < 1e-12);
        assert_eq!(tree.chain("cam").expect("chain"), vec!["ee", "cam"]);
        assert!(tree.in_world("unknown", 0).is_none());
    }
}
