//! Planning time on the reference robot (fixed duration, 6 joints): the service default and the
//! paper's settings (Q = 200, Tmax = 400), with the known dynamics and with a trained RBF model.

use std::hint::black_box;

use criterion::{Criterion, criterion_group, criterion_main};
use jouleplan::dynamics::{InverseDynamics, RigidBodyModel};
use jouleplan::energy::EnergyModel;
use jouleplan::identify::model::ModelDocument;
use jouleplan::planner::{self, DurationSpec, OptimizerSpec, PlanRequest};
use jouleplan::robot::Robot;

fn request(optimizer: OptimizerSpec) -> PlanRequest {
    PlanRequest {
        start: vec![0.0, 0.2, -0.8, -0.5, 0.3, -1.0],
        goal: vec![1.2, 1.0, 0.0, 0.6, 1.2, 1.5],
        duration: DurationSpec::Fixed(3.0),
        energy_model: EnergyModel::Paper,
        optimizer,
        sample_period_s: None,
        time_weight: 0.0,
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
        let default = request(OptimizerSpec::default());
        group.bench_function(format!("default_{name}"), |b| {
            b.iter(|| black_box(planner::plan(&robot, dynamics, &default, None).expect("plan")))
        });
        let paper = request(OptimizerSpec::paper());
        group.bench_function(format!("paper_{name}"), |b| {
            b.iter(|| black_box(planner::plan(&robot, dynamics, &paper, None).expect("plan")))
        });
    }
    group.finish();
}

criterion_group!(benches, planning);
criterion_main!(benches);
