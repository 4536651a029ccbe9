//! The least-squares fit: the design matrix agrees with the evaluation (the normal equations
//! hold on predictions), the chain form's zeros, small fits, documents.

use crate::dynamics::InverseDynamics;
use crate::identify::rbf::fit::{FitParts, fit_output_weights_reusing};
use crate::identify::rbf::*;
use crate::identify::tests::{FIXTURE, synthetic};
use crate::identify::{SampleSet, Samples};
use crate::robot::Robot;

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
fn a_fit_from_reused_products_is_the_fit_from_scratch_to_the_bit() {
    // The refinement refits from the best model's products when a trial changes only the C or
    // G network or the ridge; each such fit must be the one computed from scratch, and products
    // are reused only where their inputs are the same.
    let robot = Robot::from_json(FIXTURE).unwrap();
    let data = synthetic(&robot, 240, 5);
    let (base, norm) = structure_for(&robot, &data, (5, 3, 10), Coriolis::Christoffel);
    let base = chained(base);
    let samples = data.view();
    let (_, parts) =
        fit_output_weights_reusing(&base, &norm, &samples, 1e-8, &FitParts::none()).unwrap();
    let check = |structure: &Structure, samples: &Samples<'_>, lambda: f64| {
        let scratch = fit_output_weights(structure, &norm, samples, lambda).unwrap();
        let (reused, new_parts) =
            fit_output_weights_reusing(structure, &norm, samples, lambda, &parts).unwrap();
        assert_eq!(reused.params(), scratch.params());
        parts.same_as(&new_parts)
    };
    // Another G network: the M side is reused, the per-joint products are not.
    let mut other_g = base.clone();
    other_g.g.spreads.iter_mut().for_each(|s| *s *= 1.3);
    assert_eq!(check(&other_g, &samples, 1e-8), (true, false));
    // Another C network likewise.
    let mut other_c = base.clone();
    other_c.c.spreads.iter_mut().for_each(|s| *s *= 0.8);
    assert_eq!(check(&other_c, &samples, 1e-8), (true, false));
    // Another ridge: everything is reused.
    assert_eq!(check(&base, &samples, 1e-5), (true, true));
    // Another M layer, or other samples: nothing is.
    let mut other_m = base.clone();
    other_m.m.spreads.iter_mut().for_each(|s| *s *= 1.1);
    assert_eq!(check(&other_m, &samples, 1e-8), (false, false));
    let fewer = SampleSet::gather(&samples, &(0..200).collect::<Vec<_>>());
    assert_eq!(check(&base, &fewer.view(), 1e-8), (false, false));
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
        let m = RbfModel::try_from(p.clone())
            .unwrap()
            .with_accuracy(Accuracy::Full);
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
