"""One PyBullet simulation: the table, bodies from the catalog, settling, and rendering.

Each ``Simulator`` owns one PyBullet client in DIRECT mode, so several can live in one process;
``generate`` builds one per block of ``scenes_per_world`` scenes. Rendering uses PyBullet's EGL plugin when it
loads and renders (it must be loaded before any body exists, or images come back blank), and
falls back to the CPU TinyRenderer; ``renderer`` records which one made the images.
"""

from __future__ import annotations

import math
import pkgutil
import time
from dataclasses import dataclass

import numpy as np
import pybullet as p
import pybullet_data

from paragon_data.assets import BodyFactory
from paragon_data.camera import TABLE_TOP_Z, Camera
from paragon_data.catalog import ObjectSpec

TIMESTEP = 1.0 / 240.0
SETTLE_CHECK_EVERY = 8  # steps between rest checks
WORLDS_PER_CLIENT = 16  # worlds one client serves before a new one replaces it (EGL keeps 5-7 MB a world)


@dataclass(frozen=True)
class Lighting:
    """Light of one scene; PyBullet applies it in both renderers."""

    direction: tuple[float, float, float]
    color: tuple[float, float, float]


@dataclass
class View:
    """One rendered view: ``rgba`` (H, W, 4) uint8 as PyBullet returns it (alpha 255),
    ``segmentation`` (H, W) body ids (-1: background)."""

    rgba: np.ndarray
    segmentation: np.ndarray
    milliseconds: float


class Simulator:
    """A PyBullet client holding one tabletop scene at a time."""

    def __init__(self, renderer: str = "auto") -> None:
        self.client = p.connect(p.DIRECT)
        self.renderer = self._choose_renderer(renderer)
        self.factory = BodyFactory(self.client)
        self.table = -1

    def _choose_renderer(self, wanted: str) -> str:
        """Load the EGL plugin unless TinyRenderer is asked for; keep it only if it really renders."""
        if wanted == "tiny":
            return "tiny"
        loader = pkgutil.get_loader("eglRenderer")
        plugin = -1
        if loader is not None:
            plugin = p.loadPlugin(loader.get_filename(), "_eglRendererPlugin", physicsClientId=self.client)
        if plugin >= 0 and self._egl_renders():
            return "egl"
        if plugin >= 0:
            p.unloadPlugin(plugin, physicsClientId=self.client)
        if wanted == "egl":
            raise RuntimeError(
                "the EGL renderer plugin did not load or rendered a blank image; use renderer='auto' or 'tiny'"
            )
        return "tiny"

    def _egl_renders(self) -> bool:
        """Render a small view of a probe box; EGL is usable only if the box shows in the segmentation."""
        shape = p.createVisualShape(p.GEOM_BOX, halfExtents=[0.1, 0.1, 0.1], physicsClientId=self.client)
        body = p.createMultiBody(0, -1, shape, [0, 0, 0], physicsClientId=self.client)
        camera = Camera((0, -1, 0.5), (0, 0, 0), (0, 0, 1), 60.0, 32, 32)
        _, _, _, _, seg = p.getCameraImage(
            32,
            32,
            camera.view_matrix(),
            camera.projection_matrix(),
            renderer=p.ER_BULLET_HARDWARE_OPENGL,
            physicsClientId=self.client,
        )
        ok = bool((np.asarray(seg) == body).any())
        p.resetSimulation(physicsClientId=self.client)
        return ok

    def new_world(self) -> None:
        """Empty the world completely (``resetSimulation``): bodies, shapes, contact caches, ids.

        A world started this way is the same whichever worlds this client held before, so a
        block of scenes may run on a client that served other blocks (``WorldSource``).
        """
        p.resetSimulation(physicsClientId=self.client)
        self.factory.forget()
        self.table = -1

    def reset(self, table_rgba: tuple[float, float, float, float]) -> None:
        """Empty the table of objects (loading the table the first time) and tint it ``table_rgba``.

        The world is built once per simulator: later scenes remove the previous objects
        instead of calling ``resetSimulation``, because the EGL plugin leaks the graphics of a
        reset world (about 4 MB a scene) and reloading the table and shapes costs 30 ms. A reused
        world is not a fresh one (settled poses move by about 1e-7 m), which is why ``generate``
        runs the scenes of a block in order in their own simulator.
        """
        if self.table < 0:
            p.setGravity(0, 0, -9.81, physicsClientId=self.client)
            p.setTimeStep(TIMESTEP, physicsClientId=self.client)
            p.setPhysicsEngineParameter(deterministicOverlappingPairs=1, physicsClientId=self.client)
            p.setAdditionalSearchPath(pybullet_data.getDataPath(), physicsClientId=self.client)
            self.table = p.loadURDF("table/table.urdf", [0, 0, 0], useFixedBase=True, physicsClientId=self.client)
        for index in reversed(range(p.getNumBodies(physicsClientId=self.client))):
            body = p.getBodyUniqueId(index, physicsClientId=self.client)
            if body != self.table:
                p.removeBody(body, physicsClientId=self.client)
        p.changeVisualShape(self.table, -1, rgbaColor=list(table_rgba), physicsClientId=self.client)

    def spawn(self, spec: ObjectSpec, x: float, y: float, yaw: float) -> int:
        """Put a catalog object on the table top at (x, y) with the given yaw."""
        return self.factory.spawn(spec, (x, y, TABLE_TOP_Z), yaw)

    def settle(self, bodies: list[int], speed: float, max_steps: int) -> int:
        """Step until every body moves slower than ``speed`` (m/s and rad/s) or ``max_steps`` pass."""
        for step in range(1, max_steps + 1):
            p.stepSimulation(physicsClientId=self.client)
            if step % SETTLE_CHECK_EVERY == 0 and self._at_rest(bodies, speed):
                return step
        return max_steps

    def _at_rest(self, bodies: list[int], speed: float) -> bool:
        for body in bodies:
            linear, angular = p.getBaseVelocity(body, physicsClientId=self.client)
            if math.hypot(*linear) >= speed or math.hypot(*angular) >= speed:
                return False
        return True

    def pose(self, body: int) -> tuple[np.ndarray, np.ndarray]:
        """Position ``(3,)`` and quaternion ``(4,)`` (x, y, z, w) of a body's base."""
        position, orientation = p.getBasePositionAndOrientation(body, physicsClientId=self.client)
        return np.array(position), np.array(orientation)

    def footprint_centre(self, body: int) -> np.ndarray:
        """World (x, y) of the centre of a body's bounding box: where it stands on the table."""
        lo, hi = p.getAABB(body, physicsClientId=self.client)
        return (np.array(lo[:2]) + np.array(hi[:2])) / 2.0

    def translate(self, body: int, dx: float, dy: float, lift: float = 0.002) -> None:
        """Move a body by (dx, dy) keeping its orientation, a little above where it rested."""
        position, orientation = p.getBasePositionAndOrientation(body, physicsClientId=self.client)
        target = [position[0] + dx, position[1] + dy, position[2] + lift]
        p.resetBasePositionAndOrientation(body, target, orientation, physicsClientId=self.client)
        p.resetBaseVelocity(body, [0, 0, 0], [0, 0, 0], physicsClientId=self.client)

    def save(self) -> int:
        """Snapshot the world in memory; ``restore`` returns to it."""
        return p.saveState(physicsClientId=self.client)

    def restore(self, state: int) -> None:
        p.restoreState(stateId=state, physicsClientId=self.client)

    def discard(self, state: int) -> None:
        p.removeState(state, physicsClientId=self.client)

    def render(self, camera: Camera, light: Lighting) -> View:
        """RGB and per-body segmentation from ``camera``."""
        start = time.perf_counter()
        renderer = p.ER_BULLET_HARDWARE_OPENGL if self.renderer == "egl" else p.ER_TINY_RENDERER
        width, height, rgba, _, seg = p.getCameraImage(
            camera.width,
            camera.height,
            camera.view_matrix(),
            camera.projection_matrix(),
            renderer=renderer,
            lightDirection=list(light.direction),
            lightColor=list(light.color),
            shadow=1,
            physicsClientId=self.client,
        )
        rgba = np.asarray(rgba, dtype=np.uint8).reshape(height, width, 4)
        segmentation = np.asarray(seg, dtype=np.int32).reshape(height, width)
        return View(rgba=rgba, segmentation=segmentation, milliseconds=(time.perf_counter() - start) * 1000.0)

    def close(self) -> None:
        if p.isConnected(self.client):
            p.disconnect(self.client)

    def __enter__(self) -> "Simulator":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class WorldSource:
    """Fresh worlds for blocks of scenes from one long-lived client.

    Connecting a client and loading and probing the EGL plugin costs about half a second, as
    much as rendering eight images; a worker that runs many blocks keeps its client and starts
    each block with ``Simulator.new_world``. The EGL plugin keeps some graphics of every reset
    world, so after ``WORLDS_PER_CLIENT`` worlds the client is replaced by a new one.
    """

    def __init__(self, renderer: str = "auto") -> None:
        self.renderer = renderer
        self.sim: Simulator | None = None
        self.worlds = 0

    def fresh(self) -> Simulator:
        """A simulator holding an empty world, its table not loaded yet."""
        if self.sim is None or self.worlds >= WORLDS_PER_CLIENT:
            self.close()
            self.sim = Simulator(self.renderer)
        self.sim.new_world()
        self.worlds += 1
        return self.sim

    def close(self) -> None:
        if self.sim is not None:
            self.sim.close()
        self.sim, self.worlds = None, 0
