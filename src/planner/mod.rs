//! Energy-optimal point-to-point planning: the paper's steps 4 and 5, (14)-(26).
//!
//! Each joint moves along the quartic `q(t) = a t^4 + b t^3 + k t^2 + q0` with zero end
//! velocities ([`crate::trajectory`]); the free parameters `K = [k_1 .. k_n]` (and the duration
//! `Tf` when a range is given) are chosen by IWOA (or WOA, Cuckoo Search) to minimise the energy
//! predicted by a dynamics model ([`crate::energy`]), optionally plus `time_weight * Tf`.
//!
//! **Constraints are met by construction where they have closed forms.** For a duration `Tf`
//! the values of `k_i` that keep joint i inside its position limits and velocity and
//! acceleration ratings over the whole motion form an interval ([`trajectory::feasible_k`]); the
//! optimiser searches a unit coordinate `s_i in [0, 1]` mapped onto it, so every candidate is
//! kinematically feasible and the boundary (where the optimum often lies) is reached exactly.
//! With a free duration the lower end of the range is raised to the shortest duration the
//! ratings allow ([`trajectory::shortest_feasible_duration_joints`]). Torque ratings depend on
//! the dynamics, so they are a penalty during the search and a hard check of the result at the
//! reporting rule's nodes (about 200), both end points and the motion's breaks: a plan that
//! breaks a torque rating is never returned as feasible.
//!
//! After the swarm, the refinement (`polish`, on by default) tries a grid over every pair of
//! coordinates ([`pair_grid`]) and then coordinate line searches ([`polish`]). The swarm
//! integrates energy with a coarse composite Gauss-Legendre rule (12 nodes), the pair grid and
//! the first polish sweep too, the second sweep with a finer one (36 nodes); the reported
//! energy is [`energy::reported`]: the rule [`Quadrature::reporting`] (about 200 nodes, the
//! motion's pieces split where a torque may jump) with its panels cut again where a torque
//! changes sign, within about 1e-9 of the same rule on 64 times the panels.

pub mod cycle;
pub use cycle::{
    Cycle, CycleRequest, CycleTask, SegmentRequest, Waypoint, plan_cycle, plan_cycle_task,
};
mod objective;
mod refine;
pub mod target;
pub use target::{BranchReport, MAX_BRANCH_PAIRS, PlanBranch, PlanTask, Target, plan_task};
#[cfg(test)]
pub(crate) mod tests;

use std::sync::atomic::AtomicBool;
use std::time::Instant;

use serde::{Deserialize, Serialize};
use thiserror::Error;
use utoipa::ToSchema;

use crate::dynamics::{DomainRanges, InverseDynamics, StateBatch};
use crate::energy::{self, EnergyError, EnergyModel, PowerModel, Quadrature};
use crate::field::FieldPath;
use crate::optim::{self, Algorithm, Bounds, Cuckoo, Iwoa, Objective, Settings, Woa};
use crate::robot::Robot;
use crate::trajectory::{
    self, JointLimits1D, Motion, Piecewise, PolyFamily, RestToRest, Trajectory,
};

use objective::{Integrand, PlanObjective};

/// Why a plan could not be made.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum PlanError {
    /// A request field is invalid.
    #[error("{field}: {reason}")]
    Invalid { field: FieldPath, reason: String },
    /// No member of the family satisfies the limits; `shortest_duration_s` says what would.
    #[error("{reason}")]
    Infeasible {
        reason: String,
        shortest_duration_s: Option<f64>,
    },
    #[error(transparent)]
    Energy(#[from] EnergyError),
    #[error("planning was cancelled")]
    Cancelled,
    /// A pose (`field`) that no joint vector inside the limits reaches: the residuals of the
    /// closest configuration inverse kinematics found (see
    /// [`KinematicsError::Unreachable`](crate::kinematics::KinematicsError::Unreachable)).
    #[error(
        "{field}: the pose is unreachable within the joint limits: the closest configuration \
         found misses it by {distance_m:.6} m and {angle_rad:.6} rad"
    )]
    Unreachable {
        field: FieldPath,
        distance_m: f64,
        angle_rad: f64,
        closest_q: Vec<f64>,
    },
}

impl PlanError {
    fn invalid(field: FieldPath, reason: impl Into<String>) -> Self {
        Self::Invalid {
            field,
            reason: reason.into(),
        }
    }
}

/// The duration: fixed, or a range searched together with K.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum DurationSpec {
    Fixed(f64),
    Range(f64, f64),
}

/// The optimiser of the search.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum AlgorithmName {
    #[default]
    Iwoa,
    Woa,
    Cuckoo,
}

impl AlgorithmName {
    pub fn parse(name: &str) -> Option<Self> {
        match name {
            "iwoa" => Some(Self::Iwoa),
            "woa" => Some(Self::Woa),
            "cuckoo" => Some(Self::Cuckoo),
            _ => None,
        }
    }
}

/// Optimiser settings of a plan or cycle request (every field has a default).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields, default)]
pub struct OptimizerSpec {
    /// `iwoa` (default), `woa` or `cuckoo`.
    pub algorithm: AlgorithmName,
    /// Whales (nests) `Q`: 4 to 10 000 for `iwoa`, 2 to 10 000 for `woa` and `cuckoo`.
    pub population: usize,
    /// Iterations `Tmax`.
    pub iterations: usize,
    /// Seed of the search: the same request gives the same plan.
    pub seed: u64,
    /// Singer map parameter of IWOA.
    pub mu: f64,
    /// Refine the swarm's best point: a grid over pairs of coordinates, then coordinate line
    /// searches.
    pub polish: bool,
    /// Gradient iterations of the refinement in a richer family (`polynomial_degree > 4`);
    /// 0 keeps the quartic optimum. A work cycle's fly-by search gets 4 times as many.
    pub refine_iterations: usize,
}

impl Default for OptimizerSpec {
    /// The service default: fast (milliseconds) and within 1 % of the paper settings' energy.
    fn default() -> Self {
        Self {
            algorithm: AlgorithmName::Iwoa,
            population: 16,
            iterations: 25,
            seed: 0,
            mu: 1.03,
            polish: true,
            refine_iterations: 100,
        }
    }
}

impl OptimizerSpec {
    /// The paper's settings: `Q = 200`, `Tmax = 400`, `mu = 1.03` (and a refinement run
    /// close to convergence).
    pub fn paper() -> Self {
        Self {
            population: 200,
            iterations: 400,
            refine_iterations: 200,
            ..Self::default()
        }
    }
}

/// What a plan made from a model that knows its training data's coverage may do outside it
/// ([`InverseDynamics::domain`]).
///
/// The default, `auto`, keeps a plan made from a black-box model (the paper's RBF networks,
/// the MLP) inside the data's ranges, because nothing holds such a model's predictions away
/// from its data, and lets a plan made from a physical or grey-box model leave them, because
/// away from the data that model is the rigid-body model on the robot's D-H kinematics
/// ([`InverseDynamics::physical_away_from_data`]). Measured on the reference robot (README,
/// "Domain of validity"): on the paper's 500 s excitation the energy-optimal moves use the
/// outer tenth of the joint ranges, where the paper's RBF model happens still to be right, and
/// keeping it inside cost 4.5 % to 21 % true energy (`allow` takes that back, at the user's
/// risk); on a production-like log keeping the grey-box model inside cost it accuracy it had.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum DomainPolicy {
    /// `avoid` for a black-box model, `allow` for a physical or grey-box one; the plan's
    /// `model_domain.policy` says which was applied.
    #[default]
    Auto,
    /// Keep the plan inside the per-joint ranges of `q` and `qd` (the inputs the models are
    /// nonlinear in) the training data covered, widened to take in the start and goal (and a
    /// ten-thousandth of the range beyond one outside the data), as hard limits exactly like
    /// the robot's own ratings, whenever the move is feasible within them;
    /// otherwise plan within the robot's ratings and say so.
    Avoid,
    /// Plan within the robot's ratings only; the plan reports how far it left the data.
    Allow,
}

/// A request's `outside_model_domain`: the default when absent.
pub(crate) fn parse_domain_policy(name: Option<&str>) -> Result<DomainPolicy, PlanError> {
    name.map(|name| {
        DomainPolicy::parse(name).ok_or_else(|| {
            PlanError::invalid(
                FieldPath::key("outside_model_domain"),
                format!("unknown policy {name:?}: expected auto, avoid or allow"),
            )
        })
    })
    .transpose()
    .map(Option::unwrap_or_default)
}

impl DomainPolicy {
    pub fn parse(name: &str) -> Option<Self> {
        match name {
            "auto" => Some(Self::Auto),
            "avoid" => Some(Self::Avoid),
            "allow" => Some(Self::Allow),
            _ => None,
        }
    }

    /// The policy applied to plans made from `dynamics`: `auto` decided, the others as given.
    pub fn applied_to(self, dynamics: &dyn InverseDynamics) -> Self {
        match self {
            Self::Auto if dynamics.physical_away_from_data() => Self::Allow,
            Self::Auto => Self::Avoid,
            other => other,
        }
    }
}

/// A planning task.
#[derive(Debug, Clone, PartialEq)]
pub struct PlanRequest {
    /// Start configuration, rad.
    pub start: Vec<f64>,
    /// Goal configuration, rad.
    pub goal: Vec<f64>,
    pub duration: DurationSpec,
    pub energy_model: EnergyModel,
    pub optimizer: OptimizerSpec,
    /// Sample the plan every this many seconds in the output (none if `None`).
    pub sample_period_s: Option<f64>,
    /// Joules per second of move time added to the objective when the duration is free.
    pub time_weight: f64,
    /// The trajectory family (default: the paper's quartic).
    pub family: PolyFamily,
    /// The controller's tick, s: the duration is rounded up to a whole number of ticks and
    /// samples fall exactly on them (the last one at the goal, at rest).
    pub control_period_s: Option<f64>,
    /// Whether the plan may leave the model's training data coverage (see [`DomainPolicy`]).
    pub outside_model_domain: DomainPolicy,
}

/// Peak magnitudes per joint.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct Peaks {
    /// max |qd|, rad/s (exact).
    pub qd: Vec<f64>,
    /// max |qdd|, rad/s^2 (exact).
    pub qdd: Vec<f64>,
    /// max |tau|, N*m: at the reporting rule's nodes, at and just inside both ends, on both
    /// sides of every break and at each joint's peak between nodes.
    pub tau: Vec<f64>,
    /// max |jerk|, rad/s^3 (exact).
    #[serde(default)]
    pub jerk: Vec<f64>,
}

/// Distance from each peak to its limit (positive = inside); `None` where there is no rating.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct Margins {
    /// Smallest distance of the position to either limit, rad.
    pub position: Vec<f64>,
    pub qd: Vec<Option<f64>>,
    pub qdd: Vec<Option<f64>>,
    pub tau: Vec<Option<f64>>,
    /// rad/s^3.
    #[serde(default)]
    pub jerk: Vec<Option<f64>>,
}

/// Energy, peaks and limit margins of one trajectory under one model.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct Assessment {
    pub energy_j: f64,
    pub energy_per_joint_j: Vec<f64>,
    pub peaks: Peaks,
    pub margins: Margins,
    /// Every limit respected.
    pub within_limits: bool,
    /// Human-readable list of the limits broken.
    pub violations: Vec<String>,
}

/// A baseline trajectory of the same duration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct Baseline {
    /// Per joint the coefficients, highest power first (one polynomial over the whole move).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub polynomials: Vec<Vec<f64>>,
    /// A piecewise baseline's pieces, in order.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub pieces: Vec<BaselinePiece>,
    #[serde(flatten)]
    pub assessment: Assessment,
}

/// One piece of a piecewise baseline: per joint a polynomial in the piece's own time.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct BaselinePiece {
    /// When the piece starts, s from the start of the move.
    pub start_s: f64,
    pub duration_s: f64,
    /// Per joint the coefficients, highest power first, in the piece's time from 0.
    pub polynomials: Vec<Vec<f64>>,
}

/// The baselines: the cubic and quintic of the same duration, and the synchronised trapezoidal
/// and seven-segment S-curve profiles a robot controller runs (absent when no such profile of
/// this duration respects the ratings; see `trajectory::trapezoid`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct Baselines {
    pub cubic: Baseline,
    pub quintic: Baseline,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub trapezoid: Option<Baseline>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub s_curve: Option<Baseline>,
}

/// Energy saved relative to each baseline, percent of the baseline's energy.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct Savings {
    pub vs_cubic: f64,
    pub vs_quintic: f64,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub vs_trapezoid: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub vs_s_curve: Option<f64>,
}

fn quartic_degree() -> usize {
    4
}

/// How the refinement in a richer family went.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct RefinementReport {
    /// Gradient iterations.
    pub iterations: usize,
    pub evaluations: u64,
    /// Energy of the search's start (the quartic optimum; the quintic with acceleration rest),
    /// J, on the reporting rule.
    pub start_energy_j: f64,
    /// Energy saved against the start, percent (0 when the start was kept).
    pub improvement_percent: f64,
    /// Whether the refined member was kept (false: the start was better or the refinement found
    /// no member within the limits).
    pub accepted: bool,
    /// Scale of the step towards the search's result that the exact limit check kept, from
    /// the feasible anchor whose pull-back was best (the zero shape, i.e. the cubic or, with
    /// acceleration rest, the quintic; the start; or an earlier stage's result); 1: the
    /// search's result itself.
    pub kept_fraction: f64,
}

/// How the search went.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct SolverReport {
    pub algorithm: AlgorithmName,
    pub population: usize,
    pub iterations: usize,
    pub seed: u64,
    pub evaluations: u64,
    pub termination: optim::Termination,
    pub solve_time_s: f64,
    /// Best objective value (J) after each iteration.
    pub history: Vec<f64>,
    /// The refinement in the richer family (absent for the quartic).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub refinement: Option<RefinementReport>,
}

/// One output sample of a plan.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct PlanSample {
    pub t: f64,
    pub q: Vec<f64>,
    pub qd: Vec<f64>,
    pub qdd: Vec<f64>,
    pub tau: Vec<f64>,
    /// Total power, W.
    pub power: f64,
}

/// An energy-optimal plan.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct Plan {
    /// Joint positions the move starts from and ends at, rad (for a pose, those of the
    /// inverse-kinematics branch chosen). Absent from plans stored before they were reported;
    /// the polynomials give them at `t = 0` and `t = duration_s`.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub start: Vec<f64>,
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub goal: Vec<f64>,
    pub duration_s: f64,
    /// Degree of the trajectory family (4: the paper's quartic).
    #[serde(default = "quartic_degree")]
    pub polynomial_degree: usize,
    /// The end conditions every joint's polynomial meets besides start and goal.
    #[serde(default)]
    pub rest_to_rest: RestToRest,
    /// The controller's tick the duration was rounded to, s.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub control_period_s: Option<f64>,
    /// Per joint the coefficients, highest power first (`[a, b, k, d, e]` for the quartic,
    /// `polynomial_degree + 1` of them).
    pub polynomials: Vec<Vec<f64>>,
    pub energy_model: EnergyModel,
    /// Predicted energy, J.
    pub energy_j: f64,
    pub energy_per_joint_j: Vec<f64>,
    pub peaks: Peaks,
    pub margins: Margins,
    pub baselines: Baselines,
    pub saving_percent: Savings,
    pub solver: SolverReport,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub samples: Option<Vec<PlanSample>>,
    /// For a model that carries its training data's coverage: how far the plan leaves it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub model_domain: Option<DomainReport>,
    /// With a pose for the start or the goal: the inverse-kinematics branches compared and the
    /// one chosen (`planner::plan_task`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub branches: Option<BranchReport>,
}

/// How far a plan's states lie outside the region the model's training data covered.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct DomainReport {
    /// The policy the plan was made under, `avoid` or `allow` (`auto` decided for the model;
    /// `allow` for plans stored before there was a policy).
    #[serde(default = "no_policy")]
    pub policy: DomainPolicy,
    /// Whether the plan was kept inside the training data's per-joint ranges of `q` and `qd`
    /// (policy `avoid`, when the move is feasible within them).
    #[serde(default)]
    pub within_ranges: bool,
    /// Largest distance beyond the covered region over the move (dimensionless: positions per
    /// joint half-range, velocities per rating; 0 inside).
    pub max_distance: f64,
    /// Share of the move's time spent outside the covered region.
    pub outside_fraction: f64,
    /// Whether any state of the move lies outside.
    pub outside: bool,
}

fn no_policy() -> DomainPolicy {
    DomainPolicy::Allow
}

/// The plan's states at the reporting nodes against the model's domain: one trajectory, or a
/// cycle's segments in order (the outside fraction weighted by their durations).
pub(crate) fn domain_report(
    segments: &[&Trajectory],
    domain: &dyn crate::dynamics::Domain,
    policy: DomainPolicy,
    within_ranges: bool,
) -> DomainReport {
    let (mut max_distance, mut outside_time, mut total_time) = (0.0f64, 0.0, 0.0);
    let mut distance = Vec::new();
    for traj in segments {
        let quad = Quadrature::reporting(*traj);
        distance.resize(quad.len(), 0.0);
        let times: Vec<f64> = quad.nodes.iter().map(|x| x * traj.duration).collect();
        let states = crate::energy::States::kinematics(*traj, &times);
        let batch = StateBatch::new(traj.dof(), times.len(), &states.q, &states.qd, &states.qdd);
        domain.distances(&batch, &mut distance);
        for ((d, w), valid) in distance.iter().zip(&quad.weights).zip(&states.valid) {
            if *valid {
                max_distance = max_distance.max(*d);
                if *d > 0.0 {
                    outside_time += w * traj.duration;
                }
            }
        }
        total_time += traj.duration;
    }
    DomainReport {
        policy,
        within_ranges,
        max_distance,
        outside_fraction: if total_time > 0.0 {
            outside_time / total_time
        } else {
            0.0
        },
        outside: max_distance > 0.0,
    }
}

impl Plan {
    /// The planned trajectory.
    pub fn trajectory(&self) -> Result<Trajectory, trajectory::TrajectoryError> {
        let joints = self
            .polynomials
            .iter()
            .map(|c| trajectory::JointPolynomial::from_coefficients(c))
            .collect::<Result<Vec<_>, _>>()?;
        Trajectory::new(self.duration_s, joints)
    }
}

/// How far beyond a start, goal or waypoint outside a model's data the data fence reaches, as
/// a fraction of the data's range of that joint ([`JointRatings::within_points`]). A motion
/// that rests exactly on a fence edge must leave it with its acceleration pointing inward to
/// the last bit: the shipped pick-and-place cycle's fly-by search from the shipped model ended
/// 4e-9 rad past such an edge (the place waypoint of joint 1, outside the data) in every stage
/// and was rejected. A ten-thousandth of the range (about 0.2 mrad) is far inside what the
/// data's coverage means and far outside such round-off.
pub const POINT_MARGIN: f64 = 1e-4;

/// The most output samples a plan or cycle document may hold: samples every
/// `sample_period_s` (or, without one, every `control_period_s`) over the longest move time of
/// a plan or the takt of a cycle. The service declares it in its API document; a controller
/// streams longer sample series from the service's `.../samples` instead.
pub const MAX_SAMPLES: usize = 10_000;

/// Checks a document's output samples against [`MAX_SAMPLES`]: every `sample_period_s`, or
/// every `control_period_s` without one, over `span` s. Periods that are not positive numbers
/// are left to the checks of their own fields.
pub(crate) fn check_sample_count(
    sample_period_s: Option<f64>,
    control_period_s: Option<f64>,
    span: f64,
) -> Result<(), PlanError> {
    let (field, period) = match (sample_period_s, control_period_s) {
        (Some(p), _) => ("sample_period_s", p),
        (None, Some(p)) => ("control_period_s", p),
        (None, None) => return Ok(()),
    };
    if period.is_finite() && period > 0.0 && span.is_finite() && span / period > MAX_SAMPLES as f64
    {
        return Err(PlanError::invalid(
            FieldPath::key(field),
            format!(
                "{period} s gives more than {MAX_SAMPLES} output samples over {span} s (stream \
                 longer series from the samples endpoint)"
            ),
        ));
    }
    Ok(())
}

/// The shortest controller tick accepted, s.
pub const MIN_CONTROL_PERIOD: f64 = 1e-4;
/// The longest controller tick accepted, s.
pub const MAX_CONTROL_PERIOD: f64 = 1.0;
/// The longest move time, s (a fixed `duration_s` and either end of a range).
pub const MAX_DURATION_S: f64 = 3600.0;
/// The smallest swarm of WOA and Cuckoo Search, and of IWOA (whose neighbourhood needs four).
pub const MIN_POPULATION: usize = 2;
pub const MIN_IWOA_POPULATION: usize = 4;
/// The largest swarm.
pub const MAX_POPULATION: usize = 10_000;
/// The most optimiser iterations.
pub const MAX_ITERATIONS: usize = 100_000;
/// The most refinement iterations in a richer family.
pub const MAX_REFINE_ITERATIONS: usize = 10_000;
/// The range of IWOA's Singer-map parameter `mu`.
pub use crate::optim::iwoa::{MAX_MU, MIN_MU};

/// `t` rounded up to a whole number of ticks of `period` (a relative 1e-9 below a tick counts
/// as on it), as `ticks * period` exactly.
#[must_use]
pub fn round_to_ticks(t: f64, period: f64) -> f64 {
    let ticks = (t / period * (1.0 - 1e-9)).ceil().max(1.0);
    ticks * period
}

/// Relative tolerance of every limit check (round-off of exact extrema at a binding limit).
const LIMIT_TOL: f64 = 1e-9;

/// A robot's per-joint limits as the planner uses them.
pub struct JointRatings {
    pub limits: Vec<JointLimits1D>,
}

impl JointRatings {
    pub fn of(robot: &Robot) -> Self {
        let limits = robot
            .joints()
            .iter()
            .map(|j| JointLimits1D {
                q_min: j.limits.q_min,
                q_max: j.limits.q_max,
                qd_max: j.limits.qd_max,
                qdd_max: j.limits.qdd_max,
                jerk_max: j.limits.jerk_max,
            })
            .collect();
        Self { limits }
    }

    /// These ratings narrowed to the ranges a model's training data covered, widened to take
    /// in `start` and `goal`: positions within the data's `[min, max]` per joint, velocity
    /// ratings at most the largest speed the data reached. Accelerations are not narrowed: the
    /// models are linear in `qdd` (`M(q) qdd`), nonlinear in `(q, qd)` only, as in
    /// [`crate::identify::coverage`].
    pub fn within(&self, ranges: &DomainRanges<'_>, start: &[f64], goal: &[f64]) -> Self {
        self.within_points(ranges, &[start, goal])
    }

    /// [`within`](Self::within), widened to take in every one of `points` (a cycle's
    /// waypoints). A point outside the data's range widens it to [`POINT_MARGIN`] of that
    /// range beyond the point, so that a motion resting there is not held on a knife edge.
    pub fn within_points(&self, ranges: &DomainRanges<'_>, points: &[&[f64]]) -> Self {
        let limits = self
            .limits
            .iter()
            .enumerate()
            .map(|(j, l)| {
                let [lo, hi] = ranges.q.get(j).copied().unwrap_or([l.q_min, l.q_max]);
                let (first, last) = points
                    .iter()
                    .filter_map(|p| p.get(j).copied())
                    .fold((lo, hi), |(a, b), x| (a.min(x), b.max(x)));
                let margin = POINT_MARGIN * (hi - lo);
                let a = if first < lo { first - margin } else { lo };
                let b = if last > hi { last + margin } else { hi };
                let magnitude = |r: &[[f64; 2]]| r.get(j).map(|[lo, hi]| lo.abs().max(hi.abs()));
                let tighter = |rating: Option<f64>, data: Option<f64>| match (rating, data) {
                    (Some(r), Some(d)) => Some(r.min(d)),
                    (r, d) => r.or(d),
                };
                JointLimits1D {
                    q_min: l.q_min.max(a),
                    q_max: l.q_max.min(b),
                    qd_max: tighter(l.qd_max, magnitude(ranges.qd)),
                    qdd_max: l.qdd_max,
                    jerk_max: l.jerk_max,
                }
            })
            .collect();
        Self { limits }
    }

    /// Whether the trajectory's exact extrema respect every position limit and rating
    /// (no tolerance: what passes here passes [`assess`]).
    pub fn kinematics_respected(&self, t: &Trajectory) -> bool {
        t.joints.len() == self.limits.len()
            && t.joints.iter().zip(&self.limits).all(|(j, l)| {
                let x = j.extrema(t.duration);
                let slack = LIMIT_TOL * (1.0 + l.q_max.abs().max(l.q_min.abs()));
                let within = |peak: f64, limit: Option<f64>| {
                    limit.is_none_or(|lim| peak <= lim + LIMIT_TOL * lim)
                };
                x.position.min.value >= l.q_min - slack
                    && x.position.max.value <= l.q_max + slack
                    && within(x.velocity.max_abs(), l.qd_max)
                    && within(x.acceleration.max_abs(), l.qdd_max)
                    && within(x.jerk.max_abs(), l.jerk_max)
            })
    }
}

/// Checks a request against the robot and the dynamics before any search: what [`plan`] runs
/// first. Public for the fuzz targets only (`fuzz/`), which check request bodies against the
/// reference robot without planning.
#[doc(hidden)]
pub fn check_request(
    robot: &Robot,
    dynamics: &dyn InverseDynamics,
    req: &PlanRequest,
) -> Result<(), PlanError> {
    let robot_err = |e: crate::robot::RobotError| {
        PlanError::invalid(
            e.field().clone(),
            e.to_string()
                .split_once(": ")
                .map(|(_, r)| r.to_owned())
                .unwrap_or_default(),
        )
    };
    robot
        .check_configuration(&FieldPath::key("start"), &req.start)
        .map_err(robot_err)?;
    robot
        .check_configuration(&FieldPath::key("goal"), &req.goal)
        .map_err(robot_err)?;
    if dynamics.dof() != robot.dof() {
        return Err(PlanError::invalid(
            FieldPath::key("dynamics"),
            format!(
                "the model has {} joints, the robot {}",
                dynamics.dof(),
                robot.dof()
            ),
        ));
    }
    let duration_ok = |v: f64| v.is_finite() && v > 0.0 && v <= MAX_DURATION_S;
    match req.duration {
        DurationSpec::Fixed(t) if !duration_ok(t) => {
            return Err(PlanError::invalid(
                FieldPath::key("duration_s"),
                format!("must be a finite number of seconds in (0, {MAX_DURATION_S}], got {t}"),
            ));
        }
        DurationSpec::Range(a, b) if !(duration_ok(a) && duration_ok(b) && a < b) => {
            return Err(PlanError::invalid(
                FieldPath::key("duration_range_s"),
                format!(
                    "must be [min, max] with 0 < min < max <= {MAX_DURATION_S} s, got [{a}, {b}]"
                ),
            ));
        }
        _ => {}
    }
    let o = &req.optimizer;
    let opt = FieldPath::key("optimizer");
    if !(MIN_POPULATION..=MAX_POPULATION).contains(&o.population)
        || (o.algorithm == AlgorithmName::Iwoa && o.population < MIN_IWOA_POPULATION)
    {
        return Err(PlanError::invalid(
            opt.at("population"),
            format!(
                "must be {MIN_IWOA_POPULATION} to {MAX_POPULATION} ({MIN_POPULATION} for \
                 woa/cuckoo), got {}",
                o.population
            ),
        ));
    }
    if !(1..=MAX_ITERATIONS).contains(&o.iterations) {
        return Err(PlanError::invalid(
            opt.at("iterations"),
            format!("must be 1 to {MAX_ITERATIONS}, got {}", o.iterations),
        ));
    }
    if o.refine_iterations > MAX_REFINE_ITERATIONS {
        return Err(PlanError::invalid(
            opt.at("refine_iterations"),
            format!(
                "must be 0 to {MAX_REFINE_ITERATIONS}, got {}",
                o.refine_iterations
            ),
        ));
    }
    if !(MIN_MU..=MAX_MU).contains(&o.mu) {
        return Err(PlanError::invalid(
            opt.at("mu"),
            format!("must be within [{MIN_MU}, {MAX_MU}], got {}", o.mu),
        ));
    }
    if let Some(p) = req.control_period_s
        && !(p.is_finite() && (MIN_CONTROL_PERIOD..=MAX_CONTROL_PERIOD).contains(&p))
    {
        return Err(PlanError::invalid(
            FieldPath::key("control_period_s"),
            format!(
                "must be a number of seconds in [{MIN_CONTROL_PERIOD}, {MAX_CONTROL_PERIOD}], \
                 got {p}"
            ),
        ));
    }
    if let Some(p) = req.sample_period_s {
        let tmax = match req.duration {
            DurationSpec::Fixed(t) => t,
            DurationSpec::Range(_, b) => b,
        };
        if !(p.is_finite() && p > 0.0) || tmax / p > MAX_SAMPLES as f64 {
            return Err(PlanError::invalid(
                FieldPath::key("sample_period_s"),
                format!("must be positive and give at most {MAX_SAMPLES} samples, got {p}"),
            ));
        }
    }
    if !(req.time_weight.is_finite() && req.time_weight >= 0.0) {
        return Err(PlanError::invalid(
            FieldPath::key("time_weight"),
            format!("must be finite and non-negative, got {}", req.time_weight),
        ));
    }
    Ok(())
}

fn algorithm(o: &OptimizerSpec) -> Result<Algorithm, PlanError> {
    Ok(match o.algorithm {
        AlgorithmName::Iwoa => Algorithm::Iwoa(Iwoa::default().with_mu(o.mu).map_err(|e| {
            PlanError::invalid(FieldPath::key("optimizer").at("mu"), e.to_string())
        })?),
        AlgorithmName::Woa => Algorithm::Woa(Woa::default()),
        AlgorithmName::Cuckoo => Algorithm::Cuckoo(Cuckoo::default()),
    })
}

/// Plans an energy-optimal motion from `start` to `goal` under `dynamics`.
pub fn plan(
    robot: &Robot,
    dynamics: &dyn InverseDynamics,
    req: &PlanRequest,
    cancel: Option<&AtomicBool>,
) -> Result<Plan, PlanError> {
    check_request(robot, dynamics, req)?;
    let started = Instant::now();
    fenced(
        robot,
        dynamics,
        req.outside_model_domain,
        |own, ranges| own.within(ranges, &req.start, &req.goal),
        |limits| plan_within(robot, dynamics, req, limits, started, cancel),
    )
}

/// The limits of one planning pass: the robot's own ratings, the fence of a model's coverage
/// when there is one, and the domain policy applied.
pub(crate) struct Limits<'a> {
    pub(crate) own: &'a JointRatings,
    pub(crate) covered: Option<&'a JointRatings>,
    pub(crate) policy: DomainPolicy,
}

impl Limits<'_> {
    /// What the search keeps to: the fence if there is one, else the robot's ratings.
    pub(crate) fn ratings(&self) -> &JointRatings {
        self.covered.unwrap_or(self.own)
    }
}

/// Runs one planning `pass` (a plan or a cycle) under the domain policy `requested`: when it
/// applies as `avoid` to `dynamics` and the model knows its data's ranges, within the fence
/// `narrow` draws from the robot's ratings and those ranges, and again within the robot's own
/// ratings if that is infeasible; otherwise within the robot's ratings only.
///
/// The passes run on a thread of the current rayon pool (the global one unless the caller
/// installed its own), so that the search's parallel parts are joins between that pool's
/// threads rather than hand-overs from a thread outside it, and its serial parts (the line
/// searches) can share a batch with the pool's other thread.
pub(crate) fn fenced<T: Send>(
    robot: &Robot,
    dynamics: &dyn InverseDynamics,
    requested: DomainPolicy,
    narrow: impl Fn(&JointRatings, &DomainRanges<'_>) -> JointRatings + Sync,
    pass: impl Fn(Limits<'_>) -> Result<T, PlanError> + Sync,
) -> Result<T, PlanError> {
    rayon::scope(|_| fenced_here(robot, dynamics, requested, &narrow, &pass))
}

fn fenced_here<T>(
    robot: &Robot,
    dynamics: &dyn InverseDynamics,
    requested: DomainPolicy,
    narrow: &dyn Fn(&JointRatings, &DomainRanges<'_>) -> JointRatings,
    pass: &dyn Fn(Limits<'_>) -> Result<T, PlanError>,
) -> Result<T, PlanError> {
    let own = JointRatings::of(robot);
    let policy = requested.applied_to(dynamics);
    let ranges = dynamics.domain().and_then(|d| d.ranges());
    if let (Some(ranges), DomainPolicy::Avoid) = (ranges, policy) {
        let covered = narrow(&own, &ranges);
        let limits = Limits {
            own: &own,
            covered: Some(&covered),
            policy,
        };
        match pass(limits) {
            // The move needs more than the data covered: plan within the robot's own ratings.
            Err(PlanError::Infeasible { .. }) => {}
            other => return other,
        }
    }
    pass(Limits {
        own: &own,
        covered: None,
        policy,
    })
}

/// [`plan`] within `limits`; the baselines keep the robot's own ratings (a controller's
/// profiles know nothing of the model).
fn plan_within(
    robot: &Robot,
    dynamics: &dyn InverseDynamics,
    req: &PlanRequest,
    limits: Limits<'_>,
    started: Instant,
    cancel: Option<&AtomicBool>,
) -> Result<Plan, PlanError> {
    let power = PowerModel::new(robot, req.energy_model)?;
    let (own, ratings) = (limits.own, limits.ratings());
    let within_ranges = limits.covered.is_some();
    // The baselines depend on the move and its duration only, so with a fixed duration they
    // are computed beside the search's line searches ([`search_beside`]) and kept if the
    // plan's duration is that one, as it always is.
    let fixed = match req.duration {
        DurationSpec::Fixed(t) => Some(req.on_ticks(t)),
        DurationSpec::Range(..) => None,
    };
    let (
        Searched {
            trajectory: best,
            assessment,
            mut solver,
        },
        early,
    ) = search_beside(robot, dynamics, &power, req, ratings, cancel, || {
        fixed.map(|tf| (tf, baselines(robot, dynamics, &power, req, own, tf)))
    })?;
    let tf = best.duration;
    let baselines = match early {
        Some((t, b)) if t.to_bits() == tf.to_bits() => b?,
        _ => baselines(robot, dynamics, &power, req, own, tf)?,
    };
    let saving = |b: &Baseline| {
        100.0 * (b.assessment.energy_j - assessment.energy_j) / b.assessment.energy_j
    };
    let saving_percent = Savings {
        vs_cubic: saving(&baselines.cubic),
        vs_quintic: saving(&baselines.quintic),
        vs_trapezoid: baselines.trapezoid.as_ref().map(saving),
        vs_s_curve: baselines.s_curve.as_ref().map(saving),
    };
    let samples = req
        .sample_period_s
        .or(req.control_period_s)
        .map(|p| sample(&best, dynamics, &power, p));
    let model_domain = dynamics
        .domain()
        .map(|d| domain_report(&[&best], d, limits.policy, within_ranges));
    Ok(Plan {
        start: req.start.clone(),
        goal: req.goal.clone(),
        duration_s: tf,
        polynomial_degree: req.family.degree(),
        rest_to_rest: req.family.rest(),
        control_period_s: req.control_period_s,
        polynomials: coefficients(&best),
        energy_model: req.energy_model,
        energy_j: assessment.energy_j,
        energy_per_joint_j: assessment.energy_per_joint_j,
        peaks: assessment.peaks,
        margins: assessment.margins,
        baselines,
        saving_percent,
        solver: {
            solver.solve_time_s = started.elapsed().as_secs_f64();
            solver
        },
        samples,
        model_domain,
        branches: None,
    })
}

impl PlanRequest {
    /// A fixed duration `t` as planned: rounded up to a whole number of the controller's
    /// ticks if there is a control period.
    fn on_ticks(&self, t: f64) -> f64 {
        self.control_period_s.map_or(t, |p| round_to_ticks(t, p))
    }
}

/// The baselines of a plan at duration `tf`: the cubic and quintic through the same end
/// points, and the synchronised trapezoid and S-curve within the robot's own ratings `own`,
/// each with its assessment on the reporting rule.
fn baselines(
    robot: &Robot,
    dynamics: &dyn InverseDynamics,
    power: &PowerModel,
    req: &PlanRequest,
    own: &JointRatings,
    tf: f64,
) -> Result<Baselines, PlanError> {
    let goal_err =
        |e: trajectory::TrajectoryError| PlanError::invalid(FieldPath::key("goal"), e.to_string());
    let cubic = Trajectory::cubic(&req.start, &req.goal, tf).map_err(goal_err)?;
    let quintic = Trajectory::quintic(&req.start, &req.goal, tf).map_err(goal_err)?;
    let baseline = |t: &Trajectory| -> Result<Baseline, PlanError> {
        Ok(Baseline {
            polynomials: coefficients(t),
            pieces: Vec::new(),
            assessment: assess(robot, dynamics, power, t)?,
        })
    };
    let profile = |p: Option<Piecewise>| -> Result<Option<Baseline>, PlanError> {
        let Some(p) = p else {
            return Ok(None);
        };
        Ok(Some(Baseline {
            polynomials: Vec::new(),
            pieces: p
                .pieces
                .iter()
                .zip(&p.starts)
                .map(|(piece, &start_s)| BaselinePiece {
                    start_s,
                    duration_s: piece.duration,
                    polynomials: coefficients(piece),
                })
                .collect(),
            assessment: assess(robot, dynamics, power, &p)?,
        }))
    };
    let trapezoid =
        trajectory::trapezoid(&req.start, &req.goal, tf, &own.limits).map_err(goal_err)?;
    let s_curve = trajectory::s_curve(&req.start, &req.goal, tf, &own.limits).map_err(goal_err)?;
    let ((cubic, quintic), (trapezoid, s_curve)) = rayon::join(
        || rayon::join(|| baseline(&cubic), || baseline(&quintic)),
        || rayon::join(|| profile(trapezoid), || profile(s_curve)),
    );
    Ok(Baselines {
        cubic: cubic?,
        quintic: quintic?,
        trapezoid: trapezoid?,
        s_curve: s_curve?,
    })
}

/// The best trajectory found for one move, its assessment and how the search went (the
/// solve time is the caller's to fill in).
pub(super) struct Searched {
    pub trajectory: Trajectory,
    pub assessment: Assessment,
    pub solver: SolverReport,
}

/// The search of one move within `ratings`: IWOA on the quartic (duration too, for a range),
/// the pair grid and polish, the controller's clock, then the refinement in a richer family.
/// Shared by plans and by every segment of a cycle.
pub(super) fn search(
    robot: &Robot,
    dynamics: &dyn InverseDynamics,
    power: &PowerModel,
    req: &PlanRequest,
    ratings: &JointRatings,
    cancel: Option<&AtomicBool>,
) -> Result<Searched, PlanError> {
    search_beside(robot, dynamics, power, req, ratings, cancel, || ()).map(|(s, ())| s)
}

/// [`search`], running `beside` on the pool's other thread from the end of the pair grid:
/// the sweeps that follow are line searches whose candidates are too small to keep two
/// threads busy, so work that does not depend on the result fills the gaps there instead of
/// competing with the swarm's parallel batches. `beside` runs only if the search gets that
/// far.
pub(super) fn search_beside<R: Send>(
    robot: &Robot,
    dynamics: &dyn InverseDynamics,
    power: &PowerModel,
    req: &PlanRequest,
    ratings: &JointRatings,
    cancel: Option<&AtomicBool>,
    beside: impl FnOnce() -> R + Send,
) -> Result<(Searched, R), PlanError> {
    let limits = &ratings.limits;
    let shortest = trajectory::shortest_feasible_duration_joints(&req.start, &req.goal, limits)
        .map_err(|e| PlanError::invalid(FieldPath::key("goal"), e.to_string()))?;
    // With acceleration rest the search starts from the quintic: it must be feasible.
    let shortest = match req.family.rest() {
        RestToRest::Velocity => shortest,
        RestToRest::Acceleration => shortest.max(quintic_shortest(&req.start, &req.goal, limits)),
    };
    let (t_lo, t_hi) = match req.duration {
        DurationSpec::Fixed(t) => {
            let t = req.on_ticks(t);
            (t, t)
        }
        // Just above the shortest duration, where every joint's interval is non-empty.
        DurationSpec::Range(a, b) => (a.max(shortest * (1.0 + 1e-9)), b),
    };
    if t_hi < shortest || !shortest.is_finite() {
        let family = match req.family.rest() {
            RestToRest::Velocity => "quartic",
            RestToRest::Acceleration => "acceleration-rest",
        };
        return Err(PlanError::Infeasible {
            reason: format!(
                "no {family} move from start to goal within {t_hi} s respects the velocity and \
                 acceleration ratings: the shortest feasible duration is {shortest:.6} s"
            ),
            shortest_duration_s: shortest.is_finite().then_some(shortest),
        });
    }
    let tau_max: Vec<Option<f64>> = robot.joints().iter().map(|j| j.limits.tau_max).collect();
    let integrand = |quad, smooth| Integrand {
        dynamics,
        power,
        tau_max: &tau_max,
        time_weight: req.time_weight,
        quad,
        smooth,
    };
    // The swarm, the pair grid and both sweeps rank candidates without differencing, on the
    // model's ranking evaluation (single precision for the RBF identifier); the
    // refinement and every reported figure use the full evaluation.
    let ranking = crate::dynamics::Ranking(dynamics);
    let ranked = |panels, points| {
        PlanObjective::new(
            Integrand {
                dynamics: &ranking,
                ..integrand(Quadrature::composite(panels, points), None)
            },
            &req.start,
            &req.goal,
            limits,
            (t_lo, t_hi),
        )
    };
    let objective = ranked(SWARM_PANELS, SWARM_POINTS);
    let bounds = Bounds::new(vec![0.0; objective.dim()], vec![1.0; objective.dim()])
        .map_err(|e| PlanError::invalid(FieldPath::key("start"), e.to_string()))?;
    let o = &req.optimizer;
    let settings = Settings::new(o.population, o.iterations)
        .map_err(|e| PlanError::invalid(FieldPath::key("optimizer"), e.to_string()))?
        .with_seed(o.seed);
    let alg = algorithm(o)?;
    let result = optim::minimize(
        &alg,
        &objective,
        &bounds,
        &settings,
        &mut optim::NoopObserver,
        cancel,
    )
    .map_err(|e| PlanError::invalid(FieldPath::key("optimizer"), e.to_string()))?;
    if result.termination == optim::Termination::Cancelled {
        return Err(PlanError::Cancelled);
    }
    // Pairs of coordinates on a grid, then one sweep on the swarm's coarse rule, then one on
    // the fine rule around that point (the coarse rule ranks basins within 0.01 %, so the
    // fine sweep skips the grid).
    let pairs = o
        .polish
        .then(|| pair_grid(&objective, &result.best_x, result.best_value));
    let rest = || -> Result<Searched, PlanError> {
        let (best_x, polish_evaluations) = if let Some((x, v, pair_evals)) = pairs {
            let (x, _, coarse_evals) = polish(&objective, &x, Some(v), 1, true);
            let coarse_evals = coarse_evals + pair_evals;
            let fine = ranked(POLISH_PANELS, POLISH_POINTS);
            let (x, _, evals) = polish(&fine, &x, None, 1, false);
            let evals = evals + coarse_evals;
            (x, evals)
        } else {
            (result.best_x.clone(), 0)
        };
        let mut quartic = objective
            .trajectory(&best_x)
            .ok_or_else(|| PlanError::Infeasible {
                reason: "the search found no trajectory".into(),
                shortest_duration_s: Some(shortest),
            })?;
        // A free duration on the controller's clock: round the search's duration up to a tick
        // (down if that leaves the range) and polish the shape at that duration.
        if let (Some(p), true) = (req.control_period_s, t_lo < t_hi) {
            let up = round_to_ticks(quartic.duration, p);
            let tf = if up <= t_hi { up } else { up - p };
            if tf < t_lo || tf < shortest {
                return Err(PlanError::invalid(
                    FieldPath::key("control_period_s"),
                    format!(
                        "no whole number of {p} s ticks lies in the duration range [{t_lo}, {t_hi}] s"
                    ),
                ));
            }
            let fixed = PlanObjective::new(
                integrand(Quadrature::composite(POLISH_PANELS, POLISH_POINTS), None),
                &req.start,
                &req.goal,
                limits,
                (tf, tf),
            );
            let (x, _, _) = polish(&fixed, &best_x[..req.start.len()], None, 1, true);
            quartic = fixed.trajectory(&x).ok_or_else(|| PlanError::Infeasible {
                reason: format!("no move within the ratings at {tf} s, a whole number of ticks"),
                shortest_duration_s: Some(shortest),
            })?;
        }
        // The start of a richer family's refinement: the quartic optimum, or with acceleration
        // rest the quintic at the quartic optimum's duration (within the range, above the
        // quintic's shortest duration).
        let start = match req.family.rest() {
            RestToRest::Velocity => quartic,
            RestToRest::Acceleration => {
                let tf = quartic.duration.clamp(t_lo, t_hi).max(shortest);
                Trajectory::quintic(&req.start, &req.goal, tf)
                    .map_err(|e| PlanError::invalid(FieldPath::key("goal"), e.to_string()))?
            }
        };
        let start_assessment = assess(robot, dynamics, power, &start)?;
        let (best, assessment, refinement) = if req.family.is_quartic() {
            (start, start_assessment, None)
        } else {
            let refined = refine::refine(
                integrand,
                req.family,
                &start,
                ratings,
                o.refine_iterations,
                cancel,
            )?
            .map(|r| -> Result<_, PlanError> {
                // The candidate within every limit with the least energy, exactly.
                let mut best: Option<(Trajectory, Assessment, f64)> = None;
                for (t, kept) in r.candidates {
                    let a = assess(robot, dynamics, power, &t)?;
                    if a.within_limits && best.as_ref().is_none_or(|b| a.energy_j < b.1.energy_j) {
                        best = Some((t, a, kept));
                    }
                }
                Ok((r.iterations, r.evaluations, best))
            })
            .transpose()?;
            let start_energy_j = start_assessment.energy_j;
            match refined {
                Some((iterations, evaluations, Some((t, a, kept))))
                    if a.energy_j < start_energy_j =>
                {
                    let report = RefinementReport {
                        iterations,
                        evaluations,
                        start_energy_j,
                        improvement_percent: 100.0 * (start_energy_j - a.energy_j) / start_energy_j,
                        accepted: true,
                        kept_fraction: kept,
                    };
                    (t, a, Some(report))
                }
                other => {
                    let (iterations, evaluations, kept_fraction) = other
                        .map_or((0, 0, 0.0), |(i, e, best)| {
                            (i, e, best.map_or(0.0, |(_, _, kept)| kept))
                        });
                    let report = RefinementReport {
                        iterations,
                        evaluations,
                        start_energy_j,
                        improvement_percent: 0.0,
                        accepted: false,
                        kept_fraction,
                    };
                    (start, start_assessment, Some(report))
                }
            }
        };
        if !assessment.within_limits {
            return Err(PlanError::Infeasible {
                reason: format!(
                    "no plan within the ratings was found: {}",
                    assessment.violations.join("; ")
                ),
                shortest_duration_s: Some(shortest),
            });
        }
        let refinement_evaluations = refinement.as_ref().map_or(0, |r| r.evaluations);
        Ok(Searched {
            trajectory: best,
            assessment,
            solver: SolverReport {
                algorithm: o.algorithm,
                population: o.population,
                iterations: result.iterations,
                seed: o.seed,
                evaluations: result.evaluations + polish_evaluations + refinement_evaluations,
                termination: result.termination,
                solve_time_s: 0.0,
                history: result.history,
                refinement,
            },
        })
    };
    let (searched, side) = rayon::join(rest, beside);
    Ok((searched?, side))
}

/// The shortest duration at which the quintic minimum-jerk move respects the velocity,
/// acceleration and jerk ratings: peak `|qd| = 1.875 |Δ| / tf`, peak
/// `|qdd| = (10 / sqrt 3) |Δ| / tf^2`, peak `|jerk| = 60 |Δ| / tf^3`.
fn quintic_shortest(q0: &[f64], q1: &[f64], limits: &[JointLimits1D]) -> f64 {
    q0.iter()
        .zip(q1)
        .zip(limits)
        .map(|((a, b), l)| {
            let d = (b - a).abs();
            let v = l.qd_max.map_or(0.0, |v| 1.875 * d / v);
            let acc = l
                .qdd_max
                .map_or(0.0, |a| (10.0 / 3f64.sqrt() * d / a).sqrt());
            // Peak jerk 60 |Δ| / tf^3, at both ends.
            let jerk = l.jerk_max.map_or(0.0, |j| (60.0 * d / j).cbrt());
            v.max(acc).max(jerk)
        })
        .fold(0.0, f64::max)
}

/// Panels and points per panel of the composite Gauss-Legendre rule the swarm integrates with.
///
/// The swarm needs the ranking of candidates, not their energy to 0.1 %: measured at the
/// paper's settings with the shipped RBF model on the three reproduction tasks, each with
/// move times of 3 s, 5 s and free in [1, 8] s and two seeds, 6 x 2 nodes gave final plans
/// within 0.01 % of those found with 8 x 2 (which earlier matched 12 x 3 within 0.2 %) in
/// three quarters of the time; 4 x 2 moved some by up to 0.02 %.
const SWARM_PANELS: usize = 6;
const SWARM_POINTS: usize = 2;
/// The finer rule of the [`polish`] step's second sweep (the first uses the swarm's rule),
/// which refines the swarm's best where the coarse rule's bias would show. The reported energy is recomputed with [`Quadrature::reporting`].
const POLISH_PANELS: usize = 12;
const POLISH_POINTS: usize = 3;

/// Grid points per coordinate in [`polish`].
const POLISH_GRID: usize = 6;
/// Golden-section steps per coordinate in [`polish`].
const POLISH_STEPS: usize = 12;

/// Grid intervals per coordinate in [`pair_grid`]: points at 0, 1/3, 2/3 and 1.
const PAIR_GRID: usize = 3;

/// Joint moves of two coordinates at a time: for every pair, the `(PAIR_GRID + 1)^2` grid
/// over the unit square (the other coordinates at the current point), keeping the best if it
/// lowers the value. A small swarm often settles where single coordinates cannot move without
/// a loss but a pair can: wrist joints whose energies trade against each other, each at the
/// opposite end of its interval (k at the other position limit). Measured with the shipped
/// model at the default settings (Q = 16, Tmax = 25): without this step 16 of 72 plans (three
/// tasks, move times 3 s, 5 s and free, eight seeds) ended more than 1 % above the paper
/// settings' result, with it none (the largest gap 0.02 %); on 8 random tasks (a 4 s and a
/// free move time, 4 seeds each), 7 of 64 before and 1 after.
pub fn pair_grid(objective: &dyn Objective, x0: &[f64], v0: f64) -> (Vec<f64>, f64, u64) {
    let mut x = x0.to_vec();
    let mut best = v0;
    let dim = x.len();
    let side = PAIR_GRID + 1;
    let mut rows = vec![0.0; side * side * dim];
    let mut values = vec![0.0; side * side];
    let mut evals = 0;
    for i in 0..dim {
        for j in i + 1..dim {
            for (g, row) in rows.chunks_exact_mut(dim).enumerate() {
                row.copy_from_slice(&x);
                row[i] = (g / side) as f64 / PAIR_GRID as f64;
                row[j] = (g % side) as f64 / PAIR_GRID as f64;
            }
            objective.values(&rows, &mut values);
            evals += values.len() as u64;
            if let Some((g, &v)) = values.iter().enumerate().min_by(|a, b| a.1.total_cmp(b.1))
                && v < best
            {
                best = v;
                x.copy_from_slice(&rows[g * dim..(g + 1) * dim]);
            }
        }
    }
    (x, best, evals)
}

/// Coordinate-wise refinement of the swarm's best point in the unit box, `sweeps` times over
/// all coordinates.
///
/// For each coordinate in turn: the best of a coarse grid over [0, 1] (both ends included, so
/// a limit-touching optimum is found exactly; with `grid` false only the current value), then
/// golden-section search in the bracket around it; a move is kept only if it lowers the value.
/// Deterministic, and it never makes the result worse. The energy of a quartic plan is close to separable across
/// joints (each joint's torque depends mostly on its own motion), which is why a few sweeps
/// recover what a small swarm leaves on the table.
pub fn polish(
    objective: &dyn Objective,
    x0: &[f64],
    v0: Option<f64>,
    sweeps: usize,
    grid: bool,
) -> (Vec<f64>, f64, u64) {
    let mut x = x0.to_vec();
    // `v0`: the value at `x0` when the caller has it (on this objective).
    let (mut best, mut evals) = match v0 {
        Some(v) => (v, 0u64),
        None => (objective.value(&x), 1),
    };
    let mut trial = x.clone();
    let dim = x.len();
    let mut grid_rows = vec![0.0; (POLISH_GRID + 1) * dim];
    let mut grid_values = vec![0.0; POLISH_GRID + 1];
    let eval = |trial: &[f64], evals: &mut u64| {
        *evals += 1;
        objective.value(trial)
    };
    let golden = 0.381_966_011_250_105_2;
    for _ in 0..sweeps {
        for i in 0..x.len() {
            trial.copy_from_slice(&x);
            let mut centre = x[i];
            let mut centre_value = best;
            // The grid in one batch (evaluated in parallel).
            if grid {
                for (g, row) in grid_rows.chunks_exact_mut(dim).enumerate() {
                    row.copy_from_slice(&x);
                    row[i] = g as f64 / POLISH_GRID as f64;
                }
                objective.values(&grid_rows, &mut grid_values);
                evals += grid_values.len() as u64;
                for (g, &v) in grid_values.iter().enumerate() {
                    if v < centre_value {
                        centre_value = v;
                        centre = g as f64 / POLISH_GRID as f64;
                    }
                }
            }
            let h = 1.0 / POLISH_GRID as f64;
            let (mut a, mut b) = ((centre - h).max(0.0), (centre + h).min(1.0));
            let mut c = a + golden * (b - a);
            let mut d = b - golden * (b - a);
            trial[i] = c;
            let mut fc = eval(&trial, &mut evals);
            trial[i] = d;
            let mut fd = eval(&trial, &mut evals);
            for _ in 0..POLISH_STEPS {
                if fc < fd {
                    b = d;
                    d = c;
                    fd = fc;
                    c = a + golden * (b - a);
                    trial[i] = c;
                    fc = eval(&trial, &mut evals);
                } else {
                    a = c;
                    c = d;
                    fc = fd;
                    d = b - golden * (b - a);
                    trial[i] = d;
                    fd = eval(&trial, &mut evals);
                }
            }
            let (u, v) = if fc < fd { (c, fc) } else { (d, fd) };
            let (u, v) = if v < centre_value {
                (u, v)
            } else {
                (centre, centre_value)
            };
            if v < best {
                best = v;
                x[i] = u;
            }
        }
    }
    (x, best, evals)
}

fn coefficients(t: &Trajectory) -> Vec<Vec<f64>> {
    t.joints.iter().map(|j| j.coefficients().to_vec()).collect()
}

/// Energy on the reporting rule ([`energy::reported`]), exact kinematic peaks, torque
/// peaks (at the rule's nodes, both end points, both sides of the motion's breaks and each
/// joint's peak between nodes) and limit margins of a trajectory.
pub fn assess(
    robot: &Robot,
    dynamics: &dyn InverseDynamics,
    power: &PowerModel,
    traj: &dyn Motion,
) -> Result<Assessment, PlanError> {
    let n = robot.dof();
    if traj.dof() != n {
        return Err(PlanError::invalid(
            FieldPath::key("polynomials"),
            format!("{} joints, the robot has {n}", traj.dof()),
        ));
    }
    let breaks = traj.breaks();
    let e = energy::reported_at(traj, dynamics, power, &breaks)?;
    let extrema = traj.extrema();
    // Torque peaks: the rule's nodes (no two more than Tf / 145 apart); both end points, where
    // a move often needs its largest torque, and just inside them, where friction has set in
    // (at rest it is zero); both sides of every break, where a torque may jump; and each
    // joint's peak between nodes, as a parabola through the largest node and its neighbours
    // places it.
    let mut peak_tau = e.peak_tau.clone();
    let tf = traj.duration();
    let side = 1e-9 * tf;
    let times: Vec<f64> = [0.0, side, tf - side, tf]
        .into_iter()
        .chain(breaks.iter().flat_map(|b| [b - side, b + side]))
        .chain(e.peak_between_s.iter().flatten().copied())
        .collect();
    let states = energy::States::along(traj, dynamics, &times);
    for (i, peak) in peak_tau.iter_mut().enumerate() {
        for tau in &states.tau[i * times.len()..(i + 1) * times.len()] {
            *peak = peak.max(tau.abs());
        }
    }
    let mut violations = Vec::new();
    let tol = LIMIT_TOL;
    let mut margins = Margins {
        position: Vec::new(),
        qd: Vec::new(),
        qdd: Vec::new(),
        tau: Vec::new(),
        jerk: Vec::new(),
    };
    for (i, (j, x)) in robot.joints().iter().zip(&extrema).enumerate() {
        let l = &j.limits;
        let pm = (x.position.min.value - l.q_min).min(l.q_max - x.position.max.value);
        margins.position.push(pm);
        if pm < -tol * (1.0 + l.q_max.abs().max(l.q_min.abs())) {
            violations.push(format!(
                "joint {} position [{:.6}, {:.6}] rad leaves [{}, {}]",
                j.name, x.position.min.value, x.position.max.value, l.q_min, l.q_max
            ));
        }
        let mut rate =
            |peak: f64, limit: Option<f64>, what: &str, unit: &str, out: &mut Vec<Option<f64>>| {
                let m = limit.map(|lim| lim - peak);
                if let (Some(lim), Some(m)) = (limit, m)
                    && m < -tol * lim
                {
                    violations.push(format!(
                        "joint {} peak {what} {peak:.6} {unit} exceeds {lim} {unit}",
                        j.name
                    ));
                }
                out.push(m);
            };
        rate(
            x.velocity.max_abs(),
            l.qd_max,
            "|qd|",
            "rad/s",
            &mut margins.qd,
        );
        rate(
            x.acceleration.max_abs(),
            l.qdd_max,
            "|qdd|",
            "rad/s^2",
            &mut margins.qdd,
        );
        rate(peak_tau[i], l.tau_max, "|tau|", "N*m", &mut margins.tau);
        rate(
            x.jerk.max_abs(),
            l.jerk_max,
            "|jerk|",
            "rad/s^3",
            &mut margins.jerk,
        );
    }
    Ok(Assessment {
        energy_j: e.total_j,
        energy_per_joint_j: e.per_joint_j,
        peaks: Peaks {
            qd: extrema.iter().map(|x| x.velocity.max_abs()).collect(),
            qdd: extrema.iter().map(|x| x.acceleration.max_abs()).collect(),
            tau: peak_tau,
            jerk: extrema.iter().map(|x| x.jerk.max_abs()).collect(),
        },
        within_limits: violations.is_empty(),
        margins,
        violations,
    })
}

/// The sample times `k * period` within `[0, duration]`, and the end point when the duration is
/// not a whole number of periods (a duration within 1e-9 relative of a tick ends on that tick,
/// sampled at exactly `duration`).
#[must_use]
pub fn sample_times(duration: f64, period: f64) -> Vec<f64> {
    let ticks = (duration / period * (1.0 + 1e-9)).floor() as usize;
    let mut times: Vec<f64> = (0..=ticks)
        .map(|k| (k as f64 * period).min(duration))
        .collect();
    match times.last_mut() {
        Some(last) if duration - *last <= 1e-9 * duration => *last = duration,
        _ => times.push(duration),
    }
    times
}

/// Samples `t, q, qd, qdd, tau, power` every `period` seconds, both end points included.
pub fn sample(
    traj: &Trajectory,
    dynamics: &dyn InverseDynamics,
    power: &PowerModel,
    period: f64,
) -> Vec<PlanSample> {
    sample_at(traj, dynamics, power, &sample_times(traj.duration, period))
}

/// Samples `t, q, qd, qdd, tau, power` at the given times (clamped to `[0, duration]`), the
/// torques in one batch.
pub fn sample_at(
    traj: &Trajectory,
    dynamics: &dyn InverseDynamics,
    power: &PowerModel,
    times: &[f64],
) -> Vec<PlanSample> {
    let n = traj.dof();
    let times: Vec<f64> = times.iter().map(|t| t.clamp(0.0, traj.duration)).collect();
    let len = times.len();
    let states = energy::States::along(traj, dynamics, &times);
    let column = |v: &[f64], s: usize| (0..n).map(|i| v[i * len + s]).collect::<Vec<f64>>();
    times
        .iter()
        .enumerate()
        .map(|(s, &t)| {
            let (q, qd, qdd, tau) = (
                column(&states.q, s),
                column(&states.qd, s),
                column(&states.qdd, s),
                column(&states.tau, s),
            );
            let p = (0..n).map(|i| power.power(i, tau[i], qd[i])).sum();
            PlanSample {
                t,
                q,
                qd,
                qdd,
                tau,
                power: p,
            }
        })
        .collect()
}

/// The plan request as a document: what the API and the CLI accept (SI units, rad, s).
///
/// Exactly one of `duration_s` and `duration_range_s` is given. Its schema is the one the
/// service's plan body declares (with the service's `dynamics` and `model_version`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct PlanSpec {
    /// Start: a configuration, rad, one entry per joint, within the position limits; or a tool
    /// pose `{"position_m": [x, y, z], "quaternion_wxyz": [w, x, y, z]}` (base frame), whose
    /// inverse-kinematics branches are all planned.
    pub start: Target,
    /// Goal: a configuration, rad, or a tool pose (every branch planned, the least-energy plan
    /// returned; `branches` in the plan lists them).
    pub goal: Target,
    /// Fixed move time, s. Give this or `duration_range_s`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub duration_s: Option<f64>,
    /// `[min, max]` move time, s, searched together with the trajectory (`min < max`).
    #[schema(min_items = 2, max_items = 2)]
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub duration_range_s: Option<[f64; 2]>,
    /// `paper` (default), `mechanical` or `electrical`.
    #[schema(value_type = energy::EnergyModelName, default = "paper", example = "paper")]
    #[serde(default = "default_energy_model")]
    pub energy_model: String,
    /// Regeneration efficiency of the electrical model, in [0, 1].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub regeneration: Option<f64>,
    #[serde(default)]
    pub optimizer: OptimizerSpec,
    /// Return samples of `t, q, qd, qdd, tau, power` every this many seconds.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sample_period_s: Option<f64>,
    /// Joules per second of move time added to the objective (free duration only), default 0.
    #[serde(default)]
    pub time_weight: f64,
    /// Degree of the trajectory family: 4 (default, the paper's quartic) to 12; a degree-N
    /// member has N - 3 free coefficients per joint (N - 5 with `rest_to_rest: acceleration`)
    /// and contains the quartic.
    #[schema(example = 8)]
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub polynomial_degree: Option<usize>,
    /// `velocity` (default): zero end velocities; `acceleration`: zero end velocities and
    /// accelerations (degree 6 to 12, default 6).
    #[schema(value_type = Option<RestToRest>, example = "velocity")]
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub rest_to_rest: Option<String>,
    /// The controller's tick, s, in [0.0001, 1] (e.g. 0.004): the duration is rounded up to a
    /// whole number of ticks and `samples` fall exactly on them, the last at the goal at rest.
    #[schema(example = 0.004)]
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub control_period_s: Option<f64>,
    /// For a model that carries its training data's coverage: `avoid` keeps the plan inside
    /// the data's per-joint ranges of q and qd (widened to take in the start and goal, with a
    /// ten-thousandth of the range beyond one outside the data) as hard limits when the move is
    /// feasible within them; `allow` plans within the robot's ratings only;
    /// `auto` (default) is `avoid` for a black-box model (`iwoa-rbf`, `woa-rbf`, `bp`) and
    /// `allow` for `grey-box` and `physical`, which are the physical model away from the data.
    /// `model_domain` in the plan says which was applied and where the plan went
    /// ([`DomainPolicy`]).
    #[schema(value_type = Option<DomainPolicy>, example = "auto")]
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub outside_model_domain: Option<String>,
}

fn default_energy_model() -> String {
    "paper".into()
}

/// The energy model a document names (`regeneration` for the electrical one only).
pub(crate) fn parse_energy_model(
    name: &str,
    regeneration: Option<f64>,
) -> Result<EnergyModel, PlanError> {
    match (EnergyModel::parse(name), regeneration) {
        (Some(EnergyModel::Electrical { .. }), Some(r)) => {
            Ok(EnergyModel::Electrical { regeneration: r })
        }
        (Some(_), Some(_)) => Err(PlanError::invalid(
            FieldPath::key("regeneration"),
            "applies to the electrical energy model only",
        )),
        (Some(m), None) => Ok(m),
        (None, _) => Err(PlanError::invalid(
            FieldPath::key("energy_model"),
            format!("unknown energy model {name:?}: expected paper, mechanical or electrical"),
        )),
    }
}

/// The rest condition a document names (`velocity` when absent).
pub(crate) fn parse_rest(name: Option<&str>) -> Result<RestToRest, PlanError> {
    match name {
        None => Ok(RestToRest::default()),
        Some(name) => RestToRest::parse(name).ok_or_else(|| {
            PlanError::invalid(
                FieldPath::key("rest_to_rest"),
                format!("unknown rest condition {name:?}: expected velocity or acceleration"),
            )
        }),
    }
}

impl PlanSpec {
    /// The request this document describes, when both ends are joint vectors (a pose needs the
    /// robot's inverse kinematics: see [`PlanSpec::to_task`] and [`plan_task`]).
    pub fn to_request(&self) -> Result<PlanRequest, PlanError> {
        let task = self.to_task()?;
        for (name, end) in [("start", &task.start), ("goal", &task.goal)] {
            if end.is_pose() {
                return Err(PlanError::invalid(
                    FieldPath::key(name),
                    "is a pose: plan it with planner::plan_task, which resolves its \
                     inverse-kinematics branches",
                ));
            }
        }
        Ok(task.request)
    }

    /// The task this document describes: its ends as given (joint vectors or poses) and the
    /// request (whose `start` and `goal` are empty for poses, see [`PlanTask`]).
    pub fn to_task(&self) -> Result<PlanTask, PlanError> {
        let duration = match (self.duration_s, self.duration_range_s) {
            (Some(t), None) => DurationSpec::Fixed(t),
            (None, Some([a, b])) => DurationSpec::Range(a, b),
            (Some(_), Some(_)) => {
                return Err(PlanError::invalid(
                    FieldPath::key("duration_range_s"),
                    "give either duration_s or duration_range_s, not both",
                ));
            }
            (None, None) => {
                return Err(PlanError::invalid(
                    FieldPath::key("duration_s"),
                    "is required (or duration_range_s)",
                ));
            }
        };
        let energy_model = parse_energy_model(&self.energy_model, self.regeneration)?;
        let rest = parse_rest(self.rest_to_rest.as_deref())?;
        let degree = self.polynomial_degree.unwrap_or(match rest {
            RestToRest::Velocity => 4,
            RestToRest::Acceleration => 6,
        });
        let family = PolyFamily::new(degree, rest)
            .map_err(|e| PlanError::invalid(FieldPath::key("polynomial_degree"), e.to_string()))?;
        let outside_model_domain = parse_domain_policy(self.outside_model_domain.as_deref())?;
        let longest = match duration {
            DurationSpec::Fixed(t) | DurationSpec::Range(_, t) => t,
        };
        check_sample_count(self.sample_period_s, self.control_period_s, longest)?;
        let joints = |t: &Target| t.joints().map(<[f64]>::to_vec).unwrap_or_default();
        let request = PlanRequest {
            start: joints(&self.start),
            goal: joints(&self.goal),
            duration,
            energy_model,
            optimizer: self.optimizer,
            sample_period_s: self.sample_period_s,
            time_weight: self.time_weight,
            family,
            control_period_s: self.control_period_s,
            outside_model_domain,
        };
        Ok(PlanTask {
            start: self.start.clone(),
            goal: self.goal.clone(),
            request,
        })
    }
}
