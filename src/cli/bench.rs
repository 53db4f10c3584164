//! `fesarm bench …`: speed and memory figures, each with a baseline measured in the same
//! run on the same machine.

use super::io::CliError;
use crate::sim::{Loads, Stepper};
use clap::Subcommand;
use std::time::Instant;

#[derive(Debug, Subcommand)]
pub enum BenchCommand {
    /// Median µs per Rosenbrock step from equilibrium with a time-varying excitation;
    /// the baseline is the same step solved by a dense LU of the full system.
    Step {
        #[arg(long, default_value = "default")]
        model: String,
        #[arg(long, default_value_t = 0.001)]
        h_s: f64,
        /// Timed steps (at least 2000).
        #[arg(long, default_value_t = 5000)]
        steps: usize,
        #[arg(long)]
        json: bool,
    },
    /// The identification protocol's wall time on all cores; the baseline is the same
    /// protocol on one thread.
    Ident {
        #[arg(long, default_value = "default")]
        model: String,
        /// Training targets (64: the thesis grid); the 27 held-out targets are not timed.
        #[arg(long, default_value_t = 64)]
        targets: usize,
        #[arg(long)]
        json: bool,
    },
    /// One stimulation update of the static controller (GP means of every model, the
    /// hand Jacobian, the PID and the BVLS solve), median µs over the identification's
    /// postures; the baseline is the Schearer lab's excitation step on the same R and τ_d
    /// (regularised normal equations, then clamping to [0, 1]).
    Control {
        #[arg(long, default_value = "default")]
        model: String,
        #[arg(long)]
        ident: std::path::PathBuf,
        #[arg(long)]
        json: bool,
    },
    /// GP fits of every model of an identification on one core (median of repeats), and
    /// the predicted means of all models at one configuration; the baseline fits
    /// independent hyperparameters per output (GPML-style).
    Gp {
        /// An identification file (`fesarm identify --out`), whose training data are refitted.
        #[arg(long)]
        ident: std::path::PathBuf,
        #[arg(long, default_value_t = 5)]
        repeats: usize,
        #[arg(long)]
        json: bool,
    },
}

pub fn run(cmd: BenchCommand) -> Result<(), CliError> {
    match cmd {
        BenchCommand::Step {
            model,
            h_s,
            steps,
            json,
        } => step(&model, h_s, steps, json),
        BenchCommand::Ident {
            model,
            targets,
            json,
        } => ident(&model, targets, json),
        BenchCommand::Gp {
            ident,
            repeats,
            json,
        } => gp(&ident, repeats, json),
        BenchCommand::Control { model, ident, json } => control(&model, &ident, json),
    }
}

fn control(model: &str, ident: &std::path::Path, json: bool) -> Result<(), CliError> {
    use crate::control::statics::goal_at;
    use crate::control::{ArmKnowledge, ControllerSettings, StaticController};
    use crate::ident::identify::Identified;
    use nalgebra::{DMatrix, DVector};
    let plant = super::load_plant(model)?;
    let id = Identified::from_json(&super::io::read_text(ident)?)?;
    let k = ArmKnowledge::new(&id, &plant)?;
    let postures: Vec<Vec<f64>> = id
        .data
        .training
        .iter()
        .filter(|s| s.flag.is_none() && s.q_rad.len() == plant.ndof())
        .map(|s| s.q_rad.clone())
        .collect();
    if postures.is_empty() {
        return Err(CliError::Usage(
            "the identification has no usable posture".into(),
        ));
    }
    let mut ctl = StaticController::new(&k, ControllerSettings::default())?;
    // The plant 5 mm off each posture's goal, so that the PID acts.
    let cases: Vec<(Vec<f64>, crate::control::Goal)> = postures
        .iter()
        .map(|q| {
            let goal = goal_at(&plant, q);
            let mut q_off = q.clone();
            q_off[plant.elbow_dof()] += 0.02;
            (q_off, goal)
        })
        .collect();
    let reps = 200;
    let mut per_update = Vec::new();
    let mut base = Vec::new();
    let m = k.ngroups();
    for _ in 0..reps {
        let t0 = Instant::now();
        for (q, goal) in &cases {
            std::hint::black_box(ctl.update(&plant, q, goal, 1.0 / 30.0)?);
        }
        per_update.push(t0.elapsed().as_secs_f64() * 1e6 / cases.len() as f64);
        // Baseline: the same R̂ and p̂, then (RᵀR + I) α = Rᵀτ and clamping.
        let t0 = Instant::now();
        for (_, goal) in &cases {
            let p = k.passive.predict_mean(&goal.config_rad);
            let r = DMatrix::from_fn(4, m, |row, g| {
                k.muscles[g].predict_mean(&goal.config_rad)[row]
            });
            let tau = DVector::from_column_slice(&p);
            let a = r.transpose() * &r + DMatrix::identity(m, m);
            let alpha = a
                .cholesky()
                .map(|c| c.solve(&(r.transpose() * tau)))
                .unwrap_or_else(|| DVector::zeros(m));
            std::hint::black_box(alpha.map(|v| v.clamp(0.0, 1.0)));
        }
        base.push(t0.elapsed().as_secs_f64() * 1e6 / cases.len() as f64);
    }
    let emg_us = emg_influenced_update(&plant, &k, &cases)?;
    let update_us = median(&mut per_update);
    let base_us = median(&mut base);
    report(
        json,
        serde_json::json!({
            "model": plant.model().name, "groups": m, "postures": cases.len(),
            "update_median_us": update_us, "clamped_baseline_median_us": base_us,
            "ratio_to_baseline": update_us / base_us,
            "emg_influenced_update_median_us": emg_us,
        }),
        format!(
            "one control update ({m} groups): {update_us:.1} µs median over {} postures; clamped normal-equations baseline {base_us:.1} µs ({:.2}×)\n\
             one EMG-influenced update (8 EMG channels of 2 kHz for 1/30 s, the control update, assist, {m} stimulator commands through the safety limiter): {emg_us:.1} µs median",
            cases.len(),
            update_us / base_us
        ),
    );
    Ok(())
}

/// Median µs of one EMG-influenced update (issue 5): processing 1/30 s of 8-channel
/// 2 kHz EMG with one pulse per channel, the static controller's update, the assist
/// layer, and one command per group through recruitment and the safety limiter.
fn emg_influenced_update(
    plant: &crate::sim::Plant,
    k: &crate::control::ArmKnowledge,
    cases: &[(Vec<f64>, crate::control::Goal)],
) -> Result<f64, CliError> {
    use crate::control::assist::{AssistSettings, assist};
    use crate::control::{ControllerSettings, StaticController};
    use crate::emg::{EmgProcessor, EmgSynthesizer, MvcCalibration, ProcessorConfig, Pulse};
    use crate::stim::{ChannelRecruitment, Recruitment, SafetyLimiter, SafetyLimits};
    const CHANNELS: usize = 8;
    const FS_HZ: f64 = 2000.0;
    let frames = (FS_HZ / 30.0).round() as usize;
    let m = k.ngroups();
    let emg_err = |e: crate::emg::EmgError| CliError::Usage(e.to_string());
    let stim_err = |e: crate::stim::StimError| CliError::Usage(e.to_string());
    let mut synth =
        EmgSynthesizer::new(Default::default(), FS_HZ, &[0.5; CHANNELS], 7).map_err(emg_err)?;
    let activation = vec![0.3; frames * CHANNELS];
    let mut emg = vec![0.0; frames * CHANNELS];
    synth
        .synthesize(&activation, &[], &mut emg)
        .map_err(emg_err)?;
    let mvc = MvcCalibration::new(vec![0.4; CHANNELS]).map_err(emg_err)?;
    let mut processor =
        EmgProcessor::new(ProcessorConfig::default(), FS_HZ, &mvc).map_err(emg_err)?;
    let pulses: Vec<Pulse> = (0..CHANNELS)
        .map(|channel| Pulse { channel, frame: 3 })
        .collect();
    let mut envelope = vec![0.0; emg.len()];
    let recruitment = Recruitment::new(vec![ChannelRecruitment::default(); m]).map_err(stim_err)?;
    let mut limiter = SafetyLimiter::new(SafetyLimits {
        channels: m,
        ..SafetyLimits::default()
    })
    .map_err(stim_err)?;
    let mut ctl = StaticController::new(k, ControllerSettings::default())?;
    let settings = AssistSettings::default();
    let u_max = vec![1.0; m];
    let mut times = Vec::new();
    let mut t_s = 0.0;
    for _ in 0..200 {
        let t0 = Instant::now();
        for (q, goal) in cases {
            processor
                .process(&emg, &pulses, &mut envelope)
                .map_err(emg_err)?;
            let last = &envelope[envelope.len() - CHANNELS..];
            let voluntary: Vec<f64> = (0..m)
                .map(|g| last.get(g).copied().unwrap_or(0.0))
                .collect();
            let up = ctl.update(plant, q, goal, 1.0 / 30.0)?;
            let a = assist(&settings, &up.u, &voluntary, &u_max)?;
            let commands = recruitment.commands(&a.u_fes, t_s).map_err(stim_err)?;
            std::hint::black_box(limiter.limit_all(&commands).map_err(stim_err)?);
            t_s += 1.0 / 30.0;
        }
        times.push(t0.elapsed().as_secs_f64() * 1e6 / cases.len() as f64);
    }
    Ok(median(&mut times))
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    if v.is_empty() {
        f64::NAN
    } else {
        v[v.len() / 2]
    }
}

/// Peak resident set size (MB), from /proc on Linux.
pub fn peak_rss_mb() -> Option<f64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb / 1024.0)
}

/// Excitation for step k: every element follows a slow sinusoid with its own phase.
fn excitation(k: usize, h_s: f64, u: &mut [f64]) {
    let t = k as f64 * h_s;
    for (i, v) in u.iter_mut().enumerate() {
        *v = 0.3 + 0.2 * (std::f64::consts::TAU * (0.5 * t) + i as f64 * 0.37).sin();
    }
}

fn step(model: &str, h_s: f64, steps: usize, json: bool) -> Result<(), CliError> {
    if steps < 2000 {
        return Err(CliError::Usage(format!(
            "--steps {steps}: at least 2000 are timed"
        )));
    }
    let plant = super::load_plant(model)?;
    let x0 = plant.passive_equilibrium(None)?.x;
    let loads = Loads::default();
    let mut u = vec![0.0; plant.nmus()];
    let mut stepper = Stepper::new(&plant, x0.clone(), h_s)?;
    let mut times = Vec::with_capacity(steps);
    for k in 0..steps {
        excitation(k, h_s, &mut u);
        let t0 = Instant::now();
        stepper.step(&plant, &u, &loads)?;
        times.push(t0.elapsed().as_secs_f64() * 1e6);
    }
    let median_us = median(&mut times);
    let p90_us = times[(times.len() * 9) / 10];
    let peak_mb = peak_rss_mb();

    // Baseline: the dense solve DAS3's MATLAB stepper does, on the same trajectory.
    let dense_steps = (steps / 10).max(200);
    let mut dense = Stepper::new(&plant, x0, h_s)?;
    let mut dtimes = Vec::with_capacity(dense_steps);
    for k in 0..dense_steps {
        excitation(k, h_s, &mut u);
        let t0 = Instant::now();
        dense.step_dense(&plant, &u, &loads)?;
        dtimes.push(t0.elapsed().as_secs_f64() * 1e6);
    }
    let dense_us = median(&mut dtimes);
    let realtime = h_s * 1e6 / median_us;
    if json {
        let out = serde_json::json!({
            "model": plant.model().name,
            "ndof": plant.ndof(),
            "nmus": plant.nmus(),
            "h_s": h_s,
            "steps": steps,
            "median_us": median_us,
            "p90_us": p90_us,
            "dense_baseline_median_us": dense_us,
            "speedup_vs_dense": dense_us / median_us,
            "realtime_factor": realtime,
            "peak_rss_mb": peak_mb,
        });
        println!("{}", serde_json::to_string_pretty(&out).unwrap_or_default());
    } else {
        println!(
            "model {} ({} DoFs, {} elements), h = {h_s} s, {steps} steps",
            plant.model().name,
            plant.ndof(),
            plant.nmus()
        );
        println!("median {median_us:.2} µs/step (p90 {p90_us:.2}), {realtime:.0}× real time");
        println!(
            "dense-LU baseline {dense_us:.2} µs/step: {:.1}× faster",
            dense_us / median_us
        );
        if let Some(mb) = peak_mb {
            println!("peak RSS {mb:.1} MB");
        }
    }
    Ok(())
}

fn report(json: bool, value: serde_json::Value, text: String) {
    if json {
        println!(
            "{}",
            serde_json::to_string_pretty(&value).unwrap_or_default()
        );
    } else {
        println!("{text}");
    }
}

fn ident(model: &str, targets: usize, json: bool) -> Result<(), CliError> {
    use crate::ident::identify::{self, IdentSettings};
    let plant = super::load_plant(model)?;
    let groups = identify::stim_groups(plant.model(), &[])?;
    let settings = IdentSettings {
        grid: crate::ident::targets::GridSpec::with_total(targets),
        // One held-out target only: the timed figure is the training protocol.
        held_out_per_axis: 1,
        ..IdentSettings::default()
    };
    let time_with = |threads: usize| -> Result<f64, CliError> {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .map_err(|e| CliError::Usage(format!("thread pool: {e}")))?;
        let t0 = Instant::now();
        pool.install(|| identify::collect(&plant, &settings, &groups, &|_, _| {}))?;
        Ok(t0.elapsed().as_secs_f64())
    };
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let all = time_with(cores)?;
    let one = time_with(1)?;
    let simulated_s = (settings.grid.counts.iter().product::<usize>() + 1) as f64
        * (settings.protocol.passive_s + groups.len() as f64 * settings.protocol.active_s);
    report(
        json,
        serde_json::json!({
            "model": plant.model().name, "targets": targets, "groups": groups.len(),
            "threads": cores, "wall_s": all, "one_thread_baseline_s": one,
            "speedup": one / all, "simulated_s": simulated_s,
        }),
        format!(
            "{}: {targets} targets × {} groups ({simulated_s:.0} s simulated at h = {} s) in {all:.2} s on {cores} threads; one thread {one:.2} s ({:.2}×)",
            plant.model().name,
            groups.len(),
            settings.protocol.h_s,
            one / all
        ),
    );
    Ok(())
}

/// Training inputs and torques of one model.
type Dataset = (Vec<[f64; 5]>, Vec<[f64; 4]>);

fn gp(path: &std::path::Path, repeats: usize, json: bool) -> Result<(), CliError> {
    use crate::ident::gp::{FitOptions, HyperSharing, TorqueModel};
    use crate::ident::identify::Identified;
    let id = Identified::from_json(&super::io::read_text(path)?)?;
    let repeats = repeats.max(1);
    let datasets: Vec<Dataset> = id
        .training_pairs()?
        .into_iter()
        .map(|p| p.into_iter().unzip())
        .collect();
    let fit_all = |opts: &FitOptions| -> Result<(f64, Vec<TorqueModel>), CliError> {
        let t0 = Instant::now();
        let models = datasets
            .iter()
            .map(|(x, y)| TorqueModel::fit(x, y, opts))
            .collect::<Result<Vec<_>, _>>()
            .map_err(|e| CliError::Usage(format!("GP fit: {e}")))?;
        Ok((t0.elapsed().as_secs_f64() * 1e3, models))
    };
    let shared = FitOptions::default();
    let per_output = FitOptions {
        sharing: HyperSharing::PerOutput,
        ..FitOptions::default()
    };
    let mut fits = Vec::new();
    let mut base = Vec::new();
    let mut models = Vec::new();
    for _ in 0..repeats {
        let (ms, m) = fit_all(&shared)?;
        fits.push(ms);
        models = m;
        base.push(fit_all(&per_output)?.0);
    }
    let fit_ms = median(&mut fits);
    let base_ms = median(&mut base);
    let q = id
        .data
        .training
        .first()
        .map(|s| s.config_rad)
        .unwrap_or([0.0; 5]);
    let reps = 20_000;
    let t0 = Instant::now();
    let mut sink = 0.0;
    for _ in 0..reps {
        for m in &models {
            sink += std::hint::black_box(m.predict_mean(std::hint::black_box(&q)))[0];
        }
    }
    let predict_us = t0.elapsed().as_secs_f64() * 1e6 / reps as f64;
    std::hint::black_box(sink);
    report(
        json,
        serde_json::json!({
            "models": models.len(), "points": datasets.first().map_or(0, |d| d.0.len()),
            "fit_all_median_ms": fit_ms, "per_output_baseline_median_ms": base_ms,
            "baseline_ratio": base_ms / fit_ms, "predict_all_means_us": predict_us,
        }),
        format!(
            "{} models × 4 outputs: fit {fit_ms:.1} ms (median of {repeats}); per-output baseline {base_ms:.1} ms ({:.1}×); predicted means of all models {predict_us:.2} µs",
            models.len(),
            base_ms / fit_ms
        ),
    );
    Ok(())
}
