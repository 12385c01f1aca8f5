//! Times the on-board JPEG encoder on a rendered Kinect and capture-system frame and prints a
//! hash of the bytes (to compare encoder builds).

fn main() {
    let world = flexrec_sim::World::new(flexrec_sim::WorldConfig::new("sponge".to_string())).unwrap();
    let mut r = flexrec_sim::render::LabRenderer::for_world(&world, Default::default()).unwrap();
    for id in [flexrec_sim::CameraId::Kinect0, flexrec_sim::CameraId::Mvs0] {
        let c = r.capture(&world, id, 60).unwrap();
        let color = c.frame.color.unwrap();
        let (w, h) = (color.intrinsics.width, color.intrinsics.height);
        let rgb = color.rgb8.to_vec();
        std::fs::write(format!("/tmp/{id}.rgb"), &rgb).unwrap();
        let mut out = Vec::new();
        let n = 30;
        let t = std::time::Instant::now();
        let c0 = flexrec_base::cpu::thread_cpu_ns().unwrap();
        for _ in 0..n {
            out.clear();
            flexrec_sim::camera::encode_onboard_jpeg(&rgb, w, h, &mut out).unwrap();
        }
        let ms = t.elapsed().as_secs_f64() * 1e3 / n as f64;
        let cpu_ms = (flexrec_base::cpu::thread_cpu_ns().unwrap() - c0) as f64 * 1e-6 / n as f64;
        println!("cpu {cpu_ms:.2} ms/frame");
        println!(
            "{id}: {ms:.2} ms/frame, {} bytes, fnv {:016x}",
            out.len(),
            flexrec_sim::noise::fnv1a(&out)
        );
    }
}
