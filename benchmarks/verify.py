"""Benchmark: how well a verification round separates good instructions from bad ones.

    python benchmarks/verify.py [--scenes 120] [--tasks 60] [--assignments 3] [--workers 40]
                                [--bad-fraction 0.3] [--seed 0] [--keep DIR] [--out verify.json]

Runs the whole loop on the simulated crowd through the public commands, in a fresh workspace
(``--keep``: there, else a temporary folder): ``init``, ``generate`` (320x240), ``make-hits``
(write, ``--tasks`` pairs, ``--assignments`` writers each), ``simulate-workers`` (good writers
and the bad kinds of ``crowd.BAD_KINDS``), ``ingest``, ``qc``, then ``make-hits --kind verify``
(the instructions QC did not reject, each to V verifiers, with gold units),
``simulate-workers`` on it (``crowd_verify``: good verifiers read the words against the scene;
bad verifiers of ``crowd_verify.VERIFIER_BAD_KINDS``), ``ingest`` of its results and ``qc``
again. The figures are read back from the ``verifications`` table (docs/tables.md), scored by
ingest with the one success rule, never recomputed here.

An instruction is *followed* when at least one counted verification of it succeeded (placed,
and the task's program holds at the click; self-verifications never count); otherwise people
could not follow it, the signal QC sends to review. Whether an instruction is bad is the kind
of its simulated author (``simulated_workers.json`` of the write batch: good, or a bad kind).
It prints one JSON object:

* ``instructions``: verified instructions by author kind, and how many were followed;
* ``good_followed``: share of good writers' instructions that were followed;
* ``bad_not_followed``: share of bad writers' instructions that were not (both together: how
  well verification separates them; ``balanced_accuracy`` is their mean);
* ``not_followed_signal``: precision (share of not-followed instructions that are bad) and
  recall (share of bad instructions not followed) of "people could not follow it";
* the same with good verifiers' answers only (``good_verifiers_only``: the ceiling that bad
  verifiers pull down);
* ``verifiers``: per verifier kind, answers, verdict shares and success on gold units (what a
  verifier's own reliability is computed from);
* ``qc_not_followed``: instructions QC flagged with a reason naming "could not follow";
* seconds per stage.

It needs the whole verification round (verify HITs, their ingest and QC) as well as the
simulated verifiers.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Iterable, Mapping

import duckdb

# How the verify batch is made: every instruction QC did not reject, each to 2 verifiers.
VERIFY_ARGS = ("--kind", "verify", "--verifiers", "2")


def cli(*args: str) -> str:
    """Run ``paragon-data ARGS`` with this interpreter; its standard output."""
    command = [sys.executable, "-m", "paragon_data", *args]
    done = subprocess.run(command, capture_output=True, text=True)
    if done.returncode != 0:
        raise SystemExit(f"paragon-data {args[0]} failed ({done.returncode}):\n{done.stderr[-4000:]}")
    return done.stdout


def kinds_of(workers_file: Path) -> dict[str, str]:
    """WorkerId -> simulated kind, from a batch's ``simulated_workers.json``."""
    return {w: e["kind"] for w, e in json.loads(workers_file.read_text(encoding="utf-8"))["workers"].items()}


def read_verifications(db: Path) -> list[dict[str, Any]]:
    """Every verification with its instruction's author: one dict per row of ``verifications``."""
    with duckdb.connect(str(db), read_only=True) as con:
        cursor = con.execute(
            """SELECT v.answer_id, v.gold, v.worker_id, v.verdict, v.success, v.self_verification,
                      a.worker_id AS author
               FROM verifications v LEFT JOIN answers a USING (answer_id)
               ORDER BY v.verification_id"""
        )
        names = [d[0] for d in cursor.description]
        return [dict(zip(names, row)) for row in cursor.fetchall()]


def qc_not_followed(db: Path) -> int:
    """Instructions whose QC flags give a reason naming "could not follow"."""
    with duckdb.connect(str(db), read_only=True) as con:
        sql = "SELECT count(DISTINCT answer_id) FROM qc_flags WHERE reason ILIKE '%could not follow%'"
        return int(con.execute(sql).fetchone()[0])


def _share(part: int, whole: int) -> float | None:
    return round(part / whole, 4) if whole else None


def separation(rows: Iterable[Mapping[str, Any]], authors: Mapping[str, str]) -> dict[str, Any]:
    """The module docstring's separation figures from verification ``rows`` (gold units and
    self-verifications left out) and the authors' kinds (``authors``: WorkerId -> kind; an
    author missing from it is ``unknown`` and counts as neither good nor bad)."""
    followed: dict[str, bool] = {}
    kind_of: dict[str, str] = {}
    for row in rows:
        if row["gold"] or row["self_verification"] or row["answer_id"] is None:
            continue
        followed[row["answer_id"]] = followed.get(row["answer_id"], False) or bool(row["success"])
        kind_of[row["answer_id"]] = authors.get(row["author"], "unknown")
    by_kind: dict[str, dict[str, int]] = {}
    for answer_id, ok in followed.items():
        entry = by_kind.setdefault(kind_of[answer_id], {"verified": 0, "followed": 0})
        entry["verified"] += 1
        entry["followed"] += int(ok)
    bad = {a: kind_of[a] != "good" for a in followed if kind_of[a] != "unknown"}
    n_good = sum(not b for b in bad.values())
    n_bad = sum(bad.values())
    good_followed = sum(followed[a] for a, b in bad.items() if not b)
    bad_not = sum(not followed[a] for a, b in bad.items() if b)
    not_followed = sum(not followed[a] for a in bad)
    shares = (_share(good_followed, n_good), _share(bad_not, n_bad))
    return {
        "instructions": dict(sorted(by_kind.items())),
        "good_followed": shares[0],
        "bad_not_followed": shares[1],
        "balanced_accuracy": round((shares[0] + shares[1]) / 2, 4) if None not in shares else None,
        "not_followed_signal": {"precision": _share(bad_not, not_followed), "recall": shares[1]},
    }


def verifier_figures(rows: Iterable[Mapping[str, Any]], verifiers: Mapping[str, str]) -> dict[str, Any]:
    """Per verifier kind: answers, verdict shares, and success on gold units."""
    out: dict[str, dict[str, Any]] = {}
    for row in rows:
        entry = out.setdefault(
            verifiers.get(row["worker_id"], "unknown"), {"answers": 0, "verdicts": {}, "gold": [0, 0]}
        )
        entry["answers"] += 1
        entry["verdicts"][row["verdict"]] = entry["verdicts"].get(row["verdict"], 0) + 1
        if row["gold"]:
            entry["gold"][0] += int(bool(row["success"]))
            entry["gold"][1] += 1
    return {
        kind: {
            "answers": e["answers"],
            "verdicts": {v: _share(n, e["answers"]) for v, n in sorted(e["verdicts"].items())},
            "gold_units": e["gold"][1],
            "gold_success": _share(*e["gold"]),
        }
        for kind, e in sorted(out.items())
    }


def run(root: Path, args: argparse.Namespace) -> dict[str, Any]:
    """The loop of the module docstring in workspace ``root``; the figures."""
    ws = str(root)
    seconds: dict[str, float] = {}

    def stage(name: str, *command: str) -> str:
        start = time.perf_counter()
        out = cli(*command)
        seconds[name] = round(time.perf_counter() - start, 2)
        return out

    stage("init", "init", ws)
    stage("generate", "generate", "-w", ws, "--scenes", str(args.scenes), "--processes", "2",
          "--width", "320", "--height", "240", "--seed", str(args.seed))  # fmt: skip
    sizes = ("--tasks", str(args.tasks), "--pairs-per-hit", "5", "--assignments", str(args.assignments))
    write = json.loads(stage("make_hits", "make-hits", "-w", ws, *sizes, "--seed", str(args.seed), "--json"))
    write_dir = Path(write["folder"])
    crowd = ("--workers", str(args.workers), "--seed", str(args.seed), "--bad-fraction", str(args.bad_fraction))
    stage("simulate_write", "simulate-workers", str(write_dir), *crowd)
    stage("ingest", "ingest", "-w", ws, str(write_dir / "results.csv"))
    stage("qc", "qc", "-w", ws)
    verify = json.loads(
        stage("make_hits_verify", "make-hits", "-w", ws, *VERIFY_ARGS, "--seed", str(args.seed), "--json")
    )
    verify_dir = Path(verify["folder"])
    stage("simulate_verify", "simulate-workers", str(verify_dir), *crowd)
    stage("ingest_verify", "ingest", "-w", ws, str(verify_dir / "results.csv"))
    stage("qc_verify", "qc", "-w", ws)
    db = root / "paragon.duckdb"
    rows = read_verifications(db)
    authors = kinds_of(write_dir / "simulated_workers.json")
    verifiers = kinds_of(verify_dir / "simulated_workers.json")
    good_rows = [r for r in rows if verifiers.get(r["worker_id"]) == "good"]
    return {
        "settings": vars(args) | {"keep": str(args.keep) if args.keep else None, "out": str(args.out)},
        "write_batch": write["batch_id"],
        "verify_batch": verify["batch_id"],
        "verifications": len(rows),
        "self_verifications": sum(bool(r["self_verification"]) for r in rows),
        **separation(rows, authors),
        "good_verifiers_only": separation(good_rows, authors),
        "verifiers": verifier_figures(rows, verifiers),
        "qc_not_followed": qc_not_followed(db),
        "seconds": seconds,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--scenes", type=int, default=120)
    parser.add_argument("--tasks", type=int, default=60, help="pairs in the write batch (a multiple of 5)")
    parser.add_argument("--assignments", type=int, default=3, help="writers per write HIT")
    parser.add_argument("--workers", type=int, default=40, help="simulated workers in the pool")
    parser.add_argument("--bad-fraction", type=float, default=0.3)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--keep", type=Path, default=None, help="workspace folder to create and keep")
    parser.add_argument("--out", type=Path, default=Path("verify.json"))
    args = parser.parse_args()
    if args.keep is not None:
        figures = run(args.keep, args)
    else:
        with tempfile.TemporaryDirectory(prefix="paragon-verify-") as tmp:
            figures = run(Path(tmp) / "ws", args)
    text = json.dumps(figures, indent=2)
    args.out.write_text(text + "\n", encoding="utf-8")
    print(text)


if __name__ == "__main__":
    main()
