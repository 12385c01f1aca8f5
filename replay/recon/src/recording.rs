//! What a recording says about itself before its first message: its channels, metadata and
//! attachments (flexrec writes them first), parsed into what the reconstruction needs.

use crate::input::Calibration;
use crate::mesh::Mesh;
use crate::{ReconError, Result};
use flexrec_schemas::mcap_io::{ALIGNMENT_METADATA, FileEvent, McapReader, SESSION_METADATA};
use nalgebra::Point3;
use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

/// One sequence's LTC span, from the session document.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SequenceSpan {
    /// First LTC instant, ns.
    pub start_ltc_ns: i64,
    /// Last LTC instant, ns.
    pub end_ltc_ns: i64,
}

/// The head of a recording.
#[derive(Debug, Clone)]
pub struct RecordingHead {
    /// The file.
    pub path: PathBuf,
    /// Topics of the channels declared before the first message.
    pub topics: BTreeSet<String>,
    /// Metadata records by name.
    pub metadata: BTreeMap<String, BTreeMap<String, String>>,
    /// The calibration (`calibration.json`).
    pub calibration: Calibration,
    /// The object recorded.
    pub object: String,
    /// The template mesh in the world frame (`template_<object>.obj` at the object's rest pose).
    pub template_world: Mesh,
    /// The session's `config_hash`, if recorded.
    pub config_hash: Option<String>,
    /// Whether `flexrec align` has put the Kinect streams on LTC.
    pub aligned: bool,
    /// The sequences' spans (from `session.json`), empty if the file has no document.
    pub sequences: Vec<SequenceSpan>,
}

fn input_err(path: &Path, reason: impl Into<String>) -> ReconError {
    ReconError::Input {
        what: path.display().to_string(),
        reason: reason.into(),
    }
}

/// Parses a Wavefront OBJ (`v` and triangular `f` lines; `f` indices may carry `/vt/vn`).
pub fn parse_obj(text: &str, what: &str) -> Result<Mesh> {
    let mut vertices = Vec::new();
    let mut triangles = Vec::new();
    for (n, line) in text.lines().enumerate() {
        let mut it = line.split_whitespace();
        let bad = |reason: &str| ReconError::Mesh {
            what: what.to_string(),
            reason: format!("line {}: {reason}", n + 1),
        };
        match it.next() {
            Some("v") => {
                let c: Vec<f64> = it.take(3).filter_map(|x| x.parse().ok()).collect();
                if c.len() != 3 {
                    return Err(bad("a vertex needs three numbers"));
                }
                vertices.push(Point3::new(c[0], c[1], c[2]));
            }
            Some("f") => {
                let idx: Vec<i64> = it
                    .filter_map(|x| x.split('/').next().and_then(|i| i.parse().ok()))
                    .collect();
                if idx.len() < 3 {
                    return Err(bad("a face needs three vertices"));
                }
                let resolve = |i: i64| -> Result<u32> {
                    let k = if i < 0 {
                        (vertices.len() as i64).checked_add(i)
                    } else {
                        i.checked_sub(1)
                    };
                    k.and_then(|k| u32::try_from(k).ok())
                        .ok_or_else(|| bad("a face index is out of range"))
                };
                // Fan-triangulate polygons.
                for k in 1..idx.len() - 1 {
                    triangles.push([resolve(idx[0])?, resolve(idx[k])?, resolve(idx[k + 1])?]);
                }
            }
            _ => {}
        }
    }
    Mesh::new(vertices, triangles, what.to_string())
}

/// Writes `mesh` as Wavefront OBJ.
pub fn write_obj(mesh: &Mesh, header: &str) -> String {
    use std::fmt::Write;
    let mut out = format!("# {header}\n");
    for v in mesh.vertices() {
        let _ = writeln!(out, "v {} {} {}", v.x, v.y, v.z);
    }
    for t in mesh.triangles() {
        let _ = writeln!(out, "f {} {} {}", t[0] + 1, t[1] + 1, t[2] + 1);
    }
    out
}

impl RecordingHead {
    /// Reads the head of `path`.
    pub fn read(path: &Path) -> Result<Self> {
        let reader = McapReader::open(path)?;
        let mut topics = BTreeSet::new();
        let mut metadata = BTreeMap::new();
        let mut attachments = BTreeMap::new();
        for event in reader.events()? {
            match event? {
                FileEvent::Channel(c) => {
                    topics.insert(c.topic.clone());
                }
                FileEvent::Metadata { name, values } => {
                    metadata.insert(name, values);
                }
                FileEvent::Attachment(a) => {
                    attachments.insert(a.name.clone(), a.data);
                }
                FileEvent::Message(_) => break,
                _ => {}
            }
        }
        let calibration =
            Calibration::parse(attachments.get("calibration.json").ok_or_else(|| {
                input_err(
                    path,
                    "has no calibration.json attachment (not a flexrec recording?)",
                )
            })?)
            .map_err(|e| input_err(path, e.to_string()))?;
        let session = metadata.get(SESSION_METADATA);
        let object = session
            .and_then(|m| m.get("object").cloned())
            .or_else(|| calibration.object.clone())
            .ok_or_else(|| input_err(path, "names no object (flexrec.session metadata)"))?;
        let template_name = format!("template_{object}.obj");
        let template_bytes = attachments
            .get(&template_name)
            .ok_or_else(|| input_err(path, format!("has no {template_name} attachment")))?;
        let template = parse_obj(
            &String::from_utf8_lossy(template_bytes),
            &format!("{} {template_name}", path.display()),
        )?;
        let rest = calibration.object_rest_pose;
        let template_world = template.with_vertices(
            template.vertices().iter().map(|v| rest * v).collect(),
            format!("template of {object}"),
        )?;
        let sequences = attachments
            .get("session.json")
            .and_then(|d| serde_json::from_slice::<serde_json::Value>(d).ok())
            .and_then(|doc| doc.get("sequences").and_then(|s| s.as_array()).cloned())
            .map(|seqs| {
                seqs.iter()
                    .filter_map(|s| {
                        Some(SequenceSpan {
                            start_ltc_ns: s.get("start_ltc_ns")?.as_i64()?,
                            end_ltc_ns: s.get("end_ltc_ns")?.as_i64()?,
                        })
                    })
                    .collect()
            })
            .unwrap_or_default();
        Ok(Self {
            path: path.to_path_buf(),
            topics,
            config_hash: session.and_then(|m| m.get("config_hash").cloned()),
            aligned: metadata.contains_key(ALIGNMENT_METADATA),
            metadata,
            calibration,
            object,
            template_world,
            sequences,
        })
    }

    /// The sequence an LTC instant falls in (0 when the file has no document; the nearest
    /// sequence between two).
    pub fn sequence_at(&self, ltc_ns: i64) -> u32 {
        let mut best = (0u32, i64::MAX);
        for (k, s) in self.sequences.iter().enumerate() {
            let d = if ltc_ns < s.start_ltc_ns {
                s.start_ltc_ns - ltc_ns
            } else if ltc_ns > s.end_ltc_ns {
                ltc_ns - s.end_ltc_ns
            } else {
                0
            };
            if d < best.1 {
                best = (k as u32, d);
            }
        }
        best.0
    }
}
