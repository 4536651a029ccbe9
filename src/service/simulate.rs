//! `POST /v1/robots/{id}/simulate`: an identification dataset from a robot's known dynamics,
//! the same experiment as `jouleplan simulate` (Fourier-series excitation inside the joint
//! limits, torques from the Newton-Euler model, optional Gaussian noise; the same seed gives the
//! same dataset).
//!
//! The answer is the dataset itself, as CSV (`text/csv`) or as the dataset JSON
//! (`application/json`), exactly what the CLI writes. Nothing is stored.

use axum::extract::State;
use axum::http::header::CONTENT_TYPE;
use axum::response::{IntoResponse, Response};
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use super::AppState;
use super::error::{ApiError, Problem, responses};
use super::extract::{ApiJson, ApiPath};
use super::resolve::RobotContext;
use super::robots::path_id;
use crate::dataset::{self, CycleConfig, DatasetError, SimulationConfig};

pub(super) fn router() -> OpenApiRouter<AppState> {
    OpenApiRouter::new().routes(routes!(simulate))
}

/// The most samples one request may ask for (about 10 MB of CSV).
pub const MAX_SIMULATED_SAMPLES: usize = 20_000;

/// How the dataset is returned.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum SimulateFormat {
    /// `{"samples": [{"t", "q", "qd", "qdd", "tau"}, ...]}` as `application/json`.
    #[default]
    Json,
    /// Header `t,q1..qN,qd1..qdN,qdd1..qdN,tau1..tauN`, one sample per line, as `text/csv`.
    Csv,
}

/// Settings of a simulated identification experiment; every field is optional.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields, default)]
#[schema(example = json!({"samples": 2000, "period_s": 0.25, "seed": 7, "format": "csv"}))]
pub struct SimulateBody {
    /// Number of samples, 10 to 20 000 (default 2000).
    pub samples: usize,
    /// Sampling period, s (default 0.25).
    pub period_s: f64,
    /// Harmonics of the excitation per joint (default 5).
    pub harmonics: usize,
    /// Standard deviation of Gaussian torque noise, N*m (default 0).
    pub noise_tau: f64,
    /// Standard deviation of Gaussian noise on the recorded positions, rad (default 0).
    pub noise_q: f64,
    /// Seed of every random choice (default 0).
    pub seed: u64,
    /// Base period of the excitation, s (joint 1's; the others in fixed ratios), whatever the
    /// record's length (default: a whole number of periods in the record).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub base_period_s: Option<f64>,
    /// Share of every position range and rating the excitation may use, in (0, 1] (default
    /// 0.9; 1 reaches each joint's limits and ratings).
    pub safety: f64,
    /// Record qd and qdd estimated from the recorded (noisy) positions (default false).
    pub estimate_derivatives: bool,
    /// With `estimate_derivatives`: half-width in samples of a Savitzky-Golay estimate (0,
    /// the default: three-point finite differences of the raw positions).
    pub derivative_window: usize,
    /// Unmodelled Stribeck friction added to every joint's torque, N*m (default 0).
    pub stribeck: f64,
    /// Velocity over which the Stribeck excess decays, rad/s (default 0.05).
    pub stribeck_velocity: f64,
    /// A production-like log instead of the Fourier excitation (default none).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub cycle: Option<SimulateCycle>,
    /// `json` (default) or `csv`.
    pub format: SimulateFormat,
}

/// A production-like log: the robot repeats a cycle of cubic moves between taught points with
/// dwells and per-visit jitter. Every field is optional.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields, default)]
pub struct SimulateCycle {
    /// Taught points (default 4).
    pub points: usize,
    /// Shortest move, s (default 1.5; moves are lengthened to respect the ratings).
    pub move_min_s: f64,
    /// Longest move, s (default 2.5).
    pub move_max_s: f64,
    /// Shortest dwell, s (default 0.2).
    pub dwell_min_s: f64,
    /// Longest dwell, s (default 1.0).
    pub dwell_max_s: f64,
    /// Per-visit jitter (standard deviation per joint), rad (default 0.03).
    pub jitter: f64,
}

impl Default for SimulateCycle {
    fn default() -> Self {
        let c = CycleConfig::default();
        Self {
            points: c.points,
            move_min_s: c.move_min,
            move_max_s: c.move_max,
            dwell_min_s: c.dwell_min,
            dwell_max_s: c.dwell_max,
            jitter: c.jitter,
        }
    }
}

impl Default for SimulateBody {
    fn default() -> Self {
        let c = SimulationConfig::default();
        Self {
            samples: c.samples,
            period_s: c.period,
            harmonics: c.harmonics,
            noise_tau: c.noise_tau,
            noise_q: c.noise_q,
            seed: c.seed,
            base_period_s: c.base_period,
            safety: c.safety,
            estimate_derivatives: c.estimate_derivatives,
            derivative_window: c.derivative_window,
            stribeck: c.stribeck,
            stribeck_velocity: c.stribeck_velocity,
            cycle: None,
            format: SimulateFormat::Json,
        }
    }
}

/// A dataset error as a problem: configuration errors name their body field.
fn dataset_error(e: DatasetError) -> ApiError {
    match e {
        DatasetError::InvalidConfig { field, .. } => {
            let name = match field {
                "period" => "period_s".to_owned(),
                "base_period" => "base_period_s".to_owned(),
                "cycle_points" => "cycle/points".to_owned(),
                "cycle_jitter" => "cycle/jitter".to_owned(),
                other if other.starts_with("cycle_") => {
                    format!("cycle/{}_s", other.trim_start_matches("cycle_"))
                }
                other => other.to_owned(),
            };
            ApiError::InvalidField {
                detail: format!("{name}: {e}"),
                field: format!("/{name}"),
            }
        }
        DatasetError::NoKnownDynamics { .. } => ApiError::NoKnownDynamics {
            detail: format!("{e}: only a robot with masses and inertias can be simulated"),
            field: None,
        },
        other => ApiError::InvalidBody {
            detail: other.to_string(),
            field: None,
        },
    }
}

/// Simulate an identification dataset.
///
/// Needs a robot with known dynamics. Returns the dataset as JSON (default) or CSV.
#[utoipa::path(
    post,
    path = "/robots/{id}/simulate",
    tag = "dynamics",
    params(("id" = String, Path, description = "Robot id")),
    request_body = SimulateBody,
    responses(
        (status = 200, description = "The dataset: CSV (`format: csv`) or the dataset JSON \
                                      (`format: json`), as text",
         content((String = "text/csv"), (Object = "application/json"))),
        (status = 400, description = "The body is not JSON", body = Problem,
         content_type = "application/problem+json"),
        (status = 404, description = "No such robot", body = Problem,
         content_type = "application/problem+json"),
        (status = 422, description = "Invalid setting (`field` names it), or the robot has no \
                                      known dynamics (`no-known-dynamics`)",
         body = Problem, content_type = "application/problem+json"),
        responses::JsonBody,
        responses::EveryCall
    )
)]
pub async fn simulate(
    State(state): State<AppState>,
    ApiPath(id): ApiPath<String>,
    ApiJson(body): ApiJson<SimulateBody>,
) -> Result<Response, ApiError> {
    let ctx = RobotContext::load(&state, path_id(&id)?).await?;
    if body.samples > MAX_SIMULATED_SAMPLES {
        return Err(ApiError::InvalidField {
            detail: format!(
                "samples: at most {MAX_SIMULATED_SAMPLES} per request, got {}",
                body.samples
            ),
            field: "/samples".to_owned(),
        });
    }
    if !ctx.robot.has_known_dynamics() {
        return Err(ApiError::NoKnownDynamics {
            detail: format!(
                "robot {} has no known dynamics (its description has no known_dynamics): only a \
                 robot with masses and inertias can be simulated",
                ctx.id
            ),
            field: None,
        });
    }
    let config = SimulationConfig {
        samples: body.samples,
        period: body.period_s,
        harmonics: body.harmonics,
        noise_tau: body.noise_tau,
        noise_q: body.noise_q,
        seed: body.seed,
        base_period: body.base_period_s,
        safety: body.safety,
        estimate_derivatives: body.estimate_derivatives,
        derivative_window: body.derivative_window,
        stribeck: body.stribeck,
        stribeck_velocity: body.stribeck_velocity,
        cycle: body.cycle.as_ref().map(|c| CycleConfig {
            points: c.points,
            move_min: c.move_min_s,
            move_max: c.move_max_s,
            dwell_min: c.dwell_min_s,
            dwell_max: c.dwell_max_s,
            jitter: c.jitter,
        }),
        ..SimulationConfig::default()
    };
    let robot = ctx.robot.clone();
    let format = body.format;
    let text = state
        .compute("simulate", move |_| {
            dataset::simulate_robot(&robot, &config).map(|data| match format {
                SimulateFormat::Csv => dataset::to_csv(&data),
                SimulateFormat::Json => dataset::to_json(&data),
            })
        })
        .await?
        .map_err(dataset_error)?;
    let content_type = match format {
        SimulateFormat::Csv => "text/csv; charset=utf-8",
        SimulateFormat::Json => "application/json",
    };
    Ok(([(CONTENT_TYPE, content_type)], text).into_response())
}
