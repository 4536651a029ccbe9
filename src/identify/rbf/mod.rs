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
//! views (`tr_mul` is a dot product per entry and several times slower), the Gram matrix and
//! the Schur complement's products only for their lower half, and the reduced system is
//! factored by a blocked Cholesky ([`cholesky_lower`]). The fit's per-joint products and
//! strips run in parallel (rayon, each the product it would be alone) and the optimiser
//! evaluates whales in parallel; everything is deterministic.

//!
//! **Files.** [`model`]: the model and its document (kernels, layers, forms, normalisation,
//! validation); [`eval`]: the one evaluation of (8), batched, for every caller
//! ([`StateBatch`](crate::dynamics::StateBatch)); `activation`: the hidden layers on blocks
//! of states, shared by the evaluation and the design matrix; [`fit`]: the design matrix and
//! the least-squares output weights; `linalg` and `gemm`: the fit's dense linear algebra and
//! the evaluation's small products; [`fastmath`]: vectorisable `exp` and `1 / sqrt`;
//! [`train`]: the IWOA/WOA training.

mod activation;
pub mod eval;
pub mod fastmath;
pub mod fit;
mod gemm;
mod linalg;
pub mod model;
pub mod train;

pub use eval::CHUNK as BATCH_CHUNK;
pub use fit::fit_output_weights;
pub use linalg::{cholesky_lower, tr_mul_fast};
pub use model::{
    Accuracy, Coriolis, Gravity, HiddenLayer, Kernel, MAX_DOF, MAX_NEURONS, Mass, Normalisation,
    RbfModel, RbfParams, Structure, chain_allows, tri_len,
};
pub use train::centres::farthest_point_order;

#[cfg(test)]
mod tests;
