"""Choosing the evaluations a report shows (``resolve_runs``): evaluation ids, training runs,
checkpoints, and the parents fine-tuned runs are compared with."""

from __future__ import annotations

import json
from typing import Any, Iterable, Sequence

from paragon_data.report.records import ABLATION_FLAGS, EvalRef, ReportError
from paragon_data.workspace import Workspace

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
