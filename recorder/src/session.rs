//! `flexrec session`, the main job: start every device process of the lab on this host, record
//! their streams into one MCAP file, and stop cleanly when they finish, fail or are interrupted.

use crate::device::plan_streams;
use crate::plan::SessionPlan;
use crate::streams::DeviceKind;
use crate::writer::{ChunkPolicy, RecordOptions, RecordReport, RecordStats, record};
use crate::{RecorderError, Result, convert};
use flexrec_schemas::mcap_io::{Attachment, SESSION_METADATA};
use flexrec_schemas::tf2_msgs::TFMessage;
use nalgebra::Isometry3;
use sha2::Digest;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Child, Command};
use std::sync::atomic::AtomicBool;
use std::time::{Duration, SystemTime, UNIX_EPOCH};

/// Options of a capture session.
#[derive(Debug, Clone)]
pub struct SessionOptions {
    plan: SessionPlan,
    out: PathBuf,
    truth: Option<PathBuf>,
    realtime: bool,
    device_exe: PathBuf,
    writer: ChunkPolicy,
    devices: Vec<DeviceKind>,
}

impl SessionOptions {
    /// A session of `plan` written to `out`, whose devices run as `device_exe device <kind> ...`.
    pub fn new(plan: SessionPlan, out: impl Into<PathBuf>, device_exe: impl Into<PathBuf>) -> Self {
        Self {
            plan,
            out: out.into(),
            truth: None,
            realtime: true,
            device_exe: device_exe.into(),
            writer: ChunkPolicy::default(),
            devices: DeviceKind::ALL.to_vec(),
        }
    }
    /// Also write the ground truth as JSON to this file (never into the recording). Default: none.
    pub fn truth(mut self, path: Option<PathBuf>) -> Self {
        self.truth = path;
        self
    }
    /// Pace devices to wall-clock time. Default: true.
    pub fn realtime(mut self, realtime: bool) -> Self {
        self.realtime = realtime;
        self
    }
    /// Chunk size and compression per stream class. Default: [`ChunkPolicy::default`].
    pub fn chunk_policy(mut self, policy: ChunkPolicy) -> Self {
        self.writer = policy;
        self
    }
    /// The devices to start (their streams alone are recorded). Default: all four.
    pub fn devices(mut self, devices: Vec<DeviceKind>) -> Self {
        self.devices = devices;
        self
    }
    /// The plan.
    pub fn plan(&self) -> &SessionPlan {
        &self.plan
    }
}

/// How a session ended.
#[derive(Debug)]
pub struct SessionReport {
    /// The writer's report.
    pub record: RecordReport,
    /// Devices that exited with an error, with their exit status.
    pub failed_devices: Vec<(DeviceKind, String)>,
    /// The output file.
    pub out: PathBuf,
}

/// The command-line arguments that make `flexrec device` rebuild `plan`.
pub fn plan_args(plan: &SessionPlan) -> Vec<String> {
    let mut args = vec![
        "--object".into(),
        plan.object.clone(),
        "--protocol".into(),
        plan.protocol.as_str().into(),
        "--sequences".into(),
        plan.sequences.to_string(),
        "--seed".into(),
        plan.seed.to_string(),
        "--ltc-start-ns".into(),
        plan.ltc_start_ns.to_string(),
        // `--name=value`, so negative values are not taken for options.
        format!(
            "--kinect-clock-offset={}",
            plan.kinect_offset_ns as f64 * 1e-9
        ),
        format!("--kinect-clock-drift-ppm={}", plan.kinect_drift_ppm),
    ];
    if let Some(d) = plan.max_duration_ns {
        args.push("--duration".into());
        args.push(format!("{}", d as f64 * 1e-9));
    }
    if !plan.cameras.is_empty() {
        args.push("--camera-settings".into());
        args.push(serde_json::to_string(&plan.cameras).unwrap_or_default());
    }
    args
}

/// Static transforms of the rig: fixed cameras in `world`, eye-in-hand cameras in `ee`.
pub fn static_transforms(plan: &SessionPlan, stamp_ns: i64) -> Result<TFMessage> {
    let worlds = plan.worlds()?;
    let cameras = crate::device::plan_rig(plan, &worlds)?;
    let mut transforms = Vec::new();
    let identity = Isometry3::identity();
    for cam in &cameras {
        let parent = if cam.mount.is_moving() { "ee" } else { "world" };
        let id = cam.id.as_str();
        transforms.push(convert::transform(
            stamp_ns,
            parent,
            &format!("{id}_color_optical"),
            &cam.world_from_color(&identity),
        ));
        if let Some(depth) = cam.world_from_depth(&identity) {
            transforms.push(convert::transform(
                stamp_ns,
                parent,
                &format!("{id}_depth_optical"),
                &depth,
            ));
        }
    }
    Ok(TFMessage { transforms })
}

fn calibration_json(plan: &SessionPlan) -> Result<Vec<u8>> {
    let worlds = plan.worlds()?;
    let cameras = crate::device::plan_rig(plan, &worlds)?;
    let identity = Isometry3::identity();
    let mut out = serde_json::Map::new();
    for cam in &cameras {
        let pose = |iso: Isometry3<f64>| {
            let p = convert::pose(&iso);
            serde_json::json!({"translation": [p.position.x, p.position.y, p.position.z],
                               "rotation_xyzw": [p.orientation.x, p.orientation.y, p.orientation.z, p.orientation.w]})
        };
        let color = cam.color_camera_info();
        let mut entry = serde_json::json!({
            "parent_frame": if cam.mount.is_moving() { "ee" } else { "world" },
            "color": {"width": color.width, "height": color.height, "k": color.k, "d": color.d,
                      "distortion_model": color.distortion_model, "pose": pose(cam.world_from_color(&identity))},
            "frame_rate_hz": cam.frame_rate_hz,
        });
        if let (Some(info), Some(iso)) = (cam.depth_camera_info(), cam.world_from_depth(&identity))
        {
            entry["depth"] = serde_json::json!({"width": info.width, "height": info.height, "k": info.k, "d": info.d,
                                                "distortion_model": info.distortion_model, "pose": pose(iso)});
        }
        out.insert(cam.id.as_str().to_string(), entry);
    }
    let screen = worlds[0].layout().screen;
    let corners: Vec<[f64; 3]> = screen
        .corners_world()
        .iter()
        .map(|c| [c.x, c.y, c.z])
        .collect();
    let value = serde_json::json!({"cameras": out, "sync_screen": {"corners_world": corners}});
    Ok(serde_json::to_vec_pretty(&value).unwrap_or_default())
}

fn template_obj(plan: &SessionPlan) -> Result<Vec<u8>> {
    use std::fmt::Write;
    let worlds = plan.worlds()?;
    let mesh = worlds[0].template();
    let mut obj = format!("# flexrec template mesh of {}\n", plan.object);
    for v in &mesh.vertices {
        let _ = writeln!(obj, "v {} {} {}", v.x, v.y, v.z);
    }
    for t in &mesh.triangles {
        let _ = writeln!(obj, "f {} {} {}", t[0] + 1, t[1] + 1, t[2] + 1);
    }
    Ok(obj.into_bytes())
}

fn unix_now_ns() -> i64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_nanos() as i64)
        .unwrap_or(0)
}

/// The session metadata record `flexrec.session`.
pub fn session_metadata(plan: &SessionPlan) -> BTreeMap<String, String> {
    let plan_json = serde_json::json!({"object": plan.object, "protocol": plan.protocol.as_str(), "sequences": plan.sequences, "seed": plan.seed});
    let hash = sha2::Sha256::digest(plan_json.to_string().as_bytes());
    let mut m = BTreeMap::new();
    m.insert("object".into(), plan.object.clone());
    m.insert("protocol".into(), plan.protocol.as_str().into());
    m.insert("sequence".into(), format!("0..{}", plan.sequences));
    m.insert("sequences".into(), plan.sequences.to_string());
    m.insert("seed".into(), plan.seed.to_string());
    m.insert(
        "config_hash".into(),
        format!("{:x}", hash)[..16].to_string(),
    );
    m.insert(
        "software_version".into(),
        format!("flexrec {}", env!("CARGO_PKG_VERSION")),
    );
    m.insert("ltc_fps".into(), "30".into());
    m.insert("simulated".into(), "true".into());
    m
}

fn spawn_device(
    exe: &Path,
    kind: DeviceKind,
    plan: &SessionPlan,
    domain: &str,
    wall_start: i64,
    realtime: bool,
) -> Result<Child> {
    let mut cmd = Command::new(exe);
    // Device processes report problems only, so their lines do not break the session's progress
    // display; `FLEXREC_LOG` (inherited) overrides this.
    if std::env::var_os("FLEXREC_LOG").is_none() {
        cmd.args(["--log", "warn"]);
    }
    cmd.arg("device")
        .arg(kind.as_str())
        .arg("--domain")
        .arg(domain)
        .arg("--wall-start-unix-ns")
        .arg(wall_start.to_string());
    cmd.args(plan_args(plan));
    if !realtime {
        cmd.arg("--fast");
    }
    cmd.spawn().map_err(|e| RecorderError::Device {
        device: kind.to_string(),
        reason: format!("could not start {}: {e}", exe.display()),
    })
}

/// Runs the session: spawns the devices, records until they finish, writes the file.
pub fn run_session(
    opts: &SessionOptions,
    stop: &AtomicBool,
    progress: impl FnMut(&RecordStats) + Send,
) -> Result<SessionReport> {
    let plan = &opts.plan;
    let streams: Vec<_> = plan_streams(plan)?
        .into_iter()
        .filter(|s| opts.devices.contains(&s.device))
        .collect();
    if let Some(path) = &opts.truth {
        let truths: Vec<_> = plan
            .worlds()?
            .iter()
            .map(|w| w.ground_truth(&flexrec_sim::truth::TruthOptions::default()))
            .collect();
        let json = serde_json::to_vec(&truths).map_err(|e| RecorderError::Io {
            path: path.clone(),
            source: e.into(),
        })?;
        std::fs::write(path, json).map_err(|source| RecorderError::Io {
            path: path.clone(),
            source,
        })?;
    }
    let devices_finished = std::sync::Arc::new(AtomicBool::new(false));
    let device_failures: crate::writer::DeviceFailures = Default::default();
    let domain = format!(
        "flexrec_{}_{}",
        std::process::id(),
        unix_now_ns() % 1_000_000
    );
    let created = unix_now_ns() as u64;
    let record_opts = RecordOptions::new(&opts.out, &domain, streams)
        .chunk_policy(opts.writer)
        .metadata(SESSION_METADATA, session_metadata(plan))
        .attachment(Attachment {
            name: "calibration.json".into(),
            media_type: "application/json".into(),
            log_time_ns: plan.ltc_start_ns as u64,
            create_time_ns: created,
            data: calibration_json(plan)?,
        })
        .attachment(Attachment {
            name: format!("template_{}.obj", plan.object),
            media_type: "model/obj".into(),
            log_time_ns: plan.ltc_start_ns as u64,
            create_time_ns: created,
            data: template_obj(plan)?,
        })
        .tf_static(
            plan.ltc_start_ns,
            static_transforms(plan, plan.ltc_start_ns)?,
        )
        .sources_finished(devices_finished.clone())
        .device_failures(device_failures.clone());

    // Devices start streaming two seconds from now, once every process has built its world.
    let wall_start = unix_now_ns() + 2_000_000_000;
    let record_thread = std::thread::Builder::new().name("writer".into());
    std::thread::scope(|scope| -> Result<SessionReport> {
        let writer = record_thread
            .spawn_scoped(scope, move || record(record_opts, stop, progress))
            .map_err(|e| RecorderError::Device {
                device: "writer".into(),
                reason: e.to_string(),
            })?;
        // Give the writer a moment to create its subscriptions before the devices look for it.
        std::thread::sleep(Duration::from_millis(200));
        let mut children = Vec::new();
        for kind in opts.devices.iter().copied() {
            children.push((
                kind,
                spawn_device(
                    &opts.device_exe,
                    kind,
                    plan,
                    &domain,
                    wall_start,
                    opts.realtime,
                )?,
            ));
        }
        let mut failed = Vec::new();
        // Wait for the devices; if the session is stopped, stop them too.
        for (kind, child) in &mut children {
            loop {
                match child.try_wait() {
                    Ok(Some(_)) => break,
                    Ok(None) if stop.load(std::sync::atomic::Ordering::Relaxed) => {
                        tracing::info!("stopping device {kind}");
                        let _ = child.kill();
                        break;
                    }
                    Ok(None) => std::thread::sleep(Duration::from_millis(50)),
                    Err(e) => {
                        failed.push((*kind, e.to_string()));
                        break;
                    }
                }
            }
        }
        for (kind, mut child) in children {
            if stop.load(std::sync::atomic::Ordering::Relaxed) {
                let _ = child.wait();
                continue;
            }
            match child.wait() {
                Ok(status) if status.success() => {}
                Ok(status) => {
                    tracing::error!("device {kind} exited with {status}");
                    if let Ok(mut f) = device_failures.lock() {
                        f.push((kind.to_string(), status.to_string()));
                    }
                    failed.push((kind, status.to_string()));
                }
                Err(e) => failed.push((kind, e.to_string())),
            }
        }
        devices_finished.store(true, std::sync::atomic::Ordering::Relaxed);
        let record = writer.join().map_err(|_| RecorderError::Device {
            device: "writer".into(),
            reason: "writer thread panicked".into(),
        });
        // Every process of the session is gone: nothing of its bus domain is needed any more.
        match flexrec_bus::BusDomain::new(&domain).map(|d| flexrec_bus::remove_domain_files(&d)) {
            Ok(Ok(c)) if c.alive_nodes > 0 => {
                tracing::warn!(
                    domain,
                    alive = c.alive_nodes,
                    "bus domain still in use, left in place"
                )
            }
            Ok(Ok(_)) => {}
            Ok(Err(e)) | Err(e) => tracing::warn!(domain, "cleaning up the bus domain: {e}"),
        }
        let record = record??;
        Ok(SessionReport {
            record,
            failed_devices: failed,
            out: opts.out.clone(),
        })
    })
}
