"""python -m wm_core eval on a tiny analytic held-out split, with the tiny golden model."""

import json

import numpy as np
import pytest

from test_training import make_dataset
from wm_core.evaluation.evaluate import PRIOR_SETS, evaluate, main


@pytest.mark.slow  # tools/test.sh --fast leaves it out
def test_eval_runs_every_prior_configuration_and_baselines(tmp_path, tiny_model_dir):
    data = make_dataset(tmp_path / "data")
    (data / "test").symlink_to(data / "train")  # any split folder in the layout
    out = tmp_path / "report"
    assert main(["--data", str(data), "--model", str(tiny_model_dir), "--out", str(out), "--views", "3",
                 "--size", "56"]) == 0
    results = json.loads((out / "metrics.json").read_text())
    assert set(results) == set(PRIOR_SETS) | {"baseline"}
    for name, row in results.items():
        assert {"auc30", "ate", "abs_rel", "delta_1_25", "normal_mean", "psnr", "ssim"} <= set(row), name
        assert all(np.isfinite(v) for v in row.values()), name
    # The baseline is what it claims: constant fronto-parallel normals match this plane exactly,
    # a flat depth is exact for a fronto-parallel plane.
    assert results["baseline"]["normal_mean"] < 1e-3 and results["baseline"]["abs_rel"] < 1e-6
    assert "| metric |" in (out / "metrics.md").read_text()
    assert (out / "plots" / "abs_rel.png").stat().st_size > 1000


def test_pose_prior_scores_predicted_cameras(tmp_path, tiny_model_dir):
    data = make_dataset(tmp_path / "data")
    with_prior = evaluate(data, "train", str(tiny_model_dir), views=3, prior_sets=("pose",), target_size=56)
    # Returned prior cameras would score a perfect AUC; the random model's predicted ones do not.
    assert with_prior["pose"]["auc30"] < 0.99


def _gaussians_from_ground_truth(gt: dict) -> dict:
    """One small opaque Gaussian per pixel of the reconstructed frames, at its true depth and colour."""
    means, rgb, scales = [], [], []
    for image, depth, K, c2w in zip(gt["images"], gt["depth"], gt["K"], gt["c2w"]):
        h, w = depth.shape
        v, u = np.mgrid[0:h, 0:w] + 0.5
        cam = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1) * depth[..., None]
        means.append(cam.reshape(-1, 3) @ c2w[:3, :3].T + c2w[:3, 3])
        rgb.append(image.reshape(-1, 3))
        scales.append(np.repeat((depth / K[0, 0]).reshape(-1, 1), 3, axis=1) * 0.3)
    n = sum(len(m) for m in means)
    return {"means": np.concatenate(means), "rgb": np.concatenate(rgb), "scales": np.concatenate(scales),
            "quats": np.tile([1.0, 0, 0, 0], (n, 1)), "opacities": np.full(n, 0.99)}


def test_novel_views_render_ground_truth_gaussians_sharply(tmp_path, tiny_model_dir):
    """The true scene, seen from a frame the model never got, scores high; random Gaussians do not;
    and the score does not depend on the frame the reconstruction came out in."""
    from wm_core.evaluation.evaluate import _novel_view_metrics, load_scene, random_gaussians
    from wm_core.geometry import Similarity, quat_wxyz_to_rotmat
    from wm_core import reconstruct

    data = make_dataset(tmp_path / "data", scenes=1)
    gt = load_scene(data / "train" / "scene_000", 3)
    assert len(gt["c2w"]) == 3 and len(gt["novel"]["images"]) == 1  # frames 0, 2, 3 in; frame 1 novel
    recon = reconstruct(gt["images"], model=str(tiny_model_dir), target_size=56)
    recon.c2w = gt["c2w"]  # as if the predicted cameras were the true ones
    truth = _gaussians_from_ground_truth(gt)
    sharp = _novel_view_metrics(recon, gt, truth)
    assert sharp["psnr"] > 25 and sharp["ssim"] > 0.8, sharp
    noise = _novel_view_metrics(recon, gt, random_gaussians(recon, np.random.default_rng(0)))
    assert noise["psnr"] < sharp["psnr"] - 10 and noise["ssim"] < 0.5, noise
    # With a perceptual network (any spatial distance map; LPIPS itself needs weights we lack) the
    # score is its masked mean, lower for the true scene.
    spatial = lambda a, b: (a - b).abs().mean(dim=1, keepdim=True)
    assert _novel_view_metrics(recon, gt, truth, lpips=spatial)["lpips"] < \
        _novel_view_metrics(recon, gt, random_gaussians(recon, np.random.default_rng(0)), lpips=spatial)["lpips"]
    # The same scene and cameras in another frame (rotated, scaled by 3, moved): the same images.
    frame = Similarity(3.0, quat_wxyz_to_rotmat(np.array([0.9, 0.1, -0.3, 0.2]) / np.linalg.norm([0.9, 0.1, -0.3, 0.2])),
                       np.array([1.0, -2.0, 0.5]))
    recon.c2w = frame.cameras(gt["c2w"])
    moved = {**truth, "means": frame.points(truth["means"]), "quats": frame.quaternions(truth["quats"]),
             "scales": truth["scales"] * 3.0}
    again = _novel_view_metrics(recon, gt, moved)
    assert abs(again["psnr"] - sharp["psnr"]) < 0.05 and abs(again["ssim"] - sharp["ssim"]) < 1e-3, (again, sharp)
