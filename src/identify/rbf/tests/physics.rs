//! Physics identities of the forms of (8) and the fit's linear algebra.

use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

use nalgebra::DMatrix;

use crate::identify::rbf::*;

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
    .with_accuracy(Accuracy::Full)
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

/// The evaluation's layer gradients (slope factors from the block activations) and time
/// derivatives against central differences of the reference activations.
#[test]
fn layer_gradient_matches_finite_differences() {
    use crate::identify::rbf::activation::{Ctx, LayerPrep};
    use crate::identify::rbf::gemm::{Isa, PAD};
    for weights in [vec![1.0, 0.3, 0.0], Vec::new()] {
        let layer = random_layer(3, 4, 5, weights);
        let half = [1.0, 2.0, 0.5];
        let prep = LayerPrep::new(&layer, &half);
        let x = [0.2, -0.4, 0.7];
        let qd = [0.9, -0.3, 1.7];
        let ld = PAD;
        let ctx = Ctx {
            isa: Isa::PORTABLE,
            ld,
        };
        // One state in a block of `ld` rows (the rest zeros).
        let column = |v: &[f64]| -> Vec<f64> {
            v.iter()
                .flat_map(|&a| std::iter::once(a).chain(std::iter::repeat_n(0.0, ld - 1)))
                .collect()
        };
        let (xb, qdb) = (column(&x), column(&qd));
        let (mut act, mut slope) = (vec![0.0; 5 * ld], vec![0.0; 4 * ld]);
        let mut xw = vec![0.0; 4 * ld];
        prep.activations(ctx, &xb, &mut act, &mut xw, Some(&mut slope));
        let mut adot = vec![0.0; 5 * ld];
        let mut tmp = vec![0.0; 4 * ld];
        prep.time_derivatives(ctx, &xb, &qdb, &slope, &mut adot, &mut tmp);
        let reference = super::reference::activations(&layer, &x);
        let mut g = [0.0; 3];
        for j in 0..4 {
            assert!((act[(1 + j) * ld] - reference[1 + j]).abs() < 1e-15);
            prep.gradient(j, slope[j * ld], |d| x[d], &mut g);
            let mut rate = 0.0;
            for d in 0..3 {
                let h = 1e-6;
                let (mut xp, mut xm) = (x, x);
                xp[d] += h;
                xm[d] -= h;
                let ap = super::reference::activations(&layer, &xp);
                let am = super::reference::activations(&layer, &xm);
                // d/dq_d = d/dx_d / half_d.
                let fd = (ap[1 + j] - am[1 + j]) / (2.0 * h) / half[d];
                assert!(
                    (fd - g[d]).abs() < 1e-7,
                    "neuron {j} input {d}: {fd} vs {}",
                    g[d]
                );
                rate += fd * qd[d];
            }
            let got = adot[(1 + j) * ld];
            assert!(
                (rate - got).abs() < 1e-6,
                "neuron {j}: d a/dt {got} vs {rate}"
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
