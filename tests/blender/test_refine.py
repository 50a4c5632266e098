"""Refine Gaussians in the add-on (issue 16): Reconstruct with Mesh and Refine Gaussians ticked builds
the mesh and the refined Gaussians under one root that records the refinement; the mesh renders in
Cycles in the colours of the image it was seen in; Cancel while refining imports the Gaussians
refined so far, Cancel again discards the run; failures leave the scene as it was; batch.py --mesh
--refine-gaussians N. Frames: two of examples/images (the refinement's time grows with the views: one
iteration renders one view, and its report scores every view before and after), reconstructed with
the bundled demo model."""

import json
import os
import shutil
import subprocess
from pathlib import Path

import bpy
import numpy as np
import pytest

from addon import MODULE, REPO, addon_module, scene_state
from test_addon import modal_reconstruct, tick_until_done
from worldmirror_blender.build.points import srgb_to_linear

EXAMPLES = REPO / "examples" / "images"
ITERATIONS = 2


@pytest.fixture(scope="module")
def two_views(tmp_path_factory):
    """A folder of view_00.png and view_01.png (links into examples/images)."""
    folder = tmp_path_factory.mktemp("two")
    for name in ("view_00.png", "view_01.png"):
        (folder / name).symlink_to(EXAMPLES / name)
    return folder


@pytest.fixture
def bundled(addon):
    """The bundled demo model for the test (the preference restored after)."""
    prefs = bpy.context.preferences.addons[MODULE].preferences
    saved = prefs.model_source
    prefs.model_source = "BUNDLED"
    yield
    prefs.model_source = saved


def settings(scene, folder, iterations=ITERATIONS, mesh=True):
    s = scene.worldmirror
    s.source, s.folder = "FOLDER", str(folder)
    s.refine_gaussians, s.refine_iterations = True, iterations
    s.import_mesh, s.mesh_depth = mesh, 6
    return s


@pytest.fixture(scope="module")
def refined(addon, two_views, tmp_path_factory):
    """Reconstruct (the operator; synchronous in background mode) with Mesh (depth 6) and Refine
    Gaussians (ITERATIONS) ticked, the bundled demo model: the saved .blend, the root's name."""
    prefs = bpy.context.preferences.addons[MODULE].preferences
    saved = prefs.model_source
    prefs.model_source = "BUNDLED"
    try:
        bpy.ops.wm.read_homefile(use_empty=True)
        s = settings(bpy.context.scene, two_views)
        assert bpy.ops.worldmirror.reconstruct() == {"FINISHED"}, s.status
        path = tmp_path_factory.mktemp("refined") / "refined.blend"
        bpy.ops.wm.save_as_mainfile(filepath=str(path), copy=True)
        return path, s.result.name
    finally:
        prefs.model_source = saved


def opened_root(refined):
    path, name = refined
    bpy.ops.wm.open_mainfile(filepath=str(path))
    return bpy.data.objects[name]


def with_role(root, role):
    return [o for o in root.children_recursive if o.get("wm_role") == role]


def splat_count(obj) -> int:
    """Gaussians of a splat object: native points (5.3+) or one instanced ellipsoid per point."""
    return len(obj.data.attributes["position"].data)


@pytest.mark.edges
def test_mesh_and_refined_gaussians_under_one_root(refined):
    root = opened_root(refined)
    (mesh,) = with_role(root, "mesh")
    (splats,) = with_role(root, "gaussians")
    assert mesh.parent == root and splats.parent == root and len(mesh.data.polygons) > 100
    report = addon_module("scene_model").metadata(root)["gaussian_refinement"]
    assert report["iterations"] == report["iterations_done"] == ITERATIONS and report["stopped"] is None
    assert splat_count(splats) == report["gaussians_after"]
    assert addon_module("scene_model").refinement_summary(root) == (
        f"Gaussians refined: {ITERATIONS} iterations, PSNR {report['psnr_before']:.1f} -> "
        f"{report['psnr_after']:.1f} dB")


def render_view(scene, camera, path: Path, percentage=25, samples=4) -> np.ndarray:
    """``camera``'s view (its resolution at ``percentage``) rendered by Cycles on the CPU: linear
    RGBA as stored in the EXR (premultiplied, transparent film), top row first."""
    addon_module("build.cameras").apply_camera_to_scene(scene, camera)
    scene.render.resolution_percentage = percentage
    scene.render.engine = "CYCLES"
    scene.cycles.device, scene.cycles.samples, scene.cycles.use_denoising = "CPU", samples, False
    scene.render.film_transparent = True
    scene.view_settings.view_transform = "Standard"
    scene.render.image_settings.file_format = "OPEN_EXR"
    scene.render.filepath = str(path)
    bpy.ops.render.render(write_still=True)
    return pixels(path)


def pixels(path: Path) -> np.ndarray:
    """The image file at ``path`` as Blender reads it: [H, W, 4] float, top row first (float files
    linear, 8-bit ones as stored: sRGB)."""
    image = bpy.data.images.load(str(path))
    width, height = image.size
    values = np.empty(width * height * 4, np.float32)
    image.pixels.foreach_get(values)
    bpy.data.images.remove(image)
    return values.reshape(height, width, 4)[::-1]


def block_means(image: np.ndarray, block: int) -> np.ndarray:
    """[H // block, W // block, ...]: the mean of each ``block`` x ``block`` square of ``image`` [H, W,
    ...] (the rest cut off)."""
    rows, cols = image.shape[0] // block, image.shape[1] // block
    return image[:rows * block, :cols * block].reshape(rows, block, cols, block, *image.shape[2:]).mean(axis=(1, 3))


def centred_correlation(a: np.ndarray, b: np.ndarray) -> float:
    """Pearson's correlation of two colour images [..., 3], each channel centred on its own mean."""
    a, b = (x.reshape(-1, 3) - x.reshape(-1, 3).mean(0) for x in (a, b))
    return float((a * b).sum() / np.sqrt((a * a).sum() * (b * b).sum()))


@pytest.mark.edges
def test_the_mesh_renders_in_the_colours_of_its_image(refined, tmp_path):
    """The Poisson mesh alone through view 0's camera (Cycles, 4 samples, 129 x 98 px: 25 %) against
    view_00.png averaged over the same pixels (4 x 4 source pixels each), both linear, over the
    pixels the mesh covers. The demo model's surface at depth 6 is coarse and its triangles blend
    their vertex colours, so the colours agree in their mean and in 7 x 7-pixel blocks, not pixel by
    pixel. Measured on 4.2.23 and 5.3 (the same on both): 99.9 % covered, mean colour off by 0.004 /
    0.012 / 0.011 (linear R, G, B; the image's mean is about 0.4), block correlation 0.74 (-0.07 with
    the image upside down). A colour-space slip (sRGB values shown as linear) moves the mean by ~0.2."""
    root = opened_root(refined)
    (mesh,) = with_role(root, "mesh")
    scene = bpy.context.scene
    for obj in scene.objects:
        obj.hide_render = obj != mesh
    camera = addon_module("scene_model").view_cameras(root)[0]
    frame = render_view(scene, camera, tmp_path / "mesh.exr")
    source = block_means(srgb_to_linear(pixels(EXAMPLES / camera["wm_view_name"])[..., :3]), 4)
    assert frame.shape[:2] == source.shape[:2] == (98, 129)
    covered = frame[..., 3] > 0.99
    mean_error = np.abs(frame[covered][:, :3].mean(0) - source[covered].mean(0))
    full = block_means(covered, 7) == 1  # the blocks the mesh covers entirely
    rendered, seen = block_means(frame[..., :3], 7), block_means(source, 7)
    correlation = centred_correlation(rendered[full], seen[full])
    upside_down = centred_correlation(rendered[full], seen[::-1, ::-1][full])
    print(f"covered {covered.mean():.3f}, mean colour error {np.round(mean_error, 4)}, block correlation "
          f"{correlation:.3f} (the image upside down: {upside_down:.3f})")
    assert covered.mean() > 0.5  # the mesh fills most of its own view
    assert mean_error.max() < 0.025 and correlation > 0.6 and upside_down < 0.2


def test_the_setting_reaches_the_request_and_needs_the_gaussians(addon, empty_scene, two_views, tmp_path):
    gather = addon_module("gather")
    s = settings(empty_scene, two_views, iterations=250, mesh=False)
    request = gather.reconstruct_request(bpy.context, gather.gather_job(bpy.context), tmp_path / "out", None)
    assert request.refine_gaussians == 250 and request.arguments()[-2:] == ["--refine-gaussians", "250"]
    assert gather.refine_estimate(1000) == "+ refining 1000 iterations: ~17 min or more on a CPU per 77 000 Gaussians"
    s.refine_gaussians = False
    assert gather.reconstruct_request(bpy.context, gather.gather_job(bpy.context), tmp_path, None).refine_gaussians is None
    s.refine_gaussians, s.import_gaussians = True, False
    before = scene_state()
    with pytest.raises(RuntimeError, match="Refine Gaussians refines the imported Gaussians: tick Gaussians"):
        bpy.ops.worldmirror.reconstruct()
    assert scene_state() == before and s.result is None


@pytest.mark.edges
def test_refine_and_mesh_of_one_view_fail_and_leave_the_scene(bundled, empty_scene, tmp_path):
    one = tmp_path / "one"
    one.mkdir()
    shutil.copy(EXAMPLES / "view_00.png", one)
    settings(empty_scene, one)
    before = scene_state()
    with pytest.raises(RuntimeError, match="a mesh needs 2 or more views, got 1"):
        bpy.ops.worldmirror.reconstruct()
    assert scene_state() == before and empty_scene.worldmirror.result is None


def test_cancel_while_refining_imports_the_gaussians_refined_so_far(addon, bundled, empty_scene, two_views):
    """The first Cancel in the refining stage ends the refinement (the run writes and imports what it
    has); the status says so."""
    s = settings(empty_scene, two_views, iterations=100, mesh=False)
    driver = modal_reconstruct(addon)
    assert driver._begin(bpy.context)
    statuses = []

    def cancel_once_refining():
        if s.status.startswith("refining") and not statuses:
            assert bpy.ops.worldmirror.cancel() == {"FINISHED"}
            statuses.append(s.status)

    result, _ = tick_until_done(driver, cancel_once_refining)
    assert statuses == ["stopping the refinement (Cancel again discards the run)"]
    assert result == {"FINISHED"} and s.status == f"done: {s.result.name}"
    report = addon_module("scene_model").metadata(s.result)["gaussian_refinement"]
    assert 1 <= report["iterations_done"] < 100 and "stopped after iteration" in report["stopped"]
    (splats,) = with_role(s.result, "gaussians")
    assert splat_count(splats) == report["gaussians_after"]
    summary = addon_module("scene_model").refinement_summary(s.result)
    assert summary.endswith(f"(stopped after {report['iterations_done']})")
    assert ({"INFO"}, f"WorldMirror: {summary}") in driver.reports


def test_cancel_again_while_stopping_discards_the_run(addon, bundled, empty_scene, two_views):
    s = settings(empty_scene, two_views, iterations=100, mesh=False)
    before = scene_state()
    driver = modal_reconstruct(addon)
    assert driver._begin(bpy.context)

    def cancel_twice_when_refining():
        if s.status.startswith("refining") and bpy.ops.worldmirror.cancel.poll():
            assert bpy.ops.worldmirror.cancel() == {"FINISHED"}
            assert s.status == "stopping the refinement (Cancel again discards the run)"
            assert bpy.ops.worldmirror.cancel() == {"FINISHED"} and s.status == "cancelled"

    result, _ = tick_until_done(driver, cancel_twice_when_refining)
    assert result == {"CANCELLED"} and s.status == "cancelled"
    assert scene_state() == before and s.result is None


def run_batch(addon, folder, *options):
    """batch.py of the installed extension in a Blender of its own (the bundled demo model)."""
    batch = Path(addon.__file__).parent / "worldmirror_blender" / "batch.py"
    cmd = [str(REPO / "tools" / "blender"), "-b", "--python", str(batch), "--", "--input", str(folder),
           "--python-exe", os.environ["WORLDMIRROR_PYTHON"], *map(str, options)]
    return subprocess.run(cmd, capture_output=True, text=True, env=dict(os.environ), timeout=600)


@pytest.mark.edges
def test_batch_mesh_and_refine_gaussians(addon, empty_scene, two_views, tmp_path):
    out = tmp_path / "refined.blend"
    done = run_batch(addon, two_views, "--out", out, "--mesh", "--refine-gaussians", ITERATIONS)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    assert "WorldMirror: refining" in done.stdout
    bpy.ops.wm.open_mainfile(filepath=str(out))
    (root,) = [o for o in bpy.data.objects if o.get("wm_role") == "root"]
    (mesh,) = with_role(root, "mesh")
    (splats,) = with_role(root, "gaussians")
    report = json.loads(root["wm_reconstruction"])["gaussian_refinement"]
    assert report["iterations_done"] == ITERATIONS and splat_count(splats) == report["gaussians_after"]
    assert len(mesh.data.polygons) > 100 and mesh.data.color_attributes.active_color_name == "wm_color"
    bpy.ops.wm.read_homefile(use_empty=True)

    refused = run_batch(addon, two_views, "--out", tmp_path / "refused.blend", "--refine-gaussians", 0)
    assert refused.returncode == 1 and refused.stderr.strip().splitlines()[-1] == (
        "WorldMirror batch: error: --refine-gaussians 0: expected a whole number of iterations >= 1")
    assert not (tmp_path / "refused.blend").exists()
