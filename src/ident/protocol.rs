//! The PI wrist-force identification protocol (thesis §5.2, eq. 5.1, Table 5.2).
//!
//! A virtual robot holds the hand at each target with a PI force on handF:
//! e = goal − wrist, ∫e += e·h, handF = Kp·e + Ki·∫e. Phase 1 holds the relaxed arm for
//! 3 s from the passive equilibrium; phase 2 starts from phase 1's final state and holds
//! it for 0.5 s with one stimulated group at full excitation, once per group. The force
//! and the configuration of each phase are the means over its last 10 %.
//!
//! Phase 1 moves the goal from the relaxed wrist to the target over `approach_s` (a
//! smoothstep) before holding it: a PI step of Kp·30 cm = 600 N at t = 0 is an impulse
//! the first-order stepper does not survive on every target, and a robot moves the hand
//! there rather than yanking it. Phase 2 carries phase 1's PI integrator (the robot keeps its grip), so the hold does
//! not restart from a zero integral; the thesis does not say either way. Its excitation
//! rises to 1 at `max_du_per_step` per step: the first-order Rosenbrock step is stable
//! only for bounded changes of u per step (DAS3 README: about 0.5 at 3 ms), and a 0 → 1
//! jump on the clavicular deltoid at h = 1 ms throws the DAS3 arm off the target.

use super::config::{ConfigAngles, config_angles};
use crate::sim::kinematics::distance_m;
use crate::sim::{JointSpring, Loads, Plant, SimError, Stepper};
use nalgebra::{DMatrix, DVector};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::f64::consts::{PI, TAU};
use std::sync::atomic::{AtomicBool, Ordering};

/// Settings of Table 5.2, plus the checks that flag a failed hold.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ProtocolSettings {
    pub kp_n_per_m: f64,
    pub ki_n_per_ms: f64,
    pub h_s: f64,
    pub passive_s: f64,
    pub active_s: f64,
    /// Fraction of each phase averaged for the force and configuration.
    pub average_fraction: f64,
    /// A passive hold whose mean wrist error over the averaging window exceeds this is
    /// flagged: the target was not reached. A stimulated hold is not held to it, since
    /// its torque is taken at the configuration actually held
    /// ([`crate::ident::identify::group_pairs`]); it only has to settle.
    pub settle_tolerance_m: f64,
    /// A hold whose wrist still moves faster than this over the window is flagged.
    pub settle_speed_mps: f64,
    /// A hold that takes any DoF further than this outside its range is flagged.
    pub range_margin_rad: f64,
    /// Largest rise of the stimulated excitation per step.
    pub max_du_per_step: f64,
    /// Time over which phase 1 moves the goal from the relaxed wrist to the target.
    pub approach_s: f64,
    /// Hold the posture, not only the wrist, in phase 2 ([`PostureHold`]). Off in
    /// Table 5.2, and in files written before it existed.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub posture_hold: Option<PostureHold>,
}

/// A joint-space spring–damper that holds the plane of elevation, elevation, axial
/// rotation and elbow flexion at phase 1's final values during phase 2, with the
/// thesis's wrist PI still on. Its moments M are conjugate to those angles, so
/// τ_j = Jᵀ F_j + M.
///
/// Not in the thesis. The wrist force fixes three of the four angles that move the
/// wrist; the swivel of the elbow about the shoulder–wrist axis is free, and at
/// Kp = 2000 N/m a fully stimulated group moves the wrist 4–16 cm, so τ_j of Table 5.2
/// is measured up to 60–90° away from q₀ and R_j = τ₀ − τ_j mixes two postures. Held
/// like this (a robot or exoskeleton that holds the arm's posture), τ_j is measured at
/// q₀. The spring enters the step's linearisation ([`Stepper::step_with_spring`]), so
/// its gains are not bounded by an explicit step's limits (held over the step, the
/// damping alone is unstable once Kd·h exceeds twice the held inertia).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PostureHold {
    pub kp_nm_per_rad: f64,
    pub kd_nm_s_per_rad: f64,
    /// A held hold in which any DoF but pronation (which the hold leaves free) moves
    /// faster than this over the window is flagged: a static τ_j needs a still arm. On
    /// DAS3, with the humerus held, the stimulated deltoids can turn the shoulder girdle
    /// instead, and some of those holds run away.
    pub settle_joint_speed_rad_s: f64,
}

impl Default for PostureHold {
    fn default() -> Self {
        PostureHold {
            kp_nm_per_rad: 2000.0,
            kd_nm_s_per_rad: 40.0,
            settle_joint_speed_rad_s: 2.0,
        }
    }
}

/// Smallest elevation at which a posture hold is defined: the plane of elevation and
/// the axial rotation turn about the same axis at 0°.
const POSTURE_HOLD_MIN_ELEVATION_RAD: f64 = 0.1745;

impl Default for ProtocolSettings {
    fn default() -> Self {
        ProtocolSettings {
            kp_n_per_m: 2000.0,
            ki_n_per_ms: 100.0,
            h_s: 0.001,
            passive_s: 3.0,
            active_s: 0.5,
            average_fraction: 0.1,
            settle_tolerance_m: 0.10,
            settle_speed_mps: 0.2,
            range_margin_rad: 10f64.to_radians(),
            max_du_per_step: 0.1,
            approach_s: 1.0,
            posture_hold: None,
        }
    }
}

impl ProtocolSettings {
    pub fn validate(&self) -> Result<(), SimError> {
        let pos = |name: &str, v: f64| {
            if v.is_finite() && v > 0.0 {
                Ok(())
            } else {
                Err(crate::sim::input_error(
                    format!("protocol.{name}"),
                    format!("must be finite and > 0, got {v}"),
                ))
            }
        };
        pos("kp_n_per_m", self.kp_n_per_m)?;
        pos("h_s", self.h_s)?;
        pos("passive_s", self.passive_s)?;
        pos("active_s", self.active_s)?;
        pos("settle_tolerance_m", self.settle_tolerance_m)?;
        pos("settle_speed_mps", self.settle_speed_mps)?;
        pos("max_du_per_step", self.max_du_per_step)?;
        if !(self.range_margin_rad.is_finite() && self.range_margin_rad >= 0.0) {
            return Err(crate::sim::input_error(
                "protocol.range_margin_rad",
                "must be finite and ≥ 0",
            ));
        }
        if !(self.ki_n_per_ms.is_finite() && self.ki_n_per_ms >= 0.0) {
            return Err(crate::sim::input_error(
                "protocol.ki_n_per_ms",
                "must be finite and ≥ 0",
            ));
        }
        if !(self.approach_s.is_finite()
            && self.approach_s >= 0.0
            && self.approach_s < self.passive_s)
        {
            return Err(crate::sim::input_error(
                "protocol.approach_s",
                "must be in [0, passive_s)",
            ));
        }
        if let Some(p) = &self.posture_hold {
            for (name, v) in [
                ("kp_nm_per_rad", p.kp_nm_per_rad),
                ("kd_nm_s_per_rad", p.kd_nm_s_per_rad),
                ("settle_joint_speed_rad_s", p.settle_joint_speed_rad_s),
            ] {
                if !(v.is_finite() && (0.0..=1e6).contains(&v)) {
                    return Err(crate::sim::input_error(
                        format!("protocol.posture_hold.{name}"),
                        format!("must be in [0, 1e6], got {v}"),
                    ));
                }
            }
            if p.settle_joint_speed_rad_s <= 0.0 {
                return Err(crate::sim::input_error(
                    "protocol.posture_hold.settle_joint_speed_rad_s",
                    "must be > 0",
                ));
            }
        }
        if !(self.average_fraction > 0.0 && self.average_fraction <= 1.0) {
            return Err(crate::sim::input_error(
                "protocol.average_fraction",
                "must be in (0, 1]",
            ));
        }
        Ok(())
    }
}

/// One held phase: mean force and configuration over the averaging window.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Hold {
    pub force_n: [f64; 3],
    pub config_rad: ConfigAngles,
    /// Full joint angles at the end of the phase.
    pub q_rad: Vec<f64>,
    pub wrist_error_m: f64,
    pub wrist_speed_mps: f64,
    /// Mean moments of the [`PostureHold`] over the window, conjugate to the first four
    /// configuration angles (N·m); zero without one.
    #[serde(default)]
    pub posture_moments_nm: [f64; 4],
    /// Why the hold cannot be used, if it cannot.
    pub flag: Option<String>,
}

/// Everything measured at one target.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TargetRecord {
    pub target_m: [f64; 3],
    pub passive: Hold,
    /// One hold per stimulated group, in the order given.
    pub active: Vec<Hold>,
}

impl TargetRecord {
    /// Why this target's passive hold (and so the whole target) cannot be used, if so.
    pub fn flag(&self) -> Option<&str> {
        self.passive.flag.as_deref()
    }

    /// Whether group g's hold at this target is usable for R_g.
    pub fn usable_for(&self, g: usize) -> bool {
        self.passive.flag.is_none() && self.active.get(g).is_some_and(|h| h.flag.is_none())
    }
}

/// The wrist PI force of Table 5.2, F = Kp·e + Ki·∫e dt with e = goal − wrist: the
/// identification's robot, and the loop's stabilising hand force during the first steps
/// after the arm is placed (§6.1), which uses the same law and gains.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WristPi {
    pub kp_n_per_m: f64,
    pub ki_n_per_ms: f64,
    /// ∫e dt (m·s).
    pub integral_m_s: [f64; 3],
}

impl WristPi {
    pub fn new(kp_n_per_m: f64, ki_n_per_ms: f64) -> WristPi {
        WristPi {
            kp_n_per_m,
            ki_n_per_ms,
            integral_m_s: [0.0; 3],
        }
    }

    /// The hand force for one step of `h_s` (N).
    pub fn force(&mut self, goal_m: &[f64; 3], wrist_m: &[f64; 3], h_s: f64) -> [f64; 3] {
        std::array::from_fn(|i| {
            let e = goal_m[i] - wrist_m[i];
            self.integral_m_s[i] += e * h_s;
            self.kp_n_per_m * e + self.ki_n_per_ms * self.integral_m_s[i]
        })
    }
}

#[allow(clippy::too_many_arguments)]
fn hold_phase(
    plant: &Plant,
    stepper: &mut Stepper,
    pi: &mut WristPi,
    s: &ProtocolSettings,
    goal: &[f64; 3],
    u: &[f64],
    duration_s: f64,
    approach_s: f64,
    check_error: bool,
    posture: Option<&PostureHold>,
) -> Result<Hold, SimError> {
    let n = plant.ndof();
    let c0 = config_angles(plant, &stepper.x[..n]);
    if posture.is_some() && c0[1] < POSTURE_HOLD_MIN_ELEVATION_RAD {
        return Ok(failed_hold(
            plant,
            format!(
                "the posture hold needs an elevation of at least {:.0}°, the relaxed hold has {:.1}°",
                POSTURE_HOLD_MIN_ELEVATION_RAD.to_degrees(),
                c0[1].to_degrees()
            ),
        ));
    }
    let mut moment_sum = [0.0; 4];
    let mut joint_speed_rad_s = 0.0f64;
    let start = plant.wrist_position(&stepper.x[..n]);
    let steps = (duration_s / s.h_s).round().max(1.0) as usize;
    let window = ((steps as f64 * s.average_fraction).round() as usize).clamp(1, steps);
    let mut force_sum = [0.0; 3];
    let mut config_sum = [0.0; 5];
    let mut err_sum = 0.0;
    let mut wrist_start = [0.0; 3];
    let mut loads = Loads::default();
    let mut u_now = stepper.u_prev.clone();
    for k in 0..steps {
        let wrist = plant.wrist_position(&stepper.x[..n]);
        let t = k as f64 * s.h_s;
        let aim = if t < approach_s {
            let r = t / approach_s;
            let w = r * r * (3.0 - 2.0 * r);
            [0, 1, 2].map(|i| start[i] + w * (goal[i] - start[i]))
        } else {
            *goal
        };
        let f = pi.force(&aim, &wrist, s.h_s);
        loads.hand_force_n = f;
        for (now, target) in u_now.iter_mut().zip(u) {
            // Rises are rate-limited, falls immediate.
            *now = if *target > *now {
                (*now + s.max_du_per_step).min(*target)
            } else {
                *target
            };
        }
        let held = posture.map(|p| posture_spring(plant, p, &c0, &stepper.x[..2 * n]));
        match &held {
            Some((spring, _)) => stepper.step_with_spring(plant, &u_now, &loads, spring)?,
            None => stepper.step(plant, &u_now, &loads)?,
        }
        if k == steps - window {
            wrist_start = wrist;
        }
        if k >= steps - window {
            let c = config_angles(plant, &stepper.x[..n]);
            for i in 0..3 {
                force_sum[i] += f[i];
            }
            if let Some((_, m)) = &held {
                for i in 0..4 {
                    moment_sum[i] += m[i];
                }
                let qd = &stepper.x[n..2 * n];
                let pronation = plant.pronation_dof();
                joint_speed_rad_s = (0..n)
                    .filter(|d| *d != pronation)
                    .fold(joint_speed_rad_s, |m, d| m.max(qd[d].abs()));
            }
            for i in 0..5 {
                config_sum[i] += c[i];
            }
            err_sum += distance_m(goal, &wrist);
        }
    }
    let w = window as f64;
    let q = stepper.x[..n].to_vec();
    let wrist_end = plant.wrist_position(&q);
    let speed = distance_m(&wrist_end, &wrist_start) / (w * s.h_s);
    let config = config_sum.map(|c| c / w);
    let err = err_sum / w;
    let mut flag = None;
    if (check_error && err > s.settle_tolerance_m) || speed > s.settle_speed_mps {
        flag = Some(format!(
            "the PI hold did not settle (mean wrist error {:.1} mm, speed {:.1} mm/s)",
            err * 1e3,
            speed * 1e3
        ));
    } else if let Some(why) = plant.dof_outside_range(&q, s.range_margin_rad) {
        flag = Some(why);
    } else if let Some(p) = posture.filter(|p| joint_speed_rad_s > p.settle_joint_speed_rad_s) {
        flag = Some(format!(
            "the posture hold did not settle (a DoF moves at {:.1}°/s, above {:.1}°/s)",
            joint_speed_rad_s.to_degrees(),
            p.settle_joint_speed_rad_s.to_degrees()
        ));
    }
    Ok(Hold {
        force_n: force_sum.map(|v| v / w),
        config_rad: config,
        q_rad: q,
        wrist_error_m: err,
        wrist_speed_mps: speed,
        posture_moments_nm: moment_sum.map(|v| v / w),
        flag,
    })
}

/// The [`PostureHold`] at state x = (q, q̇): M = Kp·(c₀ − c) − Kd·ċ over the first four
/// configuration angles c(q), and its generalised force Q = J_cᵀ M with ∂Q/∂q ≈ −Kp J_cᵀJ_c
/// and ∂Q/∂q̇ = −Kd J_cᵀJ_c (J_c = ∂c/∂q by forward differences; the angles are not the
/// DoFs of DAS3). Returns the spring and M.
fn posture_spring(
    plant: &Plant,
    hold: &PostureHold,
    c0: &ConfigAngles,
    x: &[f64],
) -> (JointSpring, [f64; 4]) {
    const EPS_RAD: f64 = 1e-7;
    let n = plant.ndof();
    let (q, qd) = x.split_at(n);
    let wrap = |a: f64| (a + PI).rem_euclid(TAU) - PI;
    let c = config_angles(plant, q);
    let mut jc = DMatrix::zeros(4, n);
    let mut qe = q.to_vec();
    for d in 0..n {
        qe[d] += EPS_RAD;
        let ce = config_angles(plant, &qe);
        qe[d] = q[d];
        for k in 0..4 {
            jc[(k, d)] = wrap(ce[k] - c[k]) / EPS_RAD;
        }
    }
    let cdot = &jc * DVector::from_column_slice(qd);
    let m: [f64; 4] = std::array::from_fn(|k| {
        hold.kp_nm_per_rad * wrap(c0[k] - c[k]) - hold.kd_nm_s_per_rad * cdot[k]
    });
    let force = jc.transpose() * DVector::from_column_slice(&m);
    let jtj = jc.transpose() * &jc;
    let spring = JointSpring {
        force_nm: force.as_slice().to_vec(),
        stiffness: &jtj * hold.kp_nm_per_rad,
        damping: jtj * hold.kd_nm_s_per_rad,
    };
    (spring, m)
}

fn failed_hold(plant: &Plant, why: String) -> Hold {
    Hold {
        force_n: [0.0; 3],
        config_rad: [0.0; 5],
        q_rad: vec![0.0; plant.ndof()],
        wrist_error_m: f64::INFINITY,
        wrist_speed_mps: f64::INFINITY,
        posture_moments_nm: [0.0; 4],
        flag: Some(why),
    }
}

/// Run both phases at one target from the passive equilibrium `x_eq`. `groups` lists the
/// element indices of each stimulated group. A diverging hold is recorded as flagged.
pub fn run_target(
    plant: &Plant,
    x_eq: &[f64],
    groups: &[Vec<usize>],
    target_m: [f64; 3],
    s: &ProtocolSettings,
) -> TargetRecord {
    let m = plant.nmus();
    let mut pi = WristPi::new(s.kp_n_per_m, s.ki_n_per_ms);
    let passive = Stepper::new(plant, x_eq.to_vec(), s.h_s).and_then(|mut stepper| {
        let zeros = vec![0.0; m];
        let hold = hold_phase(
            plant,
            &mut stepper,
            &mut pi,
            s,
            &target_m,
            &zeros,
            s.passive_s,
            s.approach_s,
            true,
            None,
        )?;
        Ok((hold, stepper))
    });
    let (passive, base) = match passive {
        Ok(v) => v,
        Err(e) => {
            let hold = failed_hold(plant, format!("the passive hold failed: {e}"));
            let active = groups
                .iter()
                .map(|_| failed_hold(plant, "no passive hold".into()))
                .collect();
            return TargetRecord {
                target_m,
                passive: hold,
                active,
            };
        }
    };
    let integral = pi.integral_m_s;
    let active = groups
        .iter()
        .map(|g| {
            let mut stepper = base.clone();
            let mut pi = WristPi {
                integral_m_s: integral,
                ..WristPi::new(s.kp_n_per_m, s.ki_n_per_ms)
            };
            let mut u = vec![0.0; m];
            for &e in g {
                u[e] = 1.0;
            }
            hold_phase(
                plant,
                &mut stepper,
                &mut pi,
                s,
                &target_m,
                &u,
                s.active_s,
                0.0,
                false,
                s.posture_hold.as_ref(),
            )
            .unwrap_or_else(|e| failed_hold(plant, format!("the stimulated hold failed: {e}")))
        })
        .collect();
    TargetRecord {
        target_m,
        passive,
        active,
    }
}

/// Run the protocol at every target, in parallel over the available cores. The result
/// order is the target order whatever the thread count; `progress` is called once per
/// finished target (from worker threads).
pub fn run_protocol(
    plant: &Plant,
    x_eq: &[f64],
    groups: &[Vec<usize>],
    targets: &[[f64; 3]],
    s: &ProtocolSettings,
    progress: &(dyn Fn() + Sync),
) -> Result<Vec<TargetRecord>, SimError> {
    let never = AtomicBool::new(false);
    Ok(
        run_protocol_cancellable(plant, x_eq, groups, targets, s, progress, &never)?
            .unwrap_or_default(),
    )
}

/// [`run_protocol`], checking `cancel` before each target: once it is set, no further
/// target starts and the result is `None` (the targets already running finish first, so
/// the work stops within about one target's simulation).
pub fn run_protocol_cancellable(
    plant: &Plant,
    x_eq: &[f64],
    groups: &[Vec<usize>],
    targets: &[[f64; 3]],
    s: &ProtocolSettings,
    progress: &(dyn Fn() + Sync),
    cancel: &AtomicBool,
) -> Result<Option<Vec<TargetRecord>>, SimError> {
    s.validate()?;
    plant.check_state(x_eq, "equilibrium")?;
    for (i, g) in groups.iter().enumerate() {
        if g.is_empty() || g.iter().any(|&e| e >= plant.nmus()) {
            return Err(crate::sim::input_error(
                format!("groups[{i}]"),
                "needs valid element indices",
            ));
        }
    }
    for (i, t) in targets.iter().enumerate() {
        if t.iter().any(|v| !v.is_finite()) {
            return Err(crate::sim::input_error(
                format!("targets[{i}]"),
                "not finite",
            ));
        }
    }
    Ok(targets
        .par_iter()
        .map(|&t| {
            if cancel.load(Ordering::Relaxed) {
                return None;
            }
            let r = run_target(plant, x_eq, groups, t, s);
            progress();
            Some(r)
        })
        .collect())
}
