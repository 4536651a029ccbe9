//! `jouleplan train` and `jouleplan predict`: identification from a dataset file.

use std::io::IsTerminal;
use std::path::PathBuf;

use clap::Args;

use super::{CliError, io};
use crate::dataset;
use crate::dynamics::InverseDynamics;
use crate::identify::model::{Method, ModelDocument};
use crate::identify::pipeline::{self, Preset, TrainingRequest};
use crate::identify::quality;
use crate::identify::rbf::{Gravity, Mass};
use crate::identify::{Errors, Metrics, SplitKind};

/// Trains a dynamics identifier on a dataset and prints the paper's Table 2 row.
///
/// The dataset (CSV or JSON, by extension) is split 0.8 / 0.1 / 0.1 into training, validation
/// and test sets: by default in record order (`--split time`: the validation and test samples
/// come after the training ones, so every choice made on validation sees extrapolation in
/// time), or shuffled with the seed (`--split random`, the paper's). A dataset quality report
/// (duration, coverage per joint, excitation richness, warnings) goes to stderr first. Methods:
/// `grey-box` (default: the physical model plus RBF networks on its residual, trained by
/// IWOA), `iwoa-rbf` (the paper's RBF networks trained by IWOA), `woa-rbf` (plain WOA), `bp`
/// (a backpropagation MLP) and `physical` (classical linear-in-parameters least squares on the
/// D-H kinematics).
#[derive(Debug, Args)]
#[command(
    after_help = "Example:\n  jouleplan simulate --robot fixtures/robots/food-robot-6dof.json -o data.csv\n  jouleplan train --robot fixtures/robots/food-robot-6dof.json --dataset data.csv -o model.json"
)]
pub struct TrainArgs {
    /// Robot description (JSON); only its kinematics and limits are used.
    #[arg(long, value_name = "FILE")]
    robot: PathBuf,
    /// Dataset file (.csv or .json).
    #[arg(long, value_name = "FILE")]
    dataset: PathBuf,
    /// Identification method: grey-box, iwoa-rbf (the paper's), woa-rbf, bp or physical.
    #[arg(long, default_value = Method::DEFAULT.name())]
    method: Method,
    /// How the dataset is split: time (contiguous blocks in record order, the default) or
    /// random (shuffled with the seed, the paper's).
    #[arg(long, default_value = "time")]
    split: SplitKind,
    /// Budget preset: default or paper (Q = 200, Tmax = 400, mu = 1.03).
    #[arg(long, default_value = "default", value_parser = parse_preset)]
    preset: Preset,
    /// Seed of the split and of training.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Override the preset's population (whales).
    #[arg(long)]
    population: Option<usize>,
    /// Override the preset's iteration budget.
    #[arg(long)]
    iterations: Option<usize>,
    /// Override the largest neuron counts of the M, C and G networks, e.g. `64,8,120` (hybrid
    /// RBF: upper bounds the search chooses below).
    #[arg(long, value_name = "M,C,G", value_parser = parse_neurons)]
    neurons: Option<[usize; 3]>,
    /// How the hybrid RBF model forms G^: `network` (one output per joint, the default) or
    /// `potential` (the gradient of a scalar RBF network; neurons then default to 64,8,480).
    #[arg(long, value_name = "FORM", value_parser = parse_gravity)]
    gravity: Option<Gravity>,
    /// How the hybrid RBF model's M^ uses its neurons: `chain` (grouped by the serial chain's
    /// structure, the default) or `shared` (one layer for every entry, the paper's).
    #[arg(long, value_name = "FORM", value_parser = parse_mass)]
    mass: Option<Mass>,
    /// Override the largest M network during the hybrid search (0 = the final size).
    #[arg(long, value_name = "N")]
    search_neurons: Option<usize>,
    /// Override how many training samples each whale is fitted on during the hybrid search
    /// (0 = all).
    #[arg(long, value_name = "N")]
    search_samples: Option<usize>,
    /// Stop after this many seconds of training.
    #[arg(long, value_name = "SECONDS")]
    time_budget: Option<f64>,
    /// Write the model document here.
    #[arg(short = 'o', long, value_name = "FILE")]
    output: Option<PathBuf>,
    /// Print the metrics as JSON instead of a table.
    #[arg(long)]
    json: bool,
}

fn parse_preset(s: &str) -> Result<Preset, String> {
    match s {
        "default" => Ok(Preset::Default),
        "paper" => Ok(Preset::Paper),
        _ => Err(format!("unknown preset {s:?}: expected default or paper")),
    }
}

fn parse_gravity(s: &str) -> Result<Gravity, String> {
    match s {
        "network" => Ok(Gravity::Network),
        "potential" => Ok(Gravity::Potential),
        _ => Err(format!(
            "unknown gravity form {s:?}: expected network or potential"
        )),
    }
}

fn parse_mass(s: &str) -> Result<Mass, String> {
    match s {
        "chain" => Ok(Mass::Chain),
        "shared" => Ok(Mass::Shared),
        _ => Err(format!("unknown mass form {s:?}: expected chain or shared")),
    }
}

fn parse_neurons(s: &str) -> Result<[usize; 3], String> {
    let counts = s
        .split(',')
        .map(|p| p.trim().parse::<usize>())
        .collect::<Result<Vec<_>, _>>()
        .map_err(|e| format!("{s:?}: {e}"))?;
    <[usize; 3]>::try_from(counts).map_err(|c| {
        format!(
            "expected three counts M,C,G separated by commas, got {}",
            c.len()
        )
    })
}

pub fn run(args: &TrainArgs) -> Result<(), CliError> {
    let robot = io::load_robot(&args.robot)?;
    let data = dataset::load(&args.dataset, Some(robot.dof()))
        .map_err(|e| CliError::input(format!("{}: {e}", args.dataset.display())))?;
    let report =
        quality::assess_dataset(&robot, &data, Some(args.method)).map_err(CliError::input)?;
    eprint!("{}", report.to_text());
    let request = TrainingRequest {
        method: Some(args.method),
        preset: args.preset,
        seed: args.seed,
        split: Some(args.split),
        population: args.population,
        iterations: args.iterations,
        time_budget_s: args.time_budget,
        neurons: args.neurons,
        gravity: args.gravity,
        mass: args.mass,
        search_m_neurons: args.search_neurons,
        search_samples: args.search_samples,
        ..TrainingRequest::default()
    };
    let terminal = std::io::stderr().is_terminal();
    let mut progress = |p: &crate::identify::train::TrainingProgress| {
        if terminal {
            eprint!(
                "\riteration {:>4}/{:<4} best RMSE {:>10.4e} N*m  {:>6.1} s",
                p.iteration, p.total, p.best_error, p.elapsed_s
            );
        }
    };
    let doc =
        pipeline::train(&robot, &data, &request, &mut progress, None).map_err(CliError::input)?;
    if terminal {
        eprintln!();
    }
    if let Some(path) = &args.output {
        io::write_output(Some(path), &doc.to_json())?;
    }
    let text = if args.json {
        serde_json::to_string_pretty(&serde_json::json!({
            "method": doc.method,
            "metrics": doc.metrics,
            "quality": report,
            "training": { "iterations": doc.training.iterations, "evaluations": doc.training.evaluations,
                          "termination": doc.training.termination },
        }))
        .map_err(CliError::other)?
            + "\n"
    } else {
        table_row(&doc)
    };
    io::write_output(None, &text)
}

/// The paper's Table 2 row for one model, as text.
pub fn table_row(doc: &ModelDocument) -> String {
    let m: &Metrics = &doc.metrics;
    let mut out = format!(
        "method {}  training {:.2} s, {} iterations, {} evaluations, stopped: {}\n",
        doc.method,
        m.training_time_s,
        doc.training.iterations,
        doc.training.evaluations,
        doc.training.termination
    );
    if let Some(kind) = m.split {
        out += &format!("split: {}\n", kind.name());
    }
    out += &format!(
        "{:<11} {:>12} {:>10}  per-joint RMSE (N*m)\n",
        "set", "RMSE (N*m)", "relative"
    );
    for (name, e) in [
        ("train", &m.train),
        ("validation", &m.validation),
        ("test", &m.test),
    ] {
        out += &format!(
            "{:<11} {:>12.4e} {:>9.3} %  {}\n",
            name,
            e.rmse,
            relative(e) * 100.0,
            joints(e)
        );
    }
    out
}

fn relative(e: &Errors) -> f64 {
    e.relative.unwrap_or(f64::NAN)
}

fn joints(e: &Errors) -> String {
    e.rmse_per_joint
        .iter()
        .map(|v| format!("{v:.3e}"))
        .collect::<Vec<_>>()
        .join(" ")
}

/// Predicts joint torques with a trained model.
///
/// Reads JSON lines `{"q": [...], "qd": [...], "qdd": [...]}` from stdin and writes
/// `{"tau": [...]}` per line, like `jouleplan dynamics` does with the ground truth.
#[derive(Debug, Args)]
pub struct PredictArgs {
    /// Model document written by `jouleplan train`.
    #[arg(long, value_name = "FILE")]
    model: PathBuf,
}

pub fn predict(args: &PredictArgs) -> Result<(), CliError> {
    let text = io::read_text(&args.model)?;
    let model = ModelDocument::from_json(&text)
        .map_err(|e| CliError::input(format!("{}: {e}", args.model.display())))?;
    let n = model.dof();
    let mut tau = vec![0.0; n];
    io::answer_state_lines(n, "the model", |s| {
        model.inverse_dynamics(&s.q, &s.qd, &s.qdd, &mut tau);
        match &model.coverage {
            None => serde_json::json!({ "tau": tau }),
            Some(c) => serde_json::json!({ "tau": tau, "coverage": c.check(&s.q, &s.qd, &s.qdd) }),
        }
    })
}
