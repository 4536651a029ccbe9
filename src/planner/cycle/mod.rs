//! Work cycles: several waypoints, a takt time, fly-by points and payloads, planned together.
//!
//! A cycle is a sequence of segments between consecutive waypoints; a single move is the cycle
//! of one segment, and every segment is searched by the same core as a plan (the planner's segment search:
//! IWOA on the quartic, then the refinement in the requested family). What a cycle adds:
//!
//! 1. **Time allocation (stop at every point).** With a takt `cycle_time_s`, the move time left
//!    after the dwells is shared among the segments without a fixed duration. Each such
//!    segment's least energy `E_i(d)` is sampled at [`SPLIT_GRID`] durations between its
//!    shortest feasible duration (or its range) and what the others leave it (quartic search,
//!    which ranks durations as the richer families do), and the split minimising
//!    `sum_i E_i(d_i)` with `sum_i d_i` equal to the budget is found by dynamic programming over
//!    [`SPLIT_STEPS`] steps of the budget (piecewise-linear `E_i` between the samples). Every
//!    segment is then planned at its duration in the requested family. Without a takt every
//!    segment has its own duration or range (a range is searched with the duration, as in a
//!    plan). This is the `stop_optimal_split` baseline; `stop_equal_split` gives every
//!    segment without a fixed duration the same share.
//! 2. **Fly-by points** (`stop: false`). The robot passes through with a velocity and an
//!    acceleration the search chooses; position, velocity and acceleration are continuous
//!    there. Segments then carry non-zero end data: each joint of a segment is a degree-N
//!    polynomial with position and velocity given at both ends, and the acceleration given at
//!    a fly-by end ([`SegmentFamily`](crate::trajectory::SegmentFamily): `N + 1 - p0 - p1`
//!    free shape coefficients, so a fly-by needs `polynomial_degree >= 5` next to a stop and
//!    `>= 6` between two fly-by points; the default degree of a cycle with fly-by points is
//!    6). An L-BFGS search (`fly_by.rs`; [`crate::optim::lbfgs`], as the refinement of a
//!    plan) moves the segment durations (the
//!    takt is kept exactly: one segment takes what the others leave), the fly-by velocities
//!    and accelerations and every shape coefficient together, on the sum of the segments'
//!    smoothed energies with the kinematic limits, duration bounds and torque ratings as
//!    penalties of rising stiffness. It is a continuation from the stop plan itself: at the
//!    start each fly-by point has a velocity of zero and *two* accelerations, the arriving and
//!    the leaving segment's own (each segment's stop plan is then exactly a member of its
//!    fly-by family, so the search starts at the stop plan's energy, not at a C2 fit of it);
//!    the jump between them is a coordinate whose square is penalised more at every stage
//!    (`FLY_BY_STAGES`), and the last stage ties it at zero. Only C2 candidates (jumps tied)
//!    count as results: each stage's end, tied, is checked exactly (real-root extrema per
//!    segment, torques as [`crate::planner::assess`] finds them), the least-energy one is
//!    kept, and if none passes, the last is pulled back towards a feasible C2 start along the
//!    segment between them. Each segment's part of the objective depends only on its own
//!    coordinates, so the gradient's forward differences evaluate each segment at its own
//!    perturbations only ([`crate::optim::Objective::forward_gradient`]). Every segment's
//!    shape coefficients are searched in whitened coordinates per joint, as in a plan's
//!    refinement ([`SegmentFamily::velocity_gram`](crate::trajectory::SegmentFamily::velocity_gram),
//!    [`crate::optim::whiten`]); measured on 13 cycles of degree 6 (README, "Work cycles"),
//!    that cut the total energy by 2.4 % (known dynamics) and 1.8 % (the shipped model).
//! 3. **Payloads** on segments ([`crate::dynamics::Payload`], `tau = model + tau_payload`): each
//!    segment is evaluated with its own dynamics.
//!
//! Energies: each segment's energy is the reporting rule's integral over its duration; the
//! cycle's `energy_j` adds the energy of holding still during the dwells (the power at rest at
//! that waypoint, with the payload of the segment that arrives there; the first waypoint's
//! with the first segment's), which is the same for every plan of the cycle.

use std::sync::atomic::AtomicBool;
use std::time::Instant;

use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use super::{
    Assessment, DomainPolicy, DomainReport, DurationSpec, JointRatings, Limits, OptimizerSpec,
    PlanError, PlanRequest, PlanSample, assess, domain_report, fenced, sample_times, search,
};
use crate::dynamics::{InverseDynamics, Payload, WithPayload};
use crate::energy::{self, EnergyModel, PowerModel};
use crate::field::FieldPath;
use crate::robot::{MAX_JOINTS, Robot};
use crate::trajectory::{
    self, EndState, JointPolynomial, Motion, Piecewise, PolyFamily, RestToRest, Trajectory,
};

mod branches;
mod fly_by;
mod spec;
pub use branches::{
    BranchCandidate, CycleBranchReport, CycleTask, MAX_BRANCHES_PER_WAYPOINT, NOMINAL_MARGIN,
    WaypointBranches, plan_cycle_task,
};
use fly_by::{FlyBy, FlyByProblem, fly_by_search};
pub use spec::{CycleSpec, PayloadRef, SegmentSpec, WaypointSpec};

/// Waypoints of a cycle, at least and at most.
pub const MIN_WAYPOINTS: usize = 2;
pub const MAX_WAYPOINTS: usize = 32;
/// Durations at which each segment's energy is sampled for the time split.
pub const SPLIT_GRID: usize = 6;
/// The quartic searches of the split's grid use at most this swarm (they rank durations; the
/// segments are then searched with the request's settings at the chosen durations).
const GRID_POPULATION: usize = 8;
const GRID_ITERATIONS: usize = 10;
/// Steps of the move-time budget in the dynamic programme of the split.
pub const SPLIT_STEPS: usize = 240;

/// One waypoint of a cycle.
#[derive(Debug, Clone, PartialEq)]
pub struct Waypoint {
    /// Joint configuration, rad.
    pub q: Vec<f64>,
    /// Whether the robot stops here (the first and last waypoints always stop).
    pub stop: bool,
    /// Time spent at rest here, s (counted in the takt; only at stops).
    pub dwell_s: f64,
}

/// What a request says of one segment.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct SegmentRequest {
    pub payload: Option<Payload>,
    /// Fixed duration or a range; `None`: a share of the takt.
    pub duration: Option<DurationSpec>,
}

/// A cycle planning task.
#[derive(Debug, Clone, PartialEq)]
pub struct CycleRequest {
    pub waypoints: Vec<Waypoint>,
    /// One per pair of consecutive waypoints (empty: all defaults).
    pub segments: Vec<SegmentRequest>,
    /// The takt: all segment durations plus all dwells, s.
    pub cycle_time_s: Option<f64>,
    pub energy_model: EnergyModel,
    pub optimizer: OptimizerSpec,
    /// Degree and rest condition of the segments (the rest condition applies at stops).
    pub family: PolyFamily,
    /// The controller's tick, s: samples fall on it.
    pub control_period_s: Option<f64>,
    /// Output samples every this many seconds (the control period if absent and given).
    pub sample_period_s: Option<f64>,
    /// Whether the cycle may leave the model's training data coverage, as for a plan
    /// ([`DomainPolicy`]).
    pub outside_model_domain: DomainPolicy,
}

/// One planned segment of a cycle.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct CycleSegment {
    /// Time at rest at the segment's first waypoint before it starts, s.
    pub dwell_before_s: f64,
    /// When the segment starts, s from the start of the cycle.
    pub start_s: f64,
    pub duration_s: f64,
    /// Per joint the coefficients, highest power first, in the segment's own time from 0.
    pub polynomials: Vec<Vec<f64>>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub payload: Option<Payload>,
    #[serde(flatten)]
    pub assessment: Assessment,
}

/// A waypoint as planned: the velocity and acceleration the robot passes it with.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct CycleWaypoint {
    pub q: Vec<f64>,
    pub stop: bool,
    pub dwell_s: f64,
    /// Velocity through the waypoint, rad/s (zero at stops).
    pub qd: Vec<f64>,
    /// Acceleration through the waypoint, rad/s^2 (at a stop: none, the segments meet at rest).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub qdd: Option<Vec<f64>>,
    /// Energy of holding still during the dwell, J.
    pub dwell_energy_j: f64,
}

/// A baseline cycle on the same waypoints.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct CycleBaseline {
    pub energy_j: f64,
    /// Per segment its duration, s.
    pub durations_s: Vec<f64>,
    /// Per segment its energy, J.
    pub segment_energy_j: Vec<f64>,
    /// Whether every segment respects every limit.
    pub within_limits: bool,
}

/// The baselines of a cycle.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct CycleBaselines {
    /// Stop at every waypoint, every segment without a fixed duration given the same share of
    /// the takt (absent without a takt, or when a share is infeasible for a segment).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub stop_equal_split: Option<CycleBaseline>,
    /// Stop at every waypoint with the least-energy split of the takt.
    pub stop_optimal_split: CycleBaseline,
    /// The synchronised trapezoid per segment at the plan's durations (stopping at every
    /// waypoint; absent when a segment has no trapezoid of its duration within the ratings).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub trapezoid: Option<CycleBaseline>,
}

/// Energy saved against each baseline, percent of the baseline's energy.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct CycleSavings {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub vs_stop_equal_split: Option<f64>,
    pub vs_stop_optimal_split: f64,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub vs_trapezoid: Option<f64>,
}

/// How the fly-by search went.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct FlyByReport {
    /// Whether the fly-by motion is the plan: it is kept only when it uses less energy than
    /// stopping at every waypoint (the `stop_optimal_split` baseline), and when it is not, the
    /// plan stops at the fly-by points and `reason` says why.
    pub accepted: bool,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub reason: Option<String>,
    /// Predicted energy of the fly-by motion's segments, J (absent if none was found).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub energy_j: Option<f64>,
    /// L-BFGS iterations and objective evaluations the search spent, whether or not it found a
    /// motion (0 if it did not run).
    pub iterations: usize,
    pub evaluations: u64,
    /// Coordinates searched together.
    pub coordinates: usize,
    /// Energy of the search's start (the stop plan's path, fitted with zero fly-by
    /// velocities), J (absent if the start is not a motion, which the search's own start
    /// never is in practice).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub start_energy_j: Option<f64>,
    /// Scale of the search's step from the start that the exact limit check kept (1: all; 0
    /// when no motion passed the check).
    pub kept_fraction: f64,
}

/// How the cycle's search went.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct CycleSolverReport {
    /// Segment searches run (grid samples of the split, baselines and final plans).
    pub segment_searches: usize,
    pub evaluations: u64,
    pub solve_time_s: f64,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub fly_by: Option<FlyByReport>,
}

/// An energy-optimal cycle.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct Cycle {
    /// The takt: all segment durations plus all dwells, s.
    pub cycle_time_s: f64,
    /// Predicted energy of the whole cycle (segments and dwells), J.
    pub energy_j: f64,
    pub energy_model: EnergyModel,
    pub polynomial_degree: usize,
    pub rest_to_rest: RestToRest,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub control_period_s: Option<f64>,
    pub waypoints: Vec<CycleWaypoint>,
    pub segments: Vec<CycleSegment>,
    pub baselines: CycleBaselines,
    pub saving_percent: CycleSavings,
    pub solver: CycleSolverReport,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub samples: Option<Vec<PlanSample>>,
    /// With pose waypoints: the inverse-kinematics branches compared per pose waypoint and the
    /// ones chosen (`planner::cycle::plan_cycle_task`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub branches: Option<CycleBranchReport>,
    /// For a model that carries its training data's coverage: how far the cycle's segments
    /// leave it, as in a plan.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub model_domain: Option<DomainReport>,
}

impl Cycle {
    /// Every segment's trajectory, in order, read back from its coefficients (a segment
    /// that arrives at rest ends exactly at its waypoint).
    ///
    /// # Errors
    /// A segment's coefficients are not a valid polynomial.
    pub fn trajectories(&self) -> Result<Vec<Trajectory>, trajectory::TrajectoryError> {
        self.segments
            .iter()
            .enumerate()
            .map(|(k, s)| {
                let joints = s
                    .polynomials
                    .iter()
                    .map(|c| JointPolynomial::from_coefficients(c))
                    .collect::<Result<Vec<_>, _>>()?;
                let t = Trajectory::new(s.duration_s, joints)?;
                // A segment that arrives at rest ends exactly at its waypoint.
                Ok(match self.waypoints.get(k + 1) {
                    Some(w) => t.with_goal(&w.q),
                    None => t,
                })
            })
            .collect()
    }

    /// The state at time `t` of the cycle (clamped into it), into `q`, `qd` and `qdd`, from its
    /// segments' `trajectories` (as [`trajectories`](Self::trajectories) gives them): on a
    /// segment its motion, during a dwell at rest at the waypoint. Returns the index of the
    /// segment whose dynamics apply (the one that has last started, the first one before it).
    ///
    /// # Errors
    /// When `trajectories` does not match the segments, or a state cannot be evaluated.
    pub fn state_at(
        &self,
        trajectories: &[Trajectory],
        t: f64,
        q: &mut [f64],
        qd: &mut [f64],
        qdd: &mut [f64],
    ) -> Result<usize, trajectory::TrajectoryError> {
        let m = trajectories.len();
        let mismatch = |field, expected, found| {
            Err(trajectory::TrajectoryError::LengthMismatch {
                field,
                expected,
                found,
            })
        };
        if m == 0 || m != self.segments.len() {
            return mismatch("segments", self.segments.len().max(1), m);
        }
        if self.waypoints.len() != m + 1 {
            return mismatch("waypoints", m + 1, self.waypoints.len());
        }
        let t = t.clamp(0.0, self.cycle_time_s);
        // The last segment that has started by t.
        let k = self
            .segments
            .partition_point(|s| s.start_s <= t)
            .saturating_sub(1);
        let seg = &self.segments[k];
        let local = t - seg.start_s;
        if (0.0..=seg.duration_s).contains(&local) {
            trajectories[k].eval(local, q, qd, qdd)?;
        } else {
            // Dwelling: before the first segment at waypoint 0, else at the waypoint segment k
            // arrived at.
            let w = if local < 0.0 { 0 } else { k + 1 };
            let at = &self.waypoints[w].q;
            if at.len() != q.len() {
                return mismatch("q", q.len(), at.len());
            }
            q.copy_from_slice(at);
            qd.iter_mut().for_each(|v| *v = 0.0);
            qdd.iter_mut().for_each(|v| *v = 0.0);
        }
        Ok(k)
    }
}

fn invalid(field: FieldPath, reason: impl Into<String>) -> PlanError {
    PlanError::Invalid {
        field,
        reason: reason.into(),
    }
}

/// Per segment: the bounds of its duration and whether it is fixed.
#[derive(Debug, Clone, Copy)]
struct Span {
    lo: f64,
    hi: f64,
    fixed: bool,
}

fn check_cycle(
    robot: &Robot,
    dynamics: &dyn InverseDynamics,
    req: &CycleRequest,
) -> Result<(), PlanError> {
    let wp = FieldPath::key("waypoints");
    if !(MIN_WAYPOINTS..=MAX_WAYPOINTS).contains(&req.waypoints.len()) {
        return Err(invalid(
            wp,
            format!(
                "must hold {MIN_WAYPOINTS} to {MAX_WAYPOINTS} waypoints, got {}",
                req.waypoints.len()
            ),
        ));
    }
    let last = req.waypoints.len() - 1;
    for (k, w) in req.waypoints.iter().enumerate() {
        let at = wp.index(k);
        robot
            .check_configuration(&at.at("q"), &w.q)
            .map_err(|e| invalid(e.field().clone(), reason_of(&e.to_string())))?;
        if !(w.dwell_s.is_finite() && (0.0..=3600.0).contains(&w.dwell_s)) {
            return Err(invalid(
                at.at("dwell_s"),
                format!(
                    "must be a number of seconds in [0, 3600], got {}",
                    w.dwell_s
                ),
            ));
        }
        if !w.stop && (k == 0 || k == last) {
            return Err(invalid(
                at.at("stop"),
                "the first and last waypoints always stop",
            ));
        }
        if !w.stop && w.dwell_s > 0.0 {
            return Err(invalid(
                at.at("dwell_s"),
                "a fly-by point (stop: false) cannot dwell",
            ));
        }
    }
    if !req.segments.is_empty() && req.segments.len() != last {
        return Err(invalid(
            FieldPath::key("segments"),
            format!(
                "must hold one entry per pair of consecutive waypoints ({last}), got {}",
                req.segments.len()
            ),
        ));
    }
    let duration_ok = |v: f64| v.is_finite() && v > 0.0 && v <= 3600.0;
    for (k, s) in req.segments.iter().enumerate() {
        let at = FieldPath::key("segments").index(k);
        if let Some(p) = &s.payload {
            p.validate(&at.at("payload"))
                .map_err(|e| invalid(e.field().clone(), reason_of(&e.to_string())))?;
        }
        match s.duration {
            Some(DurationSpec::Fixed(t)) if !duration_ok(t) => {
                return Err(invalid(
                    at.at("duration_s"),
                    format!("must be a finite number of seconds in (0, 3600], got {t}"),
                ));
            }
            Some(DurationSpec::Range(a, b)) if !(duration_ok(a) && duration_ok(b) && a < b) => {
                return Err(invalid(
                    at.at("duration_range_s"),
                    format!("must be [min, max] with 0 < min < max <= 3600 s, got [{a}, {b}]"),
                ));
            }
            _ => {}
        }
    }
    if let Some(t) = req.cycle_time_s
        && !(t.is_finite() && t > 0.0 && t <= 36_000.0)
    {
        return Err(invalid(
            FieldPath::key("cycle_time_s"),
            format!("must be a finite number of seconds in (0, 36000], got {t}"),
        ));
    }
    if req.cycle_time_s.is_none() {
        for k in 0..last {
            if req.segments.get(k).and_then(|s| s.duration).is_none() {
                let field = if req.segments.is_empty() {
                    FieldPath::key("cycle_time_s")
                } else {
                    FieldPath::key("segments").index(k).at("duration_s")
                };
                return Err(invalid(
                    field,
                    "is required: give cycle_time_s, or every segment a duration_s or \
                     duration_range_s",
                ));
            }
        }
    }
    let fly_by = req.waypoints.iter().any(|w| !w.stop);
    if fly_by {
        let lowest = match req.family.rest() {
            RestToRest::Velocity => 6,
            RestToRest::Acceleration => 6,
        };
        if req.family.degree() < lowest {
            return Err(invalid(
                FieldPath::key("polynomial_degree"),
                format!(
                    "a cycle with fly-by points needs polynomial_degree >= {lowest} (a segment \
                     between two fly-by points fixes position, velocity and acceleration at both \
                     ends), got {}",
                    req.family.degree()
                ),
            ));
        }
    }
    // The single-move checks of everything else (optimizer, control period, model size).
    let probe = segment_request(req, 0, DurationSpec::Fixed(1.0));
    super::check_request(robot, dynamics, &probe)?;
    if let Some(p) = req.sample_period_s {
        let total = req.cycle_time_s.unwrap_or(3600.0);
        if !(p.is_finite() && p > 0.0) || total / p > super::MAX_SAMPLES as f64 {
            return Err(invalid(
                FieldPath::key("sample_period_s"),
                format!(
                    "must be positive and give at most {} samples, got {p}",
                    super::MAX_SAMPLES
                ),
            ));
        }
    }
    Ok(())
}

fn reason_of(message: &str) -> String {
    message
        .split_once(": ")
        .map(|(_, r)| r.to_owned())
        .unwrap_or_else(|| message.to_owned())
}

/// The plan request of segment `k` at `duration`.
fn segment_request(req: &CycleRequest, k: usize, duration: DurationSpec) -> PlanRequest {
    PlanRequest {
        start: req.waypoints[k].q.clone(),
        goal: req.waypoints[k + 1].q.clone(),
        duration,
        energy_model: req.energy_model,
        optimizer: req.optimizer,
        sample_period_s: None,
        time_weight: 0.0,
        family: req.family,
        control_period_s: None,
        outside_model_domain: DomainPolicy::Allow,
    }
}

/// One segment searched at a duration (or within a range).
struct Stop {
    trajectory: Trajectory,
    assessment: Assessment,
}

/// Per segment of `req` the dynamics it is planned with: `dynamics` with the segment's
/// payload, if it has one.
pub(super) fn segment_models<'a>(
    robot: &'a Robot,
    dynamics: &'a dyn InverseDynamics,
    req: &CycleRequest,
) -> Vec<Box<dyn InverseDynamics + 'a>> {
    (0..req.waypoints.len().saturating_sub(1))
        .map(|k| {
            match req
                .segments
                .get(k)
                .and_then(|s| s.payload.as_ref())
                .filter(|p| !p.is_empty())
            {
                Some(p) => {
                    Box::new(WithPayload::new(dynamics, robot, p)) as Box<dyn InverseDynamics>
                }
                None => Box::new(dynamics) as Box<dyn InverseDynamics>,
            }
        })
        .collect()
}

/// Plans an energy-optimal cycle (see the module docs).
///
/// # Errors
/// [`PlanError::Invalid`] naming the field, [`PlanError::Infeasible`] with the shortest
/// feasible takt, [`PlanError::Cancelled`].
pub fn plan_cycle(
    robot: &Robot,
    dynamics: &dyn InverseDynamics,
    req: &CycleRequest,
    cancel: Option<&AtomicBool>,
) -> Result<Cycle, PlanError> {
    check_cycle(robot, dynamics, req)?;
    let started = Instant::now();
    let points: Vec<&[f64]> = req.waypoints.iter().map(|w| w.q.as_slice()).collect();
    fenced(
        robot,
        dynamics,
        req.outside_model_domain,
        |own, ranges| own.within_points(ranges, &points),
        |limits| plan_cycle_within(robot, dynamics, req, limits, started, cancel),
    )
}

/// [`plan_cycle`] within `limits`; the trapezoid baseline keeps the robot's own ratings.
fn plan_cycle_within(
    robot: &Robot,
    dynamics: &dyn InverseDynamics,
    req: &CycleRequest,
    limits: Limits<'_>,
    started: Instant,
    cancel: Option<&AtomicBool>,
) -> Result<Cycle, PlanError> {
    let power = PowerModel::new(robot, req.energy_model)?;
    let (own, ratings) = (limits.own, limits.ratings());
    let m = req.waypoints.len() - 1;
    let seg_req = |k: usize| req.segments.get(k).cloned().unwrap_or_default();
    let models = segment_models(robot, dynamics, req);
    // Every segment search is deterministic and independent of the others, so they run in
    // parallel (each also evaluates its own population in parallel) and the results are the
    // same as one after another; the first failure in segment order is the one reported.
    let run =
        |k: usize, duration: DurationSpec, family: PolyFamily| -> Result<(Stop, u64), PlanError> {
            let mut r = segment_request(req, k, duration);
            r.family = family;
            if family.is_quartic() && !req.family.is_quartic() {
                // A sample of the split's grid: a quick quartic search ranks durations.
                r.optimizer.population = r.optimizer.population.min(GRID_POPULATION);
                r.optimizer.iterations = r.optimizer.iterations.min(GRID_ITERATIONS);
            }
            let s = search(robot, models[k].as_ref(), &power, &r, ratings, cancel)
                .map_err(|e| at_segment(e, k))?;
            let stop = Stop {
                trajectory: s.trajectory,
                assessment: s.assessment,
            };
            Ok((stop, s.solver.evaluations))
        };
    let mut searches = 0usize;
    let mut evaluations = 0u64;
    let mut count = |done: &[Result<(Stop, u64), PlanError>]| {
        for (_, e) in done.iter().flatten() {
            searches += 1;
            evaluations += e;
        }
    };
    let run_all = |jobs: &[(usize, DurationSpec)], family: PolyFamily| {
        jobs.par_iter()
            .map(|&(k, d)| run(k, d, family))
            .collect::<Vec<_>>()
    };
    let first_failure = |done: Vec<Result<(Stop, u64), PlanError>>| {
        done.into_iter()
            .map(|r| r.map(|(s, _)| s))
            .collect::<Result<Vec<Stop>, PlanError>>()
    };

    // Duration bounds per segment: its own, and never below the shortest feasible duration.
    let shortest: Vec<f64> = (0..m)
        .map(|k| shortest_duration(req, k, ratings))
        .collect::<Result<_, _>>()?;
    let spans: Vec<Span> = (0..m)
        .map(|k| match seg_req(k).duration {
            Some(DurationSpec::Fixed(t)) => Span {
                lo: t,
                hi: t,
                fixed: true,
            },
            Some(DurationSpec::Range(a, b)) => Span {
                lo: a.max(shortest[k] * (1.0 + 1e-9)),
                hi: b,
                fixed: false,
            },
            None => Span {
                lo: shortest[k] * (1.0 + 1e-9),
                hi: f64::INFINITY,
                fixed: false,
            },
        })
        .collect();
    let dwell: f64 = req.waypoints.iter().map(|w| w.dwell_s).sum();
    // The shortest takt with a stop at every waypoint.
    let shortest_takt = dwell
        + spans
            .iter()
            .zip(&shortest)
            .map(|(s, &t)| if s.fixed { s.lo } else { s.lo.max(t) })
            .sum::<f64>();
    for (k, (s, &t)) in spans.iter().zip(&shortest).enumerate() {
        if s.fixed && s.lo < t || s.hi < s.lo {
            return Err(PlanError::Infeasible {
                reason: format!(
                    "segment {k} cannot be done within its duration within the velocity and \
                     acceleration ratings: its shortest feasible duration is {t:.6} s"
                ),
                shortest_duration_s: Some(t),
            });
        }
    }
    let budget = req.cycle_time_s.map(|t| t - dwell);
    if let Some(b) = budget {
        let fixed: f64 = spans.iter().filter(|s| s.fixed).map(|s| s.lo).sum();
        let free_hi: f64 = spans.iter().filter(|s| !s.fixed).map(|s| s.hi).sum();
        let all_fixed = spans.iter().all(|s| s.fixed);
        if b + 1e-9 * b.abs() < shortest_takt - dwell {
            return Err(PlanError::Infeasible {
                reason: format!(
                    "the takt {} s is shorter than the ratings allow with a stop at every \
                     waypoint: the shortest feasible cycle_time_s is {shortest_takt:.6} s",
                    req.cycle_time_s.unwrap_or_default()
                ),
                shortest_duration_s: Some(shortest_takt),
            });
        }
        if (all_fixed && (b - fixed).abs() > 1e-9 * b.max(1.0)) || fixed + free_hi < b {
            return Err(invalid(
                FieldPath::key("cycle_time_s"),
                format!(
                    "the segments' durations cannot add up to the takt: the dwells take {dwell} \
                     s, fixed durations {fixed} s, and the others at most {free_hi} s"
                ),
            ));
        }
    }

    // 1. Stop at every waypoint: the split, then every segment in the requested family.
    let free: Vec<usize> = (0..m).filter(|&k| !spans[k].fixed).collect();
    let mut durations: Vec<Option<f64>> = spans.iter().map(|s| s.fixed.then_some(s.lo)).collect();
    let mut equal: Option<Vec<f64>> = None;
    if let Some(b) = budget {
        let left = b - spans.iter().filter(|s| s.fixed).map(|s| s.lo).sum::<f64>();
        match free.len() {
            0 => {}
            1 => durations[free[0]] = Some(left),
            _ => {
                let share = left / free.len() as f64;
                if free
                    .iter()
                    .all(|&k| spans[k].lo <= share && share <= spans[k].hi)
                {
                    let mut e: Vec<f64> = durations.iter().map(|d| d.unwrap_or(share)).collect();
                    e.iter_mut().for_each(|d| *d = d.max(0.0));
                    equal = Some(e);
                }
                // Each free segment's energy on a grid of durations (the quartic ranks them).
                let others_lo: f64 = free.iter().map(|&k| spans[k].lo).sum();
                let mut samples: Vec<(usize, f64)> = Vec::with_capacity(free.len() * SPLIT_GRID);
                for (slot, &k) in free.iter().enumerate() {
                    let lo = spans[k].lo;
                    let hi = spans[k].hi.min(left - (others_lo - lo)).max(lo);
                    if hi > lo {
                        samples.extend(
                            (0..SPLIT_GRID).map(|g| {
                                (slot, lo + (hi - lo) * g as f64 / (SPLIT_GRID - 1) as f64)
                            }),
                        );
                    } else {
                        samples.push((slot, lo));
                    }
                }
                let jobs: Vec<(usize, DurationSpec)> = samples
                    .iter()
                    .map(|&(slot, d)| (free[slot], DurationSpec::Fixed(d)))
                    .collect();
                let done = run_all(&jobs, PolyFamily::paper());
                count(&done);
                let mut grids: Vec<Vec<(f64, f64)>> = vec![Vec::new(); free.len()];
                for (&(slot, d), r) in samples.iter().zip(&done) {
                    let e = match r {
                        Ok((s, _)) if s.assessment.within_limits => s.assessment.energy_j,
                        _ => f64::INFINITY,
                    };
                    grids[slot].push((d, e));
                }
                let split = split_budget(&grids, left).ok_or_else(|| PlanError::Infeasible {
                    reason: format!(
                        "no split of the takt lets every segment respect the ratings; the \
                         shortest feasible cycle_time_s with a stop at every waypoint is \
                         {shortest_takt:.6} s"
                    ),
                    shortest_duration_s: Some(shortest_takt),
                })?;
                for (&k, d) in free.iter().zip(split) {
                    durations[k] = Some(d);
                }
            }
        }
    }
    let stop_jobs: Vec<(usize, DurationSpec)> = (0..m)
        .map(|k| {
            let spec = match durations[k] {
                Some(d) => DurationSpec::Fixed(d),
                None => match seg_req(k).duration {
                    Some(d) => d,
                    None => DurationSpec::Fixed(spans[k].lo),
                },
            };
            (k, spec)
        })
        .collect();
    let equal_jobs: Vec<(usize, DurationSpec)> = equal
        .iter()
        .flat_map(|e| {
            e.iter()
                .enumerate()
                .map(|(k, &d)| (k, DurationSpec::Fixed(d)))
        })
        .collect();
    let (stops, equal_stops) = rayon::join(
        || run_all(&stop_jobs, req.family),
        || run_all(&equal_jobs, req.family),
    );
    count(&stops);
    count(&equal_stops);
    let stops = first_failure(stops)?;
    let stop_baseline = baseline_of(&stops);
    let equal_baseline = match &equal {
        Some(_) => Some(baseline_of(&first_failure(equal_stops)?)),
        None => None,
    };

    // 2. Fly-by points: everything together, from the stop plan.
    let fly_by = req.waypoints.iter().any(|w| !w.stop);
    let stop_ends: Vec<Vec<EndState>> = req
        .waypoints
        .iter()
        .map(|w| {
            w.q.iter()
                .map(|&q| EndState { q, v: 0.0, a: 0.0 })
                .collect()
        })
        .collect();
    let stopping = || {
        (
            stops
                .iter()
                .map(|s| s.trajectory.clone())
                .collect::<Vec<_>>(),
            stops
                .iter()
                .map(|s| s.assessment.clone())
                .collect::<Vec<_>>(),
            stop_ends.clone(),
        )
    };
    let (trajectories, assessments, ends, fly_report) = if fly_by {
        let stop_energy: f64 = stops.iter().map(|s| s.assessment.energy_j).sum();
        let problem = FlyByProblem {
            robot,
            models: &models,
            power: &power,
            req,
            ratings,
            spans: &spans,
            budget,
        };
        // A search that finds no motion reports it (and its work) in `report`; an error is
        // the request's or the model's, not the fly-by motion's.
        let FlyBy { motion, mut report } = fly_by_search(&problem, &stops, cancel)?;
        evaluations += report.evaluations;
        match motion {
            Some(motion) => {
                let energy: f64 = motion.assessments.iter().map(|a| a.energy_j).sum();
                report.energy_j = Some(energy);
                if energy < stop_energy {
                    report.accepted = true;
                    (
                        motion.trajectories,
                        motion.assessments,
                        motion.ends,
                        Some(report),
                    )
                } else {
                    report.reason = Some(format!(
                        "stopping at every waypoint uses less energy ({stop_energy:.3} J for the \
                         segments against {energy:.3} J passing through)"
                    ));
                    let (t, a, e) = stopping();
                    (t, a, e, Some(report))
                }
            }
            // The report says why.
            None => {
                let (t, a, e) = stopping();
                (t, a, e, Some(report))
            }
        }
    } else {
        let (t, a, e) = stopping();
        (t, a, e, None)
    };
    if let Some((k, a)) = assessments
        .iter()
        .enumerate()
        .find(|(_, a)| !a.within_limits)
    {
        return Err(PlanError::Infeasible {
            reason: format!(
                "segment {k}: no plan within the ratings was found: {}",
                a.violations.join("; ")
            ),
            shortest_duration_s: Some(shortest_takt),
        });
    }

    // Dwells: holding still at each waypoint.
    let dwell_energy: Vec<f64> = req
        .waypoints
        .iter()
        .enumerate()
        .map(|(w, wp)| {
            if wp.dwell_s == 0.0 {
                return 0.0;
            }
            let model = models[w.saturating_sub(1).min(m - 1)].as_ref();
            holding_power(model, &power, &wp.q) * wp.dwell_s
        })
        .collect();
    let dwell_total: f64 = dwell_energy.iter().sum();
    let trapezoid = trapezoid_baseline(robot, &models, &power, req, own, &trajectories)?;
    let total = |b: &CycleBaseline| b.energy_j + dwell_total;
    let mut stop_baseline = stop_baseline;
    stop_baseline.energy_j = total(&stop_baseline);
    let equal_baseline = equal_baseline.map(|mut b| {
        b.energy_j = total(&b);
        b
    });
    let trapezoid = trapezoid.map(|mut b| {
        b.energy_j = total(&b);
        b
    });
    let energy_j = assessments.iter().map(|a| a.energy_j).sum::<f64>() + dwell_total;
    let saving = |b: &CycleBaseline| 100.0 * (b.energy_j - energy_j) / b.energy_j;
    let saving_percent = CycleSavings {
        vs_stop_equal_split: equal_baseline.as_ref().map(saving),
        vs_stop_optimal_split: saving(&stop_baseline),
        vs_trapezoid: trapezoid.as_ref().map(saving),
    };
    let mut segments = Vec::with_capacity(m);
    let mut t = 0.0;
    for (k, (traj, a)) in trajectories.iter().zip(assessments).enumerate() {
        let dwell_before_s = req.waypoints[k].dwell_s;
        t += dwell_before_s;
        segments.push(CycleSegment {
            dwell_before_s,
            start_s: t,
            duration_s: traj.duration,
            polynomials: traj
                .joints
                .iter()
                .map(|j| j.coefficients().to_vec())
                .collect(),
            payload: seg_req(k).payload,
            assessment: a,
        });
        t += traj.duration;
    }
    // The takt as given (the durations add up to it to round-off), else the sum.
    let cycle_time_s = req.cycle_time_s.unwrap_or(t + req.waypoints[m].dwell_s);
    let flew = fly_report.as_ref().is_some_and(|r| r.accepted);
    let waypoints = req
        .waypoints
        .iter()
        .zip(&ends)
        .zip(&dwell_energy)
        .map(|((w, e), &dwell_energy_j)| CycleWaypoint {
            q: w.q.clone(),
            stop: w.stop,
            dwell_s: w.dwell_s,
            qd: e.iter().map(|s: &EndState| s.v).collect(),
            qdd: (!w.stop && flew).then(|| e.iter().map(|s| s.a).collect()),
            dwell_energy_j,
        })
        .collect();
    let mut cycle = Cycle {
        cycle_time_s,
        energy_j,
        energy_model: req.energy_model,
        polynomial_degree: req.family.degree(),
        rest_to_rest: req.family.rest(),
        control_period_s: req.control_period_s,
        waypoints,
        segments,
        baselines: CycleBaselines {
            stop_equal_split: equal_baseline,
            stop_optimal_split: stop_baseline,
            trapezoid,
        },
        saving_percent,
        solver: CycleSolverReport {
            segment_searches: searches,
            evaluations,
            solve_time_s: started.elapsed().as_secs_f64(),
            fly_by: fly_report,
        },
        samples: None,
        branches: None,
        model_domain: None,
    };
    if let Some(d) = dynamics.domain() {
        let segments: Vec<&Trajectory> = trajectories.iter().collect();
        let within_ranges = limits.covered.is_some();
        cycle.model_domain = Some(domain_report(&segments, d, limits.policy, within_ranges));
    }
    if let Some(p) = req.sample_period_s.or(req.control_period_s) {
        let times = sample_times(cycle.cycle_time_s, p);
        cycle.samples = Some(cycle_samples(robot, dynamics, &power, &cycle, &times)?);
    }
    cycle.solver.solve_time_s = started.elapsed().as_secs_f64();
    Ok(cycle)
}

fn at_segment(e: PlanError, k: usize) -> PlanError {
    match e {
        PlanError::Infeasible {
            reason,
            shortest_duration_s,
        } => PlanError::Infeasible {
            reason: format!("segment {k}: {reason}"),
            shortest_duration_s,
        },
        PlanError::Invalid { field, reason } if field == FieldPath::key("goal") => {
            PlanError::Invalid {
                field: FieldPath::key("waypoints").index(k + 1).at("q"),
                reason,
            }
        }
        other => other,
    }
}

fn shortest_duration(
    req: &CycleRequest,
    k: usize,
    ratings: &JointRatings,
) -> Result<f64, PlanError> {
    let (a, b) = (&req.waypoints[k].q, &req.waypoints[k + 1].q);
    let t = trajectory::shortest_feasible_duration_joints(a, b, &ratings.limits).map_err(|e| {
        invalid(
            FieldPath::key("waypoints").index(k + 1).at("q"),
            e.to_string(),
        )
    })?;
    Ok(match req.family.rest() {
        RestToRest::Velocity => t,
        RestToRest::Acceleration => t.max(super::quintic_shortest(a, b, &ratings.limits)),
    })
}

/// The split of `budget` over the segments sampled in `grids` (per segment `(duration,
/// energy)` pairs, increasing durations) that minimises the sum of the piecewise-linear
/// energies, by dynamic programming over [`SPLIT_STEPS`] steps; `None` if no split is finite.
fn split_budget(grids: &[Vec<(f64, f64)>], budget: f64) -> Option<Vec<f64>> {
    let steps = SPLIT_STEPS;
    let h = budget / steps as f64;
    let interp = |g: &[(f64, f64)], d: f64| -> f64 {
        let (lo, hi) = (g[0].0, g[g.len() - 1].0);
        if d < lo * (1.0 - 1e-12) || d > hi * (1.0 + 1e-12) {
            return f64::INFINITY;
        }
        if g.len() == 1 {
            return g[0].1;
        }
        let j = g.partition_point(|p| p.0 <= d).clamp(1, g.len() - 1);
        let ((d0, e0), (d1, e1)) = (g[j - 1], g[j]);
        let w = ((d - d0) / (d1 - d0)).clamp(0.0, 1.0);
        e0 + w * (e1 - e0)
    };
    // best[i][u]: least energy of the first i segments using u steps.
    let n = grids.len();
    let mut best = vec![vec![f64::INFINITY; steps + 1]; n + 1];
    let mut choice = vec![vec![0usize; steps + 1]; n + 1];
    best[0][0] = 0.0;
    for i in 0..n {
        // A segment's share in steps; its lowest duration rounds up, so shares never fall below it.
        let costs: Vec<f64> = (0..=steps)
            .map(|u| {
                let d = u as f64 * h;
                let lo = grids[i][0].0;
                if u > 0 && d < lo && (u as f64 + 1.0) * h > lo {
                    interp(&grids[i], lo)
                } else {
                    interp(&grids[i], d)
                }
            })
            .collect();
        for used in 0..=steps {
            if !best[i][used].is_finite() {
                continue;
            }
            for u in 1..=steps - used {
                let v = best[i][used] + costs[u];
                if v < best[i + 1][used + u] {
                    best[i + 1][used + u] = v;
                    choice[i + 1][used + u] = u;
                }
            }
        }
    }
    if !best[n][steps].is_finite() {
        return None;
    }
    let mut shares = vec![0usize; n];
    let mut used = steps;
    for i in (0..n).rev() {
        shares[i] = choice[i + 1][used];
        used -= shares[i];
    }
    // Durations: the shares, each raised to its lowest sample if the rounding left it below,
    // the difference taken from the largest; they add up to the budget.
    let mut d: Vec<f64> = shares
        .iter()
        .zip(grids)
        .map(|(&u, g)| (u as f64 * h).max(g[0].0))
        .collect();
    let excess = d.iter().sum::<f64>() - budget;
    if let Some(big) = (0..n).max_by(|&a, &b| d[a].total_cmp(&d[b])) {
        d[big] -= excess;
    }
    Some(d)
}

fn baseline_of(stops: &[Stop]) -> CycleBaseline {
    CycleBaseline {
        energy_j: stops.iter().map(|s| s.assessment.energy_j).sum(),
        durations_s: stops.iter().map(|s| s.trajectory.duration).collect(),
        segment_energy_j: stops.iter().map(|s| s.assessment.energy_j).collect(),
        within_limits: stops.iter().all(|s| s.assessment.within_limits),
    }
}

/// The energy of holding still at `q` for `seconds` (the power at rest times the time).
#[must_use]
pub fn holding_energy(
    model: &dyn InverseDynamics,
    power: &PowerModel,
    q: &[f64],
    seconds: f64,
) -> f64 {
    holding_power(model, power, q) * seconds
}

fn holding_power(model: &dyn InverseDynamics, power: &PowerModel, q: &[f64]) -> f64 {
    let n = q.len();
    let zero = [0.0; MAX_JOINTS];
    let mut tau = [0.0; MAX_JOINTS];
    model.inverse_dynamics(q, &zero[..n], &zero[..n], &mut tau[..n]);
    (0..n).map(|i| power.power(i, tau[i], 0.0)).sum()
}

fn trapezoid_baseline(
    robot: &Robot,
    models: &[Box<dyn InverseDynamics + '_>],
    power: &PowerModel,
    req: &CycleRequest,
    ratings: &JointRatings,
    plan: &[Trajectory],
) -> Result<Option<CycleBaseline>, PlanError> {
    let mut energies = Vec::with_capacity(plan.len());
    let mut within = true;
    for (k, t) in plan.iter().enumerate() {
        let (a, b) = (&req.waypoints[k].q, &req.waypoints[k + 1].q);
        let Some(p) = trajectory::trapezoid(a, b, t.duration, &ratings.limits).map_err(|e| {
            invalid(
                FieldPath::key("waypoints").index(k + 1).at("q"),
                e.to_string(),
            )
        })?
        else {
            return Ok(None);
        };
        let assessment = assess(robot, models[k].as_ref(), power, &p as &Piecewise)?;
        within &= assessment.within_limits;
        energies.push(assessment.energy_j);
    }
    Ok(Some(CycleBaseline {
        energy_j: energies.iter().sum(),
        durations_s: plan.iter().map(|t| t.duration).collect(),
        segment_energy_j: energies,
        within_limits: within,
    }))
}

/// A cycle's samples at `times` (s from the start of the cycle, clamped to it): on a segment
/// its motion, during a dwell at rest at the waypoint; torques from `dynamics` with each
/// segment's payload (a dwell's: the arriving segment's, the first waypoint's: the first
/// segment's).
///
/// # Errors
/// A segment's coefficients or payload are invalid (a document not made by [`plan_cycle`]).
pub fn cycle_samples(
    robot: &Robot,
    dynamics: &dyn InverseDynamics,
    power: &PowerModel,
    cycle: &Cycle,
    times: &[f64],
) -> Result<Vec<PlanSample>, PlanError> {
    let trajectories = cycle
        .trajectories()
        .map_err(|e| invalid(FieldPath::key("segments"), e.to_string()))?;
    let m = trajectories.len();
    if m == 0 || cycle.waypoints.len() != m + 1 {
        return Err(invalid(
            FieldPath::key("waypoints"),
            "a cycle has one more waypoint than segments, and at least one segment",
        ));
    }
    let mut models: Vec<Box<dyn InverseDynamics + '_>> = Vec::with_capacity(m);
    for (k, s) in cycle.segments.iter().enumerate() {
        models.push(match s.payload.as_ref().filter(|p| !p.is_empty()) {
            Some(p) => {
                p.validate(&FieldPath::key("segments").index(k).at("payload"))
                    .map_err(|e| invalid(e.field().clone(), reason_of(&e.to_string())))?;
                Box::new(WithPayload::new(dynamics, robot, p))
            }
            None => Box::new(dynamics),
        });
    }
    let n = robot.dof();
    let mut out = Vec::with_capacity(times.len());
    let (mut q, mut qd, mut qdd, mut tau) =
        (vec![0.0; n], vec![0.0; n], vec![0.0; n], vec![0.0; n]);
    for &t in times {
        let t = t.clamp(0.0, cycle.cycle_time_s);
        let model = cycle
            .state_at(&trajectories, t, &mut q, &mut qd, &mut qdd)
            .map_err(|e| invalid(FieldPath::key("segments"), e.to_string()))?;
        models[model].inverse_dynamics(&q, &qd, &qdd, &mut tau);
        let p = (0..n).map(|i| power.power(i, tau[i], qd[i])).sum();
        out.push(PlanSample {
            t,
            q: q.clone(),
            qd: qd.clone(),
            qdd: qdd.clone(),
            tau: tau.clone(),
            power: p,
        });
    }
    Ok(out)
}

/// The energy of a motion of a cycle's segment under a model (for `evaluate`).
///
/// # Errors
/// As [`energy::energy`].
pub fn segment_energy(
    motion: &dyn Motion,
    dynamics: &dyn InverseDynamics,
    power: &PowerModel,
) -> Result<f64, PlanError> {
    Ok(energy::reported(motion, dynamics, power)?.total_j)
}

#[cfg(test)]
mod tests;
