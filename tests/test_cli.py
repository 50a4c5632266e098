"""``python -m wm_core reconstruct``: run as a subprocess with the tiny golden model.

Each run uses 140x112 images at ``--size 140`` so that it takes a few seconds. Every refused input
must exit non-zero with a message naming the file or value, leave neither the output folder nor a
``.partial-`` sibling behind, and leave the input files byte-for-byte as they were.
"""

import hashlib
import json
import os
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pytest
from PIL import Image

ROOT = Path(__file__).resolve().parents[1]
W, H = 140, 112
K = [[100.0, 0.0, 70.0], [0.0, 100.0, 56.0], [0.0, 0.0, 1.0]]
FAST = ["--size", "140"]
TIMEOUT_S = 180


@dataclass
class Run:
    code: int
    stdout: str
    stderr: str
    peak_rss_mb: float

    @property
    def output(self) -> str:
        return self.stdout + self.stderr


def run_cli(*args, model) -> Run:
    """``python -m wm_core reconstruct ARGS --model MODEL`` from the repo root; exit code, output, peak RSS."""
    cmd = [sys.executable, "-m", "wm_core", "reconstruct", *map(str, args), "--model", str(model)]
    with tempfile.TemporaryFile() as out, tempfile.TemporaryFile() as err:
        proc = subprocess.Popen(cmd, cwd=ROOT, stdout=out, stderr=err, stdin=subprocess.DEVNULL)
        deadline = time.monotonic() + TIMEOUT_S
        while True:  # os.wait4 rather than Popen.wait: it also gives this child's own peak memory
            pid, status, usage = os.wait4(proc.pid, os.WNOHANG)
            if pid:
                proc.returncode = os.waitstatus_to_exitcode(status)
                break
            if time.monotonic() > deadline:
                proc.kill()
                proc.wait()
                pytest.fail(f"{cmd} ran over {TIMEOUT_S} s")
            time.sleep(0.02)
        out.seek(0)
        err.seek(0)
        return Run(proc.returncode, out.read().decode(), err.read().decode(), usage.ru_maxrss / 1024)


def write_images(folder: Path, n: int, seed: int = 0) -> list:
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    paths = []
    for i in range(n):
        path = folder / f"img_{i}.png"
        assert cv2.imwrite(str(path), (rng.random((H, W, 3)) * 255).astype(np.uint8))
        paths.append(path)
    return paths


def c2w(i: int) -> list:
    m = np.eye(4)
    m[:3, 3] = [0.3 * i, 0.05 * i, 0.1 * i]
    return m.tolist()


def camera_view(i: int, **changes) -> dict:
    return {"name": f"img_{i}.png", "width": W, "height": H, "K": K, "c2w": c2w(i), **changes}


def write_cameras(path: Path, views: list) -> Path:
    path.write_text(json.dumps({"schema": 1, "frame": "test rig", "views": views}))  # NaN/Inf as JSON allows
    return path


def write_depths(folder: Path, n: int, value: float = 2.0) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    for i in range(n):
        np.save(folder / f"img_{i}.npy", np.full((H // 2, W // 2), value, np.float32))
    return folder


def tree_state(folder: Path) -> dict:
    """Relative path -> sha256 of each file (link target of links, "dir" for folders)."""
    state = {}
    for path in sorted(folder.rglob("*")):
        rel = str(path.relative_to(folder))
        if path.is_symlink():
            state[rel] = "link:" + os.readlink(path)
        elif path.is_dir():
            state[rel] = "dir"
        else:
            state[rel] = hashlib.sha256(path.read_bytes()).hexdigest()
    return state


def partials(parent: Path) -> list:
    return [p.name for p in parent.iterdir() if ".partial-" in p.name or ".old-" in p.name]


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
    assert partials(out.parent) == [], "a temporary sibling was left behind"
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
    r = subprocess.run([sys.executable, "-m", "wm_core", "reconstruct", "--help"], cwd=ROOT, capture_output=True,
                       text=True, timeout=TIMEOUT_S)
    assert r.returncode == 0, r.stderr
    options = ["--out", "--overwrite", "--model", "--cameras", "--depth-dir", "--depth-scale", "--no-poses",
               "--no-intrinsics", "--pose-output", "--intrinsics-output", "--mode", "--size", "--fps",
               "--max-frames", "--max-views", "--device", "--dtype", "--conf-percentile", "--no-edge-filter",
               "--depth-edge", "--normal-edge", "--min-depth", "--voxel-size", "--formats", "--colmap-points",
               "colmap-text", "--json-progress"]
    missing = [o for o in options if o not in r.stdout]
    assert not missing, f"--help does not mention {missing}"


def test_existing_out_refused_then_replaced_with_overwrite(tmp_path, tiny_model_dir):
    images = tmp_path / "images"
    write_images(images, 2)
    out = tmp_path / "out"
    out.mkdir()
    (out / "keep.txt").write_text("old result")
    old = tree_state(out)
    r = run_cli(images, "--out", out, "--formats", "points", *FAST, model=tiny_model_dir)
    assert r.code != 0
    assert "--overwrite" in r.output and str(out) in r.output, r.output
    assert tree_state(out) == old, "a refused run changed the existing folder"
    assert partials(tmp_path) == []

    r = run_cli(images, "--out", out, "--overwrite", "--formats", "points", *FAST, model=tiny_model_dir)
    assert r.code == 0, r.output
    assert not (out / "keep.txt").exists(), "--overwrite kept the old folder's contents"
    assert (out / "result.json").is_file() and (out / "points.ply").is_file()
    assert partials(tmp_path) == [], "a temporary or old sibling was left behind"


def test_overwrite_keeps_old_folder_when_the_run_fails(tmp_path, tiny_model_dir):
    (tmp_path / "empty").mkdir()
    out = tmp_path / "out"
    out.mkdir()
    (out / "keep.txt").write_text("old result")
    r = run_cli(tmp_path / "empty", "--out", out, "--overwrite", *FAST, model=tiny_model_dir)
    assert r.code != 0
    assert (out / "keep.txt").read_text() == "old result", "a failed --overwrite run lost the old folder"
    assert partials(tmp_path) == []


@pytest.mark.parametrize("target", ["input_folder", "cameras_inside_out"])
def test_overwrite_never_deletes_an_input(tmp_path, tiny_model_dir, target):
    images = tmp_path / "images"
    write_images(images, 2)
    extra = []
    if target == "input_folder":
        out = images
    else:
        out = tmp_path / "previous"
        out.mkdir()
        cameras = write_cameras(out / "cameras.json", [camera_view(i) for i in range(2)])
        extra = ["--cameras", cameras]
    before = tree_state(tmp_path)
    r = run_cli(images, "--out", out, "--overwrite", *extra, "--formats", "points", *FAST, model=tiny_model_dir)
    assert r.code != 0, "--overwrite replaced a folder holding the run's own input"
    assert "--overwrite" in r.output and "input" in r.output, r.output
    assert tree_state(tmp_path) == before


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
    assert partials(tmp_path) == []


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


# --- B. bad input ----------------------------------------------------------------------------------------------
# Each case builds its input under tmp_path and returns (CLI arguments before --out, needles of the message).

def _garbage_image(tmp):
    write_images(tmp / "images", 2)
    (tmp / "images" / "x.png").write_bytes(b"this is not a PNG at all" * 40)
    return [tmp / "images"], [tmp / "images" / "x.png", "not a readable image"]


def _unreadable_image(tmp):
    write_images(tmp / "images", 2)
    (tmp / "images" / "x.png").symlink_to(tmp / "nowhere.png")  # read_bytes fails, even as root
    return [tmp / "images"], [tmp / "images" / "x.png", "cannot read"]


def _truncated_png(tmp):
    (first, _) = write_images(tmp / "images", 2)
    data = first.read_bytes()
    first.write_bytes(data[:len(data) // 2])
    return [tmp / "images"], [first, "truncated"]


def _non_image_in_folder(tmp):
    write_images(tmp / "images", 2)
    (tmp / "images" / "notes.txt").write_text("shot on a sunny day\n")
    return [tmp / "images"], [tmp / "images" / "notes.txt"]


def _empty_folder(tmp):
    (tmp / "images").mkdir()
    return [tmp / "images"], [tmp / "images", "no images"]


def _undecodable_video(tmp):
    video = tmp / "clip.mp4"
    video.write_bytes(np.random.default_rng(1).integers(0, 256, 20_000, dtype=np.uint8).tobytes())
    return [video], [video]


def _too_many_views(tmp):
    write_images(tmp / "images", 3)
    return [tmp / "images", "--max-views", "2"], ["3 views", "maximum of 2", "--max-views"]


def _cameras_case(views, needles):
    def case(tmp):
        write_images(tmp / "images", 3)
        cameras = write_cameras(tmp / "cameras.json", views)
        return [tmp / "images", "--cameras", cameras], [cameras, *needles]
    return case


def _depth_case(name, bad, needles):
    def case(tmp):
        write_images(tmp / "images", 3)
        depth_dir = write_depths(tmp / "depth", 3)
        np.save(depth_dir / name, bad)
        return [tmp / "images", "--depth-dir", depth_dir], [depth_dir / name, *needles]
    return case


def _set(matrix, i, j, value):
    m = np.array(matrix, dtype=float)
    m[i, j] = value
    return m.tolist()


def _out_under_a_file(tmp):
    write_images(tmp / "images", 2)
    (tmp / "blocker").write_text("a regular file")  # --out blocker/out: its parent is a file
    return [tmp / "images"], [tmp / "blocker" / "out", "cannot write"]


def _missing_checkpoint(tmp):
    write_images(tmp / "images", 2)
    return [tmp / "images"], ["/nonexistent/dir"]


_scaled = np.eye(4)
_scaled[:3, :3] *= 2.0
_scaled[:3, 3] = [0.3, 0.0, 0.0]
_depth = np.full((H // 2, W // 2), 2.0, np.float32)

BAD_INPUTS = {
    "garbage_png": _garbage_image,
    "unreadable_png": _unreadable_image,
    "truncated_png": _truncated_png,
    "notes_txt_in_folder": _non_image_in_folder,
    "empty_folder": _empty_folder,
    "undecodable_video": _undecodable_video,
    "more_views_than_max": _too_many_views,
    "cameras_lack_a_view": _cameras_case([camera_view(0), camera_view(1)], ["img_2.png"]),
    "cameras_unknown_name": _cameras_case([camera_view(i) for i in range(3)] + [camera_view(0, name="ghost.png")],
                                          ["ghost.png"]),
    "pose_nan": _cameras_case([camera_view(0), camera_view(1, c2w=_set(c2w(1), 0, 3, float("nan"))),
                               camera_view(2)], ["img_1.png", "c2w", "NaN"]),
    "pose_inf": _cameras_case([camera_view(0), camera_view(1, c2w=_set(c2w(1), 1, 1, float("inf"))),
                               camera_view(2)], ["img_1.png", "c2w", "Inf"]),
    "K_nan": _cameras_case([camera_view(0), camera_view(1), camera_view(2, K=_set(K, 0, 2, float("nan")))],
                           ["img_2.png", "K ", "NaN"]),
    "K_inf": _cameras_case([camera_view(0), camera_view(1, K=_set(K, 1, 1, float("-inf"))), camera_view(2)],
                           ["img_1.png", "K ", "Inf"]),
    "focal_zero": _cameras_case([camera_view(0), camera_view(1, K=_set(K, 0, 0, 0.0)), camera_view(2)],
                                ["img_1.png", "fx=0"]),
    "focal_negative": _cameras_case([camera_view(0), camera_view(1), camera_view(2, K=_set(K, 1, 1, -100.0))],
                                    ["img_2.png", "fy=-100"]),
    "rotation_with_scale": _cameras_case([camera_view(0), camera_view(1, c2w=_scaled.tolist()), camera_view(2)],
                                         ["img_1.png", "orthonormal"]),
    "depth_nan": _depth_case("img_1.npy", np.where(np.eye(H // 2, W // 2, dtype=bool), np.nan, _depth),
                             ["NaN"]),
    "depth_inf": _depth_case("img_2.npy", np.where(np.eye(H // 2, W // 2, dtype=bool), np.inf, _depth),
                             ["Inf"]),
    "depth_all_zero": _depth_case("img_1.npy", np.zeros_like(_depth), ["img_1.png", "all values are 0"]),
    "depth_other_aspect": _depth_case("img_0.npy", np.full((70, 70), 2.0, np.float32),
                                      ["img_0.png", "70x70", f"{W}x{H}", "aspect"]),
    "out_not_writable": _out_under_a_file,
    "missing_checkpoint": _missing_checkpoint,
}


@pytest.fixture(scope="module")
def bad_runs(tmp_path_factory, tiny_model_dir):
    """Every BAD_INPUTS case, two at a time (each run is mostly interpreter start-up):
    {case: (its folder, --out, needles, folder state before the run, Run)}."""
    jobs = {}
    for case, setup in BAD_INPUTS.items():
        tmp = tmp_path_factory.mktemp(case)
        args, needles = setup(tmp)
        out = tmp / "blocker" / "out" if case == "out_not_writable" else tmp / "out"
        model = "/nonexistent/dir" if case == "missing_checkpoint" else tiny_model_dir
        jobs[case] = (tmp, out, needles, tree_state(tmp), [*args, "--out", out, "--formats", "points", *FAST], model)
    with ThreadPoolExecutor(max_workers=2) as pool:
        runs = {case: pool.submit(run_cli, *job[4], model=job[5]) for case, job in jobs.items()}
    return {case: (*jobs[case][:4], runs[case].result()) for case in jobs}


@pytest.mark.parametrize("case", list(BAD_INPUTS))
def test_bad_input_is_refused_cleanly(bad_runs, case):
    tmp, out, needles, before, r = bad_runs[case]
    assert r.code != 0, f"{case}: exit 0\n{r.output}"
    assert "Traceback" not in r.output, r.output
    assert "error: " in r.stderr, r.output
    for needle in needles:
        assert str(needle) in r.output, f"{case}: the message does not name {str(needle)!r}:\n{r.output}"
    assert not out.exists(), f"{case}: an output folder was left"
    assert partials(out.parent if out.parent.is_dir() else tmp) == [], f"{case}: a partial folder was left"
    assert tree_state(tmp) == before, f"{case}: input files changed or files were left behind"


def test_bad_input_with_json_progress_reports_a_json_error(tmp_path, tiny_model_dir):
    args, needles = _non_image_in_folder(tmp_path)
    r = run_cli(*args, "--out", tmp_path / "out", "--json-progress", *FAST, model=tiny_model_dir)
    assert r.code != 0
    last = json.loads(r.stdout.strip().splitlines()[-1])
    assert str(needles[0]) in last["error"] and last["type"], last
    assert not (tmp_path / "out").exists() and partials(tmp_path) == []


def test_huge_image_refused_from_its_header(tmp_path, tiny_model_dir):
    huge = tmp_path / "huge.png"
    Image.new("1", (20000, 20000)).save(huge)  # 1-bit, about 50 kB on disk; 400 M pixels decoded
    assert huge.stat().st_size < 1_000_000
    (tmp_path / "empty").mkdir()
    before = tree_state(tmp_path)
    baseline = run_cli(tmp_path / "empty", "--out", tmp_path / "out", *FAST, model=tiny_model_dir)
    r = run_cli(huge, "--out", tmp_path / "out", *FAST, model=tiny_model_dir)
    assert r.code != 0
    assert str(huge) in r.output and "too large" in r.output, r.output
    # Decoding would need at least 400 MB for the 8-bit plane alone: the refusal must come before it.
    assert r.peak_rss_mb < baseline.peak_rss_mb + 150, (r.peak_rss_mb, baseline.peak_rss_mb)
    assert not (tmp_path / "out").exists() and partials(tmp_path) == []
    assert tree_state(tmp_path) == before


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
