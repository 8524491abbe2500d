"""Training recipes: what a run needs beside the workspace, as a TOML file users copy and edit.

A **recipe** (``finetune/*.toml``) has four parts:

```toml
name = "pretrain"            # runs are named <name>-<hash of what defines them>
[data]                       # DataRecipe: paragon.data.DataSelection, plus where validation comes from
split = "train"              # "all" for every split
source = "template"
val_split = "val"            # a split of the same source used for validation ("" for none)
[train]                      # TrainConfig: optimiser, schedule, cadence, device, seed
[model]                      # overrides of ParagonConfig's defaults (the shipped model)
```

``load_recipe(name_or_path, overrides)`` resolves a file path or a recipe name shipped in the
``finetune`` package, applies ``section.key=value`` overrides and validates. A run is
identified by the hash of its recipe without the settings that do not change what is learned
per step (``NON_IDENTITY``), its parent checkpoint and its data selection (``Recipe.identity``).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Sequence

from paragon.configuration_paragon import INFERENCE_FIELDS, ParagonConfig
from paragon.data import DataSelection

# The model's parts by attribute of ``ParagonModel`` (``train.freeze`` names them); a part the
# config leaves out (no crop CNN with CLIP, no parser without soft parsing) freezes nothing.
MODEL_PARTS = ("crop_cnn", "parser", "relation_adapter", "grounding", "gnn", "relation_head")
# Settings that change neither the batches nor the updates of a step: not part of a run's identity.
NON_IDENTITY = (
    "max_steps", "max_minutes", "device", "num_threads", "log_every", "checkpoint_every", "keep_checkpoints",
)  # fmt: skip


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
