//! Synthetic surface EMG for virtual patients.
//!
//! Each channel is amplitude-modulated band-limited Gaussian noise, the standard
//! phenomenological model of the interference pattern of surface EMG (Merletti & Parker
//! 2004, *Electromyography*, ch. 7; its RMS grows roughly linearly with the activation in
//! isometric contractions): white Gaussian noise band-passed 20–450 Hz, scaled to unit RMS,
//! times a(t) times the channel's RMS at maximal voluntary contraction. After every FES pulse
//! on the channel the synthesiser adds
//!
//! * a stimulation artefact: a spike of `artefact_mv` (times the pulse's level) decaying
//!   with time constant `artefact_decay_ms` and cut after `artefact_duration_ms`;
//! * an M-wave: one Hann-windowed sine cycle (a biphasic compound action potential) of peak
//!   `mwave_mv` times the level, from `mwave_latency_ms` to `mwave_latency_ms +
//!   mwave_duration_ms` after the pulse (surface M-waves begin some 3–8 ms after the pulse
//!   and last 10–20 ms; Merletti, Knaflitz & De Luca 1992);
//!
//! and, everywhere, white Gaussian sensor noise of RMS `sensor_noise_mv`.
//!
//! Each channel draws from its own xoshiro256++ stream (the seed's stream jumped once per
//! channel), so the output does not depend on how the signal is cut into blocks.

use rand_xoshiro::Xoshiro256PlusPlus;
use rand_xoshiro::rand_core::{RngCore, SeedableRng};

use super::filter::{Butterworth, Pass};
use super::{EmgError, check_fs, check_positive, check_pulses, frame_count};

/// The longest evoked response (artefact plus M-wave) in samples.
const MAX_KERNEL_SAMPLES: f64 = 1e7;

/// Options of [`EmgSynthesizer`]. Amplitudes are in mV, times in ms.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SynthConfig {
    /// Lower edge of the EMG band.
    pub band_low_hz: f64,
    /// Upper edge of the EMG band (below fs_hz / 2).
    pub band_high_hz: f64,
    /// Butterworth order of each band edge (even).
    pub band_order: usize,
    /// RMS of the white sensor noise.
    pub sensor_noise_mv: f64,
    /// Peak of the stimulation artefact at stimulation level 1.
    pub artefact_mv: f64,
    /// Decay time constant of the artefact.
    pub artefact_decay_ms: f64,
    /// Length of the artefact.
    pub artefact_duration_ms: f64,
    /// Peak of the M-wave at stimulation level 1.
    pub mwave_mv: f64,
    /// Delay from the pulse to the M-wave's start.
    pub mwave_latency_ms: f64,
    /// Length of the M-wave.
    pub mwave_duration_ms: f64,
}

impl Default for SynthConfig {
    fn default() -> Self {
        Self {
            band_low_hz: 20.0,
            band_high_hz: 450.0,
            band_order: 2,
            sensor_noise_mv: 0.003,
            artefact_mv: 20.0,
            artefact_decay_ms: 1.0,
            artefact_duration_ms: 5.0,
            mwave_mv: 3.0,
            mwave_latency_ms: 5.0,
            mwave_duration_ms: 20.0,
        }
    }
}

/// A pulse to synthesise: its channel, its frame within the block and its stimulation level
/// in [0, 1] (for example the recruitment input u), which scales artefact and M-wave.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct StimPulse {
    /// The EMG channel that sees the pulse.
    pub channel: usize,
    /// Index of the frame (within the block) at which the pulse is delivered.
    pub frame: usize,
    /// Stimulation level in [0, 1].
    pub level: f64,
}

#[derive(Debug, Clone)]
struct SynthChannel {
    mvc_rms_mv: f64,
    rng: Xoshiro256PlusPlus,
    band: (Butterworth, Butterworth),
    /// Future evoked samples (artefact plus M-wave), a ring starting at `head`.
    evoked: Vec<f64>,
    head: usize,
}

/// Streaming EMG synthesiser; see the [module docs](self).
#[derive(Debug, Clone)]
pub struct EmgSynthesizer {
    fs_hz: f64,
    config: SynthConfig,
    /// 1 / RMS of the band-pass filter's response to unit white noise.
    band_gain: f64,
    /// Evoked response to a pulse of level 1, sample by sample from the pulse.
    kernel: Vec<f64>,
    channels: Vec<SynthChannel>,
}

impl EmgSynthesizer {
    /// A synthesiser at `fs_hz` for channels with the given RMS at maximal voluntary
    /// contraction (mV), deterministic from `seed`.
    pub fn new(
        config: SynthConfig,
        fs_hz: f64,
        mvc_rms_mv: &[f64],
        seed: u64,
    ) -> Result<Self, EmgError> {
        check_fs(fs_hz)?;
        check_positive("band_low_hz", config.band_low_hz, false)?;
        if config.band_high_hz.is_nan() || config.band_high_hz <= config.band_low_hz {
            return Err(EmgError::Config {
                field: "band_high_hz",
                value: config.band_high_hz,
                reason: "it must be above band_low_hz",
            });
        }
        check_positive("sensor_noise_mv", config.sensor_noise_mv, true)?;
        check_positive("artefact_mv", config.artefact_mv, true)?;
        check_positive("artefact_decay_ms", config.artefact_decay_ms, false)?;
        check_positive("artefact_duration_ms", config.artefact_duration_ms, true)?;
        check_positive("mwave_mv", config.mwave_mv, true)?;
        check_positive("mwave_latency_ms", config.mwave_latency_ms, true)?;
        check_positive("mwave_duration_ms", config.mwave_duration_ms, true)?;
        for (field, ms) in [
            ("artefact_duration_ms", config.artefact_duration_ms),
            (
                "mwave_duration_ms",
                config.mwave_latency_ms + config.mwave_duration_ms,
            ),
        ] {
            if ms * 1e-3 * fs_hz > MAX_KERNEL_SAMPLES {
                return Err(EmgError::Config {
                    field,
                    value: ms,
                    reason: "the evoked response would span more than 10⁷ samples",
                });
            }
        }
        if mvc_rms_mv.is_empty() {
            return Err(EmgError::ChannelCount {
                field: "mvc_rms_mv",
                found: 0,
                expected: 1,
                reason: "at least one channel",
            });
        }
        for &value in mvc_rms_mv {
            check_positive("mvc_rms_mv", value, false)?;
        }
        let band = || -> Result<(Butterworth, Butterworth), EmgError> {
            Ok((
                Butterworth::new(
                    Pass::High,
                    fs_hz,
                    config.band_low_hz,
                    config.band_order,
                    "band_low_hz",
                    "band_order",
                )?,
                Butterworth::new(
                    Pass::Low,
                    fs_hz,
                    config.band_high_hz,
                    config.band_order,
                    "band_high_hz",
                    "band_order",
                )?,
            ))
        };

        // RMS of the band-pass output for unit white noise = the impulse response's energy.
        let (mut hp, mut lp) = band()?;
        // One second at 20 Hz, twenty periods of the lower edge in general (capped).
        let n_impulse = ((fs_hz * 20.0 / config.band_low_hz).ceil() as usize).clamp(64, 1 << 24);
        let mut energy = 0.0;
        for i in 0..n_impulse {
            let h = lp.run(hp.run(if i == 0 { 1.0 } else { 0.0 }));
            energy += h * h;
        }
        if !(energy.is_finite() && energy > 0.0) {
            return Err(EmgError::Config {
                field: "band_high_hz",
                value: config.band_high_hz,
                reason: "the band passes no energy at this sample rate",
            });
        }
        let band_gain = 1.0 / energy.sqrt();

        let kernel = evoked_kernel(&config, fs_hz);
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(seed);
        let mut channels = Vec::with_capacity(mvc_rms_mv.len());
        for &mvc in mvc_rms_mv {
            channels.push(SynthChannel {
                mvc_rms_mv: mvc,
                rng: rng.clone(),
                band: band()?,
                evoked: vec![0.0; kernel.len().max(1)],
                head: 0,
            });
            rng.jump();
        }
        Ok(Self {
            fs_hz,
            config,
            band_gain,
            kernel,
            channels,
        })
    }

    /// The sample rate.
    pub fn fs_hz(&self) -> f64 {
        self.fs_hz
    }

    /// The options.
    pub fn config(&self) -> &SynthConfig {
        &self.config
    }

    /// The number of channels.
    pub fn channels(&self) -> usize {
        self.channels.len()
    }

    /// Synthesises one block. `activation` holds interleaved frames of a ∈ [0, 1]; `pulses`
    /// are sorted by frame; `out` receives the EMG in mV, in the same layout. On error
    /// nothing is changed.
    pub fn synthesize(
        &mut self,
        activation: &[f64],
        pulses: &[StimPulse],
        out: &mut [f64],
    ) -> Result<(), EmgError> {
        let n = self.channels.len();
        let frames = frame_count("activation", activation.len(), n)?;
        if out.len() != activation.len() {
            return Err(EmgError::ChannelCount {
                field: "out",
                found: out.len(),
                expected: activation.len(),
                reason: "the same length as `activation`",
            });
        }
        for (k, &value) in activation.iter().enumerate() {
            if !value.is_finite() {
                return Err(EmgError::NonFiniteSample {
                    field: "activation",
                    channel: k % n,
                    index: k / n,
                    value,
                });
            }
            if !(0.0..=1.0).contains(&value) {
                return Err(EmgError::Activation {
                    channel: k % n,
                    index: k / n,
                    value,
                });
            }
        }
        check_pulses(pulses, n, frames, |p| (p.channel, p.frame))?;
        for (index, pulse) in pulses.iter().enumerate() {
            if !(pulse.level.is_finite() && (0.0..=1.0).contains(&pulse.level)) {
                return Err(EmgError::Pulse {
                    index,
                    reason: "its level must be in [0, 1]",
                });
            }
        }

        let noise_mv = self.config.sensor_noise_mv;
        for (c, channel) in self.channels.iter_mut().enumerate() {
            let scale = channel.mvc_rms_mv * self.band_gain;
            let ring = channel.evoked.len();
            let mut next_pulse = pulses.iter().filter(|p| p.channel == c).peekable();
            for i in 0..frames {
                while let Some(pulse) = next_pulse.next_if(|p| p.frame == i) {
                    for (k, &v) in self.kernel.iter().enumerate() {
                        let slot = (channel.head + k) % ring;
                        channel.evoked[slot] += pulse.level * v;
                    }
                }
                let (z0, z1) = gaussian_pair(&mut channel.rng);
                let carrier = channel.band.1.run(channel.band.0.run(z0));
                let evoked = std::mem::take(&mut channel.evoked[channel.head]);
                channel.head = (channel.head + 1) % ring;
                let a = activation[i * n + c];
                out[i * n + c] = a * scale * carrier + evoked + noise_mv * z1;
            }
        }
        Ok(())
    }
}

/// The evoked response to a pulse of level 1: artefact plus M-wave.
fn evoked_kernel(config: &SynthConfig, fs_hz: f64) -> Vec<f64> {
    let to_samples = |ms: f64| (ms * 1e-3 * fs_hz).round() as usize;
    let n_art = to_samples(config.artefact_duration_ms);
    let m_start = to_samples(config.mwave_latency_ms);
    let n_m = to_samples(config.mwave_duration_ms);
    let len = n_art.max(m_start + n_m);
    let mut kernel = vec![0.0; len];
    let tau_samples = config.artefact_decay_ms * 1e-3 * fs_hz;
    for (k, v) in kernel.iter_mut().enumerate().take(n_art) {
        *v += config.artefact_mv * (-(k as f64) / tau_samples).exp();
    }
    if n_m > 0 {
        use std::f64::consts::PI;
        // The peak of (1 − cos θ) sin θ / 2 is 3√3 / 8, at θ = 2π/3.
        let peak = 3.0 * 3f64.sqrt() / 8.0;
        for k in 0..n_m {
            let phase = (k as f64 + 0.5) / n_m as f64;
            let window = 0.5 - 0.5 * (2.0 * PI * phase).cos();
            kernel[m_start + k] += config.mwave_mv * window * (2.0 * PI * phase).sin() / peak;
        }
    }
    kernel
}

/// Two independent standard normal draws (Box–Muller on 53-bit uniforms).
#[inline]
fn gaussian_pair(rng: &mut Xoshiro256PlusPlus) -> (f64, f64) {
    const SCALE: f64 = 1.0 / (1u64 << 53) as f64;
    // u1 in (0, 1] so that the logarithm is finite; u2 in [0, 1).
    let u1 = ((rng.next_u64() >> 11) + 1) as f64 * SCALE;
    let u2 = (rng.next_u64() >> 11) as f64 * SCALE;
    let r = (-2.0 * u1.ln()).sqrt();
    let (s, c) = (2.0 * std::f64::consts::PI * u2).sin_cos();
    (r * c, r * s)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rms(x: &[f64]) -> f64 {
        (x.iter().map(|v| v * v).sum::<f64>() / x.len() as f64).sqrt()
    }

    #[test]
    fn emg_synth_amplitude_follows_activation() {
        let fs = 2000.0;
        let config = SynthConfig {
            sensor_noise_mv: 0.0,
            ..SynthConfig::default()
        };
        let mut synth = EmgSynthesizer::new(config, fs, &[0.5, 1.0], 7).unwrap();
        let frames = 40_000;
        let activation: Vec<f64> = (0..frames).flat_map(|_| [0.4, 0.8]).collect();
        let mut out = vec![0.0; activation.len()];
        synth.synthesize(&activation, &[], &mut out).unwrap();
        let ch0: Vec<f64> = out.iter().step_by(2).skip(2000).copied().collect();
        let ch1: Vec<f64> = out.iter().skip(1).step_by(2).skip(2000).copied().collect();
        assert!((rms(&ch0) - 0.2).abs() < 0.01, "{}", rms(&ch0));
        assert!((rms(&ch1) - 0.8).abs() < 0.04, "{}", rms(&ch1));
    }

    #[test]
    fn emg_synth_is_deterministic_and_block_size_invariant() {
        let fs = 1925.926;
        let frames = 3000;
        let activation: Vec<f64> = (0..frames * 3).map(|k| (k % 7) as f64 / 7.0).collect();
        let pulses: Vec<StimPulse> = (0..frames)
            .step_by(64)
            .map(|frame| StimPulse {
                channel: 1,
                frame,
                level: 0.5,
            })
            .collect();
        let run = |block: usize| {
            let mut synth =
                EmgSynthesizer::new(SynthConfig::default(), fs, &[0.3, 0.4, 0.5], 11).unwrap();
            let mut out = vec![0.0; activation.len()];
            for start in (0..frames).step_by(block) {
                let end = (start + block).min(frames);
                let block_pulses: Vec<StimPulse> = pulses
                    .iter()
                    .filter(|p| (start..end).contains(&p.frame))
                    .map(|p| StimPulse {
                        frame: p.frame - start,
                        ..*p
                    })
                    .collect();
                synth
                    .synthesize(
                        &activation[start * 3..end * 3],
                        &block_pulses,
                        &mut out[start * 3..end * 3],
                    )
                    .unwrap();
            }
            out
        };
        let whole = run(frames);
        assert_eq!(whole, run(frames));
        assert_eq!(whole, run(37));
        let mut other =
            EmgSynthesizer::new(SynthConfig::default(), fs, &[0.3, 0.4, 0.5], 12).unwrap();
        let mut out = vec![0.0; activation.len()];
        other.synthesize(&activation, &[], &mut out).unwrap();
        assert_ne!(whole, out);
    }

    #[test]
    fn emg_synth_pulse_adds_artefact_and_mwave() {
        let fs = 2000.0;
        let config = SynthConfig {
            sensor_noise_mv: 0.0,
            ..SynthConfig::default()
        };
        let mut synth = EmgSynthesizer::new(config.clone(), fs, &[0.5], 1).unwrap();
        let activation = vec![0.0; 200];
        let mut out = vec![0.0; 200];
        let pulse = StimPulse {
            channel: 0,
            frame: 10,
            level: 0.5,
        };
        synth.synthesize(&activation, &[pulse], &mut out).unwrap();
        assert!(out[..10].iter().all(|&v| v == 0.0));
        assert!((out[10] - 0.5 * config.artefact_mv).abs() < 1e-12);
        // M-wave: 5 ms to 25 ms after the pulse, peak about 0.5 × 3 mV, biphasic.
        let m = &out[10 + 10..10 + 50];
        let max = m.iter().cloned().fold(f64::MIN, f64::max);
        let min = m.iter().cloned().fold(f64::MAX, f64::min);
        assert!(
            (max - 1.5).abs() < 0.1 && (min + 1.5).abs() < 0.1,
            "{max} {min}"
        );
        assert!(out[61..].iter().all(|&v| v == 0.0));
    }

    #[test]
    fn emg_synth_rejects_bad_input() {
        let fs = 2000.0;
        assert_eq!(
            EmgSynthesizer::new(SynthConfig::default(), 0.0, &[0.5], 1).unwrap_err(),
            EmgError::SampleRate { value: 0.0 }
        );
        assert!(matches!(
            EmgSynthesizer::new(SynthConfig::default(), 800.0, &[0.5], 1),
            Err(EmgError::Config {
                field: "band_high_hz",
                ..
            })
        ));
        let mut synth = EmgSynthesizer::new(SynthConfig::default(), fs, &[0.5, 0.5], 1).unwrap();
        let mut out = vec![0.0; 4];
        assert!(matches!(
            synth.synthesize(&[0.1, 0.2, 0.3], &[], &mut out[..3]),
            Err(EmgError::ChannelCount { .. })
        ));
        assert!(matches!(
            synth.synthesize(&[0.1, 0.2, f64::NAN, 0.3], &[], &mut out),
            Err(EmgError::NonFiniteSample {
                field: "activation",
                channel: 0,
                index: 1,
                ..
            })
        ));
        assert!(matches!(
            synth.synthesize(&[0.1, 1.2, 0.0, 0.3], &[], &mut out),
            Err(EmgError::Activation {
                channel: 1,
                index: 0,
                ..
            })
        ));
        let pulse = StimPulse {
            channel: 2,
            frame: 0,
            level: 0.5,
        };
        assert!(matches!(
            synth.synthesize(&[0.1, 0.2, 0.0, 0.3], &[pulse], &mut out),
            Err(EmgError::Pulse { index: 0, .. })
        ));
    }
}
