"""Fixtures for the model tests: small configs and fabricated batches (see factories.py)."""

from __future__ import annotations

import os

import pytest
import torch

os.environ["HF_HUB_OFFLINE"] = "1"

from tests.paragon.factories import make_batch, small_config  # noqa: E402


@pytest.fixture(scope="session", autouse=True)
def one_thread():
    """Small models run faster on one thread than on two contended ones (CI runs other work too)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="session")
def clip(tmp_path_factory: pytest.TempPathFactory):
    """A tiny random CLIP text encoder saved as a local model directory (no download)."""
    from tests.paragon.workspaces import tiny_clip_dir

    return tiny_clip_dir(tmp_path_factory.getbasetemp())


@pytest.fixture
def config():
    return small_config()


@pytest.fixture
def batch(config):
    return make_batch(config)


@pytest.fixture(scope="session")
def nlp():
    from paragon.parsing import load_nlp

    return load_nlp()
