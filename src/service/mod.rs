//! The HTTP service: a thin axum layer over the numeric core and the [`store`](crate::store).
//!
//! [`app`] builds the whole router from an [`AppState`], so tests drive it with
//! `tower::ServiceExt::oneshot` and no socket; [`serve`] runs it on a listener until a shutdown
//! signal, letting in-flight requests finish, with a header-read timeout, an idle keep-alive
//! timeout and a bound on concurrent connections ([`server`]). Routes are declared with `#[utoipa::path]` and
//! registered through utoipa-axum's `OpenApiRouter`, so [`openapi`] (served at `/openapi.json`,
//! checked into `openapi/openapi.json`) always matches the router.
//!
//! Around every route, outermost first: a request id (`x-request-id`, generated unless the
//! client sent one, echoed back), a tracing span carrying it, metrics, rewriting of any plain
//! error into problem details, panic catching (500 problem), the request timeout, and the body
//! size limit. Every path under `/v1`, routed or not, checks API keys first when configured ([`auth`]).
//!
//! Handlers stay small: parse (the core validates), call the store through
//! [`AppState::store`] (on the blocking pool), run CPU-heavy work (planning, prediction,
//! kinematics, simulation) through [`AppState::compute`], map errors to [`ApiError`].
//!
//! `compute` runs the work with `spawn_blocking` behind a semaphore of `--plan-workers`
//! permits: at most that many CPU-heavy calls run at once, later ones wait in FIFO order (the
//! semaphore is fair) while the async threads keep answering cheap requests. Each call runs
//! inside a rayon pool of its own permit (`ComputePools`), where its parallel parts run. A
//! request that is dropped while its work runs (client gone, request timeout) raises the
//! work's cancel flag, which the planner checks every iteration, so abandoned plans stop early
//! and free their permit.
//!
//! Training runs in the background: [`AppState`] owns the [`JobRunner`], whose workers train
//! on their own threads ([`runner`]); the handlers of [`datasets`] and [`jobs`] only queue,
//! show and cancel jobs.

pub mod auth;
pub mod cache;
pub mod contract;
pub mod cycles;
pub mod error;
pub mod extract;
pub mod kinematics;
pub mod metrics;
pub mod models;
mod ops;
pub mod plans;
pub mod predict;
pub mod resolve;
pub mod robots;
pub mod runner;
mod seed;
pub mod server;
pub mod simulate;

pub mod datasets;
pub mod jobs;

#[cfg(test)]
mod tests;

use std::future::Future;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use axum::Router;
use axum::extract::DefaultBodyLimit;
use axum::http::StatusCode;
use axum::http::header::HeaderName;
use axum::middleware;
use metrics_exporter_prometheus::PrometheusHandle;
use tokio::net::TcpListener;
use tower::ServiceBuilder;
use tower_http::catch_panic::CatchPanicLayer;
use tower_http::limit::RequestBodyLimitLayer;
use tower_http::request_id::{MakeRequestUuid, PropagateRequestIdLayer, SetRequestIdLayer};
use tower_http::timeout::TimeoutLayer;
use tower_http::trace::{DefaultOnFailure, DefaultOnResponse, TraceLayer};
use tracing::Level;
use utoipa::OpenApi;
use utoipa::openapi::security::{HttpAuthScheme, HttpBuilder, SecurityScheme};
use utoipa_axum::router::OpenApiRouter;
use utoipa_swagger_ui::{Config as SwaggerConfig, SwaggerUi};

use crate::identify::model::ModelDocument;
use crate::service::runner::{JobRunner, RunnerConfig};
use crate::store::{RobotId, Store, StoreError};
use cache::ModelCache;
pub use error::{ApiError, PROBLEM_JSON, Problem};
pub use seed::{REFERENCE_MODEL, REFERENCE_ROBOT_ID, seed_defaults};
pub use server::{ServerConfig, serve as serve_with};

/// Settings of the app itself (the listener and database are the caller's business).
#[derive(Debug, Clone, PartialEq)]
pub struct AppConfig {
    /// Accepted bearer tokens for `/v1`; empty means no authentication.
    pub api_keys: Vec<String>,
    /// Largest request body, bytes.
    pub body_limit: usize,
    /// Longest a request may take before it is answered 503.
    pub request_timeout: Duration,
    /// CPU-heavy requests (plans, predictions, simulations) run at once; see the module
    /// documentation.
    pub plan_workers: usize,
    /// Identification (training) jobs run at once, each on a rayon pool of this many threads;
    /// 0 runs none by itself (tests drive the runner with `JobRunner::run_pending`).
    pub train_workers: usize,
    /// Further training threads at the lowest scheduling priority, which train only on cores
    /// nothing else wants (see [`runner::RunnerConfig::idle_threads`]).
    pub train_idle_threads: usize,
    /// Queued training jobs beyond which new ones are refused (429 with `Retry-After`).
    pub max_queued_jobs: usize,
    /// The lease of a running training job (see [`runner::RunnerConfig::lease`]).
    pub job_lease: Duration,
}

/// The cores this process may use (1 if unknown): the default of `plan_workers`.
pub fn cores() -> usize {
    std::thread::available_parallelism().map_or(1, |n| n.get())
}

/// The default number of idle-priority training threads: the cores left beside
/// `train_workers`.
pub fn default_idle_threads(train_workers: usize) -> usize {
    cores().saturating_sub(train_workers)
}

/// The default body limit: 16 MiB, room for dataset uploads.
pub const DEFAULT_BODY_LIMIT: usize = 16 * 1024 * 1024;
/// The default request timeout.
pub const DEFAULT_REQUEST_TIMEOUT: Duration = Duration::from_secs(30);

impl Default for AppConfig {
    fn default() -> Self {
        Self {
            api_keys: Vec::new(),
            body_limit: DEFAULT_BODY_LIMIT,
            request_timeout: DEFAULT_REQUEST_TIMEOUT,
            plan_workers: cores(),
            train_workers: 1,
            train_idle_threads: default_idle_threads(1),
            max_queued_jobs: crate::service::runner::DEFAULT_MAX_QUEUED,
            job_lease: crate::service::runner::DEFAULT_LEASE,
        }
    }
}

/// What every handler shares: the store, the configuration, the metrics handle, the parsed
/// model cache, the permits for CPU-heavy work and the training-job runner.
#[derive(Clone)]
pub struct AppState {
    store: Arc<dyn Store>,
    config: Arc<AppConfig>,
    metrics: PrometheusHandle,
    models: Arc<ModelCache>,
    compute: Arc<tokio::sync::Semaphore>,
    pools: Arc<ComputePools>,
    jobs: Arc<JobRunner>,
    store_health: Arc<StoreHealth>,
}

/// The thread pools of the compute permits, one per permit in use (built on first need, kept
/// for the next call).
///
/// A call runs inside a pool of its own, so its parallel parts (rayon) share threads with no
/// other call's: on one shared pool a thread waiting for a part of its own plan takes up any
/// queued work, another request's whole plan included, and answers only when that is done too
/// (measured: the p99 of plans with 4 connections grew by about 60 % on one pool). A call alone
/// still has every core, and its joins are a pool thread's (cheap), not a hand-over from the
/// blocking thread.
struct ComputePools {
    idle: std::sync::Mutex<Vec<rayon::ThreadPool>>,
    /// Threads per pool: the global pool's (the cores, or `RAYON_NUM_THREADS`).
    threads: usize,
}

impl ComputePools {
    fn new() -> Self {
        Self {
            idle: std::sync::Mutex::new(Vec::new()),
            threads: rayon::current_num_threads(),
        }
    }

    /// Runs `f` inside an idle pool (a new one if none is idle; on the global pool if no
    /// thread can be started). The caller holds a compute permit, so there are never more
    /// pools than permits.
    fn run<T: Send>(&self, f: impl FnOnce() -> T + Send) -> T {
        let idle = self.idle.lock().unwrap_or_else(|e| e.into_inner()).pop();
        let pool = idle.or_else(|| {
            rayon::ThreadPoolBuilder::new()
                .num_threads(self.threads)
                .thread_name(|i| format!("jouleplan-compute-{i}"))
                .build()
                .map_err(|e| tracing::warn!("no compute pool ({e}): running on the global one"))
                .ok()
        });
        let Some(pool) = pool else {
            return f();
        };
        let out = pool.install(f);
        self.idle
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .push(pool);
        out
    }
}

/// How long after a store call failed as unavailable (disk full, read-only, failing) `/readyz`
/// still reports the store as not writable: a write that needs more room than the readiness
/// probe's one-row update can fail while the probe succeeds.
pub const STORE_FAILURE_WINDOW: Duration = Duration::from_secs(30);

/// The last store call that failed as unavailable, for `/readyz`.
#[derive(Debug, Default)]
pub struct StoreHealth {
    last_failure: std::sync::Mutex<Option<(std::time::Instant, String)>>,
}

impl StoreHealth {
    fn record(&self, cause: &str) {
        let mut last = self.last_failure.lock().unwrap_or_else(|e| e.into_inner());
        *last = Some((std::time::Instant::now(), cause.to_owned()));
    }

    /// The cause of an unavailable failure within `window`, and how long ago it was.
    pub fn recent_failure(&self, window: Duration) -> Option<(Duration, String)> {
        let last = self.last_failure.lock().unwrap_or_else(|e| e.into_inner());
        last.as_ref()
            .map(|(at, cause)| (at.elapsed(), cause.clone()))
            .filter(|(ago, _)| *ago <= window)
    }
}

/// Raises a cancel flag when dropped: held by a request while its blocking work runs.
struct CancelOnDrop(Arc<AtomicBool>);

impl Drop for CancelOnDrop {
    fn drop(&mut self) {
        self.0.store(true, Ordering::Relaxed);
    }
}

impl AppState {
    /// The state over `store`; starts the job runner, which first recovers the jobs a previous
    /// process left running (see [`runner`]).
    pub fn new(store: Arc<dyn Store>, config: AppConfig) -> Self {
        let workers = config.plan_workers.max(1);
        let metrics = metrics::handle();
        let jobs = Arc::new(JobRunner::start(
            store.clone(),
            RunnerConfig {
                workers: config.train_workers,
                idle_threads: config.train_idle_threads,
                max_queued: config.max_queued_jobs,
                lease: config.job_lease,
                ..RunnerConfig::default()
            },
        ));
        Self {
            store,
            config: Arc::new(config),
            metrics,
            models: Arc::new(ModelCache::default()),
            compute: Arc::new(tokio::sync::Semaphore::new(workers)),
            pools: Arc::new(ComputePools::new()),
            jobs,
            store_health: Arc::new(StoreHealth::default()),
        }
    }

    /// The training-job runner.
    pub fn jobs(&self) -> &JobRunner {
        &self.jobs
    }

    /// The training-job runner, for blocking threads.
    pub fn jobs_handle(&self) -> Arc<JobRunner> {
        self.jobs.clone()
    }

    /// The parsed-model cache.
    pub fn models(&self) -> &ModelCache {
        &self.models
    }

    /// Runs CPU-heavy work on the blocking pool once one of the `plan_workers` permits is free,
    /// inside the request's tracing span and a compute pool of its own (`ComputePools`). `f`
    /// gets a cancel flag that is raised if the request is dropped before the work ends. A
    /// panic in `f` is a 500.
    pub async fn compute<T, F>(&self, what: &'static str, f: F) -> Result<T, ApiError>
    where
        T: Send + 'static,
        F: FnOnce(&AtomicBool) -> T + Send + 'static,
    {
        let permit = self
            .compute
            .clone()
            .acquire_owned()
            .await
            .map_err(|_| ApiError::Unavailable("the service is shutting down".to_owned()))?;
        let cancel = Arc::new(AtomicBool::new(false));
        let _guard = CancelOnDrop(cancel.clone());
        let span = tracing::Span::current();
        let pools = self.pools.clone();
        let joined = tokio::task::spawn_blocking(move || {
            // The permit is held until the work ends, even if the request is gone.
            let _permit = permit;
            span.in_scope(|| pools.run(|| f(&cancel)))
        })
        .await;
        joined.map_err(|e| ApiError::Internal(format!("{what} did not finish: {e}")))
    }

    /// The parsed document of one model version, from the cache or the store (`None` if there
    /// is no such model). A stored document this build cannot read is a 409 `no-model`.
    pub async fn model_document(
        &self,
        robot: &RobotId,
        version: i64,
    ) -> Result<Option<Arc<ModelDocument>>, ApiError> {
        if let Some(document) = self.models.get(robot, version) {
            return Ok(Some(document));
        }
        let generation = self.models.generation();
        let rid = robot.clone();
        let Some(record) = self
            .store("get_model", move |s| s.get_model(&rid, version))
            .await?
        else {
            return Ok(None);
        };
        let parsed = self
            .compute("parse_model", move |_| {
                ModelDocument::from_json(&record.document)
            })
            .await?;
        let document = Arc::new(parsed.map_err(|e| {
            ApiError::NoModel(format!(
                "model version {version} of robot {robot} cannot be read by this build ({e}): \
                 import or train it again"
            ))
        })?);
        self.models
            .insert(robot, version, document.clone(), generation);
        Ok(Some(document))
    }

    pub fn config(&self) -> &AppConfig {
        &self.config
    }

    /// What the store's recent failures say about it.
    pub fn store_health(&self) -> &StoreHealth {
        &self.store_health
    }

    /// The store itself, for code that is already on a blocking thread.
    pub fn store_handle(&self) -> Arc<dyn Store> {
        self.store.clone()
    }

    /// Runs a store call on the blocking pool, inside the request's tracing span; `op` names
    /// it in logs and the `store_errors_total` metric.
    pub async fn store<T, F>(&self, op: &'static str, f: F) -> Result<T, ApiError>
    where
        T: Send + 'static,
        F: FnOnce(&dyn Store) -> Result<T, StoreError> + Send + 'static,
    {
        let store = self.store.clone();
        let span = tracing::Span::current();
        let joined = tokio::task::spawn_blocking(move || span.in_scope(|| f(store.as_ref()))).await;
        match joined {
            Ok(Ok(value)) => Ok(value),
            Ok(Err(e)) => {
                match &e {
                    StoreError::Backend(cause) => {
                        metrics::store_error(op);
                        tracing::error!(op, %cause, "store call failed");
                    }
                    StoreError::Unavailable(cause) => {
                        metrics::store_error(op);
                        self.store_health.record(cause);
                        tracing::warn!(op, %cause, "store unavailable");
                    }
                    StoreError::NotFound { .. } | StoreError::Conflict(_) => {}
                }
                Err(e.into())
            }
            Err(join) => {
                metrics::store_error(op);
                Err(ApiError::Internal(format!(
                    "store call {op} did not finish: {join}"
                )))
            }
        }
    }
}

/// The API description shared by the served document and the router.
#[derive(OpenApi)]
#[openapi(
    info(
        title = "jouleplan",
        description = "Energy-optimal point-to-point trajectories for robots with unknown \
                       dynamics. JSON in SI units (m, rad, kg, s, N*m). Errors are RFC 9457 \
                       problem details (`application/problem+json`). When the server is \
                       configured with API keys, every `/v1` call needs \
                       `Authorization: Bearer <key>`."
    ),
    modifiers(&BearerAuth),
    components(schemas(Problem)),
    tags(
        (name = "robots", description = "Robot descriptions"),
        (name = "models", description = "Identified dynamics models: import, export, activate"),
        (name = "plans", description = "Energy-optimal point-to-point trajectories"),
        (name = "cycles", description = "Energy-optimal work cycles: waypoints, takt, fly-by points, payloads"),
        (name = "dynamics", description = "Torque prediction and simulated datasets"),
        (name = "kinematics", description = "Tool poses: forward and inverse kinematics"),
        (name = "datasets", description = "Logged samples: upload, download, train on them"),
        (name = "jobs", description = "Background training jobs: progress, live events, cancel"),
        (name = "ops", description = "Health, readiness and metrics")
    )
)]
struct ApiDoc;

/// Adds the bearer-token security scheme referenced by the `/v1` operations.
struct BearerAuth;

impl utoipa::Modify for BearerAuth {
    fn modify(&self, openapi: &mut utoipa::openapi::OpenApi) {
        let components = openapi.components.get_or_insert_with(Default::default);
        components.add_security_scheme(
            "api_key",
            SecurityScheme::Http(
                HttpBuilder::new()
                    .scheme(HttpAuthScheme::Bearer)
                    .description(Some(
                        "An API key from the server's `--api-key` / `JOULEPLAN_API_KEYS` \
                         (required only when the server has keys configured)",
                    ))
                    .build(),
            ),
        );
    }
}

/// The routes with their OpenAPI description (the API-key check is a layer of [`app`]).
fn routes() -> OpenApiRouter<AppState> {
    let v1 = robots::router()
        .merge(models::router())
        .merge(plans::router())
        .merge(cycles::router())
        .merge(predict::router())
        .merge(kinematics::router())
        .merge(simulate::router())
        .merge(datasets::router())
        .merge(jobs::router());
    OpenApiRouter::with_openapi(ApiDoc::openapi())
        .nest("/v1", v1)
        .merge(ops::router())
}

/// The OpenAPI 3.1 document of the service.
pub fn openapi() -> utoipa::openapi::OpenApi {
    let mut api = routes().into_openapi();
    let _ = contract::finish(&mut api);
    api
}

/// The OpenAPI document as the pretty JSON text that `openapi/openapi.json` holds.
pub fn openapi_json() -> String {
    let mut text = openapi()
        .to_pretty_json()
        .unwrap_or_else(|e| format!("{{\"error\": \"{e}\"}}"));
    text.push('\n');
    text
}

/// The whole service as a router.
pub fn app(state: AppState) -> Router {
    let (router, mut api) = routes().split_for_parts();
    let _ = contract::finish(&mut api);
    let mut document = api
        .to_pretty_json()
        .unwrap_or_else(|e| format!("{{\"error\": \"{e}\"}}"));
    document.push('\n');
    let router = router
        .route("/openapi.json", axum::routing::get(ops::openapi_document))
        .layer(axum::Extension(ops::OpenApiDocument(document.into())))
        .merge(SwaggerUi::new("/docs").config(SwaggerConfig::from("/openapi.json")))
        // Every path under /v1, routed or not, is authenticated first: unknown routes cannot
        // be probed without a key.
        .layer(middleware::from_fn_with_state(
            state.clone(),
            auth::require_api_key_under_v1,
        ));
    with_middleware(router, state.config()).with_state(state)
}

/// The longest client `x-request-id` kept (printable ASCII only); any other is replaced by a
/// generated one, so that a client cannot make the service repeat a large header in every
/// response and log line.
pub const MAX_REQUEST_ID_LEN: usize = 64;

/// Drops a client `x-request-id` that is empty, too long, repeated or not printable ASCII (the
/// next layer then generates one).
async fn sanitize_request_id(mut request: axum::extract::Request) -> axum::extract::Request {
    let headers = request.headers();
    let mut ids = headers.get_all("x-request-id").iter();
    let keep = match (ids.next(), ids.next()) {
        (None, _) => true,
        (Some(v), None) => {
            let b = v.as_bytes();
            !b.is_empty() && b.len() <= MAX_REQUEST_ID_LEN && b.iter().all(u8::is_ascii_graphic)
        }
        (Some(_), Some(_)) => false,
    };
    if !keep {
        request.headers_mut().remove("x-request-id");
    }
    request
}

/// The layers around every route (see the module documentation).
pub(crate) fn with_middleware<S>(router: Router<S>, config: &AppConfig) -> Router<S>
where
    S: Clone + Send + Sync + 'static,
{
    let x_request_id = HeaderName::from_static("x-request-id");
    let context = error::PlainErrorContext {
        body_limit: config.body_limit,
        timeout_secs: config.request_timeout.as_secs_f64(),
    };
    let layers = ServiceBuilder::new()
        .layer(middleware::map_request(sanitize_request_id))
        .layer(SetRequestIdLayer::new(
            x_request_id.clone(),
            MakeRequestUuid,
        ))
        .layer(
            TraceLayer::new_for_http()
                .make_span_with(|request: &axum::http::Request<_>| {
                    let request_id = request
                        .headers()
                        .get("x-request-id")
                        .and_then(|v| v.to_str().ok())
                        .unwrap_or("-");
                    tracing::info_span!(
                        "request",
                        method = %request.method(),
                        path = %request.uri().path(),
                        request_id = %request_id,
                    )
                })
                .on_response(DefaultOnResponse::new().level(Level::INFO))
                .on_failure(DefaultOnFailure::new().level(Level::ERROR)),
        )
        .layer(PropagateRequestIdLayer::new(x_request_id))
        .layer(middleware::from_fn(metrics::track))
        .layer(middleware::from_fn(move |request, next| {
            error::problem_for_plain_errors(context, request, next)
        }))
        .layer(CatchPanicLayer::custom(error::panic_response))
        .layer(TimeoutLayer::with_status_code(
            StatusCode::SERVICE_UNAVAILABLE,
            config.request_timeout,
        ))
        .layer(RequestBodyLimitLayer::new(config.body_limit))
        .layer(DefaultBodyLimit::max(config.body_limit))
        .layer(axum::Extension(extract::BodyLimit(config.body_limit)));
    router.layer(layers)
}

/// Serves `app` on `listener` with the default connection bounds ([`ServerConfig`]) until
/// `shutdown` resolves; in-flight requests then finish. [`serve_with`] takes the bounds.
pub async fn serve(
    listener: TcpListener,
    app: Router,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> std::io::Result<()> {
    server::serve(listener, app, ServerConfig::default(), shutdown).await
}

/// Resolves on SIGINT (Ctrl-C) or SIGTERM.
pub async fn shutdown_signal() {
    let ctrl_c = async {
        if let Err(e) = tokio::signal::ctrl_c().await {
            tracing::error!(error = %e, "cannot listen for Ctrl-C");
            std::future::pending::<()>().await;
        }
    };
    #[cfg(unix)]
    let terminate = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut signal) => {
                signal.recv().await;
            }
            Err(e) => {
                tracing::error!(error = %e, "cannot listen for SIGTERM");
                std::future::pending::<()>().await;
            }
        }
    };
    #[cfg(not(unix))]
    let terminate = std::future::pending::<()>();
    tokio::select! {
        () = ctrl_c => {}
        () = terminate => {}
    }
    tracing::info!("shutting down: finishing in-flight requests");
}

/// Keeps the metrics histograms drained between scrapes (call once per process that serves).
pub fn spawn_metrics_upkeep() -> tokio::task::JoinHandle<()> {
    let handle = metrics::handle();
    tokio::spawn(async move {
        let mut tick = tokio::time::interval(Duration::from_secs(5));
        loop {
            tick.tick().await;
            handle.run_upkeep();
        }
    })
}
