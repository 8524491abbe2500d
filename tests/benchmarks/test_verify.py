"""What benchmarks/verify.py reads from a workspace and the figures it computes from it."""

from __future__ import annotations

import importlib.util
from datetime import datetime
from pathlib import Path
from typing import Any

from paragon_data.workspace import init_workspace

SCRIPT = Path(__file__).resolve().parents[2] / "benchmarks" / "verify.py"
AUTHORS = {"WG": "good", "WS": "spam", "WO": "off_topic"}


def load_verify():
    """The benchmark script as a module (benchmarks/ is scripts, not a package)."""
    spec = importlib.util.spec_from_file_location("verify_benchmark", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def row(answer_id: str | None, author: str | None, verdict: str, success: bool | None, **extra: Any) -> dict:
    return {"answer_id": answer_id, "author": author, "verdict": verdict, "success": success,
            "gold": answer_id is None, "self_verification": False, "worker_id": "V1", **extra}  # fmt: skip


def test_an_instruction_is_followed_when_any_counted_verification_succeeds() -> None:
    verify = load_verify()
    rows = [
        row("a1", "WG", "placed", True),
        row("a1", "WG", "cannot_follow", None),  # one of two succeeded: followed
        row("a2", "WG", "placed", False),
        row("a2", "WG", "placed", True, self_verification=True),  # the author's own: never counts
        row("a3", "WS", "cannot_follow", None),
        row("a4", "WO", "placed", True),
        row("a5", "WX", "placed", True),  # an author not in the crowd's file: neither good nor bad
        row(None, None, "placed", True),  # gold
    ]
    figures = verify.separation(rows, AUTHORS)
    assert figures["instructions"] == {
        "good": {"verified": 2, "followed": 1},
        "off_topic": {"verified": 1, "followed": 1},
        "spam": {"verified": 1, "followed": 0},
        "unknown": {"verified": 1, "followed": 1},
    }
    assert figures["good_followed"] == 0.5 and figures["bad_not_followed"] == 0.5
    assert figures["balanced_accuracy"] == 0.5
    # not followed: a2 (good) and a3 (spam): precision 1/2; bad ones not followed: a3 of a3, a4
    assert figures["not_followed_signal"] == {"precision": 0.5, "recall": 0.5}


def test_verifier_figures_count_verdicts_and_gold_success() -> None:
    verify = load_verify()
    rows = [
        row(None, None, "placed", True, worker_id="V1"),
        row(None, None, "placed", False, worker_id="V1"),
        row("a1", "WG", "cannot_follow", None, worker_id="V1"),
        row(None, None, "cannot_follow", None, worker_id="V2"),
    ]
    figures = verify.verifier_figures(rows, {"V1": "good", "V2": "always_cannot_follow"})
    assert figures["good"] == {
        "answers": 3, "verdicts": {"cannot_follow": 0.3333, "placed": 0.6667}, "gold_units": 2, "gold_success": 0.5
    }  # fmt: skip
    assert figures["always_cannot_follow"]["gold_success"] == 0.0


def test_verifications_are_read_with_their_instructions_author(tmp_path: Path) -> None:
    """The query runs against the contract's tables as the schema creates them."""
    verify = load_verify()
    ws = init_workspace(tmp_path / "ws")
    now = datetime(2026, 8, 1)
    with ws.connect() as con:
        con.execute(
            "INSERT INTO answers (answer_id, assignment_id, position, task_id, scene_id, batch_id, hit_id, worker_id, "
            "text, gold, source, channel) VALUES ('A1-1', 'A1', 1, 't1', 's1', 'bw', 'bw-h0001', 'WG', "
            "'put the mug left of the bowl', false, 'simulated', 'simulated')"
        )
        for vid, answer_id, gold, verdict, success in (("B1-1", "A1-1", False, "placed", True),
                                                       ("B1-2", None, True, "cannot_follow", None)):  # fmt: skip
            con.execute(
                "INSERT INTO verifications (verification_id, assignment_id, hit_id, batch_id, position, task_id, "
                "answer_id, gold, worker_id, verdict, success, self_verification, source, channel, file_sha256, "
                "row_number, ingested_at) VALUES (?, 'B1', 'bv-h0001', 'bv', ?, 't1', ?, ?, 'V1', ?, ?, false, "
                "'simulated', 'simulated', 'x', 1, ?)",
                [vid, int(vid[-1]), answer_id, gold, verdict, success, now],
            )
    rows = verify.read_verifications(ws.db_path)
    assert [(r["answer_id"], r["author"], r["verdict"], r["success"]) for r in rows] == [
        ("A1-1", "WG", "placed", True),
        (None, None, "cannot_follow", None),
    ]
    assert verify.separation(rows, AUTHORS)["good_followed"] == 1.0
    assert verify.qc_not_followed(ws.db_path) == 0
