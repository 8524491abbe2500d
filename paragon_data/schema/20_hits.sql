-- Collection: HIT batches made by `paragon-data make-hits` (docs/collection.md, docs/hits.md).
-- Statements are idempotent: opening a workspace applies them again safely.

CREATE TABLE IF NOT EXISTS hit_batches (
    batch_id      VARCHAR PRIMARY KEY,   -- 'b' + 8 hex characters
    created_at    TIMESTAMP NOT NULL,    -- UTC
    folder        VARCHAR NOT NULL,      -- the batch folder: relative to the workspace when inside it, else absolute
    settings      JSON NOT NULL,         -- the resolved [hits] settings
    pairs_per_hit INTEGER NOT NULL,
    assignments   INTEGER NOT NULL,
    reward_usd    DOUBLE NOT NULL,       -- per assignment
    n_hits        INTEGER NOT NULL,
    n_pairs       INTEGER NOT NULL,
    seed          BIGINT NOT NULL
);

CREATE TABLE IF NOT EXISTS hits (
    hit_id    VARCHAR PRIMARY KEY,       -- '<batch_id>-h<4 digits>', 1-based
    batch_id  VARCHAR NOT NULL,
    hit_index INTEGER NOT NULL,          -- 1-based
    UNIQUE (batch_id, hit_index)
);

CREATE TABLE IF NOT EXISTS hit_units (
    hit_id       VARCHAR NOT NULL,
    batch_id     VARCHAR NOT NULL,
    position     INTEGER NOT NULL,       -- k = 1..pairs_per_hit: the pair's place in the HIT and its field suffix
    task_id      VARCHAR NOT NULL,
    gold         BOOLEAN NOT NULL,       -- an easy single-relation task QC can check (batch.json: gold_check)
    before_image VARCHAR NOT NULL,       -- the outlined copies shown, relative to the batch folder (images/...)
    after_image  VARCHAR NOT NULL,
    PRIMARY KEY (hit_id, position)
);
