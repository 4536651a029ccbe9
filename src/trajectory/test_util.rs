//! Helpers of the tests: deterministic pseudo-random numbers (SplitMix64; no external API),
//! a quartic of chosen shape and the check of a closed-form velocity Gram matrix.

use super::Trajectory;

/// The quartic from `q0` to `q1` in `tf` s whose parameter is `lean (q1 - q0) / tf^2` for
/// every joint: above about 4 it overshoots, the more the larger `lean`.
pub(crate) fn leaning_quartic(q0: &[f64], q1: &[f64], tf: f64, lean: f64) -> Trajectory {
    let k: Vec<f64> = q0
        .iter()
        .zip(q1)
        .map(|(a, b)| lean * (b - a) / (tf * tf))
        .collect();
    Trajectory::quartic(q0, q1, &k, tf).expect("a valid quartic")
}

/// Asserts that `gram` (`k x k`, row-major) is `integral_0^1 W_i'(s) W_j'(s) ds` to 1e-12 of
/// its largest entry, against a dense Gauss-Legendre rule (200 panels of 5 points, exact for
/// these polynomials up to round-off), symmetric to the bit and positive-definite; `slope(s, j)`
/// is `W_j'(s)`.
pub(crate) fn assert_velocity_gram(
    what: &str,
    gram: &[f64],
    k: usize,
    slope: impl Fn(f64, usize) -> f64,
) {
    assert_eq!(gram.len(), k * k, "{what}");
    let quad = crate::energy::Quadrature::composite(200, 5);
    let mut dense = vec![0.0; k * k];
    for (&s, &w) in quad.nodes.iter().zip(&quad.weights) {
        for i in 0..k {
            for j in 0..k {
                dense[i * k + j] += w * slope(s, i) * slope(s, j);
            }
        }
    }
    let scale = gram.iter().fold(0.0_f64, |a, v| a.max(v.abs()));
    for (i, (g, d)) in gram.iter().zip(&dense).enumerate() {
        assert!(
            (g - d).abs() <= 1e-12 * scale,
            "{what} entry {i}: {g} vs {d}"
        );
        assert_eq!(*g, gram[(i % k) * k + i / k], "{what}: not symmetric");
    }
    let m = nalgebra::DMatrix::from_row_slice(k, k, gram);
    assert!(m.cholesky().is_some(), "{what}: not positive-definite");
}

pub(crate) struct Rng(u64);

impl Rng {
    pub(crate) fn new(seed: u64) -> Self {
        Self(seed ^ 0x9E37_79B9_7F4A_7C15)
    }

    pub(crate) fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in `[0, 1)`.
    pub(crate) fn unit(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }

    pub(crate) fn uniform(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.unit()
    }

    pub(crate) fn index(&mut self, n: usize) -> usize {
        (self.next_u64() % n as u64) as usize
    }

    pub(crate) fn sign(&mut self) -> f64 {
        if self.next_u64() & 1 == 0 { 1.0 } else { -1.0 }
    }

    pub(crate) fn chance(&mut self, p: f64) -> bool {
        self.unit() < p
    }
}
