//! The store: SQLite through sqlx, with the migrations of `migrations/` embedded and
//! applied at start-up.
//!
//! SQLite allows one writer at a time. The store keeps that in the open: a pool of one
//! connection for every write (so writes queue in the pool instead of failing with
//! `SQLITE_BUSY`), and a pool of readers beside it (WAL lets them read while the writer
//! writes). Every connection has foreign keys on and a busy timeout, for other processes
//! (`fesarm admin`) that write to the same file. High-rate records (telemetry, the
//! stimulation log) go through [`Store::log`], a channel into one task that writes them
//! in batches, so that a control tick never waits for the disk.

pub mod records;
pub mod states;
mod time;

use sqlx::sqlite::{
    SqliteConnectOptions, SqliteJournalMode, SqlitePool, SqlitePoolOptions, SqliteSynchronous,
};
use std::path::Path;
use std::str::FromStr;
use std::time::Duration;

pub use records::*;
pub use states::{JobStatus, ReachStatus, Role, SessionStatus};
pub use time::now_rfc3339;

/// The migrations of `migrations/`, compiled in.
pub static MIGRATOR: sqlx::migrate::Migrator = sqlx::migrate!("./migrations");

#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    #[error("database: {0}")]
    Db(#[from] sqlx::Error),
    #[error("migrations: {0}")]
    Migrate(#[from] sqlx::migrate::MigrateError),
    #[error("stored JSON of `{what}` is invalid: {reason}")]
    Corrupt { what: String, reason: String },
}

/// How long a connection waits for another process's write lock.
const BUSY_TIMEOUT: Duration = Duration::from_secs(5);

#[derive(Clone)]
pub struct Store {
    pub(crate) write: SqlitePool,
    pub(crate) read: SqlitePool,
    log_tx: tokio::sync::mpsc::Sender<LogRecord>,
    dropped: std::sync::Arc<std::sync::atomic::AtomicU64>,
}

/// A high-rate record for the batch writer.
#[derive(Debug)]
pub enum LogRecord {
    Telemetry(TelemetryRow),
    Stimulation(StimulationRow),
    /// Answered once everything queued before it is written.
    Flush(tokio::sync::oneshot::Sender<()>),
}

fn options(path: &Path) -> Result<SqliteConnectOptions, StoreError> {
    let url = format!("sqlite://{}", path.display());
    Ok(SqliteConnectOptions::from_str(&url)?
        .create_if_missing(true)
        .journal_mode(SqliteJournalMode::Wal)
        .synchronous(SqliteSynchronous::Normal)
        .foreign_keys(true)
        .busy_timeout(BUSY_TIMEOUT))
}

impl Store {
    /// Open (creating if needed) the database at `path` and apply the migrations.
    pub async fn open(path: &Path) -> Result<Store, StoreError> {
        let write = SqlitePoolOptions::new()
            .max_connections(1)
            .acquire_timeout(Duration::from_secs(30))
            .connect_with(options(path)?)
            .await?;
        MIGRATOR.run(&write).await?;
        let read = SqlitePoolOptions::new()
            .max_connections(4)
            .acquire_timeout(Duration::from_secs(30))
            .connect_with(options(path)?.read_only(true))
            .await?;
        let (log_tx, log_rx) = tokio::sync::mpsc::channel(LOG_QUEUE);
        let dropped = std::sync::Arc::new(std::sync::atomic::AtomicU64::new(0));
        let store = Store {
            write,
            read,
            log_tx,
            dropped,
        };
        tokio::spawn(batch_writer(store.write.clone(), log_rx));
        Ok(store)
    }

    /// Whether the store answers and every migration is applied (`/readyz`).
    pub async fn ready(&self) -> Result<(), StoreError> {
        let applied: i64 =
            sqlx::query_scalar("SELECT COUNT(*) FROM _sqlx_migrations WHERE success = 1")
                .fetch_one(&self.read)
                .await?;
        let known = MIGRATOR.iter().count() as i64;
        if applied < known {
            return Err(StoreError::Corrupt {
                what: "_sqlx_migrations".into(),
                reason: format!("{applied} of {known} migrations applied"),
            });
        }
        Ok(())
    }

    /// `PRAGMA integrity_check`: "ok" or the problems found.
    pub async fn integrity_check(&self) -> Result<String, StoreError> {
        let rows: Vec<String> = sqlx::query_scalar("PRAGMA integrity_check")
            .fetch_all(&self.write)
            .await?;
        Ok(rows.join("; "))
    }

    /// Queue a high-rate record; never blocks. A full queue drops the record and counts it.
    pub fn log(&self, record: LogRecord) {
        if self.log_tx.try_send(record).is_err() {
            self.dropped
                .fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        }
    }

    /// Records dropped because the batch writer fell behind.
    pub fn dropped_records(&self) -> u64 {
        self.dropped.load(std::sync::atomic::Ordering::Relaxed)
    }

    /// Wait until every record queued so far is written (at shutdown).
    pub async fn flush(&self) {
        let (tx, rx) = tokio::sync::oneshot::channel();
        if self.log_tx.send(LogRecord::Flush(tx)).await.is_ok() {
            let _ = tokio::time::timeout(Duration::from_secs(2), rx).await;
        }
    }

    /// Checkpoint the WAL and close both pools.
    pub async fn close(&self) {
        let _ = sqlx::query("PRAGMA wal_checkpoint(TRUNCATE)")
            .execute(&self.write)
            .await;
        self.read.close().await;
        self.write.close().await;
    }
}

const LOG_QUEUE: usize = 65_536;
const BATCH: usize = 2_000;

async fn batch_writer(pool: SqlitePool, mut rx: tokio::sync::mpsc::Receiver<LogRecord>) {
    let mut batch = Vec::with_capacity(BATCH);
    while let Some(first) = rx.recv().await {
        batch.push(first);
        // Gather what else is queued, up to a batch, then write it in one transaction.
        while batch.len() < BATCH {
            match rx.try_recv() {
                Ok(r) => batch.push(r),
                Err(_) => break,
            }
        }
        if let Err(e) = write_batch(&pool, &mut batch).await {
            tracing::error!(error = %e, "writing telemetry and stimulation log failed");
        }
        batch.clear();
    }
}

async fn write_batch(pool: &SqlitePool, batch: &mut Vec<LogRecord>) -> Result<(), sqlx::Error> {
    let mut flushes = Vec::new();
    let mut tx = pool.begin().await?;
    for r in batch.drain(..) {
        match r {
            LogRecord::Telemetry(t) => {
                sqlx::query(
                    "INSERT OR REPLACE INTO telemetry (session_id, update_index, t_s, wrist_json, \
                     wrist_error_m, voluntary_share, u_json, latency_us) VALUES (?,?,?,?,?,?,?,?)",
                )
                .bind(&t.session_id)
                .bind(t.update_index as i64)
                .bind(t.t_s)
                .bind(serde_json::to_string(&t.wrist_m).unwrap_or_default())
                .bind(t.wrist_error_m)
                .bind(t.voluntary_share)
                .bind(serde_json::to_string(&t.u).unwrap_or_default())
                .bind(t.latency_us as i64)
                .execute(&mut *tx)
                .await?;
            }
            LogRecord::Stimulation(s) => {
                sqlx::query(
                    "INSERT INTO stimulation_log (session_id, t_s, reason, commands_json, logged_at) \
                     VALUES (?,?,?,?,?)",
                )
                .bind(&s.session_id)
                .bind(s.t_s)
                .bind(&s.reason)
                .bind(&s.commands_json)
                .bind(now_rfc3339())
                .execute(&mut *tx)
                .await?;
            }
            LogRecord::Flush(done) => flushes.push(done),
        }
    }
    tx.commit().await?;
    for f in flushes {
        let _ = f.send(());
    }
    Ok(())
}
