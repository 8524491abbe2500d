"""Fine-tuning a pretrained checkpoint on collected instructions, with its lineage recorded.

```python
from paragon.finetune import finetune
result = finetune(workspace, "pretrain-1a2b3c4d", recipe="human")      # or source="collected"
result.run_id, result.checkpoint, result.parent
```

The recipe (default ``finetune/human.toml``) reads the approved collected instructions of the
frozen human split (``paragon-data split``): its ``train`` side trains, its ``val`` side gives the
validation loss that stops the run early (``eval_every`` / ``patience``; ``best.pt`` is the best).
The model starts from the parent's weights and config (``paragon.training.train(parent=...)``).
What made the new checkpoint is recorded in ``training_runs`` (``kind = 'finetune'``,
``parent_checkpoint``, ``data_selection`` with the validation settings, ``recipe``) and in every
checkpoint file.

Sources: ``human`` (people only, view ``human_instructions``), ``collected`` (people and the
simulated crowd, view ``collected_instructions``) or ``simulated`` (the simulated crowd only).

**Re-running is safe.** The run id is a hash of the recipe, the parent and the data selection,
as for training: finetuning the same parent with the same recipe again returns the finished run
without training; an interrupted one continues with ``resume=True``.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

from paragon.checkpoint import PRETRAINED, PRETRAINED_PATH, resolve_checkpoint, torch_load, workspace_path
from paragon.data import count_instructions
from paragon.recipe import Recipe, load_recipe
from paragon.training import TrainResult, train
from paragon_data.model_interface import Workspace, table_exists

COLLECTED_SOURCES = ("human", "collected", "simulated")
DONE = ("finished", "stopped_early")


@dataclass
class FinetuneResult:
    """What ``finetune`` did (``training`` is None when the run had already finished)."""

    run_id: str
    checkpoint: Path
    parent: str  # workspace-relative path of the parent checkpoint
    recipe: Recipe
    n_train: int
    n_val: int
    already_done: bool
    training: TrainResult | None
    notes: list[str] = field(default_factory=list)


def check_collected_data(workspace: Workspace, recipe: Recipe) -> tuple[int, int, list[str]]:
    """(training examples, validation examples, notes) of a fine-tuning recipe, or a clear error.

    Raises ValueError when there is no human split yet, or when the chosen split of the chosen
    source is empty (saying which source does hold data, e.g. only the simulated crowd's).
    """
    data = recipe.data
    notes: list[str] = []
    if data.source in COLLECTED_SOURCES:
        with workspace.connect(read_only=True) as con:
            has_split = table_exists(con, "human_split_scenes") and bool(
                con.execute("SELECT count(*) FROM human_split_scenes").fetchone()[0]
            )
            by_source = (
                dict(
                    con.execute(
                        "SELECT source, count(*) FROM collected_instructions WHERE split = ? GROUP BY 1",
                        [data.split],
                    ).fetchall()
                )
                if has_split and table_exists(con, "collected_instructions")
                else {}
            )
        if not has_split:
            raise ValueError(
                "no human split in this workspace yet: run paragon-data split first (after ingest and qc); "
                "with only the simulated crowd's answers run paragon-data split --include-simulated "
                "and fine-tune with --source collected"
            )
    else:
        by_source = {}
    n_train = count_instructions(workspace, data.selection())
    if not n_train:
        if data.source == "human" and by_source.get("simulated"):
            raise ValueError(
                f"the human split's {data.split!r} side holds no approved instructions written by people, but "
                f"{by_source['simulated']} from the simulated crowd: fine-tune on them with --source collected"
            )
        raise ValueError(
            f"no approved {data.source} instructions in the {data.split!r} split to fine-tune on "
            "(paragon-data ingest, qc and split make them)"
        )
    n_val = 0
    val = data.val_selection()
    if val is not None:
        n_val = count_instructions(workspace, val)
        if not n_val:
            notes.append(f"no {data.source} instructions in the {data.val_split!r} split: no early stopping")
        elif not recipe.train.eval_every:
            notes.append("train.eval_every = 0: the validation split is not used (no early stopping)")
    return n_train, n_val, notes


def planned_run_id(workspace: Workspace, recipe: Recipe, parent: str | Path, run_name: str | None = None) -> str:
    """The run id ``train`` will use for this recipe and parent (as ``paragon.training.plan_run`` derives it)."""
    parent_rel = workspace_path(workspace, resolve_checkpoint(workspace, parent))
    return run_name or f"{recipe.name}-{recipe.identity(parent_rel, recipe.data.selection())}"


def finished_run(workspace: Workspace, run_id: str, max_steps: int) -> tuple[str, int] | None:
    """(status, last step) of ``run_id`` when it is done (stopped early, or reached ``max_steps``)."""
    with workspace.connect(read_only=True) as con:
        row = con.execute("SELECT status, last_step FROM training_runs WHERE run_id = ?", [run_id]).fetchone()
    if row is None or row[0] not in DONE:
        return None
    if row[0] == "stopped_early" or row[1] >= max_steps:
        return row[0], int(row[1])
    return None


def finetune(
    workspace: Workspace,
    parent: str | Path,
    recipe: str | Path | Recipe = "human",
    overrides: Sequence[str] = (),
    *,
    source: str | None = None,
    max_steps: int | None = None,
    device: str | None = None,
    batch_size: int | None = None,
    seed: int | None = None,
    resume: bool = False,
    run_name: str | None = None,
    progress: bool = True,
    console: Any = None,
    encoders: Any = None,
) -> FinetuneResult:
    """Fine-tune ``parent`` (a checkpoint file, run folder or run id) with ``recipe``; see the module doc.

    Args:
        recipe: a recipe, a recipe file, or the name of a shipped one (``human``).
        overrides: ``section.key=value`` strings applied to the recipe.
        source: replaces ``[data] source`` (``human``, ``collected``, ``simulated``).
        max_steps, device, batch_size, seed: replace the ``[train]`` values.
        resume: continue an interrupted run from its latest checkpoint.
    """
    loaded = recipe if isinstance(recipe, Recipe) else load_recipe(recipe, overrides)
    if isinstance(recipe, Recipe) and overrides:
        raise ValueError("overrides apply to a recipe name or file, not to a Recipe object")
    if source is not None:
        loaded = dataclasses.replace(loaded, data=dataclasses.replace(loaded.data, source=source))
    loaded = loaded.with_overrides(max_steps=max_steps, device=device, batch_size=batch_size, seed=seed)
    parent_path = resolve_checkpoint(workspace, parent)
    parent_rel = workspace_path(workspace, parent_path)
    n_train, n_val, notes = check_collected_data(workspace, loaded)
    run_id = planned_run_id(workspace, loaded, parent_path, run_name)
    done = finished_run(workspace, run_id, loaded.train.max_steps)
    if done is not None:
        notes.append(f"run {run_id} is already {done[0].replace('_', ' ')} at step {done[1]}: nothing to do")
        return FinetuneResult(
            run_id, resolve_checkpoint(workspace, run_id), parent_rel, loaded, n_train, n_val, True, None, notes
        )
    result = train(
        workspace,
        loaded,
        resume=resume,
        parent=parent_path,
        kind="finetune",
        run_name=run_name,
        progress=progress,
        console=console,
        encoders=encoders,
    )
    return FinetuneResult(result.run_id, result.checkpoint, parent_rel, loaded, n_train, n_val, False, result, notes)


def lineage(workspace: Workspace, run_id: str) -> list[dict[str, Any]]:
    """The run and its ancestors (parent checkpoint's run, its parent ...), newest first."""
    chain: list[dict[str, Any]] = []
    seen: set[str] = set()
    current: str | None = run_id
    with workspace.connect(read_only=True) as con:
        while current and current not in seen:
            seen.add(current)
            row = con.execute(
                "SELECT run_id, kind, parent_checkpoint, CAST(data_selection AS VARCHAR), last_step, status "
                "FROM training_runs WHERE run_id = ?",
                [current],
            ).fetchone()
            if row is None:
                chain += [shipped_run()] if current == PRETRAINED else []
                break
            chain.append(
                dict(zip(("run_id", "kind", "parent_checkpoint", "data_selection", "last_step", "status"), row))
            )
            current = run_of_checkpoint(con, row[2]) if row[2] else None
    return chain


def shipped_run() -> dict[str, Any]:
    """The shipped checkpoint as a lineage entry: where its run came from, from the file itself."""
    state = torch_load(PRETRAINED_PATH)
    return {
        "run_id": PRETRAINED,
        "kind": "shipped",
        "parent_checkpoint": None,
        "data_selection": json.dumps(state["data_selection"]),
        "last_step": state["step"],
        "status": f"shipped (run {state['exported_from']['run_id']})",
    }


def run_of_checkpoint(con: Any, checkpoint: str) -> str | None:
    """The training run a workspace-relative checkpoint path belongs to (its folder under
    checkpoints/); the shipped checkpoint is its own run, ``pretrained``."""
    if checkpoint == PRETRAINED:
        return PRETRAINED
    row = con.execute("SELECT run_id FROM checkpoints WHERE path = ? LIMIT 1", [checkpoint]).fetchone()
    if row:
        return row[0]
    parts = Path(checkpoint).parts
    if len(parts) >= 3 and parts[-3] == "checkpoints":
        return parts[-2]
    return None


__all__ = [
    "FinetuneResult",
    "check_collected_data",
    "finetune",
    "finished_run",
    "lineage",
    "planned_run_id",
    "run_of_checkpoint",
]
