"""Feature tracks across a shot's frames (OpenCV SIFT), verified geometrically and guided by the
predicted geometry, for :func:`wm_core.solve.bundle.bundle_adjust`.

Pairs: each frame with the next ``window`` frames, and with the frames 2, 4, 8, ... windows on (to
the end of the shot) where the predicted geometry says they overlap (``overlapping_pairs``: a long
shot's frames tied across more than their neighbours, or it drifts; a walk's frames 160 apart
still share half their view). A match is a mutual nearest neighbour that passes
Lowe's ratio test, an inlier of a RANSAC fundamental matrix, and, when predicted cameras and depth
are given, lands within ``guide_px`` of where the predicted geometry moves its keypoint (lifted
with the predicted depth, carried into the other frame by the predicted cameras); with cameras and
no depth (solved cameras: their own depth is better than the network's), within ``guide_px`` of
the epipolar line the cameras draw. Matches chain
into tracks (union-find, the pairs nearest in time first); a match that would put two keypoints of
one frame into a track is left out (dropping such tracks whole lost 17 % of the matched keypoints
on 60 frames of a 300-frame walk, and more as far pairs tie longer tracks). Then each
observation is aligned to its track's first one to a fraction of a pixel (pyramidal Lucas-Kanade
from the first frame's patch, started at the SIFT position, kept if the way back lands within
``LK_BACK_PX`` and the SIFT position within ``LK_MAX_SHIFT_PX``): SIFT positions from coarse scales
are off by a pixel or more, which a matchmove cannot afford. The first frame is warped onto the
other first by the homography their observations agree on: a patch that turns, scales or shears
with the view biases an alignment that only shifts it (on the benchmark's nodal pan-tilt by a median
0.26 px 10 frames apart, 0.63 px 20 apart, the nodal solve's focal 0.6 % off from the true cameras;
warped, 0.03 px at any distance).

Conventions: images [H, W, 3] RGB (float in [0, 1] or uint8), all of one size; keypoints in
COLMAP's pixel-centre convention (``geometry``: OpenCV's keypoint (0, 0) is the centre of the first
pixel, here (0.5, 0.5)); ``c2w`` camera-to-world OpenCV, ``K`` in the same pixel convention,
``depth`` z-depth [S, H, W] in the units of ``c2w`` (0 or non-finite = unknown).
"""

from __future__ import annotations

import cv2
import numpy as np

from .bundle import Tracks

RATIO = 0.8  # Lowe's ratio test
SIFT_CONTRAST = 0.02  # OpenCV's default 0.04 halved: COLMAP's peak threshold, for the low-contrast texture of plates
RANSAC_PX = 2.0  # fundamental-matrix inlier distance
LK_WINDOW = 21  # px, the patch aligned by Lucas-Kanade
LK_BACK_PX = 0.1  # forward-backward agreement an aligned observation must reach
LK_MAX_SHIFT_PX = 3.0  # how far alignment may move a SIFT position
WARP_RANSAC_PX = 3.0  # inlier distance of the homography that warps a track's first frame onto another
WARP_MIN_INLIERS = 8  # matches that must agree on that homography, else the first frame is aligned unwarped
KEY_OVERLAP = 0.5  # share of a frame's keypoints the predicted geometry must carry into the other frame


def _grey(image: np.ndarray) -> np.ndarray:
    image = np.asarray(image)
    if image.dtype != np.uint8:
        image = np.clip(np.round(image * 255), 0, 255).astype(np.uint8)
    return cv2.cvtColor(image, cv2.COLOR_RGB2GRAY) if image.ndim == 3 else image


def detect(images, max_features: int = 4000) -> list[tuple[np.ndarray, np.ndarray]]:
    """(keypoints [N, 2] pixel-centre convention, SIFT descriptors [N, 128]) of each image."""
    sift = cv2.SIFT_create(nfeatures=max_features, contrastThreshold=SIFT_CONTRAST)
    out = []
    for image in images:
        kps, desc = sift.detectAndCompute(_grey(image), None)
        xy = np.array([k.pt for k in kps], np.float64).reshape(-1, 2) + 0.5
        out.append((xy, desc if desc is not None else np.zeros((0, 128), np.float32)))
    return out


def _mutual_ratio_matches(da: np.ndarray, db: np.ndarray) -> np.ndarray:
    """[M, 2] index pairs: mutual nearest neighbours passing the ratio test."""
    if len(da) < 2 or len(db) < 2:
        return np.zeros((0, 2), int)
    matcher = cv2.BFMatcher(cv2.NORM_L2)
    forward = matcher.knnMatch(da, db, k=2)
    backward = {m.queryIdx: m.trainIdx for m in matcher.match(db, da)}
    pairs = [(m.queryIdx, m.trainIdx) for m, n in forward if m.distance < RATIO * n.distance
             and backward.get(m.trainIdx) == m.queryIdx]
    return np.array(pairs, int).reshape(-1, 2)


def predicted_positions(xy: np.ndarray, depth: np.ndarray, K_a: np.ndarray, c2w_a: np.ndarray, K_b: np.ndarray,
                        c2w_b: np.ndarray) -> np.ndarray:
    """Where keypoints ``xy`` [N, 2] of frame a land in frame b under the predicted geometry (NaN where
    the depth is unknown or the point falls behind camera b)."""
    H, W = depth.shape
    cols = np.clip(np.floor(xy[:, 0]).astype(int), 0, W - 1)
    rows = np.clip(np.floor(xy[:, 1]).astype(int), 0, H - 1)
    z = depth[rows, cols].astype(np.float64)
    z = np.where(np.isfinite(z) & (z > 0), z, np.nan)
    rays = np.linalg.solve(K_a, np.column_stack([xy, np.ones(len(xy))]).T).T
    world = (rays * z[:, None]) @ c2w_a[:3, :3].T + c2w_a[:3, 3]
    w2c = np.linalg.inv(c2w_b)
    cam = world @ w2c[:3, :3].T + w2c[:3, 3]
    cam[cam[:, 2] <= 0] = np.nan
    pix = cam @ K_b.T
    return pix[:, :2] / pix[:, 2:]


def epipolar_distances(xa: np.ndarray, xb: np.ndarray, K_a: np.ndarray, c2w_a: np.ndarray, K_b: np.ndarray,
                       c2w_b: np.ndarray) -> np.ndarray:
    """[N] distance, px, of each ``xb`` [N, 2] from the epipolar line of its ``xa`` [N, 2] in frame b."""
    R = c2w_b[:3, :3].T @ c2w_a[:3, :3]  # a -> b: X_b = R X_a + t
    t = c2w_b[:3, :3].T @ (c2w_a[:3, 3] - c2w_b[:3, 3])
    cross = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    F = np.linalg.inv(K_b).T @ cross @ R @ np.linalg.inv(K_a)
    lines = np.column_stack([xa, np.ones(len(xa))]) @ F.T
    return np.abs((lines[:, :2] * xb).sum(axis=1) + lines[:, 2]) / np.maximum(np.linalg.norm(lines[:, :2], axis=1),
                                                                               1e-12)


def guide_errors(xa: np.ndarray, a: int, xb: np.ndarray, b: int, c2w, K, depth=None) -> np.ndarray:
    """[N] px: how far each ``xb`` [N, 2] of frame b lies from where the cameras ``c2w``, ``K`` [S, ...]
    carry its ``xa`` [N, 2] of frame a: from the position the ``depth`` [S, H, W] lifts it to where
    given (inf where unknown), else from its epipolar line."""
    if depth is None:
        return epipolar_distances(xa, xb, K[a], c2w[a], K[b], c2w[b])
    moved = predicted_positions(xa, depth[a], K[a], c2w[a], K[b], c2w[b])
    with np.errstate(invalid="ignore"):
        return np.nan_to_num(np.linalg.norm(moved - xb, axis=1), nan=np.inf)


def overlapping_pairs(features, window: int, c2w, K, depth, size: tuple[int, int]) -> list[tuple[int, int]]:
    """The pairs (a, a + m * window), m = 2, 4, 8, ..., whose views overlap under the predicted
    geometry: ``KEY_OVERLAP`` of a's keypoints land inside b's image of ``size`` (W, H)."""
    W, H = size
    pairs = []
    for a in range(len(features)):
        m = 2
        while (b := a + m * window) < len(features):
            m *= 2
            moved = predicted_positions(features[a][0], depth[a], K[a], c2w[a], K[b], c2w[b])
            with np.errstate(invalid="ignore"):
                inside = (moved[:, 0] >= 0) & (moved[:, 0] < W) & (moved[:, 1] >= 0) & (moved[:, 1] < H)
            if len(inside) and inside.mean() >= KEY_OVERLAP:
                pairs.append((a, b))
    return pairs


def match_pairs(features, window: int = 5, c2w=None, K=None, depth=None, guide_px: float | None = None,
                extra_pairs=()) -> dict:
    """{(a, b): [M, 2] keypoint index pairs} for each frame a and the next ``window`` frames b, and
    the ``extra_pairs`` (see the module docstring); the guide applies when ``c2w``, ``K`` and
    ``guide_px`` are given (by the depth where ``depth`` is given, else by the epipolar lines)."""
    guided = guide_px is not None and c2w is not None and K is not None
    near = [(a, b) for a in range(len(features)) for b in range(a + 1, min(len(features), a + 1 + window))]
    matches = {}
    for a, b in sorted(set(near) | set(extra_pairs)):
        (xa, da), (xb, db) = features[a], features[b]
        pairs = _mutual_ratio_matches(da, db)
        if len(pairs) >= 8:
            _, inlier = cv2.findFundamentalMat(xa[pairs[:, 0]], xb[pairs[:, 1]], cv2.FM_RANSAC, RANSAC_PX, 0.999)
            pairs = pairs[inlier.ravel().astype(bool)] if inlier is not None else pairs[:0]
        else:
            pairs = pairs[:0]
        if guided and len(pairs):
            pairs = pairs[guide_errors(xa[pairs[:, 0]], a, xb[pairs[:, 1]], b, c2w, K, depth) <= guide_px]
        if len(pairs):
            matches[(a, b)] = pairs
    return matches


def chain_tracks(features, matches: dict) -> Tracks:
    """Union-find over the matched keypoints, the pairs nearest in time first; a match that would join
    two keypoints of one frame into a track is skipped."""
    offsets = np.cumsum([0] + [len(x) for x, _ in features])
    frame = np.repeat(np.arange(len(features)), np.diff(offsets))
    parent = np.arange(offsets[-1])
    frames: dict[int, int] = {}  # root -> the frames its track holds, as bits

    def root(i):
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    for a, b in sorted(matches, key=lambda pair: (pair[1] - pair[0], pair)):
        for i, j in matches[(a, b)]:
            ra, rb = root(offsets[a] + i), root(offsets[b] + j)
            seen_a, seen_b = frames.get(ra, 1 << a), frames.get(rb, 1 << b)
            if ra != rb and not seen_a & seen_b:
                parent[rb] = ra
                frames[ra] = seen_a | seen_b
                frames.pop(rb, None)
    roots = np.array([root(i) for i in range(offsets[-1])], int)
    ids, size = np.unique(roots, return_counts=True)
    keep = np.isin(roots, ids[size >= 2])
    xy = np.concatenate([x for x, _ in features]) if offsets[-1] else np.zeros((0, 2))
    _, track = np.unique(roots[keep], return_inverse=True)
    return Tracks(frame[keep], track, xy[keep])


def _pair_homography(xa: np.ndarray, xb: np.ndarray) -> np.ndarray:
    """The homography (OpenCV pixels) that carries frame a onto frame b, robustly fitted to the
    matched positions ``xa`` -> ``xb`` [N, 2]; the identity where too few agree on one."""
    if len(xa) >= WARP_MIN_INLIERS:
        warp, inlier = cv2.findHomography(xa, xb, cv2.RANSAC, WARP_RANSAC_PX)
        if warp is not None and inlier.sum() >= WARP_MIN_INLIERS:
            return warp
    return np.eye(3)


def align_tracks(images, tracks: Tracks) -> Tracks:
    """``tracks`` with every observation aligned to its track's first one by Lucas-Kanade (the module
    docstring); observations that do not align are dropped, and tracks left with one observation."""
    grey = [_grey(image) for image in images]
    order = np.lexsort((tracks.frame, tracks.track))
    frame, track, xy = tracks.frame[order], tracks.track[order], np.array(tracks.xy[order], np.float64)
    first = np.r_[True, track[1:] != track[:-1]] if len(track) else np.zeros(0, bool)
    reference = np.maximum.accumulate(np.where(first, np.arange(len(track)), 0))
    keep = np.ones(len(track), bool)
    lk = dict(winSize=(LK_WINDOW, LK_WINDOW), maxLevel=2, flags=cv2.OPTFLOW_USE_INITIAL_FLOW,
              criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 40, 0.003))
    for a, b in set(zip(frame[reference[~first]], frame[~first])):
        rows = np.flatnonzero(~first & (frame[reference] == a) & (frame == b))
        guess = (xy[rows] - 0.5).astype(np.float32)  # OpenCV's pixel convention
        warp = _pair_homography(xy[reference[rows]] - 0.5, guess)
        template = cv2.warpPerspective(grey[a], warp, grey[b].shape[::-1], flags=cv2.INTER_LINEAR,
                                       borderMode=cv2.BORDER_REPLICATE)  # no edge where frame a ends
        start = cv2.perspectiveTransform((xy[reference[rows]] - 0.5)[None], warp)[0].astype(np.float32)
        moved, found, _ = cv2.calcOpticalFlowPyrLK(template, grey[b], start, guess.copy(), **lk)
        back, found_back, _ = cv2.calcOpticalFlowPyrLK(grey[b], template, moved, start.copy(), **lk)
        ok = ((found.ravel() == 1) & (found_back.ravel() == 1) & (np.linalg.norm(back - start, axis=1) < LK_BACK_PX)
              & (np.linalg.norm(moved - guess, axis=1) < LK_MAX_SHIFT_PX))
        xy[rows[ok]] = moved[ok] + 0.5
        keep[rows[~ok]] = False
    ids, length = np.unique(track[keep], return_counts=True)
    keep &= np.isin(track, ids[length >= 2])  # a track left with one observation is no track
    return Tracks(frame[keep], track[keep], xy[keep])


def build_tracks(images, window: int = 5, c2w=None, K=None, depth=None, guide_px: float | None = None,
                 max_features: int = 4000) -> Tracks:
    """Feature tracks of ``images`` (the module docstring); frames of different sizes are refused."""
    sizes = {np.shape(image)[:2] for image in images}
    if len(sizes) != 1:
        raise ValueError(f"all frames of a shot must have one size, got {sorted(sizes)}")
    features = detect(images, max_features)
    return align_tracks(images, chain_tracks(features, match_pairs(features, window, c2w, K, depth, guide_px)))
