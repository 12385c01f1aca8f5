//! `flexrec bench sim`: the render rate of every simulated camera against the rate it streams at.

use crate::render::{RenderConfig, bench_world};
use crate::{Result, World, WorldConfig};
use flexrec_base::bench::{Figure, Report, Target};

/// Renders `frames` frames per camera of a poke of `object` on the calling thread and reports
/// each camera's rate and the whole rig's real-time factor on one core.
pub fn sim_bench(object: &str, frames: usize) -> Result<Report> {
    let world = World::new(WorldConfig::new(object.to_string()))?;
    let bench = bench_world(&world, RenderConfig::default(), frames)?;
    let mut report = Report::new("bench sim");
    let sec = report.section(format!(
        "rendering {frames} frames per camera of a {object} poke on one core"
    ));
    sec.text(format!(
        "{:<10} {:>10} {:>10} {:>12} {:>12}",
        "camera", "frames/s", "needs Hz", "ratio wall", "ratio CPU"
    ));
    for c in &bench.cameras {
        sec.text(format!(
            "{:<10} {:>10.1} {:>10.1} {:>12.2} {:>12}",
            c.camera.as_str(),
            c.frames_per_s,
            c.required_hz,
            c.ratio,
            c.cpu_ratio
                .map(|r| format!("{r:.2}"))
                .unwrap_or_else(|| "unknown".into())
        ));
    }
    sec.figure(
        Figure::new(
            "all cameras on one core (wall)",
            bench.all_cameras_ratio,
            "x real time",
        )
        .target(Target::AtLeast(1.0)),
    )
    .figure(Figure::maybe(
        "all cameras on one core (thread CPU)",
        bench.all_cameras_cpu_ratio,
        "x real time",
        "no thread CPU time on this system",
    ));
    if bench.all_cameras_ratio < 1.0 {
        sec.text("below real time: `flexrec session` paces devices on simulated time, so timestamps stay exact while devices fall behind");
    }
    Ok(report)
}
