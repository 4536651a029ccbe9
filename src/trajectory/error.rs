//! Error type of the trajectory module.

use thiserror::Error;

/// Everything that can be wrong with the inputs of this module.
///
/// Single-joint constructors (e.g. [`JointPolynomial::quartic`](super::JointPolynomial::quartic))
/// report `joint: 0`; the multi-joint constructors of [`Trajectory`](super::Trajectory) report
/// the index of the offending joint.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum TrajectoryError {
    /// The duration `Tf` is not finite or not strictly positive.
    #[error("duration must be finite and > 0 s, got {value}")]
    InvalidDuration {
        /// The rejected duration.
        value: f64,
    },
    /// An input (or a coefficient derived from the inputs) is NaN or infinite.
    #[error("joint {joint}: {field} = {value} is not finite")]
    NonFinite {
        /// Joint index.
        joint: usize,
        /// Which quantity: `"q0"`, `"q1"`, `"k"`, `"coefficient"`, ...
        field: &'static str,
        /// The rejected value.
        value: f64,
    },
    /// Two per-joint slices have different lengths.
    #[error("{field} has {found} entries, expected {expected}")]
    LengthMismatch {
        /// Which argument has the wrong length.
        field: &'static str,
        /// Expected length (number of joints).
        expected: usize,
        /// Actual length.
        found: usize,
    },
    /// A polynomial needs between 1 and 13 coefficients (degree 0 to 12).
    #[error("a joint polynomial has 1..=13 coefficients (degree <= 12), got {found}")]
    CoefficientCount {
        /// Number of coefficients given.
        found: usize,
    },
    /// A trajectory family's degree is outside the range its rest condition allows.
    #[error("must be {lowest} to {highest} with rest_to_rest {rest}, got {degree}")]
    InvalidFamily {
        /// The rejected degree.
        degree: usize,
        /// Lowest degree allowed.
        lowest: usize,
        /// Highest degree allowed.
        highest: usize,
        /// The rest condition's name.
        rest: &'static str,
    },
    /// A joint limit is NaN, negative (velocity/acceleration) or `q_min > q_max`.
    #[error("joint {joint}: invalid limit {field} = {value}")]
    InvalidLimit {
        /// Joint index.
        joint: usize,
        /// Which limit: `"q_min"`, `"q_max"`, `"qd_max"`, `"qdd_max"`.
        field: &'static str,
        /// The rejected value.
        value: f64,
    },
}

impl TrajectoryError {
    /// The same error, attributed to joint `joint` (for errors that carry a joint index).
    #[must_use]
    pub fn with_joint(self, joint: usize) -> Self {
        match self {
            Self::NonFinite { field, value, .. } => Self::NonFinite {
                joint,
                field,
                value,
            },
            Self::InvalidLimit { field, value, .. } => Self::InvalidLimit {
                joint,
                field,
                value,
            },
            other => other,
        }
    }
}
