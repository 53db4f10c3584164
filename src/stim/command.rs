//! One channel's stimulation command and the charge it delivers.

use super::{StimError, check_non_negative};

/// Stimulation of one channel from `t_s` on: rectangular pulses (biphasic on most
/// stimulators; the values are those of one phase) of `current_ma` and `pulse_width_us` at
/// `frequency_hz`. A pulse width or current of zero is "off".
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StimCommand {
    /// Stimulator channel, from 0.
    pub channel: usize,
    /// Pulse amplitude.
    pub current_ma: f64,
    /// Pulse width (of one phase).
    pub pulse_width_us: f64,
    /// Pulse rate.
    pub frequency_hz: f64,
    /// Time from which the command applies.
    pub t_s: f64,
}

impl StimCommand {
    /// No stimulation on `channel` from `t_s` on (the rate is kept so that a stimulator with
    /// one global rate is not disturbed).
    pub fn off(channel: usize, frequency_hz: f64, t_s: f64) -> Self {
        Self {
            channel,
            current_ma: 0.0,
            pulse_width_us: 0.0,
            frequency_hz,
            t_s,
        }
    }

    /// Whether the command delivers no charge.
    pub fn is_off(&self) -> bool {
        self.current_ma == 0.0 || self.pulse_width_us == 0.0
    }

    /// Charge per pulse (one phase), µC.
    pub fn charge_uc(&self) -> f64 {
        pulse_charge_uc(self.current_ma, self.pulse_width_us)
    }

    /// Charge per second (one phase of every pulse), µC/s: the dose rate.
    pub fn charge_rate_uc_per_s(&self) -> f64 {
        self.charge_uc() * self.frequency_hz
    }

    /// Checks that every field is finite and ≥ 0 (the time may be any finite value).
    pub fn validate(&self) -> Result<(), StimError> {
        check_non_negative("command.current_ma", self.current_ma, false)?;
        check_non_negative("command.pulse_width_us", self.pulse_width_us, false)?;
        check_non_negative("command.frequency_hz", self.frequency_hz, false)?;
        if !self.t_s.is_finite() {
            return Err(StimError::Invalid {
                field: "command.t_s",
                value: self.t_s,
                reason: "it must be finite",
            });
        }
        Ok(())
    }
}

/// Charge of one rectangular pulse phase: µC = mA · µs / 1000.
pub fn pulse_charge_uc(current_ma: f64, pulse_width_us: f64) -> f64 {
    current_ma * pulse_width_us * 1e-3
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stim_charge_per_pulse() {
        assert_eq!(pulse_charge_uc(50.0, 200.0), 10.0);
        let c = StimCommand {
            channel: 0,
            current_ma: 40.0,
            pulse_width_us: 250.0,
            frequency_hz: 30.0,
            t_s: 0.0,
        };
        assert_eq!(c.charge_uc(), 10.0);
        assert_eq!(c.charge_rate_uc_per_s(), 300.0);
        assert!(!c.is_off());
        assert!(StimCommand::off(3, 30.0, 1.0).is_off());
        assert_eq!(StimCommand::off(3, 30.0, 1.0).charge_uc(), 0.0);
    }

    #[test]
    fn stim_command_validation_names_the_field() {
        let good = StimCommand {
            channel: 0,
            current_ma: 40.0,
            pulse_width_us: 250.0,
            frequency_hz: 30.0,
            t_s: 0.0,
        };
        assert_eq!(good.validate(), Ok(()));
        let field = |c: StimCommand| match c.validate() {
            Err(StimError::Invalid { field, .. }) => field,
            other => panic!("{other:?}"),
        };
        assert_eq!(
            field(StimCommand {
                current_ma: f64::NAN,
                ..good
            }),
            "command.current_ma"
        );
        assert_eq!(
            field(StimCommand {
                pulse_width_us: -1.0,
                ..good
            }),
            "command.pulse_width_us"
        );
        assert_eq!(
            field(StimCommand {
                frequency_hz: f64::INFINITY,
                ..good
            }),
            "command.frequency_hz"
        );
        assert_eq!(
            field(StimCommand {
                t_s: f64::NAN,
                ..good
            }),
            "command.t_s"
        );
    }
}
