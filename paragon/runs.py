"""The DuckDB bookkeeping of training runs: ``training_runs``, ``training_log``, ``checkpoints``.

One row per run in ``training_runs`` (its recipe, model config, encoder, data selection,
parent, status and last step), one per logged window or validation in ``training_log``, one per
checkpoint kept on disk in ``checkpoints`` (docs/training.md, "The training tables"). Log rows
are buffered in memory and written with each checkpoint, so a run holds the database for one
short write at a time and the rows on disk always match a checkpoint that exists.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path

from paragon.checkpoint import workspace_path
from paragon.configuration_paragon import ParagonConfig
from paragon.data import DataSelection
from paragon.recipe import Recipe
from paragon_data.model_interface import Workspace


def now() -> datetime:
    """The current UTC time without a zone, as the tables store it."""
    return datetime.now(timezone.utc).replace(tzinfo=None)


@dataclass
class RunRecord:
    """One run's rows: where it is recorded and the log rows not yet written."""

    workspace: Workspace
    run_id: str
    rows: list[tuple] = field(default_factory=list)

    def start(
        self,
        recipe: Recipe,
        config: ParagonConfig,
        encoder_id: str,
        selection: DataSelection,
        parent: str | None,
        kind: str | None,
        n_examples: int,
        step: int,
    ) -> None:
        """Mark the run ``running`` from ``step`` (a resumed run drops its log rows past it)."""
        with self.workspace.connect() as con:
            con.execute("DELETE FROM training_log WHERE run_id = ? AND step > ?", [self.run_id, step])
            row = con.execute("SELECT created_at FROM training_runs WHERE run_id = ?", [self.run_id]).fetchone()
            con.execute(
                "INSERT OR REPLACE INTO training_runs VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                [
                    self.run_id,
                    kind or ("finetune" if parent else "train"),
                    json.dumps(recipe.to_dict(), sort_keys=True),
                    json.dumps(config.to_dict(), sort_keys=True),
                    encoder_id,
                    json.dumps({**selection.to_dict(), "val": dataclasses.asdict(recipe.data)}, sort_keys=True),
                    parent,
                    n_examples,
                    row[0] if row else now(),
                    now(),
                    step,
                    "running",
                ],
            )

    def log(self, step: int, phase: str, loss: float, parts: dict[str, float], lr: float, sps: float | None, t: float):
        """Buffer one ``training_log`` row (``phase`` ``train`` or ``val``)."""
        self.rows.append((self.run_id, step, phase, loss, json.dumps(parts), lr, sps, t, now()))

    def checkpoint(self, step: int, path: Path, train_loss: float, val_loss: float | None, best: bool, keep: int):
        """Record a checkpoint just written, with the buffered log rows; keep only the newest
        ``keep`` step files of the run (0 = all)."""
        with self.workspace.connect() as con:
            if self.rows:
                con.executemany("INSERT OR REPLACE INTO training_log VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)", self.rows)
                self.rows = []
            con.execute(
                "INSERT OR REPLACE INTO checkpoints VALUES (?, ?, ?, ?, ?, ?, ?)",
                [self.run_id, step, workspace_path(self.workspace, path), train_loss, val_loss, best, now()],
            )
            if keep:
                for old in sorted(path.parent.glob("step-*.pt"))[:-keep]:
                    old.unlink(missing_ok=True)
                    con.execute(
                        "DELETE FROM checkpoints WHERE run_id = ? AND path = ?",
                        [self.run_id, workspace_path(self.workspace, old)],
                    )
            con.execute(
                "UPDATE training_runs SET last_step = ?, updated_at = ? WHERE run_id = ?", [step, now(), self.run_id]
            )

    def finish(self, status: str, step: int) -> None:
        """The run's final status: ``finished``, ``stopped_early`` or ``time_limit``."""
        with self.workspace.connect() as con:
            con.execute(
                "UPDATE training_runs SET status = ?, last_step = ?, updated_at = ? WHERE run_id = ?",
                [status, step, now(), self.run_id],
            )
