//! `jouleplan bench-optimizers`: the paper's Figure 2 comparison.

use std::path::PathBuf;

use clap::Args;

use super::{CliError, io};
use crate::optim::{BenchConfig, TestFunction, run_benchmark};
use crate::plot;

/// Runs WOA, IWOA (both readings of its learning-target schedule) and Cuckoo Search on
/// benchmark functions and prints, per pair, mean, standard deviation, best and worst final
/// value and wall time (the paper's Figure 2 setting by default).
#[derive(Debug, Args)]
#[command(after_help = "Example:\n  jouleplan bench-optimizers --svg figure2.svg")]
pub struct BenchArgs {
    /// Comma-separated functions: sphere, griewank, rastrigin, rosenbrock, ackley.
    #[arg(long, value_delimiter = ',', default_value = "sphere,griewank")]
    functions: Vec<TestFunction>,
    /// Number of variables.
    #[arg(long, default_value_t = 30)]
    dim: usize,
    /// Agents per algorithm.
    #[arg(long, default_value_t = 30)]
    population: usize,
    /// Iterations per run.
    #[arg(long, default_value_t = 500)]
    iterations: usize,
    /// Independent runs per pair.
    #[arg(long, default_value_t = 20)]
    runs: usize,
    /// Master seed (each run's seed derives from it).
    #[arg(long, default_value_t = 2016)]
    seed: u64,
    /// Print the figures as JSON.
    #[arg(long)]
    json: bool,
    /// Draw the mean convergence curves (log scale), one panel per function.
    #[arg(long, value_name = "FILE")]
    svg: Option<PathBuf>,
}

pub fn run(args: &BenchArgs) -> Result<(), CliError> {
    let config = BenchConfig {
        functions: args.functions.clone(),
        dim: args.dim,
        population: args.population,
        iterations: args.iterations,
        runs: args.runs,
        seed: args.seed,
    };
    let report = run_benchmark(&config).map_err(CliError::input)?;
    if let Some(path) = &args.svg {
        let svg = plot::convergence_svg(&report).map_err(CliError::other)?;
        io::write_output(Some(path), &svg)?;
    }
    let text = if args.json {
        serde_json::to_string_pretty(&report).map_err(CliError::other)? + "\n"
    } else {
        report.to_text()
    };
    io::write_output(None, &text)
}
