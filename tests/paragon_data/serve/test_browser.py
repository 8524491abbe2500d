"""A real browser against the real server: Debian's chromium, driven by Playwright (never a
downloaded browser), opens an annotator link of a make-hits batch, fills and submits the HIT,
and the answer shows up in results.csv; a bad token is refused."""

from __future__ import annotations

import json
from pathlib import Path

import httpx
import pytest
from typer.testing import CliRunner

from paragon_data import mturk_format as mt
from paragon_data.cli import app as cli
from tests.browser import needs_chromium

pytestmark = [pytest.mark.slow, needs_chromium]


def test_an_annotator_fills_and_submits_a_hit_in_chromium(real_batch_copy: Path, serve_process, page) -> None:
    server = serve_process(real_batch_copy, "--annotators", "2")
    link = server.links()["ANN0001"]
    assert link.startswith("http://127.0.0.1:")
    response = page.goto(link)
    assert response.status == 200
    hit_id = page.input_value("input[name=hit_id]")
    boxes = page.locator("input[name^=instruction_]")
    assert boxes.count() == 2
    # every picture of the HIT loads from the server (real JPEGs of the generated scenes)
    page.wait_for_function("Array.from(document.images).every(img => img.complete && img.naturalWidth > 0)")
    assert page.evaluate("document.images.length") == 4

    # the browser keeps a too-short answer from being sent (minlength, required)
    boxes.nth(0).fill("too short")
    page.click("input[type=submit]")
    assert page.input_value("input[name=hit_id]") == hit_id and page.url == link
    assert page.evaluate("document.getElementById('hit-form').checkValidity()") is False
    # the HIT's own script runs under the page's CSP (allowed by its hash): it notices a paste
    page.dispatch_event("#instruction_1", "paste")
    assert page.input_value("#pasted_1") == "true" and page.input_value("#pasted_2") == "false"

    answers = {
        1: "Move the small object to the left of the bowl, in front of the mug",
        2: 'Put the "red" block <b>right</b> of the plate & near the duck',
    }
    for k, text in answers.items():
        box = page.locator(f"#instruction_{k}")
        box.click()
        page.wait_for_timeout(150)  # time on the pair, measured by the HIT's script
        box.fill(text)
    with page.expect_navigation():
        page.click("input[type=submit]")
    assert page.url == link  # 303 back to the link: the next HIT
    assert page.input_value("input[name=hit_id]") != hit_id
    assert not [p for p in page.problems if "Content Security Policy" in p or "Refused" in p], page.problems

    result = CliRunner().invoke(cli, ["export-results", str(real_batch_copy)])
    assert result.exit_code == 0, result.output
    _, rows = mt.read_results_csv(real_batch_copy / "results.csv")
    (row,) = [r for r in rows if r["HITId"] == hit_id]
    assert row["WorkerId"] == "ANN0001" and row["RequesterAnnotation"].startswith("paragon:serve:b")
    (fields,) = json.loads(row["Answer.taskAnswers"])
    assert fields["instruction_1"] == answers[1] and fields["instruction_2"] == answers[2]
    assert float(fields["seconds_1"]) > 0 and fields["pasted_1"] == "true" and fields["pasted_2"] == "false"
    assert "<b>right</b> of the plate & near the duck" in (real_batch_copy / "results.csv").read_text()

    admin = page.goto(server.links()["admin"])
    assert admin.status == 200
    assert page.inner_text("#submissions").startswith("1 of")
    assert answers[2] in page.inner_text("#recent")  # shown as text, not as markup
    assert page.locator("#recent b").count() == 0


def test_a_bad_token_is_refused_in_the_browser_and_over_http(real_batch_copy: Path, serve_process, page) -> None:
    server = serve_process(real_batch_copy, "--annotators", "1")
    good = server.links()["ANN0001"]
    bad = good[:-6] + ("AAAAAA" if not good.endswith("AAAAAA") else "BBBBBB")
    response = page.goto(bad)
    assert response.status == 403
    assert "not valid" in page.inner_text("#message")
    assert page.locator("input[name^=instruction_]").count() == 0
    assert page.goto(f"{server.url}/admin?token=nope").status == 403
    assert page.goto(f"{server.url}/a/").status == 403
    with httpx.Client(base_url=server.url) as http:
        assert http.get(httpx.URL(bad).path).status_code == 403
        assert http.post(httpx.URL(bad).path + "/submit", data={"hit_id": "x"}).status_code == 403
        assert http.get(httpx.URL(bad).path + "/next.json").status_code == 403
        assert http.get("/admin/results.csv").status_code == 403
        assert http.get(httpx.URL(good).path).status_code == 200
