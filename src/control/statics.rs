//! The static controller (thesis §6.1; Wolf & Schearer, ICORR 2019): inverse statics
//! from the identified models plus wrist-position PID feedback.
//!
//! At every stimulation update, for a goal (a wrist position and the configuration q_d
//! that holds it):
//!
//! ```text
//! F   = Kp e + Ki ∫e − Kd ẇ,          e = wrist_goal − wrist, ẇ the wrist's velocity (N)
//! τ_d = p̂(q_d) + J(q_d)ᵀ F + K_q (q_d − q)   (the 4 torques of the configuration angles)
//! u   = argmin ‖R̂(q_d) u − τ_d‖² + λ‖u‖²,  0 ≤ u ≤ u_max
//! ```
//!
//! p̂ and R̂ are the identified models ([`crate::ident`]): p̂(q) is the hand-equivalent
//! torque that holds the relaxed arm at q, and column j of R̂ the part of it that group j
//! supplies at full excitation, so muscles that replace a hand force F_hold + F need
//! R̂ u = p̂ + Jᵀ F. The controller knows the arm's kinematics (for J, as the thesis
//! does) and the identified models, never the plant's muscles.
//!
//! J is taken at the goal's posture, like p̂ and R̂, so that the three terms of
//! R̂ u = p̂ + Jᵀ F are torques about the same configuration. With J at the measured q
//! the PID's force is turned into torques about a posture the solver is not solving for:
//! on a waypoint switch between postures 0.4–0.5 rad apart (the default arm lifting from
//! the hanging posture near the shoulder's elevation bound) the arm then stalls 7–17 cm
//! short. Reaching the default arm's [0.137, −0.131, −0.334] m from 20 random starts
//! ended with a median of 165 mm and no success with J(q), 15.5 mm and 100 % with J(q_d).

use super::solver::{ExcitationSolver, SolverError};
use crate::ident::config::{ConfigAngles, config_angles, load_point_jacobian};
use crate::ident::gp::{N_OUT, TorqueModel};
use crate::ident::identify::{IdentError, Identified};
use crate::sim::{Plant, SimError};
use nalgebra::{DMatrix, DVector, Matrix3xX};
use serde::{Deserialize, Serialize};

#[derive(Debug, thiserror::Error)]
pub enum ControlError {
    #[error(transparent)]
    Ident(#[from] IdentError),
    #[error(transparent)]
    Sim(#[from] SimError),
    #[error(transparent)]
    Solver(#[from] SolverError),
    #[error(transparent)]
    Path(#[from] super::path::PathError),
    #[error("`{field}` is invalid: {reason}")]
    Invalid { field: String, reason: String },
    #[error(
        "the wrist target {target_m:?} is out of reach: the closest pose leaves it {miss_m:.3} m away"
    )]
    Unreachable { target_m: [f64; 3], miss_m: f64 },
    #[error("the start {start_m:?} is not feasible: {reason}")]
    InfeasibleStart { start_m: [f64; 3], reason: String },
    #[error("the feasibility map belongs to another identification ({found}, expected {expected})")]
    WrongFeasibilityMap { expected: String, found: String },
    #[error(transparent)]
    Treatment(#[from] super::treatment::TreatmentError),
    #[error("cancelled")]
    Cancelled,
}

pub(crate) fn invalid(field: impl Into<String>, reason: impl Into<String>) -> ControlError {
    ControlError::Invalid {
        field: field.into(),
        reason: reason.into(),
    }
}

/// What the controller knows of the patient's arm: the identified models and, for each
/// stimulated group, the plant elements its channel excites.
#[derive(Debug, Clone)]
pub struct ArmKnowledge {
    pub passive: TorqueModel,
    pub muscles: Vec<TorqueModel>,
    pub group_names: Vec<String>,
    /// Plant element indices per group.
    pub group_elements: Vec<Vec<usize>>,
    /// Hash of the identification these models come from ([`ident_hash`]).
    pub ident_hash: String,
}

/// Content hash of an identification file (FNV-1a of its canonical JSON), the version a
/// feasibility map belongs to.
pub fn ident_hash(id: &Identified) -> String {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in id.to_json().as_bytes() {
        h ^= u64::from(*b);
        h = h.wrapping_mul(0x0100_0000_01b3);
    }
    format!("{h:016x}")
}

impl ArmKnowledge {
    /// The identified models of `id`, checked to belong to the plant's model.
    pub fn new(id: &Identified, plant: &Plant) -> Result<ArmKnowledge, ControlError> {
        id.check_model(plant.model())?;
        let (passive, muscles) = id.torque_models()?;
        let group_elements = id
            .groups
            .iter()
            .map(|g| {
                let mut e: Vec<usize> = g
                    .elements
                    .iter()
                    .flat_map(|n| plant.model().select_muscles(n))
                    .collect();
                e.sort_unstable();
                e.dedup();
                e
            })
            .collect();
        Ok(ArmKnowledge {
            passive,
            muscles,
            group_names: id.groups.iter().map(|g| g.name.clone()).collect(),
            group_elements,
            ident_hash: ident_hash(id),
        })
    }

    pub fn ngroups(&self) -> usize {
        self.muscles.len()
    }

    /// Spread group excitations onto the plant's elements (`out` has one entry per element).
    pub fn element_excitations(&self, u_groups: &[f64], out: &mut [f64]) {
        out.fill(0.0);
        for (elements, &u) in self.group_elements.iter().zip(u_groups) {
            for &e in elements {
                if let Some(o) = out.get_mut(e) {
                    *o = o.max(u);
                }
            }
        }
    }
}

/// Gains of the wrist PID (thesis §6.1 tuned Kp = 300, Ki = 100).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PidGains {
    pub kp_n_per_m: f64,
    pub ki_n_per_ms: f64,
    /// Damping on the measured wrist velocity (N·s/m). The thesis tunes Kp and Ki only;
    /// without damping the stimulated arm rings and drifts off its holds. On the default
    /// arm (89 mapped points, each held 4 s from rest) the median error after 4 s is
    /// 50 mm at Kd = 0, 5.3 mm at 15 and 6.0 mm at 30; the 960-point map holds 183, 360
    /// and 337 points; 20 reaches to the acceptance target end with a median 237, 11.1
    /// and 8.2 mm (success 0, 100, 95 %), and to the map's corner [−0.001, −0.298,
    /// −0.120] m with 28.8, 17.1 and 16.6 mm (25, 90, 75 %). Hence 15. (Measured with
    /// step goals, before `FollowerSettings::goal_ramp_s` became 0.6 s.)
    pub kd_ns_per_m: f64,
    /// Anti-windup: the integral term's force is held within ± this per axis (N).
    pub integral_limit_n: f64,
    /// Stiffness toward the goal's configuration angles (N·m/rad), added to τ_d. A wrist
    /// force cannot turn the arm about the shoulder–wrist axis (Jᵀ F has no component
    /// along J's null space), so this holds the swivel where the feedforward alone lets it
    /// drift. Off (0) by default: with the damping above it holds more map points (407
    /// at 10 against 360 at 0 on the default arm) but ruins the reaches (median 34 and
    /// 44 mm, success 30 and 0 %, at the two targets of `kd_ns_per_m`'s note, against 11.1
    /// and 17.1 mm, 100 and 90 %). Near the shoulder's elevation bound, where the reaches
    /// end, the elevation plane and the axial rotation turn the humerus about nearly one
    /// axis, so q_d − q is large in their difference although the arm is where it should
    /// be; the torque it asks for there is one the muscles cannot make (the solver's
    /// residual grows with it), and it distorts the rest of the solution.
    pub config_kp_nm_per_rad: f64,
}

impl Default for PidGains {
    fn default() -> Self {
        PidGains {
            kp_n_per_m: 300.0,
            ki_n_per_ms: 100.0,
            kd_ns_per_m: 15.0,
            integral_limit_n: 40.0,
            config_kp_nm_per_rad: 0.0,
        }
    }
}

impl PidGains {
    pub fn validate(&self) -> Result<(), ControlError> {
        for (field, v) in [
            ("pid.kp_n_per_m", self.kp_n_per_m),
            ("pid.ki_n_per_ms", self.ki_n_per_ms),
            ("pid.kd_ns_per_m", self.kd_ns_per_m),
            ("pid.integral_limit_n", self.integral_limit_n),
            ("pid.config_kp_nm_per_rad", self.config_kp_nm_per_rad),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(invalid(field, format!("{v}: must be finite and ≥ 0")));
            }
        }
        Ok(())
    }
}

/// The wrist PID: force toward the goal, with a clamped integral (no windup) and a
/// derivative term on the measured wrist rather than on the error, so that a step of the
/// goal (a waypoint switch) does not kick the force (Åström & Hägglund, *PID Controllers*,
/// 2nd ed., §3.4 "set-point weighting").
#[derive(Debug, Clone, Default)]
pub struct Pid {
    integral_ms: [f64; 3],
    prev_wrist_m: Option<[f64; 3]>,
}

impl Pid {
    /// Force (N) toward `goal_m` with the wrist measured at `wrist_m`, `dt_s` after the
    /// last call.
    pub fn force(
        &mut self,
        g: &PidGains,
        goal_m: [f64; 3],
        wrist_m: [f64; 3],
        dt_s: f64,
    ) -> [f64; 3] {
        let mut f = [0.0; 3];
        for i in 0..3 {
            let e = goal_m[i] - wrist_m[i];
            self.integral_ms[i] += e * dt_s;
            if g.ki_n_per_ms > 0.0 {
                let lim = g.integral_limit_n / g.ki_n_per_ms;
                self.integral_ms[i] = self.integral_ms[i].clamp(-lim, lim);
            }
            let velocity_mps = match self.prev_wrist_m {
                Some(p) if dt_s > 0.0 => (wrist_m[i] - p[i]) / dt_s,
                _ => 0.0,
            };
            f[i] = g.kp_n_per_m * e + g.ki_n_per_ms * self.integral_ms[i]
                - g.kd_ns_per_m * velocity_mps;
        }
        self.prev_wrist_m = Some(wrist_m);
        f
    }

    /// The integral term's force (N).
    pub fn integral_force_n(&self, g: &PidGains) -> [f64; 3] {
        self.integral_ms.map(|v| g.ki_n_per_ms * v)
    }

    pub fn reset(&mut self) {
        *self = Pid::default();
    }
}

/// Settings of the static controller.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ControllerSettings {
    pub pid: PidGains,
    /// λ of the excitation solver (N²·m²). With 9 groups and 4 torques the unregularised
    /// solution jumps between group combinations from one update to the next; λ = 50
    /// (7 N·m per unit of u, against R columns of 10–70 N·m) smooths it, and the PID's
    /// integral takes up the small bias (feasible share of the default arm's grid:
    /// 13 % at λ = 1, 20 % at 50, 9 % at 200).
    pub lambda_nm2: f64,
    /// Per-group ceilings of u (comfort and safety); empty means 1 for every group.
    #[serde(default)]
    pub u_max: Vec<f64>,
}

impl Default for ControllerSettings {
    fn default() -> Self {
        ControllerSettings {
            pid: PidGains::default(),
            lambda_nm2: 50.0,
            u_max: Vec::new(),
        }
    }
}

impl ControllerSettings {
    /// Inverse statics alone, R̂ u = p̂ at q_d with no wrist feedback: the patient's
    /// healthy intent ([`super::therapy`]) and the EMG-triggered pattern
    /// ([`super::rehab`]).
    pub fn feedforward() -> Self {
        let mut s = ControllerSettings::default();
        s.pid.kp_n_per_m = 0.0;
        s.pid.ki_n_per_ms = 0.0;
        s.pid.kd_ns_per_m = 0.0;
        s
    }
}

/// What the controller aims at: the wrist position and the configuration that holds it.
#[derive(Debug, Clone, PartialEq)]
pub struct Goal {
    pub wrist_m: [f64; 3],
    pub config_rad: ConfigAngles,
    /// The plant's joint angles of that configuration (rad); empty if unknown.
    pub q_rad: Vec<f64>,
}

/// One stimulation update's output.
#[derive(Debug, Clone, PartialEq)]
pub struct Update {
    /// Excitation per stimulated group.
    pub u: Vec<f64>,
    /// R̂ u − τ_d (N·m): what the muscles cannot supply.
    pub residual_nm: [f64; 4],
    /// ‖wrist_goal − wrist‖ (m).
    pub wrist_error_m: f64,
    /// The PID force (N).
    pub pid_force_n: [f64; 3],
    /// The desired torque τ_d (N·m).
    pub tau_d_nm: [f64; 4],
}

/// The static controller with its state (the PID) and work buffers.
#[derive(Debug, Clone)]
pub struct StaticController<'k> {
    knowledge: &'k ArmKnowledge,
    settings: ControllerSettings,
    pid: Pid,
    solver: ExcitationSolver,
    r: DMatrix<f64>,
    tau: DVector<f64>,
    u_max: DVector<f64>,
    at_goal: Option<AtGoal>,
}

/// What depends on the goal alone: p̂ and R̂ at its configuration, and the hand Jacobian
/// at its posture (when it has one). A goal holds for many updates, and under `fesarm
/// loadtest` the GP means were 8 % of a session's tick (issue 20), so they are computed
/// once per goal; the values are the same bits as computed afresh.
#[derive(Debug, Clone)]
struct AtGoal {
    config_rad: ConfigAngles,
    q_rad: Vec<f64>,
    p: [f64; N_OUT],
    r: DMatrix<f64>,
    j: Option<Matrix3xX<f64>>,
}

impl AtGoal {
    fn of(knowledge: &ArmKnowledge, plant: &Plant, goal: &Goal, ndof: usize) -> AtGoal {
        let mut r = DMatrix::zeros(4, knowledge.muscles.len());
        for (g, model) in knowledge.muscles.iter().enumerate() {
            let rg = model.predict_mean(&goal.config_rad);
            for k in 0..4 {
                r[(k, g)] = rg[k];
            }
        }
        AtGoal {
            config_rad: goal.config_rad,
            q_rad: goal.q_rad.clone(),
            p: knowledge.passive.predict_mean(&goal.config_rad),
            r,
            j: (goal.q_rad.len() == ndof).then(|| load_point_jacobian(plant, &goal.q_rad)),
        }
    }

    fn holds_for(&self, goal: &Goal) -> bool {
        self.config_rad == goal.config_rad && self.q_rad == goal.q_rad
    }
}

impl<'k> StaticController<'k> {
    pub fn new(
        knowledge: &'k ArmKnowledge,
        settings: ControllerSettings,
    ) -> Result<StaticController<'k>, ControlError> {
        settings.pid.validate()?;
        if !(settings.lambda_nm2.is_finite() && settings.lambda_nm2 >= 0.0) {
            return Err(invalid("lambda_nm2", "must be finite and ≥ 0"));
        }
        let m = knowledge.ngroups();
        let u_max = if settings.u_max.is_empty() {
            DVector::from_element(m, 1.0)
        } else if settings.u_max.len() == m {
            DVector::from_column_slice(&settings.u_max)
        } else {
            return Err(invalid(
                "u_max",
                format!("{} values for {m} groups", settings.u_max.len()),
            ));
        };
        Ok(StaticController {
            knowledge,
            settings,
            pid: Pid::default(),
            solver: ExcitationSolver::new(),
            r: DMatrix::zeros(4, m),
            tau: DVector::zeros(4),
            u_max,
            at_goal: None,
        })
    }

    pub fn knowledge(&self) -> &ArmKnowledge {
        self.knowledge
    }

    pub fn reset(&mut self) {
        self.pid.reset();
    }

    /// Change the per-group ceilings (fatigue, comfort, the EMG layer).
    pub fn set_u_max(&mut self, u_max: &[f64]) -> Result<(), ControlError> {
        if u_max.len() != self.u_max.len() {
            return Err(invalid(
                "u_max",
                format!("{} values for {} groups", u_max.len(), self.u_max.len()),
            ));
        }
        self.u_max.copy_from_slice(u_max);
        Ok(())
    }

    /// One update at joint angles `q` toward `goal`, `dt_s` after the previous one.
    pub fn update(
        &mut self,
        plant: &Plant,
        q: &[f64],
        goal: &Goal,
        dt_s: f64,
    ) -> Result<Update, ControlError> {
        let (e, f) = self.desired_torque(plant, q, goal, dt_s);
        let sol = self
            .solver
            .solve(&self.r, &self.tau, self.settings.lambda_nm2, &self.u_max)?;
        Ok(Update {
            u: sol.u.iter().copied().collect(),
            residual_nm: [0, 1, 2, 3].map(|k| sol.residual_nm[k]),
            wrist_error_m: e,
            pid_force_n: f,
            tau_d_nm: [0, 1, 2, 3].map(|k| self.tau[k]),
        })
    }

    /// [`Self::update`], and the stimulation that, added to the voluntary excitation
    /// `u_voluntary` the patient already makes (v = g·û_vol per group), gives τ_d: the
    /// EMG-influenced layer of §6.3, u_fes = b + δ with the per-group answer b =
    /// max(u_required − v, 0) ([`super::assist`]) and δ = argmin ‖R̂ δ + R̂ max(v −
    /// u_required, 0)‖² + λ‖δ‖² over 0 ≤ δ ≤ min(u_max, 1 − v) − b: more stimulation
    /// only where the voluntary excitation goes beyond u_required and its torque needs
    /// countering. Without voluntary excitation, u_fes = u_required exactly.
    ///
    /// Measured on a service session of the default arm and profile (the streamed EMG
    /// drives the simulated arm, issue 19), median wrist error with 300 ms bursts of
    /// 10 % MVC on every channel each second, against quiet EMG (2 % MVC): b alone
    /// leaves a voluntary contraction of a group that the goal does not need
    /// uncountered (15.4 mm against 3.6); the whole solve in torque space, argmin ‖R̂ u −
    /// (τ_d − R̂ v)‖², redistributes the stimulation over groups the hold was not found
    /// with, and a cooperative patient's hold runs away (228 mm); b + δ: 4.7 mm against
    /// 3.5, cooperative 5.6 mm. δ takes the hold's λ: at λ = 2 the bursts cost 9.4 mm,
    /// at 200 8.2 mm. (δ used to re-solve the hold's own regularised
    /// residual as well, a second solve even with no voluntary excitation: bursts
    /// 7.9 mm against 3.6.)
    pub fn update_with_voluntary(
        &mut self,
        plant: &Plant,
        q: &[f64],
        goal: &Goal,
        dt_s: f64,
        u_voluntary: &[f64],
    ) -> Result<(Update, Vec<f64>), ControlError> {
        if u_voluntary.len() != self.u_max.len() {
            return Err(invalid(
                "u_voluntary",
                format!(
                    "{} values for {} groups",
                    u_voluntary.len(),
                    self.u_max.len()
                ),
            ));
        }
        if let Some(i) = u_voluntary.iter().position(|v| !v.is_finite()) {
            return Err(invalid(format!("u_voluntary[{i}]"), "is not finite"));
        }
        let plain = self.update(plant, q, goal, dt_s)?;
        // The per-group answer first, then only what it leaves: the torque of the
        // voluntary excitation beyond u_required (b + v − u_required = max(v −
        // u_required, 0)), countered by more stimulation. Without such excess δ = 0, and
        // the hold is the plain update's.
        let mut base = vec![0.0; plain.u.len()];
        let mut tau = DVector::zeros(4);
        let mut room = self.u_max.clone();
        for (g, &v) in u_voluntary.iter().enumerate() {
            let v = v.clamp(0.0, 1.0);
            base[g] = (plain.u[g] - v).max(0.0);
            let excess = (v - plain.u[g]).max(0.0);
            for k in 0..4 {
                tau[k] -= self.r[(k, g)] * excess;
            }
            room[g] = (room[g].min(1.0 - v) - base[g]).max(0.0);
        }
        let sol = self
            .solver
            .solve(&self.r, &tau, self.settings.lambda_nm2, &room)?;
        let u_fes = base.iter().zip(sol.u.iter()).map(|(b, d)| b + d).collect();
        Ok((plain, u_fes))
    }

    /// τ_d into `self.tau` and R̂ at the goal into `self.r`; the wrist error (m) and the
    /// PID force (N).
    fn desired_torque(
        &mut self,
        plant: &Plant,
        q: &[f64],
        goal: &Goal,
        dt_s: f64,
    ) -> (f64, [f64; 3]) {
        let wrist = plant.wrist_position(q);
        let e = [0, 1, 2].map(|i| goal.wrist_m[i] - wrist[i]);
        let f = self
            .pid
            .force(&self.settings.pid, goal.wrist_m, wrist, dt_s);
        let at = match &mut self.at_goal {
            Some(a) if a.holds_for(goal) => a,
            slot => slot.insert(AtGoal::of(self.knowledge, plant, goal, q.len())),
        };
        // J at the goal's posture, as p̂ and R̂ (module documentation); at the measured one
        // only for a goal without joint angles.
        let measured_j;
        let j = match &at.j {
            Some(j) => j,
            None => {
                measured_j = load_point_jacobian(plant, q);
                &measured_j
            }
        };
        let c = config_angles(plant, q);
        let kq = self.settings.pid.config_kp_nm_per_rad;
        for k in 0..4 {
            self.tau[k] = at.p[k]
                + (0..3).map(|i| j[(i, k)] * f[i]).sum::<f64>()
                + kq * (goal.config_rad[k] - c[k]);
        }
        self.r.copy_from(&at.r);
        ((e[0] * e[0] + e[1] * e[1] + e[2] * e[2]).sqrt(), f)
    }
}

/// The configuration angles of a plant state's joint angles.
pub fn goal_at(plant: &Plant, q: &[f64]) -> Goal {
    Goal {
        wrist_m: plant.wrist_position(q),
        config_rad: config_angles(plant, q),
        q_rad: q.to_vec(),
    }
}

/// Settings of a closed-loop run of plant and controller.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LoopSettings {
    /// Plant step (s); §6.2 uses 3 ms.
    pub h_s: f64,
    /// Stimulation update rate (Hz); held between updates (§6.2: 13.3 to 50 Hz).
    pub update_hz: f64,
    /// Steps at the start with the auxiliary stabilising hand force (§6.1: 100).
    pub aux_steps: usize,
    /// Gains of that force, a PI toward the first goal (Table 5.2's 2000 and 100).
    pub aux_kp_n_per_m: f64,
    pub aux_ki_n_per_ms: f64,
    /// When the plant's steps take the skeleton's Jacobians anew.
    #[serde(default)]
    pub linearization: Linearization,
}

/// When a loop's plant steps re-linearise the skeleton (`sim::stepper`'s W-method).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Linearization {
    /// Every step: DAS3's Rosenbrock step.
    EveryStep,
    /// At each stimulation update, where the excitation jumps, and then for the update
    /// period's steps (11 at 3 ms and 30 Hz). Measured on the default arm: 6.5 against
    /// 11.2 µs per step (`fesarm bench step --h-s 0.003 --jacobian-reuse 11`), a
    /// session's whole update 97.8 against 148.2 µs (`fesarm bench control`).
    #[default]
    OncePerUpdate,
}

impl Default for LoopSettings {
    fn default() -> Self {
        LoopSettings {
            h_s: 0.003,
            update_hz: 30.0,
            aux_steps: 100,
            aux_kp_n_per_m: 2000.0,
            aux_ki_n_per_ms: 100.0,
            linearization: Linearization::default(),
        }
    }
}

impl LoopSettings {
    /// Steps one linearisation serves (validated settings: update_hz ≤ 1/h_s).
    pub fn jacobian_reuse_steps(&self) -> usize {
        match self.linearization {
            Linearization::EveryStep => 1,
            Linearization::OncePerUpdate => (1.0 / (self.update_hz * self.h_s)).ceil() as usize,
        }
    }

    pub fn validate(&self) -> Result<(), ControlError> {
        if !(self.h_s > 0.0 && self.h_s <= 0.01) {
            return Err(invalid(
                "h_s",
                format!("{}: must be in (0, 0.01] s", self.h_s),
            ));
        }
        if !(self.update_hz.is_finite() && self.update_hz > 0.0 && self.update_hz <= 1.0 / self.h_s)
        {
            return Err(invalid(
                "update_hz",
                format!("{}: must be in (0, 1/h_s]", self.update_hz),
            ));
        }
        for (field, v) in [
            ("aux_kp_n_per_m", self.aux_kp_n_per_m),
            ("aux_ki_n_per_ms", self.aux_ki_n_per_ms),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(invalid(field, "must be finite and ≥ 0"));
            }
        }
        Ok(())
    }
}
