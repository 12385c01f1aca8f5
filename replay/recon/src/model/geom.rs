//! Geometry the model needs: meshes, the unit-cube normalisation, template decimation with the
//! barycentric carry of the full vertices, surface sampling and closest points on triangles.

use std::sync::Arc;

use nalgebra::Point3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::{ReconError, Result};

/// A triangle mesh in world coordinates (metres). Same fields as the metrics module's mesh, so
/// the two convert field by field.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct TriMesh {
    /// Vertex positions.
    pub vertices: Vec<Point3<f64>>,
    /// Triangles as indices into `vertices`, counter-clockwise seen from outside.
    pub triangles: Vec<[u32; 3]>,
}

impl TriMesh {
    /// Checks that the mesh has vertices and triangles, that every index is in range and that
    /// every vertex is finite; `what` names the mesh in the error.
    pub fn validate(&self, what: &str) -> Result<()> {
        let err = |reason: String| ReconError::Mesh {
            what: what.to_owned(),
            reason,
        };
        if self.vertices.is_empty() || self.triangles.is_empty() {
            return Err(err(format!(
                "{} vertices and {} triangles: needs both",
                self.vertices.len(),
                self.triangles.len()
            )));
        }
        if let Some(i) = self
            .vertices
            .iter()
            .position(|v| !v.iter().all(|c| c.is_finite()))
        {
            return Err(err(format!("vertex {i} is not finite")));
        }
        let n = self.vertices.len() as u32;
        if let Some(t) = self
            .triangles
            .iter()
            .position(|t| t.iter().any(|&i| i >= n))
        {
            return Err(err(format!(
                "triangle {t} {:?} indexes past the {n} vertices",
                self.triangles[t]
            )));
        }
        Ok(())
    }
}

/// The per-object normalisation into the unit cube `[-0.5, 0.5]^3`: `u = (x - centre) / extent`
/// with the centre and the largest side of the template's axis-aligned bounding box.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct UnitFrame {
    /// Centre of the template's bounding box (world, m).
    pub centre: [f64; 3],
    /// Largest side of the template's bounding box (m).
    pub extent: f64,
}

impl UnitFrame {
    /// The frame of a mesh's bounding box.
    pub fn of_points(points: &[Point3<f64>]) -> Self {
        let mut lo = [f64::INFINITY; 3];
        let mut hi = [f64::NEG_INFINITY; 3];
        for p in points {
            for k in 0..3 {
                lo[k] = lo[k].min(p[k]);
                hi[k] = hi[k].max(p[k]);
            }
        }
        let centre = [0, 1, 2].map(|k| 0.5 * (lo[k] + hi[k]));
        let extent = (0..3).map(|k| hi[k] - lo[k]).fold(0.0, f64::max);
        Self {
            centre,
            extent: if extent > 0.0 { extent } else { 1.0 },
        }
    }

    /// World (m) to unit frame.
    pub fn to_unit(&self, p: [f64; 3]) -> [f32; 3] {
        [0, 1, 2].map(|k| ((p[k] - self.centre[k]) / self.extent) as f32)
    }

    /// Unit frame to world (m).
    pub fn to_world(&self, u: [f32; 3]) -> Point3<f64> {
        Point3::new(
            f64::from(u[0]) * self.extent + self.centre[0],
            f64::from(u[1]) * self.extent + self.centre[1],
            f64::from(u[2]) * self.extent + self.centre[2],
        )
    }
}

/// An object's template mesh, shared by all examples of that object through an [`Arc`].
#[derive(Debug, Clone)]
pub struct Template {
    name: String,
    mesh: TriMesh,
    frame: UnitFrame,
    /// The depth cameras that observe the object (the recording's or dataset's Kinects), for
    /// a cloud decoder that calibrates on what they see of it; empty when unknown.
    depth_cameras: Vec<crate::input::DepthCamera>,
}

impl Template {
    /// A template from its closed world-frame mesh; `name` names the object in errors and logs.
    pub fn new(name: impl Into<String>, mesh: TriMesh) -> Result<Arc<Self>> {
        let name = name.into();
        mesh.validate(&format!("template {name}"))?;
        let frame = UnitFrame::of_points(&mesh.vertices);
        Ok(Arc::new(Self {
            name,
            mesh,
            frame,
            depth_cameras: Vec::new(),
        }))
    }

    /// A template observed by `cameras` (world frame, as `calibration.json` places them).
    pub fn with_depth_cameras(
        name: impl Into<String>,
        mesh: TriMesh,
        cameras: Vec<crate::input::DepthCamera>,
    ) -> Result<Arc<Self>> {
        let t = Self::new(name, mesh)?;
        let mut t = Arc::unwrap_or_clone(t);
        t.depth_cameras = cameras;
        Ok(Arc::new(t))
    }

    /// The depth cameras that observe the object (empty when unknown).
    pub fn depth_cameras(&self) -> &[crate::input::DepthCamera] {
        &self.depth_cameras
    }

    /// The object's name.
    pub fn name(&self) -> &str {
        &self.name
    }

    /// The template mesh (world, m).
    pub fn mesh(&self) -> &TriMesh {
        &self.mesh
    }

    /// The unit-cube normalisation of this object.
    pub fn frame(&self) -> UnitFrame {
        self.frame
    }
}

/// How a full-resolution template vertex follows the decimated surface: a barycentric
/// combination of one decimated triangle's vertices plus a fixed offset (unit frame).
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Carry {
    pub idx: [u32; 3],
    pub w: [f32; 3],
    pub offset: [f32; 3],
}

/// Everything derived from a template once: unit-frame vertices, the decimated vertex set the
/// flow runs on and the carry of the full vertices.
#[derive(Debug, Clone)]
pub(crate) struct PreparedGeometry {
    pub frame: UnitFrame,
    /// Full template vertices, unit frame.
    pub full: Vec<[f32; 3]>,
    /// Template triangles (full resolution).
    pub triangles: Vec<[u32; 3]>,
    /// Decimated vertices (a subset of the full ones), unit frame.
    pub dec: Vec<[f32; 3]>,
    /// The full vertex each decimated vertex is (`dec[i] == full[dec_source[i]]`).
    pub dec_source: Vec<u32>,
    /// One carry per full vertex.
    pub carry: Vec<Carry>,
    /// Lowest template z in the unit frame.
    pub z_min: f32,
}

impl PreparedGeometry {
    /// Normalises and decimates `template` to about `target` vertices (`0`: no decimation).
    pub fn new(template: &Template, target: usize) -> Self {
        let frame = template.frame();
        let full: Vec<[f32; 3]> = template
            .mesh()
            .vertices
            .iter()
            .map(|p| frame.to_unit([p.x, p.y, p.z]))
            .collect();
        let triangles = template.mesh().triangles.clone();
        let z_min = full.iter().map(|p| p[2]).fold(f32::INFINITY, f32::min);
        let (dec, dec_source, carry) = if target == 0 || target >= full.len() {
            undecimated(&full)
        } else {
            decimate(&full, &triangles, target)
        };
        Self {
            frame,
            full,
            triangles,
            dec,
            dec_source,
            carry,
            z_min,
        }
    }

    /// Full-resolution unit-frame vertices from the flow's outputs on the decimated vertices.
    pub fn carry_vertices(&self, dec_out: &[[f32; 3]]) -> Vec<[f32; 3]> {
        self.carry
            .iter()
            .map(|c| {
                let mut v = c.offset;
                for j in 0..3 {
                    let d = dec_out[c.idx[j] as usize];
                    for (k, vk) in v.iter_mut().enumerate() {
                        *vk += c.w[j] * d[k];
                    }
                }
                v
            })
            .collect()
    }
}

/// Decimated vertices, the full vertex each one is, and the carry of every full vertex.
type Decimation = (Vec<[f32; 3]>, Vec<u32>, Vec<Carry>);

/// No decimation: every vertex flows and carries itself.
fn undecimated(full: &[[f32; 3]]) -> Decimation {
    let carry = (0..full.len() as u32)
        .map(|i| Carry {
            idx: [i; 3],
            w: [1.0, 0.0, 0.0],
            offset: [0.0; 3],
        })
        .collect();
    (full.to_vec(), (0..full.len() as u32).collect(), carry)
}

/// Simplifies with meshoptimizer, keeps the used vertices (a subset of the full ones) and
/// attaches every full vertex to its closest decimated triangle.
fn decimate(full: &[[f32; 3]], triangles: &[[u32; 3]], target: usize) -> Decimation {
    let indices: Vec<u32> = triangles.iter().flatten().copied().collect();
    // A closed genus-0 mesh has about twice as many triangles as vertices.
    let target_indices = (2 * target * 3).min(indices.len());
    let simplified = meshopt::simplify_decoder(
        &indices,
        full,
        target_indices,
        1.0,
        meshopt::SimplifyOptions::None,
        None,
    );
    if simplified.len() < 12 {
        tracing::warn!(
            "decimation of a {}-vertex template left {} triangles; flowing all vertices",
            full.len(),
            simplified.len() / 3
        );
        return undecimated(full);
    }
    let mut remap = vec![u32::MAX; full.len()];
    let mut dec = Vec::new();
    let mut dec_source = Vec::new();
    let mut dec_tris = Vec::with_capacity(simplified.len() / 3);
    for tri in simplified.chunks_exact(3) {
        let mut t = [0u32; 3];
        for (k, &i) in tri.iter().enumerate() {
            if remap[i as usize] == u32::MAX {
                remap[i as usize] = dec.len() as u32;
                dec.push(full[i as usize]);
                dec_source.push(i);
            }
            t[k] = remap[i as usize];
        }
        dec_tris.push(t);
    }
    let carry = full
        .iter()
        .enumerate()
        .map(|(i, &p)| {
            if remap[i] != u32::MAX {
                return Carry {
                    idx: [remap[i]; 3],
                    w: [1.0, 0.0, 0.0],
                    offset: [0.0; 3],
                };
            }
            let mut best = (f32::INFINITY, [0u32; 3], [1.0f32, 0.0, 0.0]);
            for t in &dec_tris {
                let (a, b, c) = (dec[t[0] as usize], dec[t[1] as usize], dec[t[2] as usize]);
                let (q, w) = closest_on_triangle(p, a, b, c);
                let d = dist2(p, q);
                if d < best.0 {
                    best = (d, *t, w);
                }
            }
            let (_, idx, w) = best;
            let on = combine(&dec, idx, w);
            Carry {
                idx,
                w,
                offset: [p[0] - on[0], p[1] - on[1], p[2] - on[2]],
            }
        })
        .collect();
    (dec, dec_source, carry)
}

fn combine(points: &[[f32; 3]], idx: [u32; 3], w: [f32; 3]) -> [f32; 3] {
    let mut v = [0.0; 3];
    for j in 0..3 {
        let p = points[idx[j] as usize];
        for k in 0..3 {
            v[k] += w[j] * p[k];
        }
    }
    v
}

/// Squared distance.
pub(crate) fn dist2(a: [f32; 3], b: [f32; 3]) -> f32 {
    (a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)
}

fn sub(a: [f32; 3], b: [f32; 3]) -> [f32; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

fn dot(a: [f32; 3], b: [f32; 3]) -> f32 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

/// Closest point to `p` on triangle `abc` and its barycentric weights (Ericson, Real-Time
/// Collision Detection, 5.1.5).
pub(crate) fn closest_on_triangle(
    p: [f32; 3],
    a: [f32; 3],
    b: [f32; 3],
    c: [f32; 3],
) -> ([f32; 3], [f32; 3]) {
    let ab = sub(b, a);
    let ac = sub(c, a);
    let ap = sub(p, a);
    let d1 = dot(ab, ap);
    let d2 = dot(ac, ap);
    if d1 <= 0.0 && d2 <= 0.0 {
        return (a, [1.0, 0.0, 0.0]);
    }
    let bp = sub(p, b);
    let d3 = dot(ab, bp);
    let d4 = dot(ac, bp);
    if d3 >= 0.0 && d4 <= d3 {
        return (b, [0.0, 1.0, 0.0]);
    }
    let vc = d1 * d4 - d3 * d2;
    if vc <= 0.0 && d1 >= 0.0 && d3 <= 0.0 {
        let v = d1 / (d1 - d3);
        return (lerp(a, ab, v), [1.0 - v, v, 0.0]);
    }
    let cp = sub(p, c);
    let d5 = dot(ab, cp);
    let d6 = dot(ac, cp);
    if d6 >= 0.0 && d5 <= d6 {
        return (c, [0.0, 0.0, 1.0]);
    }
    let vb = d5 * d2 - d1 * d6;
    if vb <= 0.0 && d2 >= 0.0 && d6 <= 0.0 {
        let w = d2 / (d2 - d6);
        return (lerp(a, ac, w), [1.0 - w, 0.0, w]);
    }
    let va = d3 * d6 - d5 * d4;
    if va <= 0.0 && (d4 - d3) >= 0.0 && (d5 - d6) >= 0.0 {
        let w = (d4 - d3) / ((d4 - d3) + (d5 - d6));
        return (lerp(b, sub(c, b), w), [0.0, 1.0 - w, w]);
    }
    let denom = va + vb + vc;
    if denom.abs() <= f32::MIN_POSITIVE {
        // A degenerate (zero-area) triangle: its first vertex.
        return (a, [1.0, 0.0, 0.0]);
    }
    let v = vb / denom;
    let w = vc / denom;
    let q = [
        a[0] + ab[0] * v + ac[0] * w,
        a[1] + ab[1] * v + ac[1] * w,
        a[2] + ab[2] * v + ac[2] * w,
    ];
    (q, [1.0 - v - w, v, w])
}

fn lerp(a: [f32; 3], d: [f32; 3], t: f32) -> [f32; 3] {
    [a[0] + d[0] * t, a[1] + d[1] * t, a[2] + d[2] * t]
}

/// `n` area-weighted barycentric samples on a mesh's triangles: `(triangle index, weights)`.
pub(crate) fn surface_samples(
    vertices: &[[f32; 3]],
    triangles: &[[u32; 3]],
    n: usize,
    seed: u64,
) -> Vec<(u32, [f32; 3])> {
    let mut cdf = Vec::with_capacity(triangles.len());
    let mut total = 0.0f64;
    for t in triangles {
        let (a, b, c) = (
            vertices[t[0] as usize],
            vertices[t[1] as usize],
            vertices[t[2] as usize],
        );
        let (u, v) = (sub(b, a), sub(c, a));
        let cr = [
            u[1] * v[2] - u[2] * v[1],
            u[2] * v[0] - u[0] * v[2],
            u[0] * v[1] - u[1] * v[0],
        ];
        total += 0.5 * f64::from(dot(cr, cr).sqrt());
        cdf.push(total);
    }
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..n)
        .map(|_| {
            let r = if total > 0.0 {
                rng.random::<f64>() * total
            } else {
                0.0
            };
            let t = if total > 0.0 {
                cdf.partition_point(|&c| c < r).min(triangles.len() - 1)
            } else {
                rng.random_range(0..triangles.len())
            };
            let (mut s, mut q) = (rng.random::<f32>(), rng.random::<f32>());
            if s + q > 1.0 {
                s = 1.0 - s;
                q = 1.0 - q;
            }
            (t as u32, [1.0 - s - q, s, q])
        })
        .collect()
}

/// Evaluates barycentric samples on a mesh.
pub(crate) fn eval_samples(
    vertices: &[[f32; 3]],
    triangles: &[[u32; 3]],
    samples: &[(u32, [f32; 3])],
) -> Vec<[f32; 3]> {
    samples
        .iter()
        .map(|&(t, w)| combine(vertices, triangles[t as usize], w))
        .collect()
}

/// A fixed-size, input-order-independent subset of a point cloud: the `m` points of smallest
/// coordinate hash, sorted by hash; a smaller cloud is repeated cyclically up to `m`, an empty
/// one becomes `m` copies of the origin (the template's centre).
pub(crate) fn fixed_subset(points: &[[f32; 3]], m: usize) -> Vec<[f32; 3]> {
    if points.is_empty() {
        return vec![[0.0; 3]; m];
    }
    let mut keyed: Vec<(u64, [f32; 3])> = points.iter().map(|&p| (point_hash(p), p)).collect();
    let by_key = |a: &(u64, [f32; 3]), b: &(u64, [f32; 3])| {
        a.0.cmp(&b.0).then_with(|| {
            a.1.iter()
                .zip(&b.1)
                .map(|(x, y)| x.total_cmp(y))
                .find(|o| o.is_ne())
                .unwrap_or(std::cmp::Ordering::Equal)
        })
    };
    if keyed.len() > m {
        keyed.select_nth_unstable_by(m - 1, by_key);
        keyed.truncate(m);
    }
    keyed.sort_unstable_by(by_key);
    (0..m).map(|i| keyed[i % keyed.len()].1).collect()
}

fn point_hash(p: [f32; 3]) -> u64 {
    // SplitMix64 over the three coordinates' bit patterns.
    let mut h = 0x9E37_79B9_7F4A_7C15u64;
    for c in p {
        h ^= u64::from(c.to_bits());
        h = h.wrapping_add(0x9E37_79B9_7F4A_7C15);
        h = (h ^ (h >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        h = (h ^ (h >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        h ^= h >> 31;
    }
    h
}

/// An icosphere of the given subdivision level (level 4: 2562 vertices, 5120 triangles), radius
/// `r` around `centre`: the synthetic template of the tests and benchmarks.
pub fn icosphere(level: u32, r: f64, centre: [f64; 3]) -> TriMesh {
    let unit = flexrec_recorder::sim::shapes::icosphere(level);
    TriMesh {
        vertices: unit
            .vertices
            .iter()
            .map(|p| {
                Point3::new(
                    centre[0] + r * p.x,
                    centre[1] + r * p.y,
                    centre[2] + r * p.z,
                )
            })
            .collect(),
        triangles: unit.triangles,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn closest_point_on_triangle_regions() {
        let (a, b, c) = ([0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]);
        let (q, w) = closest_on_triangle([0.2, 0.2, 1.0], a, b, c);
        assert!(dist2(q, [0.2, 0.2, 0.0]) < 1e-12);
        assert!((w[0] - 0.6).abs() < 1e-6 && (w[1] - 0.2).abs() < 1e-6);
        let (q, _) = closest_on_triangle([-1.0, -1.0, 0.0], a, b, c);
        assert_eq!(q, a);
        let (q, _) = closest_on_triangle([1.0, 1.0, 0.0], a, b, c);
        assert!(dist2(q, [0.5, 0.5, 0.0]) < 1e-12);
    }

    #[test]
    fn icosphere_counts_and_decimation_carry() {
        let mesh = icosphere(4, 0.1, [0.0, 0.0, 0.1]);
        assert_eq!((mesh.vertices.len(), mesh.triangles.len()), (2562, 5120));
        let t = Template::new("sphere", mesh).unwrap();
        let g = PreparedGeometry::new(&t, 600);
        assert!(g.dec.len() < 900 && g.dec.len() > 300, "{}", g.dec.len());
        for (i, &src) in g.dec_source.iter().enumerate() {
            assert_eq!(g.dec[i], g.full[src as usize]);
        }
        // The identity flow carries the template onto itself exactly.
        let back = g.carry_vertices(&g.dec);
        for (p, q) in back.iter().zip(&g.full) {
            assert!(dist2(*p, *q) < 1e-10);
        }
        assert!((g.z_min + 0.5).abs() < 1e-3);
    }

    #[test]
    fn fixed_subset_ignores_input_order() {
        let pts: Vec<[f32; 3]> = (0..500)
            .map(|i| [i as f32, (i * 7 % 13) as f32, 0.5])
            .collect();
        let mut rev = pts.clone();
        rev.reverse();
        assert_eq!(fixed_subset(&pts, 64), fixed_subset(&rev, 64));
        assert_eq!(fixed_subset(&pts[..10], 64).len(), 64);
        assert_eq!(fixed_subset(&[], 8), vec![[0.0; 3]; 8]);
    }
}
