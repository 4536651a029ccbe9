//! Hot paths of the RBF identifier: one IWOA fitness evaluation (features + exact least-squares
//! output weights + validation RMSE) at the default preset's largest network sizes on a
//! 1600-sample training set, and one single-state prediction `tau^(q, qd, qdd)` (which must not
//! allocate: it is the planner's inner loop).

use std::hint::black_box;

use criterion::{Criterion, criterion_group, criterion_main};
use jouleplan::dataset::{self, SimulationConfig};
use jouleplan::dynamics::InverseDynamics;
use jouleplan::identify::rbf::Normalisation;
use jouleplan::identify::train::{self, HybridObjective, RbfSettings, Swarm};
use jouleplan::identify::{Samples, Split};
use jouleplan::optim::Objective;
use jouleplan::robot::Robot;

fn identify(c: &mut Criterion) {
    let robot = Robot::from_json(include_str!("../fixtures/robots/food-robot-6dof.json"))
        .expect("reference robot");
    let config = SimulationConfig {
        samples: 2000,
        seed: 7,
        ..SimulationConfig::default()
    };
    let data = dataset::simulate_robot(&robot, &config).expect("simulated dataset");
    let n = robot.dof();
    let samples = Samples::new(
        n,
        data.q_flat(),
        data.qd_flat(),
        data.qdd_flat(),
        data.tau_flat(),
    )
    .expect("samples");
    let split = Split::new(&samples, 0).expect("split");
    assert_eq!(split.train.len(), 1600);
    let (q_min, q_max) = robot.position_limits();
    let ratings: Vec<Option<f64>> = robot.joints().iter().map(|j| j.limits.qd_max).collect();
    let scales = train::velocity_scales(&ratings, &split.train.view());
    let norm = Normalisation::new(&q_min, &q_max, &scales);
    let settings = RbfSettings::default_preset(Swarm::Iwoa);
    let objective =
        HybridObjective::new(norm, split.train.view(), split.validation.view(), &settings);
    // The largest networks a whale of the preset's search has, mid-range spreads and kernel
    // mixes, input weights proportional to the relevance estimate.
    let [_, cn, g] = settings.neurons;
    let m = settings.search_m_neurons;
    let mut x = vec![
        m as f64, cn as f64, g as f64, 0.7, 0.7, 0.7, 0.5, 0.5, 0.5, -8.0,
    ];
    x.extend([1.0, 1.0]);
    let bounds = objective.bounds().expect("bounds");
    assert!(
        bounds.contains(&x),
        "the benchmark point lies in the search box"
    );
    let mut group = c.benchmark_group("identify");
    group.sample_size(10);
    group.bench_function("fitness_evaluation_default_preset", |b| {
        b.iter(|| black_box(objective.value(black_box(&x))))
    });
    group.finish();

    let model = objective.fit(&x).expect("fitted model");
    let (q, qd, qdd, _) = split.test.view().row(0);
    let mut tau = [0.0; 6];
    c.bench_function("rbf_predict_single_state", |b| {
        b.iter(|| {
            model.inverse_dynamics(black_box(q), black_box(qd), black_box(qdd), &mut tau);
            black_box(tau[0])
        })
    });
}

criterion_group!(benches, identify);
criterion_main!(benches);
