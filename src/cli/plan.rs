//! `jouleplan plan` and `jouleplan evaluate`.

use std::path::PathBuf;

use clap::Args;

use super::{CliError, io};
use crate::dynamics::RigidBodyModel;
use crate::energy::{EnergyModel, PowerModel};
use crate::kinematics::PoseSpec;
use crate::planner::{self, AlgorithmName, Cycle, OptimizerSpec, Plan, PlanSpec, Target};

/// Plans an energy-optimal point-to-point motion and prints the plan as JSON.
///
/// Each joint follows the paper's quartic with zero end velocities; IWOA (by default) picks
/// the free parameter of every joint (and the duration, with --duration-range) to minimise the
/// energy predicted by a trained model (--model) or by the robot's known dynamics
/// (--known-dynamics). With --polynomial-degree N > 4 the quartic optimum is then refined in
/// the degree-N family (N - 3 free coefficients per joint).
#[derive(Debug, Args)]
#[command(
    after_help = "Examples:\n  jouleplan plan --robot fixtures/robots/food-robot-6dof.json --known-dynamics \\\n    --start 0,0.2,-0.8,-0.5,0.3,-1.0 --goal 1.2,1.0,0,0.6,1.2,1.5 --duration 3\n  jouleplan plan --robot fixtures/robots/food-robot-6dof.json --known-dynamics \\\n    --start 0,0.2,-0.8,-0.5,0.3,-1.0 --duration 3 \\\n    --goal-pose '{\"position_m\": [1.12166, 0.343837, -0.123673], \"quaternion_wxyz\": [0.294825, -0.735005, 0.586406, -0.17022]}'"
)]
pub struct PlanArgs {
    /// Robot description (JSON).
    #[arg(long, value_name = "FILE")]
    robot: PathBuf,
    /// A trained model document (from `jouleplan train`).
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
    /// Start configuration, comma-separated (rad unless --degrees).
    #[arg(
        long,
        value_delimiter = ',',
        allow_hyphen_values = true,
        required_unless_present = "start_pose",
        conflicts_with = "start_pose"
    )]
    start: Vec<f64>,
    /// Start as a tool pose instead, JSON: '{"position_m": [x, y, z], "quaternion_wxyz": [w, x,
    /// y, z]}' (m, base frame). Every inverse-kinematics branch is planned.
    #[arg(long, value_name = "POSE")]
    start_pose: Option<String>,
    /// Goal configuration, comma-separated (rad unless --degrees).
    #[arg(
        long,
        value_delimiter = ',',
        allow_hyphen_values = true,
        required_unless_present = "goal_pose",
        conflicts_with = "goal_pose"
    )]
    goal: Vec<f64>,
    /// Goal as a tool pose instead, JSON like --start-pose: every inverse-kinematics branch is
    /// planned and the least-energy plan printed, with the branches compared in `branches`.
    #[arg(long, value_name = "POSE")]
    goal_pose: Option<String>,
    /// Fixed move time, s.
    #[arg(
        long,
        required_unless_present = "duration_range",
        conflicts_with = "duration_range"
    )]
    duration: Option<f64>,
    /// Move-time range TMIN,TMAX (s), searched together with the trajectory.
    #[arg(long, value_delimiter = ',', value_name = "TMIN,TMAX")]
    duration_range: Option<Vec<f64>>,
    /// paper, mechanical or electrical.
    #[arg(long, default_value = "paper")]
    energy_model: String,
    /// iwoa, woa or cuckoo.
    #[arg(long, default_value = "iwoa")]
    optimizer: String,
    /// Whales.
    #[arg(long)]
    population: Option<usize>,
    /// Iterations.
    #[arg(long)]
    iterations: Option<usize>,
    /// Seed of the search.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Skip the refinement after the swarm (pair grid and coordinate polish).
    #[arg(long)]
    no_polish: bool,
    /// Gradient iterations of the refinement in a richer family (--polynomial-degree above
    /// 4); 0 keeps the quartic optimum (default: the planner's).
    #[arg(long, value_name = "N")]
    refine_iterations: Option<usize>,
    /// Include samples of t, q, qd, qdd, tau, power every this many seconds.
    #[arg(long, value_name = "S")]
    sample_period: Option<f64>,
    /// Degree of the trajectory family, 4 (the paper's quartic) to 12.
    #[arg(long, value_name = "N")]
    polynomial_degree: Option<usize>,
    /// End conditions besides start and goal: velocity (zero end velocities) or acceleration
    /// (zero end velocities and accelerations; degree 6 to 12).
    #[arg(long, value_name = "REST")]
    rest_to_rest: Option<String>,
    /// The controller's tick, s (e.g. 0.004): rounds the duration up to whole ticks and adds
    /// samples on them.
    #[arg(long, value_name = "S")]
    control_period: Option<f64>,
    /// With an identified model that carries its training data's coverage: avoid keeps the
    /// plan inside its ranges of q and qd when the move allows; allow does not; auto (default)
    /// avoids for a black-box model (iwoa-rbf, woa-rbf, bp) and allows for grey-box and physical.
    #[arg(long, value_name = "POLICY")]
    outside_model_domain: Option<String>,
    /// Start and goal are in degrees.
    #[arg(long)]
    degrees: bool,
    /// Write the plan here instead of stdout.
    #[arg(short = 'o', long, value_name = "FILE")]
    output: Option<PathBuf>,
}

pub fn run(args: &PlanArgs) -> Result<(), CliError> {
    let robot = io::load_robot(&args.robot)?;
    let dynamics = super::cycle::load_dynamics(&robot, args.known_dynamics, args.model.as_ref())?;
    let to_rad = |v: &[f64]| -> Vec<f64> {
        if args.degrees {
            v.iter().map(|d| d.to_radians()).collect()
        } else {
            v.to_vec()
        }
    };
    let algorithm = AlgorithmName::parse(&args.optimizer).ok_or_else(|| {
        CliError::input(format!(
            "--optimizer {:?}: expected iwoa, woa or cuckoo",
            args.optimizer
        ))
    })?;
    let duration_range_s = match args.duration_range.as_deref() {
        None => None,
        Some(&[lo, hi]) => Some([lo, hi]),
        Some(v) => {
            return Err(CliError::input(format!(
                "--duration-range: expected two values TMIN,TMAX (s), got {}",
                v.len()
            )));
        }
    };
    let target = |pose: &Option<String>, flag: &str, q: &[f64]| -> Result<Target, CliError> {
        match pose {
            Some(text) => serde_json::from_str::<PoseSpec>(text)
                .map(Target::Pose)
                .map_err(|e| CliError::input(format!("{flag}: {e}"))),
            None => Ok(Target::Joints(to_rad(q))),
        }
    };
    let defaults = OptimizerSpec::default();
    let spec = PlanSpec {
        start: target(&args.start_pose, "--start-pose", &args.start)?,
        goal: target(&args.goal_pose, "--goal-pose", &args.goal)?,
        duration_s: args.duration,
        duration_range_s,
        energy_model: args.energy_model.clone(),
        regeneration: None,
        optimizer: OptimizerSpec {
            algorithm,
            population: args.population.unwrap_or(defaults.population),
            iterations: args.iterations.unwrap_or(defaults.iterations),
            seed: args.seed,
            polish: !args.no_polish,
            refine_iterations: args.refine_iterations.unwrap_or(defaults.refine_iterations),
            ..defaults
        },
        sample_period_s: args.sample_period,
        time_weight: 0.0,
        polynomial_degree: args.polynomial_degree,
        rest_to_rest: args.rest_to_rest.clone(),
        control_period_s: args.control_period,
        outside_model_domain: args.outside_model_domain.clone(),
    };
    let task = spec.to_task().map_err(CliError::input)?;
    let plan =
        planner::plan_task(&robot, dynamics.as_ref(), &task, None).map_err(CliError::input)?;
    let text = serde_json::to_string_pretty(&plan).map_err(CliError::other)? + "\n";
    io::write_output(args.output.as_deref(), &text)
}

/// Scores a plan on the robot's known dynamics (the "real" robot): true energy, peaks and
/// limit violations. This is how a plan made from an identified model is judged.
#[derive(Debug, Args)]
pub struct EvaluateArgs {
    /// Robot description (JSON) with known_dynamics.
    #[arg(long, value_name = "FILE")]
    robot: PathBuf,
    /// A plan written by `jouleplan plan` (or returned by the API).
    #[arg(long, value_name = "FILE")]
    plan: PathBuf,
    /// paper, mechanical or electrical (default: the plan's own).
    #[arg(long)]
    energy_model: Option<String>,
}

pub fn evaluate(args: &EvaluateArgs) -> Result<(), CliError> {
    let robot = io::load_robot(&args.robot)?;
    let truth = RigidBodyModel::new(&robot).map_err(CliError::input)?;
    let text = io::read_text(&args.plan)?;
    let chosen = match &args.energy_model {
        Some(name) => Some(EnergyModel::parse(name).ok_or_else(|| {
            CliError::input(format!(
                "--energy-model {name:?}: expected paper, mechanical or electrical"
            ))
        })?),
        None => None,
    };
    let document: serde_json::Value = serde_json::from_str(&text)
        .map_err(|e| CliError::input(format!("{}: {e}", args.plan.display())))?;
    if document.get("waypoints").is_some() {
        let planned: Cycle = serde_json::from_value(document)
            .map_err(|e| CliError::input(format!("{}: {e}", args.plan.display())))?;
        let out = super::cycle::evaluate(&robot, &truth, &planned, chosen)?;
        return io::write_output(
            None,
            &(serde_json::to_string_pretty(&out).map_err(CliError::other)? + "\n"),
        );
    }
    let plan: Plan = serde_json::from_value(document)
        .map_err(|e| CliError::input(format!("{}: {e}", args.plan.display())))?;
    let model = chosen.unwrap_or(plan.energy_model);
    let traj = plan
        .trajectory()
        .map_err(|e| CliError::input(format!("{}: {e}", args.plan.display())))?;
    let power = PowerModel::new(&robot, model).map_err(CliError::input)?;
    let assessment = planner::assess(&robot, &truth, &power, &traj).map_err(CliError::input)?;
    let out = serde_json::json!({
        "energy_model": model,
        "duration_s": traj.duration,
        "true_energy_j": assessment.energy_j,
        "predicted_energy_j": plan.energy_j,
        "prediction_error_percent": 100.0 * (plan.energy_j - assessment.energy_j) / assessment.energy_j,
        "assessment": assessment,
    });
    io::write_output(
        None,
        &(serde_json::to_string_pretty(&out).map_err(CliError::other)? + "\n"),
    )
}
