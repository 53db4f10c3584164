//! From a plant to an identified arm model (thesis §5.1–§5.4): stimulation groups, the
//! protocol at training and held-out targets, torques τ = Jᵀ F, and one torque model for
//! p(q) and each R_j(q), validated on the held-out targets.
//!
//! Timing is the caller's business (the shell), so that this module stays deterministic.

use super::config::{ConfigAngles, hand_force_torques};
use super::gp::{FitOptions, GpError, HyperFit, N_OUT, TorqueModel, TorqueModelData, Variant};
use super::protocol::{ProtocolSettings, TargetRecord, run_protocol_cancellable};
use super::targets::{GridSpec, TargetError, shoulder_offset, spread_subset};
use crate::model::Model;
use crate::sim::{Plant, SimError};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::sync::atomic::AtomicBool;

/// Version of the identified-model file.
pub const IDENT_SCHEMA: u32 = 1;

#[derive(Debug, thiserror::Error)]
pub enum IdentError {
    #[error(transparent)]
    Sim(#[from] SimError),
    #[error(transparent)]
    Targets(#[from] TargetError),
    #[error("fitting `{model}`: {source}")]
    Fit { model: String, source: GpError },
    #[error(
        "unknown stimulation group `{0}`: use a set-up or a channel ({1}) or a muscle group or element of the model"
    )]
    UnknownGroup(String, String),
    #[error("stimulation group `{0}` is named twice")]
    DuplicateGroup(String),
    #[error("only {used} usable targets for `{model}`; at least {needed} are needed")]
    TooFewTargets {
        model: String,
        used: usize,
        needed: usize,
    },
    #[error("identified model file is invalid: {0}")]
    Corrupt(String),
    #[error("identification settings: {0}")]
    Settings(String),
    #[error("the identified model belongs to model {found}, not {expected}")]
    WrongModel { expected: String, found: String },
    /// The caller's cancel flag was set ([`collect_cancellable`]).
    #[error("cancelled")]
    Cancelled,
}

/// A stimulation channel: a name and the elements it excites together.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StimGroup {
    pub name: String,
    pub elements: Vec<String>,
}

/// The stimulation set-ups by name: `thesis`, the stroke study's 2 surface channels
/// (thesis Table 3.1 and §3.3: triceps and anterior deltoid), and `schearer9`, the 9
/// channels of the Schearer-lab spinal-cord-injury controller.
pub const STIM_SETUPS: [(&str, &[&str]); 2] = [
    ("thesis", &["triceps", "anterior_deltoid"]),
    (
        "schearer9",
        &[
            "triceps",
            "deltoids",
            "latissimus_dorsi",
            "serratus_anterior",
            "biceps_brachialis",
            "supra_infraspinatus",
            "rhomboids",
            "lower_pectoralis",
            "upper_pectoralis",
        ],
    ),
];

/// The stimulation channels, each as the model groups that make it up in DAS3 and in the
/// default arm: the 9 of the Schearer-lab controller, then the thesis's anterior deltoid
/// (DAS3's clavicular deltoid).
const CHANNELS: [(&str, &[&str]); 10] = [
    ("triceps", &["triceps", "tric_long", "tric_lat", "tric_med"]),
    (
        "deltoids",
        &[
            "delt_ant",
            "delt_mid",
            "delt_post",
            "delt_scap",
            "delt_clav",
        ],
    ),
    ("latissimus_dorsi", &["lat_dorsi"]),
    ("serratus_anterior", &["serratus_ant", "serr_ant"]),
    (
        "biceps_brachialis",
        &["biceps", "brachialis", "bic_l", "bic_b"],
    ),
    (
        "supra_infraspinatus",
        &["supraspinatus", "infraspinatus", "supra", "infra"],
    ),
    ("rhomboids", &["rhomboids", "rhomboid"]),
    ("lower_pectoralis", &["pect_maj_stern", "pect_maj_t"]),
    ("upper_pectoralis", &["pect_maj_clav", "pect_maj_c"]),
    ("anterior_deltoid", &["delt_ant", "delt_clav"]),
];

fn channel(model: &Model, name: &str, members: &[&str]) -> Option<StimGroup> {
    let mut idx: Vec<usize> = members
        .iter()
        .flat_map(|m| model.select_muscles(m))
        .collect();
    idx.sort_unstable();
    idx.dedup();
    (!idx.is_empty()).then(|| StimGroup {
        name: name.to_string(),
        elements: idx.iter().map(|&i| model.muscles[i].name.clone()).collect(),
    })
}

/// Stimulation groups by name: a set-up of [`STIM_SETUPS`] (`thesis`, `schearer9`), a
/// channel (`triceps`, `anterior_deltoid`, …), or any muscle group or element of the
/// model. An empty list is `schearer9`. A name given twice is an error.
pub fn stim_groups(model: &Model, names: &[String]) -> Result<Vec<StimGroup>, IdentError> {
    let known = || {
        STIM_SETUPS
            .iter()
            .map(|(n, _)| *n)
            .chain(CHANNELS.iter().map(|(n, _)| *n))
            .collect::<Vec<_>>()
            .join(", ")
    };
    let setup = |n: &str| STIM_SETUPS.iter().find(|(s, _)| *s == n).map(|(_, c)| *c);
    let mut expanded: Vec<&str> = Vec::new();
    if names.is_empty() {
        expanded.extend(setup("schearer9").unwrap_or_default());
    }
    for n in names {
        match setup(n) {
            Some(channels) => expanded.extend(channels),
            None => expanded.push(n),
        }
    }
    let mut groups: Vec<StimGroup> = Vec::with_capacity(expanded.len());
    for n in expanded {
        let found = match CHANNELS.iter().find(|(c, _)| *c == n) {
            Some((c, m)) => channel(model, c, m),
            None => channel(model, n, &[n]),
        };
        let g = found.ok_or_else(|| IdentError::UnknownGroup(n.to_string(), known()))?;
        if groups.iter().any(|h| h.name == g.name) {
            return Err(IdentError::DuplicateGroup(g.name));
        }
        groups.push(g);
    }
    Ok(groups)
}

/// What the protocol measured at one target, as torques.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Sample {
    pub target_m: [f64; 3],
    pub config_rad: ConfigAngles,
    /// The plant's joint angles at the end of the passive hold (rad).
    pub q_rad: Vec<f64>,
    /// τ₀ = p(q) (N·m), about the first four configuration angles.
    pub passive_nm: [f64; 4],
    /// Configuration held under each group's stimulation, and the torque τ_j = Jᵀ F_j
    /// measured there; `None` where that hold was flagged.
    pub groups_hold: Vec<Option<(ConfigAngles, [f64; 4])>>,
    /// Why each group's hold cannot be used, if it cannot.
    pub groups_flag: Vec<Option<String>>,
    /// Why the target is unusable, if it is.
    pub flag: Option<String>,
}

fn to_sample(plant: &Plant, r: &TargetRecord) -> Sample {
    let q0 = &r.passive.q_rad;
    let tau0 = hand_force_torques(plant, q0, &r.passive.force_n);
    let holds = r
        .active
        .iter()
        .enumerate()
        .map(|(g, h)| {
            r.usable_for(g).then(|| {
                let hand = hand_force_torques(plant, &h.q_rad, &h.force_n);
                let held = h.posture_moments_nm;
                (h.config_rad, [0, 1, 2, 3].map(|k| hand[k] + held[k]))
            })
        })
        .collect();
    Sample {
        target_m: r.target_m,
        config_rad: r.passive.config_rad,
        q_rad: r.passive.q_rad.clone(),
        passive_nm: tau0,
        groups_hold: holds,
        groups_flag: r.active.iter().map(|h| h.flag.clone()).collect(),
        flag: r.flag().map(str::to_string),
    }
}

/// Protocol settings and targets of an identification.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct IdentSettings {
    pub protocol: ProtocolSettings,
    pub grid: GridSpec,
    /// Held-out targets per axis (3 → 27).
    pub held_out_per_axis: usize,
    /// Run only this many of the grid's targets, spread over it
    /// ([`super::targets::spread_subset`]): the reduced protocol of a re-identification.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub training_subset: Option<usize>,
}

impl Default for IdentSettings {
    fn default() -> Self {
        IdentSettings {
            protocol: ProtocolSettings::default(),
            grid: GridSpec::default(),
            held_out_per_axis: 3,
            training_subset: None,
        }
    }
}

impl IdentSettings {
    /// Settings from a JSON object naming only what differs from the defaults (Tables 5.1
    /// and 5.2), e.g. `{"grid": {"counts": [6, 6, 6]}, "protocol": {"max_du_per_step": 0.005}}`.
    /// The object is laid over the defaults' JSON and then read strictly, so a misspelt
    /// field is an error naming it rather than a silent default. Stored identifications
    /// are still read whole ([`Identified::from_json`]).
    pub fn from_json_overrides(text: &str) -> Result<IdentSettings, IdentError> {
        let bad = |e: serde_json::Error| IdentError::Settings(e.to_string());
        let overrides: serde_json::Value = serde_json::from_str(text).map_err(bad)?;
        if !overrides.is_object() {
            return Err(IdentError::Settings("expected a JSON object".into()));
        }
        let mut merged = serde_json::to_value(IdentSettings::default()).map_err(bad)?;
        overlay(&mut merged, overrides);
        let settings: IdentSettings = serde_json::from_value(merged).map_err(bad)?;
        settings.validate()?;
        Ok(settings)
    }

    /// Every setting in range, before any simulation runs.
    pub fn validate(&self) -> Result<(), IdentError> {
        self.protocol.validate()?;
        self.grid.validate()?;
        if self.held_out_per_axis == 0 {
            return Err(IdentError::Settings(
                "held_out_per_axis: must be ≥ 1".into(),
            ));
        }
        if self.training_subset == Some(0) {
            return Err(IdentError::Settings("training_subset: must be ≥ 1".into()));
        }
        Ok(())
    }
}

/// Lay `top` over `base`: objects merge key by key, anything else replaces.
fn overlay(base: &mut serde_json::Value, top: serde_json::Value) {
    match (base, top) {
        (serde_json::Value::Object(b), serde_json::Value::Object(t)) => {
            for (k, v) in t {
                match b.get_mut(&k) {
                    Some(slot) => overlay(slot, v),
                    None => {
                        b.insert(k, v);
                    }
                }
            }
        }
        (slot, v) => *slot = v,
    }
}

/// Measured data of one identification.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Dataset {
    /// Offset added to the grid to carry it to this model's shoulder (m).
    pub grid_offset_m: [f64; 3],
    pub training: Vec<Sample>,
    pub held_out: Vec<Sample>,
}

/// Run the protocol at the training and held-out targets. `progress` gets
/// (finished, total).
pub fn collect(
    plant: &Plant,
    settings: &IdentSettings,
    groups: &[StimGroup],
    progress: &(dyn Fn(usize, usize) + Sync),
) -> Result<Dataset, IdentError> {
    collect_cancellable(plant, settings, groups, progress, &AtomicBool::new(false))
}

/// [`collect`], stopping with [`IdentError::Cancelled`] once `cancel` is set: it is checked
/// before each target ([`run_protocol_cancellable`]) and at the end.
pub fn collect_cancellable(
    plant: &Plant,
    settings: &IdentSettings,
    groups: &[StimGroup],
    progress: &(dyn Fn(usize, usize) + Sync),
    cancel: &AtomicBool,
) -> Result<Dataset, IdentError> {
    let eq = plant.passive_equilibrium(None)?;
    let n = plant.ndof();
    let offset = shoulder_offset(plant.shoulder_position(&eq.x[..n]));
    let mut train = settings.grid.points(offset)?;
    if let Some(n) = settings.training_subset {
        train = spread_subset(&train, n);
    }
    let held = settings
        .grid
        .held_out(settings.held_out_per_axis.max(1), offset)?;
    let element_sets: Vec<Vec<usize>> = groups
        .iter()
        .map(|g| {
            g.elements
                .iter()
                .flat_map(|e| plant.model().select_muscles(e))
                .collect()
        })
        .collect();
    let targets: Vec<[f64; 3]> = train.iter().chain(held.iter()).copied().collect();
    let total = targets.len();
    let done = std::sync::atomic::AtomicUsize::new(0);
    let records = run_protocol_cancellable(
        plant,
        &eq.x,
        &element_sets,
        &targets,
        &settings.protocol,
        &|| {
            let k = done.fetch_add(1, std::sync::atomic::Ordering::Relaxed) + 1;
            progress(k, total);
        },
        cancel,
    )?
    .ok_or(IdentError::Cancelled)?;
    if cancel.load(std::sync::atomic::Ordering::Relaxed) {
        return Err(IdentError::Cancelled);
    }
    let samples: Vec<Sample> = records.iter().map(|r| to_sample(plant, r)).collect();
    let (training, held_out) = samples.split_at(train.len());
    Ok(Dataset {
        grid_offset_m: offset,
        training: training.to_vec(),
        held_out: held_out.to_vec(),
    })
}

/// [`collect`] then [`fit`] with no prior: a whole identification of `plant`.
pub fn identify(
    plant: &Plant,
    settings: &IdentSettings,
    groups: &[StimGroup],
    options: &FitOptions,
    progress: &(dyn Fn(usize, usize) + Sync),
) -> Result<Identified, IdentError> {
    let data = collect(plant, settings, groups, progress)?;
    fit(plant.model(), settings, groups, data, options, None)
}

/// Held-out error of the three variants, as RMS error over the held-out targets divided
/// by the RMS torque magnitude (fractions), and the stored (semiparametric) model's
/// error by the measure of its bar.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VariantErrors {
    pub semiparametric: f64,
    pub parametric: f64,
    pub gp: f64,
    /// The semiparametric model's RMS error magnitude over the held-out targets divided
    /// by the largest torque magnitude observed for that model (training and held-out
    /// targets): the measure of Schearer et al. (2014), on which the bar is p ≤ 15 % and
    /// every R_j ≤ 20 % ([`PASSIVE_BAR`], [`MUSCLE_BAR`]). Absent from files written
    /// before it was kept (and then not written, so that their hash stays theirs).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub of_largest_torque: Option<f64>,
}

/// The bar on p̂'s held-out error, as [`VariantErrors::of_largest_torque`].
pub const PASSIVE_BAR: f64 = 0.15;
/// The bar on each R̂_j's held-out error, as [`VariantErrors::of_largest_torque`].
pub const MUSCLE_BAR: f64 = 0.20;

impl VariantErrors {
    /// Whether the stored model meets its bar (`passive`: p̂'s, else an R̂_j's); a file
    /// without the measure does not.
    pub fn meets_bar(&self, passive: bool) -> bool {
        let bar = if passive { PASSIVE_BAR } else { MUSCLE_BAR };
        self.of_largest_torque.is_some_and(|e| e <= bar)
    }
}

/// An identified arm: p(q) and R_j(q) for every stimulation group, with its provenance.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Identified {
    pub schema: u32,
    pub model_name: String,
    /// `Model::content_hash` of the model the data came from.
    pub model_hash: String,
    pub settings: IdentSettings,
    pub groups: Vec<StimGroup>,
    pub data: Dataset,
    pub passive: TorqueModelData,
    pub muscles: Vec<TorqueModelData>,
    /// Model name ("passive" or a group) → held-out errors.
    pub validation: BTreeMap<String, VariantErrors>,
    pub targets_used: usize,
    pub targets_flagged: usize,
}

/// Fewest usable targets a model is fitted from: more than the 12 basis functions, so
/// that the noise level is identifiable.
const MIN_TARGETS: usize = 16;

/// Fewest usable targets when the previous identification's posterior is the prior:
/// the prior carries the basis weights, so fewer targets update them (Bayesian
/// re-identification, thesis §5.3 and issue 5).
const MIN_TARGETS_WITH_PRIOR: usize = 8;

/// RMS over `held` of the error magnitude, divided by the largest torque magnitude in
/// `held` and `training` ([`VariantErrors::of_largest_torque`]).
fn error_of_largest(model: &TorqueModel, held: &[TorquePair], training: &[TorquePair]) -> f64 {
    let norm = |t: &[f64; N_OUT]| t.iter().map(|v| v * v).sum::<f64>().sqrt();
    let largest = held
        .iter()
        .chain(training)
        .map(|(_, t)| norm(t))
        .fold(0.0, f64::max);
    let sq: f64 = held
        .iter()
        .map(|(q, t)| {
            let p = model.predict_mean(q);
            (0..N_OUT).map(|k| (p[k] - t[k]).powi(2)).sum::<f64>()
        })
        .sum();
    if largest > 0.0 && !held.is_empty() {
        (sq / held.len() as f64).sqrt() / largest
    } else {
        f64::NAN
    }
}

fn rel_error(model: &TorqueModel, samples: &[TorquePair]) -> f64 {
    let (mut err, mut mag) = (0.0, 0.0);
    for (q, t) in samples {
        let p = model.predict_mean(q);
        for k in 0..N_OUT {
            err += (p[k] - t[k]).powi(2);
            mag += t[k].powi(2);
        }
    }
    if mag > 0.0 {
        (err / mag).sqrt()
    } else {
        f64::NAN
    }
}

/// The relative error (as in [`Identified::validation`]) of each of `id`'s stored
/// models on other data, e.g. a later session's check targets: "passive" and each group.
pub fn errors_on(id: &Identified, samples: &[Sample]) -> Result<BTreeMap<String, f64>, IdentError> {
    let (passive, muscles) = id.torque_models()?;
    let mut out = BTreeMap::new();
    out.insert(
        "passive".to_string(),
        rel_error(&passive, &passive_pairs(samples)),
    );
    for (g, (group, model)) in id.groups.iter().zip(&muscles).enumerate() {
        out.insert(
            group.name.clone(),
            rel_error(model, &group_pairs(samples, g)),
        );
    }
    Ok(out)
}

/// Mean of the finite values (NaN when there are none).
pub fn mean_error(errors: impl IntoIterator<Item = f64>) -> f64 {
    let (sum, n) = errors
        .into_iter()
        .filter(|e| e.is_finite())
        .fold((0.0, 0usize), |(s, n), e| (s + e, n + 1));
    if n == 0 { f64::NAN } else { sum / n as f64 }
}

/// A training or validation pair: configuration (rad) and torque (N·m).
pub type TorquePair = (ConfigAngles, [f64; 4]);

/// The usable (configuration, torque) pairs of the passive model p(q) in `data`.
pub fn passive_pairs(data: &[Sample]) -> Vec<TorquePair> {
    data.iter()
        .filter(|s| s.flag.is_none())
        .map(|s| (s.config_rad, s.passive_nm))
        .collect()
}

/// The usable (configuration, torque) pairs of group g's R_g(q) in `data`: the thesis's
/// R_g = τ₀ − τ_g (§5.3), at the passive configuration q₀.
///
/// The PI protocol holds the wrist, not the arm: under stimulation the arm turns about
/// the shoulder–wrist axis (tens of degrees for the deltoids) and the biceps supinates
/// the forearm, so τ_g is measured at another configuration q_g. The pair is still
/// labelled q₀, because that is the question the controller asks: how the torque needed
/// to hold posture q₀ changes when group g is stimulated there. Taking the pair at q_g
/// instead, with R_g(q_g) = p̂(q_g) − τ_g, was tried: its held-out error is lower, but
/// it puts the data off the postures the controller holds, and the static controller
/// then held 4–8 % of the feasibility grid instead of 20 % (default arm, λ = 50).
pub fn group_pairs(data: &[Sample], g: usize) -> Vec<TorquePair> {
    data.iter()
        .filter(|s| s.flag.is_none())
        .filter_map(|s| {
            let (_, tau) = s.groups_hold.get(g).copied().flatten()?;
            Some((s.config_rad, [0, 1, 2, 3].map(|k| s.passive_nm[k] - tau[k])))
        })
        .collect()
}

/// Fit p(q) and every R_j(q), with `options` for the stored (semiparametric) models,
/// and score all three variants on the held-out data. `priors` warm-starts each model
/// (passive first, then the groups) from a previous identification.
pub fn fit(
    model: &Model,
    settings: &IdentSettings,
    groups: &[StimGroup],
    data: Dataset,
    options: &FitOptions,
    priors: Option<&Identified>,
) -> Result<Identified, IdentError> {
    let training = std::iter::once(passive_pairs(&data.training))
        .chain((0..groups.len()).map(|g| group_pairs(&data.training, g)))
        .collect();
    fit_pairs(model, settings, groups, data, training, options, priors)
}

/// [`fit`] on given training pairs (the passive model's, then one list per group)
/// instead of those of `data.training`; `data` is still what is stored and validated
/// against. Re-identification adds pseudo-observations of the previous model here.
pub fn fit_pairs(
    model: &Model,
    settings: &IdentSettings,
    groups: &[StimGroup],
    data: Dataset,
    training: Vec<Vec<TorquePair>>,
    options: &FitOptions,
    priors: Option<&Identified>,
) -> Result<Identified, IdentError> {
    if training.len() != groups.len() + 1 {
        return Err(IdentError::Corrupt(format!(
            "{} training sets for {} models",
            training.len(),
            groups.len() + 1
        )));
    }
    let names: Vec<String> = std::iter::once("passive".to_string())
        .chain(groups.iter().map(|g| g.name.clone()))
        .collect();
    let fit_one = |m: usize,
                   train: &[TorquePair],
                   variant: Variant,
                   start: Option<HyperFit>|
     -> Result<TorqueModel, IdentError> {
        let needed = if priors.is_some() {
            MIN_TARGETS_WITH_PRIOR
        } else {
            MIN_TARGETS
        };
        if train.len() < needed {
            return Err(IdentError::TooFewTargets {
                model: names[m].clone(),
                used: train.len(),
                needed,
            });
        }
        let mut opts = options.clone();
        opts.variant = variant;
        if let (Some(prev), Variant::Semiparametric) = (priors, variant) {
            let prev_model = if m == 0 {
                Some(&prev.passive)
            } else {
                prev.muscles.get(m - 1)
            };
            if let Some(p) = prev_model.and_then(|d| TorqueModel::from_data(d.clone()).ok()) {
                opts.priors = p.posterior_priors();
                if let Some(h) = p.hyperparameters() {
                    opts.hyper = HyperFit::WarmStart(h);
                }
            }
        }
        if let Some(h) = start {
            opts.hyper = h;
        }
        let inputs: Vec<ConfigAngles> = train.iter().map(|p| p.0).collect();
        let outputs: Vec<[f64; 4]> = train.iter().map(|p| p.1).collect();
        TorqueModel::fit(&inputs, &outputs, &opts).map_err(|source| IdentError::Fit {
            model: names[m].clone(),
            source,
        })
    };
    // The three variants of one model. The GP-only and parametric-only fits come first:
    // the semiparametric search also starts from the GP-only hyperparameters, and keeps
    // whichever start reaches the higher marginal likelihood. From the data-driven start
    // alone, L-BFGS often settles where the SE part has collapsed into noise (then
    // semiparametric = parametric).
    let fit_variants = |m: usize, train: &[TorquePair]| -> Result<[TorqueModel; 3], IdentError> {
        let (parametric, gp_only) = rayon::join(
            || fit_one(m, train, Variant::ParametricOnly, None),
            || fit_one(m, train, Variant::GpOnly, None),
        );
        let (parametric, gp_only) = (parametric?, gp_only?);
        let (plain, warm) = rayon::join(
            || fit_one(m, train, Variant::Semiparametric, None),
            || {
                gp_only
                    .hyperparameters()
                    .map(|h| {
                        fit_one(
                            m,
                            train,
                            Variant::Semiparametric,
                            Some(HyperFit::WarmStart(h)),
                        )
                    })
                    .transpose()
            },
        );
        let plain = plain?;
        let lml = |t: &TorqueModel| {
            t.log_marginal_likelihood()
                .map_or(f64::NEG_INFINITY, |l| l.iter().sum())
        };
        let semi = match warm? {
            Some(w) if lml(&w) > lml(&plain) => w,
            _ => plain,
        };
        Ok([semi, parametric, gp_only])
    };
    let passive_fits = fit_variants(0, &training[0])?;
    let group_fits: Vec<[TorqueModel; 3]> = (0..groups.len())
        .into_par_iter()
        .map(|g| fit_variants(g + 1, &training[g + 1]))
        .collect::<Result<_, _>>()?;
    let mut validation = BTreeMap::new();
    let score =
        |fits: &[TorqueModel; 3], held: &[TorquePair], training: &[TorquePair]| VariantErrors {
            semiparametric: rel_error(&fits[0], held),
            parametric: rel_error(&fits[1], held),
            gp: rel_error(&fits[2], held),
            of_largest_torque: Some(error_of_largest(&fits[0], held, training)),
        };
    validation.insert(
        names[0].clone(),
        score(&passive_fits, &passive_pairs(&data.held_out), &training[0]),
    );
    for (g, fits) in group_fits.iter().enumerate() {
        validation.insert(
            names[g + 1].clone(),
            score(fits, &group_pairs(&data.held_out, g), &training[g + 1]),
        );
    }
    let targets_flagged = data.training.iter().filter(|s| s.flag.is_some()).count();
    let [passive, ..] = passive_fits;
    Ok(Identified {
        schema: IDENT_SCHEMA,
        model_name: model.name.clone(),
        model_hash: model.content_hash(),
        settings: settings.clone(),
        groups: groups.to_vec(),
        targets_used: data.training.len() - targets_flagged,
        targets_flagged,
        data,
        passive: passive.into_data(),
        muscles: group_fits
            .into_iter()
            .map(|[semi, ..]| semi.into_data())
            .collect(),
        validation,
    })
}

impl Identified {
    pub fn to_json(&self) -> String {
        serde_json::to_string_pretty(self).unwrap_or_default()
    }

    /// Parse and check an identified-model file; the torque models are rebuilt (and so
    /// validated) by [`Identified::torque_models`].
    pub fn from_json(text: &str) -> Result<Identified, IdentError> {
        let id: Identified = crate::model::parse_json(text)
            .map_err(|(path, msg)| IdentError::Corrupt(format!("at `{path}`: {msg}")))?;
        if id.schema != IDENT_SCHEMA {
            return Err(IdentError::Corrupt(format!(
                "schema {} (expected {IDENT_SCHEMA})",
                id.schema
            )));
        }
        if id.muscles.len() != id.groups.len() {
            return Err(IdentError::Corrupt(format!(
                "{} muscle models for {} groups",
                id.muscles.len(),
                id.groups.len()
            )));
        }
        id.torque_models()?;
        Ok(id)
    }

    /// The passive model and one model per group, ready to predict.
    pub fn torque_models(&self) -> Result<(TorqueModel, Vec<TorqueModel>), IdentError> {
        let rebuild = |name: &str, d: &TorqueModelData| {
            TorqueModel::from_data(d.clone()).map_err(|source| IdentError::Fit {
                model: name.to_string(),
                source,
            })
        };
        let passive = rebuild("passive", &self.passive)?;
        let muscles = self
            .groups
            .iter()
            .zip(&self.muscles)
            .map(|(g, d)| rebuild(&g.name, d))
            .collect::<Result<Vec<_>, _>>()?;
        Ok((passive, muscles))
    }

    /// The training pairs of every model: the passive one first, then one per group.
    pub fn training_pairs(&self) -> Result<Vec<Vec<TorquePair>>, IdentError> {
        Ok(std::iter::once(passive_pairs(&self.data.training))
            .chain((0..self.groups.len()).map(|g| group_pairs(&self.data.training, g)))
            .collect())
    }

    /// Check that this identification belongs to `model`.
    pub fn check_model(&self, model: &Model) -> Result<(), IdentError> {
        let h = model.content_hash();
        if h == self.model_hash {
            Ok(())
        } else {
            Err(IdentError::WrongModel {
                expected: format!("{} ({h})", model.name),
                found: format!("{} ({})", self.model_name, self.model_hash),
            })
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn set_ups_expand_to_their_channels() {
        let model = crate::model::default_arm::default_model();
        let names = |list: &[&str]| -> Vec<String> {
            let list: Vec<String> = list.iter().map(|s| s.to_string()).collect();
            stim_groups(&model, &list)
                .unwrap()
                .into_iter()
                .map(|g| g.name)
                .collect()
        };
        assert_eq!(names(&["thesis"]), ["triceps", "anterior_deltoid"]);
        assert_eq!(names(&["schearer9"]), names(&[]));
        assert_eq!(names(&[]).len(), 9);
        assert_eq!(
            names(&["thesis", "biceps"]),
            ["triceps", "anterior_deltoid", "biceps"]
        );
        let delt = stim_groups(&model, &["anterior_deltoid".to_string()]).unwrap();
        assert_eq!(delt[0].elements, ["delt_ant"]);
        let err = |list: &[&str]| {
            let list: Vec<String> = list.iter().map(|s| s.to_string()).collect();
            stim_groups(&model, &list).unwrap_err().to_string()
        };
        assert!(err(&["thesis", "triceps"]).contains("`triceps` is named twice"));
        assert!(err(&["nope"]).contains("`nope`"));
    }

    #[test]
    fn settings_overrides_change_only_what_they_name() {
        assert_eq!(
            IdentSettings::from_json_overrides("{}").unwrap(),
            IdentSettings::default()
        );
        let s = IdentSettings::from_json_overrides(
            r#"{"grid": {"counts": [6, 5, 4]}, "protocol": {"max_du_per_step": 0.005}, "held_out_per_axis": 2}"#,
        )
        .unwrap();
        let mut want = IdentSettings::default();
        want.grid.counts = [6, 5, 4];
        want.protocol.max_du_per_step = 0.005;
        want.held_out_per_axis = 2;
        assert_eq!(s, want);
    }

    #[test]
    fn bad_settings_name_the_field() {
        for (text, needle) in [
            (r#"{"protocol": {"kp": 1}}"#, "kp"),
            (r#"{"grdi": {}}"#, "grdi"),
            (r#"{"protocol": {"h_s": -0.001}}"#, "protocol.h_s"),
            (r#"{"protocol": {"approach_s": 5}}"#, "protocol.approach_s"),
            (r#"{"grid": {"counts": [4, 0, 4]}}"#, "counts"),
            (r#"{"grid": {"x_m": [0.1, 0.1]}}"#, "x_m"),
            (r#"{"held_out_per_axis": 0}"#, "held_out_per_axis"),
            (r#"{"protocol": {"h_s": "fast"}}"#, "invalid type"),
            ("[1, 2]", "JSON object"),
            ("{", "EOF"),
        ] {
            let err = IdentSettings::from_json_overrides(text)
                .unwrap_err()
                .to_string();
            assert!(err.contains(needle), "`{needle}` not in `{err}` for {text}");
        }
    }
}
