//! Validated triangle meshes in metres (world frame), their bounding boxes, areas and volumes,
//! and the unit-cube normalisation the paper trains and scores in.

use nalgebra::{Point3, Vector3};

use crate::error::{ReconError, Result};

/// A triangle mesh in metres, world frame (z up).
///
/// Invariants, checked by [`Mesh::new`]: at least one vertex and one triangle, every index in
/// range, every coordinate finite. Triangles are expected counter-clockwise seen from outside
/// (outward normals by the right-hand rule) for [`Mesh::volume`] to be positive and for the
/// volumetric metrics to be meaningful; repeated indices (zero-area triangles) are allowed.
///
/// The mesh carries the name it was validated under (`"prediction"`, `"ground truth"`, a topic)
/// so that later errors about it say which mesh they are about.
#[derive(Debug, Clone, PartialEq)]
pub struct Mesh {
    vertices: Vec<Point3<f64>>,
    triangles: Vec<[u32; 3]>,
    name: String,
}

/// An axis-aligned bounding box, metres.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Aabb {
    /// Minimum corner.
    pub min: Point3<f64>,
    /// Maximum corner.
    pub max: Point3<f64>,
}

impl Aabb {
    /// The smallest box holding every point of `points`, or `None` for no points.
    pub fn from_points<'a>(points: impl IntoIterator<Item = &'a Point3<f64>>) -> Option<Aabb> {
        let mut it = points.into_iter();
        let first = *it.next()?;
        Some(it.fold(
            Aabb {
                min: first,
                max: first,
            },
            |b, p| Aabb {
                min: b.min.inf(p),
                max: b.max.sup(p),
            },
        ))
    }

    /// `max - min`.
    pub fn extent(&self) -> Vector3<f64> {
        self.max - self.min
    }

    /// Centre of the box.
    pub fn center(&self) -> Point3<f64> {
        nalgebra::center(&self.min, &self.max)
    }

    /// Whether `p` lies inside the box (boundary included).
    pub fn contains(&self, p: &Point3<f64>) -> bool {
        (0..3).all(|i| p[i] >= self.min[i] && p[i] <= self.max[i])
    }

    /// The smallest box holding both `self` and `other`.
    pub fn union(&self, other: &Aabb) -> Aabb {
        Aabb {
            min: self.min.inf(&other.min),
            max: self.max.sup(&other.max),
        }
    }
}

impl Mesh {
    /// The axis-aligned box from `min` to `max` (12 triangles, counter-clockwise seen from
    /// outside); `what` names it in errors.
    pub fn cuboid(min: [f64; 3], max: [f64; 3], what: impl Into<String>) -> Result<Mesh> {
        let corner = |x: usize, y: usize, z: usize| {
            Point3::new(
                [min[0], max[0]][x],
                [min[1], max[1]][y],
                [min[2], max[2]][z],
            )
        };
        let vertices = [
            (0, 0, 0),
            (1, 0, 0),
            (1, 1, 0),
            (0, 1, 0),
            (0, 0, 1),
            (1, 0, 1),
            (1, 1, 1),
            (0, 1, 1),
        ]
        .into_iter()
        .map(|(x, y, z)| corner(x, y, z))
        .collect();
        let triangles = vec![
            [0, 2, 1],
            [0, 3, 2],
            [4, 5, 6],
            [4, 6, 7],
            [0, 1, 5],
            [0, 5, 4],
            [1, 2, 6],
            [1, 6, 5],
            [2, 3, 7],
            [2, 7, 6],
            [3, 0, 4],
            [3, 4, 7],
        ];
        Mesh::new(vertices, triangles, what)
    }

    /// Validates and builds a mesh; `what` names it in errors (`"prediction"`, `"ground truth"`,
    /// a topic, a file).
    ///
    /// Fails with [`ReconError::Mesh`] when there are no vertices or no triangles, when a
    /// triangle references a missing vertex, or when a coordinate is not finite.
    pub fn new(
        vertices: Vec<Point3<f64>>,
        triangles: Vec<[u32; 3]>,
        what: impl Into<String>,
    ) -> Result<Mesh> {
        let name = what.into();
        let fail = |reason: String| ReconError::Mesh {
            what: name.clone(),
            reason,
        };
        if vertices.is_empty() {
            return Err(fail("has no vertices".into()));
        }
        if triangles.is_empty() {
            return Err(fail("has no triangles".into()));
        }
        if let Some((i, v)) = vertices
            .iter()
            .enumerate()
            .find(|(_, v)| !v.coords.iter().all(|c| c.is_finite()))
        {
            return Err(fail(format!(
                "vertex {i} is not finite: ({}, {}, {})",
                v.x, v.y, v.z
            )));
        }
        let n = vertices.len();
        if let Some((t, tri)) = triangles
            .iter()
            .enumerate()
            .find(|(_, tri)| tri.iter().any(|&i| i as usize >= n))
        {
            return Err(fail(format!(
                "triangle {t} {tri:?} references a vertex past the last one ({} vertices)",
                n
            )));
        }
        Ok(Mesh {
            vertices,
            triangles,
            name,
        })
    }

    /// The mesh of a `flexrec_msgs/TriangleMesh` (three indices per triangle), validated;
    /// `what` names it in errors.
    pub fn from_msg(msg: &flexrec_schemas::flexrec_msgs::TriangleMesh, what: &str) -> Result<Mesh> {
        if !msg.triangles.len().is_multiple_of(3) {
            return Err(ReconError::Mesh {
                what: what.to_string(),
                reason: format!(
                    "{} triangle indices: not three per triangle",
                    msg.triangles.len()
                ),
            });
        }
        let vertices = msg
            .vertices
            .iter()
            .map(|p| Point3::new(p.x, p.y, p.z))
            .collect();
        let triangles = msg
            .triangles
            .chunks_exact(3)
            .map(|t| [t[0], t[1], t[2]])
            .collect();
        Mesh::new(vertices, triangles, what.to_string())
    }

    /// The same triangles with new vertex positions (a deformation of this mesh), validated like
    /// [`Mesh::new`]; the vertex count must stay the same.
    pub fn with_vertices(
        &self,
        vertices: Vec<Point3<f64>>,
        what: impl Into<String>,
    ) -> Result<Mesh> {
        let what = what.into();
        if vertices.len() != self.vertices.len() {
            return Err(ReconError::TopologyMismatch {
                what,
                expected: format!("{} vertices (as {})", self.vertices.len(), self.name),
                found: format!("{} vertices", vertices.len()),
            });
        }
        Mesh::new(vertices, self.triangles.clone(), what)
    }

    /// Vertex positions, metres.
    pub fn vertices(&self) -> &[Point3<f64>] {
        &self.vertices
    }

    /// Vertex indices of each triangle.
    pub fn triangles(&self) -> &[[u32; 3]] {
        &self.triangles
    }

    /// The name the mesh was validated under.
    pub fn name(&self) -> &str {
        &self.name
    }

    /// The vertices and triangles, giving the mesh up.
    pub fn into_parts(self) -> (Vec<Point3<f64>>, Vec<[u32; 3]>) {
        (self.vertices, self.triangles)
    }

    /// The three corners of triangle `t` (panics if `t` is out of range, like slice indexing).
    pub fn triangle_points(&self, t: usize) -> [Point3<f64>; 3] {
        self.triangles[t].map(|i| self.vertices[i as usize])
    }

    /// The bounding box of the vertices, metres.
    pub fn bounding_box(&self) -> Aabb {
        // Never empty: `Mesh::new` rejects meshes without vertices.
        Aabb::from_points(&self.vertices).unwrap_or(Aabb {
            min: Point3::origin(),
            max: Point3::origin(),
        })
    }

    /// Total triangle area, square metres.
    pub fn surface_area(&self) -> f64 {
        (0..self.triangles.len())
            .map(|t| {
                let [a, b, c] = self.triangle_points(t);
                0.5 * (b - a).cross(&(c - a)).norm()
            })
            .sum()
    }

    /// Signed enclosed volume, cubic metres, by the divergence theorem: the sum over triangles
    /// of `a · (b × c) / 6`. Positive for a closed mesh wound counter-clockwise seen from outside;
    /// meaningless for an open one.
    pub fn volume(&self) -> f64 {
        // Relative to the box centre, so that the cancellation between large terms stays small
        // for meshes far from the origin.
        let o = self.bounding_box().center();
        (0..self.triangles.len())
            .map(|t| {
                let [a, b, c] = self.triangle_points(t);
                (a - o).dot(&(b - o).cross(&(c - o)))
            })
            .sum::<f64>()
            / 6.0
    }
}

/// The paper's normalisation: a translation and a uniform scale that map a reference mesh's
/// bounding box into the cube `[-0.5, 0.5]^3` (its largest side becomes 1, its centre the origin).
///
/// `to_unit(p) = (p - center) / scale`. Distances in the unit cube are world distances divided
/// by `scale`; squared distances, by `scale²`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct UnitCube {
    /// Centre of the reference bounding box, metres (world frame).
    pub center: Point3<f64>,
    /// Largest side of the reference bounding box, metres.
    pub scale: f64,
}

impl UnitCube {
    /// The normalisation defined by `mesh`'s bounding box.
    ///
    /// Fails when the box has no extent (every vertex at one point).
    pub fn from_mesh(mesh: &Mesh) -> Result<UnitCube> {
        UnitCube::from_aabb(&mesh.bounding_box(), mesh.name())
    }

    /// The normalisation defined by a bounding box; `what` names its mesh in errors.
    pub fn from_aabb(aabb: &Aabb, what: &str) -> Result<UnitCube> {
        let scale = aabb.extent().max();
        if !(scale.is_finite() && scale > 0.0) {
            return Err(ReconError::Mesh {
                what: what.into(),
                reason: format!("bounding box has no extent ({scale} m); cannot normalise"),
            });
        }
        Ok(UnitCube {
            center: aabb.center(),
            scale,
        })
    }

    /// World point (metres) to unit-cube coordinates.
    pub fn to_unit(&self, p: &Point3<f64>) -> Point3<f64> {
        Point3::from((p - self.center) / self.scale)
    }

    /// Unit-cube coordinates to a world point (metres).
    pub fn from_unit(&self, p: &Point3<f64>) -> Point3<f64> {
        self.center + p.coords * self.scale
    }

    /// A copy of `mesh` with every vertex mapped into the unit cube.
    pub fn normalise(&self, mesh: &Mesh) -> Mesh {
        Mesh {
            vertices: mesh.vertices.iter().map(|p| self.to_unit(p)).collect(),
            triangles: mesh.triangles.clone(),
            name: mesh.name.clone(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn box_area_volume_and_unit_cube() {
        let m = Mesh::cuboid([1.0, 2.0, 3.0], [3.0, 3.0, 7.0], "box").unwrap();
        let (area, volume) = (m.surface_area(), m.volume());
        assert!(
            (area - 2.0 * (2.0 + 8.0 + 4.0)).abs() < 1e-12,
            "area {area}"
        );
        assert!((volume - 8.0).abs() < 1e-12, "volume {volume}");
        let u = UnitCube::from_mesh(&m).unwrap();
        assert_eq!(u.scale, 4.0);
        assert_eq!(u.center, Point3::new(2.0, 2.5, 5.0));
        let bb = u.normalise(&m).bounding_box();
        assert_eq!(bb.min, Point3::new(-0.25, -0.125, -0.5));
        assert_eq!(bb.max, Point3::new(0.25, 0.125, 0.5));
        let p = Point3::new(0.3, -1.0, 9.0);
        assert!((u.from_unit(&u.to_unit(&p)) - p).norm() < 1e-15);
    }

    #[test]
    fn invalid_meshes_are_named() {
        let ok = Mesh::cuboid([0.0; 3], [1.0; 3], "box").unwrap();
        let (mut v, mut t) = ok.clone().into_parts();
        t[3] = [0, 1, 8];
        let e = Mesh::new(v.clone(), t, "prediction")
            .unwrap_err()
            .to_string();
        assert!(e.contains("prediction") && e.contains("triangle 3"), "{e}");
        v[5].y = f64::NAN;
        let e = Mesh::new(v, ok.triangles().to_vec(), "ground truth")
            .unwrap_err()
            .to_string();
        assert!(e.contains("ground truth") && e.contains("vertex 5"), "{e}");
        let e = Mesh::new(vec![], vec![], "topic /mvs/mesh")
            .unwrap_err()
            .to_string();
        assert!(e.contains("/mvs/mesh"), "{e}");
        let e = ok
            .with_vertices(vec![Point3::origin(); 3], "prediction")
            .unwrap_err()
            .to_string();
        assert!(e.contains("prediction") && e.contains("8 vertices"), "{e}");
        let flat = Mesh::new(vec![Point3::origin(); 3], vec![[0, 1, 2]], "dot").unwrap();
        let e = UnitCube::from_mesh(&flat).unwrap_err().to_string();
        assert!(e.contains("dot") && e.contains("no extent"), "{e}");
    }
}
