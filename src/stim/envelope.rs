//! The stimulator envelope: what the deployment's stimulator can deliver at all. Every
//! per-patient limit and recruitment calibration must lie inside it; outside is an error
//! naming the field, never a silent clamp (a limit the device cannot honour is a
//! clinician's mistake to be told about, not one to be repaired).
//!
//! The default is a Hasomed RehaStim 2 (`../shared/reference/anchors.md`,
//! `sciencemode.md`): 0–130 mA, a pulse width of 0 or 20–500 µs, one main stimulation
//! interval of 8–1025 ms for all channels, that is 1000/1025 ≈ 0.98 Hz to 125 Hz.

use super::{ChannelRecruitment, SafetyLimits, StimError};

/// The stimulator's physical range.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct StimulatorEnvelope {
    /// Largest pulse amplitude the device delivers.
    pub max_current_ma: f64,
    /// Shortest pulse width other than 0 (off).
    pub min_pulse_width_us: f64,
    /// Longest pulse width.
    pub max_pulse_width_us: f64,
    /// Slowest and fastest pulse rate.
    pub min_frequency_hz: f64,
    pub max_frequency_hz: f64,
}

impl Default for StimulatorEnvelope {
    /// RehaStim 2 (module documentation).
    fn default() -> Self {
        StimulatorEnvelope {
            max_current_ma: 130.0,
            min_pulse_width_us: 20.0,
            max_pulse_width_us: 500.0,
            min_frequency_hz: 1000.0 / 1025.0,
            max_frequency_hz: 125.0,
        }
    }
}

fn outside(field: &'static str, value: f64, reason: &'static str) -> StimError {
    StimError::Invalid {
        field,
        value,
        reason,
    }
}

impl StimulatorEnvelope {
    /// The envelope itself is sane: finite, positive, ordered.
    pub fn validate(&self) -> Result<(), StimError> {
        super::check_non_negative("envelope.max_current_ma", self.max_current_ma, true)?;
        super::check_non_negative(
            "envelope.min_pulse_width_us",
            self.min_pulse_width_us,
            false,
        )?;
        if !(self.max_pulse_width_us.is_finite()
            && self.max_pulse_width_us > self.min_pulse_width_us)
        {
            return Err(outside(
                "envelope.max_pulse_width_us",
                self.max_pulse_width_us,
                "it must be finite and above min_pulse_width_us",
            ));
        }
        super::check_non_negative("envelope.min_frequency_hz", self.min_frequency_hz, true)?;
        if !(self.max_frequency_hz.is_finite() && self.max_frequency_hz >= self.min_frequency_hz) {
            return Err(outside(
                "envelope.max_frequency_hz",
                self.max_frequency_hz,
                "it must be finite and ≥ min_frequency_hz",
            ));
        }
        Ok(())
    }

    /// A patient's limits inside the envelope (after their own validation).
    pub fn check_limits(&self, limits: &SafetyLimits) -> Result<(), StimError> {
        limits.validate()?;
        if limits.max_current_ma > self.max_current_ma {
            return Err(outside(
                "limits.max_current_ma",
                limits.max_current_ma,
                "it is above the stimulator's largest current",
            ));
        }
        if limits.max_pulse_width_us > self.max_pulse_width_us {
            return Err(outside(
                "limits.max_pulse_width_us",
                limits.max_pulse_width_us,
                "it is above the stimulator's longest pulse width",
            ));
        }
        if limits.max_pulse_width_us < self.min_pulse_width_us {
            return Err(outside(
                "limits.max_pulse_width_us",
                limits.max_pulse_width_us,
                "it is below the stimulator's shortest pulse width, so nothing could be sent",
            ));
        }
        if limits.max_pulse_width_step_us > self.max_pulse_width_us {
            return Err(outside(
                "limits.max_pulse_width_step_us",
                limits.max_pulse_width_step_us,
                "it is above the stimulator's longest pulse width",
            ));
        }
        if limits.min_frequency_hz < self.min_frequency_hz {
            return Err(outside(
                "limits.min_frequency_hz",
                limits.min_frequency_hz,
                "it is below the stimulator's slowest rate",
            ));
        }
        if limits.max_frequency_hz > self.max_frequency_hz {
            return Err(outside(
                "limits.max_frequency_hz",
                limits.max_frequency_hz,
                "it is above the stimulator's fastest rate",
            ));
        }
        Ok(())
    }

    /// A channel's recruitment inside the patient's limits (and so inside the envelope):
    /// its current at most the patient's largest, its pulse widths between the device's
    /// shortest and the patient's longest, its rate in the patient's range.
    pub fn check_recruitment(
        &self,
        recruitment: &ChannelRecruitment,
        limits: &SafetyLimits,
    ) -> Result<(), StimError> {
        recruitment.validate()?;
        if recruitment.current_ma > limits.max_current_ma {
            return Err(outside(
                "recruitment.current_ma",
                recruitment.current_ma,
                "it is above the patient's largest current (safety_limits.max_current_ma)",
            ));
        }
        if recruitment.threshold_pulse_width_us < self.min_pulse_width_us {
            return Err(outside(
                "recruitment.threshold_pulse_width_us",
                recruitment.threshold_pulse_width_us,
                "it is below the stimulator's shortest pulse width",
            ));
        }
        if recruitment.saturation_pulse_width_us > limits.max_pulse_width_us {
            return Err(outside(
                "recruitment.saturation_pulse_width_us",
                recruitment.saturation_pulse_width_us,
                "it is above the patient's longest pulse width (safety_limits.max_pulse_width_us)",
            ));
        }
        if !(limits.min_frequency_hz..=limits.max_frequency_hz).contains(&recruitment.frequency_hz)
        {
            return Err(outside(
                "recruitment.frequency_hz",
                recruitment.frequency_hz,
                "it is outside the patient's rate range (safety_limits)",
            ));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn field(e: StimError) -> &'static str {
        match e {
            StimError::Invalid { field, .. } => field,
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn limits_outside_the_rehastim_envelope_name_their_field() {
        let env = StimulatorEnvelope::default();
        env.validate().unwrap();
        let d = SafetyLimits::default();
        env.check_limits(&d).unwrap();
        let cases = [
            (
                SafetyLimits {
                    max_current_ma: 1e6,
                    ..d
                },
                "limits.max_current_ma",
            ),
            (
                SafetyLimits {
                    max_pulse_width_us: 1e9,
                    ..d
                },
                "limits.max_pulse_width_us",
            ),
            (
                SafetyLimits {
                    max_pulse_width_us: 10.0,
                    ..d
                },
                "limits.max_pulse_width_us",
            ),
            (
                SafetyLimits {
                    max_frequency_hz: 1e9,
                    ..d
                },
                "limits.max_frequency_hz",
            ),
            (
                SafetyLimits {
                    min_frequency_hz: 0.5,
                    ..d
                },
                "limits.min_frequency_hz",
            ),
            (
                SafetyLimits {
                    max_pulse_width_step_us: 600.0,
                    ..d
                },
                "limits.max_pulse_width_step_us",
            ),
        ];
        for (limits, want) in cases {
            assert_eq!(field(env.check_limits(&limits).unwrap_err()), want);
        }
    }

    #[test]
    fn recruitment_beyond_the_patients_limits_names_its_field() {
        let env = StimulatorEnvelope::default();
        let limits = SafetyLimits {
            max_current_ma: 25.0,
            max_pulse_width_us: 250.0,
            ..SafetyLimits::default()
        };
        let ok = ChannelRecruitment {
            current_ma: 20.0,
            threshold_pulse_width_us: 40.0,
            saturation_pulse_width_us: 250.0,
            frequency_hz: 30.0,
        };
        env.check_recruitment(&ok, &limits).unwrap();
        let cases = [
            (
                ChannelRecruitment {
                    current_ma: 30.0,
                    ..ok
                },
                "recruitment.current_ma",
            ),
            (
                ChannelRecruitment {
                    saturation_pulse_width_us: 300.0,
                    ..ok
                },
                "recruitment.saturation_pulse_width_us",
            ),
            (
                ChannelRecruitment {
                    threshold_pulse_width_us: 5.0,
                    ..ok
                },
                "recruitment.threshold_pulse_width_us",
            ),
            (
                ChannelRecruitment {
                    frequency_hz: 60.0,
                    ..ok
                },
                "recruitment.frequency_hz",
            ),
        ];
        for (r, want) in cases {
            assert_eq!(field(env.check_recruitment(&r, &limits).unwrap_err()), want);
        }
    }
}
