"""The data behind a report: QC decisions and reasons, split sizes, what was simulated."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from paragon_data.workspace import Workspace, table_exists


def data_summary(workspace: Workspace, con: Any) -> dict[str, Any]:
    """QC decisions and reasons, split sizes, and what was simulated."""
    out: dict[str, Any] = {
        "structured": [
            {"split": s, "tasks": int(n)}
            for s, n in con.execute("SELECT split, count(*) FROM tasks GROUP BY 1 ORDER BY 1").fetchall()
        ],
        "instructions_by_source": [
            {"source": s, "instructions": int(n)}
            for s, n in con.execute("SELECT source, count(*) FROM instructions GROUP BY 1 ORDER BY 1").fetchall()
        ],
        "qc": None,
        "qc_decisions": [],
        "qc_reasons": [],
        "splits": [],
        "assignments": [],
        "simulated_workers": [],
    }
    if table_exists(con, "qc_runs"):
        row = con.execute(
            "SELECT run_id, strftime(started_at, '%Y-%m-%d %H:%M:%S'), n_answers, n_assignments, n_approve, "
            "n_reject, n_review, n_workers_flagged FROM qc_runs ORDER BY run_id DESC LIMIT 1"
        ).fetchone()
        if row:
            keys = ("run_id", "started_at", "answers", "assignments", "approve", "reject", "review", "workers_flagged")
            out["qc"] = dict(zip(keys, row))
            out["qc_decisions"] = [
                {"source": s, "decision": d, "answers": int(n)}
                for s, d, n in con.execute(
                    "SELECT a.source, d.decision, count(*) FROM qc_answer_decisions d JOIN answers a USING (answer_id) "
                    "GROUP BY ALL ORDER BY 1, 2"
                ).fetchall()
            ]
            out["qc_reasons"] = [
                {"rule": r, "action": a, "answers": int(n)}
                for r, a, n in con.execute(
                    "SELECT rule, action, count(DISTINCT answer_id) FROM qc_flags GROUP BY ALL ORDER BY 3 DESC, 1"
                ).fetchall()
            ]
    if table_exists(con, "human_split_scenes") and table_exists(con, "collected_instructions"):
        scenes = dict(con.execute("SELECT split, count(*) FROM human_split_scenes GROUP BY 1").fetchall())
        per = con.execute(
            "SELECT split, source, count(*) FROM collected_instructions WHERE split IS NOT NULL GROUP BY ALL"
        ).fetchall()
        for split in ("train", "val", "test"):
            if split in scenes:
                counts = {s: int(n) for sp, s, n in per if sp == split}
                out["splits"].append(
                    {
                        "split": split,
                        "scenes": int(scenes[split]),
                        "human": counts.get("human", 0),
                        "simulated": counts.get("simulated", 0),
                    }
                )
    if table_exists(con, "assignments"):
        out["assignments"] = [
            {"source": s, "channel": c, "assignments": int(n), "workers": int(w)}
            for s, c, n, w in con.execute(
                "SELECT source, channel, count(*), count(DISTINCT worker_id) FROM assignments "
                "GROUP BY ALL ORDER BY 1, 2"
            ).fetchall()
        ]
    if table_exists(con, "hit_batches"):
        for batch_id, folder in con.execute("SELECT batch_id, folder FROM hit_batches ORDER BY created_at").fetchall():
            path = Path(folder) if Path(folder).is_absolute() else workspace.root / folder
            workers_file = path / "simulated_workers.json"
            if not workers_file.is_file():
                continue
            try:
                workers = json.loads(workers_file.read_text(encoding="utf-8"))["workers"]
            except (OSError, ValueError, KeyError):
                continue
            kinds: dict[str, int] = {}
            for info in workers.values():
                kinds[str(info.get("kind"))] = kinds.get(str(info.get("kind")), 0) + 1
            out["simulated_workers"].append({"batch_id": batch_id, "kinds": dict(sorted(kinds.items()))})
    return out


def crowd_scores(workspace: Workspace, data: dict[str, Any]) -> None:
    """QC's precision and recall against the planted bad workers, per simulated batch."""
    from paragon_data.qc import simulated_crowd_scores

    with workspace.connect(read_only=True) as con:
        folders = dict(con.execute("SELECT batch_id, folder FROM hit_batches").fetchall())
    for entry in data["simulated_workers"]:
        folder = Path(folders[entry["batch_id"]])
        path = (folder if folder.is_absolute() else workspace.root / folder) / "simulated_workers.json"
        try:
            scores = simulated_crowd_scores(workspace, path)
        except Exception:  # noqa: BLE001 - a missing QC run just leaves the scores out
            continue
        entry["qc_scores"] = {
            "workers": scores["workers"],
            "bad_workers": scores["bad_workers"],
            "precision": scores["assignments"]["precision"],
            "recall": scores["assignments"]["recall"],
        }
