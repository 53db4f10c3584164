//! The store: SQLite through sqlx, with the migrations of `migrations/` embedded and
//! applied at start-up.
//!
//! SQLite allows one writer at a time. The store keeps that in the open: a pool of one
//! connection for every write (so writes queue in the pool instead of failing with
//! `SQLITE_BUSY`), and a pool of readers beside it (WAL lets them read while the writer
//! writes). Every connection has foreign keys on and a busy timeout, for other processes
//! (`fesarm admin`) that write to the same file. High-rate records (telemetry, the
//! stimulation log) go through [`Store::log`], a channel into one task that writes them
//! in batches, so that a control tick never waits for the disk; the sessions' state
//! snapshots take the same queue ([`Store::save_state_blocking`]), in order, so that 300 sessions
//! saving once a second are one commit per batch instead of 300 (they saturated the one
//! write connection, and a read behind them timed out after 30 s: issue 20).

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
pub use states::{
    ArmModelSource, JobProtocol, JobStatus, ReachPhase, ReachStatus, Role, SessionStatus,
    VersionProtocol,
};
pub use time::{now_rfc3339, rfc3339_after, rfc3339_before};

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
    #[error("the store's batch writer has stopped")]
    WriterStopped,
}

/// How long a connection waits for another process's write lock.
const BUSY_TIMEOUT: Duration = Duration::from_secs(5);

#[derive(Clone)]
pub struct Store {
    pub(crate) write: SqlitePool,
    pub(crate) read: SqlitePool,
    /// Key lookups only: a telemetry read of 100,000 rows on `read` cannot hold up the
    /// authentication of every other request.
    pub(crate) auth: SqlitePool,
    log_tx: tokio::sync::mpsc::Sender<LogRecord>,
    /// Wakes the batch writer before its gathering window ends (a flush).
    flush_now: std::sync::Arc<tokio::sync::Notify>,
    /// Each session's share of the queue.
    budgets: std::sync::Arc<Budgets>,
    dropped: std::sync::Arc<Dropped>,
    failed: std::sync::Arc<std::sync::atomic::AtomicU64>,
}

/// A budgeted record's kind. Telemetry gives way to the stimulation log under overload:
/// the log is the safety record of what was sent to the patient (and of every stop),
/// telemetry only the dashboards' trace. At 300 sessions on 2 cores the writer keeps
/// about a quarter of the 18,000 rows/s offered, and both kinds were dropped alike.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RecordKind {
    Telemetry,
    Stimulation,
}

/// Records dropped, by kind (`None`: a state snapshot, which has no budget).
#[derive(Debug, Default)]
struct Dropped {
    telemetry: std::sync::atomic::AtomicU64,
    stimulation: std::sync::atomic::AtomicU64,
    snapshots: std::sync::atomic::AtomicU64,
}

impl Dropped {
    fn of(&self, kind: Option<RecordKind>) -> &std::sync::atomic::AtomicU64 {
        match kind {
            Some(RecordKind::Telemetry) => &self.telemetry,
            Some(RecordKind::Stimulation) => &self.stimulation,
            None => &self.snapshots,
        }
    }

    /// Count one; the total so far.
    fn count(&self, kind: Option<RecordKind>) -> u64 {
        self.of(kind)
            .fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        self.total()
    }

    fn total(&self) -> u64 {
        [
            None,
            Some(RecordKind::Telemetry),
            Some(RecordKind::Stimulation),
        ]
        .map(|k| self.of(k).load(std::sync::atomic::Ordering::Relaxed))
        .iter()
        .sum()
    }
}

/// Records one session may have queued for the batch writer at once (issue 21): at 30
/// updates a second a session logs about 60 rows/s, a few per gathering window, so this
/// is half a minute of backlog, and 32 sessions flooding at once are needed to fill the
/// shared queue ([`LOG_QUEUE`]). A session beyond it (a REST EMG batch of minutes of
/// signal, say) loses its own rows, not another session's.
pub const SESSION_RECORD_BUDGET: usize = 2048;

/// Of a session's budget, the places its telemetry may hold (17 s of its 30 Hz rows): the
/// rest stays free for its stimulation log ([`RecordKind`]).
pub const SESSION_TELEMETRY_BUDGET: usize = SESSION_RECORD_BUDGET / 4;

/// The records each session has queued, and what it lost since it last had none queued.
#[derive(Default)]
struct Budgets {
    queued: std::sync::Mutex<std::collections::HashMap<String, Queued>>,
}

#[derive(Default)]
struct Queued {
    taken: Taken,
    dropped: u64,
}

/// Budget places taken by one session's records in a batch.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
struct Taken {
    records: usize,
    telemetry: usize,
}

impl Taken {
    fn add(&mut self, kind: RecordKind) {
        self.records += 1;
        self.telemetry += usize::from(kind == RecordKind::Telemetry);
    }

    /// One record of `kind`.
    fn one(kind: RecordKind) -> Taken {
        let mut taken = Taken::default();
        taken.add(kind);
        taken
    }
}

impl Budgets {
    fn lock(&self) -> std::sync::MutexGuard<'_, std::collections::HashMap<String, Queued>> {
        self.queued.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Take a place for one record of `session`; false (and the drop counted and logged)
    /// if the session has used its budget, or its telemetry its share of it.
    fn take(&self, session: &str, kind: RecordKind) -> bool {
        let mut m = self.lock();
        let q = match m.get_mut(session) {
            Some(q) => q,
            None => m.entry(session.to_string()).or_default(),
        };
        if q.taken.records < SESSION_RECORD_BUDGET
            && (kind != RecordKind::Telemetry || q.taken.telemetry < SESSION_TELEMETRY_BUDGET)
        {
            q.taken.add(kind);
            return true;
        }
        q.dropped += 1;
        // The first drop of a backlog, then one line per 1000.
        if q.dropped % 1000 == 1 {
            tracing::warn!(
                session = %session,
                kind = ?kind,
                dropped = q.dropped,
                budget = SESSION_RECORD_BUDGET,
                "the session's telemetry and stimulation-log records exceed its share of the write queue: dropping its newest"
            );
        }
        false
    }

    /// Give back the places of records written (or failed); a session with none left
    /// queued is forgotten.
    fn release<'a>(&self, counts: impl IntoIterator<Item = (&'a str, Taken)>) {
        let mut m = self.lock();
        for (session, n) in counts {
            if let Some(q) = m.get_mut(session) {
                q.taken.records = q.taken.records.saturating_sub(n.records);
                q.taken.telemetry = q.taken.telemetry.saturating_sub(n.telemetry);
                if q.taken.records == 0 {
                    m.remove(session);
                }
            }
        }
    }
}

/// A high-rate record for the batch writer.
#[derive(Debug)]
pub enum LogRecord {
    Telemetry(TelemetryRow),
    Stimulation(StimulationRow),
    /// Written over the session's previous snapshot.
    State(StateRow),
    /// Answered once everything queued before it is written.
    Flush(tokio::sync::oneshot::Sender<()>),
}

impl LogRecord {
    /// The session and kind of a record that counts against a session's budget.
    fn budgeted(&self) -> Option<(&str, RecordKind)> {
        match self {
            LogRecord::Telemetry(t) => Some((&t.session_id, RecordKind::Telemetry)),
            LogRecord::Stimulation(s) => Some((&s.session_id, RecordKind::Stimulation)),
            LogRecord::State(_) | LogRecord::Flush(_) => None,
        }
    }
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
            .connect_with(options(path)?.pragma("cache_size", (-WRITE_CACHE_KIB).to_string()))
            .await?;
        MIGRATOR.run(&write).await?;
        let read = SqlitePoolOptions::new()
            .max_connections(4)
            .acquire_timeout(Duration::from_secs(30))
            .connect_with(options(path)?.read_only(true))
            .await?;
        let auth = SqlitePoolOptions::new()
            .max_connections(1)
            .acquire_timeout(Duration::from_secs(5))
            .connect_with(options(path)?.read_only(true))
            .await?;
        let (log_tx, log_rx) = tokio::sync::mpsc::channel(LOG_QUEUE);
        let dropped = std::sync::Arc::new(Dropped::default());
        let failed = std::sync::Arc::new(std::sync::atomic::AtomicU64::new(0));
        let flush_now = std::sync::Arc::new(tokio::sync::Notify::new());
        let budgets = std::sync::Arc::new(Budgets::default());
        let store = Store {
            write,
            read,
            auth,
            log_tx,
            flush_now: flush_now.clone(),
            budgets: budgets.clone(),
            dropped,
            failed: failed.clone(),
        };
        tokio::spawn(batch_writer(
            store.write.clone(),
            log_rx,
            flush_now,
            budgets,
            failed,
        ));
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

    /// Queue a high-rate record; never blocks. A record beyond its session's
    /// [`SESSION_RECORD_BUDGET`] (telemetry: [`SESSION_TELEMETRY_BUDGET`]), or a full
    /// queue (telemetry: all but [`STIMULATION_RESERVE`] places taken), drops it: counted
    /// ([`Store::dropped_records`]) and logged.
    pub fn log(&self, record: LogRecord) {
        if record
            .budgeted()
            .is_none_or(|(session, kind)| self.admit(session, kind))
        {
            self.queue(record);
        }
    }

    /// Take a place in `session`'s budget, or count the record dropped. Telemetry is also
    /// dropped while fewer than [`STIMULATION_RESERVE`] places of the queue are free.
    fn admit(&self, session: &str, kind: RecordKind) -> bool {
        let reserved =
            kind == RecordKind::Telemetry && self.log_tx.capacity() < STIMULATION_RESERVE;
        let admitted = !reserved && self.budgets.take(session, kind);
        if !admitted {
            let n = self.dropped.count(Some(kind));
            if reserved && n % 1000 == 1 {
                tracing::warn!(
                    dropped_total = n,
                    "the write queue is nearly full: telemetry dropped to keep room for the stimulation log"
                );
            }
        }
        admitted
    }

    /// Send a record whose budget place is taken; a full queue drops it.
    fn queue(&self, record: LogRecord) {
        let Err(e) = self.log_tx.try_send(record) else {
            return;
        };
        let record = e.into_inner();
        let budgeted = record.budgeted();
        let kind = budgeted.map(|(_, kind)| kind);
        let n = self.dropped.count(kind);
        if n % 1000 == 1 {
            tracing::warn!(
                dropped_total = n,
                kind = ?kind,
                "the write queue is full: a telemetry, stimulation-log or state record was dropped"
            );
        }
        if let Some((session, kind)) = budgeted {
            self.budgets.release([(session, Taken::one(kind))]);
        }
    }

    /// [`Store::log`] for a record of `session` that is built only when its budget has
    /// room: at 300 sessions on 2 cores most records are dropped, and serialising them
    /// first cost the ticks' CPU for nothing.
    pub fn log_for(&self, session: &str, kind: RecordKind, build: impl FnOnce() -> LogRecord) {
        if self.admit(session, kind) {
            let record = build();
            debug_assert_eq!(record.budgeted(), Some((session, kind)));
            self.queue(record);
        }
    }

    /// Telemetry, stimulation-log and snapshot records dropped because their session's
    /// budget or the queue was full.
    pub fn dropped_records(&self) -> u64 {
        self.dropped.total()
    }

    /// Of [`Store::dropped_records`], the stimulation log's.
    pub fn dropped_stimulation_records(&self) -> u64 {
        self.dropped
            .of(Some(RecordKind::Stimulation))
            .load(std::sync::atomic::Ordering::Relaxed)
    }

    /// Records the batch writer could not write (their batch failed; each failure is
    /// logged).
    pub fn failed_records(&self) -> u64 {
        self.failed.load(std::sync::atomic::Ordering::Relaxed)
    }

    /// Queue a session's state snapshot behind everything queued before it, waiting for
    /// room if the queue is full (this one is not dropped); from a thread outside the
    /// runtime (a session actor). [`Store::flush`] makes it durable.
    pub fn save_state_blocking(&self, row: StateRow) -> Result<(), StoreError> {
        self.log_tx
            .blocking_send(LogRecord::State(row))
            .map_err(|_| StoreError::WriterStopped)
    }

    /// Wait until every record queued so far is written (at shutdown).
    pub async fn flush(&self) {
        let (tx, rx) = tokio::sync::oneshot::channel();
        if self.log_tx.send(LogRecord::Flush(tx)).await.is_ok() {
            self.flush_now.notify_one();
            let _ = tokio::time::timeout(Duration::from_secs(2), rx).await;
        }
    }

    /// Checkpoint the WAL and close both pools.
    pub async fn close(&self) {
        let _ = sqlx::query("PRAGMA wal_checkpoint(TRUNCATE)")
            .execute(&self.write)
            .await;
        self.read.close().await;
        self.auth.close().await;
        self.write.close().await;
    }
}

const LOG_QUEUE: usize = 65_536;

/// Places of the queue that telemetry may not take: once fewer are free, only the
/// stimulation log and state snapshots are queued ([`RecordKind`]).
pub const STIMULATION_RESERVE: usize = LOG_QUEUE / 4;
const BATCH: usize = 16_384;
/// How long the batch writer gathers records before it commits them (unless a flush
/// asks sooner). Telemetry and the stimulation log are indexed by session, so every
/// commit dirties a leaf page per streaming session whatever its size: committing what
/// was queued as soon as it was made SQLite a quarter of the server's CPU at 100
/// streaming sessions (`perf`, issue 20).
const GATHER: Duration = Duration::from_millis(100);
/// The write connection's page cache (KiB, as `PRAGMA cache_size` takes it negated):
/// the leaf pages that 300 sessions append to stay in memory between commits.
const WRITE_CACHE_KIB: i64 = 16 * 1024;

async fn batch_writer(
    pool: SqlitePool,
    mut rx: tokio::sync::mpsc::Receiver<LogRecord>,
    flush_now: std::sync::Arc<tokio::sync::Notify>,
    budgets: std::sync::Arc<Budgets>,
    failed: std::sync::Arc<std::sync::atomic::AtomicU64>,
) {
    let mut batch = Vec::with_capacity(BATCH);
    while let Some(first) = rx.recv().await {
        batch.push(first);
        if !matches!(batch[0], LogRecord::Flush(_)) {
            tokio::select! {
                _ = tokio::time::sleep(GATHER) => {}
                _ = flush_now.notified() => {}
            }
        }
        // Gather what else is queued, up to a batch, then write it in one transaction.
        while batch.len() < BATCH {
            match rx.try_recv() {
                Ok(r) => batch.push(r),
                Err(_) => break,
            }
        }
        let records = batch
            .iter()
            .filter(|r| !matches!(r, LogRecord::Flush(_)))
            .count() as u64;
        let mut per_session = std::collections::HashMap::<String, Taken>::new();
        for (s, kind) in batch.iter().filter_map(LogRecord::budgeted) {
            match per_session.get_mut(s) {
                Some(n) => n.add(kind),
                None => {
                    per_session.insert(s.to_string(), Taken::one(kind));
                }
            }
        }
        let result = write_batch(&pool, &mut batch).await;
        // Written or failed, these records no longer wait in the queue.
        budgets.release(per_session.iter().map(|(s, n)| (s.as_str(), *n)));
        if let Err(e) = result {
            tracing::error!(error = %e, records, "writing a batch of telemetry, stimulation log and session states failed");
            failed.fetch_add(records, std::sync::atomic::Ordering::Relaxed);
        }
        batch.clear();
    }
}

/// Rows per INSERT: one statement for many rows costs the writer a fraction of one per
/// row (300 streaming sessions log 18,000 rows/s); 8 parameters a row stays far below
/// SQLite's 32,766 per statement.
const ROWS_PER_INSERT: usize = 256;

async fn write_batch(pool: &SqlitePool, batch: &mut Vec<LogRecord>) -> Result<(), sqlx::Error> {
    let (mut telemetry, mut stimulation, mut flushes) = (Vec::new(), Vec::new(), Vec::new());
    // The last snapshot of each session in the batch is the one that counts.
    let mut states = std::collections::HashMap::new();
    for r in batch.drain(..) {
        match r {
            LogRecord::Telemetry(t) => telemetry.push(t),
            LogRecord::Stimulation(s) => stimulation.push(s),
            LogRecord::State(s) => {
                states.insert(s.session_id.clone(), s);
            }
            LogRecord::Flush(done) => flushes.push(done),
        }
    }
    let mut tx = pool.begin().await?;
    for rows in telemetry.chunks(ROWS_PER_INSERT) {
        let mut q = sqlx::QueryBuilder::<sqlx::Sqlite>::new(
            "INSERT OR REPLACE INTO telemetry (session_id, update_index, t_s, wrist_json, \
             wrist_error_m, voluntary_share, u_json, latency_us) ",
        );
        q.push_values(rows, |mut b, t| {
            b.push_bind(&t.session_id)
                .push_bind(t.update_index as i64)
                .push_bind(t.t_s)
                .push_bind(serde_json::to_string(&t.wrist_m).unwrap_or_default())
                .push_bind(t.wrist_error_m)
                .push_bind(t.voluntary_share)
                .push_bind(serde_json::to_string(&t.u).unwrap_or_default())
                .push_bind(t.latency_us as i64);
        });
        q.build().execute(&mut *tx).await?;
    }
    let logged_at = now_rfc3339();
    for rows in stimulation.chunks(ROWS_PER_INSERT) {
        let mut q = sqlx::QueryBuilder::<sqlx::Sqlite>::new(
            "INSERT INTO stimulation_log (session_id, t_s, reason, commands_json, logged_at) ",
        );
        q.push_values(rows, |mut b, s| {
            b.push_bind(&s.session_id)
                .push_bind(s.t_s)
                .push_bind(&s.reason)
                .push_bind(&s.commands_json)
                .push_bind(&logged_at);
        });
        q.build().execute(&mut *tx).await?;
    }
    for s in states.values() {
        sqlx::query("UPDATE sessions SET state_json = ?, counters_json = ? WHERE id = ?")
            .bind(&s.state_json)
            .bind(&s.counters_json)
            .bind(&s.session_id)
            .execute(&mut *tx)
            .await?;
    }
    tx.commit().await?;
    for f in flushes {
        let _ = f.send(());
    }
    Ok(())
}
