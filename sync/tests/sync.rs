//! Integration tests of flexrec-sync: timecode arithmetic, LTC encode/decode under adverse
//! conditions, the reader, the clock mapper, WAV handling and interoperability with libltc.

use std::fmt::Write as _;
use std::path::PathBuf;
use std::sync::OnceLock;

use flexrec_sync::ltc::libltc::{LibltcFrame, LibltcHarness};
use flexrec_sync::ltc::wav::{read_wav, write_wav_f32, write_wav_i16};
use flexrec_sync::ltc::*;
use flexrec_sync::*;
use proptest::prelude::*;

// ---------------------------------------------------------------------------------------------
// Test harness: every step records what it ran and saw; a failed check prints the whole log.

#[derive(Default)]
struct Log {
    lines: String,
}

impl Log {
    fn note(&mut self, line: impl AsRef<str>) {
        let _ = writeln!(self.lines, "  {}", line.as_ref());
    }
    #[track_caller]
    fn check(&self, ok: bool, what: impl AsRef<str>) {
        if !ok {
            panic!(
                "check failed: {}\n--- log ---\n{}",
                what.as_ref(),
                self.lines
            );
        }
    }
    #[track_caller]
    fn ok<T, E: std::fmt::Display>(&self, r: Result<T, E>, what: &str) -> T {
        match r {
            Ok(v) => v,
            Err(e) => panic!("{what} failed: {e}\n--- log ---\n{}", self.lines),
        }
    }
}

fn tmp_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("flexrec-sync-tests")
}

fn harness() -> &'static LibltcHarness {
    static H: OnceLock<Result<LibltcHarness, String>> = OnceLock::new();
    match H
        .get_or_init(|| LibltcHarness::build(&tmp_dir().join("libltc")).map_err(|e| e.to_string()))
    {
        Ok(h) => h,
        Err(e) => panic!("building the libltc harness failed (is libltc-dev installed?): {e}"),
    }
}

struct Errors {
    values: Vec<f64>,
}

impl Errors {
    fn rms(&self) -> f64 {
        (self.values.iter().map(|e| e * e).sum::<f64>() / self.values.len().max(1) as f64).sqrt()
    }
    fn max(&self) -> f64 {
        self.values.iter().fold(0.0f64, |a, e| a.max(e.abs()))
    }
}

/// Match decoded frames to the encoder's truth by timecode; check content; return start errors.
fn compare(log: &Log, decoded: &[DecodedFrame], truth: &[EncodedFrame], start: Timecode) -> Errors {
    let mut values = Vec::new();
    for d in decoded {
        let tc = d
            .timecode
            .unwrap_or_else(|| panic!("frame without valid timecode: {d:?}"));
        let k = (tc.frame_count() - start.frame_count()).rem_euclid(start.rate.frames_per_day());
        let t = truth
            .get(k as usize)
            .unwrap_or_else(|| panic!("decoded {tc} is not in the encoded range\n{}", log.lines));
        log.check(
            t.frame == d.frame,
            format!("frame {tc}: decoded {:?} != encoded {:?}", d.frame, t.frame),
        );
        log.check(d.parity_ok, format!("frame {tc}: parity"));
        values.push(d.start_sample - t.start_sample);
    }
    Errors { values }
}

fn decode_chunked(
    log: &Log,
    opts: DecoderOptions,
    audio: &[f32],
    chunk: usize,
) -> (Vec<DecodedFrame>, LtcDecoder) {
    let mut dec = log.ok(LtcDecoder::new(opts), "decoder");
    let mut out = Vec::new();
    for c in audio.chunks(chunk.max(1)) {
        dec.push_f32(c, &mut out);
    }
    (out, dec)
}

// ---------------------------------------------------------------------------------------------
// Encoder/decoder round trips.

#[test]
fn round_trip_every_rate_and_sample_rate() {
    for sample_rate in [44_100u32, 48_000, 96_000] {
        for rate in FrameRate::ALL {
            let mut log = Log::default();
            let start = Timecode::parse("10:00:00:00", rate).unwrap();
            let opts = EncoderOptions::new(sample_rate, rate)
                .start(start)
                .user_bits(0x1234_5678)
                .binary_group_flags(0b011)
                .color_frame(true)
                .start_offset_samples(7.31);
            let (audio, truth) = log.ok(encode_duration(opts, 3.0), "encode");
            log.note(format!(
                "{sample_rate} Hz {rate}: {} samples, {} frames",
                audio.len(),
                truth.len()
            ));
            // Float path in odd-sized chunks.
            let (dec, _) = decode_chunked(&log, DecoderOptions::new(sample_rate), &audio, 997);
            let e = compare(&log, &dec, &truth, start);
            log.note(format!(
                "f32: {} frames, rms {:.2e}, max {:.2e}",
                dec.len(),
                e.rms(),
                e.max()
            ));
            log.check(
                dec.len() + 1 >= truth.len(),
                "at most the first frame may be missed",
            );
            log.check(
                dec.iter().all(|d| d.rate == rate && !d.reverse),
                "rate inferred, forward",
            );
            log.check(e.max() < 0.05, "start error below 0.05 samples");
            // 16-bit path.
            let pcm = f32_to_i16(&audio);
            let mut d16 = LtcDecoder::new(DecoderOptions::new(sample_rate)).unwrap();
            let mut out = Vec::new();
            for c in pcm.chunks(480) {
                d16.push_i16(c, &mut out);
            }
            let e16 = compare(&log, &out, &truth, start);
            log.check(
                out.len() == dec.len() && e16.max() < 0.05,
                format!("i16 path: max {}", e16.max()),
            );
        }
    }
}

#[test]
fn noise_at_20_db_stays_within_three_samples() {
    for rate in FrameRate::ALL {
        let mut log = Log::default();
        let start = Timecode::parse("01:02:03:04", rate).unwrap();
        let analog = AnalogModel::new().snr_db(Some(20.0)).seed(3);
        let opts = EncoderOptions::new(48_000, rate)
            .start(start)
            .analog(Some(analog))
            .start_offset_samples(10.4);
        let (audio, truth) = encode_duration(opts, 5.0).unwrap();
        let (dec, _) = decode_chunked(&log, DecoderOptions::new(48_000), &audio, 512);
        let e = compare(&log, &dec, &truth, start);
        log.note(format!(
            "{rate}: {} of {} frames, rms {:.3}, max {:.3}",
            dec.len(),
            truth.len(),
            e.rms(),
            e.max()
        ));
        log.check(dec.len() == truth.len(), "no frame lost at 20 dB");
        log.check(
            e.rms() < 0.2 && e.max() < 1.0,
            "sub-sample accuracy at 20 dB",
        );
    }
}

#[test]
fn inverted_polarity_offset_and_low_gain() {
    let mut log = Log::default();
    let rate = FrameRate::Fps25;
    let start = Timecode::parse("12:00:00:00", rate).unwrap();
    let analog = AnalogModel::new()
        .gain(0.05)
        .dc_offset(0.3)
        .rise_time_us(50.0)
        .snr_db(Some(30.0));
    let opts = EncoderOptions::new(48_000, rate)
        .start(start)
        .invert(true)
        .analog(Some(analog));
    let (audio, truth) = encode_duration(opts, 2.0).unwrap();
    let (dec, _) = decode_chunked(&log, DecoderOptions::new(48_000), &audio, 4096);
    let e = compare(&log, &dec, &truth, start);
    log.note(format!("{} frames, max {:.3}", dec.len(), e.max()));
    log.check(
        dec.len() + 1 >= truth.len() && e.max() < 0.5,
        "inverted, offset, quiet signal decodes",
    );
}

#[test]
fn level_step_and_dropout_recover() {
    let mut log = Log::default();
    let rate = FrameRate::Fps30;
    let sr = 48_000;
    let start = Timecode::parse("00:10:00:00", rate).unwrap();
    let opts = EncoderOptions::new(sr, rate)
        .start(start)
        .analog(Some(AnalogModel::new()));
    let (mut audio, truth) = encode_duration(opts, 4.0).unwrap();
    // -26 dB level step at 1 s, 100 ms dropout at 2.5 s.
    for s in &mut audio[sr as usize..] {
        *s *= 0.05;
    }
    let drop = (2.5 * sr as f64) as usize..(2.6 * sr as f64) as usize;
    audio[drop.clone()].fill(0.0);
    let (dec, _) = decode_chunked(&log, DecoderOptions::new(sr), &audio, 256);
    let e = compare(&log, &dec, &truth, start);
    log.note(format!(
        "{} of {} frames, max {:.3}",
        dec.len(),
        truth.len(),
        e.max()
    ));
    let after_step = dec
        .iter()
        .filter(|d| d.start_sample > 1.2 * sr as f64 && d.start_sample < 2.4 * sr as f64)
        .count();
    let after_drop = dec
        .iter()
        .filter(|d| d.start_sample > 2.7 * sr as f64)
        .count();
    log.check(
        after_step >= 34,
        format!("frames between step and dropout: {after_step}"),
    );
    log.check(
        after_drop >= 36,
        format!("frames after dropout: {after_drop}"),
    );
    log.check(e.max() < 0.1, "accuracy after recovery");
    // Nothing decoded inside the dropout.
    log.check(
        !dec.iter().any(|d| {
            d.start_sample > drop.start as f64 && d.start_sample < drop.end as f64 - 1600.0
        }),
        "no frame starts inside the dropout",
    );
}

#[test]
fn reverse_play_decodes_with_forward_frame_starts() {
    for rate in [FrameRate::Fps24, FrameRate::Fps2997Df] {
        let mut log = Log::default();
        let start = Timecode::parse("05:00:00:00", rate).unwrap();
        let opts = EncoderOptions::new(48_000, rate)
            .start(start)
            .user_bits(0xcafe_f00d)
            .start_offset_samples(11.6);
        let (mut audio, truth) = encode_duration(opts, 2.0).unwrap();
        audio.reverse();
        let n = audio.len() as f64;
        let (dec, _) = decode_chunked(&log, DecoderOptions::new(48_000), &audio, 1000);
        log.check(
            dec.len() + 2 >= truth.len(),
            format!("{} of {} frames", dec.len(), truth.len()),
        );
        log.check(dec.iter().all(|d| d.reverse), "all reverse");
        let mut reflected = dec.clone();
        for d in &mut reflected {
            d.start_sample = n - 1.0 - d.start_sample;
        }
        let e = compare(&log, &reflected, &truth, start);
        log.note(format!("{rate}: max {:.3}", e.max()));
        log.check(e.max() < 0.05, "reverse start positions");
        // Timecodes count down.
        log.check(
            dec.windows(2)
                .all(|w| w[1].timecode.unwrap() == w[0].timecode.unwrap().pred()),
            "reverse frames are consecutive and decreasing",
        );
    }
}

#[test]
fn speed_ten_percent_off_nominal() {
    for speed in [0.9, 1.1] {
        for rate in [FrameRate::Fps25, FrameRate::Fps30] {
            let mut log = Log::default();
            let start = Timecode::parse("00:00:10:00", rate).unwrap();
            let opts = EncoderOptions::new(48_000, rate)
                .start(start)
                .speed(speed)
                .analog(Some(AnalogModel::new().snr_db(Some(30.0))));
            let (audio, truth) = encode_duration(opts, 3.0).unwrap();
            // The rate is given: 25 fps at +10 % is 27.5 fps, ambiguous without frame numbers.
            let (dec, _) = decode_chunked(
                &log,
                DecoderOptions::new(48_000).rate(Some(rate)),
                &audio,
                333,
            );
            let e = compare(&log, &dec, &truth, start);
            let spf = rate.samples_per_frame(48_000.0) / speed;
            log.note(format!(
                "speed {speed} {rate}: {} frames, max {:.3}",
                dec.len(),
                e.max()
            ));
            log.check(dec.len() + 1 >= truth.len(), "all frames at off-speed");
            log.check(e.max() < 0.3, "accuracy at off-speed");
            log.check(
                dec.iter().all(|d| (d.samples_per_frame - spf).abs() < 0.5),
                "measured frame length",
            );
            // Without the hint the rate is right from the first wrap to the next second on.
            let (auto, _) = decode_chunked(&log, DecoderOptions::new(48_000), &audio, 333);
            let wrap = auto
                .iter()
                .position(|d| d.frame.frames == 0 && d.frame.seconds == 11)
                .expect("a wrap");
            log.check(
                auto[wrap..].iter().all(|d| d.rate == rate),
                "inferred rate after the wrap",
            );
        }
    }
}

#[test]
fn midnight_wrap_and_drop_frame_minutes_on_the_wire() {
    let mut log = Log::default();
    let rate = FrameRate::Fps2997Df;
    let start = Timecode::parse("23:59:58;00", rate).unwrap();
    let opts = EncoderOptions::new(48_000, rate).start(start);
    let (audio, truth) = encode_duration(opts, 4.0).unwrap();
    let (dec, _) = decode_chunked(&log, DecoderOptions::new(48_000), &audio, 2048);
    compare(&log, &dec, &truth, start);
    let labels: Vec<String> = dec
        .iter()
        .map(|d| d.timecode.unwrap().to_string())
        .collect();
    log.note(labels.join(" "));
    // 23:59:59;29 -> 00:00:00;00 (minute 0 is a tens minute: no drop).
    let i = labels
        .iter()
        .position(|l| l == "23:59:59;29")
        .expect("last frame of the day");
    log.check(labels[i + 1] == "00:00:00;00", "wrap at midnight");
    // Across 00:00:59;29 the next label is 00:01:00;02.
    let s2 = Timecode::parse("00:00:59;27", rate).unwrap();
    let (audio, truth) = encode_duration(EncoderOptions::new(48_000, rate).start(s2), 1.0).unwrap();
    let (dec, _) = decode_chunked(&log, DecoderOptions::new(48_000), &audio, 2048);
    compare(&log, &dec, &truth, s2);
    let labels: Vec<String> = dec
        .iter()
        .map(|d| d.timecode.unwrap().to_string())
        .collect();
    let i = labels
        .iter()
        .position(|l| l == "00:00:59;29")
        .expect("00:00:59;29");
    log.check(
        labels[i + 1] == "00:01:00;02",
        format!("dropped labels: {labels:?}"),
    );
}

// ---------------------------------------------------------------------------------------------
// Unusable input.

#[test]
fn silence_and_noise_give_clear_errors_and_no_frames() {
    let log = Log::default();
    let silence = vec![0.0f32; 48_000];
    let err = decode_all(DecoderOptions::new(48_000), &silence)
        .unwrap_err()
        .to_string();
    log.check(err.contains("silent"), format!("silence error: {err}"));
    let quiet = vec![1e-4f32; 48_000];
    log.check(
        decode_all(DecoderOptions::new(48_000), &quiet).is_err(),
        "DC only",
    );

    use rand::SeedableRng;
    use rand_distr::Distribution;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(9);
    let normal = rand_distr::Normal::new(0.0, 0.3).unwrap();
    let noise: Vec<f32> = (0..48_000 * 20)
        .map(|_| normal.sample(&mut rng) as f32)
        .collect();
    let mut dec = LtcDecoder::new(DecoderOptions::new(48_000)).unwrap();
    let mut out = Vec::new();
    dec.push_f32(&noise, &mut out);
    log.check(
        out.is_empty(),
        format!("noise produced {} frames", out.len()),
    );
    let err = dec.check_usable().unwrap_err().to_string();
    log.check(err.contains("no LTC found"), format!("noise error: {err}"));

    // Non-finite samples do not panic.
    let mut dec = LtcDecoder::new(DecoderOptions::new(48_000)).unwrap();
    dec.push_f32(
        &[f32::NAN, f32::INFINITY, -f32::INFINITY, 0.5, -0.5],
        &mut out,
    );
    dec.push_i16(&[i16::MIN, i16::MAX, 0], &mut out);
    log.check(out.is_empty(), "garbage gives no frames");

    let err = LtcDecoder::new(DecoderOptions::new(100))
        .unwrap_err()
        .to_string();
    log.check(
        err.contains("sample_rate: 100"),
        format!("bad rate error: {err}"),
    );
    let err = LtcEncoder::new(EncoderOptions::new(48_000, FrameRate::Fps30).speed(0.0))
        .unwrap_err()
        .to_string();
    log.check(err.contains("speed"), format!("bad speed error: {err}"));
}

#[test]
fn wav_files_round_trip_and_bad_files_error() {
    let mut log = Log::default();
    let dir = tmp_dir().join("wav");
    std::fs::create_dir_all(&dir).unwrap();
    let rate = FrameRate::Fps30;
    let start = Timecode::parse("10:00:00:00", rate).unwrap();
    let (audio, truth) =
        encode_duration(EncoderOptions::new(48_000, rate).start(start), 1.0).unwrap();

    let p16 = dir.join("ltc16.wav");
    log.ok(
        write_wav_i16(&p16, 48_000, &f32_to_i16(&audio)),
        "write i16",
    );
    let w = log.ok(read_wav(&p16, 0), "read i16");
    log.check(
        w.sample_rate == 48_000 && w.format == "int16" && w.samples.len() == audio.len(),
        "i16 header",
    );
    let dec = log.ok(
        decode_all(DecoderOptions::new(w.sample_rate), &w.samples),
        "decode i16 wav",
    );
    let e = compare(&log, &dec, &truth, start);
    log.check(e.max() < 0.05, "i16 WAV accuracy");

    let pf = dir.join("ltcf.wav");
    log.ok(write_wav_f32(&pf, 48_000, &audio), "write f32");
    let w = log.ok(read_wav(&pf, 0), "read f32");
    log.check(w.samples == audio, "f32 WAV is lossless");

    // 24-bit stereo, LTC on channel 1.
    let p24 = dir.join("ltc24.wav");
    {
        let spec = hound::WavSpec {
            channels: 2,
            sample_rate: 48_000,
            bits_per_sample: 24,
            sample_format: hound::SampleFormat::Int,
        };
        let mut wr = hound::WavWriter::create(&p24, spec).unwrap();
        for &s in &audio {
            wr.write_sample(0i32).unwrap();
            wr.write_sample((f64::from(s) * 8_388_607.0) as i32)
                .unwrap();
        }
        wr.finalize().unwrap();
    }
    let w = log.ok(read_wav(&p24, 1), "read 24-bit channel 1");
    let dec = log.ok(
        decode_all(DecoderOptions::new(w.sample_rate), &w.samples),
        "decode 24-bit",
    );
    log.check(dec.len() + 1 >= truth.len(), "24-bit decodes");
    let err = read_wav(&p24, 2).unwrap_err().to_string();
    log.check(
        err.contains("channel 2 requested") && err.contains("ltc24.wav"),
        format!("missing channel: {err}"),
    );
    log.check(
        decode_all(
            DecoderOptions::new(48_000),
            &read_wav(&p24, 0).unwrap().samples,
        )
        .is_err(),
        "silent channel errors",
    );

    // Malformed: garbage, truncated header, a format hound or we do not read.
    let bad = dir.join("garbage.wav");
    std::fs::write(&bad, b"this is not a wav file at all").unwrap();
    let err = read_wav(&bad, 0).unwrap_err().to_string();
    log.note(&err);
    log.check(err.contains("garbage.wav"), "garbage names the file");
    let bytes = std::fs::read(&p16).unwrap();
    let trunc = dir.join("truncated.wav");
    std::fs::write(&trunc, &bytes[..30]).unwrap();
    let err = read_wav(&trunc, 0).unwrap_err().to_string();
    log.note(&err);
    log.check(err.contains("truncated.wav"), "truncated names the file");
    // A 64-bit float WAV (format tag 3, 64 bits per sample).
    let f64wav = dir.join("float64.wav");
    let mut h = Vec::new();
    let data: Vec<u8> = (0..100)
        .flat_map(|i| (f64::from(i) / 100.0).to_le_bytes())
        .collect();
    h.extend_from_slice(b"RIFF");
    h.extend_from_slice(&(36 + data.len() as u32).to_le_bytes());
    h.extend_from_slice(b"WAVEfmt ");
    h.extend_from_slice(&16u32.to_le_bytes());
    h.extend_from_slice(&3u16.to_le_bytes());
    h.extend_from_slice(&1u16.to_le_bytes());
    h.extend_from_slice(&48_000u32.to_le_bytes());
    h.extend_from_slice(&(48_000u32 * 8).to_le_bytes());
    h.extend_from_slice(&8u16.to_le_bytes());
    h.extend_from_slice(&64u16.to_le_bytes());
    h.extend_from_slice(b"data");
    h.extend_from_slice(&(data.len() as u32).to_le_bytes());
    h.extend_from_slice(&data);
    std::fs::write(&f64wav, &h).unwrap();
    let err = read_wav(&f64wav, 0).unwrap_err().to_string();
    log.note(&err);
    log.check(err.contains("float64.wav"), "float64 names the file");
    let err = read_wav(&dir.join("missing.wav"), 0)
        .unwrap_err()
        .to_string();
    log.check(err.contains("missing.wav"), "missing file names the file");
}

// ---------------------------------------------------------------------------------------------
// Reader and clock mapping.

#[test]
fn reader_stamps_frames_with_host_time_and_converts_to_ros() {
    let mut log = Log::default();
    let sr = 48_000u32;
    let rate = FrameRate::Fps25;
    let start = Timecode::parse("14:30:00:00", rate).unwrap();
    let mut enc = EncoderOptions::new(sr, rate)
        .start(start)
        .user_bits(0xabcd_0123)
        .start_offset_samples(5.5);
    enc = enc.analog(Some(AnalogModel::new()));
    let mut encoder = LtcEncoder::new(enc).unwrap();
    let timebase = LtcTimebase::from_date_str("2026-12-13").unwrap();
    let mut reader =
        LtcReader::new(ReaderOptions::new(sr, timebase).frame_id("ultrasync")).unwrap();
    let host0: i64 = 777_000_000_000;
    let mut got = Vec::new();
    let mut buf = vec![0f32; 441];
    for i in 0..300 {
        encoder.fill(&mut buf);
        let first = i as f64 * buf.len() as f64;
        let host = host0 + (first / f64::from(sr) * 1e9) as i64;
        let pcm = f32_to_i16(&buf);
        got.extend(reader.push(host, AudioBuffer::I16(&pcm)));
    }
    log.note(format!("{} samples", got.len()));
    log.check(got.len() >= 60, "frames decoded through the reader");
    let midnight = 1_797_120_000i64 * 1_000_000_000; // 2026-12-13T00:00:00Z
    for s in &got {
        let tc = Timecode::new(s.hours, s.minutes, s.seconds, s.frames, rate).unwrap();
        let k = (tc.frame_count() - start.frame_count()) as u64;
        let truth = encoder.frame(k);
        let true_host = host0 as f64 + truth.start_sample / f64::from(sr) * 1e9;
        log.check(
            (s.host_time_ns as f64 - true_host).abs() < 1_000.0,
            format!("host time of {tc}: {} vs {true_host}", s.host_time_ns),
        );
        log.check(
            (s.sample_position - truth.start_sample).abs() < 0.05,
            "sample position",
        );
        log.check(
            s.ltc_time_ns == midnight + tc.to_ns_since_midnight(),
            "LTC time on the session date",
        );
        log.check(
            s.user_bits == 0xabcd_0123
                && s.rate == 25.0
                && s.sample_rate == sr
                && s.frame_id == "ultrasync",
            "fields",
        );
    }
    let msg = flexrec_schemas::flexrec_msgs::Timecode::from(&got[0]);
    log.check(
        msg.header.stamp.to_ns() == got[0].host_time_ns && msg.header.frame_id == "ultrasync",
        "ROS header",
    );
    log.check(
        msg.sample_position == got[0].sample_position && msg.frames == got[0].frames,
        "ROS fields",
    );
}

#[test]
fn timebase_follows_midnight() {
    let rate = FrameRate::Fps30;
    let mut tb = LtcTimebase::from_date_str("2026-12-13").unwrap();
    let a = tb.ltc_time_ns(&Timecode::parse("23:59:59:29", rate).unwrap());
    let b = tb.ltc_time_ns(&Timecode::parse("00:00:00:00", rate).unwrap());
    assert!(
        (b - a - 1_000_000_000 / 30).abs() <= 1,
        "one frame across midnight: {}",
        b - a
    );
    assert_eq!(b, tb.midnight_ns() + timecode::NS_PER_DAY);
    let c = tb.ltc_time_ns(&Timecode::parse("23:59:59:29", rate).unwrap());
    assert_eq!(c, a, "reverse play steps back a day");
    assert!(
        LtcTimebase::from_date_str("2026-13-01")
            .unwrap_err()
            .to_string()
            .contains("session_date")
    );
}

#[test]
fn mapper_fits_offset_and_drift_and_rejects_outliers() {
    use rand::{Rng, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
    let mut m = OnlineClockMapper::new(MapperOptions::new()).unwrap();
    assert!(m.to_ltc_ns(0).is_none());
    let offset = 1_765_600_000_000_000_000i64; // LTC is ~2026, host is boot time
    let drift = 40e-6;
    let truth = |host: i64| host + offset + (drift * host as f64) as i64;
    let mut rejected = 0;
    let mut max_err = 0i64;
    for i in 0..9000 {
        let host = 5_000_000_000 + i * 33_333_333;
        let mut jitter = (rng.random::<f64>() - 0.5) * 100_000.0;
        if i % 50 == 7 {
            jitter += 3_000_000.0; // late buffer timestamp
        }
        let obs = m.observe(host + jitter as i64, truth(host));
        if matches!(obs, Observation::Rejected { .. }) {
            rejected += 1;
        }
        if i > 300 {
            let q = host + 10_000_000;
            max_err = max_err.max((m.to_ltc_ns(q).unwrap() - truth(q)).abs());
            let back = m.to_host_ns(truth(q)).unwrap();
            assert!((back - q).abs() < 50_000, "inverse mapping {back} vs {q}");
        }
    }
    let s = m.status().unwrap();
    assert!(max_err < 20_000, "max mapping error {max_err} ns");
    assert!(rejected >= 170, "outliers rejected: {rejected}");
    assert!((s.drift_ppm - 40.0).abs() < 1.0, "drift {}", s.drift_ppm);
    assert!(
        s.residual_rms_ns < 40_000.0,
        "residual {}",
        s.residual_rms_ns
    );
    let snap = m.snapshot().unwrap();
    let q = 5_000_000_000 + 9000 * 33_333_333;
    assert!((snap.to_ltc_ns(q).unwrap() - m.to_ltc_ns(q).unwrap()).abs() < 1_000);

    // A jump of the LTC source by 1 h restarts the fit after `reset_after` rejections.
    let mut resets = 0;
    for i in 9000..9100 {
        let host = 5_000_000_000 + i * 33_333_333;
        if m.observe(host, truth(host) + 3_600_000_000_000) == Observation::Reset {
            resets += 1;
        }
    }
    let host = 5_000_000_000 + 9100 * 33_333_333;
    assert_eq!(resets, 1);
    assert!((m.to_ltc_ns(host).unwrap() - truth(host) - 3_600_000_000_000).abs() < 20_000);
    assert!(OnlineClockMapper::new(MapperOptions::new().min_points(1)).is_err());
}

#[test]
fn simulated_session_maps_host_to_ltc_within_50_us() {
    use flexrec_sync::sim::{SessionSimOptions, simulate_session};
    let mut calls = 0;
    let opts = SessionSimOptions::new().duration_s(60.0).seed(4);
    let r = simulate_session(&opts, &mut |_| calls += 1).unwrap();
    assert!(calls >= 50, "progress reported {calls} times");
    assert!(r.frames >= 1790, "frames {}", r.frames);
    assert!(
        r.mapping_max_ns < 50_000.0,
        "max mapping error {} ns",
        r.mapping_max_ns
    );
    assert!(
        r.mapping_rms_ns < 10_000.0,
        "rms mapping error {} ns",
        r.mapping_rms_ns
    );
    // Host runs 25 ppm fast against LTC: ltc - host falls by 25 us per second.
    assert!(
        (r.status.drift_ppm + 25.0).abs() < 2.0,
        "drift {}",
        r.status.drift_ppm
    );
    assert!(r.status.rejected > 0, "late stamps are rejected");
    // Without jitter the mapping is exact to the audio sample.
    let clean = SessionSimOptions::new()
        .duration_s(20.0)
        .jitter_us(0.0)
        .late_probability(0.0)
        .snr_db(None);
    let r = simulate_session(&clean, &mut |_| {}).unwrap();
    assert!(
        r.mapping_max_ns < 2_000.0,
        "jitter-free max error {} ns",
        r.mapping_max_ns
    );
    assert!(simulate_session(&SessionSimOptions::new().duration_s(1.0), &mut |_| {}).is_err());
}

// ---------------------------------------------------------------------------------------------
// Interoperability with libltc.

const LIBLTC_RATES: [u32; 3] = [44_100, 48_000, 96_000];

fn libltc_tc(log: &Log, f: &LibltcFrame, rate: FrameRate) -> Timecode {
    f.timecode(rate)
        .unwrap_or_else(|| panic!("libltc frame with invalid timecode {f:?}\n{}", log.lines))
}

#[test]
fn libltc_decodes_flexrec_audio() {
    let h = harness();
    for sample_rate in LIBLTC_RATES {
        for rate in FrameRate::ALL {
            let mut log = Log::default();
            let start = Timecode::parse("09:59:58:00", rate).unwrap();
            let opts = EncoderOptions::new(sample_rate, rate)
                .start(start)
                .user_bits(0x8765_4321)
                .binary_group_flags(0b101)
                .start_offset_samples(2.7)
                .analog(Some(AnalogModel::new()));
            let (audio, truth) = encode_duration(opts, 3.0).unwrap();
            let lib = log.ok(h.decode(sample_rate, rate, &audio, 1024), "libltc decode");
            log.note(format!(
                "{sample_rate} Hz {rate}: libltc decoded {} of {} frames",
                lib.frames.len(),
                truth.len()
            ));
            log.check(
                lib.frames.len() + 1 >= truth.len(),
                "libltc decodes every frame",
            );
            let mut errs = Vec::new();
            for (i, f) in lib.frames.iter().enumerate() {
                let tc = libltc_tc(&log, f, rate);
                let k = (tc.frame_count() - start.frame_count()).rem_euclid(rate.frames_per_day());
                let Some(t) = truth.get(k as usize) else {
                    panic!(
                        "libltc decoded {tc} ({f:?}), not in the encoded range\n{}",
                        log.lines
                    );
                };
                let bits = t.frame.to_bits(rate);
                let bit = |n: u32| ((bits >> n) & 1) as u8;
                log.check(
                    f.drop_frame == u8::from(t.frame.drop_frame)
                        && f.color_frame == u8::from(t.frame.color_frame)
                        && f.user_bits == t.frame.user_bits
                        && (f.bit27, f.bit43, f.bit58, f.bit59)
                            == (bit(27), bit(43), bit(58), bit(59))
                        && f.reverse == 0,
                    format!("libltc flags of {tc}: {f:?} vs {:?}", t.frame),
                );
                if i > 0 {
                    errs.push(f.start_sample() - t.start_sample);
                }
            }
            let e = Errors { values: errs };
            log.note(format!(
                "libltc start error (off_start - 0.5): rms {:.2} max {:.2}",
                e.rms(),
                e.max()
            ));
            // libltc's off_start is integer and carries a rate-dependent bias from its period
            // tracking (2 samples at 48 kHz/24 fps even on its own encoder's output, 2.2 at
            // 44.1 kHz/24 fps here): see `flexrec bench ltc`. Bound it at 2.5 samples after the
            // first frame, whose off_start is an initial guess.
            log.check(e.max() <= 2.5, "libltc frame starts within 2.5 samples");
        }
    }
}

#[test]
fn libltc_and_flexrec_agree_on_reverse_play() {
    let h = harness();
    let mut log = Log::default();
    let rate = FrameRate::Fps25;
    let start = Timecode::parse("07:00:00:00", rate).unwrap();
    let opts = EncoderOptions::new(48_000, rate)
        .start(start)
        .user_bits(0x1357_9bdf)
        .start_offset_samples(4.0)
        .analog(Some(AnalogModel::new()));
    let (mut audio, truth) = encode_duration(opts, 2.0).unwrap();
    audio.reverse();
    let lib = log.ok(h.decode(48_000, rate, &audio, 1024), "libltc decode");
    let (dec, _) = decode_chunked(&log, DecoderOptions::new(48_000), &audio, 1024);
    log.note(format!(
        "libltc {} flexrec {} of {}",
        lib.frames.len(),
        dec.len(),
        truth.len()
    ));
    log.check(
        lib.frames.len() + 2 >= truth.len() && dec.len() + 2 >= truth.len(),
        "both decode reverse audio",
    );
    log.check(
        lib.frames.iter().all(|f| f.reverse != 0),
        "libltc flags reverse",
    );
    log.check(dec.iter().all(|d| d.reverse), "flexrec flags reverse");
    let lib_tcs: Vec<Timecode> = lib
        .frames
        .iter()
        .map(|f| libltc_tc(&log, f, rate))
        .collect();
    for d in &dec {
        let tc = d.timecode.unwrap();
        log.check(
            lib_tcs.contains(&tc) || tc == start,
            format!("{tc} decoded by flexrec only"),
        );
        log.check(d.frame.user_bits == 0x1357_9bdf, "user bits in reverse");
    }
}

#[test]
fn flexrec_decodes_libltc_audio() {
    let h = harness();
    for sample_rate in LIBLTC_RATES {
        for rate in FrameRate::ALL {
            let mut log = Log::default();
            let start = Timecode::parse("23:59:57:00", rate).unwrap();
            let audio = log.ok(
                h.encode(sample_rate, start, 120, 0x0fed_cba9, None),
                "libltc encode",
            );
            let spf = rate.samples_per_frame(f64::from(sample_rate));
            let (dec, _) = decode_chunked(&log, DecoderOptions::new(sample_rate), &audio, 1024);
            // And libltc on its own audio, for the flags reference.
            let lib = log.ok(h.decode(sample_rate, rate, &audio, 1024), "libltc decode");
            log.note(format!(
                "{sample_rate} Hz {rate}: flexrec {} libltc {} of 120",
                dec.len(),
                lib.frames.len()
            ));
            // libltc's audio starts with frame 0's first transition at sample -0.5 and ends before
            // the transition closing frame 119: those two frames have an edge outside the audio.
            log.check(
                dec.len() >= 118,
                "flexrec decodes every complete frame of libltc's audio",
            );
            let mut errs = Vec::new();
            for d in &dec {
                let tc = d.timecode.unwrap();
                log.check(
                    d.rate == rate,
                    format!("inferred rate {} for {rate}", d.rate),
                );
                let k = (tc.frame_count() - start.frame_count()).rem_euclid(rate.frames_per_day());
                log.check(tc == start.add_frames(k), "timecode sequence");
                log.check(
                    d.frame.user_bits == 0x0fed_cba9 && d.frame.drop_frame == rate.is_drop_frame(),
                    "user bits and df flag",
                );
                let l = lib.frames.iter().find(|f| f.timecode(rate) == Some(tc));
                if let Some(l) = l {
                    let bits = d.bits;
                    let bit = |n: u32| ((bits >> n) & 1) as u8;
                    log.check(
                        (l.bit27, l.bit43, l.bit58, l.bit59, l.color_frame)
                            == (bit(27), bit(43), bit(58), bit(59), bit(11)),
                        "same flag bits as libltc reads",
                    );
                }
                errs.push(d.start_sample - (k as f64 * spf - 0.5));
            }
            let e = Errors { values: errs };
            log.note(format!(
                "flexrec start error vs libltc encoder truth: rms {:.3} max {:.3}",
                e.rms(),
                e.max()
            ));
            log.check(
                e.max() <= 1.0,
                "flexrec frame starts within 1 sample of the truth",
            );
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Property tests.

fn any_rate() -> impl Strategy<Value = FrameRate> {
    prop_oneof![
        Just(FrameRate::Fps24),
        Just(FrameRate::Fps25),
        Just(FrameRate::Fps2997Df),
        Just(FrameRate::Fps30)
    ]
}

proptest! {
    #[test]
    fn frame_count_round_trips(rate in any_rate(), n in -10_000_000i64..10_000_000) {
        let tc = Timecode::from_frame_count(n, rate);
        let again = Timecode::new(tc.hours, tc.minutes, tc.seconds, tc.frames, rate);
        prop_assert!(again.is_ok(), "{tc} must be a valid label");
        prop_assert_eq!(tc.frame_count(), n.rem_euclid(rate.frames_per_day()));
        prop_assert_eq!(Timecode::parse(&tc.to_string(), rate).unwrap(), tc);
    }

    #[test]
    fn succ_is_plus_one_frame(rate in any_rate(), n in 0i64..3_000_000) {
        let tc = Timecode::from_frame_count(n, rate);
        let next = tc.succ();
        prop_assert_eq!(next.frame_count(), (n + 1).rem_euclid(rate.frames_per_day()));
        prop_assert_eq!(next.pred(), tc);
        // Drop-frame never produces frames 0 or 1 at a non-tens minute start.
        if rate.is_drop_frame() && next.seconds == 0 && !next.minutes.is_multiple_of(10) {
            prop_assert!(next.frames >= 2);
        }
    }

    #[test]
    fn ns_round_trips(rate in any_rate(), n in 0i64..2_500_000, frac in 0.0f64..1.0) {
        let n = n.rem_euclid(rate.frames_per_day());
        let tc = Timecode::from_frame_count(n, rate);
        let ns = tc.to_ns_since_midnight();
        prop_assert_eq!(Timecode::from_ns_since_midnight(ns, rate), tc);
        // Any instant inside the frame maps back to it.
        let inside = ns + (frac * 0.999 * 1e9 / rate.fps()) as i64;
        prop_assert_eq!(Timecode::from_ns_since_midnight(inside, rate), tc);
        prop_assert!((ns as f64 - n as f64 * 1e9 / rate.fps()).abs() <= 1.0);
    }

    #[test]
    fn frame_bits_round_trip(rate in any_rate(), n in 0i64..2_500_000, ub in any::<u32>(), bgf in 0u8..8, cf in any::<bool>()) {
        let tc = Timecode::from_frame_count(n, rate);
        let mut f = LtcFrame::from_timecode(&tc);
        f.user_bits = ub;
        f.binary_group_flags = bgf;
        f.color_frame = cf;
        f.set_polarity_correction(rate);
        prop_assert!(f.parity_ok(rate));
        prop_assert_eq!(LtcFrame::from_bits(f.to_bits(rate), rate), Some(f));
    }
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(24))]
    #[test]
    fn codec_round_trips(rate in any_rate(), sr in prop_oneof![Just(32_000u32), Just(44_100), Just(48_000), Just(96_000)],
                         n in 0i64..2_500_000, ub in any::<u32>(), offset in 0.0f64..50.0, speed in 0.92f64..1.08,
                         chunk in 1usize..3000, invert in any::<bool>()) {
        let start = Timecode::from_frame_count(n, rate);
        let opts = EncoderOptions::new(sr, rate).start(start).user_bits(ub).start_offset_samples(offset)
            .speed(speed).invert(invert).analog(Some(AnalogModel::new().rise_time_us(30.0)));
        let (audio, truth) = encode_duration(opts.clone(), 0.5).unwrap();
        // `truth` holds the frames complete with two samples to spare; the decoder may also
        // finish the one whose closing transition is nearer the end than that, so decoded
        // frames are looked up among every frame the audio starts.
        let started = LtcEncoder::new(opts).unwrap().frames_before(audio.len() as f64);
        let mut log = Log::default();
        log.note(format!("{rate} {sr} start {start} speed {speed} offset {offset} chunk {chunk}"));
        let (dec, _) = decode_chunked(&log, DecoderOptions::new(sr).rate(Some(rate)), &audio, chunk);
        let e = compare(&log, &dec, &started, start);
        prop_assert!(dec.len() + 1 >= truth.len(), "{} of {}", dec.len(), truth.len());
        prop_assert!(e.max() < 0.1, "max error {}", e.max());
    }

    #[test]
    fn codec_round_trip_ending_two_samples_after_a_frame(chunk in 1usize..3000) {
        // The case that found the decoder finishing a frame 2.02 samples before the end, which
        // the complete frames leave out.
        let rate = FrameRate::Fps2997Df;
        let start = Timecode::from_frame_count(0, rate);
        let opts = EncoderOptions::new(44_100, rate).start(start).start_offset_samples(7.705_039_069_552_88)
            .speed(0.934_670_306_652_619_5).analog(Some(AnalogModel::new().rise_time_us(30.0)));
        let (audio, truth) = encode_duration(opts.clone(), 0.5).unwrap();
        let started = LtcEncoder::new(opts).unwrap().frames_before(audio.len() as f64);
        let log = Log::default();
        let (dec, _) = decode_chunked(&log, DecoderOptions::new(44_100).rate(Some(rate)), &audio, chunk);
        let e = compare(&log, &dec, &started, start);
        prop_assert!(dec.len() + 1 >= truth.len(), "{} of {}", dec.len(), truth.len());
        prop_assert!(e.max() < 0.1, "max error {}", e.max());
    }

    #[test]
    fn mapper_is_exact_without_noise(offset in -1_000_000_000_000i64..1_000_000_000_000, drift_ppm in -200.0f64..200.0) {
        let mut m = OnlineClockMapper::new(MapperOptions::new()).unwrap();
        for i in 0..200i64 {
            let host = 1_000_000_000 + i * 40_000_000;
            m.observe(host, host + offset + (drift_ppm * 1e-6 * host as f64) as i64);
        }
        let q = 1_000_000_000 + 210 * 40_000_000;
        let expect = q + offset + (drift_ppm * 1e-6 * q as f64) as i64;
        prop_assert!((m.to_ltc_ns(q).unwrap() - expect).abs() <= 2);
        prop_assert!((m.to_host_ns(expect).unwrap() - q).abs() <= 2);
    }
}

/// The fuzz corpora (`fuzz/corpus/`) of the sync crate's inputs run through the fuzz targets'
/// entry functions: every input the fuzzer kept (crashes included, once fixed) returns.
#[test]
fn fuzz_corpora_of_wav_ltc_screen_and_align_input_run_without_a_panic() {
    use flexrec_sync::fuzz;
    for (target, entry) in [
        ("wav", fuzz::wav as fn(&[u8])),
        ("ltc", fuzz::ltc),
        ("sync_screen", fuzz::sync_screen),
        ("align_input", fuzz::align_input),
    ] {
        assert!(flexrec_schemas::fuzz::replay_corpus(target, entry) > 0);
    }
}

/// `flexrec align`'s inputs: a calibration with a missing or impossible field is an error naming
/// the field (never a panic, whatever the numbers), and a Kinect frame that is not a JPEG is an
/// error naming its topic and log time.
#[test]
fn bad_calibrations_and_frames_are_errors_naming_the_field_or_the_frame() {
    use flexrec_schemas::mcap_io::{FileEvent, McapReader, McapWriter, WriterOptions, qos_of};
    use flexrec_sync::align::{CameraReader, FitOptions, analyze, parse_calibration};
    let seed = flexrec_schemas::fuzz::corpus_dir("align_input").join("full-2frames.mcap");
    let good: serde_json::Value = serde_json::from_slice(
        &std::fs::read(flexrec_schemas::fuzz::corpus_dir("align_input").join("calibration.json"))
            .unwrap(),
    )
    .unwrap();
    let (cams, screen) = parse_calibration(good.to_string().as_bytes()).expect("the seed parses");
    assert!(CameraReader::new("kinect_0", &cams["kinect_0"], &screen).is_ok());
    let with = |path: &str, value: serde_json::Value| {
        let mut v = good.clone();
        *v.pointer_mut(path).unwrap_or_else(|| panic!("{path}")) = value;
        v.to_string()
    };
    for (json, field) in [
        ("not json".to_string(), "(file)"),
        ("{}".to_string(), "sync_screen.corners_world"),
        (
            with("/sync_screen/corners_world", serde_json::json!([[0, 0, 0]])),
            "sync_screen.corners_world",
        ),
        (
            with("/cameras/kinect_0/color/k", serde_json::json!([1, 2])),
            "cameras.kinect_0.color.k",
        ),
        (
            with(
                "/cameras/kinect_0/color/pose/rotation_xyzw",
                serde_json::json!("x"),
            ),
            "cameras.kinect_0.color.pose.rotation_xyzw",
        ),
    ] {
        let err = parse_calibration(json.as_bytes())
            .expect_err(field)
            .to_string();
        assert!(err.contains(field), "`{field}` not in: {err}");
    }
    // Numbers that parse but describe no usable camera: refused, never a panic.
    for (path, value) in [
        ("/cameras/kinect_0/color/width", serde_json::json!(0)),
        (
            "/cameras/kinect_0/color/width",
            serde_json::json!(5_000_000_000u64),
        ),
        ("/cameras/kinect_0/color/height", serde_json::json!(1)),
        (
            "/cameras/kinect_0/color/k",
            serde_json::json!([0, 0, 0, 0, 0, 0, 0, 0, 1]),
        ),
        (
            "/cameras/kinect_0/color/pose/rotation_xyzw",
            serde_json::json!([0, 0, 0, 0]),
        ),
    ] {
        let refused = match parse_calibration(with(path, value.clone()).as_bytes()) {
            Err(e) => {
                assert!(e.to_string().contains("cameras.kinect_0.color"), "{e}");
                true
            }
            Ok((cams, screen)) => {
                CameraReader::new("kinect_0", &cams["kinect_0"], &screen).is_err()
            }
        };
        assert!(refused, "{path} = {value} gave a reader");
    }

    // A Kinect frame whose bytes are not a JPEG.
    let dir = tempfile::tempdir().unwrap();
    let bad = dir.path().join("bad-frame.mcap");
    let reader = McapReader::open(&seed).unwrap();
    let mut w = McapWriter::create(&bad, WriterOptions::new()).unwrap();
    let mut ids = std::collections::HashMap::new();
    let mut broken = None;
    for e in reader.events().unwrap() {
        match e.unwrap() {
            FileEvent::Channel(c) => {
                let id = w
                    .add_topic_by_name(&c.topic, c.type_name(), qos_of(&c))
                    .unwrap();
                ids.insert(c.id, id);
            }
            FileEvent::Message(m) => {
                let mut data = m.data.to_vec();
                if broken.is_none() && m.channel.topic == "/kinect_0/rgb/image_raw/compressed" {
                    // Keep the CDR framing, zero the JPEG bytes.
                    let soi = data
                        .windows(3)
                        .position(|b| b == [0xFF, 0xD8, 0xFF])
                        .unwrap();
                    data[soi..].fill(0);
                    broken = Some(m.log_time_ns);
                }
                w.write_raw(
                    ids[&m.channel.id],
                    m.sequence,
                    m.log_time_ns,
                    m.publish_time_ns,
                    &data,
                )
                .unwrap();
            }
            FileEvent::Attachment(a) => w.attach(&a).unwrap(),
            FileEvent::Metadata { name, values } => w.add_metadata(&name, &values).unwrap(),
            _ => {}
        }
    }
    w.finish().unwrap();
    let err = analyze(&bad, &FitOptions::default())
        .expect_err("refused")
        .to_string();
    let at = broken.expect("a Kinect frame");
    assert!(
        err.contains("/kinect_0/rgb/image_raw/compressed")
            && err.contains(&format!("{at} ns"))
            && err.contains("JPEG"),
        "{err}"
    );
}
