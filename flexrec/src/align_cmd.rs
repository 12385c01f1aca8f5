//! `flexrec align`: put the Kinect streams of a recording on the LTC timebase from the sync
//! screen's timecode.

use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use flexrec_sync::align::{self, AlignmentReport, FitOptions};

/// Put the Kinect streams of a recording on the LTC timebase by reading the sync screen.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Input MCAP (never modified).
    #[arg(required_unless_present = "read_image")]
    pub input: Option<PathBuf>,
    /// Output MCAP. The residual plot goes next to it, its extension replaced by `.align.png`
    /// (`-o s.aligned.mcap` writes `s.aligned.align.png`).
    #[arg(short, long, required_unless_present = "read_image")]
    pub output: Option<PathBuf>,
    /// Print the report (or the --read-image reading) as JSON on stdout.
    #[arg(long)]
    pub json: bool,
    /// Instead of aligning a recording, print what the screen reader sees in one picture (PNG
    /// or JPEG: a camera's view of the screen, a screenshot of `flexrec screen`): the timecode,
    /// the marker cell(s) and their weights, the digits' blend, the confidence and the LTC
    /// window the picture shows.
    #[arg(long, value_name = "IMAGE", conflicts_with_all = ["input", "output"])]
    pub read_image: Option<PathBuf>,
    /// With --read-image: the screen's corners in the picture, pixel edges, top-left,
    /// top-right, bottom-right, bottom-left [default: the screen fills the picture].
    #[arg(long, value_name = "x0,y0,x1,y1,x2,y2,x3,y3", value_parser = parse_corners, requires = "read_image")]
    pub corners: Option<[[f64; 2]; 4]>,
    /// Kinect colour exposure time (the camera setting), ms. Only used when too few frames span
    /// two changes of the screen's sub-frame marker to measure it.
    #[arg(long, default_value_t = 8.0)]
    pub kinect_exposure_ms: f64,
    /// Capture-system exposure time (the camera setting), ms. Only used when too few frames span
    /// two changes of the screen's sub-frame marker to measure it.
    #[arg(long, default_value_t = 5.0)]
    pub mvs_exposure_ms: f64,
    /// The sync screen's marker rate, Hz (its display's refresh up to 240 Hz; `flexrec screen`
    /// prints it). Default: what the recording's calibration says (`sync_screen.marker_rate_hz`),
    /// 240 Hz where it says nothing (recordings made before the rate was recorded) and for
    /// --read-image.
    #[arg(long)]
    pub marker_rate_hz: Option<u32>,
}

fn parse_corners(s: &str) -> Result<[[f64; 2]; 4], String> {
    let v: Vec<f64> = s
        .split(',')
        .map(|t| {
            t.trim()
                .parse::<f64>()
                .map_err(|e| format!("{t:?} is not a number: {e}"))
        })
        .collect::<Result<_, _>>()?;
    if v.len() != 8 || v.iter().any(|x| !x.is_finite()) {
        return Err(format!(
            "expected 8 finite numbers x0,y0,x1,y1,x2,y2,x3,y3, got {}",
            v.len()
        ));
    }
    Ok([[v[0], v[1]], [v[2], v[3]], [v[4], v[5]], [v[6], v[7]]])
}

/// `flexrec align --read-image`: one picture's reading.
fn read_image(args: &Args, image: &std::path::Path) -> Result<()> {
    use std::io::Write;
    let rate = args
        .marker_rate_hz
        .unwrap_or(flexrec_schemas::sync_screen::DEFAULT_MARKER_RATE_HZ);
    let r = align::image::read_image(image, args.corners, rate)?;
    let mut out = std::io::stdout().lock();
    if args.json {
        writeln!(out, "{}", serde_json::to_string_pretty(&r)?)?;
        return Ok(());
    }
    let ms = |ns: i64| ns as f64 / 1e6;
    // Time of day with the sub-second to the microsecond.
    let tod = |ns: i64| {
        let s = ns.div_euclid(1_000_000_000);
        format!(
            "{:02}:{:02}:{:02}.{:06}",
            s / 3600 % 24,
            s / 60 % 60,
            s % 60,
            ns.rem_euclid(1_000_000_000) / 1000
        )
    };
    writeln!(
        out,
        "{}: {}x{}, screen corners {}",
        r.image.display(),
        r.width,
        r.height,
        align::image::corners_text(&r.corners_px)
    )?;
    writeln!(
        out,
        "timecode {} (frame {}), blend {:.3}, confidence {:.3}, segment residual {:.3}",
        r.timecode, r.frame_index, r.blend, r.confidence, r.residual_rms
    )?;
    match &r.marker {
        Some(m) => writeln!(
            out,
            "marker at {} Hz: first lit cell {} (value {} since midnight, shown from {}), {} lit, \
             weights {:?}; cells {:?}",
            m.rate_hz,
            m.first_cell,
            m.first_marker_index,
            tod(m.first_marker_start_ns),
            m.count,
            m.weights
                .iter()
                .map(|w| (w * 1000.0).round() / 1000.0)
                .collect::<Vec<_>>(),
            m.cells
                .iter()
                .map(|w| (w * 1000.0).round() / 1000.0)
                .collect::<Vec<_>>(),
        )?,
        None => writeln!(out, "marker: not readable (no single run of lit cells)")?,
    }
    writeln!(
        out,
        "LTC shown: {} .. {} ({:.3} ms)",
        tod(r.ltc_window_ns[0]),
        tod(r.ltc_window_ns[1]),
        ms(r.ltc_window_ns[1] - r.ltc_window_ns[0])
    )?;
    Ok(())
}

pub fn run(args: Args) -> Result<()> {
    if let Some(hz) = args.marker_rate_hz {
        let range = flexrec_schemas::sync_screen::MARKER_RATE_RANGE_HZ;
        if !range.contains(&hz) {
            bail!(
                "--marker-rate-hz {hz}: the screen's marker runs at {}..={} Hz",
                range.start(),
                range.end()
            );
        }
    }
    if let Some(image) = &args.read_image {
        return read_image(&args, image);
    }
    let (Some(input), Some(output)) = (args.input.clone(), args.output.clone()) else {
        bail!("give an input and --output (or --read-image IMAGE)");
    };
    if input == output {
        bail!("the output {} must differ from the input", output.display());
    }
    let mut options = FitOptions::default()
        .kinect_exposure_ns(args.kinect_exposure_ms * 1e6)
        .capture_exposure_ns(args.mvs_exposure_ms * 1e6);
    if let Some(hz) = args.marker_rate_hz {
        options = options.marker_rate_hz(hz);
    }
    let spinner = indicatif::ProgressBar::new_spinner();
    spinner.set_message(format!("reading the sync screen in {}", input.display()));
    spinner.enable_steady_tick(std::time::Duration::from_millis(200));
    let analysis = align::analyze(&input, &options);
    spinner.finish_and_clear();
    let analysis = analysis.with_context(|| format!("aligning {}", input.display()))?;
    let report = AlignmentReport::from_analysis(&analysis);
    let counts = align::rewrite(
        &input,
        &output,
        &analysis.fit,
        &analysis.cameras,
        &report.metadata(),
    )
    .with_context(|| format!("writing {}", output.display()))?;
    let png = output.with_extension("align.png");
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
                output.display(),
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
