"""worldmirror_blender.build.cameras inside Blender: exact intrinsics checked against Blender's own
projection (world_to_camera_view), round trips, shot cameras, exporters and refusals."""

from pathlib import Path

import bpy
import numpy as np
import pytest
from bpy_extras.object_utils import world_to_camera_view
from mathutils import Vector

from camera_cases import CAMERA_CASES

from worldmirror_blender import compat
from worldmirror_blender.build.cameras import (animated_camera_priors, apply_camera_to_scene,
                                               camera_priors, create_shot_camera,
                                               create_view_camera)
from worldmirror_blender.camera_math import K_from_camera_settings

EXAMPLE_IMAGES = Path(__file__).resolve().parents[2] / "examples" / "images"
VIEWS = CAMERA_CASES
FITS = ("AUTO", "HORIZONTAL", "VERTICAL")


def pinhole(fx, fy, cx, cy):
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def look_from(position, rng):
    """An OpenCV c2w at position, looking roughly at the origin with a random roll."""
    forward = -np.asarray(position, float) / np.linalg.norm(position)
    right = np.cross(forward, rng.normal(size=3))
    right /= np.linalg.norm(right)
    c2w = np.eye(4)
    c2w[:3, :3] = np.stack([right, np.cross(forward, right), forward], axis=1)
    c2w[:3, 3] = position
    return c2w


def points_in_front(K, c2w_cv, width, height, rng, count=40):
    """World points that K/c2w_cv sees inside the image, 1 to 20 units away."""
    pixels = rng.uniform([0, 0], [width, height], size=(count, 2))
    depth = rng.uniform(1, 20, size=(count, 1))
    rays = np.c_[pixels, np.ones(count)] @ np.linalg.inv(K).T
    return (rays * depth) @ c2w_cv[:3, :3].T + c2w_cv[:3, 3]


def project(K, c2w_cv, points):
    """Pixel coordinates (pixel i covers [i, i+1]) of world points."""
    w2c = np.linalg.inv(c2w_cv)
    uvw = (points @ w2c[:3, :3].T + w2c[:3, 3]) @ K.T
    return uvw[:, :2] / uvw[:, 2:]


def blender_pixels(scene, camera, points, width, height):
    """Pixel coordinates by Blender's own projection."""
    ndc = [world_to_camera_view(scene, camera, Vector(point)) for point in points]
    return np.array([(n.x * width, (1 - n.y) * height) for n in ndc])


def view_camera(scene, view, seed=0):
    """(camera, K, c2w_cv, width, height) of a view built and applied to the scene."""
    width, height, *intrinsics = VIEWS[view]
    K, c2w = pinhole(*intrinsics), look_from([3.0, -5.0, 2.0], np.random.default_rng(seed))
    camera = create_view_camera("view", K, c2w, width, height, scene.collection)
    apply_camera_to_scene(scene, camera)
    return camera, K, c2w, width, height


@pytest.mark.parametrize("fit", FITS)
@pytest.mark.parametrize("view", VIEWS)
def test_reprojection_matches_blender_in_every_fit(empty_scene, view, fit):
    camera, K, c2w, width, height = view_camera(empty_scene, view)
    points = points_in_front(K, c2w, width, height, np.random.default_rng(1))
    if fit == "AUTO":  # the builder's own camera projects exactly with the K it was given
        np.testing.assert_allclose(project(K, c2w, points),
                                   blender_pixels(empty_scene, camera, points, width, height),
                                   rtol=0, atol=0.01)
    camera.data.sensor_fit = fit  # what a user may switch to: priors follow the camera
    prior_c2w, (prior_K,), size = camera_priors([camera], empty_scene)
    assert size == (width, height)
    np.testing.assert_allclose(project(prior_K, prior_c2w[0], points),
                               blender_pixels(empty_scene, camera, points, width, height),
                               rtol=0, atol=0.01)


# (resolution_x, resolution_y, percentage, pixel_aspect_x, pixel_aspect_y): AUTO fits
# horizontally, vertically, and vertically because of the pixel aspect
USER_RENDERS = {"landscape": (1920, 1080, 50, 1.0, 1.2), "portrait": (1080, 1920, 50, 1.3, 1.0),
                "tall pixels": (1000, 800, 100, 1.0, 1.5)}


@pytest.mark.parametrize("fit", FITS)
@pytest.mark.parametrize("render_settings", USER_RENDERS)
def test_reprojection_of_a_user_camera(empty_scene, render_settings, fit):
    """Any lens, sensor, shift, resolution percentage and pixel aspect a user may set."""
    data = bpy.data.cameras.new("user")
    data.lens, data.sensor_width, data.sensor_height, data.sensor_fit = 24.0, 23.5, 15.6, fit
    data.shift_x, data.shift_y = 0.12, -0.07
    camera = bpy.data.objects.new("user", data)
    empty_scene.collection.objects.link(camera)
    camera.location, camera.rotation_euler = (1.0, -6.0, 2.0), (1.2, 0.1, 0.3)
    render = empty_scene.render
    x, y, percentage, render.pixel_aspect_x, render.pixel_aspect_y = USER_RENDERS[render_settings]
    render.resolution_x, render.resolution_y, render.resolution_percentage = x, y, percentage
    bpy.context.view_layer.update()
    c2w, (K,), (width, height) = camera_priors([camera], empty_scene)
    assert (width, height) == (x * percentage // 100, y * percentage // 100)
    points = points_in_front(K, c2w[0], width, height, np.random.default_rng(2))
    np.testing.assert_allclose(project(K, c2w[0], points),
                               blender_pixels(empty_scene, camera, points, width, height),
                               rtol=0, atol=0.01)


@pytest.mark.parametrize("view", VIEWS)
def test_K_and_c2w_round_trip(empty_scene, view):
    camera, K, c2w, width, height = view_camera(empty_scene, view)
    prior_c2w, prior_K, size = camera_priors([camera], empty_scene)
    # Blender stores lens, sensor, shift and pixel aspect as float32: 1e-6 relative
    np.testing.assert_allclose(prior_K[0], K, rtol=1e-6, atol=1e-6)
    data, render = camera.data, empty_scene.render
    np.testing.assert_allclose(K_from_camera_settings(
        data.lens, data.sensor_width, data.sensor_height, data.sensor_fit, data.shift_x,
        data.shift_y, width, height, render.pixel_aspect_x, render.pixel_aspect_y), K, rtol=1e-6)
    np.testing.assert_allclose(prior_c2w[0], c2w, rtol=0, atol=1e-6)


def test_view_camera_carries_its_view_and_background(empty_scene):
    image = EXAMPLE_IMAGES / "view_00.png"
    K, c2w = pinhole(500.0, 400.0, 300.0, 200.0), look_from([1, 2, 3.0], np.random.default_rng(3))
    cameras = [create_view_camera(f"view_{i}", K, c2w, 640, 480, empty_scene.collection, image)
               for i in range(2)]
    camera = cameras[0]
    assert camera.name in empty_scene.collection.objects
    assert (camera["wm_width"], camera["wm_height"]) == (640, 480)
    assert list(camera["wm_K"]) == K.ravel().tolist()
    assert list(camera["wm_c2w_cv"]) == c2w.ravel().tolist()
    assert camera.data.show_background_images
    assert Path(camera.data.background_images[0].image.filepath) == image
    assert len(bpy.data.images) == 1  # loaded once, shared (check_existing)
    apply_camera_to_scene(empty_scene, camera)
    render = empty_scene.render
    assert empty_scene.camera == camera
    assert (render.resolution_x, render.resolution_y) == (640, 480)
    assert render.resolution_percentage == 100
    assert (render.pixel_aspect_x, render.pixel_aspect_y) == pytest.approx((1.0, 1.25))
    plain = create_view_camera("plain", K, c2w, 640, 480, empty_scene.collection)
    assert len(plain.data.background_images) == 0


def shot(moving_principal_point=True):
    """Ks, c2ws_cv of an orbit (azimuth 0 to 300 degrees: Euler angles must not wrap) with a
    zoom and, optionally, a moving principal point."""
    Ks, c2ws = [], []
    for i, azimuth in enumerate(np.radians([0, 75, 150, 225, 300])):
        pp_shift = np.array([7.0, -3.0]) * i * moving_principal_point
        Ks.append(pinhole(400.0 + 30 * i, 400.0 + 30 * i, *([320.0, 240.0] + pp_shift)))
        position = [5 * np.cos(azimuth), 5 * np.sin(azimuth), 2.0 + 0.1 * i]
        c2ws.append(look_from(position, np.random.default_rng(4)))  # the same roll each frame
    return np.array(Ks), np.array(c2ws)


FRAMES = [1, 2, 3, 5, 8]


def test_shot_camera_has_one_linear_key_per_frame(empty_scene):
    Ks, c2ws = shot()
    camera = create_shot_camera("shot", Ks, c2ws, FRAMES, 640, 480, empty_scene.collection)
    object_curves = compat.fcurves_of(camera)
    data_curves = compat.fcurves_of(camera.data)
    assert sorted((c.data_path, c.array_index) for c in object_curves) == [
        (path, i) for path in ("location", "rotation_euler") for i in range(3)]
    assert sorted(c.data_path for c in data_curves) == ["lens", "shift_x", "shift_y"]
    for curve in object_curves + data_curves:
        assert [key.co[0] for key in curve.keyframe_points] == FRAMES
        assert {key.interpolation for key in curve.keyframe_points} == {"LINEAR"}
        if curve.data_path == "rotation_euler":  # continuous: no 360 degree jumps between keys
            assert np.all(np.abs(np.diff([key.co[1] for key in curve.keyframe_points])) < np.pi)
    assert list(camera["wm_frames"]) == FRAMES
    action_paths = {c.data_path for c in compat.fcurves_of(camera.animation_data.action)}
    assert action_paths >= {"location", "rotation_euler"}
    still = create_shot_camera("still", *shot(moving_principal_point=False), FRAMES, 640, 480,
                               empty_scene.collection)
    assert [c.data_path for c in compat.fcurves_of(still.data)] == ["lens"]


def test_animated_camera_priors_return_each_frame(empty_scene):
    Ks, c2ws = shot()
    camera = create_shot_camera("shot", Ks, c2ws, FRAMES, 640, 480, empty_scene.collection)
    apply_camera_to_scene(empty_scene, camera)
    empty_scene.frame_set(7)
    prior_c2w, prior_K, size = animated_camera_priors(camera, empty_scene, FRAMES)
    assert size == (640, 480) and empty_scene.frame_current == 7
    np.testing.assert_allclose(prior_c2w, c2ws, rtol=0, atol=1e-5)
    np.testing.assert_allclose(prior_K, Ks, rtol=1e-6, atol=1e-6)
    _, (between,), _ = animated_camera_priors(camera, empty_scene, [4])  # LINEAR: the mean
    np.testing.assert_allclose(between, (Ks[2] + Ks[3]) / 2, rtol=1e-6, atol=1e-6)


def test_shot_camera_refuses_bad_input(empty_scene):
    Ks, c2ws = shot()
    with pytest.raises(ValueError, match="increase"):
        create_shot_camera("shot", Ks, c2ws, [1, 2, 2, 3, 4], 640, 480, empty_scene.collection)
    with pytest.raises(ValueError, match="one K and c2w per frame"):
        create_shot_camera("shot", Ks, c2ws, FRAMES[:3], 640, 480, empty_scene.collection)


def test_shot_camera_with_varying_fx_over_fy_uses_the_median(empty_scene):
    """Pixel aspect is scene-wide: the shot keeps one (the median) fx/fy instead of refusing."""
    Ks, c2ws = shot()
    Ks[2, 1, 1] *= 1.1
    camera = create_shot_camera("shot", Ks, c2ws, FRAMES, 640, 480, empty_scene.collection)
    reference = create_shot_camera("reference", shot()[0], c2ws, FRAMES, 640, 480, empty_scene.collection)
    for frame in FRAMES:
        empty_scene.frame_set(frame)
        assert abs(camera.data.lens - reference.data.lens) < 1e-4  # fx keyed as given, fy follows the median
    assert np.allclose(np.reshape(camera["wm_K"], (-1, 3, 3)), Ks)  # the per-view truth is kept


def test_shot_camera_shows_a_movie_clip(empty_scene):
    camera = create_shot_camera("shot", *shot(), FRAMES, 640, 480, empty_scene.collection,
                                clip_path=EXAMPLE_IMAGES / "view_00.png")
    (background,) = camera.data.background_images
    assert camera.data.show_background_images and background.source == "MOVIE_CLIP"
    assert background.clip.source == "SEQUENCE" and tuple(background.clip.size) == (518, 392)


# name: (extension, export, import)
EXPORTERS = {
    "alembic": ("abc", lambda path: bpy.ops.wm.alembic_export(
        filepath=path, start=1, end=8, as_background_job=False), bpy.ops.wm.alembic_import),
    "fbx": ("fbx", lambda path: bpy.ops.export_scene.fbx(
        filepath=path, object_types={"CAMERA"}, bake_anim=True), bpy.ops.import_scene.fbx),
    "usd": ("usda", lambda path: bpy.ops.wm.usd_export(filepath=path, export_animation=True),
            bpy.ops.wm.usd_import),
}


@pytest.mark.parametrize("exporter", EXPORTERS)
def test_shot_camera_exports(empty_scene, tmp_path, exporter):
    if exporter == "usd" and "usd_export" not in dir(bpy.ops.wm):
        pytest.skip("this Blender is built without USD")
    camera = create_shot_camera("shot", *shot(), FRAMES, 640, 480, empty_scene.collection)
    apply_camera_to_scene(empty_scene, camera)
    empty_scene.frame_start, empty_scene.frame_end = FRAMES[0], FRAMES[-1]
    extension, export, import_ = EXPORTERS[exporter]
    path = tmp_path / f"shot.{extension}"
    assert export(str(path)) == {"FINISHED"}
    assert path.stat().st_size > 0
    # the poses come back at every frame (the lens too, but not every importer animates it)
    bpy.ops.wm.read_homefile(use_empty=True)
    assert import_(filepath=str(path)) == {"FINISHED"}
    (imported,) = bpy.context.scene.objects
    c2w, _, _ = animated_camera_priors(imported, bpy.context.scene, FRAMES)
    np.testing.assert_allclose(c2w, shot()[1], rtol=0, atol=1e-5)


@pytest.mark.parametrize("projection, word", [("ORTHO", "orthographic"), ("PANO", "panoramic")])
def test_non_perspective_cameras_are_refused(empty_scene, projection, word):
    camera, *_ = view_camera(empty_scene, "landscape")
    camera.name = "Flat Cam"
    camera.data.type = projection
    for call in (lambda: camera_priors([camera], empty_scene),
                 lambda: animated_camera_priors(camera, empty_scene, [1])):
        with pytest.raises(ValueError, match=f"'Flat Cam' is {word}"):
            call()


def test_a_camera_without_a_worldmirror_view_cannot_be_applied(empty_scene):
    camera = bpy.data.objects.new("plain", bpy.data.cameras.new("plain"))
    with pytest.raises(ValueError, match="'plain' has no WorldMirror view"):
        apply_camera_to_scene(empty_scene, camera)
