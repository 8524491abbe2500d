"""Scratch tables of ingest and QC: query results kept as Arrow record batches, registered as views.

DuckDB scans its own tables one row group per thread, and a temporary table's row groups hold
122,880 rows (the workspace attaches its file with smaller ones, ``workspace.ROW_GROUP_SIZE``,
but that does not reach the temporary catalog): a temporary table of a 100K-row file (or of 100K
answers) is read by a single thread, and every statement over it runs serially. The same rows
held as Arrow record batches of ``BATCH_ROWS`` are scanned by every thread. A scratch table lives
on the connection until :func:`drop`; nothing of it reaches the database file.
"""

from __future__ import annotations

import duckdb
import pyarrow as pa

__all__ = ["BATCH_ROWS", "fetch", "register", "keep", "drop"]

BATCH_ROWS = 8192  # rows per record batch: the unit of a parallel scan


def register(con: duckdb.DuckDBPyConnection, name: str, table: pa.Table) -> pa.Table:
    """Make ``table`` readable from SQL as ``name`` on ``con`` (replacing an earlier one)."""
    con.register(name, table)
    return table


def fetch(con: duckdb.DuckDBPyConnection, query: str, params: list | None = None) -> pa.Table:
    """Run ``query``; its rows, in their order, as Arrow record batches of ``BATCH_ROWS``."""
    con.complete()  # a relation cannot start while an earlier execute() result is unread
    return con.sql(query, params=params).to_arrow_table(BATCH_ROWS)


def keep(con: duckdb.DuckDBPyConnection, name: str, query: str, params: list | None = None) -> pa.Table:
    """Run ``query`` and keep its rows, in their order, as the scratch table ``name``."""
    return register(con, name, fetch(con, query, params))


def drop(con: duckdb.DuckDBPyConnection, *names: str) -> None:
    """Forget the scratch tables ``names`` (those never made are ignored)."""
    for name in names:
        con.unregister(name)
