//! The refinement in a richer family: from the quartic optimum (or the quintic, with
//! acceleration rest) to the best member of a degree-N family at the same duration.
//!
//! 1. Start: every joint's shape coefficients of the start trajectory (the quartic with
//!    parameter `k` is the member with all coefficients `k tf^2 - 3Δ`; the quintic is all zeros).
//! 2. Search: L-BFGS ([`crate::optim::lbfgs`]) over all `n x free` coefficients at once, in
//!    whitened coordinates (below), on
//!    [`ShapeObjective`] (its gradient the chain rule through the states at the quadrature
//!    nodes, the dynamics differenced in state space): `|tau|` smoothed below 1 % of each
//!    joint's mean power, Coulomb friction ramped across a band around zero velocity
//!    ([`ReversalRamp`], [`REVERSAL_BAND`]: the rule's fixed nodes would see a step wherever a
//!    reversal crosses one), kinematic limits and torque ratings as quadratic penalties, in three
//!    stages of rising stiffness (a soft penalty finds the basin in a well-conditioned
//!    problem, the stiff ones settle on the binding limits). Measured on the T1 move over 5 s
//!    with known dynamics, degree 8: one stiff stage gained 3 % over the quartic in 40
//!    iterations, the continuation 15 % (18 % when run to convergence).
//! 3. Exact check: the result's position, velocity, acceleration (and jerk) extrema come from
//!    real-root isolation; if any limit is broken (the penalty lets the search lean a little
//!    past a binding limit, and the penalty looks at 97 phases only), the result is pulled back
//!    along the segment from each feasible anchor (the zero shape, the cubic or the quintic,
//!    which is feasible whenever the move is; the start; the earlier stages' results): every
//!    kinematic limit is convex in the coefficients at a fixed duration, so the feasible part
//!    of such a segment is an interval, and its end nearest the result is found by bisection.
//!    The caller scores the candidates exactly and keeps the best.
//!
//! **Coordinates.** Neighbouring Bernstein functions overlap (every one is non-negative and
//! spans the whole move), so in raw coefficients the objective has long narrow valleys along
//! their differences (the Gram matrix below has a condition number of 13, 144, 1,700 and
//! 21,000 at degrees 6, 8, 10 and 12 with velocity rest, 28 at degree 8 with acceleration
//! rest), and the shape functions are small (with acceleration rest `w = s^3 r^3` peaks at
//! 1/64), so a coefficient's unit moves the motion little. The search, which starts from a
//! multiple of the identity as its curvature, spent its budget learning both. It searches
//! instead in `z = L^T c` per joint,
//! with `L L^T` the Gram matrix of the shape functions' phase velocities
//! ([`PolyFamily::velocity_gram`], [`Whitening`]): a unit step in any direction changes the
//! joint's velocity profile by the same L2 norm. Measured on 120 random moves of the reference
//! robot (`bench-families --moves 10 --degrees 8`, seeds 1 to 12, the default 100 iterations;
//! README, "Richer trajectory families"), the known dynamics' degree-8 plans used 5.0 % less
//! true energy in total than in raw coefficients, and the shipped model's 4.7 % less (about
//! what 400 iterations in raw coefficients reached), at the same solve time; the Gram
//! matrices of the positions and of the accelerations, tried the same way, gained less or
//! lost (positions: 3 moves of seed 1, all higher; accelerations: 2.8 % less in total). With
//! acceleration rest the raw search had hardly left the quintic (T1 over 3 s, degree 8:
//! 1378.4 J, the quintic 1421.7 J); whitened it reaches 920.1 J.
//!
//! The caller compares the result with the start under the exact energy model and the reporting
//! rule and keeps the better one, so a plan in a richer family never uses more energy than the
//! quartic optimum it started from.

use std::sync::atomic::AtomicBool;

use super::objective::{Integrand, ShapeObjective, Smoothing};
use super::{JointRatings, PlanError};
use crate::dynamics::ReversalRamp;
use crate::energy::{self, Quadrature};
use crate::optim::lbfgs::{self, LbfgsSettings};
use crate::optim::whiten::Whitening;
use crate::trajectory::{Family, PolyFamily, RestToRest, Trajectory};

/// Panels and points of the rule the refinement integrates with: the swarm's 12 nodes. Measured
/// with the shipped RBF model on the T1 move over 5 s, degree 8: 24 nodes gave no better true
/// energy at the same iteration budget and cost twice as much.
const PANELS: usize = 6;
const POINTS: usize = 2;
/// Smoothing of `|tau|`: this fraction of each joint's mean power on the start trajectory.
pub(super) const SMOOTHING: f64 = 0.01;
/// Weights of the squared relative limit excess, in units of the start's energy, one per stage
/// of the penalty continuation, and the share of the iteration budget each stage gets.
pub(super) const STAGES: [(f64, f64); 3] = [(1e2, 0.5), (1e4, 0.25), (1e6, 0.25)];
/// Bisection steps of the pull-back towards the start.
const PULL_BACK_STEPS: usize = 16;
/// Length of the search's first step, in its whitened coordinates, per unit of
/// `1 + sum_j |q1_j - q0_j|`, by the family's end conditions. Measured with known dynamics
/// (README, "Richer trajectory families"):
/// - zero end velocities, 120 random moves of the reference robot (`bench-families --moves 10
///   --degrees 8`, seeds 1 to 12, 100 iterations): 0.02 (the step chosen for raw coefficients)
///   157,269.9 J in total, 0.05 +1.4 %, 0.01 -0.8 %, 0.005 -1.1 %, 0.002 -1.1 % at a longer
///   solve time; at 0.005 a grey-box model right along every plan came within 2 % of the
///   known-dynamics plan on all 120 moves, against 111 at 0.02 (the searches end in the same
///   optimum more often);
/// - zero end velocities and accelerations, 60 moves (`--rest-to-rest acceleration --degrees
///   6,8,10`, seeds 1 to 6): 0.005 was 1.1 %, 1.1 % and 3.0 % above 0.02 at degrees 6, 8 and
///   10, and 0.01, 0.05 and 0.1 within -0.2 % to +1.1 % of it, so it keeps 0.02.
fn first_step(rest: RestToRest) -> f64 {
    match rest {
        RestToRest::Velocity => 0.005,
        RestToRest::Acceleration => 0.02,
    }
}

/// Half-width of the band the searches ramp Coulomb friction across ([`ReversalRamp`]), as a
/// fraction of the move's largest mean joint speed `max_j |q1_j - q0_j| / tf`. Measured on 60
/// random moves of the reference robot (`bench-families --moves 10 --degrees 8`, seeds 1 to 6,
/// 100 iterations; README, "Richer trajectory families"), the shipped model's plans kept inside
/// its data against the known dynamics' plans inside the same fence: with no ramp 13 of them
/// more than 2 % above, with bands of 0.2, 0.5, 1 and 2 one, one, none and one; the total
/// true energy of the model's 60 plans fell by 2.2 %, 2.7 %, 2.9 % and 2.8 %. A wide band
/// smooths the whole landscape, not only the steps: friction is a slope instead of a step over
/// most of a slow joint's motion, and the search only ranks with it (each result is scored
/// exactly).
pub(super) const REVERSAL_BAND: f64 = 1.0;

/// The half-width of the band ([`REVERSAL_BAND`]) of a motion from `q0` to `q1` over `tf`
/// seconds, rad/s.
pub(super) fn reversal_band(q0: &[f64], q1: &[f64], tf: f64) -> f64 {
    let speed = q0
        .iter()
        .zip(q1)
        .map(|(a, b)| (b - a).abs())
        .fold(0.0, f64::max)
        / tf;
    REVERSAL_BAND * speed
}

/// The refinement's members within the kinematic limits and how the search went.
pub(super) struct Refined {
    /// The search's result alone if it is within the limits; otherwise its pull-back from
    /// each anchor, with the scale of the step from the anchor towards the result that the
    /// limits allowed (1: the result itself). The caller scores them exactly and keeps the
    /// best.
    pub candidates: Vec<(Trajectory, f64)>,
    pub iterations: usize,
    pub evaluations: u64,
}

/// The shape coefficients of `start` in `family` (joint after joint).
fn start_shape(family: &PolyFamily, start: &Trajectory) -> Option<Vec<f64>> {
    let m = family.free();
    let mut out = Vec::with_capacity(m * start.dof());
    for j in &start.joints {
        match (family.rest(), j.family()) {
            (RestToRest::Velocity, Family::Quartic { q0, q1, k, tf }) => {
                out.extend(family.quartic_shape(q0, q1, k, tf)?);
            }
            (RestToRest::Acceleration, Family::Quintic { .. }) => {
                out.extend(std::iter::repeat_n(0.0, m));
            }
            _ => return None,
        }
    }
    Some(out)
}

/// Refines `start` (a quartic, or a quintic for acceleration rest) in `family`.
pub(super) fn refine<'a>(
    integrand: impl Fn(Quadrature, Option<Smoothing>) -> Integrand<'a> + Copy,
    family: PolyFamily,
    start: &Trajectory,
    ratings: &JointRatings,
    budget: usize,
    cancel: Option<&AtomicBool>,
) -> Result<Option<Refined>, PlanError> {
    if budget == 0 {
        return Ok(None);
    }
    let Some(c0) = start_shape(&family, start) else {
        return Ok(None);
    };
    let tf = start.duration;
    let q0: Vec<f64> = start.joints.iter().map(|j| j.position(0.0)).collect();
    let q1: Vec<f64> = start.joints.iter().map(|j| j.position(tf)).collect();
    // Smoothing and penalty scales from the start trajectory's exact energy.
    let plain = integrand(Quadrature::composite(PANELS, POINTS), None);
    let e0 = energy::energy(start, plain.dynamics, plain.power, &plain.quad)?;
    let total_mean = (e0.total_j / tf).max(1e-9);
    let power_eps: Vec<f64> = e0
        .per_joint_j
        .iter()
        .map(|e| SMOOTHING * (e / tf).max(1e-3 * total_mean))
        .collect();
    // Penalty continuation: a soft penalty first (a well-conditioned problem that finds the
    // basin), then stiffer ones from the previous result, each with fresh curvature memory.
    let ramped = ReversalRamp::new(plain.dynamics, reversal_band(&q0, &q1, tf));
    let stages = STAGES.iter().map(|&(weight, share)| {
        let penalty = weight * e0.total_j.max(1e-9);
        let objective = ShapeObjective::new(
            Integrand {
                dynamics: &ramped,
                ..integrand(
                    Quadrature::composite(PANELS, POINTS),
                    Some(Smoothing {
                        power_eps: power_eps.clone(),
                        penalty,
                    }),
                )
            },
            family,
            &q0,
            &q1,
            &ratings.limits,
            tf,
            penalty,
        );
        (objective, share)
    });
    let settings = LbfgsSettings {
        first_step: first_step(family.rest())
            * (1.0 + q0.iter().zip(&q1).map(|(a, b)| (b - a).abs()).sum::<f64>()),
        max_iterations: budget,
        ..LbfgsSettings::default()
    };
    // Positive-definite in every family (`trajectory::shape`'s tests); raw otherwise.
    let whitening = Whitening::repeated(&family.velocity_gram(), family.free(), start.dof())
        .unwrap_or_else(|| Whitening::identity(c0.len()));
    let stages = stages.map(|(objective, share)| (whitening.wrap(objective), share));
    // Every stage's result, for the anchors of the pull-back below.
    let mut stage_results: Vec<Vec<f64>> = Vec::new();
    let searched = lbfgs::continuation(
        stages,
        &whitening.to_whitened(&c0),
        &settings,
        cancel,
        |stage| {
            stage_results.push(whitening.from_whitened(&stage.x));
            Ok::<_, PlanError>(())
        },
    )?;
    if searched.cancelled {
        return Err(PlanError::Cancelled);
    }
    let (iterations, evaluations) = (searched.iterations, searched.evaluations);
    let c1 = whitening.from_whitened(&searched.x);
    let member = |c: &[f64]| Trajectory::member(&family, &q0, &q1, c, tf).ok();
    let feasible = |c: &[f64]| member(c).filter(|t| ratings.kinematics_respected(t));
    if let Some(t) = feasible(&c1) {
        return Ok(Some(Refined {
            candidates: vec![(t, 1.0)],
            iterations,
            evaluations,
        }));
    }
    // The result breaks a limit (the penalty lets the search lean a little past a binding
    // one): pull it back along the segment from each feasible anchor, by bisection (every
    // kinematic limit is convex in the coefficients, so the feasible part of a segment from a
    // feasible point is an interval). The anchors: the zero shape (the cubic; the quintic with
    // acceleration rest), strictly inside the limits whenever the move is feasible at all; the
    // start, which often sits on a limit; and every earlier stage's result inside the limits.
    // The zero shape alone can keep little: where the cubic passes close to a limit (a move
    // ending at the edge of a model's data fence) the segment from it leaves the limits early,
    // and one such move of the shipped cycle kept 0.78 of its result and 0.1 % of its 15 %
    // gain.
    // The last stage's result is the search's result itself.
    stage_results.pop();
    let mut anchors = vec![vec![0.0; c1.len()], c0.clone()];
    anchors.extend(stage_results);
    let mut candidates = Vec::new();
    for (i, anchor) in anchors.iter().enumerate() {
        // With acceleration rest the start is the zero shape.
        if anchors[..i].contains(anchor) {
            continue;
        }
        let Some(at_anchor) = feasible(anchor) else {
            continue;
        };
        let blend = |lambda: f64| -> Vec<f64> {
            anchor
                .iter()
                .zip(&c1)
                .map(|(a, b)| a + lambda * (b - a))
                .collect()
        };
        let (mut lo, mut hi) = (0.0, 1.0);
        let mut kept = at_anchor;
        for _ in 0..PULL_BACK_STEPS {
            let mid = 0.5 * (lo + hi);
            match feasible(&blend(mid)) {
                Some(t) => {
                    lo = mid;
                    kept = t;
                }
                None => hi = mid,
            }
        }
        candidates.push((kept, lo));
    }
    if candidates.is_empty() {
        return Ok(None);
    }
    Ok(Some(Refined {
        candidates,
        iterations,
        evaluations,
    }))
}
