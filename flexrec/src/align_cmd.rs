//! `flexrec align`: put the Kinect streams of a recording on the LTC timebase from the sync
//! screen's timecode.

use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use flexrec_sync::align::{self, AlignmentReport, FitOptions};

/// Put the Kinect streams of a recording on the LTC timebase by reading the sync screen.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Input MCAP (never modified).
    pub input: PathBuf,
    /// Output MCAP (the residual plot goes next to it, `<output>.align.png`).
    #[arg(short, long)]
    pub output: PathBuf,
    /// Print the report as JSON on stdout.
    #[arg(long)]
    pub json: bool,
    /// Kinect colour exposure time (the camera setting), ms. Only used when too few frames span
    /// two changes of the screen's sub-frame marker to measure it.
    #[arg(long, default_value_t = 8.0)]
    pub kinect_exposure_ms: f64,
    /// Capture-system exposure time (the camera setting), ms. Only used when too few frames span
    /// two changes of the screen's sub-frame marker to measure it.
    #[arg(long, default_value_t = 5.0)]
    pub mvs_exposure_ms: f64,
    /// The sync screen's marker rate, Hz (its display's refresh up to 240 Hz). Default: what
    /// the recording's calibration says (`sync_screen.marker_rate_hz`), 240 Hz where it says
    /// nothing (recordings made before the rate was recorded).
    #[arg(long)]
    pub marker_rate_hz: Option<u32>,
}

pub fn run(args: Args) -> Result<()> {
    if args.input == args.output {
        bail!(
            "the output {} must differ from the input",
            args.output.display()
        );
    }
    let mut options = FitOptions::default()
        .kinect_exposure_ns(args.kinect_exposure_ms * 1e6)
        .capture_exposure_ns(args.mvs_exposure_ms * 1e6);
    if let Some(hz) = args.marker_rate_hz {
        let range = flexrec_schemas::sync_screen::MARKER_RATE_RANGE_HZ;
        if !range.contains(&hz) {
            bail!(
                "--marker-rate-hz {hz}: the screen's marker runs at {}..={} Hz",
                range.start(),
                range.end()
            );
        }
        options = options.marker_rate_hz(hz);
    }
    let spinner = indicatif::ProgressBar::new_spinner();
    spinner.set_message(format!(
        "reading the sync screen in {}",
        args.input.display()
    ));
    spinner.enable_steady_tick(std::time::Duration::from_millis(200));
    let analysis = align::analyze(&args.input, &options);
    spinner.finish_and_clear();
    let analysis = analysis.with_context(|| format!("aligning {}", args.input.display()))?;
    let report = AlignmentReport::from_analysis(&analysis);
    let counts = align::rewrite(
        &args.input,
        &args.output,
        &analysis.fit,
        &analysis.cameras,
        &report.metadata(),
    )
    .with_context(|| format!("writing {}", args.output.display()))?;
    let png = args.output.with_extension("align.png");
    align::report::write_residual_png(&png, &analysis)?;
    // Written with `writeln!`: a closed pipe (`| head`) ends the output quietly instead of panicking.
    use std::io::Write;
    let mut out = std::io::stdout().lock();
    let written = if args.json {
        writeln!(out, "{}", serde_json::to_string_pretty(&report)?)
    } else {
        writeln!(out, "{}", report.summary()).and_then(|()| {
            writeln!(
                out,
                "wrote {} ({} Kinect messages retimed, {} copied) and {}",
                args.output.display(),
                counts.kinect_messages,
                counts.other_messages,
                png.display()
            )
        })
    };
    match written {
        Err(e) if e.kind() != std::io::ErrorKind::BrokenPipe => return Err(e.into()),
        _ => {}
    }
    Ok(())
}
