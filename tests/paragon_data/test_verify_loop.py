"""The verification round end to end through the CLI, on the real stages: a collected write batch
-> ``make-hits --kind verify`` -> ``simulate-workers`` (simulated verifiers) -> ``ingest`` -> ``qc``.

The twin of the fast factory tests of test_verification.py: here every table comes from the
commands themselves, so the verify rows are read as the MTurk-shaped results file gives them
(with its ``Input.task_id_k`` columns)."""

from __future__ import annotations

import json
from pathlib import Path

import duckdb
import pytest
from typer.testing import CliRunner

from paragon_data.cli import app
from tests.paragon_data.verify_helpers import WRITE_BATCH, copy_workspace

pytestmark = pytest.mark.slow


def _run(*args: str) -> str:
    result = CliRunner().invoke(app, list(args))
    assert result.exit_code == 0, (args, result.output)
    return result.output


@pytest.fixture(scope="module")
def verified(collected_workspace: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    ws = copy_workspace(collected_workspace, tmp_path_factory.mktemp("verify-loop") / "ws")
    batch = ws / "hits" / "verify"
    made = json.loads(_run("make-hits", "-w", str(ws), "--kind", "verify", "--out", str(batch), "--json"))
    _run("simulate-workers", str(batch), "--workers", "8", "--seed", "1")
    _run("ingest", "-w", str(ws), str(batch / "results.csv"))
    qc = json.loads(_run("qc", "-w", str(ws), "--no-semantic", "--json"))
    return ws, {"made": made, "qc": qc}


def test_verify_units_become_verifications_never_answers(verified: tuple[Path, dict]) -> None:
    ws, runs = verified
    with duckdb.connect(str(ws / "paragon.duckdb"), read_only=True) as con:
        n_units = con.execute("SELECT count(*) FROM verify_units WHERE batch_id = ?", [runs["made"]["batch_id"]])
        n_units = n_units.fetchone()[0]
        assignments = con.execute(
            "SELECT count(*) FROM assignments WHERE batch_id = ?", [runs["made"]["batch_id"]]
        ).fetchone()[0]
        stored = con.execute("SELECT count(*) FROM verifications").fetchone()[0]
        verify_answers = con.execute(
            "SELECT count(*) FROM answers a JOIN hit_batches b USING (batch_id) WHERE b.kind = 'verify'"
        ).fetchone()[0]
        placed_unscored = con.execute(
            "SELECT count(*) FROM verifications WHERE verdict = 'placed' AND (table_x IS NULL OR success IS NULL)"
        ).fetchone()[0]
    assert assignments == runs["made"]["n_hits"] * 2  # two verifiers per HIT (the default)
    assert stored == n_units * 2, "every unit of every verify assignment is one scored verification"
    assert verify_answers == 0, "a verify unit is not an instruction"
    assert placed_unscored == 0


def test_qc_judges_verify_assignments_by_placements_not_by_the_write_rules(verified: tuple[Path, dict]) -> None:
    ws, runs = verified
    with duckdb.connect(str(ws / "paragon.duckdb"), read_only=True) as con:
        write_rules_on_verify = con.execute(
            """SELECT DISTINCT f.rule FROM qc_flags f JOIN assignments a USING (assignment_id)
               JOIN hit_batches b ON b.batch_id = a.batch_id WHERE b.kind = 'verify'"""
        ).fetchall()
        decisions = dict(
            con.execute(
                """SELECT d.decision, count(*) FROM qc_decisions d JOIN assignments a USING (assignment_id)
                   WHERE a.batch_id = ? GROUP BY 1""",
                [runs["made"]["batch_id"]],
            ).fetchall()
        )
    assert write_rules_on_verify == [], "no write rule (empty text, too fast for a pair, ...) judges a placement"
    assert sum(decisions.values()) == runs["made"]["n_hits"] * 2
    assert decisions.get("approve", 0) > 0
    verification = runs["qc"]["verification"]
    assert verification["verifications"] > 0 and verification["instructions_verified"] > 0


def test_the_write_batch_keeps_its_answers(verified: tuple[Path, dict]) -> None:
    ws, _ = verified
    with duckdb.connect(str(ws / "paragon.duckdb"), read_only=True) as con:
        kinds = dict(con.execute("SELECT kind, count(*) FROM hit_batches GROUP BY 1").fetchall())
        written = con.execute(
            "SELECT count(*) FROM answers a JOIN hit_batches b USING (batch_id) WHERE b.folder LIKE ?",
            [f"%{WRITE_BATCH}"],
        ).fetchone()[0]
    assert kinds == {"write": 1, "verify": 1} and written > 0
