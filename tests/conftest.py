"""Shared fixtures: small workspaces and one small generated dataset reused across tests."""

from __future__ import annotations

import os
from dataclasses import replace
from pathlib import Path
from typing import Callable

import pytest

os.environ["HF_HUB_OFFLINE"] = "1"  # nothing may reach the internet at run time

from paragon_data.config import GenerateConfig  # noqa: E402
from paragon_data.generate import GenerationSummary, run_generation  # noqa: E402
from paragon_data.workspace import Workspace, init_workspace  # noqa: E402

# Small images keep the suite fast; the categories and checks do not depend on resolution.
SMALL = GenerateConfig(
    image_width=192, image_height=144, seed=7, test_fraction=0.4, val_fraction=0.2, ambiguous_fraction=0.4
)


@pytest.fixture
def make_workspace(tmp_path: Path) -> Callable[..., Workspace]:
    """Factory: a fresh workspace under the test's temporary folder."""
    counter = iter(range(1000))

    def make(name: str | None = None) -> Workspace:
        return init_workspace(tmp_path / (name or f"ws{next(counter)}"))

    return make


@pytest.fixture(scope="session")
def small_config() -> GenerateConfig:
    return SMALL


@pytest.fixture(scope="session")
def generated(tmp_path_factory: pytest.TempPathFactory) -> tuple[Workspace, GenerationSummary]:
    """One workspace with 48 generated scenes (two workers), shared by read-only tests."""
    workspace = init_workspace(tmp_path_factory.mktemp("generated") / "ws")
    summary = run_generation(workspace, SMALL, scenes=48, workers=2)
    return workspace, summary


def configured(**changes: object) -> GenerateConfig:
    """The small test config with some values changed."""
    return replace(SMALL, **changes)


@pytest.fixture(scope="session")
def hits_source_workspace(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A workspace with 30 small generated scenes for the HIT-batch tests; copy it before changing it."""
    workspace = init_workspace(tmp_path_factory.mktemp("hits-source") / "ws")
    config = GenerateConfig(image_width=160, image_height=120, seed=3, test_fraction=0.5, ambiguous_fraction=0.4)
    run_generation(workspace, config, scenes=30, workers=1)
    return workspace.root


@pytest.fixture(scope="session")
def ray_cluster():
    """A real two-node Ray cluster on this machine (a head and a second node, one CPU each),
    connected as this process's Ray session and shared by every Ray test; shut down at the end."""
    ray = pytest.importorskip("ray")
    from ray.cluster_utils import Cluster

    cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 1, "include_dashboard": False})
    cluster.add_node(num_cpus=1)
    ray.init(address=cluster.address, log_to_driver=False, logging_level="ERROR")
    cluster.wait_for_nodes()
    yield cluster
    ray.shutdown()
    cluster.shutdown()


@pytest.fixture(scope="session")
def collected_workspace(hits_source_workspace: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """``hits_source_workspace`` with one write batch collected by the simulated crowd, ingested and
    QC'd: collected instructions for verify batches (tests/paragon_data/verify_helpers.py); copy
    it before changing it."""
    from tests.paragon_data.verify_helpers import collect

    return collect(hits_source_workspace, tmp_path_factory.mktemp("collected"))
