"""The add-on's floor fit (worldmirror_blender/build/floor.py, numpy only): RANSAC plane and levelling."""

import numpy as np
import pytest

from worldmirror_blender.build.floor import dominant_plane, levelling, rotation


def tilted_floor(n=5000, outliers=500, seed=1):
    """Points on a tilted, shifted plane (2 mm noise) plus scattered outliers above it; its rotation and shift."""
    rng = np.random.default_rng(seed)
    plane = np.stack([rng.uniform(-2, 2, n), rng.uniform(-2, 2, n), rng.normal(0, 0.002, n)], 1)
    clutter = rng.uniform([-2, -2, 0.2], [2, 2, 2], (outliers, 3))
    turn, shift = rotation(0.4, (1.0, 0.0, 0.0)) @ rotation(0.3, (0.0, 0.0, 1.0)), np.array([0.3, -0.2, 1.5])
    return np.concatenate([plane, clutter]) @ turn.T + shift, turn, shift


def test_the_dominant_plane_is_the_floor_not_the_clutter():
    points, turn, shift = tilted_floor()
    normal, offset = dominant_plane(points)
    assert abs(abs(normal @ turn[:, 2]) - 1) < 1e-3
    assert abs(normal @ shift - offset) < 0.01


@pytest.mark.parametrize("seed", range(8))
def test_the_plane_is_fitted_to_its_inliers_not_to_three_of_them(seed):
    """A plane through the best 3 points may tilt by up to the inlier threshold (1 % of the extent)
    over the floor: levelled that way, the add-on test's floor sat 0.022 median off z = 0. Fitted to
    its inliers, the normal is within the noise's reach."""
    points, turn, _ = tilted_floor(n=20000, outliers=2000, seed=seed)
    normal, _ = dominant_plane(points, seed=seed)
    assert np.degrees(np.arccos(min(1.0, abs(normal @ turn[:, 2])))) < 0.01


def test_levelling_puts_the_floor_on_z0_with_the_cameras_above():
    points, turn, shift = tilted_floor()
    cameras = (np.array([[0.0, 0.0, 1.0], [1.0, 0.5, 1.2]]) @ turn.T + shift)
    for side in (cameras, 2 * shift - cameras):  # cameras on either side of the plane
        transform = levelling(points, side)
        floor = points[:5000] @ transform[:3, :3].T + transform[:3, 3]
        assert np.median(np.abs(floor[:, 2])) < 0.02  # RANSAC without refinement: within its 1 % threshold
        assert np.allclose(transform[:3, :3] @ transform[:3, :3].T, np.eye(3))
        assert ((side @ transform[:3, :3].T + transform[:3, 3])[:, 2] > 0).all()


def test_a_level_floor_is_left_level():
    points, _, _ = tilted_floor()
    flat = points - points.mean(0)
    flat = np.column_stack([flat[:, :2], np.zeros(len(flat))])
    transform = levelling(flat, np.array([[0.0, 0.0, 1.0]]))
    assert np.allclose(transform, np.eye(4), atol=1e-6)


def test_rotation_is_right_handed():
    assert np.allclose(rotation(np.pi / 2, (0.0, 0.0, 1.0)) @ [1.0, 0.0, 0.0], [0.0, 1.0, 0.0])


@pytest.mark.parametrize("points, message", [
    (np.ones((100, 3)), "span no plane"),
    (np.outer(np.arange(100), [1.0, 2.0, 3.0]), "span no plane"),
    (np.repeat([[0.0, 0, 0], [1, 1, 1]], [1, 99], 0), "span no plane"),
    (np.zeros((2, 3)), "span no plane"),
    (np.where(np.arange(100)[:, None] % 7 == 0, np.nan, np.random.default_rng(0).normal(size=(100, 3))),
     "15 of the 100 points are not finite"),
])
def test_degenerate_points_are_refused(points, message):
    with pytest.raises(ValueError, match=message):
        dominant_plane(points)
    with pytest.raises(ValueError, match=message):
        levelling(points, np.zeros((0, 3)))
