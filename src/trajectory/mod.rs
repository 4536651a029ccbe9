//! Point-to-point joint trajectories: the paper's quartic family and its baselines.
//!
//! Pure mathematics on per-joint scalars and slices (SI units: rad, s); no robot types.
//!
//! # The quartic family (paper, step 4, equations (14)-(24))
//! Each joint `i` moves as (14) `q_i(t) = a_i t^4 + b_i t^3 + k_i t^2 + d_i t + e_i` on
//! `[0, Tf]`. Prescribing `q_i(0)`, `q_i(Tf)` and zero velocity at both ends fixes
//! (15) `a_i = -3 Δ_i / Tf^4 + k_i / Tf^2`, (16) `b_i = 4 Δ_i / Tf^3 - 2 k_i / Tf`,
//! (17) `d_i = 0`, (18) `e_i = q_i(0)`, with `Δ_i = q_i(Tf) - q_i(0)`, leaving one free
//! parameter `k_i` per joint; (19)-(21) are the resulting position, velocity and acceleration
//! and (22)-(24) their vector form over `K = [k_1, ..., k_Nr]`. The cubic is the member
//! `k_i = 3 Δ_i / Tf^2` (`a_i = 0`). Step 5 ((25)-(26)) searches `K` for minimal energy; this
//! module gives that search its trajectories, its feasible box and its fast evaluation:
//!
//! * [`JointPolynomial`]: one joint's motion (quartic, cubic, quintic minimum-jerk, or any
//!   polynomial of degree <= 5) with `q, qd, qdd`, jerk and exact extrema on an interval.
//!   Family members are evaluated in factored form, e.g. for the quartic
//!   `qd(t) = t (Tf - t) (2k/Tf - 4a t)`, so that `q(0) = q0`, `q(Tf) = q1` and
//!   `qd(0) = qd(Tf) = +0.0` hold *exactly* (friction models apply `sign(qd)` there).
//! * [`Trajectory`]: all joints with a common duration, evaluated into caller slices.
//! * [`QuarticBasis`]: the family is affine in `k`:
//!   `q = q0 + Δ P(t) + k R(t)` with `P = s^3 (4 - 3s)`, `R = t^2 (1 - s)^2`, `s = t/Tf`, and
//!   likewise for the derivatives, so populations of `K` can be evaluated as matrix products.
//! * [`feasible_k`]: the exact interval of `k` keeping a joint within its position, speed
//!   and acceleration limits over the whole motion (closed form, derived in the docs of the
//!   `feasible` source file), [`shortest_feasible_duration`], and the map between a
//!   normalised search coordinate in `[0, 1]` and `k` ([`k_from_unit`], [`unit_from_k`]).
//! * [`real_roots_in`], [`polynomial_bounds`]: real roots and exact extrema of polynomials of
//!   degree <= 5 on an interval (derivative bracketing plus bisection to full precision).
//!
//! A note on signed zeros: `f64::signum(-0.0)` is `-1.0`. This module returns `+0.0` for the
//! end velocities, but products such as `Δ P' + k R'` from [`QuarticBasis`] can be `-0.0`;
//! friction code should use a sign function that maps both zeros to `0`.

mod basis;
mod error;
mod feasible;
mod poly;
mod profile;
mod roots;
mod segment;
mod shape;
#[cfg(test)]
pub(crate) mod test_util;

pub use basis::QuarticBasis;
pub use error::TrajectoryError;
pub use feasible::{
    JointLimits1D, acceleration_k_interval, cubic_k, feasible_k, feasible_k_joints, k_from_unit,
    peak_acceleration, peak_speed, position_k_interval, shortest_feasible_duration,
    shortest_feasible_duration_joints, unit_from_k, velocity_k_interval,
};
pub use poly::{Family, JointPolynomial, MotionExtrema};
pub use profile::{Piecewise, S_CURVE_RAMP, s_curve, trapezoid};
pub use roots::{Bounds, Extremum, MAX_COEFFS, Roots, polynomial_bounds, real_roots_in};
pub use segment::{EndState, SegmentBasis, SegmentFamily, end_weights};
pub use shape::{Anchored, MAX_DEGREE, MAX_FREE, MIN_DEGREE, PolyFamily, RestToRest, ShapeBasis};

use serde::{Deserialize, Serialize};

/// What energy and limit checks need of a motion of all joints over `[0, duration]`: one
/// polynomial per joint ([`Trajectory`]) or consecutive pieces ([`Piecewise`]).
pub trait Motion: Sync {
    /// Number of joints.
    fn dof(&self) -> usize;
    /// Duration (s).
    fn duration(&self) -> f64;
    /// Positions, velocities and accelerations at `t` (at rest outside `[0, duration]`).
    ///
    /// # Errors
    /// [`TrajectoryError::LengthMismatch`] if a slice's length differs from [`Self::dof`].
    fn eval(
        &self,
        t: f64,
        q: &mut [f64],
        qd: &mut [f64],
        qdd: &mut [f64],
    ) -> Result<(), TrajectoryError>;
    /// Exact extrema of every joint's position, velocity, acceleration and jerk.
    fn extrema(&self) -> Vec<MotionExtrema>;
    /// The times inside `(0, duration)` where a torque along the motion may jump, increasing
    /// and at least `1e-9 duration` apart: where one polynomial piece meets the next (the
    /// acceleration may jump there) and where a joint's velocity changes sign (friction flips).
    /// Between two breaks every joint's state is one polynomial, so quadrature rules split
    /// there ([`crate::energy::Quadrature::reporting`]).
    fn breaks(&self) -> Vec<f64>;
}

/// Sorts `times` and drops every one within `1e-9 duration` of the one before it or of either
/// end of `[0, duration]`.
pub(crate) fn tidy_breaks(mut times: Vec<f64>, duration: f64) -> Vec<f64> {
    let margin = 1e-9 * duration;
    times.retain(|&t| t > margin && t < duration - margin);
    times.sort_by(f64::total_cmp);
    times.dedup_by(|later, earlier| *later - *earlier < margin);
    times
}

impl Motion for Trajectory {
    fn dof(&self) -> usize {
        Trajectory::dof(self)
    }
    fn duration(&self) -> f64 {
        self.duration
    }
    fn eval(
        &self,
        t: f64,
        q: &mut [f64],
        qd: &mut [f64],
        qdd: &mut [f64],
    ) -> Result<(), TrajectoryError> {
        Trajectory::eval(self, t, q, qd, qdd)
    }
    fn extrema(&self) -> Vec<MotionExtrema> {
        Trajectory::extrema(self)
    }
    fn breaks(&self) -> Vec<f64> {
        let times = self
            .joints
            .iter()
            .flat_map(|j| j.reversals(self.duration))
            .collect();
        tidy_breaks(times, self.duration)
    }
}

/// A point-to-point motion of all joints over `[0, duration]`.
///
/// Serialised as `{"duration": Tf, "joints": [[a, b, k, d, e], ...]}` (six coefficients for a
/// quintic joint). Deserialisation validates the duration and coefficients and recognises the
/// quartic and quintic families again ([`JointPolynomial::recognise`]), so that a loaded
/// trajectory keeps exact zero end velocities; its goal position is then the polynomial's
/// value at `duration` (equal to the original goal up to round-off).
///
/// The fields are public for reading; the constructors guarantee `duration > 0`, finite
/// coefficients and joints built for this duration.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "TrajectoryRepr")]
pub struct Trajectory {
    /// Duration `Tf` (s).
    pub duration: f64,
    /// One polynomial per joint.
    pub joints: Vec<JointPolynomial>,
}

#[derive(Deserialize)]
struct TrajectoryRepr {
    duration: f64,
    joints: Vec<JointPolynomial>,
}

impl TryFrom<TrajectoryRepr> for Trajectory {
    type Error = TrajectoryError;

    fn try_from(r: TrajectoryRepr) -> Result<Self, Self::Error> {
        Self::new(r.duration, r.joints)
    }
}

fn same_len(field: &'static str, expected: usize, found: usize) -> Result<(), TrajectoryError> {
    if expected == found {
        Ok(())
    } else {
        Err(TrajectoryError::LengthMismatch {
            field,
            expected,
            found,
        })
    }
}

impl Trajectory {
    /// A trajectory from arbitrary joint polynomials; general polynomials that are quartic or
    /// quintic family members for this duration are recognised as such.
    ///
    /// # Errors
    /// [`TrajectoryError::InvalidDuration`].
    pub fn new(duration: f64, joints: Vec<JointPolynomial>) -> Result<Self, TrajectoryError> {
        if !(duration.is_finite() && duration > 0.0) {
            return Err(TrajectoryError::InvalidDuration { value: duration });
        }
        let joints = joints.into_iter().map(|j| j.recognise(duration)).collect();
        Ok(Self { duration, joints })
    }

    /// The same motion ending exactly at `goal` (one position per joint), for a trajectory
    /// read back from its coefficients: see [`JointPolynomial::with_end`]. A goal of another
    /// length leaves it unchanged.
    #[must_use]
    pub fn with_goal(self, goal: &[f64]) -> Self {
        if goal.len() != self.joints.len() {
            return self;
        }
        let joints = self
            .joints
            .into_iter()
            .zip(goal)
            .map(|(j, &g)| j.with_end(g))
            .collect();
        Self { joints, ..self }
    }

    fn build(
        q0: &[f64],
        q1: &[f64],
        tf: f64,
        mut joint: impl FnMut(usize, f64, f64) -> Result<JointPolynomial, TrajectoryError>,
    ) -> Result<Self, TrajectoryError> {
        same_len("q1", q0.len(), q1.len())?;
        if !(tf.is_finite() && tf > 0.0) {
            return Err(TrajectoryError::InvalidDuration { value: tf });
        }
        let joints = q0
            .iter()
            .zip(q1)
            .enumerate()
            .map(|(i, (&a, &b))| joint(i, a, b).map_err(|e| e.with_joint(i)))
            .collect::<Result<_, _>>()?;
        Ok(Self {
            duration: tf,
            joints,
        })
    }

    /// The paper's quartic (14)-(18) for every joint, with free parameters `k`.
    ///
    /// # Errors
    /// Length mismatch, non-finite input or coefficient (naming the joint), bad duration.
    pub fn quartic(q0: &[f64], q1: &[f64], k: &[f64], tf: f64) -> Result<Self, TrajectoryError> {
        same_len("k", q0.len(), k.len())?;
        Self::build(q0, q1, tf, |i, a, b| {
            JointPolynomial::quartic(a, b, k[i], tf)
        })
    }

    /// The cubic baseline (`k = 3 Δ / tf^2`) for every joint.
    ///
    /// # Errors
    /// As [`Trajectory::quartic`].
    pub fn cubic(q0: &[f64], q1: &[f64], tf: f64) -> Result<Self, TrajectoryError> {
        Self::build(q0, q1, tf, |_, a, b| JointPolynomial::cubic(a, b, tf))
    }

    /// The quintic minimum-jerk baseline for every joint.
    ///
    /// # Errors
    /// As [`Trajectory::quartic`].
    pub fn quintic(q0: &[f64], q1: &[f64], tf: f64) -> Result<Self, TrajectoryError> {
        Self::build(q0, q1, tf, |_, a, b| JointPolynomial::quintic(a, b, tf))
    }

    /// The member of `family` for every joint: `shape` holds `family.free()` shape
    /// coefficients per joint, joint after joint (see [`PolyFamily`]).
    ///
    /// # Errors
    /// As [`Trajectory::quartic`].
    pub fn member(
        family: &PolyFamily,
        q0: &[f64],
        q1: &[f64],
        shape: &[f64],
        tf: f64,
    ) -> Result<Self, TrajectoryError> {
        let m = family.free();
        same_len("shape", q0.len() * m, shape.len())?;
        Self::build(q0, q1, tf, |i, a, b| {
            family
                .member(a, b, tf, &shape[i * m..(i + 1) * m])
                .map(JointPolynomial::from_anchored)
        })
    }

    /// Number of joints.
    #[must_use]
    pub fn dof(&self) -> usize {
        self.joints.len()
    }

    fn check_out(&self, field: &'static str, out: &[f64]) -> Result<(), TrajectoryError> {
        same_len(field, self.joints.len(), out.len())
    }

    /// Positions, velocities and accelerations of all joints at time `t`, written into the
    /// slices (no allocation).
    ///
    /// For `t` in `[0, duration]` this is the polynomial (one-sided values at the ends: the
    /// quartic's acceleration jumps from 0 to `2k` at `t = 0`). Before the start and after the
    /// end the robot rests: `(q(0), 0, 0)` for `t < 0`, `(q(Tf), 0, 0)` for `t > Tf`. A NaN `t`
    /// gives NaN.
    ///
    /// # Errors
    /// [`TrajectoryError::LengthMismatch`] if a slice's length differs from [`Self::dof`].
    pub fn eval(
        &self,
        t: f64,
        q: &mut [f64],
        qd: &mut [f64],
        qdd: &mut [f64],
    ) -> Result<(), TrajectoryError> {
        self.check_out("q", q)?;
        self.check_out("qd", qd)?;
        self.check_out("qdd", qdd)?;
        let rest = if t < 0.0 {
            Some(0.0)
        } else if t > self.duration {
            Some(self.duration)
        } else {
            None
        };
        let outs = q.iter_mut().zip(qd.iter_mut()).zip(qdd.iter_mut());
        for (j, ((q, qd), qdd)) in self.joints.iter().zip(outs) {
            (*q, *qd, *qdd) = match rest {
                Some(at) => (j.position(at), 0.0, 0.0),
                None => j.eval(t),
            };
        }
        Ok(())
    }

    /// Jerks of all joints at `t` (zero outside `[0, duration]`).
    ///
    /// # Errors
    /// [`TrajectoryError::LengthMismatch`].
    pub fn eval_jerk(&self, t: f64, jerk: &mut [f64]) -> Result<(), TrajectoryError> {
        self.check_out("jerk", jerk)?;
        let inside = (0.0..=self.duration).contains(&t) || t.is_nan();
        for (out, j) in jerk.iter_mut().zip(&self.joints) {
            *out = if inside { j.jerk(t) } else { 0.0 };
        }
        Ok(())
    }

    /// Exact extrema of every joint's position, velocity and acceleration over the motion.
    #[must_use]
    pub fn extrema(&self) -> Vec<MotionExtrema> {
        self.joints
            .iter()
            .map(|j| j.extrema(self.duration))
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn constructors_validate_and_name_the_joint() {
        let q0 = [0.0, 1.0, -1.0];
        let q1 = [1.0, 1.0, 0.5];
        assert_eq!(Trajectory::cubic(&q0, &q1, 2.0).unwrap().dof(), 3);
        assert!(matches!(
            Trajectory::quartic(&q0, &q1, &[0.0, 0.0], 2.0),
            Err(TrajectoryError::LengthMismatch {
                field: "k",
                expected: 3,
                found: 2
            })
        ));
        assert!(matches!(
            Trajectory::quintic(&q0, &q1[..2], 2.0),
            Err(TrajectoryError::LengthMismatch { field: "q1", .. })
        ));
        assert!(matches!(
            Trajectory::quartic(&q0, &q1, &[0.0, f64::NAN, 0.0], 2.0),
            Err(TrajectoryError::NonFinite {
                joint: 1,
                field: "k",
                ..
            })
        ));
        assert!(matches!(
            Trajectory::quintic(&q0, &[1.0, 1.0, f64::INFINITY], 2.0),
            Err(TrajectoryError::NonFinite {
                joint: 2,
                field: "q1",
                ..
            })
        ));
        assert!(matches!(
            Trajectory::cubic(&q0, &q1, f64::NAN),
            Err(TrajectoryError::InvalidDuration { .. })
        ));
        let e = Trajectory::cubic(&q0, &q1, -1.0).unwrap_err();
        assert!(e.to_string().contains("duration"));
    }

    #[test]
    fn eval_writes_slices_with_exact_ends_and_rests_outside() {
        let q0 = [0.1, -0.7, 2.0];
        let q1 = [1.3, 0.4, 2.0];
        let tf = 1.7;
        for traj in [
            Trajectory::quartic(&q0, &q1, &[0.2, -1.0, 0.5], tf).unwrap(),
            Trajectory::cubic(&q0, &q1, tf).unwrap(),
            Trajectory::quintic(&q0, &q1, tf).unwrap(),
        ] {
            let (mut q, mut qd, mut qdd) = ([0.0; 3], [0.0; 3], [0.0; 3]);
            traj.eval(0.0, &mut q, &mut qd, &mut qdd).unwrap();
            assert_eq!(q, q0);
            assert!(qd.iter().all(|&v| v == 0.0 && v.is_sign_positive()));
            traj.eval(tf, &mut q, &mut qd, &mut qdd).unwrap();
            assert_eq!(q, q1);
            assert!(qd.iter().all(|&v| v == 0.0 && v.is_sign_positive()));
            traj.eval(-1.0, &mut q, &mut qd, &mut qdd).unwrap();
            assert_eq!((q, qd, qdd), (q0, [0.0; 3], [0.0; 3]));
            traj.eval(tf + 1.0, &mut q, &mut qd, &mut qdd).unwrap();
            assert_eq!((q, qd, qdd), (q1, [0.0; 3], [0.0; 3]));
            traj.eval(0.3, &mut q, &mut qd, &mut qdd).unwrap();
            for i in 0..3 {
                assert_eq!((q[i], qd[i], qdd[i]), traj.joints[i].eval(0.3), "joint {i}");
            }
            let mut j = [0.0; 3];
            traj.eval_jerk(0.3, &mut j).unwrap();
            assert_eq!(j[0], traj.joints[0].jerk(0.3));
            assert!(matches!(
                traj.eval(0.3, &mut q, &mut [0.0; 2], &mut qdd),
                Err(TrajectoryError::LengthMismatch { field: "qd", .. })
            ));
            assert_eq!(traj.extrema().len(), 3);
        }
    }

    #[test]
    fn serde_round_trip_keeps_exact_end_velocities() {
        let q0 = [0.1, -0.7, 2.0];
        let q1 = [1.3, 0.4, 2.0];
        let tf = 1.7;
        for traj in [
            Trajectory::quartic(&q0, &q1, &[0.2, -1.0, 0.5], tf).unwrap(),
            Trajectory::quintic(&q0, &q1, tf).unwrap(),
        ] {
            let json = serde_json::to_string(&traj).unwrap();
            let back: Trajectory = serde_json::from_str(&json).unwrap();
            assert_eq!(back.duration, tf);
            for (a, b) in traj.joints.iter().zip(&back.joints) {
                // serde_json without `float_roundtrip` may parse 1 ulp off.
                for (x, y) in a.coefficients().iter().zip(b.coefficients()) {
                    assert!((x - y).abs() <= 2.0 * f64::EPSILON * x.abs());
                }
                assert_ne!(b.family(), Family::General);
                assert_eq!(b.velocity(0.0), 0.0);
                assert_eq!(b.velocity(tf), 0.0);
                assert!((b.position(tf) - a.position(tf)).abs() < 1e-14);
            }
        }
        let quartic =
            serde_json::to_value(Trajectory::quartic(&[0.0], &[1.0], &[0.5], 1.0).unwrap())
                .unwrap();
        assert_eq!(quartic["joints"][0].as_array().unwrap().len(), 5);
        assert!(serde_json::from_str::<Trajectory>(r#"{"duration": -1, "joints": []}"#).is_err());
        assert!(serde_json::from_str::<Trajectory>(r#"{"duration": 1, "joints": [[]]}"#).is_err());
    }

    #[test]
    fn breaks_are_where_a_velocity_changes_sign() {
        let q0 = [0.0, 0.2, -0.3, 0.4];
        let q1 = [1.2, 1.0, 0.2, 0.4];
        let tf = 3.0;
        // Large k overshoots (qd changes sign once inside); the last joint does not move.
        let k = [8.0 * 1.2 / 9.0, 0.0, -4.0 * 0.5 / 9.0, 0.0];
        let traj = Trajectory::quartic(&q0, &q1, &k, tf).unwrap();
        let breaks = Motion::breaks(&traj);
        assert!(breaks.windows(2).all(|w| w[0] < w[1]));
        // Count the sign changes of each joint's velocity on a dense grid.
        let mut changes = 0;
        let (mut q, mut qd, mut qdd) = (vec![0.0; 4], vec![0.0; 4], vec![0.0; 4]);
        let mut last = [0.0f64; 4];
        for s in 1..10_000 {
            traj.eval(tf * s as f64 / 10_000.0, &mut q, &mut qd, &mut qdd)
                .unwrap();
            for i in 0..4 {
                if qd[i] * last[i] < 0.0 {
                    changes += 1;
                }
                if qd[i] != 0.0 {
                    last[i] = qd[i];
                }
            }
        }
        assert!(changes >= 2, "the test move reverses {changes} times");
        assert_eq!(breaks.len(), changes);
        for &t in &breaks {
            assert!(t > 0.0 && t < tf);
            traj.eval(t, &mut q, &mut qd, &mut qdd).unwrap();
            assert!(qd.iter().any(|v| v.abs() < 1e-12), "{t}: {qd:?}");
        }
        // A cubic is monotone: no breaks.
        assert!(Motion::breaks(&Trajectory::cubic(&q0, &q1, tf).unwrap()).is_empty());
    }
}
