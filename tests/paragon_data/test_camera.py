"""The stored camera: PyBullet-compatible matrices and pixel <-> table-metre conversion."""

from __future__ import annotations

import numpy as np
import pybullet as p
import pytest

from paragon_data.camera import TABLE_TOP_Z, sample_camera


def test_matrices_equal_pybullets_own() -> None:
    camera = sample_camera(np.random.default_rng(3), 640, 480, jitter_m=0.02, jitter_deg=2.0)
    view = p.computeViewMatrix(camera.eye, camera.target, camera.up)
    projection = p.computeProjectionMatrixFOV(camera.fov_deg, camera.width / camera.height, camera.near, camera.far)
    np.testing.assert_allclose(camera.view_matrix(), view, atol=1e-6)
    np.testing.assert_allclose(camera.projection_matrix(), projection, atol=1e-6)


def test_pixel_to_table_inverts_project() -> None:
    camera = sample_camera(np.random.default_rng(4), 640, 480, jitter_m=0.02, jitter_deg=2.0)
    points = np.array([[0.0, 0.0, TABLE_TOP_Z], [-0.3, -0.2, TABLE_TOP_Z], [0.35, 0.25, TABLE_TOP_Z]])
    pixels = camera.project(points)
    assert ((pixels >= 0) & (pixels < [640, 480])).all(), "the workspace corners are in view"
    np.testing.assert_allclose(camera.pixel_to_table(pixels), points, atol=1e-9)


def test_table_right_is_image_right_and_far_is_up_the_image() -> None:
    camera = sample_camera(np.random.default_rng(5), 640, 480, jitter_m=0.0, jitter_deg=0.0)
    centre, right, far = camera.project(np.array([[0, 0, TABLE_TOP_Z], [0.1, 0, TABLE_TOP_Z], [0, 0.1, TABLE_TOP_Z]]))
    assert right[0] > centre[0] and abs(right[1] - centre[1]) < 1.0
    assert far[1] < centre[1]


def test_json_round_trip_keeps_the_camera() -> None:
    camera = sample_camera(np.random.default_rng(6), 320, 240, jitter_m=0.02, jitter_deg=2.0)
    from paragon_data.camera import Camera

    assert Camera.from_json(camera.to_json()) == camera


def test_a_disc_on_the_table_is_found_from_its_box() -> None:
    # A flat disc's box (its rim projected) back-projects to the disc: within 4 mm at the centre
    # of the view for radii up to 6 cm, and the estimate grows with the disc.
    camera = sample_camera(np.random.default_rng(6), 640, 480, jitter_m=0.02, jitter_deg=2.0)
    angle = np.linspace(0, 2 * np.pi, 721)
    boxes, truth = [], []
    for radius in (0.03, 0.06):
        rim = np.stack([radius * np.cos(angle), radius * np.sin(angle), np.full_like(angle, TABLE_TOP_Z)], axis=-1)
        uv = camera.project(rim)
        boxes.append([*uv.min(axis=0), *uv.max(axis=0)])
        truth.append(radius)
    centres, radii = camera.footprints_from_boxes(np.array(boxes))
    assert centres.shape == (2, 2) and radii.shape == (2,)
    assert np.linalg.norm(centres, axis=-1).max() < 0.004 and np.abs(radii - truth).max() < 0.004
    assert radii[1] > radii[0]


def test_matrices_and_axes_handed_out_cannot_change_the_camera() -> None:
    """The camera computes its matrices once; a caller changing what it got changes nothing."""
    camera = sample_camera(np.random.default_rng(3), 64, 48, 0.02, 2.0)
    view, projection = camera.view_matrix(), camera.projection_matrix()
    view[0], projection[0] = 99.0, 99.0
    assert camera.view_matrix()[0] != 99.0 and camera.projection_matrix()[0] != 99.0
    with pytest.raises(ValueError):
        camera.axes()[0][0] = 99.0
