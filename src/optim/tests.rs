//! Tests of the optimiser layer at the level a caller sees: convergence on known functions,
//! bounds, determinism (also across rayon pool sizes), termination, non-finite values, and the
//! IWOA building blocks (Singer sequence, von Neumann grid, lambda schedule).

use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::time::Duration;

use super::iwoa::{SingerSequence, singer_map, singer_population};
use super::*;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

fn all_algorithms() -> Vec<Algorithm> {
    bench::benchmark_algorithms()
}

fn is_cuckoo(a: &Algorithm) -> bool {
    matches!(a, Algorithm::Cuckoo(_))
}

fn run(alg: &Algorithm, obj: &dyn Objective, bounds: &Bounds, s: &Settings) -> OptimResult {
    minimize(alg, obj, bounds, s, &mut NoopObserver, None).unwrap()
}

/// Common checks of a finished run.
fn check_result(
    alg: &Algorithm,
    r: &OptimResult,
    bounds: &Bounds,
    obj: &dyn Objective,
    s: &Settings,
) {
    assert_eq!(r.history.len(), r.iterations + 1);
    assert!(
        r.history.windows(2).all(|w| w[1] <= w[0]),
        "history not monotone"
    );
    assert_eq!(r.history.last().copied(), Some(r.best_value));
    assert!(bounds.contains(&r.best_x));
    assert_eq!(obj.value(&r.best_x), r.best_value);
    let q = s.population() as u64;
    assert_eq!(
        r.evaluations,
        q + alg.evaluations_per_iteration(s.population()) * r.iterations as u64
    );
}

#[test]
fn sphere_is_solved_by_every_algorithm() {
    let obj = TestFunction::Sphere.objective(8);
    let bounds = obj.bounds().unwrap();
    for alg in all_algorithms() {
        let (iterations, tol) = if is_cuckoo(&alg) {
            (1000, 1e-8)
        } else {
            (300, 1e-15)
        };
        for seed in [1, 2, 3] {
            let s = Settings::new(30, iterations).unwrap().with_seed(seed);
            let r = run(&alg, &obj, &bounds, &s);
            assert_eq!(r.termination, Termination::MaxIterations);
            assert_eq!(r.iterations, iterations);
            check_result(&alg, &r, &bounds, &obj, &s);
            assert!(
                r.best_value < tol,
                "{} seed {seed}: {:e}",
                alg.label(),
                r.best_value
            );
        }
    }
}

#[test]
fn griewank_is_solved_by_every_algorithm() {
    for alg in all_algorithms() {
        // Cuckoo Search is much slower: a smaller problem, a longer run and the tolerance of
        // Griewank's lowest local minima (about 7.4e-3 in five dimensions).
        let (dim, iterations, tol) = if is_cuckoo(&alg) {
            (5, 2000, 1e-2)
        } else {
            (30, 200, 1e-8)
        };
        let obj = TestFunction::Griewank.objective(dim);
        let bounds = obj.bounds().unwrap();
        for seed in [1, 2, 3] {
            let s = Settings::new(30, iterations).unwrap().with_seed(seed);
            let r = run(&alg, &obj, &bounds, &s);
            check_result(&alg, &r, &bounds, &obj, &s);
            assert!(
                r.best_value < tol,
                "{} seed {seed}: {:e}",
                alg.label(),
                r.best_value
            );
        }
    }
}

/// Pulls towards a point far outside the box and counts every evaluated point outside it.
struct OutsideRecorder {
    bounds: Bounds,
    pull: Vec<f64>,
    outside: AtomicUsize,
    seen: AtomicUsize,
}

impl Objective for OutsideRecorder {
    fn dim(&self) -> usize {
        self.bounds.dim()
    }
    fn value(&self, x: &[f64]) -> f64 {
        self.seen.fetch_add(1, Ordering::Relaxed);
        if !self.bounds.contains(x) {
            self.outside.fetch_add(1, Ordering::Relaxed);
        }
        x.iter().zip(&self.pull).map(|(a, b)| (a - b).powi(2)).sum()
    }
}

#[test]
fn bounds_are_never_left() {
    let bounds = Bounds::new(vec![-1.0, 0.0, 5.0, -3.0], vec![2.0, 0.5, 6.0, 3.0]).unwrap();
    // Optimum at the corner (upper, lower, upper, lower) of the box.
    let pull = vec![50.0, -50.0, 100.0, -100.0];
    for alg in all_algorithms() {
        let obj = OutsideRecorder {
            bounds: bounds.clone(),
            pull: pull.clone(),
            outside: AtomicUsize::new(0),
            seen: AtomicUsize::new(0),
        };
        let s = Settings::new(12, 100).unwrap().with_seed(9);
        let r = run(&alg, &obj, &bounds, &s);
        assert_eq!(obj.outside.load(Ordering::Relaxed), 0, "{}", alg.label());
        assert_eq!(obj.seen.load(Ordering::Relaxed) as u64, r.evaluations);
        let corner = [2.0, 0.0, 6.0, -3.0];
        for (x, c) in r.best_x.iter().zip(corner) {
            assert!((x - c).abs() < 1e-6, "{}: {:?}", alg.label(), r.best_x);
        }
    }
}

fn same_bits(a: &OptimResult, b: &OptimResult) -> bool {
    let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    bits(&a.best_x) == bits(&b.best_x)
        && a.best_value.to_bits() == b.best_value.to_bits()
        && bits(&a.history) == bits(&b.history)
        && a.evaluations == b.evaluations
        && a.iterations == b.iterations
        && a.termination == b.termination
}

#[test]
fn same_seed_same_result() {
    let obj = TestFunction::Rastrigin.objective(6);
    let bounds = obj.bounds().unwrap();
    for alg in all_algorithms() {
        let s = Settings::new(10, 60).unwrap().with_seed(42);
        let a = run(&alg, &obj, &bounds, &s);
        let b = run(&alg, &obj, &bounds, &s);
        assert!(same_bits(&a, &b), "{}", alg.label());
        let c = run(&alg, &obj, &bounds, &s.clone().with_seed(43));
        assert_ne!(a.history, c.history, "{}: seed ignored", alg.label());
    }
}

/// Griewank evaluated through the default (parallel) `values`.
struct ParallelGriewank(usize);

impl Objective for ParallelGriewank {
    fn dim(&self) -> usize {
        self.0
    }
    fn value(&self, x: &[f64]) -> f64 {
        testfns::griewank(x)
    }
}

#[test]
fn result_does_not_depend_on_thread_count() {
    let obj = ParallelGriewank(7);
    let bounds = TestFunction::Griewank.bounds(7).unwrap();
    for alg in all_algorithms() {
        let s = Settings::new(16, 40).unwrap().with_seed(5);
        let default_pool = run(&alg, &obj, &bounds, &s);
        for threads in [1, 3] {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            let r = pool.install(|| run(&alg, &obj, &bounds, &s));
            assert!(
                same_bits(&default_pool, &r),
                "{} with {threads} threads",
                alg.label()
            );
        }
    }
}

#[test]
fn cancel_from_observer_stops_within_one_iteration() {
    let obj = TestFunction::Sphere.objective(4);
    let bounds = obj.bounds().unwrap();
    let s = Settings::new(8, 100).unwrap();
    for alg in all_algorithms() {
        let flag = AtomicBool::new(false);
        let mut seen = Vec::new();
        let mut observer = |p: &Progress| {
            seen.push(p.iteration);
            if p.iteration == 7 {
                flag.store(true, Ordering::Relaxed);
            }
        };
        let r = minimize(&alg, &obj, &bounds, &s, &mut observer, Some(&flag)).unwrap();
        assert_eq!(r.termination, Termination::Cancelled);
        assert_eq!(r.iterations, 7);
        assert_eq!(r.history.len(), 8);
        assert_eq!(seen, (0..=7).collect::<Vec<_>>());

        let set = AtomicBool::new(true);
        let r = minimize(&alg, &obj, &bounds, &s, &mut NoopObserver, Some(&set)).unwrap();
        assert_eq!((r.termination, r.iterations), (Termination::Cancelled, 0));
    }
}

#[test]
fn observer_sees_progress() {
    let obj = TestFunction::Sphere.objective(3);
    let bounds = obj.bounds().unwrap();
    let s = Settings::new(6, 5).unwrap();
    let mut reports = Vec::new();
    let mut observer = |p: &Progress| reports.push(p.clone());
    let r = minimize(
        &Algorithm::default(),
        &obj,
        &bounds,
        &s,
        &mut observer,
        None,
    )
    .unwrap();
    assert_eq!(reports.len(), 6);
    for (k, p) in reports.iter().enumerate() {
        assert_eq!(p.iteration, k);
        assert_eq!(p.max_iterations, 5);
        assert_eq!(p.best_value, r.history[k]);
        assert_eq!(p.evaluations, 6 * (k as u64 + 1));
    }
}

#[test]
fn target_stops_early() {
    let obj = TestFunction::Sphere.objective(5);
    let bounds = obj.bounds().unwrap();
    for alg in all_algorithms() {
        let s = Settings::new(20, 5000)
            .unwrap()
            .with_seed(3)
            .with_target(1e-6)
            .unwrap();
        let r = run(&alg, &obj, &bounds, &s);
        assert_eq!(r.termination, Termination::TargetReached, "{}", alg.label());
        assert!(r.best_value <= 1e-6);
        assert!(r.iterations < 5000);
        // It stopped at the first iteration that reached the target.
        assert!(r.history[r.iterations - 1] > 1e-6);
    }
}

#[test]
fn time_budget_stops() {
    let obj = TestFunction::Sphere.objective(2);
    let bounds = obj.bounds().unwrap();
    let s = Settings::new(4, 1_000_000)
        .unwrap()
        .with_time_budget(Duration::from_nanos(1))
        .unwrap();
    let r = run(&Algorithm::Woa(Woa::default()), &obj, &bounds, &s);
    assert_eq!(r.termination, Termination::TimeBudget);
    assert!(r.iterations <= 1);
}

/// NaN for x0 > 0, -inf for x1 > 0.5, +inf for x2 > 0.9, else a shifted sphere.
struct Poisoned;

impl Objective for Poisoned {
    fn dim(&self) -> usize {
        3
    }
    fn value(&self, x: &[f64]) -> f64 {
        if x[0] > 0.0 {
            f64::NAN
        } else if x[1] > 0.5 {
            f64::NEG_INFINITY
        } else if x[2] > 0.9 {
            f64::INFINITY
        } else {
            (x[0] + 0.5).powi(2) + x[1].powi(2) + x[2].powi(2)
        }
    }
}

struct AllNan;

impl Objective for AllNan {
    fn dim(&self) -> usize {
        2
    }
    fn value(&self, _x: &[f64]) -> f64 {
        f64::NAN
    }
}

#[test]
fn non_finite_values_are_worst() {
    let bounds = Bounds::uniform(3, -1.0, 1.0).unwrap();
    for alg in all_algorithms() {
        let s = Settings::new(12, 150).unwrap().with_seed(1);
        let r = run(&alg, &Poisoned, &bounds, &s);
        assert!(r.best_value.is_finite(), "{}", alg.label());
        assert!(r.history.iter().all(|v| !v.is_nan()));
        assert!(r.best_x[0] <= 0.0 && r.best_x[1] <= 0.5 && r.best_x[2] <= 0.9);
        assert!(r.best_value < 1e-2, "{}: {}", alg.label(), r.best_value);

        let b2 = Bounds::uniform(2, -1.0, 1.0).unwrap();
        let r = run(&alg, &AllNan, &b2, &Settings::new(4, 5).unwrap());
        assert_eq!(r.best_value, f64::INFINITY);
        assert_eq!(r.termination, Termination::MaxIterations);
        assert!(b2.contains(&r.best_x));
    }
}

#[test]
fn setup_errors() {
    let obj = TestFunction::Sphere.objective(3);
    let b2 = Bounds::uniform(2, -1.0, 1.0).unwrap();
    let s = Settings::default();
    assert_eq!(
        minimize(
            &Algorithm::default(),
            &obj,
            &b2,
            &s,
            &mut NoopObserver,
            None
        ),
        Err(OptimError::DimensionMismatch {
            bounds: 2,
            objective: 3
        })
    );
    let b3 = obj.bounds().unwrap();
    let small = Settings::new(3, 10).unwrap();
    assert!(matches!(
        minimize(
            &Algorithm::default(),
            &obj,
            &b3,
            &small,
            &mut NoopObserver,
            None
        ),
        Err(OptimError::InvalidSetting {
            name: "population",
            ..
        })
    ));
    // WOA and Cuckoo Search work with 2 agents, IWOA with 4 (2 x 2) and 5 (a 1 x 5 ring).
    let two = Settings::new(2, 10).unwrap();
    assert!(
        minimize(
            &"woa".parse().unwrap(),
            &obj,
            &b3,
            &two,
            &mut NoopObserver,
            None
        )
        .is_ok()
    );
    assert!(
        minimize(
            &"cs".parse().unwrap(),
            &obj,
            &b3,
            &two,
            &mut NoopObserver,
            None
        )
        .is_ok()
    );
    for q in [4, 5] {
        let s = Settings::new(q, 10).unwrap();
        assert!(
            minimize(
                &Algorithm::default(),
                &obj,
                &b3,
                &s,
                &mut NoopObserver,
                None
            )
            .is_ok()
        );
    }
}

#[test]
fn settings_validation_and_serde() {
    assert!(Settings::new(1, 10).is_err());
    assert!(Settings::new(2, 0).is_err());
    let s = Settings::new(2, 1).unwrap();
    assert!(s.clone().with_target(f64::NAN).is_err());
    assert!(s.clone().with_time_budget(Duration::ZERO).is_err());
    let s = Settings::new(40, 300)
        .unwrap()
        .with_seed(7)
        .with_target(1e-3)
        .unwrap()
        .with_time_budget(Duration::from_millis(1500))
        .unwrap();
    let json = serde_json::to_string(&s).unwrap();
    assert!(json.contains("\"time_budget\":1.5"), "{json}");
    assert_eq!(serde_json::from_str::<Settings>(&json).unwrap(), s);
    let partial: Settings = serde_json::from_str(r#"{"population": 50}"#).unwrap();
    assert_eq!((partial.population(), partial.max_iterations()), (50, 500));
    assert!(serde_json::from_str::<Settings>(r#"{"population": 1}"#).is_err());
    assert!(serde_json::from_str::<Settings>(r#"{"time_budget": -1.0}"#).is_err());
}

#[test]
fn algorithm_names_and_serde() {
    for name in ["woa", "iwoa", "iwoa-normalised", "cuckoo"] {
        let a: Algorithm = name.parse().unwrap();
        assert_eq!(a.to_string(), name);
        let json = serde_json::to_string(&a).unwrap();
        assert_eq!(
            serde_json::from_str::<Algorithm>(&json).unwrap(),
            a,
            "{json}"
        );
    }
    assert_eq!(
        "IWOA_normalized".parse::<Algorithm>().unwrap().label(),
        "IWOA-norm"
    );
    assert!(matches!(
        "pso".parse::<Algorithm>(),
        Err(OptimError::UnknownAlgorithm { .. })
    ));
    let a: Algorithm = serde_json::from_str(r#"{"name":"iwoa","lambda":"normalised"}"#).unwrap();
    assert_eq!(
        a,
        Algorithm::Iwoa(Iwoa::default().with_lambda(LambdaSchedule::Normalised))
    );
    let a: Algorithm = serde_json::from_str(r#"{"name":"woa"}"#).unwrap();
    assert_eq!(a, Algorithm::Woa(Woa::default()));
    let json = serde_json::to_string(&Algorithm::Cuckoo(Cuckoo::default())).unwrap();
    assert!(json.contains("\"name\":\"cuckoo\"") && json.contains("\"discovery_rate\":0.25"));
    assert!(serde_json::from_str::<Algorithm>(r#"{"name":"iwoa","mu":1.2}"#).is_err());
    assert!(serde_json::from_str::<Algorithm>(r#"{"name":"cuckoo","discovery_rate":2}"#).is_err());
    assert!(serde_json::from_str::<Algorithm>(r#"{"name":"woa","spiral":-1}"#).is_err());
    assert!(serde_json::from_str::<Algorithm>(r#"{"name":"woa","typo":1}"#).is_err());
}

#[test]
fn coefficient_validation() {
    assert!(Iwoa::default().with_mu(0.89).is_err());
    assert!(Iwoa::default().with_mu(1.08).is_ok());
    assert!(Iwoa::default().with_burn_in(2_000_000).is_err());
    assert!(Woa::default().with_spiral(f64::INFINITY).is_err());
    assert!(Cuckoo::default().with_beta(2.0).is_err());
    assert!(Cuckoo::default().with_step_scale(0.0).is_err());
    assert!(Cuckoo::default().with_discovery_rate(-0.1).is_err());
    // Mantegna's sigma_u for beta = 1.5.
    assert!((Cuckoo::default().sigma_u() - 0.696_574_502_557_696).abs() < 1e-12);
}

#[test]
fn result_serialises() {
    let obj = TestFunction::Sphere.objective(2);
    let r = run(
        &Algorithm::default(),
        &obj,
        &obj.bounds().unwrap(),
        &Settings::new(4, 3).unwrap(),
    );
    let v: serde_json::Value = serde_json::to_value(&r).unwrap();
    assert_eq!(v["termination"], "max_iterations");
    assert!(v["elapsed"].is_f64());
    assert_eq!(v["history"].as_array().map(Vec::len), Some(4));
    let back: OptimResult = serde_json::from_value(v).unwrap();
    assert_eq!(back.best_x, r.best_x);
    for (t, name) in [
        (Termination::TargetReached, "\"target_reached\""),
        (Termination::TimeBudget, "\"time_budget\""),
        (Termination::Cancelled, "\"cancelled\""),
    ] {
        assert_eq!(serde_json::to_string(&t).unwrap(), name);
    }
}

#[test]
fn woa_and_lambda_schedules() {
    assert_eq!(woa::coefficients(0, 500), (2.0, -1.0));
    let (a, a2) = woa::coefficients(250, 500);
    assert_eq!((a, a2), (1.0, -1.5));
    let t = 500;
    assert_eq!(LambdaSchedule::AsPrinted.lambda(t, t), 0.0);
    assert_eq!(LambdaSchedule::Normalised.lambda(t, t), 0.0);
    assert_eq!(LambdaSchedule::AsPrinted.lambda(1, t), 1.0);
    assert!((LambdaSchedule::AsPrinted.lambda(t - 1, t) - (1.0 - (-1f64).exp())).abs() < 1e-15);
    assert!(LambdaSchedule::AsPrinted.lambda(t - 5, t) > 0.99);
    let first = LambdaSchedule::Normalised.lambda(1, t);
    assert!((first - (1.0 - (-499.0f64 / 500.0).exp())).abs() < 1e-15);
    assert!(LambdaSchedule::Normalised.lambda(250, t) < first);
}

#[test]
fn von_neumann_grid() {
    let g = VonNeumannGrid::new(12).unwrap();
    assert_eq!((g.rows(), g.cols()), (3, 4));
    // Corner whale 0 at (0, 0): north wraps to row 2, west wraps to column 3.
    assert_eq!(g.neighbours(0), [0, 8, 4, 3, 1]);
    // Opposite corner 11 at (2, 3): south wraps to row 0, east to column 0.
    assert_eq!(g.neighbours(11), [11, 7, 3, 10, 8]);
    // An inner whale: 5 at (1, 1).
    assert_eq!(g.neighbours(5), [5, 1, 9, 4, 6]);
    let g = VonNeumannGrid::new(30).unwrap();
    assert_eq!((g.rows(), g.cols()), (5, 6));
    let g = VonNeumannGrid::new(200).unwrap();
    assert_eq!((g.rows(), g.cols()), (10, 20));
    let g = VonNeumannGrid::new(16).unwrap();
    assert_eq!((g.rows(), g.cols()), (4, 4));
    let g = VonNeumannGrid::new(4).unwrap();
    assert_eq!(g.neighbours(0), [0, 2, 2, 1, 1]);
    let g = VonNeumannGrid::new(7).unwrap();
    assert_eq!((g.rows(), g.cols()), (1, 7));
    assert_eq!(g.neighbours(0), [0, 0, 0, 6, 1]);
    assert!(VonNeumannGrid::new(0).is_err());
}

#[test]
fn singer_map_values() {
    let mu = 1.03;
    let x: f64 = 0.5;
    let expected = mu * (7.86 * x - 23.31 * x * x + 28.75 * x.powi(3) - 13.302875 * x.powi(4));
    assert!((singer_map(mu, x) - expected).abs() < 1e-15);
    assert_eq!(singer_map(mu, 0.0), 0.0);
    // The attracting fixed point of the printed map at mu = 1.03.
    let fp = 0.737_159_863_589_249_6;
    assert!((singer_map(mu, fp) - fp).abs() < 1e-12);
}

#[test]
fn singer_sequence_stays_inside_and_is_reseeded() {
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    for _ in 0..20 {
        let mut seq = SingerSequence::new(1.03, 100, &mut rng);
        for _ in 0..5000 {
            let v = seq.next_value(&mut rng);
            assert!(v > 0.0 && v < 1.0);
        }
    }
    // Seeded on the fixed point and near the slow 0.70 <-> 0.77 spiral: both must be reseeded,
    // and what comes out afterwards is chaotic, not stuck near the fixed point.
    let fp = 0.737_159_863_589_249_6;
    for seed in [fp, 0.7] {
        let mut seq = SingerSequence::with_seed(1.03, 100, seed);
        let vals: Vec<f64> = (0..200).map(|_| seq.next_value(&mut rng)).collect();
        assert!(seq.reseeds() >= 1, "seed {seed} not reseeded");
        let near = vals.iter().filter(|v| (*v - fp).abs() < 0.05).count();
        assert_eq!(near, 0, "seed {seed}: {near} values near the fixed point");
        assert!(vals.windows(3).all(|w| (w[2] - w[0]).abs() > 1e-12));
    }
    // An escaping seed (the map is negative near 1) is reseeded too.
    let mut seq = SingerSequence::with_seed(1.03, 10, 0.9999);
    let v = seq.next_value(&mut rng);
    assert!(v > 0.0 && v < 1.0 && seq.reseeds() >= 1);
    // Non-chaotic mu (a 2-cycle at 1.01) and escaping mu (1.08): values stay in (0, 1).
    for mu in [0.95, 1.01, 1.08] {
        let mut seq = SingerSequence::new(mu, 100, &mut rng);
        for _ in 0..300 {
            let v = seq.next_value(&mut rng);
            assert!(v > 0.0 && v < 1.0, "mu {mu}: {v}");
        }
        assert!(seq.reseeds() > 0, "mu {mu}");
    }
}

#[test]
fn singer_population_fills_the_box() {
    let bounds = Bounds::new(vec![-10.0, 0.0, 100.0], vec![10.0, 1.0, 200.0]).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let mut pop = vec![0.0; 3 * 30];
    singer_population(1.03, 100, &bounds, &mut rng, &mut pop);
    for row in pop.chunks(3) {
        assert!(bounds.contains(row));
    }
    for j in 0..3 {
        let mut col: Vec<f64> = pop.iter().skip(j).step_by(3).copied().collect();
        col.sort_by(f64::total_cmp);
        col.dedup();
        assert_eq!(col.len(), 30, "dimension {j} has repeated values");
    }
}

#[test]
fn benchmark_small() {
    let config = BenchConfig {
        functions: vec![TestFunction::Griewank, TestFunction::Ackley],
        dim: 3,
        population: 6,
        iterations: 10,
        runs: 3,
        seed: 4,
    };
    let a = run_benchmark(&config).unwrap();
    assert_eq!(a.entries.len(), 8);
    for e in &a.entries {
        assert_eq!(e.curve.len(), 11);
        assert_eq!(e.finals.len(), 3);
        assert!(e.best <= e.median && e.median <= e.worst);
        assert!(e.best <= e.mean && e.mean <= e.worst);
        assert_eq!(e.curve.last().copied(), Some(e.mean));
    }
    let cs = a.entries.iter().find(|e| e.algorithm == "CS").unwrap();
    assert_eq!(cs.evaluations, 6 + 2 * 6 * 10);
    // Runs are parallel, results are not thread-dependent; a subset gives the same numbers.
    let b = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .unwrap()
        .install(|| run_benchmark(&config).unwrap());
    let finals = |r: &BenchReport| {
        r.entries
            .iter()
            .map(|e| e.finals.clone())
            .collect::<Vec<_>>()
    };
    assert_eq!(finals(&a), finals(&b));
    let only_ackley = run_benchmark(&BenchConfig {
        functions: vec![TestFunction::Ackley],
        ..config.clone()
    })
    .unwrap();
    assert_eq!(finals(&only_ackley), finals(&a)[4..].to_vec());
    let text = a.to_text();
    for needle in [
        "griewank",
        "ackley",
        "WOA",
        "IWOA-norm",
        "CS",
        "mean",
        "std dev",
    ] {
        assert!(text.contains(needle), "{needle} missing in\n{text}");
    }
    assert!(serde_json::to_string(&a).is_ok());
    assert!(
        run_benchmark(&BenchConfig {
            runs: 0,
            ..config.clone()
        })
        .is_err()
    );
    assert!(
        run_benchmark(&BenchConfig {
            population: 3,
            ..config.clone()
        })
        .is_err()
    );
    assert!(
        run_benchmark(&BenchConfig {
            functions: vec![],
            ..config
        })
        .is_err()
    );
}

/// The paper's Figure 2 setting. Run with
/// `cargo test --release --lib figure2 -- --ignored --nocapture`.
#[test]
#[ignore]
fn figure2_benchmark() {
    let report = run_benchmark(&BenchConfig::default()).unwrap();
    println!("{}", report.to_text());
    if let Ok(svg) = crate::plot::convergence_svg(&report) {
        let path = std::env::temp_dir().join("jouleplan-figure2.svg");
        if std::fs::write(&path, svg).is_ok() {
            println!("figure written to {}", path.display());
        }
    }
}
