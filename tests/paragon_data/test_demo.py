"""``paragon-data demo``: the whole loop with tiny sizes, and a re-run that resumes instead of redoing."""

from __future__ import annotations

import json

import pytest
from typer.testing import CliRunner

from paragon.finetune import lineage
from paragon_data.cli import app
from paragon_data.demo import STAGES, DemoConfig, run_demo
from paragon_data.workspace import open_workspace
from tests.paragon_data.demo_workspace import demo_run, tiny_demo_config

pytestmark = pytest.mark.slow


def test_tiny_demo_runs_every_stage_and_writes_the_report(tmp_path_factory: pytest.TempPathFactory) -> None:
    result, seconds = demo_run(tmp_path_factory.getbasetemp())
    assert [s.name for s in result.stages] == list(STAGES)
    assert seconds < 120, f"the tiny demo took {seconds:.0f} s"
    assert result.report.is_file() and result.report.parent == result.out
    assert (result.out / "report.json").is_file() and (result.out / "report_metrics.csv").is_file()
    html = result.report.read_text(encoding="utf-8")
    for section in ('id="categories"', 'id="finetune"', 'id="gallery"', 'id="data"', "<svg", "data:image/jpeg;base64"):
        assert section in html
    assert 'class="human-row"' in html, "the verification round fills the human-ceiling row"
    assert set(result.evaluations) == {
        "pretrain on collected/test",
        "pretrain on template/test",
        "finetune on collected/test",
        "finetune on template/test",
    }
    record = json.loads((result.out / "demo.json").read_text())
    assert [s["name"] for s in record["stages"]] == list(STAGES)
    assert record["finetune_run"] == result.finetune_run and record["config"]["scenes"] == 30
    with result_ws(result).connect(read_only=True) as con:
        kinds = dict(con.execute("SELECT run_id, kind FROM training_runs").fetchall())
        sources = {r[0] for r in con.execute("SELECT DISTINCT source FROM assignments").fetchall()}
        kinds_of_batches = {r[0] for r in con.execute("SELECT kind FROM hit_batches").fetchall()}
        n_verifications = con.execute("SELECT count(*) FROM verifications WHERE NOT self_verification").fetchone()[0]
    assert kinds == {result.pretrain_run: "train", result.finetune_run: "finetune"}
    assert sources == {"simulated"}
    assert kinds_of_batches == {"write", "verify"} and n_verifications > 0


def result_ws(result):
    return open_workspace(result.workspace)


def test_re_running_the_demo_resumes_without_redoing_work(tmp_path_factory: pytest.TempPathFactory) -> None:
    import shutil

    base = tmp_path_factory.getbasetemp()
    first, _ = demo_run(base)
    copy = tmp_path_factory.mktemp("demo-again") / "demo"
    shutil.copytree(first.out, copy)
    again = run_demo(copy, tiny_demo_config_for(base))
    skipped = {s.name for s in again.stages if s.skipped}
    resumed = {"init", "generate", "make-hits", "simulate-workers", "ingest", "verify", "split", "train", "finetune"}
    assert resumed <= skipped
    assert "evaluate" in skipped, "the stored evaluations of the same checkpoints are reused"
    assert (again.pretrain_run, again.finetune_run) == (first.pretrain_run, first.finetune_run)
    assert again.evaluations == first.evaluations
    assert again.report.is_file()


def tiny_demo_config_for(base) -> DemoConfig:
    from tests.paragon.workspaces import tiny_clip_dir

    return tiny_demo_config(tiny_clip_dir(base))


def test_demo_config_is_validated_and_the_cli_documents_it() -> None:
    with pytest.raises(ValueError, match="crowd_workers"):
        DemoConfig(crowd_workers=2, assignments=3)
    with pytest.raises(ValueError, match="scenes"):
        DemoConfig(scenes=0)
    result = CliRunner().invoke(app, ["demo", "--help"])
    assert result.exit_code == 0 and "--out" in result.output and "resumes" in result.output
    bad = CliRunner().invoke(app, ["demo", "--size", "big"])
    assert bad.exit_code == 2 and "WIDTHxHEIGHT" in bad.output


def test_the_demo_fine_tunes_the_shipped_checkpoint_through_the_cli(tmp_path) -> None:
    """The README's demo as shipped, at a small size: no pretraining here, the shipped checkpoint
    fine-tuned and both evaluated and compared in the report."""
    out = tmp_path / "demo"
    args = ["demo", "--out", str(out), "--scenes", "40", "--size", "160x120", "--finetune-steps", "4"]
    result = CliRunner().invoke(app, [*args, "--repeats", "1", "--processes", "1", "--no-progress"])
    assert result.exit_code == 0, result.output
    assert "starts from the checkpoint pretrained" in result.output
    record = json.loads((out / "demo.json").read_text())
    assert record["pretrain_run"] == "pretrained" and record["config"]["pretrained"] == "pretrained"
    with open_workspace(out / "ws").connect(read_only=True) as con:
        runs = con.execute("SELECT run_id, kind, parent_checkpoint FROM training_runs").fetchall()
        evaluated = {r[0] for r in con.execute("SELECT DISTINCT checkpoint FROM evaluation_runs").fetchall()}
    assert runs == [(record["finetune_run"], "finetune", "pretrained")], "nothing is pretrained in the workspace"
    assert "pretrained" in evaluated
    chain = lineage(open_workspace(out / "ws"), record["finetune_run"])
    ancestry = [(r["run_id"], r["kind"]) for r in chain]
    assert ancestry == [(record["finetune_run"], "finetune"), ("pretrained", "shipped")]
    report = json.loads((out / "report.json").read_text())
    shipped = {ev["eval_id"] for ev in report["evaluations"] if ev["run_id"] == "pretrained"}
    compared = {c["parent_eval"] for c in report["finetune_vs_not"]}
    assert shipped and compared <= shipped and compared, "the report compares the fine-tuned model with the shipped one"


def test_pretrain_steps_without_pretrain_is_refused() -> None:
    bad = CliRunner().invoke(app, ["demo", "--pretrain-steps", "10"])
    assert bad.exit_code != 0 and "--pretrain" in bad.output
