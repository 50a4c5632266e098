"""The camera solve in the add-on (issue 15): the Refine cameras setting becomes the worker's
--refine-cameras (with the lens model and window), a batch job with --refine-cameras builds cameras
with the solved lens and a root that records the solve, and a Movie Clip source gets the solved lens
on its tracking camera. Frames: the textured plane of tests/plane_shot.py (written by the worker
Python, which has OpenCV), reconstructed with the bundled demo model."""

import json
import os
import subprocess
import sys
from pathlib import Path

import bpy
import numpy as np
import pytest

from addon import MODULE, REPO, addon_module

WORKER = os.environ.get("WORLDMIRROR_PYTHON", "")
WRITE_FRAMES = """
import sys
import cv2
from plane_shot import plane_shot
images, _, _ = plane_shot()
for i, image in enumerate(images[:3]):
    cv2.imwrite(f"{sys.argv[1]}/frame_{i + 1:04d}.png", cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
"""
PARSE = """
import json, sys
from wm_core.cli import build_parser
parser = build_parser()
args = parser.parse_args(sys.argv[1:])
lens = next(a for a in parser._actions if a.dest == "lens")
print(json.dumps({"refine_cameras": args.refine_cameras, "lens": args.lens, "solve_window": args.solve_window,
                  "nodal": args.nodal, "lens_choices": list(lens.choices)}))
"""


@pytest.fixture
def bundled(addon):
    """The bundled demo model for the test (the preference restored after)."""
    prefs = bpy.context.preferences.addons[MODULE].preferences
    saved = prefs.model_source
    prefs.model_source = "BUNDLED"
    yield prefs
    prefs.model_source = saved


@pytest.fixture(scope="module")
def plane_frames(tmp_path_factory):
    """Three frames of the plane shot (480x270) as frame_0001.png ... frame_0003.png."""
    folder = tmp_path_factory.mktemp("plane")
    subprocess.run([WORKER, "-c", WRITE_FRAMES, str(folder)], cwd=REPO / "tests", check=True, capture_output=True)
    return folder


def cli_parse(arguments):
    """What the worker's own CLI parser makes of ``arguments`` (after ``reconstruct``)."""
    run = subprocess.run([WORKER, "-c", PARSE, *arguments], cwd=REPO, capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr[-2000:]
    return json.loads(run.stdout.splitlines()[-1])


def test_request_arguments_carry_the_solve_options(addon):
    contract = sys.modules[f"{MODULE}.wm_core.contract"]
    plain = contract.Request(inputs=["a.png"], out="out").arguments()
    assert not {"--refine-cameras", "--lens", "--solve-window"} & set(plain)
    assert contract.Request(inputs=["a.png"], out="out", lens="OPENCV", solve_window=3).arguments() == plain
    refined = contract.Request(inputs=["a.png"], out="out", refine_cameras=True).arguments()
    assert refined == [*plain, "--refine-cameras"]  # the CLI's lens and window defaults
    full = contract.Request(inputs=["a.png"], out="out", refine_cameras=True, lens="OPENCV", solve_window=3)
    assert full.arguments() == [*plain, "--refine-cameras", "--lens", "OPENCV", "--solve-window", "3"]
    assert contract.Request(inputs=["a.png"], out="out", nodal=True).arguments() == plain  # with the solve only
    assert contract.Request(inputs=["a.png"], out="out", refine_cameras=True, nodal=True).arguments() == \
        [*plain, "--refine-cameras", "--nodal"]
    assert contract.Request(inputs=["a.png"], out="out", refine_cameras=True, nodal=False).arguments() == \
        [*plain, "--refine-cameras", "--no-nodal"]


def test_refine_cameras_setting_reaches_the_worker_command_line(addon, empty_scene, plane_frames, tmp_path):
    gather, worker = addon_module("gather"), addon_module("worker")
    s = empty_scene.worldmirror
    assert s.refine_cameras is False and s.solve_lens == "RADIAL" and s.solve_window == 5  # the defaults
    assert s.solve_motion == "AUTO"
    s.source, s.folder = "FOLDER", str(plane_frames)
    job = gather.gather_job(bpy.context)

    def command():
        request = gather.reconstruct_request(bpy.context, job, tmp_path / "result", None)
        return worker.reconstruct_command(Path(WORKER), request)

    assert "--refine-cameras" not in command()
    s.refine_cameras = True
    cmd = command()
    assert cli_parse(cmd[cmd.index("reconstruct") + 1:cmd.index("--json-progress")])["nodal"] is None  # detected
    s.solve_motion = "FREE"
    cmd = command()
    assert cli_parse(cmd[cmd.index("reconstruct") + 1:cmd.index("--json-progress")])["nodal"] is False
    s.solve_lens, s.solve_window, s.solve_motion = "OPENCV", 3, "NODAL"
    cmd = command()
    assert cmd[cmd.index("--lens") + 1] == "OPENCV" and cmd[cmd.index("--solve-window") + 1] == "3"
    parsed = cli_parse(cmd[cmd.index("reconstruct") + 1:cmd.index("--json-progress")])
    assert (parsed["refine_cameras"], parsed["lens"], parsed["solve_window"], parsed["nodal"]) == (True, "OPENCV", 3, True)
    # The setting, the batch option and the CLI offer the same lens models.
    items = empty_scene.worldmirror.bl_rna.properties["solve_lens"].enum_items.keys()
    assert sorted(items) == sorted(addon_module("batch").LENS_MODELS) == sorted(parsed["lens_choices"])
    # Saved in the .blend with the scene.
    path = tmp_path / "settings.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(path))
    bpy.ops.wm.read_homefile(use_empty=True)
    bpy.ops.wm.open_mainfile(filepath=str(path))
    s = bpy.context.scene.worldmirror
    assert (s.refine_cameras, s.solve_lens, s.solve_window, s.solve_motion) == (True, "OPENCV", 3, "NODAL")


def view_lenses_match_the_solve(root, solve):
    """Every view camera's lens (mm) is the solved focal: lens = f_px * sensor_width / width."""
    scene_model = addon_module("scene_model")
    cameras = scene_model.view_cameras(root)
    assert len(cameras) == len(solve["frame_rms_px"]) == 3
    W = solve["lens"]["size"][0]
    for cam in cameras:
        assert cam.data.lens == pytest.approx(solve["lens"]["f"] * cam.data.sensor_width / W, rel=1e-6)
        assert np.reshape(cam["wm_K"], (3, 3))[0, 2] == pytest.approx(solve["lens"]["cx"])
    return cameras


def test_batch_refine_cameras_builds_the_solved_lens(addon, bundled, empty_scene, plane_frames, tmp_path, monkeypatch):
    scene_build = addon_module("build.scene")
    results = []
    original = scene_build.import_reconstruction

    def keep_result(context, result_dir, name, options=scene_build.ImportOptions()):
        """result.json as the worker wrote it, kept before the run's work folder goes."""
        results.append(json.loads((result_dir / "result.json").read_text()))
        return original(context, result_dir, name, options)

    monkeypatch.setattr(scene_build, "import_reconstruction", keep_result)
    argv = ["--input", str(plane_frames), "--out", str(tmp_path / "solved.blend"), "--refine-cameras",
            "--lens", "SIMPLE_PINHOLE", "--solve-window", "2", "--python-exe", WORKER]
    assert addon_module("batch").main(argv) == 0
    ((result,),) = [results]
    solve = result["solve"]
    assert "error" not in solve, solve
    assert solve["lens"]["model"] == "SIMPLE_PINHOLE" and solve["window"] == 2 and solve["frames_solved"] >= 2
    assert abs(solve["lens"]["f"] / 420.0 - 1) < 0.05  # the plane shot's focal (tests/plane_shot.py)
    root = bpy.context.scene.worldmirror.result
    scene_model = addon_module("scene_model")
    assert scene_model.metadata(root)["solve"] == solve
    view_lenses_match_the_solve(root, solve)
    lines = scene_model.solve_summary(root)
    assert lines[0] == f"solve {solve['rms_px']:.2f} px RMS, {solve['frames_solved']}/3 frames"
    worst, rms = solve["worst_frames"][0], solve["frame_rms_px"][solve["worst_frames"][0]]
    assert lines[2].startswith(f"worst: frame_{worst + 1:04d}.png " + ("unsolved" if rms is None else f"{rms:.2f} px"))
    bpy.ops.wm.open_mainfile(filepath=str(tmp_path / "solved.blend"))  # the saved file has it too
    (root,) = [o for o in bpy.data.objects if o.get("wm_role") == "root"]
    assert scene_model.metadata(root)["solve"] == solve
    bpy.ops.wm.read_homefile(use_empty=True)


def test_batch_refuses_a_bad_solve_window(addon, plane_frames, tmp_path):
    with pytest.raises(ValueError, match="--solve-window 0: expected 1 to 64"):
        addon_module("batch").main(["--input", str(plane_frames), "--out", str(tmp_path / "x.blend"),
                                    "--refine-cameras", "--solve-window", "0"])
    assert not (tmp_path / "x.blend").exists()


def test_movie_clip_gets_the_solved_lens(addon, bundled, empty_scene, plane_frames):
    clip = bpy.data.movieclips.load(str(plane_frames / "frame_0001.png"))
    assert clip.source == "SEQUENCE" and tuple(clip.size) == (480, 270)
    camera = clip.tracking.camera
    camera.distortion_model, camera.brown_k1 = "BROWN", 0.2  # a lens the user had: replaced
    s = empty_scene.worldmirror
    s.source, s.clip, s.refine_cameras, s.solve_lens, s.solve_window = "CLIP", clip, True, "SIMPLE_RADIAL", 2
    gather = addon_module("gather")
    assert gather.clip_distortion_warning(clip) and gather.clip_distortion_warning(clip, refine_cameras=True) is None
    assert bpy.ops.worldmirror.reconstruct() == {"FINISHED"}
    root = s.result
    solve = addon_module("scene_model").metadata(root)["solve"]
    assert "error" not in solve and solve["lens"]["model"] == "SIMPLE_RADIAL", solve
    lens, (W, H) = solve["lens"], solve["lens"]["size"]
    assert camera.focal_length_pixels == pytest.approx(lens["f"], rel=1e-6)
    assert camera.focal_length == pytest.approx(lens["f"] * camera.sensor_width / W, rel=1e-5)
    assert tuple(camera.principal_point_pixels) == pytest.approx((lens["cx"], H - lens["cy"]), abs=1e-3)  # y up
    assert camera.pixel_aspect == 1.0
    assert camera.distortion_model == "POLYNOMIAL"
    assert (camera.k1, camera.k2, camera.k3) == pytest.approx((solve["distortion"]["k1"], 0.0, 0.0), abs=1e-7)
    assert solve["distortion"]["k1"] != 0.0
    view_lenses_match_the_solve(root, solve)
    (shot,) = addon_module("scene_model").children_with_role(root, "shot_camera")
    assert shot.data.lens == pytest.approx(lens["f"] * shot.data.sensor_width / W, rel=1e-6)


def test_tracking_camera_settings_of_each_lens_model(addon):
    """OpenCV's lens becomes Blender's Brown model (tangential terms in its own order and y-up frame),
    the radial ones its Polynomial model; a failed solve sets nothing."""
    camera_math = addon_module("camera_math")
    base = {"cx": 250.0, "cy": 100.0, "size": [480, 270]}
    opencv = camera_math.tracking_camera_from_solve(
        {"lens": {"model": "OPENCV", "fx": 400.0, "fy": 440.0, **base},
         "distortion": {"k1": 0.1, "k2": -0.02, "p1": 0.003, "p2": -0.004}})
    assert opencv == {"focal_length_pixels": 400.0, "pixel_aspect": 1.1, "principal_point_pixels": (250.0, 170.0),
                      "distortion_model": "BROWN", "brown_k1": 0.1, "brown_k2": -0.02, "brown_k3": 0.0,
                      "brown_k4": 0.0, "brown_p1": -0.004, "brown_p2": -0.003}
    radial = camera_math.tracking_camera_from_solve(
        {"lens": {"model": "RADIAL", "f": 400.0, **base}, "distortion": {"k1": 0.1, "k2": -0.02, "p1": 0, "p2": 0}})
    assert radial["distortion_model"] == "POLYNOMIAL" and (radial["k1"], radial["k2"], radial["k3"]) == (0.1, -0.02, 0)
    with pytest.raises(ValueError, match="did not run"):
        camera_math.tracking_camera_from_solve({"error": "no track is seen in two or more frames"})


def test_a_clip_of_another_size_keeps_its_tracking_camera(addon, empty_scene, plane_frames):
    clip = bpy.data.movieclips.load(str(plane_frames / "frame_0001.png"))
    before = (clip.tracking.camera.focal_length_pixels, tuple(clip.tracking.camera.principal_point_pixels))
    solve = {"lens": {"model": "RADIAL", "f": 900.0, "cx": 320.0, "cy": 240.0, "size": [640, 480]},
             "distortion": {"k1": 0.1, "k2": 0.0, "p1": 0.0, "p2": 0.0}}
    with pytest.raises(ValueError, match="is 480x270 but the solved frames are 640x480"):
        addon_module("build.cameras").set_tracking_camera(clip, solve)
    camera = clip.tracking.camera
    assert (camera.focal_length_pixels, tuple(camera.principal_point_pixels)) == before and camera.k1 == 0.0


def test_a_solve_that_cannot_run_is_reported_on_the_root(addon, bundled, empty_scene, tmp_path):
    """Frames with nothing to track: the import goes on with the model's cameras, the operator warns
    and the root records why (the panel's lines)."""
    folder = tmp_path / "flat"
    folder.mkdir()
    image = bpy.data.images.new("flat", 160, 120)
    image.pixels.foreach_set(np.full(160 * 120 * 4, 0.5, np.float32))
    image.file_format = "PNG"
    for i in range(3):
        image.filepath_raw = str(folder / f"flat_{i}.png")
        image.save()
    bpy.data.images.remove(image)
    s = empty_scene.worldmirror
    s.source, s.folder, s.refine_cameras = "FOLDER", str(folder), True
    assert bpy.ops.worldmirror.reconstruct() == {"FINISHED"}
    scene_model = addon_module("scene_model")
    solve = scene_model.metadata(s.result)["solve"]
    assert "no track is seen in two or more frames" in solve["error"]
    lines = scene_model.solve_summary(s.result)
    assert lines == [f"camera solve failed: {solve['error']}", "the cameras are the model's"]
    assert len(scene_model.view_cameras(s.result)) == 3
