//! The one error type of the optimiser layer.
//!
//! Every variant carries the data needed to name the offending field, so the HTTP layer can turn
//! it into a problem-details response and the CLI into a precise message.

use thiserror::Error;

/// Why an optimisation (or its set-up) was rejected.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum OptimError {
    /// The box bounds and the objective disagree on the number of variables.
    #[error("the bounds have {bounds} dimensions but the objective has {objective}")]
    DimensionMismatch {
        /// Dimension of the bounds.
        bounds: usize,
        /// Dimension reported by [`Objective::dim`](super::Objective::dim).
        objective: usize,
    },
    /// Lower and upper bound vectors differ in length.
    #[error("lower bounds have {lower} entries but upper bounds have {upper}")]
    BoundsLength {
        /// Length of the lower-bound vector.
        lower: usize,
        /// Length of the upper-bound vector.
        upper: usize,
    },
    /// Bounds with no variable at all.
    #[error("bounds must have at least one dimension")]
    EmptyBounds,
    /// One coordinate's interval is not a finite, non-empty interval.
    #[error("invalid bound for variable {index} ([{lower}, {upper}]): {reason}")]
    InvalidBound {
        /// Index of the variable.
        index: usize,
        /// Its lower bound.
        lower: f64,
        /// Its upper bound.
        upper: f64,
        /// What is wrong with it.
        reason: &'static str,
    },
    /// A run setting or an algorithm coefficient is out of its valid range.
    #[error("invalid setting `{name}`: {reason}")]
    InvalidSetting {
        /// Name of the setting or coefficient (as spelled in the serialised form).
        name: &'static str,
        /// What is wrong with it, with the accepted range.
        reason: String,
    },
    /// A name given to [`Algorithm::from_str`](std::str::FromStr) is not known.
    #[error("unknown algorithm `{name}` (expected one of: woa, iwoa, iwoa-normalised, cuckoo)")]
    UnknownAlgorithm {
        /// The name as given.
        name: String,
    },
    /// A name given to [`TestFunction::from_str`](std::str::FromStr) is not known.
    #[error(
        "unknown test function `{name}` (expected one of: sphere, griewank, rastrigin, rosenbrock, ackley)"
    )]
    UnknownFunction {
        /// The name as given.
        name: String,
    },
}

impl OptimError {
    /// Shorthand for [`OptimError::InvalidSetting`].
    pub(crate) fn setting(name: &'static str, reason: impl Into<String>) -> Self {
        OptimError::InvalidSetting {
            name,
            reason: reason.into(),
        }
    }
}
