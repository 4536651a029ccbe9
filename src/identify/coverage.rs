//! The domain of validity of an identified model: where its training data lies.
//!
//! An identified model is only evidence where it has seen data. [`Coverage`] records, for the
//! training set a model was fitted on:
//!
//! * per joint, the ranges `[min, max]` of `q` (rad), `qd` (rad/s) and `qdd` (rad/s^2);
//! * a cheap distance-to-data measure on `(q, qd)` (the inputs the networks are nonlinear in;
//!   the models are linear in `qdd`): up to [`CENTRES`] training states chosen by farthest-point
//!   sampling, and the covering radius (every training state lies within it of a centre).
//!
//! Distances are dimensionless: each input is divided by its scale ([`Coverage::scale`]): the
//! joint's half position range for `q`, its velocity rating for `qd` (or the data's largest
//! |qd|) and its acceleration rating for `qdd` (or the data's largest |qdd|). So `0.1` is a
//! tenth of a joint's half-range (or rating).
//!
//! [`Coverage::check`] gives, for a state, how far beyond the covered region it is:
//! `distance = max(0, d_nearest - radius)` (0 for every training state) and `box_excess`, the
//! largest amount by which an input leaves its `[min, max]` range (0 inside every range).

use serde::{Deserialize, Serialize};

use super::rbf::farthest_point_order;
use super::{IdentifyError, Samples};
use crate::dynamics::StateBatch;
use crate::robot::{MAX_JOINTS, Robot};

/// Most centres of the distance measure.
pub const CENTRES: usize = 128;

/// The training data's coverage, as stored in the model document.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Coverage {
    /// Samples the coverage was measured on.
    pub samples: usize,
    /// Per joint `[min, max]` of `q`, rad.
    pub q: Vec<[f64; 2]>,
    /// Per joint `[min, max]` of `qd`, rad/s.
    pub qd: Vec<[f64; 2]>,
    /// Per joint `[min, max]` of `qdd`, rad/s^2.
    pub qdd: Vec<[f64; 2]>,
    /// Scales of the `3 n` inputs `[q, qd, qdd]` distances are measured in (rad, rad/s, rad/s^2).
    pub scale: Vec<f64>,
    /// Centres of the distance measure: scaled `(q, qd)` training states, `k x 2n` row-major.
    pub centres: Vec<f64>,
    /// Covering radius of the centres over the scaled training states (dimensionless).
    pub radius: f64,
}

/// Where a state lies relative to a [`Coverage`].
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct CoverageCheck {
    /// `max(0, d_nearest - radius)` on scaled `(q, qd)`: 0 near the data.
    pub distance: f64,
    /// Largest excess of a scaled input beyond its `[min, max]` range (0 inside every range).
    pub box_excess: f64,
    /// The input that leaves its range the most, e.g. `qd3` (joints from 1), if any.
    pub worst_input: Option<String>,
    /// `distance > 0 || box_excess > 0`.
    pub outside: bool,
}

fn bad(reason: String) -> IdentifyError {
    IdentifyError::Invalid(format!("coverage: {reason}"))
}

impl Coverage {
    /// The coverage of `samples` with the input scales of `robot` (see the module docs).
    pub fn of_robot(robot: &Robot, samples: &Samples<'_>) -> Result<Self, IdentifyError> {
        let n = robot.dof();
        samples.check_dof(n)?;
        let mut scale = Vec::with_capacity(3 * n);
        let data_max = |f: fn(&Samples<'_>, usize, usize) -> f64, j: usize| {
            (0..samples.len())
                .map(|s| f(samples, s, j).abs())
                .fold(0.0f64, f64::max)
        };
        for j in robot.joints() {
            scale.push(0.5 * (j.limits.q_max - j.limits.q_min));
        }
        for (i, j) in robot.joints().iter().enumerate() {
            scale.push(
                j.limits
                    .qd_max
                    .unwrap_or_else(|| data_max(|s, k, j| s.row(k).1[j], i)),
            );
        }
        for (i, j) in robot.joints().iter().enumerate() {
            scale.push(
                j.limits
                    .qdd_max
                    .unwrap_or_else(|| data_max(|s, k, j| s.row(k).2[j], i)),
            );
        }
        Self::new(samples, scale)
    }

    /// The coverage of `samples` measured with the `3 n` input scales `scale` (each finite and
    /// positive; a zero scale is replaced by 1).
    pub fn new(samples: &Samples<'_>, scale: Vec<f64>) -> Result<Self, IdentifyError> {
        let n = samples.dof();
        let len = samples.len();
        if len == 0 {
            return Err(bad("no samples".into()));
        }
        if scale.len() != 3 * n {
            return Err(bad(format!("{} scales for {n} joints", scale.len())));
        }
        let scale: Vec<f64> = scale
            .into_iter()
            .map(|s| if s.is_finite() && s > 0.0 { s } else { 1.0 })
            .collect();
        let mut q = vec![[f64::INFINITY, f64::NEG_INFINITY]; n];
        let mut qd = q.clone();
        let mut qdd = q.clone();
        let mut points = Vec::with_capacity(len * 2 * n);
        for s in 0..len {
            let (qs, qds, qdds, _) = samples.row(s);
            for j in 0..n {
                for (range, v) in [
                    (&mut q[j], qs[j]),
                    (&mut qd[j], qds[j]),
                    (&mut qdd[j], qdds[j]),
                ] {
                    if !v.is_finite() {
                        return Err(bad(format!("sample {s} has a non-finite state")));
                    }
                    range[0] = range[0].min(v);
                    range[1] = range[1].max(v);
                }
            }
            points.extend((0..n).map(|j| qs[j] / scale[j]));
            points.extend((0..n).map(|j| qds[j] / scale[n + j]));
        }
        let (order, radii) = farthest_point_order(&points, 2 * n, CENTRES);
        let radius = radii.last().copied().unwrap_or(0.0);
        let centres = order
            .iter()
            .flat_map(|&i| points[i * 2 * n..(i + 1) * 2 * n].iter().copied())
            .collect();
        Ok(Self {
            samples: len,
            q,
            qd,
            qdd,
            scale,
            centres,
            radius,
        })
    }

    /// Number of joints.
    pub fn dof(&self) -> usize {
        self.q.len()
    }

    /// Checks a stored coverage against `dof` joints.
    pub fn validate(&self, dof: usize) -> Result<(), IdentifyError> {
        let ranges_ok = [&self.q, &self.qd, &self.qdd].iter().all(|r| {
            r.len() == dof
                && r.iter()
                    .all(|[a, b]| a.is_finite() && b.is_finite() && a <= b)
        });
        if !ranges_ok {
            return Err(bad(format!(
                "q, qd and qdd must each hold {dof} finite ranges [min, max]"
            )));
        }
        if self.scale.len() != 3 * dof || self.scale.iter().any(|s| !(s.is_finite() && *s > 0.0)) {
            return Err(bad(format!("scale must hold {} positive numbers", 3 * dof)));
        }
        if self.centres.is_empty()
            || !self.centres.len().is_multiple_of(2 * dof)
            || self.centres.iter().any(|c| !c.is_finite())
        {
            return Err(bad(format!(
                "centres must be a non-empty list of finite rows of {}",
                2 * dof
            )));
        }
        if !(self.radius.is_finite() && self.radius >= 0.0) {
            return Err(bad("radius must be finite and non-negative".into()));
        }
        Ok(())
    }

    /// The distance of the state `(q, qd)` beyond the covered region (dimensionless, 0 within
    /// the covering radius of a centre). Slices of the wrong length give infinity.
    pub fn distance(&self, q: &[f64], qd: &[f64]) -> f64 {
        let n = self.dof();
        if q.len() != n || qd.len() != n {
            return f64::INFINITY;
        }
        let mut best = f64::INFINITY;
        for c in self.centres.chunks_exact(2 * n) {
            let mut d2 = 0.0;
            for j in 0..n {
                let a = q[j] / self.scale[j] - c[j];
                let b = qd[j] / self.scale[n + j] - c[n + j];
                d2 += a * a + b * b;
            }
            best = best.min(d2);
        }
        self.beyond(best)
    }

    /// [`distance`](Self::distance) of every state of `states` into `out` (one per state), to
    /// the bit: each state's scaled inputs are those `distance` computes, and its squared
    /// distance to each centre is summed in the same order, only many states at once (the
    /// states of a block in the vector lanes), so that a batch costs a fraction of the states
    /// one by one. States of another joint count get infinity, as in `distance`.
    ///
    /// # Panics
    ///
    /// If `out` holds fewer values than `states` (a caller's bug).
    pub fn distances(&self, states: &StateBatch<'_>, out: &mut [f64]) {
        let (n, len) = (self.dof(), states.len());
        let out = &mut out[..len];
        if states.dof() != n || n > MAX_JOINTS {
            out.fill(f64::INFINITY);
            return;
        }
        let mut x = [0.0; 2 * MAX_JOINTS * BLOCK];
        let mut s0 = 0;
        while s0 < len {
            let s = BLOCK.min(len - s0);
            for j in 0..n {
                let [q, qd, _] = states.joint(j, s0, s);
                let (xq, xv) = (j * BLOCK, (n + j) * BLOCK);
                for (k, (q, qd)) in q.iter().zip(qd).enumerate() {
                    x[xq + k] = q / self.scale[j];
                    x[xv + k] = qd / self.scale[n + j];
                }
                // Padding lanes: finite and never read back.
                x[xq + s..xq + BLOCK].fill(0.0);
                x[xv + s..xv + BLOCK].fill(0.0);
            }
            let mut best = [f64::INFINITY; BLOCK];
            nearest(&self.centres, n, &x, &mut best);
            for (o, b) in out[s0..s0 + s].iter_mut().zip(&best) {
                *o = self.beyond(*b);
            }
            s0 += s;
        }
    }

    /// `max(0, sqrt(d2) - radius)` of the least squared distance `d2`, infinity if NaN.
    fn beyond(&self, d2: f64) -> f64 {
        let d = d2.sqrt() - self.radius;
        if d.is_nan() {
            f64::INFINITY
        } else {
            d.max(0.0)
        }
    }

    /// Where `(q, qd, qdd)` lies relative to the coverage.
    pub fn check(&self, q: &[f64], qd: &[f64], qdd: &[f64]) -> CoverageCheck {
        let n = self.dof();
        let distance = self.distance(q, qd);
        let mut box_excess = 0.0f64;
        let mut worst_input = None;
        if q.len() == n && qd.len() == n && qdd.len() == n {
            for (k, (name, ranges, values)) in [
                ("q", &self.q, q),
                ("qd", &self.qd, qd),
                ("qdd", &self.qdd, qdd),
            ]
            .into_iter()
            .enumerate()
            {
                for j in 0..n {
                    let [lo, hi] = ranges[j];
                    let v = values[j];
                    let excess = if v.is_nan() {
                        f64::INFINITY
                    } else {
                        (lo - v).max(v - hi).max(0.0) / self.scale[k * n + j]
                    };
                    if excess > box_excess {
                        box_excess = excess;
                        worst_input = Some(format!("{name}{}", j + 1));
                    }
                }
            }
        } else {
            box_excess = f64::INFINITY;
        }
        CoverageCheck {
            distance,
            box_excess,
            worst_input,
            outside: distance > 0.0 || box_excess > 0.0,
        }
    }

    /// The fraction in `[0, 1]` of each joint's position range (from `q_min`, `q_max`) that
    /// the data spans.
    pub fn q_span_fraction(&self, q_min: &[f64], q_max: &[f64]) -> Vec<f64> {
        self.q
            .iter()
            .zip(q_min.iter().zip(q_max))
            .map(|([a, b], (lo, hi))| {
                if hi > lo {
                    ((b - a) / (hi - lo)).clamp(0.0, 1.0)
                } else {
                    0.0
                }
            })
            .collect()
    }
}

/// States per block of [`Coverage::distances`].
const BLOCK: usize = 32;

/// The least squared distance of each of a block's [`BLOCK`] states (scaled inputs `x`,
/// `2 n x BLOCK`, input-major) to the `centres` (`k x 2n` row-major) into `best`, each state's
/// sum in the order of [`Coverage::distance`]. With AVX when the CPU has it (the same
/// operations, four lanes; nothing is fused).
fn nearest(centres: &[f64], n: usize, x: &[f64; 2 * MAX_JOINTS * BLOCK], best: &mut [f64; BLOCK]) {
    #[inline(always)]
    fn body(centres: &[f64], n: usize, x: &[f64; 2 * MAX_JOINTS * BLOCK], best: &mut [f64; BLOCK]) {
        for c in centres.chunks_exact(2 * n) {
            let mut d2 = [0.0; BLOCK];
            for j in 0..n {
                let (cq, cv) = (c[j], c[n + j]);
                let xq = &x[j * BLOCK..(j + 1) * BLOCK];
                let xv = &x[(n + j) * BLOCK..(n + j + 1) * BLOCK];
                for ((d, q), v) in d2.iter_mut().zip(xq).zip(xv) {
                    let (a, b) = (q - cq, v - cv);
                    *d += a * a + b * b;
                }
            }
            for (b, d) in best.iter_mut().zip(&d2) {
                *b = b.min(*d);
            }
        }
    }
    #[cfg(target_arch = "x86_64")]
    {
        #[target_feature(enable = "avx")]
        unsafe fn avx(
            centres: &[f64],
            n: usize,
            x: &[f64; 2 * MAX_JOINTS * BLOCK],
            best: &mut [f64; BLOCK],
        ) {
            body(centres, n, x, best);
        }
        if std::arch::is_x86_feature_detected!("avx") {
            // SAFETY: the CPU supports AVX, checked just above.
            unsafe { avx(centres, n, x, best) };
            return;
        }
    }
    body(centres, n, x, best);
}

impl crate::dynamics::Domain for Coverage {
    fn distance(&self, q: &[f64], qd: &[f64]) -> f64 {
        Coverage::distance(self, q, qd)
    }

    fn distances(&self, states: &StateBatch<'_>, out: &mut [f64]) {
        Coverage::distances(self, states, out);
    }

    fn ranges(&self) -> Option<crate::dynamics::DomainRanges<'_>> {
        Some(crate::dynamics::DomainRanges {
            q: &self.q,
            qd: &self.qd,
            qdd: &self.qdd,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::identify::SampleSet;

    fn line(count: usize) -> SampleSet {
        // Two joints moving along a segment of q1, q2 = 0.
        let mut set = SampleSet {
            dof: 2,
            ..SampleSet::default()
        };
        for k in 0..count {
            let x = k as f64 / (count - 1) as f64;
            set.q.extend([x, 0.0]);
            set.qd.extend([0.5, 0.0]);
            set.qdd.extend([0.0, 0.1 * x]);
            set.tau.extend([0.0, 0.0]);
        }
        set
    }

    #[test]
    fn training_states_are_inside_and_far_states_are_outside() {
        let set = line(300);
        let cov = Coverage::new(&set.view(), vec![1.0; 6]).unwrap();
        cov.validate(2).unwrap();
        for s in 0..set.len() {
            let (q, qd, qdd, _) = set.view().row(s);
            let c = cov.check(q, qd, qdd);
            assert_eq!(c.distance, 0.0);
            assert_eq!(c.box_excess, 0.0);
            assert!(!c.outside);
        }
        // Off the segment by 0.5 in q2: outside by about 0.5 less the covering radius.
        let c = cov.check(&[0.5, 0.5], &[0.5, 0.0], &[0.0, 0.0]);
        assert!(c.outside);
        assert!(c.distance > 0.4 && c.distance <= 0.5, "{}", c.distance);
        assert!((c.box_excess - 0.5).abs() < 1e-12);
        assert_eq!(c.worst_input.as_deref(), Some("q2"));
        // A larger acceleration than recorded leaves the box but not the (q, qd) distance.
        let c = cov.check(&[0.5, 0.0], &[0.5, 0.0], &[0.0, 0.3]);
        assert_eq!(c.distance, 0.0);
        assert!((c.box_excess - 0.2).abs() < 1e-12);
        assert_eq!(c.worst_input.as_deref(), Some("qdd2"));
        // NaN and wrong lengths are never inside.
        assert!(
            cov.check(&[f64::NAN, 0.0], &[0.5, 0.0], &[0.0, 0.0])
                .outside
        );
        assert!(cov.check(&[0.5], &[0.5], &[0.0]).outside);
    }

    #[test]
    fn a_batch_of_distances_is_each_distance_to_the_bit() {
        let set = line(300);
        let cov = Coverage::new(&set.view(), vec![1.0; 6]).unwrap();
        // 77 states (two full blocks and a part): on the data, near it, far from it, one NaN.
        let len = 77;
        let (mut q, mut qd) = (vec![0.0; 2 * len], vec![0.0; 2 * len]);
        for s in 0..len {
            let x = (s % 40) as f64 / 39.0;
            q[s] = x;
            q[len + s] = if s % 3 == 0 { 0.0 } else { 0.4 * x * x };
            qd[s] = if s % 2 == 0 { 0.5 } else { 0.5 - x };
            qd[len + s] = if s % 5 == 0 { 0.0 } else { -0.1 * x };
        }
        q[len + 11] = f64::NAN;
        let qdd = vec![0.0; 2 * len];
        let states = StateBatch::new(2, len, &q, &qd, &qdd);
        let mut out = vec![-1.0; len];
        cov.distances(&states, &mut out);
        let (mut inside, mut outside) = (0, 0);
        for s in 0..len {
            let one = cov.distance(&[q[s], q[len + s]], &[qd[s], qd[len + s]]);
            assert_eq!(
                out[s].to_bits(),
                one.to_bits(),
                "state {s}: {} vs {one}",
                out[s]
            );
            if one == 0.0 {
                inside += 1;
            } else if one.is_finite() {
                outside += 1;
            }
        }
        assert!(
            inside > 5 && outside > 5,
            "{inside} inside, {outside} outside"
        );
        assert_eq!(out[11], f64::INFINITY);
        // States of another joint count are never inside, as one by one.
        let states = StateBatch::new(1, len, &q, &qd, &qdd);
        cov.distances(&states, &mut out);
        assert!(out.iter().all(|d| *d == f64::INFINITY));
    }

    #[test]
    fn a_stored_coverage_round_trips_and_bad_ones_are_rejected() {
        let cov = Coverage::new(&line(50).view(), vec![2.0; 6]).unwrap();
        let text = serde_json::to_string(&cov).unwrap();
        let back: Coverage = serde_json::from_str(&text).unwrap();
        assert_eq!(back, cov);
        assert!(back.validate(3).is_err());
        let mut broken = cov.clone();
        broken.scale[0] = -1.0;
        assert!(broken.validate(2).is_err());
        let mut broken = cov;
        broken.centres.pop();
        assert!(broken.validate(2).is_err());
    }
}
