//! Integration tests of the reconstruction model: training lowers the loss, checkpoints
//! round-trip and resume, predictions are valid meshes, bad checkpoints are refused.

use std::path::{Path, PathBuf};
use std::sync::{Arc, OnceLock};

use flexrec_recon::ReconError;
use flexrec_recon::model::{
    ArchConfig, Example, InferenceOptions, InputKind, Reconstructor, Template, TrainConfig,
    TrainEvent, TrainReport, read_checkpoint_info, robot_layout, synthetic, train,
};

const RADII: [f64; 3] = [0.08, 0.07, 0.05];

fn tiny_arch(kind: InputKind) -> ArchConfig {
    super::tiny_arch(kind, 4, 150)
}

fn tiny_config(dir: &Path) -> TrainConfig {
    TrainConfig::builder()
        .epochs(8)
        .batch_size(8)
        .lr(5e-3)
        .warmup_steps(2)
        .loss_samples(300)
        .gt_samples(300)
        .seed(7)
        .checkpoint_dir(dir)
        .build()
        .unwrap()
}

fn data(kind: InputKind, n: usize, seed: u64) -> (Arc<Template>, Vec<Example>) {
    let template = synthetic::ellipsoid_template("egg", RADII, 3).unwrap();
    let exs = synthetic::examples(&template, RADII, 3, kind, n, 60, seed);
    (template, exs)
}

struct Trained {
    dir: tempfile::TempDir,
    report: TrainReport,
    template: Arc<Template>,
    val: Vec<Example>,
    validation_meshes: usize,
}

/// One tiny `robot` model, trained once for the tests that need it.
fn trained() -> &'static Trained {
    static T: OnceLock<Trained> = OnceLock::new();
    T.get_or_init(|| {
        let dir = tempfile::tempdir().unwrap();
        let (template, train_set) = data(InputKind::Robot, 32, 1);
        let val = synthetic::examples(&template, RADII, 3, InputKind::Robot, 6, 0, 2);
        let mut validation_meshes = 0;
        let report = train(
            &tiny_arch(InputKind::Robot),
            &tiny_config(dir.path()),
            &train_set,
            &val,
            &mut |e| {
                if let TrainEvent::Validation { predictions, .. } = e {
                    validation_meshes += predictions.len();
                    for p in predictions {
                        assert_eq!(p.mesh.triangles, template.mesh().triangles);
                    }
                }
            },
        )
        .unwrap();
        Trained {
            dir,
            report,
            template,
            val,
            validation_meshes,
        }
    })
}

fn mean(v: &[f64]) -> f64 {
    v.iter().sum::<f64>() / v.len() as f64
}

#[test]
fn training_lowers_the_loss_and_checkpoints_every_epoch() {
    let t = trained();
    let l = &t.report.step_losses;
    assert_eq!(l.len(), 8 * 4);
    let (first, last) = (mean(&l[..4]), mean(&l[l.len() - 4..]));
    assert!(last < 0.7 * first, "loss {first} -> {last}");
    let v = &t.report.epoch_validation;
    assert!(
        v.last().unwrap().total < 0.95 * v[0].total,
        "validation {v:?}"
    );
    assert_eq!(t.validation_meshes, 8 * t.val.len());
    for epoch in 1..=8 {
        let p = t.dir.path().join(format!("epoch-{epoch:04}.safetensors"));
        let info = read_checkpoint_info(&p).unwrap();
        assert_eq!(info.epoch, epoch);
        assert_eq!(info.arch, tiny_arch(InputKind::Robot));
        assert_eq!(info.seed, 7);
    }
}

#[test]
fn checkpoint_round_trips_and_predictions_are_valid_meshes() {
    let t = trained();
    let path = t.report.last_checkpoint.clone().unwrap();
    let a = Reconstructor::load(&path, Some(InputKind::Robot)).unwrap();
    let b = Reconstructor::load(&path, None).unwrap();
    let (oa, ob) = (a.prepare(&t.template), b.prepare(&t.template));
    let ex = &t.val[0];
    let ma = a.predict_mesh(&oa, &ex.history).unwrap();
    assert_eq!(ma, b.predict_mesh(&ob, &ex.history).unwrap());
    // The trained model moves the template.
    let moved = ma
        .vertices
        .iter()
        .zip(&t.template.mesh().vertices)
        .map(|(p, q)| (p - q).norm())
        .fold(0.0, f64::max);
    assert!(moved > 1e-4, "max displacement {moved}");
    // Extreme inputs still give the template's faces and finite vertices.
    let mut h = ex.history.clone();
    let robot = h.robot.as_mut().unwrap();
    for (k, step) in robot.iter_mut().enumerate() {
        for j in 0..3 {
            step[robot_layout::FORCE + j] = if k % 2 == 0 { 1e7 } else { -1e7 };
            step[robot_layout::CONTACT_POINT + j] = 1e5;
        }
    }
    for opts in [
        a.options(),
        InferenceOptions::builder()
            .threads(2)
            .flow_on_full(true)
            .build(),
    ] {
        let m = a.clone().with_options(opts);
        let mesh = m.predict_mesh(&oa, &h).unwrap();
        assert_eq!(mesh.triangles, t.template.mesh().triangles);
        assert_eq!(mesh.vertices.len(), t.template.mesh().vertices.len());
        assert!(
            mesh.vertices
                .iter()
                .all(|v| v.iter().all(|c| c.is_finite()))
        );
    }
}

#[test]
fn training_is_deterministic_and_resume_continues_the_run() {
    let (_, train_set) = data(InputKind::Points, 16, 3);
    let arch = tiny_arch(InputKind::Points);
    let run = |dir: &Path, max_steps: usize, resume: Option<PathBuf>| {
        let mut b = TrainConfig::builder()
            .epochs(3)
            .max_steps(max_steps)
            .batch_size(8)
            .lr(5e-3)
            .warmup_steps(1)
            .loss_samples(200)
            .gt_samples(200)
            .seed(11)
            .checkpoint_dir(dir);
        if let Some(r) = resume {
            b = b.resume_from(r);
        }
        train(&arch, &b.build().unwrap(), &train_set, &[], &mut |_| {}).unwrap()
    };
    let (d1, d2) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let full = run(d1.path(), 0, None);
    let again = run(d2.path(), 0, None);
    assert_eq!(full.step_losses.len(), 6);
    assert_eq!(full.step_losses, again.step_losses);
    // Stop after two epochs, then resume: parameters, AdamW moments and the step counter come
    // back, so the third epoch repeats the uninterrupted run's exactly.
    let d3 = tempfile::tempdir().unwrap();
    let first = run(d3.path(), 4, None);
    assert_eq!((first.epochs, first.steps), (2, 4));
    assert_eq!(first.step_losses, full.step_losses[..4]);
    let resumed = run(d3.path(), 0, first.last_checkpoint.clone());
    assert_eq!((resumed.epochs, resumed.steps), (3, 6));
    assert_eq!(resumed.step_losses, full.step_losses[4..]);
}

/// Rewrites one metadata entry of a safetensors file.
fn with_metadata(src: &Path, dst: &Path, key: &str, value: &str) {
    let bytes = std::fs::read(src).unwrap();
    let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let mut header: serde_json::Value = serde_json::from_slice(&bytes[8..8 + n]).unwrap();
    header["__metadata__"][key] = serde_json::Value::String(value.into());
    let mut h = serde_json::to_vec(&header).unwrap();
    while !h.len().is_multiple_of(8) {
        h.push(b' ');
    }
    let mut out = (h.len() as u64).to_le_bytes().to_vec();
    out.extend_from_slice(&h);
    out.extend_from_slice(&bytes[8 + n..]);
    std::fs::write(dst, out).unwrap();
}

fn refused(path: &Path, kind: Option<InputKind>) -> String {
    let err = Reconstructor::load(path, kind).unwrap_err();
    assert!(matches!(err, ReconError::Checkpoint { .. }), "{err:?}");
    let msg = err.to_string();
    assert!(msg.contains(&path.display().to_string()), "{msg}");
    msg
}

#[test]
fn bad_checkpoints_are_refused_with_the_file_and_the_expectation() {
    let t = trained();
    let good = t.report.last_checkpoint.clone().unwrap();
    let dir = tempfile::tempdir().unwrap();

    let msg = refused(&good, Some(InputKind::Points));
    assert!(
        msg.contains("expected input kind points") && msg.contains("found input kind robot"),
        "{msg}"
    );

    let v = dir.path().join("version.safetensors");
    with_metadata(&good, &v, "format_version", "999");
    let msg = refused(&v, None);
    assert!(
        msg.contains("expected format_version 1") && msg.contains("999"),
        "{msg}"
    );

    let k = dir.path().join("kind.safetensors");
    with_metadata(&good, &k, "input_kind", "kinect");
    let msg = refused(&k, None);
    assert!(msg.contains("kinect"), "{msg}");

    let s = dir.path().join("shape.safetensors");
    let mut arch = tiny_arch(InputKind::Robot);
    arch.flow_hidden = 32;
    with_metadata(&good, &s, "arch", &serde_json::to_string(&arch).unwrap());
    let msg = refused(&s, Some(InputKind::Robot));
    assert!(msg.contains("of shape [32"), "{msg}");

    let bytes = std::fs::read(&good).unwrap();
    let c = dir.path().join("truncated.safetensors");
    std::fs::write(&c, &bytes[..bytes.len() / 2]).unwrap();
    let msg = refused(&c, None);
    assert!(msg.contains("expected a safetensors file"), "{msg}");

    let g = dir.path().join("garbage.safetensors");
    std::fs::write(&g, b"definitely not a checkpoint").unwrap();
    refused(&g, None);

    // Resuming with another architecture is refused too.
    let (_, exs) = data(InputKind::Robot, 4, 9);
    let cfg = TrainConfig::builder()
        .epochs(20)
        .resume_from(&good)
        .build()
        .unwrap();
    let err = train(&arch, &cfg, &exs, &[], &mut |_| {}).unwrap_err();
    assert!(err.to_string().contains("architecture"), "{err}");
}

#[test]
fn input_kind_names_are_stable() {
    for k in InputKind::ALL {
        assert_eq!(k.name().parse::<InputKind>().unwrap(), k);
    }
    assert_eq!(InputKind::RobotKinect.name(), "robot+kinect");
    assert_eq!(InputKind::PointsSparse.name(), "points-sparse");
    assert!("lidar".parse::<InputKind>().is_err());
}

#[test]
fn missing_inputs_are_reported() {
    let (template, mut exs) = data(InputKind::Robot, 2, 4);
    exs[1].history.robot = None;
    let dir = tempfile::tempdir().unwrap();
    let err = train(
        &tiny_arch(InputKind::Robot),
        &tiny_config(dir.path()),
        &exs,
        &[],
        &mut |_| {},
    )
    .unwrap_err();
    assert!(err.to_string().contains("training example 1"), "{err}");
    let m = Reconstructor::untrained(&tiny_arch(InputKind::Kinect), 1).unwrap();
    let obj = m.prepare(&template);
    assert!(m.predict(&obj, &exs[0].history).is_err());
}
