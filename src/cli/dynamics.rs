//! `jouleplan dynamics`: ground-truth inverse dynamics for states read from stdin.

use std::io::{BufRead, BufWriter, Write};
use std::path::PathBuf;

use clap::Args;
use serde::Deserialize;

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

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct StateLine {
    q: Vec<f64>,
    qd: Vec<f64>,
    qdd: Vec<f64>,
    #[serde(default, rename = "t")]
    _t: Option<f64>,
    #[serde(default, rename = "tau")]
    _tau: Option<Vec<f64>>,
}

pub fn run(args: &DynamicsArgs) -> Result<(), CliError> {
    let robot = io::load_robot(&args.robot)?;
    let model = RigidBodyModel::new(&robot).map_err(CliError::input)?;
    let n = model.dof();
    let stdin = std::io::stdin().lock();
    let mut out = BufWriter::new(std::io::stdout().lock());
    let mut tau = vec![0.0; n];
    for (index, line) in stdin.lines().enumerate() {
        let number = index + 1;
        let line =
            line.map_err(|e| CliError::other(format!("line {number}: cannot read stdin: {e}")))?;
        if line.trim().is_empty() {
            continue;
        }
        let state: StateLine = serde_json::from_str(&line)
            .map_err(|e| CliError::input(format!("line {number}: {e}")))?;
        for (name, v) in [("q", &state.q), ("qd", &state.qd), ("qdd", &state.qdd)] {
            if v.len() != n {
                return Err(CliError::input(format!(
                    "line {number}: {name} has {} entries, the robot has {n} joints",
                    v.len()
                )));
            }
            if let Some(i) = v.iter().position(|x| !x.is_finite()) {
                return Err(CliError::input(format!(
                    "line {number}: {name}[{i}] is not finite"
                )));
            }
        }
        if args.rigid {
            model.rigid_torque(&state.q, &state.qd, &state.qdd, &mut tau);
        } else {
            model.torque(&state.q, &state.qd, &state.qdd, &mut tau);
        }
        let text = serde_json::json!({ "tau": tau }).to_string();
        writeln!(out, "{text}")
            .map_err(|e| CliError::other(format!("cannot write to stdout: {e}")))?;
    }
    out.flush()
        .map_err(|e| CliError::other(format!("cannot write to stdout: {e}")))
}
