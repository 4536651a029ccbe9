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
//!   [`REFINE_MAX_FITS`] fits. The search's small networks are a cheap but biased proxy: on
//!   the reference dataset they prefer inverse multiquadrics, narrow spreads and a heavy ridge,
//!   while the final networks do best with mostly Gaussian neurons about three to four centre
//!   spacings wide and a ridge near round-off (smooth functions are approximated best near the
//!   flat limit of the Gaussian). The refinement cut the default preset's noise-free test
//!   error from 1.83 % to 1.12 % of the torque's standard deviation (seed 7). Both stages
//!   report progress and can be cancelled.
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
use std::time::{Duration, Instant};

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::rbf::{
    self, Coriolis, Gravity, HiddenLayer, Kernel, Mass, Normalisation, RbfModel, RbfParams,
    Structure,
};
use super::{IdentifyError, SampleSet, Samples};
use crate::dynamics::InverseDynamics;
use crate::optim::{self, Algorithm, Bounds, Iwoa, LambdaSchedule, Objective, Settings, Woa};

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

/// Training inputs shared by all whales.
struct Prepared<'a> {
    dof: usize,
    norm: Normalisation,
    train: Samples<'a>,
    validation: Samples<'a>,
    /// Normalised training inputs: `x_q` rows and `[x_q, x_v]` rows.
    xq: Vec<f64>,
    xc: Vec<f64>,
    order_c: Vec<usize>,
    friction: bool,
}

impl<'a> Prepared<'a> {
    fn new(
        norm: Normalisation,
        train: Samples<'a>,
        validation: Samples<'a>,
        max_c: usize,
        friction: bool,
    ) -> Self {
        let n = train.dof();
        let s = train.len();
        let mut xq = vec![0.0; s * n];
        let mut xc = vec![0.0; s * 2 * n];
        for i in 0..s {
            let (q, qd, _, _) = train.row(i);
            norm.apply(
                q,
                qd,
                &mut xq[i * n..(i + 1) * n],
                &mut xc[i * 2 * n..(i + 1) * 2 * n],
            );
        }
        let (order_c, _) = rbf::farthest_point_order(&xc, 2 * n, max_c);
        Self {
            dof: n,
            norm,
            train,
            validation,
            xq,
            xc,
            order_c,
            friction,
        }
    }

    /// The C layer: the first `count` points of the farthest-point ordering of `[x_q, x_v]`.
    fn c_layer(&self, count: usize, log_scale: f64, mix: f64) -> HiddenLayer {
        let dim = 2 * self.dof;
        let count = count.min(self.order_c.len());
        layer_from_order(
            &self.xc,
            dim,
            &self.order_c[..count],
            log_scale,
            mix,
            Vec::new(),
        )
    }

    /// The farthest-point ordering of the training positions under the input weights `w`.
    fn q_order(&self, w: &[f64], count: usize) -> Vec<usize> {
        let n = self.dof;
        let weighted: Vec<f64> = self
            .xq
            .chunks_exact(n)
            .flat_map(|x| x.iter().zip(w).map(|(a, b)| a * b))
            .collect();
        rbf::farthest_point_order(&weighted, n, count).0
    }
}

/// A layer with centres `points[order]`; neuron j's spread is `exp(log_scale)` times the
/// (weighted) distance to its nearest fellow centre; a fraction `mix` of the neurons is
/// Gaussian, the rest inverse multiquadric.
fn layer_from_order(
    points: &[f64],
    dim: usize,
    order: &[usize],
    log_scale: f64,
    mix: f64,
    input_weights: Vec<f64>,
) -> HiddenLayer {
    let count = order.len();
    let centres: Vec<f64> = order
        .iter()
        .flat_map(|&i| points[i * dim..(i + 1) * dim].iter().copied())
        .collect();
    let w = |d: usize| input_weights.get(d).copied().unwrap_or(1.0);
    let scale = log_scale.exp();
    let spreads = (0..count)
        .map(|j| {
            let cj = &centres[j * dim..(j + 1) * dim];
            let nearest = (0..count)
                .filter(|&k| k != j)
                .map(|k| {
                    let ck = &centres[k * dim..(k + 1) * dim];
                    (0..dim)
                        .map(|d| (w(d) * (cj[d] - ck[d])).powi(2))
                        .sum::<f64>()
                })
                .fold(f64::INFINITY, f64::min)
                .sqrt();
            // A lone centre spans the unit box.
            let d = if nearest.is_finite() {
                nearest
            } else {
                (0..dim).map(|d| w(d) * w(d)).sum::<f64>().sqrt()
            };
            scale * d.max(1e-3)
        })
        .collect();
    // Golden-ratio sequence: the kernel types are spread evenly over the ordering.
    let kernels = (0..count)
        .map(|j| {
            let h = ((j + 1) as f64 * 0.618_033_988_749_895).fract();
            if h < mix {
                Kernel::Gaussian
            } else {
                Kernel::InverseMultiquadric
            }
        })
        .collect();
    HiddenLayer {
        dim,
        centres,
        spreads,
        kernels,
        input_weights,
    }
}

/// Neurons of chain group `a` ([`Mass::Chain`]) for `count` neurons in group 0: halved from
/// group to group (entries further down the chain depend on fewer joints), at least one.
pub fn chain_group_size(count: usize, a: usize) -> usize {
    (count >> a.min(usize::BITS as usize - 1)).max(1)
}

/// The M layer of [`Mass::Chain`]: for each triangle row `a < n - 1` a group of
/// [`chain_group_size`] neurons whose input weights are `weights` with `q_0 ..= q_a` zeroed,
/// centres a farthest-point ordering of the training inputs in that metric and spreads `exp
/// (log_scale)` times the group's nearest-centre distance (the last row, `M_(n-1)(n-1)`, is
/// constant and served by the bias alone). Each neuron carries its group's weights.
fn chain_layer(
    prep: &Prepared<'_>,
    count: usize,
    log_scale: f64,
    mix: f64,
    weights: &[f64],
) -> HiddenLayer {
    let n = prep.dof;
    let mut layer = HiddenLayer {
        dim: n,
        centres: Vec::new(),
        spreads: Vec::new(),
        kernels: Vec::new(),
        input_weights: Vec::new(),
    };
    for a in 0..n.saturating_sub(1) {
        let w: Vec<f64> = (0..n)
            .map(|d| if d <= a { 0.0 } else { weights[d] })
            .collect();
        let order = prep.q_order(&w, chain_group_size(count, a));
        let group = layer_from_order(&prep.xq, n, &order, log_scale, mix, w.clone());
        for _ in 0..group.neurons() {
            layer.input_weights.extend(&w);
        }
        layer.centres.extend(group.centres);
        layer.spreads.extend(group.spreads);
        layer.kernels.extend(group.kernels);
    }
    layer
}

/// How much each joint position matters to `M^(q)` and to `G^(q)`, in `[0, 1]` (the largest
/// is 1), estimated from the training data alone by a pilot least-squares fit.
#[derive(Debug, Clone, PartialEq)]
pub struct Relevance {
    pub m: Vec<f64>,
    pub g: Vec<f64>,
}

impl Relevance {
    /// Input weights `r_d^gamma`: `gamma = 0` treats every input alike, larger values trust the
    /// estimate more (an input of relevance 0 is ignored for any `gamma > 0`).
    pub fn weights(&self, r: &[f64], gamma: f64) -> Vec<f64> {
        r.iter()
            .map(|&v| if gamma <= 0.0 { 1.0 } else { v.powf(gamma) })
            .collect()
    }
}

/// Rounds of [`input_relevance`]: a pilot fit with equal input weights, then refits with the
/// latest estimate as weights (each sharpens it: an irrelevant input no longer aliases).
const RELEVANCE_ROUNDS: usize = 4;
/// Samples the sensitivities of [`input_relevance`] are averaged over (at most).
const RELEVANCE_SAMPLES: usize = 400;

/// Estimates how much each joint position matters to `M^` and `G^` before the search.
///
/// A pilot model (the search's largest M and half its largest G network, C reduced to its bias,
/// fixed mid-range spreads and a light ridge) is fitted to the training set, and the relevance
/// of input `d` is the RMS over training states of its sensitivities,
/// `||(dM^/dx_d) qdd||` for M and `||dG^/dx_d||` for G (central differences in the normalised
/// input `x_d`), each scaled so that the largest is 1. Further rounds refit with the estimate
/// as input weights and measure again. For a serial arm this finds, from data alone, that the
/// first joint does not enter `M` (nor `G` when its axis is vertical) and how little the wrist
/// does. Only the training set is used; if a fit fails, the estimate so far (at first, equal
/// relevance) is kept.
fn input_relevance(
    prep: &Prepared<'_>,
    max: [usize; 3],
    coriolis: Coriolis,
    gravity: Gravity,
) -> Relevance {
    let n = prep.dof;
    let mut relevance = Relevance {
        m: vec![1.0; n],
        g: vec![1.0; n],
    };
    let (nm, ng) = (max[0].max(1), (max[2] / 2).max(1));
    let log_scale = 2f64.ln();
    for _ in 0..RELEVANCE_ROUNDS {
        let (wm, wg) = (relevance.m.clone(), relevance.g.clone());
        let order_m = prep.q_order(&wm, nm);
        let order_g = prep.q_order(&wg, ng);
        let structure = Structure {
            m: layer_from_order(&prep.xq, n, &order_m, log_scale, 0.5, wm),
            c: prep.c_layer(0, 0.0, 0.5),
            g: layer_from_order(&prep.xq, n, &order_g, log_scale, 0.5, wg),
            friction: prep.friction,
            coriolis,
            gravity,
            m_chain: false,
        };
        let Ok(model) = rbf::fit_output_weights(&structure, &prep.norm, &prep.train, 1e-6) else {
            break;
        };
        match sensitivities(&model, &prep.norm, &prep.train) {
            Some(r) => relevance = r,
            None => break,
        }
    }
    relevance
}

/// The pilot least-squares estimate of [`Relevance`] on `train` for networks of at most `max` neurons `[M, C, G]`.
pub fn estimate_relevance(
    norm: Normalisation,
    train: Samples<'_>,
    max: [usize; 3],
    friction: bool,
    coriolis: Coriolis,
    gravity: Gravity,
) -> Relevance {
    let prep = Prepared::new(norm, train, train, max[1], friction);
    input_relevance(&prep, max, coriolis, gravity)
}

/// The sensitivities of a fitted model's `M^` and `G^` to each normalised position input (see
/// [`input_relevance`]), scaled to a largest value of 1; `None` if either vanishes.
fn sensitivities(
    model: &RbfModel,
    norm: &Normalisation,
    samples: &Samples<'_>,
) -> Option<Relevance> {
    const H: f64 = 1e-4;
    let n = samples.dof();
    let count = samples.len().min(RELEVANCE_SAMPLES);
    let (mut sm, mut sg) = (vec![0.0; n], vec![0.0; n]);
    let mut q_shift = vec![0.0; n];
    for k in 0..count {
        let (q, _, qdd, _) = samples.row(k * samples.len() / count);
        for d in 0..n {
            let step = H * norm.q_half_range[d];
            q_shift.copy_from_slice(q);
            q_shift[d] = q[d] + step;
            let (mp, gp) = (model.mass_matrix(&q_shift), model.gravity(&q_shift));
            q_shift[d] = q[d] - step;
            let (mm, gm) = (model.mass_matrix(&q_shift), model.gravity(&q_shift));
            for i in 0..n {
                let dm: f64 = (0..n)
                    .map(|j| (mp[i * n + j] - mm[i * n + j]) * qdd[j])
                    .sum::<f64>()
                    / (2.0 * H);
                let dg = (gp[i] - gm[i]) / (2.0 * H);
                sm[d] += dm * dm;
                sg[d] += dg * dg;
            }
        }
    }
    let scaled = |s: Vec<f64>| {
        let r: Vec<f64> = s.iter().map(|v| v.sqrt()).collect();
        let top = r.iter().fold(0.0f64, |a, &b| a.max(b));
        (top > 0.0 && top.is_finite()).then(|| r.iter().map(|v| v / top).collect::<Vec<f64>>())
    };
    Some(Relevance {
        m: scaled(sm)?,
        g: scaled(sg)?,
    })
}

/// Hybrid encoding: `[n_M, n_C, n_G, log s_M, log s_C, log s_G, mix_M, mix_C, mix_G, log10 l,
/// w_1 .. w_n]`, the last `n` the input weights of the M and G layers. Its value (the fitness)
/// is the validation RMSE of the networks with least-squares output weights.
pub struct HybridObjective<'a> {
    prep: Prepared<'a>,
    /// Relevance of each joint position for `M^` and `G^`, estimated before the search.
    relevance: Relevance,
    /// Largest counts during the search.
    max: [usize; 3],
    /// Largest M and G counts of the final model.
    final_m: usize,
    final_g: usize,
    /// Training samples the search fits on (a subsample of the training set), if not all.
    search_train: Option<SampleSet>,
    coriolis: Coriolis,
    gravity: Gravity,
    mass: Mass,
    /// Lowest `log10 lambda` of the search box.
    ridge_floor: f64,
}

impl<'a> HybridObjective<'a> {
    /// The objective [`train_rbf`] minimises for the hybrid encoding (public for benchmarks).
    pub fn new(
        norm: Normalisation,
        train: Samples<'a>,
        validation: Samples<'a>,
        settings: &RbfSettings,
    ) -> Self {
        let prep = Prepared::new(
            norm,
            train,
            validation,
            settings.neurons[1],
            settings.friction,
        );
        let [m, c, g] = settings.neurons;
        let search_m = match settings.search_m_neurons {
            0 => m,
            s => s.min(m),
        };
        // A potential needs about four times the neurons of the per-joint network the search
        // uses for G (see `decode_with`): its G count is searched in proportion, like M's.
        let search_g = match settings.gravity {
            Gravity::Potential if search_m < m => (g * search_m).div_ceil(m).max(1),
            _ => g,
        };
        let relevance = input_relevance(
            &prep,
            [search_m, c, search_g],
            settings.coriolis,
            Gravity::Network,
        );
        let sub = settings.search_samples;
        let search_train = (sub > 0 && sub < train.len()).then(|| {
            let idx: Vec<usize> = (0..sub).map(|i| i * train.len() / sub).collect();
            SampleSet::gather(&train, &idx)
        });
        HybridObjective {
            search_train,
            prep,
            relevance,
            max: [search_m, c, search_g],
            final_m: m,
            final_g: g,
            coriolis: settings.coriolis,
            gravity: settings.gravity,
            mass: settings.mass,
            // At least one decade of the box stays searchable.
            ridge_floor: settings.min_log10_ridge.map_or(LOG10_RIDGE_RANGE[0], |f| {
                f.clamp(LOG10_RIDGE_RANGE[0], LOG10_RIDGE_RANGE[1] - 1.0)
            }),
        }
    }
}

impl HybridObjective<'_> {
    const BASE_DIM: usize = 10;
    /// Largest exponent of the relevance-derived input weights.
    const MAX_SHARPNESS: f64 = 2.0;

    fn dimension(&self) -> usize {
        Self::BASE_DIM + 2
    }

    /// The relevance estimate the input weights derive from.
    pub fn relevance(&self) -> &Relevance {
        &self.relevance
    }

    /// The search box.
    pub fn bounds(&self) -> Result<Bounds, IdentifyError> {
        // The C network may shrink to its bias neuron (a constant viscous-friction matrix); the
        // M network, the dominant and hardest term, keeps at least half its largest size.
        let mut lo = vec![(self.max[0] / 2).max(1) as f64 - 0.499, -0.499, 0.5];
        let mut hi: Vec<f64> = self.max.iter().map(|&m| m as f64 + 0.499).collect();
        // Spreads up to five centre spacings (wider Gaussians make the least-squares system
        // ill-conditioned), and a ridge from near round-off (the smooth dynamics of a noise-free
        // dataset want almost none) to heavy.
        lo.extend([0.5f64.ln(); 3]);
        hi.extend([5.0f64.ln(); 3]);
        lo.extend([0.0; 3]);
        hi.extend([1.0; 3]);
        lo.push(self.ridge_floor);
        hi.push(LOG10_RIDGE_RANGE[1]);
        lo.extend([0.0; 2]);
        hi.extend([Self::MAX_SHARPNESS; 2]);
        Bounds::new(lo, hi).map_err(|e| IdentifyError::Numerical(e.to_string()))
    }

    /// The networks and the ridge coefficient a whale encodes.
    pub fn decode(&self, x: &[f64]) -> (Structure, f64) {
        self.decode_with(x, false)
    }

    /// As [`decode`](Self::decode); with `final_size`, the networks of the final model (M and
    /// G counts scaled up, G in its final form).
    fn decode_with(&self, x: &[f64], final_size: bool) -> (Structure, f64) {
        let counts = self.search_counts(x);
        let [nm, nc, ng] = counts;
        let (nm, ng) = if final_size {
            self.final_counts(counts)
        } else {
            (nm, ng)
        };
        let n = self.prep.dof;
        let wm = self.relevance.weights(&self.relevance.m, x[Self::BASE_DIM]);
        let wg = self
            .relevance
            .weights(&self.relevance.g, x[Self::BASE_DIM + 1]);
        let order_g = self.prep.q_order(&wg, ng);
        let m = match self.mass {
            Mass::Shared => {
                let order_m = self.prep.q_order(&wm, nm);
                layer_from_order(&self.prep.xq, n, &order_m, x[3], x[6], wm)
            }
            Mass::Chain => chain_layer(&self.prep, nm, x[3], x[6], &wm),
        };
        let structure = Structure {
            m,
            c: self.prep.c_layer(nc, x[4], x[7]),
            g: layer_from_order(&self.prep.xq, n, &order_g, x[5], x[8], wg),
            friction: self.prep.friction,
            coriolis: self.coriolis,
            // The search judges G with the per-joint network whatever the final form: at the
            // search's size it is the faithful proxy (a 120-neuron potential fits the true G
            // of the reference robot only to 0.41 N*m, 120 per-joint neurons to 0.097).
            gravity: if final_size {
                self.gravity
            } else {
                Gravity::Network
            },
            m_chain: self.mass == Mass::Chain,
        };
        (structure, 10f64.powf(x[9]))
    }

    /// The model a whale encodes, output weights solved on the search's training samples.
    pub fn fit(&self, x: &[f64]) -> Result<RbfModel, IdentifyError> {
        let (structure, lambda) = self.decode(x);
        match &self.search_train {
            Some(set) => rbf::fit_output_weights(&structure, &self.prep.norm, &set.view(), lambda),
            None => rbf::fit_output_weights(&structure, &self.prep.norm, &self.prep.train, lambda),
        }
    }

    /// The final model of the best whale, fitted on the whole training set.
    ///
    /// The whale's M and G counts are scaled from the search's sizes up to the final ones (same centre
    /// ordering, relative spreads, kernel mix, input weights and ridge). The search judged its
    /// whales on smaller networks and fewer samples, so the winner is then refined at the final
    /// size by coordinate sweeps (`REFINE_MOVES`): for the kernel mixes, the C network's size,
    /// the spread scales, the M and G neuron counts, the ridge and the input-weight sharpness in
    /// turn, a few values around
    /// the current one are fitted (in parallel), and a step that lowers the validation RMSE is
    /// kept and followed further the same way. The sweep repeats while a pass gains more than
    /// 1 %, within [`REFINE_MAX_FITS`] fits. Every choice is made on the validation set; the
    /// test set is never seen.
    ///
    /// `progress` is called after every round of fits with the number of fits so far and the
    /// best validation RMSE; returning `false` stops the refinement.
    pub fn fit_final(
        &self,
        x: &[f64],
        progress: &mut dyn FnMut(usize, f64) -> bool,
    ) -> Result<RbfModel, IdentifyError> {
        let Some((best_e, best_model)) = self.fit_on_train(x) else {
            return self.fit(x);
        };
        let Ok(bounds) = self.bounds() else {
            return Ok(best_model);
        };
        let mut r = Refinement {
            objective: self,
            bounds,
            best_x: x.to_vec(),
            best_e,
            best_model,
            tried: vec![x.to_vec()],
            stopped: !progress(1, best_e),
        };
        for _ in 0..REFINE_PASSES {
            let start = r.best_e;
            for &(coord, kind) in REFINE_MOVES {
                r.line(coord, kind, progress);
            }
            if r.stopped || r.best_e > start * (1.0 - REFINE_MIN_GAIN) {
                break;
            }
        }
        Ok(r.best_model)
    }

    /// The M and G counts of the final model for a whale's search-sized counts: each scaled
    /// in proportion from the search's largest size to the final one.
    fn final_counts(&self, [nm, _, ng]: [usize; 3]) -> (usize, usize) {
        let scale = |k: usize, max: usize, fin: usize| {
            if fin > max {
                (k * fin).div_ceil(max).min(fin)
            } else {
                k
            }
        };
        (
            scale(nm, self.max[0], self.final_m),
            scale(ng, self.max[2], self.final_g),
        )
    }

    /// The neuron counts `[M, C, G]` a whale encodes at the search's sizes (the M network keeps
    /// at least half its largest size, C may shrink to its bias neuron, G keeps one neuron).
    fn search_counts(&self, x: &[f64]) -> [usize; 3] {
        let count = |v: f64, min: usize, max: usize| (v.round().max(0.0) as usize).clamp(min, max);
        [
            count(x[0], (self.max[0] / 2).max(1), self.max[0]),
            count(x[1], 0, self.max[1]),
            count(x[2], 1, self.max[2]),
        ]
    }

    /// The whale `x` at the final M and G sizes fitted on the whole training set, with its
    /// validation RMSE; `None` if the fit fails.
    fn fit_on_train(&self, x: &[f64]) -> Option<(f64, RbfModel)> {
        let (structure, lambda) = self.decode_with(x, true);
        let model =
            rbf::fit_output_weights(&structure, &self.prep.norm, &self.prep.train, lambda).ok()?;
        Some((rmse(&model, &self.prep.validation), model))
    }
}

/// State of [`HybridObjective::fit_final`]'s coordinate sweeps.
struct Refinement<'o, 'a> {
    objective: &'o HybridObjective<'a>,
    bounds: Bounds,
    best_x: Vec<f64>,
    best_e: f64,
    best_model: RbfModel,
    /// Whales fitted so far (clamping and later passes can repeat one).
    tried: Vec<Vec<f64>>,
    stopped: bool,
}

impl Refinement<'_, '_> {
    /// Fits the best whale with coordinate `coord` set to each of `values` (in parallel) and
    /// keeps the best if it improves. Returns the number of fits made.
    fn try_values(
        &mut self,
        coord: usize,
        values: &[f64],
        progress: &mut dyn FnMut(usize, f64) -> bool,
    ) -> usize {
        let (lo, hi) = (self.bounds.lower()[coord], self.bounds.upper()[coord]);
        let budget = REFINE_MAX_FITS.saturating_sub(self.tried.len());
        let mut trials: Vec<Vec<f64>> = Vec::new();
        for v in values {
            let mut t = self.best_x.clone();
            t[coord] = v.clamp(lo, hi);
            if !self.tried.contains(&t) && !trials.contains(&t) && trials.len() < budget {
                trials.push(t);
            }
        }
        if self.stopped || trials.is_empty() {
            return 0;
        }
        self.tried.extend(trials.iter().cloned());
        let count = trials.len();
        let fitted: Vec<(Vec<f64>, f64, RbfModel)> = trials
            .into_par_iter()
            .filter_map(|t| {
                let (e, model) = self.objective.fit_on_train(&t)?;
                Some((t, e, model))
            })
            .collect();
        // In trial order, so ties (and the result) do not depend on thread timing.
        for (t, e, model) in fitted {
            if e < self.best_e {
                (self.best_x, self.best_e, self.best_model) = (t, e, model);
            }
        }
        self.stopped = !progress(self.tried.len(), self.best_e);
        count
    }

    /// One coordinate: the move's values; for offsets, after a step that improved, two
    /// further steps the same way per round while the farthest one is the best (the optimum
    /// along the coordinate is not bracketed yet).
    fn line(&mut self, coord: usize, kind: Move, progress: &mut dyn FnMut(usize, f64) -> bool) {
        let from = self.best_x[coord];
        let (lo, hi) = (self.bounds.lower()[coord], self.bounds.upper()[coord]);
        self.try_values(coord, &kind.values(from, lo, hi), progress);
        let Move::Offsets(_) = kind else { return };
        let step = self.best_x[coord] - from;
        if step == 0.0 {
            return;
        }
        for _ in 1..REFINE_MAX_ROUNDS {
            let here = self.best_x[coord];
            let farthest =
                (here + 2.0 * step).clamp(self.bounds.lower()[coord], self.bounds.upper()[coord]);
            if self.try_values(coord, &[here + step, here + 2.0 * step], progress) == 0
                || self.best_x[coord] != farthest
            {
                return;
            }
        }
    }
}

/// How the final refinement varies one whale coordinate.
#[derive(Debug, Clone, Copy)]
enum Move {
    /// Add each offset.
    Offsets(&'static [f64]),
    /// Try each point of the search interval `[lo, hi]` at these fractions of its width.
    Fractions(&'static [f64]),
}

impl Move {
    fn values(self, current: f64, lo: f64, hi: f64) -> Vec<f64> {
        match self {
            Move::Offsets(d) => d.iter().map(|d| current + d).collect(),
            Move::Fractions(f) => f.iter().map(|f| lo + f * (hi - lo)).collect(),
        }
    }
}

/// The final refinement's sweep, in order: `(whale coordinate, move)`: the kernel mixes of M
/// and G, the C network's size (with the Christoffel form its residual rarely earns its
/// weights), the M and G spread scales, their neuron counts (the M count in the search's
/// units), the ridge (`log10 lambda`), the input-weight sharpness, and the ridge again (every
/// other choice shifts its best value).
const REFINE_MOVES: &[(usize, Move)] = &[
    (6, Move::Fractions(&[0.0, 0.5, 1.0])),
    (8, Move::Fractions(&[0.0, 0.5, 1.0])),
    (1, Move::Fractions(&[0.0, 0.5, 1.0])),
    (3, Move::Offsets(&[-0.3, 0.3])),
    (5, Move::Offsets(&[-0.3, 0.3])),
    (0, Move::Offsets(&[-3.0, 3.0])),
    (2, Move::Offsets(&[-15.0, 15.0])),
    (9, Move::Offsets(&[-1.0, 1.0])),
    (10, Move::Offsets(&[-0.3, 0.3])),
    (11, Move::Offsets(&[-0.3, 0.3])),
    (9, Move::Offsets(&[-1.0, 1.0])),
];

/// Most fits of the final refinement (each costs about one second for the default preset's
/// final networks on the reference dataset).
pub const REFINE_MAX_FITS: usize = 40;

/// Most passes of the final refinement's sweep.
const REFINE_PASSES: usize = 3;

/// Another pass of the final refinement only if the last one lowered the validation RMSE by
/// more than this fraction.
const REFINE_MIN_GAIN: f64 = 0.01;

/// Most rounds of fits per coordinate in the final refinement (the first round tries the
/// move's values; each later one two further steps in the direction that improved).
const REFINE_MAX_ROUNDS: usize = 4;

impl Objective for HybridObjective<'_> {
    fn dim(&self) -> usize {
        self.dimension()
    }

    fn value(&self, x: &[f64]) -> f64 {
        match self.fit(x) {
            Ok(model) => rmse(&model, &self.prep.validation),
            Err(_) => f64::INFINITY,
        }
    }
}

/// Full encoding: fixed counts; per network centres, log spreads, kernel indices, weights.
struct FullObjective<'a> {
    prep: Prepared<'a>,
    counts: [usize; 3],
    weight_bound: f64,
    batch: SampleSet,
}

impl FullObjective<'_> {
    fn outputs(&self) -> [usize; 3] {
        let n = self.prep.dof;
        [rbf::tri_len(n), n * n, n]
    }

    fn dims(&self) -> [usize; 3] {
        [self.prep.dof, 2 * self.prep.dof, self.prep.dof]
    }

    fn bounds(&self) -> Result<Bounds, IdentifyError> {
        let (mut lo, mut hi) = (Vec::new(), Vec::new());
        for net in 0..3 {
            let (n, d, o) = (self.counts[net], self.dims()[net], self.outputs()[net]);
            lo.extend(std::iter::repeat_n(-1.2, n * d));
            hi.extend(std::iter::repeat_n(1.2, n * d));
            lo.extend(std::iter::repeat_n(0.05f64.ln(), n));
            hi.extend(std::iter::repeat_n(3.0f64.ln(), n));
            lo.extend(std::iter::repeat_n(0.0, n));
            hi.extend(std::iter::repeat_n(Kernel::ALL.len() as f64 - 1e-9, n));
            lo.extend(std::iter::repeat_n(-self.weight_bound, (n + 1) * o));
            hi.extend(std::iter::repeat_n(self.weight_bound, (n + 1) * o));
        }
        if self.prep.friction {
            let nn = self.prep.dof * self.prep.dof;
            lo.extend(std::iter::repeat_n(-self.weight_bound, nn));
            hi.extend(std::iter::repeat_n(self.weight_bound, nn));
        }
        Bounds::new(lo, hi).map_err(|e| IdentifyError::Numerical(e.to_string()))
    }

    fn decode(&self, x: &[f64]) -> Result<RbfModel, IdentifyError> {
        let mut at = 0;
        let mut take = |len: usize| {
            let s = &x[at..at + len];
            at += len;
            s
        };
        let mut layers = Vec::new();
        let mut weights = Vec::new();
        for net in 0..3 {
            let (n, d, o) = (self.counts[net], self.dims()[net], self.outputs()[net]);
            let centres = take(n * d).to_vec();
            let spreads = take(n).iter().map(|v| v.exp()).collect();
            let kernels = take(n)
                .iter()
                .map(|v| Kernel::ALL[(v.floor().max(0.0) as usize).min(Kernel::ALL.len() - 1)])
                .collect();
            layers.push(HiddenLayer {
                dim: d,
                centres,
                spreads,
                kernels,
                input_weights: Vec::new(),
            });
            weights.push(take((n + 1) * o).to_vec());
        }
        let friction = if self.prep.friction {
            take(self.prep.dof * self.prep.dof).to_vec()
        } else {
            Vec::new()
        };
        let mut layers = layers.into_iter();
        let mut weights = weights.into_iter();
        let mut next = || {
            (
                layers.next().unwrap_or_else(empty_layer),
                weights.next().unwrap_or_default(),
            )
        };
        let (m_layer, m_weights) = next();
        let (c_layer, c_weights) = next();
        let (g_layer, g_weights) = next();
        RbfModel::try_from(RbfParams {
            dof: self.prep.dof,
            normalisation: self.prep.norm.clone(),
            m_layer,
            c_layer,
            g_layer,
            m_weights,
            c_weights,
            g_weights,
            friction,
            coriolis: Coriolis::Network,
            gravity: Gravity::Network,
        })
    }

    fn dimension(&self) -> usize {
        let mut total = 0;
        for net in 0..3 {
            let (n, d, o) = (self.counts[net], self.dims()[net], self.outputs()[net]);
            total += n * d + 2 * n + (n + 1) * o;
        }
        if self.prep.friction {
            total += self.prep.dof * self.prep.dof;
        }
        total
    }
}

fn empty_layer() -> HiddenLayer {
    HiddenLayer {
        dim: 1,
        centres: Vec::new(),
        spreads: Vec::new(),
        kernels: Vec::new(),
        input_weights: Vec::new(),
    }
}

impl Objective for FullObjective<'_> {
    fn dim(&self) -> usize {
        self.dimension()
    }

    fn value(&self, x: &[f64]) -> f64 {
        match self.decode(x) {
            Ok(model) => rmse(&model, &self.batch.view()),
            Err(_) => f64::INFINITY,
        }
    }
}

/// RMSE of a model over all joints and samples, N*m.
pub fn rmse(model: &dyn InverseDynamics, samples: &Samples<'_>) -> f64 {
    let n = samples.dof();
    let mut tau = vec![0.0; n];
    let mut sse = 0.0;
    for s in 0..samples.len() {
        let (q, qd, qdd, measured) = samples.row(s);
        model.inverse_dynamics(q, qd, qdd, &mut tau);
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
    if settings.time_budget_s > 0.0 {
        opt_settings =
            opt_settings
                .with_time_budget(Duration::try_from_secs_f64(settings.time_budget_s).map_err(
                    |e| IdentifyError::InvalidSetting {
                        name: "time_budget_s".into(),
                        reason: e.to_string(),
                    },
                )?)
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
