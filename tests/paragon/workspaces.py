"""Small generated workspaces and a tiny model recipe for the training/evaluation tests.

Generation takes a few seconds, so the scenes are generated once per test session
(``generated_source``) and each test module works on its own copy (``copy_workspace``).
The tiny recipe uses a randomly initialised tiny CLIP text encoder and a small model so that
a training step takes milliseconds; the shipped recipes are exercised through the CLI test.
"""

from __future__ import annotations

import shutil
from pathlib import Path

from paragon.recipe import DataRecipe, Recipe, TrainConfig
from paragon_data.config import GenerateConfig
from paragon_data.workspace import Workspace, init_workspace, open_workspace
from tests.paragon.factories import PAPER_SWITCHES

SMALL = GenerateConfig(image_width=160, image_height=120, seed=3, test_fraction=0.4, val_fraction=0.2)
SCENES = 24

_made: dict[str, Path] = {}


def generated_source(base: Path) -> Path:
    """The workspace folder holding the session's generated scenes (made on first use)."""
    if "ws" not in _made:
        from paragon_data.generate import run_generation

        root = base / "generated-ws"
        run_generation(init_workspace(root), SMALL, scenes=SCENES, workers=1)
        _made["ws"] = root
    return _made["ws"]


def tiny_clip_dir(base: Path) -> Path:
    """A saved tiny random CLIP (text and vision towers), made on first use."""
    if "clip" not in _made:
        from paragon.encoders import tiny_random_clip

        folder = base / "tiny-clip"
        tiny_random_clip(save_to=folder, seed=0, dim=32)
        _made["clip"] = folder
    return _made["clip"]


def copy_workspace(source: Path, target: Path) -> Workspace:
    """A private copy of a workspace (database, images; the feature cache is left behind)."""
    shutil.copytree(source, target, ignore=shutil.ignore_patterns("cache"))
    (target / "cache").mkdir(exist_ok=True)
    return open_workspace(target)


def tiny_model(clip_dir: Path, **changes: object) -> dict[str, object]:
    """``[model]`` overrides of the paper's model (``PAPER_SWITCHES``) small enough for unit tests."""
    return {**PAPER_SWITCHES, "eval_particles": 0, **tiny_sizes(clip_dir), **changes}


def tiny_sizes(clip_dir: Path) -> dict[str, object]:
    """``[model]`` overrides that shrink any model to unit-test size (a tiny CLIP text encoder)."""
    return {
        "text_encoder": "clip",
        "clip_name_or_path": str(clip_dir),
        "word_dim": 32,
        "vision_encoder": "crop_cnn",
        "visual_dim": 16,
        "crop_size": 16,
        "crop_cnn_channels": [8, 16],
        "struct_dim": 16,
        "attn_heads": 2,
        "mpnn_layers": 2,
        "slot_iters": 2,
        "recovery_hidden": 16,
        "ground_dim": 16,
        "num_particles": 8,
        "gnn_iters": 2,
        "particle_dim": 16,
    }


def tiny_recipe(clip_dir: Path, name: str = "tiny", **train: object) -> Recipe:
    settings: dict[str, object] = dict(
        max_steps=3, batch_size=4, log_every=1, checkpoint_every=2, warmup_steps=0, keep_checkpoints=0
    )
    settings.update(train)
    return Recipe(name=name, data=DataRecipe(), train=TrainConfig(**settings), model=tiny_model(clip_dir))
