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

/// The cameras of one machine with their renderer.
pub(super) struct Cameras {
    cameras: Vec<(Camera, CameraTopics)>,
    renderer: LabRenderer,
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

impl Cameras {
    /// The cameras of `device` in the document's rig.
    pub(super) fn new(
        doc: &SessionDocument,
        worlds: &[World],
        device: DeviceKind,
        stamping: Stamping,
    ) -> Result<Self> {
        let first = worlds.first().ok_or_else(|| RecorderError::Device {
            device: device.to_string(),
            reason: "the session has no sequence".into(),
        })?;
        // The renderer holds the whole rig, so every machine's frames carry the same noise
        // whichever cameras it renders.
        let renderer = LabRenderer::new(
            doc.rig.clone(),
            first.layout(),
            first.template(),
            doc.plan.render_config()?,
        )?;
        let cameras: Vec<(Camera, CameraTopics)> = doc
            .cameras_of(device)
            .into_iter()
            .map(|c| {
                let t = topics::camera(c.id);
                (c, t)
            })
            .collect();
        let mut renderer = renderer;
        // A fixed camera's first frame ray-casts its static background through the lens model
        // (hundreds of ms for a Kinect): do it now, before streaming starts, so the first frames
        // are not late. The renderer keeps nothing of a frame but caches, so what it renders
        // later is unchanged.
        for (cam, _) in &cameras {
            if first.frame_count(cam.id) > 0 {
                renderer.capture(first, cam.id, 0)?;
            }
        }
        Ok(Self {
            cameras,
            renderer,
            stamping,
            device,
        })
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

    /// Renders and publishes frame `index` of the camera in slot `c` (colour, its calibration,
    /// and depth with its calibration where the camera has depth); returns the colour timing and
    /// the world at mid-exposure.
    pub(super) fn publish_frame(
        &mut self,
        world: &World,
        c: usize,
        index: u64,
        ctx: &mut DeviceContext<'_>,
    ) -> Result<(FrameTiming, WorldState)> {
        let (cam, t) = &self.cameras[c];
        let id = cam.id;
        let device = self.device;
        let stamping = self.stamping;
        // Colour and depth in one call: a D405's two images come from one render of its imager.
        let capture = self.renderer.capture(world, id, index)?;
        let timing = capture.color_timing;
        let (stamp, times) = stamp_of(stamping, &timing, ctx);
        let frame_name = id.color_frame();
        let color = capture.frame.color.ok_or_else(|| RecorderError::Device {
            device: device.to_string(),
            reason: format!("{id} rendered no colour"),
        })?;
        let (w, h) = (color.intrinsics.width, color.intrinsics.height);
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
                    data: color.rgb8.to_vec(),
                },
            )?,
            ColorTopic::Jpeg(topic) => {
                let mut jpeg = Vec::with_capacity(color.rgb8.len() / 8);
                flexrec_sim::camera::encode_onboard_jpeg(color.rgb8, w, h, &mut jpeg).map_err(
                    |e| RecorderError::Jpeg {
                        topic: topic.name().to_string(),
                        reason: e.to_string(),
                    },
                )?;
                ctx.publish(
                    topic,
                    times,
                    &CompressedImage {
                        header,
                        format: "jpeg".into(),
                        data: jpeg,
                    },
                )?;
            }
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
            let (Some(dt), Some(depth)) = (capture.depth_timing, capture.frame.depth) else {
                return Err(RecorderError::Device {
                    device: device.to_string(),
                    reason: format!("{id} rendered no depth"),
                });
            };
            let (dstamp, dtimes) = stamp_of(stamping, &dt, ctx);
            let depth_frame = id.depth_frame();
            let (dw, dh) = (depth_info.width, depth_info.height);
            let data = depth.le_bytes();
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
        Ok((timing, capture.state))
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
