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
``NODAL_RMS`` of it (a factor and a tenth of a pixel: on the tests' plane the free fit kept the
tracks that triangulate at 0.01 px, the nodal fit 132 % of them at 0.02 px). On the benchmark's
shots from the demo model's cameras the nodal fit kept 114 % of the free one's observations at
0.038 against 0.036 px on the nodal pan-tilt, and 25 % (0.86 against 0.14 px) and 35 % (0.88
against 0.18 px) on the walks: parallax a free fit explains and one centre cannot.
True or False is the caller's choice (Blender's tracker calls it Tripod); given poses are never nodal.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..contract import LENS_MODELS
from ..geometry import distort_radial
from .bundle import CameraSolve, SolveError, Tracks, bundle_adjust
from .tracks import align_tracks, chain_tracks, detect, match_pairs, overlapping_pairs

FIRST_GUIDE = 0.05  # of the image diagonal: feed-forward cameras are off by degrees
GUIDES_PX = (16.0, 4.0)  # epipolar tolerance of the matches after each solve
MAX_FOCAL_CHANGE = 3.0  # a solved focal further than this factor from the start has run away
MAX_DISTORTION = 0.1  # of the image diagonal: the most a solved distortion may move the corners
COVERAGE_CELLS = 4  # the frame cut into 4 x 4 cells to measure how much of it tracks reach
MIN_FOCAL_COVERAGE = 0.5  # share of those cells the first tracks must reach for the first solve to refine the focal
NODAL_KEPT = 0.9  # a shot is nodal where a nodal first fit keeps this share of the free fit's observations
NODAL_RMS = 1.25, 0.1  # ... at an RMS at most this factor of the free fit's plus these px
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
    tracks = align_tracks(images, chain_tracks(features, match_pairs(features, window, c2w, K, depth, guide, far)))
    step()

    positive = depth[np.isfinite(depth) & (depth > 0)]
    scene_depth = float(np.median(positive)) if positive.size else 1.0
    coverage = _coverage(tracks, W, H)
    first = dict(lens=lens, fixed_poses=fixed_poses, fixed_intrinsics=fixed_intrinsics,
                 refine_focal=coverage >= MIN_FOCAL_COVERAGE, refine_distortion=False, depth=scene_depth)
    detection = None
    if nodal is None and fixed_poses is not None and np.any(fixed_poses):
        nodal = False
    if nodal is None:
        solve, nodal, detection = _detect_nodal(tracks, c2w, K, (W, H), first)
    else:
        solve = bundle_adjust(tracks, c2w, K, (W, H), nodal=nodal, **first)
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
            _undistorted(features, solve.lens), window, solve.c2w, solved_K, guide_depth, tolerance, far)))
        step()
        solve = bundle_adjust(tracks, solve.c2w, solved_K, (W, H), lens=lens, fixed_poses=fixed_poses,
                              fixed_intrinsics=fixed_intrinsics, nodal=nodal, depth=scene_depth,
                              distortion=solve.lens.distortion)
        step()
    final = solve
    final.notes.append(f"tracks: {len(np.unique(tracks.track))} over {len(c2w)} frames (window {window})")
    final.detection = detection
    if coverage < MIN_FOCAL_COVERAGE:
        final.notes.append(f"the first solve kept the starting focal: its tracks reached {coverage:.0%} of the frame")
    _check_lens(final, float(np.median(K[:, 0, 0])), W, H)
    return final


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
        nodal = bool(kept >= NODAL_KEPT and tripod.rms_px <= NODAL_RMS[0] * free.rms_px + NODAL_RMS[1])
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


def _coverage(tracks, W: int, H: int) -> float:
    """Share of the frame's ``COVERAGE_CELLS`` x ``COVERAGE_CELLS`` cells that hold an observation."""
    cells = np.clip((tracks.xy / [W, H] * COVERAGE_CELLS).astype(int), 0, COVERAGE_CELLS - 1)
    return len(np.unique(cells[:, 0] * COVERAGE_CELLS + cells[:, 1])) / COVERAGE_CELLS ** 2


def _check_lens(solve: CameraSolve, start_focal: float, W: int, H: int) -> None:
    """SolveError when the solve ran away: a focal more than ``MAX_FOCAL_CHANGE`` times from its start
    or a distortion that moves the image corners by more than ``MAX_DISTORTION`` of the diagonal."""
    focal = float(solve.lens.K[0, 0])
    if not 1 / MAX_FOCAL_CHANGE <= focal / start_focal <= MAX_FOCAL_CHANGE:
        raise SolveError(f"the solve ran away: focal {focal:.1f} px from a start of {start_focal:.1f} px (too few "
                         "or wrong tracks)")
    shift = _distortion_px(solve, W, H)
    if not shift <= MAX_DISTORTION * np.hypot(W, H):
        raise SolveError(f"the solve ran away: its distortion moves the image corners by {shift:.0f} px "
                         f"(k1 {solve.lens.distortion['k1']:.3g}, k2 {solve.lens.distortion['k2']:.3g})")


def _distortion_px(solve: CameraSolve, W: int, H: int) -> float:
    """The largest displacement the solved distortion causes in the image (at a corner), px."""
    k, f = solve.lens.distortion, solve.lens.K[0, 0]
    corner = np.array([W / 2, H / 2]) / f
    return float(f * np.linalg.norm(distort_radial(corner, k["k1"], k["k2"]) - corner))

