//! Checkpoints: one `safetensors` file with the parameters, the AdamW moments and metadata.
//!
//! Metadata keys (all strings): `format` ([`FORMAT_NAME`]), `format_version`
//! ([`FORMAT_VERSION`]), `input_kind`, `arch` (JSON of [`ArchConfig`]), `normalisation` (JSON:
//! the frame rule and `force_scale`), `train_config` (JSON of [`TrainConfig`], or `null`),
//! `epoch` (epochs completed), `global_step`, `seed`, `optimizer` (`adamw` or `none`),
//! `adam_step`, and for a model chosen by validation `selection` (JSON of [`Selection`]).
//! Tensors: `param.<name>`, and with an optimiser `adam.m.<name>`,
//! `adam.v.<name>`, all f32.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor};
use safetensors::tensor::{Dtype, SafeTensors, TensorView};

use super::InputKind;
use super::config::{ArchConfig, TrainConfig};
use super::geom::PreparedGeometry;
use super::net::Net;
use super::params::AdamW;
use crate::{ReconError, Result};

/// The `format` metadata value of a model checkpoint.
pub const FORMAT_NAME: &str = "flexrec-recon-model";

/// The `format_version` this code writes and reads.
pub const FORMAT_VERSION: u32 = 1;

/// What a checkpoint's metadata says.
#[derive(Debug, Clone, PartialEq)]
pub struct CheckpointInfo {
    /// The format version.
    pub format_version: u32,
    /// The architecture (with the input kind and the normalisation constants).
    pub arch: ArchConfig,
    /// The training options, if written by training.
    pub train: Option<TrainConfig>,
    /// Epochs completed.
    pub epoch: usize,
    /// Optimiser steps completed.
    pub global_step: usize,
    /// The seed the model was initialised with.
    pub seed: u64,
    /// How the model was chosen on validation data, when it was (see [`write_selected`]).
    pub selection: Option<Selection>,
}

/// The model selection record of a checkpoint: the undeformed template is candidate zero, every
/// epoch's checkpoint a candidate, and the one with the largest share of the validation `J` gap
/// closed is kept. `beats_template` is false when no epoch beat the template on validation: the
/// reconstruction plugin then passes the template through and says so.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Selection {
    /// The kept epoch (1-based; the checkpoint `epoch-NNNN.safetensors`).
    pub epoch: usize,
    /// Epochs that were candidates.
    pub candidates: usize,
    /// Validation frames scored.
    pub validation_frames: usize,
    /// Mean validation `J` of the kept epoch.
    pub j: f64,
    /// Mean validation `J` of the template.
    pub template_j: f64,
    /// Mean validation `CD_UL1` of the kept epoch, mm.
    pub cd_ul1_mm: f64,
    /// Mean validation `CD_UL1` of the template, mm.
    pub template_cd_ul1_mm: f64,
    /// Mean validation `CD_UL1` of a perfect prediction (the sampling floor), mm.
    pub ideal_cd_ul1_mm: f64,
    /// Share of the template's `J` gap to a perfect prediction closed (1 = perfect, below 0:
    /// worse than the template).
    pub gap_closed_j: f64,
    /// Share of the template's `CD_UL1` gap closed.
    pub gap_closed_cd: f64,
    /// Whether the kept epoch beats the template on validation (`J` gap closed above 0).
    pub beats_template: bool,
}

fn bad(path: &Path, expected: impl Into<String>, found: impl Into<String>) -> ReconError {
    ReconError::Checkpoint {
        path: path.to_path_buf(),
        expected: expected.into(),
        found: found.into(),
    }
}

/// Writes a checkpoint (to a temporary file, then renamed over `path`).
pub(crate) fn save(
    path: &Path,
    net: &Net,
    opt: Option<&AdamW>,
    info: &CheckpointInfo,
) -> Result<()> {
    let mut tensors: Vec<(String, Vec<usize>, Vec<u8>)> = Vec::new();
    let bytes = |t: &Tensor| -> Result<Vec<u8>> {
        let v = t.flatten_all()?.to_vec1::<f32>()?;
        Ok(v.iter().flat_map(|x| x.to_le_bytes()).collect())
    };
    for (i, (name, var)) in net.params.entries().iter().enumerate() {
        tensors.push((
            format!("param.{name}"),
            var.dims().to_vec(),
            bytes(var.as_tensor())?,
        ));
        if let Some(o) = opt {
            tensors.push((
                format!("adam.m.{name}"),
                var.dims().to_vec(),
                bytes(&o.m[i])?,
            ));
            tensors.push((
                format!("adam.v.{name}"),
                var.dims().to_vec(),
                bytes(&o.v[i])?,
            ));
        }
    }
    let json = |v: &dyn erased::Json| v.to_json();
    let mut meta = HashMap::new();
    meta.insert("format".to_owned(), FORMAT_NAME.to_owned());
    meta.insert("format_version".to_owned(), FORMAT_VERSION.to_string());
    meta.insert(
        "input_kind".to_owned(),
        info.arch.input_kind.name().to_owned(),
    );
    meta.insert("arch".to_owned(), json(&info.arch));
    meta.insert(
        "normalisation".to_owned(),
        serde_json::json!({
            "frame": "unit cube: (x - template bbox centre) / template bbox largest side",
            "force_scale": info.arch.force_scale,
        })
        .to_string(),
    );
    meta.insert("train_config".to_owned(), json(&info.train));
    meta.insert("epoch".to_owned(), info.epoch.to_string());
    meta.insert("global_step".to_owned(), info.global_step.to_string());
    meta.insert("seed".to_owned(), info.seed.to_string());
    meta.insert(
        "optimizer".to_owned(),
        if opt.is_some() { "adamw" } else { "none" }.to_owned(),
    );
    meta.insert(
        "adam_step".to_owned(),
        opt.map_or(0, |o| o.step).to_string(),
    );
    if let Some(sel) = &info.selection {
        meta.insert("selection".to_owned(), json(sel));
    }
    let tensors = tensors
        .into_iter()
        .map(|(n, shape, data)| (n, Dtype::F32, shape, data))
        .collect::<Vec<_>>();
    write_file(path, &tensors, meta)
}

/// Writes a safetensors file (to a temporary file, then renamed over `path`).
fn write_file(
    path: &Path,
    tensors: &[(String, Dtype, Vec<usize>, Vec<u8>)],
    meta: HashMap<String, String>,
) -> Result<()> {
    let views = tensors
        .iter()
        .map(|(n, dtype, shape, data)| {
            TensorView::new(*dtype, shape.clone(), data)
                .map(|v| (n.clone(), v))
                .map_err(|e| bad(path, "tensors to write", e.to_string()))
        })
        .collect::<Result<Vec<_>>>()?;
    let tmp: PathBuf = path.with_extension("safetensors.tmp");
    safetensors::serialize_to_file(views, Some(meta), &tmp).map_err(|e| ReconError::Io {
        path: tmp.clone(),
        source: std::io::Error::other(e.to_string()),
    })?;
    std::fs::rename(&tmp, path).map_err(|source| ReconError::Io {
        path: path.to_path_buf(),
        source,
    })
}

/// The `format` metadata value of an object geometry file
/// ([`PreparedObject::save_geometry`](super::PreparedObject::save_geometry)).
pub const OBJECT_FORMAT_NAME: &str = "flexrec-recon-object";

/// Writes what an exported ONNX graph needs of one object (see `tests/python/export_onnx.py`):
/// tensors `template` (`[V, 3]` f32, unit frame), `subset` (`[Vd]` i64: the full vertex of each
/// decimated vertex), `carry_index` (`[V, 3]` i64, into `subset`) and `carry_weight` (`[V, 3]`
/// f32); metadata `format`, `format_version`, `name`, `vertices`, `decimate_to`.
pub(crate) fn save_object(
    path: &Path,
    name: &str,
    decimate_to: usize,
    geom: &PreparedGeometry,
) -> Result<()> {
    let f32s = |v: &mut dyn Iterator<Item = f32>| v.flat_map(f32::to_le_bytes).collect();
    let i64s =
        |v: &mut dyn Iterator<Item = u32>| v.flat_map(|i| i64::from(i).to_le_bytes()).collect();
    let n = geom.full.len();
    let tensors = vec![
        (
            "template".to_owned(),
            Dtype::F32,
            vec![n, 3],
            f32s(&mut geom.full.iter().flatten().copied()),
        ),
        (
            "subset".to_owned(),
            Dtype::I64,
            vec![geom.dec_source.len()],
            i64s(&mut geom.dec_source.iter().copied()),
        ),
        (
            "carry_index".to_owned(),
            Dtype::I64,
            vec![n, 3],
            i64s(&mut geom.carry.iter().flat_map(|c| c.idx)),
        ),
        (
            "carry_weight".to_owned(),
            Dtype::F32,
            vec![n, 3],
            f32s(&mut geom.carry.iter().flat_map(|c| c.w)),
        ),
    ];
    let meta = HashMap::from([
        ("format".to_owned(), OBJECT_FORMAT_NAME.to_owned()),
        ("format_version".to_owned(), FORMAT_VERSION.to_string()),
        ("name".to_owned(), name.to_owned()),
        ("vertices".to_owned(), n.to_string()),
        ("decimate_to".to_owned(), decimate_to.to_string()),
    ]);
    write_file(path, &tensors, meta)
}

mod erased {
    /// Object-safe JSON serialisation for the metadata helper.
    pub trait Json {
        fn to_json(&self) -> String;
    }

    impl<T: serde::Serialize> Json for T {
        fn to_json(&self) -> String {
            serde_json::to_string(self).unwrap_or_else(|_| "null".into())
        }
    }
}

fn read(path: &Path) -> Result<Vec<u8>> {
    std::fs::read(path).map_err(|source| ReconError::Io {
        path: path.to_path_buf(),
        source,
    })
}

fn parse_info(path: &Path, meta: &HashMap<String, String>) -> Result<CheckpointInfo> {
    let get = |k: &str| {
        meta.get(k)
            .ok_or_else(|| bad(path, format!("metadata key {k:?}"), "no such key"))
    };
    let format = get("format")?;
    if format != FORMAT_NAME {
        return Err(bad(
            path,
            format!("format {FORMAT_NAME:?}"),
            format!("format {format:?}"),
        ));
    }
    let version = get("format_version")?;
    if version.parse::<u32>().ok() != Some(FORMAT_VERSION) {
        return Err(bad(
            path,
            format!("format_version {FORMAT_VERSION}"),
            format!("format_version {version}"),
        ));
    }
    let arch: ArchConfig = serde_json::from_str(get("arch")?)
        .map_err(|e| bad(path, "an `arch` JSON object", e.to_string()))?;
    arch.validate()
        .map_err(|e| bad(path, "valid architecture sizes", e.to_string()))?;
    let kind = get("input_kind")?;
    if kind != arch.input_kind.name() {
        return Err(bad(
            path,
            format!("input_kind equal to the arch's {}", arch.input_kind),
            kind.clone(),
        ));
    }
    let train: Option<TrainConfig> = serde_json::from_str(get("train_config")?)
        .map_err(|e| bad(path, "a `train_config` JSON object or null", e.to_string()))?;
    let num = |k: &str| -> Result<u64> {
        let v = get(k)?;
        v.parse()
            .map_err(|_| bad(path, format!("an integer {k}"), v.clone()))
    };
    let selection = match meta.get("selection") {
        Some(text) => Some(
            serde_json::from_str(text)
                .map_err(|e| bad(path, "a `selection` JSON object", e.to_string()))?,
        ),
        None => None,
    };
    Ok(CheckpointInfo {
        format_version: FORMAT_VERSION,
        arch,
        train,
        epoch: num("epoch")? as usize,
        global_step: num("global_step")? as usize,
        seed: num("seed")?,
        selection,
    })
}

fn header(path: &Path, bytes: &[u8]) -> Result<HashMap<String, String>> {
    let (_, meta) = SafeTensors::read_metadata(bytes).map_err(|e| {
        bad(
            path,
            "a safetensors file",
            format!("unreadable header: {e}"),
        )
    })?;
    meta.metadata().clone().ok_or_else(|| {
        bad(
            path,
            format!("{FORMAT_NAME} metadata"),
            "a header without metadata",
        )
    })
}

/// Copies the checkpoint `src` to `dst` (through a temporary file) with `selection` in its
/// metadata; every tensor and every other metadata value is kept.
pub fn write_selected(src: &Path, dst: &Path, selection: &Selection) -> Result<()> {
    let bytes = read(src)?;
    let mut meta = header(src, &bytes)?;
    parse_info(src, &meta)?;
    let st = SafeTensors::deserialize(&bytes).map_err(|e| {
        bad(
            src,
            "a safetensors file",
            format!("unreadable tensors: {e}"),
        )
    })?;
    let tensors: Vec<(String, Dtype, Vec<usize>, Vec<u8>)> = st
        .tensors()
        .into_iter()
        .map(|(name, v)| (name, v.dtype(), v.shape().to_vec(), v.data().to_vec()))
        .collect();
    meta.insert(
        "selection".to_owned(),
        serde_json::to_string(selection).unwrap_or_else(|_| "null".into()),
    );
    write_file(dst, &tensors, meta)
}

/// Reads and checks a checkpoint's metadata (the tensors are not checked).
pub fn read_checkpoint_info(path: &Path) -> Result<CheckpointInfo> {
    let bytes = read(path)?;
    parse_info(path, &header(path, &bytes)?)
}

/// Loads a checkpoint: the model, the optimiser state if present, and the metadata. With
/// `expected`, a checkpoint of another input kind is refused.
pub(crate) fn load(
    path: &Path,
    expected: Option<InputKind>,
) -> Result<(Net, Option<AdamW>, CheckpointInfo)> {
    let bytes = read(path)?;
    let info = parse_info(path, &header(path, &bytes)?)?;
    if let Some(kind) = expected
        && kind != info.arch.input_kind
    {
        return Err(bad(
            path,
            format!("input kind {kind}"),
            format!("input kind {}", info.arch.input_kind),
        ));
    }
    let st = SafeTensors::deserialize(&bytes).map_err(|e| {
        bad(
            path,
            "a safetensors file",
            format!("unreadable tensors: {e}"),
        )
    })?;
    let net = Net::new(&info.arch, info.seed)?;
    let fetch = |name: &str, shape: &[usize]| -> Result<Tensor> {
        let v = st.tensor(name).map_err(|_| {
            bad(
                path,
                format!("tensor {name} of shape {shape:?}"),
                "no such tensor",
            )
        })?;
        if v.dtype() != Dtype::F32 || v.shape() != shape {
            return Err(bad(
                path,
                format!("tensor {name}: f32 of shape {shape:?}"),
                format!("{:?} of shape {:?}", v.dtype(), v.shape()),
            ));
        }
        let data: Vec<f32> = v
            .data()
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect();
        if !data.iter().all(|x| x.is_finite()) {
            return Err(bad(
                path,
                format!("finite values in {name}"),
                "a non-finite value",
            ));
        }
        Ok(Tensor::from_vec(data, shape, &Device::Cpu)?)
    };
    for (name, var) in net.params.entries() {
        var.set(&fetch(&format!("param.{name}"), var.dims())?)?;
    }
    let expected_params = net.params.entries().len();
    let found_params = st
        .names()
        .iter()
        .filter(|n| n.starts_with("param."))
        .count();
    if found_params != expected_params {
        return Err(bad(
            path,
            format!("{expected_params} parameter tensors"),
            format!("{found_params}"),
        ));
    }
    let opt = if header(path, &bytes)?.get("optimizer").map(String::as_str) == Some("adamw") {
        let mut o = AdamW::new(&net.params)?;
        for (i, (name, var)) in net.params.entries().iter().enumerate() {
            o.m[i] = fetch(&format!("adam.m.{name}"), var.dims())?;
            o.v[i] = fetch(&format!("adam.v.{name}"), var.dims())?;
        }
        let meta = header(path, &bytes)?;
        o.step = meta
            .get("adam_step")
            .and_then(|s| s.parse().ok())
            .ok_or_else(|| bad(path, "an integer adam_step", "none"))?;
        Some(o)
    } else {
        None
    };
    Ok((net, opt, info))
}
