"""Fixtures of the collection-server tests: hand-made batch folders (fast, following
docs/collection.md) for unit tests, a real ``make-hits`` batch for the end-to-end ones, a
real server process on a free loopback port, and a real browser (tests/browser.py)."""

from __future__ import annotations

import csv
import json
import os
import shutil
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterator

import httpx
import pytest

from tests.browser import launch

TINY_JPEG = b"\xff\xd8\xff\xe0 not a real picture \xff\xd9"  # the server only serves bytes


def fake_batch(folder: Path, hits: int = 4, pairs: int = 2, assignments: int = 2, batch_id: str = "b0123abcd") -> Path:
    """A batch folder as make-hits writes it (docs/collection.md), without a workspace."""
    images = folder / "images"
    images.mkdir(parents=True, exist_ok=True)
    manifest_hits, rows = [], []
    for h in range(1, hits + 1):
        hit_id = f"{batch_id}-h{h:04d}"
        units, row = [], {"batch_id": batch_id, "hit_id": hit_id}
        for k in range(1, pairs + 1):
            task_id = f"t{h:03d}{k}"
            before, after = f"{task_id}-before.jpg", f"{task_id}-after.jpg"
            for name in (before, after):
                (images / name).write_bytes(TINY_JPEG)
            units.append(
                {
                    "position": k,
                    "task_id": task_id,
                    "gold": k == 1,
                    "before": f"images/{before}",
                    "after": f"images/{after}",
                }
            )
            row.update({f"task_id_{k}": task_id, f"before_{k}": f"images/{before}", f"after_{k}": f"images/{after}"})
        manifest_hits.append({"hit_id": hit_id, "units": units})
        rows.append(row)
    manifest = {
        "format": "paragon-hit-batch/1",
        "batch_id": batch_id,
        "workspace": str(folder),
        "created_at": "2026-08-01T12:00:00+00:00",
        "seed": 0,
        "settings": {
            "pairs_per_hit": pairs,
            "assignments": assignments,
            "reward_usd": 0.2,
            "gold_fraction": 0.1,
            "image_base_url": "",
            "seconds_per_pair": 60.0,
            "min_answer_chars": 10,
            "max_answer_chars": 200,
            "title": "Tell a robot",
            "description": "Write one sentence per pair.",
            "keywords": "robot, writing",
        },
        "example": {"text": "Put the red mug to the left of the blue bowl.", "bad": []},
        "hits": manifest_hits,
    }
    (folder / "batch.json").write_text(json.dumps(manifest, indent=1))
    columns = ["batch_id", "hit_id"] + [f"{f}_{k}" for k in range(1, pairs + 1) for f in ("task_id", "before", "after")]
    with (folder / "input.csv").open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=columns)
        writer.writeheader()
        writer.writerows(rows)
    return folder


def answers_for(hit, text: str = "Put the mug to the left of the bowl please") -> dict[str, str]:
    """A valid form for a HIT (serve.batch.Hit, or next.json's dict)."""
    units = hit["units"] if isinstance(hit, dict) else [u.__dict__ for u in hit.units]
    hit_id = hit["hit_id"] if isinstance(hit, dict) else hit.hit_id
    form = {"batch_id": hit_id.split("-")[0], "hit_id": hit_id}
    for unit in units:
        k = unit["position"]
        form.update(
            {
                f"task_id_{k}": unit["task_id"],
                f"instruction_{k}": f"{text} ({k})",
                f"seconds_{k}": "12.5",
                f"pasted_{k}": "false",
            }
        )
    return form


@pytest.fixture
def batch_dir(tmp_path: Path) -> Path:
    return fake_batch(tmp_path / "batch")


# --- real make-hits batches -------------------------------------------------------------------


@pytest.fixture(scope="session")
def generated_workspace(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A small generated workspace (12 scenes, 160x120), made once for all serve tests (about 5 s)."""
    from paragon_data.config import GenerateConfig
    from paragon_data.generate import run_generation
    from paragon_data.workspace import init_workspace

    workspace = init_workspace(tmp_path_factory.mktemp("serve-ws") / "ws")
    summary = run_generation(workspace, GenerateConfig(image_width=160, image_height=120, seed=3), scenes=12, workers=1)
    assert summary.generated + summary.already_done >= 10
    return workspace.root


def make_hits_batch(workspace: Path, root: Path, tasks: int, pairs: int, assignments: int) -> Path:
    """``paragon-data make-hits`` on a private copy of the generated workspace."""
    from typer.testing import CliRunner

    from paragon_data.cli import app

    copy = root / "ws"
    shutil.copytree(workspace, copy)
    out = root / "batch"
    args = ["make-hits", "-w", str(copy), "--tasks", str(tasks), "--pairs-per-hit", str(pairs)]
    args += ["--assignments", str(assignments), "--reward", "0.2", "--out", str(out)]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    return out


@pytest.fixture(scope="module")
def real_batch(generated_workspace: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A make-hits batch: 8 tasks, 2 pairs per HIT, 2 assignments (copy it before use: real_batch_copy)."""
    return make_hits_batch(generated_workspace, tmp_path_factory.mktemp("real"), tasks=8, pairs=2, assignments=2)


@pytest.fixture
def real_batch_copy(real_batch: Path, tmp_path: Path) -> Path:
    """A fresh copy of the module's make-hits batch, without any collected state."""
    target = tmp_path / "batch"
    ignore = shutil.ignore_patterns("collect.sqlite*", "serve_links.txt", "results.csv")
    shutil.copytree(real_batch, target, ignore=ignore)
    return target


# --- a real server process -------------------------------------------------------------------


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


@dataclass
class Server:
    process: subprocess.Popen
    port: int
    batch_dir: Path

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def links(self) -> dict[str, str]:
        """label -> URL from serve_links.txt."""
        lines = (self.batch_dir / "serve_links.txt").read_text().splitlines()
        return dict(line.split("\t", 1) for line in lines if "\t" in line and not line.startswith("#"))


READY_WAIT_S = 180.0  # a loaded 2-core machine (a 2-worker generate beside the suite) can take a minute


def wait_until_ready(process: subprocess.Popen, url: str, log: Path, wait_s: float = READY_WAIT_S) -> None:
    """Return once ``GET url`` answers 200; raise saying what was awaited when the process dies or time runs out."""
    deadline = time.monotonic() + wait_s
    last = "no answer yet"
    while time.monotonic() < deadline:
        if process.poll() is not None:
            raise RuntimeError(f"serve exited with {process.returncode} before {url} answered:\n{log.read_text()}")
        try:
            response = httpx.get(url, timeout=5.0)
            if response.status_code == 200:
                return
            last = f"status {response.status_code}"
        except httpx.HTTPError as error:
            last = f"{type(error).__name__}: {error}"
        time.sleep(0.1)
    process.kill()
    process.wait()
    raise RuntimeError(
        f"serve did not answer GET {url} within {wait_s:.0f} s (last: {last}); its log:\n{log.read_text()}"
    )


def start_server(batch_dir: Path, *args: str, port: int | None = None) -> Server:
    """``paragon-data serve`` in a subprocess; returns once /healthz answers."""
    port = port or free_port()
    command = [
        sys.executable,
        "-m",
        "paragon_data",
        "serve",
        str(batch_dir),
        "--host",
        "127.0.0.1",
        "--port",
        str(port),
        *args,
    ]
    log = batch_dir.parent / f"serve-{port}.log"
    with log.open("w") as handle:
        process = subprocess.Popen(
            command, stdout=handle, stderr=subprocess.STDOUT, env={**os.environ, "COLUMNS": "200"}
        )
    wait_until_ready(process, f"http://127.0.0.1:{port}/healthz", log)
    return Server(process, port, batch_dir)


def stop_server(server: Server) -> None:
    if server.process.poll() is None:
        server.process.terminate()
        try:
            server.process.wait(timeout=10)
        except subprocess.TimeoutExpired:
            server.process.kill()
            server.process.wait()


@pytest.fixture
def serve_process() -> Iterator[Callable[..., Server]]:
    """Factory: start real servers; every one still running at the end is stopped."""
    started: list[Server] = []

    def start(batch_dir: Path, *args: str, port: int | None = None) -> Server:
        server = start_server(batch_dir, *args, port=port)
        started.append(server)
        return server

    yield start
    for server in started:
        stop_server(server)


# --- a real browser ----------------------------------------------------------------------------


@pytest.fixture(scope="module")
def browser():
    """One headless chromium per module (Debian's, never a downloaded browser)."""
    os.environ.setdefault("PLAYWRIGHT_SKIP_BROWSER_DOWNLOAD", "1")
    sync_api = pytest.importorskip("playwright.sync_api")
    with sync_api.sync_playwright() as playwright:
        chromium = launch(playwright)
        yield chromium
        chromium.close()


@pytest.fixture
def page(browser):
    """A fresh page; ``page.problems`` collects console and page errors."""
    context = browser.new_context()
    page = context.new_page()
    page.set_default_timeout(10_000)
    problems: list[str] = []
    page.on("console", lambda message: problems.append(message.text) if message.type == "error" else None)
    page.on("pageerror", lambda error: problems.append(str(error)))
    page.problems = problems
    yield page
    context.close()
