//! The default rerun layout of a replayed session: a 3D scene framed on the object, the camera
//! views, and the plots the file has data for.
//!
//! The layout is predicted from what precedes the first message (the channels and
//! `calibration.json`; flexrec writes both before the data), so the viewer shows it while the
//! data streams in. The 3D view leaves out the depth images (they stay in their camera views;
//! in 3D rerun would draw each as a colormapped depth cloud over the coloured point clouds) and
//! its eye looks at the object's rest pose from the side of the first Kinect. A file or replay
//! with a plugin's meshes (`/plugins/<plugin>/mesh`, the reconstruction coloured by its
//! distance to the ground truth) gets a second 3D view beside the scene, with the same eye:
//! the prediction there, the ground truth in the scene.

use crate::{ReplayError, Result};
use flexrec_schemas::topics::{self, ColorTopic};
use rerun::blueprint::components::PanelState;
use rerun::blueprint::{
    Blueprint, BlueprintActivation, BlueprintPanel, ContainerLike, Grid, Horizontal,
    SelectionPanel, Spatial2DView, Spatial3DView, TimePanel, TimeSeriesView, Vertical,
};

/// Where the 3D eye is and what it looks at, world frame, metres.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Eye {
    /// Eye position.
    pub position: [f32; 3],
    /// The point it looks at (and orbits).
    pub target: [f32; 3],
}

/// What the layout shows.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Layout {
    /// Image entities (`…/<frame>/image`), one camera view each, in rig order.
    pub images: Vec<String>,
    /// The robot plots (force, torque, contact).
    pub robot: bool,
    /// The plugins' plot view.
    pub plugins: bool,
    /// The alignment residual plot.
    pub alignment: bool,
    /// The plugins' meshes in a 3D view of their own, beside the scene.
    pub plugin_meshes: bool,
    /// The 3D eye, when the calibration places the object.
    pub eye: Option<Eye>,
}

fn rerun_err(e: impl std::fmt::Display) -> ReplayError {
    ReplayError::Rerun(e.to_string())
}

fn vec3(v: &serde_json::Value) -> Option<[f64; 3]> {
    let a = v.as_array()?;
    match a.as_slice() {
        [x, y, z] => Some([x.as_f64()?, y.as_f64()?, z.as_f64()?]),
        _ => None,
    }
}

impl Layout {
    /// The layout of a file with channels `topics` and calibration `calibration`.
    pub fn predict<'a>(
        topics: impl IntoIterator<Item = &'a str> + Clone,
        calibration: &serde_json::Value,
    ) -> Self {
        let has = |name: &str| topics.clone().into_iter().any(|t| t == name);
        let mut images = Vec::new();
        for id in flexrec_schemas::lab::CameraId::ALL {
            let t = topics::camera(id);
            let parent = calibration
                .pointer(&format!("/cameras/{}/parent_frame", id.as_str()))
                .and_then(|p| p.as_str())
                .unwrap_or(flexrec_schemas::lab::WORLD_FRAME);
            let prefix = if parent == flexrec_schemas::lab::WORLD_FRAME {
                String::from("world")
            } else {
                format!("world/{parent}")
            };
            let color = match &t.color {
                ColorTopic::Jpeg(d) => d.name().to_string(),
                ColorTopic::Raw(d) => d.name().to_string(),
            };
            if has(&color) {
                images.push(format!("{prefix}/{}/image", id.color_frame()));
            }
            if let Some(d) = &t.depth
                && has(d.name())
            {
                images.push(format!("{prefix}/{}/image", id.depth_frame()));
            }
        }
        Self {
            images,
            robot: has(topics::robot::WRENCH.name()) || has(topics::robot::CONTACT.name()),
            plugins: topics
                .clone()
                .into_iter()
                .any(|t| t.starts_with("/plugins/") && t.ends_with("/scalars")),
            alignment: has(topics::ALIGNMENT_RESIDUALS.name()),
            plugin_meshes: topics
                .clone()
                .into_iter()
                .any(|t| t.starts_with("/plugins/") && t.ends_with("/mesh")),
            eye: Self::eye(calibration),
        }
    }

    /// The eye: at the object's rest pose (raised by half its height), seen from the side of
    /// `kinect_0` at 35 degrees elevation, far enough to show the object's workspace.
    pub fn eye(calibration: &serde_json::Value) -> Option<Eye> {
        let rest = vec3(calibration.pointer("/object/rest_pose/translation")?)?;
        let size = calibration
            .pointer("/object/size_m")
            .and_then(vec3)
            .unwrap_or([0.25, 0.25, 0.25]);
        let target = [rest[0], rest[1], rest[2] + size[2] * 0.5];
        let (mut ux, mut uy) = calibration
            .pointer("/cameras/kinect_0/color/pose/translation")
            .and_then(vec3)
            .map(|k| (k[0] - rest[0], k[1] - rest[1]))
            .unwrap_or((1.0, -1.0));
        let norm = (ux * ux + uy * uy).sqrt();
        if norm < 1e-6 {
            (ux, uy) = (1.0, -1.0);
        }
        let norm = (ux * ux + uy * uy).sqrt();
        let reach = (size[0].max(size[1]).max(size[2]) * 4.0).max(0.8);
        let (c, s) = (35f64.to_radians().cos(), 35f64.to_radians().sin());
        let position = [
            target[0] + reach * c * ux / norm,
            target[1] + reach * c * uy / norm,
            target[2] + reach * s,
        ];
        Some(Eye {
            position: position.map(|v| v as f32),
            target: target.map(|v| v as f32),
        })
    }

    /// Whether this layout already shows everything `seen` does.
    pub fn covers(&self, seen: &Layout) -> bool {
        seen.images.iter().all(|i| self.images.contains(i))
            && (self.robot || !seen.robot)
            && (self.plugins || !seen.plugins)
            && (self.alignment || !seen.alignment)
            && (self.plugin_meshes || !seen.plugin_meshes)
    }

    /// Sends the layout to `rec` as its blueprint.
    pub fn send(&self, rec: &rerun::RecordingStream) -> Result<()> {
        let camera_views: Vec<ContainerLike> = self
            .images
            .iter()
            .map(|entity| {
                let name = entity.rsplit('/').nth(1).unwrap_or(entity).to_string();
                Spatial2DView::new(name).with_origin(entity.as_str()).into()
            })
            .collect();
        let mut plot_views: Vec<ContainerLike> = Vec::new();
        if self.robot {
            plot_views.extend([
                TimeSeriesView::new("force (N)")
                    .with_origin("plots/force")
                    .into(),
                TimeSeriesView::new("torque (N m)")
                    .with_origin("plots/torque")
                    .into(),
                TimeSeriesView::new("contact normal force (N)")
                    .with_origin("plots/contact")
                    .into(),
            ]);
        }
        if self.alignment {
            plot_views.push(
                TimeSeriesView::new("alignment residual (ms)")
                    .with_origin("plots/alignment")
                    .into(),
            );
        }
        if self.plugins {
            plot_views.push(TimeSeriesView::new("plugins").with_origin("plugins").into());
        }
        // Depth images stay in their camera views; the plugins' meshes go to their own view.
        let world = flexrec_schemas::lab::WORLD_FRAME;
        let contents: Vec<String> = std::iter::once("+ $origin/**".to_string())
            .chain(
                self.images
                    .iter()
                    .filter(|e| e.contains("_depth_optical/"))
                    .map(|e| format!("- /{e}")),
            )
            .chain(self.plugin_meshes.then(|| format!("- /{world}/plugins/**")))
            .collect();
        let scene_view = Spatial3DView::new(if self.plugin_meshes {
            "scene (ground truth)"
        } else {
            "scene"
        })
        .with_origin(world)
        .with_contents(contents);
        let mut top: Vec<ContainerLike> = vec![scene_view.into()];
        if self.plugin_meshes {
            top.push(
                Spatial3DView::new("reconstruction (green: on the ground truth, red: 10 mm off)")
                    .with_origin(world)
                    .with_contents([format!("+ /{world}/plugins/**")])
                    .into(),
            );
        }
        let views_3d: Vec<_> = top
            .iter()
            .filter_map(|v| match v {
                ContainerLike::View(v) => Some(v.blueprint_path()),
                _ => None,
            })
            .collect();
        let top: ContainerLike = if top.len() == 1 {
            top.remove(0)
        } else {
            Horizontal::new(top).into()
        };
        let left = if plot_views.is_empty() {
            Vertical::new([top])
        } else {
            Vertical::new([top, ContainerLike::from(Grid::new(plot_views))])
                .with_row_shares([0.62, 0.38])
        };
        let root = Horizontal::new([ContainerLike::from(left), Grid::new(camera_views).into()])
            .with_column_shares([0.55, 0.45]);
        // The views get the window: the blueprint and selection panels start collapsed (a
        // click opens them).
        let blueprint = Blueprint::new(root)
            .with_blueprint_panel(BlueprintPanel::new().with_state(PanelState::Collapsed))
            .with_selection_panel(SelectionPanel::new().with_state(PanelState::Collapsed))
            .with_time_panel(
                TimePanel::new()
                    .with_timeline(crate::inspect::SESSION_TIMELINE)
                    .with_state(PanelState::Expanded),
            );
        let Some(eye) = self.eye else {
            return blueprint
                .send(rec, BlueprintActivation::default())
                .map_err(rerun_err);
        };
        // The SDK's 3D view has no eye setter: the blueprint's messages are built on a memory
        // stream, the eye is logged into the same blueprint store at the view's property path,
        // and both go out as one blueprint.
        let app_id = rec
            .store_info()
            .map(|i| i.application_id().clone())
            .unwrap_or_else(|| "flexrec".into());
        let (mem, storage) = rerun::RecordingStreamBuilder::new(app_id.clone())
            .memory()
            .map_err(rerun_err)?;
        blueprint
            .send(&mem, BlueprintActivation::default())
            .map_err(rerun_err)?;
        mem.flush_blocking().map_err(rerun_err)?;
        let mut msgs = Vec::new();
        let mut activation = None;
        let mut blueprint_id = None;
        for msg in storage.take() {
            match msg {
                re_log_types::LogMsg::BlueprintActivationCommand(cmd) => activation = Some(cmd),
                m if m.store_id().is_blueprint() => {
                    blueprint_id.get_or_insert_with(|| m.store_id().clone());
                    msgs.push(m);
                }
                _ => {}
            }
        }
        let (Some(activation), Some(blueprint_id)) = (activation, blueprint_id) else {
            return Err(ReplayError::Rerun(
                "the blueprint produced no activation".into(),
            ));
        };
        let (eye_stream, eye_storage) = rerun::RecordingStreamBuilder::new(app_id)
            .recording_id(blueprint_id.recording_id().clone())
            .blueprint()
            .memory()
            .map_err(rerun_err)?;
        eye_stream.set_time_sequence("blueprint", 0);
        for view_path in &views_3d {
            eye_stream
                .log(
                    format!("{view_path}/EyeControls3D"),
                    &rerun::external::re_sdk_types::blueprint::archetypes::EyeControls3D::new()
                        .with_position(eye.position)
                        .with_look_target(eye.target)
                        .with_eye_up([0.0, 0.0, 1.0]),
                )
                .map_err(rerun_err)?;
        }
        eye_stream.flush_blocking().map_err(rerun_err)?;
        msgs.extend(eye_storage.take().into_iter().filter(|m| {
            m.store_id() == &blueprint_id && matches!(m, re_log_types::LogMsg::ArrowMsg(..))
        }));
        rec.send_blueprint(msgs, activation);
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_layout_follows_the_channels_and_the_eye_the_object() {
        let calibration = serde_json::json!({
            "cameras": {
                "kinect_0": {"parent_frame": "world", "color": {"pose": {"translation": [1.5, 0.0, 1.0]}}},
                "d405_0": {"parent_frame": "ee"},
            },
            "object": {"rest_pose": {"translation": [0.5, 0.0, 0.0]}, "size_m": [0.2, 0.2, 0.1]},
        });
        let topics = [
            "/kinect_0/rgb/image_raw/compressed",
            "/kinect_0/depth/image_raw",
            "/d405_0/color/image_raw",
            "/mvs/mesh",
        ];
        let l = Layout::predict(topics.iter().copied(), &calibration);
        assert_eq!(
            l.images,
            [
                "world/kinect_0_color_optical/image",
                "world/kinect_0_depth_optical/image",
                "world/ee/d405_0_color_optical/image"
            ]
        );
        assert!(!l.robot && !l.plugins && !l.alignment && !l.plugin_meshes);
        let eye = l.eye.expect("an eye");
        assert_eq!(eye.target, [0.5, 0.0, 0.05]);
        // Towards kinect_0 (+x), 0.8 m away, raised.
        assert!(eye.position[0] > 1.1 && eye.position[1].abs() < 1e-6 && eye.position[2] > 0.4);
        let mut seen = l.clone();
        seen.robot = true;
        assert!(!l.covers(&seen));
        assert!(l.covers(&Layout::default()));
        assert_eq!(Layout::eye(&serde_json::json!({})), None);
        // A file with a plugin's mesh and scalars (`flexrec replay --plugin recon --out`): its
        // 3D view and its plots.
        let with_plugin = topics
            .iter()
            .copied()
            .chain(["/plugins/recon/mesh", "/plugins/recon/scalars"]);
        let p = Layout::predict(with_plugin, &calibration);
        assert!(p.plugin_meshes && p.plugins);
        assert!(!l.covers(&p) && p.covers(&l));
    }
}
