//! One session's control engine: the synchronous work of a streamed control tick, with no
//! I/O and no clock (the actor measures latency around it).
//!
//! Per 30 Hz update (thesis §6.1–§6.3):
//!
//! 1. The EMG samples since the last update go through the session's [`EmgProcessor`]
//!    (blanking at the pulses the device reports, band-pass, comb, envelope, MVC
//!    normalisation); the last envelope value of each channel is its voluntary
//!    excitation û_vol, and each stimulation group takes the largest û_vol of the EMG
//!    channels recorded from it.
//! 2. The static controller ([`StaticController`]) computes the excitation u_required
//!    that holds the goal, from the measured joint angles when the device sends them
//!    (a real patient in the loop; the simulator then runs beside as a shadow) or from
//!    the simulator's.
//! 3. [`emg_influence`], the EMG-influenced layer ([`crate::control::assist`]), turns
//!    u_required and û_vol into the stimulation u_fes = clamp(u_required − g·û_vol, 0,
//!    u_max) and the voluntary share.
//! 4. [`Recruitment`] maps u_fes to pulse widths and the [`SafetyLimiter`] passes them:
//!    the commands sent out are the limiter's.
//! 5. The simulator (the patient's arm that day: the model with the profile's
//!    strengths) advances one update period under the excitation the limited commands
//!    deliver, through the session's [`VirtualPatient`] when the patient has a profile
//!    (reflexes, fatigue; their own intent is zero, since the service does not know the
//!    task's healthy command).
//!
//! Every input is checked before any state changes, so a rejected frame leaves the
//! session as it was. A non-finite simulator state faults the engine: stimulation stops
//! and every later request gets the fault.

use crate::control::assist::{AssistSettings, assist};
use crate::control::{ArmKnowledge, ControlError, ControllerSettings, Goal, StaticController};
use crate::emg::{EmgProcessor, MvcCalibration, ProcessorConfig, Pulse};
use crate::ident::config::config_angles;
use crate::ident::identify::Identified;
use crate::physio::{PatientProfile, VirtualPatient};
use crate::sim::kinematics::distance_m;
use crate::sim::{Loads, Plant, Stepper};
use crate::stim::{Recruitment, SafetyLimiter, SafetyLimits, StimCommand};
use serde::{Deserialize, Serialize};

/// Why an engine call was refused or failed.
#[derive(Debug, Clone, thiserror::Error, PartialEq)]
pub enum EngineError {
    /// Bad input: nothing changed.
    #[error("`{field}`: {reason}")]
    Invalid { field: String, reason: String },
    /// The session cannot do this now (no model version yet).
    #[error("{0}")]
    Precondition(String),
    /// The simulator faulted; stimulation is off.
    #[error("the session's simulator faulted: {0}")]
    Faulted(String),
}

fn invalid(field: impl Into<String>, reason: impl Into<String>) -> EngineError {
    EngineError::Invalid {
        field: field.into(),
        reason: reason.into(),
    }
}

/// The EMG set-up of a patient.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct EmgSetup {
    /// EMG sample rate (Hz).
    pub fs_hz: f64,
    /// The stimulation group each EMG channel records from (`null`: none); its length is
    /// the channel count.
    pub channel_groups: Vec<Option<String>>,
    /// MVC envelope of each channel (mV), from [`crate::emg::calibrate_mvc`]; the default
    /// 0.8 mV is the mean rectified value of EMG with 1 mV RMS (√(2/π) ≈ 0.8).
    pub mvc_envelope_mv: Vec<f64>,
}

impl EmgSetup {
    /// 8 channels at 2 kHz on the first 8 groups.
    pub fn default_for(groups: &[String]) -> EmgSetup {
        let channel_groups: Vec<Option<String>> = (0..8).map(|c| groups.get(c).cloned()).collect();
        EmgSetup {
            fs_hz: 2000.0,
            mvc_envelope_mv: vec![0.8; channel_groups.len()],
            channel_groups,
        }
    }

    pub fn validate(&self, groups: &[String]) -> Result<(), EngineError> {
        if !(self.fs_hz.is_finite() && (100.0..=20_000.0).contains(&self.fs_hz)) {
            return Err(invalid("emg.fs_hz", "must be in [100, 20000] Hz"));
        }
        let n = self.channel_groups.len();
        if n == 0 || n > 64 {
            return Err(invalid("emg.channel_groups", "1 to 64 channels"));
        }
        if self.mvc_envelope_mv.len() != n {
            return Err(invalid(
                "emg.mvc_envelope_mv",
                format!("{} values for {n} channels", self.mvc_envelope_mv.len()),
            ));
        }
        if let Some(c) = self
            .mvc_envelope_mv
            .iter()
            .position(|v| !(v.is_finite() && *v > 0.0))
        {
            return Err(invalid(
                format!("emg.mvc_envelope_mv[{c}]"),
                "must be finite and > 0",
            ));
        }
        for (c, g) in self.channel_groups.iter().enumerate() {
            if let Some(g) = g {
                if !groups.contains(g) {
                    return Err(invalid(
                        format!("emg.channel_groups[{c}]"),
                        format!("`{g}` is not a stimulation group ({})", groups.join(", ")),
                    ));
                }
            }
        }
        Ok(())
    }
}

/// Everything fixed about a session's engine.
#[derive(Debug, Clone)]
pub struct EngineSpec {
    pub groups: Vec<String>,
    pub emg: EmgSetup,
    pub processor: ProcessorConfig,
    pub limits: SafetyLimits,
    pub recruitment: Recruitment,
    pub controller: ControllerSettings,
    /// Control update rate (Hz).
    pub update_hz: f64,
    /// Simulator step (s).
    pub h_s: f64,
    /// Steps with the auxiliary stabilising hand force after a start at the goal (§6.1).
    pub aux_steps: usize,
    /// Wrist goal asked for at session open (m); `None`: the identification posture
    /// nearest the grid's centre.
    pub goal_wrist_m: Option<[f64; 3]>,
    /// The EMG-influenced layer's settings (the voluntary gain g).
    pub assist: AssistSettings,
    /// The virtual patient's profile of the session, if the patient has one: the
    /// simulator's excitation then goes through their [`VirtualPatient`].
    pub profile: Option<PatientProfile>,
}

/// What survives a restart: the simulator's state and the counters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EngineState {
    pub x: Vec<f64>,
    pub t_s: f64,
    pub steps: u64,
    pub updates: u64,
    pub samples: u64,
    /// Whether the arm has been put at the goal posture.
    pub placed: bool,
    /// The virtual patient's fitness per element (fatigue); empty without a patient.
    #[serde(default)]
    pub fitness: Vec<f64>,
}

/// One control update's output.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ControlUpdate {
    pub update_index: u64,
    pub t_s: f64,
    /// Commands as passed by the safety limiter, one per group.
    pub commands: Vec<StimCommand>,
    /// The group excitations those commands deliver.
    pub u_applied: Vec<f64>,
    pub wrist_m: [f64; 3],
    pub wrist_error_m: [f64; 3],
    pub wrist_error_norm_m: f64,
    pub voluntary_share: f64,
    pub shadow_divergence_m: Option<f64>,
}

/// A block of EMG: `samples[c]` is channel c's samples; pulses index into them.
#[derive(Debug, Clone, Default)]
pub struct EmgBlock {
    pub samples: Vec<Vec<f64>>,
    pub pulses: Vec<Pulse>,
    pub measured_wrist_m: Option<Vec<f64>>,
    pub measured_q_rad: Option<Vec<f64>>,
}

/// The EMG-influenced layer (thesis §6.3; [`crate::control::assist`]): u_fes =
/// clamp(u_required − g·û_vol, 0, u_max) into `u_fes`, and the voluntary share
/// Σ min(g·û_vol, u_required) / Σ u_required (0 when nothing is required).
pub fn emg_influence(
    settings: &AssistSettings,
    u_required: &[f64],
    u_vol: &[f64],
    u_max: &[f64],
    u_fes: &mut [f64],
) -> Result<f64, ControlError> {
    let a = assist(settings, u_required, u_vol, u_max)?;
    if a.u_fes.len() != u_fes.len() {
        return Err(ControlError::Invalid {
            field: "u_fes".into(),
            reason: format!("{} values for {} groups", u_fes.len(), a.u_fes.len()),
        });
    }
    u_fes.copy_from_slice(&a.u_fes);
    Ok(a.voluntary_share)
}

/// A DoF this far past its range is a posture no joint allows (2 s pushes of 200 to
/// 2000 N on the default arm left its pronation at −64 rad and its elbow at 15 rad): the
/// simulation means nothing there, so the session faults, stimulation off, rather than
/// go on controlling it.
const STATE_RANGE_MARGIN_RAD: f64 = std::f64::consts::FRAC_PI_2;

/// Length of the hold that checks a candidate goal (s), and the largest settled error
/// (the mean over its last second) accepted (m).
pub const GOAL_CHECK_S: f64 = 5.0;
pub const GOAL_TOLERANCE_M: f64 = 0.01;

/// The goal the engine holds and how it was chosen.
#[derive(Debug, Clone, PartialEq)]
pub struct GoalChoice {
    pub goal: Goal,
    /// The joint angles the arm is placed at (the goal's).
    pub q_rad: Vec<f64>,
    /// Candidates whose hold was checked (0: the goal was asked for, not checked).
    pub checked: usize,
    /// Mean wrist error over the last second of the chosen goal's check hold (m); NaN
    /// when not checked.
    pub settled_error_m: f64,
}

/// The goal posture. With `spec.goal_wrist_m`, the identification's passive posture nearest
/// it moved onto it by the wrist inverse kinematics. Without, the passive postures in
/// order of distance from the training grid's centre, each held from rest for
/// [`GOAL_CHECK_S`] by the session's own loop (this engine: controller, EMG layer with no
/// voluntary EMG, recruitment, limiter, patient): the first whose settled error is within
/// [`GOAL_TOLERANCE_M`], else the best held. Not every identification posture can be held
/// by the static controller on its models (the feasibility map of `tests/it/control.rs`
/// holds a fifth of its grid); on a 27-target identification of the default arm the
/// posture nearest the centre settles 70 mm off (the same in `ClosedLoop`), the third
/// nearest within 3 mm.
pub fn choose_goal(
    plant: &Plant,
    spec: &EngineSpec,
    knowledge: &ArmKnowledge,
    id: &Identified,
    x_rest: &[f64],
) -> Result<GoalChoice, EngineError> {
    let mut usable: Vec<&crate::ident::identify::Sample> = id
        .data
        .training
        .iter()
        .filter(|s| s.flag.is_none() && s.q_rad.len() == plant.ndof())
        .collect();
    if usable.is_empty() {
        return Err(EngineError::Precondition(
            "the model version has no usable training posture".into(),
        ));
    }
    let goal_of = |q: &[f64]| Goal {
        wrist_m: plant.wrist_position(q),
        config_rad: config_angles(plant, q),
        q_rad: q.to_vec(),
    };
    let centre = {
        let n = usable.len() as f64;
        [0, 1, 2].map(|i| usable.iter().map(|s| s.target_m[i]).sum::<f64>() / n)
    };
    let aim = spec.goal_wrist_m.unwrap_or(centre);
    usable.sort_by(|a, b| distance_m(&a.target_m, &aim).total_cmp(&distance_m(&b.target_m, &aim)));
    if let Some(w) = spec.goal_wrist_m {
        let q = crate::control::ik::wrist_ik(plant, w, &usable[0].q_rad, 1e-3)
            .map_err(|e| invalid("goal_wrist_m", format!("{e}")))?;
        return Ok(GoalChoice {
            goal: goal_of(&q),
            q_rad: q,
            checked: 0,
            settled_error_m: f64::NAN,
        });
    }
    let updates = (GOAL_CHECK_S * spec.update_hz).round().max(1.0) as usize;
    let tail = (spec.update_hz.round() as usize).clamp(1, updates);
    let mut best: Option<(f64, &[f64])> = None;
    for (k, s) in usable.iter().enumerate() {
        let goal = goal_of(&s.q_rad);
        let mut trial = Engine::build(
            plant,
            spec,
            Some((knowledge, goal, s.q_rad.clone())),
            None,
            x_rest,
        )?;
        let mut errors = Vec::with_capacity(updates);
        for _ in 0..updates {
            match trial.update(None, None) {
                Ok(u) => errors.push(u.wrist_error_norm_m),
                Err(EngineError::Faulted(_)) => break,
                Err(e) => return Err(e),
            }
        }
        let settled = if errors.len() == updates {
            errors[updates - tail..].iter().sum::<f64>() / tail as f64
        } else {
            f64::INFINITY
        };
        if settled <= GOAL_TOLERANCE_M {
            return Ok(GoalChoice {
                goal: goal_of(&s.q_rad),
                q_rad: s.q_rad.clone(),
                checked: k + 1,
                settled_error_m: settled,
            });
        }
        if best.is_none_or(|(e, _)| settled < e) {
            best = Some((settled, &s.q_rad));
        }
    }
    let (settled, q) = best.ok_or_else(|| EngineError::Precondition("no posture".into()))?;
    Ok(GoalChoice {
        goal: goal_of(q),
        q_rad: q.to_vec(),
        checked: usable.len(),
        settled_error_m: settled,
    })
}

fn check_groups(knowledge: &ArmKnowledge, spec: &EngineSpec) -> Result<(), EngineError> {
    if knowledge.group_names != spec.groups {
        return Err(EngineError::Precondition(format!(
            "the model version's groups ({}) are not the patient's ({})",
            knowledge.group_names.join(", "),
            spec.groups.join(", ")
        )));
    }
    Ok(())
}

/// The session's engine, borrowing the patient's arm and the active model's knowledge.
pub struct Engine<'a> {
    plant: &'a Plant,
    spec: &'a EngineSpec,
    controller: Option<(StaticController<'a>, Goal)>,
    stepper: Stepper,
    state: EngineState,
    aux_left: usize,
    aux_goal_m: [f64; 3],
    aux_integral: [f64; 3],
    processor: EmgProcessor,
    emg_group: Vec<Option<usize>>,
    u_vol: Vec<f64>,
    limiter: SafetyLimiter,
    u_applied: Vec<f64>,
    u_elements: Vec<f64>,
    group_elements: Vec<Vec<usize>>,
    /// Per-group ceilings of u_fes (the controller's).
    u_max: Vec<f64>,
    /// The virtual patient between the stimulation and the plant, if there is one; their
    /// intended excitation (zero: the service does not know the task's intent) and the
    /// plant's excitation.
    patient: Option<VirtualPatient>,
    intent: Vec<f64>,
    u_plant: Vec<f64>,
    goal_choice: Option<GoalChoice>,
    fault: Option<String>,
    // Work buffers.
    chunk: Vec<f64>,
    chunk_out: Vec<f64>,
    u_fes: Vec<f64>,
}

impl<'a> Engine<'a> {
    /// An engine from a saved state (or the rest posture `x_rest`), with the active
    /// model's `knowledge` and its identification, if the session has one; the goal is
    /// [`choose_goal`]'s.
    pub fn new(
        plant: &'a Plant,
        spec: &'a EngineSpec,
        model: Option<(&'a ArmKnowledge, &Identified)>,
        state: Option<EngineState>,
        x_rest: &[f64],
    ) -> Result<Engine<'a>, EngineError> {
        let goal = match model {
            Some((knowledge, id)) => {
                check_groups(knowledge, spec)?;
                let c = choose_goal(plant, spec, knowledge, id, x_rest)?;
                Some((knowledge, c))
            }
            None => None,
        };
        let choice = goal.as_ref().map(|(_, c)| c.clone());
        let mut engine = Engine::build(
            plant,
            spec,
            goal.map(|(k, c)| (k, c.goal, c.q_rad)),
            state,
            x_rest,
        )?;
        engine.goal_choice = choice;
        Ok(engine)
    }

    /// How the goal was chosen, if there is one.
    pub fn goal_choice(&self) -> Option<&GoalChoice> {
        self.goal_choice.as_ref()
    }

    /// An engine holding `goal` (with the joint angles `q` it is placed at) with
    /// `knowledge`, or none.
    fn build(
        plant: &'a Plant,
        spec: &'a EngineSpec,
        goal: Option<(&'a ArmKnowledge, Goal, Vec<f64>)>,
        state: Option<EngineState>,
        x_rest: &[f64],
    ) -> Result<Engine<'a>, EngineError> {
        let mut state = state.unwrap_or(EngineState {
            x: x_rest.to_vec(),
            t_s: 0.0,
            steps: 0,
            updates: 0,
            samples: 0,
            placed: false,
            fitness: Vec::new(),
        });
        let patient = match &spec.profile {
            Some(profile) => {
                let mut p = VirtualPatient::new(plant.model(), profile, spec.h_s)
                    .map_err(|e| invalid("profile", e.to_string()))?;
                // A saved fitness that does not fit the patient leaves them rested.
                if !state.fitness.is_empty() {
                    p.restore_fitness(&state.fitness).ok();
                }
                Some(p)
            }
            None => None,
        };
        if plant.check_state(&state.x, "state.x").is_err() {
            state.x = x_rest.to_vec();
            state.placed = false;
        }
        let mut aux_left = 0;
        let controller = match goal {
            Some((knowledge, goal, q)) => {
                check_groups(knowledge, spec)?;
                if !state.placed {
                    state.x = plant.state_at(&q, true);
                    state.placed = true;
                    aux_left = spec.aux_steps;
                }
                let ctl = StaticController::new(knowledge, spec.controller.clone())
                    .map_err(|e| invalid("controller", e.to_string()))?;
                Some((ctl, goal))
            }
            None => None,
        };
        let stepper = Stepper::new(plant, state.x.clone(), spec.h_s)
            .map_err(|e| EngineError::Faulted(e.to_string()))?;
        let mvc = MvcCalibration::new(spec.emg.mvc_envelope_mv.clone())
            .map_err(|e| invalid("emg.mvc_envelope_mv", e.to_string()))?;
        let processor = EmgProcessor::new(spec.processor.clone(), spec.emg.fs_hz, &mvc)
            .map_err(|e| invalid("emg", e.to_string()))?;
        let emg_group = spec
            .emg
            .channel_groups
            .iter()
            .map(|g| {
                g.as_ref()
                    .and_then(|g| spec.groups.iter().position(|n| n == g))
            })
            .collect();
        let limiter =
            SafetyLimiter::new(spec.limits).map_err(|e| invalid("safety_limits", e.to_string()))?;
        let group_elements = spec
            .groups
            .iter()
            .map(|g| {
                crate::ident::identify::stim_groups(plant.model(), std::slice::from_ref(g))
                    .ok()
                    .and_then(|v| v.into_iter().next())
                    .map(|sg| {
                        sg.elements
                            .iter()
                            .flat_map(|e| plant.model().select_muscles(e))
                            .collect()
                    })
                    .unwrap_or_default()
            })
            .collect();
        let ng = spec.groups.len();
        spec.assist
            .validate()
            .map_err(|_| invalid("assist_gain", "must be in [0, 2]"))?;
        let u_max = if spec.controller.u_max.len() == ng {
            spec.controller.u_max.clone()
        } else {
            vec![1.0; ng]
        };
        let aux_goal_m = controller
            .as_ref()
            .map_or([0.0; 3], |(_, g): &(StaticController, Goal)| g.wrist_m);
        Ok(Engine {
            plant,
            spec,
            controller,
            stepper,
            state,
            aux_left,
            aux_goal_m,
            aux_integral: [0.0; 3],
            processor,
            emg_group,
            u_vol: vec![0.0; ng],
            limiter,
            u_applied: vec![0.0; ng],
            u_elements: vec![0.0; plant.nmus()],
            group_elements,
            u_max,
            patient,
            intent: vec![0.0; plant.nmus()],
            u_plant: vec![0.0; plant.nmus()],
            goal_choice: None,
            fault: None,
            chunk: Vec::new(),
            chunk_out: Vec::new(),
            u_fes: vec![0.0; ng],
        })
    }

    pub fn state(&self) -> EngineState {
        EngineState {
            x: self.stepper.x.clone(),
            fitness: self
                .patient
                .as_ref()
                .map_or_else(Vec::new, |p| p.fitness().to_vec()),
            ..self.state.clone()
        }
    }

    pub fn fault(&self) -> Option<&str> {
        self.fault.as_deref()
    }

    pub fn has_model(&self) -> bool {
        self.controller.is_some()
    }

    pub fn wrist_m(&self) -> [f64; 3] {
        self.plant
            .wrist_position(&self.stepper.x[..self.plant.ndof()])
    }

    pub fn q_rad(&self) -> &[f64] {
        &self.stepper.x[..self.plant.ndof()]
    }

    pub fn u_applied(&self) -> &[f64] {
        &self.u_applied
    }

    pub fn t_s(&self) -> f64 {
        self.state.t_s
    }

    pub fn updates(&self) -> u64 {
        self.state.updates
    }

    fn check_fault(&self) -> Result<(), EngineError> {
        match &self.fault {
            Some(f) => Err(EngineError::Faulted(f.clone())),
            None => Ok(()),
        }
    }

    /// Mark the engine faulted: stimulation off at once.
    fn set_fault(&mut self, why: String) -> EngineError {
        self.limiter.stop(self.state.t_s);
        self.u_applied.fill(0.0);
        self.u_elements.fill(0.0);
        self.fault = Some(why.clone());
        EngineError::Faulted(why)
    }

    /// Stimulation to zero at once (a stall, a disconnect, a drain, a close): every
    /// channel off through the limiter's stop. Returns the commands.
    pub fn stop(&mut self) -> Vec<StimCommand> {
        self.u_applied.fill(0.0);
        self.u_elements.fill(0.0);
        self.limiter.stop(self.state.t_s)
    }

    /// Validate a block; returns its frame count.
    fn check_block(&self, block: &EmgBlock) -> Result<usize, EngineError> {
        let n = self.spec.emg.channel_groups.len();
        if block.samples.len() != n {
            return Err(invalid(
                "channels",
                format!("{} channels, the session records {n}", block.samples.len()),
            ));
        }
        let frames = block.samples[0].len();
        for (c, s) in block.samples.iter().enumerate() {
            if s.len() != frames {
                return Err(invalid(
                    format!("channels[{c}].samples"),
                    format!("{} samples, channel 0 has {frames}", s.len()),
                ));
            }
            if let Some(i) = s.iter().position(|v| !v.is_finite()) {
                return Err(invalid(
                    format!("channels[{c}].samples[{i}]"),
                    format!("{} is not finite", s[i]),
                ));
            }
        }
        if frames > 100_000 {
            return Err(invalid("channels", "more than 100000 samples in one frame"));
        }
        for (i, p) in block.pulses.iter().enumerate() {
            if p.channel >= n {
                return Err(invalid(
                    format!("pulses[{i}].channel"),
                    format!("{} does not exist ({n} channels)", p.channel),
                ));
            }
            if p.frame >= frames {
                return Err(invalid(
                    format!("pulses[{i}].sample_index"),
                    format!("{} is past the frame's {frames} samples", p.frame),
                ));
            }
        }
        if let Some(w) = &block.measured_wrist_m {
            if w.len() != 3 || w.iter().any(|v| !v.is_finite()) {
                return Err(invalid("measured.wrist_m", "needs 3 finite values (m)"));
            }
        }
        if let Some(q) = &block.measured_q_rad {
            if q.len() != self.plant.ndof() || q.iter().any(|v| !v.is_finite()) {
                return Err(invalid(
                    "measured.q_rad",
                    format!("needs {} finite joint angles (rad)", self.plant.ndof()),
                ));
            }
        }
        if block.measured_wrist_m.is_some() != block.measured_q_rad.is_some() {
            return Err(invalid(
                "measured",
                "needs both wrist_m and q_rad, or neither",
            ));
        }
        Ok(frames)
    }

    /// Feed a block of EMG; returns the control updates it completed.
    pub fn emg(&mut self, block: &EmgBlock) -> Result<Vec<ControlUpdate>, EngineError> {
        self.check_fault()?;
        if self.controller.is_none() {
            return Err(EngineError::Precondition(
                "the session has no model version yet: identification has not finished".into(),
            ));
        }
        let frames = self.check_block(block)?;
        let n = block.samples.len();
        let mut pulses = block.pulses.clone();
        pulses.sort_by_key(|p| p.frame);
        let samples_per_update = self.spec.emg.fs_hz / self.spec.update_hz;
        let mut out = Vec::new();
        let mut start = 0;
        while start < frames {
            // The sample count at which the next update is due.
            let due = ((self.state.updates + 1) as f64 * samples_per_update).round() as u64;
            let need = due.saturating_sub(self.state.samples).max(1) as usize;
            let end = (start + need).min(frames);
            let len = end - start;
            self.chunk.clear();
            for i in start..end {
                for c in 0..n {
                    self.chunk.push(block.samples[c][i]);
                }
            }
            self.chunk_out.resize(self.chunk.len(), 0.0);
            let chunk_pulses: Vec<Pulse> = pulses
                .iter()
                .filter(|p| p.frame >= start && p.frame < end)
                .map(|p| Pulse {
                    channel: p.channel,
                    frame: p.frame - start,
                })
                .collect();
            self.processor
                .process(&self.chunk, &chunk_pulses, &mut self.chunk_out)
                .map_err(|e| invalid("channels", e.to_string()))?;
            self.u_vol.fill(0.0);
            if len > 0 {
                let last = &self.chunk_out[(len - 1) * n..len * n];
                for (c, g) in self.emg_group.iter().enumerate() {
                    if let Some(g) = g {
                        self.u_vol[*g] = self.u_vol[*g].max(last[c].clamp(0.0, 1.0));
                    }
                }
            }
            self.state.samples += len as u64;
            start = end;
            if self.state.samples >= due {
                let up = self.update(
                    block.measured_q_rad.as_deref(),
                    block.measured_wrist_m.as_deref(),
                )?;
                out.push(up);
            }
        }
        Ok(out)
    }

    /// One control update at the current state, then one update period of the simulator.
    fn update(
        &mut self,
        measured_q: Option<&[f64]>,
        measured_wrist: Option<&[f64]>,
    ) -> Result<ControlUpdate, EngineError> {
        let Some((ctl, goal)) = self.controller.as_mut() else {
            return Err(EngineError::Precondition("no model version".into()));
        };
        let goal = goal.clone();
        let dt = 1.0 / self.spec.update_hz;
        let q_sim = self.stepper.x[..self.plant.ndof()].to_vec();
        let q_fb = measured_q.unwrap_or(&q_sim);
        let up = match ctl.update(self.plant, q_fb, &goal, dt) {
            Ok(u) => u,
            Err(ControlError::Solver(e)) => return Err(self.set_fault(e.to_string())),
            Err(e) => return Err(self.set_fault(e.to_string())),
        };
        let voluntary_share = match emg_influence(
            &self.spec.assist,
            &up.u,
            &self.u_vol,
            &self.u_max,
            &mut self.u_fes,
        ) {
            Ok(v) => v,
            Err(e) => return Err(self.set_fault(format!("the EMG-influenced layer: {e}"))),
        };
        let t = self.state.t_s;
        let commands = self.apply(t)?;
        let wrist_fb = match measured_wrist {
            Some(w) => [w[0], w[1], w[2]],
            None => self.plant.wrist_position(q_fb),
        };
        let e = [0, 1, 2].map(|i| goal.wrist_m[i] - wrist_fb[i]);
        self.advance_to(t + dt, [0.0; 3])?;
        let index = self.state.updates;
        self.state.updates += 1;
        let wrist = self.wrist_m();
        Ok(ControlUpdate {
            update_index: index,
            t_s: t,
            commands,
            u_applied: self.u_applied.clone(),
            wrist_m: wrist,
            wrist_error_m: e,
            wrist_error_norm_m: (e[0] * e[0] + e[1] * e[1] + e[2] * e[2]).sqrt(),
            voluntary_share,
            shadow_divergence_m: measured_wrist.map(|_| distance_m(&wrist, &wrist_fb)),
        })
    }

    /// Pass `u_fes` through recruitment and the limiter; set the applied excitation to
    /// what the passed commands deliver.
    fn apply(&mut self, t_s: f64) -> Result<Vec<StimCommand>, EngineError> {
        for u in self.u_fes.iter_mut() {
            *u = if u.is_finite() {
                u.clamp(0.0, 1.0)
            } else {
                0.0
            };
        }
        let requested = self
            .spec
            .recruitment
            .commands(&self.u_fes, t_s)
            .map_err(|e| self.set_fault(format!("recruitment: {e}")))?;
        let passed = self
            .limiter
            .limit_all(&requested)
            .map_err(|e| self.set_fault(format!("safety limiter: {e}")))?;
        let cal = self.spec.recruitment.channels();
        let mut commands = Vec::with_capacity(passed.len());
        for (g, p) in passed.iter().enumerate() {
            let c = p.command;
            let r = &cal[g];
            // The excitation the passed pulse width recruits (the inverse of Recruitment).
            self.u_applied[g] = if c.is_off() || c.pulse_width_us < r.threshold_pulse_width_us {
                0.0
            } else {
                ((c.pulse_width_us - r.threshold_pulse_width_us)
                    / (r.saturation_pulse_width_us - r.threshold_pulse_width_us))
                    .clamp(0.0, 1.0)
            };
            commands.push(c);
        }
        self.u_elements.fill(0.0);
        for (elements, &u) in self.group_elements.iter().zip(&self.u_applied) {
            for &e in elements {
                if let Some(o) = self.u_elements.get_mut(e) {
                    *o = o.max(u);
                }
            }
        }
        Ok(commands)
    }

    /// Step the simulator until `t_end`, with `hand_force_n` added to the auxiliary force.
    fn advance_to(&mut self, t_end: f64, hand_force_n: [f64; 3]) -> Result<(), EngineError> {
        let h = self.spec.h_s;
        while self.state.t_s + 0.5 * h < t_end {
            self.step_once(hand_force_n)?;
        }
        Ok(())
    }

    fn step_once(&mut self, hand_force_n: [f64; 3]) -> Result<(), EngineError> {
        let h = self.spec.h_s;
        let mut loads = Loads {
            hand_force_n,
            ..Loads::default()
        };
        if self.aux_left > 0 {
            let w = self.wrist_m();
            for i in 0..3 {
                let e = self.aux_goal_m[i] - w[i];
                self.aux_integral[i] += e * h;
                loads.hand_force_n[i] += 2000.0 * e + 100.0 * self.aux_integral[i];
            }
            self.aux_left -= 1;
        }
        // The stimulated excitation reaches the plant through the patient, if there is
        // one (reflexes, fatigue: `VirtualPatient::step`, as `control::therapy` does).
        let stepped = match self.patient.as_mut() {
            Some(p) => {
                let sdot = &self.stepper.xdot[self.plant.layout().s()];
                match p.step(&self.intent, &self.u_elements, sdot, &mut self.u_plant) {
                    Ok(()) => self.stepper.step(self.plant, &self.u_plant, &loads),
                    Err(e) => return Err(self.set_fault(format!("the virtual patient: {e}"))),
                }
            }
            None => self.stepper.step(self.plant, &self.u_elements, &loads),
        };
        if let Err(e) = stepped {
            return Err(self.set_fault(e.to_string()));
        }
        if let Some(i) = self.stepper.x.iter().position(|v| !v.is_finite()) {
            let name = self.plant.state_name(i);
            return Err(self.set_fault(format!("the state `{name}` became non-finite")));
        }
        let n = self.plant.ndof();
        if let Some(why) = self
            .plant
            .dof_outside_range(&self.stepper.x[..n], STATE_RANGE_MARGIN_RAD)
        {
            return Err(self.set_fault(format!("the arm left the model: {why}")));
        }
        self.state.steps += 1;
        self.state.t_s = self.state.steps as f64 * h;
        Ok(())
    }

    /// Advance `steps` simulator steps with the group excitations `u` (through
    /// recruitment and the limiter, as one update) and a hand force.
    pub fn step(
        &mut self,
        steps: usize,
        u: Option<&[f64]>,
        hand_force_n: [f64; 3],
    ) -> Result<(), EngineError> {
        self.check_fault()?;
        if steps == 0 || steps > 100_000 {
            return Err(invalid("steps", "must be in [1, 100000]"));
        }
        if hand_force_n.iter().any(|v| !v.is_finite()) {
            return Err(invalid("hand_force_n", "needs 3 finite values (N)"));
        }
        if let Some(u) = u {
            let ng = self.spec.groups.len();
            if u.len() != ng {
                return Err(invalid(
                    "excitation",
                    format!("{} values for {ng} stimulation groups", u.len()),
                ));
            }
            if let Some(i) = u.iter().position(|v| !(0.0..=1.0).contains(v)) {
                return Err(invalid(
                    format!("excitation[{i}]"),
                    format!("{} is not in [0, 1]", u[i]),
                ));
            }
            self.u_fes.copy_from_slice(u);
            let t = self.state.t_s;
            self.apply(t)?;
        }
        for _ in 0..steps {
            self.step_once(hand_force_n)?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_emg_layer_stimulates_what_the_voluntary_drive_lacks() {
        let mut out = [0.0; 3];
        let full = AssistSettings::default();
        let s = emg_influence(
            &full,
            &[0.5, 0.0, 0.5],
            &[0.25, 0.9, 1.0],
            &[1.0; 3],
            &mut out,
        )
        .unwrap();
        assert_eq!(out, [0.25, 0.0, 0.0]);
        assert!((s - 0.75).abs() < 1e-12);
        let plain = AssistSettings { gain: 0.0 };
        let s = emg_influence(
            &plain,
            &[0.5, 0.0, 0.5],
            &[0.25, 0.9, 1.0],
            &[1.0, 1.0, 0.4],
            &mut out,
        )
        .unwrap();
        assert_eq!((out, s), ([0.5, 0.0, 0.4], 0.0));
        assert!(emg_influence(&full, &[0.5], &[0.1, 0.2], &[1.0], &mut out[..1]).is_err());
    }
}
