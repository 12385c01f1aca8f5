//! The built-in stiffness plugin: RANSAC fit of push force against indentation over the contact
//! phases of a poking session, as the PokeFlex paper estimates object stiffness.
//!
//! Per bundle (reference `/robot/ee_pose`, with `/robot/wrench` interpolated and the nearest
//! `/robot/contact`): while in contact, the indentation is the stick-tip travel along the push
//! direction since contact onset (tip = ee pose applied to `(0, 0, 0.192 m)`, push direction =
//! the stick axis at onset) and the force is the measured force projected on the push direction
//! (the object pushes back, so it is `-f · u`). Every contact phase gets its own fit when it ends;
//! the session estimate is a fit over all samples.

use crate::geometry::{stick_axis, stick_tip};
use crate::plugin::{Bundle, Input, OutputTopic, Outputs, Plugin, PluginInputs};
use crate::{ReplayError, Result};
use flexrec_schemas::RosMessage;
use flexrec_schemas::flexrec_msgs::Scalars;
use flexrec_schemas::std_msgs::Header;
use flexrec_schemas::topics;
use nalgebra::{Point3, Vector3};
use std::collections::BTreeMap;

/// Topic of the per-sample record (`indentation_m`, `force_n`).
pub const SAMPLES_TOPIC: &str = "/plugins/stiffness/samples";
/// Topic of the estimates (`stiffness_n_per_m`, `intercept_n`, `inliers`, `samples`, `rms_n`).
pub const ESTIMATE_TOPIC: &str = "/plugins/stiffness/estimate";

/// Options of the RANSAC line fit.
#[derive(Debug, Clone, PartialEq)]
pub struct RansacOptions {
    iterations: usize,
    inlier_threshold_n: f64,
    seed: u64,
    min_samples: usize,
}

impl Default for RansacOptions {
    fn default() -> Self {
        Self {
            iterations: 200,
            inlier_threshold_n: 0.25,
            seed: 1,
            min_samples: 10,
        }
    }
}

impl RansacOptions {
    /// Options with the defaults below.
    pub fn new() -> Self {
        Self::default()
    }
    /// Random two-sample hypotheses tried. Default: 200.
    pub fn iterations(mut self, n: usize) -> Self {
        self.iterations = n.max(1);
        self
    }
    /// Largest force residual of an inlier, N. Default: 0.25.
    pub fn inlier_threshold_n(mut self, threshold: f64) -> Self {
        self.inlier_threshold_n = threshold;
        self
    }
    /// Seed of the hypothesis sampler (fits are reproducible). Default: 1.
    pub fn seed(mut self, seed: u64) -> Self {
        self.seed = seed;
        self
    }
    /// Fewest samples a fit accepts. Default: 10.
    pub fn min_samples(mut self, n: usize) -> Self {
        self.min_samples = n.max(3);
        self
    }
}

/// A fitted line `force = k * indentation + intercept`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StiffnessFit {
    /// Slope, N/m.
    pub stiffness_n_per_m: f64,
    /// Intercept, N (sensor bias, preload).
    pub intercept_n: f64,
    /// Inliers of the final model.
    pub inliers: usize,
    /// Samples fitted.
    pub samples: usize,
    /// RMS residual of the inliers, N.
    pub rms_n: f64,
}

fn least_squares(d: &[f64], f: &[f64], idx: &[usize]) -> Option<(f64, f64)> {
    let n = idx.len() as f64;
    let (mut sd, mut sf, mut sdd, mut sdf) = (0.0, 0.0, 0.0, 0.0);
    for &i in idx {
        sd += d[i];
        sf += f[i];
        sdd += d[i] * d[i];
        sdf += d[i] * f[i];
    }
    let den = n * sdd - sd * sd;
    if den.abs() < 1e-18 {
        return None;
    }
    let k = (n * sdf - sd * sf) / den;
    Some((k, (sf - k * sd) / n))
}

/// Fits `force = k * indentation + b` robustly: RANSAC over two-sample hypotheses, then least
/// squares on the best consensus set.
pub fn fit_stiffness_ransac(
    indentation_m: &[f64],
    force_n: &[f64],
    options: &RansacOptions,
) -> Result<StiffnessFit> {
    let fail = |reason: String| ReplayError::Plugin {
        plugin: "stiffness".into(),
        reason,
    };
    if indentation_m.len() != force_n.len() {
        return Err(fail(format!(
            "indentation has {} samples, force has {}",
            indentation_m.len(),
            force_n.len()
        )));
    }
    let n = indentation_m.len();
    if n < options.min_samples {
        return Err(fail(format!(
            "expected at least {} contact samples, got {n}",
            options.min_samples
        )));
    }
    if let Some(i) = (0..n).find(|&i| !indentation_m[i].is_finite() || !force_n[i].is_finite()) {
        return Err(fail(format!(
            "sample {i} is not finite (indentation {} m, force {} N)",
            indentation_m[i], force_n[i]
        )));
    }
    let (d, f) = (indentation_m, force_n);
    let threshold = options.inlier_threshold_n;
    let inliers_of = |k: f64, b: f64| -> Vec<usize> {
        (0..n)
            .filter(|&i| (f[i] - (k * d[i] + b)).abs() <= threshold)
            .collect()
    };
    let mut rng = flexrec_base::SplitMix64::new(options.seed);
    let mut best: Vec<usize> = Vec::new();
    for _ in 0..options.iterations {
        let (i, j) = (
            rng.next_below(n as u64) as usize,
            rng.next_below(n as u64) as usize,
        );
        if (d[i] - d[j]).abs() < 1e-6 {
            continue;
        }
        let k = (f[j] - f[i]) / (d[j] - d[i]);
        let b = f[i] - k * d[i];
        let inliers = inliers_of(k, b);
        if inliers.len() > best.len() {
            best = inliers;
        }
    }
    if best.len() < 3 {
        return Err(fail(format!(
            "no line fits: best consensus {} of {n} samples within {threshold} N",
            best.len()
        )));
    }
    let (mut k, mut b) = least_squares(d, f, &best)
        .ok_or_else(|| fail("inliers span no indentation range".to_string()))?;
    // One refinement round on the refitted line's consensus.
    let refined = inliers_of(k, b);
    if refined.len() >= best.len()
        && let Some((k2, b2)) = least_squares(d, f, &refined)
    {
        (k, b) = (k2, b2);
        best = refined;
    }
    let rms = (best
        .iter()
        .map(|&i| (f[i] - (k * d[i] + b)).powi(2))
        .sum::<f64>()
        / best.len() as f64)
        .sqrt();
    Ok(StiffnessFit {
        stiffness_n_per_m: k,
        intercept_n: b,
        inliers: best.len(),
        samples: n,
        rms_n: rms,
    })
}

/// A `flexrec_msgs/Scalars` record of `fields`, stamped `stamp_ns`, produced by `frame_id`.
pub fn record(stamp_ns: u64, frame_id: &str, fields: &[(&str, f64)]) -> Scalars {
    Scalars {
        header: Header::new(stamp_ns as i64, frame_id),
        names: fields.iter().map(|(n, _)| (*n).to_string()).collect(),
        values: fields.iter().map(|(_, v)| *v).collect(),
    }
}

struct Onset {
    tip: Point3<f64>,
    axis: Vector3<f64>,
}

/// The stiffness estimator plugin (`--plugin stiffness`).
pub struct StiffnessPlugin {
    options: RansacOptions,
    onset: Option<Onset>,
    phase: (Vec<f64>, Vec<f64>),
    all: (Vec<f64>, Vec<f64>),
    phases: Vec<StiffnessFit>,
    last_time_ns: u64,
    final_fit: Option<StiffnessFit>,
    final_error: Option<String>,
}

impl std::fmt::Debug for StiffnessPlugin {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("StiffnessPlugin")
            .field("samples", &self.all.0.len())
            .field("phases", &self.phases.len())
            .field("final_fit", &self.final_fit)
            .finish()
    }
}

impl Default for StiffnessPlugin {
    fn default() -> Self {
        Self::new(RansacOptions::default())
    }
}

impl StiffnessPlugin {
    /// A plugin fitting with `options`.
    pub fn new(options: RansacOptions) -> Self {
        Self {
            options,
            onset: None,
            phase: (Vec::new(), Vec::new()),
            all: (Vec::new(), Vec::new()),
            phases: Vec::new(),
            last_time_ns: 0,
            final_fit: None,
            final_error: None,
        }
    }

    /// The session estimate, after [`Plugin::finish`].
    pub fn estimate(&self) -> Option<&StiffnessFit> {
        self.final_fit.as_ref()
    }

    /// The per-contact-phase estimates.
    pub fn phase_estimates(&self) -> &[StiffnessFit] {
        &self.phases
    }

    fn end_phase(&mut self, time_ns: u64, out: &mut Outputs) -> Result<()> {
        let (d, f) = std::mem::take(&mut self.phase);
        if d.len() >= self.options.min_samples {
            match fit_stiffness_ransac(&d, &f, &self.options) {
                Ok(fit) => {
                    out.scalar("phase_stiffness_n_per_m", fit.stiffness_n_per_m);
                    out.message(ESTIMATE_TOPIC, &estimate_record(time_ns, "phase", &fit))?;
                    self.phases.push(fit);
                }
                Err(e) => tracing::warn!("contact phase ending at {time_ns} ns: {e}"),
            }
        }
        Ok(())
    }
}

fn estimate_record(time_ns: u64, scope: &str, fit: &StiffnessFit) -> Scalars {
    record(
        time_ns,
        scope,
        &[
            ("stiffness_n_per_m", fit.stiffness_n_per_m),
            ("intercept_n", fit.intercept_n),
            ("inliers", fit.inliers as f64),
            ("samples", fit.samples as f64),
            ("rms_n", fit.rms_n),
        ],
    )
}

impl Plugin for StiffnessPlugin {
    fn name(&self) -> &str {
        "stiffness"
    }

    fn inputs(&self) -> PluginInputs {
        PluginInputs::new(topics::robot::EE_POSE.name())
            .history(crate::plugin::DEFAULT_HISTORY)
            .input(Input::new(topics::robot::WRENCH.name()).interpolate())
            .input(Input::new(topics::robot::CONTACT.name()))
    }

    fn output_topics(&self) -> Vec<OutputTopic> {
        [SAMPLES_TOPIC, ESTIMATE_TOPIC]
            .into_iter()
            .map(|topic| OutputTopic {
                topic: topic.to_string(),
                type_name: Scalars::TYPE_NAME.to_string(),
            })
            .collect()
    }

    fn process(&mut self, bundle: &Bundle<'_>, out: &mut Outputs) -> Result<()> {
        let frame = bundle.frame;
        let time_ns = frame.log_time_ns();
        self.last_time_ns = time_ns;
        let Some(pose) = frame.reference.pose() else {
            return Ok(());
        };
        let in_contact = frame
            .get(topics::robot::CONTACT.name())
            .and_then(|s| s.contact())
            .is_some_and(|c| c.in_contact);
        if !in_contact {
            if self.onset.take().is_some() {
                self.end_phase(time_ns, out)?;
            }
            return Ok(());
        }
        let Some(force) = frame
            .get(topics::robot::WRENCH.name())
            .and_then(|s| s.force_n())
        else {
            return Ok(());
        };
        let tip = stick_tip(pose);
        let onset = self.onset.get_or_insert_with(|| Onset {
            tip,
            axis: stick_axis(pose),
        });
        let indentation_m = (tip - onset.tip).dot(&onset.axis);
        let force_n = -force.dot(&onset.axis);
        self.phase.0.push(indentation_m);
        self.phase.1.push(force_n);
        self.all.0.push(indentation_m);
        self.all.1.push(force_n);
        out.scalar("indentation_m", indentation_m);
        out.scalar("force_n", force_n);
        out.message(
            SAMPLES_TOPIC,
            &record(
                time_ns,
                "sample",
                &[("indentation_m", indentation_m), ("force_n", force_n)],
            ),
        )?;
        Ok(())
    }

    fn finish(&mut self, out: &mut Outputs) -> Result<()> {
        if self.onset.take().is_some() {
            self.end_phase(self.last_time_ns, out)?;
        }
        match fit_stiffness_ransac(&self.all.0, &self.all.1, &self.options) {
            Ok(fit) => {
                out.scalar("stiffness_n_per_m", fit.stiffness_n_per_m);
                out.message(
                    ESTIMATE_TOPIC,
                    &estimate_record(self.last_time_ns, "session", &fit),
                )?;
                self.final_fit = Some(fit);
            }
            Err(e) => {
                tracing::warn!("{e}");
                self.final_error = Some(e.to_string());
            }
        }
        Ok(())
    }

    fn summary(&self) -> BTreeMap<String, String> {
        let mut m = BTreeMap::new();
        m.insert("contact_samples".into(), self.all.0.len().to_string());
        m.insert("contact_phases".into(), self.phases.len().to_string());
        match (&self.final_fit, &self.final_error) {
            (Some(fit), _) => {
                m.insert(
                    "stiffness_n_per_m".into(),
                    format!("{:.3}", fit.stiffness_n_per_m),
                );
                m.insert("intercept_n".into(), format!("{:.4}", fit.intercept_n));
                m.insert("inliers".into(), fit.inliers.to_string());
                m.insert("rms_n".into(), format!("{:.4}", fit.rms_n));
            }
            (None, Some(e)) => {
                m.insert("error".into(), e.clone());
            }
            (None, None) => {}
        }
        m
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ransac_recovers_a_line_despite_outliers() {
        let d: Vec<f64> = (0..200).map(|i| i as f64 * 1e-4).collect();
        let mut f: Vec<f64> = d.iter().map(|x| 900.0 * x + 0.3).collect();
        for i in (0..200).step_by(7) {
            f[i] += 5.0;
        }
        let fit = fit_stiffness_ransac(&d, &f, &RansacOptions::default()).expect("fit");
        assert!((fit.stiffness_n_per_m - 900.0).abs() < 1e-6, "{fit:?}");
        assert!((fit.intercept_n - 0.3).abs() < 1e-9);
        assert_eq!(fit.inliers, 200 - 29);
    }

    #[test]
    fn too_few_samples_is_an_error_naming_the_count() {
        let e = fit_stiffness_ransac(&[0.0, 1.0], &[0.0, 1.0], &RansacOptions::default())
            .expect_err("too few");
        assert!(e.to_string().contains("got 2"), "{e}");
    }
}
