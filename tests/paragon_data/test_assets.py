"""Tests for paragon_data.assets: real PyBullet bodies in DIRECT mode."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pybullet as p
import pybullet_data
import pytest

from paragon_data import assets
from paragon_data.assets import SPAWN_CLEARANCE, BodyFactory, lathe_mesh, procedural_shapes, scaled_mesh_file
from paragon_data.catalog import CATALOG, KINDS, PALETTE, colour, spec

HZ = 240
MAX_SETTLE_STEPS = 2 * HZ  # at most 2 s of simulated time
REST_SPEED = 0.01  # m/s
KIND_SIZES = [(k, size) for k, info in KINDS.items() for size, _ in info.sizes]


def _connect() -> tuple[int, float]:
    """A DIRECT client with gravity and the pybullet_data table; returns (client, top z)."""
    cid = p.connect(p.DIRECT)
    p.setAdditionalSearchPath(pybullet_data.getDataPath(), physicsClientId=cid)
    p.setGravity(0, 0, -9.81, physicsClientId=cid)
    p.setTimeStep(1.0 / HZ, physicsClientId=cid)
    table = p.loadURDF("table/table.urdf", [0, 0, 0], useFixedBase=True, physicsClientId=cid)
    top = p.getAABB(table, -1, physicsClientId=cid)[1][2]
    assert top == pytest.approx(0.626, abs=0.002)
    return cid, top


def _speed(body: int, cid: int) -> float:
    return float(np.linalg.norm(p.getBaseVelocity(body, physicsClientId=cid)[0]))


def _settle(bodies: list[int], cid: int) -> int:
    """Step until every body is (nearly) still, at most MAX_SETTLE_STEPS; return steps."""
    for step in range(1, MAX_SETTLE_STEPS + 1):
        p.stepSimulation(physicsClientId=cid)
        if step >= HZ // 4 and step % 12 == 0:
            if max(_speed(b, cid) for b in bodies) < REST_SPEED / 10:
                return step
    return MAX_SETTLE_STEPS


def _aabb(body: int, cid: int) -> tuple[np.ndarray, np.ndarray]:
    lo, hi = p.getAABB(body, -1, physicsClientId=cid)
    return np.array(lo), np.array(hi)


def _tilt_deg(body: int, cid: int) -> float:
    """Angle (deg) between the body's up axis and the world's."""
    orn = p.getBasePositionAndOrientation(body, physicsClientId=cid)[1]
    up = p.getMatrixFromQuaternion(orn, physicsClientId=cid)[8]  # R[2][2]
    return math.degrees(math.acos(max(-1.0, min(1.0, up))))


@pytest.fixture(scope="module")
def scene():
    """One body per (kind, size), each in a different colour, settled on the table."""
    cid, top = _connect()
    factory = BodyFactory(cid)
    placed = {}
    for i, (kind, size) in enumerate(KIND_SIZES):
        col = PALETTE[i % len(PALETTE)].name
        s = spec(f"{kind.replace(' ', '-')}-{col}-{size}")
        xy = (-0.55 + 0.25 * (i % 5), -0.36 + 0.22 * (i // 5))
        body = factory.spawn(s, (xy[0], xy[1], top), 0.0)
        placed[(kind, size)] = (s, body, xy)
    steps = _settle([b for _, b, _ in placed.values()], cid)
    yield {"cid": cid, "top": top, "factory": factory, "placed": placed, "steps": steps}
    p.disconnect(cid)


def test_scene_covers_every_kind_and_size(scene):
    assert set(scene["placed"]) == {(s.kind, s.size) for s in CATALOG}
    # Only the table and our bodies exist: shape probes leave nothing behind.
    assert p.getNumBodies(physicsClientId=scene["cid"]) == 1 + len(scene["placed"])
    assert scene["factory"].cached_shape_count == len(KIND_SIZES)
    assert scene["steps"] <= MAX_SETTLE_STEPS


@pytest.mark.parametrize("kind,size", KIND_SIZES, ids=[f"{k}-{s}" for k, s in KIND_SIZES])
def test_spawned_body_matches_spec_and_rests(scene, kind, size):
    cid, top = scene["cid"], scene["top"]
    s, body, xy = scene["placed"][(kind, size)]
    lo, hi = _aabb(body, cid)
    measured = hi - lo
    for axis, (m, d) in enumerate(zip(measured, s.dims)):
        assert abs(m - d) <= max(0.15 * d, 0.01), (s.catalog_id, axis, m, d)
    assert abs(lo[2] - top) <= 0.01, f"{s.catalog_id} bottom {lo[2]:.4f} vs table {top:.4f}"
    assert _speed(body, cid) < REST_SPEED
    assert _tilt_deg(body, cid) < 5.0, f"{s.catalog_id} tipped over"
    pos = p.getBasePositionAndOrientation(body, physicsClientId=cid)[0]
    assert math.hypot(pos[0] - xy[0], pos[1] - xy[1]) < 0.01, "did not stay where spawned"
    # The base position is the centre of the bounding box.
    np.testing.assert_allclose(pos, (lo + hi) / 2, atol=0.003)
    assert math.isclose(p.getDynamicsInfo(body, -1, physicsClientId=cid)[0], s.mass, rel_tol=1e-6)


@pytest.mark.parametrize("kind,size", KIND_SIZES, ids=[f"{k}-{s}" for k, s in KIND_SIZES])
def test_visual_colour_matches_spec(scene, kind, size):
    cid = scene["cid"]
    s, body, _ = scene["placed"][(kind, size)]
    shapes = p.getVisualShapeData(body, physicsClientId=cid)
    assert shapes, "body has no visual shape"
    for shape in shapes:
        np.testing.assert_allclose(shape[7], colour(s.colour).rgba, atol=1e-5)


def test_spawn_puts_lowest_point_just_above_surface():
    cid, top = _connect()
    try:
        factory = BodyFactory(cid)
        for cid_name in ("mug-red-medium", "teddy-bear-blue-medium", "bowl-green-large"):
            body = factory.spawn(spec(cid_name), (0.1, -0.1, top), 0.0)
            lo, _ = _aabb(body, cid)
            assert lo[2] == pytest.approx(top + SPAWN_CLEARANCE, abs=5e-4), cid_name
            p.removeBody(body, physicsClientId=cid)
    finally:
        p.disconnect(cid)


def test_yawed_spawn_keeps_centre_and_yaw():
    cid, top = _connect()
    try:
        factory = BodyFactory(cid)
        yaw = 0.9
        specs = [spec("mug-white-medium"), spec("jenga-block-brown-medium"), spec("duck-yellow-medium")]
        bodies = []
        for i, s in enumerate(specs):
            bodies.append(factory.spawn(s, (-0.2 + 0.2 * i, 0.1, top), yaw))
        _settle(bodies, cid)
        for i, (s, body) in enumerate(zip(specs, bodies)):
            pos, orn = p.getBasePositionAndOrientation(body, physicsClientId=cid)
            assert math.hypot(pos[0] - (-0.2 + 0.2 * i), pos[1] - 0.1) < 0.01, s.catalog_id
            assert pos[2] == pytest.approx(top + s.dims[2] / 2, abs=0.01)
            got_yaw = p.getEulerFromQuaternion(orn, physicsClientId=cid)[2]
            assert abs(math.remainder(got_yaw - yaw, 2 * math.pi)) < math.radians(3)
            assert _speed(body, cid) < REST_SPEED
    finally:
        p.disconnect(cid)


def test_bodies_of_same_shape_reuse_cached_shapes():
    cid, top = _connect()
    try:
        factory = BodyFactory(cid)
        red, blue = spec("mug-red-medium"), spec("mug-blue-medium")
        a = factory.spawn(red, (-0.1, 0.0, top), 0.0)
        b = factory.spawn(blue, (0.1, 0.0, top), 1.0)
        assert factory.cached_shape_count == 1
        assert factory.shapes_for(red) is factory.shapes_for(blue)
        # Shared shapes, separate colours.
        colour_a = p.getVisualShapeData(a, physicsClientId=cid)[0][7]
        colour_b = p.getVisualShapeData(b, physicsClientId=cid)[0][7]
        np.testing.assert_allclose(colour_a, colour("red").rgba, atol=1e-5)
        np.testing.assert_allclose(colour_b, colour("blue").rgba, atol=1e-5)
        # A different scale of the same asset is a different cache entry.
        factory.spawn(spec("block-red-small"), (0.0, 0.2, top), 0.0)
        factory.spawn(spec("block-red-large"), (0.2, 0.2, top), 0.0)
        factory.spawn(spec("block-teal-large"), (-0.2, 0.2, top), 0.0)
        assert factory.cached_shape_count == 3
    finally:
        p.disconnect(cid)


def test_forget_after_reset_simulation():
    cid, top = _connect()
    try:
        factory = BodyFactory(cid)
        factory.spawn(spec("cup-red-medium"), (0.0, 0.0, top), 0.0)
        assert factory.cached_shape_count == 1
        p.resetSimulation(physicsClientId=cid)
        factory.forget()
        assert factory.cached_shape_count == 0
        p.setGravity(0, 0, -9.81, physicsClientId=cid)
        body = factory.spawn(spec("cup-blue-medium"), (0.0, 0.0, 0.0), 0.0)
        assert p.getNumBodies(physicsClientId=cid) == 1
        lo, hi = _aabb(body, cid)
        np.testing.assert_allclose(hi - lo, spec("cup-blue-medium").dims, atol=0.002)
    finally:
        p.disconnect(cid)


def test_factories_stay_in_their_own_client():
    cid_a, top = _connect()
    cid_b, _ = _connect()
    try:
        fa, fb = BodyFactory(cid_a), BodyFactory(cid_b)
        fa.spawn(spec("can-red-medium"), (0, 0, top), 0.0)
        fa.spawn(spec("bowl-red-small"), (0.2, 0, top), 0.0)
        fb.spawn(spec("can-red-medium"), (0, 0, top), 0.0)
        assert p.getNumBodies(physicsClientId=cid_a) == 3
        assert p.getNumBodies(physicsClientId=cid_b) == 2
        assert fb.cached_shape_count == 1
    finally:
        p.disconnect(cid_a)
        p.disconnect(cid_b)


def _top_patch(cid: int, xy: tuple[float, float], z: float) -> np.ndarray:
    """Pixels (N x 3) of a small patch seen straight down onto ``(x, y, z)``."""
    eye, target = [xy[0], xy[1], z + 0.3], [xy[0], xy[1], z]
    view = p.computeViewMatrix(eye, target, [0, 1, 0], physicsClientId=cid)
    proj = p.computeProjectionMatrixFOV(10, 1.0, 0.05, 2.0, physicsClientId=cid)
    _, _, rgb, _, _ = p.getCameraImage(32, 32, view, proj, renderer=p.ER_TINY_RENDERER, physicsClientId=cid)
    img = np.reshape(np.asarray(rgb, dtype=np.uint8), (32, 32, 4))[:, :, :3]
    return img[12:20, 12:20].reshape(-1, 3).astype(float)


@pytest.mark.parametrize("name", ["jenga-block-red-medium", "block-teal-small"])
def test_textured_asset_renders_in_plain_spec_colour(name):
    """Textures are removed: the top of a textured asset renders exactly like the top of
    an untextured procedural box of the same colour (the wood texture would not)."""
    cid, top = _connect()
    try:
        factory = BodyFactory(cid)
        s = spec(name)
        reference = spec(f"box-{s.colour}-small")
        factory.spawn(s, (-0.2, 0.0, top), 0.0)
        factory.spawn(reference, (0.2, 0.0, top), 0.0)
        got = _top_patch(cid, (-0.2, 0.0), top + s.dims[2])
        want = _top_patch(cid, (0.2, 0.0), top + reference.dims[2])
        assert got.std(axis=0).max() < 2.0, "patch is not a plain colour"
        np.testing.assert_allclose(got.mean(axis=0), want.mean(axis=0), atol=4.0)
        rgb = np.array(colour(s.colour).rgba[:3])
        hue = got.mean(axis=0) / max(got.mean(axis=0).max(), 1.0)
        np.testing.assert_allclose(hue, rgb / rgb.max(), atol=0.12)
    finally:
        p.disconnect(cid)


def test_unknown_shape_key_is_rejected():
    cid = p.connect(p.DIRECT)
    try:
        factory = BodyFactory(cid)
        bad = replace(CATALOG[0], shape="proc:spaceship")
        with pytest.raises(KeyError, match="spaceship"):
            factory.spawn(bad, (0, 0, 0), 0.0)
        with pytest.raises(ValueError, match="urdf:"):
            factory.spawn(replace(CATALOG[0], shape="spaceship"), (0, 0, 0), 0.0)
        assert set(procedural_shapes()) == {
            v.shape.split(":", 1)[1] for v in KINDS.values() if v.shape.startswith("proc:")
        }
    finally:
        p.disconnect(cid)


def test_lathe_mesh_is_well_formed():
    profile = [(0.0, 0.0), (0.05, 0.0), (0.06, 0.04), (0.055, 0.04), (0.0, 0.005)]
    verts, indices, normals, uvs = lathe_mesh(profile, segments=16)
    assert len(verts) == len(normals) == len(uvs)
    assert len(indices) % 3 == 0 and max(indices) < len(verts) and min(indices) >= 0
    assert np.allclose(np.linalg.norm(np.array(normals), axis=1), 1.0)
    # The first segment is the underside: its normals point down.
    assert all(n[2] < -0.99 for n in normals[: 2 * 17])
    # Triangles face the same way as their vertex normals.
    v = np.array(verts)
    n = np.array(normals)
    tri = np.array(indices).reshape(-1, 3)
    face_n = np.cross(v[tri[:, 1]] - v[tri[:, 0]], v[tri[:, 2]] - v[tri[:, 0]])
    good = np.linalg.norm(face_n, axis=1) > 1e-12
    dots = np.einsum("ij,ij->i", face_n[good], n[tri[good, 0]])
    assert (dots > 0).all()


@pytest.mark.parametrize("name", ["ball-red-small", "ball-red-large", "can-red-medium"])
def test_pushed_bodies_come_to_rest(name):
    """A ball nudged at 0.2 m/s stops on the table within 2 s instead of rolling away."""
    cid, top = _connect()
    try:
        factory = BodyFactory(cid)
        body = factory.spawn(spec(name), (-0.2, 0.0, top), 0.0)
        _settle([body], cid)
        p.resetBaseVelocity(body, linearVelocity=(0.2, 0.0, 0.0), physicsClientId=cid)
        for _ in range(MAX_SETTLE_STEPS):
            p.stepSimulation(physicsClientId=cid)
        pos = p.getBasePositionAndOrientation(body, physicsClientId=cid)[0]
        assert _speed(body, cid) < REST_SPEED
        assert -0.2 < pos[0] < 0.2 and abs(pos[1]) < 0.05, "rolled too far"
        assert _aabb(body, cid)[0][2] == pytest.approx(top, abs=0.01)
    finally:
        p.disconnect(cid)


def test_a_scaled_mesh_is_found_again_by_a_later_process_without_reading_its_source(tmp_path, monkeypatch):
    """The scaled copy is named by its source and scale: a process that did not make it (no
    in-memory cache) finds it without parsing the mesh again; a changed source gets a new copy."""
    source = tmp_path / "part.obj"
    source.write_text("mtllib part.mtl\nv 1 2 3\nusemtl red\nf 1 1 1\n")
    made = scaled_mesh_file(str(source), (2.0, 1.0, 0.5))
    with open(made, encoding="utf-8") as handle:
        assert handle.read() == "v 2.000000 2.000000 1.500000\nf 1 1 1\n"

    def unreadable(*args, **kwargs):
        raise AssertionError("the source mesh was read again")

    scaled_mesh_file.cache_clear()  # as in a new worker process
    monkeypatch.setattr(assets, "open", unreadable, raising=False)
    assert scaled_mesh_file(str(source), (2.0, 1.0, 0.5)) == made
    monkeypatch.undo()
    source.write_text("v 1 1 1\nf 1 1 1\n")
    scaled_mesh_file.cache_clear()
    assert scaled_mesh_file(str(source), (2.0, 1.0, 0.5)) != made
