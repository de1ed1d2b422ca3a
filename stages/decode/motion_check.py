"""Is the decoded motion plausible for a ground robot in the base frame?

Poses read in the wrong convention do not fail: they yield numbers. A camera
optical frame read as a base frame moves along "z" (up) while x and y barely
change; a sensor mounted sideways moves perpendicular to its "heading". Either
way the motion split then calls every step stopped or backwards and nothing
is kept, or worse, wrong actions are learned. This check looks at the whole
path once, before any frame is dropped, and names the setting to change.

A path faster than :data:`MAX_SPEED_MPS` is in the wrong unit (centimetres
or millimetres read as metres give actions 100x or 1000x too long).

Steps are taken between poses about :data:`STEP_S` apart, so sensor noise at
a high pose rate does not count as motion.

The orientation is checked too: a ground robot's base stands upright. A
quaternion written in (w, x, y, z) order into the message's (x, y, z, w)
fields reads as a base rolled over (and with a yaw of 0 whatever the
heading), which the path alone shows only when the robot heads far from 0.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from dataclasses import dataclass

from stages.decode.sampling import sample_at_rate

if TYPE_CHECKING:
    import numpy as np

STEP_S = 0.25
MIN_PATH_M = 1.0  # below this, too little motion to judge
VERTICAL_RATIO = 1.0  # a ground robot's path is never more vertical than horizontal
SIDEWAYS_FRACTION = 0.5  # more than this share of moving steps off the heading is implausible
HEADING_COS = 0.5  # a step more than 60 degrees off the heading counts as sideways/backwards
TILTED_COS = 0.5  # a base more than 60 degrees from upright is tilted (no ground robot drives so)
TILTED_FRACTION = 0.5  # more than this share of tilted poses is implausible
# faster than a car on a motorway as the median while moving: positions in cm or mm, not metres
MAX_SPEED_MPS = 40.0


@dataclass(frozen=True)
class MotionFinding:
    """What looks wrong, in words that name the setting to change."""

    message: str


def check_motion(
    t_ns: np.ndarray,
    x: np.ndarray,
    y: np.ndarray,
    yaw: np.ndarray,
    z: np.ndarray | None,
    stop_speed_mps: float,
    conventions_apply: bool,
    up: np.ndarray | None = None,
) -> MotionFinding | None:
    """None when the motion looks like a ground robot driving forwards, else what is wrong.

    ``conventions_apply``: the poses came from pose messages (so ``decode.pose_frame`` can fix them);
    already-sampled formats carry x, y, yaw only and are pointed at ``decode.yaw_offset``.
    ``up``: per pose, the cosine of the base's tilt from upright (None: not known).
    """
    import numpy as np

    if len(t_ns) < 3:
        return None
    idx = sample_at_rate(np.asarray(t_ns, dtype=np.int64), int(STEP_S * 1e9))
    if len(idx) < 3:
        idx = np.arange(len(t_ns))
    dx, dy = np.diff(x[idx]), np.diff(y[idx])
    dt = np.diff(np.asarray(t_ns, dtype=np.int64)[idx]) / 1e9
    horizontal = np.hypot(dx, dy)
    h_path = float(horizontal.sum())
    fix = (
        "set decode.pose_frame = \"optical\" if the poses are a camera optical frame (z forward, x right, y down), "
        "or \"extrinsic\" with decode.extrinsic (or the recording's /tf_static) for a sensor mounted otherwise"
        if conventions_apply
        else "the positions must be the base's in a z-up frame with yaw about z; fix the data or decode.yaw_offset"
    )
    silence = "; decode.motion_check = \"warn\" keeps the poses as they are"
    if z is not None:
        v_path = float(np.abs(np.diff(z[idx])).sum())
        if v_path >= MIN_PATH_M and v_path > VERTICAL_RATIO * h_path:
            return MotionFinding(
                f"the poses move {v_path:.2f} m along z (taken as up) but only {h_path:.2f} m horizontally; {fix}{silence}"
            )
    moving = horizontal > np.maximum(stop_speed_mps * dt, 1e-3)
    path = float(horizontal[moving].sum())
    if path < MIN_PATH_M or not moving.any():
        return _tilt(up, fix, silence)
    speed = float(np.median(horizontal[moving] / np.maximum(dt[moving], 1e-9)))
    if speed > MAX_SPEED_MPS:
        return MotionFinding(
            f"the poses move at a median {speed:.0f} m/s while moving, over a path of {path:.0f} m: no ground robot "
            f"drives faster than {MAX_SPEED_MPS:.0f} m/s, so the positions are not in metres (centimetres or "
            f"millimetres?); "
            f"REP-103 poses are in metres: convert them in the recording{silence}"
        )
    heading = np.asarray(yaw)[idx][:-1]
    along = (dx * np.cos(heading) + dy * np.sin(heading))[moving]
    off = along < HEADING_COS * horizontal[moving]
    share = float(np.count_nonzero(off)) / int(np.count_nonzero(moving))
    if share > SIDEWAYS_FRACTION:
        backwards = float(np.count_nonzero(along < 0)) / int(np.count_nonzero(moving))
        return MotionFinding(
            f"{100 * share:.0f} % of the moving steps go sideways or backwards relative to the heading "
            f"({100 * backwards:.0f} % backwards) over a path of {path:.2f} m: the pose's x axis is not the "
            f"robot's forward axis; {fix}{silence}"
        )
    return _tilt(up, fix, silence)


def _tilt(up: np.ndarray | None, fix: str, silence: str) -> MotionFinding | None:
    import numpy as np

    if up is None or len(up) < 3:
        return None
    tilted = float(np.count_nonzero(np.asarray(up) < TILTED_COS)) / len(up)
    if tilted <= TILTED_FRACTION:
        return None
    median = float(np.degrees(np.arccos(np.clip(np.median(up), -1.0, 1.0))))
    return MotionFinding(
        f"{100 * tilted:.0f} % of the poses have the base tilted more than 60 degrees from upright (median "
        f"{median:.0f} degrees): a ground robot's z axis points up. Quaternions written in (w, x, y, z) order "
        f"into the (x, y, z, w) fields read like this (fix the recorder); otherwise {fix}{silence}"
    )
