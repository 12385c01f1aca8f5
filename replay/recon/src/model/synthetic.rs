//! Synthetic poking examples with a learnable answer, for tests and benchmarks: a sphere (or
//! an ellipsoid) resting on the table is dented by a Gaussian bump whose centre is the contact
//! point and whose depth is proportional to the force; the clouds are samples of the dented
//! surface at each history step.

use std::f64::consts::PI;
use std::sync::Arc;

use nalgebra::{Point3, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::geom::{Template, TriMesh, icosphere};
use super::{Cloud, Example, HISTORY, History, InputKind, RobotStep, robot_layout};
use crate::Result;

/// Stiffness of the synthetic objects (N/m): force = stiffness · depth.
pub const STIFFNESS: f64 = 400.0;

/// An ellipsoid template resting on the table (z = 0 is the table): an icosphere of `level`
/// scaled by `radii` (m).
pub fn ellipsoid_template(name: &str, radii: [f64; 3], level: u32) -> Result<Arc<Template>> {
    Template::new(name, ellipsoid(radii, level))
}

fn ellipsoid(radii: [f64; 3], level: u32) -> TriMesh {
    let mut m = icosphere(level, 1.0, [0.0; 3]);
    for v in &mut m.vertices {
        *v = Point3::new(v.x * radii[0], v.y * radii[1], v.z * radii[2] + radii[2]);
    }
    m
}

/// The dent: every point moves by `-depth · exp(-|p - c|² / 2σ²)` along the contact normal.
fn dent(p: Point3<f64>, c: Point3<f64>, n: Vector3<f64>, depth: f64, sigma: f64) -> Point3<f64> {
    let g = (-(p - c).norm_squared() / (2.0 * sigma * sigma)).exp();
    p - n * (depth * g)
}

/// `n` examples of one ellipsoid object of `kind`, with `points` points per cloud (`0`: the
/// kind's nominal count). The ground truth uses a coarser tessellation (level − 1) than the
/// template, so its topology differs.
pub fn examples(
    template: &Arc<Template>,
    radii: [f64; 3],
    level: u32,
    kind: InputKind,
    n: usize,
    points: usize,
    seed: u64,
) -> Vec<Example> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let centre = Point3::new(0.0, 0.0, radii[2]);
    let gt_base = ellipsoid(radii, level.saturating_sub(1));
    let r_mean = (radii[0] + radii[1] + radii[2]) / 3.0;
    let sigma = 0.35 * r_mean;
    let npts = if points == 0 {
        kind.nominal_points()
    } else {
        points
    };
    (0..n)
        .map(|_| {
            // A contact direction on the upper part of the object.
            let theta = rng.random_range(0.0..0.4 * PI);
            let phi = rng.random_range(0.0..2.0 * PI);
            let dir = Vector3::new(
                theta.sin() * phi.cos(),
                theta.sin() * phi.sin(),
                theta.cos(),
            );
            let c = centre + Vector3::new(dir.x * radii[0], dir.y * radii[1], dir.z * radii[2]);
            let depth = rng.random_range(0.05..0.35) * r_mean;
            let mut robot = [[0f32; super::ROBOT_FEATURES]; HISTORY];
            let mut clouds: Vec<Cloud> = Vec::new();
            for (k, step) in robot.iter_mut().enumerate() {
                let d = depth * (k + 1) as f64 / HISTORY as f64;
                let tip = c - dir * d;
                let force = -dir * (STIFFNESS * d);
                let s: &mut RobotStep = step;
                for j in 0..3 {
                    s[robot_layout::FORCE + j] = force[j] as f32;
                    s[robot_layout::TORQUE + j] = 0.0;
                    s[robot_layout::EE_POSITION + j] = (tip + dir * 0.2)[j] as f32;
                    s[robot_layout::CONTACT_POINT + j] = tip[j] as f32;
                }
                s[robot_layout::EE_ORIENTATION + 3] = 1.0;
                s[robot_layout::CONTACT_FLAG] = 1.0;
                if kind.uses_points() {
                    let cloud: Vec<[f32; 3]> = (0..npts)
                        .filter_map(|_| {
                            let z: f64 = rng.random_range(-1.0..1.0);
                            let a: f64 = rng.random_range(0.0..2.0 * PI);
                            let r = (1.0 - z * z).sqrt();
                            let u = Vector3::new(r * a.cos(), r * a.sin(), z);
                            // Kinect clouds see only the side facing +x, with noise.
                            if matches!(kind, InputKind::Kinect | InputKind::RobotKinect)
                                && u.x < -0.2
                            {
                                return None;
                            }
                            let p = centre
                                + Vector3::new(u.x * radii[0], u.y * radii[1], u.z * radii[2]);
                            let q = dent(p, c, dir, d, sigma);
                            let noise =
                                if kind == InputKind::Kinect || kind == InputKind::RobotKinect {
                                    0.002
                                } else {
                                    0.0
                                };
                            Some(
                                [0, 1, 2]
                                    .map(|j| (q[j] + noise * rng.random_range(-1.0..1.0)) as f32),
                            )
                        })
                        .collect();
                    clouds.push(cloud.into());
                }
            }
            let tip = c - dir * depth;
            let gt = TriMesh {
                vertices: gt_base
                    .vertices
                    .iter()
                    .map(|&p| dent(p, c, dir, depth, sigma))
                    .collect(),
                triangles: gt_base.triangles.clone(),
            };
            Example {
                template: template.clone(),
                history: History {
                    robot: kind.uses_robot().then_some(robot),
                    clouds,
                },
                ground_truth: Arc::new(gt),
                contact: Some([tip.x, tip.y, tip.z]),
            }
        })
        .collect()
}
