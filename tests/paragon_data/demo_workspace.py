"""One tiny end-to-end demo run per test session, shared by the finetune, report and demo tests.

``paragon_data.demo.run_demo`` with tiny sizes (30 scenes at 160x120, a tiny random CLIP text
encoder and a tiny model, a few steps) makes a workspace holding everything the report reads:
a simulated HIT batch, QC, the human split, a pretraining run (``demo --pretrain``), a fine-tuned run, evaluations of
both on the structured and the human test, and the report. Tests that change the workspace copy
it first (``copy_demo``).
"""

from __future__ import annotations

import shutil
import time
from pathlib import Path

from paragon_data.demo import DemoConfig, DemoResult, run_demo
from paragon_data.workspace import Workspace, open_workspace
from tests.paragon.workspaces import tiny_clip_dir, tiny_model

_made: dict[str, tuple[DemoResult, float]] = {}


def tiny_demo_config(clip: Path) -> DemoConfig:
    return DemoConfig(
        pretrained="",  # its own tiny model, pretrained here (the shipped one: test_demo's CLI twin)
        scenes=30,
        width=160,
        height=120,
        generate_workers=1,
        crowd_workers=8,
        pretrain_steps=6,
        finetune_steps=6,
        batch_size=8,
        eval_every=2,
        patience=2,
        repeats=2,
        threads=1,
        model=tiny_model(clip),
        gallery=2,
    )


def demo_run(base: Path) -> tuple[DemoResult, float]:
    """The session's tiny demo (made on first use) and the seconds it took."""
    if "demo" not in _made:
        config = tiny_demo_config(tiny_clip_dir(base))
        start = time.perf_counter()
        result = run_demo(base / "tiny-demo", config)
        _made["demo"] = (result, time.perf_counter() - start)
    return _made["demo"]


def copy_demo(base: Path, target: Path) -> Workspace:
    """A private copy of the demo's workspace (feature cache included: it is keyed by content)."""
    result, _ = demo_run(base)
    shutil.copytree(result.workspace, target)
    return open_workspace(target)
