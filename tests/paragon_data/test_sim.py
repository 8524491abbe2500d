"""The simulator's worlds: a client reused for many blocks starts each world as a fresh one."""

from __future__ import annotations

import numpy as np
import pybullet as p

from paragon_data import sim as sim_module
from paragon_data.config import GenerateConfig
from paragon_data.scenes import sample_scene
from paragon_data.sim import Simulator, WorldSource

CONFIG = GenerateConfig(seed=5, image_width=96, image_height=72)


def settled_scene(sim: Simulator, index: int) -> tuple:
    """Build scene ``index`` of ``CONFIG`` in ``sim``'s world, settle and render it: its traces."""
    plan = sample_scene(np.random.default_rng([CONFIG.seed, index]), CONFIG)
    sim.reset(plan.table_rgba)
    bodies = [sim.spawn(s, x, y, yaw) for s, (x, y), yaw in zip(plan.objects, plan.positions, plan.yaws)]
    steps = sim.settle(bodies, CONFIG.settle_speed, CONFIG.settle_max_steps)
    view = sim.render(plan.camera, plan.lighting)
    poses = np.concatenate([np.concatenate(sim.pose(b)) for b in bodies])
    return bodies, steps, poses.tobytes(), view.rgba.tobytes(), view.segmentation.tobytes()


def test_a_reused_client_starts_each_world_as_a_fresh_client_does() -> None:
    """Bodies, settled poses (to the bit) and images of a scene are the same in a new world of a
    client that held other scenes as in the first world of a new client."""
    reused, other = WorldSource(CONFIG.renderer), WorldSource(CONFIG.renderer)
    try:
        first = reused.fresh()
        settled_scene(first, 0)
        settled_scene(first, 1)  # the world now has a history: removed bodies, contact caches
        again = reused.fresh()
        assert again is first
        assert settled_scene(again, 2) == settled_scene(other.fresh(), 2)
    finally:
        reused.close()
        other.close()


def test_a_world_source_replaces_its_client_after_its_quota_of_worlds(monkeypatch) -> None:
    monkeypatch.setattr(sim_module, "WORLDS_PER_CLIENT", 2)
    closed = []
    close = Simulator.close
    monkeypatch.setattr(Simulator, "close", lambda self: (closed.append(self), close(self)))
    source = WorldSource(CONFIG.renderer)
    try:
        first, second, third = source.fresh(), source.fresh(), source.fresh()
        assert first is second and third is not first
        assert closed == [first] and p.isConnected(third.client)
    finally:
        source.close()
