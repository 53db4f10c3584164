//! `fesarm identify` and `fesarm predict`.

use super::io::{self, CliError};
use crate::ident::gp::FitOptions;
use crate::ident::identify::{self, IdentSettings, Identified};
use crate::ident::targets::GridSpec;
use std::path::Path;
use std::time::Instant;

/// A progress bar on stderr, hidden when the output is JSON.
pub fn progress_bar(what: &str, unit: &str, hidden: bool) -> indicatif::ProgressBar {
    let bar = indicatif::ProgressBar::new(0);
    if hidden {
        bar.set_draw_target(indicatif::ProgressDrawTarget::hidden());
    }
    bar.set_style(
        indicatif::ProgressStyle::with_template(&format!(
            "{{msg}} [{{bar:40}}] {{pos}}/{{len}} {unit} ({{elapsed}})"
        ))
        .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    bar.set_message(what.to_string());
    bar
}

pub fn identify(
    model_spec: &str,
    groups: &[String],
    targets: Option<usize>,
    settings_file: Option<&Path>,
    out: &Path,
    json: bool,
) -> Result<(), CliError> {
    let mut settings = match settings_file {
        Some(path) => IdentSettings::from_json_overrides(&io::read_text(path)?)
            .map_err(|e| CliError::Usage(format!("--settings {}: {e}", path.display())))?,
        None => IdentSettings::default(),
    };
    if let Some(targets) = targets {
        if targets == 0 || targets > 100_000 {
            return Err(CliError::Usage(format!(
                "--targets {targets}: between 1 and 100000"
            )));
        }
        settings.grid.counts = GridSpec::with_total(targets).counts;
    }
    io::check_writable(out)?;
    let plant = super::load_plant(model_spec)?;
    let groups = identify::stim_groups(plant.model(), groups)?;
    let bar = progress_bar("PI protocol", "targets", json);
    let t0 = Instant::now();
    let data = identify::collect(&plant, &settings, &groups, &|done, total| {
        bar.set_length(total as u64);
        bar.set_position(done as u64);
    })?;
    bar.finish_and_clear();
    let protocol_wall_s = t0.elapsed().as_secs_f64();
    let t1 = Instant::now();
    let id = identify::fit(
        plant.model(),
        &settings,
        &groups,
        data,
        &FitOptions::default(),
        None,
    )?;
    let gp_fit_wall_s = t1.elapsed().as_secs_f64();
    io::write_atomic(out, id.to_json().as_bytes())?;
    if json {
        let models: serde_json::Map<String, serde_json::Value> = id
            .validation
            .iter()
            .map(|(k, v)| {
                let passive = k == "passive";
                (
                    k.clone(),
                    serde_json::json!({
                        "of_largest_torque": v.of_largest_torque,
                        "meets_bar": v.meets_bar(passive),
                        "semiparametric": v.semiparametric,
                        "parametric": v.parametric,
                        "gp": v.gp,
                    }),
                )
            })
            .collect();
        let outj = serde_json::json!({
            "protocol_wall_s": protocol_wall_s,
            "gp_fit_wall_s": gp_fit_wall_s,
            "targets_used": id.targets_used,
            "targets_flagged": id.targets_flagged,
            "models": models,
        });
        println!(
            "{}",
            serde_json::to_string_pretty(&outj).unwrap_or_default()
        );
    } else {
        println!(
            "identified {} on {} targets ({} flagged): protocol {protocol_wall_s:.1} s, GP fits {gp_fit_wall_s:.2} s",
            id.model_name, id.targets_used, id.targets_flagged
        );
        println!(
            "held-out error on {} targets: RMS error / largest observed torque (the bar: \
             p ≤ {:.0} %, each R_j ≤ {:.0} %), and RMS error / RMS torque per variant:",
            id.data.held_out.len(),
            identify::PASSIVE_BAR * 100.0,
            identify::MUSCLE_BAR * 100.0
        );
        println!(
            "{:<22} {:>10} {:>5} {:>15} {:>11} {:>8}",
            "model", "of largest", "bar", "semiparametric", "parametric", "GP"
        );
        for (k, v) in &id.validation {
            println!(
                "{k:<22} {:>9.1}% {:>5} {:>14.1}% {:>10.1}% {:>7.1}%",
                100.0 * v.of_largest_torque.unwrap_or(f64::NAN),
                if v.meets_bar(k == "passive") {
                    "met"
                } else {
                    "above"
                },
                100.0 * v.semiparametric,
                100.0 * v.parametric,
                100.0 * v.gp
            );
        }
        println!("wrote {}", out.display());
    }
    Ok(())
}

pub fn predict(ident: &Path, q_rad: &[f64]) -> Result<(), CliError> {
    let q: [f64; 5] = q_rad
        .try_into()
        .map_err(|_| CliError::Usage(format!("--q-rad needs 5 angles, got {}", q_rad.len())))?;
    if let Some(i) = q.iter().position(|v| !v.is_finite()) {
        return Err(CliError::Usage(format!("--q-rad[{i}] is not finite")));
    }
    // An angle beyond a whole turn is a typo (degrees, say); far enough out the GP's
    // squared distances overflow and every prediction is NaN.
    if let Some(i) = q.iter().position(|v| v.abs() > std::f64::consts::TAU) {
        return Err(CliError::Usage(format!(
            "--q-rad[{i}] = {} is outside [−2π, 2π] rad",
            q[i]
        )));
    }
    let id = Identified::from_json(&io::read_text(ident)?)?;
    let (passive, muscles) = id.torque_models()?;
    println!(
        "{:<22} {:>28} {:>28} {:>28} {:>28}",
        "model (N·m ± sd)", "τ plane", "τ elevation", "τ rotation", "τ elbow"
    );
    let row = |name: &str, m: &crate::ident::gp::TorqueModel| {
        let (mean, var) = m.predict(&q);
        print!("{name:<22}");
        for k in 0..4 {
            print!(
                " {:>28}",
                format!("{:.3} ± {:.3}", mean[k], var[k].max(0.0).sqrt())
            );
        }
        println!();
    };
    row("passive p(q)", &passive);
    for (g, m) in id.groups.iter().zip(&muscles) {
        row(&format!("R {}", g.name), m);
    }
    Ok(())
}
