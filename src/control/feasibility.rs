//! The feasibility map (thesis §6.1): which wrist positions the static controller can hold
//! with the identified models.
//!
//! A grid of targets (960 by default, 12 × 10 × 8 over the identification grid's box) is
//! tried one by one: the inverse kinematics gives the configuration (from the closest
//! passive hold of the identification), the arm starts at rest there, and the static
//! controller holds it for `hold_s` with the auxiliary hand force during the first
//! steps. A point is feasible when the mean wrist error over the last 10 % of the hold is
//! under the tolerance. Points are independent, so they run in parallel (rayon) with the
//! result in grid order.

use super::ik::wrist_ik;
use super::path::FeasibleSet;
use super::statics::{ArmKnowledge, ControlError, ControllerSettings, Goal, LoopSettings, invalid};
use super::treatment::{PatientSide, TreatmentLoop};
use crate::ident::config::config_angles;
use crate::ident::identify::Identified;
use crate::ident::targets::GridSpec;
use crate::sim::Plant;
use crate::sim::kinematics::distance_m;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

/// Version of the feasibility-map file.
pub const FEASIBILITY_SCHEMA: u32 = 1;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FeasibilitySettings {
    /// The grid, before the identification's shift to the model's shoulder.
    pub grid: GridSpec,
    /// Largest mean wrist error of a held point (m).
    pub tolerance_m: f64,
    pub hold_s: f64,
    #[serde(rename = "loop")]
    pub loop_settings: LoopSettings,
    pub controller: ControllerSettings,
}

impl Default for FeasibilitySettings {
    fn default() -> Self {
        FeasibilitySettings {
            grid: GridSpec {
                counts: [12, 10, 8],
                ..GridSpec::default()
            },
            tolerance_m: 0.02,
            hold_s: 1.0,
            loop_settings: LoopSettings::default(),
            controller: ControllerSettings::default(),
        }
    }
}

impl FeasibilitySettings {
    pub fn validate(&self) -> Result<(), ControlError> {
        self.grid
            .validate()
            .map_err(|e| invalid("grid", e.to_string()))?;
        if !(self.tolerance_m > 0.0 && self.tolerance_m.is_finite()) {
            return Err(invalid("tolerance_m", "must be finite and > 0"));
        }
        if !(self.hold_s > 0.0 && self.hold_s <= 60.0) {
            return Err(invalid("hold_s", "must be in (0, 60] s"));
        }
        self.loop_settings.validate()
    }
}

/// One tried target.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FeasiblePoint {
    /// The target (m, thorax frame).
    pub wrist_m: [f64; 3],
    /// The plant's joint angles the inverse kinematics gave (rad).
    pub q_rad: Vec<f64>,
    /// Their configuration angles (rad), the controller's q_d.
    pub config_rad: [f64; 5],
    pub feasible: bool,
    /// Mean wrist error over the last 10 % of the hold (m); `None` if it was not run.
    pub hold_error_m: Option<f64>,
    /// Why the point is not feasible, if it is not.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub reason: Option<String>,
}

impl FeasiblePoint {
    pub fn goal(&self) -> Goal {
        Goal {
            wrist_m: self.wrist_m,
            config_rad: self.config_rad,
            q_rad: self.q_rad.clone(),
        }
    }
}

/// A feasibility map and the identification it belongs to.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FeasibilityMap {
    pub schema: u32,
    pub model_hash: String,
    /// [`super::statics::ident_hash`] of the identification used.
    pub ident_hash: String,
    pub settings: FeasibilitySettings,
    pub points: Vec<FeasiblePoint>,
}

impl FeasibilityMap {
    pub fn to_json(&self) -> String {
        serde_json::to_string_pretty(self).unwrap_or_default()
    }

    pub fn from_json(text: &str) -> Result<FeasibilityMap, ControlError> {
        let map: FeasibilityMap = crate::model::parse_json(text)
            .map_err(|(path, msg)| invalid(format!("feasibility map at `{path}`"), msg))?;
        if map.schema != FEASIBILITY_SCHEMA {
            return Err(invalid(
                "schema",
                format!("{} (expected {FEASIBILITY_SCHEMA})", map.schema),
            ));
        }
        for (i, p) in map.points.iter().enumerate() {
            if p.wrist_m
                .iter()
                .chain(&p.config_rad)
                .chain(&p.q_rad)
                .any(|v| !v.is_finite())
            {
                return Err(invalid(format!("points[{i}]"), "non-finite value"));
            }
        }
        Ok(map)
    }

    /// Check that the map was built with these identified models.
    pub fn check(&self, knowledge: &ArmKnowledge) -> Result<(), ControlError> {
        if self.ident_hash == knowledge.ident_hash {
            Ok(())
        } else {
            Err(ControlError::WrongFeasibilityMap {
                expected: knowledge.ident_hash.clone(),
                found: self.ident_hash.clone(),
            })
        }
    }

    pub fn feasible(&self) -> impl Iterator<Item = (usize, &FeasiblePoint)> {
        self.points.iter().enumerate().filter(|(_, p)| p.feasible)
    }

    /// The feasible points as a planning set, with each one's index in `points`.
    pub fn feasible_set(&self) -> Result<(Vec<usize>, FeasibleSet), ControlError> {
        let indices: Vec<usize> = self.feasible().map(|(i, _)| i).collect();
        let wrists: Vec<[f64; 3]> = indices.iter().map(|&i| self.points[i].wrist_m).collect();
        Ok((indices, FeasibleSet::new(&wrists)?))
    }
}

/// Makes the patient side of each hold: the thesis's paralysed subject
/// ([`PatientSide::paralysed`]), or a patient whose own effort is in the loop (the
/// thesis's stroke set-up, where 2 stimulated muscles alone hold nothing).
pub type SideFactory<'a> = dyn Fn() -> Result<PatientSide<'a>, ControlError> + Sync + 'a;

/// Hold `goal` from rest at joint angles `q` for `hold_s` with the thesis's simulated
/// subject ([`PatientSide::paralysed`]) in the one treatment loop: the mean wrist error
/// over the last 10 % of the hold's updates (m).
pub fn hold_error(
    plant: &Plant,
    knowledge: &ArmKnowledge,
    q: &[f64],
    goal: &Goal,
    settings: &FeasibilitySettings,
) -> Result<f64, ControlError> {
    let side = PatientSide::paralysed(knowledge.ngroups());
    hold_error_with(plant, knowledge, q, goal, settings, side)
}

/// [`hold_error`] with another patient side.
pub fn hold_error_with(
    plant: &Plant,
    knowledge: &ArmKnowledge,
    q: &[f64],
    goal: &Goal,
    settings: &FeasibilitySettings,
    side: PatientSide<'_>,
) -> Result<f64, ControlError> {
    let mut lp = TreatmentLoop::placed(
        plant,
        knowledge,
        settings.loop_settings.clone(),
        settings.controller.clone(),
        side,
        q,
    )?;
    lp.set_goal(goal.clone());
    let updates = (settings.hold_s * settings.loop_settings.update_hz)
        .round()
        .max(1.0) as usize;
    let window = (updates / 10).max(1);
    let mut sum = 0.0;
    for k in 0..updates {
        lp.tick(None)?;
        if k + window >= updates {
            sum += distance_m(&lp.wrist_m(), &goal.wrist_m);
        }
    }
    Ok(sum / window as f64)
}

/// Build the map. `progress` gets (finished, total).
pub fn build_map(
    plant: &Plant,
    id: &Identified,
    knowledge: &ArmKnowledge,
    settings: &FeasibilitySettings,
    progress: &(dyn Fn(usize, usize) + Sync),
) -> Result<FeasibilityMap, ControlError> {
    let never = std::sync::atomic::AtomicBool::new(false);
    build_map_cancellable(plant, id, knowledge, settings, progress, &never)
}

/// [`build_map`], stopping with [`ControlError::Cancelled`] once `cancel` is set: each
/// point checks it before its inverse kinematics and hold, so a cancelled map frees the
/// pool within about one point per thread.
pub fn build_map_cancellable(
    plant: &Plant,
    id: &Identified,
    knowledge: &ArmKnowledge,
    settings: &FeasibilitySettings,
    progress: &(dyn Fn(usize, usize) + Sync),
    cancel: &std::sync::atomic::AtomicBool,
) -> Result<FeasibilityMap, ControlError> {
    let m = knowledge.ngroups();
    let paralysed = move || Ok(PatientSide::paralysed(m));
    build_map_with(plant, id, knowledge, settings, &paralysed, progress, cancel)
}

/// [`build_map_cancellable`] with the patient side of [`SideFactory`] in every hold.
pub fn build_map_with(
    plant: &Plant,
    id: &Identified,
    knowledge: &ArmKnowledge,
    settings: &FeasibilitySettings,
    side: &SideFactory<'_>,
    progress: &(dyn Fn(usize, usize) + Sync),
    cancel: &std::sync::atomic::AtomicBool,
) -> Result<FeasibilityMap, ControlError> {
    use std::sync::atomic::Ordering;
    settings.validate()?;
    let targets = settings
        .grid
        .points(id.data.grid_offset_m)
        .map_err(|e| invalid("grid", e.to_string()))?;
    let seeds: Vec<(&[f64; 3], &[f64])> = id
        .data
        .training
        .iter()
        .filter(|s| s.flag.is_none() && s.q_rad.len() == plant.ndof())
        .map(|s| (&s.target_m, s.q_rad.as_slice()))
        .collect();
    if seeds.is_empty() {
        return Err(invalid(
            "ident",
            "no usable passive hold to seed the inverse kinematics",
        ));
    }
    let total = targets.len();
    let done = std::sync::atomic::AtomicUsize::new(0);
    let points: Option<Vec<FeasiblePoint>> = targets
        .par_iter()
        .map(|&t| {
            if cancel.load(Ordering::Relaxed) {
                return None;
            }
            let p = try_point(plant, knowledge, settings, side, &seeds, t);
            let k = done.fetch_add(1, Ordering::Relaxed) + 1;
            progress(k, total);
            Some(p)
        })
        .collect();
    let Some(points) = points.filter(|_| !cancel.load(Ordering::Relaxed)) else {
        return Err(ControlError::Cancelled);
    };
    Ok(FeasibilityMap {
        schema: FEASIBILITY_SCHEMA,
        model_hash: plant.model().content_hash(),
        ident_hash: knowledge.ident_hash.clone(),
        settings: settings.clone(),
        points,
    })
}

fn try_point(
    plant: &Plant,
    knowledge: &ArmKnowledge,
    settings: &FeasibilitySettings,
    side: &SideFactory<'_>,
    seeds: &[(&[f64; 3], &[f64])],
    target_m: [f64; 3],
) -> FeasiblePoint {
    let seed = seeds
        .iter()
        .min_by(|a, b| distance_m(a.0, &target_m).total_cmp(&distance_m(b.0, &target_m)))
        .map(|s| s.1)
        .unwrap_or_default();
    let fail = |q: Vec<f64>, why: String| FeasiblePoint {
        wrist_m: target_m,
        config_rad: if q.len() == plant.ndof() {
            config_angles(plant, &q)
        } else {
            [0.0; 5]
        },
        q_rad: q,
        feasible: false,
        hold_error_m: None,
        reason: Some(why),
    };
    let q = match wrist_ik(plant, target_m, seed, 1e-4) {
        Ok(q) => q,
        Err(e) => return fail(seed.to_vec(), e.to_string()),
    };
    let goal = Goal {
        wrist_m: target_m,
        config_rad: config_angles(plant, &q),
        q_rad: q.clone(),
    };
    let held = side().and_then(|side| hold_error_with(plant, knowledge, &q, &goal, settings, side));
    match held {
        Ok(err) => FeasiblePoint {
            wrist_m: target_m,
            config_rad: goal.config_rad,
            q_rad: q,
            feasible: err <= settings.tolerance_m,
            hold_error_m: Some(err),
            reason: (err > settings.tolerance_m).then(|| {
                format!(
                    "held {:.1} mm from the target (tolerance {:.1} mm)",
                    err * 1e3,
                    settings.tolerance_m * 1e3
                )
            }),
        },
        Err(e) => fail(q, format!("the hold failed: {e}")),
    }
}
