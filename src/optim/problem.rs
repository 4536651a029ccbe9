//! What is minimised: validated box [`Bounds`] and the [`Objective`] trait with its bulk
//! (population) evaluation.

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::OptimError;

/// Validated box bounds `lower[j] < upper[j]`, all finite, with a finite width.
///
/// Once a `Bounds` exists it is valid (deserialisation validates too).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "BoundsSpec", into = "BoundsSpec")]
pub struct Bounds {
    lower: Vec<f64>,
    upper: Vec<f64>,
}

/// Unvalidated serialised form of [`Bounds`].
#[derive(Serialize, Deserialize)]
struct BoundsSpec {
    lower: Vec<f64>,
    upper: Vec<f64>,
}

impl TryFrom<BoundsSpec> for Bounds {
    type Error = OptimError;
    fn try_from(spec: BoundsSpec) -> Result<Self, Self::Error> {
        Bounds::new(spec.lower, spec.upper)
    }
}

impl From<Bounds> for BoundsSpec {
    fn from(b: Bounds) -> Self {
        BoundsSpec {
            lower: b.lower,
            upper: b.upper,
        }
    }
}

impl Bounds {
    /// Checks and builds the bounds: same non-zero length, every value finite, `lower < upper`
    /// and `upper - lower` finite (so positions can be mapped into the box without overflow).
    pub fn new(lower: Vec<f64>, upper: Vec<f64>) -> Result<Self, OptimError> {
        if lower.len() != upper.len() {
            return Err(OptimError::BoundsLength {
                lower: lower.len(),
                upper: upper.len(),
            });
        }
        if lower.is_empty() {
            return Err(OptimError::EmptyBounds);
        }
        for (index, (&lo, &hi)) in lower.iter().zip(&upper).enumerate() {
            let reason = if !lo.is_finite() || !hi.is_finite() {
                Some("bounds must be finite")
            } else if lo >= hi {
                Some("the lower bound must be below the upper bound")
            } else if !(hi - lo).is_finite() {
                Some("the interval width overflows")
            } else {
                None
            };
            if let Some(reason) = reason {
                return Err(OptimError::InvalidBound {
                    index,
                    lower: lo,
                    upper: hi,
                    reason,
                });
            }
        }
        Ok(Bounds { lower, upper })
    }

    /// The same interval `[lower, upper]` for each of `dim` variables.
    pub fn uniform(dim: usize, lower: f64, upper: f64) -> Result<Self, OptimError> {
        Bounds::new(vec![lower; dim], vec![upper; dim])
    }

    /// Number of variables.
    pub fn dim(&self) -> usize {
        self.lower.len()
    }

    /// Lower bounds.
    pub fn lower(&self) -> &[f64] {
        &self.lower
    }

    /// Upper bounds.
    pub fn upper(&self) -> &[f64] {
        &self.upper
    }

    /// Whether `x` has the right length and lies inside the closed box.
    pub fn contains(&self, x: &[f64]) -> bool {
        x.len() == self.dim()
            && x.iter()
                .zip(self.lower.iter().zip(&self.upper))
                .all(|(&v, (&lo, &hi))| v >= lo && v <= hi)
    }

    /// Clips every row of a flat, row-major population (rows of `dim`) into the box. A NaN
    /// coordinate (possible only from a degenerate random draw) is replaced by the box centre.
    pub fn clip_rows(&self, xs: &mut [f64]) {
        let d = self.dim();
        for row in xs.chunks_mut(d) {
            for (v, (&lo, &hi)) in row.iter_mut().zip(self.lower.iter().zip(&self.upper)) {
                *v = clip(*v, lo, hi);
            }
        }
    }
}

/// `x` clamped into `[lo, hi]`; NaN maps to the centre of the interval.
#[inline]
pub(crate) fn clip(x: f64, lo: f64, hi: f64) -> f64 {
    if x.is_nan() {
        lo + 0.5 * (hi - lo)
    } else {
        x.clamp(lo, hi)
    }
}

/// A function to minimise over a box.
///
/// Non-finite values (NaN, +-infinity) are legal results: the optimisers treat them as
/// `+infinity`, the worst possible value, so they never become the best.
pub trait Objective: Sync {
    /// Number of variables.
    fn dim(&self) -> usize;

    /// Value at one point `x` (`x.len() == self.dim()`).
    fn value(&self, x: &[f64]) -> f64;

    /// Values of a whole population in one call: `xs` is flat and row-major (`out.len()` rows
    /// of `dim()`), `out[i]` receives the value of row `i`.
    ///
    /// The default evaluates rows in parallel with rayon. Override it to batch the work (the
    /// planner does) or to evaluate sequentially when one value costs less than a task switch.
    /// The result must not depend on the number of threads.
    fn values(&self, xs: &[f64], out: &mut [f64]) {
        let dim = self.dim();
        if dim == 0 {
            let v = self.value(&[]);
            out.fill(v);
            return;
        }
        xs.par_chunks(dim)
            .zip(out.par_iter_mut())
            .for_each(|(x, o)| *o = self.value(x));
    }

    /// The forward-difference gradient at `x`, whose value is `fx`, written into `g`:
    /// `g[i] = (f(x + h[i] e_i) - fx) / h[i]` (every slice of length [`dim`](Self::dim)).
    /// Returns what it cost, in evaluations of the whole objective.
    ///
    /// The default evaluates the `dim` perturbed points in one batch of
    /// [`values`](Self::values) ([`forward_differences`]). The planner's objectives override
    /// it where they know more: a work cycle evaluates each segment only at the perturbations
    /// of its own coordinates, and a coordinate that moves the motion linearly at a fixed
    /// duration is differentiated by the chain rule through the states at the quadrature
    /// nodes (differences in state space). The result must be forward-difference quotients up
    /// to their truncation error (steps of the same relative size).
    fn forward_gradient(&self, x: &[f64], fx: f64, h: &[f64], g: &mut [f64]) -> u64 {
        forward_differences(self, x, fx, h, g)
    }
}

/// [`Objective::forward_gradient`]'s default: the `dim` perturbed points in one batch of
/// [`Objective::values`]. For overrides that fall back to it.
pub fn forward_differences<O: Objective + ?Sized>(
    objective: &O,
    x: &[f64],
    fx: f64,
    h: &[f64],
    g: &mut [f64],
) -> u64 {
    let dim = x.len();
    let mut rows = vec![0.0; dim * dim];
    for (i, row) in rows.chunks_exact_mut(dim).enumerate() {
        row.copy_from_slice(x);
        row[i] += h[i];
    }
    let mut vals = vec![0.0; dim];
    objective.values(&rows, &mut vals);
    for ((gi, v), hi) in g.iter_mut().zip(&vals).zip(h) {
        *gi = (v - fx) / hi;
    }
    dim as u64
}

impl<T: Objective + ?Sized> Objective for &T {
    fn dim(&self) -> usize {
        (**self).dim()
    }
    fn value(&self, x: &[f64]) -> f64 {
        (**self).value(x)
    }
    fn values(&self, xs: &[f64], out: &mut [f64]) {
        (**self).values(xs, out)
    }
    fn forward_gradient(&self, x: &[f64], fx: f64, h: &[f64], g: &mut [f64]) -> u64 {
        (**self).forward_gradient(x, fx, h, g)
    }
}

/// Central differences of `objective` at `x` (step `rel * (1 + |x_j|)`), the reference the
/// planner's gradient tests compare with, and `gradient`'s largest deviation from them
/// relative to their largest entry (returned second).
#[cfg(test)]
pub(crate) fn central_differences<O: Objective + ?Sized>(
    objective: &O,
    x: &[f64],
    rel: f64,
) -> (Vec<f64>, f64) {
    let central: Vec<f64> = (0..x.len())
        .map(|j| {
            let step = rel * (1.0 + x[j].abs());
            let (mut a, mut b) = (x.to_vec(), x.to_vec());
            a[j] += step;
            b[j] -= step;
            (objective.value(&a) - objective.value(&b)) / (2.0 * step)
        })
        .collect();
    let scale = central.iter().fold(0.0f64, |m, g| m.max(g.abs()));
    (central, scale)
}

/// `gradient`'s largest deviation from `reference`, relative to `scale`.
#[cfg(test)]
pub(crate) fn gradient_error(gradient: &[f64], reference: &[f64], scale: f64) -> f64 {
    gradient
        .iter()
        .zip(reference)
        .fold(0.0f64, |m, (a, b)| m.max((a - b).abs()))
        / scale
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bounds_validation() {
        assert!(Bounds::new(vec![0.0, -1.0], vec![1.0, 1.0]).is_ok());
        assert_eq!(
            Bounds::new(vec![0.0], vec![1.0, 2.0]),
            Err(OptimError::BoundsLength { lower: 1, upper: 2 })
        );
        assert_eq!(Bounds::new(vec![], vec![]), Err(OptimError::EmptyBounds));
        assert!(matches!(
            Bounds::new(vec![0.0, 1.0], vec![1.0, 1.0]),
            Err(OptimError::InvalidBound { index: 1, .. })
        ));
        assert!(Bounds::new(vec![f64::NAN], vec![1.0]).is_err());
        assert!(Bounds::new(vec![0.0], vec![f64::INFINITY]).is_err());
        assert!(Bounds::new(vec![-f64::MAX], vec![f64::MAX]).is_err());
        let b = Bounds::uniform(3, -2.0, 2.0).unwrap();
        assert_eq!(b.dim(), 3);
        assert!(b.contains(&[0.0, 2.0, -2.0]));
        assert!(!b.contains(&[0.0, 2.1, -2.0]));
        assert!(!b.contains(&[0.0, 2.0]));
    }

    #[test]
    fn bounds_clip_and_serde() {
        let b = Bounds::new(vec![0.0, -1.0], vec![1.0, 1.0]).unwrap();
        let mut xs = [2.0, -3.0, f64::NAN, 0.5];
        b.clip_rows(&mut xs);
        assert_eq!(xs, [1.0, -1.0, 0.5, 0.5]);
        let json = serde_json::to_string(&b).unwrap();
        let back: Bounds = serde_json::from_str(&json).unwrap();
        assert_eq!(back, b);
        assert!(serde_json::from_str::<Bounds>(r#"{"lower":[1.0],"upper":[0.0]}"#).is_err());
    }
}
