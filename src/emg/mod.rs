//! Surface EMG: synthesis for virtual patients and streaming processing into voluntary
//! excitation (thesis §2.4, design criterion 5 of §3.1, §6.3).
//!
//! The EMG-influenced controller needs each muscle's *voluntary* excitation while the same
//! muscle, or its neighbour, is being stimulated. During FES a surface EMG channel holds
//! three things besides the volitional signal: the stimulation artefact (a large, short
//! spike at every pulse), the M-wave (the compound action potential the pulse evokes,
//! 5–20 ms later, time-locked to the pulse and scaled with the stimulation level) and
//! sensor noise.
//!
//! * [`synth`]: [`EmgSynthesizer`] makes such signals for virtual patients: band-limited
//!   Gaussian noise whose amplitude follows the activation a(t) (the usual amplitude-
//!   modulated noise model of surface EMG, Merletti & Parker 2004, ch. 7), plus an
//!   artefact and a biphasic M-wave after every pulse, plus white sensor noise. It is
//!   deterministic from a seed (one xoshiro256++ stream per channel).
//! * [`process`]: [`EmgProcessor`] turns real or synthetic EMG into excitation estimates,
//!   sample by sample or block by block with persistent filter state: blanking after each
//!   pulse, a 20–450 Hz Butterworth band-pass, a pulse-locked comb filter (or a high-pass)
//!   against the residual M-wave, full-wave rectification, a 4 Hz low-pass envelope and
//!   normalisation by the calibrated MVC envelope ([`calibrate_mvc`]). Frigo et al. (2000,
//!   Med. Biol. Eng. Comput. 38:615) compared these artefact and M-wave removers during
//!   FES and found blanking followed by a comb filter best; the band and the envelope
//!   follow the SENIAM / Merletti (1999, "Standards for reporting EMG data") practice.
//!
//! Blocks are interleaved frames: sample `i` of channel `c` is `block[i * channels + c]`.
//! Pulses are given per block as ([`Pulse`]) frame indices. Every input error is a typed
//! [`EmgError`] that names the channel, index or option; nothing panics on input.

mod filter;
pub mod process;
pub mod synth;
#[cfg(test)]
mod tests;

pub use process::{
    Blanking, EmgProcessor, MWaveFilter, MvcCalibration, ProcessorConfig, calibrate_mvc,
};
pub use synth::{EmgSynthesizer, StimPulse, SynthConfig};

/// A stimulation pulse on one EMG channel, at a frame of the block being processed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct Pulse {
    /// The EMG channel that sees the pulse.
    pub channel: usize,
    /// Index of the frame (within the block) at which the pulse is delivered.
    pub frame: usize,
}

/// Errors of EMG synthesis and processing.
#[derive(Debug, thiserror::Error, Clone, PartialEq)]
pub enum EmgError {
    /// A sample is NaN or infinite.
    #[error("`{field}` sample {index} of channel {channel} is not finite ({value})")]
    NonFiniteSample {
        /// The input that held it (`samples`, `activation`).
        field: &'static str,
        /// The channel.
        channel: usize,
        /// The frame index within the block.
        index: usize,
        /// The offending value.
        value: f64,
    },
    /// An activation outside [0, 1].
    #[error("`activation` sample {index} of channel {channel} = {value} is not in [0, 1]")]
    Activation {
        /// The channel.
        channel: usize,
        /// The frame index within the block.
        index: usize,
        /// The offending value.
        value: f64,
    },
    /// A frame, block or calibration with the wrong number of channels.
    #[error("`{field}` has {found} values, expected {expected} ({reason})")]
    ChannelCount {
        /// The input (`frame`, `block`, `output`, `mvc`).
        field: &'static str,
        /// What it has.
        found: usize,
        /// What it should have.
        expected: usize,
        /// Why that many.
        reason: &'static str,
    },
    /// A sample rate that is not finite and > 0.
    #[error("`fs_hz` = {value} is invalid: the sample rate must be finite and > 0")]
    SampleRate {
        /// The offending rate.
        value: f64,
    },
    /// A bad configuration option.
    #[error("the option `{field}` = {value} is invalid: {reason}")]
    Config {
        /// The option.
        field: &'static str,
        /// Its value.
        value: f64,
        /// What it must be.
        reason: &'static str,
    },
    /// A pulse that names a channel or frame that does not exist, or is out of order.
    #[error("`pulses` entry {index} is invalid: {reason}")]
    Pulse {
        /// The entry.
        index: usize,
        /// What is wrong with it.
        reason: &'static str,
    },
    /// A calibration recording too short to give a settled MVC envelope.
    #[error(
        "the MVC recording has {frames} frames, but {needed} are needed (settling time plus \
         the `mvc_window_s` window)"
    )]
    RecordingTooShort {
        /// What it has.
        frames: usize,
        /// What it needs.
        needed: usize,
    },
    /// A channel whose MVC envelope is zero, so that nothing can be normalised by it.
    #[error("channel {channel} has MVC envelope {value}: it must be finite and > 0")]
    Mvc {
        /// The channel.
        channel: usize,
        /// Its MVC envelope.
        value: f64,
    },
}

/// Checks a sample rate.
pub(crate) fn check_fs(fs_hz: f64) -> Result<(), EmgError> {
    if fs_hz.is_finite() && fs_hz > 0.0 {
        Ok(())
    } else {
        Err(EmgError::SampleRate { value: fs_hz })
    }
}

/// Checks that a value is finite and > 0 (or ≥ 0 with `allow_zero`).
pub(crate) fn check_positive(
    field: &'static str,
    value: f64,
    allow_zero: bool,
) -> Result<(), EmgError> {
    let ok = value.is_finite() && (value > 0.0 || (allow_zero && value == 0.0));
    if ok {
        Ok(())
    } else {
        Err(EmgError::Config {
            field,
            value,
            reason: if allow_zero {
                "it must be finite and ≥ 0"
            } else {
                "it must be finite and > 0"
            },
        })
    }
}

/// Checks an interleaved block's length and returns its frame count.
pub(crate) fn frame_count(
    field: &'static str,
    len: usize,
    channels: usize,
) -> Result<usize, EmgError> {
    if channels == 0 || len % channels != 0 {
        return Err(EmgError::ChannelCount {
            field,
            found: len,
            expected: len.div_ceil(channels.max(1)) * channels.max(1),
            reason: "a whole number of interleaved frames",
        });
    }
    Ok(len / channels)
}

/// Checks that pulses name existing channels and frames, in non-decreasing frame order.
pub(crate) fn check_pulses<T>(
    pulses: &[T],
    channels: usize,
    frames: usize,
    key: impl Fn(&T) -> (usize, usize),
) -> Result<(), EmgError> {
    let mut last = 0;
    for (index, pulse) in pulses.iter().enumerate() {
        let (channel, frame) = key(pulse);
        if channel >= channels {
            return Err(EmgError::Pulse {
                index,
                reason: "its channel does not exist",
            });
        }
        if frame >= frames {
            return Err(EmgError::Pulse {
                index,
                reason: "its frame is past the end of the block",
            });
        }
        if frame < last {
            return Err(EmgError::Pulse {
                index,
                reason: "pulses must be sorted by frame",
            });
        }
        last = frame;
    }
    Ok(())
}
