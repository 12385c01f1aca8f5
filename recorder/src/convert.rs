//! From the simulated lab's values to the ROS messages the devices publish.

use flexrec_schemas::geometry_msgs::{
    Point, Pose, Quaternion, Transform, TransformStamped, Vector3,
};
use flexrec_schemas::sensor_msgs::{CameraInfo, RegionOfInterest};
use flexrec_schemas::std_msgs::Header;
use nalgebra::{Isometry3, Point3, Vector3 as NVector3};

/// A nalgebra point as a ROS point.
pub fn point(p: &Point3<f64>) -> Point {
    Point {
        x: p.x,
        y: p.y,
        z: p.z,
    }
}

/// A nalgebra vector as a ROS vector.
pub fn vector(v: &NVector3<f64>) -> Vector3 {
    Vector3 {
        x: v.x,
        y: v.y,
        z: v.z,
    }
}

/// A nalgebra isometry as a ROS pose.
pub fn pose(iso: &Isometry3<f64>) -> Pose {
    let q = iso.rotation.quaternion();
    Pose {
        position: Point {
            x: iso.translation.x,
            y: iso.translation.y,
            z: iso.translation.z,
        },
        orientation: Quaternion {
            x: q.i,
            y: q.j,
            z: q.k,
            w: q.w,
        },
    }
}

/// A nalgebra isometry `parent_from_child` as a ROS transform.
pub fn transform(
    stamp_ns: i64,
    parent: &str,
    child: &str,
    iso: &Isometry3<f64>,
) -> TransformStamped {
    let p = pose(iso);
    TransformStamped {
        header: Header::new(stamp_ns, parent),
        child_frame_id: child.to_string(),
        transform: Transform {
            translation: Vector3 {
                x: p.position.x,
                y: p.position.y,
                z: p.position.z,
            },
            rotation: p.orientation,
        },
    }
}

/// The simulated lab's calibration as `sensor_msgs/CameraInfo`.
pub fn camera_info(
    info: &flexrec_sim::camera::CameraInfo,
    stamp_ns: i64,
    frame: &str,
) -> CameraInfo {
    CameraInfo {
        header: Header::new(stamp_ns, frame),
        height: info.height,
        width: info.width,
        distortion_model: info.distortion_model.clone(),
        d: info.d.clone(),
        k: info.k,
        r: info.r,
        p: info.p,
        binning_x: 0,
        binning_y: 0,
        roi: RegionOfInterest::default(),
    }
}
