//! Fresh databases for tests.

use sqlx::Executor;
use sqlx::any::AnyPoolOptions;

/// Name of the variable that points tests at a PostgreSQL server they may create databases on.
pub const POSTGRES_URL_VAR: &str = "AUTORECON_TEST_POSTGRES_URL";

/// Creates an empty database on the server named by `AUTORECON_TEST_POSTGRES_URL` and returns
/// its URL. Panics when the variable is unset: a test that needs PostgreSQL never passes
/// without it (`scripts/test.sh` starts a server, or leaves these tests out with
/// `--without postgres`).
pub async fn fresh_postgres_url(test: &str) -> String {
    let Ok(base) = std::env::var(POSTGRES_URL_VAR) else {
        panic!(
            "{test} needs PostgreSQL and {POSTGRES_URL_VAR} is not set: run the tests with \
             scripts/test.sh, which starts a throwaway server, or point the variable at one \
             (postgres://USER@HOST:PORT/DATABASE)"
        );
    };
    sqlx::any::install_default_drivers();
    let name = format!("autorecon_test_{}", uuid::Uuid::new_v4().simple());
    let pool = AnyPoolOptions::new()
        .max_connections(1)
        .connect(&base)
        .await
        .unwrap_or_else(|e| panic!("cannot connect to {base}: {e}"));
    let create = format!("CREATE DATABASE {name}");
    pool.execute(sqlx::AssertSqlSafe(create))
        .await
        .unwrap_or_else(|e| panic!("cannot create database {name}: {e}"));
    pool.close().await;
    let (prefix, _) = base
        .rsplit_once('/')
        .unwrap_or_else(|| panic!("{POSTGRES_URL_VAR} must end with /DATABASE"));
    format!("{prefix}/{name}")
}

/// A SQLite database file inside `dir`.
pub fn sqlite_url(dir: &std::path::Path) -> String {
    format!("sqlite://{}", dir.join("autorecon.db").display())
}
