//! `flexrec ltc`: encode SMPTE LTC audio to WAV and decode LTC from WAV.

use std::io::Write as _;
use std::path::PathBuf;

use anyhow::Context as _;
use flexrec_sync::ltc::wav::{read_wav, write_wav_f32, write_wav_i16};
use flexrec_sync::ltc::{
    AnalogModel, DecodedFrame, DecoderOptions, EncoderOptions, LtcDecoder, encode_duration,
    f32_to_i16,
};
use flexrec_sync::{FrameRate, Timecode};

/// Arguments of `flexrec ltc`.
#[derive(Debug, clap::Args)]
pub struct Args {
    #[command(subcommand)]
    command: LtcCommand,
}

#[derive(Debug, clap::Subcommand)]
enum LtcCommand {
    /// Write LTC audio (mono WAV) as a sync box would emit it.
    Encode(EncodeArgs),
    /// Decode LTC from a WAV file: one line per frame.
    Decode(DecodeArgs),
}

#[derive(Debug, clap::Args)]
struct EncodeArgs {
    /// Frame rate: 24, 25, 29.97 (implies drop-frame) or 30.
    #[arg(long, default_value = "30")]
    fps: FrameRate,
    /// Sample rate, Hz.
    #[arg(long, default_value_t = 48_000)]
    rate: u32,
    /// Timecode of the first frame, HH:MM:SS:FF.
    #[arg(long, default_value = "00:00:00:00")]
    start: String,
    /// Length in seconds.
    #[arg(long, default_value_t = 10.0)]
    duration: f64,
    /// User bits of every frame (decimal or 0x hex; group 1 in the lowest nibble).
    #[arg(long, default_value = "0", value_parser = parse_u32)]
    user_bits: u32,
    /// Set the colour-frame flag.
    #[arg(long)]
    color_frame: bool,
    /// Binary group flags BGF0..2 as a 3-bit number.
    #[arg(long, default_value_t = 0)]
    bgf: u8,
    /// Peak amplitude, full scale = 1.
    #[arg(long, default_value_t = 0.5)]
    amplitude: f64,
    /// Playback speed (1.1 = 10 % fast).
    #[arg(long, default_value_t = 1.0)]
    speed: f64,
    /// Position of the first frame's first transition, samples (the default leaves a short
    /// lead-in so that transition is inside the file and the first frame decodes).
    #[arg(long, default_value_t = 10.0)]
    offset_samples: f64,
    /// Invert the waveform.
    #[arg(long)]
    invert: bool,
    /// Transition rise time (10-90 %), us; enables the analogue model.
    #[arg(long)]
    rise_time_us: Option<f64>,
    /// Add white noise at this SNR, dB; enables the analogue model.
    #[arg(long)]
    snr_db: Option<f64>,
    /// Gain of the analogue model.
    #[arg(long, default_value_t = 1.0)]
    gain: f64,
    /// DC offset of the analogue model, full scale.
    #[arg(long, default_value_t = 0.0)]
    dc_offset: f64,
    /// Noise seed.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Write 32-bit float instead of 16-bit PCM.
    #[arg(long)]
    float: bool,
    /// Output WAV file.
    #[arg(short, long)]
    out: PathBuf,
}

#[derive(Debug, clap::Args)]
struct DecodeArgs {
    /// Input WAV file.
    input: PathBuf,
    /// Channel holding the LTC (0-based).
    #[arg(long, default_value_t = 0)]
    channel: u16,
    /// Expected frame rate (24, 25, 29.97, 30); inferred when omitted.
    #[arg(long)]
    fps: Option<FrameRate>,
    /// One JSON object per line instead of text.
    #[arg(long)]
    json: bool,
}

fn parse_u32(s: &str) -> Result<u32, String> {
    let t = s.trim();
    let r = match t.strip_prefix("0x").or_else(|| t.strip_prefix("0X")) {
        Some(hex) => u32::from_str_radix(hex, 16),
        None => t.parse(),
    };
    r.map_err(|e| format!("{s:?} is not a 32-bit number: {e}"))
}

pub fn run(args: Args) -> anyhow::Result<()> {
    match args.command {
        LtcCommand::Encode(a) => encode(a),
        LtcCommand::Decode(a) => decode(a),
    }
}

fn encode(a: EncodeArgs) -> anyhow::Result<()> {
    let start = Timecode::parse(&a.start, a.fps).context("--start")?;
    let analog =
        (a.rise_time_us.is_some() || a.snr_db.is_some() || a.gain != 1.0 || a.dc_offset != 0.0)
            .then(|| {
                AnalogModel::new()
                    .rise_time_us(a.rise_time_us.unwrap_or(40.0))
                    .snr_db(a.snr_db)
                    .gain(a.gain)
                    .dc_offset(a.dc_offset)
                    .seed(a.seed)
            });
    let opts = EncoderOptions::new(a.rate, a.fps)
        .start(start)
        .user_bits(a.user_bits)
        .color_frame(a.color_frame)
        .binary_group_flags(a.bgf)
        .amplitude(a.amplitude)
        .speed(a.speed)
        .start_offset_samples(a.offset_samples)
        .invert(a.invert)
        .analog(analog);
    let (audio, frames) = encode_duration(opts, a.duration)?;
    if a.float {
        write_wav_f32(&a.out, a.rate, &audio)?;
    } else {
        write_wav_i16(&a.out, a.rate, &f32_to_i16(&audio))?;
    }
    tracing::info!(
        "wrote {} ({} samples at {} Hz, {} complete frames from {start} at {})",
        a.out.display(),
        audio.len(),
        a.rate,
        frames.len(),
        a.fps
    );
    Ok(())
}

struct FrameLine {
    timecode: String,
    hours: u8,
    minutes: u8,
    seconds: u8,
    frames: u8,
    rate: f64,
    drop_frame: bool,
    color_frame: bool,
    binary_group_flags: u8,
    polarity_correction: bool,
    parity_ok: bool,
    user_bits: String,
    start_sample: f64,
    samples_per_frame: f64,
    reverse: bool,
}

fn line_of(d: &DecodedFrame) -> FrameLine {
    let f = &d.frame;
    let timecode = d.timecode.map_or_else(
        || flexrec_sync::timecode::format_label(f.hours, f.minutes, f.seconds, f.frames, '?'),
        |t| t.to_string(),
    );
    FrameLine {
        timecode,
        hours: f.hours,
        minutes: f.minutes,
        seconds: f.seconds,
        frames: f.frames,
        rate: d.rate.label_fps(),
        drop_frame: f.drop_frame,
        color_frame: f.color_frame,
        binary_group_flags: f.binary_group_flags,
        polarity_correction: f.polarity_correction,
        parity_ok: d.parity_ok,
        user_bits: format!("{:08x}", f.user_bits),
        start_sample: d.start_sample,
        samples_per_frame: d.samples_per_frame,
        reverse: d.reverse,
    }
}

fn decode(a: DecodeArgs) -> anyhow::Result<()> {
    match decode_to_stdout(&a) {
        Err(e)
            if e.downcast_ref::<std::io::Error>()
                .is_some_and(|io| io.kind() == std::io::ErrorKind::BrokenPipe) =>
        {
            Ok(())
        }
        other => other,
    }
}

fn decode_to_stdout(a: &DecodeArgs) -> anyhow::Result<()> {
    let wav = read_wav(&a.input, a.channel)?;
    tracing::info!(
        "{}: {} Hz, {} channel(s), {}, {} samples",
        a.input.display(),
        wav.sample_rate,
        wav.channels,
        wav.format,
        wav.samples.len()
    );
    let mut dec = LtcDecoder::new(DecoderOptions::new(wav.sample_rate).rate(a.fps))
        .with_context(|| format!("decoding {}", a.input.display()))?;
    let stdout = std::io::stdout();
    let mut out = std::io::BufWriter::new(stdout.lock());
    let mut frames = Vec::new();
    for chunk in wav.samples.chunks(4096) {
        dec.push_f32(chunk, &mut frames);
        for d in frames.drain(..) {
            let l = line_of(&d);
            if a.json {
                let v = serde_json::json!({
                    "timecode": l.timecode,
                    "hours": l.hours,
                    "minutes": l.minutes,
                    "seconds": l.seconds,
                    "frames": l.frames,
                    "rate": l.rate,
                    "drop_frame": l.drop_frame,
                    "color_frame": l.color_frame,
                    "binary_group_flags": l.binary_group_flags,
                    "polarity_correction": l.polarity_correction,
                    "parity_ok": l.parity_ok,
                    "user_bits": l.user_bits,
                    "start_sample": l.start_sample,
                    "samples_per_frame": l.samples_per_frame,
                    "reverse": l.reverse,
                });
                writeln!(out, "{v}")?;
            } else {
                writeln!(
                    out,
                    "{}  {}fps  df={} cf={} bgf={:03b} ub={}  start={:.3}{}{}",
                    l.timecode,
                    l.rate,
                    u8::from(l.drop_frame),
                    u8::from(l.color_frame),
                    l.binary_group_flags,
                    l.user_bits,
                    l.start_sample,
                    if l.reverse { "  reverse" } else { "" },
                    if l.parity_ok { "" } else { "  parity-error" },
                )?;
            }
        }
    }
    out.flush()?;
    let s = dec.stats();
    tracing::info!(
        "{} frames, {} bits, {} bit errors, {} rejected sync words",
        s.frames,
        s.bits,
        s.bit_errors,
        s.rejected_frames
    );
    dec.check_usable()
        .with_context(|| format!("decoding {}", a.input.display()))?;
    Ok(())
}
