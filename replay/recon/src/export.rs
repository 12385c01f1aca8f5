//! `flexrec export dataset`: aligned recordings into paired training frames, one per
//! capture-system frame, with the ground-truth mesh as the label.
//!
//! Each recording is one replay pass with a collector plugin whose reference stream is the
//! capture system's mesh (`/mvs/mesh`): every bundle gives the frame's robot history (the robot
//! streams interpolated at the frame instants, as the paper's history buffers are resampled at the
//! frame rate), both Kinects' depth nearest in time, and the ground truth. The inputs are built by
//! [`crate::input`], the same code the reconstruction plugin uses.
//!
//! The layout (see [`crate::dataset`] for the manifest):
//!
//! ```text
//! DIR/manifest.json
//! DIR/templates/<object>.obj               template in the world frame
//! DIR/sources/<k>-<stem>/<array>.npy       per recording: one row per stored frame
//! ```

use crate::dataset::{
    ArraySpec, BaselineSummary, DATASET_FORMAT, Manifest, ObjectEntry, SourceEntry, Split,
    SplitKind,
};
use crate::input::{
    self, CloudOptions, DENSE_POINTS, HISTORY, ROBOT_FEATURES, SPARSE_POINTS, Sampling,
};
use crate::mesh::{Mesh, UnitCube};
use crate::metrics::{GroundTruth, MetricOptions, Normalisation};
use crate::recording::{RecordingHead, write_obj};
use crate::{ReconError, Result};
use flexrec_replay::Replay;
use flexrec_replay::plugin::{Bundle, Outputs, Plugin, PluginInputs};
use flexrec_schemas::topics;
use nalgebra::Point3;
use ndarray::{Array1, Array2, Array3};
use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// Options of [`export_dataset`].
#[derive(Debug, Clone)]
pub struct ExportOptions {
    history: usize,
    cloud: CloudOptions,
    split: SplitKind,
    all_frames: bool,
    seed: u64,
    allow_unaligned: bool,
    metrics: MetricOptions,
}

impl Default for ExportOptions {
    fn default() -> Self {
        Self {
            history: HISTORY,
            cloud: CloudOptions::default(),
            split: SplitKind::Sequence,
            all_frames: false,
            seed: 0,
            allow_unaligned: false,
            metrics: MetricOptions::default(),
        }
    }
}

impl ExportOptions {
    /// The defaults below.
    pub fn new() -> Self {
        Self::default()
    }
    /// Frames of each history buffer (the current one and those before it). Default: 5, the
    /// paper's N (the model reads 5).
    pub fn history(mut self, n: usize) -> Self {
        self.history = n.clamp(1, 64);
        self
    }
    /// Points of each Kinect cloud. Default: 5000.
    pub fn points(mut self, n: usize) -> Self {
        self.cloud = self.cloud.points(n);
        self
    }
    /// How Kinect clouds are brought to that count. Default: voxel.
    pub fn sampling(mut self, s: Sampling) -> Self {
        self.cloud = self.cloud.sampling(s);
        self
    }
    /// How frames are split into train, validation and test. Default: one validation and one
    /// test sequence per object ([`SplitKind::Sequence`]).
    pub fn split(mut self, split: SplitKind) -> Self {
        self.split = split;
        self
    }
    /// Keep frames out of contact too. Default: only in-contact frames, as the paper curates.
    pub fn all_frames(mut self, on: bool) -> Self {
        self.all_frames = on;
        self
    }
    /// Seed of the split and of every random choice (cloud resampling, synthetic clouds).
    /// Default: 0.
    pub fn seed(mut self, seed: u64) -> Self {
        self.seed = seed;
        self
    }
    /// Export a recording whose Kinect streams are still on the Kinect PC's clock. For tests
    /// that show what alignment is worth; a real export refuses such a file. Default: off.
    pub fn allow_unaligned(mut self, on: bool) -> Self {
        self.allow_unaligned = on;
        self
    }
    /// The metric options of the template baseline. Default: [`MetricOptions::default`].
    pub fn metrics(mut self, m: MetricOptions) -> Self {
        self.metrics = m;
        self
    }
}

/// One capture-system frame as the collector saw it.
#[derive(Debug, Clone)]
struct FrameRecord {
    log_time_ns: u64,
    sequence: u32,
    in_contact: bool,
    contact_point: [f32; 3],
    robot: Option<[f32; ROBOT_FEATURES]>,
    kinect: Vec<[f32; 3]>,
    kinect_measured: usize,
    gt: Arc<Mesh>,
    dense: Vec<[f32; 3]>,
    sparse: Vec<[f32; 3]>,
    /// Indices of the frames of this frame's history (oldest first, ending with itself).
    history: Vec<usize>,
}

/// The export's replay plugin: builds one [`FrameRecord`] per capture-system frame.
struct Collector {
    head: Arc<RecordingHead>,
    history: usize,
    inputs: PluginInputs,
    cloud: CloudOptions,
    workspace: crate::mesh::Aabb,
    seed: u64,
    frames: Vec<FrameRecord>,
    error: Option<ReconError>,
}

fn to_f32(points: &[Point3<f64>]) -> Vec<[f32; 3]> {
    points
        .iter()
        .map(|p| [p.x as f32, p.y as f32, p.z as f32])
        .collect()
}

impl Collector {
    fn record(&mut self, bundle: &Bundle<'_>) -> Result<FrameRecord> {
        let frame = bundle.frame;
        let mesh_msg = match &*frame.reference.value {
            flexrec_replay::plugin::SampleValue::Mesh(m) => m,
            _ => {
                return Err(ReconError::Input {
                    what: topics::MVS_MESH.name().into(),
                    reason: "is not a flexrec_msgs/TriangleMesh".into(),
                });
            }
        };
        let gt = Arc::new(crate::mesh::Mesh::from_msg(
            mesh_msg,
            &format!("{} at {} ns", topics::MVS_MESH.name(), frame.log_time_ns()),
        )?);
        let seed = self.seed ^ (frame.log_time_ns().wrapping_mul(0x9E37_79B9_7F4A_7C15));
        let kinect = input::kinect_cloud(
            frame,
            &self.head.calibration,
            &self.workspace,
            &self.cloud,
            seed,
        )?;
        let dense = crate::sampling::sample_surface(&gt, DENSE_POINTS, seed ^ 1)?;
        let sparse = crate::sampling::sample_surface(&gt, SPARSE_POINTS, seed ^ 2)?;
        // Oldest first, ending with this frame; padded with the oldest available at the start.
        let history: Vec<usize> = input::history_frames(bundle, self.history)
            .iter()
            .map(|f| f.index as usize)
            .collect();
        let contact = input::contact_point(frame);
        Ok(FrameRecord {
            log_time_ns: frame.log_time_ns(),
            sequence: self.head.sequence_at(frame.log_time_ns() as i64),
            in_contact: input::in_contact(frame),
            contact_point: contact
                .map(|p| [p.x as f32, p.y as f32, p.z as f32])
                .unwrap_or([0.0; 3]),
            robot: input::robot_step(frame),
            kinect: kinect.points,
            kinect_measured: kinect.measured,
            gt,
            dense: to_f32(dense.points()),
            sparse: to_f32(sparse.points()),
            history,
        })
    }
}

impl Plugin for Collector {
    fn name(&self) -> &str {
        "export"
    }
    fn inputs(&self) -> PluginInputs {
        self.inputs.clone()
    }
    fn process(&mut self, bundle: &Bundle<'_>, _out: &mut Outputs) -> flexrec_replay::Result<()> {
        if self.error.is_some() {
            return Ok(());
        }
        match self.record(bundle) {
            Ok(r) => self.frames.push(r),
            Err(e) => self.error = Some(e),
        }
        Ok(())
    }
}

/// What [`export_dataset`] wrote.
#[derive(Debug, Clone)]
pub struct ExportReport {
    /// The manifest written.
    pub manifest: Manifest,
    /// The output directory.
    pub dir: PathBuf,
}

/// Checks that `head` can be exported, naming the fix when it cannot.
pub fn check_exportable(head: &RecordingHead, allow_unaligned: bool) -> Result<()> {
    if !head.topics.contains(topics::MVS_MESH.name()) {
        return Err(ReconError::Input {
            what: head.path.display().to_string(),
            reason: format!(
                "has no {} topic: the ground-truth meshes are the labels (record with the capture system, `[devices] mvs = true`)",
                topics::MVS_MESH.name()
            ),
        });
    }
    if !head.aligned && !allow_unaligned {
        return Err(ReconError::Input {
            what: head.path.display().to_string(),
            reason: "is not aligned: its Kinect streams are on the Kinect PC's clock; run `flexrec align IN -o OUT` and export OUT".into(),
        });
    }
    Ok(())
}

/// Exports `files` into `dir`; `progress` gets (file index, file count, fraction of that file).
pub fn export_dataset(
    files: &[PathBuf],
    dir: &Path,
    opts: &ExportOptions,
    progress: &mut dyn FnMut(usize, usize, f64),
) -> Result<ExportReport> {
    if files.is_empty() {
        return Err(ReconError::Input {
            what: "export".into(),
            reason: "no recordings given".into(),
        });
    }
    let io = |path: &Path, e: std::io::Error| ReconError::Io {
        path: path.to_path_buf(),
        source: e,
    };
    // Check every input first: a long export should not fail on its last file.
    let heads: Vec<Arc<RecordingHead>> = files
        .iter()
        .map(|f| RecordingHead::read(f).map(Arc::new))
        .collect::<Result<_>>()?;
    for h in &heads {
        check_exportable(h, opts.allow_unaligned)?;
    }
    std::fs::create_dir_all(dir.join("templates")).map_err(|e| io(dir, e))?;
    std::fs::create_dir_all(dir.join("sources")).map_err(|e| io(dir, e))?;
    let mut objects: BTreeMap<String, ObjectEntry> = BTreeMap::new();
    let mut per_object: BTreeMap<String, Vec<[f32; 5]>> = BTreeMap::new();
    let mut sources = Vec::new();
    let mut collected = Vec::new();
    for (k, head) in heads.iter().enumerate() {
        let template = &head.template_world;
        let unit = UnitCube::from_mesh(template)?;
        let rel = format!("templates/{}.obj", head.object);
        if !objects.contains_key(&head.object) {
            std::fs::write(
                dir.join(&rel),
                write_obj(
                    template,
                    &format!("flexrec template of {} (world frame, m)", head.object),
                ),
            )
            .map_err(|e| io(&dir.join(&rel), e))?;
        }
        objects
            .entry(head.object.clone())
            .or_insert_with(|| ObjectEntry {
                template: rel,
                vertices: template.vertices().len(),
                triangles: template.triangles().len(),
                unit_cube_center_m: [unit.center.x, unit.center.y, unit.center.z],
                unit_cube_scale_m: unit.scale,
                template_baseline: None,
            });
        let collector = Collector {
            history: opts.history,
            inputs: input::plugin_inputs(topics::MVS_MESH.name(), &head.calibration, opts.history)
                .restrict_to(&head.topics),
            cloud: opts.cloud.clone(),
            workspace: opts.cloud.workspace(template),
            seed: opts.seed ^ (k as u64).wrapping_mul(0xD1B5_4A32_D192_ED03),
            frames: Vec::new(),
            error: None,
            head: head.clone(),
        };
        let frames = run_collector(collector, &head.path, &mut |f| progress(k, files.len(), f))?;
        collected.push(frames);
    }
    // The split: which (object, source, sequence) goes where.
    let split = Split::assign(
        &opts.split,
        heads
            .iter()
            .zip(&collected)
            .enumerate()
            .flat_map(|(k, (h, frames))| {
                let seqs: BTreeSet<u32> = frames.iter().map(|f| f.sequence).collect();
                seqs.into_iter()
                    .map(move |s| (h.object.clone(), k, s))
                    .collect::<Vec<_>>()
            })
            .collect(),
        opts.seed,
    )?;
    for (k, (head, frames)) in heads.iter().zip(&collected).enumerate() {
        let stem = head
            .path
            .file_stem()
            .map(|s| s.to_string_lossy().to_string())
            .unwrap_or_else(|| "recording".into());
        let rel = format!("sources/{k:03}-{stem}");
        let out = dir.join(&rel);
        std::fs::create_dir_all(&out).map_err(|e| io(&out, e))?;
        let (entry, baselines) = write_source(head, frames, &out, &rel, &split, k, opts)?;
        per_object
            .entry(head.object.clone())
            .or_default()
            .extend(baselines);
        sources.push(entry);
    }
    for (object, rows) in per_object {
        if let Some(entry) = objects.get_mut(&object) {
            entry.template_baseline = Some(BaselineSummary::of(&rows));
        }
    }
    // Every simulated (and lab) sequence pokes one place: the distinct places of an object are
    // its distinct (recording, sequence) pairs.
    let mut contact_places: BTreeMap<String, usize> = BTreeMap::new();
    for (h, frames) in heads.iter().zip(&collected) {
        let seqs: BTreeSet<u32> = frames.iter().map(|f| f.sequence).collect();
        *contact_places.entry(h.object.clone()).or_default() += seqs.len();
    }
    let manifest = Manifest {
        format: DATASET_FORMAT.into(),
        created_by: format!("flexrec {}", env!("CARGO_PKG_VERSION")),
        history: opts.history,
        robot_features: ROBOT_FEATURES,
        kinect_points: opts.cloud.point_count(),
        kinect_sampling: opts.cloud.sampling_kind(),
        dense_points: DENSE_POINTS,
        sparse_points: SPARSE_POINTS,
        all_frames: opts.all_frames,
        seed: opts.seed,
        split,
        objects,
        sources,
        arrays: ArraySpec::catalogue(opts.cloud.point_count(), opts.history),
        calibration: heads
            .first()
            .map(|h| h.calibration.raw.clone())
            .unwrap_or_default(),
        contact_places,
        generator: None,
    };
    let path = dir.join("manifest.json");
    std::fs::write(
        &path,
        serde_json::to_vec_pretty(&manifest).unwrap_or_default(),
    )
    .map_err(|e| io(&path, e))?;
    Ok(ExportReport {
        manifest,
        dir: dir.to_path_buf(),
    })
}

fn run_collector(
    collector: Collector,
    path: &Path,
    progress: &mut dyn FnMut(f64),
) -> Result<Vec<FrameRecord>> {
    // The pass owns the plugin; take its frames back through a shared slot.
    let slot: Slot = Arc::new(std::sync::Mutex::new(None));
    let plugin = Finishing {
        inner: collector,
        slot: slot.clone(),
    };
    let summary = Replay::new(path)
        .plugin(Box::new(plugin))
        .run(&mut |p| progress(p.bytes_read as f64 / p.bytes_total.max(1) as f64))?;
    if let Some(reason) = summary.stopped {
        return Err(ReconError::Input {
            what: path.display().to_string(),
            reason: format!("is damaged: {reason} (run `flexrec recover` first)"),
        });
    }
    let (frames, error) = slot
        .lock()
        .ok()
        .and_then(|mut s| s.take())
        .unwrap_or_default();
    if let Some(e) = error {
        return Err(e);
    }
    if frames.is_empty() {
        return Err(ReconError::Input {
            what: path.display().to_string(),
            reason: format!("has no {} message", topics::MVS_MESH.name()),
        });
    }
    Ok(frames)
}

/// Where the collector's frames (or its error) come back from the pass.
type Slot = Arc<std::sync::Mutex<Option<(Vec<FrameRecord>, Option<ReconError>)>>>;

/// Hands the collector's frames back when the pass finishes.
struct Finishing {
    inner: Collector,
    slot: Slot,
}

impl Plugin for Finishing {
    fn name(&self) -> &str {
        self.inner.name()
    }
    fn inputs(&self) -> PluginInputs {
        self.inner.inputs()
    }
    fn process(&mut self, bundle: &Bundle<'_>, out: &mut Outputs) -> flexrec_replay::Result<()> {
        self.inner.process(bundle, out)
    }
    fn finish(&mut self, _out: &mut Outputs) -> flexrec_replay::Result<()> {
        if let Ok(mut s) = self.slot.lock() {
            *s = Some((
                std::mem::take(&mut self.inner.frames),
                self.inner.error.take(),
            ));
        }
        Ok(())
    }
}

/// A `.npy` file that could not be written, as an I/O error naming it.
pub(crate) fn npy_err(path: &Path, e: impl std::fmt::Display) -> ReconError {
    ReconError::Io {
        path: path.to_path_buf(),
        source: std::io::Error::other(e.to_string()),
    }
}

fn write_npy<A: ndarray_npy::WritableElement, D: ndarray::Dimension>(
    dir: &Path,
    name: &str,
    a: &ndarray::Array<A, D>,
) -> Result<()> {
    let path = dir.join(format!("{name}.npy"));
    ndarray_npy::write_npy(&path, a).map_err(|e| npy_err(&path, e))
}

fn write_source(
    head: &RecordingHead,
    frames: &[FrameRecord],
    out: &Path,
    rel: &str,
    split: &Split,
    source: usize,
    opts: &ExportOptions,
) -> Result<(SourceEntry, Vec<[f32; 5]>)> {
    // The frames the set uses, and every frame in one of their histories.
    let selected: Vec<bool> = frames
        .iter()
        .map(|f| (opts.all_frames || f.in_contact) && f.robot.is_some())
        .collect();
    let mut keep = vec![false; frames.len()];
    for (i, f) in frames.iter().enumerate() {
        if selected[i] {
            for &h in &f.history {
                keep[h] = true;
            }
        }
    }
    let kept: Vec<usize> = (0..frames.len()).filter(|&i| keep[i]).collect();
    let remap: BTreeMap<usize, i32> = kept
        .iter()
        .enumerate()
        .map(|(new, &old)| (old, new as i32))
        .collect();
    let n = kept.len();
    let p = opts.cloud.point_count();
    let template = &head.template_world;
    let unit = UnitCube::from_mesh(template)?;
    // Ground truth: one array when every mesh has the template's... or any one topology.
    let first = frames[kept.first().copied().unwrap_or(0)].gt.clone();
    let constant = kept
        .iter()
        .all(|&i| frames[i].gt.triangles() == first.triangles());
    if !constant {
        return Err(ReconError::Input {
            what: head.path.display().to_string(),
            reason: "the ground-truth meshes change topology from frame to frame; the export stores one topology per recording".into(),
        });
    }
    let v = first.vertices().len();
    let mut gt = Array3::<f32>::zeros((n, v, 3));
    let hlen = opts.history;
    let mut robot = Array3::<f32>::zeros((n, hlen, ROBOT_FEATURES));
    let mut kinect = Array3::<f32>::zeros((n, p, 3));
    let mut dense = Array3::<f32>::zeros((n, DENSE_POINTS, 3));
    let mut sparse = Array3::<f32>::zeros((n, SPARSE_POINTS, 3));
    let mut history = Array2::<i32>::zeros((n, hlen));
    let mut contact_point = Array2::<f32>::zeros((n, 3));
    let mut baseline = Array2::<f32>::from_elem((n, 5), f32::NAN);
    let mut log_time = Array1::<i64>::zeros(n);
    let mut sequence = Array1::<i32>::zeros(n);
    let mut in_contact = Array1::<u8>::zeros(n);
    let mut sel = Array1::<u8>::zeros(n);
    let mut split_code = Array1::<u8>::zeros(n);
    let mut measured = Array1::<i32>::zeros(n);
    let mut counts = BTreeMap::<String, usize>::new();
    for (row, &i) in kept.iter().enumerate() {
        let f = &frames[i];
        for (j, q) in f.gt.vertices().iter().enumerate() {
            gt[[row, j, 0]] = q.x as f32;
            gt[[row, j, 1]] = q.y as f32;
            gt[[row, j, 2]] = q.z as f32;
        }
        for (k, &h) in f.history.iter().enumerate() {
            // A frame stored only for another's history may reach past what is stored: its
            // own history is then itself (only selected frames' histories are read).
            history[[row, k]] = remap.get(&h).copied().unwrap_or(row as i32);
            if let Some(r) = frames[h].robot {
                for (c, x) in r.iter().enumerate() {
                    robot[[row, k, c]] = *x;
                }
            }
        }
        for (j, q) in f.kinect.iter().enumerate() {
            kinect[[row, j, 0]] = q[0];
            kinect[[row, j, 1]] = q[1];
            kinect[[row, j, 2]] = q[2];
        }
        for (j, q) in f.dense.iter().enumerate() {
            dense[[row, j, 0]] = q[0];
            dense[[row, j, 1]] = q[1];
            dense[[row, j, 2]] = q[2];
        }
        for (j, q) in f.sparse.iter().enumerate() {
            sparse[[row, j, 0]] = q[0];
            sparse[[row, j, 1]] = q[1];
            sparse[[row, j, 2]] = q[2];
        }
        for c in 0..3 {
            contact_point[[row, c]] = f.contact_point[c];
        }
        log_time[row] = f.log_time_ns as i64;
        sequence[row] = f.sequence as i32;
        in_contact[row] = u8::from(f.in_contact);
        sel[row] = u8::from(selected[i]);
        measured[row] = f.kinect_measured as i32;
        let which = split.of(&head.object, source, f.sequence);
        split_code[row] = which.code();
        if selected[i] {
            *counts.entry(which.name().to_string()).or_default() += 1;
            // The template baseline: the undeformed template against the ground truth.
            let gt_ctx = GroundTruth::new(
                &f.gt,
                &opts
                    .metrics
                    .clone()
                    .normalisation(Normalisation::Fixed(unit)),
            )?;
            let contact = (f.in_contact).then(|| {
                Point3::new(
                    f64::from(f.contact_point[0]),
                    f64::from(f.contact_point[1]),
                    f64::from(f.contact_point[2]),
                )
            });
            let m = gt_ctx.evaluate(template, contact)?;
            baseline[[row, 0]] = m.j as f32;
            baseline[[row, 1]] = m.cd_ul1_mm as f32;
            baseline[[row, 2]] = m.l_pfd as f32;
            baseline[[row, 3]] = m.l_roi.map_or(f32::NAN, |v| v as f32);
            baseline[[row, 4]] = (1.0 - m.j) as f32;
        }
    }
    let faces = Array2::from_shape_fn((first.triangles().len(), 3), |(t, c)| {
        first.triangles()[t][c] as i32
    });
    write_npy(out, "gt_vertices", &gt)?;
    write_npy(out, "gt_faces", &faces)?;
    write_npy(out, "robot_history", &robot)?;
    write_npy(out, "kinect_points", &kinect)?;
    write_npy(out, "kinect_measured", &measured)?;
    write_npy(out, "synthetic_dense", &dense)?;
    write_npy(out, "synthetic_sparse", &sparse)?;
    write_npy(out, "history_index", &history)?;
    write_npy(out, "contact_point", &contact_point)?;
    write_npy(out, "template_baseline", &baseline)?;
    write_npy(out, "log_time_ns", &log_time)?;
    write_npy(out, "sequence", &sequence)?;
    write_npy(out, "in_contact", &in_contact)?;
    write_npy(out, "selected", &sel)?;
    write_npy(out, "split", &split_code)?;
    let baselines: Vec<[f32; 5]> = (0..n)
        .filter(|&r| sel[r] == 1)
        .map(|r| std::array::from_fn(|c| baseline[[r, c]]))
        .collect();
    let entry = SourceEntry {
        file: head.path.display().to_string(),
        config_hash: head.config_hash.clone(),
        object: head.object.clone(),
        dir: rel.to_string(),
        aligned: head.aligned,
        frames_stored: n,
        frames_selected: sel.iter().filter(|s| **s == 1).count(),
        frames_by_split: counts,
        sequences: frames
            .iter()
            .map(|f| f.sequence)
            .collect::<BTreeSet<_>>()
            .into_iter()
            .collect(),
    };
    Ok((entry, baselines))
}
