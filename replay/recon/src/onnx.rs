//! ONNX models as reconstruction plugins: a lab runs its own network (exported from PyTorch
//! with `torch.onnx.export`, or built any other way) through `flexrec replay FILE --plugin
//! recon:MODEL.onnx`, as long as the model follows the I/O contract below.
//!
//! # The I/O contract (version 1)
//!
//! **Frames.** Every position is in the *template's unit frame*: the [`UnitFrame`] of the
//! world-frame template, whose centre is the centre of the template's axis-aligned bounding box
//! and whose scale is the box's largest side, `p_unit = (p_world - centre) / extent`. Forces
//! are in N, torques in N·m, quaternions xyzw as recorded (world frame).
//!
//! **Inputs** (all `float32`):
//!
//! | name | shape | given | content |
//! |---|---|---|---|
//! | `template` | `[V, 3]` | always | the full template's vertices, unit frame |
//! | `robot_history` | `[5, 17]` | if declared | one row per history step, oldest first, the last row the current frame: force (3), torque (3), end-effector position (3, unit frame), orientation xyzw (4), contact flag (1: 1 in contact, 0 not), contact point (3, unit frame; zeros out of contact) |
//! | `points` | `[5, P, 3]` | if declared | the point clouds of the 5 history steps, oldest first, unit frame |
//!
//! `V` may be fixed by the model (it then runs only on templates of that many vertices) or
//! dynamic. `P` may be fixed: each cloud is then reduced (or, if smaller, repeated) to `P`
//! points by flexrec's order-independent subset (the points of smallest coordinate hash, the
//! same subset flexrec's own point encoder sees). If `P` is dynamic the clouds are given as
//! they are (5000 points, 100 for `points-sparse`); when the 5 clouds of a history differ in
//! size, `P` is the largest and each smaller cloud repeats its points cyclically up to `P` (an
//! empty cloud becomes `P` copies of the unit frame's origin).
//!
//! **Output:** `vertices`, `float32` `[V, 3]`: the deformed template vertices in the unit
//! frame, in the order of `template`. flexrec maps them back to world metres and keeps the
//! template's triangles. Other outputs are allowed and ignored.
//!
//! **Metadata** (`metadata_props` of the model): `flexrec.contract` = `1`, and
//! `flexrec.input_kind` = one of the [`InputKind`] names (`robot`, `points`, `points-sparse`,
//! `kinect`, `robot+kinect`). A model reads `robot_history` exactly when its kind uses robot
//! data (`robot`, `robot+kinect`) and `points` exactly when its kind uses clouds (all but
//! `robot`).
//!
//! [`OnnxModel::load`] checks the metadata, the input and output names, element types, ranks
//! and fixed dimensions, and refuses a file that does not fit with [`ReconError::OnnxModel`],
//! which names the file, what the contract expects and what the file holds.
//!
//! # flexrec's own models as ONNX
//!
//! `tests/python/export_onnx.py MODEL.safetensors OUT.onnx [--object OBJECT.safetensors]`
//! writes a checkpoint of any input kind as an ONNX graph of the same computation as
//! [`Reconstructor`](crate::model::Reconstructor) (built with `onnx.helper`, no PyTorch). The
//! flow runs on a template decimated per object, and a graph cannot decimate, so a model with
//! `decimate_to > 0` is exported for one object: the decimated subset and the barycentric
//! carry, written by [`PreparedObject::save_geometry`](crate::model::PreparedObject), become
//! constants, the carry offsets are computed from `template`, and `template` is fixed to that
//! object's vertex count. A model with `decimate_to = 0` exports once for any template. The
//! point kinds fix `P` to the checkpoint's `cloud_points`.
//!
//! # The runtime
//!
//! Models run on ONNX Runtime through the `ort` crate (2.0.0-rc.15, built for ONNX Runtime
//! 1.31, API version 31) with its `load-dynamic` feature: nothing is downloaded or linked at
//! build time; the shared library is loaded when the first model is, from the `onnxruntime`
//! Python wheel (pinned to [`ONNXRUNTIME_VERSION`] in `tests/python/requirements.txt`; `ort`
//! refuses a library older than 1.31). Chosen over `tract` (pure Rust) because ONNX Runtime is
//! the reference implementation a lab checks its PyTorch export against, so any operator
//! `torch.onnx.export` emits runs, and because of the build: `ort` with `load-dynamic` is 8
//! crates that build in 16 CPU-seconds (release), while `tract-onnx` 0.23 adds 44 crates to
//! this workspace (its own linear-algebra kernels, protobuf, FFT), whose release build had used
//! over 10 CPU-minutes before `tract-core` was even done (measured here, December 2026).
//!
//! The library is found, in this order: the path in `FLEXREC_ONNXRUNTIME`; the path in
//! `ORT_DYLIB_PATH` (`ort`'s own variable); `onnxruntime/capi/libonnxruntime.so*` of the
//! `onnxruntime` package that the virtualenv's Python (`$FLEXREC_VENV/bin/python3`, default
//! [`DEFAULT_VENV`]) and then the system `python3` report. A variable that is set must name an
//! existing file. See [`find_runtime_library`].

use std::borrow::Cow;
use std::ffi::OsString;
use std::fmt;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::{Arc, Mutex, MutexGuard};

use nalgebra::Point3;
use ort::session::{Session, SessionInputValue};
use ort::value::{Outlet, Tensor, TensorElementType, ValueType};

use crate::model::{
    HISTORY, History, InputKind, ROBOT_FEATURES, RobotStep, Template, UnitFrame, robot_layout,
};
use crate::{ReconError, Result};

/// The contract version this code implements (`flexrec.contract`).
pub const CONTRACT_VERSION: u32 = 1;
/// Metadata key of the contract version.
pub const META_CONTRACT: &str = "flexrec.contract";
/// Metadata key of the input kind.
pub const META_INPUT_KIND: &str = "flexrec.input_kind";
/// Input name of the template vertices.
pub const INPUT_TEMPLATE: &str = "template";
/// Input name of the robot history.
pub const INPUT_ROBOT: &str = "robot_history";
/// Input name of the point clouds.
pub const INPUT_POINTS: &str = "points";
/// Output name of the deformed vertices.
pub const OUTPUT_VERTICES: &str = "vertices";
/// The `onnxruntime` wheel version flexrec pins (and that error messages tell to install).
pub const ONNXRUNTIME_VERSION: &str = "1.31.1";
/// The virtualenv searched for `onnxruntime` when `FLEXREC_VENV` is not set.
pub const DEFAULT_VENV: &str = "/var/tmp/flexrec-venv";

/// The loaded runtime: one per process (ONNX Runtime allows one environment).
#[derive(Clone)]
struct Runtime {
    env: ort::environment::Environment,
    library: PathBuf,
}

static RUNTIME: Mutex<Option<Runtime>> = Mutex::new(None);

fn runtime_error(reason: impl Into<String>) -> ReconError {
    ReconError::OnnxRuntime {
        reason: reason.into(),
    }
}

fn install_hint() -> String {
    format!(
        "install it with `pip install onnxruntime=={ONNXRUNTIME_VERSION}` (flexrec's virtualenv: \
         `bash .ci/setup` installs tests/python/requirements.txt into $FLEXREC_VENV, default \
         {DEFAULT_VENV}), or set FLEXREC_ONNXRUNTIME to the path of libonnxruntime.so"
    )
}

/// The `libonnxruntime.so*` in an installed `onnxruntime` package directory (`capi/`).
fn library_in_package(dir: &Path) -> Option<PathBuf> {
    let capi = dir.join("capi");
    let mut found: Vec<PathBuf> = std::fs::read_dir(&capi)
        .ok()?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.file_name()
                .and_then(|n| n.to_str())
                .is_some_and(|n| n == "libonnxruntime.so" || n.starts_with("libonnxruntime.so."))
        })
        .collect();
    found.sort();
    found.into_iter().next()
}

/// Asks `python` where its `onnxruntime` package is.
fn ask_python(python: &Path) -> std::result::Result<PathBuf, String> {
    let out = Command::new(python)
        .args([
            "-c",
            "import onnxruntime, os; print(os.path.dirname(onnxruntime.__file__))",
        ])
        .output()
        .map_err(|e| format!("{} cannot run: {e}", python.display()))?;
    if !out.status.success() {
        let err = String::from_utf8_lossy(&out.stderr);
        let last = err.lines().last().unwrap_or("no output").trim();
        return Err(format!("{} has no onnxruntime ({last})", python.display()));
    }
    let dir = PathBuf::from(String::from_utf8_lossy(&out.stdout).trim());
    library_in_package(&dir).ok_or_else(|| {
        format!(
            "{}'s onnxruntime at {} has no capi/libonnxruntime.so*",
            python.display(),
            dir.display()
        )
    })
}

/// Finds the ONNX Runtime shared library: `FLEXREC_ONNXRUNTIME`, then `ORT_DYLIB_PATH` (each,
/// when set, must name an existing file), then the `onnxruntime` package of
/// `$FLEXREC_VENV/bin/python3` (default [`DEFAULT_VENV`]), then that of the system `python3`.
/// The error lists what was tried and how to install the runtime.
pub fn find_runtime_library() -> Result<PathBuf> {
    find_runtime_library_with(&|name| std::env::var_os(name))
}

/// [`find_runtime_library`] with the environment variables read through `var` (for tests and
/// for callers that take the settings from elsewhere).
pub fn find_runtime_library_with(var: &dyn Fn(&str) -> Option<OsString>) -> Result<PathBuf> {
    for name in ["FLEXREC_ONNXRUNTIME", "ORT_DYLIB_PATH"] {
        if let Some(v) = var(name).filter(|v| !v.is_empty()) {
            let p = PathBuf::from(v);
            if p.is_file() {
                return Ok(p);
            }
            return Err(runtime_error(format!(
                "{name}={} is not a file; point it at libonnxruntime.so or unset it, or {}",
                p.display(),
                install_hint()
            )));
        }
    }
    let venv = var("FLEXREC_VENV")
        .filter(|v| !v.is_empty())
        .map_or_else(|| PathBuf::from(DEFAULT_VENV), PathBuf::from);
    let venv_python = venv.join("bin/python3");
    let mut tried = vec!["FLEXREC_ONNXRUNTIME and ORT_DYLIB_PATH are unset".to_owned()];
    let mut pythons = Vec::new();
    if venv_python.exists() {
        pythons.push(venv_python);
    } else {
        tried.push(format!("no virtualenv python at {}", venv_python.display()));
    }
    pythons.push(PathBuf::from("python3"));
    for py in pythons {
        match ask_python(&py) {
            Ok(lib) => return Ok(lib),
            Err(why) => tried.push(why),
        }
    }
    Err(runtime_error(format!(
        "libonnxruntime.so not found ({}); {}",
        tried.join("; "),
        install_hint()
    )))
}

/// The process's runtime, loading the library the first time.
fn runtime() -> Result<Runtime> {
    let mut slot = RUNTIME.lock().unwrap_or_else(|p| p.into_inner());
    if let Some(r) = slot.as_ref() {
        return Ok(r.clone());
    }
    let library = find_runtime_library()?;
    let builder = ort::init_from(&library).map_err(|e| {
        runtime_error(format!(
            "cannot load {}: {e}; {}",
            library.display(),
            install_hint()
        ))
    })?;
    let env = builder.with_name("flexrec").build().map_err(|e| {
        runtime_error(format!(
            "cannot create an environment with {}: {e}",
            library.display()
        ))
    })?;
    tracing::info!("ONNX Runtime loaded from {}", library.display());
    let r = Runtime { env, library };
    *slot = Some(r.clone());
    Ok(r)
}

/// The ONNX Runtime library this process loaded, if a model was loaded.
pub fn loaded_runtime_library() -> Option<PathBuf> {
    RUNTIME
        .lock()
        .unwrap_or_else(|p| p.into_inner())
        .as_ref()
        .map(|r| r.library.clone())
}

/// One dimension of a contract shape.
#[derive(Debug, Clone, Copy)]
enum Dim {
    /// Must be this size or dynamic.
    Fixed(i64),
    /// Any positive size or dynamic; the name is for messages.
    Free(&'static str),
}

fn show_contract(dims: &[Dim]) -> String {
    let d: Vec<String> = dims
        .iter()
        .map(|d| match d {
            Dim::Fixed(n) => n.to_string(),
            Dim::Free(name) => (*name).to_owned(),
        })
        .collect();
    format!("[{}]", d.join(", "))
}

fn show_shape(shape: &[i64]) -> String {
    let d: Vec<String> = shape
        .iter()
        .map(|&n| if n < 0 { "?".to_owned() } else { n.to_string() })
        .collect();
    format!("[{}]", d.join(", "))
}

/// Checks one input or output against its contract shape; returns each dimension's fixed
/// size (`None`: dynamic).
fn check_outlet(
    path: &Path,
    what: &str,
    outlet: &Outlet,
    dims: &[Dim],
) -> Result<Vec<Option<usize>>> {
    let bad = |found: String| ReconError::OnnxModel {
        path: path.to_path_buf(),
        expected: format!(
            "{what} `{}` to be a float32 tensor of shape {}",
            outlet.name(),
            show_contract(dims)
        ),
        found,
    };
    let ValueType::Tensor { ty, shape, .. } = outlet.dtype() else {
        return Err(bad(format!("a {}", outlet.dtype())));
    };
    if *ty != TensorElementType::Float32 {
        return Err(bad(format!("element type {ty}")));
    }
    if shape.len() != dims.len() {
        return Err(bad(format!(
            "rank {} (shape {})",
            shape.len(),
            show_shape(shape)
        )));
    }
    shape
        .iter()
        .zip(dims)
        .map(|(&n, d)| match (*d, n) {
            (_, n) if n < 0 => Ok(None),
            (Dim::Fixed(want), n) if n == want => Ok(Some(n as usize)),
            (Dim::Free(_), n) if n > 0 => Ok(Some(n as usize)),
            _ => Err(bad(format!("shape {}", show_shape(shape)))),
        })
        .collect()
}

/// A loaded ONNX model that follows flexrec's I/O contract (see the [module](self) docs).
pub struct OnnxModel {
    path: PathBuf,
    kind: InputKind,
    /// `Session::run` needs `&mut`; one frame at a time.
    session: Mutex<Session>,
    /// The template vertex count the model is fixed to, if any.
    template_vertices: Option<usize>,
    /// Whether the model reads `robot_history`.
    robot: bool,
    /// `Some(p)` if the model reads `points`; `p` is the fixed cloud size, if any.
    points: Option<Option<usize>>,
}

// Plugins run models from worker threads.
const _: () = {
    const fn send_sync<T: Send + Sync>() {}
    send_sync::<OnnxModel>();
};

impl fmt::Debug for OnnxModel {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("OnnxModel")
            .field("path", &self.path)
            .field("kind", &self.kind)
            .field("template_vertices", &self.template_vertices)
            .field("robot", &self.robot)
            .field("points", &self.points)
            .finish_non_exhaustive()
    }
}

impl OnnxModel {
    /// Loads and checks a model; ONNX Runtime runs it on one thread.
    pub fn load(path: &Path) -> Result<Self> {
        Self::load_with_threads(path, 1)
    }

    /// Loads and checks a model; ONNX Runtime runs each frame on `threads` threads (at least
    /// 1).
    pub fn load_with_threads(path: &Path, threads: usize) -> Result<Self> {
        let bytes = std::fs::read(path).map_err(|source| ReconError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        let rt = runtime()?;
        let not_onnx = |e: &dyn fmt::Display| ReconError::OnnxModel {
            path: path.to_path_buf(),
            expected: "an ONNX model ONNX Runtime can load".into(),
            found: e.to_string(),
        };
        let session = Session::builder(&rt.env)
            .and_then(|b| Ok(b.with_intra_threads(threads.max(1))?))
            .and_then(|mut b| b.commit_from_memory(&bytes))
            .map_err(|e| not_onnx(&e))?;
        let model = Self::check(path, session)?;
        tracing::info!(
            "ONNX model {} loaded: {} model, template {}, runtime {}",
            path.display(),
            model.kind,
            model
                .template_vertices
                .map_or("of any size".to_owned(), |v| format!("of {v} vertices")),
            rt.library.display()
        );
        Ok(model)
    }

    /// Checks the metadata, inputs and outputs against the contract.
    fn check(path: &Path, session: Session) -> Result<Self> {
        let bad = |expected: String, found: String| ReconError::OnnxModel {
            path: path.to_path_buf(),
            expected,
            found,
        };
        let meta = session
            .metadata()
            .map_err(|e| bad("readable model metadata".into(), e.to_string()))?;
        let contract = meta.custom(META_CONTRACT);
        if contract.as_deref() != Some(&CONTRACT_VERSION.to_string()) {
            return Err(bad(
                format!("metadata {META_CONTRACT} = {CONTRACT_VERSION}"),
                contract.map_or_else(
                    || format!("no {META_CONTRACT} entry"),
                    |c| format!("{META_CONTRACT} = {c:?}"),
                ),
            ));
        }
        let kind_name = meta.custom(META_INPUT_KIND).ok_or_else(|| {
            bad(
                format!("metadata {META_INPUT_KIND} naming the input kind"),
                format!("no {META_INPUT_KIND} entry"),
            )
        })?;
        let kind: InputKind = kind_name.parse().map_err(|_| {
            bad(
                format!(
                    "{META_INPUT_KIND} one of {}",
                    InputKind::ALL.map(InputKind::name).join(", ")
                ),
                format!("{META_INPUT_KIND} = {kind_name:?}"),
            )
        })?;
        drop(meta);

        let known = [INPUT_TEMPLATE, INPUT_ROBOT, INPUT_POINTS];
        if let Some(o) = session.inputs().iter().find(|o| !known.contains(&o.name())) {
            return Err(bad(
                format!("inputs named among {}", known.join(", ")),
                format!("an input named `{}`", o.name()),
            ));
        }
        let input = |name: &str| session.inputs().iter().find(|o| o.name() == name);
        let template = input(INPUT_TEMPLATE).ok_or_else(|| {
            bad(
                format!("an input `{INPUT_TEMPLATE}`"),
                format!(
                    "inputs {}",
                    session
                        .inputs()
                        .iter()
                        .map(|o| format!("`{}`", o.name()))
                        .collect::<Vec<_>>()
                        .join(", ")
                ),
            )
        })?;
        let template_dims =
            check_outlet(path, "input", template, &[Dim::Free("V"), Dim::Fixed(3)])?;
        for (name, wanted) in [
            (INPUT_ROBOT, kind.uses_robot()),
            (INPUT_POINTS, kind.uses_points()),
        ] {
            let declared = input(name).is_some();
            if declared != wanted {
                return Err(bad(
                    format!(
                        "{} input `{name}` for a {kind} model",
                        if wanted { "an" } else { "no" }
                    ),
                    if declared {
                        format!("an input `{name}`")
                    } else {
                        format!("no input `{name}`")
                    },
                ));
            }
        }
        let robot = match input(INPUT_ROBOT) {
            Some(o) => {
                check_outlet(
                    path,
                    "input",
                    o,
                    &[
                        Dim::Fixed(HISTORY as i64),
                        Dim::Fixed(ROBOT_FEATURES as i64),
                    ],
                )?;
                true
            }
            None => false,
        };
        let points = match input(INPUT_POINTS) {
            Some(o) => Some(
                check_outlet(
                    path,
                    "input",
                    o,
                    &[Dim::Fixed(HISTORY as i64), Dim::Free("P"), Dim::Fixed(3)],
                )?[1],
            ),
            None => None,
        };
        let output = session
            .outputs()
            .iter()
            .find(|o| o.name() == OUTPUT_VERTICES)
            .ok_or_else(|| {
                bad(
                    format!("an output `{OUTPUT_VERTICES}`"),
                    format!(
                        "outputs {}",
                        session
                            .outputs()
                            .iter()
                            .map(|o| format!("`{}`", o.name()))
                            .collect::<Vec<_>>()
                            .join(", ")
                    ),
                )
            })?;
        let out_dims = check_outlet(path, "output", output, &[Dim::Free("V"), Dim::Fixed(3)])?;
        if let (Some(a), Some(b)) = (template_dims[0], out_dims[0])
            && a != b
        {
            return Err(bad(
                format!("`{OUTPUT_VERTICES}` with as many rows as `{INPUT_TEMPLATE}` ({a})"),
                format!("{b} rows"),
            ));
        }
        Ok(Self {
            path: path.to_path_buf(),
            kind,
            session: Mutex::new(session),
            template_vertices: template_dims[0].or(out_dims[0]),
            robot,
            points,
        })
    }

    /// The model file.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The input kind the model declares.
    pub fn kind(&self) -> InputKind {
        self.kind
    }

    /// The template vertex count the model is fixed to (`None`: any).
    pub fn template_vertices(&self) -> Option<usize> {
        self.template_vertices
    }

    /// The cloud size the model is fixed to (`None`: dynamic, or no clouds).
    pub fn cloud_points(&self) -> Option<usize> {
        self.points.flatten()
    }

    fn session(&self) -> MutexGuard<'_, Session> {
        self.session.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// The deformed template vertices (world, m), in the template's vertex order, for one
    /// frame's history.
    pub fn predict(&self, template: &Arc<Template>, history: &History) -> Result<Vec<Point3<f64>>> {
        history.validate(self.kind, "history")?;
        let frame = template.frame();
        let verts = &template.mesh().vertices;
        let n = verts.len();
        if let Some(v) = self.template_vertices
            && v != n
        {
            return Err(ReconError::Input {
                what: format!("template {}", template.name()),
                reason: format!(
                    "the ONNX model {} takes templates of {v} vertices, this one has {n}",
                    self.path.display()
                ),
            });
        }
        let run_err = |e: &dyn fmt::Display| ReconError::OnnxRun {
            path: self.path.clone(),
            reason: e.to_string(),
        };
        let unit: Vec<f32> = verts
            .iter()
            .flat_map(|p| frame.to_unit([p.x, p.y, p.z]))
            .collect();
        let mut inputs: Vec<(Cow<'_, str>, SessionInputValue<'_>)> = vec![(
            INPUT_TEMPLATE.into(),
            Tensor::from_array(([n, 3], unit))
                .map_err(|e| run_err(&e))?
                .into(),
        )];
        if self.robot {
            let steps = history.robot.as_ref().ok_or_else(|| ReconError::Input {
                what: "history".into(),
                reason: format!("a {} model needs the robot history", self.kind),
            })?;
            let rows = contract_robot_history(steps, &frame);
            let flat: Vec<f32> = rows.iter().flatten().copied().collect();
            inputs.push((
                INPUT_ROBOT.into(),
                Tensor::from_array(([HISTORY, ROBOT_FEATURES], flat))
                    .map_err(|e| run_err(&e))?
                    .into(),
            ));
        }
        if let Some(fixed) = self.points {
            let (p, flat) = contract_clouds(&history.clouds, &frame, fixed);
            inputs.push((
                INPUT_POINTS.into(),
                Tensor::from_array(([HISTORY, p, 3], flat))
                    .map_err(|e| run_err(&e))?
                    .into(),
            ));
        }
        let mut session = self.session();
        let outputs = session.run(inputs).map_err(|e| run_err(&e))?;
        let out = outputs
            .get(OUTPUT_VERTICES)
            .ok_or_else(|| run_err(&format!("no output `{OUTPUT_VERTICES}`")))?;
        let (shape, data) = out.try_extract_tensor::<f32>().map_err(|e| run_err(&e))?;
        if **shape != [n as i64, 3] {
            return Err(run_err(&format!(
                "`{OUTPUT_VERTICES}` has shape {} for a template of {n} vertices; the contract \
                 wants [{n}, 3]",
                show_shape(shape)
            )));
        }
        if let Some(i) = data.iter().position(|v| !v.is_finite()) {
            return Err(ReconError::Mesh {
                what: format!("prediction of {}", self.path.display()),
                reason: format!("vertex {} is not finite", i / 3),
            });
        }
        Ok(data
            .chunks_exact(3)
            .map(|c| frame.to_world([c[0], c[1], c[2]]))
            .collect())
    }
}

/// The contract's `robot_history` rows from recorded (world-frame) robot steps: positions to
/// the unit frame, the contact point zeroed out of contact (flag at most 0.5).
pub fn contract_robot_history(
    steps: &[RobotStep; HISTORY],
    frame: &UnitFrame,
) -> [[f32; ROBOT_FEATURES]; HISTORY] {
    let unit = |s: &RobotStep, at: usize| {
        frame.to_unit([f64::from(s[at]), f64::from(s[at + 1]), f64::from(s[at + 2])])
    };
    steps.map(|s| {
        let mut r = s;
        r[robot_layout::EE_POSITION..robot_layout::EE_POSITION + 3]
            .copy_from_slice(&unit(&s, robot_layout::EE_POSITION));
        let cp = if s[robot_layout::CONTACT_FLAG] > 0.5 {
            unit(&s, robot_layout::CONTACT_POINT)
        } else {
            [0.0; 3]
        };
        r[robot_layout::CONTACT_POINT..robot_layout::CONTACT_POINT + 3].copy_from_slice(&cp);
        r
    })
}

/// The contract's `points` tensor (`[HISTORY, P, 3]`, flattened) and its `P`: with a fixed
/// `P`, each cloud's order-independent subset of `P` points; otherwise the clouds as they are,
/// smaller ones repeated cyclically up to the largest.
fn contract_clouds(
    clouds: &[crate::model::Cloud],
    frame: &UnitFrame,
    fixed: Option<usize>,
) -> (usize, Vec<f32>) {
    let unit: Vec<Vec<[f32; 3]>> = clouds
        .iter()
        .map(|c| {
            c.iter()
                .map(|p| frame.to_unit([f64::from(p[0]), f64::from(p[1]), f64::from(p[2])]))
                .collect()
        })
        .collect();
    let p = fixed.unwrap_or_else(|| unit.iter().map(Vec::len).max().unwrap_or(0).max(1));
    let mut flat = Vec::with_capacity(HISTORY * p * 3);
    for c in &unit {
        let pts = match fixed {
            Some(m) => crate::model::fixed_subset(c, m),
            None if c.is_empty() => vec![[0.0; 3]; p],
            None => (0..p).map(|i| c[i % c.len()]).collect(),
        };
        flat.extend(pts.iter().flatten());
    }
    (p, flat)
}
