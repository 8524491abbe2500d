"""Batched training of the ParaGon model from a recipe, with checkpoints, resumption and a log.

A **recipe** (``finetune/*.toml``) holds everything a run needs beside the workspace:

```toml
name = "pretrain"            # runs are named <name>-<hash of what defines them>
[data]                       # paragon.data.DataSelection, plus where validation comes from
split = "train"              # "all" for every split
source = "template"
limit = 0
val_split = "val"            # a split of the same source used for validation ("" for none)
val_fraction = 0.0           # or: hold out this share of the training scenes
[train]                      # TrainConfig: optimiser, schedule, cadence, device, seed
[model]                      # overrides of paragon.configuration_paragon.ParagonConfig
```

``load_recipe(name_or_path, overrides)`` resolves a file path or a recipe name shipped in the
``finetune`` package, applies ``section.key=value`` overrides and validates. The resolved recipe,
the model config, the encoder id and the data selection go into every checkpoint and into
``training_runs``; the loss log into ``training_log`` (docs/training.md).

**Determinism and resumption.** A run is identified by the hash of its recipe without the
settings that do not change what is learned per step (``max_steps``, ``device``, cadence), its
parent checkpoint and its data selection; re-running with ``resume=True`` continues from the
run's latest checkpoint. Batch ``s`` is drawn from the permutation of epoch ``e`` seeded by
(seed, e), and the random draws of step ``s`` (particles, resampling) come from a
``torch.Generator`` seeded by (seed, s): a resumed run takes the same batches and draws as an
uninterrupted one.

**Several machines or GPUs**: started with ``torchrun``, each process trains on its share of
every batch inside ``DistributedDataParallel``; rank 0 alone writes checkpoints and the log.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import random
import time
import tomllib
from contextlib import contextmanager, nullcontext
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping, Sequence

import numpy as np
import torch

from paragon.cache import Encoders, attach_features
from paragon.configuration_paragon import INFERENCE_FIELDS, ParagonConfig
from paragon.data import DataSelection, Example, collate, load_selection
from paragon_data.model_interface import Workspace, WorkspaceError, __version__

CHECKPOINT_FORMAT = "paragon-checkpoint/1"
# The model's parts by attribute of ``ParagonModel`` (``train.freeze`` names them); a part the
# config leaves out (no crop CNN with CLIP, no parser without soft parsing) freezes nothing.
MODEL_PARTS = ("crop_cnn", "parser", "relation_adapter", "grounding", "gnn", "relation_head")
# Parameters (by name prefix) a fine-tuning recipe may add to a parent that lacks them: each is
# the identity when new, so the child starts out computing exactly the parent's function.
ADDABLE_PARTS = ("relation_adapter.", "grounding.position.", "parser.mpnn.words.")
# Settings that change neither the batches nor the updates of a step: not part of a run's identity.
NON_IDENTITY = (
    "max_steps", "max_minutes", "device", "num_threads", "log_every", "checkpoint_every", "keep_checkpoints",
)  # fmt: skip


# --------------------------------------------------------------------------------------------
# Recipes


@dataclass(frozen=True)
class DataRecipe:
    """Which examples train the model and which validate it (``[data]``).

    ``rehearsal`` is the share of every batch drawn from the structured training data (template
    instructions of the train split, HIT scenes left out): a fine-tune then keeps practising what
    pretraining taught while it adapts to human instructions (0 = off).
    """

    split: str = "train"
    source: str = "template"
    limit: int = 0
    exclude_hit_scenes: bool = False
    val_split: str = ""
    val_fraction: float = 0.0
    rehearsal: float = 0.0

    def __post_init__(self) -> None:
        for name in ("val_fraction", "rehearsal"):
            if not 0.0 <= getattr(self, name) < 1.0:
                raise ValueError(f"data.{name}={getattr(self, name)}: expected a fraction in [0, 1)")
        if self.val_split and self.val_fraction:
            raise ValueError("data.val_split and data.val_fraction: choose one source of validation data")
        self.selection()

    def selection(self) -> DataSelection:
        return DataSelection(
            split=None if self.split == "all" else self.split,
            source=self.source,
            limit=self.limit,
            exclude_hit_scenes=self.exclude_hit_scenes,
        )

    def rehearsal_selection(self) -> DataSelection | None:
        return DataSelection(split="train", exclude_hit_scenes=True) if self.rehearsal else None

    def val_selection(self) -> DataSelection | None:
        if not self.val_split:
            return None
        return DataSelection(
            split=self.val_split, source=self.source, limit=0, exclude_hit_scenes=self.exclude_hit_scenes
        )


@dataclass(frozen=True)
class TrainConfig:
    """Optimisation and bookkeeping (``[train]``).

    Attributes:
        max_steps: optimiser steps of the run (a resumed run stops there too).
        max_minutes: a wall-clock budget for this invocation (0 = none): the run stops after the
            step that exceeds it, writes a checkpoint and is marked ``time_limit``; ``resume``
            continues it. The schedule still follows ``max_steps``.
        batch_size: examples per step (padded and masked, not one at a time).
        lr, betas, weight_decay: Adam's.
        schedule: ``constant`` or ``cosine`` (decay to ``lr * min_lr_ratio`` at ``max_steps``),
            after ``warmup_steps`` of linear warm-up.
        grad_clip: clip the gradient norm to this (0 = off).
        log_every: steps per ``training_log`` row (the mean of the window).
        checkpoint_every: steps between checkpoints (one is always written at the end).
        eval_every: steps between validation losses (0 = none); ``patience`` evaluations without
            improvement stop the run early (0 = never); the best one is kept as ``best.pt``.
        keep_checkpoints: newest step checkpoints kept on disk (0 = all); ``best.pt`` is kept.
        seed: the run seed (data order, particle draws, initial weights).
        device: ``cpu``, ``cuda``, ``cuda:1`` ...; num_threads: torch CPU threads (0 = default).
        freeze: parts of the model whose weights the run leaves as they are (``MODEL_PARTS``),
            e.g. ``["gnn", "crop_cnn"]`` to fine-tune only how instructions are read.
        unfreeze: sub-modules of frozen parts that the run trains all the same, by their dotted
            name, e.g. ``["gnn.edge_fwd", "gnn.edge_rev"]``: the GNN's reading of relations.
        ema: decay of an exponential moving average of the trained weights (0 = off). With it on,
            validation, ``best.pt`` and every checkpoint's ``model_state`` are the average (what is
            evaluated); the raw weights travel as ``train_state`` so that ``resume`` continues them.
            It is for noisy runs at a constant or high learning rate; on the human fine-tune with the
            cosine decay it changed nothing (docs/report.md).
    """

    max_steps: int = 2000
    max_minutes: float = 0.0
    batch_size: int = 32
    lr: float = 1e-3
    betas: tuple[float, float] = (0.9, 0.999)
    weight_decay: float = 0.0
    schedule: str = "cosine"
    warmup_steps: int = 100
    min_lr_ratio: float = 0.05
    grad_clip: float = 1.0
    log_every: int = 10
    checkpoint_every: int = 500
    eval_every: int = 0
    patience: int = 0
    keep_checkpoints: int = 3
    seed: int = 0
    device: str = "cpu"
    num_threads: int = 0
    freeze: tuple[str, ...] = ()
    unfreeze: tuple[str, ...] = ()
    ema: float = 0.0

    def __post_init__(self) -> None:
        unknown = sorted(set(self.freeze) - set(MODEL_PARTS))
        if unknown:
            raise ValueError(f"train.freeze: unknown part(s) {', '.join(unknown)}; parts: {', '.join(MODEL_PARTS)}")
        loose = [name for name in self.unfreeze if name.split(".")[0] not in self.freeze or "." not in name]
        if loose:
            raise ValueError(
                f"train.unfreeze: {', '.join(loose)} is not a sub-module of a frozen part "
                f"(freeze = {list(self.freeze)}); name it as part.sub, e.g. gnn.edge_fwd"
            )
        for name in ("max_steps", "batch_size", "log_every", "checkpoint_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"train.{name}={getattr(self, name)}: expected >= 1")
        for name in ("warmup_steps", "eval_every", "patience", "keep_checkpoints", "num_threads"):
            if getattr(self, name) < 0:
                raise ValueError(f"train.{name}={getattr(self, name)}: expected >= 0")
        if self.max_minutes < 0:
            raise ValueError(f"train.max_minutes={self.max_minutes}: expected >= 0 (0 = no time limit)")
        if self.lr <= 0 or self.weight_decay < 0 or self.grad_clip < 0:
            raise ValueError("train.lr > 0, train.weight_decay >= 0 and train.grad_clip >= 0")
        if self.schedule not in ("constant", "cosine"):
            raise ValueError(f"train.schedule={self.schedule!r}: expected 'constant' or 'cosine'")
        if not 0.0 <= self.ema < 1.0:
            raise ValueError(f"train.ema={self.ema}: expected a decay in [0, 1) (0 = no weight average)")
        if not 0.0 <= self.min_lr_ratio <= 1.0:
            raise ValueError(f"train.min_lr_ratio={self.min_lr_ratio}: expected a fraction in [0, 1]")
        if len(self.betas) != 2 or not all(0.0 <= b < 1.0 for b in self.betas):
            raise ValueError(f"train.betas={self.betas}: expected two values in [0, 1)")
        if not (self.device == "cpu" or self.device.startswith("cuda") or self.device == "mps"):
            raise ValueError(f"train.device={self.device!r}: expected 'cpu', 'cuda', 'cuda:N' or 'mps'")

    def lr_at(self, step: int) -> float:
        """The learning rate of optimiser step ``step`` (0-based)."""
        if self.warmup_steps and step < self.warmup_steps:
            return self.lr * (step + 1) / self.warmup_steps
        if self.schedule == "constant":
            return self.lr
        span = max(1, self.max_steps - self.warmup_steps)
        progress = min(1.0, (step - self.warmup_steps) / span)
        low = self.lr * self.min_lr_ratio
        return low + (self.lr - low) * 0.5 * (1.0 + math.cos(math.pi * progress))


@dataclass(frozen=True)
class Recipe:
    """A training recipe: name, data, optimisation and model overrides, as loaded from TOML."""

    name: str
    description: str = ""
    data: DataRecipe = field(default_factory=DataRecipe)
    train: TrainConfig = field(default_factory=TrainConfig)
    model: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not self.name or not all(c.isalnum() or c in "-_." for c in self.name):
            raise ValueError(f"recipe name {self.name!r}: use letters, digits, '-', '_' or '.'")
        self.model_config()

    def model_config(self, base: ParagonConfig | None = None) -> ParagonConfig:
        """``base`` (default: ParagonConfig()) with this recipe's ``[model]`` overrides."""
        values = (base or ParagonConfig()).to_dict()
        values.update(self.model)
        return ParagonConfig.from_dict(values)

    def to_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "description": self.description,
            "data": dataclasses.asdict(self.data),
            "train": {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(self.train).items()},
            "model": dict(self.model),
        }

    @classmethod
    def from_dict(cls, values: dict[str, Any], where: str = "recipe") -> "Recipe":
        known = {"name", "description", "data", "train", "model"}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ValueError(f"{where}: unknown key(s) {', '.join(unknown)}; known: {', '.join(sorted(known))}")
        if "name" not in values:
            raise ValueError(f"{where}: a recipe needs a name")
        try:
            return cls(
                name=values["name"],
                description=values.get("description", ""),
                data=_section(DataRecipe, values.get("data", {}), f"{where} [data]"),
                train=_section(TrainConfig, values.get("train", {}), f"{where} [train]"),
                model=dict(values.get("model", {})),
            )
        except (TypeError, ValueError) as error:
            raise ValueError(f"{where}: {error}") from error

    def with_overrides(self, **overrides: Any) -> "Recipe":
        """A copy with ``[train]`` values replaced, e.g. ``max_steps=2, device='cuda'`` (None = keep)."""
        given = {k: v for k, v in overrides.items() if v is not None}
        return dataclasses.replace(self, train=dataclasses.replace(self.train, **given)) if given else self

    def identity(self, parent: str | None, selection: DataSelection) -> str:
        """A short hash of what defines the run's learning (see the module doc)."""
        data = self.to_dict()
        data["train"] = {k: v for k, v in data["train"].items() if k not in NON_IDENTITY}
        data.pop("description")
        blob = json.dumps({"recipe": data, "parent": parent, "data": selection.to_dict()}, sort_keys=True)
        return hashlib.sha1(blob.encode()).hexdigest()[:8]


def _section(cls: type, values: dict[str, Any], where: str) -> Any:
    known = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(values) - set(known))
    if unknown:
        raise ValueError(f"{where}: unknown key(s) {', '.join(unknown)}; known: {', '.join(known)}")
    defaults = cls()
    clean = {}
    for key, value in values.items():
        default = getattr(defaults, key)
        if isinstance(default, tuple):
            value = tuple(value)
        elif isinstance(default, float) and isinstance(value, int) and not isinstance(value, bool):
            value = float(value)
        elif type(value) is not type(default):
            raise ValueError(f"{where}.{key} = {value!r}: expected {type(default).__name__}")
        clean[key] = value
    return cls(**clean)


def recipe_path(name_or_path: str | Path) -> Path | Any:
    """A recipe file: an existing path, or a name (with or without ``.toml``) in the ``finetune`` package."""
    path = Path(name_or_path)
    if path.is_file():
        return path
    from finetune import recipes

    name = path.name if path.name.endswith(".toml") else f"{path.name}.toml"
    shipped = recipes().joinpath(name)
    if shipped.is_file():
        return shipped
    available = sorted(p.name for p in recipes().iterdir() if p.name.endswith(".toml"))
    raise ValueError(f"no recipe {str(name_or_path)!r}: not a file, and the shipped recipes are {', '.join(available)}")


def parse_override(text: str) -> tuple[str, str, Any]:
    """``section.key=value`` (value in TOML syntax, bare words as strings) -> (section, key, value)."""
    if "=" not in text or "." not in text.split("=", 1)[0]:
        raise ValueError(f"override {text!r}: expected section.key=value, e.g. model.num_particles=16")
    dotted, raw = text.split("=", 1)
    section, key = dotted.strip().split(".", 1)
    try:
        value = tomllib.loads(f"v = {raw.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw.strip()
    return section, key, value


def check_inference_fields(names: Iterable[str]) -> None:
    """Raise unless every name is an inference setting (``INFERENCE_FIELDS``)."""
    learnt = sorted(set(names) - set(INFERENCE_FIELDS))
    if learnt:
        raise ValueError(
            f"{', '.join(learnt)}: not an inference setting; evaluation may change only {', '.join(INFERENCE_FIELDS)}"
        )


def inference_overrides(overrides: Sequence[str]) -> dict[str, Any]:
    """``model.key=value`` overrides of a checkpoint's inference settings (for ``evaluate``),
    checked as they are read, so a script fails before its work rather than after it."""
    out = {}
    for text in overrides:
        section, key, value = parse_override(text)
        if section != "model":
            raise ValueError(f"override {text!r}: evaluation overrides model settings only (model.key=value)")
        out[key] = value
    check_inference_fields(out)
    return out


def load_recipe(name_or_path: str | Path, overrides: Sequence[str] = ()) -> Recipe:
    """Read a recipe (path or shipped name), apply ``section.key=value`` overrides, validate."""
    source = recipe_path(name_or_path)
    try:
        values = tomllib.loads(source.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as error:
        raise ValueError(f"recipe {source}: {error}") from error
    for text in overrides:
        section, key, value = parse_override(text)
        if section not in ("data", "train", "model"):
            raise ValueError(f"override {text!r}: the section must be data, train or model")
        values.setdefault(section, {})[key] = value
    return Recipe.from_dict(values, where=f"recipe {source}")


# --------------------------------------------------------------------------------------------
# Checkpoints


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


def _torch_load(path: Path, device: str | torch.device = "cpu") -> dict[str, Any]:
    # Checkpoints hold plain containers, tensors and numpy RNG state: weights_only would refuse the latter.
    return torch.load(path, map_location=device, weights_only=False)


def resolve_checkpoint(workspace: Workspace, spec: str | Path) -> Path:
    """A checkpoint file from a path, a run folder, or a run id (``RUN``, ``RUN/best``, ``RUN/last``).

    A run or its folder means its ``best.pt`` when it validated, else its latest step.
    """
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


def load_checkpoint(path: str | Path, device: str = "cpu", inference: Mapping[str, Any] | None = None) -> Checkpoint:
    """Rebuild the model of a checkpoint file, in eval mode on ``device``; ``inference``
    overrides fields of its config that only change how it infers (``INFERENCE_FIELDS``)."""
    from paragon.modeling_paragon import ParagonModel

    path = Path(path)
    state = _torch_load(path, device)
    if state.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{path} is not a paragon checkpoint (format {state.get('format')!r})")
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


# --------------------------------------------------------------------------------------------
# Training


@dataclass
class TrainResult:
    """What a training call did."""

    run_id: str
    run_dir: Path
    checkpoint: Path
    start_step: int
    step: int
    final_loss: float
    best_val: float | None
    stopped_early: bool
    out_of_time: bool
    samples_per_s: float
    seconds: float
    n_examples: int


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


def freeze_parts(model: torch.nn.Module, freeze: Sequence[str], unfreeze: Sequence[str] = ()) -> None:
    """Stop gradients to the ``freeze`` parts, except the ``unfreeze`` sub-modules inside them."""
    for part in freeze:
        if getattr(model, part) is not None:
            getattr(model, part).requires_grad_(False)
    for name in unfreeze:
        try:
            model.get_submodule(name).requires_grad_(True)
        except AttributeError:
            raise ValueError(f"train.unfreeze: the model has no sub-module {name!r}") from None


class WeightAverage:
    """An exponential moving average of a model's trained parameters (``train.ema``).

    The decay ramps up as ``(1 + step) / (10 + step)`` until it reaches ``decay``, so that the
    first steps are not pinned to the starting weights. Frozen parameters never change and are
    not copied.
    """

    def __init__(self, model: torch.nn.Module, decay: float) -> None:
        self.decay = decay
        self.params = {name: p for name, p in model.named_parameters() if p.requires_grad}
        self.average = {name: p.detach().clone() for name, p in self.params.items()}

    @torch.no_grad()
    def update(self, step: int) -> None:
        """Fold in the weights after optimiser step ``step`` (0-based)."""
        weight = 1.0 - min(self.decay, (1 + step) / (10 + step))
        for name, p in self.params.items():
            self.average[name].lerp_(p.detach(), weight)

    def load(self, state: Mapping[str, torch.Tensor]) -> None:
        """Take the average from a checkpoint's ``model_state`` (a resumed run)."""
        for name, value in self.average.items():
            value.copy_(state[name])

    def state_dict(self, model: torch.nn.Module) -> dict[str, torch.Tensor]:
        """``model``'s state dict with the averaged parameters in place of the trained ones."""
        return {**model.state_dict(), **self.average}

    @contextmanager
    def swapped(self):
        """The average inside the model for the ``with`` body; the trained weights after it."""
        trained = {name: p.detach().clone() for name, p in self.params.items()}
        with torch.no_grad():
            for name, p in self.params.items():
                p.copy_(self.average[name])
        try:
            yield
        finally:
            with torch.no_grad():
                for name, p in self.params.items():
                    p.copy_(trained[name])


def seed_for(*parts: int) -> int:
    """A 63-bit seed derived from integers (run seed, step ...), stable across platforms."""
    return int(np.random.SeedSequence([int(p) & 0xFFFFFFFF for p in parts]).generate_state(2, np.uint64)[0] >> 1)


def batch_indices(n: int, batch_size: int, step: int, seed: int) -> np.ndarray:
    """The example indices of step ``step``: consecutive slices of per-epoch permutations."""
    start = step * batch_size
    out = []
    while len(out) < batch_size:
        epoch, offset = divmod(start + len(out), n)
        perm = np.random.default_rng([seed, epoch]).permutation(n)
        out.extend(perm[offset : offset + batch_size - len(out)].tolist())
    return np.array(out, dtype=np.int64)


def step_examples(
    examples: list[Example], rehearsal: list[Example], share: float, cfg: TrainConfig, step: int
) -> list[Example]:
    """The batch of step ``step``: ``batch_size`` examples, ``int(share * batch_size)`` of them
    from the rehearsal examples (their own permutations, so either stream resumes exactly)."""
    n_rehearsed = int(share * cfg.batch_size) if rehearsal else 0
    chosen = [examples[i] for i in batch_indices(len(examples), cfg.batch_size - n_rehearsed, step, cfg.seed)]
    if n_rehearsed:
        extra = batch_indices(len(rehearsal), n_rehearsed, step, seed_for(cfg.seed, 0x5EED))
        chosen += [rehearsal[i] for i in extra]
    return chosen


def split_validation(examples: list[Example], fraction: float, seed: int) -> tuple[list[Example], list[Example]]:
    """Hold out ``fraction`` of the scenes (never split one scene across both sides)."""
    scenes = sorted({ex.task.scene_id for ex in examples})
    rng = np.random.default_rng([seed, 7])
    held = set(rng.choice(scenes, size=max(1, round(fraction * len(scenes))), replace=False).tolist())
    return [ex for ex in examples if ex.task.scene_id not in held], [ex for ex in examples if ex.task.scene_id in held]


def shard_name(selection: DataSelection) -> str:
    return f"{selection.source}-{selection.split or 'all'}"


def prepare_examples(workspace: Workspace, selection: DataSelection, encoders: Encoders) -> list[Example]:
    """Load a selection and attach its (cached) features."""
    examples = load_selection(workspace, selection)
    attach_features(examples, workspace, encoders, shard_name(selection))
    return examples


def _now() -> datetime:
    return datetime.now(timezone.utc).replace(tzinfo=None)


def _rng_state() -> dict[str, Any]:
    state = {"torch": torch.get_rng_state(), "python": random.getstate(), "numpy": np.random.get_state()}
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def _set_rng_state(state: dict[str, Any]) -> None:
    torch.set_rng_state(state["torch"].cpu())
    random.setstate(state["python"])
    np.random.set_state(state["numpy"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all([s.cpu() for s in state["cuda"]])


class _Distributed:
    """torchrun's process group, when there is one (WORLD_SIZE > 1)."""

    def __init__(self, device: str) -> None:
        self.world = int(os.environ.get("WORLD_SIZE", "1"))
        self.rank = int(os.environ.get("RANK", "0"))
        self.active = self.world > 1
        if self.active and not torch.distributed.is_initialized():
            backend = "nccl" if device.startswith("cuda") else "gloo"
            torch.distributed.init_process_group(backend=backend)

    @property
    def main(self) -> bool:
        return self.rank == 0

    def barrier(self) -> None:
        if self.active:
            torch.distributed.barrier()

    def mean(self, value: torch.Tensor) -> torch.Tensor:
        if self.active:
            value = value.clone()
            torch.distributed.all_reduce(value)
            value /= self.world
        return value


def _device_for(name: str, dist: _Distributed) -> torch.device:
    if name.startswith("cuda"):
        if not torch.cuda.is_available():
            raise ValueError(f"device {name!r} asked for, but torch sees no CUDA device here")
        if dist.active and name == "cuda":
            return torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0")))
    return torch.device(name)


class _Log:
    """Training-log rows buffered in memory, written with each checkpoint (one DB write at a time)."""

    def __init__(self, run_id: str) -> None:
        self.run_id = run_id
        self.rows: list[tuple] = []

    def add(self, step: int, phase: str, loss: float, parts: dict[str, float], lr: float, sps: float | None, t: float):
        self.rows.append((self.run_id, step, phase, loss, json.dumps(parts), lr, sps, t, _now()))

    def flush(self, con) -> None:
        if self.rows:
            con.executemany("INSERT OR REPLACE INTO training_log VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)", self.rows)
            self.rows = []


def train(
    workspace: Workspace,
    recipe: Recipe,
    *,
    resume: bool = False,
    parent: str | Path | None = None,
    kind: str | None = None,
    run_name: str | None = None,
    progress: bool = True,
    console: Any = None,
    encoders: Encoders | None = None,
    on_log: Callable[[int, dict[str, float]], None] | None = None,
) -> TrainResult:
    """Train (or resume) one run of ``recipe`` on ``workspace``; see the module doc.

    Args:
        resume: continue the run from its latest checkpoint (a run with none starts fresh);
            without it, a run that already has checkpoints is refused.
        parent: a checkpoint to start from (fine-tuning): its model config is the base that the
            recipe's ``[model]`` overrides; its weights initialise the model.
        kind: recorded in ``training_runs`` (default ``finetune`` with a parent, else ``train``).
        run_name: the run id to use instead of ``<recipe name>-<hash>``.
        encoders: prebuilt encoders (else built from the model config when a cache misses).
        on_log: called with (step, mean loss parts) at every log row.
    """
    threads = torch.get_num_threads()
    if recipe.train.num_threads:
        torch.set_num_threads(recipe.train.num_threads)
    try:
        return _train(workspace, recipe, resume, parent, kind, run_name, progress, console, encoders, on_log)
    finally:
        torch.set_num_threads(threads)


def _train(
    workspace: Workspace,
    recipe: Recipe,
    resume: bool,
    parent: str | Path | None,
    kind: str | None,
    run_name: str | None,
    progress: bool,
    console: Any,
    encoders: Encoders | None,
    on_log: Callable[[int, dict[str, float]], None] | None,
) -> TrainResult:
    cfg = recipe.train
    dist = _Distributed(cfg.device)
    device = _device_for(cfg.device, dist)

    parent_path = resolve_checkpoint(workspace, parent) if parent is not None else None
    parent_state = _torch_load(parent_path) if parent_path is not None else None
    base = ParagonConfig.from_dict(parent_state["model_config"]) if parent_state else None
    config = recipe.model_config(base)
    parent_rel = workspace_path(workspace, parent_path) if parent_path else None
    selection = recipe.data.selection()
    run_id = run_name or f"{recipe.name}-{recipe.identity(parent_rel, selection)}"
    if not run_id or not all(c.isalnum() or c in "-_." for c in run_id) or run_id.startswith("."):
        raise ValueError(f"run name {run_id!r}: use letters, digits, '-', '_' or '.' (it names a folder)")
    run_dir = workspace.root / "checkpoints" / run_id
    existing = sorted(run_dir.glob("step-*.pt"))
    if existing and not resume:
        raise ValueError(
            f"run {run_id} already has a checkpoint ({existing[-1].name}): pass --resume to continue it, "
            "or change the recipe, seed or run name for a new run"
        )

    encoders = encoders or Encoders(config, device=str(device) if device.type == "cuda" else "cpu")
    # Rank 0 fills the cache first; the others then read it; nobody reads while rank 0 writes.
    examples: list[Example] = []
    val_examples: list[Example] = []
    rehearsal: list[Example] = []
    for turn in (True, False):
        if dist.main == turn:
            examples = prepare_examples(workspace, selection, encoders)
            if recipe.data.val_selection() is not None and cfg.eval_every:  # unused without eval_every
                val_examples = prepare_examples(workspace, recipe.data.val_selection(), encoders)
            if recipe.data.rehearsal_selection() is not None:
                rehearsal = prepare_examples(workspace, recipe.data.rehearsal_selection(), encoders)
        dist.barrier()
    if recipe.data.rehearsal and not rehearsal:
        raise ValueError(f"data.rehearsal={recipe.data.rehearsal}: no structured training examples to rehearse")
    if recipe.data.val_fraction:
        examples, val_examples = split_validation(examples, recipe.data.val_fraction, cfg.seed)
    if not examples:
        raise ValueError(f"no training examples for {selection.to_dict()} in {workspace.root}")
    encoder_id = encoders.encoder_id()

    from paragon.losses import paragon_loss
    from paragon.modeling_paragon import ParagonModel

    torch.manual_seed(seed_for(cfg.seed, 0xC0FFEE))  # initial weights depend on the run seed only
    model = ParagonModel(config)
    if parent_state is not None:
        load_parent(model, parent_state["model_state"], parent_rel)
    model.to(device)
    freeze_parts(model, cfg.freeze, cfg.unfreeze)
    trained = [p for p in model.parameters() if p.requires_grad]
    optimizer = torch.optim.Adam(trained, lr=cfg.lr, betas=cfg.betas, weight_decay=cfg.weight_decay)
    start_step, best_val, bad_evals = 0, math.inf, 0
    average = WeightAverage(model, cfg.ema) if cfg.ema else None
    if existing and resume:
        state = _torch_load(existing[-1], device)
        model.load_state_dict(state.get("train_state", state["model_state"]))
        if average is not None:
            average.load(state["model_state"])
        optimizer.load_state_dict(state["optimizer_state"])
        _set_rng_state(state["rng"])
        start_step = int(state["step"])
        best_val = float(state.get("best_val", math.inf))
        bad_evals = int(state.get("bad_evals", 0))
    net = (
        torch.nn.parallel.DistributedDataParallel(model, device_ids=[device.index] if device.type == "cuda" else None)
        if dist.active
        else model
    )

    log = _Log(run_id)
    created = _now()
    if dist.main:
        run_dir.mkdir(parents=True, exist_ok=True)
        with workspace.connect() as con:
            con.execute("DELETE FROM training_log WHERE run_id = ? AND step > ?", [run_id, start_step])
            row = con.execute("SELECT created_at FROM training_runs WHERE run_id = ?", [run_id]).fetchone()
            created = row[0] if row else created
            _record_run(
                con, run_id, recipe, config, encoder_id, selection, parent_rel, kind, len(examples), created,
                start_step, "running",
            )  # fmt: skip

    meta = {
        "run_id": run_id,
        "recipe": recipe.to_dict(),
        "model_config": config.to_dict(),
        "encoder_id": encoder_id,
        "data_selection": {**selection.to_dict(), "val": dataclasses.asdict(recipe.data)},
        "parent_checkpoint": parent_rel,
        "paragon_version": __version__,
    }

    def save(step: int, train_loss: float, val_loss: float | None, best: bool) -> Path:
        state = {
            "format": CHECKPOINT_FORMAT,
            **meta,
            "step": step,
            "model_state": average.state_dict(model) if average else model.state_dict(),
            **({"train_state": model.state_dict()} if average else {}),
            "optimizer_state": optimizer.state_dict(),
            "rng": _rng_state(),
            "train_loss": train_loss,
            "val_loss": val_loss,
            "best_val": best_val,
            "bad_evals": bad_evals,
            "created_at": _now().isoformat(),
        }
        path = run_dir / f"step-{step:08d}.pt"
        tmp = path.with_suffix(".pt.tmp")
        torch.save(state, tmp)
        os.replace(tmp, path)
        if best:
            torch.save(state, run_dir / "best.tmp")
            os.replace(run_dir / "best.tmp", run_dir / "best.pt")
        with workspace.connect() as con:
            log.flush(con)
            con.execute(
                "INSERT OR REPLACE INTO checkpoints VALUES (?, ?, ?, ?, ?, ?, ?)",
                [run_id, step, workspace_path(workspace, path), train_loss, val_loss, best, _now()],
            )
            _prune(con, workspace, run_id, run_dir, cfg.keep_checkpoints)
            con.execute(
                "UPDATE training_runs SET last_step = ?, updated_at = ? WHERE run_id = ?", [step, _now(), run_id]
            )
        return path

    bar = _progress(progress and dist.main, console, cfg.max_steps, start_step, run_id)
    window: dict[str, float] = {}
    window_steps = window_samples = 0
    window_start = run_start = time.perf_counter()
    last_loss = math.nan
    last_path = existing[-1] if existing else None
    stopped_early = out_of_time = False
    step = start_step
    total_samples = 0
    try:
        while step < cfg.max_steps:
            net.train()
            lr = cfg.lr_at(step)
            for group in optimizer.param_groups:
                group["lr"] = lr
            chosen = step_examples(examples, rehearsal, recipe.data.rehearsal, cfg, step)[dist.rank :: dist.world]
            batch = collate(chosen, device)
            generator = torch.Generator(device=device).manual_seed(seed_for(cfg.seed, step, dist.rank))
            output = net(batch, alpha=config.alpha(True), generator=generator)
            loss, parts = paragon_loss(output, batch, config)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            if cfg.grad_clip:
                torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
            optimizer.step()
            if average is not None:
                average.update(step)
            step += 1
            for name, value in parts.items():
                window[name] = window.get(name, 0.0) + float(dist.mean(value))
            window_steps += 1
            window_samples += len(chosen) * dist.world
            total_samples += len(chosen) * dist.world
            if not math.isfinite(float(parts["loss"])):
                raise FloatingPointError(f"run {run_id}: the loss became {float(parts['loss'])} at step {step}")

            if step % cfg.log_every == 0 or step == cfg.max_steps:
                now = time.perf_counter()
                means = {k: v / window_steps for k, v in window.items()}
                sps = window_samples / max(now - window_start, 1e-9)
                last_loss = means["loss"]
                if dist.main:
                    log.add(step, "train", means["loss"], means, lr, sps, now - run_start)
                if on_log:
                    on_log(step, means)
                bar.update(step, means["loss"], sps)
                window, window_steps, window_samples, window_start = {}, 0, 0, now

            val_loss, best = None, False
            if val_examples and cfg.eval_every and (step % cfg.eval_every == 0 or step == cfg.max_steps):
                with average.swapped() if average else nullcontext():
                    val_loss = validation_loss(model, val_examples, config, cfg.batch_size, device, cfg.seed)
                if dist.main:
                    log.add(step, "val", val_loss, {"loss": val_loss}, lr, None, time.perf_counter() - run_start)
                if val_loss < best_val:
                    best_val, bad_evals, best = val_loss, 0, True
                else:
                    bad_evals += 1
                stopped_early = bool(cfg.patience) and bad_evals >= cfg.patience
            out_of_time = bool(cfg.max_minutes) and time.perf_counter() - run_start >= 60 * cfg.max_minutes
            if dist.active:  # every rank stops at the same step
                out_of_time = bool(dist.mean(torch.tensor(float(out_of_time), device=device)) > 0)
            if dist.main and (step % cfg.checkpoint_every == 0 or step == cfg.max_steps or best or stopped_early):
                last_path = save(step, last_loss, val_loss, best)
            if stopped_early or out_of_time:
                break
    finally:
        bar.close()
    seconds = time.perf_counter() - run_start
    if dist.main:
        if last_path is None or not last_path.name.endswith(f"{step:08d}.pt"):
            last_path = save(step, last_loss, None, False)
        with workspace.connect() as con:
            status = "stopped_early" if stopped_early else "time_limit" if out_of_time else "finished"
            con.execute(
                "UPDATE training_runs SET status = ?, last_step = ?, updated_at = ? WHERE run_id = ?",
                [status, step, _now(), run_id],
            )
    dist.barrier()
    return TrainResult(
        run_id=run_id,
        run_dir=run_dir,
        checkpoint=(run_dir / "best.pt") if (run_dir / "best.pt").is_file() else last_path,
        start_step=start_step,
        step=step,
        final_loss=last_loss,
        best_val=None if math.isinf(best_val) else best_val,
        stopped_early=stopped_early,
        out_of_time=out_of_time,
        samples_per_s=total_samples / max(seconds, 1e-9),
        seconds=seconds,
        n_examples=len(examples),
    )


@torch.no_grad()
def validation_loss(
    model: torch.nn.Module,
    examples: Sequence[Example],
    config: ParagonConfig,
    batch_size: int,
    device: torch.device,
    seed: int,
) -> float:
    """Mean loss over ``examples`` in eval mode (alpha_eval), with fixed draws: comparable across steps."""
    from paragon.losses import paragon_loss

    was_training = model.training
    model.eval()
    total, count = 0.0, 0
    for start in range(0, len(examples), batch_size):
        chunk = examples[start : start + batch_size]
        batch = collate(chunk, device)
        generator = torch.Generator(device=device).manual_seed(seed_for(seed, 0x5EED, start))
        output = model(batch, alpha=config.alpha(False), generator=generator)
        _, parts = paragon_loss(output, batch, config)
        total += float(parts["loss"]) * len(chunk)
        count += len(chunk)
    model.train(was_training)
    return total / max(count, 1)


def workspace_path(workspace: Workspace, path: Path) -> str:
    """``path`` relative to the workspace when inside it (as stored in the database), else absolute."""
    try:
        return workspace.relative(path)
    except WorkspaceError:
        return str(Path(path).resolve())


def _record_run(con, run_id, recipe, config, encoder_id, selection, parent, kind, n, created, step, status) -> None:
    con.execute(
        "INSERT OR REPLACE INTO training_runs VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
        [
            run_id,
            kind or ("finetune" if parent else "train"),
            json.dumps(recipe.to_dict(), sort_keys=True),
            json.dumps(config.to_dict(), sort_keys=True),
            encoder_id,
            json.dumps({**selection.to_dict(), "val": dataclasses.asdict(recipe.data)}, sort_keys=True),
            parent,
            n,
            created,
            _now(),
            step,
            status,
        ],
    )


def _prune(con, workspace: Workspace, run_id: str, run_dir: Path, keep: int) -> None:
    if not keep:
        return
    for old in sorted(run_dir.glob("step-*.pt"))[:-keep]:
        old.unlink(missing_ok=True)
        con.execute("DELETE FROM checkpoints WHERE run_id = ? AND path = ?", [run_id, workspace_path(workspace, old)])


class _NoBar:
    def update(self, step: int, loss: float, sps: float) -> None:
        pass

    def close(self) -> None:
        pass


class _RichBar(_NoBar):
    def __init__(self, console: Any, total: int, start: int, run_id: str) -> None:
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            TextColumn,
            TimeElapsedColumn,
            TimeRemainingColumn,
        )

        columns = (
            TextColumn(f"training {run_id}"),
            BarColumn(),
            MofNCompleteColumn(),
            TextColumn("loss {task.fields[loss]}"),
            TextColumn("{task.fields[sps]} samples/s"),
            TimeElapsedColumn(),
            TimeRemainingColumn(),
        )
        self.progress = Progress(*columns, console=console, transient=False)
        self.task = self.progress.add_task("steps", total=total, completed=start, loss="-", sps="-")
        self.progress.start()

    def update(self, step: int, loss: float, sps: float) -> None:
        self.progress.update(self.task, completed=step, loss=f"{loss:.4f}", sps=f"{sps:.0f}")

    def close(self) -> None:
        self.progress.stop()


def _progress(show: bool, console: Any, total: int, start: int, run_id: str) -> _NoBar:
    return _RichBar(console, total, start, run_id) if show else _NoBar()
