//! Piecewise-polynomial motions and the industrial baselines: the synchronised trapezoidal
//! velocity profile and the jerk-limited (seven-segment) S-curve.
//!
//! Both are what a robot controller's point-to-point move runs by default: every joint starts
//! and stops together, and the joints move in phase (each joint's profile is one unit profile
//! scaled by its own `Δ_i = q1_i - q0_i`, so the path is a straight line in joint space). At a
//! given duration `T` the acceleration phase `ta` is the shortest that keeps every joint within
//! its acceleration rating (the profile a controller runs at full acceleration, stretched to
//! `T` by a lower cruise speed):
//!
//! * trapezoid: cruise speed `v_i = Δ_i / (T - ta)`, acceleration `a_i = v_i / ta`, so
//!   `ta (T - ta) >= max_i |Δ_i| / qdd_max_i`, i.e. `ta = (T - sqrt(T^2 - 4 A)) / 2`;
//! * S-curve: the same with jerk ramps of a quarter of each acceleration phase (`tj = ta / 4`):
//!   `a_i = v_i / (ta - tj)`, jerk `a_i / tj`; with jerk ratings (`jerk_max`) the acceleration
//!   phase is lengthened until every joint's jerk is within its rating too.
//!
//! The trapezoid's acceleration jumps at the phase boundaries (unbounded jerk, which its pieces'
//! extrema do not show): it is the baseline of controllers without jerk limitation.
//!
//! Without any acceleration rating the acceleration phase is a third of the move. A profile is
//! absent (`None`) when no acceleration phase fits (`T^2 < 4 A`) or the cruise speed breaks a
//! velocity rating.

use super::error::TrajectoryError;
use super::feasible::JointLimits1D;
use super::poly::{JointPolynomial, MotionExtrema};
use super::roots::{Bounds, Extremum};
use super::{Motion, Trajectory, tidy_breaks};

/// A motion made of consecutive polynomial pieces, each in its own local time from 0.
#[derive(Clone, Debug, PartialEq)]
pub struct Piecewise {
    /// Start time of each piece (the first is 0), increasing.
    pub starts: Vec<f64>,
    /// The pieces (all with the same number of joints).
    pub pieces: Vec<Trajectory>,
}

impl Piecewise {
    /// # Errors
    /// [`TrajectoryError::LengthMismatch`] without pieces or with pieces of different joint
    /// counts.
    pub fn new(pieces: Vec<Trajectory>) -> Result<Self, TrajectoryError> {
        let dof = pieces
            .first()
            .map(Trajectory::dof)
            .ok_or(TrajectoryError::LengthMismatch {
                field: "pieces",
                expected: 1,
                found: 0,
            })?;
        if let Some(p) = pieces.iter().find(|p| p.dof() != dof) {
            return Err(TrajectoryError::LengthMismatch {
                field: "pieces",
                expected: dof,
                found: p.dof(),
            });
        }
        let mut starts = Vec::with_capacity(pieces.len());
        let mut t = 0.0;
        for p in &pieces {
            starts.push(t);
            t += p.duration;
        }
        Ok(Self { starts, pieces })
    }

    /// The piece holding `t` (the last one whose start is at most `t`).
    fn piece_at(&self, t: f64) -> usize {
        self.starts.partition_point(|&s| s <= t).saturating_sub(1)
    }
}

impl Motion for Piecewise {
    fn dof(&self) -> usize {
        self.pieces[0].dof()
    }

    fn duration(&self) -> f64 {
        self.starts.last().copied().unwrap_or(0.0) + self.pieces.last().map_or(0.0, |p| p.duration)
    }

    fn eval(
        &self,
        t: f64,
        q: &mut [f64],
        qd: &mut [f64],
        qdd: &mut [f64],
    ) -> Result<(), TrajectoryError> {
        let t = t.clamp(0.0, self.duration());
        let k = self.piece_at(t);
        let local = (t - self.starts[k]).min(self.pieces[k].duration);
        self.pieces[k].eval(local, q, qd, qdd)
    }

    fn extrema(&self) -> Vec<MotionExtrema> {
        let mut out = self.pieces[0].extrema();
        for (p, &start) in self.pieces.iter().zip(&self.starts).skip(1) {
            for (acc, x) in out.iter_mut().zip(p.extrema()) {
                let merge = |a: &mut Bounds, b: Bounds| {
                    let shift = |e: Extremum| Extremum {
                        t: e.t + start,
                        value: e.value,
                    };
                    if b.min.value < a.min.value {
                        a.min = shift(b.min);
                    }
                    if b.max.value > a.max.value {
                        a.max = shift(b.max);
                    }
                };
                merge(&mut acc.position, x.position);
                merge(&mut acc.velocity, x.velocity);
                merge(&mut acc.acceleration, x.acceleration);
                merge(&mut acc.jerk, x.jerk);
            }
        }
        out
    }

    fn breaks(&self) -> Vec<f64> {
        let mut times = Vec::new();
        for (p, &start) in self.pieces.iter().zip(&self.starts) {
            times.push(start);
            times.extend(p.breaks().into_iter().map(|t| start + t));
        }
        tidy_breaks(times, self.duration())
    }
}

/// One phase of a unit profile: duration, and acceleration and jerk at its start.
struct Phase {
    duration: f64,
    acceleration: f64,
    jerk: f64,
}

/// Integrates a unit profile (from rest at 0) phase by phase and scales it onto every joint.
fn build(q0: &[f64], q1: &[f64], phases: &[Phase]) -> Result<Piecewise, TrajectoryError> {
    let (mut x, mut v) = (0.0, 0.0);
    let mut pieces = Vec::with_capacity(phases.len());
    for ph in phases.iter().filter(|p| p.duration > 0.0) {
        let (a, j, d) = (ph.acceleration, ph.jerk, ph.duration);
        let joints = q0
            .iter()
            .zip(q1)
            .map(|(&s, &g)| {
                let delta = g - s;
                JointPolynomial::from_coefficients(&[
                    delta * j / 6.0,
                    delta * a / 2.0,
                    delta * v,
                    s + delta * x,
                ])
            })
            .collect::<Result<Vec<_>, _>>()?;
        pieces.push(Trajectory::new(d, joints)?);
        x += v * d + a * d * d / 2.0 + j * d * d * d / 6.0;
        v += a * d + j * d * d / 2.0;
    }
    Piecewise::new(pieces)
}

/// The shortest acceleration phase `ta` in `(0, T/2]` with `ta (T - ta) (1 - ramp) >= need`
/// (`None` if even `T/2` does not suffice); a third of `T` when nothing is rated.
fn acceleration_phase(tf: f64, need: f64, ramp: f64) -> Option<f64> {
    if need <= 0.0 {
        return Some(tf / 3.0);
    }
    let need = need / (1.0 - ramp);
    let disc = tf * tf - 4.0 * need;
    (disc >= 0.0).then(|| 0.5 * (tf - disc.sqrt()))
}

fn profile(
    q0: &[f64],
    q1: &[f64],
    tf: f64,
    limits: &[JointLimits1D],
    ramp: f64,
) -> Result<Option<Piecewise>, TrajectoryError> {
    if q0.len() != q1.len() || q0.len() != limits.len() {
        return Err(TrajectoryError::LengthMismatch {
            field: "q1",
            expected: q0.len(),
            found: q1.len().min(limits.len()),
        });
    }
    if !(tf.is_finite() && tf > 0.0) {
        return Err(TrajectoryError::InvalidDuration { value: tf });
    }
    let need = q0
        .iter()
        .zip(q1)
        .zip(limits)
        .filter_map(|((a, b), l)| l.qdd_max.map(|m| (b - a).abs() / m))
        .fold(0.0, f64::max);
    let Some(mut ta) = acceleration_phase(tf, need, ramp) else {
        return Ok(None);
    };
    // The S-curve's jerk, `|Δ_i| / ((T - ta) (1 - ramp) ramp ta^2)`, falls as `ta` grows on
    // `(0, T/2]`: lengthen the acceleration phase until every jerk rating holds.
    let jerk_need = q0
        .iter()
        .zip(q1)
        .zip(limits)
        .filter_map(|((a, b), l)| l.jerk_max.map(|m| (b - a).abs() / m))
        .fold(0.0, f64::max);
    if ramp > 0.0 && jerk_need > 0.0 {
        let ok = |ta: f64| (tf - ta) * (1.0 - ramp) * ramp * ta * ta >= jerk_need;
        if !ok(tf / 2.0) {
            return Ok(None);
        }
        if !ok(ta) {
            let (mut lo, mut hi) = (ta, tf / 2.0);
            for _ in 0..100 {
                let mid = 0.5 * (lo + hi);
                if ok(mid) {
                    hi = mid;
                } else {
                    lo = mid;
                }
            }
            ta = hi;
        }
    }
    let speed_ok = q0.iter().zip(q1).zip(limits).all(|((a, b), l)| {
        l.qd_max
            .is_none_or(|v| (b - a).abs() / (tf - ta) <= v * (1.0 + 1e-12))
    });
    if !speed_ok {
        return Ok(None);
    }
    let v = 1.0 / (tf - ta);
    let cruise = tf - 2.0 * ta;
    let phases = if ramp == 0.0 {
        let a = v / ta;
        vec![
            Phase {
                duration: ta,
                acceleration: a,
                jerk: 0.0,
            },
            Phase {
                duration: cruise,
                acceleration: 0.0,
                jerk: 0.0,
            },
            Phase {
                duration: ta,
                acceleration: -a,
                jerk: 0.0,
            },
        ]
    } else {
        let tj = ramp * ta;
        let a = v / (ta - tj);
        let j = a / tj;
        let flat = ta - 2.0 * tj;
        vec![
            Phase {
                duration: tj,
                acceleration: 0.0,
                jerk: j,
            },
            Phase {
                duration: flat,
                acceleration: a,
                jerk: 0.0,
            },
            Phase {
                duration: tj,
                acceleration: a,
                jerk: -j,
            },
            Phase {
                duration: cruise,
                acceleration: 0.0,
                jerk: 0.0,
            },
            Phase {
                duration: tj,
                acceleration: 0.0,
                jerk: -j,
            },
            Phase {
                duration: flat,
                acceleration: -a,
                jerk: 0.0,
            },
            Phase {
                duration: tj,
                acceleration: -a,
                jerk: j,
            },
        ]
    };
    build(q0, q1, &phases).map(Some)
}

/// The synchronised trapezoidal velocity profile from `q0` to `q1` in `tf` (see the module
/// docs); `None` if no trapezoid of this duration respects the ratings.
///
/// # Errors
/// Length mismatch or bad duration.
pub fn trapezoid(
    q0: &[f64],
    q1: &[f64],
    tf: f64,
    limits: &[JointLimits1D],
) -> Result<Option<Piecewise>, TrajectoryError> {
    profile(q0, q1, tf, limits, 0.0)
}

/// Share of each acceleration phase spent ramping the acceleration in the S-curve.
pub const S_CURVE_RAMP: f64 = 0.25;

/// The synchronised seven-segment S-curve from `q0` to `q1` in `tf` (see the module docs);
/// `None` if none of this duration respects the ratings.
///
/// # Errors
/// Length mismatch or bad duration.
pub fn s_curve(
    q0: &[f64],
    q1: &[f64],
    tf: f64,
    limits: &[JointLimits1D],
) -> Result<Option<Piecewise>, TrajectoryError> {
    profile(q0, q1, tf, limits, S_CURVE_RAMP)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_profiles_breaks_are_its_piece_starts() {
        let (q0, q1) = ([0.0, 0.5], [1.0, -0.5]);
        for tf in [2.0, 4.0] {
            let p = trapezoid(&q0, &q1, tf, &limits()).unwrap().unwrap();
            let s = s_curve(&q0, &q1, 2.0 * tf, &limits()).unwrap().unwrap();
            assert!(p.pieces.len() >= 2 && s.pieces.len() >= 4);
            assert_eq!(p.breaks(), p.starts[1..].to_vec());
            assert_eq!(s.breaks(), s.starts[1..].to_vec());
        }
    }

    fn limits() -> Vec<JointLimits1D> {
        vec![
            JointLimits1D::new(-3.0, 3.0)
                .with_velocity(2.0)
                .with_acceleration(4.0),
            JointLimits1D::new(-3.0, 3.0)
                .with_velocity(1.0)
                .with_acceleration(1.0),
        ]
    }

    /// Closed forms: the leading joint accelerates at its rating for `ta`, cruises at
    /// `Δ / (T - ta)`; both joints start and stop together at rest, exactly at the goal.
    #[test]
    fn trapezoid_matches_its_closed_form() {
        let (q0, q1, tf) = ([0.0, 1.0], [2.0, 0.0], 3.0);
        let p = trapezoid(&q0, &q1, tf, &limits()).unwrap().unwrap();
        assert!((p.duration() - tf).abs() < 1e-15);
        // Needs: joint 0: 2 / 4 = 0.5, joint 1: 1 / 1 = 1 -> ta (3 - ta) = 1.
        let ta = 0.5 * (3.0 - 5f64.sqrt());
        let (mut q, mut qd, mut qdd) = ([0.0; 2], [0.0; 2], [0.0; 2]);
        p.eval(tf / 2.0, &mut q, &mut qd, &mut qdd).unwrap();
        assert!((qd[0] - 2.0 / (tf - ta)).abs() < 1e-12);
        assert!((qd[1] + 1.0 / (tf - ta)).abs() < 1e-12);
        assert_eq!(qdd, [0.0, 0.0]);
        p.eval(ta / 2.0, &mut q, &mut qd, &mut qdd).unwrap();
        assert!(
            (qdd[1] + 1.0).abs() < 1e-12,
            "joint 1 at its rating: {qdd:?}"
        );
        assert!((qdd[0] - 2.0).abs() < 1e-12);
        assert!((q[0] - 0.5 * 2.0 * (ta / 2.0).powi(2)).abs() < 1e-12);
        p.eval(tf, &mut q, &mut qd, &mut qdd).unwrap();
        assert!((q[0] - 2.0).abs() < 1e-12 && q[1].abs() < 1e-12);
        assert!(qd.iter().all(|v| v.abs() < 1e-12));
        let x = p.extrema();
        assert!((x[1].acceleration.max_abs() - 1.0).abs() < 1e-12);
        assert!((x[0].velocity.max.value - 2.0 / (tf - ta)).abs() < 1e-12);
        // Too short for the acceleration rating: none.
        assert!(trapezoid(&q0, &q1, 1.9, &limits()).unwrap().is_none());
    }

    #[test]
    fn s_curve_matches_its_closed_form() {
        let (q0, q1, tf) = ([0.0, 1.0], [2.0, 0.0], 3.0);
        let p = s_curve(&q0, &q1, tf, &limits()).unwrap().unwrap();
        assert_eq!(p.pieces.len(), 7);
        let ta = 0.5 * (3.0 - (9.0 - 4.0 / 0.75f64).sqrt());
        let tj = ta / 4.0;
        let (mut q, mut qd, mut qdd) = ([0.0; 2], [0.0; 2], [0.0; 2]);
        p.eval(ta / 2.0, &mut q, &mut qd, &mut qdd).unwrap();
        assert!((qdd[1] + 1.0).abs() < 1e-12, "{qdd:?}");
        p.eval(tf / 2.0, &mut q, &mut qd, &mut qdd).unwrap();
        assert!((qd[0] - 2.0 / (tf - ta)).abs() < 1e-12);
        p.eval(tf, &mut q, &mut qd, &mut qdd).unwrap();
        assert!((q[0] - 2.0).abs() < 1e-12 && q[1].abs() < 1e-12);
        assert!(qd.iter().chain(&qdd).all(|v| v.abs() < 1e-12));
        // Jerk of the leading joint: a / tj.
        let x = p.extrema();
        assert!((x[1].jerk.max_abs() - 1.0 / tj).abs() < 1e-9);
        assert!(x.iter().all(|e| e.acceleration.max_abs() <= 4.0 + 1e-12));
    }

    #[test]
    fn velocity_rating_and_bad_input() {
        let slow = vec![JointLimits1D::new(-3.0, 3.0).with_velocity(0.1)];
        assert!(trapezoid(&[0.0], &[2.0], 3.0, &slow).unwrap().is_none());
        assert!(trapezoid(&[0.0], &[2.0], 0.0, &slow).is_err());
        assert!(trapezoid(&[0.0, 1.0], &[2.0], 3.0, &slow).is_err());
        // Nothing rated: a third of the move accelerating.
        let free = vec![JointLimits1D::new(-3.0, 3.0)];
        let p = trapezoid(&[0.0], &[1.5], 3.0, &free).unwrap().unwrap();
        assert!((p.starts[1] - 1.0).abs() < 1e-15);
    }
}

#[cfg(test)]
mod jerk_tests {
    use super::*;

    #[test]
    fn s_curve_respects_a_jerk_rating() {
        let (q0, q1, tf) = ([0.0], [2.0], 3.0);
        let free = vec![JointLimits1D::new(-3.0, 3.0).with_acceleration(4.0)];
        let loose = s_curve(&q0, &q1, tf, &free).unwrap().unwrap();
        let peak = loose.extrema()[0].jerk.max_abs();
        let rated = vec![JointLimits1D {
            jerk_max: Some(0.5 * peak),
            ..free[0]
        }];
        let p = s_curve(&q0, &q1, tf, &rated).unwrap().unwrap();
        let x = p.extrema()[0];
        assert!(x.jerk.max_abs() <= 0.5 * peak * (1.0 + 1e-9), "{x:?}");
        assert!(
            x.jerk.max_abs() >= 0.5 * peak * (1.0 - 1e-6),
            "the shortest phase that fits"
        );
        let (mut q, mut qd, mut qdd) = ([0.0], [0.0], [0.0]);
        p.eval(tf, &mut q, &mut qd, &mut qdd).unwrap();
        assert!((q[0] - 2.0).abs() < 1e-12 && qd[0].abs() < 1e-12);
        // A rating no S-curve of this duration meets: none.
        let tight = vec![JointLimits1D {
            jerk_max: Some(1e-3),
            ..free[0]
        }];
        assert!(s_curve(&q0, &q1, tf, &tight).unwrap().is_none());
    }
}
