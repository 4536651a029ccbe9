//! Hot paths of the ground-truth dynamics: one 6-joint inverse-dynamics call (target <= 1 us).

use std::hint::black_box;

use criterion::{Criterion, criterion_group, criterion_main};
use jouleplan::dynamics::RigidBodyModel;
use jouleplan::robot::Robot;

fn inverse_dynamics(c: &mut Criterion) {
    let robot = Robot::from_json(include_str!("../fixtures/robots/food-robot-6dof.json"))
        .expect("reference robot");
    let model = RigidBodyModel::new(&robot).expect("known dynamics");
    let q = [0.3, 0.5, -0.4, 0.2, 0.7, -1.0];
    let qd = [0.5, -0.8, 1.1, -0.3, 0.9, 1.5];
    let qdd = [1.0, 2.0, -1.5, 3.0, -2.0, 4.0];
    let mut tau = [0.0; 6];
    c.bench_function("rnea_6dof_full_torque", |b| {
        b.iter(|| {
            model.torque(black_box(&q), black_box(&qd), black_box(&qdd), &mut tau);
            black_box(tau[0])
        })
    });
    c.bench_function("mass_matrix_6dof", |b| {
        b.iter(|| black_box(model.mass_matrix(black_box(&q))))
    });
}

criterion_group!(benches, inverse_dynamics);
criterion_main!(benches);
