"""Where generated images live: the workspace's ``images/`` folder, or a filesystem URI for it.

The database stores every image by its workspace path (``images/<run>/<shard>/<file>``), so run
ids, rows and every stage's reading stay the same wherever the files are. ``[storage] images``
in ``paragon.toml`` says where that ``images/`` folder is: "" (the default) for the folder in
the workspace, or an fsspec URI standing for it (``s3://bucket/prefix``, ``gs://bucket/prefix``,
``file:///mnt/shared/images``), so that ``images/g1/0000/x.jpg`` is the object
``s3://bucket/prefix/g1/0000/x.jpg``. Generation workers write there; HITs, the feature cache,
exports and reports read from there.

Paths come from the database, so :meth:`ImageStore.read` takes only a path under ``images/``
that names no parent folder: data cannot make it read anything else. Filesystem settings the
URI needs (an endpoint, a region, credentials where no role provides them) come from fsspec's
own configuration, e.g. the ``FSSPEC_S3_ENDPOINT_URL`` environment variable
(``forwarded_settings`` hands those variables to Ray workers).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import Any, Sequence

from paragon_data.workspace import Workspace, WorkspaceError, atomic_write_bytes

IMAGES_FOLDER = "images"
SETTINGS_PREFIX = "FSSPEC_"  # fsspec reads FSSPEC_<PROTOCOL>_<OPTION> variables as filesystem options


@dataclass(frozen=True)
class ImageStore:
    """The images of one workspace: under ``root / "images"``, or under ``uri`` when it is set.

    Small and picklable: generation hands it to worker processes and Ray tasks, which open the
    filesystem themselves.
    """

    root: Path  # the workspace folder
    uri: str = ""  # "" or the URI that stands for root / "images"

    def write(self, images: dict[str, bytes]) -> None:
        """Store each image of ``images`` (workspace path: bytes), each whole or not at all.

        A local file is written beside its place and renamed into it; an object store's puts
        (all in flight at once, so a scene's two images wait on the network once) make each
        object appear whole. Returns once all are stored.
        """
        keys = {path: _image_key(path) for path in images}
        if not self.uri:
            for path, data in images.items():
                atomic_write_bytes(self.root / IMAGES_FOLDER / keys[path], data)
            return
        fs, targets = self._filesystem(*keys.values())
        try:
            if _is_local(fs):
                for target, data in zip(targets, images.values()):
                    atomic_write_bytes(Path(target), data)
            else:
                fs.pipe(dict(zip(targets, images.values())))
        except Exception as failed:  # the filesystem's own errors (no bucket, no credentials, ...)
            where = ", ".join(self.location(path) for path in images)
            raise WorkspaceError(f"cannot write the images {where} ([storage] images): {failed!r}") from failed

    def read(self, path: str) -> bytes:
        """The bytes of the image at workspace path ``path``; a clear error if it is not there."""
        key = _image_key(path)
        if not self.uri:
            file = self._local_file(path, key)
            if not file.is_file():
                raise WorkspaceError(f"image {path} is in the database but not in the workspace {self.root}")
            return file.read_bytes()
        fs, (target,) = self._filesystem(key)
        try:
            return fs.cat_file(target)
        except FileNotFoundError as missing:
            raise WorkspaceError(
                f"image {path} is in the database but not at {self.location(path)} ([storage] images)"
            ) from missing
        except Exception as failed:
            where = self.location(path)
            raise WorkspaceError(f"cannot read the image {where} ([storage] images): {failed!r}") from failed

    def read_many(self, paths: Sequence[str]) -> list[bytes]:
        """The bytes of each image of ``paths``, in order: an object store fetches them concurrently
        (one request each, all in flight at once), which matters for the thousands a feature cache reads."""
        if not self.uri:
            return [self.read(path) for path in paths]
        fs, targets = self._filesystem(*(_image_key(path) for path in paths))
        try:
            found = fs.cat(targets, on_error="return")
        except Exception as failed:
            raise WorkspaceError(f"cannot read images from {self.uri} ([storage] images): {failed!r}") from failed
        for path, target in zip(paths, targets):
            if isinstance(found.get(target), BaseException) or target not in found:
                self.read(path)  # raises the error that names this image
        return [found[target] for target in targets]

    def location(self, path: str) -> str:
        """Where the image at workspace path ``path`` is, for messages: a file or a URI."""
        key = _image_key(path)
        return f"{self.uri.rstrip('/')}/{key}" if self.uri else str(self.root / IMAGES_FOLDER / key)

    def _local_file(self, path: str, key: str) -> Path:
        """The file of ``key`` in the workspace's images/ folder, refusing a link that leads out of it."""
        file = (self.root / IMAGES_FOLDER / key).resolve()
        if self.root.resolve() not in file.parents:
            raise WorkspaceError(f"image path {path!r} points outside the workspace {self.root}")
        return file

    def _filesystem(self, *keys: str) -> tuple[Any, list[str]]:
        """The URI's filesystem and each key's path on it."""
        import fsspec

        fs, root = fsspec.core.url_to_fs(self.uri)
        return fs, [f"{root.rstrip('/')}/{key}" for key in keys]


def image_store(workspace: Workspace) -> ImageStore:
    """The image store ``workspace``'s ``[storage] images`` names."""
    return ImageStore(root=workspace.root, uri=workspace.config.storage.images)


def forwarded_settings() -> dict[str, str]:
    """This process's fsspec settings from the environment (``FSSPEC_*``), for workers elsewhere."""
    return {name: value for name, value in os.environ.items() if name.startswith(SETTINGS_PREFIX)}


def _image_key(path: str) -> str:
    """``path`` below ``images/``; refuses a path outside it or one naming a parent folder."""
    parts = PurePosixPath(path).parts
    if len(parts) < 2 or parts[0] != IMAGES_FOLDER or any(p in ("..", ".", "") for p in parts) or "\\" in path:
        raise WorkspaceError(f"image path {path!r}: expected images/<run>/.../<file> inside the workspace")
    return "/".join(parts[1:])


def _is_local(fs: Any) -> bool:
    return "file" in ((fs.protocol,) if isinstance(fs.protocol, str) else fs.protocol)
