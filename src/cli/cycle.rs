//! `jouleplan cycle`: plan a work cycle from the same JSON body the API takes.

use std::path::PathBuf;

use clap::Args;

use super::{CliError, io};
use crate::dynamics::{InverseDynamics, RigidBodyModel, WithPayload};
use crate::energy::{EnergyModel, PowerModel};
use crate::identify::model::ModelDocument;
use crate::planner::cycle::{self, Cycle, CycleSpec};
use crate::robot::Robot;

/// Plan an energy-optimal work cycle (waypoints, takt, fly-by points, payloads).
#[derive(Debug, Args)]
#[command(
    after_help = "Example:\n  jouleplan cycle --robot fixtures/robots/food-robot-6dof.json --known-dynamics \\\n    --cycle fixtures/cycles/pick-and-place.json"
)]
pub struct CycleArgs {
    /// Robot description (JSON).
    #[arg(long, value_name = "FILE")]
    robot: PathBuf,
    /// Identified model document (from `jouleplan train`).
    #[arg(
        long,
        value_name = "FILE",
        required_unless_present = "known_dynamics",
        conflicts_with = "known_dynamics"
    )]
    model: Option<PathBuf>,
    /// Plan with the robot's known dynamics instead of a model.
    #[arg(long)]
    known_dynamics: bool,
    /// The cycle: the same JSON body as `POST /v1/robots/{id}/cycles` (without `dynamics` and
    /// `model_version`).
    #[arg(long, value_name = "FILE")]
    cycle: PathBuf,
    /// Write the cycle document here instead of standard output.
    #[arg(short = 'o', long, value_name = "FILE")]
    output: Option<PathBuf>,
    /// Also draw the cycle (positions, velocities, accelerations over the takt) as SVG here.
    #[arg(long, value_name = "FILE")]
    svg: Option<PathBuf>,
}

pub(super) fn load_dynamics(
    robot: &Robot,
    known: bool,
    model: Option<&PathBuf>,
) -> Result<Box<dyn InverseDynamics>, CliError> {
    if known {
        return Ok(Box::new(
            RigidBodyModel::new(robot).map_err(CliError::input)?,
        ));
    }
    let path = model.ok_or_else(|| CliError::input("give --model FILE or --known-dynamics"))?;
    let text = io::read_text(path)?;
    Ok(Box::new(ModelDocument::from_json(&text).map_err(|e| {
        CliError::input(format!("{}: {e}", path.display()))
    })?))
}

pub fn run(args: &CycleArgs) -> Result<(), CliError> {
    let robot = io::load_robot(&args.robot)?;
    let dynamics = load_dynamics(&robot, args.known_dynamics, args.model.as_ref())?;
    let text = io::read_text(&args.cycle)?;
    let spec: CycleSpec = serde_json::from_str(&text)
        .map_err(|e| CliError::input(format!("{}: {e}", args.cycle.display())))?;
    let task = spec.to_task().map_err(CliError::input)?;
    let planned =
        cycle::plan_cycle_task(&robot, dynamics.as_ref(), &task, None).map_err(CliError::input)?;
    let text = serde_json::to_string_pretty(&planned).map_err(CliError::other)? + "\n";
    if let Some(path) = &args.svg {
        let names: Vec<String> = robot.joints().iter().map(|j| j.name.clone()).collect();
        let svg = crate::plot::cycle_svg(&planned, &names).map_err(CliError::other)?;
        io::write_output(Some(path), &svg)?;
    }
    io::write_output(args.output.as_deref(), &text)
}

/// `evaluate` of a cycle document: true energy per segment (with its payload), of the dwells
/// and in total, on the robot's known dynamics.
pub(super) fn evaluate(
    robot: &Robot,
    truth: &RigidBodyModel,
    planned: &Cycle,
    energy_model: Option<EnergyModel>,
) -> Result<serde_json::Value, CliError> {
    let model = energy_model.unwrap_or(planned.energy_model);
    let power = PowerModel::new(robot, model).map_err(CliError::input)?;
    let trajectories = planned.trajectories().map_err(CliError::input)?;
    let mut segments = Vec::with_capacity(trajectories.len());
    let mut total = 0.0;
    for (k, (t, s)) in trajectories.iter().zip(&planned.segments).enumerate() {
        let with;
        let dynamics: &dyn InverseDynamics = match &s.payload {
            Some(p) => {
                p.validate(
                    &crate::field::FieldPath::key("segments")
                        .index(k)
                        .at("payload"),
                )
                .map_err(CliError::input)?;
                with = WithPayload::new(truth, robot, p);
                &with
            }
            None => truth,
        };
        let a = crate::planner::assess(robot, dynamics, &power, t).map_err(CliError::input)?;
        total += a.energy_j;
        segments.push(serde_json::json!({
            "duration_s": t.duration,
            "true_energy_j": a.energy_j,
            "predicted_energy_j": s.assessment.energy_j,
            "within_limits": a.within_limits,
            "violations": a.violations,
        }));
    }
    let mut dwell = 0.0;
    for (w, wp) in planned.waypoints.iter().enumerate() {
        if wp.dwell_s > 0.0 {
            let payload = planned
                .segments
                .get(
                    w.saturating_sub(1)
                        .min(planned.segments.len().saturating_sub(1)),
                )
                .and_then(|s| s.payload.as_ref());
            let with;
            let dynamics: &dyn InverseDynamics = match payload {
                Some(p) => {
                    with = WithPayload::new(truth, robot, p);
                    &with
                }
                None => truth,
            };
            dwell += cycle::holding_energy(dynamics, &power, &wp.q, wp.dwell_s);
        }
    }
    total += dwell;
    Ok(serde_json::json!({
        "kind": "cycle",
        "energy_model": model,
        "cycle_time_s": planned.cycle_time_s,
        "true_energy_j": total,
        "predicted_energy_j": planned.energy_j,
        "prediction_error_percent": 100.0 * (planned.energy_j - total) / total,
        "dwell_energy_j": dwell,
        "segments": segments,
    }))
}
