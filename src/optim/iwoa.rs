//! The paper's Improved Whale Optimization Algorithm (IWOA, Step 2 of `PAPER.md`): WOA (see
//! [`woa`](super::woa)) with
//!
//! 1. **Singer chaotic-map initialisation**, eq. (9):
//!    `x_new = mu (7.86 x - 23.31 x^2 + 28.75 x^3 - 13.302875 x^4)`, `mu = 1.03` by default,
//!    accepted in `0.9..=1.08`. Every dimension `j` has its own sequence, seeded uniformly in
//!    `(0, 1)`; after a burn-in (default 100 iterates) the next `Q` iterates become coordinate `j`
//!    of whales `0..Q`, mapped linearly onto `[lower_j, upper_j]`. A sequence *collapses* if an
//!    iterate leaves `(0, 1)` or if, for some period `p in 1..=8`, `|x_n - x_{n-p}| < 1e-2` holds
//!    16 times in a row (a fixed point, a 2-cycle or a slow spiral into one, a short cycle). A
//!    collapsed sequence is reseeded and burnt in again. Why: at `mu = 1.03` the printed map is
//!    bistable - about a third of the seeds spiral (multiplier -0.98, the "nearly neutral period-2
//!    orbit 0.70 <-> 0.77" of `PAPER.md`) into the attracting fixed point 0.7372, the rest land on
//!    a chaotic attractor within `[0.212, 0.959]`; the test catches the spiral within about 20
//!    iterates, well inside the burn-in. For `mu <= 1.02` the printed map has no chaotic attractor
//!    (period doubling: fixed point, 2-, 4-, 8-cycles) and at 1.08 iterates escape `(0, 1)`: after
//!    100 reseeds of one sequence its remaining values are plain uniform draws. Note that the
//!    chaotic attractor at 1.03 never visits `(0, 0.21)`, `(0.58, 0.89)` or `(0.96, 1)`, so the
//!    initial population does not cover those parts of each interval (that is the method).
//! 2. **Von Neumann topology**: whale `i` sits at row `i / cols`, column `i % cols` of a toroidal
//!    grid with `rows` = the largest divisor of `Q` not above `sqrt(Q)` and `cols = Q / rows`; its
//!    neighbourhood is itself and its north, south, west and east neighbours (see
//!    [`VonNeumannGrid`]; a prime `Q` gives a `1 x Q` ring). `X_Lg` is the neighbourhood member
//!    with the best *current* fitness (WOA keeps no personal bests), ties going to the first of
//!    self, north, south, west, east. IWOA therefore needs `Q >= 4` (a 2 x 2 grid at least).
//! 3. **Adaptive learning target**, eq. (10)-(11): `X* = lambda X_Lg + (1 - lambda) X_g`, `X_g`
//!    the best point ever evaluated, with `lambda = 1 - exp(t - Tmax)` as printed
//!    ([`LambdaSchedule::AsPrinted`], the default) or `1 - exp((t - Tmax) / Tmax)`
//!    ([`LambdaSchedule::Normalised`]). Here `t` counts the iteration being computed from 1 to
//!    `Tmax`, so the last iteration has `lambda = 0` (pure global best, the paper's "at the end the
//!    global best"); WOA's `a` and `a2` keep `WOA.m`'s count from 0. `X*` replaces WOA's leader
//!    in the encircling and spiral moves; the random-whale exploration move is WOA's. The targets
//!    of all whales are computed from the population before the (in-place) sweep.

use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::driver::{Settings, Solver, State, StepContext, evaluate};
use super::random::uniform_open;
use super::woa::{SweepCoefficients, Targets, check_spiral, coefficients, sweep};
use super::{Bounds, Objective, OptimError};

/// The range of the Singer map's parameter `mu` in which the map stays chaotic and in (0, 1).
pub const MIN_MU: f64 = 0.9;
pub const MAX_MU: f64 = 1.08;

/// Which reading of eq. (11) sets the weight of the neighbourhood best.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize, utoipa::ToSchema,
)]
#[serde(rename_all = "snake_case")]
pub enum LambdaSchedule {
    /// `lambda = 1 - exp(t - Tmax)`: stays within 1e-2 of 1 until the last five iterations.
    #[default]
    AsPrinted,
    /// `lambda = 1 - exp((t - Tmax) / Tmax)`: falls smoothly from about 0.63 to 0.
    Normalised,
}

impl LambdaSchedule {
    /// `lambda` for iteration `t` (1-based, `1..=tmax`), clamped to `[0, 1]`.
    pub fn lambda(self, t: usize, tmax: usize) -> f64 {
        let (t, tm) = (t as f64, tmax as f64);
        let e = match self {
            LambdaSchedule::AsPrinted => (t - tm).exp(),
            LambdaSchedule::Normalised => ((t - tm) / tm).exp(),
        };
        (1.0 - e).clamp(0.0, 1.0)
    }
}

/// One step of the Singer map, eq. (9).
pub fn singer_map(mu: f64, x: f64) -> f64 {
    let x2 = x * x;
    mu * (7.86 * x - 23.31 * x2 + 28.75 * x2 * x - 13.302875 * x2 * x2)
}

/// Longest period the collapse test looks for.
const PERIODS: usize = 8;
/// Closeness that counts as a repeat in the collapse test.
const COLLAPSE_TOL: f64 = 1e-2;
/// Consecutive repeats that mark a collapse.
const COLLAPSE_RUN: u32 = 16;
/// Reseeds after which a sequence falls back to uniform draws.
const MAX_RESEEDS: usize = 100;

/// A Singer-map sequence kept in `(0, 1)` and reseeded when it collapses (see the module doc).
#[derive(Debug, Clone)]
pub(crate) struct SingerSequence {
    mu: f64,
    burn_in: usize,
    x: f64,
    /// The last `PERIODS` values, `ring[pos - 1]` the newest.
    ring: [f64; PERIODS],
    filled: usize,
    pos: usize,
    runs: [u32; PERIODS],
    pending_burn_in: usize,
    reseeds: usize,
    exhausted: bool,
}

impl SingerSequence {
    /// A sequence seeded uniformly in `(0, 1)`.
    pub(crate) fn new(mu: f64, burn_in: usize, rng: &mut ChaCha8Rng) -> Self {
        let seed = uniform_open(rng);
        Self::with_seed(mu, burn_in, seed)
    }

    /// A sequence with a given seed (the seed itself is never emitted).
    pub(crate) fn with_seed(mu: f64, burn_in: usize, seed: f64) -> Self {
        let mut s = SingerSequence {
            mu,
            burn_in,
            x: seed,
            ring: [0.0; PERIODS],
            filled: 0,
            pos: 0,
            runs: [0; PERIODS],
            pending_burn_in: burn_in,
            reseeds: 0,
            exhausted: false,
        };
        s.push(seed);
        s
    }

    /// Number of reseeds so far.
    #[cfg(test)]
    pub(crate) fn reseeds(&self) -> usize {
        self.reseeds
    }

    fn push(&mut self, y: f64) {
        self.ring[self.pos] = y;
        self.pos = (self.pos + 1) % PERIODS;
        self.filled = (self.filled + 1).min(PERIODS);
        self.x = y;
    }

    /// One map step; `false` if the sequence collapsed.
    fn iterate(&mut self) -> bool {
        let y = singer_map(self.mu, self.x);
        if !(y > 0.0 && y < 1.0) {
            return false;
        }
        let mut collapsed = false;
        for p in 1..=self.filled {
            let prev = self.ring[(self.pos + PERIODS - p) % PERIODS];
            if (y - prev).abs() < COLLAPSE_TOL {
                self.runs[p - 1] += 1;
                collapsed |= self.runs[p - 1] >= COLLAPSE_RUN;
            } else {
                self.runs[p - 1] = 0;
            }
        }
        self.push(y);
        !collapsed
    }

    fn reseed(&mut self, rng: &mut ChaCha8Rng) {
        self.reseeds += 1;
        if self.reseeds > MAX_RESEEDS {
            self.exhausted = true;
            return;
        }
        self.filled = 0;
        self.pos = 0;
        self.runs = [0; PERIODS];
        self.pending_burn_in = self.burn_in;
        let seed = uniform_open(rng);
        self.push(seed);
    }

    /// The next value in `(0, 1)`.
    pub(crate) fn next_value(&mut self, rng: &mut ChaCha8Rng) -> f64 {
        loop {
            if self.exhausted {
                return uniform_open(rng);
            }
            if !self.iterate() {
                self.reseed(rng);
                continue;
            }
            if self.pending_burn_in > 0 {
                self.pending_burn_in -= 1;
                continue;
            }
            return self.x;
        }
    }
}

/// The von Neumann (north, south, west, east) neighbourhood on a toroidal grid of `Q` whales.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct VonNeumannGrid {
    rows: usize,
    cols: usize,
}

impl VonNeumannGrid {
    /// The grid for `population` whales: `rows` = the largest divisor not above its square root.
    pub fn new(population: usize) -> Result<Self, OptimError> {
        if population == 0 {
            return Err(OptimError::setting("population", "must be positive"));
        }
        Ok(Self::for_population(population))
    }

    /// The grid for `population.max(1)` whales.
    fn for_population(population: usize) -> Self {
        let population = population.max(1);
        let mut rows = population.isqrt();
        while !population.is_multiple_of(rows) {
            rows -= 1;
        }
        VonNeumannGrid {
            rows,
            cols: population / rows,
        }
    }

    /// Number of rows.
    pub fn rows(&self) -> usize {
        self.rows
    }

    /// Number of columns.
    pub fn cols(&self) -> usize {
        self.cols
    }

    /// Whale `i` and its neighbours, in the order self, north, south, west, east (with
    /// wraparound; `i` is taken modulo the population).
    pub fn neighbours(&self, i: usize) -> [usize; 5] {
        let (rows, cols) = (self.rows, self.cols);
        let i = i % (rows * cols);
        let (r, c) = (i / cols, i % cols);
        let at = |r: usize, c: usize| r * cols + c;
        [
            i,
            at((r + rows - 1) % rows, c),
            at((r + 1) % rows, c),
            at(r, (c + cols - 1) % cols),
            at(r, (c + 1) % cols),
        ]
    }
}

/// IWOA coefficients (defaults: `b = 1`, `mu = 1.03`, burn-in 100, `lambda` as printed).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "IwoaSpec", into = "IwoaSpec")]
pub struct Iwoa {
    spiral: f64,
    mu: f64,
    burn_in: usize,
    lambda: LambdaSchedule,
}

#[derive(Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
struct IwoaSpec {
    spiral: f64,
    mu: f64,
    burn_in: usize,
    lambda: LambdaSchedule,
}

impl Default for IwoaSpec {
    fn default() -> Self {
        Iwoa::default().into()
    }
}

impl From<Iwoa> for IwoaSpec {
    fn from(w: Iwoa) -> Self {
        IwoaSpec {
            spiral: w.spiral,
            mu: w.mu,
            burn_in: w.burn_in,
            lambda: w.lambda,
        }
    }
}

impl TryFrom<IwoaSpec> for Iwoa {
    type Error = OptimError;
    fn try_from(s: IwoaSpec) -> Result<Self, OptimError> {
        Ok(Iwoa::default()
            .with_spiral(s.spiral)?
            .with_mu(s.mu)?
            .with_burn_in(s.burn_in)?
            .with_lambda(s.lambda))
    }
}

impl Default for Iwoa {
    fn default() -> Self {
        Iwoa {
            spiral: 1.0,
            mu: 1.03,
            burn_in: 100,
            lambda: LambdaSchedule::AsPrinted,
        }
    }
}

/// Largest accepted burn-in.
const MAX_BURN_IN: usize = 1_000_000;

impl Iwoa {
    /// Sets the spiral constant `b` (finite, `> 0`).
    pub fn with_spiral(mut self, b: f64) -> Result<Self, OptimError> {
        self.spiral = check_spiral(b)?;
        Ok(self)
    }

    /// Sets the Singer-map parameter `mu` (`0.9..=1.08`, the paper's chaotic range).
    pub fn with_mu(mut self, mu: f64) -> Result<Self, OptimError> {
        if !(MIN_MU..=MAX_MU).contains(&mu) {
            return Err(OptimError::setting(
                "mu",
                format!("must lie in {MIN_MU}..={MAX_MU}, got {mu}"),
            ));
        }
        self.mu = mu;
        Ok(self)
    }

    /// Sets the number of Singer iterates discarded before (and after every reseed of) each
    /// sequence (`<= 1_000_000`).
    pub fn with_burn_in(mut self, burn_in: usize) -> Result<Self, OptimError> {
        if burn_in > MAX_BURN_IN {
            return Err(OptimError::setting(
                "burn_in",
                format!("must be at most {MAX_BURN_IN}, got {burn_in}"),
            ));
        }
        self.burn_in = burn_in;
        Ok(self)
    }

    /// Chooses the reading of eq. (11).
    pub fn with_lambda(mut self, lambda: LambdaSchedule) -> Self {
        self.lambda = lambda;
        self
    }

    /// Spiral constant `b`.
    pub fn spiral(&self) -> f64 {
        self.spiral
    }
    /// Singer-map parameter `mu`.
    pub fn mu(&self) -> f64 {
        self.mu
    }
    /// Burn-in of each Singer sequence.
    pub fn burn_in(&self) -> usize {
        self.burn_in
    }
    /// The `lambda` schedule.
    pub fn lambda(&self) -> LambdaSchedule {
        self.lambda
    }
}

/// Per-run data of IWOA.
pub(crate) struct IwoaWorkspace {
    grid: VonNeumannGrid,
    targets: Vec<f64>,
}

/// Singer-map initial population (dimension after dimension).
pub(crate) fn singer_population(
    mu: f64,
    burn_in: usize,
    bounds: &Bounds,
    rng: &mut ChaCha8Rng,
    population: &mut [f64],
) {
    let d = bounds.dim();
    let q = population.len() / d;
    for j in 0..d {
        let (lo, hi) = (bounds.lower()[j], bounds.upper()[j]);
        let mut seq = SingerSequence::new(mu, burn_in, rng);
        for i in 0..q {
            population[i * d + j] = lo + seq.next_value(rng) * (hi - lo);
        }
    }
}

impl Solver for Iwoa {
    type Workspace = IwoaWorkspace;

    fn check(&self, settings: &Settings) -> Result<(), OptimError> {
        if settings.population() < 4 {
            return Err(OptimError::setting(
                "population",
                format!(
                    "IWOA needs at least 4 whales for its von Neumann grid, got {}",
                    settings.population()
                ),
            ));
        }
        Ok(())
    }

    fn workspace(&self, dim: usize, population: usize) -> IwoaWorkspace {
        IwoaWorkspace {
            grid: VonNeumannGrid::for_population(population),
            targets: vec![0.0; dim * population],
        }
    }

    fn initialise(
        &self,
        _ws: &mut IwoaWorkspace,
        bounds: &Bounds,
        rng: &mut ChaCha8Rng,
        pop: &mut [f64],
    ) {
        singer_population(self.mu, self.burn_in, bounds, rng, pop);
    }

    fn step<O: Objective + ?Sized>(
        &self,
        ws: &mut IwoaWorkspace,
        ctx: &mut StepContext<'_, O>,
        state: &mut State,
    ) {
        let d = state.dim;
        let lambda = self.lambda.lambda(state.iteration + 1, ctx.max_iterations);
        for i in 0..state.size() {
            let mut best = i;
            for k in ws.grid.neighbours(i) {
                if state.fitness[k] < state.fitness[best] {
                    best = k;
                }
            }
            let local = &state.population[best * d..(best + 1) * d];
            for ((t, &xl), &xg) in ws.targets[i * d..(i + 1) * d]
                .iter_mut()
                .zip(local)
                .zip(&state.best_x)
            {
                *t = lambda * xl + (1.0 - lambda) * xg;
            }
        }
        let (a, a2) = coefficients(state.iteration, ctx.max_iterations);
        let coefficients = SweepCoefficients {
            a,
            a2,
            b: self.spiral,
        };
        sweep(
            &mut state.population,
            d,
            coefficients,
            Targets::PerWhale(&ws.targets),
            ctx.rng,
        );
        ctx.bounds.clip_rows(&mut state.population);
        state.evaluations += evaluate(ctx.objective, &state.population, &mut state.fitness);
        state.offer_current();
    }
}
