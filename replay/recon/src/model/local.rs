//! The local contact decoder (`local-contact`): the template deformed only around the stick's
//! contact, by a per-vertex displacement conditioned on the vertex's relation to the contact.
//!
//! **The contact, from the robot data alone.** The poke direction `u` is the stick's axis (the
//! end-effector's tool `z`, horizontal), the tip is `ee_pose * (0, 0, STICK_LENGTH_M)`. The
//! rest contact `p` is where the stick's flat end first touches the undeformed template when
//! it travels along its axis: the nearest template hit of rays on the axis and on three rings of
//! its footprint, and the nearest template vertex inside the footprint (computed per frame from
//! the template, so the plugin needs no state and a history of any length works). The
//! indentation is `d = (tip - p)·u`; out of contact (`d <= 0` or the contact flag off) the
//! template comes out unchanged. The object's stiffness is estimated as `k = F_axial / max(d, 1
//! mm)` with `F_axial = -F·u` the measured force along the stick.
//!
//! **The spread.** One length per frame, predicted from the stiffness estimate and the object's
//! smallest extent `e` (world metres) by four learned numbers: `ln σ = smax(θ3, smin(θ0 + θ1
//! ln(k / 500 N/m), θ2 + ln e))` (smooth minimum and maximum with a temperature of 0.1): a power
//! law in stiffness (softer objects dent wider), capped by the object's size, above a floor.
//!
//! **Per vertex** (`rel = v - p`, `a = rel·u` its depth behind the first-touch plane, `ρ` its
//! distance from the stick axis, `r = |rel|`, `n` its template normal): the window `w = (1 -
//! (r / (c σ))²)²` for `r < c σ`, else 0 (`c` = [`ArchConfig::local_window`]), so a vertex
//! farther than `c σ` from the contact does not move at all. The displacement is `du u + dn n`:
//!
//! * `du = max(0, d - max(a, 0)) · m`: under the stick's end (`ρ <= R`) `m = 1`, so no vertex
//!   stays inside the stick; beyond it `m = w · sigmoid(MLP_dent((ρ - R) / σ, n·u))`, the
//!   learned drag fall-off;
//! * `dn = δ b`, with the profile `b = w · sigmoid(MLP_bulge((ρ - R) / σ, n·u, r / σ, n_z))`
//!   (0 under the stick) and the amplitude `δ = λ ΔV / (Σ b_i A_i + 1e-6 m²)` that puts back
//!   the volume `ΔV` the dent removed (`A_i` the vertex areas, `λ` learned, 1 at the start):
//!   the displaced material goes where the object bulges.
//!
//! Every feature is invariant to rotations about the vertical axis and to the object's place in
//! the world, so rotating a poke about `z` needs no augmentation: the features do not change.
//!
//! Training ([`train_local`]) fits the per-vertex correspondence (the simulated ground truth has
//! the template's topology): the mean squared vertex error in mm². The paper's losses stay as the
//! validation metrics ([`crate::training`]).

use std::collections::HashMap;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Instant;

use candle_core::{Device, Tensor};
use nalgebra::{DMatrix, Point3, Quaternion, UnitQuaternion, Vector3};

use super::checkpoint::{self, CheckpointInfo};
use super::config::{ArchConfig, TrainConfig};
use super::fast::Dense;
use super::geom::{Template, TriMesh};
use super::net::{Linear, Net};
use super::params::{Init, Params};
use super::train::{LossParts, TrainEvent, TrainReport, ValidationPrediction, lr_at};
use super::{Example, HISTORY, History, InputKind, RobotStep, robot_layout};
use crate::{ReconError, Result};
use flexrec_schemas::lab::{STICK_LENGTH_M, STICK_RADIUS_M};

/// Inputs of the dent fall-off MLP: `(ρ - R) / σ`, `n·u`.
const DENT_INPUTS: usize = 2;
/// Inputs of the bulge profile MLP: `(ρ - R) / σ`, `n·u`, `r / σ`, `n_z`.
const BULGE_INPUTS: usize = 4;
/// Temperature of the spread's smooth minimum and maximum (log space).
const SMOOTH_TAU: f32 = 0.1;
/// Reference stiffness of the spread's power law, N/m.
const REFERENCE_STIFFNESS_N_PER_M: f64 = 500.0;
/// The stiffness estimate divides the axial force by at least this indentation, m.
const MIN_STIFFNESS_INDENTATION_M: f64 = 1e-3;
/// The stiffness estimate is kept within these bounds, N/m.
const STIFFNESS_RANGE_N_PER_M: (f64, f64) = (10.0, 1e5);
/// Added to the bulge's area-weighted profile sum, m² (a fiftieth of a vertex's area on the
/// smallest simulated object): the amplitude stays finite when the window holds no bulge.
const GAIN_EPS_M2: f64 = 1e-6;
/// The first-touch rays start this far behind the tip, m.
const RAY_BACKOFF_M: f64 = 2.0;
/// Rays of the first-touch search: three rings of this many, plus the axis.
const RING_RAYS: u32 = 16;

/// The spread parameters' starting values: `θ0 = ln 0.03 m`, no stiffness dependence, a cap at
/// half the smallest extent, a floor at 5 mm (neutral values; training finds the real ones).
const SPREAD_INIT: [f32; 4] = [-3.506_558, 0.0, -std::f32::consts::LN_2, -5.298_317];

/// What the local decoder needs of one template, computed once per object (world frame).
#[derive(Debug, Clone)]
pub struct LocalObject {
    name: String,
    vertices: Vec<Point3<f64>>,
    normals: Vec<Vector3<f64>>,
    areas_m2: Vec<f64>,
    triangles: Vec<[u32; 3]>,
    rest_volume_m3: f64,
    min_extent_m: f64,
}

/// Signed volume of a closed mesh (divergence theorem), m³.
fn volume_m3(vertices: &[Point3<f64>], triangles: &[[u32; 3]]) -> f64 {
    triangles
        .iter()
        .map(|t| {
            let [a, b, c] = t.map(|i| vertices[i as usize].coords);
            a.dot(&b.cross(&c))
        })
        .sum::<f64>()
        / 6.0
}

impl LocalObject {
    /// Normals (area-weighted, unit), vertex areas (a third of the adjacent triangles'), volume
    /// and smallest bounding-box extent of `template`.
    pub fn new(template: &Template) -> Self {
        let mesh = template.mesh();
        let n = mesh.vertices.len();
        let mut normals = vec![Vector3::zeros(); n];
        let mut areas_m2 = vec![0.0; n];
        for t in &mesh.triangles {
            let [a, b, c] = t.map(|i| mesh.vertices[i as usize]);
            let scaled = (b - a).cross(&(c - a));
            let area = scaled.norm() / 6.0;
            for &v in t {
                normals[v as usize] += scaled;
                areas_m2[v as usize] += area;
            }
        }
        for nv in &mut normals {
            let len = nv.norm();
            if len > 0.0 {
                *nv /= len;
            }
        }
        let mut lo = Vector3::repeat(f64::INFINITY);
        let mut hi = Vector3::repeat(f64::NEG_INFINITY);
        for v in &mesh.vertices {
            lo = lo.inf(&v.coords);
            hi = hi.sup(&v.coords);
        }
        let extent = hi - lo;
        Self {
            name: template.name().to_string(),
            rest_volume_m3: volume_m3(&mesh.vertices, &mesh.triangles),
            min_extent_m: extent.min().max(1e-4),
            vertices: mesh.vertices.clone(),
            normals,
            areas_m2,
            triangles: mesh.triangles.clone(),
        }
    }

    /// The template's vertices, world frame.
    pub fn vertices(&self) -> &[Point3<f64>] {
        &self.vertices
    }

    /// The template's unit vertex normals (area-weighted), world frame.
    pub fn normals(&self) -> &[Vector3<f64>] {
        &self.normals
    }

    /// The template's triangles.
    pub fn triangles(&self) -> &[[u32; 3]] {
        &self.triangles
    }

    /// The object's name.
    pub fn name(&self) -> &str {
        &self.name
    }

    /// The smallest side of the template's bounding box, m.
    pub fn min_extent_m(&self) -> f64 {
        self.min_extent_m
    }

    /// Where the stick's flat end, travelling along `u` (unit, world) on the line through `tip`,
    /// first touches the template: the nearest hit of rays on the axis and on three rings of the
    /// footprint, and the nearest template vertex within the stick's radius of the axis.
    pub fn first_touch(&self, tip: &Point3<f64>, u: &Vector3<f64>) -> Option<Point3<f64>> {
        let origin = tip - u * RAY_BACKOFF_M;
        let lateral = {
            let l = Vector3::new(-u.y, u.x, 0.0);
            if l.norm() > 1e-9 {
                l.normalize()
            } else {
                u.cross(&Vector3::x()).normalize()
            }
        };
        let w = u.cross(&lateral);
        let r = STICK_RADIUS_M;
        // Triangles whose footprint across the axis overlaps the stick's square hull.
        let project = |p: &Point3<f64>| {
            let rel = p - origin;
            (rel.dot(&lateral), rel.dot(&w))
        };
        let near: Vec<usize> = self
            .triangles
            .iter()
            .enumerate()
            .filter(|(_, t)| {
                let q = t.map(|i| project(&self.vertices[i as usize]));
                let (x0, x1) = (
                    q.iter().map(|p| p.0).fold(f64::INFINITY, f64::min),
                    q.iter().map(|p| p.0).fold(f64::NEG_INFINITY, f64::max),
                );
                let (y0, y1) = (
                    q.iter().map(|p| p.1).fold(f64::INFINITY, f64::min),
                    q.iter().map(|p| p.1).fold(f64::NEG_INFINITY, f64::max),
                );
                x0 <= r && x1 >= -r && y0 <= r && y1 >= -r
            })
            .map(|(i, _)| i)
            .collect();
        let mut s_touch = f64::INFINITY;
        let mut ray = |o: Point3<f64>| {
            for &t in &near {
                if let Some(s) =
                    ray_triangle(&o, u, self.triangles[t].map(|i| self.vertices[i as usize]))
                {
                    s_touch = s_touch.min(s);
                }
            }
        };
        ray(origin);
        for ring in 1..=3 {
            let rr = r * f64::from(ring) / 3.0;
            for k in 0..RING_RAYS {
                let a = std::f64::consts::TAU * f64::from(k) / f64::from(RING_RAYS);
                ray(origin + (lateral * a.cos() + w * a.sin()) * rr);
            }
        }
        for v in &self.vertices {
            let rel = v - origin;
            let along = rel.dot(u);
            if along > 0.0 && (rel - u * along).norm() <= r {
                s_touch = s_touch.min(along);
            }
        }
        s_touch.is_finite().then(|| origin + u * s_touch)
    }
}

/// Möller–Trumbore, both faces: the ray parameter `s > 0` of the hit, if any.
fn ray_triangle(
    origin: &Point3<f64>,
    dir: &Vector3<f64>,
    [a, b, c]: [Point3<f64>; 3],
) -> Option<f64> {
    let e1 = b - a;
    let e2 = c - a;
    let p = dir.cross(&e2);
    let det = e1.dot(&p);
    if det.abs() < 1e-18 {
        return None;
    }
    let inv = 1.0 / det;
    let tv = origin - a;
    let uu = tv.dot(&p) * inv;
    if !(0.0..=1.0).contains(&uu) {
        return None;
    }
    let q = tv.cross(&e1);
    let vv = dir.dot(&q) * inv;
    if vv < 0.0 || uu + vv > 1.0 {
        return None;
    }
    let s = e2.dot(&q) * inv;
    (s > 1e-12).then_some(s)
}

/// The contact of one frame, from the robot data and the template.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ContactFrame {
    /// Unit poke direction (the stick axis, horizontal), world frame.
    pub direction_world: Vector3<f64>,
    /// Where the stick's end first touched the undeformed template, world frame, m.
    pub rest_contact_world: Point3<f64>,
    /// Indentation `(tip - rest contact)·u`, m (positive).
    pub indentation_m: f64,
    /// Measured force along the stick, pushing it back, N (0 or more).
    pub axial_force_n: f64,
    /// Stiffness estimate `axial force / max(indentation, 1 mm)`, N/m.
    pub stiffness_n_per_m: f64,
}

/// The contact at the last step of `steps`, or `None` out of contact (contact flag off, no
/// first touch on the template, or no indentation).
pub fn contact_frame(obj: &LocalObject, steps: &[RobotStep; HISTORY]) -> Option<ContactFrame> {
    let s = &steps[HISTORY - 1];
    if s[robot_layout::CONTACT_FLAG] <= 0.5 {
        return None;
    }
    let f = |i: usize| f64::from(s[i]);
    let q = robot_layout::EE_ORIENTATION;
    let rot = UnitQuaternion::from_quaternion(Quaternion::new(f(q + 3), f(q), f(q + 1), f(q + 2)));
    let axis = rot * Vector3::z();
    let e = robot_layout::EE_POSITION;
    let tip = Point3::new(f(e), f(e + 1), f(e + 2)) + axis * STICK_LENGTH_M;
    let u = Vector3::new(axis.x, axis.y, 0.0);
    if u.norm() < 1e-6 {
        return None;
    }
    let u = u.normalize();
    let rest = obj.first_touch(&tip, &u)?;
    let d = (tip - rest).dot(&u);
    // Out of contact (or not a number): the template unchanged.
    if d.is_nan() || d <= 0.0 {
        return None;
    }
    let fo = robot_layout::FORCE;
    let force = Vector3::new(f(fo), f(fo + 1), f(fo + 2));
    let axial = (-force.dot(&u)).max(0.0);
    let k = (axial / d.max(MIN_STIFFNESS_INDENTATION_M))
        .clamp(STIFFNESS_RANGE_N_PER_M.0, STIFFNESS_RANGE_N_PER_M.1);
    Some(ContactFrame {
        direction_world: u,
        rest_contact_world: rest,
        indentation_m: d,
        axial_force_n: axial,
        stiffness_n_per_m: k,
    })
}

/// The spread's two inputs: `ln(k / 500 N/m)` and `ln(smallest extent / m)`.
fn spread_inputs(obj: &LocalObject, c: &ContactFrame) -> [f32; 2] {
    [
        (c.stiffness_n_per_m / REFERENCE_STIFFNESS_N_PER_M).ln() as f32,
        obj.min_extent_m.ln() as f32,
    ]
}

/// Smooth minimum and maximum of two numbers (temperature [`SMOOTH_TAU`]), as the candle graph
/// computes them.
fn smooth_min_max(a: f32, b: f32) -> (f32, f32) {
    let mid = 0.5 * (a + b);
    let half = 0.5 * (a - b).abs();
    let soft = SMOOTH_TAU * (1.0 + (-(a - b).abs() / SMOOTH_TAU).exp()).ln();
    (mid - half - soft, mid + half + soft)
}

/// The predicted spread, m.
fn spread_m(theta: &[f32; 4], inputs: [f32; 2]) -> f32 {
    let s1 = theta[0] + theta[1] * inputs[0];
    let s2 = theta[2] + inputs[1];
    let (lo, _) = smooth_min_max(s1, s2);
    let (_, hi) = smooth_min_max(theta[3], lo);
    hi.exp()
}

/// One vertex's relation to the contact (world metres; see the module header).
#[derive(Debug, Clone, Copy)]
struct VertexFeatures {
    /// `max(ρ - R, 0)`, m.
    rho_out_m: f32,
    /// `|v - p|`, m.
    dist_m: f32,
    /// `n·u`.
    n_dot_u: f32,
    /// `n_z`.
    n_z: f32,
    /// Whether the vertex lies within the stick's radius of its axis.
    under: bool,
    /// `max(0, d - max(a, 0))`, m: how far the stick's end face is past the vertex.
    dent_depth_m: f32,
}

fn vertex_features(obj: &LocalObject, c: &ContactFrame, i: usize) -> VertexFeatures {
    let u = c.direction_world;
    let rel = obj.vertices[i] - c.rest_contact_world;
    let a = rel.dot(&u);
    let rho = (rel - u * a).norm();
    let n = obj.normals[i];
    VertexFeatures {
        rho_out_m: (rho - STICK_RADIUS_M).max(0.0) as f32,
        dist_m: rel.norm() as f32,
        n_dot_u: n.dot(&u) as f32,
        n_z: n.z as f32,
        under: rho <= STICK_RADIUS_M,
        dent_depth_m: (c.indentation_m - a.max(0.0)).max(0.0) as f32,
    }
}

/// The window `(1 - (x / c)²)²` of a distance `x` in spreads, 0 from `c` on.
fn window(x_r: f32, c: f32) -> f32 {
    let q = 1.0 - (x_r / c) * (x_r / c);
    if q > 0.0 { q * q } else { 0.0 }
}

pub(super) fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + (-x).exp())
}

/// The candle parameters of the local decoder.
#[derive(Debug, Clone)]
pub(crate) struct LocalNet {
    dent: [Linear; 3],
    bulge: [Linear; 3],
    /// `θ0..θ3` of the spread, `(4,)`.
    spread: Tensor,
    /// `λ`, the bulge's share of the removed volume, `(1,)`.
    volume_gain: Tensor,
    window: f32,
}

pub(super) fn mlp(p: &mut Params, name: &str, inputs: usize, hidden: usize) -> Result<[Linear; 3]> {
    Ok([
        Linear::new(p, &format!("{name}.l1"), inputs, hidden, true, false)?,
        Linear::new(p, &format!("{name}.l2"), hidden, hidden, true, false)?,
        Linear::new(p, &format!("{name}.l3"), hidden, 1, true, false)?,
    ])
}

pub(super) fn mlp_forward(l: &[Linear; 3], x: &Tensor) -> Result<Tensor> {
    let h = l[0].forward(x)?.relu()?;
    let h = l[1].forward(&h)?.relu()?;
    l[2].forward(&h)
}

/// `1 / (1 + exp(-x))` with candle's differentiable operations.
pub(super) fn sigmoid_t(x: &Tensor) -> Result<Tensor> {
    Ok((x.neg()?.exp()? + 1.0)?.recip()?)
}

/// Smooth minimum and maximum of two tensors of one shape.
fn smooth_min_max_t(a: &Tensor, b: &Tensor) -> Result<(Tensor, Tensor)> {
    let tau = f64::from(SMOOTH_TAU);
    let mid = ((a + b)? * 0.5)?;
    let diff = (a - b)?.abs()?;
    let half = (&diff * 0.5)?;
    let soft = ((diff * (-1.0 / tau))?.exp()? + 1.0)?
        .log()?
        .affine(tau, 0.0)?;
    Ok((((&mid - &half)? - &soft)?, ((mid + half)? + soft)?))
}

impl LocalNet {
    /// Fresh parameters for `arch` in `p`.
    pub fn new(p: &mut Params, arch: &ArchConfig) -> Result<Self> {
        let h = arch.local_hidden;
        let dent = mlp(p, "local.dent", DENT_INPUTS, h)?;
        let bulge = mlp(p, "local.bulge", BULGE_INPUTS, h)?;
        let spread = p.add("local.spread".into(), &[4], Init::Values(&SPREAD_INIT))?;
        let volume_gain = p.add("local.volume_gain".into(), &[1], Init::Ones)?;
        Ok(Self {
            dent,
            bulge,
            spread,
            volume_gain,
            window: arch.local_window,
        })
    }
}

#[derive(Debug, Clone)]
pub(super) struct FastMlp([Dense; 3]);

impl FastMlp {
    pub(super) fn from(l: &[Linear; 3]) -> Result<Self> {
        Ok(Self([
            Dense::from(&l[0])?,
            Dense::from(&l[1])?,
            Dense::from(&l[2])?,
        ]))
    }

    /// One output per column of `x`.
    pub(super) fn apply(&self, x: &DMatrix<f32>) -> Vec<f32> {
        let h = self.0[1].apply(&self.0[0].apply(x, true), true);
        self.0[2].apply(&h, false).as_slice().to_vec()
    }
}

/// What the encoder of the local decoder gives per frame: the contact and the spread.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LocalEncoding {
    /// The contact.
    pub contact: ContactFrame,
    /// The predicted spread, m.
    pub spread_m: f32,
}

/// The local decoder's inference path (no autograd).
#[derive(Debug, Clone)]
pub struct FastLocal {
    dent: FastMlp,
    bulge: FastMlp,
    theta: [f32; 4],
    volume_gain: f32,
    window: f32,
}

impl FastLocal {
    pub(crate) fn from_net(n: &LocalNet) -> Result<Self> {
        let t = n.spread.to_vec1::<f32>()?;
        Ok(Self {
            dent: FastMlp::from(&n.dent)?,
            bulge: FastMlp::from(&n.bulge)?,
            theta: [t[0], t[1], t[2], t[3]],
            volume_gain: n.volume_gain.to_vec1::<f32>()?[0],
            window: n.window,
        })
    }

    /// The spread law's numbers `θ0..θ3` (see the module header).
    pub fn spread_parameters(&self) -> [f32; 4] {
        self.theta
    }

    /// The contact and spread of a frame, `None` out of contact.
    pub fn encode(&self, obj: &LocalObject, history: &History) -> Result<Option<LocalEncoding>> {
        history.validate(InputKind::Robot, "history")?;
        let steps = history.robot.as_ref().ok_or_else(|| ReconError::Input {
            what: "history".into(),
            reason: "a local-contact model needs the robot history".into(),
        })?;
        Ok(contact_frame(obj, steps).map(|c| LocalEncoding {
            contact: c,
            spread_m: spread_m(&self.theta, spread_inputs(obj, &c)),
        }))
    }

    /// The deformed template (world, m), in the template's vertex order.
    pub fn predict(&self, obj: &LocalObject, history: &History) -> Result<Vec<Point3<f64>>> {
        let Some(enc) = self.encode(obj, history)? else {
            return Ok(obj.vertices.clone());
        };
        let out = self.displace(obj, &enc);
        if let Some(i) = out
            .iter()
            .position(|p| !p.coords.iter().all(|v| v.is_finite()))
        {
            return Err(ReconError::Mesh {
                what: "prediction".into(),
                reason: format!("vertex {i} of {} is not finite", obj.name),
            });
        }
        Ok(out)
    }

    fn displace(&self, obj: &LocalObject, enc: &LocalEncoding) -> Vec<Point3<f64>> {
        let c = &enc.contact;
        let sigma = enc.spread_m;
        let reach = f64::from(self.window * sigma);
        let n = obj.vertices.len();
        let mut du = vec![0f32; n];
        // Vertices inside the window (the MLPs run on them only).
        let mut inside: Vec<(usize, VertexFeatures)> = Vec::new();
        for (i, du_i) in du.iter_mut().enumerate() {
            let f = vertex_features(obj, c, i);
            if f.under {
                *du_i = f.dent_depth_m;
            }
            if f64::from(f.dist_m) < reach {
                inside.push((i, f));
            }
        }
        let m = inside.len();
        let mut bulge = vec![0f32; m];
        if m > 0 {
            let dent_in = DMatrix::from_fn(DENT_INPUTS, m, |r, k| {
                let f = &inside[k].1;
                [f.rho_out_m / sigma, f.n_dot_u][r]
            });
            let bulge_in = DMatrix::from_fn(BULGE_INPUTS, m, |r, k| {
                let f = &inside[k].1;
                [f.rho_out_m / sigma, f.n_dot_u, f.dist_m / sigma, f.n_z][r]
            });
            let dent = self.dent.apply(&dent_in);
            let prof = self.bulge.apply(&bulge_in);
            for (k, (i, f)) in inside.iter().enumerate() {
                if f.under {
                    continue;
                }
                let w = window(f.dist_m / sigma, self.window);
                du[*i] = f.dent_depth_m * (w * sigmoid(dent[k]));
                bulge[k] = w * sigmoid(prof[k]);
            }
        }
        let u = c.direction_world;
        let mut out: Vec<Point3<f64>> = obj
            .vertices
            .iter()
            .zip(&du)
            .map(|(v, &d)| v + u * f64::from(d))
            .collect();
        let removed = obj.rest_volume_m3 - volume_m3(&out, &obj.triangles);
        let gain: f64 = inside
            .iter()
            .zip(&bulge)
            .map(|((i, _), &b)| f64::from(b) * obj.areas_m2[*i])
            .sum();
        let delta = f64::from(self.volume_gain) * removed / (gain + GAIN_EPS_M2);
        for ((i, _), &b) in inside.iter().zip(&bulge) {
            out[*i] += obj.normals[*i] * (delta * f64::from(b));
        }
        out
    }
}

/// One example prepared for the local decoder's training: its contact (or none), its object.
struct Prepared {
    object: Arc<LocalObject>,
    contact: Option<ContactFrame>,
}

impl Prepared {
    /// `ex` against `object` (its template's [`LocalObject`]).
    fn new(object: Arc<LocalObject>, ex: &Example) -> Self {
        let contact = ex
            .history
            .robot
            .as_ref()
            .and_then(|s| contact_frame(&object, s));
        Self { object, contact }
    }
}

/// The trainer's view of the examples.
struct LocalTrainer<'a> {
    local: &'a LocalNet,
    /// The training frames' then the validation frames'.
    prepared: Vec<Prepared>,
    train_set: &'a [Example],
    val_set: &'a [Example],
}

/// The differentiable loss of a batch (mean squared vertex error, mm²) and its value.
fn batch_loss(local: &LocalNet, batch: &[(&Example, &Prepared)]) -> Result<Option<(Tensor, f64)>> {
    // Frames in contact: the others have the template as their prediction, which the model
    // cannot change.
    let frames: Vec<(&Example, &Prepared, ContactFrame)> = batch
        .iter()
        .filter_map(|(e, p)| p.contact.map(|c| (*e, *p, c)))
        .collect();
    if frames.is_empty() {
        return Ok(None);
    }
    let b = frames.len();
    let mut spread_in = Vec::with_capacity(2 * b);
    let mut rho_out = Vec::new();
    let mut dist = Vec::new();
    let mut n_dot_u = Vec::new();
    let mut n_z = Vec::new();
    let mut under = Vec::new();
    let mut dent_depth = Vec::new();
    let mut area = Vec::new();
    let mut dir = Vec::new();
    let mut normal = Vec::new();
    let mut target = Vec::new();
    let mut frame_of = Vec::new();
    let mut offsets = Vec::with_capacity(b + 1);
    for (k, (ex, p, c)) in frames.iter().enumerate() {
        let obj = &p.object;
        spread_in.extend(spread_inputs(obj, c));
        offsets.push(rho_out.len());
        for i in 0..obj.vertices.len() {
            let f = vertex_features(obj, c, i);
            rho_out.push(f.rho_out_m);
            dist.push(f.dist_m);
            n_dot_u.push(f.n_dot_u);
            n_z.push(f.n_z);
            under.push(if f.under { 1f32 } else { 0.0 });
            dent_depth.push(f.dent_depth_m * 1e3);
            area.push(obj.areas_m2[i] as f32);
            dir.extend(c.direction_world.iter().map(|&x| x as f32));
            normal.extend(obj.normals[i].iter().map(|&x| x as f32));
            let t = ex.ground_truth.vertices[i] - obj.vertices[i];
            target.extend(t.iter().map(|&x| (x * 1e3) as f32));
            frame_of.push(k);
        }
    }
    offsets.push(rho_out.len());
    let n = rho_out.len();
    let dev = &Device::Cpu;
    let col = |v: Vec<f32>| Tensor::from_vec(v, (n, 1), dev);
    let mut onehot = vec![0f32; n * b];
    for (i, &k) in frame_of.iter().enumerate() {
        onehot[i * b + k] = 1.0;
    }
    let onehot = Tensor::from_vec(onehot, (n, b), dev)?;
    // The spread per frame, then per vertex.
    let sin = Tensor::from_vec(spread_in, (b, 2), dev)?;
    let theta = &local.spread;
    let th = |i: usize| theta.narrow(0, i, 1);
    let s1 = sin
        .narrow(1, 0, 1)?
        .broadcast_mul(&th(1)?)?
        .broadcast_add(&th(0)?)?;
    let s2 = sin.narrow(1, 1, 1)?.broadcast_add(&th(2)?)?;
    let (lo, _) = smooth_min_max_t(&s1, &s2)?;
    let floor = th(3)?.broadcast_as((b, 1))?.contiguous()?;
    let (_, ln_sigma) = smooth_min_max_t(&floor, &lo)?;
    let sigma_v = onehot.matmul(&ln_sigma.exp()?)?;
    let x_rho = col(rho_out)?.div(&sigma_v)?;
    let x_r = col(dist)?.div(&sigma_v)?;
    let c = f64::from(local.window);
    let win = (1.0 - (&x_r * (1.0 / c))?.sqr()?)?.relu()?.sqr()?;
    let nu = col(n_dot_u)?;
    let under = col(under)?;
    let outside = (1.0 - &under)?;
    let m = sigmoid_t(&mlp_forward(&local.dent, &Tensor::cat(&[&x_rho, &nu], 1)?)?)?;
    let du = col(dent_depth)?.mul(&(&under + outside.mul(&win)?.mul(&m)?)?)?;
    let prof = sigmoid_t(&mlp_forward(
        &local.bulge,
        &Tensor::cat(&[&x_rho, &nu, &x_r, &col(n_z)?], 1)?,
    )?)?;
    let bprof = outside.mul(&win)?.mul(&prof)?;
    // The volume the predicted dent removes, per frame (outside autograd).
    let du_mm = du.flatten_all()?.to_vec1::<f32>()?;
    let mut removed = Vec::with_capacity(b);
    for (k, (_, p, c)) in frames.iter().enumerate() {
        let obj = &p.object;
        let moved: Vec<Point3<f64>> = obj
            .vertices
            .iter()
            .zip(&du_mm[offsets[k]..offsets[k + 1]])
            .map(|(v, &d)| v + c.direction_world * (f64::from(d) * 1e-3))
            .collect();
        removed.push((obj.rest_volume_m3 - volume_m3(&moved, &obj.triangles)) as f32);
    }
    let gain = onehot
        .t()?
        .contiguous()?
        .matmul(&bprof.mul(&col(area)?)?)?
        .affine(1.0, GAIN_EPS_M2)?;
    let delta = Tensor::from_vec(removed, (b, 1), dev)?
        .div(&gain)?
        .broadcast_mul(&local.volume_gain)?;
    // dn in mm: delta (m) * profile * 1000.
    let dn = onehot.matmul(&delta)?.mul(&bprof)?.affine(1e3, 0.0)?;
    let dirs = Tensor::from_vec(dir, (n, 3), dev)?;
    let normals = Tensor::from_vec(normal, (n, 3), dev)?;
    let pred = (dirs.broadcast_mul(&du)? + normals.broadcast_mul(&dn)?)?;
    let err = (pred - Tensor::from_vec(target, (n, 3), dev)?)?
        .sqr()?
        .sum_keepdim(1)?;
    // The mean over each frame's vertices, then over frames.
    let weights: Vec<f32> = (0..b)
        .flat_map(|k| {
            let nk = offsets[k + 1] - offsets[k];
            std::iter::repeat_n(1.0 / (nk * b) as f32, nk)
        })
        .collect();
    let loss = err.mul(&col(weights)?)?.sum_all()?;
    let value = f64::from(loss.to_scalar::<f32>()?);
    Ok(Some((loss, value)))
}

/// The mean squared vertex error (mm²) of a prediction; `None` without a per-vertex
/// correspondence.
/// The validation record of `vertices` predicted for validation example `i` (`ex`): the mesh
/// and its mean squared vertex error (mm², its root as the distance).
pub(super) fn vertex_prediction(
    i: usize,
    ex: &Example,
    vertices: Vec<Point3<f64>>,
) -> ValidationPrediction {
    let mse = vertex_mse_mm2(&vertices, &ex.ground_truth);
    ValidationPrediction {
        example: i,
        mesh: TriMesh {
            vertices,
            triangles: ex.template.mesh().triangles.clone(),
        },
        loss: LossParts {
            pfd: 0.0,
            roi: 0.0,
            distance: mse.sqrt(),
            total: mse,
        },
    }
}

pub(super) fn vertex_mse_mm2(pred: &[Point3<f64>], gt: &TriMesh) -> f64 {
    let n = pred.len().max(1) as f64;
    pred.iter()
        .zip(&gt.vertices)
        .map(|(p, g)| (p - g).norm_squared() * 1e6)
        .sum::<f64>()
        / n
}

impl EpochTrainer for LocalTrainer<'_> {
    fn train_len(&self) -> usize {
        self.train_set.len()
    }

    fn has_validation(&self) -> bool {
        !self.val_set.is_empty()
    }

    fn batch_loss(&self, ids: &[usize]) -> Result<Option<(Tensor, f64)>> {
        let batch: Vec<(&Example, &Prepared)> = ids
            .iter()
            .map(|&i| (&self.train_set[i], &self.prepared[i]))
            .collect();
        batch_loss(self.local, &batch)
    }

    fn validate(&self) -> Result<Vec<ValidationPrediction>> {
        let fast = FastLocal::from_net(self.local)?;
        self.predict_validation(&fast, self.val_set, self.train_set.len())
    }

    fn summary(&self) -> String {
        format!(
            "spread θ {:?}",
            self.local.spread.to_vec1::<f32>().unwrap_or_default()
        )
    }
}

impl LocalTrainer<'_> {
    fn predict_validation(
        &self,
        fast: &FastLocal,
        set: &[Example],
        offset: usize,
    ) -> Result<Vec<ValidationPrediction>> {
        set.iter()
            .enumerate()
            .map(|(i, ex)| {
                let p = &self.prepared[offset + i];
                let vertices = match p.contact {
                    None => p.object.vertices.clone(),
                    Some(c) => fast.displace(
                        &p.object,
                        &LocalEncoding {
                            contact: c,
                            spread_m: spread_m(&fast.theta, spread_inputs(&p.object, &c)),
                        },
                    ),
                };
                Ok(vertex_prediction(i, ex, vertices))
            })
            .collect()
    }
}

pub(super) fn check_correspondence(set: &[Example], what: &str) -> Result<()> {
    for (i, ex) in set.iter().enumerate() {
        let (nt, ng) = (
            ex.template.mesh().vertices.len(),
            ex.ground_truth.vertices.len(),
        );
        if nt != ng {
            return Err(ReconError::Input {
                what: format!("{what} example {i} ({})", ex.template.name()),
                reason: format!(
                    "the local decoders train on the per-vertex correspondence: the ground truth has {ng} vertices, the template {nt}"
                ),
            });
        }
    }
    Ok(())
}

pub(super) fn template_key(t: &Arc<Template>) -> usize {
    Arc::as_ptr(t) as usize
}

/// What a per-vertex decoder's training starts with: both sets checked for the per-vertex
/// correspondence, the network and optimiser (fresh, or resumed from `cfg.resume_from`) with
/// the epoch and step they are at, and the checkpoint directory made.
pub(super) fn start_training(
    arch: &ArchConfig,
    cfg: &TrainConfig,
    train_set: &[Example],
    val_set: &[Example],
) -> Result<(Net, super::params::AdamW, usize, usize)> {
    check_correspondence(train_set, "training")?;
    check_correspondence(val_set, "validation")?;
    let started = super::train::resume_or_start(arch, cfg)?;
    if let Some(dir) = &cfg.checkpoint_dir {
        std::fs::create_dir_all(dir).map_err(|source| ReconError::Io {
            path: dir.clone(),
            source,
        })?;
    }
    Ok(started)
}

/// Trains a local-contact model (see [`super::train`], which calls this for such an `arch`):
/// AdamW on the mean squared vertex error (mm²) with the cosine schedule, per-epoch validation
/// (the predicted meshes go to the [`TrainEvent::Validation`] hook; the loss is the vertex
/// error) and a checkpoint per epoch. `resume_from` continues a run.
pub(crate) fn train_local(
    arch: &ArchConfig,
    cfg: &TrainConfig,
    train_set: &[Example],
    val_set: &[Example],
    progress: &mut dyn FnMut(TrainEvent<'_>),
) -> Result<TrainReport> {
    let (net, mut opt, start_epoch, global_step) = start_training(arch, cfg, train_set, val_set)?;
    let local = net.local.as_ref().ok_or_else(|| ReconError::Config {
        option: "decoder",
        reason: "the network has no local decoder".into(),
    })?;
    // Per object its geometry; per example its contact (both fixed: they do not depend on the
    // parameters).
    let mut objects: HashMap<usize, Arc<LocalObject>> = HashMap::new();
    let prepared: Vec<Prepared> = train_set
        .iter()
        .chain(val_set)
        .map(|ex| {
            let object = objects
                .entry(template_key(&ex.template))
                .or_insert_with(|| Arc::new(LocalObject::new(&ex.template)))
                .clone();
            Prepared::new(object, ex)
        })
        .collect();
    let trainer = LocalTrainer {
        local,
        prepared,
        train_set,
        val_set,
    };
    tracing::info!(
        in_contact = trainer
            .prepared
            .iter()
            .filter(|p| p.contact.is_some())
            .count(),
        "training the local contact decoder"
    );
    run_epochs(
        &net,
        &mut opt,
        arch,
        cfg,
        (start_epoch, global_step),
        &trainer,
        progress,
    )
}

/// What a per-vertex decoder gives the epoch loop it shares with the others ([`run_epochs`]).
pub(super) trait EpochTrainer {
    /// Training frames.
    fn train_len(&self) -> usize;
    /// Whether there is validation data.
    fn has_validation(&self) -> bool;
    /// The differentiable loss of the training frames `ids` and its value; `None` when the
    /// batch holds nothing to learn from.
    fn batch_loss(&self, ids: &[usize]) -> Result<Option<(Tensor, f64)>>;
    /// The current parameters' predictions of every validation frame.
    fn validate(&self) -> Result<Vec<ValidationPrediction>>;
    /// The learned scalars worth a log line at the end of an epoch.
    fn summary(&self) -> String;
}

/// The epoch loop of the per-vertex decoders: AdamW with the cosine schedule, per-epoch
/// validation (the predicted meshes go to the [`TrainEvent::Validation`] hook; the loss is the
/// vertex error) and a checkpoint per epoch; `(start_epoch, global_step)` continues a run.
pub(super) fn run_epochs(
    net: &Net,
    opt: &mut super::params::AdamW,
    arch: &ArchConfig,
    cfg: &TrainConfig,
    (start_epoch, mut global_step): (usize, usize),
    trainer: &dyn EpochTrainer,
    progress: &mut dyn FnMut(TrainEvent<'_>),
) -> Result<TrainReport> {
    let n_train = trainer.train_len();
    let steps_per_epoch = n_train.div_ceil(cfg.batch_size);
    let total_steps = steps_per_epoch * cfg.epochs;
    let stop_at = if cfg.max_steps > 0 {
        total_steps.min(cfg.max_steps)
    } else {
        total_steps
    };
    tracing::info!(
        parameters = net.params.count(),
        steps_per_epoch,
        total_steps,
        decoder = %arch.decoder,
        "training"
    );
    let mut report = TrainReport::starting(start_epoch, global_step, net.params.count());
    let mut step_time = 0.0;
    for epoch in start_epoch..cfg.epochs {
        if global_step >= stop_at {
            break;
        }
        let t_epoch = Instant::now();
        let order = super::train::epoch_order(n_train, cfg.seed, epoch);
        let (mut sum, mut count) = (0.0, 0usize);
        for (step, ids) in order.chunks(cfg.batch_size).enumerate() {
            if global_step >= stop_at {
                break;
            }
            let t0 = Instant::now();
            let lr = lr_at(cfg, global_step, total_steps);
            let loss = match trainer.batch_loss(ids)? {
                Some((tensor, value)) => {
                    if !value.is_finite() {
                        return Err(ReconError::Diverged {
                            epoch,
                            step: global_step,
                            reason: format!("loss {value}"),
                        });
                    }
                    let grads = tensor.backward()?;
                    let gnorm =
                        opt.step(&net.params, &grads, lr, cfg.weight_decay, cfg.grad_clip)?;
                    if !gnorm.is_finite() {
                        return Err(ReconError::Diverged {
                            epoch,
                            step: global_step,
                            reason: format!("gradient norm {gnorm}"),
                        });
                    }
                    value
                }
                // A batch with nothing to learn from.
                None => 0.0,
            };
            step_time += t0.elapsed().as_secs_f64();
            global_step += 1;
            sum += loss;
            count += 1;
            report.step_losses.push(loss);
            progress(TrainEvent::Step {
                epoch,
                step,
                steps_per_epoch,
                global_step,
                loss,
                running_loss: sum / count as f64,
                lr,
            });
        }
        let train_loss = sum / count.max(1) as f64;
        let validation = if trainer.has_validation() {
            let preds = trainer.validate()?;
            let nv = preds.len().max(1) as f64;
            let mean = LossParts {
                pfd: 0.0,
                roi: 0.0,
                distance: preds.iter().map(|p| p.loss.distance).sum::<f64>() / nv,
                total: preds.iter().map(|p| p.loss.total).sum::<f64>() / nv,
            };
            progress(TrainEvent::Validation {
                epoch,
                predictions: &preds,
            });
            report.epoch_validation.push(mean);
            Some(mean)
        } else {
            None
        };
        report.epochs = epoch + 1;
        report.steps = global_step;
        report.epoch_train_loss.push(train_loss);
        let ckpt: Option<PathBuf> = match &cfg.checkpoint_dir {
            Some(dir) => {
                let path = dir.join(format!("epoch-{:04}.safetensors", epoch + 1));
                let info = CheckpointInfo {
                    format_version: checkpoint::FORMAT_VERSION,
                    arch: arch.clone(),
                    train: Some(cfg.clone()),
                    epoch: epoch + 1,
                    global_step,
                    seed: cfg.seed,
                    selection: None,
                };
                checkpoint::save(&path, net, Some(opt), &info)?;
                Some(path)
            }
            None => None,
        };
        tracing::info!(epoch, train_loss, val = ?validation.map(|v| v.total), learned = %trainer.summary(), "epoch done");
        progress(TrainEvent::Epoch {
            epoch,
            train_loss,
            validation,
            checkpoint: ckpt.as_deref(),
            seconds: t_epoch.elapsed().as_secs_f64(),
        });
        if ckpt.is_some() {
            report.last_checkpoint = ckpt;
        }
    }
    let ran = report.step_losses.len();
    report.mean_step_seconds = if ran > 0 { step_time / ran as f64 } else { 0.0 };
    Ok(report)
}

/// The candle forward of the local decoder on `examples` (world vertices), for checking the
/// fast path against it.
#[cfg(test)]
pub(crate) fn candle_local_loss(net: &Net, examples: &[Example]) -> Result<Option<f64>> {
    let local = net.local.as_ref().expect("a local net");
    let prepared: Vec<Prepared> = examples
        .iter()
        .map(|ex| Prepared::new(Arc::new(LocalObject::new(&ex.template)), ex))
        .collect();
    let batch: Vec<(&Example, &Prepared)> = examples.iter().zip(&prepared).collect();
    Ok(batch_loss(local, &batch)?.map(|(_, v)| v))
}

/// The fast path's mean (over frames in contact) of the per-frame mean squared vertex error,
/// mm², for comparison with [`candle_local_loss`].
#[cfg(test)]
pub(crate) fn fast_local_loss(fast: &FastLocal, examples: &[Example]) -> Result<Option<f64>> {
    let mut sum = 0.0;
    let mut n = 0usize;
    for ex in examples {
        let object = LocalObject::new(&ex.template);
        if fast.encode(&object, &ex.history)?.is_none() {
            continue;
        }
        let pred = fast.predict(&object, &ex.history)?;
        sum += vertex_mse_mm2(&pred, &ex.ground_truth);
        n += 1;
    }
    Ok((n > 0).then(|| sum / n as f64))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::synthetic;
    use crate::model::{ArchConfig, Decoder};
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// A poke along +x into the `-x` side of `template` at height `z_m`, `depth_m` past the
    /// first touch, with `force_n` pushing the stick back: every history step the same.
    fn poke(template: &Template, depth_m: f64, z_m: f64, force_n: f64) -> [RobotStep; HISTORY] {
        let obj = LocalObject::new(template);
        let u = Vector3::x();
        let touch = obj
            .first_touch(&Point3::new(-1.0, 0.0, z_m), &u)
            .expect("the ray hits the template");
        let tip = touch + u * depth_m;
        // The tool's z axis along +x: a quarter turn about y.
        let rot = UnitQuaternion::from_axis_angle(&Vector3::y_axis(), std::f64::consts::FRAC_PI_2);
        assert!((rot * Vector3::z() - u).norm() < 1e-12);
        let ee = tip - u * STICK_LENGTH_M;
        let q = rot.quaternion().coords;
        let mut s = [0f32; super::super::ROBOT_FEATURES];
        for j in 0..3 {
            s[robot_layout::FORCE + j] = (-u[j] * force_n) as f32;
            s[robot_layout::EE_POSITION + j] = ee[j] as f32;
            s[robot_layout::CONTACT_POINT + j] = tip[j] as f32;
        }
        for j in 0..4 {
            s[robot_layout::EE_ORIENTATION + j] = q[j] as f32;
        }
        s[robot_layout::CONTACT_FLAG] = 1.0;
        [s; HISTORY]
    }

    fn example(template: &Arc<Template>, steps: [RobotStep; HISTORY]) -> Example {
        Example {
            template: template.clone(),
            history: History {
                robot: Some(steps),
                clouds: Vec::new(),
            },
            ground_truth: Arc::new(template.mesh().clone()),
            contact: None,
        }
    }

    /// A local net whose MLPs are not at their initial values.
    fn perturbed() -> Net {
        let arch = ArchConfig::builder(InputKind::Robot)
            .decoder(Decoder::LocalContact)
            .local_hidden(8)
            .build()
            .unwrap();
        let net = Net::new(&arch, 5).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        for (name, var) in net.params.entries() {
            if name.contains(".l3.") || name.contains(".l1.") {
                let v: Vec<f32> = (0..var.elem_count())
                    .map(|_| rng.random_range(-0.5..0.5))
                    .collect();
                var.set(&Tensor::from_vec(v, var.shape(), &Device::Cpu).unwrap())
                    .unwrap();
            }
        }
        net
    }

    fn egg() -> Arc<Template> {
        synthetic::ellipsoid_template("egg", [0.08, 0.06, 0.05], 4).unwrap()
    }

    #[test]
    fn the_fast_path_matches_the_training_graph() {
        let template = egg();
        let net = perturbed();
        let fast = FastLocal::from_net(net.local.as_ref().unwrap()).unwrap();
        let exs: Vec<Example> = [(0.004, 0.05, 2.0), (0.012, 0.03, 6.0), (0.02, 0.07, 9.0)]
            .iter()
            .map(|&(d, z, f)| example(&template, poke(&template, d, z, f)))
            .collect();
        for ex in &exs {
            let want = candle_local_loss(&net, std::slice::from_ref(ex))
                .unwrap()
                .unwrap();
            let got = fast_local_loss(&fast, std::slice::from_ref(ex))
                .unwrap()
                .unwrap();
            assert!(want > 0.1, "the poke moved nothing: {want} mm²");
            assert!(
                (got - want).abs() <= 1e-3 * want,
                "fast {got} mm² vs candle {want} mm²"
            );
        }
    }

    #[test]
    fn the_dent_is_local_and_no_vertex_stays_inside_the_stick() {
        // A large ball, so that the window (8 spreads of 3 cm at the initial spread law) covers
        // only part of it.
        let template = synthetic::ellipsoid_template("ball", [0.4, 0.4, 0.3], 4).unwrap();
        let obj = LocalObject::new(&template);
        let fast = FastLocal::from_net(perturbed().local.as_ref().unwrap()).unwrap();
        let depth = 0.015;
        let ex = example(&template, poke(&template, depth, 0.3, 6.0));
        let enc = fast.encode(&obj, &ex.history).unwrap().expect("in contact");
        assert!((enc.contact.indentation_m - depth).abs() < 1e-6, "{enc:?}");
        assert!((enc.contact.axial_force_n - 6.0).abs() < 1e-4, "{enc:?}");
        let reach = f64::from(fast.window * enc.spread_m);
        assert!(reach < 0.4, "the window reaches {reach} m");
        let out = fast.predict(&obj, &ex.history).unwrap();
        let p = enc.contact.rest_contact_world;
        let u = enc.contact.direction_world;
        let (mut far, mut moved_near) = (0, 0);
        for (v, w) in obj.vertices().iter().zip(&out) {
            let rel = v - p;
            if rel.norm() >= reach {
                assert_eq!(v, w, "a vertex {:.3} m from the contact moved", rel.norm());
                far += 1;
            } else if (w - v).norm() > 1e-6 {
                moved_near += 1;
            }
            // What lay within the stick's radius of its axis is pushed behind its end face.
            let a0 = rel.dot(&u);
            if (rel - u * a0).norm() < STICK_RADIUS_M * 0.99 && a0 >= 0.0 {
                let a = (w - p).dot(&u);
                assert!(
                    a >= depth - 1e-6,
                    "a vertex {a} m deep lies inside the stick"
                );
            }
        }
        assert!(far > obj.vertices().len() / 2, "{far} far vertices");
        assert!(moved_near > 0, "nothing moved near the contact");
    }

    #[test]
    fn out_of_contact_the_template_comes_out_unchanged() {
        let template = egg();
        let obj = LocalObject::new(&template);
        let fast = FastLocal::from_net(perturbed().local.as_ref().unwrap()).unwrap();
        let mut lifted = poke(&template, 0.01, 0.05, 3.0);
        lifted[HISTORY - 1][robot_layout::CONTACT_FLAG] = 0.0;
        let short = poke(&template, -0.01, 0.05, 0.0);
        for steps in [lifted, short] {
            let ex = example(&template, steps);
            assert!(fast.encode(&obj, &ex.history).unwrap().is_none());
            assert_eq!(fast.predict(&obj, &ex.history).unwrap(), obj.vertices());
        }
    }
}
