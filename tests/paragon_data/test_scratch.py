"""Scratch tables: query results kept on the connection as Arrow batches, in order, until dropped."""

from __future__ import annotations

import duckdb
import pytest

from paragon_data import scratch


def test_keep_holds_the_rows_in_order_across_batches() -> None:
    con = duckdb.connect()
    n = 3 * scratch.BATCH_ROWS + 5
    kept = scratch.keep(con, "numbers", "SELECT range AS i, range * 2 AS j FROM range(?)", [n])
    assert kept.num_rows == n and kept.column("i").num_chunks > 1
    assert con.execute("SELECT count(*), sum(j) FROM numbers").fetchone() == (n, n * (n - 1))
    assert [r[0] for r in con.execute("SELECT i FROM numbers").fetchall()] == list(range(n))


def test_keep_after_an_unread_result_and_drop() -> None:
    con = duckdb.connect()
    con.execute("SELECT 42").fetchone()  # a result not read to its end
    scratch.keep(con, "t", "SELECT 1 AS x")
    scratch.drop(con, "t", "never_made")
    with pytest.raises(duckdb.CatalogException):
        con.execute("SELECT * FROM t")
