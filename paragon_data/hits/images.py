"""The batch's images: each task's before and after image with the moved object outlined."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from paragon_data.hits.records import HitsError
from paragon_data.storage import image_store
from paragon_data.workspace import Workspace

_OUTLINE_BGR = (0, 212, 255)  # yellow
_OUTLINE_DARK = (20, 20, 20)


# --- images ------------------------------------------------------------------------------------


def outline_target(image: np.ndarray, box: tuple[int, int, int, int] | None, point: tuple[float, float]) -> np.ndarray:
    """A copy of ``image`` with a yellow, dark-edged rectangle around ``box`` (x1, y1 exclusive).

    Where the object is hidden (no box) a circle marks its projected position ``point``.
    """
    out = image.copy()
    h, w = out.shape[:2]
    thickness = max(2, round(min(w, h) / 160))
    pad = thickness + 1
    if box is not None:
        x0, y0, x1, y1 = box
        p0 = (max(0, x0 - pad), max(0, y0 - pad))
        p1 = (min(w - 1, x1 - 1 + pad), min(h - 1, y1 - 1 + pad))
        cv2.rectangle(out, p0, p1, _OUTLINE_DARK, thickness + 2, cv2.LINE_AA)
        cv2.rectangle(out, p0, p1, _OUTLINE_BGR, thickness, cv2.LINE_AA)
    else:
        centre = (int(round(min(max(point[0], 0), w - 1))), int(round(min(max(point[1], 0), h - 1))))
        radius = max(6, round(min(w, h) * 0.06))
        cv2.circle(out, centre, radius, _OUTLINE_DARK, thickness + 2, cv2.LINE_AA)
        cv2.circle(out, centre, radius, _OUTLINE_BGR, thickness, cv2.LINE_AA)
    return out


def write_outlined(
    ws: Workspace, source: str, box: tuple[int, int, int, int] | None, point: tuple[float, float], dest: Path
) -> None:
    image = cv2.imdecode(np.frombuffer(image_store(ws).read(source), np.uint8), cv2.IMREAD_COLOR)
    if image is None:
        raise HitsError(f"cannot decode the image {source} of the workspace {ws.root}")
    ext = dest.suffix.lower()
    params = [cv2.IMWRITE_JPEG_QUALITY, 95] if ext in (".jpg", ".jpeg") else []
    ok, data = cv2.imencode(ext, outline_target(image, box, point), params)
    if not ok:
        raise HitsError(f"cannot encode {dest.name}")
    dest.write_bytes(data.tobytes())
