//! Recruitment calibration: from excitation u ∈ [0, 1] to pulse width.
//!
//! With surface electrodes and a fixed current, the force a pulse train evokes grows with
//! the pulse width between a threshold (no response below it) and a saturation width (no
//! further recruitment above it); between the two the recruitment curve is close enough to
//! monotone and, for control, is linearised (Riener, Quintern & Schmidt 1996, Biol. Cybern.
//! 74:185; Durfee & MacLean 1989). The calibration of each channel is therefore its current,
//! rate, threshold and saturation pulse widths, found per patient and session:
//!
//! pw(0) = 0 (off), pw(u) = pw_threshold + u · (pw_saturation − pw_threshold) for u > 0.
//!
//! The map is monotone (non-decreasing, and increasing on (0, 1]) and so is the charge
//! per pulse, which makes the charge a valid dose measure of u.

use super::{StimCommand, StimError, check_non_negative};

/// One channel's recruitment calibration.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ChannelRecruitment {
    /// Fixed pulse amplitude.
    pub current_ma: f64,
    /// Pulse width at which the muscle starts to respond (u → 0⁺).
    pub threshold_pulse_width_us: f64,
    /// Pulse width beyond which the response no longer grows (u = 1).
    pub saturation_pulse_width_us: f64,
    /// Fixed pulse rate.
    pub frequency_hz: f64,
}

impl Default for ChannelRecruitment {
    /// A placeholder within a RehaStim-class range (30 mA, 40–300 µs, 30 Hz); every patient
    /// needs their own calibration.
    fn default() -> Self {
        Self {
            current_ma: 30.0,
            threshold_pulse_width_us: 40.0,
            saturation_pulse_width_us: 300.0,
            frequency_hz: 30.0,
        }
    }
}

impl ChannelRecruitment {
    /// Checks that the current and rate are finite and > 0 and that
    /// 0 < threshold < saturation.
    pub fn validate(&self) -> Result<(), StimError> {
        check_non_negative("recruitment.current_ma", self.current_ma, true)?;
        check_non_negative("recruitment.frequency_hz", self.frequency_hz, true)?;
        check_non_negative(
            "recruitment.threshold_pulse_width_us",
            self.threshold_pulse_width_us,
            true,
        )?;
        if !(self.saturation_pulse_width_us.is_finite()
            && self.saturation_pulse_width_us > self.threshold_pulse_width_us)
        {
            return Err(StimError::Invalid {
                field: "recruitment.saturation_pulse_width_us",
                value: self.saturation_pulse_width_us,
                reason: "it must be finite and above threshold_pulse_width_us",
            });
        }
        Ok(())
    }

    /// The pulse width for excitation `u` on `channel` (the channel is only for the error).
    pub fn pulse_width_us(&self, channel: usize, u: f64) -> Result<f64, StimError> {
        if !(0.0..=1.0).contains(&u) {
            return Err(StimError::Excitation { channel, value: u });
        }
        Ok(if u == 0.0 {
            0.0
        } else {
            self.threshold_pulse_width_us
                + u * (self.saturation_pulse_width_us - self.threshold_pulse_width_us)
        })
    }
}

impl ChannelRecruitment {
    /// The inverse of [`Self::pulse_width_us`]: the excitation a command delivers on this
    /// channel. Off, or a width under threshold, recruits nothing; a width past
    /// saturation recruits no more than saturation. A current below the calibrated one
    /// (a lowered limit) recruits proportionally less: over the linear range the
    /// recruited fraction scales with the charge per pulse (Grill & Mortimer 1996's
    /// strength–duration relation, linearised).
    pub fn excitation(&self, command: &StimCommand) -> f64 {
        if command.is_off() || command.pulse_width_us < self.threshold_pulse_width_us {
            return 0.0;
        }
        let by_width = ((command.pulse_width_us - self.threshold_pulse_width_us)
            / (self.saturation_pulse_width_us - self.threshold_pulse_width_us))
            .clamp(0.0, 1.0);
        let by_current = (command.current_ma / self.current_ma).clamp(0.0, 1.0);
        by_width * by_current
    }
}

/// Recruitment calibrations of all channels of a stimulator.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Recruitment {
    channels: Vec<ChannelRecruitment>,
}

impl Default for Recruitment {
    /// Eight channels of [`ChannelRecruitment::default`].
    fn default() -> Self {
        Self {
            channels: vec![ChannelRecruitment::default(); 8],
        }
    }
}

impl Recruitment {
    /// Checks every channel's calibration.
    pub fn new(channels: Vec<ChannelRecruitment>) -> Result<Self, StimError> {
        if channels.is_empty() {
            return Err(StimError::Count {
                field: "recruitment.channels",
                found: 0,
                expected: 1,
            });
        }
        for channel in &channels {
            channel.validate()?;
        }
        Ok(Self { channels })
    }

    /// `channels` copies of one calibration.
    pub fn uniform(channel: ChannelRecruitment, channels: usize) -> Result<Self, StimError> {
        Self::new(vec![channel; channels])
    }

    /// `channels` channels of [`ChannelRecruitment::default`] (valid by construction).
    pub fn default_channels(channels: usize) -> Self {
        Self {
            channels: vec![ChannelRecruitment::default(); channels],
        }
    }

    /// The calibrations.
    pub fn channels(&self) -> &[ChannelRecruitment] {
        &self.channels
    }

    /// The command for excitation `u` on `channel` from `t_s` on. It has still to pass a
    /// [`SafetyLimiter`](super::SafetyLimiter).
    pub fn command(&self, channel: usize, u: f64, t_s: f64) -> Result<StimCommand, StimError> {
        let calibration = self.channels.get(channel).ok_or(StimError::Channel {
            field: "channel",
            channel,
            channels: self.channels.len(),
        })?;
        let pulse_width_us = calibration.pulse_width_us(channel, u)?;
        let command = StimCommand {
            channel,
            current_ma: calibration.current_ma,
            pulse_width_us,
            frequency_hz: calibration.frequency_hz,
            t_s,
        };
        command.validate()?;
        Ok(command)
    }

    /// One command per channel for the excitations `u` (one per channel).
    pub fn commands(&self, u: &[f64], t_s: f64) -> Result<Vec<StimCommand>, StimError> {
        if u.len() != self.channels.len() {
            return Err(StimError::Count {
                field: "u",
                found: u.len(),
                expected: self.channels.len(),
            });
        }
        u.iter()
            .enumerate()
            .map(|(channel, &u)| self.command(channel, u, t_s))
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn stim_recruitment_inverse_undoes_the_map() {
        let c = ChannelRecruitment::default();
        let r = Recruitment::new(vec![c]).unwrap();
        for u in [0.0, 1e-6, 0.25, 0.5, 1.0] {
            let cmd = r.command(0, u, 0.0).unwrap();
            assert!((c.excitation(&cmd) - u).abs() < 1e-12, "{u}");
        }
        let cmd = r.command(0, 0.8, 0.0).unwrap();
        let half_current = StimCommand {
            current_ma: c.current_ma / 2.0,
            ..cmd
        };
        assert!((c.excitation(&half_current) - 0.4).abs() < 1e-12);
        let short = StimCommand {
            pulse_width_us: 10.0,
            ..cmd
        };
        assert_eq!(c.excitation(&short), 0.0);
    }

    #[test]
    fn stim_recruitment_maps_u_to_pulse_width() {
        let r = Recruitment::default();
        assert_eq!(r.channels().len(), 8);
        let c = r.command(2, 0.0, 1.0).unwrap();
        assert!(c.is_off());
        assert_eq!(c.frequency_hz, 30.0);
        assert_eq!(r.command(2, 1.0, 1.0).unwrap().pulse_width_us, 300.0);
        assert_eq!(r.command(2, 0.5, 1.0).unwrap().pulse_width_us, 170.0);
        assert!((r.command(2, 1e-9, 1.0).unwrap().pulse_width_us - 40.0).abs() < 1e-6);
        let all = r.commands(&[0.1; 8], 0.5).unwrap();
        assert!(
            all.iter()
                .enumerate()
                .all(|(i, c)| c.channel == i && c.t_s == 0.5)
        );
    }

    #[test]
    fn stim_recruitment_rejects_bad_u_naming_the_channel() {
        let r = Recruitment::default();
        for u in [f64::NAN, -0.1, 1.1, f64::INFINITY] {
            match r.command(3, u, 0.0) {
                Err(StimError::Excitation { channel: 3, .. }) => {}
                other => panic!("{other:?}"),
            }
        }
        let err = r.command(3, 1.5, 0.0).unwrap_err();
        assert_eq!(
            err.to_string(),
            "`u` for channel 3 = 1.5 is invalid: it must be in [0, 1]"
        );
        assert!(matches!(
            r.command(8, 0.5, 0.0),
            Err(StimError::Channel {
                channel: 8,
                channels: 8,
                ..
            })
        ));
        assert!(matches!(
            r.commands(&[0.1; 7], 0.0),
            Err(StimError::Count {
                field: "u",
                found: 7,
                expected: 8
            })
        ));
        assert!(matches!(
            r.command(0, 0.5, f64::NAN),
            Err(StimError::Invalid {
                field: "command.t_s",
                ..
            })
        ));
    }

    #[test]
    fn stim_recruitment_rejects_bad_calibrations() {
        let d = ChannelRecruitment::default();
        let field = |c: ChannelRecruitment| match Recruitment::new(vec![c]) {
            Err(StimError::Invalid { field, .. }) => field,
            other => panic!("{other:?}"),
        };
        assert_eq!(
            field(ChannelRecruitment {
                current_ma: 0.0,
                ..d
            }),
            "recruitment.current_ma"
        );
        assert_eq!(
            field(ChannelRecruitment {
                frequency_hz: f64::NAN,
                ..d
            }),
            "recruitment.frequency_hz"
        );
        assert_eq!(
            field(ChannelRecruitment {
                threshold_pulse_width_us: -5.0,
                ..d
            }),
            "recruitment.threshold_pulse_width_us"
        );
        assert_eq!(
            field(ChannelRecruitment {
                saturation_pulse_width_us: 40.0,
                ..d
            }),
            "recruitment.saturation_pulse_width_us"
        );
        assert!(matches!(
            Recruitment::new(Vec::new()),
            Err(StimError::Count { .. })
        ));
    }

    fn calibration() -> impl Strategy<Value = ChannelRecruitment> {
        (1.0..130.0f64, 1.0..200.0f64, 1.0..300.0f64, 1.0..100.0f64).prop_map(
            |(current_ma, threshold, span, frequency_hz)| ChannelRecruitment {
                current_ma,
                threshold_pulse_width_us: threshold,
                saturation_pulse_width_us: threshold + span,
                frequency_hz,
            },
        )
    }

    proptest! {
        #[test]
        fn stim_dose_mapping_is_monotone(
            calibration in calibration(),
            u1 in 0.0..=1.0f64,
            u2 in 0.0..=1.0f64,
        ) {
            let r = Recruitment::new(vec![calibration]).unwrap();
            let (lo, hi) = if u1 <= u2 { (u1, u2) } else { (u2, u1) };
            let a = r.command(0, lo, 0.0).unwrap();
            let b = r.command(0, hi, 0.0).unwrap();
            prop_assert!(a.pulse_width_us <= b.pulse_width_us);
            prop_assert!(a.charge_uc() <= b.charge_uc());
            if hi - lo > 1e-9 {
                prop_assert!(a.pulse_width_us < b.pulse_width_us);
            }
            prop_assert!(b.pulse_width_us <= calibration.saturation_pulse_width_us);
            if hi > 0.0 {
                prop_assert!(b.pulse_width_us >= calibration.threshold_pulse_width_us);
            }
        }
    }
}
