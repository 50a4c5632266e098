"""Bundle adjustment of a shot's cameras from feature tracks, with COLMAP's solver (pycolmap; Ceres
underneath): triangulate the tracks from the starting cameras, refine poses, one shared lens and
points under a robust (Cauchy) loss, reject the observations that still disagree, re-triangulate,
repeat with a tighter threshold. A nodal (rotation-only) shot (``nodal``) keeps one optical centre:
each track is a direction from it (a point on its mean ray, its depth unobservable and kept), the
first frame's pose fixes the gauge and every other frame's centre is held there by a position prior
(COLMAP's pose-prior bundle adjuster), so rotations, lens and directions are solved without
triangulation.

Conventions: ``c2w`` [S, 4, 4] camera-to-world, OpenCV axes (x right, y down, z forward), in the
caller's frame and units, in and out (the solve's own gauge is mapped back onto the starting
cameras by a similarity, ``geometry.fit_similarity``); pixels in original-image coordinates with
COLMAP's pixel-centre convention (``geometry``: pixel (i, j) covers [i, i+1] x [j, j+1]).

Lens models (one lens for the whole shot, COLMAP's camera models): ``RADIAL`` (default: f, cx, cy,
k1, k2 — square pixels, as every camera body a matchmove sees, and the two radial terms that cover
the barrel / pincushion of photographic lenses; Blender's Polynomial distortion has the same k1,
k2), ``SIMPLE_RADIAL`` (k1 only, for short or low-texture shots), ``OPENCV`` (fx, fy, k1, k2, p1,
p2: anamorphic squeeze or decentred lenses) and ``SIMPLE_PINHOLE`` (no distortion). The principal
point starts at the image centre (given intrinsics: at theirs) and stays there unless
``refine_principal_point`` (it trades off against rotation on narrow lenses).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..contract import LENS_MODELS
from ..geometry import fit_similarity

ROUND_THRESHOLDS_PX = (8.0, 4.0, 2.0)  # reprojection error above which an observation is dropped, per round
MIN_TRACK_LENGTH = 2
START_RAY_ERROR_DEG = 4.0  # angle of an inlier ray when triangulating: feed-forward cameras are off by degrees


class SolveError(ValueError):
    """Tracks or starting cameras that cannot be solved, with the reason."""


@dataclass(frozen=True)
class Tracks:
    """Feature tracks as flat observations: ``frame`` [M] (0-based), ``track`` [M] (track id), ``xy``
    [M, 2] float64 original-image pixels (pixel-centre convention)."""

    frame: np.ndarray
    track: np.ndarray
    xy: np.ndarray

    def __post_init__(self):
        M = len(self.frame)
        if len(self.track) != M or np.shape(self.xy) != (M, 2):
            raise SolveError(f"tracks: frame [{M}], track [{len(self.track)}] and xy {list(np.shape(self.xy))} must "
                             "describe the same observations ([M], [M], [M, 2])")
        if M and not np.isfinite(self.xy).all():
            raise SolveError("tracks: xy holds non-finite pixel coordinates")


@dataclass(frozen=True)
class Lens:
    """A solved lens: COLMAP ``model`` and its ``params`` (names in ``contract.LENS_MODELS``), for ``size`` (W, H)."""

    model: str
    params: dict
    size: tuple

    @property
    def K(self) -> np.ndarray:
        p = self.params
        fx, fy = (p["fx"], p["fy"]) if "fx" in p else (p["f"], p["f"])
        return np.array([[fx, 0.0, p["cx"]], [0.0, fy, p["cy"]], [0.0, 0.0, 1.0]])

    @property
    def distortion(self) -> dict:
        """OpenCV-named coefficients (k1, k2, p1, p2; absent ones 0)."""
        return {k: float(self.params.get(k, 0.0)) for k in ("k1", "k2", "p1", "p2")}

    def pinhole_pixels(self, xy: np.ndarray) -> np.ndarray:
        """Pixels ``xy`` [N, 2] of this lens moved to where a pinhole camera of its ``K`` sees them
        (the distortion taken out, by COLMAP's own camera model)."""
        import pycolmap

        camera = pycolmap.Camera(model=self.model, width=self.size[0], height=self.size[1],
                                 params=[self.params[name] for name in LENS_MODELS[self.model]])
        K = self.K
        return camera.cam_from_img(np.asarray(xy, np.float64).reshape(-1, 2)) @ K[:2, :2].T + K[:2, 2]


@dataclass
class CameraSolve:
    """A bundle adjustment's result: ``c2w`` [S, 4, 4] (caller's frame), ``lens``, ``points`` [P, 3]
    (caller's frame), per-frame ``rms_px`` [S] (NaN without observations) and ``observations`` [S]
    after the last round, the overall ``rms_px``, the ``rounds`` run and how each ended (``terminations``,
    Ceres' words: CONVERGENCE, NO_CONVERGENCE, ...), whether it was ``nodal``, and where the shot's
    solve detected that, the ``detection``'s decision and figures (``shot.solve_shot``)."""

    c2w: np.ndarray
    lens: Lens
    points: np.ndarray
    frame_rms_px: np.ndarray
    observations: np.ndarray
    rms_px: float
    rounds: int
    terminations: list
    notes: list = field(default_factory=list)
    nodal: bool = False
    detection: str | None = None

    @property
    def solved(self) -> np.ndarray:
        """[S] bool: frames with enough observations left to be constrained (6 or more)."""
        return self.observations >= 6


def _initial_params(model: str, K: np.ndarray, centre: tuple[float, float] | None,
                    distortion: dict | None) -> list[float]:
    """The lens's starting parameters: focal lengths the median of ``K``'s, the principal point
    ``centre`` where given (the image centre: the network's is off by pixels, a lens's rarely is) or
    ``K``'s median, the ``distortion``'s coefficients where given (OpenCV names), else 0."""
    fx, fy = float(np.median(K[:, 0, 0])), float(np.median(K[:, 1, 1]))
    cx, cy = centre if centre is not None else (float(np.median(K[:, 0, 2])), float(np.median(K[:, 1, 2])))
    start = {**(distortion or {}), "f": (fx + fy) / 2, "fx": fx, "fy": fy, "cx": cx, "cy": cy}
    return [float(start.get(name, 0.0)) for name in LENS_MODELS[model]]


def _rigid(c2w: np.ndarray):
    import pycolmap

    return pycolmap.Rigid3d(np.linalg.inv(c2w)[:3, :4])


def _c2w(cam_from_world) -> np.ndarray:
    out = np.eye(4)
    out[:3, :4] = cam_from_world.matrix()
    return np.linalg.inv(out)


def bundle_adjust(tracks: Tracks, c2w: np.ndarray, K: np.ndarray, size: tuple[int, int], *, lens: str = "RADIAL",
                  fixed_poses=None, fixed_intrinsics: bool = False, refine_principal_point: bool = False,
                  refine_focal: bool = True, refine_distortion: bool = True, thresholds_px=ROUND_THRESHOLDS_PX,
                  loss_scale_px: float = 1.0, nodal: bool = False, depth: float = 1.0,
                  distortion: dict | None = None) -> CameraSolve:
    """Refine the cameras ``c2w`` [S, 4, 4] and intrinsics ``K`` [S, 3, 3] (their medians start the one
    shared lens) of frames of ``size`` (W, H) from ``tracks``. ``fixed_poses`` [S] bool keeps those
    poses as given (user priors); ``fixed_intrinsics`` keeps focal and principal point (the distortion
    is still solved unless ``lens`` has none or ``refine_distortion`` is off: then it stays 0, as a
    start whose focal is far off needs, or the distortion soaks up the focal's error); ``refine_focal``
    off keeps the focal as started (the principal point still starts at the image centre). One round per
    entry of ``thresholds_px``: triangulate the tracks that have no point, bundle-adjust, drop
    observations farther than the threshold. ``nodal``: one optical centre for every frame (the
    median of the start's; not with ``fixed_poses``), tracks placed at ``depth`` (the caller's units)
    on their mean rays instead of triangulated. ``distortion`` (OpenCV names, as ``Lens.distortion``)
    starts the lens's distortion (0 without), and stays so where it is not refined."""
    import pycolmap

    if lens not in LENS_MODELS:
        raise SolveError(f"unknown lens model {lens!r}; expected one of {list(LENS_MODELS)}")
    c2w, K = np.asarray(c2w, np.float64), np.asarray(K, np.float64)
    S = len(c2w)
    if c2w.shape != (S, 4, 4) or K.shape != (S, 3, 3) or S < 2:
        raise SolveError(f"bundle adjustment needs 2 or more frames with c2w [S,4,4] and K [S,3,3], got "
                         f"{list(c2w.shape)} and {list(K.shape)}")
    if len(tracks.frame) and (tracks.frame.min() < 0 or tracks.frame.max() >= S):
        raise SolveError(f"tracks name frames outside 0..{S - 1}")
    fixed = np.zeros(S, bool) if fixed_poses is None else np.asarray(fixed_poses, bool)
    if nodal and fixed.any():
        raise SolveError("a nodal solve moves every camera onto one optical centre: not with given poses")
    W, H = size
    start_c2w = c2w
    if nodal:
        c2w = c2w.copy()
        c2w[:, :3, 3] = np.median(c2w[:, :3, 3], axis=0)

    rec = pycolmap.Reconstruction()
    centre = None if fixed_intrinsics else (W / 2, H / 2)
    camera = pycolmap.Camera(model=lens, width=int(W), height=int(H),
                             params=_initial_params(lens, K, centre, distortion), camera_id=1)
    rec.add_camera_with_trivial_rig(camera)
    order = np.lexsort((tracks.track, tracks.frame))
    frame, track, xy = tracks.frame[order], tracks.track[order], np.asarray(tracks.xy, np.float64)[order]
    starts = np.searchsorted(frame, np.arange(S + 1))
    for i in range(S):
        image = pycolmap.Image(name=f"frame_{i:06d}", keypoints=xy[starts[i]:starts[i + 1]], camera_id=1,
                               image_id=i + 1)
        rec.add_image_with_trivial_frame(image, _rigid(c2w[i]))
    if nodal:  # anchors: frames without observations whose centres make the priors' alignment well posed
        for j, direction in enumerate(_anchor_directions(S)):
            anchor = np.eye(4)
            anchor[:3, 3] = c2w[0, :3, 3] + depth * direction
            rec.add_image_with_trivial_frame(pycolmap.Image(name=f"anchor_{j}", keypoints=np.zeros((0, 2)), camera_id=1,
                                                            image_id=S + 1 + j), _rigid(anchor))
    members: dict[int, list[tuple[int, int]]] = {}  # track id -> [(frame, point2D index)]
    for k, (f, t) in enumerate(zip(frame, track)):
        members.setdefault(int(t), []).append((int(f), k - starts[f]))
    members = {t: m for t, m in members.items() if len({f for f, _ in m}) == len(m) >= MIN_TRACK_LENGTH}
    if not members:
        raise SolveError("no track is seen in two or more frames: nothing to triangulate")

    options = pycolmap.BundleAdjustmentOptions()
    options.print_summary = False
    options.refine_focal_length = refine_focal and not fixed_intrinsics
    options.refine_principal_point = refine_principal_point and not fixed_intrinsics
    options.refine_extra_params = refine_distortion and lens != "SIMPLE_PINHOLE"
    options.ceres.loss_function_type = pycolmap.LossFunctionType.CAUCHY
    options.ceres.loss_function_scale = loss_scale_px
    options.ceres.solver_options.num_threads = -1
    options.ceres.solver_options.max_num_iterations = NODAL_MAX_ITERATIONS if nodal else 500
    if nodal:  # a direction's depth is unobservable: a bounded trust region keeps the steps regular
        options.ceres.solver_options.max_trust_region_radius = NODAL_TRUST_RADIUS
    triangulation = pycolmap.EstimateTriangulationOptions()
    triangulation.ransac.max_error = np.radians(START_RAY_ERROR_DEG)
    triangulation.min_tri_angle = np.radians(0.5)
    point_of: dict[int, int] = {}
    terminations = []
    for threshold in thresholds_px:
        if nodal:
            _place_on_rays(rec, members, point_of, c2w[0, :3, 3], depth)
        else:
            _triangulate(rec, members, point_of, triangulation)
        _complete_tracks(rec, members, point_of, threshold)
        if rec.num_points3D() < 3:
            raise SolveError(f"only {rec.num_points3D()} tracks triangulate from the starting cameras (too little "
                             "parallax or too few matches)")
        terminations.append(_adjust(rec, options, fixed, c2w[0, :3, 3] if nodal else None, depth))
        _drop_outliers(rec, threshold)
        lost = [] if nodal else _relocalize(rec, members, point_of, fixed, threshold)
        if lost:  # frames that had lost their tracks are placed again by PnP: one more adjustment
            _complete_tracks(rec, members, point_of, threshold)
            terminations.append(_adjust(rec, options, fixed))
            _drop_outliers(rec, threshold)

    solved = np.array([_c2w(rec.images[i + 1].cam_from_world()) for i in range(S)])
    sim = fit_similarity(solved, start_c2w) if fixed.sum() < 2 else None
    out_c2w = sim.cameras(solved) if sim is not None else solved
    out_c2w[fixed] = c2w[fixed]
    points = np.array([p.xyz for p in rec.points3D.values()]).reshape(-1, 3)
    frame_rms, counts = _frame_errors(rec, S)
    cam = rec.cameras[1]
    all_errors = np.concatenate([e for e in frame_rms.values()]) if frame_rms else np.zeros(0)
    return CameraSolve(
        c2w=out_c2w, lens=Lens(lens, dict(zip(LENS_MODELS[lens], map(float, cam.params))), (int(W), int(H))),
        points=sim.points(points) if sim is not None else points,
        frame_rms_px=np.array([np.sqrt(np.mean(frame_rms[i] ** 2)) if i in frame_rms else np.nan for i in range(S)]),
        observations=counts, rms_px=float(np.sqrt(np.mean(all_errors ** 2))) if len(all_errors) else float("nan"),
        rounds=len(thresholds_px), terminations=terminations, nodal=nodal)


# Of the track depth: how far a nodal solve's position prior lets a centre move. The tracks' depths are free,
# so a centre that moves gives every track a parallax to fit its noise with (at 1e-3 the benchmark's nodal
# plate fitted 0.13 px where its true cameras leave 0.21, the focal 1.7 % off); at 1e-6 a track a tenth of
# the depth away sees 0.005 px of parallax at a focal of 500 px.
NODAL_CENTRE_STD = 1e-6
NODAL_TRUST_RADIUS = 1e6  # Ceres' default 1e16 lets the rank-deficient steps fail Cholesky hundreds of times
# COLMAP's own default. A nodal adjustment never meets Ceres' gradient tolerance (its unobservable depths), so
# it ran all of the 500 steps a free one may take: the benchmark's nodal pan-tilt solves to the same cameras and
# lens (CG-stick 0.028 / 0.073 px, focal -0.029 %) at 100 steps, in 144 s instead of 270.
NODAL_MAX_ITERATIONS = 100


def _adjust(rec, options, fixed: np.ndarray, nodal_centre: np.ndarray | None = None, depth: float = 1.0) -> str:
    """One bundle adjustment of every frame (the fixed ones constant; else three points fix the gauge).
    With ``nodal_centre``: the first frame constant and every other frame's centre held at it by a
    position prior of ``NODAL_CENTRE_STD * depth``."""
    import pycolmap

    config = pycolmap.BundleAdjustmentConfig()
    for i in range(len(fixed)):
        config.add_image(i + 1)
        if fixed[i] or (nodal_centre is not None and i == 0):
            config.set_constant_rig_from_world_pose(i + 1)
    if nodal_centre is None:
        if fixed.sum() < 2:
            config.fix_gauge(pycolmap.BundleAdjustmentGauge.THREE_POINTS)
        return pycolmap.create_default_bundle_adjuster(options, config, rec).solve().termination_type.name
    std = NODAL_CENTRE_STD * depth
    S = len(fixed)
    priors = []
    for image_id in range(2, S + 1 + len(_anchor_directions(S))):
        image = rec.images[image_id]
        if image_id > S:  # the anchors (see bundle_adjust): constant, at their own centres
            config.add_image(image_id)
            config.set_constant_rig_from_world_pose(image.frame_id)
        position = image.projection_center() if image_id > S else np.asarray(nodal_centre, float)
        priors.append(pycolmap.PosePrior(corr_data_id=image.data_id, position=position,
                                         position_covariance=np.eye(3) * std ** 2,
                                         coordinate_system=pycolmap.PosePriorCoordinateSystem.CARTESIAN))
    prior_options = pycolmap.PosePriorBundleAdjustmentOptions()
    prior_options.alignment_ransac.random_seed = 0  # the same shot solves the same way every run
    adjuster = pycolmap.create_pose_prior_bundle_adjuster(options, prior_options, config, priors, rec)
    return adjuster.solve().termination_type.name


def _anchor_directions(frames: int) -> np.ndarray:
    """[max(3, frames), 3] unit directions (a Fibonacci half-sphere: no two on one line through the
    centre) of a nodal solve's anchors, one per frame:
    COLMAP's pose-prior adjuster first aligns the reconstruction to the priors by RANSAC on 3 centres,
    and every frame's centre is the same point, so a sample needs two anchors to be well posed. With
    three anchors on a 300-frame walk almost no sample had two: the alignment came out wrong or not at
    all, and the 'nodal' trial fit moved its centres by 1.3 % of the depth (0.24 to 0.44 px RMS from one
    run to the next, a walk taken for a tripod shot); with an anchor a frame half the samples do."""
    n = max(3, frames)
    k = np.arange(n) + 0.5
    z = 1 - k / n
    angle = np.pi * (1 + 5 ** 0.5) * k
    r = np.sqrt(1 - z ** 2)
    return np.column_stack([r * np.cos(angle), r * np.sin(angle), z])


def _relocalize(rec, members: dict, point_of: dict, fixed: np.ndarray, threshold: float) -> list[int]:
    """Frames (not fixed) that keep under half of their observations of triangulated tracks are placed
    again by robust PnP against those points (a start far off, or a solve that pulled the frame
    away); returns the frames moved."""
    import pycolmap

    camera, moved = rec.cameras[1], []
    seen: dict[int, list] = {}
    for t, obs in members.items():
        point_id = point_of.get(t)
        if point_id is not None and rec.exists_point3D(point_id):
            for f, k in obs:
                seen.setdefault(f, []).append((k, point_id))
    estimation = pycolmap.AbsolutePoseEstimationOptions()
    estimation.ransac.max_error = threshold
    for f, obs in seen.items():
        image = rec.images[f + 1]
        attached = sum(image.points2D[k].has_point3D() for k, _ in obs)
        if fixed[f] or len(obs) < 6 or attached >= len(obs) / 2:
            continue
        found = pycolmap.estimate_and_refine_absolute_pose(
            np.array([image.points2D[k].xy for k, _ in obs]), np.array([rec.points3D[i].xyz for _, i in obs]),
            camera, estimation)
        if found is not None and found["num_inliers"] > attached:
            rec.frames[image.frame_id].set_cam_from_world(image.camera_id, found["cam_from_world"])
            moved.append(f)
    return moved


def _unplaced(rec, members: dict, point_of: dict):
    """(track id, its observations [(frame, point2D index)] not yet on a point) of every track
    without a 3D point that keeps ``MIN_TRACK_LENGTH`` such observations."""
    for t, obs in members.items():
        if t in point_of and rec.exists_point3D(point_of[t]):
            continue
        obs = [(f, k) for f, k in obs if not rec.images[f + 1].points2D[k].has_point3D()]
        if len(obs) >= MIN_TRACK_LENGTH:
            yield t, obs


def _triangulate(rec, members: dict, point_of: dict, options) -> None:
    """Triangulate every track without a 3D point from the current cameras (robustly: LO-RANSAC on
    the rays); its inlier observations become the point's track."""
    import pycolmap

    camera = rec.cameras[1]
    for t, obs in _unplaced(rec, members, point_of):
        points = np.array([rec.images[f + 1].points2D[k].xy for f, k in obs])
        poses = [rec.images[f + 1].cam_from_world() for f, _ in obs]
        found = pycolmap.estimate_triangulation(points, poses, [camera] * len(obs), options)
        if found is None:
            continue
        kept = pycolmap.Track()
        for (f, k), inlier in zip(obs, found["inliers"]):
            if inlier:
                kept.add_element(f + 1, k)
        if kept.length() >= MIN_TRACK_LENGTH:
            point_of[t] = rec.add_point3D(found["xyz"], kept, np.zeros(3, np.uint8))


def _place_on_rays(rec, members: dict, point_of: dict, centre: np.ndarray, depth: float) -> None:
    """A nodal shot's tracks without a 3D point: each becomes the point at ``depth`` from ``centre``
    along the mean of its observations' rays, with the observations whose ray is within
    ``START_RAY_ERROR_DEG`` of it (the start's rotations are off by degrees) as its track."""
    import pycolmap

    camera = rec.cameras[1]
    for t, obs in _unplaced(rec, members, point_of):
        rays = []
        for f, k in obs:
            xy = camera.cam_from_img(rec.images[f + 1].points2D[k].xy)
            ray = rec.images[f + 1].cam_from_world().rotation.inverse() * np.r_[xy, 1.0] if xy is not None else None
            rays.append(np.full(3, np.nan) if ray is None else ray / np.linalg.norm(ray))
        rays = np.array(rays)
        mean = np.nanmedian(rays, axis=0)
        mean /= np.linalg.norm(mean)
        inlier = rays @ mean > np.cos(np.radians(START_RAY_ERROR_DEG))
        if inlier.sum() < MIN_TRACK_LENGTH:
            continue
        mean = rays[inlier].mean(axis=0)
        kept = pycolmap.Track()
        for (f, k), ok in zip(obs, inlier):
            if ok:
                kept.add_element(f + 1, k)
        point_of[t] = rec.add_point3D(centre + depth * mean / np.linalg.norm(mean), kept, np.zeros(3, np.uint8))


def _reprojection_error(camera, pose, xyz, xy) -> float:
    cam = pose * xyz
    pixel = camera.img_from_cam(cam) if cam[2] > 0 else None  # None also where the distortion cannot map it
    return np.inf if pixel is None else float(np.linalg.norm(pixel - xy))


def _complete_tracks(rec, members: dict, point_of: dict, threshold: float) -> None:
    """Attach to each triangulated track its other observations that reproject within ``threshold``
    px of the point (those rejected while the cameras were further off)."""
    import pycolmap

    camera = rec.cameras[1]
    for t, obs in members.items():
        point_id = point_of.get(t)
        if point_id is None or not rec.exists_point3D(point_id):
            continue
        xyz = rec.points3D[point_id].xyz
        for f, k in obs:
            p2 = rec.images[f + 1].points2D[k]
            if not p2.has_point3D() and \
                    _reprojection_error(camera, rec.images[f + 1].cam_from_world(), xyz, p2.xy) <= threshold:
                rec.add_observation(point_id, pycolmap.TrackElement(f + 1, k))


def _observation_errors(rec):
    """(image id, point2D index, point3D id, reprojection error px) of every observation."""
    camera = rec.cameras[1]
    for image_id, image in rec.images.items():
        pose = image.cam_from_world()
        for k, p2 in enumerate(image.points2D):
            if p2.has_point3D():
                yield image_id, k, p2.point3D_id, _reprojection_error(camera, pose, rec.points3D[p2.point3D_id].xyz,
                                                                      p2.xy)


def _drop_outliers(rec, threshold: float) -> None:
    for image_id, k, point_id, error in list(_observation_errors(rec)):
        if error > threshold and rec.exists_point3D(point_id):
            if rec.points3D[point_id].track.length() <= MIN_TRACK_LENGTH:
                rec.delete_point3D(point_id)
            else:
                rec.delete_observation(image_id, k)


def _frame_errors(rec, S: int) -> tuple[dict, np.ndarray]:
    errors: dict[int, list] = {}
    for image_id, _, _, error in _observation_errors(rec):
        errors.setdefault(image_id - 1, []).append(error)
    counts = np.array([len(errors.get(i, [])) for i in range(S)])
    return {i: np.array(e) for i, e in errors.items()}, counts
