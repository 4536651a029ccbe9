//! The fly-by search of a cycle (see the [module docs](super), point 2): the layout of a
//! candidate's coordinates, the objective over every segment and the staged L-BFGS search
//! from the stop plan.

use std::sync::atomic::AtomicBool;

use rayon::prelude::*;

use super::super::objective::{
    Integrand, PhaseBounds, Smoothing, along_slopes, through_states, with_scratch,
};
use super::super::refine::{SMOOTHING, reversal_band};
use super::super::{Assessment, JointRatings, LIMIT_TOL, PlanError, assess};
use super::{CycleRequest, FlyByReport, Span, Stop, invalid};
use crate::dynamics::{InverseDynamics, ReversalRamp};
use crate::energy::{self, PowerModel, Quadrature};
use crate::field::FieldPath;
use crate::optim::Objective;
use crate::optim::lbfgs::{self, LbfgsSettings};
use crate::optim::whiten::Whitening;
use crate::robot::{MAX_JOINTS, Robot};
use crate::trajectory::{self, EndState, RestToRest, SegmentBasis, SegmentFamily, Trajectory};

/// Phases per segment at which the fly-by search's kinematic penalty looks at the limits.
const CHECK_PHASES: usize = 48;
/// Bisection steps of the pull-back towards the start.
const PULL_BACK_STEPS: usize = 16;
/// The fly-by search's penalties start this fraction inside every limit, so that its result
/// passes the exact check without a pull-back (the penalty looks at a finite set of phases).
const MARGIN: f64 = 1e-2;
/// Length of the fly-by search's first step, in its (whitened) coordinates. Measured on the
/// shipped pick-and-place cycle at 7 takts of 9.5 to 13 s from the shipped model, the total
/// energy was within 0.3 % for first steps of 0.001 to 0.01, and 0.5 to 0.6 % above 0.005's at
/// 0.02 and 0.1; on 6 other cycles 0.005 and 0.02 were within 0.02 % (README, "Work cycles").
const FIRST_STEP: f64 = 0.005;
/// Fractions of the spline velocity through the neighbouring waypoints tried as the fly-by
/// search's start.
const START_FRACTIONS: [f64; 3] = [0.0, 0.5, 1.0];
/// The fly-by search gets this many times `optimizer.refine_iterations` gradient iterations
/// (400 at the default): it moves more coordinates than a single move's refinement.
const FLY_BY_ITERATIONS_FACTOR: usize = 4;
/// The fly-by search's continuation, per stage: the weight of the squared relative limit
/// excess and of the squared acceleration jumps at the fly-by points (in units of the stop
/// plan's energy; `None`: the jumps are tied at zero, as every result must have them), and the
/// stage's share of the iteration budget.
const FLY_BY_STAGES: [(f64, Option<f64>, f64); 4] = [
    (1e2, Some(1e-2), 0.3),
    (1e4, Some(1.0), 0.3),
    (1e4, Some(1e2), 0.2),
    (1e6, None, 0.2),
];

/// Every segment's trajectory and assessment of a candidate that passed the exact check.
type Checked = (Vec<Trajectory>, Vec<Assessment>);

/// The result of the fly-by search: how it went, and the motion if it found one.
pub(super) struct FlyBy {
    /// `None` if no candidate passed the exact check (the report's `reason` says so).
    pub(super) motion: Option<FlyByMotion>,
    pub(super) report: FlyByReport,
}

/// A fly-by motion that passed the exact check.
pub(super) struct FlyByMotion {
    pub(super) trajectories: Vec<Trajectory>,
    pub(super) assessments: Vec<Assessment>,
    /// Per waypoint, per joint: position, velocity, acceleration.
    pub(super) ends: Vec<Vec<EndState>>,
}

/// Where each quantity lives in a fly-by candidate.
#[derive(Clone)]
pub(super) struct Layout {
    pub(super) n: usize,
    /// Per segment: its duration's coordinate, if searched.
    pub(super) dur_var: Vec<Option<usize>>,
    /// Per segment: its duration at coordinate 0.
    pub(super) d0: Vec<f64>,
    /// The segment whose duration is what the takt leaves (if there is a takt and a free
    /// segment), and the move time the free segments share.
    pub(super) eliminated: Option<(usize, f64)>,
    /// Per waypoint: the first of its `3 n` coordinates: velocities, mean accelerations and
    /// half jumps of the acceleration (arriving minus leaving, halved), joint after joint in
    /// each group.
    pub(super) fly_var: Vec<Option<usize>>,
    pub(super) vscale: Vec<f64>,
    pub(super) ascale: Vec<f64>,
    /// Per segment: the first of its shape coordinates.
    pub(super) shape_var: Vec<usize>,
    pub(super) families: Vec<SegmentFamily>,
    pub(super) q: Vec<Vec<f64>>,
    pub(super) dim: usize,
    /// Whether the acceleration jumps are held at zero (the motion is C2 at every fly-by
    /// point, what a result must be), or are coordinates of the continuation.
    pub(super) tied: bool,
}

/// The two ends of a segment at a waypoint: the segment arriving there or the one leaving.
#[derive(Clone, Copy)]
enum Side {
    Arrive,
    Leave,
}

impl Layout {
    fn durations(&self, x: &[f64], out: &mut [f64]) {
        for (k, o) in out.iter_mut().enumerate() {
            *o = match self.dur_var[k] {
                Some(v) => self.d0[k] * (1.0 + x[v]),
                None => self.d0[k],
            };
        }
        if let Some((k, left)) = self.eliminated {
            let others: f64 = out
                .iter()
                .enumerate()
                .filter(|(j, _)| *j != k && self.dur_var[*j].is_some())
                .map(|(_, d)| d)
                .sum();
            out[k] = left - others;
        }
    }

    fn end(&self, x: &[f64], w: usize, i: usize, side: Side) -> EndState {
        let q = self.q[w][i];
        match self.fly_var[w] {
            Some(v) => {
                let jump = if self.tied {
                    0.0
                } else {
                    x[v + 2 * self.n + i]
                };
                let a = match side {
                    Side::Arrive => x[v + self.n + i] + jump,
                    Side::Leave => x[v + self.n + i] - jump,
                };
                EndState {
                    q,
                    v: self.vscale[i] * x[v + i],
                    a: self.ascale[i] * a,
                }
            }
            None => EndState { q, v: 0.0, a: 0.0 },
        }
    }

    /// Joint `i`'s end data of segment `k`: where it leaves waypoint `k` and arrives at `k + 1`.
    fn ends(&self, x: &[f64], k: usize, i: usize) -> (EndState, EndState) {
        (
            self.end(x, k, i, Side::Leave),
            self.end(x, k + 1, i, Side::Arrive),
        )
    }

    /// The squared acceleration jumps (in units of the ratings) at the fly-by point segment `k`
    /// arrives at; zero when tied.
    fn jump_squared(&self, x: &[f64], k: usize) -> f64 {
        match self.fly_var[k + 1] {
            Some(v) if !self.tied => {
                let at = v + 2 * self.n;
                x[at..at + self.n].iter().map(|j| j * j).sum()
            }
            _ => 0.0,
        }
    }

    /// The coordinates segment `k`'s part of the objective depends on.
    fn coordinates_of(&self, k: usize) -> Vec<usize> {
        let mut out = Vec::new();
        match self.eliminated {
            Some((e, _)) if e == k => out.extend(self.dur_var.iter().flatten()),
            _ => out.extend(self.dur_var[k]),
        }
        let width = if self.tied { 2 * self.n } else { 3 * self.n };
        for w in [k, k + 1] {
            if let Some(v) = self.fly_var[w] {
                out.extend(v..v + width);
            }
        }
        let at = self.shape_var[k];
        out.extend(at..at + self.n * self.families[k].free());
        out
    }

    /// The derivative of segment `k`'s duration with respect to coordinate `j`: its own
    /// duration's scale, minus another searched segment's for the segment that takes what the
    /// takt leaves, else zero.
    fn duration_slope(&self, k: usize, j: usize) -> f64 {
        if self.dur_var[k] == Some(j) {
            return self.d0[k];
        }
        match self.eliminated {
            Some((e, _)) if e == k => self
                .dur_var
                .iter()
                .position(|v| *v == Some(j))
                .map_or(0.0, |other| -self.d0[other]),
            _ => 0.0,
        }
    }

    /// How coordinate `j` moves segment `k` at duration `tf`, if it is not a duration: the
    /// joint it moves, the derivative of that joint's end weights ([`trajectory::end_weights`])
    /// with respect to it, and the index of its shape coefficient if it is one. The segment's
    /// motion is linear in these coordinates at a fixed duration.
    fn direction(&self, k: usize, j: usize, tf: f64) -> Option<(usize, [f64; 5], Option<usize>)> {
        let n = self.n;
        let (at, m) = (self.shape_var[k], self.families[k].free());
        if (at..at + n * m).contains(&j) {
            return Some(((j - at) / m, [0.0; 5], Some((j - at) % m)));
        }
        let width = if self.tied { 2 * n } else { 3 * n };
        for (w, side) in [(k, Side::Leave), (k + 1, Side::Arrive)] {
            let Some(v) = self.fly_var[w].filter(|v| (*v..*v + width).contains(&j)) else {
                continue;
            };
            let (group, i) = ((j - v) / n, (j - v) % n);
            // End weights 1 and 3 are the start's velocity and acceleration, 2 and 4 the end's.
            let (vel, acc, jump) = match side {
                Side::Leave => (1, 3, -1.0),
                Side::Arrive => (2, 4, 1.0),
            };
            let mut de = [0.0; 5];
            match group {
                0 => de[vel] = tf * self.vscale[i],
                1 => de[acc] = tf * tf * self.ascale[i],
                _ => de[acc] = jump * tf * tf * self.ascale[i],
            }
            return Some((i, de, None));
        }
        None
    }

    fn shape<'x>(&self, x: &'x [f64], k: usize, i: usize) -> &'x [f64] {
        let m = self.families[k].free();
        let at = self.shape_var[k] + i * m;
        &x[at..at + m]
    }

    fn trajectories(&self, x: &[f64]) -> Option<Vec<Trajectory>> {
        let mut d = vec![0.0; self.families.len()];
        self.durations(x, &mut d);
        (0..self.families.len())
            .map(|k| {
                let joints = (0..self.n)
                    .map(|i| {
                        let (a, b) = self.ends(x, k, i);
                        self.families[k]
                            .member(a, b, d[k], self.shape(x, k, i))
                            .ok()
                    })
                    .collect::<Option<Vec<_>>>()?;
                Trajectory::new(d[k], joints).ok()
            })
            .collect()
    }
}

/// The inputs of one joint's kinematic excess on a segment: duration, start position, the
/// five end weights and the shape coefficients (zero-padded).
const EXCESS_KEY: usize = 7 + trajectory::MAX_FREE;
type ExcessKey = [f64; EXCESS_KEY];

/// The fly-by objective: the sum of every segment's smoothed energy and penalties.
pub(super) struct CycleObjective<'a> {
    pub(super) layout: &'a Layout,
    pub(super) integrands: Vec<Integrand<'a>>,
    /// Per segment the basis at the quadrature nodes and at the check phases.
    pub(super) nodes: Vec<Vec<SegmentBasis>>,
    pub(super) checks: Vec<Vec<SegmentBasis>>,
    pub(super) limits: &'a [trajectory::JointLimits1D],
    pub(super) spans: &'a [Span],
    pub(super) penalty: f64,
    /// Weight of the squared acceleration jumps at fly-by points (J), while they are not tied.
    pub(super) jump_penalty: f64,
}

impl CycleObjective<'_> {
    /// What joint `i`'s kinematic penalty compares it with: its limits, [`MARGIN`] inside.
    fn bounds(&self, i: usize) -> PhaseBounds {
        let lim = &self.limits[i];
        let span = (lim.q_max - lim.q_min).max(f64::MIN_POSITIVE);
        PhaseBounds::new(
            lim,
            lim.q_min + 0.1 * MARGIN * span,
            lim.q_max - 0.1 * MARGIN * span,
            1.0 - MARGIN,
        )
    }

    /// Joint `i`'s squared relative excesses over its limits on segment `k` at the check
    /// phases, summed, for the segment's start position `q0`, end weights `e` and shape `c`.
    fn joint_excess(&self, k: usize, i: usize, q0: f64, e: &[f64; 5], c: &[f64], tf: f64) -> f64 {
        let bounds = self.bounds(i);
        self.checks[k].iter().fold(0.0, |total, basis| {
            bounds.add_excess(total, q0, basis.eval_all(e, c), tf)
        })
    }

    /// Squared relative excess over the limits of segment `k` at the check phases: the sum
    /// of every joint's part over the phase count. A joint's part depends on its own ends,
    /// shape and the duration only, so `memo` keeps each joint's last inputs and part within
    /// one batch, and a forward-difference candidate that moves one joint's coordinates
    /// recomputes that joint only (inputs compared bit for bit).
    fn kinematic_excess(
        &self,
        x: &[f64],
        k: usize,
        tf: f64,
        memo: &mut [Option<(ExcessKey, f64)>],
    ) -> f64 {
        let l = self.layout;
        let mut total = 0.0;
        for (i, slot) in memo.iter_mut().enumerate().take(l.n) {
            let (a, b) = l.ends(x, k, i);
            let e = trajectory::end_weights(a, b, tf);
            let c = l.shape(x, k, i);
            if c.len() > trajectory::MAX_FREE {
                total += self.joint_excess(k, i, a.q, &e, c, tf);
                continue;
            }
            let mut key = [0.0; EXCESS_KEY];
            key[0] = tf;
            key[1] = a.q;
            key[2..7].copy_from_slice(&e);
            key[7..7 + c.len()].copy_from_slice(c);
            let same = |last: &ExcessKey| {
                last.iter()
                    .zip(&key)
                    .all(|(u, v)| u.to_bits() == v.to_bits())
            };
            total += match slot {
                Some((last, part)) if same(last) => *part,
                _ => {
                    let part = self.joint_excess(k, i, a.q, &e, c, tf);
                    *slot = Some((key, part));
                    part
                }
            };
        }
        total / self.checks[k].len() as f64
    }

    /// Segment `k`'s penalties at `x` with duration `tf`: its duration's bounds and its
    /// kinematic excess (weighted by `penalty`), and the jumps at the fly-by point it arrives
    /// at (by `jump_penalty`).
    fn segment_penalty(
        &self,
        x: &[f64],
        k: usize,
        tf: f64,
        memo: &mut [Option<(ExcessKey, f64)>],
    ) -> f64 {
        let s = &self.spans[k];
        let mut pen = 0.0;
        let lo = s.lo * (1.0 + MARGIN);
        for bound in [(lo - tf).max(0.0) / s.lo, (tf - s.hi).max(0.0) / s.lo] {
            pen += bound * bound;
        }
        pen += self.kinematic_excess(x, k, tf, memo);
        self.penalty * pen + self.jump_penalty * self.layout.jump_squared(x, k)
    }

    /// Segment `k`'s part of the objective (its smoothed energy and penalties) at every row of
    /// `xs`.
    fn evaluate_segment(&self, k: usize, xs: &[f64], out: &mut [f64]) {
        let l = self.layout;
        let integrand = &self.integrands[k];
        let mut d = vec![0.0; l.families.len()];
        with_scratch(|sc| {
            let len = integrand.prepare(sc, out.len());
            let nodes = self.nodes[k].len();
            let mut memo = [None; MAX_JOINTS];
            for (c, x) in xs.chunks_exact(l.dim).enumerate() {
                l.durations(x, &mut d);
                let tf = d[k];
                if !(tf.is_finite() && tf > 1e-6) || x.iter().any(|v| !v.is_finite()) {
                    integrand.reject(sc, c, len, &l.q[k]);
                    continue;
                }
                sc.tf.push(tf);
                sc.penalty.push(self.segment_penalty(x, k, tf, &mut memo));
                for i in 0..l.n {
                    let (a, b) = l.ends(x, k, i);
                    let e = trajectory::end_weights(a, b, tf);
                    let cs = l.shape(x, k, i);
                    for (j, basis) in self.nodes[k].iter().enumerate() {
                        let at = i * len + c * nodes + j;
                        let [dq, ds, dss, _] = basis.eval_all(&e, cs);
                        sc.q[at] = a.q + dq;
                        sc.qd[at] = ds / tf;
                        sc.qdd[at] = dss / (tf * tf);
                    }
                }
            }
            integrand.finish(sc, out);
        });
    }

    fn evaluate(&self, xs: &[f64], out: &mut [f64]) {
        out.iter_mut().for_each(|o| *o = 0.0);
        let mut part = vec![0.0; out.len()];
        for k in 0..self.integrands.len() {
            self.evaluate_segment(k, xs, &mut part);
            for (o, p) in out.iter_mut().zip(&part) {
                *o += p;
            }
        }
    }
}

impl Objective for CycleObjective<'_> {
    fn dim(&self) -> usize {
        self.layout.dim
    }
    fn value(&self, x: &[f64]) -> f64 {
        let mut out = [0.0];
        self.evaluate(x, &mut out);
        out[0]
    }
    /// Rows in parallel groups; fewer rows than threads (a line search's first step), the
    /// segments in parallel instead, summed in the same order as [`CycleObjective::evaluate`]
    /// (so the values are the same to the bit either way).
    fn values(&self, xs: &[f64], out: &mut [f64]) {
        if out.len() >= rayon::current_num_threads() {
            self.integrands[0].values(self.layout.dim, xs, out, &|x, o| self.evaluate(x, o));
            return;
        }
        let parts: Vec<Vec<f64>> = (0..self.integrands.len())
            .into_par_iter()
            .map(|k| {
                let mut part = vec![0.0; out.len()];
                self.evaluate_segment(k, xs, &mut part);
                part
            })
            .collect();
        out.iter_mut().for_each(|o| *o = 0.0);
        for part in parts {
            for (o, p) in out.iter_mut().zip(&part) {
                *o += p;
            }
        }
    }
    /// Each segment's part depends only on its own shape, its duration (every searched
    /// duration for the segment that takes what the takt leaves) and its ends' fly-by data, so
    /// each part is differentiated with respect to its own coordinates only, the segments in
    /// parallel (summed in order, so the result does not depend on the thread count); see
    /// [`CycleObjective::segment_gradient`] for one part.
    fn forward_gradient(&self, x: &[f64], _fx: f64, h: &[f64], g: &mut [f64]) -> u64 {
        let segments = self.integrands.len();
        let parts: Vec<(Vec<(usize, f64)>, usize)> = (0..segments)
            .into_par_iter()
            .map(|k| self.segment_gradient(k, x, h))
            .collect();
        g.iter_mut().for_each(|v| *v = 0.0);
        let mut rows_evaluated = 0usize;
        for (part, rows) in parts {
            for (j, v) in part {
                g[j] += v;
            }
            rows_evaluated += rows;
        }
        rows_evaluated.div_ceil(segments.max(1)) as u64
    }
}

impl CycleObjective<'_> {
    /// Segment `k`'s forward differences at `x` for the coordinates in `coordinates` (steps
    /// `h`), each a whole evaluation of the segment: `(coordinate, derivative)` pairs and the
    /// rows evaluated.
    fn segment_differences(
        &self,
        k: usize,
        x: &[f64],
        h: &[f64],
        coordinates: &[usize],
    ) -> (Vec<(usize, f64)>, usize) {
        let dim = self.layout.dim;
        let mut rows = Vec::with_capacity((coordinates.len() + 1) * dim);
        rows.extend_from_slice(x);
        for &j in coordinates {
            rows.extend_from_slice(x);
            let at = rows.len() - dim + j;
            rows[at] += h[j];
        }
        let mut vals = vec![0.0; coordinates.len() + 1];
        self.integrands[k].values(dim, &rows, &mut vals, &|xs, o| {
            self.evaluate_segment(k, xs, o)
        });
        let part = coordinates
            .iter()
            .enumerate()
            .map(|(c, &j)| (j, (vals[c + 1] - vals[0]) / h[j]))
            .collect();
        (part, vals.len())
    }

    /// The gradient of segment `k`'s part at `x`: `(coordinate, derivative)` pairs and the
    /// segment evaluations it cost (in rows of the segment's quadrature nodes).
    ///
    /// The segment's value is a sum over its quadrature nodes of parts that depend on the
    /// states there (and on the duration through the nodes' time weights), plus penalties.
    /// The dynamics are differentiated in state space ([`Integrand::state_gradient`]: about `2
    /// n` rows for all coordinates together, instead of one row each) and everything else
    /// exactly:
    /// - a fly-by velocity or acceleration or a shape coefficient moves one joint's motion
    ///   linearly at the fixed duration: the basis of its direction
    ///   ([`SegmentBasis::eval_all`]), the kinematic penalty from the check phases where a
    ///   limit binds ([`PhaseBounds::excess_slopes`]), the jump penalty (quadratic);
    /// - a duration moves the segment's duration `tf` (its own, or every searched one for the
    ///   segment that takes what the takt leaves): the states at the fixed phases through the
    ///   end weights' and the time scalings' derivatives in `tf`, the nodes' time weights
    ///   (the integrated power, which `state_gradient` returns), and the penalties (no
    ///   dynamics) by a central difference in `tf`.
    ///
    /// A segment with fewer coordinates than those rows (between two stops), a candidate that
    /// decodes to no motion, or an unsmoothed integrand takes whole differences throughout.
    fn segment_gradient(&self, k: usize, x: &[f64], h: &[f64]) -> (Vec<(usize, f64)>, usize) {
        let l = self.layout;
        let coordinates = l.coordinates_of(k);
        let mut d = vec![0.0; l.families.len()];
        l.durations(x, &mut d);
        let tf = d[k];
        let integrand = &self.integrands[k];
        let cost = integrand.state_cost();
        if !(tf.is_finite() && tf > 1e-6)
            || x.iter().any(|v| !v.is_finite())
            || integrand.smooth.is_none()
            || coordinates.len() + 1 < cost
        {
            return self.segment_differences(k, x, h, &coordinates);
        }
        let n = l.n;
        let nodes = &self.nodes[k];
        // Per joint: its ends, end weights and shape.
        let joints: Vec<(EndState, EndState, [f64; 5], &[f64])> = (0..n)
            .map(|i| {
                let (a, b) = l.ends(x, k, i);
                (a, b, trajectory::end_weights(a, b, tf), l.shape(x, k, i))
            })
            .collect();
        let mut grad = vec![0.0; 3 * n * nodes.len()];
        let mut rate = None;
        with_scratch(|sc| {
            let len = integrand.prepare(sc, integrand.state_rows());
            for (i, &(a, _, e, cs)) in joints.iter().enumerate() {
                for (j, basis) in nodes.iter().enumerate() {
                    let at = i * len + j;
                    let [dq, ds, dss, _] = basis.eval_all(&e, cs);
                    sc.q[at] = a.q + dq;
                    sc.qd[at] = ds / tf;
                    sc.qdd[at] = dss / (tf * tf);
                }
            }
            rate = integrand.state_gradient(sc, tf, &mut grad);
        });
        let Some(rate) = rate else {
            return self.segment_differences(k, x, h, &coordinates);
        };
        let per = nodes.len();
        // The derivative in the duration: the states at the fixed phases, the time weights,
        // the penalties.
        let mut by_duration = rate + integrand.time_weight;
        let none = vec![0.0; l.families[k].free()];
        for (i, &(a, b, e, cs)) in joints.iter().enumerate() {
            // d/dtf of the end weights `[dq, tf va, tf vb, tf^2 aa, tf^2 ab]`.
            let de = [0.0, a.v, b.v, 2.0 * tf * a.a, 2.0 * tf * b.a];
            for (m, basis) in nodes.iter().enumerate() {
                let [_, ds, dss, _] = basis.eval_all(&e, cs);
                let [dq_t, ds_t, dss_t, _] = basis.eval_all(&de, &none);
                let qd_t = (ds_t - ds / tf) / tf;
                let qdd_t = (dss_t - 2.0 * dss / tf) / (tf * tf);
                by_duration += grad[i * per + m] * dq_t
                    + grad[(n + i) * per + m] * qd_t
                    + grad[(2 * n + i) * per + m] * qdd_t;
            }
        }
        // The penalties by a central difference (they cost no dynamics).
        let mut memo = [None; MAX_JOINTS];
        let step = 1e-6 * (1.0 + tf);
        let up = self.segment_penalty(x, k, tf + step, &mut memo);
        let down = self.segment_penalty(x, k, tf - step, &mut memo);
        by_duration += (up - down) / ((tf + step) - (tf - step));
        let mut part = Vec::with_capacity(coordinates.len());
        let mut moves = Vec::with_capacity(coordinates.len());
        for &j in &coordinates {
            match l.direction(k, j, tf) {
                Some(dir) => moves.push((j, dir)),
                None => part.push((j, by_duration * l.duration_slope(k, j))),
            }
        }
        // The kinematic penalty's gradient comes from the check phases where a limit binds
        // (per joint: the basis there and the slopes in the phase derivatives).
        let checks = &self.checks[k];
        let weight = self.penalty / checks.len() as f64;
        let binding: Vec<Vec<(&SegmentBasis, [f64; 4])>> = joints
            .iter()
            .enumerate()
            .map(|(i, &(a, _, e, cs))| {
                let bounds = self.bounds(i);
                checks
                    .iter()
                    .map(|basis| (basis, bounds.excess_slopes(a.q, basis.eval_all(&e, cs), tf)))
                    .filter(|(_, slopes)| slopes.iter().any(|v| *v != 0.0))
                    .collect()
            })
            .collect();
        // The jumps at the fly-by point the segment arrives at, while they are coordinates.
        let jumps = match l.fly_var[k + 1] {
            Some(v) if !l.tied => v + 2 * n..v + 3 * n,
            _ => 0..0,
        };
        let mut unit = vec![0.0; l.families[k].free()];
        for (j, (i, de, shape)) in moves {
            if let Some(s) = shape {
                unit[s] = 1.0;
            }
            let mut chain = 0.0;
            for (m, basis) in nodes.iter().enumerate() {
                let [dq, ds, dss, _] = basis.eval_all(&de, &unit);
                chain += through_states(&grad, (n, per), i, m, [dq, ds, dss], tf);
            }
            for (basis, slopes) in &binding[i] {
                chain += weight * along_slopes(slopes, basis.eval_all(&de, &unit));
            }
            if jumps.contains(&j) {
                chain += self.jump_penalty * 2.0 * x[j];
            }
            if let Some(s) = shape {
                unit[s] = 0.0;
            }
            part.push((j, chain));
        }
        (part, cost)
    }
}

/// What the fly-by search plans for: the cycle, its dynamics and power model, and the bounds
/// of its durations.
#[derive(Clone, Copy)]
pub(super) struct FlyByProblem<'a> {
    pub(super) robot: &'a Robot,
    /// Per segment: its dynamics (with the segment's payload).
    pub(super) models: &'a [Box<dyn InverseDynamics + 'a>],
    pub(super) power: &'a PowerModel,
    pub(super) req: &'a CycleRequest,
    pub(super) ratings: &'a JointRatings,
    /// Per segment: the bounds of its duration.
    pub(super) spans: &'a [Span],
    /// The takt less the dwells (the time the segments share), if there is a takt.
    pub(super) budget: Option<f64>,
}

/// The fly-by search of `problem` from its stop plan `stops` (one per segment).
pub(super) fn fly_by_search(
    problem: &FlyByProblem<'_>,
    stops: &[Stop],
    cancel: Option<&AtomicBool>,
) -> Result<FlyBy, PlanError> {
    let FlyByProblem {
        robot,
        models,
        power,
        req,
        ratings,
        spans,
        budget,
    } = *problem;
    let m = stops.len();
    let n = robot.dof();
    let acc_rest = req.family.rest() == RestToRest::Acceleration;
    let order3 = |w: usize| !req.waypoints[w].stop || acc_rest;
    // Every segment keeps the requested family's number of free shape coefficients: an end
    // that also fixes the acceleration raises the segment's degree by one.
    let families = (0..m)
        .map(|k| {
            let extra =
                usize::from(order3(k) && !acc_rest) + usize::from(order3(k + 1) && !acc_rest);
            SegmentFamily::new(req.family.degree() + extra, order3(k), order3(k + 1))
        })
        .collect::<Result<Vec<_>, _>>()
        .map_err(|e| invalid(FieldPath::key("polynomial_degree"), e.to_string()))?;
    // Coordinates: durations, fly-by velocities and accelerations, shapes.
    let mut dim = 0;
    let mut dur_var = vec![None; m];
    let searched: Vec<usize> = (0..m).filter(|&k| !spans[k].fixed).collect();
    let eliminated = match (budget, searched.last()) {
        (Some(b), Some(&last)) => {
            let fixed: f64 = spans.iter().filter(|s| s.fixed).map(|s| s.lo).sum();
            Some((last, b - fixed))
        }
        _ => None,
    };
    for &k in &searched {
        if eliminated.is_some_and(|(e, _)| e == k) {
            // Its duration is what the others leave; it still counts as searched.
            dur_var[k] = None;
            continue;
        }
        dur_var[k] = Some(dim);
        dim += 1;
    }
    let mut fly_var = vec![None; m + 1];
    for (w, wp) in req.waypoints.iter().enumerate() {
        if !wp.stop {
            fly_var[w] = Some(dim);
            dim += 3 * n;
        }
    }
    let mut shape_var = Vec::with_capacity(m);
    for f in &families {
        shape_var.push(dim);
        dim += n * f.free();
    }
    // Velocities and accelerations in units of each joint's rating (1 where it has none).
    let scale = |rating: Option<f64>| rating.filter(|r| r.is_finite() && *r > 0.0).unwrap_or(1.0);
    let vscale: Vec<f64> = ratings.limits.iter().map(|l| scale(l.qd_max)).collect();
    let ascale: Vec<f64> = ratings.limits.iter().map(|l| scale(l.qdd_max)).collect();
    let mut layout = Layout {
        n,
        dur_var,
        d0: stops.iter().map(|s| s.trajectory.duration).collect(),
        eliminated: None,
        fly_var,
        vscale,
        ascale,
        shape_var,
        families,
        q: req.waypoints.iter().map(|w| w.q.clone()).collect(),
        dim,
        tied: false,
    };
    layout.eliminated = eliminated;
    let tied = Layout {
        tied: true,
        ..layout.clone()
    };
    // Starts: every segment's shape fitted to its stop plan, with the fly-by velocities a
    // fraction `lambda` of the spline velocity through the neighbouring waypoints (capped at
    // 0.9 of the rating), and each side's acceleration that of its stop plan (the mean and the
    // half jump). With `lambda` = 0 the fit is exact (the stop plan is a member of the fly-by
    // family with its own end data), so the continuation starts at the stop plan itself.
    let start_for = |lambda: f64| -> Vec<f64> {
        let mut x0 = vec![0.0; dim];
        for w in 1..m {
            if let Some(v) = layout.fly_var[w] {
                let (before, after) = (&stops[w - 1].trajectory, &stops[w].trajectory);
                let span = before.duration + after.duration;
                for i in 0..n {
                    let spline = (req.waypoints[w + 1].q[i] - req.waypoints[w - 1].q[i]) / span;
                    let cap = 0.9 * layout.vscale[i];
                    x0[v + i] = (lambda * spline).clamp(-cap, cap) / layout.vscale[i];
                    let arrive = before.joints[i].acceleration(before.duration);
                    let leave = after.joints[i].acceleration(0.0);
                    x0[v + n + i] = 0.5 * (arrive + leave) / layout.ascale[i];
                    x0[v + 2 * n + i] = 0.5 * (arrive - leave) / layout.ascale[i];
                }
            }
        }
        for (k, stop) in stops.iter().enumerate() {
            let tf = stop.trajectory.duration;
            for i in 0..n {
                let (a, b) = layout.ends(&x0, k, i);
                let joint = stop.trajectory.joints[i];
                let c = layout.families[k].fit(a, b, tf, |s| joint.position(s * tf), 48);
                let at = layout.shape_var[k] + i * layout.families[k].free();
                x0[at..at + c.len()].copy_from_slice(&c);
            }
        }
        x0
    };
    // The exact check of a candidate: durations within bounds, kinematics by real-root
    // extrema, torques at the reporting nodes.
    let check_in = |layout: &Layout, x: &[f64]| -> Result<Option<Checked>, PlanError> {
        let Some(trajs) = layout.trajectories(x) else {
            return Ok(None);
        };
        for (k, t) in trajs.iter().enumerate() {
            let s = &spans[k];
            let tol = LIMIT_TOL * s.lo.max(1.0);
            if t.duration < s.lo - tol
                || t.duration > s.hi + tol
                || !ratings.kinematics_respected(t)
            {
                return Ok(None);
            }
        }
        let mut out = Vec::with_capacity(trajs.len());
        for (k, t) in trajs.iter().enumerate() {
            let a = assess(robot, models[k].as_ref(), power, t)?;
            if !a.within_limits {
                return Ok(None);
            }
            out.push(a);
        }
        Ok(Some((trajs, out)))
    };
    // A result: C2 at every fly-by point (its jumps tied at zero).
    let check = |x: &[f64]| check_in(&tied, x);
    // The feasible point nearest `to` on the segment from the feasible `from`, by bisection:
    // the scale kept, the point and its check.
    let pull_back =
        |from: &[f64], to: &[f64]| -> Result<Option<(f64, Vec<f64>, Checked)>, PlanError> {
            let blend = |lambda: f64| -> Vec<f64> {
                from.iter()
                    .zip(to)
                    .map(|(a, b)| a + lambda * (b - a))
                    .collect()
            };
            if let Some(r) = check(to)? {
                return Ok(Some((1.0, to.to_vec(), r)));
            }
            let (mut lo, mut hi) = (0.0, 1.0);
            let mut best = None;
            for _ in 0..PULL_BACK_STEPS {
                let mid = 0.5 * (lo + hi);
                let x = blend(mid);
                match check(&x)? {
                    Some(r) => {
                        lo = mid;
                        best = Some((mid, x, r));
                    }
                    None => hi = mid,
                }
            }
            match best {
                Some(b) => Ok(Some(b)),
                None => Ok(check(from)?.map(|r| (0.0, from.to_vec(), r))),
            }
        };
    // The search starts from the least-energy start within the limits (its jumps free); the
    // C2 point to fall back on is that start with its jumps tied if it is feasible, else the
    // feasible point nearest it from the plain Hermite motions (every shape coefficient zero:
    // each joint moving monotonically between waypoints).
    let mut x0 = start_for(0.0);
    let mut best_start: Option<f64> = None;
    for lambda in START_FRACTIONS {
        let x = start_for(lambda);
        if let Some((_, a)) = check_in(&layout, &x)? {
            let e: f64 = a.iter().map(|a| a.energy_j).sum();
            if best_start.is_none_or(|b| e < b) {
                best_start = Some(e);
                x0 = x;
            }
        }
    }
    let mut anchor = x0.clone();
    for (k, f) in layout.families.iter().enumerate() {
        let at = layout.shape_var[k];
        anchor[at..at + n * f.free()]
            .iter_mut()
            .for_each(|v| *v = 0.0);
    }
    let fallback = match check(&x0)? {
        Some(_) => Some(x0.clone()),
        None => match check(&anchor)? {
            Some(_) => pull_back(&anchor, &x0)?.map(|r| r.1),
            None => None,
        },
    };
    let rule = Quadrature::composite(6, 2);
    let tau_max: Vec<Option<f64>> = robot.joints().iter().map(|j| j.limits.tau_max).collect();
    let e0: f64 = stops
        .iter()
        .map(|s| s.assessment.energy_j)
        .sum::<f64>()
        .max(1e-9);
    let power_eps: Vec<Vec<f64>> = stops
        .iter()
        .map(|s| {
            let tf = s.trajectory.duration;
            let mean = (s.assessment.energy_j / tf).max(1e-9);
            s.assessment
                .energy_per_joint_j
                .iter()
                .map(|e| SMOOTHING * (e / tf).max(1e-3 * mean))
                .collect()
        })
        .collect();
    let nodes: Vec<Vec<SegmentBasis>> = layout
        .families
        .iter()
        .map(|f| rule.nodes.iter().map(|&s| f.basis_at(s)).collect())
        .collect();
    let checks: Vec<Vec<SegmentBasis>> = layout
        .families
        .iter()
        .map(|f| {
            (0..=CHECK_PHASES)
                .map(|j| f.basis_at(j as f64 / CHECK_PHASES as f64))
                .collect()
        })
        .collect();
    // Each segment's reversals ramped as in a single move's refinement.
    let ramps: Vec<ReversalRamp<'_>> = (0..m)
        .map(|k| {
            let (from, to) = (&req.waypoints[k].q, &req.waypoints[k + 1].q);
            let band = reversal_band(from, to, stops[k].trajectory.duration);
            ReversalRamp::new(models[k].as_ref(), band)
        })
        .collect();
    let budget_iterations = (req.optimizer.refine_iterations * FLY_BY_ITERATIONS_FACTOR).max(1);
    let mut best: Option<(Vec<f64>, Checked, f64)> = None;
    let stages = FLY_BY_STAGES.iter().map(|&(weight, jump, share)| {
        let penalty = weight * e0;
        let stage_layout = if jump.is_some() { &layout } else { &tied };
        let integrands = (0..m)
            .map(|k| Integrand {
                dynamics: &ramps[k],
                power,
                tau_max: &tau_max,
                time_weight: 0.0,
                quad: rule.clone(),
                smooth: Some(Smoothing {
                    power_eps: power_eps[k].clone(),
                    penalty,
                }),
            })
            .collect();
        let objective = CycleObjective {
            layout: stage_layout,
            integrands,
            nodes: nodes.clone(),
            checks: checks.clone(),
            limits: &ratings.limits,
            spans,
            penalty,
            jump_penalty: jump.unwrap_or(0.0) * e0,
        };
        (objective, share)
    });
    let settings = LbfgsSettings {
        first_step: FIRST_STEP,
        max_iterations: budget_iterations,
        ..LbfgsSettings::default()
    };
    // Every segment's shape coordinates whitened per joint as in a single move's refinement
    // (`refine`, "Coordinates"); durations and fly-by coordinates, already in units of the
    // ratings, as they are.
    let grams: Vec<Vec<f64>> = layout
        .families
        .iter()
        .map(SegmentFamily::velocity_gram)
        .collect();
    let whitening = Whitening::new(
        dim,
        layout.families.iter().enumerate().flat_map(|(k, f)| {
            let (at, gram, free) = (layout.shape_var[k], &grams[k], f.free());
            (0..n).map(move |i| (at + i * free, gram.as_slice(), free))
        }),
    )
    .unwrap_or_else(|| Whitening::identity(dim));
    let stages = stages.map(|(objective, share)| (whitening.wrap(objective), share));
    // The least-energy feasible point of any stage is the answer (a stiffer stage can only
    // trade energy for feasibility).
    let searched = lbfgs::continuation(
        stages,
        &whitening.to_whitened(&x0),
        &settings,
        cancel,
        |stage| {
            let x = whitening.from_whitened(&stage.x);
            if let Some(r) = check(&x)? {
                let e: f64 = r.1.iter().map(|a| a.energy_j).sum();
                if best.as_ref().is_none_or(|(_, _, be)| e < *be) {
                    best = Some((x, r, e));
                }
            }
            Ok::<_, PlanError>(())
        },
    )?;
    if searched.cancelled {
        return Err(PlanError::Cancelled);
    }
    let (iterations, evaluations) = (searched.iterations, searched.evaluations);
    let x = whitening.from_whitened(&searched.x);
    let found = match (best, fallback) {
        (Some((x, r, _)), _) => Some((1.0, x, r)),
        (None, Some(from)) => pull_back(&from, &x)?,
        (None, None) => None,
    };
    let start_energy_j = match layout.trajectories(&x0) {
        Some(trajs) => {
            let mut total = 0.0;
            for (k, t) in trajs.iter().enumerate() {
                total += energy::reported(t, models[k].as_ref(), power)?.total_j;
            }
            Some(total)
        }
        None => None,
    };
    let report = FlyByReport {
        accepted: false,
        reason: None,
        energy_j: None,
        iterations,
        evaluations,
        coordinates: dim,
        start_energy_j,
        kept_fraction: 0.0,
    };
    let Some((kept, xf, (trajectories, assessments))) = found else {
        return Ok(FlyBy {
            motion: None,
            report: FlyByReport {
                reason: Some(
                    "no fly-by motion through the waypoints within the ratings was found from \
                     the stop plan; try stop: true at the fly-by points or a longer takt"
                        .into(),
                ),
                ..report
            },
        });
    };
    let ends = (0..=m)
        .map(|w| (0..n).map(|i| tied.end(&xf, w, i, Side::Leave)).collect())
        .collect();
    Ok(FlyBy {
        motion: Some(FlyByMotion {
            trajectories,
            assessments,
            ends,
        }),
        report: FlyByReport {
            kept_fraction: kept,
            ..report
        },
    })
}
