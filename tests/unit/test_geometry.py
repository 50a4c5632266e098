"""Camera maths of the reconstruction layer: frame mapping with known answers, the exact pixel map
of every preprocessing mode, and the one conversion to the engine's pixel convention."""

import numpy as np
import pytest
import torch

from wm_core.geometry import (K_from_model, K_to_model, Similarity, fit_similarity, project, quat_wxyz_to_rotmat,
                              rotmat_to_quat_wxyz)
from wm_core.heads.gaussian_head import unproject_depth
from wm_core.preprocess import MODES, processed_size, resample_image, view_transform

rng = np.random.default_rng(7)


def random_rotation():
    return quat_wxyz_to_rotmat(rng.normal(size=4))


def cameras(centres, rotations=None):
    c2w = np.tile(np.eye(4), (len(centres), 1, 1))
    c2w[:, :3, 3] = centres
    c2w[:, :3, :3] = rotations if rotations is not None else [random_rotation() for _ in centres]
    return c2w


KNOWN = Similarity(scale=2.7, R=quat_wxyz_to_rotmat(np.array([0.3, -0.5, 0.2, 0.8])), t=np.array([4.0, -1.0, 2.5]))
INVERSE = Similarity(1 / KNOWN.scale, KNOWN.R.T, -KNOWN.R.T @ KNOWN.t / KNOWN.scale)

SCENES = {
    "general": cameras(rng.normal(0, 3, (6, 3))),
    "two views": cameras(rng.normal(0, 3, (2, 3))),
    "straight dolly": cameras(np.outer(np.linspace(0, 5, 5), [0.2, 0.1, 1.0]), [np.eye(3)] * 5),
}


@pytest.mark.parametrize("name", sorted(SCENES))
def test_similarity_fit_recovers_the_prior_frame(name):
    prior = SCENES[name]
    predicted = INVERSE.cameras(prior)  # what a perfect model would return in its own frame
    sim = fit_similarity(predicted, prior)
    assert sim.method == "rotations+centres"
    np.testing.assert_allclose(sim.cameras(predicted), prior, atol=1e-6)
    points_prior = rng.normal(0, 2, (100, 3))
    np.testing.assert_allclose(sim.points(INVERSE.points(points_prior)), points_prior, atol=1e-6)
    normals = rng.normal(size=(10, 3))
    np.testing.assert_allclose(sim.directions(INVERSE.directions(normals)), normals, atol=1e-6)
    assert sim.rotation_residual_deg < 1e-4 and sim.centre_residual < 1e-6


def test_a_given_scale_survives_centres_that_barely_move_against_their_noise():
    """Windows of a slow shot share frames whose centres move less than their noise: the
    least-squares scale of those centres falls towards 0, a scale measured otherwise (the windows'
    depths) is kept and the rotation and centres still land."""
    prior = cameras(np.outer(np.linspace(0, 0.01, 8), [1.0, 0.2, 0.3]))  # 1 cm of a walk
    predicted = INVERSE.cameras(prior)
    predicted[:, :3, 3] += np.random.default_rng(3).normal(0, 0.01 / KNOWN.scale, (8, 3))  # noise as large as the motion
    assert fit_similarity(predicted, prior).scale < 0.5 * KNOWN.scale
    sim = fit_similarity(predicted, prior, scale=KNOWN.scale)
    assert sim.scale == KNOWN.scale and sim.method == "rotations, given scale"
    np.testing.assert_allclose(sim.R, KNOWN.R, atol=1e-9)
    np.testing.assert_allclose(sim.cameras(predicted)[:, :3, 3].mean(axis=0), prior[:, :3, 3].mean(axis=0), atol=1e-9)


@pytest.mark.parametrize("name,prior", [
    ("one view", cameras(np.array([[1.0, 2.0, 3.0]]))),
    ("nodal pan", cameras(np.tile([[0.5, 1.5, -2.0]], (5, 1)))),
])
def test_degenerate_centres_fall_back_explicitly(name, prior):
    predicted = INVERSE.cameras(prior)
    sim = fit_similarity(predicted, prior)
    assert "scale from default 1" in sim.method
    np.testing.assert_allclose(sim.cameras(predicted)[:, :3, :3], prior[:, :3, :3], atol=1e-9)  # rotations exact
    np.testing.assert_allclose(sim.cameras(predicted)[:, :3, 3], prior[:, :3, 3], atol=1e-6)  # centres land too
    with_depth = fit_similarity(predicted, prior, fallback_scale=KNOWN.scale)  # e.g. from a depth prior
    assert "scale from depth prior" in with_depth.method
    points_prior = prior[0, :3, 3] + rng.normal(0, 2, (50, 3))
    np.testing.assert_allclose(with_depth.points(INVERSE.points(points_prior)), points_prior, atol=1e-6)


def test_gaussian_orientations_follow_the_frame():
    q = rng.normal(size=(20, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    mapped = KNOWN.quaternions(q)
    np.testing.assert_allclose(quat_wxyz_to_rotmat(mapped), KNOWN.R @ quat_wxyz_to_rotmat(q), atol=1e-9)
    np.testing.assert_allclose(quat_wxyz_to_rotmat(rotmat_to_quat_wxyz(quat_wxyz_to_rotmat(q))), quat_wxyz_to_rotmat(q), atol=1e-12)


SIZES = [(640, 480), (480, 640), (517, 389), (1001, 333), (300, 1000)]


@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("size", SIZES)
def test_projection_through_original_and_processed_K_agree(mode, size):
    w, h = size
    K = np.array([[0.9 * w, 0, 0.52 * w], [0, 0.95 * w, 0.47 * h], [0, 0, 1]])
    c2w = cameras(np.zeros((1, 3)), [random_rotation()])[0]
    tf = view_transform(w, h, processed_size([size], mode), mode)
    pts = c2w[:3, :3] @ np.stack([rng.uniform(-1, 1, 200), rng.uniform(-1, 1, 200), rng.uniform(2, 6, 200)]) + c2w[:3, 3:4]
    xy_original, _ = project(pts.T, K, c2w)
    xy_processed, _ = project(pts.T, tf.K_to_processed(K), c2w)
    np.testing.assert_allclose(tf.to_processed(xy_original), xy_processed, atol=1e-4)
    np.testing.assert_allclose(tf.K_to_original(tf.K_to_processed(K)), K, atol=1e-9)
    W, H = tf.processed_size
    assert W % 14 == 0 and H % 14 == 0


@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("size", [(640, 480), (480, 640), (517, 389)])
def test_resampled_pixels_follow_the_transform(mode, size):
    """A soft blob at a known sub-pixel spot lands where the transform says (pixel-centre convention)."""
    w, h = size
    centre = np.array([0.37 * w + 0.3, 0.55 * h - 0.2])
    ys, xs = np.mgrid[0:h, 0:w] + 0.5
    blob = np.exp(-((xs - centre[0]) ** 2 + (ys - centre[1]) ** 2) / (2 * 12.0 ** 2)).astype(np.float32)
    image = np.repeat(1.0 - blob[..., None], 3, axis=2)  # dark blob on white, so white padding adds nothing
    tf = view_transform(w, h, processed_size([size], mode), mode)
    out = 1.0 - resample_image(image, tf)[..., 0]
    py, px = np.mgrid[0:out.shape[0], 0:out.shape[1]] + 0.5
    found = np.array([(px * out).sum(), (py * out).sum()]) / out.sum()
    np.testing.assert_allclose(found, tf.to_processed(centre), atol=0.05)


def test_mixed_sizes_share_one_processed_size():
    sizes = [(640, 480), (640, 480), (480, 640), (1280, 720)]
    for mode in MODES:
        size = processed_size(sizes, mode)
        assert size == processed_size([(640, 480)], mode)  # the most common size decides
        for w, h in sizes:
            tf = view_transform(w, h, size, mode)
            x0, y0, x1, y1 = tf.crop_box
            if mode == "crop":  # covers the frame: the crop box lies inside the image
                assert -1e-9 <= x0 and -1e-9 <= y0 and x1 <= w + 1e-9 and y1 <= h + 1e-9
            if mode == "pad":  # fits inside: the whole image is visible
                assert x0 <= 1e-9 and y0 <= 1e-9 and x1 >= w - 1e-9 and y1 >= h - 1e-9
            assert abs(tf.sx - tf.sy) / tf.sx < 0.02 or mode == "resize"


def test_engine_pixel_convention_is_converted_once():
    """The engine unprojects integer pixels with K_model; that is the pixel-centre ray with K."""
    K = np.array([[300.0, 0, 210.0], [0, 310.0, 140.0], [0, 0, 1]])
    depth = torch.rand(28, 42, dtype=torch.float64) + 1
    c2w = torch.eye(4, dtype=torch.float64)
    engine = unproject_depth(depth, c2w, torch.from_numpy(K_to_model(K))).numpy()
    v, u = np.mgrid[0:28, 0:42] + 0.5
    rays = np.linalg.inv(K) @ np.stack([u.ravel(), v.ravel(), np.ones(u.size)])
    expected = (rays * depth.numpy().ravel()).T.reshape(28, 42, 3)
    np.testing.assert_allclose(engine, expected, atol=1e-9)
    np.testing.assert_allclose(K_from_model(K_to_model(K)), K)
