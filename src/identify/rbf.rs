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
//! `M^` predicts its upper triangle, so it is symmetric by construction; the optional last term
//! is a Coulomb-friction extension (documented in the README): a smooth `C^(q, qd) qd` cannot
//! step at `qd = 0`, and every real drive has Coulomb friction.
//!
//! **Two forms of `C^`** ([`Coriolis`]):
//!
//! * [`Coriolis::Network`]: `C^ = RBF_C(q, qd)`, a free `n x n` output of its own network (the
//!   paper's (6) read literally);
//! * [`Coriolis::Christoffel`] (the project's extension, the training default): `C^(q, qd)` is
//!   built from the Christoffel symbols of `M^` itself,
//!   `C^_ik = sum_l 1/2 (dM^_ik/dq_l + dM^_il/dq_k - dM^_kl/dq_i) qd_l`, i.e.
//!   `C^ qd = dM^/dt qd - 1/2 d(qd^T M^ qd)/dq`, with exact derivatives of the RBF layer; the
//!   `RBF_C(q, qd)` network remains as an additive residual (with its bias neuron alone it is a
//!   constant viscous-friction matrix). The structure `tau = M^(q) qdd + C^(q, qd) qd + G^(q)`
//!   is unchanged, but `C^` is now consistent with `M^` (as it is for every rigid body:
//!   `dM/dt - 2C` is skew), so the velocity terms are learnt from the same weights as the
//!   inertia and need no parameters of their own. On the reference robot this cut the test
//!   error by a factor of about two to three for the same data and made the fit far less
//!   sensitive to torque noise (many fewer free weights).
//!
//! **Two forms of `G^`** ([`Gravity`]): [`Gravity::Network`], one output per joint (the
//! paper's (7)), or [`Gravity::Potential`] (the project's extension, opt-in in training):
//! `G^ = dV^/dq + g_0` with `V^(q) = sum_j w_j psi_j(q)` a scalar RBF network. Gravity torques
//! are the gradient of the potential energy for every rigid body, so this form is curl-free by
//! construction, and a neuron costs one weight instead of `n`. Fitting the reference robot's
//! true `G` on its 1600 training states: 480 potential neurons (486 weights) reach 0.036 N*m
//! RMS against 0.097 N*m for 120 per-joint neurons (726 weights) and 0.033 for 240 (1446).
//! The potential's weights enter every joint's equation, so they are solved with M's.
//!
//! **Input weights.** A layer may carry per-input weights `w_d >= 0` so that distances are
//! `sum_d (w_d (x_d - c_d))^2`: joints the function does not depend on (for a serial arm, the
//! first joint for `M` and `G`) need not be resolved by the centres. Training searches them.
//! The weights may also be given per neuron.
//!
//! **Chain structure of `M^`** ([`Mass::Chain`], the project's extension and the training
//! default): a serial chain's `M_ab` (`a <= b`) depends on `q_(a+1) ..` only, so the M layer's
//! neurons come in groups, group `a` with zero input weight on `q_0 ..= q_a`, and entry
//! `(a, b)` is fitted on the groups that ignore `q_0 ..= q_a` alone (its other weights are
//! exact zeros, [`Structure::m_chain`]; the batched path skips them). The wrist entries become
//! functions of one or two inputs learnt from a few neurons, instead of five-dimensional
//! functions competing for one shared layer. On the reference robot's noisy dataset, refitting
//! the same trained model's networks with groups of 64, 32, 16, 8 and 4 neurons (1221 nonzero
//! M-weights instead of 2037) cut the test RMSE from 0.157 to 0.131 N*m (noise-free: 0.091 to
//! 0.062).
//!
//! Inputs are normalised: `x_q = (q - centre) / half_range` from the joint limits (so the
//! workspace is `[-1, 1]^n`) and `x_v = qd / qd_scale` (the velocity rating, or the data's
//! largest |qd|).
//!
//! The output weights enter (8) linearly in both forms. [`fit_output_weights`] solves them
//! exactly by ridge least squares for given hidden layers; the M-weights are shared by all
//! joints' equations and are kept after a Schur-complement elimination of the per-joint
//! weights. The dense products go through nalgebra's blocked gemm (matrixmultiply) on strided
//! views (`tr_mul` is a dot product per entry and several times slower), the Gram matrix only
//! for its lower half, and the reduced system is factored by a blocked Cholesky
//! ([`cholesky_lower`]). Everything is single-threaded and deterministic; the optimiser
//! evaluates whales in parallel.

use nalgebra::{DMatrix, DVector, Dyn, MatrixView};
use serde::{Deserialize, Serialize};

use super::{IdentifyError, Samples};
use crate::dynamics::{InverseDynamics, sign};

mod batch;
pub mod fastmath;
mod gemm;

pub use batch::CHUNK as BATCH_CHUNK;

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
            Kernel::Gaussian => fastmath::exp(-0.5 * s),
            Kernel::InverseMultiquadric => fastmath::inv_sqrt(1.0 + s),
            Kernel::InverseQuadratic => 1.0 / (1.0 + s),
        }
    }

    /// `(psi(s), dpsi/ds)`.
    #[inline]
    pub fn eval_with_slope(self, s: f64) -> (f64, f64) {
        match self {
            Kernel::Gaussian => {
                let e = fastmath::exp(-0.5 * s);
                (e, -0.5 * e)
            }
            Kernel::InverseMultiquadric => {
                let r = fastmath::inv_sqrt(1.0 + s);
                (r, -0.5 * r * r * r)
            }
            Kernel::InverseQuadratic => {
                let r = 1.0 / (1.0 + s);
                (r, -r * r)
            }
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
    /// Per-input weights `w_d >= 0`: distances are `sum_d (w_d (x_d - c_d))^2` (an anisotropic
    /// metric; `w_d = 0` ignores input `d`). Empty means all ones; `dim` values are the
    /// layer's; `neurons x dim` values (row-major) give each neuron its own.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub input_weights: Vec<f64>,
}

impl HiddenLayer {
    pub fn neurons(&self) -> usize {
        self.spreads.len()
    }

    fn validate(&self, name: &str) -> Result<(), IdentifyError> {
        let n = self.spreads.len();
        // `checked_mul`: `dim` is the document's, and a huge one must be an error, not an
        // overflow.
        let coordinates = n.checked_mul(self.dim);
        if self.dim == 0
            || n > MAX_NEURONS
            || coordinates != Some(self.centres.len())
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
        if !(self.input_weights.is_empty()
            || self.input_weights.len() == self.dim
            || Some(self.input_weights.len()) == coordinates)
            || self
                .input_weights
                .iter()
                .any(|w| !(w.is_finite() && *w >= 0.0))
        {
            return Err(IdentifyError::Invalid(format!(
                "{name} layer: input weights must be empty, {} or {} finite values >= 0",
                self.dim,
                self.centres.len()
            )));
        }
        Ok(())
    }

    /// Whether every neuron has its own input weights.
    #[inline]
    pub fn per_neuron_weights(&self) -> bool {
        self.input_weights.len() > self.dim
    }

    /// The input weights of neuron `j` (`None`: all ones).
    #[inline]
    pub fn weights_of(&self, j: usize) -> Option<&[f64]> {
        match self.input_weights.len() {
            0 => None,
            l if l == self.dim => Some(&self.input_weights),
            _ => Some(&self.input_weights[j * self.dim..(j + 1) * self.dim]),
        }
    }

    /// Squared weighted distance of `x` to the centre `c` of neuron `j`.
    #[inline]
    fn dist2(&self, j: usize, x: &[f64], c: &[f64]) -> f64 {
        let mut d2 = 0.0;
        match self.weights_of(j) {
            None => {
                for (a, b) in x.iter().zip(c) {
                    let d = a - b;
                    d2 += d * d;
                }
            }
            Some(w) => {
                for ((a, b), w) in x.iter().zip(c).zip(w) {
                    let d = w * (a - b);
                    d2 += d * d;
                }
            }
        }
        d2
    }

    /// `out[0] = 1` (bias), `out[1 + j] = psi_j(||x - c_j||_w^2 / sigma_j^2)`.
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
            out[1 + j] = k.eval(self.dist2(j, x, c) / (s * s));
        }
    }

    /// Activation of neuron `j` (not the bias) and `d psi / d x_d` for every input `d`, written
    /// into `grad[..dim]`.
    #[inline]
    pub fn activation_and_gradient(&self, j: usize, x: &[f64], grad: &mut [f64]) -> f64 {
        let dim = self.dim;
        let c = &self.centres[j * dim..(j + 1) * dim];
        let s2 = self.spreads[j] * self.spreads[j];
        let (a, slope) = self.kernels[j].eval_with_slope(self.dist2(j, x, c) / s2);
        let f = 2.0 * slope / s2;
        match self.weights_of(j) {
            None => {
                for d in 0..dim {
                    grad[d] = f * (x[d] - c[d]);
                }
            }
            Some(w) => {
                for d in 0..dim {
                    grad[d] = f * w[d] * w[d] * (x[d] - c[d]);
                }
            }
        }
        a
    }
}

/// How `C^(q, qd) qd` is formed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum Coriolis {
    /// `C^ = RBF_C(q, qd)`, a free `n x n` network output (the paper's (6) as printed).
    #[default]
    Network,
    /// `C^` from the Christoffel symbols of `M^` (`C^ qd = dM^/dt qd - 1/2 d(qd^T M^ qd)/dq`,
    /// exact derivatives of the RBF layer) plus the `RBF_C(q, qd)` network as a residual.
    Christoffel,
}

/// How `G^(q)` is formed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default, utoipa::ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum Gravity {
    /// `G^ = RBF_G(q)`, one output per joint (the paper's (7) as printed).
    #[default]
    Network,
    /// `G^ = dV^/dq + g_0`: the gradient of a scalar RBF network `V^(q) = sum_j w_j psi_j(q)`
    /// (a potential energy, exact derivatives of the layer) plus a constant per joint. Gravity
    /// torques are the gradient of the potential energy for every rigid body, so this form
    /// holds that identity by construction and needs one weight per neuron instead of one per
    /// neuron and joint.
    Potential,
}

impl Gravity {
    /// Whether this is the per-joint network (the default form).
    pub fn is_network(&self) -> bool {
        *self == Gravity::Network
    }
}

/// How `M^(q)`'s hidden layer serves its entries.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default, utoipa::ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum Mass {
    /// One layer of neurons over all joint positions, shared by every entry (the paper's (5)).
    #[default]
    Shared,
    /// Serial-chain structure (the project's extension, the training default): the neurons
    /// come in groups, group `a` ignoring `q_0 ..= q_a` (input weight 0), and entry `(a, b)`,
    /// `a <= b`, uses only the groups that ignore `q_0 ..= q_a`, since a serial chain's `M_ab`
    /// depends on `q_(a+1) ..` alone (rotating the chain about joint `a`'s axis moves every
    /// body beyond it rigidly). The wrist entries become functions of one or two inputs
    /// instead of five, learnt from fewer neurons; see [`Structure::m_chain`].
    Chain,
}

impl Mass {
    /// Whether this is the shared layer (the default form).
    pub fn is_shared(&self) -> bool {
        *self == Mass::Shared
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
    /// How `C^` is formed.
    pub coriolis: Coriolis,
    /// How `G^` is formed.
    pub gravity: Gravity,
    /// Serial-chain sparsity of `M^`: entry `(a, b)`, `a <= b`, may only use the neurons that
    /// ignore `q_0 ..= q_a` (input weight 0), since a serial chain's `M_ab` depends on
    /// `q_(a+1) ..` alone. The other weights are fitted as exact zeros.
    pub m_chain: bool,
}

/// Whether M-neuron `j` (not the bias) may serve entries of triangle row `a` under
/// [`Structure::m_chain`]: it must ignore `q_0 ..= q_a`.
pub fn chain_allows(layer: &HiddenLayer, j: usize, a: usize) -> bool {
    layer
        .weights_of(j)
        .is_some_and(|w| w[..=a].iter().all(|&v| v == 0.0))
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
    /// [`Gravity::Network`]: `(neurons_G + 1) x n`, row-major (row 0 the bias neuron's).
    /// [`Gravity::Potential`]: the `n` constants `g_0`, then one potential weight per neuron
    /// (`n + neurons_G` entries).
    pub g_weights: Vec<f64>,
    /// `n x n` Coulomb coefficients `F_ik` (of `sign(qd_k)` in joint i), or empty.
    #[serde(default)]
    pub friction: Vec<f64>,
    /// How `C^` is formed (documents without the field use the free network).
    #[serde(default)]
    pub coriolis: Coriolis,
    /// How `G^` is formed (documents without the field use the per-joint network, and the
    /// per-joint network is written without it, as before the potential form existed).
    #[serde(default, skip_serializing_if = "Gravity::is_network")]
    pub gravity: Gravity,
}

/// A fitted RBF dynamics model, ready to predict.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "RbfParams", into = "RbfParams")]
pub struct RbfModel {
    p: RbfParams,
    /// Upper-triangle index `p(i, k)` for every `(i, k)`, row-major `n x n`.
    tri: Vec<usize>,
    /// Per-layer constants of the batched evaluation.
    prep: batch::Prepared,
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
                match p.gravity {
                    Gravity::Network => (p.g_layer.neurons() + 1) * n,
                    Gravity::Potential => n + p.g_layer.neurons(),
                },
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
            prep: batch::Prepared::new(&p),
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

/// Entries of the largest upper triangle.
const MAX_TRI: usize = MAX_DOF * (MAX_DOF + 1) / 2;

impl InverseDynamics for RbfModel {
    fn dof(&self) -> usize {
        self.p.dof
    }

    fn inverse_dynamics_batch(
        &self,
        len: usize,
        q: &[f64],
        qd: &[f64],
        qdd: &[f64],
        tau: &mut [f64],
        scratch: &mut Vec<f64>,
    ) {
        self.batch(len, q, qd, qdd, tau, scratch, false);
    }

    fn inverse_dynamics(&self, q: &[f64], qd: &[f64], qdd: &[f64], tau: &mut [f64]) {
        let p = &self.p;
        let n = p.dof;
        let (mut xq, mut xc) = ([0.0; MAX_DOF], [0.0; 2 * MAX_DOF]);
        p.normalisation.apply(q, qd, &mut xq[..n], &mut xc[..2 * n]);
        let mut a = [0.0; MAX_NEURONS + 1];

        // G^
        match p.gravity {
            Gravity::Network => {
                let nh = p.g_layer.neurons() + 1;
                p.g_layer.activations(&xq[..n], &mut a[..nh]);
                tau[..n].fill(0.0);
                for (j, aj) in a[..nh].iter().enumerate() {
                    for (t, w) in tau.iter_mut().zip(&p.g_weights[j * n..(j + 1) * n]) {
                        *t += aj * w;
                    }
                }
            }
            Gravity::Potential => {
                let half = &p.normalisation.q_half_range;
                let mut grad = [0.0; MAX_DOF];
                tau[..n].copy_from_slice(&p.g_weights[..n]);
                for (j, w) in p.g_weights[n..].iter().enumerate() {
                    p.g_layer
                        .activation_and_gradient(j, &xq[..n], &mut grad[..n]);
                    for d in 0..n {
                        tau[d] += w * grad[d] / half[d];
                    }
                }
            }
        }

        // M^ qdd, and for the Christoffel form dM^/dt qd - 1/2 d(qd^T M^ qd)/dq.
        let t = tri_len(n);
        let h = &p.m_layer;
        let mut up = [0.0; MAX_TRI];
        match p.coriolis {
            Coriolis::Network => {
                let nh = h.neurons() + 1;
                h.activations(&xq[..n], &mut a[..nh]);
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
            }
            Coriolis::Christoffel => {
                let mut updot = [0.0; MAX_TRI];
                let mut rho = [0.0; MAX_TRI];
                let mut at = 0;
                for a in 0..n {
                    for b in a..n {
                        rho[at] = if a == b { 1.0 } else { 2.0 } * qd[a] * qd[b];
                        at += 1;
                    }
                }
                let half = &p.normalisation.q_half_range;
                let mut grad = [0.0; MAX_DOF];
                let mut extra = [0.0; MAX_DOF];
                for (u, w) in up[..t].iter_mut().zip(&p.m_weights[..t]) {
                    *u += w;
                }
                for j in 0..h.neurons() {
                    let aj = h.activation_and_gradient(j, &xq[..n], &mut grad[..n]);
                    let mut adot = 0.0;
                    for d in 0..n {
                        grad[d] /= half[d];
                        adot += grad[d] * qd[d];
                    }
                    let row = &p.m_weights[(j + 1) * t..(j + 2) * t];
                    let mut kappa = 0.0;
                    for (((u, ud), w), r) in up.iter_mut().zip(updot.iter_mut()).zip(row).zip(&rho)
                    {
                        *u += aj * w;
                        *ud += adot * w;
                        kappa += w * r;
                    }
                    for d in 0..n {
                        extra[d] -= 0.5 * grad[d] * kappa;
                    }
                }
                for i in 0..n {
                    let mut s = extra[i];
                    for k in 0..n {
                        let pk = self.tri[i * n + k];
                        s += up[pk] * qdd[k] + updot[pk] * qd[k];
                    }
                    tau[i] += s;
                }
            }
        }

        // C^ qd (the network; a residual in the Christoffel form)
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

/// A strided read-only view (any row and column strides).
type View<'a> = MatrixView<'a, f64, Dyn, Dyn, Dyn, Dyn>;

fn view(data: &[f64], nrows: usize, ncols: usize, rstride: usize, cstride: usize) -> View<'_> {
    View::from_slice_with_strides_generic(data, Dyn(nrows), Dyn(ncols), Dyn(rstride), Dyn(cstride))
}

/// `c = alpha a b + beta c` on strided views. nalgebra hands products with every dimension above
/// 5 to matrixmultiply (any strides); smaller ones are done here, since nalgebra's own fallback
/// assumes unit row strides.
fn gemm_strided<SC>(
    c: &mut nalgebra::Matrix<f64, Dyn, Dyn, SC>,
    alpha: f64,
    a: &View<'_>,
    b: &View<'_>,
    beta: f64,
) where
    SC: nalgebra::StorageMut<f64, Dyn, Dyn>,
{
    const SMALL: usize = 5;
    let (m, k) = a.shape();
    let n = b.ncols();
    assert_eq!(
        (k, c.nrows(), c.ncols()),
        (b.nrows(), m, n),
        "gemm_strided: shapes"
    );
    if m > SMALL && n > SMALL && k > SMALL {
        c.gemm(alpha, a, b, beta);
        return;
    }
    for j in 0..n {
        for i in 0..m {
            let mut s = 0.0;
            for l in 0..k {
                s += a[(i, l)] * b[(l, j)];
            }
            c[(i, j)] = alpha * s + if beta == 0.0 { 0.0 } else { beta * c[(i, j)] };
        }
    }
}

/// `a^T b` through the blocked gemm (nalgebra's `tr_mul` works dot product by dot product).
pub fn tr_mul_fast(a: &DMatrix<f64>, b: &DMatrix<f64>) -> DMatrix<f64> {
    let (m, k) = a.shape();
    assert_eq!(m, b.nrows(), "tr_mul_fast: row counts differ");
    let mut out = DMatrix::zeros(k, b.ncols());
    if m > 0 && k > 0 {
        // a is column-major m x k: its transpose is the same buffer with strides (m, 1).
        let at = view(a.as_slice(), k, m, m, 1);
        let bv = view(b.as_slice(), m, b.ncols(), 1, m);
        gemm_strided(&mut out, 1.0, &at, &bv, 0.0);
    }
    out
}

/// Lower triangle (and diagonal) of `X^T X` for `X = xt^T`, where `xt` is a column-major
/// `p x m` buffer (one column per equation): blocked so that only the lower half is computed.
fn gram_lower(xt: &[f64], p: usize, m: usize) -> DMatrix<f64> {
    const NB: usize = 256;
    let mut a = DMatrix::zeros(p, p);
    let mut i0 = 0;
    while i0 < p {
        let bi = NB.min(p - i0);
        let xi = view(&xt[i0..], bi, m, 1, p);
        let mut j0 = 0;
        while j0 <= i0 {
            let bj = NB.min(p - j0);
            let xj = view(&xt[j0..], m, bj, p, 1);
            gemm_strided(&mut a.view_mut((i0, j0), (bi, bj)), 1.0, &xi, &xj, 0.0);
            j0 += NB;
        }
        i0 += NB;
    }
    a
}

/// Blocked Cholesky factorisation `A = L L^T` in place; reads and writes only the lower
/// triangle. `None` if `A` is not (numerically) positive-definite.
pub fn cholesky_lower(mut a: DMatrix<f64>) -> Option<DMatrix<f64>> {
    const NB: usize = 64;
    let p = a.nrows();
    assert_eq!(p, a.ncols(), "cholesky_lower: the matrix must be square");
    let mut panel = Vec::new();
    let mut k0 = 0;
    while k0 < p {
        let kb = NB.min(p - k0);
        {
            let data = a.as_mut_slice();
            for j in k0..k0 + kb {
                let (left, right) = data.split_at_mut(j * p);
                let col_j = &mut right[j..p];
                for c in k0..j {
                    let col_c = &left[c * p + j..c * p + p];
                    let f = col_c[0];
                    for (x, y) in col_j.iter_mut().zip(col_c) {
                        *x -= f * y;
                    }
                }
                let d = col_j[0];
                if !(d > 0.0 && d.is_finite()) {
                    return None;
                }
                let d = d.sqrt();
                col_j[0] = d;
                let inv = 1.0 / d;
                for x in &mut col_j[1..] {
                    *x *= inv;
                }
            }
        }
        let r0 = k0 + kb;
        if r0 < p {
            let rows = p - r0;
            panel.clear();
            for c in k0..k0 + kb {
                panel.extend_from_slice(&a.as_slice()[c * p + r0..c * p + p]);
            }
            let mut j0 = 0;
            while j0 < rows {
                let bj = NB.min(rows - j0);
                let lhs = view(&panel[j0..], rows - j0, kb, 1, rows);
                let rhs = view(&panel[j0..], kb, bj, rows, 1);
                gemm_strided(
                    &mut a.view_mut((r0 + j0, r0 + j0), (rows - j0, bj)),
                    -1.0,
                    &lhs,
                    &rhs,
                    1.0,
                );
                j0 += bj;
            }
        }
        k0 += kb;
    }
    Some(a)
}

/// Solves `L L^T x = b` in place with a factor from [`cholesky_lower`].
fn cholesky_solve(l: &DMatrix<f64>, b: &mut DVector<f64>) {
    l.solve_lower_triangular_mut(b);
    l.tr_solve_lower_triangular_mut(b);
}

/// The upper-triangle pairs `(a, b)`, `a <= b`, in the order `p(a, b)` indexes them.
fn tri_pairs(n: usize) -> Vec<(usize, usize)> {
    (0..n).flat_map(|a| (a..n).map(move |b| (a, b))).collect()
}

/// Columns of G^ among the per-joint features: the G network's neurons and bias, or the
/// potential's constant `g_0`.
fn per_joint_g_columns(structure: &Structure) -> usize {
    match structure.gravity {
        Gravity::Network => structure.g.neurons() + 1,
        Gravity::Potential => 1,
    }
}

/// Features shared by every joint's equation, each with its own weights: `a^C_j qd_k`
/// (column `j n + k`), then `a^G_j` ([`Gravity::Network`]; the bias neuron first) or the
/// constant `1` of `g_0` ([`Gravity::Potential`]), then `sign(qd_k)` if friction. `S x b`.
fn per_joint_features(
    structure: &Structure,
    norm: &Normalisation,
    samples: &Samples<'_>,
) -> DMatrix<f64> {
    let n = samples.dof();
    let nc = structure.c.neurons() + 1;
    let ng = per_joint_g_columns(structure);
    let b = nc * n + ng + if structure.friction { n } else { 0 };
    let mut v = DMatrix::zeros(samples.len(), b);
    let mut xq = vec![0.0; n];
    let mut xc = vec![0.0; 2 * n];
    let mut ac = vec![0.0; nc];
    let mut ag = vec![1.0; ng];
    for s in 0..samples.len() {
        let (q, qd, _, _) = samples.row(s);
        norm.apply(q, qd, &mut xq, &mut xc);
        structure.c.activations(&xc, &mut ac);
        if structure.gravity == Gravity::Network {
            structure.g.activations(&xq, &mut ag);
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
    v
}

/// Network form: `S x (nM+1) n` shared M-features `a^M_j qdd_k` at column `j n + k`.
fn network_m_features(
    layer: &HiddenLayer,
    norm: &Normalisation,
    samples: &Samples<'_>,
) -> DMatrix<f64> {
    let n = samples.dof();
    let nm = layer.neurons() + 1;
    let mut u = DMatrix::zeros(samples.len(), nm * n);
    let mut xq = vec![0.0; n];
    let mut xc = vec![0.0; 2 * n];
    let mut am = vec![0.0; nm];
    for s in 0..samples.len() {
        let (q, qd, qdd, _) = samples.row(s);
        norm.apply(q, qd, &mut xq, &mut xc);
        layer.activations(&xq, &mut am);
        for j in 0..nm {
            for k in 0..n {
                u[(s, j * n + k)] = am[j] * qdd[k];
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
fn shared_features(structure: &Structure, norm: &Normalisation, samples: &Samples<'_>) -> Vec<f64> {
    let n = samples.dof();
    let s_count = samples.len();
    let t = tri_len(n);
    let layer = &structure.m;
    let nm = layer.neurons() + 1;
    let (p_m, p_g) = shared_dims(structure, n);
    let p = p_m + p_g;
    let christoffel = structure.coriolis == Coriolis::Christoffel;
    let pairs = tri_pairs(n);
    let columns = m_columns(structure, n);
    // One equation's features of every M-weight, before the free ones are gathered.
    let mut full = vec![0.0; nm * t];
    let mut xt = vec![0.0; p * n * s_count];
    let mut xq = vec![0.0; n];
    let mut xc = vec![0.0; 2 * n];
    let mut grad = vec![0.0; nm * n];
    let mut grad_g = vec![0.0; p_g * n];
    let mut z = vec![0.0; nm * n];
    let mut rho = vec![0.0; t];
    let mut am = vec![0.0; nm];
    for s in 0..s_count {
        let (q, qd, qdd, _) = samples.row(s);
        norm.apply(q, qd, &mut xq, &mut xc);
        if christoffel {
            for (r, &(a, b)) in rho.iter_mut().zip(&pairs) {
                *r = if a == b { 1.0 } else { 2.0 } * qd[a] * qd[b];
            }
            // Bias neuron: a = 1, no gradient.
            grad[..n].fill(0.0);
            z[..n].copy_from_slice(qdd);
            for j in 1..nm {
                let g = &mut grad[j * n..(j + 1) * n];
                let aj = layer.activation_and_gradient(j - 1, &xq, g);
                let mut adot = 0.0;
                for d in 0..n {
                    g[d] /= norm.q_half_range[d];
                    adot += g[d] * qd[d];
                }
                for k in 0..n {
                    z[j * n + k] = aj * qdd[k] + adot * qd[k];
                }
            }
        } else {
            layer.activations(&xq, &mut am);
            for j in 0..nm {
                for k in 0..n {
                    z[j * n + k] = am[j] * qdd[k];
                }
            }
        }
        for j in 0..p_g {
            let g = &mut grad_g[j * n..(j + 1) * n];
            structure.g.activation_and_gradient(j, &xq, g);
            for d in 0..n {
                g[d] /= norm.q_half_range[d];
            }
        }
        for i in 0..n {
            let col = &mut xt[(i * s_count + s) * p..(i * s_count + s + 1) * p];
            for j in 0..nm {
                let gji = if christoffel {
                    -0.5 * grad[j * n + i]
                } else {
                    0.0
                };
                let zj = &z[j * n..(j + 1) * n];
                for ((x, r), &(a, b)) in full[j * t..(j + 1) * t].iter_mut().zip(&rho).zip(&pairs) {
                    let mut v = gji * r;
                    if a == i {
                        v += zj[b];
                    } else if b == i {
                        v += zj[a];
                    }
                    *x = v;
                }
            }
            for (x, &c) in col[..p_m].iter_mut().zip(&columns) {
                *x = full[c];
            }
            for (x, g) in col[p_m..].iter_mut().zip(grad_g.chunks_exact(n)) {
                *x = g[i];
            }
        }
    }
    xt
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
/// In the network forms of both `C^` and `G^`, `X_i = U P_i` (`U` the shared features
/// `a^M_j qdd_k`, `P_i` the map from raw columns `(j, k)` to the symmetric weights
/// `(j, p(i, k))`), so the Schur complement is formed once on `U`; otherwise `X_i` is dense and
/// the Gram matrix of all `n S` equations is formed by blocked matrix products (lower half
/// only).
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
    let v = per_joint_features(structure, norm, samples);
    let mut y = DMatrix::zeros(s_count, n);
    for s in 0..s_count {
        let (_, _, _, tau) = samples.row(s);
        for i in 0..n {
            y[(s, i)] = tau[i];
        }
    }
    let reg = lambda * s_count as f64 + 1e-12;
    let b = v.ncols();
    let mut vv = tr_mul_fast(&v, &v);
    for d in 0..b {
        vv[(d, d)] += reg;
    }
    let vv = vv
        .cholesky()
        .ok_or_else(|| IdentifyError::Numerical("V^T V is not positive-definite".into()))?;
    let vy = tr_mul_fast(&v, &y); // b x n
    let zy = vv.solve(&vy); // b x n

    let nm = structure.m.neurons() + 1;
    let t = tri_len(n);
    let tri = tri_index(n);
    let dim_m = nm * t;
    let not_pd = || IdentifyError::Numerical("reduced M system is not positive-definite".into());
    let factored = structure.coriolis == Coriolis::Network
        && structure.gravity == Gravity::Network
        && !structure.m_chain;
    // theta and, per joint, beta_i = zy_i - z_i theta with z_i = (V^T V + l)^-1 V^T X_i.
    let (theta, beta) = match factored {
        true => {
            let u = network_m_features(&structure.m, norm, samples);
            let mu = u.ncols();
            let uv = tr_mul_fast(&u, &v); // mu x b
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
        false => {
            let xt = shared_features(structure, norm, samples);
            let (p_m, p_g) = shared_dims(structure, n);
            let p = p_m + p_g;
            let mut a = gram_lower(&xt, p, n * s_count);
            // With V^T V + l = L L^T: X_i^T V (V^T V + l)^-1 V^T X_i = Q_i Q_i^T for
            // Q_i = X_i^T V L^-T, formed by matrix products with the explicit inverse of L.
            let l_inv = vv
                .l()
                .solve_lower_triangular(&DMatrix::identity(b, b))
                .ok_or_else(not_pd)?;
            let l_inv_t = l_inv.transpose();
            let wy = &l_inv * &vy; // b x n: L^-1 V^T y
            let mut rhs = DVector::zeros(p);
            let mut qs = Vec::with_capacity(n);
            for i in 0..n {
                let xti = view(
                    &xt[i * s_count * p..(i + 1) * s_count * p],
                    p,
                    s_count,
                    1,
                    p,
                );
                let mut xtv = DMatrix::zeros(p, b);
                gemm_strided(
                    &mut xtv,
                    1.0,
                    &xti,
                    &view(v.as_slice(), s_count, b, 1, s_count),
                    0.0,
                );
                let q = &xtv * &l_inv_t; // p x b
                rhs += xti * y.column(i) - &q * wy.column(i);
                a.gemm(-1.0, &q, &q.transpose(), 1.0);
                qs.push(q);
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
    RbfModel::try_from(RbfParams {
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
