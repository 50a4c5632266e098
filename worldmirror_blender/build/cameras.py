"""Blender cameras from OpenCV K / c2w, and camera priors read back from a scene (bpy + numpy).

Conventions as in camera_math: c2w_cv is camera-to-world with OpenCV axes (x right, y down,
z forward), K is in pixels with pixel i covering [i, i+1]. Render resolution and pixel aspect are
scene-wide, so every camera made here carries its view as custom props (wm_width, wm_height and
row-major flattened wm_K, wm_c2w_cv; a shot camera one K and c2w per frame plus wm_frames), and
apply_camera_to_scene() applies them.
"""

import bpy
import numpy as np
from mathutils import Euler, Matrix

from .. import compat
from .points import new_object
from ..camera_math import (K_from_camera_settings, blender_from_cv, camera_settings_from_K,
                           cv_from_blender, tracking_camera_from_solve)

LENS_FIELDS = ("lens", "sensor_width", "sensor_height", "sensor_fit", "shift_x", "shift_y")
PROJECTION_NAMES = {"ORTHO": "orthographic", "PANO": "panoramic"}


def _new_camera(name, K, c2w_cv, width, height, collection, role):
    """A camera object with ``role``, K's lens settings and the wm_* props (K, c2w_cv [N,3,3], [N,4,4])."""
    settings = camera_settings_from_K(K[0], width, height)
    data = bpy.data.cameras.new(name)
    for field in LENS_FIELDS:
        setattr(data, field, settings[field])
    camera = new_object(name, data, collection, role)
    camera["wm_width"], camera["wm_height"] = int(width), int(height)
    camera["wm_K"] = np.asarray(K, dtype=np.float64).ravel().tolist()
    camera["wm_c2w_cv"] = np.asarray(c2w_cv, dtype=np.float64).ravel().tolist()
    return camera


def _new_background(camera_data):
    camera_data.show_background_images = True
    return camera_data.background_images.new()


def create_view_camera(name, K, c2w_cv, width, height, collection, image_path=None):
    """A camera object for one view (K [3,3], c2w_cv [4,4], width x height pixels), linked to
    collection, with the image at image_path (if given) as its background."""
    camera = _new_camera(name, np.asarray(K)[None], np.asarray(c2w_cv)[None], width, height,
                         collection, "view_camera")
    camera.matrix_world = Matrix(blender_from_cv(c2w_cv).tolist())
    if image_path is not None:
        _new_background(camera.data).image = bpy.data.images.load(str(image_path),
                                                                  check_existing=True)
    return camera


def create_shot_camera(name, Ks, c2ws_cv, frames, width, height, collection, clip_path=None):
    """One camera keyed at each of frames (increasing scene frames) from Ks [S,3,3] and
    c2ws_cv [S,4,4], LINEAR, with the movie or image sequence at clip_path (if given) as its
    background (the clip plays from frame 1, MovieClip's default).

    Keys location, rotation_euler (continuous, XYZ) and lens at every frame, shift_x/shift_y
    only when the principal point moves. Pixel aspect is scene-wide, so when fx/fy varies over the
    shot the shot camera uses the median fx/fy (fy follows fx); the per-view cameras stay exact."""
    Ks, c2ws_cv, frames = np.asarray(Ks, float), np.asarray(c2ws_cv, float), list(frames)
    if not len(Ks) == len(c2ws_cv) == len(frames) > 0:
        raise ValueError(f"need one K and c2w per frame, got {len(Ks)} K, {len(c2ws_cv)} c2w "
                         f"and {len(frames)} frames")
    if np.any(np.diff(frames) <= 0):
        raise ValueError(f"frames must increase, got {frames}")
    keyed = Ks.copy()
    ratio = Ks[:, 0, 0] / Ks[:, 1, 1]
    if not np.allclose(ratio, ratio[0], rtol=1e-9, atol=0):
        # Pixel aspect is scene-wide: key the focal with the median fx/fy (wm_K keeps the truth).
        keyed[:, 1, 1] = Ks[:, 0, 0] / float(np.median(ratio))
    settings = [camera_settings_from_K(K, width, height) for K in keyed]
    shifts = np.array([[s["shift_x"], s["shift_y"]] for s in settings])
    key_shift = not np.array_equal(shifts, np.broadcast_to(shifts[0], shifts.shape))

    camera = _new_camera(name, Ks, c2ws_cv, width, height, collection, "shot_camera")
    camera["wm_frames"] = [int(frame) for frame in frames]
    data, euler = camera.data, Euler()
    for frame, c2w, setting in zip(frames, c2ws_cv, settings):
        location, rotation, _ = Matrix(blender_from_cv(c2w).tolist()).decompose()
        euler = rotation.to_euler("XYZ", euler)  # the closest to the previous key: no flips
        camera.location, camera.rotation_euler = location, euler
        camera.keyframe_insert("location", frame=frame)
        camera.keyframe_insert("rotation_euler", frame=frame)
        for field in ("lens", "shift_x", "shift_y") if key_shift else ("lens",):
            setattr(data, field, setting[field])
            data.keyframe_insert(field, frame=frame)
    compat.set_linear_interpolation(camera)
    if clip_path is not None:
        background = _new_background(data)
        background.source = "MOVIE_CLIP"
        background.use_camera_clip = False
        background.clip = bpy.data.movieclips.load(str(clip_path), check_existing=True)
    return camera


def apply_camera_to_scene(scene, camera_object):
    """Make camera_object the scene camera and set the scene-wide render resolution (at 100%)
    and pixel aspect from its wm_* props."""
    if "wm_K" not in camera_object:
        raise ValueError(f"camera {camera_object.name!r} has no WorldMirror view "
                         "(custom props wm_width, wm_height, wm_K)")
    width, height = camera_object["wm_width"], camera_object["wm_height"]
    settings = camera_settings_from_K(np.reshape(camera_object["wm_K"], (-1, 3, 3))[0],
                                      width, height)
    render = scene.render
    scene.camera = camera_object
    render.resolution_x, render.resolution_y, render.resolution_percentage = width, height, 100
    render.pixel_aspect_x = settings["pixel_aspect_x"]
    render.pixel_aspect_y = settings["pixel_aspect_y"]


def _check_perspective(camera_object):
    if camera_object.type != "CAMERA":
        raise ValueError(f"{camera_object.name!r} is not a camera")
    projection = camera_object.data.type
    if projection != "PERSP":
        raise ValueError(f"camera {camera_object.name!r} is {PROJECTION_NAMES[projection]}; "
                         "only perspective (pinhole) cameras can give priors")


def _render_size(scene):
    render = scene.render
    return (render.resolution_x * render.resolution_percentage // 100,
            render.resolution_y * render.resolution_percentage // 100)


def _current_K(camera_object, scene):
    data, render = camera_object.data, scene.render
    return K_from_camera_settings(*(getattr(data, field) for field in LENS_FIELDS),
                                  *_render_size(scene), render.pixel_aspect_x,
                                  render.pixel_aspect_y)


def camera_priors(camera_objects, scene):
    """(c2w_cv [S,4,4], K [S,3,3], (W, H)) of perspective cameras as the scene renders them now
    (its resolution and pixel aspect, each camera's lens, sensor and shift)."""
    camera_objects = list(camera_objects)
    if not camera_objects:
        raise ValueError("no cameras given")
    for camera_object in camera_objects:
        _check_perspective(camera_object)
    c2w = cv_from_blender(np.array([np.array(c.matrix_world) for c in camera_objects]))
    K = np.array([_current_K(c, scene) for c in camera_objects])
    return c2w, K, _render_size(scene)


def animated_camera_priors(camera_object, scene, frames):
    """(c2w_cv [S,4,4], K [S,3,3], (W, H)) of one perspective camera evaluated at each frame
    (animated pose and lens); the scene's current frame is restored afterwards."""
    _check_perspective(camera_object)
    frame_current, subframe = scene.frame_current, scene.frame_subframe
    c2w, K = [], []
    try:
        for frame in frames:
            scene.frame_set(int(frame))
            c2w.append(np.array(camera_object.matrix_world))
            K.append(_current_K(camera_object, scene))
    finally:
        scene.frame_set(frame_current, subframe=subframe)
    return cv_from_blender(np.array(c2w)), np.array(K), _render_size(scene)


def set_tracking_camera(clip, solve: dict) -> dict:
    """Give ``clip``'s tracking camera the lens a camera solve found (a result's ``solve`` section):
    focal length in pixels, pixel aspect, optical centre and distortion (camera_math); returns the
    settings made. ValueError, before anything is set, for a solve that did not run or whose frames
    are not the clip's size."""
    settings = tracking_camera_from_solve(solve)
    width, height = solve["lens"]["size"]
    if list(clip.size) != [width, height]:
        raise ValueError(f"clip {clip.name!r} is {clip.size[0]}x{clip.size[1]} but the solved frames are "
                         f"{width}x{height}: its tracking camera is left as it was")
    camera = clip.tracking.camera
    for name, value in settings.items():
        setattr(camera, name, value)
    return settings
