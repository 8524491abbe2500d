"""One self-contained HTML report of a workspace's runs, with the same numbers as JSON and CSV.

```python
from paragon_data.report import write_report
paths = write_report(workspace, ["pretrain-1a2b3c4d", "human-5e6f7a8b"], Path("report.html"))
paths.html, paths.json, paths.csv
```

**Which runs.** Each item of ``runs`` is

* an evaluation id (``e`` + 10 hex digits, table ``evaluation_runs``): that evaluation;
* a training run id (table ``training_runs``): its latest evaluation on each data selection;
* a checkpoint (a ``.pt`` path, a run folder, ``RUN/best`` or ``RUN/last``): the evaluations of
  that checkpoint file.

No items: every training run's latest evaluation on each selection. A fine-tuned run's parent is
added when it was evaluated on the same selection (the fine-tuned vs not fine-tuned table needs
both), and the loss curves always show the parent's training before the fine-tuning.

**What it holds** (all from the database; no model is loaded): success per category and
ambiguity (the paper's Table II), fine-tuned vs not fine-tuned on the human test (Table III),
ablations side by side (``model_config``'s ``soft_parsing`` / ``particles`` / ``resampling``),
each as mean ± sample std over the evaluation's repeats; per-relation success; success against
the number of objects and against the instruction's length in words (from ``predictions``
joined with ``scenes`` and the instructions, grouped per repeat, then mean ± std over repeats);
the human ceiling beside the model in Tables II and III (verifiers' placements scored against the
program, ``human_row``); the loss curves (``training_log``); a gallery of the best and worst
tasks of one evaluation (the
before image with repeat 0's particles, dot size growing with weight, green where every
relation of the program holds, the true placement as a white ring; the instruction; the words the soft
parser attended to, from ``prediction_attention``) with the instructions people could not follow;
and the data behind it (QC decisions and
reasons, split sizes, what was simulated).

**Safety.** The template autoescapes every value (worker text is untrusted), charts escape their
labels, images are embedded as ``data:`` URIs, and a Content-Security-Policy forbids scripts and
every network fetch: the file opens anywhere, offline. The three files are written atomically.
"""

from __future__ import annotations

import base64
import csv
import io
import json
import math
import os
from dataclasses import asdict, dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np

from paragon_data import __version__, verification
from paragon_data.charts import Bar, Series, bar_chart, line_chart
from paragon_data.workspace import Workspace, atomic_write_text, table_exists

CATEGORIES = ("single", "comp", "comp*")
AMBIGUITY = ("unambiguous", "ambiguous")
COLLECTED_SOURCES = ("human", "collected", "simulated")
# Words per row of a gallery card's attention table: a long instruction wraps onto more rows
# instead of running past the card's edge.
ATTENTION_COLUMNS = 10
ABLATION_FLAGS = ("soft_parsing", "particles", "resampling")
LENGTH_BINS = ((1, 7), (8, 10), (11, 13), (14, 17), (18, 22), (23, 10_000))
CSV_COLUMNS = (
    "eval_id",
    "run_id",
    "label",
    "kind",
    "selection",
    "group_kind",
    "group_name",
    "n_examples",
    "success",
    "success_std",
    "success_ci_low",
    "success_ci_high",
    "top1",
    "top1_std",
    "top1_ci_low",
    "top1_ci_high",
    "placeable",
    "placeable_std",
    "placeable_ci_low",
    "placeable_ci_high",
    "repeats",
)
# The metrics' columns of evaluation_metrics beside success and success_std (NULL in rows stored
# before they existed; docs/training.md, "Metrics").
_EXTRA_METRIC_COLUMNS = CSV_COLUMNS[CSV_COLUMNS.index("success_ci_low") : CSV_COLUMNS.index("repeats")]


class ReportError(ValueError):
    """A run that cannot be found, or nothing to report."""


# --------------------------------------------------------------------------------------------
# What the report is made of


@dataclass
class EvalRef:
    """One evaluation in the report, with what trained its checkpoint."""

    eval_id: str
    run_id: str
    checkpoint: str
    step: int
    selection: dict[str, Any]
    repeats: int
    n_examples: int
    success: float
    success_std: float
    seconds: float
    created_at: str
    kind: str = "train"
    parent_checkpoint: str | None = None
    parent_run: str | None = None
    model_flags: dict[str, bool] = field(default_factory=dict)
    label: str = ""
    inference: dict[str, Any] = field(default_factory=dict)  # evaluate --set overrides
    # approved collected instructions of its split per source ("human", "simulated"), for its title
    writers: dict[str, int] | None = None

    @property
    def selection_key(self) -> str:
        return selection_key(self.selection)

    @property
    def human_test(self) -> bool:
        return self.selection.get("source") in COLLECTED_SOURCES and self.selection.get("split") == "test"


@dataclass
class Metric:
    """One group of one evaluation: ``success`` (the paper's metric) with its spread over repeats,
    each metric's 95% bootstrap interval over tasks, ``top1`` and ``placeable`` (None for an
    evaluation stored before they existed)."""

    eval_id: str
    group_kind: str
    group_name: str
    n_examples: int
    success: float
    success_std: float
    per_repeat: list[float]
    success_ci_low: float | None = None
    success_ci_high: float | None = None
    top1: float | None = None
    top1_std: float | None = None
    top1_ci_low: float | None = None
    top1_ci_high: float | None = None
    placeable: float | None = None
    placeable_std: float | None = None
    placeable_ci_low: float | None = None
    placeable_ci_high: float | None = None


@dataclass
class ReportPaths:
    html: Path
    json: Path
    csv: Path
    data: dict[str, Any]


def selection_key(selection: dict[str, Any]) -> str:
    key = f"{selection.get('source', 'template')}/{selection.get('split') or 'all'}"
    return key + (f" (first {selection['limit']})" if selection.get("limit") else "")


def selection_title(selection: dict[str, Any], writers: dict[str, int] | None = None) -> str:
    """A readable name of a data selection. For collected instructions it says who wrote them,
    from ``writers`` (instructions per source of that split) where known: a test the simulated
    crowd wrote alone is never called a human test."""
    source, split = selection.get("source", "template"), selection.get("split") or "all"
    if source in COLLECTED_SOURCES and split in ("train", "val", "test"):
        noun, who = _who_wrote(source, writers)
        title = f"{noun} {split} ({who})"
    elif source == "template" and split in ("train", "val", "test"):
        title = f"structured {split} (templated instructions)"
    else:
        title = f"{source} instructions, split {split}"
    return title + (f", first {selection['limit']}" if selection.get("limit") else "")


def _who_wrote(source: str, writers: dict[str, int] | None) -> tuple[str, str]:
    """("human" or "simulated-crowd", who wrote a collected selection's instructions)."""
    people = (writers or {}).get("human", 0) if source in ("human", "collected") else 0
    crowd = (writers or {}).get("simulated", 0) if source in ("simulated", "collected") else 0
    if people and crowd:
        return "human", f"people: {people} instructions, the simulated crowd: {crowd}"
    if people:
        return "human", "people"
    if crowd:
        return "simulated-crowd", "the simulated crowd, no people"
    planned = {
        "human": "people",
        "collected": "collected: people and the simulated crowd",
        "simulated": "the simulated crowd only",
    }[source]
    return ("simulated-crowd" if source == "simulated" else "human"), planned


def _mean_std(values: Sequence[float]) -> tuple[float, float]:
    arr = np.asarray(values, dtype=float)
    return float(arr.mean()), float(arr.std(ddof=1)) if len(arr) > 1 else 0.0


# --------------------------------------------------------------------------------------------
# Choosing the evaluations


_EVAL_COLUMNS = (
    "eval_id, run_id, checkpoint, step, CAST(data_selection AS VARCHAR), repeats, n_examples, success, "
    "success_std, seconds, CAST(created_at AS VARCHAR), coalesce(CAST(inference AS VARCHAR), '{}')"
)


def _eval_rows(con: Any, where: str, params: list[Any]) -> list[EvalRef]:
    rows = con.execute(f"SELECT {_EVAL_COLUMNS} FROM evaluation_runs WHERE {where} ORDER BY created_at", params)
    out = []
    for r in rows.fetchall():
        out.append(
            EvalRef(r[0], r[1] or "", r[2], int(r[3] or 0), json.loads(r[4]), *r[5:11], inference=json.loads(r[11]))
        )
    return out


def _latest_per_selection(evals: Iterable[EvalRef]) -> list[EvalRef]:
    latest: dict[tuple[str, str], EvalRef] = {}
    for ev in evals:  # ordered by creation: later ones win
        latest[(ev.run_id, ev.selection_key)] = ev
    return list(latest.values())


def resolve_runs(workspace: Workspace, specs: Sequence[str]) -> tuple[list[EvalRef], list[str]]:
    """The evaluations ``specs`` name (module doc), and notes on what was added or missing."""
    notes: list[str] = []
    with workspace.connect(read_only=True) as con:
        chosen: list[EvalRef] = []
        if not specs:
            chosen = _latest_per_selection(_eval_rows(con, "true", []))
        for spec in specs:
            spec = spec.strip()
            if not spec:
                continue
            found = _eval_rows(con, "eval_id = ?", [spec])
            if not found and con.execute("SELECT count(*) FROM training_runs WHERE run_id = ?", [spec]).fetchone()[0]:
                found = _latest_per_selection(_eval_rows(con, "run_id = ?", [spec]))
                if not found:
                    raise ReportError(
                        f"--runs {spec}: the training run has no evaluation yet; run paragon-data evaluate -w "
                        f"{workspace.root} --ckpt {spec} (add --source collected --split test for the human test)"
                    )
            if not found:
                found = _checkpoint_evals(workspace, con, spec)
            if not found:
                raise ReportError(
                    f"--runs {spec}: not an evaluation id, a training run id or an evaluated checkpoint of "
                    f"{workspace.root} (see: SELECT eval_id, run_id, checkpoint FROM evaluation_runs)"
                )
            chosen += [ev for ev in found if ev.eval_id not in {c.eval_id for c in chosen}]
        if not chosen:
            raise ReportError(
                "nothing to report: no evaluations in this workspace yet (paragon-data evaluate writes them)"
            )
        runs = {
            r[0]: r
            for r in con.execute(
                "SELECT run_id, kind, parent_checkpoint, CAST(model_config AS VARCHAR) FROM training_runs"
            ).fetchall()
        }
        _annotate(con, chosen, runs)
        # The parent of a fine-tuned run, evaluated on the same selection, joins the report.
        for ev in list(chosen):
            if ev.kind != "finetune" or not ev.parent_run:
                continue
            if any(c.run_id == ev.parent_run and c.selection_key == ev.selection_key for c in chosen):
                continue
            parents = [p for p in _eval_rows(con, "run_id = ?", [ev.parent_run]) if p.selection_key == ev.selection_key]
            if parents:
                exact = [p for p in parents if p.checkpoint == ev.parent_checkpoint]
                added = (exact or parents)[-1]
                _annotate(con, [added], runs)
                chosen.append(added)
                notes.append(
                    f"added {added.eval_id} (the parent {added.run_id} of {ev.run_id} on {ev.selection_key}) "
                    "for the fine-tuned vs not fine-tuned comparison"
                )
            else:
                notes.append(
                    f"the parent {ev.parent_run} of {ev.run_id} has no evaluation on {ev.selection_key}: "
                    "evaluate both checkpoints on it to compare them"
                )
    _label(chosen)
    return chosen, notes


def _checkpoint_evals(workspace: Workspace, con: Any, spec: str) -> list[EvalRef]:
    from paragon import resolve_checkpoint, workspace_path

    try:
        path = resolve_checkpoint(workspace, spec)
    except ValueError:
        return []
    return _latest_per_selection(_eval_rows(con, "checkpoint = ?", [workspace_path(workspace, path)]))


def _annotate(con: Any, evals: Iterable[EvalRef], runs: dict[str, tuple]) -> None:
    from paragon import run_of_checkpoint

    for ev in evals:
        row = runs.get(ev.run_id)
        if row is None:
            continue
        ev.kind = row[1]
        ev.parent_checkpoint = row[2]
        ev.parent_run = run_of_checkpoint(con, row[2]) if row[2] else None
        config = json.loads(row[3])
        ev.model_flags = {flag: bool(config.get(flag, True)) for flag in ABLATION_FLAGS}


def _label(evals: list[EvalRef]) -> None:
    seen: dict[tuple[str, str], int] = {}
    for ev in evals:
        seen[(ev.run_id, ev.selection_key)] = seen.get((ev.run_id, ev.selection_key), 0) + 1
    for ev in evals:
        ev.label = ev.run_id if seen[(ev.run_id, ev.selection_key)] == 1 else f"{ev.run_id} @ {ev.step}"


# --------------------------------------------------------------------------------------------
# Numbers


def stored_metrics(con: Any, evals: Sequence[EvalRef]) -> list[Metric]:
    ids = [ev.eval_id for ev in evals]
    rows = con.execute(
        "SELECT eval_id, group_kind, group_name, n_examples, success, success_std, per_repeat, "
        f"{', '.join(_EXTRA_METRIC_COLUMNS)} "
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


def _instruction_texts_sql(con: Any) -> str:
    parts = ["SELECT CAST(instruction_id AS VARCHAR) AS instruction_id, text FROM instructions"]
    if table_exists(con, "collected_instructions"):
        parts.append("SELECT CAST(instruction_id AS VARCHAR), text FROM collected_instructions")
    return "SELECT instruction_id, any_value(text) AS text FROM (" + " UNION ALL ".join(parts) + ") GROUP BY 1"


def derived_metrics(con: Any, evals: Sequence[EvalRef]) -> list[Metric]:
    """Success against the number of objects and against the instruction's length, per evaluation."""
    rows = con.execute(
        f"""SELECT p.eval_id, p.repeat, p.success, s.n_objects, tx.text
            FROM predictions p JOIN tasks t USING (task_id) JOIN scenes s ON s.scene_id = t.scene_id
            LEFT JOIN ({_instruction_texts_sql(con)}) tx ON tx.instruction_id = p.instruction_id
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
        mean, std = _mean_std(repeats)
        out.append(Metric(eval_id, kind, name, len(per[min(per)]), mean, std, repeats))

    def order(m: Metric) -> tuple:
        if m.group_kind == "n_objects":
            return (m.eval_id, m.group_kind, int(m.group_name), "")
        first = int(m.group_name.split("-")[0].rstrip("+")) if m.group_name[0].isdigit() else 10_000
        return (m.eval_id, m.group_kind, first, m.group_name)

    return sorted(out, key=order)


# --------------------------------------------------------------------------------------------
# Loss curves


def training_runs_for(con: Any, evals: Sequence[EvalRef]) -> list[dict[str, Any]]:
    """The training runs of the evaluations and their ancestors, parents first."""
    from paragon import run_of_checkpoint

    wanted: list[str] = []
    for ev in evals:
        chain, current = [], ev.run_id
        while current and current not in chain:
            chain.append(current)
            row = con.execute("SELECT parent_checkpoint FROM training_runs WHERE run_id = ?", [current]).fetchone()
            current = run_of_checkpoint(con, row[0]) if row and row[0] else None
        for run in reversed(chain):
            if run not in wanted:
                wanted.append(run)
    out = []
    for run_id in wanted:
        row = con.execute(
            """SELECT run_id, kind, parent_checkpoint, CAST(data_selection AS VARCHAR), n_examples, last_step, status,
                      CAST(model_config AS VARCHAR), CAST(recipe AS VARCHAR), encoder_id, CAST(created_at AS VARCHAR)
               FROM training_runs WHERE run_id = ?""",
            [run_id],
        ).fetchone()
        if row is None:
            continue
        config, recipe = json.loads(row[7]), json.loads(row[8])
        best = con.execute(
            "SELECT min(loss) FROM training_log WHERE run_id = ? AND phase = 'val'", [run_id]
        ).fetchone()[0]
        out.append(
            {
                "run_id": row[0],
                "kind": row[1],
                "parent_checkpoint": row[2],
                "parent_run": run_of_checkpoint(con, row[2]) if row[2] else None,
                "parent_step": _checkpoint_step(con, row[2]) if row[2] else None,
                "data_selection": json.loads(row[3]),
                "n_examples": row[4],
                "last_step": row[5],
                "status": row[6],
                "recipe": recipe.get("name"),
                "model_flags": {flag: bool(config.get(flag, True)) for flag in ABLATION_FLAGS},
                "model": {
                    k: config.get(k)
                    for k in ("num_particles", "eval_particles", "gnn_iters", "particle_dim", "text_encoder")
                },
                "encoder_id": row[9],
                "best_val": best,
                "created_at": row[10],
                "train": [
                    [int(s), float(v)]
                    for s, v in con.execute(
                        "SELECT step, loss FROM training_log WHERE run_id = ? AND phase = 'train' ORDER BY step",
                        [run_id],
                    ).fetchall()
                ],
                "val": [
                    [int(s), float(v)]
                    for s, v in con.execute(
                        "SELECT step, loss FROM training_log WHERE run_id = ? AND phase = 'val' ORDER BY step",
                        [run_id],
                    ).fetchall()
                ],
            }
        )
    return out


def _checkpoint_step(con: Any, path: str) -> int | None:
    row = con.execute("SELECT step FROM checkpoints WHERE path = ?", [path]).fetchone()
    if row:
        return int(row[0])
    name = Path(path).name
    if name.startswith("step-") and name[5:-3].isdigit():
        return int(name[5:-3])
    from paragon import run_of_checkpoint

    run = run_of_checkpoint(con, path)
    if name == "best.pt" and run:
        best = con.execute("SELECT max(step) FROM checkpoints WHERE run_id = ? AND is_best", [run]).fetchone()
        if best and best[0] is not None:
            return int(best[0])
    if run:
        last = con.execute("SELECT last_step FROM training_runs WHERE run_id = ?", [run]).fetchone()
        return int(last[0]) if last else None
    return None


def loss_charts(training: Sequence[dict[str, Any]]) -> list[dict[str, str]]:
    """One chart per lineage: a fine-tune shows its parent's training, then its own steps after it."""
    by_id = {run["run_id"]: run for run in training}
    parents = {run["parent_run"] for run in training if run["parent_run"]}
    charts = []
    for run in training:
        if run["run_id"] in parents:
            continue  # drawn with its child
        chain = [run]
        while chain[-1]["parent_run"] in by_id and by_id[chain[-1]["parent_run"]] not in chain:
            chain.append(by_id[chain[-1]["parent_run"]])
        chain.reverse()
        series, offset = [], 0
        for i, part in enumerate(chain):
            if i:  # a fine-tune's steps continue after its parent's checkpoint step
                offset += part["parent_step"] or 0
            for phase in ("train", "val"):
                points = part[phase]
                if points:
                    name = f"{part['recipe'] or part['kind']} {phase}"
                    series.append(Series(name, [offset + s for s, _ in points], [v for _, v in points]))
        title = " -> ".join(part["run_id"] for part in chain)
        note = (
            "fine-tuning steps continue after the parent's checkpoint step"
            if len(chain) > 1
            else f"{run['kind']} run, {run['last_step']} steps"
        )
        charts.append(
            {
                "title": title,
                "note": note,
                "svg": line_chart(f"loss: {title}", series, x_label="step", y_label="loss"),
            }
        )
    return charts


# --------------------------------------------------------------------------------------------
# Data behind it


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


def _crowd_scores(workspace: Workspace, data: dict[str, Any]) -> None:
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


# --------------------------------------------------------------------------------------------
# Gallery


def _top_words(tokens: Sequence[str], weights: Sequence[float], most: int = 3) -> list[tuple[str, float]]:
    arr = np.asarray(weights, dtype=float)
    if not len(arr) or float(arr.max()) <= 0:
        return []
    words = [i for i in np.argsort(-arr, kind="stable") if any(ch.isalnum() for ch in tokens[i])]
    if not words:
        return []
    top = arr[words[0]]
    keep = [i for i in words[:most] if arr[i] >= 0.5 * top]
    return [(tokens[i], float(arr[i])) for i in sorted(keep)]


def _distinct_tasks(rows: Sequence[tuple], size: int, avoid: set[str] | None = None) -> list[tuple]:
    """The first ``size`` rows (instruction, task, success) of distinct tasks, none of ``avoid``."""
    seen, out = set(avoid or ()), []
    for row in rows:
        if row[1] not in seen:
            seen.add(row[1])
            out.append(row)
        if len(out) == size:
            break
    return out


def gallery_eval(evals: Sequence[EvalRef], wanted: str | None) -> EvalRef | None:
    """The evaluation whose tasks the gallery shows: ``wanted``, else a fine-tuned run on the human test."""
    if wanted:
        for ev in evals:
            if wanted in (ev.eval_id, ev.run_id):
                return ev
        raise ReportError(f"--gallery-eval {wanted}: not an evaluation (or run) of this report")
    ranked = sorted(evals, key=lambda ev: (not ev.human_test, ev.kind != "finetune"))
    return ranked[0] if ranked else None


def gallery(workspace: Workspace, evals: Sequence[EvalRef], chosen: EvalRef, size: int) -> dict[str, Any]:
    """The ``size`` best and worst examples of ``chosen`` (mean success over repeats), drawn."""
    import cv2

    from paragon import draw_particles, load_tasks, read_image
    from paragon_data.camera import TABLE_TOP_Z, Camera
    from paragon_data.programs import Program, holds

    with workspace.connect(read_only=True) as con:
        ranked = con.execute(
            "SELECT instruction_id, any_value(task_id), avg(success) FROM predictions WHERE eval_id = ? "
            "GROUP BY 1 ORDER BY 3 DESC, 1",
            [chosen.eval_id],
        ).fetchall()
        if not ranked:
            return {"eval_id": chosen.eval_id, "label": chosen.label, "best": [], "worst": []}
        best = _distinct_tasks(ranked, size)
        worst = [r for r in _distinct_tasks(ranked[::-1], size, {r[1] for r in best}) if r not in best]
        picked = best + worst
        ids = [r[0] for r in picked]
        preds = {
            r[0]: r[1:]
            for r in con.execute(
                "SELECT instruction_id, particles, weights, success FROM predictions "
                "WHERE eval_id = ? AND repeat = 0 AND list_contains(?, instruction_id)",
                [chosen.eval_id, ids],
            ).fetchall()
        }
        attention = {}
        if table_exists(con, "prediction_attention"):
            attention = {
                r[0]: [json.loads(v) for v in r[1:]]
                for r in con.execute(
                    "SELECT instruction_id, tokens, subject, objects, relations, subject_belief, object_belief "
                    "FROM prediction_attention WHERE eval_id = ? AND list_contains(?, instruction_id)",
                    [chosen.eval_id, ids],
                ).fetchall()
            }
        texts = dict(
            con.execute(
                f"SELECT instruction_id, text FROM ({_instruction_texts_sql(con)}) "
                "WHERE list_contains(?, instruction_id)",
                [ids],
            ).fetchall()
        )
        others = {}
        for ev in evals:
            if ev.eval_id != chosen.eval_id and ev.selection_key == chosen.selection_key:
                for iid, value in con.execute(
                    "SELECT instruction_id, avg(success) FROM predictions WHERE eval_id = ? "
                    "AND list_contains(?, instruction_id) GROUP BY 1",
                    [ev.eval_id, ids],
                ).fetchall():
                    others.setdefault(iid, []).append({"label": ev.label, "kind": ev.kind, "success": float(value)})
        task_ids = sorted({r[1] for r in picked})
        names: dict[str, list[str]] = {}
        for task_id, _index, name in con.execute(
            "SELECT t.task_id, o.obj_index, o.name FROM tasks t JOIN objects o USING (scene_id) "
            "WHERE list_contains(?, t.task_id) ORDER BY 1, 2",
            [task_ids],
        ).fetchall():
            names.setdefault(task_id, []).append(name)
        programs = dict(
            con.execute(
                "SELECT task_id, signature || CASE WHEN ambiguous THEN ' (ambiguous)' ELSE '' END FROM tasks "
                "WHERE list_contains(?, task_id)",
                [task_ids],
            ).fetchall()
        )
    tasks = load_tasks(workspace, task_ids)

    def card(row: tuple) -> dict[str, Any]:
        iid, task_id, mean = row
        task = tasks[task_id]
        particles, weights, first = preds.get(iid, ([], [], None))
        points = np.asarray(particles, dtype=float).reshape(-1, 2)
        w = np.asarray(weights, dtype=float)
        camera = Camera.from_json(task.camera)
        image_uri = ""
        if len(points):
            ok = holds(Program.from_json(task.program), points, task.layout)
            uv = camera.project(np.column_stack([points, np.full(len(points), TABLE_TOP_Z)]))
            true_uv = camera.project(np.array([[task.after[0], task.after[1], TABLE_TOP_Z]]))[0]
            picture = draw_particles(read_image(workspace, task.image_path), uv, w, ok, true_uv, min_width=480)
            encoded, data = cv2.imencode(
                ".jpg", cv2.cvtColor(picture, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 88]
            )
            if encoded:
                image_uri = "data:image/jpeg;base64," + base64.b64encode(data.tobytes()).decode("ascii")
        parsed = None
        if iid in attention:
            tokens, subject, objects, relations, subject_belief, object_belief = attention[iid]
            objs = names.get(task_id, [])

            def grounded(belief: Sequence[float]) -> dict[str, Any] | None:
                if not belief:
                    return None
                k = int(np.argmax(belief))
                return {"object": objs[k] if k < len(objs) else f"object {k}", "belief": float(belief[k])}

            parsed = {
                "tokens": tokens,
                "rows": [{"name": "subject", "weights": subject}]
                + [
                    row
                    for n, (o, r) in enumerate(zip(objects, relations), start=1)
                    for row in ({"name": f"relation {n}", "weights": r}, {"name": f"object {n}", "weights": o})
                ],
                "subject": {"words": _top_words(tokens, subject), "grounded": grounded(subject_belief)},
                "triplets": [
                    {
                        "slot": n,
                        "relation": _top_words(tokens, r),
                        "object": _top_words(tokens, o),
                        "grounded": grounded(b) if b else None,
                    }
                    for n, (o, r, b) in enumerate(
                        zip(objects, relations, object_belief or [[]] * len(objects)), start=1
                    )
                ],
            }
        return {
            "instruction_id": iid,
            "task_id": task_id,
            "text": texts.get(iid, ""),
            "program": programs.get(task_id, ""),
            "group": task.group,
            "target": names.get(task_id, [""] * (task.target_index + 1))[task.target_index],
            "n_objects": task.n_objects,
            "success": float(mean),
            "success_repeat0": None if first is None else float(first),
            "others": others.get(iid, []),
            "image": image_uri,
            "parsed": parsed,
        }

    return {
        "eval_id": chosen.eval_id,
        "label": chosen.label,
        "selection": selection_title(chosen.selection, chosen.writers),
        "best": [card(r) for r in best],
        "worst": [card(r) for r in worst],
    }


# --------------------------------------------------------------------------------------------
# The human ceiling: people placing the object from the instruction (the verification round)

HUMAN_CEILING_SEED = 0  # seeds the bootstrap over tasks of the human row
UNFOLLOWED_SHOWN = 12  # instructions people could not follow, listed in the gallery


def _verifiers_label(sources: set[str]) -> str:
    """Who placed the objects: a row the simulated crowd filled is never called human."""
    if sources == {"human"}:
        return "people (verification round)"
    if sources == {"simulated"}:
        return "simulated verifiers (no people)"
    return "people and simulated verifiers"


def human_row(con: Any, selection: dict[str, Any]) -> dict[str, Any] | None:
    """The human ceiling of one data selection, in the cells of Table II: the share of
    verifications that placed the object where the program holds (``verifications.success``;
    "cannot follow" and "several fit" count as not followed), per category and ambiguity, each
    with a 95% bootstrap interval over tasks (``paragon.bootstrap_interval``, as the
    model's). Collected selections read people's instructions of that human split, template
    ones the verify gold units (the tasks' templated instructions) of that split. None when no
    verification falls in the selection."""
    from paragon import bootstrap_interval

    source = selection.get("source", "template")
    writers = {"human": ("human",), "simulated": ("simulated",), "collected": ("human", "simulated")}.get(source)
    rows = verification.human_success(con, selection.get("split"), writers)
    if not rows:
        return None
    tasks = np.array([r[0] for r in rows])
    success = np.array([r[4] for r in rows], float)
    base = np.array(["single" if r[1] == "single" else ("comp*" if r[2] else "comp") for r in rows])
    ambiguous = np.array([bool(r[3]) for r in rows])
    rng = np.random.default_rng(HUMAN_CEILING_SEED)
    groups = {"overall": np.ones(len(rows), bool)}
    for c in CATEGORIES:
        groups[c] = base == c
        groups[f"{c}/unambiguous"] = (base == c) & ~ambiguous
        groups[f"{c}/ambiguous"] = (base == c) & ambiguous
    cells: dict[str, dict[str, Any] | None] = {}
    for name, mask in groups.items():
        if not mask.any():
            cells[name] = None
            continue
        low, high = bootstrap_interval(success[mask], tasks[mask], rng)
        cells[name] = {"success": float(success[mask].mean()), "n": int(mask.sum()), "ci": (low, high),
                       "n_tasks": int(len(set(tasks[mask]))), "group": f"human:{name}"}  # fmt: skip
    return {"label": _verifiers_label({r[5] for r in rows}), "cells": cells}


# --------------------------------------------------------------------------------------------
# Putting it together


def _cell(metrics: dict[tuple[str, str, str], Metric], eval_id: str, kind: str, name: str) -> dict[str, Any] | None:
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


def _selection_section(
    key: str, members: list[EvalRef], metrics: Sequence[Metric], index: dict, human: dict[str, Any] | None
) -> dict[str, Any]:
    """Tables and charts of the evaluations of one data selection, with its human row (``human_row``)."""
    ids = {ev.eval_id for ev in members}
    title = selection_title(members[0].selection, members[0].writers)

    def groups_of(kind: str) -> list[str]:
        return list(dict.fromkeys(m.group_name for m in metrics if m.group_kind == kind and m.eval_id in ids))

    def grid(kind: str, names: list[str]) -> list[dict[str, Any]]:
        return [{"eval": ev, "cells": [_cell(index, ev.eval_id, kind, n) for n in names]} for ev in members]

    rows = []
    for ev in members:
        cells = {"overall": _cell(index, ev.eval_id, "overall", "all")}
        for c in CATEGORIES:
            cells[c] = _cell(index, ev.eval_id, "category", c)
            for a in AMBIGUITY:
                cells[f"{c}/{a}"] = _cell(index, ev.eval_id, "cell", f"{c}/{a}")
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
            {"relation": r, "cells": [_cell(index, ev.eval_id, "relation", r) for ev in members]} for r in relations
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
    _crowd_scores(workspace, data)
    writers = {s["split"]: {"human": s["human"], "simulated": s["simulated"]} for s in data["splits"]}
    for ev in evals:
        ev.writers = writers.get(ev.selection.get("split") or "")
    index = {(m.eval_id, m.group_kind, m.group_name): m for m in metrics}

    selections = []
    for key in sorted({ev.selection_key for ev in evals}, key=lambda k: (not k.endswith("/test"), k)):
        members = sorted(
            [ev for ev in evals if ev.selection_key == key], key=lambda ev: (ev.kind != "train", ev.created_at)
        )
        selections.append(_selection_section(key, members, metrics, index, humans[key]))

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
                    "before": _cell(index, parent.eval_id, kind, name),
                    "after": _cell(index, ev.eval_id, kind, name),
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
                            "cells": [_cell(index, ev.eval_id, "overall", "all")]
                            + [_cell(index, ev.eval_id, "category", c) for c in CATEGORIES],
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
                *(getattr(m, column) for column in _EXTRA_METRIC_COLUMNS),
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
