//! `flexrec bench align`: accuracy of the offline Kinect alignment against the simulator's ground
//! truth over many random sessions, next to the frame-level baseline, and the screen reader's
//! speed. Every session draws its own lab: the Kinect clock, and a free-running sync display
//! (its clock within +-100 ppm, phase, latency, the latency the screen program predicts; the
//! refresh rates {60, 120, 144, 240} Hz dealt equally often in random order, so that each has
//! its share of sessions); the figures are given over all sessions and per refresh rate.
//!
//! Each session runs in every phase case asked for ([`PhaseCase`]): the display's refresh phase
//! drawn at random, and the worst phase, chosen against the session's own cameras so that the
//! exposures of the screen's marker row by both the Kinects and the capture system lie as far
//! inside one displayed value as the phases allow (at 60 Hz: no exposure spans a change of the
//! marker row; a 30 Hz camera keeps that phase against a 60 Hz display for minutes).

use crate::{RecorderError, Result};
use flexrec_base::bench::{Figure, Report, Target, quantile};
use flexrec_sim::camera::Camera;
use flexrec_sim::clock::{ClockConfig, StreamKind};
use flexrec_sim::render::{LabRenderer, RenderConfig};
use flexrec_sim::screen::SyncScreenTiming;
use flexrec_sim::{CameraId, World, WorldConfig};
use flexrec_sync::align::fit::{self, FitOptions, Observation};
use flexrec_sync::align::{CameraModel, CameraReader, ScreenCorners, ScreenReading};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Options of [`align_bench`].
#[derive(Debug, Clone)]
pub struct AlignBenchOptions {
    sessions: usize,
    seconds: f64,
    occluded_share: f64,
    misread_share: f64,
    seed: u64,
    object: String,
    refresh_rates_hz: Vec<u32>,
    phases: Vec<PhaseCase>,
}

/// How a session's display refresh phase is drawn.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PhaseCase {
    /// Uniformly over the refresh period.
    Random,
    /// The phase that keeps the cameras' exposures of the marker row farthest from its changes.
    Worst,
}

impl PhaseCase {
    /// The case's name in the report.
    pub fn as_str(self) -> &'static str {
        match self {
            PhaseCase::Random => "random phase",
            PhaseCase::Worst => "worst phase",
        }
    }
}

impl Default for AlignBenchOptions {
    fn default() -> Self {
        Self {
            phases: vec![PhaseCase::Random, PhaseCase::Worst],
            refresh_rates_hz: REFRESH_RATES_HZ.to_vec(),
            sessions: 16,
            seconds: 24.0,
            occluded_share: 0.3,
            misread_share: 0.02,
            seed: 7,
            object: "sponge".into(),
        }
    }
}

impl AlignBenchOptions {
    /// The defaults below.
    pub fn new() -> Self {
        Self::default()
    }
    /// Refresh rates the sessions' displays are drawn from, Hz. Default: 60, 120, 144 and 240.
    pub fn refresh_rates_hz(mut self, rates: Vec<u32>) -> Self {
        if !rates.is_empty() {
            self.refresh_rates_hz = rates;
        }
        self
    }
    /// Phase cases every session runs in. Default: random and worst.
    pub fn phases(mut self, phases: Vec<PhaseCase>) -> Self {
        if !phases.is_empty() {
            self.phases = phases;
        }
        self
    }
    /// Number of random sessions (each draws its display's rate). Default: 16.
    pub fn sessions(mut self, n: usize) -> Self {
        self.sessions = n.max(1);
        self
    }
    /// Seconds of each session rendered (a poke sequence lasts 5-6 s; the drift needs a span:
    /// against a free-running display, whose clock only the capture-system frames measure, the
    /// drift's error falls as 1/span). Default: 24.
    pub fn seconds(mut self, s: f64) -> Self {
        self.seconds = s;
        self
    }
    /// Share of frames whose screen is occluded or unreadable. Default: 0.3.
    pub fn occluded_share(mut self, p: f64) -> Self {
        self.occluded_share = p.clamp(0.0, 1.0);
        self
    }
    /// Share of decoded frames given a wrong value (misreads). Default: 0.02.
    pub fn misread_share(mut self, p: f64) -> Self {
        self.misread_share = p.clamp(0.0, 1.0);
        self
    }
    /// Seed of the random sessions. Default: 7.
    pub fn seed(mut self, seed: u64) -> Self {
        self.seed = seed;
        self
    }
    /// Object of the sessions. Default: sponge.
    pub fn object(mut self, object: impl Into<String>) -> Self {
        self.object = object.into();
        self
    }
}

fn bench_err(session: usize, what: &str, e: impl std::fmt::Display) -> RecorderError {
    RecorderError::Device {
        device: format!("bench align session {session}"),
        reason: format!("{what}: {e}"),
    }
}

/// The `q` quantile, NaN when there is nothing to take it of.
fn q(v: &[f64], p: f64) -> f64 {
    quantile(v, p).unwrap_or(f64::NAN)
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

#[derive(Clone)]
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
    decoded: usize,
    refresh_hz: u32,
    case: PhaseCase,
}

/// Refresh rates the sessions' displays are drawn from, Hz.
pub const REFRESH_RATES_HZ: [u32; 4] = [60, 120, 144, 240];
/// Refresh rates whose random-phase figures carry the accuracy targets of [`Targets::RandomPhase`].
const TARGET_RATES_HZ: [u32; 2] = [144, 240];

/// The accuracy targets a section of figures carries.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Targets {
    /// Random phase at 144 and 240 Hz: median 0.5 ms, p99 2 ms, median drift error 0.5 ppm,
    /// 95% intervals covering the truth in 95% of the sessions.
    RandomPhase,
    /// The worst phase at every rate: median 0.5 ms, p99 2 ms, every session's drift within
    /// 5 ppm.
    WorstPhase,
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

/// The worst refresh phase for the session in `world` on a display timed like `display` (its
/// phase aside), LTC ns: the glass instant of a change of the marker row that lies as far from
/// every camera's exposure of that row at mid-session as the cameras' phases allow (the largest
/// smallest margin between an exposure's end and the change next to it). Over a 12 s session a
/// Kinect drifting 500 ppm moves 3 ms from there and a display 100 ppm off 0.6 ms, so at 60 Hz,
/// where an 8 ms exposure leaves 8.7 ms of a 16.7 ms value free, most of the session's frames
/// keep the margin's sign.
fn worst_phase_ns(
    world: &World,
    display: &SyncScreenTiming,
    seconds: f64,
) -> std::result::Result<i64, flexrec_sim::SimError> {
    let period_ns = 1e9 / (display.refresh_hz() * (1.0 + display.clock_ppm() * 1e-6));
    let start = world.session_start_ltc_ns();
    // (centre of the exposure of the marker row, ns since the session start; exposure, ns).
    let mut exposures = Vec::new();
    for cam in [
        CameraId::Kinect0,
        CameraId::Kinect1,
        CameraId::Mvs0,
        CameraId::Mvs1,
    ] {
        let n = (world.frame_count(cam) as f64).min(seconds * 30.0) as u64;
        let t = world.clocks().frame_timing(cam, StreamKind::Color, n / 2)?;
        let centre =
            0.5 * ((t.exposure_start_ltc_ns - start) + (t.exposure_end_ltc_ns - start)) as f64;
        exposures.push((
            centre,
            (t.exposure_end_ltc_ns - t.exposure_start_ltc_ns) as f64,
        ));
    }
    let circular = |a: f64, b: f64| {
        let d = (a - b).rem_euclid(period_ns);
        d.min(period_ns - d)
    };
    let steps = 2000;
    let (mut best, mut best_margin) = (0.0, f64::MIN);
    for i in 0..steps {
        let b = period_ns * i as f64 / steps as f64;
        let margin = exposures
            .iter()
            .map(|&(c, e)| circular(b, c) - 0.5 * e)
            .fold(f64::MAX, f64::min);
        if margin > best_margin {
            (best, best_margin) = (b, margin);
        }
    }
    // The change at `best` nearest the first Kinect's mid-session exposure.
    let c = exposures[0].0;
    let change = c + (best - c).rem_euclid(period_ns);
    tracing::debug!(
        "worst phase: the marker row changes {:.3} ms into the {:.3} ms period, {:.3} ms clear of every exposure",
        best * 1e-6,
        period_ns * 1e-6,
        best_margin * 1e-6
    );
    Ok(start + change.round() as i64)
}

/// Runs `flexrec bench align`; `progress` gets (sessions done, sessions, that session's line).
pub fn align_bench(
    opts: &AlignBenchOptions,
    progress: &mut dyn FnMut(usize, usize, &str),
) -> Result<Report> {
    let mut session_lines = Vec::new();
    let mut rng = ChaCha8Rng::seed_from_u64(opts.seed);
    let mut results = Vec::new();
    let mut read_seconds = 0.0f64;
    let mut kinect_reads = 0usize;
    let mut kinect_total = 0usize;
    let mut kinect_decoded = 0usize;
    // Every rate equally often (as near as the count allows), in random order.
    let mut session_rates: Vec<u32> = (0..opts.sessions)
        .map(|i| opts.refresh_rates_hz[i % opts.refresh_rates_hz.len()])
        .collect();
    {
        use rand::seq::SliceRandom;
        session_rates.shuffle(&mut ChaCha8Rng::seed_from_u64(opts.seed ^ 0x5c4e));
    }
    for (s, &refresh_hz) in session_rates.iter().enumerate() {
        let offset_ns = rng.random_range(-5e9..5e9) as i64;
        let drift_ppm = rng.random_range(-500.0..500.0);
        let start = 1_750_000_000_000_000_000 + rng.random_range(0..3600i64) * 1_000_000_000;
        let clocks = ClockConfig::default()
            .session_start_ltc_ns(start)
            .kinect_offset_ns(offset_ns)
            .kinect_drift_ppm(drift_ppm);
        let world = World::new(
            WorldConfig::new(opts.object.clone())
                // The object rests after its poke sequence: the clocks run on.
                .lead_out_s(opts.seconds)
                .seed(opts.seed * 1000 + s as u64)
                .clocks(clocks),
        )
        .map_err(|e| bench_err(s, "world", e))?;
        // The display differs from lab to lab: its refresh rate, clock, phase and latency, and
        // whether the screen program predicts (part of) that latency.
        let latency_ns = rng.random_range(10_000_000..60_000_000);
        let predicted_ns = if rng.random_bool(0.5) {
            rng.random_range(0..latency_ns)
        } else {
            0
        };
        let display_ppm = rng.random_range(-100.0..100.0);
        let random_phase_ns = rng.random_range(0..1_000_000_000 / i64::from(refresh_hz));
        for &case in &opts.phases {
            let timing = |phase_ns: i64| {
                SyncScreenTiming::builder()
                    .refresh_hz(refresh_hz)
                    .clock_ppm(display_ppm)
                    .latency_ns(latency_ns)
                    .predicted_latency_ns(predicted_ns)
                    .jitter_ns(20_000.0)
                    .refresh_phase_ns(phase_ns)
                    .build()
            };
            let screen_timing = match case {
                PhaseCase::Random => timing(random_phase_ns)?,
                PhaseCase::Worst => {
                    let probe = timing(0)?;
                    timing(
                        worst_phase_ns(&world, &probe, opts.seconds)
                            .map_err(|e| bench_err(s, "worst phase", e))?,
                    )?
                }
            };
            let marker_rate = screen_timing.marker_rate_hz();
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
                let camera = renderer
                    .camera(cam)
                    .ok_or_else(|| bench_err(s, "rig", format!("no camera {cam}")))?
                    .clone();
                let model = camera_model(&camera);
                let mut reader = CameraReader::new(cam.as_str(), &model, &screen)
                    .map_err(|e| bench_err(s, "screen reader", e))?;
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
                let n = (world.frame_count(cam) as f64).min(opts.seconds * 30.0) as u64;
                for idx in 0..n {
                    let (timing, state) = world.state_for_frame(cam, StreamKind::Color, idx)?;
                    let frame = renderer.render_stream(
                        cam,
                        StreamKind::Color,
                        &state,
                        timing.exposure_start_ltc_ns,
                        timing.exposure_end_ltc_ns,
                    )?;
                    let color = frame.color.ok_or_else(|| {
                        bench_err(s, "render", format!("{cam} rendered no colour"))
                    })?;
                    let (w, h) = (
                        color.intrinsics.width as usize,
                        color.intrinsics.height as usize,
                    );
                    let mut rgb = color.rgb8.to_vec();
                    if rng.random_bool(opts.occluded_share) {
                        corrupt(&mut rgb, w, bbox, &mut rng);
                    }
                    let mut jpeg = Vec::with_capacity(rgb.len() / 8);
                    flexrec_sim::camera::encode_onboard_jpeg(&rgb, w as u32, h as u32, &mut jpeg)
                        .map_err(|e| bench_err(s, "jpeg", e))?;
                    let t = std::time::Instant::now();
                    let reading = reader
                        .read_jpeg(&jpeg)
                        .map_err(|e| bench_err(s, "screen reader", e))?;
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
                        if rng.random_bool(opts.misread_share) {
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
            let evaluate = |fit_opts: FitOptions| -> std::result::Result<Evaluation, flexrec_sync::align::AlignError> {
                let delay = fit::display_delay(&mvs_obs, t0, &fit_opts)?;
                let f = fit::fit_clock(&kinect_obs, delay, t0, &fit_opts)?;
                tracing::debug!(
                    "display delay {:.3} ms ({}, display clock {:?} ppm fitted), exposures {:.3} / {:.3} ms, offset {:.6} s, drift {:.2} ppm",
                    f.display_delay.delay_ns * 1e-6,
                    f.display_delay.method,
                    f.display_delay.timeline.as_ref().map(|t| t.refresh_ppm),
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
            let fit_options = FitOptions::default()
                .marker_rate_hz(marker_rate)
                .display_clock_tolerance_ppm(screen_timing.params().display_clock_tolerance_ppm);
            let (errors, de, oc, dc, half_widths, method) =
                evaluate(fit_options).map_err(|e| bench_err(s, "sub-frame fit", e))?;
            let (berrors, bde, _, _, _, _) = evaluate(fit_options.use_blends(false))
                .map_err(|e| bench_err(s, "frame-level fit", e))?;
            let line = format!(
                "session {s} ({}): offset {:+.3} s drift {:+.1} ppm, display {refresh_hz} Hz {:+.1} ppm latency {:.1} ms (predicted {:.1}) -> {method} ({blended} with a marker change of {} decoded Kinect frames, {} capture-system), median |error| {:.3} ms (frame-level {:.3}), drift error {:.2} ppm",
                case.as_str(),
                offset_ns as f64 * 1e-9,
                drift_ppm,
                screen_timing.clock_ppm(),
                latency_ns as f64 * 1e-6,
                predicted_ns as f64 * 1e-6,
                kinect_obs.len(),
                mvs_obs.len(),
                q(&errors, 0.5) * 1e-6,
                q(&berrors, 0.5) * 1e-6,
                de
            );
            progress(results.len() + 1, opts.sessions * opts.phases.len(), &line);
            session_lines.push(line);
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
                decoded: kinect_obs.len(),
                refresh_hz,
                case,
            });
        }
    }
    let mut report = Report::new("bench align");
    let sec = report.section("sessions");
    for l in session_lines {
        sec.text(l);
    }
    summary(&mut report, opts, &results, "all sessions", None);
    let mut rates = opts.refresh_rates_hz.clone();
    rates.sort_unstable();
    rates.dedup();
    for &case in &opts.phases {
        for &hz in &rates {
            let at: Vec<SessionResult> = results
                .iter()
                .filter(|r| r.refresh_hz == hz && r.case == case)
                .cloned()
                .collect();
            if !at.is_empty() {
                let targets = match case {
                    PhaseCase::Random => TARGET_RATES_HZ
                        .contains(&hz)
                        .then_some(Targets::RandomPhase),
                    PhaseCase::Worst => Some(Targets::WorstPhase),
                };
                summary(
                    &mut report,
                    opts,
                    &at,
                    &format!("display at {hz} Hz, {}", case.as_str()),
                    targets,
                );
            }
        }
    }
    let reads_per_s = (read_seconds > 0.0).then(|| kinect_reads as f64 / read_seconds);
    report
        .section("screen reader")
        .figure(
            Figure::maybe(
                "JPEG luma decode + read, one core",
                reads_per_s,
                "Kinect frames/s",
                "no Kinect frame read",
            )
            .target(Target::AtLeast(1000.0)),
        )
        .figure(
            Figure::new(
                "Kinect frames decoded",
                100.0 * kinect_decoded as f64 / kinect_total.max(1) as f64,
                "%",
            )
            .note(format!("{kinect_decoded} of {kinect_total}")),
        );
    Ok(report)
}

/// One section of figures over `results`; `targets`: whether the accuracy targets apply.
fn summary(
    report: &mut Report,
    opts: &AlignBenchOptions,
    results: &[SessionResult],
    title: &str,
    targets: Option<Targets>,
) {
    let target = |f: Figure, t: Target| if targets.is_some() { f.target(t) } else { f };
    let random_target = |f: Figure, t: Target| {
        if targets == Some(Targets::RandomPhase) {
            f.target(t)
        } else {
            f
        }
    };
    let worst_target = |f: Figure, t: Target| {
        if targets == Some(Targets::WorstPhase) {
            f.target(t)
        } else {
            f
        }
    };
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
    let hw_off: Vec<f64> = results.iter().map(|r| r.half_widths.0).collect();
    let hw_drift: Vec<f64> = results.iter().map(|r| r.half_widths.1).collect();
    let ms = |v: &[f64], p: f64| quantile(v, p).map(|x| x * 1e-6);
    let sec = report.section(format!(
        "{title}: {} sessions x {:.1} s, {:.0}% occluded/unreadable, {:.0}% misreads, {} Kinect frames",
        results.len(),
        opts.seconds,
        opts.occluded_share * 100.0,
        opts.misread_share * 100.0,
        all.len()
    ));
    sec.figure(target(
        Figure::maybe(
            "median |time error|, sub-frame",
            ms(&all, 0.5),
            "ms",
            "no frames",
        ),
        Target::AtMost(0.5),
    ))
    .figure(Figure::maybe(
        "median |time error|, frame-level baseline",
        ms(&base, 0.5),
        "ms",
        "no frames",
    ))
    .figure(target(
        Figure::maybe(
            "p99 |time error|, sub-frame",
            ms(&all, 0.99),
            "ms",
            "no frames",
        ),
        Target::AtMost(2.0),
    ))
    .figure(Figure::maybe(
        "p99 |time error|, frame-level baseline",
        ms(&base, 0.99),
        "ms",
        "no frames",
    ))
    .figure(random_target(
        Figure::maybe(
            "median |drift error|, sub-frame",
            quantile(&drift, 0.5),
            "ppm",
            "no sessions",
        ),
        Target::AtMost(0.5),
    ))
    .figure(Figure::maybe(
        "median |drift error|, frame-level baseline",
        quantile(&bdrift, 0.5),
        "ppm",
        "no sessions",
    ))
    .figure(worst_target(
        Figure::maybe(
            "max |drift error|, sub-frame",
            quantile(&drift, 1.0),
            "ppm",
            "no sessions",
        ),
        Target::AtMost(5.0),
    ))
    .figure(random_target(
        Figure::new("95% interval covers offset", oc * 100.0, "%"),
        Target::AtLeast(95.0),
    ))
    .figure(random_target(
        Figure::new("95% interval covers drift", dc * 100.0, "%"),
        Target::AtLeast(95.0),
    ))
    .figure(
        Figure::new(
            "decoded Kinect frames placed sub-frame (exposure spans a marker change)",
            100.0 * results.iter().map(|r| r.blended).sum::<usize>() as f64
                / results.iter().map(|r| r.decoded).sum::<usize>().max(1) as f64,
            "%",
        )
        .note(format!(
            "{} of {}",
            results.iter().map(|r| r.blended).sum::<usize>(),
            results.iter().map(|r| r.decoded).sum::<usize>()
        )),
    )
    .text(format!(
        "median 95% half-width: {:.3} ms, {:.2} ppm",
        q(&hw_off, 0.5) * 1e-6,
        q(&hw_drift, 0.5)
    ))
    .text(format!(
        "fit methods: {}",
        ["sub-frame", "marker-interval", "frame-interval"]
            .iter()
            .map(|m| format!("{m} {}", results.iter().filter(|r| r.method == *m).count()))
            .collect::<Vec<_>>()
            .join(", ")
    ));
}
