"""QC decisions per answer and per assignment, a person's overrides, and the decision files for
upload (MTurk's format and a plain CSV)."""

from __future__ import annotations

from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import duckdb

from paragon_data import scratch, verification
from paragon_data.config import QCConfig
from paragon_data.qc.sql import ordered_string_agg
from paragon_data.workspace import Workspace


def decide(con: duckdb.DuckDBPyConnection, config: QCConfig, run_id: int, now: datetime) -> dict[str, int]:
    # Each answer by its own failures and its worker first (qc_pre), then the assignments, then
    # the answers again, since a rejected assignment or a person's approval changes them.
    scratch.keep(
        con,
        "qc_pre",
        """SELECT *, concat_ws('; ', own, CASE WHEN flagged THEN 'worker flagged: ' || flag_reasons END) AS reasons
        FROM (SELECT f.answer_id, f.assignment_id, f.position,
                     CASE WHEN f.rejected THEN 'reject'
                          WHEN len(f.failures) > 0 OR coalesce(w.flagged, false) THEN 'review'
                          ELSE 'approve' END AS decision,
                     nullif(array_to_string(list_transform(f.failures, lambda x: x.reason), '; '), '') AS own,
                     coalesce(w.flagged, false) AS flagged, w.flag_reasons
              FROM qc_failed f LEFT JOIN qc_workers w USING (worker_id))""",
    )
    con.execute("DELETE FROM qc_decisions")
    # A pair says "worker flagged" only: the assignment gives the worker's reasons once, at the end.
    pair_reasons = ordered_string_agg(
        "'pair ' || position || ': ' || concat_ws('; ', own, CASE WHEN flagged THEN 'worker flagged' END)",
        "position",
        " | ",
        "decision <> 'approve'",
    )
    verify_decision, verify_reasons = verification.assignment_decision_sql(
        config.worker_min_gold, config.worker_confidence
    )
    con.execute(
        f"""INSERT INTO qc_decisions
        WITH d AS (
            SELECT assignment_id, count(*) AS n_answers,
                   count(*) FILTER (WHERE decision = 'reject') AS n_rejected,
                   count(*) FILTER (WHERE decision = 'review') AS n_review,
                   {pair_reasons} AS reasons
            FROM qc_pre
            GROUP BY 1
        ), q AS (
            SELECT quarantine_key AS assignment_id, string_agg(reason, '; ' ORDER BY position) AS reasons
            FROM ingest_quarantine GROUP BY 1
        ), r AS (
            SELECT s.assignment_id, coalesce(d.n_answers, 0) AS n_answers, coalesce(d.n_rejected, 0) AS n_rejected,
                   coalesce(d.n_review, 0) AS n_review, d.reasons, q.reasons AS quarantine, w.flagged, w.flag_reasons,
                   o.decision AS o_decision, o.reason AS o_reason, va.* EXCLUDE (assignment_id),
                   e.vg_passed, e.vg_missed, e.p_misplacing
            FROM assignments s LEFT JOIN d USING (assignment_id) LEFT JOIN q USING (assignment_id)
            LEFT JOIN qc_workers w ON w.worker_id = s.worker_id
            LEFT JOIN qc_overrides o USING (assignment_id)
            LEFT JOIN qc_verify_assignments va USING (assignment_id)  -- set for verify assignments only
            LEFT JOIN qc_worker_evidence e ON e.worker_id = s.worker_id
        )
        SELECT assignment_id, {run_id},
               CASE WHEN o_decision IS NOT NULL THEN o_decision
                    WHEN va_units IS NOT NULL THEN {verify_decision}
                    WHEN n_answers > 0 AND n_rejected >= {config.assignment_reject_share} * n_answers THEN 'reject'
                    WHEN n_answers = 0 OR n_rejected + n_review > 0 OR quarantine IS NOT NULL
                         OR coalesce(flagged, false) THEN 'review'
                    ELSE 'approve' END,
               CASE WHEN o_decision IS NOT NULL THEN 'decided by a person: ' || o_reason
                    WHEN va_units IS NOT NULL THEN {verify_reasons}
                    ELSE concat_ws(' | ',
                        CASE WHEN n_answers = 0 THEN 'no answer could be mapped to a task' END,
                        CASE WHEN n_answers > 0 AND n_rejected >= {config.assignment_reject_share} * n_answers
                             THEN n_rejected || ' of ' || n_answers || ' answers rejected' END,
                        reasons,
                        CASE WHEN quarantine IS NOT NULL THEN 'quarantined: ' || quarantine END,
                        CASE WHEN flagged THEN 'worker flagged: ' || flag_reasons END)
               END,
               coalesce(va_units, n_answers), n_rejected, n_review, o_decision IS NOT NULL
        FROM r"""
    )
    # Answers follow a rejected assignment; a person's approval approves what no rule rejected.
    con.execute("DELETE FROM qc_answer_decisions")
    con.execute(
        f"""INSERT INTO qc_answer_decisions
        SELECT p.answer_id, p.assignment_id, {run_id},
               CASE WHEN d.decision = 'reject' THEN 'reject'
                    WHEN d.overridden AND d.decision = 'approve' AND p.decision = 'review' THEN 'approve'
                    ELSE p.decision END,
               CASE WHEN d.decision = 'reject' AND p.decision <> 'reject'
                      THEN concat_ws('; ', nullif(p.reasons, ''), 'assignment rejected')
                    WHEN d.overridden AND d.decision = 'approve' AND p.decision = 'review'
                      THEN concat_ws('; ', nullif(p.reasons, ''), 'approved by a person')
                    ELSE p.reasons END
        FROM qc_pre p LEFT JOIN qc_decisions d USING (assignment_id)"""
    )
    con.execute(f"INSERT INTO qc_decision_history SELECT {run_id}, assignment_id, decision, reasons FROM qc_decisions")
    counts = dict(con.execute("SELECT decision, count(*) FROM qc_decisions GROUP BY 1").fetchall())
    return {
        "n_answers": con.execute("SELECT count(*) FROM qc_answer_decisions").fetchone()[0],
        "n_assignments": sum(counts.values()),
        "approve": counts.get("approve", 0),
        "reject": counts.get("reject", 0),
        "review": counts.get("review", 0),
        "flagged": con.execute("SELECT count(*) FROM qc_workers WHERE flagged").fetchone()[0],
    }


def write_decisions(
    workspace: Workspace, out: Path, plain: Path | None = None, include_decided: bool = False
) -> dict[str, Any]:
    """Write the current decisions: MTurk's upload format to ``out``, a plain CSV to ``plain``.

    The upload file is the batch-results CSV again (each assignment's latest row as ingested,
    every column of its file, columns of several files merged in first-seen order) with ``x`` in
    Approve for approved assignments and, in Reject, the message the worker reads
    (``paragon_data.feedback``, never QC's internal reasons) for rejected ones; assignments to
    review get neither. By default only assignments MTurk still shows as Submitted are written
    (MTurk cannot take a second decision); ``include_decided`` writes all of them. The plain CSV
    (default: ``out`` with ``.plain.csv``) has one row per assignment: ids, channel, source,
    status, decision, reasons and answer counts, for platforms other than MTurk.

    Both files hold worker text: every cell goes through ``csv_safety`` (a text starting like a
    spreadsheet formula gets a leading quote; MTurk's ids never do, so the upload still matches).
    Each file is written atomically.
    """
    from paragon_data.csv_safety import csv_text
    from paragon_data.feedback import assignment_messages
    from paragon_data.ingest.sources import source_rows
    from paragon_data.workspace import atomic_write_text

    plain = plain if plain is not None else out.with_name(out.stem + ".plain.csv")
    with workspace.connect(read_only=True) as con:
        where = "" if include_decided else "WHERE coalesce(a.status, 'Submitted') = 'Submitted'"
        rows = con.execute(
            f"""SELECT a.assignment_id, a.hit_id, a.worker_id, a.batch_id, a.channel, a.source, a.status,
                       d.decision, d.reasons, d.n_answers, d.n_rejected, d.n_review, a.file_sha256, a.row_number
                FROM assignments a JOIN qc_decisions d USING (assignment_id)
                {where}
                ORDER BY a.file_sha256, a.row_number"""
        ).fetchall()
        wanted: dict[str, list[int]] = {}
        for row in rows:
            wanted.setdefault(row[12], []).append(row[13])
        raw_rows = {sha: source_rows(workspace, con, sha, numbers) for sha, numbers in wanted.items()}
        feedback = assignment_messages(con, [row[0] for row in rows if row[7] == "reject"])
    header: dict[str, None] = {}
    records = []
    for row in rows:
        raw = raw_rows[row[12]].get(row[13]) or {"AssignmentId": row[0], "HITId": row[1], "WorkerId": row[2]}
        raw = {k: ("" if v is None else str(v)) for k, v in raw.items() if k not in ("Approve", "Reject")}
        for key in raw:
            header.setdefault(key)
        decision = row[7]
        raw["Approve"] = "x" if decision == "approve" else ""
        raw["Reject"] = feedback[row[0]] if decision == "reject" else ""
        records.append(raw)
    columns = [*header, "Approve", "Reject"]
    upload = [columns, *([record.get(c, "") for c in columns] for record in records)]
    atomic_write_text(out, csv_text(upload, quote_all=True, line_end="\r\n"))
    plain_columns = [
        "assignment_id", "hit_id", "worker_id", "batch_id", "channel", "source", "status", "decision", "reasons",
        "n_answers", "n_rejected", "n_review",
    ]  # fmt: skip
    atomic_write_text(plain, csv_text([plain_columns, *(row[:12] for row in rows)]))
    counts: dict[str, int] = {}
    for row in rows:
        counts[row[7]] = counts.get(row[7], 0) + 1
    return {"mturk": out, "plain": plain, "assignments": len(rows), "decisions": counts}


def set_override(workspace: Workspace, assignment_id: str, decision: str, reason: str) -> None:
    """Record a person's decision for an assignment; it wins over the rules from the next ``qc`` on."""
    if decision not in ("approve", "reject"):
        raise ValueError(f"decision {decision!r}: expected approve or reject")
    with workspace.connect() as con:
        if not con.execute("SELECT count(*) FROM assignments WHERE assignment_id = ?", [assignment_id]).fetchone()[0]:
            raise ValueError(f"no assignment {assignment_id!r} in this workspace")
        con.execute(
            "INSERT OR REPLACE INTO qc_overrides VALUES (?, ?, ?, ?)",
            [assignment_id, decision, reason or "reviewed", datetime.now(timezone.utc).replace(tzinfo=None)],
        )
