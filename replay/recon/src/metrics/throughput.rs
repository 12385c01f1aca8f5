//! How many frames per second the metrics score on the calling thread (for `flexrec bench eval`).

use std::time::{Duration, Instant};

use nalgebra::Point3;

use super::{GroundTruth, MetricOptions, cd_ul1_mm, evaluate, jaccard_index, l_pfd, l_roi};
use crate::error::{ReconError, Result};
use crate::mesh::Mesh;

/// One frame to score: a prediction, its ground truth and, in contact, the contact point (world
/// frame, metres).
#[derive(Debug, Clone, Copy)]
pub struct EvalFrame<'a> {
    /// The predicted mesh.
    pub prediction: &'a Mesh,
    /// The ground-truth mesh.
    pub ground_truth: &'a Mesh,
    /// The contact point, or `None` out of contact (then `L_ROI` is not scored).
    pub contact_point: Option<Point3<f64>>,
}

/// Frames per second of each metric alone and of all of them together, measured on the calling
/// thread (wall clock, the best of the rounds). Every figure includes everything that metric
/// needs per frame (sampling, grids), as scoring a stream where the ground truth changes every
/// frame would; [`Throughput::prepared_fps`] is the exception.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Throughput {
    /// Frames scored per metric (frames × rounds).
    pub frames: usize,
    /// Frames with a contact point among them (the ones `L_ROI` is timed on).
    pub frames_with_contact: usize,
    /// `J` at the options' grid resolution, frames/s.
    pub jaccard_fps: f64,
    /// `CD_UL1`, frames/s.
    pub cd_ul1_fps: f64,
    /// `L_PFD`, frames/s.
    pub l_pfd_fps: f64,
    /// `L_ROI` (frames with a contact point only; 0 if there are none), frames/s.
    pub l_roi_fps: f64,
    /// All four through [`evaluate`] (ground-truth preparation included), frames/s.
    pub evaluate_fps: f64,
    /// All four against an already prepared [`GroundTruth`] (many predictions against one
    /// ground truth), frames/s.
    pub prepared_fps: f64,
}

fn fps(frames: usize, elapsed: Duration) -> f64 {
    let s = elapsed.as_secs_f64();
    if frames == 0 {
        0.0
    } else if s > 0.0 {
        frames as f64 / s
    } else {
        f64::INFINITY
    }
}

/// Scores `frames` `rounds` times over with each metric in turn and reports frames per second
/// of the fastest round; the results are checked to be finite (so the work cannot be optimised
/// away) and discarded.
///
/// Fails when `frames` is empty, `rounds` is zero, or a metric fails on a frame.
pub fn throughput(
    frames: &[EvalFrame<'_>],
    options: &MetricOptions,
    rounds: usize,
) -> Result<Throughput> {
    if frames.is_empty() || rounds == 0 {
        return Err(ReconError::InvalidOption {
            name: "throughput frames × rounds",
            value: format!("{} × {rounds}", frames.len()),
            reason: "expected at least one frame and one round".into(),
        });
    }
    options.validate()?;
    let n = frames.len() * rounds;
    let check = |what: &str, v: f64| {
        if v.is_finite() {
            Ok(())
        } else {
            Err(ReconError::Mesh {
                what: what.into(),
                reason: format!("metric is not finite ({v})"),
            })
        }
    };
    // Best round: the least disturbed by whatever else the machine runs.
    let time = |f: &mut dyn FnMut(&EvalFrame<'_>) -> Result<()>| -> Result<Duration> {
        let mut best = Duration::MAX;
        for _ in 0..rounds {
            let start = Instant::now();
            for frame in frames {
                f(frame)?;
            }
            best = best.min(start.elapsed());
        }
        Ok(best)
    };
    let jaccard = time(&mut |f| {
        let j = jaccard_index(
            f.prediction,
            f.ground_truth,
            options.get_jaccard_resolution(),
        )?;
        check(f.prediction.name(), j)
    })?;
    let cd = time(&mut |f| {
        check(
            f.prediction.name(),
            cd_ul1_mm(f.prediction, f.ground_truth, options)?,
        )
    })?;
    let pfd = time(&mut |f| {
        check(
            f.prediction.name(),
            l_pfd(f.prediction, f.ground_truth, options)?,
        )
    })?;
    let with_contact = frames.iter().filter(|f| f.contact_point.is_some()).count();
    let roi = time(&mut |f| match &f.contact_point {
        Some(t) => check(
            f.prediction.name(),
            l_roi(f.prediction, f.ground_truth, t, options)?,
        ),
        None => Ok(()),
    })?;
    let all = time(&mut |f| {
        let m = evaluate(f.prediction, f.ground_truth, f.contact_point, options)?;
        check(
            f.prediction.name(),
            m.j + m.cd_ul1_mm + m.l_pfd + m.l_roi.unwrap_or(0.0),
        )
    })?;
    let prepared: Vec<GroundTruth> = frames
        .iter()
        .map(|f| GroundTruth::new(f.ground_truth, options))
        .collect::<Result<_>>()?;
    let mut prepared_time = Duration::MAX;
    for _ in 0..rounds {
        let start = Instant::now();
        for (f, gt) in frames.iter().zip(&prepared) {
            let m = gt.evaluate(f.prediction, f.contact_point)?;
            check(
                f.prediction.name(),
                m.j + m.cd_ul1_mm + m.l_pfd + m.l_roi.unwrap_or(0.0),
            )?;
        }
        prepared_time = prepared_time.min(start.elapsed());
    }
    let per_round = frames.len();
    Ok(Throughput {
        frames: n,
        frames_with_contact: with_contact * rounds,
        jaccard_fps: fps(per_round, jaccard),
        cd_ul1_fps: fps(per_round, cd),
        l_pfd_fps: fps(per_round, pfd),
        l_roi_fps: fps(with_contact, roi),
        evaluate_fps: fps(per_round, all),
        prepared_fps: fps(per_round, prepared_time),
    })
}
