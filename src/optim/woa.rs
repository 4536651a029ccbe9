//! The Whale Optimization Algorithm (Mirjalili & Lewis, "The Whale Optimization Algorithm",
//! Advances in Engineering Software 95, 2016), following the authors' MATLAB code (`WOA.m`).
//!
//! Per iteration `t` (counted from 0, as in `WOA.m`) with budget `Tmax`:
//! `a = 2 - 2 t / Tmax` (2 -> 0), `a2 = -1 - t / Tmax` (-1 -> -2). For each whale, in order, draw
//! `r1, r2` (`A = 2 a r1 - a`, `C = 2 r2`), then `l = (a2 - 1) rand + 1`, then `p`; then
//!
//! * `p < 0.5`, `|A| >= 1` (exploration, eq. 2.7-2.8): `X'_j = Xr_j - A |C Xr_j - X_j|` with a
//!   random whale `r` drawn *per dimension* `j`, as `WOA.m` does;
//! * `p < 0.5`, `|A| < 1` (encircling, eq. 2.1-2.2): `X' = X* - A |C X* - X|`;
//! * `p >= 0.5` (bubble-net spiral, eq. 2.5): `X' = |X* - X| e^{b l} cos(2 pi l) + X*`, `b = 1`;
//!
//! where the leader `X*` is the best point ever evaluated. The sweep updates the positions in
//! place, whale after whale, so a random whale picked late in a sweep may already have moved
//! (exactly as in `WOA.m`); positions are clipped to the bounds after the sweep, before the
//! population is evaluated (also as in `WOA.m`, where the clipping opens the next iteration).
//!
//! Deviation from `WOA.m`, for the shared driver: the initial population is evaluated before
//! the first move ("iteration 0") and every iteration ends with an evaluation, so a budget of
//! `Tmax` iterations costs `(Tmax + 1) Q` evaluations where `WOA.m` spends `Tmax Q` (its last
//! move is never evaluated). The schedules are the same.

use rand::RngExt;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::driver::{Solver, State, StepContext, evaluate};
use super::random::uniform;
use super::{Bounds, Objective, OptimError};

/// WOA coefficients: only the spiral shape constant `b` (default 1, as in the paper).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "WoaSpec", into = "WoaSpec")]
pub struct Woa {
    spiral: f64,
}

#[derive(Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
struct WoaSpec {
    spiral: f64,
}

impl Default for WoaSpec {
    fn default() -> Self {
        Woa::default().into()
    }
}

impl From<Woa> for WoaSpec {
    fn from(w: Woa) -> Self {
        WoaSpec { spiral: w.spiral }
    }
}

impl TryFrom<WoaSpec> for Woa {
    type Error = OptimError;
    fn try_from(s: WoaSpec) -> Result<Self, OptimError> {
        Woa::default().with_spiral(s.spiral)
    }
}

impl Default for Woa {
    fn default() -> Self {
        Woa { spiral: 1.0 }
    }
}

impl Woa {
    /// Sets the logarithmic-spiral constant `b` (finite, `> 0`).
    pub fn with_spiral(mut self, b: f64) -> Result<Self, OptimError> {
        self.spiral = check_spiral(b)?;
        Ok(self)
    }

    /// The spiral constant `b`.
    pub fn spiral(&self) -> f64 {
        self.spiral
    }
}

pub(crate) fn check_spiral(b: f64) -> Result<f64, OptimError> {
    if b.is_finite() && b > 0.0 {
        Ok(b)
    } else {
        Err(OptimError::setting(
            "spiral",
            format!("must be finite and positive, got {b}"),
        ))
    }
}

/// `(a, a2)` for the iteration that starts after `t` completed iterations (`WOA.m`).
pub(crate) fn coefficients(t: usize, tmax: usize) -> (f64, f64) {
    let (t, tm) = (t as f64, tmax as f64);
    (2.0 - 2.0 * t / tm, -1.0 - t / tm)
}

/// Uniform initial positions `lb + rand (ub - lb)`, whale after whale.
pub(crate) fn uniform_population(bounds: &Bounds, rng: &mut ChaCha8Rng, population: &mut [f64]) {
    for row in population.chunks_mut(bounds.dim()) {
        for (v, (&lo, &hi)) in row
            .iter_mut()
            .zip(bounds.lower().iter().zip(bounds.upper()))
        {
            *v = lo + uniform(rng) * (hi - lo);
        }
    }
}

/// The coefficients of one sweep: `a` (2 falling to 0 over the run), `a2` (-1 falling to -2)
/// from [`coefficients`], and the spiral constant `b`.
#[derive(Debug, Clone, Copy)]
pub(crate) struct SweepCoefficients {
    pub a: f64,
    pub a2: f64,
    pub b: f64,
}

/// The positions the whales learn from.
#[derive(Debug, Clone, Copy)]
pub(crate) enum Targets<'a> {
    /// Every whale the same leader (WOA): one position of `d` coordinates.
    Leader(&'a [f64]),
    /// One target per whale (IWOA): whale `i`'s is `[i * d .. (i + 1) * d]`.
    PerWhale(&'a [f64]),
}

/// One WOA sweep over all whales (`d` coordinates each), in place, without clipping.
pub(crate) fn sweep(
    pop: &mut [f64],
    d: usize,
    coefficients: SweepCoefficients,
    targets: Targets<'_>,
    rng: &mut ChaCha8Rng,
) {
    let SweepCoefficients { a, a2, b } = coefficients;
    let (targets, stride) = match targets {
        Targets::Leader(x) => (x, 0),
        Targets::PerWhale(x) => (x, d),
    };
    let q = pop.len() / d;
    for i in 0..q {
        let r1 = uniform(rng);
        let r2 = uniform(rng);
        let big_a = 2.0 * a * r1 - a;
        let c = 2.0 * r2;
        let l = (a2 - 1.0) * uniform(rng) + 1.0;
        let p = uniform(rng);
        let target = &targets[i * stride..i * stride + d];
        if p < 0.5 {
            if big_a.abs() >= 1.0 {
                for j in 0..d {
                    let k = rng.random_range(0..q);
                    let xr = pop[k * d + j];
                    let x = &mut pop[i * d + j];
                    *x = xr - big_a * (c * xr - *x).abs();
                }
            } else {
                for (x, &t) in pop[i * d..(i + 1) * d].iter_mut().zip(target) {
                    *x = t - big_a * (c * t - *x).abs();
                }
            }
        } else {
            let f = (b * l).exp() * (std::f64::consts::TAU * l).cos();
            for (x, &t) in pop[i * d..(i + 1) * d].iter_mut().zip(target) {
                *x = (t - *x).abs() * f + t;
            }
        }
    }
}

impl Solver for Woa {
    type Workspace = ();

    fn workspace(&self, _dim: usize, _population: usize) {}

    fn initialise(&self, _ws: &mut (), bounds: &Bounds, rng: &mut ChaCha8Rng, pop: &mut [f64]) {
        uniform_population(bounds, rng, pop);
    }

    fn step<O: Objective + ?Sized>(
        &self,
        _ws: &mut (),
        ctx: &mut StepContext<'_, O>,
        state: &mut State,
    ) {
        let (a, a2) = coefficients(state.iteration, ctx.max_iterations);
        let coefficients = SweepCoefficients {
            a,
            a2,
            b: self.spiral,
        };
        sweep(
            &mut state.population,
            state.dim,
            coefficients,
            Targets::Leader(&state.best_x),
            ctx.rng,
        );
        ctx.bounds.clip_rows(&mut state.population);
        state.evaluations += evaluate(ctx.objective, &state.population, &mut state.fitness);
        state.offer_current();
    }
}
