//! Stiffness from force against indentation: a RANSAC line fit (Hooke's law with an offset, as
//! the PokeFlex authors estimated their objects' stiffness).
//!
//! Hand-written: a two-parameter RANSAC is a few dozen lines; no maintained crate offers it for
//! plain slices without pulling in a geometry framework.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::error::{Result, SimError};

/// Options of [`fit_stiffness_ransac`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct RansacOptions {
    /// Number of random two-point hypotheses.
    pub iterations: u32,
    /// Largest absolute force residual of an inlier, newtons.
    pub inlier_threshold_n: f64,
    /// Smallest fraction of samples that must be inliers.
    pub min_inlier_fraction: f64,
    /// Seed of the hypothesis sampling.
    pub seed: u64,
    /// Whether to fit `F = k d + b` (true) or Hooke's law through the origin `F = k d`.
    pub fit_intercept: bool,
}

impl Default for RansacOptions {
    fn default() -> Self {
        RansacOptions {
            iterations: 500,
            inlier_threshold_n: 0.2,
            min_inlier_fraction: 0.3,
            seed: 0,
            fit_intercept: true,
        }
    }
}

impl RansacOptions {
    /// Number of hypotheses. Default 500.
    pub fn iterations(mut self, v: u32) -> Self {
        self.iterations = v;
        self
    }
    /// Inlier residual threshold. Default 0.2 N.
    pub fn inlier_threshold_n(mut self, v: f64) -> Self {
        self.inlier_threshold_n = v;
        self
    }
    /// Minimum inlier fraction for success. Default 0.3.
    pub fn min_inlier_fraction(mut self, v: f64) -> Self {
        self.min_inlier_fraction = v;
        self
    }
    /// Sampling seed. Default 0.
    pub fn seed(mut self, v: u64) -> Self {
        self.seed = v;
        self
    }
    /// Fit an offset as well as the slope. Default true.
    pub fn fit_intercept(mut self, v: bool) -> Self {
        self.fit_intercept = v;
        self
    }
}

/// The result of a stiffness fit.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct StiffnessFit {
    /// Slope of force against indentation, N/m.
    pub stiffness_n_per_m: f64,
    /// Force at zero indentation, newtons (0 without intercept).
    pub intercept_n: f64,
    /// Number of inliers of the final model.
    pub inliers: usize,
    /// Number of samples.
    pub samples: usize,
    /// RMS force residual over the inliers, newtons.
    pub rms_residual_n: f64,
}

fn least_squares(d: &[f64], f: &[f64], idx: &[usize], intercept: bool) -> Option<(f64, f64)> {
    let n = idx.len() as f64;
    if intercept {
        if idx.len() < 2 {
            return None;
        }
        let md = idx.iter().map(|&i| d[i]).sum::<f64>() / n;
        let mf = idx.iter().map(|&i| f[i]).sum::<f64>() / n;
        let sdd = idx.iter().map(|&i| (d[i] - md).powi(2)).sum::<f64>();
        let sdf = idx.iter().map(|&i| (d[i] - md) * (f[i] - mf)).sum::<f64>();
        if sdd <= f64::EPSILON * n * md.abs().max(1e-12).powi(2) || sdd == 0.0 {
            return None;
        }
        let k = sdf / sdd;
        Some((k, mf - k * md))
    } else {
        let sdd = idx.iter().map(|&i| d[i] * d[i]).sum::<f64>();
        if sdd == 0.0 {
            return None;
        }
        Some((idx.iter().map(|&i| d[i] * f[i]).sum::<f64>() / sdd, 0.0))
    }
}

/// Fits `force_n ≈ k * indentation_m (+ b)` robustly: `iterations` random minimal samples, the
/// hypothesis with the most inliers (residual ≤ threshold) is refined by least squares on its
/// inliers, and the inlier set is recomputed once more.
pub fn fit_stiffness_ransac(
    indentation_m: &[f64],
    force_n: &[f64],
    options: &RansacOptions,
) -> Result<StiffnessFit> {
    if indentation_m.len() != force_n.len() {
        return Err(SimError::Fit(format!(
            "indentation has {} samples, force has {}",
            indentation_m.len(),
            force_n.len()
        )));
    }
    let n = indentation_m.len();
    let minimal = if options.fit_intercept { 2 } else { 1 };
    if n < minimal.max(3) {
        return Err(SimError::Fit(format!(
            "expected at least {} samples, got {n}",
            minimal.max(3)
        )));
    }
    if let Some(i) = (0..n).find(|&i| !indentation_m[i].is_finite() || !force_n[i].is_finite()) {
        return Err(SimError::Fit(format!(
            "sample {i} is not finite (indentation {} m, force {} N)",
            indentation_m[i], force_n[i]
        )));
    }
    if !(options.inlier_threshold_n.is_finite() && options.inlier_threshold_n > 0.0)
        || options.iterations == 0
    {
        return Err(SimError::Fit(format!(
            "invalid options: threshold {} N, {} iterations",
            options.inlier_threshold_n, options.iterations
        )));
    }
    let (d, f) = (indentation_m, force_n);
    let inliers_of = |k: f64, b: f64| -> Vec<usize> {
        (0..n)
            .filter(|&i| (f[i] - (k * d[i] + b)).abs() <= options.inlier_threshold_n)
            .collect()
    };
    let mut rng = ChaCha8Rng::seed_from_u64(options.seed);
    let mut best: Option<(usize, f64, f64)> = None;
    for _ in 0..options.iterations {
        let hyp = if options.fit_intercept {
            let i = rng.random_range(0..n);
            let j = rng.random_range(0..n);
            if (d[i] - d[j]).abs() < 1e-12 {
                continue;
            }
            let k = (f[j] - f[i]) / (d[j] - d[i]);
            (k, f[i] - k * d[i])
        } else {
            let i = rng.random_range(0..n);
            if d[i].abs() < 1e-12 {
                continue;
            }
            (f[i] / d[i], 0.0)
        };
        let count = (0..n)
            .filter(|&i| (f[i] - (hyp.0 * d[i] + hyp.1)).abs() <= options.inlier_threshold_n)
            .count();
        if best.is_none_or(|(c, _, _)| count > c) {
            best = Some((count, hyp.0, hyp.1));
        }
    }
    let (_, k0, b0) =
        best.ok_or_else(|| SimError::Fit("indentation does not vary; slope undefined".into()))?;
    let mut idx = inliers_of(k0, b0);
    let (mut k, mut b) = least_squares(d, f, &idx, options.fit_intercept)
        .ok_or_else(|| SimError::Fit("inliers have no spread in indentation".into()))?;
    let refined = inliers_of(k, b);
    if let Some((k2, b2)) = least_squares(d, f, &refined, options.fit_intercept) {
        idx = refined;
        k = k2;
        b = b2;
    }
    let frac = idx.len() as f64 / n as f64;
    if frac < options.min_inlier_fraction {
        return Err(SimError::Fit(format!(
            "only {} of {n} samples ({:.0} %) are inliers, expected at least {:.0} %",
            idx.len(),
            frac * 100.0,
            options.min_inlier_fraction * 100.0
        )));
    }
    let rms = (idx
        .iter()
        .map(|&i| (f[i] - (k * d[i] + b)).powi(2))
        .sum::<f64>()
        / idx.len() as f64)
        .sqrt();
    Ok(StiffnessFit {
        stiffness_n_per_m: k,
        intercept_n: b,
        inliers: idx.len(),
        samples: n,
        rms_residual_n: rms,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn recovers_slope_despite_gross_outliers() {
        let d: Vec<f64> = (0..200).map(|i| i as f64 * 5e-5).collect();
        let mut f: Vec<f64> = d.iter().map(|x| 700.0 * x + 0.1).collect();
        // A third of the samples are gross outliers, all pulling a least-squares slope down.
        for i in (0..200).step_by(3) {
            f[i] = -1.0;
        }
        let fit = fit_stiffness_ransac(&d, &f, &RansacOptions::default()).unwrap();
        assert!((fit.stiffness_n_per_m - 700.0).abs() < 1e-6, "{fit:?}");
        assert!((fit.intercept_n - 0.1).abs() < 1e-9);
        assert_eq!(fit.inliers, 200 - 67);
        let through_origin =
            fit_stiffness_ransac(&d, &f, &RansacOptions::default().fit_intercept(false)).unwrap();
        // Through the origin the 0.1 N offset tilts the slope a little; the outliers do not.
        assert!(
            (through_origin.stiffness_n_per_m - 700.0).abs() < 0.03 * 700.0,
            "{through_origin:?}"
        );
    }

    #[test]
    fn bad_input_is_an_error() {
        let e = fit_stiffness_ransac(&[0.0, 1.0, 2.0], &[0.0, 1.0], &RansacOptions::default())
            .unwrap_err();
        assert_eq!(
            e.to_string(),
            "stiffness fit: indentation has 3 samples, force has 2"
        );
        let e = fit_stiffness_ransac(
            &[0.0, f64::NAN, 2.0],
            &[0.0, 1.0, 2.0],
            &RansacOptions::default(),
        )
        .unwrap_err();
        assert!(e.to_string().contains("sample 1 is not finite"), "{e}");
        let e = fit_stiffness_ransac(&[1.0; 5], &[1.0; 5], &RansacOptions::default()).unwrap_err();
        assert!(e.to_string().contains("does not vary"), "{e}");
    }
}
