"""A workspace with collected instructions, made by the real stages: a write batch from
``make-hits``, filled by the simulated crowd, ingested and quality-controlled (what a verify
batch is made from)."""

from __future__ import annotations

import shutil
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
