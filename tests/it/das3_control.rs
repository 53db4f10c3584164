//! Issue 4's DAS3 acceptance: quasi-static reaching on DAS3 (`../shared`) with the 9
//! Schearer channels, the controller on an identification of DAS3, whose held-out
//! validation (issue 3) is checked on the way. Skips when the DAS3 files are absent.

use crate::common::*;
use fesarm::control::ArmKnowledge;
use fesarm::control::follower::summarise;
use fesarm::control::ik::{arm_dofs, wrist_ik};
use fesarm::ident::identify::{self, IdentSettings};
use fesarm::sim::kinematics::distance_m;

/// The DAS3 target: the map's grid point (x, y, z index 11, 2, 4 of 12 × 10 × 8),
/// [−0.0811, −0.0622, −0.2448] m, a forward reach to the midline: the hand 31 cm in front
/// of the shoulder, 4 cm below it and 25 cm medial.
const REACH_TARGET_GRID: [usize; 3] = [11, 2, 4];

/// DAS3 as `fesarm identify --model …/model_struct.mat` loads it: with the q of the
/// `equilibrium.mat` beside it as the neutral guess.
fn load_das3(dir: &std::path::Path) -> fesarm::sim::Plant {
    fesarm::cli::load_plant(&dir.join("data/model_struct.mat").to_string_lossy()).unwrap()
}

/// DAS3's glenohumeral joint is three joints (GH_y, GH_z, GH_yy over the bodiless frames
/// humerus1 and humerus2); the inverse kinematics moves all three and the elbow.
#[test]
fn das3_wrist_ik_moves_the_whole_glenohumeral_joint() {
    let Some(dir) = das3_dir() else { return };
    let plant = load_das3(&dir);
    let names: Vec<&str> = arm_dofs(&plant)
        .iter()
        .map(|&d| plant.model().dofs[d].name.as_str())
        .collect();
    assert_eq!(names, ["GH_y", "GH_z", "GH_yy", "EL_x"]);
    let eq = plant.passive_equilibrium(None).unwrap();
    let q0 = &eq.x[..plant.ndof()];
    let w = plant.wrist_position(q0);
    let target = [w[0] + 0.05, w[1] + 0.1, w[2] - 0.1];
    let q = wrist_ik(&plant, target, q0, 1e-4).unwrap();
    assert!(distance_m(&plant.wrist_position(&q), &target) <= 1e-4);
}

#[test]
fn das3_quasi_static_reaches_end_within_three_centimetres() {
    let Some(dir) = das3_dir() else { return };
    let plant = load_das3(&dir);
    let groups = identify::stim_groups(plant.model(), &[]).unwrap();
    assert_eq!(groups.len(), 9);
    let settings = IdentSettings::default();
    let id = identify_arm(&plant, &settings, &groups);
    check_held_out_validation(&id, Bar::Reported);
    let k = ArmKnowledge::new(&id, &plant).unwrap();
    let (map, results) = reaches_to_grid_target(&plant, &id, &k, REACH_TARGET_GRID);
    let summary = summarise(&results, &k.group_names);
    eprintln!(
        "DAS3: {} of {} points feasible; final errors (mm) {:?}; median {:.1} mm, success {:.0} %",
        map.feasible().count(),
        map.points.len(),
        summary
            .final_error_m
            .iter()
            .map(|e| (e * 1e4).round() / 10.0)
            .collect::<Vec<_>>(),
        summary.median_final_error_m * 1e3,
        summary.success_rate * 100.0
    );
    assert!(
        summary.median_final_error_m <= 0.03,
        "median final error {:.1} mm",
        summary.median_final_error_m * 1e3
    );
}
