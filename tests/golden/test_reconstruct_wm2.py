"""reconstruct with a WorldMirror 2.0 model: the tiny golden 2.0 model in the official Hugging Face layout
(``<root>/HY-WorldMirror-2.0/``): its preprocessing defaults, the depth-mask filter, the pipeline merge,
priors and exporters at 952 px, the version in result.json, the CLI."""

import json
import subprocess
import sys

import numpy as np
import pytest
import torch

import wm_core
from golden import hf_layout
from paths import REPO
from wm_core.geometry import quat_wxyz_to_rotmat
from wm_core.inputs import load_priors, load_views, plan_views
from wm_core.reconstruction.prepare import prepare
from wm_core.reconstruction.result import COLMAP_POINTS, FORMATS, write_outputs
from wm_core.reconstruction.run import run_model
from wm_core.reconstruction.select import FilterOptions, mask_probability

rng = np.random.default_rng(7)
SMALL = [rng.uniform(0, 1, (200, 300, 3)).astype(np.float32) for _ in range(2)]  # never upscaled: 294 x 196
LARGE = [rng.uniform(0, 1, (900, 1200, 3)).astype(np.float32) for _ in range(2)]  # 952 x 714


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    """A 2.0 checkpoint as downloaded from tencent/HY-World-2.0: the repository root holding the subfolder."""
    root = tmp_path_factory.mktemp("HY-World-2.0")
    hf_layout(root / "HY-WorldMirror-2.0", "wm2_public")
    return root


@pytest.fixture(scope="module")
def net(root):
    return wm_core.load_pretrained(root)


def official_size(width: int, height: int, target: int = 952) -> tuple[int, int]:
    """The official 2.0 processed size, written from SPEC-WM2 §3.1."""
    T = max(28, min(max(width, height), target) // 14 * 14)
    if width >= height:
        return T, round(height * T / width / 14) * 14
    return round(width * T / height / 14) * 14, T


def test_a_2_0_folder_loads_by_its_repository_root_and_says_its_version(root, net):
    assert net.version == "worldmirror-2.0" and net.config.pipeline.mode == "resize"
    assert wm_core.load_pretrained(root / "HY-WorldMirror-2.0").version == "worldmirror-2.0"
    assert wm_core.load_pretrained(None).version == "worldmirror-1.0"  # the bundled demo model


@pytest.mark.parametrize("size", [(1200, 900), (300, 200), (600, 800), (1000, 562)])
def test_2_0_preprocessing_defaults_long_side_952_never_upscaled_aspect_kept(net, size):
    width, height = size
    image = rng.uniform(0, 1, (height, width, 3)).astype(np.float32)
    r = wm_core.reconstruct([image], model=net, gaussians=False)
    assert r.processed_size == official_size(width, height)
    assert r.info["options"]["mode"] == "resize" and r.info["options"]["target_size"] == min(952, max(size) // 14 * 14)
    assert r.info["options"]["filters"]["normal_edge_threshold_deg"] == 1.0  # the 2.0 pipeline's edge tolerance
    assert r.info["options"]["filters"]["confidence_percentile"] == 0.0  # the 2.0 pipeline's default: off


def test_the_callers_size_and_mode_win_over_the_models(net):
    r = wm_core.reconstruct(SMALL, model=net, target_size=518, mode="crop", gaussians=False)
    assert r.processed_size == (518, 350)  # upscaled, as asked: 200 * 518 / 300 = 345.3 -> 350
    assert r.info["options"]["mode"] == "crop" and r.info["options"]["target_size"] == 518


def _mask_probability(net, images):
    """The model's "valid, not sky" probability of the views, computed apart from reconstruct."""
    plan = plan_views(images)
    inputs = prepare(load_views(plan), load_priors(plan), "resize", official_size(300, 200)[0])
    pred = run_model(net, inputs, torch.device("cpu"), True, None, lambda *_: None)
    logits = pred.arrays["gs_depth_mask_logits"]  # the official pipeline reads the GS head's mask first
    np.testing.assert_allclose(mask_probability(pred.arrays), 1 / (1 + np.exp(-logits)), rtol=1e-6)
    return mask_probability(pred.arrays)


def test_depth_mask_drops_invalid_and_sky_pixels_from_points_and_gaussians(net):
    per_pixel = dict(voxel_size=0)  # one Gaussian per kept pixel
    on = wm_core.reconstruct(SMALL, model=net, filters=FilterOptions(edge_filter=False), **per_pixel)
    off = wm_core.reconstruct(SMALL, model=net, filters=FilterOptions(edge_filter=False, depth_mask=False),
                              **per_pixel)
    strict = wm_core.reconstruct(SMALL, model=net, filters=FilterOptions(edge_filter=False, depth_mask_threshold=0.6),
                                 **per_pixel)
    p = _mask_probability(net, SMALL)
    assert 0 < (p <= 0.45).sum() < p.size  # the random model marks some pixels invalid
    np.testing.assert_array_equal(on.mask, off.mask & (p > 0.45))  # the official threshold
    np.testing.assert_array_equal(strict.mask, off.mask & (p > 0.6))
    assert on.info["options"]["filters"]["depth_mask_threshold"] == 0.45
    for r in (on, off, strict):
        assert len(r.gaussian_means) == r.mask.sum()  # Gaussians follow the same mask as the points
    np.testing.assert_array_equal(on.gaussian_means, off.gaussian_means[(p > 0.45)[off.mask]])


def test_gaussians_merge_by_the_2_0_pipeline_rule(net):
    """No voxel shared: the Gaussians come back unchanged with their predicted opacities (SPEC-WM2 W6);
    1.0's rule would give them their merge weights."""
    keep = dict(filters=FilterOptions(edge_filter=False))  # at 1 degree the random model's normals are all edges
    per_pixel = wm_core.reconstruct(SMALL, model=net, voxel_size=0, **keep)
    fine = wm_core.reconstruct(SMALL, model=net, voxel_size=1e-5, **keep)
    assert len(fine.gaussian_means) == len(per_pixel.gaussian_means) > 0
    np.testing.assert_array_equal(fine.gaussian_opacities, per_pixel.gaussian_opacities)
    np.testing.assert_array_equal(fine.gaussian_means, per_pixel.gaussian_means)
    coarse = wm_core.reconstruct(SMALL, model=net, voxel_size=0.05, **keep)
    assert 0 < len(coarse.gaussian_means) < len(per_pixel.gaussian_means)


def _poses():
    c2w = np.tile(np.eye(4), (2, 1, 1))
    c2w[1, :3, :3] = quat_wxyz_to_rotmat(np.array([0.98, 0.05, -0.15, 0.02]))
    c2w[1, :3, 3] = [0.8, 0.1, -0.3]
    return c2w


@pytest.mark.slow
def test_priors_and_every_exporter_at_952(net, tmp_path):
    import pycolmap
    from plyfile import PlyData

    K = np.array([[1000.0, 0, 610], [0, 1010.0, 440], [0, 0, 1]])
    r = wm_core.reconstruct(LARGE, model=net, poses=_poses(), intrinsics=np.stack([K, K]), pose_output="prior",
                            filters=FilterOptions(edge_filter=False))
    assert r.processed_size == (952, 714) and r.frame == "prior"
    np.testing.assert_allclose(r.c2w, _poses(), atol=1e-9)
    np.testing.assert_allclose(r.K, [K, K])
    np.testing.assert_allclose(r.K_processed[0][:2], np.diag([952 / 1200, 714 / 900]) @ K[:2], rtol=1e-12)
    out = tmp_path / "out"
    out.mkdir()
    files = write_outputs(r, out, FORMATS, original_images=LARGE)
    assert set(FORMATS) - {"colmap-text"} <= set(files)
    assert len(PlyData.read(str(out / files["points"]))["vertex"]) == r.mask.sum() > 0
    assert len(PlyData.read(str(out / files["gaussians"]))["vertex"]) == len(r.gaussian_means) > 0
    cameras = json.loads((out / files["cameras"]).read_text())
    assert json.dumps(cameras).count("1200") >= 2  # the original image size, not the model's
    sparse = pycolmap.Reconstruction(str(out / "colmap" / "sparse" / "0"))
    camera = sparse.cameras[sparse.images[1].camera_id]
    assert (camera.width, camera.height) == (1200, 900)
    np.testing.assert_allclose(camera.calibration_matrix(), K, rtol=1e-6)
    assert sparse.num_points3D() == min(COLMAP_POINTS, r.mask.sum())
    assert np.load(out / files["depth"][0]).shape == (714, 952)


def test_cli_loads_a_2_0_folder_by_path_and_result_json_names_the_version(root, tmp_path):
    import yaml

    views = tmp_path / "views"  # two of the bundled example views (518 x 392)
    views.mkdir()
    for name in ("view_00.png", "view_01.png"):
        (views / name).symlink_to(REPO / "examples" / "images" / name)
    out = tmp_path / "out"
    done = subprocess.run([sys.executable, "-m", "wm_core", "reconstruct", str(views), "--out", str(out),
                           "--model", str(root), "--formats", "cameras"], cwd=REPO, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    meta = json.loads((out / "result.json").read_text())
    assert meta["model"] == {"version": "worldmirror-2.0", "source": str(root)}
    assert meta["processed_size"] == [518, 392]  # the 518 x 392 examples are never upscaled to 952

    # The same checkpoint with a config.yaml (the official loader's node rule, SPEC-WM2 §1.3).
    yaml_root = tmp_path / "yaml" / "HY-WorldMirror-2.0"
    yaml_root.mkdir(parents=True)
    (yaml_root / "model.safetensors").symlink_to(root / "HY-WorldMirror-2.0" / "model.safetensors")
    config = json.loads((root / "HY-WorldMirror-2.0" / "config.json").read_text())
    (yaml_root / "config.yaml").write_text(yaml.safe_dump({"wrapper": {"model": {"_target_": "WorldMirror", **config}}}))
    assert wm_core.load_pretrained(yaml_root.parent).version == "worldmirror-2.0"
