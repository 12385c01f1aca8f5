//! The static lab layout: table plane, object rest pose, sync screen and camera placement hints.
//!
//! World frame: metres, right-handed, `z` up. The origin lies on the table top directly under the
//! object's rest position, so the table plane is `z = 0`. Camera poses follow the OpenCV
//! convention (camera `x` right, `y` down, `z` along the optical axis) and are given as
//! `world_from_camera` isometries.

use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

/// The six cameras, named by the lab's catalogue.
pub use flexrec_schemas::lab::CameraId;

/// The table: an infinite horizontal support plane for rendering and physics, plus a finite
/// top for drawing.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TablePlane {
    /// Height of the table top in the world frame, metres (the world origin is on it: 0.0).
    pub top_z_m: f64,
    /// Height of the table top above the lab floor, metres (informational; for drawing legs/floor).
    pub height_above_floor_m: f64,
    /// Extent of the drawn table top along world `x`, metres, centred on the origin.
    pub size_x_m: f64,
    /// Extent of the drawn table top along world `y`, metres, centred on the origin.
    pub size_y_m: f64,
}

/// The sync screen showing the running LTC timecode: a flat rectangle.
///
/// Screen frame: origin at the rectangle's centre, local `x` along the width (left to right as
/// seen by a viewer facing the screen), local `y` along the height pointing *down* (image-like),
/// local `z` is the normal pointing *into* the screen, away from the viewers. So a viewer sees the
/// face of the screen at local `z < 0`, and pixel `(u, v)` of the displayed image maps to local
/// `((u / W - 0.5) * width_m, (v / H - 0.5) * height_m, 0)`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ScreenPlacement {
    /// `world_from_screen`.
    pub pose: Isometry3<f64>,
    /// Visible width, metres.
    pub width_m: f64,
    /// Visible height, metres.
    pub height_m: f64,
}

impl ScreenPlacement {
    /// World position of the screen centre.
    pub fn center_world(&self) -> Point3<f64> {
        self.pose * Point3::origin()
    }

    /// Outward-facing unit normal in the world frame (toward the viewers).
    pub fn facing_normal_world(&self) -> Vector3<f64> {
        self.pose.rotation * -Vector3::z()
    }

    /// The four corners in the world frame: top-left, top-right, bottom-right, bottom-left as
    /// seen by a viewer.
    pub fn corners_world(&self) -> [Point3<f64>; 4] {
        let (hw, hh) = (0.5 * self.width_m, 0.5 * self.height_m);
        [(-hw, -hh), (hw, -hh), (hw, hh), (-hw, hh)]
            .map(|(x, y)| self.pose * Point3::new(x, y, 0.0))
    }
}

/// A suggested placement of one camera, for the renderer.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CameraPlacementHint {
    /// Which camera.
    pub camera: CameraId,
    /// `world_from_camera`, OpenCV convention (x right, y down, z forward). For the D405s this is
    /// the pose at the robot's home position; at run time they ride on the end effector
    /// (`WorldState::robot.ee_pose * d405_mount`).
    pub world_from_camera: Isometry3<f64>,
    /// The point the camera was aimed at, world frame.
    pub look_at_world: Point3<f64>,
    /// Horizontal field of view the placement was designed for, degrees.
    pub horizontal_fov_deg: f64,
}

/// The static layout of the lab.
#[derive(Debug, Clone, PartialEq)]
pub struct SceneLayout {
    /// The table top (plane `z = top_z_m`).
    pub table: TablePlane,
    /// `world_from_object` of the object template frame at rest (template frame: base on `z = 0`,
    /// bounding box centred on the `z` axis).
    pub object_rest_pose: Isometry3<f64>,
    /// The sync screen.
    pub screen: ScreenPlacement,
    /// Suggested placements of the six cameras (in [`CameraId::ALL`] order).
    pub cameras: Vec<CameraPlacementHint>,
    /// `ee_from_camera` of the two D405s on the end-effector mount (index 0 and 1), OpenCV convention.
    pub d405_mount: [Isometry3<f64>; 2],
}

/// `world_from_camera` for a camera at `eye` looking at `target`, OpenCV axes, world `z` up.
pub fn look_at_opencv(eye: Point3<f64>, target: Point3<f64>) -> Isometry3<f64> {
    // face_towards maps local +z to the view direction and local +y to (approximately) `up`;
    // OpenCV wants +y down, so ask for world -z as "up".
    Isometry3::face_towards(&eye, &target, &-Vector3::z())
}

impl Default for SceneLayout {
    /// The default lab: object at the origin, screen 0.45 m behind it (+y) facing the cameras,
    /// Kinects on opposing sides (±x) in front, capture-system cameras in front and above.
    fn default() -> Self {
        let table = TablePlane {
            top_z_m: 0.0,
            height_above_floor_m: 0.75,
            size_x_m: 1.6,
            size_y_m: 1.2,
        };
        // Screen: centre 0.45 m behind the object, 0.26 m above the table, facing -y (the
        // viewers), tilted back by 10 degrees so the elevated cameras see it more frontally.
        let (width_m, height_m) = (0.30, 0.17);
        let screen_center = Point3::new(0.0, 0.45, 0.26);
        // Screen local axes in world: x = +x_world, y(down) = -z_world, z(into screen) = +y_world,
        // then tilt about the screen x axis.
        let base =
            UnitQuaternion::from_basis_unchecked(&[Vector3::x(), -Vector3::z(), Vector3::y()]);
        let tilt = UnitQuaternion::from_axis_angle(&Vector3::x_axis(), -10f64.to_radians());
        let screen_pose =
            Isometry3::from_parts(Translation3::from(screen_center.coords), tilt * base);
        let screen = ScreenPlacement {
            pose: screen_pose,
            width_m,
            height_m,
        };

        let scene_target = Point3::new(0.0, 0.12, 0.12);
        let hint = |camera, eye: Point3<f64>, target: Point3<f64>, fov| CameraPlacementHint {
            camera,
            world_from_camera: look_at_opencv(eye, target),
            look_at_world: target,
            horizontal_fov_deg: fov,
        };
        // D405s: mounted on the tool, either side of the stick, looking along the tool z axis
        // (toward the poke) with a slight convergence.
        let d405_mount = [
            Isometry3::from_parts(
                Translation3::new(0.06, 0.0, 0.02),
                UnitQuaternion::from_axis_angle(&Vector3::y_axis(), -12f64.to_radians()),
            ),
            Isometry3::from_parts(
                Translation3::new(-0.06, 0.0, 0.02),
                UnitQuaternion::from_axis_angle(&Vector3::y_axis(), 12f64.to_radians()),
            ),
        ];
        let home_ee = crate::robot::home_ee_pose();
        let d405_hint = |camera, i: usize| {
            let pose = home_ee * d405_mount[i];
            CameraPlacementHint {
                camera,
                world_from_camera: pose,
                look_at_world: pose * Point3::new(0.0, 0.0, 0.3),
                horizontal_fov_deg: 87.0,
            }
        };
        let cameras = vec![
            hint(
                CameraId::Kinect0,
                Point3::new(0.95, -0.55, 0.55),
                scene_target,
                90.0,
            ),
            hint(
                CameraId::Kinect1,
                Point3::new(-0.95, -0.55, 0.55),
                scene_target,
                90.0,
            ),
            d405_hint(CameraId::D405_0, 0),
            d405_hint(CameraId::D405_1, 1),
            hint(
                CameraId::Mvs0,
                Point3::new(0.40, -1.50, 0.90),
                scene_target,
                60.0,
            ),
            hint(
                CameraId::Mvs1,
                Point3::new(-0.40, -1.50, 0.90),
                scene_target,
                60.0,
            ),
        ];
        SceneLayout {
            table,
            object_rest_pose: Isometry3::identity(),
            screen,
            cameras,
            d405_mount,
        }
    }
}

impl SceneLayout {
    /// The placement hint of one camera.
    pub fn camera_hint(&self, camera: CameraId) -> Option<&CameraPlacementHint> {
        self.cameras.iter().find(|h| h.camera == camera)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn screen_faces_the_static_cameras_and_is_in_their_view() {
        let s = SceneLayout::default();
        let n = s.screen.facing_normal_world();
        for c in [
            CameraId::Kinect0,
            CameraId::Kinect1,
            CameraId::Mvs0,
            CameraId::Mvs1,
        ] {
            let h = s.camera_hint(c).unwrap();
            let eye = h.world_from_camera * Point3::origin();
            // The camera is on the viewing side of the screen, at most 60 degrees off its normal.
            let to_cam = (eye - s.screen.center_world()).normalize();
            assert!(
                to_cam.dot(&n) > 0.5,
                "{c}: screen seen at {:.0} deg",
                to_cam.dot(&n).acos().to_degrees()
            );
            // Every screen corner projects in front of the camera inside the designed field of view.
            for corner in s.screen.corners_world() {
                let p = h.world_from_camera.inverse() * corner;
                assert!(p.z > 0.0);
                let half = (h.horizontal_fov_deg * 0.5).to_radians().tan();
                assert!(
                    (p.x / p.z).abs() < half,
                    "{c}: corner outside horizontal fov"
                );
                assert!(
                    (p.y / p.z).abs() < half * 9.0 / 16.0,
                    "{c}: corner outside vertical fov"
                );
            }
        }
    }

    #[test]
    fn opencv_look_at_has_y_down() {
        let pose = look_at_opencv(Point3::new(1.0, 0.0, 0.5), Point3::origin());
        let y_world = pose.rotation * Vector3::y();
        assert!(y_world.z < 0.0);
        let z_world = pose.rotation * Vector3::z();
        assert!(
            (z_world - (Point3::origin() - Point3::new(1.0, 0.0, 0.5)).normalize()).norm() < 1e-12
        );
    }
}
