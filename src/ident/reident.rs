//! Re-identification between treatment sessions (issue 5; thesis §3.4: "models must be
//! re-identified at the start of each treatment session").
//!
//! A reduced protocol (16 of the 64 targets by default, spread over the grid) is run,
//! and each model is fitted with the previous session's posterior as its Bayesian prior
//! and the previous hyperparameters as the search's start ([`super::identify::fit`] with
//! `priors`). A few check targets decide whether that is enough: if the reduced model's
//! mean check error is above `max_check_error`, or some model had too few usable targets,
//! the full protocol is run instead. Which was run, and why, is reported.

use super::gp::{FitOptions, N_OUT, TorqueModel};
use super::identify::{
    IdentError, IdentSettings, Identified, Sample, TorquePair, collect_cancellable, errors_on, fit,
    fit_pairs, group_pairs, mean_error, passive_pairs,
};
use crate::model::Model;
use crate::sim::Plant;
use serde::{Deserialize, Serialize};
use std::sync::atomic::AtomicBool;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ReidentSettings {
    /// Training targets of the reduced protocol.
    pub reduced_targets: usize,
    /// Check targets per axis (2 → 8), inset from the training grid.
    pub check_per_axis: usize,
    /// Largest mean relative check error (over p and every R_j) accepted from the
    /// reduced protocol; above it the full protocol runs.
    pub max_check_error: f64,
    /// Expected relative change of the basis weights between sessions: the prior is
    /// the previous posterior N(μ, Σ) widened to Σ + diag(ρ μ)², the process noise of a
    /// random-walk (Kalman) model of drifting parameters. Without it the tight posterior
    /// of 64 targets holds the weights where the weaker or stronger arm no longer is:
    /// on the default arm after three sessions of drift, held-out error 0.24 with
    /// ρ = 0 to 0.3 (the stale model: 0.22), 0.150 with ρ = 1 and 0.153 with ρ = 3 (a
    /// full re-identification: 0.159).
    pub prior_drift: f64,
    /// Shrinkage w of the per-output recalibration a·m_prev(q) + b toward a = 1, b = 0,
    /// as a fraction of the data's weight ([`recalibrated_training`]).
    pub recalibration_shrinkage: f64,
    /// The full protocol.
    pub full: IdentSettings,
}

impl Default for ReidentSettings {
    fn default() -> Self {
        ReidentSettings {
            reduced_targets: 16,
            check_per_axis: 2,
            max_check_error: 0.30,
            prior_drift: 1.0,
            recalibration_shrinkage: 0.1,
            full: IdentSettings::default(),
        }
    }
}

impl ReidentSettings {
    /// Check every field, the full protocol's included, before any target runs.
    pub fn validate(&self) -> Result<(), IdentError> {
        let bad =
            |field: &str, why: &str| Err(IdentError::Settings(format!("reident.{field}: {why}")));
        if self.reduced_targets == 0 {
            return bad("reduced_targets", "must be ≥ 1");
        }
        if self.check_per_axis == 0 {
            return bad("check_per_axis", "must be ≥ 1");
        }
        if !(self.max_check_error.is_finite() && self.max_check_error > 0.0) {
            return bad("max_check_error", "must be finite and > 0");
        }
        if !(self.recalibration_shrinkage.is_finite() && self.recalibration_shrinkage >= 0.0) {
            return bad("recalibration_shrinkage", "must be finite and ≥ 0");
        }
        if !(self.prior_drift.is_finite() && self.prior_drift >= 0.0) {
            return bad("prior_drift", "must be finite and ≥ 0");
        }
        self.full.validate()
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ProtocolRun {
    Reduced,
    Full,
}

impl ProtocolRun {
    pub fn as_str(&self) -> &'static str {
        match self {
            ProtocolRun::Reduced => "reduced",
            ProtocolRun::Full => "full",
        }
    }
}

/// The outcome of a re-identification.
#[derive(Debug, Clone)]
pub struct Reidentified {
    pub identified: Identified,
    pub protocol: ProtocolRun,
    /// Why this protocol was the one kept.
    pub reason: String,
    /// Mean relative error of the reduced model on the check targets (NaN if it could
    /// not be fitted).
    pub check_error: f64,
    /// The previous session's model on the same check targets.
    pub stale_check_error: f64,
    /// Targets simulated in all (training and check, both protocols when both ran).
    pub targets_run: usize,
    /// The patient's time in the protocol (s): targets × (passive + groups × active).
    pub patient_time_s: f64,
    /// What the full protocol alone takes (s).
    pub full_patient_time_s: f64,
}

/// The training pairs of a reduced re-identification: the new targets' pairs, plus the
/// previous model's posterior mean at its own training configurations as
/// pseudo-observations, recalibrated to today's arm. Drift between sessions is mostly a
/// change of strength, which scales each R_j(q) (and, through the passive muscle forces,
/// shifts p(q)), so per model and output the previous mean is refitted as a·m_prev(q) + b
/// on the new targets, by least squares with the prior a ~ 1, b ~ 0 (ridge weights w·Σm²
/// and w·n). The 16 new targets then correct the 64-point shape rather than replace it.
pub fn recalibrated_training(
    previous: &Identified,
    new_samples: &[Sample],
    shrinkage: f64,
) -> Result<Vec<Vec<TorquePair>>, IdentError> {
    let (passive, muscles) = previous.torque_models()?;
    let old = previous.training_pairs()?;
    let new: Vec<Vec<TorquePair>> = std::iter::once(passive_pairs(new_samples))
        .chain((0..previous.groups.len()).map(|g| group_pairs(new_samples, g)))
        .collect();
    let models: Vec<&TorqueModel> = std::iter::once(&passive).chain(&muscles).collect();
    Ok(models
        .iter()
        .zip(old.iter().zip(new))
        .map(|(m, (old, mut new))| {
            let predicted: Vec<[f64; N_OUT]> = new.iter().map(|(q, _)| m.predict_mean(q)).collect();
            let mut scale = [(1.0, 0.0); N_OUT];
            for (k, ab) in scale.iter_mut().enumerate() {
                let n = new.len() as f64;
                let (mut spp, mut sp, mut spy, mut sy) = (0.0, 0.0, 0.0, 0.0);
                for ((_, y), p) in new.iter().zip(&predicted) {
                    spp += p[k] * p[k];
                    sp += p[k];
                    spy += p[k] * y[k];
                    sy += y[k];
                }
                // [spp + λa, sp; sp, n + λb] [a; b] = [spy + λa; sy]
                let (la, lb) = (shrinkage * spp, shrinkage * n);
                let (a11, a12, a22) = (spp + la, sp, n + lb);
                let det = a11 * a22 - a12 * a12;
                if det > 1e-12 * (a11 * a22).max(1e-300) {
                    let (r1, r2) = (spy + la, sy);
                    *ab = ((r1 * a22 - a12 * r2) / det, (a11 * r2 - a12 * r1) / det);
                }
            }
            new.extend(old.iter().map(|(q, _)| {
                let p = m.predict_mean(q);
                (*q, [0, 1, 2, 3].map(|k| scale[k].0 * p[k] + scale[k].1))
            }));
            new
        })
        .collect())
}

/// `previous` with every stored basis-weight posterior widened by the drift ρ:
/// Σ + diag(ρ μ)² ([`ReidentSettings::prior_drift`]).
fn widened(previous: &Identified, rho: f64) -> Identified {
    let mut prior = previous.clone();
    for model in std::iter::once(&mut prior.passive).chain(prior.muscles.iter_mut()) {
        for output in &mut model.outputs {
            if let Some(p) = output.parametric.as_mut() {
                for (i, mu) in p.mean.iter().enumerate() {
                    if let Some(v) = p.cov.get_mut(i).and_then(|row| row.get_mut(i)) {
                        *v += (rho * mu).powi(2);
                    }
                }
            }
        }
    }
    prior
}

/// The patient's time in a protocol of `targets` targets and `groups` groups (s).
pub fn patient_time_s(settings: &IdentSettings, targets: usize, groups: usize) -> f64 {
    let p = &settings.protocol;
    targets as f64 * (p.passive_s + groups as f64 * p.active_s)
}

/// Re-identify `arm` (the patient's arm today, built on `model`) starting from
/// `previous`. `progress` gets (finished, total) targets of the protocol running.
pub fn reidentify(
    model: &Model,
    arm: &Plant,
    previous: &Identified,
    settings: &ReidentSettings,
    options: &FitOptions,
    progress: &(dyn Fn(usize, usize) + Sync),
) -> Result<Reidentified, IdentError> {
    let never = AtomicBool::new(false);
    reidentify_cancellable(model, arm, previous, settings, options, progress, &never)
}

/// [`reidentify`], stopping with [`IdentError::Cancelled`] once `cancel` is set (checked
/// before each target of either protocol, [`collect_cancellable`]).
pub fn reidentify_cancellable(
    model: &Model,
    arm: &Plant,
    previous: &Identified,
    settings: &ReidentSettings,
    options: &FitOptions,
    progress: &(dyn Fn(usize, usize) + Sync),
    cancel: &AtomicBool,
) -> Result<Reidentified, IdentError> {
    settings.validate()?;
    previous.check_model(model)?;
    let groups = previous.groups.clone();
    let reduced = IdentSettings {
        training_subset: Some(settings.reduced_targets),
        held_out_per_axis: settings.check_per_axis,
        ..settings.full.clone()
    };
    let data = collect_cancellable(arm, &reduced, &groups, progress, cancel)?;
    let reduced_targets = data.training.len() + data.held_out.len();
    let stale_check_error = mean_error(errors_on(previous, &data.held_out)?.into_values());
    let prior = widened(previous, settings.prior_drift);
    let training =
        recalibrated_training(previous, &data.training, settings.recalibration_shrinkage)?;
    let attempt = fit_pairs(
        model,
        &reduced,
        &groups,
        data,
        training,
        options,
        Some(&prior),
    );
    let (check_error, why_full) = match &attempt {
        Ok(id) => {
            let e = mean_error(id.validation.values().map(|v| v.semiparametric));
            if e <= settings.max_check_error {
                (e, None)
            } else {
                (
                    e,
                    Some(format!(
                        "the reduced model's check error {:.1} % is above {:.1} %",
                        100.0 * e,
                        100.0 * settings.max_check_error
                    )),
                )
            }
        }
        Err(IdentError::TooFewTargets { model, used, .. }) => (
            f64::NAN,
            Some(format!(
                "the reduced protocol left only {used} usable targets for `{model}`"
            )),
        ),
        Err(_) => (f64::NAN, None),
    };
    let full_targets = {
        let p = &settings.full;
        p.grid.counts.iter().product::<usize>() + p.held_out_per_axis.max(1).pow(3)
    };
    let full_time = patient_time_s(&settings.full, full_targets, groups.len());
    let reduced_time = patient_time_s(&settings.full, reduced_targets, groups.len());
    match (attempt, why_full) {
        (Ok(identified), None) => Ok(Reidentified {
            identified,
            protocol: ProtocolRun::Reduced,
            reason: format!(
                "the reduced model's check error {:.1} % is within {:.1} % (stale model: {:.1} %)",
                100.0 * check_error,
                100.0 * settings.max_check_error,
                100.0 * stale_check_error
            ),
            check_error,
            stale_check_error,
            targets_run: reduced_targets,
            patient_time_s: reduced_time,
            full_patient_time_s: full_time,
        }),
        (Err(e), None) => Err(e),
        (_, Some(reason)) => {
            let data = collect_cancellable(arm, &settings.full, &groups, progress, cancel)?;
            let identified = fit(model, &settings.full, &groups, data, options, Some(&prior))?;
            Ok(Reidentified {
                identified,
                protocol: ProtocolRun::Full,
                reason: format!("{reason}: the full protocol was run"),
                check_error,
                stale_check_error,
                targets_run: reduced_targets + full_targets,
                patient_time_s: reduced_time + full_time,
                full_patient_time_s: full_time,
            })
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn validate_names_bad_fields_of_the_reduced_and_the_full_protocol() {
        assert!(ReidentSettings::default().validate().is_ok());
        let mut s = ReidentSettings {
            reduced_targets: 0,
            ..ReidentSettings::default()
        };
        let e = s.validate().unwrap_err().to_string();
        assert!(e.contains("reident.reduced_targets"), "{e}");
        s.reduced_targets = 16;
        s.full.protocol.h_s = 0.0;
        let e = s.validate().unwrap_err().to_string();
        assert!(e.contains("protocol.h_s"), "{e}");
        s.full.protocol.h_s = 0.001;
        s.full.held_out_per_axis = 0;
        let e = s.validate().unwrap_err().to_string();
        assert!(e.contains("held_out_per_axis"), "{e}");
    }
}
