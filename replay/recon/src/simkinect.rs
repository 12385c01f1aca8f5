//! Kinect clouds of a simulated world without recording it: what `flexrec dataset sim
//! --kinect-points` writes.
//!
//! A recorded session's Kinect PC renders each Kinect's depth with the simulator's
//! [`LabRenderer`] (the session's rig, render seed and noise model), publishes it as a `16UC1`
//! image, and the export ([`crate::export`]) deprojects the image nearest in time to each
//! capture-system frame with the calibration the recording carries, fuses both Kinects, crops to
//! the workspace and resamples ([`crate::input::kinect_cloud`]). [`SimKinects`] does the same
//! without a recording: the rig and `calibration.json` of a session planned for the world
//! ([`flexrec_recorder::document::calibration`], parsed by [`Calibration::parse`]), the depth
//! frame of each Kinect whose mid-exposure is nearest the frame instant, rendered by the same
//! renderer over that frame's exposure of the world at its mid-exposure, deprojected and fused by
//! the same code. Only the two Kinects' depth views are rendered (their slots keep the rig's
//! order, so the per-frame noise is keyed exactly as in a recording).
//!
//! Clocks: every instant is LTC nanoseconds (`ltc_time_ns`), the aligned recording's log time.

use crate::input::{Calibration, CloudOptions, DepthCamera, KinectCloud, fused_cloud};
use crate::mesh::{Aabb, Mesh};
use crate::{ReconError, Result};
use flexrec_recorder::plan::SessionPlan;
use flexrec_recorder::sim::clock::StreamKind;
use flexrec_recorder::sim::render::LabRenderer;
use flexrec_recorder::sim::{CameraId, World};
use flexrec_schemas::sensor_msgs::Image;
use flexrec_schemas::std_msgs::Header;
use nalgebra::Point3;

/// Both Kinects of a simulated session, ready to make the fused cloud of any frame instant.
#[derive(Debug)]
pub struct SimKinects {
    renderer: LabRenderer,
    calibration: Calibration,
    workspace: Aabb,
    cloud: CloudOptions,
    /// The fused points of the last frame (reused).
    points: Vec<Point3<f64>>,
}

fn sim_err(what: &str) -> impl Fn(flexrec_recorder::sim::SimError) -> ReconError + '_ {
    move |e| ReconError::Input {
        what: what.to_string(),
        reason: e.to_string(),
    }
}

impl SimKinects {
    /// The Kinects of a session planned as `plan` (filled: the render seed and the rig are the
    /// plan's) observing `world`, whose template in the world is `template_world` (it sets the
    /// workspace box as the export's does).
    pub fn new(
        plan: &SessionPlan,
        world: &World,
        template_world: &Mesh,
        cloud: CloudOptions,
    ) -> Result<Self> {
        let rig = plan.rig(std::slice::from_ref(world))?;
        let json =
            flexrec_recorder::document::calibration(&rig, world, &plan.screen_timing()?.params());
        let calibration = Calibration::parse(&serde_json::to_vec(&json).unwrap_or_default())?;
        let what = format!("the Kinects of simulated {}", world.object().name);
        if calibration.kinect_depth.is_empty() {
            return Err(ReconError::Input {
                what,
                reason: "the rig has no Kinect".into(),
            });
        }
        // The renderer keys each frame's noise by the camera's slot: keep the rig's order up to
        // the last Kinect (the Kinects come first in the default rig, so nothing else renders).
        let last = rig
            .iter()
            .rposition(|c| c.id.is_kinect())
            .unwrap_or_default();
        let mut cameras = rig;
        cameras.truncate(last + 1);
        if let Some(c) = cameras.iter().find(|c| !c.id.is_kinect()) {
            return Err(ReconError::Input {
                what,
                reason: format!(
                    "camera {} comes before a Kinect in the rig; only Kinects are rendered",
                    c.id
                ),
            });
        }
        let renderer = LabRenderer::new(
            cameras,
            world.layout(),
            world.template(),
            plan.render_config()?,
        )
        .map_err(sim_err(&what))?;
        Ok(Self {
            renderer,
            workspace: cloud.workspace(template_world),
            calibration,
            cloud,
            points: Vec::new(),
        })
    }

    /// The calibration a recording of this session would carry.
    pub fn calibration(&self) -> &Calibration {
        &self.calibration
    }

    /// The workspace box the clouds are cropped to.
    pub fn workspace(&self) -> &Aabb {
        &self.workspace
    }

    /// The depth frame of `camera` whose mid-exposure lies nearest `ltc_time_ns`, if one lies
    /// within the cloud options' largest skew.
    fn nearest_depth_frame(
        world: &World,
        camera: CameraId,
        ltc_time_ns: i64,
        max_skew_ns: u64,
    ) -> Result<Option<flexrec_recorder::sim::clock::FrameTiming>> {
        let what = format!("{camera} depth of simulated {}", world.object().name);
        let count = world.frame_count(camera);
        if count == 0 {
            return Ok(None);
        }
        let timing = |i: u64| {
            world
                .frame_timing(camera, StreamKind::Depth, i)
                .map_err(sim_err(&what))
        };
        let first = timing(0)?.mid_exposure_ltc_ns;
        let period_ns = 1e9 / f64::from(world.clocks().fps(camera));
        let guess = ((ltc_time_ns - first) as f64 / period_ns).round();
        let guess = guess.clamp(0.0, (count - 1) as f64) as u64;
        let mut best: Option<flexrec_recorder::sim::clock::FrameTiming> = None;
        for i in guess.saturating_sub(1)..=(guess + 1).min(count - 1) {
            let t = timing(i)?;
            if best.is_none_or(|b| {
                t.mid_exposure_ltc_ns.abs_diff(ltc_time_ns)
                    < b.mid_exposure_ltc_ns.abs_diff(ltc_time_ns)
            }) {
                best = Some(t);
            }
        }
        Ok(best.filter(|b| b.mid_exposure_ltc_ns.abs_diff(ltc_time_ns) <= max_skew_ns))
    }

    /// The fused Kinect cloud at LTC instant `ltc_time_ns` of `world` (one of the planned
    /// session's worlds), resampled with `seed` as [`crate::input::kinect_cloud`] resamples a
    /// replayed frame's.
    pub fn cloud_at(&mut self, world: &World, ltc_time_ns: i64, seed: u64) -> Result<KinectCloud> {
        self.points.clear();
        let cameras: Vec<DepthCamera> = self.calibration.kinect_depth.clone();
        for cam in &cameras {
            let Some(timing) =
                Self::nearest_depth_frame(world, cam.camera, ltc_time_ns, self.cloud.max_skew())?
            else {
                continue;
            };
            let what = format!("{} of simulated {}", cam.topic, world.object().name);
            let state = world.state_at(timing.mid_exposure_ltc_ns);
            let frame = self
                .renderer
                .render_stream(
                    cam.camera,
                    StreamKind::Depth,
                    &state,
                    timing.exposure_start_ltc_ns,
                    timing.exposure_end_ltc_ns,
                )
                .map_err(sim_err(&what))?;
            let depth = frame.depth.ok_or_else(|| ReconError::Input {
                what: what.clone(),
                reason: "the renderer made no depth image".into(),
            })?;
            // The image as the Kinect PC publishes it.
            let image = Image {
                header: Header::new(timing.mid_exposure_ltc_ns, cam.camera.depth_frame()),
                height: depth.intrinsics.height,
                width: depth.intrinsics.width,
                encoding: "16UC1".into(),
                is_bigendian: 0,
                step: depth.intrinsics.width * 2,
                data: depth.le_bytes(),
            };
            cam.deproject_into(&image, &self.workspace, &mut self.points)?;
        }
        Ok(fused_cloud(
            &self.points,
            &self.workspace,
            &self.cloud,
            seed,
        ))
    }
}
