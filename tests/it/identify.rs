//! Identification end to end on the default arm (a reduced protocol, so the test is
//! quick): stimulation groups, determinism across thread counts, the JSON round trip and
//! the errors for bad input.

use crate::common::identify_arm;
use fesarm::ident::identify::{self, IdentError, IdentSettings, Identified};
use fesarm::ident::protocol::PostureHold;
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
    pool.install(|| identify_arm(&plant, &settings, &groups))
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

/// Largest move of the first four configuration angles from the relaxed hold to each
/// stimulated hold, over the usable targets (rad).
fn largest_stimulated_move_rad(settings: &IdentSettings) -> f64 {
    let plant = Plant::new(default_model()).unwrap();
    let groups = identify::stim_groups(plant.model(), &["deltoids".into()]).unwrap();
    let data = identify::collect(&plant, settings, &groups, &|_, _| {}).unwrap();
    let mut largest = 0.0f64;
    for s in data.training.iter().filter(|s| s.flag.is_none()) {
        let (config, _) = s.groups_hold[0].expect("a usable stimulated hold");
        for k in 0..4 {
            largest = largest.max((config[k] - s.config_rad[k]).abs());
        }
    }
    largest
}

#[test]
fn posture_hold_keeps_the_stimulated_arm_where_the_wrist_hold_lets_it_turn() {
    let mut settings = small_settings();
    settings.grid.counts = [2, 2, 1];
    let free = largest_stimulated_move_rad(&settings);
    settings.protocol.posture_hold = Some(PostureHold::default());
    let held = largest_stimulated_move_rad(&settings);
    println!(
        "deltoids at full excitation: the configuration moves up to {:.1}° with the wrist held, {:.2}° with the posture held",
        free.to_degrees(),
        held.to_degrees()
    );
    assert!(free > 10f64.to_radians(), "{free}");
    // What remains is the stimulated moment over the hold's stiffness (≈ 40 N·m / 2000 N·m/rad).
    assert!(held < 2f64.to_radians(), "{held}");
}

#[test]
fn bad_posture_hold_settings_name_the_field() {
    let bad = [
        (
            r#"{"protocol": {"posture_hold": {"kp_nm_per_rad": -1, "kd_nm_s_per_rad": 40, "settle_joint_speed_rad_s": 2}}}"#,
            "posture_hold.kp_nm_per_rad",
        ),
        (
            r#"{"protocol": {"posture_hold": {"kp_nm_per_rad": 2000, "kd_nm_s_per_rad": 1e300, "settle_joint_speed_rad_s": 2}}}"#,
            "posture_hold.kd_nm_s_per_rad",
        ),
        (
            r#"{"protocol": {"posture_hold": {"kp_nm_per_rad": 2000, "kd_nm_s_per_rad": 40, "settle_joint_speed_rad_s": 0}}}"#,
            "posture_hold.settle_joint_speed_rad_s",
        ),
        (
            r#"{"protocol": {"posture_hold": {"kp": 2000}}}"#,
            "unknown field `kp`",
        ),
    ];
    for (text, field) in bad {
        let err = IdentSettings::from_json_overrides(text)
            .and_then(|s| s.validate().map(|_| s))
            .expect_err(text);
        assert!(err.to_string().contains(field), "{text}: {err}");
    }
    let ok = IdentSettings::from_json_overrides(
        r#"{"protocol": {"posture_hold": {"kp_nm_per_rad": 1000, "kd_nm_s_per_rad": 20, "settle_joint_speed_rad_s": 2}}}"#,
    )
    .unwrap();
    ok.validate().unwrap();
    assert_eq!(ok.protocol.posture_hold.unwrap().kp_nm_per_rad, 1000.0);
    // An empty object turns the hold on with its defaults.
    let default =
        IdentSettings::from_json_overrides(r#"{"protocol": {"posture_hold": {}}}"#).unwrap();
    assert_eq!(default.protocol.posture_hold, Some(PostureHold::default()));
}

/// Near noise-free torques (the held default arm) give a steep likelihood at the
/// data-driven start. The hyperparameter search must not jump from there to the corner
/// where the SE part has collapsed into noise: GP-only then predicts zero (error 100 %).
#[test]
fn gp_only_search_does_not_collapse_on_near_noise_free_torques() {
    let plant = Plant::new(default_model()).unwrap();
    let groups = identify::stim_groups(plant.model(), &["rhomboids".into()]).unwrap();
    let mut settings = IdentSettings::default();
    settings.protocol.posture_hold = Some(PostureHold::default());
    let id = identify_arm(&plant, &settings, &groups);
    let errors = &id.validation["rhomboids"];
    println!("rhomboids, held out: {errors:?}");
    assert!(errors.gp < 0.2, "GP-only {}", errors.gp);
    assert!(errors.semiparametric < 0.2, "{}", errors.semiparametric);
}
