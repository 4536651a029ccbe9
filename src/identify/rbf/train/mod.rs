//! Training the RBF identifier with IWOA (or WOA): the paper's (12)-(13).
//!
//! Two encodings of a whale:
//!
//! * [`Encoding::Hybrid`] (default): the whale carries the nonlinear part of the three networks,
//!   `[n_M, n_C, n_G, log s_M, log s_C, log s_G, mix_M, mix_C, mix_G, log10 lambda, g_M, g_G]`:
//!   neuron counts, a spread scale and a kernel mix per network, the ridge regularisation and
//!   the sharpness of the input weights of the M and G layers (both functions of `q`):
//!   `w_d = r_d^g` from a relevance estimate `r` made before the search.
//!
//!   **Input relevance.** [`Relevance`]: a pilot least-squares fit on the training set (equal
//!   input weights) measures how much `M^` and `G^` change with each joint position; the fit
//!   is repeated with that estimate as input weights, which sharpens it, for a few rounds. On
//!   the reference robot it finds from data alone that `q1` enters neither `M` nor `G`
//!   (vertical first axis) and that `q6` barely matters. The whale then only chooses how far
//!   to trust it (`g = 0`: every joint alike; `g = 1`: proportional; `g = 2`: sharper). An
//!   earlier encoding searched the `n` weights freely; within the default budget the search
//!   did not find good ones (test error 3 % against 2 % and less with estimated weights).
//!
//!   Centres are the first `n` points of
//!   a farthest-point ordering of the (weighted) training inputs, so each prefix covers the
//!   data; neuron j's spread is `s` times the weighted distance to its nearest fellow centre; a
//!   fraction `mix` of the neurons is Gaussian, the rest inverse multiquadric. The C network
//!   may shrink to its bias neuron (`n_C = 0`) and the M network keeps at least half its
//!   largest size. With [`Mass::Chain`] (the default) `n_M` is the size of the M layer's first
//!   group; group `a` has `n_M / 2^a` neurons ([`chain_group_size`]), ignores `q_0 ..= q_a` and
//!   takes its centres and spreads in that metric ([`rbf::Mass`]). For each whale the output weights, which enter (8) linearly, are solved
//!   exactly by ridge least squares on the training set ([`rbf::fit_output_weights`]); the
//!   whale's fitness is the validation RMSE, so validation picks among candidates (training
//!   error alone would always prefer the largest, least regularised network). The test set is
//!   only reported. By default `C^` is the Christoffel form of `M^` ([`rbf::Coriolis`]);
//!   `G^` may be the gradient of a potential network instead of one output per joint
//!   ([`rbf::Gravity`], [`RbfSettings::gravity`]).
//!
//!   **Reduced search, full-size refinement.** The Gram matrix of the Christoffel form grows
//!   with the square of the M size, so the search runs with at most
//!   [`RbfSettings::search_m_neurons`] M-neurons (and, in the potential form, whose weights
//!   are shared by every joint's equation like M's, a G network reduced in the same
//!   proportion), and each whale may be fitted on an evenly
//!   spaced subset of the training set ([`RbfSettings::search_samples`]; the ridge term scales
//!   with the sample count, so lambda means the same). The best whale is then fitted on the
//!   whole training set with its M and G counts scaled up to the final size (same ordering, relative
//!   spreads, kernel mix, input weights and ridge) and refined there by coordinate sweeps
//!   ([`HybridObjective::fit_final`]): kernel mixes, spread scales, neuron counts, ridge and
//!   input-weight sharpness in turn, a step kept when it lowers the validation RMSE, within
//!   [`REFINE_MAX_FITS`] fits (a trial that leaves the M layer as it is reuses the best fit's
//!   M-side products, [`rbf::fit::FitParts`]). The search's small networks are a cheap but
//!   biased proxy: on the reference dataset they prefer inverse multiquadrics, narrow spreads
//!   and a heavy ridge, while the final networks do best with mostly Gaussian neurons about
//!   three to four centre spacings wide and a ridge near round-off (smooth functions are
//!   approximated best near the flat limit of the Gaussian). The refinement cut the default
//!   preset's noise-free test error from 1.83 % to 1.12 % of the torque's standard deviation
//!   (seed 7). Both stages report progress and can be cancelled.
//!
//!   **Potential gravity (opt-in).** With [`Gravity::Potential`] the search still judges whales
//!   with a per-joint G network (at the search's size a potential is a poor proxy: 120
//!   potential neurons fit the reference robot's true `G` to 0.41 N*m, 120 per-joint ones to
//!   0.097), with the G count in proportion to the final potential's; the final fit and the
//!   refinement use the potential. With the chain form of M and 480 potential neurons the
//!   default preset reached 1.30 / 1.31 / 1.30 / 1.29 % test error with 1 % torque noise on split
//!   seeds 7 / 1 / 2 / 3, against 1.32 / 1.27 / 1.36 / 1.39 % with the default 180-neuron
//!   per-joint network (with the shared M layer of before: 1.53 / 1.42 / 1.60 / 1.60 % against
//!   1.61 / 1.56 / 1.77 / 1.66 %). Searching with the potential itself failed on seed 2 (7.0 %,
//!   shared M). It is not the default because planning with it is about twice as slow.
//! * [`Encoding::Full`]: the paper's (12): fixed neuron counts, and every centre, spread, kernel
//!   choice and output weight in the whale; the fitness is (13), the training SSE (optionally on
//!   a mini-batch of J samples, the paper's "training count"). Kept for comparison: thousands of
//!   weights make this search slow and poor.
//!
//! Training stops at the iteration budget, after `patience` iterations without improvement, at
//! the time budget, or when cancelled.

use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use serde::{Deserialize, Serialize};

use super::{Coriolis, Gravity, Mass, Normalisation, RbfModel};
use crate::dynamics::InverseDynamics;
use crate::identify::rbf;
use crate::identify::{IdentifyError, SampleSet, Samples};
use crate::optim::{self, Algorithm, Iwoa, LambdaSchedule, Settings, Woa};

pub mod centres;
mod full;
mod hybrid;

use centres::Prepared;
pub use centres::{Relevance, chain_group_size, estimate_relevance};
use full::FullObjective;
pub use hybrid::{HybridObjective, REFINE_MAX_FITS};

/// How a whale encodes the networks.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default, utoipa::ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum Encoding {
    /// Nonlinear structure in the whale, output weights by least squares.
    #[default]
    Hybrid,
    /// Everything in the whale (the paper's (12)).
    Full,
}

/// Which swarm optimiser trains the networks.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Swarm {
    Iwoa,
    Woa,
}

/// Settings of RBF training, resolved (every field set).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RbfSettings {
    pub optimizer: Swarm,
    pub encoding: Encoding,
    /// Whales `Q`.
    pub population: usize,
    /// Iteration budget `Tmax`.
    pub iterations: usize,
    /// Singer map parameter (IWOA).
    pub mu: f64,
    /// IWOA's learning-target schedule.
    pub lambda_schedule: LambdaSchedule,
    /// Hybrid: largest neuron counts `[M, C, G]`; full: the fixed counts.
    pub neurons: [usize; 3],
    /// Whether the Coulomb-friction extension is part of the model.
    pub friction: bool,
    /// Hybrid: how `C^` is formed (the full encoding always uses the free network).
    #[serde(default)]
    pub coriolis: Coriolis,
    /// Hybrid: how `G^` is formed (the full encoding always uses the per-joint network).
    #[serde(default, skip_serializing_if = "Gravity::is_network")]
    pub gravity: Gravity,
    /// Hybrid: how `M^`'s neurons serve its entries (the full encoding always shares them).
    #[serde(default, skip_serializing_if = "Mass::is_shared")]
    pub mass: Mass,
    /// Hybrid: largest M network during the search (0 = `neurons[0]`). With the potential form
    /// of `G^` the G network is searched at the same fraction of `neurons[2]`. The best whale's
    /// networks are then enlarged in proportion to the final sizes, refitted and refined.
    #[serde(default)]
    pub search_m_neurons: usize,
    /// Hybrid: training samples each whale is fitted on during the search, evenly spaced over
    /// the (shuffled) training set (0 = all). The final model is refitted on all of them.
    #[serde(default)]
    pub search_samples: usize,
    /// Stop after this many iterations without improvement (0 = never).
    pub patience: usize,
    /// Full encoding: samples per fitness evaluation (0 = the whole training set).
    pub batch_size: usize,
    /// Wall-time budget, s (0 = none): the search stops at it, and the hybrid encoding's final
    /// refinement starts no new round of fits after it.
    pub time_budget_s: f64,
    pub seed: u64,
    /// Hybrid: the smallest `log10 lambda` the search and the refinement may choose (`None`:
    /// the search box's own floor, -14). [`ridge_floor`] ties it to the data's noise level.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub min_log10_ridge: Option<f64>,
}

/// Lowest and highest `log10 lambda` of the hybrid search box.
pub const LOG10_RIDGE_RANGE: [f64; 2] = [-14.0, -2.0];

/// The ridge floor tied to the noise level: `log10(sigma^2 / (S var(y)))` for noise `sigma`,
/// `S` training samples and target variance `var(y)`, the ridge of a Gaussian prior on the
/// output weights as wide as the targets' spread. Below it the least-squares weights fit the
/// noise with large cancelling weights, which is what makes a model explode off its data.
/// `None` when the figures are degenerate (no noise, no spread).
pub fn ridge_floor(sigma: f64, samples: usize, target_variance: f64) -> Option<f64> {
    let v = sigma * sigma / (samples.max(1) as f64 * target_variance);
    (v.is_finite() && v > 0.0).then(|| v.log10())
}

/// A noise estimate of a time-ordered residual `r` (row-major, `dof` per row): half the mean
/// squared difference of successive samples, capped by the residual's mean square (successive
/// differences also contain the signal's change, so this is an upper bound on the noise when
/// the residual is smooth in time and no worse than the residual's RMS otherwise).
pub fn noise_estimate(r: &[f64], dof: usize) -> f64 {
    let rows = r.len().checked_div(dof).unwrap_or(0);
    if rows < 2 {
        return 0.0;
    }
    let ms = r.iter().map(|v| v * v).sum::<f64>() / r.len() as f64;
    let mut d2 = 0.0;
    for k in 1..rows {
        for j in 0..dof {
            let d = r[k * dof + j] - r[(k - 1) * dof + j];
            d2 += d * d;
        }
    }
    let diff = d2 / (2.0 * ((rows - 1) * dof) as f64);
    diff.min(ms).sqrt()
}

impl RbfSettings {
    /// The service's default: trains on the 2000-sample reference dataset in under a minute on
    /// two cores (Christoffel form, chain-structured M searched at up to 24 first-group neurons
    /// on 800 of the training samples, then refitted and refined on all of them at up to 64).
    pub fn default_preset(optimizer: Swarm) -> Self {
        Self {
            optimizer,
            encoding: Encoding::Hybrid,
            population: 24,
            iterations: 15,
            mu: 1.03,
            lambda_schedule: LambdaSchedule::AsPrinted,
            neurons: [64, 8, 180],
            friction: true,
            coriolis: Coriolis::Christoffel,
            gravity: Gravity::Network,
            mass: Mass::Chain,
            search_m_neurons: 24,
            search_samples: 800,
            patience: 0,
            batch_size: 0,
            time_budget_s: 0.0,
            seed: 0,
            min_log10_ridge: None,
        }
    }

    /// The paper's settings: `Q = 200`, `Tmax = 400`, `mu = 1.03`.
    pub fn paper_preset(optimizer: Swarm) -> Self {
        Self {
            population: 200,
            iterations: 400,
            ..Self::default_preset(optimizer)
        }
    }

    /// Checks every field, naming the offending one.
    pub fn validate(&self) -> Result<(), IdentifyError> {
        let bad = |name: &str, reason: String| {
            Err(IdentifyError::InvalidSetting {
                name: name.into(),
                reason,
            })
        };
        use crate::identify::{MAX_TRAIN_ITERATIONS, MAX_TRAIN_POPULATION, MIN_TRAIN_POPULATION};
        if !(MIN_TRAIN_POPULATION..=MAX_TRAIN_POPULATION).contains(&self.population) {
            return bad(
                "population",
                format!(
                    "must be {MIN_TRAIN_POPULATION} to {MAX_TRAIN_POPULATION}, got {}",
                    self.population
                ),
            );
        }
        if !(1..=MAX_TRAIN_ITERATIONS).contains(&self.iterations) {
            return bad(
                "iterations",
                format!(
                    "must be 1 to {MAX_TRAIN_ITERATIONS}, got {}",
                    self.iterations
                ),
            );
        }
        if !(0.9..=1.08).contains(&self.mu) {
            return bad(
                "mu",
                format!(
                    "the Singer map is chaotic for 0.9 <= mu <= 1.08, got {}",
                    self.mu
                ),
            );
        }
        for (i, &n) in self.neurons.iter().enumerate() {
            if !(1..=rbf::MAX_NEURONS).contains(&n) {
                return bad(
                    &format!("neurons[{i}]"),
                    format!("must be 1 to {}, got {n}", rbf::MAX_NEURONS),
                );
            }
        }
        // The chain form's groups halve in size: at most twice the first group's neurons.
        if self.mass == Mass::Chain
            && self.encoding == Encoding::Hybrid
            && 2 * self.neurons[0] > rbf::MAX_NEURONS
        {
            return bad(
                "neurons[0]",
                format!(
                    "must be at most {} with the chain form of M (its groups total about \
                     twice the first), got {}",
                    rbf::MAX_NEURONS / 2,
                    self.neurons[0]
                ),
            );
        }
        if let Some(f) = self.min_log10_ridge
            && !f.is_finite()
        {
            return bad("min_log10_ridge", format!("must be finite, got {f}"));
        }
        if !(self.time_budget_s.is_finite()
            && (0.0..=crate::identify::MAX_TIME_BUDGET_S).contains(&self.time_budget_s))
        {
            return bad(
                "time_budget_s",
                format!(
                    "must be a finite number of seconds in [0, {}], got {:?}",
                    crate::identify::MAX_TIME_BUDGET_S,
                    self.time_budget_s
                ),
            );
        }
        Ok(())
    }

    fn algorithm(&self) -> Result<Algorithm, IdentifyError> {
        let setting = |e: optim::OptimError| IdentifyError::InvalidSetting {
            name: "mu".into(),
            reason: e.to_string(),
        };
        Ok(match self.optimizer {
            Swarm::Woa => Algorithm::Woa(Woa::default()),
            Swarm::Iwoa => Algorithm::Iwoa(
                Iwoa::default()
                    .with_mu(self.mu)
                    .map_err(setting)?
                    .with_lambda(self.lambda_schedule),
            ),
        })
    }
}

/// Progress of a training run, for a terminal or a job.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TrainingProgress {
    pub iteration: usize,
    pub total: usize,
    /// Best fitness so far, expressed as an RMSE in N*m (validation for hybrid, training for full).
    pub best_error: f64,
    pub evaluations: u64,
    pub elapsed_s: f64,
    /// The hybrid encoding's final refinement, once the search is over (`None` before).
    pub refinement: Option<RefinementProgress>,
}

/// Progress of the final refinement ([`HybridObjective::fit_final`]).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct RefinementProgress {
    /// Full-size fits made so far.
    pub fits: usize,
    /// The most it makes ([`REFINE_MAX_FITS`]); it stops earlier once a pass gains little.
    pub max_fits: usize,
    /// Seconds since the refinement started.
    pub elapsed_s: f64,
}

/// The outcome of RBF training.
#[derive(Debug, Clone)]
pub struct RbfTraining {
    pub model: RbfModel,
    /// Best fitness (RMSE, N*m) after each iteration.
    pub history: Vec<f64>,
    pub evaluations: u64,
    pub iterations: usize,
    pub termination: optim::Termination,
}

/// RMSE of a model over all joints and samples, N*m.
pub fn rmse(model: &dyn InverseDynamics, samples: &Samples<'_>) -> f64 {
    let n = samples.dof();
    let predicted = samples.predict(model);
    let mut sse = 0.0;
    for (s, tau) in predicted.chunks_exact(n).enumerate() {
        let (_, _, _, measured) = samples.row(s);
        for i in 0..n {
            let e = tau[i] - measured[i];
            sse += e * e;
        }
    }
    let value = (sse / (samples.len().max(1) * n) as f64).sqrt();
    if value.is_finite() {
        value
    } else {
        f64::INFINITY
    }
}

/// Velocity scale per joint: the rating when the robot has one, else the data's largest |qd|.
pub fn velocity_scales(ratings: &[Option<f64>], samples: &Samples<'_>) -> Vec<f64> {
    let n = samples.dof();
    let mut largest = vec![0.0f64; n];
    for s in 0..samples.len() {
        let (_, qd, _, _) = samples.row(s);
        for i in 0..n {
            largest[i] = largest[i].max(qd[i].abs());
        }
    }
    (0..n)
        .map(|i| match ratings.get(i).copied().flatten() {
            Some(r) => r,
            None if largest[i] > 0.0 => largest[i],
            None => 1.0,
        })
        .collect()
}

/// Trains an RBF model on `train`, choosing among candidates with `validation`.
pub fn train_rbf(
    norm: Normalisation,
    train: Samples<'_>,
    validation: Samples<'_>,
    settings: &RbfSettings,
    observer: &mut dyn FnMut(&TrainingProgress),
    cancel: Option<&AtomicBool>,
) -> Result<RbfTraining, IdentifyError> {
    settings.validate()?;
    let n = train.dof();
    if train.len() < 2 || validation.is_empty() {
        return Err(IdentifyError::TooFewSamples {
            got: train.len() + validation.len(),
            need: 10,
        });
    }
    let mut opt_settings = Settings::new(settings.population, settings.iterations)
        .map_err(|e| IdentifyError::InvalidSetting {
            name: "population".into(),
            reason: e.to_string(),
        })?
        .with_seed(settings.seed);
    if let Some(budget) = crate::identify::time_budget(settings.time_budget_s) {
        opt_settings =
            opt_settings
                .with_time_budget(budget)
                .map_err(|e| IdentifyError::InvalidSetting {
                    name: "time_budget_s".into(),
                    reason: e.to_string(),
                })?;
    }
    let algorithm = settings.algorithm()?;
    let stop = AtomicBool::new(false);
    let mut best_seen = f64::INFINITY;
    let mut since_improvement = 0usize;
    let patience = settings.patience;
    let mut watch = |p: &optim::Progress| {
        observer(&TrainingProgress {
            iteration: p.iteration,
            total: p.max_iterations,
            best_error: p.best_value,
            evaluations: p.evaluations,
            elapsed_s: p.elapsed.as_secs_f64(),
            refinement: None,
        });
        if p.best_value < best_seen * (1.0 - 1e-9) {
            best_seen = p.best_value;
            since_improvement = 0;
        } else {
            since_improvement += 1;
        }
        let cancelled = cancel.is_some_and(|c| c.load(Ordering::Relaxed));
        if cancelled || (patience > 0 && since_improvement >= patience) {
            stop.store(true, Ordering::Relaxed);
        }
    };
    let neurons = settings.neurons;
    let started = Instant::now();
    // Final-refinement fits (hybrid), counted with the search's evaluations.
    let mut refine_fits = 0usize;
    let result;
    let model = match settings.encoding {
        Encoding::Hybrid => {
            let objective = HybridObjective::new(norm, train, validation, settings);
            let bounds = objective.bounds()?;
            result = optim::minimize(
                &algorithm,
                &objective,
                &bounds,
                &opt_settings,
                &mut watch,
                Some(&stop),
            )
            .map_err(|e| IdentifyError::Numerical(e.to_string()))?;
            // The final refits cost several whales' worth: skip them when cancelled.
            if cancel.is_some_and(|c| c.load(Ordering::Relaxed)) {
                return Err(IdentifyError::Cancelled);
            }
            // The refinement reports at the search's last iteration; it stops when cancelled
            // or when the wall-time budget (which covers both stages) is spent.
            let (iteration, evaluations) = (result.iterations, result.evaluations);
            let budget = settings.time_budget_s;
            let refine_fits_seen = std::cell::Cell::new(0usize);
            let refine_started = Instant::now();
            let mut refine_progress = |fits: usize, best: f64| {
                refine_fits_seen.set(fits);
                let elapsed_s = started.elapsed().as_secs_f64();
                observer(&TrainingProgress {
                    iteration,
                    total: settings.iterations,
                    best_error: best,
                    evaluations: evaluations + fits as u64,
                    elapsed_s,
                    refinement: Some(RefinementProgress {
                        fits,
                        max_fits: REFINE_MAX_FITS,
                        elapsed_s: refine_started.elapsed().as_secs_f64(),
                    }),
                });
                let cancelled = cancel.is_some_and(|c| c.load(Ordering::Relaxed));
                !(cancelled || (budget > 0.0 && elapsed_s >= budget))
            };
            let model = objective.fit_final(&result.best_x, &mut refine_progress)?;
            refine_fits = refine_fits_seen.get();
            model
        }
        Encoding::Full => {
            let prep = Prepared::new(norm, train, validation, 1, settings.friction);
            let batch_len = if settings.batch_size == 0 {
                train.len()
            } else {
                settings.batch_size.min(train.len())
            };
            let indices: Vec<usize> = (0..batch_len)
                .map(|i| i * train.len() / batch_len)
                .collect();
            let batch = SampleSet::gather(&train, &indices);
            let weight_bound = batch.tau.iter().fold(1.0f64, |m, t| m.max(t.abs()));
            let objective = FullObjective {
                prep,
                counts: neurons,
                weight_bound,
                batch,
            };
            let bounds = objective.bounds()?;
            result = optim::minimize(
                &algorithm,
                &objective,
                &bounds,
                &opt_settings,
                &mut watch,
                Some(&stop),
            )
            .map_err(|e| IdentifyError::Numerical(e.to_string()))?;
            objective.decode(&result.best_x)?
        }
    };
    if cancel.is_some_and(|c| c.load(Ordering::Relaxed)) {
        return Err(IdentifyError::Cancelled);
    }
    debug_assert_eq!(model.dof(), n);
    Ok(RbfTraining {
        model,
        history: result.history,
        evaluations: result.evaluations + refine_fits as u64,
        iterations: result.iterations,
        termination: result.termination,
    })
}
#[cfg(test)]
mod tests;
