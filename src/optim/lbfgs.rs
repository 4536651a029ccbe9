//! Limited-memory BFGS with finite-difference gradients, for smooth objectives whose values come
//! in batches.
//!
//! The planner's refinement in a richer trajectory family moves every shape coefficient of
//! every joint at once (30 for degree 8 on six joints): coordinate searches cannot follow the
//! curved valleys that coupled joints and neighbouring Bernstein coefficients make, a swarm
//! needs too many evaluations in 30 dimensions, and a quasi-Newton method needs about as many
//! evaluations per step as there are coordinates. The objective has no analytic gradient (the
//! identified model is a black box to the planner), so the gradient comes from forward
//! differences, computed by [`Objective::forward_gradient`]: by default the `dim` perturbed
//! points in one batch of [`Objective::values`]; the planner's objectives differentiate the
//! dynamics in state space and the rest by the chain rule (see `planner::objective`).
//! The line search tries a few step lengths in one batch too and takes the longest that
//! satisfies Armijo's condition.
//!
//! The search never returns a point worse than its start, is deterministic (no randomness),
//! and stops on the iteration budget, on a relative decrease below `tolerance` over three
//! iterations in a row, when no step length decreases the value, or on cancellation.
//! [`continuation`] runs it over stages of rising penalty stiffness, each from the last one's
//! result: the richer families' refinement and the work cycle's fly-by search both do.

use std::sync::atomic::{AtomicBool, Ordering};

use super::Objective;

/// Settings of [`minimize`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LbfgsSettings {
    /// Iterations (gradient evaluations) at most.
    pub max_iterations: usize,
    /// Curvature pairs kept.
    pub memory: usize,
    /// Forward-difference step, relative to `1 + |x_i|`.
    pub fd_step: f64,
    /// Length of the first step (in the coordinates' units), before curvature is known.
    pub first_step: f64,
    /// Relative decrease per iteration below which an iteration counts as stalled.
    pub tolerance: f64,
}

impl Default for LbfgsSettings {
    fn default() -> Self {
        Self {
            max_iterations: 40,
            memory: 8,
            fd_step: 1e-6,
            first_step: 0.05,
            tolerance: 1e-7,
        }
    }
}

/// Outcome of [`minimize`].
#[derive(Debug, Clone, PartialEq)]
pub struct LbfgsResult {
    pub x: Vec<f64>,
    pub value: f64,
    pub iterations: usize,
    pub evaluations: u64,
    /// Whether the search was cancelled (the result is the best point so far).
    pub cancelled: bool,
}

/// Step lengths tried per line search, as fractions of the quasi-Newton step.
const STEPS: [f64; 4] = [1.0, 0.5, 0.2, 0.05];
/// Shorter steps, tried when none of [`STEPS`] decreases the value.
const SHORT_STEPS: [f64; 4] = [0.01, 2e-3, 4e-4, 1e-4];
/// Armijo's sufficient-decrease constant.
const ARMIJO: f64 = 1e-4;

fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

/// Minimises `objective` from `x0` (value `v0` if known).
pub fn minimize(
    objective: &dyn Objective,
    x0: &[f64],
    v0: Option<f64>,
    settings: &LbfgsSettings,
    cancel: Option<&AtomicBool>,
) -> LbfgsResult {
    let dim = x0.len();
    let mut x = x0.to_vec();
    let mut evaluations = 0u64;
    let mut value = match v0 {
        Some(v) => v,
        None => {
            evaluations += 1;
            objective.value(&x)
        }
    };
    let result = |x: Vec<f64>, value, iterations, evaluations, cancelled| LbfgsResult {
        x,
        value,
        iterations,
        evaluations,
        cancelled,
    };
    if dim == 0 || !value.is_finite() {
        return result(x, value, 0, evaluations, false);
    }
    let mut rows = vec![0.0; STEPS.len() * dim];
    let mut vals = vec![0.0; STEPS.len()];
    let gradient = |x: &[f64], fx: f64| -> (Vec<f64>, u64) {
        let hs: Vec<f64> = x
            .iter()
            .map(|xi| settings.fd_step * (1.0 + xi.abs()))
            .collect();
        let mut g = vec![0.0; dim];
        let cost = objective.forward_gradient(x, fx, &hs, &mut g);
        (g, cost)
    };
    let (mut g, cost) = gradient(&x, value);
    evaluations += cost;
    let mut pairs: Vec<(Vec<f64>, Vec<f64>, f64)> = Vec::new();
    let mut stalled = 0;
    let mut iterations = 0;
    while iterations < settings.max_iterations {
        if cancel.is_some_and(|c| c.load(Ordering::Relaxed)) {
            return result(x, value, iterations, evaluations, true);
        }
        iterations += 1;
        if g.iter().any(|v| !v.is_finite()) {
            break;
        }
        // Two-loop recursion: d = -H g.
        let mut q = g.clone();
        let mut alphas = Vec::with_capacity(pairs.len());
        for (s, y, rho) in pairs.iter().rev() {
            let a = rho * dot(s, &q);
            for (qi, yi) in q.iter_mut().zip(y) {
                *qi -= a * yi;
            }
            alphas.push(a);
        }
        let gamma = match pairs.last() {
            Some((s, y, _)) => dot(s, y) / dot(y, y),
            None => settings.first_step / dot(&g, &g).sqrt().max(f64::MIN_POSITIVE),
        };
        for qi in &mut q {
            *qi *= gamma;
        }
        for ((s, y, rho), a) in pairs.iter().zip(alphas.iter().rev()) {
            let b = rho * dot(y, &q);
            for (qi, si) in q.iter_mut().zip(s) {
                *qi += (a - b) * si;
            }
        }
        let mut d: Vec<f64> = q.iter().map(|v| -v).collect();
        let mut slope = dot(&g, &d);
        if slope >= 0.0 {
            // Not a descent direction (curvature pairs gone stale): steepest descent.
            pairs.clear();
            let scale = settings.first_step / dot(&g, &g).sqrt().max(f64::MIN_POSITIVE);
            d = g.iter().map(|v| -v * scale).collect();
            slope = dot(&g, &d);
        }
        // Line search: the longest step satisfying Armijo, else the best value if it
        // decreases at all; if none does, shorter steps; if none of those, a restart from
        // steepest descent before giving up. The longest step is tried alone first (a
        // quasi-Newton step usually satisfies Armijo: about 60 % of a work cycle's fly-by
        // iterations), the others in one batch only when it does not; the pick is the same
        // as from all of them in one batch.
        let mut pick = None;
        for steps in [&STEPS, &SHORT_STEPS] {
            for (row, &a) in rows.chunks_exact_mut(dim).zip(steps.iter()) {
                for ((r, xi), di) in row.iter_mut().zip(&x).zip(&d) {
                    *r = xi + a * di;
                }
            }
            let armijo_at = |k: usize, v: f64| v <= value + ARMIJO * steps[k] * slope;
            objective.values(&rows[..dim], &mut vals[..1]);
            evaluations += 1;
            if armijo_at(0, vals[0]) {
                pick = Some(0);
                break;
            }
            objective.values(&rows[dim..steps.len() * dim], &mut vals[1..steps.len()]);
            evaluations += steps.len() as u64 - 1;
            let armijo = (0..steps.len()).position(|k| armijo_at(k, vals[k]));
            pick = armijo.or_else(|| {
                (0..steps.len())
                    .filter(|&k| vals[k] < value)
                    .min_by(|&a, &b| vals[a].total_cmp(&vals[b]))
            });
            if pick.is_some() {
                break;
            }
        }
        let Some(k) = pick else {
            if pairs.is_empty() {
                break;
            }
            pairs.clear();
            continue;
        };
        let new_value = vals[k];
        let x_new: Vec<f64> = rows[k * dim..(k + 1) * dim].to_vec();
        let (g_new, cost) = gradient(&x_new, new_value);
        evaluations += cost;
        let s: Vec<f64> = x_new.iter().zip(&x).map(|(a, b)| a - b).collect();
        let y: Vec<f64> = g_new.iter().zip(&g).map(|(a, b)| a - b).collect();
        let sy = dot(&s, &y);
        if sy > 1e-12 * dot(&y, &y).sqrt() * dot(&s, &s).sqrt() {
            pairs.push((s, y, 1.0 / sy));
            if pairs.len() > settings.memory {
                pairs.remove(0);
            }
        }
        let decrease = (value - new_value) / value.abs().max(f64::MIN_POSITIVE);
        x = x_new;
        value = new_value;
        g = g_new;
        stalled = if decrease < settings.tolerance {
            stalled + 1
        } else {
            0
        };
        if stalled >= 3 {
            break;
        }
    }
    result(x, value, iterations, evaluations, false)
}

/// A penalty continuation: [`minimize`] on each stage's objective in turn, each from the
/// previous stage's result with fresh curvature memory (a soft penalty finds the basin in a
/// well-conditioned problem, stiffer ones settle on the binding limits). A stage gets its
/// `share` of `settings.max_iterations` and whatever the stages before it left of theirs (at
/// least one iteration), so the budget is spent unless the last stage stops early;
/// `after_stage` sees each stage's result as it ends, and its error ends the continuation.
///
/// Returns the last stage's result with the iterations and evaluations of all of them; on
/// cancellation the stages left are skipped and `after_stage` is not called again.
pub fn continuation<O: Objective, E>(
    stages: impl IntoIterator<Item = (O, f64)>,
    x0: &[f64],
    settings: &LbfgsSettings,
    cancel: Option<&AtomicBool>,
    mut after_stage: impl FnMut(&LbfgsResult) -> Result<(), E>,
) -> Result<LbfgsResult, E> {
    let mut total = LbfgsResult {
        x: x0.to_vec(),
        value: f64::NAN,
        iterations: 0,
        evaluations: 0,
        cancelled: false,
    };
    // Iterations the stages so far were given: a stage that stops early (stalled or converged)
    // leaves the rest of its share to the next one.
    let mut planned = 0usize;
    for (objective, share) in stages {
        planned += (settings.max_iterations as f64 * share).round() as usize;
        let stage = LbfgsSettings {
            max_iterations: planned.saturating_sub(total.iterations).max(1),
            ..*settings
        };
        let result = minimize(&objective, &total.x, None, &stage, cancel);
        total.iterations += result.iterations;
        total.evaluations += result.evaluations;
        total.value = result.value;
        total.cancelled = result.cancelled;
        total.x.clone_from(&result.x);
        if result.cancelled {
            break;
        }
        after_stage(&result)?;
    }
    Ok(total)
}

#[cfg(test)]
mod tests {
    use super::*;

    struct Rosenbrock;
    impl Objective for Rosenbrock {
        fn dim(&self) -> usize {
            4
        }
        fn value(&self, x: &[f64]) -> f64 {
            x.windows(2)
                .map(|w| 100.0 * (w[1] - w[0] * w[0]).powi(2) + (1.0 - w[0]).powi(2))
                .sum()
        }
    }

    struct Quadratic;
    impl Objective for Quadratic {
        fn dim(&self) -> usize {
            6
        }
        fn value(&self, x: &[f64]) -> f64 {
            // Coupled, badly scaled: minimum 1 at x_i = i.
            let mut v = 1.0;
            for i in 0..6 {
                let e = x[i] - i as f64;
                v += (1.0 + 10.0 * i as f64) * e * e;
                if i > 0 {
                    v += 3.0 * e * (x[i - 1] - (i - 1) as f64);
                }
            }
            v
        }
    }

    #[test]
    fn finds_the_minimum_of_a_coupled_quadratic() {
        let s = LbfgsSettings {
            max_iterations: 60,
            first_step: 1.0,
            ..LbfgsSettings::default()
        };
        let r = minimize(&Quadratic, &[0.0; 6], None, &s, None);
        assert!((r.value - 1.0).abs() < 1e-6, "{r:?}");
        for (i, xi) in r.x.iter().enumerate() {
            assert!((xi - i as f64).abs() < 1e-3, "{r:?}");
        }
    }

    #[test]
    fn descends_rosenbrock_and_never_gets_worse() {
        let s = LbfgsSettings {
            max_iterations: 200,
            first_step: 0.1,
            tolerance: 1e-12,
            ..LbfgsSettings::default()
        };
        let x0 = [-1.2, 1.0, -1.2, 1.0];
        let v0 = Rosenbrock.value(&x0);
        let r = minimize(&Rosenbrock, &x0, Some(v0), &s, None);
        assert!(r.value <= v0);
        assert!(r.value < 1e-6, "{r:?}");
        // Deterministic.
        assert_eq!(r, minimize(&Rosenbrock, &x0, Some(v0), &s, None));
    }

    #[test]
    fn cancelled_before_the_first_step_returns_the_start() {
        let cancel = AtomicBool::new(true);
        let r = minimize(
            &Quadratic,
            &[0.5; 6],
            None,
            &LbfgsSettings::default(),
            Some(&cancel),
        );
        assert!(r.cancelled);
        assert_eq!(r.x, vec![0.5; 6]);
    }

    /// [`Quadratic`] plus `weight` times the squared excess of x_5 over 4.5 (its minimum has
    /// x_5 = 5).
    struct Penalised(f64);
    impl Objective for Penalised {
        fn dim(&self) -> usize {
            6
        }
        fn value(&self, x: &[f64]) -> f64 {
            Quadratic.value(x) + self.0 * (x[5] - 4.5).max(0.0).powi(2)
        }
    }

    #[test]
    fn a_continuation_runs_its_stages_from_each_others_results() {
        let s = LbfgsSettings {
            max_iterations: 80,
            first_step: 1.0,
            ..LbfgsSettings::default()
        };
        let mut seen = Vec::new();
        let stages = [(Penalised(1.0), 0.5), (Penalised(1e6), 0.5)];
        let r = continuation(stages, &[0.0; 6], &s, None, |stage| {
            seen.push(stage.clone());
            Ok::<(), ()>(())
        })
        .unwrap();
        assert_eq!(seen.len(), 2);
        // The second stage started where the first ended, with its own 40 iterations and
        // what the first, which stopped early, left of its 40: run alone from there with
        // that budget, the same.
        assert!(seen[0].iterations < 40, "{}", seen[0].iterations);
        let alone = minimize(
            &Penalised(1e6),
            &seen[0].x,
            None,
            &LbfgsSettings {
                max_iterations: 80 - seen[0].iterations,
                ..s
            },
            None,
        );
        assert_eq!(alone, seen[1]);
        assert_eq!((r.x.clone(), r.value), (alone.x, alone.value));
        assert_eq!(r.iterations, seen[0].iterations + seen[1].iterations);
        assert_eq!(r.evaluations, seen[0].evaluations + seen[1].evaluations);
        // The soft stage let x_5 lean past its limit, the stiff one holds it there.
        assert!(
            seen[0].x[5] > 4.5 + 1e-2 && (r.x[5] - 4.5).abs() < 1e-3,
            "{seen:?}"
        );
        // An error from `after_stage` ends it; a cancellation skips the rest.
        let stages = [(Penalised(1.0), 0.5), (Penalised(1e6), 0.5)];
        let mut calls = 0;
        let err = continuation(stages, &[0.0; 6], &s, None, |_| {
            calls += 1;
            Err("stop")
        });
        assert_eq!((err, calls), (Err("stop"), 1));
        let cancel = AtomicBool::new(true);
        let stages = [(Penalised(1.0), 0.5), (Penalised(1e6), 0.5)];
        let r = continuation(stages, &[0.0; 6], &s, Some(&cancel), |_| {
            unreachable!("no stage ends when cancelled")
        })
        .unwrap_or_else(|()| unreachable!());
        assert!(r.cancelled);
        assert_eq!(r.x, vec![0.0; 6]);
    }
}
