"""Images and what is read off them: JPEG/PNG encoding and per-object boxes from segmentation."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import cv2
import numpy as np

IMAGE_FORMATS = ("jpg", "png")
JPEG_QUALITY = 95  # about 1.2 ms per 640x480 image; PNG (lossless) takes about 14 ms
PNG_COMPRESSION = 1


@dataclass(frozen=True)
class Box:
    """Axis-aligned pixel box of one object: ``x0 <= u < x1``, ``y0 <= v < y1``; ``pixels`` visible."""

    obj_index: int
    x0: int
    y0: int
    x1: int
    y1: int
    pixels: int


def boxes_from_segmentation(segmentation: np.ndarray, body_ids: Sequence[int]) -> list[Box]:
    """One box per object visible in ``segmentation`` (H, W); ``body_ids[i]`` is object i's body."""
    boxes = []
    for index, body in enumerate(body_ids):
        mask = segmentation == body  # (H, W)
        cols, rows = mask.any(axis=0), mask.any(axis=1)  # (W,), (H,)
        if not rows.any():
            continue
        x0, y0 = int(cols.argmax()), int(rows.argmax())
        x1, y1 = len(cols) - int(cols[::-1].argmax()), len(rows) - int(rows[::-1].argmax())
        boxes.append(Box(obj_index=index, x0=x0, y0=y0, x1=x1, y1=y1, pixels=int(mask.sum())))
    return boxes


def encode_image(image: np.ndarray, image_format: str) -> bytes:
    """JPEG or PNG bytes of an RGB ``(H, W, 3)`` or RGBA ``(H, W, 4)`` uint8 image (alpha dropped).

    A renderer's contiguous RGBA buffer converts in a third of the time of its strided RGB view.
    """
    params = (
        [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY]
        if image_format == "jpg"
        else [cv2.IMWRITE_PNG_COMPRESSION, PNG_COMPRESSION]
    )
    to_bgr = cv2.COLOR_RGBA2BGR if image.shape[-1] == 4 else cv2.COLOR_RGB2BGR
    ok, data = cv2.imencode(f".{image_format}", cv2.cvtColor(image, to_bgr), params)
    if not ok:
        raise RuntimeError(f"OpenCV could not encode the image as {image_format}")
    return data.tobytes()


def decode_image(data: bytes) -> np.ndarray:
    """RGB image ``(H, W, 3)`` uint8 from JPEG or PNG bytes."""
    bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if bgr is None:
        raise ValueError("not a readable image")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
