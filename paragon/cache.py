"""The workspace feature cache: frozen encoders' outputs (and spaCy parses, and crops) computed once.

Layout under ``<workspace>/cache/``::

    index.json                      {namespace: {"encoder_id": ..., "shards": {shard: {...}}}}
    <namespace>/<shard>.npz         arrays: data (N_rows, ...), offsets (N+1,), keys (N,)
    <namespace>/<shard>.pkl         or a pickled {key: object} for non-array values (parses)

A *namespace* holds one encoder's outputs (``text``, ``vision``, ``parse``, ``crops`` ... as the
caller names it); a *shard* is one slice of the data (e.g. ``template-train``), so one run reads
one file. Entries are keyed by a content hash of the input (``content_key``), so an edited
instruction or image is a miss, not a stale hit. The namespace records the encoder id that made
it: asking with another id *invalidates* the namespace (its files are deleted) and recomputes,
so a cache never mixes two encoders' outputs.

Array values of one shard must share their trailing shape; they are stored concatenated along
the first axis (variable length: one row per token, per object) with offsets.
"""

from __future__ import annotations

import hashlib
import io
import json
import pickle
import re
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Iterator, Sequence

import numpy as np
import torch

from paragon_data.model_interface import Workspace, atomic_write_bytes, atomic_write_text, decode_image, image_store

if TYPE_CHECKING:
    from paragon.configuration_paragon import ParagonConfig
    from paragon.data import Example
    from paragon.encoders import TextEncoder, VisionEncoder

INDEX_NAME = "index.json"


def content_key(*parts: Any) -> str:
    """A hex digest of the inputs (strings, bytes, numbers, numpy arrays), order-sensitive."""
    h = hashlib.sha1()
    for part in parts:
        if isinstance(part, np.ndarray):
            h.update(str(part.dtype).encode() + str(part.shape).encode())
            h.update(np.ascontiguousarray(part).tobytes())
        elif isinstance(part, bytes):
            h.update(part)
        else:
            h.update(repr(part).encode("utf-8"))
        h.update(b"\x1f")
    return h.hexdigest()


def _slug(name: str) -> str:
    slug = re.sub(r"[^A-Za-z0-9_.-]+", "_", name).strip("._")
    if not slug:
        raise ValueError(f"cache name {name!r} has no usable characters")
    return slug


@dataclass
class CacheStats:
    """Counts of one cache object's lookups since it was made (or ``reset``)."""

    hits: int = 0
    misses: int = 0
    invalidated: int = 0

    def reset(self) -> None:
        self.hits = self.misses = self.invalidated = 0


class FeatureCache:
    """Cached encoder outputs of one workspace (``FeatureCache(workspace.root / 'cache')``)."""

    def __init__(self, root: Path) -> None:
        self.root = Path(root)
        self.stats = CacheStats()

    # index ---------------------------------------------------------------------------------
    def _index(self) -> dict[str, Any]:
        path = self.root / INDEX_NAME
        if not path.is_file():
            return {}
        try:
            return json.loads(path.read_text(encoding="utf-8"))
        except json.JSONDecodeError:
            return {}  # a damaged index loses the cache, never the run

    def _write_index(self, index: dict[str, Any]) -> None:
        atomic_write_text(self.root / INDEX_NAME, json.dumps(index, indent=1, sort_keys=True))

    def encoder_id(self, namespace: str) -> str | None:
        """The encoder id the namespace's entries were made with (None when empty)."""
        return self._index().get(_slug(namespace), {}).get("encoder_id")

    def _claim(self, namespace: str, encoder_id: str) -> Path:
        """The namespace's folder, emptied first when it holds another encoder's outputs."""
        ns = _slug(namespace)
        index = self._index()
        entry = index.get(ns)
        folder = self.root / ns
        if entry is None or entry.get("encoder_id") != encoder_id:
            if entry is not None:
                self.stats.invalidated += 1
            shutil.rmtree(folder, ignore_errors=True)
            index[ns] = {"encoder_id": encoder_id, "shards": {}}
            self._write_index(index)
        folder.mkdir(parents=True, exist_ok=True)
        return folder

    # shards --------------------------------------------------------------------------------
    def _read_shard(self, folder: Path, shard: str) -> dict[str, Any]:
        npz, pkl = folder / f"{_slug(shard)}.npz", folder / f"{_slug(shard)}.pkl"
        if npz.is_file():
            with np.load(npz, allow_pickle=False) as f:
                data, offsets, keys = f["data"], f["offsets"], f["keys"]
            return {str(k): data[offsets[i] : offsets[i + 1]] for i, k in enumerate(keys)}
        if pkl.is_file():
            with open(pkl, "rb") as handle:
                return pickle.load(handle)
        return {}

    def _write_shard(self, folder: Path, namespace: str, shard: str, entries: dict[str, Any]) -> None:
        name = _slug(shard)
        arrays = all(isinstance(v, np.ndarray) and v.ndim >= 1 for v in entries.values())
        trailing = {v.shape[1:] for v in entries.values()} if arrays else set()
        if arrays and len(trailing) <= 1 and len({v.dtype for v in entries.values()}) <= 1:
            keys = list(entries)
            lengths = np.array([len(entries[k]) for k in keys], dtype=np.int64)
            offsets = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
            data = np.concatenate([entries[k] for k in keys]) if keys else np.zeros((0,), np.float32)
            buffer = io.BytesIO()
            np.savez(buffer, data=data, offsets=offsets, keys=np.array(keys, dtype=str))
            atomic_write_bytes(folder / f"{name}.npz", buffer.getvalue())
            (folder / f"{name}.pkl").unlink(missing_ok=True)
        else:
            atomic_write_bytes(folder / f"{name}.pkl", pickle.dumps(entries, protocol=pickle.HIGHEST_PROTOCOL))
            (folder / f"{name}.npz").unlink(missing_ok=True)
        index = self._index()
        ns = index.setdefault(_slug(namespace), {"encoder_id": None, "shards": {}})
        ns["shards"][name] = {"entries": len(entries), "format": "npz" if arrays else "pickle"}
        self._write_index(index)

    # the one lookup --------------------------------------------------------------------------
    def fetch(
        self,
        namespace: str,
        encoder_id: str,
        shard: str,
        keys: Sequence[str],
        compute: Callable[[list[int]], Sequence[Any]],
    ) -> list[Any]:
        """The values for ``keys``, computing only the missing ones.

        Args:
            namespace: which encoder's outputs (``text``, ``vision``, ``parse``, ``crops`` ...).
            encoder_id: the encoder's identity; another id than the cached one invalidates.
            shard: which file of the namespace to keep them in (e.g. ``template-train``).
            keys: one content key per input (``content_key``).
            compute: given the positions (into ``keys``) of the misses, their values in order.
        """
        folder = self._claim(namespace, encoder_id)
        entries = self._read_shard(folder, shard)
        missing = [i for i, k in enumerate(keys) if k not in entries]
        missing_unique: dict[str, int] = {}
        for i in missing:
            missing_unique.setdefault(keys[i], i)
        self.stats.hits += len(keys) - len(missing)
        self.stats.misses += len(missing_unique)
        if missing_unique:
            positions = list(missing_unique.values())
            values = list(compute(positions))
            if len(values) != len(positions):
                raise ValueError(f"cache {namespace}: compute gave {len(values)} values for {len(positions)} inputs")
            for pos, value in zip(positions, values):
                entries[keys[pos]] = value
            self._write_shard(folder, namespace, shard, entries)
        return [entries[k] for k in keys]

    def clear(self, namespace: str | None = None) -> None:
        """Delete one namespace, or the whole cache."""
        if namespace is None:
            shutil.rmtree(self.root, ignore_errors=True)
            return
        index = self._index()
        index.pop(_slug(namespace), None)
        shutil.rmtree(self.root / _slug(namespace), ignore_errors=True)
        self._write_index(index)


# ----------------------------------------------------------------------------------------------
# Attaching the features an example needs


CROP_VERSION = "1"  # bump when the cropping itself changes
READ_CHUNK = 256  # images read at once for the crops (concurrently from an object store)


class Encoders:
    """The frozen encoders and spaCy pipeline a config names, built only when a cache misses.

    Building MiniLM or CLIP takes seconds; a run whose features are all cached never does.
    Pass already-built objects to share them between calls (e.g. a tiny CLIP in tests).
    """

    def __init__(
        self,
        config: "ParagonConfig",
        device: str = "cpu",
        text: "TextEncoder | None" = None,
        vision: "VisionEncoder | None" = None,
        nlp: Any = None,
    ) -> None:
        self.config, self.device = config, device
        self._text, self._vision, self._nlp = text, vision, nlp

    @property
    def text(self) -> "TextEncoder":
        if self._text is None:
            from paragon.encoders import make_text_encoder

            self._text = make_text_encoder(self.config, self.device)
        return self._text

    @property
    def vision(self) -> "VisionEncoder | None":
        if self._vision is None and self.config.vision_encoder != "crop_cnn":
            from paragon.encoders import make_vision_encoder

            self._vision = make_vision_encoder(self.config, self.device)
        return self._vision

    @property
    def nlp(self) -> Any:
        if self._nlp is None:
            from paragon.parsing import load_nlp

            self._nlp = load_nlp(self.config.spacy_model)
        return self._nlp

    def parser_id(self) -> str:
        """spaCy pipeline identity: its name and version (loading it only on a miss would hide a change)."""
        from importlib import metadata

        import spacy

        name = self.config.spacy_model
        try:
            version = metadata.version(name.replace("_", "-"))
        except metadata.PackageNotFoundError:
            version = "unknown"
        return f"spacy:{name}:{version}:{spacy.__version__}"

    def text_id(self) -> str:
        return self.text.encoder_id

    def vision_id(self) -> str | None:
        vision = self.vision
        return None if vision is None else vision.encoder_id

    def encoder_id(self) -> str:
        """One id for the whole feature pipeline, stored with runs and checkpoints."""
        parts = [self.parser_id(), self.text_id(), self.vision_id() or "crop_cnn (trained with the model)"]
        return " | ".join(parts)


def _family(encoder_id: str) -> str:
    return encoder_id.split(":", 1)[0]


def attach_features(
    examples: Sequence["Example"],
    workspace: Workspace,
    encoders: Encoders,
    shard: str,
    cache: FeatureCache | None = None,
) -> FeatureCache:
    """Fill ``parse``, ``word_emb`` and ``crops`` or ``obj_feat`` of ``examples`` from the cache.

    Misses are computed (spaCy, the text encoder, image crops, the frozen vision encoder) and
    stored in ``shard`` of each namespace. Returns the cache, whose ``stats`` tell what was hit.
    """
    from paragon.parsing import parse_many

    cache = cache or FeatureCache(workspace.root / "cache")
    config = encoders.config
    if not examples:
        return cache

    parser_id = encoders.parser_id()
    texts = [ex.text for ex in examples]
    parses = cache.fetch(
        "parse-spacy",
        parser_id,
        shard,
        [content_key(t) for t in texts],
        lambda missing: parse_many([texts[i] for i in missing], encoders.nlp),
    )
    parses = [parse.truncated(config.max_tokens) for parse in parses]  # the words the model reads
    for ex, parse in zip(examples, parses):
        ex.parse = parse

    # Knowing the text encoder's id means building it (the id fingerprints its weights): a
    # second or two, the price of never reading another encoder's vectors.
    text_id = encoders.text_id()
    text_keys = [content_key(p.text, p.tokens, p.offsets) for p in parses]
    words = cache.fetch(
        f"text-{_family(text_id)}",
        text_id,
        shard,
        text_keys,
        lambda missing: [v.numpy().astype(np.float16) for v in encoders.text.encode([parses[i] for i in missing])],
    )
    for ex, emb in zip(examples, words):
        ex.word_emb = emb  # float16: half the memory; collate makes float32

    crops = _crops(examples, workspace, config, cache, shard)
    vision = encoders.vision
    if vision is None:
        for ex, c in zip(examples, crops):
            ex.crops, ex.obj_feat = c, None
        return cache
    feats = cache.fetch(
        f"vision-{_family(vision.encoder_id)}",
        vision.encoder_id,
        shard,
        [content_key(c) for c in crops],
        lambda missing: _encode_crops(vision, [crops[i] for i in missing]),
    )
    for ex, f in zip(examples, feats):
        ex.obj_feat, ex.crops = f, None
    return cache


def _encode_crops(vision: "VisionEncoder", crops: list[np.ndarray]) -> list[np.ndarray]:
    counts = [len(c) for c in crops]
    pixels = torch.from_numpy(np.concatenate(crops)).float().div_(255.0)
    feats = vision.encode(pixels).numpy().astype(np.float16)
    return list(np.split(feats, np.cumsum(counts)[:-1]))


def _read_images(store: Any, paths: list[str]) -> Iterator[tuple[str, bytes]]:
    """Each image of ``paths`` with its bytes, read ``READ_CHUNK`` at a time (concurrently from an
    object store; a chunk's bytes are all that is held at once)."""
    for start in range(0, len(paths), READ_CHUNK):
        chunk = paths[start : start + READ_CHUNK]
        yield from zip(chunk, store.read_many(chunk))


def _crops(
    examples: Sequence["Example"], workspace: Workspace, config: "ParagonConfig", cache: FeatureCache, shard: str
) -> list[np.ndarray]:
    """Per example, uint8 crops ``(O, 3, S, S)`` of the before image, one per object."""
    from paragon.encoders import crop_boxes

    size, pad = config.crop_size, config.crop_padding
    store = image_store(workspace)
    paths = list(dict.fromkeys(ex.task.image_path for ex in examples))
    digests = {path: hashlib.sha1(data).hexdigest() for path, data in _read_images(store, paths)}
    keys = [content_key(digests[ex.task.image_path], ex.task.boxes) for ex in examples]

    def compute(missing: list[int]) -> list[np.ndarray]:
        tasks = [examples[i].task for i in missing]
        out = []
        for task, (_, data) in zip(tasks, _read_images(store, [task.image_path for task in tasks])):
            pixels = crop_boxes(decode_image(data), task.boxes, pad=pad, size=size)
            out.append((pixels * 255.0).round().to(torch.uint8).numpy())
        return out

    return cache.fetch(f"crops-{size}px-pad{pad}", f"crops:v{CROP_VERSION}", shard, keys, compute)
