//! `flexrec screen` under Xvfb, read back by `flexrec align --read-image`: screenshots of the
//! window at known host instants show the LTC of those instants, to within one refresh period
//! and the grab's own duration.

use flexrec_integration::Harness;
use std::io::BufRead as _;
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
    let deadline = Instant::now() + Duration::from_secs(10);
    while !Path::new(&socket).exists() {
        assert!(Instant::now() < deadline, "Xvfb did not open {socket}");
        std::thread::sleep(Duration::from_millis(50));
    }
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

#[test]
fn screenshots_of_the_screen_read_back_the_ltc_of_their_instant() {
    let h = Harness::new("screen_screenshots");
    let Some((_xvfb, display)) = start_xvfb() else {
        println!("skipped: Xvfb is not installed (.ci/setup installs it)");
        return;
    };
    h.run(h.flexrec().args([
        "ltc",
        "encode",
        "--start",
        "10:00:00:00",
        "--duration",
        "12",
        "-o",
        "ltc.wav",
    ]));
    // The recording's first sample plays 1.5 s from now, on the host clock.
    let wav_start_ns = unix_now_ns() + 1_500_000_000;
    let ltc_at = |host_ns: i64| {
        LTC_START_S * 1_000_000_000 + (host_ns - wav_start_ns)
            - (LTC_OFFSET_SAMPLES / SAMPLE_RATE * 1e9).round() as i64
    };
    let mut cmd = h.flexrec();
    cmd.env("DISPLAY", &display)
        .args([
            "screen",
            "--windowed",
            &format!("{}x{}", WINDOW.0, WINDOW.1),
            "--ltc-wav",
            "ltc.wav",
            "--ltc-wav-start-ns",
            &wav_start_ns.to_string(),
            "--refresh-hz",
            &REFRESH_HZ.to_string(),
            "--duration-s",
            "12",
            "--params-out",
            "params.json",
        ])
        .stdout(Stdio::piped())
        .stderr(std::fs::File::create(h.path("screen.log")).expect("log file"));
    h.note(format!("started {cmd:?}"));
    let mut screen = Killed(cmd.spawn().expect("start flexrec screen"));
    // Its start lines: the parameters and the screen region in the window.
    let stdout = screen.0.stdout.take().expect("stdout");
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        for line in std::io::BufReader::new(stdout)
            .lines()
            .map_while(Result::ok)
        {
            let _ = tx.send(line);
        }
    });
    let mut corners = None;
    let mut printed = Vec::new();
    while corners.is_none() {
        let line = rx
            .recv_timeout(Duration::from_secs(20))
            .unwrap_or_else(|e| panic!("{}\nno screen region printed: {e}", h.report()));
        if let Some((_, c)) = line.rsplit_once("screenshot): ") {
            corners = Some(c.trim().to_string());
        }
        printed.push(line);
    }
    let corners = corners.unwrap_or_default();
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

    let (conn, screen_num) = x11rb::connect(Some(&display)).expect("connect to Xvfb");
    let root = conn.setup().roots[screen_num].root;
    // Grabs from 1.2 s into the recording (the clock fit needs 8 frames), at uneven steps.
    let first_ns = wav_start_ns + 1_200_000_000;
    while unix_now_ns() < first_ns {
        std::thread::sleep(Duration::from_millis(10));
    }
    let period_ns = (1e9 / REFRESH_HZ) as i64;
    let mut checked = 0;
    let (mut worst_past_ms, mut worst_grab_ms) = (f64::MIN, 0.0f64);
    for k in 0..12u64 {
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
            &corners,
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
        // on for one refresh period, must overlap the grab.
        assert!(
            window[0] <= hi && lo < window[1] + period_ns,
            "{}\nshot {k}: the screen showed {window:?}, the grab was at LTC {lo}..{hi}",
            h.report()
        );
        checked += 1;
        worst_past_ms = worst_past_ms.max((lo - window[1]) as f64 / 1e6);
        worst_grab_ms = worst_grab_ms.max((after - before) as f64 / 1e6);
    }
    println!(
        "screen: 12 screenshots read back; the grab started at most {worst_past_ms:.3} ms after \
         the shown value's window ended (refresh period {:.3} ms); longest grab {worst_grab_ms:.1} ms",
        period_ns as f64 / 1e6
    );
    assert_eq!(checked, 12);
    // Every refresh on time, by the screen's own count.
    let status = screen
        .0
        .wait()
        .expect("flexrec screen ends after --duration-s");
    let log = std::fs::read_to_string(h.path("screen.log")).unwrap_or_default();
    h.note(format!("screen log:\n{log}"));
    assert!(status.success(), "{}", h.report());
    assert!(log.contains("closed after"), "{}", h.report());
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
