//! An independent evaluation of (8), one state at a time, written directly from the formulas
//! (the scalar path the model had before its evaluation became one): direct distances, libm's
//! `exp` and `sqrt`, explicit sums. The agreement tests hold every path of the model to it.

use crate::dynamics::sign;
use crate::identify::rbf::{Coriolis, Gravity, HiddenLayer, Kernel, RbfParams, tri_len};

/// `(psi(s), dpsi/ds)`.
fn psi(kernel: Kernel, s: f64) -> (f64, f64) {
    match kernel {
        Kernel::Gaussian => {
            let e = (-0.5 * s).exp();
            (e, -0.5 * e)
        }
        Kernel::InverseMultiquadric => {
            let r = 1.0 / (1.0 + s).sqrt();
            (r, -0.5 * r * r * r)
        }
        Kernel::InverseQuadratic => {
            let r = 1.0 / (1.0 + s);
            (r, -r * r)
        }
    }
}

/// Squared weighted distance of `x` to neuron `j`'s centre.
fn dist2(h: &HiddenLayer, j: usize, x: &[f64]) -> f64 {
    let c = &h.centres[j * h.dim..(j + 1) * h.dim];
    (0..h.dim)
        .map(|d| {
            let w = h.weights_of(j).map_or(1.0, |w| w[d]);
            (w * (x[d] - c[d])).powi(2)
        })
        .sum()
}

/// `[1, psi_1(x), .., psi_N(x)]`.
pub fn activations(h: &HiddenLayer, x: &[f64]) -> Vec<f64> {
    let mut out = vec![1.0];
    for j in 0..h.neurons() {
        let s2 = h.spreads[j] * h.spreads[j];
        out.push(psi(h.kernels[j], dist2(h, j, x) / s2).0);
    }
    out
}

/// Neuron `j`'s activation and its gradient with respect to the inputs `x`.
pub fn activation_and_gradient(h: &HiddenLayer, j: usize, x: &[f64]) -> (f64, Vec<f64>) {
    let c = &h.centres[j * h.dim..(j + 1) * h.dim];
    let s2 = h.spreads[j] * h.spreads[j];
    let (a, slope) = psi(h.kernels[j], dist2(h, j, x) / s2);
    let f = 2.0 * slope / s2;
    let grad = (0..h.dim)
        .map(|d| {
            let w = h.weights_of(j).map_or(1.0, |w| w[d]);
            f * w * w * (x[d] - c[d])
        })
        .collect();
    (a, grad)
}

/// `x_q` and `[x_q, x_v]`.
fn inputs(p: &RbfParams, q: &[f64], qd: &[f64]) -> (Vec<f64>, Vec<f64>) {
    let norm = &p.normalisation;
    let xq: Vec<f64> = (0..p.dof)
        .map(|i| (q[i] - norm.q_centre[i]) / norm.q_half_range[i])
        .collect();
    let mut xc = xq.clone();
    xc.extend((0..p.dof).map(|i| qd[i] / norm.qd_scale[i]));
    (xq, xc)
}

/// Upper-triangle index of `(i, k)`.
fn tri(n: usize, i: usize, k: usize) -> usize {
    let (a, b) = (i.min(k), i.max(k));
    a * n - a * (a + 1) / 2 + b
}

/// `M^(q)`, row-major.
pub fn mass_matrix(p: &RbfParams, q: &[f64]) -> Vec<f64> {
    let n = p.dof;
    let t = tri_len(n);
    let (xq, _) = inputs(p, q, &vec![0.0; n]);
    let a = activations(&p.m_layer, &xq);
    let mut m = vec![0.0; n * n];
    for i in 0..n {
        for k in 0..n {
            m[i * n + k] = (0..a.len())
                .map(|j| a[j] * p.m_weights[j * t + tri(n, i, k)])
                .sum();
        }
    }
    m
}

/// `tau^(q, qd, qdd)` by (8) in the model's forms.
pub fn torque(p: &RbfParams, q: &[f64], qd: &[f64], qdd: &[f64]) -> Vec<f64> {
    let n = p.dof;
    let t = tri_len(n);
    let half = &p.normalisation.q_half_range;
    let (xq, xc) = inputs(p, q, qd);
    let mut tau = vec![0.0; n];
    // G^
    match p.gravity {
        Gravity::Network => {
            let a = activations(&p.g_layer, &xq);
            for (i, t) in tau.iter_mut().enumerate() {
                *t = (0..a.len()).map(|j| a[j] * p.g_weights[j * n + i]).sum();
            }
        }
        Gravity::Potential => {
            tau.copy_from_slice(&p.g_weights[..n]);
            for (j, w) in p.g_weights[n..].iter().enumerate() {
                let (_, g) = activation_and_gradient(&p.g_layer, j, &xq);
                for d in 0..n {
                    tau[d] += w * g[d] / half[d];
                }
            }
        }
    }
    // M^ qdd
    let m = mass_matrix(p, q);
    for i in 0..n {
        tau[i] += (0..n).map(|k| m[i * n + k] * qdd[k]).sum::<f64>();
    }
    // Christoffel: C^_ik = sum_l 1/2 (dM_ik/dq_l + dM_il/dq_k - dM_kl/dq_i) qd_l.
    if p.coriolis == Coriolis::Christoffel {
        // dm[l][i n + k] = dM_ik / dq_l.
        let mut dm = vec![vec![0.0; n * n]; n];
        for j in 0..p.m_layer.neurons() {
            let (_, g) = activation_and_gradient(&p.m_layer, j, &xq);
            for (l, dml) in dm.iter_mut().enumerate() {
                for i in 0..n {
                    for k in 0..n {
                        dml[i * n + k] += g[l] / half[l] * p.m_weights[(j + 1) * t + tri(n, i, k)];
                    }
                }
            }
        }
        for i in 0..n {
            for k in 0..n {
                let c: f64 = (0..n)
                    .map(|l| 0.5 * (dm[l][i * n + k] + dm[k][i * n + l] - dm[i][k * n + l]) * qd[l])
                    .sum();
                tau[i] += c * qd[k];
            }
        }
    }
    // C^ qd (the network; a residual in the Christoffel form), friction.
    let a = activations(&p.c_layer, &xc);
    for i in 0..n {
        for k in 0..n {
            let c: f64 = (0..a.len())
                .map(|j| a[j] * p.c_weights[j * n * n + i * n + k])
                .sum();
            tau[i] += c * qd[k];
        }
        if !p.friction.is_empty() {
            tau[i] += (0..n)
                .map(|k| p.friction[i * n + k] * sign(qd[k]))
                .sum::<f64>();
        }
    }
    tau
}
