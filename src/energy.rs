//! Energy of a joint trajectory under a dynamics model: the paper's (2)-(3) and (26).
//!
//! Three power models, per joint i, with joint torque `tau_i` and velocity `qd_i`:
//!
//! * [`EnergyModel::Paper`] (default): `p_i = (U_i D_i / K_i) |tau_i|`, the paper's (2) with the
//!   absolute value (signed torque would let energy go negative, which no drive delivers; see
//!   the ambiguity notes of `PAPER.md`). `U D / K` is supply voltage times motor current per
//!   joint torque, so `p` is the electrical power drawn at full supply voltage.
//! * [`EnergyModel::Mechanical`]: positive mechanical power `max(tau_i qd_i, 0)`; braking is free
//!   and recovers nothing.
//! * [`EnergyModel::Electrical`]: mechanical power plus copper losses,
//!   `P_i = tau_i qd_i + R_i (D_i tau_i / K_i)^2`; when `P_i < 0` the drive regenerates and
//!   `eta P_i` counts (eta = regeneration efficiency, 0 = none, so negative power is then free).
//!   Needs each drive's winding resistance.
//!
//! The energy is `E = sum_i integral_0^Tf p_i dt`, integrated by composite Gauss-Legendre
//! quadrature ([`Quadrature`]): the integrand has kinks where a torque changes sign, so many
//! short panels of a few nodes each converge much faster than one high-order rule.

use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::dynamics::{InverseDynamics, StateBatch};
use crate::robot::Robot;
use crate::trajectory::Motion;

/// Errors of energy evaluation.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum EnergyError {
    #[error("the electrical energy model needs joints[{joint}].drive.resistance")]
    MissingResistance { joint: usize },
    #[error("regeneration efficiency must be within [0, 1], got {0}")]
    Regeneration(f64),
    #[error("the trajectory has {got} joints, the model {expected}")]
    JointCount { got: usize, expected: usize },
}

/// The names of the energy models, as documents spell them (`energy_model`); the schema of
/// that field.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum EnergyModelName {
    /// `(U D / K) |tau|`, the paper's (the default).
    Paper,
    /// Positive mechanical power.
    Mechanical,
    /// Mechanical power plus copper losses, with `regeneration`.
    Electrical,
}

impl EnergyModelName {
    /// Every name.
    pub const ALL: [Self; 3] = [Self::Paper, Self::Mechanical, Self::Electrical];
}

/// How joint torque and velocity become power.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default, utoipa::ToSchema)]
#[serde(rename_all = "snake_case", tag = "name")]
pub enum EnergyModel {
    /// `(U D / K) |tau|`.
    #[default]
    Paper,
    /// `max(tau qd, 0)`.
    Mechanical,
    /// `tau qd + R (D tau / K)^2`, negative power scaled by `regeneration`.
    Electrical {
        #[serde(default)]
        regeneration: f64,
    },
}

impl EnergyModel {
    /// The model's name as the API and CLI spell it.
    pub fn name(&self) -> &'static str {
        match self {
            EnergyModel::Paper => "paper",
            EnergyModel::Mechanical => "mechanical",
            EnergyModel::Electrical { .. } => "electrical",
        }
    }

    /// Parses `paper`, `mechanical` or `electrical` (no regeneration).
    pub fn parse(name: &str) -> Option<Self> {
        match name {
            "paper" => Some(EnergyModel::Paper),
            "mechanical" => Some(EnergyModel::Mechanical),
            "electrical" => Some(EnergyModel::Electrical { regeneration: 0.0 }),
            _ => None,
        }
    }
}

/// A power model bound to a robot's drives.
#[derive(Debug, Clone, PartialEq)]
pub struct PowerModel {
    model: EnergyModel,
    /// `U D / K` per joint.
    factor: Vec<f64>,
    /// `D / K` per joint (current per joint torque).
    current_per_torque: Vec<f64>,
    resistance: Vec<f64>,
}

impl PowerModel {
    pub fn new(robot: &Robot, model: EnergyModel) -> Result<Self, EnergyError> {
        let joints = robot.joints();
        let mut resistance = vec![0.0; joints.len()];
        if let EnergyModel::Electrical { regeneration } = model {
            if !(0.0..=1.0).contains(&regeneration) {
                return Err(EnergyError::Regeneration(regeneration));
            }
            for (i, j) in joints.iter().enumerate() {
                resistance[i] = j
                    .drive
                    .resistance
                    .ok_or(EnergyError::MissingResistance { joint: i })?;
            }
        }
        Ok(Self {
            model,
            factor: joints.iter().map(|j| j.drive.power_factor()).collect(),
            current_per_torque: joints
                .iter()
                .map(|j| j.drive.transmission / j.drive.torque_constant)
                .collect(),
            resistance,
        })
    }

    pub fn model(&self) -> EnergyModel {
        self.model
    }

    pub fn dof(&self) -> usize {
        self.factor.len()
    }

    /// Power of joint `i`, W.
    #[inline]
    pub fn power(&self, i: usize, tau: f64, qd: f64) -> f64 {
        match self.model {
            EnergyModel::Paper => self.factor[i] * tau.abs(),
            EnergyModel::Mechanical => (tau * qd).max(0.0),
            EnergyModel::Electrical { regeneration } => {
                let current = self.current_per_torque[i] * tau;
                let p = tau * qd + self.resistance[i] * current * current;
                if p >= 0.0 { p } else { regeneration * p }
            }
        }
    }
}

impl PowerModel {
    /// A function of the state whose sign changes where joint `i`'s [`power`](Self::power)
    /// has a kink: the torque (`|tau|`) or the power itself (its positive part, or the
    /// regeneration factor applied below zero).
    #[inline]
    pub fn kink(&self, i: usize, tau: f64, qd: f64) -> f64 {
        match self.model {
            EnergyModel::Paper => tau,
            EnergyModel::Mechanical => tau * qd,
            EnergyModel::Electrical { .. } => {
                let current = self.current_per_torque[i] * tau;
                tau * qd + self.resistance[i] * current * current
            }
        }
    }

    /// [`power`](Self::power) with its kinks rounded off below `eps` watts, for gradient
    /// searches: `|x|` becomes `sqrt(x^2 + e^2) - e` and `max(p, 0)` becomes
    /// `(p + sqrt(p^2 + eps^2) - eps) / 2`. Never above the exact power, and within `eps` of it.
    #[inline]
    pub fn smooth_power(&self, i: usize, tau: f64, qd: f64, eps: f64) -> f64 {
        let positive = |p: f64| 0.5 * (p + (p * p + eps * eps).sqrt() - eps);
        match self.model {
            EnergyModel::Paper => {
                let e = eps / self.factor[i];
                self.factor[i] * ((tau * tau + e * e).sqrt() - e)
            }
            EnergyModel::Mechanical => positive(tau * qd),
            EnergyModel::Electrical { regeneration } => {
                let current = self.current_per_torque[i] * tau;
                let p = tau * qd + self.resistance[i] * current * current;
                regeneration * p + (1.0 - regeneration) * positive(p)
            }
        }
    }

    /// The derivative of [`smooth_power`](Self::smooth_power) with respect to the torque, W
    /// per N*m (for a gradient search's chain rule through the dynamics).
    #[inline]
    pub fn smooth_power_slope(&self, i: usize, tau: f64, qd: f64, eps: f64) -> f64 {
        let positive_slope = |p: f64| {
            let r = (p * p + eps * eps).sqrt();
            if r > 0.0 { 0.5 * (1.0 + p / r) } else { 0.5 }
        };
        match self.model {
            EnergyModel::Paper => {
                let e = eps / self.factor[i];
                let r = (tau * tau + e * e).sqrt();
                if r > 0.0 {
                    self.factor[i] * tau / r
                } else {
                    0.0
                }
            }
            EnergyModel::Mechanical => positive_slope(tau * qd) * qd,
            EnergyModel::Electrical { regeneration } => {
                let k = self.current_per_torque[i];
                let current = k * tau;
                let p = tau * qd + self.resistance[i] * current * current;
                let dp = qd + 2.0 * self.resistance[i] * k * current;
                (regeneration + (1.0 - regeneration) * positive_slope(p)) * dp
            }
        }
    }
}

/// Composite Gauss-Legendre nodes and weights on `[0, 1]`.
#[derive(Debug, Clone, PartialEq)]
pub struct Quadrature {
    /// Nodes in (0, 1), increasing.
    pub nodes: Vec<f64>,
    /// Weights summing to 1.
    pub weights: Vec<f64>,
}

/// The `points`-point Gauss-Legendre rule on `[-1, 1]` (1 to 5 points; others are clamped):
/// nodes and weights.
fn gauss_legendre(points: usize) -> (&'static [f64], &'static [f64]) {
    match points.clamp(1, 5) {
        1 => (&[0.0], &[2.0]),
        2 => (
            &[-0.577_350_269_189_625_8, 0.577_350_269_189_625_8],
            &[1.0, 1.0],
        ),
        3 => (
            &[-0.774_596_669_241_483_4, 0.0, 0.774_596_669_241_483_4],
            &[
                0.555_555_555_555_556,
                0.888_888_888_888_889,
                0.555_555_555_555_556,
            ],
        ),
        4 => (
            &[
                -0.861_136_311_594_052_6,
                -0.339_981_043_584_856_3,
                0.339_981_043_584_856_3,
                0.861_136_311_594_052_6,
            ],
            &[
                0.347_854_845_137_453_9,
                0.652_145_154_862_546_1,
                0.652_145_154_862_546_1,
                0.347_854_845_137_453_9,
            ],
        ),
        _ => (
            &[
                -0.906_179_845_938_664,
                -0.538_469_310_105_683_1,
                0.0,
                0.538_469_310_105_683_1,
                0.906_179_845_938_664,
            ],
            &[
                0.236_926_885_056_189_1,
                0.478_628_670_499_366_5,
                0.568_888_888_888_888_9,
                0.478_628_670_499_366_5,
                0.236_926_885_056_189_1,
            ],
        ),
    }
}

/// Panels per motion duration of the reporting rule ([`Quadrature::reporting`]).
pub const REPORTING_PANELS: usize = 50;
/// Gauss-Legendre points per panel of the reporting rule.
const REPORTING_POINTS: usize = 4;

/// The panels of [`Quadrature::split`], `(left end, width)`, in order: `[0, 1]` cut at
/// `breaks` into pieces, each piece of length `l` in `ceil(l * panels)` equal panels.
fn panel_grid(breaks: &[f64], panels: usize) -> Vec<(f64, f64)> {
    let panels = panels.max(1) as f64;
    let mut ends: Vec<f64> = Vec::with_capacity(breaks.len() + 2);
    ends.push(0.0);
    for &b in breaks {
        if b > *ends.last().unwrap_or(&0.0) && b < 1.0 {
            ends.push(b);
        }
    }
    ends.push(1.0);
    let mut out = Vec::new();
    for piece in ends.windows(2) {
        let (a, b) = (piece[0], piece[1]);
        let count = ((b - a) * panels * (1.0 - 1e-12)).ceil().max(1.0) as usize;
        let h = (b - a) / count as f64;
        out.extend((0..count).map(|p| (a + p as f64 * h, h)));
    }
    out
}

impl Quadrature {
    /// `panels` equal panels of a `points`-point Gauss-Legendre rule (1 to 5 points).
    pub fn composite(panels: usize, points: usize) -> Self {
        Self::split(&[], panels, points)
    }

    /// `[0, 1]` cut at `breaks` (inside `(0, 1)`, increasing) into pieces, each piece of length
    /// `l` in `ceil(l * panels)` equal panels (at least one) of a `points`-point Gauss-Legendre
    /// rule. Exact for integrands that are a polynomial of degree below `2 points` on each
    /// panel, so for piecewise-smooth integrands the error does not depend on where the pieces
    /// meet. Breaks outside `(0, 1)` or out of order are skipped.
    pub fn split(breaks: &[f64], panels: usize, points: usize) -> Self {
        Self::on_panels(&panel_grid(breaks, panels), points)
    }

    /// A `points`-point Gauss-Legendre rule on each of `panels` (`(left end, width)`).
    fn on_panels(panels: &[(f64, f64)], points: usize) -> Self {
        let (x, w) = gauss_legendre(points);
        let mut nodes = Vec::with_capacity(panels.len() * x.len());
        let mut weights = Vec::with_capacity(panels.len() * x.len());
        for &(left, h) in panels {
            for (xi, wi) in x.iter().zip(w) {
                nodes.push(left + 0.5 * h * (xi + 1.0));
                weights.push(0.5 * h * wi);
            }
        }
        Self { nodes, weights }
    }

    /// The rule for `motion`'s reported energy: split at its [breaks](Motion::breaks) (where
    /// a torque may jump), each piece in panels of at most `1 / REPORTING_PANELS` of the
    /// duration, 4 points each (200 nodes for a motion without breaks, 4 more per break).
    /// Nodes are no more than `Tf / 145` apart. [`reported`] cuts its panels again where a
    /// power has a kink.
    pub fn reporting(motion: &dyn Motion) -> Self {
        let tf = motion.duration();
        let unit: Vec<f64> = motion.breaks().iter().map(|t| t / tf).collect();
        Self::split(&unit, REPORTING_PANELS, REPORTING_POINTS)
    }

    pub fn len(&self) -> usize {
        self.nodes.len()
    }

    pub fn is_empty(&self) -> bool {
        self.nodes.is_empty()
    }
}

/// Energy of one trajectory, J, in total and per joint, with peak torques.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EnergyReport {
    pub total_j: f64,
    pub per_joint_j: Vec<f64>,
    /// Largest |tau| per joint seen at the quadrature nodes, N*m.
    pub peak_tau: Vec<f64>,
    /// Per joint, where the largest |tau| is likely to lie between nodes, s: the top of the
    /// parabola through the largest node and its two neighbours (within them), if it bends
    /// down; a place to evaluate the torque once more for a sharper peak.
    pub peak_between_s: Vec<Option<f64>>,
}

/// The top of the parabola through `(t[k-1], y[k-1])`, `(t[k], y[k])` and `(t[k+1], y[k+1])`,
/// within `[t[k-1], t[k+1]]`, if it bends down.
fn parabola_top(t: [f64; 3], y: [f64; 3]) -> Option<f64> {
    let (u0, u2) = (t[0] - t[1], t[2] - t[1]);
    if !(u0 < 0.0 && u2 > 0.0) {
        return None;
    }
    let (s0, s2) = ((y[0] - y[1]) / u0, (y[2] - y[1]) / u2);
    let a = (s2 - s0) / (u2 - u0);
    let b = s0 - a * u0;
    (a < 0.0).then(|| t[1] + (-b / (2.0 * a)).clamp(u0, u2))
}

/// A trajectory's states and torques at given times, joint-major (entry `(joint i, time s)` at
/// `i * times.len() + s`), the torques from one batched call of the dynamics.
pub struct States {
    pub q: Vec<f64>,
    pub qd: Vec<f64>,
    pub qdd: Vec<f64>,
    pub tau: Vec<f64>,
    /// Whether the trajectory could be evaluated at that time (inside `[0, Tf]`); the other
    /// entries of an invalid time are zero.
    pub valid: Vec<bool>,
}

/// States per part below which [`States::along`] evaluates on one thread: a part of 100 costs
/// about 0.2 ms with the shipped RBF model, far above the cost of handing it to another thread.
const STATES_PER_PART: usize = 100;

impl States {
    /// Evaluates `trajectory` at `times` and the torques `dynamics` predicts there.
    ///
    /// Long runs of times (the reporting rule's 200 or so) are split into consecutive parts
    /// evaluated in parallel. Every state's torque depends on that state alone, so the result is
    /// the same to the bit as one batch.
    pub fn along(trajectory: &dyn Motion, dynamics: &dyn InverseDynamics, times: &[f64]) -> Self {
        use rayon::prelude::*;
        let len = times.len();
        let parts = (len / STATES_PER_PART).min(rayon::current_num_threads());
        if parts <= 1 {
            return Self::along_one_batch(trajectory, dynamics, times);
        }
        let pieces: Vec<States> = times
            .par_chunks(len.div_ceil(parts))
            .map(|t| Self::along_one_batch(trajectory, dynamics, t))
            .collect();
        let n = trajectory.dof();
        let mut st = Self {
            q: Vec::with_capacity(n * len),
            qd: Vec::with_capacity(n * len),
            qdd: Vec::with_capacity(n * len),
            tau: Vec::with_capacity(n * len),
            valid: pieces
                .iter()
                .flat_map(|p| p.valid.iter().copied())
                .collect(),
        };
        for i in 0..n {
            for p in &pieces {
                let m = p.valid.len();
                st.q.extend_from_slice(&p.q[i * m..(i + 1) * m]);
                st.qd.extend_from_slice(&p.qd[i * m..(i + 1) * m]);
                st.qdd.extend_from_slice(&p.qdd[i * m..(i + 1) * m]);
                st.tau.extend_from_slice(&p.tau[i * m..(i + 1) * m]);
            }
        }
        st
    }

    /// [`States::along`] in one batched call of the dynamics.
    fn along_one_batch(
        trajectory: &dyn Motion,
        dynamics: &dyn InverseDynamics,
        times: &[f64],
    ) -> Self {
        let n = trajectory.dof();
        let len = times.len();
        let mut st = Self::kinematics(trajectory, times);
        if dynamics.dof() == n {
            let states = StateBatch::new(n, len, &st.q, &st.qd, &st.qdd);
            dynamics.inverse_dynamics_batch(states, &mut st.tau, &mut Vec::new());
        }
        for (s, ok) in st.valid.iter().enumerate() {
            if !ok {
                for i in 0..n {
                    st.tau[i * len + s] = 0.0;
                }
            }
        }
        st
    }

    /// The states of `trajectory` at `times`, without torques (`tau` is zero).
    pub fn kinematics(trajectory: &dyn Motion, times: &[f64]) -> Self {
        let n = trajectory.dof();
        let len = times.len();
        let mut st = Self {
            q: vec![0.0; n * len],
            qd: vec![0.0; n * len],
            qdd: vec![0.0; n * len],
            tau: vec![0.0; n * len],
            valid: vec![false; len],
        };
        let (mut q, mut qd, mut qdd) = (vec![0.0; n], vec![0.0; n], vec![0.0; n]);
        for (s, &t) in times.iter().enumerate() {
            if trajectory.eval(t, &mut q, &mut qd, &mut qdd).is_ok() {
                st.valid[s] = true;
                for i in 0..n {
                    st.q[i * len + s] = q[i];
                    st.qd[i * len + s] = qd[i];
                    st.qdd[i * len + s] = qdd[i];
                }
            }
        }
        st
    }
}

/// Integrates the energy of `trajectory` under `dynamics` with the rule `quadrature`.
pub fn energy(
    trajectory: &dyn Motion,
    dynamics: &dyn InverseDynamics,
    power: &PowerModel,
    quadrature: &Quadrature,
) -> Result<EnergyReport, EnergyError> {
    check_joints(trajectory, dynamics, power)?;
    let tf = trajectory.duration();
    let times: Vec<f64> = quadrature.nodes.iter().map(|x| x * tf).collect();
    let states = States::along(trajectory, dynamics, &times);
    let mut tally = Tally::new(trajectory.dof());
    tally.add(power, &states, &quadrature.weights, tf, |_| true);
    Ok(tally.report(&states, &times))
}

/// The reported energy of `motion`: the reporting rule ([`Quadrature::reporting`], split at
/// the motion's [breaks](Motion::breaks)), with every panel inside which a joint's power has a
/// kink integrated again in pieces cut there.
///
/// A kink inside a panel (where a torque or a power changes sign, [`PowerModel::kink`]) holds
/// a Gauss rule to second order; cut there, each piece is smooth again. The kink is placed
/// where the straight line through the two nodes around the sign change crosses zero; the
/// energy's error from its misplacement goes with the square of that distance.
pub fn reported(
    motion: &dyn Motion,
    dynamics: &dyn InverseDynamics,
    power: &PowerModel,
) -> Result<EnergyReport, EnergyError> {
    reported_at(motion, dynamics, power, &motion.breaks())
}

/// [`reported`] with `motion`'s breaks (times in s) already found.
pub(crate) fn reported_at(
    motion: &dyn Motion,
    dynamics: &dyn InverseDynamics,
    power: &PowerModel,
    breaks: &[f64],
) -> Result<EnergyReport, EnergyError> {
    reported_with(motion, dynamics, power, breaks, REPORTING_PANELS)
}

/// [`reported_at`] with `panels` panels per duration.
fn reported_with(
    motion: &dyn Motion,
    dynamics: &dyn InverseDynamics,
    power: &PowerModel,
    breaks: &[f64],
    panels: usize,
) -> Result<EnergyReport, EnergyError> {
    check_joints(motion, dynamics, power)?;
    let (n, tf) = (motion.dof(), motion.duration());
    let unit: Vec<f64> = breaks.iter().map(|t| t / tf).collect();
    let panels = panel_grid(&unit, panels);
    let rule = Quadrature::on_panels(&panels, REPORTING_POINTS);
    let times: Vec<f64> = rule.nodes.iter().map(|x| x * tf).collect();
    let states = States::along(motion, dynamics, &times);
    let len = times.len();
    // Each sign change of a joint's kink function between two nodes, by panel.
    let mut cuts: Vec<Vec<f64>> = vec![Vec::new(); panels.len()];
    for i in 0..n {
        let g = |s: usize| power.kink(i, states.tau[i * len + s], states.qd[i * len + s]);
        for s in 0..len.saturating_sub(1) {
            if !(states.valid[s] && states.valid[s + 1]) {
                continue;
            }
            let (g0, g1) = (g(s), g(s + 1));
            if g0 * g1 < 0.0 {
                let (x0, x1) = (rule.nodes[s], rule.nodes[s + 1]);
                let root = x0 + (x1 - x0) * (g0 / (g0 - g1));
                let p = panels
                    .partition_point(|&(left, _)| left <= root)
                    .saturating_sub(1);
                cuts[p].push(root);
            }
        }
    }
    // The cut panels' pieces.
    let mut recut = vec![false; panels.len()];
    let mut pieces = Vec::new();
    for (p, c) in cuts.iter_mut().enumerate() {
        let (left, h) = panels[p];
        let right = left + h;
        c.sort_by(f64::total_cmp);
        let mut at = left;
        for &x in c.iter() {
            if x > at + 1e-9 * h && x < right - 1e-9 * h {
                pieces.push((at, x - at));
                at = x;
            }
        }
        if at > left {
            pieces.push((at, right - at));
            recut[p] = true;
        }
    }
    let mut tally = Tally::new(n);
    tally.add(power, &states, &rule.weights, tf, |s| {
        !recut[s / REPORTING_POINTS]
    });
    let mut report = tally.report(&states, &times);
    if !pieces.is_empty() {
        let extra = Quadrature::on_panels(&pieces, REPORTING_POINTS);
        let extra_times: Vec<f64> = extra.nodes.iter().map(|x| x * tf).collect();
        let extra_states = States::along(motion, dynamics, &extra_times);
        let mut more = Tally::new(n);
        more.add(power, &extra_states, &extra.weights, tf, |_| true);
        for i in 0..n {
            report.per_joint_j[i] += more.per_joint[i];
            report.peak_tau[i] = report.peak_tau[i].max(more.peak[i]);
        }
        report.total_j = report.per_joint_j.iter().sum();
    }
    Ok(report)
}

fn check_joints(
    motion: &dyn Motion,
    dynamics: &dyn InverseDynamics,
    power: &PowerModel,
) -> Result<(), EnergyError> {
    let n = motion.dof();
    if dynamics.dof() != n || power.dof() != n {
        return Err(EnergyError::JointCount {
            got: n,
            expected: dynamics.dof(),
        });
    }
    Ok(())
}

/// Energy per joint and peak torques over a rule's nodes.
struct Tally {
    per_joint: Vec<f64>,
    peak: Vec<f64>,
    /// The node of each joint's peak.
    peak_at: Vec<Option<usize>>,
}

impl Tally {
    fn new(n: usize) -> Self {
        Self {
            per_joint: vec![0.0; n],
            peak: vec![0.0; n],
            peak_at: vec![None; n],
        }
    }

    /// Adds the energy of the nodes `s` for which `counted(s)` holds (`weights` on the unit
    /// interval, scaled by `tf`), and every valid node to the peaks.
    fn add(
        &mut self,
        power: &PowerModel,
        states: &States,
        weights: &[f64],
        tf: f64,
        counted: impl Fn(usize) -> bool,
    ) {
        let len = weights.len();
        for (s, w) in weights.iter().enumerate() {
            // Nodes are inside (0, Tf), where evaluation cannot fail for a valid trajectory.
            if !states.valid[s] {
                continue;
            }
            let counted = counted(s);
            for i in 0..self.per_joint.len() {
                let (tau, qd) = (states.tau[i * len + s], states.qd[i * len + s]);
                if counted {
                    self.per_joint[i] += w * tf * power.power(i, tau, qd);
                }
                if tau.abs() > self.peak[i] {
                    self.peak[i] = tau.abs();
                    self.peak_at[i] = Some(s);
                }
            }
        }
    }

    /// The report, with each joint's likely peak between `times` (those of `states`).
    fn report(self, states: &States, times: &[f64]) -> EnergyReport {
        let len = times.len();
        let peak_between_s = self
            .peak_at
            .iter()
            .enumerate()
            .map(|(i, at)| {
                let s = (*at)?;
                if s == 0 || s + 1 >= len || !states.valid[s - 1] || !states.valid[s + 1] {
                    return None;
                }
                let y = |k: usize| states.tau[i * len + k].abs();
                parabola_top(
                    [times[s - 1], times[s], times[s + 1]],
                    [y(s - 1), y(s), y(s + 1)],
                )
            })
            .collect();
        EnergyReport {
            total_j: self.per_joint.iter().sum(),
            per_joint_j: self.per_joint,
            peak_tau: self.peak,
            peak_between_s,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_documented_energy_model_name_parses() {
        for name in EnergyModelName::ALL {
            let text = serde_json::to_value(name).unwrap();
            let text = text.as_str().unwrap();
            assert_eq!(EnergyModel::parse(text).map(|m| m.name()), Some(text));
        }
    }
    use crate::dynamics::RigidBodyModel;
    use crate::trajectory::Trajectory;
    use crate::trajectory::test_util::leaning_quartic;

    const FIXTURE: &str = include_str!("../fixtures/robots/food-robot-6dof.json");

    #[test]
    fn quadrature_integrates_polynomials_exactly() {
        let rule = Quadrature::composite(3, 4);
        assert!((rule.weights.iter().sum::<f64>() - 1.0).abs() < 1e-15);
        // A 4-point rule is exact for degree 7 on each panel.
        let integral: f64 = rule
            .nodes
            .iter()
            .zip(&rule.weights)
            .map(|(x, w)| w * x.powi(7))
            .sum();
        assert!((integral - 1.0 / 8.0).abs() < 1e-15);
    }

    /// Dense trapezoid integration with 10 000 points: the accuracy yardstick.
    fn dense(traj: &Trajectory, dynamics: &dyn InverseDynamics, power: &PowerModel) -> f64 {
        let n = traj.dof();
        let (mut q, mut qd, mut qdd, mut tau) =
            (vec![0.0; n], vec![0.0; n], vec![0.0; n], vec![0.0; n]);
        let m = 10_000;
        let h = traj.duration / (m - 1) as f64;
        let mut total = 0.0;
        for s in 0..m {
            let t = (s as f64 * h).min(traj.duration);
            traj.eval(t, &mut q, &mut qd, &mut qdd).unwrap();
            dynamics.inverse_dynamics(&q, &qd, &qdd, &mut tau);
            let p: f64 = (0..n).map(|i| power.power(i, tau[i], qd[i])).sum();
            total += if s == 0 || s == m - 1 {
                0.5 * p * h
            } else {
                p * h
            };
        }
        total
    }

    #[test]
    fn states_in_parallel_parts_are_the_one_batch_to_the_bit() {
        let robot = Robot::from_json(FIXTURE).unwrap();
        let rigid = RigidBodyModel::new(&robot).unwrap();
        let rbf = crate::identify::model::ModelDocument::from_json(include_str!(
            "../fixtures/models/food-robot-6dof.json"
        ))
        .unwrap();
        let traj = Trajectory::cubic(
            &[0.0, 0.2, -0.8, -0.5, 0.3, -1.0],
            &[1.2, 1.0, 0.0, 0.6, 1.2, 1.5],
            3.0,
        )
        .unwrap();
        // 800 nodes: four parts on a pool of four threads.
        let times: Vec<f64> = Quadrature::composite(200, 4)
            .nodes
            .iter()
            .map(|x| 3.0 * x)
            .collect();
        assert!(times.len() / STATES_PER_PART >= 4);
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(4)
            .build()
            .unwrap();
        for dynamics in [&rigid as &dyn InverseDynamics, rbf.model.as_dynamics()] {
            let parts = pool.install(|| States::along(&traj, dynamics, &times));
            let whole = States::along_one_batch(&traj, dynamics, &times);
            assert_eq!(parts.valid, whole.valid);
            for (a, b) in [
                (&parts.q, &whole.q),
                (&parts.qd, &whole.qd),
                (&parts.qdd, &whole.qdd),
                (&parts.tau, &whole.tau),
            ] {
                let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
                assert_eq!(bits(a), bits(b));
            }
        }
    }

    #[test]
    fn reported_energy_matches_dense_integration() {
        let robot = Robot::from_json(FIXTURE).unwrap();
        let model = RigidBodyModel::new(&robot).unwrap();
        let q0 = [0.0, 0.2, -0.3, -0.5, 0.3, -1.0];
        let q1 = [1.2, 1.0, 0.2, 0.8, 1.2, 2.0];
        let tf = 3.0;
        // A quartic that overshoots (velocity changes sign: friction steps mid-motion).
        let traj = leaning_quartic(&q0, &q1, tf, 5.0);
        for model_kind in [EnergyModel::Paper, EnergyModel::Mechanical] {
            let power = PowerModel::new(&robot, model_kind).unwrap();
            let e = energy(&traj, &model, &power, &Quadrature::reporting(&traj)).unwrap();
            let d = dense(&traj, &model, &power);
            assert!(
                ((e.total_j - d) / d).abs() < 1e-3,
                "{model_kind:?}: {} vs dense {d}",
                e.total_j
            );
        }
    }

    #[test]
    fn the_split_rule_is_exact_on_piecewise_polynomials_that_jump() {
        // Degree 7 and below on each piece, with jumps at 0.3 and 0.71.
        let f = |x: f64| {
            if x < 0.3 {
                x.powi(7)
            } else if x < 0.71 {
                2.0 - x.powi(5)
            } else {
                7.0 * x
            }
        };
        let exact = 0.3f64.powi(8) / 8.0
            + 2.0 * 0.41
            + (0.3f64.powi(6) - 0.71f64.powi(6)) / 6.0
            + 3.5 * (1.0 - 0.71 * 0.71);
        let integrate = |q: &Quadrature| -> f64 {
            q.nodes.iter().zip(&q.weights).map(|(x, w)| w * f(*x)).sum()
        };
        let split = Quadrature::split(&[0.3, 0.71], 4, 4);
        assert!((split.weights.iter().sum::<f64>() - 1.0).abs() < 1e-15);
        assert!(split.nodes.windows(2).all(|w| w[0] < w[1]));
        // Pieces of 0.3, 0.41 and 0.29: 2 + 2 + 2 panels of 4 points.
        assert_eq!(split.len(), 24);
        assert!((integrate(&split) - exact).abs() < 1e-14);
        // The same number of nodes, not split, straddles both jumps.
        let plain = Quadrature::composite(6, 4);
        assert!((integrate(&plain) - exact).abs() > 1e-3);
        // Without breaks the split rule is the composite one.
        assert_eq!(Quadrature::split(&[], 7, 3), Quadrature::composite(7, 3));
    }

    #[test]
    fn the_reporting_rule_integrates_the_profiles_jumps() {
        let robot = Robot::from_json(FIXTURE).unwrap();
        let model = RigidBodyModel::new(&robot).unwrap();
        let limits = crate::planner::JointRatings::of(&robot).limits;
        let q0 = [0.0, 0.2, -0.3, -0.5, 0.3, -1.0];
        let q1 = [1.2, 1.0, 0.2, 0.8, 1.2, 2.0];
        let tf = 3.0;
        let trapezoid = crate::trajectory::trapezoid(&q0, &q1, tf, &limits)
            .unwrap()
            .unwrap();
        let s_curve = crate::trajectory::s_curve(&q0, &q1, tf, &limits)
            .unwrap()
            .unwrap();
        for model_kind in [EnergyModel::Paper, EnergyModel::Mechanical] {
            let power = PowerModel::new(&robot, model_kind).unwrap();
            for profile in [&trapezoid, &s_curve] {
                let breaks: Vec<f64> = profile.breaks().iter().map(|t| t / tf).collect();
                assert!(breaks.len() >= profile.pieces.len() - 1);
                let rule = Quadrature::reporting(profile);
                assert!(rule.len() <= 4 * (REPORTING_PANELS + breaks.len()));
                let e = |q: &Quadrature| energy(profile, &model, &power, q).unwrap().total_j;
                let reference = e(&Quadrature::split(&breaks, 3200, 4));
                let reported = e(&rule);
                // The plain rule of twice the nodes, for comparison.
                let plain = e(&Quadrature::composite(2 * REPORTING_PANELS, 4));
                let rel = |x: f64| ((x - reference) / reference).abs();
                assert!(rel(reported) < 5e-5, "{model_kind:?}: {}", rel(reported));
                // The trapezoid's acceleration jumps at its piece starts, where the plain rule's
                // panels straddle them (the S-curve's jerk jumps: its torque only has kinks).
                if profile.pieces.len() == 3 {
                    assert!(rel(plain) > 10.0 * rel(reported), "{model_kind:?}");
                }
            }
        }
    }

    #[test]
    fn electrical_model_needs_resistance_and_bounds_regeneration() {
        let robot = Robot::from_json(FIXTURE).unwrap();
        let err =
            PowerModel::new(&robot, EnergyModel::Electrical { regeneration: 0.0 }).unwrap_err();
        assert_eq!(err, EnergyError::MissingResistance { joint: 0 });
        let text = FIXTURE
            .replace(
                "\"torque_constant\": 0.12",
                "\"torque_constant\": 0.12, \"resistance\": 0.5",
            )
            .replace(
                "\"torque_constant\": 0.1\n",
                "\"torque_constant\": 0.1, \"resistance\": 0.5\n",
            )
            .replace(
                "\"torque_constant\": 0.06",
                "\"torque_constant\": 0.06, \"resistance\": 0.8",
            )
            .replace(
                "\"torque_constant\": 0.05",
                "\"torque_constant\": 0.05, \"resistance\": 1.0",
            );
        let robot = Robot::from_json(&text).unwrap();
        assert!(robot.joints().iter().all(|j| j.drive.resistance.is_some()));
        let p = PowerModel::new(&robot, EnergyModel::Electrical { regeneration: 0.5 }).unwrap();
        // Braking: negative mechanical power larger than the copper loss is half recovered.
        let tau: f64 = -10.0;
        let current = 0.01 / 0.12 * tau;
        let expected = 0.5 * (tau * 2.0 + 0.5 * current * current);
        assert!((p.power(0, tau, 2.0) - expected).abs() < 1e-12);
        assert!(PowerModel::new(&robot, EnergyModel::Electrical { regeneration: 1.5 }).is_err());
        // The paper's model: (U D / K) |tau|.
        let paper = PowerModel::new(&robot, EnergyModel::Paper).unwrap();
        assert!((paper.power(0, -10.0, 1.0) - 4.0 * 10.0).abs() < 1e-12);
        // The smoothed power's slope in the torque is its derivative, for every model, on both
        // sides of every kink and at it.
        for model in [
            EnergyModel::Paper,
            EnergyModel::Mechanical,
            EnergyModel::Electrical { regeneration: 0.3 },
        ] {
            let power = PowerModel::new(&robot, model).unwrap();
            for (tau, qd) in [
                (-10.0, 2.0),
                (0.0, 1.5),
                (0.03, -0.4),
                (7.0, -1.0),
                (2.0, 0.0),
            ] {
                let eps = 0.2;
                let h = 1e-6;
                let central = (power.smooth_power(1, tau + h, qd, eps)
                    - power.smooth_power(1, tau - h, qd, eps))
                    / (2.0 * h);
                let slope = power.smooth_power_slope(1, tau, qd, eps);
                assert!(
                    (slope - central).abs() <= 1e-6 * (1.0 + central.abs()),
                    "{model:?} at tau {tau}, qd {qd}: slope {slope}, difference {central}"
                );
            }
        }
    }

    /// Torques that change sign inside a panel put kinks into `|tau|` (and into the positive
    /// part of the mechanical power); cut there, the reporting rule is as exact on them as on
    /// smooth pieces.
    #[test]
    fn the_reported_energy_cuts_its_panels_at_the_kinks() {
        let robot = Robot::from_json(FIXTURE).unwrap();
        let model = RigidBodyModel::new(&robot).unwrap();
        let limits = crate::planner::JointRatings::of(&robot).limits;
        let q0 = [0.0, 0.2, -0.3, -0.5, 0.3, -1.0];
        let q1 = [1.2, 1.0, 0.2, 0.8, 1.2, 2.0];
        let tf = 3.7;
        let quartic = leaning_quartic(&q0, &q1, tf, 4.2);
        let trapezoid = crate::trajectory::trapezoid(&q0, &q1, tf, &limits)
            .unwrap()
            .unwrap();
        let motions: [&dyn Motion; 3] = [
            &quartic,
            &Trajectory::cubic(&q0, &q1, tf).unwrap(),
            &trapezoid,
        ];
        for model_kind in [EnergyModel::Paper, EnergyModel::Mechanical] {
            let power = PowerModel::new(&robot, model_kind).unwrap();
            for motion in motions {
                let breaks = motion.breaks();
                let reference = reported_with(motion, &model, &power, &breaks, 3200)
                    .unwrap()
                    .total_j;
                let rel = |x: f64| ((x - reference) / reference).abs();
                let cut = reported(motion, &model, &power).unwrap();
                let plain = energy(motion, &model, &power, &Quadrature::reporting(motion)).unwrap();
                // Measured: the plain rule 6e-9 to 4e-7 off, the cut one 4e-13 to 1.3e-10.
                let (cut_error, plain_error) = (rel(cut.total_j), rel(plain.total_j));
                assert!(cut_error < 1e-9, "{model_kind:?}: {cut_error}");
                assert!(
                    100.0 * cut_error < plain_error,
                    "{model_kind:?}: {plain_error}"
                );
                // The extra nodes can only raise the peaks.
                for (c, p) in cut.peak_tau.iter().zip(&plain.peak_tau) {
                    assert!(c >= p);
                }
            }
        }
    }
}
