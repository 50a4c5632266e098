"""Pinhole cameras between OpenCV and Blender conventions (numpy only: no bpy, importable anywhere).

OpenCV camera axes: x right, y down, z forward; c2w is camera-to-world [4,4]. Blender cameras look
down -z with y up, so ``c2w_blender = c2w_cv @ CV_TO_BLENDER``. K [3,3] is in pixels with pixel
(i, j) covering [i, i+1]x[j, j+1] (a centred principal point is (W/2, H/2)), which is exactly the
view plane of a Blender camera with lens shift.

Blender's projection (all fits): the fitted dimension is width when sensor_fit is HORIZONTAL, or
AUTO with W*pixel_aspect_x >= H*pixel_aspect_y; else height. It spans the sensor size, which is
sensor_height for VERTICAL and sensor_width otherwise (also for a vertical AUTO fit). With
ycor = pixel_aspect_y / pixel_aspect_x and the fitted length in x pixels F = W or ycor*H:
fx = lens*F/sensor, fy = fx/ycor, cx = W/2 - shift_x*F, cy = H/2 + shift_y*F/ycor.

A Movie Clip's tracking camera (libmv, Blender's solver) works in frame pixels with y up from the
bottom edge, pixel (i, j) covering [i, i+1] x [j, j+1]: its optical centre is (cx, H - cy). Its one
focal length is fx, and ``pixel_aspect`` = fy / fx (libmv scales y by 1 / pixel_aspect). Its
Polynomial and Brown distortion act, like COLMAP's / OpenCV's, on coordinates normalised by the
focal length in pixels, radial terms alike (Polynomial k1, k2, k3 = RADIAL k1, k2 and 0). Brown's
tangential terms are libmv's: x_d += P1 (r^2 + 2 x^2) + 2 P2 x y, y_d += P2 (r^2 + 2 y^2) + 2 P1 x y,
in that y-up frame, so OpenCV's (p1, p2) are Brown P1 = p2, P2 = -p1 (libmv's distortion_models.h
and Blender's tracking_util.cc; Blender 4.2's Movie Distortion compositor node moves a dot
accordingly, to 0.06 px).
"""

import numpy as np

CV_TO_BLENDER = np.diag([1.0, -1.0, -1.0, 1.0])
FITS = ("AUTO", "HORIZONTAL", "VERTICAL")


def blender_from_cv(c2w_cv):
    """Blender camera matrix_world from OpenCV c2w, [4,4] or [S,4,4] (its own inverse)."""
    return np.asarray(c2w_cv, dtype=np.float64) @ CV_TO_BLENDER


def cv_from_blender(matrix_world):
    """OpenCV c2w from a Blender camera matrix_world, [4,4] or [S,4,4]."""
    return np.asarray(matrix_world, dtype=np.float64) @ CV_TO_BLENDER


def _fitted_length(fit, width, height, pixel_aspect_x, pixel_aspect_y):
    """(horizontal?, fitted dimension in x pixels) of Blender's view plane."""
    if fit not in FITS:
        raise ValueError(f"sensor_fit must be one of {FITS}, got {fit!r}")
    horizontal = fit == "HORIZONTAL" or (
        fit == "AUTO" and width * pixel_aspect_x >= height * pixel_aspect_y)
    return horizontal, width if horizontal else height * pixel_aspect_y / pixel_aspect_x


def K_from_camera_settings(lens, sensor_width, sensor_height, sensor_fit, shift_x, shift_y,
                           width, height, pixel_aspect_x=1.0, pixel_aspect_y=1.0):
    """K [3,3] in pixels of a Blender perspective camera rendered at width x height pixels
    (the final size, after resolution_percentage)."""
    _, fitted = _fitted_length(sensor_fit, width, height, pixel_aspect_x, pixel_aspect_y)
    sensor = sensor_height if sensor_fit == "VERTICAL" else sensor_width
    ycor = pixel_aspect_y / pixel_aspect_x
    fx = lens * fitted / sensor
    return np.array([[fx, 0.0, width / 2 - shift_x * fitted],
                     [0.0, fx / ycor, height / 2 + shift_y * fitted / ycor],
                     [0.0, 0.0, 1.0]])


def camera_settings_from_K(K, width, height, sensor_width=36.0):
    """Blender camera and render settings that reproduce K exactly at width x height pixels.

    sensor_fit is AUTO; fx != fy becomes a pixel aspect (the axis with the larger focal gets 1).
    sensor_height is the film back's vertical extent, so a VERTICAL fit keeps fx and fy (shift
    units follow the fitted dimension, so cx, cy stay only where AUTO already fits vertically)."""
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3) or K[0, 1] != 0 or K[1, 0] != 0 or not np.allclose(K[2], [0, 0, 1]):
        raise ValueError(f"K must be a pinhole [[fx, 0, cx], [0, fy, cy], [0, 0, 1]], "
                         f"got {K.tolist()}")
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    if not (fx > 0 and fy > 0):
        raise ValueError(f"focal lengths must be positive, got fx={fx}, fy={fy}")
    pixel_aspect_x, pixel_aspect_y = (fy / fx, 1.0) if fy > fx else (1.0, fx / fy)
    horizontal, fitted = _fitted_length("AUTO", width, height, pixel_aspect_x, pixel_aspect_y)
    ycor = pixel_aspect_y / pixel_aspect_x
    vertical_fraction = 1.0 if not horizontal else height * ycor / width
    return {
        "lens": fx * sensor_width / fitted,
        "sensor_width": sensor_width,
        "sensor_height": sensor_width * vertical_fraction,
        "sensor_fit": "AUTO",
        "shift_x": (width / 2 - cx) / fitted,
        "shift_y": (cy - height / 2) * ycor / fitted,
        "pixel_aspect_x": pixel_aspect_x,
        "pixel_aspect_y": pixel_aspect_y,
    }


def tracking_camera_from_solve(solve: dict) -> dict:
    """A Movie Clip tracking camera's settings (``MovieTrackingCamera`` property names) for the
    solved lens of a result's ``solve`` section (see the module docstring): focal_length_pixels,
    pixel_aspect, principal_point_pixels, distortion_model and its coefficients (the others of the
    model zero). ValueError for a solve that did not run or an unknown lens model."""
    if "error" in solve:
        raise ValueError(f"the camera solve did not run ({solve['error']})")
    lens, distortion = solve["lens"], solve["distortion"]
    width, height = lens["size"]
    fx, fy = (lens["fx"], lens["fy"]) if "fx" in lens else (lens["f"], lens["f"])
    settings = {"focal_length_pixels": float(fx), "pixel_aspect": float(fy / fx),
                "principal_point_pixels": (float(lens["cx"]), float(height - lens["cy"]))}
    if lens["model"] in ("SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL"):
        return {**settings, "distortion_model": "POLYNOMIAL", "k1": float(distortion["k1"]),
                "k2": float(distortion["k2"]), "k3": 0.0}
    if lens["model"] == "OPENCV":
        return {**settings, "distortion_model": "BROWN", "brown_k1": float(distortion["k1"]),
                "brown_k2": float(distortion["k2"]), "brown_k3": 0.0, "brown_k4": 0.0,
                "brown_p1": float(distortion["p2"]), "brown_p2": -float(distortion["p1"])}
    raise ValueError(f"lens model {lens['model']!r} has no Movie Clip tracking camera counterpart here")
