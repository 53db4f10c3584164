//! The virtual stroke patient (issue 5; thesis §1.1, §3.3): a hemiparetic arm is weak,
//! spastic, fatigues under stimulation and changes between treatment sessions, so the
//! controller is tested against all of that rather than against a paralysed arm.
//!
//! * [`profile`]: the JSON profile (weakness and voluntary capacity per group,
//!   spasticity, fatigue, drive, drift) and its drift from one session to the next.
//! * [`patient`]: [`VirtualPatient`], which turns intended and stimulated excitation
//!   into the plant's, step by step, and builds the patient's weakened arm.
//!
//! Everything is deterministic in the profile's seed and session index.

pub mod patient;
pub mod profile;

#[cfg(test)]
mod tests;

pub use patient::VirtualPatient;
pub use profile::{Drift, Drive, Fatigue, GroupProfile, PatientProfile, Spasticity};

use crate::sim::SimError;

#[derive(Debug, thiserror::Error, Clone, PartialEq)]
pub enum PhysioError {
    #[error("profile: at `{field}`: {reason}")]
    Parse { field: String, reason: String },
    #[error("`{field}` = {value} is out of range {range}")]
    OutOfRange {
        field: String,
        value: f64,
        range: String,
    },
    #[error("`{field}`: `{name}` is not a muscle group or element of the model")]
    UnknownMuscle { field: String, name: String },
    #[error("`{field}` has {got} values; expected {expected}")]
    Shape {
        field: String,
        expected: usize,
        got: usize,
    },
    #[error("`{field}` is not finite")]
    NonFinite { field: String },
    #[error(transparent)]
    Sim(#[from] SimError),
}

/// A fixed delay of whole steps for a vector signal: `push` returns the value pushed
/// `delay` steps ago (zeros before that).
#[derive(Debug, Clone)]
pub(crate) struct DelayLine {
    width: usize,
    delay: usize,
    buffer: Vec<f64>,
    head: usize,
    out: Vec<f64>,
}

impl DelayLine {
    pub(crate) fn new(width: usize, delay: usize) -> DelayLine {
        DelayLine {
            width,
            delay,
            buffer: vec![0.0; width * delay],
            head: 0,
            out: vec![0.0; width],
        }
    }

    pub(crate) fn push(&mut self, value: &[f64]) -> &[f64] {
        if self.delay == 0 {
            self.out.copy_from_slice(value);
            return &self.out;
        }
        let slot = self.head * self.width..(self.head + 1) * self.width;
        self.out.copy_from_slice(&self.buffer[slot.clone()]);
        self.buffer[slot].copy_from_slice(value);
        self.head = (self.head + 1) % self.delay;
        &self.out
    }

    pub(crate) fn clear(&mut self) {
        self.buffer.fill(0.0);
        self.out.fill(0.0);
    }
}
