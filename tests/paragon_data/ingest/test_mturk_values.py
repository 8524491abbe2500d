"""MTurk value formats: the Python parsers and the SQL macros agree on every example."""

from __future__ import annotations

from datetime import datetime
from decimal import Decimal

import duckdb
import pytest

from paragon_data.ingest.mturk_values import (
    Rate,
    format_java_time,
    parse_annotation,
    parse_rate,
    parse_reward,
    parse_time,
    sql_fast_time,
    sql_macros,
)

TIMES = {
    "Wed Sep 14 20:25:02 PDT 2016": datetime(2016, 9, 15, 3, 25, 2),
    "Thu Feb 12 00:21:55 PST 2015": datetime(2015, 2, 12, 8, 21, 55),
    "Thu Feb 12 00:17:12 GMT 2015": datetime(2015, 2, 12, 0, 17, 12),
    "Mon Dec  4 11:14:58 PST 2023": datetime(2023, 12, 4, 19, 14, 58),
    "Wed Sep 14 20:25:02 UTC 2016": datetime(2016, 9, 14, 20, 25, 2),
    "2016-09-24 10:47:53 UTC": datetime(2016, 9, 24, 10, 47, 53),
    "2016-09-24T10:47:53Z": datetime(2016, 9, 24, 10, 47, 53),
    "2016-09-24 10:47:53+02:00": datetime(2016, 9, 24, 8, 47, 53),
    "2016-09-24T10:47:53.250-07:30": datetime(2016, 9, 24, 18, 17, 53, 250000),
    "": None,
    "garbage": None,
    "Wed Sep 14 20:25:02 XYZ 2016": None,
}


@pytest.fixture(scope="module")
def con():
    connection = duckdb.connect()
    connection.execute(sql_macros())
    yield connection
    connection.close()


@pytest.mark.parametrize("text", sorted(TIMES))
def test_times_python_and_sql_agree(con, text) -> None:
    assert parse_time(text) == TIMES[text]
    assert con.execute("SELECT mturk_time(?)", [text]).fetchone()[0] == TIMES[text]
    fast = sql_fast_time("t", [text, "Wed Sep 14 20:25:02 PDT 2016"])  # the fast path of a PDT file
    query = f"SELECT mturk_time_or({fast}, t) FROM (SELECT nullif(trim(CAST(? AS VARCHAR)), '') AS t)"
    assert con.execute(query, [text]).fetchone()[0] == TIMES[text]


def test_java_time_round_trip() -> None:
    t = datetime(2026, 3, 1, 9, 5, 7)
    assert format_java_time(t) == "Sun Mar 01 09:05:07 UTC 2026"
    assert parse_time(format_java_time(t)) == t


@pytest.mark.parametrize(
    "text, value", [("$0.20", Decimal("0.20")), ("$0.00", Decimal("0.00")), ("$12", Decimal("12.00")), ("x", None)]
)
def test_rewards(con, text, value) -> None:
    assert parse_reward(text) == value
    assert con.execute("SELECT mturk_reward(?)", [text]).fetchone()[0] == value


@pytest.mark.parametrize(
    "text, rate",
    [("100% (15/15)", Rate(1.0, 15, 15)), ("0% (0/0)", Rate(None, 0, 0)), ("50% (1/2)", Rate(0.5, 1, 2))],
)
def test_rates(con, text, rate) -> None:
    assert parse_rate(text) == rate
    got = con.execute("SELECT mturk_rate(?), mturk_rate_approved(?), mturk_rate_total(?)", [text] * 3).fetchone()
    assert got == (rate.rate, rate.approved, rate.total)
    assert parse_rate("n/a") is None


def test_annotations(con) -> None:
    assert parse_annotation("paragon:simulated:b0123abcd") == ("simulated", "b0123abcd")
    assert parse_annotation("paragon:serve:b0123abcd") == ("serve", "b0123abcd")
    assert parse_annotation("BatchId:138540;") == (None, None)
    got = con.execute("SELECT mturk_channel(?), mturk_batch(?)", ["paragon:serve:b0123abcd"] * 2).fetchone()
    assert got == ("serve", "b0123abcd")
