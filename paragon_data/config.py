"""Typed configuration of every stage, read from a workspace's ``paragon.toml``.

Each stage has one frozen dataclass that validates itself in ``__post_init__``. The workspace
file holds one table per stage (``[generate]`` ...); command-line flags override it, and the
resolved values are stored beside whatever the stage produced.
"""

from __future__ import annotations

import dataclasses
import tomllib
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar


class ConfigError(ValueError):
    """A configuration value is missing, unknown or out of range."""


@dataclass(frozen=True)
class GenerateConfig:
    """How scenes and placement tasks are generated.

    Attributes mirror ``[generate]`` in ``paragon.toml``. Distances are table metres.
    """

    seed: int = 0
    min_objects: int = 4
    max_objects: int = 10
    image_width: int = 640
    image_height: int = 480
    image_format: str = "jpg"  # "jpg" (quality 95) or "png" (lossless, about 10x slower to write)
    renderer: str = "auto"  # "auto" (EGL, falling back to TinyRenderer), "egl" or "tiny"
    ambiguous_fraction: float = 0.3  # share of scenes holding an identical copy of a reference
    comp_fraction: float = 0.5  # share of tasks whose program has 2-3 relations
    comp_star_fraction: float = 0.5  # share of test-split compositional tasks using a held-out signature
    test_fraction: float = 0.2  # share of scenes in the structured test split
    colour_split: bool = True  # held-out colours appear in test scenes only
    placement_margin: float = 0.015  # every sampled placement satisfies its relations by this much
    placement_candidates: int = 768  # candidate points tried per program
    max_program_tries: int = 30  # programs tried per scene before the scene is skipped
    settle_speed: float = 0.01  # m/s and rad/s: below both, a body is at rest
    settle_max_steps: int = 1200  # 5 s at 240 Hz
    camera_jitter_m: float = 0.02
    camera_jitter_deg: float = 2.0
    shard_size: int = 500  # scenes per image folder

    def __post_init__(self) -> None:
        if not 1 <= self.min_objects <= self.max_objects:
            raise ConfigError(
                f"generate.min_objects={self.min_objects} and max_objects={self.max_objects}: "
                "need 1 <= min_objects <= max_objects"
            )
        if self.min_objects < 3:
            raise ConfigError(
                f"generate.min_objects={self.min_objects}: a task needs a target and at least two references"
            )
        if self.max_objects > 12:
            raise ConfigError(f"generate.max_objects={self.max_objects}: at most 12 objects fit the workspace")
        if self.renderer not in ("auto", "egl", "tiny"):
            raise ConfigError(f"generate.renderer={self.renderer!r}: expected 'auto', 'egl' or 'tiny'")
        for name in ("ambiguous_fraction", "comp_fraction", "comp_star_fraction", "test_fraction"):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise ConfigError(f"generate.{name}={value}: expected a fraction in [0, 1]")
        if self.image_format not in ("jpg", "png"):
            raise ConfigError(f"generate.image_format={self.image_format!r}: expected 'jpg' or 'png'")
        if not (16 <= self.image_width <= 4096 and 16 <= self.image_height <= 4096):
            raise ConfigError(
                f"generate.image_width x image_height = {self.image_width}x{self.image_height}: "
                "expected 16..4096 pixels each"
            )
        if self.placement_margin < 0 or self.placement_candidates < 1 or self.max_program_tries < 1:
            raise ConfigError("generate.placement_margin >= 0, placement_candidates >= 1, max_program_tries >= 1")
        if self.shard_size < 1 or self.settle_max_steps < 1 or self.settle_speed <= 0:
            raise ConfigError("generate.shard_size >= 1, settle_max_steps >= 1, settle_speed > 0")


@dataclass(frozen=True)
class WorkspaceConfig:
    """Everything in ``paragon.toml``: one section per stage, each a config dataclass.

    A stage adds its section by adding a field here; loading, validation and the default file
    follow from the field's type.
    """

    generate: GenerateConfig = field(default_factory=GenerateConfig)


C = TypeVar("C")


def build_section(cls: type[C], values: dict[str, Any], where: str) -> C:
    """Make the dataclass ``cls`` from a TOML table, naming unknown keys and wrong types."""
    known = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(values) - set(known))
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {', '.join(unknown)}; known: {', '.join(known)}")
    defaults = cls()
    for key, value in values.items():
        expected = type(getattr(defaults, key))
        if expected is float and isinstance(value, int) and not isinstance(value, bool):
            values = {**values, key: float(value)}
        elif not isinstance(value, expected) or (expected is int and isinstance(value, bool)):
            raise ConfigError(f"{where}.{key} = {value!r}: expected {expected.__name__}")
    try:
        return cls(**values)
    except ConfigError as error:
        raise ConfigError(f"{where}: {error}") from error


def load_config(path: Path) -> WorkspaceConfig:
    """Read and validate ``paragon.toml``; errors name the file and, for syntax, the line and column."""
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"{path}: {err}") from err
    sections = typing.get_type_hints(WorkspaceConfig)
    unknown = sorted(set(data) - set(sections))
    if unknown:
        raise ConfigError(f"{path}: unknown section(s) [{'], ['.join(unknown)}]; known: {', '.join(sections)}")
    return WorkspaceConfig(
        **{name: build_section(cls, dict(data.get(name, {})), f"{path} [{name}]") for name, cls in sections.items()}
    )


def with_overrides(config: C, **overrides: Any) -> C:
    """A copy of ``config`` with the given non-None values replaced (validated again)."""
    given = {k: v for k, v in overrides.items() if v is not None}
    return dataclasses.replace(config, **given) if given else config


def as_dict(config: Any) -> dict[str, Any]:
    """A plain dict of a config dataclass, for JSON and TOML."""
    return dataclasses.asdict(config)
