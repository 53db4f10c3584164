//! `fesarm control feasibility` and `fesarm control reach`.

use super::io::{self, CliError};
use crate::control::ArmKnowledge;
use crate::control::feasibility::{FeasibilityMap, FeasibilitySettings, build_map};
use crate::control::follower::{FollowerSettings, random_starts, reach, summarise};
use crate::ident::identify::Identified;
use clap::Subcommand;
use rayon::prelude::*;
use std::path::{Path, PathBuf};
use std::time::Instant;

#[derive(Debug, Subcommand)]
pub enum ControlCommand {
    /// Map the wrist positions the static controller holds (thesis §6.1).
    Feasibility {
        #[arg(long, default_value = "default")]
        model: String,
        #[arg(long)]
        ident: PathBuf,
        /// Grid points per axis, x,y,z (960 = 12,10,8).
        #[arg(long, value_delimiter = ',', default_value = "12,10,8")]
        counts: Vec<usize>,
        /// Largest held wrist error of a feasible point (m).
        #[arg(long, default_value_t = 0.02)]
        tolerance_m: f64,
        #[arg(long)]
        out: PathBuf,
        #[arg(long)]
        json: bool,
    },
    /// Quasi-static reaches along feasible points (thesis §6.2).
    Reach {
        #[arg(long, default_value = "default")]
        model: String,
        #[arg(long)]
        ident: PathBuf,
        #[arg(long)]
        feasibility: PathBuf,
        /// `x,y,z` (m; snapped to the nearest feasible point) or `random:N:SEED`.
        #[arg(long, allow_hyphen_values = true)]
        from: String,
        /// Target `x,y,z` (m).
        #[arg(long, allow_hyphen_values = true)]
        to: String,
        /// Random starts are at least this far from the target (m).
        #[arg(long, default_value_t = 0.0)]
        min_distance_m: f64,
        /// Stimulation update rate (Hz).
        #[arg(long, default_value_t = 30.0)]
        update_hz: f64,
        /// Write every reach (waypoints, and the wrist, excitation and commands at each
        /// update) as JSON to this file.
        #[arg(long)]
        out: Option<PathBuf>,
        #[arg(long)]
        json: bool,
    },
}

fn parse_xyz(field: &str, text: &str) -> Result<[f64; 3], CliError> {
    let v: Vec<f64> = text
        .split(',')
        .map(|s| s.trim().parse::<f64>())
        .collect::<Result<_, _>>()
        .map_err(|e| CliError::Usage(format!("--{field} `{text}`: {e}")))?;
    match v.as_slice() {
        [x, y, z] if v.iter().all(|c| c.is_finite()) => Ok([*x, *y, *z]),
        _ => Err(CliError::Usage(format!(
            "--{field} `{text}`: needs three finite numbers x,y,z (m)"
        ))),
    }
}

fn load(model: &str, ident: &Path) -> Result<(crate::sim::Plant, Identified), CliError> {
    let plant = super::load_plant(model)?;
    let id = Identified::from_json(&io::read_text(ident)?)?;
    id.check_model(plant.model())?;
    Ok((plant, id))
}

pub fn run(cmd: ControlCommand) -> Result<(), CliError> {
    match cmd {
        ControlCommand::Feasibility {
            model,
            ident,
            counts,
            tolerance_m,
            out,
            json,
        } => {
            io::check_writable(&out)?;
            let (plant, id) = load(&model, &ident)?;
            let knowledge = ArmKnowledge::new(&id, &plant)?;
            let [cx, cy, cz] = counts[..] else {
                return Err(CliError::Usage("--counts needs three numbers x,y,z".into()));
            };
            let mut settings = FeasibilitySettings {
                tolerance_m,
                ..FeasibilitySettings::default()
            };
            settings.grid.counts = [cx, cy, cz];
            let bar = super::ident::progress_bar("static holds", "points", json);
            let t0 = Instant::now();
            let map = build_map(&plant, &id, &knowledge, &settings, &|done, total| {
                bar.set_length(total as u64);
                bar.set_position(done as u64);
            })?;
            bar.finish_and_clear();
            let wall_s = t0.elapsed().as_secs_f64();
            io::write_atomic(&out, map.to_json().as_bytes())?;
            let feasible = map.feasible().count();
            if json {
                let j = serde_json::json!({
                    "wall_s": wall_s,
                    "points": map.points.len(),
                    "feasible": feasible,
                });
                println!("{}", serde_json::to_string_pretty(&j).unwrap_or_default());
            } else {
                println!(
                    "{feasible} of {} points feasible (tolerance {:.0} mm) in {wall_s:.1} s; wrote {}",
                    map.points.len(),
                    tolerance_m * 1e3,
                    out.display()
                );
            }
            Ok(())
        }
        ControlCommand::Reach {
            model,
            ident,
            feasibility,
            from,
            to,
            min_distance_m,
            update_hz,
            out,
            json,
        } => {
            if let Some(out) = &out {
                io::check_writable(out)?;
            }
            let (plant, id) = load(&model, &ident)?;
            let knowledge = ArmKnowledge::new(&id, &plant)?;
            let map = FeasibilityMap::from_json(&io::read_text(&feasibility)?)?;
            map.check(&knowledge)?;
            let target = parse_xyz("to", &to)?;
            let starts: Vec<usize> = if let Some(spec) = from.strip_prefix("random:") {
                let parts: Vec<&str> = spec.split(':').collect();
                let (Some(n), Some(seed)) = (
                    parts.first().and_then(|s| s.parse::<usize>().ok()),
                    parts.get(1).and_then(|s| s.parse::<u64>().ok()),
                ) else {
                    return Err(CliError::Usage(format!(
                        "--from `{from}`: expected random:N:SEED"
                    )));
                };
                if n == 0 || n > 10_000 || parts.len() != 2 {
                    return Err(CliError::Usage(format!(
                        "--from `{from}`: expected random:N:SEED with 1 ≤ N ≤ 10000"
                    )));
                }
                random_starts(
                    &map,
                    target,
                    min_distance_m,
                    n,
                    seed,
                    &FollowerSettings::default().path,
                )?
            } else {
                let p = parse_xyz("from", &from)?;
                let (indices, set) = map.feasible_set()?;
                let (k, _) = set.nearest(p).map_err(crate::control::ControlError::from)?;
                let i = indices[k];
                vec![i]
            };
            let mut settings = FollowerSettings::default();
            settings.loop_settings.update_hz = update_hz;
            let results = starts
                .par_iter()
                .map(|&s| reach(&plant, &knowledge, &map, s, target, &settings))
                .collect::<Result<Vec<_>, _>>()?;
            let summary = summarise(&results, &knowledge.group_names);
            if let Some(out) = &out {
                let text = serde_json::to_string(&results)
                    .map_err(|e| CliError::Usage(format!("--out: {e}")))?;
                io::write_atomic(out, text.as_bytes())?;
            }
            if json {
                println!(
                    "{}",
                    serde_json::to_string_pretty(&summary).unwrap_or_default()
                );
            } else {
                println!(
                    "trial  start (m)                 final error  path RMS  time to target  success"
                );
                for (i, r) in results.iter().enumerate() {
                    println!(
                        "{:>5}  [{:+.3}, {:+.3}, {:+.3}]  {:>8.1} mm  {:>5.1} mm  {:>14}  {}",
                        i,
                        r.start_m[0],
                        r.start_m[1],
                        r.start_m[2],
                        r.final_error_m * 1e3,
                        r.path_rms_error_m * 1e3,
                        r.time_to_target_s
                            .map_or("-".into(), |t| format!("{t:.2} s")),
                        if r.success { "yes" } else { "no" }
                    );
                    if let Some(f) = &r.fault {
                        println!("       fault: {f}");
                    }
                }
                println!(
                    "median final error {:.1} mm, median path RMS {:.1} mm, success {:.0} %",
                    summary.median_final_error_m * 1e3,
                    summary.path_rms_error_m * 1e3,
                    summary.success_rate * 100.0
                );
                println!(
                    "stimulation ∫u dt (s): {}",
                    summary
                        .stimulation
                        .iter()
                        .map(|(k, v)| format!("{k} {v:.2}"))
                        .collect::<Vec<_>>()
                        .join(", ")
                );
            }
            Ok(())
        }
    }
}
