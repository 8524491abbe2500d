"""``serve`` runs a verify batch like a write batch: its HIT page shows the instructions and the
plain pictures, a submission is checked against the verification contract's fields, stored and
exported in MTurk's results shape, and a HIT never goes to a worker who wrote one of its
instructions."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
from starlette.testclient import TestClient

from paragon_data import mturk_format as mt
from paragon_data.config import HitsConfig, VerifyConfig
from paragon_data.serve.app import ServeSettings, create_app
from paragon_data.serve.export import export_results
from paragon_data.serve.links import prepare_links
from paragon_data.verify_hits import build_verify_batch
from paragon_data.workspace import open_workspace
from tests.paragon_data.verify_helpers import copy_workspace, parse_page

JSON = {"accept": "application/json"}
AUTHOR = "ANN0001"  # a serve annotator id given to one writer of the collected instructions


@pytest.fixture(scope="module")
def verify_batch(collected_workspace: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A verify batch (5 units per HIT, 2 verifiers) in which one writer's worker id is ANN0001."""
    ws = open_workspace(copy_workspace(collected_workspace, tmp_path_factory.mktemp("verify-serve") / "ws"))
    with ws.connect() as con:
        (writer,) = con.execute(
            "SELECT a.worker_id FROM answers a JOIN qc_answer_decisions d USING (answer_id) "
            "WHERE d.decision != 'reject' GROUP BY a.worker_id ORDER BY count(*) DESC, a.worker_id LIMIT 1"
        ).fetchone()
        con.execute("UPDATE answers SET worker_id = ? WHERE worker_id = ?", [AUTHOR, writer])
    return build_verify_batch(ws, HitsConfig(), VerifyConfig(), out=ws.root / "hits" / "verify").folder


@pytest.fixture
def batch_copy(verify_batch: Path, tmp_path: Path) -> Path:
    target = tmp_path / "batch"
    shutil.copytree(verify_batch, target, ignore=shutil.ignore_patterns("collect.sqlite*", "serve_links.txt"))
    return target


def _client(batch_dir: Path, annotators: int = 3) -> tuple[TestClient, object]:
    app = create_app(batch_dir, ServeSettings())
    links = prepare_links(app.state.collector.store, batch_dir, "http://127.0.0.1:1", annotators, False)
    return TestClient(app, base_url="http://127.0.0.1"), links


def _manifest(batch_dir: Path) -> dict:
    return json.loads((batch_dir / "batch.json").read_text(encoding="utf-8"))


def _answers(hit: dict) -> dict[str, str]:
    """A valid form: unit 1 placed, unit 2 cannot be followed (with a reason), the rest several fit."""
    form = {"batch_id": hit["hit_id"].split("-")[0], "hit_id": hit["hit_id"]}
    for unit in hit["units"]:
        k = unit["position"]
        verdict = "placed" if k == 1 else "cannot_follow" if k == 2 else "several_fit"
        form.update({f"verdict_{k}": verdict, f"reason_{k}": "", f"seconds_{k}": "4.5"})
        form.update({f"click_x_{k}": "", f"click_y_{k}": ""})
    form.update({"click_x_1": "12.5", "click_y_1": "7", "reason_2": '=1+1 <b>which "mug"?</b>'})
    return form


def _token(links, label: str) -> str:
    return dict(links.annotators)[label]


def test_the_hit_page_shows_the_instructions_and_plain_pictures(batch_copy: Path) -> None:
    http, links = _client(batch_copy)
    token = _token(links, "ANN0002")
    nxt = http.get(f"/a/{token}/next.json", headers=JSON).json()
    hit = next(h for h in _manifest(batch_copy)["hits"] if h["hit_id"] == nxt["hit_id"])
    assert nxt["kind"] == "verify" and [u["text"] for u in nxt["units"]] == [u["text"] for u in hit["units"]]
    page = http.get(f"/a/{token}")
    assert page.status_code == 200 and "script-src 'sha256-" in page.headers["content-security-policy"]
    assert parse_page(page.text).requests == [u["text"] for u in hit["units"]]
    for unit in nxt["units"]:
        assert "after" not in unit
        image = http.get(unit["before"])
        assert image.status_code == 200
        name = unit["before"].rsplit("/", 1)[1]
        assert image.content == (batch_copy / "images" / name).read_bytes()
    assert "assignmentId" not in page.text and "workerId" not in page.text  # serve checks authors itself


def test_a_submission_is_checked_stored_and_exported_in_the_contracts_fields(batch_copy: Path) -> None:
    http, links = _client(batch_copy)
    token = _token(links, "ANN0002")
    hit_id = http.get(f"/a/{token}/next.json", headers=JSON).json()["hit_id"]
    hit = next(h for h in _manifest(batch_copy)["hits"] if h["hit_id"] == hit_id)
    width, height = hit["units"][0]["image_size"]
    bad_forms = {
        "verdict_1 is empty: click on table 1": {"verdict_1": ""},
        "verdict_3 is 'maybe'": {"verdict_3": "maybe"},
        "click_x_1 is '12.55', expected a pixel from 0 to": {"click_x_1": "12.55"},
        f"click_y_1 is '{height + 1}', expected a pixel from 0 to {height}": {"click_y_1": str(height + 1)},
        "click_x_1 is '', expected a pixel": {"click_x_1": ""},
        "click_x_2 must be empty unless verdict_2 is 'placed'": {"click_x_2": "3"},
        "reason_2 must be a single line": {"reason_2": "two\nlines"},
        "seconds_1 is 'soon'": {"seconds_1": "soon"},
    }
    for message, change in bad_forms.items():
        response = http.post(f"/a/{token}/submit", data={**_answers(hit), **change}, headers=JSON)
        assert response.status_code == 400 and message in response.json()["error"], (message, response.text)
    assert width > 12.5
    stored = http.post(f"/a/{token}/submit", data=_answers(hit), headers=JSON)
    assert stored.status_code == 200 and stored.json() == {"status": "stored", "hit_id": hit_id}

    path, n = export_results(_load(batch_copy), _store(http))
    assert n == 1
    _, rows = mt.read_results_csv(path)
    (row,) = rows
    assert row["HITId"] == hit_id and row["WorkerId"] == "ANN0002" and row["Input.text_1"]
    (fields,) = json.loads(row["Answer.taskAnswers"])
    expected = ["batch_id", "hit_id"] + [
        f"{name}_{k}" for k in range(1, 6) for name in ("click_x", "click_y", "verdict", "reason", "seconds")
    ]
    assert list(fields) == expected
    assert (fields["click_x_1"], fields["click_y_1"], fields["verdict_1"]) == ("12.5", "7", "placed")
    assert (fields["verdict_2"], fields["reason_2"], fields["click_x_2"]) == (
        "cannot_follow",
        '=1+1 <b>which "mug"?</b>',
        "",
    )
    assert fields["verdict_5"] == "several_fit" and fields["seconds_5"] == "4.5"
    admin = http.get(f"/admin?token={links.admin_token}")
    assert "<th>answer</th>" in admin.text and "placed at (12.5, 7)" in admin.text and "&lt;b&gt;which" in admin.text


def _load(batch_dir: Path):
    from paragon_data.serve.batch import load_batch

    return load_batch(batch_dir)


def _store(http: TestClient):
    return http.app.state.collector.store


def test_a_hit_never_goes_to_a_worker_who_wrote_one_of_its_instructions(batch_copy: Path) -> None:
    manifest = _manifest(batch_copy)
    authored = {h["hit_id"] for h in manifest["hits"] if any(u["author_worker_id"] == AUTHOR for u in h["units"])}
    assert authored and len(authored) < len(manifest["hits"])  # some HITs hold the author's instructions, not all
    http, links = _client(batch_copy)
    token = _token(links, AUTHOR)
    given = []
    while True:
        nxt = http.get(f"/a/{token}/next.json", headers=JSON).json()
        if nxt["hit_id"] is None:
            break
        given.append(nxt["hit_id"])
        hit = next(h for h in manifest["hits"] if h["hit_id"] == nxt["hit_id"])
        assert http.post(f"/a/{token}/submit", data=_answers(hit), headers=JSON).status_code == 200
    assert set(given) == {h["hit_id"] for h in manifest["hits"]} - authored
    hit = next(h for h in manifest["hits"] if h["hit_id"] in authored)
    refused = http.post(f"/a/{token}/submit", data=_answers(hit), headers=JSON)
    assert refused.status_code == 409
    other = _token(links, "ANN0002")
    assert http.get(f"/a/{other}/next.json", headers=JSON).json()["hit_id"] in authored  # others still get them
