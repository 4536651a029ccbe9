//! `jouleplan reproduce`: the paper's Tables 2 and 3 and Figures 2 and 5-7 in one command.

use std::path::PathBuf;

use clap::Args;

use super::{CliError, io};
use crate::experiment::{self, Config};
use crate::robot::Robot;

/// Reproduces the paper's experiment on the reference robot: trains four identifiers (Table 2),
/// benchmarks the optimisers (Figure 2), plans a fixed set of tasks with every method at the
/// paper's settings (Table 3) and draws joint 5's motion (Figures 5-7). Writes DIR/REPORT.md,
/// DIR/report.json and the SVG figures.
#[derive(Debug, Args)]
pub struct ReproduceArgs {
    /// Small budgets and 3 runs (a smoke test that finishes in about a minute).
    #[arg(long)]
    quick: bool,
    /// Output folder.
    #[arg(long, default_value = "reproduction")]
    out: PathBuf,
    /// Seed of the dataset, the training and the planning runs.
    #[arg(long, default_value_t = 7)]
    seed: u64,
    /// A robot other than the reference robot (must have known dynamics and 6 joints).
    #[arg(long, value_name = "FILE")]
    robot: Option<PathBuf>,
}

pub fn run(args: &ReproduceArgs) -> Result<(), CliError> {
    let robot = match &args.robot {
        Some(path) => io::load_robot(path)?,
        None => Robot::from_json(include_str!("../../fixtures/robots/food-robot-6dof.json"))
            .map_err(CliError::other)?,
    };
    if robot.dof() != 6 || !robot.has_known_dynamics() {
        return Err(CliError::input(
            "the experiment needs a 6-joint robot with known_dynamics",
        ));
    }
    let config = if args.quick {
        Config::quick(args.seed)
    } else {
        Config::full(args.seed)
    };
    std::fs::create_dir_all(&args.out)
        .map_err(|e| CliError::other(format!("cannot create {}: {e}", args.out.display())))?;
    let report = experiment::run(&robot, &config, &mut |step| eprintln!("reproduce: {step}"))
        .map_err(CliError::other)?;
    for (name, svg) in &report.figures {
        io::write_output(Some(&args.out.join(name)), svg)?;
    }
    let json = serde_json::to_string_pretty(&report).map_err(CliError::other)?;
    io::write_output(Some(&args.out.join("report.json")), &(json + "\n"))?;
    io::write_output(
        Some(&args.out.join("REPORT.md")),
        &experiment::render_markdown(&report),
    )?;
    eprintln!(
        "reproduce: wrote {} in {:.1} s",
        args.out.join("REPORT.md").display(),
        report.total_time_s
    );
    Ok(())
}
