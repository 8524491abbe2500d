"""A verify HIT in a real browser (Debian's chromium, driven by Playwright): in ``serve``, a click
on a known pixel of the scaled picture is stored as that pixel of the native image and, once
ingested, as a table point that projects back onto that pixel; the same page
from ``make-hits`` (the HTMLQuestion) posts to MTurk's externalSubmit with the assignmentId, stays
unsubmittable in preview mode, and asks an author of one of its instructions to return it."""

from __future__ import annotations

import functools
import http.server
import json
import threading
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Iterator
from urllib.parse import parse_qs, urlencode

import numpy as np
import pytest
from typer.testing import CliRunner

from paragon_data import mturk_format as mt
from paragon_data.camera import TABLE_TOP_Z
from paragon_data.cli import app as cli
from paragon_data.verification import load_geometry
from paragon_data.workspace import open_workspace
from tests.browser import needs_chromium

pytestmark = [pytest.mark.slow, needs_chromium]

PIXEL = (37, 81)  # a native pixel (u, v) of the first unit's before image


def _manifest(batch_dir: Path) -> dict:
    return json.loads((batch_dir / "batch.json").read_text(encoding="utf-8"))


def _click_pixel(page, k: int, pixel: tuple[int, int]) -> dict:
    """Click the middle of native pixel ``pixel`` of unit k's picture, wherever and however large
    the page shows it; returns the picture's on-screen box and native size."""
    image = page.locator(f"#image_{k}")
    image.scroll_into_view_if_needed()
    shown = page.evaluate(
        "k => { const i = document.getElementById('image_' + k); const b = i.getBoundingClientRect();"
        " return {x: b.left, y: b.top, width: b.width, height: b.height, nw: i.naturalWidth, nh: i.naturalHeight}; }",
        k,
    )
    x = shown["x"] + (pixel[0] + 0.5) * shown["width"] / shown["nw"]
    y = shown["y"] + (pixel[1] + 0.5) * shown["height"] / shown["nh"]
    page.mouse.click(x, y)
    return shown


def _answer_the_others(page, n_units: int) -> None:
    for k in range(2, n_units + 1):
        page.click(f"#{'cannot_follow' if k % 2 else 'several_fit'}_{k}")
    page.fill("#reason_2", "which <b>box</b>?")


def _assert_the_pixel(x: str, y: str, pixel: tuple[int, int]) -> None:
    for value, native in zip((x, y), pixel):
        assert len(value.split(".", 1)[-1]) <= 1  # at most one decimal
        assert abs(float(value) - (native + 0.5)) <= 1.0, (x, y, pixel)


@pytest.fixture(scope="module")
def verify_batch(collected_workspace: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """``make-hits --kind verify`` on a copy of the collected workspace (5 units per HIT, 2 verifiers)."""
    import shutil

    ws = tmp_path_factory.mktemp("verify-browser") / "ws"
    shutil.copytree(collected_workspace, ws)
    out = ws / "hits" / "verify"
    result = CliRunner().invoke(cli, ["make-hits", "-w", str(ws), "--kind", "verify", "--out", str(out)])
    assert result.exit_code == 0, result.output
    return out


def test_a_click_in_serve_is_stored_in_native_image_pixels(verify_batch: Path, serve_process, page) -> None:
    server = serve_process(verify_batch, "--annotators", "2")
    link = server.links()["ANN0001"]
    page.set_viewport_size({"width": 1200, "height": 900})
    assert page.goto(link).status == 200
    page.wait_for_function("Array.from(document.images).every(img => img.complete && img.naturalWidth > 0)")
    hit_id = page.input_value("input[name=hit_id]")
    hit = next(h for h in _manifest(verify_batch)["hits"] if h["hit_id"] == hit_id)
    n_units = len(hit["units"])
    assert page.locator(".pg-request").all_inner_texts() == [u["text"] for u in hit["units"]]

    shown = _click_pixel(page, 1, PIXEL)
    assert [shown["nw"], shown["nh"]] == hit["units"][0]["image_size"]
    assert shown["width"] > 2 * shown["nw"]  # the picture is scaled by CSS: the mapping matters
    assert page.locator("#marker_1").is_visible() and page.input_value("#verdict_1") == "placed"
    with_click = page.input_value("#click_x_1"), page.input_value("#click_y_1")

    # submitting is blocked until every unit has a click or a choice
    page.click("input[type=submit]")
    assert page.url == link and page.input_value("input[name=hit_id]") == hit_id
    assert page.locator("#error_2").is_visible()
    # a choice clears a click; a click again replaces the choice
    page.click("#cannot_follow_1")
    assert page.input_value("#click_x_1") == "" and not page.locator("#marker_1").is_visible()
    _click_pixel(page, 1, PIXEL)
    assert (page.input_value("#click_x_1"), page.input_value("#click_y_1")) == with_click
    assert page.locator("#cannot_follow_1").get_attribute("aria-pressed") == "false"
    _answer_the_others(page, n_units)
    with page.expect_navigation():
        page.click("input[type=submit]")
    assert page.input_value("input[name=hit_id]") != hit_id
    assert not [p for p in page.problems if "Content Security Policy" in p or "Refused" in p], page.problems

    result = CliRunner().invoke(cli, ["export-results", str(verify_batch)])
    assert result.exit_code == 0, result.output
    _, rows = mt.read_results_csv(verify_batch / "results.csv")
    (row,) = [r for r in rows if r["HITId"] == hit_id]
    (fields,) = json.loads(row["Answer.taskAnswers"])
    assert fields["verdict_1"] == "placed"
    _assert_the_pixel(fields["click_x_1"], fields["click_y_1"], PIXEL)
    assert fields["verdict_2"] == "several_fit" and fields["reason_2"] == "which <b>box</b>?"
    assert fields["click_x_3"] == "" and fields["verdict_3"] == "cannot_follow" and float(fields["seconds_1"]) > 0
    _assert_the_table_point_projects_back(verify_batch.parents[1], verify_batch / "results.csv", hit_id, PIXEL)


def _assert_the_table_point_projects_back(ws: Path, results: Path, hit_id: str, pixel: tuple[int, int]) -> None:
    """Ingest the exported results; the stored table point of unit 1, projected through the
    task's stored camera onto the table top, lands on the clicked pixel within 1 px."""
    result = CliRunner().invoke(cli, ["ingest", "-w", str(ws), str(results)])
    assert result.exit_code == 0, result.output
    with open_workspace(ws).connect(read_only=True) as con:
        task_id, x, y = con.execute(
            "SELECT task_id, table_x, table_y FROM verifications WHERE hit_id = ? AND position = 1", [hit_id]
        ).fetchone()
        camera = load_geometry(con, [task_id])[task_id].camera
    (u, v) = camera.project(np.array([[x, y, TABLE_TOP_Z]]))[0]
    assert abs(u - (pixel[0] + 0.5)) <= 1.0 and abs(v - (pixel[1] + 0.5)) <= 1.0, (u, v, pixel)


class _Quiet(http.server.SimpleHTTPRequestHandler):
    def log_message(self, *args) -> None:
        pass


@pytest.fixture
def static_site(verify_batch: Path, tmp_path: Path) -> Iterator[tuple[str, Path]]:
    """The batch folder with each HTMLQuestion's page taken out of its XML as question-<hit>.html,
    served over HTTP on loopback (a secure context, as MTurk's https is: crypto.subtle works)."""
    site = tmp_path / "site"
    site.mkdir()
    (site / "images").symlink_to(verify_batch / "images")
    for name in _manifest(verify_batch)["files"]["questions"]:
        content = ET.fromstring((verify_batch / name).read_text(encoding="utf-8")).find("{*}HTMLContent").text
        (site / name.replace(".xml", ".html")).write_text(content, encoding="utf-8")
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), functools.partial(_Quiet, directory=str(site)))
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    yield f"http://127.0.0.1:{server.server_address[1]}", site
    server.shutdown()
    server.server_close()
    thread.join()


def _question_url(site: str, hit_id: str, **params: str) -> str:
    return f"{site}/question-{hit_id}.html?{urlencode(params)}"


def test_the_htmlquestion_page_posts_to_mturks_external_submit(verify_batch: Path, static_site, page) -> None:
    site, _ = static_site
    hit = _manifest(verify_batch)["hits"][0]
    posted: list[dict] = []

    def external_submit(route) -> None:
        posted.append(parse_qs(route.request.post_data or "", keep_blank_values=True))
        route.fulfill(status=200, content_type="text/html", body="<p>Thank you</p>")

    page.route("https://www.mturk.com/mturk/externalSubmit*", external_submit)
    params = dict(assignmentId="3ASSIGN0001", hitId="3HIT0001", workerId="AWORKERNOTANAUTHOR")
    page.set_viewport_size({"width": 1000, "height": 800})
    page.goto(_question_url(site, hit["hit_id"], **params, turkSubmitTo="https://www.mturk.com"))
    page.wait_for_function("Array.from(document.images).every(img => img.complete && img.naturalWidth > 0)")
    assert page.input_value("#assignmentId") == "3ASSIGN0001" and page.is_enabled("#submit-button")
    _click_pixel(page, 1, PIXEL)
    _answer_the_others(page, len(hit["units"]))
    with page.expect_navigation():
        page.click("#submit-button")
    (form,) = posted
    assert form["assignmentId"] == ["3ASSIGN0001"] and form["hit_id"] == [hit["hit_id"]]
    assert form["verdict_1"] == ["placed"] and form["verdict_2"] == ["several_fit"]
    _assert_the_pixel(form["click_x_1"][0], form["click_y_1"][0], PIXEL)
    assert not page.problems, page.problems


def test_preview_mode_and_an_author_cannot_submit(verify_batch: Path, static_site, page) -> None:
    site, _ = static_site
    hit = next(h for h in _manifest(verify_batch)["hits"] if h["author_hashes"])
    author = next(u["author_worker_id"] for u in hit["units"] if u["author_worker_id"])
    page.goto(_question_url(site, hit["hit_id"], assignmentId="ASSIGNMENT_ID_NOT_AVAILABLE", hitId="3HIT0001"))
    assert page.is_disabled("#submit-button") and page.locator("#preview-note").is_visible()

    page.goto(_question_url(site, hit["hit_id"], assignmentId="3ASSIGN0002", hitId="3HIT0001", workerId=author))
    page.wait_for_selector("#verify-hit[data-author-check=author]", state="attached")
    assert page.locator("#author-note").is_visible() and page.is_disabled("#submit-button")
    page.goto(_question_url(site, hit["hit_id"], assignmentId="3ASSIGN0003", hitId="3HIT0001", workerId="ASTRANGER"))
    page.wait_for_selector("#verify-hit[data-author-check=clear]", state="attached")  # hashed: no author
    assert page.is_enabled("#submit-button") and not page.locator("#author-note").is_visible()
