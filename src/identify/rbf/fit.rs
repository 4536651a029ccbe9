//! Fitting the output weights: the design matrix of (8), linear in the weights, built from
//! the evaluation's activations (the `activation` module), and its exact ridge least-squares
//! solution ([`fit_output_weights`]).

use std::sync::Arc;

use nalgebra::{DMatrix, DVector};
use rayon::prelude::*;

use super::activation::{Ctx, LayerPrep};
use super::gemm::{Isa, Kernels, PAD, Vectorised, dispatch};
use super::linalg::{
    View, cholesky_lower, cholesky_solve, gemm_strided, gram_lower, syrk_lower, tr_mul_fast, view,
};
use super::model::{
    Coriolis, Gravity, HiddenLayer, MAX_DOF, Normalisation, RbfModel, RbfParams, Structure,
    chain_allows, tri_index, tri_len, tri_pairs,
};
use crate::dynamics::sign;
use crate::identify::{IdentifyError, Samples};

/// Columns of G^ among the per-joint features: the G network's neurons and bias, or the
/// potential's constant `g_0`.
fn per_joint_g_columns(structure: &Structure) -> usize {
    match structure.gravity {
        Gravity::Network => structure.g.neurons() + 1,
        Gravity::Potential => 1,
    }
}

/// The samples' normalised inputs as blocks of all samples (column-major, `ld` rows: the
/// samples, padded with zeros), as the evaluation lays out a block.
struct Inputs {
    ld: usize,
    /// `x_q` (`n` columns) and `[x_q, x_v]` (`2n`).
    xq: Vec<f64>,
    xc: Vec<f64>,
}

impl Inputs {
    fn new(norm: &Normalisation, samples: &Samples<'_>) -> Self {
        let (n, count) = (samples.dof(), samples.len());
        let ld = count.max(1).next_multiple_of(PAD);
        let (mut xq, mut xc) = (vec![0.0; n * ld], vec![0.0; 2 * n * ld]);
        for s in 0..count {
            let (q, qd, _, _) = samples.row(s);
            for i in 0..n {
                let x = (q[i] - norm.q_centre[i]) / norm.q_half_range[i];
                xq[i * ld + s] = x;
                xc[i * ld + s] = x;
                xc[(n + i) * ld + s] = qd[i] / norm.qd_scale[i];
            }
        }
        Self { ld, xq, xc }
    }
}

/// One layer's activations on every sample, computed by the evaluation's code
/// ([`LayerPrep::activations`]).
struct Activations {
    ld: usize,
    /// Column 0 the bias, column `1 + j` neuron j.
    act: Vec<f64>,
    /// Column j: neuron j's slope factor `2 psi_j' / sigma_j^2` (if asked for).
    slope: Vec<f64>,
}

impl Activations {
    fn of(layer: &LayerPrep, x: &[f64], ld: usize, slopes: bool) -> Self {
        let nn = layer.neurons;
        let mut out = Self {
            ld,
            act: vec![0.0; (nn + 1) * ld],
            slope: vec![0.0; if slopes { nn * ld } else { 0 }],
        };
        let mut xw = vec![0.0; (layer.dim + 1) * ld];
        let job = LayerJob {
            layer,
            x,
            ld,
            act: &mut out.act,
            slope: slopes.then_some(&mut out.slope[..]),
            xw: &mut xw,
        };
        dispatch(job, Kernels::Best);
        out
    }

    /// Activation `j` (0 the bias) at sample `s`.
    fn a(&self, j: usize, s: usize) -> f64 {
        self.act[j * self.ld + s]
    }

    /// Neuron `j`'s slope factor at sample `s`.
    fn f(&self, j: usize, s: usize) -> f64 {
        self.slope[j * self.ld + s]
    }
}

/// [`LayerPrep::activations`] on the CPU's kernels.
struct LayerJob<'a> {
    layer: &'a LayerPrep,
    x: &'a [f64],
    ld: usize,
    act: &'a mut [f64],
    slope: Option<&'a mut [f64]>,
    xw: &'a mut [f64],
}

impl Vectorised for LayerJob<'_> {
    type Output = ();

    #[inline(always)]
    fn run<const WIDE: bool, const FMA: bool>(self, isa: Isa<WIDE, FMA>) {
        let ctx = Ctx { isa, ld: self.ld };
        self.layer
            .activations(ctx, self.x, self.act, self.xw, self.slope);
    }
}

/// Features shared by every joint's equation, each with its own weights: `a^C_j qd_k`
/// (column `j n + k`), then `a^G_j` ([`Gravity::Network`]; the bias neuron first) or the
/// constant `1` of `g_0` ([`Gravity::Potential`]), then `sign(qd_k)` if friction. `S x b`.
fn per_joint_features(
    structure: &Structure,
    norm: &Normalisation,
    samples: &Samples<'_>,
    inputs: &Inputs,
) -> DMatrix<f64> {
    let n = samples.dof();
    let half = &norm.q_half_range;
    let nc = structure.c.neurons() + 1;
    let ng = per_joint_g_columns(structure);
    let b = nc * n + ng + if structure.friction { n } else { 0 };
    let ac = Activations::of(
        &LayerPrep::new(&structure.c, half),
        &inputs.xc,
        inputs.ld,
        false,
    );
    let ag = (structure.gravity == Gravity::Network).then(|| {
        Activations::of(
            &LayerPrep::new(&structure.g, half),
            &inputs.xq,
            inputs.ld,
            false,
        )
    });
    let mut v = DMatrix::zeros(samples.len(), b);
    for s in 0..samples.len() {
        let (_, qd, _, _) = samples.row(s);
        for j in 0..nc {
            let a = ac.a(j, s);
            for k in 0..n {
                v[(s, j * n + k)] = a * qd[k];
            }
        }
        for j in 0..ng {
            v[(s, nc * n + j)] = ag.as_ref().map_or(1.0, |g| g.a(j, s));
        }
        if structure.friction {
            for k in 0..n {
                v[(s, nc * n + ng + k)] = sign(qd[k]);
            }
        }
    }
    v
}

/// Network form: `S x (nM+1) n` shared M-features `a^M_j qdd_k` at column `j n + k`.
fn network_m_features(
    layer: &HiddenLayer,
    norm: &Normalisation,
    samples: &Samples<'_>,
    inputs: &Inputs,
) -> DMatrix<f64> {
    let n = samples.dof();
    let nm = layer.neurons() + 1;
    let prep = LayerPrep::new(layer, &norm.q_half_range);
    let am = Activations::of(&prep, &inputs.xq, inputs.ld, false);
    let mut u = DMatrix::zeros(samples.len(), nm * n);
    for s in 0..samples.len() {
        let (_, _, qdd, _) = samples.row(s);
        for j in 0..nm {
            let a = am.a(j, s);
            for k in 0..n {
                u[(s, j * n + k)] = a * qdd[k];
            }
        }
    }
    u
}

/// The free M-weights, as indices `j t + p(a, b)` into `m_weights`: all of them, or under
/// [`Structure::m_chain`] the bias's and those of the neurons [`chain_allows`] for row `a`.
fn m_columns(structure: &Structure, n: usize) -> Vec<usize> {
    let t = tri_len(n);
    let pairs = tri_pairs(n);
    (0..(structure.m.neurons() + 1) * t)
        .filter(|&c| {
            let j = c / t;
            !structure.m_chain || j == 0 || chain_allows(&structure.m, j - 1, pairs[c % t].0)
        })
        .collect()
}

/// Weights shared by every joint's equation: the free M-weights ([`m_columns`]), then, for
/// [`Gravity::Potential`], the potential weights (`nG`).
fn shared_dims(structure: &Structure, n: usize) -> (usize, usize) {
    let p_m = m_columns(structure, n).len();
    let p_g = match structure.gravity {
        Gravity::Network => 0,
        Gravity::Potential => structure.g.neurons(),
    };
    (p_m, p_g)
}

/// The `p x nS` buffer (column-major, column `i S + s` is joint i's equation at sample s) of
/// the features of the shared weights ([`shared_dims`]).
///
/// M-weight `(j, p(a, b))`: in the network form `[i = a] a_j qdd_b + [i = b, a < b] a_j qdd_a`;
/// in the Christoffel form `[i = a] z_jb + [i = b, a < b] z_ja - 1/2 (d a_j / d q_i) m_ab qd_a
/// qd_b` with `z_jk = a_j qdd_k + (d a_j / dt) qd_k` and `m_ab = 1` on the diagonal, 2 off it.
/// Potential weight `j`: `d a^G_j / d q_i`.
fn shared_features(
    structure: &Structure,
    norm: &Normalisation,
    samples: &Samples<'_>,
    inputs: &Inputs,
) -> Vec<f64> {
    let n = samples.dof();
    let half = &norm.q_half_range;
    let ld = inputs.ld;
    let s_count = samples.len();
    let t = tri_len(n);
    let nm = structure.m.neurons() + 1;
    let (p_m, p_g) = shared_dims(structure, n);
    let p = p_m + p_g;
    let christoffel = structure.coriolis == Coriolis::Christoffel;
    let layer = LayerPrep::new(&structure.m, half);
    let am = Activations::of(&layer, &inputs.xq, ld, christoffel);
    let g_layer = LayerPrep::new(&structure.g, half);
    let ag = (p_g > 0).then(|| Activations::of(&g_layer, &inputs.xq, ld, true));
    let pairs = tri_pairs(n);
    let columns = m_columns(structure, n);
    // Per free M-weight (j, p(a, b)): its neuron's gradient row `j n`, its pair `p(a, b)`, and
    // per equation i the entry of `z` it adds (`z_jb` if i = a, `z_ja` if i = b, else the zero
    // slot `nm n`).
    let zero = nm * n;
    let col_j: Vec<usize> = columns.iter().map(|&c| (c / t) * n).collect();
    let col_pair: Vec<usize> = columns.iter().map(|&c| c % t).collect();
    let col_z: Vec<usize> = (0..n)
        .flat_map(|i| {
            let pairs = &pairs;
            columns.iter().map(move |&c| {
                let (j, (a, b)) = (c / t, pairs[c % t]);
                if a == i {
                    j * n + b
                } else if b == i {
                    j * n + a
                } else {
                    zero
                }
            })
        })
        .collect();
    let mut xt = vec![0.0; p * n * s_count];
    let mut grad = vec![0.0; nm * n];
    // `-1/2 d a_j / d q_i` (zero in the network form).
    let mut half_grad = vec![0.0; nm * n];
    let mut grad_g = vec![0.0; p_g * n];
    let mut z = vec![0.0; nm * n + 1];
    let mut rho = vec![0.0; t];
    for s in 0..s_count {
        let (_, qd, qdd, _) = samples.row(s);
        let x = |d: usize| inputs.xq[d * ld + s];
        if christoffel {
            for (r, &(a, b)) in rho.iter_mut().zip(&pairs) {
                *r = if a == b { 1.0 } else { 2.0 } * qd[a] * qd[b];
            }
            // Bias neuron: a = 1, no gradient.
            grad[..n].fill(0.0);
            z[..n].copy_from_slice(qdd);
            for j in 1..nm {
                let g = &mut grad[j * n..(j + 1) * n];
                layer.gradient(j - 1, am.f(j - 1, s), x, g);
                let aj = am.a(j, s);
                let adot: f64 = g.iter().zip(qd).map(|(g, v)| g * v).sum();
                for k in 0..n {
                    z[j * n + k] = aj * qdd[k] + adot * qd[k];
                }
            }
            for (h, g) in half_grad.iter_mut().zip(&grad) {
                *h = -0.5 * g;
            }
        } else {
            for j in 0..nm {
                for k in 0..n {
                    z[j * n + k] = am.a(j, s) * qdd[k];
                }
            }
        }
        if let Some(ag) = &ag {
            for (j, g) in grad_g.chunks_exact_mut(n).enumerate() {
                g_layer.gradient(j, ag.f(j, s), x, g);
            }
        }
        for i in 0..n {
            let col = &mut xt[(i * s_count + s) * p..(i * s_count + s + 1) * p];
            let adds = &col_z[i * p_m..(i + 1) * p_m];
            for (((x, &jn), &pair), &k) in
                col[..p_m].iter_mut().zip(&col_j).zip(&col_pair).zip(adds)
            {
                *x = half_grad[jn + i] * rho[pair] + z[k];
            }
            for (x, g) in col[p_m..].iter_mut().zip(grad_g.chunks_exact(n)) {
                *x = g[i];
            }
        }
    }
    xt
}

/// Products of one fit that a later fit on the same samples can reuse when it changes only
/// what they do not depend on ([`fit_output_weights_reusing`]; the dense path only, see
/// [`fit_output_weights`]):
///
/// * the shared weights' features `X_i` and the lower half of their Gram matrix
///   `sum_i X_i^T X_i` (the most expensive product of a fit), with `X_i^T y_i`: these depend on
///   the M layer (and the potential's G layer), not on the C and G networks, friction or the
///   ridge;
/// * the products of the per-joint features `V`: `V^T V`, `V^T y` and the couplings
///   `X_i^T V`: these also depend on the C and G networks and friction, but not on the ridge.
///
/// A refinement that varies one coordinate at a time (a G spread, the ridge) so refits from
/// the best model's parts; the result is the same to the bit as a fit from scratch, since
/// every reused product is the one that fit would compute. The parts hold the features of
/// every equation (`p x nS` values, about 94 MB for the default preset's final networks on
/// 1600 samples), so keep only those worth reusing.
#[derive(Clone, Default)]
pub struct FitParts {
    coupled: Option<Arc<Coupled>>,
}

impl FitParts {
    /// Parts that reuse nothing (every fit from scratch).
    pub fn none() -> Self {
        Self::default()
    }

    /// Whether these parts hold the same shared-weight products as `other` (the same
    /// allocation, not equal values), and the same per-joint products.
    #[cfg(test)]
    pub(crate) fn same_as(&self, other: &Self) -> (bool, bool) {
        match (&self.coupled, &other.coupled) {
            (Some(a), Some(b)) => (Arc::ptr_eq(&a.shared, &b.shared), Arc::ptr_eq(a, b)),
            _ => (false, false),
        }
    }
}

impl std::fmt::Debug for FitParts {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("FitParts")
            .field("coupled", &self.coupled.is_some())
            .finish()
    }
}

/// What the shared weights' products depend on.
#[derive(Debug, Clone, PartialEq)]
struct SharedKey {
    /// [`fingerprint`] of the samples.
    data: u64,
    norm: Normalisation,
    m: HiddenLayer,
    /// The G layer when it is a potential (its weights are shared weights).
    potential: Option<HiddenLayer>,
    coriolis: Coriolis,
    m_chain: bool,
}

/// What the per-joint products depend on besides the shared ones.
#[derive(Debug, Clone, PartialEq)]
struct CoupledKey {
    c: HiddenLayer,
    /// The G layer when it is a per-joint network.
    g: Option<HiddenLayer>,
    friction: bool,
}

/// The shared weights' features and products ([`FitParts`]).
struct Shared {
    key: SharedKey,
    /// `p x nS` features ([`shared_features`]).
    xt: Vec<f64>,
    /// Lower half of `sum_i X_i^T X_i`.
    gram: DMatrix<f64>,
    /// `X_i^T y_i` per joint.
    xty: Vec<DVector<f64>>,
}

/// The per-joint features and their products ([`FitParts`]).
struct Coupled {
    shared: Arc<Shared>,
    key: CoupledKey,
    /// `V^T V` (without the ridge) and `V^T y`.
    vtv: DMatrix<f64>,
    vty: DMatrix<f64>,
    /// `X_i^T V` per joint (`p x b`).
    xtv: Vec<DMatrix<f64>>,
}

/// A hash of every value of `samples` (FNV-1a over the bits), so that parts are only reused
/// on the samples they were computed from.
fn fingerprint(samples: &Samples<'_>) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    let mut eat = |v: f64| {
        h ^= v.to_bits();
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    };
    eat(samples.len() as f64);
    for s in 0..samples.len() {
        let (q, qd, qdd, tau) = samples.row(s);
        for v in q.iter().chain(qd).chain(qdd).chain(tau) {
            eat(*v);
        }
    }
    h
}

/// Solves the output weights of `structure` by ridge least squares on `samples`:
/// minimises `sum_s sum_i (tau^_i - tau_i)^2 + lambda S ||theta||^2` over all weights exactly.
///
/// The shared weights `theta` (the M-weights, since M^ is symmetric and in the Christoffel form
/// its derivatives enter every joint, and the potential's weights in [`Gravity::Potential`])
/// enter every joint's equation; the other weights `beta_i` are per joint over shared features
/// `V` (C-network, G-network or `g_0`, friction). With `X_i` the features of `theta` in
/// joint i's equation the normal equations are eliminated per joint
/// (`beta_i = (V^T V + l)^-1 (V^T y_i - V^T X_i theta)`), leaving
/// `(sum_i X_i^T X_i - X_i^T V (V^T V + l)^-1 V^T X_i + l) theta = sum_i X_i^T r_i`.
/// In the network forms of both `C^` and `G^` with a shared M layer, `X_i = U P_i` (`U` the
/// shared features `a^M_j qdd_k`, `P_i` the map from raw columns `(j, k)` to the symmetric
/// weights `(j, p(i, k))`), so the Schur complement is formed once on `U` (the factored path);
/// otherwise `X_i` is dense and the Gram matrix of all `n S` equations is formed by blocked
/// matrix products (lower half only: the dense path).
pub fn fit_output_weights(
    structure: &Structure,
    norm: &Normalisation,
    samples: &Samples<'_>,
    lambda: f64,
) -> Result<RbfModel, IdentifyError> {
    fit_output_weights_reusing(structure, norm, samples, lambda, &FitParts::none())
        .map(|(model, _)| model)
}

/// [`fit_output_weights`], reusing what `reuse` holds of the same products (nothing unless it
/// comes from a fit on the same samples and normalisation whose M layer, and for the per-joint
/// products C and G layers and friction, equal `structure`'s), and returning this fit's parts
/// ([`FitParts`]; none in the factored path).
pub fn fit_output_weights_reusing(
    structure: &Structure,
    norm: &Normalisation,
    samples: &Samples<'_>,
    lambda: f64,
    reuse: &FitParts,
) -> Result<(RbfModel, FitParts), IdentifyError> {
    let n = samples.dof();
    if n == 0 || n > MAX_DOF {
        return Err(IdentifyError::Invalid(format!(
            "dof {n} is outside 1..={MAX_DOF}"
        )));
    }
    if !(lambda.is_finite() && lambda >= 0.0) {
        return Err(IdentifyError::InvalidSetting {
            name: "lambda".into(),
            reason: format!("must be finite and non-negative, got {lambda}"),
        });
    }
    let s_count = samples.len();
    let inputs = Inputs::new(norm, samples);
    let mut y = DMatrix::zeros(s_count, n);
    for s in 0..s_count {
        let (_, _, _, tau) = samples.row(s);
        for i in 0..n {
            y[(s, i)] = tau[i];
        }
    }
    let reg = lambda * s_count as f64 + 1e-12;
    let not_pd = || IdentifyError::Numerical("reduced M system is not positive-definite".into());
    let factored = structure.coriolis == Coriolis::Network
        && structure.gravity == Gravity::Network
        && !structure.m_chain;
    let path = if factored {
        Path::Factored(per_joint_features(structure, norm, samples, &inputs))
    } else {
        Path::Dense(dense_parts(structure, norm, samples, &inputs, &y, reuse))
    };
    let (vtv, vy) = match &path {
        Path::Factored(v) => (tr_mul_fast(v, v), tr_mul_fast(v, &y)),
        Path::Dense(parts) => (parts.vtv.clone(), parts.vty.clone()),
    };
    let b = vtv.ncols();
    let mut vv = vtv;
    for d in 0..b {
        vv[(d, d)] += reg;
    }
    let vv = vv
        .cholesky()
        .ok_or_else(|| IdentifyError::Numerical("V^T V is not positive-definite".into()))?;
    let zy = vv.solve(&vy); // b x n

    let nm = structure.m.neurons() + 1;
    let t = tri_len(n);
    let tri = tri_index(n);
    let dim_m = nm * t;
    // theta and, per joint, beta_i = zy_i - z_i theta with z_i = (V^T V + l)^-1 V^T X_i.
    let (theta, beta) = match &path {
        Path::Factored(v) => {
            let u = network_m_features(&structure.m, norm, samples, &inputs);
            let mu = u.ncols();
            let uv = tr_mul_fast(&u, v); // mu x b
            let uu = tr_mul_fast(&u, &u); // mu x mu
            let uy = tr_mul_fast(&u, &y); // mu x n
            let z = vv.solve(&uv.transpose()); // b x mu
            let s_u = &uu - &uv * &z; // mu x mu
            let r = &uy - &uv * &zy; // mu x n
            // Global index of raw column (j, k) for joint i.
            let g_idx = |j: usize, i: usize, k: usize| j * t + tri[i * n + k];
            let mut a = DMatrix::zeros(dim_m, dim_m);
            let mut rhs = DVector::zeros(dim_m);
            for i in 0..n {
                for c1 in 0..mu {
                    let (j1, k1) = (c1 / n, c1 % n);
                    let g1 = g_idx(j1, i, k1);
                    rhs[g1] += r[(c1, i)];
                    for c2 in 0..mu {
                        let (j2, k2) = (c2 / n, c2 % n);
                        a[(g1, g_idx(j2, i, k2))] += s_u[(c1, c2)];
                    }
                }
            }
            for d in 0..dim_m {
                a[(d, d)] += reg;
            }
            let l = cholesky_lower(a).ok_or_else(not_pd)?;
            let mut theta = rhs;
            cholesky_solve(&l, &mut theta);
            let mut beta = zy.clone();
            let mut p_theta = DVector::zeros(mu);
            for i in 0..n {
                for c in 0..mu {
                    p_theta[c] = theta[g_idx(c / n, i, c % n)];
                }
                let col = zy.column(i) - &z * &p_theta;
                beta.set_column(i, &col);
            }
            (theta, beta)
        }
        Path::Dense(parts) => {
            let shared = &parts.shared;
            let p = shared.gram.nrows();
            let mut a = shared.gram.clone();
            // With V^T V + l = L L^T: X_i^T V (V^T V + l)^-1 V^T X_i = Q_i Q_i^T for
            // Q_i = X_i^T V L^-T, formed by matrix products with the explicit inverse of L.
            let l_inv = vv
                .l()
                .solve_lower_triangular(&DMatrix::identity(b, b))
                .ok_or_else(not_pd)?;
            let l_inv_t = l_inv.transpose();
            let wy = &l_inv * &vy; // b x n: L^-1 V^T y
            let mut rhs = DVector::zeros(p);
            // Q_i, p x b each.
            let qs: Vec<DMatrix<f64>> = parts.xtv.par_iter().map(|xtv| xtv * &l_inv_t).collect();
            for (i, (q, xty)) in qs.iter().zip(&shared.xty).enumerate() {
                rhs += xty - q * wy.column(i);
                syrk_lower(&mut a, -1.0, q.as_slice(), (p, b), (1, p), 1.0);
            }
            for d in 0..p {
                a[(d, d)] += reg;
            }
            let l = cholesky_lower(a).ok_or_else(not_pd)?;
            let mut theta = rhs;
            cholesky_solve(&l, &mut theta);
            // beta_i = L^-T (L^-1 V^T y_i - Q_i^T theta).
            let mut beta = zy.clone();
            for (i, q) in qs.iter().enumerate() {
                let col = &l_inv_t * (wy.column(i) - q.tr_mul(&theta));
                beta.set_column(i, &col);
            }
            (theta, beta)
        }
    };

    // theta: the free M-weights (all of them in the factored path), then the potential's.
    let mut m_weights = vec![0.0; dim_m];
    let columns = if factored {
        (0..dim_m).collect()
    } else {
        m_columns(structure, n)
    };
    for (&c, w) in columns.iter().zip(theta.iter()) {
        m_weights[c] = *w;
    }
    let nc = structure.c.neurons() + 1;
    let ng = per_joint_g_columns(structure);
    let mut c_weights = vec![0.0; nc * n * n];
    let mut g_weights = vec![0.0; ng * n];
    if structure.gravity == Gravity::Potential {
        g_weights.extend(theta.iter().skip(columns.len()));
    }
    let mut friction = if structure.friction {
        vec![0.0; n * n]
    } else {
        Vec::new()
    };
    for i in 0..n {
        for j in 0..nc {
            for k in 0..n {
                c_weights[j * n * n + i * n + k] = beta[(j * n + k, i)];
            }
        }
        for j in 0..ng {
            g_weights[j * n + i] = beta[(nc * n + j, i)];
        }
        if structure.friction {
            for k in 0..n {
                friction[i * n + k] = beta[(nc * n + ng + k, i)];
            }
        }
    }
    let model = RbfModel::try_from(RbfParams {
        dof: n,
        normalisation: norm.clone(),
        m_layer: structure.m.clone(),
        c_layer: structure.c.clone(),
        g_layer: structure.g.clone(),
        m_weights,
        c_weights,
        g_weights,
        friction,
        coriolis: structure.coriolis,
        gravity: structure.gravity,
    })?;
    let parts = FitParts {
        coupled: match path {
            Path::Dense(parts) => Some(parts),
            Path::Factored(_) => None,
        },
    };
    Ok((model, parts))
}

/// How [`fit_output_weights_reusing`] eliminates the per-joint weights.
enum Path {
    /// `X_i = U P_i`: the per-joint features `V`, the Schur complement formed on `U`.
    Factored(DMatrix<f64>),
    /// Dense `X_i`: the reusable products.
    Dense(Arc<Coupled>),
}

/// The dense path's products for `structure`: reused from `reuse` where their keys match,
/// computed otherwise.
fn dense_parts(
    structure: &Structure,
    norm: &Normalisation,
    samples: &Samples<'_>,
    inputs: &Inputs,
    y: &DMatrix<f64>,
    reuse: &FitParts,
) -> Arc<Coupled> {
    let shared_key = SharedKey {
        data: fingerprint(samples),
        norm: norm.clone(),
        m: structure.m.clone(),
        potential: (structure.gravity == Gravity::Potential).then(|| structure.g.clone()),
        coriolis: structure.coriolis,
        m_chain: structure.m_chain,
    };
    let key = CoupledKey {
        c: structure.c.clone(),
        g: (structure.gravity == Gravity::Network).then(|| structure.g.clone()),
        friction: structure.friction,
    };
    let reusable = reuse
        .coupled
        .as_ref()
        .filter(|c| c.shared.key == shared_key);
    if let Some(c) = reusable.filter(|c| c.key == key) {
        return Arc::clone(c);
    }
    let (n, s_count) = (samples.dof(), samples.len());
    let shared = match reusable {
        Some(c) => Arc::clone(&c.shared),
        None => {
            let xt = shared_features(structure, norm, samples, inputs);
            let (p_m, p_g) = shared_dims(structure, n);
            let p = p_m + p_g;
            let gram = gram_lower(&xt, p, n * s_count);
            let xty = (0..n)
                .map(|i| equations_of(&xt, p, s_count, i) * y.column(i))
                .collect();
            Arc::new(Shared {
                key: shared_key,
                xt,
                gram,
                xty,
            })
        }
    };
    let v = per_joint_features(structure, norm, samples, inputs);
    let (vtv, vty) = (tr_mul_fast(&v, &v), tr_mul_fast(&v, y));
    let p = shared.gram.nrows();
    let b = v.ncols();
    let xtv = (0..n)
        .into_par_iter()
        .map(|i| {
            let mut xtv = DMatrix::zeros(p, b);
            gemm_strided(
                &mut xtv,
                1.0,
                &equations_of(&shared.xt, p, s_count, i),
                &view(v.as_slice(), s_count, b, 1, s_count),
                0.0,
            );
            xtv
        })
        .collect();
    Arc::new(Coupled {
        shared,
        key,
        vtv,
        vty,
        xtv,
    })
}

/// Joint `i`'s equations in the `p x nS` features `xt`: the `p x S` block `X_i^T`.
fn equations_of(xt: &[f64], p: usize, s_count: usize, i: usize) -> View<'_> {
    view(
        &xt[i * s_count * p..(i + 1) * s_count * p],
        p,
        s_count,
        1,
        p,
    )
}
