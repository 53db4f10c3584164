//! Issue 19's seam: every path that stimulates runs `control::TreatmentLoop`. The type
//! system shows it for the service's engine (`Engine::treatment_loop`); a scan of the
//! sources shows that nothing else can make a command, since only the loop builds a
//! `SafetyLimiter` or calls `Recruitment::commands`, and that the demo, the reaching
//! runs, the feasibility map and `bench control` reach the loop.

use fesarm::control::TreatmentLoop;
use fesarm::service::engine::Engine;
use std::path::{Path, PathBuf};

/// The compile-time half: the service's engine holds a `TreatmentLoop`.
#[allow(dead_code)]
fn engine_runs_the_loop<'a>(engine: &'a Engine<'a>) -> &'a TreatmentLoop<'a> {
    engine.treatment_loop()
}

fn sources(dir: &Path, out: &mut Vec<PathBuf>) {
    for entry in std::fs::read_dir(dir).expect("src readable") {
        let path = entry.expect("dir entry").path();
        if path.is_dir() {
            sources(&path, out);
        } else if path.extension().is_some_and(|e| e == "rs") {
            out.push(path);
        }
    }
}

/// The files under `src/` whose code (comments dropped) contains `needle`.
fn files_with(needle: &str) -> Vec<String> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let mut files = Vec::new();
    sources(&root.join("src"), &mut files);
    let mut hits: Vec<String> = files
        .iter()
        .filter(|p| {
            let text = std::fs::read_to_string(p).expect("source readable");
            text.lines()
                .map(|l| l.split("//").next().unwrap_or(""))
                .any(|code| code.contains(needle))
        })
        .map(|p| {
            p.strip_prefix(root)
                .unwrap_or(p)
                .to_string_lossy()
                .replace('\\', "/")
        })
        .collect();
    hits.sort();
    hits
}

#[test]
fn only_the_treatment_loop_makes_commands() {
    let outside_stim = |needle: &str| -> Vec<String> {
        files_with(needle)
            .into_iter()
            .filter(|f| !f.starts_with("src/stim/"))
            .collect()
    };
    assert_eq!(
        outside_stim("SafetyLimiter::new"),
        ["src/control/treatment.rs"]
    );
    assert_eq!(
        outside_stim("recruitment.commands("),
        ["src/control/treatment.rs"]
    );
    assert_eq!(outside_stim(".limit_all("), ["src/control/treatment.rs"]);
}

#[test]
fn every_stimulating_path_reaches_the_loop() {
    let loop_users = files_with("TreatmentLoop::");
    for f in [
        "src/control/follower.rs",
        "src/control/feasibility.rs",
        "src/service/engine.rs",
    ] {
        assert!(
            loop_users.iter().any(|b| b == f),
            "{f} builds no TreatmentLoop: {loop_users:?}"
        );
    }
    // The demo's trials are reaches through the loop; the bench times the service engine.
    assert!(
        files_with("reach_with(")
            .iter()
            .any(|f| f == "src/control/rehab.rs")
    );
    assert!(
        files_with("Engine::new(")
            .iter()
            .any(|f| f == "src/cli/bench.rs")
    );
}
