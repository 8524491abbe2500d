"""Benchmark ``generate``: full generation beside its render-only limit, and where the time goes.

Usage: python benchmarks/generate.py [--scenes 200] [--workers 2] [--width 640 --height 480]
                                     [--profile-scenes 32] [--images URI]
Prints one JSON object with, from the same run:

* ``full``: ``run_generation`` with ``--workers`` processes: pairs/s by the wall clock and by
  CPU time (this process and its workers, less the memory sampler's own), renders per pair,
  peak resident memory (this process and its workers, sampled every 50 ms);
* ``share_of_render_limit``: full generation's pairs/s by CPU over the render-only limit, the
  figure that holds on a shared machine (1.0: everything but rendering costs nothing);
* ``render_limit``: the pairs/s that rendering alone allows: one settled scene of the run
  rendered ``--renders`` times, two renders per pair, ``--workers`` renderers at once (from the
  CPU time of one render, so the figure does not move with the machine's other load);
* ``breakdown``: CPU seconds per stage for ``--profile-scenes`` scenes in this process, one
  block at a time: physics settling (``Simulator.settle``), placement sampling (scenes,
  programs and feasible points), rendering (``Simulator.render``), image encoding, writing
  (image files and the DuckDB commits), starting a simulator (the client and its EGL plugin:
  once per worker process, here once), building worlds (a fresh world and the table per block,
  the bodies per scene), and the rest (boxes, visibility, poses, text, saving and restoring
  states).

With ``--images URI`` (e.g. ``s3://bucket/bench``, settings from ``FSSPEC_S3_*``), both runs
write their images to that store (``URI/full``, ``URI/profile``) instead of the workspace folder.

CPU time is the measure to compare across runs on a shared machine; wall time is printed too.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
from memory import PeakMemory  # benchmarks/memory.py, beside this script

from paragon_data import generate
from paragon_data.generate import (
    COMMIT_SCENES,
    PendingRows,
    block_results,
    close_worlds,
    insert_rows,
    run_generation,
    run_id_for,
    world_blocks,
)
from paragon_data.native import native_output_to
from paragon_data.scenes import sample_scene
from paragon_data.sim import Simulator
from paragon_data.storage import ImageStore, image_store
from paragon_data.workspace import init_workspace

STAGES = {  # stage: (object, attribute) wrapped by a CPU timer
    "starting": [(Simulator, "__init__")],  # a client and its EGL plugin: once per worker (per 16 worlds)
    "building": [(Simulator, "new_world"), (Simulator, "reset"), (Simulator, "spawn")],
    "settling": [(Simulator, "settle")],
    "sampling": [(generate, "sample_scene"), (generate, "sample_program"), (generate, "feasible_placements")],
    "rendering": [(Simulator, "render")],
    "encoding": [(generate, "encode_image")],
    "writing": [(ImageStore, "write")],  # + the DuckDB commits, timed in ``breakdown``
}


def cpu_seconds() -> float:
    """CPU time of this process (all threads) and of its finished children."""
    me, children = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return me.ru_utime + me.ru_stime + children.ru_utime + children.ru_stime


def full_generation(config, scenes: int, workers: int, base: Path, images: str) -> dict:
    workspace = init_workspace(base / "full", images=f"{images}/full" if images else None)
    memory = PeakMemory()
    memory.start()
    cpu = cpu_seconds()
    summary = run_generation(workspace, config, scenes, workers)
    memory.stop.set()
    memory.join()
    cpu = cpu_seconds() - cpu - memory.cpu_seconds  # the run's CPU, not the memory sampler's
    with workspace.connect(read_only=True) as con:
        images, tasks, render_ms = con.execute(
            "SELECT count(*), count(DISTINCT task_id), median(render_ms) FROM images"
        ).fetchone()
    return {
        "pairs": summary.generated,
        "skipped_scenes": summary.skipped,
        "wall_seconds": round(summary.seconds, 2),
        "pairs_per_second": round(summary.pairs_per_second, 2),
        "cpu_seconds": round(cpu, 2),
        "cpu_seconds_per_pair": round(cpu / max(summary.generated, 1), 3),
        "pairs_per_second_by_cpu": round(workers * summary.generated / cpu, 2) if cpu else None,
        "renders_per_pair": round(images / tasks, 2) if tasks else None,
        "median_render_ms": round(render_ms, 1) if render_ms else None,
        "renderer": summary.renderer,
        "peak_memory_mb": round(memory.peak / 2**20, 1),
        "categories": summary.categories,
    }


def render_limit(config, renders: int, workers: int) -> dict:
    """Render the first scene that fits ``renders`` times: the pairs/s rendering alone allows."""
    index = 0
    while (plan := sample_scene(np.random.default_rng([config.seed, index]), config)) is None:
        index += 1
    with Simulator(config.renderer) as sim:
        sim.reset(plan.table_rgba)
        bodies = [sim.spawn(spec, x, y, yaw) for spec, (x, y), yaw in zip(plan.objects, plan.positions, plan.yaws)]
        sim.settle(bodies, config.settle_speed, config.settle_max_steps)
        sim.render(plan.camera, plan.lighting)  # warm-up: the first render builds the GL context
        cpu, wall = time.process_time(), time.perf_counter()
        for _ in range(renders):
            sim.render(plan.camera, plan.lighting)
        cpu, wall = (time.process_time() - cpu) / renders, (time.perf_counter() - wall) / renders
        renderer = sim.renderer
    return {
        "renderer": renderer,
        "objects": len(plan.objects),
        "render_cpu_ms": round(1000 * cpu, 1),
        "render_wall_ms": round(1000 * wall, 1),
        "pairs_per_second": round(workers / (2 * cpu), 2),
    }


def commit(con, pending: PendingRows) -> float:
    """Insert a group of scenes in one transaction, as the writer does; its CPU seconds."""
    start = time.process_time()
    con.execute("BEGIN TRANSACTION")
    insert_rows(con, pending.rows)
    con.execute("COMMIT")
    return time.process_time() - start


def breakdown(config, scenes: int, base: Path, images: str) -> dict:
    """CPU seconds per stage for ``scenes`` scenes generated and committed in this process."""
    spent = dict.fromkeys(STAGES, 0.0)
    originals = []

    def timed(stage: str, function):
        def wrapper(*args, **kwargs):
            start = time.process_time()
            try:
                return function(*args, **kwargs)
            finally:
                spent[stage] += time.process_time() - start

        return wrapper

    for stage, targets in STAGES.items():
        for owner, name in targets:
            originals.append((owner, name, getattr(owner, name)))
            setattr(owner, name, timed(stage, getattr(owner, name)))
    workspace = init_workspace(base / "profile", images=f"{images}/profile" if images else None)
    run_id = run_id_for(config)
    total = time.process_time()
    try:
        with workspace.connect() as con:
            pending = PendingRows()
            for block in world_blocks(list(range(scenes)), config.scenes_per_world):
                for result in block_results(config, run_id, image_store(workspace), block):
                    pending.add(result)
                    if pending.scenes == COMMIT_SCENES:
                        spent["writing"] += commit(con, pending)
                        pending = PendingRows()
            spent["writing"] += commit(con, pending)
    finally:
        for owner, name, original in originals:
            setattr(owner, name, original)
    total = time.process_time() - total
    stages = {stage: round(seconds, 2) for stage, seconds in spent.items()}
    stages["other"] = round(total - sum(spent.values()), 2)
    return {
        "scenes": scenes,
        "cpu_seconds_total": round(total, 2),
        "cpu_seconds": stages,
        "share": {stage: round(seconds / total, 3) for stage, seconds in stages.items()},
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=200)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--width", type=int, default=640)
    parser.add_argument("--height", type=int, default=480)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--renders", type=int, default=30)
    parser.add_argument("--profile-scenes", type=int, default=32)
    parser.add_argument("--images", default="", help="an fsspec URI to write the images to (default: the workspace)")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        base = Path(tmp)
        config = replace(
            init_workspace(base / "config").config.generate,
            seed=args.seed,
            image_width=args.width,
            image_height=args.height,
        )
        # first: its peak memory is its own
        full = full_generation(config, args.scenes, args.workers, base, args.images)
        with native_output_to(base / "native.log"):  # PyBullet and EGL print from C
            limit = render_limit(config, args.renders, args.workers)
            stages = breakdown(config, args.profile_scenes, base, args.images)
            close_worlds()  # its goodbye goes to the log, not into the JSON
        by_cpu = full["pairs_per_second_by_cpu"]
        result = {
            "benchmark": "generate",
            "scenes": args.scenes,
            "workers": args.workers,
            "resolution": f"{args.width}x{args.height}",
            "images": args.images or "workspace",
            "full": full,
            "share_of_render_limit": round(by_cpu / limit["pairs_per_second"], 2) if by_cpu else None,
            "render_limit": limit,
            "breakdown": stages,
            "machine": {"cpus": os.cpu_count(), "python": platform.python_version(), "load": os.getloadavg()},
        }
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
