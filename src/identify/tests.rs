use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::physical::PhysicalModel;
use super::*;
use crate::dynamics::RigidBodyModel;
use crate::robot::Robot;

const FIXTURE: &str = include_str!("../../fixtures/robots/food-robot-6dof.json");

/// Random states inside the limits with ground-truth torques (noise-free).
pub(crate) fn synthetic(robot: &Robot, count: usize, seed: u64) -> SampleSet {
    let model = RigidBodyModel::new(robot).unwrap();
    let n = robot.dof();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut set = SampleSet {
        dof: n,
        ..SampleSet::default()
    };
    let mut tau = vec![0.0; n];
    for _ in 0..count {
        let mut q = Vec::new();
        let mut qd = Vec::new();
        let mut qdd = Vec::new();
        for j in robot.joints() {
            q.push(rng.random_range(j.limits.q_min..j.limits.q_max));
            qd.push(rng.random_range(-1.0..1.0) * j.limits.qd_max.unwrap_or(1.0));
            qdd.push(rng.random_range(-1.0..1.0) * j.limits.qdd_max.unwrap_or(1.0));
        }
        model.torque(&q, &qd, &qdd, &mut tau);
        set.q.extend(&q);
        set.qd.extend(&qd);
        set.qdd.extend(&qdd);
        set.tau.extend(&tau);
    }
    set
}

#[test]
fn split_is_80_10_10_seeded_and_disjoint() {
    let robot = Robot::from_json(FIXTURE).unwrap();
    let data = synthetic(&robot, 100, 1);
    let a = Split::new(&data.view(), 7).unwrap();
    let b = Split::new(&data.view(), 7).unwrap();
    let c = Split::new(&data.view(), 8).unwrap();
    assert_eq!(
        (a.train.len(), a.validation.len(), a.test.len()),
        (80, 10, 10)
    );
    assert_eq!(a.train.q, b.train.q);
    assert_ne!(a.train.q, c.train.q);
    let mut all: Vec<u64> = [&a.train, &a.validation, &a.test]
        .iter()
        .flat_map(|s| s.tau.iter().map(|t| t.to_bits()))
        .collect();
    all.sort_unstable();
    let mut orig: Vec<u64> = data.tau.iter().map(|t| t.to_bits()).collect();
    orig.sort_unstable();
    assert_eq!(all, orig, "the split neither drops nor duplicates samples");
}

#[test]
fn physical_identification_recovers_noise_free_torques() {
    let robot = Robot::from_json(FIXTURE).unwrap();
    let data = synthetic(&robot, 400, 2);
    let split = Split::new(&data.view(), 3).unwrap();
    let model = PhysicalModel::fit(&robot, &split.train.view()).unwrap();
    let metrics = Metrics::of(&model, &split, 0.0);
    assert!(
        metrics.test.rmse < 1e-6,
        "test RMSE {:e}",
        metrics.test.rmse
    );
    assert!(
        model.params().rank < 78,
        "rank {} should be deficient",
        model.params().rank
    );
    // Round trip through JSON predicts identically.
    let text = serde_json::to_string(&model).unwrap();
    let back: PhysicalModel = serde_json::from_str(&text).unwrap();
    assert_eq!(back, model);
    let (q, qd, qdd, _) = split.test.view().row(0);
    let (mut a, mut b) = (vec![0.0; 6], vec![0.0; 6]);
    model.inverse_dynamics(q, qd, qdd, &mut a);
    back.inverse_dynamics(q, qd, qdd, &mut b);
    assert_eq!(a, b);
}

#[test]
fn errors_are_zero_for_the_truth_and_relative_to_std() {
    let robot = Robot::from_json(FIXTURE).unwrap();
    let data = synthetic(&robot, 50, 4);
    let truth = RigidBodyModel::new(&robot).unwrap();
    let e = Errors::of(&truth, &data.view());
    assert_eq!(e.rmse, 0.0);
    assert!(e.relative_per_joint.iter().all(|r| *r == 0.0));
}
