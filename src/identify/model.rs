//! The trained-model document: self-describing, versioned JSON that loads back to exactly the
//! same predictions.
//!
//! ```json
//! {"format": "jouleplan-model", "version": 1, "method": "iwoa-rbf", "dof": 6,
//!  "robot": "food-robot-6dof", "seed": 7, "dataset_fingerprint": "fnv1a64:...",
//!  "settings": {...}, "metrics": {...}, "training": {...},
//!  "model": {"kind": "rbf", "params": {...}}}
//! ```

use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Serialize};

use super::coverage::Coverage;
use super::greybox::GreyBoxModel;
use super::mlp::MlpModel;
use super::physical::PhysicalModel;
use super::rbf::RbfModel;
use super::{IdentifyError, Metrics};
use crate::dynamics::{BatchKind, InverseDynamics, StateBatch};

/// The value of the document's `format` field.
pub const FORMAT: &str = "jouleplan-model";
/// The document version this build writes and reads.
pub const VERSION: u32 = 1;

/// An identification method.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Method {
    /// Multi-kernel RBF networks trained by IWOA (the paper's method).
    IwoaRbf,
    /// The same networks trained by plain WOA.
    WoaRbf,
    /// A multilayer perceptron trained by backpropagation.
    Bp,
    /// Classical linear-in-parameters least squares.
    Physical,
    /// The physical model plus IWOA-trained RBF networks on its residual, faded out away from
    /// the training data ([`super::greybox`]).
    GreyBox,
}

impl Method {
    pub const ALL: [Method; 5] = [
        Method::IwoaRbf,
        Method::WoaRbf,
        Method::Bp,
        Method::Physical,
        Method::GreyBox,
    ];

    /// The default method of `train` (CLI, API, jobs).
    pub const DEFAULT: Method = Method::GreyBox;

    pub fn name(self) -> &'static str {
        match self {
            Method::IwoaRbf => "iwoa-rbf",
            Method::WoaRbf => "woa-rbf",
            Method::Bp => "bp",
            Method::Physical => "physical",
            Method::GreyBox => "grey-box",
        }
    }
}

impl fmt::Display for Method {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Method {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        Method::ALL
            .into_iter()
            .find(|m| m.name() == s)
            .ok_or_else(|| {
                format!(
                    "unknown method {s:?}: expected grey-box, iwoa-rbf, woa-rbf, bp or physical"
                )
            })
    }
}

/// The fitted model itself.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", content = "params", rename_all = "snake_case")]
pub enum ModelBody {
    Rbf(Box<RbfModel>),
    Mlp(Box<MlpModel>),
    Physical(PhysicalModel),
    GreyBox(Box<GreyBoxModel>),
}

impl ModelBody {
    /// The model as dynamics.
    pub fn as_dynamics(&self) -> &dyn InverseDynamics {
        match self {
            ModelBody::Rbf(m) => m.as_ref(),
            ModelBody::Mlp(m) => m.as_ref(),
            ModelBody::Physical(m) => m,
            ModelBody::GreyBox(m) => m.as_ref(),
        }
    }
}

/// How training went.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainingSummary {
    /// Iterations (or epochs) run.
    pub iterations: usize,
    pub evaluations: u64,
    /// Why training stopped (`max_iterations`, `patience`, `time_budget`, `solved`, ...).
    pub termination: String,
    /// Best fitness per iteration (RMSE, N*m).
    pub history: Vec<f64>,
}

/// A trained identifier with its provenance and metrics.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelDocument {
    pub format: String,
    pub version: u32,
    pub method: Method,
    pub dof: usize,
    /// Name of the robot the data came from.
    pub robot: String,
    pub seed: u64,
    pub dataset_fingerprint: String,
    /// The resolved training settings.
    pub settings: serde_json::Value,
    /// The paper's Table 2 row.
    pub metrics: Metrics,
    pub training: TrainingSummary,
    pub model: ModelBody,
    /// The training data's domain of validity (absent in documents written before it existed).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub coverage: Option<Coverage>,
}

impl ModelDocument {
    /// Parses and checks a model document.
    pub fn from_json(text: &str) -> Result<Self, IdentifyError> {
        let de = &mut serde_json::Deserializer::from_str(text);
        let doc: Self = serde_path_to_error::deserialize(de)
            .map_err(|e| IdentifyError::Invalid(format!("{}: {}", e.path(), e.inner())))?;
        doc.check()?;
        Ok(doc)
    }

    /// Checks the header against this build and the body.
    pub fn check(&self) -> Result<(), IdentifyError> {
        if self.format != FORMAT {
            return Err(IdentifyError::Invalid(format!(
                "format is {:?}, expected {FORMAT:?}",
                self.format
            )));
        }
        if self.version != VERSION {
            return Err(IdentifyError::Invalid(format!(
                "version {} is not supported (this build reads version {VERSION})",
                self.version
            )));
        }
        let body_dof = self.model.as_dynamics().dof();
        if body_dof != self.dof {
            return Err(IdentifyError::Invalid(format!(
                "dof is {} but the model predicts {body_dof} joints",
                self.dof
            )));
        }
        if let ModelBody::GreyBox(m) = &self.model {
            m.validate()?;
        }
        if let Some(c) = &self.coverage {
            c.validate(self.dof)?;
        }
        Ok(())
    }

    /// The document as pretty JSON.
    pub fn to_json(&self) -> String {
        serde_json::to_string_pretty(self).unwrap_or_else(|e| format!("{{\"error\": \"{e}\"}}"))
    }
}

impl InverseDynamics for ModelDocument {
    fn dof(&self) -> usize {
        self.dof
    }

    fn domain(&self) -> Option<&dyn crate::dynamics::Domain> {
        self.coverage
            .as_ref()
            .map(|c| c as &dyn crate::dynamics::Domain)
    }

    fn physical_away_from_data(&self) -> bool {
        self.model.as_dynamics().physical_away_from_data()
    }

    fn symmetric_inertia(&self) -> bool {
        self.model.as_dynamics().symmetric_inertia()
    }

    fn coulomb_friction(&self) -> Option<crate::dynamics::CoulombFriction<'_>> {
        self.model.as_dynamics().coulomb_friction()
    }

    fn inverse_dynamics(&self, q: &[f64], qd: &[f64], qdd: &[f64], tau: &mut [f64]) {
        self.model.as_dynamics().inverse_dynamics(q, qd, qdd, tau);
    }

    fn evaluate_batch(
        &self,
        kind: BatchKind,
        states: StateBatch<'_>,
        tau: &mut [f64],
        scratch: &mut Vec<f64>,
    ) {
        self.model
            .as_dynamics()
            .evaluate_batch(kind, states, tau, scratch);
    }
}
