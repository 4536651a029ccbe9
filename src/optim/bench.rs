//! The paper's Figure 2 comparison: WOA, IWOA (`lambda` as printed and normalised) and Cuckoo
//! Search on benchmark functions (Sphere and Griewank by default; dimension 30, 30 agents,
//! 500 iterations, 20 independent runs).
//!
//! Run `r` of algorithm `a` on function `f` is seeded with a value derived from
//! `(seed, f, a, r)` alone (splitmix64 mixing of the function's [`TestFunction::id`], the
//! algorithm's position in [`benchmark_algorithms`] and `r`), so any subset of functions gives
//! the same numbers, and runs execute in parallel (rayon) without changing any result.
//! Cuckoo Search evaluates the objective twice per iteration, so at equal iterations it spends
//! twice the evaluations (reported in the table).

use std::fmt::Write as _;
use std::time::Instant;

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::{
    Algorithm, Iwoa, LambdaSchedule, NoopObserver, OptimError, Settings, TestFunction, Woa,
    minimize,
};
use crate::optim::Cuckoo;

/// What to benchmark.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct BenchConfig {
    /// Functions, one panel each.
    pub functions: Vec<TestFunction>,
    /// Number of variables (30).
    pub dim: usize,
    /// Agents per algorithm (30).
    pub population: usize,
    /// Iterations per run (500).
    pub iterations: usize,
    /// Independent runs (20).
    pub runs: usize,
    /// Master seed.
    pub seed: u64,
}

impl Default for BenchConfig {
    /// The Figure 2 setting: Sphere and Griewank, dim 30, 30 agents, 500 iterations, 20 runs.
    fn default() -> Self {
        BenchConfig {
            functions: vec![TestFunction::Sphere, TestFunction::Griewank],
            dim: 30,
            population: 30,
            iterations: 500,
            runs: 20,
            seed: 2016,
        }
    }
}

/// Statistics of one algorithm on one function.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct BenchEntry {
    /// The function.
    pub function: TestFunction,
    /// Algorithm label (`WOA`, `IWOA`, `IWOA-norm`, `CS`).
    pub algorithm: String,
    /// The algorithm with its coefficients.
    pub config: Algorithm,
    /// Mean final best value over the runs.
    pub mean: f64,
    /// Sample standard deviation of the final best values (0 for a single run).
    pub std_dev: f64,
    /// Smallest final best value.
    pub best: f64,
    /// Largest final best value.
    pub worst: f64,
    /// Median final best value.
    pub median: f64,
    /// Mean wall time of one run, seconds.
    pub mean_time_s: f64,
    /// Wall time of all runs of this algorithm on this function (runs in parallel), seconds.
    pub total_time_s: f64,
    /// Objective evaluations per run.
    pub evaluations: u64,
    /// Final best value of each run.
    pub finals: Vec<f64>,
    /// Mean over runs of the best value after each iteration (index 0 = after
    /// initialisation).
    pub curve: Vec<f64>,
}

/// The outcome of [`run_benchmark`].
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct BenchReport {
    /// The configuration that produced it.
    pub config: BenchConfig,
    /// One entry per (function, algorithm), functions in config order, algorithms in
    /// [`benchmark_algorithms`] order.
    pub entries: Vec<BenchEntry>,
}

/// The compared algorithms: WOA, IWOA (as printed), IWOA (normalised), Cuckoo Search.
pub fn benchmark_algorithms() -> Vec<Algorithm> {
    vec![
        Algorithm::Woa(Woa::default()),
        Algorithm::Iwoa(Iwoa::default()),
        Algorithm::Iwoa(Iwoa::default().with_lambda(LambdaSchedule::Normalised)),
        Algorithm::Cuckoo(Cuckoo::default()),
    ]
}

fn splitmix64(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9e37_79b9_7f4a_7c15);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// The seed of run `run` of algorithm number `algorithm` on `function`.
pub fn run_seed(seed: u64, function: TestFunction, algorithm: usize, run: usize) -> u64 {
    let mut h = splitmix64(seed);
    h = splitmix64(h ^ function.id());
    h = splitmix64(h ^ algorithm as u64);
    splitmix64(h ^ run as u64)
}

/// Runs every algorithm of [`benchmark_algorithms`] `config.runs` times on every function.
///
/// Errors if the configuration is unusable (no function, `dim`, `runs` or `iterations` zero,
/// population below 4).
pub fn run_benchmark(config: &BenchConfig) -> Result<BenchReport, OptimError> {
    if config.functions.is_empty() {
        return Err(OptimError::setting("functions", "at least one is needed"));
    }
    if config.runs == 0 {
        return Err(OptimError::setting("runs", "must be at least 1"));
    }
    if config.dim == 0 {
        return Err(OptimError::setting("dim", "must be at least 1"));
    }
    let base = Settings::new(config.population, config.iterations)?;
    let algorithms = benchmark_algorithms();
    let mut entries = Vec::new();
    for &function in &config.functions {
        let objective = function.objective(config.dim);
        let bounds = objective.bounds()?;
        for (ai, algorithm) in algorithms.iter().enumerate() {
            let start = Instant::now();
            let results = (0..config.runs)
                .into_par_iter()
                .map(|r| {
                    let settings = base
                        .clone()
                        .with_seed(run_seed(config.seed, function, ai, r));
                    minimize(
                        algorithm,
                        &objective,
                        &bounds,
                        &settings,
                        &mut NoopObserver,
                        None,
                    )
                })
                .collect::<Result<Vec<_>, _>>()?;
            let total_time_s = start.elapsed().as_secs_f64();
            let n = results.len() as f64;
            let finals: Vec<f64> = results.iter().map(|r| r.best_value).collect();
            let mean = finals.iter().sum::<f64>() / n;
            let std_dev = if results.len() > 1 {
                (finals.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1.0)).sqrt()
            } else {
                0.0
            };
            let mut sorted = finals.clone();
            sorted.sort_by(f64::total_cmp);
            let median = if sorted.len() % 2 == 1 {
                sorted[sorted.len() / 2]
            } else {
                0.5 * (sorted[sorted.len() / 2 - 1] + sorted[sorted.len() / 2])
            };
            let len = results.iter().map(|r| r.history.len()).min().unwrap_or(0);
            let curve = (0..len)
                .map(|k| results.iter().map(|r| r.history[k]).sum::<f64>() / n)
                .collect();
            entries.push(BenchEntry {
                function,
                algorithm: algorithm.label().to_string(),
                config: algorithm.clone(),
                mean,
                std_dev,
                best: sorted[0],
                worst: sorted[sorted.len() - 1],
                median,
                mean_time_s: results.iter().map(|r| r.elapsed.as_secs_f64()).sum::<f64>() / n,
                total_time_s,
                evaluations: results[0].evaluations,
                finals,
                curve,
            });
        }
    }
    Ok(BenchReport {
        config: config.clone(),
        entries,
    })
}

impl BenchReport {
    /// An aligned plain-text table: one row per (function, algorithm).
    pub fn to_text(&self) -> String {
        let c = &self.config;
        let mut s = format!(
            "dim {}, population {}, {} iterations, {} runs, seed {}\n",
            c.dim, c.population, c.iterations, c.runs, c.seed
        );
        let _ = writeln!(
            s,
            "{:<10} {:<9} {:>11} {:>11} {:>11} {:>11} {:>11} {:>10} {:>10} {:>8}",
            "function",
            "algorithm",
            "mean",
            "std dev",
            "best",
            "worst",
            "median",
            "run (s)",
            "all (s)",
            "evals"
        );
        for e in &self.entries {
            let _ = writeln!(
                s,
                "{:<10} {:<9} {:>11.3e} {:>11.3e} {:>11.3e} {:>11.3e} {:>11.3e} {:>10.4} {:>10.4} {:>8}",
                e.function.name(),
                e.algorithm,
                e.mean,
                e.std_dev,
                e.best,
                e.worst,
                e.median,
                e.mean_time_s,
                e.total_time_s,
                e.evaluations
            );
        }
        s
    }
}
