"""Benchmark: what QC does to genuine human work, to off-topic text and to planted bad workers.

    python benchmarks/qc_real.py [--half test] [--scenes 1100] [--real-tasks 700] [--sim-tasks 300]
                                 [--off-topic-share 0.25] [--other-pair-share 1.0]
                                 [--margins 0.05,0.1,0.15] [--base DIR] [--out qc_real.json]

The real texts are the development corpus (``../shared/corpora/bisk-train-instructions.jsonl``,
read where it lies, never copied), one worker-disjoint half of it (``corpus.worker_half``: tune
on ``dev``, report ``test``). The script

1. generates a workspace of ``--scenes`` scenes (kept in ``--base`` and copied, so a second run
   skips it);
2. makes a HIT batch of ``--real-tasks`` tasks (``make-hits`` defaults: 5 pairs, 3 assignments,
   10% gold) and writes its results CSV in MTurk's format with real people's answers: each
   assignment is one corpus worker (its hashed id kept, so QC sees a person's whole work), each
   answer one of that worker's texts adapted to the pair by ``corpus.adapt`` (a text that
   states the task's first relation to the block it ends nearest, ``corpus.relation_of``, where
   the worker wrote one; a HIT goes to writers with a fresh text for each of its pairs; texts
   that name no block cannot be adapted and are left out, their number is printed). In ``--off-topic-share``
   of the HITs one assignment is instead a writer who pastes corpus texts unmodified (about
   other scenes: off-topic); in ``--other-pair-share`` of the HITs one other assignment is a
   writer whose answer to one pair (``other_pair``) is their text adapted to the next pair of
   the HIT (a description written under the wrong pictures);
3. makes a second batch of ``--sim-tasks`` tasks and fills it with the simulated crowd
   (``simulate-workers`` defaults: 30 workers, 20% bad);
4. ingests both CSVs and runs ``qc`` with the shipped ``[qc]`` settings (``without_semantic``),
   then with the semantic check on at each of ``--margins`` (``semantic``; the embeddings are
   encoded once, the later margins read the workspace cache);

and prints one JSON object: per run and group (genuine, off_topic, other_pair) the answers'
approve / review / reject shares and the rules that fired, the share of off-topic and
other-pair texts caught (not approved) and rejected, and the simulated crowd's precision and
recall by assignment and by answer; the semantic runs also give the encoding time and rate.
Tune ``semantic_margin`` on ``--half dev``, report ``--half test``.

Targets (issue 29): genuine rejected <= 0.5% and reviewed <= 5%; off-topic caught >= 95% and
rejected >= 80%; simulated bad workers precision and recall >= 0.9 by assignment.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from paragon_data.config import CrowdConfig, GenerateConfig, HitsConfig, QCConfig  # noqa: E402
from paragon_data.corpus import (  # noqa: E402
    adapt,
    block_names,
    corpus_path,
    read_corpus,
    relation_of,
    worker_half,
)
from paragon_data.crowd import load_task_scenes, simulate_batch  # noqa: E402
from paragon_data.generate import run_generation  # noqa: E402
from paragon_data.hits import build_batch  # noqa: E402
from paragon_data.ingest.load import ingest_file  # noqa: E402
from paragon_data.instructions import copies_of, reference_expression, target_expression  # noqa: E402
from paragon_data.mturk_format import TASK_ANSWERS, read_results_csv, write_results_csv  # noqa: E402
from paragon_data.qc import normalise, run_qc, simulated_crowd_scores  # noqa: E402
from paragon_data.workspace import init_workspace, open_workspace  # noqa: E402

GENUINE, OFF_TOPIC = "RW", "RX"  # WorkerId prefixes of the two groups of real writers


def base_workspace(base: Path, scenes: int) -> Path:
    """A generated workspace at ``base`` (made once; later runs reuse it)."""
    if not (base / "paragon.toml").exists():
        ws = init_workspace(base)
        run_generation(ws, GenerateConfig(image_width=64, image_height=48, seed=11), scenes=scenes, workers=1)
    return base


def phrases(scene) -> tuple[str, str, list[str]]:
    """The target's, the first reference's and the other objects' noun phrases of a task scene."""
    objects, program = scene.objects, scene.program
    target = target_expression(objects, program.target)
    first = program.clauses[0].candidates[0]
    reference = reference_expression(objects, first)
    used = {program.target, *first}
    others = []
    for i in range(len(objects)):
        if i not in used:
            copies = copies_of(objects, i)
            used.update(copies)
            others.append(reference_expression(objects, copies))
    return target, reference, others


class Writers:
    """The corpus's workers of one half and their texts, handed out without repeats where possible.

    Only texts that name a block (so that ``adapt`` swaps a name) are used: a text such as "move
    the top block to the bottom of the long row" names nothing an adapter could put on our pair.
    ``skipped`` counts those left out. A text's relation is the one it states to the block it
    ends nearest (``corpus.relation_of``: None when it does not name that block).
    """

    def __init__(self, texts, rng: np.random.Generator) -> None:
        self.names = block_names(texts)
        self.by_worker: dict[str, list] = {}
        self.relation: dict[str, str | None] = {}
        self.skipped = 0
        for t in texts:
            if adapt(t, self.names[t.decoration], "@T", "@R", ["@O"]) == t.text:
                self.skipped += 1
                continue
            self.by_worker.setdefault(t.worker, []).append(t)
            self.relation[t.id] = relation_of(t, self.names[t.decoration])
        self.workers = sorted(self.by_worker)
        self.used: set[str] = set()
        self.rng = rng

    def available(self, n: int) -> list[str]:
        """The workers with at least ``n`` texts not yet used: a person does not write the same
        sentence for two pairs, so a HIT goes to writers who can answer every pair afresh."""
        return [w for w in self.workers if sum(t.id not in self.used for t in self.by_worker[w]) >= n]

    def pick(self, worker: str, relation: str | None):
        """One text of ``worker``: unused first, of ``relation`` where the worker wrote one."""
        pool = self.by_worker[worker]
        for wanted in (lambda t: self.relation[t.id] == relation and t.id not in self.used,
                       lambda t: t.id not in self.used, lambda t: self.relation[t.id] == relation,
                       lambda t: True):  # fmt: skip
            options = [t for t in pool if wanted(t)]
            if options:
                text = options[int(self.rng.integers(len(options)))]
                self.used.add(text.id)
                return text
        raise ValueError(f"worker {worker} has no texts")


def write(writers: Writers, worker: str, scene, verbatim: bool) -> str:
    """One of ``worker``'s texts for ``scene``: adapted to it, or as written (``verbatim``)."""
    text = writers.pick(worker, scene.program.clauses[0].relation)
    return text.text if verbatim else adapt(text, writers.names[text.decoration], *phrases(scene))


def real_results(
    batch_dir: Path, ws, corpus: Path, half: str, off_topic_share: float, other_pair_share: float, seed: int
) -> dict:
    """Rewrite the batch's results.csv with real people's answers (see the module docstring).

    Returns each answer's group by ``(assignment_id, position)`` and the number of corpus texts
    left out because they name no block.
    """
    texts = [t for t in read_corpus(corpus) if worker_half(t.worker) == half]
    rng = np.random.default_rng(seed)
    writers = Writers(texts, rng)
    manifest = json.loads((batch_dir / "batch.json").read_text(encoding="utf-8"))
    scenes = load_task_scenes(ws, [u["task_id"] for h in manifest["hits"] for u in h["units"]])
    columns, rows = read_results_csv(batch_dir / "results.csv")
    by_hit: dict[str, list[dict]] = {}
    for row in rows:
        by_hit.setdefault(row["HITId"], []).append(row)
    groups = {}
    for hit_rows in by_hit.values():
        n_units = sum(1 for key in json.loads(hit_rows[0][f"Answer.{TASK_ANSWERS}"])[0] if key.startswith("task_id_"))
        fresh = writers.available(n_units)
        pool = fresh if len(fresh) >= len(hit_rows) else writers.workers
        chosen = [pool[int(i)] for i in rng.choice(len(pool), size=len(hit_rows), replace=False)]
        off_slot = int(rng.integers(len(hit_rows))) if rng.random() < off_topic_share else -1
        other_slot = (off_slot + 1 + int(rng.integers(len(hit_rows) - 1))) % len(hit_rows)
        other_slot = other_slot if len(hit_rows) > 1 and rng.random() < other_pair_share else -1
        for slot, (row, worker) in enumerate(zip(hit_rows, chosen)):
            off = slot == off_slot
            row["WorkerId"] = (OFF_TOPIC if off else GENUINE) + worker.upper()
            row["RequesterAnnotation"] = "BatchId:1;"
            answers = json.loads(row[f"Answer.{TASK_ANSWERS}"])[0]
            n_pairs = sum(1 for key in answers if key.startswith("task_id_"))
            wrong = int(rng.integers(1, n_pairs + 1)) if slot == other_slot and n_pairs > 1 else -1
            total = 0.0
            k = 1
            while f"task_id_{k}" in answers:
                # the wrong pair's text is written for the HIT's next pair
                scene = scenes[answers[f"task_id_{k % n_pairs + 1 if k == wrong else k}"]]
                written = write(writers, worker, scene, off)
                # the next pair's own answer is not the same sentence again (that would be a copy)
                for _ in range(5):
                    if k != wrong + 1 or normalise(written) != normalise(answers[f"instruction_{wrong}"]):
                        break
                    written = write(writers, worker, scene, off)
                answers[f"instruction_{k}"] = written
                seconds = float(np.clip(rng.lognormal(np.log(35.0), 0.4), 8.0, 300.0))
                answers[f"seconds_{k}"] = f"{seconds:.1f}"
                total += seconds
                groups[(row["AssignmentId"], k)] = "off_topic" if off else "other_pair" if k == wrong else "genuine"
                k += 1
            row["WorkTimeInSeconds"] = str(int(total + 30))
            row[f"Answer.{TASK_ANSWERS}"] = json.dumps([answers], ensure_ascii=False, separators=(",", ":"))
    input_columns = [c[len("Input.") :] for c in columns if c.startswith("Input.")]
    write_results_csv(batch_dir / "results.csv", rows, input_columns)
    return groups, writers.skipped


def shares(decisions: list[str]) -> dict[str, float]:
    n = max(len(decisions), 1)
    return {d: round(100 * decisions.count(d) / n, 2) for d in ("approve", "review", "reject")}


def measure(ws, groups: dict, dump: Path | None) -> dict:
    """Decisions and rules per group of real answers; with ``dump``, every answer not approved
    (group, decision, reasons, text) as JSON lines there, to read what QC did."""
    with ws.connect(read_only=True) as con:
        rows = con.execute(
            """SELECT a.assignment_id, a.position, d.decision, d.reasons,
                      coalesce((SELECT list(rule ORDER BY rule) FROM qc_flags f WHERE f.answer_id = a.answer_id), []),
                      a.text
               FROM answers a JOIN qc_answer_decisions d USING (answer_id) WHERE a.source = 'human'
               ORDER BY a.answer_id"""
        ).fetchall()
    if dump:
        with open(dump, "w", encoding="utf-8") as handle:
            for r in rows:
                if r[2] != "approve":
                    record = {"group": groups.get((r[0], r[1])), "decision": r[2], "reasons": r[3], "text": r[5]}
                    handle.write(json.dumps(record) + "\n")
    out = {}
    for group in ("genuine", "off_topic", "other_pair"):
        mine = [r for r in rows if groups.get((r[0], r[1])) == group]
        rules: dict[str, int] = {}
        for r in mine:
            for rule in r[4]:
                rules[rule] = rules.get(rule, 0) + 1
        out[group] = {"answers": len(mine), "shares_pct": shares([r[2] for r in mine]),
                      "rules_fired": dict(sorted(rules.items(), key=lambda kv: -kv[1]))}  # fmt: skip
    for group in ("off_topic", "other_pair"):
        got = out[group]["shares_pct"]
        out[group]["caught_pct"] = round(got["review"] + got["reject"], 2)
        out[group]["rejected_pct"] = got["reject"]
    return out


def qc_run(ws, config: QCConfig, groups: dict, dump: Path | None, crowd) -> dict:
    """One QC run with ``config`` and what it did to each group and to the simulated crowd."""
    encoding: dict[str, float] = {}

    def on_semantic(done: int, total: int) -> None:
        encoding.setdefault("started", time.perf_counter())
        encoding.update(texts=total, seconds=time.perf_counter() - encoding["started"])

    started = time.perf_counter()
    qc = run_qc(ws, config, on_semantic=on_semantic)
    out = {"qc_seconds": round(time.perf_counter() - started, 2), "answers": qc.n_answers}
    if config.semantic:
        out["semantic_margin"] = config.semantic_margin
        if encoding.get("seconds"):
            out["texts_encoded"] = int(encoding["texts"])
            out["encoding_texts_per_second"] = round(encoding["texts"] / encoding["seconds"], 1)
    return {**out, **measure(ws, groups, dump), "simulated": simulated_crowd_scores(ws, crowd.workers_file)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--half", choices=("dev", "test"), default="test")
    parser.add_argument("--scenes", type=int, default=1100)
    parser.add_argument("--real-tasks", type=int, default=700)
    parser.add_argument("--sim-tasks", type=int, default=300)
    parser.add_argument("--off-topic-share", type=float, default=0.25)
    parser.add_argument("--other-pair-share", type=float, default=1.0)
    parser.add_argument(
        "--margins",
        default=str(QCConfig().semantic_margin),
        help="comma-separated semantic_margin values to run the semantic check at",
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--base", type=Path, default=Path(tempfile.gettempdir()) / "paragon-qc-real-base")
    parser.add_argument("--corpus", type=Path, default=corpus_path(Path(__file__).resolve().parents[1]))
    parser.add_argument("--out", type=Path, default=None)
    parser.add_argument("--dump", type=Path, default=None, help="JSON lines of the real answers not approved")
    args = parser.parse_args()
    if not args.corpus.exists():
        raise SystemExit(f"the development corpus is not at {args.corpus}")
    base = base_workspace(args.base, args.scenes)
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "ws"
        shutil.copytree(base, root)
        ws = open_workspace(root)
        real = build_batch(ws, HitsConfig(seed=args.seed), args.real_tasks)
        simulate_batch(real.folder, ws, CrowdConfig(workers=40, bad_fraction=0.0, seed=args.seed))
        groups, skipped = real_results(
            real.folder, ws, args.corpus, args.half, args.off_topic_share, args.other_pair_share, args.seed
        )
        sim = build_batch(ws, HitsConfig(seed=args.seed + 1), args.sim_tasks)
        crowd = simulate_batch(sim.folder, ws, CrowdConfig(seed=args.seed + 1))
        with ws.connect() as con:
            for batch in (real, sim):
                ingest_file(con, batch.folder / "results.csv", root=ws.root)
        result = {
            "half": args.half,
            "corpus_texts_naming_no_block_left_out": skipped,
            "without_semantic": qc_run(ws, QCConfig(), groups, None, crowd),
            "semantic": [
                qc_run(ws, QCConfig(semantic=True, semantic_margin=float(m)), groups, args.dump, crowd)
                for m in args.margins.split(",")
            ],
        }
    text = json.dumps(result, indent=2)
    print(text)
    if args.out:
        args.out.write_text(text + "\n", encoding="utf-8")


if __name__ == "__main__":
    main()
