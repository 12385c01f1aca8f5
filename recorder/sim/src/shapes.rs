//! Procedural template meshes: icospheres mapped onto star-shaped implicit solids, and surfaces of
//! revolution for shapes with a hole. Every generator returns a closed, consistently oriented
//! 2-manifold scaled to an exact bounding box, resting on `z = 0`, centred on the `z` axis.
//!
//! Hand-written: the meshes are simple enough (a few thousand vertices, analytic shapes) that a
//! meshing crate would add more weight than it saves.

use std::collections::HashMap;
use std::f64::consts::PI;

use nalgebra::{Point3, Vector3};

use crate::mesh::TriMesh;

/// Icosphere subdivision level used for the templates: 2562 vertices, 5120 triangles.
pub const TEMPLATE_ICOSPHERE_LEVEL: u32 = 4;

/// A unit icosphere with `level` midpoint subdivisions (`10 * 4^level + 2` vertices).
pub fn icosphere(level: u32) -> TriMesh {
    let t = (1.0 + 5f64.sqrt()) / 2.0;
    let mut vertices: Vec<Point3<f64>> = [
        (-1.0, t, 0.0),
        (1.0, t, 0.0),
        (-1.0, -t, 0.0),
        (1.0, -t, 0.0),
        (0.0, -1.0, t),
        (0.0, 1.0, t),
        (0.0, -1.0, -t),
        (0.0, 1.0, -t),
        (t, 0.0, -1.0),
        (t, 0.0, 1.0),
        (-t, 0.0, -1.0),
        (-t, 0.0, 1.0),
    ]
    .iter()
    .map(|&(x, y, z)| Point3::from(Vector3::new(x, y, z).normalize()))
    .collect();
    let mut triangles: Vec<[u32; 3]> = vec![
        [0, 11, 5],
        [0, 5, 1],
        [0, 1, 7],
        [0, 7, 10],
        [0, 10, 11],
        [1, 5, 9],
        [5, 11, 4],
        [11, 10, 2],
        [10, 7, 6],
        [7, 1, 8],
        [3, 9, 4],
        [3, 4, 2],
        [3, 2, 6],
        [3, 6, 8],
        [3, 8, 9],
        [4, 9, 5],
        [2, 4, 11],
        [6, 2, 10],
        [8, 6, 7],
        [9, 8, 1],
    ];
    for _ in 0..level {
        let mut midpoints: HashMap<(u32, u32), u32> = HashMap::new();
        let mut mid = |a: u32, b: u32, vertices: &mut Vec<Point3<f64>>| -> u32 {
            let key = (a.min(b), a.max(b));
            *midpoints.entry(key).or_insert_with(|| {
                let m = (vertices[a as usize].coords + vertices[b as usize].coords).normalize();
                vertices.push(Point3::from(m));
                (vertices.len() - 1) as u32
            })
        };
        let mut next = Vec::with_capacity(triangles.len() * 4);
        for &[a, b, c] in &triangles {
            let ab = mid(a, b, &mut vertices);
            let bc = mid(b, c, &mut vertices);
            let ca = mid(c, a, &mut vertices);
            next.extend_from_slice(&[[a, ab, ca], [b, bc, ab], [c, ca, bc], [ab, bc, ca]]);
        }
        triangles = next;
    }
    let mut m = TriMesh::new(vertices, triangles);
    if m.volume() < 0.0 {
        m.flip_orientation();
    }
    m
}

/// Maps the unit icosphere onto the boundary of a solid given by `inside(p)`: each vertex
/// direction `d` becomes `center + r(d) d`, where `r(d)` is the outermost boundary crossing
/// along the ray within `r_max` (found by an inward march and bisection). For a star-shaped
/// solid this is its exact boundary; otherwise it is the star-shaped hull seen from `center`.
/// The radial map is injective, so the result stays a closed, embedded, oriented manifold.
pub fn radial_mesh(
    level: u32,
    center: Point3<f64>,
    r_max: f64,
    inside: impl Fn(&Point3<f64>) -> bool,
) -> TriMesh {
    let mut m = icosphere(level);
    const MARCH_STEPS: usize = 200;
    for v in &mut m.vertices {
        let d = v.coords;
        // March inward from r_max to the first inside sample.
        let mut hi = r_max;
        let mut lo = 0.0;
        for k in (0..MARCH_STEPS).rev() {
            let r = r_max * k as f64 / MARCH_STEPS as f64;
            if inside(&(center + d * r)) {
                lo = r;
                hi = r_max * (k + 1) as f64 / MARCH_STEPS as f64;
                break;
            }
        }
        for _ in 0..40 {
            let mid = 0.5 * (lo + hi);
            if inside(&(center + d * mid)) {
                lo = mid;
            } else {
                hi = mid;
            }
        }
        // Keep a minimum radius so no direction collapses onto the centre.
        let r = (0.5 * (lo + hi)).max(1e-3 * r_max);
        *v = center + d * r;
    }
    m
}

/// A closed surface of revolution about `z` from a closed profile loop of `(radius, z)` points
/// (all radii > 0), with `segments` steps around the axis. Topologically a torus.
pub fn revolve_closed_profile(profile: &[(f64, f64)], segments: usize) -> TriMesh {
    let m_len = profile.len();
    let mut vertices = Vec::with_capacity(segments * m_len);
    for i in 0..segments {
        let phi = 2.0 * PI * i as f64 / segments as f64;
        let (s, c) = phi.sin_cos();
        for &(r, z) in profile {
            vertices.push(Point3::new(r * c, r * s, z));
        }
    }
    let idx = |i: usize, j: usize| ((i % segments) * m_len + (j % m_len)) as u32;
    let mut triangles = Vec::with_capacity(2 * segments * m_len);
    for i in 0..segments {
        for j in 0..m_len {
            let (a, b, c, d) = (idx(i, j), idx(i + 1, j), idx(i + 1, j + 1), idx(i, j + 1));
            triangles.push([a, b, c]);
            triangles.push([a, c, d]);
        }
    }
    let mut m = TriMesh::new(vertices, triangles);
    if m.volume() < 0.0 {
        m.flip_orientation();
    }
    m
}

/// Rescales `mesh` so its bounding box is exactly `extent_m` and places it with its lowest point
/// on `z = 0`, centred on the `z` axis.
pub fn fit_to_box(mesh: &mut TriMesh, extent_m: Vector3<f64>) {
    let Some(bb) = mesh.bounding_box() else {
        return;
    };
    let c = bb.center();
    mesh.translate(-c.coords);
    let e = bb.extent();
    mesh.scale_axes(Vector3::new(
        extent_m.x / e.x,
        extent_m.y / e.y,
        extent_m.z / e.z,
    ));
    mesh.translate(Vector3::new(0.0, 0.0, 0.5 * extent_m.z));
}

/// Polynomial smooth minimum (union of signed distances) with blend radius `k`.
fn smin(a: f64, b: f64, k: f64) -> f64 {
    let h = (k - (a - b).abs()).max(0.0) / k;
    a.min(b) - h * h * k * 0.25
}

/// Polynomial smooth maximum (intersection of signed distances) with blend radius `k`.
fn smax(a: f64, b: f64, k: f64) -> f64 {
    -smin(-a, -b, k)
}

/// Approximate signed distance to an axis-aligned ellipsoid.
fn ellipsoid(p: &Point3<f64>, c: [f64; 3], r: [f64; 3]) -> f64 {
    let q = Vector3::new(
        (p.x - c[0]) / r[0],
        (p.y - c[1]) / r[1],
        (p.z - c[2]) / r[2],
    );
    (q.norm() - 1.0) * r[0].min(r[1]).min(r[2])
}

/// Superellipsoid `|x|^e + |y|^e + |z|^e = 1` level (negative inside).
fn superellipsoid(p: &Point3<f64>, e: f64) -> f64 {
    (p.x.abs().powf(e) + p.y.abs().powf(e) + p.z.abs().powf(e)).powf(1.0 / e) - 1.0
}

/// Rounded cylinder of radius 1 and half-height 1 (`e` controls the edge rounding).
fn rounded_cylinder(p: &Point3<f64>, e: f64) -> f64 {
    ((p.x * p.x + p.y * p.y).powf(e / 2.0) + p.z.abs().powf(e)).powf(1.0 / e) - 1.0
}

/// The template shape families.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub enum ShapeKind {
    /// A sphere.
    Sphere,
    /// A sphere with shallow craters (plush moon).
    CrateredSphere,
    /// A sphere with panel seams (volleyball).
    PanelBall,
    /// A dome (half sphere) with a rounded rim.
    HalfSphere,
    /// A cylinder with rounded edges; `edge_exponent` larger is sharper.
    Cylinder {
        /// Superquadric exponent of the edge (3 = pouf-like, 12 = sharp).
        edge_exponent: u8,
    },
    /// A tube with a through hole (toilet paper roll).
    HollowRoll,
    /// A box with rounded edges and corners; `edge_exponent` larger is sharper.
    RoundedBox {
        /// Superquadric exponent of the edges (4 = plush, 10 = foam).
        edge_exponent: u8,
    },
    /// A pillow: flat superelliptic outline, thickness tapering to the seams.
    Pillow,
    /// A square pyramid.
    Pyramid,
    /// A pizza slice: circular sector with a raised crust.
    PizzaSlice,
    /// A plush octopus: dome head and eight tentacle lobes.
    Octopus,
    /// A plush turtle: shell, head, four flippers and a tail.
    Turtle,
    /// A bunny: body, head, ears, paws and tail.
    Bunny,
    /// A puffy heart standing in the x–z plane.
    Heart,
}

/// Builds the template mesh of a shape family with bounding box `extent_m` (x, y, z), resting on
/// `z = 0` and centred on the `z` axis.
pub fn build_shape(kind: ShapeKind, extent_m: Vector3<f64>) -> TriMesh {
    let lvl = TEMPLATE_ICOSPHERE_LEVEL;
    let o = Point3::origin();
    let mut m = match kind {
        ShapeKind::Sphere => radial_mesh(lvl, o, 1.5, |p| p.coords.norm() < 1.0),
        ShapeKind::CrateredSphere => {
            let craters: [([f64; 3], f64, f64); 7] = [
                ([0.3, 0.5, 0.81], 0.30, 0.05),
                ([-0.6, 0.2, 0.77], 0.22, 0.04),
                ([0.8, -0.4, 0.44], 0.25, 0.045),
                ([-0.2, -0.9, 0.38], 0.18, 0.035),
                ([-0.7, -0.5, -0.5], 0.28, 0.05),
                ([0.1, 0.95, -0.3], 0.2, 0.04),
                ([0.5, 0.1, -0.86], 0.3, 0.05),
            ];
            radial_mesh(lvl, o, 1.5, move |p| {
                let r = p.coords.norm();
                if r < 1e-9 {
                    return true;
                }
                let d = p.coords / r;
                let mut surface = 1.0;
                for (c, width, depth) in craters {
                    let cd = Vector3::from(c).normalize();
                    let ang = d.dot(&cd).clamp(-1.0, 1.0).acos() / width;
                    // Bowl with a slight raised rim.
                    surface += depth
                        * (-(-(ang * ang) * 2.0).exp() + 0.35 * (-(ang - 1.1).powi(2) * 8.0).exp());
                }
                r < surface
            })
        }
        ShapeKind::PanelBall => radial_mesh(lvl, o, 1.5, |p| {
            let r = p.coords.norm();
            if r < 1e-9 {
                return true;
            }
            let d = p.coords / r;
            // Seams of three orthogonal panel bands.
            let seam = |a: f64, b: f64| {
                (-((a.abs() - 0.33) / 0.035).powi(2)).exp() * (b.abs() > 0.2) as u8 as f64
            };
            let grooves = seam(d.x, d.y) + seam(d.y, d.z) + seam(d.z, d.x);
            r < 1.0 - 0.012 * grooves.min(1.0)
        }),
        ShapeKind::HalfSphere => radial_mesh(lvl, Point3::new(0.0, 0.0, 0.35), 1.6, |p| {
            smax(p.coords.norm() - 1.0, -p.z, 0.12) < 0.0
        }),
        ShapeKind::Cylinder { edge_exponent } => {
            let e = f64::from(edge_exponent);
            radial_mesh(lvl, o, 1.6, move |p| rounded_cylinder(p, e) < 0.0)
        }
        ShapeKind::RoundedBox { edge_exponent } => {
            let e = f64::from(edge_exponent);
            radial_mesh(lvl, o, 1.8, move |p| superellipsoid(p, e) < 0.0)
        }
        ShapeKind::Pillow => radial_mesh(lvl, o, 1.5, |p| {
            let rho = (p.x.abs().powi(4) + p.y.abs().powi(4)).powf(0.25);
            if rho >= 1.0 {
                return false;
            }
            let thickness = (1.0 - rho.powi(4)).sqrt();
            p.z.abs() < thickness.max(0.02)
        }),
        ShapeKind::Pyramid => radial_mesh(lvl, Point3::new(0.0, 0.0, 0.25), 1.6, |p| {
            let s = 1.0 / 2f64.sqrt();
            let side = ((p.x.abs() + p.z - 1.0) * s).max((p.y.abs() + p.z - 1.0) * s);
            smax(side, -p.z, 0.04) < 0.0
        }),
        ShapeKind::PizzaSlice => {
            let half_angle = 24f64.to_radians();
            radial_mesh(lvl, Point3::new(0.55, 0.0, 0.3), 1.5, move |p| {
                let r = (p.x * p.x + p.y * p.y).sqrt();
                let theta = p.y.atan2(p.x);
                if p.x <= 0.0 || theta.abs() > half_angle || r > 1.0 || p.z < 0.0 {
                    return false;
                }
                let t = ((r - 0.78) / 0.17).clamp(0.0, 1.0);
                let crust = t * t * (3.0 - 2.0 * t);
                p.z < 0.6 + 0.4 * crust
            })
        }
        ShapeKind::Octopus => radial_mesh(lvl, Point3::new(0.0, 0.0, 0.3), 2.0, |p| {
            let mut d = ellipsoid(p, [0.0, 0.0, 0.55], [0.55, 0.55, 0.5]);
            for j in 0..8 {
                let a = PI / 4.0 * j as f64 + PI / 8.0;
                let (s, c) = a.sin_cos();
                // Tentacle: ellipsoid elongated along its radial direction (rotate p into it).
                let q = Point3::new(c * p.x + s * p.y, -s * p.x + c * p.y, p.z);
                d = smin(d, ellipsoid(&q, [0.62, 0.0, 0.13], [0.42, 0.16, 0.13]), 0.1);
            }
            d < 0.0
        }),
        ShapeKind::Turtle => radial_mesh(lvl, Point3::new(0.0, 0.0, 0.3), 2.0, |p| {
            let mut d = ellipsoid(p, [0.0, 0.0, 0.22], [0.7, 0.58, 0.55]);
            d = d
                .max(-(p.z - 0.05) * 0.5)
                .min(ellipsoid(p, [0.0, 0.0, 0.15], [0.66, 0.54, 0.12]));
            d = smin(d, ellipsoid(p, [0.88, 0.0, 0.22], [0.24, 0.17, 0.15]), 0.08);
            for (x, y) in [(0.42, 0.62), (0.42, -0.62), (-0.45, 0.55), (-0.45, -0.55)] {
                d = smin(d, ellipsoid(p, [x, y, 0.1], [0.24, 0.3, 0.08]), 0.08);
            }
            d = smin(
                d,
                ellipsoid(p, [-0.82, 0.0, 0.12], [0.16, 0.08, 0.07]),
                0.05,
            );
            d < 0.0
        }),
        ShapeKind::Bunny => radial_mesh(lvl, Point3::new(0.0, 0.0, 0.5), 2.0, |p| {
            let mut d = ellipsoid(p, [-0.1, 0.0, 0.4], [0.55, 0.45, 0.42]);
            d = smin(d, ellipsoid(p, [0.32, 0.0, 0.85], [0.28, 0.24, 0.26]), 0.12);
            for y in [0.1, -0.1] {
                d = smin(d, ellipsoid(p, [0.22, y, 1.3], [0.1, 0.07, 0.32]), 0.06);
            }
            for y in [0.18, -0.18] {
                d = smin(d, ellipsoid(p, [0.42, y, 0.1], [0.18, 0.09, 0.1]), 0.06);
            }
            d = smin(d, ellipsoid(p, [-0.66, 0.0, 0.4], [0.13, 0.13, 0.13]), 0.05);
            d < 0.0
        }),
        ShapeKind::Heart => radial_mesh(lvl, o, 2.0, |p| {
            // Taubin's heart surface with z up and y the thickness axis.
            let (x, y, z) = (p.x, p.y, p.z);
            let a = x * x + 2.25 * y * y + z * z - 1.0;
            a * a * a - x * x * z * z * z - 0.1125 * y * y * z * z * z < 0.0
        }),
        ShapeKind::HollowRoll => {
            // Rounded-rectangle cross-section in (radius, z), unit outer radius and height.
            let (r_in, r_out, h, corner) = (0.4, 1.0, 1.0, 0.06);
            let profile = rounded_rect_loop(r_in, r_out, 0.0, h, corner, 40);
            revolve_closed_profile(&profile, 64)
        }
    };
    fit_to_box(&mut m, extent_m);
    m
}

/// A closed loop of `n` points around a rounded rectangle `[r0, r1] x [z0, z1]` with corner
/// radius `c`, counter-clockwise in the (r, z) plane, evenly spaced by arc length.
fn rounded_rect_loop(r0: f64, r1: f64, z0: f64, z1: f64, c: f64, n: usize) -> Vec<(f64, f64)> {
    let w = r1 - r0 - 2.0 * c;
    let h = z1 - z0 - 2.0 * c;
    let arc = 0.5 * PI * c;
    let perimeter = 2.0 * (w + h) + 4.0 * arc;
    // Segments: bottom (→ +r), corner, right (→ +z), corner, top (→ -r), corner, left (→ -z), corner.
    let point_at = |mut s: f64| -> (f64, f64) {
        let corner_pt = |cx: f64, cz: f64, a0: f64, s: f64| {
            let a = a0 + s / c;
            (cx + c * a.cos(), cz + c * a.sin())
        };
        if s < w {
            return (r0 + c + s, z0);
        }
        s -= w;
        if s < arc {
            return corner_pt(r1 - c, z0 + c, -0.5 * PI, s);
        }
        s -= arc;
        if s < h {
            return (r1, z0 + c + s);
        }
        s -= h;
        if s < arc {
            return corner_pt(r1 - c, z1 - c, 0.0, s);
        }
        s -= arc;
        if s < w {
            return (r1 - c - s, z1);
        }
        s -= w;
        if s < arc {
            return corner_pt(r0 + c, z1 - c, 0.5 * PI, s);
        }
        s -= arc;
        if s < h {
            return (r0, z1 - c - s);
        }
        s -= h;
        corner_pt(r0 + c, z0 + c, PI, s.min(arc))
    };
    (0..n)
        .map(|i| point_at(perimeter * i as f64 / n as f64))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn icosphere_is_closed_with_expected_counts() {
        for level in 0..=4 {
            let m = icosphere(level);
            assert_eq!(m.vertices.len(), 10 * 4usize.pow(level) + 2);
            assert!(
                m.is_closed_manifold(),
                "level {level}: {:?}",
                m.manifold_defect()
            );
        }
        let m = icosphere(4);
        assert!((m.volume() - 4.0 / 3.0 * PI).abs() / (4.0 / 3.0 * PI) < 0.01);
    }

    #[test]
    fn radial_sphere_and_box_have_the_requested_extent() {
        let ext = Vector3::new(0.2, 0.1, 0.05);
        let m = build_shape(ShapeKind::RoundedBox { edge_exponent: 10 }, ext);
        let bb = m.bounding_box().unwrap();
        assert!((bb.extent() - ext).norm() < 1e-12);
        assert!(bb.min.z.abs() < 1e-12);
        // A p=10 superellipsoid fills most of its box.
        let fill = m.volume() / (ext.x * ext.y * ext.z);
        assert!(fill > 0.85 && fill < 1.0, "fill {fill}");
        let s = build_shape(ShapeKind::Sphere, Vector3::new(0.2, 0.2, 0.2));
        let v = 4.0 / 3.0 * PI * 0.1f64.powi(3);
        assert!((s.volume() - v).abs() / v < 0.01);
    }

    #[test]
    fn hollow_roll_has_a_hole() {
        let m = build_shape(ShapeKind::HollowRoll, Vector3::new(0.105, 0.105, 0.095));
        assert!(m.is_closed_manifold(), "{:?}", m.manifold_defect());
        // Euler characteristic of a torus is 0.
        let v = m.vertices.len() as i64;
        let f = m.triangles.len() as i64;
        assert_eq!(v - 3 * f / 2 + f, 0);
        // Volume of a tube, minus rounded corners.
        let tube = PI * (0.0525f64.powi(2) - 0.021f64.powi(2)) * 0.095;
        assert!(
            (m.volume() - tube).abs() / tube < 0.03,
            "{} vs {tube}",
            m.volume()
        );
        // Nothing on the axis: a vertical ray through the centre misses.
        assert!(
            m.ray_intersect(&Point3::new(0.0, 0.0, 1.0), &-Vector3::z())
                .is_none()
        );
    }
}
