//! Numerical inverse kinematics of 6-joint chains: every branch inside the position limits.
//!
//! The method, per call:
//!
//! 1. **Starts.** The seed (if given, moved into the limits) and then [`IkSettings::starts`]
//!    points of a Halton sequence (bases 2, 3, 5, 7, 11, 13) over the box of position limits:
//!    fixed, so the same input gives the same output.
//! 2. **Levenberg-Marquardt** from each start on the 6-D pose error
//!    `e = [p* - p(q); s * log(R* R(q)^T)]` (position error, m, and the rotation vector of the
//!    orientation error, rad, scaled by [`IkSettings::orientation_scale_m`]), with the analytic
//!    geometric Jacobian of the TCP from the D-H frames (column i is
//!    `[z_{i-1} x (p - o_{i-1}); s z_{i-1}]`), Nielsen's damping update and steps projected
//!    onto the limits (an angle outside its limits is first turned by whole turns, else clamped
//!    to the nearer limit).
//! 3. **Newton polish** of every converged iterate (undamped steps while the error falls), to
//!    round-off; a polished point is a solution when it reproduces the pose within
//!    [`IkSettings::tolerance_m`] and [`IkSettings::tolerance_rad`].
//! 4. **De-duplication.** Two solutions are the same when every joint agrees within
//!    [`IkSettings::duplicate_tolerance_rad`] after the angles of joints whose limits span a
//!    full turn or more are brought to their lowest value inside the limits. Each distinct
//!    solution is then reported with every variant that turns such joints by whole turns and
//!    stays inside the limits: they are distinct configurations of the same pose.
//! 5. **Order.** By distance to the seed (Euclidean, rad), or lexicographically without a seed.
//!
//! The solver finds the branches its starts lead to: with few starts a branch with a small
//! basin can be missed. The default budget was chosen on the reference robot (see the README
//! for the measured recall and time).

use std::f64::consts::TAU;

use nalgebra::{Matrix3, Matrix6, UnitQuaternion, Vector3, Vector6};
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use super::chain::DhConst;
use super::{Arm, IkError, KinematicsError, Pose, Transform};
use crate::field::FieldPath;

/// Joints the solver serves.
const N: usize = 6;

/// The solver's budget and tolerances.
#[derive(Debug, Clone, PartialEq)]
pub struct IkSettings {
    /// Halton starts over the limits (the seed, when given, is one more).
    pub starts: usize,
    /// Levenberg-Marquardt iterations per start (accepted and rejected steps alike).
    pub max_iterations: usize,
    /// A solution reproduces the position within this, m.
    pub tolerance_m: f64,
    /// A solution reproduces the orientation within this angle, rad.
    pub tolerance_rad: f64,
    /// Two solutions whose joints all agree within this are one, rad.
    pub duplicate_tolerance_rad: f64,
    /// Weight of the orientation error against the position error, m per rad.
    pub orientation_scale_m: f64,
}

impl Default for IkSettings {
    fn default() -> Self {
        Self {
            starts: 48,
            max_iterations: 60,
            tolerance_m: 1e-9,
            tolerance_rad: 1e-9,
            duplicate_tolerance_rad: 1e-6,
            orientation_scale_m: 0.3,
        }
    }
}

/// One inverse-kinematics solution.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct IkSolution {
    /// Joint vector, rad, inside the position limits.
    pub q: Vec<f64>,
    /// Distance of the TCP at `q` from the pose's position, m.
    pub position_error_m: f64,
    /// Angle between the TCP's orientation at `q` and the pose's, rad.
    pub orientation_error_rad: f64,
}

/// Largest pose coordinate accepted, m: farther is a unit mistake, and the residuals would
/// overflow.
pub const MAX_TARGET_M: f64 = 1e6;

/// The LM stage hands over to the polish below these residuals (m, rad).
const LM_TOLERANCE: f64 = 1e-10;

/// A joint vector and the TCP error there.
#[derive(Clone, Copy)]
struct Eval {
    q: [f64; N],
    /// The D-H frames `^0T_1 .. ^0T_6`.
    frames: [Transform; N],
    /// TCP position, m.
    p: Vector3<f64>,
    /// Weighted error `[dp; s * dr]`.
    e: Vector6<f64>,
    position_error: f64,
    orientation_error: f64,
}

impl Eval {
    fn cost(&self) -> f64 {
        0.5 * self.e.norm_squared()
    }
}

struct Solver<'a> {
    dh: [DhConst; N],
    tool: Transform,
    lo: [f64; N],
    hi: [f64; N],
    target_p: Vector3<f64>,
    target_r: Matrix3<f64>,
    settings: &'a IkSettings,
}

impl Arm {
    /// Every distinct joint vector inside the position limits that puts the TCP at `pose`
    /// (see [the module `ik`](mod@crate::kinematics::ik) for the method), ordered by distance to `seed`
    /// (or lexicographically without one). `seed` needs one finite entry per joint; it may lie
    /// outside the limits (it is moved inside to start from).
    ///
    /// A pose that no start reaches is [`KinematicsError::Unreachable`], with the residuals of
    /// the closest configuration found.
    pub fn ik(
        &self,
        pose: &Pose,
        seed: Option<&[f64]>,
        settings: &IkSettings,
    ) -> Result<Vec<IkSolution>, IkError> {
        if self.dof() != N {
            return Err(KinematicsError::Unsupported(format!(
                "inverse kinematics needs a robot of {N} joints, this one has {}",
                self.dof()
            )));
        }
        if let Some(seed) = seed {
            self.check_q(&FieldPath::key("seed"), seed)?;
        }
        let p = pose.position();
        if let Some(i) = (0..3).find(|&i| !p[i].is_finite() || p[i].abs() > MAX_TARGET_M) {
            return Err(KinematicsError::invalid(
                FieldPath::key("pose").at("position_m").index(i),
                format!("{} m is beyond any reach (at most {MAX_TARGET_M} m)", p[i]),
            ));
        }
        let solver = Solver::new(self, pose, settings);
        let seed_q = seed.map(|s| {
            let mut q = [0.0; N];
            q.copy_from_slice(s);
            q
        });
        solver.solve(seed_q)
    }
}

impl<'a> Solver<'a> {
    fn new(arm: &Arm, pose: &Pose, settings: &'a IkSettings) -> Self {
        let dh = std::array::from_fn(|i| arm.chain().dh_const(i));
        let (q_min, q_max) = arm.limits();
        Self {
            dh,
            tool: *arm.tool(),
            lo: std::array::from_fn(|i| q_min[i]),
            hi: std::array::from_fn(|i| q_max[i]),
            target_p: pose.position(),
            target_r: *pose.rotation_matrix().matrix(),
            settings,
        }
    }

    fn solve(&self, seed: Option<[f64; N]>) -> Result<Vec<IkSolution>, IkError> {
        let mut found: Vec<Eval> = Vec::new();
        let mut closest: Option<Eval> = None;
        let starts = seed
            .map(|mut s| {
                self.project(&mut s);
                s
            })
            .into_iter()
            .chain((1..=self.settings.starts).map(|k| self.halton_start(k)));
        for start in starts {
            let (end, converged) = self.levenberg_marquardt(start);
            let end = if converged { self.polish(end) } else { end };
            if closest.as_ref().is_none_or(|c| end.cost() < c.cost()) {
                closest = Some(end);
            }
            if end.position_error <= self.settings.tolerance_m
                && end.orientation_error <= self.settings.tolerance_rad
            {
                found.push(end);
            }
        }
        let Some(closest) = closest else {
            return Err(KinematicsError::invalid(
                FieldPath::key("starts"),
                "no start to search from: give at least one start or a seed",
            ));
        };
        if found.is_empty() {
            return Err(KinematicsError::Unreachable {
                distance_m: closest.position_error,
                angle_rad: closest.orientation_error,
                closest_q: closest.q.to_vec(),
            });
        }
        Ok(self.distinct(found, seed))
    }

    /// The k-th point (k >= 1) of the Halton sequence scaled to the limits.
    fn halton_start(&self, k: usize) -> [f64; N] {
        const BASES: [usize; N] = [2, 3, 5, 7, 11, 13];
        std::array::from_fn(|i| self.lo[i] + (self.hi[i] - self.lo[i]) * halton(k, BASES[i]))
    }

    /// Moves `q` into the limits: whole turns first, else the nearer limit (modulo a turn).
    fn project(&self, q: &mut [f64; N]) {
        for i in 0..N {
            let (lo, hi) = (self.lo[i], self.hi[i]);
            let v = q[i];
            if v >= lo && v <= hi {
                continue;
            }
            // The lowest representative at or above lo.
            let up = v - TAU * ((v - lo) / TAU).floor();
            if up <= hi {
                q[i] = up;
            } else if up - hi < lo + TAU - up {
                q[i] = hi;
            } else {
                q[i] = lo;
            }
        }
    }

    fn eval(&self, q: [f64; N]) -> Eval {
        let mut frames = [Transform::identity(); N];
        let mut t = Transform::identity();
        for i in 0..N {
            t *= self.dh[i].transform(q[i]);
            frames[i] = t;
        }
        let tcp = t * self.tool;
        let p = tcp.translation.vector;
        let dp = self.target_p - p;
        let r_err = self.target_r * tcp.rotation.matrix().transpose();
        let dr = rotation_log(&r_err);
        let s = self.settings.orientation_scale_m;
        let e = Vector6::new(dp.x, dp.y, dp.z, s * dr.x, s * dr.y, s * dr.z);
        Eval {
            q,
            frames,
            p,
            e,
            position_error: dp.norm(),
            // The angle of R* R^T, that of R^T R* too: the angle between the orientations.
            orientation_error: dr.norm(),
        }
    }

    /// The weighted geometric Jacobian of the TCP at `ev`, base frame.
    fn jacobian(&self, ev: &Eval) -> Matrix6<f64> {
        let s = self.settings.orientation_scale_m;
        let mut j = Matrix6::zeros();
        for i in 0..N {
            let (z, o) = if i == 0 {
                (Vector3::z(), Vector3::zeros())
            } else {
                let f = &ev.frames[i - 1];
                (
                    f.rotation.matrix().column(2).into_owned(),
                    f.translation.vector,
                )
            };
            let v = z.cross(&(ev.p - o));
            j.fixed_view_mut::<3, 1>(0, i).copy_from(&v);
            j.fixed_view_mut::<3, 1>(3, i).copy_from(&(z * s));
        }
        j
    }

    /// Levenberg-Marquardt (Nielsen's damping update) from `start`; whether it converged to
    /// [`LM_TOLERANCE`].
    fn levenberg_marquardt(&self, start: [f64; N]) -> (Eval, bool) {
        let mut ev = self.eval(start);
        let mut j = self.jacobian(&ev);
        let mut a = j.transpose() * j;
        let mut g = j.transpose() * ev.e;
        let mut mu = 1e-3 * (0..N).map(|i| a[(i, i)]).fold(0.0, f64::max);
        let mut nu = 2.0;
        for _ in 0..self.settings.max_iterations {
            if ev.position_error <= LM_TOLERANCE && ev.orientation_error <= LM_TOLERANCE {
                return (ev, true);
            }
            let mut damped = a;
            for i in 0..N {
                damped[(i, i)] += mu;
            }
            let Some(chol) = damped.cholesky() else {
                mu = mu.max(1e-12) * nu;
                nu *= 2.0;
                continue;
            };
            let h = chol.solve(&g);
            let mut q = ev.q;
            for i in 0..N {
                q[i] += h[i];
            }
            self.project(&mut q);
            let next = self.eval(q);
            let predicted = 0.5 * h.dot(&(h * mu + g));
            let rho = if predicted > 0.0 {
                (ev.cost() - next.cost()) / predicted
            } else {
                -1.0
            };
            if rho > 0.0 && next.cost() < ev.cost() {
                ev = next;
                j = self.jacobian(&ev);
                a = j.transpose() * j;
                g = j.transpose() * ev.e;
                mu *= (1.0 - (2.0 * rho - 1.0).powi(3)).max(1.0 / 3.0);
                nu = 2.0;
            } else {
                mu *= nu;
                nu *= 2.0;
            }
        }
        let converged = ev.position_error <= LM_TOLERANCE && ev.orientation_error <= LM_TOLERANCE;
        (ev, converged)
    }

    /// Undamped Newton steps while the error falls (at most a few).
    fn polish(&self, mut ev: Eval) -> Eval {
        for _ in 0..4 {
            let j = self.jacobian(&ev);
            let Some(h) = j.lu().solve(&ev.e) else {
                break;
            };
            let mut q = ev.q;
            for i in 0..N {
                q[i] += h[i];
            }
            self.project(&mut q);
            let next = self.eval(q);
            if next.cost() < ev.cost() {
                ev = next;
            } else {
                break;
            }
        }
        ev
    }

    /// Distinct solutions with their whole-turn variants, ordered.
    fn distinct(&self, found: Vec<Eval>, seed: Option<[f64; N]>) -> Vec<IkSolution> {
        let tol = self.settings.duplicate_tolerance_rad;
        let mut unique: Vec<Eval> = Vec::new();
        for mut ev in found {
            // Joints that span a turn or more: the lowest representative inside the limits.
            for i in 0..N {
                while ev.q[i] - TAU >= self.lo[i] {
                    ev.q[i] -= TAU;
                }
            }
            match unique.iter_mut().find(|u| same(&u.q, &ev.q, tol)) {
                Some(u) if ev.cost() < u.cost() => *u = ev,
                Some(_) => {}
                None => unique.push(ev),
            }
        }
        let mut out = Vec::new();
        for u in &unique {
            let mut variants = vec![u.q];
            for i in 0..N {
                if self.hi[i] - self.lo[i] < TAU {
                    continue;
                }
                let mut more = Vec::new();
                for v in &variants {
                    let mut w = *v;
                    w[i] += TAU;
                    while w[i] <= self.hi[i] {
                        more.push(w);
                        w[i] += TAU;
                    }
                }
                variants.extend(more);
            }
            for q in variants {
                // Turning a joint by whole turns gives the same pose up to round-off: report
                // each variant's own residuals.
                let ev = self.eval(q);
                out.push(IkSolution {
                    q: q.to_vec(),
                    position_error_m: ev.position_error,
                    orientation_error_rad: ev.orientation_error,
                });
            }
        }
        let lexicographic = |a: &IkSolution, b: &IkSolution| {
            a.q.iter()
                .zip(&b.q)
                .map(|(x, y)| x.total_cmp(y))
                .find(|o| o.is_ne())
                .unwrap_or(std::cmp::Ordering::Equal)
        };
        match seed {
            Some(s) => {
                let d = |q: &[f64]| -> f64 {
                    q.iter()
                        .zip(&s)
                        .map(|(a, b)| (a - b) * (a - b))
                        .sum::<f64>()
                };
                out.sort_by(|a, b| d(&a.q).total_cmp(&d(&b.q)).then(lexicographic(a, b)));
            }
            None => out.sort_by(lexicographic),
        }
        out
    }
}

fn same(a: &[f64; N], b: &[f64; N], tol: f64) -> bool {
    a.iter().zip(b).all(|(x, y)| (x - y).abs() <= tol)
}

/// The radical inverse of `k` in `base`, in `[0, 1)`.
fn halton(mut k: usize, base: usize) -> f64 {
    let mut f = 1.0;
    let mut r = 0.0;
    let b = base as f64;
    while k > 0 {
        f /= b;
        r += f * (k % base) as f64;
        k /= base;
    }
    r
}

/// The rotation vector (axis times angle, angle in `[0, pi]`) of a rotation matrix, accurate
/// near the identity and near half a turn.
fn rotation_log(r: &Matrix3<f64>) -> Vector3<f64> {
    let q = UnitQuaternion::from_rotation_matrix(&nalgebra::Rotation3::from_matrix_unchecked(*r));
    let q = q.quaternion();
    let (w, v) = if q.w < 0.0 {
        (-q.w, -q.imag())
    } else {
        (q.w, q.imag())
    };
    let n = v.norm();
    if n == 0.0 {
        return Vector3::zeros();
    }
    v * (2.0 * n.atan2(w) / n)
}
