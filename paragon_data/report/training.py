"""Loss curves of the reported runs (``training_log``), a fine-tuned run shown after its parent's
training."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Sequence

from paragon_data.charts import Series, line_chart
from paragon_data.report.records import ABLATION_FLAGS, EvalRef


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
