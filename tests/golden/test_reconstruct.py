"""wm_core.reconstruct end to end with the tiny golden model: frames, priors, filters, result files."""

import subprocess
import sys

import numpy as np
import pytest

from paths import REPO
import wm_core
from wm_core.reconstruction.select import FilterOptions
from wm_core.geometry import Similarity, quat_wxyz_to_rotmat
from wm_core import ReconstructionError, reconstruct
from wm_core.reconstruction import Reconstruction

rng = np.random.default_rng(3)
IMAGES = [rng.uniform(0, 1, (112, 140, 3)).astype(np.float32) for _ in range(3)]
K = np.array([[120.0, 0, 71.0], [0, 118.0, 55.0], [0, 0, 1]])


def poses(n=3):
    c2w = np.tile(np.eye(4), (n, 1, 1))
    for i in range(n):
        c2w[i, :3, :3] = quat_wxyz_to_rotmat(np.array([1.0, 0.05 * i, -0.1 * i, 0.02]))
        c2w[i, :3, 3] = [0.4 * i, 0.1 * i, -0.2 * i]
    return c2w


@pytest.fixture(scope="module")
def model(tiny_model_dir):
    return wm_core.load_pretrained(tiny_model_dir)


def test_without_priors_the_first_camera_is_the_origin(model):
    stages = []
    r = reconstruct(IMAGES, model=model, progress=lambda s, f: stages.append((s, f)))
    assert r.frame == "first_camera" and r.info["priors_used"] == {"poses": False, "intrinsics": False, "depth": False}
    np.testing.assert_allclose(r.c2w[0], np.eye(4), atol=1e-9)
    assert r.processed_size == (518, 420) and r.depth.shape == (3, 420, 518)
    assert [s for s, _ in stages if s not in ("loading",)][:2] == ["encoding", "heads"]
    assert {"loading", "encoding", "heads", "merging"} <= {s for s, _ in stages}
    np.testing.assert_allclose(np.linalg.norm(r.normals_world[r.mask], axis=-1), 1, atol=1e-5)
    assert np.all(r.gaussian_opacities >= 0) and np.all(r.gaussian_opacities <= 1)
    np.testing.assert_allclose(np.linalg.norm(r.gaussian_quats, axis=1), 1, atol=1e-5)
    # K in original pixels maps exactly to the processed grid.
    for k, kp, tf in zip(r.K, r.K_processed, r.transforms):
        np.testing.assert_allclose(np.diag([tf[0], tf[1], 1.0]) @ k + [[0, 0, tf[2]], [0, 0, tf[3]], [0, 0, 0]], kp)


def test_one_image_is_a_valid_input(model):
    r = reconstruct(IMAGES[:1], model=model)
    assert len(r.names) == 1 and r.mask.any() and len(r.gaussian_means) > 0
    np.testing.assert_allclose(r.c2w[0], np.eye(4), atol=1e-9)


def test_results_land_in_the_callers_frame(model):
    """Priors moved by a known similarity give the same model input, so every output must move by it."""
    world = Similarity(3.0, quat_wxyz_to_rotmat(np.array([0.9, 0.1, -0.3, 0.2])), np.array([5.0, -2.0, 1.0]))
    per_pixel = dict(filters=FilterOptions(0.0, False), voxel_size=0)  # same Gaussians in the same order
    a = reconstruct(IMAGES, model=model, poses=poses(), **per_pixel)
    b = reconstruct(IMAGES, model=model, poses=world.cameras(poses()), **per_pixel)
    assert a.frame == b.frame == "prior" and a.info["alignment"]["method"].startswith("rotations+centre")
    extent = np.abs(b.points[b.mask]).max()
    np.testing.assert_allclose(b.c2w, world.cameras(a.c2w), atol=1e-4 * extent)
    np.testing.assert_allclose(b.points, world.points(a.points), atol=1e-4 * extent)
    np.testing.assert_allclose(b.gaussian_means, world.points(a.gaussian_means), atol=1e-4 * extent)
    np.testing.assert_allclose(b.gaussian_scales, 3.0 * a.gaussian_scales, rtol=1e-3, atol=1e-6)
    np.testing.assert_allclose(b.normals_world, world.directions(a.normals_world), atol=1e-4)
    np.testing.assert_allclose(b.depth, 3.0 * a.depth, rtol=1e-3)
    np.testing.assert_allclose(quat_wxyz_to_rotmat(b.gaussian_quats), world.R @ quat_wxyz_to_rotmat(a.gaussian_quats), atol=1e-4)
    exact = reconstruct(IMAGES, model=model, poses=world.cameras(poses()), pose_output="prior")
    np.testing.assert_allclose(exact.c2w, world.cameras(poses()))


def test_depth_prior_sets_the_scale(model):
    depth = [np.full((56, 70), 2.0, np.float32) + rng.uniform(0, 1, (56, 70)).astype(np.float32) for _ in range(3)]
    a = reconstruct(IMAGES, model=model, depth=depth)
    b = reconstruct(IMAGES, model=model, depth=[5 * d for d in depth])  # per-view normalised: same model input
    assert a.info["priors_used"]["depth"] and a.frame == "first_camera"
    assert "depth-prior scale" in a.info["alignment"]["method"]
    np.testing.assert_allclose(b.depth, 5 * a.depth, rtol=1e-4)
    np.testing.assert_allclose(b.points, 5 * a.points, atol=1e-4 * np.abs(b.points).max())
    np.testing.assert_allclose(b.c2w[:, :3, 3], 5 * a.c2w[:, :3, 3], rtol=1e-3, atol=1e-6)


def test_intrinsics_prior_is_returned_or_the_prediction(model):
    given = reconstruct(IMAGES, model=model, intrinsics=[K] * 3)
    np.testing.assert_allclose(given.K, [K] * 3)
    predicted = reconstruct(IMAGES, model=model, intrinsics=[K] * 3, intrinsics_output="predicted")
    assert given.info["priors_used"]["intrinsics"]
    # The engine's centred principal point, in this layer's pixel convention (half a pixel on).
    np.testing.assert_allclose(predicted.K[:, 0, 2], 70.0 + 0.5 * 140 / 518, atol=1e-6)


def test_mixed_sizes_and_pad_mode(model):
    images = [IMAGES[0], rng.uniform(0, 1, (200, 150, 3)).astype(np.float32), IMAGES[1]]
    r = reconstruct(images, model=model, mode="pad", filters=FilterOptions(0.0, False))
    assert r.processed_size == (518, 518)
    assert [tuple(s) for s in r.original_sizes] == [(140, 112), (150, 200), (140, 112)]
    # Padding is never kept; everything else is (no filters).
    assert not r.mask[0, :40].any() and r.mask[0, 100:400].all()
    assert not r.mask[1][:, :40].any() and r.mask[1][100:400, 100:400].all()


def test_filters_apply_to_points_and_gaussians(model):
    loose = reconstruct(IMAGES, model=model, filters=FilterOptions(0.0, False))
    strict = reconstruct(IMAGES, model=model, filters=FilterOptions(50.0, True))
    assert loose.mask.all()
    assert 0.05 < strict.mask.mean() <= 0.5  # half dropped by confidence, more by edges
    median = np.median(strict.points_conf.reshape(3, -1), axis=1)
    assert all((conf[m] >= med).all() for conf, m, med in zip(strict.points_conf, strict.mask, median))
    assert len(strict.gaussian_means) < len(loose.gaussian_means)


def test_max_views_guard(model):
    with pytest.raises(ReconstructionError, match="3 views exceed the maximum of 2"):
        reconstruct(IMAGES, model=model, max_views=2)


def test_result_files_round_trip_without_torch(model, tmp_path):
    r = reconstruct(IMAGES, model=model, poses=poses())
    r.save(tmp_path)
    code = ("import sys; from wm_core.reconstruction import Reconstruction; "
            f"r = Reconstruction.load({str(tmp_path)!r}); assert 'torch' not in sys.modules; print(r.frame, len(r.names))")
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["prior", "3"]
    back = Reconstruction.load(tmp_path)
    np.testing.assert_array_equal(back.points, r.points)
    np.testing.assert_array_equal(back.mask, r.mask)
    assert back.info["alignment"]["method"] == r.info["alignment"]["method"]


def test_colmap_export_of_names_with_spaces(model, tmp_path):
    import cv2
    import pycolmap

    from wm_core.inputs import load_views
    from wm_core.reconstruction.result import write_outputs

    for i, image in enumerate(IMAGES[:2]):
        cv2.imwrite(str(tmp_path / f"my photo {i}.png"), (image * 255).astype(np.uint8))
    views = load_views(tmp_path)
    r = reconstruct(views, model=model)
    out = tmp_path / "out"
    out.mkdir()
    write_outputs(r, out, ["colmap"], original_images=views.images)
    assert sorted(p.name for p in (out / "colmap" / "images").iterdir()) == ["my_photo_0.png", "my_photo_1.png"]
    model_read = pycolmap.Reconstruction(str(out / "colmap" / "sparse" / "0"))
    assert sorted(im.name for im in model_read.images.values()) == ["my_photo_0.png", "my_photo_1.png"]
    assert model_read.num_points3D() == int(r.mask.sum())
