//! Stimulator commands, recruitment calibration and per-patient safety limits.
//!
//! The controller works in normalised excitations u ∈ [0, 1] (thesis ch. 6); a stimulator
//! takes a current, a pulse width and a pulse rate per channel. This module is the bridge,
//! and the one place where stimulation is kept within what a clinician allowed.
//!
//! * [`command`]: [`StimCommand`], one channel's stimulation from a time on, and the charge
//!   per pulse (µC = mA · µs / 1000) for dose reporting.
//! * [`recruitment`]: [`Recruitment`] maps u to pulse width at a fixed current and rate
//!   (pulse-width modulation, the usual way of grading recruitment with surface
//!   electrodes: below a threshold pulse width no motor unit fires, above a saturation
//!   width recruitment no longer grows; Riener, Quintern & Schmidt 1996; Durfee &
//!   MacLean 1989). u = 0 is off.
//! * [`envelope`]: [`StimulatorEnvelope`], the deployment's device range (default a
//!   RehaStim 2), inside which every patient's limits and recruitment must lie.
//! * [`safety`]: [`SafetyLimiter`] enforces [`SafetyLimits`] (largest current, largest pulse
//!   width, largest change of pulse width per update, the allowed pulse rates) on every
//!   command; nothing reaches a stimulator without passing it, and it never passes a
//!   command outside the limits. [`SafetyLimiter::ramp_to_zero`] and
//!   [`SafetyLimiter::stop`] end stimulation.
//!
//! Defaults fit research stimulators of the RehaStim 2 class (8 channels, 0–130 mA,
//! 20–500 µs, pulse intervals 8–1025 ms) stimulating at 30 Hz; most upper-limb FES studies
//! use 1–300 µs at 10–40 Hz.

pub mod command;
pub mod envelope;
pub mod recruitment;
pub mod safety;

pub use command::{StimCommand, pulse_charge_uc};
pub use envelope::StimulatorEnvelope;
pub use recruitment::{ChannelRecruitment, Recruitment};
pub use safety::{Clamped, LimitedCommand, SafetyLimiter, SafetyLimits};

/// Errors of stimulation commands, calibrations and limits. Each names its field.
#[derive(Debug, thiserror::Error, Clone, PartialEq)]
pub enum StimError {
    /// A value that is NaN, infinite, negative or otherwise outside its domain.
    #[error("`{field}` = {value} is invalid: {reason}")]
    Invalid {
        /// The field, e.g. `command.current_ma` or `limits.max_pulse_width_us`.
        field: &'static str,
        /// Its value.
        value: f64,
        /// What it must be.
        reason: &'static str,
    },
    /// An excitation u outside [0, 1] (or NaN).
    #[error("`u` for channel {channel} = {value} is invalid: it must be in [0, 1]")]
    Excitation {
        /// The channel.
        channel: usize,
        /// The offending value.
        value: f64,
    },
    /// A channel that does not exist.
    #[error("`{field}` = {channel} does not exist: there are {channels} channels")]
    Channel {
        /// The field.
        field: &'static str,
        /// The channel asked for.
        channel: usize,
        /// How many there are.
        channels: usize,
    },
    /// The wrong number of values (one per channel expected).
    #[error("`{field}` has {found} entries, expected {expected} (one per channel)")]
    Count {
        /// The field.
        field: &'static str,
        /// What it has.
        found: usize,
        /// What it should have.
        expected: usize,
    },
    /// A command earlier than the last one on its channel.
    #[error(
        "`command.t_s` = {t_s} on channel {channel} is before that channel's last command \
         at {last_t_s}"
    )]
    TimeWentBack {
        /// The channel.
        channel: usize,
        /// The new command's time.
        t_s: f64,
        /// The last command's time.
        last_t_s: f64,
    },
}

/// Checks that `value` is finite and ≥ 0 (or > 0 with `strict`).
pub(crate) fn check_non_negative(
    field: &'static str,
    value: f64,
    strict: bool,
) -> Result<(), StimError> {
    if value.is_finite() && (value > 0.0 || (!strict && value == 0.0)) {
        Ok(())
    } else {
        Err(StimError::Invalid {
            field,
            value,
            reason: if strict {
                "it must be finite and > 0"
            } else {
                "it must be finite and ≥ 0"
            },
        })
    }
}
