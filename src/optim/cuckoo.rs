//! Cuckoo Search (Yang & Deb, "Cuckoo search via Lévy flights", NaBIC 2009), following the
//! authors' reference code (`cuckoo_search.m`).
//!
//! One iteration is both phases of the reference loop, i.e. **two population evaluations**
//! (`2 Q` objective calls; the initial population costs `Q`), so at equal iteration counts
//! Cuckoo Search spends twice the evaluations of WOA/IWOA:
//!
//! 1. *Lévy flights* (`get_cuckoos`): for each nest `s`, Mantegna's method with `beta = 1.5`:
//!    `u ~ N(0, sigma_u^2)`, `v ~ N(0, 1)`, `levy = u / |v|^(1/beta)`,
//!    `sigma_u = (Gamma(1+beta) sin(pi beta/2) / (Gamma((1+beta)/2) beta 2^((beta-1)/2)))^(1/beta)`;
//!    `step = 0.01 levy (s - best)`, `new = s + step randn`, clipped to the bounds (a NaN from a
//!    degenerate `0 * inf` keeps the old coordinate).
//! 2. *Abandoning nests* (`empty_nests`): each coordinate is rebuilt with probability
//!    `1 - pa` (the reference code's `K = rand > pa`, `pa = 0.25`) as
//!    `new = nest + r (nest[perm1] - nest[perm2])` with one scalar `r = rand` per iteration and two
//!    random permutations (`randperm`), clipped to the bounds.
//!
//! After each phase every new nest replaces its old one if it is no worse (`<=`, greedy, as
//! `get_best_nest`). Normal variates come from the (polar) Box–Muller sampler of the optimiser
//! module's random helpers. Draw order per iteration: for each nest the `d` values of `u`,
//! then of `v`, then of `randn`; then the mask, `r`, `perm1`, `perm2`.

use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::driver::{Solver, State, StepContext, evaluate};
use super::problem::clip;
use super::random::{Normal, gamma, uniform};
use super::woa::uniform_population;
use super::{Bounds, Objective, OptimError};

/// Cuckoo Search coefficients (defaults: `pa = 0.25`, `beta = 1.5`, step scale `0.01`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "CuckooSpec", into = "CuckooSpec")]
pub struct Cuckoo {
    discovery_rate: f64,
    beta: f64,
    step_scale: f64,
}

#[derive(Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
struct CuckooSpec {
    discovery_rate: f64,
    beta: f64,
    step_scale: f64,
}

impl Default for CuckooSpec {
    fn default() -> Self {
        Cuckoo::default().into()
    }
}

impl From<Cuckoo> for CuckooSpec {
    fn from(c: Cuckoo) -> Self {
        CuckooSpec {
            discovery_rate: c.discovery_rate,
            beta: c.beta,
            step_scale: c.step_scale,
        }
    }
}

impl TryFrom<CuckooSpec> for Cuckoo {
    type Error = OptimError;
    fn try_from(s: CuckooSpec) -> Result<Self, OptimError> {
        Cuckoo::default()
            .with_discovery_rate(s.discovery_rate)?
            .with_beta(s.beta)?
            .with_step_scale(s.step_scale)
    }
}

impl Default for Cuckoo {
    fn default() -> Self {
        Cuckoo {
            discovery_rate: 0.25,
            beta: 1.5,
            step_scale: 0.01,
        }
    }
}

impl Cuckoo {
    /// Sets the discovery rate `pa` (`0..=1`).
    pub fn with_discovery_rate(mut self, pa: f64) -> Result<Self, OptimError> {
        if !(0.0..=1.0).contains(&pa) {
            return Err(OptimError::setting(
                "discovery_rate",
                format!("must lie in 0..=1, got {pa}"),
            ));
        }
        self.discovery_rate = pa;
        Ok(self)
    }

    /// Sets the Lévy exponent `beta` (`0.3..=1.99`, the range Mantegna's method covers).
    pub fn with_beta(mut self, beta: f64) -> Result<Self, OptimError> {
        if !(0.3..=1.99).contains(&beta) {
            return Err(OptimError::setting(
                "beta",
                format!("must lie in 0.3..=1.99, got {beta}"),
            ));
        }
        self.beta = beta;
        Ok(self)
    }

    /// Sets the Lévy step scale (0.01 in the reference code; finite, `> 0`).
    pub fn with_step_scale(mut self, alpha: f64) -> Result<Self, OptimError> {
        if !(alpha.is_finite() && alpha > 0.0) {
            return Err(OptimError::setting(
                "step_scale",
                format!("must be finite and positive, got {alpha}"),
            ));
        }
        self.step_scale = alpha;
        Ok(self)
    }

    /// Discovery rate `pa`.
    pub fn discovery_rate(&self) -> f64 {
        self.discovery_rate
    }
    /// Lévy exponent `beta`.
    pub fn beta(&self) -> f64 {
        self.beta
    }
    /// Lévy step scale.
    pub fn step_scale(&self) -> f64 {
        self.step_scale
    }

    /// Mantegna's `sigma_u` for this `beta`.
    pub(crate) fn sigma_u(&self) -> f64 {
        let b = self.beta;
        let num = gamma(1.0 + b) * (std::f64::consts::PI * b / 2.0).sin();
        let den = gamma((1.0 + b) / 2.0) * b * 2f64.powf((b - 1.0) / 2.0);
        (num / den).powf(1.0 / b)
    }
}

/// Per-run data of Cuckoo Search.
pub(crate) struct CuckooWorkspace {
    normal: Normal,
    sigma_u: f64,
    cand: Vec<f64>,
    cand_fit: Vec<f64>,
    u: Vec<f64>,
    v: Vec<f64>,
    mask: Vec<bool>,
    perm1: Vec<usize>,
    perm2: Vec<usize>,
}

/// Greedy replacement (`new <= old`), as `get_best_nest`.
fn replace(state: &mut State, cand: &[f64], cand_fit: &[f64]) {
    let d = state.dim;
    for (i, &f) in cand_fit.iter().enumerate() {
        if f <= state.fitness[i] {
            state.fitness[i] = f;
            state.population[i * d..(i + 1) * d].copy_from_slice(&cand[i * d..(i + 1) * d]);
        }
    }
}

impl Solver for Cuckoo {
    type Workspace = CuckooWorkspace;

    fn workspace(&self, dim: usize, population: usize) -> CuckooWorkspace {
        CuckooWorkspace {
            normal: Normal::default(),
            sigma_u: self.sigma_u(),
            cand: vec![0.0; dim * population],
            cand_fit: vec![0.0; population],
            u: vec![0.0; dim],
            v: vec![0.0; dim],
            mask: vec![false; dim * population],
            perm1: (0..population).collect(),
            perm2: (0..population).collect(),
        }
    }

    fn initialise(
        &self,
        _ws: &mut CuckooWorkspace,
        bounds: &Bounds,
        rng: &mut ChaCha8Rng,
        pop: &mut [f64],
    ) {
        uniform_population(bounds, rng, pop);
    }

    fn step<O: Objective + ?Sized>(
        &self,
        ws: &mut CuckooWorkspace,
        ctx: &mut StepContext<'_, O>,
        state: &mut State,
    ) {
        let d = state.dim;
        let q = state.size();
        let (lower, upper) = (ctx.bounds.lower(), ctx.bounds.upper());
        let inv_beta = 1.0 / self.beta;

        // Phase 1: Lévy flights around each nest, scaled by its distance to the best.
        for i in 0..q {
            for u in ws.u.iter_mut() {
                *u = ws.normal.sample(ctx.rng) * ws.sigma_u;
            }
            for v in ws.v.iter_mut() {
                *v = ws.normal.sample(ctx.rng);
            }
            for j in 0..d {
                let s = state.population[i * d + j];
                let levy = ws.u[j] / ws.v[j].abs().powf(inv_beta);
                let step = self.step_scale * levy * (s - state.best_x[j]);
                let mut x = s + step * ws.normal.sample(ctx.rng);
                if x.is_nan() {
                    x = s;
                }
                ws.cand[i * d + j] = clip(x, lower[j], upper[j]);
            }
        }
        state.evaluations += evaluate(ctx.objective, &ws.cand, &mut ws.cand_fit);
        state.offer(&ws.cand, &ws.cand_fit);
        replace(state, &ws.cand, &ws.cand_fit);

        // Phase 2: a fraction of the coordinates is rebuilt by a biased random walk.
        for m in ws.mask.iter_mut() {
            *m = uniform(ctx.rng) > self.discovery_rate;
        }
        let r = uniform(ctx.rng);
        ws.perm1.shuffle(ctx.rng);
        ws.perm2.shuffle(ctx.rng);
        for i in 0..q {
            let (k1, k2) = (ws.perm1[i], ws.perm2[i]);
            for j in 0..d {
                let s = state.population[i * d + j];
                let x = if ws.mask[i * d + j] {
                    s + r * (state.population[k1 * d + j] - state.population[k2 * d + j])
                } else {
                    s
                };
                ws.cand[i * d + j] = clip(x, lower[j], upper[j]);
            }
        }
        state.evaluations += evaluate(ctx.objective, &ws.cand, &mut ws.cand_fit);
        state.offer(&ws.cand, &ws.cand_fit);
        replace(state, &ws.cand, &ws.cand_fit);
    }
}
