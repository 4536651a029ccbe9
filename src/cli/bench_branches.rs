//! `jouleplan bench-branches`: on pose-to-pose moves, the energy of the least-energy
//! inverse-kinematics branch against the branch nearest the start configuration.

use std::path::PathBuf;
use std::time::Instant;

use clap::Args;
use serde::{Deserialize, Serialize};

use super::{CliError, io};
use crate::energy::EnergyModel;
use crate::kinematics::Arm;
use crate::planner::{
    self, DomainPolicy, DurationSpec, OptimizerSpec, PlanRequest, PlanTask, Target,
};
use crate::trajectory::PolyFamily;

/// Plan pose-to-pose moves through every inverse-kinematics branch of the goal pose and print
/// a Markdown table: the least-energy branch against the one nearest the start configuration.
///
/// Each move of the file is a start and a goal joint vector and a duration; the goal pose is
/// the forward kinematics of the goal joint vector (so it is reachable), the robot starts at
/// the start joint vector. Known dynamics unless --model, `paper` energy model, default
/// optimiser settings. A last column plans the start as a pose too (every branch pair).
#[derive(Debug, Args)]
#[command(
    after_help = "Example:\n  jouleplan bench-branches --robot fixtures/robots/food-robot-6dof.json \\\n    --moves fixtures/poses/branch-moves.json"
)]
pub struct BenchBranchesArgs {
    /// Robot description (JSON).
    #[arg(long, value_name = "FILE")]
    robot: PathBuf,
    /// Identified model document; without it the robot's known dynamics plan.
    #[arg(long, value_name = "FILE")]
    model: Option<PathBuf>,
    /// The moves: `{"moves": [{"name", "start": [...], "goal": [...], "duration_s"}, ...]}`.
    #[arg(long, value_name = "FILE")]
    moves: PathBuf,
    /// Print every move's figures as JSON instead of the table.
    #[arg(long)]
    json: bool,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct MovesFile {
    #[serde(default)]
    #[allow(dead_code)]
    description: Option<String>,
    moves: Vec<MoveSpec>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct MoveSpec {
    name: String,
    /// rad.
    start: Vec<f64>,
    /// rad; the goal pose is its forward kinematics.
    goal: Vec<f64>,
    duration_s: f64,
}

/// One move's figures.
#[derive(Debug, Serialize)]
struct Row {
    name: String,
    goal_branches: usize,
    feasible_branches: usize,
    nearest_energy_j: Option<f64>,
    best_energy_j: f64,
    best_branch: usize,
    saving_percent: Option<f64>,
    pose_to_pose_pairs: usize,
    pose_to_pose_energy_j: Option<f64>,
    solve_ms: f64,
}

fn request(start: &[f64], duration_s: f64) -> PlanRequest {
    PlanRequest {
        start: start.to_vec(),
        goal: Vec::new(),
        duration: DurationSpec::Fixed(duration_s),
        energy_model: EnergyModel::Paper,
        optimizer: OptimizerSpec::default(),
        sample_period_s: None,
        time_weight: 0.0,
        family: PolyFamily::paper(),
        control_period_s: None,
        outside_model_domain: DomainPolicy::default(),
    }
}

pub fn run(args: &BenchBranchesArgs) -> Result<(), CliError> {
    let robot = io::load_robot(&args.robot)?;
    let dynamics = super::cycle::load_dynamics(&robot, args.model.is_none(), args.model.as_ref())?;
    let text = io::read_text(&args.moves)?;
    let file: MovesFile = serde_json::from_str(&text)
        .map_err(|e| CliError::input(format!("{}: {e}", args.moves.display())))?;
    let arm = Arm::new(&robot);
    let mut rows = Vec::with_capacity(file.moves.len());
    for (k, m) in file.moves.iter().enumerate() {
        let at =
            |e: &dyn std::fmt::Display| CliError::input(format!("moves[{k}] ({}): {e}", m.name));
        let goal_pose = arm.fk(&m.goal).map_err(|e| at(&e))?.to_spec();
        let start_pose = arm.fk(&m.start).map_err(|e| at(&e))?.to_spec();
        let task = PlanTask {
            start: Target::Joints(m.start.clone()),
            goal: Target::Pose(goal_pose),
            request: request(&m.start, m.duration_s),
        };
        let started = Instant::now();
        let plan =
            planner::plan_task(&robot, dynamics.as_ref(), &task, None).map_err(|e| at(&e))?;
        let solve_ms = started.elapsed().as_secs_f64() * 1e3;
        let report = plan
            .branches
            .as_ref()
            .ok_or_else(|| at(&"the plan has no branch report"))?;
        let nearest_energy_j = report.compared.first().and_then(|b| b.energy_j);
        let both = PlanTask {
            start: Target::Pose(start_pose),
            goal: Target::Pose(goal_pose),
            request: request(&[], m.duration_s),
        };
        let pose_to_pose = planner::plan_task(&robot, dynamics.as_ref(), &both, None).ok();
        rows.push(Row {
            name: m.name.clone(),
            goal_branches: report.goal_solutions.unwrap_or(0),
            feasible_branches: report.compared.iter().filter(|b| b.feasible).count(),
            nearest_energy_j,
            best_energy_j: plan.energy_j,
            best_branch: report.chosen,
            saving_percent: nearest_energy_j.map(|e| 100.0 * (e - plan.energy_j) / e),
            pose_to_pose_pairs: pose_to_pose
                .as_ref()
                .and_then(|p| p.branches.as_ref())
                .map_or(0, |b| b.compared.len()),
            pose_to_pose_energy_j: pose_to_pose.as_ref().map(|p| p.energy_j),
            solve_ms,
        });
    }
    if args.json {
        let text = serde_json::to_string_pretty(&rows).map_err(CliError::other)? + "\n";
        return io::write_output(None, &text);
    }
    println!(
        "| move | T, s | goal branches (feasible) | nearest branch | least-energy branch | saving | both ends poses: best pair | solve, ms |"
    );
    println!("|---|---|---|---|---|---|---|---|");
    for (row, m) in rows.iter().zip(&file.moves) {
        let j = |v: Option<f64>| v.map_or("infeasible".to_owned(), |v| format!("{v:.1} J"));
        println!(
            "| {} | {:.1} | {} ({}) | {} | {:.1} J (branch {}) | {} | {} | {:.0} |",
            row.name,
            m.duration_s,
            row.goal_branches,
            row.feasible_branches,
            j(row.nearest_energy_j),
            row.best_energy_j,
            row.best_branch,
            row.saving_percent
                .map_or("-".to_owned(), |s| format!("{s:.1} %")),
            j(row.pose_to_pose_energy_j),
            row.solve_ms,
        );
    }
    Ok(())
}
