//! `flexrec screen` under Xvfb, read back by `flexrec align --read-image`: screenshots of the
//! window at known host instants show the LTC of those instants, to within one refresh period
//! and the grab's own duration.

use flexrec_integration::{Harness, Lines, wait_until};
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};
use x11rb::connection::Connection as _;

/// LTC start of the test recording, s since midnight (10:00:00:00).
const LTC_START_S: i64 = 36_000;
/// The recording's first transition, samples into the file (`flexrec ltc encode`'s default).
const LTC_OFFSET_SAMPLES: f64 = 10.0;
const SAMPLE_RATE: f64 = 48_000.0;
const REFRESH_HZ: f64 = 60.0;
const WINDOW: (u16, u16) = (1280, 720);

fn unix_now_ns() -> i64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_nanos() as i64)
        .unwrap_or(0)
}

/// A process killed when the test ends, whatever happens.
struct Killed(Child);

impl Drop for Killed {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// An Xvfb display of the window's size for the test's lifetime, on a display number of its
/// own.
fn start_xvfb() -> Option<(Killed, String)> {
    if Command::new("Xvfb").arg("-help").output().is_err() {
        return None;
    }
    let mut n = 300 + std::process::id() % 300;
    while Path::new(&format!("/tmp/.X11-unix/X{n}")).exists()
        || Path::new(&format!("/tmp/.X{n}-lock")).exists()
    {
        n += 1;
    }
    let name = format!(":{n}");
    let child = Command::new("Xvfb")
        .args([
            name.as_str(),
            "-screen",
            "0",
            &format!("{}x{}x24", WINDOW.0, WINDOW.1),
            "-nolisten",
            "tcp",
        ])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .expect("start Xvfb");
    let xvfb = Killed(child);
    let socket = format!("/tmp/.X11-unix/X{n}");
    wait_until(
        Duration::from_secs(60),
        &format!("Xvfb to open {socket}"),
        || Path::new(&socket).exists(),
    );
    Some((xvfb, name))
}

/// The root window's pixels (the screen's window covers it: no window manager) as an RGB PNG.
fn grab_png(conn: &x11rb::rust_connection::RustConnection, root: u32, out: &Path) {
    use x11rb::protocol::xproto::{ConnectionExt as _, ImageFormat};
    let (w, h) = WINDOW;
    let reply = conn
        .get_image(ImageFormat::Z_PIXMAP, root, 0, 0, w, h, !0)
        .expect("GetImage request")
        .reply()
        .expect("GetImage reply");
    let rgb: Vec<u8> = reply
        .data
        .chunks_exact(4)
        .flat_map(|p| [p[2], p[1], p[0]])
        .collect();
    assert_eq!(
        rgb.len(),
        usize::from(w) * usize::from(h) * 3,
        "32-bit pixels"
    );
    let file = std::fs::File::create(out).expect("create screenshot");
    let mut enc = png::Encoder::new(std::io::BufWriter::new(file), w.into(), h.into());
    enc.set_color(png::ColorType::Rgb);
    enc.set_depth(png::BitDepth::Eight);
    let mut writer = enc.write_header().expect("png header");
    writer.write_image_data(&rgb).expect("png data");
}

/// Starts `flexrec screen` in a window filling the display, with `source_args`; returns the
/// process and the corners of its screen region it printed.
fn start_screen(h: &Harness, display: &str, source_args: &[&str]) -> (Killed, String) {
    let mut cmd = h.flexrec();
    cmd.env("DISPLAY", display)
        .args([
            "screen",
            "--windowed",
            &format!("{}x{}", WINDOW.0, WINDOW.1),
            "--refresh-hz",
            &REFRESH_HZ.to_string(),
            "--duration-s",
            "12",
            "--params-out",
            "params.json",
        ])
        .args(source_args)
        .stdout(Stdio::piped())
        .stderr(std::fs::File::create(h.path("screen.log")).expect("log file"));
    h.note(format!("started {cmd:?}"));
    let mut screen = Killed(cmd.spawn().expect("start flexrec screen"));
    // Its start lines: the parameters and the screen region in the window.
    let stdout = Lines::read(
        "flexrec screen's standard output",
        screen.0.stdout.take().expect("stdout"),
    );
    let region = stdout.wait_for_line(Duration::from_secs(60), "the screen region", |l| {
        l.contains("screenshot): ")
    });
    let corners = region
        .rsplit_once("screenshot): ")
        .map(|(_, c)| c.trim().to_string());
    let printed = stdout.so_far();
    h.note(format!("flexrec screen printed: {printed:?}"));
    assert!(
        printed[0].starts_with("screen parameters: {\"marker_rate_hz\":60,\"marker_cells\":8,"),
        "{}",
        h.report()
    );
    let params: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(h.path("params.json")).expect("params"))
            .expect("params JSON");
    assert_eq!(params["marker_rate_hz"], 60);
    assert_eq!(params["refresh_hz"], 60.0);
    (screen, corners.unwrap_or_default())
}

/// How long after its window a value shown late (refreshes missed on a loaded machine) may
/// still be on the screen when a grab starts, ns.
const LATE_MAX_NS: i64 = 250_000_000;

/// Grabs `count` screenshots at uneven steps, reads each with `flexrec align --read-image`
/// and checks the value against `ltc_at` (host ns to LTC ns since midnight) of the grab.
fn check_screenshots(
    h: &Harness,
    display: &str,
    corners: &str,
    count: u64,
    ltc_at: impl Fn(i64) -> i64,
) {
    let (conn, screen_num) = x11rb::connect(Some(display)).expect("connect to Xvfb");
    let root = conn.setup().roots[screen_num].root;
    let period_ns = (1e9 / REFRESH_HZ) as i64;
    let (mut worst_past_ms, mut worst_grab_ms) = (f64::MIN, 0.0f64);
    let mut missed = 0u64;
    for k in 0..count {
        // Not a wait for anything: the grabs fall at uneven steps, so they sample the screen at
        // every phase of its refresh rather than at one.
        std::thread::sleep(Duration::from_millis(137 + 53 * (k % 5)));
        let png = h.path(&format!("shot{k}.png"));
        let before = unix_now_ns();
        grab_png(&conn, root, &png);
        let after = unix_now_ns();
        let out = h.run(h.flexrec().args([
            "align",
            "--read-image",
            png.to_str().expect("utf-8 path"),
            "--corners",
            corners,
            "--marker-rate-hz",
            "60",
            "--json",
        ]));
        let r: serde_json::Value = serde_json::from_slice(&out.stdout).expect("reading JSON");
        let window = [
            r["ltc_window_ns"][0].as_i64().expect("window start"),
            r["ltc_window_ns"][1].as_i64().expect("window end"),
        ];
        let (lo, hi) = (ltc_at(before), ltc_at(after));
        h.note(format!(
            "shot {k}: grab LTC {lo}..{hi} ns ({} us grab), read {} window {window:?} (from {:+.3} ms to {:+.3} ms of the grab), marker {}",
            (after - before) / 1000,
            r["timecode"],
            (window[0] - lo) as f64 / 1e6,
            (window[1] - hi) as f64 / 1e6,
            r["marker"]
        ));
        assert!(
            r["marker"].is_object(),
            "{}\nshot {k}: no marker",
            h.report()
        );
        assert!(
            r["confidence"].as_f64().unwrap_or(0.0) > 0.5,
            "{}\nshot {k}: confidence",
            h.report()
        );
        // The grab shows the value of the last refresh before it: that value's window, carried
        // on for one refresh period, must overlap the grab, and a value from after the grab is
        // never right. A screen process (or the X server) starved of the CPU on a loaded machine
        // misses refreshes and shows a value longer: allowed for a third of the shots, up to
        // LATE_MAX (a screen that stopped following its time source shows one value for ever).
        assert!(
            window[0] <= hi && lo < window[1] + LATE_MAX_NS,
            "{}\nshot {k}: the screen showed {window:?}, the grab was at LTC {lo}..{hi}",
            h.report()
        );
        if lo >= window[1] + period_ns {
            missed += 1;
            assert!(
                3 * missed <= count,
                "{}\nshot {k}: {missed} of {count} grabs found the screen a refresh late",
                h.report()
            );
        }
        worst_past_ms = worst_past_ms.max((lo - window[1]) as f64 / 1e6);
        worst_grab_ms = worst_grab_ms.max((after - before) as f64 / 1e6);
    }
    println!(
        "screen: {count} screenshots read back; the grab started at most {worst_past_ms:.3} ms \
         after the shown value's window ended (refresh period {:.3} ms; {missed} a refresh \
         late); longest grab {worst_grab_ms:.1} ms",
        period_ns as f64 / 1e6
    );
}

/// Waits until the screen shows a value `flexrec align --read-image` reads (before its time
/// source has locked it shows none), grabbing a screenshot every few tens of milliseconds.
fn wait_for_a_readable_screen(h: &Harness, display: &str, corners: &str) {
    let (conn, screen_num) = x11rb::connect(Some(display)).expect("connect to Xvfb");
    let root = conn.setup().roots[screen_num].root;
    let png = h.path("waiting.png");
    let mut grabs = 0;
    let started = Instant::now();
    wait_until(
        Duration::from_secs(60),
        "the screen to show a readable value (its time source locked)",
        || {
            grabs += 1;
            grab_png(&conn, root, &png);
            let out = Command::new(flexrec_integration::flexrec_bin())
                .args(["align", "--read-image"])
                .arg(&png)
                .args(["--corners", corners, "--marker-rate-hz", "60", "--json"])
                .output()
                .expect("run flexrec align");
            out.status.success()
                && serde_json::from_slice::<serde_json::Value>(&out.stdout)
                    .is_ok_and(|r| r["marker"].is_object())
        },
    );
    h.note(format!(
        "the screen showed a readable value after {grabs} grabs, {:.2} s",
        started.elapsed().as_secs_f64()
    ));
}

/// Waits for the screen to end by itself (`--duration-s`) and checks that it says so.
fn screen_ends(h: &Harness, mut screen: Killed) {
    let status = screen
        .0
        .wait()
        .expect("flexrec screen ends after --duration-s");
    let log = std::fs::read_to_string(h.path("screen.log")).unwrap_or_default();
    h.note(format!("screen log:\n{log}"));
    assert!(status.success(), "{}", h.report());
    let closed = log.lines().find_map(|l| {
        l.split_once("closed after ")
            .map(|(_, rest)| rest.to_string())
    });
    assert!(closed.is_some(), "{}", h.report());
    println!("screen: closed after {}", closed.unwrap_or_default());
}

/// One screen at a time: two at once on a small machine would late each other's refreshes.
fn one_screen() -> std::sync::MutexGuard<'static, ()> {
    static ONE: std::sync::Mutex<()> = std::sync::Mutex::new(());
    ONE.lock().unwrap_or_else(|e| e.into_inner())
}

/// Writes `ltc.wav`: 14 s of LTC from 10:00:00:00 (`flexrec ltc encode`).
fn encode_ltc_wav(h: &Harness) {
    h.run(h.flexrec().args([
        "ltc",
        "encode",
        "--start",
        "10:00:00:00",
        "--duration",
        "14",
        "-o",
        "ltc.wav",
    ]));
}

/// Waits until a recording whose first sample is heard at host instant `start_ns` has played
/// `played_ns`.
fn recording_played(start_ns: i64, played_ns: i64) {
    wait_until(
        Duration::from_secs(60),
        &format!("{played_ns} ns of the recording to play"),
        || unix_now_ns() >= start_ns + played_ns,
    );
}

/// The LTC time, ns, that `ltc.wav` plays at `host_ns` when its first sample is heard at
/// `start_ns` (its first frame begins a few samples in).
fn ltc_of_wav_at(start_ns: i64, host_ns: i64) -> i64 {
    LTC_START_S * 1_000_000_000 + (host_ns - start_ns)
        - (LTC_OFFSET_SAMPLES / SAMPLE_RATE * 1e9).round() as i64
}

#[test]
fn screenshots_of_the_screen_read_back_the_ltc_of_their_instant() {
    let _one = one_screen();
    let h = Harness::new("screen_screenshots");
    let Some((_xvfb, display)) = start_xvfb() else {
        flexrec_integration::skip_unless_ci("screen_screenshots", "Xvfb is not installed");
        return;
    };
    encode_ltc_wav(&h);
    // The recording's first sample plays 1.5 s from now, on the host clock.
    let wav_start_ns = unix_now_ns() + 1_500_000_000;
    let ltc_at = |host_ns: i64| ltc_of_wav_at(wav_start_ns, host_ns);
    let (screen, corners) = start_screen(
        &h,
        &display,
        &[
            "--ltc-wav",
            "ltc.wav",
            "--ltc-wav-start-ns",
            &wav_start_ns.to_string(),
        ],
    );
    // Grabs once the screen shows the LTC (its clock fit needs 8 frames) and the fit spans 1.2 s
    // of the recording.
    wait_for_a_readable_screen(&h, &display, &corners);
    recording_played(wav_start_ns, 1_200_000_000);
    check_screenshots(&h, &display, &corners, 12, ltc_at);
    screen_ends(&h, screen);
}

#[test]
fn the_screen_follows_live_audio_from_its_capture_command() {
    let _one = one_screen();
    let h = Harness::new("screen_live_input");
    let Some((_xvfb, display)) = start_xvfb() else {
        flexrec_integration::skip_unless_ci("screen_live_input", "Xvfb is not installed");
        return;
    };
    encode_ltc_wav(&h);
    // The live path as a sound card drives it: a capture subprocess that writes the libltc
    // recording's samples as raw S16_LE at the real-time pace of its first sample being heard
    // 1.5 s from now, read by the screen through `--ltc-input-command` (in stereo, the LTC on
    // the second channel).
    let start_ns = unix_now_ns() + 1_500_000_000;
    let ltc_at = |host_ns: i64| ltc_of_wav_at(start_ns, host_ns);
    let python = flexrec_integration::venv_tool("python");
    let script = flexrec_integration::repo_file("tests/python/live_capture.py");
    let command = format!(
        "{} {} {} {start_ns} {{rate}} {{channels}} 1",
        python.display(),
        script.display(),
        h.path("ltc.wav").display(),
    );
    let (screen, corners) = start_screen(
        &h,
        &display,
        &[
            "--ltc-input",
            "live-wav",
            "--ltc-channel",
            "1",
            "--ltc-input-channels",
            "2",
            "--ltc-input-command",
            &command,
        ],
    );
    wait_for_a_readable_screen(&h, &display, &corners);
    recording_played(start_ns, 1_200_000_000);
    check_screenshots(&h, &display, &corners, 12, ltc_at);
    screen_ends(&h, screen);
}

#[test]
fn the_screen_follows_the_ltc_readers_timecode_on_the_bus() {
    use flexrec_bus::{Publisher as _, Transport as _};
    use flexrec_schemas::topics::LTC_TIMECODE;
    let _one = one_screen();
    let h = Harness::new("screen_bus");
    let Some((_xvfb, display)) = start_xvfb() else {
        flexrec_integration::skip_unless_ci("screen_bus", "Xvfb is not installed");
        return;
    };
    let domain_name = format!("screen_test_{}", std::process::id());
    let domain = flexrec_bus::BusDomain::new(&domain_name).expect("domain");
    let class = LTC_TIMECODE.class();
    let spec = flexrec_bus::TopicSpec::new(
        LTC_TIMECODE.name(),
        flexrec_bus::QosClass::new(class.droppable(), class.bus_queue_depth()),
    )
    .expect("topic");
    // An LTC reader on this host: frames at 30 fps, LTC running 3 h 25 min ahead of the host's
    // time of day, stamped with the host clock at each frame's first edge.
    const LTC_AHEAD_NS: i64 = (3 * 3600 + 25 * 60) * 1_000_000_000 + 123_456_789;
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let frames_sent = std::sync::Arc::new(std::sync::atomic::AtomicU64::new(0));
    let reader = {
        let (stop, domain, frames_sent) = (stop.clone(), domain.clone(), frames_sent.clone());
        std::thread::spawn(move || {
            let transport = flexrec_bus::IoxTransport::new(&domain, "ltc_reader").expect("node");
            let mut publisher = transport.publisher(&spec).expect("publisher");
            let frame_ns = 1_000_000_000 / 30;
            let mut next = unix_now_ns();
            while !stop.load(std::sync::atomic::Ordering::Relaxed) {
                let ltc_ns = (next + LTC_AHEAD_NS) / frame_ns * frame_ns;
                let host_ns = ltc_ns - LTC_AHEAD_NS;
                let tod_s = ltc_ns.rem_euclid(86_400_000_000_000) / 1_000_000_000;
                let msg = flexrec_schemas::flexrec_msgs::Timecode {
                    header: flexrec_schemas::std_msgs::Header::new(host_ns, "ltc"),
                    hours: (tod_s / 3600) as u8,
                    minutes: (tod_s / 60 % 60) as u8,
                    seconds: (tod_s % 60) as u8,
                    frames: (ltc_ns.rem_euclid(1_000_000_000) / frame_ns) as u8,
                    rate: 30.0,
                    host_time_ns: host_ns,
                    sample_rate: 48_000,
                    ..Default::default()
                };
                let len = flexrec_schemas::cdr::encoded_len(&msg).expect("length");
                publisher
                    .publish_with(
                        len,
                        flexrec_bus::SampleTimes::device(host_ns).with_log_time(ltc_ns),
                        |buf| {
                            let _ =
                                flexrec_schemas::cdr::encode_into(&msg, std::io::Cursor::new(buf));
                        },
                    )
                    .expect("publish");
                frames_sent.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                // The frame becomes known a frame after its first edge.
                next = host_ns + 2 * frame_ns;
                // Paced as a reader is, at the frame rate in real time (the pace is what the
                // screen follows, not a wait for anything).
                let wait = next - unix_now_ns();
                if wait > 0 {
                    std::thread::sleep(Duration::from_nanos(wait as u64));
                }
            }
        })
    };
    // Whatever happens: the reader stops (and has let go of the domain) before the domain's
    // files go.
    struct StopReader {
        stop: std::sync::Arc<std::sync::atomic::AtomicBool>,
        reader: Option<std::thread::JoinHandle<()>>,
        domain: flexrec_bus::BusDomain,
    }
    impl StopReader {
        fn join(&mut self) -> std::thread::Result<()> {
            self.stop.store(true, std::sync::atomic::Ordering::Relaxed);
            self.reader.take().map_or(Ok(()), |r| r.join())
        }
    }
    impl Drop for StopReader {
        fn drop(&mut self) {
            let _ = self.join();
            let _ = flexrec_bus::iox::remove_domain_files(&self.domain);
        }
    }
    let mut reader = StopReader {
        stop,
        reader: Some(reader),
        domain: domain.clone(),
    };
    // The reader is on the bus before the screen looks for it.
    wait_until(
        Duration::from_secs(60),
        "the LTC reader's first frame",
        || frames_sent.load(std::sync::atomic::Ordering::Relaxed) > 0,
    );
    let (screen, corners) = start_screen(&h, &display, &["--bus", &domain_name]);
    wait_for_a_readable_screen(&h, &display, &corners);
    check_screenshots(&h, &display, &corners, 8, |host_ns| {
        (host_ns + LTC_AHEAD_NS).rem_euclid(86_400_000_000_000)
    });
    screen_ends(&h, screen);
    reader.join().expect("reader thread");
}

#[test]
fn an_audio_input_that_is_not_there_is_named_in_the_error() {
    let h = Harness::new("screen_no_input");
    let err = h.run_failing(h.flexrec().args([
        "screen",
        "--windowed",
        "640x360",
        "--ltc-input",
        "no-such-sound-card",
        "--duration-s",
        "1",
    ]));
    // In CI `arecord` is there (.ci/setup) and refuses the card; elsewhere it may be missing.
    assert!(
        err.contains("audio input no-such-sound-card")
            && (err.contains("no such input") || err.contains("alsa-utils")),
        "{err}"
    );
    // A capture command that is not there, and one that writes nothing, are named.
    let err = h.run_failing(h.flexrec().args([
        "screen",
        "--windowed",
        "640x360",
        "--ltc-input",
        "card",
        "--ltc-input-command",
        "no-such-capture-tool -D {device}",
        "--duration-s",
        "1",
    ]));
    assert!(
        err.contains("audio input card") && err.contains("no-such-capture-tool -D card"),
        "{err}"
    );
    let err = h.run_failing(h.flexrec().args([
        "screen",
        "--windowed",
        "640x360",
        "--ltc-input",
        "card",
        "--ltc-channel",
        "2",
        "--ltc-input-channels",
        "2",
    ]));
    assert!(err.contains("channel 2 requested"), "{err}");
    let err = h.run_failing(h.flexrec().args(["screen", "--ltc-wav", "missing.wav"]));
    assert!(err.contains("missing.wav"), "{err}");
}

#[test]
fn read_image_names_the_file_it_cannot_read() {
    let h = Harness::new("read_image_errors");
    let err = h.run_failing(h.flexrec().args(["align", "--read-image", "missing.png"]));
    assert!(
        err.contains("missing.png") && err.contains("cannot read"),
        "{err}"
    );
    std::fs::write(h.path("notes.png"), "not a picture").expect("write");
    let err = h.run_failing(h.flexrec().args(["align", "--read-image", "notes.png"]));
    assert!(
        err.contains("notes.png") && err.contains("not a PNG or JPEG"),
        "{err}"
    );
    // A grey picture: an image, but no screen in it.
    let file = std::fs::File::create(h.path("grey.png")).expect("create");
    let mut enc = png::Encoder::new(file, 64, 48);
    enc.set_color(png::ColorType::Grayscale);
    enc.set_depth(png::BitDepth::Eight);
    let mut w = enc.write_header().expect("header");
    w.write_image_data(&[128u8; 64 * 48]).expect("data");
    drop(w);
    let err = h.run_failing(h.flexrec().args(["align", "--read-image", "grey.png"]));
    assert!(
        err.contains("grey.png") && err.contains("no sync screen found"),
        "{err}"
    );
    let err = h.run_failing(h.flexrec().args([
        "align",
        "--read-image",
        "grey.png",
        "--corners",
        "0,0,100,0,100,50,0,50",
    ]));
    assert!(
        err.contains("grey.png") && err.contains("outside the image"),
        "{err}"
    );
}
