"""worldmirror_blender.camera_math without Blender: K <-> Blender camera settings, c2w axes."""

import numpy as np
import pytest

from camera_cases import CAMERA_CASES as CASES
from worldmirror_blender.camera_math import (CV_TO_BLENDER, K_from_camera_settings, blender_from_cv,
                                             camera_settings_from_K, cv_from_blender)


def pinhole(fx, fy, cx, cy):
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def K_of(settings, width, height, fit=None):
    fields = ("lens", "sensor_width", "sensor_height", "sensor_fit", "shift_x", "shift_y")
    values = {field: settings[field] for field in fields}
    if fit:
        values["sensor_fit"] = fit
    return K_from_camera_settings(**values, width=width, height=height,
                                  pixel_aspect_x=settings["pixel_aspect_x"],
                                  pixel_aspect_y=settings["pixel_aspect_y"])


@pytest.mark.parametrize("case", CASES)
def test_K_round_trip(case):
    width, height, *intrinsics = CASES[case]
    K = pinhole(*intrinsics)
    settings = camera_settings_from_K(K, width, height)
    assert settings["sensor_fit"] == "AUTO" and settings["sensor_width"] == 36.0
    assert min(settings["pixel_aspect_x"], settings["pixel_aspect_y"]) == 1.0
    np.testing.assert_allclose(K_of(settings, width, height), K, rtol=0, atol=1e-9)


@pytest.mark.parametrize("case", CASES)
def test_vertical_fit_keeps_the_focal_lengths(case):
    width, height, *intrinsics = CASES[case]
    K = pinhole(*intrinsics)
    vertical = K_of(camera_settings_from_K(K, width, height), width, height, fit="VERTICAL")
    np.testing.assert_allclose(np.diag(vertical), np.diag(K), rtol=1e-12)


def test_centred_square_pixels_give_plain_settings():
    settings = camera_settings_from_K(pinhole(431.7, 431.7, 259.0, 196.0), 518, 392, 24.0)
    assert settings["shift_x"] == settings["shift_y"] == 0.0
    assert settings["pixel_aspect_x"] == settings["pixel_aspect_y"] == 1.0
    assert settings["lens"] == pytest.approx(431.7 * 24.0 / 518)
    assert settings["sensor_height"] == pytest.approx(24.0 * 392 / 518)


def test_auto_fit_uses_sensor_width_for_the_height_of_a_portrait():
    K = K_from_camera_settings(50.0, 36.0, 24.0, "AUTO", 0.0, 0.0, 300, 600)
    assert K[1, 1] == pytest.approx(50.0 * 600 / 36.0)
    K = K_from_camera_settings(50.0, 36.0, 24.0, "VERTICAL", 0.0, 0.0, 300, 600)
    assert K[1, 1] == pytest.approx(50.0 * 600 / 24.0)
    K = K_from_camera_settings(50.0, 36.0, 24.0, "HORIZONTAL", 0.1, 0.0, 300, 600)
    assert K[0, 0] == pytest.approx(50.0 * 300 / 36.0) and K[0, 2] == pytest.approx(150 - 30)


@pytest.mark.parametrize("K, match", [
    (np.array([[400.0, 1.0, 200.0], [0.0, 400.0, 150.0], [0.0, 0.0, 1.0]]), "pinhole"),
    (np.eye(4), "pinhole"),
    (np.diag([400.0, -400.0, 1.0]), "positive"),
])
def test_non_pinhole_K_is_refused(K, match):
    with pytest.raises(ValueError, match=match):
        camera_settings_from_K(K, 400, 300)


def test_unknown_sensor_fit_is_refused():
    with pytest.raises(ValueError, match="sensor_fit"):
        K_from_camera_settings(50.0, 36.0, 24.0, "DIAGONAL", 0.0, 0.0, 300, 600)


def random_c2w(rng, count):
    q = rng.normal(size=(count, 4))
    w, x, y, z = (q / np.linalg.norm(q, axis=1, keepdims=True)).T
    c2w = np.tile(np.eye(4), (count, 1, 1))
    c2w[:, :3, :3] = np.stack([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]]).transpose(2, 0, 1)
    c2w[:, :3, 3] = rng.normal(size=(count, 3)) * 5
    return c2w


def test_c2w_round_trip_single_and_batched():
    c2w = random_c2w(np.random.default_rng(0), 5)
    np.testing.assert_allclose(cv_from_blender(blender_from_cv(c2w)), c2w, atol=1e-15)
    np.testing.assert_allclose(blender_from_cv(c2w[0]), c2w[0] @ CV_TO_BLENDER)


def test_blender_camera_looks_down_minus_z_with_y_up():
    c2w_cv = np.eye(4)  # OpenCV camera at the origin: looks along +z, image y down
    c2w_blender = blender_from_cv(c2w_cv)
    np.testing.assert_array_equal(c2w_blender[:3, 2], [0, 0, -1])  # z = -z_cv: it looks down -z
    np.testing.assert_array_equal(c2w_blender[:3, 1], [0, -1, 0])  # Blender's y = -y_cv (up)
