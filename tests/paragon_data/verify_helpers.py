"""Helpers of the verify-batch tests: a workspace with collected instructions, made by the real
stages (a write batch from ``make-hits``, filled by the simulated crowd, ingested and
quality-controlled: what a verify batch is made from), and a reader of the pages' contents."""

from __future__ import annotations

import shutil
from html.parser import HTMLParser
from pathlib import Path

from typer.testing import CliRunner

from paragon_data.cli import app

WRITE_BATCH = "write"  # the folder name of the collected write batch, under WS/hits/


def collect(source: Path, root: Path) -> Path:
    """A copy of the generated workspace ``source`` at ``root/ws`` with one write batch of 12 tasks
    (3 per HIT, 3 assignments) collected by 8 simulated workers, ingested and QC'd (no semantic check)."""
    ws = root / "ws"
    shutil.copytree(source, ws)
    batch = ws / "hits" / WRITE_BATCH
    steps = [
        ["make-hits", "-w", str(ws), "--tasks", "12", "--pairs-per-hit", "3", "--assignments", "3"],
        ["simulate-workers", str(batch), "--workers", "8", "--seed", "1"],
        ["ingest", "-w", str(ws), str(batch / "results.csv")],
        ["qc", "-w", str(ws), "--no-semantic"],
    ]
    steps[0] += ["--reward", "0.2", "--out", str(batch)]
    runner = CliRunner()
    for args in steps:
        result = runner.invoke(app, args)
        assert result.exit_code == 0, (args, result.output)
    return ws


def copy_workspace(source: Path, dest: Path) -> Path:
    """A private copy of a collected workspace (tests that make batches change it)."""
    shutil.copytree(source, dest)
    return dest


class Page(HTMLParser):
    """What a page holds: its inputs (attributes), image sources, scripts and the requests it shows."""

    def __init__(self) -> None:
        super().__init__(convert_charrefs=True)
        self.inputs: list[dict] = []
        self.images: list[str] = []
        self.scripts = 0
        self.requests: list[str] = []
        self._in_request = False

    def handle_starttag(self, tag: str, attrs: list) -> None:
        attrs = dict(attrs)
        if tag == "input":
            self.inputs.append(attrs)
        elif tag == "img":
            self.images.append(attrs["src"])
        elif tag == "script":
            self.scripts += 1
        elif tag == "p" and attrs.get("class") == "pg-request":
            self._in_request = True
            self.requests.append("")

    def handle_endtag(self, tag: str) -> None:
        if tag == "p":
            self._in_request = False

    def handle_data(self, data: str) -> None:
        if self._in_request:
            self.requests[-1] += data


def parse_page(html: str) -> Page:
    page = Page()
    page.feed(html)
    return page
