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
        /// Steps one linearisation of the skeleton serves (a W-method, as the treatment
        /// loop steps); above 1, the every-step Rosenbrock step is timed beside it on
        /// the same excitation, with the largest wrist deviation between the two.
        #[arg(long, default_value_t = 1)]
        jacobian_reuse: usize,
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
    /// The treatment loop's whole update as a session runs it (1/30 s of EMG in,
    /// commands out, 1/30 s of the simulated patient), median µs; beside it one update of
    /// the static controller alone (GP means, hand Jacobian, PID, BVLS solve), whose
    /// baseline is the Schearer lab's excitation step on the same R and τ_d (regularised
    /// normal equations, then clamping to [0, 1]).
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
            jacobian_reuse,
            json,
        } => step(&model, h_s, steps, jacobian_reuse, json),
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
    let update_us = median(&mut per_update);
    let base_us = median(&mut base);
    use crate::control::Linearization;
    let tick = treatment_tick(&plant, &id, &k, Linearization::OncePerUpdate)?;
    let every = treatment_tick(&plant, &id, &k, Linearization::EveryStep)?;
    report(
        json,
        serde_json::json!({
            "model": plant.model().name, "groups": m, "postures": cases.len(),
            "update_median_us": update_us, "clamped_baseline_median_us": base_us,
            "ratio_to_baseline": update_us / base_us,
            "loop_update_median_us": tick.median_us,
            "loop_update_p99_us": tick.p99_us,
            "loop_updates_timed": tick.updates,
            "loop_ratio_to_controller_update": tick.median_us / update_us,
            "loop_every_step_linearization_median_us": every.median_us,
            "loop_ratio_to_every_step_linearization": tick.median_us / every.median_us,
        }),
        format!(
            "static controller update ({m} groups): {update_us:.1} µs median over {} postures; clamped normal-equations baseline {base_us:.1} µs ({:.2}×)\n\
             the treatment loop's whole update (a session's engine: {} EMG channels of 1/30 s in, the controller, the EMG layer, {m} commands through recruitment and the safety limiter, 1/30 s of the simulated patient, the skeleton linearised once per update): {:.1} µs median, p99 {:.1} µs over {} updates ({:.2}× the controller update alone); linearised at every step as DAS3 does: {:.1} µs ({:.2}×)",
            cases.len(),
            update_us / base_us,
            tick.channels,
            tick.median_us,
            tick.p99_us,
            tick.updates,
            tick.median_us / update_us,
            every.median_us,
            tick.median_us / every.median_us
        ),
    );
    Ok(())
}

struct TickTiming {
    median_us: f64,
    p99_us: f64,
    updates: usize,
    channels: usize,
}

/// The whole control update as a service session runs it (issue 19): a
/// [`crate::service::engine::Engine`] (the adapter around the one treatment loop) fed
/// 1/30 s blocks of synthetic 2 kHz EMG on the default 8 channels, with the default
/// virtual patient between the stimulation and the simulator. Each sample is one update:
/// the block's EMG processing, the controller, the EMG layer, recruitment, the limiter
/// and one update period of plant steps.
fn treatment_tick(
    plant: &crate::sim::Plant,
    id: &crate::ident::identify::Identified,
    k: &crate::control::ArmKnowledge,
    linearization: crate::control::Linearization,
) -> Result<TickTiming, CliError> {
    use crate::control::assist::AssistSettings;
    use crate::emg::{EmgSynthesizer, ProcessorConfig};
    use crate::service::engine::{EmgBlock, EmgSetup, Engine, EngineSpec};
    use crate::stim::{Recruitment, SafetyLimits};
    let m = k.ngroups();
    let emg = EmgSetup::default_for(&k.group_names);
    let channels = emg.channel_groups.len();
    let update_hz = 30.0;
    let spec = EngineSpec {
        groups: k.group_names.clone(),
        processor: ProcessorConfig::default(),
        limits: SafetyLimits {
            channels: m,
            ..SafetyLimits::default()
        },
        recruitment: Recruitment::default_channels(m),
        controller: crate::control::ControllerSettings::default(),
        update_hz,
        h_s: 0.003,
        linearization,
        aux_steps: 100,
        goal_wrist_m: None,
        assist: AssistSettings::default(),
        profile: Some(default_profile_for(plant.model())),
        emg,
    };
    let x_rest = plant.passive_equilibrium(None)?.x;
    let mut engine = Engine::new(plant, &spec, Some((k, id)), None, &x_rest)
        .map_err(|e| CliError::Usage(format!("the session's engine: {e}")))?;
    // Quiet EMG at 5 % of MVC, 1/30 s per block (66 or 67 samples, as a device sends).
    let fs_hz = spec.emg.fs_hz;
    let total = (fs_hz * 20.0) as usize;
    let mut synth = EmgSynthesizer::new(Default::default(), fs_hz, &vec![0.5; channels], 7)
        .map_err(|e| CliError::Usage(e.to_string()))?;
    let mut record = vec![0.0; total * channels];
    synth
        .synthesize(&vec![0.05; total * channels], &[], &mut record)
        .map_err(|e| CliError::Usage(e.to_string()))?;
    let mut times = Vec::new();
    let mut at = 0usize;
    let mut block_index = 0usize;
    let mut block = EmgBlock::default();
    while times.len() < 600 {
        let end = ((block_index + 1) as f64 * fs_hz / update_hz).round() as usize;
        let (from, to) = (at % total, (at % total) + (end - at));
        if to > total {
            at = end;
            block_index += 1;
            continue;
        }
        block.samples = (0..channels)
            .map(|c| (from..to).map(|f| record[f * channels + c]).collect())
            .collect();
        let t0 = Instant::now();
        let ups = engine
            .emg(&block)
            .map_err(|e| CliError::Usage(format!("the session's engine: {e}")))?;
        let us = t0.elapsed().as_secs_f64() * 1e6;
        if ups.len() == 1 {
            times.push(us);
        }
        at = end;
        block_index += 1;
    }
    let updates = times.len();
    let median_us = median(&mut times);
    let p99_us = times[(updates * 99 / 100).min(updates - 1)];
    Ok(TickTiming {
        median_us,
        p99_us,
        updates,
        channels,
    })
}

/// The default virtual patient on `model`: its weakest groups, spastic flexors and
/// co-activated muscles as far as the model has them (DAS3 names its muscles otherwise
/// than the default arm), the rest of the profile as it is.
fn default_profile_for(model: &crate::model::Model) -> crate::physio::PatientProfile {
    let mut p = crate::physio::PatientProfile::default();
    let known = |name: &String| !model.select_muscles(name).is_empty();
    p.groups.retain(|name, _| known(name));
    p.spasticity.muscles.retain(known);
    p.drive.coactivated.retain(known);
    p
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

fn step(
    model: &str,
    h_s: f64,
    steps: usize,
    jacobian_reuse: usize,
    json: bool,
) -> Result<(), CliError> {
    if steps < 2000 {
        return Err(CliError::Usage(format!(
            "--steps {steps}: at least 2000 are timed"
        )));
    }
    let plant = super::load_plant(model)?;
    let x0 = plant.passive_equilibrium(None)?.x;
    let loads = Loads::default();
    let mut u = vec![0.0; plant.nmus()];
    let mut stepper = Stepper::new(&plant, x0.clone(), h_s)?.with_jacobian_reuse(jacobian_reuse);
    // With reuse, the every-step stepper runs in lockstep on the same excitation, and
    // both are checked against an every-step reference at h/10 (untimed).
    const FINE: usize = 10;
    let mut every = (jacobian_reuse > 1)
        .then(|| {
            Ok::<_, crate::sim::SimError>((
                Stepper::new(&plant, x0.clone(), h_s)?,
                Stepper::new(&plant, x0.clone(), h_s / FINE as f64)?,
            ))
        })
        .transpose()?;
    let (mut times, mut every_times) = (Vec::with_capacity(steps), Vec::new());
    let n = plant.ndof();
    // Largest wrist distance from the reference (mm): with reuse, every step.
    let mut deviation_mm = [0.0_f64; 2];
    for k in 0..steps {
        excitation(k, h_s, &mut u);
        let t0 = Instant::now();
        stepper.step(&plant, &u, &loads)?;
        times.push(t0.elapsed().as_secs_f64() * 1e6);
        if let Some((e, fine)) = every.as_mut() {
            let t0 = Instant::now();
            e.step(&plant, &u, &loads)?;
            every_times.push(t0.elapsed().as_secs_f64() * 1e6);
            for sub in 0..FINE {
                excitation(k * FINE + sub, h_s / FINE as f64, &mut u);
                fine.step(&plant, &u, &loads)?;
            }
            let w = plant.wrist_position(&fine.x[..n]);
            for (d, x) in deviation_mm.iter_mut().zip([&stepper.x, &e.x]) {
                let v = plant.wrist_position(&x[..n]);
                let dist = (0..3).map(|i| (v[i] - w[i]).powi(2)).sum::<f64>().sqrt();
                *d = d.max(dist * 1e3);
            }
        }
    }
    let every_us = (!every_times.is_empty()).then(|| median(&mut every_times));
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
            "jacobian_reuse": jacobian_reuse,
            "every_step_median_us": every_us,
            "speedup_vs_every_step": every_us.map(|e| e / median_us),
            "reference_h_s": every_us.map(|_| h_s / FINE as f64),
            "wrist_deviation_from_reference_mm": every_us.map(|_| deviation_mm[0]),
            "every_step_wrist_deviation_from_reference_mm": every_us.map(|_| deviation_mm[1]),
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
        if let Some(e) = every_us {
            println!(
                "one linearisation per {jacobian_reuse} steps; the every-step baseline \
                 {e:.2} µs/step: {:.2}× faster",
                e / median_us
            );
            println!(
                "largest wrist distance from an every-step run at h/{FINE}: {:.2} mm \
                 ({:.2} mm every step)",
                deviation_mm[0], deviation_mm[1]
            );
        }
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
