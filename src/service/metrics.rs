//! Prometheus metrics: request counts and latencies per route and status, store errors, panics.
//!
//! The `metrics` recorder is process-global, so it is installed once ([`handle`], behind a
//! `OnceLock`) however many apps a process builds (the tests build many). Routes are labelled
//! by their template (`/v1/robots/{id}`), never by the raw path, so the label set stays small;
//! requests that match no route are labelled `unmatched`.
//!
//! Metrics: `http_requests_total{method,route,status}` (counter),
//! `http_request_duration_seconds{method,route,status}` (histogram),
//! `store_errors_total{op}` (counter), `http_panics_total` (counter),
//! `jouleplan_plans_total{dynamics,outcome}` (counter: every plan request or batch task, by
//! outcome `ok`, `invalid`, `infeasible`, `no_model`, `no_known_dynamics`, `cancelled`,
//! `error`) and `jouleplan_plan_seconds{dynamics,outcome}` (histogram: the planner's own run
//! time on a worker, without queueing; outcome `ok`, `invalid`, `infeasible`, `cancelled`); the
//! job metrics are listed in [`super::runner`].

use std::sync::OnceLock;
use std::time::Instant;

use axum::extract::{MatchedPath, Request};
use axum::middleware::Next;
use axum::response::Response;
use metrics_exporter_prometheus::{Matcher, PrometheusBuilder, PrometheusHandle};

/// Latency histogram buckets, seconds.
const LATENCY_BUCKETS: &[f64] = &[
    0.000_5, 0.001, 0.002_5, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0,
];

/// Job duration buckets, seconds (training takes from milliseconds to an hour).
const JOB_BUCKETS: &[f64] = &[
    0.1, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0, 60.0, 120.0, 300.0, 600.0, 1800.0, 3600.0,
];

/// The process's Prometheus handle, installing the recorder on first use.
pub fn handle() -> PrometheusHandle {
    static HANDLE: OnceLock<PrometheusHandle> = OnceLock::new();
    HANDLE
        .get_or_init(|| {
            let builder = PrometheusBuilder::new()
                .set_buckets_for_metric(
                    Matcher::Full("http_request_duration_seconds".to_owned()),
                    LATENCY_BUCKETS,
                )
                .and_then(|b| {
                    b.set_buckets_for_metric(
                        Matcher::Full("jouleplan_plan_seconds".to_owned()),
                        LATENCY_BUCKETS,
                    )
                })
                .and_then(|b| {
                    b.set_buckets_for_metric(
                        Matcher::Full("jouleplan_job_duration_seconds".to_owned()),
                        JOB_BUCKETS,
                    )
                });
            let installed = builder.and_then(PrometheusBuilder::install_recorder);
            match installed {
                Ok(handle) => {
                    describe();
                    handle
                }
                Err(e) => {
                    // Another recorder owns the process: render an empty registry rather than fail.
                    tracing::warn!(error = %e, "metrics recorder not installed");
                    PrometheusBuilder::new().build_recorder().handle()
                }
            }
        })
        .clone()
}

fn describe() {
    metrics::describe_counter!(
        "http_requests_total",
        "HTTP requests by method, route and status"
    );
    metrics::describe_histogram!(
        "http_request_duration_seconds",
        metrics::Unit::Seconds,
        "HTTP request latency by method, route and status"
    );
    metrics::describe_counter!("store_errors_total", "Failed store calls by operation");
    metrics::describe_counter!("http_panics_total", "Handlers that panicked");
    metrics::describe_counter!(
        "jouleplan_plans_total",
        "Plan requests (and batch tasks) by dynamics and outcome"
    );
    metrics::describe_histogram!(
        "jouleplan_plan_seconds",
        metrics::Unit::Seconds,
        "Planner run time on a worker by dynamics and outcome"
    );
}

/// Counts one plan request or batch task.
pub fn plan_outcome(dynamics: &'static str, outcome: &'static str) {
    metrics::counter!("jouleplan_plans_total", "dynamics" => dynamics, "outcome" => outcome)
        .increment(1);
}

/// Records one run of the planner.
pub fn plan_seconds(dynamics: &'static str, outcome: &'static str, seconds: f64) {
    metrics::histogram!("jouleplan_plan_seconds", "dynamics" => dynamics, "outcome" => outcome)
        .record(seconds);
}

/// Middleware: counts and times every request.
pub async fn track(request: Request, next: Next) -> Response {
    let start = Instant::now();
    let route = request
        .extensions()
        .get::<MatchedPath>()
        .map_or_else(|| "unmatched".to_owned(), |p| p.as_str().to_owned());
    let method = request.method().as_str().to_owned();
    let response = next.run(request).await;
    let labels = [
        ("method", method),
        ("route", route),
        ("status", response.status().as_u16().to_string()),
    ];
    metrics::counter!("http_requests_total", &labels).increment(1);
    metrics::histogram!("http_request_duration_seconds", &labels)
        .record(start.elapsed().as_secs_f64());
    response
}

/// Counts a failed store call.
pub fn store_error(op: &'static str) {
    metrics::counter!("store_errors_total", "op" => op).increment(1);
}
