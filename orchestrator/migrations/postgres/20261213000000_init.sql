-- Episodes, the commands issued in them, and their event stream: the SQLite schema's twin, in
-- PostgreSQL's types (BIGINT for INTEGER, DOUBLE PRECISION for REAL), timestamps kept as the
-- same ISO-8601 UTC text so both stores sort and read them alike.
CREATE TABLE episodes (
    id            TEXT PRIMARY KEY,
    task          TEXT NOT NULL,
    condition     TEXT NOT NULL,
    seed          BIGINT NOT NULL,
    policy        TEXT NOT NULL,
    status        TEXT NOT NULL,              -- queued | running | finished | stopped | failed | interrupted
    config_json   TEXT NOT NULL,
    report_json   TEXT,                       -- the final EpisodeReport
    score         DOUBLE PRECISION,
    language_following DOUBLE PRECISION,
    error         TEXT,
    created_at    TEXT NOT NULL DEFAULT (to_char(clock_timestamp() AT TIME ZONE 'UTC', 'YYYY-MM-DD"T"HH24:MI:SS.MS"Z"')),
    started_at    TEXT,
    finished_at   TEXT
);
CREATE INDEX episodes_status ON episodes (status);
CREATE INDEX episodes_task_condition ON episodes (task, condition);

CREATE TABLE commands (
    episode_id    TEXT NOT NULL REFERENCES episodes (id),
    seq           BIGINT NOT NULL,
    text          TEXT NOT NULL,
    source        TEXT NOT NULL,
    start_tick    BIGINT NOT NULL,
    end_tick      BIGINT NOT NULL,
    outcome_json  TEXT,
    ended_by      TEXT NOT NULL,
    PRIMARY KEY (episode_id, seq)
);

CREATE TABLE events (
    episode_id    TEXT NOT NULL REFERENCES episodes (id),
    seq           BIGINT NOT NULL,
    tick          BIGINT NOT NULL,
    kind          TEXT NOT NULL,
    body_json     TEXT NOT NULL,
    PRIMARY KEY (episode_id, seq)
);
