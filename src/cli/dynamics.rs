//! `jouleplan dynamics`: ground-truth inverse dynamics for states read from stdin.

use std::path::PathBuf;

use clap::Args;

use super::{CliError, io};
use crate::dynamics::RigidBodyModel;

/// Computes joint torques with the robot's known dynamics (Newton-Euler).
///
/// Reads one JSON object per line from stdin, `{"q": [...], "qd": [...], "qdd": [...]}` (rad,
/// rad/s, rad/s^2; extra `t` and `tau` fields are accepted and ignored, so the output of
/// `jouleplan simulate --format jsonl` can be piped in), and writes one line `{"tau": [...]}`
/// (N*m) per input line. Blank lines are skipped. The first bad line stops the command with an
/// error naming it.
#[derive(Debug, Args)]
#[command(
    after_help = "Example:\n  echo '{\"q\":[0,0,0,0,0.5,0],\"qd\":[0,0,0,0,0,0],\"qdd\":[0,0,0,0,0,0]}' \\\n    | jouleplan dynamics --robot fixtures/robots/food-robot-6dof.json"
)]
pub struct DynamicsArgs {
    /// Robot description (JSON) with known_dynamics.
    #[arg(long, value_name = "FILE")]
    robot: PathBuf,
    /// Only the rigid-body part M qdd + C qd + G (no armature, no friction).
    #[arg(long)]
    rigid: bool,
}

pub fn run(args: &DynamicsArgs) -> Result<(), CliError> {
    let robot = io::load_robot(&args.robot)?;
    let model = RigidBodyModel::new(&robot).map_err(CliError::input)?;
    let n = model.dof();
    let mut tau = vec![0.0; n];
    io::answer_state_lines(n, "the robot", |state| {
        if args.rigid {
            model.rigid_torque(&state.q, &state.qd, &state.qdd, &mut tau);
        } else {
            model.torque(&state.q, &state.qd, &state.qdd, &mut tau);
        }
        serde_json::json!({ "tau": tau })
    })
}
