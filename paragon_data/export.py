"""``export``: the dataset as one file, Parquet or JSON lines, one row per task.

Each row holds the task (ids, category, comp_star, ambiguous, the structured split, the
program as JSON, the relations, the target's before/after positions, the image paths relative to
the workspace) and ``instructions``: a list of ``{instruction_id, text, source, split, worker_id,
batch_id, gold}``, the templated ones (``source = 'template'``, structured split) and the
collected ones QC approved (``human`` / ``simulated``, their human split, NULL until ``split``).
Tasks without any instruction are left out. A reader needs no paragon:

    duckdb -c "SELECT task_id, unnest(instructions).text FROM 'dataset.parquet'"

``--anonymize`` replaces every worker id with ``W`` + the first 16 hex digits of
``sha256(salt || worker_id)``: stable across exports with the same salt, so one worker's
answers stay linked, but not reversible without it. The salt is made once per workspace and
kept in ``workspace_secrets`` (key ``export_salt``), or given with ``--salt``.
"""

from __future__ import annotations

import secrets
from dataclasses import dataclass
from pathlib import Path

from paragon_data.workspace import Workspace

__all__ = ["ExportSummary", "export_dataset", "workspace_salt", "FORMATS"]

FORMATS = ("parquet", "jsonl")


@dataclass
class ExportSummary:
    path: Path
    format: str
    tasks: int
    instructions: int
    anonymized: bool


def workspace_salt(con) -> str:
    """The workspace's anonymisation salt, made (and stored) on first use."""
    row = con.execute("SELECT value FROM workspace_secrets WHERE key = 'export_salt'").fetchone()
    if row:
        return row[0]
    salt = secrets.token_hex(16)
    con.execute("INSERT INTO workspace_secrets VALUES ('export_salt', ?)", [salt])
    return salt


def _sql_str(text: str) -> str:
    return "'" + text.replace("'", "''") + "'"


def export_dataset(
    workspace: Workspace, fmt: str, out: Path | None = None, anonymize: bool = False, salt: str | None = None
) -> ExportSummary:
    """Write the dataset to ``out`` (default ``WS/exports/dataset.<parquet|jsonl>``) atomically."""
    if fmt not in FORMATS:
        raise ValueError(f"export format {fmt!r}: expected one of {', '.join(FORMATS)}")
    out = Path(out) if out is not None else workspace.root / "exports" / f"dataset.{fmt}"
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp")
    with workspace.connect() as con:
        if anonymize:
            key = salt if salt is not None else workspace_salt(con)
            hashed = f"'W' || left(sha256({_sql_str(key)} || c.worker_id), 16)"
            worker = f"CASE WHEN c.worker_id IS NULL THEN NULL ELSE {hashed} END"
        else:
            worker = "c.worker_id"
        query = f"""
            WITH collected AS (
                SELECT c.task_id, c.instruction_id, c.text, c.source, c.split, {worker} AS worker_id, c.batch_id, c.gold
                FROM collected_instructions c
            ), template AS (
                SELECT i.task_id, i.instruction_id, i.text, i.source, t.split, NULL::VARCHAR AS worker_id,
                       NULL::VARCHAR AS batch_id, false AS gold
                FROM instructions i JOIN tasks t USING (task_id)
            ), ins AS (
                SELECT task_id, list({{'instruction_id': instruction_id, 'text': text, 'source': source,
                                      'split': split, 'worker_id': worker_id, 'batch_id': batch_id, 'gold': gold}}
                                     ORDER BY source DESC, instruction_id) AS instructions
                FROM (SELECT * FROM template UNION ALL SELECT * FROM collected)
                GROUP BY task_id
            )
            SELECT t.task_id, t.scene_id, t.category, t.comp_star, t.ambiguous, t.split AS structured_split,
                   hs.split AS human_split, t.signature, t.n_relations, t.relation_1, t.relation_2, t.relation_3,
                   CAST(t.program AS VARCHAR) AS program, t.target_index,
                   t.before_x, t.before_y, t.after_x, t.after_y,
                   (SELECT path FROM images WHERE image_id = t.task_id || '-before') AS before_image,
                   (SELECT path FROM images WHERE image_id = t.task_id || '-after') AS after_image,
                   ins.instructions
            FROM tasks t JOIN ins USING (task_id)
            LEFT JOIN human_split_scenes hs ON hs.scene_id = t.scene_id
            ORDER BY t.task_id"""
        options = "FORMAT parquet" if fmt == "parquet" else "FORMAT json"
        con.execute(f"COPY ({query}) TO {_sql_str(str(tmp))} ({options})")
        tasks, instructions = con.execute(
            f"SELECT count(*), coalesce(sum(len(instructions)), 0) FROM ({query})"
        ).fetchone()
    tmp.replace(out)
    return ExportSummary(path=out, format=fmt, tasks=tasks, instructions=instructions, anonymized=anonymize)
