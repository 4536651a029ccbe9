//! `jouleplan serve`: runs the HTTP service (also what `jouleplan` with no command does).
//!
//! Every flag has an environment variable (`JOULEPLAN_*`), for containers. The service stops on
//! SIGINT or SIGTERM after the requests in flight have been answered.

use std::io::IsTerminal;
use std::net::SocketAddr;
use std::path::Path;
use std::sync::Arc;
use std::time::Duration;

use clap::{Args, FromArgMatches, ValueEnum};
use tracing_subscriber::EnvFilter;

use super::CliError;
use crate::service::{self, AppConfig, AppState, ServerConfig, runner};
use crate::store::{
    DEFAULT_POOL_SIZE, PostgresOptions, PostgresStore, SqliteStore, Store, is_postgres_url,
    redact_url,
};

/// Runs the HTTP API (the default command).
#[derive(Debug, Clone, Args)]
#[command(
    after_help = "Examples:\n  jouleplan serve\n  jouleplan serve --addr 0.0.0.0:8080 --db /data/jouleplan.sqlite3 --api-key \"$KEY\" --log-format json\n\nLog verbosity: RUST_LOG (default info), e.g. RUST_LOG=jouleplan=debug,tower_http=debug."
)]
pub struct ServeArgs {
    /// Address to listen on.
    #[arg(long, env = "JOULEPLAN_ADDR", default_value = "127.0.0.1:8080")]
    pub addr: SocketAddr,
    /// The database: an SQLite file (created with its directory), `:memory:` for a throw-away
    /// store, or a PostgreSQL URL (`postgres://user:password@host:5432/database`) for several
    /// replicas sharing one database.
    #[arg(
        long,
        env = "JOULEPLAN_DB",
        default_value = "./data/jouleplan.sqlite3",
        value_name = "PATH|URL",
        hide_env_values = true
    )]
    pub db: String,
    /// Largest size of an SQLite database: bytes, or with a unit (KiB, MiB, GiB, kB, MB, GB).
    /// Beyond it writes fail as on a full disk (503 unavailable; plans are returned unstored).
    /// At least what the database already holds. No bound by default. (PostgreSQL: use the
    /// server's own limits.)
    #[arg(long, env = "JOULEPLAN_DB_MAX_SIZE", value_parser = parse_size)]
    pub db_max_size: Option<usize>,
    /// PostgreSQL only: the most database connections this process opens (at least 2); a call
    /// that finds all busy waits up to 5 s, then fails as unavailable (503).
    #[arg(long, env = "JOULEPLAN_DB_POOL_SIZE", default_value_t = DEFAULT_POOL_SIZE, value_parser = clap::value_parser!(u32).range(2..=1000))]
    pub db_pool_size: u32,
    /// Planning jobs run at once [default: number of cores].
    #[arg(long, env = "JOULEPLAN_PLAN_WORKERS", value_parser = clap::value_parser!(u16).range(1..))]
    pub plan_workers: Option<u16>,
    /// Identification (training) jobs run at once.
    #[arg(long, env = "JOULEPLAN_TRAIN_WORKERS", default_value_t = 1, value_parser = clap::value_parser!(u16).range(1..))]
    pub train_workers: u16,
    /// Further training threads at the lowest scheduling priority (Linux: `SCHED_IDLE`): they
    /// train on cores nothing else wants and give way to requests at once [default: number of
    /// cores minus --train-workers; 0 keeps training to --train-workers cores].
    #[arg(long, env = "JOULEPLAN_TRAIN_IDLE_THREADS", value_parser = clap::value_parser!(u16).range(0..=1024))]
    pub train_idle_threads: Option<u16>,
    /// Queued training jobs beyond which new ones are refused (429 with Retry-After).
    #[arg(long, env = "JOULEPLAN_MAX_QUEUED_JOBS", default_value_t = 16, value_parser = clap::value_parser!(u16).range(1..))]
    pub max_queued_jobs: u16,
    /// How long a running training job stays this replica's without a renewal: a heartbeat
    /// renews it every third; once it runs out (the replica was killed) another replica takes
    /// the job over. At least 1 s; seconds, or with a unit (ms, s, min).
    #[arg(long, env = "JOULEPLAN_JOB_LEASE", default_value = "30s", value_parser = parse_duration)]
    pub job_lease: Duration,
    /// Largest request body: bytes, or with a unit (KiB, MiB, GiB, kB, MB, GB).
    #[arg(long, env = "JOULEPLAN_BODY_LIMIT", default_value = "16MiB", value_parser = parse_size)]
    pub body_limit: usize,
    /// Longest a request may take before it is answered 503: seconds, or with a unit (ms, s, min).
    #[arg(long, env = "JOULEPLAN_REQUEST_TIMEOUT", default_value = "30s", value_parser = parse_duration)]
    pub request_timeout: Duration,
    /// Longest a request's headers may take to arrive (from their first byte; a new connection
    /// from its accept), else the connection is closed: seconds, or with a unit (ms, s, min).
    #[arg(long, env = "JOULEPLAN_HEADER_READ_TIMEOUT", default_value = "10s", value_parser = parse_duration)]
    pub header_read_timeout: Duration,
    /// Longest a keep-alive connection may wait for its next request before it is closed.
    #[arg(long, env = "JOULEPLAN_IDLE_TIMEOUT", default_value = "60s", value_parser = parse_duration)]
    pub idle_timeout: Duration,
    /// Connections served at once; beyond it new ones wait to be accepted.
    #[arg(long, env = "JOULEPLAN_MAX_CONNECTIONS", default_value_t = 1024, value_parser = clap::value_parser!(u32).range(1..=1_000_000))]
    pub max_connections: u32,
    /// An accepted API key for /v1 (repeat for several; the variable takes a comma-separated
    /// list). Without keys /v1 is open.
    #[arg(
        long = "api-key",
        env = "JOULEPLAN_API_KEYS",
        value_name = "KEY",
        value_delimiter = ',',
        hide_env_values = true
    )]
    pub api_keys: Vec<String>,
    /// Log format.
    #[arg(long, env = "JOULEPLAN_LOG_FORMAT", value_enum, default_value_t = LogFormat::Text)]
    pub log_format: LogFormat,
}

/// How logs are written to stderr.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum LogFormat {
    /// Human-readable lines.
    Text,
    /// One JSON object per line, with the request's span fields (request id) on each event.
    Json,
}

impl ServeArgs {
    /// The arguments of `jouleplan` run without a command: defaults, overridden by the
    /// `JOULEPLAN_*` environment variables.
    pub fn from_env_and_defaults() -> Result<Self, CliError> {
        let command = <Self as Args>::augment_args(clap::Command::new("serve"));
        let matches = command
            .try_get_matches_from(["serve"])
            .map_err(|e| CliError::input(e.to_string().trim()))?;
        Self::from_arg_matches(&matches).map_err(|e| CliError::input(e.to_string().trim()))
    }

    /// The connection bounds from these arguments.
    pub fn server_config(&self) -> Result<ServerConfig, CliError> {
        if self.header_read_timeout.is_zero() {
            return Err(CliError::input("--header-read-timeout must be positive"));
        }
        if self.idle_timeout.is_zero() {
            return Err(CliError::input("--idle-timeout must be positive"));
        }
        Ok(ServerConfig {
            header_read_timeout: self.header_read_timeout,
            idle_timeout: self.idle_timeout,
            max_connections: usize::try_from(self.max_connections).unwrap_or(usize::MAX),
        })
    }

    /// The app's settings from these arguments.
    pub fn app_config(&self) -> Result<AppConfig, CliError> {
        let mut api_keys = Vec::with_capacity(self.api_keys.len());
        for key in &self.api_keys {
            let key = key.trim();
            if key.is_empty() {
                return Err(CliError::input("an API key must not be empty"));
            }
            if !key.bytes().all(|b| b.is_ascii_graphic()) {
                return Err(CliError::input(
                    "an API key must be printable ASCII without spaces",
                ));
            }
            api_keys.push(key.to_owned());
        }
        if self.request_timeout.is_zero() {
            return Err(CliError::input("--request-timeout must be positive"));
        }
        if self.job_lease < runner::MIN_LEASE {
            return Err(CliError::input(format!(
                "--job-lease must be at least {} s (the heartbeat renews it every third)",
                runner::MIN_LEASE.as_secs()
            )));
        }
        let defaults = AppConfig::default();
        Ok(AppConfig {
            api_keys,
            body_limit: self.body_limit,
            request_timeout: self.request_timeout,
            plan_workers: self.plan_workers.map_or(defaults.plan_workers, usize::from),
            train_workers: usize::from(self.train_workers),
            train_idle_threads: self.train_idle_threads.map_or_else(
                || service::default_idle_threads(usize::from(self.train_workers)),
                usize::from,
            ),
            max_queued_jobs: usize::from(self.max_queued_jobs),
            job_lease: self.job_lease,
        })
    }
}

pub fn run(args: ServeArgs) -> Result<(), CliError> {
    init_logging(args.log_format);
    let config = args.app_config()?;
    let server = args.server_config()?;
    let store = open_store(&args.db, args.db_max_size, args.db_pool_size)?;
    // Jobs a previous run left running are recovered by the job runner (`AppState::new`).
    service::seed_defaults(store.as_ref()).map_err(CliError::other)?;
    tracing::info!(
        db = %redact_url(&args.db),
        api_keys = config.api_keys.len(),
        body_limit = config.body_limit,
        request_timeout_s = config.request_timeout.as_secs_f64(),
        plan_workers = config.plan_workers,
        train_workers = config.train_workers,
        train_idle_threads = config.train_idle_threads,
        max_queued_jobs = config.max_queued_jobs,
        job_lease_s = config.job_lease.as_secs_f64(),
        header_read_timeout_s = server.header_read_timeout.as_secs_f64(),
        idle_timeout_s = server.idle_timeout.as_secs_f64(),
        max_connections = server.max_connections,
        "starting"
    );
    let state = AppState::new(store, config);
    let jobs = state.jobs_handle();
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .map_err(|e| CliError::other(format!("cannot start the async runtime: {e}")))?;
    runtime.block_on(async move {
        let listener = tokio::net::TcpListener::bind(args.addr)
            .await
            .map_err(|e| CliError::other(format!("cannot listen on {}: {e}", args.addr)))?;
        let local = listener.local_addr().unwrap_or(args.addr);
        tracing::info!(addr = %local, "listening on http://{local} (docs at /docs)");
        let upkeep = service::spawn_metrics_upkeep();
        // On the signal the runner stops at once, so clients following a job (server-sent
        // events) are let go and the graceful shutdown does not wait for the job to end.
        let stopping = jobs.clone();
        let shutdown = async move {
            service::shutdown_signal().await;
            stopping.begin_shutdown();
        };
        let served = service::serve_with(listener, service::app(state), server, shutdown).await;
        upkeep.abort();
        // Running jobs stop within one iteration and go back to the queue for the next start.
        let stopped = tokio::task::spawn_blocking(move || jobs.shutdown(JOB_SHUTDOWN))
            .await
            .unwrap_or(false);
        if !stopped {
            tracing::warn!("a training job did not stop in time; it resumes at the next start");
        }
        served.map_err(|e| CliError::other(format!("the server failed: {e}")))?;
        tracing::info!("stopped");
        Ok(())
    })
}

/// How long a shutdown waits for running training jobs to stop.
const JOB_SHUTDOWN: Duration = Duration::from_secs(10);

/// The store `--db` names: PostgreSQL for a `postgres://` URL, else SQLite.
fn open_store(
    db: &str,
    max_size: Option<usize>,
    pool_size: u32,
) -> Result<Arc<dyn Store>, CliError> {
    if is_postgres_url(db) {
        if max_size.is_some() {
            return Err(CliError::input(
                "--db-max-size bounds an SQLite database only; bound a PostgreSQL database \
                 with the server's own means (quotas, a volume of its own)",
            ));
        }
        let options = PostgresOptions {
            pool_size,
            ..PostgresOptions::default()
        };
        let store = PostgresStore::open(db, &options).map_err(CliError::other)?;
        tracing::info!(pool_size, "connected to PostgreSQL");
        return Ok(Arc::new(store));
    }
    let store = if db == ":memory:" {
        SqliteStore::in_memory()
    } else {
        SqliteStore::open(Path::new(db))
    }
    .map_err(CliError::other)?;
    if let Some(max) = max_size {
        let bound = store
            .limit_size(u64::try_from(max).unwrap_or(u64::MAX))
            .map_err(CliError::other)?;
        tracing::info!(max_bytes = bound, "database size bounded");
    }
    Ok(Arc::new(store))
}

fn init_logging(format: LogFormat) {
    let filter = EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new("info"));
    let builder = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_ansi(std::io::stderr().is_terminal());
    // A second initialisation (none in practice) keeps the first subscriber.
    let _ = match format {
        LogFormat::Text => builder.try_init(),
        LogFormat::Json => builder
            .json()
            .flatten_event(true)
            .with_current_span(true)
            .with_span_list(false)
            .try_init(),
    };
}

/// Parses `16MiB`, `512kB`, `1048576`, ... into bytes.
fn parse_size(text: &str) -> Result<usize, String> {
    let text = text.trim();
    let split = text
        .find(|c: char| !c.is_ascii_digit() && c != '.')
        .unwrap_or(text.len());
    let (number, unit) = text.split_at(split);
    let number: f64 = number
        .parse()
        .map_err(|_| format!("{text:?} is not a size such as 16MiB or 1048576"))?;
    let factor = match unit.trim().to_ascii_lowercase().as_str() {
        "" | "b" => 1.0,
        "k" | "kb" => 1e3,
        "kib" => 1024.0,
        "m" | "mb" => 1e6,
        "mib" => 1024.0 * 1024.0,
        "g" | "gb" => 1e9,
        "gib" => 1024.0 * 1024.0 * 1024.0,
        other => {
            return Err(format!(
                "unknown size unit {other:?}: use KiB, MiB, GiB, kB, MB or GB"
            ));
        }
    };
    let bytes = (number * factor).round();
    if bytes < 1.0 || bytes > usize::MAX as f64 {
        return Err(format!("{text:?} is not a usable size"));
    }
    Ok(bytes as usize)
}

/// Parses `30`, `30s`, `500ms`, `2min` into a duration.
fn parse_duration(text: &str) -> Result<Duration, String> {
    let text = text.trim();
    let split = text
        .find(|c: char| !c.is_ascii_digit() && c != '.')
        .unwrap_or(text.len());
    let (number, unit) = text.split_at(split);
    let number: f64 = number
        .parse()
        .map_err(|_| format!("{text:?} is not a duration such as 30s or 500ms"))?;
    let seconds = match unit.trim() {
        "" | "s" => number,
        "ms" => number / 1e3,
        "m" | "min" => number * 60.0,
        other => return Err(format!("unknown duration unit {other:?}: use ms, s or min")),
    };
    Duration::try_from_secs_f64(seconds).map_err(|e| format!("{text:?}: {e}"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_sizes() {
        assert_eq!(parse_size("16MiB"), Ok(16 * 1024 * 1024));
        assert_eq!(parse_size("1048576"), Ok(1_048_576));
        assert_eq!(parse_size("2 kB"), Ok(2000));
        assert_eq!(parse_size("1.5KiB"), Ok(1536));
        assert!(parse_size("0").is_err());
        assert!(parse_size("ten").is_err());
        assert!(parse_size("3 parsecs").is_err());
    }

    #[test]
    fn parses_durations() {
        assert_eq!(parse_duration("30"), Ok(Duration::from_secs(30)));
        assert_eq!(parse_duration("30s"), Ok(Duration::from_secs(30)));
        assert_eq!(parse_duration("250ms"), Ok(Duration::from_millis(250)));
        assert_eq!(parse_duration("2min"), Ok(Duration::from_secs(120)));
        assert!(parse_duration("-1s").is_err());
        assert!(parse_duration("1h").is_err());
    }

    #[test]
    fn defaults_without_arguments() {
        // Only meaningful when no JOULEPLAN_* variable is set in the test's environment.
        if std::env::vars().any(|(k, _)| k.starts_with("JOULEPLAN_")) {
            return;
        }
        let args = ServeArgs::from_env_and_defaults().unwrap();
        assert_eq!(args.addr, "127.0.0.1:8080".parse().unwrap());
        assert_eq!(args.db, "./data/jouleplan.sqlite3");
        assert_eq!(args.db_pool_size, DEFAULT_POOL_SIZE);
        let config = args.app_config().unwrap();
        assert_eq!(config.body_limit, 16 * 1024 * 1024);
        assert_eq!(config.request_timeout, Duration::from_secs(30));
        assert!(config.api_keys.is_empty());
        assert_eq!(config.train_workers, 1);
        let cores = service::cores();
        assert_eq!(
            config.train_idle_threads,
            cores - 1,
            "the cores beside the one worker"
        );
        assert_eq!(config.max_queued_jobs, 16);
        assert_eq!(args.server_config().unwrap(), ServerConfig::default());
        assert_eq!(
            ServerConfig::default(),
            ServerConfig {
                header_read_timeout: Duration::from_secs(10),
                idle_timeout: Duration::from_secs(60),
                max_connections: 1024,
            }
        );
    }

    #[test]
    fn connection_bounds_come_from_flags() {
        use clap::Parser;
        #[derive(Parser)]
        struct Wrapper {
            #[command(flatten)]
            serve: ServeArgs,
        }
        let w = Wrapper::try_parse_from([
            "x",
            "--header-read-timeout",
            "500ms",
            "--idle-timeout",
            "2min",
            "--max-connections",
            "8",
        ])
        .unwrap();
        assert_eq!(
            w.serve.server_config().unwrap(),
            ServerConfig {
                header_read_timeout: Duration::from_millis(500),
                idle_timeout: Duration::from_secs(120),
                max_connections: 8,
            }
        );
        let w = Wrapper::try_parse_from(["x", "--idle-timeout", "0s"]).unwrap();
        assert!(w.serve.server_config().is_err());
        assert!(Wrapper::try_parse_from(["x", "--max-connections", "0"]).is_err());
    }

    #[test]
    fn api_keys_come_repeated_or_comma_separated() {
        use clap::Parser;
        #[derive(Parser)]
        struct Wrapper {
            #[command(flatten)]
            serve: ServeArgs,
        }
        let w = Wrapper::try_parse_from(["x", "--api-key", "a", "--api-key", "b,c"]).unwrap();
        assert_eq!(w.serve.app_config().unwrap().api_keys, ["a", "b", "c"]);
        let w = Wrapper::try_parse_from(["x", "--api-key", " "]).unwrap();
        assert!(w.serve.app_config().is_err());
    }
}
