use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::physical::PhysicalModel;
use super::*;
use crate::dynamics::InverseDynamics;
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

mod rbf_tests {
    use super::*;
    use crate::identify::rbf::*;

    fn layer_from(points: &[f64], dim: usize, count: usize, scale: f64, mix: usize) -> HiddenLayer {
        let (order, radius) = farthest_point_order(points, dim, count);
        let r = radius[order.len() - 1].max(1e-3);
        HiddenLayer {
            dim,
            centres: order
                .iter()
                .flat_map(|&i| points[i * dim..(i + 1) * dim].to_vec())
                .collect(),
            spreads: vec![scale * r; order.len()],
            kernels: (0..order.len())
                .map(|j| Kernel::ALL[(j * mix) % 3])
                .collect(),
            input_weights: Vec::new(),
        }
    }

    fn structure_for(
        robot: &Robot,
        data: &SampleSet,
        counts: (usize, usize, usize),
        coriolis: Coriolis,
    ) -> (Structure, Normalisation) {
        let n = robot.dof();
        let (lo, hi) = robot.position_limits();
        let vmax: Vec<f64> = robot
            .joints()
            .iter()
            .map(|j| j.limits.qd_max.unwrap_or(1.0))
            .collect();
        let norm = Normalisation::new(&lo, &hi, &vmax);
        let mut xq = vec![0.0; data.len() * n];
        let mut xc = vec![0.0; data.len() * 2 * n];
        for s in 0..data.len() {
            let (q, qd, _, _) = data.view().row(s);
            norm.apply(
                q,
                qd,
                &mut xq[s * n..(s + 1) * n],
                &mut xc[s * 2 * n..(s + 1) * 2 * n],
            );
        }
        let s = Structure {
            m: layer_from(&xq, n, counts.0, 1.5, 1),
            c: layer_from(&xc, 2 * n, counts.1, 1.5, 1),
            g: layer_from(&xq, n, counts.2, 1.5, 1),
            friction: true,
            coriolis,
            gravity: Gravity::Network,
            m_chain: false,
        };
        (s, norm)
    }

    /// `structure` with its M layer repeated once per chain group `a < n - 1`, group `a`
    /// ignoring `q_0 ..= q_a` ([`Mass::Chain`]'s layout).
    fn chained(mut structure: Structure) -> Structure {
        let m = &structure.m;
        let n = m.dim;
        let mut layer = HiddenLayer {
            dim: n,
            centres: Vec::new(),
            spreads: Vec::new(),
            kernels: Vec::new(),
            input_weights: Vec::new(),
        };
        for a in 0..n - 1 {
            for j in 0..m.neurons() {
                layer
                    .centres
                    .extend_from_slice(&m.centres[j * n..(j + 1) * n]);
                layer.spreads.push(m.spreads[j]);
                layer.kernels.push(m.kernels[j]);
                layer
                    .input_weights
                    .extend((0..n).map(|d| if d <= a { 0.0 } else { 1.0 }));
            }
        }
        structure.m = layer;
        structure.m_chain = true;
        structure
    }

    #[test]
    fn chain_entries_ignore_the_joints_before_them() {
        // M^_ab may only depend on q_(a+1) ..: moving q_0 ..= q_a leaves it exactly unchanged,
        // while the model as a whole does depend on those joints.
        let robot = Robot::from_json(FIXTURE).unwrap();
        let data = synthetic(&robot, 300, 12);
        let (structure, norm) = structure_for(&robot, &data, (6, 4, 12), Coriolis::Christoffel);
        let model = fit_output_weights(&chained(structure), &norm, &data.view(), 1e-8).unwrap();
        let n = robot.dof();
        let mut changed = 0;
        for s in [3, 77, 150] {
            let (q, _, _, _) = data.view().row(s);
            let base = model.mass_matrix(q);
            for d in 0..n {
                let mut moved = q.to_vec();
                moved[d] += 0.3;
                let m = model.mass_matrix(&moved);
                for a in 0..n {
                    for b in a..n {
                        if d <= a {
                            assert_eq!(
                                m[a * n + b].to_bits(),
                                base[a * n + b].to_bits(),
                                "M_{a}{b} moved with q_{d}"
                            );
                        } else if (m[a * n + b] - base[a * n + b]).abs() > 1e-9 {
                            changed += 1;
                        }
                    }
                }
            }
        }
        assert!(
            changed > 20,
            "only {changed} entries depend on later joints"
        );
    }

    #[test]
    fn small_network_reproduces_a_smooth_function() {
        // One joint, no motion: tau = G(q) = 3 sin(2q) + 1.
        let n = 1;
        let q: Vec<f64> = (0..200).map(|i| -1.5 + 3.0 * i as f64 / 199.0).collect();
        let zero = vec![0.0; q.len()];
        let tau: Vec<f64> = q.iter().map(|x| 3.0 * (2.0 * x).sin() + 1.0).collect();
        let samples = Samples::new(n, &q, &zero, &zero, &tau).unwrap();
        let norm = Normalisation::new(&[-1.5], &[1.5], &[1.0]);
        let xq: Vec<f64> = q.iter().map(|v| v / 1.5).collect();
        let xc: Vec<f64> = xq.iter().flat_map(|v| [*v, 0.0]).collect();
        let structure = Structure {
            m: layer_from(&xq, 1, 3, 1.5, 1),
            c: layer_from(&xc, 2, 3, 1.5, 1),
            g: layer_from(&xq, 1, 16, 4.0, 0),
            friction: false,
            coriolis: Coriolis::Network,
            gravity: Gravity::Network,
            m_chain: false,
        };
        let model = fit_output_weights(&structure, &norm, &samples, 1e-12).unwrap();
        let mut out = [0.0];
        let mut worst: f64 = 0.0;
        for i in 0..100 {
            let x = -1.4 + 2.8 * i as f64 / 99.0;
            model.inverse_dynamics(&[x], &[0.0], &[0.0], &mut out);
            worst = worst.max((out[0] - (3.0 * (2.0 * x).sin() + 1.0)).abs());
        }
        assert!(worst < 1e-3, "largest error {worst}");
    }

    #[test]
    fn least_squares_weights_solve_the_normal_equations() {
        for coriolis in [Coriolis::Network, Coriolis::Christoffel] {
            for gravity in [Gravity::Network, Gravity::Potential] {
                normal_equations_hold(coriolis, gravity, false, false);
            }
        }
        // Input weights change the features, not the linear algebra.
        normal_equations_hold(Coriolis::Christoffel, Gravity::Potential, true, false);
        // The chain form: the free weights solve them, the others are exact zeros.
        for coriolis in [Coriolis::Network, Coriolis::Christoffel] {
            normal_equations_hold(coriolis, Gravity::Network, false, true);
        }
    }

    fn normal_equations_hold(coriolis: Coriolis, gravity: Gravity, weighted: bool, chain: bool) {
        // Tiny problem: the gradient of the ridge objective vanishes at the solution.
        let robot_json = FIXTURE;
        let robot = Robot::from_json(robot_json).unwrap();
        let data = synthetic(&robot, 120, 9);
        let (mut structure, norm) = structure_for(&robot, &data, (2, 2, 3), coriolis);
        structure.gravity = gravity;
        if chain {
            structure = chained(structure);
        } else if weighted {
            let w = vec![0.0, 1.0, 0.7, 0.5, 0.5, 0.2];
            structure.m.input_weights = w.clone();
            structure.g.input_weights = w;
        }
        let free: Vec<bool> = {
            let t = tri_len(robot.dof());
            (0..(structure.m.neurons() + 1) * t)
                .map(|c| {
                    let (j, p) = (c / t, c % t);
                    let a = (0..robot.dof())
                        .flat_map(|a| (a..robot.dof()).map(move |_| a))
                        .nth(p)
                        .unwrap();
                    !structure.m_chain || j == 0 || chain_allows(&structure.m, j - 1, a)
                })
                .collect()
        };
        assert_eq!(free.iter().all(|&f| f), !chain);
        let lambda = 1e-4;
        let model = fit_output_weights(&structure, &norm, &data.view(), lambda).unwrap();
        let reg = lambda * data.len() as f64 + 1e-12;
        let base = model.params().clone();
        let n = robot.dof();
        let predict = |p: &RbfParams, out: &mut Vec<f64>| {
            let m = RbfModel::try_from(p.clone()).unwrap();
            out.clear();
            let mut tau = vec![0.0; n];
            for s in 0..data.len() {
                let (q, qd, qdd, _) = data.view().row(s);
                m.inverse_dynamics(q, qd, qdd, &mut tau);
                out.extend(&tau);
            }
        };
        let mut pred = Vec::new();
        predict(&base, &mut pred);
        let resid: Vec<f64> = pred.iter().zip(&data.tau).map(|(a, b)| a - b).collect();
        let mut zeroed = base.clone();
        for w in zeroed
            .m_weights
            .iter_mut()
            .chain(zeroed.c_weights.iter_mut())
            .chain(zeroed.g_weights.iter_mut())
            .chain(zeroed.friction.iter_mut())
        {
            *w = 0.0;
        }
        let counts = [
            base.m_weights.len(),
            base.c_weights.len(),
            base.g_weights.len(),
            base.friction.len(),
        ];
        let mut column = Vec::new();
        let mut worst: f64 = 0.0;
        let mut scale: f64 = 0.0;
        for (group, &len) in counts.iter().enumerate() {
            for idx in 0..len {
                if group == 0 && !free[idx] {
                    assert_eq!(base.m_weights[idx], 0.0, "constrained M-weight {idx}");
                    continue;
                }
                let mut unit = zeroed.clone();
                let (w, value) = match group {
                    0 => (&mut unit.m_weights[idx], base.m_weights[idx]),
                    1 => (&mut unit.c_weights[idx], base.c_weights[idx]),
                    2 => (&mut unit.g_weights[idx], base.g_weights[idx]),
                    _ => (&mut unit.friction[idx], base.friction[idx]),
                };
                *w = 1.0;
                predict(&unit, &mut column);
                let grad: f64 =
                    column.iter().zip(&resid).map(|(c, r)| c * r).sum::<f64>() + reg * value;
                let norm: f64 = column.iter().map(|c| c * c).sum::<f64>().sqrt();
                worst = worst.max(grad.abs());
                scale = scale.max(norm * resid.iter().map(|r| r * r).sum::<f64>().sqrt());
            }
        }
        assert!(
            worst <= 1e-8 * scale.max(1.0),
            "{coriolis:?}, {gravity:?}: largest gradient {worst:e} (scale {scale:e})"
        );
    }

    #[test]
    fn mass_matrix_is_symmetric_and_model_round_trips() {
        for coriolis in [Coriolis::Network, Coriolis::Christoffel] {
            for gravity in [Gravity::Network, Gravity::Potential] {
                symmetric_and_round_trips(coriolis, gravity, false);
            }
        }
        symmetric_and_round_trips(Coriolis::Christoffel, Gravity::Network, true);
    }

    fn symmetric_and_round_trips(coriolis: Coriolis, gravity: Gravity, chain: bool) {
        let robot = Robot::from_json(FIXTURE).unwrap();
        let data = synthetic(&robot, 300, 10);
        let (mut structure, norm) = structure_for(&robot, &data, (6, 6, 20), coriolis);
        structure.gravity = gravity;
        structure.m.input_weights = vec![0.1, 1.0, 0.8, 0.6, 0.5, 0.3];
        if chain {
            structure = chained(structure);
        }
        let model = fit_output_weights(&structure, &norm, &data.view(), 1e-8).unwrap();
        let (q, qd, qdd, _) = data.view().row(5);
        let m = model.mass_matrix(q);
        for i in 0..6 {
            for k in 0..6 {
                assert_eq!(m[i * 6 + k].to_bits(), m[k * 6 + i].to_bits());
            }
        }
        // tau = M qdd + C qd + G, from the separate parts.
        let mut tau = vec![0.0; 6];
        model.inverse_dynamics(q, qd, qdd, &mut tau);
        let g = model.gravity(q);
        let c = model.velocity_torque(q, qd);
        for i in 0..6 {
            let mq: f64 = (0..6).map(|k| m[i * 6 + k] * qdd[k]).sum();
            assert!((mq + c[i] + g[i] - tau[i]).abs() < 1e-9 * (1.0 + tau[i].abs()));
        }
        let text = serde_json::to_string(&model).unwrap();
        let back: RbfModel = serde_json::from_str(&text).unwrap();
        assert_eq!(back, model);
        let mut tau2 = vec![0.0; 6];
        back.inverse_dynamics(q, qd, qdd, &mut tau2);
        assert_eq!(
            tau.iter().map(|t| t.to_bits()).collect::<Vec<_>>(),
            tau2.iter().map(|t| t.to_bits()).collect::<Vec<_>>()
        );
        // A corrupted document is rejected, not trusted.
        let mut bad: serde_json::Value = serde_json::from_str(&text).unwrap();
        bad["g_weights"].as_array_mut().unwrap().pop();
        assert!(serde_json::from_value::<RbfModel>(bad.clone()).is_err());
        bad = serde_json::from_str(&text).unwrap();
        bad["m_layer"]["input_weights"]
            .as_array_mut()
            .unwrap()
            .push(1.0.into());
        assert!(serde_json::from_value::<RbfModel>(bad).is_err());
    }
}

mod christoffel_tests {
    use super::*;
    use crate::identify::rbf::*;
    use nalgebra::DMatrix;

    fn random_layer(dim: usize, count: usize, seed: u64, weights: Vec<f64>) -> HiddenLayer {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        HiddenLayer {
            dim,
            centres: (0..count * dim)
                .map(|_| rng.random_range(-1.0..1.0))
                .collect(),
            spreads: (0..count).map(|_| rng.random_range(0.5..2.0)).collect(),
            kernels: (0..count).map(|j| Kernel::ALL[j % 3]).collect(),
            input_weights: weights,
        }
    }

    /// A Christoffel-form model with random weights (no C residual, no friction).
    fn random_model(seed: u64) -> RbfModel {
        random_model_with(seed, Gravity::Network)
    }

    fn random_model_with(seed: u64, gravity: Gravity) -> RbfModel {
        let n = 3;
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let m_layer = random_layer(n, 5, seed + 1, vec![1.0, 0.5, 0.2]);
        let c_layer = random_layer(2 * n, 0, seed + 2, Vec::new());
        let g_layer = random_layer(n, 4, seed + 3, Vec::new());
        let t = tri_len(n);
        RbfModel::try_from(RbfParams {
            dof: n,
            normalisation: Normalisation::new(&[-1.0, -2.0, -0.5], &[1.0, 1.0, 1.5], &[1.0; 3]),
            m_weights: (0..6 * t).map(|_| rng.random_range(-1.0..1.0)).collect(),
            c_weights: vec![0.0; n * n],
            g_weights: (0..match gravity {
                Gravity::Network => 5 * n,
                Gravity::Potential => n + 4,
            })
                .map(|_| rng.random_range(-1.0..1.0))
                .collect(),
            friction: Vec::new(),
            m_layer,
            c_layer,
            g_layer,
            coriolis: Coriolis::Christoffel,
            gravity,
        })
        .unwrap()
    }

    /// `dG^/dq` by central differences, row-major.
    fn gravity_jacobian(model: &RbfModel, q: &[f64]) -> Vec<f64> {
        let n = q.len();
        let h = 1e-6;
        let mut jac = vec![0.0; n * n];
        for d in 0..n {
            let (mut qp, mut qm) = (q.to_vec(), q.to_vec());
            qp[d] += h;
            qm[d] -= h;
            let (gp, gm) = (model.gravity(&qp), model.gravity(&qm));
            for i in 0..n {
                jac[i * n + d] = (gp[i] - gm[i]) / (2.0 * h);
            }
        }
        jac
    }

    /// Gravity torques are the gradient of a potential: in the potential form `dG^/dq` is
    /// symmetric (no curl) at every configuration; the per-joint network has no such
    /// structure, so the check can tell the two apart.
    #[test]
    fn potential_gravity_is_a_gradient() {
        let mut rng = ChaCha8Rng::seed_from_u64(21);
        let curl = |model: &RbfModel, q: &[f64]| {
            let jac = gravity_jacobian(model, q);
            let n = q.len();
            let (mut asym, mut size) = (0.0f64, 0.0f64);
            for i in 0..n {
                for d in 0..n {
                    asym = asym.max((jac[i * n + d] - jac[d * n + i]).abs());
                    size = size.max(jac[i * n + d].abs());
                }
            }
            (asym, size)
        };
        let potential = random_model_with(4, Gravity::Potential);
        let network = random_model_with(4, Gravity::Network);
        let mut network_curl = 0.0f64;
        for _ in 0..20 {
            let q: Vec<f64> = (0..3).map(|_| rng.random_range(-1.0..1.0)).collect();
            let (asym, size) = curl(&potential, &q);
            assert!(size > 1e-3, "the potential's gradient varies");
            assert!(asym <= 1e-6 * size, "curl {asym:e} of {size:e}");
            network_curl = network_curl.max(curl(&network, &q).0);
        }
        assert!(network_curl > 1e-3, "a per-joint network is not a gradient");
    }

    #[test]
    fn layer_gradient_matches_finite_differences() {
        let layer = random_layer(3, 4, 5, vec![1.0, 0.3, 0.0]);
        let x = [0.2, -0.4, 0.7];
        let mut g = [0.0; 3];
        let mut a = [0.0; 5];
        for j in 0..4 {
            let value = layer.activation_and_gradient(j, &x, &mut g);
            layer.activations(&x, &mut a);
            assert_eq!(value, a[1 + j]);
            for d in 0..3 {
                let h = 1e-6;
                let (mut xp, mut xm) = (x, x);
                xp[d] += h;
                xm[d] -= h;
                let (mut ap, mut am) = ([0.0; 5], [0.0; 5]);
                layer.activations(&xp, &mut ap);
                layer.activations(&xm, &mut am);
                let fd = (ap[1 + j] - am[1 + j]) / (2.0 * h);
                assert!(
                    (fd - g[d]).abs() < 1e-7,
                    "neuron {j} input {d}: {fd} vs {}",
                    g[d]
                );
            }
        }
    }

    #[test]
    fn christoffel_form_is_the_lagrangian_of_its_mass_matrix() {
        // With C^ from the Christoffel symbols, qd^T (C^ qd) = 1/2 qd^T (dM^/dt) qd (dM - 2C is
        // skew), and C^ qd vanishes with qd; dM^/dt by central differences along qd.
        let model = random_model(11);
        let q = [0.3, -0.2, 0.4];
        let qd = [0.7, -1.1, 0.5];
        let c = model.velocity_torque(&q, &qd);
        let lhs: f64 = qd.iter().zip(&c).map(|(a, b)| a * b).sum();
        let h = 1e-6;
        let qp: Vec<f64> = q.iter().zip(&qd).map(|(a, v)| a + h * v).collect();
        let qm: Vec<f64> = q.iter().zip(&qd).map(|(a, v)| a - h * v).collect();
        let (mp, mm) = (model.mass_matrix(&qp), model.mass_matrix(&qm));
        let mut rhs = 0.0;
        for i in 0..3 {
            for k in 0..3 {
                rhs += 0.5 * qd[i] * (mp[i * 3 + k] - mm[i * 3 + k]) / (2.0 * h) * qd[k];
            }
        }
        assert!(
            (lhs - rhs).abs() < 1e-6 * (1.0 + rhs.abs()),
            "{lhs} vs {rhs}"
        );
        assert!(
            model
                .velocity_torque(&q, &[0.0; 3])
                .iter()
                .all(|v| *v == 0.0)
        );
        // C^ qd is quadratic in qd.
        let qd2: Vec<f64> = qd.iter().map(|v| 2.0 * v).collect();
        let c2 = model.velocity_torque(&q, &qd2);
        for (a, b) in c.iter().zip(&c2) {
            assert!((4.0 * a - b).abs() < 1e-9 * (1.0 + b.abs()));
        }
    }

    #[test]
    fn blocked_cholesky_and_fast_products_match_nalgebra() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let x = DMatrix::from_fn(300, 150, |_, _| rng.random_range(-1.0..1.0));
        let y = DMatrix::from_fn(300, 7, |_, _| rng.random_range(-1.0..1.0));
        let fast = tr_mul_fast(&x, &y);
        assert!((&fast - x.tr_mul(&y)).amax() < 1e-12);
        let mut a = tr_mul_fast(&x, &x);
        for d in 0..150 {
            a[(d, d)] += 1e-3;
        }
        let l = cholesky_lower(a.clone()).unwrap();
        let reference = a.clone().cholesky().unwrap().unpack();
        let mut ours = l.clone();
        ours.fill_upper_triangle(0.0, 1);
        assert!((&ours - &reference).amax() < 1e-10);
        let mut indefinite = a;
        indefinite[(100, 100)] = -1.0;
        assert!(cholesky_lower(indefinite).is_none());
    }
}

mod training_tests {
    use super::*;
    use crate::identify::rbf::Normalisation;
    use crate::identify::train::{self, RbfSettings, Swarm};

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
        let full = crate::identify::rbf::fit_output_weights(
            &structure,
            &norm,
            &split.train.view(),
            lambda,
        )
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
        let len = 7;
        let mut cols = [vec![0.0; 6 * len], vec![0.0; 6 * len], vec![0.0; 6 * len]];
        for s in 0..len {
            let (q, qd, qdd, _) = far.view().row(s);
            for j in 0..6 {
                cols[0][j * len + s] = q[j];
                cols[1][j * len + s] = qd[j];
                cols[2][j * len + s] = qdd[j];
            }
        }
        let mut batch = vec![0.0; 6 * len];
        doc.inverse_dynamics_batch(
            len,
            &cols[0],
            &cols[1],
            &cols[2],
            &mut batch,
            &mut Vec::new(),
        );
        for s in 0..len {
            let (q, qd, qdd, _) = far.view().row(s);
            doc.inverse_dynamics(q, qd, qdd, &mut a);
            for j in 0..6 {
                assert!((batch[j * len + s] - a[j]).abs() <= 1e-9 * (1.0 + a[j].abs()));
            }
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
