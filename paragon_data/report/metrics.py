"""The report's numbers: stored metrics per group, and success against the number of objects and
the instruction's length, from ``predictions`` (mean ± std over repeats)."""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np

from paragon_data.report.records import EXTRA_METRIC_COLUMNS, LENGTH_BINS, EvalRef, Metric, mean_std
from paragon_data.workspace import table_exists


def stored_metrics(con: Any, evals: Sequence[EvalRef]) -> list[Metric]:
    ids = [ev.eval_id for ev in evals]
    rows = con.execute(
        "SELECT eval_id, group_kind, group_name, n_examples, success, success_std, per_repeat, "
        f"{', '.join(EXTRA_METRIC_COLUMNS)} "
        "FROM evaluation_metrics WHERE list_contains(?, eval_id) ORDER BY eval_id, group_kind, group_name",
        [ids],
    ).fetchall()
    return [
        Metric(r[0], r[1], r[2], int(r[3]), float(r[4]), float(r[5]), [float(v) for v in r[6]], *r[7:]) for r in rows
    ]


def length_bin(words: int) -> str:
    for lo, hi in LENGTH_BINS:
        if lo <= words <= hi:
            return f"{lo}+" if hi >= 10_000 else f"{lo}-{hi}"
    return f"{LENGTH_BINS[0][0]}-{LENGTH_BINS[0][1]}"


def instruction_texts_sql(con: Any) -> str:
    parts = ["SELECT CAST(instruction_id AS VARCHAR) AS instruction_id, text FROM instructions"]
    if table_exists(con, "collected_instructions"):
        parts.append("SELECT CAST(instruction_id AS VARCHAR), text FROM collected_instructions")
    return "SELECT instruction_id, any_value(text) AS text FROM (" + " UNION ALL ".join(parts) + ") GROUP BY 1"


def derived_metrics(con: Any, evals: Sequence[EvalRef]) -> list[Metric]:
    """Success against the number of objects and against the instruction's length, per evaluation."""
    rows = con.execute(
        f"""SELECT p.eval_id, p.repeat, p.success, s.n_objects, tx.text
            FROM predictions p JOIN tasks t USING (task_id) JOIN scenes s ON s.scene_id = t.scene_id
            LEFT JOIN ({instruction_texts_sql(con)}) tx ON tx.instruction_id = p.instruction_id
            WHERE list_contains(?, p.eval_id)""",
        [[ev.eval_id for ev in evals]],
    ).fetchall()
    # (eval, kind, group) -> repeat -> [success]
    groups: dict[tuple[str, str, str], dict[int, list[float]]] = {}
    for eval_id, repeat, value, n_objects, text in rows:
        words = len((text or "").split())
        for kind, name in (("n_objects", str(n_objects)), ("length", length_bin(words) if text else "unknown")):
            groups.setdefault((eval_id, kind, name), {}).setdefault(int(repeat), []).append(float(value))
    out = []
    for (eval_id, kind, name), per in groups.items():
        repeats = [float(np.mean(per[r])) for r in sorted(per)]
        mean, std = mean_std(repeats)
        out.append(Metric(eval_id, kind, name, len(per[min(per)]), mean, std, repeats))

    def order(m: Metric) -> tuple:
        if m.group_kind == "n_objects":
            return (m.eval_id, m.group_kind, int(m.group_name), "")
        first = int(m.group_name.split("-")[0].rstrip("+")) if m.group_name[0].isdigit() else 10_000
        return (m.eval_id, m.group_kind, first, m.group_name)

    return sorted(out, key=order)
