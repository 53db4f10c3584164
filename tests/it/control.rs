//! The static controller, the closed loop, the feasibility map and the follower on the
//! default arm, with an identification of it as the controller's knowledge.

use crate::common::identify_arm;
use fesarm::control::feasibility::{FeasibilitySettings, build_map, hold_error};
use fesarm::control::follower::{FollowerSettings, reach, summarise};
use fesarm::control::ik::{arm_dofs, wrist_ik};
use fesarm::control::statics::{LoopSettings, Pid, PidGains};
use fesarm::control::{ArmKnowledge, ControlError, ControllerSettings, StaticController};
use fesarm::control::{PatientSide, TreatmentLoop, TreatmentParts};
use fesarm::ident::identify::{self, IdentSettings, Identified};
use fesarm::model::default_arm::default_model;
use fesarm::sim::Plant;
use fesarm::sim::kinematics::distance_m;
use std::sync::OnceLock;

fn plant() -> Plant {
    Plant::new(default_model()).unwrap()
}

/// The full 64-target protocol with the 9 Schearer channels, once for all tests.
fn identified() -> &'static Identified {
    static ID: OnceLock<Identified> = OnceLock::new();
    ID.get_or_init(|| {
        let plant = plant();
        let groups = identify::stim_groups(plant.model(), &[]).unwrap();
        let settings = IdentSettings::default();
        identify_arm(&plant, &settings, &groups)
    })
}

/// Issue 3's held-out validation on the default arm (the identification the control
/// tests share).
#[test]
fn held_out_validation_on_the_default_arm() {
    crate::common::check_held_out_validation(identified(), crate::common::Bar::Asserted);
}

/// The default arm with its thoracohumeral joint split, DAS3-fashion, into one joint per
/// rotation over bodiless intermediate frames, and without the thorax–humerus landmark.
fn split_shoulder_plant() -> Plant {
    let mut m = default_model();
    m.landmarks.thorax_humerus_dofs = None;
    let k = m
        .joints
        .iter()
        .position(|j| j.child == m.landmarks.humerus_frame)
        .unwrap();
    let whole = m.joints.remove(k);
    let n = whole.rotations.len();
    for (i, axis) in whole.rotations.iter().enumerate() {
        let mut j = whole.clone();
        j.name = format!("{}_{i}", whole.name);
        j.parent = if i == 0 {
            whole.parent.clone()
        } else {
            format!("{}_frame{}", whole.name, i - 1)
        };
        j.child = if i + 1 == n {
            whole.child.clone()
        } else {
            format!("{}_frame{i}", whole.name)
        };
        if i > 0 {
            j.location_m = [0.0; 3];
        }
        j.rotations = vec![axis.clone()];
        j.translations.clear();
        if i + 1 < n {
            j.body = None;
        }
        m.joints.insert(k + i, j);
    }
    Plant::new(m).unwrap()
}

#[test]
fn wrist_ik_moves_every_rotation_of_a_split_shoulder() {
    let whole = plant();
    let split = split_shoulder_plant();
    let names = |p: &Plant| -> Vec<String> {
        arm_dofs(p)
            .iter()
            .map(|&d| p.model().dofs[d].name.clone())
            .collect()
    };
    assert_eq!(names(&whole), names(&split));
    assert_eq!(
        names(&split),
        ["elv_angle", "shoulder_elv", "shoulder_rot", "elbow_flexion"]
    );
    // The split is the same arm, and the inverse kinematics reaches the same targets.
    let id = identified();
    for s in id.data.training.iter().step_by(7) {
        assert!(
            distance_m(
                &whole.wrist_position(&s.q_rad),
                &split.wrist_position(&s.q_rad)
            ) < 1e-12
        );
        let target = [s.target_m[0] + 0.02, s.target_m[1] - 0.01, s.target_m[2]];
        if wrist_ik(&whole, target, &s.q_rad, 1e-4).is_ok() {
            let q = wrist_ik(&split, target, &s.q_rad, 1e-4)
                .unwrap_or_else(|e| panic!("split shoulder, from {:?}: {e}", s.target_m));
            assert!(distance_m(&split.wrist_position(&q), &target) <= 1e-4);
        }
    }
}

fn small_map_settings() -> FeasibilitySettings {
    let mut s = FeasibilitySettings::default();
    s.grid.counts = [6, 5, 4];
    s
}

#[test]
fn pid_integral_is_clamped_against_windup() {
    let gains = PidGains::default();
    let mut pid = Pid::default();
    for _ in 0..1000 {
        pid.force(&gains, [1.0, -1.0, 0.5], [0.0; 3], 0.033);
    }
    let fi = pid.integral_force_n(&gains);
    for v in fi {
        assert!(
            v.abs() <= gains.integral_limit_n + 1e-9,
            "integral force {v} N"
        );
    }
    assert!((fi[0] - gains.integral_limit_n).abs() < 1e-9, "{fi:?}");
    // Unwinds as soon as the error changes sign: no stored excess.
    let f = pid.force(&gains, [-0.01, 0.0, 0.0], [0.0; 3], 0.033);
    assert!(f[0] < gains.integral_limit_n);
}

#[test]
fn the_loop_keeps_the_update_rate() {
    let plant = plant();
    let id = identified();
    let k = ArmKnowledge::new(id, &plant).unwrap();
    let sample = id.data.training.iter().find(|s| s.flag.is_none()).unwrap();
    let goal = fesarm::control::statics::goal_at(&plant, &sample.q_rad);
    for hz in [13.3, 30.0, 50.0] {
        let settings = LoopSettings {
            update_hz: hz,
            ..LoopSettings::default()
        };
        let h = settings.h_s;
        let mut lp = TreatmentLoop::new(TreatmentParts {
            plant: &plant,
            knowledge: Some(&k),
            group_elements: k.group_elements.clone(),
            loop_settings: settings,
            controller: ControllerSettings::default(),
            side: PatientSide::paralysed(k.ngroups()),
            x0: plant.state_at(&sample.q_rad, true),
        })
        .unwrap();
        lp.place_at(&sample.q_rad).unwrap();
        lp.set_goal(goal.clone());
        let mut times = Vec::new();
        let mut commands = Vec::new();
        while lp.t_s() < 2.0 {
            let tick = lp.tick(None).unwrap();
            times.push(tick.t_s);
            commands.push(tick.commands);
        }
        // Each update governs one period, a whole number of plant steps give or take one.
        for w in times.windows(2) {
            let dt = w[1] - w[0];
            assert!((dt - 1.0 / hz).abs() <= h + 1e-9, "{hz} Hz: interval {dt}");
        }
        let expected = (lp.t_s() * hz).round() as usize;
        assert!(
            times.len().abs_diff(expected) <= 1,
            "{hz} Hz: {} updates in {} s",
            times.len(),
            lp.t_s()
        );
        assert!(
            commands.windows(2).any(|w| w[0] != w[1]),
            "{hz} Hz: the stimulation never changed"
        );
    }
}

#[test]
fn the_static_controller_holds_where_the_relaxed_arm_falls() {
    let plant = plant();
    let id = identified();
    let k = ArmKnowledge::new(id, &plant).unwrap();
    let settings = small_map_settings();
    let map = build_map(&plant, id, &k, &settings, &|_, _| {}).unwrap();
    let feasible: Vec<_> = map.feasible().collect();
    assert!(
        feasible.len() >= 5,
        "only {} of {} points feasible",
        feasible.len(),
        map.points.len()
    );
    for (_, p) in &feasible {
        assert!(p.hold_error_m.is_some_and(|e| e <= settings.tolerance_m));
    }
    // The same holds with stimulation off: the arm leaves the target.
    let (_, p) = feasible[0];
    let off = FeasibilitySettings {
        controller: ControllerSettings {
            u_max: vec![0.0; k.ngroups()],
            ..ControllerSettings::default()
        },
        ..settings.clone()
    };
    let relaxed = hold_error(&plant, &k, &p.q_rad, &p.goal(), &off).unwrap();
    let held = hold_error(&plant, &k, &p.q_rad, &p.goal(), &settings).unwrap();
    assert!(held <= 0.02, "held {held} m");
    assert!(
        relaxed > 2.0 * held && relaxed > 0.03,
        "relaxed {relaxed} m, held {held} m"
    );
    // JSON round trip.
    let back = fesarm::control::feasibility::FeasibilityMap::from_json(&map.to_json()).unwrap();
    assert_eq!(back, map);
}

/// The EMG-influenced layer (`StaticController::update_with_voluntary`): credited effort
/// replaces stimulation group by group, and only a group's effort beyond what the goal
/// needs from it is countered by more stimulation elsewhere.
#[test]
fn the_emg_layer_counters_only_voluntary_excess() {
    let plant = plant();
    let k = ArmKnowledge::new(identified(), &plant).unwrap();
    let eq = plant.passive_equilibrium(None).unwrap();
    let mut q = eq.x[..plant.ndof()].to_vec();
    q[plant.elbow_dof()] = 1.2; // flexed against gravity: the hold needs stimulation
    let q = q.as_slice();
    let goal = fesarm::control::statics::goal_at(&plant, q);
    let m = k.ngroups();
    let mut ctl = StaticController::new(&k, ControllerSettings::default()).unwrap();
    // No effort: the hold's own answer, unchanged.
    let (plain, u_fes) = ctl
        .update_with_voluntary(&plant, q, &goal, 0.0, &vec![0.0; m])
        .unwrap();
    assert_eq!(u_fes, plain.u);
    assert!(
        plain.u.iter().any(|&u| u > 0.01),
        "the hold stimulates: {:?}",
        plain.u
    );
    // Effort equal to what each group needs: no stimulation at all.
    let (plain, u_fes) = ctl
        .update_with_voluntary(&plant, q, &goal, 0.0, &plain.u)
        .unwrap();
    assert!(u_fes.iter().all(|&u| u.abs() < 1e-12), "{u_fes:?}");
    // Effort in a group the hold does not use: every other group keeps at least its own
    // answer, and some get more, to counter it.
    let idle = plain
        .u
        .iter()
        .position(|&u| u < 1e-9)
        .expect("the hold leaves a group idle");
    let mut effort = vec![0.0; m];
    effort[idle] = 0.2;
    let (plain, u_fes) = ctl
        .update_with_voluntary(&plant, q, &goal, 0.0, &effort)
        .unwrap();
    for g in 0..m {
        assert!(
            u_fes[g] >= plain.u[g] - 1e-12,
            "group {g}: {u_fes:?} vs {:?}",
            plain.u
        );
    }
    let added: f64 = (0..m).map(|g| u_fes[g] - plain.u[g]).sum();
    assert!(added > 0.01, "countered with {added}: {u_fes:?}");
}

#[test]
fn bad_control_inputs_are_errors() {
    let plant = plant();
    let id = identified();
    let k = ArmKnowledge::new(id, &plant).unwrap();
    // An identification of another model.
    let mut other = default_model();
    other.name.push_str("-other");
    let other = Plant::new(other).unwrap();
    assert!(matches!(
        ArmKnowledge::new(id, &other),
        Err(ControlError::Ident(identify::IdentError::WrongModel { .. }))
    ));
    let settings = small_map_settings();
    let map = build_map(&plant, id, &k, &settings, &|_, _| {}).unwrap();
    let follow = FollowerSettings::default();
    let (start, p) = map.feasible().next().unwrap();
    let target = p.wrist_m;
    // An unreachable target.
    assert!(matches!(
        reach(&plant, &k, &map, start, [1.0, 1.0, 1.0], &follow),
        Err(ControlError::Unreachable { .. })
    ));
    // An infeasible start, and one that does not exist.
    let infeasible = map.points.iter().position(|p| !p.feasible).unwrap();
    for s in [infeasible, map.points.len() + 3] {
        assert!(matches!(
            reach(&plant, &k, &map, s, target, &follow),
            Err(ControlError::InfeasibleStart { .. })
        ));
    }
    // A map built with another identification.
    let mut foreign = map.clone();
    foreign.ident_hash = "0000000000000000".into();
    assert!(matches!(
        reach(&plant, &k, &foreign, start, target, &follow),
        Err(ControlError::WrongFeasibilityMap { .. })
    ));
    // Bad settings name their field.
    let bad = ControllerSettings {
        lambda_nm2: f64::NAN,
        ..ControllerSettings::default()
    };
    let err = StaticController::new(&k, bad).unwrap_err().to_string();
    assert!(err.contains("lambda_nm2"), "{err}");
    let bad = ControllerSettings {
        u_max: vec![1.0; 3],
        ..ControllerSettings::default()
    };
    assert!(StaticController::new(&k, bad).is_err());
    assert!(fesarm::control::feasibility::FeasibilityMap::from_json("{\"schema\": 1}").is_err());
}

/// The reaching target on the default arm: the 960-point map's grid point (x, y, z index
/// 8, 8, 1 of 12 × 10 × 8), [0.0335, −0.2648, −0.1556] m in the thorax frame, the hand
/// 21 cm in front of the shoulder, 24 cm below it and 15 cm medial, the upper arm hanging
/// with the elbow flexed. `README.md` (Control) says why not the map's corner
/// [−0.001, −0.298, −0.120] m.
const REACH_TARGET_GRID: [usize; 3] = [8, 8, 1];

/// Issue 4's acceptance: 20 quasi-static reaches from random feasible starts at least
/// 25 cm from one fixed target, with the controller on the identified models and the
/// default arm as the plant, end with a median wrist error of at most 2 cm and at least
/// 90 % of them within the 2 cm tolerance.
#[test]
fn quasi_static_reaches_meet_the_acceptance() {
    let plant = plant();
    let id = identified();
    let k = ArmKnowledge::new(id, &plant).unwrap();
    let (map, results) = crate::common::reaches_to_grid_target(&plant, id, &k, REACH_TARGET_GRID);
    let [cx, cy, _] = FeasibilitySettings::default().grid.counts;
    let [i, j, l] = REACH_TARGET_GRID;
    eprintln!(
        "map: {} of {} points feasible; the target held to {:.1} mm",
        map.feasible().count(),
        map.points.len(),
        map.points[(l * cy + j) * cx + i]
            .hold_error_m
            .unwrap_or(f64::NAN)
            * 1e3
    );
    for r in &results {
        eprintln!(
            "start [{:+.3}, {:+.3}, {:+.3}]: final {:5.1} mm, path RMS {:5.1} mm, {}",
            r.start_m[0],
            r.start_m[1],
            r.start_m[2],
            r.final_error_m * 1e3,
            r.path_rms_error_m * 1e3,
            if r.success { "success" } else { "miss" }
        );
    }
    let summary = summarise(&results, &k.group_names);
    eprintln!(
        "median final error {:.1} mm, success {:.0} %",
        summary.median_final_error_m * 1e3,
        summary.success_rate * 100.0
    );
    assert!(
        summary.median_final_error_m <= 0.02,
        "median final error {:.1} mm",
        summary.median_final_error_m * 1e3
    );
    assert!(
        summary.success_rate >= 0.9,
        "success rate {:.0} %",
        summary.success_rate * 100.0
    );
}
