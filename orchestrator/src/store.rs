//! The episode store: episodes, their commands and their event stream in a database, camera
//! frames as PNG files beside it. Embedded by default: SQLite in one data dir (WAL, so concurrent
//! episodes never block or corrupt each other), owned by one process. Shared with
//! `--database postgres://…`: PostgreSQL, where several servers and `pi0 worker`s take episodes
//! from one queue. Both go through `sqlx`'s `Any` driver with one set of queries; the schema is
//! `orchestrator/migrations/{sqlite,postgres}/`, the same migrations in each engine's types.
//!
//! Every write is its own committed transaction, so a killed process loses nothing that was
//! finished. SQLite: on open, episodes left `running` or `queued` by a dead server become
//! `interrupted`, and the data dir's `pi0.lock` (flock) refuses a second process. PostgreSQL:
//! each running episode carries its worker and a heartbeat, and one whose heartbeat stops is
//! requeued (or marked `interrupted` after [`MAX_ATTEMPTS`]) by whichever process sweeps next.

use std::path::{Path, PathBuf};

use serde::Serialize;
use sqlx::any::{AnyPoolOptions, AnyRow};
use sqlx::{AnyPool, Executor, Row};

use crate::episode::{CommandLog, EpisodeConfig, EpisodeReport, Event};

#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    #[error("database {db}: {source}")]
    Db {
        db: String,
        #[source]
        source: sqlx::Error,
    },
    #[error("migrating {db}: {source}")]
    Migrate {
        db: String,
        #[source]
        source: sqlx::migrate::MigrateError,
    },
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("no episode with id {0:?}")]
    NotFound(String),
    #[error(
        "{dir} is in use by {holder}: one server per data dir (stop that one, or pass another \
         --data-dir)"
    )]
    Locked { dir: PathBuf, holder: String },
    #[error(
        "--database {0:?}: give a postgres://USER@HOST/DB URL (the embedded SQLite store is \
         --data-dir's)"
    )]
    Url(String),
}

pub type Result<T> = std::result::Result<T, StoreError>;

/// Where an episode is in its life, as stored.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum EpisodeStatus {
    Queued,
    Running,
    Finished,
    Stopped,
    Failed,
    /// Its server stopped or died while it was queued or running.
    Interrupted,
}

impl EpisodeStatus {
    pub const ALL: [EpisodeStatus; 6] = [
        EpisodeStatus::Queued,
        EpisodeStatus::Running,
        EpisodeStatus::Finished,
        EpisodeStatus::Stopped,
        EpisodeStatus::Failed,
        EpisodeStatus::Interrupted,
    ];

    pub fn as_str(self) -> &'static str {
        match self {
            EpisodeStatus::Queued => "queued",
            EpisodeStatus::Running => "running",
            EpisodeStatus::Finished => "finished",
            EpisodeStatus::Stopped => "stopped",
            EpisodeStatus::Failed => "failed",
            EpisodeStatus::Interrupted => "interrupted",
        }
    }
}

impl std::str::FromStr for EpisodeStatus {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<EpisodeStatus, String> {
        EpisodeStatus::ALL
            .into_iter()
            .find(|st| st.as_str() == s)
            .ok_or_else(|| {
                let all: Vec<&str> = EpisodeStatus::ALL.iter().map(|s| s.as_str()).collect();
                format!("unknown status {s:?}: use one of {}", all.join(", "))
            })
    }
}

impl std::fmt::Display for EpisodeStatus {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// An episode as listed and fetched.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct EpisodeRow {
    pub id: String,
    pub task: String,
    pub condition: String,
    pub seed: i64,
    pub policy: String,
    pub status: String,
    pub score: Option<f64>,
    pub language_following: Option<f64>,
    pub error: Option<String>,
    pub created_at: String,
    pub started_at: Option<String>,
    pub finished_at: Option<String>,
    /// The process that runs or ran it (`host:pid:tag`).
    pub worker: Option<String>,
    /// Times a worker has taken it (more than 1: a worker died with it and it was requeued).
    pub attempts: i64,
}

#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct StoredEvent {
    pub seq: i64,
    pub tick: i64,
    pub kind: String,
    pub body: serde_json::Value,
}

/// Filters for listing episodes; `None` matches anything.
#[derive(Debug, Clone, Default)]
pub struct EpisodeFilter {
    pub status: Option<EpisodeStatus>,
    pub task: Option<String>,
    pub condition: Option<String>,
    pub limit: i64,
    pub offset: i64,
}

/// An episode for the queue: what any worker needs to run it.
#[derive(Debug, Clone)]
pub struct QueuedEpisode<'a> {
    pub config: &'a EpisodeConfig,
    /// Specs as their `FromStr` reads them (`crate::policies`, `crate::planners`).
    pub policy: String,
    pub planner: Option<String>,
    pub progress: Option<String>,
    /// Only this worker may take it.
    pub pinned_to: Option<String>,
}

/// An episode a worker has taken from the queue.
#[derive(Debug, Clone)]
pub struct Claimed {
    pub id: String,
    pub config_json: String,
    pub policy: String,
    pub planner: Option<String>,
    pub progress: Option<String>,
    pub attempts: i64,
}

/// A process attached to the queue.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct WorkerRow {
    pub id: String,
    pub host: String,
    pub slots: i64,
    pub started_at: String,
    pub heartbeat_at: String,
}

/// What a sweep for dead workers did.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Swept {
    /// Back in the queue, its events cleared, for another worker to run from the start.
    pub requeued: Vec<String>,
    /// Taken [`MAX_ATTEMPTS`] times by workers that died: `interrupted`.
    pub interrupted: Vec<String>,
}

/// Times an episode is taken by workers that die with it before it counts as `interrupted`.
pub const MAX_ATTEMPTS: i64 = 3;

/// Why an episode found unfinished when a store is opened is `interrupted`.
pub const PROCESS_DIED: &str =
    "process died: the server running it ended without storing its end (killed or crashed)";

/// The SQL that differs between the two engines.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Engine {
    Sqlite,
    Postgres,
}

impl Engine {
    /// The database's clock as ISO-8601 UTC text with milliseconds: every timestamp (and every
    /// heartbeat comparison) uses the database's clock, never a worker's.
    fn now(self) -> &'static str {
        match self {
            Engine::Sqlite => "strftime('%Y-%m-%dT%H:%M:%fZ', 'now')",
            Engine::Postgres => {
                "to_char(clock_timestamp() AT TIME ZONE 'UTC', 'YYYY-MM-DD\"T\"HH24:MI:SS.MS\"Z\"')"
            }
        }
    }

    /// That clock `param` (a bound float) seconds ago.
    fn ago(self, param: &str) -> String {
        match self {
            Engine::Sqlite => {
                format!("strftime('%Y-%m-%dT%H:%M:%fZ', 'now', '-' || {param} || ' seconds')")
            }
            Engine::Postgres => format!(
                "to_char((clock_timestamp() - make_interval(secs => {param})) AT TIME ZONE 'UTC', \
                 'YYYY-MM-DD\"T\"HH24:MI:SS.MS\"Z\"')"
            ),
        }
    }

    /// Row locks that let concurrent workers take different rows. SQLite has one writer at a
    /// time, so its single-statement claim is already exclusive.
    fn skip_locked(self) -> &'static str {
        match self {
            Engine::Sqlite => "",
            Engine::Postgres => "FOR UPDATE SKIP LOCKED",
        }
    }

    fn sql(self, template: &str) -> String {
        template.replace("{now}", self.now())
    }
}

#[derive(Clone)]
pub struct Store {
    pool: AnyPool,
    engine: Engine,
    /// The database, as errors name it (a path, or a URL without its password).
    db: String,
    frames_dir: PathBuf,
    /// This process, as the `worker` of the episodes it runs.
    owner: String,
    /// Released when the last clone of the store is dropped (SQLite only).
    _lock: Option<std::sync::Arc<DirLock>>,
}

/// An exclusive `flock` on `pi0.lock` in a data dir, which holds the holder's description.
/// The kernel drops it with the process, so a killed server leaves no stale lock.
struct DirLock(#[allow(dead_code)] std::fs::File);

impl DirLock {
    fn take(dir: &Path) -> Result<DirLock> {
        use std::io::{Read, Seek, Write};
        use std::os::fd::AsRawFd;
        let path = dir.join("pi0.lock");
        let io = |source| StoreError::Io {
            path: path.clone(),
            source,
        };
        let mut file = std::fs::OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .open(&path)
            .map_err(io)?;
        // SAFETY: flock on a descriptor this function owns.
        if unsafe { libc::flock(file.as_raw_fd(), libc::LOCK_EX | libc::LOCK_NB) } != 0 {
            let err = std::io::Error::last_os_error();
            if err.kind() != std::io::ErrorKind::WouldBlock {
                return Err(io(err));
            }
            let mut holder = String::new();
            let _ = file.read_to_string(&mut holder);
            let holder = holder.trim();
            return Err(StoreError::Locked {
                dir: dir.to_path_buf(),
                holder: if holder.is_empty() {
                    "another process".into()
                } else {
                    holder.to_string()
                },
            });
        }
        let me = std::env::args().take(2).collect::<Vec<_>>().join(" ");
        file.set_len(0).map_err(io)?;
        file.rewind().map_err(io)?;
        writeln!(file, "process {} ({me})", std::process::id()).map_err(io)?;
        Ok(DirLock(file))
    }
}

impl Store {
    /// Opens (creating if needed) the embedded store in `data_dir`: `pi0.sqlite` and `frames/`.
    pub async fn open(data_dir: &Path) -> Result<Store> {
        create_dir(data_dir)?;
        let lock = DirLock::take(data_dir)?;
        let db_path = data_dir.join("pi0.sqlite");
        let db = db_path.display().to_string();
        let pool = connect(
            &format!("sqlite://{}?mode=rwc", db_path.display()),
            &db,
            Engine::Sqlite,
        )
        .await?;
        sqlx::migrate!("./migrations/sqlite")
            .run(&pool)
            .await
            .map_err(|source| StoreError::Migrate {
                db: db.clone(),
                source,
            })?;
        let store = Store {
            pool,
            engine: Engine::Sqlite,
            db,
            frames_dir: data_dir.join("frames"),
            owner: worker_id(),
            _lock: Some(std::sync::Arc::new(lock)),
        };
        store.mark_interrupted().await?;
        Ok(store)
    }

    /// Connects to a shared PostgreSQL store (migrating it if needed); camera frames go under
    /// `data_dir/frames`. Episodes other processes run are left alone: a dead one's are found
    /// by [`Store::sweep`].
    pub async fn connect(url: &str, data_dir: &Path) -> Result<Store> {
        if !(url.starts_with("postgres://") || url.starts_with("postgresql://")) {
            return Err(StoreError::Url(redact(url)));
        }
        create_dir(data_dir)?;
        let db = redact(url);
        let pool = connect(url, &db, Engine::Postgres).await?;
        sqlx::migrate!("./migrations/postgres")
            .run(&pool)
            .await
            .map_err(|source| StoreError::Migrate {
                db: db.clone(),
                source,
            })?;
        Ok(Store {
            pool,
            engine: Engine::Postgres,
            db,
            frames_dir: data_dir.join("frames"),
            owner: worker_id(),
            _lock: None,
        })
    }

    /// `--database URL` if given, else the embedded store in `data_dir`.
    pub async fn open_either(database: Option<&str>, data_dir: &Path) -> Result<Store> {
        match database {
            Some(url) => Store::connect(url, data_dir).await,
            None => Store::open(data_dir).await,
        }
    }

    /// Whether other processes share this store (and its queue).
    pub fn shared(&self) -> bool {
        self.engine == Engine::Postgres
    }

    /// The database, as messages name it (a path, or a URL without its password).
    pub fn name(&self) -> &str {
        &self.db
    }

    /// This process, as recorded in the `worker` of the episodes it runs.
    pub fn owner(&self) -> &str {
        &self.owner
    }

    fn db(&self, source: sqlx::Error) -> StoreError {
        StoreError::Db {
            db: self.db.clone(),
            source,
        }
    }

    fn sql(&self, template: &str) -> String {
        self.engine.sql(template)
    }

    /// An episode this process gives up waiting for, unless it has ended meanwhile (its own end,
    /// with its report, is the better record). Returns whether it was still unfinished.
    pub async fn interrupt(&self, id: &str, why: &str) -> Result<bool> {
        let r = sqlx::query(&self.sql(
            "UPDATE episodes SET status = 'interrupted', error = $1, finished_at = {now}
             WHERE id = $2 AND status IN ('running', 'queued') AND (worker IS NULL OR worker = $3)",
        ))
        .bind(why)
        .bind(id)
        .bind(&self.owner)
        .execute(&self.pool)
        .await
        .map_err(|e| self.db(e))?;
        Ok(r.rows_affected() > 0)
    }

    /// Episodes a previous server left unfinished (SQLite: the store's one owner is gone).
    async fn mark_interrupted(&self) -> Result<u64> {
        let r = sqlx::query(&self.sql(
            "UPDATE episodes SET status = 'interrupted', error = $1, finished_at = {now}
             WHERE status IN ('running', 'queued')",
        ))
        .bind(PROCESS_DIED)
        .execute(&self.pool)
        .await
        .map_err(|e| self.db(e))?;
        Ok(r.rows_affected())
    }

    /// A new `queued` episode that this process will run itself.
    pub async fn create_episode(&self, id: &str, cfg: &EpisodeConfig, policy: &str) -> Result<()> {
        self.enqueue(
            id,
            &QueuedEpisode {
                config: cfg,
                policy: policy.to_string(),
                planner: None,
                progress: None,
                pinned_to: None,
            },
        )
        .await
    }

    /// A new `queued` episode, for whichever worker claims it first.
    pub async fn enqueue(&self, id: &str, q: &QueuedEpisode<'_>) -> Result<()> {
        let cfg = q.config;
        sqlx::query(&self.sql(
            "INSERT INTO episodes (id, task, condition, seed, policy, status, config_json, planner,
             progress, pinned_to, created_at)
             VALUES ($1, $2, $3, $4, $5, 'queued', $6, $7, $8, $9, {now})",
        ))
        .bind(id)
        .bind(&cfg.task)
        .bind(cfg.condition.name())
        .bind(cfg.seed as i64)
        .bind(&q.policy)
        .bind(serde_json::to_string(cfg).expect("config serializes"))
        .bind(q.planner.as_deref())
        .bind(q.progress.as_deref())
        .bind(q.pinned_to.as_deref())
        .execute(&self.pool)
        .await
        .map_err(|e| self.db(e))?;
        Ok(())
    }

    /// Marks an episode this process runs itself as started.
    pub async fn set_running(&self, id: &str) -> Result<()> {
        let r = sqlx::query(&self.sql(
            "UPDATE episodes SET status = 'running', worker = $1, started_at = {now},
             heartbeat_at = {now}, attempts = attempts + 1 WHERE id = $2",
        ))
        .bind(&self.owner)
        .bind(id)
        .execute(&self.pool)
        .await
        .map_err(|e| self.db(e))?;
        if r.rows_affected() == 0 {
            return Err(StoreError::NotFound(id.to_string()));
        }
        Ok(())
    }

    /// Takes the oldest queued episode this process may run (unpinned, or pinned to it), marking
    /// it `running` under this process. Concurrent claimers never take the same episode.
    pub async fn claim(&self) -> Result<Option<Claimed>> {
        let sql = self.sql(&format!(
            "UPDATE episodes SET status = 'running', worker = $1, started_at = {{now}},
             heartbeat_at = {{now}}, attempts = attempts + 1
             WHERE status = 'queued' AND id = (
                 SELECT id FROM episodes WHERE status = 'queued'
                 AND (pinned_to IS NULL OR pinned_to = $1)
                 ORDER BY created_at, id LIMIT 1 {})
             RETURNING id, config_json, policy, planner, progress, attempts",
            self.engine.skip_locked()
        ));
        let row = sqlx::query(&sql)
            .bind(&self.owner)
            .fetch_optional(&self.pool)
            .await
            .map_err(|e| self.db(e))?;
        Ok(row.map(|r| Claimed {
            id: r.get("id"),
            config_json: r.get("config_json"),
            policy: r.get("policy"),
            planner: r.get("planner"),
            progress: r.get("progress"),
            attempts: r.get("attempts"),
        }))
    }

    /// Tells the store that this process is still running episode `id`. Returns whether it
    /// should stop: a stop was asked for, or the episode is no longer this process's (a sweep
    /// judged it dead and requeued it, or it has ended).
    pub async fn heartbeat(&self, id: &str) -> Result<bool> {
        let row = sqlx::query(&self.sql(
            "UPDATE episodes SET heartbeat_at = {now}
             WHERE id = $1 AND worker = $2 AND status = 'running' RETURNING stop_requested",
        ))
        .bind(id)
        .bind(&self.owner)
        .fetch_optional(&self.pool)
        .await
        .map_err(|e| self.db(e))?;
        Ok(row.is_none_or(|r| r.get::<i64, _>("stop_requested") != 0))
    }

    /// Asks an episode to stop, wherever it runs: a queued one is `stopped` at once, a running
    /// one is told by its next heartbeat. Returns its status afterwards.
    pub async fn request_stop(&self, id: &str) -> Result<String> {
        let mut tx = self.pool.begin().await.map_err(|e| self.db(e))?;
        sqlx::query(&self.sql(
            "UPDATE episodes SET status = 'stopped', finished_at = {now},
             error = 'stopped while queued' WHERE id = $1 AND status = 'queued'",
        ))
        .bind(id)
        .execute(&mut *tx)
        .await
        .map_err(|e| self.db(e))?;
        sqlx::query("UPDATE episodes SET stop_requested = 1 WHERE id = $1 AND status = 'running'")
            .bind(id)
            .execute(&mut *tx)
            .await
            .map_err(|e| self.db(e))?;
        let status: Option<String> =
            sqlx::query_scalar("SELECT status FROM episodes WHERE id = $1")
                .bind(id)
                .fetch_optional(&mut *tx)
                .await
                .map_err(|e| self.db(e))?;
        tx.commit().await.map_err(|e| self.db(e))?;
        status.ok_or_else(|| StoreError::NotFound(id.to_string()))
    }

    /// Finds episodes whose worker has not sent a heartbeat for `timeout_s`: each goes back to
    /// the queue with its events cleared (an episode is a function of its seed, so it reruns
    /// from the start), or becomes `interrupted` once workers have died with it
    /// [`MAX_ATTEMPTS`] times. Workers attached but silent as long are forgotten.
    pub async fn sweep(&self, timeout_s: f64) -> Result<Swept> {
        let mut tx = self.pool.begin().await.map_err(|e| self.db(e))?;
        let stale = format!(
            "SELECT id, attempts, worker, heartbeat_at FROM episodes
             WHERE status = 'running' AND heartbeat_at < {} ORDER BY id {}",
            self.engine.ago("$1"),
            self.engine.skip_locked()
        );
        let rows = sqlx::query(&stale)
            .bind(timeout_s)
            .fetch_all(&mut *tx)
            .await
            .map_err(|e| self.db(e))?;
        let mut swept = Swept::default();
        for r in rows {
            let id: String = r.get("id");
            let attempts: i64 = r.get("attempts");
            let worker: Option<String> = r.get("worker");
            let last: Option<String> = r.get("heartbeat_at");
            if attempts < MAX_ATTEMPTS {
                requeue(&mut tx, &id).await.map_err(|e| self.db(e))?;
                swept.requeued.push(id);
            } else {
                let why = format!(
                    "worker died: {} stopped sending heartbeats (last {}), and this episode has \
                     been taken {attempts} times",
                    worker.as_deref().unwrap_or("its worker"),
                    last.as_deref().unwrap_or("never"),
                );
                sqlx::query(&self.sql(
                    "UPDATE episodes SET status = 'interrupted', error = $1, finished_at = {now}
                     WHERE id = $2",
                ))
                .bind(why)
                .bind(&id)
                .execute(&mut *tx)
                .await
                .map_err(|e| self.db(e))?;
                swept.interrupted.push(id);
            }
        }
        sqlx::query(&format!(
            "DELETE FROM workers WHERE heartbeat_at < {}",
            self.engine.ago("$1")
        ))
        .bind(timeout_s)
        .execute(&mut *tx)
        .await
        .map_err(|e| self.db(e))?;
        // A person's episode waits for the one server it is pinned to; with that gone, nobody
        // will take it.
        let orphans = sqlx::query(&self.sql(
            "UPDATE episodes SET status = 'interrupted', finished_at = {now},
             error = 'the server it was submitted to (' || pinned_to || ') is gone'
             WHERE status = 'queued' AND pinned_to IS NOT NULL
             AND pinned_to NOT IN (SELECT id FROM workers) RETURNING id",
        ))
        .fetch_all(&mut *tx)
        .await
        .map_err(|e| self.db(e))?;
        swept
            .interrupted
            .extend(orphans.iter().map(|r| r.get::<String, _>("id")));
        tx.commit().await.map_err(|e| self.db(e))?;
        Ok(swept)
    }

    /// Puts the episodes this process runs back in the queue, from the start, for other
    /// workers (a worker told to quit now rather than finish them). Returns their ids.
    pub async fn release(&self) -> Result<Vec<String>> {
        let mut tx = self.pool.begin().await.map_err(|e| self.db(e))?;
        let ids: Vec<String> = sqlx::query_scalar(&format!(
            "SELECT id FROM episodes WHERE status = 'running' AND worker = $1 ORDER BY id {}",
            self.engine.skip_locked()
        ))
        .bind(&self.owner)
        .fetch_all(&mut *tx)
        .await
        .map_err(|e| self.db(e))?;
        for id in &ids {
            requeue(&mut tx, id).await.map_err(|e| self.db(e))?;
        }
        tx.commit().await.map_err(|e| self.db(e))?;
        Ok(ids)
    }

    /// Records that this process is attached to the queue with `slots` runners (call it every
    /// few seconds; it doubles as the process's heartbeat).
    pub async fn attach(&self, slots: usize) -> Result<()> {
        sqlx::query(&self.sql(
            "INSERT INTO workers (id, host, slots, started_at, heartbeat_at)
             VALUES ($1, $2, $3, {now}, {now})
             ON CONFLICT (id) DO UPDATE SET heartbeat_at = {now}, slots = $3",
        ))
        .bind(&self.owner)
        .bind(host_name())
        .bind(slots as i64)
        .execute(&self.pool)
        .await
        .map_err(|e| self.db(e))?;
        Ok(())
    }

    /// This process leaves the queue.
    pub async fn detach(&self) -> Result<()> {
        sqlx::query("DELETE FROM workers WHERE id = $1")
            .bind(&self.owner)
            .execute(&self.pool)
            .await
            .map_err(|e| self.db(e))?;
        Ok(())
    }

    /// Processes attached to the queue that sent a heartbeat within `timeout_s`.
    pub async fn workers(&self, timeout_s: f64) -> Result<Vec<WorkerRow>> {
        let rows = sqlx::query(&format!(
            "SELECT id, host, slots, started_at, heartbeat_at FROM workers
             WHERE heartbeat_at >= {} ORDER BY id",
            self.engine.ago("$1")
        ))
        .bind(timeout_s)
        .fetch_all(&self.pool)
        .await
        .map_err(|e| self.db(e))?;
        Ok(rows
            .iter()
            .map(|r| WorkerRow {
                id: r.get("id"),
                host: r.get("host"),
                slots: r.get("slots"),
                started_at: r.get("started_at"),
                heartbeat_at: r.get("heartbeat_at"),
            })
            .collect())
    }

    /// Episodes waiting for a worker.
    pub async fn queued(&self) -> Result<i64> {
        sqlx::query_scalar("SELECT COUNT(*) FROM episodes WHERE status = 'queued'")
            .fetch_one(&self.pool)
            .await
            .map_err(|e| self.db(e))
    }

    /// Appends an event (and, for a command's end, its command row) in one transaction, so a
    /// command is readable as soon as it has ended, and survives a crash of the process. Events
    /// of an episode that is no longer this process's (requeued after a missed heartbeat) are
    /// dropped, so they never mix with the rerun's.
    pub async fn append_event(&self, id: &str, seq: i64, ev: &Event) -> Result<()> {
        let body = serde_json::to_value(ev).expect("events serialize");
        let kind = body["event"].as_str().unwrap_or("unknown").to_string();
        let mut tx = self.pool.begin().await.map_err(|e| self.db(e))?;
        let r = sqlx::query(
            "INSERT INTO events (episode_id, seq, tick, kind, body_json)
             SELECT $1, $2, $3, $4, $5 WHERE EXISTS
             (SELECT 1 FROM episodes WHERE id = $1 AND worker = $6)",
        )
        .bind(id)
        .bind(seq)
        .bind(ev.tick() as i64)
        .bind(&kind)
        .bind(body.to_string())
        .bind(&self.owner)
        .execute(&mut *tx)
        .await
        .map_err(|e| self.db(e))?;
        if r.rows_affected() == 0 {
            return Ok(());
        }
        if let Event::CommandEnded { command: c, .. } = ev {
            let seq: i64 =
                sqlx::query_scalar("SELECT COUNT(*) FROM commands WHERE episode_id = $1")
                    .bind(id)
                    .fetch_one(&mut *tx)
                    .await
                    .map_err(|e| self.db(e))?;
            insert_command(&mut tx, id, seq, c)
                .await
                .map_err(|e| self.db(e))?;
        }
        tx.commit().await.map_err(|e| self.db(e))?;
        Ok(())
    }

    /// Writes the final report: status and score. Its commands are stored already, each with
    /// the event that ended it. An episode taken back from this process (requeued, or another
    /// worker's now) is left alone; one never started (stopped while queued) has no worker.
    pub async fn finish_episode(
        &self,
        id: &str,
        status: EpisodeStatus,
        report: Option<&EpisodeReport>,
        error: Option<&str>,
    ) -> Result<()> {
        let scored = report.filter(|_| status != EpisodeStatus::Failed);
        let res = sqlx::query(&self.sql(
            "UPDATE episodes SET status = $1, report_json = $2, score = $3, language_following = $4,
             error = $5, finished_at = {now}
             WHERE id = $6 AND (worker = $7 OR (worker IS NULL AND attempts = 0))",
        ))
        .bind(status.as_str())
        .bind(report.map(|r| serde_json::to_string(r).expect("report serializes")))
        // A failed episode keeps its partial report but no score: like `pi0 eval`, it counts as
        // failed rather than as the score it had reached.
        .bind(scored.map(|r| r.score))
        .bind(scored.and_then(|r| r.language_following))
        .bind(error)
        .bind(id)
        .bind(&self.owner)
        .execute(&self.pool)
        .await
        .map_err(|e| self.db(e))?;
        if res.rows_affected() == 0 {
            // Not found, or no longer ours: only the first is an error.
            self.episode(id).await?;
        }
        Ok(())
    }

    pub async fn episode(&self, id: &str) -> Result<EpisodeRow> {
        let row = sqlx::query(&format!("{SELECT_EPISODE} WHERE id = $1"))
            .bind(id)
            .fetch_optional(&self.pool)
            .await
            .map_err(|e| self.db(e))?
            .ok_or_else(|| StoreError::NotFound(id.to_string()))?;
        Ok(episode_row(&row))
    }

    /// The final report of a finished episode, as stored.
    pub async fn report(&self, id: &str) -> Result<Option<serde_json::Value>> {
        let row = sqlx::query("SELECT report_json FROM episodes WHERE id = $1")
            .bind(id)
            .fetch_optional(&self.pool)
            .await
            .map_err(|e| self.db(e))?
            .ok_or_else(|| StoreError::NotFound(id.to_string()))?;
        let json: Option<String> = row.get("report_json");
        Ok(json.and_then(|j| serde_json::from_str(&j).ok()))
    }

    pub async fn list(&self, f: &EpisodeFilter) -> Result<Vec<EpisodeRow>> {
        let rows = sqlx::query(&format!(
            "{SELECT_EPISODE} WHERE ($1 IS NULL OR status = $1) AND ($2 IS NULL OR task = $2)
             AND ($3 IS NULL OR condition = $3) ORDER BY created_at DESC, id LIMIT $4 OFFSET $5"
        ))
        .bind(f.status.map(EpisodeStatus::as_str))
        .bind(&f.task)
        .bind(&f.condition)
        .bind(if f.limit > 0 { f.limit } else { 50 })
        .bind(f.offset.max(0))
        .fetch_all(&self.pool)
        .await
        .map_err(|e| self.db(e))?;
        Ok(rows.iter().map(episode_row).collect())
    }

    pub async fn commands(&self, id: &str) -> Result<Vec<serde_json::Value>> {
        let rows = sqlx::query(
            "SELECT seq, text, source, start_tick, end_tick, outcome_json, ended_by FROM commands
             WHERE episode_id = $1 ORDER BY seq",
        )
        .bind(id)
        .fetch_all(&self.pool)
        .await
        .map_err(|e| self.db(e))?;
        Ok(rows
            .iter()
            .map(|r| {
                let outcome: Option<String> = r.get("outcome_json");
                serde_json::json!({
                    "seq": r.get::<i64, _>("seq"),
                    "text": r.get::<String, _>("text"),
                    "source": r.get::<String, _>("source"),
                    "start_tick": r.get::<i64, _>("start_tick"),
                    "end_tick": r.get::<i64, _>("end_tick"),
                    "outcome": outcome.and_then(|o| serde_json::from_str::<serde_json::Value>(&o).ok()),
                    "ended_by": r.get::<String, _>("ended_by"),
                })
            })
            .collect())
    }

    /// Events after `after_seq`, in order.
    pub async fn events(&self, id: &str, after_seq: i64) -> Result<Vec<StoredEvent>> {
        let rows = sqlx::query(
            "SELECT seq, tick, kind, body_json FROM events WHERE episode_id = $1 AND seq > $2
             ORDER BY seq",
        )
        .bind(id)
        .bind(after_seq)
        .fetch_all(&self.pool)
        .await
        .map_err(|e| self.db(e))?;
        Ok(rows
            .iter()
            .map(|r| StoredEvent {
                seq: r.get("seq"),
                tick: r.get("tick"),
                kind: r.get("kind"),
                body: serde_json::from_str(&r.get::<String, _>("body_json")).unwrap_or_default(),
            })
            .collect())
    }

    /// Where a camera frame of an episode lives.
    pub fn frame_path(&self, id: &str, tick: u64, camera: &str) -> PathBuf {
        self.frames_dir
            .join(id)
            .join(format!("{tick:06}_{camera}.png"))
    }

    /// Where an episode's video is written when it finishes.
    pub fn video_path(&self, id: &str) -> PathBuf {
        self.frames_dir.join(id).join("episode.mp4")
    }

    pub fn save_frame(&self, id: &str, tick: u64, camera: &str, png: &[u8]) -> Result<PathBuf> {
        let path = self.frame_path(id, tick, camera);
        let io = |source| StoreError::Io {
            path: path.clone(),
            source,
        };
        if let Some(dir) = path.parent() {
            std::fs::create_dir_all(dir).map_err(io)?;
        }
        // Write then rename, so a reader never sees half a PNG.
        let tmp = path.with_extension("png.tmp");
        std::fs::write(&tmp, png).map_err(io)?;
        std::fs::rename(&tmp, &path).map_err(io)?;
        Ok(path)
    }
}

fn create_dir(dir: &Path) -> Result<()> {
    std::fs::create_dir_all(dir).map_err(|source| StoreError::Io {
        path: dir.to_path_buf(),
        source,
    })
}

async fn connect(url: &str, db: &str, engine: Engine) -> Result<AnyPool> {
    sqlx::any::install_default_drivers();
    let mut opts = AnyPoolOptions::new().max_connections(match engine {
        Engine::Sqlite => 4,
        Engine::Postgres => 8,
    });
    if engine == Engine::Sqlite {
        opts = opts.after_connect(|conn, _| {
            Box::pin(async move {
                // WAL: readers never block the writer. With WAL, NORMAL still never corrupts
                // the file and loses no committed row on a process crash (only on power loss).
                for pragma in [
                    "PRAGMA busy_timeout = 10000",
                    "PRAGMA journal_mode = WAL",
                    "PRAGMA synchronous = NORMAL",
                    "PRAGMA foreign_keys = ON",
                ] {
                    conn.execute(pragma).await?;
                }
                Ok(())
            })
        });
    }
    opts.connect(url).await.map_err(|source| StoreError::Db {
        db: db.to_string(),
        source,
    })
}

/// A URL as messages may show it: without its password.
fn redact(url: &str) -> String {
    let Some((scheme, rest)) = url.split_once("://") else {
        return url.to_string();
    };
    match rest.split_once('@') {
        Some((userinfo, host)) => {
            let user = userinfo.split(':').next().unwrap_or("");
            format!("{scheme}://{user}@{host}")
        }
        None => url.to_string(),
    }
}

fn host_name() -> String {
    std::fs::read_to_string("/proc/sys/kernel/hostname")
        .map(|h| h.trim().to_string())
        .ok()
        .filter(|h| !h.is_empty())
        .unwrap_or_else(|| "localhost".into())
}

/// This process among a queue's workers: host, pid and a random tag (pids repeat across hosts
/// and restarts).
fn worker_id() -> String {
    use rand::Rng;
    format!(
        "{}:{}:{:06x}",
        host_name(),
        std::process::id(),
        rand::thread_rng().gen::<u32>() & 0xff_ffff
    )
}

const SELECT_EPISODE: &str =
    "SELECT id, task, condition, seed, policy, status, score, language_following, error,
    created_at, started_at, finished_at, worker, attempts FROM episodes";

fn episode_row(r: &AnyRow) -> EpisodeRow {
    EpisodeRow {
        id: r.get("id"),
        task: r.get("task"),
        condition: r.get("condition"),
        seed: r.get("seed"),
        policy: r.get("policy"),
        status: r.get("status"),
        score: r.get("score"),
        language_following: r.get("language_following"),
        error: r.get("error"),
        created_at: r.get("created_at"),
        started_at: r.get("started_at"),
        finished_at: r.get("finished_at"),
        worker: r.get("worker"),
        attempts: r.get("attempts"),
    }
}

/// An episode back to `queued`, without the events and commands of the run that died.
async fn requeue(
    tx: &mut sqlx::Transaction<'_, sqlx::Any>,
    id: &str,
) -> std::result::Result<(), sqlx::Error> {
    for table in ["events", "commands"] {
        sqlx::query(&format!("DELETE FROM {table} WHERE episode_id = $1"))
            .bind(id)
            .execute(&mut **tx)
            .await?;
    }
    sqlx::query(
        "UPDATE episodes SET status = 'queued', worker = NULL, heartbeat_at = NULL,
         started_at = NULL WHERE id = $1",
    )
    .bind(id)
    .execute(&mut **tx)
    .await?;
    Ok(())
}

async fn insert_command(
    tx: &mut sqlx::Transaction<'_, sqlx::Any>,
    id: &str,
    seq: i64,
    c: &CommandLog,
) -> std::result::Result<(), sqlx::Error> {
    sqlx::query(
        "INSERT INTO commands (episode_id, seq, text, source, start_tick, end_tick, outcome_json,
         ended_by) VALUES ($1, $2, $3, $4, $5, $6, $7, $8) ON CONFLICT DO NOTHING",
    )
    .bind(id)
    .bind(seq)
    .bind(&c.text)
    .bind(&c.source)
    .bind(c.start_tick as i64)
    .bind(c.end_tick as i64)
    .bind(
        c.outcome
            .as_ref()
            .map(|o| serde_json::to_string(o).expect("outcome serializes")),
    )
    .bind(c.ended_by.as_str())
    .execute(&mut **tx)
    .await?;
    Ok(())
}
