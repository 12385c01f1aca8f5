//! `flexrec dataset sim`: a training set of the robot and dense-point inputs straight from the
//! simulator, with many distinct contact places per object and no recording at all.
//!
//! `flexrec dataset make` records, aligns and exports whole rendered sessions (29.8 GB of
//! recordings for 18 objects and about 60 contact places). A model that reads only the robot
//! streams needs none of the images: this path builds the same frames from the simulated world
//! directly. Per object, each *place* is one simulated poking sequence
//! ([`World`] with its own seed: a random horizontal poke direction, a contact at 30-70 % of the
//! height and within 15 % of the width of the centre, 2-4 presses to 2-10 N), sampled at the
//! capture system's frame instants (30 Hz, mid-exposure). Each frame's robot history holds the
//! robot samples (120 Hz, with the recorded noise and bias) interpolated at the last
//! [`HISTORY`] frame instants as the replay does (positions and wrenches linearly, orientations
//! by slerp, the contact from the nearest sample); the label is the simulated mesh at the frame
//! instant. Only in-contact frames are kept, every `frame_stride`-th of each place.
//!
//! The layout is the export's ([`crate::export`]): `manifest.json`, `templates/<object>.obj` and
//! per object `sources/<k>-<object>/*.npy`, without the sparse synthetic clouds; the dense
//! synthetic clouds (`synthetic_dense`, sampled from the simulated surface as the export samples
//! the capture system's mesh) only with [`SimSetOptions::dense_points`], the Kinect clouds
//! (`kinect_points`, `kinect_measured`: only the two Kinects' depth rendered at each frame and
//! fused as the export fuses a recording's, [`crate::simkinect`]) only with
//! [`SimSetOptions::kinect_points`] (the manifest's `arrays` lists what is there). Every row's
//! history is the row itself: the robot steps are stored per row, and a cloud history holds the
//! frame's own cloud at every step (the local decoders read the current frame's only). The template baseline is computed for the validation and test frames (NaN for the
//! training frames, which nothing scores). The manifest records the number of distinct contact
//! places per object (`contact_places`) and how the set was generated (`generator`).
//!
//! The split: the held-out objects (by default the paper's unseen four) are test data, every
//! place of them; of every other object the first `val_places` places are validation, the next
//! `test_places` test, the rest training. Place `j` of every object is simulated with seed
//! `seed + j` (sequence 0), so no place coincides with a session recorded with a small seed.

use crate::dataset::{
    ArraySpec, BaselineSummary, DATASET_FORMAT, Manifest, ObjectEntry, Part, SourceEntry, Split,
    SplitKind,
};
use crate::export::npy_err;
use crate::input::{CloudOptions, DENSE_POINTS, HISTORY, KinectCloud, ROBOT_FEATURES};
use crate::mesh::{Mesh, UnitCube};
use crate::metrics::{GroundTruth, MetricOptions, Normalisation};
use crate::recording::write_obj;
use crate::simkinect::SimKinects;
use crate::{ReconError, Result};
use flexrec_recorder::plan::SessionPlan;
use flexrec_recorder::sim::Protocol;
use flexrec_recorder::sim::clock::StreamKind;
use flexrec_recorder::sim::robot::RobotSample;
use flexrec_recorder::sim::{CameraId, World, WorldConfig, objects};
use nalgebra::{Point3, UnitQuaternion, Vector3};
use ndarray::{Array1, Array2, Array3};
use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

/// The paper's unseen objects, held out as the test set by default.
pub const DEFAULT_HOLDOUT: [&str; 4] =
    ["foam_cylinder", "plush_dice", "plush_volleyball", "sponge"];

/// The first world seed by default: far from the small seeds sessions are recorded with.
pub const DEFAULT_SEED: u64 = 1_000_000;

/// Options of [`make_sim_dataset`].
#[derive(Debug, Clone)]
pub struct SimSetOptions {
    objects: Vec<String>,
    holdout: Vec<String>,
    places: usize,
    val_places: usize,
    test_places: usize,
    unseen_places: usize,
    frame_stride: usize,
    seed: u64,
    dense_points: bool,
    kinect_points: bool,
    metrics: MetricOptions,
}

impl Default for SimSetOptions {
    fn default() -> Self {
        Self {
            objects: Vec::new(),
            holdout: DEFAULT_HOLDOUT.iter().map(|s| s.to_string()).collect(),
            places: 60,
            val_places: 6,
            test_places: 6,
            unseen_places: 20,
            frame_stride: 3,
            seed: DEFAULT_SEED,
            dense_points: false,
            kinect_points: false,
            metrics: MetricOptions::default(),
        }
    }
}

impl SimSetOptions {
    /// The defaults below.
    pub fn new() -> Self {
        Self::default()
    }
    /// The objects. Default: all 18 of the PokeFlex table (an empty list means all).
    pub fn objects(mut self, objects: Vec<String>) -> Self {
        self.objects = objects;
        self
    }
    /// The objects held out as test data. Default: [`DEFAULT_HOLDOUT`].
    pub fn holdout(mut self, holdout: Vec<String>) -> Self {
        self.holdout = holdout;
        self
    }
    /// Contact places per training object, validation and test places included. Default 60.
    pub fn places(mut self, n: usize) -> Self {
        self.places = n;
        self
    }
    /// Validation places per training object. Default 6.
    pub fn val_places(mut self, n: usize) -> Self {
        self.val_places = n;
        self
    }
    /// Test places per training object. Default 6.
    pub fn test_places(mut self, n: usize) -> Self {
        self.test_places = n;
        self
    }
    /// Places per held-out object (all test). Default 20.
    pub fn unseen_places(mut self, n: usize) -> Self {
        self.unseen_places = n;
        self
    }
    /// Keep every n-th in-contact frame of a place. Default 3 (10 frames per second of contact).
    pub fn frame_stride(mut self, n: usize) -> Self {
        self.frame_stride = n.max(1);
        self
    }
    /// The first world seed: place `j` is simulated with `seed + j`. Default [`DEFAULT_SEED`].
    pub fn seed(mut self, seed: u64) -> Self {
        self.seed = seed;
        self
    }
    /// Also write the dense synthetic clouds (`synthetic_dense`: [`DENSE_POINTS`] points
    /// sampled uniformly by area from each frame's simulated surface, as the export samples
    /// them from the capture system's mesh), which the `points` models read. Default: off
    /// (60 kB per frame).
    pub fn dense_points(mut self, on: bool) -> Self {
        self.dense_points = on;
        self
    }
    /// Also write the Kinect clouds (`kinect_points`, `kinect_measured`): both Kinects' depth
    /// at each frame rendered by the simulator's renderer (the rig, intrinsics, poses and noise
    /// model of a recorded session; [`crate::simkinect`]), deprojected, fused, cropped and
    /// resampled to [`DENSE_POINTS`] points as the export does, which the `kinect` and
    /// `robot+kinect` models read. Default: off (60 kB per frame).
    pub fn kinect_points(mut self, on: bool) -> Self {
        self.kinect_points = on;
        self
    }
    /// The metric options of the template baseline. Default: [`MetricOptions::default`].
    pub fn metrics(mut self, m: MetricOptions) -> Self {
        self.metrics = m;
        self
    }

    fn check(&self) -> Result<()> {
        if self.places < self.val_places + self.test_places + 1 {
            return Err(ReconError::InvalidOption {
                name: "places",
                value: self.places.to_string(),
                reason: format!(
                    "needs more than the {} validation and {} test places per object",
                    self.val_places, self.test_places
                ),
            });
        }
        Ok(())
    }
}

/// What [`make_sim_dataset`] made.
#[derive(Debug, Clone)]
pub struct SimSetReport {
    /// The manifest written.
    pub manifest: Manifest,
    /// The output directory.
    pub dir: PathBuf,
    /// Bytes written.
    pub bytes: u64,
}

fn sim_err(what: String) -> impl Fn(flexrec_recorder::sim::SimError) -> ReconError {
    move |e| ReconError::Input {
        what: what.clone(),
        reason: e.to_string(),
    }
}

/// The robot features (see [`ROBOT_FEATURES`]) at LTC instant `t_ns`, interpolated between the
/// samples around it as the replay interpolates the robot streams at a frame instant.
fn robot_step_at(samples: &[RobotSample], t_ns: i64) -> [f32; ROBOT_FEATURES] {
    let j = samples.partition_point(|s| s.ltc_time_ns <= t_ns);
    let (a, b) = match j {
        0 => (&samples[0], &samples[0]),
        j if j >= samples.len() => (&samples[j - 1], &samples[j - 1]),
        j => (&samples[j - 1], &samples[j]),
    };
    let span = (b.ltc_time_ns - a.ltc_time_ns) as f64;
    let w = if span > 0.0 {
        ((t_ns - a.ltc_time_ns) as f64 / span).clamp(0.0, 1.0)
    } else {
        0.0
    };
    let lerp = |x: Vector3<f64>, y: Vector3<f64>| x + (y - x) * w;
    let pos = lerp(a.ee_pose.translation.vector, b.ee_pose.translation.vector);
    let rot: UnitQuaternion<f64> = a
        .ee_pose
        .rotation
        .try_slerp(&b.ee_pose.rotation, w, 1e-9)
        .unwrap_or(a.ee_pose.rotation);
    let force = lerp(a.force_world_n, b.force_world_n);
    let torque = lerp(a.torque_world_nm, b.torque_world_nm);
    let nearest = if w < 0.5 { a } else { b };
    let point = nearest
        .contact_point_world
        .filter(|_| nearest.in_contact)
        .map(|p| p.coords)
        .unwrap_or_else(Vector3::zeros);
    let q = rot.coords;
    let values = [
        force.x,
        force.y,
        force.z,
        torque.x,
        torque.y,
        torque.z,
        pos.x,
        pos.y,
        pos.z,
        q.x,
        q.y,
        q.z,
        q.w,
        if nearest.in_contact { 1.0 } else { 0.0 },
        point.x,
        point.y,
        point.z,
    ];
    values.map(|v| v as f32)
}

/// One kept frame of a place.
struct SimFrame {
    place: u32,
    log_time_ns: i64,
    robot: [[f32; ROBOT_FEATURES]; HISTORY],
    contact: Point3<f64>,
    gt: Vec<Point3<f64>>,
    kinect: Option<KinectCloud>,
}

/// A place's kept frames, its rest contact and poke direction.
struct Place {
    frames: Vec<SimFrame>,
    key: ([i64; 3], [i64; 3]),
}

/// The seed of the random choices of a frame's clouds (the dense sampling, the Kinect cloud's
/// resampling).
fn frame_seed(set_seed: u64, log_time_ns: i64, place: u32) -> u64 {
    set_seed ^ (log_time_ns as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ (u64::from(place) << 48)
}

fn simulate_place(
    object: &str,
    seed: u64,
    place: u32,
    stride: usize,
    mut kinects: Option<(&mut SimKinects, u64)>,
) -> Result<Place> {
    let what = format!("simulated {object} (seed {seed})");
    let world = World::new(WorldConfig::new(object).seed(seed).sequence_index(0))
        .map_err(sim_err(what.clone()))?;
    let plan = world.poke_plan().ok_or_else(|| ReconError::Input {
        what: what.clone(),
        reason: "has no poke plan".into(),
    })?;
    let key = (
        plan.rest_contact_world.map(|x| (x * 1e3).round() as i64),
        plan.direction_world.map(|x| (x * 1e2).round() as i64),
    );
    let samples = world.robot_samples();
    if samples.is_empty() {
        return Err(ReconError::Input {
            what,
            reason: "has no robot samples".into(),
        });
    }
    let n = world.frame_count(CameraId::Mvs0);
    let instants: Vec<i64> = (0..n)
        .map(|i| {
            world
                .frame_timing(CameraId::Mvs0, StreamKind::Color, i)
                .map(|f| f.mid_exposure_ltc_ns)
                .map_err(sim_err(what.clone()))
        })
        .collect::<Result<_>>()?;
    let mut frames = Vec::new();
    let mut in_contact_seen = 0usize;
    for (i, &t) in instants.iter().enumerate() {
        let state = world.state_at(t);
        let Some(contact) = state.contact.filter(|c| c.in_contact) else {
            continue;
        };
        in_contact_seen += 1;
        if !(in_contact_seen - 1).is_multiple_of(stride) {
            continue;
        }
        let robot = std::array::from_fn(|k| {
            let back = HISTORY - 1 - k;
            robot_step_at(&samples, instants[i.saturating_sub(back)])
        });
        let kinect = match kinects.as_mut() {
            Some((k, set_seed)) => Some(k.cloud_at(&world, t, frame_seed(*set_seed, t, place))?),
            None => None,
        };
        frames.push(SimFrame {
            place,
            log_time_ns: t,
            robot,
            contact: contact.point_world,
            gt: state.object_mesh_world.vertices,
            kinect,
        });
    }
    Ok(Place { frames, key })
}

fn write_npy<A: ndarray_npy::WritableElement, D: ndarray::Dimension>(
    dir: &Path,
    name: &str,
    a: &ndarray::Array<A, D>,
    bytes: &mut u64,
) -> Result<()> {
    let path = dir.join(format!("{name}.npy"));
    ndarray_npy::write_npy(&path, a).map_err(|e| npy_err(&path, e))?;
    *bytes += std::fs::metadata(&path).map(|m| m.len()).unwrap_or(0);
    Ok(())
}

/// The arrays a simulated robot set holds (the export's catalogue without the clouds).
pub fn sim_arrays() -> BTreeMap<String, ArraySpec> {
    let mut arrays = ArraySpec::catalogue(0, HISTORY);
    for cloud in [
        "kinect_points",
        "kinect_measured",
        "synthetic_dense",
        "synthetic_sparse",
    ] {
        arrays.remove(cloud);
    }
    if let Some(b) = arrays.get_mut("template_baseline") {
        b.description
            .push_str("; computed for validation and test frames only (NaN for training frames)");
    }
    if let Some(g) = arrays.get_mut("gt_vertices") {
        g.description =
            "the simulated mesh at the capture system's frame instant (the template's topology)"
                .into();
    }
    arrays
}

/// Makes a robot-input dataset of simulated pokes in `dir`; `progress` gets (object index,
/// object count, fraction of that object done).
pub fn make_sim_dataset(
    dir: &Path,
    opts: &SimSetOptions,
    progress: &mut dyn FnMut(usize, usize, f64),
) -> Result<SimSetReport> {
    opts.check()?;
    let io = |path: &Path, e: std::io::Error| ReconError::Io {
        path: path.to_path_buf(),
        source: e,
    };
    let all: Vec<String> = objects::all_objects().into_iter().map(|o| o.name).collect();
    let names: Vec<String> = if opts.objects.is_empty() {
        all.clone()
    } else {
        for o in &opts.objects {
            if !all.contains(o) {
                return Err(ReconError::InvalidOption {
                    name: "objects",
                    value: o.clone(),
                    reason: format!("not a PokeFlex object ({})", all.join(", ")),
                });
            }
        }
        opts.objects.clone()
    };
    for h in &opts.holdout {
        if !names.contains(h) {
            return Err(ReconError::InvalidOption {
                name: "holdout",
                value: h.clone(),
                reason: format!("not among the objects ({})", names.join(", ")),
            });
        }
    }
    std::fs::create_dir_all(dir.join("templates")).map_err(|e| io(dir, e))?;
    std::fs::create_dir_all(dir.join("sources")).map_err(|e| io(dir, e))?;
    let mut bytes = 0u64;
    let mut objects_out = BTreeMap::new();
    let mut sources = Vec::new();
    let mut split_objects = BTreeMap::new();
    let mut contact_places = BTreeMap::new();
    let mut calibration = serde_json::Value::Null;
    for (k, object) in names.iter().enumerate() {
        let held = opts.holdout.contains(object);
        let count = if held {
            opts.unseen_places
        } else {
            opts.places
        };
        let part_of = |place: usize| {
            if held {
                Part::Test
            } else if place < opts.val_places {
                Part::Val
            } else if place < opts.val_places + opts.test_places {
                Part::Test
            } else {
                Part::Train
            }
        };
        // The template: the world's undeformed mesh (the object at its rest pose).
        let world = World::new(WorldConfig::new(object.as_str()).seed(opts.seed))
            .map_err(sim_err(format!("simulated {object}")))?;
        let rest = world
            .state_at(world.session_start_ltc_ns())
            .object_mesh_world;
        let template = Mesh::new(rest.vertices, rest.triangles, format!("{object} template"))?;
        let unit = UnitCube::from_mesh(&template)?;
        // The Kinects of a session of this object recorded with the set's seed: one renderer
        // for all its places (the static background is ray-cast once; each frame's noise is
        // keyed by its exposure instant, as in a recording).
        let mut kinects = if opts.kinect_points {
            let mut plan = SessionPlan::new(object, Protocol::Poke);
            plan.seed = Some(opts.seed);
            let plan = plan.filled(world.session_start_ltc_ns())?;
            let k = SimKinects::new(&plan, &world, &template, CloudOptions::default())?;
            if calibration.is_null() {
                calibration = k.calibration().raw.clone();
            }
            Some(k)
        } else {
            None
        };
        let rel = format!("templates/{object}.obj");
        std::fs::write(
            dir.join(&rel),
            write_obj(
                &template,
                &format!("flexrec template of {object} (world frame, m)"),
            ),
        )
        .map_err(|e| io(&dir.join(&rel), e))?;
        let mut frames = Vec::new();
        let mut keys = BTreeSet::new();
        let mut parts: BTreeMap<Part, Vec<(usize, u32)>> = BTreeMap::new();
        for place in 0..count {
            let p = simulate_place(
                object,
                opts.seed + place as u64,
                place as u32,
                opts.frame_stride,
                kinects.as_mut().map(|k| (k, opts.seed)),
            )?;
            keys.insert(p.key);
            parts
                .entry(part_of(place))
                .or_default()
                .push((k, place as u32));
            frames.extend(p.frames);
            progress(k, names.len(), 0.5 * (place + 1) as f64 / count as f64);
        }
        contact_places.insert(object.clone(), keys.len());
        split_objects.insert(object.clone(), parts);
        // The arrays.
        let nf = frames.len();
        let nv = template.vertices().len();
        let mut gt = Array3::<f32>::zeros((nf, nv, 3));
        let mut robot = Array3::<f32>::zeros((nf, HISTORY, ROBOT_FEATURES));
        let mut history = Array2::<i32>::zeros((nf, HISTORY));
        let mut contact_point = Array2::<f32>::zeros((nf, 3));
        let mut baseline = Array2::<f32>::from_elem((nf, 5), f32::NAN);
        let mut log_time = Array1::<i64>::zeros(nf);
        let mut sequence = Array1::<i32>::zeros(nf);
        let in_contact = Array1::<u8>::ones(nf);
        let selected = Array1::<u8>::ones(nf);
        let mut split_code = Array1::<u8>::zeros(nf);
        let mut dense = if opts.dense_points {
            Array3::<f32>::zeros((nf, DENSE_POINTS, 3))
        } else {
            Array3::<f32>::zeros((0, DENSE_POINTS, 3))
        };
        let mut kinect = if opts.kinect_points {
            Array3::<f32>::zeros((nf, DENSE_POINTS, 3))
        } else {
            Array3::<f32>::zeros((0, DENSE_POINTS, 3))
        };
        let mut kinect_measured = Array1::<i32>::zeros(if opts.kinect_points { nf } else { 0 });
        let mut counts = BTreeMap::<String, usize>::new();
        let mut scored = Vec::new();
        let metric_opts = opts
            .metrics
            .clone()
            .normalisation(Normalisation::Fixed(unit));
        for (row, f) in frames.iter().enumerate() {
            if f.gt.len() != nv {
                return Err(ReconError::TopologyMismatch {
                    what: format!("simulated {object} place {}", f.place),
                    expected: format!("{nv} vertices (the template's)"),
                    found: format!("{}", f.gt.len()),
                });
            }
            for (j, q) in f.gt.iter().enumerate() {
                for c in 0..3 {
                    gt[[row, j, c]] = q[c] as f32;
                }
            }
            for (s, step) in f.robot.iter().enumerate() {
                for (c, x) in step.iter().enumerate() {
                    robot[[row, s, c]] = *x;
                }
                history[[row, s]] = row as i32;
            }
            for c in 0..3 {
                contact_point[[row, c]] = f.contact[c] as f32;
            }
            log_time[row] = f.log_time_ns;
            sequence[row] = f.place as i32;
            let part = part_of(f.place as usize);
            split_code[row] = part.code();
            *counts.entry(part.name().to_string()).or_default() += 1;
            if let Some(cloud) = &f.kinect {
                for (j, q) in cloud.points.iter().enumerate() {
                    for c in 0..3 {
                        kinect[[row, j, c]] = q[c];
                    }
                }
                kinect_measured[row] = cloud.measured as i32;
            }
            if opts.dense_points {
                let gt_mesh = template.with_vertices(f.gt.clone(), "simulated ground truth")?;
                let seed = frame_seed(opts.seed, f.log_time_ns, f.place);
                let s = crate::sampling::sample_surface(&gt_mesh, DENSE_POINTS, seed ^ 1)?;
                for (j, q) in s.points().iter().enumerate() {
                    for c in 0..3 {
                        dense[[row, j, c]] = q[c] as f32;
                    }
                }
            }
            if part != Part::Train {
                let gt_mesh = template.with_vertices(f.gt.clone(), "simulated ground truth")?;
                let m = GroundTruth::new(&gt_mesh, &metric_opts)?
                    .evaluate(&template, Some(f.contact))?;
                let r = [
                    m.j as f32,
                    m.cd_ul1_mm as f32,
                    m.l_pfd as f32,
                    m.l_roi.map_or(f32::NAN, |v| v as f32),
                    (1.0 - m.j) as f32,
                ];
                for (c, v) in r.iter().enumerate() {
                    baseline[[row, c]] = *v;
                }
                scored.push(r);
            }
            if row % 64 == 0 {
                progress(
                    k,
                    names.len(),
                    0.5 + 0.5 * (row + 1) as f64 / nf.max(1) as f64,
                );
            }
        }
        let src_rel = format!("sources/{k:03}-{object}");
        let out = dir.join(&src_rel);
        std::fs::create_dir_all(&out).map_err(|e| io(&out, e))?;
        let faces = Array2::from_shape_fn((template.triangles().len(), 3), |(t, c)| {
            template.triangles()[t][c] as i32
        });
        write_npy(&out, "gt_vertices", &gt, &mut bytes)?;
        write_npy(&out, "gt_faces", &faces, &mut bytes)?;
        write_npy(&out, "robot_history", &robot, &mut bytes)?;
        write_npy(&out, "history_index", &history, &mut bytes)?;
        write_npy(&out, "contact_point", &contact_point, &mut bytes)?;
        write_npy(&out, "template_baseline", &baseline, &mut bytes)?;
        write_npy(&out, "log_time_ns", &log_time, &mut bytes)?;
        write_npy(&out, "sequence", &sequence, &mut bytes)?;
        write_npy(&out, "in_contact", &in_contact, &mut bytes)?;
        write_npy(&out, "selected", &selected, &mut bytes)?;
        write_npy(&out, "split", &split_code, &mut bytes)?;
        if opts.dense_points {
            write_npy(&out, "synthetic_dense", &dense, &mut bytes)?;
        }
        if opts.kinect_points {
            write_npy(&out, "kinect_points", &kinect, &mut bytes)?;
            write_npy(&out, "kinect_measured", &kinect_measured, &mut bytes)?;
        }
        objects_out.insert(
            object.clone(),
            ObjectEntry {
                template: rel,
                vertices: nv,
                triangles: template.triangles().len(),
                unit_cube_center_m: [unit.center.x, unit.center.y, unit.center.z],
                unit_cube_scale_m: unit.scale,
                template_baseline: (!scored.is_empty()).then(|| BaselineSummary::of(&scored)),
            },
        );
        sources.push(SourceEntry {
            file: format!("simulated:{object}"),
            config_hash: None,
            object: object.clone(),
            dir: src_rel,
            aligned: true,
            frames_stored: nf,
            frames_selected: nf,
            frames_by_split: counts,
            sequences: (0..count as u32).collect(),
        });
        progress(k, names.len(), 1.0);
    }
    let manifest = Manifest {
        format: DATASET_FORMAT.into(),
        created_by: format!("flexrec {} (dataset sim)", env!("CARGO_PKG_VERSION")),
        history: HISTORY,
        robot_features: ROBOT_FEATURES,
        kinect_points: if opts.kinect_points { DENSE_POINTS } else { 0 },
        kinect_sampling: CloudOptions::default().sampling_kind(),
        dense_points: if opts.dense_points { DENSE_POINTS } else { 0 },
        sparse_points: 0,
        all_frames: false,
        seed: opts.seed,
        split: Split {
            kind: SplitKind::Object {
                holdout: opts.holdout.clone(),
            },
            seed: opts.seed,
            objects: split_objects,
        },
        objects: objects_out,
        sources,
        arrays: {
            let mut a = sim_arrays();
            let mut all = ArraySpec::catalogue(DENSE_POINTS, HISTORY);
            let wanted = [
                (opts.dense_points, "synthetic_dense"),
                (opts.kinect_points, "kinect_points"),
                (opts.kinect_points, "kinect_measured"),
            ];
            for (on, name) in wanted {
                if on && let Some(d) = all.remove(name) {
                    a.insert(name.into(), d);
                }
            }
            a
        },
        calibration,
        contact_places,
        generator: Some(serde_json::json!({
            "command": "flexrec dataset sim",
            "world_seeds": format!("{} + place index, sequence 0", opts.seed),
            "places_per_object": opts.places,
            "val_places": opts.val_places,
            "test_places": opts.test_places,
            "unseen_places": opts.unseen_places,
            "frame_stride": opts.frame_stride,
            "frames": "capture-system (mvs_0) mid-exposure instants, in contact only",
            "robot": "robot samples interpolated at the frame instants (positions and wrenches linearly, orientations by slerp, contact from the nearest sample)",
            "kinect": if opts.kinect_points {
                serde_json::json!("both Kinects' depth frames nearest each frame instant, rendered by the simulator (the rig, noise model and render seed of a session of the object recorded with the set's seed), deprojected with the calibration above, fused, cropped and resampled as the export does; every history step holds the frame's own cloud")
            } else {
                serde_json::Value::Null
            },
        })),
    };
    let path = dir.join("manifest.json");
    let text = serde_json::to_vec_pretty(&manifest).unwrap_or_default();
    bytes += text.len() as u64;
    std::fs::write(&path, text).map_err(|e| io(&path, e))?;
    Ok(SimSetReport {
        manifest,
        dir: dir.to_path_buf(),
        bytes,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_small_simulated_set_has_distinct_places_per_vertex_labels_and_its_split() {
        let dir = tempfile::tempdir().expect("tempdir");
        let opts = SimSetOptions::new()
            .objects(vec!["foam_dice".into(), "sponge".into()])
            .holdout(vec!["sponge".into()])
            .places(4)
            .val_places(1)
            .test_places(1)
            .unseen_places(2)
            .frame_stride(8);
        let report = make_sim_dataset(dir.path(), &opts, &mut |_, _, _| {}).expect("made");
        let m = Manifest::read(dir.path()).expect("manifest");
        assert_eq!(m, report.manifest);
        assert_eq!(m.contact_places["foam_dice"], 4);
        assert_eq!(m.contact_places["sponge"], 2);
        let dice = &m.split.objects["foam_dice"];
        assert_eq!(dice[&Part::Val], vec![(0, 0)]);
        assert_eq!(dice[&Part::Test], vec![(0, 1)]);
        assert_eq!(dice[&Part::Train], vec![(0, 2), (0, 3)]);
        assert_eq!(m.split.objects["sponge"][&Part::Test].len(), 2);
        assert!(!m.arrays.contains_key("kinect_points"));
        // The frames load as examples with the template's topology; the labels are deformed.
        let train = crate::training::load_examples(
            dir.path(),
            crate::model::InputKind::Robot,
            Part::Train,
            None,
        )
        .expect("examples");
        assert!(train.examples.len() >= 4, "{} frames", train.examples.len());
        for ex in &train.examples {
            let t = ex.template.mesh();
            assert_eq!(t.vertices.len(), ex.ground_truth.vertices.len());
            let moved = t
                .vertices
                .iter()
                .zip(&ex.ground_truth.vertices)
                .map(|(a, b)| (a - b).norm())
                .fold(0.0, f64::max);
            assert!(moved > 0.0, "an in-contact frame with no deformation");
            assert!(ex.contact.is_some());
            let robot = ex.history.robot.expect("robot history");
            assert_eq!(
                robot[HISTORY - 1][crate::model::robot_layout::CONTACT_FLAG],
                1.0
            );
        }
        // Validation and test frames carry the template baseline; training frames do not.
        let val = crate::training::load_examples(
            dir.path(),
            crate::model::InputKind::Robot,
            Part::Val,
            None,
        )
        .expect("examples");
        assert!(
            val.baseline
                .iter()
                .all(|(j, cd)| j.is_finite() && *j < 1.0 && cd.is_finite())
        );
        assert!(train.baseline.iter().all(|(j, _)| j.is_nan()));
        // The cloud kinds are refused naming the missing array.
        let e = crate::training::load_examples(
            dir.path(),
            crate::model::InputKind::Points,
            Part::Train,
            None,
        )
        .expect_err("no clouds");
        assert!(e.to_string().contains("synthetic_dense"), "{e}");
    }

    #[test]
    fn a_simulated_kinect_set_loads_as_kinect_examples_with_measured_clouds() {
        let dir = tempfile::tempdir().expect("tempdir");
        let opts = SimSetOptions::new()
            .objects(vec!["foam_dice".into()])
            .holdout(Vec::new())
            .places(3)
            .val_places(1)
            .test_places(1)
            .frame_stride(12)
            .kinect_points(true);
        make_sim_dataset(dir.path(), &opts, &mut |_, _, _| {}).expect("made");
        let m = Manifest::read(dir.path()).expect("manifest");
        assert!(m.has_array("kinect_points") && m.has_array("kinect_measured"));
        assert_eq!(m.kinect_points, DENSE_POINTS);
        // The calibration of the rendered Kinects, as a recording carries it.
        let cal =
            crate::input::Calibration::parse(&serde_json::to_vec(&m.calibration).expect("json"))
                .expect("a calibration");
        assert_eq!(cal.kinect_depth.len(), 2);
        let src = dir.path().join(&m.sources[0].dir);
        let measured: Array1<i32> =
            ndarray_npy::read_npy(src.join("kinect_measured.npy")).expect("read");
        assert!(
            measured.iter().all(|&n| n as usize > DENSE_POINTS),
            "{measured:?}"
        );
        for kind in [
            crate::model::InputKind::Kinect,
            crate::model::InputKind::RobotKinect,
        ] {
            let train = crate::training::load_examples(dir.path(), kind, Part::Train, None)
                .expect("examples");
            assert!(!train.examples.is_empty());
            for ex in &train.examples {
                ex.history
                    .validate(kind, "example")
                    .expect("a full history");
                // The cloud lies within the workspace around the object, not at its centre.
                let cloud = ex.history.clouds.last().expect("a cloud");
                let distinct: BTreeSet<[u32; 3]> =
                    cloud.iter().map(|p| p.map(f32::to_bits)).collect();
                assert_eq!(distinct.len(), DENSE_POINTS);
            }
        }
    }
}
