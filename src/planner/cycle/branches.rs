//! Cycles whose waypoints are poses: one inverse-kinematics branch per pose waypoint, chosen
//! for the least estimated energy.
//!
//! A waypoint is `{"q": [...]}` or `{"pose": POSE}` (with `stop` and `dwell_s` either way).
//! Choosing a branch per pose waypoint is combinatorial (`b^p` sequences for `p` pose
//! waypoints of `b` branches each), so the choice is bounded and made on an estimate:
//!
//! 1. **Candidates.** Per pose waypoint the inverse-kinematics branches inside the limits
//!    (default [`IkSettings`](crate::kinematics::IkSettings), seeded with the previous
//!    waypoint's configuration: its first candidate when it is a pose itself, the first
//!    joint-vector waypoint's for a first waypoint), at most [`MAX_BRANCHES_PER_WAYPOINT`] of
//!    them, the nearest to that seed.
//! 2. **Segment estimates.** For every segment and every pair of candidates at its ends, a
//!    quick quartic search (the split grid's budget: a swarm of at
//!    most 8 for at most 10 iterations) at a nominal duration: the segment's own duration or range, else an
//!    equal share of the takt left after the dwells and the fixed durations, raised to
//!    [`NOMINAL_MARGIN`] times that pair's shortest feasible duration. At most
//!    `MAX_BRANCHES_PER_WAYPOINT^2` = 16 searches per segment, run in parallel. A dwell adds
//!    the energy of holding still at the candidate.
//! 3. **Dynamic programme** over the waypoints: the sequence of least estimated energy (exact
//!    for the estimate, which adds up over segments and dwells); ties to the candidates nearer
//!    the seed. If no sequence is feasible at the nominal durations, the nearest candidates.
//! 4. **One full cycle plan** ([`plan_cycle`]) on the chosen configurations.
//!
//! The cycle document reports per pose waypoint the candidates with the least estimated
//! energy of a sequence through each, and the one chosen ([`CycleBranchReport`]).

use std::sync::atomic::AtomicBool;
use std::time::Instant;

use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use super::{
    Cycle, CycleRequest, GRID_ITERATIONS, GRID_POPULATION, MAX_WAYPOINTS, MIN_WAYPOINTS,
    check_cycle, holding_power, invalid, plan_cycle, segment_models, segment_request,
};
use crate::dynamics::InverseDynamics;
use crate::energy::PowerModel;
use crate::field::FieldPath;
use crate::kinematics::Arm;
use crate::planner::target::{Target, branches};
use crate::planner::{DurationSpec, JointRatings, PlanError, search};
use crate::robot::Robot;
use crate::trajectory::{self, PolyFamily};

/// The most branches of one pose waypoint compared (the nearest to the previous waypoint's
/// configuration).
pub const MAX_BRANCHES_PER_WAYPOINT: usize = 4;
/// A segment's nominal duration for the estimate is at least this many times the shortest
/// feasible duration of its pair of candidates.
pub const NOMINAL_MARGIN: f64 = 1.05;

/// A cycle request whose waypoints may be poses: what a cycle document describes.
#[derive(Debug, Clone, PartialEq)]
pub struct CycleTask {
    /// One per waypoint.
    pub targets: Vec<Target>,
    /// Everything else. The `q` of a pose waypoint is empty; [`plan_cycle_task`] fills it.
    pub request: CycleRequest,
}

/// One candidate branch of a pose waypoint.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct BranchCandidate {
    /// Joint configuration, rad.
    pub q: Vec<f64>,
    /// The least estimated energy of a cycle through this branch, J (absent: none is feasible
    /// at the nominal durations).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub estimate_j: Option<f64>,
}

/// The branches of one pose waypoint.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct WaypointBranches {
    /// The waypoint's index.
    pub waypoint: usize,
    /// Index in `candidates` of the branch planned.
    pub chosen: usize,
    /// Inverse-kinematics solutions found (`candidates` holds the nearest of them).
    pub solutions: usize,
    pub candidates: Vec<BranchCandidate>,
}

/// How the branches of a cycle's pose waypoints were chosen.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct CycleBranchReport {
    /// Per pose waypoint, in order.
    pub waypoints: Vec<WaypointBranches>,
    /// Estimated energy of the chosen sequence (quick quartic segments at their nominal
    /// durations, and dwells), J; absent when no sequence was feasible at them.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub estimate_j: Option<f64>,
    /// Quick segment searches run for the estimate.
    pub segment_searches: usize,
    /// Wall time of the choice (inverse kinematics and estimate), s.
    pub solve_time_s: f64,
}

/// Plans a cycle whose waypoints may be poses: per pose waypoint at most
/// [`MAX_BRANCHES_PER_WAYPOINT`] branches, a quick quartic estimate of every segment for every
/// pair of candidates, a dynamic programme over the waypoints, then [`plan_cycle`] on the
/// chosen configurations (the README, "Pose waypoints", has the details); a
/// cycle of joint vectors only is [`plan_cycle`] itself, without `branches`.
///
/// # Errors
/// As [`plan_cycle`]; an unreachable pose is [`PlanError::Unreachable`] naming
/// `waypoints[k].pose`.
pub fn plan_cycle_task(
    robot: &Robot,
    dynamics: &dyn InverseDynamics,
    task: &CycleTask,
    cancel: Option<&AtomicBool>,
) -> Result<Cycle, PlanError> {
    let req = &task.request;
    let n = task.targets.len();
    let wp = FieldPath::key("waypoints");
    if n != req.waypoints.len() {
        return Err(invalid(
            wp,
            format!("{n} targets for {} waypoints", req.waypoints.len()),
        ));
    }
    if !task.targets.iter().any(Target::is_pose) {
        return plan_cycle(robot, dynamics, req, cancel);
    }
    if !(MIN_WAYPOINTS..=MAX_WAYPOINTS).contains(&n) {
        return Err(invalid(
            wp,
            format!("must hold {MIN_WAYPOINTS} to {MAX_WAYPOINTS} waypoints, got {n}"),
        ));
    }
    let started = Instant::now();
    let arm = Arm::new(robot);
    let first_joints = task.targets.iter().find_map(Target::joints);
    let mut candidates: Vec<Vec<Vec<f64>>> = Vec::with_capacity(n);
    let mut solutions = vec![0usize; n];
    for (k, target) in task.targets.iter().enumerate() {
        let found = match target {
            Target::Joints(q) => vec![q.clone()],
            Target::Pose(p) => {
                let seed = match k {
                    0 => first_joints.map(<[f64]>::to_vec),
                    _ => candidates[k - 1].first().cloned(),
                };
                let field = wp.index(k).at("pose");
                let mut found = branches(&arm, p, &field, seed.as_deref())?;
                if found.is_empty() {
                    return Err(invalid(field, "inverse kinematics found no branch"));
                }
                solutions[k] = found.len();
                found.truncate(MAX_BRANCHES_PER_WAYPOINT);
                found
            }
        };
        candidates.push(found);
    }
    // The whole request checked on the nearest candidates (every candidate is inside the
    // limits, so only the rest can fail).
    let mut probe = req.clone();
    for (w, c) in probe.waypoints.iter_mut().zip(&candidates) {
        w.q = c.first().cloned().unwrap_or_default();
    }
    check_cycle(robot, dynamics, &probe)?;

    let power = PowerModel::new(robot, req.energy_model)?;
    let ratings = JointRatings::of(robot);
    let m = n - 1;
    let seg_duration = |k: usize| req.segments.get(k).and_then(|s| s.duration);
    let models = segment_models(robot, dynamics, req);
    let dwell: f64 = req.waypoints.iter().map(|w| w.dwell_s).sum();
    let fixed: f64 = (0..m)
        .filter_map(|k| match seg_duration(k) {
            Some(DurationSpec::Fixed(t)) => Some(t),
            _ => None,
        })
        .sum();
    let free = (0..m)
        .filter(|&k| !matches!(seg_duration(k), Some(DurationSpec::Fixed(_))))
        .count();
    let share = req
        .cycle_time_s
        .map(|t| (t - dwell - fixed) / free.max(1) as f64);
    let nominal = |k: usize, a: &[f64], b: &[f64]| -> Option<DurationSpec> {
        match seg_duration(k) {
            Some(d) => Some(d),
            None => {
                let shortest =
                    trajectory::shortest_feasible_duration_joints(a, b, &ratings.limits).ok()?;
                let t = share?.max(NOMINAL_MARGIN * shortest);
                (t.is_finite() && t > 0.0).then_some(DurationSpec::Fixed(t))
            }
        }
    };
    let c = &candidates;
    let jobs: Vec<(usize, usize, usize)> = (0..m)
        .flat_map(|k| {
            (0..c[k].len()).flat_map(move |a| (0..c[k + 1].len()).map(move |b| (k, a, b)))
        })
        .collect();
    let costs: Vec<Result<f64, PlanError>> = jobs
        .par_iter()
        .map(|&(k, a, b)| {
            let (qa, qb) = (&c[k][a], &c[k + 1][b]);
            let Some(duration) = nominal(k, qa, qb) else {
                return Ok(f64::INFINITY);
            };
            let mut r = segment_request(&probe, k, duration);
            r.start = qa.clone();
            r.goal = qb.clone();
            r.family = PolyFamily::paper();
            r.optimizer.population = r.optimizer.population.min(GRID_POPULATION);
            r.optimizer.iterations = r.optimizer.iterations.min(GRID_ITERATIONS);
            match search(robot, models[k].as_ref(), &power, &r, &ratings, cancel) {
                Ok(s) if s.assessment.within_limits => Ok(s.assessment.energy_j),
                Ok(_) | Err(PlanError::Infeasible { .. } | PlanError::Invalid { .. }) => {
                    Ok(f64::INFINITY)
                }
                Err(e) => Err(e),
            }
        })
        .collect();
    // edge[k][a][b]: segment k from candidate a to candidate b.
    let mut edge: Vec<Vec<Vec<f64>>> = (0..m)
        .map(|k| vec![vec![f64::INFINITY; c[k + 1].len()]; c[k].len()])
        .collect();
    for (&(k, a, b), cost) in jobs.iter().zip(costs) {
        edge[k][a][b] = cost?;
    }
    let node = |k: usize, a: usize| -> f64 {
        let w = &req.waypoints[k];
        if w.dwell_s == 0.0 {
            return 0.0;
        }
        let model = models[k.saturating_sub(1).min(m - 1)].as_ref();
        holding_power(model, &power, &c[k][a]) * w.dwell_s
    };
    let nodes: Vec<Vec<f64>> = (0..n)
        .map(|k| (0..c[k].len()).map(|a| node(k, a)).collect())
        .collect();
    // Forward: the least estimate of a prefix ending at (k, b); backward: of a suffix.
    let mut forward: Vec<Vec<f64>> = vec![nodes[0].clone()];
    let mut back: Vec<Vec<usize>> = vec![vec![0; c[0].len()]];
    for k in 1..n {
        let mut f = Vec::with_capacity(c[k].len());
        let mut arg = Vec::with_capacity(c[k].len());
        for b in 0..c[k].len() {
            let (mut best, mut from) = (f64::INFINITY, 0);
            for a in 0..c[k - 1].len() {
                let v = forward[k - 1][a] + edge[k - 1][a][b];
                if v < best {
                    best = v;
                    from = a;
                }
            }
            f.push(best + nodes[k][b]);
            arg.push(from);
        }
        forward.push(f);
        back.push(arg);
    }
    let mut backward: Vec<Vec<f64>> = vec![Vec::new(); n];
    backward[n - 1] = nodes[n - 1].clone();
    for k in (0..m).rev() {
        backward[k] = (0..c[k].len())
            .map(|a| {
                let best = (0..c[k + 1].len())
                    .map(|b| edge[k][a][b] + backward[k + 1][b])
                    .fold(f64::INFINITY, f64::min);
                best + nodes[k][a]
            })
            .collect();
    }
    let finite = |v: f64| v.is_finite().then_some(v);
    let (mut last, mut estimate) = (0, f64::INFINITY);
    for (b, &v) in forward[m].iter().enumerate() {
        if v < estimate {
            estimate = v;
            last = b;
        }
    }
    let mut choice = vec![0usize; n];
    if estimate.is_finite() {
        choice[m] = last;
        for k in (1..n).rev() {
            choice[k - 1] = back[k][choice[k]];
        }
    }
    let report = CycleBranchReport {
        waypoints: (0..n)
            .filter(|&k| task.targets[k].is_pose())
            .map(|k| WaypointBranches {
                waypoint: k,
                chosen: choice[k],
                solutions: solutions[k],
                candidates: c[k]
                    .iter()
                    .enumerate()
                    .map(|(a, q)| BranchCandidate {
                        q: q.clone(),
                        estimate_j: finite(forward[k][a] + backward[k][a] - nodes[k][a]),
                    })
                    .collect(),
            })
            .collect(),
        estimate_j: finite(estimate),
        segment_searches: jobs.len(),
        solve_time_s: started.elapsed().as_secs_f64(),
    };
    let mut request = probe;
    for (k, w) in request.waypoints.iter_mut().enumerate() {
        if let Some(q) = c[k].get(choice[k]) {
            w.q = q.clone();
        }
    }
    let mut cycle = plan_cycle(robot, dynamics, &request, cancel)?;
    cycle.branches = Some(report);
    Ok(cycle)
}
