//! Triangle meshes shared by the object templates, the physics and the renderer.

use std::collections::HashMap;

use nalgebra::{Isometry3, Point3, Vector3};

/// A triangle mesh in metres. Triangles index `vertices` and are wound counter-clockwise seen from
/// outside (outward normals by the right-hand rule). Deformation moves vertices and never changes
/// `triangles`, so every deformed mesh keeps its template's topology.
#[derive(Debug, Clone, PartialEq)]
pub struct TriMesh {
    /// Vertex positions, metres.
    pub vertices: Vec<Point3<f64>>,
    /// Vertex indices of each triangle, counter-clockwise seen from outside.
    pub triangles: Vec<[u32; 3]>,
}

/// An axis-aligned bounding box.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Aabb {
    /// Minimum corner, metres.
    pub min: Point3<f64>,
    /// Maximum corner, metres.
    pub max: Point3<f64>,
}

impl Aabb {
    /// `max - min`.
    pub fn extent(&self) -> Vector3<f64> {
        self.max - self.min
    }

    /// Centre of the box.
    pub fn center(&self) -> Point3<f64> {
        nalgebra::center(&self.min, &self.max)
    }
}

/// Why a mesh is not a closed, consistently oriented 2-manifold.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum ManifoldDefect {
    /// The mesh has no triangles.
    Empty,
    /// A triangle references a vertex that does not exist.
    IndexOutOfRange {
        /// Triangle index.
        triangle: usize,
        /// Offending vertex index.
        vertex: u32,
    },
    /// A triangle uses the same vertex twice.
    DegenerateTriangle {
        /// Triangle index.
        triangle: usize,
    },
    /// An undirected edge is used by a number of triangles other than two.
    EdgeValence {
        /// The edge's vertex indices (smaller first).
        edge: (u32, u32),
        /// How many triangles use it.
        count: usize,
    },
    /// Two triangles traverse a shared edge in the same direction (inconsistent orientation).
    InconsistentOrientation {
        /// The directed edge traversed twice.
        edge: (u32, u32),
    },
    /// A vertex is not used by any triangle.
    UnusedVertex {
        /// Vertex index.
        vertex: u32,
    },
}

impl std::fmt::Display for ManifoldDefect {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            ManifoldDefect::Empty => write!(f, "mesh has no triangles"),
            ManifoldDefect::IndexOutOfRange { triangle, vertex } => {
                write!(f, "triangle {triangle} references missing vertex {vertex}")
            }
            ManifoldDefect::DegenerateTriangle { triangle } => {
                write!(f, "triangle {triangle} repeats a vertex")
            }
            ManifoldDefect::EdgeValence { edge, count } => {
                write!(
                    f,
                    "edge {edge:?} is shared by {count} triangles, expected 2"
                )
            }
            ManifoldDefect::InconsistentOrientation { edge } => {
                write!(
                    f,
                    "directed edge {edge:?} is traversed by two triangles (inconsistent winding)"
                )
            }
            ManifoldDefect::UnusedVertex { vertex } => {
                write!(f, "vertex {vertex} is used by no triangle")
            }
        }
    }
}

impl TriMesh {
    /// Builds a mesh from parts.
    pub fn new(vertices: Vec<Point3<f64>>, triangles: Vec<[u32; 3]>) -> Self {
        TriMesh {
            vertices,
            triangles,
        }
    }

    /// The three corner positions of triangle `t`.
    pub fn triangle_points(&self, t: usize) -> [Point3<f64>; 3] {
        self.triangles[t].map(|i| self.vertices[i as usize])
    }

    /// Signed enclosed volume, cubic metres (divergence theorem); positive for a closed mesh wound
    /// counter-clockwise seen from outside.
    pub fn volume(&self) -> f64 {
        self.triangles
            .iter()
            .map(|t| {
                let [a, b, c] = t.map(|i| self.vertices[i as usize].coords);
                a.dot(&b.cross(&c))
            })
            .sum::<f64>()
            / 6.0
    }

    /// Total surface area, square metres.
    pub fn surface_area(&self) -> f64 {
        (0..self.triangles.len())
            .map(|t| {
                let [a, b, c] = self.triangle_points(t);
                0.5 * (b - a).cross(&(c - a)).norm()
            })
            .sum()
    }

    /// The first structural defect found, or `None` if the mesh is a closed 2-manifold (every
    /// undirected edge is shared by exactly two triangles, which traverse it in opposite
    /// directions), with no out-of-range indices, degenerate triangles or unused vertices.
    pub fn manifold_defect(&self) -> Option<ManifoldDefect> {
        if self.triangles.is_empty() {
            return Some(ManifoldDefect::Empty);
        }
        let n = self.vertices.len();
        let mut used = vec![false; n];
        // directed edge -> count
        let mut directed: HashMap<(u32, u32), u32> =
            HashMap::with_capacity(self.triangles.len() * 3);
        for (ti, tri) in self.triangles.iter().enumerate() {
            for &v in tri {
                if v as usize >= n {
                    return Some(ManifoldDefect::IndexOutOfRange {
                        triangle: ti,
                        vertex: v,
                    });
                }
                used[v as usize] = true;
            }
            if tri[0] == tri[1] || tri[1] == tri[2] || tri[0] == tri[2] {
                return Some(ManifoldDefect::DegenerateTriangle { triangle: ti });
            }
            for k in 0..3 {
                let e = (tri[k], tri[(k + 1) % 3]);
                let c = directed.entry(e).or_insert(0);
                *c += 1;
                if *c > 1 {
                    return Some(ManifoldDefect::InconsistentOrientation { edge: e });
                }
            }
        }
        // Each directed edge must have its reverse exactly once (counts are already <= 1), which
        // makes every undirected edge shared by exactly two oppositely oriented triangles.
        let mut missing: Vec<(u32, u32)> = directed
            .keys()
            .filter(|&&(a, b)| !directed.contains_key(&(b, a)))
            .copied()
            .collect();
        if !missing.is_empty() {
            missing.sort_unstable();
            let (a, b) = missing[0];
            return Some(ManifoldDefect::EdgeValence {
                edge: (a.min(b), a.max(b)),
                count: 1,
            });
        }
        if let Some(v) = used.iter().position(|u| !u) {
            return Some(ManifoldDefect::UnusedVertex { vertex: v as u32 });
        }
        None
    }

    /// Whether the mesh is closed and manifold with consistent orientation (see
    /// [`TriMesh::manifold_defect`]).
    pub fn is_closed_manifold(&self) -> bool {
        self.manifold_defect().is_none()
    }

    /// Unnormalised face normal of triangle `t` (length = twice the area).
    pub fn face_normal_scaled(&self, t: usize) -> Vector3<f64> {
        let [a, b, c] = self.triangle_points(t);
        (b - a).cross(&(c - a))
    }

    /// Area-weighted unit vertex normals (zero vector for an isolated vertex).
    pub fn vertex_normals(&self) -> Vec<Vector3<f64>> {
        let mut normals = vec![Vector3::zeros(); self.vertices.len()];
        for t in 0..self.triangles.len() {
            let n = self.face_normal_scaled(t);
            for &v in &self.triangles[t] {
                normals[v as usize] += n;
            }
        }
        for n in &mut normals {
            let len = n.norm();
            if len > 0.0 {
                *n /= len;
            }
        }
        normals
    }

    /// One third of the total area of the triangles around each vertex (the vertex's share of
    /// the surface), square metres.
    pub fn vertex_areas(&self) -> Vec<f64> {
        let mut areas = vec![0.0; self.vertices.len()];
        for t in 0..self.triangles.len() {
            let a = self.face_normal_scaled(t).norm() / 6.0;
            for &v in &self.triangles[t] {
                areas[v as usize] += a;
            }
        }
        areas
    }

    /// Axis-aligned bounding box, or `None` for a mesh without vertices.
    pub fn bounding_box(&self) -> Option<Aabb> {
        let first = *self.vertices.first()?;
        let mut bb = Aabb {
            min: first,
            max: first,
        };
        for v in &self.vertices[1..] {
            bb.min = bb.min.inf(v);
            bb.max = bb.max.sup(v);
        }
        Some(bb)
    }

    /// Applies a rigid transform to every vertex in place.
    pub fn transform(&mut self, iso: &Isometry3<f64>) {
        for v in &mut self.vertices {
            *v = iso * *v;
        }
    }

    /// A copy with a rigid transform applied.
    pub fn transformed(&self, iso: &Isometry3<f64>) -> TriMesh {
        let mut m = self.clone();
        m.transform(iso);
        m
    }

    /// Scales each axis independently about the origin in place. A negative factor count that is
    /// odd would flip orientation, so the winding is reversed in that case to stay outward-facing.
    pub fn scale_axes(&mut self, s: Vector3<f64>) {
        for v in &mut self.vertices {
            v.coords.component_mul_assign(&s);
        }
        if s.x * s.y * s.z < 0.0 {
            self.flip_orientation();
        }
    }

    /// Translates every vertex in place.
    pub fn translate(&mut self, d: Vector3<f64>) {
        for v in &mut self.vertices {
            *v += d;
        }
    }

    /// Reverses the winding of every triangle.
    pub fn flip_orientation(&mut self) {
        for t in &mut self.triangles {
            t.swap(1, 2);
        }
    }

    /// The nearest intersection of the ray `origin + s * dir` (`s > 0`) with the mesh, as
    /// `(s, triangle index)` (Möller–Trumbore, both faces).
    pub fn ray_intersect(&self, origin: &Point3<f64>, dir: &Vector3<f64>) -> Option<(f64, usize)> {
        let mut best: Option<(f64, usize)> = None;
        for t in 0..self.triangles.len() {
            let [a, b, c] = self.triangle_points(t);
            let e1 = b - a;
            let e2 = c - a;
            let p = dir.cross(&e2);
            let det = e1.dot(&p);
            if det.abs() < 1e-18 {
                continue;
            }
            let inv = 1.0 / det;
            let tv = origin - a;
            let u = tv.dot(&p) * inv;
            if !(0.0..=1.0).contains(&u) {
                continue;
            }
            let q = tv.cross(&e1);
            let v = dir.dot(&q) * inv;
            if v < 0.0 || u + v > 1.0 {
                continue;
            }
            let s = e2.dot(&q) * inv;
            if s > 1e-12 && best.is_none_or(|(bs, _)| s < bs) {
                best = Some((s, t));
            }
        }
        best
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tetra() -> TriMesh {
        TriMesh::new(
            vec![
                Point3::new(0.0, 0.0, 0.0),
                Point3::new(1.0, 0.0, 0.0),
                Point3::new(0.0, 1.0, 0.0),
                Point3::new(0.0, 0.0, 1.0),
            ],
            vec![[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]],
        )
    }

    #[test]
    fn tetra_volume_area_and_manifold() {
        let m = tetra();
        assert!((m.volume() - 1.0 / 6.0).abs() < 1e-12);
        assert!(m.is_closed_manifold(), "{:?}", m.manifold_defect());
        let area = 1.5 + 3f64.sqrt() / 2.0;
        assert!((m.surface_area() - area).abs() < 1e-12);
        let bb = m.bounding_box().unwrap();
        assert_eq!(bb.extent(), Vector3::new(1.0, 1.0, 1.0));
    }

    #[test]
    fn defects_are_detected() {
        let mut m = tetra();
        m.triangles[3].swap(1, 2);
        assert!(matches!(
            m.manifold_defect(),
            Some(ManifoldDefect::InconsistentOrientation { .. })
        ));
        let mut m = tetra();
        m.triangles.pop();
        assert!(matches!(
            m.manifold_defect(),
            Some(ManifoldDefect::EdgeValence { count: 1, .. })
        ));
        let mut m = tetra();
        m.vertices.push(Point3::new(5.0, 5.0, 5.0));
        assert_eq!(
            m.manifold_defect(),
            Some(ManifoldDefect::UnusedVertex { vertex: 4 })
        );
        let mut m = tetra();
        m.triangles[0] = [0, 0, 1];
        assert!(matches!(
            m.manifold_defect(),
            Some(ManifoldDefect::DegenerateTriangle { triangle: 0 })
        ));
        let mut m = tetra();
        m.triangles[0] = [0, 9, 1];
        assert!(matches!(
            m.manifold_defect(),
            Some(ManifoldDefect::IndexOutOfRange { vertex: 9, .. })
        ));
        let mut m = tetra();
        m.flip_orientation();
        assert!(m.volume() < 0.0);
        assert!(m.is_closed_manifold());
    }

    #[test]
    fn transform_keeps_volume_and_normals_point_out() {
        let m = tetra();
        let iso = Isometry3::new(Vector3::new(0.3, -2.0, 1.0), Vector3::new(0.2, 0.5, -0.1));
        let t = m.transformed(&iso);
        assert!((t.volume() - m.volume()).abs() < 1e-12);
        let n = m.vertex_normals();
        // The vertex at (1,0,0) has a normal with positive x.
        assert!(n[1].x > 0.0);
        let mut s = m.clone();
        s.scale_axes(Vector3::new(-2.0, 1.0, 1.0));
        assert!((s.volume() - 2.0 / 6.0).abs() < 1e-12);
    }

    #[test]
    fn ray_hits_nearest_face() {
        let m = tetra();
        let hit = m
            .ray_intersect(&Point3::new(0.1, 0.1, 5.0), &-Vector3::z())
            .unwrap();
        assert!((hit.0 - (5.0 - 0.8)).abs() < 1e-12);
        assert!(
            m.ray_intersect(&Point3::new(2.0, 2.0, 5.0), &-Vector3::z())
                .is_none()
        );
    }
}
