//! Mono LTC audio to and from WAV files (via `hound`).

use std::path::Path;

use crate::error::{Result, SyncError};

/// Audio read from a WAV file: one channel as float samples.
#[derive(Debug, Clone, PartialEq)]
pub struct WavAudio {
    /// Sample rate in Hz.
    pub sample_rate: u32,
    /// The selected channel, full scale +-1.0.
    pub samples: Vec<f32>,
    /// Number of channels in the file.
    pub channels: u16,
    /// Sample format as read, e.g. `int16` or `float32`.
    pub format: String,
}

/// Read channel `channel` of a WAV file. Integer formats of 8 to 32 bits and 32-bit float are
/// accepted; anything else, a malformed file or a missing channel is an error naming the file.
pub fn read_wav(path: &Path, channel: u16) -> Result<WavAudio> {
    let file = std::fs::File::open(path).map_err(|e| SyncError::Wav {
        path: path.to_path_buf(),
        source: hound::Error::IoError(e),
    })?;
    read_wav_from(std::io::BufReader::new(file), path, channel)
}

/// [`read_wav`] of the WAV bytes `input` yields; `path` names them in errors.
pub fn read_wav_from(input: impl std::io::Read, path: &Path, channel: u16) -> Result<WavAudio> {
    let wav_err = |source| SyncError::Wav {
        path: path.to_path_buf(),
        source,
    };
    let mut reader = hound::WavReader::new(input).map_err(wav_err)?;
    let spec = reader.spec();
    let format = match spec.sample_format {
        hound::SampleFormat::Int => format!("int{}", spec.bits_per_sample),
        hound::SampleFormat::Float => format!("float{}", spec.bits_per_sample),
    };
    let unsupported = |reason: String| SyncError::WavFormat {
        path: path.to_path_buf(),
        format: format.clone(),
        reason,
    };
    if spec.channels == 0 {
        return Err(unsupported("zero channels".into()));
    }
    if channel >= spec.channels {
        return Err(SyncError::WavChannel {
            path: path.to_path_buf(),
            channel,
            channels: spec.channels,
        });
    }
    let stride = usize::from(spec.channels);
    let pick = usize::from(channel);
    let samples: Vec<f32> = match (spec.sample_format, spec.bits_per_sample) {
        (hound::SampleFormat::Float, 32) => reader
            .samples::<f32>()
            .skip(pick)
            .step_by(stride)
            .collect::<std::result::Result<_, _>>()
            .map_err(wav_err)?,
        (hound::SampleFormat::Int, bits @ 1..=32) => {
            let scale = 1.0 / (1u64 << (bits - 1)) as f64;
            reader
                .samples::<i32>()
                .skip(pick)
                .step_by(stride)
                .map(|s| s.map(|v| (f64::from(v) * scale) as f32))
                .collect::<std::result::Result<_, _>>()
                .map_err(wav_err)?
        }
        _ => {
            return Err(unsupported(
                "only 8-32 bit integer PCM and 32-bit float are supported".into(),
            ));
        }
    };
    Ok(WavAudio {
        sample_rate: spec.sample_rate,
        samples,
        channels: spec.channels,
        format,
    })
}

/// Write mono 16-bit PCM.
pub fn write_wav_i16(path: &Path, sample_rate: u32, samples: &[i16]) -> Result<()> {
    let wav_err = |source| SyncError::Wav {
        path: path.to_path_buf(),
        source,
    };
    let spec = hound::WavSpec {
        channels: 1,
        sample_rate,
        bits_per_sample: 16,
        sample_format: hound::SampleFormat::Int,
    };
    let mut w = hound::WavWriter::create(path, spec).map_err(wav_err)?;
    {
        let mut iw = w.get_i16_writer(samples.len() as u32);
        for &s in samples {
            iw.write_sample(s);
        }
        iw.flush().map_err(wav_err)?;
    }
    w.finalize().map_err(wav_err)
}

/// Write mono 32-bit float.
pub fn write_wav_f32(path: &Path, sample_rate: u32, samples: &[f32]) -> Result<()> {
    let wav_err = |source| SyncError::Wav {
        path: path.to_path_buf(),
        source,
    };
    let spec = hound::WavSpec {
        channels: 1,
        sample_rate,
        bits_per_sample: 32,
        sample_format: hound::SampleFormat::Float,
    };
    let mut w = hound::WavWriter::create(path, spec).map_err(wav_err)?;
    for &s in samples {
        w.write_sample(s).map_err(wav_err)?;
    }
    w.finalize().map_err(wav_err)
}
