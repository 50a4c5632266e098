"""A batch job with --refine-cameras on a Movie Clip (issue 15): the clip of a shot with a known radial
lens gets the solved distortion on its tracking camera, saved with it in --out, and a CG cube rendered
through a solved camera and Blender's own Movie Distortion node (the solved clip) lands on the plate.

Frames: the plane shot of tests/plane_shot.py (480x270, f = 420 px, centred principal point) through
the radial lens K1, K2 (on coordinates normalised by f), written by the worker Python. Scene cameras at
the true poses are the priors: OpenCV world = Blender world, camera axes by camera_math.blender_from_cv,
so the solve lands in the true frame. Pixels: (u, v) from the image's top-left corner, pixel (i, j)
covering [i, i+1] x [j, j+1] (K's convention). The cube is 1 unit, on the plane z = 5 (world units).
"""

import itertools
import json
import os
import re
import subprocess

import bpy
import numpy as np
import pytest
from mathutils import Matrix

from addon import MODULE, REPO, addon_module

WORKER = os.environ.get("WORLDMIRROR_PYTHON", "")
K1, K2 = -0.1, 0.0  # the plate's lens: corners of the frame move 12 px inwards
WRITE_FRAMES = """
import json, sys
import cv2
from plane_shot import K, plane_shot
images, c2w, _ = plane_shot(k1=float(sys.argv[2]), k2=float(sys.argv[3]))
for i, image in enumerate(images):
    cv2.imwrite(f"{sys.argv[1]}/frame_{i + 1:04d}.png", cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
print(json.dumps({"K": K.tolist(), "c2w": c2w.tolist()}))
"""
CUBE = np.array([[0.6, 0.1, 4.0], [1.6, 1.1, 5.0]])  # (min, max) corner, OpenCV world: lower right in frame_0002.png
VIEW = 1  # the solved view camera the cube is rendered through (frame_0002.png)
MARKER = 0.025  # marker sphere radius, world units (about 2.6 px in the image)


@pytest.fixture(scope="module")
def plate(tmp_path_factory):
    """(folder of frame_0001.png ... frame_0005.png, K [3,3], c2w [5,4,4] OpenCV camera-to-world)."""
    folder = tmp_path_factory.mktemp("plate")
    run = subprocess.run([WORKER, "-c", WRITE_FRAMES, str(folder), str(K1), str(K2)], cwd=REPO / "tests",
                         env=dict(os.environ, PYTHONPATH=str(REPO)), check=True, capture_output=True, text=True)
    shot = json.loads(run.stdout.splitlines()[-1])
    return folder, np.array(shot["K"]), np.array(shot["c2w"])


@pytest.fixture(scope="module")
def solved(addon, plate, tmp_path_factory):
    """The --out .blend of ``batch.main`` on the clip "Plate" of an opened shot.blend whose cameras
    "Prior 1" ... "Prior 5" stand at the true poses (their lens, Blender's default 50 mm = 667 px,
    goes unused: --no-use-lenses), with the bundled demo model."""
    folder, _, c2w = plate
    tmp = tmp_path_factory.mktemp("solve")
    bpy.ops.wm.read_homefile(use_empty=True)
    scene = bpy.context.scene
    scene.render.resolution_x, scene.render.resolution_y, scene.render.resolution_percentage = 480, 270, 100
    scene.active_clip = bpy.data.movieclips.load(str(folder / "frame_0001.png"))  # a user: saved with the file
    scene.active_clip.name = "Plate"
    blender_from_cv = addon_module("camera_math").blender_from_cv
    names = []
    for i, pose in enumerate(c2w):
        camera = bpy.data.objects.new(f"Prior {i + 1}", bpy.data.cameras.new(f"Prior {i + 1}"))
        scene.collection.objects.link(camera)
        camera.matrix_world = Matrix(blender_from_cv(pose).tolist())
        names.append(camera.name)
    bpy.ops.wm.save_as_mainfile(filepath=str(tmp / "shot.blend"))
    bpy.ops.wm.open_mainfile(filepath=str(tmp / "shot.blend"))  # as ``blender -b shot.blend``
    prefs = bpy.context.preferences.addons[MODULE].preferences
    saved, prefs.model_source = prefs.model_source, "BUNDLED"
    try:
        code = addon_module("batch").main(
            ["--clip", "Plate", "--priors-from-cameras", ",".join(names), "--no-use-lenses", "--refine-cameras",
             "--lens", "RADIAL", "--out", str(tmp / "solved.blend"), "--python-exe", WORKER])
    finally:
        prefs.model_source = saved
    assert code == 0
    return tmp / "solved.blend"


def opened_root(path):
    """Open ``path``; its one reconstruction root."""
    bpy.ops.wm.open_mainfile(filepath=str(path))
    (root,) = [o for o in bpy.data.objects if o.get("wm_role") == "root"]
    return root


@pytest.mark.edges
def test_batch_on_a_clip_saves_the_solved_distortion(solved):
    root = opened_root(solved)
    settings, clip = bpy.context.scene.worldmirror, bpy.data.movieclips["Plate"]
    assert settings.source == "CLIP" and settings.clip == clip
    solve = addon_module("scene_model").metadata(root)["solve"]
    assert "error" not in solve and solve["frames_solved"] == 5, solve
    camera = clip.tracking.camera
    assert camera.distortion_model == "POLYNOMIAL" and solve["lens"]["model"] == "RADIAL"
    assert (camera.k1, camera.k2) == pytest.approx((solve["distortion"]["k1"], solve["distortion"]["k2"]), abs=1e-7)
    assert camera.k1 == pytest.approx(K1, abs=0.003)  # measured: -0.10030 on 4.2 and 5.3
    assert camera.k2 == pytest.approx(K2, abs=0.01) and camera.k3 == 0.0  # measured: k2 -0.0019
    assert camera.focal_length_pixels == pytest.approx(420.0, rel=0.003)  # measured: 420.04 px on 4.2 and 5.3
    bpy.ops.wm.open_mainfile(filepath=str(solved.with_name("shot.blend")))
    assert bpy.data.movieclips["Plate"].tracking.camera.k1 == 0.0  # the opened file stays as it was


def blobs(mask):
    """Labels of the 8-connected regions of a boolean [H, W] mask (0 outside it)."""
    height, width = mask.shape
    label = np.where(mask, np.arange(1, mask.size + 1).reshape(mask.shape), 0)
    while True:
        padded = np.pad(label, 1)
        grown = np.max([padded[dy:dy + height, dx:dx + width] for dy in range(3) for dx in range(3)], axis=0) * mask
        if np.array_equal(grown, label):
            return label
        label = grown


def marker_centres(path):
    """(u, v) [N, 2] of the green markers' brightness-weighted centroids in the EXR render at ``path``."""
    image = bpy.data.images.load(str(path))
    width, height = image.size
    pixels = np.empty(width * height * 4, np.float32)
    image.pixels.foreach_get(pixels)
    bpy.data.images.remove(image)
    green = pixels.reshape(height, width, 4)[::-1, :, 1]  # rows from the top
    label = blobs(green > 0.02)
    v, u = np.mgrid[:height, :width] + 0.5
    return np.array([np.array([(green * u)[label == k].sum(), (green * v)[label == k].sum()]) / green[label == k].sum()
                     for k in np.unique(label[label > 0])])


def corner_errors(found, truth):
    """Distance (px) from each true corner to its marker (one marker each, the nearest)."""
    distance = np.linalg.norm(found[:, None] - truth[None], axis=2)
    assert len(found) == len(truth) and sorted(distance.argmin(0)) == list(range(len(found)))
    return distance.min(0)


def emission(name, color):
    material = addon_module("compat").new_node_material(name)
    nodes = material.node_tree.nodes
    nodes.clear()
    shader = nodes.new("ShaderNodeEmission")
    shader.inputs["Color"].default_value = (*color, 1.0)
    material.node_tree.links.new(shader.outputs["Emission"], nodes.new("ShaderNodeOutputMaterial").inputs["Surface"])
    return material


def add_cube(scene, corners, centre):
    """A red cube between CUBE's corners and a green marker sphere for each of ``corners`` [N, 3], slid
    along its ray from the camera ``centre`` to just before the cube's near face (z = 4): it projects onto
    the corner and the cube never hides it."""
    mesh = bpy.data.meshes.new("Cube")
    mesh.from_pydata([tuple(c) for c in itertools.product(*CUBE.T)], [],
                     [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)])
    mesh.materials.append(emission("Cube", (0.3, 0.0, 0.0)))
    scene.collection.objects.link(bpy.data.objects.new("Cube", mesh))
    marker = emission("Marker", (0.0, 1.0, 0.0))
    for corner in corners:
        t = (CUBE[0, 2] - 3 * MARKER - centre[2]) / (corner[2] - centre[2])
        bpy.ops.mesh.primitive_uv_sphere_add(radius=MARKER, location=tuple(centre + t * (corner - centre)))
        bpy.context.active_object.data.materials.append(marker)


def lens_compositor(scene, clip):
    """Render -> Movie Distortion (DISTORT, ``clip``'s tracking camera) -> the composite. 4.2-4.5: the
    scene's own node tree; 5.0: a compositor node group; 5.3: a compositor effect's (it deprecates
    Scene.compositing_node_group)."""
    if bpy.app.version < (5, 0):
        scene.use_nodes = True
        tree = scene.node_tree
        tree.nodes.clear()
        output = tree.nodes.new("CompositorNodeComposite")
    else:
        tree = bpy.data.node_groups.new("Lens", "CompositorNodeTree")
        tree.interface.new_socket("Image", in_out="OUTPUT", socket_type="NodeSocketColor")
        output = tree.nodes.new("NodeGroupOutput")
        if bpy.app.version >= (5, 3):
            scene.compositor_effects.new("Lens").node_group = tree
        else:
            scene.compositing_node_group = tree
    lens = tree.nodes.new("CompositorNodeMovieDistortion")
    lens.clip = clip
    if bpy.app.version < (5, 0):
        lens.distortion_type = "DISTORT"
    else:  # a menu socket from 5.0
        lens.inputs["Type"].default_value = "Distort"
    tree.links.new(tree.nodes.new("CompositorNodeRLayers").outputs["Image"], lens.inputs["Image"])
    tree.links.new(lens.outputs["Image"], output.inputs[0])


@pytest.mark.edges
def test_a_cube_through_the_solved_camera_and_lens_lines_up_with_the_plate(solved, plate, tmp_path):
    """The cube's visible corners: rendered (Cycles, 16 samples, linear EXR) through the solved view
    camera VIEW and the solved clip's Movie Distortion node, against their true projections in the
    plate (true pose, K and lens). Measured: the node is exact on the edges (4.2.23, 5.3.1); on 4.5.17
    and 5.0.1 it moves its whole output by (-1, +1) px, and this test fails there at 1.4 px."""
    _, K, c2w = plate
    root = opened_root(solved)
    scene = bpy.context.scene
    camera = addon_module("scene_model").view_cameras(root)[VIEW]
    assert camera["wm_view_name"] == "frame_0002.png"
    for obj in scene.objects:
        obj.hide_render = True  # the reconstruction's points, meshes and splats
    addon_module("build.cameras").apply_camera_to_scene(scene, camera)
    centre = np.array(camera.matrix_world)[:3, 3]  # the solved camera's (the prior's, which the solve keeps)
    corners = np.array(list(itertools.product(*CUBE.T)))
    visible = (((corners == CUBE[0]) & (centre < CUBE[0])) | ((corners == CUBE[1]) & (centre > CUBE[1]))).any(1)
    assert visible.sum() == 7  # three faces in view
    add_cube(scene, corners[visible], centre)
    lens_compositor(scene, bpy.data.movieclips["Plate"])
    scene.render.engine = "CYCLES"
    scene.cycles.device, scene.cycles.samples, scene.cycles.use_denoising = "CPU", 16, False
    scene.render.image_settings.file_format, scene.render.image_settings.color_depth = "OPEN_EXR", "32"

    in_camera = (np.linalg.inv(c2w[VIEW]) @ np.c_[corners[visible], np.ones(visible.sum())].T)[:3].T
    distort = addon_module("core").geometry.distort_radial
    truth = distort(in_camera[:, :2] / in_camera[:, 2:], K1, K2) * K[0, 0] + K[:2, 2]
    errors = {}
    for composite in (True, False):
        scene.render.use_compositing = composite
        scene.render.filepath = str(tmp_path / f"cube-{composite}.exr")
        bpy.ops.render.render(write_still=True)
        errors[composite] = corner_errors(marker_centres(scene.render.filepath), truth)
    assert errors[True].mean() < 0.25, errors  # measured: 0.04 px on 4.2 and 5.3 (at most 0.06 px)
    assert errors[False].mean() > 2.5, errors  # measured: 3.5 px on 4.2 and 5.3 (0.5 to 9.4 px), no lens


def test_batch_refuses_bad_clip_options_before_the_job(addon, empty_scene, tmp_path, capsys):
    """Exactly one of --input and --clip; a clip not in the file (the message lists those there), a clip
    whose file is gone, an export folder inside the clip's frames: refused before the job, nothing written."""
    batch = addon_module("batch")
    folder = tmp_path / "plate"
    folder.mkdir()
    image = bpy.data.images.new("frame", 64, 36)
    image.file_format, image.filepath_raw = "PNG", str(folder / "frame_0001.png")
    image.save()
    bpy.data.movieclips.load(image.filepath_raw).name = "Plate"
    out = ["--out", str(tmp_path / "x.blend")]
    unknown = r"^--clip 'Plat': no Movie Clip of that name in this file \(its clips: 'Plate'\)$"
    with pytest.raises(ValueError, match=unknown):
        batch.main(["--clip", "Plat", *out])
    with pytest.raises(ValueError, match=re.escape(f"--export-dir {folder / 'sub'} is inside the input {folder};")):
        batch.main(["--clip", "Plate", "--export-dir", str(folder / "sub"), *out])
    for argv, message in ((["--clip", "Plate", "--input", str(folder), *out],
                           "argument --input: not allowed with argument --clip"),
                          (out, "one of the arguments --input --clip is required")):
        capsys.readouterr()
        with pytest.raises(SystemExit):
            batch.main(argv)
        assert message in capsys.readouterr().err
    (folder / "frame_0001.png").unlink()
    with pytest.raises(ValueError, match=re.escape(f"--clip 'Plate': its file {folder / 'frame_0001.png'} is missing")):
        batch.main(["--clip", "Plate", *out])
    assert not (tmp_path / "x.blend").exists() and len(bpy.data.objects) == 0 and os.listdir(folder) == []
