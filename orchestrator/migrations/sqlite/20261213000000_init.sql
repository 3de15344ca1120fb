-- Episodes, the commands issued in them, and their event stream.
CREATE TABLE episodes (
    id            TEXT PRIMARY KEY,
    task          TEXT NOT NULL,
    condition     TEXT NOT NULL,
    seed          INTEGER NOT NULL,
    policy        TEXT NOT NULL,
    status        TEXT NOT NULL,              -- queued | running | finished | stopped | failed | interrupted
    config_json   TEXT NOT NULL,
    report_json   TEXT,                       -- the final EpisodeReport
    score         REAL,
    language_following REAL,
    error         TEXT,
    created_at    TEXT NOT NULL DEFAULT (strftime('%Y-%m-%dT%H:%M:%fZ', 'now')),
    started_at    TEXT,
    finished_at   TEXT
);
CREATE INDEX episodes_status ON episodes (status);
CREATE INDEX episodes_task_condition ON episodes (task, condition);

CREATE TABLE commands (
    episode_id    TEXT NOT NULL REFERENCES episodes (id),
    seq           INTEGER NOT NULL,
    text          TEXT NOT NULL,
    source        TEXT NOT NULL,
    start_tick    INTEGER NOT NULL,
    end_tick      INTEGER NOT NULL,
    outcome_json  TEXT,
    ended_by      TEXT NOT NULL,
    PRIMARY KEY (episode_id, seq)
);

CREATE TABLE events (
    episode_id    TEXT NOT NULL REFERENCES episodes (id),
    seq           INTEGER NOT NULL,
    tick          INTEGER NOT NULL,
    kind          TEXT NOT NULL,
    body_json     TEXT NOT NULL,
    PRIMARY KEY (episode_id, seq)
);
