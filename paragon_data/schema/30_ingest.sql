-- Ingest, quality control, human splits (paragon-data ingest / qc / split / export).
-- Documented in docs/tables.md ("Ingest and quality control"). Idempotent: applied on every open.

-- One row per distinct file content ingested (a file ingested again updates its row).
CREATE TABLE IF NOT EXISTS ingest_files (
    file_sha256     VARCHAR PRIMARY KEY,
    file_name       VARCHAR NOT NULL,
    path            VARCHAR NOT NULL,
    format          VARCHAR NOT NULL,      -- results_csv | question_form_answers_xml | assignments_json
    columns         JSON,                  -- the header, in file order (CSV)
    n_rows          INTEGER NOT NULL,
    first_ingested_at TIMESTAMP NOT NULL,
    last_ingested_at  TIMESTAMP NOT NULL,
    times_ingested  INTEGER NOT NULL,
    summary         JSON NOT NULL,         -- counts of the last ingest of this content
    stored_path     VARCHAR                -- the file itself, byte for byte: ingest/sources/<sha256>/<name>
);
-- Every source row is kept losslessly in its stored file; the database refers to a row by
-- (file_sha256, row_number), row_number 1-based (the header is row 0). paragon_data.ingest.sources
-- reads rows back. (Workspaces made before schema 2 also keep an ingest_raw_rows table of raw
-- JSON rows, which sources reads for files ingested then.)

-- One row per assignment (keyed by MTurk's AssignmentId): the current version, typed.
CREATE TABLE IF NOT EXISTS assignments (
    assignment_id   VARCHAR NOT NULL,      -- unique (one current version per assignment)
    hit_id          VARCHAR,
    hit_type_id     VARCHAR,
    batch_id        VARCHAR,               -- paragon batch (Answer/Input batch_id, annotation or hit_units)
    worker_id       VARCHAR,
    status          VARCHAR,               -- AssignmentStatus: Submitted | Approved | Rejected
    title           VARCHAR,
    reward_usd      DECIMAL(10, 2),
    requester_annotation VARCHAR,
    accept_time     TIMESTAMP,             -- all times UTC
    submit_time     TIMESTAMP,
    auto_approval_time TIMESTAMP,
    approval_time   TIMESTAMP,
    rejection_time  TIMESTAMP,
    requester_feedback VARCHAR,
    work_time_seconds DOUBLE,
    lifetime_approval_rate DOUBLE,         -- approved / total, NULL for "0% (0/0)"
    lifetime_approved INTEGER,
    lifetime_total  INTEGER,
    last30_approval_rate DOUBLE,
    last7_approval_rate DOUBLE,
    channel         VARCHAR NOT NULL,      -- mturk | serve | simulated
    source          VARCHAR NOT NULL,      -- human | simulated
    n_pairs         INTEGER NOT NULL,      -- answers (pairs k) mapped from the row
    version_hash    VARCHAR NOT NULL,      -- md5 of status, times, feedback and answers: what makes a version
    file_sha256     VARCHAR NOT NULL,      -- the source row of this version
    row_number      INTEGER NOT NULL,
    first_ingested_at TIMESTAMP NOT NULL,
    updated_at      TIMESTAMP NOT NULL
);

-- Every distinct version of an assignment seen, in the order seen (the first sighting is version 1).
CREATE TABLE IF NOT EXISTS assignment_history (
    assignment_id   VARCHAR NOT NULL,
    version         INTEGER NOT NULL,
    version_hash    VARCHAR NOT NULL,
    status          VARCHAR,
    approval_time   TIMESTAMP,
    rejection_time  TIMESTAMP,
    requester_feedback VARCHAR,
    file_sha256     VARCHAR NOT NULL,
    row_number      INTEGER NOT NULL,
    applied         BOOLEAN NOT NULL,      -- false: an older status seen after a newer one (kept, not applied)
    recorded_at     TIMESTAMP NOT NULL      -- (assignment_id, version) is unique
);

-- One row per answer: pair k of an assignment, mapped to its task and batch.
CREATE TABLE IF NOT EXISTS answers (
    answer_id       VARCHAR NOT NULL,      -- <assignment_id>-<k>, unique
    assignment_id   VARCHAR NOT NULL,
    position        INTEGER NOT NULL,      -- k, 1-based
    task_id         VARCHAR NOT NULL,
    scene_id        VARCHAR NOT NULL,
    batch_id        VARCHAR NOT NULL,
    hit_id          VARCHAR,
    worker_id       VARCHAR,
    text            VARCHAR,               -- instruction_k exactly as written
    seconds         DOUBLE,                -- seconds_k (time on this pair), when the HIT recorded it
    pasted          BOOLEAN,               -- pasted_k
    gold            BOOLEAN NOT NULL,      -- the unit is a gold unit of its batch
    source          VARCHAR NOT NULL,      -- human | simulated
    channel         VARCHAR NOT NULL       -- mturk | serve | simulated
);

-- Answers (position k) or whole rows (position 0) that could not be mapped: never dropped.
CREATE TABLE IF NOT EXISTS ingest_quarantine (
    quarantine_key  VARCHAR NOT NULL,      -- assignment_id, or 'row:<row_hash>' for a row without one
    position        INTEGER NOT NULL,      -- k, or 0 for the whole row
    assignment_id   VARCHAR,
    task_id         VARCHAR,
    reason          VARCHAR NOT NULL,
    row_hash        VARCHAR,               -- md5 of the fields of a row without AssignmentId (its key)
    file_sha256     VARCHAR NOT NULL,
    row_number      INTEGER NOT NULL,
    line_number     INTEGER NOT NULL,
    quarantined_at  TIMESTAMP NOT NULL      -- (quarantine_key, position) is unique
);

-- Quality control: one row per run of `paragon-data qc` (the history of runs).
CREATE TABLE IF NOT EXISTS qc_runs (
    run_id          INTEGER PRIMARY KEY,
    started_at      TIMESTAMP NOT NULL,
    seconds         DOUBLE NOT NULL,
    config          JSON NOT NULL,         -- the resolved [qc] section
    model_checkpoint VARCHAR,
    n_answers       INTEGER NOT NULL,
    n_assignments   INTEGER NOT NULL,
    n_approve       INTEGER NOT NULL,
    n_reject        INTEGER NOT NULL,
    n_review        INTEGER NOT NULL,
    n_workers_flagged INTEGER NOT NULL
);

-- Rule failures of the latest run: one row per (answer, rule).
CREATE TABLE IF NOT EXISTS qc_flags (
    run_id          INTEGER NOT NULL,
    answer_id       VARCHAR NOT NULL,
    assignment_id   VARCHAR NOT NULL,
    rule            VARCHAR NOT NULL,
    action          VARCHAR NOT NULL,      -- reject | review
    reason          VARCHAR NOT NULL
);

-- Decision per answer of the latest run.
CREATE TABLE IF NOT EXISTS qc_answer_decisions (
    answer_id       VARCHAR NOT NULL,      -- unique
    assignment_id   VARCHAR NOT NULL,
    run_id          INTEGER NOT NULL,
    decision        VARCHAR NOT NULL,      -- approve | reject | review
    reasons         VARCHAR NOT NULL       -- '; '-joined readable reasons, '' when approved
);

-- Decision per assignment of the latest run (what goes back to MTurk).
CREATE TABLE IF NOT EXISTS qc_decisions (
    assignment_id   VARCHAR NOT NULL,      -- unique
    run_id          INTEGER NOT NULL,
    decision        VARCHAR NOT NULL,      -- approve | reject | review
    reasons         VARCHAR NOT NULL,
    n_answers       INTEGER NOT NULL,
    n_rejected      INTEGER NOT NULL,
    n_review        INTEGER NOT NULL,
    overridden      BOOLEAN NOT NULL       -- decided by qc_overrides, not by the rules
);

-- Every run's assignment decisions (qc_decisions is the latest of these).
CREATE TABLE IF NOT EXISTS qc_decision_history (
    run_id          INTEGER NOT NULL,
    assignment_id   VARCHAR NOT NULL,
    decision        VARCHAR NOT NULL,
    reasons         VARCHAR NOT NULL
);

-- A person's decisions, which win over the rules' in every later run.
CREATE TABLE IF NOT EXISTS qc_overrides (
    assignment_id   VARCHAR PRIMARY KEY,
    decision        VARCHAR NOT NULL,      -- approve | reject
    reason          VARCHAR NOT NULL,
    decided_at      TIMESTAMP NOT NULL
);

-- Worker statistics of the latest run.
CREATE TABLE IF NOT EXISTS qc_workers (
    worker_id       VARCHAR PRIMARY KEY,
    run_id          INTEGER NOT NULL,
    source          VARCHAR NOT NULL,
    n_assignments   INTEGER NOT NULL,
    n_answers       INTEGER NOT NULL,
    n_failed        INTEGER NOT NULL,      -- answers with a reject-level rule failure
    failure_rate    DOUBLE NOT NULL,
    median_seconds  DOUBLE,                -- per pair
    n_gold          INTEGER NOT NULL,
    n_gold_passed   INTEGER NOT NULL,
    gold_agreement  DOUBLE,                -- n_gold_passed / n_gold, NULL without gold
    flagged         BOOLEAN NOT NULL,
    flag_reasons    VARCHAR NOT NULL
);

-- The model execution check (qc --with-model): whether the model's placement satisfies the program.
CREATE TABLE IF NOT EXISTS qc_model_checks (
    answer_id       VARCHAR PRIMARY KEY,
    run_id          INTEGER NOT NULL,
    checkpoint      VARCHAR NOT NULL,
    success         DOUBLE NOT NULL,       -- weight of predicted particles satisfying the task's program
    satisfied       BOOLEAN NOT NULL
);

-- Human splits: frozen scene assignments (a scene never changes side once assigned).
CREATE TABLE IF NOT EXISTS human_splits (
    round           INTEGER PRIMARY KEY,   -- 1 = the split as first made; later rounds add new scenes
    created_at      TIMESTAMP NOT NULL,
    seed            BIGINT NOT NULL,
    test_size       INTEGER NOT NULL,
    val_fraction    DOUBLE NOT NULL,
    config          JSON NOT NULL,
    n_train         INTEGER NOT NULL,      -- scenes added to each side in this round
    n_val           INTEGER NOT NULL,
    n_test          INTEGER NOT NULL
);

CREATE TABLE IF NOT EXISTS human_split_scenes (
    scene_id        VARCHAR PRIMARY KEY,
    split           VARCHAR NOT NULL,      -- train | val | test
    round           INTEGER NOT NULL,
    stratum         VARCHAR NOT NULL       -- single | comp | comp* (the scene's task category)
);

-- Settings that belong to the workspace (the anonymisation salt of export).
CREATE TABLE IF NOT EXISTS workspace_secrets (
    key             VARCHAR PRIMARY KEY,
    value           VARCHAR NOT NULL
);

-- Collected instructions that QC approved, with their human split (NULL until split).
CREATE OR REPLACE VIEW collected_instructions AS
SELECT a.answer_id AS instruction_id, a.answer_id, a.assignment_id, a.task_id, a.scene_id, a.text,
       a.source, a.channel, s.split, t.category, t.comp_star, t.ambiguous, a.worker_id, a.batch_id, a.gold
FROM answers a
JOIN qc_answer_decisions d USING (answer_id)
JOIN tasks t USING (task_id)
LEFT JOIN human_split_scenes s ON s.scene_id = a.scene_id
WHERE d.decision = 'approve';

-- What the model stage reads: approved human instructions with their split.
CREATE OR REPLACE VIEW human_instructions AS
SELECT * FROM collected_instructions WHERE source = 'human';

-- Schema 1 -> 2: raw rows live in the stored files; the per-row hash columns are gone.
ALTER TABLE ingest_files ADD COLUMN IF NOT EXISTS stored_path VARCHAR;
ALTER TABLE assignments DROP COLUMN IF EXISTS row_hash;
ALTER TABLE assignment_history DROP COLUMN IF EXISTS row_hash;
ALTER TABLE ingest_quarantine ALTER COLUMN row_hash DROP NOT NULL;
