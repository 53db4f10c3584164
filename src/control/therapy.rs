//! The demo's virtual patient as plug-ins of the one treatment loop (issue 5, issue 19;
//! thesis §6.3): their intent, and the electrodes that record their surface EMG.
//!
//! At each control update the patient's intent is what a healthy controller (the static
//! controller on the unimpaired arm's identified model) would send for the same goal
//! ([`HealthyIntent`]); the [`VirtualPatient`] degrades it ([`crate::physio`]). The EMG of
//! each stimulation channel is synthesised from the patient's own excitation of its
//! muscles, with an artefact and an M-wave after every stimulation pulse of the commands
//! the limiter passed ([`VirtualEmg`]); the loop processes it into û_vol like a streamed
//! one. The stimulation policies (the EMG-influenced layer and the two baselines of
//! issue 5) are the loop's [`Stimulation`](super::treatment::Stimulation).

use super::statics::{ArmKnowledge, ControlError, ControllerSettings, StaticController, invalid};
use super::treatment::{EmgFrontEnd, EmgSensor, IntentContext, IntentSource, StepContext};
use crate::emg::{EmgSynthesizer, ProcessorConfig, Pulse, StimPulse, SynthConfig};

/// EMG acquisition of the patient in the loop.
#[derive(Debug, Clone, PartialEq)]
pub struct EmgSettings {
    pub fs_hz: f64,
    /// RMS of each channel's EMG at full voluntary excitation (mV).
    pub mvc_rms_mv: f64,
    pub processor: ProcessorConfig,
    pub seed: u64,
}

impl Default for EmgSettings {
    fn default() -> Self {
        EmgSettings {
            fs_hz: 2000.0,
            mvc_rms_mv: 0.5,
            processor: ProcessorConfig::default(),
            seed: 11,
        }
    }
}

fn emg_error(e: crate::emg::EmgError) -> ControlError {
    invalid("emg", e.to_string())
}

/// The intent of a patient who makes the effort of the task: the healthy arm's
/// feedforward for the goal (p̂ and R̂ at q_d, no wrist feedback; the loop's controller
/// closes the loop, and two integrators on the same wrist error would fight).
pub struct HealthyIntent<'k> {
    healthy: StaticController<'k>,
    intent: Vec<f64>,
}

impl<'k> HealthyIntent<'k> {
    /// `healthy` is the unimpaired arm's identified model, over the groups the patient
    /// moves voluntarily (which may be more than the stimulated ones); its intent is per
    /// plant element.
    pub fn new(healthy: &'k ArmKnowledge) -> Result<Self, ControlError> {
        Ok(HealthyIntent {
            healthy: StaticController::new(healthy, ControllerSettings::feedforward())?,
            intent: vec![0.0; healthy.ngroups()],
        })
    }
}

impl IntentSource for HealthyIntent<'_> {
    fn intent(&mut self, cx: &IntentContext<'_>, out: &mut [f64]) -> Result<(), ControlError> {
        let u = self.healthy.update(cx.plant, cx.q_rad, cx.goal, cx.dt_s)?;
        self.intent.copy_from_slice(&u.u);
        self.healthy
            .knowledge()
            .element_excitations(&self.intent, out);
        Ok(())
    }
}

/// One surface electrode per stimulation group on a [`crate::physio::VirtualPatient`]:
/// it records the mean own excitation of the group's muscles (intent and reflexes, not
/// the stimulation), plus the artefact and M-wave of each stimulation pulse delivered at
/// the passed command's rate.
pub struct VirtualEmg {
    synth: EmgSynthesizer,
    fs_hz: f64,
    frame_debt: f64,
    /// Per channel, the time of the next pulse (s); `None` while off.
    next_pulse_s: Vec<Option<f64>>,
    samples: Vec<f64>,
    pulses: Vec<Pulse>,
    activation: Vec<f64>,
    level: Vec<f64>,
    stim: Vec<StimPulse>,
    frame_out: Vec<f64>,
}

impl VirtualEmg {
    /// The electrodes of `groups` channels and the loop's front end for them: its MVC
    /// calibration is a healthy synthetic contraction (activation 1 for 4 s) measured as
    /// a clinic would, with the same processor.
    pub fn new(
        settings: &EmgSettings,
        groups: usize,
    ) -> Result<(VirtualEmg, EmgFrontEnd), ControlError> {
        let rms = vec![settings.mvc_rms_mv; groups];
        let synth =
            EmgSynthesizer::new(SynthConfig::default(), settings.fs_hz, &rms, settings.seed)
                .map_err(emg_error)?;
        let mut calib = EmgSynthesizer::new(
            SynthConfig::default(),
            settings.fs_hz,
            &rms,
            settings.seed ^ 0xA5A5,
        )
        .map_err(emg_error)?;
        let frames = (4.0 * settings.fs_hz) as usize;
        let mut record = vec![0.0; frames * groups];
        calib
            .synthesize(&vec![1.0; frames * groups], &[], &mut record)
            .map_err(emg_error)?;
        let mvc =
            crate::emg::calibrate_mvc(&settings.processor, settings.fs_hz, groups, &record, &[])
                .map_err(emg_error)?;
        let front = EmgFrontEnd {
            fs_hz: settings.fs_hz,
            channel_groups: (0..groups).map(Some).collect(),
            processor: settings.processor.clone(),
            mvc,
        };
        Ok((
            VirtualEmg {
                synth,
                fs_hz: settings.fs_hz,
                frame_debt: 0.0,
                next_pulse_s: vec![None; groups],
                samples: Vec::new(),
                pulses: Vec::new(),
                activation: Vec::new(),
                level: vec![0.0; groups],
                stim: Vec::new(),
                frame_out: Vec::new(),
            },
            front,
        ))
    }
}

impl EmgSensor for VirtualEmg {
    fn after_step(&mut self, cx: &StepContext<'_>) -> Result<(), ControlError> {
        // EMG frames in this plant step, carrying the fraction to the next.
        self.frame_debt += cx.h_s * self.fs_hz;
        let frames = self.frame_debt.floor() as usize;
        self.frame_debt -= frames as f64;
        if frames == 0 {
            return Ok(());
        }
        let m = self.level.len();
        match cx.patient {
            Some(p) => {
                let own: Vec<f64> = p.own_excitation().collect();
                for (level, els) in self.level.iter_mut().zip(cx.group_elements) {
                    *level = if els.is_empty() {
                        0.0
                    } else {
                        els.iter().map(|&e| own[e]).sum::<f64>() / els.len() as f64
                    };
                }
            }
            None => self.level.fill(0.0),
        }
        self.activation.clear();
        for _ in 0..frames {
            self.activation.extend_from_slice(&self.level);
        }
        // The pulses of the passed commands in this step, at their own rate.
        self.stim.clear();
        let base = self.samples.len() / m;
        let t_end = cx.t_s + cx.h_s;
        for (channel, next) in self.next_pulse_s.iter_mut().enumerate() {
            let Some(command) = cx.commands.get(channel).filter(|c| !c.is_off()) else {
                *next = None;
                continue;
            };
            let due = next.get_or_insert(cx.t_s);
            while *due < t_end {
                let frame = (((*due - cx.t_s) / cx.h_s) * frames as f64) as usize;
                let frame = frame.min(frames - 1);
                self.stim.push(StimPulse {
                    channel,
                    frame,
                    level: cx.u_applied.get(channel).copied().unwrap_or(0.0),
                });
                self.pulses.push(Pulse {
                    channel,
                    frame: base + frame,
                });
                *due += 1.0 / command.frequency_hz;
            }
        }
        // The synthesiser and the processor take pulses in time order.
        self.stim.sort_by_key(|p| p.frame);
        self.frame_out.resize(frames * m, 0.0);
        self.synth
            .synthesize(&self.activation, &self.stim, &mut self.frame_out)
            .map_err(emg_error)?;
        self.samples.extend_from_slice(&self.frame_out);
        Ok(())
    }

    fn take(&mut self, samples: &mut Vec<f64>, pulses: &mut Vec<Pulse>) {
        self.pulses.sort_by_key(|p| p.frame);
        samples.extend_from_slice(&self.samples);
        pulses.extend_from_slice(&self.pulses);
        self.samples.clear();
        self.pulses.clear();
    }
}
