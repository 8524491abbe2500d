"""Image encoding: a renderer's RGBA buffer encodes as its RGB channels do."""

from __future__ import annotations

import numpy as np
import pytest

from paragon_data.render import decode_image, encode_image


@pytest.mark.parametrize("image_format", ["jpg", "png"])
def test_an_rgba_buffer_encodes_to_the_bytes_of_its_rgb_channels(image_format: str) -> None:
    rgba = np.random.default_rng(0).integers(0, 256, size=(48, 64, 4), dtype=np.uint8)
    rgba[..., 3] = 255
    data = encode_image(rgba, image_format)
    assert data == encode_image(np.ascontiguousarray(rgba[..., :3]), image_format)
    if image_format == "png":  # lossless: the colours come back
        np.testing.assert_array_equal(decode_image(data), rgba[..., :3])
