//! `POST /v1/robots/{id}/fk` and `POST /v1/robots/{id}/ik`: joint vectors to tool poses and
//! poses to every inverse-kinematics branch, for a stored robot.
//!
//! Poses follow the conventions of [`crate::kinematics`]: `{"position_m": [x, y, z],
//! "quaternion_wxyz": [w, x, y, z]}`, m, base frame of the D-H chain, the robot's tool centre
//! point (its flange when it has no `tool`). `fk` takes up to [`MAX_CONFIGURATIONS`] joint
//! vectors per request, each with one finite entry per joint (not checked against the limits);
//! the first bad one is a 422 naming it (`/q/3/2`). `ik` answers every distinct solution inside
//! the joint limits, each with its residuals, or a 422 `unreachable` problem naming by how much
//! the closest configuration found misses the pose (`distance_m`, `angle_rad`). Both run on the
//! blocking pool behind the CPU-work permits ([`AppState::compute`]).

use axum::Json;
use axum::extract::State;
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use super::AppState;
use super::error::{ApiError, Problem, responses};
use super::extract::{ApiJson, ApiPath};
use super::resolve::RobotContext;
use super::robots::path_id;
use crate::field::FieldPath;
use crate::kinematics::{Arm, IkSettings, IkSolution, Pose, PoseSpec};

pub(super) fn router() -> OpenApiRouter<AppState> {
    OpenApiRouter::new().routes(routes!(fk)).routes(routes!(ik))
}

/// The most joint vectors one `fk` request may hold.
pub const MAX_CONFIGURATIONS: usize = 10_000;

/// Joint vectors to compute the tool poses of.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
#[schema(example = json!({"q": [[0.0, 0.0, 0.0, 0.0, 0.0, 0.0], [0.4, 0.6, -0.5, 0.3, 0.8, -1.2]]}))]
pub struct FkBody {
    /// Up to 10 000 joint vectors, rad, one entry per joint each.
    pub q: Vec<Vec<f64>>,
}

/// Tool poses, one per joint vector.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct FkAnswer {
    pub robot_id: String,
    /// The tool centre point's pose for each joint vector, in order.
    pub poses: Vec<PoseSpec>,
}

/// A pose to reach.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
#[schema(example = json!({
    "pose": {"position_m": [0.9294, -0.1447, -0.5594], "quaternion_wxyz": [0.0, 1.0, 0.0, 0.0]},
    "seed": [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
}))]
pub struct IkBody {
    /// The tool centre point's pose, base frame.
    pub pose: PoseSpec,
    /// A joint vector, rad, to start from and to order the solutions by (nearest first);
    /// without it they are ordered lexicographically. One finite entry per joint.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub seed: Option<Vec<f64>>,
}

/// Every distinct joint vector inside the limits that reaches the pose.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct IkAnswer {
    pub robot_id: String,
    /// The solutions, nearest the seed first (lexicographic without a seed).
    pub solutions: Vec<IkSolution>,
}

/// Forward kinematics.
///
/// The pose of the robot's tool centre point (its flange without a `tool`) for each joint
/// vector.
#[utoipa::path(
    post,
    path = "/robots/{id}/fk",
    tag = "kinematics",
    params(("id" = String, Path, description = "Robot id")),
    request_body = FkBody,
    responses(
        (status = 200, description = "The poses", body = FkAnswer),
        (status = 400, description = "The body is not JSON", body = Problem,
         content_type = "application/problem+json"),
        (status = 404, description = "No such robot", body = Problem,
         content_type = "application/problem+json"),
        (status = 422, description = "Wrong shape, wrong joint count or too many joint \
                                      vectors; `field` names it", body = Problem,
         content_type = "application/problem+json"),
        responses::JsonBody,
        responses::EveryCall
    )
)]
pub async fn fk(
    State(state): State<AppState>,
    ApiPath(id): ApiPath<String>,
    ApiJson(body): ApiJson<FkBody>,
) -> Result<Json<FkAnswer>, ApiError> {
    let ctx = RobotContext::load(&state, path_id(&id)?).await?;
    if body.q.len() > MAX_CONFIGURATIONS {
        return Err(ApiError::InvalidField {
            detail: format!(
                "q: at most {MAX_CONFIGURATIONS} joint vectors per request, got {}",
                body.q.len()
            ),
            field: "/q".to_owned(),
        });
    }
    let arm = Arm::new(&ctx.robot);
    for (i, q) in body.q.iter().enumerate() {
        arm.check_q(&FieldPath::key("q").index(i), q)
            .map_err(|e| ApiError::kinematics(&e, "", ""))?;
    }
    let configurations = body.q;
    let poses = state
        .compute("fk", move |_| {
            configurations
                .iter()
                .map(|q| arm.fk(q).map(|p| p.to_spec()))
                .collect::<Result<Vec<_>, _>>()
        })
        .await?
        .map_err(|e| ApiError::kinematics(&e, "", ""))?;
    Ok(Json(FkAnswer {
        robot_id: ctx.id.to_string(),
        poses,
    }))
}

/// Inverse kinematics.
///
/// Every distinct joint vector inside the joint limits that puts the tool centre point at the
/// pose, each with its residuals (a multi-start Levenberg-Marquardt search with Newton polish,
/// deterministic). Joints whose limits span more than a turn give one solution per whole-turn
/// variant. A pose that no joint vector inside the limits reaches is a 422 `unreachable`
/// problem whose `distance_m` and `angle_rad` say by how much the closest configuration found
/// misses it.
#[utoipa::path(
    post,
    path = "/robots/{id}/ik",
    tag = "kinematics",
    params(("id" = String, Path, description = "Robot id")),
    request_body = IkBody,
    responses(
        (status = 200, description = "The solutions", body = IkAnswer),
        (status = 400, description = "The body is not JSON", body = Problem,
         content_type = "application/problem+json"),
        (status = 404, description = "No such robot", body = Problem,
         content_type = "application/problem+json"),
        (status = 422, description = "Wrong shape, a quaternion that is not of unit norm, a \
                                      seed of the wrong length (`field` names it); the pose is \
                                      `unreachable` (`distance_m`, `angle_rad`); or the robot \
                                      has not 6 joints (`unsupported-robot`)", body = Problem,
         content_type = "application/problem+json"),
        responses::JsonBody,
        responses::EveryCall
    )
)]
pub async fn ik(
    State(state): State<AppState>,
    ApiPath(id): ApiPath<String>,
    ApiJson(body): ApiJson<IkBody>,
) -> Result<Json<IkAnswer>, ApiError> {
    let ctx = RobotContext::load(&state, path_id(&id)?).await?;
    let pose = Pose::from_spec(&body.pose, &FieldPath::key("pose"))
        .map_err(|e| ApiError::kinematics(&e, "", "/pose"))?;
    let arm = Arm::new(&ctx.robot);
    if let Some(seed) = &body.seed {
        arm.check_q(&FieldPath::key("seed"), seed)
            .map_err(|e| ApiError::kinematics(&e, "", "/pose"))?;
    }
    let seed = body.seed;
    let solutions = state
        .compute("ik", move |_| {
            arm.ik(&pose, seed.as_deref(), &IkSettings::default())
        })
        .await?
        .map_err(|e| ApiError::kinematics(&e, "", "/pose"))?;
    Ok(Json(IkAnswer {
        robot_id: ctx.id.to_string(),
        solutions,
    }))
}
