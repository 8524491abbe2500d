"""``write_report``: gather everything a report shows from the database, then write its three
files atomically."""

from __future__ import annotations

import json
import os
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Sequence

from paragon_data import __version__, verification
from paragon_data.report.data import crowd_scores, data_summary
from paragon_data.report.gallery import gallery, gallery_eval
from paragon_data.report.human import UNFOLLOWED_SHOWN, human_row
from paragon_data.report.metrics import derived_metrics, stored_metrics
from paragon_data.report.records import ABLATION_FLAGS, CATEGORIES, ReportError, ReportPaths, selection_title
from paragon_data.report.render import cell, render_html, selection_section, to_csv, to_json
from paragon_data.report.runs import resolve_runs
from paragon_data.report.training import loss_charts, training_runs_for
from paragon_data.workspace import Workspace, atomic_write_text


def gather(
    workspace: Workspace,
    runs: Sequence[str] = (),
    gallery_size: int = 4,
    gallery_of: str | None = None,
) -> dict[str, Any]:
    """Every number, chart and gallery card of the report, as plain data (JSON-ready but for SVG/images)."""
    evals, notes = resolve_runs(workspace, runs)
    with workspace.connect(read_only=True) as con:
        metrics = stored_metrics(con, evals) + derived_metrics(con, evals)
        training = training_runs_for(con, evals)
        data = data_summary(workspace, con)
        humans = {ev.selection_key: human_row(con, ev.selection) for ev in evals}
        unfollowed = verification.unfollowed_instructions(
            con, workspace.config.qc.verify_min_verifications, UNFOLLOWED_SHOWN
        )
    crowd_scores(workspace, data)
    writers = {s["split"]: {"human": s["human"], "simulated": s["simulated"]} for s in data["splits"]}
    for ev in evals:
        ev.writers = writers.get(ev.selection.get("split") or "")
    index = {(m.eval_id, m.group_kind, m.group_name): m for m in metrics}

    selections = []
    for key in sorted({ev.selection_key for ev in evals}, key=lambda k: (not k.endswith("/test"), k)):
        members = sorted(
            [ev for ev in evals if ev.selection_key == key], key=lambda ev: (ev.kind != "train", ev.created_at)
        )
        selections.append(selection_section(key, members, metrics, index, humans[key]))

    comparisons = []
    for ev in evals:
        if ev.kind != "finetune" or not ev.human_test:
            continue
        parents = [p for p in evals if p.run_id == ev.parent_run and p.selection_key == ev.selection_key]
        if not parents:
            continue
        parent = ([p for p in parents if p.checkpoint == ev.parent_checkpoint] or parents)[-1]
        groups = [("overall", "all", "overall")] + [("category", c, c) for c in CATEGORIES]
        cells = []
        human = humans[ev.selection_key]
        for kind, name, title in groups:
            before, after = index.get((parent.eval_id, kind, name)), index.get((ev.eval_id, kind, name))
            cells.append(
                {
                    "group": title,
                    "before": cell(index, parent.eval_id, kind, name),
                    "after": cell(index, ev.eval_id, kind, name),
                    "delta": None if before is None or after is None else after.success - before.success,
                    "human": None if human is None else human["cells"][title],
                }
            )
        comparisons.append(
            {
                "selection": selection_title(ev.selection, ev.writers),
                "parent": parent,
                "finetuned": ev,
                "cells": cells,
                "human_label": None if human is None else human["label"],
            }
        )

    ablations = []
    for sel in selections:
        variants = {tuple(ev.model_flags.get(f, True) for f in ABLATION_FLAGS) for ev in sel["members"]}
        if len(variants) > 1:
            ablations.append(
                {
                    "title": sel["title"],
                    "rows": [
                        {
                            "eval": ev,
                            "flags": [ev.model_flags.get(f, True) for f in ABLATION_FLAGS],
                            "cells": [cell(index, ev.eval_id, "overall", "all")]
                            + [cell(index, ev.eval_id, "category", c) for c in CATEGORIES],
                        }
                        for ev in sorted(sel["members"], key=lambda e: [not v for v in e.model_flags.values()])
                    ],
                }
            )

    chosen = gallery_eval(evals, gallery_of)
    cards = gallery(workspace, evals, chosen, gallery_size) if chosen is not None and gallery_size else None
    return {
        "title": "paragon report",
        "generated_at": datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
        "workspace": str(workspace.root),
        "paragon_version": __version__,
        "evals": evals,
        "metrics": metrics,
        "selections": selections,
        "comparisons": comparisons,
        "ablations": ablations,
        "ablation_flags": ABLATION_FLAGS,
        "training": training,
        "loss_charts": loss_charts(training),
        "gallery": cards,
        "unfollowed": unfollowed,
        "data": data,
        "notes": notes,
    }


def write_report(
    workspace: Workspace,
    runs: Sequence[str] = (),
    out: Path | None = None,
    gallery_size: int = 4,
    gallery_of: str | None = None,
) -> ReportPaths:
    """Gather, render and write ``out`` (default ``WS/reports/report.html``), ``report.json`` and
    ``report_metrics.csv`` beside it, each atomically."""
    out = Path(out) if out is not None else workspace.root / "reports" / "report.html"
    if out.suffix.lower() not in (".html", ".htm"):
        raise ReportError(f"--out {out}: expected an .html file (report.json and report_metrics.csv go beside it)")
    report = gather(workspace, runs, gallery_size, gallery_of)
    json_path, csv_path = out.with_name("report.json"), out.with_name("report_metrics.csv")
    text = json.dumps(to_json(report), indent=1, default=str) + "\n"
    data = json.loads(text)  # what readers of report.json see (tuples as lists, dates as text)
    atomic_write_text(json_path, text)
    atomic_write_text(csv_path, to_csv(report))
    atomic_write_text(out, render_html(report))
    mode = 0o666 & ~_umask()
    for path in (json_path, csv_path, out):
        os.chmod(path, mode)  # a report is meant to be shared: not the temporary file's 0600
    return ReportPaths(out, json_path, csv_path, data)


def _umask() -> int:
    current = os.umask(0)
    os.umask(current)
    return current
