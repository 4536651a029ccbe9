//! The planner's objectives: the energy of a candidate trajectory, in two coordinate systems
//! over one integrand.
//!
//! * [`PlanObjective`]: the paper's quartic family, a candidate `(s_1 .. s_n [, u])` in the unit
//!   box; `s_i` maps onto joint i's feasible interval of `k` at the candidate's duration, `u`
//!   onto the duration range. Every candidate is kinematically feasible by construction.
//! * [`ShapeObjective`]: a richer family ([`PolyFamily`]) at a fixed duration, a candidate being
//!   every joint's Bernstein shape coefficients; the kinematic limits are a smooth penalty on a
//!   dense set of phases (the planner checks the result exactly), the torque ratings too, and
//!   `|tau|` is smoothed, so that the objective suits a gradient search.
//!
//! Both fill the states at the quadrature nodes and hand them to one [`Integrand`]. The
//! evaluation is the hot loop of planning: candidates are evaluated in groups, every
//! candidate's quadrature nodes of a group going through the dynamics as one batch
//! ([`InverseDynamics::inverse_dynamics_batch`]: dense products for the RBF model), the groups
//! in parallel (rayon); per-thread buffers are reused, so nothing is allocated per evaluation.
//!
//! Gradients (the refinement's, and the work cycle's fly-by search's): a candidate's value is
//! a sum over its quadrature nodes of parts that depend only on the states there, and a shape
//! coefficient (or a fly-by velocity or acceleration) moves the states linearly at a fixed
//! duration. So the gradient is the chain rule through the states: the basis exactly, the
//! dynamics by forward differences in state space ([`Integrand::state_gradient`]: `2 n + 2`
//! evaluations of the nodes with a symmetric inertia, whatever the number of coefficients;
//! the whole differences took one per coefficient, 30 at degree 8), the kinematic penalty
//! exactly from the phases where a limit binds ([`PhaseBounds::excess_slopes`]).

use std::cell::RefCell;

use rayon::prelude::*;

use crate::dynamics::{InverseDynamics, StateBatch, VelocityRows};
use crate::energy::{PowerModel, Quadrature};
use crate::identify::rbf::BATCH_CHUNK;
use crate::optim::Objective;
use crate::optim::problem::forward_differences;
use crate::robot::MAX_JOINTS;
use crate::trajectory::{
    self, JointLimits1D, MAX_FREE, PolyFamily, QuarticBasis, ShapeBasis, Trajectory,
};

/// Added to the value of a candidate that breaks a torque rating, so that every such candidate
/// ranks below every feasible one (energies of real moves are far below this many joules),
/// while the excess still orders infeasible candidates among themselves.
const INFEASIBLE_OFFSET: f64 = 1e9;
/// Joules per (N*m * s) of torque-rating excess.
const EXCESS_WEIGHT: f64 = 1e3;
/// Forward-difference step of [`Integrand::state_gradient`], relative to `1 + |state|`.
/// Measured against central differences on the reference robot: the error is truncation
/// (proportional to the step: the smoothed `|tau|` curves sharply near zero torque) above
/// about `3e-8` and rounding below; at `1e-6` (the L-BFGS coordinate step) the gradient was
/// 40 times further off than here.
const STATE_STEP: f64 = 3e-8;

/// The energy of candidates whose states at the quadrature nodes are known: the dynamics, the
/// power model, the rule, the torque ratings. Shared by every coordinate system.
pub(super) struct Integrand<'a> {
    pub dynamics: &'a dyn InverseDynamics,
    pub power: &'a PowerModel,
    pub tau_max: &'a [Option<f64>],
    pub time_weight: f64,
    pub quad: Quadrature,
    /// `Some` for the gradient search: per joint the power (W) below which `|tau|` (or the
    /// positive part of the power) is rounded off, and the weight of the squared relative
    /// torque excess; `None`: exact power and a ranking offset for torque excess.
    pub smooth: Option<Smoothing>,
}

/// See [`Integrand::smooth`].
pub(super) struct Smoothing {
    pub power_eps: Vec<f64>,
    pub penalty: f64,
}

/// Per-thread working memory of the objectives: joint-major state blocks and the model's own
/// scratch. Grown on first use, then reused: an evaluation allocates nothing.
#[derive(Default)]
pub(super) struct Scratch {
    pub(super) q: Vec<f64>,
    pub(super) qd: Vec<f64>,
    pub(super) qdd: Vec<f64>,
    tau: Vec<f64>,
    model: Vec<f64>,
    /// Per candidate: its duration, or NaN when it decodes to no trajectory.
    pub(super) tf: Vec<f64>,
    /// Per candidate: a penalty added to its value (kinematic limits of the shape search).
    pub(super) penalty: Vec<f64>,
    /// Per joint shape coefficients of one candidate.
    shape: Vec<f64>,
    /// The steps of [`Integrand::state_gradient`]'s differences.
    steps: Vec<f64>,
    /// [`Integrand::state_gradient`]'s states along a direction and their torques.
    along: Vec<f64>,
}

thread_local! {
    static SCRATCH: RefCell<Scratch> = RefCell::new(Scratch::default());
}

pub(super) fn with_scratch(f: impl FnOnce(&mut Scratch)) {
    SCRATCH.with(|cell| match cell.try_borrow_mut() {
        Ok(mut scratch) => f(&mut scratch),
        // Only reachable if the dynamics re-entered the planner; stay correct regardless.
        Err(_) => f(&mut Scratch::default()),
    });
}

impl Integrand<'_> {
    fn n(&self) -> usize {
        self.tau_max.len()
    }

    /// Candidates per batch: enough to fill one block of the batched model evaluation.
    fn group(&self) -> usize {
        (BATCH_CHUNK / self.quad.nodes.len()).max(1)
    }

    /// Sizes the state blocks for `count` candidates and clears the per-candidate lists.
    pub(super) fn prepare(&self, sc: &mut Scratch, count: usize) -> usize {
        let len = count * self.quad.nodes.len();
        let n = self.n();
        for v in [&mut sc.q, &mut sc.qd, &mut sc.qdd, &mut sc.tau] {
            if v.len() < n * len {
                v.resize(n * len, 0.0);
            }
        }
        sc.tf.clear();
        sc.penalty.clear();
        len
    }

    /// Marks candidate `c` as decoding to nothing (its states: any finite ones).
    pub(super) fn reject(&self, sc: &mut Scratch, c: usize, len: usize, q0: &[f64]) {
        let nodes = self.quad.nodes.len();
        sc.tf.push(f64::NAN);
        sc.penalty.push(0.0);
        for (i, &q0) in q0.iter().enumerate() {
            for m in 0..nodes {
                let at = i * len + c * nodes + m;
                (sc.q[at], sc.qd[at], sc.qdd[at]) = (q0, 0.0, 0.0);
            }
        }
    }

    /// The torques of every filled state in one batch, then each candidate's value.
    pub(super) fn finish(&self, sc: &mut Scratch, out: &mut [f64]) {
        let n = self.n();
        let nodes = self.quad.nodes.len();
        let len = out.len() * nodes;
        let states = StateBatch::new(n, len, &sc.q, &sc.qd, &sc.qdd);
        self.dynamics
            .inverse_dynamics_batch(states, &mut sc.tau[..n * len], &mut sc.model);
        for (c, o) in out.iter_mut().enumerate() {
            let tf = sc.tf[c];
            if tf.is_nan() {
                *o = f64::INFINITY;
                continue;
            }
            // The power model is chosen once per candidate, outside the node loop.
            let (energy, excess) = match &self.smooth {
                None => self.integrate(sc, c, tf, len, |i, tau, qd, dt, _| {
                    let excess = self.tau_max[i].map_or(0.0, |l| dt * (tau.abs() - l).max(0.0));
                    (dt * self.power.power(i, tau, qd), excess)
                }),
                Some(sm) => self.integrate(sc, c, tf, len, |i, tau, qd, dt, w| {
                    let e = self.relative_excess(i, tau);
                    let excess = w * e * e;
                    let p = self.power.smooth_power(i, tau, qd, sm.power_eps[i]);
                    (dt * p, excess)
                }),
            };
            let value = energy + self.time_weight * tf + sc.penalty[c];
            *o = match &self.smooth {
                Some(sm) => value + sm.penalty * excess,
                None if excess > 0.0 => INFEASIBLE_OFFSET + EXCESS_WEIGHT * excess + value,
                None => value,
            };
        }
    }

    /// Joint `i`'s torque above its rating relative to the rating (0 within it or without one):
    /// the smoothed objective charges `w e^2` per node of weight `w`.
    #[inline]
    fn relative_excess(&self, i: usize, tau: f64) -> f64 {
        self.tau_max[i].map_or(0.0, |l| (tau.abs() - l).max(0.0) / l)
    }

    /// Evaluations of the nodes [`state_gradient`](Self::state_gradient) costs: its rows, and
    /// the one along the torque gradient with a symmetric inertia.
    pub(super) fn state_cost(&self) -> usize {
        self.state_rows() + usize::from(self.dynamics.symmetric_inertia())
    }

    /// Rows of [`state_gradient`](Self::state_gradient)'s batch: the candidate, one per
    /// joint's position and velocity, and one per joint's acceleration unless the model's
    /// inertia is symmetric ([`InverseDynamics::symmetric_inertia`]).
    pub(super) fn state_rows(&self) -> usize {
        let n = self.n();
        1 + 2 * n
            + if self.dynamics.symmetric_inertia() {
                0
            } else {
                n
            }
    }

    /// The derivatives of a smoothed candidate's value with respect to the states at its
    /// quadrature nodes, for the chain rule of a gradient search: call it after
    /// `prepare(sc, state_rows())` and candidate 0's states filled (duration `tf`). The value
    /// is a sum of one part per node (the node's weighted power and torque excess), so row
    /// `1 + o n + i` perturbs joint `i`'s state of order `o` (position, velocity,
    /// acceleration) at every node at once, and the change of each node's part is that node's
    /// forward difference (step `STATE_STEP * (1 + |state|)`). With a symmetric inertia the
    /// accelerations take one more evaluation of the nodes instead of `n` rows: a node's part
    /// depends on them through the torques only, so its gradient in them is `J^T u` for the
    /// part's gradient `u` in the torques (exact) and `J = d tau / d qdd`, and `J^T u = J u`
    /// is one difference along `u`. The velocity rows repeat the candidate's positions and
    /// accelerations, and the batch says so ([`VelocityRows`]): the RBF model evaluates its G
    /// and M networks, functions of `q` alone, once for them.
    ///
    /// Writes `grad[(o n + i) nodes + m]` (the derivative of node `m`'s part, J per unit of the
    /// state) and returns the candidate's smoothed power integrated over the phase, `sum_m w_m
    /// sum_i p_i` (W: the value's derivative in the duration at fixed states, less the time
    /// weight); returns `None` and writes nothing when the integrand is not smoothed. The
    /// candidate's own penalty (`sc.penalty`) is not a function of the states and is not
    /// included.
    pub(super) fn state_gradient(
        &self,
        sc: &mut Scratch,
        tf: f64,
        grad: &mut [f64],
    ) -> Option<f64> {
        let sm = self.smooth.as_ref()?;
        let n = self.n();
        let nodes = self.quad.nodes.len();
        let rows = self.state_rows();
        let orders = (rows - 1) / n;
        let len = rows * nodes;
        sc.steps.clear();
        for o in 0..orders {
            for i in 0..n {
                let r = 1 + o * n + i;
                for j in 0..n {
                    let (base, row) = (j * len, j * len + r * nodes);
                    sc.q.copy_within(base..base + nodes, row);
                    sc.qd.copy_within(base..base + nodes, row);
                    sc.qdd.copy_within(base..base + nodes, row);
                }
                let state = match o {
                    0 => &mut sc.q,
                    1 => &mut sc.qd,
                    _ => &mut sc.qdd,
                };
                let row = i * len + r * nodes;
                for v in &mut state[row..row + nodes] {
                    let h = STATE_STEP * (1.0 + v.abs());
                    // The step as represented, so that the quotient divides by what was added.
                    let moved = *v + h;
                    sc.steps.push(moved - *v);
                    *v = moved;
                }
            }
        }
        let states = StateBatch::new(n, len, &sc.q, &sc.qd, &sc.qdd);
        // The velocity rows repeat the candidate's positions and accelerations.
        let velocity = VelocityRows {
            group: nodes,
            start: 1 + n,
            end: 1 + 2 * n,
        };
        self.dynamics.inverse_dynamics_batch_velocity_rows(
            states,
            velocity,
            &mut sc.tau[..n * len],
            &mut sc.model,
        );
        let excess = |i: usize, tau: f64, w: f64| {
            let e = self.relative_excess(i, tau);
            w * e * e
        };
        let part = |tau: &[f64], qd: &[f64], stride: usize, s: usize, m: usize| -> f64 {
            let w = self.quad.weights[m];
            let dt = w * tf;
            let mut total = 0.0;
            for i in 0..n {
                let (tau, qd) = (tau[i * stride + s], qd[i * stride + s]);
                total += dt * self.power.smooth_power(i, tau, qd, sm.power_eps[i])
                    + sm.penalty * excess(i, tau, w);
            }
            total
        };
        let mut rate = 0.0;
        for m in 0..nodes {
            let w = self.quad.weights[m];
            for i in 0..n {
                let at = i * len + m;
                rate += w * self
                    .power
                    .smooth_power(i, sc.tau[at], sc.qd[at], sm.power_eps[i]);
            }
            let base = part(&sc.tau, &sc.qd, len, m, m);
            for d in 0..orders * n {
                let at = d * nodes + m;
                grad[at] =
                    (part(&sc.tau, &sc.qd, len, (1 + d) * nodes + m, m) - base) / sc.steps[at];
            }
        }
        if orders == 3 {
            return Some(rate);
        }
        // The accelerations: every node once more, along its part's gradient in the torques.
        let block = n * nodes;
        if sc.along.len() < 4 * block {
            sc.along.resize(4 * block, 0.0);
        }
        let (q, rest) = sc.along.split_at_mut(block);
        let (qd, rest) = rest.split_at_mut(block);
        let (qdd, rest) = rest.split_at_mut(block);
        let tau_along = &mut rest[..block];
        sc.steps.clear();
        for m in 0..nodes {
            let w = self.quad.weights[m];
            let dt = w * tf;
            let mut u = [0.0; MAX_JOINTS];
            let (mut u_max, mut a_max) = (0.0f64, 0.0f64);
            for (i, ui) in u.iter_mut().enumerate().take(n) {
                let (tau, v) = (sc.tau[i * len + m], sc.qd[i * len + m]);
                let slope = self.power.smooth_power_slope(i, tau, v, sm.power_eps[i]);
                let torque_excess = self.tau_max[i].map_or(0.0, |l| {
                    2.0 * w * self.relative_excess(i, tau) * tau.signum() / l
                });
                *ui = dt * slope + sm.penalty * torque_excess;
                u_max = u_max.max(ui.abs());
                a_max = a_max.max(sc.qdd[i * len + m].abs());
            }
            let step = if u_max > 0.0 {
                STATE_STEP * (1.0 + a_max) / u_max
            } else {
                0.0
            };
            sc.steps.push(step);
            for i in 0..n {
                let (at, from) = (i * nodes + m, i * len + m);
                q[at] = sc.q[from];
                qd[at] = sc.qd[from];
                qdd[at] = sc.qdd[from] + step * u[i];
            }
        }
        let states = StateBatch::new(n, nodes, q, qd, qdd);
        self.dynamics
            .inverse_dynamics_batch(states, tau_along, &mut sc.model);
        for m in 0..nodes {
            let step = sc.steps[m];
            for i in 0..n {
                grad[(2 * n + i) * nodes + m] = if step > 0.0 {
                    (tau_along[i * nodes + m] - sc.tau[i * len + m]) / step
                } else {
                    0.0
                };
            }
        }
        Some(rate)
    }

    /// Sums `term(joint, tau, qd, dt, weight)` (energy, torque excess) over candidate `c`'s
    /// nodes and joints.
    #[inline]
    fn integrate(
        &self,
        sc: &Scratch,
        c: usize,
        tf: f64,
        len: usize,
        term: impl Fn(usize, f64, f64, f64, f64) -> (f64, f64),
    ) -> (f64, f64) {
        let nodes = self.quad.nodes.len();
        let (mut energy, mut excess) = (0.0, 0.0);
        for (m, &w) in self.quad.weights.iter().enumerate() {
            let s = c * nodes + m;
            let dt = w * tf;
            for i in 0..self.n() {
                let (e, x) = term(i, sc.tau[i * len + s], sc.qd[i * len + s], dt, w);
                energy += e;
                excess += x;
            }
        }
        (energy, excess)
    }

    /// `evaluate` over a population in groups, the groups in parallel. A candidate's value
    /// does not depend on its group (each state's torque depends on that state alone), so the
    /// result is independent of thread count.
    pub(super) fn values(
        &self,
        dim: usize,
        xs: &[f64],
        out: &mut [f64],
        evaluate: &(dyn Fn(&[f64], &mut [f64]) + Sync),
    ) {
        // Small batches (the polish step's pairs) are split so that every thread gets work.
        let rows = out.len();
        let threads = rayon::current_num_threads().max(1);
        let group = self.group().min(rows.div_ceil(threads)).max(1);
        xs.par_chunks(dim * group)
            .zip(out.par_chunks_mut(group))
            .for_each(|(x, o)| evaluate(x, o));
    }
}

struct Fixed {
    tf: f64,
    intervals: Vec<(f64, f64)>,
    basis: Vec<QuarticBasis>,
}

/// The quartic family's coordinates (see the module docs).
pub(super) struct PlanObjective<'a> {
    integrand: Integrand<'a>,
    q0: Vec<f64>,
    q1: Vec<f64>,
    /// `q1 - q0`.
    delta: Vec<f64>,
    limits: &'a [JointLimits1D],
    range: (f64, f64),
    fixed: Option<Fixed>,
}

impl<'a> PlanObjective<'a> {
    pub fn new(
        integrand: Integrand<'a>,
        q0: &[f64],
        q1: &[f64],
        limits: &'a [JointLimits1D],
        range: (f64, f64),
    ) -> Self {
        let fixed = (range.0 == range.1).then(|| {
            let tf = range.0;
            Fixed {
                tf,
                intervals: intervals(q0, q1, tf, limits).unwrap_or_default(),
                basis: integrand
                    .quad
                    .nodes
                    .iter()
                    .map(|x| QuarticBasis::at(x * tf, tf))
                    .collect(),
            }
        });
        Self {
            integrand,
            q0: q0.to_vec(),
            q1: q1.to_vec(),
            delta: q1.iter().zip(q0).map(|(b, a)| b - a).collect(),
            limits,
            range,
            fixed,
        }
    }

    fn n(&self) -> usize {
        self.q0.len()
    }

    fn duration(&self, x: &[f64]) -> f64 {
        match &self.fixed {
            Some(f) => f.tf,
            None => self.range.0 + x[self.n()].clamp(0.0, 1.0) * (self.range.1 - self.range.0),
        }
    }

    /// `k` for the candidate, written into `k`; `None` if a joint has no feasible `k`.
    fn decode(&self, x: &[f64], k: &mut [f64]) -> Option<f64> {
        let tf = self.duration(x);
        let n = self.n();
        match &self.fixed {
            Some(f) if f.intervals.len() == n => {
                for i in 0..n {
                    k[i] = trajectory::k_from_unit(x[i], f.intervals[i]);
                }
            }
            Some(_) => return None,
            None => {
                for i in 0..n {
                    let iv = trajectory::feasible_k(self.q0[i], self.q1[i], tf, &self.limits[i])?;
                    k[i] = trajectory::k_from_unit(x[i], iv);
                }
            }
        }
        Some(tf)
    }

    /// The duration and per-joint `k` a candidate stands for.
    pub fn decode_k(&self, x: &[f64]) -> Option<(f64, Vec<f64>)> {
        let mut k = [0.0; MAX_JOINTS];
        let tf = self.decode(x, &mut k)?;
        Some((tf, k[..self.n()].to_vec()))
    }

    /// The trajectory a candidate stands for.
    pub fn trajectory(&self, x: &[f64]) -> Option<Trajectory> {
        let (tf, k) = self.decode_k(x)?;
        Trajectory::quartic(&self.q0, &self.q1, &k, tf).ok()
    }

    /// Values of the candidates in `xs` (flat rows of `dim()`), all their quadrature nodes
    /// through the dynamics in one batch.
    fn evaluate(&self, xs: &[f64], out: &mut [f64]) {
        with_scratch(|sc| self.evaluate_with(xs, out, sc));
    }

    fn evaluate_with(&self, xs: &[f64], out: &mut [f64], sc: &mut Scratch) {
        let n = self.n();
        let dim = self.dim();
        let nodes = self.integrand.quad.nodes.len();
        let len = self.integrand.prepare(sc, out.len());
        let mut k = [0.0; MAX_JOINTS];
        for (c, x) in xs.chunks_exact(dim).enumerate() {
            let Some(tf) = self.decode(x, &mut k) else {
                self.integrand.reject(sc, c, len, &self.q0);
                continue;
            };
            sc.tf.push(tf);
            sc.penalty.push(0.0);
            for (m, node) in self.integrand.quad.nodes.iter().enumerate() {
                let b = match &self.fixed {
                    Some(f) => f.basis[m],
                    None => QuarticBasis::at(node * tf, tf),
                };
                let s = c * nodes + m;
                for i in 0..n {
                    let (delta, at) = (self.delta[i], i * len + s);
                    sc.q[at] = b.position(self.q0[i], delta, k[i]);
                    sc.qd[at] = b.velocity(delta, k[i]);
                    sc.qdd[at] = b.acceleration(delta, k[i]);
                }
            }
        }
        self.integrand.finish(sc, out);
    }
}

/// What a kinematic penalty compares one joint with at a check phase: position bounds, the
/// span the position excess is relative to, and the speed, acceleration and jerk ratings
/// ([`JointLimits1D::relative_ratings`]) scaled by `inside`.
pub(super) struct PhaseBounds {
    lo: f64,
    hi: f64,
    span: f64,
    inside: f64,
    ratings: [Option<f64>; 3],
}

impl PhaseBounds {
    pub(super) fn new(limits: &JointLimits1D, lo: f64, hi: f64, inside: f64) -> Self {
        Self {
            lo,
            hi,
            span: (limits.q_max - limits.q_min).max(f64::MIN_POSITIVE),
            inside,
            ratings: limits.relative_ratings(),
        }
    }

    /// `total` plus the squared relative excesses of the joint at `q0` plus the phase
    /// derivatives `d` (`[q - q0, dq/ds, d^2q/ds^2, d^3q/ds^3]`, `s = t / tf`), added one
    /// after another (a penalty folds its phases through this in order).
    #[inline]
    pub(super) fn add_excess(&self, mut total: f64, q0: f64, d: [f64; 4], tf: f64) -> f64 {
        let [dq, ds, dss, dsss] = d;
        let q = q0 + dq;
        let e = ((q - self.hi).max(self.lo - q)).max(0.0) / self.span;
        total += e * e;
        let [qd_max, qdd_max, jerk_max] = self.ratings;
        let inside = self.inside;
        if let Some(v) = qd_max {
            let e = (ds.abs() / tf - inside * v).max(0.0) / v;
            total += e * e;
        }
        if let Some(a) = qdd_max {
            let e = (dss.abs() / (tf * tf) - inside * a).max(0.0) / a;
            total += e * e;
        }
        if let Some(j) = jerk_max {
            let e = (dsss.abs() / (tf * tf * tf) - inside * j).max(0.0) / j;
            total += e * e;
        }
        total
    }

    /// The derivatives of [`add_excess`](Self::add_excess)'s increment with respect to the
    /// four phase derivatives `d` at the duration `tf`: zero inside every limit, so a gradient
    /// visits only the phases where one binds.
    #[inline]
    pub(super) fn excess_slopes(&self, q0: f64, d: [f64; 4], tf: f64) -> [f64; 4] {
        let [dq, ds, dss, dsss] = d;
        let q = q0 + dq;
        let mut out = [0.0; 4];
        let (above, below) = (q - self.hi, self.lo - q);
        let span2 = self.span * self.span;
        if above > 0.0 && above >= below {
            out[0] = 2.0 * above / span2;
        } else if below > 0.0 {
            out[0] = -2.0 * below / span2;
        }
        let inside = self.inside;
        let mut rate = |k: usize, x: f64, per: f64, rating: Option<f64>| {
            if let Some(r) = rating {
                let e = (x.abs() / per - inside * r).max(0.0) / r;
                if e > 0.0 {
                    out[k] = 2.0 * e * x.signum() / (per * r);
                }
            }
        };
        let [qd_max, qdd_max, jerk_max] = self.ratings;
        rate(1, ds, tf, qd_max);
        rate(2, dss, tf * tf, qdd_max);
        rate(3, dsss, tf * tf * tf, jerk_max);
        out
    }
}

/// Node `m`'s share of the chain rule along a direction that moves joint `i`'s phase
/// derivatives there by `d` (`[dq, dq/ds, d^2q/ds^2]`) at duration `tf`, from `grad` as
/// [`Integrand::state_gradient`] writes it (`nodes` per state).
#[inline]
pub(super) fn through_states(
    grad: &[f64],
    (n, nodes): (usize, usize),
    i: usize,
    m: usize,
    [dq, ds, dss]: [f64; 3],
    tf: f64,
) -> f64 {
    grad[i * nodes + m] * dq
        + grad[(n + i) * nodes + m] * ds / tf
        + grad[(2 * n + i) * nodes + m] * dss / (tf * tf)
}

/// A binding phase's share of the kinematic penalty's gradient: its slopes
/// ([`PhaseBounds::excess_slopes`]) along the direction's phase derivatives `d`.
#[inline]
pub(super) fn along_slopes(slopes: &[f64; 4], d: [f64; 4]) -> f64 {
    slopes.iter().zip(d).map(|(s, d)| s * d).sum::<f64>()
}

fn intervals(q0: &[f64], q1: &[f64], tf: f64, limits: &[JointLimits1D]) -> Option<Vec<(f64, f64)>> {
    q0.iter()
        .zip(q1)
        .zip(limits)
        .map(|((&a, &b), l)| trajectory::feasible_k(a, b, tf, l))
        .collect()
}

impl Objective for PlanObjective<'_> {
    fn dim(&self) -> usize {
        self.n() + usize::from(self.fixed.is_none())
    }

    fn value(&self, x: &[f64]) -> f64 {
        let mut out = [0.0];
        self.evaluate(x, &mut out);
        out[0]
    }

    fn values(&self, xs: &[f64], out: &mut [f64]) {
        self.integrand
            .values(self.dim(), xs, out, &|x, o| self.evaluate(x, o));
    }
}

/// One joint's shape coefficients (the first `free()` entries).
type ShapeCoeffs = [f64; MAX_FREE];

/// Phases at which the shape search's kinematic penalty looks at the limits.
const CHECK_PHASES: usize = 96;

/// A richer family's coordinates at a fixed duration (see the module docs). A candidate is
/// `n * family.free()` shape coefficients (rad, joint after joint).
pub(super) struct ShapeObjective<'a> {
    integrand: Integrand<'a>,
    family: PolyFamily,
    q0: Vec<f64>,
    delta: Vec<f64>,
    limits: &'a [JointLimits1D],
    tf: f64,
    /// Weight of the squared relative kinematic excess, J.
    penalty: f64,
    nodes: Vec<ShapeBasis>,
    checks: Vec<ShapeBasis>,
}

impl<'a> ShapeObjective<'a> {
    pub fn new(
        integrand: Integrand<'a>,
        family: PolyFamily,
        q0: &[f64],
        q1: &[f64],
        limits: &'a [JointLimits1D],
        tf: f64,
        penalty: f64,
    ) -> Self {
        let nodes = integrand
            .quad
            .nodes
            .iter()
            .map(|&s| family.basis_at(s))
            .collect();
        let checks = (0..=CHECK_PHASES)
            .map(|j| family.basis_at(j as f64 / CHECK_PHASES as f64))
            .collect();
        Self {
            integrand,
            family,
            q0: q0.to_vec(),
            delta: q1.iter().zip(q0).map(|(b, a)| b - a).collect(),
            limits,
            tf,
            penalty,
            nodes,
            checks,
        }
    }

    fn n(&self) -> usize {
        self.q0.len()
    }

    /// Joint `i`'s sum of squared relative excesses over its position limits and ratings at
    /// the check phases, for its shape coefficients `c`. The kinematic penalty is the sum over
    /// the joints divided by the phase count: separable, so a candidate that differs from the
    /// previous one in one joint's coefficients (a forward-difference batch) recomputes that
    /// joint only.
    fn joint_excess(&self, i: usize, c: &[f64]) -> f64 {
        let (l, delta) = (&self.limits[i], self.delta[i]);
        let bounds = PhaseBounds::new(l, l.q_min, l.q_max, 1.0);
        self.checks.iter().fold(0.0, |total, b| {
            bounds.add_excess(total, self.q0[i], b.eval_all(delta, c), self.tf)
        })
    }

    /// The kinematic excess of `shape` (every joint's coefficients): the mean over the check
    /// phases of the squared relative excesses. `memo` holds each joint's last coefficients
    /// and excess within one batch; a joint whose coefficients are bit for bit the memo's is
    /// not recomputed.
    fn kinematic_excess(&self, shape: &[f64], memo: &mut [Option<(ShapeCoeffs, f64)>]) -> f64 {
        let m = self.family.free();
        let mut total = 0.0;
        for (i, slot) in memo.iter_mut().enumerate().take(self.n()) {
            let c = &shape[i * m..(i + 1) * m];
            let excess = match slot {
                Some((last, e))
                    if last[..m]
                        .iter()
                        .zip(c)
                        .all(|(a, b)| a.to_bits() == b.to_bits()) =>
                {
                    *e
                }
                _ => {
                    let e = self.joint_excess(i, c);
                    let mut last = [0.0; MAX_FREE];
                    last[..m].copy_from_slice(c);
                    *slot = Some((last, e));
                    e
                }
            };
            total += excess;
        }
        total / self.checks.len() as f64
    }

    fn evaluate(&self, xs: &[f64], out: &mut [f64]) {
        with_scratch(|sc| self.evaluate_with(xs, out, sc));
    }

    fn evaluate_with(&self, xs: &[f64], out: &mut [f64], sc: &mut Scratch) {
        let n = self.n();
        let m = self.family.free();
        let dim = self.dim();
        let nodes = self.nodes.len();
        let len = self.integrand.prepare(sc, out.len());
        let tf = self.tf;
        let mut shape = std::mem::take(&mut sc.shape);
        let mut memo = [None; MAX_JOINTS];
        for (c, x) in xs.chunks_exact(dim).enumerate() {
            shape.clear();
            shape.extend_from_slice(x);
            if shape.iter().any(|v| !v.is_finite()) {
                self.integrand.reject(sc, c, len, &self.q0);
                continue;
            }
            sc.tf.push(tf);
            sc.penalty
                .push(self.penalty * self.kinematic_excess(&shape, &mut memo));
            for (j, b) in self.nodes.iter().enumerate() {
                let s = c * nodes + j;
                for i in 0..n {
                    let (cs, delta, at) = (&shape[i * m..(i + 1) * m], self.delta[i], i * len + s);
                    let [dq, ds, dss, _] = b.eval_all(delta, cs);
                    sc.q[at] = self.q0[i] + dq;
                    sc.qd[at] = ds / tf;
                    sc.qdd[at] = dss / (tf * tf);
                }
            }
        }
        sc.shape = shape;
        self.integrand.finish(sc, out);
    }
}

impl Objective for ShapeObjective<'_> {
    fn dim(&self) -> usize {
        self.n() * self.family.free()
    }

    fn value(&self, x: &[f64]) -> f64 {
        let mut out = [0.0];
        self.evaluate(x, &mut out);
        out[0]
    }

    fn values(&self, xs: &[f64], out: &mut [f64]) {
        self.integrand
            .values(self.dim(), xs, out, &|x, o| self.evaluate(x, o));
    }

    /// Every coordinate moves one joint's motion linearly at the fixed duration, so the
    /// gradient is the chain rule through the states at the quadrature nodes: the basis exact
    /// ([`ShapeBasis::eval_all`] of a unit coefficient), the dynamics by differences in state
    /// space ([`Integrand::state_gradient`]), plus the kinematic penalty's exact gradient (from
    /// the check phases where a limit binds, [`PhaseBounds::excess_slopes`]). That costs
    /// [`Integrand::state_cost`] evaluations of the nodes however many coordinates there are;
    /// with fewer coordinates than that (or a candidate that decodes to nothing), the whole
    /// differences.
    fn forward_gradient(&self, x: &[f64], fx: f64, h: &[f64], g: &mut [f64]) -> u64 {
        let integrand = &self.integrand;
        let rows = integrand.state_cost();
        if self.dim() < rows || integrand.smooth.is_none() || x.iter().any(|v| !v.is_finite()) {
            return forward_differences(self, x, fx, h, g);
        }
        let (n, m, tf) = (self.n(), self.family.free(), self.tf);
        let nodes = self.nodes.len();
        let mut grad = vec![0.0; 3 * n * nodes];
        let mut smoothed = false;
        with_scratch(|sc| {
            let len = integrand.prepare(sc, integrand.state_rows());
            for (j, b) in self.nodes.iter().enumerate() {
                for i in 0..n {
                    let at = i * len + j;
                    let [dq, ds, dss, _] = b.eval_all(self.delta[i], &x[i * m..(i + 1) * m]);
                    sc.q[at] = self.q0[i] + dq;
                    sc.qd[at] = ds / tf;
                    sc.qdd[at] = dss / (tf * tf);
                }
            }
            smoothed = integrand.state_gradient(sc, tf, &mut grad).is_some();
        });
        if !smoothed {
            return forward_differences(self, x, fx, h, g);
        }
        let weight = self.penalty / self.checks.len() as f64;
        let mut unit = [0.0; MAX_FREE];
        for i in 0..n {
            let c = &x[i * m..(i + 1) * m];
            let (l, delta) = (&self.limits[i], self.delta[i]);
            let bounds = PhaseBounds::new(l, l.q_min, l.q_max, 1.0);
            let binding: Vec<(&ShapeBasis, [f64; 4])> = self
                .checks
                .iter()
                .map(|b| {
                    (
                        b,
                        bounds.excess_slopes(self.q0[i], b.eval_all(delta, c), tf),
                    )
                })
                .filter(|(_, slopes)| slopes.iter().any(|v| *v != 0.0))
                .collect();
            for l in 0..m {
                unit[l] = 1.0;
                let mut chain = 0.0;
                for (k, b) in self.nodes.iter().enumerate() {
                    let [dq, ds, dss, _] = b.eval_all(0.0, &unit[..m]);
                    chain += through_states(&grad, (n, nodes), i, k, [dq, ds, dss], tf);
                }
                for (b, slopes) in &binding {
                    chain += weight * along_slopes(slopes, b.eval_all(0.0, &unit[..m]));
                }
                unit[l] = 0.0;
                g[i * m + l] = chain;
            }
        }
        rows as u64
    }
}
