"""MTurk's value formats: times, rewards, approval rates and RequesterAnnotation.

Each format has one Python parser (the reference, used for XML and JSON answers and in tests)
and one SQL macro with the same meaning (used on whole CSV files inside DuckDB, where a Python
loop over 100K rows would be the bottleneck). ``tests/paragon_data/ingest/test_mturk_values.py``
checks that both agree on every example below.

Formats seen in real exports:

* times: Java's ``Date.toString`` in the requester's zone, ``"Wed Sep 14 20:25:02 PDT 2016"``,
  and, for ApprovalTime, ``"2016-09-24 10:47:53 UTC"``; API dumps carry ISO 8601
  (``"2016-09-24T10:47:53Z"``, ``"2016-09-24 10:47:53+00:00"``). All are stored as UTC
  ``TIMESTAMP`` values; a zone abbreviation not in :data:`ZONE_OFFSETS` gives NULL (the raw
  text is kept in the stored source file).
* rewards: ``"$0.20"`` -> 0.20 (USD).
* approval rates: ``"100% (15/15)"`` -> (1.0, 15, 15); ``"0% (0/0)"`` -> (NULL, 0, 0), since
  MTurk prints 0% for a worker without history.
* RequesterAnnotation: ``"paragon:simulated:<batch_id>"``, ``"paragon:serve:<batch_id>"`` from
  paragon's writers, ``"BatchId:138540;"`` from the Requester UI.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from datetime import datetime, timedelta
from decimal import Decimal, InvalidOperation

from paragon_data.mturk_format import JAVA_MONTHS, ZONE_OFFSETS  # one table of Java's zones and names
from paragon_data.mturk_format import java_date as format_java_time  # the writer's own format

__all__ = [
    "ZONE_OFFSETS",
    "Rate",
    "parse_time",
    "parse_reward",
    "parse_rate",
    "parse_annotation",
    "format_java_time",
    "sql_macros",
]

JAVA_TIME_RE = r"^[A-Za-z]{3} ([A-Za-z]{3}) +(\d{1,2}) (\d{1,2}):(\d{2}):(\d{2}) ([A-Za-z]{1,5}) (\d{4})$"
ISO_TIME_RE = r"^(\d{4})-(\d{2})-(\d{2})[T ](\d{2}):(\d{2}):(\d{2})(\.\d+)? ?(UTC|GMT|Z|[+-]\d{2}:?\d{2})?$"
REWARD_RE = r"^\$? *(\d+(\.\d+)?)$"
RATE_RE = r"^(\d+(\.\d+)?)% *\((\d+)/(\d+)\)$"
ANNOTATION_RE = r"^paragon:(serve|simulated):([A-Za-z0-9_-]+)"


def parse_time(text: str | None) -> datetime | None:
    """A naive UTC datetime from any MTurk time format; None for empty or unparseable text."""
    if text is None:
        return None
    text = text.strip()
    if not text:
        return None
    match = re.match(JAVA_TIME_RE, text)
    if match:
        month, day, hour, minute, second, zone, year = match.groups()
        if month.title() not in JAVA_MONTHS or zone.upper() not in ZONE_OFFSETS:
            return None
        local = datetime(int(year), JAVA_MONTHS.index(month.title()) + 1, int(day), int(hour), int(minute), int(second))
        return local - timedelta(hours=ZONE_OFFSETS[zone.upper()])
    match = re.match(ISO_TIME_RE, text)
    if match:
        year, month, day, hour, minute, second, fraction, zone = match.groups()
        value = datetime(int(year), int(month), int(day), int(hour), int(minute), int(second))
        if fraction:
            value += timedelta(microseconds=round(float(fraction) * 1_000_000))
        if zone and zone[0] in "+-":
            digits = zone[1:].replace(":", "")
            offset = timedelta(hours=int(digits[:2]), minutes=int(digits[2:]))
            value = value - offset if zone[0] == "+" else value + offset
        return value
    return None


def parse_reward(text: str | None) -> Decimal | None:
    """``"$0.20"`` -> Decimal("0.20"); None for empty or unparseable text."""
    match = re.match(REWARD_RE, (text or "").strip())
    if not match:
        return None
    try:
        return Decimal(match.group(1)).quantize(Decimal("0.01"))
    except InvalidOperation:
        return None


@dataclass(frozen=True)
class Rate:
    """An approval rate as MTurk prints it: the share (None without history) and its counts."""

    rate: float | None
    approved: int
    total: int


def parse_rate(text: str | None) -> Rate | None:
    """``"100% (15/15)"`` -> Rate(1.0, 15, 15); ``"0% (0/0)"`` -> Rate(None, 0, 0)."""
    match = re.match(RATE_RE, (text or "").strip())
    if not match:
        return None
    approved, total = int(match.group(3)), int(match.group(4))
    return Rate(approved / total if total else None, approved, total)


def parse_annotation(text: str | None) -> tuple[str | None, str | None]:
    """(channel, batch_id) from a paragon RequesterAnnotation, else (None, None)."""
    match = re.match(ANNOTATION_RE, (text or "").strip())
    return (match.group(1), match.group(2)) if match else (None, None)


def _sql_str(text: str) -> str:
    return "'" + text.replace("'", "''") + "'"


def sql_macros() -> str:
    """``CREATE OR REPLACE TEMP MACRO`` statements mirroring the parsers above.

    ``mturk_time(s)`` -> TIMESTAMP (UTC) (``mturk_time_or(fast, s)``: ``fast`` unless it is NULL
    and ``s`` is not), ``mturk_reward(s)`` -> DECIMAL(10, 2),
    ``mturk_rate(s)`` -> DOUBLE, ``mturk_rate_approved(s)`` / ``mturk_rate_total(s)`` -> INTEGER,
    ``mturk_channel(annotation)`` / ``mturk_batch(annotation)`` -> VARCHAR.
    """
    zones = ", ".join(f"{_sql_str(k)}: {float(v)}" for k, v in ZONE_OFFSETS.items())
    zone_whens = " ".join(f"WHEN {_sql_str(k)} THEN {float(v)}" for k, v in ZONE_OFFSETS.items())
    months = ", ".join(f"{_sql_str(m.upper())}: {i + 1}" for i, m in enumerate(JAVA_MONTHS))
    java, iso = _sql_str(JAVA_TIME_RE), _sql_str(ISO_TIME_RE)
    return f"""
CREATE OR REPLACE TEMP MACRO mturk_java_time(s) AS (
    CASE WHEN regexp_full_match(s, {java})
         AND MAP {{{zones}}}[upper(regexp_extract(s, {java}, 6))] IS NOT NULL
         AND MAP {{{months}}}[upper(regexp_extract(s, {java}, 1))] IS NOT NULL
    THEN make_timestamp(
            CAST(regexp_extract(s, {java}, 7) AS BIGINT),
            MAP {{{months}}}[upper(regexp_extract(s, {java}, 1))],
            CAST(regexp_extract(s, {java}, 2) AS BIGINT),
            CAST(regexp_extract(s, {java}, 3) AS BIGINT),
            CAST(regexp_extract(s, {java}, 4) AS BIGINT),
            CAST(regexp_extract(s, {java}, 5) AS DOUBLE))
         - to_microseconds(CAST(round(MAP {{{zones}}}[upper(regexp_extract(s, {java}, 6))] * 3600e6) AS BIGINT))
    END);
CREATE OR REPLACE TEMP MACRO mturk_iso_offset(z) AS (
    CASE WHEN z IS NULL OR z IN ('', 'UTC', 'GMT', 'Z') THEN 0
         ELSE (CASE WHEN z[1] = '-' THEN -1 ELSE 1 END)
              * (CAST(z[2:3] AS BIGINT) * 60 + CAST(right(replace(z, ':', ''), 2) AS BIGINT))
    END);
CREATE OR REPLACE TEMP MACRO mturk_iso_time(s) AS (
    CASE WHEN regexp_full_match(s, {iso})
    THEN make_timestamp(
            CAST(regexp_extract(s, {iso}, 1) AS BIGINT), CAST(regexp_extract(s, {iso}, 2) AS BIGINT),
            CAST(regexp_extract(s, {iso}, 3) AS BIGINT), CAST(regexp_extract(s, {iso}, 4) AS BIGINT),
            CAST(regexp_extract(s, {iso}, 5) AS BIGINT),
            CAST(regexp_extract(s, {iso}, 6) AS DOUBLE)
                + coalesce(TRY_CAST(nullif(regexp_extract(s, {iso}, 7), '') AS DOUBLE), 0))
         - to_minutes(mturk_iso_offset(nullif(regexp_extract(s, {iso}, 8), '')))
    END);
CREATE OR REPLACE TEMP MACRO mturk_zone_hours(z) AS (CASE z {zone_whens} END);
CREATE OR REPLACE TEMP MACRO mturk_java_time_fast(s) AS (
    try_strptime(s[1:19] || s[-5:], '%a %b %d %H:%M:%S %Y')
    - to_microseconds(CAST(round(mturk_zone_hours(upper(s[21:length(s) - 5])) * 3600e6) AS BIGINT)));
CREATE OR REPLACE TEMP MACRO mturk_time_trimmed(s) AS (
    CASE WHEN s = '' THEN NULL
         WHEN s[5] = '-' THEN mturk_iso_time(s)
         WHEN mturk_java_time_fast(s) IS NOT NULL THEN mturk_java_time_fast(s)
         ELSE mturk_java_time(s) END);
CREATE OR REPLACE TEMP MACRO mturk_time(s) AS (mturk_time_trimmed(trim(s)));
CREATE OR REPLACE TEMP MACRO mturk_time_or(fast, s) AS (
    CASE WHEN fast IS NOT NULL OR s IS NULL THEN fast ELSE mturk_time(s) END);
CREATE OR REPLACE TEMP MACRO mturk_reward(s) AS (
    TRY_CAST(nullif(regexp_extract(trim(coalesce(s, '')), {_sql_str(REWARD_RE)}, 1), '') AS DECIMAL(10, 2)));
CREATE OR REPLACE TEMP MACRO mturk_rate_approved(s) AS (
    TRY_CAST(nullif(regexp_extract(trim(coalesce(s, '')), {_sql_str(RATE_RE)}, 3), '') AS INTEGER));
CREATE OR REPLACE TEMP MACRO mturk_rate_total(s) AS (
    TRY_CAST(nullif(regexp_extract(trim(coalesce(s, '')), {_sql_str(RATE_RE)}, 4), '') AS INTEGER));
CREATE OR REPLACE TEMP MACRO mturk_rate(s) AS (
    CAST(mturk_rate_approved(s) AS DOUBLE) / nullif(mturk_rate_total(s), 0));
CREATE OR REPLACE TEMP MACRO mturk_rate_parts(s) AS (
    regexp_extract(trim(coalesce(s, '')), {_sql_str(RATE_RE)}, ['share', 'fraction', 'approved', 'total']));
CREATE OR REPLACE TEMP MACRO mturk_rate_of(parts) AS (
    TRY_CAST(nullif(parts.approved, '') AS INTEGER) / nullif(TRY_CAST(nullif(parts.total, '') AS INTEGER), 0));
CREATE OR REPLACE TEMP MACRO mturk_channel(a) AS (
    nullif(regexp_extract(trim(coalesce(a, '')), {_sql_str(ANNOTATION_RE)}, 1), ''));
CREATE OR REPLACE TEMP MACRO mturk_batch(a) AS (
    nullif(regexp_extract(trim(coalesce(a, '')), {_sql_str(ANNOTATION_RE)}, 2), ''));
"""


def dominant_time_format(samples: list[str]) -> tuple[str, float] | None:
    """(strptime format, zone hours) that parses most of ``samples``, for a fast path in SQL.

    A file's time columns nearly always share one format and zone; rows that do not match it
    fall back to the general ``mturk_time`` macro.
    """
    counts: dict[tuple[str, float], int] = {}
    for text in samples:
        text = text.strip()
        match = re.match(JAVA_TIME_RE, text)
        if match and match.group(6).upper() in ZONE_OFFSETS and len(match.group(2)) == 2:
            zone = match.group(6)
            key = (f"%a %b %d %H:%M:%S {zone} %Y", float(ZONE_OFFSETS[zone.upper()]))
        elif re.match(r"^\d{4}-\d{2}-\d{2} \d{2}:\d{2}:\d{2} UTC$", text):
            key = ("%Y-%m-%d %H:%M:%S UTC", 0.0)
        else:
            continue
        counts[key] = counts.get(key, 0) + 1
    return max(counts, key=counts.get) if counts else None


def sql_fast_time(column: str, samples: list[str]) -> str:
    """SQL for the UTC time of ``column`` (an expression) in the samples' dominant format, NULL in
    any other; ``mturk_time_or(fast, column)`` completes it with the general macro.

    The two are apart so that the fast value is a column when the fallback reads it: the
    general macro is large, and inline (``coalesce(fast, mturk_time(s))``) it cost four times
    the strptime on every row, empty ones included.
    """
    fast = dominant_time_format(samples)
    if fast is None:
        return "CAST(NULL AS TIMESTAMP)"
    fmt, hours = fast
    return f"try_strptime({column}, {_sql_str(fmt)}) - to_microseconds({round(hours * 3600e6)})"
