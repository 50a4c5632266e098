"""wm_core.solve.tracks on frames of a textured plane rendered through exact homographies: the tracks
are geometrically right, and the predicted-geometry guide keeps them when the prediction is right and
drops them when it is wrong."""

import cv2
import numpy as np
import pytest

from camera_errors import rotation_errors
from plane_shot import K, homography, plane_shot, rotation_y
from wm_core.solve.tracks import build_tracks, chain_tracks, overlapping_pairs


@pytest.fixture(scope="module")
def shot():
    return plane_shot()


def transfer_errors(tracks, c2w):
    """|true position of each observation's plane point - observed position|, px: every observation's
    point is carried onto the texture and back into the frame of its track's first observation."""
    first = {}
    for k, t in enumerate(tracks.track):
        first.setdefault(t, k)
    errors = []
    for k, t in enumerate(tracks.track):
        a = first[t]
        if a != k:
            to_a = homography(c2w[tracks.frame[a]]) @ np.linalg.inv(homography(c2w[tracks.frame[k]]))
            mapped = cv2.perspectiveTransform((tracks.xy[k] - 0.5)[None, None], to_a)[0, 0] + 0.5
            errors.append(np.linalg.norm(mapped - tracks.xy[a]))
    return np.array(errors)


@pytest.fixture(scope="module")
def plain(shot):
    return build_tracks(shot[0], window=3, max_features=1500)


def test_tracks_are_geometrically_right(shot, plain):
    images, c2w, _ = shot
    tracks = plain
    assert len(np.unique(tracks.track)) > 300
    assert set(np.unique(tracks.frame)) == set(range(len(images)))
    for t in np.unique(tracks.track)[:200]:  # one keypoint per frame and track
        frames = tracks.frame[tracks.track == t]
        assert len(frames) == len(set(frames)) >= 2
    errors = transfer_errors(tracks, c2w)
    assert np.percentile(errors, 95) < 1.0 and np.median(errors) < 0.3


def test_observations_align_where_the_frame_turns_about_its_axis(shot):
    """The plane's frames rolled 4 degrees a frame more about the optical axis (each image turned
    about the principal point through the exact homography): a patch that turns with the frame
    biases an alignment that only shifts it (the first frame's patch unwarped measured a median of
    0.14 px and a p95 of 0.54 px here; warped by the pair's homography, exact on a plane, 0.013 and
    0.030 px); warped by the affine map of its nearest matches, 0.016 and 0.037 px."""
    images, c2w, _ = shot
    rolled_images, rolled = [], c2w.copy()
    for i, image in enumerate(images):
        rolled[i, :3, :3] = c2w[i, :3, :3] @ cv2.Rodrigues(np.array([0.0, 0.0, np.radians(4.0 * i)]))[0]
        turn = homography(rolled[i]) @ np.linalg.inv(homography(c2w[i]))
        rolled_images.append(cv2.warpPerspective(image, turn, image.shape[1::-1], flags=cv2.INTER_LINEAR))
    errors = transfer_errors(build_tracks(rolled_images, window=4, max_features=1500), rolled)
    assert np.median(errors) < 0.05 and np.percentile(errors, 95) < 0.2, (np.median(errors), np.percentile(errors, 95))


def test_the_predicted_geometry_guides_the_matches(shot, plain):
    images, c2w, depth = shot
    Ks = np.stack([K] * len(images))
    right = build_tracks(images, window=3, c2w=c2w, K=Ks, depth=depth, guide_px=5.0, max_features=1500)
    wrong_c2w = c2w.copy()
    for i in range(1, len(images)):  # camera i off by 4 i degrees: every pair disagrees by 4 degrees or more
        wrong_c2w[i, :3, :3] = rotation_y(4.0 * i) @ c2w[i, :3, :3]
    wrong = build_tracks(images, window=3, c2w=wrong_c2w, K=Ks, depth=depth, guide_px=5.0, max_features=1500)
    assert len(right.frame) > 0.9 * len(plain.frame)
    assert len(wrong.frame) < 0.1 * len(plain.frame)


def test_frames_further_apart_are_paired_where_the_predicted_views_overlap():
    """Window 1, offsets 2, 4, 8, 16 windows (doubling to the end of the shot): the twenty frames look
    the same way except the last, turned 90 degrees, so every further pair is made but those with the
    last frame."""
    W, H = 480, 270
    grid = np.stack(np.meshgrid(np.linspace(10, W - 10, 12), np.linspace(10, H - 10, 8)), -1).reshape(-1, 2)
    features = [(grid, None)] * 20
    c2w = np.tile(np.eye(4), (20, 1, 1))
    c2w[:, :3, 3] = np.outer(np.arange(20), [0.02, 0, 0])
    c2w[19, :3, :3] = rotation_y(90)
    depth = np.full((20, H, W), 5.0, np.float32)
    pairs = overlapping_pairs(features, 1, c2w, np.stack([K] * 20), depth, (W, H))
    assert sorted(pairs) == [(a, a + m) for a in range(19) for m in (2, 4, 8, 16) if a + m < 19]


def test_a_match_that_would_put_two_keypoints_of_one_frame_in_a_track_is_left_out():
    """Keypoint 0 of frames 0..3 chained by neighbouring pairs, and a wrong far match 0 -> 3 onto
    keypoint 1 of frame 3: the far match is left out and the track keeps its four observations;
    keypoint 1 of frame 2, matched to it, joins keypoint 1 of frame 3 instead."""
    features = [(np.array([[10.0, 10.0], [50.0, 50.0]]) + f, None) for f in range(4)]
    matches = {(0, 1): np.array([[0, 0]]), (1, 2): np.array([[0, 0]]), (2, 3): np.array([[0, 0], [1, 1]]),
               (0, 3): np.array([[0, 1]])}
    tracks = chain_tracks(features, matches)
    members = {}
    for f, t, xy in zip(tracks.frame, tracks.track, tracks.xy):
        members.setdefault(int(t), []).append((int(f), tuple(xy)))
    assert sorted(map(sorted, members.values())) == [
        [(0, (10.0, 10.0)), (1, (11.0, 11.0)), (2, (12.0, 12.0)), (3, (13.0, 13.0))],
        [(2, (52.0, 52.0)), (3, (53.0, 53.0))]]


def test_frames_of_different_sizes_are_refused(shot):
    images, _, _ = shot
    with pytest.raises(ValueError, match="one size"):
        build_tracks([images[0], images[1][:100]])


TRIAL_CAPS = [None, 150]  # the nodal trial on every track, and on 150 of them (a long shot's sample)


def trial_cap(monkeypatch, cap):
    """Cap the nodal trial's tracks at ``cap`` (None: the default); the note the sampled trial must end with."""
    import wm_core.solve.shot as shot_module

    if cap is not None:
        monkeypatch.setattr(shot_module, "NODAL_TRIAL_TRACKS", cap)
    return f"({cap} of " if cap is not None else "px against"


def turned(c2w, frames, degrees: float = 2.0, seed: int = 3):
    """``c2w`` with each of ``frames`` turned by ``degrees`` about an axis drawn at random (as a
    prediction's cameras are off)."""
    rng = np.random.default_rng(seed)
    start = c2w.copy()
    for i in frames:
        axis = rng.normal(size=3)
        start[i, :3, :3] = cv2.Rodrigues(axis / np.linalg.norm(axis) * np.radians(degrees))[0] @ c2w[i, :3, :3]
    return start


@pytest.mark.parametrize("cap", TRIAL_CAPS)
def test_solve_shot_from_cameras_off_by_degrees(shot, monkeypatch, cap):
    """Guided tracks + bundle adjustment + tighter guided tracks: the plane's frames solved to a tenth
    of a degree from predicted cameras off by 2 degrees (the lens known: a plane alone fixes it poorly)."""
    from wm_core.solve.shot import solve_shot

    images, c2w, depth = shot
    start = turned(c2w, range(1, len(images)))
    Ks = np.stack([K] * len(images))
    sampled = trial_cap(monkeypatch, cap)
    solve = solve_shot(images, start, Ks, depth, window=3, lens="SIMPLE_PINHOLE", fixed_intrinsics=True,
                       max_features=1500)
    errors = rotation_errors(solve.c2w, c2w)
    assert errors.max() < 0.1 and solve.solved.all() and solve.rms_px < 0.5, (errors, solve.rms_px)
    assert not solve.nodal and solve.detection.startswith("not a nodal shot: a nodal fit kept")
    assert sampled in solve.detection, solve.detection


@pytest.mark.slow
def test_solve_shot_finds_a_barrel_lens_and_the_focal_in_a_room():
    """A walk through a box room (tests/room_shot.py: depth, parallax and lens exact) seen through a
    barrel lens (k1 -0.2: 23 px at the corners), from cameras off by 2 degrees and a focal 10 % long:
    the rotations, the focal and the distortion come back (measured: 0.03 degrees, +0.23 %, k1 -0.1998)."""
    from room_shot import room_shot
    from wm_core.solve.shot import solve_shot

    images, c2w, depth = room_shot(12, k1=-0.2, k2=0.02)
    Ks = np.stack([K] * len(images))
    Ks[:, [0, 1], [0, 1]] *= 1.1
    solve = solve_shot(images, turned(c2w, range(len(images))), Ks, depth, window=3, lens="RADIAL", max_features=1500)
    errors = rotation_errors(solve.c2w, c2w)
    assert errors.max() < 0.1 and solve.solved.all() and solve.rms_px < 0.2, (errors, solve.rms_px)
    assert abs(solve.lens.K[0, 0] / K[0, 0] - 1) < 0.01, solve.lens.K
    assert abs(solve.lens.distortion["k1"] + 0.2) < 0.005 and not solve.nodal, solve.lens.distortion


@pytest.mark.slow
def test_solve_shot_holds_the_lens_of_a_camera_that_only_moves():
    """A dolly through the room (no turn): a focal s times the truth with the sideways moves divided
    by s projects every point alike, so the lens stays as given (the focal 3 % long here) and the
    solve says so; the path still comes back (measured: 0.006 degrees)."""
    from room_shot import room_shot
    from wm_core.solve.shot import solve_shot

    images, c2w, depth = room_shot(10, pan=0.0)
    Ks = np.stack([K] * len(images))
    Ks[:, [0, 1], [0, 1]] *= 1.03
    solve = solve_shot(images, turned(c2w, range(len(images)), 0.5), Ks, depth, window=3, lens="RADIAL",
                       max_features=1500)
    assert rotation_errors(solve.c2w, c2w).max() < 0.05 and solve.solved.all()
    assert solve.lens.K[0, 0] == pytest.approx(1.03 * K[0, 0]) and not any(solve.lens.distortion.values())
    assert any("a camera that only moves does not fix its lens" in n for n in solve.notes), solve.notes


@pytest.mark.slow
def test_solve_shot_restarts_from_two_view_geometry_where_the_prediction_does_not_solve():
    """The room walk from cameras turned 30 degrees (as the demo model's are on an orbit): no match
    passes the prediction's guide, so the solve restarts from each neighbouring pair's own relative
    pose and still finds the rotations (measured: 0.018 degrees) and the focal (-0.06 %)."""
    from room_shot import room_shot
    from wm_core.solve.shot import solve_shot

    images, c2w, depth = room_shot(8)
    solve = solve_shot(images, turned(c2w, range(len(images)), 30.0), np.stack([K] * len(images)), depth, window=3,
                       lens="RADIAL", max_features=1000)
    assert rotation_errors(solve.c2w, c2w).max() < 0.1 and solve.solved.all()
    assert abs(solve.lens.K[0, 0] / K[0, 0] - 1) < 0.01, solve.lens.K
    assert any("restarted from the frames' two-view geometry" in n for n in solve.notes), solve.notes


def test_solve_options_refuse_a_nodal_that_is_not_a_choice():
    from wm_core.solve.bundle import SolveError
    from wm_core.solve.shot import SolveOptions

    assert SolveOptions().nodal is None  # detected
    with pytest.raises(SolveError, match="nodal must be True, False or None"):
        SolveOptions(nodal="yes")


@pytest.mark.parametrize("cap", TRIAL_CAPS)
def test_solve_shot_detects_a_nodal_pan_and_solves_it_about_one_centre(monkeypatch, cap):
    """The same pan without the dolly: a fit about one optical centre explains its tracks as well as a
    free one, so the solve is nodal (every centre the same) and its rotations are right."""
    from wm_core.geometry import rotation_angle_deg
    from wm_core.solve.shot import solve_shot

    images, c2w, depth = plane_shot(nodal=True)
    rng = np.random.default_rng(3)
    start = c2w.copy()
    for i in range(len(images)):
        axis = rng.normal(size=3)
        start[i, :3, :3] = cv2.Rodrigues(axis / np.linalg.norm(axis) * np.radians(2.0))[0] @ c2w[i, :3, :3]
        start[i, :3, 3] = rng.normal(scale=0.05, size=3)  # a prediction's centres scatter
    Ks = np.stack([K] * len(images))
    sampled = trial_cap(monkeypatch, cap)
    solve = solve_shot(images, start, Ks, depth, window=3, lens="SIMPLE_PINHOLE", fixed_intrinsics=True,
                       max_features=1500)
    assert solve.nodal and solve.detection.startswith("a nodal shot: a nodal fit kept")
    assert sampled in solve.detection, solve.detection
    np.testing.assert_allclose(solve.c2w[:, :3, 3], solve.c2w[:1, :3, 3].repeat(len(images), 0), atol=1e-5)
    relative = np.einsum("ij,sjk->sik", solve.c2w[0, :3, :3].T, solve.c2w[:, :3, :3])  # to the first frame
    truth = np.einsum("ij,sjk->sik", c2w[0, :3, :3].T, c2w[:, :3, :3])
    errors = rotation_angle_deg(np.einsum("sij,skj->sik", relative, truth))
    assert errors.max() < 0.1 and solve.solved.all() and solve.rms_px < 0.5, (errors, solve.rms_px)


def test_a_restart_that_solves_more_frames_at_a_comparable_rms_is_kept():
    """The restart's rule (shot._better): more frames solved wins at a comparable RMS (a first solve
    that lost frames may fit the rest more tightly: on the benchmark's nodal pan from cameras turned
    10 degrees, 16 frames at 0.041 px, 5.9 to 13 degrees off, against all 24 at 0.050 px); as many
    frames win by a lower RMS on about as many observations."""
    from wm_core.solve.bundle import CameraSolve, Lens
    from wm_core.solve.shot import _better

    def fit(frames, rms, per_frame=1000):
        observations = np.zeros(24, int)
        observations[:frames] = per_frame
        return CameraSolve(np.tile(np.eye(4), (24, 1, 1)), Lens("SIMPLE_PINHOLE", {"f": 400.0, "cx": 320.0, "cy": 180.0}, (640, 360)),
                           np.zeros((0, 3)), np.full(24, rms), observations, rms, 1, ["CONVERGENCE"])

    lost = fit(16, 0.041)
    assert _better(fit(24, 0.050), lost) and not _better(lost, fit(24, 0.050))
    assert not _better(fit(24, 0.5), lost)  # more frames, but a far worse fit
    assert _better(fit(24, 0.04), fit(24, 0.05)) and not _better(fit(24, 0.05), fit(24, 0.04))
    assert not _better(fit(24, 0.04, per_frame=800), fit(24, 0.05))  # a lower RMS on fewer observations
