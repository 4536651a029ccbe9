//! The model and its document: the kernels, hidden layers and forms of (8), the normalisation,
//! the stored parameters ([`RbfParams`], validated into an [`RbfModel`]) and the
//! [`InverseDynamics`] implementation, which evaluates through [`super::eval`].

use serde::{Deserialize, Serialize};

use super::eval::Prepared;
use super::fastmath;
use super::gemm::Kernels;
use crate::dynamics::{BatchKind, InverseDynamics, StateBatch};
use crate::identify::IdentifyError;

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
}

/// How the kernels are evaluated.
///
/// Full precision is the default because the planner's refinement and the cycle's fly-by
/// search take forward-difference gradients (relative step 1e-6) of energies computed from
/// the model: single precision's rounding is not smooth in the state, so its 1e-5-level noise
/// divided by the step swamps the gradient (measured: the degree-8 refinement from the
/// shipped model then found nothing, 0.0 % against 6.4 % in full precision on the README's
/// first move). Single precision stays for whoever evaluates without differencing.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Accuracy {
    /// Every kernel in double precision (the fit, every prediction by default, and the
    /// reference the tests hold the evaluation to, 1e-12).
    #[default]
    Full,
    /// Every step in single precision (`f32` blocks, 16 lanes with AVX-512): distances,
    /// kernels, slopes and products, with the inputs rounded on the way in and the torques
    /// widened on the way out. Predictions move by up to about 1e-4 of `1 + |tau|` (on the
    /// shipped model's reference states; tested), an eighth of its test RMSE, but not
    /// smoothly, so finite differences of it are noise. Opt-in ([`RbfModel::with_accuracy`]);
    /// the planner's ranking evaluation ([`BatchKind::Ranking`](crate::dynamics::BatchKind))
    /// uses it whatever the model's accuracy.
    Single,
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
    pub(super) p: RbfParams,
    /// Upper-triangle index `p(i, k)` for every `(i, k)`, row-major `n x n`.
    pub(super) tri: Vec<usize>,
    /// Per-layer constants of the batched evaluation, and the same in single precision.
    pub(super) prep: Prepared,
    pub(super) single: Prepared<f32>,
    /// How predictions evaluate the kernels (not part of the document).
    pub(super) accuracy: Accuracy,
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
        let prep = Prepared::new(&p);
        Ok(Self {
            tri: tri_index(n),
            single: prep.cast(),
            prep,
            accuracy: Accuracy::default(),
            p,
        })
    }
}

/// Entries of an `n x n` upper triangle.
pub fn tri_len(n: usize) -> usize {
    n * (n + 1) / 2
}

pub(super) fn tri_index(n: usize) -> Vec<usize> {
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

    /// The model evaluating its kernels with `accuracy` ([`Accuracy::Full`] by default).
    pub fn with_accuracy(mut self, accuracy: Accuracy) -> Self {
        self.accuracy = accuracy;
        self
    }

    pub fn accuracy(&self) -> Accuracy {
        self.accuracy
    }

    /// Predicted `M^(q)` (symmetric by construction), row-major `n x n`: the same activations
    /// and products as the torque ([`eval`](super::eval)), on a block of one state.
    pub fn mass_matrix(&self, q: &[f64]) -> Vec<f64> {
        let n = self.p.dof;
        let mut up = [0.0; MAX_TRI];
        super::eval::with_scratch(|scratch| self.mass_triangle(q, &mut up, scratch));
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
pub(super) const MAX_TRI: usize = MAX_DOF * (MAX_DOF + 1) / 2;

/// The upper-triangle pairs `(a, b)`, `a <= b`, in the order `p(a, b)` indexes them.
pub(super) fn tri_pairs(n: usize) -> Vec<(usize, usize)> {
    (0..n).flat_map(|a| (a..n).map(move |b| (a, b))).collect()
}

/// Both entry points evaluate (8) through [`eval`](super::eval): the scalar one is the batch
/// of one state (a thread's scratch is reused, so it does not allocate once warm).
impl InverseDynamics for RbfModel {
    fn dof(&self) -> usize {
        self.p.dof
    }

    /// A black box: nothing holds its predictions away from the training data.
    fn physical_away_from_data(&self) -> bool {
        false
    }

    /// `M^` is built from its upper triangle.
    fn symmetric_inertia(&self) -> bool {
        true
    }

    /// The friction extension's `sum_k F_ik sign(qd_k)`, when the model has one.
    fn coulomb_friction(&self) -> Option<crate::dynamics::CoulombFriction<'_>> {
        (!self.p.friction.is_empty())
            .then_some(crate::dynamics::CoulombFriction::Matrix(&self.p.friction))
    }

    /// The velocity rows' G and M networks once, for the rows that repeat row 0; the ranking
    /// kind in single precision ([`Accuracy::Single`]), whatever the model's
    /// accuracy.
    fn evaluate_batch(
        &self,
        kind: BatchKind,
        states: StateBatch<'_>,
        tau: &mut [f64],
        scratch: &mut Vec<f64>,
    ) {
        match kind {
            BatchKind::VelocityRows(rows) if rows.fits(states.len()) => {
                self.predict_velocity_rows(&states, rows, tau, scratch, Kernels::Best);
            }
            BatchKind::Plain | BatchKind::VelocityRows(_) => {
                self.predict(&states, tau, scratch, Kernels::Best);
            }
            BatchKind::Ranking => {
                self.predict_with(&states, tau, scratch, Kernels::Best, Accuracy::Single);
            }
        }
    }

    fn inverse_dynamics(&self, q: &[f64], qd: &[f64], qdd: &[f64], tau: &mut [f64]) {
        let states = StateBatch::one(q, qd, qdd);
        super::eval::with_scratch(|scratch| self.predict(&states, tau, scratch, Kernels::Best));
    }
}
