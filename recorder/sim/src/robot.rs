//! The robot arm with the poking stick: end-effector trajectories and the measured wrench.

use nalgebra::{Isometry3, Point3, Rotation3, Translation3, UnitQuaternion, Vector3};

/// The acrylic stick's length (flange to tip) and radius, metres, as the lab names them.
pub use flexrec_schemas::lab::{STICK_LENGTH_M, STICK_RADIUS_M};
/// Robot logging rate, Hz.
pub const ROBOT_RATE_HZ: f64 = 120.0;

/// `ee_from_tip`: the stick tip is the end-effector pose times this offset (192 mm along tool `z`).
pub fn stick_tip_offset() -> Isometry3<f64> {
    Isometry3::translation(0.0, 0.0, STICK_LENGTH_M)
}

/// `world_from_ee` for a flange whose tool `z` axis points along the horizontal unit vector
/// `direction` with the stick tip at `tip`. Tool `y` points down, tool `x = y × z`.
pub fn ee_pose_for_tip(tip: Point3<f64>, direction: Vector3<f64>) -> Isometry3<f64> {
    let z = Vector3::new(direction.x, direction.y, 0.0).normalize();
    let y = -Vector3::z();
    let x = y.cross(&z);
    let rot = UnitQuaternion::from_rotation_matrix(&Rotation3::from_basis_unchecked(&[x, y, z]));
    let flange = tip - z * STICK_LENGTH_M;
    Isometry3::from_parts(Translation3::from(flange.coords), rot)
}

/// The robot's home pose: stick pointing along +y at the object from 0.35 m in front, 0.12 m up.
pub fn home_ee_pose() -> Isometry3<f64> {
    ee_pose_for_tip(Point3::new(0.0, -0.35, 0.12), Vector3::y())
}

/// A slowly varying sensor bias: a sum of sinusoids per axis (periods 2–12 s).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct SlowBias {
    /// `(axis, amplitude, angular frequency rad/s, phase rad)` terms.
    pub terms: Vec<(usize, f64, f64, f64)>,
}

impl SlowBias {
    /// Draws three terms per axis with a combined amplitude of about `amplitude`.
    pub fn generate(rng: &mut rand_chacha::ChaCha8Rng, amplitude: f64) -> Self {
        use rand::Rng;
        let mut terms = Vec::with_capacity(9);
        for axis in 0..3 {
            for _ in 0..3 {
                let period: f64 = rng.random_range(2.0..12.0);
                let a = amplitude / 3.0 * rng.random_range(0.5..1.5);
                terms.push((
                    axis,
                    a,
                    std::f64::consts::TAU / period,
                    rng.random_range(0.0..std::f64::consts::TAU),
                ));
            }
        }
        SlowBias { terms }
    }

    /// The bias at `t_s` seconds.
    pub fn value(&self, t_s: f64) -> Vector3<f64> {
        let mut b = Vector3::zeros();
        for &(axis, a, w, p) in &self.terms {
            b[axis] += a * (w * t_s + p).sin();
        }
        b
    }
}

/// One logged robot sample (120 Hz), as the robot PC would record it, plus its true LTC instant.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RobotSample {
    /// Sample index within the session.
    pub index: u64,
    /// True LTC instant of the sample (ground truth), ns.
    pub ltc_time_ns: i64,
    /// Robot PC timestamp as logged (robot clock plus jitter), ns.
    pub robot_pc_time_ns: i64,
    /// Measured `world_from_ee` (flange; position noise 20 µm).
    pub ee_pose: Isometry3<f64>,
    /// Measured force the environment exerts on the tool, world (robot base) frame, newtons:
    /// contact force plus noise and a slowly varying bias.
    pub force_world_n: Vector3<f64>,
    /// Measured torque about the flange origin, world frame, N·m (lever arm of the stick).
    pub torque_world_nm: Vector3<f64>,
    /// Contact point (stick tip on the surface), world frame, when in contact.
    pub contact_point_world: Option<Point3<f64>>,
    /// Whether the stick is in contact with the object.
    pub in_contact: bool,
}

impl RobotSample {
    /// Stick tip position from the measured pose (`ee_pose * (0, 0, 0.192)`).
    pub fn tip_world(&self) -> Point3<f64> {
        self.ee_pose * Point3::new(0.0, 0.0, STICK_LENGTH_M)
    }

    /// Tool `z` axis (the stick direction) in the world frame.
    pub fn tool_z_world(&self) -> Vector3<f64> {
        self.ee_pose.rotation * Vector3::z()
    }
}
