"""Tests of tools/synth.py, the procedural dataset generator: one 3-view scene at 64x48 pixels
rendered twice (through tools/blender, one process each) and checked for layout, determinism,
multi-view geometric consistency and normal conventions, and one held-out scene. With SEED = 1
the train scene is an open one (sky) and the test scene a room, so both kinds are checked.
A forced nodal shot of 2 views at 96x64 is rendered as a pinhole and with RADIAL distortion:
a fixed camera centre, and distorted pixels that show what the distortion model says."""

import json
import os
import subprocess

import numpy as np
import pytest
from PIL import Image

from paths import REPO

WIDTH, HEIGHT, VIEWS, SEED = 64, 48, 3, 1


def synth(out, split="train", views=VIEWS, size=(WIDTH, HEIGHT), samples=2, options=()):
    """Run the generator for one scene and return its folder."""
    env = {key: value for key, value in os.environ.items() if key != "BLENDER"}
    result = subprocess.run(
        [str(REPO / "tools" / "blender"), "-b", "--python-exit-code", "1", "--python",
         str(REPO / "tools" / "synth.py"), "--", "--out", str(out), "--scenes", "1",
         "--views", str(views), "--seed", str(SEED), "--split", split, "--width", str(size[0]),
         "--height", str(size[1]), "--samples", str(samples), *options],
        env=env, capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr[-3000:]
    return out / split / "scene_0000"


def load_view(scene_dir, index):
    """(rgb uint8 [H,W,3], depth [H,W], normal [H,W,3], K, c2w) of one view."""
    stem = scene_dir / f"{index:06d}"
    cam = np.load(f"{stem}_cam.npz")
    return (np.asarray(Image.open(f"{stem}_rgb.png")), np.load(f"{stem}_depth.npy"),
            np.load(f"{stem}_normal.npy"), cam["intrinsics"], cam["pose"])


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """Two train runs with the same seed and one test run."""
    root = tmp_path_factory.mktemp("synth")
    return synth(root / "a"), synth(root / "b"), synth(root / "c", split="test")


@pytest.fixture(params=["train", "test"])
def scene_dir(request, runs):
    """The train scene (the first of the two identical runs) or the held-out one."""
    return runs[0] if request.param == "train" else runs[2]


def test_files_shapes_and_index(scene_dir):
    index = json.loads((scene_dir.parent / "index.json").read_text())
    assert [s["id"] for s in index["scenes"]] == ["scene_0000"]
    record = json.loads((scene_dir / "scene.json").read_text())
    assert record["kind"] in ("room", "open")
    assert record["trajectory"] in ("orbit", "walk", "handheld", "forward")
    assert record["views"] == VIEWS
    assert record["distortion"] == {"model": "RADIAL", "k1": 0.0, "k2": 0.0}
    np.testing.assert_array_equal(np.load(scene_dir / "000000_cam.npz")["distortion"], [0, 0])
    for i in range(VIEWS):
        rgb, depth, normal, K, c2w = load_view(scene_dir, i)
        assert rgb.shape == (HEIGHT, WIDTH, 3) and rgb.dtype == np.uint8
        assert depth.shape == (HEIGHT, WIDTH) and depth.dtype == np.float32
        assert normal.shape == (HEIGHT, WIDTH, 3) and normal.dtype == np.float32
        assert K.shape == (3, 3) and c2w.shape == (4, 4)
        np.testing.assert_allclose(K[:2, 2], [WIDTH / 2, HEIGHT / 2])
        np.testing.assert_allclose(c2w[:3, :3] @ c2w[:3, :3].T, np.eye(3), atol=1e-5)
        assert np.mean(depth > 0) >= 0.5 and np.all(depth >= 0)
        assert rgb.std() > 5  # textured and lit, not a flat frame


def test_same_seed_gives_same_scene(runs):
    a, b, _ = runs
    assert (a / "scene.json").read_text() == (b / "scene.json").read_text()
    for i in range(VIEWS):
        rgb_a, depth_a, normal_a, K_a, c2w_a = load_view(a, i)
        rgb_b, depth_b, normal_b, K_b, c2w_b = load_view(b, i)
        np.testing.assert_array_equal(K_a, K_b)
        np.testing.assert_array_equal(c2w_a, c2w_b)
        np.testing.assert_array_equal(depth_a, depth_b)
        np.testing.assert_allclose(normal_a, normal_b, atol=1e-6)  # last bits may differ
        assert np.abs(rgb_a.astype(int) - rgb_b.astype(int)).max() <= 1


def test_test_split_uses_other_seeds(runs):
    train, _, test = runs
    train_seed = json.loads((train / "scene.json").read_text())["seed"]
    test_seed = json.loads((test / "scene.json").read_text())["seed"]
    assert train_seed != test_seed
    assert not np.array_equal(load_view(train, 0)[1], load_view(test, 0)[1])


def test_depth_reprojects_between_views(scene_dir):
    """View 0's depth, unprojected and seen by view j, matches view j's depth where visible.
    View j's depth is read at the projected point by bilinear interpolation of inverse depth
    (exact on planes) between its four pixel centres, where these lie on one surface."""
    _, depth0, _, K0, c2w0 = load_view(scene_dir, 0)
    v, u = np.nonzero(depth0 > 0)
    z = depth0[v, u]
    points = np.stack([(u + 0.5 - K0[0, 2]) / K0[0, 0] * z, (v + 0.5 - K0[1, 2]) / K0[1, 1] * z,
                       z, np.ones_like(z)], 0)
    for j in range(1, VIEWS):
        _, depth_j, _, K_j, c2w_j = load_view(scene_dir, j)
        camera = (np.linalg.inv(c2w_j) @ c2w0 @ points)[:3]
        camera = camera[:, camera[2] > 1e-3]
        x, y = (K_j @ camera)[:2] / camera[2] - 0.5  # in units of pixel centres
        x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
        inside = (x0 >= 0) & (x0 < WIDTH - 1) & (y0 >= 0) & (y0 < HEIGHT - 1)
        x, y, x0, y0, projected = x[inside], y[inside], x0[inside], y0[inside], camera[2, inside]
        corners = np.stack([depth_j[y0, x0], depth_j[y0, x0 + 1], depth_j[y0 + 1, x0],
                            depth_j[y0 + 1, x0 + 1]])
        one_surface = (corners.min(0) > 0) & (corners.max(0) < 1.25 * corners.min(0))
        fx, fy = x - x0, y - y0
        weights = np.stack([(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy])
        seen = 1 / (weights / np.where(corners > 0, corners, 1)).sum(0)
        visible = one_surface & (projected < 1.05 * seen)  # not behind a nearer surface
        assert visible.sum() >= 0.1 * z.size, f"views 0 and {j} barely overlap"
        error = np.abs(projected[visible] / seen[visible] - 1)
        assert np.median(error) < 5e-4  # exact up to float error and curvature


def test_normals_are_unit_and_face_the_camera(scene_dir):
    for i in range(VIEWS):
        _, depth, normal, K, _ = load_view(scene_dir, i)
        length = np.linalg.norm(normal, axis=-1)
        valid = length > 0
        assert valid.mean() > 0.8 * (depth > 0).mean()
        assert not np.any(valid & (depth == 0))
        np.testing.assert_allclose(length[valid], 1.0, atol=1e-5)
        v, u = np.nonzero(valid)
        rays = np.stack([(u + 0.5 - K[0, 2]) / K[0, 0], (v + 0.5 - K[1, 2]) / K[1, 1],
                         np.ones_like(u, dtype=float)], -1)
        facing = np.einsum("ij,ij->i", normal[v, u], rays)
        assert np.mean(facing < 0) > 0.99  # smooth shading may tilt a silhouette normal


K1, K2 = -0.1, 0.01
NODAL_SIZE = (96, 64)


@pytest.fixture(scope="module")
def nodal_runs(tmp_path_factory):
    """The same forced nodal shot (2 views at 96x64, 1 sample) as a pinhole and distorted."""
    root = tmp_path_factory.mktemp("nodal")
    shot = dict(views=2, size=NODAL_SIZE, samples=1)
    return (synth(root / "pinhole", options=["--trajectory", "nodal"], **shot),
            synth(root / "distorted", options=["--trajectory", "nodal", "--k1", str(K1),
                                               "--k2", str(K2)], **shot))


def test_nodal_shot_turns_about_a_fixed_centre(nodal_runs):
    pinhole, distorted = nodal_runs
    assert json.loads((pinhole / "scene.json").read_text())["trajectory"] == "nodal"
    (*_, c2w_first), (*_, c2w_last) = load_view(pinhole, 0), load_view(pinhole, 1)
    np.testing.assert_array_equal(c2w_first[:3, 3], c2w_last[:3, 3])
    turn = np.arccos((np.trace(c2w_first[:3, :3].T @ c2w_last[:3, :3]) - 1) / 2)
    assert 15 < np.degrees(turn) < 45  # the whole pan (20-40 degrees) and tilt, first to last view
    for i in range(2):  # the distortion draws nothing from the scene's random generator
        np.testing.assert_array_equal(load_view(distorted, i)[4], load_view(pinhole, i)[4])


def undistort_by_fixed_point(x, y):
    """Normalised coordinates whose RADIAL (K1, K2) distortion is (x, y), checked to 1e-9."""
    ux, uy = x, y
    for _ in range(100):
        factor = 1 + K1 * (ux**2 + uy**2) + K2 * (ux**2 + uy**2) ** 2
        ux, uy = x / factor, y / factor
    factor = 1 + K1 * (ux**2 + uy**2) + K2 * (ux**2 + uy**2) ** 2
    assert np.abs(ux * factor - x).max() < 1e-9 and np.abs(uy * factor - y).max() < 1e-9
    return ux, uy


def bilinear(image, x, y):
    """image [H, W, C] at pixel coordinates x, y, between the four nearest pixel centres."""
    x, y = x - 0.5, y - 0.5
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    fx, fy = (x - x0)[..., None], (y - y0)[..., None]
    height, width = image.shape[:2]
    x1, y1 = np.clip(x0 + 1, 0, width - 1), np.clip(y0 + 1, 0, height - 1)
    x0, y0 = np.clip(x0, 0, width - 1), np.clip(y0, 0, height - 1)
    image = image.astype(float)
    return ((1 - fy) * ((1 - fx) * image[y0, x0] + fx * image[y0, x1])
            + fy * ((1 - fx) * image[y1, x0] + fx * image[y1, x1]))


def test_distorted_view_shows_the_radial_model(nodal_runs):
    """Each distorted pixel p, undistorted and seen by the pinhole render of the same camera in
    its pixel q, has q's depth and normal; q's centre ray, projected with the distortion formula,
    lands in p (within the half pixel of q's extent); colours match better there than at p's
    own position in the pinhole render."""
    pinhole, distorted = nodal_runs
    record = json.loads((distorted / "scene.json").read_text())
    assert record["distortion"] == {"model": "RADIAL", "k1": K1, "k2": K2}
    width, height = NODAL_SIZE
    u, v = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    for i in range(2):
        rgb_p, depth_p, normal_p, K, _ = load_view(pinhole, i)
        rgb_d, depth_d, normal_d, K_d, _ = load_view(distorted, i)
        np.testing.assert_array_equal(K_d, K)
        np.testing.assert_array_equal(np.load(distorted / f"{i:06d}_cam.npz")["distortion"],
                                      [K1, K2])
        x, y = undistort_by_fixed_point((u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1])
        qx, qy = K[0, 0] * x + K[0, 2], K[1, 1] * y + K[1, 2]
        inside = (qx >= 1) & (qx < width - 1) & (qy >= 1) & (qy < height - 1)
        assert inside.mean() > 0.8
        qi, qj = np.floor(qx[inside]).astype(int), np.floor(qy[inside]).astype(int)
        assert np.mean(np.isclose(depth_d[inside], depth_p[qj, qi], rtol=1e-5, atol=0)) > 0.99
        assert np.mean(np.abs(normal_d[inside] - normal_p[qj, qi]).max(-1) < 1e-5) > 0.99

        x, y = (qi + 0.5 - K[0, 2]) / K[0, 0], (qj + 0.5 - K[1, 2]) / K[1, 1]  # q's centre
        factor = 1 + K1 * (x**2 + y**2) + K2 * (x**2 + y**2) ** 2
        landed = np.stack([K[0, 0] * x * factor + K[0, 2] - u[inside],
                           K[1, 1] * y * factor + K[1, 2] - v[inside]])
        assert np.abs(landed).max() < 0.55

        error = np.abs(bilinear(rgb_p, qx, qy) - rgb_d).mean(-1)[inside].mean()
        pinhole_error = np.abs(rgb_p.astype(float) - rgb_d).mean(-1)[inside].mean()
        assert error < 0.9 * pinhole_error  # noisy (1 sample, different per-pixel noise)



def test_detail_and_denoise_change_the_plate_not_the_scene(nodal_runs, tmp_path):
    """--detail --denoise: the same cameras and depth as the plain shot (no random draw of their own),
    other pixels, and both recorded in scene.json."""
    pinhole, _ = nodal_runs
    detailed = synth(tmp_path / "detail", views=2, size=NODAL_SIZE, samples=1,
                     options=["--trajectory", "nodal", "--detail", "--denoise"])
    record = json.loads((detailed / "scene.json").read_text())
    assert record["detail"] is True and record["denoised"] is True
    assert json.loads((pinhole / "scene.json").read_text())["detail"] is False
    for i in range(2):
        plain, plain_depth, _, plain_K, plain_pose = load_view(pinhole, i)
        rich, depth, _, K, pose = load_view(detailed, i)
        np.testing.assert_array_equal(K, plain_K)
        np.testing.assert_array_equal(pose, plain_pose)
        np.testing.assert_allclose(depth, plain_depth, atol=1e-5)
        assert not np.array_equal(rich, plain)
