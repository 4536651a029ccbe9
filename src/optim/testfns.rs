//! Benchmark functions, kept apart from the solvers: Sphere and Griewank (the paper's Figure 2
//! pair), plus Rastrigin, Rosenbrock and Ackley. All are defined for any dimension `d >= 1`, have
//! the usual search box and the known minimum value 0:
//!
//! | function | formula | box | minimiser |
//! |---|---|---|---|
//! | Sphere | `sum x_i^2` | `[-100, 100]^d` | 0 |
//! | Griewank | `1 + sum x_i^2 / 4000 - prod cos(x_i / sqrt(i))` (i from 1) | `[-600, 600]^d` | 0 |
//! | Rastrigin | `10 d + sum (x_i^2 - 10 cos(2 pi x_i))` | `[-5.12, 5.12]^d` | 0 |
//! | Rosenbrock | `sum_{i<d} 100 (x_{i+1} - x_i^2)^2 + (x_i - 1)^2` | `[-30, 30]^d` | 1 |
//! | Ackley | `-20 e^{-0.2 sqrt(sum x_i^2 / d)} - e^{sum cos(2 pi x_i) / d} + 20 + e` | `[-32, 32]^d` | 0 |
//!
//! Ackley's value at 0 is computed as exactly 0 (the constant terms cancel before rounding).

use std::f64::consts::{E, TAU};
use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Serialize};

use super::{Bounds, Objective, OptimError};

/// `sum x_i^2`.
pub fn sphere(x: &[f64]) -> f64 {
    x.iter().map(|v| v * v).sum()
}

/// `1 + sum x_i^2 / 4000 - prod cos(x_i / sqrt(i))`.
pub fn griewank(x: &[f64]) -> f64 {
    let mut sum = 0.0;
    let mut prod = 1.0;
    for (i, &v) in x.iter().enumerate() {
        sum += v * v;
        prod *= (v / ((i + 1) as f64).sqrt()).cos();
    }
    // Written as (1 - prod) + sum so the value at the optimum is exactly 0.
    (1.0 - prod) + sum / 4000.0
}

/// `10 d + sum (x_i^2 - 10 cos(2 pi x_i))`.
pub fn rastrigin(x: &[f64]) -> f64 {
    x.iter()
        .map(|&v| v * v + 10.0 * (1.0 - (TAU * v).cos()))
        .sum()
}

/// `sum_{i<d} 100 (x_{i+1} - x_i^2)^2 + (x_i - 1)^2`.
pub fn rosenbrock(x: &[f64]) -> f64 {
    x.windows(2)
        .map(|w| 100.0 * (w[1] - w[0] * w[0]).powi(2) + (w[0] - 1.0).powi(2))
        .sum()
}

/// `-20 exp(-0.2 sqrt(mean x_i^2)) - exp(mean cos(2 pi x_i)) + 20 + e`.
pub fn ackley(x: &[f64]) -> f64 {
    if x.is_empty() {
        return 0.0;
    }
    let n = x.len() as f64;
    let sq = x.iter().map(|v| v * v).sum::<f64>() / n;
    let cs = x.iter().map(|v| (TAU * v).cos()).sum::<f64>() / n;
    // 20 (1 - e^{-0.2 sqrt(sq)}) + (e - e^{cs}): both brackets vanish exactly at 0.
    (20.0 * (1.0 - (-0.2 * sq.sqrt()).exp()) + (E - cs.exp())).max(0.0)
}

/// The benchmark functions by name.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum TestFunction {
    /// Unimodal; tests accuracy.
    Sphere,
    /// Multimodal; tests escaping local optima.
    Griewank,
    /// Highly multimodal, regular.
    Rastrigin,
    /// Curved valley.
    Rosenbrock,
    /// Multimodal with a flat outer region.
    Ackley,
}

impl TestFunction {
    /// All functions, in a fixed order (the order also fixes [`TestFunction::id`]).
    pub const ALL: [TestFunction; 5] = [
        TestFunction::Sphere,
        TestFunction::Griewank,
        TestFunction::Rastrigin,
        TestFunction::Rosenbrock,
        TestFunction::Ackley,
    ];

    /// Lower-case name (as serialised and parsed).
    pub fn name(self) -> &'static str {
        match self {
            TestFunction::Sphere => "sphere",
            TestFunction::Griewank => "griewank",
            TestFunction::Rastrigin => "rastrigin",
            TestFunction::Rosenbrock => "rosenbrock",
            TestFunction::Ackley => "ackley",
        }
    }

    /// Display title ("Sphere", ...).
    pub fn title(self) -> &'static str {
        match self {
            TestFunction::Sphere => "Sphere",
            TestFunction::Griewank => "Griewank",
            TestFunction::Rastrigin => "Rastrigin",
            TestFunction::Rosenbrock => "Rosenbrock",
            TestFunction::Ackley => "Ackley",
        }
    }

    /// A stable small number for deriving seeds.
    pub fn id(self) -> u64 {
        match self {
            TestFunction::Sphere => 0,
            TestFunction::Griewank => 1,
            TestFunction::Rastrigin => 2,
            TestFunction::Rosenbrock => 3,
            TestFunction::Ackley => 4,
        }
    }

    /// The value at `x`.
    pub fn eval(self, x: &[f64]) -> f64 {
        match self {
            TestFunction::Sphere => sphere(x),
            TestFunction::Griewank => griewank(x),
            TestFunction::Rastrigin => rastrigin(x),
            TestFunction::Rosenbrock => rosenbrock(x),
            TestFunction::Ackley => ackley(x),
        }
    }

    /// The per-coordinate search interval.
    pub fn interval(self) -> (f64, f64) {
        match self {
            TestFunction::Sphere => (-100.0, 100.0),
            TestFunction::Griewank => (-600.0, 600.0),
            TestFunction::Rastrigin => (-5.12, 5.12),
            TestFunction::Rosenbrock => (-30.0, 30.0),
            TestFunction::Ackley => (-32.0, 32.0),
        }
    }

    /// The standard box in `dim` dimensions (`dim >= 1`).
    pub fn bounds(self, dim: usize) -> Result<Bounds, OptimError> {
        let (lo, hi) = self.interval();
        Bounds::uniform(dim, lo, hi)
    }

    /// The global minimiser in `dim` dimensions.
    pub fn optimum(self, dim: usize) -> Vec<f64> {
        match self {
            TestFunction::Rosenbrock => vec![1.0; dim],
            _ => vec![0.0; dim],
        }
    }

    /// The global minimum value (0 for all of them).
    pub fn optimum_value(self) -> f64 {
        0.0
    }

    /// The function as an [`Objective`] in `dim` dimensions.
    pub fn objective(self, dim: usize) -> TestObjective {
        TestObjective {
            function: self,
            dim,
        }
    }
}

impl fmt::Display for TestFunction {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for TestFunction {
    type Err = OptimError;
    fn from_str(s: &str) -> Result<Self, OptimError> {
        let key = s.trim().to_ascii_lowercase();
        TestFunction::ALL
            .into_iter()
            .find(|f| f.name() == key)
            .ok_or_else(|| OptimError::UnknownFunction {
                name: s.to_string(),
            })
    }
}

/// A benchmark function in a fixed dimension.
///
/// One value costs nanoseconds, less than handing work to another thread, so `values`
/// evaluates the population sequentially (the benchmark parallelises across runs instead).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TestObjective {
    /// Which function.
    pub function: TestFunction,
    /// Number of variables.
    pub dim: usize,
}

impl TestObjective {
    /// The standard box of the function in this dimension.
    pub fn bounds(&self) -> Result<Bounds, OptimError> {
        self.function.bounds(self.dim)
    }
}

impl Objective for TestObjective {
    fn dim(&self) -> usize {
        self.dim
    }

    fn value(&self, x: &[f64]) -> f64 {
        self.function.eval(x)
    }

    fn values(&self, xs: &[f64], out: &mut [f64]) {
        let d = self.dim.max(1);
        for (x, o) in xs.chunks(d).zip(out.iter_mut()) {
            *o = self.function.eval(x);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn optimum_values_are_zero() {
        for f in TestFunction::ALL {
            for dim in [1, 2, 5, 30] {
                let x = f.optimum(dim);
                let v = f.eval(&x);
                assert_eq!(v, 0.0, "{f} at its optimum in dim {dim}: {v}");
                assert!(f.bounds(dim).unwrap().contains(&x));
            }
        }
    }

    #[test]
    fn hand_values() {
        let close = |a: f64, b: f64| (a - b).abs() <= 1e-12 * b.abs().max(1.0);
        assert_eq!(sphere(&[1.0, 2.0, 3.0]), 14.0);
        // Rastrigin at integers: cos(2 pi k) = 1, so only x^2 remains.
        assert!(close(rastrigin(&[1.0, -2.0]), 5.0));
        assert!(close(rastrigin(&[0.5]), 0.25 + 20.0));
        assert_eq!(rosenbrock(&[0.0, 0.0]), 1.0);
        assert_eq!(rosenbrock(&[1.0, 2.0, 4.0]), 100.0 + 1.0);
        // Griewank: 1 + (1 + 4)/4000 - cos(1) cos(2 / sqrt 2).
        let g = 1.0 + 5.0 / 4000.0 - 1f64.cos() * (2.0 / 2f64.sqrt()).cos();
        assert!(close(griewank(&[1.0, 2.0]), g));
        // Ackley at (1, 1): -20 e^{-0.2} - e^{cos 2pi} + 20 + e = 20 (1 - e^{-0.2}).
        assert!(close(ackley(&[1.0, 1.0]), 20.0 * (1.0 - (-0.2f64).exp())));
        assert!(ackley(&[30.0; 4]) > 19.0);
    }

    #[test]
    fn names_and_objective() {
        for f in TestFunction::ALL {
            assert_eq!(f.name().parse::<TestFunction>().unwrap(), f);
            let json = serde_json::to_string(&f).unwrap();
            assert_eq!(json, format!("\"{}\"", f.name()));
        }
        assert!("Sphere".parse::<TestFunction>().is_ok());
        assert!(matches!(
            "nope".parse::<TestFunction>(),
            Err(OptimError::UnknownFunction { .. })
        ));
        let obj = TestFunction::Sphere.objective(2);
        let mut out = [0.0; 2];
        obj.values(&[1.0, 1.0, 2.0, 0.0], &mut out);
        assert_eq!(out, [2.0, 4.0]);
        assert_eq!(obj.bounds().unwrap().upper(), &[100.0, 100.0]);
    }
}
