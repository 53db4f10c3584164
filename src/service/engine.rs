//! One session's control engine: an adapter around the one [`TreatmentLoop`] (issue 19)
//! that checks frames, cuts them into control updates, maps the loop's faults to errors
//! and keeps what survives a restart. No I/O and no clock: the actor measures latency
//! around it and persists what it returns.
//!
//! Per 30 Hz update the loop does the tick of ARCHITECTURE.md: the EMG since the last
//! update through the processor (û_vol per group), the static controller's u_required
//! (from the measured joint angles when the device sends them, the simulator then running
//! beside as a shadow, else from the simulator's), the EMG-influenced layer, recruitment,
//! the patient's [`SafetyLimiter`](crate::stim::SafetyLimiter), then one update period of
//! the simulator through the session's [`VirtualPatient`] when the patient has a profile.
//! Without measured kinematics the simulator is the patient, and its voluntary effort is
//! the streamed EMG ([`EmgIntent`]): the effort the assist layer credits is the effort
//! the arm makes.
//!
//! Every input is checked before any state changes, so a rejected frame leaves the
//! session as it was. A fault (a non-finite state, the arm far out of range) stops
//! stimulation and every later request gets it.

use crate::control::assist::AssistSettings;
use crate::control::treatment::{
    EmgFrontEnd, EmgIntent, LoopState, Measured, PatientSide, Stimulation, TreatmentError,
    TreatmentLoop, TreatmentParts,
};
use crate::control::{ArmKnowledge, ControllerSettings, Goal, Linearization, LoopSettings};
use crate::emg::{MvcCalibration, ProcessorConfig, Pulse};
use crate::ident::config::config_angles;
use crate::ident::identify::Identified;
use crate::physio::{PatientProfile, VirtualPatient};
use crate::sim::Plant;
use crate::sim::kinematics::distance_m;
use crate::stim::{Recruitment, SafetyLimits, StimCommand};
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

impl From<TreatmentError> for EngineError {
    fn from(e: TreatmentError) -> Self {
        match e {
            TreatmentError::Invalid { field, reason } => EngineError::Invalid { field, reason },
            TreatmentError::Precondition(why) => EngineError::Precondition(why),
            TreatmentError::Faulted(why) => EngineError::Faulted(why),
        }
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
    /// When the simulator's steps re-linearise the skeleton.
    pub linearization: Linearization,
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

/// The most EMG one frame (gRPC) or batch (REST) may carry (s). A device sends 1/30 s
/// per frame; the slew limit acts per control update, so a frame of many seconds would
/// ramp a channel from 0 to its maximum in one call and its replies would arrive as a
/// burst. 250 ms is 7.5 updates at 30 Hz.
pub const MAX_FRAME_S: f64 = 0.25;

/// The most samples per channel in one frame at `fs_hz`.
pub fn max_frame_samples(fs_hz: f64) -> usize {
    (MAX_FRAME_S * fs_hz).ceil() as usize
}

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
/// posture nearest the centre settles 70 mm off, the third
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
        let mut trial = Engine::build(plant, spec, Some(knowledge), None, x_rest)?;
        trial.hold(goal, &s.q_rad)?;
        let mut errors = Vec::with_capacity(updates);
        for _ in 0..updates {
            match trial.update() {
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

/// The plant elements of each of the spec's stimulation groups.
fn group_elements(plant: &Plant, spec: &EngineSpec) -> Vec<Vec<usize>> {
    spec.groups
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
        .collect()
}

/// The session's side of the loop: streamed EMG as the patient's effort, the patient's
/// recruitment and limits, their virtual patient (with the saved fatigue) if they have a
/// profile.
fn patient_side(
    plant: &Plant,
    spec: &EngineSpec,
    fitness: &[f64],
) -> Result<PatientSide<'static>, EngineError> {
    let patient = match &spec.profile {
        Some(profile) => {
            let mut p = VirtualPatient::new(plant.model(), profile, spec.h_s)
                .map_err(|e| invalid("profile", e.to_string()))?;
            // A saved fitness that does not fit the patient leaves them rested.
            if !fitness.is_empty() {
                p.restore_fitness(fitness).ok();
            }
            Some(p)
        }
        None => None,
    };
    let mvc = MvcCalibration::new(spec.emg.mvc_envelope_mv.clone())
        .map_err(|e| invalid("emg.mvc_envelope_mv", e.to_string()))?;
    let channel_groups = spec
        .emg
        .channel_groups
        .iter()
        .map(|g| {
            g.as_ref()
                .and_then(|g| spec.groups.iter().position(|n| n == g))
        })
        .collect();
    Ok(PatientSide {
        assist: spec.assist.clone(),
        policy: Stimulation::EmgInfluenced,
        emg: Some(EmgFrontEnd {
            fs_hz: spec.emg.fs_hz,
            channel_groups,
            processor: spec.processor.clone(),
            mvc,
        }),
        recruitment: spec.recruitment.clone(),
        limits: spec.limits,
        patient,
        intent: Box::new(EmgIntent),
        sensor: None,
    })
}

/// What an engine hands over when the session's model changes: the loop's state (the
/// simulator, the patient, the EMG pipeline, the limiter with its history, the goal) and
/// the frame counters.
pub struct EngineCarry {
    state: LoopState,
    samples: u64,
    placed: bool,
    goal_choice: Option<GoalChoice>,
}

/// The session's engine, borrowing the patient's arm and the active model's knowledge.
pub struct Engine<'a> {
    plant: &'a Plant,
    spec: &'a EngineSpec,
    lp: TreatmentLoop<'a>,
    /// EMG frames consumed since the session began.
    samples: u64,
    /// Whether the arm has been put at the goal posture.
    placed: bool,
    goal_choice: Option<GoalChoice>,
    chunk: Vec<f64>,
    chunk_pulses: Vec<Pulse>,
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
        let mut engine = Engine::build(plant, spec, model.map(|(k, _)| k), state, x_rest)?;
        if let Some((knowledge, id)) = model {
            engine.choose(knowledge, id, x_rest)?;
        }
        Ok(engine)
    }

    /// The same session under a new model version (a re-identification finished): the
    /// loop's state carries over, limiter history and goal included, so no command jumps
    /// by more than the slew. A session that had no goal yet gets [`choose_goal`]'s.
    pub fn with_model(
        plant: &'a Plant,
        spec: &'a EngineSpec,
        knowledge: &'a ArmKnowledge,
        id: &Identified,
        carry: EngineCarry,
        x_rest: &[f64],
    ) -> Result<Engine<'a>, EngineError> {
        check_groups(knowledge, spec)?;
        let had_goal = carry.goal_choice.is_some();
        let lp = TreatmentLoop::resume(plant, knowledge, carry.state, Box::new(EmgIntent))?;
        let mut engine = Engine {
            plant,
            spec,
            lp,
            samples: carry.samples,
            placed: carry.placed,
            goal_choice: carry.goal_choice,
            chunk: Vec::new(),
            chunk_pulses: Vec::new(),
        };
        if !had_goal {
            engine.choose(knowledge, id, x_rest)?;
        }
        Ok(engine)
    }

    /// The one treatment loop this engine adapts (the seam a test holds the service,
    /// the demo and `bench control` to).
    pub fn treatment_loop(&self) -> &TreatmentLoop<'a> {
        &self.lp
    }

    /// Hand the state over for [`Self::with_model`].
    pub fn into_carry(self) -> EngineCarry {
        EngineCarry {
            state: self.lp.into_state(),
            samples: self.samples,
            placed: self.placed,
            goal_choice: self.goal_choice,
        }
    }

    /// The loop with `knowledge`'s controller (or none), from `state` or at rest.
    fn build(
        plant: &'a Plant,
        spec: &'a EngineSpec,
        knowledge: Option<&'a ArmKnowledge>,
        state: Option<EngineState>,
        x_rest: &[f64],
    ) -> Result<Engine<'a>, EngineError> {
        if let Some(k) = knowledge {
            check_groups(k, spec)?;
        }
        let mut state = state.unwrap_or(EngineState {
            x: x_rest.to_vec(),
            t_s: 0.0,
            steps: 0,
            updates: 0,
            samples: 0,
            placed: false,
            fitness: Vec::new(),
        });
        if plant.check_state(&state.x, "state.x").is_err() {
            state.x = x_rest.to_vec();
            state.placed = false;
        }
        let side = patient_side(plant, spec, &state.fitness)?;
        let mut lp = TreatmentLoop::new(TreatmentParts {
            plant,
            knowledge,
            group_elements: group_elements(plant, spec),
            loop_settings: LoopSettings {
                h_s: spec.h_s,
                update_hz: spec.update_hz,
                aux_steps: spec.aux_steps,
                linearization: spec.linearization,
                ..LoopSettings::default()
            },
            controller: spec.controller.clone(),
            side,
            x0: state.x.clone(),
        })?;
        lp.restore_clock(state.t_s, state.steps, state.updates);
        Ok(Engine {
            plant,
            spec,
            lp,
            samples: state.samples,
            placed: state.placed,
            goal_choice: None,
            chunk: Vec::new(),
            chunk_pulses: Vec::new(),
        })
    }

    /// Choose the goal and hold it.
    fn choose(
        &mut self,
        knowledge: &ArmKnowledge,
        id: &Identified,
        x_rest: &[f64],
    ) -> Result<(), EngineError> {
        let c = choose_goal(self.plant, self.spec, knowledge, id, x_rest)?;
        self.hold(c.goal.clone(), &c.q_rad)?;
        self.goal_choice = Some(c);
        Ok(())
    }

    /// Hold `goal`; an arm not yet placed is put at rest at `q_rad` first, with the
    /// stabilising force of §6.1.
    fn hold(&mut self, goal: Goal, q_rad: &[f64]) -> Result<(), EngineError> {
        if !self.placed {
            self.lp.place_at(q_rad)?;
            self.placed = true;
        }
        self.lp.set_goal(goal);
        Ok(())
    }

    /// How the goal was chosen, if there is one.
    pub fn goal_choice(&self) -> Option<&GoalChoice> {
        self.goal_choice.as_ref()
    }

    pub fn state(&self) -> EngineState {
        EngineState {
            x: self.lp.x().to_vec(),
            t_s: self.lp.t_s(),
            steps: self.lp.steps(),
            updates: self.lp.updates(),
            samples: self.samples,
            placed: self.placed,
            fitness: self
                .lp
                .patient()
                .map_or_else(Vec::new, |p| p.fitness().to_vec()),
        }
    }

    pub fn fault(&self) -> Option<&str> {
        self.lp.fault()
    }

    pub fn has_model(&self) -> bool {
        self.lp.has_controller()
    }

    pub fn wrist_m(&self) -> [f64; 3] {
        self.lp.wrist_m()
    }

    /// The goal minus the wrist (m) now, if there is a goal: what a stop reports as the
    /// last known tracking error.
    pub fn wrist_error_m(&self) -> Option<[f64; 3]> {
        let goal = self.lp.goal()?;
        let w = self.lp.wrist_m();
        Some([0, 1, 2].map(|i| goal.wrist_m[i] - w[i]))
    }

    /// Session time as the proto defines it: EMG samples received / sample rate (s).
    pub fn emg_time_s(&self) -> f64 {
        self.samples as f64 / self.spec.emg.fs_hz
    }

    pub fn q_rad(&self) -> &[f64] {
        self.lp.q_rad()
    }

    pub fn u_applied(&self) -> &[f64] {
        self.lp.u_applied()
    }

    pub fn t_s(&self) -> f64 {
        self.lp.t_s()
    }

    pub fn updates(&self) -> u64 {
        self.lp.updates()
    }

    /// New safety limits and recruitment from the next update on (a clinician's change
    /// while the session is open; [`TreatmentLoop::set_limits`]). On error nothing changes.
    pub fn set_limits(
        &mut self,
        limits: SafetyLimits,
        recruitment: Recruitment,
    ) -> Result<(), EngineError> {
        Ok(self.lp.set_limits(limits, recruitment)?)
    }

    /// The limits in force.
    pub fn limits(&self) -> &SafetyLimits {
        self.lp.limits()
    }

    /// Stimulation to zero at once (a stall, a disconnect, a drain, a close): every
    /// channel off through the limiter's stop. Returns the commands.
    pub fn stop(&mut self) -> Vec<StimCommand> {
        self.lp.stop()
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
        let most = max_frame_samples(self.spec.emg.fs_hz);
        if frames > most {
            return Err(invalid(
                "channels",
                format!(
                    "{frames} samples per channel in one frame: at most {most} \
                     ({MAX_FRAME_S} s at {} Hz)",
                    self.spec.emg.fs_hz
                ),
            ));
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
        if let Some(f) = self.lp.fault() {
            return Err(EngineError::Faulted(f.to_string()));
        }
        if !self.lp.has_controller() {
            return Err(EngineError::Precondition(
                "the session has no model version yet: identification has not finished".into(),
            ));
        }
        let frames = self.check_block(block)?;
        let n = block.samples.len();
        let mut pulses = block.pulses.clone();
        pulses.sort_by_key(|p| p.frame);
        let samples_per_update = self.spec.emg.fs_hz / self.spec.update_hz;
        let measured_wrist = block
            .measured_wrist_m
            .as_deref()
            .map(|w| [w[0], w[1], w[2]]);
        let measured = block
            .measured_q_rad
            .as_deref()
            .zip(measured_wrist)
            .map(|(q_rad, wrist_m)| Measured { q_rad, wrist_m });
        let mut out = Vec::new();
        let mut start = 0;
        while start < frames {
            // The sample count at which the next update is due.
            let due = ((self.lp.updates() + 1) as f64 * samples_per_update).round() as u64;
            let need = due.saturating_sub(self.samples).max(1) as usize;
            let end = (start + need).min(frames);
            self.chunk.clear();
            for i in start..end {
                for c in 0..n {
                    self.chunk.push(block.samples[c][i]);
                }
            }
            self.chunk_pulses.clear();
            self.chunk_pulses.extend(
                pulses
                    .iter()
                    .filter(|p| p.frame >= start && p.frame < end)
                    .map(|p| Pulse {
                        channel: p.channel,
                        frame: p.frame - start,
                    }),
            );
            self.lp.feed_emg(&self.chunk, &self.chunk_pulses)?;
            self.samples += (end - start) as u64;
            start = end;
            if self.samples >= due {
                let tick = self.lp.tick(measured)?;
                let wrist = self.lp.wrist_m();
                out.push(ControlUpdate {
                    update_index: tick.update_index,
                    t_s: self.emg_time_s(),
                    commands: tick.commands,
                    u_applied: tick.u_applied,
                    wrist_m: wrist,
                    wrist_error_m: tick.wrist_error_m,
                    wrist_error_norm_m: tick.wrist_error_norm_m,
                    voluntary_share: tick.voluntary_share,
                    shadow_divergence_m: measured_wrist.map(|w| distance_m(&wrist, &w)),
                });
            }
        }
        Ok(out)
    }

    /// One control update with no new EMG (the goal check's holds).
    fn update(&mut self) -> Result<ControlUpdate, EngineError> {
        let tick = self.lp.tick(None)?;
        Ok(ControlUpdate {
            update_index: tick.update_index,
            t_s: tick.t_s,
            commands: tick.commands,
            u_applied: tick.u_applied,
            wrist_m: self.lp.wrist_m(),
            wrist_error_m: tick.wrist_error_m,
            wrist_error_norm_m: tick.wrist_error_norm_m,
            voluntary_share: tick.voluntary_share,
            shadow_divergence_m: None,
        })
    }

    /// Advance `steps` simulator steps with the group excitations `u` (through
    /// recruitment and the limiter, as one update) and a hand force; the commands that
    /// the limiter passed for `u` (none without `u`), for the stimulation log.
    pub fn step(
        &mut self,
        steps: usize,
        u: Option<&[f64]>,
        hand_force_n: [f64; 3],
    ) -> Result<Vec<StimCommand>, EngineError> {
        Ok(self.lp.manual(steps, u, hand_force_n)?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_frame_holds_at_most_a_quarter_second() {
        assert_eq!(max_frame_samples(2000.0), 500);
        assert_eq!(max_frame_samples(1000.0), 250);
    }
}
