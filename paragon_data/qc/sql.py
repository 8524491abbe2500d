"""Small SQL builders the QC statements share (lists, word tables, list overlap, first-other CTEs,
ordered string aggregates)."""

from __future__ import annotations

import duckdb


def sql_list(values: list[str] | tuple[str, ...]) -> str:
    """A DuckDB ``VARCHAR[]`` literal of ``values``, their quotes doubled."""
    return "[" + ", ".join("'" + v.replace("'", "''") + "'" for v in values) + "]::VARCHAR[]"


def words_table(con: duckdb.DuckDBPyConnection, name: str, rows: list[tuple], columns: str) -> None:
    """The temporary table ``name`` (``columns``) holding ``rows``, in one statement: each column
    goes in as one list parameter (``executemany`` costs a statement per row)."""
    con.execute(f"CREATE OR REPLACE TEMP TABLE {name} ({columns})")
    if rows:
        lists = [list(column) for column in zip(*rows)]
        con.execute(f"INSERT INTO {name} SELECT {', '.join('unnest(?)' for _ in lists)}", lists)


def shared(a: str, b: str) -> str:
    """SQL: how many words of the list ``a`` are in the list ``b`` (both without repeats).

    A filter with ``list_contains`` is about three times faster than ``len(list_intersect(a, b))``
    on word lists this short.
    """
    return f"len(list_filter({a}, lambda w: list_contains({b}, w)))"


def first_other(name: str, group: tuple[str, ...], attr: str) -> str:
    """SQL CTEs over ``k`` (``name_sub`` is a step): ``name_1`` holds each ``group``'s earliest
    answer ``f1`` and its ``attr`` ``a1``, ``name_2`` its earliest answer ``f2`` whose attr is not ``a1``.

    The first earlier answer whose attr differs from an answer's is then ``f1`` when its attr is
    not ``a1``, else ``f2``: hash aggregates instead of a running window, so no sort of the
    answers. NULL attrs take no part.
    """
    keys = ", ".join(group)
    on = " AND ".join(f"s.{g} = o.{g}" for g in group)
    return f"""{name}_sub AS (
                   SELECT {keys}, {attr}, min(aid) AS first FROM k WHERE {attr} IS NOT NULL GROUP BY ALL
               ), {name}_1 AS (
                   SELECT {keys}, arg_min({attr}, first) AS a1, min(first) AS f1 FROM {name}_sub GROUP BY ALL
               ), {name}_2 AS (
                   SELECT {", ".join("s." + g for g in group)}, min(s.first) AS f2
                   FROM {name}_sub s JOIN {name}_1 o ON {on} WHERE s.{attr} <> o.a1 GROUP BY ALL
               )"""


def ordered_string_agg(value: str, order: str, sep: str, where: str = "true") -> str:
    """SQL aggregate: ``string_agg(value, sep ORDER BY order)`` over the rows where ``where`` holds
    (NULL when there are none), as a sorted list of structs: DuckDB's ordered aggregate sorts
    every group apart and is about twice as slow here."""
    pairs = f"list({{'k': {order}, 'v': {value}}}) FILTER (WHERE {where} AND {value} IS NOT NULL)"
    return f"nullif(array_to_string(list_transform(list_sort({pairs}), lambda x: x.v), '{sep}'), '')"
