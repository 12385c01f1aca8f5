//! Quasi-static poking: the stick's motion along a horizontal poke direction, the contact force
//! (Hooke's law with the object's published stiffness, a small viscous term) and the surface
//! deformation (a smooth dent around the contact plus a volume-restoring bulge).

use nalgebra::{Point3, Vector3};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::error::{Result, SimError};
use crate::mesh::TriMesh;
use crate::objects::ObjectSpec;
use crate::robot::STICK_RADIUS_M;

/// Viscous time constant: the damping coefficient is `VISCOUS_TAU_S * k`.
pub const VISCOUS_TAU_S: f64 = 0.004;
/// Largest indentation as a fraction of the object's width along the poke direction.
pub const MAX_INDENTATION_FRACTION: f64 = 0.3;
/// Stand-off of the stick tip from the surface between pokes, metres.
pub const STANDOFF_M: f64 = 0.04;

/// One approach–press–hold–release cycle, times in seconds of protocol time.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PokeCycle {
    /// The stick leaves its stand-off.
    pub approach_start_s: f64,
    /// The tip reaches the undeformed surface (contact onset), at rest.
    pub contact_s: f64,
    /// The tip reaches its deepest position.
    pub press_end_s: f64,
    /// The tip starts to retract.
    pub hold_end_s: f64,
    /// The tip is back at its stand-off.
    pub release_end_s: f64,
    /// The force the press aimed for, newtons (2–10 N).
    pub target_force_n: f64,
    /// Deepest indentation, metres (`target / k`, capped at 30 % of the object width).
    pub depth_m: f64,
}

/// Everything that defines one poking sequence.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PokePlan {
    /// Unit horizontal poke direction (from the stick into the object), world frame.
    pub direction_world: [f64; 3],
    /// Position of the tip centre when the stick's flat end first touches the undeformed
    /// surface (the zero of the indentation), world frame, metres.
    pub rest_contact_world: [f64; 3],
    /// Outward unit normal of the undeformed surface where the stick axis meets it.
    pub rest_normal_world: [f64; 3],
    /// Distance along the stick axis from the first-touch tip position to the undeformed surface
    /// (zero for a surface square to the stick; positive for oblique or curved surfaces, which
    /// the rim of the stick touches first), metres.
    pub axis_gap_m: f64,
    /// Tip stand-off from the surface between pokes, metres.
    pub standoff_m: f64,
    /// The cycles in time order.
    pub cycles: Vec<PokeCycle>,
    /// Protocol duration (5–6 s), seconds.
    pub duration_s: f64,
    /// Object stiffness used for the force, N/m.
    pub stiffness_n_per_m: f64,
    /// Viscous coefficient, N·s/m.
    pub damping_n_s_per_m: f64,
    /// Gaussian width of the dent fall-off beyond the stick radius, metres (softer is wider).
    pub spread_m: f64,
}

fn smoothstep01(x: f64) -> (f64, f64) {
    // Cosine ease: value and derivative w.r.t. x.
    let x = x.clamp(0.0, 1.0);
    let v = 0.5 - 0.5 * (std::f64::consts::PI * x).cos();
    let dv = 0.5 * std::f64::consts::PI * (std::f64::consts::PI * x).sin();
    (v, dv)
}

impl PokePlan {
    /// Draws a poking sequence for `object` (template `mesh_world` already in the world frame)
    /// from `rng`: a random horizontal direction, a contact at 30–70 % of the height, 2–4 pokes
    /// to 2–10 N in 5–6 s.
    pub fn generate(
        object: &ObjectSpec,
        mesh_world: &TriMesh,
        rng: &mut ChaCha8Rng,
    ) -> Result<PokePlan> {
        let bb = mesh_world.bounding_box().ok_or_else(|| SimError::Mesh {
            name: object.name.clone(),
            message: "template has no vertices".into(),
        })?;
        let center = bb.center();
        let height = bb.extent().z;
        let k = object.stiffness_n_per_m;
        for _attempt in 0..64 {
            let phi: f64 = rng.random_range(0.0..std::f64::consts::TAU);
            let u = Vector3::new(phi.cos(), phi.sin(), 0.0);
            let lateral = Vector3::new(-u.y, u.x, 0.0);
            let lo = (0.3 * height).max(STICK_RADIUS_M + 0.003).min(height);
            let hi = (0.7 * height).max(lo);
            let h = bb.min.z
                + if hi > lo {
                    rng.random_range(lo..hi)
                } else {
                    lo
                };
            let width_perp = mesh_world
                .vertices
                .iter()
                .map(|v| (v - center).dot(&lateral).abs())
                .fold(0.0, f64::max);
            let off = rng.random_range(-0.15..0.15) * width_perp;
            let aim = Point3::new(center.x, center.y, h) + lateral * off;
            let origin = aim - u * 2.0;
            let Some((s_axis, tri)) = mesh_world.ray_intersect(&origin, &u) else {
                continue;
            };
            let n = mesh_world.face_normal_scaled(tri).normalize();
            // Reject grazing contacts (surface within 60 degrees of the stick axis only).
            if -n.dot(&u) < 0.5 {
                continue;
            }
            // The flat end of the stick touches first wherever the surface is nearest within its
            // footprint: rays on three rings around the axis, and the footprint's vertices.
            let mut s_touch = s_axis;
            let w_dir = u.cross(&lateral);
            for ring in 1..=3 {
                let r = STICK_RADIUS_M * f64::from(ring) / 3.0;
                for k in 0..16 {
                    let a = std::f64::consts::TAU * f64::from(k) / 16.0;
                    let o = origin + (lateral * a.cos() + w_dir * a.sin()) * r;
                    if let Some((s_k, _)) = mesh_world.ray_intersect(&o, &u) {
                        s_touch = s_touch.min(s_k);
                    }
                }
            }
            for v in &mesh_world.vertices {
                let rel = v - origin;
                let along = rel.dot(&u);
                if along > 0.0 && (rel - u * along).norm() <= STICK_RADIUS_M {
                    s_touch = s_touch.min(along);
                }
            }
            let contact = origin + u * s_touch;
            let axis_gap_m = s_axis - s_touch;
            let width_along = {
                let (mut lo_p, mut hi_p) = (f64::INFINITY, f64::NEG_INFINITY);
                for v in &mesh_world.vertices {
                    let p = v.coords.dot(&u);
                    lo_p = lo_p.min(p);
                    hi_p = hi_p.max(p);
                }
                hi_p - lo_p
            };
            let max_depth = MAX_INDENTATION_FRACTION * width_along;
            let duration_s = rng.random_range(5.0..6.0);
            let n_pokes: usize = rng.random_range(2..=4);
            let slot = duration_s / n_pokes as f64;
            let mut cycles = Vec::with_capacity(n_pokes);
            for i in 0..n_pokes {
                let t0 = i as f64 * slot;
                let target_force_n = rng.random_range(2.0..10.0);
                let depth_m = (target_force_n / k).min(max_depth);
                // Fractions of the slot: idle, approach, press, hold, release (and idle).
                let f_idle = rng.random_range(0.05..0.12);
                let f_app = rng.random_range(0.15..0.22);
                let f_press = rng.random_range(0.2..0.28);
                let f_hold = rng.random_range(0.1..0.18);
                let f_rel = rng.random_range(0.2..0.26);
                let approach_start_s = t0 + f_idle * slot;
                let contact_s = approach_start_s + f_app * slot;
                let press_end_s = contact_s + f_press * slot;
                let hold_end_s = press_end_s + f_hold * slot;
                let release_end_s = hold_end_s + f_rel * slot;
                cycles.push(PokeCycle {
                    approach_start_s,
                    contact_s,
                    press_end_s,
                    hold_end_s,
                    release_end_s,
                    target_force_n,
                    depth_m,
                });
            }
            let min_extent = bb.extent().x.min(bb.extent().y).min(bb.extent().z);
            let spread_m =
                (0.025 * (1000.0 / k).sqrt()).clamp(0.012, (0.3 * min_extent).max(0.012));
            return Ok(PokePlan {
                direction_world: u.into(),
                rest_contact_world: contact.coords.into(),
                rest_normal_world: n.into(),
                axis_gap_m,
                standoff_m: STANDOFF_M,
                cycles,
                duration_s,
                stiffness_n_per_m: k,
                damping_n_s_per_m: VISCOUS_TAU_S * k,
                spread_m,
            });
        }
        Err(SimError::Mesh {
            name: object.name.clone(),
            message: "no valid poke contact found in 64 attempts".into(),
        })
    }

    /// Unit poke direction.
    pub fn direction(&self) -> Vector3<f64> {
        Vector3::from(self.direction_world)
    }

    /// Tip centre at first touch (see [`PokePlan::rest_contact_world`]).
    pub fn rest_contact(&self) -> Point3<f64> {
        Point3::from(Vector3::from(self.rest_contact_world))
    }

    /// Tip position along the poke direction relative to the rest contact, metres (negative:
    /// outside the object), its rate (m/s), and the cycle phase, at protocol time `t_s`.
    pub fn tip_travel(&self, t_s: f64) -> (f64, f64, crate::world::Phase) {
        use crate::world::Phase;
        let s0 = -self.standoff_m;
        if t_s < 0.0 || t_s >= self.duration_s {
            return (s0, 0.0, Phase::Idle);
        }
        for c in &self.cycles {
            if t_s < c.approach_start_s {
                return (s0, 0.0, Phase::Idle);
            }
            let seg = |a: f64, b: f64, from: f64, to: f64| {
                let (v, dv) = smoothstep01((t_s - a) / (b - a));
                (from + (to - from) * v, (to - from) * dv / (b - a))
            };
            if t_s < c.contact_s {
                let (s, ds) = seg(c.approach_start_s, c.contact_s, s0, 0.0);
                return (s, ds, Phase::Approach);
            }
            if t_s < c.press_end_s {
                let (s, ds) = seg(c.contact_s, c.press_end_s, 0.0, c.depth_m);
                return (s, ds, Phase::Press);
            }
            if t_s < c.hold_end_s {
                return (c.depth_m, 0.0, Phase::Hold);
            }
            if t_s < c.release_end_s {
                let (s, ds) = seg(c.hold_end_s, c.release_end_s, c.depth_m, s0);
                return (s, ds, Phase::Release);
            }
        }
        (s0, 0.0, Phase::Idle)
    }

    /// Axial contact force magnitude for indentation `d` (m) and rate `d_dot` (m/s), newtons:
    /// `k d + c d_dot`, never pulling (clamped at 0) and zero out of contact.
    pub fn axial_force_n(&self, d: f64, d_dot: f64) -> f64 {
        if d <= 0.0 {
            return 0.0;
        }
        (self.stiffness_n_per_m * d + self.damping_n_s_per_m * d_dot).max(0.0)
    }

    /// The noise-free force the object exerts on the stick, world frame: the axial part opposes
    /// the poke; an oblique surface adds a lateral part (the surface normal's tangential share,
    /// limited by a friction coefficient of 0.3).
    pub fn force_on_stick_n(&self, axial_n: f64) -> Vector3<f64> {
        let u = self.direction();
        let n = Vector3::from(self.rest_normal_world);
        let lateral = n - u * n.dot(&u);
        let cos_t = (-n.dot(&u)).clamp(1e-3, 1.0);
        let tan_t = (1.0 - cos_t * cos_t).sqrt() / cos_t;
        let lat_norm = lateral.norm();
        let lat = if lat_norm > 1e-9 {
            lateral / lat_norm * axial_n * tan_t.min(0.3)
        } else {
            Vector3::zeros()
        };
        -u * axial_n + lat
    }
}

/// The poke deformation of one contact: a rigid flat punch (the stick's end) with a smooth
/// drag zone around it and a volume-restoring bulge. Per-vertex quantities depend only on the
/// contact and are computed once.
///
/// A vertex at lateral distance `rho` from the stick axis and depth `a` behind the first-touch
/// plane moves along the poke direction by `max(0, d - a) * falloff(rho)` at indentation `d`,
/// where `falloff` is 1 under the stick's end and a Gaussian of width `spread_m` beyond it, so
/// the surface under the stick lies exactly on its end face. Beyond the stick's end, surface
/// facing away from the stick does not move. A bulge along the vertex normals, away from the
/// contact and never into the table, then restores the enclosed volume.
#[derive(Debug, Clone)]
pub struct PokeDeformer {
    rest: TriMesh,
    normals: Vec<Vector3<f64>>,
    depth_behind_touch: Vec<f64>,
    dent_weight: Vec<f64>,
    bulge_weight: Vec<f64>,
    bulge_gain: f64,
    rest_volume: f64,
    direction: Vector3<f64>,
}

impl PokeDeformer {
    /// Prepares the deformation of `rest` (world frame) for `plan`'s contact.
    pub fn new(rest: &TriMesh, plan: &PokePlan) -> Self {
        let u = plan.direction();
        let p = plan.rest_contact();
        let normals = rest.vertex_normals();
        let areas = rest.vertex_areas();
        let sigma = plan.spread_m;
        let n_v = rest.vertices.len();
        let mut depth_behind_touch = Vec::with_capacity(n_v);
        let mut dent_weight = Vec::with_capacity(n_v);
        let mut bulge_weight = Vec::with_capacity(n_v);
        for (v, n) in rest.vertices.iter().zip(&normals) {
            let rel = v - p;
            let a = rel.dot(&u);
            let rho = (rel - u * a).norm();
            let beyond = (rho - STICK_RADIUS_M).max(0.0) / sigma;
            let radial = (-beyond * beyond).exp();
            // Under the stick's end every vertex it reaches is pushed; beyond it only surface
            // facing the stick is dragged along (the far side and inner walls stay).
            let facing = if rho <= STICK_RADIUS_M {
                1.0
            } else {
                let f = ((-n.dot(&u) + 0.1) / 0.5).clamp(0.0, 1.0);
                f * f * (3.0 - 2.0 * f)
            };
            let w = radial * facing;
            depth_behind_touch.push(a.max(0.0));
            dent_weight.push(w);
            let ring = rel.norm() / (2.5 * sigma);
            // No bulge into the table: surfaces facing down do not move.
            let table_guard = ((n.z + 0.5) / 0.5).clamp(0.0, 1.0);
            bulge_weight.push((1.0 - w) * (-ring * ring).exp() * table_guard);
        }
        let bulge_gain = bulge_weight
            .iter()
            .zip(&areas)
            .map(|(b, a)| b * a)
            .sum::<f64>();
        PokeDeformer {
            rest: rest.clone(),
            normals,
            depth_behind_touch,
            dent_weight,
            bulge_weight,
            bulge_gain,
            rest_volume: rest.volume(),
            direction: u,
        }
    }

    /// The rest mesh.
    pub fn rest(&self) -> &TriMesh {
        &self.rest
    }

    /// The surface deformed by indentation `d` (metres).
    pub fn deformed(&self, d: f64) -> TriMesh {
        let mut m = self.rest.clone();
        if d <= 0.0 {
            return m;
        }
        for ((v, w), a) in m
            .vertices
            .iter_mut()
            .zip(&self.dent_weight)
            .zip(&self.depth_behind_touch)
        {
            *v += self.direction * ((d - a).max(0.0) * w);
        }
        if self.bulge_gain > 0.0 {
            let dented = m.vertices.clone();
            let apply = |m: &mut TriMesh, delta: f64| {
                m.vertices.clone_from(&dented);
                for ((v, n), b) in m
                    .vertices
                    .iter_mut()
                    .zip(&self.normals)
                    .zip(&self.bulge_weight)
                {
                    *v += n * (delta * b);
                }
            };
            let mut delta = (self.rest_volume - m.volume()) / self.bulge_gain;
            for _ in 0..2 {
                apply(&mut m, delta);
                delta += (self.rest_volume - m.volume()) / self.bulge_gain;
            }
            apply(&mut m, delta);
        }
        m
    }
}

#[cfg(test)]
mod tests {
    use rand::SeedableRng;

    use super::*;
    use crate::objects;

    fn plan_for(name: &str, seed: u64) -> (PokePlan, TriMesh) {
        let o = objects::object(name).unwrap();
        let m = o.template_mesh();
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        (PokePlan::generate(&o, &m, &mut rng).unwrap(), m)
    }

    #[test]
    fn tip_motion_is_continuous_and_its_rate_is_the_derivative() {
        let (plan, _) = plan_for("foam_dice", 3);
        let dt = 1e-4;
        let mut prev = plan.tip_travel(-0.01).0;
        let mut t = -0.01;
        while t < plan.duration_s + 0.01 {
            t += dt;
            let (s, ds, _) = plan.tip_travel(t);
            assert!((s - prev).abs() < 1.0 * dt, "jump at {t}: {prev} -> {s}");
            let ahead = plan.tip_travel(t + 1e-6).0;
            let behind = plan.tip_travel(t - 1e-6).0;
            assert!(((ahead - behind) / 2e-6 - ds).abs() < 1e-3, "rate at {t}");
            prev = s;
        }
    }

    #[test]
    fn force_follows_hookes_law_and_never_pulls() {
        let (plan, _) = plan_for("sponge", 1);
        let k = plan.stiffness_n_per_m;
        assert_eq!(plan.axial_force_n(0.004, 0.0), k * 0.004);
        assert_eq!(plan.axial_force_n(-0.001, 0.5), 0.0);
        assert_eq!(plan.axial_force_n(1e-5, -10.0), 0.0);
        assert!(plan.axial_force_n(0.004, 0.02) > k * 0.004);
        let f = plan.force_on_stick_n(3.0);
        assert!((f.dot(&plan.direction()) + 3.0).abs() < 1e-12);
        assert!(f.norm() <= 3.0 * (1.0 + 0.3f64.powi(2)).sqrt() + 1e-12);
    }

    #[test]
    fn softer_objects_dent_over_a_wider_area() {
        let radius_of_dent = |name: &str| {
            let (plan, m) = plan_for(name, 2);
            let def = PokeDeformer::new(&m, &plan);
            let d = 0.01;
            let dented = def.deformed(d);
            let p = plan.rest_contact();
            let u = plan.direction();
            m.vertices
                .iter()
                .zip(&dented.vertices)
                .filter(|(a, b)| (*b - *a).dot(&u) > 0.1 * d)
                .map(|(a, _)| (a - p).norm())
                .fold(0.0, f64::max)
        };
        let soft = radius_of_dent("plush_dice");
        let stiff = radius_of_dent("foam_dice");
        assert!(soft > 1.5 * stiff, "plush dent radius {soft}, foam {stiff}");
    }
}
