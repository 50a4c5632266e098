"""A shot's camera solve: tracks guided by the predicted geometry and a pinhole bundle adjustment,
then, for each tolerance of ``GUIDES_PX``, tracks guided again by the last solve's epipolar lines
(the keypoints taken out of its distortion first) and another adjustment with the distortion freed
(started at the last solve's), then a run-away check. The first adjustment keeps the starting
focal where its tracks reach under ``MIN_FOCAL_COVERAGE`` of the frame (a poor prediction guides
matches in a corner only, which fix the focal no better than a narrower lens: on the 3-frame plane
of the tests it ran from -5 % to +31 % and the later solves stayed at +19 %; held, they found it to
0.2 %, and to 2 % on every run of 3 to 5 of the plane's frames).

Inputs are a reconstruction's frames in one frame of reference (``c2w`` OpenCV camera-to-world,
``K`` and pixels in the pixel-centre convention of ``geometry``, z-depth in the units of ``c2w``);
the solved cameras come back in that frame (``bundle.bundle_adjust``).

A nodal (rotation-only, tripod) shot gives triangulation no baseline, and a free adjustment invents
parallax there: a nodal solve keeps one optical centre in every adjustment
(``bundle.bundle_adjust(nodal=True)``) and the re-guided matches follow the rotations. ``nodal``
None (the default) detects it, as a model selection: the first adjustment is run free and nodal
from the same start on the same tracks (on a long shot, ``NODAL_TRIAL_TRACKS`` of them drawn at
random, and the chosen model then fitted to all), and the shot is nodal where the nodal fit keeps at least
``NODAL_KEPT`` of the free fit's observations (inside the same outlier thresholds) at an RMS within
``COMPARABLE_RMS`` of it (a factor and a tenth of a pixel: on the tests' plane the free fit kept the
tracks that triangulate at 0.01 px, the nodal fit 132 % of them at 0.02 px). On the benchmark's
shots from the demo model's cameras the nodal fit kept 114 % of the free one's observations at
0.038 against 0.036 px on the nodal pan-tilt, and 25 % (0.86 against 0.14 px) and 35 % (0.88
against 0.18 px) on the walks: parallax a free fit explains and one centre cannot.
True or False is the caller's choice (Blender's tracker calls it Tripod); given poses are never nodal.

A camera that only moves (a dolly, a crane without a turn) does not fix its lens: a focal s times
the true one with the scene's sideways extent and the camera's sideways moves divided by s
projects every point where the true ones do, and free track depths let the distortion explain the
rest. Where the solved cameras turn less than ``MIN_LENS_TURN_DEG`` the lens stays as it started
(given intrinsics, else the network's) and the solve says so; on the benchmark's dolly from the
true cameras with the focal 1 % long, a free lens ran to a focal 6.7 times the start and a held
focal with a free distortion to k1 -0.065 (CG-stick 1.7 / 4.0 px), the lens held 0.6 / 1.2 px.

Where the network's cameras do not solve (the first adjustment fails or its focal runs away: a
dolly predicted backwards) or its first solve turns more than ``TWO_VIEW_AGREEMENT_DEG`` away from
the shot's own two-view geometry (``two_view_start``: each pair of neighbouring frames' relative
pose, scaled to the predicted depth), the shot is also solved from that geometry with matches the
prediction does not guide, and the better fit is kept (``_better``). The angle is taken over
``TWO_VIEW_SPAN`` frames, as a chain drifts. On the benchmark's orbit, whose network cameras are 37
degrees off, the first solve settled at 0.46 px RMS turned 94 degrees from the chain over the shot
(CG-stick 83 / 207 px); restarted, 0.24 / 0.51 px. From the true cameras the chain is within 0.5 to
1.4 degrees of them over 10 frames on the walk, the nodal pan, the hand-held walk and the orbit, 3.8
on the dolly and 6.0 on the distorted walk (a pinhole chain on a barrel lens): a restart that is
tried where it is not needed costs a first solve, and the better fit still decides. Better is more
frames solved at a comparable RMS, else a lower RMS on about as many observations: on the nodal
pan from cameras turned 10 degrees, the guided first solve lost 8 frames and kept 14 500
observations at 0.041 px RMS, 5.9 to 13 degrees off, the restart all 24 frames and 39 800 at 0.050
px, 0.01 degrees off (the RMS alone kept the first).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..contract import LENS_MODELS
from ..geometry import distort_radial, rotation_angle_deg
from .bundle import CameraSolve, SolveError, Tracks, bundle_adjust
from .tracks import (RANSAC_PX, align_tracks, chain_tracks, descriptor_matches, detect, guided, match_pairs,
                     overlapping_pairs, verified_matches)

FIRST_GUIDE = 0.05  # of the image diagonal: feed-forward cameras are off by degrees
GUIDES_PX = (16.0, 4.0)  # epipolar tolerance of the matches after each solve
MAX_FOCAL_CHANGE = 3.0  # a solved focal further than this factor from the start has run away
MAX_DISTORTION = 0.1  # of the image diagonal: the most a solved distortion may move the corners
COVERAGE_CELLS = 4  # the frame cut into 4 x 4 cells to measure how much of it tracks reach
MIN_FOCAL_COVERAGE = 0.5  # share of those cells the first tracks must reach for the first solve to refine the focal
MIN_LENS_TURN_DEG = 1.0  # the lens is held where the solved cameras turn less (see the module docstring)
START_TURN_DEG = 3.0  # the first solve holds the focal where the starting cameras do (theirs are off by degrees)
NODAL_KEPT = 0.9  # a shot is nodal where a nodal first fit keeps this share of the free fit's observations
COMPARABLE_RMS = 1.25, 0.1  # an RMS at most this factor of another fit's plus these px is as good
TWO_VIEW_MIN_INLIERS = 30  # inliers a neighbouring pair's own relative pose needs to restart the solve
TWO_VIEW_AGREEMENT_DEG = 15.0  # a first solve turned further from the two-view chain is tried against a restart
TWO_VIEW_SPAN = 10  # ... measured on the turns over this many frames
TWO_VIEW_KEPT = 0.9  # a restart solving as many frames must keep this share of the first's observations (and fit better)
NODAL_TRIAL_TRACKS = 4000  # the two trial fits run on at most this many tracks (a long shot's would double its first fit)


@dataclass(frozen=True)
class SolveOptions:
    """The matchmover's knobs: frames matched with the next ``window`` frames, the ``lens`` model
    (``contract.LENS_MODELS``), ``fixed_focal`` (keep the focal and principal point as started),
    ``nodal`` (a rotation-only, tripod shot, one optical centre: True, False, or None to detect it;
    see the module docstring)."""

    window: int = 5
    lens: str = "RADIAL"
    fixed_focal: bool = False
    nodal: bool | None = None

    def __post_init__(self):
        if isinstance(self.window, bool) or not isinstance(self.window, int) or not 1 <= self.window <= 64:
            raise SolveError(f"solve window must be a whole number of frames in 1..64, got {self.window!r}")
        if self.lens not in LENS_MODELS:
            raise SolveError(f"unknown lens model {self.lens!r}; expected one of {list(LENS_MODELS)}")
        if self.nodal not in (None, True, False):
            raise SolveError(f"nodal must be True, False or None (detect), got {self.nodal!r}")


def solve_report(solve: CameraSolve, options: SolveOptions) -> dict:
    """The JSON-ready ``solve`` section of result.json."""
    worst = np.argsort(np.nan_to_num(solve.frame_rms_px, nan=np.inf))[::-1][:5]
    return {"lens": {"model": solve.lens.model, **solve.lens.params, "size": list(solve.lens.size)},
            "distortion": solve.lens.distortion, "rms_px": solve.rms_px,
            "frame_rms_px": [None if not np.isfinite(e) else float(e) for e in solve.frame_rms_px],
            "observations": solve.observations.tolist(), "frames_solved": int(solve.solved.sum()),
            "worst_frames": worst.tolist(), "rounds": solve.rounds, "terminations": solve.terminations,
            "window": options.window, "fixed_focal": options.fixed_focal, "nodal": solve.nodal,
            "nodal_detection": solve.detection, "notes": solve.notes}


def solve_shot(images, c2w: np.ndarray, K: np.ndarray, depth: np.ndarray, *, window: int = 5, lens: str = "RADIAL",
               fixed_poses=None, fixed_intrinsics: bool = False, max_features: int = 4000,
               nodal: bool | None = None, progress=None) -> CameraSolve:
    """Solve the cameras of ``images`` (S frames of one size) from the predicted ``c2w`` [S, 4, 4],
    ``K`` [S, 3, 3] and ``depth`` [S, H, W] (see the module docstring; ``nodal`` True not with given
    poses, None detects it where no pose is given). ``progress(fraction)`` is called as each matching
    and each adjustment ends (equal steps)."""
    H, W = np.shape(images[0])[:2]
    steps = 2 * (1 + len(GUIDES_PX))
    done = iter(range(1, steps + 1))

    def step():
        if progress is not None:
            progress(next(done) / steps)

    features = detect(images, max_features)
    guide = FIRST_GUIDE * float(np.hypot(W, H))
    far = overlapping_pairs(features, window, c2w, K, depth, (W, H))
    candidates = descriptor_matches(features, window, far)  # every round's matches start here
    verified = verified_matches(features, candidates)  # the guided, two-view and restarted tracks start here
    tracks = align_tracks(images, chain_tracks(features, guided(features, verified, c2w, K, depth, guide)))
    step()

    positive = depth[np.isfinite(depth) & (depth > 0)]
    scene_depth = float(np.median(positive)) if positive.size else 1.0
    coverage = _coverage(tracks, W, H)
    first = dict(lens=lens, fixed_poses=fixed_poses, fixed_intrinsics=fixed_intrinsics,
                 refine_focal=_first_refines_focal(coverage, c2w), refine_distortion=False, depth=scene_depth)
    fixed = fixed_poses is not None and np.any(fixed_poses)
    if nodal is None and fixed:
        nodal = False
    solve = failure = restart = None
    try:
        solve, nodal_found, detection = _first_solve(tracks, c2w, K, (W, H), first, nodal)
    except SolveError as e:
        if fixed:
            raise
        failure = e
    if not fixed:
        # The network's cameras may not solve, or solve to a wrong minimum (a dolly predicted backwards, an
        # orbit tens of degrees off): where the first solve fails or turns away from the frames' own
        # two-view geometry, the shot is also solved from that geometry, with matches the prediction does
        # not guide, and the better fit is kept.
        pairwise = two_view_start(features, verified, c2w, K, depth, (W, H))
        away = None if solve is None else _turn_away_deg(solve.c2w, pairwise)
        if solve is None or away > TWO_VIEW_AGREEMENT_DEG:
            within = {pair: m for pair, m in verified.items() if pair[1] - pair[0] <= window}
            restart_tracks = align_tracks(images, chain_tracks(features, within))
            restart_coverage = _coverage(restart_tracks, W, H)
            options = dict(first, refine_focal=_first_refines_focal(restart_coverage, pairwise))
            try:
                restarted = _first_solve(restart_tracks, pairwise, K, (W, H), options, nodal)
            except SolveError:
                if solve is None:
                    raise failure from None
                restarted = None
            if restarted is not None and (solve is None or _better(restarted[0], solve)):
                why = f"({failure})" if solve is None else f"(its first solve turned {away:.1f} degrees away from it)"
                restart = f"restarted from the frames' two-view geometry: the predicted cameras did not solve {why}"
                (solve, nodal_found, detection), tracks, coverage = restarted, restart_tracks, restart_coverage
    nodal = nodal_found
    turn = _turn_deg(solve.c2w)
    step()

    # From the network's start (focal off by tens of per cent) the distortion waits for the pinhole
    # first solve; each solve's epipolar lines then guide the matches (not the network's depth: the
    # solve knows the geometry better), with a tolerance that shrinks as the cameras improve. The lines
    # are a pinhole camera's, so the keypoints are taken out of the solved distortion first. On the
    # benchmark's distorted walk (k1 -0.08: 12.6 px at the corners), the distortion freed in the last
    # solve only left CG-stick 0.135 / 0.300 px, focal +0.20 %; freed in both re-guided solves, 0.078 /
    # 0.180, +0.11 %; with the keypoints undistorted too, 0.067 / 0.157, +0.09 %. One optical centre
    # draws no epipolar lines: there the rotations carry each keypoint over (at any depth).
    guide_depth = np.broadcast_to(np.float32(scene_depth), (len(c2w), H, W)) if nodal else None
    for tolerance in GUIDES_PX:
        solved_K = np.repeat(solve.lens.K[None], len(c2w), axis=0)
        tracks = align_tracks(images, chain_tracks(features, match_pairs(
            _undistorted(features, solve.lens), candidates, solve.c2w, solved_K, guide_depth, tolerance)))
        step()
        solve = bundle_adjust(tracks, solve.c2w, solved_K, (W, H), lens=lens, fixed_poses=fixed_poses,
                              fixed_intrinsics=fixed_intrinsics, nodal=nodal, depth=scene_depth,
                              distortion=solve.lens.distortion, refine_focal=turn >= MIN_LENS_TURN_DEG,
                              refine_distortion=turn >= MIN_LENS_TURN_DEG)
        step()
    final = solve
    final.notes.append(f"tracks: {len(np.unique(tracks.track))} over {len(c2w)} frames (window {window})")
    final.detection = detection
    if restart:
        final.notes.append(restart)
    if turn < MIN_LENS_TURN_DEG and not fixed_intrinsics:
        final.notes.append(f"the cameras turn {turn:.2f} degrees at most: a camera that only moves does not fix its "
                           f"lens, held as it started (focal {solve.lens.K[0, 0]:.1f} px); give the lens (focal "
                           "length, distortion) to set it")
    elif coverage < MIN_FOCAL_COVERAGE:
        final.notes.append(f"the first solve kept the starting focal: its tracks reached {coverage:.0%} of the frame")
    _check_lens(final, float(np.median(K[:, 0, 0])), W, H)
    return final


def _first_solve(tracks, c2w, K, size, options: dict, nodal: bool | None) -> tuple[CameraSolve, bool, str | None]:
    """(the first adjustment, whether the shot is nodal, the detection's words or None): detected where
    ``nodal`` is None; SolveError where it fails or its focal runs away from the start."""
    if nodal is None:
        solve, nodal, detection = _detect_nodal(tracks, c2w, K, size, options)
    else:
        solve, detection = bundle_adjust(tracks, c2w, K, size, nodal=nodal, **options), None
    _check_focal(solve, float(np.median(K[:, 0, 0])))
    return solve, nodal, detection


def _turn_away_deg(c2w: np.ndarray, other: np.ndarray) -> float:
    """The largest angle, degrees, between two sets of cameras' turns from each frame to the frame
    ``TWO_VIEW_SPAN`` on (or the last): a chain of pairwise poses drifts over a long shot."""
    span = min(TWO_VIEW_SPAN, len(c2w) - 1)
    a = np.einsum("sji,sjk->sik", c2w[:-span, :3, :3], c2w[span:, :3, :3])
    b = np.einsum("sji,sjk->sik", other[:-span, :3, :3], other[span:, :3, :3])
    return float(rotation_angle_deg(np.einsum("sji,sjk->sik", a, b)).max())


def _better(candidate: CameraSolve, incumbent: CameraSolve) -> bool:
    """Whether ``candidate`` is the better solve: more frames solved at a ``_comparable`` RMS, or as
    many at a lower RMS with at least ``TWO_VIEW_KEPT`` of the incumbent's observations."""
    frames, others = int(candidate.solved.sum()), int(incumbent.solved.sum())
    if frames != others:
        return frames > others and _comparable(candidate, incumbent)
    return bool(candidate.rms_px < incumbent.rms_px and
                candidate.observations.sum() >= TWO_VIEW_KEPT * incumbent.observations.sum())


def _comparable(fit: CameraSolve, other: CameraSolve) -> bool:
    """Whether ``fit``'s RMS is as good as ``other``'s, within ``COMPARABLE_RMS``."""
    return bool(fit.rms_px <= COMPARABLE_RMS[0] * other.rms_px + COMPARABLE_RMS[1])


def two_view_start(features, matches: dict, c2w: np.ndarray, K: np.ndarray, depth: np.ndarray,
                   size: tuple[int, int]) -> np.ndarray:
    """Starting cameras [S, 4, 4] chained from each pair of neighbouring frames' own relative pose
    (an essential matrix by LO-RANSAC on their unguided ``matches``, as ``tracks.verified_matches``
    gives them, COLMAP's; the lens the median of
    ``K`` with its principal point at the image centre), in the frame of ``c2w``'s first camera: the
    unit baseline of each pair scaled so its triangulated depths match ``depth`` [S, H, W] (median
    ratio). A pair with fewer than ``TWO_VIEW_MIN_INLIERS`` inliers keeps the step between its
    ``c2w``."""
    import pycolmap

    W, H = size
    f = float(np.median(K[:, [0, 1], [0, 1]]))
    camera = pycolmap.Camera(model="SIMPLE_PINHOLE", width=int(W), height=int(H), params=[f, W / 2, H / 2])
    ransac = pycolmap.RANSACOptions()
    ransac.max_error = RANSAC_PX  # px (the camera carries it onto the image plane)
    ransac.min_num_trials, ransac.max_num_trials, ransac.random_seed = 100, 2000, 0  # its 100 000 took 9 s a pair
    out = np.array(c2w, np.float64).copy()
    for a in range(len(c2w) - 1):
        step = np.linalg.inv(c2w[a]) @ c2w[a + 1]  # camera b in camera a's frame, as predicted
        pairs = matches.get((a, a + 1), np.zeros((0, 2), int))
        xa, xb = features[a][0][pairs[:, 0]], features[a + 1][0][pairs[:, 1]]
        found = pycolmap.estimate_relative_pose(camera, xa, camera, xb, ransac) if len(pairs) >= 8 else None
        if found is not None and found["num_inliers"] >= TWO_VIEW_MIN_INLIERS:
            inlier = np.asarray(found["inlier_mask"], bool)
            b_from_a = np.eye(4)
            b_from_a[:3, :4] = found["cam2_from_cam1"].matrix()
            za = _pair_depths(camera.cam_from_img(xa[inlier]), camera.cam_from_img(xb[inlier]), b_from_a)
            rows = np.clip(xa[inlier, 1].astype(int), 0, H - 1)
            cols = np.clip(xa[inlier, 0].astype(int), 0, W - 1)
            ratio = depth[a][rows, cols] / za
            ratio = ratio[np.isfinite(ratio) & (ratio > 0)]
            if len(ratio) >= TWO_VIEW_MIN_INLIERS:
                b_from_a[:3, 3] *= float(np.median(ratio))
                step = np.linalg.inv(b_from_a)
        out[a + 1] = out[a] @ step
    return out


def _pair_depths(ray_a: np.ndarray, ray_b: np.ndarray, b_from_a: np.ndarray) -> np.ndarray:
    """[N] depth in camera a of each correspondence (normalised image points ``ray_a``, ``ray_b``
    [N, 2]) triangulated by least squares from z_b x_b = R z_a x_a + t; NaN behind either camera."""
    R, t = b_from_a[:3, :3], b_from_a[:3, 3]
    xa = np.column_stack([ray_a, np.ones(len(ray_a))]) @ R.T
    xb = np.column_stack([ray_b, np.ones(len(ray_b))])
    A = np.stack([xa, -xb], axis=2)  # [N, 3, 2]
    normal = np.einsum("nki,nkj->nij", A, A) + 1e-12 * np.eye(2)
    z = np.linalg.solve(normal, np.einsum("nki,k->ni", A, -t)[..., None])[..., 0]
    return np.where((z[:, 0] > 0) & (z[:, 1] > 0), z[:, 0], np.nan)


def _detect_nodal(tracks, c2w, K, size, options: dict) -> tuple[CameraSolve, bool, str]:
    """(the first solve, whether the shot is nodal, why): the first adjustment (``options``) run free and
    nodal, compared as in the module docstring, on at most ``NODAL_TRIAL_TRACKS`` of the tracks (the
    chosen model then fitted to all of them); a shot whose tracks do not triangulate free is nodal
    where the nodal fit runs."""
    trial = _track_sample(tracks, NODAL_TRIAL_TRACKS)
    free = tripod = failure = None
    try:
        free = bundle_adjust(trial, c2w, K, size, nodal=False, **options)
    except SolveError as e:
        failure = e
    try:
        tripod = bundle_adjust(trial, c2w, K, size, nodal=True, **options)
    except SolveError:
        if free is None:
            raise failure from None
    if tripod is None:
        nodal, why = False, "not a nodal shot: a nodal fit failed"
    elif free is None:
        nodal, why = True, f"a nodal shot: a free fit failed ({failure})"
    else:
        kept = tripod.observations.sum() / max(free.observations.sum(), 1)
        nodal = bool(kept >= NODAL_KEPT and _comparable(tripod, free))
        why = (f"{'a nodal' if nodal else 'not a nodal'} shot: a nodal fit kept {kept:.0%} of a free fit's "
               f"observations at {tripod.rms_px:.3f} px against {free.rms_px:.3f} px")
    if trial is not tracks:
        why += f" ({len(np.unique(trial.track))} of {len(np.unique(tracks.track))} tracks)"
        return bundle_adjust(tracks, c2w, K, size, nodal=nodal, **options), nodal, why
    return (tripod if nodal else free), nodal, why


def _track_sample(tracks: Tracks, count: int) -> Tracks:
    """``tracks`` itself where it holds at most ``count`` tracks, else ``count`` of them drawn at random
    (seeded: the same shot decides the same way every run)."""
    ids = np.unique(tracks.track)
    if len(ids) <= count:
        return tracks
    keep = np.isin(tracks.track, np.random.default_rng(0).choice(ids, count, replace=False))
    return Tracks(tracks.frame[keep], tracks.track[keep], tracks.xy[keep])


def _undistorted(features, lens) -> list:
    """``features`` with their keypoints where a pinhole camera of ``lens``'s K sees them."""
    if not any(lens.distortion.values()):
        return features
    return [(lens.pinhole_pixels(xy), desc) for xy, desc in features]


def _first_refines_focal(coverage: float, c2w: np.ndarray) -> bool:
    """Whether the first solve refines the focal: its tracks reach ``MIN_FOCAL_COVERAGE`` of the frame
    and its starting cameras ``c2w`` turn ``START_TURN_DEG`` or more."""
    return coverage >= MIN_FOCAL_COVERAGE and _turn_deg(c2w) >= START_TURN_DEG


def _turn_deg(c2w: np.ndarray) -> float:
    """The largest angle, degrees, between the first camera's rotation and any other's."""
    return float(rotation_angle_deg(np.einsum("ji,sjk->sik", c2w[0, :3, :3], c2w[:, :3, :3])).max())


def _coverage(tracks, W: int, H: int) -> float:
    """Share of the frame's ``COVERAGE_CELLS`` x ``COVERAGE_CELLS`` cells that hold an observation."""
    cells = np.clip((tracks.xy / [W, H] * COVERAGE_CELLS).astype(int), 0, COVERAGE_CELLS - 1)
    return len(np.unique(cells[:, 0] * COVERAGE_CELLS + cells[:, 1])) / COVERAGE_CELLS ** 2


def _check_lens(solve: CameraSolve, start_focal: float, W: int, H: int) -> None:
    """SolveError when the solve ran away: a focal more than ``MAX_FOCAL_CHANGE`` times from its start
    or a distortion that moves the image corners by more than ``MAX_DISTORTION`` of the diagonal."""
    _check_focal(solve, start_focal)
    shift = _distortion_px(solve, W, H)
    if not shift <= MAX_DISTORTION * np.hypot(W, H):
        raise SolveError(f"the solve ran away: its distortion moves the image corners by {shift:.0f} px "
                         f"(k1 {solve.lens.distortion['k1']:.3g}, k2 {solve.lens.distortion['k2']:.3g})")


def _check_focal(solve: CameraSolve, start_focal: float) -> None:
    focal = float(solve.lens.K[0, 0])
    if not 1 / MAX_FOCAL_CHANGE <= focal / start_focal <= MAX_FOCAL_CHANGE:
        raise SolveError(f"the solve ran away: focal {focal:.1f} px from a start of {start_focal:.1f} px (too few "
                         "or wrong tracks)")


def _distortion_px(solve: CameraSolve, W: int, H: int) -> float:
    """The largest displacement the solved distortion causes in the image (at a corner), px."""
    k, f = solve.lens.distortion, solve.lens.K[0, 0]
    corner = np.array([W / 2, H / 2]) / f
    return float(f * np.linalg.norm(distort_radial(corner, k["k1"], k["k2"]) - corner))

