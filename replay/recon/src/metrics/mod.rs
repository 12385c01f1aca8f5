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

mod jaccard;
mod throughput;

use nalgebra::Point3;

pub use jaccard::{VolumeOverlap, deformation_level, jaccard_index, volume_overlap};
pub use throughput::{EvalFrame, Throughput, throughput};

use crate::error::{ReconError, Result};
use crate::mesh::{Mesh, UnitCube};
use crate::sampling::{SurfaceSamples, sample_surface};
use crate::spatial::{MeshIndex, PointIndex, PointMetric, point_triangle_distance_squared};

/// Default number of points sampled on each mesh (PyTorch3D's `sample_points_from_meshes`
/// default).
pub const DEFAULT_SAMPLES: usize = 10_000;
/// Default Jaccard grid: columns along the longer horizontal side of the two meshes' box.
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
            pred_samples: DEFAULT_SAMPLES,
            gt_samples: DEFAULT_SAMPLES,
            jaccard_resolution: DEFAULT_JACCARD_RESOLUTION,
            roi_radius: DEFAULT_ROI_RADIUS,
            roi_height_fraction: DEFAULT_ROI_HEIGHT_FRACTION,
            normalisation: Normalisation::GroundTruthBox,
            seed: 0,
        }
    }
}

impl MetricOptions {
    /// Points sampled on the prediction, `|P|`. Default [`DEFAULT_SAMPLES`] (10 000).
    pub fn pred_samples(mut self, n: usize) -> Self {
        self.pred_samples = n;
        self
    }
    /// Points sampled on the ground truth, `|Q|`. Default [`DEFAULT_SAMPLES`] (10 000).
    pub fn gt_samples(mut self, n: usize) -> Self {
        self.gt_samples = n;
        self
    }
    /// Jaccard grid columns along the longer horizontal side (1 ..= 16384). Default
    /// [`DEFAULT_JACCARD_RESOLUTION`] (128: J within ~0.1 % of exact booleans on the
    /// simulator's objects at ~1 ms a pair; see [`volume_overlap`]).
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
        splitmix64(self.seed ^ 0x7072_6564) // "pred"
    }
    /// The seed of the ground truth's samples.
    pub fn gt_sample_seed(&self) -> u64 {
        splitmix64(self.seed ^ 0x6774) // "gt"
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

fn splitmix64(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// The four metrics of one prediction against one ground truth.
#[derive(Debug, Clone, Copy, PartialEq)]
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

/// A ground-truth triangle with a bounding sphere (centroid and the farthest corner's distance).
#[derive(Debug, Clone, Copy)]
struct FaceBound {
    corners: [Point3<f64>; 3],
    centroid: Point3<f64>,
    radius: f64,
}

fn face_bounds(mesh: &Mesh) -> Vec<FaceBound> {
    (0..mesh.triangles().len())
        .map(|t| {
            let corners = mesh.triangle_points(t);
            let centroid =
                Point3::from((corners[0].coords + corners[1].coords + corners[2].coords) / 3.0);
            let radius = corners
                .iter()
                .map(|c| (c - centroid).norm())
                .fold(0.0, f64::max);
            FaceBound {
                corners,
                centroid,
                radius,
            }
        })
        .collect()
}

/// Both sums of `L_PFD`, square metres: `Σ_{p ∈ P} min_f d(p, f)²` and
/// `Σ_{f ∈ F} min_p d(f, p)²`, exact, for the samples `points` (k-d tree `tree`) and the
/// ground-truth triangles `faces` (BVH `index`).
///
/// One pass over the triangles finds, through the k-d tree, every sample within `ρ` plus the
/// triangle's bounding radius of its centroid and computes their exact distances, which feeds
/// both terms at once. With `ρ` a quarter of the triangles' mean bounding radius (measured: the
/// fewest instructions; larger radii visit more candidates, smaller ones fall back more often):
/// - a sample whose best distance so far is at most `ρ` is exact: its closest triangle `T` is
///   within `ρ`, so the sample lies within `ρ + R_T` of `T`'s centroid and was visited for `T`;
///   the others (farther than `ρ` from the ground truth) ask the BVH, bounded by what they have;
/// - likewise a triangle whose best distance is at most `ρ` is exact; the others search the
///   k-d tree again with the radius their bound (or the sample nearest the centroid) gives.
fn pfd_sums(
    points: &[Point3<f64>],
    tree: &PointIndex,
    index: &MeshIndex,
    faces: &[FaceBound],
) -> (f64, f64) {
    let rho = 0.25 * faces.iter().map(|f| f.radius).sum::<f64>() / faces.len() as f64;
    let rho2 = rho * rho;
    let mut point_best = vec![f64::INFINITY; points.len()];
    let mut face_sum = 0.0;
    for f in faces {
        let reach = (rho + f.radius) * SLACK;
        let mut best = f64::INFINITY;
        tree.for_each_within(&f.centroid, reach * reach, |i, _| {
            let d = point_triangle_distance_squared(&points[i], &f.corners);
            best = best.min(d);
            let slot = &mut point_best[i];
            *slot = slot.min(d);
        });
        if best > rho2 {
            best = face_to_points(f, points, tree, best);
        }
        face_sum += best;
    }
    let point_sum = points
        .iter()
        .zip(&point_best)
        .map(|(p, &best)| {
            if best <= rho2 {
                best
            } else if best.is_finite() {
                index
                    .closest_point_within(p, best.sqrt() * SLACK)
                    .map_or(best, |c| c.distance_squared.min(best))
            } else {
                index.distance_squared(p)
            }
        })
        .sum();
    (point_sum, face_sum)
}

/// Relative slack on search radii, for the rounding of `|p - c|` against `d + R`.
const SLACK: f64 = 1.0 + 1e-9;

/// `min_p d(f, p)²` by the k-d tree, starting from the bound `best` (or, when infinite, the
/// distance to the sample nearest the centroid): only samples within that distance plus the
/// triangle's bounding radius of the centroid can do better.
fn face_to_points(f: &FaceBound, points: &[Point3<f64>], tree: &PointIndex, mut best: f64) -> f64 {
    if !best.is_finite() {
        let first = tree.nearest(&f.centroid, PointMetric::SquaredEuclidean);
        best = point_triangle_distance_squared(&points[first.index], &f.corners);
    }
    let reach = (best.sqrt() + f.radius) * SLACK;
    tree.for_each_within(&f.centroid, reach * reach, |i, d2_centroid| {
        // |p - c| - R is a lower bound of the distance to the triangle.
        let lower = d2_centroid.sqrt() - f.radius;
        if lower <= 0.0 || lower * lower < best {
            best = best.min(point_triangle_distance_squared(&points[i], &f.corners));
        }
    });
    best
}

/// `L_PFD` of the samples `points` against the triangles `faces` (indexed by `index`), in `unit`.
fn pfd(
    points: &[Point3<f64>],
    index: &MeshIndex,
    faces: &[FaceBound],
    unit: &UnitCube,
) -> Result<f64> {
    let tree = PointIndex::new(points, "prediction samples")?;
    let (p_sum, f_sum) = pfd_sums(points, &tree, index, faces);
    let p_term = p_sum / points.len() as f64;
    let f_term = f_sum / faces.len() as f64;
    Ok((p_term + f_term) / (unit.scale * unit.scale))
}

/// `Σ_{p ∈ P} min_q ‖p - q‖₁`, metres.
fn l1_chamfer_sum(points: &[Point3<f64>], q: &PointIndex) -> f64 {
    points
        .iter()
        .map(|p| q.nearest(p, PointMetric::Manhattan).distance)
        .sum()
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

/// `Σ_{p ∈ P} 𝟙(C(p)) min_q ‖p - q‖²`, square metres.
fn roi_sum(points: &[Point3<f64>], q: &PointIndex, roi: &Roi) -> f64 {
    let r2 = roi.radius_m * roi.radius_m;
    points
        .iter()
        .filter(|p| (*p - roi.contact).norm_squared() <= r2 && p.z > roi.floor_z)
        .map(|p| q.nearest(p, PointMetric::SquaredEuclidean).distance)
        .sum()
}

/// `L_ROI` of the samples `points` against `Q` (indexed by `q`), in `unit`.
fn roi_loss(points: &[Point3<f64>], q: &PointIndex, roi: &Roi, unit: &UnitCube) -> f64 {
    roi_sum(points, q, roi) / points.len() as f64 / (unit.scale * unit.scale)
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

/// A ground-truth mesh prepared for scoring: its BVH, its samples `Q` and their k-d tree, its
/// triangles' bounding spheres and its unit cube, built once and shared by every prediction
/// scored against it.
#[derive(Debug)]
pub struct GroundTruth {
    mesh: Mesh,
    options: MetricOptions,
    unit: UnitCube,
    index: MeshIndex,
    samples: SurfaceSamples,
    sample_index: PointIndex,
    faces: Vec<FaceBound>,
}

impl GroundTruth {
    /// Prepares `gt` (a copy of it is kept) for scoring with `options`.
    pub fn new(gt: &Mesh, options: &MetricOptions) -> Result<GroundTruth> {
        options.validate()?;
        let unit = unit_cube_for(gt, options)?;
        let samples = sample_surface(gt, options.gt_samples, options.gt_sample_seed())?;
        let sample_index = PointIndex::new(samples.points(), gt.name())?;
        Ok(GroundTruth {
            mesh: gt.clone(),
            options: options.clone(),
            unit,
            index: MeshIndex::new(gt)?,
            samples,
            sample_index,
            faces: face_bounds(gt),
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
    /// The BVH over its triangles (closest points on the ground truth).
    pub fn mesh_index(&self) -> &MeshIndex {
        &self.index
    }
    /// Its surface samples `Q`.
    pub fn samples(&self) -> &SurfaceSamples {
        &self.samples
    }
    /// The k-d tree over `Q`.
    pub fn sample_index(&self) -> &PointIndex {
        &self.sample_index
    }

    /// The prediction's samples `P` for these options (seeded, so the same mesh always gives the
    /// same samples).
    pub fn sample_prediction(&self, pred: &Mesh) -> Result<SurfaceSamples> {
        sample_surface(
            pred,
            self.options.pred_samples,
            self.options.pred_sample_seed(),
        )
    }

    /// All four metrics of `pred`; `contact_point` (world frame, metres) enables `L_ROI`.
    pub fn evaluate(&self, pred: &Mesh, contact_point: Option<Point3<f64>>) -> Result<MeshMetrics> {
        let p = self.sample_prediction(pred)?;
        Ok(MeshMetrics {
            j: jaccard_index(pred, &self.mesh, self.options.jaccard_resolution)?,
            cd_ul1_mm: self.cd_ul1_mm(p.points()),
            l_pfd: self.l_pfd(p.points())?,
            l_roi: contact_point
                .map(|t| self.l_roi(p.points(), &t))
                .transpose()?,
        })
    }

    /// `L_PFD` (eq. `lpfd`), PyTorch3D's `point_mesh_face_distance` on the samples `points` of
    /// the prediction against the ground-truth triangles `F`, in the unit cube:
    ///
    /// `L_PFD = 1/|P| Σ_{p ∈ P} min_{f ∈ F} d(p, f)² + 1/|F| Σ_{f ∈ F} min_{p ∈ P} d(f, p)²`
    ///
    /// with `d` the exact point–triangle distance. Squared unit-cube units (world square metres
    /// divided by the unit cube's `scale²`).
    ///
    /// PyTorch3D ≥ 0.7 treats triangles smaller than its `min_triangle_area` (5·10⁻³ by default)
    /// as their edges only, which over-estimates `d` on fine meshes; this is the exact distance.
    pub fn l_pfd(&self, points: &[Point3<f64>]) -> Result<f64> {
        pfd(points, &self.index, &self.faces, &self.unit)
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
        let roi = roi_for(&self.mesh, &self.unit, contact_point, &self.options)?;
        Ok(roi_loss(points, &self.sample_index, &roi, &self.unit))
    }

    /// `CD_UL1` (eq. `cdul1`) of the prediction's samples `points` against `Q`, in the original
    /// scale:
    ///
    /// `CD_UL1 = 1/|P| Σ_{p ∈ P} min_{q ∈ Q} ‖p - q‖₁`
    ///
    /// Millimetres.
    pub fn cd_ul1_mm(&self, points: &[Point3<f64>]) -> f64 {
        1000.0 * l1_chamfer_sum(points, &self.sample_index) / points.len() as f64
    }

    /// `J(pred, ground truth)` on the options' grid (see [`volume_overlap`]).
    pub fn jaccard(&self, pred: &Mesh) -> Result<f64> {
        jaccard_index(pred, &self.mesh, self.options.jaccard_resolution)
    }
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

/// `L_PFD` of `pred` against `gt` alone (samples `P`, the ground truth's BVH and the samples'
/// k-d tree; no `Q`); see [`GroundTruth::l_pfd`]. Squared unit-cube units.
pub fn l_pfd(pred: &Mesh, gt: &Mesh, options: &MetricOptions) -> Result<f64> {
    options.validate()?;
    let unit = unit_cube_for(gt, options)?;
    let p = sample_surface(pred, options.pred_samples, options.pred_sample_seed())?;
    pfd(p.points(), &MeshIndex::new(gt)?, &face_bounds(gt), &unit)
}

/// `CD_UL1` of `pred` against `gt` alone (samples `P` and `Q`, `Q`'s k-d tree); see
/// [`GroundTruth::cd_ul1_mm`]. Millimetres.
pub fn cd_ul1_mm(pred: &Mesh, gt: &Mesh, options: &MetricOptions) -> Result<f64> {
    options.validate()?;
    let p = sample_surface(pred, options.pred_samples, options.pred_sample_seed())?;
    let q = sample_surface(gt, options.gt_samples, options.gt_sample_seed())?;
    let q_index = PointIndex::new(q.points(), gt.name())?;
    Ok(1000.0 * l1_chamfer_sum(p.points(), &q_index) / p.len() as f64)
}

/// `L_ROI` of `pred` against `gt` for the contact point `t` alone (samples `P` and `Q`, `Q`'s
/// k-d tree); see [`GroundTruth::l_roi`]. Squared unit-cube units.
pub fn l_roi(
    pred: &Mesh,
    gt: &Mesh,
    contact_point: &Point3<f64>,
    options: &MetricOptions,
) -> Result<f64> {
    options.validate()?;
    let unit = unit_cube_for(gt, options)?;
    let roi = roi_for(gt, &unit, contact_point, options)?;
    let p = sample_surface(pred, options.pred_samples, options.pred_sample_seed())?;
    let q = sample_surface(gt, options.gt_samples, options.gt_sample_seed())?;
    let q_index = PointIndex::new(q.points(), gt.name())?;
    Ok(roi_loss(p.points(), &q_index, &roi, &unit))
}
