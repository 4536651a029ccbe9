//! Planning time on the reference robot (fixed duration, 6 joints): the service default and the
//! paper's settings (Q = 200, Tmax = 400), with the known dynamics and with a trained RBF model,
//! in the quartic family and (default settings) in the degree-8 family.

use std::hint::black_box;

use criterion::{Criterion, criterion_group, criterion_main};
use jouleplan::dynamics::{InverseDynamics, RigidBodyModel, StateBatch, VelocityRows};
use jouleplan::energy::EnergyModel;
use jouleplan::identify::model::ModelDocument;
use jouleplan::planner::{self, DomainPolicy, DurationSpec, OptimizerSpec, PlanRequest};
use jouleplan::robot::Robot;
use jouleplan::trajectory::{PolyFamily, RestToRest};

fn request(optimizer: OptimizerSpec, family: PolyFamily) -> PlanRequest {
    PlanRequest {
        start: vec![0.0, 0.2, -0.8, -0.5, 0.3, -1.0],
        goal: vec![1.2, 1.0, 0.0, 0.6, 1.2, 1.5],
        duration: DurationSpec::Fixed(3.0),
        energy_model: EnergyModel::Paper,
        optimizer,
        sample_period_s: None,
        time_weight: 0.0,
        family,
        control_period_s: None,
        outside_model_domain: DomainPolicy::default(),
    }
}

fn planning(c: &mut Criterion) {
    let robot =
        Robot::from_json(include_str!("../fixtures/robots/food-robot-6dof.json")).expect("robot");
    let truth = RigidBodyModel::new(&robot).expect("known dynamics");
    let model = ModelDocument::from_json(include_str!("../fixtures/models/food-robot-6dof.json"))
        .expect("model");
    let dynamics: [(&str, &dyn InverseDynamics); 2] = [("known", &truth), ("rbf", &model)];
    let mut group = c.benchmark_group("plan_6dof_fixed_duration");
    group.sample_size(10);
    for (name, dynamics) in dynamics {
        let quartic = PolyFamily::paper();
        let default = request(OptimizerSpec::default(), quartic);
        group.bench_function(format!("default_{name}"), |b| {
            b.iter(|| black_box(planner::plan(&robot, dynamics, &default, None).expect("plan")))
        });
        let degree8 = PolyFamily::new(8, RestToRest::Velocity).expect("family");
        let rich = request(OptimizerSpec::default(), degree8);
        group.bench_function(format!("default_degree8_{name}"), |b| {
            b.iter(|| black_box(planner::plan(&robot, dynamics, &rich, None).expect("plan")))
        });
        let paper = request(OptimizerSpec::paper(), quartic);
        group.bench_function(format!("paper_{name}"), |b| {
            b.iter(|| black_box(planner::plan(&robot, dynamics, &paper, None).expect("plan")))
        });
    }
    group.finish();
}

/// The planner's inner loop: the shipped RBF model on one state, and on a batch of states (one
/// candidate's 36 search nodes, and 32 candidates' worth) through the batched products.
fn model_evaluation(c: &mut Criterion) {
    let model = ModelDocument::from_json(include_str!("../fixtures/models/food-robot-6dof.json"))
        .expect("model");
    let n = model.dof();
    let state = |s: usize| -> [Vec<f64>; 3] {
        let x = s as f64;
        [
            (0..n).map(|i| (0.37 * x + i as f64).sin()).collect(),
            (0..n).map(|i| (0.21 * x - i as f64).cos()).collect(),
            (0..n).map(|i| (0.13 * x * i as f64).sin()).collect(),
        ]
    };
    let mut group = c.benchmark_group("rbf_model_eval");
    let [q, qd, qdd] = state(0);
    let mut tau = vec![0.0; n];
    group.bench_function("single_state", |b| {
        b.iter(|| {
            model.inverse_dynamics(black_box(&q), black_box(&qd), black_box(&qdd), &mut tau);
            black_box(tau[0])
        })
    });
    for len in [36, 1152] {
        let (mut q, mut qd, mut qdd) = (vec![0.0; n * len], vec![0.0; n * len], vec![0.0; n * len]);
        for s in 0..len {
            let [a, b, c] = state(s);
            for i in 0..n {
                q[i * len + s] = a[i];
                qd[i * len + s] = b[i];
                qdd[i * len + s] = c[i];
            }
        }
        let mut tau = vec![0.0; n * len];
        let mut scratch = Vec::new();
        group.bench_function(format!("batch_{len}_states"), |b| {
            b.iter(|| {
                let states = StateBatch::new(n, len, &q, &qd, &qdd);
                model.inverse_dynamics_batch(states, &mut tau, &mut scratch);
                black_box(tau[0])
            })
        });
        // The search's ranking evaluation (single precision).
        group.bench_function(format!("batch_{len}_states_ranking"), |b| {
            b.iter(|| {
                let states = StateBatch::new(n, len, &q, &qd, &qdd);
                model.inverse_dynamics_batch_ranking(states, &mut tau, &mut scratch);
                black_box(tau[0])
            })
        });
    }
    // A gradient's batch: a candidate at `nodes` nodes and 12 rows of differences, the 6
    // velocity rows repeating the candidate's positions and accelerations, evaluated as a
    // plain batch and with those rows declared.
    for nodes in [12, 96] {
        let (rows, len) = (13, 13 * nodes);
        let (mut q, mut qd, mut qdd) = (vec![0.0; n * len], vec![0.0; n * len], vec![0.0; n * len]);
        for r in 0..rows {
            for m in 0..nodes {
                let [a, b, c] = state(m);
                let s = r * nodes + m;
                for i in 0..n {
                    let h = 1e-6 * (1.0 + s as f64 / len as f64);
                    q[i * len + s] = a[i] + if (1..7).contains(&r) { h } else { 0.0 };
                    qd[i * len + s] = b[i] + if r >= 7 { h } else { 0.0 };
                    qdd[i * len + s] = c[i];
                }
            }
        }
        let velocity = VelocityRows {
            group: nodes,
            start: 7,
            end: 13,
        };
        let mut tau = vec![0.0; n * len];
        let mut scratch = Vec::new();
        group.bench_function(format!("gradient_{nodes}_nodes_plain"), |b| {
            b.iter(|| {
                let states = StateBatch::new(n, len, &q, &qd, &qdd);
                model.inverse_dynamics_batch(states, &mut tau, &mut scratch);
                black_box(tau[0])
            })
        });
        group.bench_function(format!("gradient_{nodes}_nodes_velocity_rows"), |b| {
            b.iter(|| {
                let states = StateBatch::new(n, len, &q, &qd, &qdd);
                model.inverse_dynamics_batch_velocity_rows(
                    states,
                    velocity,
                    &mut tau,
                    &mut scratch,
                );
                black_box(tau[0])
            })
        });
    }
    group.finish();
}

criterion_group!(benches, model_evaluation, planning);
criterion_main!(benches);
