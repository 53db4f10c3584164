//! The embedded default arm (`src/model/default_arm.*`): it parses and compiles, its
//! shoulder is exactly the ISB thorax–humerus YZY sequence, it hangs in a stable passive
//! equilibrium, every muscle group pulls the way anatomy says, and its maximal isometric
//! torques are those of an adult man.
//!
//! Sign conventions (see `src/model/default_arm.rs`): +elv_angle moves the plane of
//! elevation forward (horizontal flexion), +shoulder_elv raises the arm, +shoulder_rot is
//! internal rotation, +elbow_flexion flexes, +pro_sup pronates.

use fesarm::model::Model;
use fesarm::model::default_arm::{DEFAULT_ARM_JSON, build_default_model, default_model};
use fesarm::sim::outputs::qth;
use fesarm::sim::{Loads, Plant, Stepper};
use serde_json::Value;

const PLANE: usize = 0;
const ELEVATION: usize = 1;
const ROTATION: usize = 2;
const ELBOW: usize = 3;
const PRONATION: usize = 4;

fn deg(v: f64) -> f64 {
    v.to_radians()
}

fn plant() -> Plant {
    Plant::new(default_model()).expect("the default arm compiles")
}

/// DoF midpoints: plane 0°, elevation 47.5°, rotation 7.5°, elbow 72.5°, pronation 82.5°.
fn mid_range(model: &Model) -> Vec<f64> {
    model
        .dofs
        .iter()
        .map(|d| 0.5 * (d.range_rad[0] + d.range_rad[1]))
        .collect()
}

/// Activation vector with every element of `groups` at 1.
fn activate(model: &Model, groups: &[&str]) -> Vec<f64> {
    model
        .muscles
        .iter()
        .map(|m| {
            if groups.contains(&m.group.as_str()) {
                1.0
            } else {
                0.0
            }
        })
        .collect()
}

/// Muscle moments with `groups` fully active, minus the passive moments at the same q.
fn active_moments(plant: &Plant, q: &[f64], groups: &[&str]) -> Vec<f64> {
    let model = plant.model();
    let passive = plant
        .isometric_muscle_moments(q, &vec![0.0; model.muscles.len()])
        .expect("valid q and activations");
    let active = plant
        .isometric_muscle_moments(q, &activate(model, groups))
        .expect("valid q and activations");
    active.iter().zip(&passive).map(|(a, p)| a - p).collect()
}

/// A small deterministic generator (no test depends on the platform's RNG).
struct Lcg(u64);

impl Lcg {
    fn uniform(&mut self, lo: f64, hi: f64) -> f64 {
        self.0 = self
            .0
            .wrapping_mul(6_364_136_223_846_793_005)
            .wrapping_add(1_442_695_040_888_963_407);
        lo + (hi - lo) * ((self.0 >> 11) as f64 / (1u64 << 53) as f64)
    }
}

fn distance(a: [f64; 3], b: [f64; 3]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

#[test]
fn embedded_model_parses_validates_and_compiles() {
    let model = Model::from_json(DEFAULT_ARM_JSON).expect("default_arm.json parses and validates");
    assert_eq!(model.name, "fesarm-default-arm");
    assert_eq!(model.schema, 1);
    let names: Vec<&str> = model.dofs.iter().map(|d| d.name.as_str()).collect();
    assert_eq!(
        names,
        [
            "elv_angle",
            "shoulder_elv",
            "shoulder_rot",
            "elbow_flexion",
            "pro_sup"
        ]
    );
    let ranges_deg: Vec<[f64; 2]> = model
        .dofs
        .iter()
        .map(|d| [d.range_rad[0].to_degrees(), d.range_rad[1].to_degrees()])
        .collect();
    let expected = [
        [-90.0, 90.0],
        [5.0, 90.0],
        [-55.0, 70.0],
        [5.0, 140.0],
        [5.0, 160.0],
    ];
    for (got, want) in ranges_deg.iter().zip(&expected) {
        assert!(
            (got[0] - want[0]).abs() < 1e-9 && (got[1] - want[1]).abs() < 1e-9,
            "{got:?} vs {want:?}"
        );
    }
    assert!(
        model.muscles.len() >= 20,
        "{} elements",
        model.muscles.len()
    );
    let groups = model.groups();
    for g in [
        "delt_ant",
        "delt_mid",
        "delt_post",
        "supraspinatus",
        "infraspinatus",
        "subscapularis",
        "teres_major",
        "pect_maj_clav",
        "pect_maj_stern",
        "lat_dorsi",
        "coracobrachialis",
        "serratus_ant",
        "rhomboids",
        "biceps",
        "brachialis",
        "brachioradialis",
        "triceps",
        "pronator_teres",
        "supinator",
    ] {
        assert!(groups.iter().any(|x| x == g), "group `{g}` is missing");
    }
    assert_eq!(
        model.select_muscles("biceps").len(),
        2,
        "biceps long and short heads"
    );
    assert_eq!(
        model.select_muscles("triceps").len(),
        3,
        "triceps long, lateral and medial heads"
    );
    let bodies: Vec<_> = model
        .joints
        .iter()
        .filter_map(|j| j.body.as_ref())
        .collect();
    assert_eq!(bodies.len(), 3, "upper arm, forearm and hand");
    assert!(bodies.iter().all(|b| b.gravity && b.mass_kg > 0.0));
    let hand = model.joints.last().expect("joints");
    assert!(hand.body.is_some(), "the hand is the last body");
    assert_eq!(model.landmarks.wrist.frame, hand.child);
    assert_eq!(
        model.landmarks.wrist.point_m, [0.0; 3],
        "the wrist is the hand frame origin"
    );
    assert_eq!(
        model.landmarks.hand_load.point_m,
        hand.body.as_ref().map(|b| b.com_m).unwrap_or_default()
    );
    for m in &model.muscles {
        assert_eq!(m.vmax_per_s, 10.0, "{}", m.name);
    }
    // Every key a muscle table refers to is in the sources.
    for key in [
        "holzbaur2005",
        "webb2016",
        "estimate-rhomboids",
        "deleva1996",
        "inman1944",
    ] {
        assert!(
            model.sources.iter().any(|s| s.key == key),
            "source `{key}` missing"
        );
    }
    let plant = Plant::new(model.clone()).expect("Plant::new accepts the default arm");
    assert_eq!(plant.ndof(), 5);
    assert_eq!(plant.nmus(), model.muscles.len());
    assert_eq!(default_model(), model);
}

/// Compare two JSON trees; numbers within `tol`, everything else exactly.
fn json_diff(a: &Value, b: &Value, tol: f64, path: &str) -> Option<String> {
    match (a, b) {
        (Value::Number(x), Value::Number(y)) => {
            let (x, y) = (
                x.as_f64().unwrap_or(f64::NAN),
                y.as_f64().unwrap_or(f64::NAN),
            );
            ((x - y).abs() > tol).then(|| format!("{path}: {x} vs {y}"))
        }
        (Value::Array(x), Value::Array(y)) => {
            if x.len() != y.len() {
                return Some(format!("{path}: {} vs {} entries", x.len(), y.len()));
            }
            x.iter()
                .zip(y)
                .enumerate()
                .find_map(|(i, (p, q))| json_diff(p, q, tol, &format!("{path}[{i}]")))
        }
        (Value::Object(x), Value::Object(y)) => {
            if x.len() != y.len() || x.keys().any(|k| !y.contains_key(k)) {
                return Some(format!("{path}: different keys"));
            }
            x.iter()
                .find_map(|(k, v)| json_diff(v, &y[k], tol, &format!("{path}.{k}")))
        }
        _ => (a != b).then(|| format!("{path}: {a} vs {b}")),
    }
}

/// The committed JSON is what the project's own builder produces from the geometric
/// description. Set FESARM_WRITE_DEFAULT_ARM=1 to rewrite the file instead (then rebuild).
#[test]
fn committed_json_equals_the_regenerated_model() {
    let rebuilt = build_default_model().expect("the default arm builds");
    if std::env::var_os("FESARM_WRITE_DEFAULT_ARM").is_some() {
        let path =
            std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("src/model/default_arm.json");
        std::fs::write(&path, rebuilt.to_json() + "\n").expect("write default_arm.json");
        eprintln!("wrote {}; rebuild to embed it", path.display());
        return;
    }
    let committed: Value = serde_json::from_str(DEFAULT_ARM_JSON).expect("committed JSON parses");
    let fresh: Value = serde_json::from_str(&rebuilt.to_json()).expect("fresh JSON parses");
    if let Some(diff) = json_diff(&committed, &fresh, 1e-9, "model") {
        panic!("default_arm.json is stale ({diff}); regenerate with FESARM_WRITE_DEFAULT_ARM=1");
    }
}

#[test]
fn humerus_orientation_is_thorax_humerus_yzy() {
    let plant = plant();
    let model = plant.model();
    let humerus = model
        .joints
        .iter()
        .position(|j| j.child == model.landmarks.humerus_frame)
        .expect("humerus frame");
    let mut rng = Lcg(0x5eed);
    for _ in 0..25 {
        let q: Vec<f64> = model
            .dofs
            .iter()
            .map(|d| rng.uniform(d.range_rad[0], d.range_rad[1]))
            .collect();
        let pose = plant.pose(&q);
        let angles = qth(&pose.frames[humerus].rot);
        for k in 0..3 {
            assert!(
                (angles[k] - q[k]).abs() < 1e-12,
                "qTH {angles:?} for q {:?}",
                &q[..3]
            );
        }
        assert_eq!(plant.qth(&q), angles);
    }
    // ISB meaning of the angles: the hanging humerus points down; elevation in plane 0
    // moves the elbow laterally, in plane 90° anteriorly (−Z).
    let elbow = |plane: f64, elev: f64| {
        let pose = plant.pose(&[deg(plane), deg(elev), 0.0, deg(5.0), deg(80.0)]);
        let k = humerus + 1;
        let (e, s) = (pose.frames[k].origin, pose.frames[humerus].origin);
        [e[0] - s[0], e[1] - s[1], e[2] - s[2]]
    };
    let hanging = elbow(0.0, 5.0);
    assert!(
        hanging[1] < -0.27 && hanging[0].abs() < 0.03 && hanging[2].abs() < 1e-9,
        "{hanging:?}"
    );
    let abducted = elbow(0.0, 90.0);
    assert!(
        abducted[0] > 0.27 && abducted[1].abs() < 1e-9,
        "{abducted:?}"
    );
    let flexed = elbow(90.0, 90.0);
    assert!(flexed[2] < -0.27 && flexed[0].abs() < 1e-9, "{flexed:?}");
}

#[test]
fn hanging_arm_is_a_stable_passive_equilibrium() {
    let plant = plant();
    let n = plant.ndof();
    let eq = plant
        .passive_equilibrium(None)
        .expect("passive equilibrium");
    println!(
        "equilibrium q = {:?} deg, residual {:.2e}, {} iterations",
        eq.x[..n].iter().map(|v| v.to_degrees()).collect::<Vec<_>>(),
        eq.residual_inf,
        eq.iterations
    );
    assert!(eq.residual_inf < 1e-9, "residual {}", eq.residual_inf);
    let q_eq = eq.x[..n].to_vec();
    let wrist_eq = plant.wrist_position(&q_eq);
    let shoulder = plant.shoulder_position(&q_eq);
    assert!(
        wrist_eq[1] < shoulder[1] - 0.45,
        "wrist {wrist_eq:?} is not hanging below shoulder {shoulder:?}"
    );
    assert!(
        q_eq[ELEVATION] < deg(15.0),
        "elevation {}°",
        q_eq[ELEVATION].to_degrees()
    );
    assert!(
        q_eq[ELBOW] < deg(45.0),
        "elbow {}°",
        q_eq[ELBOW].to_degrees()
    );

    let u = vec![0.0; plant.nmus()];
    let run = |x0: Vec<f64>| -> Vec<f64> {
        let mut st = Stepper::new(&plant, x0, 1e-3).expect("stepper");
        for _ in 0..2000 {
            st.step(&plant, &u, &Loads::default())
                .expect("passive step");
        }
        st.x
    };
    // At rest at the equilibrium the arm stays put.
    let x_end = run(eq.x.clone());
    let drift = distance(plant.wrist_position(&x_end[..n]), wrist_eq);
    println!("wrist drift from the equilibrium over 2 s: {:.2e} m", drift);
    assert!(drift < 1e-4, "wrist drifted {drift} m");

    // Perturbed on every DoF, with the fibres re-balanced, it returns.
    let perturbation = [0.05, 0.02, -0.05, 0.05, 0.05];
    let q0: Vec<f64> = q_eq.iter().zip(&perturbation).map(|(q, d)| q + d).collect();
    let start = distance(plant.wrist_position(&q0), wrist_eq);
    assert!(
        start > 0.01,
        "the perturbation moves the wrist {start} m only"
    );
    let x_end = run(plant.state_at(&q0, true));
    let back = distance(plant.wrist_position(&x_end[..n]), wrist_eq);
    println!("wrist {start:.4} m from the equilibrium at t = 0, {back:.2e} m at t = 2 s");
    assert!(
        back < 1e-3,
        "wrist is {back} m from the equilibrium after 2 s"
    );
}

#[test]
fn each_group_acts_in_its_anatomical_direction() {
    let plant = plant();
    let model = plant.model();
    let q = mid_range(model);
    let mut q_flexion = q.clone();
    q_flexion[PLANE] = deg(90.0);
    // (groups, posture, DoF, sign): the active moment must exceed 0.5 N·m in that sense.
    let cases: Vec<(&str, &[f64], usize, f64)> = vec![
        ("biceps", &q, ELBOW, 1.0),
        ("brachialis", &q, ELBOW, 1.0),
        ("brachioradialis", &q, ELBOW, 1.0),
        ("triceps", &q, ELBOW, -1.0),
        ("biceps", &q, PRONATION, -1.0),
        ("pronator_teres", &q, PRONATION, 1.0),
        ("supinator", &q, PRONATION, -1.0),
        // Anterior deltoid: flexes (elevates in the sagittal plane) and brings the arm
        // forward (horizontal flexion) in the frontal plane.
        ("delt_ant", &q_flexion, ELEVATION, 1.0),
        ("delt_ant", &q, PLANE, 1.0),
        ("delt_mid", &q, ELEVATION, 1.0),
        ("supraspinatus", &q, ELEVATION, 1.0),
        ("delt_post", &q, PLANE, -1.0),
        ("lat_dorsi", &q, ELEVATION, -1.0),
        ("teres_major", &q, ELEVATION, -1.0),
        ("pect_maj_stern", &q, ELEVATION, -1.0),
        ("pect_maj_clav", &q_flexion, ELEVATION, 1.0),
        ("coracobrachialis", &q_flexion, ELEVATION, 1.0),
        ("infraspinatus", &q, ROTATION, -1.0),
        ("subscapularis", &q, ROTATION, 1.0),
        ("serratus_ant", &q, ELEVATION, 1.0),
        ("rhomboids", &q, ELEVATION, -1.0),
    ];
    let mut failures = Vec::new();
    for (group, posture, dof, sign) in cases {
        let m = active_moments(&plant, posture, &[group]);
        println!("{group:18} {:14} {:+8.2} N·m", model.dofs[dof].name, m[dof]);
        if sign * m[dof] <= 0.5 {
            failures.push(format!(
                "{group} on {}: {:+.3} N·m",
                model.dofs[dof].name, m[dof]
            ));
        }
    }
    assert!(failures.is_empty(), "wrong or weak actions: {failures:?}");
}

/// Maximal isometric moments with every element of the agonist groups at a = 1.
///
/// Published ranges for adult men (the bounds of the project brief): elbow flexion
/// 50–90 N·m and extension 30–60 N·m at 90° (Askew, An, Morrey & Chao 1987, Clin Orthop
/// Relat Res 222:261–266; the elbow strength data Holzbaur et al. 2005, Ann Biomed Eng
/// 33:829–840, compared their model with), shoulder flexion 40–80 N·m and abduction
/// 30–70 N·m at mid-range (Otis et al. 1990, Am J Sports Med 18:119–123; Garner & Pandy
/// 2003, Ann Biomed Eng 31:207–220, whose strength profiles span these values).
///
/// Postures: elbow tests with the upper arm at the side (10° elevation), elbow at 90° and
/// the forearm in mid-pronation; shoulder tests at 45° elevation in the sagittal (plane
/// 90°, flexion) or frontal (plane 0°, abduction) plane, elbow at 90°. Serratus anterior
/// counts as a shoulder agonist in both planes: it supplies the scapular third of every
/// elevation through the rhythm.
#[test]
fn maximal_isometric_torques_are_in_published_ranges() {
    let plant = plant();
    let elbow_q = [0.0, deg(10.0), 0.0, deg(90.0), deg(82.5)];
    let flexion_q = [deg(90.0), deg(45.0), 0.0, deg(90.0), deg(82.5)];
    let abduction_q = [0.0, deg(45.0), 0.0, deg(90.0), deg(82.5)];
    let total = |q: &[f64], groups: &[&str]| {
        plant
            .isometric_muscle_moments(q, &activate(plant.model(), groups))
            .expect("valid q and activations")
    };
    let cases: [(&str, f64, [f64; 2]); 4] = [
        (
            "elbow flexion",
            total(&elbow_q, &["biceps", "brachialis", "brachioradialis"])[ELBOW],
            [50.0, 90.0],
        ),
        (
            "elbow extension",
            -total(&elbow_q, &["triceps"])[ELBOW],
            [30.0, 60.0],
        ),
        (
            "shoulder flexion",
            total(
                &flexion_q,
                &[
                    "delt_ant",
                    "pect_maj_clav",
                    "coracobrachialis",
                    "biceps",
                    "serratus_ant",
                ],
            )[ELEVATION],
            [40.0, 80.0],
        ),
        (
            "shoulder abduction",
            total(
                &abduction_q,
                &["delt_mid", "supraspinatus", "delt_ant", "serratus_ant"],
            )[ELEVATION],
            [30.0, 70.0],
        ),
    ];
    let mut failures = Vec::new();
    for (name, torque, [lo, hi]) in cases {
        println!("{name:20} {torque:6.1} N·m (published {lo}–{hi})");
        if !(lo..=hi).contains(&torque) {
            failures.push(format!("{name}: {torque:.1} N·m outside {lo}–{hi}"));
        }
    }
    assert!(failures.is_empty(), "{failures:?}");
}

#[test]
fn isometric_moments_reject_bad_input() {
    let plant = plant();
    let m = plant.nmus();
    assert!(
        plant
            .isometric_muscle_moments(&[0.1; 3], &vec![0.0; m])
            .is_err()
    );
    assert!(
        plant
            .isometric_muscle_moments(&[0.1; 5], &vec![0.0; m - 1])
            .is_err()
    );
    let mut a = vec![0.0; m];
    a[0] = f64::NAN;
    assert!(plant.isometric_muscle_moments(&[0.1; 5], &a).is_err());
}
