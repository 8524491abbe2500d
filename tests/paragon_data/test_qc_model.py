"""``qc --with-model`` with a real checkpoint, end to end through the CLI (the twin of the fake-model test)."""

from __future__ import annotations

import pytest
from typer.testing import CliRunner

from paragon_data.cli import app
from paragon_data.qc import MODEL_CHECK_PASS
from paragon_data.workspace import Workspace
from tests.paragon_data.demo_workspace import copy_demo, demo_run


@pytest.fixture(scope="module")
def ws(tmp_path_factory: pytest.TempPathFactory) -> Workspace:
    return copy_demo(tmp_path_factory.getbasetemp(), tmp_path_factory.mktemp("qc-model") / "ws")


@pytest.mark.slow
def test_qc_with_a_real_checkpoint_checks_every_kept_answer(ws: Workspace, tmp_path_factory) -> None:
    result, _ = demo_run(tmp_path_factory.getbasetemp())
    run = CliRunner().invoke(app, ["qc", "-w", str(ws.root), "--with-model", result.finetune_run])
    assert run.exit_code == 0, run.output
    with ws.connect(read_only=True) as con:
        kept = con.execute(
            "SELECT answer_id FROM qc_answer_decisions WHERE decision IN ('approve', 'review') ORDER BY answer_id"
        ).fetchall()
        checks = con.execute(
            "SELECT answer_id, checkpoint, success, satisfied FROM qc_model_checks ORDER BY answer_id"
        ).fetchall()
        texts = dict(con.execute("SELECT answer_id, coalesce(text, '') FROM answers").fetchall())
        only_model = con.execute(
            "SELECT d.decision FROM qc_answer_decisions d JOIN qc_flags f USING (answer_id) "
            "GROUP BY d.answer_id, d.decision HAVING list(DISTINCT f.rule) = ['model_check']"
        ).fetchall()
        flagged_ids = {
            r[0] for r in con.execute("SELECT answer_id FROM qc_flags WHERE rule = 'model_check'").fetchall()
        }
        flagged = len(flagged_ids)
        followed = {
            r[0]
            for r in con.execute(
                "SELECT answer_id FROM verifications WHERE success AND NOT self_verification AND answer_id IS NOT NULL"
            ).fetchall()
        }
        run_row = con.execute("SELECT model_checkpoint FROM qc_runs ORDER BY run_id DESC LIMIT 1").fetchone()
    checked = {c[0] for c in checks}
    assert kept and {k[0] for k in kept} <= checked, "every approved or reviewed answer has a model check row"
    assert checked == {a for a, t in texts.items() if t.strip()}, "every answer with text, and only those"
    assert all(c[1] == result.finetune_run and 0.0 <= c[2] <= 1.0 for c in checks)
    assert all(c[3] == (c[2] >= MODEL_CHECK_PASS) for c in checks)
    below = {c[0] for c in checks if not c[3]}
    assert below, "the tiny model fails some: the rule is exercised"
    assert 0 < flagged <= len(below)
    assert not (below - flagged_ids) - followed, "a failure goes unflagged only where verifiers followed the text"
    assert only_model and all(d == ("review",) for d in only_model), "a model failure alone is a review, never a reject"
    assert run_row[0] == result.finetune_run
    n_empty = sum(1 for t in texts.values() if not t.strip())
    assert (
        f"model check: {len(checks)} answers checked, {len(below)} below 0.5, {flagged} of them sent to review"
        in run.output
    ), run.output
    assert f"{n_empty} could not be run" in run.output, run.output
