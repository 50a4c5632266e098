"""reconstruct(refine_cameras=True) end to end with the tiny golden model on the plane shot
(tests/plane_shot.py): given priors stay, the lens and the per-frame errors are reported, a solve
that cannot run keeps the feed-forward cameras and says why, and frames of two sizes are refused
before the model runs."""

import json
import subprocess
import sys

import cv2
import numpy as np
import pytest

import wm_core
from paths import REPO
from plane_shot import K, plane_shot
from wm_core import ReconstructionError, reconstruct
from wm_core.solve.shot import SolveOptions


@pytest.fixture(scope="module")
def shot():
    images, c2w, depth = plane_shot()
    return [im.astype(np.float32) / 255 for im in images], c2w, depth


@pytest.fixture(scope="module")
def model(tiny_model_dir):
    return wm_core.load_pretrained(tiny_model_dir)


def test_given_priors_stay_and_the_solve_is_reported(model, shot, tmp_path):
    import pycolmap

    from wm_core.exporters import read_cameras_json
    from wm_core.reconstruction.result import write_outputs

    images, c2w, depth = shot
    Ks = np.stack([K] * len(images))
    reports = []
    r = reconstruct(images, model=model, poses=c2w, intrinsics=Ks, depth=list(depth), pose_output="prior",
                    refine_cameras=True, solve_options=SolveOptions(window=3, lens="SIMPLE_RADIAL"), gaussians=False,
                    progress=lambda stage, fraction: reports.append((stage, fraction)))
    solving = [f for stage, f in reports if stage == "solving"]  # 0, then each matching and adjustment (3 of each)
    assert solving == [0.0, 1 / 6, 2 / 6, 3 / 6, 4 / 6, 5 / 6, 1.0], solving
    np.testing.assert_allclose(r.c2w, c2w, atol=1e-12)
    np.testing.assert_allclose(r.K, Ks)
    solve = r.info["solve"]
    assert solve["frames_solved"] == len(images) and min(solve["observations"]) > 100
    assert solve["rms_px"] < 0.5 and all(e < 0.6 for e in solve["frame_rms_px"])
    assert solve["lens"]["model"] == "SIMPLE_RADIAL" and abs(solve["distortion"]["k1"]) < 0.01  # no distortion
    assert solve["lens"]["f"] == K[0, 0] and solve["lens"]["size"] == [480, 270]  # fixed: intrinsics were given
    assert len(solve["worst_frames"]) == min(5, len(images))
    assert solve["nodal"] is False and solve["nodal_detection"] is None  # given poses: not detected
    # The solved lens travels with the cameras: cameras.json and OPENCV COLMAP cameras.
    files = write_outputs(r, tmp_path, ["cameras", "colmap"], original_images=images)
    assert r.distortion == solve["distortion"] and r.distortion["k2"] == 0.0  # SIMPLE_RADIAL: k1 only
    assert all(v["distortion"] == r.distortion for v in read_cameras_json(tmp_path / files["cameras"])["views"].values())
    camera = pycolmap.Reconstruction(str(tmp_path / "colmap" / "sparse" / "0")).cameras[1]
    assert camera.model == pycolmap.CameraModelId.OPENCV and camera.params[4] == r.distortion["k1"]


def test_a_solve_that_cannot_run_keeps_the_feed_forward_cameras(model):
    flat = [np.full((200, 300, 3), 0.5, np.float32) for _ in range(3)]  # nothing to track
    plain = reconstruct(flat, model=model, gaussians=False)
    r = reconstruct(flat, model=model, gaussians=False, refine_cameras=True)
    np.testing.assert_array_equal(r.c2w, plain.c2w)
    assert "no track is seen in two or more frames" in r.info["solve"]["error"]
    assert any(n.startswith("camera solve failed") for n in r.info["notes"])


def test_a_nodal_solve_with_given_poses_is_refused_and_the_priors_stay(model, shot):
    images, c2w, _ = shot
    r = reconstruct(images, model=model, poses=c2w, pose_output="prior", gaussians=False, refine_cameras=True,
                    solve_options=SolveOptions(nodal=True))
    np.testing.assert_allclose(r.c2w, c2w, atol=1e-12)
    assert "a nodal solve moves every camera onto one optical centre: not with given poses" in r.info["solve"]["error"]


def test_frames_of_two_sizes_are_refused_before_the_model_runs(shot):
    images, _, _ = shot
    mixed = [images[0], cv2.resize(images[1], (240, 135))]
    with pytest.raises(ReconstructionError, match="refine_cameras needs 2 or more frames of one size"):
        reconstruct(mixed, model="/nonexistent/model/never/loaded", refine_cameras=True)


def test_cli_refine_cameras_with_the_demo_model(shot, tmp_path):
    """The bundled demo model's cameras and depth start a solve that the CLI's knobs shape."""
    images, _, _ = shot
    for i, image in enumerate(images[:3]):
        cv2.imwrite(str(tmp_path / f"f{i}.png"), cv2.cvtColor(np.round(image * 255).astype(np.uint8), cv2.COLOR_RGB2BGR))
    out = tmp_path / "out"
    done = subprocess.run([sys.executable, "-m", "wm_core", "reconstruct", str(tmp_path), "--out", str(out),
                           "--refine-cameras", "--lens", "SIMPLE_PINHOLE", "--solve-window", "2", "--formats", "cameras",
                           "--no-gaussians"], cwd=REPO, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    solve = json.loads((out / "result.json").read_text())["solve"]
    assert solve["lens"]["model"] == "SIMPLE_PINHOLE" and solve["window"] == 2 and not solve["fixed_focal"]
    assert solve["frames_solved"] >= 2 and solve["rms_px"] < 1.0
    assert solve["nodal"] is False and solve["nodal_detection"].startswith("not a nodal shot")  # a dolly
    assert solve["frames_solved"] == 3 or "keep their starting cameras" in done.stderr  # an unsolved frame is named
    assert abs(solve["lens"]["f"] / K[0, 0] - 1) < 0.05  # the demo model's start, solved to a few per cent
