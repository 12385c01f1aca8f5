//! Spatial queries, built once over a mesh or a point set and queried many times: the closest
//! point on a triangle mesh (a BVH, `parry3d-f64`) and the nearest neighbour in a point set
//! (a k-d tree, `kiddo`), in the Euclidean or the L1 (Manhattan) metric. These are the
//! general-purpose indexes (any point distribution, single queries, e.g. a training loss's
//! closest points); the metrics' batched queries over uniformly sampled surfaces go through a
//! specialised grid instead (`metrics::grid`, where the measurements that led there are).
//!
//! `parry3d-f64` rather than the default `f32` `parry3d`: every mesh here is `f64`
//! (`nalgebra::Point3<f64>`, the simulator's and the metrics' type), the world frame puts objects
//! tens of centimetres to metres from the origin, and the metrics average tens of thousands of
//! squared sub-millimetre distances; `f64` keeps the closest points exact to the last digits
//! that the brute-force references check, at a cost (no wider SIMD lanes) that the measured
//! throughput leaves room for.

use std::fmt;

use kiddo::{ImmutableKdTree, Manhattan, SquaredEuclidean};
use nalgebra::Point3;
use parry3d_f64::bounding_volume::Aabb;
use parry3d_f64::math::Vector;
use parry3d_f64::partitioning::{Bvh, BvhBuildStrategy, BvhNode};
use parry3d_f64::query::{PointQuery, PointQueryWithLocation};
use parry3d_f64::shape::Triangle;

use crate::error::{ReconError, Result};
use crate::mesh::Mesh;

fn to_parry(p: &Point3<f64>) -> Vector {
    Vector::new(p.x, p.y, p.z)
}

fn from_parry(v: Vector) -> Point3<f64> {
    Point3::new(v.x, v.y, v.z)
}

/// The closest point of a mesh surface to a query point.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ClosestPoint {
    /// The closest point on the surface, metres (the mesh's frame).
    pub point: Point3<f64>,
    /// Squared distance from the query point, square metres.
    pub distance_squared: f64,
    /// Index of the triangle the closest point lies on (one of them, on a shared edge or vertex).
    pub face: u32,
    /// Barycentric coordinates of `point` in that triangle (weights of its corners in index
    /// order), for re-evaluating it on a deformed mesh of the same topology.
    pub barycentric: [f64; 3],
}

/// A bounding-volume hierarchy over a mesh's triangles, for closest-point queries.
///
/// `parry3d-f64`'s [`Bvh`] over the triangles' boxes, searched with squared distances (to a
/// node's box, then to a leaf's triangle); only the winning triangle's closest point and
/// barycentric coordinates are worked out. Built directly rather than through parry's
/// `TriMesh`, which builds the same BVH plus what a collision shape needs: measured with
/// callgrind on 5 120 triangles, half the instructions to build (13 M against 25 M).
pub struct MeshIndex {
    bvh: Bvh,
    triangles: Vec<Triangle>,
}

impl fmt::Debug for MeshIndex {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("MeshIndex")
            .field("triangles", &self.triangles.len())
            .finish()
    }
}

/// Squared distance from `q` to the box of `node` (zero inside).
#[inline]
fn box_distance_squared(node: &BvhNode, q: Vector) -> f64 {
    let d = (node.mins() - q).max(q - node.maxs()).max(Vector::ZERO);
    d.dot(d)
}

impl MeshIndex {
    /// Builds the BVH over `mesh`'s triangles (O(F log F)).
    pub fn new(mesh: &Mesh) -> Result<MeshIndex> {
        let triangles: Vec<Triangle> = (0..mesh.triangles().len())
            .map(|t| {
                let [a, b, c] = mesh.triangle_points(t).map(|v| to_parry(&v));
                Triangle::new(a, b, c)
            })
            .collect();
        let boxes: Vec<Aabb> = triangles
            .iter()
            .map(|t| Aabb::new(t.a.min(t.b).min(t.c), t.a.max(t.b).max(t.c)))
            .collect();
        let bvh = Bvh::from_leaves(BvhBuildStrategy::Binned, &boxes);
        if bvh.leaf_count() as usize != triangles.len() {
            return Err(ReconError::Index {
                what: mesh.name().into(),
                reason: format!(
                    "BVH holds {} of {} triangles",
                    bvh.leaf_count(),
                    triangles.len()
                ),
            });
        }
        Ok(MeshIndex { bvh, triangles })
    }

    /// Number of indexed triangles.
    pub fn triangle_count(&self) -> usize {
        self.triangles.len()
    }

    /// The triangle closest to `q` and its squared distance, if closer than `max_d2`.
    fn nearest_face(&self, q: Vector, max_d2: f64) -> Option<(u32, f64)> {
        self.bvh.find_best(
            max_d2,
            |node: &BvhNode, _| box_distance_squared(node, q),
            |leaf, _| {
                let proj = self.triangles[leaf as usize].project_local_point(q, false);
                Some((proj.point - q).length_squared())
            },
        )
    }

    fn closest_on_face(&self, p: &Point3<f64>, q: Vector, face: u32) -> ClosestPoint {
        let (proj, location) =
            self.triangles[face as usize].project_local_point_and_get_location(q, false);
        let point = from_parry(proj.point);
        ClosestPoint {
            point,
            distance_squared: (point - p).norm_squared(),
            face,
            barycentric: location
                .barycentric_coordinates()
                .unwrap_or([1.0, 0.0, 0.0]),
        }
    }

    /// The closest point of the surface to `p` (from inside or outside alike: the mesh is
    /// treated as a surface, not a solid).
    pub fn closest_point(&self, p: &Point3<f64>) -> ClosestPoint {
        let q = to_parry(p);
        let face = self.nearest_face(q, f64::INFINITY).map_or(0, |(f, _)| f);
        self.closest_on_face(p, q, face)
    }

    /// The closest point of the surface to `p` if it is nearer than `max_distance` (metres):
    /// the same answer as [`MeshIndex::closest_point`], and cheaper when a bound is known.
    pub fn closest_point_within(&self, p: &Point3<f64>, max_distance: f64) -> Option<ClosestPoint> {
        let q = to_parry(p);
        let (face, _) = self.nearest_face(q, max_distance * max_distance)?;
        Some(self.closest_on_face(p, q, face))
    }

    /// The squared distance from `p` to the surface, square metres.
    pub fn distance_squared(&self, p: &Point3<f64>) -> f64 {
        self.nearest_face(to_parry(p), f64::INFINITY)
            .map_or(f64::INFINITY, |(_, d2)| d2)
    }
}

/// Squared distance from `p` to the triangle `[a, b, c]` (its closest point, interior, edge or
/// corner), square units of the inputs.
pub fn point_triangle_distance_squared(p: &Point3<f64>, triangle: &[Point3<f64>; 3]) -> f64 {
    let [a, b, c] = triangle.map(|v| to_parry(&v));
    let proj = Triangle::new(a, b, c).project_local_point(to_parry(p), false);
    (from_parry(proj.point) - p).norm_squared()
}

/// The distance used by a [`PointIndex`] query.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PointMetric {
    /// Squared Euclidean distance `Σ (pᵢ - qᵢ)²` (the returned distance is squared).
    SquaredEuclidean,
    /// L1 (Manhattan) distance `Σ |pᵢ - qᵢ|`.
    Manhattan,
}

/// The nearest point of a [`PointIndex`] to a query.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Nearest {
    /// Index of the point in the slice the index was built from.
    pub index: usize,
    /// Its distance in the metric asked for (squared for [`PointMetric::SquaredEuclidean`]).
    pub distance: f64,
}

/// A k-d tree over a point set, for nearest-neighbour and radius queries.
pub struct PointIndex {
    tree: ImmutableKdTree<f64, 3>,
    len: usize,
}

impl fmt::Debug for PointIndex {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("PointIndex")
            .field("points", &self.len)
            .finish()
    }
}

impl PointIndex {
    /// Builds the k-d tree over `points` (O(N log N)); `what` names the set in errors. Fails on
    /// an empty or non-finite set.
    pub fn new(points: &[Point3<f64>], what: &str) -> Result<PointIndex> {
        let fail = |reason: String| ReconError::Index {
            what: what.into(),
            reason,
        };
        if points.is_empty() {
            return Err(fail("no points".into()));
        }
        if let Some(i) = points
            .iter()
            .position(|p| !p.coords.iter().all(|c| c.is_finite()))
        {
            return Err(fail(format!("point {i} is not finite: {}", points[i])));
        }
        let coords: Vec<[f64; 3]> = points.iter().map(|p| [p.x, p.y, p.z]).collect();
        let tree = ImmutableKdTree::new_from_slice(&coords).map_err(|e| fail(e.to_string()))?;
        Ok(PointIndex {
            tree,
            len: points.len(),
        })
    }

    /// Number of indexed points.
    pub fn len(&self) -> usize {
        self.len
    }

    /// Whether the index is empty (never: [`PointIndex::new`] rejects empty sets).
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// The indexed point nearest to `p` in `metric` (exact, ties broken arbitrarily).
    pub fn nearest(&self, p: &Point3<f64>, metric: PointMetric) -> Nearest {
        let q = [p.x, p.y, p.z];
        let r = match metric {
            PointMetric::SquaredEuclidean => self
                .tree
                .query(&q)
                .nearest_one::<SquaredEuclidean<f64>>()
                .execute(),
            PointMetric::Manhattan => self
                .tree
                .query(&q)
                .nearest_one::<Manhattan<f64>>()
                .execute(),
        };
        Nearest {
            index: r.item as usize,
            distance: r.distance,
        }
    }

    /// Calls `visit(index, squared_distance)` for every indexed point within
    /// `sqrt(radius_squared)` of `p` (inclusive), in no particular order.
    pub fn for_each_within(
        &self,
        p: &Point3<f64>,
        radius_squared: f64,
        mut visit: impl FnMut(usize, f64),
    ) {
        let q = [p.x, p.y, p.z];
        self.tree
            .query(&q)
            .within::<SquaredEuclidean<f64>>(radius_squared)
            .unsorted()
            .visit(|r| visit(r.item as usize, r.distance));
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn random_points(n: usize, seed: u64) -> Vec<Point3<f64>> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        (0..n)
            .map(|_| Point3::new(rng.random(), rng.random(), rng.random()))
            .collect()
    }

    #[test]
    fn point_index_matches_brute_force() {
        let pts = random_points(2000, 1);
        let index = PointIndex::new(&pts, "cloud").unwrap();
        for q in random_points(300, 2) {
            let l2 = index.nearest(&q, PointMetric::SquaredEuclidean);
            let best2 = pts
                .iter()
                .map(|p| (p - q).norm_squared())
                .fold(f64::INFINITY, f64::min);
            assert_eq!(l2.distance, best2, "query {q}");
            assert_eq!((pts[l2.index] - q).norm_squared(), best2);
            let l1 = index.nearest(&q, PointMetric::Manhattan);
            let best1 = pts
                .iter()
                .map(|p| (p - q).abs().sum())
                .fold(f64::INFINITY, f64::min);
            assert!(
                (l1.distance - best1).abs() < 1e-15,
                "{} vs {best1}",
                l1.distance
            );
            assert!(((pts[l1.index] - q).abs().sum() - best1).abs() < 1e-15);
            let r2 = 0.01;
            let mut got = Vec::new();
            index.for_each_within(&q, r2, |i, d2| {
                assert!((d2 - (pts[i] - q).norm_squared()).abs() < 1e-15);
                got.push(i);
            });
            got.sort_unstable();
            let want: Vec<usize> = (0..pts.len())
                .filter(|&i| (pts[i] - q).norm_squared() <= r2)
                .collect();
            assert_eq!(got, want, "points within 0.1 of {q}");
        }
        assert!(PointIndex::new(&[], "nothing").is_err());
        let e = PointIndex::new(&[Point3::new(0.0, f64::INFINITY, 0.0)], "bad cloud")
            .unwrap_err()
            .to_string();
        assert!(e.contains("bad cloud"), "{e}");
    }

    #[test]
    fn closest_point_on_a_tetrahedron() {
        let v = vec![
            Point3::new(0.0, 0.0, 0.0),
            Point3::new(1.0, 0.0, 0.0),
            Point3::new(0.0, 1.0, 0.0),
            Point3::new(0.0, 0.0, 1.0),
        ];
        let m = Mesh::new(v, vec![[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]], "tet").unwrap();
        let index = MeshIndex::new(&m).unwrap();
        // Below the base: projects onto face 0 (z = 0).
        let c = index.closest_point(&Point3::new(0.2, 0.3, -0.5));
        assert_eq!(c.face, 0);
        assert!(
            (c.point - Point3::new(0.2, 0.3, 0.0)).norm() < 1e-12,
            "{c:?}"
        );
        assert!((c.distance_squared - 0.25).abs() < 1e-12);
        let [a, b, cc] = m.triangle_points(c.face as usize);
        let w = c.barycentric;
        let back = a.coords * w[0] + b.coords * w[1] + cc.coords * w[2];
        assert!((back - c.point.coords).norm() < 1e-12, "{w:?}");
        // Inside: the nearest face, not the point itself.
        let c = index.closest_point(&Point3::new(0.1, 0.2, 0.3));
        assert!((c.distance_squared - 0.01).abs() < 1e-12, "{c:?}");
        // Beyond a corner.
        let c = index.closest_point(&Point3::new(2.0, -1.0, -1.0));
        assert!(
            (c.point - Point3::new(1.0, 0.0, 0.0)).norm() < 1e-12,
            "{c:?}"
        );
        assert!((c.distance_squared - 3.0).abs() < 1e-12);
        let t = m.triangle_points(1);
        let d = point_triangle_distance_squared(&Point3::new(0.5, -2.0, 0.5), &t);
        assert!((d - 4.0).abs() < 1e-12, "{d}");
    }
}
