//! The exported dataset: its manifest (`manifest.json`), the split, and a loader that reads an
//! exported directory back (for training here, and as the reference of what Python code reads).

use crate::input::Sampling;
use crate::{ReconError, Result};
use rand::SeedableRng;
use rand::seq::SliceRandom;
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, BTreeSet};

/// The manifest's format; the loader refuses any other.
pub const DATASET_FORMAT: &str = "flexrec-dataset/1";

/// How frames are split into train, validation and test.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", tag = "kind")]
pub enum SplitKind {
    /// Per object, one sequence for validation and one for test (drawn with the seed), the rest
    /// for training (objects with two sequences: one for validation; with one: training only).
    Sequence,
    /// The named objects are held out for test (all their sequences: the paper's unseen-object
    /// experiment); every other object is split by sequence as [`SplitKind::Sequence`] does, so
    /// the test part holds the unseen objects and the held-out sequences of the others.
    Object {
        /// The held-out objects.
        holdout: Vec<String>,
    },
}

/// Which part of the split a frame belongs to.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Part {
    /// Training.
    Train,
    /// Validation (per-epoch metrics).
    Val,
    /// Test (held-out sequences or objects).
    Test,
}

impl Part {
    /// The code stored in `split.npy`: 0 train, 1 validation, 2 test.
    pub fn code(self) -> u8 {
        match self {
            Part::Train => 0,
            Part::Val => 1,
            Part::Test => 2,
        }
    }
    /// The part of a `split.npy` code.
    pub fn from_code(c: u8) -> Option<Part> {
        match c {
            0 => Some(Part::Train),
            1 => Some(Part::Val),
            2 => Some(Part::Test),
            _ => None,
        }
    }
    /// `train`, `val` or `test`.
    pub fn name(self) -> &'static str {
        match self {
            Part::Train => "train",
            Part::Val => "val",
            Part::Test => "test",
        }
    }
}

/// A sequence of one recording: `(source index, sequence index)`.
pub type SequenceKey = (usize, u32);

/// The split of a dataset: every sequence's part.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Split {
    /// How it was made.
    pub kind: SplitKind,
    /// The seed that drew the held-out sequences.
    pub seed: u64,
    /// Per object, the sequences of each part as `[source, sequence]` pairs.
    pub objects: BTreeMap<String, BTreeMap<Part, Vec<SequenceKey>>>,
}

impl Split {
    /// Assigns every `(object, source, sequence)`.
    pub fn assign(
        kind: &SplitKind,
        sequences: Vec<(String, usize, u32)>,
        seed: u64,
    ) -> Result<Self> {
        let mut by_object: BTreeMap<String, Vec<SequenceKey>> = BTreeMap::new();
        for (o, s, q) in sequences {
            by_object.entry(o).or_default().push((s, q));
        }
        if let SplitKind::Object { holdout } = kind {
            for h in holdout {
                if !by_object.contains_key(h) {
                    return Err(ReconError::Input {
                        what: "--holdout".into(),
                        reason: format!(
                            "object `{h}` is in none of the recordings (they hold {})",
                            by_object.keys().cloned().collect::<Vec<_>>().join(", ")
                        ),
                    });
                }
            }
        }
        let mut objects = BTreeMap::new();
        for (object, mut seqs) in by_object {
            seqs.sort();
            seqs.dedup();
            let mut parts: BTreeMap<Part, Vec<SequenceKey>> = BTreeMap::new();
            let held = matches!(kind, SplitKind::Object { holdout } if holdout.contains(&object));
            if held {
                parts.insert(Part::Test, seqs);
            } else {
                // The same object always draws the same sequences for the same seed.
                let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(
                    seed ^ flexrec_base::rng::mix64(
                        object
                            .bytes()
                            .fold(0u64, |h, b| h.wrapping_mul(131).wrapping_add(u64::from(b))),
                    ),
                );
                let mut order = seqs.clone();
                order.shuffle(&mut rng);
                let (val, test) = match order.len() {
                    0 | 1 => (None, None),
                    2 => (Some(order[0]), None),
                    _ => (Some(order[0]), Some(order[1])),
                };
                for s in seqs {
                    let part = if Some(s) == val {
                        Part::Val
                    } else if Some(s) == test {
                        Part::Test
                    } else {
                        Part::Train
                    };
                    parts.entry(part).or_default().push(s);
                }
            }
            objects.insert(object, parts);
        }
        Ok(Self {
            kind: kind.clone(),
            seed,
            objects,
        })
    }

    /// The part of sequence `sequence` of source `source` of `object` (train if unknown).
    pub fn of(&self, object: &str, source: usize, sequence: u32) -> Part {
        self.objects
            .get(object)
            .and_then(|parts| {
                parts
                    .iter()
                    .find(|(_, seqs)| seqs.contains(&(source, sequence)))
                    .map(|(p, _)| *p)
            })
            .unwrap_or(Part::Train)
    }
}

/// One object of the dataset.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ObjectEntry {
    /// Its template, world frame, relative to the dataset directory (OBJ).
    pub template: String,
    /// Template vertices.
    pub vertices: usize,
    /// Template triangles.
    pub triangles: usize,
    /// Centre of the unit-cube normalisation (the template's bounding-box centre), m.
    pub unit_cube_center_m: [f64; 3],
    /// Scale of the unit-cube normalisation (the template's largest extent), m.
    pub unit_cube_scale_m: f64,
    /// The template baseline over the object's selected frames.
    pub template_baseline: Option<BaselineSummary>,
}

/// Means of the template baseline over frames: the undeformed template against the ground truth.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct BaselineSummary {
    /// Frames.
    pub frames: usize,
    /// Mean `J`.
    pub j: f64,
    /// Mean `CD_UL1`, mm.
    pub cd_ul1_mm: f64,
    /// Mean `L_PFD` (unit cube).
    pub l_pfd: f64,
    /// Mean `L_ROI` (unit cube; frames in contact).
    pub l_roi: f64,
    /// Mean deformation level `d_J = 1 - J`.
    pub d_j: f64,
    /// Largest deformation level.
    pub d_j_max: f64,
}

impl BaselineSummary {
    /// The summary of rows `[J, CD_UL1 mm, L_PFD, L_ROI, d_J]` (NaN entries skipped).
    pub fn of(rows: &[[f32; 5]]) -> Self {
        let mean = |c: usize| {
            let v: Vec<f64> = rows
                .iter()
                .map(|r| f64::from(r[c]))
                .filter(|x| x.is_finite())
                .collect();
            v.iter().sum::<f64>() / v.len().max(1) as f64
        };
        Self {
            frames: rows.len(),
            j: mean(0),
            cd_ul1_mm: mean(1),
            l_pfd: mean(2),
            l_roi: mean(3),
            d_j: mean(4),
            d_j_max: rows
                .iter()
                .map(|r| f64::from(r[4]))
                .filter(|x| x.is_finite())
                .fold(0.0, f64::max),
        }
    }
}

/// One exported recording.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SourceEntry {
    /// The recording it came from.
    pub file: String,
    /// Its session's `config_hash`.
    pub config_hash: Option<String>,
    /// Its object.
    pub object: String,
    /// Its arrays' directory, relative to the dataset directory.
    pub dir: String,
    /// Whether it was aligned (an export refuses unaligned files unless forced).
    pub aligned: bool,
    /// Rows of its arrays: the selected frames and the frames of their histories.
    pub frames_stored: usize,
    /// Frames the dataset uses (`selected.npy` = 1).
    pub frames_selected: usize,
    /// Selected frames per part.
    pub frames_by_split: BTreeMap<String, usize>,
    /// Its sequence indices.
    pub sequences: Vec<u32>,
}

/// One array of every source directory.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ArraySpec {
    /// `<name>.npy`.
    pub file: String,
    /// NumPy dtype, e.g. `float32`.
    pub dtype: String,
    /// Shape; `F` is the source's `frames_stored`, `V` its ground-truth vertex count, `T` its
    /// triangle count.
    pub shape: Vec<String>,
    /// Unit.
    pub unit: String,
    /// What it holds.
    pub description: String,
}

impl ArraySpec {
    fn new(file: &str, dtype: &str, shape: &[&str], unit: &str, description: &str) -> Self {
        Self {
            file: format!("{file}.npy"),
            dtype: dtype.into(),
            shape: shape.iter().map(|s| s.to_string()).collect(),
            unit: unit.into(),
            description: description.into(),
        }
    }

    /// The arrays of a source directory, with Kinect clouds of `points` points and histories of
    /// `history` frames.
    pub fn catalogue(points: usize, history: usize) -> BTreeMap<String, ArraySpec> {
        let p = points.to_string();
        let h = history.to_string();
        let r = crate::input::ROBOT_FEATURES.to_string();
        let d = crate::input::DENSE_POINTS.to_string();
        let s = crate::input::SPARSE_POINTS.to_string();
        [
            ArraySpec::new("gt_vertices", "float32", &["F", "V", "3"], "m, world frame", "ground-truth mesh vertices (/mvs/mesh), one mesh per capture-system frame"),
            ArraySpec::new("gt_faces", "int32", &["T", "3"], "vertex index", "ground-truth triangles (one topology per recording)"),
            ArraySpec::new("robot_history", "float32", &["F", &h, &r], "N, N m, m, quaternion xyzw, flag, m (world frame)", "per history step, oldest first, the last the frame itself: force, torque, end-effector position, orientation, contact flag, contact point (zeros out of contact), interpolated at the frame instants"),
            ArraySpec::new("history_index", "int32", &["F", &h], "row", "the rows of the frame's history, oldest first, ending with the frame itself (the clouds of earlier steps)"),
            ArraySpec::new("kinect_points", "float32", &["F", &p, "3"], "m, world frame", "both Kinects' depth at the frame instant, deprojected (undistorted), fused, cropped to the workspace box and resampled to a fixed count (repeats when fewer were measured)"),
            ArraySpec::new("kinect_measured", "int32", &["F"], "points", "Kinect points inside the workspace before resampling"),
            ArraySpec::new("synthetic_dense", "float32", &["F", &d, "3"], "m, world frame", "points sampled uniformly by area from the ground-truth surface"),
            ArraySpec::new("synthetic_sparse", "float32", &["F", &s, "3"], "m, world frame", "points sampled uniformly by area from the ground-truth surface"),
            ArraySpec::new("contact_point", "float32", &["F", "3"], "m, world frame", "the stick's contact point (zeros out of contact)"),
            ArraySpec::new("template_baseline", "float32", &["F", "5"], "J, mm, unit cube, unit cube, 1", "metrics of the undeformed template against the ground truth: J, CD_UL1 (mm), L_PFD, L_ROI (unit-cube scale), d_J = 1 - J; NaN for frames not selected"),
            ArraySpec::new("log_time_ns", "int64", &["F"], "ns since the Unix epoch, LTC timebase", "the frame's capture instant"),
            ArraySpec::new("sequence", "int32", &["F"], "index", "the session sequence the frame belongs to"),
            ArraySpec::new("in_contact", "uint8", &["F"], "flag", "1 when the stick touches the object"),
            ArraySpec::new("selected", "uint8", &["F"], "flag", "1 for the frames of the dataset (the others are only in histories)"),
            ArraySpec::new("split", "uint8", &["F"], "0 train, 1 val, 2 test", "the frame's part of the split"),
        ]
        .into_iter()
        .map(|a| (a.file.trim_end_matches(".npy").to_string(), a))
        .collect()
    }
}

/// `manifest.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    /// [`DATASET_FORMAT`].
    pub format: String,
    /// The software that wrote it.
    pub created_by: String,
    /// History length N.
    pub history: usize,
    /// Robot features per step.
    pub robot_features: usize,
    /// Points of a Kinect cloud.
    pub kinect_points: usize,
    /// How Kinect clouds were resampled.
    pub kinect_sampling: Sampling,
    /// Points of a dense synthetic cloud.
    pub dense_points: usize,
    /// Points of a sparse synthetic cloud.
    pub sparse_points: usize,
    /// Whether out-of-contact frames were kept.
    pub all_frames: bool,
    /// The seed of every random choice.
    pub seed: u64,
    /// The split.
    pub split: Split,
    /// The objects.
    pub objects: BTreeMap<String, ObjectEntry>,
    /// The recordings.
    pub sources: Vec<SourceEntry>,
    /// The arrays of every source directory.
    pub arrays: BTreeMap<String, ArraySpec>,
    /// The first recording's calibration (every camera's parameters; null for a simulated
    /// robot set).
    pub calibration: serde_json::Value,
    /// Per object, the number of distinct contact places (rest contact and poke direction) its
    /// frames come from. Manifests from before it have none.
    #[serde(default)]
    pub contact_places: BTreeMap<String, usize>,
    /// How a set made without recordings was generated (`flexrec dataset sim`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub generator: Option<serde_json::Value>,
}

impl Manifest {
    /// Reads `DIR/manifest.json`, refusing another format.
    pub fn read(dir: &std::path::Path) -> Result<Self> {
        let path = dir.join("manifest.json");
        let bytes = std::fs::read(&path).map_err(|e| ReconError::Io {
            path: path.clone(),
            source: e,
        })?;
        let m: Manifest = serde_json::from_slice(&bytes).map_err(|e| ReconError::Input {
            what: path.display().to_string(),
            reason: e.to_string(),
        })?;
        if m.format != DATASET_FORMAT {
            return Err(ReconError::Input {
                what: path.display().to_string(),
                reason: format!(
                    "format {:?}, this flexrec reads {DATASET_FORMAT:?}",
                    m.format
                ),
            });
        }
        Ok(m)
    }

    /// Selected frames per part over every source.
    pub fn counts(&self) -> BTreeMap<String, usize> {
        let mut out = BTreeMap::new();
        for s in &self.sources {
            for (k, v) in &s.frames_by_split {
                *out.entry(k.clone()).or_default() += v;
            }
        }
        out
    }

    /// Whether the source directories hold the array `name` (`gt_vertices`, `kinect_points`,
    /// ...): a simulated robot set has no clouds.
    pub fn has_array(&self, name: &str) -> bool {
        self.arrays.contains_key(name)
    }

    /// The objects of one part.
    pub fn objects_in(&self, part: Part) -> BTreeSet<String> {
        self.split
            .objects
            .iter()
            .filter(|(_, parts)| parts.get(&part).is_some_and(|s| !s.is_empty()))
            .map(|(o, _)| o.clone())
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn seqs(n: &[(&str, u32)]) -> Vec<(String, usize, u32)> {
        n.iter()
            .flat_map(|(o, k)| (0..*k).map(move |s| (o.to_string(), 0, s)))
            .collect()
    }

    #[test]
    fn sequence_split_holds_out_one_validation_and_one_test_sequence_per_object() {
        let s = Split::assign(
            &SplitKind::Sequence,
            seqs(&[("sponge", 6), ("foam_dice", 2), ("pillow", 1)]),
            3,
        )
        .expect("split");
        let sponge = &s.objects["sponge"];
        assert_eq!(sponge[&Part::Val].len(), 1);
        assert_eq!(sponge[&Part::Test].len(), 1);
        assert_eq!(sponge[&Part::Train].len(), 4);
        assert_eq!(s.objects["foam_dice"][&Part::Val].len(), 1);
        assert_eq!(s.objects["pillow"][&Part::Train].len(), 1);
        // Reproducible for the seed.
        let again = Split::assign(
            &SplitKind::Sequence,
            seqs(&[("sponge", 6), ("foam_dice", 2), ("pillow", 1)]),
            3,
        )
        .expect("split");
        assert_eq!(again, s);
    }

    #[test]
    fn object_split_holds_out_the_named_objects_and_refuses_unknown_ones() {
        let kind = SplitKind::Object {
            holdout: vec!["sponge".into()],
        };
        let s = Split::assign(&kind, seqs(&[("sponge", 4), ("foam_dice", 4)]), 0).expect("split");
        assert_eq!(s.objects["sponge"][&Part::Test].len(), 4);
        assert!(!s.objects["sponge"].contains_key(&Part::Train));
        // The others keep a held-out test sequence of their own.
        assert_eq!(s.objects["foam_dice"][&Part::Test].len(), 1);
        assert_eq!(s.objects["foam_dice"][&Part::Val].len(), 1);
        assert_eq!(s.of("sponge", 0, 2), Part::Test);
        let bad = SplitKind::Object {
            holdout: vec!["teapot".into()],
        };
        let e = Split::assign(&bad, seqs(&[("sponge", 4)]), 0).expect_err("refused");
        assert!(e.to_string().contains("teapot"), "{e}");
    }
}
