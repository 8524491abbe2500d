"""paragon: the ParaGon model (soft parsing, visual grounding, particle graph network).

It never imports the CLI; it reads placement tasks through one documented data interface
(``paragon_data.model_interface``, docs/model-interface.md), so it can be used from a notebook
as well as from ``paragon-data``. The names below are its public API: the data side (``qc``,
``report``, ``demo``, the CLI) imports only these, never a module's other helpers.

Reading order for a newcomer: ``configuration_paragon`` (every setting, the shipped model as
the defaults), ``parsing`` and ``encoders`` (the inputs), the model's parts ``soft_parsing``,
``grounding``, ``factors`` and ``gnn`` (with ``layers``, the blocks they share) and
``modeling_paragon`` (the model that composes them), ``losses``, ``data`` (examples) and
``batches``, then training: ``recipe``, ``checkpoint``, ``runs`` and ``training`` (the loop), and
last ``evaluation`` and ``predict``.
"""

from paragon.cache import Encoders
from paragon.checkpoint import (
    PRETRAINED,
    Checkpoint,
    checkpoint_state_of,
    export_weights,
    load_checkpoint,
    resolve_checkpoint,
    workspace_path,
)
from paragon.configuration_paragon import ParagonConfig
from paragon.data import DataSelection, load_tasks, read_image
from paragon.evaluation import bootstrap_interval, evaluate, placements_for
from paragon.finetune import finetune, finished_run, run_of_checkpoint
from paragon.modeling_paragon import ParagonModel
from paragon.predict import draw_particles, predict
from paragon.recipe import Recipe, inference_overrides, load_recipe
from paragon.training import train

__all__ = [
    "PRETRAINED",
    "Checkpoint",
    "DataSelection",
    "Encoders",
    "ParagonConfig",
    "ParagonModel",
    "Recipe",
    "bootstrap_interval",
    "checkpoint_state_of",
    "draw_particles",
    "evaluate",
    "export_weights",
    "finetune",
    "finished_run",
    "inference_overrides",
    "load_checkpoint",
    "load_recipe",
    "load_tasks",
    "placements_for",
    "predict",
    "read_image",
    "resolve_checkpoint",
    "run_of_checkpoint",
    "train",
    "workspace_path",
]
