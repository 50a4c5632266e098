"""Camera and frame maths in numpy (no torch: the Blender add-on uses this module too).

Conventions: camera frames are OpenCV (x right, y down, z forward); ``c2w`` is camera-to-world
4x4; K is in pixels with the pixel-centre convention of COLMAP (pixel (i, j) covers
[i, i+1] x [j, j+1], a centred principal point is (W/2, H/2)); quaternions are (w, x, y, z).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

# Degree-0 real spherical harmonic: a Gaussian's colour is rgb = 0.5 + SH_C0 * sh_dc (3DGS).
SH_C0 = 0.28209479177387814

# The engine unprojects integer pixel coordinates (SPEC §8.1): its pixel u sits where this layer
# puts u + 0.5. Model K = layer K - 0.5 on the principal point; converted only here.
MODEL_PIXEL_OFFSET = 0.5


def K_to_model(K: np.ndarray) -> np.ndarray:
    """Pixel-centre-convention K -> the engine's integer-pixel K (principal point - 0.5)."""
    out = np.array(K, dtype=np.float64, copy=True)
    out[..., 0, 2] -= MODEL_PIXEL_OFFSET
    out[..., 1, 2] -= MODEL_PIXEL_OFFSET
    return out


def K_from_model(K: np.ndarray) -> np.ndarray:
    """The engine's integer-pixel K -> pixel-centre-convention K (principal point + 0.5)."""
    out = np.array(K, dtype=np.float64, copy=True)
    out[..., 0, 2] += MODEL_PIXEL_OFFSET
    out[..., 1, 2] += MODEL_PIXEL_OFFSET
    return out


@dataclass(frozen=True)
class ViewTransform:
    """Affine map from original-image pixel coordinates to processed ones: ``x_p = sx * x_o + tx``.

    It describes a resize (sx, sy) followed by a crop (tx, ty < 0) or a pad (> 0), exactly as the
    pixels were resampled; ``processed_size`` = (W, H) of the model input.
    """

    sx: float
    sy: float
    tx: float
    ty: float
    processed_size: tuple

    @property
    def matrix(self) -> np.ndarray:
        return np.array([[self.sx, 0.0, self.tx], [0.0, self.sy, self.ty], [0.0, 0.0, 1.0]])

    def K_to_processed(self, K: np.ndarray) -> np.ndarray:
        return self.matrix @ np.asarray(K, dtype=np.float64)

    def K_to_original(self, K: np.ndarray) -> np.ndarray:
        return np.linalg.inv(self.matrix) @ np.asarray(K, dtype=np.float64)

    def to_processed(self, xy: np.ndarray) -> np.ndarray:
        xy = np.asarray(xy, dtype=np.float64)
        return xy * [self.sx, self.sy] + [self.tx, self.ty]

    def to_original(self, xy: np.ndarray) -> np.ndarray:
        xy = np.asarray(xy, dtype=np.float64)
        return (xy - [self.tx, self.ty]) / [self.sx, self.sy]

    @property
    def crop_box(self) -> tuple:
        """(x0, y0, x1, y1) in original pixels: the region that fills the processed image (beyond the
        image for padding)."""
        W, H = self.processed_size
        (x0, y0), (x1, y1) = self.to_original([[0.0, 0.0], [W, H]])
        return float(x0), float(y0), float(x1), float(y1)


def project(points: np.ndarray, K: np.ndarray, c2w: np.ndarray, radial: tuple[float, float] | None = None):
    """World points [N, 3] -> pixel coordinates [N, 2] (pixel-centre convention) and depth [N];
    through a radial lens (k1, k2) of :func:`distort_radial` where ``radial`` is given."""
    w2c = np.linalg.inv(c2w)
    cam = points @ w2c[:3, :3].T + w2c[:3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        normalised = cam[:, :2] / cam[:, 2:3]
    if radial is not None:
        normalised = distort_radial(normalised, *radial)
    K = np.asarray(K, dtype=np.float64)
    return normalised @ K[:2, :2].T + K[:2, 2], cam[:, 2]


def distort_radial(xy: np.ndarray, k1: float, k2: float) -> np.ndarray:
    """Normalised pinhole coordinates [..., 2] -> where a radial lens puts them (COLMAP's RADIAL,
    OpenCV's k1, k2; Blender's Polynomial k1, k2): ``xy * (1 + k1 r^2 + k2 r^4)``, r = |xy|."""
    xy = np.asarray(xy, dtype=np.float64)
    r2 = (xy ** 2).sum(axis=-1, keepdims=True)
    return xy * (1 + k1 * r2 + k2 * r2 ** 2)


def undistort_radial(xy: np.ndarray, k1: float, k2: float) -> np.ndarray:
    """The inverse of :func:`distort_radial` (Newton's method on the radius, to 1e-12); ValueError
    where the lens is not one-to-one out to the largest radius asked for (it folds over)."""
    xy = np.asarray(xy, dtype=np.float64)
    distorted = np.linalg.norm(xy, axis=-1)
    radius = distorted.copy()
    for _ in range(50):
        r2 = radius ** 2
        step = (radius * (1 + k1 * r2 + k2 * r2 ** 2) - distorted) / (1 + 3 * k1 * r2 + 5 * k2 * r2 ** 2)
        radius -= step
        if np.all(np.abs(step) < 1e-12):
            break
    r2 = np.linspace(0.0, float(np.max(np.abs(radius), initial=0.0)), 1000) ** 2
    if not np.all(radius >= 0) or np.any(1 + 3 * k1 * r2 + 5 * k2 * r2 ** 2 <= 0) or not np.allclose(
            radius * (1 + k1 * radius ** 2 + k2 * radius ** 4), distorted, rtol=0, atol=1e-9):
        raise ValueError(f"radial distortion k1={k1}, k2={k2} folds over within radius {np.max(distorted):.3f}")
    scale = np.divide(radius, distorted, out=np.ones_like(radius), where=distorted > 0)
    return xy * scale[..., None]


def quat_wxyz_to_rotmat(q: np.ndarray) -> np.ndarray:
    """[..., 4] (w, x, y, z) -> [..., 3, 3] (normalised first)."""
    q = np.asarray(q, dtype=np.float64)
    w, x, y, z = np.moveaxis(q / np.linalg.norm(q, axis=-1, keepdims=True), -1, 0)
    return np.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
        2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
        2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y),
    ], axis=-1).reshape(q.shape[:-1] + (3, 3))


def rotmat_to_quat_wxyz(R: np.ndarray) -> np.ndarray:
    """[..., 3, 3] rotations -> [..., 4] unit quaternions (w, x, y, z) with w >= 0.

    Uses Q = 4 q q^T written out from R; its row with the largest diagonal is best conditioned.
    """
    m = np.asarray(R, dtype=np.float64).reshape(-1, 3, 3)
    (m00, m01, m02), (m10, m11, m12), (m20, m21, m22) = m[:, 0].T, m[:, 1].T, m[:, 2].T
    Q = np.stack([
        np.stack([1 + m00 + m11 + m22, m21 - m12, m02 - m20, m10 - m01], -1),
        np.stack([m21 - m12, 1 + m00 - m11 - m22, m01 + m10, m02 + m20], -1),
        np.stack([m02 - m20, m01 + m10, 1 - m00 + m11 - m22, m12 + m21], -1),
        np.stack([m10 - m01, m02 + m20, m12 + m21, 1 - m00 - m11 + m22], -1),
    ], 1)
    k = np.argmax(np.diagonal(Q, axis1=1, axis2=2), axis=1)
    q = Q[np.arange(len(m)), k]
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q *= np.where(q[:, :1] < 0, -1.0, 1.0)
    return q.reshape(np.shape(R)[:-2] + (4,))


def pose_problem(c2w: np.ndarray) -> str | None:
    """Why a camera-to-world 4x4 is unusable (None if fine): non-finite, rotation not orthonormal
    (max |R^T R - I| >= 1e-4) or a reflection, last row not (0, 0, 0, 1)."""
    c2w = np.asarray(c2w, dtype=np.float64)
    if c2w.shape != (4, 4):
        return f"c2w must be 4x4, got shape {list(c2w.shape)}"
    if not np.isfinite(c2w).all():
        return "c2w contains NaN or Inf"
    if not np.array_equal(c2w[3], [0, 0, 0, 1]):
        return f"c2w last row must be (0, 0, 0, 1), got {c2w[3].tolist()}"
    R = c2w[:3, :3]
    err = np.abs(R.T @ R - np.eye(3)).max()
    if err >= 1e-4:
        return f"c2w rotation is not orthonormal (max |R^T R - I| = {err:.3g}; no scale in the pose)"
    if np.linalg.det(R) <= 0:
        return "c2w rotation has det -1 (a reflection); it must be a proper rotation"
    return None


def intrinsics_problem(K: np.ndarray) -> str | None:
    """Why a 3x3 K is unusable (None if fine): non-finite, focal <= 0, last row not (0, 0, 1)."""
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3):
        return f"K must be 3x3, got shape {list(K.shape)}"
    if not np.isfinite(K).all():
        return "K contains NaN or Inf"
    if not (K[0, 0] > 0 and K[1, 1] > 0):
        return f"K focal lengths must be > 0, got fx={K[0, 0]:g}, fy={K[1, 1]:g}"
    if not np.array_equal(K[2], [0, 0, 1]):
        return f"K last row must be (0, 0, 1), got {K[2].tolist()}"
    return None


def quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product of (w, x, y, z) quaternions, broadcasting: the rotation ``a`` after ``b``."""
    aw, ax, ay, az = np.moveaxis(np.asarray(a, dtype=np.float64), -1, 0)
    bw, bx, by, bz = np.moveaxis(np.asarray(b, dtype=np.float64), -1, 0)
    return np.stack([aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw], axis=-1)


def rotation_angle_deg(R: np.ndarray) -> np.ndarray:
    """Angle of rotation matrices [..., 3, 3] in degrees."""
    cos = (np.trace(R, axis1=-2, axis2=-1) - 1) / 2
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def project_to_so3(M: np.ndarray) -> np.ndarray:
    """Nearest rotation to a 3x3 matrix (SVD, reflection fixed)."""
    U, _, Vt = np.linalg.svd(M)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt


@dataclass(frozen=True)
class Similarity:
    """``x -> scale * R @ x + t``; maps model-frame coordinates into the caller's frame.

    ``method`` says how it was fitted; ``rotation_residual_deg`` and ``centre_residual`` (RMS, in the
    caller's units) measure how well the mapped predicted cameras meet the priors.
    """

    scale: float = 1.0
    R: np.ndarray = field(default_factory=lambda: np.eye(3))
    t: np.ndarray = field(default_factory=lambda: np.zeros(3))
    method: str = "identity"
    rotation_residual_deg: float = 0.0
    centre_residual: float = 0.0

    @property
    def matrix(self) -> np.ndarray:
        M = np.eye(4)
        M[:3, :3] = self.scale * self.R
        M[:3, 3] = self.t
        return M

    def points(self, x: np.ndarray) -> np.ndarray:
        return (np.asarray(x, dtype=np.float64) @ (self.scale * self.R).T + self.t).astype(np.asarray(x).dtype)

    def directions(self, d: np.ndarray) -> np.ndarray:
        return (np.asarray(d, dtype=np.float64) @ self.R.T).astype(np.asarray(d).dtype)

    def cameras(self, c2w: np.ndarray) -> np.ndarray:
        """Camera-to-world poses [..., 4, 4]: rotation R @ R_i, centre mapped as a point (no scale in R)."""
        out = np.array(c2w, dtype=np.float64, copy=True)
        out[..., :3, :3] = self.R @ out[..., :3, :3]
        out[..., :3, 3] = out[..., :3, 3] @ (self.scale * self.R).T + self.t
        return out

    def quaternions(self, q: np.ndarray) -> np.ndarray:
        """(w, x, y, z) orientations rotated by R."""
        return quat_multiply(rotmat_to_quat_wxyz(self.R), q).astype(np.asarray(q).dtype)


def _spread(centres: np.ndarray) -> float:
    """RMS distance of points from their mean."""
    return float(np.sqrt(((centres - centres.mean(axis=0)) ** 2).sum(axis=1).mean()))


def fit_similarity(pred_c2w: np.ndarray, prior_c2w: np.ndarray, fallback_scale: float | None = None,
                   min_relative_spread: float = 1e-3, scale: float | None = None) -> Similarity:
    """Similarity that maps predicted cameras [S, 4, 4] onto prior cameras [S, 4, 4] (both OpenCV c2w).

    The rotation is the chordal mean of ``R_prior,i @ R_pred,i^T`` over all views (sound for one
    view, a nodal pan or a dolly), then scale and translation are fitted to the camera centres by
    least squares given that rotation (if that scale comes out negative, the ratio of the centres'
    spreads is used). When the centres cannot fix the scale (one view, or centres that coincide
    relative to the scene: pure rotation), ``fallback_scale`` is used (e.g. from a depth prior) or
    else 1, and ``method`` says so. A given ``scale`` (measured otherwise, e.g. from depths) is used
    as it is: centres that barely move relative to their noise bias a least-squares scale towards 0.
    """
    pred_c2w = np.asarray(pred_c2w, dtype=np.float64)
    prior_c2w = np.asarray(prior_c2w, dtype=np.float64)
    R = project_to_so3(np.einsum("sij,skj->ik", prior_c2w[:, :3, :3], pred_c2w[:, :3, :3]))
    cp, cq = pred_c2w[:, :3, 3], prior_c2w[:, :3, 3]
    dp = (cp - cp.mean(axis=0)) @ R.T
    dq = cq - cq.mean(axis=0)
    # Relative to the predicted scene scale (cameras sit ~1 unit from the content in the model frame).
    pred_scale = max(_spread(cp), np.linalg.norm(cp, axis=1).max(), 1e-9)
    if scale is not None:
        method = "rotations, given scale"
    elif len(cp) >= 2 and _spread(cp) > min_relative_spread * pred_scale and _spread(cq) > 0:
        scale = float((dp * dq).sum() / (dp * dp).sum())
        method = "rotations+centres"
        if scale <= 0:  # centres contradict the rotations: no mirrored scale; take the spreads' ratio
            scale = _spread(cq) / _spread(cp)
            method = "rotations+centre spread (centres inconsistent with the rotations)"
    else:
        scale = fallback_scale if fallback_scale is not None else 1.0
        reason = "one view" if len(cp) < 2 else "camera centres coincide"
        method = f"rotations ({reason}; scale from " + ("depth prior)" if fallback_scale is not None else "default 1)")
    t = cq.mean(axis=0) - scale * R @ cp.mean(axis=0)
    sim = Similarity(scale=scale, R=R, t=t, method=method)
    mapped = sim.cameras(pred_c2w)
    rot_res = rotation_angle_deg(np.einsum("sji,sjk->sik", mapped[:, :3, :3], prior_c2w[:, :3, :3]))
    centre_res = np.sqrt(((mapped[:, :3, 3] - cq) ** 2).sum(axis=1).mean())
    return Similarity(scale, R, t, method, float(np.sqrt((rot_res ** 2).mean())), float(centre_res))
