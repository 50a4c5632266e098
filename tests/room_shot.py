"""A synthetic 3D shot for the camera-solve tests: the inside of a box room whose six walls carry
textures of their own, walked through with a pan, seen through a known radial lens (k1, k2 on
coordinates normalised by K, as in tests/plane_shot.py). Each pixel's ray is met with the nearest
wall, so the parallax, the depth and the distortion are exact."""

import cv2
import numpy as np

from plane_shot import H, W, pixel_rays, rotation_y

ROOM = np.array([[-4.0, 4.0], [-2.5, 2.5], [-2.0, 10.0]])  # x, y, z extent of the walls (OpenCV world: y down)
TEXELS_PER_UNIT = 120


def _wall_textures(rng) -> list:
    """[axis][side] a noise texture over the wall's two other axes (rows: the later axis)."""
    textures = []
    for axis in range(3):
        u, v = [a for a in range(3) if a != axis]
        size = [int(np.ptp(ROOM[a]) * TEXELS_PER_UNIT) for a in (v, u)]
        walls = []
        for _ in range(2):
            noise = sum(cv2.resize(rng.uniform(0, 255, (s, s)).astype(np.float32), size[::-1],
                                   interpolation=cv2.INTER_CUBIC) for s in (30, 120, 480))
            walls.append(np.clip(noise / 3, 0, 255).astype(np.uint8))
        textures.append(walls)
    return textures


def _render(textures, c2w, k1: float, k2: float):
    """(image [H, W, 3] uint8, z-depth [H, W]) of the room seen by ``c2w`` through the lens."""
    rays = pixel_rays(k1, k2)  # z = 1 in the camera: the distance along it is the z-depth
    world = rays @ c2w[:3, :3].T
    centre = c2w[:3, 3]
    with np.errstate(divide="ignore"):
        exits = np.stack([(np.where(world[..., a] > 0, ROOM[a, 1], ROOM[a, 0]) - centre[a]) / world[..., a]
                          for a in range(3)], -1)
    exits[~np.isfinite(exits) | (exits <= 0)] = np.inf
    wall, depth = exits.argmin(-1), exits.min(-1)
    hit = centre + world * depth[..., None]
    image = np.zeros((H, W), np.float32)
    for axis in range(3):
        u, v = [a for a in range(3) if a != axis]
        for side in range(2):
            texel = ((hit[..., [u, v]] - ROOM[[u, v], 0]) * TEXELS_PER_UNIT).astype(np.float32)
            sampled = cv2.remap(textures[axis][side], texel[..., 0], texel[..., 1], cv2.INTER_LINEAR,
                                borderMode=cv2.BORDER_REFLECT)
            here = (wall == axis) & ((world[..., axis] > 0) == bool(side))
            image[here] = sampled[here]
    return np.repeat(image[..., None], 3, -1).astype(np.uint8), depth.astype(np.float32)


def room_shot(frames: int = 12, k1: float = 0.0, k2: float = 0.0, pan: float = 2.0):
    """(images [frames] uint8 RGB, c2w [frames, 4, 4] OpenCV camera-to-world, z-depth [frames, H, W]):
    a walk forward and to the right through the room with a pan of ``pan`` degrees a frame (0: a dolly)."""
    textures = _wall_textures(np.random.default_rng(1))
    c2w = np.tile(np.eye(4), (frames, 1, 1))
    for i in range(frames):
        c2w[i, :3, :3] = rotation_y(-12 + pan * i)
        c2w[i, :3, 3] = [0.15 * i - 1.0, 0.02 * i, 0.25 * i]
    rendered = [_render(textures, p, k1, k2) for p in c2w]
    return [im for im, _ in rendered], c2w, np.stack([d for _, d in rendered])
