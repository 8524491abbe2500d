"""export: Parquet and JSON lines round trips, anonymised worker ids."""

from __future__ import annotations

import json

import duckdb
import pytest
from typer.testing import CliRunner

from paragon_data.cli import app
from paragon_data.config import QCConfig, SplitConfig
from paragon_data.export import export_dataset
from paragon_data.ingest.load import ingest_file
from paragon_data.qc import run_qc
from paragon_data.splits import make_split
from tests.paragon_data.ingest.helpers import good_assignments, results_csv, seed_workspace, write


@pytest.fixture
def ws(make_workspace, tmp_path):
    workspace = make_workspace()
    seed_workspace(workspace, n_scenes=12)
    with workspace.connect() as con:
        ingest_file(con, write(tmp_path / "r.csv", results_csv(good_assignments())), root=workspace.root)
        con.execute(
            "INSERT INTO instructions SELECT task_id || '-t', task_id, 'Put it there (template).', 'template', 0, "
            "TIMESTAMP '2026-01-01' FROM tasks"
        )
    run_qc(workspace, QCConfig())
    make_split(workspace, SplitConfig(test_size=6, seed=0, max_test_fraction=0.5))
    return workspace


def expected(workspace) -> dict[str, list[tuple]]:
    with workspace.connect(read_only=True) as con:
        rows = con.execute(
            "SELECT task_id, instruction_id, text, source, split, worker_id FROM collected_instructions "
            "UNION ALL SELECT i.task_id, i.instruction_id, i.text, i.source, t.split, NULL FROM instructions i "
            "JOIN tasks t USING (task_id)"
        ).fetchall()
    out: dict[str, list[tuple]] = {}
    for task, *rest in rows:
        out.setdefault(task, []).append(tuple(rest))
    return {k: sorted(v, key=repr) for k, v in out.items()}


@pytest.mark.parametrize("fmt", ["parquet", "jsonl"])
def test_round_trip(ws, tmp_path, fmt) -> None:
    out = tmp_path / f"data.{fmt}"
    summary = export_dataset(ws, fmt, out)
    assert summary.tasks == 12 and summary.instructions == 12 + 24
    if fmt == "parquet":
        rows = duckdb.sql(f"SELECT task_id, human_split, instructions FROM '{out}'").fetchall()
        got = {t: sorted(((i["instruction_id"], i["text"], i["source"], i["split"], i["worker_id"]) for i in ins),
                         key=repr) for t, _, ins in rows}  # fmt: skip
    else:
        lines = [json.loads(line) for line in out.read_text(encoding="utf-8").splitlines()]
        got = {r["task_id"]: sorted(((i["instruction_id"], i["text"], i["source"], i["split"], i["worker_id"])
                                     for i in r["instructions"]), key=repr) for r in lines}  # fmt: skip
    assert got == expected(ws)


def test_anonymized_worker_ids_are_salted_hashes(ws, tmp_path) -> None:
    a = export_dataset(ws, "parquet", tmp_path / "a.parquet", anonymize=True)
    b = export_dataset(ws, "parquet", tmp_path / "b.parquet", anonymize=True)
    c = export_dataset(ws, "parquet", tmp_path / "c.parquet", anonymize=True, salt="other")
    query = "SELECT DISTINCT unnest(instructions).worker_id AS w FROM '{}' ORDER BY w NULLS LAST"
    ids_a = [r[0] for r in duckdb.sql(query.format(a.path)).fetchall()]
    ids_b = [r[0] for r in duckdb.sql(query.format(b.path)).fetchall()]
    ids_c = [r[0] for r in duckdb.sql(query.format(c.path)).fetchall()]
    assert ids_a == ids_b and ids_a != ids_c  # the workspace salt is stored and reused
    named = [w for w in ids_a if w]
    assert len(named) == 2 and all(w.startswith("W") and len(w) == 17 for w in named)
    assert "W1" not in named and "W2" not in named
    with ws.connect(read_only=True) as con:
        assert con.execute("SELECT count(*) FROM workspace_secrets WHERE key = 'export_salt'").fetchone()[0] == 1


def test_cli_export(ws, tmp_path) -> None:
    out = tmp_path / "cli.jsonl"
    result = CliRunner().invoke(
        app, ["export", "-w", str(ws.root), "--format", "jsonl", "--anonymize", "--out", str(out)]
    )
    assert result.exit_code == 0, result.output
    assert "12 tasks" in result.output and out.exists()
    bad = CliRunner().invoke(app, ["export", "-w", str(ws.root), "--format", "xml"])
    assert bad.exit_code == 2 and "expected one of" in bad.output
