"""The workspace: a folder the user owns, holding ``paragon.toml``, one DuckDB database and files.

Images, HIT batches, checkpoints and reports are files under the workspace that the database
points to by relative path. ``resolve`` is the one way to turn such a path back into a file: it
refuses any path that would leave the workspace, so paths read from data cannot escape it.
"""

from __future__ import annotations

import os
import re
import sys
import tempfile
import threading
import time
from contextlib import contextmanager
from dataclasses import dataclass
from datetime import datetime, timezone
from importlib import resources
from pathlib import Path
from typing import Iterator

import duckdb
import tomli_w

from paragon_data import __version__
from paragon_data.config import StorageConfig, WorkspaceConfig, as_dict, load_config

CONFIG_NAME = "paragon.toml"
DB_NAME = "paragon.duckdb"
FOLDERS = ("images", "hits", "checkpoints", "reports", "cache", "logs")
SCHEMA_VERSION = "2"
LOCK_WAIT_S = 120.0  # how long a command waits for another process's hold on the database
# Rows per row group of what paragon writes (DuckDB's default is 122,880). DuckDB scans a table
# one row group per thread and writes a transaction's full row groups straight to the file while
# it runs; smaller than the default, a 100K-row table of ingest or QC is scanned by every core and
# committed without a pass through the write-ahead log. DuckDB does not store this in the file, so
# every connection that may write sets it (``_open``; a read-only one writes nothing).
ROW_GROUP_SIZE = 32_768
ALIAS = "paragon"  # the workspace database's name on a connection (its default catalog)


class WorkspaceError(RuntimeError):
    """The workspace is missing, incomplete or asked to do something unsafe."""


class DatabaseBusy(WorkspaceError):
    """Another process holds the workspace database (DuckDB allows one process at a time)."""


@dataclass(frozen=True)
class Workspace:
    """Paths of one workspace and its validated configuration."""

    root: Path
    config: WorkspaceConfig

    @property
    def config_path(self) -> Path:
        return self.root / CONFIG_NAME

    @property
    def db_path(self) -> Path:
        return self.root / DB_NAME

    def resolve(self, relative: str | Path) -> Path:
        """The absolute path of ``relative`` inside the workspace; refuses paths that leave it."""
        candidate = (self.root / relative).resolve()
        if candidate != self.root and self.root not in candidate.parents:
            raise WorkspaceError(f"path {str(relative)!r} points outside the workspace {self.root}")
        return candidate

    def relative(self, path: Path) -> str:
        """``path`` relative to the workspace root, with forward slashes (as stored in the database)."""
        return self.resolve(path).relative_to(self.root).as_posix()

    @contextmanager
    def connect(self, read_only: bool = False, wait_s: float = LOCK_WAIT_S) -> Iterator[duckdb.DuckDBPyConnection]:
        """A connection to the workspace database, closed on exit.

        DuckDB lets one process at a time open the file; paragon's commands hold it only for
        short statements, so a second command (two trainings, a report during a run) waits up
        to ``wait_s`` seconds for the other to let go before it gives up. Within one process
        the database is opened once: a ``connect`` while another is open (``qc --with-model``
        loading tasks for the model, a report reading runs) gets its own cursor on the open
        database, with its own transactions, and the file is closed when the last one ends.
        """
        key = self.db_path.resolve()
        with _open_lock:
            held = _held.get(key)
            if held is None:
                held = _held[key] = _Held(_connect_waiting(key, read_only, wait_s), read_only)
            elif held.read_only and not read_only:
                raise WorkspaceError(
                    f"{self.db_path} is open read-only in this process, so it cannot be written here; "
                    "open it for writing in the outermost step"
                )
            held.users += 1
        con = None
        try:
            con = held.con.cursor()
            con.execute(f"USE {ALIAS}")
            yield con
        finally:
            if con is not None:
                con.close()
            with _open_lock:
                held.users -= 1
                if held.users == 0:
                    del _held[key]
                    held.con.close()


@dataclass
class _Held:
    """The database of one workspace file as this process has it open, and how many use it."""

    con: duckdb.DuckDBPyConnection
    read_only: bool
    users: int = 0


_held: dict[Path, _Held] = {}  # by database path: DuckDB refuses to attach one file twice in a process
_open_lock = threading.Lock()


def _open(path: Path, read_only: bool) -> duckdb.DuckDBPyConnection:
    """A connection whose default database is the workspace file at ``path``, attached with
    ``ROW_GROUP_SIZE``; spilled intermediates go beside it (``<file>.tmp``), as for a file opened
    directly."""
    con = duckdb.connect()
    try:
        con.execute("SET temp_directory = ?", [f"{path}.tmp"])
        option = "READ_ONLY" if read_only else f"ROW_GROUP_SIZE {ROW_GROUP_SIZE}"
        con.execute(f"ATTACH ? AS {ALIAS} ({option})", [str(path)])
        con.execute(f"USE {ALIAS}")
    except BaseException:
        con.close()
        raise
    return con


def fail_when_busy(enabled: bool = True) -> None:
    """Make every later connection of this process fail at once, instead of waiting, when another
    process holds the database (the CLI's ``--no-wait``)."""
    global _fail_when_busy
    _fail_when_busy = enabled


_fail_when_busy = False


def _holder(error: duckdb.IOException) -> str:
    """Who holds the database, from DuckDB's lock error: the process id, its command line and
    since when it runs (where ``/proc`` tells), e.g. "process 4242 (paragon-data train -w ws),
    running since 14:20:11 UTC"."""
    found = re.search(r"PID (\d+)", str(error))
    if not found:
        return "another process"
    pid = found.group(1)
    proc = Path("/proc") / pid
    try:
        program, *args = [a.decode(errors="replace") for a in (proc / "cmdline").read_bytes().split(b"\0") if a]
        command = " ".join([Path(program).name, *args])
        since = _process_start(proc)
    except (OSError, ValueError):  # gone, another system's /proc, or no command line (a zombie)
        return f"process {pid}"
    return f"process {pid} ({command}), running since {since:%Y-%m-%d %H:%M:%S} UTC"


def _process_start(proc: Path) -> datetime:
    """When the process of ``/proc/<pid>`` started (UTC): its start in clock ticks after boot."""
    fields = (proc / "stat").read_text().rsplit(")", 1)[1].split()
    ticks = int(fields[19])  # field 22 of proc(5); the first two fields precede the split
    boot = next(
        int(line.split()[1]) for line in Path("/proc/stat").read_text().splitlines() if line.startswith("btime")
    )
    return datetime.fromtimestamp(boot + ticks / os.sysconf("SC_CLK_TCK"), tz=timezone.utc)


def _connect_waiting(path: Path, read_only: bool, wait_s: float) -> duckdb.DuckDBPyConnection:
    """Open the database; while another process holds it, say who at once (on stderr) and retry
    until ``wait_s`` has passed, or fail at once after ``fail_when_busy``."""
    deadline = time.monotonic() + wait_s
    delay = 0.05
    told = False
    while True:
        try:
            return _open(path, read_only)
        except duckdb.IOException as error:
            if "lock" not in str(error).lower():
                raise WorkspaceError(f"{path} cannot be opened as the workspace database: {error}") from error
            holder = _holder(error)
            if _fail_when_busy:
                raise DatabaseBusy(
                    f"{path} is held by {holder}; wait for it to finish (run without --no-wait to wait "
                    f"up to {wait_s:g} s) or stop it"
                ) from error
            if time.monotonic() >= deadline:
                raise DatabaseBusy(
                    f"{path} is still held by {holder} after {wait_s:g} s; wait for it to finish or stop it"
                ) from error
            if not told:
                note = f"waiting: {path} is held by {holder}; waiting up to {wait_s:g} s for it"
                print(f"{note} (paragon-data --no-wait COMMAND fails at once instead)", file=sys.stderr, flush=True)
                told = True
            time.sleep(delay)
            delay = min(1.0, delay * 2)


def table_exists(con: duckdb.DuckDBPyConnection, name: str) -> bool:
    """Whether the workspace database has table or view ``name`` (temporary ones do not count)."""
    row = con.execute(
        "SELECT count(*) FROM information_schema.tables "
        "WHERE table_name = ? AND table_schema = 'main' AND table_catalog = current_database()",
        [name],
    ).fetchone()
    return bool(row and row[0])


def init_workspace(root: Path, images: str | None = None) -> Workspace:
    """Create (or complete) a workspace at ``root``; an existing config and database are kept.

    ``images``: where a new workspace keeps its images (``[storage] images``: "" for its images/
    folder, or a URI such as ``s3://bucket/prefix``); an existing workspace must already say the same.
    """
    root = root.resolve()
    if root.exists() and not root.is_dir():
        raise WorkspaceError(f"{root} is a file: a workspace is a folder; give a new or existing folder")
    config = WorkspaceConfig() if images is None else WorkspaceConfig(storage=StorageConfig(images=images))
    config_path = root / CONFIG_NAME
    if config_path.exists():
        _check_same_images(config_path, images)
    root.mkdir(parents=True, exist_ok=True)
    for folder in FOLDERS:
        (root / folder).mkdir(exist_ok=True)
    if not config_path.exists():
        atomic_write_text(config_path, config_text(config))
    workspace = Workspace(root=root, config=load_config(config_path))
    with workspace.connect() as con:
        apply_schema(con)
    return workspace


def open_workspace(root: Path) -> Workspace:
    """Open the workspace at ``root``, or say how to make one."""
    root = root.resolve()
    if not (root / CONFIG_NAME).is_file() or not (root / DB_NAME).is_file():
        raise WorkspaceError(
            f"{root} is not a paragon workspace (no {CONFIG_NAME} or {DB_NAME}); "
            f"create one with: paragon-data init {root}"
        )
    workspace = Workspace(root=root, config=load_config(root / CONFIG_NAME))
    with workspace.connect() as con:
        apply_schema(con)
    return workspace


def apply_schema(con: duckdb.DuckDBPyConnection) -> None:
    """Create missing tables and record the schema and package versions.

    Each stage owns one file in ``paragon_data/schema/``, applied in name order; every
    statement is idempotent, so opening an older workspace adds the tables it lacks.
    """
    folder = resources.files("paragon_data").joinpath("schema")
    for name in sorted(entry.name for entry in folder.iterdir() if entry.name.endswith(".sql")):
        con.execute(folder.joinpath(name).read_text(encoding="utf-8"))
    con.execute(
        "INSERT OR REPLACE INTO schema_info VALUES ('schema_version', ?), ('paragon_version', ?)",
        [SCHEMA_VERSION, __version__],
    )


def _check_same_images(config_path: Path, images: str | None) -> None:
    """Refuse to re-initialise a workspace with another image store than its ``paragon.toml`` names."""
    kept = load_config(config_path).storage.images
    if images is not None and images != kept:
        raise WorkspaceError(
            f"{config_path} keeps images at {kept or 'the images/ folder'!r}, not {images!r}: "
            "to move them, copy the files, then edit [storage] images there"
        )


def config_text(config: WorkspaceConfig) -> str:
    """A ``paragon.toml`` holding every value of ``config``, ready to edit."""
    header = "# paragon workspace configuration: edit values, then re-run the stage.\n\n"
    return header + tomli_w.dumps(as_dict(config))


def atomic_write_text(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` so that readers see the old file or the new one, never half."""
    atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write ``data`` to a temporary file beside ``path``, then rename it into place."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as handle:
            handle.write(data)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
