"""A batch folder as ``serve`` reads it: the manifest, the HIT rows of ``input.csv`` and the images.

The folder layout and field names are fixed by ``docs/collection.md`` (write batches) and the
verification contract (verify batches, ``kind: "verify"``: one before image and one instruction
per unit, and the authors of each HIT's instructions, who are never given it). Everything is checked on
load, so the server never starts on a batch whose HITs name a missing image or whose input rows
do not match the manifest.
"""

from __future__ import annotations

import csv
import json
import re
from dataclasses import dataclass
from datetime import datetime, timezone
from functools import cached_property
from pathlib import Path, PurePosixPath
from urllib.parse import unquote, urlsplit

MANIFEST_FORMAT = "paragon-hit-batch/1"  # paragon_data.hits.MANIFEST_FORMAT
BATCH_ID = re.compile(r"^b[0-9a-f]{8}$")
HIT_ID = re.compile(r"^b[0-9a-f]{8}-h[0-9]{4,}$")
IMAGE_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,200}$")


class BatchError(ValueError):
    """The batch folder is missing a file or its files disagree."""


KINDS = ("write", "verify")


@dataclass(frozen=True)
class Unit:
    """One unit of a HIT: ``before``/``after`` are file names inside ``BATCH_DIR/images``.

    A write unit is an image pair; a verify unit has no ``after`` ("") but the ``text`` to follow
    and the native ``image_size`` (width, height) its click is given in.
    """

    position: int
    task_id: str
    gold: bool
    before: str
    after: str = ""
    text: str = ""
    image_size: tuple[int, int] | None = None


@dataclass(frozen=True)
class Hit:
    hit_id: str
    index: int  # 1-based, in manifest order
    units: tuple[Unit, ...]
    inputs: dict[str, str]  # the input.csv row, by column
    authors: frozenset[str] = frozenset()  # casefolded worker ids who wrote a unit's text (verify batches)

    def written_by(self, annotator_id: str) -> bool:
        """Whether ``annotator_id`` wrote one of this HIT's instructions (never give it to them)."""
        return annotator_id.casefold() in self.authors


@dataclass(frozen=True)
class Batch:
    folder: Path
    batch_id: str
    kind: str  # "write" | "verify"
    created_at: datetime  # UTC
    assignments: int  # A: distinct annotators per HIT
    pairs_per_hit: int  # K
    reward_usd: float
    settings: dict
    manifest: dict
    input_columns: tuple[str, ...]
    hits: tuple[Hit, ...]

    @property
    def images_dir(self) -> Path:
        return self.folder / "images"

    def hit(self, hit_id: str) -> Hit | None:
        return self.hits_by_id.get(hit_id)

    @cached_property
    def hits_by_id(self) -> dict[str, Hit]:
        return {hit.hit_id: hit for hit in self.hits}

    def setting(self, *names: str, default=None):
        """The first of ``names`` found in the manifest's settings (or at its top level)."""
        for name in names:
            for source in (self.settings, self.manifest):
                if name in source and source[name] is not None:
                    return source[name]
        return default


def image_file_name(value: str) -> str:
    """The file name an image reference points to: a URL, a path relative to the batch, or a bare name."""
    path = unquote(urlsplit(str(value)).path) if "://" in str(value) else str(value)
    name = PurePosixPath(path.replace("\\", "/")).name
    if not IMAGE_NAME.match(name):
        raise BatchError(f"image reference {value!r} does not end in a URL-safe file name")
    return name


def parse_time(value: object) -> datetime:
    """A manifest time (ISO 8601 string or Unix seconds) as an aware UTC datetime."""
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        return datetime.fromtimestamp(float(value), tz=timezone.utc)
    if isinstance(value, str) and value:
        parsed = datetime.fromisoformat(value.replace("Z", "+00:00"))
        return parsed.replace(tzinfo=timezone.utc) if parsed.tzinfo is None else parsed.astimezone(timezone.utc)
    raise BatchError(f"batch.json created_at={value!r}: expected an ISO 8601 time")


def load_batch(folder: Path) -> Batch:
    """Read and cross-check ``batch.json``, ``input.csv`` and the images of a batch folder."""
    folder = Path(folder).resolve()
    manifest_path = folder / "batch.json"
    if not manifest_path.is_file():
        raise BatchError(f"{folder} is not a batch folder (no batch.json); make one with: paragon-data make-hits")
    try:
        manifest = json.loads(manifest_path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as error:
        raise BatchError(f"{manifest_path}: {error}") from error
    if manifest.get("format", MANIFEST_FORMAT) != MANIFEST_FORMAT:
        raise BatchError(f"{manifest_path}: format {manifest.get('format')!r}, expected {MANIFEST_FORMAT!r}")
    batch_id = str(manifest.get("batch_id", ""))
    if not BATCH_ID.match(batch_id):
        raise BatchError(f"{manifest_path}: batch_id {batch_id!r} is not 'b' + 8 hex characters")
    settings = manifest.get("settings") or {}
    if not isinstance(settings, dict):
        raise BatchError(f"{manifest_path}: settings must be an object")

    def number(name: str, kind: type, default=None):
        value = settings.get(name, manifest.get(name, default))
        if value is None or isinstance(value, bool) or not isinstance(value, (int, float)):
            raise BatchError(f"{manifest_path}: settings.{name}={value!r}: expected a number")
        return kind(value)

    kind = str(manifest.get("kind", "write"))
    if kind not in KINDS:
        raise BatchError(f"{manifest_path}: kind {kind!r}, expected one of {', '.join(KINDS)}")
    assignments = number("assignments", int)
    pairs_per_hit = number("pairs_per_hit", int)
    reward_usd = number("reward_usd", float, 0.0)
    if assignments < 1 or pairs_per_hit < 1:
        raise BatchError(f"{manifest_path}: assignments and pairs_per_hit must be at least 1")

    input_path = folder / "input.csv"
    if not input_path.is_file():
        raise BatchError(f"{folder}: no input.csv")
    with input_path.open(newline="", encoding="utf-8") as handle:
        reader = csv.DictReader(handle)
        columns = tuple(reader.fieldnames or ())
        rows = {row.get("hit_id", ""): dict(row) for row in reader}
    if "hit_id" not in columns or "batch_id" not in columns:
        raise BatchError(f"{input_path}: needs batch_id and hit_id columns")

    images = folder / "images"
    hits: list[Hit] = []
    seen: set[str] = set()
    for index, entry in enumerate(manifest.get("hits") or [], start=1):
        hit_id = str(entry.get("hit_id", ""))
        if not HIT_ID.match(hit_id) or not hit_id.startswith(batch_id + "-"):
            raise BatchError(f"{manifest_path}: hit_id {hit_id!r} is not '{batch_id}-h' + 4 digits")
        if hit_id in seen:
            raise BatchError(f"{manifest_path}: hit_id {hit_id} appears twice")
        seen.add(hit_id)
        units = [_unit(unit, kind, hit_id, images) for unit in sorted(entry.get("units") or [], key=_position)]
        if not units or [u.position for u in units] != list(range(1, len(units) + 1)) or len(units) > pairs_per_hit:
            raise BatchError(f"{hit_id}: units must have positions 1..n with 1 <= n <= pairs_per_hit={pairs_per_hit}")
        if hit_id not in rows:
            raise BatchError(f"{input_path}: no row for {hit_id}")
        row = rows[hit_id]
        for unit in units:
            if row.get(f"task_id_{unit.position}", unit.task_id) != unit.task_id:
                raise BatchError(f"{input_path}: {hit_id} task_id_{unit.position} differs from batch.json")
        authors = frozenset(
            str(u["author_worker_id"]).casefold() for u in entry.get("units") or [] if u.get("author_worker_id")
        )
        hits.append(Hit(hit_id=hit_id, index=index, units=tuple(units), inputs=row, authors=authors))
    if not hits:
        raise BatchError(f"{manifest_path}: the batch has no HITs")
    return Batch(
        folder=folder,
        batch_id=batch_id,
        kind=kind,
        created_at=parse_time(manifest.get("created_at")),
        assignments=assignments,
        pairs_per_hit=pairs_per_hit,
        reward_usd=reward_usd,
        settings=settings,
        manifest=manifest,
        input_columns=columns,
        hits=tuple(hits),
    )


def _position(unit: dict) -> int:
    return int(unit.get("position", 0))


def _unit(unit: dict, kind: str, hit_id: str, images: Path) -> Unit:
    """One manifest unit, its images checked on disk."""
    phases = ("before",) if kind == "verify" else ("before", "after")
    names = {phase: image_file_name(unit[phase]) for phase in phases}
    for name in names.values():
        if not (images / name).is_file():
            raise BatchError(f"{hit_id}: image {name} is missing from {images}")
    size = None
    if kind == "verify":
        width, height = (unit.get("image_size") or (0, 0))[:2]
        if not (isinstance(width, int) and isinstance(height, int) and width > 0 and height > 0):
            raise BatchError(f"{hit_id}: unit {unit.get('position')} has no image_size [width, height]")
        if not isinstance(unit.get("text"), str):
            raise BatchError(f"{hit_id}: unit {unit.get('position')} has no text to follow")
        size = (width, height)
    return Unit(
        position=int(unit["position"]),
        task_id=str(unit["task_id"]),
        gold=bool(unit.get("gold", False)),
        before=names["before"],
        after=names.get("after", ""),
        text=str(unit.get("text", "")),
        image_size=size,
    )
