//! The differentiable model (candle): encoders, history fusion, template shape code and the
//! conditional Real-NVP. The fast inference path in `fast.rs` evaluates the same parameters.

use candle_core::{D, DType, Device, Tensor};

use super::config::ArchConfig;
use super::geom::{UnitFrame, fixed_subset};
use super::params::{Init, Params};
use super::{HISTORY, RobotStep, robot_layout};
use crate::Result;

/// Features per robot step fed to the robot encoder: force / force_scale (3), contact point in
/// the unit frame (3; zero when not in contact), contact flag (1).
pub(crate) const ROBOT_IN: usize = 7;

/// The coordinate subsets the coupling blocks condition on, cycled: block `k` keeps
/// `MASKS[k % 6]` and transforms the other coordinates.
pub(crate) const MASKS: [&[usize]; 6] = [&[0], &[1, 2], &[1], &[0, 2], &[2], &[0, 1]];

/// The coordinates a block transforms.
pub(crate) fn transformed(a: &[usize]) -> Vec<usize> {
    (0..3).filter(|j| !a.contains(j)).collect()
}

/// Robot encoder inputs of one history.
pub(crate) fn robot_features(
    steps: &[RobotStep; HISTORY],
    frame: &UnitFrame,
    force_scale: f32,
) -> [[f32; ROBOT_IN]; HISTORY] {
    steps.map(|s| {
        let f = robot_layout::FORCE;
        let c = robot_layout::CONTACT_POINT;
        let flag = if s[robot_layout::CONTACT_FLAG] > 0.5 {
            1.0
        } else {
            0.0
        };
        let cp = if flag > 0.0 {
            frame.to_unit([f64::from(s[c]), f64::from(s[c + 1]), f64::from(s[c + 2])])
        } else {
            [0.0; 3]
        };
        [
            s[f] / force_scale,
            s[f + 1] / force_scale,
            s[f + 2] / force_scale,
            cp[0],
            cp[1],
            cp[2],
            flag,
        ]
        .map(|v| v.clamp(-INPUT_CLAMP, INPUT_CLAMP))
    })
}

/// One cloud as the point encoder sees it: unit frame, `m` points (see `fixed_subset`).
pub(crate) fn cloud_input(cloud: &[[f32; 3]], frame: &UnitFrame, m: usize) -> Vec<[f32; 3]> {
    let unit: Vec<[f32; 3]> = cloud
        .iter()
        .map(|p| {
            frame
                .to_unit([f64::from(p[0]), f64::from(p[1]), f64::from(p[2])])
                .map(|v| v.clamp(-INPUT_CLAMP, INPUT_CLAMP))
        })
        .collect();
    fixed_subset(&unit, m)
}

/// A linear layer, `y = x W^T + b`, `W: (out, in)`.
#[derive(Debug, Clone)]
pub(crate) struct Linear {
    pub w: Tensor,
    pub b: Option<Tensor>,
}

impl Linear {
    pub(crate) fn new(
        p: &mut Params,
        name: &str,
        i: usize,
        o: usize,
        bias: bool,
        zero: bool,
    ) -> Result<Self> {
        let init = if zero { Init::Zeros } else { Init::FanIn(i) };
        let w = p.add(format!("{name}.weight"), &[o, i], init)?;
        let b = if bias {
            let init = if zero { Init::Zeros } else { Init::FanIn(i) };
            Some(p.add(format!("{name}.bias"), &[o], init)?)
        } else {
            None
        };
        Ok(Self { w, b })
    }

    /// `x: (n, in)` to `(n, out)`.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let y = x.matmul(&self.w.t()?)?;
        Ok(match &self.b {
            Some(b) => y.broadcast_add(b)?,
            None => y,
        })
    }

    /// Any leading shape: `(..., in)` to `(..., out)`.
    fn forward_nd(&self, x: &Tensor) -> Result<Tensor> {
        let dims = x.dims().to_vec();
        let i = *dims.last().unwrap_or(&1);
        let n = x.elem_count() / i.max(1);
        let y = self.forward(&x.reshape((n, i))?)?;
        let mut out = dims;
        if let Some(last) = out.last_mut() {
            *last = y.dim(1)?;
        }
        Ok(y.reshape(out)?)
    }
}

/// Layer normalisation over the last dimension.
#[derive(Debug, Clone)]
pub(crate) struct LayerNorm {
    pub g: Tensor,
    pub b: Tensor,
}

/// LayerNorm epsilon, shared with the fast path.
pub(crate) const LN_EPS: f64 = 1e-5;

impl LayerNorm {
    fn new(p: &mut Params, name: &str, d: usize) -> Result<Self> {
        Ok(Self {
            g: p.add(format!("{name}.weight"), &[d], Init::Ones)?,
            b: p.add(format!("{name}.bias"), &[d], Init::Zeros)?,
        })
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let mean = x.mean_keepdim(D::Minus1)?;
        let xc = x.broadcast_sub(&mean)?;
        let var = xc.sqr()?.mean_keepdim(D::Minus1)?;
        let xn = xc.broadcast_div(&var.affine(1.0, LN_EPS)?.sqrt()?)?;
        Ok(xn.broadcast_mul(&self.g)?.broadcast_add(&self.b)?)
    }
}

/// FoldingNet-style point-set encoder: point-wise MLP, a k-NN graph max-pool layer, a
/// point-wise layer on `[h; maxpool_kNN(h)]`, a global max-pool and a linear map to the
/// embedding. Permutation invariant.
#[derive(Debug, Clone)]
pub(crate) struct PointEncoder {
    pub l1: Linear,
    pub l2: Linear,
    pub l3: Linear,
    pub l4: Linear,
}

impl PointEncoder {
    fn new(p: &mut Params, name: &str, a: &ArchConfig) -> Result<Self> {
        Ok(Self {
            l1: Linear::new(p, &format!("{name}.l1"), 3, a.point_hidden, true, false)?,
            l2: Linear::new(
                p,
                &format!("{name}.l2"),
                a.point_hidden,
                a.point_hidden,
                true,
                false,
            )?,
            l3: Linear::new(
                p,
                &format!("{name}.l3"),
                2 * a.point_hidden,
                a.point_graph,
                true,
                false,
            )?,
            l4: Linear::new(
                p,
                &format!("{name}.l4"),
                a.point_graph,
                a.embed,
                true,
                false,
            )?,
        })
    }

    /// `pts: (C, M, 3)`, `knn`: `C·M·k` global row indices; returns `(C, embed)`.
    fn forward(&self, pts: &Tensor, knn: &Tensor, k: usize) -> Result<Tensor> {
        let (c, m, _) = pts.dims3()?;
        let x = pts.reshape((c * m, 3))?;
        let h1 = self.l2.forward(&self.l1.forward(&x)?.relu()?)?.relu()?;
        let ch = h1.dim(1)?;
        let g = h1.index_select(knn, 0)?.reshape((c * m, k, ch))?.max(1)?;
        let h2 = self.l3.forward(&Tensor::cat(&[&h1, &g], 1)?)?.relu()?;
        let code = h2.reshape((c, m, h2.dim(1)?))?.max(1)?;
        self.l4.forward(&code)
    }
}

/// Template shape encoder (PointNet: point-wise MLP, global max-pool, linear).
#[derive(Debug, Clone)]
pub(crate) struct ShapeEncoder {
    pub l1: Linear,
    pub l2: Linear,
    pub l3: Linear,
}

impl ShapeEncoder {
    /// `v: (V, 3)` to `(1, shape_code)`.
    pub fn forward(&self, v: &Tensor) -> Result<Tensor> {
        let h = self.l2.forward(&self.l1.forward(v)?.relu()?)?.relu()?;
        self.l3.forward(&h.max_keepdim(0)?)
    }
}

/// One attention block: `q + MHA(LN(q), LN(kv))`, then `+ FFN(LN(.))`.
#[derive(Debug, Clone)]
pub(crate) struct Attention {
    pub ln_q: LayerNorm,
    pub ln_kv: LayerNorm,
    pub wq: Linear,
    pub wk: Linear,
    pub wv: Linear,
    pub wo: Linear,
    pub ln_ff: LayerNorm,
    pub ff1: Linear,
    pub ff2: Linear,
    pub ln_out: LayerNorm,
    pub heads: usize,
}

impl Attention {
    fn new(p: &mut Params, name: &str, a: &ArchConfig) -> Result<Self> {
        let d = a.embed;
        Ok(Self {
            ln_q: LayerNorm::new(p, &format!("{name}.ln_q"), d)?,
            ln_kv: LayerNorm::new(p, &format!("{name}.ln_kv"), d)?,
            wq: Linear::new(p, &format!("{name}.wq"), d, d, true, false)?,
            wk: Linear::new(p, &format!("{name}.wk"), d, d, true, false)?,
            wv: Linear::new(p, &format!("{name}.wv"), d, d, true, false)?,
            wo: Linear::new(p, &format!("{name}.wo"), d, d, true, false)?,
            ln_ff: LayerNorm::new(p, &format!("{name}.ln_ff"), d)?,
            ff1: Linear::new(p, &format!("{name}.ff1"), d, a.ffn, true, false)?,
            ff2: Linear::new(p, &format!("{name}.ff2"), a.ffn, d, true, false)?,
            ln_out: LayerNorm::new(p, &format!("{name}.ln_out"), d)?,
            heads: a.heads,
        })
    }

    /// `q: (B, Nq, D)`, `kv: (B, Nk, D)`; returns the pooled `(B, D)` (mean over the queries).
    fn forward(&self, q: &Tensor, kv: &Tensor) -> Result<Tensor> {
        let (b, nq, d) = q.dims3()?;
        let nk = kv.dim(1)?;
        let (h, dh) = (self.heads, d / self.heads);
        let split = |t: Tensor, n: usize| -> Result<Tensor> {
            Ok(t.reshape((b, n, h, dh))?.transpose(1, 2)?.contiguous()?)
        };
        let qn = self.ln_q.forward(q)?;
        let kvn = self.ln_kv.forward(kv)?;
        let qh = split(self.wq.forward_nd(&qn)?, nq)?;
        let kh = split(self.wk.forward_nd(&kvn)?, nk)?;
        let vh = split(self.wv.forward_nd(&kvn)?, nk)?;
        let att = (qh.matmul(&kh.t()?.contiguous()?)? / (dh as f64).sqrt())?;
        let att = candle_nn::ops::softmax_last_dim(&att)?;
        let o = att
            .matmul(&vh)?
            .transpose(1, 2)?
            .contiguous()?
            .reshape((b, nq, d))?;
        let x = (q + self.wo.forward_nd(&o)?)?;
        let f = self
            .ff2
            .forward_nd(&self.ff1.forward_nd(&self.ln_ff.forward(&x)?)?.relu()?)?;
        let x = (x + f)?;
        self.ln_out.forward(&x.mean(1)?)
    }
}

/// One conditional affine coupling block on 3-D points.
#[derive(Debug, Clone)]
pub(crate) struct Coupling {
    /// Coordinates the block conditions on (kept).
    pub a: Vec<usize>,
    /// Coordinates the block transforms.
    pub b: Vec<usize>,
    /// First layer, point part `(H, |A|)`, no bias.
    pub wx: Linear,
    /// First layer, condition part `(H, cond)`, with the layer's bias.
    pub wc: Linear,
    pub l2: Linear,
    /// Output `(2|B|, H)`: log-scale then translation; zero-initialised (identity flow).
    pub l3: Linear,
}

/// The whole differentiable model.
#[derive(Debug)]
pub(crate) struct Net {
    pub arch: ArchConfig,
    pub params: Params,
    pub robot: Option<Linear>,
    pub robot_pos: Option<Tensor>,
    pub points: Option<PointEncoder>,
    pub points_pos: Option<Tensor>,
    /// The attention block (Real-NVP models only).
    pub attention: Option<Attention>,
    /// The template shape encoder (Real-NVP models only).
    pub shape: Option<ShapeEncoder>,
    /// The coupling blocks (empty for the local decoder).
    pub flow: Vec<Coupling>,
    /// The local contact decoder (local-contact models only).
    pub local: Option<super::local::LocalNet>,
    /// The local cloud decoder (local-cloud models only).
    pub cloud: Option<super::cloud::CloudNet>,
    /// The fusion gate (local-fusion models only; their robot decoder is `local`).
    pub fusion: Option<super::fusion::FusionNet>,
}

/// One batch, as tensors.
#[derive(Debug)]
pub(crate) struct BatchTensors {
    /// `(B, HISTORY, ROBOT_IN)`.
    pub robot: Option<Tensor>,
    /// `(B·HISTORY, M, 3)` and the k-NN graph as `B·HISTORY·M·k` global row indices.
    pub clouds: Option<(Tensor, Tensor)>,
    /// Decimated vertices of each distinct template in the batch, `(V_u, 3)`.
    pub templates: Vec<Tensor>,
    /// Index into `templates` per example, `(B,)` u32.
    pub template_of: Tensor,
    /// All examples' decimated vertices stacked, `(N_tot, 3)`.
    pub y0: Tensor,
    /// One-hot assignment of the stacked vertices to their examples, `(N_tot, B)` f32 (a
    /// matrix product spreads the per-example biases; its backward is a product too, unlike
    /// the scatter-add of a gather).
    pub example_of: Tensor,
}

impl Net {
    /// A freshly initialised model.
    pub fn new(arch: &ArchConfig, seed: u64) -> Result<Self> {
        arch.validate()?;
        let a = arch;
        let mut p = Params::new(seed);
        // The per-vertex decoders have none of the flow's parts.
        let (local, cloud, fusion) = match a.decoder {
            super::Decoder::LocalContact => {
                (Some(super::local::LocalNet::new(&mut p, a)?), None, None)
            }
            super::Decoder::LocalCloud => {
                (None, Some(super::cloud::CloudNet::new(&mut p, a)?), None)
            }
            super::Decoder::LocalFusion => (
                Some(super::local::LocalNet::new(&mut p, a)?),
                None,
                Some(super::fusion::FusionNet::new(&mut p, a)?),
            ),
            super::Decoder::RealNvp => (None, None, None),
        };
        if local.is_some() || cloud.is_some() {
            return Ok(Self {
                arch: arch.clone(),
                params: p,
                robot: None,
                robot_pos: None,
                points: None,
                points_pos: None,
                attention: None,
                shape: None,
                flow: Vec::new(),
                local,
                cloud,
                fusion,
            });
        }
        let d = a.embed;
        let (robot, robot_pos) = if a.input_kind.uses_robot() {
            (
                Some(Linear::new(&mut p, "robot.enc", ROBOT_IN, d, true, false)?),
                Some(p.add("robot.pos".into(), &[HISTORY, d], Init::Uniform(0.02))?),
            )
        } else {
            (None, None)
        };
        let (points, points_pos) = if a.input_kind.uses_points() {
            (
                Some(PointEncoder::new(&mut p, "points.enc", a)?),
                Some(p.add("points.pos".into(), &[HISTORY, d], Init::Uniform(0.02))?),
            )
        } else {
            (None, None)
        };
        let attention = Attention::new(&mut p, "fusion", a)?;
        let shape = ShapeEncoder {
            l1: Linear::new(&mut p, "shape.l1", 3, a.shape_hidden, true, false)?,
            l2: Linear::new(
                &mut p,
                "shape.l2",
                a.shape_hidden,
                a.shape_hidden,
                true,
                false,
            )?,
            l3: Linear::new(
                &mut p,
                "shape.l3",
                a.shape_hidden,
                a.shape_code,
                true,
                false,
            )?,
        };
        let cond = d + a.shape_code;
        let h = a.flow_hidden;
        let mut flow = Vec::with_capacity(a.flow_blocks);
        for k in 0..a.flow_blocks {
            let am = MASKS[k % MASKS.len()].to_vec();
            let bm = transformed(&am);
            let name = format!("flow.{k}");
            // The first layer W [x_a; c] + b is stored as its two column blocks.
            let wx = Linear::new(&mut p, &format!("{name}.wx"), am.len(), h, false, false)?;
            let wc = Linear::new(&mut p, &format!("{name}.wc"), cond, h, true, false)?;
            let l2 = Linear::new(&mut p, &format!("{name}.l2"), h, h, true, false)?;
            let l3 = Linear::new(&mut p, &format!("{name}.l3"), h, 2 * bm.len(), true, true)?;
            flow.push(Coupling {
                a: am,
                b: bm,
                wx,
                wc,
                l2,
                l3,
            });
        }
        Ok(Self {
            arch: arch.clone(),
            params: p,
            robot,
            robot_pos,
            points,
            points_pos,
            attention: Some(attention),
            shape: Some(shape),
            flow,
            local: None,
            cloud: None,
            fusion: None,
        })
    }

    fn real_nvp_parts(&self) -> Result<(&Attention, &ShapeEncoder)> {
        match (&self.attention, &self.shape) {
            (Some(a), Some(s)) => Ok((a, s)),
            _ => Err(crate::ReconError::Config {
                option: "decoder",
                reason: format!("a {} model has no Real-NVP condition", self.arch.decoder),
            }),
        }
    }

    /// The per-example flow condition `[latent; shape code]`, `(B, embed + shape_code)`.
    pub fn condition(&self, batch: &BatchTensors) -> Result<Tensor> {
        let (attention, shape) = self.real_nvp_parts()?;
        let robot_tokens = match (&self.robot, &self.robot_pos, &batch.robot) {
            (Some(enc), Some(pos), Some(r)) => Some(enc.forward_nd(r)?.broadcast_add(pos)?),
            _ => None,
        };
        let point_tokens = match (&self.points, &self.points_pos, &batch.clouds) {
            (Some(enc), Some(pos), Some((pts, knn))) => {
                let e = enc.forward(pts, knn, self.arch.knn)?;
                let b = e.dim(0)? / HISTORY;
                Some(
                    e.reshape((b, HISTORY, self.arch.embed))?
                        .broadcast_add(pos)?,
                )
            }
            _ => None,
        };
        let latent = match (robot_tokens, point_tokens) {
            // Cross-attention: every robot step queries the Kinect steps.
            (Some(r), Some(p)) => attention.forward(&r, &p)?,
            // Self-attention pooled to the last token (only its query is needed).
            (Some(t), None) | (None, Some(t)) => {
                attention.forward(&t.narrow(1, HISTORY - 1, 1)?, &t)?
            }
            (None, None) => {
                return Err(crate::ReconError::Input {
                    what: "batch".into(),
                    reason: format!("no inputs for a {} model", self.arch.input_kind),
                });
            }
        };
        let codes = batch
            .templates
            .iter()
            .map(|v| shape.forward(v))
            .collect::<Result<Vec<_>>>()?;
        let codes = Tensor::cat(&codes, 0)?.index_select(&batch.template_of, 0)?;
        Ok(Tensor::cat(&[&latent, &codes], 1)?)
    }

    /// The flow on stacked points `y: (N, 3)` with per-example conditions `(B, C)` and the
    /// `(N, B)` one-hot assignment of points to examples.
    pub fn flow(&self, y: &Tensor, cond: &Tensor, example_of: &Tensor) -> Result<Tensor> {
        let mut y = y.clone();
        for blk in &self.flow {
            let bias = example_of.matmul(&blk.wc.forward(cond)?)?;
            let ai = index_tensor(&blk.a)?;
            let xa = y.index_select(&ai, 1)?;
            let h = blk.wx.forward(&xa)?.add(&bias)?.relu()?;
            let h = blk.l2.forward(&h)?.relu()?;
            let st = blk.l3.forward(&h)?;
            let nb = blk.b.len();
            let s = st.narrow(1, 0, nb)?.tanh()?;
            let t = st.narrow(1, nb, nb)?;
            let xb = y.index_select(&index_tensor(&blk.b)?, 1)?;
            let xb = xb.mul(&s.exp()?)?.add(&t)?;
            let cols = (0..3)
                .map(|j| match blk.b.iter().position(|&b| b == j) {
                    Some(pos) => xb.narrow(1, pos, 1),
                    None => y.narrow(1, j, 1),
                })
                .collect::<candle_core::Result<Vec<_>>>()?;
            y = Tensor::cat(&cols, 1)?;
        }
        Ok(y)
    }

    /// The flow's outputs on the batch's stacked decimated vertices.
    pub fn forward(&self, batch: &BatchTensors) -> Result<Tensor> {
        let cond = self.condition(batch)?;
        self.flow(&batch.y0, &cond, &batch.example_of)
    }
}

fn index_tensor(idx: &[usize]) -> Result<Tensor> {
    let v: Vec<u32> = idx.iter().map(|&i| i as u32).collect();
    Ok(Tensor::from_vec(v, idx.len(), &Device::Cpu)?)
}

/// `(n, 3)` f32 tensor from points.
pub(crate) fn points_tensor(p: &[[f32; 3]]) -> Result<Tensor> {
    let flat: Vec<f32> = p.iter().flatten().copied().collect();
    Ok(Tensor::from_vec(flat, (p.len(), 3), &Device::Cpu)?)
}

/// Points from an `(n, 3)` tensor.
pub(crate) fn tensor_points(t: &Tensor) -> Result<Vec<[f32; 3]>> {
    let flat = t.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?;
    Ok(flat.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect())
}

/// Inputs are clamped to this magnitude (unit frame, scaled force) so that absurd but finite
/// inputs cannot overflow the network.
pub(crate) const INPUT_CLAMP: f32 = 100.0;
