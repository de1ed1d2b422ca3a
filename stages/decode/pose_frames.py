"""Recorded poses -> the robot's base frame (REP-103: x forward, y left, z up).

Decode needs the base's planar pose (x, y, yaw) in a world frame whose z is
up. Real recordings give poses in one of three conventions
(``decode.pose_frame``):

* ``"base"``: the pose is the base's (or a sensor mounted like it, x forward
  and z up) in a z-up world frame: odometry, most localisers.
* ``"optical"``: a camera optical frame (REP-103's ``_optical``: z forward,
  x right, y down) posed in a world frame of the same convention, as visual
  SLAM systems and many data sets write them (the world is the first camera
  frame). Both frames are turned into base convention:
  ``T_wb = R_bo T_oo R_bo^T`` with ``R_bo`` the optical -> base axes.
* ``"extrinsic"``: the pose is a sensor's in a z-up world, and the sensor sits
  on the base at ``T_bs`` (the sensor's pose in the base frame, the transform
  ``/tf_static`` holds from the base frame to the sensor frame):
  ``T_wb = T_ws T_bs^-1``. ``T_bs`` is ``decode.extrinsic`` (4x4, row major),
  or read from the recording's ``/tf_static`` (:mod:`stages.decode.tf_static`).

Everything is vectorised over the poses of a recording.
"""

from __future__ import annotations

import numpy as np

# Columns are the optical axes written in base coordinates: optical x (right) = -y_base,
# optical y (down) = -z_base, optical z (forward) = x_base.
OPTICAL_TO_BASE = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])

RIGID_TOLERANCE = 1e-6


def rotations(q: np.ndarray) -> np.ndarray:
    """``[N, 3, 3]`` rotation matrices of quaternions ``[N, 4]`` (x, y, z, w), normalised; NaN where a
    quaternion is zero or not finite."""
    q = np.asarray(q, dtype=np.float64).reshape(-1, 4)
    norm = np.sqrt((q * q).sum(axis=1))
    bad = ~np.isfinite(norm) | (norm < 1e-6)
    q = q / np.where(bad, 1.0, norm)[:, None]
    x, y, z, w = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    r = np.empty((len(q), 3, 3))
    r[:, 0, 0] = 1 - 2 * (y * y + z * z)
    r[:, 0, 1] = 2 * (x * y - z * w)
    r[:, 0, 2] = 2 * (x * z + y * w)
    r[:, 1, 0] = 2 * (x * y + z * w)
    r[:, 1, 1] = 1 - 2 * (x * x + z * z)
    r[:, 1, 2] = 2 * (y * z - x * w)
    r[:, 2, 0] = 2 * (x * z - y * w)
    r[:, 2, 1] = 2 * (y * z + x * w)
    r[:, 2, 2] = 1 - 2 * (x * x + y * y)
    r[bad] = np.nan
    return r


def check_rigid(matrix: np.ndarray, what: str) -> str | None:
    """Why ``matrix`` is not a rigid 4x4 transform (None if it is one)."""
    m = np.asarray(matrix, dtype=np.float64)
    if m.shape != (4, 4):
        return f"{what} must be a 4x4 matrix (4 rows of 4 numbers), got shape {m.shape}"
    if not np.isfinite(m).all():
        return f"{what} has a non-finite entry"
    if not np.allclose(m[3], [0, 0, 0, 1], atol=RIGID_TOLERANCE):
        return f"{what}'s last row must be [0, 0, 0, 1], got {m[3].tolist()}"
    r = m[:3, :3]
    if not np.allclose(r @ r.T, np.eye(3), atol=1e-4) or np.linalg.det(r) < 0:
        return f"{what}'s upper-left 3x3 block is not a rotation (orthonormal, determinant +1)"
    return None


def to_base_frame(
    position: np.ndarray, quaternion: np.ndarray, pose_frame: str, extrinsic: np.ndarray | None = None
) -> np.ndarray:
    """``[N, 5]`` base poses (x, y, z, yaw, up) from recorded positions ``[N, 3]`` and quaternions ``[N, 4]``.

    ``up`` is the world z component of the base's z axis (the cosine of its tilt): 1 for a level robot,
    kept so :mod:`stages.decode.motion_check` can tell an upright base from a misread orientation.
    """
    p = np.asarray(position, dtype=np.float64).reshape(-1, 3)
    r = rotations(quaternion)
    if pose_frame == "base":
        r_wb, t_wb = r, p
    elif pose_frame == "optical":
        m = OPTICAL_TO_BASE
        r_wb = m @ r @ m.T
        t_wb = p @ m.T
    elif pose_frame == "extrinsic":
        if extrinsic is None:
            raise ValueError("pose_frame 'extrinsic' needs the sensor's transform in the base frame")
        r_bs, t_bs = extrinsic[:3, :3], extrinsic[:3, 3]
        r_wb = r @ r_bs.T
        t_wb = p - r_wb @ t_bs
    else:
        raise ValueError(f"unknown pose_frame {pose_frame!r}")
    out = np.empty((len(p), 5))
    out[:, :3] = t_wb
    out[:, 3] = np.arctan2(r_wb[:, 1, 0], r_wb[:, 0, 0])
    out[:, 4] = r_wb[:, 2, 2]
    return out
