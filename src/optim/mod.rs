//! Population-based minimisers over box bounds: WOA, the paper's IWOA (Step 2 of `PAPER.md`,
//! eq. (9)-(11)) and Cuckoo Search, with one shared driver. Both the dynamics identification
//! (eq. (12)-(13)) and the trajectory planner (eq. (26)) run on them.
//!
//! The layout follows argmin: a solver is a small struct of validated coefficients ([`Woa`],
//! [`Iwoa`], [`Cuckoo`], chosen at run time through [`Algorithm`]); the run state is separate;
//! one driver ([`minimize`]) owns the loop - check termination, step, count, observe.
//!
//! * [`problem`]: [`Bounds`] and the [`Objective`] trait (with a bulk `values` method for a
//!   whole population);
//! * [`driver`]: [`Settings`], [`Termination`], [`Progress`], [`Observer`], [`OptimResult`] and
//!   the loop;
//! * [`woa`], [`iwoa`], [`cuckoo`]: the algorithms (their docs give the equations and every
//!   reading of the references);
//! * `random`: uniform and Box–Muller normal draws, the gamma function;
//! * [`lbfgs`]: the gradient search of the planner's refinements, and [`whiten`]: the
//!   coordinates it searches in;
//! * [`testfns`]: Sphere, Griewank, Rastrigin, Rosenbrock, Ackley;
//! * [`mod@bench`]: the paper's Figure 2 comparison.
//!
//! **Determinism.** A run draws every random number from one `ChaCha8Rng` seeded with
//! [`Settings::seed`], sequentially and always before the population is evaluated; evaluation
//! (possibly parallel) only fills values. The result is therefore bit-identical for a given seed
//! whatever the number of rayon threads (provided the objective itself is deterministic).
//!
//! **Non-finite values** returned by an objective are treated as `+infinity`: they never become
//! the best and always lose comparisons.

pub mod bench;
pub mod cuckoo;
pub mod driver;
mod error;
pub mod iwoa;
pub mod lbfgs;
pub mod problem;
mod random;
pub mod testfns;
pub mod whiten;
pub mod woa;

#[cfg(test)]
mod tests;

use std::fmt;
use std::str::FromStr;
use std::sync::atomic::AtomicBool;

use serde::{Deserialize, Serialize};

pub use bench::{BenchConfig, BenchEntry, BenchReport, run_benchmark};
pub use cuckoo::Cuckoo;
pub use driver::{NoopObserver, Observer, OptimResult, Progress, Settings, Termination};
pub use error::OptimError;
pub use iwoa::{Iwoa, LambdaSchedule, VonNeumannGrid};
pub use problem::{Bounds, Objective};
pub use testfns::{TestFunction, TestObjective};
pub use woa::Woa;

/// An optimiser with its coefficients. Serialised with its name in the field `name`
/// (`{"name": "iwoa", "mu": 1.03, "lambda": "normalised"}`; omitted coefficients take their
/// defaults); parsed from the CLI names `woa`, `iwoa`, `iwoa-normalised` and `cuckoo`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "name", rename_all = "lowercase")]
pub enum Algorithm {
    /// Whale Optimization Algorithm.
    Woa(Woa),
    /// The paper's improved WOA.
    Iwoa(Iwoa),
    /// Cuckoo Search.
    Cuckoo(Cuckoo),
}

impl Default for Algorithm {
    /// IWOA with the paper's coefficients.
    fn default() -> Self {
        Algorithm::Iwoa(Iwoa::default())
    }
}

impl Algorithm {
    /// Short name for tables and legends: `WOA`, `IWOA`, `IWOA-norm` (normalised `lambda`),
    /// `CS`.
    pub fn label(&self) -> &'static str {
        match self {
            Algorithm::Woa(_) => "WOA",
            Algorithm::Iwoa(i) if i.lambda() == LambdaSchedule::Normalised => "IWOA-norm",
            Algorithm::Iwoa(_) => "IWOA",
            Algorithm::Cuckoo(_) => "CS",
        }
    }

    /// Objective evaluations one iteration costs for a population of `q` (Cuckoo Search
    /// evaluates twice per iteration).
    pub fn evaluations_per_iteration(&self, q: usize) -> u64 {
        match self {
            Algorithm::Cuckoo(_) => 2 * q as u64,
            _ => q as u64,
        }
    }
}

impl fmt::Display for Algorithm {
    /// The CLI name (round-trips through [`FromStr`] for default coefficients).
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Algorithm::Woa(_) => "woa",
            Algorithm::Iwoa(i) if i.lambda() == LambdaSchedule::Normalised => "iwoa-normalised",
            Algorithm::Iwoa(_) => "iwoa",
            Algorithm::Cuckoo(_) => "cuckoo",
        })
    }
}

impl FromStr for Algorithm {
    type Err = OptimError;
    /// `woa`, `iwoa`, `iwoa-normalised` (also `-normalized`), `cuckoo` (also `cs`), any case,
    /// with default coefficients.
    fn from_str(s: &str) -> Result<Self, OptimError> {
        match s.trim().to_ascii_lowercase().replace('_', "-").as_str() {
            "woa" => Ok(Algorithm::Woa(Woa::default())),
            "iwoa" => Ok(Algorithm::Iwoa(Iwoa::default())),
            "iwoa-normalised" | "iwoa-normalized" => Ok(Algorithm::Iwoa(
                Iwoa::default().with_lambda(LambdaSchedule::Normalised),
            )),
            "cuckoo" | "cs" => Ok(Algorithm::Cuckoo(Cuckoo::default())),
            _ => Err(OptimError::UnknownAlgorithm {
                name: s.to_string(),
            }),
        }
    }
}

/// Minimises `objective` over `bounds` with `algorithm`.
///
/// Stops at the first of: the cancel flag set (checked before every iteration, so a flag set
/// by the observer stops the run before the next iteration), the best value `<=`
/// [`Settings::target`], [`Settings::max_iterations`] iterations, the time budget. The observer
/// sees the state after initialisation and after every iteration.
///
/// Errors: [`OptimError::DimensionMismatch`] if `objective.dim() != bounds.dim()`,
/// [`OptimError::InvalidSetting`] if the settings do not suit the algorithm (IWOA needs a
/// population of at least 4).
pub fn minimize<O: Objective + ?Sized>(
    algorithm: &Algorithm,
    objective: &O,
    bounds: &Bounds,
    settings: &Settings,
    observer: &mut dyn Observer,
    cancel: Option<&AtomicBool>,
) -> Result<OptimResult, OptimError> {
    if objective.dim() != bounds.dim() {
        return Err(OptimError::DimensionMismatch {
            bounds: bounds.dim(),
            objective: objective.dim(),
        });
    }
    match algorithm {
        Algorithm::Woa(s) => driver::run(s, objective, bounds, settings, observer, cancel),
        Algorithm::Iwoa(s) => driver::run(s, objective, bounds, settings, observer, cancel),
        Algorithm::Cuckoo(s) => driver::run(s, objective, bounds, settings, observer, cancel),
    }
}
