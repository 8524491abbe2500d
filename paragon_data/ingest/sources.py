"""The collected files themselves, kept byte for byte: the lossless copy of every source row.

``ingest`` stores each file it reads under ``ingest/sources/<sha256>/<file name>`` in the
workspace before it commits (content-addressed: the same content is stored once, whatever its
name; the name is kept because a bare QuestionFormAnswers file's AssignmentId is its stem). The
database refers to a source row by ``(file_sha256, row_number)``; :func:`source_rows` reads rows
back with ingest's own readers, every column under its header name, unknown ones included.

Keeping the file rather than a JSON copy of each row keeps more (quoting, column order, repeated
column names) and costs one file write instead of a second copy of every field in the database.
"""

from __future__ import annotations

import json
from pathlib import Path

import duckdb

from paragon_data.ingest.parse import ROW, STAGE, stage_file
from paragon_data.workspace import Workspace, WorkspaceError, atomic_write_bytes, table_exists

__all__ = ["SOURCES", "store_source", "source_rows"]

SOURCES = "ingest/sources"


def store_source(root: Path, name: str, sha256: str, data: bytes) -> str:
    """Store ``data`` (a file called ``name``) unless its content is stored; its workspace-relative path."""
    folder = root / SOURCES / sha256
    existing = sorted(folder.iterdir()) if folder.is_dir() else []
    stored = next((p for p in existing if p.is_file() and not p.name.startswith(".")), None)
    if stored is None:
        stored = folder / Path(name).name
        atomic_write_bytes(stored, data)
    return stored.relative_to(root).as_posix()


def source_rows(
    workspace: Workspace, con: duckdb.DuckDBPyConnection, file_sha256: str, row_numbers: list[int]
) -> dict[int, dict[str, str | None]]:
    """Rows ``row_numbers`` (1-based) of an ingested file: {row_number: {column: value}}, in file order.

    Raises:
        WorkspaceError: the stored copy is gone and no older raw-row table has the rows.
    """
    found = con.execute("SELECT stored_path FROM ingest_files WHERE file_sha256 = ?", [file_sha256]).fetchone()
    stored = workspace.resolve(found[0]) if found and found[0] else None
    if stored is not None and stored.is_file():
        return _read_stored(stored, row_numbers)
    legacy = _legacy_rows(con, file_sha256, row_numbers)
    if legacy or not row_numbers:
        return legacy
    raise WorkspaceError(
        f"the stored copy of ingested file {file_sha256[:12]} is missing ({found and found[0]}): "
        "its raw rows cannot be read; ingest the original file again to restore it"
    )


def _read_stored(path: Path, row_numbers: list[int]) -> dict[int, dict[str, str | None]]:
    with duckdb.connect() as mem:
        staged = stage_file(mem, path)
        mem.execute("CREATE TEMP TABLE wanted AS SELECT unnest(?::INTEGER[]) AS n", [sorted(set(row_numbers))])
        names = ", ".join('"' + c.replace('"', '""') + '"' for c in staged.columns)
        rows = mem.execute(
            f"SELECT {ROW}, {names} FROM {STAGE} WHERE {ROW} IN (SELECT n FROM wanted) ORDER BY {ROW}"
        ).fetchall()
    return {row[0]: dict(zip(staged.columns, row[1:])) for row in rows}


def _legacy_rows(con: duckdb.DuckDBPyConnection, file_sha256: str, row_numbers: list[int]) -> dict[int, dict]:
    """Rows of a file ingested before schema 2, from its raw JSON copies."""
    if not row_numbers or not table_exists(con, "ingest_raw_rows"):
        return {}
    rows = con.execute(
        "SELECT row_number, raw FROM ingest_raw_rows WHERE file_sha256 = ? AND list_contains(?, row_number)",
        [file_sha256, row_numbers],
    ).fetchall()
    return {number: json.loads(raw) for number, raw in sorted(rows)}
