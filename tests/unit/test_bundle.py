"""wm_core.solve.bundle: bundle adjustment with COLMAP's solver on a synthetic orbit with exact cameras
and a known radial lens: from a start off by degrees (as feed-forward cameras are) to sub-pixel."""

import numpy as np
import pytest

from camera_errors import rotation_errors
from wm_core.geometry import rotation_angle_deg
from wm_core.solve.bundle import SolveError, Tracks, bundle_adjust

W, H = 640, 360
F, K1, K2 = 500.0, -0.08, 0.01
NOISE_PX = 0.3


def rotation(axis, degrees):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    a = np.radians(degrees)
    cross = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(a) * cross + (1 - np.cos(a)) * cross @ cross


def look_at(centre):
    z = -centre / np.linalg.norm(centre)
    x = np.cross([0.0, 1.0, 0.0], z)
    x /= np.linalg.norm(x)
    c2w = np.eye(4)
    c2w[:3, :3] = np.stack([x, np.cross(z, x), z], axis=1)
    c2w[:3, 3] = centre
    return c2w


def project(points, c2w):
    """The RADIAL lens (k1, k2) of the truth, written out: x_d = x (1 + k1 r^2 + k2 r^4)."""
    w2c = np.linalg.inv(c2w)
    cam = points @ w2c[:3, :3].T + w2c[:3, 3]
    xy = cam[:, :2] / cam[:, 2:]
    r2 = (xy ** 2).sum(1, keepdims=True)
    xy = xy * (1 + K1 * r2 + K2 * r2 ** 2)
    return F * xy + [W / 2, H / 2], cam[:, 2]


def observe(points, c2w, rng) -> Tracks:
    """Each point seen in every frame it projects into, with NOISE_PX of noise."""
    frame, track, xy = [], [], []
    for i, pose in enumerate(c2w):
        p, z = project(points, pose)
        seen = np.flatnonzero((z > 0) & (p[:, 0] > 0) & (p[:, 0] < W) & (p[:, 1] > 0) & (p[:, 1] < H))
        frame += [i] * len(seen)
        track += list(seen)
        xy.append(p[seen] + rng.normal(0, NOISE_PX, (len(seen), 2)))
    return Tracks(np.array(frame), np.array(track), np.concatenate(xy))


@pytest.fixture(scope="module")
def shot():
    """16 frames orbiting 80 degrees around 600 points, observations with 0.3 px noise."""
    rng = np.random.default_rng(0)
    angles = np.radians(np.linspace(-40, 40, 16))
    c2w = np.array([look_at(np.array([6 * np.sin(a), -0.5 + 0.3 * np.cos(3 * a), -6 * np.cos(a)])) for a in angles])
    tracks = observe(rng.uniform(-2, 2, (600, 3)), c2w, rng)
    start = c2w.copy()
    for i in range(len(c2w)):  # off by 3 degrees and 0.2 units (the orbit radius is 6)
        start[i, :3, :3] = rotation(rng.normal(size=3), 3.0) @ c2w[i, :3, :3]
        start[i, :3, 3] += rng.normal(0, 0.2, 3)
    K = np.tile(np.array([[F * 1.08, 0, W / 2], [0, F * 1.08, H / 2], [0, 0, 1]]), (len(c2w), 1, 1))  # 8 % off
    return tracks, c2w, start, K


def test_refines_a_start_off_by_degrees_to_the_truth(shot):
    tracks, truth, start, K = shot
    assert rotation_errors(start, truth).max() > 2.5
    solve = bundle_adjust(tracks, start, K, (W, H))
    assert solve.lens.model == "RADIAL" and solve.solved.all()
    assert rotation_errors(solve.c2w, truth).max() < 0.1
    assert abs(solve.lens.params["f"] / F - 1) < 0.005
    assert abs(solve.lens.distortion["k1"] - K1) < 0.01
    assert solve.rms_px < 1.5 * NOISE_PX * np.sqrt(2)  # at the noise level
    assert np.all(solve.frame_rms_px < 1.0) and solve.observations.min() > 0.9 * np.bincount(tracks.frame).min()
    # The result stays in the start's frame (a similarity maps the solve's gauge back onto it).
    assert np.abs(solve.c2w[:, :3, 3] - start[:, :3, 3]).max() < 1.0


def test_given_poses_stay_fixed_and_the_lens_is_solved(shot):
    tracks, truth, _, K = shot
    solve = bundle_adjust(tracks, truth, K, (W, H), fixed_poses=np.ones(len(truth), bool))
    np.testing.assert_array_equal(solve.c2w, truth)
    assert abs(solve.lens.params["f"] / F - 1) < 0.002
    assert abs(solve.lens.distortion["k1"] - K1) < 0.01


def test_given_intrinsics_stay_fixed(shot):
    tracks, truth, start, _ = shot
    K = np.tile(np.array([[F, 0, W / 2], [0, F, H / 2], [0, 0, 1]]), (len(truth), 1, 1))
    solve = bundle_adjust(tracks, start, K, (W, H), fixed_intrinsics=True)
    np.testing.assert_allclose(solve.lens.K, K[0])
    assert rotation_errors(solve.c2w, truth).max() < 0.1
    # the focal alone held (8 % off): the principal point still starts at the image centre, the distortion is solved
    start_K = np.tile(np.array([[F * 1.08, 0, W / 2 + 7], [0, F * 1.08, H / 2 + 7], [0, 0, 1]]), (len(truth), 1, 1))
    held = bundle_adjust(tracks, start, start_K, (W, H), refine_focal=False)
    np.testing.assert_allclose(held.lens.K, [[F * 1.08, 0, W / 2], [0, F * 1.08, H / 2], [0, 0, 1]])
    assert held.lens.distortion["k1"] != 0.0


def test_a_given_distortion_starts_the_lens_and_stays_where_it_is_not_refined(shot):
    tracks, truth, start, K = shot
    held = bundle_adjust(tracks, start, K, (W, H), refine_distortion=False, distortion={"k1": K1, "k2": K2})
    assert (held.lens.distortion["k1"], held.lens.distortion["k2"]) == (K1, K2)
    assert rotation_errors(held.c2w, truth).max() < 0.1 and abs(held.lens.params["f"] / F - 1) < 0.005
    assert bundle_adjust(tracks, start, K, (W, H), refine_distortion=False).lens.distortion["k1"] == 0.0  # no start


@pytest.mark.parametrize("model, params", [("RADIAL", dict(f=F, cx=W / 2, cy=H / 2, k1=K1, k2=K2)),
                                           ("OPENCV", dict(fx=F, fy=1.02 * F, cx=W / 2 + 3, cy=H / 2 - 2, k1=K1,
                                                           k2=K2, p1=0.002, p2=-0.001))])
def test_a_lens_takes_its_distortion_out_of_its_pixels(model, params):
    """Lens.pinhole_pixels against OpenCV's own projection (its k1 k2 p1 p2 model): points seen through
    the lens come back where its K alone puts them."""
    import cv2

    from wm_core.solve.bundle import Lens

    lens = Lens(model, params, (W, H))
    rays = np.column_stack([np.random.default_rng(1).uniform([-0.6, -0.35], [0.6, 0.35], (200, 2)), np.ones(200)])
    d = lens.distortion
    seen = cv2.projectPoints(rays, np.zeros(3), np.zeros(3), lens.K, np.array([d["k1"], d["k2"], d["p1"], d["p2"]]))[0]
    pinhole = rays[:, :2] @ lens.K[:2, :2].T + lens.K[:2, 2]
    assert np.abs(seen[:, 0] - pinhole).max() > 5  # the lens moves them
    np.testing.assert_allclose(lens.pinhole_pixels(seen[:, 0]), pinhole, atol=1e-6)


def test_wrong_matches_are_rejected(shot):
    tracks, truth, start, K = shot
    rng = np.random.default_rng(1)
    xy = tracks.xy.copy()
    wrong = rng.random(len(xy)) < 0.1
    xy[wrong] = rng.uniform([0, 0], [W, H], (wrong.sum(), 2))
    solve = bundle_adjust(Tracks(tracks.frame, tracks.track, xy), start, K, (W, H))
    assert solve.observations.sum() < (~wrong).sum() * 1.01  # the wrong ones are gone
    assert solve.rms_px < 1.5 * NOISE_PX * np.sqrt(2)
    assert rotation_errors(solve.c2w, truth).max() < 0.15
    assert abs(solve.lens.params["f"] / F - 1) < 0.005


def test_unsolvable_input_is_refused_with_the_reason(shot):
    tracks, truth, start, K = shot
    with pytest.raises(SolveError, match="unknown lens model 'FISHEYE'"):
        bundle_adjust(tracks, start, K, (W, H), lens="FISHEYE")
    with pytest.raises(SolveError, match="2 or more frames"):
        bundle_adjust(tracks, start[:1], K[:1], (W, H))
    with pytest.raises(SolveError, match="outside 0..1"):
        bundle_adjust(tracks, start[:2], K[:2], (W, H))
    single = Tracks(np.array([0, 1]), np.array([0, 1]), np.zeros((2, 2)))
    with pytest.raises(SolveError, match="no track is seen in two or more frames"):
        bundle_adjust(single, start[:2], K[:2], (W, H))
    with pytest.raises(SolveError, match="describe the same observations"):
        Tracks(np.array([0, 1]), np.array([0]), np.zeros((2, 2)))


def test_a_solve_that_ran_away_is_refused_with_its_lens():
    """A focal three times off its start or a distortion that throws the corners out of the frame
    is a failed solve (the pipeline then keeps the feed-forward cameras), named with its numbers."""
    from wm_core.solve.bundle import CameraSolve, Lens
    from wm_core.solve.shot import _check_lens

    def solved(f, k1):
        lens = Lens("RADIAL", {"f": f, "cx": 320.0, "cy": 180.0, "k1": k1, "k2": 0.0}, (640, 360))
        return CameraSolve(np.tile(np.eye(4), (3, 1, 1)), lens, np.zeros((0, 3)), np.zeros(3), np.full(3, 50), 0.3, 3, [])

    _check_lens(solved(520.0, -0.05), 500.0, 640, 360)  # a sound lens passes
    with pytest.raises(SolveError, match="focal 1600.0 px from a start of 500.0 px"):
        _check_lens(solved(1600.0, 0.0), 500.0, 640, 360)
    with pytest.raises(SolveError, match="distortion moves the image corners"):
        _check_lens(solved(500.0, 0.6), 500.0, 640, 360)


@pytest.fixture(scope="module")
def pan():
    """A nodal pan-tilt: 16 frames turning 50 degrees about one optical centre, 800 points 3 to 20
    units away, observations with 0.3 px noise; the start off by 3 degrees with its centres scattered
    by 0.2 units (as the network predicts a tripod shot) and the focal 8 % off."""
    tracks, c2w, start = nodal_pan(16, 25, 800, [0.6, 0.25], tilt=5, start_deg=3.0, scatter=0.2, seed=1)
    K = np.tile(np.array([[F * 1.08, 0, W / 2], [0, F * 1.08, H / 2], [0, 0, 1]]), (len(c2w), 1, 1))
    return tracks, c2w, start, K


def nodal_pan(frames, half_turn, count, spread, tilt, start_deg, scatter, seed):
    """(tracks, true c2w, start): ``frames`` turning from -``half_turn`` to ``half_turn`` degrees about
    one centre (tilting ``tilt`` degrees on a sine), ``count`` points 3 to 20 units away spread by
    ``spread`` (x, y) about the view axis, the start turned ``start_deg`` and its centres scattered by
    ``scatter`` units."""
    rng = np.random.default_rng(seed)
    centre = np.array([0.5, -0.2, 0.3])
    c2w = np.tile(np.eye(4), (frames, 1, 1))
    for i, a in enumerate(np.linspace(-half_turn, half_turn, frames)):
        c2w[i, :3, :3] = rotation([0, 1, 0], a) @ rotation([1, 0, 0], tilt * np.sin(np.radians(4 * a)))
        c2w[i, :3, 3] = centre
    directions = rng.normal(size=(count, 3)) * [*spread, 0.0] + [0, 0, 1]
    points = centre + directions / np.linalg.norm(directions, axis=1, keepdims=True) * rng.uniform(3, 20, (count, 1))
    tracks = observe(points, c2w, rng)
    start = c2w.copy()
    for i in range(len(c2w)):
        start[i, :3, :3] = rotation(rng.normal(size=3), start_deg) @ c2w[i, :3, :3]
        start[i, :3, 3] += rng.normal(0, scatter, 3)
    return tracks, c2w, start


def test_a_nodal_solve_keeps_one_optical_centre_and_finds_rotations_and_lens(pan):
    tracks, truth, start, K = pan
    solve = bundle_adjust(tracks, start, K, (W, H), nodal=True, depth=8.0)
    assert solve.nodal and solve.solved.all()
    centres = solve.c2w[:, :3, 3]
    # one centre (prior: 1e-6 depth; at 1e-3 the centres spread by 1.3e-3)
    assert np.linalg.norm(centres - centres.mean(axis=0), axis=1).max() < 1e-5 * 8.0
    world = np.einsum("sij,skj->sik", solve.c2w[:, :3, :3], truth[:, :3, :3])  # solved = world @ true, one world
    assert rotation_angle_deg(np.einsum("ji,sjk->sik", world[0], world)).max() < 0.1  # measured 0.09
    assert abs(solve.lens.params["f"] / F - 1) < 0.005 and abs(solve.lens.distortion["k1"] - K1) < 0.01
    assert solve.rms_px < 1.5 * NOISE_PX * np.sqrt(2)
    with pytest.raises(SolveError, match="not with given poses"):
        bundle_adjust(tracks, start, K, (W, H), nodal=True, fixed_poses=np.r_[True, np.zeros(15, bool)])



def test_a_long_nodal_solve_has_an_anchor_a_frame_and_keeps_one_optical_centre():
    """Every frame's centre of a nodal solve is one point, so COLMAP's alignment of the priors
    (RANSAC on 3 centres) needs two anchors in a sample to be well posed: one anchor a frame, in
    distinct directions. On the 300-frame walk the trial fit with 3 anchors moved its centres by
    1.3 % of the depth; this synthetic 120-frame pan held them with 3 as well, so it guards the
    property, not that case."""
    from wm_core.solve.bundle import _anchor_directions

    directions = _anchor_directions(120)
    assert directions.shape == (120, 3) and np.allclose(np.linalg.norm(directions, axis=1), 1)
    cosines = directions @ directions.T
    np.fill_diagonal(cosines, 0)
    assert np.abs(cosines).max() < 0.999  # no two anchors on one line through the centre
    assert _anchor_directions(2).shape == (3, 3)
    tracks, c2w, start = nodal_pan(120, 20, 200, [0.5, 0.2], tilt=0, start_deg=1.0, scatter=0.05, seed=2)
    K = np.tile(np.array([[F, 0, W / 2], [0, F, H / 2], [0, 0, 1]]), (len(c2w), 1, 1))
    solve = bundle_adjust(tracks, start, K, (W, H), lens="SIMPLE_PINHOLE", nodal=True, depth=8.0)
    spread = np.linalg.norm(solve.c2w[:, :3, 3] - solve.c2w[:, :3, 3].mean(axis=0), axis=1).max()
    assert spread < 1e-5 * 8.0 and solve.solved.all()
