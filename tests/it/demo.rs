//! `fesarm demo` through the real binary (issue 5's acceptance on the demo's virtual
//! patient): the JSON it writes, the plots, and the comparison with the baselines.

use serde_json::Value;
use std::path::PathBuf;
use std::process::Command;

const BIN: &str = env!("CARGO_BIN_EXE_fesarm");

fn temp_dir(tag: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("fesarm-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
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
    let out = Command::new(BIN)
        .args(["demo", "--json", "--out"])
        .arg(&dir)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: Value = serde_json::from_slice(&out.stdout).unwrap();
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
    let ours = median(finals(sessions, "emg_influenced"));
    let triggered = median(finals(sessions, "emg_triggered"));
    eprintln!(
        "median final error over all sessions: EMG-influenced {:.1} mm, EMG-triggered {:.1} mm",
        ours * 1e3,
        triggered * 1e3
    );
    assert!(ours <= 0.03, "EMG-influenced median {:.1} mm", ours * 1e3);
    assert!(
        triggered >= 2.0 * ours,
        "EMG-triggered {:.1} mm is not twice {:.1} mm",
        triggered * 1e3,
        ours * 1e3
    );
    for name in ["wrist_paths.svg", "error_over_time.svg", "sessions.svg"] {
        let text = std::fs::read_to_string(dir.join(name)).unwrap();
        assert!(text.contains("<svg") && text.contains("</svg>"), "{name}");
        assert!(
            text.contains("<polyline") || text.contains("<path"),
            "{name}"
        );
    }
    let _ = std::fs::remove_dir_all(&dir);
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
        .arg(&dir)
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
    let _ = std::fs::remove_dir_all(&dir);
}
