//! Identification end to end on the default arm (a reduced protocol, so the test is
//! quick): stimulation groups, determinism across thread counts, the JSON round trip and
//! the errors for bad input.

use fesarm::ident::gp::FitOptions;
use fesarm::ident::identify::{self, IdentError, IdentSettings, Identified};
use fesarm::ident::targets::GridSpec;
use fesarm::model::default_arm::default_model;
use fesarm::sim::Plant;

fn small_settings() -> IdentSettings {
    IdentSettings {
        grid: GridSpec {
            counts: [3, 3, 2],
            ..GridSpec::default()
        },
        held_out_per_axis: 2,
        ..IdentSettings::default()
    }
}

fn identify_with_threads(threads: usize) -> Identified {
    let plant = Plant::new(default_model()).unwrap();
    let groups = identify::stim_groups(
        plant.model(),
        &["upper_pectoralis".into(), "rhomboids".into()],
    )
    .unwrap();
    let settings = small_settings();
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .unwrap();
    pool.install(|| {
        let data = identify::collect(&plant, &settings, &groups, &|_, _| {}).unwrap();
        identify::fit(
            plant.model(),
            &settings,
            &groups,
            data,
            &FitOptions::default(),
            None,
        )
        .unwrap()
    })
}

#[test]
fn schearer_channels_map_onto_the_default_arm() {
    let model = default_model();
    let groups = identify::stim_groups(&model, &[]).unwrap();
    let names: Vec<&str> = groups.iter().map(|g| g.name.as_str()).collect();
    assert_eq!(
        names,
        [
            "triceps",
            "deltoids",
            "latissimus_dorsi",
            "serratus_anterior",
            "biceps_brachialis",
            "supra_infraspinatus",
            "rhomboids",
            "lower_pectoralis",
            "upper_pectoralis"
        ]
    );
    let deltoids = &groups[1].elements;
    assert!(
        deltoids.iter().any(|e| e.contains("delt_ant"))
            && deltoids.iter().any(|e| e.contains("delt_post"))
    );
    // The thesis's stroke case: anterior deltoid and triceps only.
    let stroke = identify::stim_groups(&model, &["delt_ant".into(), "triceps".into()]).unwrap();
    assert_eq!(stroke.len(), 2);
    match identify::stim_groups(&model, &["quadriceps".into()]) {
        Err(IdentError::UnknownGroup(g, _)) => assert_eq!(g, "quadriceps"),
        other => panic!("expected an unknown-group error, got {other:?}"),
    }
}

#[test]
fn identification_is_identical_across_thread_counts_and_round_trips() {
    let one = identify_with_threads(1);
    let two = identify_with_threads(2);
    assert_eq!(
        one.to_json(),
        two.to_json(),
        "results depend on the thread count"
    );
    assert_eq!(one.data.training.len(), 18);
    assert_eq!(one.data.held_out.len(), 8);
    let back = Identified::from_json(&one.to_json()).unwrap();
    let (p0, m0) = one.torque_models().unwrap();
    let (p1, m1) = back.torque_models().unwrap();
    for s in &one.data.held_out {
        assert_eq!(
            p0.predict_mean(&s.config_rad),
            p1.predict_mean(&s.config_rad)
        );
        for (a, b) in m0.iter().zip(&m1) {
            assert_eq!(a.predict_mean(&s.config_rad), b.predict_mean(&s.config_rad));
        }
    }
    // Torques are finite and the passive torques resist gravity: holding the arm forward
    // needs a positive elevation torque.
    assert!(
        one.data
            .training
            .iter()
            .all(|s| s.passive_nm.iter().all(|v| v.is_finite()))
    );
    let mean_elev: f64 = one
        .data
        .training
        .iter()
        .map(|s| s.passive_nm[1])
        .sum::<f64>()
        / 18.0;
    assert!(mean_elev > 1.0, "mean elevation torque {mean_elev} N·m");
    assert!(one.check_model(&default_model()).is_ok());
}

#[test]
fn corrupt_and_foreign_ident_files_are_rejected() {
    let id = identify_with_threads(2);
    let text = id.to_json();
    assert!(matches!(
        Identified::from_json(&text[..text.len() / 2]),
        Err(IdentError::Corrupt(_))
    ));
    let wrong_schema = text.replacen("\"schema\": 1", "\"schema\": 99", 1);
    assert!(matches!(
        Identified::from_json(&wrong_schema),
        Err(IdentError::Corrupt(_))
    ));
    let mut other = default_model();
    other.muscles[0].fmax_n *= 1.5;
    assert!(matches!(
        id.check_model(&other),
        Err(IdentError::WrongModel { .. })
    ));
    let mut broken = id.clone();
    broken.passive.inputs_rad.pop();
    assert!(Identified::from_json(&broken.to_json()).is_err());
}
