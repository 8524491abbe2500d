"""Benchmark ``generate``: before/after pairs per second, renders per pair, peak memory.

Usage: python benchmarks/generate.py [--scenes 200] [--workers 2] [--width 640 --height 480]
Prints one JSON object. Peak memory is the largest total resident memory of this process and
its workers, sampled every 50 ms.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
from dataclasses import replace
from pathlib import Path

from memory import PeakMemory  # benchmarks/memory.py, beside this script

from paragon_data.generate import run_generation
from paragon_data.workspace import init_workspace


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=200)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--width", type=int, default=640)
    parser.add_argument("--height", type=int, default=480)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        workspace = init_workspace(Path(tmp) / "ws")
        config = replace(workspace.config.generate, seed=args.seed, image_width=args.width, image_height=args.height)
        memory = PeakMemory()
        memory.start()
        summary = run_generation(workspace, config, args.scenes, args.workers)
        memory.stop.set()
        memory.join()
        with workspace.connect(read_only=True) as con:
            images, tasks, render_ms = con.execute(
                "SELECT count(*), count(DISTINCT task_id), median(render_ms) FROM images"
            ).fetchone()
    result = {
        "benchmark": "generate",
        "scenes": args.scenes,
        "workers": args.workers,
        "resolution": f"{args.width}x{args.height}",
        "pairs": summary.generated,
        "skipped_scenes": summary.skipped,
        "seconds": round(summary.seconds, 2),
        "pairs_per_second": round(summary.pairs_per_second, 2),
        "renders_per_pair": round(images / tasks, 2) if tasks else None,
        "median_render_ms": round(render_ms, 1) if render_ms else None,
        "renderer": summary.renderer,
        "peak_memory_mb": round(memory.peak / 2**20, 1),
        "categories": summary.categories,
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version()},
    }
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
