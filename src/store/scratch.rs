//! Throw-away PostgreSQL databases: tests (and tools) that need a database of their own.
//!
//! [`ScratchDatabase::create`] connects to a server's maintenance database, creates a database
//! under a fresh unique name and gives its URL; dropping the [`ScratchDatabase`] drops the
//! database again (`WITH (FORCE)`, so connections still open do not keep it), also when the
//! test that made it panics. Only a killed process leaves one behind; their names start with
//! [`PREFIX`].
//!
//! The test suites take the server from [`TEST_SERVER_VAR`] (default [`DEFAULT_TEST_SERVER`],
//! the project machines' and CI's local server). A server that does not answer fails the
//! PostgreSQL tests loudly; setting the variable to `skip` is the explicit way to run without
//! one.

use std::sync::atomic::{AtomicU64, Ordering};

use postgres::{Client, NoTls};

use super::postgres::redact_url;

/// The environment variable naming the PostgreSQL server the tests use.
pub const TEST_SERVER_VAR: &str = "JOULEPLAN_TEST_POSTGRES";

/// The server the tests use when [`TEST_SERVER_VAR`] is not set.
pub const DEFAULT_TEST_SERVER: &str = "postgres://postgres@127.0.0.1:5432/postgres";

/// The start of every scratch database's name.
pub const PREFIX: &str = "jouleplan_scratch_";

/// The URL of the tests' PostgreSQL server (its maintenance database), or `None` when
/// [`TEST_SERVER_VAR`] is `skip`.
pub fn test_server() -> Option<String> {
    match std::env::var(TEST_SERVER_VAR) {
        Ok(v) if v.trim().eq_ignore_ascii_case("skip") => None,
        Ok(v) if !v.trim().is_empty() => Some(v.trim().to_owned()),
        _ => Some(DEFAULT_TEST_SERVER.to_owned()),
    }
}

/// A database created for one user and dropped with it; see the module documentation.
#[derive(Debug)]
pub struct ScratchDatabase {
    admin_url: String,
    name: String,
    url: String,
}

impl ScratchDatabase {
    /// Creates a uniquely named empty database on the server of `admin_url` (a URL of a
    /// database there, such as `postgres`, as a user allowed to create databases).
    pub fn create(admin_url: &str) -> Result<Self, String> {
        static COUNTER: AtomicU64 = AtomicU64::new(0);
        let name = format!(
            "{PREFIX}{}_{}_{}",
            std::process::id(),
            COUNTER.fetch_add(1, Ordering::Relaxed),
            super::new_id("x").rsplit('_').next().unwrap_or("0")
        );
        let url = with_database(admin_url, &name)
            .ok_or_else(|| format!("not a postgres:// URL: {}", redact_url(admin_url)))?;
        let admin = admin_url.to_owned();
        let created = name.clone();
        // A thread of its own: the blocking client must not run inside an async test.
        off_runtime(move || {
            let mut client = Client::connect(&admin, NoTls).map_err(|e| {
                format!(
                    "no PostgreSQL server answers at {} ({e}); start one, point {TEST_SERVER_VAR} \
                     at one, or set {TEST_SERVER_VAR}=skip to leave the PostgreSQL tests out",
                    redact_url(&admin)
                )
            })?;
            client
                .batch_execute(&format!("CREATE DATABASE \"{created}\""))
                .map_err(|e| format!("cannot create database {created}: {e}"))
        })?;
        Ok(Self {
            admin_url: admin_url.to_owned(),
            name,
            url,
        })
    }

    /// The database's name.
    pub fn name(&self) -> &str {
        &self.name
    }

    /// A URL of the database (the admin URL with its database replaced).
    pub fn url(&self) -> &str {
        &self.url
    }
}

impl Drop for ScratchDatabase {
    fn drop(&mut self) {
        let admin = self.admin_url.clone();
        let name = self.name.clone();
        let dropped = off_runtime(move || {
            let mut client = Client::connect(&admin, NoTls).map_err(|e| e.to_string())?;
            client
                .batch_execute(&format!("DROP DATABASE IF EXISTS \"{name}\" WITH (FORCE)"))
                .map_err(|e| e.to_string())
        });
        if let Err(e) = dropped {
            eprintln!("cannot drop the scratch database {}: {e}", self.name);
        }
    }
}

/// Runs `f` on a new plain thread (no tokio context) and waits for it.
fn off_runtime<T: Send + 'static>(
    f: impl FnOnce() -> Result<T, String> + Send + 'static,
) -> Result<T, String> {
    std::thread::spawn(f)
        .join()
        .unwrap_or_else(|_| Err("the database thread panicked".to_owned()))
}

/// `url` with its database replaced by `database`: the path of a `postgres://` URL, or a
/// `dbname=` appended to a `key=value` string.
fn with_database(url: &str, database: &str) -> Option<String> {
    let Some(scheme_end) = url.find("://") else {
        return url
            .contains('=')
            .then(|| format!("{url} dbname={database}"));
    };
    let rest = &url[scheme_end + 3..];
    let query = rest.find('?').map_or("", |q| &rest[q..]);
    let before_query = &rest[..rest.len() - query.len()];
    let authority = before_query.split('/').next().unwrap_or(before_query);
    Some(format!(
        "{}{authority}/{database}{query}",
        &url[..scheme_end + 3]
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn replaces_the_database_of_a_url() {
        assert_eq!(
            with_database("postgres://u@h:5432/postgres", "x").as_deref(),
            Some("postgres://u@h:5432/x")
        );
        assert_eq!(
            with_database("postgresql://u:p@h/db?sslmode=disable", "x").as_deref(),
            Some("postgresql://u:p@h/x?sslmode=disable")
        );
        assert_eq!(
            with_database("postgres://h", "x").as_deref(),
            Some("postgres://h/x")
        );
        assert_eq!(
            with_database("host=h user=u", "x").as_deref(),
            Some("host=h user=u dbname=x")
        );
        assert_eq!(with_database("nonsense", "x"), None);
    }

    #[test]
    fn redacts_passwords() {
        assert_eq!(
            redact_url("postgres://u:secret@h:5432/db"),
            "postgres://u:***@h:5432/db"
        );
        assert_eq!(redact_url("postgres://u@h/db"), "postgres://u@h/db");
        assert_eq!(redact_url("postgres://h/db?x=y@z"), "postgres://h/db?x=y@z");
    }
}
