//! The run machinery shared by all solvers (argmin-style): validated [`Settings`], the solver
//! state, the single driver loop (`run`), progress reporting ([`Observer`], [`Progress`]) and
//! the outcome ([`OptimResult`], [`Termination`]).
//!
//! The loop is: initialise and evaluate the population (iteration 0), then repeat
//! *check termination* (cancel flag, target, iteration budget, time budget - in that order,
//! every iteration), *step* (one iteration of the algorithm), *count*, *observe*.

use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::{Bounds, Objective, OptimError};

/// Run settings common to all algorithms. Once built they are valid; deserialisation validates.
///
/// * `population >= 2` (IWOA needs `>= 4`, checked by [`minimize`](super::minimize): the
///   smallest population with a two-dimensional von Neumann grid is 2 x 2);
/// * `max_iterations >= 1`; it is also the `Tmax` of the algorithms' schedules, so it is
///   required even when a time budget is the real limit;
/// * `target`, if set, finite: the run stops once the best value is `<= target`;
/// * `time_budget`, if set, non-zero;
/// * `seed` fixes every random draw of the run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "SettingsSpec", into = "SettingsSpec")]
pub struct Settings {
    population: usize,
    max_iterations: usize,
    target: Option<f64>,
    time_budget: Option<Duration>,
    seed: u64,
}

/// Serialised form of [`Settings`]: the time budget is in seconds.
#[derive(Serialize, Deserialize)]
#[serde(default)]
struct SettingsSpec {
    population: usize,
    max_iterations: usize,
    target: Option<f64>,
    /// Seconds.
    time_budget: Option<f64>,
    seed: u64,
}

impl Default for SettingsSpec {
    fn default() -> Self {
        Settings::default().into()
    }
}

impl TryFrom<SettingsSpec> for Settings {
    type Error = OptimError;
    fn try_from(s: SettingsSpec) -> Result<Self, OptimError> {
        let mut out = Settings::new(s.population, s.max_iterations)?.with_seed(s.seed);
        if let Some(t) = s.target {
            out = out.with_target(t)?;
        }
        if let Some(secs) = s.time_budget {
            let d = Duration::try_from_secs_f64(secs).map_err(|e| {
                OptimError::setting("time_budget", format!("{secs} s is not a duration: {e}"))
            })?;
            out = out.with_time_budget(d)?;
        }
        Ok(out)
    }
}

impl From<Settings> for SettingsSpec {
    fn from(s: Settings) -> Self {
        SettingsSpec {
            population: s.population,
            max_iterations: s.max_iterations,
            target: s.target,
            time_budget: s.time_budget.map(|d| d.as_secs_f64()),
            seed: s.seed,
        }
    }
}

impl Default for Settings {
    /// 30 agents, 500 iterations, no target, no time budget, seed 0 (the Figure 2 setting).
    fn default() -> Self {
        Settings {
            population: 30,
            max_iterations: 500,
            target: None,
            time_budget: None,
            seed: 0,
        }
    }
}

impl Settings {
    /// Population size and iteration budget; seed 0, no target, no time budget.
    pub fn new(population: usize, max_iterations: usize) -> Result<Self, OptimError> {
        if population < 2 {
            return Err(OptimError::setting(
                "population",
                format!("must be at least 2, got {population}"),
            ));
        }
        if max_iterations < 1 {
            return Err(OptimError::setting(
                "max_iterations",
                "must be at least 1".to_string(),
            ));
        }
        Ok(Settings {
            population,
            max_iterations,
            ..Settings::default()
        })
    }

    /// Sets the seed of the run's random generator.
    pub fn with_seed(mut self, seed: u64) -> Self {
        self.seed = seed;
        self
    }

    /// Stops the run as soon as the best value is `<= target` (must be finite).
    pub fn with_target(mut self, target: f64) -> Result<Self, OptimError> {
        if !target.is_finite() {
            return Err(OptimError::setting(
                "target",
                format!("must be finite, got {target}"),
            ));
        }
        self.target = Some(target);
        Ok(self)
    }

    /// Stops the run once this much wall time has passed (checked between iterations).
    pub fn with_time_budget(mut self, budget: Duration) -> Result<Self, OptimError> {
        if budget.is_zero() {
            return Err(OptimError::setting("time_budget", "must be positive"));
        }
        self.time_budget = Some(budget);
        Ok(self)
    }

    /// Number of agents (whales, nests).
    pub fn population(&self) -> usize {
        self.population
    }
    /// Iteration budget `Tmax`.
    pub fn max_iterations(&self) -> usize {
        self.max_iterations
    }
    /// Target value, if any.
    pub fn target(&self) -> Option<f64> {
        self.target
    }
    /// Wall-time budget, if any.
    pub fn time_budget(&self) -> Option<Duration> {
        self.time_budget
    }
    /// Seed of the run.
    pub fn seed(&self) -> u64 {
        self.seed
    }
}

/// Why a run stopped.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum Termination {
    /// `max_iterations` iterations were done.
    MaxIterations,
    /// The best value reached the target.
    TargetReached,
    /// The time budget ran out.
    TimeBudget,
    /// The cancel flag was set.
    Cancelled,
}

/// A snapshot handed to the [`Observer`] after initialisation (iteration 0) and after every
/// iteration.
#[derive(Debug, Clone, PartialEq)]
pub struct Progress {
    /// Iterations completed (0 = after initialisation).
    pub iteration: usize,
    /// The iteration budget.
    pub max_iterations: usize,
    /// Best value found so far (`+inf` while every value was non-finite).
    pub best_value: f64,
    /// Objective evaluations so far.
    pub evaluations: u64,
    /// Wall time since the start of the run.
    pub elapsed: Duration,
}

/// Receives progress reports. To stop a run from an observer, set the cancel flag passed to
/// [`minimize`](super::minimize): it is checked before every iteration.
pub trait Observer {
    /// Called after initialisation and after every iteration.
    fn observe(&mut self, progress: &Progress);
}

/// An observer that does nothing.
#[derive(Debug, Clone, Copy, Default)]
pub struct NoopObserver;

impl Observer for NoopObserver {
    fn observe(&mut self, _progress: &Progress) {}
}

impl<F: FnMut(&Progress)> Observer for F {
    fn observe(&mut self, progress: &Progress) {
        self(progress)
    }
}

/// The outcome of a run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct OptimResult {
    /// Best point ever evaluated.
    pub best_x: Vec<f64>,
    /// Its value (`+inf` if every value was non-finite; JSON writes that as `null`).
    pub best_value: f64,
    /// Why the run stopped.
    pub termination: Termination,
    /// Iterations completed.
    pub iterations: usize,
    /// Objective evaluations (initial population included).
    pub evaluations: u64,
    /// Best value after each iteration; index 0 is after initialisation, so the length is
    /// `iterations + 1`.
    pub history: Vec<f64>,
    /// Wall time of the run (seconds in the serialised form).
    #[serde(with = "duration_secs")]
    pub elapsed: Duration,
}

mod duration_secs {
    use serde::{Deserialize, Deserializer, Serializer};
    use std::time::Duration;

    pub fn serialize<S: Serializer>(d: &Duration, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_f64(d.as_secs_f64())
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Duration, D::Error> {
        let secs = f64::deserialize(d)?;
        Duration::try_from_secs_f64(secs).map_err(serde::de::Error::custom)
    }
}

/// The state of a run, kept apart from the solver's coefficients.
#[derive(Debug, Clone)]
pub(crate) struct State {
    /// Number of variables.
    pub dim: usize,
    /// Current positions, flat row-major (`population x dim`).
    pub population: Vec<f64>,
    /// Value of each row of `population` (non-finite values already replaced by `+inf`).
    pub fitness: Vec<f64>,
    /// Best point ever evaluated.
    pub best_x: Vec<f64>,
    /// Its value.
    pub best_value: f64,
    /// Iterations completed.
    pub iteration: usize,
    /// Objective evaluations so far.
    pub evaluations: u64,
}

impl State {
    fn new(dim: usize, population: usize) -> Self {
        State {
            dim,
            population: vec![0.0; dim * population],
            fitness: vec![f64::INFINITY; population],
            best_x: vec![0.0; dim],
            best_value: f64::INFINITY,
            iteration: 0,
            evaluations: 0,
        }
    }

    /// Number of agents.
    pub fn size(&self) -> usize {
        self.fitness.len()
    }

    /// Offers the current population (with its fitness) to the best-so-far.
    pub fn offer_current(&mut self) {
        let d = self.dim;
        for (i, &v) in self.fitness.iter().enumerate() {
            if v < self.best_value {
                self.best_value = v;
                self.best_x
                    .copy_from_slice(&self.population[i * d..(i + 1) * d]);
            }
        }
    }

    /// Offers evaluated points to the best-so-far (strict improvement, in row order, so ties
    /// keep the earlier point).
    pub fn offer(&mut self, xs: &[f64], values: &[f64]) {
        let d = self.dim;
        for (i, &v) in values.iter().enumerate() {
            if v < self.best_value {
                self.best_value = v;
                self.best_x.copy_from_slice(&xs[i * d..(i + 1) * d]);
            }
        }
    }
}

/// Evaluates the rows of `xs` into `out` with one bulk call and replaces non-finite values by
/// `+inf`; returns the number of evaluations.
pub(crate) fn evaluate<O: Objective + ?Sized>(objective: &O, xs: &[f64], out: &mut [f64]) -> u64 {
    objective.values(xs, out);
    for v in out.iter_mut() {
        if !v.is_finite() {
            *v = f64::INFINITY;
        }
    }
    out.len() as u64
}

/// What a step may use besides the state.
pub(crate) struct StepContext<'a, O: ?Sized> {
    pub objective: &'a O,
    pub bounds: &'a Bounds,
    pub rng: &'a mut ChaCha8Rng,
    /// `Tmax`, the iteration budget the schedules run over.
    pub max_iterations: usize,
}

/// One population-based algorithm, as the driver sees it.
///
/// All random numbers of an iteration must be drawn (sequentially, from `ctx.rng`) before the
/// population is evaluated, so the result does not depend on the number of rayon threads.
pub(crate) trait Solver {
    /// Per-run scratch data (buffers, topology, samplers).
    type Workspace;

    /// Algorithm-specific checks of the settings.
    fn check(&self, _settings: &Settings) -> Result<(), OptimError> {
        Ok(())
    }

    /// Allocates the workspace of one run.
    fn workspace(&self, dim: usize, population: usize) -> Self::Workspace;

    /// Writes the initial positions (flat, row-major, inside the bounds) into `population`.
    fn initialise(
        &self,
        ws: &mut Self::Workspace,
        bounds: &Bounds,
        rng: &mut ChaCha8Rng,
        population: &mut [f64],
    );

    /// One iteration: move, clip, evaluate (counting into `state.evaluations`), update the best.
    /// `state.iteration` is the number of iterations completed before this one.
    fn step<O: Objective + ?Sized>(
        &self,
        ws: &mut Self::Workspace,
        ctx: &mut StepContext<'_, O>,
        state: &mut State,
    );
}

/// The driver loop shared by all algorithms. Assumes dimensions were checked.
pub(crate) fn run<S: Solver, O: Objective + ?Sized>(
    solver: &S,
    objective: &O,
    bounds: &Bounds,
    settings: &Settings,
    observer: &mut dyn Observer,
    cancel: Option<&AtomicBool>,
) -> Result<OptimResult, OptimError> {
    solver.check(settings)?;
    let start = Instant::now();
    let dim = bounds.dim();
    let q = settings.population();
    let mut rng = ChaCha8Rng::seed_from_u64(settings.seed());
    let mut ws = solver.workspace(dim, q);
    let mut state = State::new(dim, q);

    solver.initialise(&mut ws, bounds, &mut rng, &mut state.population);
    bounds.clip_rows(&mut state.population);
    state.evaluations += evaluate(objective, &state.population, &mut state.fitness);
    state.offer_current();

    let mut history = Vec::with_capacity(settings.max_iterations() + 1);
    history.push(state.best_value);
    let progress = |state: &State| Progress {
        iteration: state.iteration,
        max_iterations: settings.max_iterations(),
        best_value: state.best_value,
        evaluations: state.evaluations,
        elapsed: start.elapsed(),
    };
    observer.observe(&progress(&state));

    let termination = loop {
        if cancel.is_some_and(|c| c.load(Ordering::Relaxed)) {
            break Termination::Cancelled;
        }
        if settings.target().is_some_and(|t| state.best_value <= t) {
            break Termination::TargetReached;
        }
        if state.iteration >= settings.max_iterations() {
            break Termination::MaxIterations;
        }
        if settings.time_budget().is_some_and(|b| start.elapsed() >= b) {
            break Termination::TimeBudget;
        }
        let mut ctx = StepContext {
            objective,
            bounds,
            rng: &mut rng,
            max_iterations: settings.max_iterations(),
        };
        solver.step(&mut ws, &mut ctx, &mut state);
        state.iteration += 1;
        history.push(state.best_value);
        observer.observe(&progress(&state));
    };

    Ok(OptimResult {
        best_x: state.best_x,
        best_value: state.best_value,
        termination,
        iterations: state.iteration,
        evaluations: state.evaluations,
        history,
        elapsed: start.elapsed(),
    })
}
