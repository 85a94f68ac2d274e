"""SE(3) and SO(3) maths in the course convention, batched over leading axes.

Tangent vectors are ``xi = [rho; theta]`` (translation first). Poses are 4x4 matrices and are
perturbed on the right: ``T = mu @ exp(hat(dxi))``. GTSAM orders its Pose3 tangent
``[theta; rho]``: :func:`to_gtsam_tangent` / :func:`from_gtsam_tangent` are the only place where
the two orders meet.

Closed forms follow Barfoot, *State Estimation for Robotics* (2017), sections 7.1.3-7.1.5.
"""

from __future__ import annotations

import numpy as np

_SMALL = 1e-6  # below this rotation angle the Taylor series replace the closed forms


def skew(w: np.ndarray) -> np.ndarray:
    """``w^``: the 3x3 cross-product matrix of ``w`` (..., 3) -> (..., 3, 3)."""
    w = np.asarray(w, dtype=float)
    out = np.zeros(w.shape[:-1] + (3, 3))
    out[..., 0, 1], out[..., 0, 2] = -w[..., 2], w[..., 1]
    out[..., 1, 0], out[..., 1, 2] = w[..., 2], -w[..., 0]
    out[..., 2, 0], out[..., 2, 1] = -w[..., 1], w[..., 0]
    return out


def unskew(W: np.ndarray) -> np.ndarray:
    """Inverse of :func:`skew`: (..., 3, 3) -> (..., 3)."""
    return np.stack([W[..., 2, 1], W[..., 0, 2], W[..., 1, 0]], axis=-1)


def hat(xi: np.ndarray) -> np.ndarray:
    """``xi^`` in se(3): ``[[theta^, rho], [0, 0]]`` for ``xi = [rho; theta]`` (..., 6) -> (..., 4, 4)."""
    xi = np.asarray(xi, dtype=float)
    out = np.zeros(xi.shape[:-1] + (4, 4))
    out[..., :3, :3] = skew(xi[..., 3:])
    out[..., :3, 3] = xi[..., :3]
    return out


def vee(X: np.ndarray) -> np.ndarray:
    """Inverse of :func:`hat`: (..., 4, 4) -> (..., 6)."""
    return np.concatenate([X[..., :3, 3], unskew(X[..., :3, :3])], axis=-1)


def _angle_coefficients(theta: np.ndarray):
    """``a = sin(t)/t``, ``b = (1-cos t)/t^2``, ``c = (t - sin t)/t^3`` with series near zero."""
    t2 = theta * theta
    small = theta < _SMALL
    safe = np.where(small, 1.0, theta)
    a = np.where(small, 1.0 - t2 / 6.0, np.sin(safe) / safe)
    b = np.where(small, 0.5 - t2 / 24.0, (1.0 - np.cos(safe)) / (safe * safe))
    c = np.where(small, 1.0 / 6.0 - t2 / 120.0, (safe - np.sin(safe)) / (safe**3))
    return a, b, c


def so3_exp(w: np.ndarray) -> np.ndarray:
    """Rodrigues: ``exp(w^) = I + a w^ + b w^2`` (..., 3) -> (..., 3, 3)."""
    w = np.asarray(w, dtype=float)
    a, b, _ = _angle_coefficients(np.linalg.norm(w, axis=-1))
    W = skew(w)
    return np.eye(3) + a[..., None, None] * W + b[..., None, None] * (W @ W)


def so3_left_jacobian(w: np.ndarray) -> np.ndarray:
    """``J(w) = I + b w^ + c w^2`` (Barfoot eq. 7.37), (..., 3) -> (..., 3, 3)."""
    w = np.asarray(w, dtype=float)
    _, b, c = _angle_coefficients(np.linalg.norm(w, axis=-1))
    W = skew(w)
    return np.eye(3) + b[..., None, None] * W + c[..., None, None] * (W @ W)


def so3_log(R: np.ndarray) -> np.ndarray:
    """Inverse of :func:`so3_exp`, angle in [0, pi]; robust near 0 and near pi. (..., 3, 3) -> (..., 3)."""
    R = np.asarray(R, dtype=float)
    cos = np.clip((np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0, -1.0, 1.0)
    theta = np.arccos(cos)
    v = unskew(R - np.swapaxes(R, -1, -2)) / 2.0  # sin(theta) * axis
    a, _, _ = _angle_coefficients(theta)
    out = v / a[..., None]
    # Near pi sin(theta) vanishes: take the axis from the symmetric part, R + I = 2 cos^2 ... axis axis^T.
    near_pi = theta > np.pi - 1e-4
    if np.any(near_pi):
        Rp = R[near_pi]
        S = (Rp + np.eye(3)) / 2.0
        col = np.argmax(np.diagonal(S, axis1=-2, axis2=-1), axis=-1)
        axis = S[np.arange(len(Rp)), :, col]
        axis /= np.linalg.norm(axis, axis=-1, keepdims=True)
        sign = np.sign(np.sum(axis * v[near_pi], axis=-1))
        sign[sign == 0] = 1.0
        out[near_pi] = axis * (sign * theta[near_pi])[..., None]
    return out


def exp(xi: np.ndarray) -> np.ndarray:
    """``exp(xi^) = [[exp(theta^), J(theta) rho], [0, 1]]`` (..., 6) -> (..., 4, 4)."""
    xi = np.asarray(xi, dtype=float)
    out = np.zeros(xi.shape[:-1] + (4, 4))
    out[..., :3, :3] = so3_exp(xi[..., 3:])
    out[..., :3, 3] = np.einsum("...ij,...j->...i", so3_left_jacobian(xi[..., 3:]), xi[..., :3])
    out[..., 3, 3] = 1.0
    return out


def log(T: np.ndarray) -> np.ndarray:
    """Inverse of :func:`exp`: ``[J(theta)^-1 p; theta]`` (..., 4, 4) -> (..., 6)."""
    T = np.asarray(T, dtype=float)
    theta = so3_log(T[..., :3, :3])
    rho = np.linalg.solve(so3_left_jacobian(theta), T[..., :3, 3][..., None])[..., 0]
    return np.concatenate([rho, theta], axis=-1)


def inverse(T: np.ndarray) -> np.ndarray:
    """``T^-1 = [[R^T, -R^T p], [0, 1]]`` (..., 4, 4)."""
    T = np.asarray(T, dtype=float)
    Rt = np.swapaxes(T[..., :3, :3], -1, -2)
    out = np.zeros(T.shape)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, T[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out


def adjoint(T: np.ndarray) -> np.ndarray:
    """``Ad(T) = [[R, p^ R], [0, R]]`` so that ``T exp(xi^) T^-1 = exp((Ad(T) xi)^)``. (..., 4, 4) -> (..., 6, 6)."""
    T = np.asarray(T, dtype=float)
    R = T[..., :3, :3]
    out = np.zeros(T.shape[:-2] + (6, 6))
    out[..., :3, :3] = R
    out[..., 3:, 3:] = R
    out[..., :3, 3:] = skew(T[..., :3, 3]) @ R
    return out


def ad(xi: np.ndarray) -> np.ndarray:
    """``ad(xi) = [[theta^, rho^], [0, theta^]]``, the se(3) adjoint (``curly hat``). (..., 6) -> (..., 6, 6)."""
    xi = np.asarray(xi, dtype=float)
    out = np.zeros(xi.shape[:-1] + (6, 6))
    W = skew(xi[..., 3:])
    out[..., :3, :3] = W
    out[..., 3:, 3:] = W
    out[..., :3, 3:] = skew(xi[..., :3])
    return out


def odot(s: np.ndarray) -> np.ndarray:
    """``s_odot = [[I, -p^], [0, 0]]`` for a homogeneous point ``s = [p; 1]``: ``xi^ s = s_odot xi``.

    Accepts (..., 3) or homogeneous (..., 4) points, returns (..., 4, 6).
    """
    s = np.asarray(s, dtype=float)
    p = s[..., :3]
    scale = s[..., 3] if s.shape[-1] == 4 else np.ones(s.shape[:-1])
    out = np.zeros(s.shape[:-1] + (4, 6))
    out[..., :3, :3] = scale[..., None, None] * np.eye(3)
    out[..., :3, 3:] = -skew(p)
    return out


def transform_points(a_T_b: np.ndarray, p_b: np.ndarray) -> np.ndarray:
    """``p_a = R p_b + t`` for points (..., 3), broadcasting over leading axes."""
    return np.einsum("...ij,...j->...i", a_T_b[..., :3, :3], p_b) + a_T_b[..., :3, 3]


# The single tangent-order conversion between this project and GTSAM's Pose3.
_TO_GTSAM = np.r_[3:6, 0:3]


def to_gtsam_tangent(xi: np.ndarray) -> np.ndarray:
    """``[rho; theta] -> [theta; rho]`` for vectors (..., 6)."""
    return np.asarray(xi)[..., _TO_GTSAM]


def from_gtsam_tangent(xi: np.ndarray) -> np.ndarray:
    """``[theta; rho] -> [rho; theta]`` for vectors (..., 6)."""
    return np.asarray(xi)[..., _TO_GTSAM]  # the permutation is its own inverse


def covariance_to_gtsam(P: np.ndarray) -> np.ndarray:
    """Reorder a 6x6 (or (..., 6+n, 6+n) with the pose first) covariance into GTSAM's tangent order."""
    P = np.asarray(P)
    idx = np.r_[_TO_GTSAM, 6 : P.shape[-1]]
    return P[..., idx[:, None], idx[None, :]]


covariance_from_gtsam = covariance_to_gtsam  # the permutation is its own inverse


def quat_wxyz_from_matrix(R: np.ndarray) -> np.ndarray:
    """Unit quaternion ``[w, x, y, z]`` with ``w >= 0`` from rotation matrices (..., 3, 3) (Shepperd 1978)."""
    R = np.asarray(R, dtype=float)
    tr = np.trace(R, axis1=-2, axis2=-1)
    d = np.diagonal(R, axis1=-2, axis2=-1)
    # Four candidate (unnormalised) quaternions; take the one with the largest norm for stability.
    cands = np.stack(
        [
            np.stack([1 + tr, R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1),
            np.stack([R[..., 2, 1] - R[..., 1, 2], 1 + 2 * d[..., 0] - tr, R[..., 0, 1] + R[..., 1, 0], R[..., 0, 2] + R[..., 2, 0]], -1),
            np.stack([R[..., 0, 2] - R[..., 2, 0], R[..., 0, 1] + R[..., 1, 0], 1 + 2 * d[..., 1] - tr, R[..., 1, 2] + R[..., 2, 1]], -1),
            np.stack([R[..., 1, 0] - R[..., 0, 1], R[..., 0, 2] + R[..., 2, 0], R[..., 1, 2] + R[..., 2, 1], 1 + 2 * d[..., 2] - tr], -1),
        ],
        axis=-2,
    )
    best = np.argmax(np.stack([tr, d[..., 0], d[..., 1], d[..., 2]], -1), axis=-1)
    q = np.take_along_axis(cands, best[..., None, None], axis=-2)[..., 0, :]
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[..., :1] < 0, -q, q)


def matrix_from_quat_wxyz(q: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) from quaternions ``[w, x, y, z]`` (normalised here)."""
    q = np.asarray(q, dtype=float)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        axis=-2,
    )


def rotation_angle(R: np.ndarray) -> np.ndarray:
    """Rotation angle ``arccos((tr R - 1) / 2)`` of (..., 3, 3), in radians."""
    return np.arccos(np.clip((np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0, -1.0, 1.0))
