"""Axis conversion between the GX2's FRD body / NED earth frames and REP-103 FLU / ENU.

The GX2 reports vectors in a forward-right-down body frame and an orientation matrix M with
``v_FRD = M @ v_NED`` (docs/gx2-protocol.md §11). The rest of the project is REP-103 FLU /
ENU (§11.4 there), so this is the only module that knows the device's axes:

* body vectors: ``v_FLU = C_FRD_FLU.T @ v_FRD`` = (x, -y, -z), for accel, gyro and mag;
* orientation: ``C_enu_flu = C_ENU_NED @ M.T @ C_FRD_FLU``, one rotation on the world side and
  one on the body side, as MicroStrain's own ROS driver does with ``use_enu_frame``.

Every function is a pure, stateless function of its arguments, vectorised over leading axes.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from inalign_core.rotation import dcm_to_quat, quat_to_dcm
from inalign_core.types import FloatArray

# NED coordinates into ENU: swap north and east, flip down to up. Symmetric, its own inverse.
C_ENU_NED: FloatArray = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
# FLU coordinates into FRD: a half turn about x. Symmetric, its own inverse.
C_FRD_FLU: FloatArray = np.diag([1.0, -1.0, -1.0])


def frd_to_flu(v_frd: npt.ArrayLike) -> FloatArray:
    """Body vectors from forward-right-down to forward-left-up axes.

    Parameters
    ----------
    v_frd : array_like, shape (..., 3), any unit

    Returns
    -------
    ndarray, shape (..., 3): (x, -y, -z), same unit
    """
    out = np.array(v_frd, dtype=np.float64)
    out[..., 1:] *= -1.0
    return out


def flu_to_frd(v_flu: npt.ArrayLike) -> FloatArray:
    """Body vectors from forward-left-up to forward-right-down axes (the same half turn)."""
    return frd_to_flu(v_flu)


def c_ned_frd_from_m(m_matrix: npt.ArrayLike) -> FloatArray:
    """Body-to-earth DCM ``C_ned_frd`` of the device's orientation matrix M (its transpose).

    Parameters
    ----------
    m_matrix : array_like, shape (..., 3, 3), ``v_FRD = M @ v_NED``

    Returns
    -------
    ndarray, shape (..., 3, 3)
    """
    return np.swapaxes(np.asarray(m_matrix, dtype=np.float64), -1, -2).copy()


def c_enu_flu_from_m(m_matrix: npt.ArrayLike) -> FloatArray:
    """Body-to-world DCM ``C_enu_flu`` of the device's orientation matrix M.

    Parameters
    ----------
    m_matrix : array_like, shape (..., 3, 3), ``v_FRD = M @ v_NED``

    Returns
    -------
    ndarray, shape (..., 3, 3): ``C_ENU_NED @ M.T @ C_FRD_FLU``
    """
    return C_ENU_NED @ c_ned_frd_from_m(m_matrix) @ C_FRD_FLU


def q_enu_flu_from_m(m_matrix: npt.ArrayLike) -> FloatArray:
    """Attitude quaternion ``q_enu_flu`` ([w, x, y, z], w >= 0) of the orientation matrix M.

    M is float32 on the wire and filtered on the device, so it is only nearly orthonormal;
    the quaternion is normalised.

    Parameters
    ----------
    m_matrix : array_like, shape (..., 3, 3)

    Returns
    -------
    ndarray, shape (..., 4)
    """
    return dcm_to_quat(c_enu_flu_from_m(m_matrix))


def q_ned_frd_from_m(m_matrix: npt.ArrayLike) -> FloatArray:
    """Attitude quaternion ``q_ned_frd`` ([w, x, y, z]) in the device's own frames."""
    return dcm_to_quat(c_ned_frd_from_m(m_matrix))


def m_from_q_enu_flu(q_enu_flu: npt.ArrayLike) -> FloatArray:
    """The orientation matrix M a GX2 would report at attitude ``q_enu_flu`` (emulator side).

    Parameters
    ----------
    q_enu_flu : array_like, shape (..., 4), [w, x, y, z]

    Returns
    -------
    ndarray, shape (..., 3, 3): ``M = C_ned_frd.T`` with ``C_ned_frd = C_ENU_NED.T @ C_enu_flu
    @ C_FRD_FLU.T``
    """
    c_ned_frd = C_ENU_NED.T @ quat_to_dcm(q_enu_flu) @ C_FRD_FLU.T
    return np.swapaxes(c_ned_frd, -1, -2).copy()


def euler_from_m(m_matrix: npt.ArrayLike) -> FloatArray:
    """Roll, pitch, yaw (aerospace ZYX, NED/FRD) the GX2 derives from M, rad, shape (..., 3).

    pitch = asin(-M13), roll = atan2(M23, M33), yaw = atan2(M12, M11) (docs/gx2-protocol.md
    §11.2).
    """
    m = np.asarray(m_matrix, dtype=np.float64)
    pitch = np.arcsin(np.clip(-m[..., 0, 2], -1.0, 1.0))
    roll = np.arctan2(m[..., 1, 2], m[..., 2, 2])
    yaw = np.arctan2(m[..., 0, 1], m[..., 0, 0])
    return np.stack([roll, pitch, yaw], axis=-1)
