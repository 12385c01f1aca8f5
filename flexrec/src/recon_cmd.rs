//! The reconstruction commands: `flexrec export dataset`, `flexrec dataset make`, `flexrec eval`
//! and `flexrec recon train`.

use anyhow::Context;
use flexrec_recon::dataset::SplitKind;
use flexrec_recon::eval::{EvalOptions, EvalReport, evaluate_files, plot_j_vs_deformation};
use flexrec_recon::export::{ExportOptions, export_dataset};
use flexrec_recon::input::Sampling;
use flexrec_recon::make::{MakeOptions, MakeStep, make_dataset};
use flexrec_recon::model::{
    ArchConfig, CloudCalibration, Decoder, InputKind, TrainConfig, TrainEvent,
};
use flexrec_recon::simset::{SimSetOptions, make_sim_dataset};
use flexrec_recon::training::{TrainOptions, TrainProgress, select_epoch, train_model};
use indicatif::{ProgressBar, ProgressStyle};
use std::path::PathBuf;

/// How the export splits frames.
#[derive(Debug, Clone, Copy, clap::ValueEnum)]
pub enum SplitArg {
    /// Per object, one validation and one test sequence (drawn with the seed).
    Sequence,
    /// The `--holdout` objects are the test set (the paper's unseen-object experiment).
    Object,
}

/// Options shared by `export dataset` and `dataset make`.
#[derive(Debug, Clone, clap::Args)]
pub struct ExportArgs {
    /// Frames of each history buffer, the current one included (the paper's N; the shipped
    /// models read 5).
    #[arg(long, default_value_t = 5, value_parser = clap::value_parser!(u32).range(1..=64))]
    pub history: u32,
    /// Points of each Kinect cloud.
    #[arg(long, default_value_t = 5000)]
    pub points: usize,
    /// How Kinect clouds are brought to that count: `voxel` (one point per occupied voxel,
    /// surplus dropped at random) or `farthest` (farthest-point sampling).
    #[arg(long, default_value = "voxel")]
    pub sampling: Sampling,
    /// How frames are split into train, validation and test.
    #[arg(long, value_enum, default_value = "sequence")]
    pub split: SplitArg,
    /// With `--split object`: the held-out objects, comma-separated.
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "foam_cylinder,plush_dice,plush_volleyball,sponge"
    )]
    pub holdout: Vec<String>,
    /// Keep frames out of contact too (default: only in-contact frames, as the paper curates).
    #[arg(long)]
    pub all_frames: bool,
    /// Seed of the split and of every random choice.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
}

impl ExportArgs {
    fn options(&self) -> ExportOptions {
        let split = match self.split {
            SplitArg::Sequence => SplitKind::Sequence,
            SplitArg::Object => SplitKind::Object {
                holdout: self.holdout.clone(),
            },
        };
        ExportOptions::new()
            .history(self.history as usize)
            .points(self.points)
            .sampling(self.sampling)
            .split(split)
            .all_frames(self.all_frames)
            .seed(self.seed)
    }
}

/// Arguments of `flexrec export`.
#[derive(Debug, clap::Args)]
pub struct ExportCmd {
    #[command(subcommand)]
    what: ExportWhat,
}

#[derive(Debug, clap::Subcommand)]
enum ExportWhat {
    /// Aligned recordings into paired training frames (one per capture-system frame, the
    /// ground-truth mesh as the label): NumPy arrays, OBJ templates and a manifest.
    Dataset(ExportDatasetArgs),
}

#[derive(Debug, clap::Args)]
struct ExportDatasetArgs {
    /// Aligned recordings (`flexrec align` output).
    #[arg(required = true)]
    files: Vec<PathBuf>,
    /// Output directory.
    #[arg(short, long)]
    out: PathBuf,
    #[command(flatten)]
    export: ExportArgs,
    /// Export recordings that are not aligned (for showing what alignment is worth; the
    /// Kinect clouds are then taken at the wrong instants).
    #[arg(long, hide = true)]
    force_unaligned: bool,
}

fn fraction_bar(message: &str) -> ProgressBar {
    let bar = ProgressBar::new(1000);
    bar.set_style(
        ProgressStyle::with_template("{msg} [{bar:40}] {percent:>3}% ({elapsed}, eta {eta})")
            .unwrap_or_else(|_| ProgressStyle::default_bar())
            .progress_chars("=> "),
    );
    bar.set_message(message.to_string());
    bar
}

fn print_export(report: &flexrec_recon::export::ExportReport) {
    let m = &report.manifest;
    println!(
        "wrote {} ({} recordings, {} objects)",
        report.dir.join("manifest.json").display(),
        m.sources.len(),
        m.objects.len()
    );
    for (part, n) in m.counts() {
        println!("  {part}: {n} frames");
    }
    println!(
        "template baseline (simulated data; the undeformed template against the ground truth, selected frames):"
    );
    println!(
        "  {:<20} {:>7} {:>8} {:>10} {:>11} {:>11} {:>8} {:>8}",
        "object", "frames", "J", "CD_UL1 mm", "L_PFD e-3", "L_ROI e-3", "d_J", "max d_J"
    );
    for (name, o) in &m.objects {
        if let Some(b) = &o.template_baseline {
            println!(
                "  {:<20} {:>7} {:>8.4} {:>10.3} {:>11.3} {:>11.3} {:>8.4} {:>8.4}",
                name,
                b.frames,
                b.j,
                b.cd_ul1_mm,
                b.l_pfd * 1e3,
                b.l_roi * 1e3,
                b.d_j,
                b.d_j_max
            );
        }
    }
}

/// `flexrec export`.
pub fn export(args: ExportCmd) -> anyhow::Result<()> {
    let ExportWhat::Dataset(a) = args.what;
    let bar = fraction_bar("export");
    let n = a.files.len();
    let report = export_dataset(
        &a.files,
        &a.out,
        &a.export.options().allow_unaligned(a.force_unaligned),
        &mut |k, _, f| {
            bar.set_message(format!("export {}/{n}", k + 1));
            bar.set_position(((k as f64 + f) / n as f64 * 1000.0) as u64);
        },
    );
    bar.finish_and_clear();
    print_export(&report?);
    Ok(())
}

/// Arguments of `flexrec dataset`.
#[derive(Debug, clap::Args)]
pub struct DatasetCmd {
    #[command(subcommand)]
    what: DatasetWhat,
}

#[derive(Debug, clap::Subcommand)]
enum DatasetWhat {
    /// Record, align and export a whole simulated dataset (resumable: finished recordings are
    /// kept).
    Make(MakeArgs),
    /// A training set straight from the simulator, no recording: many distinct contact places
    /// per object, the export's layout with the robot history and, with `--dense-points`, the
    /// dense synthetic clouds, with `--kinect-points` the Kinect clouds (only the Kinects' depth
    /// is rendered).
    Sim(SimArgs),
}

#[derive(Debug, clap::Args)]
struct SimArgs {
    /// Output directory.
    #[arg(short, long)]
    out: PathBuf,
    /// Objects: `all` or a comma-separated list.
    #[arg(long, default_value = "all", value_delimiter = ',')]
    objects: Vec<String>,
    /// The held-out (test) objects, comma-separated.
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "foam_cylinder,plush_dice,plush_volleyball,sponge"
    )]
    holdout: Vec<String>,
    /// Contact places (simulated poking sequences) per training object, validation and test
    /// places included.
    #[arg(long, default_value_t = 60)]
    places: usize,
    /// Validation places per training object.
    #[arg(long, default_value_t = 6)]
    val_places: usize,
    /// Test places per training object.
    #[arg(long, default_value_t = 6)]
    test_places: usize,
    /// Places per held-out object (all test).
    #[arg(long, default_value_t = 20)]
    unseen_places: usize,
    /// Keep every n-th in-contact capture frame of a place.
    #[arg(long, default_value_t = 3)]
    frame_stride: usize,
    /// The first world seed (place j is simulated with seed + j).
    #[arg(long, default_value_t = flexrec_recon::simset::DEFAULT_SEED)]
    seed: u64,
    /// Also write the dense synthetic clouds (5000 points sampled from each frame's simulated
    /// surface) that the `points` models read: 60 kB more per frame.
    #[arg(long)]
    dense_points: bool,
    /// Also write the Kinect clouds the `kinect` and `robot+kinect` models read: both Kinects'
    /// depth at each frame rendered by the simulator (a recorded session's rig, noise and
    /// calibration), fused, cropped and resampled to 5000 points as the export does: 60 kB more
    /// per frame, about 30 ms of rendering.
    #[arg(long, visible_alias = "kinect")]
    kinect_points: bool,
}

#[derive(Debug, clap::Args)]
struct MakeArgs {
    /// Output directory (recordings go to DIR/recordings).
    #[arg(short, long)]
    out: PathBuf,
    /// Objects: `all` or a comma-separated list.
    #[arg(long, default_value = "all", value_delimiter = ',')]
    objects: Vec<String>,
    /// Sequences per object [default: each object's own count, 4-8].
    #[arg(long)]
    sequences: Option<u32>,
    /// Record only this much lab time per object, s [default: every sequence to its end].
    #[arg(long, value_name = "SECONDS")]
    duration: Option<f64>,
    /// Keep each raw recording beside its aligned copy (which already keeps every raw time).
    #[arg(long)]
    keep_raw: bool,
    #[command(flatten)]
    export: ExportArgs,
}

/// `flexrec dataset sim`.
fn dataset_sim(a: SimArgs) -> anyhow::Result<()> {
    let objects = if a.objects.iter().any(|o| o == "all") {
        Vec::new()
    } else {
        a.objects.clone()
    };
    let opts = SimSetOptions::new()
        .objects(objects)
        .holdout(a.holdout.clone())
        .places(a.places)
        .val_places(a.val_places)
        .test_places(a.test_places)
        .unseen_places(a.unseen_places)
        .frame_stride(a.frame_stride)
        .seed(a.seed)
        .dense_points(a.dense_points)
        .kinect_points(a.kinect_points);
    let bar = fraction_bar("dataset sim");
    let started = std::time::Instant::now();
    let report = make_sim_dataset(&a.out, &opts, &mut |k, n, f| {
        bar.set_message(format!("object {}/{n}", k + 1));
        bar.set_position(((k as f64 + f) / n as f64 * 1000.0) as u64);
    });
    bar.finish_and_clear();
    let report = report?;
    let m = &report.manifest;
    println!(
        "wrote {} ({} objects)",
        report.dir.join("manifest.json").display(),
        m.objects.len()
    );
    for (part, n) in m.counts() {
        println!("  {part}: {n} frames");
    }
    println!("  distinct contact places per object:");
    for (object, n) in &m.contact_places {
        println!("    {object:<20} {n}");
    }
    println!(
        "{:.2} GB written, {:.1} min",
        report.bytes as f64 / 1e9,
        started.elapsed().as_secs_f64() / 60.0
    );
    Ok(())
}

/// `flexrec dataset`.
pub fn dataset(args: DatasetCmd) -> anyhow::Result<()> {
    let a = match args.what {
        DatasetWhat::Make(a) => a,
        DatasetWhat::Sim(a) => return dataset_sim(a),
    };
    let objects = if a.objects.iter().any(|o| o == "all") {
        Vec::new()
    } else {
        a.objects.clone()
    };
    let opts = MakeOptions::new()
        .objects(objects)
        .sequences(a.sequences)
        .duration_s(a.duration)
        .keep_raw(a.keep_raw)
        .seed(a.export.seed)
        .export(a.export.options());
    let stop = std::sync::atomic::AtomicBool::new(false);
    let bar = fraction_bar("dataset");
    let started = std::time::Instant::now();
    let report = make_dataset(
        &a.out,
        &opts,
        &crate::capture::ExeLauncher::current()?,
        &stop,
        &mut |step| match step {
            MakeStep::Record {
                object,
                index,
                count,
                fraction,
            } => {
                bar.set_message(format!("recording {object} ({}/{count})", index + 1));
                bar.set_position(((index as f64 + fraction) / count as f64 * 1000.0) as u64);
            }
            MakeStep::Kept { file } => {
                bar.suspend(|| println!("kept {}", file.display()));
            }
            MakeStep::Align { object } => bar.set_message(format!("aligning {object}")),
            MakeStep::Export {
                index,
                count,
                fraction,
            } => {
                bar.set_message(format!("exporting {}/{count}", index + 1));
                bar.set_position(((index as f64 + fraction) / count as f64 * 1000.0) as u64);
            }
        },
    );
    bar.finish_and_clear();
    let report = report?;
    print_export(&report.export);
    println!(
        "{} recordings ({} made now), {:.1} GB of recordings, {:.2} GB exported, {:.1} min",
        report.recordings.len(),
        report.recorded,
        report.recording_bytes as f64 / 1e9,
        report.dataset_bytes as f64 / 1e9,
        started.elapsed().as_secs_f64() / 60.0
    );
    Ok(())
}

/// Arguments of `flexrec eval`.
#[derive(Debug, clap::Args)]
pub struct EvalArgs {
    /// Recordings holding the predicted and the ground-truth meshes.
    #[arg(required = true)]
    files: Vec<PathBuf>,
    /// The predicted mesh topic (e.g. `/plugins/recon/mesh`).
    #[arg(long)]
    pred: String,
    /// The ground-truth mesh topic.
    #[arg(long, default_value = "/mvs/mesh")]
    gt: String,
    /// Score frames out of contact too (default: in-contact frames, as the dataset).
    #[arg(long)]
    all_frames: bool,
    /// Print the report (every frame included) as JSON.
    #[arg(long)]
    json: bool,
    /// Where the plot of J against the deformation level goes [default: FILE.eval.png beside
    /// the first file].
    #[arg(long, value_name = "OUT.png")]
    plot: Option<PathBuf>,
}

fn print_eval(report: &EvalReport) {
    println!(
        "{} against {}: {} frames ({} ground-truth frames without a prediction)",
        report.pred, report.gt, report.all.frames, report.unmatched
    );
    println!(
        "{:<20} {:>6} {:>16} {:>16} {:>18} {:>18} {:>18}",
        "object", "frames", "J", "template J", "CD_UL1 mm", "template CD mm", "L_PFD x1e3"
    );
    let row = |name: &str, s: &flexrec_recon::eval::Summary| {
        println!(
            "{:<20} {:>6} {:>7.4} ± {:<6.4} {:>7.4} ± {:<6.4} {:>8.3} ± {:<7.3} {:>8.3} ± {:<7.3} {:>8.3} ± {:<7.3}",
            name,
            s.frames,
            s.j.mean,
            s.j.std,
            s.template_j.mean,
            s.template_j.std,
            s.cd_ul1_mm.mean,
            s.cd_ul1_mm.std,
            s.template_cd_ul1_mm.mean,
            s.template_cd_ul1_mm.std,
            s.l_pfd.mean * 1e3,
            s.l_pfd.std * 1e3,
        );
    };
    for (name, s) in &report.objects {
        row(name, s);
    }
    row("all", &report.all);
    println!(
        "share of the template's gap to a perfect prediction closed: J {:.1}%, CD_UL1 {:.1}% (a perfect prediction scores J 1 and CD_UL1 {:.2} mm: the sampling floor)",
        report.all.gap_closed_j * 100.0,
        report.all.gap_closed_cd * 100.0,
        report.all.ideal_cd_ul1_mm.mean
    );
}

/// `flexrec eval`.
pub fn eval(args: EvalArgs) -> anyhow::Result<()> {
    let opts = EvalOptions::new(args.pred.clone())
        .gt(args.gt.clone())
        .all_frames(args.all_frames);
    let spinner = ProgressBar::new_spinner();
    let report = evaluate_files(&args.files, &opts, &mut |n| {
        spinner.set_message(format!("{n} frames scored"));
        spinner.tick();
    });
    spinner.finish_and_clear();
    let report = report?;
    let plot = args
        .plot
        .clone()
        .unwrap_or_else(|| args.files[0].with_extension("eval.png"));
    plot_j_vs_deformation(&report, &plot)?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        print_eval(&report);
        println!("plot: {}", plot.display());
    }
    Ok(())
}

/// Arguments of `flexrec recon`.
#[derive(Debug, clap::Args)]
pub struct ReconCmd {
    #[command(subcommand)]
    what: ReconWhat,
}

#[derive(Debug, clap::Subcommand)]
enum ReconWhat {
    /// Train a reconstruction model on an exported dataset, on the CPU.
    Train(TrainArgs),
}

#[derive(Debug, clap::Args)]
struct TrainArgs {
    /// The exported dataset (`flexrec export dataset` or `flexrec dataset make`).
    #[arg(long)]
    data: PathBuf,
    /// What the model reads: robot, points, points-sparse, kinect, robot+kinect.
    #[arg(long)]
    input: InputKind,
    /// The model file (safetensors) written after every epoch.
    #[arg(short, long)]
    out: PathBuf,
    /// Epochs.
    #[arg(long, default_value_t = 6)]
    epochs: usize,
    /// Continue from this checkpoint (parameters and optimiser state).
    #[arg(long, value_name = "MODEL.safetensors")]
    resume: Option<PathBuf>,
    /// Seed of the initial weights and the batch order.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Train on these objects only (comma-separated) [default: every object of the dataset].
    #[arg(long, value_delimiter = ',')]
    objects: Option<Vec<String>>,
    /// Stop after this many optimiser steps in all (for quick checks) [default: every epoch].
    #[arg(long)]
    max_steps: Option<usize>,
    /// Peak learning rate of the cosine schedule (AdamW) [default: 1e-3].
    #[arg(long)]
    lr: Option<f64>,
    /// Examples per optimiser step [default: 32].
    #[arg(long)]
    batch_size: Option<usize>,
    /// Threads of the loss targets and k-NN graphs (the tensor library's own threads follow
    /// RAYON_NUM_THREADS) [default: 2].
    #[arg(long)]
    threads: Option<usize>,
    /// The decoder: `local-contact` (a per-vertex displacement around the contact, robot input
    /// only), `local-cloud` (the template moved along its normals where the frame's cloud
    /// departs from a cloud of the undeformed template; points, points-sparse and kinect),
    /// `local-fusion` (the robot model's prediction moved toward the Kinect cloud where it sees
    /// the surface; robot+kinect) or `real-nvp` (the paper's flow) [default: local-contact for
    /// robot, local-cloud for points, points-sparse and kinect, local-fusion for robot+kinect].
    #[arg(long)]
    decoder: Option<Decoder>,
    /// How a cloud decoder calibrates on the undeformed template: `uniform` (sampled by area,
    /// as a dense synthetic cloud) or `kinect` (seen by the dataset's Kinects, with their
    /// noise) [default: kinect for kinect and robot+kinect, uniform otherwise].
    #[arg(long)]
    cloud_calibration: Option<CloudCalibration>,
    /// The trained local-contact robot model a local-fusion model starts from (its robot
    /// decoder is kept fixed) [default: the shipped robot model].
    #[arg(long, value_name = "ROBOT.safetensors")]
    robot_model: Option<PathBuf>,
    /// Hidden width of the local decoder's MLPs [default: 16].
    #[arg(long)]
    local_hidden: Option<usize>,
    /// AdamW's decoupled weight decay [default: 0].
    #[arg(long)]
    weight_decay: Option<f64>,
    /// Linear warm-up steps of the learning rate [default: 50].
    #[arg(long)]
    warmup_steps: Option<usize>,
}

/// `flexrec recon`.
pub fn recon(args: ReconCmd) -> anyhow::Result<()> {
    let ReconWhat::Train(a) = args.what;
    let decoder = a.decoder.unwrap_or(match a.input {
        InputKind::Robot => Decoder::LocalContact,
        InputKind::Points | InputKind::PointsSparse | InputKind::Kinect => Decoder::LocalCloud,
        InputKind::RobotKinect => Decoder::LocalFusion,
    });
    let calibration = a.cloud_calibration.unwrap_or(match a.input {
        InputKind::Kinect | InputKind::RobotKinect => CloudCalibration::Kinect,
        _ => CloudCalibration::Uniform,
    });
    let mut arch = ArchConfig::builder(a.input)
        .decoder(decoder)
        .cloud_calibration(calibration);
    // A fused model's robot decoder is the robot model's, with its sizes.
    let robot_model = if decoder == Decoder::LocalFusion {
        let path = match &a.robot_model {
            Some(p) => p.clone(),
            None => flexrec_recon::plugin::shipped_model(InputKind::Robot)?,
        };
        let info = flexrec_recon::model::read_checkpoint_info(&path)
            .with_context(|| format!("reading the robot model {}", path.display()))?;
        arch = arch
            .local_hidden(info.arch.local_hidden)
            .local_window(info.arch.local_window);
        Some(path)
    } else {
        None
    };
    if let Some(h) = a.local_hidden {
        arch = arch.local_hidden(h);
    }
    let arch = arch.build()?;
    // Every epoch's checkpoint goes to OUT.checkpoints/; OUT is the one chosen on validation.
    let checkpoints = a.out.with_extension("checkpoints");
    let mut cfg = TrainConfig::builder()
        .epochs(a.epochs)
        .seed(a.seed)
        .checkpoint_dir(checkpoints.clone());
    if let Some(r) = &a.resume {
        cfg = cfg.resume_from(r.clone());
    }
    if let Some(r) = &robot_model {
        cfg = cfg.init_local_from(r.clone());
    }
    if let Some(n) = a.max_steps {
        cfg = cfg.max_steps(n);
    }
    if let Some(lr) = a.lr {
        cfg = cfg.lr(lr);
    }
    if let Some(b) = a.batch_size {
        cfg = cfg.batch_size(b);
    }
    if let Some(t) = a.threads {
        cfg = cfg.threads(t);
    }
    if let Some(w) = a.weight_decay {
        cfg = cfg.weight_decay(w);
    }
    if let Some(w) = a.warmup_steps {
        cfg = cfg.warmup_steps(w);
    }
    let cfg = cfg.build()?;
    let bar = ProgressBar::new(1);
    bar.set_style(
        ProgressStyle::with_template(
            "epoch {msg} [{bar:30}] {pos}/{len} steps ({elapsed}, eta {eta})",
        )
        .unwrap_or_else(|_| ProgressStyle::default_bar())
        .progress_chars("=> "),
    );
    let started = std::time::Instant::now();
    let (report, metrics) = train_model(
        &a.data,
        &TrainOptions::new(arch, cfg).objects(a.objects.clone()),
        &mut |p| match p {
            TrainProgress::Model(TrainEvent::Step {
                epoch,
                step,
                steps_per_epoch,
                running_loss,
                ..
            }) => {
                bar.set_length(*steps_per_epoch as u64);
                bar.set_position(*step as u64 + 1);
                bar.set_message(format!("{} loss {running_loss:.5}", epoch + 1));
            }
            TrainProgress::Model(TrainEvent::Epoch {
                epoch,
                train_loss,
                validation,
                seconds,
                ..
            }) => bar.suspend(|| {
                println!(
                    "epoch {}: train loss {train_loss:.5}, validation loss {}, {seconds:.0} s",
                    epoch + 1,
                    validation
                        .map(|v| format!("{:.5}", v.total))
                        .unwrap_or_else(|| "none".into())
                )
            }),
            TrainProgress::Metrics(m) => bar.suspend(|| {
                println!(
                    "  validation: J {:.4} (template {:.4}), CD_UL1 {:.2} mm (template {:.2}, a perfect prediction {:.2}); gap closed: J {:.0}%, CD {:.0}%",
                    m.j,
                    m.template_j,
                    m.cd_ul1_mm,
                    m.template_cd_ul1_mm,
                    m.ideal_cd_ul1_mm,
                    100.0 * flexrec_recon::eval::gap_closed(m.j, m.template_j, 1.0),
                    100.0 * flexrec_recon::eval::gap_closed(m.cd_ul1_mm, m.template_cd_ul1_mm, m.ideal_cd_ul1_mm)
                )
            }),
            TrainProgress::Model(_) => {}
        },
    )
    .with_context(|| format!("training on {}", a.data.display()))?;
    bar.finish_and_clear();
    let last = report.last_checkpoint.as_ref().with_context(|| {
        format!(
            "training wrote no checkpoint into {}",
            checkpoints.display()
        )
    })?;
    // Model selection: the template is candidate zero, every epoch a candidate; the epoch that
    // closes the largest share of the validation J gap is kept, with its record in OUT.
    match select_epoch(&metrics) {
        Some(sel) => {
            let chosen = checkpoints.join(format!("epoch-{:04}.safetensors", sel.epoch));
            flexrec_recon::model::write_selected(&chosen, &a.out, &sel).with_context(|| {
                format!("writing {} from {}", a.out.display(), chosen.display())
            })?;
            println!(
                "wrote {} ({} parameters, {} steps, {:.1} min): epoch {} of {} kept, validation J {:.4} (template {:.4}), CD_UL1 {:.2} mm (template {:.2}); gap closed J {:.1} %, CD_UL1 {:.1} %",
                a.out.display(),
                report.parameters,
                report.steps,
                started.elapsed().as_secs_f64() / 60.0,
                sel.epoch,
                sel.candidates,
                sel.j,
                sel.template_j,
                sel.cd_ul1_mm,
                sel.template_cd_ul1_mm,
                100.0 * sel.gap_closed_j,
                100.0 * sel.gap_closed_cd
            );
            if !sel.beats_template {
                println!(
                    "warning: no epoch beats the undeformed template on validation; the file is flagged and `flexrec replay --plugin recon:{}` passes the template through",
                    a.out.display()
                );
            }
        }
        None => {
            std::fs::copy(last, &a.out)
                .with_context(|| format!("copying {} to {}", last.display(), a.out.display()))?;
            println!(
                "wrote {} ({} parameters, {} steps, {:.1} min): the last epoch, not selected (no validation frames)",
                a.out.display(),
                report.parameters,
                report.steps,
                started.elapsed().as_secs_f64() / 60.0
            );
        }
    }
    Ok(())
}
