//! The paper's mesh metrics: the training losses `L_PFD` and `L_ROI` (unit-cube scale), the
//! one-way L1 chamfer distance `CD_UL1` (millimetres) and the volumetric Jaccard index `J`
//! (Learning-based Mesh Reconstruction and Results sections, eqs. `lpfd`, `lroi`, `cpi`,
//! `cdul1`, `jindex`).
//!
//! `P` is a set of points sampled uniformly by area on the predicted mesh, `Q` one on the ground
//! truth, `F` the ground-truth triangles (see [`crate::sampling::sample_surface`]). Both sample
//! sets are drawn from the options' seed (independent streams for the two meshes, as the paper's
//! random sampling), so two identical meshes score a small non-zero chamfer distance: the
//! sampling floor, which shrinks with the sample counts.
//!
//! Scoring many predictions against one ground truth (or building the ground truth's indexes
//! once per frame) goes through [`GroundTruth`]; [`evaluate`] is the one-shot form.

mod grid;
mod jaccard;
mod throughput;

use std::sync::OnceLock;

use nalgebra::{Point3, Vector3};

pub use jaccard::{VolumeOverlap, deformation_level, jaccard_index, volume_overlap};
pub use throughput::{EvalFrame, Throughput, throughput};

use crate::error::{ReconError, Result};
use crate::mesh::{Aabb, Mesh, UnitCube};
use crate::sampling::{SurfaceSamples, sample_surface};
use crate::spatial::{MeshIndex, PointIndex};
use grid::{CellGrid, box_distance_squared};

/// Default number of points sampled on the prediction, `|P|`. Chosen by measurement (the
/// `metrics_bench` example, 5 120-triangle meshes): with 5 000, [`evaluate`] takes about 60 %
/// of the time it takes with 10 000 (PyTorch3D's `sample_points_from_meshes` default) and the
/// seed-to-seed spread of `CD_UL1` and `L_PFD` stays below 1 %. `CD_UL1` hardly depends on
/// `|P|` (a mean over `P`; its floor is set by `|Q|`), but `L_PFD`'s face term (each
/// triangle's distance to the nearest of `P`) grows as `P` thins out: on a prediction 4 mm off,
/// `L_PFD` is ~9 % higher at 5 000 than at 10 000. Set 10 000 to compare with PyTorch3D-default
/// losses.
pub const DEFAULT_PRED_SAMPLES: usize = 5_000;
/// Default number of points sampled on the ground truth, `|Q|` (PyTorch3D's default count).
/// `Q`'s density sets `CD_UL1`'s floor (two identical meshes score the mean distance from a
/// random surface point to the nearest of `Q`); it is sampled once per ground truth.
pub const DEFAULT_GT_SAMPLES: usize = 10_000;
/// Default Jaccard grid: columns along the longer horizontal side of the two meshes' box.
/// Chosen by measurement (the `metrics_bench` example, 38 pairs of simulated 5 120-triangle
/// frames against a 1024-column grid): at 128, `J` is within 0.04 % on average and 0.4 % at
/// worst, the grid volumes within 0.7 % of the exact polyhedral ones, in 3–5 ms a pair; 192
/// halves the worst error for about twice the time, 96 and below exceed 1 % at worst, 512 costs
/// ~45 ms.
pub const DEFAULT_JACCARD_RESOLUTION: usize = 128;
/// Default ROI radius `ε` around the contact point, unit-cube units (0.1 of the cube's side).
pub const DEFAULT_ROI_RADIUS: f64 = 0.1;
/// Default ROI vertical threshold: the fraction of the ground truth's height above its lowest
/// point below which predicted points never count (so table-contact points don't).
pub const DEFAULT_ROI_HEIGHT_FRACTION: f64 = 0.2;

/// Which bounding box defines the unit-cube normalisation of `L_PFD` and `L_ROI`.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub enum Normalisation {
    /// The ground-truth mesh's bounding box, per frame (the default).
    #[default]
    GroundTruthBox,
    /// A caller-given normalisation, e.g. [`UnitCube::from_mesh`] of the template, so that all
    /// frames of a sequence share one scale.
    Fixed(UnitCube),
}

/// Options of the metrics, as a builder: `MetricOptions::default().pred_samples(5000).seed(3)`.
#[derive(Debug, Clone, PartialEq)]
pub struct MetricOptions {
    pred_samples: usize,
    gt_samples: usize,
    jaccard_resolution: usize,
    roi_radius: f64,
    roi_height_fraction: f64,
    normalisation: Normalisation,
    seed: u64,
}

impl Default for MetricOptions {
    fn default() -> Self {
        MetricOptions {
            pred_samples: DEFAULT_PRED_SAMPLES,
            gt_samples: DEFAULT_GT_SAMPLES,
            jaccard_resolution: DEFAULT_JACCARD_RESOLUTION,
            roi_radius: DEFAULT_ROI_RADIUS,
            roi_height_fraction: DEFAULT_ROI_HEIGHT_FRACTION,
            normalisation: Normalisation::GroundTruthBox,
            seed: 0,
        }
    }
}

impl MetricOptions {
    /// Points sampled on the prediction, `|P|`. Default [`DEFAULT_PRED_SAMPLES`] (5 000).
    pub fn pred_samples(mut self, n: usize) -> Self {
        self.pred_samples = n;
        self
    }
    /// Points sampled on the ground truth, `|Q|`. Default [`DEFAULT_GT_SAMPLES`] (10 000).
    pub fn gt_samples(mut self, n: usize) -> Self {
        self.gt_samples = n;
        self
    }
    /// Jaccard grid columns along the longer horizontal side (1 ..= 16384). Default
    /// [`DEFAULT_JACCARD_RESOLUTION`] (128; see there and [`volume_overlap`]).
    pub fn jaccard_resolution(mut self, n: usize) -> Self {
        self.jaccard_resolution = n;
        self
    }
    /// ROI radius `ε` around the contact point, unit-cube units (> 0). Default
    /// [`DEFAULT_ROI_RADIUS`] (0.1).
    pub fn roi_radius(mut self, eps: f64) -> Self {
        self.roi_radius = eps;
        self
    }
    /// ROI vertical threshold as a fraction of the ground truth's height above its lowest
    /// point (0 ..= 1). Default [`DEFAULT_ROI_HEIGHT_FRACTION`] (0.2).
    pub fn roi_height_fraction(mut self, f: f64) -> Self {
        self.roi_height_fraction = f;
        self
    }
    /// Which box defines the unit cube of `L_PFD` and `L_ROI`. Default
    /// [`Normalisation::GroundTruthBox`].
    pub fn normalisation(mut self, n: Normalisation) -> Self {
        self.normalisation = n;
        self
    }
    /// Seed of the surface sampling (the prediction and the ground truth draw from independent
    /// streams of it). Default 0.
    pub fn seed(mut self, seed: u64) -> Self {
        self.seed = seed;
        self
    }

    /// `|P|`.
    pub fn get_pred_samples(&self) -> usize {
        self.pred_samples
    }
    /// `|Q|`.
    pub fn get_gt_samples(&self) -> usize {
        self.gt_samples
    }
    /// Jaccard grid resolution.
    pub fn get_jaccard_resolution(&self) -> usize {
        self.jaccard_resolution
    }
    /// ROI radius, unit-cube units.
    pub fn get_roi_radius(&self) -> f64 {
        self.roi_radius
    }
    /// ROI height fraction.
    pub fn get_roi_height_fraction(&self) -> f64 {
        self.roi_height_fraction
    }
    /// The normalisation.
    pub fn get_normalisation(&self) -> Normalisation {
        self.normalisation
    }
    /// The sampling seed.
    pub fn get_seed(&self) -> u64 {
        self.seed
    }

    /// The seed of the prediction's samples.
    pub fn pred_sample_seed(&self) -> u64 {
        flexrec_base::rng::mix64(self.seed ^ 0x7072_6564) // "pred"
    }
    /// The seed of the ground truth's samples.
    pub fn gt_sample_seed(&self) -> u64 {
        flexrec_base::rng::mix64(self.seed ^ 0x6774) // "gt"
    }

    /// Checks every option's range.
    pub fn validate(&self) -> Result<()> {
        let bad = |name: &'static str, value: String, reason: &str| {
            Err(ReconError::InvalidOption {
                name,
                value,
                reason: reason.into(),
            })
        };
        for (name, n) in [
            ("pred_samples", self.pred_samples),
            ("gt_samples", self.gt_samples),
        ] {
            if !(1..=u32::MAX as usize).contains(&n) {
                return bad(name, n.to_string(), "expected 1 ..= 2^32 - 1 samples");
            }
        }
        if !(1..=16_384).contains(&self.jaccard_resolution) {
            return bad(
                "jaccard_resolution",
                self.jaccard_resolution.to_string(),
                "expected 1 ..= 16384 columns",
            );
        }
        if !(self.roi_radius.is_finite() && self.roi_radius > 0.0) {
            return bad(
                "roi_radius",
                self.roi_radius.to_string(),
                "expected a finite radius > 0 (unit-cube units)",
            );
        }
        if !(0.0..=1.0).contains(&self.roi_height_fraction) {
            return bad(
                "roi_height_fraction",
                self.roi_height_fraction.to_string(),
                "expected 0 ..= 1",
            );
        }
        if let Normalisation::Fixed(u) = self.normalisation
            && !(u.scale.is_finite()
                && u.scale > 0.0
                && u.center.coords.iter().all(|c| c.is_finite()))
        {
            return bad(
                "normalisation",
                format!("{u:?}"),
                "expected a finite centre and a finite scale > 0",
            );
        }
        Ok(())
    }
}

/// The four metrics of one prediction against one ground truth.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct MeshMetrics {
    /// Volumetric Jaccard index `J(M_P, M_GT)`, dimensionless (higher is better).
    pub j: f64,
    /// One-way L1 chamfer distance `CD_UL1`, millimetres, original scale.
    pub cd_ul1_mm: f64,
    /// Point–face distance loss `L_PFD`, squared unit-cube units.
    pub l_pfd: f64,
    /// Region-of-interest loss `L_ROI`, squared unit-cube units; `None` without a contact point.
    pub l_roi: Option<f64>,
}

/// Mean spacing of `n` points spread uniformly over `area`: `sqrt(area / n)`.
fn spacing(area: f64, n: usize) -> f64 {
    (area / n.max(1) as f64).sqrt()
}

/// The ground-truth triangles bucketed by their boxes, for exact point-to-surface distances,
/// and the mesh's vertices bucketed as points (the nearest vertex bounds the distance to the
/// surface from above).
#[derive(Debug)]
struct FaceSet {
    triangles: Vec<[Point3<f64>; 3]>,
    boxes: Vec<(Point3<f64>, Point3<f64>)>,
    grid: CellGrid,
    vertices: Vec<Point3<f64>>,
    vertex_grid: PointSet,
    /// A triangle using each vertex (`u32::MAX` for a vertex no triangle uses).
    vertex_triangle: Vec<u32>,
}

/// The point of triangle `abc` closest to `p`, by the Voronoi regions of its corners, edges and
/// face (Ericson, Real-Time Collision Detection, § 5.1.5).
///
/// Hand-written rather than `parry3d-f64`'s `Triangle` projection (which `spatial` uses):
/// measured with callgrind, that robust projection (it also classifies the feature and guards
/// degenerate triangles) takes ~220 instructions a call against ~70 here, in the metrics'
/// innermost loop; a unit test checks the two agree.
#[inline]
fn closest_on_triangle(
    p: &Point3<f64>,
    a: &Point3<f64>,
    b: &Point3<f64>,
    c: &Point3<f64>,
) -> Point3<f64> {
    let (ab, ac, ap) = (b - a, c - a, p - a);
    let (d1, d2) = (ab.dot(&ap), ac.dot(&ap));
    if d1 <= 0.0 && d2 <= 0.0 {
        return *a;
    }
    let bp = p - b;
    let (d3, d4) = (ab.dot(&bp), ac.dot(&bp));
    if d3 >= 0.0 && d4 <= d3 {
        return *b;
    }
    let vc = d1 * d4 - d3 * d2;
    if vc <= 0.0 && d1 >= 0.0 && d3 <= 0.0 {
        return a + ab * (d1 / (d1 - d3));
    }
    let cp = p - c;
    let (d5, d6) = (ab.dot(&cp), ac.dot(&cp));
    if d6 >= 0.0 && d5 <= d6 {
        return *c;
    }
    let vb = d5 * d2 - d1 * d6;
    if vb <= 0.0 && d2 >= 0.0 && d6 <= 0.0 {
        return a + ac * (d2 / (d2 - d6));
    }
    let va = d3 * d6 - d5 * d4;
    if va <= 0.0 && d4 - d3 >= 0.0 && d5 - d6 >= 0.0 {
        return b + (c - b) * ((d4 - d3) / ((d4 - d3) + (d5 - d6)));
    }
    let sum = va + vb + vc;
    if sum <= 0.0 || sum.is_nan() {
        // Degenerate (zero-area) triangle that slipped through: the nearest of its edges.
        let seg = |u: &Point3<f64>, v: &Point3<f64>| {
            let d = v - u;
            let len2 = d.norm_squared();
            let t = if len2 > 0.0 {
                ((p - u).dot(&d) / len2).clamp(0.0, 1.0)
            } else {
                0.0
            };
            u + d * t
        };
        return [seg(a, b), seg(b, c), seg(c, a)]
            .into_iter()
            .min_by(|x, y| (x - p).norm_squared().total_cmp(&(y - p).norm_squared()))
            .unwrap_or(*a);
    }
    let denom = 1.0 / sum;
    a + ab * (vb * denom) + ac * (vc * denom)
}

impl FaceSet {
    fn new(mesh: &Mesh) -> FaceSet {
        let n = mesh.triangles().len();
        let mut triangles = Vec::with_capacity(n);
        let mut boxes = Vec::with_capacity(n);
        let mut size = 0.0;
        for t in 0..n {
            let [a, b, c] = mesh.triangle_points(t);
            triangles.push([a, b, c]);
            let (lo, hi) = (a.inf(&b).inf(&c), a.sup(&b).sup(&c));
            size += (hi - lo).max();
            boxes.push((lo, hi));
        }
        // Cells about one triangle across (measured: fewer instructions than 0.5 or 2 or 3).
        let cell = size / n as f64;
        let grid = CellGrid::new(&mesh.bounding_box(), cell, n, |i| boxes[i]);
        let vertices = mesh.vertices().to_vec();
        let vertex_grid = PointSet::new(&vertices, mesh.surface_area());
        let mut vertex_triangle = vec![u32::MAX; vertices.len()];
        for (t, tri) in mesh.triangles().iter().enumerate() {
            for &v in tri {
                vertex_triangle[v as usize] = t as u32;
            }
        }
        FaceSet {
            triangles,
            boxes,
            grid,
            vertices,
            vertex_grid,
            vertex_triangle,
        }
    }

    /// Exact squared distance from `p` to triangle `t`.
    #[inline]
    fn distance_squared(&self, t: u32, p: &Point3<f64>) -> f64 {
        let [a, b, c] = self.triangles[t as usize];
        (closest_on_triangle(p, &a, &b, &c) - p).norm_squared()
    }

    /// The triangle nearest to `p` and its squared distance, bounded first by a triangle of
    /// the nearest vertex.
    fn nearest(&self, p: &Point3<f64>) -> (f64, u32) {
        let (bound, v) = self.vertex_grid.nearest_squared(&self.vertices, p);
        match self.vertex_triangle[v as usize] {
            u32::MAX => self.nearest_within(p, bound),
            t => self.nearest_from(p, t),
        }
    }

    /// The triangle nearest to `p` and its squared distance, starting from triangle `start`
    /// (the triangle of a nearby surface sample): its distance bounds the search.
    fn nearest_from(&self, p: &Point3<f64>, start: u32) -> (f64, u32) {
        let d = self.distance_squared(start, p);
        let (e, t) = self.nearest_within(p, d);
        if e < d { (e, t) } else { (d, start) }
    }

    /// The triangle nearest to `p` and its squared distance, given an upper bound `bound` of
    /// that distance (squared): only triangles whose boxes come within it are looked at.
    fn nearest_within(&self, p: &Point3<f64>, bound: f64) -> (f64, u32) {
        let r = bound.sqrt() * SLACK;
        let pad = Vector3::repeat(r);
        let mut best = (r * r, u32::MAX);
        self.grid.for_each_in_box(&(p - pad), &(p + pad), |t| {
            let (lo, hi) = &self.boxes[t as usize];
            if box_distance_squared(p, lo, hi) <= best.0 {
                let d = self.distance_squared(t, p);
                if d < best.0 || (best.1 == u32::MAX && d <= best.0) {
                    best = (d, t);
                }
            }
        });
        if best.1 == u32::MAX {
            // Not an upper bound after all (rounding, or a vertex used by no triangle): look at
            // every triangle.
            return (0..self.triangles.len() as u32)
                .map(|t| (self.distance_squared(t, p), t))
                .fold((f64::INFINITY, 0), |a, b| if b.0 < a.0 { b } else { a });
        }
        best
    }
}

/// Points bucketed into a grid of cells about twice their mean spacing.
#[derive(Debug)]
struct PointSet {
    grid: CellGrid,
    /// The sample spacing the cells were sized from, metres.
    spacing: f64,
}

impl PointSet {
    fn new(points: &[Point3<f64>], area: f64) -> PointSet {
        let extent = Aabb::from_points(points).unwrap_or(Aabb {
            min: Point3::origin(),
            max: Point3::origin(),
        });
        // A spacing from a wrong area (zero, negative, NaN, far off) only costs time, but it
        // must be positive and finite for the searches' growing radii.
        let floor = (extent.extent().max() * 1e-6).max(1e-12);
        let spacing = match spacing(area, points.len()) {
            s if s.is_finite() => s.max(floor),
            _ => floor,
        };
        PointSet {
            grid: CellGrid::new(&extent, 2.0 * spacing, points.len(), |i| {
                (points[i], points[i])
            }),
            spacing,
        }
    }

    /// `min_q ‖p - q‖₁` over `points` (the set this grid was built from), and the index of
    /// that `q`.
    fn nearest_l1(&self, points: &[Point3<f64>], p: &Point3<f64>) -> (f64, u32) {
        let mut best = (f64::INFINITY, 0);
        self.grid.rings(
            p,
            &mut best,
            |best, i| {
                let l1 = (points[i as usize] - p).abs().sum();
                if l1 < best.0 {
                    *best = (l1, i);
                }
            },
            // ‖·‖₁ ≥ ‖·‖₂ ≥ the distance to the unvisited cells.
            |best, lower| lower >= best.0,
        );
        best
    }

    /// `min_q ‖p - q‖²` over `points`, and the index of that `q`.
    fn nearest_squared(&self, points: &[Point3<f64>], p: &Point3<f64>) -> (f64, u32) {
        let mut best = (f64::INFINITY, 0);
        self.grid.rings(
            p,
            &mut best,
            |best, i| {
                let d = (points[i as usize] - p).norm_squared();
                if d < best.0 {
                    *best = (d, i);
                }
            },
            |best, lower| lower * lower >= best.0,
        );
        best
    }
}

/// Both sums of `L_PFD`, square metres: `Σ_{p ∈ P} min_f d(p, f)²` and
/// `Σ_{f ∈ F} min_p d(f, p)²`, exact, for the samples `points` (bucketed in `grid`) and the
/// ground-truth triangles `faces`.
///
/// Points first: each sample's nearest triangle, from the triangle grid, looking only at the
/// triangles within an upper bound of its distance to the surface: the distance to triangle
/// `seed[i]` when given (the triangle of the nearest ground-truth sample), or else the distance
/// to the nearest vertex. Each triangle keeps the
/// smallest distance of the samples it is nearest to, an upper bound of its own term.
///
/// Then triangles: all samples within that bound of the triangle's box (a sample nearer to the
/// triangle is nearer to its box) are measured exactly. A triangle no sample chose starts from
/// the sample spacing and doubles the radius until the best distance found lies within it.
fn pfd_sums(
    points: &[Point3<f64>],
    grid: &PointSet,
    faces: &FaceSet,
    seed: Option<&[u32]>,
) -> (f64, f64) {
    let mut face_bound = vec![f64::INFINITY; faces.boxes.len()];
    let mut point_sum = 0.0;
    for (i, p) in points.iter().enumerate() {
        let (d, t) = match seed {
            Some(s) => faces.nearest_from(p, s[i]),
            None => faces.nearest(p),
        };
        point_sum += d;
        let slot = &mut face_bound[t as usize];
        *slot = slot.min(d);
    }
    let mut face_sum = 0.0;
    for (t, (lo, hi)) in faces.boxes.iter().enumerate() {
        let t = t as u32;
        let mut best = face_bound[t as usize];
        let mut radius = if best.is_finite() {
            best.sqrt() * SLACK
        } else {
            grid.spacing
        };
        loop {
            let pad = Vector3::repeat(radius);
            grid.grid.for_each_in_box(&(lo - pad), &(hi + pad), |i| {
                let p = &points[i as usize];
                if box_distance_squared(p, lo, hi) < best {
                    best = best.min(faces.distance_squared(t, p));
                }
            });
            if best <= radius * radius {
                break;
            }
            radius = if best.is_finite() {
                best.sqrt() * SLACK
            } else {
                2.0 * radius
            };
        }
        face_sum += best;
    }
    (point_sum, face_sum)
}

/// Relative slack on search radii, for the rounding of distances against box bounds.
const SLACK: f64 = 1.0 + 1e-9;

/// `L_PFD` of the samples `points` (of a mesh of surface `area`) against `faces`, in `unit`;
/// `seed` as for [`pfd_sums`].
fn pfd(
    points: &[Point3<f64>],
    area: f64,
    faces: &FaceSet,
    unit: &UnitCube,
    seed: Option<&[u32]>,
) -> f64 {
    let grid = PointSet::new(points, area);
    let (p_sum, f_sum) = pfd_sums(points, &grid, faces, seed);
    let p_term = p_sum / points.len() as f64;
    let f_term = f_sum / faces.triangles.len() as f64;
    (p_term + f_term) / (unit.scale * unit.scale)
}

/// `Σ_{p ∈ P} min_q ‖p - q‖₁`, metres.
fn l1_chamfer_sum(points: &[Point3<f64>], q: &[Point3<f64>], q_grid: &PointSet) -> f64 {
    points.iter().map(|p| q_grid.nearest_l1(q, p).0).sum()
}

/// The ROI of eq. `cpi` in world terms: within `radius_m` of the contact point and above
/// `floor_z` (both derived from unit-cube quantities; the normalisation is a similarity, so
/// the test is the same in either frame).
#[derive(Debug, Clone, Copy)]
struct Roi {
    contact: Point3<f64>,
    radius_m: f64,
    floor_z: f64,
}

/// `L_ROI` of the samples `points` against `Q` (bucketed in `q_grid`), in `unit`:
/// `Σ_{p ∈ P} 𝟙(C(p)) min_q ‖p - q‖²` over `|P|` and `scale²`.
fn roi_loss(
    points: &[Point3<f64>],
    q: &[Point3<f64>],
    q_grid: &PointSet,
    roi: &Roi,
    unit: &UnitCube,
) -> f64 {
    let r2 = roi.radius_m * roi.radius_m;
    let sum: f64 = points
        .iter()
        .filter(|p| (*p - roi.contact).norm_squared() <= r2 && p.z > roi.floor_z)
        .map(|p| q_grid.nearest_squared(q, p).0)
        .sum();
    sum / points.len() as f64 / (unit.scale * unit.scale)
}

fn unit_cube_for(gt: &Mesh, options: &MetricOptions) -> Result<UnitCube> {
    match options.normalisation {
        Normalisation::GroundTruthBox => UnitCube::from_mesh(gt),
        Normalisation::Fixed(u) => Ok(u),
    }
}

fn roi_for(
    gt: &Mesh,
    unit: &UnitCube,
    contact: &Point3<f64>,
    options: &MetricOptions,
) -> Result<Roi> {
    if !contact.coords.iter().all(|c| c.is_finite()) {
        return Err(ReconError::InvalidOption {
            name: "contact_point",
            value: contact.to_string(),
            reason: "expected finite coordinates".into(),
        });
    }
    let bb = gt.bounding_box();
    Ok(Roi {
        contact: *contact,
        radius_m: options.roi_radius * unit.scale,
        floor_z: bb.min.z + options.roi_height_fraction * bb.extent().z,
    })
}

/// The prediction's samples `P` for `options`, and the prediction's surface area.
fn prediction_samples(pred: &Mesh, options: &MetricOptions) -> Result<(SurfaceSamples, f64)> {
    let p = sample_surface(pred, options.pred_samples, options.pred_sample_seed())?;
    Ok((p, pred.surface_area()))
}

/// The ground truth's samples `Q` bucketed in a grid.
fn gt_samples(gt: &Mesh, options: &MetricOptions) -> Result<(SurfaceSamples, PointSet)> {
    let q = sample_surface(gt, options.gt_samples, options.gt_sample_seed())?;
    let grid = PointSet::new(q.points(), gt.surface_area());
    Ok((q, grid))
}

/// A ground-truth mesh prepared for scoring: its samples `Q`, its triangles and both bucketed
/// in grids, and its unit cube, built once and shared by every prediction scored against it.
/// The general-purpose indexes ([`MeshIndex`], [`PointIndex`]) are built on first use.
#[derive(Debug)]
pub struct GroundTruth {
    mesh: Mesh,
    options: MetricOptions,
    unit: UnitCube,
    samples: SurfaceSamples,
    sample_grid: PointSet,
    faces: FaceSet,
    mesh_index: OnceLock<MeshIndex>,
    sample_index: OnceLock<PointIndex>,
}

impl GroundTruth {
    /// Prepares `gt` (a copy of it is kept) for scoring with `options`.
    pub fn new(gt: &Mesh, options: &MetricOptions) -> Result<GroundTruth> {
        options.validate()?;
        let unit = unit_cube_for(gt, options)?;
        let (samples, sample_grid) = gt_samples(gt, options)?;
        Ok(GroundTruth {
            mesh: gt.clone(),
            options: options.clone(),
            unit,
            samples,
            sample_grid,
            faces: FaceSet::new(gt),
            mesh_index: OnceLock::new(),
            sample_index: OnceLock::new(),
        })
    }

    /// The ground-truth mesh.
    pub fn mesh(&self) -> &Mesh {
        &self.mesh
    }
    /// The options it was prepared with.
    pub fn options(&self) -> &MetricOptions {
        &self.options
    }
    /// The unit cube `L_PFD` and `L_ROI` are computed in.
    pub fn unit_cube(&self) -> &UnitCube {
        &self.unit
    }
    /// Its surface samples `Q`.
    pub fn samples(&self) -> &SurfaceSamples {
        &self.samples
    }
    /// The BVH over its triangles (closest points on the ground truth, e.g. for a loss's
    /// gradients), built on first call.
    pub fn mesh_index(&self) -> Result<&MeshIndex> {
        if let Some(i) = self.mesh_index.get() {
            return Ok(i);
        }
        let index = MeshIndex::new(&self.mesh)?;
        Ok(self.mesh_index.get_or_init(|| index))
    }
    /// The k-d tree over `Q`, built on first call.
    pub fn sample_index(&self) -> Result<&PointIndex> {
        if let Some(i) = self.sample_index.get() {
            return Ok(i);
        }
        let index = PointIndex::new(self.samples.points(), self.mesh.name())?;
        Ok(self.sample_index.get_or_init(|| index))
    }

    /// The prediction's samples `P` for these options (seeded, so the same mesh always gives the
    /// same samples).
    pub fn sample_prediction(&self, pred: &Mesh) -> Result<SurfaceSamples> {
        Ok(prediction_samples(pred, &self.options)?.0)
    }

    /// All four metrics of `pred`; `contact_point` (world frame, metres) enables `L_ROI`.
    pub fn evaluate(&self, pred: &Mesh, contact_point: Option<Point3<f64>>) -> Result<MeshMetrics> {
        let roi = contact_point
            .map(|t| roi_for(&self.mesh, &self.unit, &t, &self.options))
            .transpose()?;
        let (p, area) = prediction_samples(pred, &self.options)?;
        let points = p.points();
        let q = self.samples.points();
        // CD_UL1's nearest samples lie on triangles near each point, whose distances bound
        // L_PFD's triangle search.
        let q_faces = self.samples.faces();
        let (mut l1_sum, mut seed) = (0.0, Vec::with_capacity(points.len()));
        for p in points {
            let (l1, i) = self.sample_grid.nearest_l1(q, p);
            l1_sum += l1;
            seed.push(q_faces[i as usize]);
        }
        Ok(MeshMetrics {
            j: jaccard_index(pred, &self.mesh, self.options.jaccard_resolution)?,
            cd_ul1_mm: 1000.0 * l1_sum / points.len() as f64,
            l_pfd: pfd(points, area, &self.faces, &self.unit, Some(&seed)),
            l_roi: roi.map(|r| roi_loss(points, q, &self.sample_grid, &r, &self.unit)),
        })
    }

    /// `L_PFD` (eq. `lpfd`), PyTorch3D's `point_mesh_face_distance` on the samples `points` of
    /// the prediction against the ground-truth triangles `F`, in the unit cube:
    ///
    /// `L_PFD = 1/|P| Σ_{p ∈ P} min_{f ∈ F} d(p, f)² + 1/|F| Σ_{f ∈ F} min_{p ∈ P} d(f, p)²`
    ///
    /// with `d` the exact point–triangle distance. Squared unit-cube units (world square metres
    /// divided by the unit cube's `scale²`). `points` should be spread over a surface of about
    /// `area` square metres (it sizes the search grid; any value gives the same result).
    ///
    /// PyTorch3D ≥ 0.7 treats triangles smaller than its `min_triangle_area` (5·10⁻³ by default)
    /// as their edges only, which over-estimates `d` on fine meshes; this is the exact distance.
    pub fn l_pfd(&self, points: &[Point3<f64>], area: f64) -> Result<f64> {
        check_points(points)?;
        Ok(pfd(points, area, &self.faces, &self.unit, None))
    }

    /// `L_ROI` (eqs. `lroi`, `cpi`) of the prediction's samples `points` for the contact point
    /// `t` (world frame, metres):
    ///
    /// `L_ROI = 1/|P| Σ_{p ∈ P} 𝟙(C(p)) min_{q ∈ Q} ‖p - q‖²`,
    /// `C(p) = (‖p - t‖ ≤ ε) ∧ (p_z > z_min + h·(z_max - z_min))`
    ///
    /// in the unit cube: `ε` is [`MetricOptions::roi_radius`] (unit-cube units), `h`
    /// [`MetricOptions::roi_height_fraction`], `z_min`, `z_max` the ground truth's lowest and
    /// highest points (z is up). The paper's `p_y > 0.2·y_min` (y up, object centred in the
    /// cube) is the same kind of cut: it keeps points off the table the object stands on.
    /// Divided by all of `|P|`, as the equation says, not by the ROI's count. Squared unit-cube
    /// units.
    pub fn l_roi(&self, points: &[Point3<f64>], contact_point: &Point3<f64>) -> Result<f64> {
        check_points(points)?;
        let roi = roi_for(&self.mesh, &self.unit, contact_point, &self.options)?;
        Ok(roi_loss(
            points,
            self.samples.points(),
            &self.sample_grid,
            &roi,
            &self.unit,
        ))
    }

    /// `CD_UL1` (eq. `cdul1`) of the prediction's samples `points` against `Q`, in the original
    /// scale:
    ///
    /// `CD_UL1 = 1/|P| Σ_{p ∈ P} min_{q ∈ Q} ‖p - q‖₁`
    ///
    /// Millimetres.
    pub fn cd_ul1_mm(&self, points: &[Point3<f64>]) -> Result<f64> {
        check_points(points)?;
        Ok(
            1000.0 * l1_chamfer_sum(points, self.samples.points(), &self.sample_grid)
                / points.len() as f64,
        )
    }

    /// `J(pred, ground truth)` on the options' grid (see [`volume_overlap`]).
    pub fn jaccard(&self, pred: &Mesh) -> Result<f64> {
        jaccard_index(pred, &self.mesh, self.options.jaccard_resolution)
    }
}

/// Caller-given prediction samples must be non-empty and finite.
fn check_points(points: &[Point3<f64>]) -> Result<()> {
    if points.is_empty() {
        return Err(ReconError::InvalidOption {
            name: "prediction samples",
            value: "0 points".into(),
            reason: "at least one sample is needed".into(),
        });
    }
    if let Some(i) = points
        .iter()
        .position(|p| !p.coords.iter().all(|c| c.is_finite()))
    {
        return Err(ReconError::InvalidOption {
            name: "prediction samples",
            value: format!("point {i} = {}", points[i]),
            reason: "expected finite coordinates".into(),
        });
    }
    Ok(())
}

/// All four metrics of `pred` against `gt` (both world frame, metres); `contact_point` (world
/// frame) enables `L_ROI`. Builds a [`GroundTruth`] and scores once; see its methods for the
/// formulas and units.
pub fn evaluate(
    pred: &Mesh,
    gt: &Mesh,
    contact_point: Option<Point3<f64>>,
    options: &MetricOptions,
) -> Result<MeshMetrics> {
    GroundTruth::new(gt, options)?.evaluate(pred, contact_point)
}

/// `L_PFD` of `pred` against `gt` alone (samples `P` and the ground truth's triangles; no `Q`);
/// see [`GroundTruth::l_pfd`]. Squared unit-cube units.
pub fn l_pfd(pred: &Mesh, gt: &Mesh, options: &MetricOptions) -> Result<f64> {
    options.validate()?;
    let unit = unit_cube_for(gt, options)?;
    let (p, area) = prediction_samples(pred, options)?;
    Ok(pfd(p.points(), area, &FaceSet::new(gt), &unit, None))
}

/// `CD_UL1` of `pred` against `gt` alone (samples `P` and `Q`); see
/// [`GroundTruth::cd_ul1_mm`]. Millimetres.
pub fn cd_ul1_mm(pred: &Mesh, gt: &Mesh, options: &MetricOptions) -> Result<f64> {
    options.validate()?;
    let (p, _) = prediction_samples(pred, options)?;
    let (q, q_grid) = gt_samples(gt, options)?;
    Ok(1000.0 * l1_chamfer_sum(p.points(), q.points(), &q_grid) / p.len() as f64)
}

/// `L_ROI` of `pred` against `gt` for the contact point `t` alone (samples `P` and `Q`); see
/// [`GroundTruth::l_roi`]. Squared unit-cube units.
pub fn l_roi(
    pred: &Mesh,
    gt: &Mesh,
    contact_point: &Point3<f64>,
    options: &MetricOptions,
) -> Result<f64> {
    options.validate()?;
    let unit = unit_cube_for(gt, options)?;
    let roi = roi_for(gt, &unit, contact_point, options)?;
    let (p, _) = prediction_samples(pred, options)?;
    let (q, q_grid) = gt_samples(gt, options)?;
    Ok(roi_loss(p.points(), q.points(), &q_grid, &roi, &unit))
}

#[cfg(test)]
mod tests {
    use super::*;
    use parry3d_f64::math::Vector;
    use parry3d_f64::query::PointQuery;
    use parry3d_f64::shape::Triangle;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn closest_on_triangle_agrees_with_parry() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let mut pt = |s: f64| {
            Point3::new(
                rng.random::<f64>() * s,
                rng.random::<f64>() * s,
                rng.random::<f64>() * s,
            )
        };
        let v = |p: &Point3<f64>| Vector::new(p.x, p.y, p.z);
        for i in 0..20_000 {
            let (a, b, c) = (pt(1.0), pt(1.0), pt(1.0));
            // Slivers too: c close to the line ab.
            let c = if i % 10 == 0 {
                a + (b - a) * 0.3 + (c - a) * 1e-7
            } else {
                c
            };
            let p = pt(3.0) - Vector3::repeat(1.0);
            let ours = (closest_on_triangle(&p, &a, &b, &c) - p).norm_squared();
            let proj = Triangle::new(v(&a), v(&b), v(&c)).project_local_point(v(&p), false);
            let theirs = (proj.point - v(&p)).length_squared();
            assert!(
                (ours - theirs).abs() <= 1e-9 * theirs.max(1e-12),
                "triangle {a} {b} {c}, point {p}: {ours:e} vs parry {theirs:e}"
            );
        }
    }
}
