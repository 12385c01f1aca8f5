//! `flexrec bench sim`: every simulated camera's frames made as its device makes them (render,
//! JPEG encode, CDR serialisation), where the time goes, against the rate the camera streams at.

use std::time::Instant;

use crate::render::{Capture, LabRenderer, PhaseTimes, RenderConfig, RenderPhase};
use crate::{CameraId, Result, World, WorldConfig};
use flexrec_base::bench::{Figure, Report, Target};
use flexrec_schemas::sensor_msgs::{CompressedImage, Image};
use flexrec_schemas::std_msgs::Header;
use flexrec_schemas::topics::{self, ColorTopic};

/// Where one camera's time goes, per frame.
#[derive(Debug, Clone, PartialEq)]
pub struct CameraCost {
    /// Which camera.
    pub camera: CameraId,
    /// Frames made.
    pub frames: usize,
    /// The rate the camera streams at, Hz.
    pub rate_hz: f64,
    /// Wall time per frame of each render phase (indexed like [`RenderPhase::ALL`]), ms.
    pub phase_ms: [f64; 10],
    /// Wall time per frame of serialising the images into their CDR messages (the copies into
    /// the bus sample), ms.
    pub cdr_ms: f64,
    /// Wall time per frame, all of it, ms.
    pub wall_ms: f64,
    /// Thread CPU time per frame, ms, where the OS reports it.
    pub cpu_ms: Option<f64>,
    /// Where the camera delivers JPEG: the share of its MCUs copied from the coded background
    /// ([`LabRenderer::capture_jpeg`]) rather than coded, and the bytes of coded MCUs kept.
    pub jpeg_reuse: Option<(f64, usize)>,
}

impl CameraCost {
    /// The CPU (or, unknown, wall) time of one frame, ms.
    pub fn frame_ms(&self) -> f64 {
        self.cpu_ms.unwrap_or(self.wall_ms)
    }
    /// Cores this camera keeps busy streaming in real time (`frame_ms * rate`).
    pub fn cores(&self) -> f64 {
        self.frame_ms() * 1e-3 * self.rate_hz
    }
    /// Scales a wall-time share to CPU time: phases are timed on the wall clock, and the thread's
    /// CPU time is spread over them in proportion (time lost to other processes is not counted).
    fn cpu_scale(&self) -> f64 {
        match self.cpu_ms {
            Some(c) if self.wall_ms > 0.0 => c / self.wall_ms,
            _ => 1.0,
        }
    }
}

/// Result of [`capture_bench`].
#[derive(Debug, Clone, PartialEq)]
pub struct CaptureBench {
    /// Per camera, in rig order.
    pub cameras: Vec<CameraCost>,
}

impl CaptureBench {
    /// Cores the whole rig keeps busy streaming in real time.
    pub fn cores(&self) -> f64 {
        self.cameras.iter().map(CameraCost::cores).sum()
    }
    /// Cores the whole rig keeps busy by wall time.
    pub fn wall_cores(&self) -> f64 {
        self.cameras
            .iter()
            .map(|c| c.wall_ms * 1e-3 * c.rate_hz)
            .sum()
    }
}

/// Reused output buffers of the message serialisation, like the bus's loaned samples.
#[derive(Debug, Default)]
struct Outputs {
    sample: Vec<u8>,
}

impl Outputs {
    /// Serialises `msg` as the device's publisher does: measure, loan (zeroed), encode.
    fn publish<M: flexrec_schemas::RosMessage>(&mut self, msg: &M) -> Result<usize> {
        let len = flexrec_schemas::cdr::encoded_len(msg).map_err(schema_error)?;
        self.sample.clear();
        self.sample.resize(len, 0);
        let _ = flexrec_schemas::cdr::encode_into(msg, std::io::Cursor::new(&mut self.sample[..]));
        Ok(len)
    }
}

fn schema_error(e: flexrec_schemas::Error) -> crate::SimError {
    crate::SimError::InvalidConfig {
        field: "bench message",
        value: String::new(),
        message: e.to_string(),
    }
}

/// Whether `id`'s device delivers its colour as JPEG (made by [`LabRenderer::capture_jpeg`]).
fn delivers_jpeg(id: CameraId) -> bool {
    matches!(topics::camera(id).color, ColorTopic::Jpeg(_))
}

/// Captures frame `index` of `id` as its device does (the colour coded on board where the camera
/// delivers JPEG, into `jpeg`).
fn capture<'r>(
    renderer: &'r mut LabRenderer,
    world: &World,
    id: CameraId,
    index: u64,
    jpeg: &mut Vec<u8>,
) -> Result<Capture<'r>> {
    jpeg.clear();
    Ok(if delivers_jpeg(id) {
        renderer.capture_jpeg(world, id, index, jpeg)?
    } else {
        renderer.capture(world, id, index)?
    })
}

/// Serialises a captured frame (and its JPEG, where the camera delivers one) as the camera's
/// device publishes it; returns the CDR time, ns.
fn publish_capture(capture: &Capture<'_>, jpeg: &mut Vec<u8>, out: &mut Outputs) -> Result<u64> {
    let id = capture.frame.camera;
    let mut cdr_ns = 0u64;
    let header = Header::new(capture.color_timing.mid_exposure_ltc_ns, id.color_frame());
    if let Some(color) = &capture.frame.color {
        let (w, h) = (color.intrinsics.width, color.intrinsics.height);
        match topics::camera(id).color {
            ColorTopic::Raw(_) => {
                let t = Instant::now();
                out.publish(&Image {
                    header: header.clone(),
                    height: h,
                    width: w,
                    encoding: "rgb8".into(),
                    is_bigendian: 0,
                    step: w * 3,
                    data: color.rgb8.to_vec(),
                })?;
                cdr_ns += t.elapsed().as_nanos() as u64;
            }
            ColorTopic::Jpeg(_) => {
                let t = Instant::now();
                out.publish(&CompressedImage {
                    header: header.clone(),
                    format: "jpeg".into(),
                    data: std::mem::take(jpeg),
                })?;
                cdr_ns += t.elapsed().as_nanos() as u64;
            }
        }
    }
    if let Some(depth) = &capture.frame.depth {
        let t = Instant::now();
        let (w, h) = (depth.intrinsics.width, depth.intrinsics.height);
        let data = depth.le_bytes();
        out.publish(&Image {
            header: Header::new(capture.color_timing.mid_exposure_ltc_ns, id.depth_frame()),
            height: h,
            width: w,
            encoding: "16UC1".into(),
            is_bigendian: 0,
            step: w * 2,
            data,
        })?;
        cdr_ns += t.elapsed().as_nanos() as u64;
    }
    Ok(cdr_ns)
}

/// Makes `frames` frames of every camera of `renderer` as their devices do (capture, encode,
/// serialise), frame indices spread evenly over `world`'s protocol (so the D405s move with the
/// robot), cameras interleaved; the first frame of each camera (which builds its cached
/// background) is made before timing starts.
pub fn capture_bench(
    renderer: &mut LabRenderer,
    world: &World,
    frames: usize,
) -> Result<CaptureBench> {
    let frames = frames.max(1);
    let ids: Vec<(CameraId, f64)> = renderer
        .cameras()
        .map(|c| (c.id, c.frame_rate_hz))
        .collect();
    let mut out = Outputs::default();
    let mut jpeg = Vec::new();
    for (id, _) in &ids {
        let c = capture(renderer, world, *id, 0, &mut jpeg)?;
        publish_capture(&c, &mut jpeg, &mut out)?;
    }
    for (id, _) in &ids {
        renderer.take_jpeg_counts(*id);
    }
    renderer.set_profiling(true);
    let start = world.protocol_start_ltc_ns() - world.session_start_ltc_ns();
    let span = world.protocol_duration_s() * 1e9;
    let mut phases = vec![PhaseTimes::default(); ids.len()];
    let mut extra = vec![(0u64, 0u64); ids.len()];
    let mut cpu = vec![Some(0u64); ids.len()];
    for k in 0..frames {
        let t_ns = start as f64 + span * k as f64 / frames as f64;
        for (j, &(id, rate)) in ids.iter().enumerate() {
            let count = world.frame_count(id);
            let index = ((t_ns * 1e-9 * rate) as u64).min(count.saturating_sub(1));
            let cpu0 = flexrec_base::cpu::thread_cpu_ns();
            let t0 = Instant::now();
            let captured = capture(renderer, world, id, index, &mut jpeg)?;
            let cdr = publish_capture(&captured, &mut jpeg, &mut out)?;
            let wall = t0.elapsed().as_nanos() as u64;
            cpu[j] = match (cpu[j], cpu0, flexrec_base::cpu::thread_cpu_ns()) {
                (Some(acc), Some(a), Some(b)) => Some(acc + b.saturating_sub(a)),
                _ => None,
            };
            phases[j].add(&renderer.take_profile());
            extra[j].0 += cdr;
            extra[j].1 += wall;
        }
    }
    renderer.set_profiling(false);
    let reuse: Vec<Option<(f64, usize)>> = ids
        .iter()
        .map(|(id, _)| {
            renderer.take_jpeg_counts(*id).map(|(c, kept)| {
                let all = (c.copied + c.coded).max(1) as f64;
                (c.copied as f64 / all, kept)
            })
        })
        .collect();
    let per_frame = |ns: u64| ns as f64 * 1e-6 / frames as f64;
    let cameras = ids
        .iter()
        .enumerate()
        .map(|(j, &(camera, rate_hz))| CameraCost {
            camera,
            frames,
            rate_hz,
            phase_ms: RenderPhase::ALL.map(|p| per_frame(phases[j].get(p))),
            cdr_ms: per_frame(extra[j].0),
            wall_ms: per_frame(extra[j].1),
            cpu_ms: cpu[j].map(per_frame),
            jpeg_reuse: reuse[j],
        })
        .collect();
    Ok(CaptureBench { cameras })
}

/// `flexrec bench sim`: `frames` frames per camera of a poke of `object` with the default rig,
/// made on the calling thread as the devices make them; where each camera's time goes and
/// whether the whole rig renders in real time on one core.
pub fn sim_bench(object: &str, frames: usize) -> Result<Report> {
    let world = World::new(WorldConfig::new(object.to_string()))?;
    let mut renderer = LabRenderer::for_world(&world, RenderConfig::default())?;
    let bench = capture_bench(&mut renderer, &world, frames)?;
    Ok(sim_report(&bench, object, frames))
}

/// The report of [`sim_bench`].
pub fn sim_report(bench: &CaptureBench, object: &str, frames: usize) -> Report {
    let mut report = Report::new("bench sim");
    let sec = report.section(format!(
        "{frames} frames per camera of a {object} poke, made as the devices make them, on one core"
    ));
    sec.text("CPU ms per frame by stage (phases timed on the wall clock, scaled to the thread's CPU time)");
    let mut head = format!("{:<9}", "camera");
    for p in RenderPhase::ALL {
        head += &format!(" {:>8}", p.name());
    }
    head += &format!(
        " {:>8} {:>8} {:>8} {:>8}",
        "cdr", "frame", "cores", "x real"
    );
    sec.text(head);
    for c in &bench.cameras {
        let s = c.cpu_scale();
        let mut line = format!("{:<9}", c.camera.as_str());
        for v in c.phase_ms {
            line += &format!(" {:>8.2}", v * s);
        }
        line += &format!(
            " {:>8.2} {:>8.2} {:>8.3} {:>8.2}",
            c.cdr_ms * s,
            c.frame_ms(),
            c.cores(),
            1.0 / c.cores().max(1e-12)
        );
        sec.text(line);
    }
    for c in &bench.cameras {
        if let Some((share, kept)) = c.jpeg_reuse {
            sec.text(format!(
                "{}: {:.1}% of the JPEG's MCUs copied from the coded background ({:.1} MB kept)",
                c.camera.as_str(),
                100.0 * share,
                kept as f64 / 1e6
            ));
        }
    }
    let cpu_known = bench.cameras.iter().all(|c| c.cpu_ms.is_some());
    sec.figure(Figure::new(
        "all cameras on one core (wall)",
        1.0 / bench.wall_cores().max(1e-12),
        "x real time",
    ))
    .figure(
        Figure::maybe(
            "all cameras on one core (thread CPU)",
            cpu_known.then(|| 1.0 / bench.cores().max(1e-12)),
            "x real time",
            "no thread CPU time on this system",
        )
        .target(Target::AtLeast(1.0)),
    );
    sec.text("a session has two cores: one for the rig's rendering, one for the writer, the robot and the LTC reader");
    report
}
