//! What plans and predictions run on: the stored robot and the dynamics a request chose.
//!
//! `dynamics: "model"` (the default) uses an identified model, the active one unless the request
//! names a `model_version`; `dynamics: "known"` uses the robot's ground-truth rigid-body model,
//! which needs masses and inertias in its description (`known_dynamics`).

use std::sync::Arc;

use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use super::AppState;
use super::error::ApiError;
use crate::dynamics::{InverseDynamics, RigidBodyModel};
use crate::identify::Coverage;
use crate::robot::Robot;
use crate::store::{RobotId, RobotRecord, StoreError};

/// Which dynamics a request uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum DynamicsChoice {
    /// An identified model (the active one, or `model_version`).
    #[default]
    Model,
    /// The robot's known rigid-body dynamics (its description's `known_dynamics`).
    Known,
}

impl DynamicsChoice {
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Model => "model",
            Self::Known => "known",
        }
    }
}

/// A plan or cycle body split into the service's members (`dynamics`, `model_version`) and
/// the planner's document `T`, which must be exactly the rest: serde's `flatten` cannot reject
/// unknown members, so the service's two are taken out first. Every error names its field
/// (the body's members are the document's, so the pointers are the same).
pub(super) fn split_body<T: serde::de::DeserializeOwned>(
    mut raw: serde_json::Map<String, serde_json::Value>,
) -> Result<(DynamicsChoice, Option<i64>, T), ApiError> {
    #[derive(Deserialize)]
    #[serde(deny_unknown_fields)]
    struct Own {
        #[serde(default)]
        dynamics: DynamicsChoice,
        #[serde(default)]
        model_version: Option<i64>,
    }
    let mut own = serde_json::Map::new();
    for key in ["dynamics", "model_version"] {
        if let Some(v) = raw.remove(key) {
            own.insert(key.to_owned(), v);
        }
    }
    let bytes = |m: serde_json::Map<String, serde_json::Value>| {
        serde_json::to_vec(&serde_json::Value::Object(m))
            .map_err(|e| ApiError::Internal(format!("request body: {e}")))
    };
    let Own {
        dynamics,
        model_version,
    } = super::extract::parse_json(&bytes(own)?)?;
    let document = super::extract::parse_json(&bytes(raw)?)?;
    Ok((dynamics, model_version, document))
}

/// The stored robot a request works on, built once per request.
pub struct RobotContext {
    pub id: RobotId,
    pub robot: Arc<Robot>,
    /// Its active model version, if any.
    pub active_model_version: Option<i64>,
}

impl RobotContext {
    /// Loads the robot `rid` (404 if it does not exist).
    pub async fn load(state: &AppState, rid: RobotId) -> Result<Self, ApiError> {
        let key = rid.clone();
        let record: RobotRecord = state
            .store("get_robot", move |s| {
                s.get_robot(&key)?
                    .ok_or_else(|| StoreError::not_found("robot", &key))
            })
            .await?;
        // The store holds only validated documents: a failure here is a bug, not bad input.
        let robot = Robot::from_spec(record.spec)
            .map_err(|e| ApiError::Internal(format!("stored robot {rid} is invalid: {e}")))?;
        Ok(Self {
            id: rid,
            robot: Arc::new(robot),
            active_model_version: record.active_model_version,
        })
    }
}

/// The dynamics a request resolved to.
#[derive(Clone)]
pub struct Resolved {
    pub dynamics: Arc<dyn InverseDynamics>,
    pub choice: DynamicsChoice,
    /// The model version used (`None` for known dynamics).
    pub model_version: Option<i64>,
    /// The model's training-data coverage, when its document has one (`None` for known
    /// dynamics and for documents written before coverage existed).
    pub coverage: Option<Coverage>,
}

/// Resolves `choice` and `model_version` for the robot; `prefix` is the pointer of the request
/// in the body (empty, or `/tasks/3` in a batch).
pub async fn resolve(
    state: &AppState,
    ctx: &RobotContext,
    choice: DynamicsChoice,
    model_version: Option<i64>,
    prefix: &str,
) -> Result<Resolved, ApiError> {
    let rid = &ctx.id;
    match choice {
        DynamicsChoice::Known => {
            if model_version.is_some() {
                return Err(ApiError::InvalidField {
                    detail: "model_version: applies to dynamics \"model\" only".to_owned(),
                    field: format!("{prefix}/model_version"),
                });
            }
            let model = RigidBodyModel::new(&ctx.robot).map_err(|_| ApiError::NoKnownDynamics {
                detail: format!(
                    "dynamics: robot {rid} has no known dynamics (its description has no \
                         known_dynamics): use dynamics \"model\" with an identified model"
                ),
                field: Some(format!("{prefix}/dynamics")),
            })?;
            Ok(Resolved {
                dynamics: Arc::new(model),
                choice,
                model_version: None,
                coverage: None,
            })
        }
        DynamicsChoice::Model => {
            let no_active = || {
                ApiError::NoModel(format!(
                    "robot {rid} has no active model: train or import a model first \
                     (POST /v1/robots/{rid}/models), or use dynamics: known"
                ))
            };
            let Some(version) = model_version.or(ctx.active_model_version) else {
                return Err(no_active());
            };
            let document = state.model_document(rid, version).await?.ok_or_else(|| {
                if model_version.is_some() {
                    ApiError::InvalidField {
                        detail: format!(
                            "model_version: robot {rid} has no model version {version}"
                        ),
                        field: format!("{prefix}/model_version"),
                    }
                } else {
                    // The active model was deleted since the robot was read.
                    no_active()
                }
            })?;
            if document.dof != ctx.robot.dof() {
                return Err(ApiError::InvalidField {
                    detail: format!(
                        "model_version: model version {version} has {} joints, robot {rid} has {}",
                        document.dof,
                        ctx.robot.dof()
                    ),
                    field: format!("{prefix}/model_version"),
                });
            }
            let coverage = document.coverage.clone();
            Ok(Resolved {
                dynamics: document,
                choice,
                model_version: Some(version),
                coverage,
            })
        }
    }
}
