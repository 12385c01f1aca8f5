//! Area-weighted uniform sampling of points on a mesh surface, deterministic for a seed.

use nalgebra::Point3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::error::{ReconError, Result};
use crate::mesh::Mesh;

/// Points sampled on a mesh surface, each with the triangle it lies on and its barycentric
/// coordinates there, so that the same samples can be re-evaluated on a deformed mesh of the
/// same topology ([`SurfaceSamples::evaluate_on`]).
#[derive(Debug, Clone, PartialEq)]
pub struct SurfaceSamples {
    points: Vec<Point3<f64>>,
    faces: Vec<u32>,
    barycentric: Vec<[f64; 3]>,
    triangle_count: usize,
    mesh_name: String,
}

/// Samples `n` points uniformly by area on `mesh`, deterministically for `seed` (ChaCha8).
///
/// As PyTorch3D's `sample_points_from_meshes`: a triangle is drawn with probability proportional
/// to its area, then a point in it with barycentric coordinates
/// `(1 - √u, √u (1 - v), √u v)` for `u, v` uniform in `[0, 1)`, which is uniform over the
/// triangle. Fails when `n` is zero or the mesh has no area.
pub fn sample_surface(mesh: &Mesh, n: usize, seed: u64) -> Result<SurfaceSamples> {
    if n == 0 {
        return Err(ReconError::InvalidOption {
            name: "sample count",
            value: "0".into(),
            reason: "at least one sample is needed".into(),
        });
    }
    let mut cdf = Vec::with_capacity(mesh.triangles().len());
    let mut total = 0.0;
    for t in 0..mesh.triangles().len() {
        let [a, b, c] = mesh.triangle_points(t);
        total += 0.5 * (b - a).cross(&(c - a)).norm();
        cdf.push(total);
    }
    if !(total.is_finite() && total > 0.0) {
        return Err(ReconError::Mesh {
            what: mesh.name().into(),
            reason: format!("has no surface area to sample ({total} m²)"),
        });
    }
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let last = cdf.len() - 1;
    let mut faces = Vec::with_capacity(n);
    let mut barycentric = Vec::with_capacity(n);
    for _ in 0..n {
        let r = rng.random::<f64>() * total;
        // First triangle whose cumulative area exceeds r: zero-area triangles are never drawn.
        let face = cdf.partition_point(|&c| c <= r).min(last);
        let su = rng.random::<f64>().sqrt();
        let v = rng.random::<f64>();
        faces.push(face as u32);
        barycentric.push([1.0 - su, su * (1.0 - v), su * v]);
    }
    let mut samples = SurfaceSamples {
        points: Vec::new(),
        faces,
        barycentric,
        triangle_count: mesh.triangles().len(),
        mesh_name: mesh.name().into(),
    };
    samples.points = samples.positions(mesh);
    Ok(samples)
}

impl SurfaceSamples {
    /// The sampled points, metres (world frame of the sampled mesh).
    pub fn points(&self) -> &[Point3<f64>] {
        &self.points
    }

    /// The triangle index of each sample.
    pub fn faces(&self) -> &[u32] {
        &self.faces
    }

    /// The barycentric coordinates of each sample in its triangle (weights of its three
    /// corners, in the triangle's index order; they sum to 1).
    pub fn barycentric(&self) -> &[[f64; 3]] {
        &self.barycentric
    }

    /// Number of samples.
    pub fn len(&self) -> usize {
        self.points.len()
    }

    /// Whether there are no samples (never, for samples from [`sample_surface`]).
    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }

    /// The same samples (faces and barycentric coordinates) evaluated on `mesh`, which must have
    /// the topology of the sampled mesh (its triangles; only the count is checked), e.g. a
    /// deformation of it.
    pub fn evaluate_on(&self, mesh: &Mesh) -> Result<Vec<Point3<f64>>> {
        if mesh.triangles().len() != self.triangle_count {
            return Err(ReconError::TopologyMismatch {
                what: mesh.name().into(),
                expected: format!(
                    "{} triangles (as the sampled mesh {})",
                    self.triangle_count, self.mesh_name
                ),
                found: format!("{} triangles", mesh.triangles().len()),
            });
        }
        Ok(self.positions(mesh))
    }

    fn positions(&self, mesh: &Mesh) -> Vec<Point3<f64>> {
        self.faces
            .iter()
            .zip(&self.barycentric)
            .map(|(&f, w)| {
                let [a, b, c] = mesh.triangle_points(f as usize);
                Point3::from(a.coords * w[0] + b.coords * w[1] + c.coords * w[2])
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Two triangles of areas 1 and 3 in the plane z = 0.
    fn two_triangles() -> Mesh {
        let v = vec![
            Point3::new(0.0, 0.0, 0.0),
            Point3::new(2.0, 0.0, 0.0),
            Point3::new(0.0, 1.0, 0.0),
            Point3::new(10.0, 0.0, 0.0),
            Point3::new(13.0, 0.0, 0.0),
            Point3::new(10.0, 2.0, 0.0),
            Point3::new(5.0, 5.0, 5.0),
        ];
        // A zero-area triangle in between must never be drawn.
        Mesh::new(v, vec![[0, 1, 2], [6, 6, 6], [3, 4, 5]], "pair").unwrap()
    }

    #[test]
    fn area_weighted_deterministic_and_reevaluable() {
        let m = two_triangles();
        let s = sample_surface(&m, 40_000, 7).unwrap();
        assert_eq!(s, sample_surface(&m, 40_000, 7).unwrap());
        assert_ne!(s.points(), sample_surface(&m, 40_000, 8).unwrap().points());
        let big = s.faces().iter().filter(|&&f| f == 2).count() as f64 / s.len() as f64;
        assert!(s.faces().iter().all(|&f| f != 1), "zero-area face drawn");
        // 3/4 of the area; binomial sd ≈ 0.002.
        assert!(
            (big - 0.75).abs() < 0.01,
            "share of the large triangle {big}"
        );
        // Uniform inside the small triangle: mean at its centroid (2/3, 1/3).
        let small: Vec<_> = s
            .points()
            .iter()
            .zip(s.faces())
            .filter(|(_, f)| **f == 0)
            .map(|(p, _)| *p)
            .collect();
        let mean = small.iter().fold(Point3::origin(), |a, p| a + p.coords) / small.len() as f64;
        assert!(
            (mean - Point3::new(2.0 / 3.0, 1.0 / 3.0, 0.0)).norm() < 0.02,
            "{mean}"
        );
        for (w, (p, f)) in s.barycentric().iter().zip(s.points().iter().zip(s.faces())) {
            assert!((w.iter().sum::<f64>() - 1.0).abs() < 1e-12);
            assert!(
                w.iter().all(|&x| (0.0..=1.0).contains(&x)),
                "{w:?} on face {f}"
            );
            if *f == 0 {
                assert!(
                    p.x >= 0.0 && p.y >= 0.0 && p.x / 2.0 + p.y <= 1.0 + 1e-12,
                    "{p}"
                );
            }
        }
        // Re-evaluated on a translated copy: the same samples, translated.
        let shift = nalgebra::Vector3::new(0.5, -1.0, 2.0);
        let moved = m
            .with_vertices(m.vertices().iter().map(|p| p + shift).collect(), "moved")
            .unwrap();
        let again = s.evaluate_on(&moved).unwrap();
        for (a, b) in again.iter().zip(s.points()) {
            assert!((a - (b + shift)).norm() < 1e-12);
        }
        let other = Mesh::new(m.vertices().to_vec(), vec![[0, 1, 2]], "other").unwrap();
        let e = s.evaluate_on(&other).unwrap_err().to_string();
        assert!(e.contains("other") && e.contains("3 triangles"), "{e}");
    }

    #[test]
    fn no_samples_or_no_area_is_an_error() {
        let m = two_triangles();
        assert!(sample_surface(&m, 0, 1).is_err());
        let flat = Mesh::new(vec![Point3::origin(); 3], vec![[0, 1, 2]], "flat").unwrap();
        let e = sample_surface(&flat, 10, 1).unwrap_err().to_string();
        assert!(e.contains("flat") && e.contains("no surface area"), "{e}");
    }
}
