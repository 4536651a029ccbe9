//! The planner's objective: energy of a candidate `(s_1 .. s_n [, u])` in the unit box.
//!
//! `s_i` maps onto joint i's feasible interval of `k` at the candidate's duration, `u` onto the
//! duration range. The evaluation is the hot loop of planning: it allocates nothing (stack
//! buffers of [`MAX_JOINTS`]) and the population is evaluated in parallel by the optimiser's
//! default `values` (rayon), one candidate per task.

use crate::dynamics::InverseDynamics;
use crate::energy::{PowerModel, Quadrature};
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

impl Objective for PlanObjective<'_> {
    fn dim(&self) -> usize {
        self.n() + usize::from(self.fixed.is_none())
    }

    fn value(&self, x: &[f64]) -> f64 {
        let n = self.n();
        let mut k = [0.0; MAX_JOINTS];
        let Some(tf) = self.decode(x, &mut k) else {
            return f64::INFINITY;
        };
        let (mut q, mut qd, mut qdd, mut tau) = (
            [0.0; MAX_JOINTS],
            [0.0; MAX_JOINTS],
            [0.0; MAX_JOINTS],
            [0.0; MAX_JOINTS],
        );
        let mut energy = 0.0;
        let mut excess = 0.0;
        for (m, (node, w)) in self.quad.nodes.iter().zip(&self.quad.weights).enumerate() {
            let b = match &self.fixed {
                Some(f) => f.basis[m],
                None => QuarticBasis::at(node * tf, tf),
            };
            for i in 0..n {
                let delta = self.q1[i] - self.q0[i];
                q[i] = b.position(self.q0[i], delta, k[i]);
                qd[i] = b.velocity(delta, k[i]);
                qdd[i] = b.acceleration(delta, k[i]);
            }
            self.dynamics
                .inverse_dynamics(&q[..n], &qd[..n], &qdd[..n], &mut tau[..n]);
            let dt = w * tf;
            for i in 0..n {
                energy += dt * self.power.power(i, tau[i], qd[i]);
                if let Some(limit) = self.tau_max[i] {
                    excess += dt * (tau[i].abs() - limit).max(0.0);
                }
            }
        }
        let value = energy + self.time_weight * tf;
        if excess > 0.0 {
            INFEASIBLE_OFFSET + EXCESS_WEIGHT * excess + value
        } else {
            value
        }
    }
}
