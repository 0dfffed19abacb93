"""Rotations: quaternions, direction cosine matrices, rotation vectors, roll/pitch/yaw, skew.

Conventions (fixed for the whole project)
-----------------------------------------
* Quaternions are Hamilton quaternions stored **scalar first**, ``[w, x, y, z]``, as float64
  arrays of shape ``(..., 4)``. ``q_a_b`` maps a vector's coordinates from frame ``b`` into
  frame ``a``: ``v_a = q_a_b ⊗ [0, v_b] ⊗ q_a_b*``. The matching direction cosine matrix
  ``C_a_b`` (shape ``(..., 3, 3)``) gives ``v_a = C_a_b @ v_b``. Composition reads left to
  right in frames: ``q_a_c = q_a_b ⊗ q_b_c``. The IMU attitude is ``q_enu_flu`` (body to nav,
  PSINS ``qnb``).
* A rotation vector ``rv`` (shape ``(..., 3)``, rad) is the axis times the angle of the
  rotation ``q = [cos(|rv|/2), sin(|rv|/2) rv/|rv|]``.
* Euler angles follow REP-103: ``C_enu_flu = Rz(yaw) @ Ry(pitch) @ Rx(roll)``, arrays of shape
  ``(..., 3)`` ordered ``[roll, pitch, yaw]`` in radians. yaw = 0 has the body x axis pointing
  east, counter-clockwise positive (yaw = +90° points x north); pitch is positive nose down
  in FLU (rotation about +y, which points left); roll is positive right side down.
* ROS messages store quaternions as ``(x, y, z, w)``; :func:`quat_from_xyzw` and
  :func:`quat_to_xyzw` are the only place the order is changed.

Every function is vectorised over leading dimensions and computes in float64.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from inalign_core.types import FloatArray, stack_last

# Below this rotation angle (rad) the trigonometric ratios are replaced by their Taylor
# series: with terms up to the 4th power the truncation error is below 1e-22 relative.
_SMALL_ANGLE_RAD = 1e-4

# When |cos(pitch)| is below this, roll and yaw are not separable (gimbal lock): roll is set
# to zero and yaw carries the whole rotation about the vertical. The DCM is still reproduced
# to this tolerance.
_GIMBAL_LOCK_COS = 1e-12


class RotationShapeError(ValueError):
    """An array given to a rotation function does not have the expected trailing shape."""


def _as_vectors(a: npt.ArrayLike, n: int, name: str) -> FloatArray:
    arr = np.asarray(a, dtype=np.float64)
    if arr.ndim == 0 or arr.shape[-1] != n:
        raise RotationShapeError(f"{name} must have shape (..., {n}), got {arr.shape}")
    return arr


def _as_matrices(a: npt.ArrayLike, name: str) -> FloatArray:
    arr = np.asarray(a, dtype=np.float64)
    if arr.ndim < 2 or arr.shape[-2:] != (3, 3):
        raise RotationShapeError(f"{name} must have shape (..., 3, 3), got {arr.shape}")
    return arr


def skew(v: npt.ArrayLike) -> FloatArray:
    """Cross-product matrix: ``skew(v) @ u == cross(v, u)``.

    Parameters
    ----------
    v : array_like, shape (..., 3)

    Returns
    -------
    ndarray, shape (..., 3, 3)
    """
    v = _as_vectors(v, 3, "v")
    out = np.zeros((*v.shape[:-1], 3, 3))
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    out[..., 0, 1] = -z
    out[..., 0, 2] = y
    out[..., 1, 0] = z
    out[..., 1, 2] = -x
    out[..., 2, 0] = -y
    out[..., 2, 1] = x
    return out


def quat_multiply(p: npt.ArrayLike, q: npt.ArrayLike) -> FloatArray:
    """Hamilton product ``p ⊗ q`` (so that ``q_a_c = q_a_b ⊗ q_b_c``).

    Parameters
    ----------
    p, q : array_like, shape (..., 4), broadcastable, scalar first

    Returns
    -------
    ndarray, shape (..., 4)
    """
    p = _as_vectors(p, 4, "p")
    q = _as_vectors(q, 4, "q")
    pw, px, py, pz = p[..., 0], p[..., 1], p[..., 2], p[..., 3]
    qw, qx, qy, qz = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return stack_last(
        pw * qw - px * qx - py * qy - pz * qz,
        pw * qx + px * qw + py * qz - pz * qy,
        pw * qy - px * qz + py * qw + pz * qx,
        pw * qz + px * qy - py * qx + pz * qw,
    )


def quat_conjugate(q: npt.ArrayLike) -> FloatArray:
    """Conjugate ``[w, -x, -y, -z]``; the inverse rotation of a unit quaternion.

    Parameters
    ----------
    q : array_like, shape (..., 4)

    Returns
    -------
    ndarray, shape (..., 4)
    """
    q = _as_vectors(q, 4, "q")
    out = -q
    out[..., 0] = q[..., 0]
    return out


def quat_normalize(q: npt.ArrayLike) -> FloatArray:
    """Scale to unit norm.

    Parameters
    ----------
    q : array_like, shape (..., 4)

    Returns
    -------
    ndarray, shape (..., 4)

    Raises
    ------
    RotationShapeError
        If a quaternion has zero (or non-finite) norm.
    """
    q = _as_vectors(q, 4, "q")
    norm: FloatArray = np.linalg.norm(q, axis=-1, keepdims=True)
    if not np.all(np.isfinite(norm)) or np.any(norm == 0.0):
        raise RotationShapeError("cannot normalise a quaternion of zero or non-finite norm")
    return q / norm


def quat_rotate(q: npt.ArrayLike, v: npt.ArrayLike) -> FloatArray:
    """Rotate vectors: ``v_a = q_a_b ⊗ [0, v_b] ⊗ q_a_b*`` for a unit quaternion.

    Parameters
    ----------
    q : array_like, shape (..., 4), unit quaternion ``q_a_b``
    v : array_like, shape (..., 3), coordinates in frame b (broadcast against ``q``)

    Returns
    -------
    ndarray, shape (..., 3), coordinates in frame a
    """
    q = _as_vectors(q, 4, "q")
    v = _as_vectors(v, 3, "v")
    # v + 2w (u x v) + 2 u x (u x v), on components (np.cross costs more than the sums).
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    vx, vy, vz = v[..., 0], v[..., 1], v[..., 2]
    tx = 2.0 * (y * vz - z * vy)
    ty = 2.0 * (z * vx - x * vz)
    tz = 2.0 * (x * vy - y * vx)
    return stack_last(
        vx + w * tx + (y * tz - z * ty),
        vy + w * ty + (z * tx - x * tz),
        vz + w * tz + (x * ty - y * tx),
    )


def quat_to_dcm(q: npt.ArrayLike) -> FloatArray:
    """Direction cosine matrix ``C_a_b`` of a unit quaternion ``q_a_b``.

    Parameters
    ----------
    q : array_like, shape (..., 4)

    Returns
    -------
    ndarray, shape (..., 3, 3)
    """
    q = _as_vectors(q, 4, "q")
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    out = np.empty((*q.shape[:-1], 3, 3))
    out[..., 0, 0] = 1.0 - 2.0 * (y * y + z * z)
    out[..., 0, 1] = 2.0 * (x * y - w * z)
    out[..., 0, 2] = 2.0 * (x * z + w * y)
    out[..., 1, 0] = 2.0 * (x * y + w * z)
    out[..., 1, 1] = 1.0 - 2.0 * (x * x + z * z)
    out[..., 1, 2] = 2.0 * (y * z - w * x)
    out[..., 2, 0] = 2.0 * (x * z - w * y)
    out[..., 2, 1] = 2.0 * (y * z + w * x)
    out[..., 2, 2] = 1.0 - 2.0 * (x * x + y * y)
    return out


def dcm_to_quat(C: npt.ArrayLike) -> FloatArray:
    """Unit quaternion ``q_a_b`` (with ``w >= 0``) of a rotation matrix ``C_a_b``.

    Shepperd's method: the largest of ``w², x², y², z²`` is taken from the diagonal and the
    other components from off-diagonal sums, which keeps full precision at every angle.

    Parameters
    ----------
    C : array_like, shape (..., 3, 3), a rotation matrix

    Returns
    -------
    ndarray, shape (..., 4)
    """
    C = _as_matrices(C, "C")
    lead = C.shape[:-2]
    m = C.reshape(-1, 3, 3)
    c00, c01, c02 = m[:, 0, 0], m[:, 0, 1], m[:, 0, 2]
    c10, c11, c12 = m[:, 1, 0], m[:, 1, 1], m[:, 1, 2]
    c20, c21, c22 = m[:, 2, 0], m[:, 2, 1], m[:, 2, 2]
    four_sq = np.stack(
        [
            1.0 + c00 + c11 + c22,
            1.0 + c00 - c11 - c22,
            1.0 - c00 + c11 - c22,
            1.0 - c00 - c11 + c22,
        ],
        axis=-1,
    )
    k = np.argmax(four_sq, axis=-1)
    out = np.empty((m.shape[0], 4))
    for idx in range(4):
        sel = k == idx
        if not np.any(sel):
            continue
        big = 0.5 * np.sqrt(four_sq[sel, idx])
        inv = 0.25 / big
        d21, d02, d10 = c21[sel] - c12[sel], c02[sel] - c20[sel], c10[sel] - c01[sel]
        s01, s02, s12 = c01[sel] + c10[sel], c02[sel] + c20[sel], c12[sel] + c21[sel]
        if idx == 0:
            comp = (big, d21 * inv, d02 * inv, d10 * inv)
        elif idx == 1:
            comp = (d21 * inv, big, s01 * inv, s02 * inv)
        elif idx == 2:
            comp = (d02 * inv, s01 * inv, big, s12 * inv)
        else:
            comp = (d10 * inv, s02 * inv, s12 * inv, big)
        out[sel] = np.stack(comp, axis=-1)
    out *= np.where(out[:, :1] < 0.0, -1.0, 1.0)
    out /= np.linalg.norm(out, axis=-1, keepdims=True)
    return out.reshape(*lead, 4)


def rotvec_to_quat(rv: npt.ArrayLike) -> FloatArray:
    """Unit quaternion of a rotation vector.

    Parameters
    ----------
    rv : array_like, shape (..., 3), rad

    Returns
    -------
    ndarray, shape (..., 4)
    """
    rv = _as_vectors(rv, 3, "rv")
    theta2 = np.sum(rv * rv, axis=-1)
    theta = np.sqrt(theta2)
    small = theta < _SMALL_ANGLE_RAD
    safe = np.where(small, 1.0, theta)
    # sin(θ/2)/θ and cos(θ/2) with their series below the threshold (no 0/0).
    k = np.where(small, 0.5 - theta2 / 48.0 + theta2 * theta2 / 3840.0, np.sin(0.5 * safe) / safe)
    w = np.where(small, 1.0 - theta2 / 8.0 + theta2 * theta2 / 384.0, np.cos(0.5 * theta))
    return np.concatenate([w[..., None], k[..., None] * rv], axis=-1)


def quat_to_rotvec(q: npt.ArrayLike) -> FloatArray:
    """Rotation vector (angle in ``[0, π]``) of a unit quaternion.

    Parameters
    ----------
    q : array_like, shape (..., 4)

    Returns
    -------
    ndarray, shape (..., 3), rad
    """
    q = _as_vectors(q, 4, "q")
    # q and -q are the same rotation; w >= 0 picks the angle in [0, π].
    q = q * np.where(q[..., :1] < 0.0, -1.0, 1.0)
    w = q[..., 0]
    u = q[..., 1:]
    n: FloatArray = np.linalg.norm(u, axis=-1)
    x2 = (n / np.where(w == 0.0, 1.0, w)) ** 2
    small = (n < 0.5 * _SMALL_ANGLE_RAD) & (w > 0.0)
    safe_n = np.where(small, 1.0, n)
    # θ/|u| = 2 atan(|u|/w)/|u|, series 2/w (1 - x²/3 + x⁴/5) for x = |u|/w small.
    factor = np.where(
        small,
        2.0 / np.where(w == 0.0, 1.0, w) * (1.0 - x2 / 3.0 + x2 * x2 / 5.0),
        2.0 * np.arctan2(n, w) / safe_n,
    )
    return factor[..., None] * u


def rotvec_to_dcm(rv: npt.ArrayLike) -> FloatArray:
    """Rotation matrix of a rotation vector (Rodrigues).

    Parameters
    ----------
    rv : array_like, shape (..., 3), rad

    Returns
    -------
    ndarray, shape (..., 3, 3)
    """
    return quat_to_dcm(rotvec_to_quat(rv))


def dcm_to_rotvec(C: npt.ArrayLike) -> FloatArray:
    """Rotation vector (angle in ``[0, π]``) of a rotation matrix.

    Parameters
    ----------
    C : array_like, shape (..., 3, 3)

    Returns
    -------
    ndarray, shape (..., 3), rad
    """
    return quat_to_rotvec(dcm_to_quat(C))


def euler_to_quat(roll: npt.ArrayLike, pitch: npt.ArrayLike, yaw: npt.ArrayLike) -> FloatArray:
    """Quaternion ``q_enu_flu`` of REP-103 angles: ``Rz(yaw) Ry(pitch) Rx(roll)``.

    Parameters
    ----------
    roll, pitch, yaw : array_like, broadcastable shapes (...), rad

    Returns
    -------
    ndarray, shape (..., 4)
    """
    r, p, y = np.broadcast_arrays(
        np.asarray(roll, dtype=np.float64),
        np.asarray(pitch, dtype=np.float64),
        np.asarray(yaw, dtype=np.float64),
    )
    cr, sr = np.cos(0.5 * r), np.sin(0.5 * r)
    cp, sp = np.cos(0.5 * p), np.sin(0.5 * p)
    cy, sy = np.cos(0.5 * y), np.sin(0.5 * y)
    # Expanded product qz(yaw) ⊗ qy(pitch) ⊗ qx(roll).
    return np.stack(
        [
            cy * cp * cr + sy * sp * sr,
            cy * cp * sr - sy * sp * cr,
            cy * sp * cr + sy * cp * sr,
            sy * cp * cr - cy * sp * sr,
        ],
        axis=-1,
    )


def euler_to_dcm(rpy: npt.ArrayLike) -> FloatArray:
    """Rotation matrix ``C_enu_flu = Rz(yaw) @ Ry(pitch) @ Rx(roll)``.

    Parameters
    ----------
    rpy : array_like, shape (..., 3), ``[roll, pitch, yaw]`` rad

    Returns
    -------
    ndarray, shape (..., 3, 3)
    """
    rpy = _as_vectors(rpy, 3, "rpy")
    cr, sr = np.cos(rpy[..., 0]), np.sin(rpy[..., 0])
    cp, sp = np.cos(rpy[..., 1]), np.sin(rpy[..., 1])
    cy, sy = np.cos(rpy[..., 2]), np.sin(rpy[..., 2])
    out = np.empty((*rpy.shape[:-1], 3, 3))
    out[..., 0, 0] = cy * cp
    out[..., 0, 1] = cy * sp * sr - sy * cr
    out[..., 0, 2] = cy * sp * cr + sy * sr
    out[..., 1, 0] = sy * cp
    out[..., 1, 1] = sy * sp * sr + cy * cr
    out[..., 1, 2] = sy * sp * cr - cy * sr
    out[..., 2, 0] = -sp
    out[..., 2, 1] = cp * sr
    out[..., 2, 2] = cp * cr
    return out


def dcm_to_euler(C: npt.ArrayLike) -> FloatArray:
    """REP-103 angles ``[roll, pitch, yaw]`` of ``C_enu_flu``.

    roll and yaw are in ``(-π, π]``, pitch in ``[-π/2, π/2]``. At pitch = ±90° (gimbal lock)
    only ``yaw ∓ roll`` is defined: roll is returned as 0 and yaw carries the rotation. Yaw and
    pitch are computed after removing the computed roll, so the returned angles always
    reproduce ``C`` (also near the lock, where roll itself is poorly conditioned).

    Parameters
    ----------
    C : array_like, shape (..., 3, 3)

    Returns
    -------
    ndarray, shape (..., 3), rad
    """
    C = _as_matrices(C, "C")
    c21, c22 = C[..., 2, 1], C[..., 2, 2]
    cos_pitch = np.hypot(c21, c22)
    roll = np.where(cos_pitch < _GIMBAL_LOCK_COS, 0.0, np.arctan2(c21, c22))
    cr, sr = np.cos(roll), np.sin(roll)
    # M = C Rx(roll)^T = Rz(yaw) Ry(pitch): M01 = -sin(yaw), M11 = cos(yaw).
    m01 = C[..., 0, 1] * cr - C[..., 0, 2] * sr
    m11 = C[..., 1, 1] * cr - C[..., 1, 2] * sr
    yaw = np.arctan2(-m01, m11)
    # Rz(yaw)^T M = Ry(pitch): first row [cos(pitch), 0, sin(pitch)].
    cos_p = np.cos(yaw) * C[..., 0, 0] + np.sin(yaw) * C[..., 1, 0]
    pitch = np.arctan2(-C[..., 2, 0], cos_p)
    return np.stack([roll, pitch, yaw], axis=-1)


def quat_to_euler(q: npt.ArrayLike) -> FloatArray:
    """REP-103 angles ``[roll, pitch, yaw]`` of ``q_enu_flu`` (see :func:`dcm_to_euler`).

    Parameters
    ----------
    q : array_like, shape (..., 4)

    Returns
    -------
    ndarray, shape (..., 3), rad
    """
    return dcm_to_euler(quat_to_dcm(q))


def quat_from_xyzw(a: npt.ArrayLike) -> FloatArray:
    """Convert ROS order ``(x, y, z, w)`` to this module's ``[w, x, y, z]``.

    Parameters
    ----------
    a : array_like, shape (..., 4)

    Returns
    -------
    ndarray, shape (..., 4)
    """
    a = _as_vectors(a, 4, "a")
    return np.concatenate([a[..., 3:], a[..., :3]], axis=-1)


def quat_to_xyzw(q: npt.ArrayLike) -> FloatArray:
    """Convert ``[w, x, y, z]`` to ROS order ``(x, y, z, w)``.

    Parameters
    ----------
    q : array_like, shape (..., 4)

    Returns
    -------
    ndarray, shape (..., 4)
    """
    q = _as_vectors(q, 4, "q")
    return np.concatenate([q[..., 1:], q[..., :1]], axis=-1)
