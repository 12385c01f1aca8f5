//! `flexrec dataset make`: records, aligns and exports a whole simulated dataset in one command.
//!
//! Per object one session of its sequences (only the machines the export needs: the robot PC
//! for the robot data, the Kinect PC, the capture system; the D405s at their smallest, since the
//! export does not read them), aligned with `flexrec align`, then everything exported. A
//! recording whose session document matches the plan, and an aligned file made from it, are not
//! made again: an interrupted run resumes where it stopped. The raw recording is removed once its
//! aligned copy is written (it keeps every raw time), unless asked to keep it.

use crate::export::{ExportOptions, ExportReport, export_dataset};
use crate::{ReconError, Result};
use flexrec_recorder::document::SessionDocument;
use flexrec_recorder::launcher::DeviceLauncher;
use flexrec_recorder::plan::{CameraSettings, SessionPlan};
use flexrec_recorder::session::{SessionOptions, run_session};
use flexrec_recorder::sim::Protocol;
use flexrec_recorder::streams::DeviceKind;
use flexrec_recorder::writer::ChunkPolicy;
use flexrec_schemas::mcap_io::{McapReader, SESSION_METADATA};
use flexrec_schemas::summary::FileSummary;
use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;

/// The LTC start of the first object's session; each object starts an hour later, so every
/// plan (and its hash) is the same from run to run.
const FIRST_LTC_START_NS: i64 = 1_767_261_600_000_000_000; // 2026-01-01T10:00:00Z

/// Options of [`make_dataset`].
#[derive(Debug, Clone, Default)]
pub struct MakeOptions {
    objects: Vec<String>,
    sequences: Option<u32>,
    seed: u64,
    duration_s: Option<f64>,
    export: ExportOptions,
    keep_raw: bool,
}

impl MakeOptions {
    /// The defaults below.
    pub fn new() -> Self {
        Self::default()
    }
    /// The objects to record. Default: all 18 of the PokeFlex table.
    pub fn objects(mut self, objects: Vec<String>) -> Self {
        self.objects = objects;
        self
    }
    /// Sequences per object. Default: each object's own count (4-8 pokes).
    pub fn sequences(mut self, n: Option<u32>) -> Self {
        self.sequences = n;
        self
    }
    /// Seed of the sessions and the export. Default: 0.
    pub fn seed(mut self, seed: u64) -> Self {
        self.seed = seed;
        self
    }
    /// Record only this much lab time per object, s. Default: every sequence to its end.
    pub fn duration_s(mut self, d: Option<f64>) -> Self {
        self.duration_s = d;
        self
    }
    /// Keep each raw recording beside its aligned copy. Default: false; the aligned file keeps
    /// every raw time (`flexrec align` never destroys them), so the raw one is only a second copy
    /// of 1-3 GB per object.
    pub fn keep_raw(mut self, keep: bool) -> Self {
        self.keep_raw = keep;
        self
    }
    /// How the dataset is exported. Default: [`ExportOptions::default`] with the seed above.
    pub fn export(mut self, export: ExportOptions) -> Self {
        self.export = export;
        self
    }
}

/// What [`make_dataset`] is doing, for progress display.
#[derive(Debug, Clone, PartialEq)]
pub enum MakeStep {
    /// Recording object `index` of `count`; `fraction` of its lab time is recorded.
    Record {
        /// The object.
        object: String,
        /// Its place.
        index: usize,
        /// Objects in all.
        count: usize,
        /// Fraction recorded.
        fraction: f64,
    },
    /// A finished recording or alignment was found and kept.
    Kept {
        /// The file.
        file: PathBuf,
    },
    /// Aligning an object's recording.
    Align {
        /// The object.
        object: String,
    },
    /// Exporting recording `index` of `count`.
    Export {
        /// Its place.
        index: usize,
        /// Recordings in all.
        count: usize,
        /// Fraction of it read.
        fraction: f64,
    },
}

/// What [`make_dataset`] made.
#[derive(Debug, Clone)]
pub struct MakeReport {
    /// The aligned recordings exported.
    pub recordings: Vec<PathBuf>,
    /// Recordings made in this run (the others were kept).
    pub recorded: usize,
    /// The export.
    pub export: ExportReport,
    /// Bytes of the recordings and the exported set.
    pub recording_bytes: u64,
    /// Bytes of the exported arrays and manifest.
    pub dataset_bytes: u64,
}

/// The plan of object `index`'s session.
pub fn object_plan(object: &str, index: usize, opts: &MakeOptions) -> SessionPlan {
    let mut plan = SessionPlan::new(object, Protocol::Poke);
    plan.seed = Some(opts.seed);
    plan.sequences = opts.sequences;
    plan.duration_s = opts.duration_s;
    plan.ltc_start_ns = Some(FIRST_LTC_START_NS + index as i64 * 3_600_000_000_000);
    // The export reads neither D405 stream: render them at their smallest, once a second.
    for cam in ["d405_0", "d405_1"] {
        plan.cameras.insert(
            cam.to_string(),
            CameraSettings {
                width: Some(16),
                height: Some(16),
                depth_width: Some(16),
                depth_height: Some(16),
                rate_hz: Some(1.0),
            },
        );
    }
    plan
}

/// The machines the export needs.
pub const MAKE_DEVICES: [DeviceKind; 3] =
    [DeviceKind::RobotPc, DeviceKind::KinectPc, DeviceKind::Mvs];

/// The `config_hash` of a finalized recording, `None` if it is absent, unfinished or foreign.
fn finished_hash(path: &Path) -> Option<String> {
    let reader = McapReader::open(path).ok()?;
    let summary = FileSummary::read(&reader, |_| {}).ok()?;
    if !summary.finalized {
        return None;
    }
    summary
        .metadata
        .get(SESSION_METADATA)
        .and_then(|m| m.get("config_hash").cloned())
}

fn io(path: &Path, e: std::io::Error) -> ReconError {
    ReconError::Io {
        path: path.to_path_buf(),
        source: e,
    }
}

/// Records, aligns and exports the dataset into `dir` (`dir/recordings/` keeps the sessions).
pub fn make_dataset(
    dir: &Path,
    opts: &MakeOptions,
    launcher: &dyn DeviceLauncher,
    stop: &AtomicBool,
    progress: &mut (dyn FnMut(MakeStep) + Send),
) -> Result<MakeReport> {
    let objects: Vec<String> = if opts.objects.is_empty() {
        flexrec_recorder::sim::objects::all_objects()
            .into_iter()
            .map(|o| o.name)
            .collect()
    } else {
        opts.objects.clone()
    };
    let rec_dir = dir.join("recordings");
    std::fs::create_dir_all(&rec_dir).map_err(|e| io(&rec_dir, e))?;
    let mut aligned_files = Vec::new();
    let mut recorded = 0;
    let count = objects.len();
    for (index, object) in objects.iter().enumerate() {
        let plan = object_plan(object, index, opts);
        let (doc, worlds) =
            SessionDocument::resolve(&plan, &MAKE_DEVICES, ChunkPolicy::default(), 0)?;
        let hash = doc.config_hash();
        let raw = rec_dir.join(format!("{object}.mcap"));
        let aligned = rec_dir.join(format!("{object}.aligned.mcap"));
        if finished_hash(&aligned).as_deref() == Some(hash.as_str()) {
            progress(MakeStep::Kept {
                file: aligned.clone(),
            });
            aligned_files.push(aligned);
            continue;
        }
        if finished_hash(&raw).as_deref() == Some(hash.as_str()) {
            progress(MakeStep::Kept { file: raw.clone() });
        } else {
            let partial = rec_dir.join(format!("{object}.recording.mcap"));
            let start = doc.plan.ltc_start_ns();
            let span = (doc.end_ltc_ns - start).max(1) as f64;
            let options = SessionOptions::new(doc.clone(), &partial).realtime(false);
            let report = run_session(&options, &worlds, launcher, stop, |stats| {
                if let Some(t) = stats.last_log_time_ns {
                    progress(MakeStep::Record {
                        object: object.clone(),
                        index,
                        count,
                        fraction: ((t - start) as f64 / span).clamp(0.0, 1.0),
                    });
                }
            })?;
            if report.record.interrupted {
                return Err(ReconError::Input {
                    what: partial.display().to_string(),
                    reason: "interrupted; run the same command again to resume".into(),
                });
            }
            if let Some((device, status)) = report.failed_devices.first() {
                return Err(ReconError::Input {
                    what: partial.display().to_string(),
                    reason: format!(
                        "device {device} failed ({status}); the recording is incomplete"
                    ),
                });
            }
            std::fs::rename(&partial, &raw).map_err(|e| io(&raw, e))?;
            recorded += 1;
        }
        progress(MakeStep::Align {
            object: object.clone(),
        });
        let fit = flexrec_sync::align::FitOptions::default();
        let analysis = flexrec_sync::align::analyze(&raw, &fit).map_err(|e| ReconError::Input {
            what: raw.display().to_string(),
            reason: format!("alignment failed: {e}"),
        })?;
        let report = flexrec_sync::align::AlignmentReport::from_analysis(&analysis);
        let partial = rec_dir.join(format!("{object}.aligning.mcap"));
        flexrec_sync::align::rewrite(
            &raw,
            &partial,
            &analysis.fit,
            &analysis.cameras,
            &report.metadata(),
        )
        .map_err(|e| ReconError::Input {
            what: partial.display().to_string(),
            reason: format!("writing the aligned file: {e}"),
        })?;
        std::fs::rename(&partial, &aligned).map_err(|e| io(&aligned, e))?;
        if !opts.keep_raw {
            std::fs::remove_file(&raw).map_err(|e| io(&raw, e))?;
        }
        aligned_files.push(aligned);
    }
    let export_opts = opts.export.clone().seed(opts.seed);
    let n = aligned_files.len();
    let export = export_dataset(
        &aligned_files,
        dir,
        &export_opts,
        &mut |index, _, fraction| {
            progress(MakeStep::Export {
                index,
                count: n,
                fraction,
            })
        },
    )?;
    Ok(MakeReport {
        recording_bytes: dir_bytes(&rec_dir),
        dataset_bytes: dir_bytes(dir).saturating_sub(dir_bytes(&rec_dir)),
        recordings: aligned_files,
        recorded,
        export,
    })
}

fn dir_bytes(dir: &Path) -> u64 {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return 0;
    };
    entries
        .flatten()
        .map(|e| {
            let p = e.path();
            if p.is_dir() {
                dir_bytes(&p)
            } else {
                e.metadata().map(|m| m.len()).unwrap_or(0)
            }
        })
        .sum()
}
