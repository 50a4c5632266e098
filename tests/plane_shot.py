"""A synthetic shot for the camera-solve tests: a textured plane (z = 5) rendered through exact
homographies, with its cameras (OpenCV c2w), K (pixel-centre convention) and z-depth; optionally
through a known radial lens (k1, k2 on coordinates normalised by K, as wm_core.geometry.distort_radial)."""

import cv2
import numpy as np

W, H = 480, 270
K = np.array([[420.0, 0, W / 2], [0, 420.0, H / 2], [0, 0, 1]])
PLANE_Z = 5.0
TEXTURE = 1200  # texture pixels over 6 x 6 units of the plane z = 5


def rotation_y(degrees):
    a = np.radians(degrees)
    return np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])


def homography(c2w):
    """Texture pixel (OpenCV centres) -> image pixel (OpenCV centres) through K and the camera."""
    scale = 6.0 / TEXTURE
    plane = np.array([[scale, 0, -3.0], [0, scale, -3.0], [0, 0, PLANE_Z], [0, 0, 1]])
    to_opencv = np.array([[1, 0, -0.5], [0, 1, -0.5], [0, 0, 1]])  # pixel-centre convention -> OpenCV
    return to_opencv @ K @ np.linalg.inv(c2w)[:3, :4] @ plane


def pixel_rays(k1: float = 0.0, k2: float = 0.0):
    """[H, W, 3] camera rays (z = 1) through the pixel centres, undone from the radial lens k1, k2."""
    u, v = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T  # z = 1 in the camera
    if k1 or k2:
        from wm_core.geometry import undistort_radial  # here: the Blender tests run this file without wm_core
        rays[..., :2] = undistort_radial(rays[..., :2], k1, k2)
    return rays


def plane_depth(c2w, k1: float = 0.0, k2: float = 0.0):
    world_z = pixel_rays(k1, k2) @ c2w[2, :3]
    return ((PLANE_Z - c2w[2, 3]) / world_z).astype(np.float32)


def lens_image(texture, c2w, k1: float, k2: float):
    """The texture seen by c2w through the radial lens: each pixel's ray met with the plane, the
    texture sampled there bilinearly (texture pixels in OpenCV centres, as in homography)."""
    rays = pixel_rays(k1, k2) @ c2w[:3, :3].T
    hit = c2w[:3, 3] + rays * ((PLANE_Z - c2w[2, 3]) / rays[..., 2:])
    texel = ((hit[..., :2] + 3.0) * (TEXTURE / 6.0)).astype(np.float32)
    return cv2.remap(texture, texel[..., 0], texel[..., 1], cv2.INTER_LINEAR)


def plane_shot(frames: int = 5, k1: float = 0.0, k2: float = 0.0, nodal: bool = False):
    """(images [frames] uint8 RGB, c2w [frames, 4, 4], depth [frames, H, W]) of a dolly-and-pan (a pan
    about the origin if ``nodal``), seen through the radial lens k1, k2 (none by default: exact
    homographies)."""
    rng = np.random.default_rng(0)
    noise = sum(cv2.resize(rng.uniform(0, 255, (s, s, 3)).astype(np.float32), (TEXTURE, TEXTURE),
                           interpolation=cv2.INTER_CUBIC) for s in (40, 150, 600))
    texture = np.clip(noise / 3, 0, 255).astype(np.uint8)
    c2w = np.tile(np.eye(4), (frames, 1, 1))
    for i in range(frames):
        c2w[i, :3, :3] = rotation_y(-6 + 3 * i)
        c2w[i, :3, 3] = 0.0 if nodal else [0.25 * i - 0.5, 0.05 * i, 0.1 * i]
    if k1 or k2:
        images = [lens_image(texture, p, k1, k2) for p in c2w]
    else:
        images = [cv2.warpPerspective(texture, homography(p), (W, H), flags=cv2.INTER_LINEAR) for p in c2w]
    return images, c2w, np.stack([plane_depth(p, k1, k2) for p in c2w])
