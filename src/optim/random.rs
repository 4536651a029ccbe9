//! Random draws shared by the solvers: uniforms in open intervals, standard normals by the
//! polar form of the Box–Muller transform (so no `rand_distr` dependency), and the gamma
//! function needed by Mantegna's Lévy-flight scale.
//!
//! Every draw comes from one [`ChaCha8Rng`] per run, sequentially, so a seed fixes a run.

use rand::RngExt;
use rand_chacha::ChaCha8Rng;

/// A uniform draw in `[0, 1)`.
#[inline]
pub(crate) fn uniform(rng: &mut ChaCha8Rng) -> f64 {
    rng.random::<f64>()
}

/// A uniform draw in the open interval `(0, 1)` (zero is redrawn).
#[inline]
pub(crate) fn uniform_open(rng: &mut ChaCha8Rng) -> f64 {
    loop {
        let u = rng.random::<f64>();
        if u > 0.0 {
            return u;
        }
    }
}

/// Standard normal variates by the polar (Marsaglia) form of the Box–Muller transform.
///
/// Draw `u, v` uniformly in `(-1, 1)` until `0 < s = u^2 + v^2 < 1` (accepted with probability
/// pi/4); then `u m` and `v m` with `m = sqrt(-2 ln s / s)` are two independent standard
/// normals. This is Box–Muller with the angle taken from the point `(u, v)` instead of a sine
/// and cosine, about twice as fast. The second variate is kept for the next call; the cache
/// lives in the sampler, which belongs to one run, so the sequence is fixed by the seed.
#[derive(Debug, Clone, Default)]
pub(crate) struct Normal {
    spare: Option<f64>,
}

impl Normal {
    /// The next standard normal variate.
    pub(crate) fn sample(&mut self, rng: &mut ChaCha8Rng) -> f64 {
        if let Some(z) = self.spare.take() {
            return z;
        }
        loop {
            let u = 2.0 * rng.random::<f64>() - 1.0;
            let v = 2.0 * rng.random::<f64>() - 1.0;
            let s = u * u + v * v;
            if s > 0.0 && s < 1.0 {
                let m = (-2.0 * s.ln() / s).sqrt();
                self.spare = Some(v * m);
                return u * m;
            }
        }
    }
}

/// The gamma function for `x > 0` by the Lanczos approximation (g = 7, 9 terms; relative error
/// about 1e-15), with the reflection formula below 0.5.
pub(crate) fn gamma(x: f64) -> f64 {
    const G: f64 = 7.0;
    const C: [f64; 9] = [
        0.999_999_999_999_809_9,
        676.520_368_121_885_1,
        -1_259.139_216_722_402_8,
        771.323_428_777_653_1,
        -176.615_029_162_140_6,
        12.507_343_278_686_905,
        -0.138_571_095_265_720_12,
        9.984_369_578_019_572e-6,
        1.505_632_735_149_311_6e-7,
    ];
    if x < 0.5 {
        std::f64::consts::PI / ((std::f64::consts::PI * x).sin() * gamma(1.0 - x))
    } else {
        let x = x - 1.0;
        let mut a = C[0];
        let t = x + G + 0.5;
        for (i, &c) in C.iter().enumerate().skip(1) {
            a += c / (x + i as f64);
        }
        (std::f64::consts::TAU).sqrt() * t.powf(x + 0.5) * (-t).exp() * a
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn gamma_values() {
        let pi = std::f64::consts::PI;
        assert!((gamma(0.5) - pi.sqrt()).abs() < 1e-13);
        assert!((gamma(1.0) - 1.0).abs() < 1e-13);
        assert!((gamma(5.0) - 24.0).abs() < 1e-11);
        assert!((gamma(2.5) - 0.75 * pi.sqrt()).abs() < 1e-13);
        assert!((gamma(1.25) - 0.906_402_477_055_477).abs() < 1e-13);
    }

    #[test]
    fn normal_moments() {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let mut n = Normal::default();
        let k = 20_000;
        let xs: Vec<f64> = (0..k).map(|_| n.sample(&mut rng)).collect();
        let mean = xs.iter().sum::<f64>() / k as f64;
        let var = xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (k - 1) as f64;
        assert!(mean.abs() < 0.03, "mean {mean}");
        assert!((var - 1.0).abs() < 0.05, "var {var}");
        assert!(xs.iter().all(|x| x.is_finite()));
    }

    #[test]
    fn open_uniform() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        assert!((0..1000).all(|_| {
            let u = uniform_open(&mut rng);
            u > 0.0 && u < 1.0
        }));
    }
}
