//! The hybrid encoding's objective: a whale's hidden layers with least-squares output
//! weights, judged on the validation set, and the final model's refinement.

use rayon::prelude::*;

use super::centres::{Prepared, Relevance, chain_layer, input_relevance, layer_from_order};
use super::{LOG10_RIDGE_RANGE, RbfSettings, rmse};
use crate::identify::rbf::fit::{FitParts, fit_output_weights, fit_output_weights_reusing};
use crate::identify::rbf::{Coriolis, Gravity, Mass, Normalisation, RbfModel, Structure};
use crate::identify::{IdentifyError, SampleSet, Samples};
use crate::optim::{Bounds, Objective};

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
    /// The objective [`train_rbf`](super::train_rbf) minimises for the hybrid encoding (public for benchmarks).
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
            Some(set) => fit_output_weights(&structure, &self.prep.norm, &set.view(), lambda),
            None => fit_output_weights(&structure, &self.prep.norm, &self.prep.train, lambda),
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
    /// test set is never seen. A trial refits from the best model's products
    /// ([`FitParts`]): one that changes only the C or G network or the ridge skips the M side's
    /// features and Gram matrix, most of a fit, and one that changes only the ridge every
    /// product; the models are those of fits from scratch, to the bit.
    ///
    /// `progress` is called after every round of fits with the number of fits so far and the
    /// best validation RMSE; returning `false` stops the refinement.
    pub fn fit_final(
        &self,
        x: &[f64],
        progress: &mut dyn FnMut(usize, f64) -> bool,
    ) -> Result<RbfModel, IdentifyError> {
        let Some((best_e, best_model, parts)) = self.fit_on_train(x, &FitParts::none()) else {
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
            parts,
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

    /// The whale `x` at the final M and G sizes fitted on the whole training set (reusing
    /// what `reuse` holds of its products), with its validation RMSE and its fit's products;
    /// `None` if the fit fails.
    fn fit_on_train(&self, x: &[f64], reuse: &FitParts) -> Option<(f64, RbfModel, FitParts)> {
        let (structure, lambda) = self.decode_with(x, true);
        let (model, parts) = fit_output_weights_reusing(
            &structure,
            &self.prep.norm,
            &self.prep.train,
            lambda,
            reuse,
        )
        .ok()?;
        Some((rmse(&model, &self.prep.validation), model, parts))
    }
}

/// State of [`HybridObjective::fit_final`]'s coordinate sweeps.
struct Refinement<'o, 'a> {
    objective: &'o HybridObjective<'a>,
    bounds: Bounds,
    best_x: Vec<f64>,
    best_e: f64,
    best_model: RbfModel,
    /// The best model's fit products: a trial that changes only the C or G network or the
    /// ridge reuses its M side (and one that changes only the ridge all of it).
    parts: FitParts,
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
        let (objective, reuse, start_e) = (self.objective, &self.parts, self.best_e);
        // A trial's products are kept only if it may become the best.
        let fitted: Vec<(Vec<f64>, f64, RbfModel, Option<FitParts>)> = trials
            .into_par_iter()
            .filter_map(|t| {
                let (e, model, parts) = objective.fit_on_train(&t, reuse)?;
                Some((t, e, model, (e < start_e).then_some(parts)))
            })
            .collect();
        // In trial order, so ties (and the result) do not depend on thread timing.
        for (t, e, model, parts) in fitted {
            if e < self.best_e {
                (self.best_x, self.best_e, self.best_model) = (t, e, model);
                // e < best_e <= start_e, so the trial kept its products.
                self.parts = parts.unwrap_or_default();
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

/// Most fits of the final refinement (a fit from scratch costs about one core-second for the
/// default preset's final networks on the reference dataset; one that reuses the M side's
/// products a small part of that).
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
