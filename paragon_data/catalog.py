"""The object catalog: every object a generated tabletop scene may contain.

This module is pure data (it does not import pybullet) so the scene sampler, the
language templates and the dataset tooling can all agree on what exists without
starting a simulator.  It holds

* :data:`PALETTE` -- the named colours.  Two of them are *held out*: they only
  appear in test scenes, which gives a colour-generalisation split ("pink mug"
  never occurs in training data).
* :data:`KINDS` -- the object kinds (mug, bowl, block, ...): how each is built
  (``shape``), which sizes it comes in and at what global scale, the words people
  use for it and its plural, and its measured size at scale 1.
* :data:`CATALOG` -- the product kinds x colours x sizes as :class:`ObjectSpec`
  entries, each with a stable ``catalog_id``, a natural name ("silver mug",
  "small red block"), its real extent ``dims`` and a ``footprint_radius`` used for
  collision-free placement.

Shape keys are either ``"urdf:<path relative to pybullet_data>"`` or
``"proc:<name>"`` for shapes built in code by :mod:`paragon_data.assets`.  The
unit sizes below were measured with ``pybullet.getAABB`` on bodies built by
:class:`paragon_data.assets.BodyFactory` (upright, yaw 0, scale 1); the test-suite
re-measures them, so they cannot drift silently.
"""

from __future__ import annotations

from dataclasses import dataclass
from types import MappingProxyType
from typing import Iterable, Mapping

__all__ = [
    "Colour",
    "ObjectSpec",
    "KindInfo",
    "SIZES",
    "PALETTE",
    "KINDS",
    "CATALOG",
    "colour",
    "colour_names",
    "kind_info",
    "kind_synonyms",
    "spec",
    "specs_for",
    "seen_colours",
    "held_out_colours",
]

#: Size words, smallest first.
SIZES: tuple[str, ...] = ("small", "medium", "large")


@dataclass(frozen=True)
class Colour:
    """A named colour of the palette."""

    name: str  # "silver"
    rgba: tuple[float, float, float, float]
    held_out: bool  # True: appears only in test scenes (colour generalisation split)
    synonyms: tuple[str, ...]  # other words people use for it


@dataclass(frozen=True)
class ObjectSpec:
    """One catalog entry: a kind in a colour and a size, with its physical extent."""

    catalog_id: str  # stable id, e.g. "mug-silver-medium"
    kind: str  # "mug"
    colour: str  # "silver"
    size: str  # "small" | "medium" | "large"
    name: str  # what people say: "silver mug", "small red block"
    shape: str  # builder key: "urdf:objects/mug.urdf" or "proc:bowl"
    scale: float  # global scale applied to the asset
    dims: tuple[float, float, float]  # axis-aligned size (m) after scaling, upright, yaw 0
    footprint_radius: float  # radius (m) around the body centre covering its footprint
    mass: float  # kg


@dataclass(frozen=True)
class KindInfo:
    """Everything the catalog knows about one kind of object.

    ``unit_dims`` and ``unit_footprint_radius`` are at scale 1 and scale linearly;
    ``unit_mass`` scales with the cube of the scale.
    """

    kind: str
    shape: str
    sizes: tuple[tuple[str, float], ...]  # (size word, global scale), smallest first
    synonyms: tuple[str, ...]
    plural: str
    unit_dims: tuple[float, float, float]
    unit_footprint_radius: float
    unit_mass: float

    def scale_of(self, size: str) -> float:
        """Global scale used for ``size``; KeyError if the kind has no such size."""
        for word, scale in self.sizes:
            if word == size:
                return scale
        raise KeyError(f"kind {self.kind!r} has no size {size!r}; sizes: {self.size_words}")

    @property
    def size_words(self) -> tuple[str, ...]:
        """Sizes this kind comes in, smallest first."""
        return tuple(word for word, _ in self.sizes)


# ----------------------------------------------------------------------- palette

PALETTE: tuple[Colour, ...] = (
    Colour("red", (0.85, 0.10, 0.10, 1.0), False, ("scarlet", "crimson")),
    Colour("green", (0.10, 0.65, 0.15, 1.0), False, ()),
    Colour("blue", (0.10, 0.25, 0.85, 1.0), False, ("navy",)),
    Colour("yellow", (0.95, 0.85, 0.10, 1.0), False, ("golden",)),
    Colour("orange", (1.00, 0.50, 0.05, 1.0), False, ()),
    Colour("purple", (0.50, 0.15, 0.65, 1.0), False, ("violet", "lilac")),
    Colour("white", (0.95, 0.95, 0.95, 1.0), False, ("ivory",)),
    Colour("black", (0.06, 0.06, 0.06, 1.0), False, ("dark",)),
    Colour("silver", (0.70, 0.72, 0.75, 1.0), False, ("grey", "gray", "metal", "metallic")),
    Colour("brown", (0.45, 0.27, 0.10, 1.0), False, ("wooden", "chocolate")),
    # Held out: only in test scenes.
    Colour("pink", (1.00, 0.50, 0.70, 1.0), True, ("rose",)),
    Colour("teal", (0.00, 0.50, 0.50, 1.0), True, ("turquoise", "cyan")),
)

_COLOURS: Mapping[str, Colour] = MappingProxyType({c.name: c for c in PALETTE})


def colour(name: str) -> Colour:
    """Look up a palette colour by name (KeyError with the known names)."""
    try:
        return _COLOURS[name]
    except KeyError:
        raise KeyError(f"unknown colour {name!r}; palette: {', '.join(_COLOURS)}") from None


def colour_names() -> tuple[str, ...]:
    """Names of all palette colours, in palette order."""
    return tuple(_COLOURS)


def seen_colours() -> frozenset[str]:
    """Colours that may appear in training scenes."""
    return frozenset(c.name for c in PALETTE if not c.held_out)


def held_out_colours() -> frozenset[str]:
    """Colours reserved for test scenes."""
    return frozenset(c.name for c in PALETTE if c.held_out)


# ------------------------------------------------------------------------- kinds
# unit_dims: measured by pybullet.getAABB on a BodyFactory body at scale 1 (upright,
# yaw 0).  Duck and teddy bear meshes are Y-up and are measured after the +90 deg
# roll that stands them up; the teddy includes the 4 mm stand under its feet.
# loadURDF reports up to 2 mm more per axis (its importer uses a larger collision
# margin), mesh hulls about 4 mm more than their raw vertices.  Margins do not
# scale, so the hull-based kinds (mug, duck, teddy, plate, cup, cone) come in one
# size at scale 1.  unit_footprint_radius: for round kinds half the diameter, for
# boxes half the diagonal, for mug/duck/teddy the largest horizontal distance of a
# collision vertex from the bounding-box centre plus the 2 mm hull margin, for the
# bowl the corners of its tilted wall slabs.

_M = "medium"

_KIND_TABLE: tuple[KindInfo, ...] = (
    KindInfo(
        "mug", "urdf:objects/mug.urdf", ((_M, 1.0),), ("coffee mug",), "mugs", (0.0860, 0.1256, 0.1040), 0.0630, 0.30
    ),
    KindInfo(
        "duck",
        "urdf:duck_vhacd.urdf",
        ((_M, 1.0),),
        ("rubber duck", "duckie"),
        "ducks",
        (0.0867, 0.0620, 0.0814),
        0.0450,
        0.05,
    ),
    KindInfo(
        "teddy bear",
        "urdf:teddy_vhacd.urdf",
        ((_M, 1.0),),
        ("teddy", "bear", "plush toy"),
        "teddy bears",
        (0.0801, 0.0667, 0.0972),
        0.0410,
        0.15,
    ),
    KindInfo(
        "block",
        "urdf:cube_small.urdf",
        (("small", 1.0), ("large", 1.6)),
        ("cube", "brick"),
        "blocks",
        (0.0500, 0.0500, 0.0500),
        0.0354,
        0.10,
    ),
    KindInfo(
        "lego brick",
        "urdf:lego/lego.urdf",
        ((_M, 1.5),),
        ("lego", "toy brick"),
        "lego bricks",
        (0.0320, 0.0320, 0.0230),
        0.0227,
        0.01,
    ),
    KindInfo(
        "jenga block",
        "urdf:jenga/jenga.urdf",
        ((_M, 1.0),),
        ("jenga piece",),
        "jenga blocks",
        (0.1500, 0.0500, 0.0300),
        0.0791,
        0.05,
    ),
    KindInfo(
        "ball",
        "urdf:sphere_small.urdf",
        (("small", 1.0), ("large", 1.5)),
        ("sphere",),
        "balls",
        (0.0600, 0.0600, 0.0600),
        0.0300,
        0.06,
    ),
    KindInfo("plate", "proc:plate", ((_M, 1.0),), ("dinner plate",), "plates", (0.1840, 0.1840, 0.0220), 0.0920, 0.35),
    KindInfo(
        "bowl",
        "proc:bowl",
        (("small", 0.8), ("large", 1.2)),
        ("dish",),
        "bowls",
        (0.1400, 0.1400, 0.0627),
        0.0715,
        0.25,
    ),
    KindInfo("cup", "proc:cup", ((_M, 1.0),), ("beaker", "tumbler"), "cups", (0.0740, 0.0740, 0.0990), 0.0370, 0.15),
    KindInfo(
        "box",
        "proc:box",
        (("small", 0.8), ("large", 1.3)),
        ("carton", "crate"),
        "boxes",
        (0.1000, 0.0700, 0.0500),
        0.0611,
        0.15,
    ),
    KindInfo("can", "proc:can", ((_M, 1.0),), ("cylinder", "tin"), "cans", (0.0660, 0.0660, 0.1200), 0.0330, 0.35),
    KindInfo("cone", "proc:cone", ((_M, 1.0),), ("traffic cone",), "cones", (0.0840, 0.0840, 0.0940), 0.0420, 0.10),
)

KINDS: Mapping[str, KindInfo] = MappingProxyType({k.kind: k for k in _KIND_TABLE})


def kind_info(kind: str) -> KindInfo:
    """Look up a kind (KeyError with the known kinds)."""
    try:
        return KINDS[kind]
    except KeyError:
        raise KeyError(f"unknown kind {kind!r}; kinds: {', '.join(KINDS)}") from None


def kind_synonyms(kind: str) -> tuple[str, ...]:
    """Other words people use for ``kind`` (not including the kind itself)."""
    return kind_info(kind).synonyms


# ----------------------------------------------------------------------- catalog


def _catalog_id(kind: str, colour_name: str, size: str) -> str:
    return f"{kind.replace(' ', '-')}-{colour_name}-{size}"


def _display_name(info: KindInfo, colour_name: str, size: str) -> str:
    """ "silver mug"; the size word only when the kind comes in several sizes."""
    if len(info.sizes) > 1:
        return f"{size} {colour_name} {info.kind}"
    return f"{colour_name} {info.kind}"


def _make_spec(info: KindInfo, col: Colour, size: str, scale: float) -> ObjectSpec:
    dims = tuple(round(d * scale, 4) for d in info.unit_dims)
    # Never smaller than the half-diagonal bound of the box footprint's long side.
    radius = max(info.unit_footprint_radius * scale, max(dims[0], dims[1]) / 2)
    return ObjectSpec(
        catalog_id=_catalog_id(info.kind, col.name, size),
        kind=info.kind,
        colour=col.name,
        size=size,
        name=_display_name(info, col.name, size),
        shape=info.shape,
        scale=scale,
        dims=(dims[0], dims[1], dims[2]),
        footprint_radius=round(radius, 4),
        mass=round(info.unit_mass * scale**3, 4),
    )


def _build_catalog() -> tuple[ObjectSpec, ...]:
    return tuple(
        _make_spec(info, col, size, scale) for info in _KIND_TABLE for size, scale in info.sizes for col in PALETTE
    )


CATALOG: tuple[ObjectSpec, ...] = _build_catalog()

_BY_ID: Mapping[str, ObjectSpec] = MappingProxyType({s.catalog_id: s for s in CATALOG})


def spec(catalog_id: str) -> ObjectSpec:
    """Look up a catalog entry by id (KeyError naming the id and an example id)."""
    try:
        return _BY_ID[catalog_id]
    except KeyError:
        raise KeyError(
            f"no catalog entry {catalog_id!r}; ids look like 'kind-colour-size', e.g. {CATALOG[0].catalog_id!r}"
        ) from None


def specs_for(colours_allowed: Iterable[str] | None = None) -> tuple[ObjectSpec, ...]:
    """Catalog entries whose colour is in ``colours_allowed`` (all when ``None``).

    Unknown colour names raise KeyError so a typo cannot silently empty a split.
    """
    if colours_allowed is None:
        return CATALOG
    allowed = set(colours_allowed)
    unknown = allowed - set(_COLOURS)
    if unknown:
        raise KeyError(f"unknown colours {sorted(unknown)}; palette: {', '.join(_COLOURS)}")
    return tuple(s for s in CATALOG if s.colour in allowed)


def _check_catalog() -> None:
    """Invariants checked at import: unique ids and names, sane geometry."""
    if len(_BY_ID) != len(CATALOG):
        raise AssertionError("duplicate catalog ids")
    if len({s.name for s in CATALOG}) != len(CATALOG):
        raise AssertionError("duplicate catalog names")
    for s in CATALOG:
        if s.size not in SIZES or min(s.dims) <= 0 or s.mass <= 0:
            raise AssertionError(f"bad catalog entry {s}")
        if s.footprint_radius + 1e-9 < max(s.dims[0], s.dims[1]) / 2:
            raise AssertionError(f"footprint too small for {s.catalog_id}")


_check_catalog()
