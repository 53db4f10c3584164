//! The `fesarm` binary end to end: simulate, inspect, import, identify and predict, and
//! every bad input giving a clear error that names the field (exit code 2, no panic).

use crate::common::*;
use std::path::Path;
use std::process::{Command, Output};

fn fesarm(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_fesarm"))
        .args(args)
        .output()
        .expect("run fesarm")
}

/// A fresh directory, removed when the test ends (pass or fail).
fn scratch_dir(name: &str) -> crate::service_common::TempDir {
    crate::service_common::TempDir::new(&format!("cli-{name}"))
}

/// The command succeeded; its stderr otherwise.
fn assert_success(out: &Output) {
    assert!(
        out.status.success(),
        "stderr: {}",
        String::from_utf8_lossy(&out.stderr)
    );
}

/// Fails with a clean error (exit 2) whose message contains every `needle`.
fn assert_clean_error(out: &Output, needles: &[&str]) {
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "stderr: {err}");
    assert!(!err.contains("panicked"), "panicked: {err}");
    for n in needles {
        assert!(err.contains(n), "`{n}` not in: {err}");
    }
}

fn write(dir: &Path, name: &str, text: &str) -> String {
    let p = dir.join(name);
    std::fs::write(&p, text).unwrap();
    p.display().to_string()
}

fn das3_mat(dir: &Path) -> String {
    dir.join("data/model_struct.mat").display().to_string()
}

#[test]
fn simulate_das3_writes_the_documented_csv() {
    let Some(das3) = das3_dir() else { return };
    let d = scratch_dir("sim");
    let scenario = write(
        &d,
        "s.json",
        r#"{"h_s": 0.003, "duration_s": 0.09, "output_every_s": 0.03, "initial_state": "equilibrium",
            "excitation": [{"muscles": "*", "points": [[0, 0], [0.5, 1]]}]}"#,
    );
    let csv = d.join("t.csv");
    let out = fesarm(&[
        "simulate",
        "--model",
        &das3_mat(&das3),
        "--scenario",
        &scenario,
        "--out",
        csv.to_str().unwrap(),
    ]);
    assert_success(&out);
    let text = std::fs::read_to_string(&csv).unwrap();
    let mut lines = text.lines();
    let header = lines.next().unwrap();
    assert!(header.starts_with("t_s,SC_y,SC_z,SC_x,AC_y"), "{header}");
    assert!(
        header.ends_with("PS_y,wrist_x_m,wrist_y_m,wrist_z_m"),
        "{header}"
    );
    let rows: Vec<Vec<f64>> = lines
        .map(|l| l.split(',').map(|v| v.parse().unwrap()).collect())
        .collect();
    assert_eq!(rows.len(), 4);
    // Same protocol as the ode15s test, so the first samples follow the shipped run.
    let (_, reference) = csv_numeric(&das3.join("data/ode15s_trajectory.csv"));
    let at_90ms = reference
        .iter()
        .find(|r| (r[0] - 0.09).abs() < 1e-9)
        .unwrap();
    for i in 1..=11 {
        assert!(
            (rows[3][i] - at_90ms[i]).abs().to_degrees() < 0.05,
            "DoF {i}"
        );
    }
    assert!(
        (rows[0][12] - 0.1218).abs() < 1e-3 && (rows[0][13] + 0.4893).abs() < 1e-3,
        "start wrist"
    );
}

#[test]
fn inspect_das3_json_has_every_output() {
    let Some(das3) = das3_dir() else { return };
    let out = fesarm(&[
        "inspect",
        "--model",
        &das3_mat(&das3),
        "--state",
        "equilibrium",
        "--json",
    ]);
    assert_success(&out);
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    for key in [
        "joint_moments_nm",
        "muscle_forces_n",
        "musculotendon_lengths_m",
        "moment_arms_m",
        "gh_force_n",
        "scapula_contact_n",
        "conoid_force_n",
        "visualization",
        "wrist_m",
        "hand_com_m",
        "qth_rad",
    ] {
        assert!(v.get(key).is_some(), "missing {key}");
    }
    assert_eq!(v["visualization"].as_array().unwrap().len(), 13);
    assert!(v["moment_arms_m"]["trap_scap_1"]["SC_y"].as_f64().is_some());
    assert!(v["scapula_contact_n"]["TS"].as_array().is_some());
    let wrist: Vec<f64> = serde_json::from_value(v["wrist_m"].clone()).unwrap();
    for (w, r) in wrist.iter().zip([0.1218, -0.4893, -0.0840]) {
        assert!((w - r).abs() < 1e-4, "wrist {wrist:?} (anchors.md)");
    }
}

#[test]
fn import_das3_round_trips_through_json() {
    let Some(das3) = das3_dir() else { return };
    let d = scratch_dir("import");
    let json = d.join("das3.json");
    let out = fesarm(&[
        "model",
        "import-das3",
        &das3_mat(&das3),
        "-o",
        json.to_str().unwrap(),
    ]);
    assert_success(&out);
    let text = std::fs::read_to_string(&json).unwrap();
    let model = fesarm::model::Model::from_json(&text).unwrap();
    let direct = das3_model(&das3);
    assert!(
        model == direct,
        "JSON round trip differs: {:?}",
        first_difference(&model.to_json(), &direct.to_json())
    );
    assert_eq!(model.groups().len(), 28, "{:?}", model.groups()); // DAS3-PHYSICS.md §2.2 group table
    assert_eq!(model.select_muscles("delt_clav").len(), 4);
    // The JSON model runs like the .mat.
    let state = d.join("x.csv");
    let x = das3_equilibrium(&das3);
    std::fs::write(
        &state,
        x.iter().map(|v| format!("{v}\n")).collect::<String>(),
    )
    .unwrap();
    let out = fesarm(&[
        "inspect",
        "--model",
        json.to_str().unwrap(),
        "--state",
        state.to_str().unwrap(),
        "--json",
    ]);
    assert_success(&out);
}

#[test]
fn bad_model_files_are_named() {
    let d = scratch_dir("badmodel");
    let out = fesarm(&["inspect", "--model", "no/such/model.json"]);
    assert_clean_error(&out, &["unknown model", "no/such/model.json"]);
    let broken = write(&d, "broken.json", "{\"schema\": 1, \"name\": ");
    assert_clean_error(&fesarm(&["inspect", "--model", &broken]), &["malformed"]);
    let wrong = write(
        &d,
        "wrong.json",
        "{\"schema\": 1, \"name\": \"x\", \"colour\": 3}",
    );
    assert_clean_error(&fesarm(&["inspect", "--model", &wrong]), &["colour"]);
    let Some(das3) = das3_dir() else { return };
    let mut model = das3_model(&das3);
    model.muscles[3].fmax_n = f64::NAN;
    let text = serde_json::to_string(&model)
        .unwrap()
        .replace("NaN", "null");
    let nan = write(&d, "nan.json", &text);
    assert_clean_error(&fesarm(&["inspect", "--model", &nan]), &["fmax_n"]);
    let mut model = das3_model(&das3);
    model.muscles[5].lceopt_m = -0.1;
    let neg = write(&d, "neg.json", &serde_json::to_string(&model).unwrap());
    assert_clean_error(
        &fesarm(&["inspect", "--model", &neg]),
        &["muscles[5].lceopt_m"],
    );
    let mut model = das3_model(&das3);
    model.dofs[2].range_rad = [1.0, 0.5];
    let rng = write(&d, "range.json", &serde_json::to_string(&model).unwrap());
    assert_clean_error(
        &fesarm(&["inspect", "--model", &rng]),
        &["dofs[2].range_rad"],
    );
}

#[test]
fn bad_scenarios_are_named_and_write_nothing() {
    let Some(das3) = das3_dir() else { return };
    let d = scratch_dir("badscen");
    let model = das3_mat(&das3);
    let csv = d.join("out.csv");
    let cases: &[(&str, &[&str])] = &[
        (
            r#"{"h_s": 0, "duration_s": 1, "output_every_s": 0.1, "initial_state": "equilibrium"}"#,
            &["h_s"],
        ),
        (
            r#"{"h_s": -0.001, "duration_s": 1, "output_every_s": 0.1, "initial_state": "equilibrium"}"#,
            &["h_s"],
        ),
        (
            r#"{"h_s": 0.001, "duration_s": 1, "output_every_s": 0.1, "initial_state": "equilibrium",
                "excitation": [{"muscles": ["delt_clav", "no_such_muscle"], "points": [[0, 0.5]]}]}"#,
            &["excitation[0].muscles", "no_such_muscle"],
        ),
        (
            r#"{"h_s": 0.001, "duration_s": 1, "output_every_s": 0.1, "initial_state": "equilibrium",
                "excitation": [{"muscles": "*", "points": [[0, 0.5], [1, 1.5]]}]}"#,
            &["excitation[0].points[1]", "outside"],
        ),
        (
            r#"{"h_s": 0.001, "duration_s": 1, "output_every_s": 0.1, "initial_state": {"q_rad": {"EL_y": 1.0}}}"#,
            &["initial_state.q_rad.EL_y"],
        ),
        (
            r#"{"h_s": 0.001, "duration_s": 1, "output_every_s": 0.1, "initial_state": "equilibrium",
                "hand_force_n": [[0, 1, 2]]}"#,
            &["hand_force_n[0]"],
        ),
        (
            r#"{"h_s": 0.001, "duration_s": NaN, "output_every_s": 0.1, "initial_state": "equilibrium"}"#,
            &["scenario"],
        ),
        (
            r#"{"h_s": 0.001, "duration_s": 1, "output_every_s": 0.1, "initial_state": {"state_file": "fast.csv"}}"#,
            &["diverged", "t = "],
        ),
    ];
    // A start whose velocities overflow within a few steps.
    let mut fast = das3_equilibrium(&das3);
    fast[11] = 1e200;
    write(
        &d,
        "fast.csv",
        &fast.iter().map(|v| format!("{v}\n")).collect::<String>(),
    );
    for (i, (text, needles)) in cases.iter().enumerate() {
        let s = write(&d, &format!("s{i}.json"), text);
        let out = fesarm(&[
            "simulate",
            "--model",
            &model,
            "--scenario",
            &s,
            "--out",
            csv.to_str().unwrap(),
        ]);
        assert!(!out.status.success(), "case {i} succeeded");
        assert_clean_error(&out, needles);
        assert!(!csv.exists(), "case {i} left an output file");
    }
}

#[test]
fn bad_state_files_are_named() {
    let Some(das3) = das3_dir() else { return };
    let d = scratch_dir("badstate");
    let model = das3_mat(&das3);
    let mut x = das3_equilibrium(&das3);
    x[30] = f64::NAN;
    let nan = write(
        &d,
        "nan.csv",
        &x.iter().map(|v| format!("{v}\n")).collect::<String>(),
    );
    assert_clean_error(
        &fesarm(&["inspect", "--model", &model, "--state", &nan]),
        &["Lce_"],
    );
    let short = write(&d, "short.csv", "1,2,3\n");
    assert_clean_error(
        &fesarm(&["inspect", "--model", &model, "--state", &short]),
        &["3 values"],
    );
    let text = write(&d, "text.csv", "1,two\n");
    assert_clean_error(
        &fesarm(&["inspect", "--model", &model, "--state", &text]),
        &["not a number"],
    );
}

fn first_difference(a: &str, b: &str) -> Option<(String, String)> {
    a.lines()
        .zip(b.lines())
        .find(|(x, y)| x != y)
        .map(|(x, y)| (x.to_string(), y.to_string()))
}

#[test]
fn identify_applies_a_settings_file_and_predict_reads_the_result() {
    let d = scratch_dir("ident");
    let out = d.join("ident.json");
    let out_s = out.to_str().unwrap();
    let settings = write(
        &d,
        "settings.json",
        r#"{"grid": {"counts": [4, 3, 2]}, "held_out_per_axis": 2, "protocol": {"passive_s": 2.0}}"#,
    );
    let groups = "upper_pectoralis,rhomboids";
    let run = |extra: &[&str]| {
        let mut args = vec![
            "identify",
            "--groups",
            groups,
            "--settings",
            &settings,
            "--out",
            out_s,
            "--json",
        ];
        args.extend_from_slice(extra);
        let o = fesarm(&args);
        assert_success(&o);
        let metrics: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
        let stored: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&out).unwrap()).unwrap();
        (metrics, stored)
    };

    let (metrics, stored) = run(&[]);
    let used = metrics["targets_used"].as_u64().unwrap();
    let flagged = metrics["targets_flagged"].as_u64().unwrap();
    assert_eq!(used + flagged, 24, "{metrics}");
    let models = metrics["models"].as_object().unwrap();
    let names: Vec<&str> = models.keys().map(String::as_str).collect();
    assert_eq!(names, ["passive", "rhomboids", "upper_pectoralis"]);
    for (name, m) in models {
        for variant in ["semiparametric", "parametric", "gp"] {
            let e = m[variant].as_f64().unwrap();
            assert!(e.is_finite() && e >= 0.0, "{name} {variant}: {e}");
        }
    }
    let s = &stored["settings"];
    assert_eq!(s["grid"]["counts"], serde_json::json!([4, 3, 2]));
    assert_eq!(s["protocol"]["passive_s"], 2.0);
    // What the file does not name keeps Table 5.2's value.
    assert_eq!(s["protocol"]["kp_n_per_m"], 2000.0);
    assert_eq!(stored["data"]["held_out"].as_array().unwrap().len(), 8);

    // `--targets` overrides the file's grid counts and nothing else.
    let (_, stored) = run(&["--targets", "27"]);
    assert_eq!(
        stored["settings"]["grid"]["counts"],
        serde_json::json!([3, 3, 3])
    );
    assert_eq!(stored["settings"]["protocol"]["passive_s"], 2.0);

    let p = fesarm(&["predict", "--ident", out_s, "--q-rad", "0.5,0.6,0,1.2,1.0"]);
    assert_success(&p);
    let text = String::from_utf8_lossy(&p.stdout);
    for row in ["passive p(q)", "R rhomboids", "R upper_pectoralis"] {
        assert!(text.contains(row), "`{row}` not in: {text}");
    }
    // Degrees for radians, or a number so large the GP's distances overflow to NaN.
    for q in ["0,90,0,0,0", "1e308,0,0,0,0"] {
        let p = fesarm(&["predict", "--ident", out_s, "--q-rad", q]);
        assert_clean_error(&p, &["--q-rad[", "outside [−2π, 2π]"]);
    }
}

/// Output into a pipe whose reader has gone (`fesarm inspect | head -1`) ends the command
/// without a panic.
#[cfg(unix)]
#[test]
fn output_into_a_closed_pipe_does_not_panic() {
    let (reader, writer) = std::io::pipe().unwrap();
    drop(reader);
    let out = Command::new(env!("CARGO_BIN_EXE_fesarm"))
        .arg("inspect")
        .stdout(writer)
        .stderr(std::process::Stdio::piped())
        .output()
        .expect("run fesarm");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!err.contains("panicked"), "{err}");
    use std::os::unix::process::ExitStatusExt;
    assert_eq!(
        out.status.signal(),
        Some(libc::SIGPIPE),
        "status {:?}",
        out.status
    );
}

#[test]
fn bad_identify_settings_and_ident_files_are_named_and_write_nothing() {
    let d = scratch_dir("badident");
    let out = d.join("ident.json");
    let out_s = out.to_str().unwrap();
    let cases: &[(&str, &[&str])] = &[
        (
            r#"{"protocol": {"kp": 1}}"#,
            &["--settings", "unknown field `kp`"],
        ),
        (r#"{"protocol": {"h_s": 0}}"#, &["protocol.h_s"]),
        (r#"{"grid": {"counts": [4, 0, 4]}}"#, &["counts"]),
        (r#"{"held_out_per_axis": 0}"#, &["held_out_per_axis"]),
        ("not json", &["--settings", "expected"]),
    ];
    for (i, (text, needles)) in cases.iter().enumerate() {
        let s = write(&d, &format!("s{i}.json"), text);
        let o = fesarm(&["identify", "--settings", &s, "--out", out_s]);
        assert_clean_error(&o, needles);
        assert!(!out.exists(), "case {i} left an output file");
    }
    let missing = d.join("missing.json");
    let o = fesarm(&[
        "identify",
        "--settings",
        missing.to_str().unwrap(),
        "--out",
        out_s,
    ]);
    assert_clean_error(&o, &["missing.json"]);
    let o = fesarm(&["identify", "--targets", "0", "--out", out_s]);
    assert_clean_error(&o, &["--targets 0"]);
    let o = fesarm(&["identify", "--groups", "no_such_group", "--out", out_s]);
    assert_clean_error(&o, &["no_such_group"]);
    assert!(!out.exists());
    // The output location is checked before the model is even loaded, so a mistyped
    // `--out` costs no protocol run (it would otherwise fail only when writing).
    let nowhere = d.join("no_such_dir").join("ident.json");
    let o = fesarm(&[
        "identify",
        "--groups",
        "no_such_group",
        "--out",
        nowhere.to_str().unwrap(),
    ]);
    assert_clean_error(&o, &["no_such_dir"]);
    let o = fesarm(&["identify", "--out", d.to_str().unwrap()]);
    assert_clean_error(&o, &["is a directory"]);
    assert_eq!(
        std::fs::read_dir(&*d).unwrap().count(),
        cases.len(),
        "only the settings files may be here: no output, no temporary file"
    );

    let torn = write(&d, "torn.json", r#"{"schema": 1, "model_name": "#);
    let o = fesarm(&["predict", "--ident", &torn, "--q-rad", "0,0,0,0,0"]);
    assert_clean_error(&o, &["identified model file is invalid"]);
}

/// A small `fesarm loadtest` end to end (its own server, real gRPC streams): every
/// expected update arrives and the report carries the figures that tell a stall the
/// server's from the generator's (its lateness, both processes' CPU time).
#[test]
fn loadtest_streams_and_reports_where_the_time_went() {
    let out = fesarm(&["loadtest", "--sessions", "3", "--duration-s", "2", "--json"]);
    assert_success(&out);
    let r: serde_json::Value = serde_json::from_slice(&out.stdout).expect("JSON report");
    assert_eq!(r["errors"], 0, "{r}");
    assert!(r["updates"].as_u64().is_some_and(|u| u > 0), "{r}");
    assert!(
        r["updates"].as_u64() <= r["updates_expected"].as_u64(),
        "{r}"
    );
    for field in ["cpu_server_s", "cpu_generator_s"] {
        let v = r[field].as_f64().unwrap_or(f64::NAN);
        assert!(v > 0.0 && v < 60.0, "{field} = {v}: {r}");
    }
    assert_eq!(r["cpu_server_jobs_s"], 0.0, "no jobs ran: {r}");
    let late_ms = r["generator_late_max_ms"].as_f64().unwrap_or(f64::NAN);
    assert!(late_ms >= 0.0, "{r}");
    assert!(r["generator_frames_late"].as_u64().is_some(), "{r}");
    assert!(r["generator_sends_blocked"].as_u64().is_some(), "{r}");
}

/// `loadtest`'s bounds are checked before anything starts.
#[test]
fn loadtest_refuses_bad_arguments() {
    assert_clean_error(&fesarm(&["loadtest", "--sessions", "0"]), &["--sessions"]);
    assert_clean_error(
        &fesarm(&["loadtest", "--duration-s", "0"]),
        &["--duration-s"],
    );
    // 100 streams do not fit on 2 connections of 32 streams each.
    assert_clean_error(
        &fesarm(&["loadtest", "--sessions", "100", "--connections", "2"]),
        &["--connections", "at least 4"],
    );
}

/// Streams sharing one HTTP/2 connection, as behind the gateway, all get their updates.
#[test]
fn loadtest_streams_share_a_connection() {
    let out = fesarm(&[
        "loadtest",
        "--sessions",
        "3",
        "--duration-s",
        "1",
        "--connections",
        "1",
        "--json",
    ]);
    assert_success(&out);
    let r: serde_json::Value = serde_json::from_slice(&out.stdout).expect("JSON report");
    assert_eq!(r["errors"], 0, "{r}");
    assert_eq!(r["connections"], 1, "{r}");
    assert!(r["updates"].as_u64().is_some_and(|u| u > 0), "{r}");
}
