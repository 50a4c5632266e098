"""Tests of the developer tools: the tools/blender launcher, the extension manifest and the
example renders. Each launcher call runs in its own process (bpy imports once per process)."""

import json
import os
import struct
import subprocess
import zipfile
from pathlib import Path

from paths import REPO

LAUNCHER = REPO / "tools" / "blender"


def blender(*args, cwd=REPO):
    """Run tools/blender (the bpy emulation, even if $BLENDER is set) and capture its output."""
    env = {key: value for key, value in os.environ.items() if key != "BLENDER"}
    return subprocess.run([str(LAUNCHER), *args], cwd=cwd, env=env, capture_output=True,
                          text=True, timeout=300)


def write_script(path, source):
    """Write a Python script and return its path as a string."""
    path.write_text(source)
    return str(path)


def test_script_sees_args_after_double_dash_in_background(tmp_path):
    script = write_script(tmp_path / "args.py", (
        "import json, sys, bpy\n"
        "print(json.dumps({'args': sys.argv[sys.argv.index('--') + 1:],\n"
        "                  'argv0': sys.argv[0], 'background': bpy.app.background,\n"
        "                  'name': __name__}))\n"))
    result = blender("-b", "--factory-startup", "--python", script, "--", "a", "b")
    assert result.returncode == 0, result.stderr
    seen = json.loads(result.stdout.strip().splitlines()[-1])
    assert seen["args"] == ["a", "b"]
    assert Path(seen["argv0"]).name == "blender"
    assert seen["background"] is True
    assert seen["name"] == "__main__"


def test_uncaught_error_exits_with_python_exit_code_else_zero(tmp_path):
    script = write_script(tmp_path / "fails.py", "raise ValueError('boom')\n")
    with_code = blender("-b", "--python-exit-code", "3", "--python", script)
    assert with_code.returncode == 3
    assert "ValueError: boom" in with_code.stderr
    without_code = blender("-b", "--python", script)
    assert without_code.returncode == 0
    assert "ValueError: boom" in without_code.stderr


def test_sys_exit_code_propagates(tmp_path):
    script = write_script(tmp_path / "exits.py", "import sys\nsys.exit(5)\n")
    assert blender("-b", "--python", script).returncode == 5


def test_unsupported_option_is_an_error():
    result = blender("-b", "--no-such-option")
    assert result.returncode == 1
    assert "unsupported option '--no-such-option'" in result.stderr


def test_opens_blend_file_given_before_script(tmp_path):
    blend = tmp_path / "saved.blend"
    save = write_script(tmp_path / "save.py", (
        "import sys, bpy\n"
        "bpy.ops.wm.read_homefile(use_empty=True)\n"
        "bpy.ops.mesh.primitive_cube_add()\n"
        "bpy.context.active_object.name = 'SavedCube'\n"
        "bpy.ops.wm.save_as_mainfile(filepath=sys.argv[sys.argv.index('--') + 1])\n"))
    assert blender("-b", "--python", save, "--", str(blend)).returncode == 0
    show = write_script(tmp_path / "show.py",
                        "import bpy\nprint(sorted(bpy.data.objects.keys()))\n")
    result = blender("-b", str(blend), "--python", show)
    assert result.returncode == 0, result.stderr
    assert "['SavedCube']" in result.stdout


def test_manifest_validates():
    result = blender("--command", "extension", "validate", ".")
    assert result.returncode == 0, result.stdout + result.stderr


def test_extension_build_ships_add_on_without_dev_files(tmp_path):
    result = blender("--command", "extension", "build", "--source-dir", str(REPO),
                     "--output-dir", str(tmp_path))
    assert result.returncode == 0, result.stdout + result.stderr
    (archive,) = tmp_path.glob("*.zip")
    names = zipfile.ZipFile(archive).namelist()
    assert "blender_manifest.toml" in names
    assert "worldmirror_blender/__init__.py" in names
    assert not [name for name in names if name.startswith(("tests/", "tools/", ".", "examples/"))]


def test_intrinsics_match_blender_projection(tmp_path):
    """K from render_examples.intrinsics reprojects points like world_to_camera_view, for
    every sensor fit, portrait and landscape, lens shift and non-square pixels."""
    script = write_script(tmp_path / "check_k.py", f"""
import sys
sys.path.insert(0, {str(REPO / "tools")!r})
import bpy
from bpy_extras.object_utils import world_to_camera_view
from mathutils import Matrix, Vector
from render_examples import camera_to_world_opencv, intrinsics

scene = bpy.context.scene
camera = scene.camera
camera.location, camera.rotation_euler = (1.0, -6.0, 2.0), (1.2, 0.1, 0.3)
bpy.context.view_layer.update()
points = [Vector((x, y, z)) for x in (-1, 0, 1.5) for y in (-1, 0.5) for z in (0, 1)]
worst = 0.0
for fit in ("AUTO", "HORIZONTAL", "VERTICAL"):
    for width, height, aspect_x, aspect_y in ((518, 392, 1, 1), (300, 500, 1, 1),
                                              (400, 300, 2, 1), (400, 300, 1, 1.5)):
        r = scene.render
        r.resolution_x, r.resolution_y, r.resolution_percentage = width, height, 100
        r.pixel_aspect_x, r.pixel_aspect_y = aspect_x, aspect_y
        camera.data.sensor_fit, camera.data.shift_x, camera.data.shift_y = fit, 0.1, -0.05
        K = Matrix(intrinsics(camera.data, r))
        w2c = Matrix(camera_to_world_opencv(camera)).inverted()
        for point in points:
            ndc = world_to_camera_view(scene, camera, point)
            expected = (ndc.x * width, (1 - ndc.y) * height)
            u, v, w = K @ (w2c @ point.to_4d()).to_3d()
            worst = max(worst, abs(u / w - expected[0]), abs(v / w - expected[1]))
print("worst", worst)
sys.exit(0 if worst < 1e-3 else 1)
""")
    result = blender("-b", "--python-exit-code", "2", "--python", script)
    assert result.returncode == 0, result.stdout + result.stderr


def png_size(path):
    """(width, height) from a PNG's IHDR chunk."""
    return struct.unpack(">II", path.read_bytes()[16:24])


def test_example_views_match_cameras_json():
    cameras = json.loads((REPO / "examples" / "cameras.json").read_text())
    assert cameras["schema"] == 1 and cameras["frame"] == "blender_world_opencv"
    assert [view["name"] for view in cameras["views"]] == [f"view_{i:02d}.png" for i in range(6)]
    images = REPO / "examples" / "images"
    for view in cameras["views"]:
        assert png_size(images / view["name"]) == (view["width"], view["height"]) == (518, 392)
        assert len(view["K"]) == 3 and len(view["c2w"]) == 4
    assert sum(path.stat().st_size for path in images.glob("*.png")) < 2_000_000
