"""Overlapping windows for inputs longer than one forward pass (wm_core.reconstruction.windows), with the
tiny golden model: the window layout, one pass per window, every view's outputs from one window and
chained into one frame, and the same result as one pass when the window holds every view."""

import numpy as np
import pytest

import wm_core
from wm_core import ReconstructionError, reconstruct
from wm_core.geometry import rotation_angle_deg
from wm_core.reconstruction.select import FilterOptions
from wm_core.reconstruction.windows import window_starts

rng = np.random.default_rng(11)
IMAGES = [rng.uniform(0, 1, (84, 112, 3)).astype(np.float32) for _ in range(7)]
PER_PIXEL = dict(filters=FilterOptions(0.0, False), voxel_size=0)


@pytest.fixture(scope="module")
def model(tiny_model_dir):
    return wm_core.load_pretrained(tiny_model_dir)


@pytest.mark.parametrize("views, window, overlap", [(7, 4, 2), (300, 32, 8), (10, 5, 4), (4, 4, 2), (33, 32, 8)])
def test_windows_cover_every_view_and_overlap(views, window, overlap):
    starts = window_starts(views, window, overlap)
    spans = [(a, min(a + window, views)) for a in starts]
    assert spans[0][0] == 0 and spans[-1][1] == views and all(b - a == min(window, views) for a, b in spans)
    assert all(b0 - a1 >= overlap for (_, b0), (a1, _) in zip(spans, spans[1:]))  # shared views
    assert len(starts) == max(1, -(-(views - overlap) // (window - overlap)))  # linear in the views


def test_windowed_run_chains_every_window_into_one_frame(model):
    stages = []
    r = reconstruct(IMAGES, model=model, window=4, window_overlap=2, progress=lambda s, f: stages.append((s, f)),
                    **PER_PIXEL)
    windows = r.info["windows"]
    assert [w["views"] for w in windows] == [[0, 4], [2, 6], [3, 7]]
    assert all(w["seconds"] > 0 for w in windows)  # each forward pass's wall time
    starts = {round(f, 6) for s, f in stages if s == "encoding"}
    assert {0.0, round(1 / 3, 6), round(2 / 3, 6)} <= starts  # one forward pass per window, in turn
    fractions = [f for s, f in stages if s == "heads"]
    assert fractions == sorted(fractions) and max(fractions) > 2 / 3  # progress runs once over all windows
    np.testing.assert_allclose(r.c2w[0], np.eye(4), atol=1e-9)
    assert r.depth.shape[0] == len(IMAGES) and r.mask.any(axis=(1, 2)).all()  # every view has outputs
    assert len(r.gaussian_means) == r.mask.sum()
    R = r.c2w[:, :3, :3]
    np.testing.assert_allclose(np.einsum("sji,sjk->sik", R, R), np.tile(np.eye(3), (len(IMAGES), 1, 1)), atol=1e-9)
    assert windows[0]["scale"] == 1.0 and all(w["scale"] > 0 for w in windows)


def test_a_window_holding_every_view_is_one_pass(model):
    one = reconstruct(IMAGES[:4], model=model, **PER_PIXEL)
    same = reconstruct(IMAGES[:4], model=model, window=4, window_overlap=2, **PER_PIXEL)
    assert "windows" not in same.info
    np.testing.assert_array_equal(one.c2w, same.c2w)
    np.testing.assert_array_equal(one.points, same.points)


def test_the_first_window_is_the_frame_and_later_windows_keep_their_own_geometry(model):
    """Views 0..3 come from the first window exactly; a later window's own views keep their shape:
    its depths are its pass's depths times the chaining scale."""
    full = reconstruct(IMAGES[:4], model=model, **PER_PIXEL)
    windowed = reconstruct(IMAGES, model=model, window=4, window_overlap=2, **PER_PIXEL)
    np.testing.assert_allclose(windowed.c2w[:4], full.c2w, atol=1e-9)
    np.testing.assert_allclose(windowed.depth[:4], full.depth, rtol=1e-6)
    middle = reconstruct(IMAGES[2:6], model=model, **PER_PIXEL)  # the second window (it owns views 4, 5) alone
    scale = windowed.info["windows"][1]["scale"]
    np.testing.assert_allclose(windowed.depth[4:6], middle.depth[2:4] * scale, rtol=1e-5)
    relative = np.linalg.inv(windowed.c2w[4]) @ windowed.c2w[5]  # the window's own relative pose
    own = np.linalg.inv(middle.c2w[2]) @ middle.c2w[3]
    assert rotation_angle_deg(relative[:3, :3] @ own[:3, :3].T) < 1e-4
    np.testing.assert_allclose(relative[:3, 3], own[:3, 3] * scale, atol=1e-6)


def test_window_options_are_checked_before_the_model_loads():
    with pytest.raises(ReconstructionError, match="window overlap must be at least 2 views"):
        reconstruct(IMAGES, model="/no/such/model", window=4, window_overlap=4)
    with pytest.raises(ReconstructionError, match="window must be a whole number of views between 3"):
        reconstruct(IMAGES, model="/no/such/model", window=100, max_views=64)
    with pytest.raises(ReconstructionError, match="7 views exceed the maximum of 4"):
        reconstruct(IMAGES, model="/no/such/model", max_views=4)
