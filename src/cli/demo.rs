//! `fesarm demo`: the README's main job. A virtual stroke patient on the embedded default
//! arm goes through a course of treatment sessions ([`crate::control::rehab`]); the
//! EMG-influenced controller is compared with the EMG-triggered and open-loop baselines.
//! Prints a table, writes SVG plots ([`super::plots`]) and, with `--json`, the numbers.

use super::ident::progress_bar;
use super::io::{self, CliError};
use crate::control::rehab::{CONTROLLERS, RehabReport, RehabSettings, Stage, run_course};
use crate::model::default_arm::default_model;
use crate::physio::PatientProfile;
use std::path::PathBuf;
use std::sync::Mutex;
use std::time::Instant;

pub struct DemoOptions {
    pub json: bool,
    pub out: PathBuf,
    pub seed: Option<u64>,
    pub profile: Option<PathBuf>,
    /// The stimulated groups ([`crate::ident::identify::stim_groups`]).
    pub stim: Vec<String>,
}

pub fn demo(options: &DemoOptions) -> Result<(), CliError> {
    let started = Instant::now();
    let model = default_model();
    let mut profile = match &options.profile {
        Some(path) => PatientProfile::from_json(&io::read_text(path)?)
            .map_err(|e| CliError::Usage(format!("{}: {e}", path.display())))?,
        None => PatientProfile::default(),
    };
    profile
        .validate_for(&model)
        .map_err(|e| CliError::Usage(format!("profile: {e}")))?;
    let mut settings = RehabSettings {
        stim: options.stim.clone(),
        ..RehabSettings::default()
    };
    if let Some(seed) = options.seed {
        profile.seed = seed;
        settings.seed = seed;
    }
    std::fs::create_dir_all(&options.out).map_err(|source| CliError::Io {
        path: options.out.display().to_string(),
        source,
    })?;
    let bar = Mutex::new(progress_bar("", "", options.json));
    let last_stage = Mutex::new(None);
    let progress = |stage: Stage, done: usize, total: usize| {
        let (Ok(bar), Ok(mut last)) = (bar.lock(), last_stage.lock()) else {
            return;
        };
        if *last != Some(stage) {
            *last = Some(stage);
            bar.reset();
            bar.set_message(stage_label(stage));
        }
        bar.set_length(total as u64);
        bar.set_position(done as u64);
    };
    let report = run_course(&model, &profile, &settings, &progress)?;
    if let Ok(bar) = bar.lock() {
        bar.finish_and_clear();
    }
    let plots = super::plots::write_all(&report, &options.out)?;
    let commands = write_commands(&report, &options.out)?;
    let wall_s = started.elapsed().as_secs_f64();
    if options.json {
        let value = serde_json::json!({
            "wall_s": wall_s,
            "model": model.name,
            "profile_seed": profile.seed,
            "target_m": report.target_m,
            "starts_m": report.starts_m,
            "plots": plots.iter().map(|p| p.display().to_string()).collect::<Vec<_>>(),
            "commands_csv": commands.display().to_string(),
            "limits": report.limits,
            "update_hz": settings.follower.loop_settings.update_hz,
            "sessions": report.sessions,
        });
        let text = serde_json::to_string_pretty(&value)
            .map_err(|e| CliError::Usage(format!("JSON: {e}")))?;
        println!("{text}");
    } else {
        print_table(&report, wall_s, &plots);
    }
    Ok(())
}

/// Every command the limiter passed in every trial, one row per update and channel
/// (`commands.csv` in `out`): what a stimulator would have received.
fn write_commands(report: &RehabReport, out: &std::path::Path) -> Result<PathBuf, CliError> {
    use std::fmt::Write as _;
    let mut text = String::from(
        "session,controller,trial,update,channel,current_ma,pulse_width_us,frequency_hz,t_s\n",
    );
    for s in &report.sessions {
        for name in CONTROLLERS {
            let Some(c) = s.controllers.get(name) else {
                continue;
            };
            for (trial, t) in c.trials.iter().enumerate() {
                for (update, commands) in t.commands.iter().enumerate() {
                    for c in commands {
                        // Writing to a String cannot fail.
                        writeln!(
                            text,
                            "{},{name},{trial},{update},{},{},{},{},{}",
                            s.index,
                            c.channel,
                            c.current_ma,
                            c.pulse_width_us,
                            c.frequency_hz,
                            c.t_s
                        )
                        .ok();
                    }
                }
            }
        }
    }
    let path = out.join("commands.csv");
    io::write_atomic(&path, text.as_bytes())?;
    Ok(path)
}

fn stage_label(stage: Stage) -> String {
    match stage {
        Stage::HealthyIdentification => "identifying the unimpaired arm".into(),
        Stage::Identification { session } => format!("session {session}: identification"),
        Stage::FeasibilityMap { session } => format!("session {session}: feasibility map"),
        Stage::Trials { session } => format!("session {session}: reaches"),
    }
}

fn print_table(report: &RehabReport, wall_s: f64, plots: &[PathBuf]) {
    let t = report.target_m;
    println!(
        "fesarm demo: a virtual stroke patient on the default arm, {} sessions, target [{:+.3}, {:+.3}, {:+.3}] m from {} starts",
        report.sessions.len(),
        t[0],
        t[1],
        t[2],
        report.starts_m.len()
    );
    println!(
        "{:>7} {:>8} {:>9} {:>8} {:<15} {:>10} {:>8} {:>10} {:>9}",
        "session",
        "capacity",
        "protocol",
        "ident",
        "controller",
        "median mm",
        "success",
        "charge mC",
        "vol share"
    );
    for s in &report.sessions {
        for (k, name) in CONTROLLERS.iter().enumerate() {
            let Some(c) = s.controllers.get(*name) else {
                continue;
            };
            let (session, capacity, protocol, ident) = if k == 0 {
                (
                    s.index.to_string(),
                    format!("{:.2}", s.mean_capacity),
                    s.protocol.clone(),
                    format!("{:.1} %", 100.0 * s.ident_error),
                )
            } else {
                Default::default()
            };
            println!(
                "{:>7} {:>8} {:>9} {:>8} {:<15} {:>10.1} {:>7.0}% {:>10.1} {:>9.2}",
                session,
                capacity,
                protocol,
                ident,
                name,
                1e3 * c.median_final_error_m,
                100.0 * c.success_rate,
                c.stimulation_charge,
                c.voluntary_share
            );
        }
    }
    for p in plots {
        println!("wrote {}", p.display());
    }
    println!("done in {wall_s:.1} s");
}
