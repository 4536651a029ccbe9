//! `jouleplan fk`, `jouleplan ik` (JSON lines in and out) and `jouleplan bench-ik`.

use std::io::{BufRead, BufWriter, Write};
use std::path::PathBuf;
use std::time::Instant;

use clap::Args;
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};

use super::{CliError, io};
use crate::field::FieldPath;
use crate::kinematics::{Arm, IkSettings, IkSolution, KinematicsError, Pose, PoseSpec};

/// Forward kinematics: tool poses for joint vectors read from stdin.
///
/// Reads one JSON object per line, `{"q": [...]}` (rad), and writes one line
/// `{"pose": {"position_m": [x, y, z], "quaternion_wxyz": [w, x, y, z]}}` per input line: the
/// tool centre point (the flange without a `tool`) in the base frame of the D-H chain, m.
/// Blank lines are skipped. The first bad line stops the command with an error naming it.
#[derive(Debug, Args)]
#[command(
    after_help = "Example:\n  echo '{\"q\":[0,0,0,0,0,0]}' | jouleplan fk --robot fixtures/robots/food-robot-6dof.json"
)]
pub struct FkArgs {
    /// Robot description (JSON).
    #[arg(long, value_name = "FILE")]
    robot: PathBuf,
}

/// Inverse kinematics: every joint vector inside the limits that reaches each pose read from
/// stdin.
///
/// Reads one JSON object per line, `{"pose": {"position_m": [...], "quaternion_wxyz": [...]},
/// "seed": [...]}` (`seed`, rad, optional: solutions are then ordered by distance to it), and
/// writes one line `{"solutions": [{"q": [...], "position_error_m": .., "orientation_error_rad":
/// ..}, ...]}` per input line. An unreachable pose gives `{"solutions": [], "unreachable":
/// {"distance_m": .., "angle_rad": .., "closest_q": [...]}}` and the command goes on. Blank lines
/// are skipped; the first bad line stops the command with an error naming it and its field.
#[derive(Debug, Args)]
#[command(
    after_help = "Example:\n  echo '{\"pose\":{\"position_m\":[0.9294,-0.1447,-0.5594],\"quaternion_wxyz\":[0,1,0,0]}}' \\\n    | jouleplan ik --robot fixtures/robots/food-robot-6dof.json"
)]
pub struct IkArgs {
    /// Robot description (JSON) with 6 joints.
    #[arg(long, value_name = "FILE")]
    robot: PathBuf,
    /// Starts of the multi-start search (more finds small-basin branches more surely, slower).
    #[arg(long, default_value_t = IkSettings::default().starts)]
    starts: usize,
}

/// Measures inverse kinematics on random reachable poses: poses are the forward kinematics of
/// seeded random joint vectors inside the limits; reports how often the source joint vector is
/// among the solutions (recall), the time per call (median, 90th percentile, max) and the
/// largest residuals. Build with `--release`.
#[derive(Debug, Args)]
#[command(after_help = "Example:\n  cargo run --release -- bench-ik --poses 1000")]
pub struct BenchIkArgs {
    /// Robot description (JSON) with 6 joints.
    #[arg(
        long,
        value_name = "FILE",
        default_value = "fixtures/robots/food-robot-6dof.json"
    )]
    robot: PathBuf,
    /// Random poses.
    #[arg(long, default_value_t = 1000)]
    poses: usize,
    /// Seed of the random joint vectors.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Starts of the multi-start search (comma-separated: one run per value).
    #[arg(long, value_delimiter = ',', default_values_t = [IkSettings::default().starts])]
    starts: Vec<usize>,
    /// Levenberg-Marquardt iterations per start.
    #[arg(long, default_value_t = IkSettings::default().max_iterations)]
    max_iterations: usize,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct FkLine {
    q: Vec<f64>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct IkLine {
    pose: PoseSpec,
    #[serde(default)]
    seed: Option<Vec<f64>>,
}

/// Parses one line, naming the field a shape error is at.
fn parse<T: DeserializeOwned>(number: usize, line: &str) -> Result<T, CliError> {
    let de = &mut serde_json::Deserializer::from_str(line);
    serde_path_to_error::deserialize(de).map_err(|e| {
        let path = e.path().to_string();
        let inner = e.into_inner();
        if path == "." || path.is_empty() {
            CliError::input(format!("line {number}: {inner}"))
        } else {
            CliError::input(format!("line {number}: {path}: {inner}"))
        }
    })
}

/// Runs `each` on every non-blank stdin line and prints what it returns, one line each.
fn json_lines(
    mut each: impl FnMut(usize, &str) -> Result<String, CliError>,
) -> Result<(), CliError> {
    let stdin = std::io::stdin().lock();
    let mut out = BufWriter::new(std::io::stdout().lock());
    for (index, line) in stdin.lines().enumerate() {
        let number = index + 1;
        let line =
            line.map_err(|e| CliError::other(format!("line {number}: cannot read stdin: {e}")))?;
        if line.trim().is_empty() {
            continue;
        }
        let answer = each(number, &line)?;
        writeln!(out, "{answer}")
            .map_err(|e| CliError::other(format!("cannot write to stdout: {e}")))?;
    }
    out.flush()
        .map_err(|e| CliError::other(format!("cannot write to stdout: {e}")))
}

/// One output line of `ik` (fields in this order).
#[derive(Serialize)]
struct IkOut<'a> {
    solutions: &'a [IkSolution],
    #[serde(skip_serializing_if = "Option::is_none")]
    unreachable: Option<Unreachable<'a>>,
}

#[derive(Serialize)]
struct Unreachable<'a> {
    distance_m: f64,
    angle_rad: f64,
    closest_q: &'a [f64],
}

fn to_line(value: &impl Serialize) -> Result<String, CliError> {
    serde_json::to_string(value).map_err(CliError::other)
}

fn line_error(number: usize, e: KinematicsError) -> CliError {
    CliError::input(format!("line {number}: {e}"))
}

pub fn fk(args: &FkArgs) -> Result<(), CliError> {
    let arm = Arm::new(&io::load_robot(&args.robot)?);
    json_lines(|number, line| {
        let FkLine { q } = parse(number, line)?;
        let pose = arm.fk(&q).map_err(|e| line_error(number, e))?;
        to_line(&serde_json::json!({ "pose": pose }))
    })
}

pub fn ik(args: &IkArgs) -> Result<(), CliError> {
    let arm = Arm::new(&io::load_robot(&args.robot)?);
    let settings = IkSettings {
        starts: args.starts,
        ..IkSettings::default()
    };
    json_lines(|number, line| {
        let IkLine { pose, seed } = parse(number, line)?;
        let pose =
            Pose::from_spec(&pose, &FieldPath::key("pose")).map_err(|e| line_error(number, e))?;
        match arm.ik(&pose, seed.as_deref(), &settings) {
            Ok(solutions) => to_line(&IkOut {
                solutions: &solutions,
                unreachable: None,
            }),
            Err(KinematicsError::Unreachable {
                distance_m,
                angle_rad,
                closest_q,
            }) => to_line(&IkOut {
                solutions: &[],
                unreachable: Some(Unreachable {
                    distance_m,
                    angle_rad,
                    closest_q: &closest_q,
                }),
            }),
            Err(e) => Err(line_error(number, e)),
        }
    })
}

pub fn bench(args: &BenchIkArgs) -> Result<(), CliError> {
    let robot = io::load_robot(&args.robot)?;
    let arm = Arm::new(&robot);
    let (lo, hi) = robot.position_limits();
    let mut rng = ChaCha8Rng::seed_from_u64(args.seed);
    let sources: Vec<Vec<f64>> = (0..args.poses)
        .map(|_| {
            lo.iter()
                .zip(&hi)
                .map(|(&l, &h)| rng.random_range(l..h))
                .collect()
        })
        .collect();
    let mut poses = Vec::with_capacity(sources.len());
    for q in &sources {
        poses.push(arm.fk(q).map_err(CliError::input)?);
    }
    let mut report = Vec::new();
    for &starts in &args.starts {
        let settings = IkSettings {
            starts,
            max_iterations: args.max_iterations,
            ..IkSettings::default()
        };
        let mut times = Vec::with_capacity(poses.len());
        let (mut found, mut unreachable, mut branches) = (0usize, 0usize, 0usize);
        let (mut worst_m, mut worst_rad) = (0.0f64, 0.0f64);
        let mut missed = Vec::new();
        for (k, (q, pose)) in sources.iter().zip(&poses).enumerate() {
            let t0 = Instant::now();
            let answer = arm.ik(pose, None, &settings);
            times.push(t0.elapsed().as_secs_f64());
            match answer {
                Ok(solutions) => {
                    branches += solutions.len();
                    for s in &solutions {
                        worst_m = worst_m.max(s.position_error_m);
                        worst_rad = worst_rad.max(s.orientation_error_rad);
                    }
                    if solutions
                        .iter()
                        .any(|s| s.q.iter().zip(q).all(|(a, b)| (a - b).abs() <= 1e-6))
                    {
                        found += 1;
                    } else if missed.len() < 5 {
                        missed.push(k);
                    }
                }
                Err(_) => {
                    unreachable += 1;
                    if missed.len() < 5 {
                        missed.push(k);
                    }
                }
            }
        }
        times.sort_by(f64::total_cmp);
        let at = |f: f64| times[((times.len() as f64 - 1.0) * f).round() as usize] * 1e3;
        let n = poses.len().max(1) as f64;
        report.push(serde_json::json!({
            "starts": starts,
            "max_iterations": args.max_iterations,
            "poses": poses.len(),
            "recall": found as f64 / n,
            "source_found": found,
            "unreachable": unreachable,
            "mean_solutions": branches as f64 / n,
            "median_ms": if times.is_empty() { 0.0 } else { at(0.5) },
            "p90_ms": if times.is_empty() { 0.0 } else { at(0.9) },
            "max_ms": if times.is_empty() { 0.0 } else { at(1.0) },
            "worst_position_error_m": worst_m,
            "worst_orientation_error_rad": worst_rad,
            "first_missed_poses": missed,
        }));
    }
    let text = serde_json::to_string_pretty(&report).map_err(CliError::other)? + "\n";
    io::write_output(None, &text)
}
