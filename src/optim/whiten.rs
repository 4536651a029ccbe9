//! Search coordinates in which a quadratic form is the Euclidean norm.
//!
//! A gradient search over coordinates `x` whose effects overlap (neighbouring Bernstein
//! coefficients of a trajectory's shape, say) walks long narrow valleys along their
//! differences: a quasi-Newton method starts from a multiple of the identity as its curvature
//! and needs many iterations to learn the coupling. Given a symmetric positive-definite Gram
//! matrix `G` of the coordinates' effects (`x^T G x` the squared size of what `x` does), the
//! coordinates `z = L^T x` with `G = L L^T` (Cholesky) make that size `z^T z`: a unit step in
//! any direction does as much, and the identity is the right first guess. This is the
//! preconditioner of the richer families' refinement (`planner::refine`), where `G` is the
//! Gram matrix of the shape functions' velocities, one block per joint.
//!
//! [`Whitening`] holds the map for a vector of blocks (each with its own Gram matrix, the
//! coordinates in none unchanged); [`Whitened`] is an [`Objective`]
//! in the new coordinates over one in the old: it maps every point to `x = L^-T z` and every
//! gradient to `g_z = L^-1 g_x` (the chain rule, exact: the map is linear), so the inner
//! objective's batches and its own gradient (the planner's chain rule through the states)
//! are used unchanged.

use super::Objective;

/// One block of a [`Whitening`]: `k` coordinates from `at`.
#[derive(Debug, Clone, PartialEq)]
struct Block {
    at: usize,
    k: usize,
    /// `L^T`, row-major (`z = L^T x`).
    lt: Vec<f64>,
    /// `L^-T`, row-major (`x = L^-T z`; its transpose maps gradients).
    lt_inv: Vec<f64>,
}

/// The linear map `z = L^T x` (and back) on vectors of `dim` coordinates, block by block: each
/// block is `k` consecutive coordinates with its own `k x k` Gram matrix `G = L L^T`, and the
/// coordinates in no block are left as they are.
#[derive(Debug, Clone, PartialEq)]
pub struct Whitening {
    dim: usize,
    blocks: Vec<Block>,
}

/// `out = A v` for a row-major `k x k` matrix `a` (`transpose`: `A^T v`).
fn apply(a: &[f64], k: usize, v: &[f64], out: &mut [f64], transpose: bool) {
    for (i, o) in out.iter_mut().enumerate() {
        *o = (0..k)
            .map(|j| if transpose { a[j * k + i] } else { a[i * k + j] } * v[j])
            .sum();
    }
}

impl Block {
    fn new(at: usize, gram: &[f64], k: usize) -> Option<Self> {
        if k == 0 || gram.len() != k * k || gram.iter().any(|v| !v.is_finite()) {
            return None;
        }
        let g = nalgebra::DMatrix::from_row_slice(k, k, gram);
        if (0..k).any(|i| (0..i).any(|j| g[(i, j)] != g[(j, i)])) {
            return None;
        }
        let lt = g.cholesky()?.l().transpose();
        let lt_inv = lt.clone().try_inverse()?;
        let row_major = |m: &nalgebra::DMatrix<f64>| {
            (0..k)
                .flat_map(|i| (0..k).map(move |j| (i, j)))
                .map(|ij| m[ij])
                .collect()
        };
        Some(Self {
            at,
            k,
            lt: row_major(&lt),
            lt_inv: row_major(&lt_inv),
        })
    }

    fn range(&self) -> std::ops::Range<usize> {
        self.at..self.at + self.k
    }
}

impl Whitening {
    /// The map on `dim` coordinates with one block per `(at, gram, k)`: `k` coordinates from
    /// `at`, their Gram matrix `gram` (`k x k`, row-major). `None` if a Gram matrix is not
    /// symmetric (to the bit) positive-definite, not `k x k` or not finite, or if blocks
    /// overlap or leave `0..dim`.
    #[must_use]
    pub fn new<'g>(
        dim: usize,
        blocks: impl IntoIterator<Item = (usize, &'g [f64], usize)>,
    ) -> Option<Self> {
        let mut out: Vec<Block> = Vec::new();
        for (at, gram, k) in blocks {
            let b = Block::new(at, gram, k)?;
            if b.range().end > dim
                || out
                    .iter()
                    .any(|o| o.range().start < b.range().end && b.range().start < o.range().end)
            {
                return None;
            }
            out.push(b);
        }
        Some(Self { dim, blocks: out })
    }

    /// The identity on `dim` coordinates (no blocks).
    #[must_use]
    pub fn identity(dim: usize) -> Self {
        Self {
            dim,
            blocks: Vec::new(),
        }
    }

    /// The map on `count` consecutive blocks of `k` coordinates that share one Gram matrix.
    #[must_use]
    pub fn repeated(gram: &[f64], k: usize, count: usize) -> Option<Self> {
        Self::new(count * k, (0..count).map(|i| (i * k, gram, k)))
    }

    /// Number of coordinates.
    #[must_use]
    pub fn dim(&self) -> usize {
        self.dim
    }

    /// `z = L^T x` (`x`: one point, or rows of `dim` coordinates).
    #[must_use]
    pub fn to_whitened(&self, x: &[f64]) -> Vec<f64> {
        self.map(x, |b| &b.lt, false)
    }

    /// `x = L^-T z` (`z`: one point, or rows of `dim` coordinates).
    #[must_use]
    pub fn from_whitened(&self, z: &[f64]) -> Vec<f64> {
        self.map(z, |b| &b.lt_inv, false)
    }

    /// The gradient in the whitened coordinates of a function whose gradient in the original
    /// ones is `gx`: `g_z = L^-1 g_x`.
    #[must_use]
    pub fn gradient_to_whitened(&self, gx: &[f64]) -> Vec<f64> {
        self.map(gx, |b| &b.lt_inv, true)
    }

    fn map(&self, v: &[f64], matrix: impl Fn(&Block) -> &[f64], transpose: bool) -> Vec<f64> {
        let mut out = v.to_vec();
        if self.dim == 0 {
            return out;
        }
        for (row, o) in v.chunks_exact(self.dim).zip(out.chunks_exact_mut(self.dim)) {
            for b in &self.blocks {
                apply(
                    matrix(b),
                    b.k,
                    &row[b.range()],
                    &mut o[b.range()],
                    transpose,
                );
            }
        }
        out
    }

    /// `inner` seen in the whitened coordinates.
    #[must_use]
    pub fn wrap<O: Objective>(&self, inner: O) -> Whitened<'_, O> {
        Whitened { map: self, inner }
    }
}

/// An objective in whitened coordinates over one in the original coordinates
/// ([`Whitening::wrap`]).
pub struct Whitened<'w, O> {
    map: &'w Whitening,
    inner: O,
}

impl<O: Objective> Objective for Whitened<'_, O> {
    fn dim(&self) -> usize {
        self.inner.dim()
    }

    fn value(&self, z: &[f64]) -> f64 {
        self.inner.value(&self.map.from_whitened(z))
    }

    fn values(&self, zs: &[f64], out: &mut [f64]) {
        self.inner.values(&self.map.from_whitened(zs), out);
    }

    /// The inner objective's gradient at `x = L^-T z`, mapped by the chain rule. The steps `h`
    /// are passed on as they are (steps of the same relative size, which is what the inner
    /// objective's differences need).
    fn forward_gradient(&self, z: &[f64], fz: f64, h: &[f64], g: &mut [f64]) -> u64 {
        let x = self.map.from_whitened(z);
        let mut gx = vec![0.0; x.len()];
        let cost = self.inner.forward_gradient(&x, fz, h, &mut gx);
        g.copy_from_slice(&self.map.gradient_to_whitened(&gx));
        cost
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::optim::lbfgs::{self, LbfgsSettings};

    /// A 3 x 3 Gram matrix of strongly overlapping effects (condition number about 1e3).
    const GRAM: [f64; 9] = [1.0, 0.95, 0.9, 0.95, 1.0, 0.95, 0.9, 0.95, 1.0];

    fn dot(a: &[f64], b: &[f64]) -> f64 {
        a.iter().zip(b).map(|(x, y)| x * y).sum()
    }

    fn gram_form(x: &[f64]) -> f64 {
        x.chunks_exact(3)
            .map(|b| {
                let mut gb = [0.0; 3];
                apply(&GRAM, 3, b, &mut gb, false);
                dot(b, &gb)
            })
            .sum()
    }

    #[test]
    fn the_map_is_invertible_and_makes_the_gram_form_euclidean() {
        let w = Whitening::repeated(&GRAM, 3, 2).unwrap();
        let x = [0.3, -1.2, 2.0, 0.5, 0.0, -0.7];
        let z = w.to_whitened(&x);
        let back = w.from_whitened(&z);
        for (a, b) in x.iter().zip(&back) {
            assert!((a - b).abs() < 1e-12, "{a} vs {b}");
        }
        assert!((gram_form(&x) - dot(&z, &z)).abs() < 1e-12 * gram_form(&x));
    }

    #[test]
    fn only_symmetric_positive_definite_matrices_whiten() {
        let one = |g: &[f64], k| Whitening::repeated(g, k, 1);
        assert!(one(&[1.0, 2.0, 2.0, 1.0], 2).is_none()); // indefinite
        assert!(one(&[1.0, 0.1, 0.0, 1.0], 2).is_none()); // not symmetric
        assert!(one(&[1.0, f64::NAN, f64::NAN, 1.0], 2).is_none());
        assert!(one(&[1.0, 0.0, 0.0], 2).is_none()); // not 2 x 2
        assert!(one(&[], 0).is_none());
        assert!(one(&[2.0, 0.5, 0.5, 1.0], 2).is_some());
    }

    /// Blocks anywhere in the vector, the other coordinates unchanged; overlapping blocks or
    /// blocks past the end are refused.
    #[test]
    fn blocks_at_offsets_leave_the_other_coordinates_alone() {
        let g2 = [2.0, 0.5, 0.5, 1.0];
        let w = Whitening::new(8, [(1, &GRAM[..], 3), (5, &g2[..], 2)]).unwrap();
        let x = [0.1, 0.3, -1.2, 2.0, 0.7, 0.5, -0.4, 9.0];
        let z = w.to_whitened(&x);
        for i in [0, 4, 7] {
            assert_eq!(z[i], x[i]);
        }
        assert_ne!(z[1..4], x[1..4]);
        assert_ne!(z[5..7], x[5..7]);
        // Two rows at once are each row on its own.
        let rows: Vec<f64> = x.iter().chain(&z).copied().collect();
        let both = w.from_whitened(&rows);
        assert_eq!(both[..8], w.from_whitened(&x)[..]);
        for (a, b) in both[8..].iter().zip(&x) {
            assert!((a - b).abs() < 1e-12, "{a} vs {b}");
        }
        assert!(Whitening::new(8, [(1, &GRAM[..], 3), (3, &g2[..], 2)]).is_none());
        assert!(Whitening::new(8, [(7, &g2[..], 2)]).is_none());
        assert_eq!(Whitening::identity(4).to_whitened(&x[..4]), x[..4]);
    }

    /// `f(x) = 1/2 x^T A x - b^T x` for a block-diagonal `A` (the Gram matrix per block).
    struct Quadratic {
        b: Vec<f64>,
    }

    impl Objective for Quadratic {
        fn dim(&self) -> usize {
            self.b.len()
        }
        fn value(&self, x: &[f64]) -> f64 {
            0.5 * gram_form(x) - dot(&self.b, x)
        }
    }

    #[test]
    fn values_and_gradients_are_the_inner_objectives_through_the_map() {
        let w = Whitening::repeated(&GRAM, 3, 2).unwrap();
        let inner = Quadratic {
            b: vec![1.0, -2.0, 0.5, 0.3, 0.2, -0.1],
        };
        let outer = w.wrap(&inner);
        let z = [0.4, -0.3, 1.1, 0.0, 2.0, -0.5];
        let x = w.from_whitened(&z);
        assert_eq!(outer.value(&z), inner.value(&x));
        let mut vals = [0.0; 2];
        let rows: Vec<f64> = z.iter().chain(&x).copied().collect();
        outer.values(&rows, &mut vals);
        assert_eq!(vals[0], inner.value(&x));
        // The chain-rule gradient against the whitened objective's own differences.
        let h = [1e-7; 6];
        let mut g = [0.0; 6];
        let cost = outer.forward_gradient(&z, outer.value(&z), &h, &mut g);
        assert_eq!(cost, 6);
        let mut fd = [0.0; 6];
        crate::optim::problem::forward_differences(&outer, &z, outer.value(&z), &h, &mut fd);
        for (a, b) in g.iter().zip(&fd) {
            assert!((a - b).abs() < 1e-5 * (1.0 + b.abs()), "{a} vs {b}");
        }
    }

    /// On a quadratic whose Hessian is the Gram matrix the whitened search sees the identity:
    /// L-BFGS is done in a step or two, where the raw coordinates take many more.
    #[test]
    fn whitening_by_the_hessian_makes_a_badly_conditioned_quadratic_easy() {
        let inner = Quadratic {
            b: vec![1.0, -2.0, 0.5, 0.3, 0.2, -0.1],
        };
        let w = Whitening::repeated(&GRAM, 3, 2).unwrap();
        let settings = LbfgsSettings {
            tolerance: 1e-14,
            first_step: 1.0,
            ..LbfgsSettings::default()
        };
        let run = |objective: &dyn Objective, x0: &[f64], max_iterations: usize| {
            let settings = LbfgsSettings {
                max_iterations,
                ..settings
            };
            lbfgs::minimize(objective, x0, None, &settings, None)
        };
        let (x0, outer) = ([0.0; 6], w.wrap(&inner));
        let z0 = w.to_whitened(&x0);
        let (raw, white) = (run(&inner, &x0, 200), run(&outer, &z0, 200));
        let (raw_two, white_two) = (run(&inner, &x0, 2), run(&outer, &z0, 2));
        // The minimum: A x = b per block.
        let a = nalgebra::DMatrix::from_row_slice(3, 3, &GRAM);
        let best: f64 = inner
            .b
            .chunks_exact(3)
            .map(|b| {
                let b = nalgebra::DVector::from_row_slice(b);
                let x = a.clone().lu().solve(&b).unwrap();
                -0.5 * b.dot(&x)
            })
            .sum();
        let gap = |v: f64| (v - best) / best.abs();
        for (name, result, bound) in [
            ("whitened, 2 iterations", &white_two, 1e-6),
            ("whitened", &white, 1e-9),
        ] {
            assert!(
                gap(result.value) < bound,
                "{name}: gap {}",
                gap(result.value)
            );
        }
        assert!(
            gap(raw_two.value) > 1e-3,
            "raw, 2 iterations: gap {}",
            gap(raw_two.value)
        );
        assert!(
            raw.iterations > white.iterations,
            "raw {} iterations, whitened {}",
            raw.iterations,
            white.iterations
        );
    }
}
