use super::*;
use crate::model::Model;
use crate::sim::Plant;

fn default_model() -> Model {
    crate::model::default_arm::default_model()
}

fn rested(profile: &PatientProfile) -> (Model, VirtualPatient) {
    let model = default_model();
    let patient = VirtualPatient::new(&model, profile, 0.001).expect("default profile is valid");
    (model, patient)
}

fn elements_of(model: &Model, name: &str) -> Vec<usize> {
    let e = model.select_muscles(name);
    assert!(!e.is_empty(), "{name} is in the default arm");
    e
}

#[test]
fn delay_line_delays_by_whole_steps() {
    let mut line = DelayLine::new(2, 3);
    let outs: Vec<f64> = (1..=6).map(|k| line.push(&[k as f64, 0.0])[0]).collect();
    assert_eq!(outs, [0.0, 0.0, 0.0, 1.0, 2.0, 3.0]);
    let mut direct = DelayLine::new(1, 0);
    assert_eq!(direct.push(&[7.0]), &[7.0]);
}

#[test]
fn a_weaker_group_gives_less_torque() {
    let model = default_model();
    let healthy = Plant::new(model.clone()).expect("default arm compiles");
    let mut profile = PatientProfile::default();
    profile.default_group.strength = 1.0;
    let (_, patient) = rested(&profile);
    let weak = patient.arm(&model).expect("arm");
    let triceps = elements_of(&model, "triceps");
    let eq = healthy.passive_equilibrium(None).expect("equilibrium");
    let mut q = eq.x[..healthy.ndof()].to_vec();
    q[healthy.elbow_dof()] = 1.2; // mid-range elbow flexion
    let mut a = vec![0.0; healthy.nmus()];
    for &i in &triceps {
        a[i] = 1.0;
    }
    let moment =
        |p: &Plant| p.isometric_muscle_moments(&q, &a).expect("finite input")[p.elbow_dof()];
    let (full, weakened) = (moment(&healthy), moment(&weak));
    let s = profile.groups["triceps"].strength;
    assert!(full.abs() > 10.0, "triceps extends the elbow: {full} N·m");
    assert!(weakened.abs() < full.abs(), "{weakened} vs {full}");
    // Active and passive force both scale with Fmax; the weak linear stiffness does not.
    assert!(
        (weakened / full - s).abs() < 0.02,
        "ratio {} for strength {s}",
        weakened / full
    );
    for &i in &triceps {
        let r = weak.fmax_n(i).unwrap() / healthy.fmax_n(i).unwrap();
        assert!((r - s).abs() < 1e-12);
    }
}

#[test]
fn the_reflex_fires_only_above_the_velocity_threshold_after_its_delay() {
    let profile = PatientProfile::default();
    let (model, mut patient) = rested(&profile);
    let n = model.muscles.len();
    let biceps = elements_of(&model, "biceps")[0];
    let triceps = elements_of(&model, "triceps")[0];
    let thr = profile.spasticity.threshold_per_s;
    let delay_steps = (profile.spasticity.delay_s / 0.001).round() as usize;
    let zeros = vec![0.0; n];
    let mut out = vec![0.0; n];
    let mut run = |v: f64, steps: usize, patient: &mut VirtualPatient| {
        let mut vel = vec![0.0; n];
        vel[biceps] = v;
        vel[triceps] = v;
        let mut first_fire = None;
        for k in 0..steps {
            patient.step(&zeros, &zeros, &vel, &mut out).expect("valid");
            if first_fire.is_none() && patient.reflex()[biceps] > 0.0 {
                first_fire = Some(k);
            }
            assert_eq!(patient.reflex()[triceps], 0.0, "triceps is not spastic");
        }
        (first_fire, patient.reflex()[biceps])
    };
    let (below, r) = run(0.9 * thr, 200, &mut patient);
    assert_eq!((below, r), (None, 0.0), "below threshold");
    patient.rest(1.0);
    let (above, r) = run(thr + 0.1, 200, &mut patient);
    assert_eq!(above, Some(delay_steps), "fires after the reflex delay");
    let expected = (profile.spasticity.gain_s * 0.1).min(profile.spasticity.max_excitation);
    assert!((r - expected).abs() < 1e-9, "{r} vs {expected}");
    // Shortening never fires.
    patient.rest(1.0);
    assert_eq!(run(-5.0, 200, &mut patient), (None, 0.0));
}

#[test]
fn fatigue_lowers_force_under_stimulation_and_recovers_at_rest() {
    let mut profile = PatientProfile::default();
    profile.drive.noise_sd = 0.0;
    let (model, mut patient) = rested(&profile);
    let plant = patient.arm(&model).expect("arm");
    let n = model.muscles.len();
    let triceps = elements_of(&model, "triceps");
    let mut stim = vec![0.0; n];
    for &i in &triceps {
        stim[i] = 1.0;
    }
    let (zeros, mut out) = (vec![0.0; n], vec![0.0; n]);
    let eq = plant.passive_equilibrium(None).expect("equilibrium");
    let q = eq.x[..plant.ndof()].to_vec();
    let torque =
        |u: &[f64]| plant.isometric_muscle_moments(&q, u).expect("finite")[plant.elbow_dof()];
    patient
        .step(&zeros, &stim, &zeros, &mut out)
        .expect("valid");
    let fresh = torque(&out);
    for _ in 0..30_000 {
        patient
            .step(&zeros, &stim, &zeros, &mut out)
            .expect("valid");
    }
    let tired = torque(&out);
    let f = profile.fatigue;
    let mu_30 = f.mu_min + (1.0 - f.mu_min) * (-1.0f64).exp();
    let mu = patient.fitness()[triceps[0]];
    assert!((mu - mu_30).abs() < 0.01, "μ after T_fat: {mu} vs {mu_30}");
    assert!(tired.abs() < 0.7 * fresh.abs(), "{tired} vs {fresh}");
    // Rest with no drive: μ relaxes to 1 with T_rec.
    for _ in 0..50_000 {
        patient
            .step(&zeros, &zeros, &zeros, &mut out)
            .expect("valid");
    }
    let recovered = patient.fitness()[triceps[0]];
    let expected = 1.0 - (1.0 - mu) * (-1.0f64).exp();
    assert!(
        (recovered - expected).abs() < 0.01,
        "{recovered} vs {expected}"
    );
    patient
        .step(&zeros, &stim, &zeros, &mut out)
        .expect("valid");
    assert!(torque(&out).abs() > tired.abs() * 1.3);
    // Stimulation fatigues faster than the same voluntary excitation.
    let mut healthy = profile.clone();
    healthy.default_group.capacity = 1.0;
    healthy.groups.clear();
    healthy.drive.coactivation = 0.0;
    let (_, mut voluntary) = rested(&healthy);
    let (_, mut stimulated) = rested(&healthy);
    for _ in 0..10_000 {
        voluntary
            .step(&stim, &zeros, &zeros, &mut out)
            .expect("valid");
        stimulated
            .step(&zeros, &stim, &zeros, &mut out)
            .expect("valid");
    }
    let i = triceps[0];
    assert!(voluntary.fitness()[i] > stimulated.fitness()[i] + 0.1);
}

#[test]
fn voluntary_drive_is_capacity_times_delayed_intent_plus_flexor_coactivation() {
    let mut profile = PatientProfile::default();
    profile.drive.noise_sd = 0.0;
    let (model, mut patient) = rested(&profile);
    let n = model.muscles.len();
    let triceps = elements_of(&model, "triceps")[0];
    let biceps = elements_of(&model, "biceps")[0];
    let mut intent = vec![0.0; n];
    intent[triceps] = 0.8;
    let (zeros, mut out) = (vec![0.0; n], vec![0.0; n]);
    let delay = (profile.drive.delay_s / 0.001).round() as usize;
    for _ in 0..delay {
        patient
            .step(&intent, &zeros, &zeros, &mut out)
            .expect("valid");
        assert_eq!(patient.voluntary()[triceps], 0.0, "not before the delay");
    }
    patient
        .step(&intent, &zeros, &zeros, &mut out)
        .expect("valid");
    let cap = profile.groups["triceps"].capacity;
    assert!((patient.voluntary()[triceps] - cap * 0.8).abs() < 1e-12);
    let coact = profile.drive.coactivation * cap * 0.8;
    assert!((patient.voluntary()[biceps] - coact).abs() < 1e-12);
    // With noise the drive varies around the same mean, reproducibly from the seed.
    let noisy = PatientProfile::default();
    let run = || {
        let (_, mut p) = rested(&noisy);
        let mut o = vec![0.0; n];
        (0..3000)
            .map(|_| {
                p.step(&intent, &zeros, &zeros, &mut o).expect("valid");
                p.voluntary()[triceps]
            })
            .collect::<Vec<_>>()
    };
    let (a, b) = (run(), run());
    assert_eq!(a, b, "deterministic in the seed");
    let tail = &a[1000..];
    let mean = tail.iter().sum::<f64>() / tail.len() as f64;
    assert!((mean - cap * 0.8).abs() < 0.03 * cap, "mean {mean}");
    assert!(tail.iter().any(|&v| (v - cap * 0.8).abs() > 1e-3), "noisy");
}

#[test]
fn a_recorded_voluntary_excitation_acts_at_once_within_capacity() {
    let profile = PatientProfile::default();
    let (model, mut patient) = rested(&profile);
    let n = model.muscles.len();
    let triceps = elements_of(&model, "triceps")[0];
    let biceps = elements_of(&model, "biceps")[0];
    let cap = profile.groups["triceps"].capacity;
    assert!(cap < 0.9, "the default triceps is paretic: capacity {cap}");
    let mut recorded = vec![0.0; n];
    recorded[triceps] = 0.9;
    let (zeros, mut out) = (vec![0.0; n], vec![0.0; n]);
    patient
        .step_recorded(&recorded, &zeros, &zeros, &mut out)
        .expect("valid");
    // No drive delay, no noise, no co-activation added: the recording already has them.
    assert_eq!(patient.voluntary()[triceps], cap, "capped at the capacity");
    assert_eq!(patient.voluntary()[biceps], 0.0);
    assert!((out[triceps] - cap).abs() < 1e-4, "rested: μ ≈ 1");
    recorded[triceps] = 0.5 * cap;
    patient
        .step_recorded(&recorded, &zeros, &zeros, &mut out)
        .expect("valid");
    assert_eq!(patient.voluntary()[triceps], 0.5 * cap);
    let err = patient
        .step_recorded(&recorded[1..], &zeros, &zeros, &mut out)
        .unwrap_err();
    assert!(err.to_string().contains("voluntary"), "{err}");
}

#[test]
fn drift_follows_the_recovery_trend_and_is_seeded() {
    let start = PatientProfile::default();
    let mut p = start.clone();
    for _ in 0..10 {
        p = p.advance();
        p.validate().expect("a drifted profile stays valid");
    }
    assert_eq!(p.session, 10);
    assert!(p.groups["triceps"].strength > start.groups["triceps"].strength);
    assert!(p.groups["delt_ant"].capacity > start.groups["delt_ant"].capacity);
    assert!(p.spasticity.gain_s < start.spasticity.gain_s);
    assert_eq!(start.advance(), start.advance(), "deterministic");
    let mut other = start.clone();
    other.seed = 2;
    assert_ne!(
        start.advance().groups["triceps"],
        other.advance().groups["triceps"]
    );
}

#[test]
fn bad_profiles_and_inputs_name_the_field() {
    let model = default_model();
    let text = PatientProfile::default().to_json();
    let round = PatientProfile::from_json(&text).expect("round trip");
    assert_eq!(round, PatientProfile::default());
    let bad = text.replace("\"t_fat_s\": 30.0", "\"t_fat_s\": -3.0");
    let err = PatientProfile::from_json(&bad).unwrap_err().to_string();
    assert!(err.contains("fatigue.t_fat_s"), "{err}");
    let mut bad = PatientProfile::default();
    bad.groups
        .get_mut("triceps")
        .expect("in the default")
        .capacity = 1.7;
    let err = PatientProfile::from_json(&bad.to_json())
        .unwrap_err()
        .to_string();
    assert!(err.contains("groups.triceps.capacity"), "{err}");
    let err = PatientProfile::from_json("{\"schema\": 1, \"seed\": \"x\"}")
        .unwrap_err()
        .to_string();
    assert!(err.contains("seed"), "{err}");
    let mut unknown = PatientProfile::default();
    unknown.spasticity.muscles.push("tail".into());
    let err = VirtualPatient::new(&model, &unknown, 0.001)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("spasticity.muscles[3]") && err.contains("tail"),
        "{err}"
    );
    let (_, mut patient) = rested(&PatientProfile::default());
    let n = model.muscles.len();
    let mut out = vec![0.0; n];
    let mut nan = vec![0.0; n];
    nan[4] = f64::NAN;
    let err = patient
        .step(&vec![0.0; n], &nan, &vec![0.0; n], &mut out)
        .unwrap_err()
        .to_string();
    assert!(err.contains("stim[4]"), "{err}");
    let err = patient
        .step(&[0.0; 3], &vec![0.0; n], &vec![0.0; n], &mut out)
        .unwrap_err()
        .to_string();
    assert!(err.contains("intent"), "{err}");
    assert!(VirtualPatient::new(&model, &PatientProfile::default(), 0.0).is_err());
}
