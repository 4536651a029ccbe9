//! The planner's objective: energy of a candidate `(s_1 .. s_n [, u])` in the unit box.
//!
//! `s_i` maps onto joint i's feasible interval of `k` at the candidate's duration, `u` onto the
//! duration range. The evaluation is the hot loop of planning: candidates are evaluated in
//! groups, every candidate's quadrature nodes of a group going through the dynamics as one
//! batch ([`InverseDynamics::inverse_dynamics_batch`]: dense products for the RBF model), the
//! groups in parallel (rayon); per-thread buffers are reused, so nothing is allocated per
//! evaluation.

use std::cell::RefCell;

use rayon::prelude::*;

use crate::dynamics::InverseDynamics;
use crate::energy::{PowerModel, Quadrature};
use crate::identify::rbf::BATCH_CHUNK;
use crate::optim::Objective;
use crate::robot::MAX_JOINTS;
use crate::trajectory::{self, JointLimits1D, QuarticBasis, Trajectory};

/// Added to the value of a candidate that breaks a torque rating, so that every such candidate
/// ranks below every feasible one (energies of real moves are far below this many joules),
/// while the excess still orders infeasible candidates among themselves.
const INFEASIBLE_OFFSET: f64 = 1e9;
/// Joules per (N*m * s) of torque-rating excess.
const EXCESS_WEIGHT: f64 = 1e3;

struct Fixed {
    tf: f64,
    intervals: Vec<(f64, f64)>,
    basis: Vec<QuarticBasis>,
}

pub(super) struct PlanObjective<'a> {
    dynamics: &'a dyn InverseDynamics,
    power: &'a PowerModel,
    q0: Vec<f64>,
    q1: Vec<f64>,
    /// `q1 - q0`.
    delta: Vec<f64>,
    limits: &'a [JointLimits1D],
    range: (f64, f64),
    fixed: Option<Fixed>,
    tau_max: &'a [Option<f64>],
    time_weight: f64,
    quad: Quadrature,
}

impl<'a> PlanObjective<'a> {
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        dynamics: &'a dyn InverseDynamics,
        power: &'a PowerModel,
        q0: &[f64],
        q1: &[f64],
        limits: &'a [JointLimits1D],
        range: (f64, f64),
        tau_max: &'a [Option<f64>],
        time_weight: f64,
        quad: Quadrature,
    ) -> Self {
        let fixed = (range.0 == range.1).then(|| {
            let tf = range.0;
            Fixed {
                tf,
                intervals: intervals(q0, q1, tf, limits).unwrap_or_default(),
                basis: quad
                    .nodes
                    .iter()
                    .map(|x| QuarticBasis::at(x * tf, tf))
                    .collect(),
            }
        });
        Self {
            dynamics,
            power,
            q0: q0.to_vec(),
            q1: q1.to_vec(),
            delta: q1.iter().zip(q0).map(|(b, a)| b - a).collect(),
            limits,
            range,
            fixed,
            tau_max,
            time_weight,
            quad,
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

    /// The trajectory a candidate stands for.
    pub fn trajectory(&self, x: &[f64]) -> Option<Trajectory> {
        let mut k = [0.0; MAX_JOINTS];
        let tf = self.decode(x, &mut k)?;
        Trajectory::quartic(&self.q0, &self.q1, &k[..self.n()], tf).ok()
    }
}

fn intervals(q0: &[f64], q1: &[f64], tf: f64, limits: &[JointLimits1D]) -> Option<Vec<(f64, f64)>> {
    q0.iter()
        .zip(q1)
        .zip(limits)
        .map(|((&a, &b), l)| trajectory::feasible_k(a, b, tf, l))
        .collect()
}

/// Per-thread working memory of [`PlanObjective::evaluate`]: joint-major state blocks and the
/// model's own scratch. Grown on first use, then reused: an evaluation allocates nothing.
#[derive(Default)]
struct Scratch {
    q: Vec<f64>,
    qd: Vec<f64>,
    qdd: Vec<f64>,
    tau: Vec<f64>,
    model: Vec<f64>,
    /// Per candidate: its duration, or NaN when it decodes to no trajectory.
    tf: Vec<f64>,
}

thread_local! {
    static SCRATCH: RefCell<Scratch> = RefCell::new(Scratch::default());
}

impl PlanObjective<'_> {
    /// Candidates per batch: enough to fill one block of the batched model evaluation.
    fn group(&self) -> usize {
        (BATCH_CHUNK / self.quad.nodes.len()).max(1)
    }

    /// Values of the candidates in `xs` (flat rows of `dim()`), all their quadrature nodes
    /// through the dynamics in one batch.
    fn evaluate(&self, xs: &[f64], out: &mut [f64]) {
        SCRATCH.with(|cell| match cell.try_borrow_mut() {
            Ok(mut scratch) => self.evaluate_with(xs, out, &mut scratch),
            // Only reachable if the dynamics re-entered the planner; stay correct regardless.
            Err(_) => self.evaluate_with(xs, out, &mut Scratch::default()),
        })
    }

    fn evaluate_with(&self, xs: &[f64], out: &mut [f64], sc: &mut Scratch) {
        let n = self.n();
        let dim = self.dim();
        let nodes = self.quad.nodes.len();
        let len = out.len() * nodes;
        for v in [&mut sc.q, &mut sc.qd, &mut sc.qdd, &mut sc.tau] {
            if v.len() < n * len {
                v.resize(n * len, 0.0);
            }
        }
        sc.tf.clear();
        let mut k = [0.0; MAX_JOINTS];
        for (c, x) in xs.chunks_exact(dim).enumerate() {
            let Some(tf) = self.decode(x, &mut k) else {
                sc.tf.push(f64::NAN);
                // Any finite state: its torques are ignored.
                for i in 0..n {
                    for m in 0..nodes {
                        let s = c * nodes + m;
                        (sc.q[i * len + s], sc.qd[i * len + s], sc.qdd[i * len + s]) =
                            (self.q0[i], 0.0, 0.0);
                    }
                }
                continue;
            };
            sc.tf.push(tf);
            for (m, node) in self.quad.nodes.iter().enumerate() {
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
        self.dynamics.inverse_dynamics_batch(
            len,
            &sc.q[..n * len],
            &sc.qd[..n * len],
            &sc.qdd[..n * len],
            &mut sc.tau[..n * len],
            &mut sc.model,
        );
        for (c, o) in out.iter_mut().enumerate() {
            let tf = sc.tf[c];
            if tf.is_nan() {
                *o = f64::INFINITY;
                continue;
            }
            let mut energy = 0.0;
            let mut excess = 0.0;
            for (m, w) in self.quad.weights.iter().enumerate() {
                let s = c * nodes + m;
                let dt = w * tf;
                for i in 0..n {
                    let (tau, qd) = (sc.tau[i * len + s], sc.qd[i * len + s]);
                    energy += dt * self.power.power(i, tau, qd);
                    if let Some(limit) = self.tau_max[i] {
                        excess += dt * (tau.abs() - limit).max(0.0);
                    }
                }
            }
            let value = energy + self.time_weight * tf;
            *o = if excess > 0.0 {
                INFEASIBLE_OFFSET + EXCESS_WEIGHT * excess + value
            } else {
                value
            };
        }
    }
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

    /// The population in groups of up to [`group`](Self::group) candidates, one batch per
    /// group, the groups in parallel. A candidate's value does not depend on its group (each state's
    /// torque depends on that state alone), so the result is independent of thread count.
    fn values(&self, xs: &[f64], out: &mut [f64]) {
        // Small batches (the polish step's pairs) are split so that every thread gets work.
        let rows = out.len();
        let threads = rayon::current_num_threads().max(1);
        let group = self.group().min(rows.div_ceil(threads)).max(1);
        let dim = self.dim();
        xs.par_chunks(dim * group)
            .zip(out.par_chunks_mut(group))
            .for_each(|(x, o)| self.evaluate(x, o));
    }
}
