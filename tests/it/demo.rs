//! `fesarm demo` through the real binary (issue 5's acceptance on the demo's virtual
//! patient): the JSON it writes, the plots, and the comparison with the baselines.

use serde_json::Value;
use std::process::Command;

const BIN: &str = env!("CARGO_BIN_EXE_fesarm");

/// A fresh directory, removed when the test ends (a demo's output is 65 MB).
fn temp_dir(tag: &str) -> crate::service_common::TempDir {
    crate::service_common::TempDir::new(tag)
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    let n = v.len();
    assert!(n > 0);
    if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

/// `fesarm demo --json` with `args` into `dir`; its JSON.
fn run_demo(dir: &std::path::Path, args: &[&str]) -> Value {
    let out = Command::new(BIN)
        .args(["demo", "--json"])
        .args(args)
        .arg("--out")
        .arg(dir)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap()
}

/// The demo's bar over all sessions' trials: EMG-influenced median final error ≤ 3 cm
/// and at least twice better than EMG-triggered.
fn assert_meets_the_bar(sessions: &[Value], run: &str) {
    let ours = median(finals(sessions, "emg_influenced"));
    let triggered = median(finals(sessions, "emg_triggered"));
    eprintln!(
        "{run}: median final error over all sessions: EMG-influenced {:.1} mm, EMG-triggered {:.1} mm",
        ours * 1e3,
        triggered * 1e3
    );
    assert!(
        ours <= 0.03,
        "{run}: EMG-influenced median {:.1} mm",
        ours * 1e3
    );
    assert!(
        triggered >= 2.0 * ours,
        "{run}: EMG-triggered {:.1} mm is not twice {:.1} mm",
        triggered * 1e3,
        ours * 1e3
    );
}

/// Every trial's final error of one controller, over all sessions.
fn finals(sessions: &[Value], controller: &str) -> Vec<f64> {
    sessions
        .iter()
        .flat_map(|s| {
            s["controllers"][controller]["trials"]
                .as_array()
                .unwrap()
                .iter()
                .map(|t| t["final_error_m"].as_f64().unwrap())
                .collect::<Vec<_>>()
        })
        .collect()
}

#[test]
fn demo_meets_the_acceptance_and_writes_its_plots() {
    let dir = temp_dir("demo");
    let v = run_demo(&dir, &[]);
    let sessions = v["sessions"].as_array().unwrap();
    assert_eq!(sessions.len(), 5);
    eprintln!("wall {:.1} s", v["wall_s"].as_f64().unwrap());
    for (k, s) in sessions.iter().enumerate() {
        assert_eq!(s["index"], k + 1);
        assert!(s["ident_version"].as_u64().is_some());
        let expected = if k == 0 { "full" } else { "reduced" };
        // A later session may fall back to the full protocol; it says why.
        let protocol = s["protocol"].as_str().unwrap();
        assert!(protocol == expected || protocol == "full", "{protocol}");
        assert!(!s["protocol_reason"].as_str().unwrap().is_empty());
        for c in ["emg_influenced", "emg_triggered", "open_loop"] {
            let r = &s["controllers"][c];
            for key in [
                "median_final_error_m",
                "success_rate",
                "stimulation_charge",
                "voluntary_share",
            ] {
                assert!(
                    r[key].as_f64().is_some_and(f64::is_finite),
                    "{c}.{key}: {r}"
                );
            }
            assert_eq!(r["trials"].as_array().unwrap().len(), 15, "5 starts × 3");
        }
        let line = |c: &str| {
            let r = &s["controllers"][c];
            format!(
                "{c} {:.1} mm {:.0} % {:.1} mC share {:.2}",
                1e3 * r["median_final_error_m"].as_f64().unwrap(),
                100.0 * r["success_rate"].as_f64().unwrap(),
                r["stimulation_charge"].as_f64().unwrap(),
                r["voluntary_share"].as_f64().unwrap()
            )
        };
        eprintln!(
            "session {} ({protocol}): {} | {} | {}",
            k + 1,
            line("emg_influenced"),
            line("emg_triggered"),
            line("open_loop")
        );
    }
    assert_meets_the_bar(sessions, "default profile");
    check_logged_commands(&v, &dir);
    for name in ["wrist_paths.svg", "error_over_time.svg", "sessions.svg"] {
        let text = std::fs::read_to_string(dir.join(name)).unwrap();
        assert!(text.contains("<svg") && text.contains("</svg>"), "{name}");
        assert!(
            text.contains("<polyline") || text.contains("<path"),
            "{name}"
        );
    }
}

/// Every command the demo logged (`commands.csv`) is within the patient's limits and
/// the limiter's slew, and the charge each trial reports is the charge of its logged
/// commands (issue 19: the figures come from what a stimulator would have received).
fn check_logged_commands(v: &Value, dir: &std::path::Path) {
    let limits = &v["limits"];
    let max_current = limits["max_current_ma"].as_f64().unwrap();
    let max_width = limits["max_pulse_width_us"].as_f64().unwrap();
    let max_step = limits["max_pulse_width_step_us"].as_f64().unwrap();
    let (min_hz, max_hz) = (
        limits["min_frequency_hz"].as_f64().unwrap(),
        limits["max_frequency_hz"].as_f64().unwrap(),
    );
    let update_s = 1.0 / v["update_hz"].as_f64().unwrap();
    let text = std::fs::read_to_string(dir.join("commands.csv")).unwrap();
    let mut lines = text.lines();
    assert_eq!(
        lines.next(),
        Some("session,controller,trial,update,channel,current_ma,pulse_width_us,frequency_hz,t_s")
    );
    // (session, controller, trial) → charge (mC); (…, channel) → last width.
    let mut charge = std::collections::BTreeMap::<(u64, String, u64), f64>::new();
    let mut last = std::collections::HashMap::<(u64, String, u64, u64), (u64, f64)>::new();
    let mut rows = 0usize;
    let mut on = 0usize;
    for line in lines {
        let f: Vec<&str> = line.split(',').collect();
        assert_eq!(f.len(), 9, "{line}");
        let (session, controller): (u64, String) = (f[0].parse().unwrap(), f[1].to_string());
        let (trial, update, channel): (u64, u64, u64) = (
            f[2].parse().unwrap(),
            f[3].parse().unwrap(),
            f[4].parse().unwrap(),
        );
        let (current, width, hz): (f64, f64, f64) = (
            f[5].parse().unwrap(),
            f[6].parse().unwrap(),
            f[7].parse().unwrap(),
        );
        rows += 1;
        assert!(
            current <= max_current + 1e-9,
            "current {current} mA: {line}"
        );
        assert!(width <= max_width + 1e-9, "width {width} µs: {line}");
        if current > 0.0 && width > 0.0 {
            on += 1;
            assert!((min_hz..=max_hz).contains(&hz), "rate {hz} Hz: {line}");
        }
        let key = (session, controller.clone(), trial, channel);
        let previous = match last.get(&key) {
            Some(&(u, w)) => {
                assert_eq!(u + 1, update, "updates out of order: {line}");
                w
            }
            None => {
                assert_eq!(update, 0, "a trial starts at update 0: {line}");
                0.0
            }
        };
        // Off (zero current) is always allowed; any other width moves by at most the
        // slew, up or down.
        assert!(
            current == 0.0 || (width - previous).abs() <= max_step + 1e-9,
            "width moved {previous} → {width} µs in one update: {line}"
        );
        last.insert(key, (update, width));
        *charge.entry((session, controller, trial)).or_default() +=
            current * width * 1e-3 * hz * update_s * 1e-3;
    }
    assert!(rows > 10_000 && on > 1000, "{rows} commands, {on} on");
    for s in v["sessions"].as_array().unwrap() {
        let session = s["index"].as_u64().unwrap();
        for c in ["emg_influenced", "emg_triggered", "open_loop"] {
            for (k, t) in s["controllers"][c]["trials"]
                .as_array()
                .unwrap()
                .iter()
                .enumerate()
            {
                let logged = charge
                    .get(&(session, c.to_string(), k as u64))
                    .copied()
                    .unwrap_or(0.0);
                let reported = t["stimulation_charge_mc"].as_f64().unwrap();
                assert!(
                    (logged - reported).abs() <= 1e-6 * reported.max(1.0),
                    "session {session} {c} trial {k}: {reported} mC reported, {logged} mC logged"
                );
            }
        }
    }
    eprintln!("{rows} logged commands ({on} on) within the limits and the slew");
}

/// The bar holds for other patients too: two more seeds (profile and starts).
#[test]
fn demo_meets_its_bar_on_other_seeds() {
    for seed in [7u64, 23] {
        let dir = temp_dir(&format!("demo-seed-{seed}"));
        let v = run_demo(&dir, &["--seed", &seed.to_string()]);
        let sessions = v["sessions"].as_array().unwrap();
        assert_meets_the_bar(sessions, &format!("seed {seed}"));
        check_logged_commands(&v, &dir);
    }
}

#[test]
fn demo_refuses_a_bad_profile() {
    let dir = temp_dir("demo-bad");
    let profile = dir.join("profile.json");
    let text = fesarm::physio::PatientProfile::default()
        .to_json()
        .replacen("\"strength\": 0.5", "\"strength\": 7.5", 1);
    assert!(
        text.contains("7.5"),
        "the profile changed its layout: {text}"
    );
    std::fs::write(&profile, text).unwrap();
    let out = Command::new(BIN)
        .args(["demo", "--profile"])
        .arg(&profile)
        .arg("--out")
        .arg(&*dir)
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("strength"), "{err}");
    std::fs::write(&profile, "{not json").unwrap();
    let out = Command::new(BIN)
        .args(["demo", "--profile"])
        .arg(&profile)
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("profile.json"));
}

/// An unknown or repeated stimulation group is a usage error naming it, before any work.
#[test]
fn demo_refuses_a_bad_stimulation_set_up() {
    let dir = temp_dir("demo-bad-stim");
    for (stim, named) in [
        ("triceps,no_such_muscle", "no_such_muscle"),
        ("thesis,triceps", "triceps` is named twice"),
    ] {
        let out = Command::new(BIN)
            .args(["demo", "--stim", stim, "--out"])
            .arg(&*dir)
            .output()
            .unwrap();
        assert!(!out.status.success(), "--stim {stim}");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains(named), "--stim {stim}: {err}");
    }
}
