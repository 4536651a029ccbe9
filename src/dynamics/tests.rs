//! Physics identities and an independent cross-check of the Newton-Euler code.

use nalgebra::{DMatrix, DVector};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Deserialize;

use super::*;
use crate::robot::Robot;

const FIXTURE: &str = include_str!("../../fixtures/robots/food-robot-6dof.json");
const PINOCCHIO: &str = include_str!("../../fixtures/reference/pinocchio-dynamics.json");

fn reference() -> (Robot, RigidBodyModel) {
    let robot = Robot::from_json(FIXTURE).unwrap();
    let model = RigidBodyModel::new(&robot).unwrap();
    (robot, model)
}

/// A random state inside the position limits and drive ratings.
fn random_state(robot: &Robot, rng: &mut ChaCha8Rng) -> (Vec<f64>, Vec<f64>, Vec<f64>) {
    let mut q = Vec::new();
    let mut qd = Vec::new();
    let mut qdd = Vec::new();
    for j in robot.joints() {
        q.push(rng.random_range(j.limits.q_min..j.limits.q_max));
        let v = j.limits.qd_max.unwrap_or(2.0);
        qd.push(rng.random_range(-v..v));
        let a = j.limits.qdd_max.unwrap_or(5.0);
        qdd.push(rng.random_range(-a..a));
    }
    (q, qd, qdd)
}

#[derive(Deserialize)]
struct Case {
    q: Vec<f64>,
    qd: Vec<f64>,
    qdd: Vec<f64>,
    tau_rigid: Vec<f64>,
    mass_matrix: Vec<Vec<f64>>,
    gravity: Vec<f64>,
    velocity: Vec<f64>,
}

#[derive(Deserialize)]
struct Reference {
    cases: Vec<Case>,
}

fn max_abs_diff(a: &[f64], b: &[f64]) -> f64 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f64::max)
}

#[test]
fn agrees_with_pinocchio() {
    let (robot, model) = reference();
    let reference: Reference = serde_json::from_str(PINOCCHIO).unwrap();
    assert!(reference.cases.len() >= 50);
    let armature: Vec<f64> = robot.links().unwrap().iter().map(|l| l.armature).collect();
    let mut tau = vec![0.0; 6];
    let mut worst: f64 = 0.0;
    for case in &reference.cases {
        model.rigid_torque(&case.q, &case.qd, &case.qdd, &mut tau);
        worst = worst.max(max_abs_diff(&tau, &case.tau_rigid));
        worst = worst.max(max_abs_diff(&model.gravity_torque(&case.q), &case.gravity));
        worst = worst.max(max_abs_diff(
            &model.velocity_torque(&case.q, &case.qd),
            &case.velocity,
        ));
        let mut m = model.mass_matrix(&case.q);
        for (i, a) in armature.iter().enumerate() {
            m[(i, i)] -= a;
        }
        for (i, row) in case.mass_matrix.iter().enumerate() {
            for (j, v) in row.iter().enumerate() {
                worst = worst.max((m[(i, j)] - v).abs());
            }
        }
    }
    assert!(
        worst < 1e-9,
        "largest difference from Pinocchio {worst:e} N*m"
    );
}

#[test]
fn mass_matrix_is_symmetric_positive_definite() {
    let (robot, model) = reference();
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    for _ in 0..200 {
        let (q, _, _) = random_state(&robot, &mut rng);
        let m = model.mass_matrix(&q);
        // Symmetry of the raw columns, before the averaging in mass_matrix.
        let n = model.dof();
        let zero = vec![0.0; n];
        let mut raw = DMatrix::zeros(n, n);
        let mut col = vec![0.0; n];
        for j in 0..n {
            let mut unit = vec![0.0; n];
            unit[j] = 1.0;
            rnea::rnea(
                &model.dh_for_tests(),
                model.link_params(),
                &nalgebra::Vector3::zeros(),
                &q,
                &zero,
                &unit,
                &mut col,
            );
            raw.set_column(j, &DVector::from_column_slice(&col));
        }
        assert!((&raw - raw.transpose()).abs().max() < 1e-12);
        let eig = m.clone().symmetric_eigen().eigenvalues;
        assert!(eig.min() > 0.0, "M not positive-definite at {q:?}: {eig}");
        assert!(m.clone().cholesky().is_some());
    }
}

#[test]
fn gravity_is_the_gradient_of_potential_energy() {
    let (robot, model) = reference();
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    let h = 1e-6;
    for _ in 0..50 {
        let (q, _, _) = random_state(&robot, &mut rng);
        let g = model.gravity_torque(&q);
        for i in 0..q.len() {
            let mut qp = q.clone();
            let mut qm = q.clone();
            qp[i] += h;
            qm[i] -= h;
            let dv = (model.potential_energy(&qp) - model.potential_energy(&qm)) / (2.0 * h);
            assert!(
                (dv - g[i]).abs() < 1e-6,
                "joint {i}: dV/dq {dv} vs G {}",
                g[i]
            );
        }
    }
}

#[test]
fn torque_decomposes_into_m_qdd_plus_c_qd_plus_g() {
    let (robot, model) = reference();
    let armature: Vec<f64> = robot.links().unwrap().iter().map(|l| l.armature).collect();
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let mut tau = vec![0.0; 6];
    for _ in 0..100 {
        let (q, qd, qdd) = random_state(&robot, &mut rng);
        model.rigid_torque(&q, &qd, &qdd, &mut tau);
        let m = model.mass_matrix(&q);
        let mqdd = &m * DVector::from_column_slice(&qdd);
        let c = model.velocity_torque(&q, &qd);
        let g = model.gravity_torque(&q);
        for i in 0..6 {
            let sum = mqdd[i] - armature[i] * qdd[i] + c[i] + g[i];
            assert!(
                (sum - tau[i]).abs() < 1e-10,
                "joint {i}: {sum} vs {}",
                tau[i]
            );
        }
    }
}

#[test]
fn power_balance_along_a_trajectory() {
    // d/dt (0.5 qd^T M qd) = qd^T (tau - G) for the conservative part (armature included in M,
    // friction excluded).
    let (robot, model) = reference();
    let armature: Vec<f64> = robot.links().unwrap().iter().map(|l| l.armature).collect();
    let traj = |t: f64| -> (Vec<f64>, Vec<f64>, Vec<f64>) {
        let mut q = Vec::new();
        let mut qd = Vec::new();
        let mut qdd = Vec::new();
        for (i, j) in robot.joints().iter().enumerate() {
            let mid = 0.5 * (j.limits.q_min + j.limits.q_max);
            let amp = 0.3 * (j.limits.q_max - j.limits.q_min);
            let w = 0.7 + 0.3 * i as f64;
            q.push(mid + amp * (w * t).sin());
            qd.push(amp * w * (w * t).cos());
            qdd.push(-amp * w * w * (w * t).sin());
        }
        (q, qd, qdd)
    };
    let mut tau = vec![0.0; 6];
    let h = 1e-5;
    for k in 0..40 {
        let t = 0.1 * k as f64;
        let (q, qd, qdd) = traj(t);
        model.rigid_torque(&q, &qd, &qdd, &mut tau);
        let g = model.gravity_torque(&q);
        let power: f64 = (0..6)
            .map(|i| qd[i] * (tau[i] + armature[i] * qdd[i] - g[i]))
            .sum();
        let (qp, qdp, _) = traj(t + h);
        let (qm, qdm, _) = traj(t - h);
        let dke = (model.kinetic_energy(&qp, &qdp) - model.kinetic_energy(&qm, &qdm)) / (2.0 * h);
        assert!(
            (dke - power).abs() < 1e-6 * (1.0 + power.abs()),
            "t = {t}: dKE/dt {dke} vs qd^T (tau - G) {power}"
        );
    }
}

#[test]
fn armature_and_friction_add_per_joint() {
    let (robot, model) = reference();
    let links = robot.links().unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    let (q, mut qd, qdd) = random_state(&robot, &mut rng);
    qd[2] = 0.0; // at rest: Coulomb friction contributes nothing
    let mut full = vec![0.0; 6];
    let mut rigid = vec![0.0; 6];
    model.torque(&q, &qd, &qdd, &mut full);
    model.rigid_torque(&q, &qd, &qdd, &mut rigid);
    for i in 0..6 {
        let l = &links[i];
        let extra = l.armature * qdd[i]
            + l.viscous_friction * qd[i]
            + l.coulomb_friction * qd[i].signum() * f64::from(qd[i] != 0.0);
        assert!((full[i] - rigid[i] - extra).abs() < 1e-12, "joint {i}");
    }
    assert_eq!(sign(0.0), 0.0);
    assert_eq!(sign(-0.0), 0.0);
    assert_eq!(sign(-1e-300), -1.0);
}

/// A one-link arm rotating about a horizontal axis, point-like mass at the tip.
fn pendulum_robot(m: f64, l: f64, izz: f64) -> Robot {
    let json = format!(
        r#"{{"name": "pendulum", "gravity": [0.0, -9.81, 0.0],
        "joints": [{{"d": 0.0, "a": {l}, "alpha": 0.0, "q_min": -3.0, "q_max": 3.0,
                     "drive": {{"voltage": 24.0, "transmission": 0.01, "torque_constant": 0.1}}}}],
        "known_dynamics": {{"links": [{{"mass": {m}, "com": [0.0, 0.0, 0.0],
                     "inertia": [{izz}, {izz}, {izz}, 0.0, 0.0, 0.0]}}]}}}}"#
    );
    Robot::from_json(&json).unwrap()
}

#[test]
fn one_link_pendulum_closed_form() {
    let (m, l, izz, g) = (2.0, 0.5, 0.01, 9.81);
    let model = RigidBodyModel::new(&pendulum_robot(m, l, izz)).unwrap();
    let mut tau = [0.0];
    for &(q, qd, qdd) in &[(0.3, 0.0, 0.0), (-1.2, 2.0, 3.0), (2.5, -1.0, -4.0)] {
        model.torque(&[q], &[qd], &[qdd], &mut tau);
        let expected = (m * l * l + izz) * qdd + m * g * l * f64::cos(q);
        assert!(
            (tau[0] - expected).abs() < 1e-12,
            "{} vs {expected}",
            tau[0]
        );
    }
}

#[test]
fn two_link_planar_arm_closed_form() {
    let (m1, m2, l1, l2, i1, i2, g) = (3.0, 2.0, 0.6, 0.4, 0.02, 0.01, 9.81);
    let json = format!(
        r#"{{"name": "planar-2r", "gravity": [0.0, -9.81, 0.0],
        "joints": [
          {{"d": 0.0, "a": {l1}, "alpha": 0.0, "q_min": -3.0, "q_max": 3.0,
            "drive": {{"voltage": 24.0, "transmission": 0.01, "torque_constant": 0.1}}}},
          {{"d": 0.0, "a": {l2}, "alpha": 0.0, "q_min": -3.0, "q_max": 3.0,
            "drive": {{"voltage": 24.0, "transmission": 0.01, "torque_constant": 0.1}}}}],
        "known_dynamics": {{"links": [
          {{"mass": {m1}, "com": [0.0, 0.0, 0.0], "inertia": [{i1}, {i1}, {i1}, 0.0, 0.0, 0.0]}},
          {{"mass": {m2}, "com": [0.0, 0.0, 0.0], "inertia": [{i2}, {i2}, {i2}, 0.0, 0.0, 0.0]}}]}}}}"#
    );
    let robot = Robot::from_json(&json).unwrap();
    let model = RigidBodyModel::new(&robot).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let mut tau = [0.0; 2];
    for _ in 0..20 {
        let q = [rng.random_range(-3.0..3.0), rng.random_range(-3.0..3.0)];
        let qd = [rng.random_range(-2.0..2.0), rng.random_range(-2.0..2.0)];
        let qdd = [rng.random_range(-5.0..5.0), rng.random_range(-5.0..5.0)];
        model.torque(&q, &qd, &qdd, &mut tau);
        let (c1, c2, s2, c12) = (q[0].cos(), q[1].cos(), q[1].sin(), (q[0] + q[1]).cos());
        let m11 = m1 * l1 * l1 + m2 * (l1 * l1 + l2 * l2 + 2.0 * l1 * l2 * c2) + i1 + i2;
        let m12 = m2 * (l2 * l2 + l1 * l2 * c2) + i2;
        let m22 = m2 * l2 * l2 + i2;
        let hh = m2 * l1 * l2 * s2;
        let t1 = m11 * qdd[0] + m12 * qdd[1] - hh * (2.0 * qd[0] * qd[1] + qd[1] * qd[1])
            + (m1 + m2) * g * l1 * c1
            + m2 * g * l2 * c12;
        let t2 = m12 * qdd[0] + m22 * qdd[1] + hh * qd[0] * qd[0] + m2 * g * l2 * c12;
        assert!(
            (tau[0] - t1).abs() < 1e-10 && (tau[1] - t2).abs() < 1e-10,
            "{tau:?} vs [{t1}, {t2}]"
        );

        let tip = model.kinematics().end_effector(&q).translation.vector;
        assert!((tip.x - (l1 * c1 + l2 * c12)).abs() < 1e-14);
        assert!((tip.y - (l1 * q[0].sin() + l2 * (q[0] + q[1]).sin())).abs() < 1e-14);
    }
}

#[test]
fn kinematics_frames_chain_dh_transforms() {
    let (robot, model) = reference();
    let frames = model.kinematics().frames(&[0.0; 6]);
    assert_eq!(frames.len(), 6);
    // At the zero configuration frame 1 sits at (a1, 0, d1) = (0.1172, 0, 0).
    let p1 = frames[0].translation.vector;
    assert!((p1.x - 0.1172).abs() < 1e-15 && p1.y.abs() < 1e-15 && p1.z.abs() < 1e-15);
    // Rotations stay orthonormal along the chain.
    let mut rng = ChaCha8Rng::seed_from_u64(6);
    let (q, _, _) = random_state(&robot, &mut rng);
    for f in model.kinematics().frames(&q) {
        let r = f.rotation.matrix();
        assert!(
            (r * r.transpose() - nalgebra::Matrix3::identity())
                .abs()
                .max()
                < 1e-14
        );
        assert!((r.determinant() - 1.0).abs() < 1e-14);
    }
}

#[test]
fn robot_without_dynamics_has_no_simulator() {
    let mut spec: crate::robot::RobotSpec = serde_json::from_str(FIXTURE).unwrap();
    spec.known_dynamics = None;
    let robot = Robot::from_spec(spec).unwrap();
    assert!(matches!(
        RigidBodyModel::new(&robot),
        Err(DynamicsError::NoKnownDynamics { .. })
    ));
}

/// The default batch reads its states joint-major and equals the states one by one, bit for
/// bit; a batch of another joint count is refused.
#[test]
fn the_default_batch_is_the_states_one_by_one() {
    let (robot, model) = reference();
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let (n, len) = (robot.dof(), 5);
    let states: Vec<_> = (0..len).map(|_| random_state(&robot, &mut rng)).collect();
    // Part `k` (0: q, 1: qd, 2: qdd) of every state, joint-major.
    let joint_major = |k: usize| -> Vec<f64> {
        (0..n)
            .flat_map(|i| states.iter().map(move |s| [&s.0, &s.1, &s.2][k][i]))
            .collect()
    };
    let (q, qd, qdd) = (joint_major(0), joint_major(1), joint_major(2));
    let batch = StateBatch::new(n, len, &q, &qd, &qdd);
    assert_eq!((batch.len(), batch.dof()), (len, n));
    let mut tau = vec![f64::NAN; n * len];
    model.inverse_dynamics_batch(batch, &mut tau, &mut Vec::new());
    let (mut a, mut b, mut c, mut one) = (vec![0.0; n], vec![0.0; n], vec![0.0; n], vec![0.0; n]);
    for (s, (sq, sqd, sqdd)) in states.iter().enumerate() {
        batch.state(s, &mut a, &mut b, &mut c);
        assert_eq!((&a, &b, &c), (sq, sqd, sqdd), "state {s} read back");
        model.inverse_dynamics(sq, sqd, sqdd, &mut one);
        for i in 0..n {
            assert_eq!(
                tau[i * len + s].to_bits(),
                one[i].to_bits(),
                "state {s}, joint {i}"
            );
        }
    }
    let single = StateBatch::one(&states[0].0, &states[0].1, &states[0].2);
    assert_eq!((single.len(), single.dof()), (1, n));
    let fewer = StateBatch::new(n - 1, len, &q, &qd, &qdd);
    let refused = std::panic::catch_unwind(|| {
        model.inverse_dynamics_batch(fewer, &mut vec![0.0; n * len], &mut Vec::new());
    });
    assert!(
        refused.is_err(),
        "a batch of {} joints for a model of {n}",
        n - 1
    );
}

/// The shipped RBF model (`fixtures/models`); the planner's tests plan from it too.
pub(crate) fn shipped_model() -> crate::identify::model::ModelDocument {
    crate::identify::model::ModelDocument::from_json(include_str!(
        "../../fixtures/models/food-robot-6dof.json"
    ))
    .unwrap()
}

/// Torques of one state through `dynamics`.
fn torque_of(dynamics: &dyn InverseDynamics, q: &[f64], qd: &[f64], qdd: &[f64]) -> Vec<f64> {
    let mut tau = vec![0.0; q.len()];
    dynamics.inverse_dynamics(q, qd, qdd, &mut tau);
    tau
}

/// The largest change of any joint's torque between two states.
fn largest_change(a: &[f64], b: &[f64]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f64::max)
}

/// Checks [`ReversalRamp`] on `dynamics` (whose Coulomb friction jumps by at least `jump` N*m
/// at a reversal of joint `k`) at random states: outside the band and at rest the torques are
/// the dynamics' own, to the bit; inside it they are continuous across the reversal and at the
/// band's edges; a batch is its states one by one.
fn check_ramp(robot: &Robot, dynamics: &dyn InverseDynamics, jump: f64) {
    let n = robot.dof();
    let ramped = ReversalRamp::new(dynamics, 0.05);
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let eps = 1e-9;
    for _ in 0..50 {
        let (q, mut qd, qdd) = random_state(robot, &mut rng);
        let k = rng.random_range(0..n);
        // Outside every band: the dynamics' own torques.
        for v in qd.iter_mut() {
            *v = v.signum() * (v.abs() + 0.05);
        }
        assert_eq!(
            torque_of(&ramped, &q, &qd, &qdd),
            torque_of(dynamics, &q, &qd, &qdd)
        );
        // Across the reversal of joint k: the dynamics jump, the ramp does not.
        let mut at = |v: f64| {
            qd[k] = v;
            (
                torque_of(dynamics, &q, &qd, &qdd),
                torque_of(&ramped, &q, &qd, &qdd),
            )
        };
        let ((raw_lo, ramp_lo), (raw_hi, ramp_hi)) = (at(-eps), at(eps));
        assert!(
            largest_change(&raw_lo, &raw_hi) >= jump,
            "no step to remove"
        );
        assert!(largest_change(&ramp_lo, &ramp_hi) < 1e-6);
        // At rest in joint k: no Coulomb torque either way.
        let (raw, ramp) = at(0.0);
        assert_eq!(raw, ramp);
        // At the band's edges: continuous, and the dynamics' own just outside.
        for edge in [-0.05, 0.05] {
            let ((_, inside), (outside_raw, outside)) = (at(edge * (1.0 - 1e-9)), at(edge));
            assert_eq!(outside, outside_raw);
            assert!(largest_change(&inside, &outside) < 1e-6);
        }
        // A batch of states near the reversal is its states one by one.
        let speeds = [-0.04, -0.01, 0.0, 0.02, 0.07];
        let mut batch = [vec![0.0; n * 5], vec![0.0; n * 5], vec![0.0; n * 5]];
        let mut one_by_one = vec![0.0; n * 5];
        for (s, &v) in speeds.iter().enumerate() {
            qd[k] = v;
            let tau = torque_of(&ramped, &q, &qd, &qdd);
            for i in 0..n {
                batch[0][i * 5 + s] = q[i];
                batch[1][i * 5 + s] = qd[i];
                batch[2][i * 5 + s] = qdd[i];
                one_by_one[i * 5 + s] = tau[i];
            }
        }
        let mut tau = vec![0.0; n * 5];
        let states = StateBatch::new(n, 5, &batch[0], &batch[1], &batch[2]);
        ramped.inverse_dynamics_batch(states, &mut tau, &mut Vec::new());
        assert!(largest_change(&tau, &one_by_one) < 1e-9);
    }
}

#[test]
fn the_reversal_ramp_removes_the_known_dynamics_friction_step() {
    let (robot, model) = reference();
    let Some(CoulombFriction::Diagonal(coulomb)) = model.coulomb_friction() else {
        panic!("known dynamics declare their joint friction");
    };
    let smallest = coulomb.iter().copied().fold(f64::INFINITY, f64::min);
    assert!(smallest > 0.0, "the reference robot has Coulomb friction");
    check_ramp(&robot, &model, 1.9 * smallest);
}

#[test]
fn the_reversal_ramp_removes_the_shipped_models_friction_step() {
    let (robot, _) = reference();
    let doc = shipped_model();
    assert!(
        doc.coulomb_friction().is_some(),
        "the shipped model has a friction extension"
    );
    // Its friction matrix's rows: the smallest step any joint's reversal makes somewhere.
    check_ramp(&robot, &doc, 1e-3);
}

/// A dynamics that declares no Coulomb friction passes through the ramp unchanged.
#[test]
fn the_reversal_ramp_leaves_undeclared_friction_alone() {
    struct Undeclared<'a>(&'a RigidBodyModel);
    impl InverseDynamics for Undeclared<'_> {
        fn dof(&self) -> usize {
            self.0.dof()
        }
        fn inverse_dynamics(&self, q: &[f64], qd: &[f64], qdd: &[f64], tau: &mut [f64]) {
            self.0.inverse_dynamics(q, qd, qdd, tau);
        }
    }
    let (robot, model) = reference();
    let undeclared = Undeclared(&model);
    let ramped = ReversalRamp::new(&undeclared, 0.5);
    let mut rng = ChaCha8Rng::seed_from_u64(6);
    for _ in 0..20 {
        let (q, qd, qdd) = random_state(&robot, &mut rng);
        let qd: Vec<f64> = qd.iter().map(|v| 0.01 * v).collect();
        assert_eq!(
            torque_of(&ramped, &q, &qd, &qdd),
            torque_of(&model, &q, &qd, &qdd)
        );
    }
}

/// The Coulomb friction `dynamics` declares ([`InverseDynamics::coulomb_friction`]) is the
/// step its torques take where a joint reverses: at random states, for every joint `k`,
/// `tau(qd_k = +eps) - tau(qd_k = -eps) = 2 F_ik` for every `i`, to within the smooth part's
/// change over `2 eps`.
pub(crate) fn assert_declared_friction_is_the_step(robot: &Robot, dynamics: &dyn InverseDynamics) {
    let n = robot.dof();
    let friction = dynamics
        .coulomb_friction()
        .expect("the dynamics declares its Coulomb friction");
    let mut rng = ChaCha8Rng::seed_from_u64(8);
    let eps = 1e-8;
    let mut largest = 0.0f64;
    for _ in 0..20 {
        let (q, mut qd, qdd) = random_state(robot, &mut rng);
        for k in 0..n {
            let keep = qd[k];
            qd[k] = eps;
            let up = torque_of(dynamics, &q, &qd, &qdd);
            qd[k] = -eps;
            let down = torque_of(dynamics, &q, &qd, &qdd);
            qd[k] = keep;
            for i in 0..n {
                let f = friction.coefficient(n, i, k);
                largest = largest.max(f.abs());
                let step = up[i] - down[i];
                assert!(
                    (step - 2.0 * f).abs() < 1e-5 * (1.0 + f.abs()),
                    "joint {i}'s torque steps by {step} at joint {k}'s reversal, declared {}",
                    2.0 * f
                );
            }
        }
    }
    assert!(largest > 0.0, "the declared friction is not all zero");
}

#[test]
fn declared_friction_is_the_step_of_the_known_dynamics_and_the_shipped_model() {
    let (robot, model) = reference();
    assert_declared_friction_is_the_step(&robot, &model);
    let doc = shipped_model();
    assert_declared_friction_is_the_step(&robot, &doc);
}
