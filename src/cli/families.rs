//! `jouleplan bench-families`: the energy the richer trajectory families save over the quartic.

use std::path::PathBuf;

use clap::Args;

use super::{CliError, io};
use crate::dynamics::{InverseDynamics, RigidBodyModel};
use crate::energy::EnergyModel;
use crate::experiment::families;
use crate::identify::model::ModelDocument;
use crate::planner::{DomainPolicy, OptimizerSpec};
use crate::trajectory::RestToRest;

/// Plans random moves of a robot with known dynamics in the quartic family and in richer
/// degree-N families, scores every plan on the true dynamics and prints a Markdown table of
/// true energies and savings (against the quartic optimum and the cubic) with solve times.
#[derive(Debug, Args)]
#[command(
    after_help = "Example:\n  jouleplan bench-families --robot fixtures/robots/food-robot-6dof.json --moves 8 \\\n    --degrees 6,8,10 --duration-range 2,10"
)]
pub struct FamiliesArgs {
    /// Robot description (JSON) with known_dynamics.
    #[arg(long, value_name = "FILE")]
    robot: PathBuf,
    /// Plan with this identified model instead of the known dynamics (scores stay true).
    #[arg(long, value_name = "FILE")]
    model: Option<PathBuf>,
    /// Plan with the known dynamics, but inside this identified model's training data as a
    /// plan from it would be (`--outside-model-domain` applies as for that model): the best the
    /// model's fence allows, to compare that model's plans with.
    #[arg(long, value_name = "FILE", conflicts_with = "model")]
    fenced_like: Option<PathBuf>,
    /// Number of random moves.
    #[arg(long, default_value_t = 8)]
    moves: usize,
    /// Seed of the moves (and of the searches).
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Degrees to compare with the quartic.
    #[arg(long, value_delimiter = ',', default_value = "6,8,10")]
    degrees: Vec<usize>,
    /// Move-time range TMIN,TMAX (s) the random durations are drawn from.
    #[arg(long, value_delimiter = ',', default_value = "2,10")]
    duration_range: Vec<f64>,
    /// paper, mechanical or electrical.
    #[arg(long, default_value = "paper")]
    energy_model: String,
    /// Refinement iterations (default: the planner's).
    #[arg(long)]
    refine_iterations: Option<usize>,
    /// End conditions of the richer degrees: velocity (zero end velocities, the default) or
    /// acceleration (zero end velocities and accelerations; degrees 6 to 12). The quartic
    /// column is always the paper's.
    #[arg(long, value_name = "REST", default_value = "velocity")]
    rest_to_rest: String,
    /// With --model or --fenced-like: whether plans may leave the model's coverage: auto
    /// (default: avoid for a black-box model, allow for a physical or grey-box one), avoid or
    /// allow.
    #[arg(long, value_name = "POLICY")]
    outside_model_domain: Option<String>,
    /// Print the full comparison as JSON instead of the table.
    #[arg(long)]
    json: bool,
}

pub fn run(args: &FamiliesArgs) -> Result<(), CliError> {
    let robot = io::load_robot(&args.robot)?;
    let truth = RigidBodyModel::new(&robot).map_err(CliError::input)?;
    let load = |path: &PathBuf| -> Result<ModelDocument, CliError> {
        ModelDocument::from_json(&io::read_text(path)?)
            .map_err(|e| CliError::input(format!("{}: {e}", path.display())))
    };
    let model = args.model.as_ref().map(load).transpose()?;
    let fence = args.fenced_like.as_ref().map(load).transpose()?;
    let fenced;
    let planning: &dyn InverseDynamics = match (&model, &fence) {
        (Some(m), _) => m,
        (None, Some(f)) => {
            fenced = families::FencedLike {
                dynamics: &truth,
                fence: f,
            };
            &fenced
        }
        (None, None) => &truth,
    };
    let energy_model = EnergyModel::parse(&args.energy_model).ok_or_else(|| {
        CliError::input(format!(
            "--energy-model {:?}: expected paper, mechanical or electrical",
            args.energy_model
        ))
    })?;
    let &[lo, hi] = args.duration_range.as_slice() else {
        return Err(CliError::input(
            "--duration-range: expected two values TMIN,TMAX (s)",
        ));
    };
    if !(lo.is_finite() && hi.is_finite() && 0.0 < lo && lo <= hi) {
        return Err(CliError::input(format!(
            "--duration-range: expected 0 < TMIN <= TMAX, got {lo},{hi}"
        )));
    }
    if !(1..=1000).contains(&args.moves) {
        return Err(CliError::input("--moves: must be 1 to 1000"));
    }
    let defaults = OptimizerSpec::default();
    let optimizer = OptimizerSpec {
        seed: args.seed,
        refine_iterations: args.refine_iterations.unwrap_or(defaults.refine_iterations),
        ..defaults
    };
    let outside_model_domain = args
        .outside_model_domain
        .as_deref()
        .map(|name| {
            DomainPolicy::parse(name).ok_or_else(|| {
                CliError::input(format!(
                    "--outside-model-domain {name:?}: expected auto, avoid or allow"
                ))
            })
        })
        .transpose()?
        .unwrap_or_default();
    let rest_to_rest = RestToRest::parse(&args.rest_to_rest).ok_or_else(|| {
        CliError::input(format!(
            "--rest-to-rest {:?}: expected velocity or acceleration",
            args.rest_to_rest
        ))
    })?;
    let moves = families::random_moves(&robot, args.moves, (lo, hi), args.seed);
    let comparison = families::compare(
        &robot,
        planning,
        &truth,
        &moves,
        &args.degrees,
        families::PlanSettings {
            energy_model,
            optimizer,
            outside_model_domain,
            rest_to_rest,
        },
    )
    .map_err(CliError::input)?;
    let text = if args.json {
        serde_json::to_string_pretty(&comparison).map_err(CliError::other)? + "\n"
    } else {
        families::render_markdown(&comparison)
    };
    io::write_output(None, &text)
}
