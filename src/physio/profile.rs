//! The virtual stroke patient's profile: what is impaired and by how much, as JSON.
//!
//! Names in a profile are the model's muscle groups or elements (`triceps`,
//! `delt_ant`, `biceps_long`). Groups not named take `default_group`.

use super::PhysioError;
use crate::model::Model;
use crate::rng::SplitMix64;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

pub const PROFILE_SCHEMA: u32 = 1;

/// Strength and voluntary capacity of one muscle group.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GroupProfile {
    /// Scale on Fmax (weakness from disuse and atrophy), in (0, 1.5].
    pub strength: f64,
    /// Fraction of the healthy voluntary excitation the patient can produce, in [0, 1]
    /// (the central part of hemiparesis).
    pub capacity: f64,
}

/// Velocity-dependent stretch reflex (spasticity, Lance 1980): lengthening fibres above
/// a threshold velocity get extra excitation after a reflex delay.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Spasticity {
    /// The spastic muscles (groups or elements): flexors in stroke.
    pub muscles: Vec<String>,
    /// Fibre lengthening velocity above which the reflex fires (Lceopt/s).
    pub threshold_per_s: f64,
    /// Excitation per Lceopt/s above the threshold.
    pub gain_s: f64,
    /// Reflex loop delay (s); short-latency stretch reflexes take 30–50 ms.
    pub delay_s: f64,
    /// Largest reflex excitation.
    pub max_excitation: f64,
}

/// Fitness model of muscle fatigue (Riener, Quintern & Schmidt 1996; Veltink et al.
/// 1992): dμ/dt = (μ_min − μ)·d/T_fat + (1 − μ)(1 − d)/T_rec, with drive d the
/// stimulated excitation plus `voluntary_fatigue` times the voluntary one: FES
/// recruits fatigable fibres synchronously and first, voluntary drive rotates units.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Fatigue {
    pub mu_min: f64,
    pub t_fat_s: f64,
    pub t_rec_s: f64,
    /// How fast voluntary drive fatigues relative to stimulation, in [0, 1].
    pub voluntary_fatigue: f64,
}

/// How the patient's intended (healthy) excitation is degraded.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Drive {
    /// Extra delay of the voluntary command (s).
    pub delay_s: f64,
    /// Relative noise on the voluntary command (SD of a multiplicative factor).
    pub noise_sd: f64,
    /// Correlation time of that noise (s).
    pub noise_tau_s: f64,
    /// Flexor co-activation: this fraction of the patient's overall effort goes to
    /// `coactivated` (the flexor synergy of hemiparesis; Dewald et al. 1995).
    pub coactivation: f64,
    pub coactivated: Vec<String>,
}

/// Drift between treatment sessions: each session moves strength and capacity a
/// fraction `recovery_per_session` of the way to 1, spasticity's gain down by that
/// fraction, plus seeded noise of SD `sd_per_session`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Drift {
    pub recovery_per_session: f64,
    pub sd_per_session: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PatientProfile {
    pub schema: u32,
    /// Seeds the drive noise and the drift between sessions.
    pub seed: u64,
    /// Treatment session this profile describes (0 = the first).
    pub session: u32,
    pub default_group: GroupProfile,
    pub groups: BTreeMap<String, GroupProfile>,
    pub spasticity: Spasticity,
    pub fatigue: Fatigue,
    pub drive: Drive,
    pub drift: Drift,
}

impl Default for PatientProfile {
    /// A moderately impaired hemiparetic arm for the default model: triceps and anterior
    /// deltoid weakest (thesis §3.3, after Schearer et al.), spastic elbow flexors.
    fn default() -> Self {
        let group = |strength, capacity| GroupProfile { strength, capacity };
        let flexors: Vec<String> = ["biceps", "brachialis", "brachioradialis"]
            .map(String::from)
            .to_vec();
        PatientProfile {
            schema: PROFILE_SCHEMA,
            seed: 1,
            session: 0,
            default_group: group(0.8, 0.6),
            groups: BTreeMap::from([
                ("triceps".to_string(), group(0.5, 0.3)),
                ("delt_ant".to_string(), group(0.55, 0.35)),
            ]),
            spasticity: Spasticity {
                muscles: flexors.clone(),
                threshold_per_s: 0.2,
                gain_s: 1.0,
                delay_s: 0.04,
                max_excitation: 0.4,
            },
            fatigue: Fatigue {
                mu_min: 0.2,
                t_fat_s: 30.0,
                t_rec_s: 50.0,
                voluntary_fatigue: 0.3,
            },
            drive: Drive {
                delay_s: 0.1,
                noise_sd: 0.05,
                noise_tau_s: 0.1,
                coactivation: 0.1,
                coactivated: flexors,
            },
            drift: Drift {
                recovery_per_session: 0.05,
                sd_per_session: 0.02,
            },
        }
    }
}

fn check(field: &str, value: f64, lo: f64, hi: f64) -> Result<(), PhysioError> {
    if value.is_finite() && (lo..=hi).contains(&value) {
        Ok(())
    } else {
        Err(PhysioError::OutOfRange {
            field: field.to_string(),
            value,
            range: format!("[{lo}, {hi}]"),
        })
    }
}

impl GroupProfile {
    fn validate(&self, field: &str) -> Result<(), PhysioError> {
        check(&format!("{field}.strength"), self.strength, 0.05, 1.5)?;
        check(&format!("{field}.capacity"), self.capacity, 0.0, 1.0)
    }
}

impl PatientProfile {
    pub fn from_json(text: &str) -> Result<PatientProfile, PhysioError> {
        let p: PatientProfile = crate::model::parse_json(text)
            .map_err(|(field, reason)| PhysioError::Parse { field, reason })?;
        p.validate()?;
        Ok(p)
    }

    pub fn to_json(&self) -> String {
        serde_json::to_string_pretty(self).unwrap_or_default()
    }

    /// Check every value's range (not the names: [`PatientProfile::validate_for`]).
    pub fn validate(&self) -> Result<(), PhysioError> {
        if self.schema != PROFILE_SCHEMA {
            return Err(PhysioError::OutOfRange {
                field: "schema".into(),
                value: self.schema as f64,
                range: format!("{PROFILE_SCHEMA}"),
            });
        }
        self.default_group.validate("default_group")?;
        for (name, g) in &self.groups {
            g.validate(&format!("groups.{name}"))?;
        }
        let s = &self.spasticity;
        check("spasticity.threshold_per_s", s.threshold_per_s, 0.0, 10.0)?;
        check("spasticity.gain_s", s.gain_s, 0.0, 20.0)?;
        check("spasticity.delay_s", s.delay_s, 0.0, 0.5)?;
        check("spasticity.max_excitation", s.max_excitation, 0.0, 1.0)?;
        let f = &self.fatigue;
        check("fatigue.mu_min", f.mu_min, 0.0, 1.0)?;
        check("fatigue.t_fat_s", f.t_fat_s, 1.0, 3600.0)?;
        check("fatigue.t_rec_s", f.t_rec_s, 1.0, 3600.0)?;
        check("fatigue.voluntary_fatigue", f.voluntary_fatigue, 0.0, 1.0)?;
        let d = &self.drive;
        check("drive.delay_s", d.delay_s, 0.0, 1.0)?;
        check("drive.noise_sd", d.noise_sd, 0.0, 1.0)?;
        check("drive.noise_tau_s", d.noise_tau_s, 0.001, 10.0)?;
        check("drive.coactivation", d.coactivation, 0.0, 1.0)?;
        check(
            "drift.recovery_per_session",
            self.drift.recovery_per_session,
            0.0,
            1.0,
        )?;
        check("drift.sd_per_session", self.drift.sd_per_session, 0.0, 0.5)
    }

    /// [`PatientProfile::validate`], plus every name must be a group or element of
    /// `model`.
    pub fn validate_for(&self, model: &Model) -> Result<(), PhysioError> {
        self.validate()?;
        let known = |field: String, name: &str| {
            if model.select_muscles(name).is_empty() {
                Err(PhysioError::UnknownMuscle {
                    field,
                    name: name.to_string(),
                })
            } else {
                Ok(())
            }
        };
        for name in self.groups.keys() {
            known(format!("groups.{name}"), name)?;
        }
        for (i, name) in self.spasticity.muscles.iter().enumerate() {
            known(format!("spasticity.muscles[{i}]"), name)?;
        }
        for (i, name) in self.drive.coactivated.iter().enumerate() {
            known(format!("drive.coactivated[{i}]"), name)?;
        }
        Ok(())
    }

    /// Per element of `model`: its group's profile (an element named in `groups`
    /// overrides its group).
    pub fn element_groups(&self, model: &Model) -> Vec<GroupProfile> {
        model
            .muscles
            .iter()
            .map(|m| {
                self.groups
                    .get(&m.name)
                    .or_else(|| self.groups.get(&m.group))
                    .copied()
                    .unwrap_or(self.default_group)
            })
            .collect()
    }

    /// The profile one treatment session later (issue 5, drift between sessions): a
    /// seeded random walk around a recovery trend. Deterministic in (seed, session).
    pub fn advance(&self) -> PatientProfile {
        let mut next = self.clone();
        next.session = self.session.saturating_add(1);
        let mut rng = SplitMix64(
            self.seed
                .wrapping_mul(0x9E37_79B9_7F4A_7C15)
                .wrapping_add(u64::from(next.session)),
        );
        let (trend, sd) = (self.drift.recovery_per_session, self.drift.sd_per_session);
        let walk = |v: f64, lo: f64, hi: f64, rng: &mut SplitMix64| {
            (v + trend * (1.0 - v) + sd * rng.normal()).clamp(lo, hi)
        };
        let step = |g: &mut GroupProfile, rng: &mut SplitMix64| {
            g.strength = walk(g.strength, 0.05, 1.5, rng);
            g.capacity = walk(g.capacity, 0.0, 1.0, rng);
        };
        step(&mut next.default_group, &mut rng);
        for g in next.groups.values_mut() {
            step(g, &mut rng);
        }
        let s = &mut next.spasticity;
        s.gain_s = (s.gain_s * (1.0 - trend) * (1.0 + sd * rng.normal())).clamp(0.0, 20.0);
        let f = &mut next.fatigue;
        f.t_fat_s = (f.t_fat_s * (1.0 + trend + sd * rng.normal())).clamp(1.0, 3600.0);
        next
    }
}
