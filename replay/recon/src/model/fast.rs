//! The fast CPU inference path: the trained parameters evaluated without autograd, with
//! `nalgebra`'s matrix products (runtime-dispatched SIMD), the per-frame latent folded into
//! the coupling MLPs' first-layer bias, the flow on the decimated template and the vertices
//! split into one chunk per thread.

use std::path::Path;
use std::sync::Arc;
use std::time::Instant;

use nalgebra::{DMatrix, Point3};

use super::checkpoint;
use super::config::ArchConfig;
use super::geom::{PreparedGeometry, Template, TriMesh};
use super::knn::knn_graph;
use super::net::{self, Net, cloud_input, robot_features};
use super::train::par_map;
use super::{HISTORY, History, InputKind};
use crate::{ReconError, Result};

/// Options of the inference path. Build with [`InferenceOptions::builder`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct InferenceOptions {
    /// Worker threads (chunks of vertices and clouds per thread).
    pub threads: usize,
    /// Compute `W_z z + b` of each coupling block once per frame instead of `W [x_a; z]` per
    /// vertex.
    pub fold_bias: bool,
    /// Run the flow on every template vertex instead of the decimated ones plus the carry.
    pub flow_on_full: bool,
}

impl InferenceOptions {
    /// A builder with the defaults.
    pub fn builder() -> InferenceOptionsBuilder {
        InferenceOptionsBuilder {
            o: InferenceOptions::default(),
        }
    }
}

impl Default for InferenceOptions {
    fn default() -> Self {
        Self {
            threads: 1,
            fold_bias: true,
            flow_on_full: false,
        }
    }
}

/// Builder of [`InferenceOptions`].
#[derive(Debug, Clone)]
pub struct InferenceOptionsBuilder {
    o: InferenceOptions,
}

impl InferenceOptionsBuilder {
    /// Worker threads (at least 1). Default 1.
    pub fn threads(mut self, n: usize) -> Self {
        self.o.threads = n.max(1);
        self
    }

    /// Fold the latent into the first-layer bias. Default true.
    pub fn fold_bias(mut self, on: bool) -> Self {
        self.o.fold_bias = on;
        self
    }

    /// Flow every template vertex (no decimation). Default false.
    pub fn flow_on_full(mut self, on: bool) -> Self {
        self.o.flow_on_full = on;
        self
    }

    /// The options.
    pub fn build(self) -> InferenceOptions {
        self.o
    }
}

/// A dense layer, `W: (out, in)` column-major.
#[derive(Debug, Clone)]
pub(crate) struct Dense {
    w: DMatrix<f32>,
    b: Vec<f32>,
}

impl Dense {
    pub(crate) fn from(l: &net::Linear) -> Result<Self> {
        let (o, i) = l.w.dims2()?;
        let w = DMatrix::from_row_slice(o, i, &l.w.flatten_all()?.to_vec1::<f32>()?);
        let b = match &l.b {
            Some(b) => b.to_vec1::<f32>()?,
            None => vec![0.0; o],
        };
        Ok(Self { w, b })
    }

    /// `x: (in, n)` to `(out, n)`.
    pub(crate) fn apply(&self, x: &DMatrix<f32>, relu: bool) -> DMatrix<f32> {
        let mut y = DMatrix::<f32>::zeros(self.w.nrows(), x.ncols());
        y.gemm(1.0, &self.w, x, 0.0);
        add_bias(&mut y, &self.b, relu);
        y
    }

    fn apply_vec(&self, x: &[f32]) -> Vec<f32> {
        (0..self.w.nrows())
            .map(|r| self.b[r] + (0..x.len()).map(|c| self.w[(r, c)] * x[c]).sum::<f32>())
            .collect()
    }
}

fn add_bias(y: &mut DMatrix<f32>, b: &[f32], relu: bool) {
    for mut col in y.column_iter_mut() {
        for (v, bb) in col.iter_mut().zip(b) {
            *v += bb;
            if relu && *v < 0.0 {
                *v = 0.0;
            }
        }
    }
}

#[derive(Debug, Clone)]
struct FastLn {
    g: Vec<f32>,
    b: Vec<f32>,
}

impl FastLn {
    fn from(l: &net::LayerNorm) -> Result<Self> {
        Ok(Self {
            g: l.g.to_vec1()?,
            b: l.b.to_vec1()?,
        })
    }

    fn apply(&self, x: &[f32]) -> Vec<f32> {
        let n = x.len() as f32;
        let mean = x.iter().sum::<f32>() / n;
        let var = x.iter().map(|v| (v - mean) * (v - mean)).sum::<f32>() / n;
        let inv = 1.0 / (var + net::LN_EPS as f32).sqrt();
        x.iter()
            .zip(self.g.iter().zip(&self.b))
            .map(|(v, (g, b))| (v - mean) * inv * g + b)
            .collect()
    }
}

#[derive(Debug, Clone)]
struct FastPointEncoder {
    l1: Dense,
    l2: Dense,
    /// `l3` split into the columns of `h` and of the graph max-pool.
    l3a: Dense,
    l3b: DMatrix<f32>,
    l4: Dense,
}

impl FastPointEncoder {
    fn from(e: &net::PointEncoder) -> Result<Self> {
        let l3 = Dense::from(&e.l3)?;
        let c = l3.w.ncols() / 2;
        Ok(Self {
            l1: Dense::from(&e.l1)?,
            l2: Dense::from(&e.l2)?,
            l3a: Dense {
                w: l3.w.columns(0, c).into_owned(),
                b: l3.b.clone(),
            },
            l3b: l3.w.columns(c, c).into_owned(),
            l4: Dense::from(&e.l4)?,
        })
    }

    fn encode(&self, pts: &[[f32; 3]], k: usize) -> Vec<f32> {
        let m = pts.len();
        let x = DMatrix::from_fn(3, m, |r, c| pts[c][r]);
        let h1 = self.l2.apply(&self.l1.apply(&x, true), true);
        let graph = knn_graph(pts, k);
        let ch = h1.nrows();
        let mut g = DMatrix::<f32>::from_element(ch, m, f32::NEG_INFINITY);
        let h1s = h1.as_slice();
        for (i, dst) in g.as_mut_slice().chunks_exact_mut(ch).enumerate() {
            for &j in &graph[i * k..(i + 1) * k] {
                let src = &h1s[j as usize * ch..(j as usize + 1) * ch];
                for (d, s) in dst.iter_mut().zip(src) {
                    *d = d.max(*s);
                }
            }
        }
        let mut h2 = DMatrix::<f32>::zeros(self.l3a.w.nrows(), m);
        h2.gemm(1.0, &self.l3a.w, &h1, 0.0);
        h2.gemm(1.0, &self.l3b, &g, 1.0);
        add_bias(&mut h2, &self.l3a.b, true);
        let code: Vec<f32> = h2
            .row_iter()
            .map(|r| r.iter().copied().fold(f32::NEG_INFINITY, f32::max))
            .collect();
        self.l4.apply_vec(&code)
    }
}

#[derive(Debug, Clone)]
struct FastAttention {
    ln_q: FastLn,
    ln_kv: FastLn,
    wq: Dense,
    wk: Dense,
    wv: Dense,
    wo: Dense,
    ln_ff: FastLn,
    ff1: Dense,
    ff2: Dense,
    ln_out: FastLn,
    heads: usize,
}

impl FastAttention {
    fn from(a: &net::Attention) -> Result<Self> {
        Ok(Self {
            ln_q: FastLn::from(&a.ln_q)?,
            ln_kv: FastLn::from(&a.ln_kv)?,
            wq: Dense::from(&a.wq)?,
            wk: Dense::from(&a.wk)?,
            wv: Dense::from(&a.wv)?,
            wo: Dense::from(&a.wo)?,
            ln_ff: FastLn::from(&a.ln_ff)?,
            ff1: Dense::from(&a.ff1)?,
            ff2: Dense::from(&a.ff2)?,
            ln_out: FastLn::from(&a.ln_out)?,
            heads: a.heads,
        })
    }

    fn forward(&self, q: &[Vec<f32>], kv: &[Vec<f32>]) -> Vec<f32> {
        let d = q[0].len();
        let dh = d / self.heads;
        let keys: Vec<Vec<f32>> = kv
            .iter()
            .map(|t| self.wk.apply_vec(&self.ln_kv.apply(t)))
            .collect();
        let vals: Vec<Vec<f32>> = kv
            .iter()
            .map(|t| self.wv.apply_vec(&self.ln_kv.apply(t)))
            .collect();
        let scale = 1.0 / (dh as f32).sqrt();
        let mut pooled = vec![0.0f32; d];
        for x in q {
            let qq = self.wq.apply_vec(&self.ln_q.apply(x));
            let mut o = vec![0.0f32; d];
            for h in 0..self.heads {
                let r = h * dh..(h + 1) * dh;
                let logits: Vec<f32> = keys
                    .iter()
                    .map(|k| {
                        qq[r.clone()]
                            .iter()
                            .zip(&k[r.clone()])
                            .map(|(a, b)| a * b)
                            .sum::<f32>()
                            * scale
                    })
                    .collect();
                let mx = logits.iter().copied().fold(f32::NEG_INFINITY, f32::max);
                let e: Vec<f32> = logits.iter().map(|l| (l - mx).exp()).collect();
                let z: f32 = e.iter().sum();
                for (w, v) in e.iter().zip(&vals) {
                    for c in r.clone() {
                        o[c] += w / z * v[c];
                    }
                }
            }
            let att = self.wo.apply_vec(&o);
            let x1: Vec<f32> = x.iter().zip(&att).map(|(a, b)| a + b).collect();
            let f = self.ff2.apply_vec(
                &self
                    .ff1
                    .apply_vec(&self.ln_ff.apply(&x1))
                    .into_iter()
                    .map(|v| v.max(0.0))
                    .collect::<Vec<_>>(),
            );
            for c in 0..d {
                pooled[c] += (x1[c] + f[c]) / q.len() as f32;
            }
        }
        self.ln_out.apply(&pooled)
    }
}

#[derive(Debug, Clone)]
struct FastCoupling {
    a: Vec<usize>,
    b: Vec<usize>,
    /// `(H, |A|)`.
    wx: DMatrix<f32>,
    /// `(H, cond)` with the first layer's bias.
    wc: Dense,
    /// `[wx | wc]`, for the unfolded variant.
    w_full: DMatrix<f32>,
    l2: Dense,
    l3: Dense,
    /// Rows of `l3`, contiguous.
    l3_rows: Vec<Vec<f32>>,
}

fn dot(a: &[f32], b: &[f32]) -> f32 {
    // Eight partial sums so that the loop vectorises.
    let mut acc = [0.0f32; 8];
    let (ca, cb) = (a.chunks_exact(8), b.chunks_exact(8));
    let tail: f32 = ca
        .remainder()
        .iter()
        .zip(cb.remainder())
        .map(|(x, y)| x * y)
        .sum();
    for (x, y) in ca.zip(cb) {
        for k in 0..8 {
            acc[k] += x[k] * y[k];
        }
    }
    acc.iter().sum::<f32>() + tail
}

/// The inference model.
#[derive(Debug, Clone)]
pub struct Reconstructor {
    arch: ArchConfig,
    options: InferenceOptions,
    robot: Option<(Dense, Vec<Vec<f32>>)>,
    points: Option<(FastPointEncoder, Vec<Vec<f32>>)>,
    attention: Option<FastAttention>,
    shape: Option<(Dense, Dense, Dense)>,
    flow: Vec<FastCoupling>,
    local: Option<super::local::FastLocal>,
    cloud: Option<super::cloud::FastCloud>,
    fusion: Option<super::fusion::FastFusion>,
    /// How the checkpoint was chosen on validation data, if it was.
    selection: Option<super::Selection>,
}

/// A template prepared for inference: normalisation, decimation, carry and the shape code,
/// computed once per object.
#[derive(Debug, Clone)]
pub struct PreparedObject {
    template: Arc<Template>,
    decimate_to: usize,
    geom: PreparedGeometry,
    shape_code: Vec<f32>,
    /// What the local decoder precomputes per object (local-contact models only).
    local: Option<super::local::LocalObject>,
    /// What the cloud decoder precomputes per object: its calibration (local-cloud models only).
    cloud: Option<Arc<super::cloud::CloudObject>>,
}

impl PreparedObject {
    /// The template.
    pub fn template(&self) -> &Arc<Template> {
        &self.template
    }

    /// Vertices the flow runs on (decimated).
    pub fn flow_vertices(&self) -> usize {
        self.geom.dec.len()
    }

    /// Writes this object's decimation and carry (the file `tests/python/export_onnx.py
    /// --object` reads to export a model for this template; format in
    /// [`OBJECT_FORMAT_NAME`](super::OBJECT_FORMAT_NAME)).
    pub fn save_geometry(&self, path: &Path) -> Result<()> {
        checkpoint::save_object(path, self.template.name(), self.decimate_to, &self.geom)
    }
}

fn rows(t: &candle_core::Tensor) -> Result<Vec<Vec<f32>>> {
    Ok(t.to_vec2::<f32>()?)
}

impl Reconstructor {
    /// Loads a checkpoint; with `expected`, a checkpoint of another input kind is refused.
    pub fn load(path: &Path, expected: Option<InputKind>) -> Result<Self> {
        let (net, _, info) = checkpoint::load(path, expected)?;
        let mut m = Self::from_net(&net)?;
        m.selection = info.selection;
        Ok(m)
    }

    /// How the checkpoint was chosen on validation data (none for a checkpoint written before
    /// model selection, or by training without validation data).
    pub fn selection(&self) -> Option<&super::Selection> {
        self.selection.as_ref()
    }

    pub(crate) fn from_net(n: &Net) -> Result<Self> {
        let robot = match (&n.robot, &n.robot_pos) {
            (Some(l), Some(p)) => Some((Dense::from(l)?, rows(p)?)),
            _ => None,
        };
        let points = match (&n.points, &n.points_pos) {
            (Some(e), Some(p)) => Some((FastPointEncoder::from(e)?, rows(p)?)),
            _ => None,
        };
        let flow = n
            .flow
            .iter()
            .map(|c| {
                let wx = Dense::from(&c.wx)?.w;
                let wc = Dense::from(&c.wc)?;
                let h = wx.nrows();
                let mut w_full = DMatrix::zeros(h, wx.ncols() + wc.w.ncols());
                w_full.columns_mut(0, wx.ncols()).copy_from(&wx);
                w_full
                    .columns_mut(wx.ncols(), wc.w.ncols())
                    .copy_from(&wc.w);
                let l3 = Dense::from(&c.l3)?;
                let l3_rows =
                    l3.w.row_iter()
                        .map(|r| r.iter().copied().collect())
                        .collect();
                Ok(FastCoupling {
                    l3,
                    l3_rows,
                    a: c.a.clone(),
                    b: c.b.clone(),
                    wx,
                    wc,
                    w_full,
                    l2: Dense::from(&c.l2)?,
                })
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(Self {
            arch: n.arch.clone(),
            options: InferenceOptions::default(),
            robot,
            points,
            attention: n.attention.as_ref().map(FastAttention::from).transpose()?,
            shape: n
                .shape
                .as_ref()
                .map(|s| -> Result<_> {
                    Ok((
                        Dense::from(&s.l1)?,
                        Dense::from(&s.l2)?,
                        Dense::from(&s.l3)?,
                    ))
                })
                .transpose()?,
            flow,
            local: n
                .local
                .as_ref()
                .map(super::local::FastLocal::from_net)
                .transpose()?,
            cloud: n
                .cloud
                .as_ref()
                .map(|c| super::cloud::FastCloud::from_net(c, n.arch.input_kind))
                .transpose()?,
            fusion: n
                .fusion
                .as_ref()
                .map(super::fusion::FastFusion::from_net)
                .transpose()?,
            selection: None,
        })
    }

    /// A randomly initialised model of `arch` (the flow starts as the identity): for
    /// benchmarks, whose speed does not depend on the weights.
    pub fn untrained(arch: &ArchConfig, seed: u64) -> Result<Self> {
        Self::from_net(&Net::new(arch, seed)?)
    }

    /// The same model with other options.
    pub fn with_options(mut self, options: InferenceOptions) -> Self {
        self.options = options;
        self
    }

    /// The options in use.
    pub fn options(&self) -> InferenceOptions {
        self.options
    }

    /// The architecture.
    pub fn arch(&self) -> &ArchConfig {
        &self.arch
    }

    /// Prepares an object (decimation, carry, shape code; for the local decoder its normals,
    /// areas and extent); do it once per object.
    pub fn prepare(&self, template: &Arc<Template>) -> PreparedObject {
        if self.local.is_some() && self.fusion.is_none() {
            return PreparedObject {
                template: template.clone(),
                decimate_to: 0,
                geom: PreparedGeometry::new(template, 0),
                shape_code: Vec::new(),
                local: Some(super::local::LocalObject::new(template)),
                cloud: None,
            };
        }
        if self.cloud.is_some() || self.fusion.is_some() {
            // The calibration samples the template; it fails only for a template without area,
            // which `Template::new` refuses. Such an object then has no calibration, and
            // predicting it is an error naming it.
            let cloud = super::cloud::CloudObject::calibrated(
                template,
                self.arch.input_kind.nominal_points(),
                self.arch.cloud_calibration,
            )
            .map_err(|e| {
                tracing::warn!(
                    object = template.name(),
                    "cannot calibrate the cloud decoder: {e}"
                )
            })
            .ok()
            .map(Arc::new);
            return PreparedObject {
                template: template.clone(),
                decimate_to: 0,
                geom: PreparedGeometry::new(template, 0),
                shape_code: Vec::new(),
                local: self
                    .fusion
                    .is_some()
                    .then(|| super::local::LocalObject::new(template)),
                cloud,
            };
        }
        let geom = PreparedGeometry::new(template, self.arch.decimate_to);
        let shape_code = match &self.shape {
            Some(shape) => {
                let x = DMatrix::from_fn(3, geom.dec.len(), |r, c| geom.dec[c][r]);
                let h = shape.1.apply(&shape.0.apply(&x, true), true);
                let pooled: Vec<f32> = h
                    .row_iter()
                    .map(|r| r.iter().copied().fold(f32::NEG_INFINITY, f32::max))
                    .collect();
                shape.2.apply_vec(&pooled)
            }
            None => Vec::new(),
        };
        PreparedObject {
            template: template.clone(),
            decimate_to: self.arch.decimate_to,
            geom,
            shape_code,
            local: None,
            cloud: None,
        }
    }

    /// The local decoder's parts and the object's, or `None` for a Real-NVP model.
    fn local_parts<'a>(
        &'a self,
        obj: &'a PreparedObject,
    ) -> Result<Option<(&'a super::local::FastLocal, &'a super::local::LocalObject)>> {
        match (&self.local, &obj.local) {
            (Some(l), Some(o)) => Ok(Some((l, o))),
            (None, _) => Ok(None),
            (Some(_), None) => Err(ReconError::Input {
                what: format!("object {}", obj.template.name()),
                reason:
                    "was prepared by a model without the local decoder; prepare it with this model"
                        .into(),
            }),
        }
    }

    /// The fusion gate, for a local-fusion model.
    pub fn fusion(&self) -> Option<&super::fusion::FastFusion> {
        self.fusion.as_ref()
    }

    /// The cloud decoder's parts and the object's, or `None` for another model.
    fn cloud_parts<'a>(
        &'a self,
        obj: &'a PreparedObject,
    ) -> Result<Option<(&'a super::cloud::FastCloud, &'a super::cloud::CloudObject)>> {
        match (&self.cloud, &obj.cloud) {
            (Some(c), Some(o)) => Ok(Some((c, o))),
            (None, _) => Ok(None),
            (Some(_), None) => Err(ReconError::Input {
                what: format!("object {}", obj.template.name()),
                reason: "has no cloud calibration: prepare it with this local-cloud model".into(),
            }),
        }
    }

    /// The flow condition `[latent; shape code]` of one frame.
    fn condition(&self, obj: &PreparedObject, history: &History) -> Result<Vec<f32>> {
        history.validate(self.arch.input_kind, "history")?;
        let attention = self.attention.as_ref().ok_or_else(|| ReconError::Config {
            option: "decoder",
            reason: format!("a {} model has no Real-NVP condition", self.arch.decoder),
        })?;
        let frame = obj.geom.frame;
        let robot_tokens = match (&self.robot, &history.robot) {
            (Some((enc, pos)), Some(steps)) => Some(
                robot_features(steps, &frame, self.arch.force_scale)
                    .iter()
                    .zip(pos)
                    .map(|(f, p)| enc.apply_vec(f).iter().zip(p).map(|(a, b)| a + b).collect())
                    .collect::<Vec<Vec<f32>>>(),
            ),
            _ => None,
        };
        let point_tokens = match &self.points {
            Some((enc, pos)) => {
                let (m, k) = (self.arch.cloud_points, self.arch.knn);
                let codes = par_map(
                    &history.clouds,
                    self.options.threads,
                    "recon-cloud",
                    |_, c| enc.encode(&cloud_input(c, &frame, m), k),
                );
                Some(
                    codes
                        .iter()
                        .zip(pos)
                        .map(|(c, p)| c.iter().zip(p).map(|(a, b)| a + b).collect())
                        .collect::<Vec<Vec<f32>>>(),
                )
            }
            None => None,
        };
        let latent = match (robot_tokens, point_tokens) {
            (Some(r), Some(p)) => attention.forward(&r, &p),
            (Some(t), None) | (None, Some(t)) => {
                attention.forward(std::slice::from_ref(&t[HISTORY - 1]), &t)
            }
            (None, None) => {
                return Err(ReconError::Input {
                    what: "history".into(),
                    reason: format!("no inputs for a {} model", self.arch.input_kind),
                });
            }
        };
        let mut cond = latent;
        cond.extend_from_slice(&obj.shape_code);
        Ok(cond)
    }

    /// The flow on one chunk of unit-frame points (in place).
    fn flow_chunk(&self, pts: &mut [[f32; 3]], cond: &[f32], biases: &[Vec<f32>]) {
        let n = pts.len();
        for (blk, bias) in self.flow.iter().zip(biases) {
            let hdim = blk.wx.nrows();
            let h0 = if self.options.fold_bias {
                // h = relu(W_x x_a + (W_z z + b)): |A| multiply-adds per hidden unit.
                let mut h = DMatrix::<f32>::zeros(hdim, n);
                let wx = blk.wx.as_slice();
                for (col, p) in h.as_mut_slice().chunks_exact_mut(hdim).zip(pts.iter()) {
                    col.copy_from_slice(bias);
                    for (j, &a) in blk.a.iter().enumerate() {
                        let x = p[a];
                        for (v, w) in col.iter_mut().zip(&wx[j * hdim..(j + 1) * hdim]) {
                            *v += w * x;
                        }
                    }
                    for v in col.iter_mut() {
                        *v = v.max(0.0);
                    }
                }
                h
            } else {
                let na = blk.a.len();
                let x = DMatrix::from_fn(na + cond.len(), n, |r, c| {
                    if r < na {
                        pts[c][blk.a[r]]
                    } else {
                        cond[r - na]
                    }
                });
                let mut h = DMatrix::<f32>::zeros(hdim, n);
                h.gemm(1.0, &blk.w_full, &x, 0.0);
                add_bias(&mut h, &blk.wc.b, true);
                h
            };
            let h = blk.l2.apply(&h0, true);
            // The output layer has 2|B| <= 4 rows: explicit dot products over rows of l3.
            let nb = blk.b.len();
            for (col, p) in h.as_slice().chunks_exact(hdim).zip(pts.iter_mut()) {
                for (j, &b) in blk.b.iter().enumerate() {
                    let s = (blk.l3.b[j] + dot(&blk.l3_rows[j], col)).tanh();
                    let t = blk.l3.b[nb + j] + dot(&blk.l3_rows[nb + j], col);
                    p[b] = p[b] * s.exp() + t;
                }
            }
        }
    }

    /// The deformed full-resolution vertices (unit frame) of one frame.
    fn predict_unit(&self, obj: &PreparedObject, history: &History) -> Result<Vec<[f32; 3]>> {
        if self.local.is_some() || self.cloud.is_some() {
            let frame = obj.geom.frame;
            return Ok(self
                .predict(obj, history)?
                .iter()
                .map(|p| frame.to_unit([p.x, p.y, p.z]))
                .collect());
        }
        let cond = self.condition(obj, history)?;
        let biases: Vec<Vec<f32>> = self.flow.iter().map(|b| b.wc.apply_vec(&cond)).collect();
        let mut pts = if self.options.flow_on_full {
            obj.geom.full.clone()
        } else {
            obj.geom.dec.clone()
        };
        let threads = self.options.threads.max(1);
        if threads == 1 || pts.len() < 64 {
            self.flow_chunk(&mut pts, &cond, &biases);
        } else {
            let chunk = pts.len().div_ceil(threads);
            std::thread::scope(|s| {
                for (c, part) in pts.chunks_mut(chunk).enumerate() {
                    let (cond, biases) = (&cond, &biases);
                    std::thread::Builder::new()
                        .name(format!("recon-flow-{c}"))
                        .spawn_scoped(s, move || self.flow_chunk(part, cond, biases))
                        .expect("spawning a flow thread");
                }
            });
        }
        let full = if self.options.flow_on_full {
            pts
        } else {
            obj.geom.carry_vertices(&pts)
        };
        if let Some(i) = full.iter().position(|p| !p.iter().all(|v| v.is_finite())) {
            return Err(ReconError::Mesh {
                what: "prediction".into(),
                reason: format!("vertex {i} is not finite"),
            });
        }
        Ok(full)
    }

    /// The deformed template vertices (world, m), in the template's vertex order.
    pub fn predict(&self, obj: &PreparedObject, history: &History) -> Result<Vec<Point3<f64>>> {
        if let Some(fusion) = &self.fusion {
            let (Some((local, lobj)), Some(cobj)) = (self.local_parts(obj)?, &obj.cloud) else {
                return Err(ReconError::Input {
                    what: format!("object {}", obj.template.name()),
                    reason: "has no cloud calibration: prepare it with this local-fusion model"
                        .into(),
                });
            };
            return fusion.predict(local, lobj, cobj, history);
        }
        if let Some((local, lobj)) = self.local_parts(obj)? {
            return local.predict(lobj, history);
        }
        if let Some((cloud, cobj)) = self.cloud_parts(obj)? {
            return cloud.predict(cobj, history);
        }
        let frame = obj.geom.frame;
        Ok(self
            .predict_unit(obj, history)?
            .into_iter()
            .map(|u| frame.to_world(u))
            .collect())
    }

    /// The deformed template as a mesh (world, m; the template's triangles).
    pub fn predict_mesh(&self, obj: &PreparedObject, history: &History) -> Result<TriMesh> {
        Ok(TriMesh {
            vertices: self.predict(obj, history)?,
            triangles: obj.geom.triangles.clone(),
        })
    }
}

/// Inference speed on one thread count.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Throughput {
    /// Worker threads.
    pub threads: usize,
    /// Frames timed (after one warm-up frame).
    pub frames: usize,
    /// Frames per second, end to end (inputs to full-resolution world vertices).
    pub frames_per_second: f64,
    /// Mean time per frame (ms).
    pub mean_ms: f64,
    /// Median time per frame (ms): less sensitive than the mean to other load on the machine.
    pub median_ms: f64,
    /// Median time of the encoder alone (ms): the history's inputs to the per-frame latent and
    /// the coupling layers' folded biases; the decoder (the flow on the template's vertices and
    /// the barycentric carry to the full mesh) takes the rest of `median_ms`.
    pub encoder_median_ms: f64,
}

/// Measures end-to-end inference frames per second of `model` (with its other options) on
/// each of `threads`, batch 1, `frames` frames of `history` each.
pub fn measure_throughput(
    model: &Reconstructor,
    obj: &PreparedObject,
    history: &History,
    frames: usize,
    threads: &[usize],
) -> Result<Vec<Throughput>> {
    threads
        .iter()
        .map(|&t| {
            let m = model.clone().with_options(InferenceOptions {
                threads: t.max(1),
                ..model.options
            });
            m.predict(obj, history)?;
            let n = frames.max(1);
            let mut times = Vec::with_capacity(n);
            let t0 = Instant::now();
            for _ in 0..n {
                let t1 = Instant::now();
                std::hint::black_box(m.predict(obj, history)?);
                times.push(t1.elapsed().as_secs_f64());
            }
            let secs = t0.elapsed().as_secs_f64();
            times.sort_by(f64::total_cmp);
            let mut enc = Vec::with_capacity(n);
            for _ in 0..n {
                let t1 = Instant::now();
                if let Some((local, lobj)) = m.local_parts(obj)? {
                    // The local decoder's encoder: the contact (first touch, indentation,
                    // stiffness) and the predicted spread.
                    std::hint::black_box(local.encode(lobj, history)?);
                } else if let Some((_, cobj)) = m.cloud_parts(obj)? {
                    // The cloud decoder's encoder: the per-vertex evidence of the frame's cloud.
                    let cloud = history.clouds.last().ok_or_else(|| ReconError::Input {
                        what: "history".into(),
                        reason: "a local-cloud model needs a point cloud".into(),
                    })?;
                    std::hint::black_box(cobj.evidence(cloud));
                } else {
                    let cond = m.condition(obj, history)?;
                    let biases: Vec<Vec<f32>> =
                        m.flow.iter().map(|b| b.wc.apply_vec(&cond)).collect();
                    std::hint::black_box(biases);
                }
                enc.push(t1.elapsed().as_secs_f64());
            }
            enc.sort_by(f64::total_cmp);
            Ok(Throughput {
                threads: t.max(1),
                frames: n,
                frames_per_second: n as f64 / secs,
                mean_ms: 1000.0 * secs / n as f64,
                median_ms: 1000.0 * times[n / 2],
                encoder_median_ms: 1000.0 * enc[n / 2],
            })
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use candle_core::{Device, Tensor};
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    use super::*;
    use crate::model::config::TrainConfig;
    use crate::model::synthetic;
    use crate::model::train::candle_predict;

    /// A model whose flow is not the identity.
    fn perturbed(arch: &ArchConfig) -> Net {
        let net = Net::new(arch, 3).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        for (name, var) in net.params.entries() {
            if name.contains(".l3.") {
                let v: Vec<f32> = (0..var.elem_count())
                    .map(|_| rng.random_range(-0.3..0.3))
                    .collect();
                var.set(&Tensor::from_vec(v, var.shape(), &Device::Cpu).unwrap())
                    .unwrap();
            }
        }
        net
    }

    fn small_arch(kind: InputKind) -> ArchConfig {
        ArchConfig::builder(kind)
            .embed(16)
            .heads(2)
            .ffn(32)
            .shape_code(8)
            .shape_hidden(16)
            .point_hidden(8)
            .point_graph(16)
            .knn(4)
            .cloud_points(64)
            .flow_blocks(4)
            .flow_hidden(16)
            .decimate_to(150)
            .build()
            .unwrap()
    }

    #[test]
    fn fast_path_matches_candle_for_every_kind() {
        let radii = [0.08, 0.06, 0.05];
        let template = synthetic::ellipsoid_template("egg", radii, 3).unwrap();
        for kind in InputKind::ALL {
            let arch = small_arch(kind);
            let net = perturbed(&arch);
            let exs = synthetic::examples(&template, radii, 3, kind, 2, 80, 5);
            let cfg = TrainConfig::builder()
                .loss_samples(50)
                .gt_samples(50)
                .build()
                .unwrap();
            let reference = candle_predict(&net, &cfg, &exs).unwrap();
            for threads in [1, 2] {
                for fold_bias in [true, false] {
                    let fast = Reconstructor::from_net(&net).unwrap().with_options(
                        InferenceOptions::builder()
                            .threads(threads)
                            .fold_bias(fold_bias)
                            .build(),
                    );
                    let obj = fast.prepare(&template);
                    for (ex, want) in exs.iter().zip(&reference) {
                        let got = fast.predict_unit(&obj, &ex.history).unwrap();
                        let moved = got
                            .iter()
                            .zip(&obj.geom.full)
                            .map(|(a, b)| crate::model::geom::dist2(*a, *b))
                            .fold(0.0f32, f32::max);
                        assert!(moved > 1e-6, "{kind}: the perturbed flow moved nothing");
                        for (a, b) in got.iter().zip(want) {
                            let d = crate::model::geom::dist2(*a, *b).sqrt();
                            assert!(
                                d < 1e-4,
                                "{kind} threads {threads} fold {fold_bias}: {a:?} vs {b:?}"
                            );
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn checkpoint_round_trip_is_exact() {
        let arch = small_arch(InputKind::RobotKinect);
        let net = perturbed(&arch);
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("m.safetensors");
        let info = checkpoint::CheckpointInfo {
            format_version: checkpoint::FORMAT_VERSION,
            arch: arch.clone(),
            train: None,
            epoch: 3,
            global_step: 7,
            seed: 3,
            selection: None,
        };
        checkpoint::save(&path, &net, None, &info).unwrap();
        assert_eq!(checkpoint::read_checkpoint_info(&path).unwrap(), info);
        let radii = [0.08, 0.06, 0.05];
        let template = synthetic::ellipsoid_template("egg", radii, 3).unwrap();
        let ex = &synthetic::examples(&template, radii, 3, InputKind::RobotKinect, 1, 80, 1)[0];
        let a = Reconstructor::from_net(&net).unwrap();
        let b = Reconstructor::load(&path, Some(InputKind::RobotKinect)).unwrap();
        let (oa, ob) = (a.prepare(&template), b.prepare(&template));
        assert_eq!(
            a.predict(&oa, &ex.history).unwrap(),
            b.predict(&ob, &ex.history).unwrap()
        );
    }
}
