//! The parameter store (seeded initialisation, names for the checkpoint) and AdamW.

use candle_core::backprop::GradStore;
use candle_core::{DType, Device, Tensor, Var};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::Result;

/// How a parameter starts.
#[derive(Debug, Clone, Copy)]
pub(crate) enum Init {
    /// Uniform in `±1/sqrt(fan_in)` (PyTorch's default for linear layers).
    FanIn(usize),
    /// Uniform in `±bound`.
    Uniform(f32),
    /// All zeros.
    Zeros,
    /// All ones.
    Ones,
    /// These values (their count is the parameter's size).
    Values(&'static [f32]),
}

/// Named trainable tensors, in creation order.
#[derive(Debug)]
pub(crate) struct Params {
    entries: Vec<(String, Var)>,
    rng: ChaCha8Rng,
}

impl Params {
    /// An empty store whose initialisation draws from `seed`.
    pub fn new(seed: u64) -> Self {
        Self {
            entries: Vec::new(),
            rng: ChaCha8Rng::seed_from_u64(seed ^ 0x005E_ED0F_F1E7),
        }
    }

    /// Adds a parameter and returns its tensor (it shares storage with the variable, so an
    /// optimiser step shows in it).
    pub fn add(&mut self, name: String, shape: &[usize], init: Init) -> Result<Tensor> {
        let n: usize = shape.iter().product();
        let data: Vec<f32> = match init {
            Init::FanIn(fan_in) => {
                let b = 1.0 / (fan_in.max(1) as f32).sqrt();
                (0..n).map(|_| self.rng.random_range(-b..=b)).collect()
            }
            Init::Uniform(b) => (0..n).map(|_| self.rng.random_range(-b..=b)).collect(),
            Init::Zeros => vec![0.0; n],
            Init::Ones => vec![1.0; n],
            Init::Values(v) => {
                if v.len() != n {
                    return Err(crate::ReconError::Config {
                        option: "parameter initialisation",
                        reason: format!("{name}: {} values for {n} scalars", v.len()),
                    });
                }
                v.to_vec()
            }
        };
        let var = Var::from_tensor(&Tensor::from_vec(data, shape, &Device::Cpu)?)?;
        let t = var.as_tensor().clone();
        self.entries.push((name, var));
        Ok(t)
    }

    /// The parameters, in creation order.
    pub fn entries(&self) -> &[(String, Var)] {
        &self.entries
    }

    /// Total number of scalars.
    pub fn count(&self) -> usize {
        self.entries.iter().map(|(_, v)| v.elem_count()).sum()
    }
}

/// AdamW (decoupled weight decay) with bias correction and global gradient-norm clipping.
#[derive(Debug)]
pub(crate) struct AdamW {
    /// First moments, one per parameter.
    pub m: Vec<Tensor>,
    /// Second moments, one per parameter.
    pub v: Vec<Tensor>,
    /// Steps taken.
    pub step: u64,
    beta1: f64,
    beta2: f64,
    eps: f64,
}

impl AdamW {
    /// Zero moments for `params`.
    pub fn new(params: &Params) -> Result<Self> {
        let zeros = |v: &Var| Tensor::zeros(v.shape(), DType::F32, &Device::Cpu);
        Ok(Self {
            m: params
                .entries()
                .iter()
                .map(|(_, v)| zeros(v))
                .collect::<Result<_, _>>()?,
            v: params
                .entries()
                .iter()
                .map(|(_, v)| zeros(v))
                .collect::<Result<_, _>>()?,
            step: 0,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
        })
    }

    /// One update; returns the gradient norm before clipping. Parameters without a gradient
    /// (not used by this batch) only decay.
    pub fn step(
        &mut self,
        params: &Params,
        grads: &GradStore,
        lr: f64,
        weight_decay: f64,
        clip: f64,
    ) -> Result<f64> {
        let mut sq = 0.0f64;
        for (_, var) in params.entries() {
            if let Some(g) = grads.get(var.as_tensor()) {
                sq += f64::from(g.sqr()?.sum_all()?.to_scalar::<f32>()?);
            }
        }
        let norm = sq.sqrt();
        let scale = if clip > 0.0 && norm > clip {
            clip / norm
        } else {
            1.0
        };
        self.step += 1;
        let t = self.step as i32;
        let bc1 = 1.0 - self.beta1.powi(t);
        let bc2 = 1.0 - self.beta2.powi(t);
        for (i, (_, var)) in params.entries().iter().enumerate() {
            let p = var.as_tensor();
            let decayed = if weight_decay > 0.0 {
                p.affine(1.0 - lr * weight_decay, 0.0)?
            } else {
                p.clone()
            };
            let Some(g) = grads.get(p) else {
                if weight_decay > 0.0 {
                    var.set(&decayed)?;
                }
                continue;
            };
            let g = g.affine(scale, 0.0)?;
            self.m[i] = (self.m[i].affine(self.beta1, 0.0)? + g.affine(1.0 - self.beta1, 0.0)?)?;
            self.v[i] =
                (self.v[i].affine(self.beta2, 0.0)? + g.sqr()?.affine(1.0 - self.beta2, 0.0)?)?;
            let denom = self.v[i]
                .affine(1.0 / bc2, 0.0)?
                .sqrt()?
                .affine(1.0, self.eps)?;
            let upd = self.m[i].affine(1.0 / bc1, 0.0)?.div(&denom)?;
            var.set(&(decayed - upd.affine(lr, 0.0)?)?)?;
        }
        Ok(norm)
    }
}
