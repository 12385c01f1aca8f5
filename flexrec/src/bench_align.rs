//! `flexrec bench align`: accuracy of the offline Kinect alignment against the simulator's ground
//! truth over many random sessions, next to the frame-level baseline, and the screen reader's
//! speed.

use anyhow::{Context, Result};
use flexrec_recorder::sim::camera::Camera;
use flexrec_recorder::sim::clock::{ClockConfig, StreamKind};
use flexrec_recorder::sim::render::{LabRenderer, RenderConfig};
use flexrec_recorder::sim::screen::SyncScreenTiming;
use flexrec_recorder::sim::{CameraId, World, WorldConfig};
use flexrec_sync::align::fit::{self, FitOptions, Observation};
use flexrec_sync::align::{CameraModel, CameraReader, ScreenCorners, ScreenReading};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Alignment accuracy against ground truth over random simulated sessions.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Number of random sessions.
    #[arg(long, default_value_t = 8)]
    pub sessions: usize,
    /// Seconds of each session rendered (a poke sequence lasts 5-6 s; the drift needs a span).
    #[arg(long, default_value_t = 12.0)]
    pub seconds: f64,
    /// Share of frames whose screen is occluded or unreadable.
    #[arg(long, default_value_t = 0.3)]
    pub occluded_share: f64,
    /// Share of decoded frames given a wrong value (misreads).
    #[arg(long, default_value_t = 0.02)]
    pub misread_share: f64,
    /// Seed of the random sessions.
    #[arg(long, default_value_t = 7)]
    pub seed: u64,
    /// Object of the sessions.
    #[arg(long, default_value = "sponge")]
    pub object: String,
}

fn camera_model(cam: &Camera) -> CameraModel {
    let info = cam.color_camera_info();
    let pose = cam.world_from_color(&nalgebra::Isometry3::identity());
    let t = pose.translation.vector;
    let q = pose.rotation.coords;
    CameraModel {
        width: info.width,
        height: info.height,
        fx_fy_cx_cy: [info.k[0], info.k[4], info.k[2], info.k[5]],
        distortion: info.d.clone(),
        translation_m: [t.x, t.y, t.z],
        rotation_xyzw: [q.x, q.y, q.z, q.w],
    }
}

struct SessionResult {
    errors_ns: Vec<f64>,
    baseline_errors_ns: Vec<f64>,
    drift_error_ppm: f64,
    baseline_drift_error_ppm: f64,
    offset_covered: bool,
    drift_covered: bool,
    /// Reported 95% half-widths: offset (ns) and drift (ppm).
    half_widths: (f64, f64),
    method: String,
    blended: usize,
}

/// Paints a rectangle over part of the screen's bounding box (occlusion) or all of it (glare).
fn corrupt(rgb: &mut [u8], width: usize, bbox: [usize; 4], rng: &mut ChaCha8Rng) {
    let [x0, y0, x1, y1] = bbox;
    let w = x1 - x0;
    let (rx0, rx1, ry0, ry1, c) = if rng.random_bool(0.5) {
        // Something in front of part of the screen.
        let a = x0 + rng.random_range(0..w / 2);
        (a, (a + w / 3).min(x1), y0, y1, [rng.random::<u8>(), 90, 60])
    } else {
        // Glare / unreadable: a washed-out screen.
        (x0, x1, y0, y1, [200, 200, 200])
    };
    for y in ry0..ry1 {
        for x in rx0..rx1 {
            let i = (y * width + x) * 3;
            rgb[i..i + 3].copy_from_slice(&c);
        }
    }
}

pub fn run(args: Args) -> Result<()> {
    let mut rng = ChaCha8Rng::seed_from_u64(args.seed);
    let progress = indicatif::ProgressBar::new(args.sessions as u64);
    progress.set_style(
        indicatif::ProgressStyle::with_template("{msg} [{bar:30}] {pos}/{len} sessions, {elapsed}")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    progress.set_message("bench align");
    let mut results = Vec::new();
    let mut read_seconds = 0.0f64;
    let mut kinect_reads = 0usize;
    let mut kinect_total = 0usize;
    let mut kinect_decoded = 0usize;
    for s in 0..args.sessions {
        let offset_ns = rng.random_range(-5e9..5e9) as i64;
        let drift_ppm = rng.random_range(-500.0..500.0);
        let start = 1_750_000_000_000_000_000 + rng.random_range(0..3600i64) * 1_000_000_000;
        let clocks = ClockConfig::default()
            .session_start_ltc_ns(start)
            .kinect_offset_ns(offset_ns)
            .kinect_drift_ppm(drift_ppm);
        let world = World::new(
            WorldConfig::new(args.object.clone())
                // The object rests after its poke sequence: the clocks run on.
                .lead_out_s(args.seconds)
                .seed(args.seed * 1000 + s as u64)
                .clocks(clocks),
        )
        .with_context(|| format!("session {s}"))?;
        // The display's latency and refresh phase differ from lab to lab: draw them too.
        let screen_timing = SyncScreenTiming::builder()
            .latency_ns(rng.random_range(10_000_000..60_000_000))
            .refresh_phase_ns(rng.random_range(0..4_166_666))
            .build()?;
        let mut renderer = LabRenderer::for_world(
            &world,
            RenderConfig::builder()
                .screen_timing(screen_timing)
                .build()?,
        )?;
        let corners = world
            .layout()
            .screen
            .corners_world()
            .map(|p| [p.x, p.y, p.z]);
        let screen = ScreenCorners {
            corners_world_m: corners,
        };
        let cams = [
            CameraId::Kinect0,
            CameraId::Kinect1,
            CameraId::Mvs0,
            CameraId::Mvs1,
        ];
        let mut kinect_obs = Vec::new();
        let mut mvs_obs = Vec::new();
        let mut truth = Vec::new(); // (device_ts, true mid LTC)
        for (ci, &cam) in cams.iter().enumerate() {
            let camera = renderer.camera(cam).context("camera in the rig")?.clone();
            let model = camera_model(&camera);
            let mut reader = CameraReader::new(cam.as_str(), &model, &screen)?;
            let bbox = {
                let px: Vec<[f64; 2]> = corners
                    .iter()
                    .filter_map(|c| model.project_world(*c))
                    .collect();
                let lo_x = px.iter().map(|p| p[0]).fold(f64::MAX, f64::min).max(0.0) as usize;
                let hi_x = px.iter().map(|p| p[0]).fold(0.0, f64::max) as usize;
                let lo_y = px.iter().map(|p| p[1]).fold(f64::MAX, f64::min).max(0.0) as usize;
                let hi_y = px.iter().map(|p| p[1]).fold(0.0, f64::max) as usize;
                [
                    lo_x,
                    lo_y,
                    hi_x.min(model.width as usize),
                    hi_y.min(model.height as usize),
                ]
            };
            let n = (world.frame_count(cam) as f64).min(args.seconds * 30.0) as u64;
            for idx in 0..n {
                let (timing, state) = world.state_for_frame(cam, StreamKind::Color, idx)?;
                let frame = renderer.render_stream(
                    cam,
                    StreamKind::Color,
                    &state,
                    timing.exposure_start_ltc_ns,
                    timing.exposure_end_ltc_ns,
                )?;
                let color = frame.color.context("colour frame")?;
                let (w, h) = (
                    color.intrinsics.width as usize,
                    color.intrinsics.height as usize,
                );
                let mut rgb = color.rgb8.to_vec();
                if rng.random_bool(args.occluded_share) {
                    corrupt(&mut rgb, w, bbox, &mut rng);
                }
                let mut jpeg = Vec::with_capacity(rgb.len() / 8);
                flexrec_recorder::sim::camera::encode_onboard_jpeg(
                    &rgb, w as u32, h as u32, &mut jpeg,
                )?;
                let t = std::time::Instant::now();
                let reading = reader.read_jpeg(&jpeg).map_err(anyhow::Error::msg)?;
                let is_kinect = cam.is_kinect();
                if is_kinect {
                    read_seconds += t.elapsed().as_secs_f64();
                    kinect_reads += 1;
                    kinect_total += 1;
                    truth.push((timing.device_timestamp_ns, timing.mid_exposure_ltc_ns));
                }
                if let ScreenReading::Read(mut d) = reading {
                    if is_kinect {
                        kinect_decoded += 1;
                    }
                    if rng.random_bool(args.misread_share) {
                        let shift = [1, -1, 30, -30, 300][rng.random_range(0..5)];
                        d.frame_index += shift;
                    }
                    let o = Observation {
                        camera: ci,
                        stamp_ns: timing.device_timestamp_ns,
                        decoded: d,
                    };
                    if is_kinect {
                        kinect_obs.push(o)
                    } else {
                        mvs_obs.push(o)
                    }
                }
            }
        }
        // As the aligner does: t0 is the first capture-system frame seen.
        let t0 = mvs_obs
            .iter()
            .map(|o| o.stamp_ns)
            .min()
            .unwrap_or(world.session_start_ltc_ns());
        let blended = kinect_obs
            .iter()
            .filter(|o| o.decoded.subframe.is_some_and(|sf| sf.count >= 2))
            .count();
        type Evaluation = (Vec<f64>, f64, bool, bool, (f64, f64), String);
        let evaluate = |opts: FitOptions| -> Result<Evaluation> {
            let delay = fit::display_delay(&mvs_obs, t0, &opts)?;
            let f = fit::fit_clock(&kinect_obs, delay, t0, &opts)?;
            tracing::debug!(
                "display delay {:.3} ms ({}), exposures {:.3} / {:.3} ms, offset {:.6} s, drift {:.2} ppm",
                f.display_delay.delay_ns * 1e-6,
                f.display_delay.method,
                f.exposure_ns * 1e-6,
                f.display_delay.exposure_ns * 1e-6,
                f.offset_ns * 1e-9,
                f.drift_ppm
            );
            let errors = truth
                .iter()
                .map(|&(dev, ltc)| (f.ltc_time_ns(dev) - ltc).abs() as f64)
                .collect();
            // The truth's offset refers to the session start; the fit's to t0 (first mvs frame).
            let true_offset_at_t0 =
                offset_ns as f64 + drift_ppm * 1e-6 * (t0 - world.session_start_ltc_ns()) as f64;
            let off_cov = (f.offset_ns - true_offset_at_t0).abs() <= 1.96 * f.offset_sigma_ns;
            let dr_cov = (f.drift_ppm - drift_ppm).abs() <= 1.96 * f.drift_sigma_ppm;
            Ok((
                errors,
                (f.drift_ppm - drift_ppm).abs(),
                off_cov,
                dr_cov,
                (1.96 * f.offset_sigma_ns, 1.96 * f.drift_sigma_ppm),
                f.method,
            ))
        };
        let (errors, de, oc, dc, half_widths, method) = evaluate(FitOptions::default())
            .with_context(|| format!("session {s}: sub-frame fit"))?;
        let (berrors, bde, _, _, _, _) = evaluate(FitOptions::default().use_blends(false))
            .with_context(|| format!("session {s}: frame-level fit"))?;
        let line = format!(
            "session {s}: offset {:+.3} s drift {:+.1} ppm -> {method} ({blended} with a marker change of {} decoded Kinect frames, {} capture-system), median |error| {:.3} ms (frame-level {:.3}), drift error {:.2} ppm",
            offset_ns as f64 * 1e-9,
            drift_ppm,
            kinect_obs.len(),
            mvs_obs.len(),
            quantile(&errors, 0.5) * 1e-6,
            quantile(&berrors, 0.5) * 1e-6,
            de
        );
        progress.suspend(|| println!("{line}"));
        results.push(SessionResult {
            errors_ns: errors,
            baseline_errors_ns: berrors,
            drift_error_ppm: de,
            baseline_drift_error_ppm: bde,
            offset_covered: oc,
            drift_covered: dc,
            half_widths,
            method,
            blended,
        });
        progress.inc(1);
    }
    progress.finish_and_clear();
    print_summary(&args, &results, "all sessions");
    let sub: Vec<&SessionResult> = results.iter().filter(|r| r.method == "sub-frame").collect();
    if !sub.is_empty() && sub.len() < results.len() {
        let owned: Vec<SessionResult> = sub
            .iter()
            .map(|r| SessionResult {
                errors_ns: r.errors_ns.clone(),
                baseline_errors_ns: r.baseline_errors_ns.clone(),
                drift_error_ppm: r.drift_error_ppm,
                baseline_drift_error_ppm: r.baseline_drift_error_ppm,
                offset_covered: r.offset_covered,
                drift_covered: r.drift_covered,
                half_widths: r.half_widths,
                method: r.method.clone(),
                blended: r.blended,
            })
            .collect();
        print_summary(
            &args,
            &owned,
            "sessions with blended Kinect frames (sub-frame fit)",
        );
    }
    let fps = kinect_reads as f64 / read_seconds.max(1e-12);
    println!(
        "screen reading (JPEG luma decode + read, one core): {fps:.0} Kinect frames/s, target 1000 -> ratio {:.2}",
        fps / 1000.0
    );
    println!(
        "Kinect frames decoded: {kinect_decoded} of {kinect_total} ({:.1}%)",
        100.0 * kinect_decoded as f64 / kinect_total.max(1) as f64
    );
    Ok(())
}

fn quantile(v: &[f64], q: f64) -> f64 {
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    if s.is_empty() {
        return f64::NAN;
    }
    s[((s.len() - 1) as f64 * q).round() as usize]
}

fn print_summary(args: &Args, results: &[SessionResult], title: &str) {
    let all: Vec<f64> = results
        .iter()
        .flat_map(|r| r.errors_ns.iter().copied())
        .collect();
    let base: Vec<f64> = results
        .iter()
        .flat_map(|r| r.baseline_errors_ns.iter().copied())
        .collect();
    let drift: Vec<f64> = results.iter().map(|r| r.drift_error_ppm).collect();
    let bdrift: Vec<f64> = results.iter().map(|r| r.baseline_drift_error_ppm).collect();
    let n = results.len().max(1) as f64;
    let oc = results.iter().filter(|r| r.offset_covered).count() as f64 / n;
    let dc = results.iter().filter(|r| r.drift_covered).count() as f64 / n;
    println!(
        "\n{title}: {} sessions x {:.1} s, {:.0}% occluded/unreadable, {:.0}% misreads, {} Kinect frames",
        results.len(),
        args.seconds,
        args.occluded_share * 100.0,
        args.misread_share * 100.0,
        all.len()
    );
    println!(
        "{:<34} {:>14} {:>14} {:>10}",
        "", "sub-frame", "frame-level", "target"
    );
    println!(
        "{:<34} {:>14.3} {:>14.3} {:>10}",
        "median |time error|, ms",
        quantile(&all, 0.5) * 1e-6,
        quantile(&base, 0.5) * 1e-6,
        "<= 0.5"
    );
    println!(
        "{:<34} {:>14.3} {:>14.3} {:>10}",
        "p99 |time error|, ms",
        quantile(&all, 0.99) * 1e-6,
        quantile(&base, 0.99) * 1e-6,
        "<= 2"
    );
    println!(
        "{:<34} {:>14.3} {:>14.3} {:>10}",
        "median |drift error|, ppm",
        quantile(&drift, 0.5),
        quantile(&bdrift, 0.5),
        "<= 0.5"
    );
    println!(
        "{:<34} {:>14.3} {:>14.3} {:>10}",
        "max |drift error|, ppm",
        quantile(&drift, 1.0),
        quantile(&bdrift, 1.0),
        ""
    );
    println!(
        "{:<34} {:>13.0}% {:>14} {:>10}",
        "95% interval covers offset",
        oc * 100.0,
        "",
        ">= 95%"
    );
    let hw_off: Vec<f64> = results.iter().map(|r| r.half_widths.0).collect();
    let hw_drift: Vec<f64> = results.iter().map(|r| r.half_widths.1).collect();
    println!(
        "{:<34} {:>14} {:>14} {:>10}",
        "median 95% half-width",
        format!(
            "{:.3} ms, {:.2} ppm",
            quantile(&hw_off, 0.5) * 1e-6,
            quantile(&hw_drift, 0.5)
        ),
        "",
        ""
    );
    println!(
        "{:<34} {:>13.0}% {:>14} {:>10}",
        "95% interval covers drift",
        dc * 100.0,
        "",
        ">= 95%"
    );
}
