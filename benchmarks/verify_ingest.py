"""Benchmark: ingest and QC of a verify batch's results (clicks scored through the camera).

    python benchmarks/verify_ingest.py [--assignments 10000] [--units 5] [--scenes 20] [--keep DIR]

Generates ``--scenes`` real scenes (PyBullet, 160x120), a verify batch of HITs of ``--units``
gold units each (the rows ``make-hits --kind verify`` stores), and a batch-results CSV in MTurk's
format of ``--assignments`` verifier assignments, each clicking near the task's true placement
(the after position projected through the scene's camera, plus 3 px of noise; one in ten
answers "cannot follow"). Measures

* ``ingest_s``: ``paragon-data ingest`` of the file (parse, assignments, every unit mapped to
  table metres and scored against its program, stored in ``verifications``);
* ``reingest_s``: the same file again (idempotent: the verifications are replaced, not added);
* ``qc_s``: ``paragon-data qc`` with the verification round's summaries;

and prints one JSON object with the counts and the share of placements scored a success.
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import sys
import tempfile
import time
from datetime import datetime
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from paragon_data.camera import TABLE_TOP_Z, Camera  # noqa: E402
from paragon_data.config import GenerateConfig, QCConfig  # noqa: E402
from paragon_data.generate import run_generation  # noqa: E402
from paragon_data.ingest.load import ingest_file  # noqa: E402
from paragon_data.mturk_format import RESULT_COLUMNS  # noqa: E402
from paragon_data.qc import run_qc  # noqa: E402
from paragon_data.workspace import init_workspace  # noqa: E402

BATCH = "b0verify0"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--assignments", type=int, default=10_000)
    parser.add_argument("--units", type=int, default=5)
    parser.add_argument("--scenes", type=int, default=20)
    parser.add_argument("--keep", type=Path, default=None, help="workspace folder to keep (default: a temporary one)")
    args = parser.parse_args()
    root = args.keep or Path(tempfile.mkdtemp(prefix="verify-bench-"))
    ws = init_workspace(root / "ws")
    run_generation(ws, GenerateConfig(image_width=160, image_height=120, seed=11), scenes=args.scenes)
    rng = np.random.default_rng(0)
    with ws.connect() as con:
        tasks = con.execute(
            "SELECT t.task_id, t.after_x, t.after_y, s.camera FROM tasks t JOIN scenes s USING (scene_id) ORDER BY 1"
        ).fetchall()
        n_hits = len(tasks)
        con.execute(
            "INSERT INTO hit_batches VALUES (?, ?, ?, '{}', ?, 2, 0.5, ?, ?, 0, 'verify')",
            [BATCH, datetime(2026, 1, 1), f"hits/{BATCH}", args.units, n_hits, n_hits * args.units],
        )
        for h in range(n_hits):
            hit = f"{BATCH}-h{h + 1:04d}"
            con.execute("INSERT INTO hits VALUES (?, ?, ?)", [hit, BATCH, h + 1])
            for k in range(args.units):
                task = tasks[(h + k) % len(tasks)][0]
                con.execute(
                    "INSERT INTO verify_units VALUES (?, ?, ?, ?, NULL, true, 'gold', NULL, 'images/x.png')",
                    [hit, BATCH, k + 1, task],
                )
    pixels = {}
    for task, x, y, camera in tasks:
        pixels[task] = Camera.from_json(camera).project(np.array([[x, y, TABLE_TOP_Z]]))[0]
    out = io.StringIO(newline="")
    fields = [f"{f}_{k}" for k in range(1, args.units + 1) for f in ("click_x", "click_y", "verdict", "seconds")]
    header = [*RESULT_COLUMNS, *(f"Answer.{f}" for f in ("batch_id", "hit_id", *fields))]
    writer = csv.writer(out, quoting=csv.QUOTE_ALL, lineterminator="\r\n")
    writer.writerow(header)
    for i in range(args.assignments):
        h = i % n_hits
        hit = f"{BATCH}-h{h + 1:04d}"
        row = {"HITId": hit, "AssignmentId": f"VA{i:07d}", "WorkerId": f"W{i % 300:04d}",
               "AssignmentStatus": "Submitted", "Answer.batch_id": BATCH, "Answer.hit_id": hit}  # fmt: skip
        for k in range(1, args.units + 1):
            task = tasks[(h + k - 1) % len(tasks)][0]
            if rng.random() < 0.1:
                row[f"Answer.verdict_{k}"] = "cannot_follow"
            else:
                u, v = np.clip(pixels[task] + rng.normal(0, 3, 2), 0, [159, 119])
                row[f"Answer.click_x_{k}"], row[f"Answer.click_y_{k}"] = f"{u:.1f}", f"{v:.1f}"
                row[f"Answer.verdict_{k}"] = "placed"
            row[f"Answer.seconds_{k}"] = "12"
        writer.writerow([row.get(c, "") for c in header])
    path = root / "verify.csv"
    path.write_text(out.getvalue(), encoding="utf-8")
    with ws.connect() as con:
        start = time.perf_counter()
        first = ingest_file(con, path, root=ws.root)
        ingest_s = time.perf_counter() - start
        start = time.perf_counter()
        ingest_file(con, path, root=ws.root)
        reingest_s = time.perf_counter() - start
        placed, success = con.execute(
            "SELECT count(*) FILTER (WHERE verdict = 'placed'), count(*) FILTER (WHERE success) FROM verifications"
        ).fetchone()
    start = time.perf_counter()
    result = run_qc(ws, QCConfig())
    qc_s = time.perf_counter() - start
    print(json.dumps({
        "assignments": args.assignments, "units": first.verifications, "quarantined": first.quarantined,
        "ingest_s": round(ingest_s, 2), "reingest_s": round(reingest_s, 2), "qc_s": round(qc_s, 2),
        "units_per_s": round(first.verifications / ingest_s), "placed": placed,
        "success_share": round(success / max(placed, 1), 3), "verification": result.verification,
    }))  # fmt: skip


if __name__ == "__main__":
    main()
