//! Dropping: free fall from about 2 m onto the support plane, a damped, hardening contact spring
//! (squash and rebound), then settling. Precomputed once per sequence by fixed-step integration
//! and sampled by interpolation, so any instant is a pure function of time.

use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::error::{Result, SimError};
use crate::mesh::TriMesh;
use crate::objects::ObjectSpec;
use crate::robot::STICK_RADIUS_M;
use crate::world::Phase;

/// Standard gravity, m/s².
pub const GRAVITY_MPS2: f64 = 9.81;
/// Integration step, seconds.
pub const DROP_STEP_S: f64 = 20e-6;
/// Stored trajectory sample spacing, seconds.
pub const DROP_SAMPLE_S: f64 = 0.5e-3;
/// Largest squash accepted by the shape model, as a fraction of the object height.
pub const MAX_SQUASH_FRACTION: f64 = 0.45;

/// Damping ratio of the impact contact: soft fillings (beans, memory foam) barely bounce, plush
/// and foam a little, the TPU prints most (restitution roughly 0.05 to 0.35).
pub fn impact_damping_ratio(object: &ObjectSpec) -> f64 {
    match object.name.as_str() {
        "beanbag" | "memory_foam" => 1.0,
        "pillow" => 0.9,
        n if n.starts_with("plush_") => 0.75,
        _ if object.printed => 0.45,
        _ => 0.6,
    }
}

/// Everything that defines one drop sequence. Protocol time 0 is the start of the 1 s capture
/// window, `pre_impact_s` before the first impact; the release happened earlier.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DropPlan {
    /// Height of the object's lowest point above the support at release, metres.
    pub release_height_m: f64,
    /// Protocol time of the release (negative: before the capture window), seconds.
    pub release_s: f64,
    /// Protocol time of the first impact, seconds.
    pub first_impact_s: f64,
    /// Protocol time from which the object rests, seconds.
    pub settle_s: f64,
    /// Capture window length, seconds (1 s).
    pub duration_s: f64,
    /// Rotation about the vertical axis, radians.
    pub yaw_rad: f64,
    /// Horizontal landing position, world frame, metres.
    pub landing_xy_m: [f64; 2],
    /// Effective impact stiffness (whole-footprint contact), N/m.
    pub impact_stiffness_n_per_m: f64,
    /// Contact damping, N·s/m.
    pub damping_n_s_per_m: f64,
    /// Squash at which the spring has doubled its stiffness (hardening), metres.
    pub hardening_m: f64,
    /// Object mass, kg.
    pub mass_kg: f64,
    /// Object height, metres.
    pub height_m: f64,
    /// Largest squash reached, metres.
    pub max_squash_m: f64,
    /// Rigid lowest-point height above the support every `DROP_SAMPLE_S` from `release_s`
    /// (negative: squashed), metres.
    pub bottom_height_m: Vec<f64>,
    /// Its rate, m/s.
    pub bottom_velocity_mps: Vec<f64>,
}

impl DropPlan {
    /// Draws and integrates a drop of `object` (height `height_m`) with a capture window of
    /// `duration_s` starting `pre_impact_s` before the first impact.
    pub fn generate(
        object: &ObjectSpec,
        rng: &mut ChaCha8Rng,
        nominal_height_m: f64,
        pre_impact_s: f64,
        duration_s: f64,
    ) -> Result<Self> {
        if !(0.2..=5.0).contains(&nominal_height_m) {
            return Err(SimError::InvalidConfig {
                field: "drop_height_m",
                value: nominal_height_m.to_string(),
                message: "expected 0.2 ..= 5.0 m".into(),
            });
        }
        let ext = object.extent_m();
        let height_m = ext.z;
        let release_height_m = nominal_height_m + rng.random_range(-0.05..0.05);
        let yaw_rad = rng.random_range(0.0..std::f64::consts::TAU);
        let landing_xy_m = [rng.random_range(-0.03..0.03), rng.random_range(-0.03..0.03)];
        let mass_kg = object.mass_kg();
        // A flat impact loads the whole footprint, not a 10 mm stick: stiffness grows with the
        // contact radius (elastic half-space), from the poking stiffness.
        let footprint_radius = 0.5 * (ext.x * ext.y).sqrt();
        let k = object.stiffness_n_per_m * (footprint_radius / STICK_RADIUS_M).max(1.0);
        let zeta = impact_damping_ratio(object);
        let c = 2.0 * zeta * (k * mass_kg).sqrt();
        let hardening_m = 0.2 * height_m;
        let fall_s = (2.0 * release_height_m / GRAVITY_MPS2).sqrt();
        let total_s = fall_s + duration_s;
        let (mut z, mut v) = (release_height_m, 0.0f64);
        let steps_per_sample = (DROP_SAMPLE_S / DROP_STEP_S).round() as usize;
        let n_samples = (total_s / DROP_SAMPLE_S).ceil() as usize + 2;
        let mut bottom_height_m = Vec::with_capacity(n_samples);
        let mut bottom_velocity_mps = Vec::with_capacity(n_samples);
        let mut first_impact: Option<f64> = None;
        let mut max_squash_m = 0.0f64;
        for i in 0..n_samples {
            bottom_height_m.push(z);
            bottom_velocity_mps.push(v);
            for j in 0..steps_per_sample {
                let mut f = -mass_kg * GRAVITY_MPS2;
                if z < 0.0 {
                    let pen = -z;
                    if first_impact.is_none() {
                        first_impact = Some((i * steps_per_sample + j) as f64 * DROP_STEP_S);
                    }
                    let spring = k * pen * (1.0 + (pen / hardening_m).powi(2));
                    f += (spring - c * v).max(0.0);
                    max_squash_m = max_squash_m.max(pen);
                }
                v += f / mass_kg * DROP_STEP_S;
                z += v * DROP_STEP_S;
            }
        }
        let first_impact_since_release = first_impact.ok_or_else(|| SimError::InvalidConfig {
            field: "drop_duration_s",
            value: duration_s.to_string(),
            message: "the object does not reach the support".into(),
        })?;
        if max_squash_m > MAX_SQUASH_FRACTION * height_m {
            return Err(SimError::InvalidConfig {
                field: "drop_height_m",
                value: nominal_height_m.to_string(),
                message: format!(
                    "{} would squash by {:.0} mm, more than {:.0} % of its height",
                    object.name,
                    max_squash_m * 1e3,
                    MAX_SQUASH_FRACTION * 100.0
                ),
            });
        }
        let release_s = pre_impact_s - first_impact_since_release;
        // Settled from the last instant the speed exceeds 2 cm/s.
        let last_moving = bottom_velocity_mps
            .iter()
            .rposition(|v| v.abs() > 0.02)
            .unwrap_or(0);
        let settle_s = release_s + (last_moving + 1) as f64 * DROP_SAMPLE_S;
        Ok(DropPlan {
            release_height_m,
            release_s,
            first_impact_s: pre_impact_s,
            settle_s,
            duration_s,
            yaw_rad,
            landing_xy_m,
            impact_stiffness_n_per_m: k,
            damping_n_s_per_m: c,
            hardening_m,
            mass_kg,
            height_m,
            max_squash_m,
            bottom_height_m,
            bottom_velocity_mps,
        })
    }

    /// Lowest-point height of the rigid object (negative when squashed), its rate and the phase
    /// at protocol time `t_s`.
    pub fn bottom_at(&self, t_s: f64) -> (f64, f64, Phase) {
        let since = t_s - self.release_s;
        if since <= 0.0 {
            return (self.release_height_m, 0.0, Phase::Idle);
        }
        let x = since / DROP_SAMPLE_S;
        let last = self.bottom_height_m.len() - 1;
        let (z, v) = if x >= last as f64 {
            (self.bottom_height_m[last], self.bottom_velocity_mps[last])
        } else {
            let i = x.floor() as usize;
            let f = x - i as f64;
            (
                self.bottom_height_m[i] * (1.0 - f) + self.bottom_height_m[i + 1] * f,
                self.bottom_velocity_mps[i] * (1.0 - f) + self.bottom_velocity_mps[i + 1] * f,
            )
        };
        let phase = if t_s < self.first_impact_s {
            Phase::Falling
        } else if t_s >= self.settle_s {
            Phase::Settled
        } else if z < 0.0 {
            Phase::Impact
        } else {
            Phase::Rebound
        };
        (z, v, phase)
    }

    /// `world_from_object` of the rigid motion at lowest-point height `bottom_z`.
    pub fn rigid_pose(&self, bottom_z: f64) -> Isometry3<f64> {
        Isometry3::from_parts(
            Translation3::new(self.landing_xy_m[0], self.landing_xy_m[1], bottom_z),
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), self.yaw_rad),
        )
    }
}

/// Squash deformation of a template (object frame, base on `z = 0`).
#[derive(Debug, Clone)]
pub struct DropDeformer {
    rest: TriMesh,
    rest_volume: f64,
    height_m: f64,
}

impl DropDeformer {
    /// Prepares the squash model of `template`.
    pub fn new(template: &TriMesh) -> Self {
        let height_m = template.bounding_box().map(|b| b.extent().z).unwrap_or(0.0);
        DropDeformer {
            rest: template.clone(),
            rest_volume: template.volume(),
            height_m,
        }
    }

    fn squashed(&self, squash_m: f64, bulge: f64) -> TriMesh {
        let mut m = self.rest.clone();
        let h = self.height_m;
        for v in &mut m.vertices {
            let zr = (v.z / h).clamp(0.0, 1.0);
            let g = (1.0 - zr) * (1.0 - zr);
            // In the rigid frame the lowest point sits at -squash below the support: lift the
            // bottom by the squash (onto the support), leave the top with the rigid body.
            v.z += squash_m * g;
            let spread = 1.0 + bulge * (1.0 - zr) * (0.25 + zr);
            v.x *= spread;
            v.y *= spread;
        }
        m
    }

    /// The template squashed by `squash_m` in the object frame: placed with the rigid pose whose
    /// lowest point is `squash_m` below the support, its deformed bottom lies on the support and
    /// its top moves with the rigid body; a lateral bulge near the bottom keeps the volume.
    pub fn deformed(&self, squash_m: f64) -> TriMesh {
        if squash_m <= 0.0 || self.height_m <= 0.0 {
            return self.rest.clone();
        }
        let s = squash_m.min(MAX_SQUASH_FRACTION * self.height_m);
        let v0 = self.squashed(s, 0.0).volume();
        let eps = 0.01;
        let v1 = self.squashed(s, eps).volume();
        let slope = (v1 - v0) / eps;
        let mut b = if slope > 0.0 {
            (self.rest_volume - v0) / slope
        } else {
            0.0
        };
        let vb = self.squashed(s, b).volume();
        let slope_b = (self.squashed(s, b + eps).volume() - vb) / eps;
        if slope_b > 0.0 {
            b += (self.rest_volume - vb) / slope_b;
        }
        self.squashed(s, b)
    }
}

#[cfg(test)]
mod tests {
    use rand::SeedableRng;

    use super::*;
    use crate::objects;

    #[test]
    fn bounces_lose_energy_and_the_squash_keeps_volume() {
        let o = objects::object("plush_volleyball").unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let p = DropPlan::generate(&o, &mut rng, 2.0, 0.25, 1.0).unwrap();
        // Apex heights (release, then each rebound) decrease.
        let z = &p.bottom_height_m;
        let mut apexes = vec![z[0]];
        apexes.extend(
            (1..z.len() - 1)
                .filter(|&i| z[i] > 0.0 && z[i] >= z[i - 1] && z[i] > z[i + 1])
                .map(|i| z[i]),
        );
        assert!(apexes.len() >= 2, "no rebound: {apexes:?}");
        assert!(apexes.windows(2).all(|w| w[1] < 0.3 * w[0]), "{apexes:?}");
        assert!((apexes[0] - p.release_height_m).abs() < 1e-12);
        let def = DropDeformer::new(&o.template_mesh());
        let v0 = o.template_mesh().volume();
        for s in [0.005, 0.02, p.max_squash_m] {
            let m = def.deformed(s);
            assert!(
                (m.volume() - v0).abs() / v0 < 0.01,
                "squash {s}: volume {}",
                m.volume()
            );
            let bb = m.bounding_box().unwrap();
            // Bottom lifted by the squash (onto the support), top unchanged.
            assert!((bb.min.z - s).abs() < 1e-9 && (bb.max.z - o.extent_m().z).abs() < 1e-9);
            assert!(
                bb.extent().x > o.extent_m().x,
                "no lateral bulge at squash {s}"
            );
        }
    }

    #[test]
    fn unreachable_drop_heights_are_rejected() {
        let o = objects::object("sponge").unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let e = DropPlan::generate(&o, &mut rng, 0.1, 0.25, 1.0).unwrap_err();
        assert!(e.to_string().contains("drop_height_m = 0.1"), "{e}");
    }
}
