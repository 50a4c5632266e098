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
observation is aligned to its track's first one to a fraction of a pixel (Lucas-Kanade from the
first frame's patch, started at the SIFT position, kept if the way back lands within
``LK_BACK_PX`` and the SIFT position within ``LK_MAX_SHIFT_PX``): SIFT positions from coarse scales
are off by a pixel or more, which a matchmove cannot afford. Each patch is warped by the affine map
its ``AFFINE_NEIGHBOURS`` nearest matches between the two frames agree on: a patch that turns,
scales or shears with the view biases an alignment that only shifts it (on the benchmark's nodal
pan-tilt by a median 0.26 px 10 frames apart), and one homography per frame pair is that map only
for a plane or a pan (on the benchmark's orbit, 6 degrees a frame round a room, it aligned 45 % of
the observations). An observation that does not align to its track's first is aligned to the
nearest earlier one that did (``ALIGN_TRIES`` references at most), as a view turns too far for a
patch to match: the orbit's aligned observations went from 10 100 to 16 100 of 22 400, its
CG-stick from 0.47 / 1.11 to 0.24 / 0.50 px from the true cameras turned 1 degree, the hand-held
walk's from 0.042 / 0.093 to 0.019 / 0.041 px (with 12 neighbours; with 24 the orbit 0.11 / 0.24, the
walk 0.058 / 0.138 -> 0.038 / 0.073, the distorted walk 0.078 / 0.173 -> 0.061 / 0.135, the nodal pan
0.033 / 0.086 -> 0.027 / 0.072, the hand-held 0.029 / 0.062; 48 took the orbit back to 0.21 / 0.49).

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
LK_WINDOW = 21  # px, the window Lucas-Kanade aligns
ALIGN_HALF = 24  # px, half the side of the warped patch each observation is aligned in
LK_BACK_PX = 0.1  # forward-backward agreement an aligned observation must reach
LK_MAX_SHIFT_PX = 3.0  # how far alignment may move a SIFT position
AFFINE_NEIGHBOURS = 24  # correspondences the local affine map of each observation's patch is fitted to
AFFINE_SCALE_PX = 1.5  # Cauchy scale of that fit's reweighting
ALIGN_TRIES = 3  # references an observation is aligned to before it is dropped (its track's first, then nearer ones)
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


def descriptor_matches(features, window: int = 5, extra_pairs=()) -> dict:
    """{(a, b): [M, 2] keypoint index pairs}: the mutual ratio-test matches of each frame a with the
    next ``window`` frames b and of the ``extra_pairs`` (see the module docstring). They hold for any
    keypoint positions of the same features (the descriptors do not move), so a solve matches once."""
    near = [(a, b) for a in range(len(features)) for b in range(a + 1, min(len(features), a + 1 + window))]
    return {(a, b): _mutual_ratio_matches(features[a][1], features[b][1]) for a, b in sorted(set(near) | set(extra_pairs))}


def verified_matches(features, candidates: dict) -> dict:
    """The ``candidates`` (``descriptor_matches``) that a RANSAC fundamental matrix on ``features``'
    keypoint positions keeps; pairs left with none are left out."""
    matches = {}
    for (a, b), pairs in candidates.items():
        xa, xb = features[a][0], features[b][0]
        if len(pairs) >= 8:
            _, inlier = cv2.findFundamentalMat(xa[pairs[:, 0]], xb[pairs[:, 1]], cv2.FM_RANSAC, RANSAC_PX, 0.999)
            pairs = pairs[inlier.ravel().astype(bool)] if inlier is not None else pairs[:0]
        else:
            pairs = pairs[:0]
        if len(pairs):
            matches[(a, b)] = pairs
    return matches


def match_pairs(features, candidates: dict, c2w=None, K=None, depth=None, guide_px: float | None = None) -> dict:
    """{(a, b): [M, 2] keypoint index pairs}: the ``candidates`` ``verified_matches`` keeps, guided where
    ``c2w``, ``K`` and ``guide_px`` are given (by the depth where ``depth`` is given, else by the
    epipolar lines; ``guided``)."""
    matches = verified_matches(features, candidates)
    if guide_px is None or c2w is None or K is None:
        return matches
    return guided(features, matches, c2w, K, depth, guide_px)


def guided(features, matches: dict, c2w, K, depth, guide_px: float) -> dict:
    """The ``matches`` that land within ``guide_px`` of where the cameras carry them (``guide_errors``)."""
    out = {}
    for (a, b), pairs in matches.items():
        (xa, _), (xb, _) = features[a], features[b]
        pairs = pairs[guide_errors(xa[pairs[:, 0]], a, xb[pairs[:, 1]], b, c2w, K, depth) <= guide_px]
        if len(pairs):
            out[(a, b)] = pairs
    return out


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


def _local_affines(query: np.ndarray, src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """[N, 2, 3] the affine map x_b = A[:, :2] x_a + A[:, 2] at each ``query`` [N, 2] point of frame a,
    fitted to its ``AFFINE_NEIGHBOURS`` nearest correspondences ``src`` -> ``dst`` [M, 2] (a Cauchy
    reweighting of ``AFFINE_SCALE_PX`` discounts those across a depth edge); a shift alone where fewer
    than 3 correspondences exist, the identity where none does."""
    N, M = len(query), len(src)
    out = np.zeros((N, 2, 3))
    out[:, :, :2] = np.eye(2)
    if M == 0:
        return out
    if M < 3:
        out[:, :, 2] = np.median(dst - src, axis=0)
        return out
    k = min(AFFINE_NEIGHBOURS, M)
    near = np.empty((N, k), int)
    for first in range(0, N, 1024):  # [1024, M] squared distances at a time (elementwise: a threaded BLAS
        q = query[first:first + 1024]  # product of 2 columns took 9 s beside the test suite, 0.2 s alone)
        squared = (q[:, None, 0] - src[None, :, 0]) ** 2 + (q[:, None, 1] - src[None, :, 1]) ** 2
        near[first:first + 1024] = np.argpartition(squared, k - 1, axis=1)[:, :k]
    a = np.concatenate([src[near] - query[:, None], np.ones((N, k, 1))], axis=2)  # centred at each query
    b = dst[near]
    weight = np.ones((N, k))
    for _ in range(3):
        aw = a * weight[..., None]
        normal = np.einsum("nki,nkj->nij", aw, a) + 1e-9 * np.eye(3)
        fit = np.linalg.solve(normal, np.einsum("nki,nkj->nij", aw, b))  # [N, 3, 2]
        residual = np.linalg.norm(np.einsum("nki,nij->nkj", a, fit) - b, axis=2)
        weight = 1.0 / (1.0 + (residual / AFFINE_SCALE_PX) ** 2)
    linear = np.transpose(fit[:, :2], (0, 2, 1))  # [N, 2, 2]
    out[:, :, :2] = linear
    out[:, :, 2] = fit[:, 2] - np.einsum("nij,nj->ni", linear, query)
    return out


def _align_to(grey: list, padded: list, a: int, b: int, ref: np.ndarray, guess: np.ndarray,
              affines: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(positions [N, 2], aligned [N] bool) in frame b (OpenCV pixels) of the points ``ref`` [N, 2] of
    frame a, by Lucas-Kanade from frame a's patch warped by each point's affine map, started at the
    ``guess`` [N, 2] (the patches tiled into one image, so one call aligns them all)."""
    tile, half = 2 * ALIGN_HALF + 1, ALIGN_HALF
    starts = np.einsum("nij,nj->ni", affines[:, :, :2], ref) + affines[:, :, 2]
    origins = np.round(starts) - half
    templates = np.empty((len(ref) * tile, tile), np.uint8)
    targets = np.empty_like(templates)
    H, W = grey[b].shape
    for n, (origin, affine) in enumerate(zip(origins, affines)):
        inverse = np.linalg.inv(affine[:, :2]) if abs(np.linalg.det(affine[:, :2])) > 1e-6 else np.eye(2)
        to_a = np.column_stack([inverse, inverse @ (origin - affine[:, 2])])  # tile pixel -> frame a
        templates[n * tile:(n + 1) * tile] = cv2.warpAffine(grey[a], to_a, (tile, tile), flags=cv2.INTER_LINEAR |
                                                            cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_REPLICATE)
        x, y = np.clip(origin.astype(int) + tile, 0, [W + tile, H + tile])  # frame b padded by a tile each side
        targets[n * tile:(n + 1) * tile] = padded[b][y:y + tile, x:x + tile]
    shift = np.column_stack([np.zeros(len(ref)), np.arange(len(ref)) * tile]) - origins
    start = (starts + shift).astype(np.float32)
    initial = (guess + shift).astype(np.float32)
    lk = dict(winSize=(LK_WINDOW, LK_WINDOW), maxLevel=1, flags=cv2.OPTFLOW_USE_INITIAL_FLOW,
              criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 40, 0.003))
    moved, found, _ = cv2.calcOpticalFlowPyrLK(templates, targets, start, initial.copy(), **lk)
    back, found_back, _ = cv2.calcOpticalFlowPyrLK(targets, templates, moved, start.copy(), **lk)
    inside = np.all(np.abs(moved - start) < half - LK_WINDOW // 2, axis=1)  # stayed in its own tile
    inside &= np.all((origins >= -tile) & (origins <= [W, H]), axis=1)  # its target patch was cut where it is
    ok = ((found.ravel() == 1) & (found_back.ravel() == 1) & inside
          & (np.linalg.norm(back - start, axis=1) < LK_BACK_PX)
          & (np.linalg.norm(moved - initial, axis=1) < LK_MAX_SHIFT_PX))
    return moved - shift, ok


def align_tracks(images, tracks: Tracks) -> Tracks:
    """``tracks`` with every observation aligned by Lucas-Kanade (the module docstring): to its track's
    first observation, and where that fails, to the nearest earlier one that aligned (up to
    ``ALIGN_TRIES`` references); observations that align to none are dropped, and tracks left with one."""
    grey = [_grey(image) for image in images]
    tile = 2 * ALIGN_HALF + 1
    padded = [cv2.copyMakeBorder(g, tile, tile, tile, tile, cv2.BORDER_REPLICATE) for g in grey]
    order = np.lexsort((tracks.frame, tracks.track))
    frame, track, xy = tracks.frame[order], tracks.track[order], np.array(tracks.xy[order], np.float64) - 0.5
    rows = np.arange(len(track))
    aligned = np.r_[True, track[1:] != track[:-1]] if len(track) else np.zeros(0, bool)  # a track's first: itself
    tried = np.full((len(track), ALIGN_TRIES), -1)
    for attempt in range(ALIGN_TRIES if len(track) else 0):
        latest = np.maximum.accumulate(np.where(aligned, rows, 0))
        ref = np.r_[0, latest[:-1]]  # the nearest earlier aligned observation (of the same track where it exists)
        todo = rows[~aligned & (track[ref] == track) & ~(tried == ref[:, None]).any(axis=1)]
        if not len(todo):
            break
        tried[todo, attempt] = ref[todo]
        for a, b in set(zip(frame[ref[todo]].tolist(), frame[todo].tolist())):
            pair = todo[(frame[ref[todo]] == a) & (frame[todo] == b)]
            in_a, in_b = rows[frame == a], rows[frame == b]
            _, ia, ib = np.intersect1d(track[in_a], track[in_b], assume_unique=True, return_indices=True)
            affines = _local_affines(xy[ref[pair]], xy[in_a[ia]], xy[in_b[ib]])
            moved, ok = _align_to(grey, padded, a, b, xy[ref[pair]], xy[pair], affines)
            xy[pair[ok]] = moved[ok]
            aligned[pair[ok]] = True
    keep = aligned.copy()
    ids, length = np.unique(track[keep], return_counts=True)
    keep &= np.isin(track, ids[length >= 2])  # a track left with one observation is no track
    return Tracks(frame[keep], track[keep], xy[keep] + 0.5)


def build_tracks(images, window: int = 5, c2w=None, K=None, depth=None, guide_px: float | None = None,
                 max_features: int = 4000) -> Tracks:
    """Feature tracks of ``images`` (the module docstring); frames of different sizes are refused."""
    sizes = {np.shape(image)[:2] for image in images}
    if len(sizes) != 1:
        raise ValueError(f"all frames of a shot must have one size, got {sorted(sizes)}")
    features = detect(images, max_features)
    candidates = descriptor_matches(features, window)
    return align_tracks(images, chain_tracks(features, match_pairs(features, candidates, c2w, K, depth, guide_px)))
