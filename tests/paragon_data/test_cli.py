"""The ``paragon-data`` command line, through Typer's test runner."""

from __future__ import annotations

import re
from pathlib import Path

import duckdb
import pytest
import typer
from typer.testing import CliRunner

from paragon_data.cli import app

runner = CliRunner()
COMMANDS = typer.main.get_command(app).commands


@pytest.mark.parametrize("name", sorted(COMMANDS))
def test_help_names_the_config_tables_it_points_to(name: str) -> None:
    """Help texts say "(default: [hits])": the brackets must reach the user, not be read as markup."""
    command = COMMANDS[name]
    texts = [command.help or ""] + [getattr(p, "help", None) or "" for p in command.params]
    tables = {t for text in texts for t in re.findall(r"\[[a-z_:]+\]", text)}
    result = runner.invoke(app, [name, "--help"], terminal_width=200)
    assert result.exit_code == 0, result.output
    assert sorted(t for t in tables if t not in result.output) == []


def test_init_then_generate_then_resume(tmp_path: Path) -> None:
    ws = tmp_path / "ws"
    result = runner.invoke(app, ["init", str(ws)])
    assert result.exit_code == 0, result.output
    assert "workspace ready" in result.output
    args = ["generate", "-w", str(ws), "--scenes", "3", "--seed", "5", "--width", "160", "--height", "120"]
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    assert "new tasks" in result.output and "renderer" in result.output
    con = duckdb.connect(str(ws / "paragon.duckdb"), read_only=True)
    try:
        tasks, width = con.execute("SELECT count(*), max(width) FROM tasks JOIN images USING (task_id)").fetchone()
        seed = con.execute("SELECT seed FROM generation_runs").fetchone()[0]
    finally:
        con.close()
    assert tasks >= 2 * 2 and width == 160 and seed == 5
    again = runner.invoke(app, args)
    assert again.exit_code == 0 and "0 new tasks" in again.output and "3 already done" in again.output


def test_generate_without_a_workspace_says_how_to_make_one(tmp_path: Path) -> None:
    result = runner.invoke(app, ["generate", "-w", str(tmp_path / "nowhere"), "--scenes", "1"])
    assert result.exit_code == 2
    assert "not a paragon workspace" in result.output and "paragon-data init" in result.output


def test_a_bad_config_value_is_reported_with_its_file(tmp_path: Path) -> None:
    ws = tmp_path / "ws"
    assert runner.invoke(app, ["init", str(ws)]).exit_code == 0
    (ws / "paragon.toml").write_text("[generate]\nambiguous_fraction = 1.5\n")
    result = runner.invoke(app, ["generate", "-w", str(ws), "--scenes", "1"])
    assert result.exit_code == 2
    assert "paragon.toml [generate]: generate.ambiguous_fraction=1.5" in result.output.replace("\n", "")


def test_a_bad_flag_value_is_refused(tmp_path: Path) -> None:
    ws = tmp_path / "ws"
    assert runner.invoke(app, ["init", str(ws)]).exit_code == 0
    result = runner.invoke(app, ["generate", "-w", str(ws), "--renderer", "opengl"])
    assert result.exit_code == 2 and "renderer='opengl'" in result.output
