//! The episode store: episodes, their commands and their event stream in SQLite (a file under the
//! data dir, WAL so that concurrent episodes never block or corrupt each other), camera frames as
//! PNG files beside it. It goes through `sqlx`, so a PostgreSQL URL can be added without a
//! rewrite; the schema lives in `orchestrator/migrations/`.
//!
//! Every write is its own committed transaction, so a killed server loses nothing that was
//! finished; on open, episodes left `running` or `queued` by a dead server become `interrupted`.
//! One store has one server: the data dir's `pi0.lock` is held (flock) while a store is open,
//! and a second open is refused with the holder's process id.

use std::path::{Path, PathBuf};
use std::str::FromStr;

use serde::Serialize;
use sqlx::sqlite::{SqliteConnectOptions, SqliteJournalMode, SqlitePoolOptions, SqliteSynchronous};
use sqlx::{Row, SqlitePool};

use crate::episode::{CommandLog, EpisodeConfig, EpisodeReport, Event};

#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    #[error("database {path}: {source}")]
    Db {
        path: PathBuf,
        #[source]
        source: sqlx::Error,
    },
    #[error("migrating {path}: {source}")]
    Migrate {
        path: PathBuf,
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

#[derive(Clone)]
pub struct Store {
    pool: SqlitePool,
    db_path: PathBuf,
    frames_dir: PathBuf,
    /// Released when the last clone of the store is dropped.
    _lock: std::sync::Arc<DirLock>,
}

/// Why an episode found unfinished when a store is opened is `interrupted`.
pub const PROCESS_DIED: &str =
    "process died: the server running it ended without storing its end (killed or crashed)";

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
    /// Opens (creating if needed) the store in `data_dir`: `pi0.sqlite` and `frames/`.
    pub async fn open(data_dir: &Path) -> Result<Store> {
        std::fs::create_dir_all(data_dir).map_err(|source| StoreError::Io {
            path: data_dir.to_path_buf(),
            source,
        })?;
        let lock = DirLock::take(data_dir)?;
        let db_path = data_dir.join("pi0.sqlite");
        let db = |source| StoreError::Db {
            path: db_path.clone(),
            source,
        };
        let opts = SqliteConnectOptions::from_str(&format!("sqlite://{}", db_path.display()))
            .map_err(db)?
            .create_if_missing(true)
            .journal_mode(SqliteJournalMode::Wal)
            // With WAL, NORMAL still never corrupts the file and loses no committed row on a
            // process crash (only on power loss).
            .synchronous(SqliteSynchronous::Normal)
            .busy_timeout(std::time::Duration::from_secs(10))
            .foreign_keys(true);
        let pool = SqlitePoolOptions::new()
            .max_connections(4)
            .connect_with(opts)
            .await
            .map_err(db)?;
        sqlx::migrate!("./migrations")
            .run(&pool)
            .await
            .map_err(|source| StoreError::Migrate {
                path: db_path.clone(),
                source,
            })?;
        let store = Store {
            pool,
            frames_dir: data_dir.join("frames"),
            db_path,
            _lock: std::sync::Arc::new(lock),
        };
        store.mark_interrupted().await?;
        Ok(store)
    }

    fn db(&self, source: sqlx::Error) -> StoreError {
        StoreError::Db {
            path: self.db_path.clone(),
            source,
        }
    }

    /// An episode this server gives up waiting for, unless it has ended meanwhile (its own end,
    /// with its report, is the better record). Returns whether it was still unfinished.
    pub async fn interrupt(&self, id: &str, why: &str) -> Result<bool> {
        let r = sqlx::query(
            "UPDATE episodes SET status = 'interrupted', error = ?,
             finished_at = strftime('%Y-%m-%dT%H:%M:%fZ', 'now')
             WHERE id = ? AND status IN ('running', 'queued')",
        )
        .bind(why)
        .bind(id)
        .execute(&self.pool)
        .await
        .map_err(|e| self.db(e))?;
        Ok(r.rows_affected() > 0)
    }

    /// Episodes a previous server left unfinished.
    async fn mark_interrupted(&self) -> Result<u64> {
        let r = sqlx::query(
            "UPDATE episodes SET status = 'interrupted', error = ?,
             finished_at = strftime('%Y-%m-%dT%H:%M:%fZ', 'now')
             WHERE status IN ('running', 'queued')",
        )
        .bind(PROCESS_DIED)
        .execute(&self.pool)
        .await
        .map_err(|e| self.db(e))?;
        Ok(r.rows_affected())
    }

    pub async fn create_episode(&self, id: &str, cfg: &EpisodeConfig, policy: &str) -> Result<()> {
        sqlx::query(
            "INSERT INTO episodes (id, task, condition, seed, policy, status, config_json)
             VALUES (?, ?, ?, ?, ?, 'queued', ?)",
        )
        .bind(id)
        .bind(&cfg.task)
        .bind(cfg.condition.name())
        .bind(cfg.seed as i64)
        .bind(policy)
        .bind(serde_json::to_string(cfg).expect("config serializes"))
        .execute(&self.pool)
        .await
        .map_err(|e| self.db(e))?;
        Ok(())
    }

    pub async fn set_running(&self, id: &str) -> Result<()> {
        self.update(
            "UPDATE episodes SET status = 'running', started_at = strftime('%Y-%m-%dT%H:%M:%fZ', 'now') WHERE id = ?",
            id,
        )
        .await
    }

    async fn update(&self, sql: &str, id: &str) -> Result<()> {
        let r = sqlx::query(sql)
            .bind(id)
            .execute(&self.pool)
            .await
            .map_err(|e| self.db(e))?;
        if r.rows_affected() == 0 {
            return Err(StoreError::NotFound(id.to_string()));
        }
        Ok(())
    }

    /// Appends an event (and, for a command's end, its command row) in one transaction, so a
    /// command is readable as soon as it has ended, and survives a crash of the server.
    pub async fn append_event(&self, id: &str, seq: i64, ev: &Event) -> Result<()> {
        let body = serde_json::to_value(ev).expect("events serialize");
        let kind = body["event"].as_str().unwrap_or("unknown").to_string();
        let mut tx = self.pool.begin().await.map_err(|e| self.db(e))?;
        sqlx::query(
            "INSERT INTO events (episode_id, seq, tick, kind, body_json) VALUES (?, ?, ?, ?, ?)",
        )
        .bind(id)
        .bind(seq)
        .bind(ev.tick() as i64)
        .bind(&kind)
        .bind(body.to_string())
        .execute(&mut *tx)
        .await
        .map_err(|e| self.db(e))?;
        if let Event::CommandEnded { command: c, .. } = ev {
            let seq: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM commands WHERE episode_id = ?")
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
    /// the event that ended it.
    pub async fn finish_episode(
        &self,
        id: &str,
        status: EpisodeStatus,
        report: Option<&EpisodeReport>,
        error: Option<&str>,
    ) -> Result<()> {
        let scored = report.filter(|_| status != EpisodeStatus::Failed);
        let res = sqlx::query(
            "UPDATE episodes SET status = ?, report_json = ?, score = ?, language_following = ?, error = ?,
             finished_at = strftime('%Y-%m-%dT%H:%M:%fZ', 'now') WHERE id = ?",
        )
        .bind(status.as_str())
        .bind(report.map(|r| serde_json::to_string(r).expect("report serializes")))
        // A failed episode keeps its partial report but no score: like `pi0 eval`, it counts as
        // failed rather than as the score it had reached.
        .bind(scored.map(|r| r.score))
        .bind(scored.and_then(|r| r.language_following))
        .bind(error)
        .bind(id)
        .execute(&self.pool)
        .await
        .map_err(|e| self.db(e))?;
        if res.rows_affected() == 0 {
            return Err(StoreError::NotFound(id.to_string()));
        }
        Ok(())
    }

    pub async fn episode(&self, id: &str) -> Result<EpisodeRow> {
        let row = sqlx::query(&format!("{SELECT_EPISODE} WHERE id = ?"))
            .bind(id)
            .fetch_optional(&self.pool)
            .await
            .map_err(|e| self.db(e))?
            .ok_or_else(|| StoreError::NotFound(id.to_string()))?;
        Ok(episode_row(&row))
    }

    /// The final report of a finished episode, as stored.
    pub async fn report(&self, id: &str) -> Result<Option<serde_json::Value>> {
        let row = sqlx::query("SELECT report_json FROM episodes WHERE id = ?")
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
            "{SELECT_EPISODE} WHERE (?1 IS NULL OR status = ?1) AND (?2 IS NULL OR task = ?2)
             AND (?3 IS NULL OR condition = ?3) ORDER BY created_at DESC, id LIMIT ?4 OFFSET ?5"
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
             WHERE episode_id = ? ORDER BY seq",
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
            "SELECT seq, tick, kind, body_json FROM events WHERE episode_id = ? AND seq > ? ORDER BY seq",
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

const SELECT_EPISODE: &str =
    "SELECT id, task, condition, seed, policy, status, score, language_following, error,
    created_at, started_at, finished_at FROM episodes";

fn episode_row(r: &sqlx::sqlite::SqliteRow) -> EpisodeRow {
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
    }
}

async fn insert_command(
    tx: &mut sqlx::Transaction<'_, sqlx::Sqlite>,
    id: &str,
    seq: i64,
    c: &CommandLog,
) -> std::result::Result<(), sqlx::Error> {
    sqlx::query(
        "INSERT OR IGNORE INTO commands (episode_id, seq, text, source, start_tick, end_tick, outcome_json, ended_by)
         VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
    )
    .bind(id)
    .bind(seq)
    .bind(&c.text)
    .bind(&c.source)
    .bind(c.start_tick as i64)
    .bind(c.end_tick as i64)
    .bind(c.outcome.as_ref().map(|o| serde_json::to_string(o).expect("outcome serializes")))
    .bind(c.ended_by.as_str())
    .execute(&mut **tx)
    .await?;
    Ok(())
}
