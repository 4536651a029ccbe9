//! How much energy the richer trajectory families save over the paper's quartic.
//!
//! For each move (random moves inside the joint limits, or given ones) the quartic and every
//! requested degree are planned with the same optimiser settings on the planning dynamics
//! (known dynamics or an identified model), and every plan is scored on the robot's true
//! dynamics ([`planner::assess`] with the reporting rule). Savings are against the quartic
//! optimum and against the cubic of the same duration, both in true energy.

use std::time::Instant;

use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use crate::dynamics::{BatchKind, CoulombFriction, Domain, InverseDynamics, StateBatch};
use crate::energy::{EnergyModel, PowerModel};
use crate::planner::{self, DomainPolicy, DurationSpec, OptimizerSpec, PlanError, PlanRequest};
use crate::robot::Robot;
use crate::trajectory::{PolyFamily, RestToRest};

/// One move to compare the families on.
#[derive(Debug, Clone, PartialEq)]
pub struct Move {
    pub start: Vec<f64>,
    pub goal: Vec<f64>,
    pub duration: DurationSpec,
}

/// `count` random moves inside the position limits (10 % of each range kept clear at both
/// ends), each with a move time drawn from `range_s` but at least 1.2 times the shortest the
/// ratings allow. Seeded: the same seed gives the same moves.
#[must_use]
pub fn random_moves(robot: &Robot, count: usize, range_s: (f64, f64), seed: u64) -> Vec<Move> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let limits = planner::JointRatings::of(robot).limits;
    (0..count)
        .map(|_| {
            let mut draw = || -> Vec<f64> {
                limits
                    .iter()
                    .map(|l| {
                        let margin = 0.1 * (l.q_max - l.q_min);
                        rng.random_range(l.q_min + margin..=l.q_max - margin)
                    })
                    .collect()
            };
            let start = draw();
            let goal = draw();
            let shortest =
                crate::trajectory::shortest_feasible_duration_joints(&start, &goal, &limits)
                    .unwrap_or(range_s.0);
            let t = rng.random_range(range_s.0..=range_s.1).max(1.2 * shortest);
            Move {
                start,
                goal,
                duration: DurationSpec::Fixed(t),
            }
        })
        .collect()
}

/// One family's plan of one move.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct FamilyResult {
    pub polynomial_degree: usize,
    /// End conditions: the quartic's are always `velocity`, the richer degrees' the
    /// comparison's.
    pub rest_to_rest: RestToRest,
    pub duration_s: f64,
    /// Energy the planning dynamics predicts, J.
    pub predicted_energy_j: f64,
    /// Energy on the true dynamics, J.
    pub true_energy_j: f64,
    /// True-energy saving against the quartic optimum of the same move, percent.
    pub saving_vs_quartic_percent: f64,
    /// True-energy saving against the cubic of the same duration, percent.
    pub saving_vs_cubic_percent: f64,
    /// True-energy saving against the synchronised trapezoid of the same duration, percent
    /// (absent when no trapezoid of that duration respects the ratings).
    pub saving_vs_trapezoid_percent: Option<f64>,
    pub within_limits_true: bool,
    pub solve_time_s: f64,
}

/// One move's row: the quartic first, then the richer degrees.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct MoveComparison {
    pub start: Vec<f64>,
    pub goal: Vec<f64>,
    pub results: Vec<FamilyResult>,
}

/// Mean, lowest and highest saving against the quartic of one degree over all moves.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct DegreeSummary {
    pub polynomial_degree: usize,
    pub mean_saving_vs_quartic_percent: f64,
    pub min_saving_vs_quartic_percent: f64,
    pub max_saving_vs_quartic_percent: f64,
    pub mean_saving_vs_cubic_percent: f64,
    /// Over the moves that have a trapezoid.
    pub mean_saving_vs_trapezoid_percent: f64,
    pub median_solve_time_s: f64,
}

/// The whole comparison.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct FamilyComparison {
    pub energy_model: EnergyModel,
    pub moves: Vec<MoveComparison>,
    pub summary: Vec<DegreeSummary>,
}

/// Dynamics planned as `dynamics` but fenced like the identified model `fence`: its data's
/// domain, and a black box's default policy (`auto` keeps the plan inside that domain).
///
/// For comparing a model's plans with the best plan the *same* fence allows on the known
/// dynamics: a plan from a black-box model keeps to its data by default, so its distance from
/// an unfenced known-dynamics plan mixes the model's error with the fence's cost.
pub struct FencedLike<'a> {
    pub dynamics: &'a dyn InverseDynamics,
    pub fence: &'a dyn InverseDynamics,
}

impl InverseDynamics for FencedLike<'_> {
    fn dof(&self) -> usize {
        self.dynamics.dof()
    }
    fn domain(&self) -> Option<&dyn Domain> {
        self.fence.domain()
    }
    fn physical_away_from_data(&self) -> bool {
        self.fence.physical_away_from_data()
    }
    fn symmetric_inertia(&self) -> bool {
        self.dynamics.symmetric_inertia()
    }
    fn coulomb_friction(&self) -> Option<CoulombFriction<'_>> {
        self.dynamics.coulomb_friction()
    }
    fn inverse_dynamics(&self, q: &[f64], qd: &[f64], qdd: &[f64], tau: &mut [f64]) {
        self.dynamics.inverse_dynamics(q, qd, qdd, tau);
    }
    fn evaluate_batch(
        &self,
        kind: BatchKind,
        states: StateBatch<'_>,
        tau: &mut [f64],
        scratch: &mut Vec<f64>,
    ) {
        self.dynamics.evaluate_batch(kind, states, tau, scratch);
    }
}

/// How every plan of a comparison is made.
#[derive(Debug, Clone, Copy)]
pub struct PlanSettings {
    pub energy_model: EnergyModel,
    pub optimizer: OptimizerSpec,
    pub outside_model_domain: DomainPolicy,
    /// End conditions of the richer degrees (the quartic's are zero end velocities).
    pub rest_to_rest: RestToRest,
}

/// Plans every move with the quartic and each of `degrees` (with `settings.rest_to_rest`) on
/// `planning`, scores them on `truth`.
///
/// # Errors
/// A plan that fails ([`PlanError`]), naming nothing more than the planner does.
pub fn compare(
    robot: &Robot,
    planning: &dyn InverseDynamics,
    truth: &dyn InverseDynamics,
    moves: &[Move],
    degrees: &[usize],
    settings: PlanSettings,
) -> Result<FamilyComparison, PlanError> {
    let PlanSettings {
        energy_model,
        optimizer,
        outside_model_domain,
        rest_to_rest,
    } = settings;
    let power = PowerModel::new(robot, energy_model)?;
    let mut all_degrees = vec![4];
    all_degrees.extend(degrees.iter().copied().filter(|&d| d != 4));
    let limits = planner::JointRatings::of(robot).limits;
    let mut rows = Vec::with_capacity(moves.len());
    for m in moves {
        let mut results: Vec<FamilyResult> = Vec::new();
        for &degree in &all_degrees {
            let rest = if degree == 4 {
                RestToRest::Velocity
            } else {
                rest_to_rest
            };
            let family = PolyFamily::new(degree, rest).map_err(|e| PlanError::Invalid {
                field: crate::field::FieldPath::key("polynomial_degree"),
                reason: e.to_string(),
            })?;
            let request = PlanRequest {
                start: m.start.clone(),
                goal: m.goal.clone(),
                duration: m.duration,
                energy_model,
                optimizer,
                sample_period_s: None,
                time_weight: 0.0,
                family,
                control_period_s: None,
                outside_model_domain,
            };
            let started = Instant::now();
            let plan = planner::plan(robot, planning, &request, None)?;
            let solve_time_s = started.elapsed().as_secs_f64();
            let traj = plan.trajectory().map_err(|e| PlanError::Infeasible {
                reason: e.to_string(),
                shortest_duration_s: None,
            })?;
            let truth_of = |t| planner::assess(robot, truth, &power, t);
            let real = truth_of(&traj)?;
            let cubic = crate::trajectory::Trajectory::cubic(&m.start, &m.goal, traj.duration)
                .map_err(|e| PlanError::Infeasible {
                    reason: e.to_string(),
                    shortest_duration_s: None,
                })?;
            let cubic_j = truth_of(&cubic)?.energy_j;
            let trapezoid_j =
                match crate::trajectory::trapezoid(&m.start, &m.goal, traj.duration, &limits) {
                    Ok(Some(p)) => Some(truth_of(&p)?.energy_j),
                    _ => None,
                };
            let quartic_j = results.first().map_or(real.energy_j, |q| q.true_energy_j);
            results.push(FamilyResult {
                polynomial_degree: degree,
                rest_to_rest: rest,
                duration_s: plan.duration_s,
                predicted_energy_j: plan.energy_j,
                true_energy_j: real.energy_j,
                saving_vs_quartic_percent: 100.0 * (quartic_j - real.energy_j) / quartic_j,
                saving_vs_cubic_percent: 100.0 * (cubic_j - real.energy_j) / cubic_j,
                saving_vs_trapezoid_percent: trapezoid_j.map(|t| 100.0 * (t - real.energy_j) / t),
                within_limits_true: real.within_limits,
                solve_time_s,
            });
        }
        rows.push(MoveComparison {
            start: m.start.clone(),
            goal: m.goal.clone(),
            results,
        });
    }
    let summary = all_degrees
        .iter()
        .enumerate()
        .map(|(k, &degree)| {
            let col: Vec<&FamilyResult> = rows.iter().map(|r| &r.results[k]).collect();
            let n = col.len().max(1) as f64;
            let sav: Vec<f64> = col.iter().map(|r| r.saving_vs_quartic_percent).collect();
            let mut times: Vec<f64> = col.iter().map(|r| r.solve_time_s).collect();
            times.sort_by(f64::total_cmp);
            DegreeSummary {
                polynomial_degree: degree,
                mean_saving_vs_quartic_percent: sav.iter().sum::<f64>() / n,
                min_saving_vs_quartic_percent: sav.iter().copied().fold(f64::INFINITY, f64::min),
                max_saving_vs_quartic_percent: sav
                    .iter()
                    .copied()
                    .fold(f64::NEG_INFINITY, f64::max),
                mean_saving_vs_cubic_percent: col
                    .iter()
                    .map(|r| r.saving_vs_cubic_percent)
                    .sum::<f64>()
                    / n,
                mean_saving_vs_trapezoid_percent: {
                    let t: Vec<f64> = col
                        .iter()
                        .filter_map(|r| r.saving_vs_trapezoid_percent)
                        .collect();
                    t.iter().sum::<f64>() / t.len().max(1) as f64
                },
                median_solve_time_s: times.get(times.len() / 2).copied().unwrap_or(0.0),
            }
        })
        .collect();
    Ok(FamilyComparison {
        energy_model,
        moves: rows,
        summary,
    })
}

/// The comparison as a Markdown table (one row per move, true energies in J).
#[must_use]
pub fn render_markdown(c: &FamilyComparison) -> String {
    let Some(first) = c.moves.first() else {
        return String::new();
    };
    let degrees: Vec<usize> = first.results.iter().map(|r| r.polynomial_degree).collect();
    let acceleration_rest = first
        .results
        .iter()
        .any(|r| r.rest_to_rest == RestToRest::Acceleration);
    let rest = if acceleration_rest {
        ", the richer degrees with zero end accelerations too"
    } else {
        ""
    };
    let mut md = format!(
        "Energy model `{}`{rest}; true energy, J (saving against the quartic optimum).\n\n| move | T, s |",
        c.energy_model.name()
    );
    for d in &degrees {
        md += &format!(" degree {d} |");
    }
    md += "\n|---|---|";
    md += &"---|".repeat(degrees.len());
    md += "\n";
    for (i, m) in c.moves.iter().enumerate() {
        md += &format!("| {} | {:.2} |", i + 1, m.results[0].duration_s);
        for (k, r) in m.results.iter().enumerate() {
            let limits = if r.within_limits_true {
                ""
            } else {
                " (limits!)"
            };
            if k == 0 {
                md += &format!(" {:.1}{limits} |", r.true_energy_j);
            } else {
                md += &format!(
                    " {:.1} ({:+.1} %){limits} |",
                    r.true_energy_j, -r.saving_vs_quartic_percent
                );
            }
        }
        md += "\n";
    }
    md += "\n| degree | mean saving vs quartic | lowest | highest | mean saving vs cubic | mean saving vs trapezoid | median solve time |\n|---|---|---|---|---|---|---|\n";
    for s in &c.summary {
        md += &format!(
            "| {} | {:.1} % | {:.1} % | {:.1} % | {:.1} % | {:.1} % | {:.0} ms |\n",
            s.polynomial_degree,
            s.mean_saving_vs_quartic_percent,
            s.min_saving_vs_quartic_percent,
            s.max_saving_vs_quartic_percent,
            s.mean_saving_vs_cubic_percent,
            s.mean_saving_vs_trapezoid_percent,
            1000.0 * s.median_solve_time_s
        );
    }
    md
}
