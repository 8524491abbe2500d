"""The verification round's scoring: clicks to table metres, success, ingest and the summaries QC
and reports read.

A verify HIT (``hit_batches.kind = 'verify'``, units in ``verify_units``) shows a before image
and an instruction; the verifier clicks where the object should go (``click_x_k``,
``click_y_k`` in the before image's own pixels: origin top-left, x right, y down) or answers
``cannot_follow`` / ``several_fit`` (``verdict_k``), with an optional ``reason_k``.

**Scoring.** A click is turned into table metres through the scene's stored camera
(``Camera.pixel_to_table``: the pixel's ray meets the table plane at ``TABLE_TOP_Z``); it is
``on_table`` when that point lies inside the scene's workspace bounds (where placements may
go), and ``success`` when the task's program holds there (``programs.holds`` for one point:
every relation, each within 0.4 m of its references, a relation to an ambiguous reference
holding when it holds for any object the reference matches). The placement rules (on the table,
clear of other objects) are not part of success, as for the model; ``on_table`` stands beside it.

**Ingest** (``stage_verify_rows``, ``load_verifications``, called by ``paragon_data.ingest.load``
inside its transaction): a row of a results file whose batch (answer or Input ``batch_id``, the
paragon RequesterAnnotation, or its HIT in ``verify_units``) is a verify batch gives one
``verifications`` row per unit of its HIT, with its provenance (file sha256, row number). A
re-ingest replaces the assignment's rows (idempotent; a changed version updates them, the first
``ingested_at`` is kept). A unit whose fields are bad (no or unknown verdict, ``placed`` without
a click, a click outside the image or not a number) goes to ``ingest_quarantine`` with the
reason; a verifier who wrote the instruction (WorkerId = the unit's author) is stored with
``self_verification = true`` and never counted.

**Summaries** (``prepare_qc``: temporary tables QC joins): per instruction, how many counted
verifiers followed it (self-verifications and verifiers whose gold record flags them aside); per
worker, their verify gold units and how often their own instructions were followed; per verify
assignment, its failed gold units and self-verifications. The policy QC applies to them is
stated here too (``WAIVABLE_RULES``, ``assignment_decision_sql``).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from datetime import datetime
from typing import Any, Callable

import duckdb
import numpy as np
import pyarrow as pa

from paragon_data import scratch
from paragon_data.camera import Camera
from paragon_data.feedback import NOT_FOLLOWED
from paragon_data.ingest.parse import ROW, STAGE
from paragon_data.programs import Program, holds
from paragon_data.relations import Frame, Layout
from paragon_data.workspace import table_exists

__all__ = [
    "VERDICTS",
    "WAIVABLE_RULES",
    "NOT_FOLLOWED_RULE",
    "TaskGeometry",
    "ClickScore",
    "click_to_table",
    "score_click",
    "score_clicks",
    "load_geometry",
    "stage_verify_rows",
    "load_verifications",
    "prepare_qc",
    "QC_TABLES",
    "waived_failures_sql",
    "assignment_decision_sql",
    "verification_counts",
    "human_success",
    "unfollowed_instructions",
]

VERDICTS = ("placed", "cannot_follow", "several_fit")
UNIT_FIELDS = ("click_x", "click_y", "verdict", "reason", "seconds")

# Wording rules a successful verification overrules: they guess from the words whether a person
# could act on the instruction, and people acting on it settle that. The rules left out stay
# whatever the verifiers did: ``off_topic`` / ``off_topic_semantic`` (about another pair or no
# place at all), ``empty``, and the copying rules ``duplicate``, ``near_duplicate`` and
# ``copy_of_example`` (work not done, however followable the copied text is).
WAIVABLE_RULES: tuple[str, ...] = (
    "too_short",
    "too_long",
    "not_english",
    "missing_target",
    "mentions_unseen",
    "too_fast",
    "failed_gold",
    "gold_unread",
    "model_check",
)

# The review-level flag of an instruction no verifier could follow (``waived_failures_sql``).
NOT_FOLLOWED_RULE = "not_followed"

# Temporary tables ``prepare_qc`` makes (QC drops them after its run).
QC_TABLES = ("qc_verify_instructions", "qc_verify_workers", "qc_verify_assignments")


# --------------------------------------------------------------------------------------------
# Clicks to the table, and their success


@dataclass(frozen=True)
class TaskGeometry:
    """What scoring a click on one task needs: its program, its scene's layout and camera."""

    program: Program
    layout: Layout
    camera: Camera


@dataclass(frozen=True)
class ClickScore:
    """One click scored: where it lands on the table plane (None when its ray misses the plane),
    whether inside the workspace bounds, and whether the program holds there."""

    table_x: float | None
    table_y: float | None
    on_table: bool
    success: bool


def click_to_table(camera: Camera, u: float, v: float) -> np.ndarray | None:
    """World (x, y) ``(2,)`` where the ray of pixel (u, v) meets the table plane, or None when it
    points above the horizon (or along the plane)."""
    try:
        return camera.pixel_to_table(np.array([[u, v]], float))[0, :2]
    except ValueError:
        return None


def score_click(geometry: TaskGeometry, u: float, v: float) -> ClickScore:
    """Score a click at pixel (u, v) of the task's before image (module doc)."""
    if click_to_table(geometry.camera, u, v) is None:
        return ClickScore(None, None, False, False)
    return score_clicks(geometry, np.array([[u, v]]))[0]


def score_clicks(geometry: TaskGeometry, pixels: np.ndarray) -> list[ClickScore]:
    """``score_click`` of every pixel ``(N, 2)`` of one task, in one pass over the camera and
    the program."""
    pixels = np.asarray(pixels, float).reshape(-1, 2)
    try:
        points = geometry.camera.pixel_to_table(pixels)[:, :2]  # (N, 2)
    except ValueError:  # a ray misses the table plane: score each alone
        return [score_click(geometry, u, v) for u, v in pixels]
    xmin, xmax, ymin, ymax = geometry.layout.bounds
    inside = (points[:, 0] >= xmin) & (points[:, 0] <= xmax) & (points[:, 1] >= ymin) & (points[:, 1] <= ymax)
    success = holds(geometry.program, points, geometry.layout)
    return [ClickScore(float(x), float(y), bool(i), bool(ok)) for (x, y), i, ok in zip(points, inside, success)]


def load_geometry(con: duckdb.DuckDBPyConnection, task_ids: list[str]) -> dict[str, TaskGeometry]:
    """The geometry of each task in ``task_ids`` that has a scene (tasks, scenes, objects)."""
    if not task_ids:
        return {}
    rows = con.execute(
        """SELECT t.task_id, t.program, s.camera, s.frame_right, s.frame_away, s.workspace_bounds,
                  list(o.x ORDER BY o.obj_index), list(o.y ORDER BY o.obj_index),
                  list(o.footprint_radius ORDER BY o.obj_index)
           FROM tasks t JOIN scenes s USING (scene_id) JOIN objects o ON o.scene_id = t.scene_id
           WHERE t.task_id IN (SELECT unnest(?::VARCHAR[]))
           GROUP BY ALL""",
        [sorted(set(task_ids))],
    ).fetchall()
    out = {}
    for task_id, program, camera, right, away, bounds, xs, ys, radii in rows:
        layout = Layout(
            centres=np.stack([np.asarray(xs, float), np.asarray(ys, float)], axis=-1),
            radii=np.asarray(radii, float),
            frame=Frame(right=tuple(right), away=tuple(away)),
            bounds=tuple(bounds),
        )
        out[task_id] = TaskGeometry(Program.from_json(program), layout, Camera.from_json(camera))
    return out


# --------------------------------------------------------------------------------------------
# Ingest


def stage_verify_rows(con: duckdb.DuckDBPyConnection) -> None:
    """``ingest_verify_rows`` (a scratch table): the rows of ``ingest_rows`` that answer a verify
    batch, with their batch, HIT and the number of units of that HIT (0 for an unknown HIT)."""
    if not (table_exists(con, "verify_units") and table_exists(con, "hit_batches")):
        scratch.keep(
            con,
            "ingest_verify_rows",
            "SELECT 0 AS _row_number, ''::VARCHAR AS batch_id, ''::VARCHAR AS hit_id, 0 AS n_units WHERE false",
        )
        return
    scratch.keep(
        con,
        "ingest_verify_rows",
        """WITH r AS (
               SELECT _row_number, coalesce(_answer_hit, _input_hit, hit_id) AS hit_id,
                      coalesce(_answer_batch, _input_batch, _annotation_batch) AS given_batch
               FROM ingest_rows WHERE assignment_id IS NOT NULL
           ), u AS (SELECT hit_id, min(batch_id) AS batch_id, count(*) AS n_units FROM verify_units GROUP BY 1)
           SELECT r._row_number, coalesce(r.given_batch, u.batch_id) AS batch_id, r.hit_id,
                  coalesce(u.n_units, 0) AS n_units
           FROM r LEFT JOIN u USING (hit_id)
           WHERE coalesce(r.given_batch, u.batch_id) IN (SELECT batch_id FROM hit_batches WHERE kind = 'verify')""",
    )


@dataclass
class VerifyLoad:
    """What loading one file's verify rows did."""

    verifications: int = 0  # verifications of this file's assignments now stored
    verifications_new: int = 0
    quarantined: int = 0


@dataclass(frozen=True)
class _Unit:
    task_id: str
    answer_id: str | None
    gold: bool
    author: str | None


def _number(text: Any) -> float | None:
    """A click coordinate or seconds as a finite float; None when empty; NaN when not a number."""
    if text is None or (isinstance(text, str) and not text.strip()):
        return None
    try:
        value = float(text)
    except (TypeError, ValueError):
        return math.nan
    return value if math.isfinite(value) else math.nan


def _answer_fields(con: duckdb.DuckDBPyConnection, columns: list[str], row_numbers: list[int]) -> dict[int, dict]:
    """Per staged row, its ``Answer.*`` fields: flattened columns, overridden by the
    ``Answer.taskAnswers`` JSON where it gives a field (as write answers are read)."""
    answer_cols = [c for c in columns if c.startswith("Answer.")]
    if not row_numbers or not answer_cols:
        return {n: {} for n in row_numbers}
    select = ", ".join('"' + c.replace('"', '""') + '"' for c in answer_cols)
    rows = con.execute(
        f"SELECT {ROW}, {select} FROM {STAGE} WHERE {ROW} IN (SELECT unnest(?::INTEGER[]))",
        [row_numbers],
    ).fetchall()
    out: dict[int, dict] = {}
    for number, *values in rows:
        fields = {c[len("Answer.") :]: v for c, v in zip(answer_cols, values) if c != "Answer.taskAnswers"}
        raw = dict(zip(answer_cols, values)).get("Answer.taskAnswers")
        try:
            parsed = json.loads(raw) if raw and raw.strip() else None
        except ValueError:
            parsed = None
        if isinstance(parsed, list):
            parsed = parsed[0] if parsed else None
        if isinstance(parsed, dict):
            fields.update({k: v for k, v in parsed.items() if v is not None and v != ""})
        out[number] = fields
    return out


def _shown(value: Any, most: int = 40) -> str:
    """A worker's value quoted for a quarantine reason, cut to ``most`` characters."""
    text = str(value)
    return repr(text if len(text) <= most else text[:most] + "...")


def _unit_row(
    fields: dict, k: int, unit: _Unit, geometry: TaskGeometry | None
) -> tuple[dict[str, Any] | None, str | None]:
    """(the verification's scored columns, None) or (None, why unit k is quarantined)."""
    verdict = str(fields.get(f"verdict_{k}") or "").strip()
    if verdict not in VERDICTS:
        given = _shown(verdict) if verdict else "empty"
        return None, f"unit {k}: verdict_{k} is {given}, not one of {', '.join(VERDICTS)}"
    seconds = _number(fields.get(f"seconds_{k}"))
    reason = fields.get(f"reason_{k}")
    row: dict[str, Any] = dict(
        verdict=verdict,
        reason=None if reason is None or reason == "" else str(reason),
        click_u=None, click_v=None, table_x=None, table_y=None, on_table=None, success=None,
        seconds=None if seconds is None or math.isnan(seconds) else seconds,
    )  # fmt: skip
    if verdict != "placed":
        return row, None
    u, v = _number(fields.get(f"click_x_{k}")), _number(fields.get(f"click_y_{k}"))
    if u is None or v is None:
        return None, f"unit {k}: verdict placed but no click (click_x_{k}, click_y_{k} empty)"
    if math.isnan(u) or math.isnan(v):
        shown = f"{_shown(fields.get(f'click_x_{k}'))}, {_shown(fields.get(f'click_y_{k}'))}"
        return None, f"unit {k}: click ({shown}) is not a number"
    if geometry is None:
        return None, f"unit {k}: task {unit.task_id} has no scene to score the click against"
    width, height = geometry.camera.width, geometry.camera.height
    if not (0 <= u <= width and 0 <= v <= height):
        return None, f"unit {k}: click ({u:g}, {v:g}) lies outside the {width}x{height} before image"
    row.update(click_u=u, click_v=v)  # scored with the task's other clicks (_score_rows)
    return row, None


def _score_rows(rows: list[dict[str, Any]], geometry: dict[str, TaskGeometry]) -> None:
    """Fill ``table_x``, ``table_y``, ``on_table`` and ``success`` of the placed rows, a task at a time."""
    by_task: dict[str, list[dict[str, Any]]] = {}
    for row in rows:
        if row["click_u"] is not None:
            by_task.setdefault(row["task_id"], []).append(row)
    for task, placed in by_task.items():
        pixels = np.array([(r["click_u"], r["click_v"]) for r in placed])
        for row, score in zip(placed, score_clicks(geometry[task], pixels)):
            row.update(table_x=score.table_x, table_y=score.table_y, on_table=score.on_table, success=score.success)


_COLUMNS = (
    "verification_id", "assignment_id", "hit_id", "batch_id", "position", "task_id", "answer_id", "gold",
    "worker_id", "verdict", "reason", "click_u", "click_v", "table_x", "table_y", "on_table", "success",
    "self_verification", "seconds", "source", "channel", "file_sha256", "row_number", "ingested_at",
)  # fmt: skip
_TYPES = {
    "position": pa.int32(), "gold": pa.bool_(), "click_u": pa.float64(), "click_v": pa.float64(),
    "table_x": pa.float64(), "table_y": pa.float64(), "on_table": pa.bool_(), "success": pa.bool_(),
    "self_verification": pa.bool_(), "seconds": pa.float64(), "row_number": pa.int32(),
    "ingested_at": pa.timestamp("us"),
}  # fmt: skip


def load_verifications(
    con: duckdb.DuckDBPyConnection,
    columns: list[str],
    file_sha256: str,
    now: datetime,
    line_numbers: str,
    old_quarantine: str,
) -> VerifyLoad:
    """Store the verifications of this file's current verify rows (module doc), inside the
    caller's transaction, after its assignments are stored and its old quarantine entries for
    them removed.

    Args:
        columns: the staged file's columns.
        line_numbers: a table ``(_row_number, _line_number)`` of the staged rows.
        old_quarantine: a table ``(quarantine_key, position, quarantined_at)`` of the entries the
            caller removed, so a unit quarantined again keeps its first time.
    """
    rows = con.execute(
        """SELECT v._row_number, v.batch_id, v.hit_id, c.assignment_id, c.worker_id, c.source, c.channel
           FROM ingest_verify_rows v JOIN ingest_current c USING (_row_number)
           WHERE c._outcome IN ('new', 'updated', 'unchanged') ORDER BY 1"""
    ).fetchall()
    result = VerifyLoad()
    if not rows:
        return result
    assignments = [r[3] for r in rows]
    first_seen = dict(
        con.execute(
            "SELECT verification_id, ingested_at FROM verifications "
            "WHERE assignment_id IN (SELECT unnest(?::VARCHAR[]))",
            [assignments],
        ).fetchall()
    )
    con.execute("DELETE FROM verifications WHERE assignment_id IN (SELECT unnest(?::VARCHAR[]))", [assignments])
    units: dict[str, dict[int, _Unit]] = {}
    for hit, position, task, answer, gold, author in con.execute(
        """SELECT hit_id, position, task_id, answer_id, gold, author_worker_id FROM verify_units
           WHERE hit_id IN (SELECT unnest(?::VARCHAR[]))""",
        [sorted({r[2] for r in rows if r[2]})],
    ).fetchall():
        units.setdefault(hit, {})[position] = _Unit(task, answer, bool(gold), author)
    geometry = load_geometry(con, [u.task_id for hit in units.values() for u in hit.values()])
    fields_of = _answer_fields(con, columns, [r[0] for r in rows])

    stored: list[dict[str, Any]] = []
    quarantine: list[tuple[str, int, str | None, str, int]] = []
    for number, batch, hit, assignment, worker, source, channel in rows:
        hit_units = units.get(hit or "", {})
        if not hit_units:
            quarantine.append(
                (assignment, 0, None, f"HIT {hit} is not a HIT of verify batch {batch} (verify_units)", number)
            )
            continue
        for k, unit in sorted(hit_units.items()):
            row, why = _unit_row(fields_of.get(number, {}), k, unit, geometry.get(unit.task_id))
            if why is not None:
                quarantine.append((assignment, k, unit.task_id, why, number))
                continue
            vid = f"{assignment}-{k}"
            row.update(
                verification_id=vid, assignment_id=assignment, hit_id=hit, batch_id=batch, position=k,
                task_id=unit.task_id, answer_id=unit.answer_id, gold=unit.gold, worker_id=worker,
                self_verification=bool(worker is not None and unit.author is not None and worker == unit.author),
                source=source, channel=channel, file_sha256=file_sha256, row_number=number,
                ingested_at=first_seen.get(vid, now),
            )  # fmt: skip
            stored.append(row)
    _score_rows(stored, geometry)
    if stored:
        table = pa.table({c: pa.array([r[c] for r in stored], type=_TYPES.get(c, pa.string())) for c in _COLUMNS})
        scratch.register(con, "ingest_verifications", table)
        try:
            con.execute(f"INSERT INTO verifications SELECT {', '.join(_COLUMNS)} FROM ingest_verifications")
        finally:
            scratch.drop(con, "ingest_verifications")
    if quarantine:
        key, position, task, reason, number = (list(c) for c in zip(*quarantine))
        con.execute(
            f"""INSERT INTO ingest_quarantine
                SELECT q.key, q.position, q.key, q.task, q.reason, NULL, ?, q.number, l._line_number,
                       coalesce(o.quarantined_at, ?)
                FROM (SELECT unnest(?::VARCHAR[]) AS key, unnest(?::INTEGER[]) AS position,
                             unnest(?::VARCHAR[]) AS task, unnest(?::VARCHAR[]) AS reason,
                             unnest(?::INTEGER[]) AS number) q
                JOIN {line_numbers} l ON l._row_number = q.number
                LEFT JOIN {old_quarantine} o ON o.quarantine_key = q.key AND o.position = q.position""",
            [file_sha256, now, key, position, task, reason, number],
        )
    result.verifications = len(stored)
    result.verifications_new = sum(1 for r in stored if r["verification_id"] not in first_seen)
    result.quarantined = len(quarantine)
    return result


# --------------------------------------------------------------------------------------------
# What QC reads


# A verification that failed: a placement where the program does not hold, or "cannot follow".
# "several places fit" is neither a success nor a failure of the instruction: it says it is vague.
def _failed(alias: str = "") -> str:
    """SQL: the verification (columns qualified by ``alias``) failed."""
    a = f"{alias}." if alias else ""
    return f"({a}verdict = 'cannot_follow' OR ({a}verdict = 'placed' AND NOT {a}success))"


def prepare_qc(con: duckdb.DuckDBPyConnection, min_verifications: int, unreliable: Callable[[int, int], bool]) -> None:
    """The temporary tables ``QC_TABLES`` of the stored verifications. Self-verifications never
    count; nor, for instructions and writers, do verifiers whose verify gold record
    ``unreliable(placed right, placed wrong)`` judges unreliable (QC's posterior test): a
    verifier who misplaces gold units would make good instructions look unfollowable.

    * ``qc_verify_instructions``: per verified instruction (answer_id), ``v_n`` counted
      verifications, ``v_followed`` successes, ``v_failed`` failures; ``v_majority`` when at least
      ``min_verifications`` verified it and more than half followed it; ``v_unfollowable`` when at
      least ``min_verifications`` verified it and every one failed.
    * ``qc_verify_workers``: per worker, as a verifier (verify assignments, verifications, gold
      units placed right ``vg_passed`` and wrong ``vg_missed``, median seconds per unit) and as a
      writer (``n_verified`` counted verifications of their instructions, ``n_followed`` successes).
    * ``qc_verify_assignments``: per assignment of a verify batch, units stored, gold units
      failed and self-verified units (their positions).
    """
    excluded = [
        worker
        for worker, passed, missed in con.execute(
            f"""SELECT worker_id, count(*) FILTER (WHERE gold AND success), count(*) FILTER (WHERE gold AND {_failed()})
                FROM verifications WHERE worker_id IS NOT NULL GROUP BY 1"""
        ).fetchall()
        if unreliable(passed, missed)
    ]
    counted = """(SELECT * FROM verifications
                  WHERE NOT gold AND NOT self_verification AND answer_id IS NOT NULL
                    AND coalesce(worker_id NOT IN (SELECT unnest(?::VARCHAR[])), true))"""
    con.execute(
        f"""CREATE OR REPLACE TEMP TABLE qc_verify_instructions AS
            SELECT answer_id, count(*) AS v_n, count(*) FILTER (WHERE success) AS v_followed,
                   count(*) FILTER (WHERE {_failed()}) AS v_failed,
                   count(*) >= {int(min_verifications)} AND 2 * count(*) FILTER (WHERE success) > count(*)
                       AS v_majority,
                   count(*) >= {int(min_verifications)} AND count(*) FILTER (WHERE {_failed()}) = count(*)
                       AS v_unfollowable
            FROM {counted} GROUP BY 1""",
        [excluded],
    )
    con.execute(
        f"""CREATE OR REPLACE TEMP TABLE qc_verify_workers AS
            WITH v AS (
                SELECT worker_id, any_value(source) AS source, count(DISTINCT assignment_id) AS v_assignments,
                       count(*) FILTER (WHERE NOT self_verification) AS n_verifications,
                       count(*) FILTER (WHERE gold AND success) AS vg_passed,
                       count(*) FILTER (WHERE gold AND {_failed()}) AS vg_missed,
                       median(seconds) AS v_median_seconds
                FROM verifications WHERE worker_id IS NOT NULL GROUP BY 1
            ), w AS (
                SELECT a.worker_id, any_value(a.source) AS source, count(*) AS n_verified,
                       count(*) FILTER (WHERE v.success) AS n_followed
                FROM {counted} v JOIN answers a USING (answer_id)
                WHERE a.worker_id IS NOT NULL GROUP BY 1
            )
            SELECT worker_id, coalesce(v.source, w.source) AS source, coalesce(v_assignments, 0) AS v_assignments,
                   coalesce(n_verifications, 0) AS n_verifications, coalesce(vg_passed, 0) AS vg_passed,
                   coalesce(vg_missed, 0) AS vg_missed, v_median_seconds,
                   coalesce(n_verified, 0) AS n_verified, coalesce(n_followed, 0) AS n_followed
            FROM v FULL JOIN w USING (worker_id)""",
        [excluded],
    )
    con.execute(
        f"""CREATE OR REPLACE TEMP TABLE qc_verify_assignments AS
            SELECT s.assignment_id, count(v.verification_id) AS va_units,
                   count(*) FILTER (WHERE v.gold AND {_failed("v")}) AS va_gold_failed,
                   list(v.position ORDER BY v.position) FILTER (WHERE v.self_verification) AS va_self
            FROM assignments s JOIN hit_batches b ON b.batch_id = s.batch_id AND b.kind = 'verify'
            LEFT JOIN verifications v USING (assignment_id)
            GROUP BY 1"""
    )


def waived_failures_sql(failures: str) -> str:
    """SQL of an answer's failure list (``failures``, a list of ``{rule, action, reason}``) once
    its verifications are read (columns of ``qc_verify_instructions`` joined as ``v``): followed
    by a majority, the ``WAIVABLE_RULES`` failures are dropped; followed by nobody, a review-level
    ``not_followed`` failure with ``NOT_FOLLOWED`` and the counts is added."""
    waivable = "[" + ", ".join(f"'{r}'" for r in WAIVABLE_RULES) + "]"
    reason = NOT_FOLLOWED.replace("'", "''")
    return (
        f"(CASE WHEN coalesce(v.v_majority, false) "
        f"THEN list_filter({failures}, lambda f: NOT list_contains({waivable}, f.rule)) ELSE {failures} END"
        f" || CASE WHEN coalesce(v.v_unfollowable, false) THEN [{{'rule': '{NOT_FOLLOWED_RULE}', 'action': 'review', "
        f"'reason': '{reason} (' || v.v_failed || ' of ' || v.v_n || ' verifiers failed)'}}] ELSE [] END)"
    )


def assignment_decision_sql(min_gold: int, confidence: float) -> tuple[str, str]:
    """(decision, reasons) SQL of a verify assignment, over the columns of ``qc_verify_assignments``
    (``va_*``), the verifier's evidence (``vg_passed``, ``vg_missed``, ``p_misplacing``: the
    posterior probability that their verify-gold accuracy is under the threshold), ``quarantine``,
    ``flagged`` and ``flag_reasons``.

    Rejected only on strong evidence, as writers are: a gold unit of this assignment placed wrong
    *and* the verifier's gold record below the threshold with probability over ``confidence``
    (after at least ``min_gold`` gold units). Reviewed when a gold unit failed, a unit was
    quarantined or self-verified, nothing could be stored, or the worker is flagged. Approved
    otherwise.
    """
    strong = f"(va_gold_failed > 0 AND vg_passed + vg_missed >= {int(min_gold)} AND p_misplacing > {float(confidence)})"
    decision = (
        f"CASE WHEN {strong} THEN 'reject' "
        "WHEN va_units = 0 OR va_gold_failed > 0 OR len(coalesce(va_self, [])) > 0 OR quarantine IS NOT NULL "
        "OR coalesce(flagged, false) THEN 'review' ELSE 'approve' END"
    )
    reasons = (
        "concat_ws(' | ', "
        "CASE WHEN va_units = 0 THEN 'no unit could be stored' END, "
        "CASE WHEN va_gold_failed > 0 "
        "THEN va_gold_failed || ' gold unit(s) not placed where the program holds' END, "
        "CASE WHEN len(coalesce(va_self, [])) > 0 THEN 'verified own instruction at unit(s) ' "
        "|| array_to_string(va_self, ', ') || ' (not counted)' END, "
        "CASE WHEN quarantine IS NOT NULL THEN 'quarantined: ' || quarantine END, "
        "CASE WHEN flagged THEN 'worker flagged: ' || flag_reasons END)"
    )
    return decision, reasons


def verification_counts(con: duckdb.DuckDBPyConnection) -> dict[str, int]:
    """Counts for QC's summary, from ``prepare_qc``'s tables and the stored verifications."""
    row = con.execute(
        """SELECT (SELECT count(*) FROM verifications),
                  (SELECT count(*) FROM verifications WHERE self_verification),
                  (SELECT count(*) FROM qc_verify_assignments),
                  (SELECT count(*) FROM qc_verify_instructions),
                  (SELECT count(*) FILTER (WHERE v_majority) FROM qc_verify_instructions),
                  (SELECT count(*) FILTER (WHERE v_unfollowable) FROM qc_verify_instructions)"""
    ).fetchone()
    keys = ("verifications", "self_verifications", "verify_assignments", "instructions_verified",
            "instructions_followed", "instructions_unfollowable")  # fmt: skip
    return dict(zip(keys, (int(v) for v in row)))


# --------------------------------------------------------------------------------------------
# What reports read


def human_success(con: duckdb.DuckDBPyConnection, split: str | None, writers: tuple[str, ...] | None) -> list[tuple]:
    """(task_id, category, comp_star, ambiguous, success 0/1, verifier source) of every counted
    verification of one data selection: instructions collected from ``writers`` (answer sources:
    ``human``, ``simulated``), their scenes in the human split ``split``; or, with ``writers``
    None, the tasks' own templated instructions (the verify gold units) of tasks in ``split``.
    ``cannot_follow`` and ``several_fit`` count as not followed; ``split`` None takes every one."""
    if not table_exists(con, "verifications"):
        return []
    if writers is not None:
        where = "NOT v.gold AND NOT v.self_verification AND list_contains(?::VARCHAR[], a.source)"
        split_of = "(SELECT h.split FROM human_split_scenes h WHERE h.scene_id = t.scene_id)"
        params: list[Any] = [list(writers)]
    else:
        where, split_of, params = "v.gold", "t.split", []
    return con.execute(
        f"""SELECT v.task_id, t.category, t.comp_star, t.ambiguous, CAST(coalesce(v.success, false) AS INTEGER),
                   v.source
            FROM verifications v JOIN tasks t USING (task_id) LEFT JOIN answers a USING (answer_id)
            WHERE {where} AND (?::VARCHAR IS NULL OR {split_of} = ?)
            ORDER BY v.verification_id""",
        [*params, split, split],
    ).fetchall()


def unfollowed_instructions(con: duckdb.DuckDBPyConnection, min_verifications: int, limit: int) -> list[dict[str, Any]]:
    """Instructions no counted verifier could follow (at least ``min_verifications`` tried, every
    one failed: QC's ``not_followed``), with
    the verifiers' verdicts and reasons as written (untrusted text: escape it where shown)."""
    if not table_exists(con, "verifications"):
        return []
    rows = con.execute(
        f"""SELECT a.answer_id, a.task_id, a.text, a.source, count(*) AS n,
                   list(v.verdict ORDER BY v.verification_id), list(v.reason ORDER BY v.verification_id)
            FROM verifications v JOIN answers a USING (answer_id)
            WHERE NOT v.gold AND NOT v.self_verification
            GROUP BY ALL
            HAVING count(*) >= ? AND count(*) FILTER (WHERE {_failed("v")}) = count(*)
            ORDER BY a.answer_id LIMIT ?""",
        [min_verifications, limit],
    ).fetchall()
    return [
        {"answer_id": a, "task_id": t, "text": text, "source": s, "n_verifiers": n, "verdicts": vs,
         "reasons": [r for r in rs if r]}
        for a, t, text, s, n, vs, rs in rows
    ]  # fmt: skip
