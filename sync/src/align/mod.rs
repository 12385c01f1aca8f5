//! Offline alignment of the Kinect PC clock to LTC from the sync screen's timecode.
//!
//! [`analyze`] reads the screen in every Kinect colour and capture-system frame of a recording
//! (positions from the `calibration.json` attachment), calibrates the display delay from the
//! LTC-locked capture-system frames and fits the Kinect clock ([`fit`]). [`rewrite`] writes a
//! copy of the file with the Kinect messages on the LTC timebase.

pub mod fit;
pub mod image;
pub mod jpeg_rows;
pub mod report;
pub mod rewrite;
pub mod screen;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use flexrec_schemas::mcap_io::{ALIGNMENT_METADATA, FileEvent, McapReader, ReadFilter};

pub use fit::{ClockFit, FitOptions, Observation};
pub use report::AlignmentReport;
pub use rewrite::rewrite;
pub use screen::{CameraModel, ScreenCorners, ScreenProbe, ScreenReading};

/// Version of the alignment method, recorded in the output.
pub const METHOD_VERSION: &str = "flexrec-align 3 (seven-segment + per-refresh marker reader, display refresh timeline, consensus + LS fit)";

/// Errors of the offline alignment.
#[derive(Debug, thiserror::Error)]
pub enum AlignError {
    /// The file layer failed.
    #[error(transparent)]
    File(#[from] flexrec_schemas::Error),
    /// Writing the output failed.
    #[error("{path}: {source}")]
    Io {
        /// File.
        path: PathBuf,
        /// Cause.
        source: std::io::Error,
    },
    /// The calibration is missing or malformed.
    #[error("calibration.json: {field}: {reason}")]
    Calibration {
        /// Field.
        field: String,
        /// What is wrong.
        reason: String,
    },
    /// The recording has no Kinect colour stream.
    #[error("{path}: no Kinect colour stream (/kinect_N/rgb/image_raw/compressed) to align")]
    NoKinectStreams {
        /// File.
        path: PathBuf,
    },
    /// The screen cannot be seen by a camera.
    #[error("camera {camera}: sync screen not visible: {reason}")]
    ScreenNotVisible {
        /// Camera.
        camera: String,
        /// Why.
        reason: String,
    },
    /// No capture-system frames to calibrate the display delay.
    #[error("no readable capture-system (/mvs_N) frames to calibrate the display delay")]
    NoCaptureSystemFrames,
    /// Not enough usable frames.
    #[error("too few {what}: needed {needed}, found {found}")]
    TooFewFrames {
        /// What kind of frames.
        what: String,
        /// Needed.
        needed: usize,
        /// Found.
        found: usize,
    },
    /// The data contradict themselves.
    #[error("inconsistent data: {reason}")]
    Inconsistent {
        /// Why.
        reason: String,
    },
    /// The input was already aligned.
    #[error("{path} is already aligned (it has a {ALIGNMENT_METADATA} record); nothing to do")]
    AlreadyAligned {
        /// File.
        path: PathBuf,
    },
    /// A picture given to read the screen off could not be read, or shows no screen.
    #[error("{}: {reason}", path.display())]
    Image {
        /// The picture.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
    /// A JPEG could not be decoded.
    #[error("{topic} at log time {log_time_ns} ns: JPEG: {reason}")]
    Jpeg {
        /// Topic.
        topic: String,
        /// Log time.
        log_time_ns: u64,
        /// Decoder message.
        reason: String,
    },
}

/// The camera whose colour stream `topic` is, by the topic catalogue.
fn color_camera_of(topic: &str) -> Option<flexrec_schemas::lab::CameraId> {
    flexrec_schemas::topics::camera_of_topic(topic)
        .filter(|(_, t)| t.color.name() == topic)
        .map(|(id, _)| id)
}

/// Whether a topic is a Kinect colour image stream.
pub fn is_kinect_color_topic(topic: &str) -> bool {
    color_camera_of(topic).is_some_and(|c| c.is_kinect())
}

/// Whether a topic is a capture-system image stream.
pub fn is_capture_topic(topic: &str) -> bool {
    color_camera_of(topic).is_some_and(|c| c.is_mvs())
}

/// Parses the `calibration.json` attachment: camera models by name and the screen.
pub fn parse_calibration(
    json: &[u8],
) -> Result<(BTreeMap<String, CameraModel>, ScreenCorners), AlignError> {
    let bad = |field: &str, reason: &str| AlignError::Calibration {
        field: field.to_string(),
        reason: reason.to_string(),
    };
    let v: serde_json::Value =
        serde_json::from_slice(json).map_err(|e| bad("(file)", &e.to_string()))?;
    let corners = v
        .pointer("/sync_screen/corners_world")
        .and_then(|c| c.as_array())
        .ok_or_else(|| bad("sync_screen.corners_world", "missing"))?;
    if corners.len() != 4 {
        return Err(bad(
            "sync_screen.corners_world",
            &format!("expected 4 corners, got {}", corners.len()),
        ));
    }
    let mut cw = [[0.0; 3]; 4];
    for (i, c) in corners.iter().enumerate() {
        let a =
            floats(c, 3).ok_or_else(|| bad("sync_screen.corners_world", "expected [x, y, z]"))?;
        cw[i] = [a[0], a[1], a[2]];
    }
    let cams = v
        .get("cameras")
        .and_then(|c| c.as_object())
        .ok_or_else(|| bad("cameras", "missing"))?;
    let mut out = BTreeMap::new();
    for (name, c) in cams {
        let Some(color) = c.get("color") else {
            continue;
        };
        let field = |f: &str| format!("cameras.{name}.color.{f}");
        let k = color
            .get("k")
            .and_then(|k| floats(k, 9))
            .ok_or_else(|| bad(&field("k"), "expected 9 numbers"))?;
        let d = color
            .get("d")
            .and_then(|d| {
                d.as_array()
                    .map(|a| a.iter().filter_map(|x| x.as_f64()).collect())
            })
            .unwrap_or_default();
        let t = color
            .pointer("/pose/translation")
            .and_then(|t| floats(t, 3))
            .ok_or_else(|| bad(&field("pose.translation"), "expected 3 numbers"))?;
        let q = color
            .pointer("/pose/rotation_xyzw")
            .and_then(|t| floats(t, 4))
            .ok_or_else(|| bad(&field("pose.rotation_xyzw"), "expected 4 numbers"))?;
        let dim = |f: &str| color.get(f).and_then(|x| x.as_u64());
        let (Some(width), Some(height)) = (dim("width"), dim("height")) else {
            return Err(bad(&field("width/height"), "missing"));
        };
        let (Ok(width @ 1..), Ok(height @ 1..)) = (u32::try_from(width), u32::try_from(height))
        else {
            return Err(bad(
                &field("width/height"),
                &format!("{width}x{height} is not an image size"),
            ));
        };
        out.insert(
            name.clone(),
            CameraModel {
                width,
                height,
                fx_fy_cx_cy: [k[0], k[4], k[2], k[5]],
                distortion: d,
                translation_m: [t[0], t[1], t[2]],
                rotation_xyzw: [q[0], q[1], q[2], q[3]],
            },
        );
    }
    Ok((
        out,
        ScreenCorners {
            corners_world_m: cw,
        },
    ))
}

/// The screen's parameters from the `calibration.json` attachment (`sync_screen`): the ones a
/// recording made before they were recorded leaves out are those of the 240 Hz screen.
pub fn parse_screen_params(
    json: &[u8],
) -> Result<flexrec_schemas::sync_screen::ScreenParams, AlignError> {
    let bad = |field: &str, reason: String| AlignError::Calibration {
        field: field.to_string(),
        reason,
    };
    let v: serde_json::Value =
        serde_json::from_slice(json).map_err(|e| bad("(file)", e.to_string()))?;
    let mut p = flexrec_schemas::sync_screen::ScreenParams::default();
    let Some(screen) = v.get("sync_screen") else {
        return Ok(p);
    };
    let int = |key: &str| -> Result<Option<u32>, AlignError> {
        match screen.get(key) {
            None => Ok(None),
            Some(x) => x
                .as_u64()
                .and_then(|n| u32::try_from(n).ok())
                .map(Some)
                .ok_or_else(|| {
                    bad(
                        &format!("sync_screen.{key}"),
                        format!("{x} is not a whole number"),
                    )
                }),
        }
    };
    let num = |key: &str| -> Result<Option<f64>, AlignError> {
        match screen.get(key) {
            None => Ok(None),
            Some(x) => x.as_f64().map(Some).ok_or_else(|| {
                bad(
                    &format!("sync_screen.{key}"),
                    format!("{x} is not a number"),
                )
            }),
        }
    };
    if let Some(r) = int("marker_rate_hz")? {
        p.marker_rate_hz = r;
        p.refresh_hz = f64::from(r);
    }
    if let Some(n) = int("marker_cells")? {
        p.marker_cells = n;
    }
    if let Some(hz) = num("refresh_hz")? {
        p.refresh_hz = hz;
    }
    if let Some(ms) = num("predicted_latency_ms")? {
        p.predicted_latency_ms = ms;
    }
    if let Some(ppm) = num("display_clock_tolerance_ppm")? {
        p.display_clock_tolerance_ppm = ppm;
    }
    p.validate().map_err(|(field, reason)| bad(field, reason))?;
    Ok(p)
}

fn floats(v: &serde_json::Value, n: usize) -> Option<Vec<f64>> {
    let a = v.as_array()?;
    let out: Vec<f64> = a.iter().filter_map(|x| x.as_f64()).collect();
    (out.len() == n && a.len() == n).then_some(out)
}

/// A reusable JPEG-to-luminance screen reader for one camera.
#[derive(Debug)]
pub struct CameraReader {
    /// Camera name.
    pub camera: String,
    probe: ScreenProbe,
    scale_denom: u32,
    full: Vec<u8>,
    band: Vec<u8>,
    luma: Vec<u8>,
}

impl CameraReader {
    /// A reader for `camera`, choosing the coarsest integer downscale that keeps a segment
    /// stroke at least 3 pixels wide.
    pub fn new(
        name: &str,
        camera: &CameraModel,
        screen: &ScreenCorners,
    ) -> Result<Self, AlignError> {
        let full = ScreenProbe::new(name, camera, screen, 1)?;
        if full.stroke_px < 1.5 {
            return Err(AlignError::ScreenNotVisible {
                camera: name.to_string(),
                reason: format!(
                    "the digits are too small to read (stroke {:.1} px)",
                    full.stroke_px
                ),
            });
        }
        let scale_denom = [4u32, 2, 1]
            .into_iter()
            .find(|s| full.stroke_px / f64::from(*s) >= 3.0)
            .unwrap_or(1);
        let probe = ScreenProbe::new(name, camera, screen, scale_denom)?;
        Ok(CameraReader {
            camera: name.to_string(),
            probe,
            scale_denom,
            full: Vec::new(),
            band: Vec::new(),
            luma: Vec::new(),
        })
    }

    /// Decodes the JPEG's luminance and reads the screen. When the JPEG has a restart marker at
    /// the end of every MCU row, only the band of rows holding the screen is decoded
    /// ([`jpeg_rows::band`]); otherwise the whole image.
    pub fn read_jpeg(&mut self, jpeg: &[u8]) -> Result<ScreenReading, String> {
        use zune_jpeg::zune_core::colorspace::ColorSpace;
        use zune_jpeg::zune_core::options::DecoderOptions;
        let s = self.scale_denom as usize;
        let (r0, r1) = self.probe.row_span();
        let band = jpeg_rows::band(jpeg, r0 * s, (r1 + 1) * s + s);
        let (data, first_row): (&[u8], usize) = match &band {
            Some(b) => (&b.jpeg, b.first_row),
            None => (jpeg, 0),
        };
        let opts = DecoderOptions::default().jpeg_set_out_colorspace(ColorSpace::Luma);
        let mut dec = zune_jpeg::JpegDecoder::new_with_options(std::io::Cursor::new(data), opts);
        dec.decode_headers().map_err(|e| e.to_string())?;
        let info = dec.info().ok_or("no image header")?;
        let (w, rows) = (usize::from(info.width), usize::from(info.height));
        let h = band.as_ref().map_or(rows, |b| b.height);
        let size = dec.output_buffer_size().ok_or("no output size")?;
        if size < w * rows {
            return Err(format!("decoder output {size} bytes for {w}x{rows}"));
        }
        self.band.resize(size, 0);
        dec.decode_into(&mut self.band).map_err(|e| e.to_string())?;
        self.full.resize(w * h, 0);
        self.full[first_row * w..(first_row + rows) * w].copy_from_slice(&self.band[..w * rows]);
        let size = w * h;
        let s = self.scale_denom as usize;
        let (pw, ph) = self.probe.image_size();
        if w.div_ceil(s) != pw || h.div_ceil(s) != ph || size < w * h {
            return Err(format!(
                "image is {w}x{h}, calibration expects another size"
            ));
        }
        if s == 1 {
            return Ok(self.probe.read(&self.full));
        }
        // Box-downscale only the rows the probe reads.
        self.luma.resize(pw * ph, 0);
        let (r0, r1) = self.probe.row_span();
        let inv = 1.0 / (s * s) as f32;
        for y in r0..=r1.min(ph - 1) {
            for x in 0..pw {
                let mut acc = 0u32;
                let mut n = 0u32;
                for dy in 0..s {
                    let yy = y * s + dy;
                    if yy >= h {
                        continue;
                    }
                    let row = &self.full[yy * w..yy * w + w];
                    for dx in 0..s {
                        let xx = x * s + dx;
                        if xx < w {
                            acc += u32::from(row[xx]);
                            n += 1;
                        }
                    }
                }
                let _ = inv;
                self.luma[y * pw + x] = (acc / n.max(1)) as u8;
            }
        }
        Ok(self.probe.read(&self.luma))
    }
}

/// Counts of what the reader saw per camera.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct CameraCounts {
    /// Frames offered.
    pub frames: usize,
    /// Frames decoded.
    pub decoded: usize,
    /// Of those, spanning a display change (a marker change, or a digit blend without a
    /// readable marker).
    pub blended: usize,
    /// Frames rejected as unreadable or occluded.
    pub rejected: usize,
}

/// What [`analyze`] found.
#[derive(Debug, Clone)]
pub struct Analysis {
    /// The fit.
    pub fit: ClockFit,
    /// Camera names by index (the `camera` of observations and residuals).
    pub cameras: Vec<String>,
    /// Per-camera counts.
    pub counts: BTreeMap<String, CameraCounts>,
    /// Kinect colour frames read.
    pub kinect_frames_read: usize,
    /// Wall time spent reading the screen, s.
    pub read_seconds: f64,
    /// The screen's marker rate the reading assumed, Hz.
    pub marker_rate_hz: u32,
}

/// Reads the screen in all Kinect colour and capture-system frames of `path` and fits the clock.
pub fn analyze(path: &Path, options: &FitOptions) -> Result<Analysis, AlignError> {
    let reader = McapReader::open(path)?;
    let mut calibration = None;
    for ev in reader.events()? {
        match ev? {
            FileEvent::Metadata { name, .. } if name == ALIGNMENT_METADATA => {
                return Err(AlignError::AlreadyAligned {
                    path: path.to_path_buf(),
                });
            }
            FileEvent::Attachment(a) if a.name == "calibration.json" => calibration = Some(a.data),
            _ => {}
        }
    }
    let calibration = calibration.ok_or_else(|| AlignError::Calibration {
        field: "(attachment)".into(),
        reason: format!("{} has no calibration.json attachment", path.display()),
    })?;
    let (models, screen) = parse_calibration(&calibration)?;
    let params = parse_screen_params(&calibration)?;
    let rate = options
        .marker_rate_override()
        .unwrap_or(params.marker_rate_hz);
    let mut options = options.marker_rate_hz(rate);
    if options.display_clock_tolerance_override().is_none() {
        options = options.display_clock_tolerance_ppm(params.display_clock_tolerance_ppm);
    }
    let options = &options;
    let mut cameras: Vec<String> = Vec::new();
    let mut readers: Vec<Option<CameraReader>> = Vec::new();
    let mut counts: BTreeMap<String, CameraCounts> = BTreeMap::new();
    let mut kinect_obs = Vec::new();
    let mut mvs_obs = Vec::new();
    let mut kinect_frames = 0usize;
    let mut any_kinect = false;
    let mut t0: Option<i64> = None;
    let started = std::time::Instant::now();
    let filter = ReadFilter::new();
    for m in reader.messages(filter)? {
        let m = m?;
        let topic = m.channel.topic.as_str();
        let kinect = is_kinect_color_topic(topic);
        let capture = is_capture_topic(topic);
        if !kinect && !capture {
            continue;
        }
        any_kinect |= kinect;
        let Some(cam) = color_camera_of(topic).map(|c| c.as_str().to_string()) else {
            continue;
        };
        let idx = match cameras.iter().position(|c| *c == cam) {
            Some(i) => i,
            None => {
                let model = models.get(&cam).ok_or_else(|| AlignError::Calibration {
                    field: format!("cameras.{cam}"),
                    reason: "missing for a camera in the recording".into(),
                })?;
                let r = match CameraReader::new(&cam, model, &screen) {
                    Ok(r) => Some(r),
                    Err(AlignError::ScreenNotVisible { camera, reason }) => {
                        tracing::warn!("camera {camera}: sync screen not visible: {reason}");
                        None
                    }
                    Err(e) => return Err(e),
                };
                cameras.push(cam.clone());
                readers.push(r);
                cameras.len() - 1
            }
        };
        let msg: flexrec_schemas::sensor_msgs::CompressedImage = m.decode()?;
        let stamp = msg.header.stamp.to_ns();
        if capture {
            t0 = Some(t0.map_or(stamp, |t: i64| t.min(stamp)));
        } else {
            kinect_frames += 1;
        }
        let c = counts.entry(cam.clone()).or_default();
        c.frames += 1;
        let Some(r) = readers[idx].as_mut() else {
            c.rejected += 1;
            continue;
        };
        let reading = r.read_jpeg(&msg.data).map_err(|reason| AlignError::Jpeg {
            topic: topic.to_string(),
            log_time_ns: m.log_time_ns,
            reason,
        })?;
        match reading {
            ScreenReading::Read(d) => {
                tracing::trace!(
                    "{cam} stamp {stamp} ns: {} blend {:.3} rms {:.3}",
                    screen::screen_timecode(d.frame_index).to_string(),
                    d.blend,
                    d.residual_rms
                );
                c.decoded += 1;
                let spans_change = match d.subframe {
                    Some(sf) => sf.count >= 2,
                    None => d.blend > 0.05 && d.blend < 0.95,
                };
                if spans_change {
                    c.blended += 1;
                }
                let o = Observation {
                    camera: idx,
                    stamp_ns: stamp,
                    decoded: d,
                };
                if kinect {
                    kinect_obs.push(o)
                } else {
                    mvs_obs.push(o)
                }
            }
            ScreenReading::Unreadable { .. } => c.rejected += 1,
        }
    }
    let read_seconds = started.elapsed().as_secs_f64();
    if !any_kinect {
        return Err(AlignError::NoKinectStreams {
            path: path.to_path_buf(),
        });
    }
    if readers.iter().all(Option::is_none) {
        return Err(AlignError::ScreenNotVisible {
            camera: cameras.join(", "),
            reason: "no camera sees the screen".into(),
        });
    }
    let t0 = t0.ok_or(AlignError::NoCaptureSystemFrames)?;
    let delay = fit::display_delay(&mvs_obs, t0, options)?;
    let fit = fit::fit_clock(&kinect_obs, delay, t0, options)?;
    Ok(Analysis {
        fit,
        cameras,
        counts,
        kinect_frames_read: kinect_frames,
        read_seconds,
        marker_rate_hz: rate,
    })
}
