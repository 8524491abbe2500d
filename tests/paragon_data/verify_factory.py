"""Verify batches for tests: the rows ``make-hits --kind verify`` stores, a minimal batch.json, and
verifiers' results files in MTurk's format.

Built on the hand-made workspace of ``tests.paragon_data.ingest.helpers`` (tasks, objects, a
write batch), with a scene row per task (the nominal camera, the workspace bounds) so clicks can
be scored, and the target and its reference moved apart on the table.
"""

from __future__ import annotations

import csv
import io
import json
from dataclasses import dataclass, field
from datetime import datetime, timedelta
from typing import Sequence

import numpy as np

from paragon_data.camera import NOMINAL_EYE, NOMINAL_TARGET, TABLE_TOP_Z, Camera
from paragon_data.relations import Frame
from paragon_data.scenes import WORKSPACE_BOUNDS
from paragon_data.verification import TaskGeometry, load_geometry, score_click
from paragon_data.workspace import Workspace
from tests.paragon_data.ingest.helpers import RESULT_COLUMNS, java, scene_id, task_id

VBATCH = "b0000beef"
CAMERA = Camera(eye=NOMINAL_EYE, target=NOMINAL_TARGET, up=(0.0, 0.0, 1.0), fov_deg=45.0, width=640, height=480)
TARGET_AT, REFERENCE_AT = (0.25, -0.15), (0.0, 0.05)


def add_scenes(ws: Workspace, n_scenes: int = 12) -> None:
    """A scene row per task of ``seed_workspace`` (camera, viewer frame, bounds); each target and
    its reference placed apart."""
    frame = Frame.from_camera(CAMERA.eye, CAMERA.target, CAMERA.up)
    with ws.connect() as con:
        for i in range(n_scenes):
            con.execute(
                """INSERT INTO scenes (scene_id, run_id, scene_index, seed, split, n_objects, ambiguous, table_rgba,
                       light_direction, light_color, camera, frame_right, frame_away, workspace_bounds, settle_steps,
                       created_at)
                   VALUES (?, 'run0', ?, 0, 'train', 2, false, [1, 1, 1, 1], [0, 0, 1], [1, 1, 1], ?, ?, ?, ?, 0, ?)""",
                [scene_id(i), i, CAMERA.to_json(), list(frame.right), list(frame.away), list(WORKSPACE_BOUNDS),
                 datetime(2026, 1, 1)],
            )  # fmt: skip
            for index, (x, y) in enumerate((TARGET_AT, REFERENCE_AT)):
                con.execute(
                    "UPDATE objects SET x = ?, y = ? WHERE scene_id = ? AND obj_index = ?", [x, y, scene_id(i), index]
                )


def geometry_of(ws: Workspace, task_index: int) -> TaskGeometry:
    with ws.connect(read_only=True) as con:
        return load_geometry(con, [task_id(task_index)])[task_id(task_index)]


def clicks(ws: Workspace, task_index: int) -> tuple[tuple[float, float], tuple[float, float]]:
    """(a pixel where the task's program holds, one where it does not), each on the table."""
    geometry = geometry_of(ws, task_index)
    xmin, xmax, ymin, ymax = WORKSPACE_BOUNDS
    grid = np.array([(x, y) for x in np.linspace(xmin, xmax, 41) for y in np.linspace(ymin, ymax, 41)])
    pixels = CAMERA.project(np.column_stack([grid, np.full(len(grid), TABLE_TOP_Z)])).round(1)
    seen = (pixels[:, 0] >= 0) & (pixels[:, 0] <= CAMERA.width) & (pixels[:, 1] >= 0) & (pixels[:, 1] <= CAMERA.height)
    # scored at the rounded pixel a verifier's page writes (one decimal)
    ok = np.array([score_click(geometry, u, v).success for u, v in pixels]) & seen
    wrong = ~ok & seen
    assert ok.any() and wrong.any()
    good, bad = pixels[np.argmax(ok)], pixels[np.argmax(wrong)]
    return (float(good[0]), float(good[1])), (float(bad[0]), float(bad[1]))


def vhit(index: int) -> str:
    return f"{VBATCH}-h{index:04d}"


def add_verify_batch(ws: Workspace, hits: Sequence[Sequence[tuple[str | None, int]]]) -> None:
    """A verify batch VBATCH: HIT h (1-based) holds units (answer_id or None for gold, task index).

    Non-gold units show the answer's text and name its writer as author; gold units show a
    templated instruction. Writes ``hits/VBATCH/batch.json`` in the contract's shape.
    """
    manifest_hits = []
    with ws.connect() as con:
        n_units = sum(len(h) for h in hits)
        con.execute(
            "INSERT INTO hit_batches VALUES (?, ?, ?, ?, 5, 2, 0.5, ?, ?, 0, 'verify')",
            [VBATCH, datetime(2026, 1, 2), f"hits/{VBATCH}", json.dumps({"verifiers": 2}), len(hits), n_units],
        )
        for h, units in enumerate(hits, start=1):
            con.execute("INSERT INTO hits VALUES (?, ?, ?)", [vhit(h), VBATCH, h])
            listed = []
            for k, (answer_id, task_index) in enumerate(units, start=1):
                text, author = ("Put the object to the left of the other one.", None)
                if answer_id is not None:
                    text, author = con.execute(
                        "SELECT text, worker_id FROM answers WHERE answer_id = ?", [answer_id]
                    ).fetchone()
                image = f"images/{task_id(task_index)}-before.png"
                con.execute(
                    "INSERT INTO verify_units VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)",
                    [vhit(h), VBATCH, k, task_id(task_index), answer_id, answer_id is None, text, author, image],
                )
                listed.append(
                    {"position": k, "task_id": task_id(task_index), "answer_id": answer_id, "gold": answer_id is None,
                     "text": text, "author_worker_id": author, "before": image, "image_size": [640, 480]}
                )  # fmt: skip
            manifest_hits.append({"hit_id": vhit(h), "hit_index": h, "author_hashes": [], "units": listed})
    folder = ws.root / "hits" / VBATCH
    folder.mkdir(parents=True, exist_ok=True)
    manifest = {"format": "paragon-hit-batch/1", "kind": "verify", "batch_id": VBATCH, "seed": 0,
                "settings": {"verifiers": 2, "units_per_hit": 5}, "hits": manifest_hits,
                "n_hits": len(hits), "n_units": n_units}  # fmt: skip
    (folder / "batch.json").write_text(json.dumps(manifest))


@dataclass
class Verifier:
    """One verify assignment: per unit k, its answer fields (``click_x``, ``click_y``, ``verdict``,
    ``reason``, ``seconds``; missing ones are left empty)."""

    assignment_id: str
    worker_id: str
    hit: int
    units: list[dict[str, object]]
    status: str = "Submitted"
    submit: datetime = datetime(2026, 3, 2, 12, 0, 0)
    extra: dict[str, str] = field(default_factory=dict)


def placed(uv: tuple[float, float], seconds: float = 12.0) -> dict[str, object]:
    return {"click_x": uv[0], "click_y": uv[1], "verdict": "placed", "seconds": seconds}


def verify_csv(assignments: Sequence[Verifier], flatten: bool = False, units: int = 3) -> bytes:
    """A batch-results file (every field quoted) of verify assignments."""
    fields = [f"{f}_{k}" for k in range(1, units + 1) for f in ("click_x", "click_y", "verdict", "reason", "seconds")]
    answer_cols = ["batch_id", "hit_id", *fields] if flatten else ["taskAnswers"]
    header = [*RESULT_COLUMNS, "Input.batch_id", "Input.hit_id", *(f"Answer.{c}" for c in answer_cols)]
    out = io.StringIO(newline="")
    writer = csv.writer(out, quoting=csv.QUOTE_ALL, lineterminator="\r\n")
    writer.writerow(header)
    for a in assignments:
        answers: dict[str, object] = {"batch_id": VBATCH, "hit_id": vhit(a.hit)}
        for k, unit in enumerate(a.units, start=1):
            answers.update({f"{name}_{k}": "" if value is None else value for name, value in unit.items()})
        row = {
            "HITId": vhit(a.hit), "HITTypeId": "VTYPE", "Title": "Place the object", "Reward": "$0.50",
            "RequesterAnnotation": f"paragon:serve:{VBATCH}", "AssignmentId": a.assignment_id,
            "WorkerId": a.worker_id, "AssignmentStatus": a.status,
            "AcceptTime": java(a.submit - timedelta(seconds=60), "PDT"), "SubmitTime": java(a.submit, "PDT"),
            "ApprovalTime": "2026-03-03 10:00:00 UTC" if a.status == "Approved" else "",
            "WorkTimeInSeconds": "60", "LifetimeApprovalRate": "100% (5/5)",
            "Input.batch_id": VBATCH, "Input.hit_id": vhit(a.hit),
        }  # fmt: skip
        if flatten:
            row.update({f"Answer.{key}": str(value) for key, value in answers.items()})
        else:
            row["Answer.taskAnswers"] = json.dumps([answers])
        row.update(a.extra)
        writer.writerow([row.get(c, "") for c in header])
    return out.getvalue().encode("utf-8")
