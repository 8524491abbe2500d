"""benchmarks/ingest.py runs on today's schema: a tiny run ingests every answer and QCs every
assignment (the tables it fills by hand must follow every schema change)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

SCRIPT = Path(__file__).resolve().parents[2] / "benchmarks" / "ingest.py"


def test_a_tiny_ingest_benchmark_runs_and_agrees_with_its_baseline(tmp_path: Path) -> None:
    done = subprocess.run(
        [sys.executable, str(SCRIPT), "--rows", "30", "--pairs", "5", "--workers", "10", "--keep", str(tmp_path)],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    result = json.loads(done.stdout)
    assert result["rows"] == 30 and result["answers"] == 150
    assert sum(result["decisions"].values()) == 30
    assert result["baseline_same_job_s"] > 0 and result["speedup_vs_same_job_baseline"] > 0
