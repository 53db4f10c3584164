//! The virtual patient in the loop: turns what the patient intends and what the
//! stimulator delivers into the excitation the plant's muscles receive, one plant step
//! at a time, with the patient's impairments.

use super::profile::{GroupProfile, PatientProfile};
use super::{DelayLine, PhysioError};
use crate::model::Model;
use crate::rng::SplitMix64;
use crate::sim::Plant;

/// One patient's arm for one treatment session, with its state (fatigue, reflex and
/// drive delay lines, drive noise).
#[derive(Debug, Clone)]
pub struct VirtualPatient {
    profile: PatientProfile,
    elements: Vec<GroupProfile>,
    spastic: Vec<bool>,
    coactivated: Vec<bool>,
    h_s: f64,
    fitness: Vec<f64>,
    intent_line: DelayLine,
    velocity_line: DelayLine,
    noise: Vec<f64>,
    rng: SplitMix64,
    voluntary: Vec<f64>,
    reflex: Vec<f64>,
}

fn flags(model: &Model, names: &[String]) -> Vec<bool> {
    let mut out = vec![false; model.muscles.len()];
    for n in names {
        for i in model.select_muscles(n) {
            out[i] = true;
        }
    }
    out
}

impl VirtualPatient {
    /// The patient with `profile` on `model`, stepped at `h_s`, rested (fitness 1).
    pub fn new(model: &Model, profile: &PatientProfile, h_s: f64) -> Result<Self, PhysioError> {
        profile.validate_for(model)?;
        if !(h_s.is_finite() && h_s > 0.0 && h_s <= 0.05) {
            return Err(PhysioError::OutOfRange {
                field: "h_s".into(),
                value: h_s,
                range: "(0, 0.05]".into(),
            });
        }
        let n = model.muscles.len();
        let steps = |delay_s: f64| (delay_s / h_s).round() as usize;
        Ok(VirtualPatient {
            elements: profile.element_groups(model),
            spastic: flags(model, &profile.spasticity.muscles),
            coactivated: flags(model, &profile.drive.coactivated),
            h_s,
            fitness: vec![1.0; n],
            intent_line: DelayLine::new(n, steps(profile.drive.delay_s)),
            velocity_line: DelayLine::new(n, steps(profile.spasticity.delay_s)),
            noise: vec![0.0; n],
            rng: SplitMix64(profile.seed ^ (u64::from(profile.session) << 32)),
            voluntary: vec![0.0; n],
            reflex: vec![0.0; n],
            profile: profile.clone(),
        })
    }

    pub fn profile(&self) -> &PatientProfile {
        &self.profile
    }

    /// Fmax scale of every element (the profile's strength).
    pub fn strength(&self) -> Vec<f64> {
        self.elements.iter().map(|g| g.strength).collect()
    }

    /// The patient's arm: `base` compiled, with every element's Fmax scaled by its
    /// strength. Its `model()` stays `base`, so identifications of it check against
    /// `base`'s hash.
    pub fn arm(&self, base: &Model) -> Result<Plant, PhysioError> {
        let mut plant = Plant::new(base.clone())?;
        plant.scale_strength(&self.strength())?;
        Ok(plant)
    }

    /// Voluntary capacity of element `element` (0 for an element the model lacks).
    pub fn capacity(&self, element: usize) -> f64 {
        self.elements.get(element).map_or(0.0, |g| g.capacity)
    }

    /// Fitness μ of every element (1 = rested).
    pub fn fitness(&self) -> &[f64] {
        &self.fitness
    }

    /// Set the fitness of every element (a saved state), each clamped to [μ_min, 1].
    pub fn restore_fitness(&mut self, fitness: &[f64]) -> Result<(), PhysioError> {
        if fitness.len() != self.fitness.len() {
            return Err(PhysioError::Shape {
                field: "fitness".into(),
                expected: self.fitness.len(),
                got: fitness.len(),
            });
        }
        if let Some(i) = fitness.iter().position(|v| !v.is_finite()) {
            return Err(PhysioError::NonFinite {
                field: format!("fitness[{i}]"),
            });
        }
        let lo = self.profile.fatigue.mu_min.min(1.0);
        for (mu, v) in self.fitness.iter_mut().zip(fitness) {
            *mu = v.clamp(lo, 1.0);
        }
        Ok(())
    }

    /// The patient's own excitation per element at the last step (voluntary plus
    /// reflex): what the EMG electrodes see.
    pub fn own_excitation(&self) -> impl Iterator<Item = f64> + '_ {
        self.voluntary
            .iter()
            .zip(&self.reflex)
            .map(|(v, r)| (v + r).min(1.0))
    }

    pub fn voluntary(&self) -> &[f64] {
        &self.voluntary
    }

    pub fn reflex(&self) -> &[f64] {
        &self.reflex
    }

    /// Rest for `duration_s` with no drive (fatigue recovers, delay lines clear).
    pub fn rest(&mut self, duration_s: f64) {
        let f = &self.profile.fatigue;
        let decay = (-duration_s.max(0.0) / f.t_rec_s).exp();
        for mu in &mut self.fitness {
            *mu = 1.0 - (1.0 - *mu) * decay;
        }
        self.intent_line.clear();
        self.velocity_line.clear();
        self.voluntary.fill(0.0);
        self.reflex.fill(0.0);
    }

    /// One plant step of h_s. Inputs per element: `intent` (the excitation a healthy
    /// controller would send for the task), `stim` (the stimulator's), and the fibre
    /// velocity ṡ (Lceopt/s, lengthening positive; the stepper's ẋ over the s block).
    /// Writes the excitation the plant receives to `out`.
    pub fn step(
        &mut self,
        intent: &[f64],
        stim: &[f64],
        fibre_velocity_per_s: &[f64],
        out: &mut [f64],
    ) -> Result<(), PhysioError> {
        self.check_step(("intent", intent), stim, fibre_velocity_per_s, out)?;
        let p = &self.profile;
        let delayed_intent = self.intent_line.push(intent);
        // Voluntary drive: capacity × delayed intent × (1 + OU noise), plus co-activation.
        let alpha = (-self.h_s / p.drive.noise_tau_s).exp();
        let kick = p.drive.noise_sd * (1.0 - alpha * alpha).sqrt();
        let mut effort: f64 = 0.0;
        for i in 0..self.elements.len() {
            self.noise[i] = alpha * self.noise[i] + kick * self.rng.normal();
            let v = self.elements[i].capacity * delayed_intent[i].clamp(0.0, 1.0);
            effort = effort.max(v);
            self.voluntary[i] = v * (1.0 + self.noise[i]);
        }
        for i in 0..self.elements.len() {
            if self.coactivated[i] {
                self.voluntary[i] += p.drive.coactivation * effort;
            }
            self.voluntary[i] = self.voluntary[i].clamp(0.0, 1.0);
        }
        self.finish_step(stim, fibre_velocity_per_s, out);
        Ok(())
    }

    /// [`Self::step`] with the patient's voluntary excitation itself, as EMG electrodes
    /// record it, in place of an intent: the drive's delay, noise and co-activation are
    /// already behind a recording (the simulated electrodes of `control::therapy` record
    /// [`Self::own_excitation`], after them), so they are not applied again; each element
    /// stays within its voluntary capacity, which a paretic muscle's EMG cannot pass
    /// either. Reflexes and fatigue act as in [`Self::step`].
    pub fn step_recorded(
        &mut self,
        voluntary: &[f64],
        stim: &[f64],
        fibre_velocity_per_s: &[f64],
        out: &mut [f64],
    ) -> Result<(), PhysioError> {
        self.check_step(("voluntary", voluntary), stim, fibre_velocity_per_s, out)?;
        for (i, v) in voluntary.iter().enumerate() {
            self.voluntary[i] = v.clamp(0.0, self.elements[i].capacity.clamp(0.0, 1.0));
        }
        self.finish_step(stim, fibre_velocity_per_s, out);
        Ok(())
    }

    fn check_step(
        &self,
        drive: (&str, &[f64]),
        stim: &[f64],
        fibre_velocity_per_s: &[f64],
        out: &[f64],
    ) -> Result<(), PhysioError> {
        let n = self.elements.len();
        for (field, v) in [
            drive,
            ("stim", stim),
            ("fibre_velocity_per_s", fibre_velocity_per_s),
        ] {
            if v.len() != n {
                return Err(PhysioError::Shape {
                    field: field.into(),
                    expected: n,
                    got: v.len(),
                });
            }
            if let Some(i) = v.iter().position(|x| !x.is_finite()) {
                return Err(PhysioError::NonFinite {
                    field: format!("{field}[{i}]"),
                });
            }
        }
        if out.len() != n {
            return Err(PhysioError::Shape {
                field: "out".into(),
                expected: n,
                got: out.len(),
            });
        }
        Ok(())
    }

    /// Reflexes, fatigue and the plant's excitation, once `self.voluntary` is set.
    fn finish_step(&mut self, stim: &[f64], fibre_velocity_per_s: &[f64], out: &mut [f64]) {
        let p = &self.profile;
        let delayed_velocity = self.velocity_line.push(fibre_velocity_per_s);
        let s = &p.spasticity;
        let f = &p.fatigue;
        for i in 0..self.elements.len() {
            self.reflex[i] = if self.spastic[i] {
                (s.gain_s * (delayed_velocity[i] - s.threshold_per_s).max(0.0))
                    .min(s.max_excitation)
            } else {
                0.0
            };
            let own = (self.voluntary[i] + self.reflex[i]).min(1.0);
            let total = (own + stim[i].clamp(0.0, 1.0)).min(1.0);
            // Fitness (Riener 1996): stimulated share at full rate, own at a fraction.
            let drive = (total - own) + f.voluntary_fatigue * own;
            let mu = self.fitness[i];
            let dmu = (f.mu_min - mu) * drive / f.t_fat_s + (1.0 - mu) * (1.0 - drive) / f.t_rec_s;
            self.fitness[i] = (mu + self.h_s * dmu).clamp(f.mu_min.min(1.0), 1.0);
            // Active force ∝ activation, so scaling the excitation by μ scales the
            // steady active force by μ (Riener's multiplicative fitness).
            out[i] = self.fitness[i] * total;
        }
    }
}
