//! Entry points of the fuzz targets over the sync crate's inputs (`fuzz/`), also replayed over
//! their corpora by the test suite: WAV files, LTC audio, the sync-screen reader on arbitrary
//! JPEG bytes, and `flexrec align`'s input (the recording and its calibration).

use crate::align::{self, CameraModel, CameraReader, FitOptions, ScreenCorners};
use crate::clock::{LtcClock, LtcTimebase, MapperOptions, OnlineClockMapper};
use crate::ltc::{self, AudioBuffer, DecoderOptions, LtcFrame, LtcReader, ReaderOptions};
use crate::timecode::{FrameRate, Timecode};
use std::path::Path;
use std::sync::{Mutex, OnceLock};

/// `flexrec ltc decode FILE.wav`: the WAV file read (every channel in turn, up to 4), each
/// decoded as LTC at the file's sample rate.
pub fn wav(data: &[u8]) {
    for channel in 0..4 {
        let Ok(audio) = ltc::wav::read_wav_from(data, Path::new("fuzz.wav"), channel) else {
            return;
        };
        let Ok(mut decoder) = ltc::LtcDecoder::new(DecoderOptions::new(audio.sample_rate)) else {
            return;
        };
        let mut frames = Vec::new();
        decoder.push_f32(&audio.samples, &mut frames);
        let _ = decoder.check_usable();
    }
}

/// Rates the LTC target picks from by its first byte.
const SAMPLE_RATES: [u32; 4] = [8_000, 44_100, 48_000, 192_000];

/// LTC audio as a device reads it: byte 0 picks the sample rate and the expected frame rate,
/// byte 1 the buffer size; the rest is 16-bit audio (or 32-bit float when byte 0 says so),
/// pushed buffer by buffer with host stamps into the reader and the online clock mapper. Also
/// the 80-bit frame parser on every 10 bytes and the timecode parser on the text of the input.
pub fn ltc(data: &[u8]) {
    let [mode, size, rest @ ..] = data else {
        return;
    };
    let sample_rate = SAMPLE_RATES[usize::from(mode & 3)];
    let rate = match (mode >> 2) & 7 {
        0 => None,
        k => FrameRate::ALL.get(usize::from(k - 1)).copied(),
    };
    let float = mode & 0x20 != 0;
    let timebase = LtcTimebase::from_date_str("2026-01-01").expect("a valid date");
    let reader = LtcReader::new(ReaderOptions::new(sample_rate, timebase).rate(rate))
        .expect("valid reader options");
    let mapper = OnlineClockMapper::new(MapperOptions::new()).expect("valid mapper options");
    let mut clock = LtcClock::new(reader, mapper);
    let per_buffer = 16 + usize::from(*size) * 8;
    let mut host_ns: i64 = 1_767_261_600_000_000_000;
    if float {
        let samples: Vec<f32> = rest
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect();
        for buf in samples.chunks(per_buffer) {
            clock.push(host_ns, AudioBuffer::F32(buf));
            host_ns += buf.len() as i64 * 1_000_000_000 / i64::from(sample_rate);
        }
    } else {
        let samples: Vec<i16> = rest
            .chunks_exact(2)
            .map(|b| i16::from_le_bytes([b[0], b[1]]))
            .collect();
        for buf in samples.chunks(per_buffer) {
            clock.push(host_ns, AudioBuffer::I16(buf));
            host_ns += buf.len() as i64 * 1_000_000_000 / i64::from(sample_rate);
        }
    }
    use crate::clock::ClockMapping;
    let _ = clock.to_ltc_ns(host_ns);
    let _ = clock.status();
    let _ = clock.reader().decoder().check_usable();
    for bits in rest.chunks_exact(10) {
        let mut b = [0u8; 16];
        b[..10].copy_from_slice(bits);
        for r in FrameRate::ALL {
            if let Some(f) = LtcFrame::from_bits(u128::from_le_bytes(b), r) {
                let _ = f.timecode(r);
                let _ = f.parity_ok(r);
            }
        }
    }
    if let Ok(text) = std::str::from_utf8(rest) {
        for r in FrameRate::ALL {
            if let Ok(tc) = Timecode::parse(text, r) {
                let _ = tc.frame_count();
                let _ = tc.to_string();
            }
        }
        let _ = text.parse::<FrameRate>();
    }
}

/// The first Kinect of the default rig (1280x720), as `calibration.json` describes it, and
/// the sync screen it sees.
fn kinect_0() -> (CameraModel, ScreenCorners) {
    (
        CameraModel {
            width: 1280,
            height: 720,
            fx_fy_cx_cy: [606.0, 605.5, 638.2, 366.8],
            distortion: vec![0.072, -0.061, 0.0006, -0.0004, 0.012],
            translation_m: [0.62, -0.5, 0.45],
            rotation_xyzw: [
                -0.7596744607264801,
                -0.3146674646213752,
                0.21778658387394265,
                0.5257833244913779,
            ],
        },
        ScreenCorners {
            corners_world_m: [
                [-0.15, 0.46476009510168903, 0.3437086590060377],
                [0.15, 0.46476009510168903, 0.3437086590060377],
                [0.15, 0.435239904898311, 0.17629134099396232],
                [-0.15, 0.435239904898311, 0.17629134099396232],
            ],
        },
    )
}

/// The sync-screen reader of `flexrec align` on arbitrary JPEG bytes, as the first Kinect's
/// frame (the band cut of restart-marked JPEGs included), and the band cut on its own at rows
/// given by the first four bytes.
pub fn sync_screen(data: &[u8]) {
    static READER: OnceLock<Mutex<CameraReader>> = OnceLock::new();
    let reader = READER.get_or_init(|| {
        let (camera, screen) = kinect_0();
        Mutex::new(CameraReader::new("kinect_0", &camera, &screen).expect("the screen is visible"))
    });
    let mut reader = reader.lock().unwrap_or_else(|e| e.into_inner());
    let _ = reader.read_jpeg(data);
    if let [a, b, c, d, ..] = data {
        let first = usize::from(u16::from_le_bytes([*a, *b]));
        let last = usize::from(u16::from_le_bytes([*c, *d]));
        let _ = align::jpeg_rows::band(data, first, last);
    }
}

/// `flexrec align`'s reading of its input: the recording analysed (calibration attachment,
/// every camera frame's screen reading, the fit); and the bytes as a `calibration.json`, each
/// camera's reader built from it.
pub fn align_input(data: &[u8]) {
    {
        let file = flexrec_schemas::fuzz::ScratchFile::new(data, "mcap");
        let _ = align::analyze(file.path(), &FitOptions::default());
    }
    if let Ok((cameras, screen)) = align::parse_calibration(data) {
        for (name, camera) in &cameras {
            let _ = CameraReader::new(name, camera, &screen);
        }
    }
}
