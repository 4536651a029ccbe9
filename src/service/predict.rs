//! `POST /v1/robots/{id}/predict`: joint torques for given states, from the robot's identified
//! model (the active one or `model_version`) or its known dynamics.
//!
//! Up to [`MAX_STATES`] states per request. Every state needs `q`, `qd` and `qdd` with one
//! finite entry per joint; the first one that does not is a 422 naming it (`/states/3/qd`).
//! States are not checked against the position limits: a model answers anywhere, though it is
//! only trustworthy where it was trained.

use axum::Json;
use axum::extract::State;
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use super::AppState;
use super::error::{ApiError, Problem, responses};
use super::extract::{ApiJson, ApiPath};
use super::resolve::{self, DynamicsChoice, RobotContext};
use super::robots::path_id;
use crate::dynamics::{InverseDynamics, Payload, WithPayload};
use crate::field::FieldPath;

pub(super) fn router() -> OpenApiRouter<AppState> {
    OpenApiRouter::new().routes(routes!(predict))
}

/// The most states one request may hold.
pub const MAX_STATES: usize = 10_000;

/// One joint state.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct StateBody {
    /// Positions, rad.
    pub q: Vec<f64>,
    /// Velocities, rad/s.
    pub qd: Vec<f64>,
    /// Accelerations, rad/s^2.
    pub qdd: Vec<f64>,
}

/// States to predict torques for.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
#[schema(example = json!({
    "states": [{"q": [0.0, 0.2, -0.8, -0.5, 0.3, -1.0], "qd": [0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
                "qdd": [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]}]
}))]
pub struct PredictBody {
    /// `model` (default) or `known`.
    #[serde(default)]
    pub dynamics: DynamicsChoice,
    /// The model version for `dynamics: model`; default the active one.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub model_version: Option<i64>,
    /// Up to 10 000 states.
    pub states: Vec<StateBody>,
    /// A payload on the flange, added to the model's torques (its rigid-body torque from the
    /// D-H kinematics; no retraining).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub payload: Option<Payload>,
}

/// Predicted torques, one row per state.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct Prediction {
    pub robot_id: String,
    pub dynamics: DynamicsChoice,
    /// The model version used (`null` for known dynamics).
    pub model_version: Option<i64>,
    /// Joint torques, N*m: `tau[i][j]` for state i, joint j.
    pub tau: Vec<Vec<f64>>,
    /// Where each state lies relative to the model's training data (present when the model's
    /// document records its coverage): `outside` flags a prediction that extrapolates.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub coverage: Option<Vec<StateCoverage>>,
}

/// A state relative to the model's training data (see the model document's `coverage`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct StateCoverage {
    /// Distance beyond the covering radius of the training states in `(q, qd)`, scaled by the
    /// joints' half-ranges and velocity ratings (0 near the data).
    pub distance: f64,
    /// Largest excess of `q`, `qd` or `qdd` beyond the training data's per-joint range, in the
    /// same scale (0 inside every range).
    pub box_excess: f64,
    /// The input that leaves its range the most, e.g. `qd3` (joints from 1).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub worst_input: Option<String>,
    /// `distance > 0` or `box_excess > 0`: the prediction extrapolates.
    pub outside: bool,
}

fn check_states(states: &[StateBody], dof: usize) -> Result<(), ApiError> {
    if states.len() > MAX_STATES {
        return Err(ApiError::InvalidField {
            detail: format!(
                "states: at most {MAX_STATES} per request, got {}",
                states.len()
            ),
            field: "/states".to_owned(),
        });
    }
    for (i, s) in states.iter().enumerate() {
        for (name, values) in [("q", &s.q), ("qd", &s.qd), ("qdd", &s.qdd)] {
            if values.len() != dof {
                return Err(ApiError::InvalidField {
                    detail: format!(
                        "states[{i}].{name}: has {} entries, the robot has {dof} joints",
                        values.len()
                    ),
                    field: format!("/states/{i}/{name}"),
                });
            }
            // JSON numbers are finite once parsed; the check keeps the contract explicit.
            if let Some(j) = values.iter().position(|v| !v.is_finite()) {
                return Err(ApiError::InvalidField {
                    detail: format!("states[{i}].{name}[{j}]: must be a finite number"),
                    field: format!("/states/{i}/{name}"),
                });
            }
        }
    }
    Ok(())
}

/// Predict joint torques.
///
/// `tau = f(q, qd, qdd)` for each state, from the robot's active model (or `model_version`),
/// or from its known dynamics with `dynamics: known`.
#[utoipa::path(
    post,
    path = "/robots/{id}/predict",
    tag = "dynamics",
    params(("id" = String, Path, description = "Robot id")),
    request_body = PredictBody,
    responses(
        (status = 200, description = "The torques", body = Prediction),
        (status = 400, description = "The body is not JSON", body = Problem,
         content_type = "application/problem+json"),
        (status = 404, description = "No such robot", body = Problem,
         content_type = "application/problem+json"),
        (status = 409, description = "`dynamics: model` but the robot has no active model",
         body = Problem, content_type = "application/problem+json"),
        (status = 422, description = "Wrong shape, wrong joint count, too many states, or \
                                      `dynamics: known` without known dynamics; `field` names it",
         body = Problem, content_type = "application/problem+json"),
        responses::JsonBody,
        responses::EveryCall
    )
)]
pub async fn predict(
    State(state): State<AppState>,
    ApiPath(id): ApiPath<String>,
    ApiJson(body): ApiJson<PredictBody>,
) -> Result<Json<Prediction>, ApiError> {
    let ctx = RobotContext::load(&state, path_id(&id)?).await?;
    let dof = ctx.robot.dof();
    check_states(&body.states, dof)?;
    if let Some(p) = &body.payload {
        p.validate(&FieldPath::key("payload"))
            .map_err(|e| ApiError::InvalidField {
                detail: e.to_string(),
                field: e.field().json_pointer(),
            })?;
    }
    let resolved = resolve::resolve(&state, &ctx, body.dynamics, body.model_version, "").await?;
    let model = resolved.dynamics.clone();
    let coverage = resolved.coverage.clone();
    let states = body.states;
    let payload = body.payload;
    let robot = ctx.robot.clone();
    let (tau, coverage) = state
        .compute("predict", move |_| {
            let carrying = payload
                .as_ref()
                .map(|p| WithPayload::new(model.as_ref(), &robot, p));
            let dynamics: &dyn InverseDynamics = match &carrying {
                Some(c) => c,
                None => model.as_ref(),
            };
            let tau = states
                .iter()
                .map(|s| {
                    let mut tau = vec![0.0; dof];
                    dynamics.inverse_dynamics(&s.q, &s.qd, &s.qdd, &mut tau);
                    tau
                })
                .collect::<Vec<_>>();
            let checks = coverage.map(|c| {
                states
                    .iter()
                    .map(|s| {
                        let k = c.check(&s.q, &s.qd, &s.qdd);
                        StateCoverage {
                            distance: k.distance,
                            box_excess: k.box_excess,
                            worst_input: k.worst_input,
                            outside: k.outside,
                        }
                    })
                    .collect::<Vec<_>>()
            });
            (tau, checks)
        })
        .await?;
    Ok(Json(Prediction {
        robot_id: ctx.id.to_string(),
        dynamics: resolved.choice,
        model_version: resolved.model_version,
        tau,
        coverage,
    }))
}
