//! `flexrec screen`: the sync screen on this host's monitor, driven by LTC.

use std::io::Write as _;
use std::path::PathBuf;
use std::time::Duration;

use anyhow::Context as _;
use flexrec_screen::{ScreenOptions, ScreenStarted, TimeSourceSpec};

/// Arguments of `flexrec screen`.
#[derive(Debug, clap::Args)]
#[command(group(clap::ArgGroup::new("time_source").required(true).args(["ltc_wav", "bus", "ltc_input"])))]
pub struct Args {
    /// Play this LTC recording (WAV) against the host clock from the moment the program starts
    /// (tests and demos): its first sample is heard at start.
    #[arg(long, value_name = "FILE")]
    ltc_wav: Option<PathBuf>,
    /// Decode the sync box's LTC live from this audio input: the device as the capture command
    /// takes it (`default`, `hw:1,0`, `plughw:CARD=Device`; `arecord -L` lists them);
    /// --ltc-channel picks the channel. The capture runs as a subprocess, by default
    /// `arecord -q -D DEVICE -t raw -f S16_LE -r 48000 -c CHANNELS` (Debian's alsa-utils).
    #[arg(long, value_name = "DEVICE")]
    ltc_input: Option<String>,
    /// With --ltc-input: the command that captures the input, run by `sh -c`, writing raw
    /// signed 16-bit little-endian interleaved samples to its standard output; `{device}`,
    /// `{rate}` and `{channels}` are replaced. For PipeWire:
    /// `pw-record --target {device} --rate {rate} --channels {channels} --format s16 -`; for
    /// PulseAudio: `parec -d {device} --rate {rate} --channels {channels} --format s16le --raw`.
    #[arg(
        long,
        value_name = "CMD",
        requires = "ltc_input",
        default_value = flexrec_screen::DEFAULT_CAPTURE_COMMAND
    )]
    ltc_input_command: String,
    /// With --ltc-input: the sample rate asked of the capture, Hz.
    #[arg(
        long,
        value_name = "HZ",
        default_value_t = 48_000,
        requires = "ltc_input"
    )]
    ltc_input_rate: u32,
    /// With --ltc-input: the channels asked of the capture [default: --ltc-channel + 1].
    #[arg(long, value_name = "N", requires = "ltc_input")]
    ltc_input_channels: Option<u16>,
    /// Take the LTC from the LTC reader's `/ltc/timecode` on this bus domain (same host: its
    /// samples carry this host's real-time clock at each frame's first edge).
    #[arg(long, value_name = "DOMAIN")]
    bus: Option<String>,
    /// With --ltc-wav: host time at which the recording's first sample plays, ns since the
    /// Unix epoch on this host's real-time clock [default: when the program starts].
    #[arg(long, value_name = "UNIX_NS", requires = "ltc_wav")]
    ltc_wav_start_ns: Option<i64>,
    /// Channel of the LTC in the recording or input (0-based).
    #[arg(long, default_value_t = 0)]
    ltc_channel: u16,
    /// A window of WIDTHxHEIGHT pixels instead of full screen.
    #[arg(long, value_name = "WxH", value_parser = parse_size)]
    windowed: Option<(u32, u32)>,
    /// The display's refresh rate, Hz [default: the rate the monitor reports; 60 when it
    /// reports none]. The marker advances once per refresh (up to 240 Hz).
    #[arg(long)]
    refresh_hz: Option<f64>,
    /// The display's latency from frame buffer to photons, ms: each refresh shows the LTC
    /// value at its present instant plus this.
    #[arg(long, default_value_t = 0.0, allow_negative_numbers = true)]
    latency_ms: f64,
    /// Close after this many seconds [default: run until the window is closed, Escape or q].
    #[arg(long)]
    duration_s: Option<f64>,
    /// Write the screen parameters (JSON, the calibration's `sync_screen` fields) to this file.
    #[arg(long, value_name = "FILE.json")]
    params_out: Option<PathBuf>,
}

fn parse_size(s: &str) -> Result<(u32, u32), String> {
    let (w, h) = s
        .split_once(['x', 'X'])
        .ok_or_else(|| format!("{s:?}: expected WIDTHxHEIGHT, e.g. 1280x720"))?;
    let n = |v: &str| {
        v.trim()
            .parse::<u32>()
            .map_err(|e| format!("{s:?}: {v:?} is not a pixel count: {e}"))
    };
    Ok((n(w)?, n(h)?))
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let source = match (&args.ltc_wav, &args.bus, &args.ltc_input) {
        (None, None, Some(device)) => TimeSourceSpec::Input(flexrec_screen::CaptureSpec {
            device: device.clone(),
            channel: args.ltc_channel,
            channels: args
                .ltc_input_channels
                .unwrap_or(args.ltc_channel.saturating_add(1)),
            rate_hz: args.ltc_input_rate,
            command: args.ltc_input_command.clone(),
        }),
        (Some(path), None, None) => TimeSourceSpec::Wav {
            path: path.clone(),
            channel: args.ltc_channel,
            start_host_ns: args.ltc_wav_start_ns,
        },
        (None, Some(domain), None) => TimeSourceSpec::Bus {
            domain: domain.clone(),
        },
        _ => anyhow::bail!(
            "give one time source: --ltc-input DEVICE, --bus DOMAIN or --ltc-wav FILE"
        ),
    };
    let duration = match args.duration_s {
        Some(s) if !(s.is_finite() && s > 0.0) => {
            anyhow::bail!("--duration-s {s}: must be a positive number of seconds")
        }
        Some(s) => Some(Duration::from_secs_f64(s)),
        None => None,
    };
    let opts = ScreenOptions::new(source)
        .windowed(args.windowed)
        .refresh_hz(args.refresh_hz)
        .latency_ms(args.latency_ms)
        .duration(duration);
    let mut write_error = None;
    let summary = flexrec_screen::run(&opts, |s: &ScreenStarted| {
        // The file first: whoever reads the printed lines finds it written.
        if let Some(path) = &args.params_out {
            let pretty = serde_json::to_string_pretty(&s.params).unwrap_or_default();
            if let Err(e) = std::fs::write(path, pretty + "\n") {
                write_error = Some(anyhow::anyhow!("writing {}: {e}", path.display()));
            }
        }
        let json = serde_json::to_string(&s.params).unwrap_or_default();
        let (w, h) = s.region.window;
        let mut out = std::io::stdout().lock();
        let _ = writeln!(out, "screen parameters: {json}");
        let _ = writeln!(
            out,
            "refresh {:.3} Hz from {}; marker {} Hz; window {w}x{h}, screen region (corners for \
             `flexrec align --read-image` of a screenshot): {}",
            s.params.refresh_hz,
            s.refresh_from,
            s.params.marker_rate_hz,
            s.region.corners_arg()
        );
        let _ = out.flush();
    })
    .context("flexrec screen")?;
    if let Some(e) = write_error {
        return Err(e);
    }
    tracing::info!(
        "closed after {} refreshes ({} dropped, mean interval {})",
        summary.presented,
        summary.dropped,
        summary
            .interval_ms
            .map_or("-".to_string(), |v| format!("{v:.3} ms"))
    );
    Ok(())
}
