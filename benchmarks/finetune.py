"""Benchmark: fine-tuned vs not fine-tuned on the human test, with the simulated crowd as the humans.

The issue's recipe: a model pretrained on the structured (templated) data (the shipped checkpoint,
``pretrained``, or with ``--pretrain`` one trained here first), a simulated crowd
writing human-style instructions for HITs over the generated tasks (QC'd, split by scene into
train / val / test), the pretrained model fine-tuned on the approved train instructions with
early stopping on val, and both checkpoints evaluated on the human test. The full run asks for at
least 7K approved train and 2K test instructions and a fine-tuned model at least 10 points above
the not-fine-tuned one (the paper: 81.9 vs 70.4).

```bash
python benchmarks/finetune.py --out /tmp/bench-ft --scenes 5200 --assignments 3 --test-size 2000 \
    --finetune-steps 3000                                                    # the full run, from the shipped checkpoint
python benchmarks/finetune.py --out /tmp/bench-ft --scenes 600               # a small one
python benchmarks/finetune.py --out /tmp/bench-ft --scenes 600 --pretrain --pretrain-steps 800  # pretrained here
```

It runs ``paragon_data.demo.run_demo`` with these sizes (so it resumes when re-run with the same
arguments) and prints one JSON object: the data sizes, each stage's wall time, the success of
both checkpoints on the human test under each metric (``success``, ``top1``, ``placeable``:
overall, per category and per cell, mean ± std over repeats [95% bootstrap interval over
tasks]), the difference, and whether the full-size conditions were met.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=Path("bench-finetune"), help="folder (workspace OUT/ws)")
    parser.add_argument("--scenes", type=int, default=600)
    parser.add_argument("--width", type=int, default=320)
    parser.add_argument("--height", type=int, default=240)
    parser.add_argument("--generate-workers", type=int, default=2)
    parser.add_argument("--assignments", type=int, default=3, help="simulated workers per HIT")
    parser.add_argument("--crowd-workers", type=int, default=60)
    parser.add_argument("--bad-fraction", type=float, default=0.2)
    parser.add_argument("--test-size", type=int, default=2000, help="approved instructions in the human test")
    parser.add_argument("--val-fraction", type=float, default=0.1)
    parser.add_argument("--pretrain", action="store_true", help="pretrain here instead of using the shipped checkpoint")
    parser.add_argument("--pretrain-recipe", default="pretrain", help="with --pretrain: pretrain (CPU) or pretrain_gpu")
    parser.add_argument(
        "--model",
        choices=("small", "recipe"),
        default="small",
        help="with --pretrain, small: the demo's model (K=16, T=4, D=64); recipe: the pretrain recipe's own model",
    )
    parser.add_argument("--pretrain-steps", type=int, default=800)
    parser.add_argument("--finetune-steps", type=int, default=600, help="at most; early stopping ends sooner")
    parser.add_argument("--batch-size", type=int, default=32)
    parser.add_argument("--eval-every", type=int, default=25)
    parser.add_argument("--patience", type=int, default=6)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)

    from paragon_data.cli.common import quiet_transformers
    from paragon_data.demo import DEMO_MODEL, DemoConfig, run_demo

    quiet_transformers()

    config = DemoConfig(
        scenes=args.scenes,
        width=args.width,
        height=args.height,
        generate_workers=args.generate_workers,
        assignments=args.assignments,
        crowd_workers=max(args.crowd_workers, args.assignments),
        bad_fraction=args.bad_fraction,
        test_size=args.test_size,
        val_fraction=args.val_fraction,
        pretrained="" if args.pretrain else "pretrained",
        pretrain_recipe=args.pretrain_recipe,
        model=dict(DEMO_MODEL) if args.model == "small" else {},
        pretrain_steps=args.pretrain_steps,
        finetune_steps=args.finetune_steps,
        batch_size=args.batch_size,
        eval_every=args.eval_every,
        patience=args.patience,
        repeats=args.repeats,
        threads=args.threads,
        device=args.device,
        seed=args.seed,
        gallery=3,
    )

    def on_done(i: int, stage) -> None:
        print(f"[{i}] {stage.name}: {stage.message} ({stage.seconds:.1f} s)", file=sys.stderr, flush=True)

    start = time.perf_counter()
    result = run_demo(args.out, config, on_done=on_done)
    seconds = time.perf_counter() - start

    from paragon_data.workspace import open_workspace

    ws = open_workspace(result.workspace)
    with ws.connect(read_only=True) as con:
        sizes = {
            f"{split}_{source}": int(n)
            for split, source, n in con.execute(
                "SELECT split, source, count(*) FROM collected_instructions WHERE split IS NOT NULL GROUP BY ALL"
            ).fetchall()
        }
        answers = dict(con.execute("SELECT source, count(*) FROM answers GROUP BY 1").fetchall())
        runs = {
            r[0]: {"kind": r[1], "steps": r[2], "status": r[3], "examples": r[4]}
            for r in con.execute("SELECT run_id, kind, last_step, status, n_examples FROM training_runs").fetchall()
        }
        groups = {
            which: metric_groups(con, result.evaluations[f"{which} on collected/test"]["eval_id"])
            for which in ("pretrain", "finetune")
        }
        # Pretrained here, the structured split decides which human-test scenes pretraining saw;
        # the shipped checkpoint learnt from another workspace, so it saw none of them.
        seen = pretraining_scenes(con, result.evaluations) if args.pretrain else None
    train = sizes.get("train_simulated", 0) + sizes.get("train_human", 0)
    test = sizes.get("test_simulated", 0) + sizes.get("test_human", 0)
    before, after = (groups[which]["all"]["success"]["pct"] for which in ("pretrain", "finetune"))
    out = {
        "benchmark": "finetune",
        "settings": vars(args) | {"out": str(args.out)},
        "seconds": round(seconds, 1),
        "stages": {s.name: round(s.seconds, 1) for s in result.stages},
        "answers": answers,
        "approved_instructions": sizes,
        "runs": runs,
        "parent": result.pretrain_run,
        "human_test": {"not_finetuned": groups["pretrain"], "finetuned": groups["finetune"]},
        "difference_points": round(after - before, 2),
        "human_test_pretraining_scenes": seen or "none: the shipped checkpoint learnt from another workspace",
        "full_size": train >= 7000 and test >= 2000,
        "target_met": train >= 7000 and test >= 2000 and after - before >= 10.0,
        "structured_test": {
            which: result.evaluations[f"{which} on template/test"] for which in ("pretrain", "finetune")
        },
        "report": str(result.report),
    }
    print(json.dumps(out, indent=1))
    return out


def pretraining_scenes(con, evaluations: dict) -> dict:
    """The share of the human test on scenes of the structured train split, and each checkpoint's
    success on the human-test tasks of the structured test split (scenes pretraining never saw)."""
    unseen = {}
    for which in ("pretrain", "finetune"):
        per_repeat = con.execute(
            "SELECT p.repeat, avg(p.success), count(*) FROM predictions p JOIN tasks t USING (task_id) "
            "WHERE p.eval_id = ? AND t.split = 'test' GROUP BY 1 ORDER BY 1",
            [evaluations[f"{which} on collected/test"]["eval_id"]],
        ).fetchall()
        values = [float(r[1]) for r in per_repeat]
        unseen[which] = {
            "success": round(100 * statistics.mean(values), 2) if values else None,
            "std": round(100 * statistics.stdev(values), 2) if len(values) > 1 else 0.0,
            "n": int(per_repeat[0][2]) if per_repeat else 0,
        }
    share = con.execute(
        "SELECT avg(CASE WHEN t.split = 'train' THEN 1.0 ELSE 0.0 END) FROM collected_instructions c "
        "JOIN tasks t USING (task_id) WHERE c.split = 'test'"
    ).fetchone()[0]
    return {"share_on_train_scenes": round(float(share or 0.0), 3), "unseen_scenes": unseen}


METRICS = ("success", "top1", "placeable")


def metric_groups(con, eval_id: str) -> dict[str, dict]:
    """One evaluation's overall, category and cell groups: each metric's mean, spread over
    repeats and 95% bootstrap interval over tasks, in percent."""
    columns = ", ".join(f"{m}, {m}_std, {m}_ci_low, {m}_ci_high" for m in METRICS)
    rows = con.execute(
        f"SELECT group_name, n_examples, {columns} FROM evaluation_metrics WHERE eval_id = ? "
        "AND group_kind IN ('overall', 'category', 'cell')",
        [eval_id],
    ).fetchall()
    out = {}
    for name, n, *values in rows:
        out[name] = {"n": int(n)}
        for i, metric in enumerate(METRICS):
            mean, std, low, high = (round(100 * v, 1) for v in values[4 * i : 4 * i + 4])
            out[name][metric] = {"pct": mean, "std": std, "ci95": [low, high]}
    return out


if __name__ == "__main__":
    main()
