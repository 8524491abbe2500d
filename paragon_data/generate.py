"""``generate``: build scenes, sample one placement task each, render before/after, store it all.

The work unit is one scene index. ``generate_scene`` turns (config, index) into a
``SceneResult`` using one ``Simulator`` and nothing else, with its own random generator derived
from (seed, index): scene ``i`` is the same whether it runs first or last, alone or in a pool (or
on a Ray worker). Workers write images to the workspace's image store (``paragon_data.storage``:
its images/ folder or a URI standing for it) and hand each finished
scene's rows to one writer process as soon as it is done; the writer loads them into DuckDB in
small transactions (``COMMIT_SCENES`` scenes, or fewer once the oldest has waited
``COMMIT_SECONDS``), so a killed run loses at most one such group besides the scenes its workers
were simulating. A run is identified by a hash of its resolved config, so re-running the same
command resumes: scenes already stored or recorded as skipped are not generated again, and
``--scenes`` may grow a run later.
"""

from __future__ import annotations

import hashlib
import json
import multiprocessing as mp
import queue
import time
from concurrent.futures import Future, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from datetime import datetime, timezone
from typing import Callable, Iterator

import numpy as np
import pyarrow as pa

from paragon_data import __version__
from paragon_data.camera import TABLE_TOP_Z
from paragon_data.cluster import RETRIES, check_backend, ray_session
from paragon_data.config import GenerateConfig, as_dict
from paragon_data.instructions import synthesize
from paragon_data.native import native_output_to
from paragon_data.programs import Program, clause_margins, program_margin
from paragon_data.relations import Frame, Layout
from paragon_data.render import Box, boxes_from_segmentation, encode_image
from paragon_data.scenes import WORKSPACE_BOUNDS, ScenePlan, sample_scene
from paragon_data.sim import Simulator, View, WorldSource
from paragon_data.storage import ImageStore, forwarded_settings, image_store
from paragon_data.tasks import (
    PROGRAM_RULES,
    available_references,
    choose_target,
    feasible_placements,
    sample_program,
    sample_task_kind,
)
from paragon_data.visibility import hidden_references, min_pixels, pixel_counts, too_small, visible_shares
from paragon_data.workspace import Workspace

PLACEMENTS_PER_PROGRAM = 3  # settled tries of different points before a program counts as unstable
NEIGHBOUR_SHIFT_LIMIT = 0.005  # m: moving the target must not push other objects further
COMMIT_SCENES = 8  # finished scenes per database transaction (about 5 ms of commit per scene, 30 ms alone)
COMMIT_SECONDS = 2.0  # ... or fewer, once the oldest of them has waited this long
WAKE_SECONDS = 0.1  # how often the writer looks at the clock while no scene arrives
TABLES = ("scenes", "objects", "tasks", "task_clauses", "images", "boxes", "instructions", "generation_skips")


def run_id_for(config: GenerateConfig) -> str:
    """A short stable id of a resolved config: the same settings and seed give the same run.

    ``val_fraction = 0`` is left out, so a workspace generated before the val split existed keeps
    extending its run when its ``paragon.toml`` sets ``val_fraction = 0``.
    """
    settings = {k: v for k, v in as_dict(config).items() if not (k == "val_fraction" and v == 0)}
    text = json.dumps({**settings, "program_rules": PROGRAM_RULES}, sort_keys=True)
    return "g" + hashlib.sha256(text.encode()).hexdigest()[:8]


@dataclass
class SceneResult:
    """What one work unit produced: rows per table (images are already on disk)."""

    index: int
    rows: dict[str, list[dict]] = field(default_factory=dict)
    generated: bool = False
    category: str = ""


@dataclass
class GenerationSummary:
    """Counts and timings of one ``generate`` call."""

    run_id: str
    requested: int
    already_done: int
    generated: int
    skipped: int
    seconds: float
    renderer: str
    categories: dict[str, int]

    @property
    def pairs_per_second(self) -> float:
        return self.generated / self.seconds if self.seconds > 0 else 0.0


def scene_id_for(run_id: str, index: int) -> str:
    return f"{run_id}-{index:06d}"


def image_path(run_id: str, index: int, phase: str, config: GenerateConfig) -> str:
    """Relative path of an image: sharded folders of ``shard_size`` scenes each."""
    return (
        f"images/{run_id}/{index // config.shard_size:04d}/{scene_id_for(run_id, index)}-{phase}.{config.image_format}"
    )


def layout_of(plan: ScenePlan, centres: np.ndarray) -> Layout:
    return Layout(
        centres=centres,
        radii=np.array([spec.footprint_radius for spec in plan.objects]),
        frame=Frame.from_camera(plan.camera.eye, plan.camera.target, plan.camera.up),
        bounds=WORKSPACE_BOUNDS,
    )


def skip_result(
    run_id: str, index: int, reason: str, infeasible: int = 0, unstable: int = 0, hidden: int = 0
) -> SceneResult:
    row = dict(
        run_id=run_id,
        scene_index=index,
        reason=reason,
        programs_infeasible=infeasible,
        placements_unstable=unstable,
        placements_hidden=hidden,
    )
    return SceneResult(index=index, rows={"generation_skips": [row]})


@dataclass
class Placement:
    """Where the target came to rest, the after view rendered there, and the points rejected."""

    centre: np.ndarray | None = None
    after: View | None = None
    after_boxes: list[Box] = field(default_factory=list)
    unstable: int = 0  # rolled off its place or pushed a neighbour
    hidden: int = 0  # hid a reference or left an object too small in the after image


def place_target(
    sim: Simulator,
    bodies: list[int],
    program: Program,
    points: np.ndarray,
    plan: ScenePlan,
    layout: Layout,
    before: list[int],
    config: GenerateConfig,
) -> Placement:
    """Move the target to the first of ``points`` that still satisfies the program once settled
    and leaves the after image readable (``visibility``; ``before``: pixels per object before).

    On success the world is left with the target there; on failure as it was.
    """
    target = program.target
    others = [i for i in range(len(bodies)) if i != target]
    placement = Placement()
    for point in points[:PLACEMENTS_PER_PROGRAM]:
        state = sim.save()
        sim.translate(bodies[target], *(point - layout.centres[target]))
        sim.settle(bodies, config.settle_speed, config.settle_max_steps)
        centres = np.array([sim.footprint_centre(b) for b in bodies])
        shifted = np.linalg.norm(centres[others] - layout.centres[others], axis=1).max(initial=0.0)
        if shifted <= NEIGHBOUR_SHIFT_LIMIT and program_margin(program, centres[target], layout)[0] > 0:
            after = sim.render(plan.camera, plan.lighting)
            after_boxes = _boxes(after, bodies)
            if _readable(program, before, after_boxes, config):
                sim.discard(state)
                placement.centre, placement.after, placement.after_boxes = centres[target], after, after_boxes
                return placement
            placement.hidden += 1
        else:
            placement.unstable += 1
        sim.restore(state)
        sim.discard(state)
    return placement


def _boxes(view: View, bodies: list[int]) -> list[Box]:
    return boxes_from_segmentation(view.segmentation, bodies)


def _readable(program: Program, before: list[int], after_boxes: list[Box], config: GenerateConfig) -> bool:
    """Whether the after image shows every object big enough and no reference hidden by the move."""
    after = pixel_counts(after_boxes, len(before))
    if too_small(after, min_pixels(config)):
        return False
    return not hidden_references(program, before, after, config.min_reference_visibility)


def generate_scene(sim: Simulator, config: GenerateConfig, run_id: str, index: int, store: ImageStore) -> SceneResult:
    """Build scene ``index`` of the run, sample and place its task, render and write its images."""
    rng = np.random.default_rng([config.seed, index])
    plan = sample_scene(rng, config)
    if plan is None:
        return skip_result(run_id, index, "objects do not fit on the table")
    sim.reset(plan.table_rgba)
    bodies = [sim.spawn(spec, x, y, yaw) for spec, (x, y), yaw in zip(plan.objects, plan.positions, plan.yaws)]
    settle_steps = sim.settle(bodies, config.settle_speed, config.settle_max_steps)
    layout = layout_of(plan, np.array([sim.footprint_centre(b) for b in bodies]))
    if not _all_on_table(sim, bodies):
        return skip_result(run_id, index, "an object fell off the table while settling")
    poses = [sim.pose(b) for b in bodies]
    before = sim.render(plan.camera, plan.lighting)
    before_boxes = _boxes(before, bodies)
    before_pixels = pixel_counts(before_boxes, len(bodies))
    if too_small(before_pixels, min_pixels(config)):
        return skip_result(run_id, index, f"an object shows under {min_pixels(config)} pixels in the before image")
    target = choose_target(rng, plan.objects)
    program, placement, infeasible = find_task(rng, sim, bodies, plan, layout, before_pixels, target, config)
    unstable, hidden = placement.unstable, placement.hidden
    if program is None:
        return skip_result(run_id, index, "no feasible, stable, readable program", infeasible, unstable, hidden)
    placed, after = placement.centre, placement.after
    after_pose = sim.pose(bodies[target])
    text = synthesize(plan.objects, program, rng)
    scene_id = scene_id_for(run_id, index)
    task_id = f"{scene_id}-0"
    rows = scene_rows(plan, config, run_id, index, layout, poses, settle_steps, target)
    rows["tasks"] = [
        task_row(plan, program, layout, placed, after_pose, (infeasible, unstable, hidden), task_id, scene_id)
    ]
    rows["task_clauses"] = clause_rows(program, placed, layout, task_id)
    rows["images"], rows["boxes"] = [], []
    views = {"before": (before, before_boxes), "after": (after, placement.after_boxes)}
    shares = dict(zip(views, visible_shares(*(pixel_counts(b, len(bodies)) for _, b in views.values()))))
    encoded = {}
    for phase, (view, boxes) in views.items():
        path = image_path(run_id, index, phase, config)
        encoded[path] = encode_image(view.rgba, config.image_format)
        rows["images"].append(image_row(view, phase, path, plan, task_id, scene_id, sim.renderer))
        rows["boxes"].extend(
            dict(image_id=f"{task_id}-{phase}", **box.__dict__, visible=shares[phase][box.obj_index]) for box in boxes
        )
    store.write(encoded)
    rows["instructions"] = [
        dict(
            instruction_id=f"{task_id}-template",
            task_id=task_id,
            text=text,
            source="template",
            seed=config.seed,
            created_at=_now(),
        )
    ]
    return SceneResult(index=index, rows=rows, generated=True, category=_category_tag(program))


def find_task(
    rng: np.random.Generator,
    sim: Simulator,
    bodies: list[int],
    plan: ScenePlan,
    layout: Layout,
    before: list[int],
    target: int,
    config: GenerateConfig,
) -> tuple[Program | None, Placement, int]:
    """Try programs of one task kind until one can be placed, stays satisfied once settled and
    leaves the after image readable.

    Returns the program (None when ``max_program_tries`` programs all failed), its placement
    (with the points rejected over all programs tried) and the count of infeasible programs.
    """
    kind = sample_task_kind(rng, config, plan.split, available_references(plan.objects, target))
    infeasible = unstable = hidden = 0
    for _ in range(config.max_program_tries):
        program = sample_program(rng, kind, plan.objects, target)
        points = feasible_placements(rng, program, layout, config)
        if len(points) == 0:
            infeasible += 1
            continue
        placement = place_target(sim, bodies, program, points, plan, layout, before, config)
        unstable += placement.unstable
        hidden += placement.hidden
        if placement.centre is not None:
            placement.unstable, placement.hidden = unstable, hidden
            return program, placement, infeasible
    return None, Placement(unstable=unstable, hidden=hidden), infeasible


def image_row(view: View, phase: str, path: str, plan: ScenePlan, task_id: str, scene_id: str, renderer: str) -> dict:
    """The ``images`` row of one rendered view."""
    return dict(
        image_id=f"{task_id}-{phase}",
        scene_id=scene_id,
        task_id=task_id,
        phase=phase,
        path=path,
        width=plan.camera.width,
        height=plan.camera.height,
        renderer=renderer,
        render_ms=view.milliseconds,
    )


def _all_on_table(sim: Simulator, bodies: list[int]) -> bool:
    return all(sim.pose(b)[0][2] > TABLE_TOP_Z - 0.01 for b in bodies)


def _category_tag(program: Program) -> str:
    base = "comp*" if program.comp_star else program.category
    return base + ("/ambiguous" if program.ambiguous else "")


def _now() -> datetime:
    return datetime.now(timezone.utc).replace(tzinfo=None)


def scene_rows(
    plan: ScenePlan,
    config: GenerateConfig,
    run_id: str,
    index: int,
    layout: Layout,
    poses: list[tuple[np.ndarray, np.ndarray]],
    settle_steps: int,
    target: int,
) -> dict[str, list[dict]]:
    """The ``scenes`` and ``objects`` rows of a settled scene."""
    scene_id = scene_id_for(run_id, index)
    scene = dict(
        scene_id=scene_id,
        run_id=run_id,
        scene_index=index,
        seed=config.seed,
        split=plan.split,
        n_objects=len(plan.objects),
        ambiguous=plan.ambiguous,
        table_rgba=list(plan.table_rgba),
        light_direction=list(plan.lighting.direction),
        light_color=list(plan.lighting.color),
        camera=plan.camera.to_json(),
        frame_right=list(layout.frame.right),
        frame_away=list(layout.frame.away),
        workspace_bounds=list(layout.bounds),
        settle_steps=settle_steps,
        created_at=_now(),
    )
    objects = [
        dict(
            scene_id=scene_id,
            obj_index=i,
            catalog_id=spec.catalog_id,
            kind=spec.kind,
            colour=spec.colour,
            size=spec.size,
            name=spec.name,
            x=float(layout.centres[i][0]),
            y=float(layout.centres[i][1]),
            z=float(poses[i][0][2]),
            orientation=poses[i][1].tolist(),
            footprint_radius=spec.footprint_radius,
            dims=list(spec.dims),
            is_target=i == target,
        )
        for i, spec in enumerate(plan.objects)
    ]
    return {"scenes": [scene], "objects": objects}


def task_row(
    plan: ScenePlan,
    program: Program,
    layout: Layout,
    placed: np.ndarray,
    after_pose: tuple[np.ndarray, np.ndarray],
    rejected: tuple[int, int, int],
    task_id: str,
    scene_id: str,
) -> dict:
    """The ``tasks`` row: the program as JSON and as typed columns, positions in metres and pixels."""
    before = layout.centres[program.target]
    (bu, bv), (au, av) = plan.camera.project(np.array([[*before, TABLE_TOP_Z], [*placed, TABLE_TOP_Z]]))
    relations = list(program.relations) + [None] * (3 - len(program.clauses))
    infeasible, unstable, hidden = rejected
    return dict(
        task_id=task_id,
        scene_id=scene_id,
        target_index=program.target,
        program=program.to_json(),
        n_relations=len(program.clauses),
        relation_1=relations[0],
        relation_2=relations[1],
        relation_3=relations[2],
        signature=program.signature,
        category=program.category,
        comp_star=program.comp_star,
        ambiguous=program.ambiguous,
        split=plan.split,
        before_x=float(before[0]),
        before_y=float(before[1]),
        after_x=float(placed[0]),
        after_y=float(placed[1]),
        after_z=float(after_pose[0][2]),
        after_orientation=after_pose[1].tolist(),
        before_u=float(bu),
        before_v=float(bv),
        after_u=float(au),
        after_v=float(av),
        program_margin=float(program_margin(program, placed, layout)[0]),
        programs_infeasible=infeasible,
        placements_unstable=unstable,
        placements_hidden=hidden,
    )


def clause_rows(program: Program, placed: np.ndarray, layout: Layout, task_id: str) -> list[dict]:
    """One ``task_clauses`` row per clause, with its margin at the settled placement."""
    margins = clause_margins(program, placed, layout)[:, 0]
    rows = []
    for k, (clause, margin) in enumerate(zip(program.clauses, margins)):
        two = len(clause.refs) == 2
        rows.append(
            dict(
                task_id=task_id,
                clause_index=k,
                relation=clause.relation,
                ref_1=clause.refs[0],
                ref_2=clause.refs[1] if two else None,
                ref_1_candidates=list(clause.candidates[0]),
                ref_2_candidates=list(clause.candidates[1]) if two else None,
                margin=float(margin),
            )
        )
    return rows


# --- running many scenes -------------------------------------------------------------------

_WORKER: dict = {}


def _init_worker(config: GenerateConfig, run_id: str, store: ImageStore, finished) -> None:
    """Pool initializer: what every block of scenes in this worker needs, and where results go."""
    _WORKER.update(config=config, run_id=run_id, store=store, finished=finished)


def world_blocks(indices: list[int], scenes_per_world: int) -> list[list[int]]:
    """``indices`` grouped by the world that simulates them: block b holds scenes b*n .. (b+1)*n-1."""
    blocks: dict[int, list[int]] = {}
    for index in sorted(indices):
        blocks.setdefault(index // scenes_per_world, []).append(index)
    return list(blocks.values())


def block_results(config: GenerateConfig, run_id: str, store: ImageStore, wanted: list[int]) -> Iterator[SceneResult]:
    """The ``wanted`` scenes of one block, simulated in a fresh world from the block's first scene,
    each yielded as soon as it is done.

    A PyBullet world keeps traces of the bodies it held (contact caches, body and broadphase
    order), which move settled poses by about 1e-7 m. So every scene of a block runs, in order,
    in one world built for the block: a scene's history is the same whichever worker runs it and
    whichever scenes were already stored. Scenes replayed only for that history are not handed on
    (their images are rewritten identically). ``resetSimulation`` would give the same guarantee
    per scene, but the EGL plugin keeps about 4 MB per reset. The world comes from this
    process's ``WorldSource``, so a worker running many blocks connects and probes EGL once.
    """
    first = wanted[0] - wanted[0] % config.scenes_per_world
    keep = set(wanted)
    sim = _world_source(config.renderer).fresh()
    for index in range(first, wanted[-1] + 1):
        result = generate_scene(sim, config, run_id, index, store)
        if index in keep:
            yield result


_WORLD_SOURCES: dict[str, WorldSource] = {}  # per renderer, for the life of this process


def _world_source(renderer: str) -> WorldSource:
    if renderer not in _WORLD_SOURCES:
        _WORLD_SOURCES[renderer] = WorldSource(renderer)
    return _WORLD_SOURCES[renderer]


def close_worlds() -> None:
    """Disconnect the simulators ``block_results`` keeps in this process (they last until it
    exits otherwise): for a long-lived process that generated in-process and is done."""
    for source in _WORLD_SOURCES.values():
        source.close()
    _WORLD_SOURCES.clear()


def _work(wanted: list[int]) -> None:
    """Pool task: one block's scenes, each put on the worker's ``finished`` queue when done."""
    config, run_id, store, finished = (_WORKER[k] for k in ("config", "run_id", "store", "finished"))
    for result in block_results(config, run_id, store, wanted):
        finished.put(result)


def scene_results(
    config: GenerateConfig, run_id: str, store: ImageStore, indices: list[int], workers: int
) -> Iterator[SceneResult | None]:
    """Results of ``indices`` from ``workers`` processes, each as soon as its scene is done.

    Yields None whenever no scene arrived for ``WAKE_SECONDS``, so that the caller can commit
    what it holds on time. A block's error is raised once the other blocks are done (a block
    that finished may still have results on their way: they are waited for). A worker process
    that dies (killed, out of memory) ends the run with ``WorkerDied``: what was committed stays,
    and running the command again resumes it.
    """
    if not indices:
        return
    blocks = world_blocks(indices, config.scenes_per_world)
    context = mp.get_context("spawn")  # a fresh interpreter per worker: no inherited DuckDB or GL state
    finished = context.Queue()
    pool = ProcessPoolExecutor(
        min(workers, len(blocks)),
        mp_context=context,
        initializer=_init_worker,
        initargs=(config, run_id, store, finished),
    )
    with pool:
        with native_output_to(store.root / "logs" / f"generate-{run_id}.log"):  # workers print from C: to a log
            blocks_done = [pool.submit(_work, block) for block in blocks]  # the first submit starts them
        received = 0
        while received < len(indices):
            try:
                result = finished.get(timeout=WAKE_SECONDS)
            except queue.Empty:
                _raise_failed(blocks_done)
                yield None
                continue
            received += 1
            yield result
        for block in blocks_done:
            _block_result(block)


class WorkerDied(RuntimeError):
    """A generate worker process ended without finishing its block (killed, or out of memory)."""


def _block_result(block: Future) -> None:
    """``block``'s outcome: None, its own error, or ``WorkerDied`` when its process died."""
    try:
        block.result()
    except BrokenProcessPool as broken:
        raise WorkerDied(
            "a generate worker process died (killed, or out of memory?); the scenes committed so far "
            "are kept: run the same command again to resume"
        ) from broken


def _raise_failed(blocks_done: list[Future]) -> None:
    """Raise the first finished block's failure, if any."""
    for block in blocks_done:
        if block.done() and block.exception() is not None:
            _block_result(block)


def _ray_block(config: GenerateConfig, run_id: str, store: ImageStore, wanted: list[int]) -> Iterator[SceneResult]:
    """Ray generator task: one block's scenes (images written to ``store`` by the worker)."""
    yield from block_results(config, run_id, store, wanted)


def ray_scene_results(
    config: GenerateConfig, run_id: str, store: ImageStore, indices: list[int], address: str | None
) -> Iterator[SceneResult | None]:
    """Results of ``indices`` from Ray tasks, one per block, each as soon as its scene is done.

    A block is a Ray generator task of one CPU that streams its scenes to this process as it
    finishes them. When its worker or node dies, Ray reruns it (``cluster.RETRIES`` times) and
    hands on only the scenes it had not handed on yet (the rerun replays the block's world, so
    its scenes and rewritten images are the same): every scene arrives once. Yields None
    whenever no scene arrived for ``WAKE_SECONDS``, as ``scene_results`` does. Blocks still
    running when this stops (an error, an interrupt) are cancelled.
    """
    if not indices:
        return
    with ray_session(address) as ray:
        settings = {"env_vars": forwarded_settings()}  # the image store's filesystem options, for the workers
        block = ray.remote(num_cpus=1, max_retries=RETRIES, runtime_env=settings)(_ray_block)
        shared = ray.put(config)
        running = [
            block.remote(shared, run_id, store, wanted) for wanted in world_blocks(indices, config.scenes_per_world)
        ]
        try:
            while running:
                ready, _ = ray.wait(running, num_returns=1, timeout=WAKE_SECONDS)
                if not ready:
                    yield None
                    continue
                try:
                    scene = next(ready[0])
                except StopIteration:
                    running.remove(ready[0])
                    continue
                yield ray.get(scene)  # raises the block's error, if it failed
        finally:
            for stream in running:
                ray.cancel(stream, force=True)


@dataclass
class PendingRows:
    """Finished scenes' rows not committed yet, and when the oldest of them arrived."""

    rows: dict[str, list[dict]] = field(default_factory=dict)
    scenes: int = 0
    since: float = 0.0

    def add(self, result: SceneResult) -> None:
        if not self.scenes:
            self.since = time.monotonic()
        for table, rows in result.rows.items():
            self.rows.setdefault(table, []).extend(rows)
        self.scenes += 1

    def due(self) -> bool:
        """Whether to commit now: ``COMMIT_SCENES`` scenes wait, or one has waited ``COMMIT_SECONDS``."""
        return self.scenes >= COMMIT_SCENES or (self.scenes > 0 and time.monotonic() - self.since >= COMMIT_SECONDS)


def insert_rows(con, rows: dict[str, list[dict]]) -> None:
    """Insert rows (by column name) into their tables, in the caller's transaction."""
    for table in TABLES:
        if rows.get(table):
            batch = pa.Table.from_pylist(rows[table])
            con.register("_batch", batch)
            con.execute(f"INSERT INTO {table} BY NAME SELECT * FROM _batch")
            con.unregister("_batch")


def pending_indices(con, run_id: str, count: int) -> list[int]:
    """Scene indices below ``count`` neither stored nor recorded as skipped in this run."""
    done = {
        row[0]
        for row in con.execute(
            "SELECT scene_index FROM scenes WHERE run_id = ? "
            "UNION SELECT scene_index FROM generation_skips WHERE run_id = ?",
            [run_id, run_id],
        ).fetchall()
    }
    return [i for i in range(count) if i not in done]


def record_run(con, run_id: str, config: GenerateConfig, count: int) -> None:
    """Store the run's seed and resolved config once; remember the largest scene count asked for."""
    con.execute(
        """INSERT INTO generation_runs VALUES (?, ?, ?, ?, ?, ?)
           ON CONFLICT (run_id) DO UPDATE
           SET scenes_requested = greatest(scenes_requested, excluded.scenes_requested)""",
        [run_id, config.seed, json.dumps(as_dict(config), sort_keys=True), __version__, _now(), count],
    )


def run_generation(
    workspace: Workspace,
    config: GenerateConfig,
    scenes: int,
    workers: int = 1,
    on_start: Callable[[int], None] | None = None,
    on_result: Callable[[SceneResult], None] | None = None,
    backend: str = "local",
    address: str | None = None,
) -> GenerationSummary:
    """Generate scenes ``0 .. scenes-1`` of the run ``config`` defines, resuming what exists.

    ``backend``: ``local`` runs ``workers`` processes on this machine; ``ray`` runs each block as
    a Ray task on the cluster at ``address`` (``paragon_data.cluster.ray_session``), whose
    workers must see the workspace at the same path. Either way this process alone writes the
    database, and the scenes are the same to the last bit. Finished scenes are committed in
    groups of ``COMMIT_SCENES``, or fewer once the oldest has waited ``COMMIT_SECONDS``: an
    interrupted run keeps what was committed, and its images are rewritten identically when the
    missing scenes are redone.
    """
    check_backend(backend, address)
    run_id = run_id_for(config)
    start = time.perf_counter()
    with workspace.connect() as con:
        record_run(con, run_id, config, scenes)
        todo = pending_indices(con, run_id, scenes)
        if on_start:
            on_start(len(todo))
        pending = PendingRows()
        generated = skipped = 0
        categories: dict[str, int] = {}
        renderer = ""
        if backend == "ray":
            results = ray_scene_results(config, run_id, image_store(workspace), todo, address)
        else:
            results = scene_results(config, run_id, image_store(workspace), todo, workers)
        for result in results:
            if result is not None:
                pending.add(result)
                if result.generated:
                    generated += 1
                    categories[result.category] = categories.get(result.category, 0) + 1
                    renderer = result.rows["images"][0]["renderer"]
                else:
                    skipped += 1
                if on_result:
                    on_result(result)
            if pending.due():
                _commit(con, pending.rows)
                pending = PendingRows()
        _commit(con, pending.rows)
    return GenerationSummary(
        run_id=run_id,
        requested=scenes,
        already_done=scenes - len(todo),
        generated=generated,
        skipped=skipped,
        seconds=time.perf_counter() - start,
        renderer=renderer,
        categories=categories,
    )


def _commit(con, buffer: dict[str, list[dict]]) -> None:
    if not buffer:
        return
    con.execute("BEGIN TRANSACTION")
    try:
        insert_rows(con, buffer)
        con.execute("COMMIT")
    except BaseException:
        con.execute("ROLLBACK")
        raise
