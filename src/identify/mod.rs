//! Dynamics identification from logged samples (the paper's steps 1 and 3).
//!
//! Identifiers learn `tau^ = f(q, qd, qdd)` from data alone and, once fitted, are used through
//! the [`crate::dynamics::InverseDynamics`] trait like the ground truth.
//!
//! * [`rbf`]: the paper's multi-kernel RBF networks for M, C and G;
//! * [`train`] (in [`rbf`]): IWOA/WOA training of the RBF networks (hybrid and full encodings);
//! * [`pipeline`]: one entry point for every method, producing a [`model::ModelDocument`];
//! * [`mlp`]: the BP baseline, a multilayer perceptron trained by backpropagation (Adam);
//! * [`physical`]: classical linear-in-parameters least squares on the D-H kinematics;
//! * [`greybox`]: the physical model plus RBF networks fitted to its residual;
//! * [`coverage`]: the training data's domain of validity ([`Coverage`]);
//! * [`quality`]: a dataset quality report (duration, coverage, excitation richness).
//!
//! **Validation held out in time.** A dataset is a time series: neighbouring samples are
//! nearly the same state. A random split puts every validation sample next to training
//! samples, so every choice made on validation (ridge, kernel widths, refinement, early
//! stopping) is blind to extrapolation. [`SplitKind::Time`] (the default) keeps the record's
//! order: the first 80 % trains, the next 10 % validates, the last 10 % tests.

pub mod coverage;
pub mod greybox;
pub mod mlp;
pub mod model;
pub mod physical;
pub mod pipeline;
pub mod quality;
pub mod rbf;

/// The RBF training, at its former path.
pub use rbf::train;

use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::dynamics::{InverseDynamics, StateBatch};

pub use coverage::{Coverage, CoverageCheck};

/// The longest training time budget accepted, s (a week): longer budgets are a mistake, and
/// no `Duration` conversion may overflow on what a request sends.
pub const MAX_TIME_BUDGET_S: f64 = 7.0 * 24.0 * 3600.0;

/// The training time budget a validated `time_budget_s` (finite, in `[0, MAX_TIME_BUDGET_S]`)
/// stands for: none for 0, otherwise that many seconds, at least one nanosecond. A positive
/// budget too small for a `Duration` (below 1 ns) is the shortest budget, not "no budget" and
/// not an error: the trainer stops at its first check.
pub fn time_budget(seconds: f64) -> Option<std::time::Duration> {
    (seconds > 0.0).then(|| {
        std::time::Duration::from_secs_f64(seconds.min(MAX_TIME_BUDGET_S))
            .max(std::time::Duration::from_nanos(1))
    })
}
/// The smallest and the largest swarm of the RBF trainers (IWOA's neighbourhood needs four).
pub const MIN_TRAIN_POPULATION: usize = 4;
pub const MAX_TRAIN_POPULATION: usize = 10_000;
/// The largest iteration budget of the RBF trainers.
pub const MAX_TRAIN_ITERATIONS: usize = 100_000;

/// Errors of identification.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum IdentifyError {
    #[error("the data has {got} joints, the robot has {expected}")]
    JointCount { got: usize, expected: usize },
    #[error("{got} samples are too few: at least {need} are needed")]
    TooFewSamples { got: usize, need: usize },
    #[error("numerical failure: {0}")]
    Numerical(String),
    #[error("invalid model: {0}")]
    Invalid(String),
    #[error("invalid setting {name}: {reason}")]
    InvalidSetting { name: String, reason: String },
    #[error("training was cancelled")]
    Cancelled,
}

/// A borrowed set of samples: row-major `len x dof` arrays.
#[derive(Debug, Clone, Copy)]
pub struct Samples<'a> {
    dof: usize,
    q: &'a [f64],
    qd: &'a [f64],
    qdd: &'a [f64],
    tau: &'a [f64],
}

impl<'a> Samples<'a> {
    /// A view over row-major arrays of equal length, a multiple of `dof`.
    pub fn new(
        dof: usize,
        q: &'a [f64],
        qd: &'a [f64],
        qdd: &'a [f64],
        tau: &'a [f64],
    ) -> Result<Self, IdentifyError> {
        let len = q.len();
        if dof == 0
            || !len.is_multiple_of(dof)
            || qd.len() != len
            || qdd.len() != len
            || tau.len() != len
        {
            return Err(IdentifyError::Invalid(format!(
                "sample arrays of lengths {}, {}, {}, {} do not form rows of {dof} joints",
                q.len(),
                qd.len(),
                qdd.len(),
                tau.len()
            )));
        }
        Ok(Self {
            dof,
            q,
            qd,
            qdd,
            tau,
        })
    }

    pub fn dof(&self) -> usize {
        self.dof
    }

    pub fn len(&self) -> usize {
        self.q.len() / self.dof
    }

    pub fn is_empty(&self) -> bool {
        self.q.is_empty()
    }

    /// Sample `i` as `(q, qd, qdd, tau)`.
    pub fn row(&self, i: usize) -> (&'a [f64], &'a [f64], &'a [f64], &'a [f64]) {
        let r = i * self.dof..(i + 1) * self.dof;
        (
            &self.q[r.clone()],
            &self.qd[r.clone()],
            &self.qdd[r.clone()],
            &self.tau[r],
        )
    }

    /// `model`'s torques on every sample, row-major like the samples, through
    /// [`InverseDynamics::inverse_dynamics_batch`] in blocks (the RBF model's dense products;
    /// the same values as one state at a time for every model here).
    pub fn predict(&self, model: &dyn InverseDynamics) -> Vec<f64> {
        const BLOCK: usize = 2 * rbf::BATCH_CHUNK;
        let (n, len) = (self.dof, self.len());
        let mut out = vec![0.0; n * len];
        let mut buf = vec![0.0; 4 * n * BLOCK.min(len)];
        let mut scratch = Vec::new();
        let mut s0 = 0;
        while s0 < len {
            let m = BLOCK.min(len - s0);
            let (states, tau) = buf.split_at_mut(3 * n * m);
            let (q, rest) = states.split_at_mut(n * m);
            let (qd, qdd) = rest.split_at_mut(n * m);
            for s in 0..m {
                let (a, b, c, _) = self.row(s0 + s);
                for i in 0..n {
                    q[i * m + s] = a[i];
                    qd[i * m + s] = b[i];
                    qdd[i * m + s] = c[i];
                }
            }
            let states = StateBatch::new(n, m, q, qd, qdd);
            model.inverse_dynamics_batch(states, &mut tau[..n * m], &mut scratch);
            for s in 0..m {
                for i in 0..n {
                    out[(s0 + s) * n + i] = tau[i * m + s];
                }
            }
            s0 += m;
        }
        out
    }

    pub(crate) fn check_dof(&self, expected: usize) -> Result<(), IdentifyError> {
        if self.dof == expected {
            Ok(())
        } else {
            Err(IdentifyError::JointCount {
                got: self.dof,
                expected,
            })
        }
    }
}

/// Owned samples gathered from a subset of rows (a split part).
#[derive(Debug, Clone, Default)]
pub struct SampleSet {
    pub dof: usize,
    pub q: Vec<f64>,
    pub qd: Vec<f64>,
    pub qdd: Vec<f64>,
    pub tau: Vec<f64>,
}

impl SampleSet {
    /// The rows `indices` of `samples`, in that order.
    pub fn gather(samples: &Samples<'_>, indices: &[usize]) -> Self {
        let mut set = Self {
            dof: samples.dof,
            ..Self::default()
        };
        for &i in indices {
            let (q, qd, qdd, tau) = samples.row(i);
            set.q.extend_from_slice(q);
            set.qd.extend_from_slice(qd);
            set.qdd.extend_from_slice(qdd);
            set.tau.extend_from_slice(tau);
        }
        set
    }

    /// A view of the set.
    pub fn view(&self) -> Samples<'_> {
        Samples {
            dof: self.dof,
            q: &self.q,
            qd: &self.qd,
            qdd: &self.qdd,
            tau: &self.tau,
        }
    }

    pub fn len(&self) -> usize {
        self.q.len().checked_div(self.dof).unwrap_or(0)
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// How a dataset is split into training, validation and test sets (0.8 / 0.1 / 0.1 either way).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum SplitKind {
    /// Contiguous blocks in record order: the first 80 % trains, the next 10 % validates, the
    /// last 10 % tests (every held-out sample lies after the data a model was fitted on).
    #[default]
    Time,
    /// The paper's: rows shuffled with the seed, then 0.8 / 0.1 / 0.1.
    Random,
}

impl SplitKind {
    pub fn name(self) -> &'static str {
        match self {
            SplitKind::Time => "time",
            SplitKind::Random => "random",
        }
    }
}

impl std::str::FromStr for SplitKind {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "time" => Ok(SplitKind::Time),
            "random" => Ok(SplitKind::Random),
            _ => Err(format!("unknown split {s:?}: expected time or random")),
        }
    }
}

/// The paper's 0.8 / 0.1 / 0.1 split into training, validation and test sets.
#[derive(Debug, Clone)]
pub struct Split {
    pub train: SampleSet,
    pub validation: SampleSet,
    pub test: SampleSet,
}

impl Split {
    /// Shuffles the rows with `seed` and splits them 0.8 / 0.1 / 0.1 (each part non-empty).
    pub fn new(samples: &Samples<'_>, seed: u64) -> Result<Self, IdentifyError> {
        let n = samples.len();
        if n < 10 {
            return Err(IdentifyError::TooFewSamples { got: n, need: 10 });
        }
        let mut idx: Vec<usize> = (0..n).collect();
        idx.shuffle(&mut ChaCha8Rng::seed_from_u64(seed));
        Ok(Self::from_order(samples, &idx))
    }

    /// Contiguous blocks in record order: the first 80 % of the rows train, the next 10 %
    /// validate, the rest test ([`SplitKind::Time`]).
    pub fn blocked(samples: &Samples<'_>) -> Result<Self, IdentifyError> {
        let n = samples.len();
        if n < 10 {
            return Err(IdentifyError::TooFewSamples { got: n, need: 10 });
        }
        let idx: Vec<usize> = (0..n).collect();
        Ok(Self::from_order(samples, &idx))
    }

    /// The split of `kind` (the seed only matters for [`SplitKind::Random`]).
    pub fn of_kind(
        samples: &Samples<'_>,
        kind: SplitKind,
        seed: u64,
    ) -> Result<Self, IdentifyError> {
        match kind {
            SplitKind::Time => Self::blocked(samples),
            SplitKind::Random => Self::new(samples, seed),
        }
    }

    fn from_order(samples: &Samples<'_>, idx: &[usize]) -> Self {
        let n = idx.len();
        let n_train = (n * 8) / 10;
        let n_val = (n - n_train) / 2;
        Self {
            train: SampleSet::gather(samples, &idx[..n_train]),
            validation: SampleSet::gather(samples, &idx[n_train..n_train + n_val]),
            test: SampleSet::gather(samples, &idx[n_train + n_val..]),
        }
    }
}

/// Torque prediction errors on one set, N*m.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Errors {
    /// Root-mean-square error over all joints and samples.
    pub rmse: f64,
    /// RMSE per joint.
    pub rmse_per_joint: Vec<f64>,
    /// `rmse / std(tau)` over all joints (std of the set's torques, pooled); `None` when the
    /// torques do not vary.
    pub relative: Option<f64>,
    /// Per-joint RMSE relative to that joint's torque standard deviation.
    pub relative_per_joint: Vec<Option<f64>>,
    /// The largest |predicted torque| over the set relative to the largest |measured torque|
    /// of the same joint, the worst joint (about 1 for a faithful model): a model that
    /// extrapolates wildly shows here before it shows in the RMSE. `None` when the measured
    /// torques are all zero (and in documents written before the field existed).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub peak_ratio: Option<f64>,
}

impl Errors {
    /// Errors of `model` on `samples`.
    pub fn of(model: &dyn InverseDynamics, samples: &Samples<'_>) -> Self {
        let n = samples.dof();
        let m = samples.len().max(1) as f64;
        let mut sse = vec![0.0; n];
        let mut sum = vec![0.0; n];
        let mut sum2 = vec![0.0; n];
        let mut lo = vec![f64::INFINITY; n];
        let mut hi = vec![f64::NEG_INFINITY; n];
        let mut peak = vec![0.0f64; n];
        let predicted = samples.predict(model);
        for (s, tau) in predicted.chunks_exact(n).enumerate() {
            let (_, _, _, measured) = samples.row(s);
            for i in 0..n {
                let e = tau[i] - measured[i];
                sse[i] += e * e;
                sum[i] += measured[i];
                sum2[i] += measured[i] * measured[i];
                lo[i] = lo[i].min(measured[i]);
                hi[i] = hi[i].max(measured[i]);
                peak[i] = peak[i].max(if tau[i].is_finite() {
                    tau[i].abs()
                } else {
                    f64::INFINITY
                });
            }
        }
        let peak_ratio = (0..n)
            .map(|i| (i, lo[i].abs().max(hi[i].abs())))
            .filter(|&(_, m)| m > 0.0)
            .map(|(i, m)| peak[i] / m)
            .fold(None, |a: Option<f64>, r| Some(a.map_or(r, |a| a.max(r))));
        let var: Vec<f64> = (0..n)
            .map(|i| (sum2[i] / m - (sum[i] / m).powi(2)).max(0.0))
            .collect();
        let rmse_per_joint: Vec<f64> = sse.iter().map(|s| (s / m).sqrt()).collect();
        let rmse = (sse.iter().sum::<f64>() / (m * n as f64)).sqrt();
        let pooled_std = (var.iter().sum::<f64>() / n as f64).sqrt();
        let relative_per_joint = rmse_per_joint
            .iter()
            .zip(&var)
            .map(|(r, v)| (*v > 0.0).then(|| r / v.sqrt()))
            .collect();
        Self {
            rmse,
            rmse_per_joint,
            relative: (pooled_std > 0.0).then(|| rmse / pooled_std),
            relative_per_joint,
            peak_ratio,
        }
    }
}

/// The paper's Table 2 row: errors on the three parts of the split.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Metrics {
    pub train: Errors,
    pub validation: Errors,
    pub test: Errors,
    /// Wall time of training, s.
    pub training_time_s: f64,
    /// How the sets were drawn (`time` or `random`); absent in documents written before the
    /// field existed, which all used the random split.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub split: Option<SplitKind>,
}

impl Metrics {
    pub fn of(model: &dyn InverseDynamics, split: &Split, training_time_s: f64) -> Self {
        Self {
            train: Errors::of(model, &split.train.view()),
            validation: Errors::of(model, &split.validation.view()),
            test: Errors::of(model, &split.test.view()),
            training_time_s,
            split: None,
        }
    }

    /// As [`of`](Self::of), recording the split's kind.
    pub fn of_split(
        model: &dyn InverseDynamics,
        split: &Split,
        kind: SplitKind,
        training_time_s: f64,
    ) -> Self {
        Self {
            split: Some(kind),
            ..Self::of(model, split, training_time_s)
        }
    }
}

#[cfg(test)]
mod tests;
