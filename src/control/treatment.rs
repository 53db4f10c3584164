//! The one treatment loop (issue 19): every path that stimulates (a service session, the
//! demo's virtual patient, the reaching runs, the feasibility holds, the benchmarks)
//! runs this code, and it is the only code that turns a required excitation into
//! stimulator commands.
//!
//! One control update, in a fixed order (MuJoCo's `mj_step1`/`mj_step2` split):
//!
//! 1. [`TreatmentLoop::feed_emg`] (any number of times): EMG samples through the
//!    [`EmgProcessor`]; the last envelope per channel is û_vol, per group the largest of
//!    its channels. A loop with an [`EmgSensor`] (a simulated patient's electrodes) feeds
//!    itself what the sensor recorded over the last period.
//! 2. [`TreatmentLoop::prepare`]: the static controller's u_required for the goal (from
//!    the measured joint angles when the caller has them, else the simulator's); the
//!    [`IntentSource`] sets the patient's voluntary intent for the period; the
//!    [`Stimulation`] policy gives u_fes (the EMG-influenced layer, a triggered pattern
//!    or a replay); [`Recruitment`] turns u_fes into commands, the [`SafetyLimiter`]
//!    (the patient's current limits) passes them, and the excitation the passed commands
//!    deliver ([`ChannelRecruitment::excitation`]) is what the muscles get. A device
//!    bridge sends the passed commands here.
//! 3. [`TreatmentLoop::advance`]: one update period of plant steps, each through the
//!    [`VirtualPatient`] (intent + stimulation → the plant's excitation, reflexes,
//!    fatigue) when there is one; the stabilising hand force during the first steps
//!    after the arm is placed (§6.1).
//!
//! The loop holds no clock and does no I/O: timing and persistence are the caller's.
//! A fault (a non-finite state, a DoF far past its range, a solver or patient error)
//! switches stimulation off through the limiter's stop and refuses everything after.

use super::assist::{AssistSettings, assist};
use super::statics::{
    ArmKnowledge, ControlError, ControllerSettings, Goal, LoopSettings, StaticController,
};
use crate::emg::{EmgProcessor, MvcCalibration, ProcessorConfig, Pulse};
use crate::ident::protocol::WristPi;
use crate::physio::VirtualPatient;
use crate::sim::{Loads, Plant, Stepper};
use crate::stim::{ChannelRecruitment, Recruitment, SafetyLimiter, SafetyLimits, StimCommand};

/// Why the loop refused a call or stopped.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum TreatmentError {
    /// Bad input: nothing changed.
    #[error("`{field}`: {reason}")]
    Invalid { field: String, reason: String },
    /// The loop cannot do this (no controller: no model yet).
    #[error("{0}")]
    Precondition(String),
    /// The loop faulted: stimulation is off and stays off.
    #[error("{0}")]
    Faulted(String),
}

fn bad(field: impl Into<String>, reason: impl Into<String>) -> TreatmentError {
    TreatmentError::Invalid {
        field: field.into(),
        reason: reason.into(),
    }
}

impl From<ControlError> for TreatmentError {
    fn from(e: ControlError) -> Self {
        match e {
            ControlError::Invalid { field, reason } => TreatmentError::Invalid { field, reason },
            ControlError::Treatment(t) => t,
            other => TreatmentError::Invalid {
                field: "settings".into(),
                reason: other.to_string(),
            },
        }
    }
}

/// A DoF this far past its range is a posture no joint allows (2 s pushes of 200 to
/// 2000 N on the default arm left its pronation at −64 rad and its elbow at 15 rad): the
/// simulation means nothing there, so the loop faults, stimulation off.
pub const STATE_RANGE_MARGIN_RAD: f64 = std::f64::consts::FRAC_PI_2;

// ---- the stimulation policy ----

/// What decides the stimulation at each update.
#[derive(Debug, Clone, PartialEq)]
pub enum Stimulation {
    /// Assist as needed (§6.3): the stimulation that the voluntary excitation g·û_vol
    /// lacks for τ_d, solved in torque space
    /// ([`StaticController::update_with_voluntary`]).
    EmgInfluenced,
    /// A fixed pattern per group, started when any group's û_vol first crosses
    /// `threshold` and ramped in linearly over `ramp_s`, then held (EMG-triggered
    /// stimulation as commercial devices do it, thesis §2.4).
    EmgTriggered {
        pattern: Vec<f64>,
        threshold: f64,
        ramp_s: f64,
    },
    /// A recorded sequence of group excitations, one per update, replayed whatever the
    /// arm does; after its end the last one is held.
    OpenLoop { pattern: Vec<Vec<f64>> },
}

impl Stimulation {
    pub fn validate(&self, groups: usize) -> Result<(), TreatmentError> {
        match self {
            Stimulation::EmgInfluenced => Ok(()),
            Stimulation::EmgTriggered {
                pattern,
                threshold,
                ramp_s,
            } => {
                check_excitation("pattern", pattern, groups)?;
                if !(threshold.is_finite() && *threshold > 0.0) {
                    return Err(bad("threshold", "must be finite and > 0"));
                }
                if !(ramp_s.is_finite() && *ramp_s >= 0.0) {
                    return Err(bad("ramp_s", "must be finite and ≥ 0"));
                }
                Ok(())
            }
            Stimulation::OpenLoop { pattern } => {
                if pattern.is_empty() {
                    return Err(bad("pattern", "is empty"));
                }
                pattern
                    .iter()
                    .enumerate()
                    .try_for_each(|(k, u)| check_excitation(&format!("pattern[{k}]"), u, groups))
            }
        }
    }

    /// This update's u_fes (into `out`) from the EMG layer's answer `assisted`.
    fn decide(
        &self,
        state: &mut PolicyState,
        t_s: f64,
        u_vol: &[f64],
        assisted: &[f64],
        out: &mut [f64],
    ) {
        match self {
            Stimulation::EmgInfluenced => out.copy_from_slice(assisted),
            Stimulation::EmgTriggered {
                pattern,
                threshold,
                ramp_s,
            } => {
                if state.triggered_at_s.is_none() && u_vol.iter().any(|v| v >= threshold) {
                    state.triggered_at_s = Some(t_s);
                }
                let ramp = state.triggered_at_s.map_or(0.0, |t0| {
                    if *ramp_s > 0.0 {
                        ((t_s - t0) / ramp_s).clamp(0.0, 1.0)
                    } else {
                        1.0
                    }
                });
                for (o, u) in out.iter_mut().zip(pattern) {
                    *o = ramp * u;
                }
            }
            Stimulation::OpenLoop { pattern } => {
                let k = state.updates.min(pattern.len() - 1);
                out.copy_from_slice(&pattern[k]);
            }
        }
        state.updates += 1;
    }
}

#[derive(Debug, Clone, Default, PartialEq)]
struct PolicyState {
    triggered_at_s: Option<f64>,
    updates: usize,
}

// ---- plug-ins ----

/// What an [`IntentSource`] may look at.
pub struct IntentContext<'c> {
    pub plant: &'c Plant,
    /// The joint angles the controller used (measured or simulated).
    pub q_rad: &'c [f64],
    pub goal: &'c Goal,
    /// û_vol per group.
    pub u_vol: &'c [f64],
    /// Whether the caller measured the arm (a real patient: the simulator shadows).
    pub measured: bool,
    pub group_elements: &'c [Vec<usize>],
    pub patient: Option<&'c VirtualPatient>,
    pub dt_s: f64,
}

/// The patient's voluntary intent per plant element for the coming update period; the
/// [`VirtualPatient`] degrades it (capacity, delay, noise, co-activation). `()` is none.
pub trait IntentSource {
    fn intent(&mut self, cx: &IntentContext<'_>, out: &mut [f64]) -> Result<(), ControlError>;

    /// Whether [`Self::intent`] writes the voluntary excitation itself, as electrodes
    /// record it, rather than an intent: the patient then applies it as it is, within
    /// capacity ([`VirtualPatient::step_recorded`]).
    fn recorded(&self) -> bool {
        false
    }
}

impl IntentSource for () {
    fn intent(&mut self, _: &IntentContext<'_>, out: &mut [f64]) -> Result<(), ControlError> {
        out.fill(0.0);
        Ok(())
    }
}

/// The streamed EMG as the simulated patient's own effort (issue 19: EMG credited is EMG
/// applied): each element of a group makes the group's û_vol, up to its voluntary
/// capacity, at the moment the EMG reports it. EMG records the excitation that the
/// drive's delay, noise and co-activation have already shaped (the simulated
/// electrodes of `control::therapy` record it after them), so none is applied again: a
/// burst of EMG is a burst of effort at once, not 100 ms later. With measured kinematics
/// the real arm makes the effort and the simulator only shadows it: no intent.
#[derive(Debug, Clone, Copy, Default)]
pub struct EmgIntent;

impl IntentSource for EmgIntent {
    fn intent(&mut self, cx: &IntentContext<'_>, out: &mut [f64]) -> Result<(), ControlError> {
        out.fill(0.0);
        if cx.measured {
            return Ok(());
        }
        for (elements, &u) in cx.group_elements.iter().zip(cx.u_vol) {
            for &e in elements {
                if let Some(o) = out.get_mut(e) {
                    *o = o.max(u.clamp(0.0, 1.0));
                }
            }
        }
        Ok(())
    }

    fn recorded(&self) -> bool {
        true
    }
}

/// What an [`EmgSensor`] sees after each plant step.
pub struct StepContext<'c> {
    pub h_s: f64,
    /// Time at the start of the step (s).
    pub t_s: f64,
    pub patient: Option<&'c VirtualPatient>,
    /// The passed commands in force, one per group.
    pub commands: &'c [StimCommand],
    /// The stimulated excitation per group.
    pub u_applied: &'c [f64],
    pub group_elements: &'c [Vec<usize>],
}

/// Electrodes on a simulated patient: they record during the plant steps and hand the
/// loop, at each update, what they recorded since the last one.
pub trait EmgSensor {
    fn after_step(&mut self, cx: &StepContext<'_>) -> Result<(), ControlError>;
    /// The samples (frame-major, one per channel) and pulses since the last call.
    fn take(&mut self, samples: &mut Vec<f64>, pulses: &mut Vec<Pulse>);
}

// ---- construction ----

/// The EMG front end: sample rate, the group each channel records from, the processor.
#[derive(Debug, Clone)]
pub struct EmgFrontEnd {
    pub fs_hz: f64,
    /// Per channel, the group index it records from (`None`: none).
    pub channel_groups: Vec<Option<usize>>,
    pub processor: ProcessorConfig,
    pub mvc: MvcCalibration,
}

/// The patient's side of a loop: how the stimulation is decided and delivered, and who
/// receives it.
pub struct PatientSide<'a> {
    pub assist: AssistSettings,
    pub policy: Stimulation,
    pub emg: Option<EmgFrontEnd>,
    pub recruitment: Recruitment,
    /// The patient's current limits: every command passes them.
    pub limits: SafetyLimits,
    pub patient: Option<VirtualPatient>,
    pub intent: Box<dyn IntentSource + 'a>,
    pub sensor: Option<Box<dyn EmgSensor + 'a>>,
}

impl PatientSide<'static> {
    /// The thesis's simulated subject (§6.1–§6.2): a paralysed arm with no impairment,
    /// no voluntary drive and no EMG, on a stimulator whose recruitment is the default
    /// calibration and whose limiter has no slew (the excitation the controller asks for
    /// is the one the muscles get, up to the width grid of the recruitment curve: a
    /// round trip u → pulse width → u is exact in f64).
    pub fn paralysed(groups: usize) -> PatientSide<'static> {
        PatientSide {
            assist: AssistSettings::default(),
            policy: Stimulation::EmgInfluenced,
            emg: None,
            recruitment: Recruitment::default_channels(groups),
            limits: SafetyLimits {
                channels: groups,
                max_pulse_width_step_us: SafetyLimits::default().max_pulse_width_us,
                ..SafetyLimits::default()
            },
            patient: None,
            intent: Box::new(()),
            sensor: None,
        }
    }
}

/// Everything a loop is built from.
pub struct TreatmentParts<'a> {
    pub plant: &'a Plant,
    /// The identified models; `None`: no controller yet (manual stimulation only).
    pub knowledge: Option<&'a ArmKnowledge>,
    /// Plant elements per stimulation group (the knowledge's when it has them).
    pub group_elements: Vec<Vec<usize>>,
    pub loop_settings: LoopSettings,
    pub controller: ControllerSettings,
    pub side: PatientSide<'a>,
    /// The simulator's start state.
    pub x0: Vec<f64>,
}

/// The measured arm of a real patient, when the caller has it.
#[derive(Debug, Clone, Copy)]
pub struct Measured<'m> {
    pub q_rad: &'m [f64],
    pub wrist_m: [f64; 3],
}

/// One control update, as [`TreatmentLoop::prepare`] decided it.
#[derive(Debug, Clone, PartialEq)]
pub struct Tick {
    pub update_index: u64,
    /// Time of the update (s): the start of the period it governs.
    pub t_s: f64,
    /// The commands as the limiter passed them, one per group.
    pub commands: Vec<StimCommand>,
    /// What the controller asked for, what the policy decided, what the passed commands
    /// deliver (per group).
    pub u_required: Vec<f64>,
    pub u_fes: Vec<f64>,
    pub u_applied: Vec<f64>,
    /// û_vol per group.
    pub u_vol: Vec<f64>,
    pub voluntary_share: f64,
    /// The wrist the controller saw, and goal − that wrist (m).
    pub wrist_fb_m: [f64; 3],
    pub wrist_error_m: [f64; 3],
    pub wrist_error_norm_m: f64,
}

/// The owned state of a loop, which survives a change of the models (a re-identification
/// mid-session): the simulator, the patient, the EMG pipeline, the recruitment and the
/// limiter with its history, the goal and the counters.
pub struct LoopState {
    stepper: Stepper,
    settings: LoopSettings,
    controller_settings: ControllerSettings,
    assist: AssistSettings,
    policy: Stimulation,
    policy_state: PolicyState,
    emg: Option<(EmgFrontEnd, EmgProcessor)>,
    recruitment: Recruitment,
    limiter: SafetyLimiter,
    patient: Option<VirtualPatient>,
    group_elements: Vec<Vec<usize>>,
    goal: Option<Goal>,
    t_s: f64,
    steps: u64,
    updates: u64,
    last_update_s: Option<f64>,
    /// The nominal time of the last update, k/update_hz from the first: updates fall on
    /// whole plant steps, and an update every ⌈period/h⌉ steps would run slow (at 50 Hz
    /// and h = 3 ms, 96 updates in 2.016 s), so each period ends at the step nearest the
    /// schedule instead.
    scheduled_s: Option<f64>,
    /// Steps left with the stabilising hand force, its goal and its PI.
    aux_left: usize,
    aux_goal_m: [f64; 3],
    aux_pi: WristPi,
    u_vol: Vec<f64>,
    u_fes: Vec<f64>,
    u_applied: Vec<f64>,
    commands: Vec<StimCommand>,
    u_elements: Vec<f64>,
    intent_elements: Vec<f64>,
    u_plant: Vec<f64>,
    fault: Option<String>,
    emg_in: Vec<f64>,
    emg_out: Vec<f64>,
    pulses_in: Vec<Pulse>,
}

/// The loop; see the [module docs](self).
pub struct TreatmentLoop<'a> {
    plant: &'a Plant,
    controller: Option<StaticController<'a>>,
    intent: Box<dyn IntentSource + 'a>,
    sensor: Option<Box<dyn EmgSensor + 'a>>,
    s: LoopState,
}

/// One calibration per stimulation group.
fn check_recruitment_channels(
    recruitment: &Recruitment,
    groups: usize,
) -> Result<(), TreatmentError> {
    if recruitment.channels().len() != groups {
        return Err(bad(
            "recruitment",
            format!(
                "{} calibrations for {groups} groups",
                recruitment.channels().len()
            ),
        ));
    }
    Ok(())
}

/// Joint angles for every DoF of the plant.
fn check_q_rad(plant: &Plant, q_rad: &[f64]) -> Result<(), TreatmentError> {
    if q_rad.len() != plant.ndof() {
        return Err(bad("q_rad", format!("needs {} joint angles", plant.ndof())));
    }
    Ok(())
}

fn check_excitation(field: &str, u: &[f64], groups: usize) -> Result<(), TreatmentError> {
    if u.len() != groups {
        return Err(bad(
            field,
            format!("{} values for {groups} stimulation groups", u.len()),
        ));
    }
    match u
        .iter()
        .position(|v| !(v.is_finite() && (0.0..=1.0).contains(v)))
    {
        Some(i) => Err(bad(
            format!("{field}[{i}]"),
            format!("{} is not in [0, 1]", u[i]),
        )),
        None => Ok(()),
    }
}

impl<'a> TreatmentLoop<'a> {
    pub fn new(parts: TreatmentParts<'a>) -> Result<TreatmentLoop<'a>, TreatmentError> {
        let TreatmentParts {
            plant,
            knowledge,
            group_elements,
            loop_settings,
            controller: controller_settings,
            side,
            x0,
        } = parts;
        let PatientSide {
            assist,
            policy,
            emg,
            recruitment,
            limits,
            patient,
            intent,
            sensor,
        } = side;
        loop_settings.validate()?;
        assist.validate()?;
        let m = group_elements.len();
        if m == 0 {
            return Err(bad("groups", "at least one stimulation group"));
        }
        if let Some(e) = group_elements
            .iter()
            .flatten()
            .find(|&&e| e >= plant.nmus())
        {
            return Err(bad("groups", format!("element {e} is not in the plant")));
        }
        policy.validate(m)?;
        check_recruitment_channels(&recruitment, m)?;
        if limits.channels != m {
            return Err(bad(
                "safety_limits.channels",
                format!("{} channels for {m} groups", limits.channels),
            ));
        }
        let limiter =
            SafetyLimiter::new(limits).map_err(|e| bad("safety_limits", e.to_string()))?;
        let emg = match emg {
            Some(front) => {
                if let Some((c, g)) = front
                    .channel_groups
                    .iter()
                    .enumerate()
                    .find_map(|(c, g)| g.filter(|&g| g >= m).map(|g| (c, g)))
                {
                    return Err(bad(
                        format!("emg.channel_groups[{c}]"),
                        format!("group {g} does not exist ({m} groups)"),
                    ));
                }
                let processor = EmgProcessor::new(front.processor.clone(), front.fs_hz, &front.mvc)
                    .map_err(|e| bad("emg", e.to_string()))?;
                Some((front, processor))
            }
            None => None,
        };
        if let Some(p) = &patient {
            if p.fitness().len() != plant.nmus() {
                return Err(bad("patient", "the patient belongs to another model"));
            }
        }
        let controller = match knowledge {
            Some(k) => {
                if k.ngroups() != m {
                    return Err(bad(
                        "groups",
                        format!("the models have {} groups, the loop {m}", k.ngroups()),
                    ));
                }
                Some(StaticController::new(k, controller_settings.clone())?)
            }
            None => None,
        };
        let stepper = Stepper::new(plant, x0, loop_settings.h_s)
            .map_err(|e| bad("state.x", e.to_string()))?
            .with_jacobian_reuse(loop_settings.jacobian_reuse_steps());
        let n = plant.nmus();
        let aux_pi = WristPi::new(loop_settings.aux_kp_n_per_m, loop_settings.aux_ki_n_per_ms);
        let s = LoopState {
            stepper,
            settings: loop_settings,
            controller_settings,
            assist,
            policy,
            policy_state: PolicyState::default(),
            emg,
            recruitment,
            limiter,
            patient,
            group_elements,
            goal: None,
            t_s: 0.0,
            steps: 0,
            updates: 0,
            last_update_s: None,
            scheduled_s: None,
            aux_left: 0,
            aux_goal_m: [0.0; 3],
            aux_pi,
            u_vol: vec![0.0; m],
            u_fes: vec![0.0; m],
            u_applied: vec![0.0; m],
            commands: Vec::new(),
            u_elements: vec![0.0; n],
            intent_elements: vec![0.0; n],
            u_plant: vec![0.0; n],
            fault: None,
            emg_in: Vec::new(),
            emg_out: Vec::new(),
            pulses_in: Vec::new(),
        };
        Ok(TreatmentLoop {
            plant,
            controller,
            intent,
            sensor,
            s,
        })
    }

    /// Resume a loop's state under new models (a re-identification mid-session): the
    /// limiter keeps its history and the goal stays, so no command jumps by more than the
    /// slew. The PID starts afresh.
    pub fn resume(
        plant: &'a Plant,
        knowledge: &'a ArmKnowledge,
        state: LoopState,
        intent: Box<dyn IntentSource + 'a>,
    ) -> Result<TreatmentLoop<'a>, TreatmentError> {
        if knowledge.ngroups() != state.group_elements.len() {
            return Err(bad(
                "groups",
                format!(
                    "the new models have {} groups, the session {}",
                    knowledge.ngroups(),
                    state.group_elements.len()
                ),
            ));
        }
        let controller = StaticController::new(knowledge, state.controller_settings.clone())?;
        let mut state = state;
        // `plant` may be another arm than the kept linearisation's.
        state.stepper.expire_jacobians();
        Ok(TreatmentLoop {
            plant,
            controller: Some(controller),
            intent,
            sensor: None,
            s: state,
        })
    }

    /// A loop on `knowledge` with the arm placed at rest at `q_rad` (a feasibility hold,
    /// the start of a reach): [`Self::new`] then [`Self::place_at`].
    pub fn placed(
        plant: &'a Plant,
        knowledge: &'a ArmKnowledge,
        loop_settings: LoopSettings,
        controller: ControllerSettings,
        side: PatientSide<'a>,
        q_rad: &[f64],
    ) -> Result<TreatmentLoop<'a>, TreatmentError> {
        check_q_rad(plant, q_rad)?;
        let mut lp = TreatmentLoop::new(TreatmentParts {
            plant,
            knowledge: Some(knowledge),
            group_elements: knowledge.group_elements.clone(),
            loop_settings,
            controller,
            side,
            x0: plant.state_at(q_rad, true),
        })?;
        lp.place_at(q_rad)?;
        Ok(lp)
    }

    /// The owned state, for [`Self::resume`].
    pub fn into_state(self) -> LoopState {
        self.s
    }

    /// Hold `goal` from now on.
    pub fn set_goal(&mut self, goal: Goal) {
        self.s.goal = Some(goal);
    }

    /// Put the arm at rest at `q_rad` (the goal's posture) and hold it there with the
    /// stabilising hand force for the loop's `aux_steps` (§6.1).
    pub fn place_at(&mut self, q_rad: &[f64]) -> Result<(), TreatmentError> {
        check_q_rad(self.plant, q_rad)?;
        let x = self.plant.state_at(q_rad, true);
        self.s.stepper = Stepper::new(self.plant, x, self.s.settings.h_s)
            .map_err(|e| bad("q_rad", e.to_string()))?
            .with_jacobian_reuse(self.s.settings.jacobian_reuse_steps());
        self.s.aux_left = self.s.settings.aux_steps;
        self.s.aux_goal_m = self.plant.wrist_position(q_rad);
        self.s.aux_pi = WristPi::new(
            self.s.settings.aux_kp_n_per_m,
            self.s.settings.aux_ki_n_per_ms,
        );
        Ok(())
    }

    /// Restore saved counters (a reloaded session).
    pub fn restore_clock(&mut self, t_s: f64, steps: u64, updates: u64) {
        self.s.t_s = t_s;
        self.s.steps = steps;
        self.s.updates = updates;
    }

    // ---- reading ----

    pub fn plant(&self) -> &'a Plant {
        self.plant
    }
    pub fn goal(&self) -> Option<&Goal> {
        self.s.goal.as_ref()
    }
    pub fn has_controller(&self) -> bool {
        self.controller.is_some()
    }
    pub fn x(&self) -> &[f64] {
        &self.s.stepper.x
    }
    pub fn q_rad(&self) -> &[f64] {
        &self.s.stepper.x[..self.plant.ndof()]
    }
    pub fn wrist_m(&self) -> [f64; 3] {
        self.plant.wrist_position(self.q_rad())
    }
    pub fn t_s(&self) -> f64 {
        self.s.t_s
    }
    pub fn steps(&self) -> u64 {
        self.s.steps
    }
    pub fn updates(&self) -> u64 {
        self.s.updates
    }
    pub fn u_applied(&self) -> &[f64] {
        &self.s.u_applied
    }
    pub fn u_vol(&self) -> &[f64] {
        &self.s.u_vol
    }
    /// The passed commands in force (empty before the first update).
    pub fn commands(&self) -> &[StimCommand] {
        &self.s.commands
    }
    pub fn limits(&self) -> &SafetyLimits {
        self.s.limiter.limits()
    }
    pub fn recruitment(&self) -> &Recruitment {
        &self.s.recruitment
    }
    pub fn patient(&self) -> Option<&VirtualPatient> {
        self.s.patient.as_ref()
    }
    pub fn fault(&self) -> Option<&str> {
        self.s.fault.as_deref()
    }
    pub fn period_s(&self) -> f64 {
        1.0 / self.s.settings.update_hz
    }
    pub fn groups(&self) -> usize {
        self.s.group_elements.len()
    }
    /// EMG channels (0 without a front end).
    pub fn emg_channels(&self) -> usize {
        self.s
            .emg
            .as_ref()
            .map_or(0, |(f, _)| f.channel_groups.len())
    }

    fn check_fault(&self) -> Result<(), TreatmentError> {
        match &self.s.fault {
            Some(f) => Err(TreatmentError::Faulted(f.clone())),
            None => Ok(()),
        }
    }

    /// Fault: stimulation off at once, and nothing more.
    fn fail(&mut self, why: String) -> TreatmentError {
        self.s.commands = self.s.limiter.stop(self.s.t_s);
        self.s.u_applied.fill(0.0);
        self.s.u_elements.fill(0.0);
        self.s.fault = Some(why.clone());
        TreatmentError::Faulted(why)
    }

    // ---- changing the limits ----

    /// New limits and recruitment from the next update on (a clinician's change while the
    /// session is open). The limiter keeps each channel's last command: a lowered limit
    /// binds at once, a raised one is reached within the slew. On error nothing changes.
    pub fn set_limits(
        &mut self,
        limits: SafetyLimits,
        recruitment: Recruitment,
    ) -> Result<(), TreatmentError> {
        check_recruitment_channels(&recruitment, self.groups())?;
        self.s
            .limiter
            .set_limits(limits)
            .map_err(|e| bad("safety_limits", e.to_string()))?;
        self.s.recruitment = recruitment;
        Ok(())
    }

    // ---- step 1: EMG ----

    /// EMG samples (frame-major: `samples[f·C + c]`) with the stimulation pulses among
    /// them, through the processor; û_vol becomes each group's last envelope value.
    /// Checked whole before any state changes.
    pub fn feed_emg(&mut self, samples: &[f64], pulses: &[Pulse]) -> Result<(), TreatmentError> {
        self.check_fault()?;
        let Some((front, processor)) = self.s.emg.as_mut() else {
            return if samples.is_empty() {
                Ok(())
            } else {
                Err(bad("channels", "the loop records no EMG"))
            };
        };
        let c = front.channel_groups.len();
        if samples.len() % c != 0 {
            return Err(bad(
                "channels",
                format!(
                    "{} samples are not whole frames of {c} channels",
                    samples.len()
                ),
            ));
        }
        let frames = samples.len() / c;
        if frames == 0 {
            return Ok(());
        }
        self.s.emg_out.resize(samples.len(), 0.0);
        processor
            .process(samples, pulses, &mut self.s.emg_out)
            .map_err(|e| bad("channels", e.to_string()))?;
        let last = &self.s.emg_out[(frames - 1) * c..frames * c];
        self.s.u_vol.fill(0.0);
        for (ch, g) in front.channel_groups.iter().enumerate() {
            if let Some(g) = *g {
                self.s.u_vol[g] = self.s.u_vol[g].max(last[ch].clamp(0.0, 1.0));
            }
        }
        Ok(())
    }

    // ---- step 2: decide ----

    /// The control update at the current state: the commands that the limiter passed.
    pub fn prepare(&mut self, measured: Option<Measured<'_>>) -> Result<Tick, TreatmentError> {
        self.check_fault()?;
        let Some(goal) = self.s.goal.clone() else {
            return Err(TreatmentError::Precondition("the loop has no goal".into()));
        };
        if self.controller.is_none() {
            return Err(TreatmentError::Precondition(
                "no model version yet: identification has not finished".into(),
            ));
        }
        if let Some(m) = &measured {
            if m.q_rad.len() != self.plant.ndof() || m.q_rad.iter().any(|v| !v.is_finite()) {
                return Err(bad(
                    "measured.q_rad",
                    format!("needs {} finite joint angles (rad)", self.plant.ndof()),
                ));
            }
            if m.wrist_m.iter().any(|v| !v.is_finite()) {
                return Err(bad("measured.wrist_m", "needs 3 finite values (m)"));
            }
        }
        if let Some(sensor) = self.sensor.as_mut() {
            let (mut samples, mut pulses) = (
                std::mem::take(&mut self.s.emg_in),
                std::mem::take(&mut self.s.pulses_in),
            );
            samples.clear();
            pulses.clear();
            sensor.take(&mut samples, &mut pulses);
            let fed = self.feed_emg(&samples, &pulses);
            self.s.emg_in = samples;
            self.s.pulses_in = pulses;
            if let Err(e) = fed {
                return Err(self.fail(format!("the EMG sensor: {e}")));
            }
        }
        let t = self.s.t_s;
        let dt = self.s.last_update_s.map_or(0.0, |t0| t - t0);
        let q_sim: Vec<f64> = self.q_rad().to_vec();
        let q_fb = measured.map_or(q_sim.as_slice(), |m| m.q_rad);
        let plant = self.plant;
        // The EMG-influenced policy solves the stimulation beside the voluntary torque
        // (`StaticController::update_with_voluntary`); the others only need u_required.
        let credit: Option<Vec<f64>> =
            matches!(self.s.policy, Stimulation::EmgInfluenced).then(|| {
                self.s
                    .u_vol
                    .iter()
                    .map(|v| self.s.assist.gain * v)
                    .collect()
            });
        let solved = match (self.controller.as_mut(), &credit) {
            (Some(c), Some(credit)) => c
                .update_with_voluntary(plant, q_fb, &goal, dt, credit)
                .map(|(u, fes)| (u, Some(fes))),
            (Some(c), None) => c.update(plant, q_fb, &goal, dt).map(|u| (u, None)),
            (None, _) => return Err(TreatmentError::Precondition("no controller".into())),
        };
        let (required, torque_fes) = match solved {
            Ok(u) => u,
            Err(e) => return Err(self.fail(format!("the controller: {e}"))),
        };
        {
            let cx = IntentContext {
                plant,
                q_rad: q_fb,
                goal: &goal,
                u_vol: &self.s.u_vol,
                measured: measured.is_some(),
                group_elements: &self.s.group_elements,
                patient: self.s.patient.as_ref(),
                dt_s: dt,
            };
            if let Err(e) = self.intent.intent(&cx, &mut self.s.intent_elements) {
                return Err(self.fail(format!("the patient's intent: {e}")));
            }
        }
        let u_max = u_max_of(&self.s.controller_settings, self.groups());
        // The voluntary share is measured the same way whatever decides the stimulation.
        let mut a = match assist(&self.s.assist, &required.u, &self.s.u_vol, &u_max) {
            Ok(a) => a,
            Err(e) => return Err(self.fail(format!("the EMG-influenced layer: {e}"))),
        };
        if let Some(fes) = torque_fes {
            a.u_fes = fes;
        }
        let mut u_fes = std::mem::take(&mut self.s.u_fes);
        self.s.policy.decide(
            &mut self.s.policy_state,
            t,
            &self.s.u_vol,
            &a.u_fes,
            &mut u_fes,
        );
        self.s.u_fes = u_fes;
        let commands = self.pass(t)?;
        self.s.last_update_s = Some(t);
        // On schedule if within a step of it; else (a first update, manual steps in
        // between) the schedule restarts here.
        let h = self.s.settings.h_s;
        self.s.scheduled_s = Some(match self.s.scheduled_s {
            Some(d) if (t - (d + self.period_s())).abs() <= h => d + self.period_s(),
            _ => t,
        });
        let index = self.s.updates;
        self.s.updates += 1;
        let wrist_fb_m = measured.map_or_else(|| plant.wrist_position(q_fb), |m| m.wrist_m);
        let e = [0, 1, 2].map(|i| goal.wrist_m[i] - wrist_fb_m[i]);
        Ok(Tick {
            update_index: index,
            t_s: t,
            commands,
            u_required: required.u,
            u_fes: self.s.u_fes.clone(),
            u_applied: self.s.u_applied.clone(),
            u_vol: self.s.u_vol.clone(),
            voluntary_share: a.voluntary_share,
            wrist_fb_m,
            wrist_error_m: e,
            wrist_error_norm_m: (e[0] * e[0] + e[1] * e[1] + e[2] * e[2]).sqrt(),
        })
    }

    /// u_fes through recruitment and the limiter; the muscles get what the passed commands
    /// deliver.
    fn pass(&mut self, t_s: f64) -> Result<Vec<StimCommand>, TreatmentError> {
        for u in self.s.u_fes.iter_mut() {
            *u = if u.is_finite() {
                u.clamp(0.0, 1.0)
            } else {
                0.0
            };
        }
        let requested = match self.s.recruitment.commands(&self.s.u_fes, t_s) {
            Ok(c) => c,
            Err(e) => return Err(self.fail(format!("recruitment: {e}"))),
        };
        let passed = match self.s.limiter.limit_all(&requested) {
            Ok(p) => p,
            Err(e) => return Err(self.fail(format!("the safety limiter: {e}"))),
        };
        self.s.commands.clear();
        for (g, p) in passed.iter().enumerate() {
            let cal: &ChannelRecruitment = &self.s.recruitment.channels()[g];
            self.s.u_applied[g] = cal.excitation(&p.command);
            self.s.commands.push(p.command);
        }
        self.s.u_elements.fill(0.0);
        for (elements, &u) in self.s.group_elements.iter().zip(&self.s.u_applied) {
            for &e in elements {
                self.s.u_elements[e] = self.s.u_elements[e].max(u);
            }
        }
        Ok(self.s.commands.clone())
    }

    // ---- step 3: the patient and the plant ----

    /// One update period of plant steps under the commands in force.
    pub fn advance(&mut self) -> Result<(), TreatmentError> {
        self.check_fault()?;
        let t_end = self.s.scheduled_s.unwrap_or(self.s.t_s) + self.period_s();
        let h = self.s.settings.h_s;
        // The excitation has just changed: the period's steps share a new linearisation.
        self.s.stepper.expire_jacobians();
        // Half a step of slack, so that a period of a whole number of steps is kept
        // exactly despite round-off in t.
        while self.s.t_s + 0.5 * h < t_end {
            self.step_once([0.0; 3])?;
        }
        Ok(())
    }

    /// [`Self::prepare`] then [`Self::advance`].
    pub fn tick(&mut self, measured: Option<Measured<'_>>) -> Result<Tick, TreatmentError> {
        let tick = self.prepare(measured)?;
        self.advance()?;
        Ok(tick)
    }

    fn step_once(&mut self, hand_force_n: [f64; 3]) -> Result<(), TreatmentError> {
        let h = self.s.settings.h_s;
        let mut loads = Loads {
            hand_force_n,
            ..Loads::default()
        };
        if self.s.aux_left > 0 {
            let w = self.wrist_m();
            let f = self.s.aux_pi.force(&self.s.aux_goal_m, &w, h);
            for (load, f) in loads.hand_force_n.iter_mut().zip(f) {
                *load += f;
            }
            self.s.aux_left -= 1;
        }
        let plant = self.plant;
        let recorded = self.intent.recorded();
        let s = &mut self.s;
        let stepped = match s.patient.as_mut() {
            Some(p) => {
                let sdot = &s.stepper.xdot[plant.layout().s()];
                let drive = if recorded {
                    VirtualPatient::step_recorded
                } else {
                    VirtualPatient::step
                };
                match drive(p, &s.intent_elements, &s.u_elements, sdot, &mut s.u_plant) {
                    Ok(()) => s.stepper.step(plant, &s.u_plant, &loads),
                    Err(e) => {
                        let why = format!("the virtual patient: {e}");
                        return Err(self.fail(why));
                    }
                }
            }
            None => {
                // No impairments: the intent as it is, with the stimulation on top
                // (the combination `VirtualPatient::step` uses).
                for i in 0..s.u_plant.len() {
                    s.u_plant[i] =
                        (s.intent_elements[i].clamp(0.0, 1.0) + s.u_elements[i]).min(1.0);
                }
                s.stepper.step(plant, &s.u_plant, &loads)
            }
        };
        if let Err(e) = stepped {
            return Err(self.fail(e.to_string()));
        }
        if let Some(i) = self.s.stepper.x.iter().position(|v| !v.is_finite()) {
            let name = self.plant.state_name(i);
            return Err(self.fail(format!("the state `{name}` became non-finite")));
        }
        let n = self.plant.ndof();
        if let Some(why) = self
            .plant
            .dof_outside_range(&self.s.stepper.x[..n], STATE_RANGE_MARGIN_RAD)
        {
            return Err(self.fail(format!("the arm left the model: {why}")));
        }
        if let Some(sensor) = self.sensor.as_mut() {
            let cx = StepContext {
                h_s: h,
                t_s: self.s.t_s,
                patient: self.s.patient.as_ref(),
                commands: &self.s.commands,
                u_applied: &self.s.u_applied,
                group_elements: &self.s.group_elements,
            };
            if let Err(e) = sensor.after_step(&cx) {
                return Err(self.fail(format!("the EMG sensor: {e}")));
            }
        }
        self.s.steps += 1;
        self.s.t_s = self.s.steps as f64 * h;
        Ok(())
    }

    // ---- manual stimulation and stops ----

    /// A clinician's or researcher's manual setting: the group excitations `u` (if any)
    /// through recruitment and the limiter, as one update, then `steps` plant steps with
    /// `hand_force_n` on the hand and no voluntary intent. The passed commands.
    pub fn manual(
        &mut self,
        steps: usize,
        u: Option<&[f64]>,
        hand_force_n: [f64; 3],
    ) -> Result<Vec<StimCommand>, TreatmentError> {
        self.check_fault()?;
        if steps == 0 || steps > 100_000 {
            return Err(bad("steps", "must be in [1, 100000]"));
        }
        if hand_force_n.iter().any(|v| !v.is_finite()) {
            return Err(bad("hand_force_n", "needs 3 finite values (N)"));
        }
        let mut commands = Vec::new();
        if let Some(u) = u {
            check_excitation("excitation", u, self.groups())?;
            self.s.u_fes.copy_from_slice(u);
            let t = self.s.t_s;
            commands = self.pass(t)?;
        }
        self.s.intent_elements.fill(0.0);
        for _ in 0..steps {
            self.step_once(hand_force_n)?;
        }
        Ok(commands)
    }

    /// Stimulation to zero at once (a stall, a disconnect, a drain, a STOP, a close):
    /// every channel off through the limiter's stop. The commands.
    pub fn stop(&mut self) -> Vec<StimCommand> {
        self.s.u_applied.fill(0.0);
        self.s.u_elements.fill(0.0);
        self.s.u_fes.fill(0.0);
        self.s.commands = self.s.limiter.stop(self.s.t_s);
        self.s.commands.clone()
    }
}

fn u_max_of(settings: &ControllerSettings, groups: usize) -> Vec<f64> {
    if settings.u_max.len() == groups {
        settings.u_max.clone()
    } else {
        vec![1.0; groups]
    }
}
