"""Checkpoints: the file a run writes at its steps, how a name finds one, how one loads.

A checkpoint is a ``torch.save`` of plain containers: ``format`` (``CHECKPOINT_FORMAT``), the
model's ``model_state`` and ``model_config``, the resolved ``recipe``, ``encoder_id``,
``data_selection``, ``run_id``, ``step``, the optimiser state and the losses, so that a run can
be resumed and a model rebuilt from the file alone (docs/training.md, "Runs, checkpoints and
resumption"). Files are written atomically (a temporary file, then a rename).

The package ships one checkpoint, the shipped recipe trained on 20K+ generated tasks
(``paragon/pretrained/``, its model card beside it): the name ``pretrained`` means it wherever a
checkpoint is asked for (``finetune --from pretrained``, ``evaluate -c pretrained``), and a
workspace records it by that name, so run ids and lineage do not depend on where the package is
installed. ``export_weights`` writes such a file from any checkpoint: the weights and what made
them, without the optimiser's state.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

import torch

from paragon.configuration_paragon import ParagonConfig
from paragon.recipe import check_inference_fields
from paragon_data.model_interface import Workspace, WorkspaceError

CHECKPOINT_FORMAT = "paragon-checkpoint/1"
PRETRAINED = "pretrained"  # the name of the shipped checkpoint
PRETRAINED_PATH = Path(__file__).resolve().parent / "pretrained" / "paragon-pretrain.pt"
# What a checkpoint holds only to resume its run: left out of exported weights.
RESUME_ONLY = ("optimizer_state", "train_state", "best_val", "bad_evals")
# Parameters (by name prefix) a fine-tuning recipe may add to a parent that lacks them: each is
# the identity when new, so the child starts out computing exactly the parent's function.
ADDABLE_PARTS = ("relation_adapter.", "grounding.position.", "parser.mpnn.words.")


@dataclass
class Checkpoint:
    """A loaded checkpoint: the model (eval mode) and what made it."""

    path: Path
    model: torch.nn.Module
    config: ParagonConfig
    step: int
    run_id: str
    recipe: dict[str, Any]
    encoder_id: str
    data_selection: dict[str, Any]
    state: dict[str, Any]


def torch_load(path: Path, device: str | torch.device = "cpu") -> dict[str, Any]:
    # Checkpoints hold plain containers, tensors and numpy RNG state: weights_only would refuse the latter.
    return torch.load(path, map_location=device, weights_only=False)


def resolve_checkpoint(workspace: Workspace, spec: str | Path) -> Path:
    """A checkpoint file from a path, a run folder, or a run id (``RUN``, ``RUN/best``, ``RUN/last``).

    A run or its folder means its ``best.pt`` when it validated, else its latest step;
    ``pretrained`` means the shipped checkpoint (``PRETRAINED_PATH``).
    """
    if str(spec) == PRETRAINED:
        if not PRETRAINED_PATH.is_file():
            raise ValueError(f"the shipped checkpoint is missing from this install ({PRETRAINED_PATH})")
        return PRETRAINED_PATH
    spec_path = Path(spec)
    candidates = [spec_path, workspace.root / spec_path, workspace.root / "checkpoints" / spec_path]
    which = None
    if spec_path.name in ("best", "last") and not spec_path.suffix:
        which = spec_path.name
        candidates += [workspace.root / "checkpoints" / spec_path.parent]
    for candidate in candidates:
        if candidate.is_file():
            return candidate.resolve()
        if candidate.is_dir():
            best = candidate / "best.pt"
            steps = sorted(candidate.glob("step-*.pt"))
            if which != "last" and best.is_file():
                return best.resolve()
            if steps and which != "best":
                return steps[-1].resolve()
    raise ValueError(f"no checkpoint {str(spec)!r} (a .pt file, a run folder under checkpoints/, or a run id)")


def checkpoint_state_of(path: Path, device: str | torch.device = "cpu") -> dict[str, Any]:
    """The plain contents of a checkpoint file; anything but a paragon checkpoint is refused."""
    state = torch_load(path, device)
    if state.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{path} is not a paragon checkpoint (format {state.get('format')!r})")
    return state


def load_checkpoint(path: str | Path, device: str = "cpu", inference: Mapping[str, Any] | None = None) -> Checkpoint:
    """Rebuild the model of a checkpoint file, in eval mode on ``device``; ``inference``
    overrides fields of its config that only change how it infers (``INFERENCE_FIELDS``)."""
    from paragon.modeling_paragon import ParagonModel

    path = Path(path)
    state = checkpoint_state_of(path, device)
    config = ParagonConfig.from_dict(state["model_config"])
    if inference:
        check_inference_fields(inference)
        config = config.replace(**inference)
    model = ParagonModel(config)
    try:
        model.load_state_dict(state["model_state"])
    except RuntimeError as error:
        made_by = state.get("paragon_version", "?")
        raise ValueError(
            f"{path}: its weights do not fit this version's model (made by paragon {made_by}): {error}"
        ) from error
    model.to(device).eval()
    return Checkpoint(
        path=path,
        model=model,
        config=config,
        step=int(state["step"]),
        run_id=state["run_id"],
        recipe=state["recipe"],
        encoder_id=state["encoder_id"],
        data_selection=state["data_selection"],
        state=state,
    )


def write_checkpoint(state: dict[str, Any], path: Path, best: bool) -> None:
    """``state`` to ``path`` atomically, and to ``best.pt`` beside it when ``best``."""
    for target in (path, path.parent / "best.pt") if best else (path,):
        tmp = target.with_suffix(".pt.tmp")
        torch.save(state, tmp)
        os.replace(tmp, target)


def load_parent(model: torch.nn.Module, state: Mapping[str, torch.Tensor], parent: str | None) -> None:
    """The parent checkpoint's weights into ``model``; parts of ``ADDABLE_PARTS`` that the
    parent lacks keep their (identity) initialisation. Anything else that does not fit is an error."""
    try:
        missing, unexpected = model.load_state_dict(state, strict=False)
    except RuntimeError as error:
        raise ValueError(
            f"the parent checkpoint {parent} does not fit the model the recipe describes "
            f"(a [model] override changes its shape?): {error}"
        ) from error
    missing = [k for k in missing if not k.startswith(ADDABLE_PARTS)]
    if missing or unexpected:
        raise ValueError(
            f"the parent checkpoint {parent} does not fit the model the recipe describes "
            f"(a [model] override adds or removes a part?): missing {missing or 'nothing'}, "
            f"unexpected {unexpected or 'nothing'}"
        )


def export_weights(source: Path, target: Path, run_id: str) -> dict[str, Any]:
    """Write ``source``'s weights and what made them to ``target`` (atomically), named ``run_id``,
    without the state that only resumes a run; returns what was written."""
    state = checkpoint_state_of(source)
    exported = {k: v for k, v in state.items() if k not in RESUME_ONLY}
    exported.update(run_id=run_id, exported_from={"run_id": state["run_id"], "step": state["step"]})
    target.parent.mkdir(parents=True, exist_ok=True)
    write_checkpoint(exported, target, best=False)
    return exported


def workspace_path(workspace: Workspace, path: Path) -> str:
    """``path`` relative to the workspace when inside it (as stored in the database), else
    absolute; the shipped checkpoint by its name, ``pretrained``."""
    if Path(path).resolve() == PRETRAINED_PATH:
        return PRETRAINED
    try:
        return workspace.relative(path)
    except WorkspaceError:
        return str(Path(path).resolve())
