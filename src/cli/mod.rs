//! The `jouleplan` command line: thin wrappers over the numeric core.
//!
//! Every command reads its inputs, calls the core and prints JSON or a table. Bad input ends the
//! process with a one-line `error: ...` message on stderr and exit status 2; other failures
//! (I/O) exit with status 1. With no command, `jouleplan` runs `jouleplan serve` with its
//! defaults (and `JOULEPLAN_*` environment variables), so `cargo run --release` starts the
//! service.

mod bench;
mod bench_branches;
mod bench_cycle;
mod bench_identify;
mod cycle;
mod dynamics;
mod families;
mod healthcheck;
mod io;
mod kinematics;
mod openapi;
mod plan;
mod reproduce;
mod serve;
mod simulate;
mod train;

use std::process::ExitCode;

use clap::{Parser, Subcommand};

/// Energy-optimal point-to-point trajectories for robots with unknown dynamics.
#[derive(Debug, Parser)]
#[command(
    name = "jouleplan",
    version,
    about,
    long_about = None,
    after_help = "Without a command, jouleplan runs `serve` with its defaults and JOULEPLAN_* \
                  environment variables (see `jouleplan serve --help`)."
)]
pub struct Cli {
    /// The command; `serve` when absent.
    #[command(subcommand)]
    command: Option<Command>,
}

#[derive(Debug, Subcommand)]
enum Command {
    Dynamics(dynamics::DynamicsArgs),
    Fk(kinematics::FkArgs),
    Ik(kinematics::IkArgs),
    Simulate(simulate::SimulateArgs),
    Train(train::TrainArgs),
    Predict(train::PredictArgs),
    Plan(Box<plan::PlanArgs>),
    Cycle(cycle::CycleArgs),
    Evaluate(plan::EvaluateArgs),
    BenchOptimizers(bench::BenchArgs),
    BenchFamilies(families::FamiliesArgs),
    BenchIdentify(bench_identify::BenchIdentifyArgs),
    BenchCycle(bench_cycle::BenchCycleArgs),
    BenchIk(kinematics::BenchIkArgs),
    BenchBranches(bench_branches::BenchBranchesArgs),
    Reproduce(reproduce::ReproduceArgs),
    Serve(serve::ServeArgs),
    Openapi(openapi::OpenapiArgs),
    Healthcheck(healthcheck::HealthcheckArgs),
}

/// A failure to report: `Input` for bad input (exit 2), `Other` for everything else (exit 1).
#[derive(Debug, thiserror::Error)]
pub enum CliError {
    #[error("{0}")]
    Input(String),
    #[error("{0}")]
    Other(String),
}

impl CliError {
    pub fn input(msg: impl std::fmt::Display) -> Self {
        Self::Input(msg.to_string())
    }

    pub fn other(msg: impl std::fmt::Display) -> Self {
        Self::Other(msg.to_string())
    }
}

/// Parses the arguments and runs the command.
pub fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        Some(Command::Dynamics(args)) => dynamics::run(&args),
        Some(Command::Fk(args)) => kinematics::fk(&args),
        Some(Command::Ik(args)) => kinematics::ik(&args),
        Some(Command::Simulate(args)) => simulate::run(&args),
        Some(Command::Train(args)) => train::run(&args),
        Some(Command::Predict(args)) => train::predict(&args),
        Some(Command::Plan(args)) => plan::run(&args),
        Some(Command::Cycle(args)) => cycle::run(&args),
        Some(Command::Evaluate(args)) => plan::evaluate(&args),
        Some(Command::BenchOptimizers(args)) => bench::run(&args),
        Some(Command::BenchFamilies(args)) => families::run(&args),
        Some(Command::BenchIdentify(args)) => bench_identify::run(&args),
        Some(Command::BenchCycle(args)) => bench_cycle::run(&args),
        Some(Command::BenchIk(args)) => kinematics::bench(&args),
        Some(Command::BenchBranches(args)) => bench_branches::run(&args),
        Some(Command::Reproduce(args)) => reproduce::run(&args),
        Some(Command::Serve(args)) => serve::run(args),
        None => serve::ServeArgs::from_env_and_defaults().and_then(serve::run),
        Some(Command::Openapi(args)) => openapi::run(&args),
        Some(Command::Healthcheck(args)) => healthcheck::run(&args),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(err) => {
            let code = match err {
                CliError::Input(_) => 2,
                CliError::Other(_) => 1,
            };
            eprintln!("error: {}", err.to_string().replace('\n', " "));
            ExitCode::from(code)
        }
    }
}
