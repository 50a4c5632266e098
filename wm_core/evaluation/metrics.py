"""Evaluation metrics of the WorldMirror benchmarks (SPEC §13), in numpy only (no torch, no scipy).

Conventions shared by every function:

* Arrays are converted to float64; nothing is modified in place.
* Poses are camera-to-world 4x4 matrices ``c2w`` (``[S, 4, 4]``), OpenCV camera axes (x right,
  y down, z forward). The pose metrics only need pred and GT to use the *same* convention.
* Angles are returned in **degrees**; distances in the units of the GT (after any alignment the
  prediction is expressed in GT units).
* Similarities map ``x -> scale * R @ x + t``.
* Nearest neighbours are exact: chunked brute force for small clouds, else a uniform-grid search
  with a brute-force fallback (no KD-tree, no scipy); ~1 s for 5e4 x 5e4 surface points.
"""

from __future__ import annotations

import numpy as np

from ..geometry import rotation_angle_deg, rotmat_to_quat_wxyz

__all__ = [
    "umeyama_sim3", "nearest_neighbors", "icp_point_to_point", "align_points",
    "pointmap_accuracy_completeness", "relative_pose_errors", "pose_auc", "rra_rta", "ate", "rpe",
    "irls_scale", "depth_metrics", "align_transform", "normal_metrics", "psnr", "ssim",
]


def _points(x, name):
    x = np.asarray(x, dtype=np.float64)
    if x.ndim != 2 or x.shape[1] != 3 or len(x) == 0:
        raise ValueError(f"{name} must be a non-empty [N, 3] array, got shape {x.shape}")
    return x


def _poses(x, name):
    x = np.asarray(x, dtype=np.float64)
    if x.ndim != 3 or x.shape[1:] != (4, 4):
        raise ValueError(f"{name} must be [S, 4, 4] camera-to-world matrices, got {x.shape}")
    return x


# ------------------------------------------------------------------------------------------------
# Similarity alignment and point maps
# ------------------------------------------------------------------------------------------------

def umeyama_sim3(src, dst, with_scale: bool = True):
    """Least-squares similarity ``dst ≈ scale * R @ src + t`` (Umeyama 1991) for paired points.

    src, dst: [N, 3] with row i of src corresponding to row i of dst. The covariance
    ``Σ = (dst - μ_dst)ᵀ (src - μ_src) / N = U D Vᵀ``; the reflection fix ``S = diag(1, 1,
    sign(det U · det V))`` gives ``R = U S Vᵀ`` with det R = +1; ``scale = tr(D S) / var_src``
    where ``var_src = mean ‖src - μ_src‖²`` (SPEC §13), or 1 when ``with_scale`` is False (rigid);
    ``t = μ_dst - scale R μ_src``. Returns (scale: float, R: [3, 3], t: [3]). Degenerate inputs
    (all src points equal) raise ValueError; collinear points give one of the optimal rotations.
    """
    src, dst = _points(src, "src"), _points(dst, "dst")
    if src.shape != dst.shape:
        raise ValueError(f"src {src.shape} and dst {dst.shape} must be paired (same shape)")
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    var_s = float((xs ** 2).sum(1).mean())
    if not np.isfinite(var_s) or var_s <= 0.0:
        raise ValueError("umeyama_sim3: src points have zero (or non-finite) spread")
    cov = xd.T @ xs / len(src)
    U, D, Vt = np.linalg.svd(cov)
    S = np.ones(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2] = -1.0
    R = (U * S) @ Vt
    scale = float((D * S).sum() / var_s) if with_scale else 1.0
    t = mu_d - scale * R @ mu_s
    return scale, R, t


def _nn_brute(query, ref, chunk_elems):
    """Chunked brute force: candidates from ``‖r‖² - 2 q·r`` (both sets centred on the ref
    mean), then the distance to the chosen point recomputed directly."""
    centre = ref.mean(0)
    q, r = query - centre, ref - centre
    r2 = (r ** 2).sum(1)
    step = max(1, int(chunk_elems) // len(r))
    idx = np.empty(len(q), dtype=np.int64)
    for a in range(0, len(q), step):
        d2 = r2[None, :] - 2.0 * (q[a:a + step] @ r.T)   # + ‖q‖², constant per row
        idx[a:a + step] = np.argmin(d2, axis=1)
    return np.linalg.norm(q - r[idx], axis=1), idx


_OFFSETS = np.array(np.meshgrid([-1, 0, 1], [-1, 0, 1], [-1, 0, 1], indexing="ij")).reshape(3, -1).T
_BRUTE_FORCE_PAIRS = 1 << 22      # below N·M = this, brute force outright (tests lower it)
_GRID_MIN_REF = 64                # and for tiny or point-like ref clouds


def _use_grid(n, ref):
    return n * len(ref) >= _BRUTE_FORCE_PAIRS and len(ref) >= _GRID_MIN_REF \
        and float(np.ptp(ref, axis=0).max()) > 0


class _NNIndex:
    """Exact nearest neighbours in a fixed ref cloud [M, 3] (reused across ICP iterations).

    Uniform grids of cell size h (2x the median point spacing of ref, then x4 per level): a query
    whose best candidate among the 27 cells around its own is within h is exact, since any point
    closer than h lies in those cells. Unresolved queries go to the next level, or to brute
    force once a grid would test more pairs than brute force would.
    """

    def __init__(self, ref, chunk_elems=1 << 22):
        self.ref, self.chunk = ref, int(chunk_elems)
        self.origin = ref.min(0)
        extent = float((ref.max(0) - self.origin).max())
        sample = ref[:: max(1, len(ref) // 256)][:256]          # len(ref) >= _GRID_MIN_REF
        spacing = float(np.sqrt(np.median([np.partition(((x - ref) ** 2).sum(1), 1)[1]
                                           for x in sample])))
        if not spacing > 0:
            spacing = extent / max(len(ref), 1) ** (1 / 3)
        self.h0 = max(2.0 * spacing, extent / 2.0 ** 20, 1e-300)
        self.levels = {}

    def _level(self, h):
        if h not in self.levels:
            cells = np.floor((self.ref - self.origin) / h).astype(np.int64)
            dims = cells.max(0) + 1
            key = (cells[:, 0] * dims[1] + cells[:, 1]) * dims[2] + cells[:, 2]
            order = np.argsort(key, kind="stable")
            uk, start, cnt = np.unique(key[order], return_index=True, return_counts=True)
            self.levels[h] = (dims, order, uk, start, cnt)
        return self.levels[h]

    def _candidates(self, q, h):
        dims, order, uk, start, cnt = self._level(h)
        c = np.floor(np.clip((q - self.origin) / h, -2, dims + 1)).astype(np.int64)
        nb = c[:, None, :] + _OFFSETS[None]                         # [n, 27, 3]
        inside = ((nb >= 0) & (nb < dims)).all(-1)
        key = np.where(inside, (nb[..., 0] * dims[1] + nb[..., 1]) * dims[2] + nb[..., 2], -1)
        pos = np.minimum(np.searchsorted(uk, key), len(uk) - 1)
        hit = inside & (uk[pos] == key)
        return np.where(hit, cnt[pos], 0), start[pos], order

    def _query_grid(self, q, n_c, s_c, order):
        d = np.full(len(q), np.inf)
        idx = np.full(len(q), -1, dtype=np.int64)
        per_q = n_c.sum(1)
        cum = np.cumsum(per_q)
        a = 0
        while a < len(q):
            limit = (cum[a - 1] if a else 0) + self.chunk
            b = max(a + 1, int(np.searchsorted(cum, limit, "right")))
            nc, sc, pq = n_c[a:b].ravel(), s_c[a:b].ravel(), per_q[a:b]
            total = int(nc.sum())
            if total:
                within = np.arange(total) - np.repeat(np.cumsum(nc) - nc, nc)
                refpos = order[np.repeat(sc, nc) + within]
                qid = np.repeat(np.arange(b - a), pq)
                d2 = ((q[a:b][qid] - self.ref[refpos]) ** 2).sum(1)
                has = pq > 0
                mins = np.minimum.reduceat(d2, (np.cumsum(pq) - pq)[has])
                hits = np.flatnonzero(d2 == np.repeat(mins, pq[has]))
                qs, first = np.unique(qid[hits], return_index=True)
                d[a + qs] = np.sqrt(mins)
                idx[a + qs] = refpos[hits[first]]
            a = b
        return d, idx

    def query(self, q, max_dist=np.inf):
        """(dist [n], index [n]); with a finite max_dist, points farther than it may come back as
        (inf, -1) instead of their exact neighbour."""
        d = np.full(len(q), np.inf)
        idx = np.full(len(q), -1, dtype=np.int64)
        todo = np.arange(len(q))
        h = self.h0
        while todo.size:
            n_c, s_c, order = self._candidates(q[todo], h)
            if n_c.sum() > todo.size * len(self.ref) // 2:           # no better than brute force
                break
            dd, ii = self._query_grid(q[todo], n_c, s_c, order)
            ok = dd <= h
            d[todo[ok]], idx[todo[ok]] = dd[ok], ii[ok]
            todo = todo[~ok]
            if h >= max_dist:                                        # the rest are beyond it
                return d, idx
            h *= 4.0
        if todo.size:
            d[todo], idx[todo] = _nn_brute(q[todo], self.ref, self.chunk)
        return d, idx


def nearest_neighbors(query, ref, chunk_elems: int = 1 << 22):
    """Exact Euclidean nearest neighbour in ``ref`` [M, 3] of every ``query`` [N, 3] point.

    Small problems (N·M < 4M pairs, M < 64) use chunked brute force; larger ones a grid search
    that is exact (see ``_NNIndex``) and falls back to brute force for far-away queries.
    ``chunk_elems`` bounds the candidate pairs held at once. Returns (dist [N], index [N]);
    among equidistant neighbours any one may be returned.
    """
    query, ref = _points(query, "query"), _points(ref, "ref")
    if not _use_grid(len(query), ref):
        return _nn_brute(query, ref, chunk_elems)
    return _NNIndex(ref, chunk_elems).query(query)


def icp_point_to_point(src, dst, threshold: float, max_iter: int = 30,
                       relative_fitness: float = 1e-6, relative_rmse: float = 1e-6):
    """Rigid point-to-point ICP from the identity, modelled on Open3D's ``registration_icp``.

    Each iteration pairs every transformed src point with its nearest dst point, keeps pairs
    closer than ``threshold`` (GT units), and refits a rigid transform (Umeyama, no scale) on
    them; it stops after ``max_iter`` updates, when fewer than 3 pairs are kept, or when fitness
    (kept fraction) and inlier RMSE both change by less than the relative_* tolerances (Open3D's
    defaults: 30, 1e-6, 1e-6). Returns the 4x4 transform T (``dst ≈ T[:3, :3] @ src + T[:3, 3]``).
    """
    src, dst = _points(src, "src"), _points(dst, "dst")
    T = np.eye(4)
    cur = src.copy()
    prev = None
    index = _NNIndex(dst) if _use_grid(len(src), dst) else None
    for _ in range(int(max_iter)):
        dist, idx = index.query(cur, threshold) if index else _nn_brute(cur, dst, 1 << 22)
        keep = dist < threshold
        if keep.sum() < 3:
            break
        fitness = keep.mean()
        rmse = float(np.sqrt((dist[keep] ** 2).mean()))
        if prev is not None and abs(prev[0] - fitness) < relative_fitness \
                and abs(prev[1] - rmse) < relative_rmse:
            break
        prev = (fitness, rmse)
        try:
            _, R, t = umeyama_sim3(cur[keep], dst[idx[keep]], with_scale=False)
        except ValueError:
            break
        step = np.eye(4)
        step[:3, :3], step[:3, 3] = R, t
        T = step @ T
        cur = src @ T[:3, :3].T + T[:3, 3]
    return T


def align_transform(pred, gt, icp_threshold: float | None = 0.1, icp_max_iter: int = 30):
    """The similarity (s, R [3,3], t [3]) that aligns a predicted point map to the GT one as the
    official point-map protocol (SPEC §13): ``gt ≈ s R pred + t``.

    pred, gt: [N, 3] *paired* points (the valid pixels of the point maps, same pixel order).
    Step 1: Umeyama Sim(3) pred -> GT on the pairs. Step 2 (included by default, skipped with
    ``icp_threshold=None``): rigid point-to-point ICP (``icp_point_to_point``, identity init on
    the Sim(3)-aligned points, correspondences re-found by nearest neighbour) with the official
    thresholds 0.1 (7-Scenes, NRGBD, metres) or 100 (DTU, millimetres), composed after it.
    """
    pred, gt = _points(pred, "pred"), _points(gt, "gt")
    s, R, t = umeyama_sim3(pred, gt)
    if icp_threshold is not None:
        T = icp_point_to_point(s * pred @ R.T + t, gt, icp_threshold, max_iter=icp_max_iter)
        R, t = T[:3, :3] @ R, T[:3, :3] @ t + T[:3, 3]
    return s, R, t


def align_points(pred, gt, icp_threshold: float | None = 0.1, icp_max_iter: int = 30):
    """pred [N, 3] in GT units after ``align_transform`` (same arguments)."""
    s, R, t = align_transform(pred, gt, icp_threshold, icp_max_iter)
    return s * _points(pred, "pred") @ R.T + t


def pointmap_accuracy_completeness(pred, gt):
    """Accuracy / completeness of two (already aligned) point clouds, in their common units.

    pred [N, 3], gt [M, 3] (no pairing needed). Accuracy = nearest-neighbour distance of every
    pred point to the GT cloud; completeness = of every GT point to the pred cloud. Returns
    dict(acc_mean, acc_median, comp_mean, comp_median). (Normal consistency, which needs
    estimated normals, is not included.)
    """
    d_acc, _ = nearest_neighbors(pred, gt)
    d_comp, _ = nearest_neighbors(gt, pred)
    return {"acc_mean": float(d_acc.mean()), "acc_median": float(np.median(d_acc)),
            "comp_mean": float(d_comp.mean()), "comp_median": float(np.median(d_comp))}


# ------------------------------------------------------------------------------------------------
# Camera poses
# ------------------------------------------------------------------------------------------------

def _inverse_se3(T):
    out = np.zeros_like(T)
    Rt = np.swapaxes(T[..., :3, :3], -1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, T[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out


def relative_pose_errors(pred_c2w, gt_c2w):
    """Pairwise relative-pose errors as the official RealEstate10K protocol (SPEC §13).

    For every pair i < j (order of ``itertools.combinations``: (0,1), (0,2), ..., P = S(S-1)/2)
    the relative pose of world-to-camera matrices ``T_j · T_i⁻¹`` (camera i -> camera j; w2c by
    the closed-form rigid inverse) is formed for pred and GT. Rotation error =
    ``arccos(1 - 2 (1 - <q_pred, q_gt>²))`` (= the angle of R_gtᵀ R_pred; argument clipped to
    [-1, 1]; arccos near 1 leaves ~1e-6° of round-off). Translation error = angle between the
    unit relative translations, folded ``min(e, 180 - e)`` (scale- and sign-free); a zero-length
    translation counts as 90°, a non-finite one as 1e6 (as the official eps / default error).
    Returns (rot_err_deg [P], trans_err_deg [P]).
    """
    pred, gt = _poses(pred_c2w, "pred_c2w"), _poses(gt_c2w, "gt_c2w")
    if pred.shape != gt.shape or len(pred) < 2:
        raise ValueError(f"need matching [S>=2, 4, 4] poses, got {pred.shape} and {gt.shape}")
    i, j = np.triu_indices(len(pred), k=1)       # row-major: same order as combinations
    rel_p = _inverse_se3(pred)[j] @ pred[i]      # T_j · T_i⁻¹ with T = w2c, T_i⁻¹ = c2w_i
    rel_g = _inverse_se3(gt)[j] @ gt[i]
    q_pred, q_gt = rotmat_to_quat_wxyz(rel_p[:, :3, :3]), rotmat_to_quat_wxyz(rel_g[:, :3, :3])
    loss = 1.0 - (q_pred * q_gt).sum(-1) ** 2
    rot = np.degrees(np.arccos(np.clip(1.0 - 2.0 * loss, -1.0, 1.0)))
    tp, tg = rel_p[:, :3, 3], rel_g[:, :3, 3]
    with np.errstate(invalid="ignore", divide="ignore"):
        npd, ngd = np.linalg.norm(tp, axis=1), np.linalg.norm(tg, axis=1)
        cos = (tp * tg).sum(1) / (npd * ngd)
        cos = np.where((npd == 0) | (ngd == 0), 0.0, cos)
        e = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
    e = np.minimum(e, 180.0 - e)
    return rot, np.where(np.isfinite(e), e, 1e6)


def pose_auc(rot_err_deg, trans_err_deg, max_deg: int = 30):
    """AUC@max_deg as the official ``calculate_auc`` (SPEC §13).

    e = max(rot, trans) per pair; histogram of e in ``max_deg + 1`` equal bins over [0, max_deg]
    (torch.histc semantics: e == max_deg falls in the last bin, values outside are dropped but
    still counted in the number of pairs); the result is the mean over the bins of the cumulative
    histogram normalised by the pair count. Equivalently, a pair in bin k scores
    (bins - k) / bins. Returns a float in [0, 1].
    """
    r = np.asarray(rot_err_deg, dtype=np.float64).ravel()
    t = np.asarray(trans_err_deg, dtype=np.float64).ravel()
    if r.shape != t.shape or r.size == 0:
        raise ValueError("rot and trans errors must be non-empty and of the same length")
    e = np.maximum(r, t)
    bins = int(max_deg) + 1
    inside = (e >= 0) & (e <= max_deg)
    k = np.minimum(np.floor(e[inside] * bins / max_deg).astype(np.int64), bins - 1)
    hist = np.bincount(k, minlength=bins) / e.size
    return float(np.cumsum(hist).mean())


def rra_rta(rot_err_deg, trans_err_deg, thresholds=(5, 15, 30)):
    """Relative rotation / translation accuracy: fraction of pairs with error strictly < τ (deg).

    Returns {"rra@5": ..., "rta@5": ..., ...} (keys formatted with ``{τ:g}``), fractions in [0, 1].
    """
    r = np.asarray(rot_err_deg, dtype=np.float64).ravel()
    t = np.asarray(trans_err_deg, dtype=np.float64).ravel()
    out = {}
    for tau in thresholds:
        out[f"rra@{tau:g}"] = float((r < tau).mean())
        out[f"rta@{tau:g}"] = float((t < tau).mean())
    return out


def _align_trajectory(pred, gt):
    """Sim(3) (Umeyama) of pred camera centres onto GT centres; returns aligned pred c2w."""
    s, R, t = umeyama_sim3(pred[:, :3, 3], gt[:, :3, 3])
    out = pred.copy()
    out[:, :3, :3] = R @ pred[:, :3, :3]
    out[:, :3, 3] = s * pred[:, :3, 3] @ R.T + t
    return out


def ate(pred_c2w, gt_c2w):
    """Absolute trajectory error: RMSE (GT units) of camera centres after aligning the pred
    centres to the GT centres with a Sim(3) Umeyama fit (rotation, translation and scale);
    ``sqrt(mean_i ‖s R c_pred,i + t - c_gt,i‖²)``. Orientations are not used. Needs S >= 2."""
    pred, gt = _poses(pred_c2w, "pred_c2w"), _poses(gt_c2w, "gt_c2w")
    if pred.shape != gt.shape or len(pred) < 2:
        raise ValueError(f"need matching [S>=2, 4, 4] poses, got {pred.shape} and {gt.shape}")
    aligned = _align_trajectory(pred, gt)
    d = aligned[:, :3, 3] - gt[:, :3, 3]
    return float(np.sqrt((d ** 2).sum(1).mean()))


def rpe(pred_c2w, gt_c2w):
    """Relative pose error over consecutive frames, after the same Sim(3) alignment as ``ate``.

    With aligned pred poses P_i and GT poses Q_i (c2w), the relative motions are
    ΔP_i = P_i⁻¹ P_{i+1} and ΔQ_i = Q_i⁻¹ Q_{i+1} (camera i+1 in camera i's frame; i = 0..S-2),
    and E_i = ΔQ_i⁻¹ ΔP_i. Translation error_i = ‖t(E_i)‖ = ‖t(ΔP_i) - t(ΔQ_i)‖ (GT units; only
    the alignment's scale affects it); rotation error_i = angle of R(E_i) (degrees).
    Returns (trans_rmse = sqrt(mean error_i²), rot_mean_deg = mean angle_i). Needs S >= 2.
    """
    pred, gt = _poses(pred_c2w, "pred_c2w"), _poses(gt_c2w, "gt_c2w")
    if pred.shape != gt.shape or len(pred) < 2:
        raise ValueError(f"need matching [S>=2, 4, 4] poses, got {pred.shape} and {gt.shape}")
    P = _align_trajectory(pred, gt)
    dP = _inverse_se3(P[:-1]) @ P[1:]
    dQ = _inverse_se3(gt[:-1]) @ gt[1:]
    E = _inverse_se3(dQ) @ dP
    trans = np.linalg.norm(E[:, :3, 3], axis=1)
    rot = rotation_angle_deg(E[:, :3, :3])
    return float(np.sqrt((trans ** 2).mean())), float(rot.mean())


# ------------------------------------------------------------------------------------------------
# Depth
# ------------------------------------------------------------------------------------------------

def irls_scale(pred, gt, iters: int = 10, eps: float = 1e-8, min_scale: float = 1e-3):
    """Scale s minimising Σ|s·pred - gt| (L1) by IRLS / Weiszfeld, as the official per-frame
    depth alignment: s0 = mean(gt) / mean(pred), then ``iters`` times
    w = 1 / (|s·pred - gt| + eps), s = Σ w·pred·gt / Σ w·pred², each step clamped to
    s >= min_scale. pred, gt: 1-D arrays of valid pixels."""
    p = np.asarray(pred, dtype=np.float64).ravel()
    g = np.asarray(gt, dtype=np.float64).ravel()
    s = max(g.mean() / p.mean(), min_scale)
    for _ in range(int(iters)):
        w = 1.0 / (np.abs(s * p - g) + eps)
        s = max(float((w * p * g).sum() / (w * p * p).sum()), min_scale)
    return float(s)


def depth_metrics(pred, gt, align: str | None = "irls", mask=None, max_depth: float | None = None):
    """Depth metrics of one frame: pred and gt [H, W] z-depths of the same size, same units.

    Valid pixels: gt finite and > 0 (and < max_depth if given, and ``mask`` if given); pred is
    not filtered (a non-finite pred makes the metrics NaN). Alignment (per frame, scale only):
    ``"irls"`` = official L1 IRLS (``irls_scale``), ``"median"`` = median(gt) / median(pred),
    None = raw. After alignment pred is clipped to <= max_depth when given (Sintel: 70), and
    to >= 1e-8 for the log / ratio terms. Returns dict(abs_rel = mean |p-g|/g, sq_rel =
    mean (p-g)²/g, rmse = sqrt(mean (p-g)²) (GT units), log_rmse = sqrt(mean (ln p - ln g)²),
    delta_1_25 / delta_1_25_2 / delta_1_25_3 = fraction with max(p/g, g/p) < 1.25^k, scale,
    n_valid) — metrics NaN when n_valid is 0. Resizing pred to the GT size is the caller's job.
    """
    pred = np.asarray(pred, dtype=np.float64)
    gt = np.asarray(gt, dtype=np.float64)
    if pred.shape != gt.shape:
        raise ValueError(f"pred {pred.shape} and gt {gt.shape} must have the same shape")
    with np.errstate(invalid="ignore"):
        valid = np.isfinite(gt) & (gt > 0)
        if max_depth is not None:
            valid &= gt < max_depth
    if mask is not None:
        valid &= np.asarray(mask, dtype=bool)
    p, g = pred[valid], gt[valid]
    keys = ("abs_rel", "sq_rel", "rmse", "log_rmse", "delta_1_25", "delta_1_25_2", "delta_1_25_3")
    if g.size == 0:
        return {**{k: float("nan") for k in keys}, "scale": float("nan"), "n_valid": 0}
    if align == "irls":
        scale = irls_scale(p, g)
    elif align == "median":
        scale = float(np.median(g) / np.median(p))
    elif align is None:
        scale = 1.0
    else:
        raise ValueError(f"align must be 'irls', 'median' or None, got {align!r}")
    p = p * scale
    if max_depth is not None:
        p = np.minimum(p, max_depth)
    diff = p - g
    pc = np.maximum(p, 1e-8)
    ratio = np.maximum(pc / g, g / pc)
    return {
        "abs_rel": float((np.abs(diff) / g).mean()),
        "sq_rel": float((diff ** 2 / g).mean()),
        "rmse": float(np.sqrt((diff ** 2).mean())),
        "log_rmse": float(np.sqrt(((np.log(pc) - np.log(g)) ** 2).mean())),
        "delta_1_25": float((ratio < 1.25).mean()),
        "delta_1_25_2": float((ratio < 1.25 ** 2).mean()),
        "delta_1_25_3": float((ratio < 1.25 ** 3).mean()),
        "scale": float(scale),
        "n_valid": int(g.size),
    }


# ------------------------------------------------------------------------------------------------
# Normals
# ------------------------------------------------------------------------------------------------

def normal_metrics(pred, gt, mask=None):
    """Angular errors of normal maps pred, gt [H, W, 3], both in the SAME camera frame and sign
    convention (no negation here: the official protocol negates the model output before calling
    this, so do that yourself if your normals point the other way). Pred need not be unit length.

    Valid pixels: 0.5 < ‖gt‖ < 1.5 (and ``mask``). Angle = degrees(arccos(clip(cos, -1, 1)))
    with cos = p·g / max(‖p‖‖g‖, 1e-8) (a zero pred is 90°). Returns dict(mean, median, rmse =
    sqrt(mean angle²) in degrees, pct_5, pct_7_5, pct_11_25, pct_22_5, pct_30 = percentage
    (0-100) of valid pixels with angle strictly below the threshold, n_valid); NaN when no pixel
    is valid.
    """
    pred = np.asarray(pred, dtype=np.float64)
    gt = np.asarray(gt, dtype=np.float64)
    if pred.shape != gt.shape or pred.shape[-1] != 3:
        raise ValueError(f"pred {pred.shape} and gt {gt.shape} must be the same [..., 3] shape")
    ng = np.linalg.norm(gt, axis=-1)
    with np.errstate(invalid="ignore"):
        valid = (ng > 0.5) & (ng < 1.5)
    if mask is not None:
        valid &= np.asarray(mask, dtype=bool)
    p, g = pred[valid], gt[valid]
    names = {"pct_5": 5.0, "pct_7_5": 7.5, "pct_11_25": 11.25, "pct_22_5": 22.5, "pct_30": 30.0}
    if len(g) == 0:
        return {**{k: float("nan") for k in ("mean", "median", "rmse", *names)}, "n_valid": 0}
    cos = (p * g).sum(-1) / np.maximum(np.linalg.norm(p, axis=-1) * ng[valid], 1e-8)
    ang = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
    out = {"mean": float(ang.mean()), "median": float(np.median(ang)),
           "rmse": float(np.sqrt((ang ** 2).mean()))}
    for k, tau in names.items():
        out[k] = float(100.0 * (ang < tau).mean())
    out["n_valid"] = int(len(ang))
    return out


# ------------------------------------------------------------------------------------------------
# Novel views
# ------------------------------------------------------------------------------------------------

def _images(pred, gt, mask):
    pred = np.asarray(pred, dtype=np.float64)
    gt = np.asarray(gt, dtype=np.float64)
    if pred.shape != gt.shape or pred.ndim != 3:
        raise ValueError(f"pred {pred.shape} and gt {gt.shape} must be the same [H, W, C] shape")
    m = np.ones(pred.shape[:2]) if mask is None else np.asarray(mask, dtype=bool).astype(np.float64)
    if m.shape != pred.shape[:2]:
        raise ValueError(f"mask {m.shape} must be [H, W] = {pred.shape[:2]}")
    return pred * m[..., None], gt * m[..., None], m


def psnr(pred, gt, mask=None):
    """PSNR (dB) of one image as the official NVS protocol: pred, gt float [H, W, 3] in [0, 1],
    optional boolean mask [H, W]; both images are multiplied by the mask, then
    ``-10 log10(Σ_{px,ch} m (p - g)² / (3 Σ_px m + 1e-6) + 1e-8)`` (peak 1)."""
    p, g, m = _images(pred, gt, mask)
    mse = (m[..., None] * (p - g) ** 2).sum() / (p.shape[-1] * m.sum() + 1e-6)
    return float(-10.0 * np.log10(mse + 1e-8))


def _gaussian_filter(x, sigma=1.5, size=11):
    """Separable normalised Gaussian filter over axes 0, 1 of x [H, W, C], zero padding, 'same'."""
    r = size // 2
    k = np.exp(-((np.arange(size) - r) ** 2) / (2.0 * sigma ** 2))
    k /= k.sum()
    H, W = x.shape[:2]
    xp = np.pad(x, ((r, r), (0, 0), (0, 0)))
    y = sum(k[i] * xp[i:i + H] for i in range(size))
    yp = np.pad(y, ((0, 0), (r, r), (0, 0)))
    return sum(k[i] * yp[:, i:i + W] for i in range(size))


def ssim(pred, gt, mask=None):
    """SSIM of one image as the official NVS protocol: pred, gt float [H, W, 3] in [0, 1],
    optional boolean mask [H, W]. Both images are multiplied by the mask; local statistics use an
    11x11 Gaussian window (σ = 1.5, normalised) per channel with zero padding ('same' size);
    C1 = 0.01², C2 = 0.03² (data range 1); the SSIM map is averaged over the mask pixels and the
    channels (over all pixels without a mask)."""
    p, g, m = _images(pred, gt, mask)
    C1, C2 = 0.01 ** 2, 0.03 ** 2
    mu_p, mu_g = _gaussian_filter(p), _gaussian_filter(g)
    s_pp = _gaussian_filter(p * p) - mu_p ** 2
    s_gg = _gaussian_filter(g * g) - mu_g ** 2
    s_pg = _gaussian_filter(p * g) - mu_p * mu_g
    smap = ((2 * mu_p * mu_g + C1) * (2 * s_pg + C2)) / \
        ((mu_p ** 2 + mu_g ** 2 + C1) * (s_pp + s_gg + C2))
    denom = m.sum() * p.shape[-1]
    if denom == 0:
        return float("nan")
    return float((smap * m[..., None]).sum() / denom)
