"""The Poisson mesh in Blender: Reconstruct with Mesh ticked builds it under the root, coloured by
``wm_color`` with a material that shows it; importing a result folder builds exactly its mesh.ply;
failures (one view, a broken mesh.ply) leave the scene as it was."""

import os
import shutil
import subprocess

import bpy
import numpy as np
import pytest

from addon import MODULE, REPO, scene_state
from worldmirror_blender.build.points import srgb_to_linear
from worldmirror_blender.core import exporters

EXAMPLES = REPO / "examples" / "images"


@pytest.fixture
def scene(addon, empty_scene):
    s = empty_scene.worldmirror
    s.source, s.folder = "FOLDER", str(EXAMPLES)
    s.import_gaussians, s.import_mesh, s.mesh_depth = False, True, 6
    return empty_scene


@pytest.fixture
def demo_model():
    """The bundled demo model (the tiny golden model's normals are random: no surface to make)."""
    prefs = bpy.context.preferences.addons[MODULE].preferences
    saved = prefs.model_source
    prefs.model_source = "BUNDLED"
    yield
    prefs.model_source = saved


def mesh_objects(root):
    return [o for o in root.children_recursive if o.get("wm_role") == "mesh"]


@pytest.mark.edges
def test_reconstruct_with_mesh_builds_it_under_the_root(scene, demo_model):
    scene.worldmirror.mesh_depth = 8  # at 6 the default trim leaves 7 % of the closure (cells of 0.045)
    assert bpy.ops.worldmirror.reconstruct() == {"FINISHED"}
    root = bpy.data.objects[scene.worldmirror.status.removeprefix("done: ")]
    (obj,) = mesh_objects(root)
    assert obj.parent == root and obj.type == "MESH" and np.allclose(np.array(obj.matrix_basis), np.eye(4))
    mesh = obj.data
    assert len(mesh.polygons) > 1000 and all(len(p.vertices) == 3 for p in mesh.polygons)
    colour = mesh.attributes["wm_color"]
    assert (colour.domain, colour.data_type) == ("POINT", "FLOAT_COLOR")
    assert mesh.color_attributes.active_color_name == "wm_color"
    rgba = np.empty(4 * len(mesh.vertices), np.float32)
    colour.data.foreach_get("color", rgba)
    assert 0.0 <= rgba.min() and rgba.max() <= 1.0 and rgba.reshape(-1, 4)[:, :3].std() > 0.01
    (material,) = mesh.materials
    assert any(n.type == "ATTRIBUTE" and n.attribute_name == "wm_color" for n in material.node_tree.nodes)
    # In the result's frame, as the points (tests/cli/test_mesh_cli.py measures how close): inside their box.
    points = next(o for o in root.children_recursive if o.get("wm_role") == "points")
    xyz, surface = (np.array([v.co for v in o.data.vertices]) for o in (points, obj))
    lo, hi = xyz.min(0), xyz.max(0)
    inside = np.all((surface >= lo - 0.05 * (hi - lo)) & (surface <= hi + 0.05 * (hi - lo)), axis=1)
    assert inside.mean() > 0.99


@pytest.mark.edges
def test_mesh_on_one_view_fails_and_leaves_the_scene(scene, demo_model, tmp_path):
    one = tmp_path / "one"
    one.mkdir()
    shutil.copy(EXAMPLES / "view_00.png", one)
    scene.worldmirror.folder = str(one)
    before = scene_state()
    with pytest.raises(RuntimeError, match="a mesh needs 2 or more views, got 1"):
        bpy.ops.worldmirror.reconstruct()
    assert scene_state() == before


def test_import_builds_the_folders_mesh_and_a_broken_one_changes_nothing(addon, empty_scene, tmp_path):
    result = tmp_path / "result"
    cmd = [os.environ["WORLDMIRROR_PYTHON"], "-m", "wm_core", "reconstruct", str(EXAMPLES), "--out", str(result),
           "--no-gaussians", "--mesh", "--mesh-depth", "6", "--formats"]
    subprocess.run(cmd, check=True, capture_output=True, cwd=REPO)  # the bundled demo model
    vertices, faces, colors = exporters.read_mesh_ply(result / "mesh.ply")
    assert bpy.ops.worldmirror.import_result(filepath=str(result / "result.json")) == {"FINISHED"}
    (root,) = [o for o in bpy.data.objects if o.get("wm_role") == "root"]
    mesh = mesh_objects(root)[0].data
    got = np.empty(3 * len(mesh.vertices), np.float32)
    mesh.attributes["position"].data.foreach_get("vector", got)
    assert np.array_equal(got.reshape(-1, 3), vertices)
    corners = np.empty(3 * len(mesh.polygons), np.int32)
    mesh.attributes[".corner_vert"].data.foreach_get("value", corners)
    assert np.array_equal(corners.reshape(-1, 3), faces)
    rgba = np.empty(4 * len(mesh.vertices), np.float32)
    mesh.attributes["wm_color"].data.foreach_get("color", rgba)
    assert np.allclose(rgba.reshape(-1, 4)[:, :3], srgb_to_linear(colors / 255.0), atol=1e-6)
    assert len({tuple(sorted(e.vertices)) for e in mesh.edges}) == len(mesh.edges) > len(faces)  # edges built

    broken = tmp_path / "broken"
    shutil.copytree(result, broken)
    (broken / "mesh.ply").write_bytes((broken / "mesh.ply").read_bytes()[:-5])
    before = scene_state()
    with pytest.raises(RuntimeError, match="mesh.ply: truncated"):
        bpy.ops.worldmirror.import_result(filepath=str(broken / "result.json"))
    assert scene_state() == before
