//! `flexrec-recon` end to end, in one test binary:
//!
//! - the mesh metrics against references they do not share code with: analytic volumes, exact
//!   mesh booleans from outside (Python `trimesh` + `manifold3d`, from the virtualenv
//!   `.ci/setup` creates: `$FLEXREC_VENV`, default `/var/tmp/flexrec-venv`), and brute-force
//!   O(N·M) loops written plainly here;
//! - the model (`model`): training lowers the loss, checkpoints round-trip and resume;
//! - ONNX models (`onnx`): flexrec's own exported and lab-style ones through ONNX Runtime;
//! - the data pipeline (`pipeline`): record, align, export, train, the plugin, `flexrec eval`.

#[path = "recon/model.rs"]
mod model;
#[path = "recon/onnx.rs"]
mod onnx;

/// A model small enough to train in seconds (the `model` and `onnx` tests).
fn tiny_arch(
    kind: flexrec_recon::model::InputKind,
    flow_blocks: usize,
    decimate_to: usize,
) -> flexrec_recon::model::ArchConfig {
    flexrec_recon::model::ArchConfig::builder(kind)
        .embed(16)
        .heads(2)
        .ffn(32)
        .shape_code(8)
        .shape_hidden(16)
        .point_hidden(8)
        .point_graph(16)
        .knn(4)
        .cloud_points(48)
        .flow_blocks(flow_blocks)
        .flow_hidden(24)
        .decimate_to(decimate_to)
        .build()
        .unwrap()
}

use std::f64::consts::PI;
use std::path::{Path, PathBuf};
use std::process::Command;

use flexrec_recon::metrics::{
    self, EvalFrame, GroundTruth, MetricOptions, Normalisation, deformation_level, jaccard_index,
    volume_overlap,
};
use flexrec_recon::sampling::sample_surface;
use flexrec_recon::spatial::MeshIndex;
use flexrec_recon::{Mesh, ReconError, UnitCube};
use flexrec_sim::{World, WorldConfig};
use nalgebra::{Point3, Vector3};

// ---------------------------------------------------------------------------------------------
// Test meshes.

/// An icosphere of `level` midpoint subdivisions (`10·4^level + 2` vertices), counter-clockwise
/// seen from outside.
fn icosphere(level: u32, center: Point3<f64>, radius: f64, what: &str) -> Mesh {
    let unit = flexrec_sim::shapes::icosphere(level);
    let vertices = unit
        .vertices
        .iter()
        .map(|d| center + d.coords * radius)
        .collect();
    Mesh::new(vertices, unit.triangles, what).expect("valid icosphere")
}

/// An axis-aligned box, counter-clockwise seen from outside.
/// An axis-aligned box, counter-clockwise seen from outside.
fn cuboid(min: [f64; 3], max: [f64; 3], what: &str) -> Mesh {
    Mesh::cuboid(min, max, what).expect("valid box")
}

fn translated(m: &Mesh, by: Vector3<f64>, what: &str) -> Mesh {
    m.with_vertices(m.vertices().iter().map(|p| p + by).collect(), what)
        .expect("translated mesh")
}

/// A simulated poking session: the template at rest in the world and deformed frames (the
/// middle of each poke's hold, and the middle of the first press) with their contact points.
struct SimObject {
    name: String,
    template: Mesh,
    frames: Vec<(Mesh, Point3<f64>)>,
}

fn sim_object(object: &str) -> SimObject {
    let world = World::new(WorldConfig::new(object).seed(1)).expect("simulated world");
    let rest = world
        .state_at(world.session_start_ltc_ns())
        .object_mesh_world;
    let template = Mesh::new(rest.vertices, rest.triangles, format!("{object} template"))
        .expect("template mesh");
    let plan = world.poke_plan().expect("a poke session");
    let mut instants: Vec<(String, f64)> = plan
        .cycles
        .iter()
        .enumerate()
        .map(|(i, c)| (format!("hold {i}"), 0.5 * (c.press_end_s + c.hold_end_s)))
        .collect();
    let c0 = plan.cycles[0];
    instants.push(("press 0".into(), 0.5 * (c0.contact_s + c0.press_end_s)));
    let frames = instants
        .into_iter()
        .map(|(label, t_s)| {
            let t_ns = world.protocol_start_ltc_ns() + (t_s * 1e9).round() as i64;
            let state = world.state_at(t_ns);
            let contact = state.contact.expect("poke contact");
            assert!(
                contact.in_contact && contact.indentation_m > 0.0,
                "{object} {label}: not in contact at t = {t_s} s"
            );
            let m = state.object_mesh_world;
            let mesh = Mesh::new(m.vertices, m.triangles, format!("{object} {label}"))
                .expect("deformed mesh");
            (mesh, contact.point_world)
        })
        .collect();
    SimObject {
        name: object.into(),
        template,
        frames,
    }
}

// ---------------------------------------------------------------------------------------------
// Brute-force references.

/// Closest point of triangle `abc` to `p` (Ericson, Real-Time Collision Detection, 5.1.5).
fn closest_on_triangle(
    p: Point3<f64>,
    a: Point3<f64>,
    b: Point3<f64>,
    c: Point3<f64>,
) -> Point3<f64> {
    let (ab, ac, ap) = (b - a, c - a, p - a);
    let (d1, d2) = (ab.dot(&ap), ac.dot(&ap));
    if d1 <= 0.0 && d2 <= 0.0 {
        return a;
    }
    let bp = p - b;
    let (d3, d4) = (ab.dot(&bp), ac.dot(&bp));
    if d3 >= 0.0 && d4 <= d3 {
        return b;
    }
    let vc = d1 * d4 - d3 * d2;
    if vc <= 0.0 && d1 >= 0.0 && d3 <= 0.0 {
        return a + ab * (d1 / (d1 - d3));
    }
    let cp = p - c;
    let (d5, d6) = (ab.dot(&cp), ac.dot(&cp));
    if d6 >= 0.0 && d5 <= d6 {
        return c;
    }
    let vb = d5 * d2 - d1 * d6;
    if vb <= 0.0 && d2 >= 0.0 && d6 <= 0.0 {
        return a + ac * (d2 / (d2 - d6));
    }
    let va = d3 * d6 - d5 * d4;
    if va <= 0.0 && (d4 - d3) >= 0.0 && (d5 - d6) >= 0.0 {
        return b + (c - b) * ((d4 - d3) / ((d4 - d3) + (d5 - d6)));
    }
    let denom = 1.0 / (va + vb + vc);
    a + ab * (vb * denom) + ac * (vc * denom)
}

fn tri_dist2(p: Point3<f64>, m: &Mesh, t: usize) -> f64 {
    let [a, b, c] = m.triangle_points(t);
    (closest_on_triangle(p, a, b, c) - p).norm_squared()
}

fn brute_l_pfd(p: &[Point3<f64>], gt: &Mesh, scale: f64) -> f64 {
    let nf = gt.triangles().len();
    let mut p_term = 0.0;
    for &q in p {
        let mut best = f64::INFINITY;
        for t in 0..nf {
            best = best.min(tri_dist2(q, gt, t));
        }
        p_term += best;
    }
    let mut f_term = 0.0;
    for t in 0..nf {
        let mut best = f64::INFINITY;
        for &q in p {
            best = best.min(tri_dist2(q, gt, t));
        }
        f_term += best;
    }
    (p_term / p.len() as f64 + f_term / nf as f64) / (scale * scale)
}

fn brute_cd_ul1_mm(p: &[Point3<f64>], q: &[Point3<f64>]) -> f64 {
    let mut sum = 0.0;
    for a in p {
        let mut best = f64::INFINITY;
        for b in q {
            best = best.min((a.x - b.x).abs() + (a.y - b.y).abs() + (a.z - b.z).abs());
        }
        sum += best;
    }
    1000.0 * sum / p.len() as f64
}

#[allow(clippy::too_many_arguments)]
fn brute_l_roi(
    p: &[Point3<f64>],
    q: &[Point3<f64>],
    contact: Point3<f64>,
    eps_unit: f64,
    height_fraction: f64,
    gt: &Mesh,
    unit: &UnitCube,
) -> f64 {
    let zmin = gt
        .vertices()
        .iter()
        .map(|v| v.z)
        .fold(f64::INFINITY, f64::min);
    let zmax = gt
        .vertices()
        .iter()
        .map(|v| v.z)
        .fold(f64::NEG_INFINITY, f64::max);
    // In the unit cube, as the paper computes it.
    let t = unit.to_unit(&contact);
    let floor = unit
        .to_unit(&Point3::new(
            0.0,
            0.0,
            zmin + height_fraction * (zmax - zmin),
        ))
        .z;
    let qn: Vec<Point3<f64>> = q.iter().map(|x| unit.to_unit(x)).collect();
    let mut sum = 0.0;
    for a in p.iter().map(|x| unit.to_unit(x)) {
        if (a - t).norm() <= eps_unit && a.z > floor {
            let mut best = f64::INFINITY;
            for b in &qn {
                best = best.min((a - b).norm_squared());
            }
            sum += best;
        }
    }
    sum / p.len() as f64
}

fn assert_rel(what: &str, got: f64, want: f64, tol: f64) {
    let rel = (got - want).abs() / want.abs().max(1e-300);
    assert!(
        rel <= tol,
        "{what}: got {got:.12e}, reference {want:.12e}, relative error {rel:.3e} > {tol:.1e}"
    );
}

// ---------------------------------------------------------------------------------------------
// Jaccard index against analytic volumes.

#[test]
fn jaccard_of_offset_spheres_matches_the_lens_volume() {
    let r = 0.05;
    let c = Point3::new(0.42, -0.17, 0.81);
    let dir = Vector3::new(1.0, 0.6, 0.3).normalize();
    let a = icosphere(6, c, r, "sphere A");
    let res = metrics::DEFAULT_JACCARD_RESOLUTION;
    let mut report = Vec::new();
    for d_over_r in [0.1, 0.5, 1.0, 1.5, 1.9] {
        let d = d_over_r * r;
        let b = icosphere(6, c + dir * d, r, "sphere B");
        let lens = PI * (4.0 * r + d) * (2.0 * r - d).powi(2) / 12.0;
        let union = 2.0 * 4.0 / 3.0 * PI * r.powi(3) - lens;
        let want = lens / union;
        let o = volume_overlap(&a, &b, res).unwrap();
        let got = o.jaccard();
        report.push(format!("d = {d_over_r} r: J {got:.6} analytic {want:.6}"));
        assert_eq!(o.open_columns, 0, "closed spheres, d = {d_over_r} r");
        assert_rel(
            &format!("J of spheres offset by {d_over_r} r (resolution {res})"),
            got,
            want,
            0.005,
        );
        // The grid's own volume against the polyhedron's (exact, divergence theorem).
        assert_rel("grid volume of sphere A", o.volume_a, a.volume(), 0.002);
    }
    eprintln!("{}", report.join("\n"));
}

#[test]
fn jaccard_of_boxes_is_exact() {
    // Faces on cell boundaries: the grid integrates exactly.
    let a = cuboid([0.0, 0.0, 0.0], [1.0, 1.0, 1.0], "box A");
    let b = cuboid([0.25, 0.5, 0.2], [1.25, 1.5, 1.2], "box B");
    let o = volume_overlap(&a, &b, 120).unwrap();
    let (inter, union) = (0.75 * 0.5 * 0.8, 2.0 - 0.75 * 0.5 * 0.8);
    assert_rel("aligned boxes: intersection", o.intersection, inter, 1e-12);
    assert_rel("aligned boxes: union", o.union, union, 1e-12);
    assert_rel("aligned boxes: J", o.jaccard(), inter / union, 1e-12);

    // Faces anywhere: each box's footprint is off by less than one column per side.
    let a = cuboid([0.013, -0.021, 0.3], [0.117, 0.061, 0.41], "box A");
    let b = cuboid([0.052, 0.0, 0.33], [0.149, 0.097, 0.45], "box B");
    let res = metrics::DEFAULT_JACCARD_RESOLUTION;
    let o = volume_overlap(&a, &b, res).unwrap();
    let (ia, ib) = ([0.052, 0.0, 0.33], [0.117, 0.061, 0.41]);
    let inter: f64 = (0..3).map(|k| ib[k] - ia[k]).product();
    let (va, vb) = (a.volume(), b.volume());
    let want = inter / (va + vb - inter);
    let cell = (0.149f64 - 0.013).max(0.097 + 0.021) / res as f64;
    for (what, got, exact, (wx, wy, h)) in [
        ("volume A", o.volume_a, va, (0.104, 0.082, 0.11)),
        ("volume B", o.volume_b, vb, (0.097, 0.097, 0.12)),
        ("intersection", o.intersection, inter, (0.065, 0.061, 0.08)),
    ] {
        let bound = (cell * (wx + wy) + cell * cell) * h;
        assert!(
            (got - exact).abs() <= bound,
            "boxes: {what} {got:.9e} vs exact {exact:.9e}: error above the grid bound {bound:.3e}"
        );
    }
    assert_rel("unaligned boxes: J", o.jaccard(), want, 0.005);
}

#[test]
fn jaccard_of_identical_nested_and_disjoint_meshes() {
    let r = 0.04;
    let c = Point3::new(0.1, 0.2, 0.3);
    let a = icosphere(4, c, r, "sphere");
    assert_eq!(
        jaccard_index(&a, &a.clone(), 64).unwrap(),
        1.0,
        "identical spheres"
    );
    assert_eq!(deformation_level(&a, &a, 64).unwrap(), 0.0);
    // Bounding boxes overlap in x–y, the spheres do not touch.
    let b = icosphere(
        4,
        c + Vector3::new(1.5 * r, 1.5 * r, 0.0),
        r,
        "diagonal sphere",
    );
    let o = volume_overlap(&a, &b, 128).unwrap();
    assert_eq!(o.intersection, 0.0, "disjoint spheres: {o:?}");
    assert_eq!(o.jaccard(), 0.0);
    assert_eq!(deformation_level(&a, &b, 128).unwrap(), 1.0);
    // A sphere inside another: J = (r₁/r₂)³ for the polyhedra up to the grid.
    let inner = icosphere(
        5,
        c + Vector3::new(0.005, -0.004, 0.01),
        0.5 * r,
        "inner sphere",
    );
    let outer = icosphere(5, c, r, "outer sphere");
    let j = jaccard_index(&inner, &outer, 128).unwrap();
    assert_rel(
        "nested spheres: J",
        j,
        inner.volume() / outer.volume(),
        0.005,
    );
}

// ---------------------------------------------------------------------------------------------
// Jaccard index against exact booleans from outside.

fn venv_python() -> PathBuf {
    let venv = std::env::var_os("FLEXREC_VENV")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from("/var/tmp/flexrec-venv"));
    let python = venv.join("bin").join("python");
    assert!(
        python.exists(),
        "{} is missing: run `bash .ci/setup` (or set FLEXREC_VENV)",
        python.display()
    );
    python
}

fn write_obj(path: &Path, m: &Mesh) {
    let mut s = String::with_capacity(64 * (m.vertices().len() + m.triangles().len()));
    for v in m.vertices() {
        // `{}` prints the shortest decimal that reads back to the same f64.
        s.push_str(&format!("v {} {} {}\n", v.x, v.y, v.z));
    }
    for [a, b, c] in m.triangles() {
        s.push_str(&format!("f {} {} {}\n", a + 1, b + 1, c + 1));
    }
    std::fs::write(path, s).unwrap_or_else(|e| panic!("cannot write {}: {e}", path.display()));
}

/// Exact `(V(A), V(B), V(A ∩ B), V(A ∪ B))` of each pair from manifold3d.
fn exact_boolean_volumes(pairs: &[(&Mesh, &Mesh)]) -> Vec<[f64; 4]> {
    let dir = tempfile::tempdir().expect("temp dir");
    let script =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../../tests/python/mesh_boolean_volumes.py");
    let mut cmd = Command::new(venv_python());
    cmd.arg(&script);
    for (i, (a, b)) in pairs.iter().enumerate() {
        for (k, m) in [(0, a), (1, b)] {
            let path = dir.path().join(format!("pair{i}-{k}.obj"));
            write_obj(&path, m);
            cmd.arg(&path);
        }
    }
    let out = cmd.output().expect("run the boolean script");
    assert!(
        out.status.success(),
        "{cmd:?} failed ({}):\n{}\n{}",
        out.status,
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    let json: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap_or_else(|e| {
        panic!(
            "boolean script output is not JSON ({e}): {}",
            String::from_utf8_lossy(&out.stdout)
        )
    });
    let rows = json.as_array().expect("a JSON list");
    assert_eq!(rows.len(), pairs.len(), "one result per pair");
    rows.iter()
        .map(|r| {
            ["volume_a", "volume_b", "intersection", "union"]
                .map(|k| r[k].as_f64().unwrap_or_else(|| panic!("no {k} in {r}")))
        })
        .collect()
}

#[test]
fn jaccard_matches_exact_booleans_on_simulated_deformations() {
    let objects: Vec<SimObject> = [
        "sponge",
        "plush_volleyball",
        "foam_cylinder",
        "printed_bunny",
    ]
    .iter()
    .map(|o| sim_object(o))
    .collect();
    // Template against each deformed frame; two frames against each other; a frame against the
    // template shifted sideways (a lower J, which discriminates more).
    let mut owned: Vec<(Mesh, Mesh)> = Vec::new();
    for o in &objects {
        for (gt, _) in &o.frames {
            owned.push((o.template.clone(), gt.clone()));
        }
        owned.push((o.frames[0].0.clone(), o.frames[1].0.clone()));
        let ext = o.template.bounding_box().extent();
        let shift = Vector3::new(0.08 * ext.x, -0.05 * ext.y, 0.03 * ext.z);
        owned.push((
            translated(&o.template, shift, &format!("{} template shifted", o.name)),
            o.frames[0].0.clone(),
        ));
    }
    let pairs: Vec<(&Mesh, &Mesh)> = owned.iter().map(|(a, b)| (a, b)).collect();
    let exact = exact_boolean_volumes(&pairs);
    let res = metrics::DEFAULT_JACCARD_RESOLUTION;
    let mut report = Vec::new();
    let mut failures = Vec::new();
    for ((a, b), [va, vb, vi, vu]) in pairs.iter().zip(&exact) {
        let o = volume_overlap(a, b, res).unwrap();
        let (got, want) = (o.jaccard(), vi / vu);
        let rel = (got - want).abs() / want;
        let line = format!(
            "{:<34} vs {:<22} J {got:.5} exact {want:.5} (rel {rel:.1e}); V {:.4e}/{:.4e} exact {va:.4e}/{vb:.4e} m³",
            a.name(),
            b.name(),
            o.volume_a,
            o.volume_b
        );
        if rel > 0.01
            || (o.volume_a - va).abs() / va > 0.01
            || (o.volume_b - vb).abs() / vb > 0.01
            || (deformation_level(a, b, res).unwrap() - (1.0 - got)).abs() > 1e-15
        {
            failures.push(line.clone());
        }
        report.push(line);
    }
    eprintln!("{}", report.join("\n"));
    assert!(
        failures.is_empty(),
        "J or volumes off exact booleans (both within 1 %):\n{}",
        failures.join("\n")
    );
    // The deformations are real: the template differs from every deformed frame.
    for (line, [_, _, vi, vu]) in report.iter().zip(&exact) {
        if line.contains("template ") && !line.contains("shifted") {
            assert!(vi / vu < 0.999, "no deformation to speak of: {line}");
        }
    }
}

// ---------------------------------------------------------------------------------------------
// CD_UL1, L_PFD, L_ROI against brute force.

/// A small predicted mesh (icosphere with a dent) and a ground truth (a finer, slightly larger
/// icosphere), `offset` apart.
fn small_pair(offset: Vector3<f64>) -> (Mesh, Mesh) {
    let c = Point3::new(0.31, -0.12, 0.07);
    let base = icosphere(2, c, 0.05, "prediction");
    let dented: Vec<Point3<f64>> = base
        .vertices()
        .iter()
        .map(|p| {
            let d = p - c;
            let push = 0.012 * (-((d.x - 0.05).powi(2) + d.y.powi(2)) / 0.0006).exp();
            p + offset - Vector3::new(push, 0.0, 0.0)
        })
        .collect();
    let pred = base.with_vertices(dented, "prediction").unwrap();
    let gt = icosphere(
        3,
        c + Vector3::new(0.002, 0.0, -0.001),
        0.052,
        "ground truth",
    );
    (pred, gt)
}

#[test]
fn chamfer_and_face_distances_match_brute_force() {
    let options = MetricOptions::default()
        .pred_samples(700)
        .gt_samples(900)
        .seed(5)
        .roi_radius(0.35);
    for (label, offset) in [
        ("close", Vector3::zeros()),
        ("apart", Vector3::new(0.013, -0.009, 0.004)),
        ("far", Vector3::new(0.08, 0.0, 0.0)),
    ] {
        let (pred, gt) = small_pair(offset);
        let p = sample_surface(
            &pred,
            options.get_pred_samples(),
            options.pred_sample_seed(),
        )
        .unwrap();
        let q = sample_surface(&gt, options.get_gt_samples(), options.gt_sample_seed()).unwrap();
        let unit = UnitCube::from_mesh(&gt).unwrap();
        let contact = gt.vertices()[17];

        let cd_want = brute_cd_ul1_mm(p.points(), q.points());
        let pfd_want = brute_l_pfd(p.points(), &gt, unit.scale);
        let roi_want = brute_l_roi(
            p.points(),
            q.points(),
            contact,
            options.get_roi_radius(),
            options.get_roi_height_fraction(),
            &gt,
            &unit,
        );
        assert!(roi_want > 0.0 || label == "far", "{label}: empty ROI");

        assert_rel(
            &format!("{label}: CD_UL1 (mm)"),
            metrics::cd_ul1_mm(&pred, &gt, &options).unwrap(),
            cd_want,
            1e-12,
        );
        assert_rel(
            &format!("{label}: L_PFD"),
            metrics::l_pfd(&pred, &gt, &options).unwrap(),
            pfd_want,
            1e-9,
        );
        let roi = metrics::l_roi(&pred, &gt, &contact, &options).unwrap();
        if roi_want == 0.0 {
            assert_eq!(roi, 0.0, "{label}: L_ROI");
        } else {
            assert_rel(&format!("{label}: L_ROI"), roi, roi_want, 1e-9);
        }

        // The prepared ground truth and `evaluate` give the same numbers.
        let prepared = GroundTruth::new(&gt, &options).unwrap();
        let m = prepared.evaluate(&pred, Some(contact)).unwrap();
        let once = metrics::evaluate(&pred, &gt, Some(contact), &options).unwrap();
        assert_eq!(m, once, "{label}: GroundTruth::evaluate vs evaluate");
        assert_rel(
            &format!("{label}: evaluate CD_UL1"),
            m.cd_ul1_mm,
            cd_want,
            1e-12,
        );
        assert_rel(&format!("{label}: evaluate L_PFD"), m.l_pfd, pfd_want, 1e-9);
        let roi_eval = m.l_roi.expect("a contact point gives L_ROI");
        assert!(
            (roi_eval - roi_want).abs() <= 1e-9 * roi_want,
            "{label}: evaluate L_ROI {roi_eval:e} vs {roi_want:e}"
        );
        assert_eq!(
            m.j,
            jaccard_index(&pred, &gt, options.get_jaccard_resolution()).unwrap()
        );
        let none = prepared.evaluate(&pred, None).unwrap();
        assert_eq!(none.l_roi, None, "{label}: no contact point, no L_ROI");
        eprintln!(
            "{label}: CD_UL1 {:.4} mm, L_PFD {:.4e}, L_ROI {:.4e}, J {:.4}",
            m.cd_ul1_mm, m.l_pfd, roi_eval, m.j
        );
    }
}

#[test]
fn search_grids_change_speed_not_results() {
    // GroundTruth::l_pfd sizes its grid of the samples from the area it is told; the answer
    // must not depend on it, nor on the samples lying far outside the ground truth's grids.
    let options = MetricOptions::default().pred_samples(400).gt_samples(400);
    for offset in [
        Vector3::new(0.006, 0.0, 0.002),
        Vector3::new(0.9, -0.4, 0.3),
    ] {
        let (pred, gt) = small_pair(offset);
        let prepared = GroundTruth::new(&gt, &options).unwrap();
        let p = prepared.sample_prediction(&pred).unwrap();
        let unit = UnitCube::from_mesh(&gt).unwrap();
        let want = brute_l_pfd(p.points(), &gt, unit.scale);
        let area = pred.surface_area();
        for area in [1e-6, 1e-2, 1.0, 1e2, 1e6]
            .map(|f| f * area)
            .into_iter()
            .chain([0.0, -1.0, f64::NAN, f64::INFINITY])
        {
            let got = prepared.l_pfd(p.points(), area).unwrap();
            assert_rel(
                &format!("L_PFD, offset {offset:?}, grid sized for an area of {area} m²"),
                got,
                want,
                1e-9,
            );
        }
        let q = prepared.samples().points();
        assert_rel(
            &format!("CD_UL1 from given samples, offset {offset:?}"),
            prepared.cd_ul1_mm(p.points()).unwrap(),
            brute_cd_ul1_mm(p.points(), q),
            1e-12,
        );
    }
    let (pred, gt) = small_pair(Vector3::zeros());
    let prepared = GroundTruth::new(&gt, &options).unwrap();
    assert!(prepared.l_pfd(&[], 1.0).is_err(), "no samples");
    let e = prepared
        .cd_ul1_mm(&[Point3::new(0.0, f64::NAN, 0.0)])
        .unwrap_err()
        .to_string();
    assert!(e.contains("prediction samples"), "NaN sample: {e}");
    // A few huge triangles among small ones must not blow up the triangle grid.
    let mut v = gt.vertices().to_vec();
    let mut t = gt.triangles().to_vec();
    let n = v.len() as u32;
    v.extend([
        Point3::new(-5.0, -5.0, -1.0),
        Point3::new(5.0, -5.0, -1.0),
        Point3::new(0.0, 5.0, 4.0),
    ]);
    t.extend([[n, n + 1, n + 2], [n, n + 2, n + 1]]);
    let sheet = Mesh::new(v, t, "ground truth with a huge sheet").unwrap();
    let p = sample_surface(&pred, 300, 1).unwrap();
    let prepared_sheet = GroundTruth::new(&sheet, &options).unwrap();
    assert_rel(
        "L_PFD with two huge triangles",
        prepared_sheet
            .l_pfd(p.points(), pred.surface_area())
            .unwrap(),
        brute_l_pfd(
            p.points(),
            &sheet,
            UnitCube::from_mesh(&sheet).unwrap().scale,
        ),
        1e-9,
    );
    // The general-purpose indexes of a prepared ground truth answer like brute force.
    let index = prepared.mesh_index().unwrap();
    let tree = prepared.sample_index().unwrap();
    for p in pred.vertices().iter().step_by(7) {
        let want = (0..gt.triangles().len())
            .map(|t| tri_dist2(*p, &gt, t))
            .fold(f64::INFINITY, f64::min);
        assert_rel(
            "MeshIndex closest point",
            index.distance_squared(p),
            want,
            1e-9,
        );
        let n = tree.nearest(p, flexrec_recon::spatial::PointMetric::Manhattan);
        let want = prepared
            .samples()
            .points()
            .iter()
            .map(|q| (q - p).abs().sum())
            .fold(f64::INFINITY, f64::min);
        assert_rel("PointIndex L1 nearest", n.distance, want, 1e-12);
    }
}

#[test]
fn losses_are_computed_in_the_unit_cube() {
    let (pred, gt) = small_pair(Vector3::new(0.004, 0.002, -0.003));
    let options = MetricOptions::default().pred_samples(2000).gt_samples(2000);
    let unit = UnitCube::from_mesh(&gt).unwrap();
    let world = metrics::l_pfd(&pred, &gt, &options).unwrap();
    // The same meshes moved into the unit cube first, then scored with an identity cube.
    let (pn, gn) = (unit.normalise(&pred), unit.normalise(&gt));
    let identity = UnitCube {
        center: Point3::origin(),
        scale: 1.0,
    };
    let bb = gn.bounding_box();
    assert!(
        (bb.extent().max() - 1.0).abs() < 1e-12 && bb.center().coords.norm() < 1e-12,
        "normalised ground truth box {bb:?}"
    );
    let fixed = options
        .clone()
        .normalisation(Normalisation::Fixed(identity));
    let normalised = metrics::l_pfd(&pn, &gn, &fixed).unwrap();
    assert_rel(
        "L_PFD, world vs pre-normalised meshes",
        world,
        normalised,
        1e-9,
    );
    let contact = gt.vertices()[40];
    assert_rel(
        "L_ROI, world vs pre-normalised meshes",
        metrics::l_roi(&pred, &gt, &contact, &options).unwrap(),
        metrics::l_roi(&pn, &gn, &unit.to_unit(&contact), &fixed).unwrap(),
        1e-9,
    );
    // A caller-given cube (the template's) rescales by the ratio of the scales squared.
    let template_cube = UnitCube::from_mesh(&pred).unwrap();
    let by_template = metrics::l_pfd(
        &pred,
        &gt,
        &options
            .clone()
            .normalisation(Normalisation::Fixed(template_cube)),
    )
    .unwrap();
    assert_rel(
        "L_PFD in the template's cube",
        by_template * template_cube.scale.powi(2),
        world * unit.scale.powi(2),
        1e-12,
    );
    // CD_UL1 is in millimetres of the original scale: shifting by 1 cm along x adds ≤ 10 mm.
    let far = translated(&pred, Vector3::new(0.2, 0.0, 0.0), "far prediction");
    let cd_far = metrics::cd_ul1_mm(&far, &gt, &options).unwrap();
    assert!(cd_far > 100.0, "20 cm away but CD_UL1 {cd_far} mm");
}

// ---------------------------------------------------------------------------------------------
// Samples, closest points, errors, throughput.

#[test]
fn samples_follow_a_deformation_and_lie_on_the_surface() {
    let o = sim_object("plush_volleyball");
    let s = sample_surface(&o.template, 3000, 11).unwrap();
    let (deformed, _) = &o.frames[0];
    let moved = s.evaluate_on(deformed).unwrap();
    let index = MeshIndex::new(deformed).unwrap();
    let mut worst: f64 = 0.0;
    let mut displaced = 0;
    for ((p, f), (w, orig)) in moved
        .iter()
        .zip(s.faces())
        .zip(s.barycentric().iter().zip(s.points()))
    {
        let [a, b, c] = deformed.triangle_points(*f as usize);
        let want = Point3::from(a.coords * w[0] + b.coords * w[1] + c.coords * w[2]);
        assert!(
            (p - want).norm() < 1e-15,
            "sample on face {f}: {p} vs {want}"
        );
        let cp = index.closest_point(p);
        worst = worst.max(cp.distance_squared.sqrt());
        let [a, b, c] = deformed.triangle_points(cp.face as usize);
        let back = a.coords * cp.barycentric[0]
            + b.coords * cp.barycentric[1]
            + c.coords * cp.barycentric[2];
        assert!(
            (back - cp.point.coords).norm() < 1e-12,
            "barycentric of {cp:?}"
        );
        if (p - orig).norm() > 1e-4 {
            displaced += 1;
        }
    }
    assert!(
        worst < 1e-12,
        "samples re-evaluated on {}: up to {worst:e} m off it",
        deformed.name()
    );
    assert!(
        displaced > 30,
        "only {displaced} samples moved with the poke"
    );
    let other = icosphere(2, Point3::origin(), 1.0, "icosphere");
    let e = s.evaluate_on(&other).unwrap_err();
    assert!(matches!(e, ReconError::TopologyMismatch { .. }), "{e}");
}

#[test]
fn invalid_meshes_and_options_are_errors_naming_them() {
    let good = icosphere(1, Point3::origin(), 0.05, "ground truth");
    let (v, t) = good.clone().into_parts();

    let mut bad_t = t.clone();
    bad_t[7] = [0, 1, v.len() as u32];
    let e = Mesh::new(v.clone(), bad_t, "prediction")
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("prediction") && e.contains("triangle 7"),
        "bad index: {e}"
    );

    let mut bad_v = v.clone();
    bad_v[3].z = f64::NAN;
    let e = Mesh::new(bad_v, t.clone(), "ground truth")
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("ground truth") && e.contains("vertex 3"),
        "NaN vertex: {e}"
    );
    let mut inf_v = v.clone();
    inf_v[0].x = f64::INFINITY;
    let e = good
        .with_vertices(inf_v, "prediction")
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("prediction") && e.contains("vertex 0"),
        "infinite vertex: {e}"
    );

    let e = Mesh::new(Vec::new(), t.clone(), "/mvs/mesh")
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("/mvs/mesh") && e.contains("no vertices"),
        "empty: {e}"
    );
    let e = Mesh::new(v.clone(), Vec::new(), "/mvs/mesh")
        .unwrap_err()
        .to_string();
    assert!(e.contains("no triangles"), "no triangles: {e}");

    // Valid but flat: nothing to sample, no box to normalise by.
    let flat = Mesh::new(
        vec![Point3::new(0.1, 0.2, 0.3); 3],
        vec![[0, 1, 2]],
        "prediction",
    )
    .unwrap();
    let options = MetricOptions::default().pred_samples(100).gt_samples(100);
    let e = metrics::evaluate(&flat, &good, None, &options)
        .unwrap_err()
        .to_string();
    assert!(e.contains("prediction"), "flat prediction: {e}");
    let flat_gt = Mesh::new(flat.vertices().to_vec(), vec![[0, 1, 2]], "ground truth").unwrap();
    let e = metrics::evaluate(&good, &flat_gt, None, &options)
        .unwrap_err()
        .to_string();
    assert!(e.contains("ground truth"), "flat ground truth: {e}");
    let e = GroundTruth::new(&flat_gt, &options)
        .unwrap_err()
        .to_string();
    assert!(e.contains("ground truth"), "flat ground truth: {e}");

    for (name, bad) in [
        ("pred_samples", options.clone().pred_samples(0)),
        ("roi_radius", options.clone().roi_radius(f64::NAN)),
        (
            "roi_height_fraction",
            options.clone().roi_height_fraction(1.5),
        ),
        ("jaccard_resolution", options.clone().jaccard_resolution(0)),
    ] {
        let e = metrics::evaluate(&good, &good, None, &bad)
            .unwrap_err()
            .to_string();
        assert!(e.contains(name), "option {name}: {e}");
    }
    let e = metrics::evaluate(
        &good,
        &good,
        Some(Point3::new(f64::NAN, 0.0, 0.0)),
        &options,
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("contact_point"), "NaN contact: {e}");
}

#[test]
fn throughput_measures_every_metric() {
    let (pred, gt) = small_pair(Vector3::new(0.003, 0.0, 0.0));
    let frames = [
        EvalFrame {
            prediction: &pred,
            ground_truth: &gt,
            contact_point: Some(gt.vertices()[5]),
        },
        EvalFrame {
            prediction: &gt,
            ground_truth: &pred,
            contact_point: None,
        },
    ];
    let options = MetricOptions::default().pred_samples(500).gt_samples(500);
    let t = metrics::throughput(&frames, &options, 2).unwrap();
    assert_eq!((t.frames, t.frames_with_contact), (4, 2), "{t:?}");
    for (what, fps) in [
        ("J", t.jaccard_fps),
        ("CD_UL1", t.cd_ul1_fps),
        ("L_PFD", t.l_pfd_fps),
        ("L_ROI", t.l_roi_fps),
        ("evaluate", t.evaluate_fps),
        ("prepared", t.prepared_fps),
    ] {
        assert!(
            fps.is_finite() && fps > 0.0,
            "{what}: {fps} frames/s in {t:?}"
        );
    }
    assert!(metrics::throughput(&[], &options, 1).is_err());
    assert!(metrics::throughput(&frames, &options, 0).is_err());
}

// ---------------------------------------------------------------------------------------------
// The data pipeline: record -> align -> export, read back as a lab's Python code reads it.

mod pipeline {
    use super::*;
    use flexrec_integration::{Harness, repo_file};
    use ndarray::{Array1, Array2, Array3};

    fn npy<A: ndarray_npy::ReadableElement, D: ndarray::Dimension>(
        dir: &Path,
        name: &str,
    ) -> ndarray::Array<A, D> {
        let path = dir.join(format!("{name}.npy"));
        ndarray_npy::read_npy(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
    }

    /// Per selected in-contact frame, the distances (mm) of the Kinect points within `radius_m`
    /// of the contact point to that frame's ground-truth surface; all of them pooled.
    fn contact_distances_mm(source: &Path, radius_m: f64) -> Vec<f64> {
        let gt: Array3<f32> = npy(source, "gt_vertices");
        let faces: Array2<i32> = npy(source, "gt_faces");
        let kinect: Array3<f32> = npy(source, "kinect_points");
        let measured: Array1<i32> = npy(source, "kinect_measured");
        let contact: Array2<f32> = npy(source, "contact_point");
        let selected: Array1<u8> = npy(source, "selected");
        let in_contact: Array1<u8> = npy(source, "in_contact");
        let triangles: Vec<[u32; 3]> = faces
            .outer_iter()
            .map(|f| [f[0] as u32, f[1] as u32, f[2] as u32])
            .collect();
        let mut out = Vec::new();
        for r in 0..gt.shape()[0] {
            if selected[r] == 0 || in_contact[r] == 0 || measured[r] == 0 {
                continue;
            }
            let vertices = gt
                .index_axis(ndarray::Axis(0), r)
                .outer_iter()
                .map(|v| Point3::new(f64::from(v[0]), f64::from(v[1]), f64::from(v[2])))
                .collect();
            let mesh = Mesh::new(vertices, triangles.clone(), "ground truth").expect("mesh");
            let index = MeshIndex::new(&mesh).expect("index");
            let c = Point3::new(
                f64::from(contact[[r, 0]]),
                f64::from(contact[[r, 1]]),
                f64::from(contact[[r, 2]]),
            );
            for p in kinect.index_axis(ndarray::Axis(0), r).outer_iter() {
                let p = Point3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2]));
                if (p - c).norm() <= radius_m {
                    out.push(index.distance_squared(&p).sqrt() * 1e3);
                }
            }
        }
        out
    }

    fn median(mut v: Vec<f64>) -> f64 {
        assert!(!v.is_empty(), "no distances");
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    }

    #[test]
    fn a_made_dataset_loads_in_numpy_and_trimesh_and_alignment_puts_the_clouds_on_the_mesh() {
        let h = Harness::new("dataset_pipeline");
        let data = super::pipeline_fixture::made_dataset();
        std::os::unix::fs::symlink(data, h.path("data")).expect("link the dataset");
        let manifest: serde_json::Value =
            serde_json::from_slice(&std::fs::read(h.path("data/manifest.json")).expect("manifest"))
                .expect("manifest JSON");
        h.note(format!("manifest sources: {}", manifest["sources"]));
        assert_eq!(manifest["format"], "flexrec-dataset/1");
        assert_eq!(manifest["history"], 5);
        let source = &manifest["sources"][0];
        assert_eq!(source["object"], "foam_dice");
        assert_eq!(source["aligned"], true);
        assert!(
            source["config_hash"]
                .as_str()
                .is_some_and(|h| h.len() == 16)
        );
        let selected = source["frames_selected"].as_u64().expect("count");
        assert!(selected >= 20, "only {selected} in-contact frames");

        // A lab's Python code: numpy and trimesh, nothing of flexrec.
        let out = h.run(
            h.python()
                .arg(repo_file("tests/python/check_dataset.py"))
                .arg("data"),
        );
        let summary: serde_json::Value = serde_json::from_slice(&out.stdout).expect("checker JSON");
        h.note(format!("check_dataset: {summary}"));
        // Synthetic clouds are sampled on the surface (float32 storage: micrometres).
        for key in ["synthetic_dense", "synthetic_sparse"] {
            let m = summary[key]["median_mm"].as_f64().expect("median");
            assert!(m < 0.05, "{key}: median {m} mm off the surface");
        }
        // Kinect points: depth noise (about 1.2 mm at 1 m) and voxel centroids.
        let kinect = summary["kinect_points"]["median_mm"]
            .as_f64()
            .expect("median");
        assert!(
            kinect < 3.0,
            "Kinect points median {kinect} mm off the surface"
        );

        // Alignment matters: the same recording exported unaligned puts the Kinect clouds of
        // another instant on each frame; near the contact, where the mesh changes, they miss it.
        h.run(h.flexrec().args([
            "export",
            "dataset",
            "data/recordings/foam_dice.mcap",
            "--force-unaligned",
            "-o",
            "unaligned",
        ]));
        let src = |dir: &str| {
            let m: serde_json::Value = serde_json::from_slice(
                &std::fs::read(h.path(&format!("{dir}/manifest.json"))).expect("manifest"),
            )
            .expect("json");
            h.path(dir)
                .join(m["sources"][0]["dir"].as_str().expect("dir"))
        };
        let aligned = median(contact_distances_mm(&src("data"), 0.03));
        let unaligned = median(contact_distances_mm(&src("unaligned"), 0.03));
        h.note(format!(
            "Kinect points within 30 mm of the contact: median {aligned:.2} mm aligned, {unaligned:.2} mm unaligned"
        ));
        assert!(aligned < 3.0, "aligned: {aligned} mm");
        assert!(
            unaligned > aligned + 1.0 && unaligned > 1.5 * aligned,
            "unaligned {unaligned} mm is not measurably farther than aligned {aligned} mm"
        );
    }

    #[test]
    fn unexportable_recordings_are_refused_naming_the_fix() {
        let h = Harness::new("export_refusals");
        // The sample log has no capture-system mesh topic.
        let err = h.run_failing(
            h.flexrec()
                .args(["export", "dataset"])
                .arg(repo_file("sample-logs/flexrec-sample.mcap"))
                .args(["-o", "out"]),
        );
        assert!(!err.contains("panicked"), "{err}");
        assert!(err.contains("flexrec-sample.mcap"), "{err}");
    }
}

mod pipeline_fixture {
    use super::*;
    use flexrec_integration::{Harness, session_lock};

    /// One poke of the foam dice recorded, aligned and exported by `flexrec dataset make`, once
    /// per test binary (the tests read it; none writes into it). It lives in Cargo's scratch
    /// directory for integration tests under one fixed name, made again by each run, so runs
    /// do not pile copies (about 0.6 GB each) up in the system's temporary directory.
    pub fn made_dataset() -> &'static Path {
        static DIR: std::sync::OnceLock<PathBuf> = std::sync::OnceLock::new();
        DIR.get_or_init(|| {
            let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join("recon-made-dataset");
            let _ = std::fs::remove_dir_all(&dir);
            let h = Harness::new("dataset_make");
            let _one = session_lock();
            h.run(
                h.flexrec()
                    .args([
                        "dataset",
                        "make",
                        "--objects",
                        "foam_dice",
                        "--sequences",
                        "1",
                        // The alignment test exports the raw recording too.
                        "--keep-raw",
                        "-o",
                    ])
                    .arg(&dir),
            );
            dir
        })
    }
}

mod plugin {
    use super::pipeline_fixture::made_dataset;
    use flexrec_integration::{Harness, repo_file, venv_tool};
    use flexrec_recon::dataset::Part;
    use flexrec_recon::model::{ArchConfig, InputKind, Reconstructor, TrainConfig, TrainEvent};
    use flexrec_recon::training::{TrainOptions, TrainProgress, load_examples, train_model};
    use flexrec_schemas::flexrec_msgs::TriangleMesh;
    use flexrec_schemas::mcap_io::{McapReader, ReadFilter};

    fn predicted_meshes(file: &std::path::Path) -> Vec<TriangleMesh> {
        let reader = McapReader::open(file).expect("open");
        reader
            .messages(ReadFilter::new().topics(["/plugins/recon/mesh"]))
            .expect("read")
            .map(|m| m.expect("reads").decode().expect("decodes"))
            .collect()
    }

    #[test]
    fn a_tiny_model_trained_on_the_exported_set_lowers_its_loss_and_round_trips() {
        let h = Harness::new("train_on_export");
        let data = made_dataset();
        let kind = InputKind::Robot;
        let train = load_examples(data, kind, Part::Train, None).expect("examples");
        h.note(format!("{} training examples", train.examples.len()));
        assert!(train.examples.len() >= 20);
        let arch = ArchConfig::builder(kind)
            .embed(16)
            .heads(2)
            .ffn(32)
            .shape_code(8)
            .build()
            .expect("arch");
        let cfg = TrainConfig::builder()
            .epochs(6)
            .batch_size(8)
            .warmup_steps(2)
            .lr(3e-3)
            .checkpoint_dir(h.path("ckpt"))
            .build()
            .expect("cfg");
        let mut losses = Vec::new();
        let (report, _) = train_model(data, &TrainOptions::new(arch, cfg), &mut |p| {
            if let TrainProgress::Model(TrainEvent::Step { loss, .. }) = p {
                losses.push(*loss);
            }
        })
        .expect("trains");
        h.note(format!("step losses: {losses:?}"));
        let k = (losses.len() / 4).max(1);
        let first: f64 = losses[..k].iter().sum::<f64>() / k as f64;
        let last: f64 = losses[losses.len() - k..].iter().sum::<f64>() / k as f64;
        // The loss is 0 exactly at the ground truth (closest points on surfaces, no sampling
        // floor); on its own training frames it falls.
        assert!(
            last < 0.95 * first,
            "loss {first} -> {last}: it did not fall"
        );
        let ckpt = report.last_checkpoint.expect("a checkpoint");
        let model = Reconstructor::load(&ckpt, Some(kind)).expect("loads");
        let again = Reconstructor::load(&ckpt, Some(kind)).expect("loads");
        let ex = &train.examples[0];
        let a = model
            .predict(&model.prepare(&ex.template), &ex.history)
            .expect("predicts");
        let b = again
            .predict(&again.prepare(&ex.template), &ex.history)
            .expect("predicts");
        assert_eq!(a, b);
        assert_eq!(a.len(), ex.template.mesh().vertices.len());
        assert!(a.iter().all(|p| p.coords.iter().all(|c| c.is_finite())));
        // The wrong kind is refused naming the file.
        let e = Reconstructor::load(&ckpt, Some(InputKind::Points)).expect_err("refused");
        assert!(e.to_string().contains(&ckpt.display().to_string()), "{e}");
    }

    #[test]
    fn the_shipped_models_load_and_the_plugin_beats_the_template_as_flexrec_eval_scores_it() {
        let h = Harness::new("recon_plugin");
        let data = made_dataset();
        let models = flexrec_recon::plugin::shipped_models_dir();
        let mut shipped = 0;
        for kind in InputKind::ALL {
            let path = models.join(format!("{}.safetensors", kind.name().replace('+', "-")));
            if path.exists() {
                let m = Reconstructor::load(&path, Some(kind))
                    .unwrap_or_else(|e| panic!("{}: {e}", path.display()));
                assert_eq!(m.arch().input_kind, kind);
                assert!(std::fs::metadata(&path).expect("size").len() < 10 << 20);
                shipped += 1;
            }
        }
        assert!(
            shipped >= 3,
            "only {shipped} shipped models in {}",
            models.display()
        );
        let aligned = data.join("recordings/foam_dice.aligned.mcap");
        // The default model for this file's inputs (robot data), every output to a file and to
        // rerun.
        h.run(
            h.flexrec()
                .args([
                    "replay",
                    "--plugin",
                    "recon",
                    "--out",
                    "pred.mcap",
                    "--rrd",
                    "pred.rrd",
                ])
                .arg(&aligned),
        );
        // What rerun shows: the predicted mesh coloured by its error, and the metrics beside
        // the template's.
        let printed = h.run(
            std::process::Command::new(venv_tool("rerun"))
                .args(["rrd", "print"])
                .arg(h.path("pred.rrd")),
        );
        let printed = String::from_utf8_lossy(&printed.stdout);
        // The template's triangles go with the first predicted mesh; every later one is its
        // vertex positions and colours (the viewer joins them latest-at).
        let mesh_lines: Vec<&str> = printed
            .lines()
            .filter(|l| l.contains("/world/plugins/recon/mesh - data columns: ["))
            .collect();
        assert!(
            mesh_lines.iter().any(|l| {
                ["triangle_indices", "vertex_colors", "vertex_positions"]
                    .iter()
                    .all(|c| l.contains(&format!("Mesh3D:{c}")))
            }) && mesh_lines.iter().any(|l| {
                l.ends_with("data columns: [Mesh3D:vertex_colors Mesh3D:vertex_positions]")
            }),
            "rerun shows no coloured predicted mesh: {mesh_lines:#?}"
        );
        for plot in ["j", "template_j", "cd_ul1_mm", "template_cd_ul1_mm"] {
            let entity = format!("/plugins/recon/{plot} - data columns: [Scalars:scalars]");
            assert!(printed.contains(&entity), "rerun shows no {entity}");
        }
        let out = h.run(h.flexrec().args([
            "eval",
            "pred.mcap",
            "--pred",
            "/plugins/recon/mesh",
            "--json",
            "--plot",
            "eval.png",
        ]));
        let report: serde_json::Value = serde_json::from_slice(&out.stdout).expect("json");
        let all = &report["all"];
        h.note(format!("eval: {all}"));
        let frames = all["frames"].as_u64().expect("frames");
        assert!(frames >= 20, "{frames} frames scored");
        let j = all["j"]["mean"].as_f64().expect("J");
        let tj = all["template_j"]["mean"].as_f64().expect("template J");
        // The recording is a session no training frame came from (the training set's places
        // are simulated with seeds from 1 000 000 on; this one with the session's default
        // seed, 0): the shipped robot model must close at least half the template's J gap on it.
        let closed = (j - tj) / (1.0 - tj);
        h.note(format!(
            "J {j:.4}, template {tj:.4}: {:.1} % of the gap closed",
            100.0 * closed
        ));
        assert!(
            closed >= 0.5,
            "J {j:.4} against the template's {tj:.4} closes {:.1} % of the gap (at least 50 %)\n{}",
            100.0 * closed,
            h.report()
        );
        // Every predicted mesh is a valid mesh of the template's topology.
        let faces = flexrec_recon::recording::RecordingHead::read(&aligned)
            .expect("head")
            .template_world
            .triangles()
            .len();
        for msg in predicted_meshes(&h.path("pred.mcap")) {
            assert_eq!(msg.triangles.len(), 3 * faces);
            assert!(
                msg.vertices
                    .iter()
                    .all(|v| v.x.is_finite() && v.y.is_finite() && v.z.is_finite())
            );
        }
        let png = std::fs::read(h.path("eval.png")).expect("the plot");
        assert!(png.starts_with(b"\x89PNG"), "eval.png is not a PNG");
        // The shipped dense-point model on the same session (its clouds are sampled from the
        // capture system's meshes in the file): it too must close at least half the J gap.
        h.run(
            h.flexrec()
                .args([
                    "replay",
                    "--plugin",
                    "recon:points",
                    "--out",
                    "pred-points.mcap",
                ])
                .arg(&aligned),
        );
        let out = h.run(h.flexrec().args([
            "eval",
            "pred-points.mcap",
            "--pred",
            "/plugins/recon/mesh",
            "--json",
        ]));
        let report: serde_json::Value = serde_json::from_slice(&out.stdout).expect("json");
        let all = &report["all"];
        let (j, tj) = (
            all["j"]["mean"].as_f64().expect("J"),
            all["template_j"]["mean"].as_f64().expect("template J"),
        );
        let closed = (j - tj) / (1.0 - tj);
        h.note(format!(
            "points: J {j:.4}, template {tj:.4}: {:.1} % of the gap closed",
            100.0 * closed
        ));
        assert!(
            closed >= 0.5,
            "the points model: J {j:.4} against the template's {tj:.4} closes {:.1} % of the gap (at least 50 %)\n{}",
            100.0 * closed,
            h.report()
        );
    }

    #[test]
    fn a_simulated_robot_set_scores_the_shipped_model_per_object_and_plots_it() {
        let h = Harness::new("recon_bench_sim");
        // Two training objects and one unseen, a few places each: the command a user types.
        h.run(h.flexrec().args([
            "dataset",
            "sim",
            "--objects",
            "foam_dice,printed_heart,sponge",
            "--holdout",
            "sponge",
            "--places",
            "5",
            "--val-places",
            "1",
            "--test-places",
            "2",
            "--unseen-places",
            "2",
            "-o",
            "set",
        ]));
        let manifest: serde_json::Value = serde_json::from_slice(
            &std::fs::read(h.path("set/manifest.json")).expect("the manifest"),
        )
        .expect("JSON");
        assert_eq!(manifest["contact_places"]["foam_dice"], 5);
        assert_eq!(manifest["contact_places"]["sponge"], 2);
        let out =
            h.output(
                h.flexrec()
                    .args(["bench", "recon", "--data", "set", "--plot", "bench.png"]),
            );
        let text = String::from_utf8_lossy(&out.stdout);
        // The bench exits non-zero when a target it prints is missed. A rate target depends on
        // the machine's load, not on the model (rates are the bench's to judge, not a test's):
        // only a missed rate may make it fail here; the accuracy is asserted below.
        let missed: Vec<&str> = text.lines().filter(|l| l.contains("MISSED")).collect();
        assert!(
            out.status.success()
                || (!missed.is_empty() && missed.iter().all(|l| l.contains("frames/s"))),
            "{}",
            h.report()
        );
        for object in ["foam_dice", "printed_heart", "sponge"] {
            assert!(
                text.lines().any(|l| l.trim_start().starts_with(object)),
                "no row for {object}\n{text}"
            );
        }
        // The shipped robot model on test places it never saw: more than half of each gap.
        for set in ["held-out sequences", "unseen objects"] {
            let share = |what: &str| -> f64 {
                let line = text
                    .lines()
                    .find(|l| l.contains(&format!("{set}: share of the {what} gap closed")))
                    .unwrap_or_else(|| panic!("no {set} {what} line\n{text}"));
                line.split_whitespace()
                    .find_map(|w| w.strip_suffix('%').and_then(|v| v.parse().ok()))
                    .expect("a share")
            };
            assert!(share("J") > 50.0 && share("CD_UL1") > 50.0, "{set}\n{text}");
        }
        // The plot: blue and orange bars (Pillow reads it).
        let ink = h.run(
            std::process::Command::new(venv_tool("python"))
                .arg(repo_file("tests/python/png_ink.py"))
                .arg(h.path("bench.png"))
                .arg("j=0.2,0.05,1,0.95:31,119,180,10")
                .arg("cd=0.2,0.05,1,0.95:255,127,14,10"),
        );
        let ink: serde_json::Value = serde_json::from_slice(&ink.stdout).expect("JSON");
        for bars in ["j", "cd"] {
            assert!(
                ink["share"][bars].as_f64().unwrap_or(0.0) > 0.02,
                "no {bars} bars in bench.png: {ink}"
            );
        }
    }

    #[test]
    fn the_shipped_robot_model_gives_the_same_vertices_through_onnx_runtime() {
        let h = Harness::new("recon_onnx");
        let data = made_dataset();
        // A Real-NVP robot model (the paper's flow, the architecture a lab's own PyTorch code
        // exports): the shipped robot model is the local contact decoder, whose first-touch
        // search has no ONNX form.
        let model_path = repo_file("replay/recon/tests/fixtures/robot-real-nvp.safetensors");
        let aligned = data.join("recordings/foam_dice.aligned.mcap");
        let head = flexrec_recon::recording::RecordingHead::read(&aligned).expect("head");
        let model = Reconstructor::load(&model_path, Some(InputKind::Robot)).expect("loads");
        let (vertices, triangles) = head.template_world.clone().into_parts();
        let template = flexrec_recon::model::Template::new(
            "foam_dice",
            flexrec_recon::model::TriMesh {
                vertices,
                triangles,
            },
        )
        .expect("template");
        model
            .prepare(&template)
            .save_geometry(&h.path("foam_dice.object.safetensors"))
            .expect("object geometry");
        h.run(
            std::process::Command::new(venv_tool("python"))
                .arg(repo_file("tests/python/export_onnx.py"))
                .arg(&model_path)
                .arg(h.path("robot.onnx"))
                .arg("--object")
                .arg(h.path("foam_dice.object.safetensors")),
        );
        for (model_arg, out) in [
            (model_path.display().to_string(), "native.mcap"),
            (h.path("robot.onnx").display().to_string(), "onnx.mcap"),
        ] {
            h.run(
                h.flexrec()
                    .args(["replay", "--plugin"])
                    .arg(format!("recon:{model_arg}"))
                    .args(["--out", out])
                    .arg(&aligned),
            );
        }
        let (a, b) = (
            predicted_meshes(&h.path("native.mcap")),
            predicted_meshes(&h.path("onnx.mcap")),
        );
        assert_eq!(a.len(), b.len());
        assert!(!a.is_empty());
        let mut worst = 0.0f64;
        for (x, y) in a.iter().zip(&b) {
            for (p, q) in x.vertices.iter().zip(&y.vertices) {
                let d = ((p.x - q.x).powi(2) + (p.y - q.y).powi(2) + (p.z - q.z).powi(2)).sqrt();
                worst = worst.max(d);
            }
        }
        h.note(format!(
            "{} frames, largest vertex difference {worst:e} m",
            a.len()
        ));
        assert!(worst < 1e-5, "native and ONNX differ by {worst} m");
    }
}

// ---------------------------------------------------------------------------------------------
// Kinect clouds without a recording (`flexrec dataset sim --kinect-points`) against the export of
// a recorded, aligned session of the same world.

mod sim_kinect {
    use super::*;
    use flexrec_integration::Harness;
    use flexrec_recon::input::CloudOptions;
    use flexrec_recon::make::{MAKE_DEVICES, MakeOptions, object_plan};
    use flexrec_recon::simkinect::SimKinects;
    use flexrec_recorder::document::SessionDocument;
    use flexrec_recorder::writer::ChunkPolicy;
    use ndarray::{Array1, Array2, Array3};

    fn npy<A: ndarray_npy::ReadableElement, D: ndarray::Dimension>(
        dir: &Path,
        name: &str,
    ) -> ndarray::Array<A, D> {
        let path = dir.join(format!("{name}.npy"));
        ndarray_npy::read_npy(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
    }

    #[test]
    fn a_simulated_kinect_cloud_is_what_the_export_makes_of_the_recorded_frame() {
        let h = Harness::new("sim_kinect");
        let data = super::pipeline_fixture::made_dataset();
        let aligned = data.join("recordings/foam_dice.aligned.mcap");
        let head = flexrec_recon::recording::RecordingHead::read(&aligned).expect("head");
        let manifest = flexrec_recon::dataset::Manifest::read(data).expect("manifest");
        let src = data.join(&manifest.sources[0].dir);
        // The session as `flexrec dataset make --objects foam_dice --sequences 1` planned it.
        let plan = object_plan("foam_dice", 0, &MakeOptions::new().sequences(Some(1)));
        let (doc, worlds) =
            SessionDocument::resolve(&plan, &MAKE_DEVICES, ChunkPolicy::default(), 0)
                .expect("the plan resolves");
        let mut kinects = SimKinects::new(
            &doc.plan,
            &worlds[0],
            &head.template_world,
            CloudOptions::default(),
        )
        .expect("the Kinects");
        // The calibration it makes is the one the recording carries.
        let (made, recorded) = (
            &kinects.calibration().kinect_depth,
            &head.calibration.kinect_depth,
        );
        assert_eq!(made.len(), 2);
        assert_eq!(made.len(), recorded.len());
        for (a, b) in made.iter().zip(recorded) {
            assert_eq!((a.camera, a.width, a.height), (b.camera, b.width, b.height));
            let d = a.world_from_depth.inverse() * b.world_from_depth;
            assert!(
                d.translation.vector.norm() < 1e-9 && d.rotation.angle() < 1e-9,
                "{}: poses differ by {d}",
                a.camera
            );
        }
        let kinect: Array3<f32> = npy(&src, "kinect_points");
        let measured: Array1<i32> = npy(&src, "kinect_measured");
        let log_time: Array1<i64> = npy(&src, "log_time_ns");
        let selected: Array1<u8> = npy(&src, "selected");
        let gt: Array3<f32> = npy(&src, "gt_vertices");
        let faces: Array2<i32> = npy(&src, "gt_faces");
        let triangles: Vec<[u32; 3]> = faces
            .outer_iter()
            .map(|f| [f[0] as u32, f[1] as u32, f[2] as u32])
            .collect();
        let rows: Vec<usize> = (0..selected.len())
            .filter(|&r| selected[r] == 1)
            .step_by(4)
            .collect();
        assert!(rows.len() >= 5, "{} frames", rows.len());
        let (mut identical, mut worst_count, mut off_surface) = (0usize, 0.0f64, Vec::new());
        for &r in &rows {
            let t = log_time[r];
            // The export's resampling seed of this frame (export seed 0, first recording).
            let seed = (t as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15);
            let cloud = kinects.cloud_at(&worlds[0], t, seed).expect("a cloud");
            let exported: Vec<[f32; 3]> = kinect
                .index_axis(ndarray::Axis(0), r)
                .outer_iter()
                .map(|p| [p[0], p[1], p[2]])
                .collect();
            if cloud.points == exported && cloud.measured == measured[r] as usize {
                identical += 1;
            }
            worst_count = worst_count
                .max((cloud.measured as f64 / f64::from(measured[r].max(1)) - 1.0).abs());
            // Whatever the comparison, the points lie on the frame's surface within the depth
            // noise (about 1.2 mm at 1 m, voxel centroids average it down).
            let vertices = gt
                .index_axis(ndarray::Axis(0), r)
                .outer_iter()
                .map(|v| Point3::new(f64::from(v[0]), f64::from(v[1]), f64::from(v[2])))
                .collect();
            let mesh = Mesh::new(vertices, triangles.clone(), "ground truth").expect("mesh");
            let index = MeshIndex::new(&mesh).expect("index");
            let mut d: Vec<f64> = cloud
                .points
                .iter()
                .map(|p| {
                    let p = Point3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2]));
                    index.distance_squared(&p).sqrt() * 1e3
                })
                .collect();
            d.sort_by(f64::total_cmp);
            off_surface.push((d[d.len() / 2], d[d.len() * 95 / 100]));
        }
        h.note(format!(
            "{identical} of {} frames identical to the export's clouds; measured counts within {:.2} %; (median, 95th percentile) distance to the surface, mm: {off_surface:?}",
            rows.len(),
            100.0 * worst_count
        ));
        eprintln!("{}", h.report());
        for (median, p95) in &off_surface {
            assert!(
                *median < 1.0 && *p95 < 3.0,
                "{median} / {p95} mm off the surface"
            );
        }
        // The recording's Kinect images are the renderer's, bit for bit, wherever the aligned
        // file's nearest depth frame is the one whose mid-exposure is nearest the frame.
        assert!(
            identical * 10 >= rows.len() * 9,
            "{identical} of {} frames identical\n{}",
            rows.len(),
            h.report()
        );
    }

    /// Mean squared vertex error (mm²) of `model` over `set`'s frames (the simulated ground
    /// truth has the template's topology).
    fn vertex_mse_mm2(
        model: Option<&flexrec_recon::model::Reconstructor>,
        set: &flexrec_recon::training::DatasetExamples,
    ) -> f64 {
        let mut prepared = std::collections::HashMap::new();
        let mut sum = 0.0;
        for ex in &set.examples {
            let pred = match model {
                Some(m) => {
                    let obj = prepared
                        .entry(ex.template.name().to_string())
                        .or_insert_with(|| m.prepare(&ex.template));
                    m.predict(obj, &ex.history).expect("a prediction")
                }
                None => ex.template.mesh().vertices.clone(),
            };
            let n = pred.len() as f64;
            sum += pred
                .iter()
                .zip(&ex.ground_truth.vertices)
                .map(|(p, g)| (p - g).norm_squared() * 1e6)
                .sum::<f64>()
                / n;
        }
        sum / set.examples.len().max(1) as f64
    }

    #[test]
    fn kinect_and_fused_models_train_on_a_simulated_kinect_set_and_beat_what_they_start_from() {
        use flexrec_recon::dataset::Part;
        use flexrec_recon::model::{CloudCalibration, Decoder, InputKind, Reconstructor};
        let h = Harness::new("sim_kinect_train");
        h.run(h.flexrec().args([
            "dataset",
            "sim",
            "--objects",
            "foam_dice,printed_heart,sponge",
            "--holdout",
            "sponge",
            "--places",
            "6",
            "--val-places",
            "1",
            "--test-places",
            "2",
            "--unseen-places",
            "2",
            "--frame-stride",
            "4",
            "--kinect-points",
            "-o",
            "set",
        ]));
        for (input, out) in [
            ("kinect", "kinect.safetensors"),
            ("robot+kinect", "fused.safetensors"),
        ] {
            h.run(h.flexrec().args([
                "recon",
                "train",
                "--data",
                "set",
                "--input",
                input,
                "--epochs",
                "3",
                "--lr",
                "0.01",
                "--batch-size",
                "8",
                "--warmup-steps",
                "5",
                "-o",
                out,
            ]));
        }
        let kinect = Reconstructor::load(&h.path("kinect.safetensors"), Some(InputKind::Kinect))
            .expect("the Kinect model");
        assert_eq!(kinect.arch().decoder, Decoder::LocalCloud);
        assert_eq!(kinect.arch().cloud_calibration, CloudCalibration::Kinect);
        let fused = Reconstructor::load(&h.path("fused.safetensors"), Some(InputKind::RobotKinect))
            .expect("the fused model");
        assert_eq!(fused.arch().decoder, Decoder::LocalFusion);
        let robot = Reconstructor::load(
            &flexrec_recon::plugin::shipped_model(InputKind::Robot).expect("the robot model"),
            Some(InputKind::Robot),
        )
        .expect("the shipped robot model");
        let test_kinect = flexrec_recon::training::load_examples(
            &h.path("set"),
            InputKind::Kinect,
            Part::Test,
            None,
        )
        .expect("test frames");
        let test_fused = flexrec_recon::training::load_examples(
            &h.path("set"),
            InputKind::RobotKinect,
            Part::Test,
            None,
        )
        .expect("test frames");
        let template = vertex_mse_mm2(None, &test_kinect);
        let k = vertex_mse_mm2(Some(&kinect), &test_kinect);
        let r = vertex_mse_mm2(Some(&robot), &test_fused);
        let f = vertex_mse_mm2(Some(&fused), &test_fused);
        h.note(format!(
            "{} test frames, vertex error mm²: template {template:.4}, kinect {k:.4}, robot {r:.4}, robot+kinect {f:.4}",
            test_kinect.examples.len()
        ));
        eprintln!("{}", h.report());
        // The Kinect model moves the template toward the deformed surface it sees; the fused
        // model starts as the robot model and keeps at least its accuracy.
        assert!(
            k < template,
            "kinect {k} mm² against the template's {template}\n{}",
            h.report()
        );
        assert!(
            f <= 1.01 * r,
            "robot+kinect {f} mm² against the robot's {r}\n{}",
            h.report()
        );
    }
}

/// The template OBJ a recording carries (`template_<object>.obj`): a line that is no vertex or
/// face, or a face index outside the mesh (any `i64`, negative counting from the end), is an
/// error naming the file and the line, never a panic.
#[test]
fn bad_obj_templates_are_errors_naming_the_line() {
    use flexrec_recon::recording::parse_obj;
    let ok = "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nf 1 2 3\nf -1 -2 -3\nf 1/1/1 2/2/2 4/4/4\n";
    assert_eq!(parse_obj(ok, "t.obj").unwrap().triangles().len(), 3);
    for (text, wanted) in [
        ("v 0 0\n", "line 1: a vertex needs three numbers"),
        (
            "v 0 0 0\nv 1 0 0\nf 1 2\n",
            "line 3: a face needs three vertices",
        ),
        (
            "v 0 0 0\nf 1 1 -9223372036854775808\n",
            "line 2: a face index is out of range",
        ),
        ("v 0 0 0\nf -9223372036854775808 1 1\n", "out of range"),
        ("v 0 0 0\nf 0 1 1\n", "out of range"),
        ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 9\n", "triangle 0"),
    ] {
        let e = parse_obj(text, "template_x.obj").unwrap_err().to_string();
        assert!(
            e.contains("template_x.obj") && e.contains(wanted),
            "`{wanted}` not in: {e}"
        );
    }
}
