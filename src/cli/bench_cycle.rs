//! `jouleplan bench-cycle`: a work cycle's energy, savings and solve time, with the known
//! dynamics and with an identified model, each plan's true energy from `evaluate`.

use std::path::PathBuf;
use std::time::Instant;

use clap::Args;

use super::{CliError, io};
use crate::dynamics::{InverseDynamics, RigidBodyModel};
use crate::planner::cycle::{self, CycleSpec};

/// Plan a cycle repeatedly and print its figures (medians of the solve time).
#[derive(Debug, Args)]
#[command(
    after_help = "Example:\n  jouleplan bench-cycle --robot fixtures/robots/food-robot-6dof.json \\\n    --model fixtures/models/food-robot-6dof.json --cycle fixtures/cycles/pick-and-place.json"
)]
pub struct BenchCycleArgs {
    /// Robot description with known dynamics (JSON).
    #[arg(long, value_name = "FILE")]
    robot: PathBuf,
    /// Identified model document; without it only the known dynamics are planned with.
    #[arg(long, value_name = "FILE")]
    model: Option<PathBuf>,
    /// The cycle document (the body of `POST .../cycles`).
    #[arg(long, value_name = "FILE")]
    cycle: PathBuf,
    /// Plans per dynamics (the solve time is their median).
    #[arg(long, default_value_t = 5)]
    repeats: usize,
    /// Overrides the cycle's `outside_model_domain`: auto (default: avoid for a black-box
    /// model, allow for a physical or grey-box one), avoid or allow.
    #[arg(long, value_name = "POLICY")]
    outside_model_domain: Option<String>,
    /// Overrides the cycle's `energy_model`: paper, mechanical or electrical.
    #[arg(long)]
    energy_model: Option<String>,
    /// Plans every waypoint as a stop (the fly-by points too): the baseline the fly-by
    /// saving is measured against, as a plan of its own.
    #[arg(long)]
    all_stops: bool,
}

pub fn run(args: &BenchCycleArgs) -> Result<(), CliError> {
    let robot = io::load_robot(&args.robot)?;
    let truth = RigidBodyModel::new(&robot).map_err(CliError::input)?;
    let text = io::read_text(&args.cycle)?;
    let mut spec: CycleSpec = serde_json::from_str(&text)
        .map_err(|e| CliError::input(format!("{}: {e}", args.cycle.display())))?;
    if let Some(policy) = &args.outside_model_domain {
        spec.outside_model_domain = Some(policy.clone());
    }
    if let Some(model) = &args.energy_model {
        spec.energy_model = model.clone();
    }
    if args.all_stops {
        for w in &mut spec.waypoints {
            w.stop = true;
        }
    }
    let task = spec.to_task().map_err(CliError::input)?;
    if args.repeats == 0 {
        return Err(CliError::input("--repeats: must be at least 1"));
    }
    let mut models: Vec<(&str, Box<dyn InverseDynamics>)> =
        vec![("known", Box::new(truth.clone()))];
    if args.model.is_some() {
        models.push((
            "model",
            super::cycle::load_dynamics(&robot, false, args.model.as_ref())?,
        ));
    }
    println!(
        "{:<6} {:>10} {:>11} {:>11} {:>9} {:>9} {:>9} {:>8}",
        "model", "solve_ms", "energy_J", "true_J", "vs_equal", "vs_stop", "vs_trap", "fly_by"
    );
    for (name, model) in &models {
        let mut times = Vec::with_capacity(args.repeats);
        let mut last = None;
        for _ in 0..args.repeats {
            let started = Instant::now();
            let planned = cycle::plan_cycle_task(&robot, model.as_ref(), &task, None)
                .map_err(CliError::input)?;
            times.push(started.elapsed().as_secs_f64() * 1e3);
            last = Some(planned);
        }
        times.sort_by(f64::total_cmp);
        let median = times[times.len() / 2];
        let Some(planned) = last else {
            continue;
        };
        let scored = super::cycle::evaluate(&robot, &truth, &planned, None)?;
        let true_j = scored["true_energy_j"].as_f64().unwrap_or(f64::NAN);
        let s = &planned.saving_percent;
        let pct = |v: Option<f64>| v.map_or("-".to_owned(), |v| format!("{v:.2}"));
        println!(
            "{:<6} {:>10.1} {:>11.3} {:>11.3} {:>9} {:>9.2} {:>9} {:>8}",
            name,
            median,
            planned.energy_j,
            true_j,
            pct(s.vs_stop_equal_split),
            s.vs_stop_optimal_split,
            pct(s.vs_trapezoid),
            planned
                .solver
                .fly_by
                .as_ref()
                .map_or("-", |f| if f.accepted { "yes" } else { "no" }),
        );
    }
    Ok(())
}
