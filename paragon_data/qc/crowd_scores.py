"""How well QC catches the simulated crowd's planted bad workers (precision and recall)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from paragon_data.workspace import Workspace


def simulated_crowd_scores(workspace: Workspace, simulated_workers: Path) -> dict[str, Any]:
    """Precision and recall of QC against the planted bad workers of ``simulate-workers``.

    The truth is ``simulated_workers.json`` (kind ``good`` or a bad kind); only workers that
    answered count. Two readings of "caught":

    * ``assignments``: QC flagged the worker or rejected one of its assignments (what the worker
      feels on MTurk);
    * ``answers``: QC flagged the worker or rejected any one of its answers (stricter: a good
      worker's single vague answer to a gold unit counts against precision).
    """
    truth = {wid: info["kind"] for wid, info in json.loads(Path(simulated_workers).read_text())["workers"].items()}
    with workspace.connect(read_only=True) as con:
        rows = con.execute(
            """SELECT w.worker_id, w.flagged, coalesce(s.n, 0) > 0, coalesce(r.n, 0) > 0
               FROM qc_workers w
               LEFT JOIN (SELECT a.worker_id, count(*) AS n FROM qc_decisions d JOIN assignments a USING (assignment_id)
                          WHERE d.decision = 'reject' GROUP BY 1) s USING (worker_id)
               LEFT JOIN (SELECT a.worker_id, count(*) AS n FROM qc_answer_decisions d JOIN answers a USING (answer_id)
                          WHERE d.decision = 'reject' GROUP BY 1) r USING (worker_id)"""
        ).fetchall()
    rows = [r for r in rows if r[0] in truth]
    bad = {r[0] for r in rows if truth[r[0]] != "good"}
    out: dict[str, Any] = {"workers": len(rows), "bad_workers": len(bad)}
    for name, index in (("assignments", 2), ("answers", 3)):
        caught = {r[0] for r in rows if r[1] or r[index]}
        tp, fp, fn = len(caught & bad), len(caught - bad), len(bad - caught)
        by_kind: dict[str, list[int]] = {}
        for wid, *_ in rows:
            counts = by_kind.setdefault(truth[wid], [0, 0])
            counts[0] += int(wid in caught)
            counts[1] += 1
        out[name] = {
            "true_positives": tp,
            "false_positives": fp,
            "false_negatives": fn,
            "precision": tp / (tp + fp) if tp + fp else None,
            "recall": tp / (tp + fn) if tp + fn else None,
            "caught_by_kind": {k: f"{v[0]}/{v[1]}" for k, v in sorted(by_kind.items())},
        }
    return out
