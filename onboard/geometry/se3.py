"""SO(3) / SE(3) helpers on numpy float64 arrays.

Conventions: a pose is a 4x4 matrix ``T_a_b`` that maps points of frame b into frame a
(``p_a = T_a_b @ p_b``). Tangent vectors are ``xi = (rho, phi)``: translation part first, then
rotation (axis-angle), and ``T = exp(xi)``. Quaternions are ``(w, x, y, z)``, unit norm.
"""
from __future__ import annotations

import numpy as np

_EPS = 1e-10


def skew(v: np.ndarray) -> np.ndarray:
    """(3,) -> (3, 3) cross-product matrix, ``skew(a) @ b == cross(a, b)``."""
    x, y, z = np.asarray(v, dtype=np.float64)
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def so3_exp(phi: np.ndarray) -> np.ndarray:
    """Axis-angle (3,) -> rotation matrix (3, 3) (Rodrigues)."""
    phi = np.asarray(phi, dtype=np.float64)
    theta = float(np.linalg.norm(phi))
    K = skew(phi)
    if theta < 1e-8:
        return np.eye(3) + K + 0.5 * K @ K
    return np.eye(3) + np.sin(theta) / theta * K + (1.0 - np.cos(theta)) / theta**2 * K @ K


def so3_log(R: np.ndarray) -> np.ndarray:
    """Rotation matrix (3, 3) -> axis-angle (3,), angle in [0, pi]."""
    R = np.asarray(R, dtype=np.float64)
    cos_theta = np.clip((np.trace(R) - 1.0) * 0.5, -1.0, 1.0)
    theta = float(np.arccos(cos_theta))
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    if theta < 1e-6:
        return 0.5 * w
    if np.pi - theta < 1e-4:
        # Near pi: axis from the symmetric part, sign from the antisymmetric part.
        B = 0.5 * (R + np.eye(3))
        axis = np.sqrt(np.clip(np.diag(B), 0.0, None))
        k = int(np.argmax(axis))
        axis = B[k] / max(axis[k], _EPS)
        axis /= np.linalg.norm(axis)
        if np.dot(axis, w) < 0:
            axis = -axis
        return theta * axis
    return theta / (2.0 * np.sin(theta)) * w


def _so3_left_jacobian(phi: np.ndarray) -> np.ndarray:
    theta = float(np.linalg.norm(phi))
    K = skew(phi)
    if theta < 1e-8:
        return np.eye(3) + 0.5 * K + K @ K / 6.0
    return (np.eye(3) + (1.0 - np.cos(theta)) / theta**2 * K
            + (theta - np.sin(theta)) / theta**3 * K @ K)


def se3_exp(xi: np.ndarray) -> np.ndarray:
    """Tangent vector (6,) = (rho, phi) -> pose (4, 4)."""
    xi = np.asarray(xi, dtype=np.float64)
    T = np.eye(4)
    T[:3, :3] = so3_exp(xi[3:])
    T[:3, 3] = _so3_left_jacobian(xi[3:]) @ xi[:3]
    return T


def se3_log(T: np.ndarray) -> np.ndarray:
    """Pose (4, 4) -> tangent vector (6,) = (rho, phi); inverse of :func:`se3_exp`."""
    T = np.asarray(T, dtype=np.float64)
    phi = so3_log(T[:3, :3])
    rho = np.linalg.solve(_so3_left_jacobian(phi), T[:3, 3])
    return np.concatenate([rho, phi])


def make_pose(R: np.ndarray | None = None, t: np.ndarray | None = None) -> np.ndarray:
    """Build a 4x4 pose from a rotation (3, 3) and a translation (3,) (identity where omitted)."""
    T = np.eye(4)
    if R is not None:
        T[:3, :3] = R
    if t is not None:
        T[:3, 3] = t
    return T


def inverse(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid pose (4, 4) or a stack (N, 4, 4), without a general matrix inverse."""
    T = np.asarray(T, dtype=np.float64)
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    out = np.zeros_like(T)
    Rt = np.swapaxes(R, -1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, t)
    out[..., 3, 3] = 1.0
    return out


def transform_points(T_a_b: np.ndarray, p_b: np.ndarray) -> np.ndarray:
    """Map points (N, 3) of frame b into frame a."""
    return np.asarray(p_b) @ T_a_b[:3, :3].T + T_a_b[:3, 3]


def is_rigid(T: np.ndarray, tol: float = 1e-6) -> bool:
    """True when T is a finite 4x4 rigid transform (orthonormal rotation, det +1, last row 0 0 0 1)."""
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        return False
    R = T[:3, :3]
    return (np.allclose(R @ R.T, np.eye(3), atol=tol) and abs(np.linalg.det(R) - 1.0) < tol
            and np.allclose(T[3], [0.0, 0.0, 0.0, 1.0], atol=tol))


def orthonormalize(R: np.ndarray) -> np.ndarray:
    """Closest rotation matrix (SVD projection) to a nearly orthonormal (3, 3) matrix."""
    U, _, Vt = np.linalg.svd(R)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt


def quat_to_rot(q_wxyz: np.ndarray) -> np.ndarray:
    """Quaternion (w, x, y, z) (normalized here) -> rotation matrix (3, 3)."""
    w, x, y, z = np.asarray(q_wxyz, dtype=np.float64) / np.linalg.norm(q_wxyz)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def rot_to_quat(R: np.ndarray) -> np.ndarray:
    """Rotation matrix (3, 3) -> unit quaternion (w, x, y, z) with w >= 0."""
    R = np.asarray(R, dtype=np.float64)
    tr = np.trace(R)
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = np.array([0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s])
    else:
        i = int(np.argmax(np.diag(R)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * np.sqrt(max(1.0 + R[i, i] - R[j, j] - R[k, k], _EPS))
        q = np.empty(4)
        q[0] = (R[k, j] - R[j, k]) / s
        q[1 + i] = 0.25 * s
        q[1 + j] = (R[j, i] + R[i, j]) / s
        q[1 + k] = (R[k, i] + R[i, k]) / s
    if q[0] < 0:
        q = -q
    return q / np.linalg.norm(q)


def interpolate_poses(stamps_ns: np.ndarray, poses: np.ndarray, query_ns: np.ndarray) -> np.ndarray:
    """Interpolate a timed pose sequence at query stamps.

    stamps_ns: (N,) strictly increasing int64; poses: (N, 4, 4); query_ns: (M,) int64 within
    [stamps_ns[0], stamps_ns[-1]] (a ValueError otherwise). Translation is linear, rotation is
    geodesic (slerp via so3 exp/log). Returns (M, 4, 4).
    """
    stamps_ns = np.asarray(stamps_ns, dtype=np.int64)
    query_ns = np.asarray(query_ns, dtype=np.int64)
    if len(stamps_ns) < 1 or np.any(np.diff(stamps_ns) <= 0):
        raise ValueError("pose stamps must be strictly increasing")
    if len(query_ns) and (query_ns.min() < stamps_ns[0] or query_ns.max() > stamps_ns[-1]):
        raise ValueError(
            f"query stamps [{query_ns.min()}, {query_ns.max()}] ns outside the pose range "
            f"[{stamps_ns[0]}, {stamps_ns[-1]}] ns")
    idx = np.clip(np.searchsorted(stamps_ns, query_ns, side="right") - 1, 0, max(len(stamps_ns) - 2, 0))
    out = np.empty((len(query_ns), 4, 4))
    for m, (i, q) in enumerate(zip(idx, query_ns)):
        if len(stamps_ns) == 1 or q == stamps_ns[i]:
            out[m] = poses[i]
            continue
        s = (q - stamps_ns[i]) / float(stamps_ns[i + 1] - stamps_ns[i])
        R0, R1 = poses[i, :3, :3], poses[i + 1, :3, :3]
        out[m] = make_pose(R0 @ so3_exp(s * so3_log(R0.T @ R1)),
                           (1.0 - s) * poses[i, :3, 3] + s * poses[i + 1, :3, 3])
    return out


def rotation_angle_deg(R: np.ndarray) -> float:
    """Angle (degrees) of a rotation matrix (3, 3)."""
    return float(np.degrees(np.linalg.norm(so3_log(R))))
