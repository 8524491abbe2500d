"""The workspace: creation, opening, configuration errors and path safety."""

from __future__ import annotations

from pathlib import Path

import pytest

from paragon_data.config import ConfigError, GenerateConfig, load_config
from paragon_data.workspace import CONFIG_NAME, DB_NAME, FOLDERS, WorkspaceError, init_workspace, open_workspace


def test_init_creates_config_database_and_folders(tmp_path: Path) -> None:
    ws = init_workspace(tmp_path / "ws")
    assert (ws.root / CONFIG_NAME).is_file() and (ws.root / DB_NAME).is_file()
    assert all((ws.root / folder).is_dir() for folder in FOLDERS)
    assert ws.config.generate == GenerateConfig()
    with ws.connect(read_only=True) as con:
        tables = {row[0] for row in con.execute("SELECT table_name FROM information_schema.tables").fetchall()}
    assert {"scenes", "objects", "tasks", "task_clauses", "images", "boxes", "instructions"} <= tables


def test_init_twice_keeps_the_users_config(tmp_path: Path) -> None:
    ws = init_workspace(tmp_path / "ws")
    ws.config_path.write_text("[generate]\nseed = 42\n")
    again = init_workspace(ws.root)
    assert again.config.generate.seed == 42


def test_open_a_folder_that_is_no_workspace_says_how_to_make_one(tmp_path: Path) -> None:
    with pytest.raises(WorkspaceError, match="paragon-data init"):
        open_workspace(tmp_path)


def test_config_errors_name_the_file_and_the_key(tmp_path: Path) -> None:
    path = tmp_path / CONFIG_NAME
    path.write_text("[generate]\nsede = 1\n")
    with pytest.raises(ConfigError, match=r"paragon.toml \[generate\]: unknown key\(s\) sede"):
        load_config(path)
    path.write_text("[generate]\nseed = 'zero'\n")
    with pytest.raises(ConfigError, match=r"seed = 'zero': expected int"):
        load_config(path)
    path.write_text("[generate]\nmin_objects = 9\nmax_objects = 5\n")
    with pytest.raises(ConfigError, match="min_objects=9 and max_objects=5"):
        load_config(path)


def test_toml_syntax_error_gives_line_and_column(tmp_path: Path) -> None:
    path = tmp_path / CONFIG_NAME
    path.write_text("[generate]\nseed = = 1\n")
    with pytest.raises(ConfigError, match=r"line 2, column"):
        load_config(path)


def test_paths_from_data_cannot_leave_the_workspace(tmp_path: Path) -> None:
    ws = init_workspace(tmp_path / "ws")
    assert ws.resolve("images/a.jpg") == ws.root / "images" / "a.jpg"
    for bad in ("../outside.jpg", "/etc/passwd", "images/../../x"):
        with pytest.raises(WorkspaceError, match="outside the workspace"):
            ws.resolve(bad)


def test_a_second_process_waits_for_the_database_then_says_who_holds_it(make_workspace) -> None:
    import subprocess
    import sys
    import time

    from paragon_data.workspace import WorkspaceError

    ws = make_workspace()
    holder = subprocess.Popen(
        [sys.executable, "-c", "import duckdb, sys, time; c = duckdb.connect(sys.argv[1]); print('held', flush=True); "
         "time.sleep(2); c.close()", str(ws.db_path)],
        stdout=subprocess.PIPE, text=True,
    )  # fmt: skip
    assert holder.stdout.readline().strip() == "held"
    with pytest.raises(WorkspaceError, match="held by another process"):
        with ws.connect(wait_s=0.2):
            pass
    started = time.monotonic()
    with ws.connect(read_only=True) as con:  # waits for the holder to let go
        assert con.execute("SELECT count(*) FROM schema_info").fetchone()[0] >= 1
    assert time.monotonic() - started > 0.5
    holder.wait(timeout=10)
