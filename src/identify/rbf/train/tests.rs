//! Training: settings, determinism, relevance, subsampled search and refinement.

use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::identify::rbf::Normalisation;
use crate::identify::tests::{FIXTURE, synthetic};
use crate::identify::train::{self, RbfSettings, Swarm};
use crate::identify::{SampleSet, Split};
use crate::robot::Robot;

#[test]
fn potential_gravity_request_resolves_its_own_default_size() {
    use crate::identify::pipeline::{POTENTIAL_NEURONS, TrainingRequest};
    use crate::identify::rbf::Gravity;
    let base = TrainingRequest::default().rbf_settings().unwrap();
    assert_eq!(base.gravity, Gravity::Network);
    let potential = TrainingRequest {
        gravity: Some(Gravity::Potential),
        ..TrainingRequest::default()
    };
    let s = potential.rbf_settings().unwrap();
    assert_eq!(
        (s.gravity, s.neurons),
        (Gravity::Potential, POTENTIAL_NEURONS)
    );
    let sized = TrainingRequest {
        neurons: Some([10, 2, 30]),
        ..potential
    };
    assert_eq!(sized.rbf_settings().unwrap().neurons, [10, 2, 30]);
    // The setting is part of the request's JSON form (the service's train body).
    let parsed: TrainingRequest = serde_json::from_str(r#"{"gravity": "potential"}"#).unwrap();
    assert_eq!(parsed.gravity, Some(Gravity::Potential));
    assert!(serde_json::from_str::<TrainingRequest>(r#"{"gravity": "curl"}"#).is_err());
}

#[test]
fn mass_form_resolves_by_encoding() {
    use crate::identify::pipeline::TrainingRequest;
    use crate::identify::rbf::Mass;
    use crate::identify::train::Encoding;
    assert_eq!(
        TrainingRequest::default().rbf_settings().unwrap().mass,
        Mass::Chain
    );
    let shared = TrainingRequest {
        mass: Some(Mass::Shared),
        ..TrainingRequest::default()
    };
    assert_eq!(shared.rbf_settings().unwrap().mass, Mass::Shared);
    // The full encoding's one layer is shared, and says so; chain is refused by name.
    let full = TrainingRequest {
        encoding: Some(Encoding::Full),
        ..TrainingRequest::default()
    };
    assert_eq!(full.rbf_settings().unwrap().mass, Mass::Shared);
    let err = TrainingRequest {
        mass: Some(Mass::Chain),
        ..full
    }
    .rbf_settings()
    .unwrap_err();
    assert!(err.to_string().contains("mass"), "{err}");
    let parsed: TrainingRequest = serde_json::from_str(r#"{"mass": "shared"}"#).unwrap();
    assert_eq!(parsed.mass, Some(Mass::Shared));
    assert!(serde_json::from_str::<TrainingRequest>(r#"{"mass": "dense"}"#).is_err());
}

#[test]
fn hybrid_training_is_deterministic_across_thread_counts() {
    let robot = Robot::from_json(FIXTURE).unwrap();
    let data = synthetic(&robot, 150, 21);
    let split = Split::new(&data.view(), 1).unwrap();
    let (lo, hi) = robot.position_limits();
    let vmax: Vec<f64> = robot
        .joints()
        .iter()
        .map(|j| j.limits.qd_max.unwrap_or(1.0))
        .collect();
    use crate::identify::rbf::{Gravity, Mass};
    for (gravity, mass) in [
        (Gravity::Network, Mass::Chain),
        (Gravity::Potential, Mass::Chain),
        (Gravity::Network, Mass::Shared),
    ] {
        let settings = RbfSettings {
            population: 4,
            iterations: 2,
            neurons: [6, 2, 16],
            search_m_neurons: 4,
            gravity,
            mass,
            seed: 5,
            ..RbfSettings::default_preset(Swarm::Iwoa)
        };
        deterministic_across_thread_counts(&split, &lo, &hi, &vmax, &settings);
    }
}

fn deterministic_across_thread_counts(
    split: &Split,
    lo: &[f64],
    hi: &[f64],
    vmax: &[f64],
    settings: &RbfSettings,
) {
    let run = |threads: usize| {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        pool.install(|| {
            train::train_rbf(
                Normalisation::new(lo, hi, vmax),
                split.train.view(),
                split.validation.view(),
                settings,
                &mut |_| {},
                None,
            )
            .unwrap()
        })
    };
    let (a, b) = (run(1), run(2));
    assert_eq!(a.model.params().gravity, settings.gravity);
    assert_eq!(
        a.model.params().m_layer.per_neuron_weights(),
        settings.mass == crate::identify::rbf::Mass::Chain
    );
    assert_eq!(a.model, b.model);
    assert_eq!(a.history, b.history);
    assert!(a.history.last().unwrap().is_finite());
}

#[test]
fn relevance_estimate_picks_out_irrelevant_inputs() {
    // tau = M(q) qdd + G(q) on three joints where only q2 matters: M = diag(2 + cos 2q2,
    // 1, 1 + 0.5 sin q2), G = (sin 2q2, cos q2, 0). q1 and q3 vary but change nothing.
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    let n = 3;
    let mut set = SampleSet {
        dof: n,
        ..SampleSet::default()
    };
    for _ in 0..300 {
        let q: Vec<f64> = (0..n).map(|_| rng.random_range(-1.5..1.5)).collect();
        let qdd: Vec<f64> = (0..n).map(|_| rng.random_range(-1.0..1.0)).collect();
        let m = [2.0 + (2.0 * q[1]).cos(), 1.0, 1.0 + 0.5 * q[1].sin()];
        let g = [(2.0 * q[1]).sin(), q[1].cos(), 0.0];
        set.q.extend(&q);
        set.qd.extend([0.0; 3]);
        set.qdd.extend(&qdd);
        set.tau.extend((0..n).map(|i| m[i] * qdd[i] + g[i]));
    }
    let norm = Normalisation::new(&[-1.5; 3], &[1.5; 3], &[1.0; 3]);
    let r = train::estimate_relevance(
        norm,
        set.view(),
        [8, 1, 12],
        false,
        crate::identify::rbf::Coriolis::Christoffel,
        // This G is no gradient field (G_1 varies with q2 but G_2 not with q1).
        crate::identify::rbf::Gravity::Network,
    );
    assert_eq!((r.m[1], r.g[1]), (1.0, 1.0), "{r:?}");
    for irrelevant in [0, 2] {
        assert!(r.m[irrelevant] < 0.05, "{r:?}");
        assert!(r.g[irrelevant] < 0.05, "{r:?}");
    }
    // The sharpness 0 treats every input alike.
    assert_eq!(r.weights(&r.m, 0.0), vec![1.0; 3]);
}

#[test]
fn relevance_of_the_reference_robot_ignores_the_first_joint() {
    // A serial arm with a vertical first axis: q1 enters neither M nor G.
    let robot = Robot::from_json(FIXTURE).unwrap();
    let data = synthetic(&robot, 400, 12);
    let (lo, hi) = robot.position_limits();
    let vmax: Vec<f64> = robot
        .joints()
        .iter()
        .map(|j| j.limits.qd_max.unwrap_or(1.0))
        .collect();
    for gravity in [
        crate::identify::rbf::Gravity::Network,
        crate::identify::rbf::Gravity::Potential,
    ] {
        let r = train::estimate_relevance(
            Normalisation::new(&lo, &hi, &vmax),
            data.view(),
            [12, 1, 30],
            true,
            crate::identify::rbf::Coriolis::Christoffel,
            gravity,
        );
        let top = |v: &[f64]| v.iter().cloned().fold(0.0f64, f64::max);
        assert_eq!((top(&r.m), top(&r.g)), (1.0, 1.0), "{gravity:?}: {r:?}");
        assert!(r.m[0] < 0.1 && r.g[0] < 0.1, "{gravity:?}: {r:?}");
        assert!(r.m[1] > 0.5 && r.g[1] > 0.5, "{gravity:?}: {r:?}");
    }
}

/// `count` synthetic samples of the reference robot split with `split_seed`, and the
/// normalisation from its limits.
fn reference_split(count: usize, seed: u64, split_seed: u64) -> (Split, Normalisation) {
    let robot = Robot::from_json(FIXTURE).unwrap();
    let data = synthetic(&robot, count, seed);
    let split = Split::new(&data.view(), split_seed).unwrap();
    let (lo, hi) = robot.position_limits();
    let vmax: Vec<f64> = robot
        .joints()
        .iter()
        .map(|j| j.limits.qd_max.unwrap_or(1.0))
        .collect();
    (split, Normalisation::new(&lo, &hi, &vmax))
}

#[test]
fn search_on_a_subsample_refits_on_the_whole_training_set() {
    let (split, norm) = reference_split(150, 21, 1);
    let settings = RbfSettings {
        population: 4,
        iterations: 2,
        neurons: [4, 2, 8],
        search_m_neurons: 4,
        search_samples: 60,
        seed: 5,
        ..RbfSettings::default_preset(Swarm::Iwoa)
    };
    let objective = train::HybridObjective::new(
        norm.clone(),
        split.train.view(),
        split.validation.view(),
        &settings,
    );
    let bounds = objective.bounds().unwrap();
    let x: Vec<f64> = bounds
        .lower()
        .iter()
        .zip(bounds.upper())
        .map(|(a, b)| 0.5 * (a + b))
        .collect();
    let (structure, lambda) = objective.decode(&x);
    let full =
        crate::identify::rbf::fit_output_weights(&structure, &norm, &split.train.view(), lambda)
            .unwrap();
    let searched = objective.fit(&x).unwrap();
    assert_ne!(searched, full, "the search fits on the subsample");
    // Stopped at once, the refinement returns the whale as fitted on the whole set.
    assert_eq!(objective.fit_final(&x, &mut |_, _| false).unwrap(), full);
}

#[test]
fn final_refinement_never_loses_validation_accuracy_and_keeps_its_budget() {
    let (split, norm) = reference_split(200, 4, 2);
    let settings = RbfSettings {
        neurons: [8, 2, 12],
        search_m_neurons: 4,
        search_samples: 0,
        seed: 3,
        ..RbfSettings::default_preset(Swarm::Iwoa)
    };
    let objective = train::HybridObjective::new(
        norm.clone(),
        split.train.view(),
        split.validation.view(),
        &settings,
    );
    let bounds = objective.bounds().unwrap();
    // A deliberately poor start: narrow spreads, all inverse multiquadric, heavy ridge.
    let mut x: Vec<f64> = bounds.lower().to_vec();
    x[0] = bounds.upper()[0];
    x[2] = bounds.upper()[2];
    x[9] = -3.0;
    let start = objective.fit_final(&x, &mut |_, _| false).unwrap();
    let start_e = train::rmse(&start, &split.validation.view());
    let mut reports: Vec<(usize, f64)> = Vec::new();
    let refined = objective
        .fit_final(&x, &mut |fits, best| {
            reports.push((fits, best));
            true
        })
        .unwrap();
    let refined_e = train::rmse(&refined, &split.validation.view());
    assert!(
        refined_e < 0.9 * start_e,
        "refined {refined_e} vs start {start_e}"
    );
    // Progress is monotone, ends at the returned model, and the fit budget holds.
    assert!(
        reports
            .windows(2)
            .all(|w| w[1].0 > w[0].0 && w[1].1 <= w[0].1)
    );
    let (fits, best) = *reports.last().unwrap();
    assert!((2..=train::REFINE_MAX_FITS).contains(&fits), "{fits} fits");
    assert_eq!(best, refined_e);
    // Same inputs, same model.
    let again = objective.fit_final(&x, &mut |_, _| true).unwrap();
    assert_eq!(again, refined);
}
