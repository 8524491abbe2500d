"""Turn catalog :class:`~paragon_data.catalog.ObjectSpec` entries into PyBullet bodies.

:class:`BodyFactory` is bound to one PyBullet client (several clients may live in
one process, so every PyBullet call passes ``physicsClientId``).  It builds the
collision and visual shapes for a ``(shape, scale)`` pair once, caches their ids and
reuses them for every body of that shape, so a ten-object scene does not reload or
re-hull meshes ten times.

Two families of shapes exist, named by the ``shape`` field of a spec:

* ``"urdf:<path>"`` -- a single-link URDF from ``pybullet_data``.  The URDF is parsed
  (origin, mesh file and mesh scale of its visual and collision elements) and
  rebuilt with ``createCollisionShape``/``createVisualShape`` so the shapes can be
  cached; :func:`loadURDF` could not share them.  A few assets are authored lying on
  their side (Y-up meshes) and get an upright rotation, see ``_URDF_UPRIGHT``.
* ``"proc:<name>"`` -- a shape built in code: lathe meshes made from a radial
  profile (plate, bowl, cup, cone) and primitives (box, can).  Visuals are
  OBJ files written once per content (see :func:`mesh_file`), collisions are convex hulls of the
  outer profile, primitives, or, for the open bowl, a compound of a base disc and
  tilted wall slabs so things can sit inside it.

Shapes stay in their asset frame; instead the body's inertial frame (its centre of
mass) is put at the centre of the collision shape's axis-aligned bounding box,
measured once per ``(shape, scale)``.  PyBullet reports a body's base pose as its
inertial frame, so ``getBasePositionAndOrientation`` of a spawned body is the centre
of the object's box, and :meth:`BodyFactory.spawn` only needs ``spec.dims`` to put
the lowest point of the body 1 mm above the table top.

The tall, small-footed teddy bear gets a hidden 4 mm collision slab under its feet
(``_URDF_STAND``) so it stands instead of toppling; the ball gets a high rolling
friction so it stops.  Catalog ``dims`` are the sizes these bodies really have.
"""

from __future__ import annotations

import functools
import hashlib
import math
import os
import tempfile
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from typing import Any, Callable, Sequence

import pybullet as p
import pybullet_data

from paragon_data.catalog import ObjectSpec, colour

__all__ = [
    "BodyFactory",
    "ShapeHandle",
    "SPAWN_CLEARANCE",
    "lathe_mesh",
    "procedural_shapes",
]

#: Gap (m) left between the table top and the lowest point of a freshly spawned body.
SPAWN_CLEARANCE = 0.001

Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]

_IDENTITY: Quat = (0.0, 0.0, 0.0, 1.0)

# URDF assets whose meshes are authored Y-up: roll them +90 deg about x so they stand.
_URDF_UPRIGHT: dict[str, Vec3] = {
    "duck_vhacd.urdf": (math.pi / 2, 0.0, 0.0),
    "teddy_vhacd.urdf": (math.pi / 2, 0.0, 0.0),
}

# Top-heavy assets standing on small feet get an invisible stand: a thin collision
# slab under the feet covering this fraction of the footprint, so they do not topple.
_URDF_STAND: dict[str, float] = {
    "teddy_vhacd.urdf": 0.6,
}
_STAND_THICKNESS = 0.004

# Contact parameters: firm friction so bodies stop sliding, a little rolling and
# spinning friction so nothing creeps, no bounce.
_LATERAL_FRICTION = 0.8
_SPINNING_FRICTION = 0.002
_ROLLING_FRICTION = 0.0005
_BALL_ROLLING_FRICTION = 0.01  # balls would roll forever without it
_RESTITUTION = 0.0


# --------------------------------------------------------------------------- parts


@dataclass
class _Part:
    """One pybullet geometry (already scaled) plus its frame in the asset's link frame."""

    geom: int
    args: dict[str, Any]
    pos: Vec3 = (0.0, 0.0, 0.0)
    orn: Quat = _IDENTITY


@dataclass
class _Recipe:
    """Everything needed to create the shapes of one (shape, scale) pair."""

    collision: list[_Part]
    visual: list[_Part]
    round_rolling: bool = False  # a ball: needs high rolling friction


@dataclass(frozen=True)
class ShapeHandle:
    """Cached PyBullet shape ids for one ``(shape, scale)`` pair."""

    shape: str
    scale: float
    collision_id: int
    visual_id: int
    center_offset: Vec3  # AABB centre in the link frame (= inertial frame position)
    round_rolling: bool = False  # spawned with the ball's rolling friction


# ------------------------------------------------------------------- lathe meshes


def lathe_mesh(
    profile: Sequence[tuple[float, float]], segments: int = 32
) -> tuple[list[Vec3], list[int], list[Vec3], list[tuple[float, float]]]:
    """Revolve a radial profile about the z axis into a triangle mesh.

    ``profile`` is a polyline of ``(r, z)`` points traversed so that the solid lies
    to the left (outer surface bottom-to-top, inner surface top-to-bottom); the
    triangles then face away from the material.  Each profile segment gets its
    own rings of vertices so the profile's corners stay sharp while the surface
    of revolution is smooth.

    Returns ``(vertices, indices, normals, uvs)`` for ``createVisualShape``.
    """
    verts: list[Vec3] = []
    normals: list[Vec3] = []
    uvs: list[tuple[float, float]] = []
    indices: list[int] = []
    n_seg = len(profile) - 1
    for s in range(n_seg):
        (r0, z0), (r1, z1) = profile[s], profile[s + 1]
        dr, dz = r1 - r0, z1 - z0
        length = math.hypot(dr, dz)
        if length < 1e-12:
            continue
        nr, nz = dz / length, -dr / length  # outward normal in the (r, z) plane
        base = len(verts)
        for r, z, v in ((r0, z0, s / n_seg), (r1, z1, (s + 1) / n_seg)):
            for j in range(segments + 1):
                phi = 2.0 * math.pi * j / segments
                c, si = math.cos(phi), math.sin(phi)
                verts.append((r * c, r * si, z))
                normals.append((nr * c, nr * si, nz))
                uvs.append((j / segments, v))
        ring = segments + 1
        for j in range(segments):
            a, b = base + j, base + j + 1
            c_, d = base + ring + j + 1, base + ring + j
            indices.extend((a, b, c_, a, c_, d))
    return verts, indices, normals, uvs


def _revolve_points(profile: Sequence[tuple[float, float]], segments: int = 32) -> list[Vec3]:
    """Points of the surface of revolution of ``profile`` (for convex hulls)."""
    pts: list[Vec3] = []
    for r, z in profile:
        if r < 1e-9:
            pts.append((0.0, 0.0, z))
            continue
        for j in range(segments):
            phi = 2.0 * math.pi * j / segments
            pts.append((r * math.cos(phi), r * math.sin(phi), z))
    return pts


def _scaled(points: Sequence[Vec3], scale: float) -> list[Vec3]:
    return [(x * scale, y * scale, z * scale) for x, y, z in points]


def _lathe_visual(profile: Sequence[tuple[float, float]], scale: float) -> _Part:
    return _Part(p.GEOM_MESH, {"fileName": _lathe_file(tuple(profile), scale), "meshScale": (1.0, 1.0, 1.0)})


@functools.lru_cache(maxsize=None)
def _lathe_file(profile: tuple[tuple[float, float], ...], scale: float) -> str:
    """The OBJ file of a lathe mesh, made once per process and profile."""
    verts, indices, normals, uvs = lathe_mesh(profile)
    return mesh_file(_scaled(verts, scale), indices, normals, uvs)


def mesh_file(
    verts: Sequence[Vec3], indices: Sequence[int], normals: Sequence[Vec3], uvs: Sequence[tuple[float, float]]
) -> str:
    """Write a triangle mesh as a Wavefront OBJ; return its path.

    Visual meshes go through a file, not ``vertices=``: the EGL renderer plugin cannot convert
    in-memory meshes (the body is invisible) and crashes after ``resetSimulation`` with them.
    """
    lines = [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in verts]
    lines += [f"vn {x:.6f} {y:.6f} {z:.6f}" for x, y, z in normals]
    lines += [f"vt {u:.6f} {v:.6f}" for u, v in uvs]
    for k in range(0, len(indices), 3):
        a, b, c = (i + 1 for i in indices[k : k + 3])
        lines.append(f"f {a}/{a}/{a} {b}/{b}/{b} {c}/{c}/{c}")
    return _cached_obj("\n".join(lines) + "\n")


@functools.lru_cache(maxsize=None)
def scaled_mesh_file(path: str, mesh_scale: Vec3) -> str:
    """A copy of the OBJ at ``path`` with its vertices scaled, materials dropped; return its path.

    The EGL renderer caches visual meshes by file name and ignores a second ``meshScale`` of
    the same file, so a small and a large block would render at one size. Each scaled copy has
    its own name, made from the source file (path, size, mtime) and the scale, so a later
    process finds the copy without re-reading the mesh. Colours come from the catalog, so the
    materials are not needed.
    """
    source = os.stat(path)
    key = f"{os.path.abspath(path)}|{source.st_size}|{source.st_mtime_ns}|{mesh_scale!r}"
    known = os.path.join(_mesh_folder(), "scaled-" + hashlib.sha256(key.encode()).hexdigest()[:16] + ".obj")
    if os.path.exists(known):  # made by an earlier process: skip re-reading a large mesh
        return known
    sx, sy, sz = mesh_scale
    out = []
    with open(path, encoding="utf-8", errors="replace") as handle:
        for line in handle:
            if line.startswith("v "):
                x, y, z = (float(v) for v in line.split()[1:4])
                out.append(f"v {x * sx:.6f} {y * sy:.6f} {z * sz:.6f}\n")
            elif not line.startswith(("mtllib", "usemtl")):
                out.append(line)
    return _cached_obj("".join(out), known)


def _mesh_folder() -> str:
    return os.path.join(tempfile.gettempdir(), f"paragon-meshes-{os.getuid()}")


def _cached_obj(text: str, path: str | None = None) -> str:
    """Store OBJ text once, atomically, in a per-user temp folder; return its path.

    The file is named by the text's hash unless ``path`` names it (by what it was made from).
    """
    folder = _mesh_folder()
    path = path or os.path.join(folder, hashlib.sha256(text.encode()).hexdigest()[:16] + ".obj")
    if not os.path.exists(path):
        os.makedirs(folder, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=folder, suffix=".tmp")
        with os.fdopen(fd, "w", encoding="utf-8") as handle:
            handle.write(text)
        os.replace(tmp, path)
    return path


def _hull_collision(profile: Sequence[tuple[float, float]], scale: float) -> _Part:
    return _Part(p.GEOM_MESH, {"vertices": _scaled(_revolve_points(profile), scale)})


# ------------------------------------------------------------- procedural shapes
# Unit geometry (scale 1.0), metres.  The catalog's measured dims follow from these.

_PLATE_OUTER = [(0.0, 0.0), (0.060, 0.0), (0.066, 0.004), (0.078, 0.010), (0.090, 0.018)]
_PLATE_PROFILE = _PLATE_OUTER + [(0.086, 0.018), (0.075, 0.011), (0.062, 0.007), (0.0, 0.007)]

_BOWL_RB, _BOWL_RT, _BOWL_H, _BOWL_T = 0.040, 0.070, 0.060, 0.006
_BOWL_PROFILE = [
    (0.0, 0.0),
    (_BOWL_RB, 0.0),
    (0.058, 0.020),
    (0.066, 0.040),
    (_BOWL_RT, _BOWL_H),
    (_BOWL_RT - _BOWL_T, _BOWL_H),
    (0.060, 0.040),
    (0.052, 0.022),
    (0.036, _BOWL_T),
    (0.0, _BOWL_T),
]
_BOWL_WALLS = 16

_CUP_OUTER = [(0.0, 0.0), (0.029, 0.0), (0.030, 0.002), (0.035, 0.095)]
_CUP_PROFILE = _CUP_OUTER + [(0.031, 0.095), (0.026, 0.006), (0.0, 0.006)]

_CONE_PROFILE = [(0.0, 0.0), (0.040, 0.0), (0.004, 0.088), (0.0, 0.090)]

_BOX_HALF = (0.05, 0.035, 0.025)
_CAN_R, _CAN_H = 0.033, 0.12


def _plate(scale: float) -> _Recipe:
    return _Recipe([_hull_collision(_PLATE_OUTER, scale)], [_lathe_visual(_PLATE_PROFILE, scale)])


def _bowl(scale: float) -> _Recipe:
    """Open bowl: base disc plus a ring of slabs tilted to follow the flared wall."""
    rb, rt, h, t = (v * scale for v in (_BOWL_RB, _BOWL_RT, _BOWL_H, _BOWL_T))
    parts = [
        _Part(p.GEOM_CYLINDER, {"radius": rb, "height": t}, (0.0, 0.0, t / 2)),
    ]
    tilt = math.atan2(rt - rb, h)
    slant = math.hypot(rt - rb, h)
    r_mid = (rb + rt) / 2 - (t / 2) * math.cos(tilt)
    width = 2 * math.pi * r_mid / _BOWL_WALLS * 1.15
    for k in range(_BOWL_WALLS):
        phi = 2 * math.pi * k / _BOWL_WALLS
        orn = _quat_mul(_yaw_quat(phi), _rpy_quat((0.0, tilt, 0.0)))
        pos = (r_mid * math.cos(phi), r_mid * math.sin(phi), h / 2)
        parts.append(_Part(p.GEOM_BOX, {"halfExtents": (t / 2, width / 2, slant / 2)}, pos, orn))
    return _Recipe(parts, [_lathe_visual(_BOWL_PROFILE, scale)])


def _cup(scale: float) -> _Recipe:
    return _Recipe([_hull_collision(_CUP_OUTER, scale)], [_lathe_visual(_CUP_PROFILE, scale)])


def _cone(scale: float) -> _Recipe:
    return _Recipe([_hull_collision(_CONE_PROFILE, scale)], [_lathe_visual(_CONE_PROFILE, scale)])


def _box(scale: float) -> _Recipe:
    half = tuple(v * scale for v in _BOX_HALF)
    return _Recipe(
        [_Part(p.GEOM_BOX, {"halfExtents": half})],
        [_Part(p.GEOM_BOX, {"halfExtents": half})],
    )


def _can(scale: float) -> _Recipe:
    r, h = _CAN_R * scale, _CAN_H * scale
    return _Recipe(
        [_Part(p.GEOM_CYLINDER, {"radius": r, "height": h})],
        [_Part(p.GEOM_CYLINDER, {"radius": r, "length": h})],
    )


_PROC_BUILDERS: dict[str, Callable[[float], _Recipe]] = {
    "plate": _plate,
    "bowl": _bowl,
    "cup": _cup,
    "cone": _cone,
    "box": _box,
    "can": _can,
}


def procedural_shapes() -> tuple[str, ...]:
    """Names accepted after ``proc:`` in a spec's ``shape``."""
    return tuple(sorted(_PROC_BUILDERS))


# ------------------------------------------------------------------ math helpers


def _quat_mul(a: Sequence[float], b: Sequence[float]) -> Quat:
    """Hamilton product ``a * b`` of ``(x, y, z, w)`` quaternions."""
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return (
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
        aw * bw - ax * bx - ay * by - az * bz,
    )


def _quat_rotate(q: Sequence[float], v: Sequence[float]) -> Vec3:
    """Rotate vector ``v`` by unit quaternion ``q``."""
    x, y, z, w = q
    vx, vy, vz = v
    # t = 2 * cross(q.xyz, v); v' = v + w * t + cross(q.xyz, t)
    tx, ty, tz = 2 * (y * vz - z * vy), 2 * (z * vx - x * vz), 2 * (x * vy - y * vx)
    return (
        vx + w * tx + (y * tz - z * ty),
        vy + w * ty + (z * tx - x * tz),
        vz + w * tz + (x * ty - y * tx),
    )


def _yaw_quat(yaw: float) -> Quat:
    return (0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2))


def _rpy_quat(rpy: Sequence[float]) -> Quat:
    """URDF roll-pitch-yaw (fixed axes x, y, z) to quaternion."""
    roll, pitch, yaw = rpy
    qx = (math.sin(roll / 2), 0.0, 0.0, math.cos(roll / 2))
    qy = (0.0, math.sin(pitch / 2), 0.0, math.cos(pitch / 2))
    return _quat_mul(_yaw_quat(yaw), _quat_mul(qy, qx))


# ------------------------------------------------------------------- URDF parsing


def _floats(text: str | None, default: Sequence[float]) -> tuple[float, ...]:
    if not text:
        return tuple(default)
    return tuple(float(v) for v in text.split())


def _urdf_part(elem: ET.Element, urdf_dir: str, scale: float, upright: Quat, visual: bool) -> _Part:
    """Convert one URDF ``<visual>``/``<collision>`` element into a scaled part."""
    origin = elem.find("origin")
    xyz = _floats(origin.get("xyz") if origin is not None else None, (0, 0, 0))
    rpy = _floats(origin.get("rpy") if origin is not None else None, (0, 0, 0))
    geom = elem.find("geometry")
    if geom is None or len(geom) == 0:
        raise ValueError("URDF element without geometry")
    g = geom[0]
    if g.tag == "mesh":
        mesh_scale = tuple(s * scale for s in _floats(g.get("scale"), (1, 1, 1)))
        file_name = os.path.join(urdf_dir, g.get("filename", ""))
        if visual:
            part = _Part(p.GEOM_MESH, {"fileName": scaled_mesh_file(file_name, mesh_scale), "meshScale": (1, 1, 1)})
        else:
            part = _Part(p.GEOM_MESH, {"fileName": file_name, "meshScale": mesh_scale})
    elif g.tag == "box":
        size = _floats(g.get("size"), (1, 1, 1))
        part = _Part(p.GEOM_BOX, {"halfExtents": tuple(s * scale / 2 for s in size)})
    elif g.tag == "sphere":
        part = _Part(p.GEOM_SPHERE, {"radius": float(g.get("radius", "0")) * scale})
    elif g.tag == "cylinder":
        key = "length" if visual else "height"
        part = _Part(
            p.GEOM_CYLINDER,
            {"radius": float(g.get("radius", "0")) * scale, key: float(g.get("length", "0")) * scale},
        )
    else:
        raise ValueError(f"unsupported URDF geometry <{g.tag}>")
    part.pos = _quat_rotate(upright, tuple(v * scale for v in xyz))
    part.orn = _quat_mul(upright, _rpy_quat(rpy))
    return part


def _obj_vertices(path: str) -> list[Vec3]:
    """Vertex positions (``v`` lines) of a Wavefront OBJ file."""
    verts: list[Vec3] = []
    with open(path, encoding="utf-8", errors="replace") as fh:
        for line in fh:
            if line.startswith("v "):
                x, y, z = (float(v) for v in line.split()[1:4])
                verts.append((x, y, z))
    return verts


def _part_points(part: _Part) -> list[Vec3]:
    """Corner/vertex points of a mesh or box part, in the asset frame."""
    if "fileName" in part.args:
        sx, sy, sz = part.args["meshScale"]
        local = [(x * sx, y * sy, z * sz) for x, y, z in _obj_vertices(part.args["fileName"])]
    elif "halfExtents" in part.args:
        hx, hy, hz = part.args["halfExtents"]
        local = [(i * hx, j * hy, k * hz) for i in (-1, 1) for j in (-1, 1) for k in (-1, 1)]
    else:
        raise ValueError("stand support needs mesh or box collision parts")
    out = []
    for v in local:
        x, y, z = _quat_rotate(part.orn, v)
        out.append((x + part.pos[0], y + part.pos[1], z + part.pos[2]))
    return out


def _stand_part(parts: list[_Part], fraction: float) -> _Part:
    """A thin slab under the lowest point of ``parts``, centred on their footprint.

    Its top is embedded half a thickness into the feet, so the slab's underside is
    level with the hull's collision margin below the lowest vertex.
    """
    pts = [pt for part in parts for pt in _part_points(part)]
    xs, ys, zs = zip(*pts)
    cx, cy = (min(xs) + max(xs)) / 2, (min(ys) + max(ys)) / 2
    half = (fraction * (max(xs) - min(xs)) / 2, fraction * (max(ys) - min(ys)) / 2)
    return _Part(
        p.GEOM_BOX,
        {"halfExtents": (half[0], half[1], _STAND_THICKNESS / 2)},
        (cx, cy, min(zs)),
    )


def _urdf_recipe(rel_path: str, scale: float) -> _Recipe:
    """Parse a single-link pybullet_data URDF into a recipe at ``scale``."""
    path = os.path.join(pybullet_data.getDataPath(), rel_path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"URDF asset not found in pybullet_data: {rel_path}")
    root = ET.parse(path).getroot()
    links = root.findall("link")
    if len(links) != 1:
        raise ValueError(f"{rel_path}: expected one link, found {len(links)}")
    link = links[0]
    urdf_dir = os.path.dirname(path)
    upright = _rpy_quat(_URDF_UPRIGHT.get(rel_path, (0.0, 0.0, 0.0)))
    collision = [_urdf_part(e, urdf_dir, scale, upright, False) for e in link.findall("collision")]
    visual = [_urdf_part(e, urdf_dir, scale, upright, True) for e in link.findall("visual")]
    if not collision or not visual:
        raise ValueError(f"{rel_path}: needs both a visual and a collision element")
    if rel_path in _URDF_STAND:
        collision.append(_stand_part(collision, _URDF_STAND[rel_path]))
    is_ball = all(part.geom == p.GEOM_SPHERE for part in collision)
    return _Recipe(collision, visual, round_rolling=is_ball)


@functools.lru_cache(maxsize=None)
def _recipe(shape: str, scale: float) -> _Recipe:
    """Dispatch a spec's ``shape`` key to the URDF parser or a procedural builder.

    Made once per process and ``(shape, scale)``: every world of a worker builds its shapes
    from the same recipe (which nothing modifies)."""
    family, _, name = shape.partition(":")
    if family == "urdf":
        return _urdf_recipe(name, scale)
    if family == "proc":
        builder = _PROC_BUILDERS.get(name)
        if builder is None:
            raise KeyError(f"unknown procedural shape {name!r}; known: {', '.join(procedural_shapes())}")
        return builder(scale)
    raise ValueError(f"shape key must start with 'urdf:' or 'proc:', got {shape!r}")


# ------------------------------------------------------------------------ factory


class BodyFactory:
    """Spawns catalog objects as dynamic bodies in one PyBullet client.

    Shapes are cached per ``(shape, scale)``; call :meth:`forget` after
    ``resetSimulation`` because the cached ids are then stale.
    """

    def __init__(self, physicsClientId: int) -> None:
        self.physicsClientId = physicsClientId
        self._cache: dict[tuple[str, float], ShapeHandle] = {}

    def __repr__(self) -> str:
        return f"BodyFactory(physicsClientId={self.physicsClientId}, cached={len(self._cache)})"

    # -- shapes -------------------------------------------------------------

    def shapes_for(self, spec: ObjectSpec) -> ShapeHandle:
        """Return (building on first use) the cached shapes for ``spec``."""
        key = (spec.shape, round(spec.scale, 6))
        handle = self._cache.get(key)
        if handle is None:
            handle = self._build(spec.shape, spec.scale)
            self._cache[key] = handle
        return handle

    @property
    def cached_shape_count(self) -> int:
        """Number of distinct ``(shape, scale)`` pairs built so far."""
        return len(self._cache)

    def forget(self) -> None:
        """Drop all cached shape ids (use after ``resetSimulation``)."""
        self._cache.clear()

    def _build(self, shape: str, scale: float) -> ShapeHandle:
        recipe = _recipe(shape, scale)
        collision_id = self._create_collision(recipe.collision)
        visual_id = self._create_visual(recipe.visual)
        return ShapeHandle(
            shape=shape,
            scale=scale,
            collision_id=collision_id,
            visual_id=visual_id,
            center_offset=self._aabb_center(collision_id),
            round_rolling=recipe.round_rolling,
        )

    def _aabb_center(self, collision_id: int) -> Vec3:
        """Centre of the collision shape's AABB in the link frame, measured in pybullet."""
        cid = self.physicsClientId
        far = -50.0  # well away from any scene; the probe lives for two calls only
        probe = p.createMultiBody(
            baseMass=0,
            baseCollisionShapeIndex=collision_id,
            basePosition=(0.0, 0.0, far),
            physicsClientId=cid,
        )
        lo, hi = p.getAABB(probe, -1, physicsClientId=cid)
        p.removeBody(probe, physicsClientId=cid)
        return ((lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, (lo[2] + hi[2]) / 2 - far)

    def _create_collision(self, parts: list[_Part]) -> int:
        cid = self.physicsClientId
        if len(parts) == 1:
            part = parts[0]
            sid = p.createCollisionShape(
                part.geom,
                collisionFramePosition=part.pos,
                collisionFrameOrientation=part.orn,
                physicsClientId=cid,
                **part.args,
            )
        else:
            if any("vertices" in part.args for part in parts):
                raise ValueError("compound collisions cannot hold in-memory meshes")
            sid = p.createCollisionShapeArray(
                shapeTypes=[part.geom for part in parts],
                radii=[part.args.get("radius", 0.0) for part in parts],
                halfExtents=[part.args.get("halfExtents", (0.0, 0.0, 0.0)) for part in parts],
                lengths=[part.args.get("height", 0.0) for part in parts],
                fileNames=[part.args.get("fileName", "") for part in parts],
                meshScales=[part.args.get("meshScale", (1.0, 1.0, 1.0)) for part in parts],
                collisionFramePositions=[part.pos for part in parts],
                collisionFrameOrientations=[part.orn for part in parts],
                physicsClientId=cid,
            )
        if sid < 0:
            raise RuntimeError("pybullet failed to create a collision shape")
        return sid

    def _create_visual(self, parts: list[_Part]) -> int:
        if len(parts) != 1:
            raise ValueError("exactly one visual element per asset is supported")
        part = parts[0]
        vid = p.createVisualShape(
            part.geom,
            visualFramePosition=part.pos,
            visualFrameOrientation=part.orn,
            physicsClientId=self.physicsClientId,
            **part.args,
        )
        if vid < 0:
            raise RuntimeError("pybullet failed to create a visual shape")
        return vid

    # -- bodies -------------------------------------------------------------

    def spawn(self, spec: ObjectSpec, position_xyz: Sequence[float], yaw: float = 0.0) -> int:
        """Create a dynamic body for ``spec`` and return its body id.

        ``position_xyz`` is ``(x, y, z_bottom)``: ``x, y`` is where the centre of
        the body's bounding-box footprint goes, ``z_bottom`` the height of the
        surface it stands on (the table top).  The body is placed upright, rotated
        by ``yaw`` (radians) about the vertical, with its lowest point
        :data:`SPAWN_CLEARANCE` above ``z_bottom``.
        """
        cid = self.physicsClientId
        x, y, z_bottom = (float(v) for v in position_xyz)
        handle = self.shapes_for(spec)
        orientation = _yaw_quat(yaw)
        # The inertial frame sits at the bbox centre, so the link frame is offset
        # from the requested centre by the (rotated) centre offset.
        ox, oy, oz = _quat_rotate(orientation, handle.center_offset)
        center_z = z_bottom + SPAWN_CLEARANCE + spec.dims[2] / 2
        body = p.createMultiBody(
            baseMass=spec.mass,
            baseCollisionShapeIndex=handle.collision_id,
            baseVisualShapeIndex=handle.visual_id,
            basePosition=(x - ox, y - oy, center_z - oz),
            baseOrientation=orientation,
            baseInertialFramePosition=handle.center_offset,
            physicsClientId=cid,
        )
        if body < 0:
            raise RuntimeError(f"pybullet failed to create a body for {spec.catalog_id}")
        p.changeDynamics(
            body,
            -1,
            lateralFriction=_LATERAL_FRICTION,
            spinningFriction=_SPINNING_FRICTION,
            rollingFriction=_BALL_ROLLING_FRICTION if handle.round_rolling else _ROLLING_FRICTION,
            restitution=_RESTITUTION,
            physicsClientId=cid,
        )
        self.paint(body, spec)
        return body

    def paint(self, body: int, spec: ObjectSpec) -> None:
        """Colour every visual shape of ``body`` with the spec's colour, no texture."""
        p.changeVisualShape(
            body,
            -1,
            rgbaColor=colour(spec.colour).rgba,
            textureUniqueId=-1,
            physicsClientId=self.physicsClientId,
        )
