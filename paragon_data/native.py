"""Keeping native libraries' console output (PyBullet, its EGL plugin) off the user's terminal.

PyBullet prints from C on import and while rendering, bypassing ``sys.stdout``. The only way to
route it is at the file-descriptor level, which is what ``native_output_to`` does.
"""

from __future__ import annotations

import os
import sys
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator


@contextmanager
def native_output_to(path: Path | None) -> Iterator[None]:
    """Point file descriptors 1 and 2 at ``path`` (appending; None: discard) until the block ends.

    Child processes started inside the block keep that target for their whole life.
    """
    sys.stdout.flush()
    sys.stderr.flush()
    if path is None:
        target = os.open(os.devnull, os.O_WRONLY)
    else:
        path.parent.mkdir(parents=True, exist_ok=True)
        target = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
    saved = os.dup(1), os.dup(2)
    try:
        os.dup2(target, 1)
        os.dup2(target, 2)
        yield
    finally:
        os.dup2(saved[0], 1)
        os.dup2(saved[1], 2)
        for fd in (*saved, target):
            os.close(fd)
