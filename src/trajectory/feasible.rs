//! The set of free parameters `k` that keep one joint's quartic within its limits, in closed
//! form, and the shortest feasible duration.
//!
//! # Derivation
//! Write `Δ = q1 - q0`, `s = t/tf`, and measure the free parameter relative to the cubic and
//! scaled by `tf^2`: `K = k tf^2`, `D = K - 3Δ` (`D = 0` is the cubic). Every constraint
//! `max_t (α(t) + k β(t)) <= L` is a maximum of functions affine in `k`, hence convex in `k`,
//! so its feasible set is an interval; here all three are found exactly.
//!
//! **Acceleration.** `qdd tf^2 = 12 Δ s (2 - 3s) + 2K (1 - 6s + 6s^2)` is quadratic in `s`
//! with end values `2D + 6Δ` (s = 0) and `2D - 6Δ` (s = 1). Its vertex lies in `[0, 1]` iff
//! `|D| >= |Δ|`, with value `-(D^2 + 3Δ^2)/D`, which is smaller in magnitude than the ends.
//! Hence `max_t |qdd| = (2|D| + 6|Δ|) / tf^2` and the interval is
//! `|D| <= (qdd_max tf^2 - 6|Δ|) / 2`.
//!
//! **Velocity.** `qd tf = s (1-s) (6Δ + 2D (1 - 2s))`; with `x = s - 1/2`,
//! `qd tf = v(x) = (1/4 - x^2)(6Δ - 4Dx)`. Since `v(x; Δ, D) = v(-x; Δ, -D)` and
//! `v(x; -Δ, -D) = -v(x; Δ, D)`, `F = max |v|` depends on `|Δ|, |D|` only; it is even and
//! convex in `D`, so minimal at `D = 0` (the cubic, `F = 1.5|Δ|`: every member passes the
//! midpoint with velocity `1.5 Δ / tf`), and the interval is `|D| <= D_v`. For `Δ, D >= 0` the
//! maximum of `|v|` is the local maximum of the cubic `v` (because `v(x) + v(-x) >= 0`), at the
//! root `x < 0` of `12 D x^2 - 12 Δ x - D = 0`; eliminating `D = 12 Δ x / (12x^2 - 1)` gives
//! `F = 24 Δ (1/4 - y)^2 / (1 - 12 y)`, `y = x^2`, increasing in `y`. Solving `F = W = qd_max tf`
//! is a quadratic in `y`; its root, simplified to avoid cancellation, is
//!
//! ```text
//! S   = 4 sqrt(3 W (3W - 4|Δ|))
//! D_v = sqrt(2 (W - 1.5|Δ|) (12 (W - |Δ|) + S)) (S + 12 W) / (2 (S + 4W))
//! ```
//!
//! (`D_v = 3 sqrt(3) W` for `Δ = 0`), feasible iff `W >= 1.5 |Δ|`.
//!
//! **Position.** `q = q0 + Δ P(s) + K s^2 (1-s)^2`. With `A0 = q_max - q0 >= 0` and
//! `A1 = q_max - q1 >= 0`, `q <= q_max` for all `s` iff `K <= inf_s h(s)`,
//! `h(s) = A0 (1 + 2s + 3s^2)/s^2 + A1 s (4 - 3s)/(1-s)^2`, a convex function (sum of
//! non-negative multiples of convex ones), whose minimiser solves the strictly monotone
//! `A0 (1+s)(1-s)^3 = A1 s^3 (2-s)`: found by bisection to full precision on `(0, 1/2]` when
//! `A0 <= A1`; otherwise the mirror identity `H(A0, A1) = H(A1, A0) + 6 (A0 - A1)` is used. Any
//! `h(s)` is an upper bound of the infimum, and the minimum is flat, so the result is exact to
//! round-off. `q >= q_min` is the mirror image. Since `P` is monotone, both `K = 0` and the
//! cubic `K = 3Δ` stay inside `[min(q0, q1), max(q0, q1)]`: the position interval always
//! contains them.
//!
//! **Intersection and shortest duration.** The cubic lies in every interval whenever each is
//! non-empty, so the intersection is non-empty iff the velocity and acceleration intervals are,
//! i.e. iff `tf >= 1.5 |Δ| / qd_max` and `tf >= sqrt(6 |Δ| / qdd_max)` (and `q0, q1` are within
//! the position limits). Both conditions are monotone in `tf`, so the shortest feasible
//! duration is the larger of the two bounds, attained by the cubic.

use serde::{Deserialize, Serialize};

use super::error::TrajectoryError;

/// One joint's limits: position (required), speed and acceleration (optional; `None` or
/// `+inf` mean unlimited).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct JointLimits1D {
    /// Lower position limit (rad).
    pub q_min: f64,
    /// Upper position limit (rad).
    pub q_max: f64,
    /// Speed limit `|qd| <= qd_max` (rad/s).
    #[serde(default)]
    pub qd_max: Option<f64>,
    /// Acceleration limit `|qdd| <= qdd_max` (rad/s^2).
    #[serde(default)]
    pub qdd_max: Option<f64>,
    /// Jerk limit `|d^3 q / dt^3| <= jerk_max` (rad/s^3).
    #[serde(default)]
    pub jerk_max: Option<f64>,
}

impl JointLimits1D {
    /// Position limits only.
    #[must_use]
    pub const fn new(q_min: f64, q_max: f64) -> Self {
        Self {
            q_min,
            q_max,
            qd_max: None,
            qdd_max: None,
            jerk_max: None,
        }
    }

    /// With a speed limit.
    #[must_use]
    pub const fn with_velocity(self, qd_max: f64) -> Self {
        Self {
            qd_max: Some(qd_max),
            ..self
        }
    }

    /// With an acceleration limit.
    #[must_use]
    pub const fn with_acceleration(self, qdd_max: f64) -> Self {
        Self {
            qdd_max: Some(qdd_max),
            ..self
        }
    }

    /// Checks `q_min <= q_max` (both finite) and non-negative, non-NaN rate limits.
    ///
    /// # Errors
    /// [`TrajectoryError::InvalidLimit`] naming the field (joint index 0).
    pub fn validate(&self) -> Result<(), TrajectoryError> {
        let bad = |field, value| {
            Err(TrajectoryError::InvalidLimit {
                joint: 0,
                field,
                value,
            })
        };
        if !self.q_min.is_finite() {
            return bad("q_min", self.q_min);
        }
        if !self.q_max.is_finite() || self.q_max < self.q_min {
            return bad("q_max", self.q_max);
        }
        if let Some(v) = self.qd_max
            && (v.is_nan() || v < 0.0)
        {
            return bad("qd_max", v);
        }
        if let Some(a) = self.qdd_max
            && (a.is_nan() || a < 0.0)
        {
            return bad("qdd_max", a);
        }
        if let Some(j) = self.jerk_max
            && (j.is_nan() || j < 0.0)
        {
            return bad("jerk_max", j);
        }
        Ok(())
    }

    /// The speed limit if finite.
    fn speed(&self) -> Option<f64> {
        self.qd_max.filter(|v| v.is_finite())
    }

    /// The acceleration limit if finite.
    fn accel(&self) -> Option<f64> {
        self.qdd_max.filter(|a| a.is_finite())
    }

    /// The jerk limit if finite.
    fn jerk(&self) -> Option<f64> {
        self.jerk_max.filter(|j| j.is_finite())
    }

    /// The speed, acceleration and jerk limits a penalty can be relative to (finite and
    /// positive), in that order.
    pub fn relative_ratings(&self) -> [Option<f64>; 3] {
        [self.qd_max, self.qdd_max, self.jerk_max].map(|r| r.filter(|r| r.is_finite() && *r > 0.0))
    }
}

/// Relative inward safety margin applied to each half-width (a few ulps), so that round-off
/// in the closed forms can never admit an infeasible `k`.
const SHRINK: f64 = 1.0 - 8.0 * f64::EPSILON;

/// `k = 3 Δ / tf^2`: the cubic member of the quartic family.
#[must_use]
pub fn cubic_k(q0: f64, q1: f64, tf: f64) -> f64 {
    3.0 * (q1 - q0) / (tf * tf)
}

/// `inf_s h(s)` for `h(s) = a0 (1 + 2s + 3s^2)/s^2 + a1 s (4 - 3s)/(1-s)^2`, `a0, a1 >= 0`.
fn position_headroom(a0: f64, a1: f64) -> f64 {
    if a0 <= a1 {
        headroom_left(a0, a1)
    } else {
        headroom_left(a1, a0) + 6.0 * (a0 - a1)
    }
}

/// [`position_headroom`] when `a0 <= a1`: the minimiser lies in `(0, 1/2]`.
fn headroom_left(a0: f64, a1: f64) -> f64 {
    if a0 == 0.0 {
        return 0.0; // h -> a1 s (4 - 3s)/(1-s)^2 -> 0 as s -> 0
    }
    let h = |s: f64| {
        let r = 1.0 - s;
        a0 * (1.0 + s * (2.0 + 3.0 * s)) / (s * s) + a1 * s * (4.0 - 3.0 * s) / (r * r)
    };
    // m(s) = a0 (1+s)(1-s)^3 - a1 s^3 (2-s): m(0) = a0 > 0 >= m(1/2) = 3/16 (a0 - a1),
    // strictly decreasing; its root is the minimiser of h.
    let m = |s: f64| {
        let r = 1.0 - s;
        a0 * (1.0 + s) * r * r * r - a1 * s * s * s * (2.0 - s)
    };
    let (mut lo, mut hi) = (0.0_f64, 0.5_f64);
    for _ in 0..2200 {
        let mid = lo + 0.5 * (hi - lo);
        if !(mid > lo && mid < hi) {
            break;
        }
        if m(mid) > 0.0 {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    // Every value of h is an upper bound of the infimum: take the smaller end of the bracket.
    let at_hi = h(hi);
    if lo > 0.0 { at_hi.min(h(lo)) } else { at_hi }
}

/// The interval of `k` keeping `q_min <= q(t) <= q_max` on `[0, tf]`.
///
/// `None` if `q0` or `q1` lies outside the limits (or an input is invalid). The interval
/// always contains `0` and [`cubic_k`].
#[must_use]
pub fn position_k_interval(
    q0: f64,
    q1: f64,
    tf: f64,
    q_min: f64,
    q_max: f64,
) -> Option<(f64, f64)> {
    let tf2 = check_duration(tf)?;
    let (lo, hi) = position_interval_scaled(q0, q1, q_min, q_max)?;
    Some((lo / tf2, hi / tf2))
}

/// Position interval in `K = k tf^2` units.
fn position_interval_scaled(q0: f64, q1: f64, q_min: f64, q_max: f64) -> Option<(f64, f64)> {
    let inside = |q: f64| q.is_finite() && q >= q_min && q <= q_max;
    if !(inside(q0) && inside(q1)) {
        return None;
    }
    let up = position_headroom(q_max - q0, q_max - q1) * SHRINK;
    let down = position_headroom(q0 - q_min, q1 - q_min) * SHRINK;
    (up.is_finite() && down.is_finite()).then_some((-down, up))
}

/// Half-width `D_v` (in `K` units) of the velocity interval around the cubic, for
/// `W = qd_max tf`; `None` if `W < 1.5 |Δ|`.
fn velocity_half_width(delta_abs: f64, w: f64) -> Option<f64> {
    let c = w - 1.5 * delta_abs;
    if c.is_nan() || c < 0.0 {
        return None;
    }
    if c == 0.0 {
        return Some(0.0);
    }
    let big_s = 4.0 * (3.0 * w * (3.0 * w - 4.0 * delta_abs)).sqrt();
    let e = 12.0 * (w - delta_abs) + big_s;
    let d = (2.0 * c * e).sqrt() * (big_s + 12.0 * w) / (2.0 * (big_s + 4.0 * w));
    d.is_finite().then_some(d * SHRINK)
}

/// Half-width `D_a` (in `K` units) of the acceleration interval around the cubic, for
/// `L = qdd_max tf^2`; `None` if `L < 6 |Δ|`.
fn acceleration_half_width(delta_abs: f64, l: f64) -> Option<f64> {
    let d = 0.5 * (l - 6.0 * delta_abs);
    (d >= 0.0 && d.is_finite()).then_some(d * SHRINK)
}

/// Half-width `D_j` (in `K` units) of the jerk interval around the cubic, for
/// `L = jerk_max tf^3`; `None` if `L < 12 |Δ|`. The quartic's jerk is linear in time,
/// `jerk tf^3 = -12 Δ + 12 D (2s - 1)`, so its peak is `12 (|Δ| + |D|) / tf^3`, at an end.
fn jerk_half_width(delta_abs: f64, l: f64) -> Option<f64> {
    let d = l / 12.0 - delta_abs;
    (d >= 0.0 && d.is_finite()).then_some(d * SHRINK)
}

fn check_duration(tf: f64) -> Option<f64> {
    let tf2 = tf * tf;
    (tf.is_finite() && tf > 0.0 && tf2.is_normal() && tf2.is_finite()).then_some(tf2)
}

/// The interval of `k` keeping `|qd(t)| <= qd_max` on `[0, tf]`, centred on [`cubic_k`];
/// `None` if `qd_max tf < 1.5 |q1 - q0|` (or an input is invalid).
#[must_use]
pub fn velocity_k_interval(q0: f64, q1: f64, tf: f64, qd_max: f64) -> Option<(f64, f64)> {
    let tf2 = check_duration(tf)?;
    let delta = q1 - q0;
    if !delta.is_finite() || qd_max.is_nan() || qd_max < 0.0 {
        return None;
    }
    let d = if qd_max.is_finite() {
        velocity_half_width(delta.abs(), qd_max * tf)?
    } else {
        f64::INFINITY
    };
    Some(((3.0 * delta - d) / tf2, (3.0 * delta + d) / tf2))
}

/// The interval of `k` keeping `|qdd(t)| <= qdd_max` on `[0, tf]`:
/// `|k - 3Δ/tf^2| <= qdd_max / 2 - 3 |Δ| / tf^2`; `None` if that is negative.
#[must_use]
pub fn acceleration_k_interval(q0: f64, q1: f64, tf: f64, qdd_max: f64) -> Option<(f64, f64)> {
    let tf2 = check_duration(tf)?;
    let delta = q1 - q0;
    if !delta.is_finite() || qdd_max.is_nan() || qdd_max < 0.0 {
        return None;
    }
    let d = if qdd_max.is_finite() {
        acceleration_half_width(delta.abs(), qdd_max * tf2)?
    } else {
        f64::INFINITY
    };
    Some(((3.0 * delta - d) / tf2, (3.0 * delta + d) / tf2))
}

/// The set of `k` for which the quartic from `q0` to `q1` in `tf` respects every limit over
/// the whole of `[0, tf]`, as a closed interval `(k_lo, k_hi)`; `None` if it is empty (or an
/// input is invalid: NaN, `tf <= 0`, limits failing [`JointLimits1D::validate`]).
///
/// Exact to round-off (a few ulps, shrunk inward so that no infeasible `k` is admitted). When
/// non-empty it contains the cubic [`cubic_k`]. `Δ = 0` gives an interval around the
/// stationary member `k = 0`.
#[must_use]
pub fn feasible_k(q0: f64, q1: f64, tf: f64, limits: &JointLimits1D) -> Option<(f64, f64)> {
    limits.validate().ok()?;
    let tf2 = check_duration(tf)?;
    let delta = q1 - q0;
    if !delta.is_finite() {
        return None;
    }
    let (mut lo, mut hi) = position_interval_scaled(q0, q1, limits.q_min, limits.q_max)?;
    let centre = 3.0 * delta;
    if let Some(v) = limits.speed() {
        let w = v * tf;
        if w.is_finite() {
            let d = velocity_half_width(delta.abs(), w)?;
            lo = lo.max(centre - d);
            hi = hi.min(centre + d);
        }
    }
    if let Some(a) = limits.accel() {
        let l = a * tf2;
        if l.is_finite() {
            let d = acceleration_half_width(delta.abs(), l)?;
            lo = lo.max(centre - d);
            hi = hi.min(centre + d);
        }
    }
    if let Some(j) = limits.jerk() {
        let l = j * tf2 * tf;
        if l.is_finite() {
            let d = jerk_half_width(delta.abs(), l)?;
            lo = lo.max(centre - d);
            hi = hi.min(centre + d);
        }
    }
    (lo <= hi).then_some((lo / tf2, hi / tf2))
}

/// [`feasible_k`] for every joint: `Ok(None)` if some joint has no feasible `k` at this `tf`.
///
/// # Errors
/// [`TrajectoryError::LengthMismatch`] if the slices differ in length.
pub fn feasible_k_joints(
    q0: &[f64],
    q1: &[f64],
    tf: f64,
    limits: &[JointLimits1D],
) -> Result<Option<Vec<(f64, f64)>>, TrajectoryError> {
    check_lengths(q0, q1, limits)?;
    Ok(q0
        .iter()
        .zip(q1)
        .zip(limits)
        .map(|((&a, &b), l)| feasible_k(a, b, tf, l))
        .collect())
}

fn check_lengths(q0: &[f64], q1: &[f64], limits: &[JointLimits1D]) -> Result<(), TrajectoryError> {
    for (field, found) in [("q1", q1.len()), ("limits", limits.len())] {
        if found != q0.len() {
            return Err(TrajectoryError::LengthMismatch {
                field,
                expected: q0.len(),
                found,
            });
        }
    }
    Ok(())
}

/// The smallest `tf` for which [`feasible_k`] is non-empty:
/// `max(1.5 |Δ| / qd_max, sqrt(6 |Δ| / qdd_max))` (see the module docs for the proof), nudged
/// up by ulps if needed so that `feasible_k(q0, q1, shortest_feasible_duration(..), limits)`
/// is `Some`. Every longer duration is feasible too.
///
/// Returns `0.0` when every positive duration is feasible (`Δ = 0`, or no rate limits), and
/// `+inf` when none is (`q0`/`q1` outside the position limits, a zero rate limit with
/// `Δ != 0`, invalid input).
#[must_use]
pub fn shortest_feasible_duration(q0: f64, q1: f64, limits: &JointLimits1D) -> f64 {
    if limits.validate().is_err() {
        return f64::INFINITY;
    }
    let inside = |q: f64| q.is_finite() && q >= limits.q_min && q <= limits.q_max;
    if !(inside(q0) && inside(q1)) {
        return f64::INFINITY;
    }
    let d = (q1 - q0).abs();
    if d == 0.0 {
        return 0.0;
    }
    let mut t = 0.0_f64;
    if let Some(v) = limits.speed() {
        t = t.max(1.5 * d / v);
    }
    if let Some(a) = limits.accel() {
        t = t.max((6.0 * d / a).sqrt());
    }
    if let Some(j) = limits.jerk() {
        t = t.max((12.0 * d / j).cbrt());
    }
    if t == 0.0 || !t.is_finite() {
        return t;
    }
    for _ in 0..64 {
        if feasible_k(q0, q1, t, limits).is_some() {
            break;
        }
        t = t.next_up();
    }
    t
}

/// [`shortest_feasible_duration`] for a whole robot: the maximum over the joints (each joint's
/// feasible durations form the ray `[T_i, inf)`, so their intersection is `[max T_i, inf)`).
///
/// # Errors
/// [`TrajectoryError::LengthMismatch`] if the slices differ in length.
pub fn shortest_feasible_duration_joints(
    q0: &[f64],
    q1: &[f64],
    limits: &[JointLimits1D],
) -> Result<f64, TrajectoryError> {
    check_lengths(q0, q1, limits)?;
    Ok(q0
        .iter()
        .zip(q1)
        .zip(limits)
        .map(|((&a, &b), l)| shortest_feasible_duration(a, b, l))
        .fold(0.0, f64::max))
}

/// Map a normalised search coordinate `s` in `[0, 1]` to `k` in `interval = (lo, hi)`:
/// `lo + s (hi - lo)`, with `s` clamped to `[0, 1]`, `s = 0 -> lo`, `s = 1 -> hi` exactly and
/// the result never outside the interval.
#[must_use]
pub fn k_from_unit(s: f64, interval: (f64, f64)) -> f64 {
    let (lo, hi) = interval;
    if s.is_nan() {
        return f64::NAN;
    }
    if s <= 0.0 {
        return lo;
    }
    if s >= 1.0 {
        return hi;
    }
    (lo + s * (hi - lo)).clamp(lo, hi)
}

/// The inverse of [`k_from_unit`]: `(k - lo) / (hi - lo)` clamped to `[0, 1]`; `0.5` for a
/// degenerate interval.
#[must_use]
pub fn unit_from_k(k: f64, interval: (f64, f64)) -> f64 {
    let (lo, hi) = interval;
    let w = hi - lo;
    if w.is_nan() || w <= 0.0 {
        return 0.5;
    }
    ((k - lo) / w).clamp(0.0, 1.0)
}

/// `max_t |qd(t)|` over `[0, tf]` of the quartic with parameter `k`, in closed form.
#[must_use]
pub fn peak_speed(q0: f64, q1: f64, tf: f64, k: f64) -> f64 {
    let delta = (q1 - q0).abs();
    let d = (k * tf * tf - 3.0 * (q1 - q0)).abs();
    // Local maximum of v(x) = (1/4 - x^2)(6Δ - 4Dx) at
    // x = (Δ - sqrt(Δ^2 + D^2/3)) / (2D) = -(D/6) / (Δ + sqrt(Δ^2 + D^2/3)).
    let root = (delta * delta + d * d / 3.0).sqrt();
    let x = if root > 0.0 {
        -(d / 6.0) / (delta + root)
    } else {
        0.0
    };
    (0.25 - x * x) * (6.0 * delta - 4.0 * d * x) / tf
}

/// `max_t |qdd(t)|` over `[0, tf]` of the quartic with parameter `k`:
/// `2 |k - 3Δ/tf^2| + 6 |Δ| / tf^2`, attained at an end point.
#[must_use]
pub fn peak_acceleration(q0: f64, q1: f64, tf: f64, k: f64) -> f64 {
    let delta = q1 - q0;
    (2.0 * (k * tf * tf - 3.0 * delta).abs() + 6.0 * delta.abs()) / (tf * tf)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::trajectory::JointPolynomial;
    use crate::trajectory::test_util::Rng;

    /// A random joint with limits, and a duration above its shortest feasible one.
    fn random_case(rng: &mut Rng) -> (f64, f64, f64, JointLimits1D) {
        let q_min = rng.uniform(-3.0, -0.2);
        let q_max = rng.uniform(0.2, 3.0);
        let q0 = rng.uniform(q_min, q_max);
        let q1 = if rng.chance(0.05) {
            q0
        } else {
            rng.uniform(q_min, q_max)
        };
        let mut lim = JointLimits1D::new(q_min, q_max);
        if rng.chance(0.8) {
            lim = lim.with_velocity(rng.uniform(0.3, 3.0));
        }
        if rng.chance(0.8) {
            lim = lim.with_acceleration(rng.uniform(0.5, 10.0));
        }
        let t_min = shortest_feasible_duration(q0, q1, &lim);
        let tf = if t_min > 0.0 && rng.chance(0.1) {
            t_min * (1.0 + 10f64.powf(-rng.uniform(3.0, 9.0))) // nearly degenerate
        } else if t_min > 0.0 {
            t_min * (1.0 + rng.uniform(0.0, 2.0).powi(2))
        } else {
            rng.uniform(0.2, 5.0)
        };
        (q0, q1, tf, lim)
    }

    /// Largest violation of any limit by dense sampling, relative to the limit.
    fn sampled_violation(p: &JointPolynomial, tf: f64, lim: &JointLimits1D, n: usize) -> f64 {
        let mut worst = f64::NEG_INFINITY;
        let range = (lim.q_max - lim.q_min).max(1.0);
        for j in 0..=n {
            let t = tf * j as f64 / n as f64;
            let (q, qd, qdd) = p.eval(t);
            worst = worst
                .max((q - lim.q_max) / range)
                .max((lim.q_min - q) / range);
            if let Some(v) = lim.qd_max {
                worst = worst.max((qd.abs() - v) / v);
            }
            if let Some(a) = lim.qdd_max {
                worst = worst.max((qdd.abs() - a) / a);
            }
        }
        worst
    }

    /// Largest violation by the exact extrema, same scaling.
    fn exact_violation(p: &JointPolynomial, tf: f64, lim: &JointLimits1D) -> f64 {
        let e = p.extrema(tf);
        let range = (lim.q_max - lim.q_min).max(1.0);
        let mut worst = ((e.position.max.value - lim.q_max) / range)
            .max((lim.q_min - e.position.min.value) / range);
        if let Some(v) = lim.qd_max {
            worst = worst.max((e.velocity.max_abs() - v) / v);
        }
        if let Some(a) = lim.qdd_max {
            worst = worst.max((e.acceleration.max_abs() - a) / a);
        }
        worst
    }

    #[test]
    fn random_k_inside_never_violates_and_slightly_outside_does() {
        let mut rng = Rng::new(21);
        let mut checked = 0;
        for case in 0..400 {
            let (q0, q1, tf, lim) = random_case(&mut rng);
            let (lo, hi) = feasible_k(q0, q1, tf, &lim).expect("feasible above shortest tf");
            assert!(lo <= hi);
            let kc = cubic_k(q0, q1, tf);
            assert!(lo <= kc && kc <= hi, "cubic {kc} outside [{lo}, {hi}]");
            let dense = case % 8 == 0;
            for s in [0.0, 1.0, rng.unit(), rng.unit()] {
                let k = k_from_unit(s, (lo, hi));
                let p = JointPolynomial::quartic(q0, q1, k, tf).unwrap();
                assert!(
                    exact_violation(&p, tf, &lim) <= 1e-12,
                    "k = {k} in [{lo}, {hi}]"
                );
                if dense {
                    assert!(sampled_violation(&p, tf, &lim, 20_000) <= 1e-12);
                }
            }
            let w = hi - lo;
            if w > 1e-9 * (lo.abs() + hi.abs()) {
                for k in [lo - 1e-6 * w, hi + 1e-6 * w] {
                    let p = JointPolynomial::quartic(q0, q1, k, tf).unwrap();
                    assert!(
                        exact_violation(&p, tf, &lim) > 0.0,
                        "k = {k} outside [{lo}, {hi}] feasible: {q0} {q1} {tf} {lim:?}"
                    );
                }
                checked += 1;
            }
        }
        assert!(checked > 300);
    }

    /// The interval by brute force: bisection on the convex `max_t violation(k)` with the exact
    /// extrema of the polynomial, from the cubic outward.
    fn numeric_interval(q0: f64, q1: f64, tf: f64, lim: &JointLimits1D) -> (f64, f64) {
        let ok = |k: f64| {
            let p = JointPolynomial::quartic(q0, q1, k, tf).unwrap();
            exact_violation(&p, tf, lim) <= 0.0
        };
        let kc = cubic_k(q0, q1, tf);
        let mut ends = [0.0; 2];
        for (i, dir) in [-1.0, 1.0].into_iter().enumerate() {
            let mut step = 1.0 / (tf * tf);
            while ok(kc + dir * step) {
                step *= 2.0;
            }
            let (mut a, mut b) = (0.0, step);
            for _ in 0..200 {
                let m = 0.5 * (a + b);
                if m <= a || m >= b {
                    break;
                }
                if ok(kc + dir * m) { a = m } else { b = m }
            }
            ends[i] = kc + dir * a;
        }
        (ends[0], ends[1])
    }

    #[test]
    fn closed_forms_match_brute_force() {
        let mut rng = Rng::new(33);
        for _ in 0..100 {
            let (q0, q1, tf, lim) = random_case(&mut rng);
            // Within a relative slack `g` of the shortest duration the ends of the velocity
            // interval are ill-conditioned (relative error ~ eps / g, for any method), so
            // compare away from it; the inside/outside test covers those cases.
            if tf < 1.001 * shortest_feasible_duration(q0, q1, &lim) {
                continue;
            }
            let (lo, hi) = feasible_k(q0, q1, tf, &lim).unwrap();
            let (nlo, nhi) = numeric_interval(q0, q1, tf, &lim);
            let scale = (hi - lo) + hi.abs() + lo.abs();
            assert!(
                (lo - nlo).abs() <= 1e-12 * scale,
                "lo {lo} vs {nlo} {}",
                (lo - nlo).abs() / scale
            );
            assert!(
                (hi - nhi).abs() <= 1e-12 * scale,
                "hi {hi} vs {nhi} {}",
                (hi - nhi).abs() / scale
            );
        }
    }

    #[test]
    fn peak_formulas_match_exact_extrema() {
        let mut rng = Rng::new(4);
        for _ in 0..2000 {
            let q0 = rng.uniform(-2.0, 2.0);
            let q1 = if rng.chance(0.1) {
                q0
            } else {
                rng.uniform(-2.0, 2.0)
            };
            let tf = rng.uniform(0.1, 10.0);
            let k = cubic_k(q0, q1, tf) + rng.uniform(-10.0, 10.0) / (tf * tf);
            let p = JointPolynomial::quartic(q0, q1, k, tf).unwrap();
            let e = p.extrema(tf);
            let v = peak_speed(q0, q1, tf, k);
            let a = peak_acceleration(q0, q1, tf, k);
            assert!(
                (v - e.velocity.max_abs()).abs() <= 1e-12 * v.max(1e-300),
                "{v} {e:?}"
            );
            assert!((a - e.acceleration.max_abs()).abs() <= 1e-12 * a.max(1e-300));
        }
    }

    #[test]
    fn individual_intervals_and_edge_cases() {
        // Position limits only: always non-empty, contains 0 and the cubic.
        let (lo, hi) = feasible_k(0.2, 0.9, 0.01, &JointLimits1D::new(-1.0, 1.0)).unwrap();
        assert!(lo < 0.0 && hi > cubic_k(0.2, 0.9, 0.01));
        // Endpoints outside the position range: empty.
        assert!(feasible_k(1.2, 0.0, 1.0, &JointLimits1D::new(-1.0, 1.0)).is_none());
        // Δ = 0 at mid-range: symmetric interval around 0 with K_max = 16 A0.
        let (lo, hi) = position_k_interval(0.5, 0.5, 2.0, 0.0, 1.0).unwrap();
        assert!((hi - 16.0 * 0.5 / 4.0).abs() < 1e-14 && (lo + hi).abs() < 1e-14);
        // Start at the upper limit: k <= 0 (the initial acceleration 2k must not push out).
        let (_, hi) = position_k_interval(1.0, 0.0, 1.0, -1.0, 1.0).unwrap();
        assert_eq!(hi, 0.0);
        // Goal at the upper limit: K_max = 6 Δ.
        let (_, hi) = position_k_interval(0.0, 1.0, 1.0, -1.0, 1.0).unwrap();
        assert!((hi - 6.0).abs() < 1e-13);
        // Degenerate position range: only the stationary member.
        assert_eq!(
            position_k_interval(0.3, 0.3, 1.0, 0.3, 0.3),
            Some((0.0, 0.0))
        );
        // Velocity: too short is empty, Δ = 0 gives k in ±3 sqrt(3) qd_max / tf.
        assert!(velocity_k_interval(0.0, 1.0, 1.0, 1.49).is_none());
        let (lo, hi) = velocity_k_interval(0.0, 1.0, 1.0, 1.5).unwrap();
        assert!((lo - 3.0).abs() < 1e-15 && (hi - 3.0).abs() < 1e-15);
        let (lo, hi) = velocity_k_interval(0.0, 0.0, 2.0, 1.0).unwrap();
        assert!((hi - 3.0 * 3f64.sqrt() * 2.0 / 4.0).abs() < 1e-14 && (lo + hi).abs() < 1e-15);
        assert!(
            velocity_k_interval(0.0, 1.0, 1.0, f64::INFINITY)
                .unwrap()
                .1
                .is_infinite()
        );
        // Acceleration: |k - 3Δ/tf^2| <= a/2 - 3|Δ|/tf^2.
        let (lo, hi) = acceleration_k_interval(0.0, 1.0, 1.0, 10.0).unwrap();
        assert!((lo - 1.0).abs() < 1e-14 && (hi - 5.0).abs() < 1e-14);
        assert!(acceleration_k_interval(0.0, 1.0, 1.0, 5.9).is_none());
        // Invalid inputs.
        let lim = JointLimits1D::new(-1.0, 1.0);
        assert!(feasible_k(0.0, 0.5, 0.0, &lim).is_none());
        assert!(feasible_k(0.0, f64::NAN, 1.0, &lim).is_none());
        assert!(feasible_k(0.0, 0.5, 1.0, &JointLimits1D::new(1.0, -1.0)).is_none());
        assert!(feasible_k(0.0, 0.5, 1.0, &lim.with_velocity(-1.0)).is_none());
        assert!(matches!(
            lim.with_acceleration(f64::NAN).validate(),
            Err(TrajectoryError::InvalidLimit {
                field: "qdd_max",
                ..
            })
        ));
        // Zero speed limit: only a stationary joint is feasible.
        assert_eq!(
            feasible_k(0.1, 0.1, 1.0, &lim.with_velocity(0.0)),
            Some((0.0, 0.0))
        );
        assert!(feasible_k(0.1, 0.2, 1.0, &lim.with_velocity(0.0)).is_none());
        // Infinite limits mean unlimited.
        assert_eq!(
            feasible_k(
                0.1,
                0.2,
                1.0,
                &lim.with_velocity(f64::INFINITY)
                    .with_acceleration(f64::INFINITY)
            ),
            feasible_k(0.1, 0.2, 1.0, &lim)
        );
    }

    #[test]
    fn shortest_duration_is_tight() {
        let mut rng = Rng::new(8);
        for _ in 0..2000 {
            let (q0, q1, _, lim) = random_case(&mut rng);
            let t = shortest_feasible_duration(q0, q1, &lim);
            if t == 0.0 {
                assert!(q0 == q1 || (lim.qd_max.is_none() && lim.qdd_max.is_none()));
                assert!(feasible_k(q0, q1, 1e-3, &lim).is_some());
                continue;
            }
            assert!(feasible_k(q0, q1, t, &lim).is_some());
            assert!(feasible_k(q0, q1, t * (1.0 + 1e-9), &lim).is_some());
            assert!(
                feasible_k(q0, q1, t * (1.0 - 1e-9), &lim).is_none(),
                "{q0} {q1} {t} {lim:?}"
            );
            // At the shortest duration the cubic is feasible (within round-off).
            let p = JointPolynomial::cubic(q0, q1, t).unwrap();
            assert!(exact_violation(&p, t, &lim) <= 1e-12);
        }
        let lim = JointLimits1D::new(-2.0, 2.0)
            .with_velocity(1.0)
            .with_acceleration(3.0);
        let t = shortest_feasible_duration(0.0, 1.0, &lim);
        assert_eq!(t, 1.5); // 1.5 |Δ| / qd_max = 1.5 > sqrt(6 |Δ| / qdd_max) = sqrt(2)
        let t = shortest_feasible_duration(0.0, 1.0, &lim.with_acceleration(1.0));
        assert!((t - 6f64.sqrt()).abs() < 1e-15, "{t}");
        assert_eq!(shortest_feasible_duration(3.0, 1.0, &lim), f64::INFINITY);
        assert_eq!(
            shortest_feasible_duration(0.0, 1.0, &JointLimits1D::new(-2.0, 2.0)),
            0.0
        );
        assert_eq!(
            shortest_feasible_duration(0.0, 1.0, &JointLimits1D::new(-2.0, 2.0).with_velocity(0.0)),
            f64::INFINITY
        );
        let all = shortest_feasible_duration_joints(
            &[0.0, 0.0],
            &[1.0, -1.9],
            &[lim, lim.with_velocity(0.5)],
        )
        .unwrap();
        assert!((all - 1.5 * 1.9 / 0.5).abs() < 1e-12);
        assert!(matches!(
            shortest_feasible_duration_joints(&[0.0], &[1.0, 2.0], &[lim]),
            Err(TrajectoryError::LengthMismatch { field: "q1", .. })
        ));
        let ks = feasible_k_joints(
            &[0.0, 0.0],
            &[1.0, -1.9],
            5.7,
            &[lim, lim.with_velocity(0.5)],
        )
        .unwrap()
        .unwrap();
        assert_eq!(ks.len(), 2);
        assert!(
            feasible_k_joints(
                &[0.0, 0.0],
                &[1.0, -1.9],
                5.6,
                &[lim, lim.with_velocity(0.5)]
            )
            .unwrap()
            .is_none()
        );
    }

    #[test]
    fn unit_mapping_round_trips() {
        let iv = (-0.3, 1.7);
        assert_eq!(k_from_unit(0.0, iv), -0.3);
        assert_eq!(k_from_unit(1.0, iv), 1.7);
        assert_eq!(k_from_unit(-5.0, iv), -0.3);
        assert_eq!(k_from_unit(5.0, iv), 1.7);
        for j in 0..=100 {
            let s = f64::from(j) / 100.0;
            let k = k_from_unit(s, iv);
            assert!((iv.0..=iv.1).contains(&k));
            assert!((unit_from_k(k, iv) - s).abs() < 1e-15);
        }
        assert_eq!(k_from_unit(0.3, (2.0, 2.0)), 2.0);
        assert_eq!(unit_from_k(2.0, (2.0, 2.0)), 0.5);
    }
}
