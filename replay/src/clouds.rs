//! Point clouds from depth images, built on a pool of threads: the registered colour image
//! (decoded from JPEG when it is one), the deprojection and the logging of each cloud; and the
//! depth images themselves, RVL-encoded on the same threads.

use crate::geometry::{ColorSource, ImageView, Intrinsics, deproject_into};
use flexrec_schemas::sensor_msgs::SharedImage;
use nalgebra::Isometry3;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::SyncSender;

/// A decoded image kept for registration: its pixels shared with the rerun component that
/// logged them (no copy; a clone shares them too).
#[derive(Clone)]
pub(crate) struct Raster {
    pub(crate) width: u32,
    pub(crate) height: u32,
    step: u32,
    bytes_per_px: u32,
    encoding: String,
    pub(crate) big_endian: bool,
    data: rerun::external::arrow::buffer::Buffer,
}

impl Raster {
    /// Takes the pixels of `img` (no copy: they stay in the buffer the file's chunk was read
    /// into), checking the row layout.
    pub(crate) fn new(img: SharedImage, bytes_per_px: u32) -> std::result::Result<Self, String> {
        let row = img.width as u64 * bytes_per_px as u64;
        let needed = img.step as u64 * img.height as u64;
        if (img.step as u64) < row || (img.data.len() as u64) < needed {
            return Err(format!(
                "{}x{} {} image with step {} needs {} bytes, has {}",
                img.width,
                img.height,
                img.encoding,
                img.step,
                needed,
                img.data.len()
            ));
        }
        Ok(Self {
            width: img.width,
            height: img.height,
            step: img.step,
            bytes_per_px,
            encoding: img.encoding,
            big_endian: img.is_bigendian != 0,
            data: rerun::external::arrow::buffer::Buffer::from(img.data),
        })
    }

    pub(crate) fn view(&self) -> ImageView<'_> {
        ImageView {
            width: self.width,
            height: self.height,
            step: self.step,
            encoding: &self.encoding,
            big_endian: self.big_endian,
            data: self.data.as_slice(),
        }
    }

    /// The pixels without row padding: shared when the rows are dense, else copied.
    pub(crate) fn dense(&self) -> rerun::external::arrow::buffer::Buffer {
        let row = (self.width * self.bytes_per_px) as usize;
        let (step, h) = (self.step as usize, self.height as usize);
        if step == row {
            return self.data.slice_with_length(0, row * h);
        }
        let mut out = Vec::with_capacity(row * h);
        for r in 0..h {
            out.extend_from_slice(&self.data.as_slice()[r * step..r * step + row]);
        }
        rerun::external::arrow::buffer::Buffer::from_vec(out)
    }
}

/// Decodes a JPEG to an `rgb8` raster.
pub(crate) fn decode_jpeg_rgb(jpeg: &[u8]) -> std::result::Result<Raster, String> {
    use zune_jpeg::zune_core::colorspace::ColorSpace;
    use zune_jpeg::zune_core::options::DecoderOptions;
    let opts = DecoderOptions::default().jpeg_set_out_colorspace(ColorSpace::RGB);
    let mut dec = zune_jpeg::JpegDecoder::new_with_options(std::io::Cursor::new(jpeg), opts);
    dec.decode_headers().map_err(|e| e.to_string())?;
    let info = dec.info().ok_or("no image header")?;
    let (w, h) = (u32::from(info.width), u32::from(info.height));
    let pixels = dec.decode().map_err(|e| e.to_string())?;
    if pixels.len() < 3 * w as usize * h as usize {
        return Err(format!("{w}x{h} JPEG decoded to {} bytes", pixels.len()));
    }
    Ok(Raster {
        width: w,
        height: h,
        step: 3 * w,
        bytes_per_px: 3,
        encoding: "rgb8".into(),
        big_endian: false,
        data: rerun::external::arrow::buffer::Buffer::from_vec(pixels),
    })
}

/// The colour image registered to a depth frame, as it arrived.
#[derive(Clone)]
pub(crate) enum ColorFrame {
    /// Raw pixels (shared with the logged image).
    Raster(Arc<Raster>),
    /// A JPEG, decoded by the cloud thread that needs it (shared with the logged image).
    Jpeg(rerun::external::arrow::buffer::Buffer),
}

/// The registration of a colour camera to a depth camera.
pub(crate) struct ColorJob {
    pub(crate) frame: ColorFrame,
    pub(crate) color_in_depth: Isometry3<f64>,
    pub(crate) intrinsics: Intrinsics,
}

/// One cloud to build and log.
pub(crate) struct CloudJob {
    /// Topic and log time of the depth image (for warnings).
    pub(crate) topic: String,
    pub(crate) entity: String,
    pub(crate) log_time_ns: u64,
    pub(crate) publish_time_ns: u64,
    pub(crate) frame_index: i64,
    pub(crate) depth: Raster,
    pub(crate) intrinsics: Intrinsics,
    pub(crate) stride: usize,
    pub(crate) color: Option<ColorJob>,
}

/// One depth image to encode (RVL) and log as rerun's `EncodedDepthImage`.
pub(crate) struct DepthJob {
    pub(crate) entity: String,
    pub(crate) log_time_ns: u64,
    pub(crate) publish_time_ns: u64,
    pub(crate) frame_index: i64,
    pub(crate) depth: Raster,
}

/// Work for the `replay-cloud-N` threads.
enum Work {
    Cloud(CloudJob),
    Depth(DepthJob),
}

fn run(rec: &rerun::RecordingStream, counts: &CloudCounts, work: Work) {
    match work {
        Work::Cloud(job) => build_and_log(rec, counts, job),
        Work::Depth(job) => encode_and_log_depth(rec, job),
    }
}

/// What the cloud threads did.
#[derive(Default)]
pub(crate) struct CloudCounts {
    pub(crate) clouds: AtomicU64,
    pub(crate) colored: AtomicU64,
    pub(crate) points: AtomicU64,
    pub(crate) undecodable: AtomicU64,
}

/// The `replay-cloud-N` threads.
pub(crate) struct CloudPool {
    rec: rerun::RecordingStream,
    jobs: Option<SyncSender<Work>>,
    threads: Vec<std::thread::JoinHandle<()>>,
    pub(crate) counts: Arc<CloudCounts>,
}

/// Jobs waiting per cloud thread: the file brings depth images in bursts (a chunk of them after
/// a chunk of colour images), and a short queue left the threads idle between bursts while the
/// logging thread waited for the reader.
const CLOUD_QUEUE_PER_THREAD: usize = 8;

impl CloudPool {
    /// Starts `threads` threads logging to `rec`.
    pub(crate) fn new(rec: &rerun::RecordingStream, threads: usize) -> std::io::Result<Self> {
        let threads = threads.max(1);
        let counts = Arc::new(CloudCounts::default());
        let (worker_rec, worker_counts) = (rec.clone(), counts.clone());
        let (tx, handles) = crate::workers::spawn(
            "replay-cloud",
            threads,
            CLOUD_QUEUE_PER_THREAD * threads,
            move |job| {
                run(&worker_rec, &worker_counts, job);
                true
            },
        )?;
        Ok(Self {
            rec: rec.clone(),
            jobs: Some(tx),
            threads: handles,
            counts,
        })
    }

    /// Queues a cloud (waits while every thread is busy and the queue is full).
    pub(crate) fn submit(&self, job: CloudJob) {
        self.queue(Work::Cloud(job));
    }

    /// Queues a depth image (waits while every thread is busy and the queue is full).
    pub(crate) fn submit_depth(&self, job: DepthJob) {
        self.queue(Work::Depth(job));
    }

    fn queue(&self, work: Work) {
        let work = match &self.jobs {
            Some(jobs) => match jobs.send(work) {
                Ok(()) => return,
                Err(e) => e.0,
            },
            None => work,
        };
        // The threads are gone: do it on this thread.
        run(&self.rec, &self.counts, work);
    }

    /// Waits for every queued cloud.
    pub(crate) fn finish(&mut self) {
        self.jobs = None;
        for handle in self.threads.drain(..) {
            let _ = handle.join();
        }
    }
}

impl Drop for CloudPool {
    fn drop(&mut self) {
        self.finish();
    }
}

/// RVL-encodes a depth image and logs it (lossless: the viewer decodes the recorded
/// millimetres; a third of the bytes LZ4 leaves of them, for about the CPU time of LZ4).
fn encode_and_log_depth(rec: &rerun::RecordingStream, job: DepthJob) {
    let d = &job.depth;
    let rvl = crate::rvl::encode(
        d.data.as_slice(),
        d.width,
        d.height,
        d.step as usize,
        d.big_endian,
    );
    rec.set_timestamp_nanos_since_epoch(crate::inspect::SESSION_TIMELINE, job.log_time_ns as i64);
    rec.set_timestamp_nanos_since_epoch(
        crate::inspect::DEVICE_TIMELINE,
        job.publish_time_ns as i64,
    );
    rec.set_time_sequence(crate::inspect::FRAME_TIMELINE, job.frame_index);
    let image = rerun::EncodedDepthImage::new(rvl).with_media_type(rerun::MediaType::RVL);
    if let Err(e) = rec.log(job.entity.as_str(), &image) {
        tracing::error!(entity = %job.entity, "logging a depth image: {e}");
    }
}

/// The colour of a registered JPEG as the cloud samples it: the eighth-size decode (every 8x8
/// block's mean, [`crate::jpeg_dc`]) with the intrinsics scaled to it, else (a JPEG that decode
/// does not handle, or of another size than its `camera_info`) the full decode.
fn decode_for_cloud(
    jpeg: &[u8],
    intrinsics: &Intrinsics,
) -> std::result::Result<(Raster, Intrinsics), String> {
    match crate::jpeg_dc::decode_dc(jpeg) {
        Ok(dc) if dc.full_width == intrinsics.width && dc.full_height == intrinsics.height => {
            // Full-size pixel u lies in block floor(u / 8), whose centre is at 8 b + 3.5.
            let scaled = Intrinsics {
                fx: intrinsics.fx / 8.0,
                fy: intrinsics.fy / 8.0,
                cx: (intrinsics.cx - 3.5) / 8.0,
                cy: (intrinsics.cy - 3.5) / 8.0,
                width: dc.width,
                height: dc.height,
            };
            let raster = Raster {
                width: dc.width,
                height: dc.height,
                step: 3 * dc.width,
                bytes_per_px: 3,
                encoding: "rgb8".into(),
                big_endian: false,
                data: rerun::external::arrow::buffer::Buffer::from_vec(dc.rgb),
            };
            Ok((raster, scaled))
        }
        Ok(_) | Err(crate::jpeg_dc::DcError::Unsupported(_)) => {
            decode_jpeg_rgb(jpeg).map(|r| (r, *intrinsics))
        }
        Err(e) => Err(e.to_string()),
    }
}

fn build_and_log(rec: &rerun::RecordingStream, counts: &CloudCounts, job: CloudJob) {
    let decoded;
    let color = match &job.color {
        None => None,
        Some(c) => {
            let raster: Option<(&Raster, Intrinsics)> = match &c.frame {
                ColorFrame::Raster(r) => Some((r, c.intrinsics)),
                ColorFrame::Jpeg(jpeg) => match decode_for_cloud(jpeg, &c.intrinsics) {
                    Ok(r) => {
                        decoded = r;
                        Some((&decoded.0, decoded.1))
                    }
                    Err(reason) => {
                        counts.undecodable.fetch_add(1, Ordering::Relaxed);
                        tracing::warn!(
                            entity = %job.entity,
                            log_time_ns = job.log_time_ns,
                            "colour JPEG not decoded, cloud left uncoloured: {reason}"
                        );
                        None
                    }
                },
            };
            raster.map(|(r, intrinsics)| ColorSource {
                color_in_depth: c.color_in_depth,
                intrinsics,
                image: r.view(),
            })
        }
    };
    // The arrow arrays of the cloud, filled straight from the deprojection (rerun's own
    // conversion from `[f32; 3]` and `Color` walks each point through an iterator chain).
    let stride = job.stride.max(1);
    let most =
        (job.depth.width as usize).div_ceil(stride) * (job.depth.height as usize).div_ceil(stride);
    let mut xyz: Vec<f32> = Vec::with_capacity(3 * most);
    let mut rgba: Vec<u32> = Vec::with_capacity(if job.color.is_some() { most } else { 0 });
    let colored = match deproject_into(
        &job.depth.view(),
        &job.intrinsics,
        job.stride,
        color,
        |p, rgb| {
            xyz.extend_from_slice(&p);
            if let Some([r, g, b]) = rgb {
                rgba.push(u32::from_be_bytes([r, g, b, 255]));
            }
        },
    ) {
        Ok(c) => c,
        Err(e) => {
            counts.undecodable.fetch_add(1, Ordering::Relaxed);
            tracing::warn!(
                topic = %job.topic,
                log_time_ns = job.log_time_ns,
                "skipped: {}",
                e.0
            );
            return;
        }
    };
    let n = xyz.len() / 3;
    rec.set_timestamp_nanos_since_epoch(crate::inspect::SESSION_TIMELINE, job.log_time_ns as i64);
    rec.set_timestamp_nanos_since_epoch(
        crate::inspect::DEVICE_TIMELINE,
        job.publish_time_ns as i64,
    );
    rec.set_time_sequence(crate::inspect::FRAME_TIMELINE, job.frame_index);
    let points = match cloud_archetype(xyz, colored.then_some(rgba)) {
        Ok(p) => p,
        Err(e) => {
            tracing::error!(entity = %job.entity, "building a cloud: {e}");
            return;
        }
    };
    if colored {
        counts.colored.fetch_add(1, Ordering::Relaxed);
    }
    if let Err(e) = rec.log(format!("{}/cloud", job.entity), &points) {
        tracing::error!(entity = %job.entity, "logging a cloud: {e}");
        return;
    }
    counts.clouds.fetch_add(1, Ordering::Relaxed);
    counts.points.fetch_add(n as u64, Ordering::Relaxed);
}

/// A `Points3D` of `xyz` (x, y, z per point, m) with one radius and, if given, a colour per point
/// (`0xRRGGBBAA`), its arrays built from the vectors without a copy.
fn cloud_archetype(
    xyz: Vec<f32>,
    rgba: Option<Vec<u32>>,
) -> std::result::Result<rerun::Points3D, String> {
    use rerun::external::arrow::array::{ArrayRef, FixedSizeListArray, Float32Array, UInt32Array};
    use rerun::external::arrow::datatypes::DataType;
    use rerun::{Loggable as _, SerializedComponentBatch};
    let DataType::FixedSizeList(item, 3) = rerun::components::Position3D::arrow_datatype() else {
        return Err("rerun's Position3D is not a list of 3".into());
    };
    let positions =
        FixedSizeListArray::try_new(item, 3, std::sync::Arc::new(Float32Array::from(xyz)), None)
            .map_err(|e| e.to_string())?;
    let mut points = rerun::Points3D::update_fields().with_radii([0.002]);
    points.positions = Some(SerializedComponentBatch::new(
        std::sync::Arc::new(positions) as ArrayRef,
        rerun::Points3D::descriptor_positions(),
    ));
    if let Some(rgba) = rgba {
        points.colors = Some(SerializedComponentBatch::new(
            std::sync::Arc::new(UInt32Array::from(rgba)) as ArrayRef,
            rerun::Points3D::descriptor_colors(),
        ));
    }
    Ok(points)
}
