//! Deterministic, random-access noise: the value for sample `index` of stream `stream` depends
//! only on `(seed, stream, index)`, so sensors sampled in any order see the same noise.

use rand::{RngCore, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Named noise streams (ChaCha stream ids).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u64)]
pub enum Stream {
    /// Force sensor noise, x/y/z use `index * 3 + axis`.
    Force = 1,
    /// Torque sensor noise.
    Torque = 2,
    /// End-effector position measurement noise.
    EePosition = 3,
    /// Robot PC timestamp jitter.
    RobotStamp = 4,
    /// Kinect timestamp jitter (per camera: `+ camera offset`).
    KinectStamp = 10,
    /// D405 timestamp jitter.
    D405Stamp = 20,
}

/// FNV-1a 64-bit hash, used to derive sub-seeds from names (stable across platforms and
/// compiler versions, unlike `std`'s hasher).
pub fn fnv1a(bytes: &[u8]) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for &b in bytes {
        h ^= u64::from(b);
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    h
}

/// Mixes a seed with a label into a new seed.
pub fn derive_seed(seed: u64, label: &str) -> u64 {
    let mut bytes = seed.to_le_bytes().to_vec();
    bytes.extend_from_slice(label.as_bytes());
    fnv1a(&bytes)
}

/// A standard normal value for `(seed, stream, index)` (Box–Muller on two ChaCha8 words pairs).
pub fn normal_at(seed: u64, stream: u64, index: u64) -> f64 {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    rng.set_stream(stream);
    rng.set_word_pos(u128::from(index) * 4);
    let a = rng.next_u64();
    let b = rng.next_u64();
    // u1 in (0, 1], u2 in [0, 1).
    let u1 = 1.0 - (a >> 11) as f64 * (1.0 / (1u64 << 53) as f64);
    let u2 = (b >> 11) as f64 * (1.0 / (1u64 << 53) as f64);
    (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn random_access_is_order_independent_and_standard_normal() {
        let forward: Vec<f64> = (0..5000).map(|i| normal_at(7, 1, i)).collect();
        let backward: Vec<f64> = (0..5000).rev().map(|i| normal_at(7, 1, i)).collect();
        assert!(
            forward
                .iter()
                .zip(backward.iter().rev())
                .all(|(a, b)| a.to_bits() == b.to_bits())
        );
        let mean = forward.iter().sum::<f64>() / 5000.0;
        let var = forward.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / 5000.0;
        assert!(mean.abs() < 0.05, "mean {mean}");
        assert!((var - 1.0).abs() < 0.06, "var {var}");
        assert_ne!(normal_at(7, 1, 3).to_bits(), normal_at(7, 2, 3).to_bits());
        assert_ne!(normal_at(7, 1, 3).to_bits(), normal_at(8, 1, 3).to_bits());
    }
}
