"""Long inputs in the add-on: with Windows on, more views than Max views run as overlapping windows of
Max views (the worker's --window); with it off they are refused before the run, saying how to go on."""

import json
import shutil
import sys

import bpy
import pytest

from addon import MODULE, REPO, addon_module, scene_state

EXAMPLES = REPO / "examples" / "images"


@pytest.fixture
def long_folder(addon, empty_scene, tmp_path):
    """Twelve views: the six examples twice."""
    folder = tmp_path / "views"
    folder.mkdir()
    for i in range(12):
        shutil.copy(EXAMPLES / f"view_{i % 6:02d}.png", folder / f"frame_{i:03d}.png")
    s = empty_scene.worldmirror
    s.source, s.folder, s.max_views = "FOLDER", str(folder), 9
    s.import_gaussians = s.import_depth_meshes = False
    return empty_scene


def test_request_carries_the_window(addon):
    contract = sys.modules[f"{MODULE}.wm_core.contract"]
    args = contract.Request(inputs=["a"], out="o", window=9).arguments()
    assert args[args.index("--window") + 1] == "9"
    assert "--window" not in contract.Request(inputs=["a"], out="o").arguments()


@pytest.mark.edges
def test_windows_off_refuses_and_on_runs_windows_of_max_views(long_folder, tmp_path):
    gather = addon_module("gather")
    s = long_folder.worldmirror
    s.use_windows = False
    before = scene_state()
    with pytest.raises(RuntimeError, match="12 views exceed Max views \\(9\\); raise it, use a stride or turn Windows on"):
        bpy.ops.worldmirror.reconstruct()
    assert scene_state() == before
    s.use_windows = True
    job = gather.gather_job(bpy.context)
    request = gather.reconstruct_request(bpy.context, job, tmp_path / "out", None)
    assert request.window == 9 and request.max_views == 9
    s.max_views = 8  # windows share 8 views: they must hold more
    with pytest.raises(gather.GatherError, match="exceed Max views"):
        gather.gather_job(bpy.context)
    s.max_views = 9
    assert bpy.ops.worldmirror.reconstruct() == {"FINISHED"}
    root = bpy.data.objects[s.status.removeprefix("done: ")]
    assert len(json.loads(root["wm_reconstruction"])["names"]) == 12
    cameras = [o for o in root.children_recursive if o.get("wm_role") == "view_camera"]
    assert len(cameras) == 12 and bpy.context.preferences.addons[MODULE]
