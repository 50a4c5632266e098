"""``python -m wm_core eval-solve`` on the plane shot (tests/plane_shot.py) written in tools/synth.py's
layout: the true cameras score zero, a wrong focal or k1 scores what it is, a solve from perturbed
true cameras comes back to the truth, COLMAP's failure is a result, and the command writes its table."""

import json
import subprocess
import sys

import cv2
import numpy as np
import pytest

from paths import REPO
from plane_shot import K, plane_shot, rotation_y
from wm_core.evaluation.camera_solve import (Solved, cg_placement, load_shot, parse_method, run_colmap, score,
                                             stick_errors)
from wm_core.geometry import Similarity, distort_radial, undistort_radial


def write_shot(folder, frames: int):
    """The plane shot of ``frames`` frames in tools/synth.py's layout in ``folder`` (made here)."""
    folder.mkdir()
    images, c2w, depth = plane_shot(frames)
    for i, (image, pose, d) in enumerate(zip(images, c2w, depth)):
        cv2.imwrite(str(folder / f"{i:06d}_rgb.png"), cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
        np.save(folder / f"{i:06d}_depth.npy", d)
        np.savez(folder / f"{i:06d}_cam.npz", intrinsics=K, pose=pose, distortion=np.zeros(2))
    (folder / "scene.json").write_text(json.dumps({"trajectory": "dolly-and-pan"}))
    return folder


@pytest.fixture(scope="module")
def shot_dir(tmp_path_factory):
    return write_shot(tmp_path_factory.mktemp("shot") / "plane", 6)


def test_radial_distortion_round_trips_and_refuses_a_lens_that_folds():
    xy = np.random.default_rng(0).uniform(-0.8, 0.8, (100, 2))
    np.testing.assert_allclose(undistort_radial(distort_radial(xy, -0.08, 0.01), -0.08, 0.01), xy, atol=1e-10)
    with pytest.raises(ValueError, match="folds over"):
        undistort_radial(np.array([[3.0, 0.0]]), -0.3, 0.0)


def test_true_cameras_score_zero_and_wrong_lenses_score_what_they_are(shot_dir):
    shot = load_shot(shot_dir)
    truth = score(shot, Solved(shot.c2w, shot.K))
    assert truth["frames_solved"] == 6 and truth["rotation_deg"] < 1e-6 and truth["stick_p95_px"] < 1e-6
    wide = shot.K.copy()
    wide[0, 0] = wide[1, 1] = K[0, 0] * 1.01
    off = score(shot, Solved(shot.c2w, wide, (0.02, 0.0)))
    assert off["focal_pct"] == pytest.approx(1.0) and off["k1_err"] == pytest.approx(0.02)
    # 1 % of focal and k1 0.02 move the frame's content by pixels; the best placement of a plane takes
    # up part of it (moving the plane trades against the focal) but not all (measured 0.29 px)
    assert off["stick_camera_fit_mean_px"] > 1.0 and off["stick_mean_px"] > 0.2
    half = shot.c2w.copy()
    half[3:] = np.nan  # frames a method did not solve
    assert score(shot, Solved(half, shot.K))["frames_solved"] == 3


def test_cg_placement_finds_the_similarity_under_which_the_surface_sticks(shot_dir):
    """The true cameras expressed in another frame (scale 2, turned 20 degrees, moved): from a
    placement 1 degree, 3 % and 0.1 units off, the refined one makes every surface point stick."""
    shot = load_shot(shot_dir)
    to_true = Similarity(scale=2.0, R=rotation_y(20), t=np.array([1.0, -0.5, 0.3]))
    to_solved = Similarity(scale=0.5, R=to_true.R.T, t=-0.5 * to_true.R.T @ to_true.t)
    solved = Solved(to_solved.cameras(shot.c2w), shot.K)
    start = Similarity(scale=2.06, R=rotation_y(1) @ to_true.R, t=to_true.t + 0.1)
    assert np.mean(stick_errors(shot, solved, start)) > 5.0
    placed = cg_placement(shot, solved, start)
    assert np.max(stick_errors(shot, solved, placed)) < 1e-3
    assert placed.scale == pytest.approx(2.0, rel=1e-5)


def test_colmap_failing_on_a_plane_is_a_result_not_an_error(shot_dir):
    """COLMAP's incremental mapper cannot start from a plane seen in six frames: the method records
    no frame solved (the benchmark's "failed") instead of stopping the run."""
    shot = load_shot(shot_dir)
    solved = run_colmap(shot)
    assert score(shot, solved)["frames_solved"] == 0 and solved.notes == ["failed: no model"]


def test_the_command_scores_each_method_and_writes_its_table(shot_dir, tmp_path):
    done = subprocess.run([sys.executable, "-m", "wm_core", "eval-solve", str(shot_dir.parent), "--out",
                           str(tmp_path / "out"), "--methods", "feed-forward,perturbed-2,perturbed-2+lens", "--lens", "SIMPLE_PINHOLE"],
                          cwd=REPO, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    results = json.loads((tmp_path / "out" / "solve_metrics.json").read_text())
    (shot,) = results.values()
    methods = shot["methods"]
    assert set(methods) == {"feed-forward", "perturbed-2", "perturbed-2+lens"}
    # A plane in six frames pins the focal only to about a per cent (measured -0.7 %, 1.0 px)
    assert methods["perturbed-2"]["frames_solved"] == 6 and methods["perturbed-2"]["stick_mean_px"] < 2.0
    assert abs(methods["perturbed-2"]["focal_pct"]) < 1.5 and methods["perturbed-2"]["rotation_deg"] < 0.2
    assert methods["perturbed-2"]["stick_mean_px"] < methods["feed-forward"]["stick_mean_px"]
    # The true lens given is held (not started 2 % long), and the cameras come back to the truth with it
    given = methods["perturbed-2+lens"]
    assert given["focal_pct"] == pytest.approx(0, abs=1e-9) and given["frames_solved"] == 6
    assert given["rotation_deg"] < 0.2 and given["stick_mean_px"] < 2.0
    table = (tmp_path / "out" / "solve_metrics.md").read_text()
    assert shot["trajectory"] == "dolly-and-pan" and "| perturbed-2 | 6/6 |" in table and "dolly-and-pan" in table


def test_method_names_and_their_suffixes_are_read_or_refused_by_name(shot_dir, tmp_path):
    assert parse_method("ours") == ("ours", None, False)
    assert parse_method("ours+nodal") == ("ours", True, False)
    assert parse_method("perturbed-10+free+lens") == ("perturbed-10", False, True)
    assert parse_method("ours+lens+nodal") == ("ours", True, True)
    for bad, words in [("colmap+lens", "only ours and perturbed-D"), ("ours+nodal+free", "each once"),
                       ("ours+lens+lens", "each once"), ("ours+sideways", "+nodal or +free"),
                       ("perturbed-x", "number of degrees"), ("sfm", "unknown method 'sfm'")]:
        with pytest.raises(ValueError, match=words.replace("+", r"\+")):
            parse_method(bad)
    # The command refuses a bad name before it runs any method
    done = subprocess.run([sys.executable, "-m", "wm_core", "eval-solve", str(shot_dir), "--out", str(tmp_path / "out"),
                           "--methods", "feed-forward,ours+sideways"], cwd=REPO, capture_output=True, text=True)
    assert done.returncode == 2 and "'ours+sideways'" in done.stderr and not (tmp_path / "out").exists()


def test_a_long_shot_runs_the_network_over_windows_and_reports_each(tmp_path):
    folder = write_shot(tmp_path / "long", 12)
    out = tmp_path / "out"
    done = subprocess.run([sys.executable, "-m", "wm_core", "eval-solve", str(folder), "--out", str(out), "--methods",
                           "feed-forward", "--window", "10"], cwd=REPO, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    (shot,) = json.loads((out / "solve_metrics.json").read_text()).values()
    scored = shot["methods"]["feed-forward"]
    assert scored["frames_solved"] == 12
    assert [w["views"] for w in scored["windows"]] == [[0, 10], [2, 12]] and all(w["seconds"] > 0 for w in scored["windows"])
    refused = subprocess.run([sys.executable, "-m", "wm_core", "eval-solve", str(folder), "--out", str(out / "x"),
                              "--methods", "feed-forward", "--window", "8"], cwd=REPO, capture_output=True, text=True)
    assert refused.returncode == 2 and "--window 8" in refused.stderr and not (out / "x").exists()
