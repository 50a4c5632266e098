"""The built extension, installed into a fresh user profile, reconstructs headless with the real
worker and the tiny golden model; failures leave the scene exactly as it was."""

import json
import os
import signal
import subprocess
import threading
import time
from pathlib import Path

import bpy
import numpy as np
import pytest
from bpy_extras.object_utils import world_to_camera_view
from mathutils import Vector

from addon import MODULE, REPO, scene_state
from worldmirror_blender.compat import NATIVE_GAUSSIAN_SPLATS

EXAMPLES = REPO / "examples" / "images"
CAMERAS = json.loads((REPO / "examples" / "cameras.json").read_text())


@pytest.fixture
def scene(addon, empty_scene):
    s = empty_scene.worldmirror
    s.source, s.folder = "FOLDER", str(EXAMPLES)
    empty_scene.frame_start = 1
    return empty_scene


def user_cameras(scene):
    """Cameras as a user would have them: Blender cameras built from the examples' true cameras."""
    cams = []
    scene.render.resolution_x, scene.render.resolution_y = CAMERAS["views"][0]["width"], CAMERAS["views"][0]["height"]
    for view in CAMERAS["views"]:
        data = bpy.data.cameras.new(view["name"])
        K = np.array(view["K"])
        data.sensor_fit, data.sensor_width = "HORIZONTAL", 36.0
        data.lens = K[0, 0] * 36.0 / view["width"]
        obj = bpy.data.objects.new(f"Shot {view['name']}", data)
        obj.matrix_world = [list(r) for r in np.array(view["c2w"]) @ np.diag([1.0, -1, -1, 1])]
        scene.collection.objects.link(obj)
        cams.append(obj)
    return cams


def test_extension_is_installed_from_the_zip(addon):
    assert addon.__name__ == MODULE
    assert Path(addon.__file__).parent != REPO  # the installed copy, not the checkout
    installed = Path(addon.__file__).parent
    assert (installed / "wm_core" / "contract.py").is_file()
    assert (installed / "worldmirror_blender" / "build" / "scene.py").is_file()  # the add-on's build package
    for development_only in ("tests", "tools", "build", "dist", "data", "runs", "wm_core/training",
                             "wm_core/evaluation", "wm_core/bench.py"):
        assert not (installed / development_only).exists(), development_only
    worker = os.environ["WORLDMIRROR_PYTHON"]
    for command, code, said in (("train", 2, "not part of this installation"), ("reconstruct", 0, "--out")):
        run = subprocess.run([worker, "-m", "wm_core", command, "--help"], cwd=installed, capture_output=True,
                             text=True, timeout=120)
        assert run.returncode == code and said in run.stdout + run.stderr, (command, run.stderr)


def test_reconstruct_without_priors_builds_every_output(scene):
    s = scene.worldmirror
    s.import_depth_meshes = True
    assert bpy.ops.worldmirror.reconstruct() == {"FINISHED"}
    root = bpy.data.objects[s.status.removeprefix("done: ")]
    children = {o.name: o for o in root.children_recursive}
    points = children[f"{root.name} Points"]
    for name, domain, kind in (("wm_color", "POINT", "FLOAT_COLOR"), ("wm_confidence", "POINT", "FLOAT"),
                               ("wm_normal", "POINT", "FLOAT_VECTOR"), ("wm_view", "POINT", "INT")):
        attr = points.data.attributes[name]
        assert (attr.domain, attr.data_type) == (domain, kind), name
    modifier = next(m for m in points.modifiers if m.type == "NODES")
    inputs = {i.name for i in modifier.node_group.interface.items_tree if getattr(i, "in_out", "") == "INPUT"}
    assert {"Confidence Threshold", "Point Radius", "Viewport Density"} <= inputs
    splats = children[f"{root.name} Gaussians"]
    assert splats["wm_role"] == "gaussians" and splats.type == ("POINTCLOUD" if NATIVE_GAUSSIAN_SPLATS else "MESH")
    assert json.loads(root["wm_reconstruction"])["num_gaussians"] == len(splats.data.attributes["position"].data) > 0
    cams = sorted((o for o in root.children_recursive if o.get("wm_role") == "view_camera"),
                  key=lambda o: o["wm_view_index"])
    assert len(cams) == 6 and all(c.data.background_images for c in cams)
    assert len([o for o in root.children_recursive if o.name.startswith(f"{root.name} Depth ")]) == 6
    # Without pose priors the root turns the first camera's OpenCV frame into Blender's: the first
    # camera looks along +Y with Z up.
    forward = cams[0].matrix_world.to_3x3() @ Vector((0, 0, -1))
    assert forward.y > 0.999
    # Every imported camera sees the points where the result says they are.
    check_reprojection(scene, root, cams, points)


def check_reprojection(scene, root, cams, points):
    """Pixels lifted through each view's K and pose (from the result) land back on themselves in
    Blender's own projection of the imported camera, after Set Active Camera applied its resolution."""
    rng = np.random.default_rng(0)
    for cam in cams:
        bpy.context.view_layer.objects.active = cam
        assert bpy.ops.worldmirror.set_active_camera() == {"FINISHED"}
        W, H = scene.render.resolution_x, scene.render.resolution_y
        K = np.reshape(cam["wm_K"], (3, 3))
        c2w = np.array(root.matrix_world) @ np.reshape(cam["wm_c2w_cv"], (4, 4))  # scene world
        pixels = rng.uniform([0, 0], [W, H], (50, 2))
        rays = np.linalg.inv(K) @ np.vstack([pixels.T, np.ones(50)])
        world = (c2w[:3, :3] @ (rays * rng.uniform(1, 5, 50)) + c2w[:3, 3:4]).T
        got = np.array([(lambda v: (v.x * W, (1 - v.y) * H))(world_to_camera_view(scene, cam, Vector(q)))
                        for q in world])
        assert np.abs(got - pixels).max() <= 0.01, f"{cam.name}: {np.abs(got - pixels).max()} px"
    assert len(points.data.vertices) > 0


def test_priors_from_scene_cameras_land_on_them(scene):
    cams = user_cameras(scene)
    for c in cams:
        c.select_set(True)
    s = scene.worldmirror
    s.camera_priors = "SELECTED"
    assert bpy.ops.worldmirror.reconstruct() == {"FINISHED"}
    root = bpy.data.objects[s.status.removeprefix("done: ")]
    assert np.allclose(np.array(root.matrix_world), np.eye(4))  # already in the scene's world
    info = json.loads(root["wm_reconstruction"])
    assert info["frame"] == "prior" and info["priors_used"]["poses"] and info["priors_used"]["intrinsics"]
    made = sorted((o for o in root.children_recursive if o.get("wm_role") == "view_camera"),
                  key=lambda o: o["wm_view_index"])
    for mine, theirs in zip(made, sorted(cams, key=lambda o: o.name)):
        assert np.allclose(np.array(mine.matrix_world), np.array(theirs.matrix_world), atol=1e-5)
        assert abs(mine.data.angle_x - theirs.data.angle_x) < 1e-6  # the same lens


@pytest.mark.parametrize("breakage", ["checkpoint", "interpreter", "no torch", "killed"])
def test_worker_failures_leave_the_scene_unchanged(scene, breakage):
    prefs = bpy.context.preferences.addons[MODULE].preferences
    saved = prefs.checkpoint_path, prefs.worker_python
    before = scene_state()
    killer = None
    if breakage == "checkpoint":
        prefs.checkpoint_path = "/nonexistent/checkpoint"
    elif breakage == "interpreter":
        prefs.worker_python = "/nonexistent/python"
    elif breakage == "no torch":
        prefs.worker_python = str(REPO / ".venv-bpy42" / "bin" / "python")
    else:
        killer = threading.Thread(target=kill_worker_when_started, args=(scene.name,), daemon=True)
        killer.start()
    try:
        with pytest.raises(RuntimeError) as err:
            bpy.ops.worldmirror.reconstruct()
    finally:
        prefs.checkpoint_path, prefs.worker_python = saved
    message = str(err.value)
    expected = {"checkpoint": "/nonexistent/checkpoint", "interpreter": "/nonexistent/python",
                "no torch": "lacks the runtime", "killed": "killed"}[breakage]
    assert expected in message, message
    assert scene_state() == before


def kill_worker_when_started(scene_name):
    operators = __import__(f"{MODULE}.worldmirror_blender.operators", fromlist=["_RUNNING"])
    for _ in range(400):
        run = operators._RUNNING.get(scene_name)
        if run is not None:
            time.sleep(0.5)
            run.worker.process.send_signal(signal.SIGKILL)
            return
        time.sleep(0.05)


def test_result_survives_save_and_reopen(scene, tmp_path):
    assert bpy.ops.worldmirror.reconstruct() == {"FINISHED"}
    root_name = scene.worldmirror.status.removeprefix("done: ")
    path = tmp_path / "saved.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(path))
    bpy.ops.wm.read_homefile(use_empty=True)
    bpy.ops.wm.open_mainfile(filepath=str(path))
    root = bpy.data.objects[root_name]
    points = next(o for o in root.children_recursive if o.name.endswith("Points"))
    assert len(points.data.vertices) > 1000 and "wm_confidence" in points.data.attributes
    assert any(m.type == "NODES" and m.node_group for m in points.modifiers)
    assert json.loads(root["wm_reconstruction"])["frame"] == "first_camera"


def test_batch_mode(addon, tmp_path):
    """blender -b scene.blend --python <extension>/worldmirror_blender/batch.py -- ..."""
    bpy.ops.wm.read_homefile(use_empty=True)
    cams = user_cameras(bpy.context.scene)
    names = ",".join(c.name for c in cams)
    scene_file = tmp_path / "scene.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(scene_file))
    before = scene_file.read_bytes()
    prefs = bpy.context.preferences.addons[MODULE].preferences
    batch = Path(addon.__file__).parent / "worldmirror_blender" / "batch.py"
    cmd = [str(REPO / "tools" / "blender"), "-b", str(scene_file), "--python", str(batch), "--",
           "--input", str(EXAMPLES), "--out", str(tmp_path / "result.blend"), "--priors-from-cameras", names,
           "--model", prefs.checkpoint_path, "--python-exe", prefs.worker_python, "--export-dir", str(tmp_path / "export")]
    out = subprocess.run(cmd, capture_output=True, text=True, env=dict(os.environ))
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    assert (tmp_path / "result.blend").is_file()
    assert (tmp_path / "export" / "gaussians.ply").is_file() and (tmp_path / "export" / "cameras.json").is_file()
    assert (tmp_path / "export" / "colmap" / "sparse" / "0" / "images.bin").is_file()
    assert scene_file.read_bytes() == before  # the user's file is untouched
    bad_cmd = [str(tmp_path / "missing") if c == str(EXAMPLES) else c for c in cmd]
    bad = subprocess.run(bad_cmd, capture_output=True, text=True, env=dict(os.environ))
    assert bad.returncode != 0 and "missing" in bad.stderr, bad.stderr[-2000:]


def test_runtime_actions(addon):
    prefs = bpy.context.preferences.addons[MODULE].preferences
    assert bpy.ops.worldmirror.test_runtime() == {"FINISHED"}
    assert prefs.runtime_status.startswith("torch 2.") and "cpu" in prefs.runtime_status
    report = json.loads(prefs.runtime_precision)["cpu"]  # the worker's own probe (wm_core.precision)
    assert f"Auto runs {report['auto']} on the CPU" in prefs.runtime_status
    gather = __import__(f"{MODULE}.worldmirror_blender.gather", fromlist=["estimate"])
    try:
        prefs.precision = "auto"
        assert f"(full model, {report['auto']})" in gather.estimate(2, prefs)  # what will run, not a guess
        prefs.precision = "bf16"
        assert ("bf16 emulated" in gather.estimate(2, prefs)) == (not report["bf16_native"])
        assert gather.model_input_size(prefs) == 518  # the golden tiny model declares none: the official size
        prefs.model_source = "BUNDLED"  # the demo model declares its training size (read without torch)
        assert gather.model_input_size(prefs) == 154
    finally:
        prefs.precision, prefs.model_source = "auto", "CHECKPOINT"
    assert not bpy.app.online_access  # the bpy module is offline: set-up stops before the network
    with pytest.raises(RuntimeError) as err:
        bpy.ops.worldmirror.setup_runtime(base_python="/usr/bin/python3.11")
    message = str(err.value)
    assert "online access is disabled" in message and "-m venv" in message and "worker.txt" in message
    with pytest.raises(RuntimeError, match="accept the licence"):
        bpy.ops.worldmirror.get_model_weights()


def test_import_result_folder_and_gaussian_ply(addon, empty_scene, tmp_path):
    result = tmp_path / "result"
    cmd = [os.environ["WORLDMIRROR_PYTHON"], "-m", "wm_core", "reconstruct", str(EXAMPLES), "--out", str(result),
           "--model", bpy.context.preferences.addons[MODULE].preferences.checkpoint_path, "--formats", "gaussians"]
    subprocess.run(cmd, check=True, capture_output=True, cwd=REPO)
    assert bpy.ops.worldmirror.import_result(filepath=str(result / "result.json")) == {"FINISHED"}
    assert bpy.ops.worldmirror.import_result(filepath=str(result / "gaussians.ply")) == {"FINISHED"}
    splats = [o for o in bpy.data.objects if o.get("wm_role") == "gaussians"]
    sizes = [len(o.data.attributes["position"].data) for o in splats]
    assert len(splats) == 2 and sizes[0] == sizes[1]
    assert {o.type for o in splats} == {"POINTCLOUD" if NATIVE_GAUSSIAN_SPLATS else "MESH"}
    before = scene_state()
    with pytest.raises(RuntimeError, match="no result.json"):
        bpy.ops.worldmirror.import_result(filepath=str(tmp_path))
    assert scene_state() == before


def test_replace_selected_leaves_no_orphans(scene):
    assert bpy.ops.worldmirror.reconstruct() == {"FINISHED"}
    first = bpy.data.objects[scene.worldmirror.status.removeprefix("done: ")]
    counts = {p: len(getattr(bpy.data, p)) for p in ("objects", "meshes", "pointclouds", "cameras", "collections",
                                                     "actions")}
    bpy.context.view_layer.objects.active = first
    scene.worldmirror.replace_selected = True
    assert bpy.ops.worldmirror.reconstruct() == {"FINISHED"}
    roots = [o for o in bpy.data.objects if "wm_reconstruction" in o]
    assert len(roots) == 1  # the old one is gone
    assert {p: len(getattr(bpy.data, p)) for p in counts} == counts  # same amount of data: no orphans


def test_align_to_floor_levels_the_dominant_plane(scene):
    assert bpy.ops.worldmirror.reconstruct() == {"FINISHED"}
    root = bpy.data.objects[scene.worldmirror.status.removeprefix("done: ")]
    points = next(o for o in root.children_recursive if o.name.endswith("Points"))
    n = len(points.data.vertices)
    rng = np.random.default_rng(1)
    plane = np.stack([rng.uniform(-2, 2, n), rng.uniform(-2, 2, n), rng.normal(0, 0.002, n)], 1)
    tilt = np.array([[1, 0, 0], [0, np.cos(0.4), -np.sin(0.4)], [0, np.sin(0.4), np.cos(0.4)]])
    local = (plane @ tilt.T + [0.3, -0.2, 1.5]).astype(np.float32)
    points.data.attributes["position"].data.foreach_set("vector", local.ravel())
    points.data.update()
    bpy.context.view_layer.objects.active = points
    assert bpy.ops.worldmirror.align_to_floor() == {"FINISHED"}
    world = np.array(points.matrix_world)
    z = (local @ world[:3, :3].T + world[:3, 3])[:, 2]
    assert np.median(np.abs(z)) < 0.01  # the floor now lies in z = 0


def test_bundled_demo_model_is_the_default(scene):
    prefs = bpy.context.preferences.addons[MODULE].preferences
    saved = prefs.model_source
    prefs.property_unset("model_source")
    try:
        assert prefs.model_source == "BUNDLED"
        assert bpy.ops.worldmirror.reconstruct() == {"FINISHED"}
    finally:
        prefs.model_source = saved
    root = bpy.data.objects[scene.worldmirror.status.removeprefix("done: ")]
    assert json.loads(root["wm_reconstruction"])["model"] == {"version": "worldmirror-1.0",
                                                               "source": "default (small demo model)"}


def test_gaussians_off_skips_the_gaussian_branch(scene):
    """With the Gaussians output off the worker runs geometry only (the result holds none at all)."""
    scene.worldmirror.import_gaussians = False
    assert bpy.ops.worldmirror.reconstruct() == {"FINISHED"}
    root = bpy.data.objects[scene.worldmirror.status.removeprefix("done: ")]
    info = json.loads(root["wm_reconstruction"])
    assert info["num_gaussians"] == 0 and info["dtype"] in ("bf16", "fp32")
    assert not any(o.name.endswith(" Gaussians") for o in root.children_recursive)
    assert any(o.name.endswith(" Points") for o in root.children_recursive)


class Event:
    """A stand-in for the window manager's event: modal() reads its type only."""

    def __init__(self, type):
        self.type = type


def modal_reconstruct(addon):
    """The Reconstruct operator's own methods on a plain object: background mode has no event loop to
    call modal(), and Python cannot make an operator instance outside an operator call."""
    cls = addon.worldmirror_blender.operators.WORLDMIRROR_OT_reconstruct
    methods = {name: getattr(cls, name) for name in ("_begin", "_start", "_on_event", "_end", "modal")}
    driver = type("ModalReconstruct", (), methods)()
    driver.python_exe, driver.cameras, driver.reports = "", "", []
    driver.report = lambda kind, message: driver.reports.append((kind, message))
    return driver


def tick_until_done(driver, on_tick=lambda: None, timeout=300):
    """TIMER events to ``driver.modal`` until it stops running; (its result, the progress seen)."""
    progress, deadline = [], time.monotonic() + timeout
    while (result := driver.modal(bpy.context, Event("TIMER"))) == {"RUNNING_MODAL"}:
        assert time.monotonic() < deadline, "the modal run did not end"
        progress.append(bpy.context.scene.worldmirror.progress)
        on_tick()
        time.sleep(0.05)
    return result, progress


def test_modal_reconstruct_follows_timer_events(addon, scene):
    running = addon.worldmirror_blender.operators._RUNNING
    driver = modal_reconstruct(addon)
    assert driver._begin(bpy.context) and scene.name in running
    assert not bpy.ops.worldmirror.reconstruct.poll()  # one run per scene
    assert driver.modal(bpy.context, Event("MOUSEMOVE")) == {"PASS_THROUGH"}
    result, progress = tick_until_done(driver)
    s = scene.worldmirror
    assert result == {"FINISHED"} and scene.name not in running
    assert progress == sorted(progress) and s.progress == 1.0  # the contract's stages, in order
    assert s.result is not None and s.result["wm_role"] == "root" and s.status == f"done: {s.result.name}"
    assert driver.reports == [({"INFO"}, f"WorldMirror: imported {s.result.name}")]


def test_modal_reconstruct_cancelled_mid_run_leaves_the_scene(addon, scene):
    before = scene_state()
    driver = modal_reconstruct(addon)
    assert driver._begin(bpy.context)

    def cancel_once_running():
        if scene.worldmirror.progress > 0 and bpy.ops.worldmirror.cancel.poll():
            assert bpy.ops.worldmirror.cancel() == {"FINISHED"}

    result, _ = tick_until_done(driver, cancel_once_running)
    assert result == {"CANCELLED"} and scene.worldmirror.status == "cancelled"
    assert scene_state() == before and scene.name not in addon.worldmirror_blender.operators._RUNNING


def test_poll_lists_the_folder_once_per_change(addon, scene, tmp_path, monkeypatch):
    gather = addon.worldmirror_blender.gather
    listed = []
    list_folder = gather.formats.list_folder
    monkeypatch.setattr(gather.formats, "list_folder", lambda folder, *a: listed.append(folder) or list_folder(folder, *a))
    folder = tmp_path / "images"
    folder.mkdir()
    for name in ("view_00.png", "view_01.png"):
        (folder / name).symlink_to(EXAMPLES / name)
    scene.worldmirror.folder = str(folder)  # the update callback drops earlier listings
    for _ in range(5):  # redraws
        assert bpy.ops.worldmirror.reconstruct.poll()
    assert listed == [folder]
    (folder / "view_02.png").symlink_to(EXAMPLES / "view_02.png")
    os.utime(folder, ns=(0, folder.stat().st_mtime_ns + 10**9))  # a later mtime, whatever the clock's resolution
    assert bpy.ops.worldmirror.reconstruct.poll() and len(listed) == 2
    assert len(gather.gather_job(bpy.context).names) == 3 and len(listed) == 3  # the run itself lists afresh
    scene.worldmirror.folder = str(folder)  # set again: listed again
    assert bpy.ops.worldmirror.reconstruct.poll() and len(listed) == 4
