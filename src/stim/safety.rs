//! Per-patient stimulation safety limits, enforced in one place.
//!
//! Every command, whatever produced it (the controller, a recruitment test, a clinician's
//! manual setting), passes [`SafetyLimiter::limit`] before it may reach a stimulator. The
//! limiter clamps the current and the pulse width to their largest allowed values, moves
//! the pulse width by at most `max_pulse_width_step_us` from the channel's last passed
//! command (so that neither a controller's jump nor a sudden release jerks the arm), and
//! clamps the rate into the allowed range. A command that cannot be interpreted (NaN,
//! negative, unknown channel, going back in time) is an error and passes nothing. The
//! limiter never passes a command outside the limits (a property test checks this over
//! random limits and commands).
//!
//! Only switching off bypasses the rate limit, since no stimulation is always safe: a
//! command with zero current is off at once (its width becomes 0, and stimulation ramps up
//! from 0 again), and [`SafetyLimiter::stop`] switches every channel off, the emergency
//! stop. [`SafetyLimiter::ramp_to_zero`] brings every channel down within the rate limit,
//! the orderly end of a session; a width of 0 at non-zero current is also reached only
//! within the rate limit.

use super::{StimCommand, StimError, check_non_negative};

/// A patient's stimulation limits. The defaults are a RehaStim-2-class device's range for
/// current and pulse width (130 mA, 500 µs), a pulse-width change of at most 50 µs per
/// update (0 to 500 µs in 10 updates, a third of a second at 30 Hz) and pulse rates of
/// 10–50 Hz (upper-limb FES uses 10–40 Hz). A clinician sets tighter ones per patient.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SafetyLimits {
    /// Number of stimulator channels.
    pub channels: usize,
    /// Largest pulse amplitude.
    pub max_current_ma: f64,
    /// Largest pulse width.
    pub max_pulse_width_us: f64,
    /// Largest change of a channel's pulse width from one command to the next.
    pub max_pulse_width_step_us: f64,
    /// Lowest pulse rate.
    pub min_frequency_hz: f64,
    /// Highest pulse rate.
    pub max_frequency_hz: f64,
}

impl Default for SafetyLimits {
    fn default() -> Self {
        Self {
            channels: 8,
            max_current_ma: 130.0,
            max_pulse_width_us: 500.0,
            max_pulse_width_step_us: 50.0,
            min_frequency_hz: 10.0,
            max_frequency_hz: 50.0,
        }
    }
}

impl SafetyLimits {
    /// Checks that every limit is finite and > 0 and that the rate range is not empty.
    pub fn validate(&self) -> Result<(), StimError> {
        if self.channels == 0 {
            return Err(StimError::Invalid {
                field: "limits.channels",
                value: 0.0,
                reason: "there must be at least one channel",
            });
        }
        check_non_negative("limits.max_current_ma", self.max_current_ma, true)?;
        check_non_negative("limits.max_pulse_width_us", self.max_pulse_width_us, true)?;
        check_non_negative(
            "limits.max_pulse_width_step_us",
            self.max_pulse_width_step_us,
            true,
        )?;
        check_non_negative("limits.min_frequency_hz", self.min_frequency_hz, true)?;
        if !(self.max_frequency_hz.is_finite() && self.max_frequency_hz >= self.min_frequency_hz) {
            return Err(StimError::Invalid {
                field: "limits.max_frequency_hz",
                value: self.max_frequency_hz,
                reason: "it must be finite and ≥ min_frequency_hz",
            });
        }
        Ok(())
    }

    /// Whether `command` is within these limits, given the channel's previous pulse width
    /// (0 if it has none). A command with zero current must have zero width (it is off,
    /// and off is always admitted); any other moves the width by at most the step.
    pub fn admits(&self, command: &StimCommand, previous_pulse_width_us: f64) -> bool {
        // The slew counts from the previous width, or from the largest allowed one when the
        // limits were lowered below it (`SafetyLimiter::set_limits`).
        let from = previous_pulse_width_us.min(self.max_pulse_width_us);
        let width_ok = if command.current_ma == 0.0 {
            command.pulse_width_us == 0.0
        } else {
            (0.0..=self.max_pulse_width_us).contains(&command.pulse_width_us)
                && (command.pulse_width_us - from).abs() <= self.max_pulse_width_step_us
        };
        command.channel < self.channels
            && (0.0..=self.max_current_ma).contains(&command.current_ma)
            && width_ok
            && (self.min_frequency_hz..=self.max_frequency_hz).contains(&command.frequency_hz)
            && command.t_s.is_finite()
    }
}

/// Which limits a passed command was clamped by.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct Clamped {
    /// The current was above `max_current_ma`.
    pub current: bool,
    /// The pulse width was above `max_pulse_width_us`.
    pub pulse_width: bool,
    /// The pulse width moved by more than `max_pulse_width_step_us`.
    pub pulse_width_step: bool,
    /// The rate was outside the allowed range.
    pub frequency: bool,
}

impl Clamped {
    /// Whether any limit acted.
    pub fn any(&self) -> bool {
        self.current || self.pulse_width || self.pulse_width_step || self.frequency
    }
}

/// A command as passed by the limiter, with what was asked for.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct LimitedCommand {
    /// What may be sent to the stimulator.
    pub command: StimCommand,
    /// What was asked for.
    pub requested: StimCommand,
    /// Which limits acted.
    pub clamped: Clamped,
}

/// The one gate between commands and a stimulator; see the [module docs](self).
#[derive(Debug, Clone, PartialEq)]
pub struct SafetyLimiter {
    limits: SafetyLimits,
    /// The last command passed on each channel.
    last: Vec<Option<StimCommand>>,
}

/// Ramps longer than this many updates are refused (a step far too small for the range).
const MAX_RAMP_UPDATES: f64 = 100_000.0;

impl SafetyLimiter {
    /// A limiter with no command passed yet (every channel off).
    pub fn new(limits: SafetyLimits) -> Result<Self, StimError> {
        limits.validate()?;
        Ok(Self {
            last: vec![None; limits.channels],
            limits,
        })
    }

    /// The limits.
    pub fn limits(&self) -> &SafetyLimits {
        &self.limits
    }

    /// New limits for the same channels (a clinician's change mid-session), keeping each
    /// channel's last command: a lowered limit binds from the next command on, a raised
    /// one is reached within the pulse-width step from where the channel is. On error
    /// nothing changes.
    pub fn set_limits(&mut self, limits: SafetyLimits) -> Result<(), StimError> {
        limits.validate()?;
        if limits.channels != self.limits.channels {
            return Err(StimError::Count {
                field: "limits.channels",
                found: limits.channels,
                expected: self.limits.channels,
            });
        }
        self.limits = limits;
        Ok(())
    }

    /// The last command passed on `channel`, if any.
    pub fn last(&self, channel: usize) -> Option<&StimCommand> {
        self.last.get(channel).and_then(Option::as_ref)
    }

    /// The pulse width the channel is at (0 if it has had no command).
    fn last_pulse_width_us(&self, channel: usize) -> f64 {
        self.last(channel).map_or(0.0, |c| c.pulse_width_us)
    }

    /// Passes `command` within the limits, or refuses it if it cannot be interpreted.
    pub fn limit(&mut self, command: StimCommand) -> Result<LimitedCommand, StimError> {
        command.validate()?;
        let channels = self.limits.channels;
        let slot = self.last.get(command.channel).ok_or(StimError::Channel {
            field: "command.channel",
            channel: command.channel,
            channels,
        })?;
        if let Some(last) = slot {
            if command.t_s < last.t_s {
                return Err(StimError::TimeWentBack {
                    channel: command.channel,
                    t_s: command.t_s,
                    last_t_s: last.t_s,
                });
            }
        }
        let limits = &self.limits;
        let previous = self.last_pulse_width_us(command.channel);
        let mut clamped = Clamped::default();

        let mut current_ma = command.current_ma;
        if current_ma > limits.max_current_ma {
            current_ma = limits.max_current_ma;
            clamped.current = true;
        }
        let mut pulse_width_us = command.pulse_width_us;
        if current_ma == 0.0 {
            // Zero current is off, whatever the width, and switching off is always allowed;
            // the width then ramps up again from 0.
            pulse_width_us = 0.0;
        } else {
            if pulse_width_us > limits.max_pulse_width_us {
                pulse_width_us = limits.max_pulse_width_us;
                clamped.pulse_width = true;
            }
            // Slew from the last width, or from the largest allowed one when the limits
            // were lowered below it (a lowered limit binds at once: less is always safe).
            let from = previous.min(limits.max_pulse_width_us);
            let (low, high) = step_bounds(from, limits.max_pulse_width_step_us);
            let high = high.min(limits.max_pulse_width_us);
            if pulse_width_us > high {
                pulse_width_us = high;
                clamped.pulse_width_step = true;
            } else if pulse_width_us < low {
                pulse_width_us = low;
                clamped.pulse_width_step = true;
            }
        }
        let frequency_hz = command
            .frequency_hz
            .clamp(limits.min_frequency_hz, limits.max_frequency_hz);
        clamped.frequency = frequency_hz != command.frequency_hz;

        let passed = StimCommand {
            channel: command.channel,
            current_ma,
            pulse_width_us,
            frequency_hz,
            t_s: command.t_s,
        };
        debug_assert!(limits.admits(&passed, previous));
        self.last[command.channel] = Some(passed);
        Ok(LimitedCommand {
            command: passed,
            requested: command,
            clamped,
        })
    }

    /// Passes a set of commands (one update) in order; on error none of them is passed.
    pub fn limit_all(
        &mut self,
        commands: &[StimCommand],
    ) -> Result<Vec<LimitedCommand>, StimError> {
        let mut trial = self.clone();
        let passed = commands
            .iter()
            .map(|&c| trial.limit(c))
            .collect::<Result<Vec<_>, _>>()?;
        *self = trial;
        Ok(passed)
    }

    /// The orderly end of stimulation: updates `update_period_s` apart from `t_s` on, each
    /// with one command per channel, lowering every pulse width by the largest allowed step
    /// until the last update, in which every channel is off. All pass the limiter.
    pub fn ramp_to_zero(
        &mut self,
        t_s: f64,
        update_period_s: f64,
    ) -> Result<Vec<StimCommand>, StimError> {
        check_non_negative("update_period_s", update_period_s, true)?;
        if !t_s.is_finite() {
            return Err(StimError::Invalid {
                field: "t_s",
                value: t_s,
                reason: "it must be finite",
            });
        }
        let step = self.limits.max_pulse_width_step_us;
        let highest = (0..self.limits.channels)
            .map(|c| self.last_pulse_width_us(c))
            .fold(0.0, f64::max);
        let updates = (highest / step).ceil().max(1.0);
        if updates > MAX_RAMP_UPDATES {
            return Err(StimError::Invalid {
                field: "limits.max_pulse_width_step_us",
                value: step,
                reason: "a ramp to zero would take more than 100000 updates",
            });
        }
        let mut trial = self.clone();
        let mut out = Vec::new();
        for k in 0..updates as usize {
            let t = t_s + k as f64 * update_period_s;
            let last_update = k + 1 == updates as usize;
            for channel in 0..trial.limits.channels {
                let previous = trial.last(channel).copied();
                let command = match previous {
                    Some(p) if !last_update && p.pulse_width_us > step => StimCommand {
                        pulse_width_us: p.pulse_width_us - step,
                        t_s: t,
                        ..p
                    },
                    Some(p) => StimCommand::off(channel, p.frequency_hz, t),
                    None => StimCommand::off(channel, trial.limits.min_frequency_hz, t),
                };
                out.push(trial.limit(command)?.command);
            }
        }
        *self = trial;
        Ok(out)
    }

    /// The emergency stop: every channel off at once (the one change that may exceed the
    /// rate limit, since zero stimulation is always safe). A command time before a channel's
    /// last one, or not finite, is replaced by that channel's last time.
    pub fn stop(&mut self, t_s: f64) -> Vec<StimCommand> {
        let mut out = Vec::with_capacity(self.limits.channels);
        for channel in 0..self.limits.channels {
            let (last_t, frequency_hz) = self
                .last(channel)
                .map_or((f64::NEG_INFINITY, self.limits.min_frequency_hz), |c| {
                    (c.t_s, c.frequency_hz)
                });
            let t = if t_s.is_finite() && t_s >= last_t {
                t_s
            } else if last_t.is_finite() {
                last_t
            } else {
                0.0
            };
            let off = StimCommand::off(channel, frequency_hz, t);
            self.last[channel] = Some(off);
            out.push(off);
        }
        out
    }
}

/// The interval [low, high] of pulse widths within `step` of `previous`, rounded inwards
/// so that |pw − previous| ≤ step holds exactly in floating point, and low ≥ 0.
fn step_bounds(previous: f64, step: f64) -> (f64, f64) {
    let mut high = previous + step;
    while high - previous > step {
        high = next_toward_zero(high);
    }
    let mut low = (previous - step).max(0.0);
    while previous - low > step {
        low = next_away_from_zero(low);
    }
    (low, high)
}

/// The next float toward zero from a positive finite `x`.
fn next_toward_zero(x: f64) -> f64 {
    f64::from_bits(x.to_bits() - 1)
}

/// The next float away from zero from a non-negative finite `x`.
fn next_away_from_zero(x: f64) -> f64 {
    f64::from_bits(x.to_bits() + 1)
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn command(channel: usize, current_ma: f64, pulse_width_us: f64, t_s: f64) -> StimCommand {
        StimCommand {
            channel,
            current_ma,
            pulse_width_us,
            frequency_hz: 30.0,
            t_s,
        }
    }

    #[test]
    fn stim_limiter_clamps_and_rate_limits() {
        let mut limiter = SafetyLimiter::new(SafetyLimits::default()).unwrap();
        let a = limiter.limit(command(0, 200.0, 300.0, 0.0)).unwrap();
        assert_eq!(a.command.current_ma, 130.0);
        assert_eq!(a.command.pulse_width_us, 50.0);
        assert!(a.clamped.current && a.clamped.pulse_width_step && !a.clamped.frequency);
        let widths: Vec<f64> = (1..12)
            .map(|k| {
                limiter
                    .limit(command(0, 50.0, 900.0, k as f64 / 30.0))
                    .unwrap()
                    .command
                    .pulse_width_us
            })
            .collect();
        assert_eq!(
            widths,
            [
                100.0, 150.0, 200.0, 250.0, 300.0, 350.0, 400.0, 450.0, 500.0, 500.0, 500.0
            ]
        );
        // Down is rate-limited too; zero current is off and resets the width.
        let down = limiter.limit(command(0, 50.0, 0.0, 1.0)).unwrap();
        assert_eq!(down.command.pulse_width_us, 450.0);
        let off = limiter.limit(command(0, 0.0, 450.0, 1.1)).unwrap();
        assert!(off.command.is_off() && off.command.pulse_width_us == 0.0);
        let on = limiter.limit(command(0, 50.0, 450.0, 1.2)).unwrap();
        assert_eq!(on.command.pulse_width_us, 50.0);
        // Rates are clamped into the range; channels are independent.
        let slow = limiter
            .limit(StimCommand {
                frequency_hz: 2.0,
                ..command(1, 20.0, 40.0, 0.0)
            })
            .unwrap();
        assert_eq!(slow.command.frequency_hz, 10.0);
        assert!(slow.clamped.frequency && !slow.clamped.pulse_width_step);
    }

    #[test]
    fn stim_limiter_refuses_what_it_cannot_interpret() {
        let mut limiter = SafetyLimiter::new(SafetyLimits::default()).unwrap();
        limiter.limit(command(0, 20.0, 40.0, 1.0)).unwrap();
        let before = limiter.clone();
        assert!(matches!(
            limiter.limit(command(8, 20.0, 40.0, 1.0)),
            Err(StimError::Channel {
                field: "command.channel",
                channel: 8,
                channels: 8
            })
        ));
        assert!(matches!(
            limiter.limit(command(0, f64::NAN, 40.0, 2.0)),
            Err(StimError::Invalid {
                field: "command.current_ma",
                ..
            })
        ));
        assert!(matches!(
            limiter.limit(command(0, 20.0, -40.0, 2.0)),
            Err(StimError::Invalid {
                field: "command.pulse_width_us",
                ..
            })
        ));
        assert!(matches!(
            limiter.limit(command(0, 20.0, 40.0, 0.5)),
            Err(StimError::TimeWentBack { channel: 0, .. })
        ));
        // A batch with one bad command passes none.
        assert!(
            limiter
                .limit_all(&[command(1, 20.0, 40.0, 2.0), command(2, 20.0, f64::NAN, 2.0)])
                .is_err()
        );
        assert_eq!(limiter, before);
    }

    #[test]
    fn stim_limits_validation_names_the_field() {
        let d = SafetyLimits::default;
        let field = |l: SafetyLimits| match SafetyLimiter::new(l) {
            Err(StimError::Invalid { field, .. }) => field,
            other => panic!("{other:?}"),
        };
        assert_eq!(
            field(SafetyLimits { channels: 0, ..d() }),
            "limits.channels"
        );
        assert_eq!(
            field(SafetyLimits {
                max_current_ma: f64::NAN,
                ..d()
            }),
            "limits.max_current_ma"
        );
        assert_eq!(
            field(SafetyLimits {
                max_pulse_width_us: -1.0,
                ..d()
            }),
            "limits.max_pulse_width_us"
        );
        assert_eq!(
            field(SafetyLimits {
                max_pulse_width_step_us: 0.0,
                ..d()
            }),
            "limits.max_pulse_width_step_us"
        );
        assert_eq!(
            field(SafetyLimits {
                min_frequency_hz: f64::INFINITY,
                ..d()
            }),
            "limits.min_frequency_hz"
        );
        assert_eq!(
            field(SafetyLimits {
                max_frequency_hz: 5.0,
                ..d()
            }),
            "limits.max_frequency_hz"
        );
        let err = SafetyLimiter::new(SafetyLimits {
            max_current_ma: -3.0,
            ..d()
        })
        .unwrap_err();
        assert_eq!(
            err.to_string(),
            "`limits.max_current_ma` = -3 is invalid: it must be finite and > 0"
        );
    }

    #[test]
    fn stim_lowered_limits_bind_at_once_and_raised_ones_after_the_slew() {
        let mut limiter = SafetyLimiter::new(SafetyLimits::default()).unwrap();
        for k in 0..8 {
            limiter
                .limit(command(0, 60.0, 400.0, k as f64 / 30.0))
                .unwrap();
        }
        assert_eq!(limiter.last(0).unwrap().pulse_width_us, 400.0);
        let low = SafetyLimits {
            max_current_ma: 10.0,
            max_pulse_width_us: 60.0,
            ..SafetyLimits::default()
        };
        let before = limiter.clone();
        assert!(
            limiter
                .set_limits(SafetyLimits { channels: 3, ..low })
                .is_err()
        );
        assert_eq!(limiter, before);
        limiter.set_limits(low).unwrap();
        let next = limiter.limit(command(0, 60.0, 400.0, 1.0)).unwrap();
        assert_eq!(
            (next.command.current_ma, next.command.pulse_width_us),
            (10.0, 60.0)
        );
        assert!(low.admits(&next.command, 400.0));
        // Raised again: up from 60 µs by at most the step per command.
        limiter.set_limits(SafetyLimits::default()).unwrap();
        let widths: Vec<f64> = (0..4)
            .map(|k| {
                limiter
                    .limit(command(0, 60.0, 400.0, 1.1 + k as f64 / 30.0))
                    .unwrap()
                    .command
                    .pulse_width_us
            })
            .collect();
        assert_eq!(widths, [110.0, 160.0, 210.0, 260.0]);
    }

    #[test]
    fn stim_ramp_to_zero_and_stop() {
        let mut limiter = SafetyLimiter::new(SafetyLimits {
            channels: 3,
            ..SafetyLimits::default()
        })
        .unwrap();
        for k in 0..4 {
            limiter
                .limit(command(0, 40.0, 500.0, k as f64 * 0.1))
                .unwrap();
            limiter
                .limit(command(2, 40.0, 60.0, k as f64 * 0.1))
                .unwrap();
        }
        assert_eq!(limiter.last(0).unwrap().pulse_width_us, 200.0);
        let ramp = limiter.ramp_to_zero(1.0, 0.05).unwrap();
        // 200 µs in steps of 50: 150, 100, 50, then off; three channels per update.
        assert_eq!(ramp.len(), 4 * 3);
        let ch0: Vec<f64> = ramp
            .iter()
            .filter(|c| c.channel == 0)
            .map(|c| c.pulse_width_us)
            .collect();
        assert_eq!(ch0, [150.0, 100.0, 50.0, 0.0]);
        assert!(ramp[9..].iter().all(StimCommand::is_off));
        assert_eq!(ramp[11].t_s, 1.15);
        assert!((0..3).all(|c| limiter.last(c).is_some_and(StimCommand::is_off)));
        assert!(matches!(
            limiter.ramp_to_zero(0.5, 0.05),
            Err(StimError::TimeWentBack { .. })
        ));
        assert!(matches!(
            limiter.ramp_to_zero(2.0, 0.0),
            Err(StimError::Invalid {
                field: "update_period_s",
                ..
            })
        ));

        limiter.limit(command(1, 40.0, 50.0, 3.0)).unwrap();
        let stop = limiter.stop(f64::NAN);
        assert_eq!(stop.len(), 3);
        assert!(stop.iter().all(StimCommand::is_off));
        assert_eq!(stop[1].t_s, 3.0);
        // After a stop, stimulation ramps up from zero again.
        let again = limiter.limit(command(1, 40.0, 300.0, 3.1)).unwrap();
        assert_eq!(again.command.pulse_width_us, 50.0);
    }

    fn limits() -> impl Strategy<Value = SafetyLimits> {
        (
            1usize..9,
            0.5..150.0f64,
            1.0..600.0f64,
            0.1..200.0f64,
            1.0..60.0f64,
            0.0..60.0f64,
        )
            .prop_map(
                |(channels, current, width, step, f_min, f_span)| SafetyLimits {
                    channels,
                    max_current_ma: current,
                    max_pulse_width_us: width,
                    max_pulse_width_step_us: step,
                    min_frequency_hz: f_min,
                    max_frequency_hz: f_min + f_span,
                },
            )
    }

    /// Mostly plausible values, sometimes extreme or invalid ones.
    fn value(high: f64) -> impl Strategy<Value = f64> {
        prop_oneof![
            8 => 0.0..high,
            1 => Just(0.0),
            1 => prop_oneof![
                Just(f64::NAN),
                Just(f64::INFINITY),
                Just(-1.0),
                Just(1e300),
                Just(f64::MIN_POSITIVE),
            ],
        ]
    }

    fn commands() -> impl Strategy<Value = Vec<StimCommand>> {
        prop::collection::vec(
            (
                0usize..10,
                value(300.0),
                value(1500.0),
                value(150.0),
                0.0..0.1f64,
            ),
            1..60,
        )
        .prop_map(|raw| {
            let mut t = 0.0;
            raw.into_iter()
                .map(|(channel, current_ma, pulse_width_us, frequency_hz, dt)| {
                    t += dt;
                    StimCommand {
                        channel,
                        current_ma,
                        pulse_width_us,
                        frequency_hz,
                        t_s: t,
                    }
                })
                .collect()
        })
    }

    proptest! {
        #[test]
        fn stim_limiter_never_passes_an_out_of_limit_command(
            limits in limits(),
            commands in commands(),
            ramp_period_s in 0.001..0.1f64,
        ) {
            let mut limiter = SafetyLimiter::new(limits).unwrap();
            let mut previous = vec![0.0; limits.channels];
            let mut t_last = 0.0;
            for requested in commands {
                t_last = requested.t_s;
                match limiter.limit(requested) {
                    Ok(passed) => {
                        let c = passed.command;
                        prop_assert!(limits.admits(&c, previous[c.channel]), "{c:?}");
                        prop_assert!(c.current_ma <= requested.current_ma);
                        prop_assert!(c.pulse_width_us <= requested.pulse_width_us
                            || passed.clamped.pulse_width_step);
                        previous[c.channel] = c.pulse_width_us;
                    }
                    Err(_) => {
                        // Refused commands change nothing.
                        for (channel, &pw) in previous.iter().enumerate() {
                            prop_assert_eq!(
                                limiter.last(channel).map_or(0.0, |c| c.pulse_width_us),
                                pw
                            );
                        }
                    }
                }
            }
            let ramp = limiter.ramp_to_zero(t_last + 1.0, ramp_period_s).unwrap();
            for c in &ramp {
                prop_assert!(limits.admits(c, previous[c.channel]), "{c:?}");
                previous[c.channel] = c.pulse_width_us;
            }
            prop_assert!(ramp[ramp.len() - limits.channels..].iter().all(StimCommand::is_off));
        }
    }
}
