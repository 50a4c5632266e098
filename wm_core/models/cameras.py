"""Camera conversions in torch. Conventions: OpenCV camera axes (x right, y down, z forward);
quaternions in camera vectors are scalar-last (x, y, z, w); FoVs in radians."""

import torch


def quat_xyzw_to_rotmat(q: torch.Tensor) -> torch.Tensor:
    """[..., 4] (x, y, z, w), any norm (uses s = 2/|q|^2; a zero quaternion gives the identity) ->
    [..., 3, 3]."""
    x, y, z, w = q.unbind(-1)
    s = 2.0 / (q * q).sum(-1).clamp_min(1e-24)
    rows = [
        1 - s * (y * y + z * z), s * (x * y - z * w), s * (x * z + y * w),
        s * (x * y + z * w), 1 - s * (x * x + z * z), s * (y * z - x * w),
        s * (x * z - y * w), s * (y * z + x * w), 1 - s * (x * x + y * y),
    ]
    return torch.stack(rows, dim=-1).reshape(q.shape[:-1] + (3, 3))


def rotmat_to_quat_xyzw(R: torch.Tensor) -> torch.Tensor:
    """[..., 3, 3] -> [..., 4] unit quaternion (x, y, z, w) with w >= 0.

    Picks the best-conditioned of the four closed-form candidates (largest of 1 +- m00 +- m11 +- m22),
    with the denominators floored at 0.1 as in the official prior encoder.
    """
    m = R.reshape(R.shape[:-2] + (9,)).unbind(-1)
    m00, m01, m02, m10, m11, m12, m20, m21, m22 = m
    q_abs = torch.stack([1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22,
                         1 - m00 - m11 + m22], dim=-1).clamp_min(0).sqrt()
    candidates = torch.stack([  # rows: candidate k, columns (w, x, y, z)
        torch.stack([q_abs[..., 0] ** 2, m21 - m12, m02 - m20, m10 - m01], dim=-1),
        torch.stack([m21 - m12, q_abs[..., 1] ** 2, m10 + m01, m02 + m20], dim=-1),
        torch.stack([m02 - m20, m10 + m01, q_abs[..., 2] ** 2, m12 + m21], dim=-1),
        torch.stack([m10 - m01, m20 + m02, m21 + m12, q_abs[..., 3] ** 2], dim=-1),
    ], dim=-2)
    candidates = candidates / (2.0 * q_abs[..., None].clamp_min(0.1))
    best = q_abs.argmax(dim=-1)
    wxyz = torch.take_along_dim(candidates, best[..., None, None].expand(best.shape + (1, 4)), dim=-2)[..., 0, :]
    xyzw = wxyz[..., [1, 2, 3, 0]]
    return torch.where(xyzw[..., 3:] < 0, -xyzw, xyzw)


def camera_params_to_matrices(params: torch.Tensor, height: int, width: int):
    """Camera vector [..., 9] = w2c ``[t(3), q_xyzw(4), fov_v, fov_u]`` -> (c2w [..., 4, 4], K [..., 3, 3]).

    K is in pixels of the model input with the principal point at (W/2, H/2) (SPEC ODDITY-16).
    c2w is the general 4x4 inverse of ``[R | t]``, as in the official code.
    """
    t, q, fov_v, fov_u = params[..., :3], params[..., 3:7], params[..., 7], params[..., 8]
    w2c = torch.zeros(params.shape[:-1] + (4, 4), dtype=params.dtype, device=params.device)
    w2c[..., :3, :3] = quat_xyzw_to_rotmat(q)
    w2c[..., :3, 3] = t
    w2c[..., 3, 3] = 1.0
    c2w = torch.linalg.inv(w2c)
    K = torch.zeros(params.shape[:-1] + (3, 3), dtype=params.dtype, device=params.device)
    K[..., 0, 0] = (width / 2) / torch.tan(fov_u / 2)
    K[..., 1, 1] = (height / 2) / torch.tan(fov_v / 2)
    K[..., 0, 2] = width / 2
    K[..., 1, 2] = height / 2
    K[..., 2, 2] = 1.0
    return c2w, K
