"""The report's three files from what ``build.gather`` collected: HTML (autoescaped, no scripts,
images inline), JSON (every number) and CSV (one row per evaluation and group)."""

from __future__ import annotations

import csv
import io
import math
from dataclasses import asdict
from typing import Any, Sequence

from paragon_data.charts import Bar, bar_chart
from paragon_data.report.gallery import ATTENTION_COLUMNS
from paragon_data.report.records import (
    ABLATION_FLAGS,
    AMBIGUITY,
    CATEGORIES,
    CSV_COLUMNS,
    EXTRA_METRIC_COLUMNS,
    EvalRef,
    Metric,
    selection_title,
)


def cell(metrics: dict[tuple[str, str, str], Metric], eval_id: str, kind: str, name: str) -> dict[str, Any] | None:
    m = metrics.get((eval_id, kind, name))
    if m is None:
        return None
    return {
        "success": m.success,
        "std": m.success_std,
        "n": m.n_examples,
        "group": f"{kind}:{name}",
        "ci": None if m.success_ci_low is None else (m.success_ci_low, m.success_ci_high),
        "top1": m.top1,
        "placeable": m.placeable,
    }


def _bar(label: str, metric: Metric) -> Bar:
    """A bar in percent; its error bar is drawn within 0..100 (the tables give the spread as measured)."""
    value = 100 * metric.success
    return Bar(label, value, min(100 * metric.success_std, 100.0 - value))


def _bar_chart(title: str, members: Sequence[EvalRef], index: dict, groups: Sequence[tuple[str, str, str]]) -> str:
    """Grouped bars in percent: one group per (label, kind, name), one bar per evaluation, error bar = std."""
    return bar_chart(
        title,
        [
            (
                label,
                [
                    _bar(ev.label, index[(ev.eval_id, kind, name)])
                    for ev in members
                    if (ev.eval_id, kind, name) in index
                ],
            )
            for label, kind, name in groups
        ],
        y_label="success (%)",
        y_max=100,
    )


def _short(relation: str) -> str:
    """A relation's name short enough for a bar label: front-left -> f-left, behind-right -> b-right."""
    head, _, tail = relation.partition("-")
    return f"{head[0]}-{tail}" if tail else relation


def selection_section(
    key: str, members: list[EvalRef], metrics: Sequence[Metric], index: dict, human: dict[str, Any] | None
) -> dict[str, Any]:
    """Tables and charts of the evaluations of one data selection, with its human row (``human_row``)."""
    ids = {ev.eval_id for ev in members}
    title = selection_title(members[0].selection, members[0].writers)

    def groups_of(kind: str) -> list[str]:
        return list(dict.fromkeys(m.group_name for m in metrics if m.group_kind == kind and m.eval_id in ids))

    def grid(kind: str, names: list[str]) -> list[dict[str, Any]]:
        return [{"eval": ev, "cells": [cell(index, ev.eval_id, kind, n) for n in names]} for ev in members]

    rows = []
    for ev in members:
        cells = {"overall": cell(index, ev.eval_id, "overall", "all")}
        for c in CATEGORIES:
            cells[c] = cell(index, ev.eval_id, "category", c)
            for a in AMBIGUITY:
                cells[f"{c}/{a}"] = cell(index, ev.eval_id, "cell", f"{c}/{a}")
        rows.append({"eval": ev, "cells": cells})
    relations = sorted(groups_of("relation"))
    n_objects, lengths = groups_of("n_objects"), groups_of("length")
    categories = [("overall", "overall", "all")] + [(c, "category", c) for c in CATEGORIES]
    return {
        "key": key,
        "title": title,
        "human_test": members[0].human_test,
        "members": members,
        "rows": rows,
        "human": human,
        "category_chart": _bar_chart(f"success per category, {title}", members, index, categories),
        "relations": relations,
        "relation_rows": [
            {"relation": r, "cells": [cell(index, ev.eval_id, "relation", r) for ev in members]} for r in relations
        ],
        "relation_chart": _bar_chart(
            f"success per relation, {title}", members, index, [(_short(r), "relation", r) for r in relations]
        ),
        "n_objects": n_objects,
        "n_objects_rows": grid("n_objects", n_objects),
        "n_objects_chart": _bar_chart(
            "success against the number of objects", members, index, [(n, "n_objects", n) for n in n_objects]
        ),
        "lengths": lengths,
        "length_rows": grid("length", lengths),
        "length_chart": _bar_chart(
            "success against the instruction's length (words)", members, index, [(n, "length", n) for n in lengths]
        ),
    }


def _plain_eval(ev: EvalRef) -> dict[str, Any]:
    out = asdict(ev)
    out["selection_key"] = ev.selection_key
    out["selection_title"] = selection_title(ev.selection, ev.writers)
    return out


def to_json(report: dict[str, Any]) -> dict[str, Any]:
    """The report's numbers as plain JSON (no SVG, no images)."""

    def cells(c: dict[str, Any] | None) -> dict[str, Any] | None:
        return None if c is None else {k: c[k] for k in ("success", "std", "n", "ci", "top1", "placeable")}

    gallery_data = None
    if report["gallery"]:
        gallery_data = {k: v for k, v in report["gallery"].items() if k not in ("best", "worst")} | {
            side: [
                {k: v for k, v in card.items() if k not in ("image", "parsed")}
                | {
                    "parsed": None
                    if card["parsed"] is None
                    else {"subject": card["parsed"]["subject"], "triplets": card["parsed"]["triplets"]}
                }  # fmt: skip
                for card in report["gallery"][side]
            ]
            for side in ("best", "worst")
        }
    return {
        "generated_at": report["generated_at"],
        "workspace": report["workspace"],
        "paragon_version": report["paragon_version"],
        "evaluations": [_plain_eval(ev) for ev in report["evals"]],
        "metrics": [asdict(m) for m in report["metrics"]],
        "finetune_vs_not": [
            {
                "selection": c["selection"],
                "parent_eval": c["parent"].eval_id,
                "finetuned_eval": c["finetuned"].eval_id,
                "groups": [
                    {
                        "group": x["group"],
                        "before": cells(x["before"]),
                        "after": cells(x["after"]),
                        "delta": x["delta"],
                        "human": x["human"],
                    }
                    for x in c["cells"]
                ],
            }
            for c in report["comparisons"]
        ],
        "ablations": [
            {
                "selection": a["title"],
                "rows": [
                    {"eval_id": r["eval"].eval_id, "flags": dict(zip(ABLATION_FLAGS, r["flags"]))} for r in a["rows"]
                ],
            }
            for a in report["ablations"]
        ],
        "training_runs": report["training"],
        "gallery": gallery_data,
        "human_ceiling": [
            {"selection": sel["key"], "label": sel["human"]["label"], "groups": sel["human"]["cells"]}
            for sel in report["selections"]
            if sel["human"] is not None
        ],
        "unfollowed": report["unfollowed"],
        "data": report["data"],
        "notes": report["notes"],
    }


def to_csv(report: dict[str, Any]) -> str:
    """One row per (evaluation, group): every success number of the report."""
    by_eval = {ev.eval_id: ev for ev in report["evals"]}
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(CSV_COLUMNS)
    for m in report["metrics"]:
        ev = by_eval[m.eval_id]
        writer.writerow(
            [
                m.eval_id,
                ev.run_id,
                ev.label,
                ev.kind,
                ev.selection_key,
                m.group_kind,
                m.group_name,
                m.n_examples,
                m.success,
                m.success_std,
                *(getattr(m, column) for column in EXTRA_METRIC_COLUMNS),
                ev.repeats,
            ]
        )
    return buffer.getvalue()


def _pct(value: float | None) -> str:
    return "-" if value is None or not math.isfinite(value) else f"{100 * value:.1f}"


def render_html(report: dict[str, Any]) -> str:
    """The report as one HTML document (Jinja2, autoescaped)."""
    import jinja2

    env = jinja2.Environment(
        loader=jinja2.PackageLoader("paragon_data", "templates"),
        autoescape=True,
        undefined=jinja2.StrictUndefined,
        trim_blocks=True,
        lstrip_blocks=True,
    )
    env.filters["pct"] = _pct
    env.filters["signed"] = lambda v: "-" if v is None else f"{100 * v:+.1f}"
    env.filters["shade"] = lambda w: f"{min(1.0, max(0.0, 2.0 * float(w))):.2f}"  # 0.5 or more: full colour
    return env.get_template("report.html.j2").render(
        **report, categories=CATEGORIES, ambiguity=AMBIGUITY, attention_columns=ATTENTION_COLUMNS
    )
