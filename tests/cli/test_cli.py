"""``python -m wm_core reconstruct``: run as a subprocess with the tiny golden model.

Each run uses 140x112 images at ``--size 140`` so that it takes a few seconds. The refusals of bad
inputs are rows of tests/cli/test_reliability.py; here, what succeeds and the CLI's own surface.
"""

import json
import subprocess
import sys
from dataclasses import dataclass

import cv2
import numpy as np
import pytest

from paths import REPO
from run_inputs import H, K, W, camera_view, leftovers, tree_state, write_cameras, write_depths, write_images

FAST = ["--size", "140"]
TIMEOUT_S = 180


@dataclass
class Run:
    code: int
    stdout: str
    stderr: str

    @property
    def output(self) -> str:
        return self.stdout + self.stderr


def run_cli(*args, model) -> Run:
    """``python -m wm_core reconstruct ARGS --model MODEL`` from the repo root; exit code and output."""
    cmd = [sys.executable, "-m", "wm_core", "reconstruct", *map(str, args), "--model", str(model)]
    try:
        proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, stdin=subprocess.DEVNULL,
                              timeout=TIMEOUT_S)
    except subprocess.TimeoutExpired:
        pytest.fail(f"{cmd} ran over {TIMEOUT_S} s")
    return Run(proc.returncode, proc.stdout, proc.stderr)


# --- A. success ------------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def success(tmp_path_factory, tiny_model_dir):
    """One 3-image run with --json-progress, shared by the checks below."""
    base = tmp_path_factory.mktemp("success")
    images = base / "images"
    write_images(images, 3)
    before = tree_state(images)
    out = base / "result"
    run = run_cli(images, "--out", out, "--formats", "points", "cameras", "--json-progress", *FAST,
                  model=tiny_model_dir)
    return run, out, before, tree_state(images)


def test_success_exit_code_and_files(success):
    run, out, before, after = success
    assert run.code == 0, run.output
    assert (out / "result.json").is_file() and (out / "result.npz").is_file()
    assert (out / "points.ply").stat().st_size > 0 and (out / "cameras.json").stat().st_size > 0
    for not_requested in ("gaussians.ply", "colmap", "depth", "normals"):
        assert not (out / not_requested).exists(), f"{not_requested} was not requested"
    assert leftovers(out.parent) == [], "a temporary sibling was left behind"
    assert before == after, "the input images changed"
    meta = json.loads((out / "result.json").read_text())
    assert meta["names"] == ["img_0.png", "img_1.png", "img_2.png"]
    assert set(meta["files"]) == {"points", "cameras"}
    assert meta["frame"] == "first_camera" and not any(meta["priors_used"].values())
    with np.load(out / "result.npz") as z:
        assert z["c2w"].shape == (3, 4, 4) and z["K"].shape == (3, 3, 3)
        np.testing.assert_allclose(z["c2w"][0], np.eye(4), atol=1e-5)
        assert z["mask"].sum() > 0 and np.isfinite(z["points"]).all()
    cameras = json.loads((out / "cameras.json").read_text())
    assert [v["name"] for v in cameras["views"]] == meta["names"]
    assert all((v["width"], v["height"]) == (W, H) for v in cameras["views"])


def test_success_json_progress(success):
    run, out, _, _ = success
    assert run.code == 0, run.output
    lines = run.stdout.strip().splitlines()
    messages = [json.loads(line) for line in lines]  # every stdout line is one JSON object
    assert all(isinstance(m, dict) for m in messages)
    stages = [m["stage"] for m in messages]
    order = ["loading", "encoding", "heads", "merging", "writing"]
    assert [s for s in dict.fromkeys(stages) if s != "done"] == order, stages
    assert all(0.0 <= m["fraction"] <= 1.0 for m in messages[:-1])
    done = messages[-1]
    assert done["stage"] == "done" and stages.count("done") == 1
    assert done["out"] == str(out) and done["num_views"] == 3 and done["frame"] == "first_camera"
    assert done["num_points"] > 0 and done["num_gaussians"] > 0


def test_help_mentions_every_option():
    r = subprocess.run([sys.executable, "-m", "wm_core", "reconstruct", "--help"], cwd=REPO, capture_output=True,
                       text=True, timeout=TIMEOUT_S)
    assert r.returncode == 0, r.stderr
    options = ["--out", "--overwrite", "--model", "--cameras", "--depth-dir", "--depth-scale", "--no-poses",
               "--no-intrinsics", "--pose-output", "--intrinsics-output", "--mode", "--size", "--fps",
               "--max-frames", "--max-views", "--device", "--dtype", "--conf-percentile", "--no-edge-filter",
               "--depth-edge", "--normal-edge", "--min-depth", "--voxel-size", "--formats", "--colmap-points",
               "colmap-text", "--json-progress"]
    missing = [o for o in options if o not in r.stdout]
    assert not missing, f"--help does not mention {missing}"


def test_monocular_single_image(tmp_path, tiny_model_dir):
    (image,) = write_images(tmp_path / "images", 1, seed=3)
    before = tree_state(tmp_path)
    out = tmp_path / "out"
    r = run_cli(image, "--out", out, "--formats", "points", *FAST, model=tiny_model_dir)
    assert r.code == 0, r.output
    assert {k: v for k, v in tree_state(tmp_path).items() if not k.startswith("out")} == before
    meta = json.loads((out / "result.json").read_text())
    assert meta["names"] == ["img_0.png"] and meta["frame"] == "first_camera"
    assert meta["num_points"] > 0 and meta["num_gaussians"] > 0
    with np.load(out / "result.npz") as z:
        assert z["c2w"].shape == (1, 4, 4) and z["depth"].shape[0] == 1 and z["points"].shape[0] == 1
        np.testing.assert_allclose(z["c2w"][0], np.eye(4), atol=1e-5)
        assert np.isfinite(z["K"]).all() and z["K"][0, 0, 0] > 0
    assert (out / "points.ply").stat().st_size > 0
    assert leftovers(tmp_path) == []


def test_default_colmap_is_binary_within_the_point_budget(tmp_path, tiny_model_dir):
    import pycolmap
    from plyfile import PlyData

    write_images(tmp_path / "images", 2)
    out = tmp_path / "out"
    r = run_cli(tmp_path / "images", "--out", out, "--colmap-points", "50", *FAST, model=tiny_model_dir)
    assert r.code == 0, r.output
    model = out / "colmap" / "sparse" / "0"
    assert sorted(p.name for p in model.iterdir()) == ["cameras.bin", "images.bin", "points3D.bin"]
    rec = pycolmap.Reconstruction(str(model))
    assert rec.num_points3D() == 50 and rec.num_images() == 2
    observed = sorted(p.point3D_id for img in rec.images.values() for p in img.points2D)
    assert observed == sorted(rec.points3D)
    assert PlyData.read(str(out / "points.ply"))["vertex"].count == json.loads((out / "result.json").read_text())[
        "num_points"] > 50


def test_colmap_points_must_be_a_count(capsys):
    from wm_core.cli import build_parser

    args = build_parser().parse_args(["in", "--out", "o"])
    assert args.colmap_points == 300_000 and "colmap" in args.formats and "colmap-text" not in args.formats
    for bad in ("-1", "many"):
        with pytest.raises(SystemExit):
            build_parser().parse_args(["in", "--out", "o", "--colmap-points", bad])
        assert "--colmap-points" in capsys.readouterr().err


# --- B. bad input: tests/cli/test_reliability.py holds the table of refusals; here, the JSON form ---------------------

def test_bad_input_with_json_progress_reports_a_json_error(tmp_path, tiny_model_dir):
    write_images(tmp_path / "images", 2)
    (tmp_path / "images" / "notes.txt").write_text("shot on a sunny day\n")
    r = run_cli(tmp_path / "images", "--out", tmp_path / "out", "--json-progress", *FAST, model=tiny_model_dir)
    assert r.code != 0
    last = json.loads(r.stdout.strip().splitlines()[-1])
    assert str(tmp_path / "images" / "notes.txt") in last["error"] and last["type"], last
    assert not (tmp_path / "out").exists() and leftovers(tmp_path) == []


# --- C. priors that work ---------------------------------------------------------------------------------------

def test_cameras_prior(tmp_path, tiny_model_dir):
    write_images(tmp_path / "images", 3)
    cameras = write_cameras(tmp_path / "cameras.json", [camera_view(i) for i in range(3)])
    before = tree_state(tmp_path)
    out = tmp_path / "out"
    r = run_cli(tmp_path / "images", "--out", out, "--cameras", cameras, "--formats", "points", *FAST,
                model=tiny_model_dir)
    assert r.code == 0, r.output
    assert {k: v for k, v in tree_state(tmp_path).items() if not k.startswith("out")} == before
    meta = json.loads((out / "result.json").read_text())
    assert meta["frame"] == "prior"
    assert meta["priors_used"] == {"poses": True, "intrinsics": True, "depth": False}
    assert isinstance(meta["alignment"]["method"], str) and meta["alignment"]["method"]
    assert meta["alignment"]["scale"] > 0
    with np.load(out / "result.npz") as z:
        np.testing.assert_allclose(z["K"], np.stack([K] * 3))  # --intrinsics-output prior (default)
        assert np.isfinite(z["c2w"]).all() and np.isfinite(z["points"]).all()


def test_depth_prior_npy_and_png16(tmp_path, tiny_model_dir):
    write_images(tmp_path / "images", 3)
    depth_dir = write_depths(tmp_path / "depth", 2, value=2.0)
    assert cv2.imwrite(str(depth_dir / "img_2.png"), np.full((H, W), 4000, np.uint16))  # 2 m at 0.5 mm per unit
    before = tree_state(tmp_path)
    out = tmp_path / "out"
    r = run_cli(tmp_path / "images", "--out", out, "--depth-dir", depth_dir, "--depth-scale", "0.0005",
                "--formats", "points", *FAST, model=tiny_model_dir)
    assert r.code == 0, r.output
    assert {k: v for k, v in tree_state(tmp_path).items() if not k.startswith("out")} == before
    meta = json.loads((out / "result.json").read_text())
    assert meta["frame"] == "first_camera"
    assert meta["priors_used"] == {"poses": False, "intrinsics": False, "depth": True}
    with np.load(out / "result.npz") as z:
        # Every prior is 2 m, so the median-ratio scale puts the median depth at 2 m; a PNG read at the
        # default 1 mm per unit (4 m) shifts it by over 5 %.
        assert abs(float(np.median(z["depth"])) - 2.0) < 0.05, np.median(z["depth"], axis=(1, 2))
