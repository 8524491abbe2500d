"""The report: which runs it takes, its numbers (HTML = JSON = CSV), escaping, and how it renders in Chromium."""

from __future__ import annotations

import csv
import json
import os
import re
from html.parser import HTMLParser
from pathlib import Path

import pytest
from typer.testing import CliRunner

from paragon_data.cli import app
from paragon_data.report import ReportError, resolve_runs, write_report
from paragon_data.workspace import Workspace
from tests.browser import launch, needs_chromium
from tests.paragon_data.demo_workspace import copy_demo, demo_run

HOSTILE = '<script>window.pwned = 1</script><img src=x onerror="window.pwned=2"> put the mug & "the" <b>plate</b>'


@pytest.fixture(scope="module")
def ws(tmp_path_factory: pytest.TempPathFactory) -> Workspace:
    return copy_demo(tmp_path_factory.getbasetemp(), tmp_path_factory.mktemp("report") / "ws")


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> tuple[str, str]:
    result, _ = demo_run(tmp_path_factory.getbasetemp())
    return result.pretrain_run, result.finetune_run


@pytest.fixture(scope="module")
def hostile(ws: Workspace, runs: tuple[str, str]) -> str:
    """Put hostile worker text on the best instruction of the fine-tuned run's human-test evaluation."""
    with ws.connect() as con:
        eval_id = con.execute(
            "SELECT eval_id FROM evaluation_runs WHERE run_id = ? AND data_selection->>'$.source' = 'collected'",
            [runs[1]],
        ).fetchone()[0]
        best = con.execute(
            "SELECT instruction_id FROM predictions WHERE eval_id = ? GROUP BY 1 ORDER BY avg(success) DESC, 1 LIMIT 1",
            [eval_id],
        ).fetchone()[0]
        con.execute("UPDATE answers SET text = ? WHERE answer_id = ?", [HOSTILE, best])
    return best


@pytest.fixture(scope="module")
def report(ws: Workspace, runs: tuple[str, str], hostile: str, tmp_path_factory: pytest.TempPathFactory):
    out = tmp_path_factory.mktemp("report-out") / "report.html"
    return write_report(ws, list(runs), out, gallery_size=2)


class Cells(HTMLParser):
    """Every <td data-eval data-group> of the HTML with its text."""

    def __init__(self) -> None:
        super().__init__()
        self.cells: dict[tuple[str, str], set[str]] = {}
        self._current: tuple[str, str] | None = None
        self._text: list[str] = []
        self._depth = 0

    def handle_starttag(self, tag, attrs):
        attrs = dict(attrs)
        if tag == "td" and "data-eval" in attrs:
            self._current, self._text = (attrs["data-eval"], attrs["data-group"]), []
        elif tag == "span" and self._current:
            self._depth += 1

    def handle_endtag(self, tag):
        if tag == "span" and self._depth:
            self._depth -= 1
        elif tag == "td" and self._current:
            self.cells.setdefault(self._current, set()).add("".join(self._text).strip())
            self._current = None

    def handle_data(self, data):
        if self._current and not self._depth:
            self._text.append(data)


def test_runs_resolve_from_evaluation_ids_run_ids_and_checkpoints(ws: Workspace, runs: tuple[str, str]) -> None:
    pretrain, finetuned = runs
    by_run, _ = resolve_runs(ws, [finetuned])
    assert {ev.run_id for ev in by_run} >= {finetuned}
    # The parent joins on the selections it was evaluated on, for the comparison table.
    assert {ev.run_id for ev in by_run if ev.human_test} == {pretrain, finetuned}
    first = by_run[0]
    assert [ev.eval_id for ev in resolve_runs(ws, [first.eval_id])[0]][0] == first.eval_id
    by_ckpt, _ = resolve_runs(ws, [first.checkpoint])
    assert first.eval_id in {ev.eval_id for ev in by_ckpt}
    everything, _ = resolve_runs(ws, [])
    assert {ev.run_id for ev in everything} == {pretrain, finetuned}
    kinds = {ev.run_id: ev.kind for ev in everything}
    assert kinds == {pretrain: "train", finetuned: "finetune"}
    with pytest.raises(ReportError, match="not an evaluation id"):
        resolve_runs(ws, ["nope-123"])


def test_a_run_without_evaluations_is_named_with_the_command_to_run(ws: Workspace) -> None:
    with ws.connect() as con:
        con.execute(
            "INSERT INTO training_runs SELECT 'unevaluated', kind, recipe, model_config, encoder_id, data_selection, "
            "parent_checkpoint, n_examples, created_at, updated_at, last_step, status FROM training_runs LIMIT 1"
        )
    try:
        with pytest.raises(ReportError, match="paragon-data evaluate"):
            resolve_runs(ws, ["unevaluated"])
    finally:
        with ws.connect() as con:
            con.execute("DELETE FROM training_runs WHERE run_id = 'unevaluated'")


def test_html_json_and_csv_hold_the_same_numbers(report) -> None:
    html = report.html.read_text(encoding="utf-8")
    parser = Cells()
    parser.feed(html)
    assert len(parser.cells) >= 20
    rows = list(csv.DictReader(report.csv.open(encoding="utf-8")))
    metrics = {(r["eval_id"], f"{r['group_kind']}:{r['group_name']}"): r for r in rows}
    for (eval_id, group), texts in parser.cells.items():
        row = metrics[(eval_id, group)]
        expected = f"{100 * float(row['success']):.1f} ± {100 * float(row['success_std']):.1f}"
        assert texts == {expected}, (eval_id, group)
    data = json.loads(report.json.read_text(encoding="utf-8"))
    assert data == report.data
    from_json = {(m["eval_id"], m["group_kind"], m["group_name"]): m for m in data["metrics"]}
    assert len(from_json) == len(rows)
    for r in rows:
        m = from_json[(r["eval_id"], r["group_kind"], r["group_name"])]
        assert float(r["success"]) == pytest.approx(m["success"], abs=1e-6)
        assert int(r["n_examples"]) == m["n_examples"]
        if r["group_kind"] in ("overall", "category", "cell", "ambiguity", "relation"):  # stored by evaluate
            assert float(r["top1"]) == pytest.approx(m["top1"], abs=1e-6)
            assert float(r["placeable"]) <= float(r["success"]) + 1e-9
            assert float(r["success_ci_low"]) - 1e-9 <= float(r["success"]) <= float(r["success_ci_high"]) + 1e-9
    kinds = {r["group_kind"] for r in rows}
    assert {"overall", "category", "cell", "relation", "n_objects", "length"} <= kinds
    # The fine-tuned vs not table exists and its difference is the difference of the two evaluations.
    # The demo's crowd is simulated: its test is never called a human one.
    (comparison,) = [c for c in data["finetune_vs_not"] if c["selection"].startswith("simulated-crowd test")]
    assert not any(c["selection"].startswith("human") for c in data["finetune_vs_not"])
    overall = comparison["groups"][0]
    assert overall["delta"] == pytest.approx(overall["after"]["success"] - overall["before"]["success"])
    assert data["data"]["splits"] and data["data"]["qc"]["answers"] > 0
    assert any(entry["kinds"] for entry in data["data"]["simulated_workers"])


def test_selection_titles_say_who_wrote_the_instructions() -> None:
    from paragon_data.report import selection_title

    collected = {"source": "collected", "split": "test"}
    assert (
        selection_title(collected, {"human": 0, "simulated": 40})
        == "simulated-crowd test (the simulated crowd, no people)"
    )
    assert selection_title(collected, {"human": 30, "simulated": 0}) == "human test (people)"
    assert selection_title(collected, {"human": 3, "simulated": 4}).startswith("human test (people: 3 instructions")
    assert selection_title({"source": "human", "split": "test"}, {"human": 0, "simulated": 9}).startswith("human test")


def test_attention_tables_wrap_long_instructions(report) -> None:
    """A gallery card's word-attention table holds at most ATTENTION_COLUMNS words per row block."""
    from html.parser import HTMLParser

    from paragon_data.report import ATTENTION_COLUMNS

    class Tables(HTMLParser):
        def __init__(self) -> None:
            super().__init__()
            self.rows: list[int] = []
            self.inside = False

        def handle_starttag(self, tag, attrs) -> None:
            if tag == "table":
                self.inside = ("class", "attn") in attrs
            elif self.inside and tag == "tr":
                self.rows.append(0)
            elif self.inside and tag in ("td", "th") and self.rows:
                self.rows[-1] += 1

    tables = Tables()
    tables.feed(report.html.read_text(encoding="utf-8"))
    assert tables.rows and max(tables.rows) <= ATTENTION_COLUMNS + 1  # + the row's name


def test_worker_text_is_escaped_and_nothing_is_fetched(report, hostile: str) -> None:
    html = report.html.read_text(encoding="utf-8")
    assert "window.pwned" in html, "the hostile instruction is in the gallery"
    assert "<script" not in html.lower()
    assert "<img src=x onerror" not in html
    assert "&lt;script&gt;window.pwned = 1&lt;/script&gt;" in html
    assert not re.search(r"""(src|href)\s*=\s*["']?\s*(https?:|//)""", html, re.I)
    assert "url(" not in html
    assert "Content-Security-Policy" in html
    cards = [c for side in ("best", "worst") for c in report.data["gallery"][side]]
    assert any(card["text"] == HOSTILE for card in cards)


@pytest.mark.slow
@needs_chromium
def test_report_renders_in_headless_chromium(report, tmp_path: Path) -> None:
    from playwright import sync_api as playwright

    os.environ.setdefault("PLAYWRIGHT_SKIP_BROWSER_DOWNLOAD", "1")
    screenshot = tmp_path / "report.png"
    with playwright.sync_playwright() as p:
        browser = launch(p)
        try:
            page = browser.new_page(viewport={"width": 1400, "height": 1000})
            requests: list[str] = []
            page.on("request", lambda r: requests.append(r.url))
            page.goto(report.html.as_uri())
            page.wait_for_load_state("load")
            page.screenshot(path=str(screenshot), full_page=True)
            found = page.evaluate(
                """() => ({
                    tables: document.querySelectorAll('table').length,
                    categoryTables: document.querySelectorAll('table.category-table').length,
                    finetuneTables: document.querySelectorAll('table.finetune-table').length,
                    relationTables: document.querySelectorAll('table.relation-table').length,
                    charts: document.querySelectorAll('svg.chart').length,
                    bars: document.querySelectorAll('svg.chart rect').length,
                    lines: document.querySelectorAll('svg.chart polyline').length,
                    images: Array.from(document.querySelectorAll('#gallery img')).map(
                        i => [i.complete, i.naturalWidth, i.naturalHeight]),
                    pwned: window.pwned === undefined ? null : window.pwned,
                    instructions: Array.from(document.querySelectorAll('blockquote.instruction')).map(
                        b => b.textContent),
                })"""
            )
        finally:
            browser.close()
    assert screenshot.stat().st_size > 10_000
    assert found["categoryTables"] >= 2 and found["finetuneTables"] == 1 and found["relationTables"] >= 2
    assert found["tables"] >= 10 and found["charts"] >= 7 and found["bars"] > 10 and found["lines"] >= 2
    assert found["images"] and all(done and w > 0 and h > 0 for done, w, h in found["images"])
    assert found["pwned"] is None, "no script from worker text ran"
    assert HOSTILE in found["instructions"], "the worker's text is shown as written"
    assert requests == [report.html.as_uri()], "the report fetches nothing"


def test_report_cli_writes_the_three_files(ws: Workspace, runs: tuple[str, str], tmp_path: Path) -> None:
    out = tmp_path / "r" / "mine.html"
    result = CliRunner().invoke(app, ["report", "-w", str(ws.root), "--runs", ",".join(runs), "--out", str(out)])
    assert result.exit_code == 0, result.output
    assert out.is_file() and (out.parent / "report.json").is_file() and (out.parent / "report_metrics.csv").is_file()
    assert "report" in result.output and str(out) in result.output.replace("\n", "")
    scripted = CliRunner().invoke(
        app, ["report", "-w", str(ws.root), "--runs", ",".join(runs), "--out", str(out), "--json"]
    )
    record = json.loads(scripted.stdout)
    assert record["html"] == str(out) and len(record["evaluations"]) >= 2
    bad = CliRunner().invoke(app, ["report", "-w", str(ws.root), "--runs", "missing-run", "--out", str(out)])
    assert bad.exit_code == 2 and "not an evaluation id" in bad.output


def test_structured_runs_only_and_ablations_side_by_side(tmp_path_factory: pytest.TempPathFactory) -> None:
    from dataclasses import replace

    from paragon.evaluation import evaluate
    from paragon.training import train
    from tests.paragon.workspaces import copy_workspace, generated_source, tiny_clip_dir, tiny_model, tiny_recipe

    base = tmp_path_factory.getbasetemp()
    plain = copy_workspace(generated_source(base), tmp_path_factory.mktemp("plain-report") / "ws")
    clip = tiny_clip_dir(base)
    full = train(plain, tiny_recipe(clip, name="full", max_steps=2), progress=False)
    ablated = replace(tiny_recipe(clip, name="noparse", max_steps=2), model=tiny_model(clip, soft_parsing=False))
    no_parse = train(plain, ablated, progress=False)
    for run in (full, no_parse):
        evaluate(plain, run.run_id, repeats=2)
    paths = write_report(plain, [], tmp_path_factory.mktemp("plain-out") / "report.html")
    html = paths.html.read_text(encoding="utf-8")
    assert {ev["selection_key"] for ev in paths.data["evaluations"]} == {"template/test"}
    assert "No fine-tuned run" in html and "No QC run yet" in html and "No human split yet" in html
    (ablation,) = paths.data["ablations"]
    flags = {row["eval_id"]: row["flags"]["soft_parsing"] for row in ablation["rows"]}
    assert sorted(flags.values()) == [False, True]
    assert 'class="metrics ablation-table"' in html


def test_an_evaluation_with_inference_overrides_shows_them(
    runs: tuple[str, str], tmp_path_factory: pytest.TempPathFactory
) -> None:
    from paragon.data import DataSelection
    from paragon.evaluation import evaluate

    ws = copy_demo(tmp_path_factory.getbasetemp(), tmp_path_factory.mktemp("report-inference") / "ws")
    result = evaluate(ws, runs[0], DataSelection(split="test", limit=8), repeats=1, inference={"eval_particles": 12})
    out = tmp_path_factory.mktemp("report-inference-out") / "report.html"
    write_report(ws, [result.eval_id], out, gallery_size=1)
    html = out.read_text(encoding="utf-8")
    assert result.eval_id in html and "<small>eval_particles=12</small>" in html


def test_the_demos_verification_round_fills_the_human_row(report) -> None:
    html = report.html.read_text(encoding="utf-8")
    assert any(h["selection"] == "collected/test" for h in report.data["human_ceiling"])
    assert 'class="human-row"' in html


def test_without_verifications_the_human_row_says_it_is_empty(
    runs: tuple[str, str], tmp_path_factory: pytest.TempPathFactory
) -> None:
    ws = copy_demo(tmp_path_factory.getbasetemp(), tmp_path_factory.mktemp("no-human") / "ws")
    with ws.connect() as con:
        con.execute("DELETE FROM verifications")
    report = write_report(ws, list(runs), tmp_path_factory.mktemp("no-human-out") / "report.html", gallery_size=2)
    html = report.html.read_text(encoding="utf-8")
    assert report.data["human_ceiling"] == [] and report.data["unfollowed"] == []
    assert "No human row: no verifications" in html and 'class="human-row"' not in html


def test_the_human_ceiling_beside_the_model_and_what_people_could_not_follow(
    runs: tuple[str, str], tmp_path_factory: pytest.TempPathFactory
) -> None:
    ws = copy_demo(tmp_path_factory.getbasetemp(), tmp_path_factory.mktemp("human") / "ws")
    with ws.connect() as con:
        con.execute("DELETE FROM verifications")  # only the rows below: their figures are known
        picked = con.execute(
            "SELECT answer_id, task_id FROM collected_instructions WHERE split = 'test' ORDER BY 1 LIMIT 6"
        ).fetchall()
        con.execute("UPDATE answers SET text = ? WHERE answer_id = ?", [HOSTILE, picked[0][0]])
        for i, (answer, task) in enumerate(picked):
            for k, worker in enumerate(("SIMV1", "SIMV2"), start=1):
                followed = i >= 2  # the first two instructions: nobody could follow them
                verdict = "placed" if followed or k == 1 else "cannot_follow"
                con.execute(
                    """INSERT INTO verifications VALUES (?, ?, 'h', 'b0000beef', ?, ?, ?, false, ?, ?, ?, 1, 2, 0, 0,
                           true, ?, false, 10, 'simulated', 'simulated', 'sha', 1, TIMESTAMP '2026-01-01')""",
                    [f"{worker}-{i}-{k}", f"{worker}-{i}", k, task, answer, worker, verdict,
                     "<i>no idea</i>" if not followed else None, None if verdict != "placed" else followed],
                )  # fmt: skip
    paths = write_report(ws, list(runs), tmp_path_factory.mktemp("human-out") / "report.html", gallery_size=2)
    (ceiling,) = [h for h in paths.data["human_ceiling"] if h["selection"] == "collected/test"]
    assert ceiling["label"] == "simulated verifiers (no people)"
    overall = ceiling["groups"]["overall"]
    assert overall["n"] == 12 and overall["success"] == pytest.approx(8 / 12)
    assert overall["ci"][0] <= overall["success"] <= overall["ci"][1]
    categories = [ceiling["groups"][c] for c in ("single", "comp", "comp*") if ceiling["groups"][c]]
    assert sum(c["n"] for c in categories) == 12
    assert [u["answer_id"] for u in paths.data["unfollowed"]] == sorted(a for a, _ in picked[:2])
    (comparison,) = [c for c in paths.data["finetune_vs_not"] if c["selection"].startswith("simulated-crowd test")]
    assert comparison["groups"][0]["human"]["success"] == pytest.approx(8 / 12)
    html = paths.html.read_text(encoding="utf-8")
    assert 'class="human-row"' in html and "human ceiling: simulated verifiers (no people)" in html
    assert f'data-group="human:overall">{100 * 8 / 12:.1f}' in html
    assert "<i>no idea</i>" not in html and "&lt;i&gt;no idea&lt;/i&gt;" in html
    assert "<script>window.pwned" not in html
