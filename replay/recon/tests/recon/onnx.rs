//! ONNX models as reconstruction plugins: flexrec's own models exported with
//! `tests/python/export_onnx.py` give the fast path's vertices through ONNX Runtime, lab-style
//! models see the contract's inputs, and files that break the contract are refused naming the
//! file.
//!
//! These tests need flexrec's Python virtualenv (`bash .ci/setup`): they fail, saying so, when
//! it is missing.

use std::ffi::OsString;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::{Arc, OnceLock};

use flexrec_recon::ReconError;
use flexrec_recon::model::{
    ArchConfig, Cloud, Example, History, InputKind, Reconstructor, Template, TrainConfig,
    robot_layout, synthetic, train,
};
use flexrec_recon::onnx::{ONNXRUNTIME_VERSION, OnnxModel, find_runtime_library_with};
use nalgebra::Point3;

const RADII_A: [f64; 3] = [0.08, 0.07, 0.05];
const RADII_B: [f64; 3] = [0.05, 0.09, 0.065];

use flexrec_integration::{repo_file, venv, venv_tool};

/// The virtualenv's Python (the shared harness fails the test with the fix when it is missing).
fn python() -> PathBuf {
    venv_tool("python3")
}

fn script(name: &str) -> PathBuf {
    repo_file(&format!("tests/python/{name}"))
}

/// Runs a script of `tests/python` with the virtualenv's Python; returns its exit status
/// success and its standard error.
fn run_script(name: &str, args: &[&Path]) -> (bool, String) {
    let out = Command::new(python())
        .arg(script(name))
        .args(args)
        .output()
        .unwrap_or_else(|e| panic!("running {name}: {e}"));
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

fn run_ok(name: &str, args: &[&Path]) {
    let (ok, err) = run_script(name, args);
    assert!(ok, "{name} {args:?} failed:\n{err}");
}

fn tiny_arch(kind: InputKind, decimate_to: usize) -> ArchConfig {
    super::tiny_arch(kind, 6, decimate_to)
}

/// A model trained a few steps on the synthetic set of template A (`epochs` of 3 steps),
/// saved as a checkpoint in `dir`.
fn trained_checkpoint(dir: &Path, kind: InputKind, decimate_to: usize, epochs: usize) -> PathBuf {
    let template = synthetic::ellipsoid_template("egg", RADII_A, 3).unwrap();
    let exs = synthetic::examples(&template, RADII_A, 3, kind, 24, 60, 1);
    let cfg = TrainConfig::builder()
        .epochs(epochs)
        .batch_size(8)
        .lr(1e-2)
        .warmup_steps(1)
        .loss_samples(200)
        .gt_samples(200)
        .seed(5)
        .checkpoint_dir(dir)
        .build()
        .unwrap();
    train(&tiny_arch(kind, decimate_to), &cfg, &exs, &[], &mut |_| {})
        .unwrap()
        .last_checkpoint
        .unwrap()
}

/// A fresh directory under cargo's per-target scratch directory (statics are never dropped,
/// so a `TempDir` in one would never be removed).
fn scratch(name: &str) -> PathBuf {
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR"))
        .join("onnx-tests")
        .join(name);
    if dir.exists() {
        std::fs::remove_dir_all(&dir).unwrap();
    }
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

struct Fixture {
    dir: PathBuf,
    decimated: PathBuf,
    undecimated: PathBuf,
}

fn fixture() -> &'static Fixture {
    static F: OnceLock<Fixture> = OnceLock::new();
    F.get_or_init(|| {
        let dir = scratch("models");
        let d1 = dir.join("decimated");
        let d0 = dir.join("undecimated");
        std::fs::create_dir_all(&d1).unwrap();
        std::fs::create_dir_all(&d0).unwrap();
        Fixture {
            decimated: trained_checkpoint(&d1, InputKind::Robot, 150, 4),
            undecimated: trained_checkpoint(&d0, InputKind::Robot, 0, 4),
            dir,
        }
    })
}

/// Histories for a template: synthetic pokes, one partly out of contact and one with extreme
/// forces.
fn histories(template: &Arc<Template>, radii: [f64; 3]) -> Vec<History> {
    kind_histories(template, radii, InputKind::Robot)
}

fn kind_histories(template: &Arc<Template>, radii: [f64; 3], kind: InputKind) -> Vec<History> {
    let mut hs: Vec<History> = synthetic::examples(template, radii, 3, kind, 4, 60, 9)
        .into_iter()
        .map(|e: Example| e.history)
        .collect();
    if kind.uses_points() {
        // Clouds far from what the model was trained on: shifted, and shrunk to a few points.
        let mut shifted = hs[0].clone();
        for c in &mut shifted.clouds {
            *c = c.iter().map(|p| [p[0] + 0.04, p[1], p[2] - 0.02]).collect();
        }
        hs.push(shifted);
        let mut few = hs[1].clone();
        for c in &mut few.clouds {
            *c = c.iter().take(7).copied().collect();
        }
        hs.push(few);
        // Clouds of scattered points around the object, different at each step.
        let mut scattered = hs[2].clone();
        let c = template.frame().centre;
        for (k, cloud) in scattered.clouds.iter_mut().enumerate() {
            *cloud = (0..200)
                .map(|i| {
                    let h = |m: usize| ((i * 7919 + k * 104_729 + m * 613) % 1000) as f64 / 1000.0;
                    [0, 1, 2].map(|j| (c[j] + (h(j) - 0.5) * 0.4 * (k + 1) as f64) as f32)
                })
                .collect();
        }
        hs.push(scattered);
    }
    if kind.uses_robot() {
        let mut off = hs[0].clone();
        for step in off.robot.as_mut().unwrap().iter_mut().take(3) {
            step[robot_layout::CONTACT_FLAG] = 0.0;
            step[robot_layout::CONTACT_POINT] = 7.0;
        }
        hs.push(off);
        let mut hard = hs[1].clone();
        for (k, step) in hard.robot.as_mut().unwrap().iter_mut().enumerate() {
            step[robot_layout::FORCE + k % 3] = 5e3;
        }
        hs.push(hard);
    }
    hs
}

fn max_distance(a: &[Point3<f64>], b: &[Point3<f64>]) -> f64 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(p, q)| (p - q).norm())
        .fold(0.0, f64::max)
}

/// Exports `checkpoint` (for `template` if given), loads both paths and compares them on
/// `histories`; returns the largest vertex difference (m) and how far the fast path's
/// predictions for the histories are apart (m): the robot inputs matter that much.
fn compare(
    checkpoint: &Path,
    template: &Arc<Template>,
    object: bool,
    hs: &[History],
    out: &Path,
) -> (f64, f64) {
    let fast = Reconstructor::load(checkpoint, None).unwrap();
    let kind = fast.arch().input_kind;
    let obj = fast.prepare(template);
    if object {
        let geometry = out.with_extension("geometry.safetensors");
        obj.save_geometry(&geometry).unwrap();
        run_ok(
            "export_onnx.py",
            &[checkpoint, out, Path::new("--object"), &geometry],
        );
    } else {
        run_ok("export_onnx.py", &[checkpoint, out]);
    }
    let onnx = OnnxModel::load(out).unwrap();
    assert_eq!(onnx.kind(), kind);
    let (mut diff, mut spread) = (0.0f64, 0.0f64);
    let first = fast.predict(&obj, &hs[0]).unwrap();
    for h in hs {
        let want = fast.predict(&obj, h).unwrap();
        let got = onnx.predict(template, h).unwrap();
        diff = diff.max(max_distance(&want, &got));
        spread = spread.max(max_distance(&want, &first));
    }
    (diff, spread)
}

#[test]
fn exported_robot_model_matches_the_fast_path_on_two_templates() {
    let f = fixture();
    let a = synthetic::ellipsoid_template("egg", RADII_A, 3).unwrap();
    let b = synthetic::ellipsoid_template("bean", RADII_B, 3).unwrap();
    for (name, template, radii) in [("a", &a, RADII_A), ("b", &b, RADII_B)] {
        let out = f.dir.join(format!("robot-{name}.onnx"));
        let (diff, spread) = compare(
            &f.decimated,
            template,
            true,
            &histories(template, radii),
            &out,
        );
        eprintln!(
            "template {name}: max vertex difference {diff:.3e} m, predictions {spread:.3e} m apart"
        );
        assert!(spread > 1e-3, "the robot inputs barely matter: {spread}");
        assert!(
            diff < 1e-5,
            "template {name}: ONNX and fast path differ by {diff} m"
        );
    }
    // The graph of template a is fixed to its vertex count: a smaller template is refused.
    let onnx = OnnxModel::load(&f.dir.join("robot-a.onnx")).unwrap();
    assert_eq!(onnx.template_vertices(), Some(a.mesh().vertices.len()));
    let small = synthetic::ellipsoid_template("pea", RADII_A, 2).unwrap();
    let err = onnx
        .predict(&small, &histories(&small, RADII_A)[0])
        .unwrap_err();
    assert!(matches!(err, ReconError::Input { .. }), "{err:?}");
    assert!(
        err.to_string().contains("robot-a.onnx") && err.to_string().contains("642"),
        "{err}"
    );
}

#[test]
fn undecimated_model_exports_once_for_templates_of_any_size() {
    let f = fixture();
    let out = f.dir.join("robot-any.onnx");
    for (template, radii) in [
        (
            synthetic::ellipsoid_template("egg", RADII_A, 3).unwrap(),
            RADII_A,
        ),
        (
            synthetic::ellipsoid_template("bean", RADII_B, 2).unwrap(),
            RADII_B,
        ),
    ] {
        let (diff, spread) = compare(
            &f.undecimated,
            &template,
            false,
            &histories(&template, radii),
            &out,
        );
        eprintln!(
            "{} vertices: max vertex difference {diff:.3e} m, predictions {spread:.3e} m apart",
            template.mesh().vertices.len()
        );
        assert!(spread > 1e-3, "the robot inputs barely matter: {spread}");
        assert!(diff < 1e-5, "ONNX and fast path differ by {diff} m");
    }
    assert_eq!(OnnxModel::load(&out).unwrap().template_vertices(), None);
}

#[test]
fn exported_point_models_match_the_fast_path() {
    let f = fixture();
    let template = synthetic::ellipsoid_template("egg", RADII_A, 3).unwrap();
    for kind in [
        InputKind::Points,
        InputKind::PointsSparse,
        InputKind::Kinect,
        InputKind::RobotKinect,
    ] {
        let dir = f.dir.join(kind.name());
        std::fs::create_dir_all(&dir).unwrap();
        let checkpoint = trained_checkpoint(&dir, kind, 150, 4);
        let out = dir.join("model.onnx");
        let hs = kind_histories(&template, RADII_A, kind);
        let (diff, spread) = compare(&checkpoint, &template, true, &hs, &out);
        eprintln!("{kind}: max vertex difference {diff:.3e} m, predictions {spread:.3e} m apart");
        assert!(spread > 5e-4, "{kind}: the inputs barely matter: {spread}");
        assert!(diff < 1e-5, "{kind}: ONNX and fast path differ by {diff} m");
        assert_eq!(OnnxModel::load(&out).unwrap().cloud_points(), Some(48));
    }
}

#[test]
fn exporter_needs_the_object_of_a_decimating_model() {
    let f = fixture();
    let out = f.dir.join("never.onnx");
    let (ok, err) = run_script("export_onnx.py", &[&f.decimated, &out]);
    assert!(!ok && err.contains("--object"), "{err}");
    assert!(!out.exists());
}

fn test_models() -> &'static Path {
    static D: OnceLock<PathBuf> = OnceLock::new();
    D.get_or_init(|| {
        let d = scratch("contract");
        run_ok("make_test_onnx.py", &[&d]);
        d
    })
}

#[test]
fn lab_models_see_the_contract_inputs() {
    let dir = test_models();
    let template = synthetic::ellipsoid_template("egg", RADII_A, 2).unwrap();
    let frame = template.frame();
    let unit: Vec<[f32; 3]> = template
        .mesh()
        .vertices
        .iter()
        .map(|p| frame.to_unit([p.x, p.y, p.z]))
        .collect();
    let expect = |shift: [f64; 3]| -> Vec<Point3<f64>> {
        unit.iter()
            .map(|u| frame.to_world([0, 1, 2].map(|k| (f64::from(u[k]) + shift[k]) as f32)))
            .collect()
    };

    // Robot: the force in N and the contact point in the unit frame, current step last.
    let m = OnnxModel::load(&dir.join("force_robot.onnx")).unwrap();
    assert_eq!(m.kind(), InputKind::Robot);
    let h = histories(&template, RADII_A).remove(0);
    let now = h.robot.unwrap()[4];
    let cp = frame.to_unit([14, 15, 16].map(|i| f64::from(now[i])));
    let shift = [0, 1, 2].map(|k| f64::from(now[k]) / 100.0 + f64::from(cp[k]) / 10.0);
    let d = max_distance(&m.predict(&template, &h).unwrap(), &expect(shift));
    assert!(d < 1e-6, "robot inputs: {d}");
    // Out of contact the contact point is zeros.
    let mut off = h.clone();
    for s in off.robot.as_mut().unwrap() {
        s[robot_layout::CONTACT_FLAG] = 0.0;
    }
    let shift = [0, 1, 2].map(|k| f64::from(now[k]) / 100.0);
    let d = max_distance(&m.predict(&template, &off).unwrap(), &expect(shift));
    assert!(d < 1e-6, "out of contact: {d}");

    // Points, dynamic P: the clouds as they are (of several sizes), current cloud last.
    let m = OnnxModel::load(&dir.join("centroid_points.onnx")).unwrap();
    assert_eq!((m.kind(), m.cloud_points()), (InputKind::Points, None));
    let clouds: Vec<Cloud> = (0..5)
        .map(|c| {
            (0..10 * (c + 1))
                .map(|i| [0.01 * i as f32, 0.02 * c as f32, 0.1 - 0.001 * i as f32])
                .collect::<Vec<_>>()
                .into()
        })
        .collect();
    let last = &clouds[4];
    let centroid = [0, 1, 2].map(|k| {
        last.iter()
            .map(|p| f64::from(frame.to_unit([0, 1, 2].map(|j| f64::from(p[j])))[k]))
            .sum::<f64>()
            / last.len() as f64
    });
    let h = History {
        robot: None,
        clouds,
    };
    let d = max_distance(&m.predict(&template, &h).unwrap(), &expect(centroid));
    assert!(d < 1e-6, "point inputs: {d}");
    // A history without clouds is refused before the model runs.
    assert!(m.predict(&template, &History::default()).is_err());
}

#[test]
fn files_that_break_the_contract_are_refused_naming_the_file() {
    let dir = test_models();
    let cases = [
        ("bad_input_name.onnx", "an input named `templat`"),
        ("bad_rank.onnx", "rank 3"),
        ("bad_dim.onnx", "shape [5, 16]"),
        ("bad_dtype.onnx", "element type"),
        ("no_metadata.onnx", "no flexrec.contract entry"),
        ("bad_contract.onnx", "flexrec.contract = \"2\""),
        ("bad_kind.onnx", "flexrec.input_kind = \"lidar\""),
        ("kind_mismatch.onnx", "no input `points`"),
        ("bad_output.onnx", "outputs `verts`"),
    ];
    for (file, found) in cases {
        let path = dir.join(file);
        let err = OnnxModel::load(&path).unwrap_err();
        let msg = err.to_string();
        eprintln!("{msg}");
        assert!(
            matches!(err, ReconError::OnnxModel { .. }),
            "{file}: {err:?}"
        );
        assert!(msg.contains(&path.display().to_string()), "{file}: {msg}");
        assert!(
            msg.contains("expected") && msg.contains(found),
            "{file}: {msg}"
        );
    }
    let garbage = dir.join("garbage.onnx");
    std::fs::write(&garbage, b"not a model").unwrap();
    let msg = OnnxModel::load(&garbage).unwrap_err().to_string();
    assert!(
        msg.contains(&garbage.display().to_string()) && msg.contains("expected an ONNX model"),
        "{msg}"
    );
    let missing = dir.join("missing.onnx");
    let err = OnnxModel::load(&missing).unwrap_err();
    assert!(matches!(err, ReconError::Io { .. }), "{err:?}");
}

#[test]
fn runtime_library_lookup_order() {
    let venv_lib = {
        let venv = venv();
        find_runtime_library_with(&move |name| match name {
            "FLEXREC_VENV" => Some(venv.clone().into_os_string()),
            _ => None,
        })
    };
    let venv_lib = venv_lib.unwrap_or_else(|e| panic!("{e} (run `bash .ci/setup`)"));
    let name = venv_lib.file_name().unwrap().to_string_lossy().into_owned();
    assert!(
        name.starts_with("libonnxruntime.so") && venv_lib.starts_with(venv()),
        "{}",
        venv_lib.display()
    );
    let lib = venv_lib.clone().into_os_string();
    let env = |vars: Vec<(&'static str, OsString)>| {
        move |name: &str| {
            vars.iter()
                .find(|(n, _)| *n == name)
                .map(|(_, v)| v.clone())
        }
    };
    // FLEXREC_ONNXRUNTIME first, then ORT_DYLIB_PATH, each before any Python.
    let other = script("export_onnx.py").into_os_string();
    let got = find_runtime_library_with(&env(vec![
        ("FLEXREC_ONNXRUNTIME", lib.clone()),
        ("ORT_DYLIB_PATH", other.clone()),
    ]))
    .unwrap();
    assert_eq!(got, venv_lib);
    let got = find_runtime_library_with(&env(vec![
        ("ORT_DYLIB_PATH", other.clone()),
        ("FLEXREC_VENV", "/nonexistent".into()),
    ]))
    .unwrap();
    assert_eq!(got.as_os_str(), other);
    // A variable naming no file is an error that says how to install the runtime.
    let err = find_runtime_library_with(&env(vec![(
        "FLEXREC_ONNXRUNTIME",
        "/nonexistent/libonnxruntime.so".into(),
    )]))
    .unwrap_err()
    .to_string();
    assert!(
        err.contains("FLEXREC_ONNXRUNTIME=/nonexistent/libonnxruntime.so is not a file")
            && err.contains(&format!("pip install onnxruntime=={ONNXRUNTIME_VERSION}")),
        "{err}"
    );
    // Without the virtualenv only the system python3 is asked.
    match find_runtime_library_with(&env(vec![("FLEXREC_VENV", "/nonexistent".into())])) {
        Ok(lib) => assert!(
            lib.to_string_lossy().contains("libonnxruntime.so"),
            "{lib:?}"
        ),
        Err(e) => {
            let e = e.to_string();
            assert!(
                e.contains("no virtualenv python at /nonexistent/bin/python3")
                    && e.contains("python3 has no onnxruntime")
                    && e.contains("pip install onnxruntime=="),
                "{e}"
            );
        }
    }
}
