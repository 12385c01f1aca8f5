//! Acceptance tests of the simulated lab.

mod cameras {
    use flexrec_sim::camera::{Camera, default_rig};
    use flexrec_sim::clock::StreamKind;
    use flexrec_sim::mesh::TriMesh;
    use flexrec_sim::objects;
    use flexrec_sim::render::{
        DepthFrame, LABEL_GRAZING, LABEL_OBJECT, LABEL_SCREEN_DISPLAY, LABEL_TABLE, LabRenderer,
        RenderConfig, SCREEN_BRIGHT_DN, SCREEN_DARK_DN, bench_render, bench_world,
    };
    use flexrec_sim::robot::{self, STICK_LENGTH_M, STICK_RADIUS_M};
    use flexrec_sim::scene::{CameraId, SceneLayout};
    use flexrec_sim::screen::{
        DigitLayout, SyncScreenTiming, frame_index_at, screen_timecode, segment_lit,
    };
    use flexrec_sim::world::{Phase, RobotState, StickState, World, WorldConfig, WorldState};
    use nalgebra::{Isometry3, Point2, Point3, Vector3};

    /// 10:00:00:00 in LTC ns.
    const T0_NS: i64 = 10 * 3600 * 1_000_000_000;

    /// The default layout, the foam dice template, and a world with the dice dented by the stick.
    fn lab(tip_y_offset_m: f64) -> (SceneLayout, TriMesh, WorldState) {
        let layout = SceneLayout::default();
        let template = objects::object("foam_dice")
            .expect("foam_dice")
            .template_mesh();
        let mut mesh = template.clone();
        mesh.vertices = mesh
            .vertices
            .iter()
            .map(|p| layout.object_rest_pose * p)
            .collect();
        let (min_y, mid_z) = {
            let min_y = mesh
                .vertices
                .iter()
                .map(|p| p.y)
                .fold(f64::INFINITY, f64::min);
            let max_z = mesh
                .vertices
                .iter()
                .map(|p| p.z)
                .fold(f64::NEG_INFINITY, f64::max);
            (min_y, 0.5 * max_z)
        };
        // A 12 mm dent around the poke point on the front face.
        let dent = 0.012;
        let poke = Point3::new(0.0, min_y, mid_z);
        for p in &mut mesh.vertices {
            let r2 = (p.x - poke.x).powi(2) + (p.z - poke.z).powi(2);
            let falloff = (-r2 / (2.0 * 0.025f64.powi(2))).exp();
            if p.y < min_y + 0.03 {
                p.y += dent * falloff * (1.0 - (p.y - min_y) / 0.03);
            }
        }
        let tip = Point3::new(0.0, min_y + dent - tip_y_offset_m, mid_z);
        let ee = robot::ee_pose_for_tip(tip, Vector3::y());
        let stick = StickState {
            pose: ee,
            base_world: ee * Point3::origin(),
            tip_world: ee * Point3::new(0.0, 0.0, STICK_LENGTH_M),
            radius_m: STICK_RADIUS_M,
            length_m: STICK_LENGTH_M,
            refractive_index: 1.49,
        };
        let world = WorldState {
            ltc_time_ns: T0_NS,
            protocol_time_s: 1.0,
            phase: Phase::Hold,
            object_mesh_world: mesh,
            object_pose: layout.object_rest_pose,
            robot: Some(RobotState {
                ee_pose: ee,
                ee_velocity_mps: Vector3::zeros(),
                stick,
            }),
            contact: None,
            screen: layout.screen,
            table: layout.table,
        };
        (layout, template, world)
    }

    fn renderer(layout: &SceneLayout, template: &TriMesh, config: RenderConfig) -> LabRenderer {
        LabRenderer::new(default_rig(layout).unwrap(), layout, template, config).unwrap()
    }

    fn closest_on_triangle(
        p: &Point3<f64>,
        a: &Point3<f64>,
        b: &Point3<f64>,
        c: &Point3<f64>,
    ) -> Point3<f64> {
        // Ericson, Real-Time Collision Detection, 5.1.5.
        let ab = b - a;
        let ac = c - a;
        let ap = p - a;
        let d1 = ab.dot(&ap);
        let d2 = ac.dot(&ap);
        if d1 <= 0.0 && d2 <= 0.0 {
            return *a;
        }
        let bp = p - b;
        let d3 = ab.dot(&bp);
        let d4 = ac.dot(&bp);
        if d3 >= 0.0 && d4 <= d3 {
            return *b;
        }
        let vc = d1 * d4 - d3 * d2;
        if vc <= 0.0 && d1 >= 0.0 && d3 <= 0.0 {
            return a + ab * (d1 / (d1 - d3));
        }
        let cp = p - c;
        let d5 = ab.dot(&cp);
        let d6 = ac.dot(&cp);
        if d6 >= 0.0 && d5 <= d6 {
            return *c;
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

    fn distance_to_mesh(p: &Point3<f64>, mesh: &TriMesh) -> f64 {
        mesh.triangles
            .iter()
            .map(|t| {
                let [a, b, c] = t.map(|i| mesh.vertices[i as usize]);
                (closest_on_triangle(p, &a, &b, &c) - p).norm_squared()
            })
            .fold(f64::INFINITY, f64::min)
            .sqrt()
    }

    /// World points of the valid depth pixels of one frame, with their labels.
    fn depth_points(frame: &DepthFrame<'_>) -> Vec<(usize, Point3<f64>, u8)> {
        let intr = frame.intrinsics;
        let pose = frame.world_from_camera;
        let depth = frame.depth_mm;
        let labels = frame.labels;
        let w = intr.width as usize;
        depth
            .iter()
            .enumerate()
            .filter(|(_, d)| **d > 0)
            .map(|(i, &d)| {
                let p = intr
                    .deproject((i % w) as f64, (i / w) as f64, f64::from(d) * 1e-3)
                    .unwrap();
                (i, pose * p, labels[i])
            })
            .collect()
    }

    #[test]
    fn depth_points_lie_on_the_mesh_and_table_within_the_noise_model() {
        let (layout, template, world) = lab(0.0);
        let mut r = renderer(&layout, &template, RenderConfig::default());
        for id in [
            CameraId::Kinect0,
            CameraId::Kinect1,
            CameraId::D405_0,
            CameraId::D405_1,
        ] {
            let sensor = r.camera(id).unwrap().depth.unwrap();
            let frame = r
                .render(id, &world, world.ltc_time_ns)
                .unwrap()
                .depth
                .unwrap();
            let points = depth_points(&frame);
            let eye = frame.world_from_camera * Point3::origin();
            let object: Vec<_> = points.iter().filter(|p| p.2 == LABEL_OBJECT).collect();
            assert!(
                object.len() > 400,
                "{id}: only {} valid object depth pixels",
                object.len()
            );
            let step = (object.len() / 1500).max(1);
            let (mut sq, mut expected_sq, mut n) = (0.0, 0.0, 0usize);
            for (_, p, _) in object.iter().step_by(step) {
                let d = distance_to_mesh(p, &world.object_mesh_world);
                let z = (p - eye).norm();
                sq += d * d;
                // Noise along the ray plus 1 mm quantisation (variance 1/12 mm^2).
                expected_sq += sensor.noise_sigma_m(z).powi(2) + 1e-6 / 12.0;
                n += 1;
            }
            let rms = (sq / n as f64).sqrt();
            let expected = (expected_sq / n as f64).sqrt();
            eprintln!(
                "{id}: {n} object points, RMS distance to mesh {:.3} mm (noise model {:.3} mm)",
                rms * 1e3,
                expected * 1e3
            );
            // Distance to the surface is at most the along-ray error; it is not much smaller either
            // (the noise is there), unless the view is very oblique.
            assert!(
                rms < 1.3 * expected + 2e-4,
                "{id}: RMS {rms} vs expected {expected}"
            );
            assert!(
                rms > 0.3 * expected,
                "{id}: RMS {rms} is below the noise model {expected}: no noise?"
            );

            let table: Vec<_> = points.iter().filter(|p| p.2 == LABEL_TABLE).collect();
            if id.is_kinect() {
                assert!(
                    table.len() > 10_000,
                    "{id}: only {} table pixels",
                    table.len()
                );
                let rms_table = (table
                    .iter()
                    .map(|p| (p.1.z - layout.table.top_z_m).powi(2))
                    .sum::<f64>()
                    / table.len() as f64)
                    .sqrt();
                let max_z = table.iter().map(|p| (p.1 - eye).norm()).fold(0.0, f64::max);
                assert!(
                    rms_table < 1.3 * sensor.noise_sigma_m(max_z) + 5e-4,
                    "{id}: table RMS {rms_table}"
                );
            }
        }
    }

    #[test]
    fn colour_and_depth_silhouettes_agree_after_registration() {
        let (layout, template, world) = lab(0.0);
        let mut r = renderer(&layout, &template, RenderConfig::default());
        let bbox_min = world
            .object_mesh_world
            .vertices
            .iter()
            .fold(Vector3::repeat(f64::INFINITY), |m, p| m.inf(&p.coords));
        let bbox_max = world
            .object_mesh_world
            .vertices
            .iter()
            .fold(Vector3::repeat(f64::NEG_INFINITY), |m, p| m.sup(&p.coords));
        for id in [
            CameraId::Kinect0,
            CameraId::Kinect1,
            CameraId::D405_0,
            CameraId::D405_1,
        ] {
            let frame = r.render(id, &world, world.ltc_time_ns).unwrap();
            let (color, depth) = (frame.color.unwrap(), frame.depth.unwrap());
            let color_intr = *color.intrinsics;
            let color_from_world = color.world_from_camera.inverse();
            let (mut inter, mut union) = (0usize, 0usize);
            for (_, p, _) in depth_points(&depth) {
                // Depth-only segmentation: above the table and inside the object's bounding box.
                let margin = 0.01;
                let depth_says = p.z > layout.table.top_z_m + 0.006
                    && (0..3).all(|k| p[k] > bbox_min[k] - margin && p[k] < bbox_max[k] + margin);
                let color_says = color_intr
                    .project(&(color_from_world * p))
                    .filter(|q| {
                        q.x >= -0.5
                            && q.y >= -0.5
                            && q.x < color_intr.width as f64 - 0.5
                            && q.y < color_intr.height as f64 - 0.5
                    })
                    .is_some_and(|q: Point2<f64>| {
                        let idx =
                            q.y.round() as usize * color_intr.width as usize + q.x.round() as usize;
                        color.labels[idx] & !LABEL_GRAZING == LABEL_OBJECT
                    });
                inter += usize::from(depth_says && color_says);
                union += usize::from(depth_says || color_says);
            }
            let iou = inter as f64 / union as f64;
            eprintln!("{id}: silhouette IoU {iou:.3} over {union} pixels");
            assert!(union > 400, "{id}: object barely visible");
            assert!(iou > 0.9, "{id}: IoU {iou}");
        }
    }

    #[test]
    fn exposure_blend_weights_follow_the_refresh_arithmetic() {
        let timing = SyncScreenTiming::builder()
            .latency_ns(25_000_000)
            .refresh_hz(60)
            .build()
            .unwrap();
        // Find a refresh at which the displayed value changes, independently of the library:
        // refresh k is at floor(k * 1e9 / 60) ns and shows the timecode of (refresh - 25 ms).
        let refresh = |k: i64| (k as i128 * 1_000_000_000 / 60) as i64;
        let shown = |k: i64| ((refresh(k) - 25_000_000) as i128 * 30 / 1_000_000_000) as i64;
        let mut k = T0_NS / 1_000_000_000 * 60;
        while shown(k) == shown(k - 1) {
            k += 1;
        }
        let change = refresh(k);
        // An 8 ms exposure starting 3 ms before the change: 3/8 old value, 5/8 new value.
        let blend = timing
            .exposure_blend(change - 3_000_000, change + 5_000_000)
            .unwrap();
        assert_eq!(blend.len(), 2);
        assert_eq!(blend[0].frame_index, shown(k - 1));
        assert_eq!(blend[1].frame_index, shown(k));
        assert_eq!(blend[1].frame_index, blend[0].frame_index + 1);
        assert!((blend[0].weight - 0.375).abs() < 1e-12);
        assert!((blend[1].weight - 0.625).abs() < 1e-12);
        assert_eq!(blend[0].timecode, screen_timecode(shown(k - 1)));
        // A window inside one refresh shows a single value; the latency shifts what is shown.
        let single = timing
            .exposure_blend(change + 1_000_000, change + 9_000_000)
            .unwrap();
        assert_eq!(single.len(), 1);
        assert_eq!(single[0].weight, 1.0);
        assert_eq!(
            timing.displayed_at(change + 1_000_000).frame_count(),
            shown(k) % (24 * 3600 * 30)
        );
        assert!(single[0].frame_index < frame_index_at(change + 1_000_000));
        // A 40 ms exposure spans three refresh intervals; weights add to one.
        let long = timing
            .exposure_blend(change - 3_000_000, change + 37_000_000)
            .unwrap();
        let total: f64 = long.iter().map(|d| d.weight).sum();
        assert!((total - 1.0).abs() < 1e-12);
        assert!(long.len() >= 2);
        assert!(timing.exposure_blend(change, change).is_err());
        assert!(SyncScreenTiming::builder().refresh_hz(0).build().is_err());
    }

    /// Pixel of the colour image that sees screen texture coordinate `(u, v)` (texels).
    fn screen_pixel(
        layout: &SceneLayout,
        camera: &Camera,
        tex_w: usize,
        tex_h: usize,
        u: f64,
        v: f64,
    ) -> (usize, usize) {
        let s = &layout.screen;
        let local = Point3::new(
            (u / tex_w as f64 - 0.5) * s.width_m,
            (v / tex_h as f64 - 0.5) * s.height_m,
            0.0,
        );
        let world = s.pose * local;
        let pose = camera.world_from_color(&Isometry3::identity());
        let q = camera.color.project(&(pose.inverse() * world)).unwrap();
        (q.x.round() as usize, q.y.round() as usize)
    }

    #[test]
    fn straddling_exposure_blends_digit_intensities_by_the_weights() {
        let (layout, template, world) = lab(0.0);
        let config = RenderConfig::builder()
            .color_noise_sigma_dn(0.0)
            .build()
            .unwrap();
        let timing = *config.screen_timing();
        let mut r = renderer(&layout, &template, config);
        // A refresh where the shown frame number changes.
        let mut k = timing.last_refresh_index(T0_NS);
        while timing.displayed_frame_index(timing.refresh_time_ns(k))
            == timing.displayed_frame_index(timing.refresh_time_ns(k) - 1)
        {
            k += 1;
        }
        let change = timing.refresh_time_ns(k);
        let tex_w = 384usize;
        let tex_h =
            (tex_w as f64 * layout.screen.height_m / layout.screen.width_m).round() as usize;
        let digit_layout = DigitLayout::for_texture(tex_w, tex_h);
        for id in [
            CameraId::Kinect0,
            CameraId::Kinect1,
            CameraId::Mvs0,
            CameraId::Mvs1,
        ] {
            let camera = r.camera(id).unwrap().clone();
            let exposure = camera.exposure_ns as i64;
            // Start so that 30% of the exposure sees the old value.
            let start = change - (exposure * 3) / 10;
            let frame = r
                .render_stream(id, StreamKind::Color, &world, start, start + exposure)
                .unwrap();
            assert!(frame.depth.is_none());
            let frame = frame.color.unwrap();
            // A 240 Hz screen: the exposure spans the timecode change and possibly one more
            // refresh (the marker advances at each).
            let blend = frame.screen_blend;
            assert!((2..=3).contains(&blend.len()), "{id}: {blend:?}");
            let old = blend[0];
            assert!(
                (old.weight - 0.3).abs() < 1e-6,
                "{id}: old weight {}",
                old.weight
            );
            assert_eq!(blend[1].frame_index, old.frame_index + 1, "{id}");
            for pair in blend.windows(2) {
                assert_eq!(pair[1].marker_index, pair[0].marker_index + 1, "{id}");
            }
            let w = camera.color.width as usize;
            let range = f64::from(SCREEN_BRIGHT_DN - SCREEN_DARK_DN);
            let dn_at = |cu: f64, cv: f64| {
                let (px, py) = screen_pixel(&layout, &camera, tex_w, tex_h, cu, cv);
                let idx = py * w + px;
                assert_eq!(
                    frame.labels[idx], LABEL_SCREEN_DISPLAY,
                    "{id}: probe pixel is not on the display"
                );
                f64::from(frame.rgb8[3 * idx])
            };
            // Each marker cell integrates the weight of the values that light it.
            for j in 0..8usize {
                let (x0, y0, x1, y1) = digit_layout.marker_rect(j);
                let lit: f64 = blend
                    .iter()
                    .filter(|d| d.marker_index.rem_euclid(8) as usize == j)
                    .map(|d| d.weight)
                    .sum();
                let expected = f64::from(SCREEN_DARK_DN) + lit * range;
                let got = dn_at(0.5 * (x0 + x1) as f64, 0.5 * (y0 + y1) as f64);
                assert!(
                    (got - expected).abs() <= 0.06 * range,
                    "{id}: marker cell {j}: DN {got}, expected {expected:.1}"
                );
            }
            // The last digit (frames units) changes; check segments lit in one value only, in
            // both or in neither at their centres.
            let mut checked = 0;
            for seg in [0usize, 3, 6] {
                let (x0, y0, x1, y1) = digit_layout.segment_rect(7, seg);
                let (cu, cv) = (0.5 * (x0 + x1) as f64, 0.5 * (y0 + y1) as f64);
                let lit: f64 = blend
                    .iter()
                    .map(|d| {
                        f64::from(u8::from(segment_lit(d.timecode.frames % 10, seg))) * d.weight
                    })
                    .sum();
                let expected = f64::from(SCREEN_DARK_DN) + lit * range;
                let got = dn_at(cu, cv);
                // Horizontal strokes are only a few pixels thick: allow a little edge coverage.
                assert!(
                    (got - expected).abs() <= 0.12 * range,
                    "{id}: segment {seg}: DN {got}, expected {expected:.1} ({blend:?})"
                );
                checked += 1;
            }
            assert_eq!(checked, 3);
            // The screen is readable: at least 120 px wide in the Kinects' colour images.
            let cols: std::collections::BTreeSet<usize> = frame
                .labels
                .iter()
                .enumerate()
                .filter(|(_, l)| **l == LABEL_SCREEN_DISPLAY)
                .map(|(i, _)| i % w)
                .collect();
            if id.is_kinect() {
                assert!(
                    cols.len() >= 120,
                    "{id}: screen only {} px wide",
                    cols.len()
                );
            }
        }
    }

    #[test]
    fn same_seed_renders_the_same_bits_and_another_seed_differs() {
        let (layout, template, world) = lab(0.0);
        let mut a = renderer(
            &layout,
            &template,
            RenderConfig::builder().seed(11).build().unwrap(),
        );
        let mut b = renderer(
            &layout,
            &template,
            RenderConfig::builder().seed(11).build().unwrap(),
        );
        let mut c = renderer(
            &layout,
            &template,
            RenderConfig::builder().seed(12).build().unwrap(),
        );
        for id in CameraId::ALL {
            for t in [world.ltc_time_ns, world.ltc_time_ns + 33_366_667] {
                let fa = a.render(id, &world, t).unwrap();
                let (ca, da) = (
                    fa.color.unwrap().rgb8.to_vec(),
                    fa.depth.map(|d| d.depth_mm.to_vec()),
                );
                let fb = b.render(id, &world, t).unwrap();
                assert!(
                    ca == fb.color.unwrap().rgb8,
                    "{id}: colour differs for the same seed"
                );
                assert!(
                    da.as_deref() == fb.depth.map(|d| d.depth_mm),
                    "{id}: depth differs for the same seed"
                );
                let fc = c.render(id, &world, t).unwrap();
                assert!(
                    ca != fc.color.unwrap().rgb8,
                    "{id}: colour identical for another seed"
                );
                if let Some(da) = &da {
                    assert!(
                        da[..] != *fc.depth.unwrap().depth_mm,
                        "{id}: depth identical for another seed"
                    );
                }
            }
        }
    }

    #[test]
    fn d405s_ride_on_the_end_effector_and_see_the_object() {
        let (layout, template, near) = lab(0.0);
        let (_, _, far) = lab(0.10);
        let mut r = renderer(&layout, &template, RenderConfig::default());
        for id in [CameraId::D405_0, CameraId::D405_1] {
            let mount = r
                .camera(id)
                .unwrap()
                .world_from_color(&Isometry3::identity());
            let f_near = r
                .render(id, &near, near.ltc_time_ns)
                .unwrap()
                .color
                .unwrap();
            let pose_near = f_near.world_from_camera;
            let n_near = f_near
                .labels
                .iter()
                .filter(|l| **l & !LABEL_GRAZING == LABEL_OBJECT)
                .count();
            let f_far = r.render(id, &far, far.ltc_time_ns).unwrap().color.unwrap();
            let n_far = f_far
                .labels
                .iter()
                .filter(|l| **l & !LABEL_GRAZING == LABEL_OBJECT)
                .count();
            let ee_near = near.robot.unwrap().ee_pose;
            assert!(
                ((ee_near * mount).translation.vector - pose_near.translation.vector).norm()
                    < 1e-12
            );
            assert!(
                (f_far.world_from_camera.translation.vector - pose_near.translation.vector).norm()
                    > 0.099
            );
            assert!(
                n_near > n_far,
                "{id}: object should look bigger from closer ({n_near} vs {n_far} px)"
            );
        }
    }

    #[test]
    fn rig_provides_camera_info_for_every_stream() {
        let layout = SceneLayout::default();
        let rig = default_rig(&layout).unwrap();
        let ids: Vec<_> = rig.iter().map(|c| c.id).collect();
        assert_eq!(ids, CameraId::ALL.to_vec());
        for c in &rig {
            let info = c.color_camera_info();
            assert_eq!(info.distortion_model, "plumb_bob");
            assert_eq!(info.d.len(), 5);
            assert_eq!(
                (info.k[0], info.k[2], info.k[4], info.k[5]),
                (c.color.fx, c.color.cx, c.color.fy, c.color.cy)
            );
            assert_eq!(info.p[3], 0.0);
            assert_eq!(c.depth.is_some(), c.id.has_depth());
            let expected = match c.id {
                CameraId::Kinect0 | CameraId::Kinect1 | CameraId::Mvs0 | CameraId::Mvs1 => {
                    (1280, 720)
                }
                _ => (848, 480),
            };
            assert_eq!((info.width, info.height), expected);
            if c.id.is_kinect() {
                let d = c.depth_camera_info().unwrap();
                assert_eq!((d.width, d.height), (640, 576));
                assert!(d.d.iter().any(|&v| v != 0.0) && info.d.iter().any(|&v| v != 0.0));
                assert!(c.depth.unwrap().color_from_depth.translation.vector.norm() > 0.01);
            }
        }
    }

    #[test]
    fn colour_frames_compress_like_camera_footage() {
        let (layout, template, world) = lab(0.0);
        let mut r = renderer(&layout, &template, RenderConfig::default());
        for id in CameraId::ALL {
            let frame = r.render(id, &world, world.ltc_time_ns).unwrap();
            let color = frame.color.unwrap();
            let rgb = color.rgb8;
            let ratio = rgb.len() as f64 / lz4_flex::compress(rgb).len() as f64;
            let mut jpeg = Vec::new();
            jpeg_encoder::Encoder::new(&mut jpeg, 90)
                .encode(
                    rgb,
                    color.intrinsics.width as u16,
                    color.intrinsics.height as u16,
                    jpeg_encoder::ColorType::Rgb,
                )
                .unwrap();
            let jpeg_ratio = rgb.len() as f64 / jpeg.len() as f64;
            eprintln!("{id}: colour JPEG q90 ratio {jpeg_ratio:.1}");
            // Camera footage at quality 90 compresses roughly 5-30x; flat synthetic images far more.
            assert!(
                jpeg_ratio > 3.0 && jpeg_ratio < 40.0,
                "{id}: JPEG ratio {jpeg_ratio:.1}"
            );
            eprintln!("{id}: colour lz4 ratio {ratio:.2}");
            assert!(
                ratio < 3.0,
                "{id}: colour compresses {ratio:.1}x: too clean for a camera"
            );
            if let Some(d) = frame.depth.map(|d| d.depth_mm) {
                let bytes: Vec<u8> = d.iter().flat_map(|v| v.to_le_bytes()).collect();
                let ratio = bytes.len() as f64 / lz4_flex::compress(&bytes).len() as f64;
                eprintln!("{id}: depth lz4 ratio {ratio:.2}");
                assert!(ratio < 12.0, "{id}: depth compresses {ratio:.1}x");
            }
        }
    }

    #[test]
    fn bench_reports_a_rate_for_every_camera() {
        let (layout, template, world) = lab(0.0);
        let mut r = renderer(&layout, &template, RenderConfig::default());
        let bench = bench_render(&mut r, std::slice::from_ref(&world), 2).unwrap();
        assert_eq!(bench.cameras.len(), 6);
        for c in &bench.cameras {
            assert!(c.frames_per_s > 0.0 && (c.ratio - c.frames_per_s / 30.0).abs() < 1e-9);
        }
        assert!(bench.all_cameras_ratio > 0.0);
        assert!(bench_render(&mut r, &[], 2).is_err());
    }

    #[test]
    fn a_simulated_poke_session_renders_frame_by_frame() {
        let world = World::new(WorldConfig::new("plush_volleyball")).unwrap();
        let mut r = LabRenderer::for_world(&world, RenderConfig::default()).unwrap();
        let mut d405_poses = Vec::new();
        for index in [0u64, 40, 80] {
            for id in CameraId::ALL {
                let (timing, state) = world.state_for_frame(id, StreamKind::Color, index).unwrap();
                let expected = r
                    .config()
                    .screen_timing()
                    .exposure_blend(timing.exposure_start_ltc_ns, timing.exposure_end_ltc_ns)
                    .unwrap();
                let f = r
                    .render_stream(
                        id,
                        StreamKind::Color,
                        &state,
                        timing.exposure_start_ltc_ns,
                        timing.exposure_end_ltc_ns,
                    )
                    .unwrap()
                    .color
                    .unwrap();
                assert_eq!(f.screen_blend, &expected[..], "{id}");
                let object = f
                    .labels
                    .iter()
                    .filter(|l| **l & !LABEL_GRAZING == LABEL_OBJECT)
                    .count();
                assert!(
                    object > 500,
                    "{id} frame {index}: object covers {object} px"
                );
                if id == CameraId::D405_0 {
                    d405_poses.push(f.world_from_camera);
                }
                if id.has_depth() {
                    let (dt, ds) = world.state_for_frame(id, StreamKind::Depth, index).unwrap();
                    let d = r
                        .render_stream(
                            id,
                            StreamKind::Depth,
                            &ds,
                            dt.exposure_start_ltc_ns,
                            dt.exposure_end_ltc_ns,
                        )
                        .unwrap();
                    assert!(d.color.is_none());
                    let d = d.depth.unwrap();
                    let valid = d.depth_mm.iter().filter(|v| **v > 0).count();
                    assert!(
                        valid > d.depth_mm.len() / 3,
                        "{id}: only {valid} valid depth pixels"
                    );
                }
            }
        }
        // The robot moves during the protocol, and the D405 with it.
        let moved = (d405_poses[0].translation.vector - d405_poses[2].translation.vector).norm();
        assert!(moved > 0.005, "d405_0 moved {moved} m");
        assert!(
            r.render_stream(CameraId::Mvs0, StreamKind::Depth, &world.state_at(0), 0, 1)
                .is_err()
        );
    }

    /// `capture` makes the images a device makes stream by stream: colour of the world at the
    /// colour mid-exposure, depth at the depth mid-exposure, byte for byte (the D405, whose two
    /// images share an imager and an exposure, renders once).
    #[test]
    fn capture_equals_rendering_each_stream_at_its_own_exposure() {
        let world = World::new(WorldConfig::new("foam_dice")).unwrap();
        let mut a = LabRenderer::for_world(&world, RenderConfig::default()).unwrap();
        let mut b = LabRenderer::for_world(&world, RenderConfig::default()).unwrap();
        for index in [0u64, 75, 110] {
            for id in CameraId::ALL {
                let (ct, cs) = world.state_for_frame(id, StreamKind::Color, index).unwrap();
                let cap = a.capture(&world, id, index).unwrap();
                assert_eq!(cap.color_timing, ct);
                assert_eq!(cap.state.ltc_time_ns, cs.ltc_time_ns);
                let color = b
                    .render_stream(
                        id,
                        StreamKind::Color,
                        &cs,
                        ct.exposure_start_ltc_ns,
                        ct.exposure_end_ltc_ns,
                    )
                    .unwrap()
                    .color
                    .unwrap();
                let got = cap.frame.color.unwrap();
                assert!(got.rgb8 == color.rgb8, "{id} frame {index}: colour differs");
                assert!(
                    got.labels == color.labels,
                    "{id} frame {index}: labels differ"
                );
                assert_eq!(got.world_from_camera, color.world_from_camera);
                if !id.has_depth() {
                    assert!(cap.frame.depth.is_none() && cap.depth_timing.is_none());
                    continue;
                }
                let (dt, ds) = world.state_for_frame(id, StreamKind::Depth, index).unwrap();
                assert_eq!(cap.depth_timing, Some(dt));
                let depth = b
                    .render_stream(
                        id,
                        StreamKind::Depth,
                        &ds,
                        dt.exposure_start_ltc_ns,
                        dt.exposure_end_ltc_ns,
                    )
                    .unwrap()
                    .depth
                    .unwrap();
                let got = cap.frame.depth.unwrap();
                assert!(
                    got.depth_mm == depth.depth_mm,
                    "{id} frame {index}: depth differs"
                );
                assert!(
                    got.labels == depth.labels,
                    "{id} frame {index}: depth labels differ"
                );
                assert_eq!(got.exposure_start_ltc_ns, dt.exposure_start_ltc_ns);
            }
        }
    }

    /// A fixed camera works out its background's depth once and then only refreshes the noise
    /// outside what the object covers: the frames equal those of a renderer that has just been
    /// made (whose first frame computes every pixel), bit for bit.
    #[test]
    fn cached_background_depth_equals_depth_computed_afresh() {
        let world = World::new(WorldConfig::new("foam_dice")).unwrap();
        let mut warm = LabRenderer::for_world(&world, RenderConfig::default()).unwrap();
        let id = CameraId::Kinect0;
        warm.capture(&world, id, 0).unwrap();
        for index in [60u64, 90] {
            let mut fresh = LabRenderer::for_world(&world, RenderConfig::default()).unwrap();
            let a = warm
                .capture(&world, id, index)
                .unwrap()
                .frame
                .depth
                .unwrap();
            let b = fresh
                .capture(&world, id, index)
                .unwrap()
                .frame
                .depth
                .unwrap();
            assert!(a.depth_mm == b.depth_mm, "frame {index}: depth differs");
            assert!(a.depth_mm.iter().filter(|d| **d > 0).count() > a.depth_mm.len() / 3);
        }
    }

    #[test]
    fn bench_world_covers_a_whole_protocol() {
        let world = World::new(WorldConfig::new("foam_dice")).unwrap();
        let bench = bench_world(&world, RenderConfig::default(), 2).unwrap();
        assert_eq!(
            bench.cameras.iter().map(|c| c.camera).collect::<Vec<_>>(),
            CameraId::ALL.to_vec()
        );
    }

    /// Prints the render rates of the default rig over a poke session
    /// (`cargo test -p flexrec-sim --release --test sim -- --ignored print_render_bench --nocapture`).
    #[test]
    #[ignore]
    fn print_render_bench() {
        let world = World::new(WorldConfig::new("foam_dice")).unwrap();
        let bench = bench_world(&world, RenderConfig::default(), 90).unwrap();
        for c in &bench.cameras {
            eprintln!(
                "{}: {:.1} frames/s wall ({:.2}x the {} Hz needed), {:.2}x by thread CPU time",
                c.camera,
                c.frames_per_s,
                c.ratio,
                c.required_hz,
                c.cpu_ratio.unwrap_or(f64::NAN)
            );
        }
        eprintln!(
            "all six cameras on one core: {:.2}x real time wall, {:.2}x by CPU time",
            bench.all_cameras_ratio,
            bench.all_cameras_cpu_ratio.unwrap_or(f64::NAN)
        );
    }

    /// Writes every camera's colour and depth image to the temp directory for inspection
    /// (`cargo test -p flexrec-sim --release --test sim -- --ignored write_debug_images`).
    #[test]
    #[ignore]
    fn write_debug_images() {
        let (layout, template, lab_world) = lab(0.0);
        let mut r = renderer(&layout, &template, RenderConfig::default());
        let session = World::new(WorldConfig::new("plush_volleyball")).unwrap();
        let mut rs = LabRenderer::for_world(&session, RenderConfig::default()).unwrap();
        let press =
            session.protocol_start_ltc_ns() + (session.protocol_duration_s() * 0.3e9) as i64;
        let session_world = session.state_at(press);
        let dir = std::env::temp_dir();
        for (tag, renderer, world) in [
            ("dice", &mut r, &lab_world),
            ("session", &mut rs, &session_world),
        ] {
            for id in CameraId::ALL {
                let frame = renderer
                    .render(id, world, world.ltc_time_ns + 11_000_000)
                    .unwrap();
                let c = frame.color.unwrap();
                let name = format!("flexrec_sim_{tag}_{id}_color.png");
                write_png(
                    &dir.join(name),
                    c.intrinsics.width,
                    c.intrinsics.height,
                    png::ColorType::Rgb,
                    c.rgb8,
                );
                if let Some(d) = frame.depth {
                    let (di, d) = (d.intrinsics, d.depth_mm);
                    let grey: Vec<u8> = d
                        .iter()
                        .map(|&v| {
                            if v == 0 {
                                0
                            } else {
                                (255.0 - (f64::from(v) - 200.0) / 8.0).clamp(1.0, 255.0) as u8
                            }
                        })
                        .collect();
                    let name = format!("flexrec_sim_{tag}_{id}_depth.png");
                    write_png(
                        &dir.join(name),
                        di.width,
                        di.height,
                        png::ColorType::Grayscale,
                        &grey,
                    );
                }
            }
        }
    }

    fn write_png(path: &std::path::Path, w: u32, h: u32, color: png::ColorType, data: &[u8]) {
        let file = std::io::BufWriter::new(std::fs::File::create(path).unwrap());
        let mut enc = png::Encoder::new(file, w, h);
        enc.set_color(color);
        enc.set_depth(png::BitDepth::Eight);
        enc.write_header().unwrap().write_image_data(data).unwrap();
    }
}

mod world {
    use flexrec_sim::clock::StreamKind;
    use flexrec_sim::mesh::TriMesh;
    use flexrec_sim::objects::{self, all_objects};
    use flexrec_sim::robot::RobotSample;
    use flexrec_sim::scene::CameraId;
    use flexrec_sim::stiffness::{RansacOptions, fit_stiffness_ransac};
    use flexrec_sim::truth::{GroundTruth, TruthOptions};
    use flexrec_sim::world::{Phase, Protocol, World, WorldConfig, sequences_per_object};

    fn poke_world(object: &str, seed: u64, sequence: u32) -> World {
        World::new(WorldConfig::new(object).seed(seed).sequence_index(sequence))
            .expect("poke world")
    }

    fn drop_world(object: &str, seed: u64, sequence: u32) -> World {
        World::new(
            WorldConfig::new(object)
                .seed(seed)
                .protocol(Protocol::Drop)
                .sequence_index(sequence),
        )
        .expect("drop world")
    }

    /// Indentation and axial force as the paper derives them from robot data alone: within each
    /// contact run, the tip's travel along the tool axis since the last sample before contact,
    /// against the measured force projected on the stick axis.
    fn indentation_and_force(samples: &[RobotSample]) -> (Vec<f64>, Vec<f64>) {
        let (mut d, mut f) = (Vec::new(), Vec::new());
        let mut onset = None;
        for (i, s) in samples.iter().enumerate() {
            if !s.in_contact {
                onset = None;
                continue;
            }
            let origin = *onset.get_or_insert_with(|| samples[i.saturating_sub(1)].tip_world());
            let axis = s.tool_z_world();
            d.push((s.tip_world() - origin).dot(&axis));
            f.push(-s.force_world_n.dot(&axis));
        }
        (d, f)
    }

    fn assert_closed(mesh: &TriMesh, what: &str) {
        assert!(
            mesh.is_closed_manifold(),
            "{what}: {}",
            mesh.manifold_defect()
                .map(|d| d.to_string())
                .unwrap_or_default()
        );
    }

    #[test]
    fn templates_are_closed_manifolds_of_the_published_size() {
        let all = all_objects();
        assert_eq!(all.len(), 18);
        for o in &all {
            let m = o.template_mesh();
            assert_closed(&m, &o.name);
            let n = m.vertices.len();
            assert!((1000..=5000).contains(&n), "{}: {n} vertices", o.name);
            let bb = m.bounding_box().unwrap();
            let err = (bb.extent() - o.extent_m()).amax();
            assert!(
                err < 1e-9,
                "{}: extent {:?} vs {:?}",
                o.name,
                bb.extent(),
                o.extent_m()
            );
            assert!(bb.min.z.abs() < 1e-12, "{} does not rest on z = 0", o.name);
            let fill = m.volume() / (bb.extent().x * bb.extent().y * bb.extent().z);
            assert!(
                fill > 0.2 && fill < 1.0,
                "{}: fills {fill:.2} of its box",
                o.name
            );
        }
    }

    #[test]
    fn ransac_stiffness_from_every_poke_sequence_matches_the_table_for_all_objects() {
        let seed = 11;
        for o in all_objects() {
            let mut worst: f64 = 0.0;
            let n = sequences_per_object(seed, &o.name, Protocol::Poke);
            for sequence in 0..n {
                let w = poke_world(&o.name, seed, sequence);
                let (d, f) = indentation_and_force(&w.robot_samples());
                assert!(
                    d.len() > 100,
                    "{} #{sequence}: only {} samples in contact",
                    o.name,
                    d.len()
                );
                let fit = fit_stiffness_ransac(&d, &f, &RansacOptions::default()).expect("fit");
                let rel = fit.stiffness_n_per_m / o.stiffness_n_per_m - 1.0;
                assert!(
                    rel.abs() < 0.05,
                    "{} #{sequence}: fitted {:.1} N/m vs table {} N/m",
                    o.name,
                    fit.stiffness_n_per_m,
                    o.stiffness_n_per_m
                );
                if rel.abs() > worst.abs() {
                    worst = rel;
                }
            }
            println!(
                "{:<18} k_table {:>6.0} N/m, {n} sequences, worst fit {:+.2} %",
                o.name,
                o.stiffness_n_per_m,
                100.0 * worst
            );
        }
    }

    #[test]
    fn poke_sequences_follow_the_protocol() {
        for o in all_objects() {
            let n = sequences_per_object(3, &o.name, Protocol::Poke);
            assert!((4..=8).contains(&n), "{}: {n} sequences", o.name);
            assert_eq!(sequences_per_object(3, &o.name, Protocol::Drop), 3);
            let w = poke_world(&o.name, 3, n - 1);
            let plan = w.poke_plan().unwrap();
            assert!((5.0..6.0).contains(&plan.duration_s));
            assert!((2..=4).contains(&plan.cycles.len()));
            let u = plan.direction();
            assert!(
                u.z.abs() < 1e-12 && (u.norm() - 1.0).abs() < 1e-12,
                "poke direction must be horizontal"
            );
            // 120 Hz robot log over lead-in + protocol + lead-out.
            let expected = (w.session_end_ltc_ns() - w.session_start_ltc_ns()) as f64 * 120e-9;
            assert!((w.robot_sample_count() as f64 - expected).abs() <= 1.0);
            // Peak forces reach the 2–10 N targets (or the indentation cap for very soft objects).
            let samples = w.robot_samples();
            for c in &plan.cycles {
                let peak = samples
                    .iter()
                    .filter(|s| {
                        let t = w.protocol_time_s(s.ltc_time_ns);
                        t > c.contact_s && t < c.release_end_s
                    })
                    .map(|s| -s.force_world_n.dot(&s.tool_z_world()))
                    .fold(0.0, f64::max);
                let expected = o.stiffness_n_per_m * c.depth_m;
                assert!((2.0..10.0).contains(&c.target_force_n));
                assert!(expected <= c.target_force_n + 1e-9);
                assert!(
                    (peak - expected).abs() < 0.35,
                    "{}: peak {peak:.2} N, expected {expected:.2} N",
                    o.name
                );
            }
            // Phases in order within each cycle, and the stick out of contact between pokes.
            assert_eq!(w.state_at(w.session_start_ltc_ns()).phase, Phase::Idle);
            let c0 = plan.cycles[0];
            let at = |t: f64| w.state_at(w.protocol_start_ltc_ns() + (t * 1e9) as i64);
            assert_eq!(
                at(0.5 * (c0.approach_start_s + c0.contact_s)).phase,
                Phase::Approach
            );
            assert_eq!(
                at(0.5 * (c0.contact_s + c0.press_end_s)).phase,
                Phase::Press
            );
            let hold = at(0.5 * (c0.press_end_s + c0.hold_end_s));
            assert_eq!(hold.phase, Phase::Hold);
            assert!((hold.contact.unwrap().indentation_m - c0.depth_m).abs() < 1e-12);
            assert!(!at(c0.release_end_s + 1e-3).contact.unwrap().in_contact);
        }
    }

    /// The largest depth by which any vertex lies inside the stick (0 if none does).
    fn stick_penetration(mesh: &TriMesh, stick: &flexrec_sim::world::StickState) -> f64 {
        let u = (stick.tip_world - stick.base_world).normalize();
        mesh.vertices
            .iter()
            .map(|v| {
                let rel = v - stick.tip_world;
                let behind_tip = -rel.dot(&u);
                let rho = (rel + u * behind_tip).norm();
                if behind_tip > 0.0 && behind_tip < stick.length_m && rho < stick.radius_m {
                    behind_tip.min(stick.radius_m - rho)
                } else {
                    0.0
                }
            })
            .fold(0.0, f64::max)
    }

    #[test]
    fn the_stick_end_rides_on_the_deformed_surface_without_penetrating() {
        for o in all_objects() {
            let name = o.name.as_str();
            let w = poke_world(name, 5, 1);
            let plan = w.poke_plan().unwrap();
            let u = plan.direction();
            let rest = w.state_at(w.session_start_ltc_ns());
            for c in &plan.cycles {
                let at = |t: f64| w.state_at(w.protocol_start_ltc_ns() + (t * 1e9) as i64);
                let touch = at(c.contact_s);
                let hold = at(0.5 * (c.press_end_s + c.hold_end_s));
                let stick = hold.robot.unwrap().stick;
                // Along the stick axis the rest surface lies the axis gap (oblique or curved
                // surfaces touch the rim first) beyond the first-touch tip position; once the
                // punch face passes it, the deformed surface lies on the face.
                let back = 0.05 + c.depth_m;
                let probe = stick.tip_world - u * back;
                let (s_def, _) = hold.object_mesh_world.ray_intersect(&probe, &u).unwrap();
                let (s_rest, _) = rest.object_mesh_world.ray_intersect(&probe, &u).unwrap();
                // Within 1 mm: the triangle under the axis may span a vertex outside the face or
                // one the face has not reached yet (vertex spacing is a few millimetres).
                let expected_def = 0.05 + c.depth_m.max(plan.axis_gap_m);
                assert!(
                    (s_def - expected_def).abs() < 1e-3,
                    "{name}: deformed surface {:.3} mm off (depth {:.1} mm, axis gap {:.1} mm)",
                    (s_def - expected_def) * 1e3,
                    c.depth_m * 1e3,
                    plan.axis_gap_m * 1e3
                );
                let expected_rest = 0.05 + plan.axis_gap_m;
                assert!(
                    (s_rest - expected_rest).abs() < 1e-6,
                    "{name}: rest surface off by {:.3} mm",
                    (s_rest - expected_rest) * 1e3
                );
                // The stick never pushes through the surface: at first touch and at full depth no
                // vertex lies inside it.
                for (st, what) in [(&touch, "touch"), (&hold, "hold")] {
                    let pen = stick_penetration(&st.object_mesh_world, &st.robot.unwrap().stick);
                    assert!(
                        pen < 1e-9,
                        "{name} {what}: a vertex is {:.3} mm inside the stick",
                        pen * 1e3
                    );
                }
                // The far side of the object did not move.
                let far = |m: &TriMesh| {
                    m.vertices
                        .iter()
                        .map(|v| v.coords.dot(&u))
                        .fold(f64::NEG_INFINITY, f64::max)
                };
                assert!(
                    (far(&hold.object_mesh_world) - far(&rest.object_mesh_world)).abs()
                        < 0.25 * c.depth_m + 1e-4,
                    "{name}"
                );
            }
        }
    }

    #[test]
    fn deformed_meshes_stay_closed_manifold_and_keep_volume() {
        for o in all_objects() {
            let v0 = o.template_mesh().volume();
            let poke = poke_world(&o.name, 21, 0);
            let plan = poke.poke_plan().unwrap();
            let mut instants: Vec<i64> = (0..poke.frame_count(CameraId::Mvs0))
                .step_by(6)
                .map(|i| {
                    poke.frame_timing(CameraId::Mvs0, StreamKind::Color, i)
                        .unwrap()
                        .mid_exposure_ltc_ns
                })
                .collect();
            instants.extend(
                plan.cycles
                    .iter()
                    .map(|c| poke.protocol_start_ltc_ns() + (c.press_end_s * 1e9) as i64),
            );
            let drop = drop_world(&o.name, 21, 2);
            let dp = drop.drop_plan().unwrap();
            let deepest = dp
                .bottom_height_m
                .iter()
                .enumerate()
                .min_by(|a, b| a.1.total_cmp(b.1))
                .unwrap()
                .0;
            let t_deepest = drop.protocol_start_ltc_ns()
                + ((dp.release_s + deepest as f64 * flexrec_sim::drop::DROP_SAMPLE_S) * 1e9) as i64;
            let mut drop_instants: Vec<i64> = (0..drop.frame_count(CameraId::Mvs0))
                .step_by(4)
                .map(|i| {
                    drop.frame_timing(CameraId::Mvs0, StreamKind::Color, i)
                        .unwrap()
                        .mid_exposure_ltc_ns
                })
                .collect();
            drop_instants.push(t_deepest);
            let mut max_dev: f64 = 0.0;
            for (w, ts) in [(&poke, &instants), (&drop, &drop_instants)] {
                for &t in ts {
                    let st = w.state_at(t);
                    assert_closed(&st.object_mesh_world, &o.name);
                    assert_eq!(
                        st.object_mesh_world.triangles,
                        w.template().triangles,
                        "topology changed"
                    );
                    let dev = (st.object_mesh_world.volume() - v0).abs() / v0;
                    max_dev = max_dev.max(dev);
                    assert!(
                        dev < 0.10,
                        "{}: volume off by {:.1} % at {:?}",
                        o.name,
                        dev * 100.0,
                        st.phase
                    );
                    let lowest = st
                        .object_mesh_world
                        .vertices
                        .iter()
                        .map(|v| v.z)
                        .fold(f64::INFINITY, f64::min);
                    assert!(
                        lowest > -1e-9,
                        "{}: vertex {lowest} m below the table at {:?}",
                        o.name,
                        st.phase
                    );
                }
            }
            // The deepest instant is really squashed.
            let squashed = drop.state_at(t_deepest);
            assert_eq!(squashed.phase, Phase::Impact);
            let h = squashed
                .object_mesh_world
                .bounding_box()
                .unwrap()
                .extent()
                .z;
            assert!(
                h < o.extent_m().z * 0.99,
                "{}: not squashed ({h} m)",
                o.name
            );
            println!(
                "{:<18} max volume deviation {:.2} %, drop squash {:.1} mm",
                o.name,
                max_dev * 100.0,
                dp.max_squash_m * 1e3
            );
        }
    }

    #[test]
    fn drops_fall_squash_rebound_and_settle() {
        for o in all_objects() {
            let w = drop_world(&o.name, 8, 0);
            let p = w.drop_plan().unwrap();
            assert!((1.95..2.05).contains(&p.release_height_m));
            // Free fall: the first impact follows the release by sqrt(2 h / g).
            let fall = p.first_impact_s - p.release_s;
            let expected = (2.0 * p.release_height_m / 9.81).sqrt();
            assert!(
                (fall - expected).abs() < 1e-3,
                "{}: fell {fall:.4} s, expected {expected:.4} s",
                o.name
            );
            assert_eq!(
                w.frame_count(CameraId::Mvs0) as f64,
                ((w.session_end_ltc_ns() - w.session_start_ltc_ns()) as f64 * 60e-9).ceil()
            );
            let at = |t: f64| w.state_at(w.protocol_start_ltc_ns() + (t * 1e9) as i64);
            let z = |t: f64| at(t).object_pose.translation.z;
            // In the capture window before impact the object is falling and above the support.
            assert_eq!(at(0.1).phase, Phase::Falling);
            assert!(z(0.1) > 0.1);
            // After the impact it rises again (rebound), lower than it fell, then rests.
            let peak_after = (0..400)
                .map(|i| z(p.first_impact_s + 0.03 + i as f64 * 1e-3))
                .fold(f64::NEG_INFINITY, f64::max);
            assert!(
                peak_after > 0.005 && peak_after < 0.3 * p.release_height_m,
                "{}: rebound {peak_after:.3} m",
                o.name
            );
            assert!(
                p.settle_s < p.duration_s + 0.5,
                "{}: settles at {:.2} s",
                o.name,
                p.settle_s
            );
            let end = at(p.duration_s + 0.4);
            // At rest the static squash is m g / k_impact.
            let static_sq = p.mass_kg * 9.81 / p.impact_stiffness_n_per_m;
            let sq = -end.object_pose.translation.z;
            assert!(
                (sq - static_sq).abs() < 0.3 * static_sq + 2e-4,
                "{}: rests squashed {sq} m, static {static_sq} m, settled at {}",
                o.name,
                p.settle_s
            );
            assert!(w.state_at(w.protocol_start_ltc_ns()).robot.is_none());
        }
    }

    #[test]
    fn same_seed_gives_bit_identical_worlds_and_other_seeds_differ() {
        let bits = |m: &TriMesh| {
            m.vertices
                .iter()
                .flat_map(|v| [v.x.to_bits(), v.y.to_bits(), v.z.to_bits()])
                .collect::<Vec<_>>()
        };
        for protocol in [Protocol::Poke, Protocol::Drop] {
            let make = |seed| {
                World::new(
                    WorldConfig::new("plush_octopus")
                        .seed(seed)
                        .protocol(protocol),
                )
                .unwrap()
            };
            let (a, b, c) = (make(42), make(42), make(43));
            assert_eq!(a.session_end_ltc_ns(), b.session_end_ltc_ns());
            for i in (0..a.frame_count(CameraId::Mvs0)).step_by(7) {
                for cam in CameraId::ALL {
                    if i < a.frame_count(cam) {
                        assert_eq!(
                            a.frame_timing(cam, StreamKind::Color, i).unwrap(),
                            b.frame_timing(cam, StreamKind::Color, i).unwrap()
                        );
                    }
                }
                let t = a
                    .frame_timing(CameraId::Mvs0, StreamKind::Color, i)
                    .unwrap()
                    .mid_exposure_ltc_ns;
                let (sa, sb) = (a.state_at(t), b.state_at(t));
                assert_eq!(bits(&sa.object_mesh_world), bits(&sb.object_mesh_world));
                assert_eq!(sa.robot.map(|r| r.ee_pose), sb.robot.map(|r| r.ee_pose));
                assert_eq!(sa.contact, sb.contact);
            }
            for i in 0..a.robot_sample_count() {
                let (x, y) = (a.robot_sample(i).unwrap(), b.robot_sample(i).unwrap());
                assert_eq!(x.robot_pc_time_ns, y.robot_pc_time_ns);
                assert_eq!(
                    x.force_world_n.map(f64::to_bits),
                    y.force_world_n.map(f64::to_bits)
                );
                assert_eq!(
                    x.torque_world_nm.map(f64::to_bits),
                    y.torque_world_nm.map(f64::to_bits)
                );
            }
            // Another seed: a different plan, so different meshes and timings.
            let differs = (0..20).any(|i| {
                let t = a.protocol_start_ltc_ns() + i * 50_000_000;
                bits(&a.state_at(t).object_mesh_world) != bits(&c.state_at(t).object_mesh_world)
            });
            assert!(
                differs,
                "{protocol:?}: seeds 42 and 43 give the same meshes"
            );
            assert_ne!(
                a.frame_timing(CameraId::Kinect0, StreamKind::Color, 3)
                    .unwrap(),
                c.frame_timing(CameraId::Kinect0, StreamKind::Color, 3)
                    .unwrap()
            );
        }
        // Sampling order does not matter: a sample queried alone equals the same sample in a sweep.
        let w = poke_world("sponge", 9, 2);
        let all = w.robot_samples();
        let k = all.len() as u64 / 2;
        assert_eq!(w.robot_sample(k).unwrap(), all[k as usize]);
    }

    #[test]
    fn robot_wrench_has_lever_arm_torque_noise_and_bias() {
        let w = poke_world("foam_dice", 4, 0);
        let samples = w.robot_samples();
        // Out of contact the force is noise plus a small bias, not zero.
        let idle: Vec<_> = samples.iter().filter(|s| !s.in_contact).collect();
        let mean = idle
            .iter()
            .map(|s| s.force_world_n)
            .sum::<nalgebra::Vector3<f64>>()
            / idle.len() as f64;
        let sd = (idle
            .iter()
            .map(|s| (s.force_world_n - mean).norm_squared())
            .sum::<f64>()
            / idle.len() as f64
            / 3.0)
            .sqrt();
        assert!(sd > 0.04 && sd < 0.15, "idle force sd {sd}");
        assert!(idle.iter().all(|s| s.contact_point_world.is_none()));
        // In contact, the torque about the flange is the lever arm of the stick crossed with the
        // force, up to noise.
        for s in samples.iter().filter(|s| s.in_contact) {
            let lever = s.tip_world().coords - s.ee_pose.translation.vector;
            let tau = lever.cross(&s.force_world_n);
            assert!(
                (tau - s.torque_world_nm).norm() < 0.05,
                "torque {:?} vs lever × force {:?}",
                s.torque_world_nm,
                tau
            );
            assert!(s.contact_point_world.is_some());
        }
        // Timestamps: robot PC clock = LTC + offset + drift, plus jitter.
        let clk = w.clocks().robot_clock;
        for s in &samples {
            let jitter = s.robot_pc_time_ns - clk.clock_time_ns(s.ltc_time_ns);
            assert!(jitter.abs() < 400_000, "jitter {jitter} ns");
        }
        let dt = (samples[600].ltc_time_ns - samples[0].ltc_time_ns) as f64;
        assert!((dt - 5e9 / (1.0 + clk.drift_ppm * 1e-6)).abs() < 2.0);
    }

    #[test]
    fn camera_frames_depict_the_state_at_mid_exposure() {
        let w = poke_world("pillow", 2, 0);
        for cam in CameraId::ALL {
            let n = w.frame_count(cam);
            let expected = (w.session_end_ltc_ns() - w.session_start_ltc_ns()) as f64 * 30e-9;
            assert!(
                (n as f64 - expected).abs() <= 1.0,
                "{cam}: {n} frames, expected about {expected:.1}"
            );
            let (f, st) = w.state_for_frame(cam, StreamKind::Color, n / 2).unwrap();
            assert_eq!(st, w.state_at(f.mid_exposure_ltc_ns));
            assert!(
                f.exposure_start_ltc_ns < f.mid_exposure_ltc_ns
                    && f.mid_exposure_ltc_ns < f.exposure_end_ltc_ns
            );
        }
        // Kinect device timestamps use the Kinect PC clock (seconds off, hundreds of ppm).
        let f = w
            .frame_timing(CameraId::Kinect1, StreamKind::Depth, 100)
            .unwrap();
        let k = w.clocks().kinect_clock;
        assert!((f.device_timestamp_ns - k.clock_time_ns(f.mid_exposure_ltc_ns)).abs() < 150_000);
        assert!(
            (f.device_timestamp_ns - f.mid_exposure_ltc_ns - k.offset_ns).abs() > 1_000_000,
            "drift visible after 3 s"
        );
        let e = w
            .frame_timing(CameraId::Mvs0, StreamKind::Color, 10_000)
            .unwrap_err();
        assert!(e.to_string().contains("mvs_0 frame 10000"), "{e}");
    }

    #[test]
    fn ground_truth_sidecar_round_trips_and_stays_out_of_recordings() {
        let w = drop_world("plush_moon", 1, 1);
        let gt = w.ground_truth(&TruthOptions::default().include_meshes(true));
        let meshes = gt.meshes.as_ref().unwrap();
        assert_eq!(meshes.len() as u64, w.frame_count(CameraId::Mvs0));
        assert_eq!(
            gt.frames.len() as u64,
            CameraId::ALL
                .iter()
                .map(|&c| w.frame_count(c) * if c.has_depth() { 2 } else { 1 })
                .sum::<u64>()
        );
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("session.truth.json");
        gt.write_json_sidecar(&path).unwrap();
        let back = GroundTruth::read_json(&path).unwrap();
        assert!(back == gt, "sidecar does not round-trip exactly");
        assert!(
            gt.write_json_sidecar(&path)
                .unwrap_err()
                .to_string()
                .contains("exists")
        );
        assert!(
            gt.write_json_sidecar(&dir.path().join("session.json"))
                .unwrap_err()
                .to_string()
                .contains(".truth.json")
        );
        std::fs::write(dir.path().join("session.mcap"), b"").unwrap();
        let e = gt
            .write_json_sidecar(&dir.path().join("other.truth.json"))
            .unwrap_err();
        assert!(e.to_string().contains("recording"), "{e}");
    }

    #[test]
    fn bad_configuration_is_reported_not_panicked() {
        let e = World::new(WorldConfig::new("brick")).unwrap_err();
        assert!(e.to_string().contains("unknown object \"brick\""), "{e}");
        let e = World::new(
            WorldConfig::new("sponge")
                .protocol(Protocol::Drop)
                .sequence_index(3),
        )
        .unwrap_err();
        assert!(e.to_string().contains("sequence_index = 3"), "{e}");
        let e = World::new(
            WorldConfig::new("sponge")
                .protocol(Protocol::Drop)
                .drop_height_m(9.0),
        )
        .unwrap_err();
        assert!(e.to_string().contains("drop_height_m = 9"), "{e}");
        let drop = drop_world("sponge", 0, 0);
        let e = drop.robot_sample(0).unwrap_err();
        assert_eq!(
            e.to_string(),
            "robot sample 0 is outside the session (0 samples)"
        );
        let poke = poke_world("sponge", 0, 0);
        let n = poke.robot_sample_count();
        assert!(
            poke.robot_sample(n)
                .unwrap_err()
                .to_string()
                .contains(&format!("({n} samples)"))
        );
        let e = World::new(WorldConfig::new("sponge").force_noise_n(-1.0)).unwrap_err();
        assert!(e.to_string().contains("force_noise_n"), "{e}");
        assert!(objects::object("sponge").is_ok());
    }
}
