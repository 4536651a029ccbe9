//! Classical linear-in-parameters identification (the engineer's baseline).
//!
//! Inverse dynamics is linear in each link's ten inertial parameters `(I_o, h = m c, m)` about the
//! frame origin, plus the joint's armature, viscous and Coulomb friction:
//!
//! ```text
//! tau = Y(q, qd, qdd) p,   p = [link_1 (10) .. link_n (10), armature, Fv, Fc per joint]
//! ```
//!
//! The rigid-body columns of `Y` are computed by Newton-Euler with unit parameter vectors
//! ([`crate::dynamics::rnea`]); the joint columns are `qdd_i`, `qd_i`, `sign(qd_i)`. `Y` is rank
//! deficient (only the base parameters are identifiable), so the least-squares problem is solved
//! by a truncated SVD of the column-scaled stacked regressor, giving the minimum-norm parameter
//! vector, which reproduces the identifiable combinations exactly. Only the D-H kinematics and
//! gravity are needed, which every robot description has.

use nalgebra::{DMatrix, DVector, Dyn, SVD, Vector3};
use serde::{Deserialize, Serialize};

use super::{IdentifyError, Samples};
use crate::dynamics::kinematics::DhConst;
use crate::dynamics::rnea::{regressor_rows, rnea};
use crate::dynamics::{InverseDynamics, LinkParams, sign};
use crate::robot::{DhRow, Robot};

/// Singular values below this fraction of the largest are treated as zero.
pub const RANK_TOLERANCE: f64 = 1e-10;

/// The identified parameters and the kinematics they belong to, as stored.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct PhysicalParams {
    /// D-H rows `[d, a, alpha, offset]` per joint.
    pub dh: Vec<[f64; 4]>,
    /// Base-frame gravity, m/s^2.
    pub gravity: [f64; 3],
    /// Per link `[Ixx, Ixy, Ixz, Iyy, Iyz, Izz, hx, hy, hz, m]` about the frame origin
    /// (minimum-norm solution: identifiable combinations are exact, the split is not physical).
    pub links: Vec<[f64; 10]>,
    /// Per joint `[armature, viscous, coulomb]`.
    pub joint_terms: Vec<[f64; 3]>,
    /// Numerical rank of the regressor (number of identifiable base combinations).
    pub rank: usize,
}

/// A fitted physical model, ready to predict.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(try_from = "PhysicalParams", into = "PhysicalParams")]
pub struct PhysicalModel {
    params: PhysicalParams,
    dh: Vec<DhConst>,
    links: Vec<LinkParams>,
    gravity: Vector3<f64>,
    /// Each joint's identified Coulomb friction (the third joint term).
    coulomb: Vec<f64>,
}

impl PartialEq for PhysicalModel {
    fn eq(&self, other: &Self) -> bool {
        self.params == other.params
    }
}

impl From<PhysicalModel> for PhysicalParams {
    fn from(m: PhysicalModel) -> Self {
        m.params
    }
}

impl TryFrom<PhysicalParams> for PhysicalModel {
    type Error = IdentifyError;

    fn try_from(params: PhysicalParams) -> Result<Self, IdentifyError> {
        let n = params.dh.len();
        if params.links.len() != n || params.joint_terms.len() != n || n == 0 {
            return Err(IdentifyError::Invalid(format!(
                "physical model has {n} D-H rows, {} links and {} joint terms",
                params.links.len(),
                params.joint_terms.len()
            )));
        }
        let all = params
            .dh
            .iter()
            .flatten()
            .chain(params.gravity.iter())
            .chain(params.links.iter().flatten())
            .chain(params.joint_terms.iter().flatten());
        if all.into_iter().any(|v| !v.is_finite()) {
            return Err(IdentifyError::Invalid(
                "physical model has a non-finite number".into(),
            ));
        }
        Ok(Self {
            dh: params
                .dh
                .iter()
                .map(|r| {
                    DhConst::new(&DhRow {
                        d: r[0],
                        a: r[1],
                        alpha: r[2],
                        offset: r[3],
                    })
                })
                .collect(),
            links: params.links.iter().map(LinkParams::from_vec10).collect(),
            gravity: Vector3::from(params.gravity),
            coulomb: params.joint_terms.iter().map(|t| t[2]).collect(),
            params,
        })
    }
}

/// Singular values (descending) of the column-scaled stacked regressor `Y` of `samples` (every
/// `stride`-th sample), the matrix [`PhysicalModel::fit`] solves with; all-zero columns are
/// dropped. Used to judge how well a dataset excites the parameters.
pub fn regressor_singular_values(
    robot: &Robot,
    samples: &Samples<'_>,
    stride: usize,
) -> Result<Vec<f64>, IdentifyError> {
    let n = robot.dof();
    samples.check_dof(n)?;
    let dh: Vec<DhConst> = robot.joints().iter().map(|j| DhConst::new(&j.dh)).collect();
    let gravity = robot.gravity();
    let rigid_cols = n * LinkParams::COUNT;
    let cols = rigid_cols + 3 * n;
    let picked: Vec<usize> = (0..samples.len()).step_by(stride.max(1)).collect();
    let rows = picked.len() * n;
    if rows == 0 {
        return Err(IdentifyError::TooFewSamples { got: 0, need: 1 });
    }
    let mut y = DMatrix::zeros(rows, cols);
    let mut block = vec![0.0; n * rigid_cols];
    for (r0, &s) in picked.iter().enumerate() {
        let (q, qd, qdd, _) = samples.row(s);
        regressor_rows(&dh, &gravity, q, qd, qdd, &mut block);
        for i in 0..n {
            let r = r0 * n + i;
            for c in 0..rigid_cols {
                y[(r, c)] = block[i * rigid_cols + c];
            }
            y[(r, rigid_cols + 3 * i)] = qdd[i];
            y[(r, rigid_cols + 3 * i + 1)] = qd[i];
            y[(r, rigid_cols + 3 * i + 2)] = sign(qd[i]);
        }
    }
    let norms: Vec<f64> = (0..cols).map(|c| y.column(c).norm()).collect();
    let largest = norms.iter().copied().fold(0.0, f64::max);
    for (c, &norm) in norms.iter().enumerate() {
        let s = if norm > largest * 1e-12 {
            1.0 / norm
        } else {
            0.0
        };
        y.column_mut(c).scale_mut(s);
    }
    let mut sv: Vec<f64> = svd(y, false)?.singular_values.iter().copied().collect();
    sv.sort_by(|a, b| b.total_cmp(a));
    Ok(sv)
}

/// The SVD of a column-scaled regressor, or an error where nalgebra's would never return.
///
/// nalgebra's `svd` iterates until convergence without a bound, and a matrix with an infinite
/// or NaN entry never converges: samples that are finite but huge (a velocity of 1e200 rad/s,
/// squared in the regressor) made a dataset upload's quality report, and training, spin for
/// ever. Such a matrix is refused, and the iterations are bounded (LAPACK's `dbdsqr` allows
/// 6 n^2) for anything else that would not converge.
fn svd(y: DMatrix<f64>, vectors: bool) -> Result<SVD<f64, Dyn, Dyn>, IdentifyError> {
    if y.iter().any(|v| !v.is_finite()) {
        return Err(IdentifyError::Numerical(
            "the regressor of the samples is not finite: a joint position, velocity or \
             acceleration is too large"
                .into(),
        ));
    }
    let dim = y.nrows().min(y.ncols());
    let max_iterations = 6 * dim * dim + 1;
    y.try_svd(vectors, vectors, f64::EPSILON, max_iterations)
        .ok_or_else(|| {
            IdentifyError::Numerical(
                "the singular value decomposition of the regressor did not converge".into(),
            )
        })
}

impl PhysicalModel {
    /// Fits the parameters to the samples by least squares.
    pub fn fit(robot: &Robot, samples: &Samples<'_>) -> Result<Self, IdentifyError> {
        let n = robot.dof();
        samples.check_dof(n)?;
        let dh: Vec<DhConst> = robot.joints().iter().map(|j| DhConst::new(&j.dh)).collect();
        let gravity = robot.gravity();
        let rigid_cols = n * LinkParams::COUNT;
        let cols = rigid_cols + 3 * n;
        let rows = samples.len() * n;
        if rows < cols {
            return Err(IdentifyError::TooFewSamples {
                got: samples.len(),
                need: cols.div_ceil(n),
            });
        }
        let mut y = DMatrix::zeros(rows, cols);
        let mut b = DVector::zeros(rows);
        let mut block = vec![0.0; n * rigid_cols];
        for s in 0..samples.len() {
            let (q, qd, qdd, tau) = samples.row(s);
            regressor_rows(&dh, &gravity, q, qd, qdd, &mut block);
            for i in 0..n {
                let r = s * n + i;
                for c in 0..rigid_cols {
                    y[(r, c)] = block[i * rigid_cols + c];
                }
                y[(r, rigid_cols + 3 * i)] = qdd[i];
                y[(r, rigid_cols + 3 * i + 1)] = qd[i];
                y[(r, rigid_cols + 3 * i + 2)] = sign(qd[i]);
                b[r] = tau[i];
            }
        }
        // Scale columns to unit norm so the rank decision does not depend on units. Columns that
        // are zero up to round-off (e.g. through cos(pi/2) = 6e-17) carry no information: drop
        // them rather than blow their noise up to unit norm.
        let norms: Vec<f64> = (0..cols).map(|c| y.column(c).norm()).collect();
        let largest = norms.iter().copied().fold(0.0, f64::max);
        let scales: Vec<f64> = norms
            .iter()
            .map(|&norm| {
                if norm > largest * 1e-12 {
                    1.0 / norm
                } else {
                    0.0
                }
            })
            .collect();
        for (c, s) in scales.iter().enumerate() {
            y.column_mut(c).scale_mut(*s);
        }
        let svd = svd(y, true)?;
        let smax = svd.singular_values.max();
        let eps = smax * RANK_TOLERANCE;
        let rank = svd.rank(eps);
        let x = svd
            .solve(&b, eps)
            .map_err(|e| IdentifyError::Numerical(e.to_string()))?;
        let p: Vec<f64> = x.iter().zip(&scales).map(|(v, s)| v * s).collect();
        let links: Vec<[f64; 10]> = (0..n)
            .map(|l| {
                let mut a = [0.0; 10];
                a.copy_from_slice(&p[l * 10..l * 10 + 10]);
                a
            })
            .collect();
        let joint_terms = (0..n)
            .map(|i| {
                let o = rigid_cols + 3 * i;
                [p[o], p[o + 1], p[o + 2]]
            })
            .collect();
        let dh_rows = robot
            .joints()
            .iter()
            .map(|j| [j.dh.d, j.dh.a, j.dh.alpha, j.dh.offset])
            .collect();
        Self::try_from(PhysicalParams {
            dh: dh_rows,
            gravity: gravity.into(),
            links,
            joint_terms,
            rank,
        })
    }

    /// The stored parameters.
    pub fn params(&self) -> &PhysicalParams {
        &self.params
    }
}

impl InverseDynamics for PhysicalModel {
    fn dof(&self) -> usize {
        self.dh.len()
    }

    /// Newton-Euler over spatial inertias (symmetric for any parameter values) plus a
    /// diagonal armature.
    fn symmetric_inertia(&self) -> bool {
        true
    }

    /// Each joint's identified `Fc sign(qd)`.
    fn coulomb_friction(&self) -> Option<crate::dynamics::CoulombFriction<'_>> {
        Some(crate::dynamics::CoulombFriction::Diagonal(&self.coulomb))
    }

    fn inverse_dynamics(&self, q: &[f64], qd: &[f64], qdd: &[f64], tau: &mut [f64]) {
        rnea(&self.dh, &self.links, &self.gravity, q, qd, qdd, tau);
        for (i, t) in self.params.joint_terms.iter().enumerate() {
            tau[i] += t[0] * qdd[i] + t[1] * qd[i] + t[2] * sign(qd[i]);
        }
    }
}
