//! Multi-kernel RBF networks for `M^(q)`, `C^(q, qd)` and `G^(q)`: the paper's (4)-(8).
//!
//! Each network has a hidden layer of neurons, each with its own centre, spread and kernel type
//! drawn from a set of radial functions ([`Kernel`]) (the project's reading of the paper's
//! "multi-kernel" (4)), plus a constant bias neuron; the output is `W^T [1, psi_1 .. psi_n]`.
//!
//! ```text
//! tau^_i = sum_k M^_ik(q) qdd_k + sum_k C^_ik(q, qd) qd_k + G^_i(q) [+ sum_k F_ik sign(qd_k)]
//! ```
//!
//! `M^` predicts its upper triangle, so it is symmetric by construction; `C^` is a full matrix;
//! the optional last term is a Coulomb-friction extension (documented in the README): a smooth
//! `C^(q, qd) qd` cannot step at `qd = 0`, and every real drive has Coulomb friction.
//!
//! Inputs are normalised: `x_q = (q - centre) / half_range` from the joint limits (so the
//! workspace is `[-1, 1]^n`) and `x_v = qd / qd_scale` (the velocity rating, or the data's
//! largest |qd|).
//!
//! The output weights enter (8) linearly. [`fit_output_weights`] solves them exactly by ridge
//! least squares for given hidden layers; the symmetric `M^` couples the joints' equations,
//! which is handled by a Schur complement so that the cost is one Gram matrix of the shared
//! features plus small solves.

use nalgebra::{DMatrix, DVector};
use serde::{Deserialize, Serialize};

use super::{IdentifyError, Samples};
use crate::dynamics::{InverseDynamics, sign};

/// Most neurons one network may have (prediction uses fixed stack buffers of this size).
pub const MAX_NEURONS: usize = 512;
/// Most joints an RBF model supports.
pub const MAX_DOF: usize = crate::robot::MAX_JOINTS;

/// A radial basis function of `s = ||x - c||^2 / sigma^2`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Kernel {
    /// `exp(-s / 2)`.
    Gaussian,
    /// `1 / sqrt(1 + s)`.
    InverseMultiquadric,
    /// `1 / (1 + s)`.
    InverseQuadratic,
}

impl Kernel {
    /// All kernels, in the order a kernel index selects them.
    pub const ALL: [Kernel; 3] = [
        Kernel::Gaussian,
        Kernel::InverseMultiquadric,
        Kernel::InverseQuadratic,
    ];

    #[inline]
    pub fn eval(self, s: f64) -> f64 {
        match self {
            Kernel::Gaussian => (-0.5 * s).exp(),
            Kernel::InverseMultiquadric => 1.0 / (1.0 + s).sqrt(),
            Kernel::InverseQuadratic => 1.0 / (1.0 + s),
        }
    }
}

/// The hidden layer of one network.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HiddenLayer {
    /// Input dimension.
    pub dim: usize,
    /// `neurons x dim`, row-major.
    pub centres: Vec<f64>,
    /// Spread `sigma` of each neuron.
    pub spreads: Vec<f64>,
    /// Kernel of each neuron.
    pub kernels: Vec<Kernel>,
}

impl HiddenLayer {
    pub fn neurons(&self) -> usize {
        self.spreads.len()
    }

    fn validate(&self, name: &str) -> Result<(), IdentifyError> {
        let n = self.spreads.len();
        if self.dim == 0
            || n > MAX_NEURONS
            || self.centres.len() != n * self.dim
            || self.kernels.len() != n
        {
            return Err(IdentifyError::Invalid(format!(
                "{name} layer: {n} spreads, {} kernels and {} centre coordinates do not fit \
                 dimension {} (at most {MAX_NEURONS} neurons)",
                self.kernels.len(),
                self.centres.len(),
                self.dim
            )));
        }
        if self.centres.iter().any(|c| !c.is_finite())
            || self.spreads.iter().any(|s| !(s.is_finite() && *s > 0.0))
        {
            return Err(IdentifyError::Invalid(format!(
                "{name} layer: centres must be finite and spreads positive"
            )));
        }
        Ok(())
    }

    /// `out[0] = 1` (bias), `out[1 + j] = psi_j(||x - c_j||^2 / sigma_j^2)`.
    #[inline]
    pub fn activations(&self, x: &[f64], out: &mut [f64]) {
        out[0] = 1.0;
        for (j, ((c, s), k)) in self
            .centres
            .chunks_exact(self.dim)
            .zip(&self.spreads)
            .zip(&self.kernels)
            .enumerate()
        {
            let mut d2 = 0.0;
            for (a, b) in x.iter().zip(c) {
                let d = a - b;
                d2 += d * d;
            }
            out[1 + j] = k.eval(d2 / (s * s));
        }
    }
}

/// Input normalisation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Normalisation {
    /// Midpoint of each joint's range, rad.
    pub q_centre: Vec<f64>,
    /// Half of each joint's range, rad.
    pub q_half_range: Vec<f64>,
    /// Velocity scale per joint, rad/s.
    pub qd_scale: Vec<f64>,
}

impl Normalisation {
    /// From position limits and velocity scales.
    pub fn new(q_min: &[f64], q_max: &[f64], qd_scale: &[f64]) -> Self {
        Self {
            q_centre: q_min
                .iter()
                .zip(q_max)
                .map(|(a, b)| 0.5 * (a + b))
                .collect(),
            q_half_range: q_min
                .iter()
                .zip(q_max)
                .map(|(a, b)| 0.5 * (b - a))
                .collect(),
            qd_scale: qd_scale.to_vec(),
        }
    }

    /// Writes `x_q` into `xq` and `[x_q, x_v]` into `xc`.
    #[inline]
    pub fn apply(&self, q: &[f64], qd: &[f64], xq: &mut [f64], xc: &mut [f64]) {
        let n = q.len();
        for i in 0..n {
            let v = (q[i] - self.q_centre[i]) / self.q_half_range[i];
            xq[i] = v;
            xc[i] = v;
            xc[n + i] = qd[i] / self.qd_scale[i];
        }
    }

    fn validate(&self, dof: usize) -> Result<(), IdentifyError> {
        let ok = self.q_centre.len() == dof
            && self.q_half_range.len() == dof
            && self.qd_scale.len() == dof
            && self.q_centre.iter().all(|v| v.is_finite())
            && self.q_half_range.iter().all(|v| v.is_finite() && *v > 0.0)
            && self.qd_scale.iter().all(|v| v.is_finite() && *v > 0.0);
        if ok {
            Ok(())
        } else {
            Err(IdentifyError::Invalid(format!(
                "normalisation must have {dof} finite entries per vector and positive scales"
            )))
        }
    }
}

/// The three hidden layers, before output weights are fitted.
#[derive(Debug, Clone, PartialEq)]
pub struct Structure {
    pub m: HiddenLayer,
    pub c: HiddenLayer,
    pub g: HiddenLayer,
    /// Whether the Coulomb-friction extension is used.
    pub friction: bool,
}

/// A fitted RBF dynamics model, as stored.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RbfParams {
    pub dof: usize,
    pub normalisation: Normalisation,
    pub m_layer: HiddenLayer,
    pub c_layer: HiddenLayer,
    pub g_layer: HiddenLayer,
    /// `(neurons_M + 1) x n(n+1)/2`, row-major; column `p(i, k)` indexes the upper triangle
    /// row by row (`i <= k`).
    pub m_weights: Vec<f64>,
    /// `(neurons_C + 1) x n^2`, row-major; column `i n + k` is `C_ik`.
    pub c_weights: Vec<f64>,
    /// `(neurons_G + 1) x n`, row-major.
    pub g_weights: Vec<f64>,
    /// `n x n` Coulomb coefficients `F_ik` (of `sign(qd_k)` in joint i), or empty.
    #[serde(default)]
    pub friction: Vec<f64>,
}

/// A fitted RBF dynamics model, ready to predict.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "RbfParams", into = "RbfParams")]
pub struct RbfModel {
    p: RbfParams,
    /// Upper-triangle index `p(i, k)` for every `(i, k)`, row-major `n x n`.
    tri: Vec<usize>,
}

impl From<RbfModel> for RbfParams {
    fn from(m: RbfModel) -> Self {
        m.p
    }
}

impl TryFrom<RbfParams> for RbfModel {
    type Error = IdentifyError;

    fn try_from(p: RbfParams) -> Result<Self, IdentifyError> {
        let n = p.dof;
        if n == 0 || n > MAX_DOF {
            return Err(IdentifyError::Invalid(format!(
                "dof {n} is outside 1..={MAX_DOF}"
            )));
        }
        p.normalisation.validate(n)?;
        p.m_layer.validate("m")?;
        p.c_layer.validate("c")?;
        p.g_layer.validate("g")?;
        if p.m_layer.dim != n || p.g_layer.dim != n || p.c_layer.dim != 2 * n {
            return Err(IdentifyError::Invalid(format!(
                "layer input dimensions {}, {}, {} do not match dof {n}",
                p.m_layer.dim, p.c_layer.dim, p.g_layer.dim
            )));
        }
        let sizes = [
            (
                "m_weights",
                p.m_weights.len(),
                (p.m_layer.neurons() + 1) * tri_len(n),
            ),
            (
                "c_weights",
                p.c_weights.len(),
                (p.c_layer.neurons() + 1) * n * n,
            ),
            (
                "g_weights",
                p.g_weights.len(),
                (p.g_layer.neurons() + 1) * n,
            ),
        ];
        for (name, got, want) in sizes {
            if got != want {
                return Err(IdentifyError::Invalid(format!(
                    "{name} has {got} entries, expected {want}"
                )));
            }
        }
        if !(p.friction.is_empty() || p.friction.len() == n * n) {
            return Err(IdentifyError::Invalid(format!(
                "friction has {} entries, expected 0 or {}",
                p.friction.len(),
                n * n
            )));
        }
        let weights = p
            .m_weights
            .iter()
            .chain(&p.c_weights)
            .chain(&p.g_weights)
            .chain(&p.friction);
        if weights.into_iter().any(|w| !w.is_finite()) {
            return Err(IdentifyError::Invalid("a weight is not finite".into()));
        }
        Ok(Self {
            tri: tri_index(n),
            p,
        })
    }
}

/// Entries of an `n x n` upper triangle.
pub fn tri_len(n: usize) -> usize {
    n * (n + 1) / 2
}

fn tri_index(n: usize) -> Vec<usize> {
    let mut idx = vec![0; n * n];
    let mut p = 0;
    for i in 0..n {
        for k in i..n {
            idx[i * n + k] = p;
            idx[k * n + i] = p;
            p += 1;
        }
    }
    idx
}

impl RbfModel {
    pub fn params(&self) -> &RbfParams {
        &self.p
    }

    /// Predicted `M^(q)` (symmetric by construction), row-major `n x n`.
    pub fn mass_matrix(&self, q: &[f64]) -> Vec<f64> {
        let n = self.p.dof;
        let (mut xq, mut xc) = ([0.0; MAX_DOF], [0.0; 2 * MAX_DOF]);
        self.p
            .normalisation
            .apply(q, &vec![0.0; n], &mut xq[..n], &mut xc[..2 * n]);
        let mut a = [0.0; MAX_NEURONS + 1];
        let h = &self.p.m_layer;
        h.activations(&xq[..n], &mut a[..h.neurons() + 1]);
        let t = tri_len(n);
        let mut up = vec![0.0; t];
        for (j, aj) in a[..h.neurons() + 1].iter().enumerate() {
            for (u, w) in up.iter_mut().zip(&self.p.m_weights[j * t..(j + 1) * t]) {
                *u += aj * w;
            }
        }
        (0..n * n).map(|ik| up[self.tri[ik]]).collect()
    }

    /// Predicted `G^(q)`.
    pub fn gravity(&self, q: &[f64]) -> Vec<f64> {
        let n = self.p.dof;
        let mut tau = vec![0.0; n];
        self.inverse_dynamics(q, &vec![0.0; n], &vec![0.0; n], &mut tau);
        tau
    }

    /// Predicted `C^(q, qd) qd` (plus the friction extension, which also depends on qd only).
    pub fn velocity_torque(&self, q: &[f64], qd: &[f64]) -> Vec<f64> {
        let n = self.p.dof;
        let zero = vec![0.0; n];
        let mut with = vec![0.0; n];
        self.inverse_dynamics(q, qd, &zero, &mut with);
        let g = self.gravity(q);
        with.iter().zip(g).map(|(a, b)| a - b).collect()
    }
}

impl InverseDynamics for RbfModel {
    fn dof(&self) -> usize {
        self.p.dof
    }

    fn inverse_dynamics(&self, q: &[f64], qd: &[f64], qdd: &[f64], tau: &mut [f64]) {
        let p = &self.p;
        let n = p.dof;
        let (mut xq, mut xc) = ([0.0; MAX_DOF], [0.0; 2 * MAX_DOF]);
        p.normalisation.apply(q, qd, &mut xq[..n], &mut xc[..2 * n]);
        let mut a = [0.0; MAX_NEURONS + 1];

        // G^
        let nh = p.g_layer.neurons() + 1;
        p.g_layer.activations(&xq[..n], &mut a[..nh]);
        tau[..n].fill(0.0);
        for (j, aj) in a[..nh].iter().enumerate() {
            for (t, w) in tau.iter_mut().zip(&p.g_weights[j * n..(j + 1) * n]) {
                *t += aj * w;
            }
        }

        // M^ qdd
        let t = tri_len(n);
        let mut up = [0.0; MAX_DOF * (MAX_DOF + 1) / 2];
        let nh = p.m_layer.neurons() + 1;
        p.m_layer.activations(&xq[..n], &mut a[..nh]);
        for (j, aj) in a[..nh].iter().enumerate() {
            for (u, w) in up[..t].iter_mut().zip(&p.m_weights[j * t..(j + 1) * t]) {
                *u += aj * w;
            }
        }
        for i in 0..n {
            let mut s = 0.0;
            for k in 0..n {
                s += up[self.tri[i * n + k]] * qdd[k];
            }
            tau[i] += s;
        }

        // C^ qd
        let mut c = [0.0; MAX_DOF * MAX_DOF];
        let nh = p.c_layer.neurons() + 1;
        p.c_layer.activations(&xc[..2 * n], &mut a[..nh]);
        for (j, aj) in a[..nh].iter().enumerate() {
            for (ci, w) in c[..n * n]
                .iter_mut()
                .zip(&p.c_weights[j * n * n..(j + 1) * n * n])
            {
                *ci += aj * w;
            }
        }
        for i in 0..n {
            let mut s = 0.0;
            for k in 0..n {
                s += c[i * n + k] * qd[k];
            }
            tau[i] += s;
        }

        if !p.friction.is_empty() {
            for i in 0..n {
                let mut s = 0.0;
                for k in 0..n {
                    s += p.friction[i * n + k] * sign(qd[k]);
                }
                tau[i] += s;
            }
        }
    }
}

/// Hidden-layer activations of every sample, computed once per structure.
struct Features {
    /// `S x (nM+1) n`: `a^M_j qdd_k` at column `j n + k`.
    u: DMatrix<f64>,
    /// `S x b`: `a^C_j qd_k` (column `j n + k`), then `a^G_j`, then `sign(qd_k)` if friction.
    v: DMatrix<f64>,
}

fn features(structure: &Structure, norm: &Normalisation, samples: &Samples<'_>) -> Features {
    let n = samples.dof();
    let s_count = samples.len();
    let (nm, nc, ng) = (
        structure.m.neurons() + 1,
        structure.c.neurons() + 1,
        structure.g.neurons() + 1,
    );
    let b = nc * n + ng + if structure.friction { n } else { 0 };
    let mut u = DMatrix::zeros(s_count, nm * n);
    let mut v = DMatrix::zeros(s_count, b);
    let mut xq = vec![0.0; n];
    let mut xc = vec![0.0; 2 * n];
    let mut am = vec![0.0; nm];
    let mut ac = vec![0.0; nc];
    let mut ag = vec![0.0; ng];
    for s in 0..s_count {
        let (q, qd, qdd, _) = samples.row(s);
        norm.apply(q, qd, &mut xq, &mut xc);
        structure.m.activations(&xq, &mut am);
        structure.c.activations(&xc, &mut ac);
        structure.g.activations(&xq, &mut ag);
        for j in 0..nm {
            for k in 0..n {
                u[(s, j * n + k)] = am[j] * qdd[k];
            }
        }
        for j in 0..nc {
            for k in 0..n {
                v[(s, j * n + k)] = ac[j] * qd[k];
            }
        }
        for j in 0..ng {
            v[(s, nc * n + j)] = ag[j];
        }
        if structure.friction {
            for k in 0..n {
                v[(s, nc * n + ng + k)] = sign(qd[k]);
            }
        }
    }
    Features { u, v }
}

/// Solves the output weights of `structure` by ridge least squares on `samples`:
/// minimises `sum_s sum_i (tau^_i - tau_i)^2 + lambda S ||theta||^2` over all weights exactly.
///
/// With `U` the shared M-features, `V` the per-joint features (C, G, friction) and `P_i` the map
/// from raw M-columns `(j, k)` to the symmetric weights `(j, p(i, k))`, the normal equations are
/// eliminated per joint (`beta_i = (V^T V + l)^-1 (V^T y_i - V^T U P_i theta_M)`) leaving
/// `(sum_i P_i^T S_U P_i + l) theta_M = sum_i P_i^T r_i` with the Schur complement
/// `S_U = U^T U - U^T V (V^T V + l)^-1 V^T U`.
pub fn fit_output_weights(
    structure: &Structure,
    norm: &Normalisation,
    samples: &Samples<'_>,
    lambda: f64,
) -> Result<RbfModel, IdentifyError> {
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
    let Features { u, v } = features(structure, norm, samples);
    let mut y = DMatrix::zeros(s_count, n);
    for s in 0..s_count {
        let (_, _, _, tau) = samples.row(s);
        for i in 0..n {
            y[(s, i)] = tau[i];
        }
    }
    let reg = lambda * s_count as f64 + 1e-12;
    let mu = u.ncols();
    let b = v.ncols();

    let mut vv = v.tr_mul(&v);
    for d in 0..b {
        vv[(d, d)] += reg;
    }
    let vv = vv
        .cholesky()
        .ok_or_else(|| IdentifyError::Numerical("V^T V is not positive-definite".into()))?;
    let uv = u.tr_mul(&v); // mu x b
    let uu = u.tr_mul(&u); // mu x mu
    let uy = u.tr_mul(&y); // mu x n
    let vy = v.tr_mul(&y); // b x n
    let z = vv.solve(&uv.transpose()); // b x mu
    let zy = vv.solve(&vy); // b x n
    let s_u = &uu - &uv * &z; // mu x mu
    let r = &uy - &uv * &zy; // mu x n

    let nm = structure.m.neurons() + 1;
    let t = tri_len(n);
    let tri = tri_index(n);
    let dim_m = nm * t;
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
    let a = a.cholesky().ok_or_else(|| {
        IdentifyError::Numerical("reduced M system is not positive-definite".into())
    })?;
    let theta_m = a.solve(&rhs);

    let nc = structure.c.neurons() + 1;
    let ng = structure.g.neurons() + 1;
    let mut c_weights = vec![0.0; nc * n * n];
    let mut g_weights = vec![0.0; ng * n];
    let mut friction = if structure.friction {
        vec![0.0; n * n]
    } else {
        Vec::new()
    };
    let mut p_theta = DVector::zeros(mu);
    for i in 0..n {
        for c in 0..mu {
            p_theta[c] = theta_m[g_idx(c / n, i, c % n)];
        }
        let beta = zy.column(i) - &z * &p_theta;
        for j in 0..nc {
            for k in 0..n {
                c_weights[j * n * n + i * n + k] = beta[j * n + k];
            }
        }
        for j in 0..ng {
            g_weights[j * n + i] = beta[nc * n + j];
        }
        if structure.friction {
            for k in 0..n {
                friction[i * n + k] = beta[nc * n + ng + k];
            }
        }
    }
    RbfModel::try_from(RbfParams {
        dof: n,
        normalisation: norm.clone(),
        m_layer: structure.m.clone(),
        c_layer: structure.c.clone(),
        g_layer: structure.g.clone(),
        m_weights: theta_m.iter().copied().collect(),
        c_weights,
        g_weights,
        friction,
    })
}

/// Orders points so that every prefix is spread over the data (farthest-point sampling).
///
/// Starts from the point nearest the centroid; each next point is the one farthest from those
/// already chosen. Returns the indices and, for each prefix length `k`, the covering radius
/// (the largest distance from any point to its nearest chosen one) after `k` points.
pub fn farthest_point_order(points: &[f64], dim: usize, count: usize) -> (Vec<usize>, Vec<f64>) {
    let total = points.len() / dim;
    let count = count.min(total);
    if count == 0 {
        return (Vec::new(), Vec::new());
    }
    let mut centroid = vec![0.0; dim];
    for p in points.chunks_exact(dim) {
        for (c, x) in centroid.iter_mut().zip(p) {
            *c += x / total as f64;
        }
    }
    let dist2 = |a: &[f64], b: &[f64]| a.iter().zip(b).map(|(x, y)| (x - y) * (x - y)).sum::<f64>();
    let first = (0..total)
        .min_by(|&a, &b| {
            dist2(&points[a * dim..(a + 1) * dim], &centroid)
                .total_cmp(&dist2(&points[b * dim..(b + 1) * dim], &centroid))
        })
        .unwrap_or(0);
    let mut order = vec![first];
    let mut nearest: Vec<f64> = (0..total)
        .map(|i| {
            dist2(
                &points[i * dim..(i + 1) * dim],
                &points[first * dim..(first + 1) * dim],
            )
        })
        .collect();
    let mut radius = Vec::with_capacity(count);
    loop {
        let (far, r2) =
            nearest.iter().enumerate().fold(
                (0, -1.0),
                |best, (i, &d)| if d > best.1 { (i, d) } else { best },
            );
        radius.push(r2.max(0.0).sqrt());
        if order.len() == count {
            break;
        }
        order.push(far);
        let fp = &points[far * dim..(far + 1) * dim];
        for (i, d) in nearest.iter_mut().enumerate() {
            let nd = dist2(&points[i * dim..(i + 1) * dim], fp);
            if nd < *d {
                *d = nd;
            }
        }
    }
    (order, radius)
}
