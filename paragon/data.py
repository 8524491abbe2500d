"""Placement examples read from a workspace (``paragon.batches`` pads them into the model's batches).

The one data interface of ``paragon``: usable from a notebook as well as from the CLI.

```python
from paragon.data import load_examples
from paragon.batches import collate
examples = load_examples(workspace, split="train", source="template")  # list[Example]
```

**Selection.** ``source='template'`` reads the generator's instructions (``instructions`` with
``source = 'template'``) and the structured split of their task (``tasks.split``: ``train`` /
``test``). ``source='human'`` reads ingest's view ``human_instructions(instruction_id, task_id,
text, source, split, ...)``: approved instructions written by people, with the human split
(``train`` / ``val`` / ``test``; NULL until ``paragon-data split`` ran, so such rows are read only
with ``split=None``). ``source='collected'`` reads every approved collected instruction (view
``collected_instructions``: people and the simulated crowd), and a source named there (e.g.
``simulated``) only its rows; any other value reads ``instructions`` rows of that source with
the structured split. ``split=None`` takes every split. ``DataSelection`` is that choice as a
value, stored with every training and evaluation run.

**Coordinates.** Placements and object positions are *normalised workspace coordinates*: the
scene's ``workspace_bounds`` (xmin, xmax, ymin, ymax) in table metres map to [-1, 1] x [-1, 1]
(``normalise`` / ``denormalise``). Pixel boxes are divided by the image width and height.

**Objects.** Every object of the scene, in ``obj_index`` order, so that program indices, the
subject index and batch positions agree. An object with no box in the before image (fully
occluded or out of view) gets the box of its projected footprint and ``visible = False``.

**What the model observes.** The before image's crops, the per-object pixel boxes (the
renderer's segmentation stands in for a detector, as in the paper), the stored camera, the
workspace bounds and the instruction. The objects' positions and footprint radii the model reads
(``Example.obj_pos``, ``Example.obj_radius``) are estimated from the boxes and the camera
(``paragon_data.camera.Camera.footprints_from_boxes``), in training and at inference alike; the
simulator's settled positions and the catalog's radii (``TaskRecord.centres``, ``radii``), the
program and the true placement are read only by the loss's targets and by scoring.
``paragon.batches.collate(..., supervision=False)`` leaves every such key out of the batch (``OBSERVED_KEYS``).

**Features** (``Example.parse``, ``word_emb``, ``obj_feat``, ``crops``) are attached after
loading by ``paragon.cache.attach_features``, from the workspace cache: spaCy parses, frozen text
vectors, crops of the before image (``paragon.encoders.crop_boxes``: the stored boxes padded by
``config.crop_padding`` px) and, for a frozen vision encoder, crop features.
"""

from __future__ import annotations

import hashlib
from dataclasses import asdict, dataclass, field
from typing import Any, Sequence

import duckdb
import numpy as np
import pandas as pd
import torch

from paragon_data.model_interface import (
    TABLE_TOP_Z,
    Camera,
    Frame,
    Layout,
    ObjectWords,
    Workspace,
    decode_image,
    image_store,
    table_exists,
)

HUMAN_VIEW = "human_instructions"  # ingest's approved instructions written by people, with their split
COLLECTED_VIEW = "collected_instructions"  # every approved collected instruction (people and simulated)


# --------------------------------------------------------------------------------------------
# Coordinates


def _bounds_parts(bounds: Any, like: Any) -> tuple[Any, Any, Any, Any]:
    if isinstance(like, torch.Tensor):
        b = torch.as_tensor(bounds, dtype=like.dtype, device=like.device)
    else:
        b = np.asarray(bounds, dtype=float)
    return b[..., 0], b[..., 1], b[..., 2], b[..., 3]


def normalise(points: Any, bounds: Any) -> Any:
    """Table metres ``(..., 2)`` to normalised workspace coordinates in [-1, 1].

    ``bounds`` is ``(xmin, xmax, ymin, ymax)``, or ``(..., 4)`` broadcastable against
    ``points[..., 0]`` (for a batch of particles ``(B, K, 2)`` pass ``bounds[:, None]``).
    Works on numpy arrays and torch tensors alike.
    """
    xmin, xmax, ymin, ymax = _bounds_parts(bounds, points)
    x = 2.0 * (points[..., 0] - xmin) / (xmax - xmin) - 1.0
    y = 2.0 * (points[..., 1] - ymin) / (ymax - ymin) - 1.0
    return torch.stack([x, y], dim=-1) if isinstance(points, torch.Tensor) else np.stack([x, y], axis=-1)


def denormalise(points: Any, bounds: Any) -> Any:
    """Normalised workspace coordinates ``(..., 2)`` back to table metres (inverse of ``normalise``)."""
    xmin, xmax, ymin, ymax = _bounds_parts(bounds, points)
    x = xmin + (points[..., 0] + 1.0) * 0.5 * (xmax - xmin)
    y = ymin + (points[..., 1] + 1.0) * 0.5 * (ymax - ymin)
    return torch.stack([x, y], dim=-1) if isinstance(points, torch.Tensor) else np.stack([x, y], axis=-1)


# --------------------------------------------------------------------------------------------
# Tasks and examples


@dataclass(frozen=True)
class DataSelection:
    """Which examples a run reads: stored as JSON with training and evaluation runs.

    Attributes:
        split: ``train`` / ``test`` (structured) or the human view's splits; None = all.
        source: ``template``, ``human``, ``collected``, ``simulated`` or another
            ``instructions.source`` (module doc).
        limit: at most this many examples (the first by task id), 0 = all.
        exclude_hit_scenes: leave out every scene with a task in a HIT batch: structured
            pretraining then never sees a scene that human instructions are collected for, so
            the human test measures generalisation to unseen scenes.
    """

    split: str | None = "train"
    source: str = "template"
    limit: int = 0
    exclude_hit_scenes: bool = False

    def __post_init__(self) -> None:
        if self.limit < 0:
            raise ValueError(f"data limit={self.limit}: expected >= 0 (0 = all)")
        if not self.source:
            raise ValueError("data source must be 'template', 'human' or an instructions.source value")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "DataSelection":
        return cls(**{k: data[k] for k in ("split", "source", "limit", "exclude_hit_scenes") if k in data})


@dataclass(frozen=True)
class TaskRecord:
    """One placement task as the model and the evaluator see it (shared by its instructions).

    Attributes:
        centres: ``(O, 2)`` object footprint centres, table metres (objects in obj_index order).
        radii: ``(O,)`` footprint radii, metres.
        boxes: ``(O, 4)`` pixel boxes (x0, y0, x1, y1) in the before image.
        visible: ``(O,)`` whether the box came from the segmentation (else projected).
        bounds: ``(xmin, xmax, ymin, ymax)`` workspace bounds, metres.
        after: ``(2,)`` the target's true placement, metres.
        objects: what each object is, as the generator's grammar words it (``paragon.phrases``).
    """

    task_id: str
    scene_id: str
    split: str
    program: str
    category: str
    comp_star: bool
    ambiguous: bool
    signature: str
    relations: tuple[str, ...]
    target_index: int
    n_objects: int
    centres: np.ndarray
    radii: np.ndarray
    boxes: np.ndarray
    visible: np.ndarray
    bounds: tuple[float, float, float, float]
    frame_right: tuple[float, float]
    frame_away: tuple[float, float]
    after: np.ndarray
    image_path: str
    image_size: tuple[int, int]
    camera: str
    objects: tuple[ObjectWords, ...]

    @property
    def layout(self) -> Layout:
        """The scene as ``paragon_data.programs.success`` takes it."""
        return Layout(
            centres=self.centres,
            radii=self.radii,
            frame=Frame(right=self.frame_right, away=self.frame_away),
            bounds=self.bounds,
        )

    @property
    def group(self) -> str:
        """``single``, ``comp`` or ``comp*``, with ``/ambiguous`` appended when it is."""
        base = "single" if self.category == "single" else ("comp*" if self.comp_star else "comp")
        return base + ("/ambiguous" if self.ambiguous else "")


@dataclass
class Example:
    """One instruction of one task: the unit the model trains and is evaluated on.

    The geometric fields are filled by ``load_examples``; ``parse``, ``word_emb``, ``obj_feat``
    and ``crops`` are attached later (``paragon.cache``), which is why the dataclass is mutable.

    Attributes:
        obj_pos: ``(O, 2)`` normalised footprint centres, estimated from the boxes and the camera.
        obj_radius: ``(O,)`` footprint radii in metres, estimated the same way.
        obj_box: ``(O, 4)`` pixel boxes divided by image width / height.
        target_pos: ``(2,)`` normalised true placement.
        subject_index: index of the moved object among the objects.
        parse: a ``paragon.parsing.Parse`` of ``text``.
        word_emb: ``(L, Dw)`` one text-encoder vector per spaCy token (float16 from the cache).
        obj_feat: ``(O, Dv)`` frozen crop features (float16), or None when the model encodes crops.
        crops: ``(O, 3, S, S)`` uint8 crop pixels (RGB), or None.
    """

    instruction_id: str
    task_id: str
    text: str
    source: str
    task: TaskRecord
    obj_pos: np.ndarray
    obj_radius: np.ndarray
    obj_box: np.ndarray
    target_pos: np.ndarray
    subject_index: int
    parse: Any = None
    word_emb: np.ndarray | None = None
    obj_feat: np.ndarray | None = None
    crops: np.ndarray | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def program(self) -> str:
        return self.task.program

    @property
    def layout(self) -> Layout:
        return self.task.layout

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        return self.task.bounds

    @property
    def split(self) -> str:
        return self.task.split


def count_instructions(workspace: Workspace, selection: DataSelection) -> int:
    """How many examples a selection holds (0 when, e.g., no human instructions are ingested yet)."""
    with workspace.connect(read_only=True) as con:
        try:
            return len(_instruction_rows(con, selection))
        except ValueError:
            return 0


def _collected_query(con: duckdb.DuckDBPyConnection, view: str, source: str | None) -> tuple[str, list[Any]]:
    """SELECT (instruction_id, task_id, text, source, split) from one of ingest's views."""
    if not table_exists(con, view):
        raise ValueError(
            f"no collected instructions in this workspace (view {view} is missing): "
            "collect and ingest them first (paragon-data ingest, qc, split)"
        )
    columns = [d[0] for d in con.execute(f"SELECT * FROM {view} LIMIT 0").description]
    id_col = next((c for c in ("instruction_id", "answer_id", "assignment_id") if c in columns), None)
    ident = f"CAST({id_col} AS VARCHAR)" if id_col else "task_id || '-h' || CAST(row_number() OVER () AS VARCHAR)"
    src = "CAST(source AS VARCHAR)" if "source" in columns else "'human'"
    sql = f"SELECT {ident} AS instruction_id, task_id, text, {src} AS source, split FROM {view}"
    if source is not None and "source" in columns:
        return f"SELECT * FROM ({sql}) WHERE source = ?", [source]
    return sql, []


def _instruction_rows(con: duckdb.DuckDBPyConnection, selection: DataSelection) -> list[tuple[str, str, str, str, str]]:
    """(instruction_id, task_id, text, source, split) of the selection, ordered by task and id."""
    source = selection.source
    collected_sources: set[str] = set()
    if source not in ("template", "human", "collected") and table_exists(con, COLLECTED_VIEW):
        collected_sources = {r[0] for r in con.execute(f"SELECT DISTINCT source FROM {COLLECTED_VIEW}").fetchall()}
    if source == "human":
        sql, params = _collected_query(con, HUMAN_VIEW, None)
    elif source == "collected":
        sql, params = _collected_query(con, COLLECTED_VIEW, None)
    elif source in collected_sources:
        sql, params = _collected_query(con, COLLECTED_VIEW, source)
    else:
        sql = (
            "SELECT i.instruction_id, i.task_id, i.text, i.source, t.split FROM instructions i "
            "JOIN tasks t USING (task_id) WHERE i.source = ?"
        )
        params = [source]
    if selection.split is not None:
        sql = f"SELECT * FROM ({sql}) WHERE split = ?"
        params = [*params, selection.split]
    if selection.exclude_hit_scenes and table_exists(con, "hit_units"):
        sql = (
            f"SELECT s.* FROM ({sql}) s JOIN tasks t USING (task_id) WHERE t.scene_id NOT IN "
            "(SELECT x.scene_id FROM hit_units u JOIN tasks x USING (task_id))"
        )
    rows = con.execute(f"SELECT * FROM ({sql}) ORDER BY 2, 1", params).fetchall()
    if selection.limit:
        rows = rows[: selection.limit]
    return rows


def load_tasks(workspace: Workspace, task_ids: Sequence[str]) -> dict[str, TaskRecord]:
    """The tasks ``task_ids`` with their scene layout and before-image boxes, by task id."""
    wanted = sorted(set(task_ids))
    if not wanted:
        return {}
    with workspace.connect(read_only=True) as con:
        con.register("wanted", pd.DataFrame({"task_id": pd.Series(wanted, dtype=object)}))
        task_rows = con.execute(
            """
            SELECT t.task_id, t.scene_id, t.split, CAST(t.program AS VARCHAR), t.category, t.comp_star,
                   t.ambiguous, t.signature, t.relation_1, t.relation_2, t.relation_3, t.target_index,
                   s.n_objects, s.workspace_bounds, s.frame_right, s.frame_away, t.after_x, t.after_y,
                   i.path, i.width, i.height, CAST(s.camera AS VARCHAR)
            FROM wanted w JOIN tasks t USING (task_id) JOIN scenes s USING (scene_id)
            JOIN images i ON i.task_id = t.task_id AND i.phase = 'before'
            ORDER BY t.task_id
            """
        ).fetchall()
        object_rows = con.execute(
            """
            SELECT t.task_id, o.obj_index, o.x, o.y, o.footprint_radius, o.z, b.x0, b.y0, b.x1, b.y1,
                   o.catalog_id, o.kind, o.colour, o.size
            FROM wanted w JOIN tasks t USING (task_id) JOIN objects o USING (scene_id)
            LEFT JOIN boxes b ON b.image_id = t.task_id || '-before' AND b.obj_index = o.obj_index
            ORDER BY t.task_id, o.obj_index
            """
        ).fetchall()
    missing = set(wanted) - {r[0] for r in task_rows}
    if missing:
        raise ValueError(f"{len(missing)} task(s) not in this workspace, e.g. {sorted(missing)[0]!r}")
    objects: dict[str, list[tuple]] = {}
    for row in object_rows:
        objects.setdefault(row[0], []).append(row[1:])
    records = {}
    for row in task_rows:
        (task_id, scene_id, split, program, category, comp_star, ambiguous, signature, r1, r2, r3, target,
         n_objects, bounds, right, away, ax, ay, path, width, height, camera) = row  # fmt: skip
        objs = objects[task_id]
        if [o[0] for o in objs] != list(range(len(objs))):
            raise ValueError(f"task {task_id}: object indices are not 0..{len(objs) - 1}")
        centres = np.array([[o[1], o[2]] for o in objs], dtype=float)
        radii = np.array([o[3] for o in objs], dtype=float)
        visible = np.array([o[5] is not None for o in objs], dtype=bool)
        boxes = np.zeros((len(objs), 4), dtype=float)
        for k, o in enumerate(objs):
            boxes[k] = o[5:9] if o[5] is not None else _projected_box(camera, centres[k], radii[k], width, height)
        words = tuple(ObjectWords(*o[9:13]) for o in objs)
        records[task_id] = TaskRecord(
            task_id=task_id,
            scene_id=scene_id,
            split=split,
            program=program,
            category=category,
            comp_star=bool(comp_star),
            ambiguous=bool(ambiguous),
            signature=signature,
            relations=tuple(r for r in (r1, r2, r3) if r),
            target_index=int(target),
            n_objects=int(n_objects),
            centres=centres,
            radii=radii,
            boxes=boxes,
            visible=visible,
            bounds=tuple(float(b) for b in bounds),
            frame_right=(float(right[0]), float(right[1])),
            frame_away=(float(away[0]), float(away[1])),
            after=np.array([ax, ay], dtype=float),
            image_path=path,
            image_size=(int(width), int(height)),
            camera=camera,
            objects=words,
        )
    return records


def _projected_box(camera_json: str, centre: np.ndarray, radius: float, width: int, height: int) -> np.ndarray:
    """The pixel box of a footprint's square projected into the image, clipped to it."""
    camera = Camera.from_json(camera_json)
    corners = np.array(
        [[centre[0] + dx, centre[1] + dy, TABLE_TOP_Z] for dx in (-radius, radius) for dy in (-radius, radius)]
    )
    uv = camera.project(corners)
    x0, y0 = np.clip(uv.min(axis=0), 0, [width - 1, height - 1])
    x1, y1 = np.clip(uv.max(axis=0), [x0 + 1, y0 + 1], [width, height])
    return np.array([x0, y0, x1, y1], dtype=float)


def make_example(task: TaskRecord, instruction_id: str, text: str, source: str) -> Example:
    """An example from a task and an instruction text (no features attached yet); the objects'
    places are what the boxes and the camera show (module doc, "What the model observes")."""
    width, height = task.image_size
    centres, radii = Camera.from_json(task.camera).footprints_from_boxes(task.boxes)
    return Example(
        instruction_id=instruction_id,
        task_id=task.task_id,
        text=text,
        source=source,
        task=task,
        obj_pos=normalise(centres, task.bounds).astype(np.float32),
        obj_radius=radii.astype(np.float32),
        obj_box=(task.boxes / np.array([width, height, width, height], dtype=float)).astype(np.float32),
        target_pos=normalise(task.after, task.bounds).astype(np.float32),
        subject_index=task.target_index,
    )


def load_examples(
    workspace: Workspace,
    split: str | None = "train",
    source: str = "template",
    limit: int = 0,
) -> list[Example]:
    """The examples of one selection, ordered by task id (see the module doc for split/source).

    Args:
        workspace: an open ``paragon_data.workspace.Workspace``.
        split: ``train`` / ``test`` for structured sources, the human view's split names for
            ``source='human'``; None for all.
        source: ``template``, ``human`` or another ``instructions.source``.
        limit: at most this many examples, 0 for all.
    """
    return load_selection(workspace, DataSelection(split=split, source=source, limit=limit))


def load_selection(workspace: Workspace, selection: DataSelection) -> list[Example]:
    """``load_examples`` for a ``DataSelection``."""
    with workspace.connect(read_only=True) as con:
        rows = _instruction_rows(con, selection)
    tasks = load_tasks(workspace, [r[1] for r in rows])
    return [make_example(tasks[task_id], str(iid), text, src) for iid, task_id, text, src, _ in rows]


def examples_for(
    workspace: Workspace, task_ids: Sequence[str], texts: Sequence[str], source: str = "given"
) -> list[Example]:
    """Examples for given (task, instruction text) pairs, e.g. new human instructions for QC."""
    if len(task_ids) != len(texts):
        raise ValueError(f"{len(task_ids)} task ids but {len(texts)} texts")
    tasks = load_tasks(workspace, task_ids)
    return [
        make_example(tasks[t], f"{t}-{source}-{i}-{text_hash(text)[:8]}", text, source)
        for i, (t, text) in enumerate(zip(task_ids, texts))
    ]


def text_hash(text: str) -> str:
    return hashlib.sha1(text.encode("utf-8")).hexdigest()


# --------------------------------------------------------------------------------------------
# Images


def read_image(workspace: Workspace, relative: str) -> np.ndarray:
    """An image of the workspace as ``(H, W, 3)`` uint8 RGB."""
    try:
        return decode_image(image_store(workspace).read(relative))
    except ValueError as unreadable:
        raise ValueError(f"cannot read image {relative!r} of the workspace: {unreadable}") from unreadable
