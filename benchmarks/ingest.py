"""Benchmark: ingest + QC of 100K MTurk assignment rows, against a pandas + SQLite baseline.

    python benchmarks/ingest.py [--rows 100000] [--pairs 5] [--workers 400] [--keep DIR]

Generates a batch-results CSV in MTurk's exact format (every field quoted, CRLF, Java times,
``Answer.taskAnswers`` JSON with ``pairs`` instructions per row; instruction texts with commas,
quotes, newlines, emoji and CJK), a workspace whose tasks and batch it refers to, then measures

* ``ingest_s``: ``paragon-data ingest`` of the file (parse, raw rows, typed assignments, answers);
* ``qc_s``: ``paragon-data qc`` (every rule, worker statistics, decisions);
* ``baseline_same_job_s``: the same job (every row kept, typed assignments, answers mapped to
  tasks, every QC rule, worker statistics, decisions) written with pandas + SQLite the common
  hand-rolled way (``benchmarks/ingest_baseline.py``); its decisions are compared with ours
  (``baseline_agreement``: share of assignments with the same decision);
* ``baseline_load_only_s``: ``pandas.read_csv`` + ``DataFrame.to_sql`` of the file alone, a floor
  for any pandas + SQLite route (no answers, no QC);

and prints one JSON object. Target: ingest + QC of 100K rows in at most 3 s and at least 3x faster
than the baseline.
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import os
import sqlite3
import sys
import tempfile
import time
from datetime import datetime, timedelta
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from ingest_baseline import agreement, same_job_baseline  # noqa: E402

from paragon_data.config import QCConfig  # noqa: E402
from paragon_data.ingest.load import ingest_file  # noqa: E402
from paragon_data.mturk_format import RESULT_COLUMNS  # noqa: E402
from paragon_data.qc import run_qc  # noqa: E402
from paragon_data.workspace import init_workspace  # noqa: E402

KINDS = ("mug", "bowl", "plate", "duck", "block", "cup", "box", "can", "cone", "ball")
COLOURS = ("red", "green", "blue", "yellow", "silver", "white", "black", "brown", "purple", "orange")
PHRASES = ("to the left of", "to the right of", "in front of", "behind", "next to", "near")
RELATIONS = ("left", "right", "front", "behind", "near", "near")
EXTRAS = (
    "", "", "", " please", ", then stop", ' (the "big" one)', " 🙂", " thanks!", "\nthat's all", " – 谢谢",
    ", carefully", " 👍",
)  # fmt: skip
BATCH = "b0bench00"


def java(t: datetime, zone: str = "UTC") -> str:
    return t.strftime(f"%a %b %d %H:%M:%S {zone} %Y")


def make_workspace(root: Path, n_tasks: int, pairs: int, rng: np.random.Generator) -> list[tuple[str, int, int, int]]:
    """A workspace with ``n_tasks`` tasks (target + reference objects) and one batch of HITs."""
    ws = init_workspace(root)
    tasks = []
    for i in range(n_tasks):
        tasks.append(
            (
                f"bench-{i:06d}-0",
                int(rng.integers(len(KINDS))),
                int(rng.integers(len(COLOURS))),
                int(rng.integers(len(RELATIONS))),
            )
        )
    import pyarrow as pa

    with ws.connect() as con:
        task_ids = [t[0] for t in tasks]
        scene_ids = [t[0][:-2] for t in tasks]
        objects = pa.table(
            {
                "scene_id": scene_ids * 2,
                "obj_index": [0] * n_tasks + [1] * n_tasks,
                "kind": [KINDS[t[1]] for t in tasks] + [KINDS[(t[1] + 3) % len(KINDS)] for t in tasks],
                "colour": [COLOURS[t[2]] for t in tasks] + [COLOURS[(t[2] + 5) % len(COLOURS)] for t in tasks],
                "is_target": [True] * n_tasks + [False] * n_tasks,
            }
        )
        con.register("bench_objects", objects)
        con.execute(
            "INSERT INTO objects SELECT scene_id, obj_index, kind || '-' || colour, kind, colour, 'medium', "
            "colour || ' ' || kind, 0, 0, 0.7, [0, 0, 0, 1], 0.05, [0.1, 0.1, 0.1], is_target FROM bench_objects"
        )
        con.register(
            "bench_tasks",
            pa.table({"task_id": task_ids, "scene_id": scene_ids, "relation": [RELATIONS[t[3]] for t in tasks]}),
        )
        con.execute(
            'INSERT INTO tasks SELECT task_id, scene_id, 0, \'{"target": 0, "clauses": []}\', 1, relation, NULL, '
            "NULL, relation, 'single', false, false, 'train', 0, 0, 0.1, 0.1, 0.7, [0, 0, 0, 1], 10, 10, 20, 20, "
            "0.02, 0, 0, 0 FROM bench_tasks"
        )
        n_hits = n_tasks // pairs
        con.execute(
            "INSERT INTO hit_batches VALUES (?, ?, 'hits/bench', '{}', ?, 3, 1.0, ?, ?, 0, 'write')",
            [BATCH, datetime(2026, 1, 1), pairs, n_hits, n_hits * pairs],
        )
        con.execute(
            f"INSERT INTO hit_units SELECT '{BATCH}-h' || lpad(CAST(i // {pairs} + 1 AS VARCHAR), 5, '0'), '{BATCH}', "
            f"i % {pairs} + 1, task_id, i % 10 = 0, 'a.jpg', 'b.jpg' "
            "FROM (SELECT row_number() OVER (ORDER BY task_id) - 1 AS i, task_id FROM bench_tasks) "
            f"WHERE i < {n_hits * pairs}"
        )
    return tasks


def make_results(path: Path, rows: int, pairs: int, n_workers: int, tasks: list, rng: np.random.Generator) -> None:
    """``rows`` assignments: HIT h = tasks[h*pairs : (h+1)*pairs], 3 assignments per HIT."""
    inputs = ["batch_id", "hit_id"] + [f"{n}_{k}" for k in range(1, pairs + 1) for n in ("task_id", "before", "after")]
    header = [*RESULT_COLUMNS, *(f"Input.{c}" for c in inputs), "Answer.taskAnswers", "Approve", "Reject"]
    n_hits = len(tasks) // pairs
    workers = [f"A{rng.integers(10**12, 10**13):X}" for _ in range(n_workers)]
    bad = set(workers[: n_workers // 10])  # spammers
    start = datetime(2026, 3, 1, 8, 0, 0)
    out = io.StringIO(newline="")
    writer = csv.writer(out, quoting=csv.QUOTE_ALL, lineterminator="\r\n")
    writer.writerow(header)
    for r in range(rows):
        hit = r // 3 % n_hits
        hit_id = f"{BATCH}-h{hit + 1:05d}"
        worker = workers[int(rng.integers(n_workers))]
        fields = {"batch_id": BATCH, "hit_id": hit_id}
        row = [hit_id, "3TNRXJHW8LUP4YMAD4M3M4MMZFVC26", "Tell a robot how to tidy a table"]
        row += ["Write one sentence per pair.", "robot, instruction", "$1.40", java(start, "PST"), "3"]
        row += [f"paragon:serve:{BATCH}", "3600", "259200", java(start + timedelta(days=7), "PST"), "", ""]
        seconds = []
        for k in range(1, pairs + 1):
            tid, kind, colour, rel = tasks[hit * pairs + k - 1]
            ref = KINDS[(kind + 3) % len(KINDS)]
            if worker in bad:
                text = "good job" if rng.random() < 0.5 else "asdf qwerty"
                s = float(rng.uniform(1, 4))
            else:
                extra = EXTRAS[int(rng.integers(len(EXTRAS)))]
                text = f"Put the {COLOURS[colour]} {KINDS[kind]} {PHRASES[rel]} the {ref}{extra}"
                s = float(rng.uniform(15, 90))
            seconds.append(s)
            fields.update(
                {f"task_id_{k}": tid, f"instruction_{k}": text, f"seconds_{k}": round(s, 1), f"pasted_{k}": False}
            )
        accept = start + timedelta(seconds=r * 3)
        submit = accept + timedelta(seconds=sum(seconds))
        row += [f"3ASSIGN{r:010d}", worker, "Submitted", java(accept, "PDT"), java(submit, "PDT"),
                java(submit + timedelta(days=3), "PDT"), "", "", "", str(int(sum(seconds))), "100% (15/15)",
                "100% (15/15)", "0% (0/0)", BATCH, hit_id]  # fmt: skip
        for k in range(1, pairs + 1):
            tid = tasks[hit * pairs + k - 1][0]
            row += [tid, f"https://example.org/img/{tid}-before.jpg", f"https://example.org/img/{tid}-after.jpg"]
        row += [json.dumps([fields], ensure_ascii=False), "", ""]
        writer.writerow(row)
    path.write_text(out.getvalue(), encoding="utf-8", newline="")


def load_only_baseline(path: Path, folder: Path) -> float:
    import pandas as pd

    started = time.perf_counter()
    frame = pd.read_csv(path, dtype=str, keep_default_na=False, encoding="utf-8")
    with sqlite3.connect(folder / "baseline.sqlite") as con:
        frame.to_sql("results", con, index=False, if_exists="replace")
    return time.perf_counter() - started


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--rows", type=int, default=100_000)
    parser.add_argument("--pairs", type=int, default=5)
    parser.add_argument("--workers", type=int, default=400)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--keep", type=Path, default=None, help="folder to keep the data in (default: a temp dir)")
    args = parser.parse_args()
    rng = np.random.default_rng(args.seed)
    with tempfile.TemporaryDirectory() as tmp:
        folder = args.keep or Path(tmp)
        folder.mkdir(parents=True, exist_ok=True)
        n_tasks = max(args.pairs, (args.rows // 3 + 1) * args.pairs)
        t0 = time.perf_counter()
        tasks = make_workspace(folder / "ws", n_tasks, args.pairs, rng)
        path = folder / "results.csv"
        make_results(path, args.rows, args.pairs, args.workers, tasks, rng)
        generate_s = time.perf_counter() - t0
        from paragon_data.workspace import open_workspace

        ws = open_workspace(folder / "ws")
        with ws.connect() as con:
            t0 = time.perf_counter()
            summary = ingest_file(con, path, root=ws.root)
            ingest_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        qc = run_qc(ws, QCConfig())
        qc_s = time.perf_counter() - t0
        with ws.connect(read_only=True) as con:
            ours = dict(con.execute("SELECT assignment_id, decision FROM qc_decisions").fetchall())
        same = same_job_baseline(path, ws.db_path, folder / "baseline_same_job.sqlite", QCConfig())
        base_s = load_only_baseline(path, folder)
        total = ingest_s + qc_s
        result = {
            "rows": args.rows,
            "pairs_per_row": args.pairs,
            "answers": summary.answers,
            "file_mb": round(os.path.getsize(path) / 2**20, 1),
            "generate_s": round(generate_s, 2),
            "ingest_s": round(ingest_s, 3),
            "qc_s": round(qc_s, 3),
            "ingest_qc_s": round(total, 3),
            "baseline_same_job_s": round(same["seconds"], 3),
            "baseline_same_job_stages_s": {k: round(same[k], 3) for k in ("read_s", "answers_s", "qc_s", "sqlite_s")},
            "baseline_agreement": round(agreement(ours, same["assignment_decisions"]), 4),
            "speedup_vs_same_job_baseline": round(same["seconds"] / total, 2),
            "baseline_load_only_s": round(base_s, 3),
            "speedup_vs_load_only_baseline": round(base_s / total, 2),
            "decisions": {"approve": qc.n_approve, "reject": qc.n_reject, "review": qc.n_review},
            "workers_flagged": qc.n_workers_flagged,
            "cpu_count": os.cpu_count(),
        }
        print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
