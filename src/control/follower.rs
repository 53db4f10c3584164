//! Quasi-static path following (thesis §6.2; Wolf & Schearer 2019): a reach as a chain of
//! feasible static positions, each held by the static controller in turn.
//!
//! The plan comes from [`super::path`] over the feasible points of the map. The plant
//! steps at h = 3 ms; stimulation is recomputed at `update_hz` (30 Hz) and held between
//! updates; the goal moves to the next waypoint every `time_switch_s` (1.3 s). A waypoint
//! not reached within the tolerance at its switch is given up to `retries` more periods,
//! then the follower moves on or, if so configured, stops.

use super::feasibility::FeasibilityMap;
use super::path::{PathOptions, PathStart};
use super::statics::{ArmKnowledge, ControlError, ControllerSettings, Goal, LoopSettings, invalid};
use super::treatment::{PatientSide, TreatmentLoop};
use crate::sim::Plant;
use crate::sim::kinematics::distance_m;
use crate::stim::StimCommand;
use serde::{Deserialize, Serialize};

/// What the follower does with a waypoint it cannot reach after its retries.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum OnMiss {
    MoveOn,
    Stop,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FollowerSettings {
    pub path: PathOptions,
    /// Time on each waypoint (s); Wolf & Schearer use 1.3 s.
    pub time_switch_s: f64,
    /// Time over which the goal glides from one waypoint to the next (s); 0 jumps. A step
    /// of the goal is a step of the PID's force and of q_d, which rings at the loop's
    /// 2–3 Hz (issue 22). On the default arm, 20 starts at least 25 cm from each of the
    /// 960-point map's extreme feasible points (`fesarm control reach`), 0 against 0.6 s:
    /// lowest z 26.5 against 15.4 mm median, 25 against 95 % success; the issue-4 target
    /// 10.8 against 6.1 mm (100 % both); the largest change of u in one update 0.61–0.76
    /// against 0.29–0.58. 1.0 s is no better and slower.
    pub goal_ramp_s: f64,
    /// Extra periods for a waypoint missed at its switch.
    pub retries: usize,
    pub on_miss: OnMiss,
    /// Success: the final wrist error is under this (m).
    pub tolerance_m: f64,
    #[serde(rename = "loop")]
    pub loop_settings: LoopSettings,
    pub controller: ControllerSettings,
}

impl Default for FollowerSettings {
    fn default() -> Self {
        FollowerSettings {
            path: PathOptions {
                tolerance_m: 0.02,
                ..PathOptions::default()
            },
            time_switch_s: 1.3,
            goal_ramp_s: 0.6,
            retries: 2,
            on_miss: OnMiss::MoveOn,
            tolerance_m: 0.02,
            loop_settings: LoopSettings::default(),
            controller: ControllerSettings::default(),
        }
    }
}

impl FollowerSettings {
    pub fn validate(&self) -> Result<(), ControlError> {
        if !(self.time_switch_s > 0.0 && self.time_switch_s <= 60.0) {
            return Err(invalid("time_switch_s", "must be in (0, 60] s"));
        }
        if !(self.goal_ramp_s >= 0.0 && self.goal_ramp_s <= self.time_switch_s) {
            return Err(invalid("goal_ramp_s", "must be in [0, time_switch_s]"));
        }
        if self.retries > 100 {
            return Err(invalid("retries", "at most 100"));
        }
        if !(self.tolerance_m > 0.0 && self.tolerance_m.is_finite()) {
            return Err(invalid("tolerance_m", "must be finite and > 0"));
        }
        self.loop_settings.validate()
    }
}

/// One sample of a reach, at each stimulation update.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TracePoint {
    pub t_s: f64,
    pub wrist_m: [f64; 3],
    /// The plant's joint angles (rad).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub q_rad: Vec<f64>,
    /// Index of the waypoint being held.
    pub waypoint: usize,
    /// Distance to that waypoint (m).
    pub error_m: f64,
    /// The group excitations the passed commands deliver.
    pub u: Vec<f64>,
    /// What the stimulation policy decided, before recruitment and the limiter.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub u_fes: Vec<f64>,
    #[serde(default)]
    pub voluntary_share: f64,
    /// The commands the limiter passed, one per group.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub commands: Vec<StimCommand>,
}

/// The outcome and metrics of one reach (§6.2).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ReachResult {
    pub start_m: [f64; 3],
    pub target_m: [f64; 3],
    /// The planned waypoints, the start first.
    pub waypoints_m: Vec<[f64; 3]>,
    /// ‖wrist − target‖ at the end (m).
    pub final_error_m: f64,
    /// RMS over the updates of the distance to the waypoint being held (m).
    pub path_rms_error_m: f64,
    /// First time the wrist was within the tolerance of the target (s).
    pub time_to_target_s: Option<f64>,
    pub success: bool,
    /// Whether the follower stopped at a missed waypoint (`OnMiss::Stop`).
    pub stopped: bool,
    /// Why the trial ended early, if the plant failed (a diverged simulation).
    pub fault: Option<String>,
    pub duration_s: f64,
    /// ∫u dt per group (s).
    pub stimulation_s: Vec<f64>,
    /// Largest change of any group's u at one update.
    pub max_du: f64,
    pub trace: Vec<TracePoint>,
}

/// Reach from feasible point `start` of `map` to `target_m` with the thesis's simulated
/// subject ([`PatientSide::paralysed`]).
pub fn reach(
    plant: &Plant,
    knowledge: &ArmKnowledge,
    map: &FeasibilityMap,
    start: usize,
    target_m: [f64; 3],
    settings: &FollowerSettings,
) -> Result<ReachResult, ControlError> {
    let side = PatientSide::paralysed(knowledge.ngroups());
    reach_with(plant, knowledge, map, start, target_m, settings, side)
}

/// [`reach`] with `side` in the loop: a patient, their EMG and the policy that decides
/// their stimulation ([`super::therapy`]). Every update runs the one
/// [`TreatmentLoop`]; the trace records the commands the limiter passed.
pub fn reach_with(
    plant: &Plant,
    knowledge: &ArmKnowledge,
    map: &FeasibilityMap,
    start: usize,
    target_m: [f64; 3],
    settings: &FollowerSettings,
    side: PatientSide<'_>,
) -> Result<ReachResult, ControlError> {
    settings.validate()?;
    map.check(knowledge)?;
    let (feasible, set) = map.feasible_set()?;
    let Some(start_pos) = feasible.iter().position(|&i| i == start) else {
        let start_m = map.points.get(start).map_or([f64::NAN; 3], |p| p.wrist_m);
        return Err(ControlError::InfeasibleStart {
            start_m,
            reason: match map.points.get(start) {
                None => format!("no point {start} in a map of {}", map.points.len()),
                Some(p) => p.reason.clone().unwrap_or_else(|| "not feasible".into()),
            },
        });
    };
    let (_, miss) = set.nearest(target_m)?;
    if miss > settings.tolerance_m {
        return Err(ControlError::Unreachable {
            target_m,
            miss_m: miss,
        });
    }
    let path = set.find_path(PathStart::Index(start_pos), target_m, &settings.path)?;
    let points: Vec<&super::feasibility::FeasiblePoint> = path
        .indices
        .iter()
        .map(|&k| &map.points[feasible[k]])
        .collect();
    let first = points[0];
    let mut lp = TreatmentLoop::placed(
        plant,
        knowledge,
        settings.loop_settings.clone(),
        settings.controller.clone(),
        side,
        &first.q_rad,
    )?;
    let update_hz = settings.loop_settings.update_hz;
    let period_s = 1.0 / update_hz;
    let period_updates = (settings.time_switch_s * update_hz).round().max(1.0) as usize;
    let ramp_updates = (settings.goal_ramp_s * update_hz).round() as usize;
    let m = knowledge.ngroups();
    let mut stimulation_s = vec![0.0; m];
    let mut max_du = 0.0f64;
    let mut u_prev = vec![0.0; m];
    let mut trace = Vec::new();
    let mut time_to_target = None;
    let mut stopped = false;
    let mut fault = None;
    let last = points.len() - 1;
    // Waypoint 0 is the start itself: the reach begins by heading for waypoint 1.
    let mut k = if last == 0 { 0 } else { 1 };
    'waypoints: loop {
        let goal = points[k].goal();
        let from = points[k.saturating_sub(1)].goal();
        let mut tries = 0;
        loop {
            for update in 0..period_updates {
                // The goal glides from the previous waypoint over the first `goal_ramp_s`
                // (smoothstep), so that a switch is not a step in q_d.
                let aim = if tries == 0 && update < ramp_updates {
                    let r = update as f64 / ramp_updates as f64;
                    glide(&from, &goal, r * r * (3.0 - 2.0 * r))
                } else {
                    goal.clone()
                };
                lp.set_goal(aim);
                let tick = match lp.tick(None) {
                    Ok(t) => t,
                    Err(e) => {
                        fault = Some(e.to_string());
                        break 'waypoints;
                    }
                };
                for g in 0..m {
                    stimulation_s[g] += tick.u_applied[g] * period_s;
                    max_du = max_du.max((tick.u_applied[g] - u_prev[g]).abs());
                }
                u_prev.copy_from_slice(&tick.u_applied);
                let w = lp.wrist_m();
                if time_to_target.is_none() && distance_m(&w, &target_m) <= settings.tolerance_m {
                    time_to_target = Some(lp.t_s());
                }
                trace.push(TracePoint {
                    t_s: lp.t_s(),
                    wrist_m: w,
                    q_rad: lp.q_rad().to_vec(),
                    waypoint: k,
                    error_m: distance_m(&w, &goal.wrist_m),
                    u: tick.u_applied,
                    u_fes: tick.u_fes,
                    voluntary_share: tick.voluntary_share,
                    commands: tick.commands,
                });
            }
            if distance_m(&lp.wrist_m(), &goal.wrist_m) <= settings.tolerance_m
                || tries >= settings.retries
            {
                break;
            }
            tries += 1;
        }
        let missed = distance_m(&lp.wrist_m(), &goal.wrist_m) > settings.tolerance_m;
        if k == last {
            break 'waypoints;
        }
        if missed && settings.on_miss == OnMiss::Stop {
            stopped = true;
            break 'waypoints;
        }
        k += 1;
    }
    // After a fault the arm's last state means nothing: the last update's wrist counts.
    let final_error_m = match (&fault, trace.last()) {
        (Some(_), Some(p)) => distance_m(&p.wrist_m, &target_m),
        _ => distance_m(&lp.wrist_m(), &target_m),
    };
    let path_rms_error_m = if trace.is_empty() {
        0.0
    } else {
        (trace.iter().map(|p| p.error_m * p.error_m).sum::<f64>() / trace.len() as f64).sqrt()
    };
    Ok(ReachResult {
        start_m: first.wrist_m,
        target_m,
        waypoints_m: path.waypoints_m.clone(),
        final_error_m,
        path_rms_error_m,
        time_to_target_s: time_to_target,
        success: !stopped && fault.is_none() && final_error_m <= settings.tolerance_m,
        fault,
        stopped,
        duration_s: lp.t_s(),
        stimulation_s,
        max_du,
        trace,
    })
}

/// The goal a fraction `w` of the way from `from` to `to`.
fn glide(from: &Goal, to: &Goal, w: f64) -> Goal {
    Goal {
        wrist_m: std::array::from_fn(|i| from.wrist_m[i] + w * (to.wrist_m[i] - from.wrist_m[i])),
        config_rad: std::array::from_fn(|i| {
            from.config_rad[i] + w * (to.config_rad[i] - from.config_rad[i])
        }),
        q_rad: from
            .q_rad
            .iter()
            .zip(&to.q_rad)
            .map(|(a, b)| a + w * (b - a))
            .collect(),
    }
}

/// Summary of several reaches (the `control reach --json` object).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ReachSummary {
    pub final_error_m: Vec<f64>,
    pub median_final_error_m: f64,
    /// Median over the trials of each trial's path RMS error (m).
    pub path_rms_error_m: f64,
    pub success_rate: f64,
    /// Mean over the trials that reached the target (s); `None` if none did.
    pub mean_time_to_target_s: Option<f64>,
    /// ∫u dt per group, summed over the trials (s).
    pub stimulation: std::collections::BTreeMap<String, f64>,
    pub max_du: f64,
}

pub fn median(values: &[f64]) -> f64 {
    let mut v: Vec<f64> = values.iter().copied().filter(|x| x.is_finite()).collect();
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

pub fn summarise(results: &[ReachResult], group_names: &[String]) -> ReachSummary {
    let finals: Vec<f64> = results.iter().map(|r| r.final_error_m).collect();
    let rms: Vec<f64> = results.iter().map(|r| r.path_rms_error_m).collect();
    let times: Vec<f64> = results.iter().filter_map(|r| r.time_to_target_s).collect();
    let mut stimulation = std::collections::BTreeMap::new();
    for (g, name) in group_names.iter().enumerate() {
        stimulation.insert(
            name.clone(),
            results
                .iter()
                .map(|r| r.stimulation_s.get(g).copied().unwrap_or(0.0))
                .sum(),
        );
    }
    let n = results.len().max(1) as f64;
    ReachSummary {
        median_final_error_m: median(&finals),
        final_error_m: finals,
        path_rms_error_m: median(&rms),
        success_rate: results.iter().filter(|r| r.success).count() as f64 / n,
        mean_time_to_target_s: (!times.is_empty())
            .then(|| times.iter().sum::<f64>() / times.len() as f64),
        stimulation,
        max_du: results.iter().map(|r| r.max_du).fold(0.0, f64::max),
    }
}

/// `count` random feasible starts at least `min_distance_m` from `target_m` from which a
/// path to the target exists (the feasible set need not be connected), seeded; distinct
/// while there are enough.
pub fn random_starts(
    map: &FeasibilityMap,
    target_m: [f64; 3],
    min_distance_m: f64,
    count: usize,
    seed: u64,
    path: &PathOptions,
) -> Result<Vec<usize>, ControlError> {
    if !(min_distance_m.is_finite() && min_distance_m >= 0.0) {
        return Err(invalid("min_distance_m", "must be finite and ≥ 0"));
    }
    let (feasible, set) = map.feasible_set()?;
    let pool: Vec<usize> = feasible
        .iter()
        .enumerate()
        .filter(|&(_, &i)| {
            let p = map.points[i].wrist_m;
            distance_m(&p, &target_m) >= min_distance_m
        })
        .filter(|&(k, _)| {
            set.find_path(PathStart::Index(k), target_m, path)
                .is_ok_and(|p| p.within_tolerance)
        })
        .map(|(_, &i)| i)
        .collect();
    if pool.is_empty() {
        return Err(invalid(
            "from",
            format!(
                "no feasible start at least {min_distance_m} m from the target has a path to it"
            ),
        ));
    }
    // Distinct starts while the pool lasts (a partial Fisher–Yates shuffle), then again
    // from the whole pool.
    let mut rng = crate::rng::SplitMix64(seed);
    let mut order = pool.clone();
    let mut starts = Vec::with_capacity(count);
    while starts.len() < count {
        let k = starts.len() % pool.len();
        if k == 0 {
            order.clone_from(&pool);
        }
        let j = k + rng.below(pool.len() - k);
        order.swap(k, j);
        starts.push(order[k]);
    }
    Ok(starts)
}
