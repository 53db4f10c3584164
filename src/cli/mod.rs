//! Command-line interface (the imperative shell): parses arguments, reads and writes
//! files, and calls the core.

pub mod bench;
pub mod control;
pub mod demo;
pub mod ident;
pub mod io;
pub mod loadtest;
pub mod plots;
pub mod serve;

use clap::{Parser, Subcommand};
use io::CliError;
use std::path::PathBuf;

use crate::sim::Plant;
use crate::sim::scenario::{InitialState, Scenario};

#[derive(Debug, Parser)]
#[command(
    name = "fesarm",
    version,
    about = "Musculoskeletal arm simulation and FES control research service"
)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// Run the main job on the embedded default model: a virtual stroke patient through
    /// 5 treatment sessions of a reaching task, the EMG-influenced controller against the
    /// EMG-triggered and open-loop baselines.
    Demo {
        /// Print the numbers as JSON (on stdout) instead of the table.
        #[arg(long)]
        json: bool,
        /// Directory of the SVG plots.
        #[arg(long, default_value = "fesarm-demo")]
        out: PathBuf,
        /// Seed of the virtual patient and of the trials.
        #[arg(long)]
        seed: Option<u64>,
        /// A patient profile JSON (`physio::PatientProfile`) instead of the default.
        #[arg(long)]
        profile: Option<PathBuf>,
        /// The stimulated groups (comma-separated): `schearer9` (the 9 Schearer
        /// channels), `thesis` (triceps and anterior deltoid, the thesis's stroke study),
        /// or channels and model groups.
        #[arg(long, value_delimiter = ',', default_value = "schearer9")]
        stim: Vec<String>,
    },
    /// Simulate a scenario and write the trajectory as CSV.
    Simulate {
        /// `default`, a model .json, or a DAS3 model_struct.mat.
        #[arg(long, default_value = "default")]
        model: String,
        #[arg(long)]
        scenario: PathBuf,
        #[arg(long)]
        out: PathBuf,
    },
    /// Print DAS3's outputs (moments, forces, lengths, moment arms, poses) at a state.
    Inspect {
        #[arg(long, default_value = "default")]
        model: String,
        /// `equilibrium` or a state file (.csv or .mat).
        #[arg(long, default_value = "equilibrium")]
        state: String,
        #[arg(long)]
        json: bool,
    },
    /// Identify the arm model: the PI wrist-force protocol and the GP models (thesis ch. 5).
    Identify {
        #[arg(long, default_value = "default")]
        model: String,
        /// Stimulation groups (comma-separated): Schearer channels or model groups;
        /// default: the 9 Schearer channels.
        #[arg(long, value_delimiter = ',')]
        groups: Vec<String>,
        /// Number of training targets (a cubic grid: 64 → 4×4×4); overrides the grid
        /// counts of `--settings`. Default: 64, the thesis's grid.
        #[arg(long)]
        targets: Option<usize>,
        /// JSON file of identification settings naming only what differs from Tables 5.1
        /// and 5.2: `{"grid": {...}, "protocol": {...}, "held_out_per_axis": 3}` (the
        /// fields of `settings` in an ident file).
        #[arg(long)]
        settings: Option<PathBuf>,
        #[arg(long)]
        out: PathBuf,
        /// Print the metrics as JSON.
        #[arg(long)]
        json: bool,
    },
    /// Torques predicted by an identified model at a configuration.
    Predict {
        #[arg(long)]
        ident: PathBuf,
        /// The 5 configuration angles (rad), comma-separated.
        #[arg(long, value_delimiter = ',', allow_negative_numbers = true)]
        q_rad: Vec<f64>,
    },
    /// Model-based FES control: the feasibility map and quasi-static reaches (thesis ch. 6).
    Control {
        #[command(subcommand)]
        what: control::ControlCommand,
    },
    /// Benchmarks.
    Bench {
        #[command(subcommand)]
        what: bench::BenchCommand,
    },
    /// Model files.
    Model {
        #[command(subcommand)]
        what: ModelCommand,
    },
    /// Serve patients and treatment sessions over REST and gRPC.
    Serve(serve::ServeArgs),
    /// Administration on the database directly (API keys).
    Admin {
        #[command(subcommand)]
        what: serve::AdminCommand,
    },
    /// Load test: N sessions streaming EMG over gRPC against a server this starts.
    Loadtest(loadtest::LoadtestArgs),
    /// GET the server's /healthz; exit 0 if it is healthy, 1 if not.
    Healthcheck {
        #[arg(long, default_value = "http://127.0.0.1:8080/healthz")]
        url: String,
    },
}

#[derive(Debug, Subcommand)]
pub enum ModelCommand {
    /// Convert a DAS3 model_struct.mat into a fesarm model JSON.
    ImportDas3 {
        input: PathBuf,
        #[arg(short, long)]
        out: PathBuf,
    },
}

/// Run a parsed command; the caller prints the error.
pub fn run(cli: Cli) -> Result<(), CliError> {
    match cli.command {
        Command::Demo {
            json,
            out,
            seed,
            profile,
            stim,
        } => demo::demo(&demo::DemoOptions {
            json,
            out,
            seed,
            profile,
            stim,
        }),
        Command::Simulate {
            model,
            scenario,
            out,
        } => simulate(&model, &scenario, &out),
        Command::Inspect { model, state, json } => inspect(&model, &state, json),
        Command::Bench { what } => bench::run(what),
        Command::Serve(args) => serve::serve(args),
        Command::Admin { what } => serve::admin(what),
        Command::Loadtest(args) => loadtest::run(args),
        Command::Healthcheck { url } => {
            if serve::healthcheck(&url)? {
                println!("healthy");
                Ok(())
            } else {
                println!("unhealthy");
                std::process::exit(1);
            }
        }
        Command::Control { what } => control::run(what),
        Command::Identify {
            model,
            groups,
            targets,
            settings,
            out,
            json,
        } => ident::identify(&model, &groups, targets, settings.as_deref(), &out, json),
        Command::Predict { ident, q_rad } => ident::predict(&ident, &q_rad),
        Command::Model {
            what: ModelCommand::ImportDas3 { input, out },
        } => {
            let model = crate::model::das3::import_das3_mat(&io::read(&input)?)?;
            io::write_atomic(&out, model.to_json().as_bytes())?;
            println!(
                "wrote {}: {} DoFs, {} muscle elements in {} groups",
                out.display(),
                model.dofs.len(),
                model.muscles.len(),
                model.groups().len()
            );
            Ok(())
        }
    }
}

pub fn load_plant(spec: &str) -> Result<Plant, CliError> {
    Ok(Plant::new(io::load_model(spec)?)?)
}

fn simulate(
    model: &str,
    scenario_path: &std::path::Path,
    out: &std::path::Path,
) -> Result<(), CliError> {
    io::check_writable(out)?;
    let plant = load_plant(model)?;
    let scenario = Scenario::from_json(&io::read_text(scenario_path)?)?;
    let file_state = match &scenario.initial_state {
        InitialState::File { state_file } => {
            let base = scenario_path.parent().unwrap_or(std::path::Path::new("."));
            Some(io::load_state(&base.join(state_file), &plant)?)
        }
        _ => None,
    };
    let prepared = scenario.prepare(&plant)?;
    let x0 = prepared.initial_state(&plant, file_state)?;
    let samples = prepared.run(&plant, x0)?;
    let mut csv = String::from("t_s");
    for d in &plant.model().dofs {
        csv.push(',');
        csv.push_str(&d.name);
    }
    csv.push_str(",wrist_x_m,wrist_y_m,wrist_z_m\n");
    for s in &samples {
        csv.push_str(&format!("{}", s.t_s));
        for v in s.q_rad.iter().chain(s.wrist_m.iter()) {
            csv.push_str(&format!(",{v}"));
        }
        csv.push('\n');
    }
    io::write_atomic(out, csv.as_bytes())?;
    println!("wrote {} rows to {}", samples.len(), out.display());
    Ok(())
}

fn state_of(plant: &Plant, state: &str) -> Result<Vec<f64>, CliError> {
    if state == "equilibrium" {
        Ok(plant.passive_equilibrium(None)?.x)
    } else {
        io::load_state(std::path::Path::new(state), plant)
    }
}

fn inspect(model: &str, state: &str, json: bool) -> Result<(), CliError> {
    let plant = load_plant(model)?;
    let x = state_of(&plant, state)?;
    let insp = plant.inspect(&x)?;
    if json {
        println!(
            "{}",
            serde_json::to_string_pretty(&insp).unwrap_or_default()
        );
    } else {
        println!("model {} at {state}", plant.model().name);
        println!(
            "wrist (m): {:.4?}   qTH (deg): {:.2?}",
            insp.wrist_m,
            insp.qth_rad.map(f64::to_degrees)
        );
        println!("{:<16} {:>12}", "DoF", "moment N·m");
        for (k, v) in &insp.joint_moments_nm {
            println!("{k:<16} {v:>12.4}");
        }
        println!("GH force (N): {:.3?}", insp.gh_force_n);
    }
    Ok(())
}
