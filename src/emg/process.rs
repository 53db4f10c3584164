//! Streaming EMG processing: from raw surface EMG, recorded during FES or not, to the
//! voluntary excitation of each channel's muscle.
//!
//! Per channel and per sample, with persistent state so that a signal may be fed in blocks
//! of any size (the result does not depend on the cut):
//!
//! 1. **Blanking.** For `blanking_ms` (default 25 ms) from each pulse the samples are not
//!    used, so the stimulation artefact, which can be a thousand times the EMG, never rings
//!    the filters (Frigo et al. 2000; some stimulators mute the amplifier instead, which
//!    is the same thing upstream). By default ([`Blanking::Skip`]) the filters skip the
//!    blanked samples, their state frozen, so they see the unblanked stretches joined end
//!    to end. [`Blanking::HoldZero`] runs them on zeros instead; but then every stretch
//!    starts from a filter state that has decayed, and a stretch shorter than the
//!    band-pass's settling time (8 ms of every 33 ms at 30 Hz with 25 ms blanking) lacks
//!    the band's low frequencies: the estimate comes out some 15 % low (a test shows both).
//! 2. **Band-pass** 20–450 Hz, Butterworth (4th order on each edge by default): the surface
//!    EMG band recommended by SENIAM and Merletti (1999), which also removes motion artefact
//!    and the DC offset.
//! 3. **M-wave suppression.** The M-wave is time-locked to the pulse, the voluntary EMG is
//!    not. The default [`MWaveFilter::Comb`] subtracts from each sample a template of the
//!    samples at the same delay after earlier pulses: with `comb_template_weight` α = 1 the
//!    previous pulse's, y = (x_k − x_k^prev)/√2, Frigo's comb; with α < 1 an exponential
//!    average over pulses, y = (x_k − T_k)·√((2 − α)/2), T_k ← T_k + α (x_k − T_k), which
//!    adds less noise at steady stimulation and follows a change of stimulation level more
//!    slowly. Either removes whatever repeats from pulse to pulse (the M-wave's tail beyond
//!    the blanking window and the filters' response to it) and keeps the power of the
//!    uncorrelated voluntary EMG. Frigo et al. (2000) found blanking plus a comb at the
//!    stimulation period the best of the methods they compared. Locking the comb to the
//!    pulses rather than to a fixed delay makes it exact for a period that is not a whole
//!    number of samples (30 Hz at 1925.926 Hz) and for irregular pulses. Samples further
//!    from the latest pulse than the previous inter-pulse interval, and all samples before
//!    the second pulse, pass unchanged. [`MWaveFilter::HighPass`] is the simpler
//!    alternative.
//! 4. **Full-wave rectification.**
//! 5. **Envelope**: a Butterworth low-pass (default 2nd order at 4 Hz), the usual linear
//!    envelope for slow force control (Merletti 1999). Blanked samples feed the envelope
//!    the mean rectified value of the unblanked samples before the pulse, not zeros, so the
//!    blanking duty cycle (75 % at 30 Hz with 25 ms blanking) does not scale the envelope.
//!    It does cost precision: the envelope then averages a quarter of the signal, and its
//!    noise roughly doubles; blank no longer than the artefact lasts.
//! 6. **Normalisation** by the channel's MVC envelope ([`calibrate_mvc`]), clamped below at
//!    0, giving the excitation estimate in [0, ~1].

use super::filter::{Butterworth, Pass};
use super::{EmgError, Pulse, check_fs, check_positive, check_pulses, frame_count};

/// What removes the residual M-wave after blanking.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum MWaveFilter {
    /// Nothing: blanking only.
    None,
    /// A comb locked to the stimulation pulses (Frigo et al. 2000).
    Comb,
    /// A Butterworth high-pass.
    HighPass {
        /// Corner frequency.
        cutoff_hz: f64,
        /// Order (even).
        order: usize,
    },
}

/// What the filters see during the blanking window.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Blanking {
    /// The filters skip the blanked samples: their state is frozen, so they see the
    /// unblanked stretches joined end to end.
    Skip,
    /// The filters run on zeros during the blanking window.
    HoldZero,
}

/// Options of [`EmgProcessor`] and [`calibrate_mvc`].
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ProcessorConfig {
    /// Time from each pulse during which the filter input is held at zero.
    pub blanking_ms: f64,
    /// What the filters see during blanking.
    pub blanking: Blanking,
    /// Lower edge of the band-pass.
    pub bandpass_low_hz: f64,
    /// Upper edge of the band-pass (below fs_hz / 2).
    pub bandpass_high_hz: f64,
    /// Butterworth order of each edge of the band-pass (even).
    pub bandpass_order: usize,
    /// The M-wave suppression stage.
    pub mwave_filter: MWaveFilter,
    /// Longest inter-pulse interval the comb filter stores.
    pub comb_max_period_ms: f64,
    /// Weight α ∈ (0, 1] of the latest pulse in the comb's template (1: Frigo's comb, the
    /// previous pulse only).
    pub comb_template_weight: f64,
    /// Corner of the envelope low-pass.
    pub envelope_cutoff_hz: f64,
    /// Butterworth order of the envelope low-pass (even).
    pub envelope_order: usize,
    /// Window over which [`calibrate_mvc`] averages the envelope (default 3 s, within the
    /// usual 3–5 s MVC hold; a shorter window's maximum overestimates the plateau more).
    pub mvc_window_s: f64,
}

impl Default for ProcessorConfig {
    fn default() -> Self {
        Self {
            blanking_ms: 25.0,
            blanking: Blanking::Skip,
            bandpass_low_hz: 20.0,
            bandpass_high_hz: 450.0,
            bandpass_order: 4,
            mwave_filter: MWaveFilter::Comb,
            comb_max_period_ms: 250.0,
            comb_template_weight: 1.0,
            envelope_cutoff_hz: 4.0,
            envelope_order: 2,
            mvc_window_s: 3.0,
        }
    }
}

impl ProcessorConfig {
    /// A conservative settling time of the pipeline from rest: three periods of the
    /// envelope corner plus three of the band-pass's lower corner. Estimates before it are
    /// start-up transients.
    pub fn settling_time_s(&self) -> f64 {
        3.0 / self.envelope_cutoff_hz + 3.0 / self.bandpass_low_hz
    }
}

/// Per-channel MVC envelopes (in the units of the input, normally mV), the divisors that
/// turn envelopes into excitations.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct MvcCalibration {
    envelope_mv: Vec<f64>,
}

impl MvcCalibration {
    /// Checks that every envelope is finite and > 0.
    pub fn new(envelope_mv: Vec<f64>) -> Result<Self, EmgError> {
        check_mvc(&envelope_mv)?;
        Ok(Self { envelope_mv })
    }

    /// The MVC envelope of each channel.
    pub fn envelope_mv(&self) -> &[f64] {
        &self.envelope_mv
    }

    /// The number of channels.
    pub fn channels(&self) -> usize {
        self.envelope_mv.len()
    }
}

fn check_mvc(envelope_mv: &[f64]) -> Result<(), EmgError> {
    if envelope_mv.is_empty() {
        return Err(EmgError::ChannelCount {
            field: "mvc",
            found: 0,
            expected: 1,
            reason: "at least one channel",
        });
    }
    for (channel, &value) in envelope_mv.iter().enumerate() {
        if !(value.is_finite() && value > 0.0) {
            return Err(EmgError::Mvc { channel, value });
        }
    }
    Ok(())
}

/// The pulse-locked comb filter of one channel: it subtracts a template of the samples at
/// the same delay after earlier pulses, an exponential average over pulses with weight
/// `alpha` (1: the previous pulse only, Frigo's comb).
#[derive(Debug, Clone)]
struct Comb {
    template: Vec<f64>,
    /// How far the template is valid: the length of the previous segment.
    valid: usize,
    /// Samples since the latest pulse.
    pos: usize,
    seen_pulse: bool,
    alpha: f64,
    /// Gain that keeps the power of uncorrelated input: √((2 − α) / 2).
    gain: f64,
}

impl Comb {
    fn new(capacity: usize, alpha: f64) -> Self {
        Self {
            template: vec![0.0; capacity],
            valid: 0,
            pos: 0,
            seen_pulse: false,
            alpha,
            gain: ((2.0 - alpha) / 2.0).sqrt(),
        }
    }

    fn pulse(&mut self) {
        self.valid = if self.seen_pulse {
            self.pos.min(self.template.len())
        } else {
            0
        };
        self.seen_pulse = true;
        self.pos = 0;
    }

    #[inline]
    fn run(&mut self, x: f64) -> f64 {
        let pos = self.pos;
        self.pos = pos.saturating_add(1);
        if pos < self.valid {
            let t = &mut self.template[pos];
            let y = (x - *t) * self.gain;
            *t += self.alpha * (x - *t);
            y
        } else {
            if let Some(t) = self.template.get_mut(pos) {
                *t = x;
            }
            x
        }
    }
}

#[derive(Debug, Clone)]
enum MWaveStage {
    None,
    Comb(Comb),
    HighPass(Butterworth),
}

/// The processing state of one channel.
#[derive(Debug, Clone)]
struct Channel {
    highpass: Butterworth,
    lowpass: Butterworth,
    mwave: MWaveStage,
    envelope: Butterworth,
    blank_left: usize,
    /// Sum and (decaying) count of the rectified unblanked samples since the last pulse.
    fill_sum: f64,
    fill_count: f64,
    /// The envelope input during blanking.
    fill: f64,
    inv_mvc: f64,
}

impl Channel {
    #[inline]
    fn step(&mut self, x: f64, pulse: bool, blank_len: usize, fill_cap: f64, skip: bool) -> f64 {
        if pulse {
            self.blank_left = blank_len;
            if self.fill_count > 0.0 {
                self.fill = self.fill_sum / self.fill_count;
            }
            self.fill_sum = 0.0;
            self.fill_count = 0.0;
            if let MWaveStage::Comb(comb) = &mut self.mwave {
                comb.pulse();
            }
        }
        let blanked = self.blank_left > 0;
        if blanked {
            self.blank_left -= 1;
        }
        let rectified = if blanked && skip {
            0.0
        } else {
            let input = if blanked { 0.0 } else { x };
            let band = self.lowpass.run(self.highpass.run(input));
            let clean = match &mut self.mwave {
                MWaveStage::None => band,
                MWaveStage::Comb(comb) => comb.run(band),
                MWaveStage::HighPass(hp) => hp.run(band),
            };
            clean.abs()
        };
        let envelope_in = if blanked {
            self.fill
        } else {
            self.fill_sum += rectified;
            self.fill_count += 1.0;
            if self.fill_count >= fill_cap {
                // Forget the older half: the fill stays a mean of the recent past.
                self.fill_sum *= 0.5;
                self.fill_count *= 0.5;
            }
            rectified
        };
        (self.envelope.run(envelope_in) * self.inv_mvc).max(0.0)
    }
}

/// Streaming multi-channel EMG processor; see the [module docs](self).
#[derive(Debug, Clone)]
pub struct EmgProcessor {
    config: ProcessorConfig,
    fs_hz: f64,
    blank_len: usize,
    fill_cap: f64,
    channels: Vec<Channel>,
    /// A copy of the fresh state, for [`EmgProcessor::reset`].
    initial: Vec<Channel>,
}

impl EmgProcessor {
    /// A processor whose outputs are envelopes divided by `mvc`'s (one channel per MVC
    /// envelope).
    pub fn new(
        config: ProcessorConfig,
        fs_hz: f64,
        mvc: &MvcCalibration,
    ) -> Result<Self, EmgError> {
        check_mvc(&mvc.envelope_mv)?;
        Self::build(config, fs_hz, &mvc.envelope_mv)
    }

    /// A processor without normalisation: its outputs are envelopes in the input's units.
    pub fn uncalibrated(
        config: ProcessorConfig,
        fs_hz: f64,
        channels: usize,
    ) -> Result<Self, EmgError> {
        if channels == 0 {
            return Err(EmgError::ChannelCount {
                field: "channels",
                found: 0,
                expected: 1,
                reason: "at least one channel",
            });
        }
        Self::build(config, fs_hz, &vec![1.0; channels])
    }

    fn build(config: ProcessorConfig, fs_hz: f64, mvc: &[f64]) -> Result<Self, EmgError> {
        check_fs(fs_hz)?;
        check_positive("blanking_ms", config.blanking_ms, true)?;
        check_positive("comb_max_period_ms", config.comb_max_period_ms, false)?;
        check_positive("mvc_window_s", config.mvc_window_s, false)?;
        let alpha = config.comb_template_weight;
        if !(alpha > 0.0 && alpha <= 1.0) {
            return Err(EmgError::Config {
                field: "comb_template_weight",
                value: alpha,
                reason: "it must be in (0, 1]",
            });
        }
        if config.bandpass_high_hz.is_nan() || config.bandpass_high_hz <= config.bandpass_low_hz {
            return Err(EmgError::Config {
                field: "bandpass_high_hz",
                value: config.bandpass_high_hz,
                reason: "it must be above bandpass_low_hz",
            });
        }
        let blank_len = (config.blanking_ms * 1e-3 * fs_hz).round();
        let comb_len = (config.comb_max_period_ms * 1e-3 * fs_hz).ceil();
        if blank_len > 1e7 || comb_len > 1e7 {
            return Err(EmgError::Config {
                field: if blank_len > 1e7 {
                    "blanking_ms"
                } else {
                    "comb_max_period_ms"
                },
                value: if blank_len > 1e7 {
                    config.blanking_ms
                } else {
                    config.comb_max_period_ms
                },
                reason: "it spans more than 10⁷ samples",
            });
        }
        let channel = |mvc: f64| -> Result<Channel, EmgError> {
            Ok(Channel {
                highpass: Butterworth::new(
                    Pass::High,
                    fs_hz,
                    config.bandpass_low_hz,
                    config.bandpass_order,
                    "bandpass_low_hz",
                    "bandpass_order",
                )?,
                lowpass: Butterworth::new(
                    Pass::Low,
                    fs_hz,
                    config.bandpass_high_hz,
                    config.bandpass_order,
                    "bandpass_high_hz",
                    "bandpass_order",
                )?,
                mwave: match config.mwave_filter {
                    MWaveFilter::None => MWaveStage::None,
                    MWaveFilter::Comb => {
                        MWaveStage::Comb(Comb::new(comb_len as usize, config.comb_template_weight))
                    }
                    MWaveFilter::HighPass { cutoff_hz, order } => {
                        MWaveStage::HighPass(Butterworth::new(
                            Pass::High,
                            fs_hz,
                            cutoff_hz,
                            order,
                            "mwave_filter.cutoff_hz",
                            "mwave_filter.order",
                        )?)
                    }
                },
                envelope: Butterworth::new(
                    Pass::Low,
                    fs_hz,
                    config.envelope_cutoff_hz,
                    config.envelope_order,
                    "envelope_cutoff_hz",
                    "envelope_order",
                )?,
                blank_left: 0,
                fill_sum: 0.0,
                fill_count: 0.0,
                fill: 0.0,
                inv_mvc: 1.0 / mvc,
            })
        };
        let channels = mvc
            .iter()
            .map(|&m| channel(m))
            .collect::<Result<Vec<_>, _>>()?;
        Ok(Self {
            fill_cap: comb_len.max(2.0),
            config,
            fs_hz,
            blank_len: blank_len as usize,
            initial: channels.clone(),
            channels,
        })
    }

    /// The sample rate.
    pub fn fs_hz(&self) -> f64 {
        self.fs_hz
    }

    /// The options.
    pub fn config(&self) -> &ProcessorConfig {
        &self.config
    }

    /// The number of channels.
    pub fn channels(&self) -> usize {
        self.channels.len()
    }

    /// Returns every filter to its initial state.
    pub fn reset(&mut self) {
        self.channels.clone_from(&self.initial);
    }

    /// Processes one block of interleaved frames. `pulses` (sorted by frame) mark where
    /// stimulation pulses fall; `out` receives the excitation estimates in the same layout.
    /// On error nothing is changed.
    pub fn process(
        &mut self,
        samples: &[f64],
        pulses: &[Pulse],
        out: &mut [f64],
    ) -> Result<(), EmgError> {
        let n = self.channels.len();
        let frames = frame_count("samples", samples.len(), n)?;
        if out.len() != samples.len() {
            return Err(EmgError::ChannelCount {
                field: "out",
                found: out.len(),
                expected: samples.len(),
                reason: "the same length as `samples`",
            });
        }
        if let Some(k) = samples.iter().position(|v| !v.is_finite()) {
            return Err(EmgError::NonFiniteSample {
                field: "samples",
                channel: k % n,
                index: k / n,
                value: samples[k],
            });
        }
        check_pulses(pulses, n, frames, |p| (p.channel, p.frame))?;

        let (blank_len, fill_cap) = (self.blank_len, self.fill_cap);
        let skip = self.config.blanking == Blanking::Skip;
        for (c, channel) in self.channels.iter_mut().enumerate() {
            let mut channel_pulses = pulses.iter().filter(|p| p.channel == c).map(|p| p.frame);
            let mut next = channel_pulses.next();
            for i in 0..frames {
                let mut pulse = false;
                while next == Some(i) {
                    pulse = true;
                    next = channel_pulses.next();
                }
                out[i * n + c] = channel.step(samples[i * n + c], pulse, blank_len, fill_cap, skip);
            }
        }
        Ok(())
    }

    /// Processes one frame (one sample per channel); `pulsed` lists the channels that
    /// receive a pulse at this sample.
    pub fn process_frame(
        &mut self,
        frame: &[f64],
        pulsed: &[usize],
        out: &mut [f64],
    ) -> Result<(), EmgError> {
        let n = self.channels.len();
        if frame.len() != n {
            return Err(EmgError::ChannelCount {
                field: "frame",
                found: frame.len(),
                expected: n,
                reason: "one sample per channel",
            });
        }
        if out.len() != n {
            return Err(EmgError::ChannelCount {
                field: "out",
                found: out.len(),
                expected: n,
                reason: "one value per channel",
            });
        }
        for (c, &value) in frame.iter().enumerate() {
            if !value.is_finite() {
                return Err(EmgError::NonFiniteSample {
                    field: "frame",
                    channel: c,
                    index: 0,
                    value,
                });
            }
        }
        if let Some(index) = pulsed.iter().position(|&c| c >= n) {
            return Err(EmgError::Pulse {
                index,
                reason: "its channel does not exist",
            });
        }
        let (blank_len, fill_cap) = (self.blank_len, self.fill_cap);
        let skip = self.config.blanking == Blanking::Skip;
        for (c, channel) in self.channels.iter_mut().enumerate() {
            out[c] = channel.step(frame[c], pulsed.contains(&c), blank_len, fill_cap, skip);
        }
        Ok(())
    }
}

/// The MVC envelope of each channel from a maximal-effort recording (interleaved frames,
/// normally without stimulation): the largest mean of the unnormalised envelope over any
/// `mvc_window_s` window after the settling time. The mean over a window, not the peak,
/// because the peak of a noisy envelope overestimates the plateau and would bias every
/// later excitation estimate low.
pub fn calibrate_mvc(
    config: &ProcessorConfig,
    fs_hz: f64,
    channels: usize,
    recording: &[f64],
    pulses: &[Pulse],
) -> Result<MvcCalibration, EmgError> {
    let mut processor = EmgProcessor::uncalibrated(config.clone(), fs_hz, channels)?;
    let frames = frame_count("recording", recording.len(), channels)?;
    let settle = (config.settling_time_s() * fs_hz).ceil() as usize;
    let window = ((config.mvc_window_s * fs_hz).round() as usize).max(1);
    let needed = settle.saturating_add(window);
    if frames < needed {
        return Err(EmgError::RecordingTooShort { frames, needed });
    }
    let mut envelope = vec![0.0; recording.len()];
    processor.process(recording, pulses, &mut envelope)?;
    let mut mvc = Vec::with_capacity(channels);
    for c in 0..channels {
        let value = |i: usize| envelope[i * channels + c];
        let mut sum: f64 = (settle..settle + window).map(value).sum();
        let mut best = sum;
        for i in settle + window..frames {
            sum += value(i) - value(i - window);
            best = best.max(sum);
        }
        mvc.push(best / window as f64);
    }
    MvcCalibration::new(mvc)
}
