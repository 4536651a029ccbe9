//! Helpers of the tests: deterministic pseudo-random numbers (SplitMix64; no external API)
//! and a quartic of chosen shape.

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
