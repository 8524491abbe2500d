"""make-hits: the batch folder is consistent by construction and by test, and is recorded atomically."""

from __future__ import annotations

import csv
import json
import re
import shutil
import xml.etree.ElementTree as ET
from datetime import datetime
from html.parser import HTMLParser
from pathlib import Path

import cv2
import duckdb
import numpy as np
import pytest
from typer.testing import CliRunner

from paragon_data import hits as H
from paragon_data.cli import app
from paragon_data.config import ConfigError, HitsConfig
from paragon_data.hits import batch as hits_batch
from paragon_data.mturk_format import EXTERNAL_SUBMIT_URL, HTML_QUESTION_NS
from paragon_data.programs import Program
from paragon_data.workspace import Workspace, open_workspace

runner = CliRunner()
NOW = datetime(2026, 8, 1, 12, 0, 0)
CONFIG = HitsConfig(pairs_per_hit=3, assignments=3, reward_usd=0.9, gold_fraction=0.25)
PLACEHOLDER = re.compile(r"\$\{([^}]*)\}")
URL_SAFE = re.compile(r"^[A-Za-z0-9._-]+$")


def _copy(source: Path, dest: Path) -> Workspace:
    shutil.copytree(source, dest)
    return open_workspace(dest)


@pytest.fixture(scope="module")
def ws(hits_source_workspace: Path, tmp_path_factory: pytest.TempPathFactory) -> Workspace:
    return _copy(hits_source_workspace, tmp_path_factory.mktemp("hits") / "ws")


@pytest.fixture(scope="module")
def batch(ws: Workspace) -> tuple[H.BatchSummary, dict]:
    summary = H.build_batch(ws, CONFIG, 12, now=NOW)
    return summary, H.load_manifest(summary.folder)


@pytest.fixture
def fresh(hits_source_workspace: Path, tmp_path: Path) -> Workspace:
    return _copy(hits_source_workspace, tmp_path / "ws")


def _input_rows(folder: Path) -> tuple[list[str], list[dict[str, str]]]:
    with open(folder / "input.csv", newline="", encoding="utf-8") as handle:
        reader = csv.DictReader(handle)
        return list(reader.fieldnames or []), list(reader)


class _Page(HTMLParser):
    """Visible text, attributes of inputs and images, and form fields of an HTML page."""

    def __init__(self) -> None:
        super().__init__(convert_charrefs=True)
        self.text: list[str] = []
        self.inputs: list[dict[str, str]] = []
        self.images: list[str] = []
        self.forms: list[dict[str, str]] = []
        self.tags: list[str] = []
        self._skip = 0

    def handle_starttag(self, tag: str, attrs: list) -> None:
        a = {k: (v or "") for k, v in attrs}
        self.tags.append(tag)
        if tag in ("script", "style"):
            self._skip += 1
        elif tag == "input":
            self.inputs.append(a)
            self.text.append(a.get("placeholder", ""))
        elif tag == "img":
            self.images.append(a["src"])
            self.text.append(a.get("alt", ""))
        elif tag == "form":
            self.forms.append(a)
        if "aria-label" in a:
            self.text.append(a["aria-label"])

    def handle_endtag(self, tag: str) -> None:
        if tag in ("script", "style"):
            self._skip -= 1

    def handle_data(self, data: str) -> None:
        if not self._skip:
            self.text.append(data)


def _parse(html: str) -> _Page:
    page = _Page()
    page.feed(html)
    return page


def test_layout_placeholders_equal_the_input_headers(batch) -> None:
    summary, manifest = batch
    layout = (summary.folder / "layout.html").read_text(encoding="utf-8")
    headers, rows = _input_rows(summary.folder)
    placeholders = set(PLACEHOLDER.findall(layout))
    assert headers == manifest["input_columns"] == H.input_columns(3)
    assert placeholders == set(headers) and len(headers) == len(set(headers))
    assert len(rows) == summary.n_hits == 4


def test_layout_is_a_crowd_form_with_the_contracts_fields(batch) -> None:
    summary, _ = batch
    layout = (summary.folder / "layout.html").read_text(encoding="utf-8")
    assert '<script src="https://assets.crowd.aws/crowd-html-elements.js"></script>' in layout
    assert "<crowd-form>" in layout and "</crowd-form>" in layout
    page = _parse(layout)
    fields = {i["name"]: i for i in page.inputs if "name" in i}
    expected = {"batch_id", "hit_id"} | {
        f"{f}_{k}" for k in (1, 2, 3) for f in ("task_id", "instruction", "seconds", "pasted")
    }
    assert set(fields) == expected
    for k in (1, 2, 3):
        box = fields[f"instruction_{k}"]
        assert box["type"] == "text" and "required" in box  # one line: no newlines possible
        assert int(box["minlength"]) == CONFIG.min_answer_chars and int(box["maxlength"]) == CONFIG.max_answer_chars
        assert fields[f"task_id_{k}"] == {"type": "hidden", "name": f"task_id_{k}", "value": f"${{task_id_{k}}}"}
        assert fields[f"seconds_{k}"]["type"] == fields[f"pasted_{k}"]["type"] == "hidden"
        assert fields[f"pasted_{k}"]["value"] == "false"
    assert fields["hit_id"]["value"] == "${hit_id}" and fields["batch_id"]["value"] == "${batch_id}"
    assert page.images == [f"${{{p}_{k}}}" for k in (1, 2, 3) for p in ("before", "after")]
    assert 'addEventListener("paste"' in layout and "seconds_" in layout


def test_the_worker_never_reads_before_after_or_image(batch) -> None:
    summary, manifest = batch
    for name in ("layout.html", "preview.html", manifest["files"]["questions"][0]):
        text = (summary.folder / name).read_text(encoding="utf-8")
        if name.endswith(".xml"):
            text = ET.fromstring(text.encode()).find(f"{{{HTML_QUESTION_NS}}}HTMLContent").text
        visible = " ".join(_parse(text).text)
        assert not re.search(r"\b(before|after|images?)\b", visible, re.IGNORECASE), name
        assert "table on the left" in visible and "table on the right" in visible
        assert manifest["example"]["text"] in visible


def test_example_is_stored_and_is_no_task_of_the_batch(batch, ws: Workspace) -> None:
    _, manifest = batch
    example = manifest["example"]["text"]
    assert example == H.EXAMPLE["text"] and len(example) >= CONFIG.min_answer_chars
    with ws.connect(read_only=True) as con:
        texts = {r[0] for r in con.execute("SELECT text FROM instructions").fetchall()}
    assert example not in texts


def test_every_question_xml_parses_and_carries_the_namespace(batch) -> None:
    summary, manifest = batch
    names = manifest["files"]["questions"]
    assert sorted(p.name for p in summary.folder.glob("question-*.xml")) == sorted(names)
    for hit, name in zip(manifest["hits"], names):
        assert name == f"question-{hit['hit_id']}.xml"
        root = ET.parse(summary.folder / name).getroot()
        assert root.tag == f"{{{HTML_QUESTION_NS}}}HTMLQuestion"
        assert int(root.find(f"{{{HTML_QUESTION_NS}}}FrameHeight").text) == CONFIG.frame_height
        html = root.find(f"{{{HTML_QUESTION_NS}}}HTMLContent").text
        assert html.startswith("<!DOCTYPE html>") and "crowd-form" not in html.replace('"crowd-form"', "")
        page = _parse(html)
        assert page.forms == [{"id": "hit-form", "method": "post", "action": EXTERNAL_SUBMIT_URL}]
        fields = {i["name"]: i.get("value", "") for i in page.inputs if "name" in i}
        assert "assignmentId" in fields and fields["hit_id"] == hit["hit_id"]
        assert [fields[f"task_id_{u['position']}"] for u in hit["units"]] == [u["task_id"] for u in hit["units"]]
        assert any(i.get("type") == "submit" for i in page.inputs)
        assert "${" not in html and "turkSubmitTo" in html and "ASSIGNMENT_ID_NOT_AVAILABLE" in html
        assert all((summary.folder / src).is_file() for src in page.images)


def test_every_image_a_row_names_exists_with_a_url_safe_name(batch, ws: Workspace) -> None:
    summary, manifest = batch
    _, rows = _input_rows(summary.folder)
    named = set()
    for row in rows:
        for k in (1, 2, 3):
            for phase in ("before", "after"):
                path = row[f"{phase}_{k}"]
                assert path.startswith("images/") and URL_SAFE.match(path.split("/", 1)[1])
                assert (summary.folder / path).is_file()
                named.add(path.split("/", 1)[1])
    assert named == {p.name for p in (summary.folder / "images").iterdir()}
    unit = manifest["hits"][0]["units"][0]
    shown = cv2.imread(str(summary.folder / unit["before"]))
    source = cv2.imread(str(ws.resolve(unit["source_before"])))
    assert shown.shape == source.shape and np.abs(shown.astype(int) - source.astype(int)).max() > 100


def test_the_outline_surrounds_the_box_in_yellow() -> None:
    image = np.zeros((120, 160, 3), np.uint8)
    out = H.outline_target(image, (50, 40, 70, 60), (0.0, 0.0))
    assert image.max() == 0  # the input is not changed
    yellow = (out[:, :, 2] > 200) & (out[:, :, 1] > 150) & (out[:, :, 0] < 80)
    ys, xs = np.nonzero(yellow)
    assert xs.min() < 50 and xs.max() >= 69 and ys.min() < 40 and ys.max() >= 59
    assert not yellow[45:55, 55:65].any()  # the object itself stays visible
    hidden = H.outline_target(image, None, (80.0, 60.0))
    assert hidden[60, 80].max() == 0 and hidden.max() > 200  # a ring around the projected point


def test_preview_shows_the_first_hit_offline(batch) -> None:
    summary, manifest = batch
    html = (summary.folder / "preview.html").read_text(encoding="utf-8")
    first = manifest["hits"][0]
    assert "${" not in html and first["hit_id"] in html
    page = _parse(html)
    assert page.images == [u[p] for u in first["units"] for p in ("before", "after")]
    assert all(not src.startswith(("http", "/")) and (summary.folder / src).is_file() for src in page.images)


def test_categories_are_balanced(batch, ws: Workspace) -> None:
    summary, manifest = batch
    counts = manifest["categories"]
    assert sum(counts.values()) == 12 == manifest["n_pairs"] and counts == summary.categories
    with ws.connect(read_only=True) as con:
        available = dict(
            con.execute(
                "SELECT CASE WHEN comp_star THEN 'comp*' ELSE category END || "
                "CASE WHEN ambiguous THEN '/ambiguous' ELSE '' END, count(*) FROM tasks GROUP BY 1"
            ).fetchall()
        )
    units = [u for h in manifest["hits"] for u in h["units"]]
    besides_gold = {tag: sum(u["category"] == tag and not u["gold"] for u in units) for tag in H.CATEGORIES}
    # water-filling: a category that still had tasks left ends at most one below any category
    # that received a non-gold task (gold units count toward their category first)
    for tag in H.CATEGORIES:
        if counts.get(tag, 0) < available.get(tag, 0):
            for other in H.CATEGORIES:
                if besides_gold[other]:
                    assert counts.get(tag, 0) >= counts[other] - 1, (tag, other, counts, available)
    assert len(counts) >= 5


def _candidate(tag: str, i: int, **changes) -> H.Candidate:
    values = dict(
        task_id=f"{tag}-{i:03d}",
        scene_id="s",
        category=tag,
        n_relations=1 if tag.startswith("single") else 2,
        relation_1="left",
        ambiguous=tag.endswith("ambiguous"),
        program_margin=0.01 * i,
        program="{}",
        before_path="b.jpg",
        after_path="a.jpg",
        before_box=None,
        after_box=None,
        before_uv=(0.0, 0.0),
        after_uv=(0.0, 0.0),
    )
    return H.Candidate(**{**values, **changes})


def test_choose_tasks_water_fills_the_categories() -> None:
    sizes = {"single": 20, "single/ambiguous": 20, "comp": 20, "comp/ambiguous": 2, "comp*": 9, "comp*/ambiguous": 0}
    pool = [_candidate(tag, i) for tag, n in sizes.items() for i in range(n)]
    gold, others = H.choose_tasks(pool, 30, 4, np.random.default_rng(0))
    assert len(gold) == 4 and len(others) == 26 and len({c.task_id for c in gold + others}) == 30
    assert all(c.gold_eligible and c.category == "single" for c in gold)
    assert [c.program_margin for c in gold] == sorted(
        (c.program_margin for c in pool if c.gold_eligible), reverse=True
    )[:4]
    counts = {tag: sum(c.category == tag for c in gold + others) for tag in sizes}
    assert counts == {
        "single": 7,
        "single/ambiguous": 7,
        "comp": 7,
        "comp/ambiguous": 2,
        "comp*": 7,
        "comp*/ambiguous": 0,
    }
    with pytest.raises(H.HitsError, match="only 71 task"):
        H.choose_tasks(pool, 72, 0, np.random.default_rng(0))


def test_gold_units_are_easy_marked_and_spread(batch, ws: Workspace) -> None:
    summary, manifest = batch
    gold = [(h["hit_id"], u) for h in manifest["hits"] for u in h["units"] if u["gold"]]
    assert len(gold) == summary.n_gold == manifest["n_gold"] == round(0.25 * 12) == 3
    assert max(sum(u["gold"] for u in h["units"]) for h in manifest["hits"]) == 1  # dealt one per HIT
    with ws.connect(read_only=True) as con:
        for _, unit in gold:
            program, category, ambiguous = con.execute(
                "SELECT program, category, ambiguous FROM tasks WHERE task_id = ?", [unit["task_id"]]
            ).fetchone()
            clause = Program.from_json(program).clauses[0]
            assert category == "single" and not ambiguous and clause.relation in H.GOLD_RELATIONS
            check = unit["gold_check"]
            assert check["relation"] == clause.relation and check["reference"]["obj_index"] == clause.refs[0]
            assert check["target"]["kind"] in check["target"]["words"]
        marked = con.execute(
            "SELECT task_id FROM hit_units WHERE batch_id = ? AND gold ORDER BY task_id", [summary.batch_id]
        ).fetchall()
    assert [r[0] for r in marked] == sorted(u["task_id"] for _, u in gold)
    assert all("gold_check" not in u for h in manifest["hits"] for u in h["units"] if not u["gold"])


def test_the_batch_is_recorded_in_the_database(batch, ws: Workspace) -> None:
    summary, manifest = batch
    assert re.fullmatch(r"b[0-9a-f]{8}", summary.batch_id)
    assert summary.folder == ws.root / "hits" / summary.batch_id
    with ws.connect(read_only=True) as con:
        row = con.execute(
            "SELECT folder, pairs_per_hit, assignments, reward_usd, n_hits, n_pairs, seed, created_at, settings "
            "FROM hit_batches WHERE batch_id = ?",
            [summary.batch_id],
        ).fetchone()
        hits = con.execute(
            "SELECT hit_id, hit_index FROM hits WHERE batch_id = ? ORDER BY hit_index", [summary.batch_id]
        ).fetchall()
        units = con.execute(
            "SELECT hit_id, position, task_id, before_image, after_image FROM hit_units WHERE batch_id = ? "
            "ORDER BY hit_id, position",
            [summary.batch_id],
        ).fetchall()
    assert row[:7] == (f"hits/{summary.batch_id}", 3, 3, 0.9, 4, 12, 0) and row[7] == NOW
    assert json.loads(row[8])["gold_fraction"] == 0.25
    assert hits == [(f"{summary.batch_id}-h{i:04d}", i) for i in range(1, 5)]
    expected = [
        (h["hit_id"], u["position"], u["task_id"], u["before"], u["after"])
        for h in manifest["hits"]
        for u in h["units"]
    ]
    assert units == expected
    assert manifest["workspace"] == "../.." and H.batch_workspace(summary.folder, manifest) == ws.root
    assert manifest["created_at"] == "2026-08-01T12:00:00Z"


def test_a_moved_workspace_keeps_its_batches(fresh: Workspace, tmp_path: Path) -> None:
    summary = H.build_batch(fresh, CONFIG, 3, now=NOW)
    moved = tmp_path / "elsewhere" / "ws"
    moved.parent.mkdir()
    shutil.move(fresh.root, moved)
    batch = moved / "hits" / summary.batch_id
    result = CliRunner().invoke(app, ["simulate-workers", str(batch), "--workers", "3", "--seed", "1"])
    assert result.exit_code == 0, result.output
    assert (batch / "results.csv").is_file()


def test_a_second_batch_takes_other_tasks(batch, ws: Workspace) -> None:
    first, _ = batch
    second = H.build_batch(ws, CONFIG, 6, now=NOW)
    assert second.batch_id != first.batch_id
    with ws.connect(read_only=True) as con:
        twice = con.execute("SELECT task_id FROM hit_units GROUP BY task_id HAVING count(*) > 1").fetchall()
        batches = con.execute("SELECT count(DISTINCT batch_id) FROM hit_units").fetchone()[0]
    assert twice == [] and batches == 2


def test_cost_estimate_fees_hourly_pay_and_warning() -> None:
    cost = H.cost_estimate(HitsConfig(pairs_per_hit=5, assignments=3, reward_usd=0.5, seconds_per_pair=60), 10)
    assert cost["rewards_total"] == 15.0 and cost["fee_rate"] == 0.2 and cost["fees_total"] == 3.0
    assert cost["total"] == 18.0 and cost["hourly_pay_usd"] == 6.0 and cost["reward_for_fair_pay"] == 1.38
    assert "16.54" in cost["warning"] and "$1.38" in cost["warning"] and "10 or more" in cost["fee_rule"]
    many = H.cost_estimate(HitsConfig(pairs_per_hit=5, assignments=10, reward_usd=1.5, seconds_per_pair=60), 2)
    assert many["fee_rate"] == 0.4 and many["fee_per_assignment"] == 0.6 and many["total"] == 42.0
    assert many["warning"] is None
    tiny = H.cost_estimate(HitsConfig(pairs_per_hit=1, assignments=1, reward_usd=0.02, seconds_per_pair=5), 1)
    assert tiny["fee_per_assignment"] == 0.01  # the minimum fee


def test_image_base_url_goes_into_input_csv_and_the_xml(fresh: Workspace, tmp_path: Path) -> None:
    config = HitsConfig(pairs_per_hit=2, assignments=1, image_base_url="https://cdn.example.org/b1/images/")
    summary = H.build_batch(fresh, config, 4, out=tmp_path / "batch", now=NOW)
    _, rows = _input_rows(summary.folder)
    assert all(row["before_1"].startswith("https://cdn.example.org/b1/images/") for row in rows)
    name = rows[0]["after_2"].rsplit("/", 1)[1]
    assert (summary.folder / "images" / name).is_file()
    xml = (summary.folder / f"question-{rows[0]['hit_id']}.xml").read_text(encoding="utf-8")
    assert rows[0]["after_2"] in xml
    preview = _parse((summary.folder / "preview.html").read_text(encoding="utf-8"))
    assert all(src.startswith("images/") for src in preview.images)
    with fresh.connect(read_only=True) as con:
        folder = con.execute("SELECT folder FROM hit_batches").fetchone()[0]
    assert folder == str((tmp_path / "batch").resolve())  # outside the workspace: absolute


def test_values_put_into_html_are_escaped(batch) -> None:
    _, manifest = batch
    evil = '"><script>alert(1)</script>'
    manifest = {**manifest, "settings": {**manifest["settings"], "title": evil}, "example": {"text": evil, "bad": []}}
    html = H.render_form_page(manifest, manifest["hits"][0]["hit_id"], action=evil, hidden={"token": evil})
    assert "<script>alert(1)</script>" not in html and "&lt;script&gt;alert(1)&lt;/script&gt;" in html
    assert 'value="&#34;&gt;&lt;script&gt;' in html
    page = _parse(html)
    assert page.forms[0]["action"] == evil and {"name": "token", "type": "hidden", "value": evil} in page.inputs


def test_render_form_page_for_another_server(batch) -> None:
    _, manifest = batch
    hit = manifest["hits"][1]
    html = H.render_form_page(
        manifest,
        hit,
        action="/a/token/submit",
        hidden={"lease": "x1"},
        image_url=lambda unit, phase: f"/a/token/images/{unit[phase].split('/')[-1]}",
        submit_label="Send",
    )
    page = _parse(html)
    assert page.forms[0]["action"] == "/a/token/submit"
    assert all(src.startswith("/a/token/images/") for src in page.images) and len(page.images) == 6
    names = {i.get("name") for i in page.inputs}
    assert "assignmentId" not in names and "lease" in names and {"seconds_1", "pasted_3", "hit_id"} <= names
    assert {"type": "submit", "id": "submit-button", "value": "Send"} in page.inputs


def test_a_failure_while_writing_leaves_no_folder_and_no_rows(fresh: Workspace, monkeypatch) -> None:
    calls = {"n": 0}
    real = hits_batch.write_outlined

    def flaky(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 5:
            raise OSError("disk full")
        return real(*args, **kwargs)

    monkeypatch.setattr(hits_batch, "write_outlined", flaky)
    with pytest.raises(OSError, match="disk full"):
        H.build_batch(fresh, CONFIG, 6, now=NOW)
    _assert_nothing_left(fresh)


def test_a_failure_at_commit_removes_the_moved_folder(fresh: Workspace, monkeypatch) -> None:
    real_rename = hits_batch.os.rename

    def rename_then_fail(src, dst):
        real_rename(src, dst)
        raise RuntimeError("power cut")

    monkeypatch.setattr(hits_batch.os, "rename", rename_then_fail)
    with pytest.raises(RuntimeError, match="power cut"):
        H.build_batch(fresh, CONFIG, 6, now=NOW)
    _assert_nothing_left(fresh)
    monkeypatch.undo()
    again = H.build_batch(fresh, CONFIG, 6, now=NOW)  # and the same batch can then be made
    assert again.folder.is_dir()


def _assert_nothing_left(ws: Workspace) -> None:
    assert list((ws.root / "hits").iterdir()) == []
    with ws.connect(read_only=True) as con:
        for table in ("hit_batches", "hits", "hit_units"):
            assert con.execute(f"SELECT count(*) FROM {table}").fetchone()[0] == 0


def test_clear_errors(fresh: Workspace, tmp_path: Path) -> None:
    with pytest.raises(H.HitsError, match="not in a batch yet"):
        H.build_batch(fresh, CONFIG, 300)
    with pytest.raises(H.HitsError, match="not a multiple of --pairs-per-hit 3"):
        H.build_batch(fresh, CONFIG, 7)
    (tmp_path / "taken").mkdir()
    with pytest.raises(H.HitsError, match="already exists"):
        H.build_batch(fresh, CONFIG, 3, out=tmp_path / "taken")
    for bad in (dict(pairs_per_hit=0), dict(assignments=0), dict(reward_usd=0.0), dict(reward_usd=0.125)):
        with pytest.raises(ConfigError):
            HitsConfig(**bad)
    _assert_nothing_left(fresh)


def test_cli_make_hits_prints_the_cost_and_warns_under_the_fair_rate(fresh: Workspace, tmp_path: Path) -> None:
    out = tmp_path / "cli-batch"
    args = ["make-hits", "-w", str(fresh.root), "--tasks", "6", "--pairs-per-hit", "3", "--assignments", "2"]
    result = runner.invoke(app, [*args, "--reward", "0.25", "--gold-fraction", "0", "--seed", "4", "--out", str(out)])
    assert result.exit_code == 0, result.output
    text = " ".join(result.output.split())
    assert "2 HITs x 3 pairs" in text and "$1.00 + MTurk fees $0.20 (20%) = $1.20" in text
    assert "warning:" in text and "16.54" in text and (out / "batch.json").is_file()
    assert json.loads((out / "batch.json").read_text())["n_gold"] == 0
    scripted = runner.invoke(app, [*args, "--seed", "5", "--out", str(tmp_path / "json-batch"), "--json"])
    assert scripted.exit_code == 0, scripted.output
    record = json.loads(scripted.stdout)
    assert record["n_hits"] == 2 and record["folder"] == str(tmp_path / "json-batch") and record["cost"]["total"] > 0
    for bad, message in (
        (["--tasks", "5"], "not a multiple"),
        (["--tasks", "3", "--reward", "0"], "--reward=0"),
        (["--tasks", "3", "--pairs-per-hit", "0"], "--pairs-per-hit"),
        (["--tasks", "3", "--assignments", "0"], "--assignments"),
        (["--tasks", "3", "--out", str(out)], "already exists"),
        (["--tasks", "999"], "not in a batch yet"),
    ):
        result = runner.invoke(app, ["make-hits", "-w", str(fresh.root), *_merge(bad)])
        assert result.exit_code == 2, (bad, result.output)
        assert message in " ".join(result.output.split()), (bad, result.output)


def test_cli_make_hits_can_draw_from_one_structured_split(fresh: Workspace, tmp_path: Path) -> None:
    with fresh.connect(read_only=True) as con:
        n_train = con.execute("SELECT count(*) FROM tasks WHERE split = 'train'").fetchone()[0]
    n = n_train - n_train % 3
    args = ["make-hits", "-w", str(fresh.root), "--pairs-per-hit", "3", "--assignments", "1", "--split", "train"]
    result = runner.invoke(app, [*args, "--tasks", str(n), "--out", str(tmp_path / "train-batch")])
    assert result.exit_code == 0, result.output
    with fresh.connect(read_only=True) as con:
        splits = con.execute("SELECT DISTINCT t.split FROM hit_units u JOIN tasks t USING (task_id)").fetchall()
    assert splits == [("train",)]
    again = runner.invoke(app, [*args, "--tasks", "3", "--out", str(tmp_path / "more")])
    assert again.exit_code == 2 and "not in a batch yet" in " ".join(again.output.split())
    bad = runner.invoke(app, [*args[:-1], "validation", "--tasks", "3"])
    assert bad.exit_code == 2 and "expected train, test or all" in bad.output


def _merge(extra: list[str]) -> list[str]:
    """Default flags with ``extra`` taking precedence (Typer keeps the last of a repeated option)."""
    return ["--pairs-per-hit", "3", *extra]


def test_database_file_opens_with_any_duckdb_client(batch, ws: Workspace) -> None:
    con = duckdb.connect(str(ws.db_path), read_only=True)
    try:
        assert con.execute("SELECT count(*) FROM hit_units WHERE gold").fetchone()[0] >= 3
    finally:
        con.close()
