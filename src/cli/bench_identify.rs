//! `jouleplan bench-identify`: how identified models hold off their training data.
//!
//! For each method: train on the first part of a dataset's record (the model never sees the
//! rest), then measure
//!
//! * on the held-out rest of the record (measured torques): nRMSE (RMSE over the pooled
//!   standard deviation of the measured torques) and the peak ratio (largest |predicted
//!   torque| over the largest |measured torque| of the same joint, worst joint);
//! * on states along random point-to-point moves inside the limits (quintic rest-to-rest,
//!   torques from the known dynamics): the same two figures against the true torques;
//! * optionally, planning: for random moves, a plan made with the model and one made with the
//!   known dynamics (same optimiser settings, same fixed duration), both scored on the known
//!   dynamics; the excess true energy of the model's plan over the known-dynamics plan.

use std::path::PathBuf;

use clap::Args;
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use super::{CliError, io};
use crate::dataset;
use crate::dynamics::{InverseDynamics, RigidBodyModel};
use crate::energy::PowerModel;
use crate::identify::model::Method;
use crate::identify::pipeline::{self, Preset, TrainingRequest};
use crate::identify::{Errors, SampleSet, Samples, SplitKind};
use crate::planner::{self, OptimizerSpec, PlanSpec};
use crate::robot::Robot;

/// Trains methods on the first part of a record and measures them off it.
#[derive(Debug, Args)]
#[command(
    after_help = "Example:\n  jouleplan simulate --robot fixtures/robots/food-robot-6dof.json --samples 2500 --period 0.004 --base-period 10 --noise-tau 0.1 --noise-q 1e-5 --estimate-derivatives --derivative-window 5 -o short.csv\n  jouleplan bench-identify --robot fixtures/robots/food-robot-6dof.json --dataset short.csv --methods grey-box,iwoa-rbf,physical,bp"
)]
pub struct BenchIdentifyArgs {
    /// Robot description (JSON) with known_dynamics.
    #[arg(long, value_name = "FILE")]
    robot: PathBuf,
    /// Dataset file (.csv or .json), in record order.
    #[arg(long, value_name = "FILE")]
    dataset: PathBuf,
    /// Methods, comma-separated.
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "grey-box,iwoa-rbf,physical,bp"
    )]
    methods: Vec<Method>,
    /// Fraction of the record (from its start) the models are trained on.
    #[arg(long, default_value_t = 0.7)]
    train_fraction: f64,
    /// How the training part is split into training, validation and test sets.
    #[arg(long, default_value = "time")]
    split: SplitKind,
    /// Budget preset of the RBF and BP methods.
    #[arg(long, default_value = "default", value_parser = parse_preset)]
    preset: Preset,
    /// Seed of training and of the random moves.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Random point-to-point moves whose states are predicted.
    #[arg(long, default_value_t = 40)]
    ptp_moves: usize,
    /// Random moves planned with each model and with the known dynamics (0 = none).
    #[arg(long, default_value_t = 0)]
    plan_moves: usize,
    /// Trajectory family degree of those plans (4: the paper's quartic).
    #[arg(long, value_name = "N")]
    polynomial_degree: Option<usize>,
    /// Whether those plans may leave the model's coverage: auto (default), avoid or allow.
    #[arg(long, value_name = "POLICY")]
    outside_model_domain: Option<String>,
    /// Keep the RBF search box's fixed ridge floor (the trainer before the noise-tied floor;
    /// without it the floor is on for every RBF method, which is the grey-box default and
    /// opt-in for iwoa-rbf / woa-rbf in `train`).
    #[arg(long)]
    no_noise_floor: bool,
    /// Print JSON instead of a table.
    #[arg(long)]
    json: bool,
}

fn parse_preset(s: &str) -> Result<Preset, String> {
    match s {
        "default" => Ok(Preset::Default),
        "paper" => Ok(Preset::Paper),
        _ => Err(format!("unknown preset {s:?}: expected default or paper")),
    }
}

/// One method's figures.
#[derive(Debug, Clone, Serialize)]
pub struct BenchRow {
    pub method: Method,
    pub training_time_s: f64,
    /// Test error of the model's own split (inside the training part).
    pub own_test_relative: Option<f64>,
    pub held_out_relative: Option<f64>,
    pub held_out_peak_ratio: Option<f64>,
    pub ptp_relative: Option<f64>,
    pub ptp_peak_ratio: Option<f64>,
    /// Fraction of the point-to-point states outside the model's coverage.
    pub ptp_outside_fraction: Option<f64>,
    /// Per planned move, percent more true energy than the known-dynamics plan.
    pub plan_excess_percent: Vec<f64>,
}

/// Quintic rest-to-rest moves between random configurations inside 90 % of the limits,
/// `per_move` states each, the move times respecting the ratings.
fn ptp_states(robot: &Robot, moves: usize, per_move: usize, seed: u64) -> SampleSet {
    let truth = RigidBodyModel::new(robot).ok();
    let n = robot.dof();
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x9e37_79b9_7f4a_7c15);
    let mut set = SampleSet {
        dof: n,
        ..SampleSet::default()
    };
    let mut tau = vec![0.0; n];
    for _ in 0..moves {
        let (start, goal) = random_move(robot, &mut rng);
        let t = quintic_duration(robot, &start, &goal) * 1.2;
        for k in 0..per_move {
            let s = (k as f64 + 0.5) / per_move as f64;
            let (p, v, a) = (
                s * s * s * (10.0 - 15.0 * s + 6.0 * s * s),
                30.0 * s * s * (1.0 - s) * (1.0 - s) / t,
                60.0 * s * (1.0 - s) * (1.0 - 2.0 * s) / (t * t),
            );
            let q: Vec<f64> = (0..n)
                .map(|j| start[j] + p * (goal[j] - start[j]))
                .collect();
            let qd: Vec<f64> = (0..n).map(|j| v * (goal[j] - start[j])).collect();
            let qdd: Vec<f64> = (0..n).map(|j| a * (goal[j] - start[j])).collect();
            if let Some(m) = &truth {
                m.torque(&q, &qd, &qdd, &mut tau);
            }
            set.q.extend(&q);
            set.qd.extend(&qd);
            set.qdd.extend(&qdd);
            set.tau.extend(&tau);
        }
    }
    set
}

fn random_move(robot: &Robot, rng: &mut ChaCha8Rng) -> (Vec<f64>, Vec<f64>) {
    let mut draw = || -> Vec<f64> {
        robot
            .joints()
            .iter()
            .map(|j| {
                let (c, w) = (
                    0.5 * (j.limits.q_min + j.limits.q_max),
                    0.45 * (j.limits.q_max - j.limits.q_min),
                );
                c + w * rng.random_range(-1.0..1.0)
            })
            .collect()
    };
    let start = draw();
    let goal = draw();
    (start, goal)
}

/// The shortest quintic move time within the ratings (peak velocity `1.875 |D| / T`, peak
/// acceleration `5.774 |D| / T^2`), at least 0.5 s.
fn quintic_duration(robot: &Robot, start: &[f64], goal: &[f64]) -> f64 {
    let mut t = 0.5f64;
    for (j, joint) in robot.joints().iter().enumerate() {
        let d = (goal[j] - start[j]).abs();
        if let Some(v) = joint.limits.qd_max {
            t = t.max(1.875 * d / v);
        }
        if let Some(a) = joint.limits.qdd_max {
            t = t.max((5.774 * d / a).sqrt());
        }
    }
    t
}

pub fn run(args: &BenchIdentifyArgs) -> Result<(), CliError> {
    let robot = io::load_robot(&args.robot)?;
    let truth = RigidBodyModel::new(&robot).map_err(CliError::input)?;
    let data = dataset::load(&args.dataset, Some(robot.dof()))
        .map_err(|e| CliError::input(format!("{}: {e}", args.dataset.display())))?;
    if !(args.train_fraction.is_finite() && args.train_fraction > 0.0 && args.train_fraction < 1.0)
    {
        return Err(CliError::input(format!(
            "--train-fraction: must be in (0, 1), got {}",
            args.train_fraction
        )));
    }
    let cut = ((data.len() as f64) * args.train_fraction).round() as usize;
    let head = data
        .slice(0..cut)
        .map_err(|e| CliError::input(format!("--train-fraction: {e}")))?;
    let tail = data
        .slice(cut..data.len())
        .map_err(|e| CliError::input(format!("--train-fraction: {e}")))?;
    let n = robot.dof();
    let held_out = Samples::new(
        n,
        tail.q_flat(),
        tail.qd_flat(),
        tail.qdd_flat(),
        tail.tau_flat(),
    )
    .map_err(CliError::input)?;
    let ptp = ptp_states(&robot, args.ptp_moves, 50, args.seed);
    let mut rows = Vec::new();
    for &method in &args.methods {
        eprintln!("training {method} on {cut} samples");
        let request = TrainingRequest {
            method: Some(method),
            preset: args.preset,
            seed: args.seed,
            split: Some(args.split),
            noise_floor: Some(!args.no_noise_floor),
            ..TrainingRequest::default()
        };
        let doc =
            pipeline::train(&robot, &head, &request, &mut |_| {}, None).map_err(CliError::input)?;
        let h = Errors::of(&doc, &held_out);
        let (p, outside) = if ptp.is_empty() {
            (None, None)
        } else {
            let e = Errors::of(&doc, &ptp.view());
            let outside = doc.coverage.as_ref().map(|c| {
                (0..ptp.len())
                    .filter(|&s| {
                        let (q, qd, qdd, _) = ptp.view().row(s);
                        c.check(q, qd, qdd).outside
                    })
                    .count() as f64
                    / ptp.len() as f64
            });
            (Some(e), outside)
        };
        let mut plan_excess = Vec::new();
        if args.plan_moves > 0 {
            let mut rng = ChaCha8Rng::seed_from_u64(args.seed ^ 0x51ab);
            for k in 0..args.plan_moves {
                let (start, goal) = random_move(&robot, &mut rng);
                let duration = quintic_duration(&robot, &start, &goal) * 1.2;
                let spec = PlanSpec {
                    start: start.into(),
                    goal: goal.into(),
                    duration_s: Some(duration),
                    duration_range_s: None,
                    energy_model: "paper".into(),
                    regeneration: None,
                    optimizer: OptimizerSpec {
                        seed: args.seed,
                        ..OptimizerSpec::default()
                    },
                    sample_period_s: None,
                    time_weight: 0.0,
                    polynomial_degree: args.polynomial_degree,
                    rest_to_rest: None,
                    control_period_s: None,
                    outside_model_domain: args.outside_model_domain.clone(),
                };
                let request = spec.to_request().map_err(CliError::input)?;
                let true_energy = |model: &dyn InverseDynamics| -> Result<f64, CliError> {
                    let plan =
                        planner::plan(&robot, model, &request, None).map_err(CliError::input)?;
                    let traj = plan.trajectory().map_err(CliError::other)?;
                    let power =
                        PowerModel::new(&robot, plan.energy_model).map_err(CliError::other)?;
                    let a =
                        planner::assess(&robot, &truth, &power, &traj).map_err(CliError::other)?;
                    Ok(a.energy_j)
                };
                let e_model = true_energy(&doc)?;
                let e_known = true_energy(&truth)?;
                let excess = 100.0 * (e_model - e_known) / e_known;
                eprintln!("  move {}: {excess:+.3} %", k + 1);
                plan_excess.push(excess);
            }
        }
        rows.push(BenchRow {
            method,
            training_time_s: doc.metrics.training_time_s,
            own_test_relative: doc.metrics.test.relative,
            held_out_relative: h.relative,
            held_out_peak_ratio: h.peak_ratio,
            ptp_relative: p.as_ref().and_then(|e| e.relative),
            ptp_peak_ratio: p.as_ref().and_then(|e| e.peak_ratio),
            ptp_outside_fraction: outside,
            plan_excess_percent: plan_excess,
        });
    }
    let text = if args.json {
        serde_json::to_string_pretty(&rows).map_err(CliError::other)? + "\n"
    } else {
        table(&rows)
    };
    io::write_output(None, &text)
}

fn pct(v: Option<f64>) -> String {
    v.map_or("-".into(), |v| format!("{:.2} %", 100.0 * v))
}

fn ratio(v: Option<f64>) -> String {
    v.map_or("-".into(), |v| format!("{v:.2}"))
}

fn table(rows: &[BenchRow]) -> String {
    let mut out = String::from(
        "| method | own test | held-out nRMSE | held-out peak/measured | PTP nRMSE | PTP peak/true | PTP outside | plan excess mean / max | training |\n|---|---|---|---|---|---|---|---|---|\n",
    );
    for r in rows {
        let plan = if r.plan_excess_percent.is_empty() {
            "-".to_owned()
        } else {
            let mean =
                r.plan_excess_percent.iter().sum::<f64>() / r.plan_excess_percent.len() as f64;
            let max = r
                .plan_excess_percent
                .iter()
                .copied()
                .fold(f64::NEG_INFINITY, f64::max);
            format!("{mean:.3} / {max:.3} %")
        };
        out += &format!(
            "| {} | {} | {} | {} | {} | {} | {} | {} | {:.1} s |\n",
            r.method,
            pct(r.own_test_relative),
            pct(r.held_out_relative),
            ratio(r.held_out_peak_ratio),
            pct(r.ptp_relative),
            ratio(r.ptp_peak_ratio),
            pct(r.ptp_outside_fraction),
            plan,
            r.training_time_s
        );
    }
    out
}
