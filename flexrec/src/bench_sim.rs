//! `flexrec bench sim`: render rate of every simulated camera against the 30 Hz it needs.

use flexrec_recorder::sim::render::{RenderConfig, bench_world};
use flexrec_recorder::sim::{World, WorldConfig};

/// Arguments of `flexrec bench sim`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Object to render.
    #[arg(long, default_value = "foam_dice")]
    pub object: String,
    /// Frames per camera, spread over a poke sequence.
    #[arg(long, default_value_t = 90)]
    pub frames: usize,
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let world = World::new(WorldConfig::new(args.object.clone()))?;
    println!(
        "rendering {} frames per camera of a {} poke on one core ...",
        args.frames, args.object
    );
    let bench = bench_world(&world, RenderConfig::default(), args.frames)?;
    println!(
        "{:<10} {:>10} {:>10} {:>12} {:>12}",
        "camera", "frames/s", "needs Hz", "ratio wall", "ratio CPU"
    );
    for c in &bench.cameras {
        println!(
            "{:<10} {:>10.1} {:>10.1} {:>12.2} {:>12}",
            c.camera.as_str(),
            c.frames_per_s,
            c.required_hz,
            c.ratio,
            c.cpu_ratio
                .map(|r| format!("{r:.2}"))
                .unwrap_or_else(|| "-".into())
        );
    }
    println!(
        "all cameras on one core: {:.2}x real time (wall), {} (thread CPU); target >= 1.0",
        bench.all_cameras_ratio,
        bench
            .all_cameras_cpu_ratio
            .map(|r| format!("{r:.2}x"))
            .unwrap_or_else(|| "-".into())
    );
    if bench.all_cameras_ratio < 1.0 {
        println!(
            "below real time: `flexrec session` paces devices on simulated time, so timestamps stay exact while devices fall behind"
        );
    }
    Ok(())
}
