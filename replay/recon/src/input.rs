//! The model's inputs, prepared from a replay bundle: the robot history, the fused Kinect cloud
//! and the clouds sampled from a mesh. The dataset export and the reconstruction plugin both
//! build their inputs with these functions, so training and inference cannot drift apart.
//!
//! Frames: everything is in the world frame (metres, `z` up) of `calibration.json`.

use crate::mesh::{Aabb, Mesh};
use crate::{ReconError, Result};
use flexrec_replay::plugin::{Bundle, Frame, Input, PluginInputs};
use flexrec_schemas::lab::CameraId;
use flexrec_schemas::sensor_msgs::Image;
use flexrec_schemas::topics;
use nalgebra::{Isometry3, Point3, Quaternion, Translation3, UnitQuaternion, Vector3};
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::collections::HashMap;

/// History length: the current frame and the four before it (the paper's N = 5; the model's).
pub const HISTORY: usize = crate::model::HISTORY;
/// Features per robot history step: force (3, N), torque (3, N·m), end-effector position (3,
/// m), orientation quaternion `xyzw` (4), contact flag (1: 1 in contact), contact point (3, m;
/// zeros out of contact), all in the world frame.
pub const ROBOT_FEATURES: usize = 17;
/// Points of an exported Kinect cloud and of a dense synthetic cloud.
pub const DENSE_POINTS: usize = 5000;
/// Points of a sparse synthetic cloud.
pub const SPARSE_POINTS: usize = 100;

/// One depth camera of `calibration.json`, ready to deproject its images into the world.
#[derive(Debug, Clone)]
pub struct DepthCamera {
    /// The camera.
    pub camera: CameraId,
    /// Its depth topic.
    pub topic: String,
    /// Image width, px.
    pub width: u32,
    /// Image height, px.
    pub height: u32,
    /// The depth optical frame in the world.
    pub world_from_depth: Isometry3<f64>,
    /// Per pixel, the undistorted ray `(x/z, y/z)` (plumb-bob model of the calibration).
    rays: Vec<[f32; 2]>,
}

/// What the recording's `calibration.json` says the inputs need.
#[derive(Debug, Clone)]
pub struct Calibration {
    /// The Kinects' depth cameras (static, in the world).
    pub kinect_depth: Vec<DepthCamera>,
    /// The object's name, if the calibration names it.
    pub object: Option<String>,
    /// Where the template (object frame) rests in the world.
    pub object_rest_pose: Isometry3<f64>,
    /// The calibration as recorded (for the dataset's manifest).
    pub raw: serde_json::Value,
}

fn calib_err(field: &str, reason: impl Into<String>) -> ReconError {
    ReconError::Input {
        what: format!("calibration.json {field}"),
        reason: reason.into(),
    }
}

fn pose_of(v: &serde_json::Value, field: &str) -> Result<Isometry3<f64>> {
    let arr = |key: &str, n: usize| -> Result<Vec<f64>> {
        let a = v
            .get(key)
            .and_then(|a| a.as_array())
            .ok_or_else(|| calib_err(field, format!("has no `{key}` array")))?;
        let out: Vec<f64> = a.iter().filter_map(|x| x.as_f64()).collect();
        if out.len() != n || out.iter().any(|x| !x.is_finite()) {
            return Err(calib_err(
                field,
                format!("`{key}` needs {n} finite numbers"),
            ));
        }
        Ok(out)
    };
    let t = arr("translation", 3)?;
    let q = arr("rotation_xyzw", 4)?;
    let rot = UnitQuaternion::from_quaternion(Quaternion::new(q[3], q[0], q[1], q[2]));
    Ok(Isometry3::from_parts(
        Translation3::new(t[0], t[1], t[2]),
        rot,
    ))
}

/// Undistorts the normalised image point `(xd, yd)` (plumb-bob `k1 k2 p1 p2 k3`) by fixed-point
/// iteration.
fn undistort(xd: f64, yd: f64, d: &[f64]) -> (f64, f64) {
    let c = |i: usize| d.get(i).copied().unwrap_or(0.0);
    let (k1, k2, p1, p2, k3) = (c(0), c(1), c(2), c(3), c(4));
    let (mut x, mut y) = (xd, yd);
    for _ in 0..8 {
        let r2 = x * x + y * y;
        let radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3));
        let dx = 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x);
        let dy = p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y;
        x = (xd - dx) / radial;
        y = (yd - dy) / radial;
    }
    (x, y)
}

impl Calibration {
    /// Parses a recording's `calibration.json`.
    pub fn parse(json: &[u8]) -> Result<Self> {
        let raw: serde_json::Value =
            serde_json::from_slice(json).map_err(|e| calib_err("", e.to_string()))?;
        let cameras = raw
            .get("cameras")
            .and_then(|c| c.as_object())
            .ok_or_else(|| calib_err("cameras", "missing"))?;
        let mut kinect_depth = Vec::new();
        for id in [CameraId::Kinect0, CameraId::Kinect1] {
            let Some(cam) = cameras.get(id.as_str()) else {
                continue;
            };
            let field = format!("cameras.{id}.depth");
            let depth = cam
                .get("depth")
                .ok_or_else(|| calib_err(&field, "missing"))?;
            let num = |key: &str| depth.get(key).and_then(|v| v.as_u64());
            let (Some(width), Some(height)) = (num("width"), num("height")) else {
                return Err(calib_err(&field, "needs width and height"));
            };
            let k: Vec<f64> = depth
                .get("k")
                .and_then(|k| k.as_array())
                .map(|a| a.iter().filter_map(|x| x.as_f64()).collect())
                .unwrap_or_default();
            if k.len() != 9 || k[0] <= 0.0 || k[4] <= 0.0 {
                return Err(calib_err(
                    &field,
                    "needs a 3x3 `k` with positive focal lengths",
                ));
            }
            let d: Vec<f64> = depth
                .get("d")
                .and_then(|d| d.as_array())
                .map(|a| a.iter().filter_map(|x| x.as_f64()).collect())
                .unwrap_or_default();
            let world_from_depth = pose_of(
                depth
                    .get("pose")
                    .ok_or_else(|| calib_err(&field, "has no pose"))?,
                &format!("{field}.pose"),
            )?;
            let (w, h) = (width as u32, height as u32);
            if !(1..=8192).contains(&w) || !(1..=8192).contains(&h) {
                return Err(calib_err(&field, format!("{w}x{h} is not an image size")));
            }
            let mut rays = Vec::with_capacity((w * h) as usize);
            for v in 0..h {
                for u in 0..w {
                    let xd = (f64::from(u) - k[2]) / k[0];
                    let yd = (f64::from(v) - k[5]) / k[4];
                    let (x, y) = undistort(xd, yd, &d);
                    rays.push([x as f32, y as f32]);
                }
            }
            kinect_depth.push(DepthCamera {
                camera: id,
                topic: topics::camera(id)
                    .depth
                    .map(|t| t.name().to_string())
                    .unwrap_or_default(),
                width: w,
                height: h,
                world_from_depth,
                rays,
            });
        }
        let object = raw
            .pointer("/object/name")
            .and_then(|n| n.as_str())
            .map(str::to_string);
        let object_rest_pose = match raw.pointer("/object/rest_pose") {
            Some(p) => pose_of(p, "object.rest_pose")?,
            None => Isometry3::identity(),
        };
        Ok(Self {
            kinect_depth,
            object,
            object_rest_pose,
            raw,
        })
    }
}

impl DepthCamera {
    /// Deprojects the `16UC1` depth `image` into the world, keeping the points inside `crop`.
    pub fn deproject_into(
        &self,
        image: &Image,
        crop: &Aabb,
        out: &mut Vec<Point3<f64>>,
    ) -> Result<()> {
        let bad = |reason: String| ReconError::Input {
            what: self.topic.clone(),
            reason,
        };
        if image.encoding != "16UC1" && image.encoding != "mono16" {
            return Err(bad(format!(
                "depth encoding `{}` is not 16UC1",
                image.encoding
            )));
        }
        if image.width != self.width || image.height != self.height {
            return Err(bad(format!(
                "{}x{} image, the calibration says {}x{}",
                image.width, image.height, self.width, self.height
            )));
        }
        let step = image.step as usize;
        let (w, h) = (self.width as usize, self.height as usize);
        if step < 2 * w || image.data.len() < step * h {
            return Err(bad(format!(
                "{w}x{h} image with step {step} needs {} bytes, has {}",
                step * h,
                image.data.len()
            )));
        }
        let rot = self.world_from_depth.rotation.to_rotation_matrix();
        let m = rot.matrix();
        let t = self.world_from_depth.translation.vector;
        for v in 0..h {
            let row = &image.data[v * step..v * step + 2 * w];
            for u in 0..w {
                let mm = u16::from_le_bytes([row[2 * u], row[2 * u + 1]]);
                if mm == 0 {
                    continue;
                }
                let z = f64::from(mm) * 1e-3;
                let [rx, ry] = self.rays[v * w + u];
                let pc = Vector3::new(f64::from(rx) * z, f64::from(ry) * z, z);
                let p = Point3::from(m * pc + t);
                if crop.contains(&p) {
                    out.push(p);
                }
            }
        }
        Ok(())
    }
}

/// A depth sensor's measurement model: the noise along the optical axis and the returns it
/// drops (the simulator's Azure Kinect, `flexrec_sim::camera::kinect_depth_sensor`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DepthNoise {
    /// Noise standard deviation at zero range, m.
    pub sigma_0_m: f64,
    /// Its growth with the square of the range, m per m².
    pub sigma_z2_per_m: f64,
    /// A surface seen at a smaller cosine of incidence returns nothing.
    pub min_incidence_cos: f64,
    /// A pixel whose 4-neighbour's depth differs by more than this fraction returns nothing
    /// (the flying-pixel filter at depth edges).
    pub edge_jump_fraction: f64,
}

impl Default for DepthNoise {
    fn default() -> Self {
        let d = flexrec_recorder::sim::camera::kinect_depth_sensor();
        Self {
            sigma_0_m: d.noise_sigma_0_m,
            sigma_z2_per_m: d.noise_sigma_z2_per_m,
            min_incidence_cos: d.min_incidence_cos,
            edge_jump_fraction: d.edge_jump_fraction,
        }
    }
}

/// What depth cameras see of a mesh alone (no table, no room): per camera, the depth along the
/// optical axis of every pixel whose ray meets the mesh at a valid incidence, ray-cast once;
/// [`MeshDepthView::cloud`] then draws noisy images of it and fuses them as
/// [`kinect_cloud`] fuses recorded ones. The cloud decoder calibrates on the undeformed
/// template seen this way.
#[derive(Debug, Clone)]
pub struct MeshDepthView {
    cameras: Vec<DepthCamera>,
    /// Per camera, the true depth of each pixel, m (0: no return).
    depth_m: Vec<Vec<f32>>,
    noise: DepthNoise,
}

impl MeshDepthView {
    /// Ray-casts `mesh` from `cameras`.
    pub fn new(mesh: &Mesh, cameras: &[DepthCamera], noise: DepthNoise) -> Result<Self> {
        use parry3d_f64::math::Vector;
        use parry3d_f64::query::{Ray, RayCast};
        let shape = parry3d_f64::shape::TriMesh::new(
            mesh.vertices()
                .iter()
                .map(|p| Vector::new(p.x, p.y, p.z))
                .collect(),
            mesh.triangles().to_vec(),
        )
        .map_err(|e| ReconError::Mesh {
            what: mesh.name().to_string(),
            reason: format!("cannot be ray-cast: {e}"),
        })?;
        let mut depth_m = Vec::with_capacity(cameras.len());
        for cam in cameras {
            let (w, h) = (cam.width as usize, cam.height as usize);
            let rot = cam.world_from_depth.rotation;
            let t = cam.world_from_depth.translation.vector;
            let origin = Vector::new(t.x, t.y, t.z);
            let mut z = vec![0f32; w * h];
            for (i, zi) in z.iter_mut().enumerate() {
                let [rx, ry] = cam.rays[i];
                // A ray of unit depth along the optical axis: its time of impact is the depth.
                let d = rot * Vector3::new(f64::from(rx), f64::from(ry), 1.0);
                let ray = Ray::new(origin, Vector::new(d.x, d.y, d.z));
                let Some(hit) = shape.cast_local_ray_and_get_normal(&ray, 100.0, false) else {
                    continue;
                };
                let n = Vector3::new(hit.normal.x, hit.normal.y, hit.normal.z);
                if n.dot(&d).abs() / d.norm() < noise.min_incidence_cos {
                    continue;
                }
                *zi = hit.time_of_impact as f32;
            }
            // The flying-pixel filter: a depth edge (the mesh's silhouette against the room
            // behind it, which lies far beyond) returns nothing.
            let jump = noise.edge_jump_fraction as f32;
            let mut kept = z.clone();
            for y in 0..h {
                for x in 0..w {
                    let i = y * w + x;
                    let zi = z[i];
                    if zi == 0.0 {
                        continue;
                    }
                    let edge = |n: usize| z[n] == 0.0 || (z[n] - zi).abs() > jump * z[n];
                    if (x > 0 && edge(i - 1))
                        || (x + 1 < w && edge(i + 1))
                        || (y > 0 && edge(i - w))
                        || (y + 1 < h && edge(i + w))
                    {
                        kept[i] = 0.0;
                    }
                }
            }
            depth_m.push(kept);
        }
        Ok(Self {
            cameras: cameras.to_vec(),
            depth_m,
            noise,
        })
    }

    /// Pixels that return a depth, all cameras.
    pub fn returns(&self) -> usize {
        self.depth_m
            .iter()
            .map(|d| d.iter().filter(|&&z| z > 0.0).count())
            .sum()
    }

    /// One noisy measurement of the mesh (range noise, millimetre quantisation, as a `16UC1`
    /// image), deprojected, fused, cropped to `workspace` and resampled as a recorded frame's.
    pub fn cloud(&self, workspace: &Aabb, opts: &CloudOptions, seed: u64) -> Result<KinectCloud> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut normal = || {
            // Box-Muller.
            let u1: f64 = rng.random_range(f64::EPSILON..1.0);
            let u2: f64 = rng.random_range(0.0..1.0);
            (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
        };
        let mut points = Vec::new();
        for (cam, depth) in self.cameras.iter().zip(&self.depth_m) {
            let mut data = vec![0u8; 2 * depth.len()];
            for (o, &z) in data.chunks_exact_mut(2).zip(depth) {
                if z <= 0.0 {
                    continue;
                }
                let z = f64::from(z);
                let sigma = self.noise.sigma_0_m + self.noise.sigma_z2_per_m * z * z;
                let mm = ((z + sigma * normal()) * 1000.0 + 0.5).clamp(1.0, 65535.0) as u16;
                o.copy_from_slice(&mm.to_le_bytes());
            }
            let image = Image {
                header: Default::default(),
                height: cam.height,
                width: cam.width,
                encoding: "16UC1".into(),
                is_bigendian: 0,
                step: cam.width * 2,
                data,
            };
            cam.deproject_into(&image, workspace, &mut points)?;
        }
        Ok(fused_cloud(&points, workspace, opts, seed))
    }
}

/// Robot samples a stream may buffer while its frames wait (over two minutes at 120 Hz).
pub const MAX_BUFFERED: usize = 16_384;

/// The replay inputs the model needs: the robot streams interpolated (poses lerp + slerp,
/// wrenches lerp) and the contact nearest at every `reference` message, and the Kinects' depth
/// images nearest in time.
pub fn plugin_inputs(reference: &str, calibration: &Calibration, history: usize) -> PluginInputs {
    let mut inputs = PluginInputs::new(reference)
        .history(history.saturating_sub(1))
        // A recording made as fast as the devices run has the robot's whole stream long before
        // the cameras' (file order is arrival order): keep every robot sample until its frame
        // comes, rather than drop the oldest.
        .max_buffered(MAX_BUFFERED)
        .input(Input::new(topics::robot::EE_POSE.name()).interpolate())
        .input(Input::new(topics::robot::WRENCH.name()).interpolate())
        .input(Input::new(topics::robot::CONTACT.name()));
    for cam in &calibration.kinect_depth {
        // Depth images are 0.7 MB each: at most 20 s of them wait.
        inputs = inputs.input(Input::new(cam.topic.clone()).max_buffered(600));
    }
    inputs
}

/// The robot features of one frame (see [`ROBOT_FEATURES`]); `None` without pose and wrench.
pub fn robot_step(frame: &Frame) -> Option<[f32; ROBOT_FEATURES]> {
    let pose = frame.get(topics::robot::EE_POSE.name())?.pose()?;
    let wrench = frame.get(topics::robot::WRENCH.name())?;
    let (force, torque) = match &*wrench.value {
        flexrec_replay::plugin::SampleValue::Wrench { force_n, torque_nm } => {
            (*force_n, *torque_nm)
        }
        _ => return None,
    };
    let contact = frame
        .get(topics::robot::CONTACT.name())
        .and_then(|s| s.contact());
    let in_contact = contact.is_some_and(|c| c.in_contact);
    let point = contact
        .filter(|c| c.in_contact)
        .map(|c| [c.point.x, c.point.y, c.point.z])
        .unwrap_or([0.0; 3]);
    let q = pose.rotation.coords;
    let t = pose.translation.vector;
    let mut f = [0f32; ROBOT_FEATURES];
    let values = [
        force.x,
        force.y,
        force.z,
        torque.x,
        torque.y,
        torque.z,
        t.x,
        t.y,
        t.z,
        q.x,
        q.y,
        q.z,
        q.w,
        if in_contact { 1.0 } else { 0.0 },
        point[0],
        point[1],
        point[2],
    ];
    for (dst, src) in f.iter_mut().zip(values) {
        *dst = src as f32;
    }
    Some(f)
}

/// Whether the robot is in contact at the frame.
pub fn in_contact(frame: &Frame) -> bool {
    frame
        .get(topics::robot::CONTACT.name())
        .and_then(|s| s.contact())
        .is_some_and(|c| c.in_contact)
}

/// The contact point at the frame, when in contact.
pub fn contact_point(frame: &Frame) -> Option<Point3<f64>> {
    frame
        .get(topics::robot::CONTACT.name())
        .and_then(|s| s.contact())
        .filter(|c| c.in_contact)
        .map(|c| Point3::new(c.point.x, c.point.y, c.point.z))
}

/// The `n` frames of a bundle's history, oldest first, ending with the current frame, padded at
/// the front by repeating the oldest one (the first frames of a file).
pub fn history_frames<'a>(bundle: &'a Bundle<'_>, n: usize) -> Vec<&'a Frame> {
    let n = n.max(1);
    let mut frames: Vec<&Frame> = bundle.history.iter().map(|f| &**f).collect();
    frames.push(bundle.frame);
    while frames.len() < n {
        frames.insert(0, frames[0]);
    }
    let skip = frames.len() - n;
    frames.split_off(skip)
}

/// How a cloud is brought to a fixed number of points.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Sampling {
    /// One point per occupied voxel (the voxel edge chosen so that at least the wanted count
    /// is occupied), the surplus dropped at random: even density, O(n log n).
    #[default]
    Voxel,
    /// Farthest-point sampling: each next point the farthest from those chosen, O(n k).
    Farthest,
}

impl std::str::FromStr for Sampling {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        match s {
            "voxel" => Ok(Self::Voxel),
            "farthest" | "fps" => Ok(Self::Farthest),
            other => Err(format!("unknown sampling `{other}` (voxel, farthest)")),
        }
    }
}

/// How Kinect clouds are built.
#[derive(Debug, Clone, PartialEq)]
pub struct CloudOptions {
    points: usize,
    sampling: Sampling,
    margin_m: f64,
    table_clearance_m: f64,
    max_skew_ns: u64,
}

impl Default for CloudOptions {
    fn default() -> Self {
        Self {
            points: DENSE_POINTS,
            sampling: Sampling::Voxel,
            margin_m: 0.04,
            table_clearance_m: 0.004,
            max_skew_ns: 20_000_000,
        }
    }
}

impl CloudOptions {
    /// The defaults below.
    pub fn new() -> Self {
        Self::default()
    }
    /// Points of each cloud. Default: 5000.
    pub fn points(mut self, n: usize) -> Self {
        self.points = n.max(1);
        self
    }
    /// How clouds are brought to that count. Default: [`Sampling::Voxel`].
    pub fn sampling(mut self, s: Sampling) -> Self {
        self.sampling = s;
        self
    }
    /// How far the workspace box reaches beyond the template's bounding box, m. Default: 0.04.
    pub fn margin_m(mut self, m: f64) -> Self {
        self.margin_m = m.max(0.0);
        self
    }
    /// Points this close to the table (`z = 0`) or below are the table's, m. Default: 0.004.
    pub fn table_clearance_m(mut self, m: f64) -> Self {
        self.table_clearance_m = m;
        self
    }
    /// A depth image more than this far in time from the frame is not used, ns. Default: 20 ms.
    pub fn max_skew_ns(mut self, ns: u64) -> Self {
        self.max_skew_ns = ns;
        self
    }
    /// The point count.
    pub fn point_count(&self) -> usize {
        self.points
    }
    /// The sampling.
    pub fn sampling_kind(&self) -> Sampling {
        self.sampling
    }
    /// The largest time between a depth image and the frame, ns.
    pub fn max_skew(&self) -> u64 {
        self.max_skew_ns
    }

    /// The workspace box: the template's bounding box (world frame) grown by the margin, above
    /// the table.
    pub fn workspace(&self, template_world: &Mesh) -> Aabb {
        let b = template_world.bounding_box();
        let m = Vector3::repeat(self.margin_m);
        let mut min = b.min - m;
        min.z = min.z.max(self.table_clearance_m);
        Aabb {
            min,
            max: b.max + m,
        }
    }
}

/// A Kinect cloud of one frame.
#[derive(Debug, Clone, PartialEq)]
pub struct KinectCloud {
    /// Exactly [`CloudOptions::points`] points, world frame, m (padded by repeats when fewer
    /// were measured; all at the workspace centre when none was).
    pub points: Vec<[f32; 3]>,
    /// Points measured inside the workspace before resampling.
    pub measured: usize,
}

/// Both Kinects' depth at the frame, deprojected into the world, fused, cropped to `workspace`
/// and resampled to a fixed count (`seed` makes the random choices reproducible).
pub fn kinect_cloud(
    frame: &Frame,
    calibration: &Calibration,
    workspace: &Aabb,
    opts: &CloudOptions,
    seed: u64,
) -> Result<KinectCloud> {
    let t = frame.log_time_ns();
    let mut points = Vec::new();
    for cam in &calibration.kinect_depth {
        let Some(sample) = frame.get(&cam.topic) else {
            continue;
        };
        if sample.log_time_ns.abs_diff(t) > opts.max_skew_ns {
            continue;
        }
        if let Some(image) = sample.image() {
            cam.deproject_into(image, workspace, &mut points)?;
        }
    }
    Ok(fused_cloud(&points, workspace, opts, seed))
}

/// The fused points of a frame (both Kinects' depth deprojected into the world and cropped to
/// `workspace`, as [`DepthCamera::deproject_into`] makes them) brought to the cloud's fixed
/// count: what [`kinect_cloud`] makes of a replayed frame, and `flexrec dataset sim` of the
/// depth it renders.
pub fn fused_cloud(
    points: &[Point3<f64>],
    workspace: &Aabb,
    opts: &CloudOptions,
    seed: u64,
) -> KinectCloud {
    let measured = points.len();
    let chosen = if points.is_empty() {
        vec![workspace.center(); opts.points]
    } else {
        resample(points, opts.points, opts.sampling, seed)
    };
    KinectCloud {
        points: chosen
            .iter()
            .map(|p| [p.x as f32, p.y as f32, p.z as f32])
            .collect(),
        measured,
    }
}

/// `points` brought to exactly `n`: sampled down (see [`Sampling`]) or, when fewer, all of them
/// and then random repeats.
pub fn resample(
    points: &[Point3<f64>],
    n: usize,
    sampling: Sampling,
    seed: u64,
) -> Vec<Point3<f64>> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    if points.len() <= n {
        let mut out = points.to_vec();
        while out.len() < n && !points.is_empty() {
            out.push(points[rng.random_range(0..points.len())]);
        }
        return out;
    }
    match sampling {
        Sampling::Farthest => farthest_points(points, n, &mut rng),
        Sampling::Voxel => voxel_points(points, n, &mut rng),
    }
}

fn farthest_points(points: &[Point3<f64>], n: usize, rng: &mut ChaCha8Rng) -> Vec<Point3<f64>> {
    let mut dist = vec![f64::INFINITY; points.len()];
    let mut out = Vec::with_capacity(n);
    let mut next = rng.random_range(0..points.len());
    for _ in 0..n {
        let p = points[next];
        out.push(p);
        let mut best = (0usize, -1.0f64);
        for (i, q) in points.iter().enumerate() {
            let d = (q - p).norm_squared();
            if d < dist[i] {
                dist[i] = d;
            }
            if dist[i] > best.1 {
                best = (i, dist[i]);
            }
        }
        next = best.0;
    }
    out
}

/// A voxel's integer coordinates.
type VoxelKey = (i32, i32, i32);

/// Occupied voxels of edge `edge`, each as the centroid of its points.
fn voxelize(points: &[Point3<f64>], edge: f64) -> Vec<Point3<f64>> {
    let mut cells: HashMap<VoxelKey, (Vector3<f64>, usize)> = HashMap::new();
    let key = |p: &Point3<f64>| {
        (
            (p.x / edge).floor() as i32,
            (p.y / edge).floor() as i32,
            (p.z / edge).floor() as i32,
        )
    };
    for p in points {
        let e = cells.entry(key(p)).or_insert((Vector3::zeros(), 0));
        e.0 += p.coords;
        e.1 += 1;
    }
    // The representative of a cell: its centroid (a measured surface point is what a
    // network trained on point sets expects; the centroid of a small cell lies on it to
    // within the noise).
    let mut out: Vec<(VoxelKey, Point3<f64>)> = cells
        .into_iter()
        .map(|(k, (sum, count))| (k, Point3::from(sum / count as f64)))
        .collect();
    // Deterministic order whatever the hash map did.
    out.sort_by_key(|(k, _)| *k);
    out.into_iter().map(|(_, p)| p).collect()
}

fn voxel_points(points: &[Point3<f64>], n: usize, rng: &mut ChaCha8Rng) -> Vec<Point3<f64>> {
    let b = Aabb::from_points(points.iter()).unwrap_or(Aabb {
        min: Point3::origin(),
        max: Point3::origin(),
    });
    let diag = b.extent().norm().max(1e-6);
    // Largest edge with at least n occupied voxels, by bisection on a log scale.
    let (mut lo, mut hi) = (diag * 1e-5, diag);
    for _ in 0..14 {
        let mid = (lo * hi).sqrt();
        if voxelize(points, mid).len() >= n {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    let mut cells = voxelize(points, lo);
    if cells.len() < n {
        // Only when many points coincide: fall back to the points themselves.
        cells = points.to_vec();
    }
    cells.shuffle(rng);
    cells.truncate(n);
    cells
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn resampling_gives_the_count_and_is_reproducible() {
        let pts: Vec<Point3<f64>> = (0..20_000)
            .map(|i| {
                let a = i as f64 * 0.001;
                Point3::new(a.cos() * 0.1, a.sin() * 0.1, (i % 97) as f64 * 0.001)
            })
            .collect();
        for s in [Sampling::Voxel, Sampling::Farthest] {
            let a = resample(&pts, 500, s, 7);
            assert_eq!(a.len(), 500);
            assert_eq!(a, resample(&pts, 500, s, 7), "{s:?}");
        }
        let few = resample(&pts[..10], 64, Sampling::Voxel, 1);
        assert_eq!(few.len(), 64);
        assert!(few.iter().all(|p| pts[..10].contains(p)));
    }

    /// A calibration with one depth camera at `eye` looking along `+x` (optical `z`), image
    /// `x` along world `-y` and image `y` along world `-z`.
    fn one_camera(eye: [f64; 3]) -> Calibration {
        // The rotation taking optical axes (x right, y down, z forward) to world (-y, -z, +x).
        let q = UnitQuaternion::from_matrix(&nalgebra::Matrix3::new(
            0.0, 0.0, 1.0, -1.0, 0.0, 0.0, 0.0, -1.0, 0.0,
        ));
        let json = serde_json::json!({"cameras": {"kinect_0": {"depth": {
            "width": 640, "height": 480, "k": [480.0, 0.0, 319.5, 0.0, 480.0, 239.5, 0.0, 0.0, 1.0],
            "d": [0.0, 0.0, 0.0, 0.0, 0.0],
            "pose": {"translation": eye, "rotation_xyzw": [q.i, q.j, q.k, q.w]}}}}});
        Calibration::parse(&serde_json::to_vec(&json).expect("json")).expect("calibration")
    }

    #[test]
    fn a_mesh_seen_by_a_depth_camera_gives_points_on_its_near_faces_within_the_noise() {
        let cube = Mesh::cuboid([-0.05, -0.05, 0.0], [0.05, 0.05, 0.1], "cube").expect("cube");
        let cal = one_camera([-0.8, 0.0, 0.05]);
        let view =
            MeshDepthView::new(&cube, &cal.kinect_depth, DepthNoise::default()).expect("ray-cast");
        // The near face spans about 64 x 64 pixels.
        assert!(view.returns() > 2500, "{} returns", view.returns());
        let opts = CloudOptions::default().points(1000);
        let ws = opts.workspace(&cube);
        let a = view.cloud(&ws, &opts, 1).expect("a cloud");
        assert_eq!(a.points.len(), 1000);
        assert!(a.measured > 1000, "{} measured", a.measured);
        // Only the face towards the camera (x = -0.05) is seen, within the range noise (about
        // 1 mm at 0.75 m), with no point at the silhouette's flying pixels.
        let worst = a
            .points
            .iter()
            .map(|p| (f64::from(p[0]) + 0.05).abs())
            .fold(0.0, f64::max);
        assert!(worst < 0.006, "a point {worst} m off the near face");
        let mean = a.points.iter().map(|p| f64::from(p[0]) + 0.05).sum::<f64>() / 1000.0;
        assert!(mean.abs() < 5e-4, "mean offset {mean} m");
        // Another draw is another noise realisation; the same seed the same cloud.
        assert_eq!(a, view.cloud(&ws, &opts, 1).expect("a cloud"));
        assert_ne!(a, view.cloud(&ws, &opts, 2).expect("a cloud"));
    }

    #[test]
    fn undistortion_inverts_the_plumb_bob_model() {
        let d = [0.051, -0.032, 0.0003, 0.0002, 0.004];
        for (x, y) in [(0.0, 0.0), (0.3, -0.2), (-0.5, 0.45)] {
            let r2: f64 = x * x + y * y;
            let radial = 1.0 + r2 * (d[0] + r2 * (d[1] + r2 * d[4]));
            let xd = x * radial + 2.0 * d[2] * x * y + d[3] * (r2 + 2.0 * x * x);
            let yd = y * radial + d[2] * (r2 + 2.0 * y * y) + 2.0 * d[3] * x * y;
            let (ux, uy) = undistort(xd, yd, &d);
            assert!((ux - x).abs() < 1e-9 && (uy - y).abs() < 1e-9, "{x},{y}");
        }
    }
}
