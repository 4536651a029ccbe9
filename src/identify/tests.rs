use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::physical::PhysicalModel;
use super::*;
use crate::dynamics::InverseDynamics;
use crate::dynamics::RigidBodyModel;
use crate::robot::Robot;

pub(crate) const FIXTURE: &str = include_str!("../../fixtures/robots/food-robot-6dof.json");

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
    crate::dynamics::tests::assert_declared_friction_is_the_step(&robot, &model);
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

/// Samples that are finite but huge put infinities in the regressor; nalgebra's SVD of such a
/// matrix never returned, so an upload's quality report (and training) spun for ever. Found by
/// a CSV of huge values run through the `dataset_csv` fuzz target (README, "Fuzzing").
#[test]
fn huge_samples_give_a_numerical_error_not_an_endless_svd() {
    let robot = Robot::from_json(FIXTURE).unwrap();
    let mut data = synthetic(&robot, 40, 5);
    for (k, v) in data.qd.iter_mut().enumerate() {
        *v = if k % 2 == 0 { 1e200 } else { -1e200 };
    }
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        let view = data.view();
        let sv = physical::regressor_singular_values(&robot, &view, 1).map(drop);
        let fit = PhysicalModel::fit(&robot, &view).map(drop);
        let _ = tx.send((sv, fit));
    });
    let (sv, fit) = rx
        .recv_timeout(std::time::Duration::from_secs(60))
        .expect("the regressor's SVD returns");
    assert!(matches!(sv, Err(IdentifyError::Numerical(_))), "{sv:?}");
    assert!(matches!(fit, Err(IdentifyError::Numerical(_))), "{fit:?}");
}

/// A layer's `dim` comes from the document: `neurons * dim` overflowed (a panic where overflow
/// is checked) before the dimension was compared with the model's. Found by a document with a
/// huge `dim` run through the `model_document` fuzz target (README, "Fuzzing").
#[test]
fn a_model_layer_of_huge_dimension_is_rejected() {
    let mut doc: serde_json::Value =
        serde_json::from_str(include_str!("../../fixtures/models/food-robot-6dof.json")).unwrap();
    for dim in [u64::MAX, 1 << 63] {
        doc["model"]["params"]["m_layer"]["dim"] = dim.into();
        let err = model::ModelDocument::from_json(&doc.to_string()).unwrap_err();
        assert!(err.to_string().contains("m layer"), "{err}");
    }
}

#[test]
fn errors_are_zero_for_the_truth_and_relative_to_std() {
    let robot = Robot::from_json(FIXTURE).unwrap();
    let data = synthetic(&robot, 50, 4);
    let truth = RigidBodyModel::new(&robot).unwrap();
    let e = Errors::of(&truth, &data.view());
    assert_eq!(e.rmse, 0.0);
    assert!(e.relative_per_joint.iter().all(|r| *r == Some(0.0)));
}

mod held_out {
    use super::*;
    use crate::dataset::{self, CycleConfig, Dataset, SimulationConfig};
    use crate::identify::model::Method;
    use crate::identify::pipeline::{self, TrainingRequest};

    #[test]
    fn time_split_keeps_the_record_order() {
        let robot = Robot::from_json(FIXTURE).unwrap();
        let data = synthetic(&robot, 100, 4);
        let split = Split::of_kind(&data.view(), SplitKind::Time, 7).unwrap();
        let rows = |set: &SampleSet| set.tau.clone();
        assert_eq!(rows(&split.train), data.tau[..80 * 6].to_vec());
        assert_eq!(rows(&split.validation), data.tau[80 * 6..90 * 6].to_vec());
        assert_eq!(rows(&split.test), data.tau[90 * 6..].to_vec());
        // The seed does not matter in time; the random split is the paper's.
        let other = Split::of_kind(&data.view(), SplitKind::Time, 8).unwrap();
        assert_eq!(other.test.tau, split.test.tau);
        let random = Split::of_kind(&data.view(), SplitKind::Random, 7).unwrap();
        assert_eq!(
            random.test.tau,
            Split::new(&data.view(), 7).unwrap().test.tau
        );
        assert_ne!(random.test.tau, split.test.tau);
        assert_eq!("time".parse::<SplitKind>(), Ok(SplitKind::Time));
        assert!("shuffled".parse::<SplitKind>().is_err());
    }

    /// A short production-like log of the reference robot: 4 taught points, Stribeck friction
    /// no model here has, 1 % torque noise.
    pub(crate) fn production_log(robot: &Robot, samples: usize, seed: u64) -> Dataset {
        dataset::simulate_robot(
            robot,
            &SimulationConfig {
                samples,
                period: 0.05,
                noise_tau: 0.1,
                seed,
                stribeck: 0.5,
                stribeck_velocity: 0.05,
                cycle: Some(CycleConfig::default()),
                ..SimulationConfig::default()
            },
        )
        .unwrap()
    }

    fn small(method: Method) -> TrainingRequest {
        TrainingRequest {
            method: Some(method),
            seed: 3,
            population: Some(6),
            iterations: Some(2),
            neurons: Some([8, 2, 24]),
            search_m_neurons: Some(4),
            search_samples: Some(200),
            ..TrainingRequest::default()
        }
    }

    fn torque_range(data: &Dataset) -> Vec<f64> {
        let n = data.joints();
        (0..n)
            .map(|j| {
                let (lo, hi) = (0..data.len())
                    .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), i| {
                        (a.min(data.tau(i)[j]), b.max(data.tau(i)[j]))
                    });
                hi - lo
            })
            .collect()
    }

    /// The largest |prediction| over `states` relative to the training torque range, worst joint.
    fn peak_ratio(model: &dyn InverseDynamics, states: &SampleSet, range: &[f64]) -> f64 {
        let n = states.dof;
        let mut tau = vec![0.0; n];
        let mut worst = 0.0f64;
        for s in 0..states.len() {
            let (q, qd, qdd, _) = states.view().row(s);
            model.inverse_dynamics(q, qd, qdd, &mut tau);
            for j in 0..n {
                let r = if tau[j].is_finite() {
                    tau[j].abs() / range[j]
                } else {
                    f64::INFINITY
                };
                worst = worst.max(r);
            }
        }
        worst
    }

    #[test]
    fn grey_box_stays_bounded_far_from_a_production_log_and_records_its_coverage() {
        let robot = Robot::from_json(FIXTURE).unwrap();
        let data = production_log(&robot, 600, 5);
        let doc =
            pipeline::train(&robot, &data, &small(Method::GreyBox), &mut |_| {}, None).unwrap();
        assert_eq!(doc.method, Method::GreyBox);
        assert_eq!(doc.metrics.split, Some(SplitKind::Time));
        let coverage = doc.coverage.clone().expect("coverage recorded");
        // Random states anywhere inside the limits: mostly far from 4 taught points.
        let far = synthetic(&robot, 400, 11);
        let outside = (0..far.len())
            .filter(|&s| {
                let (q, qd, qdd, _) = far.view().row(s);
                coverage.check(q, qd, qdd).outside
            })
            .count();
        assert!(
            outside > 350,
            "{outside} of 400 random states outside the coverage"
        );
        let range = torque_range(&data);
        let ratio = peak_ratio(&doc, &far, &range);
        // The true torques of such states are larger than the log's (faster moves): the
        // model must track them, not explode.
        let truth = RigidBodyModel::new(&robot).unwrap();
        let true_ratio = peak_ratio(&truth, &far, &range);
        assert!(
            ratio < 1.25 * true_ratio,
            "peak |tau^| is {ratio:.2} training torque ranges, the truth's {true_ratio:.2}"
        );
        // The paper's networks alone, with the time split and the noise-tied ridge floor, stay
        // within a few times the truth (before both: about 350 training ranges on this log).
        let rbf_request = TrainingRequest {
            noise_floor: Some(true),
            ..small(Method::IwoaRbf)
        };
        let rbf = pipeline::train(&robot, &data, &rbf_request, &mut |_| {}, None).unwrap();
        let rbf_ratio = peak_ratio(&rbf, &far, &range);
        // So the planner's default domain policy lets plans from the grey-box model leave the
        // data and keeps those from the black box inside.
        assert!(doc.physical_away_from_data());
        assert!(!rbf.physical_away_from_data());
        use crate::planner::DomainPolicy;
        assert_eq!(DomainPolicy::Auto.applied_to(&doc), DomainPolicy::Allow);
        assert_eq!(DomainPolicy::Auto.applied_to(&rbf), DomainPolicy::Avoid);
        assert_eq!(DomainPolicy::Allow.applied_to(&rbf), DomainPolicy::Allow);
        assert!(
            rbf_ratio < 4.0 * true_ratio,
            "iwoa-rbf: {rbf_ratio:.2} vs {true_ratio:.2}"
        );
        // Far from the data the residual is faded out: the grey-box model is the physical one.
        let crate::identify::model::ModelBody::GreyBox(grey) = &doc.model else {
            panic!("grey-box body");
        };
        let (mut a, mut b) = (vec![0.0; 6], vec![0.0; 6]);
        if let Some(gate) = &grey.gate {
            for s in 0..far.len() {
                let (q, qd, qdd, _) = far.view().row(s);
                if gate.coverage.distance(q, qd) > 10.0 * gate.width {
                    doc.inverse_dynamics(q, qd, qdd, &mut a);
                    grey.physical.inverse_dynamics(q, qd, qdd, &mut b);
                    for j in 0..6 {
                        assert!((a[j] - b[j]).abs() <= 1e-9 * (1.0 + b[j].abs()));
                    }
                }
            }
        }
        // The document round-trips with its coverage and gate; the batch agrees.
        let back = crate::identify::model::ModelDocument::from_json(&doc.to_json()).unwrap();
        assert_eq!(back, doc);
        // States far from the data and the log's own (near it, some partly faded), across
        // several blocks of the batched distances.
        let len = 77;
        let state = |s: usize| {
            if s.is_multiple_of(2) {
                let (q, qd, qdd, _) = far.view().row(s);
                (q, qd, qdd)
            } else {
                (data.q(7 * s), data.qd(7 * s), data.qdd(7 * s))
            }
        };
        let mut cols = [vec![0.0; 6 * len], vec![0.0; 6 * len], vec![0.0; 6 * len]];
        for s in 0..len {
            let (q, qd, qdd) = state(s);
            for j in 0..6 {
                cols[0][j * len + s] = q[j];
                cols[1][j * len + s] = qd[j];
                cols[2][j * len + s] = qdd[j];
            }
        }
        let mut batch = vec![0.0; 6 * len];
        let states = StateBatch::new(6, len, &cols[0], &cols[1], &cols[2]);
        doc.inverse_dynamics_batch(states, &mut batch, &mut Vec::new());
        let gate = grey.gate.as_ref().expect("a gate");
        let mut weights = vec![f64::NAN; len];
        gate.weights(&states, &mut weights);
        let faded = weights.iter().filter(|w| **w > 0.0 && **w < 1.0).count();
        assert!(faded > 0, "no state partly faded: {weights:?}");
        for s in 0..len {
            let (q, qd, qdd) = state(s);
            assert_eq!(
                weights[s].to_bits(),
                gate.weight(q, qd).to_bits(),
                "state {s}"
            );
            doc.inverse_dynamics(q, qd, qdd, &mut a);
            for j in 0..6 {
                assert!((batch[j * len + s] - a[j]).abs() <= 1e-9 * (1.0 + a[j].abs()));
            }
        }
        // Rows 1 to 3 of 11 states each repeat row 0's positions and accelerations with the
        // velocities of other states (some far, some near): declared as velocity rows, the
        // gated residual's torques are the plain batch's to the bit.
        let (group, rows) = (
            11,
            crate::dynamics::VelocityRows {
                group: 11,
                start: 1,
                end: 4,
            },
        );
        let mut moved = cols.clone();
        for j in 0..6 {
            for r in 1..4 {
                for m in 0..group {
                    moved[0][j * len + r * group + m] = cols[0][j * len + m];
                    moved[2][j * len + r * group + m] = cols[2][j * len + m];
                }
            }
        }
        let states = StateBatch::new(6, len, &moved[0], &moved[1], &moved[2]);
        let (mut plain, mut shared) = (vec![0.0; 6 * len], vec![f64::NAN; 6 * len]);
        doc.inverse_dynamics_batch(states, &mut plain, &mut Vec::new());
        doc.inverse_dynamics_batch_velocity_rows(states, rows, &mut shared, &mut Vec::new());
        for (k, (x, y)) in shared.iter().zip(&plain).enumerate() {
            assert_eq!(x.to_bits(), y.to_bits(), "entry {k}: {x} vs {y}");
        }
    }

    #[test]
    fn older_documents_without_coverage_still_load() {
        // The shipped model as documents were written before coverage, split and peak ratios.
        let text = include_str!("../../fixtures/models/food-robot-6dof.json");
        let mut older: serde_json::Value = serde_json::from_str(text).unwrap();
        let root = older.as_object_mut().unwrap();
        assert!(root.remove("coverage").is_some());
        let metrics = root["metrics"].as_object_mut().unwrap();
        metrics.remove("split");
        for set in ["train", "validation", "test"] {
            metrics[set].as_object_mut().unwrap().remove("peak_ratio");
        }
        let doc = crate::identify::model::ModelDocument::from_json(&older.to_string()).unwrap();
        assert!(doc.coverage.is_none());
        assert_eq!(doc.metrics.split, None);
        assert!(doc.metrics.test.peak_ratio.is_none());
    }

    #[test]
    fn quality_report_warns_about_a_narrow_log_for_black_box_methods() {
        let robot = Robot::from_json(FIXTURE).unwrap();
        let narrow = production_log(&robot, 400, 2);
        let r = quality::assess_dataset(&robot, &narrow, Some(Method::IwoaRbf)).unwrap();
        assert_eq!(r.samples, 400);
        assert!((r.duration_s - 399.0 * 0.05).abs() < 1e-9);
        assert!(r.identifiable_parameters > 0);
        assert!(
            r.warnings.iter().any(|w| w.contains("black-box")),
            "{:?} {}",
            r.warnings,
            r.workspace_coverage
        );
        let rich = dataset::simulate_robot(&robot, &SimulationConfig::default()).unwrap();
        let q = quality::assess_dataset(&robot, &rich, Some(Method::IwoaRbf)).unwrap();
        assert!(
            q.warnings.is_empty(),
            "{:?} {}",
            q.warnings,
            q.workspace_coverage
        );
        assert_eq!(q.excited_parameters, q.identifiable_parameters);
        assert!(q.regressor_condition.is_finite());
        assert!(q.joints.iter().all(|j| j.q_span > 0.5));
        // A record that barely moves: every joint flagged, fewer combinations excited.
        let still = dataset::simulate_robot(
            &robot,
            &SimulationConfig {
                samples: 400,
                period: 0.004,
                ..SimulationConfig::default()
            },
        )
        .unwrap();
        let s = quality::assess_dataset(&robot, &still, Some(Method::Physical)).unwrap();
        assert!(
            s.warnings.iter().any(|w| w.contains("span less")),
            "{:?}",
            s.warnings
        );
        assert!(s.warnings.iter().any(|w| w.contains("record lasts")));
        assert!(s.regressor_condition > q.regressor_condition);
    }

    #[test]
    fn the_ridge_floor_follows_the_noise() {
        use crate::identify::train::{noise_estimate, ridge_floor};
        // White noise of sigma 0.1 on a slow ramp: the successive-difference estimate finds it.
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let r: Vec<f64> = (0..4000)
            .map(|k| 1e-4 * k as f64 + 0.1 * (rng.random::<f64>() - 0.5) * 12f64.sqrt())
            .collect();
        let s = noise_estimate(&r, 2);
        assert!((s - 0.1).abs() < 0.01, "{s}");
        assert_eq!(noise_estimate(&[1.0, 2.0], 2), 0.0);
        let f = ridge_floor(0.1, 1000, 100.0).unwrap();
        assert!((f - (-7.0)).abs() < 1e-12);
        assert!(ridge_floor(0.0, 1000, 1.0).is_none());
    }
}

/// A positive budget below a nanosecond is the shortest budget for every method, not a
/// rejected zero (a fuzzer sent 3.4e-165 s and BP refused it as "must be positive").
#[test]
fn tiny_time_budgets_are_the_shortest_budget() {
    use super::model::Method;
    use super::pipeline::TrainingRequest;
    use std::time::Duration;
    assert_eq!(time_budget(0.0), None);
    assert_eq!(time_budget(3.4e-165), Some(Duration::from_nanos(1)));
    assert_eq!(time_budget(1.5), Some(Duration::from_millis(1500)));
    for method in [Method::Bp, Method::IwoaRbf, Method::GreyBox] {
        let request = TrainingRequest {
            method: Some(method),
            time_budget_s: Some(3.4e-165),
            ..TrainingRequest::default()
        };
        match method {
            Method::Bp => assert_eq!(
                request.mlp_settings().unwrap().time_budget,
                Some(Duration::from_nanos(1))
            ),
            _ => assert_eq!(request.rbf_settings().unwrap().time_budget_s, 3.4e-165),
        }
    }
}

/// Every model that declares a symmetric inertia ([`InverseDynamics::symmetric_inertia`], which
/// lets a gradient search take every acceleration derivative from one difference) has one:
/// `d tau / d qdd` by central differences equals its transpose at random states, for the known
/// dynamics, the linear-in-parameters fit, the shipped RBF model and that model carrying a
/// payload.
#[test]
fn models_that_declare_a_symmetric_inertia_have_one() {
    use crate::dynamics::payload::{Payload, WithPayload};
    let robot = Robot::from_json(FIXTURE).unwrap();
    let known = RigidBodyModel::new(&robot).unwrap();
    let data = synthetic(&robot, 400, 2);
    let physical = PhysicalModel::fit(&robot, &data.view()).unwrap();
    let shipped =
        model::ModelDocument::from_json(include_str!("../../fixtures/models/food-robot-6dof.json"))
            .unwrap();
    let payload = Payload {
        mass_kg: 2.0,
        com_m: [0.01, 0.0, 0.08],
        inertia_kg_m2: [0.004, 0.004, 0.002, 0.0, 0.0, 0.0],
    };
    let carrying = WithPayload::new(&shipped, &robot, &payload);
    let models: [(&str, &dyn InverseDynamics); 4] = [
        ("known", &known),
        ("physical", &physical),
        ("rbf", &shipped),
        ("rbf with payload", &carrying),
    ];
    let states = synthetic(&robot, 5, 11);
    let n = robot.dof();
    for (name, model) in models {
        assert!(model.symmetric_inertia(), "{name}");
        for s in 0..5 {
            let at = s * n..(s + 1) * n;
            let (q, qd) = (&states.q[at.clone()], &states.qd[at.clone()]);
            let mut jacobian = vec![0.0; n * n];
            for k in 0..n {
                let h = 1e-4;
                let (mut up, mut down) = (
                    states.qdd[at.clone()].to_vec(),
                    states.qdd[at.clone()].to_vec(),
                );
                up[k] += h;
                down[k] -= h;
                let (mut tu, mut td) = (vec![0.0; n], vec![0.0; n]);
                model.inverse_dynamics(q, qd, &up, &mut tu);
                model.inverse_dynamics(q, qd, &down, &mut td);
                for i in 0..n {
                    jacobian[i * n + k] = (tu[i] - td[i]) / (2.0 * h);
                }
            }
            let scale = jacobian.iter().fold(0.0f64, |m, v| m.max(v.abs()));
            for i in 0..n {
                for k in 0..i {
                    let (a, b) = (jacobian[i * n + k], jacobian[k * n + i]);
                    assert!(
                        (a - b).abs() <= 1e-7 * scale,
                        "{name}, state {s}: d tau_{i} / d qdd_{k} = {a}, transposed {b}"
                    );
                }
            }
        }
    }
}
