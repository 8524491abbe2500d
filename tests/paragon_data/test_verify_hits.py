"""Verify batches (``make-hits --kind verify``): which instructions, dealt how, recorded and
written all or nothing, with the pages, files and errors the contract fixes."""

from __future__ import annotations

import csv
import json
import re
import xml.etree.ElementTree as ET
from datetime import datetime
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from paragon_data import verify_hits as V
from paragon_data.cli import app
from paragon_data.config import HitsConfig, VerifyConfig
from paragon_data.hits import HitsError
from paragon_data.mturk_format import EXTERNAL_SUBMIT_URL
from paragon_data.storage import ImageStore
from paragon_data.workspace import Workspace, open_workspace

from .verify_helpers import copy_workspace, parse_page

NOW = datetime(2026, 5, 1, 12, 0, 0)
HITS = HitsConfig()
VERIFY = VerifyConfig()


@pytest.fixture
def fresh(collected_workspace: Path, tmp_path: Path) -> Workspace:
    return open_workspace(copy_workspace(collected_workspace, tmp_path / "ws"))


@pytest.fixture(scope="module")
def made(collected_workspace: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Workspace, V.VerifySummary]:
    ws = open_workspace(copy_workspace(collected_workspace, tmp_path_factory.mktemp("verify") / "ws"))
    return ws, V.build_verify_batch(ws, HITS, VERIFY, now=NOW)


def _manifest(summary: V.VerifySummary) -> dict:
    return json.loads((summary.folder / "batch.json").read_text(encoding="utf-8"))


def _collected(ws: Workspace) -> dict[str, tuple[str, str, str]]:
    """answer_id -> (task_id, text, worker_id) of every answer QC approved or sent to review."""
    with ws.connect(read_only=True) as con:
        rows = con.execute(
            "SELECT a.answer_id, a.task_id, a.text, a.worker_id FROM answers a JOIN qc_answer_decisions d "
            "USING (answer_id) WHERE d.decision IN ('approve', 'review') AND trim(coalesce(a.text, '')) != ''"
        ).fetchall()
    return {r[0]: (r[1], r[2], r[3]) for r in rows}


def test_every_collected_instruction_is_dealt_once_and_only_those(made) -> None:
    ws, summary = made
    manifest = _manifest(summary)
    collected = _collected(ws)
    with ws.connect(read_only=True) as con:
        rejected = {
            r[0] for r in con.execute("SELECT answer_id FROM qc_answer_decisions WHERE decision = 'reject'").fetchall()
        }
    units = [u for h in manifest["hits"] for u in h["units"]]
    shown = [u["answer_id"] for u in units if not u["gold"]]
    assert rejected and len(collected) >= 10  # the crowd wrote both kinds
    assert len(shown) == len(set(shown)) and not set(shown) & rejected
    assert set(shown) == set(collected)  # all of them: none is left for later here
    assert summary.left_for_later == 0 and summary.n_instructions == len(collected)
    for u in units:
        if not u["gold"]:
            task_id, text, worker = collected[u["answer_id"]]
            assert (u["task_id"], u["text"], u["author_worker_id"]) == (task_id, text, worker)
    assert manifest["kind"] == "verify" and manifest["source_batches"] == [summary.source_batches[0]]
    assert all(len(h["units"]) == VERIFY.units_per_hit for h in manifest["hits"])
    assert manifest["n_units"] == len(units) == summary.n_hits * VERIFY.units_per_hit


def test_no_hit_holds_two_units_of_one_task(made) -> None:
    _, summary = made
    for hit in _manifest(summary)["hits"]:
        tasks = [u["task_id"] for u in hit["units"]]
        assert len(tasks) == len(set(tasks)), hit["hit_id"]
        assert [u["position"] for u in hit["units"]] == list(range(1, len(tasks) + 1))


def test_deal_units_keeps_tasks_apart_even_when_tasks_have_many_instructions() -> None:
    def unit(task: int, i: int | None) -> V.VerifyUnit:
        answer = None if i is None else f"A{task}-{i}"
        return V.VerifyUnit(f"t{task}", "single", "put it there", answer, "W1", "b1", "x.jpg", (64, 48))

    rng = np.random.default_rng(3)
    for _ in range(20):
        n_tasks = int(rng.integers(1, 8))
        instructions = [unit(t, i) for t in range(n_tasks) for i in range(int(rng.integers(1, 6)))]
        gold = [unit(100 + g, None) for g in range(12)]
        hits, left = V.deal_batch(instructions, gold, 3, 0.2, [int(rng.integers(1000))])
        assert all(len(h) == 3 and len({u.task_id for u in h}) == 3 for h in hits)
        dealt = [u for h in hits for u in h if not u.gold]
        assert sorted(u.answer_id for u in dealt + left) == sorted(u.answer_id for u in instructions)


def test_every_hit_has_v_assignments_in_the_manifest_and_the_database(made) -> None:
    ws, summary = made
    manifest = _manifest(summary)
    assert manifest["settings"]["assignments"] == manifest["settings"]["verifiers"] == VERIFY.verifiers == 2
    assert manifest["settings"]["units_per_hit"] == manifest["settings"]["pairs_per_hit"] == 5
    with ws.connect(read_only=True) as con:
        kind, assignments, per_hit, n_hits, n_units = con.execute(
            "SELECT kind, assignments, pairs_per_hit, n_hits, n_pairs FROM hit_batches WHERE batch_id = ?",
            [summary.batch_id],
        ).fetchone()
        rows = con.execute(
            "SELECT hit_id, position, task_id, answer_id, gold, text, author_worker_id, before_image "
            "FROM verify_units WHERE batch_id = ? ORDER BY hit_id, position",
            [summary.batch_id],
        ).fetchall()
        hits = con.execute("SELECT count(*) FROM hits WHERE batch_id = ?", [summary.batch_id]).fetchone()[0]
        write_units = con.execute("SELECT count(*) FROM hit_units WHERE batch_id = ?", [summary.batch_id]).fetchone()
    assert (kind, assignments, per_hit, n_hits, n_units) == ("verify", 2, 5, summary.n_hits, summary.n_units)
    assert hits == summary.n_hits and write_units[0] == 0
    expected = [
        (h["hit_id"], u["position"], u["task_id"], u["answer_id"], u["gold"], u["text"], u["author_worker_id"],
         u["before"])
        for h in manifest["hits"]
        for u in h["units"]
    ]  # fmt: skip
    assert rows == expected


def test_author_hashes_name_exactly_the_authors_of_each_hit(made) -> None:
    _, summary = made
    for hit in _manifest(summary)["hits"]:
        authors = {u["author_worker_id"] for u in hit["units"] if not u["gold"]}
        assert hit["author_hashes"] == sorted(V.author_hash(summary.batch_id, a) for a in authors)
        assert all(re.fullmatch(r"[0-9a-f]{64}", h) for h in hit["author_hashes"])


def test_author_hash_is_sha256_of_batch_and_worker() -> None:
    import hashlib

    assert V.author_hash("b1234abcd", "W1") == hashlib.sha256(b"b1234abcd:W1").hexdigest()


def test_gold_units_show_the_tasks_templated_instruction(made) -> None:
    ws, summary = made
    manifest = _manifest(summary)
    gold = [u for h in manifest["hits"] for u in h["units"] if u["gold"]]
    verified_tasks = {u["task_id"] for h in manifest["hits"] for u in h["units"] if not u["gold"]}
    assert summary.n_gold == len(gold) >= 1 and manifest["n_gold"] == len(gold)
    with ws.connect(read_only=True) as con:
        templates = dict(con.execute("SELECT task_id, text FROM instructions WHERE source = 'template'").fetchall())
    for u in gold:
        assert u["answer_id"] is None and u["author_worker_id"] is None
        assert u["text"] == templates[u["task_id"]] and u["task_id"] not in verified_tasks
    per_hit = [sum(u["gold"] for u in h["units"]) for h in manifest["hits"]]
    assert max(per_hit) - min(per_hit) <= 1  # spread evenly


def test_before_images_are_plain_copies_in_native_size(made) -> None:
    ws, summary = made
    import cv2

    for hit in _manifest(summary)["hits"]:
        for u in hit["units"]:
            copy = summary.folder / u["before"]
            assert copy.read_bytes() == ws.resolve(u["source_before"]).read_bytes()  # no outline drawn
            height, width = cv2.imread(str(copy)).shape[:2]
            assert u["image_size"] == [width, height]
            assert re.fullmatch(r"images/[A-Za-z0-9._-]+", u["before"])


def _input_rows(folder: Path) -> tuple[list[str], list[dict[str, str]]]:
    with (folder / "input.csv").open(newline="", encoding="utf-8") as handle:
        reader = csv.DictReader(handle)
        return list(reader.fieldnames or []), list(reader)


def test_layout_placeholders_equal_input_headers_and_the_form_has_the_contracts_fields(made) -> None:
    _, summary = made
    layout = (summary.folder / "layout.html").read_text(encoding="utf-8")
    columns, rows = _input_rows(summary.folder)
    assert sorted(set(re.findall(r"\$\{([A-Za-z0-9_]+)\}", layout))) == sorted(columns)
    assert columns[:3] == ["batch_id", "hit_id", "author_hashes"] and len(rows) == summary.n_hits
    assert "<crowd-form>" in layout and "crowd-html-elements.js" in layout
    names = {i.get("name") for i in parse_page(layout).inputs}
    for k in range(1, 6):
        assert {f"click_x_{k}", f"click_y_{k}", f"verdict_{k}", f"reason_{k}", f"seconds_{k}"} <= names
    assert {"batch_id", "hit_id"} <= names
    assert not {n for n in names if n and n.startswith(("instruction_", "pasted_", "after_"))}


def test_question_xml_is_an_htmlquestion_posting_to_external_submit(made) -> None:
    _, summary = made
    manifest = _manifest(summary)
    for hit, name in zip(manifest["hits"], manifest["files"]["questions"]):
        root = ET.fromstring((summary.folder / name).read_text(encoding="utf-8"))
        html = root.find("{*}HTMLContent").text
        page = parse_page(html)
        assert f'action="{EXTERNAL_SUBMIT_URL}"' in html and "workerId" in html and "crypto.subtle" in html
        assert {"assignmentId", "batch_id", "hit_id", "verdict_1"} <= {i.get("name") for i in page.inputs}
        assert page.requests == [u["text"] for u in hit["units"]]
        assert hit["hit_id"] in html and " ".join(hit["author_hashes"]) in html


def test_preview_shows_the_first_hit_offline(made) -> None:
    _, summary = made
    hit = _manifest(summary)["hits"][0]
    page = parse_page((summary.folder / "preview.html").read_text(encoding="utf-8"))
    assert page.images == [u["before"] for u in hit["units"]]
    assert all((summary.folder / src).is_file() for src in page.images)
    assert page.requests == [u["text"] for u in hit["units"]]


HOSTILE = "=HYPERLINK(\"x\") <script>alert(1)</script> ${hit_id} & 'quote' {curly} `tick`"


def test_layout_text_is_inert_for_html_mturk_substitution_and_spreadsheets() -> None:
    text = V.layout_text(HOSTILE)
    assert not re.search(r"[<>\"'${}`]", text) and not text.startswith(("=", "+", "-", "@"))
    page = parse_page(f'<p class="pg-request">{text}</p>')
    assert page.requests == [HOSTILE]  # the browser shows exactly what was written
    assert V.layout_text("put the mug left") == "put the mug left"
    tabbed = "-1 \t+tab"
    assert parse_page(f'<p class="pg-request">{V.layout_text(tabbed)}</p>').requests == [tabbed]


def test_worker_text_is_escaped_in_every_page_and_inert_in_input_csv(fresh: Workspace, tmp_path: Path) -> None:
    with fresh.connect() as con:
        target = con.execute(
            "SELECT a.answer_id FROM answers a JOIN qc_answer_decisions d USING (answer_id) "
            "WHERE d.decision = 'approve' ORDER BY a.answer_id LIMIT 1"
        ).fetchone()[0]
        con.execute("UPDATE answers SET text = ? WHERE answer_id = ?", [HOSTILE, target])
    summary = V.build_verify_batch(fresh, HITS, VERIFY, out=tmp_path / "v", now=NOW)
    manifest = _manifest(summary)
    (hit,) = [h for h in manifest["hits"] if any(u["answer_id"] == target for u in h["units"])]
    (unit,) = [u for u in hit["units"] if u["answer_id"] == target]
    _, rows = _input_rows(summary.folder)
    cell = next(r for r in rows if r["hit_id"] == hit["hit_id"])[f"text_{unit['position']}"]
    assert cell == V.layout_text(HOSTILE) and "${" not in cell and not cell.startswith("=")
    layout = (summary.folder / "layout.html").read_text(encoding="utf-8")
    filled = re.sub(
        r"\$\{([A-Za-z0-9_]+)\}", lambda m: next(r for r in rows if r["hit_id"] == hit["hit_id"])[m[1]], layout
    )
    assert parse_page(filled).requests[unit["position"] - 1] == HOSTILE  # MTurk's substitution, then the browser
    question = (summary.folder / f"question-{hit['hit_id']}.xml").read_text(encoding="utf-8")
    html = ET.fromstring(question).find("{*}HTMLContent").text
    assert "<script>alert(1)</script>" not in html and parse_page(html).requests[unit["position"] - 1] == HOSTILE
    assert parse_page(html).scripts == 2  # the page's own scripts only


def test_from_batch_restricts_the_instructions(fresh: Workspace, tmp_path: Path) -> None:
    with fresh.connect() as con:
        (write_batch,) = con.execute("SELECT batch_id FROM hit_batches WHERE kind = 'write'").fetchone()
    summary = V.build_verify_batch(fresh, HITS, VERIFY, from_batches=[write_batch], out=tmp_path / "v", now=NOW)
    assert summary.source_batches == [write_batch]
    with pytest.raises(HitsError, match=r"--from-batch b00000000: no such batch .*write batches: " + write_batch):
        V.build_verify_batch(fresh, HITS, VERIFY, from_batches=["b00000000"], out=tmp_path / "v2")
    with pytest.raises(HitsError, match="a verify batch; name write batches"):
        V.build_verify_batch(fresh, HITS, VERIFY, from_batches=[summary.batch_id], out=tmp_path / "v3")
    assert not (tmp_path / "v2").exists() and not (tmp_path / "v3").exists()


def test_instructions_verified_enough_are_skipped(fresh: Workspace, tmp_path: Path) -> None:
    first = V.build_verify_batch(fresh, HITS, VERIFY, out=tmp_path / "v1", now=NOW)
    with pytest.raises(HitsError, match=r"already given to 2 verifier\(s\) by earlier verify batches"):
        V.build_verify_batch(fresh, HITS, VERIFY, out=tmp_path / "v2", now=NOW)
    more = V.build_verify_batch(fresh, HITS, VerifyConfig(verifiers=3), out=tmp_path / "v3", now=NOW)
    assert more.n_instructions == first.n_instructions and more.batch_id != first.batch_id


def test_no_collected_instructions_is_a_clear_error(hits_source_workspace: Path, tmp_path: Path) -> None:
    ws = open_workspace(copy_workspace(hits_source_workspace, tmp_path / "bare"))
    with pytest.raises(HitsError, match="no collected instructions in this workspace: .*ingest.*qc"):
        V.build_verify_batch(ws, HITS, VERIFY, out=tmp_path / "v")
    assert not (tmp_path / "v").exists()


def test_too_few_instructions_for_one_hit_is_a_clear_error(fresh: Workspace, tmp_path: Path) -> None:
    with fresh.connect() as con:
        kept = [
            r[0] for r in con.execute("SELECT answer_id FROM qc_answer_decisions ORDER BY answer_id LIMIT 3").fetchall()
        ]
        con.execute("UPDATE qc_answer_decisions SET decision = 'reject'")
        con.execute("UPDATE qc_answer_decisions SET decision = 'review' WHERE answer_id IN (SELECT unnest(?))", [kept])
    with pytest.raises(HitsError, match=r"only 3 collected instruction\(s\) .*fewer than one HIT of --units-per-hit 5"):
        V.build_verify_batch(fresh, HitsConfig(gold_fraction=0.0), VERIFY, out=tmp_path / "v")
    assert V.build_verify_batch(fresh, HITS, VERIFY, out=tmp_path / "v").n_gold == 2  # gold fills the HIT


def test_without_gold_leftover_instructions_wait_for_the_next_batch(fresh: Workspace, tmp_path: Path) -> None:
    n = len(_collected(fresh))
    summary = V.build_verify_batch(
        fresh, HitsConfig(gold_fraction=0.0), VerifyConfig(units_per_hit=4), out=tmp_path / "v"
    )
    assert summary.n_gold == 0 and summary.n_instructions == (n // 4) * 4 and summary.left_for_later == n % 4
    assert any("wait for the next verify batch" in w for w in summary.warnings) == bool(n % 4)


def _assert_nothing_recorded(ws: Workspace, folder: Path) -> None:
    assert not folder.exists() and not [p for p in folder.parent.iterdir() if p.name.startswith(f".{folder.name}.")]
    with ws.connect(read_only=True) as con:
        assert con.execute("SELECT count(*) FROM hit_batches WHERE kind = 'verify'").fetchone()[0] == 0
        assert con.execute("SELECT count(*) FROM verify_units").fetchone()[0] == 0
        assert con.execute("SELECT count(*) FROM hits").fetchone()[0] == 4  # the write batch's only


def test_a_failure_while_writing_leaves_no_folder_and_no_rows(fresh: Workspace, tmp_path: Path, monkeypatch) -> None:
    calls = {"n": 0}
    real = ImageStore.read

    def flaky(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 4:
            raise OSError("disk full")
        return real(*args, **kwargs)

    monkeypatch.setattr(ImageStore, "read", flaky)
    with pytest.raises(OSError, match="disk full"):
        V.build_verify_batch(fresh, HITS, VERIFY, out=tmp_path / "v", now=NOW)
    _assert_nothing_recorded(fresh, tmp_path / "v")


def test_a_failure_at_commit_removes_the_moved_folder(fresh: Workspace, tmp_path: Path, monkeypatch) -> None:
    from paragon_data.hits import batch as hits_batch

    real_rename = hits_batch.os.rename

    def rename_then_fail(src, dst):
        real_rename(src, dst)
        raise RuntimeError("power cut")

    monkeypatch.setattr(hits_batch.os, "rename", rename_then_fail)
    with pytest.raises(RuntimeError, match="power cut"):
        V.build_verify_batch(fresh, HITS, VERIFY, out=tmp_path / "v", now=NOW)
    _assert_nothing_recorded(fresh, tmp_path / "v")
    monkeypatch.undo()
    again = V.build_verify_batch(fresh, HITS, VERIFY, out=tmp_path / "v", now=NOW)  # re-running is safe
    assert again.folder.is_dir()


def test_the_same_choice_gives_the_same_batch(collected_workspace: Path, tmp_path: Path) -> None:
    folders = []
    for name in ("a", "b"):
        ws = open_workspace(copy_workspace(collected_workspace, tmp_path / name))
        folders.append(V.build_verify_batch(ws, HITS, VERIFY, now=NOW).folder)
    for path in sorted(p.relative_to(folders[0]) for p in folders[0].rglob("*") if p.is_file()):
        first, second = (folders[0] / path).read_bytes(), (folders[1] / path).read_bytes()
        if path.name == "batch.json":
            first, second = (json.loads(x) for x in (first, second))
            for m in (first, second):
                m.pop("workspace_at")
        assert first == second, path


def test_cost_uses_seconds_per_unit_and_warns_under_the_fair_rate(made) -> None:
    _, summary = made
    cost = summary.cost
    assert cost["seconds_per_unit"] == 20.0 and cost["seconds_per_assignment"] == 100.0
    assert cost["assignments"] == summary.n_hits * 2 and cost["hourly_pay_usd"] == 18.0 and cost["warning"] is None
    low = V.pay_estimate(
        reward_usd=0.2, assignments=2, units_per_hit=5, seconds_per_unit=20.0, fair_hourly_usd=16.54, n_hits=1,
        unit="unit",
    )  # fmt: skip
    assert "5 unit(s) at 20 s per unit pays $7.20/h" in low["warning"] and low["reward_for_fair_pay"] == 0.46


def test_cli_make_hits_kind_verify(fresh: Workspace, tmp_path: Path) -> None:
    runner = CliRunner()
    out = tmp_path / "cli"
    result = runner.invoke(
        app, ["make-hits", "-w", str(fresh.root), "--kind", "verify", "--verifiers", "3", "--reward", "0.2",
              "--out", str(out)],
        terminal_width=400,
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    assert re.search(
        r"verify batch b[0-9a-f]{8}: \d+ HITs x 5 units \(\d+ instructions, \d+ gold\), 3 verifiers", result.output
    )
    assert "pay: $7.20/h at 20 s per unit (fair: $16.54/h)" in result.output
    assert "a reward of at least $0.46 per assignment would meet it" in result.output
    assert json.loads((out / "batch.json").read_text())["settings"]["assignments"] == 3
    for args, message in [
        (["--tasks", "5"], "--tasks: not an option of verify batches"),
        (["--units-per-hit", "0"], "--units-per-hit=0: expected 1..20"),
        (["--from-batch", "bffffffff"], "--from-batch bffffffff: no such batch"),
    ]:
        bad = runner.invoke(app, ["make-hits", "-w", str(fresh.root), "--kind", "verify", *args], terminal_width=400)
        assert bad.exit_code == 2 and message in bad.output and "Traceback" not in bad.output, bad.output
    write = runner.invoke(app, ["make-hits", "-w", str(fresh.root), "--tasks", "3", "--verifiers", "2"])
    assert write.exit_code == 2 and "--verifiers: not an option of write batches" in write.output
