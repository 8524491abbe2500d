"""What a simulated worker sees of a task: its scene's objects and the program, from the workspace;
and ``CrowdError``, raised where a batch cannot be simulated as asked."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from paragon_data.instructions import (
    ObjectWords,
)
from paragon_data.programs import Program
from paragon_data.workspace import Workspace

# --- scenes ------------------------------------------------------------------------------------


class CrowdError(ValueError):
    """The batch cannot be simulated as asked."""


@dataclass(frozen=True)
class SceneObject(ObjectWords):
    """An object as ``instructions`` reads it, plus where it stands in the viewer's frame."""

    right: float  # metres along the viewer's rightward axis
    away: float  # metres away from the viewer


@dataclass(frozen=True)
class TaskScene:
    """What a worker sees of one task: the objects and the program behind the move."""

    task_id: str
    objects: tuple[SceneObject, ...]
    program: Program


def load_task_scenes(ws: Workspace, task_ids: Sequence[str]) -> dict[str, TaskScene]:
    """Programs and objects of ``task_ids`` from the workspace database (CrowdError if any is missing)."""
    with ws.connect(read_only=True) as con:
        tasks = con.execute(
            "SELECT t.task_id, t.scene_id, t.program, s.frame_right, s.frame_away FROM tasks t "
            "JOIN scenes s USING (scene_id) WHERE t.task_id IN (SELECT unnest(?::VARCHAR[]))",
            [list(task_ids)],
        ).fetchall()
        scene_ids = sorted({row[1] for row in tasks})
        objects = con.execute(
            "SELECT scene_id, obj_index, catalog_id, kind, colour, size, x, y FROM objects "
            "WHERE scene_id IN (SELECT unnest(?::VARCHAR[])) ORDER BY scene_id, obj_index",
            [scene_ids],
        ).fetchall()
    missing = sorted(set(task_ids) - {row[0] for row in tasks})
    if missing:
        raise CrowdError(
            f"{len(missing)} task(s) of the batch are not in the workspace {ws.root} (e.g. {missing[0]}); "
            "pass the workspace the batch was made from with -w"
        )
    by_scene: dict[str, list[tuple]] = {}
    for row in objects:
        by_scene.setdefault(row[0], []).append(row)
    scenes = {}
    for task_id, scene_id, program, right, away in tasks:
        r, a = np.asarray(right, float), np.asarray(away, float)
        objs = tuple(
            SceneObject(
                catalog_id=o[2],
                kind=o[3],
                colour=o[4],
                size=o[5],
                right=float(np.dot((o[6], o[7]), r)),
                away=float(np.dot((o[6], o[7]), a)),
            )
            for o in by_scene[scene_id]
        )
        scenes[task_id] = TaskScene(task_id=task_id, objects=objs, program=Program.from_json(program))
    return scenes
