//! Re-identification on a drifted virtual patient (issue 5): the reduced protocol with
//! the previous posterior as prior against a full re-identification and against keeping
//! the stale model, all scored on the same 27 held-out targets of the drifted arm.

use fesarm::ident::gp::FitOptions;
use fesarm::ident::identify::{self, IdentSettings, errors_on, mean_error};
use fesarm::ident::reident::{ProtocolRun, ReidentSettings, reidentify};
use fesarm::model::default_arm::default_model;
use fesarm::physio::{PatientProfile, VirtualPatient};

#[test]
fn reduced_reidentification_tracks_a_drifted_patient() {
    let model = default_model();
    let full = IdentSettings::default();
    let options = FitOptions::default();
    let arm_of = |profile: &PatientProfile| {
        VirtualPatient::new(&model, profile, full.protocol.h_s)
            .and_then(|p| p.arm(&model))
            .expect("valid profile")
    };
    // Session 0, and the same patient several sessions of recovery later.
    let session0 = PatientProfile::default();
    let mut later = session0.clone();
    later.drift.recovery_per_session = 0.25;
    for _ in 0..3 {
        later = later.advance();
    }
    let (arm0, arm3) = (arm_of(&session0), arm_of(&later));
    let groups = identify::stim_groups(&model, &[]).expect("the 9 channels");
    let identify_full = |arm| {
        identify::identify(arm, &full, &groups, &options, &|_, _| {}).expect("identification")
    };
    let previous = identify_full(&arm0);
    let fresh = identify_full(&arm3);
    let held = &fresh.data.held_out;
    let score = |id: &fesarm::ident::identify::Identified| {
        mean_error(errors_on(id, held).expect("models rebuild").into_values())
    };
    let re = reidentify(
        &model,
        &arm3,
        &previous,
        &ReidentSettings::default(),
        &options,
        &|_, _| {},
    )
    .expect("re-identification");
    let (e_full, e_reduced, e_stale) = (score(&fresh), score(&re.identified), score(&previous));
    println!(
        "held-out mean error: full {:.3}, {} {:.3} (check {:.3}; {}), stale {:.3}; \
         patient time {:.0} s vs full {:.0} s",
        e_full,
        re.protocol.as_str(),
        e_reduced,
        re.check_error,
        re.reason,
        e_stale,
        re.patient_time_s,
        re.full_patient_time_s
    );
    assert_eq!(re.protocol, ProtocolRun::Reduced, "{}", re.reason);
    assert!(re.patient_time_s < 0.3 * re.full_patient_time_s);
    assert!(
        e_reduced <= e_full + 0.05,
        "reduced {e_reduced:.3} vs full {e_full:.3}"
    );
    // Clearly below the stale model: at least 3 percentage points and a fifth lower.
    assert!(
        e_reduced < e_stale - 0.03 && e_reduced < 0.8 * e_stale,
        "reduced {e_reduced:.3} vs stale {e_stale:.3}"
    );
    // A check bar no reduced model meets sends the session to the full protocol.
    let strict = ReidentSettings {
        max_check_error: 0.01,
        ..ReidentSettings::default()
    };
    let full_run = reidentify(&model, &arm3, &previous, &strict, &options, &|_, _| {})
        .expect("re-identification");
    assert_eq!(full_run.protocol, ProtocolRun::Full);
    assert!(
        full_run.reason.contains("above 1.0 %"),
        "{}",
        full_run.reason
    );
    assert!(full_run.patient_time_s > full_run.full_patient_time_s);
    let e_full_run = score(&full_run.identified);
    assert!(
        e_full_run <= e_full + 0.05,
        "{e_full_run:.3} vs {e_full:.3}"
    );
}
