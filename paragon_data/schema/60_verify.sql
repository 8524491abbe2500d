-- The verification round: people place the object from another person's instruction
-- (`paragon-data make-hits --kind verify`, docs/hits.md "Verify HITs", docs/tables.md).
-- Statements are idempotent: opening a workspace applies them again safely.

-- What a batch asks for: 'write' (describe the move shown by a before/after pair) or 'verify'
-- (click where the object goes, from the before image and an instruction).
ALTER TABLE hit_batches ADD COLUMN IF NOT EXISTS kind VARCHAR DEFAULT 'write';

-- One row per unit of a verify batch: an instruction shown with its before image.
CREATE TABLE IF NOT EXISTS verify_units (
    hit_id           VARCHAR NOT NULL,
    batch_id         VARCHAR NOT NULL,
    position         INTEGER NOT NULL,   -- k = 1..units per HIT: the unit's place and its field suffix
    task_id          VARCHAR NOT NULL,
    answer_id        VARCHAR,            -- the instruction verified (answers.answer_id); NULL for a gold unit
    gold             BOOLEAN NOT NULL,   -- the task's own templated instruction, known to be followable
    text             VARCHAR NOT NULL,   -- the instruction shown, exactly as written
    author_worker_id VARCHAR,            -- who wrote it (never offered it to verify); NULL for gold
    before_image     VARCHAR NOT NULL,   -- the copy shown, relative to the batch folder (images/...)
    PRIMARY KEY (hit_id, position)
);

-- One row per verifier answer (unit k of a verify assignment), scored against the task's program.
CREATE TABLE IF NOT EXISTS verifications (
    verification_id   VARCHAR NOT NULL,  -- <assignment_id>-<k>, unique
    assignment_id     VARCHAR NOT NULL,
    hit_id            VARCHAR,
    batch_id          VARCHAR NOT NULL,
    position          INTEGER NOT NULL,
    task_id           VARCHAR NOT NULL,
    answer_id         VARCHAR,           -- the instruction verified; NULL for a gold unit
    gold              BOOLEAN NOT NULL,
    worker_id         VARCHAR,           -- the verifier
    verdict           VARCHAR NOT NULL,  -- placed | cannot_follow | several_fit
    reason            VARCHAR,           -- the verifier's optional reason, exactly as written
    click_u           DOUBLE,            -- before-image pixels (origin top-left, u right, v down); NULL unless placed
    click_v           DOUBLE,
    table_x           DOUBLE,            -- the click on the table plane, world metres; NULL unless placed
    table_y           DOUBLE,
    on_table          BOOLEAN,           -- the click's ray meets the table top inside its bounds
    success           BOOLEAN,           -- placed and the task's program holds there (ambiguity rule); NULL otherwise
    self_verification BOOLEAN NOT NULL,  -- the verifier wrote the instruction: kept, never counted
    seconds           DOUBLE,            -- seconds_k, when the HIT recorded it
    source            VARCHAR NOT NULL,  -- human | simulated
    channel           VARCHAR NOT NULL,  -- mturk | serve | simulated
    file_sha256       VARCHAR NOT NULL,  -- provenance: the source row (ingest_files, row_number 1-based)
    row_number        INTEGER NOT NULL,
    ingested_at       TIMESTAMP NOT NULL
);

-- QC's worker statistics of the verification round (docs/qc.md): a verifier's units and verify
-- gold record, a writer's instructions verified and followed (NULL in rows of earlier runs).
ALTER TABLE qc_workers ADD COLUMN IF NOT EXISTS n_verifications INTEGER;       -- verify units answered (self-verifications aside)
ALTER TABLE qc_workers ADD COLUMN IF NOT EXISTS verify_median_seconds DOUBLE;  -- per verify unit
ALTER TABLE qc_workers ADD COLUMN IF NOT EXISTS n_verify_gold INTEGER;         -- verify gold units placed or "cannot follow"
ALTER TABLE qc_workers ADD COLUMN IF NOT EXISTS n_verify_gold_passed INTEGER;  -- ... placed where the program holds
ALTER TABLE qc_workers ADD COLUMN IF NOT EXISTS verify_gold_agreement DOUBLE;
ALTER TABLE qc_workers ADD COLUMN IF NOT EXISTS n_verified INTEGER;            -- verifications of this writer's instructions
ALTER TABLE qc_workers ADD COLUMN IF NOT EXISTS n_followed INTEGER;            -- ... that succeeded
ALTER TABLE qc_workers ADD COLUMN IF NOT EXISTS followed_rate DOUBLE;
