"""The gallery: one evaluation's best and worst tasks, each the before image with its particles,
the instruction and the words the soft parser attended to, and the instructions people could
not follow."""

from __future__ import annotations

import base64
import json
from typing import Any, Sequence

import numpy as np

from paragon_data.report.metrics import instruction_texts_sql
from paragon_data.report.records import EvalRef, ReportError, selection_title
from paragon_data.workspace import Workspace, table_exists

# Words per row of a gallery card's attention table: a long instruction wraps onto more rows
# instead of running past the card's edge.
ATTENTION_COLUMNS = 10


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
                f"SELECT instruction_id, text FROM ({instruction_texts_sql(con)}) "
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
