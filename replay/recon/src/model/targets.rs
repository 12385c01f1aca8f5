//! The closest-point queries behind the loss targets, behind a trait so that the metrics
//! module's BVH index can replace the kd-tree implementation here.

use super::geom::{closest_on_triangle, dist2, eval_samples, surface_samples};
use super::knn::PointIndex;

/// Closest-point queries against one (constant) ground-truth mesh, in one frame (the model uses
/// the unit frame). The losses call these outside autograd and use the answers as constant
/// targets.
pub trait TargetQueries {
    /// The closest point of the ground-truth surface to `p`.
    fn closest_point(&self, p: [f32; 3]) -> [f32; 3];

    /// For every ground-truth triangle, in order: the index into `predicted` of the predicted
    /// point nearest to the triangle, and the closest point of the triangle to that point.
    fn nearest_predicted_per_triangle(&self, predicted: &[[f32; 3]]) -> Vec<(u32, [f32; 3])>;

    /// The ground-truth surface sample nearest to `p`.
    fn nearest_sample(&self, p: [f32; 3]) -> [f32; 3];

    /// Number of ground-truth triangles.
    fn triangle_count(&self) -> usize;
}

/// [`TargetQueries`] over kd-trees: triangle centroids (the `candidates` nearest centroids are
/// tested exactly, so a query is exact unless the closest triangle's centroid is not among
/// them: fine for the evenly tessellated meshes of the capture system) and surface samples.
#[derive(Debug)]
pub struct KdTargetQueries {
    vertices: Vec<[f32; 3]>,
    triangles: Vec<[u32; 3]>,
    centroids: Vec<[f32; 3]>,
    centroid_index: PointIndex,
    samples: Vec<[f32; 3]>,
    sample_index: PointIndex,
    candidates: usize,
}

impl KdTargetQueries {
    /// Indexes a mesh; `samples` area-weighted surface samples are drawn with `seed`.
    pub fn new(
        vertices: Vec<[f32; 3]>,
        triangles: Vec<[u32; 3]>,
        samples: usize,
        seed: u64,
    ) -> Self {
        let centroids: Vec<[f32; 3]> = triangles
            .iter()
            .map(|t| {
                let (a, b, c) = (
                    vertices[t[0] as usize],
                    vertices[t[1] as usize],
                    vertices[t[2] as usize],
                );
                [0, 1, 2].map(|k| (a[k] + b[k] + c[k]) / 3.0)
            })
            .collect();
        let bary = surface_samples(&vertices, &triangles, samples, seed);
        let samples = eval_samples(&vertices, &triangles, &bary);
        Self {
            centroid_index: PointIndex::new(&centroids),
            sample_index: PointIndex::new(&samples),
            vertices,
            triangles,
            centroids,
            samples,
            candidates: 8,
        }
    }

    /// The mesh's surface samples (drawn at construction).
    pub fn samples(&self) -> &[[f32; 3]] {
        &self.samples
    }

    /// The closest point of the surface to `p`: its triangle, its barycentric coordinates in
    /// that triangle and the point itself.
    pub fn closest_on_surface(&self, p: [f32; 3]) -> (u32, [f32; 3], [f32; 3]) {
        let mut cand = Vec::with_capacity(self.candidates);
        self.centroid_index
            .nearest_n(&p, self.candidates, &mut cand);
        let mut best = (f32::INFINITY, 0u32, [1.0, 0.0, 0.0], p);
        for &t in &cand {
            let (a, b, c) = self.corners(t as usize);
            let (q, bary) = closest_on_triangle(p, a, b, c);
            let d = dist2(p, q);
            if d < best.0 {
                best = (d, t, bary, q);
            }
        }
        (best.1, best.2, best.3)
    }

    fn corners(&self, t: usize) -> ([f32; 3], [f32; 3], [f32; 3]) {
        let t = self.triangles[t];
        (
            self.vertices[t[0] as usize],
            self.vertices[t[1] as usize],
            self.vertices[t[2] as usize],
        )
    }
}

impl TargetQueries for KdTargetQueries {
    fn closest_point(&self, p: [f32; 3]) -> [f32; 3] {
        let mut cand = Vec::with_capacity(self.candidates);
        self.centroid_index
            .nearest_n(&p, self.candidates, &mut cand);
        let mut best = (f32::INFINITY, p);
        for &t in &cand {
            let (a, b, c) = self.corners(t as usize);
            let (q, _) = closest_on_triangle(p, a, b, c);
            let d = dist2(p, q);
            if d < best.0 {
                best = (d, q);
            }
        }
        best.1
    }

    fn nearest_predicted_per_triangle(&self, predicted: &[[f32; 3]]) -> Vec<(u32, [f32; 3])> {
        let index = PointIndex::new(predicted);
        let mut cand = Vec::with_capacity(4);
        (0..self.triangles.len())
            .map(|t| {
                index.nearest_n(&self.centroids[t], 4, &mut cand);
                let (a, b, c) = self.corners(t);
                let mut best = (f32::INFINITY, 0u32, self.centroids[t]);
                for &i in &cand {
                    let p = predicted[i as usize];
                    let (q, _) = closest_on_triangle(p, a, b, c);
                    let d = dist2(p, q);
                    if d < best.0 {
                        best = (d, i, q);
                    }
                }
                (best.1, best.2)
            })
            .collect()
    }

    fn nearest_sample(&self, p: [f32; 3]) -> [f32; 3] {
        self.sample_index
            .nearest(&p)
            .map_or(p, |(i, _)| self.samples[i as usize])
    }

    fn triangle_count(&self) -> usize {
        self.triangles.len()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::geom::{Template, UnitFrame, icosphere};

    #[test]
    fn kd_queries_match_brute_force_on_a_sphere() {
        let mesh = icosphere(3, 1.0, [0.0; 3]);
        let frame = UnitFrame {
            centre: [0.0; 3],
            extent: 1.0,
        };
        let v: Vec<[f32; 3]> = mesh
            .vertices
            .iter()
            .map(|p| frame.to_unit([p.x, p.y, p.z]))
            .collect();
        let q = KdTargetQueries::new(v.clone(), mesh.triangles.clone(), 500, 1);
        for p in [[0.3f32, 0.2, 1.4], [0.0, 0.0, 0.2], [-2.0, 0.1, 0.0]] {
            let got = q.closest_point(p);
            let brute = mesh
                .triangles
                .iter()
                .map(|t| {
                    closest_on_triangle(p, v[t[0] as usize], v[t[1] as usize], v[t[2] as usize]).0
                })
                .min_by(|a, b| dist2(p, *a).total_cmp(&dist2(p, *b)))
                .unwrap();
            assert!((dist2(p, got) - dist2(p, brute)).abs() < 1e-5, "{p:?}");
        }
        let pred = vec![[0.0, 0.0, 2.0], [0.0, 0.0, -2.0]];
        let pairs = q.nearest_predicted_per_triangle(&pred);
        assert_eq!(pairs.len(), q.triangle_count());
        for (t, (i, _)) in pairs.iter().enumerate() {
            let c = q.centroids[t];
            if c[2].abs() > 0.2 {
                assert_eq!(*i, if c[2] > 0.0 { 0 } else { 1 });
            }
        }
        let s = q.nearest_sample([0.0, 0.0, 5.0]);
        assert!(s[2] > 0.8);
        let _ = Template::new("unused", mesh).unwrap();
    }
}
