//! A course of treatment sessions with a virtual stroke patient (issue 5, the demo's
//! job; thesis §3.4 and §6.3): the rehabilitation task is the same reach to one target
//! from a few starts, repeated, in every session, and the patient changes between
//! sessions.
//!
//! Per session: the profile drifts ([`PatientProfile::advance`]); the day's arm is
//! identified (the full protocol in the first session, [`reidentify`] after); its
//! feasibility map is built; then each (start, repetition) is reached three ways, with the
//! patient and their EMG in the one treatment loop ([`super::treatment`], with
//! [`super::therapy`]'s intent and electrodes):
//! - `emg_influenced`: the quasi-static controller on the day's model, stimulating only
//!   what the patient's own effort lacks;
//! - `emg_triggered`: a fixed pattern (the first session's model's excitation that holds
//!   the target), started when the EMG envelope crosses a threshold;
//! - `open_loop`: the first session's EMG-influenced stimulation of the same trial,
//!   replayed.
//!
//! Every trial starts with a rested patient (their fatigue and reflex state new), so the
//! three controllers meet the same patient. The patient is passive during the
//! identification protocols (stimulation only, as the thesis's protocol assumes).
//! Deterministic for a profile and seed; trials run in parallel.

use super::assist::AssistSettings;
use super::feasibility::{FeasibilityMap, FeasibilitySettings, build_map_with};
use super::follower::{FollowerSettings, ReachResult, median, random_starts, reach_with};
use super::path::PathStart;
use super::statics::{ArmKnowledge, ControlError, ControllerSettings, StaticController, invalid};
use super::therapy::{EmgSettings, HealthyIntent, VirtualEmg};
use super::treatment::{PatientSide, Stimulation};
use crate::ident::gp::FitOptions;
use crate::ident::identify::{self, IdentSettings, Identified};
use crate::ident::reident::{ReidentSettings, reidentify};
use crate::model::Model;
use crate::physio::{PatientProfile, VirtualPatient};
use crate::sim::Plant;
use crate::sim::kinematics::distance_m;
use crate::stim::{ChannelRecruitment, Recruitment, SafetyLimits, StimCommand};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// The three ways a trial is stimulated, in the report's order.
pub const CONTROLLERS: [&str; 3] = ["emg_influenced", "emg_triggered", "open_loop"];

#[derive(Debug, Clone, PartialEq)]
pub struct RehabSettings {
    /// The stimulated groups ([`identify::stim_groups`]): `thesis` (the stroke study's
    /// triceps and anterior deltoid), `schearer9`, or any list. The patient's own effort
    /// moves the 9 Schearer channels' muscles whatever is stimulated.
    pub stim: Vec<String>,
    pub sessions: usize,
    pub starts: usize,
    pub repetitions: usize,
    /// Seeds the starts and each trial's noise (the profile has its own seed).
    pub seed: u64,
    /// Starts are at least this far from the target (m).
    pub min_start_distance_m: f64,
    /// The target: this point of the first session's feasibility map grid (x, y, z index).
    pub target_grid: [usize; 3],
    pub ident: IdentSettings,
    pub reident: ReidentSettings,
    pub map: FeasibilitySettings,
    pub follower: FollowerSettings,
    pub assist: AssistSettings,
    /// EMG-triggered baseline: the envelope (fraction of MVC) that starts the pattern,
    /// and its ramp (s).
    pub trigger_threshold: f64,
    pub trigger_ramp_s: f64,
    pub emg: EmgSettings,
    /// Stimulator calibration of every channel.
    pub recruitment: ChannelRecruitment,
    /// The patient's safety limits (their `channels` is set to the group count).
    pub limits: SafetyLimits,
}

impl Default for RehabSettings {
    fn default() -> Self {
        RehabSettings {
            stim: vec!["schearer9".to_string()],
            sessions: 5,
            starts: 5,
            repetitions: 3,
            seed: 1,
            // Reaches of 20 cm or more; at 25 cm the starts crowd the top of the map
            // (the hand at shoulder height), where the weak patient drops the arm.
            min_start_distance_m: 0.20,
            // The issue-4 reaching target (tests/it/control.rs, README's Control section).
            target_grid: [8, 8, 1],
            ident: IdentSettings::default(),
            // The clinic's bar for keeping a reduced model: within 15 % on the check
            // targets (about the full protocol's own held-out error), else the full
            // protocol. At the general 30 % the second session's reduced model (15.5 %)
            // was kept and missed the task's target by 5–15 cm.
            reident: ReidentSettings {
                max_check_error: 0.15,
                ..ReidentSettings::default()
            },
            map: FeasibilitySettings::default(),
            follower: FollowerSettings::default(),
            assist: AssistSettings::default(),
            trigger_threshold: 0.05,
            trigger_ramp_s: 0.5,
            emg: EmgSettings::default(),
            recruitment: ChannelRecruitment::default(),
            limits: SafetyLimits::default(),
        }
    }
}

impl RehabSettings {
    /// The patient's limits for `groups` stimulation channels.
    pub fn patient_limits(&self, groups: usize) -> SafetyLimits {
        SafetyLimits {
            channels: groups,
            ..self.limits
        }
    }

    /// The target's index in the feasibility map's points (x fastest).
    pub fn target_index(&self) -> usize {
        let [cx, cy, _] = self.map.grid.counts;
        let [i, j, l] = self.target_grid;
        (l * cy + j) * cx + i
    }

    pub fn validate(&self) -> Result<(), ControlError> {
        for (field, n, most) in [
            ("sessions", self.sessions, 50),
            ("starts", self.starts, 100),
            ("repetitions", self.repetitions, 100),
        ] {
            if n == 0 || n > most {
                return Err(invalid(field, format!("{n}: must be in 1..={most}")));
            }
        }
        if !(self.min_start_distance_m.is_finite() && self.min_start_distance_m >= 0.0) {
            return Err(invalid("min_start_distance_m", "must be finite and ≥ 0"));
        }
        let counts = self.map.grid.counts;
        if (0..3).any(|i| self.target_grid[i] >= counts[i]) {
            return Err(invalid(
                "target_grid",
                format!("{:?} is outside the grid {counts:?}", self.target_grid),
            ));
        }
        if !(self.trigger_threshold.is_finite() && self.trigger_threshold > 0.0) {
            return Err(invalid("trigger_threshold", "must be finite and > 0"));
        }
        if !(self.trigger_ramp_s.is_finite() && self.trigger_ramp_s >= 0.0) {
            return Err(invalid("trigger_ramp_s", "must be finite and ≥ 0"));
        }
        self.recruitment
            .validate()
            .map_err(|e| invalid("recruitment", e.to_string()))?;
        self.limits
            .validate()
            .map_err(|e| invalid("limits", e.to_string()))?;
        crate::stim::StimulatorEnvelope::default()
            .check_recruitment(&self.recruitment, &self.limits)
            .map_err(|e| invalid("recruitment", e.to_string()))?;
        self.assist.validate()?;
        self.map.validate()?;
        self.follower.validate()
    }
}

/// Where the course is, for a progress display.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Stage {
    /// The unimpaired arm's identification (the source of the patient's intent).
    HealthyIdentification,
    Identification {
        session: usize,
    },
    FeasibilityMap {
        session: usize,
    },
    Trials {
        session: usize,
    },
}

/// One trial's outcome.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Trial {
    pub start: usize,
    pub repetition: usize,
    pub final_error_m: f64,
    pub success: bool,
    /// One phase of every pulse, all channels (mC).
    pub stimulation_charge_mc: f64,
    /// Mean over the updates of Σ min(û_vol, u_required) / Σ u_required.
    pub voluntary_share: f64,
    pub fault: Option<String>,
    /// Wrist position and the distance to the waypoint held, at each update (only kept
    /// for the plots: not serialised).
    #[serde(skip)]
    pub trace: Vec<TracePoint>,
    /// The commands the limiter passed at each update, one per group (written to the
    /// demo's `commands.csv`, not to the JSON).
    #[serde(skip)]
    pub commands: Vec<Vec<StimCommand>>,
}

#[derive(Debug, Clone, PartialEq)]
pub struct TracePoint {
    pub t_s: f64,
    pub wrist_m: [f64; 3],
    pub target_error_m: f64,
    pub u_total: f64,
}

/// One controller over a session's trials.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ControllerReport {
    pub median_final_error_m: f64,
    pub success_rate: f64,
    /// Mean over the trials of one trial's charge (mC, one phase).
    pub stimulation_charge: f64,
    /// Mean over the trials.
    pub voluntary_share: f64,
    pub trials: Vec<Trial>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SessionReport {
    /// 1-based.
    pub index: usize,
    /// The model version used this session: 1 for the first identification, one more
    /// per re-identification.
    pub ident_version: usize,
    /// `full` or `reduced`.
    pub protocol: String,
    pub protocol_reason: String,
    /// Mean relative held-out error of the day's models.
    pub ident_error: f64,
    /// The patient's time in the protocol (s).
    pub ident_patient_time_s: f64,
    pub feasible_points: usize,
    /// Whether the day's map held the target (the reaches aim for it either way).
    pub target_held: bool,
    /// Mean voluntary capacity over the stimulated groups of the day's profile.
    pub mean_capacity: f64,
    pub controllers: BTreeMap<String, ControllerReport>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RehabReport {
    pub target_m: [f64; 3],
    pub starts_m: Vec<[f64; 3]>,
    pub group_names: Vec<String>,
    /// The patient's limits that every command passed.
    pub limits: SafetyLimits,
    pub sessions: Vec<SessionReport>,
}

/// Run the course on `model` for the patient of `profile`.
pub fn run_course(
    model: &Model,
    profile: &PatientProfile,
    settings: &RehabSettings,
    progress: &(dyn Fn(Stage, usize, usize) + Sync),
) -> Result<RehabReport, ControlError> {
    settings.validate()?;
    profile
        .validate_for(model)
        .map_err(|e| invalid("profile", e.to_string()))?;
    let h_s = settings.follower.loop_settings.h_s;
    let fit = FitOptions::default();
    let groups = identify::stim_groups(model, &settings.stim)?;
    // The patient's intent comes from the unimpaired arm's model of all 9 channels: their
    // own effort is not confined to the stimulated muscles.
    let own_groups = identify::stim_groups(model, &[])?;
    let healthy_arm = Plant::new(model.clone())?;
    let healthy_id =
        identify::identify(&healthy_arm, &settings.ident, &own_groups, &fit, &|d, t| {
            progress(Stage::HealthyIdentification, d, t)
        })?;
    let healthy = ArmKnowledge::new(&healthy_id, &healthy_arm)?;

    let mut day_profile = profile.clone();
    let mut previous: Option<Identified> = None;
    let mut first: Option<FirstSession> = None;
    let mut sessions = Vec::with_capacity(settings.sessions);
    for index in 1..=settings.sessions {
        if index > 1 {
            day_profile = day_profile.advance();
        }
        let patient = VirtualPatient::new(model, &day_profile, h_s)
            .map_err(|e| invalid("profile", e.to_string()))?;
        let arm = patient
            .arm(model)
            .map_err(|e| invalid("profile", e.to_string()))?;
        let stage = Stage::Identification { session: index };
        let on_ident = |d: usize, t: usize| progress(stage, d, t);
        let (id, protocol, reason, patient_time_s) = match &previous {
            None => {
                let id = identify::identify(&arm, &settings.ident, &groups, &fit, &on_ident)?;
                let time = protocol_time_s(&id, &settings.ident);
                (id, "full".to_string(), "first session".to_string(), time)
            }
            Some(prev) => {
                let r = reidentify(model, &arm, prev, &settings.reident, &fit, &on_ident)?;
                (
                    r.identified,
                    r.protocol.as_str().to_string(),
                    r.reason,
                    r.patient_time_s,
                )
            }
        };
        let knowledge = ArmKnowledge::new(&id, &arm)?;
        let stage = Stage::FeasibilityMap { session: index };
        // The map of what the day's patient holds with the EMG-influenced controller:
        // their own effort in the loop, as in the trials (with the thesis's 2 muscles,
        // stimulation alone holds no point).
        let map_seed = settings.seed ^ ((index as u64) << 40) ^ 0x006d_6170;
        let side = || {
            patient_side(
                model,
                &healthy,
                &day_profile,
                settings,
                knowledge.ngroups(),
                map_seed,
                Stimulation::EmgInfluenced,
            )
        };
        let mut map = build_map_with(
            &arm,
            &id,
            &knowledge,
            &settings.map,
            &side,
            &|d, t| progress(stage, d, t),
            &std::sync::atomic::AtomicBool::new(false),
        )?;
        if first.is_none() {
            first = Some(FirstSession::new(&map, &knowledge, &arm, settings)?);
        }
        let plan = first
            .as_mut()
            .ok_or_else(|| invalid("sessions", "no first session"))?;
        let target_index = plan.target_index;
        let target_held = map.points.get(target_index).is_some_and(|p| p.feasible);
        let feasible_points = map.feasible().count();
        // The task's target stays the task's target: a day on which the map's hold test
        // misses it (a weaker arm, or a model that holds it a little further off) the
        // reaches still aim for it, and their final error says how close they came.
        if index > 1
            && let Some(p) = map.points.get_mut(target_index)
            && !p.feasible
        {
            p.feasible = true;
        }
        let (feasible, set) = map.feasible_set()?;
        // Today's map: the feasible point nearest each start (the feasible set changes
        // as the patient does).
        let starts: Vec<usize> = plan
            .starts_m
            .iter()
            .map(|s| day_start(&map, &feasible, &set, *s, plan.target_m, settings))
            .collect::<Result<_, _>>()?;
        let trials: Vec<(usize, usize)> = (0..settings.starts)
            .flat_map(|s| (0..settings.repetitions).map(move |r| (s, r)))
            .collect();
        let stage = Stage::Trials { session: index };
        let total = trials.len() * CONTROLLERS.len();
        let done = std::sync::atomic::AtomicUsize::new(0);
        let tick = || {
            let d = done.fetch_add(1, std::sync::atomic::Ordering::Relaxed) + 1;
            progress(stage, d, total);
        };
        let ctx = TrialContext {
            model,
            arm: &arm,
            healthy: &healthy,
            knowledge: &knowledge,
            map: &map,
            profile: &day_profile,
            settings,
            target_m: plan.target_m,
            session: index,
        };
        let assisted: Vec<(Trial, Vec<Vec<f64>>)> = trials
            .par_iter()
            .map(|&(s, r)| {
                let out = ctx.run(starts[s], s, r, Stimulation::EmgInfluenced);
                tick();
                out
            })
            .collect::<Result<_, _>>()?;
        if plan.replay.is_empty() {
            plan.replay = assisted.iter().map(|(_, u)| u.clone()).collect();
        }
        let baselines: Vec<(Trial, Trial)> = trials
            .par_iter()
            .enumerate()
            .map(|(k, &(s, r))| {
                let triggered = ctx.run(
                    starts[s],
                    s,
                    r,
                    Stimulation::EmgTriggered {
                        pattern: plan.trigger_pattern.clone(),
                        threshold: settings.trigger_threshold,
                        ramp_s: settings.trigger_ramp_s,
                    },
                );
                tick();
                let replayed = ctx.run(
                    starts[s],
                    s,
                    r,
                    Stimulation::OpenLoop {
                        // A first-session trial without a plan recorded nothing: no
                        // stimulation to replay.
                        pattern: if plan.replay[k].is_empty() {
                            vec![vec![0.0; knowledge.ngroups()]]
                        } else {
                            plan.replay[k].clone()
                        },
                    },
                );
                tick();
                Ok((triggered?.0, replayed?.0))
            })
            .collect::<Result<_, ControlError>>()?;
        let (triggered, replayed): (Vec<Trial>, Vec<Trial>) = baselines.into_iter().unzip();
        let mut controllers = BTreeMap::new();
        controllers.insert(
            CONTROLLERS[0].to_string(),
            summarise(assisted.into_iter().map(|(t, _)| t).collect()),
        );
        controllers.insert(CONTROLLERS[1].to_string(), summarise(triggered));
        controllers.insert(CONTROLLERS[2].to_string(), summarise(replayed));
        sessions.push(SessionReport {
            index,
            ident_version: index,
            protocol,
            protocol_reason: reason,
            ident_error: identify::mean_error(id.validation.values().map(|v| v.semiparametric)),
            ident_patient_time_s: patient_time_s,
            feasible_points,
            target_held,
            mean_capacity: mean_capacity(&day_profile, &knowledge.group_names),
            controllers,
        });
        previous = Some(id);
    }
    let plan = first.ok_or_else(|| invalid("sessions", "no session ran"))?;
    Ok(RehabReport {
        target_m: plan.target_m,
        starts_m: plan.starts_m,
        group_names: healthy.group_names.clone(),
        limits: settings.patient_limits(healthy.ngroups()),
        sessions,
    })
}

/// Today's start for the course's start `start_m`: the nearest feasible point from which
/// a path to the target exists (the feasible set need not be connected), among the 64
/// nearest; else the nearest.
fn day_start(
    map: &FeasibilityMap,
    feasible: &[usize],
    set: &super::path::FeasibleSet,
    start_m: [f64; 3],
    target_m: [f64; 3],
    settings: &RehabSettings,
) -> Result<usize, ControlError> {
    let mut by_distance: Vec<usize> = (0..feasible.len()).collect();
    by_distance.sort_by(|&a, &b| {
        let da = distance_m(&map.points[feasible[a]].wrist_m, &start_m);
        let db = distance_m(&map.points[feasible[b]].wrist_m, &start_m);
        da.total_cmp(&db)
    });
    let nearest = *by_distance
        .first()
        .ok_or_else(|| invalid("map", "no feasible point"))?;
    let k = by_distance
        .iter()
        .take(64)
        .copied()
        .find(|&k| {
            set.find_path(PathStart::Index(k), target_m, &settings.follower.path)
                .is_ok()
        })
        .unwrap_or(nearest);
    Ok(feasible[k])
}

/// What the first session fixes for the whole course.
struct FirstSession {
    /// The task's target among the map's points.
    target_index: usize,
    target_m: [f64; 3],
    starts_m: Vec<[f64; 3]>,
    /// The first session's model's excitation holding the target (the triggered pattern).
    trigger_pattern: Vec<f64>,
    /// The first session's EMG-influenced stimulation of each trial (the open-loop
    /// pattern), in trial order.
    replay: Vec<Vec<Vec<f64>>>,
}

impl FirstSession {
    fn new(
        map: &FeasibilityMap,
        knowledge: &ArmKnowledge,
        arm: &Plant,
        settings: &RehabSettings,
    ) -> Result<FirstSession, ControlError> {
        let grid_target = map
            .points
            .get(settings.target_index())
            .ok_or_else(|| invalid("target_grid", "outside the map"))?;
        // The task's target: the grid point, or where the first session's map does not
        // hold it (the thesis's 2 muscles hold less of the workspace than 9), the held
        // point nearest it.
        let held = map.feasible().count();
        if held < settings.starts + 1 {
            return Err(invalid(
                "stim",
                format!(
                    "with the groups {:?} the first session's map holds {held} of {} points: \
                     too few for a target and {} starts (the patient cannot hold the arm \
                     with these muscles and their own effort)",
                    knowledge.group_names,
                    map.points.len(),
                    settings.starts
                ),
            ));
        }
        let target_index = if grid_target.feasible {
            settings.target_index()
        } else {
            // At least starts + 1 points are held (above), so the set is not empty.
            let (feasible, set) = map.feasible_set()?;
            feasible[set.nearest(grid_target.wrist_m)?.0]
        };
        let target = &map.points[target_index];
        let starts = random_starts(
            map,
            target.wrist_m,
            settings.min_start_distance_m,
            settings.starts,
            settings.seed,
            &settings.follower.path,
        )?;
        // The static feedforward that holds the target: R̂ u = p̂ at q_d, no feedback.
        let mut ctl = StaticController::new(knowledge, ControllerSettings::feedforward())?;
        let goal = target.goal();
        let pattern = ctl.update(arm, &target.q_rad, &goal, 0.0)?.u;
        Ok(FirstSession {
            target_index,
            target_m: target.wrist_m,
            starts_m: starts.iter().map(|&s| map.points[s].wrist_m).collect(),
            trigger_pattern: pattern,
            replay: Vec::new(),
        })
    }
}

/// The patient in the loop (their intent, their EMG, the policy, recruitment and limits)
/// for `groups` stimulated groups, rested, with the noise of `seed`.
fn patient_side<'a>(
    model: &Model,
    healthy: &'a ArmKnowledge,
    profile: &PatientProfile,
    s: &RehabSettings,
    groups: usize,
    seed: u64,
    policy: Stimulation,
) -> Result<PatientSide<'a>, ControlError> {
    let mut profile = profile.clone();
    profile.seed ^= seed;
    let patient = VirtualPatient::new(model, &profile, s.follower.loop_settings.h_s)
        .map_err(|e| invalid("profile", e.to_string()))?;
    let emg = EmgSettings {
        seed: s.emg.seed ^ seed,
        ..s.emg.clone()
    };
    let (sensor, front) = VirtualEmg::new(&emg, groups)?;
    Ok(PatientSide {
        assist: s.assist.clone(),
        policy,
        emg: Some(front),
        recruitment: Recruitment::uniform(s.recruitment, groups)
            .map_err(|e| invalid("recruitment", e.to_string()))?,
        limits: s.patient_limits(groups),
        patient: Some(patient),
        intent: Box::new(HealthyIntent::new(healthy)?),
        sensor: Some(Box::new(sensor)),
    })
}

struct TrialContext<'a> {
    model: &'a Model,
    arm: &'a Plant,
    healthy: &'a ArmKnowledge,
    knowledge: &'a ArmKnowledge,
    map: &'a FeasibilityMap,
    profile: &'a PatientProfile,
    settings: &'a RehabSettings,
    target_m: [f64; 3],
    session: usize,
}

impl TrialContext<'_> {
    /// One reach from map point `start` with a rested patient; the trial and the
    /// stimulation it applied at each update.
    fn run(
        &self,
        start: usize,
        start_index: usize,
        repetition: usize,
        stimulation: Stimulation,
    ) -> Result<(Trial, Vec<Vec<f64>>), ControlError> {
        let s = self.settings;
        // The same noise for the three controllers of one trial, new for every trial.
        let trial_seed = crate::rng::SplitMix64(
            s.seed
                ^ ((self.session as u64) << 40)
                ^ ((start_index as u64) << 20)
                ^ repetition as u64,
        )
        .next_u64();
        let side = patient_side(
            self.model,
            self.healthy,
            self.profile,
            s,
            self.knowledge.ngroups(),
            trial_seed,
            stimulation,
        )?;
        let result = match reach_with(
            self.arm,
            self.knowledge,
            self.map,
            start,
            self.target_m,
            &s.follower,
            side,
        ) {
            Ok(r) => r,
            // No plan from this start today: a failed trial, not a failed course.
            Err(e @ (ControlError::Path(_) | ControlError::Unreachable { .. })) => {
                let start_m = self.map.points[start].wrist_m;
                let trial = Trial {
                    start: start_index,
                    repetition,
                    final_error_m: distance_m(&start_m, &self.target_m),
                    success: false,
                    stimulation_charge_mc: 0.0,
                    voluntary_share: 0.0,
                    fault: Some(e.to_string()),
                    trace: Vec::new(),
                    commands: Vec::new(),
                };
                return Ok((trial, Vec::new()));
            }
            Err(e) => return Err(e),
        };
        let decided = result.trace.iter().map(|p| p.u_fes.clone()).collect();
        Ok((self.trial(start_index, repetition, result), decided))
    }

    fn trial(&self, start: usize, repetition: usize, r: ReachResult) -> Trial {
        let update_s = 1.0 / self.settings.follower.loop_settings.update_hz;
        // Each update's passed commands hold for one update period at their own rate.
        let charge_uc: f64 = r
            .trace
            .iter()
            .flat_map(|p| &p.commands)
            .map(|c| c.charge_rate_uc_per_s() * update_s)
            .sum();
        let n = r.trace.len().max(1) as f64;
        Trial {
            start,
            repetition,
            final_error_m: r.final_error_m,
            success: r.success,
            stimulation_charge_mc: charge_uc * 1e-3,
            voluntary_share: r.trace.iter().map(|p| p.voluntary_share).sum::<f64>() / n,
            fault: r.fault.clone(),
            trace: r
                .trace
                .iter()
                .map(|p| TracePoint {
                    t_s: p.t_s,
                    wrist_m: p.wrist_m,
                    target_error_m: distance_m(&p.wrist_m, &self.target_m),
                    u_total: p.u.iter().sum(),
                })
                .collect(),
            commands: r.trace.into_iter().map(|p| p.commands).collect(),
        }
    }
}

/// The patient's time in a full protocol (s), as [`reidentify`] counts it.
fn protocol_time_s(id: &Identified, settings: &IdentSettings) -> f64 {
    let targets = id.data.training.len() + id.data.held_out.len();
    crate::ident::reident::patient_time_s(settings, targets, id.groups.len())
}

fn mean_capacity(profile: &PatientProfile, groups: &[String]) -> f64 {
    if groups.is_empty() {
        return 0.0;
    }
    groups
        .iter()
        .map(|g| {
            profile
                .groups
                .get(g)
                .unwrap_or(&profile.default_group)
                .capacity
        })
        .sum::<f64>()
        / groups.len() as f64
}

fn summarise(trials: Vec<Trial>) -> ControllerReport {
    let n = trials.len().max(1) as f64;
    let finals: Vec<f64> = trials.iter().map(|t| t.final_error_m).collect();
    ControllerReport {
        median_final_error_m: median(&finals),
        success_rate: trials.iter().filter(|t| t.success).count() as f64 / n,
        stimulation_charge: trials.iter().map(|t| t.stimulation_charge_mc).sum::<f64>() / n,
        voluntary_share: trials.iter().map(|t| t.voluntary_share).sum::<f64>() / n,
        trials,
    }
}
