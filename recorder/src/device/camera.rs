//! What every camera-running machine shares: rendering a frame of one of its cameras and
//! publishing it with its calibration on the camera's catalogue topics.

use super::DeviceContext;
use crate::convert;
use crate::document::SessionDocument;
use crate::streams::DeviceKind;
use crate::{RecorderError, Result};
use flexrec_bus::SampleTimes;
use flexrec_schemas::lab::CameraId;
use flexrec_schemas::sensor_msgs::{CompressedImage, Image};
use flexrec_schemas::std_msgs::Header;
use flexrec_schemas::topics::{self, CameraTopics, ColorTopic};
use flexrec_sim::camera::Camera;
use flexrec_sim::clock::{FrameTiming, StreamKind};
use flexrec_sim::render::LabRenderer;
use flexrec_sim::{World, WorldState};
use std::sync::mpsc;

/// How a machine stamps its frames.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum Stamping {
    /// Its own free-running clock only (the Kinect PC): `log_time` is the device time until
    /// `flexrec align` rewrites it.
    DeviceClock,
    /// LTC-locked (the capture system): the mid-exposure LTC instant.
    LtcLocked,
    /// Its host clock mapped to LTC online (the robot PC).
    LtcMapped,
}

/// The cameras of one machine, each rendered ahead on a thread of its own.
///
/// A camera's worker renders (and JPEG-encodes, where the camera sends JPEG) its next frame
/// while the device waits for that frame's instant or publishes another camera's: the cameras of
/// one machine render in parallel, and a frame is ready when it is due. Publishing stays on the
/// device's thread, in the schedule's order. Each worker has a renderer of its own: a renderer
/// keeps nothing of a frame but caches, so every frame is the one a single renderer makes.
pub(super) struct Cameras {
    cameras: Vec<(Camera, CameraTopics)>,
    workers: Vec<RenderWorker>,
    stamping: Stamping,
    device: DeviceKind,
}

impl std::fmt::Debug for Cameras {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Cameras")
            .field("device", &self.device)
            .field("cameras", &self.cameras.len())
            .finish()
    }
}

/// The render threads' nice value (see [`RenderWorker::start`]).
const RENDER_NICE: i32 = 5;

/// A frame of one camera as its worker made it: the payloads, ready to publish.
struct Rendered {
    world: usize,
    index: u64,
    /// `rgb8` pixels, or the JPEG of them where the camera sends JPEG.
    color: Vec<u8>,
    width: u32,
    height: u32,
    color_timing: FrameTiming,
    /// Little-endian 16-bit depth and its timing, where the camera has depth.
    depth: Option<(Vec<u8>, FrameTiming)>,
    state: WorldState,
}

/// The thread that renders one camera's frames, one request ahead.
struct RenderWorker {
    requests: Option<mpsc::Sender<(usize, u64)>>,
    /// `None` reports the warm-up done.
    results: mpsc::Receiver<Result<Option<Rendered>>>,
    /// The frame requested and not yet taken.
    pending: Option<(usize, u64)>,
    /// The camera's frames in schedule order `(world, index)`, and the next one to request.
    order: Vec<(usize, u64)>,
    next: usize,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl RenderWorker {
    /// Starts the worker of `cam`: it builds its renderer and casts its camera's static
    /// background (see [`RenderWorker::ready`]).
    fn start(
        doc: &SessionDocument,
        worlds: &[World],
        cam: &Camera,
        jpeg_topic: Option<String>,
        order: Vec<(usize, u64)>,
    ) -> Result<Self> {
        let render_config = doc.plan.render_config()?;
        let rig = doc.rig.clone();
        let worlds = worlds.to_vec();
        let id = cam.id;
        let (req_tx, req_rx) = mpsc::channel::<(usize, u64)>();
        // Room for the warm-up report and one frame: the worker never waits to hand one over.
        let (res_tx, res_rx) = mpsc::sync_channel::<Result<Option<Rendered>>>(2);
        let thread = std::thread::Builder::new()
            .name(format!("render-{id}"))
            .spawn(move || {
                // Rendering takes what the cores have left: the writer's file thread and the
                // devices' publishing threads come first (nice 5 weighs a third of nice 0), so
                // rendering threads outnumbering the cores never starve the recording.
                if let Err(e) = rustix::process::setpriority_process(None, RENDER_NICE) {
                    tracing::debug!("render-{id}: cannot lower its priority: {e}");
                }
                let first = &worlds[0];
                // A fixed camera's first frame ray-casts its static background through the
                // lens model (hundreds of ms for a Kinect): done before streaming starts.
                let warm = LabRenderer::new(rig, first.layout(), first.template(), render_config)
                    .and_then(|mut renderer| {
                        if first.frame_count(id) > 0 {
                            renderer.capture(first, id, 0)?;
                        }
                        Ok(renderer)
                    });
                let mut renderer = match warm {
                    Ok(r) => {
                        let _ = res_tx.send(Ok(None));
                        r
                    }
                    Err(e) => {
                        let _ = res_tx.send(Err(e.into()));
                        return;
                    }
                };
                while let Ok((w, index)) = req_rx.recv() {
                    let made = render(
                        &mut renderer,
                        &worlds[w],
                        id,
                        w,
                        index,
                        jpeg_topic.as_deref(),
                    )
                    .map(Some);
                    if res_tx.send(made).is_err() {
                        break;
                    }
                }
            })
            .map_err(|e| RecorderError::Device {
                device: id.to_string(),
                reason: format!("cannot start the render thread: {e}"),
            })?;
        Ok(Self {
            requests: Some(req_tx),
            results: res_rx,
            pending: None,
            order,
            next: 0,
            thread: Some(thread),
        })
    }

    /// Waits until the worker's renderer is built and its static background cast (so the
    /// first frames are not late), then requests its first frame.
    fn ready(&mut self, id: CameraId) -> Result<()> {
        self.receive(id)?;
        if let Some(&first) = self.order.first() {
            self.request(id, first)?;
            self.next = 1;
        }
        Ok(())
    }

    fn request(&mut self, id: CameraId, frame: (usize, u64)) -> Result<()> {
        let gone = || RecorderError::Device {
            device: id.to_string(),
            reason: "the render thread ended".into(),
        };
        self.requests
            .as_ref()
            .ok_or_else(gone)?
            .send(frame)
            .map_err(|_| gone())?;
        self.pending = Some(frame);
        Ok(())
    }

    fn receive(&mut self, id: CameraId) -> Result<Option<Rendered>> {
        self.pending = None;
        self.results.recv().map_err(|_| RecorderError::Device {
            device: id.to_string(),
            reason: "the render thread ended".into(),
        })?
    }

    /// Frame `index` of world `w`, then the camera's next frame requested.
    fn take(&mut self, id: CameraId, w: usize, index: u64) -> Result<Rendered> {
        let frame = loop {
            if self.pending.is_none() {
                self.request(id, (w, index))?;
            }
            // A frame the device passed over (it joined late) was made instead: render this one.
            if let Some(made) = self.receive(id)?
                && (made.world, made.index) == (w, index)
            {
                break made;
            }
        };
        while self.next < self.order.len() && self.order[self.next] <= (w, index) {
            self.next += 1;
        }
        if let Some(&next) = self.order.get(self.next) {
            self.request(id, next)?;
            self.next += 1;
        }
        Ok(frame)
    }
}

impl Drop for RenderWorker {
    fn drop(&mut self) {
        // With both channels closed the worker ends after the frame it is making.
        self.requests.take();
        let (_, closed) = mpsc::sync_channel(1);
        drop(std::mem::replace(&mut self.results, closed));
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// Renders frame `index` of camera `id` in world `w` and makes its payloads (the JPEG, named
/// for `jpeg_topic`'s errors, where the camera sends JPEG).
fn render(
    renderer: &mut LabRenderer,
    world: &World,
    id: CameraId,
    w: usize,
    index: u64,
    jpeg_topic: Option<&str>,
) -> Result<Rendered> {
    // Colour and depth in one call: a D405's two images come from one render of its imager. A
    // camera that delivers JPEG has its colour coded on board as the renderer makes it (the
    // renderer keeps the coded MCUs of a fixed camera's background).
    let mut jpeg = Vec::new();
    let capture = match jpeg_topic {
        None => renderer.capture(world, id, index)?,
        Some(topic) => renderer
            .capture_jpeg(world, id, index, &mut jpeg)
            .map_err(|e| RecorderError::Jpeg {
                topic: topic.to_string(),
                reason: e.to_string(),
            })?,
    };
    let color = capture.frame.color.ok_or_else(|| RecorderError::Device {
        device: id.to_string(),
        reason: format!("{id} rendered no colour"),
    })?;
    let (width, height) = (color.intrinsics.width, color.intrinsics.height);
    let color_bytes = match jpeg_topic {
        None => color.rgb8.to_vec(),
        Some(_) => jpeg,
    };
    let depth = match (capture.depth_timing, capture.frame.depth) {
        (Some(t), Some(d)) => Some((d.le_bytes(), t)),
        _ => None,
    };
    Ok(Rendered {
        world: w,
        index,
        color: color_bytes,
        width,
        height,
        color_timing: capture.color_timing,
        depth,
        state: capture.state,
    })
}

impl Cameras {
    /// The cameras of `device` in the document's rig, their workers started.
    pub(super) fn new(
        doc: &SessionDocument,
        worlds: &[World],
        device: DeviceKind,
        stamping: Stamping,
    ) -> Result<Self> {
        if worlds.is_empty() {
            return Err(RecorderError::Device {
                device: device.to_string(),
                reason: "the session has no sequence".into(),
            });
        }
        let cameras: Vec<(Camera, CameraTopics)> = doc
            .cameras_of(device)
            .into_iter()
            .map(|c| {
                let t = topics::camera(c.id);
                (c, t)
            })
            .collect();
        let mut this = Self {
            cameras,
            workers: Vec::new(),
            stamping,
            device,
        };
        let schedule = this.schedule(doc, worlds)?;
        // Every worker builds its renderer and warms up on its own thread: they overlap.
        let mut workers = Vec::with_capacity(this.cameras.len());
        for (c, (cam, t)) in this.cameras.iter().enumerate() {
            let mut order: Vec<(usize, u64)> = schedule
                .iter()
                .filter(|(_, _, slot, _)| *slot == c)
                .map(|&(_, w, _, index)| (w, index))
                .collect();
            order.sort_unstable();
            let jpeg = match &t.color {
                ColorTopic::Jpeg(topic) => Some(topic.name().to_string()),
                ColorTopic::Raw(_) => None,
            };
            workers.push(RenderWorker::start(doc, worlds, cam, jpeg, order)?);
        }
        for (worker, (cam, _)) in workers.iter_mut().zip(&this.cameras) {
            worker.ready(cam.id)?;
        }
        this.workers = workers;
        Ok(this)
    }

    /// Every published frame of every camera: `(LTC instant the frame is complete, world,
    /// camera slot, frame index)`.
    pub(super) fn schedule(
        &self,
        doc: &SessionDocument,
        worlds: &[World],
    ) -> Result<Vec<(i64, usize, usize, u64)>> {
        let mut out = Vec::new();
        for (w, world) in worlds.iter().enumerate() {
            for (c, (cam, _)) in self.cameras.iter().enumerate() {
                let step = doc.plan.frame_step(world, cam).max(1) as usize;
                for index in (0..world.frame_count(cam.id)).step_by(step) {
                    let t = world.frame_timing(cam.id, StreamKind::Color, index)?;
                    out.push((t.exposure_end_ltc_ns, w, c, index));
                }
            }
        }
        Ok(out)
    }

    /// The camera in slot `c`.
    pub(super) fn id(&self, c: usize) -> CameraId {
        self.cameras[c].0.id
    }

    /// Numbers the samples frame publishing gives the camera in slot `c` (colour, its
    /// calibration, depth and its calibration where it has depth) without rendering.
    pub(super) fn skip_frame(&self, c: usize, ctx: &mut DeviceContext<'_>) -> Result<()> {
        let (cam, t) = &self.cameras[c];
        match &t.color {
            ColorTopic::Raw(topic) => ctx.skip(topic)?,
            ColorTopic::Jpeg(topic) => ctx.skip(topic)?,
        }
        ctx.skip(&t.color_info)?;
        if let (Some(_), Some(depth), Some(depth_info)) =
            (cam.depth_camera_info(), &t.depth, &t.depth_info)
        {
            ctx.skip(depth)?;
            ctx.skip(depth_info)?;
        }
        Ok(())
    }

    /// Publishes frame `index` of world `w` of the camera in slot `c` (colour, its calibration,
    /// and depth with its calibration where the camera has depth), as its worker rendered it;
    /// returns the colour timing and the world at mid-exposure.
    pub(super) fn publish_frame(
        &mut self,
        w: usize,
        c: usize,
        index: u64,
        ctx: &mut DeviceContext<'_>,
    ) -> Result<(FrameTiming, WorldState)> {
        let (cam, t) = &self.cameras[c];
        let id = cam.id;
        let device = self.device;
        let stamping = self.stamping;
        let frame = self.workers[c].take(id, w, index)?;
        let timing = frame.color_timing;
        let (stamp, times) = stamp_of(stamping, &timing, ctx);
        let frame_name = id.color_frame();
        let (w, h) = (frame.width, frame.height);
        let header = Header::new(stamp, frame_name.clone());
        match &t.color {
            ColorTopic::Raw(topic) => ctx.publish(
                topic,
                times,
                &Image {
                    header,
                    height: h,
                    width: w,
                    encoding: "rgb8".into(),
                    is_bigendian: 0,
                    step: w * 3,
                    data: frame.color,
                },
            )?,
            ColorTopic::Jpeg(topic) => ctx.publish(
                topic,
                times,
                &CompressedImage {
                    header,
                    format: "jpeg".into(),
                    data: frame.color,
                },
            )?,
        }
        ctx.publish(
            &t.color_info,
            times,
            &convert::camera_info(&cam.color_camera_info(), stamp, &frame_name),
        )?;
        if let (Some(depth_info), Some(depth_topic), Some(depth_info_topic)) =
            (cam.depth_camera_info(), &t.depth, &t.depth_info)
        {
            // Depth has its own exposure (the Kinect's is delayed after colour) and stamp.
            let Some((data, dt)) = frame.depth else {
                return Err(RecorderError::Device {
                    device: device.to_string(),
                    reason: format!("{id} rendered no depth"),
                });
            };
            let (dstamp, dtimes) = stamp_of(stamping, &dt, ctx);
            let depth_frame = id.depth_frame();
            let (dw, dh) = (depth_info.width, depth_info.height);
            ctx.publish(
                depth_topic,
                dtimes,
                &Image {
                    header: Header::new(dstamp, depth_frame.clone()),
                    height: dh,
                    width: dw,
                    encoding: "16UC1".into(),
                    is_bigendian: 0,
                    step: dw * 2,
                    data,
                },
            )?;
            ctx.publish(
                depth_info_topic,
                dtimes,
                &convert::camera_info(&depth_info, dstamp, &depth_frame),
            )?;
        }
        Ok((timing, frame.state))
    }
}

/// How a machine stamping this way stamps a frame of `timing`: the header stamp and the
/// sample's times.
fn stamp_of(
    stamping: Stamping,
    timing: &FrameTiming,
    ctx: &DeviceContext<'_>,
) -> (i64, SampleTimes) {
    let device_ns = timing.device_timestamp_ns;
    match stamping {
        Stamping::DeviceClock => (device_ns, SampleTimes::device(device_ns)),
        Stamping::LtcLocked => (
            timing.mid_exposure_ltc_ns,
            SampleTimes::device(device_ns).with_log_time(timing.mid_exposure_ltc_ns),
        ),
        Stamping::LtcMapped => {
            let log = ctx.to_ltc_ns(device_ns);
            (log, SampleTimes::device(device_ns).with_log_time(log))
        }
    }
}
