//! The EMG-influenced controller with a virtual stroke patient in the loop (issue 5): as
//! the patient's voluntary capacity rises, the stimulation falls, while the hold stays
//! near its goal.

use crate::common::identify_arm;
use fesarm::control::assist::AssistSettings;
use fesarm::control::statics::{LoopSettings, goal_at};
use fesarm::control::therapy::{EmgSettings, HealthyIntent, VirtualEmg};
use fesarm::control::{
    ArmKnowledge, ControllerSettings, PatientSide, Stimulation, TreatmentLoop, TreatmentParts,
};
use fesarm::ident::identify::{self, IdentSettings, Identified};
use fesarm::model::default_arm::default_model;
use fesarm::physio::{PatientProfile, VirtualPatient};
use fesarm::sim::Plant;
use fesarm::sim::kinematics::distance_m;
use fesarm::stim::{Recruitment, SafetyLimits};

fn identify(plant: &Plant) -> Identified {
    let settings = IdentSettings::default();
    let groups = identify::stim_groups(plant.model(), &[]).expect("the 9 channels");
    identify_arm(plant, &settings, &groups)
}

#[test]
fn stimulation_falls_as_voluntary_capacity_rises() {
    let model = default_model();
    let healthy_arm = Plant::new(model.clone()).expect("default arm");
    let healthy_id = identify(&healthy_arm);
    let healthy = ArmKnowledge::new(&healthy_id, &healthy_arm).expect("same model");
    let mut profile = PatientProfile::default();
    profile.drive.noise_sd = 0.0;
    let arm = VirtualPatient::new(&model, &profile, 0.003)
        .and_then(|p| p.arm(&model))
        .expect("valid profile");
    let patient_id = identify(&arm);
    let knowledge = ArmKnowledge::new(&patient_id, &arm).expect("same model");
    // A posture the patient's identification held: the middle training target.
    let sample = patient_id
        .data
        .training
        .iter()
        .filter(|s| s.flag.is_none())
        .nth(patient_id.targets_used / 2)
        .expect("usable targets");
    let goal = goal_at(&arm, &sample.q_rad);
    let mut results = Vec::new();
    for capacity in [0.1, 0.4, 0.8] {
        let mut p = profile.clone();
        p.default_group.capacity = capacity;
        for g in p.groups.values_mut() {
            g.capacity = capacity;
        }
        let patient = VirtualPatient::new(&model, &p, 0.003).expect("valid");
        let m = knowledge.ngroups();
        let (sensor, front) = VirtualEmg::new(&EmgSettings::default(), m).expect("electrodes");
        let side = PatientSide {
            assist: AssistSettings::default(),
            policy: Stimulation::EmgInfluenced,
            emg: Some(front),
            recruitment: Recruitment::default_channels(m),
            limits: SafetyLimits {
                channels: m,
                ..SafetyLimits::default()
            },
            patient: Some(patient),
            intent: Box::new(HealthyIntent::new(&healthy).expect("a healthy intent")),
            sensor: Some(Box::new(sensor)),
        };
        let mut lp = TreatmentLoop::new(TreatmentParts {
            plant: &arm,
            knowledge: Some(&knowledge),
            group_elements: knowledge.group_elements.clone(),
            loop_settings: LoopSettings::default(),
            controller: ControllerSettings::default(),
            side,
            x0: arm.state_at(&sample.q_rad, true),
        })
        .expect("loop");
        lp.place_at(&sample.q_rad).expect("posture");
        lp.set_goal(goal.clone());
        let updates = 120; // 4 s at 30 Hz
        let mut stim_late = 0.0;
        for k in 0..updates {
            let tick = lp.tick(None).expect("finite");
            if k >= updates / 2 {
                stim_late += tick.u_applied.iter().sum::<f64>();
            }
        }
        let steps = updates;
        let error_m = distance_m(&lp.wrist_m(), &goal.wrist_m);
        results.push((capacity, stim_late / (steps - steps / 2) as f64, error_m));
    }
    for (c, s, e) in &results {
        println!(
            "capacity {c}: mean Σu_fes {s:.3}, wrist error {:.1} mm",
            e * 1e3
        );
    }
    for w in results.windows(2) {
        assert!(
            w[1].1 < w[0].1,
            "stimulation did not fall from capacity {} to {}: {results:?}",
            w[0].0,
            w[1].0
        );
    }
    // The hold stays near the goal at every level (measured: 19, 57 and 18 mm; the
    // middle level's hold is the worst: the EMG envelope lags the drive it credits).
    assert!(results.iter().all(|r| r.2 < 0.1), "{results:?}");
}
