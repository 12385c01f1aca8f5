//! flexrec's meshes as Foxglove draws them: a `foxglove.SceneUpdate` with one entity holding a
//! triangle list (indexed, per-vertex colours where the mesh has them).

use flexrec_schemas::flexrec_msgs::TriangleMesh;
use foxglove::messages::{
    Color, Point3, Pose, Quaternion, SceneEntity, SceneUpdate, Timestamp, TriangleListPrimitive,
    Vector3,
};

/// The colour of a mesh without vertex colours (light grey, opaque).
const MESH_COLOR: Color = Color {
    r: 0.75,
    g: 0.75,
    b: 0.78,
    a: 1.0,
};

/// The template's colour (translucent blue: the undeformed shape under the live one).
const TEMPLATE_COLOR: Color = Color {
    r: 0.35,
    g: 0.55,
    b: 0.95,
    a: 0.5,
};

/// A pose: translation (m) and rotation (x, y, z, w).
pub type RawPose = ([f64; 3], [f64; 4]);

fn pose((t, q): RawPose) -> Pose {
    Pose {
        position: Some(Vector3 {
            x: t[0],
            y: t[1],
            z: t[2],
        }),
        orientation: Some(Quaternion {
            x: q[0],
            y: q[1],
            z: q[2],
            w: q[3],
        }),
    }
}

const IDENTITY: RawPose = ([0.0; 3], [0.0, 0.0, 0.0, 1.0]);

fn timestamp(ns: u64) -> Timestamp {
    Timestamp::new(
        (ns / 1_000_000_000).min(u32::MAX as u64) as u32,
        (ns % 1_000_000_000) as u32,
    )
}

/// Checks a mesh's indices and colours against its vertices.
fn check(vertices: usize, triangles: &[u32], colors: usize) -> Result<(), String> {
    if !triangles.len().is_multiple_of(3) {
        return Err(format!(
            "{} triangle indices, not a multiple of 3",
            triangles.len()
        ));
    }
    if let Some(bad) = triangles.iter().find(|i| **i as usize >= vertices) {
        return Err(format!(
            "triangle index {bad} out of range ({vertices} vertices)"
        ));
    }
    if colors != 0 && colors != 3 * vertices {
        return Err(format!(
            "{colors} colour bytes for {vertices} vertices (expected 0 or {})",
            3 * vertices
        ));
    }
    Ok(())
}

/// The scene of a `flexrec_msgs/TriangleMesh` (CDR) received on `topic`, at `log_time_ns`.
pub fn mesh_scene(topic: &str, cdr: &[u8], log_time_ns: u64) -> Result<SceneUpdate, String> {
    let mesh: TriangleMesh = flexrec_schemas::cdr::decode(cdr).map_err(|e| e.to_string())?;
    check(
        mesh.vertices.len(),
        &mesh.triangles,
        mesh.vertex_colors.len(),
    )?;
    let points = mesh
        .vertices
        .iter()
        .map(|p| Point3 {
            x: p.x,
            y: p.y,
            z: p.z,
        })
        .collect();
    let colors = mesh
        .vertex_colors
        .chunks_exact(3)
        .map(|c| Color {
            r: f64::from(c[0]) / 255.0,
            g: f64::from(c[1]) / 255.0,
            b: f64::from(c[2]) / 255.0,
            a: 1.0,
        })
        .collect();
    Ok(SceneUpdate {
        deletions: Vec::new(),
        entities: vec![SceneEntity {
            timestamp: Some(timestamp(log_time_ns)),
            frame_id: mesh.header.frame_id,
            id: topic.to_string(),
            triangles: vec![TriangleListPrimitive {
                pose: Some(pose(IDENTITY)),
                points,
                color: Some(MESH_COLOR),
                colors,
                indices: mesh.triangles,
            }],
            ..SceneEntity::default()
        }],
    })
}

/// The scene of a template mesh (`template_<object>.obj`: `v x y z` and `f a b c` lines, 1-based
/// indices, as the recorder writes it), placed at `rest` in `frame`.
pub fn template_scene(
    obj: &[u8],
    frame: &str,
    rest: Option<RawPose>,
    log_time_ns: u64,
) -> Result<SceneUpdate, String> {
    let text = std::str::from_utf8(obj).map_err(|e| format!("not UTF-8: {e}"))?;
    let mut points = Vec::new();
    let mut indices = Vec::new();
    for (k, line) in text.lines().enumerate() {
        let mut fields = line.split_whitespace();
        let kind = fields.next();
        let bad = |what: &str| format!("line {}: {what}: {line:?}", k + 1);
        match kind {
            Some("v") => {
                let c: Vec<f64> = fields
                    .take(3)
                    .map(|f| f.parse::<f64>())
                    .collect::<Result<_, _>>()
                    .map_err(|_| bad("a vertex coordinate is not a number"))?;
                if c.len() != 3 || c.iter().any(|v| !v.is_finite()) {
                    return Err(bad("a vertex needs three finite coordinates"));
                }
                points.push(Point3 {
                    x: c[0],
                    y: c[1],
                    z: c[2],
                });
            }
            Some("f") => {
                let f: Vec<u32> = fields
                    .map(|f| f.split('/').next().unwrap_or("").parse::<u32>())
                    .collect::<Result<_, _>>()
                    .map_err(|_| bad("a face index is not a positive integer"))?;
                if f.len() != 3 || f.contains(&0) {
                    return Err(bad("a face needs three 1-based vertex indices"));
                }
                indices.extend(f.iter().map(|i| i - 1));
            }
            _ => {}
        }
    }
    check(points.len(), &indices, 0)?;
    Ok(SceneUpdate {
        deletions: Vec::new(),
        entities: vec![SceneEntity {
            timestamp: Some(timestamp(log_time_ns)),
            frame_id: frame.to_string(),
            id: "template".into(),
            frame_locked: true,
            triangles: vec![TriangleListPrimitive {
                pose: Some(pose(rest.unwrap_or(IDENTITY))),
                points,
                color: Some(TEMPLATE_COLOR),
                colors: Vec::new(),
                indices,
            }],
            ..SceneEntity::default()
        }],
    })
}

/// The object's rest pose in the world from `calibration.json` (`object.rest_pose`).
pub fn rest_pose(calibration: &serde_json::Value) -> Option<RawPose> {
    let rest = calibration.get("object")?.get("rest_pose")?;
    let numbers = |key: &str, n: usize| -> Option<Vec<f64>> {
        let v: Vec<f64> = rest
            .get(key)?
            .as_array()?
            .iter()
            .map(|x| x.as_f64())
            .collect::<Option<_>>()?;
        (v.len() == n && v.iter().all(|x| x.is_finite())).then_some(v)
    };
    let t = numbers("translation", 3)?;
    let q = numbers("rotation_xyzw", 4)?;
    Some(([t[0], t[1], t[2]], [q[0], q[1], q[2], q[3]]))
}

#[cfg(test)]
mod tests {
    use super::*;
    use flexrec_schemas::geometry_msgs::Point;
    use flexrec_schemas::std_msgs::Header;

    #[test]
    fn a_mesh_becomes_one_indexed_triangle_list() {
        let mesh = TriangleMesh {
            header: Header::new(5_000_000_001, "world"),
            vertices: vec![
                Point {
                    x: 0.0,
                    y: 0.0,
                    z: 0.0,
                },
                Point {
                    x: 1.0,
                    y: 0.0,
                    z: 0.0,
                },
                Point {
                    x: 0.0,
                    y: 1.0,
                    z: 0.0,
                },
            ],
            triangles: vec![0, 1, 2],
            vertex_colors: vec![255, 0, 0, 0, 255, 0, 0, 0, 255],
        };
        let cdr = flexrec_schemas::cdr::encode(&mesh).expect("encodes");
        let scene = mesh_scene("/mvs/mesh", &cdr, 5_000_000_001).expect("valid");
        let e = &scene.entities[0];
        assert_eq!((e.frame_id.as_str(), e.id.as_str()), ("world", "/mvs/mesh"));
        assert_eq!(e.triangles[0].indices, vec![0, 1, 2]);
        assert_eq!(e.triangles[0].colors.len(), 3);
        assert_eq!(e.triangles[0].colors[1].g, 1.0);

        let mut broken = mesh.clone();
        broken.triangles = vec![0, 1, 3];
        let cdr = flexrec_schemas::cdr::encode(&broken).expect("encodes");
        let e = mesh_scene("/mvs/mesh", &cdr, 0).expect_err("index 3 of 3 vertices");
        assert!(e.contains("index 3"), "{e}");
        assert!(mesh_scene("/mvs/mesh", &[0, 1, 0, 0, 9], 0).is_err());
    }

    #[test]
    fn the_template_reads_our_obj_and_refuses_a_broken_one() {
        let obj = b"# t\nv 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n";
        let scene = template_scene(
            obj,
            "world",
            Some(([0.0, 0.0, 0.1], [0.0, 0.0, 0.0, 1.0])),
            0,
        )
        .expect("valid");
        let t = &scene.entities[0].triangles[0];
        assert_eq!((t.points.len(), t.indices.clone()), (3, vec![0, 1, 2]));
        assert_eq!(t.pose.and_then(|p| p.position).map(|p| p.z), Some(0.1));
        let e = template_scene(b"v 0 0\n", "world", None, 0).expect_err("two coordinates");
        assert!(e.contains("line 1"), "{e}");
        let e = template_scene(b"v 0 0 0\nf 1 2 3\n", "world", None, 0).expect_err("range");
        assert!(e.contains("out of range"), "{e}");
    }
}
