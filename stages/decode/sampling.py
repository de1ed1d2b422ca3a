"""From image and pose timestamps to a frame plan: which images to decode,
with which pose, in which trajectory and split. Pure numpy; no pixels.

Steps (each counts what it drops in the report):

1. Clean: drop poses with a non-finite x, y or yaw (``nan_poses_dropped``),
   drop stamps without a usable timestamp (``invalid_timestamps_dropped``),
   sort by time what arrived out of order (``out_of_order_sorted``) and
   keep the first of equal timestamps (``duplicate_timestamps_dropped``).
2. Rate sampling (``rate_hz``): ticks every ``1/rate_hz`` from the first
   image; each tick takes the image nearest to it if that image is within
   half a period (an image is taken at most once). This keeps the kept
   frames on a regular grid, where NoMaD's "latest image every 1/rate s"
   drifts to a lower rate.
3. Pose pairing (poses already in the base frame,
   :mod:`stages.decode.pose_frames`): the nearest pose in time, or
   (``interpolate``; ``auto`` picks it for sparse poses) linear in x, y and
   shortest-arc in yaw between the poses either side, both within
   ``max_pose_gap_s``; images with no pose that close are dropped
   (``images_without_pose``).
4. Trajectories: cut where consecutive frames are further apart than the
   frame gap, at reader segment boundaries (processed folders) and, with
   motion splitting, where the forward progress ``dx cos(yaw) + dy
   sin(yaw)`` of a step is below ``max(stop_speed_mps * dt, 1e-5 m)``
   (NoMaD's backwards test, which also catches stops). Frames left alone
   between stop/backwards steps are dropped (``stationary_frames_dropped``),
   trajectories shorter than ``min_trajectory_frames`` too
   (``short_trajectory_frames_dropped``).
4b. Segments: recordings with fewer trajectories than a split block have
   their long ones cut (:func:`segment_trajectories`,
   ``trajectory_segments_added``), so both splits can exist.
5. Split: :func:`stages.decode.split.assign_splits`.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from dataclasses import dataclass

from pipeline.stage import StageReport
from stages.decode.messages import wrap_angle
from stages.decode.split import assign_splits, frames_digest, ratio_fraction

if TYPE_CHECKING:
    import numpy as np

FORWARD_EPS_M = 1e-5  # NoMaD's threshold for "moved backwards"


@dataclass
class Poses:
    t_ns: np.ndarray  # int64, sorted, unique
    x: np.ndarray
    y: np.ndarray
    yaw: np.ndarray
    z: np.ndarray | None = None  # height, kept for the plausibility check (stages.decode.motion_check)
    up: np.ndarray | None = None  # cosine of the base's tilt, for the same check

    def __len__(self) -> int:
        return len(self.t_ns)


@dataclass
class Images:
    key: np.ndarray  # int64
    t_ns: np.ndarray  # int64, sorted, unique
    segment: np.ndarray  # int64
    pose: np.ndarray | None = None  # float64 [N, 3] (x, y, yaw) for already-sampled formats

    def __len__(self) -> int:
        return len(self.t_ns)

    def take(self, idx: np.ndarray) -> Images:
        return Images(
            self.key[idx], self.t_ns[idx], self.segment[idx], None if self.pose is None else self.pose[idx]
        )


@dataclass
class FramePlan:
    """Frames to decode, in output order, with planned trajectory ids and splits."""

    key: np.ndarray
    t_ns: np.ndarray
    x: np.ndarray
    y: np.ndarray
    yaw: np.ndarray
    trajectory: np.ndarray  # planned trajectory index, 0..n-1, non-decreasing
    train: np.ndarray  # bool per planned trajectory

    def __len__(self) -> int:
        return len(self.key)

    @property
    def n_trajectories(self) -> int:
        return len(self.train)


# ---------------------------------------------------------------------------
# 1. cleaning


def _order_and_dedupe(t: np.ndarray, report: StageReport, what: str) -> np.ndarray:
    """Indices that sort ``t`` (stable) with duplicate timestamps removed, counting both."""
    import numpy as np

    if len(t) == 0:
        return np.zeros(0, dtype=np.int64)
    running_max = np.maximum.accumulate(t)
    late = int(np.count_nonzero(t[1:] < running_max[:-1]))
    order = np.argsort(t, kind="stable")
    if late:
        report.count("out_of_order_sorted", late)
        report.warn(f"{late} {what} arrived out of time order; decode sorted them by timestamp")
    ts = t[order]
    keep = np.ones(len(ts), dtype=bool)
    keep[1:] = ts[1:] != ts[:-1]
    dups = int(len(ts) - np.count_nonzero(keep))
    if dups:
        report.count("duplicate_timestamps_dropped", dups)
        report.warn(f"{dups} {what} repeat an earlier timestamp; the first of each was kept")
    return order[keep]


#: a topic whose timestamps go back further than this (in read order) had its clock reset, not a late message
CLOCK_JUMP_NS = 1_000_000_000


def clock_jump(t_ns: np.ndarray) -> tuple[int, int] | None:
    """(read index, ns) of the largest step back in time of one topic's stamps in read order, if beyond
    :data:`CLOCK_JUMP_NS`; stamps below 0 (no time) are ignored.

    Late messages are sorted into place, but after a clock reset (a restarted simulation, a bag replayed
    in a loop with sim time, a clock set back) two stretches of the recording share the same times and
    sorting interleaves them: images would get poses from the other stretch.
    """
    import numpy as np

    idx = np.flatnonzero(np.asarray(t_ns) >= 0)
    if len(idx) < 2:
        return None
    t = np.asarray(t_ns, dtype=np.int64)[idx]
    back = np.maximum.accumulate(t)[:-1] - t[1:]
    k = int(np.argmax(back))
    if back[k] <= CLOCK_JUMP_NS:
        return None
    return int(idx[k + 1]), int(back[k])


def clean_poses(
    t_ns: object,
    x: object,
    y: object,
    yaw: object,
    report: StageReport,
    what: str = "poses",
    z: object | None = None,
    up: object | None = None,
) -> Poses:
    import numpy as np

    t_arr, valid_t = _times(t_ns)
    xa, ya, yawa = (np.asarray(v, dtype=np.float64) for v in (x, y, yaw))
    finite = np.isfinite(xa) & np.isfinite(ya) & np.isfinite(yawa)
    bad_t = int(np.count_nonzero(~valid_t))
    if bad_t:
        report.count("invalid_timestamps_dropped", bad_t)
        report.warn(f"{bad_t} {what} have no usable timestamp and were dropped")
    nan = int(np.count_nonzero(valid_t & ~finite))
    if nan:
        report.count("nan_poses_dropped", nan)
        report.warn(
            f"{nan} {what} have a NaN/inf position or an orientation that is not a rotation (a NaN or zero "
            f"quaternion) and were dropped"
        )
    ok = np.flatnonzero(valid_t & finite)
    idx = ok[_order_and_dedupe(t_arr[ok], report, what)]
    za = None if z is None else np.asarray(z, dtype=np.float64)[idx]
    upa = None if up is None else np.asarray(up, dtype=np.float64)[idx]
    return Poses(t_arr[idx], xa[idx], ya[idx], yawa[idx], za, upa)


def clean_images(
    key: object,
    t_ns: object,
    segment: object,
    pose: object | None,
    report: StageReport,
    what: str = "images",
) -> Images:
    import numpy as np

    t_arr, valid_t = _times(t_ns)
    bad_t = int(np.count_nonzero(~valid_t))
    if bad_t:
        report.count("invalid_timestamps_dropped", bad_t)
        report.warn(f"{bad_t} {what} have no usable timestamp and were dropped")
    ok = valid_t
    pose_arr = None
    if pose is not None:
        pose_arr = np.asarray(pose, dtype=np.float64).reshape(-1, 3)
        finite = np.isfinite(pose_arr).all(axis=1)
        nan = int(np.count_nonzero(valid_t & ~finite))
        if nan:
            report.count("nan_poses_dropped", nan)
            report.warn(f"{nan} frames have a NaN/inf position or yaw and were dropped")
        ok = ok & finite
    okidx = np.flatnonzero(ok)
    idx = okidx[_order_and_dedupe(t_arr[okidx], report, what)]
    return Images(
        np.asarray(key, dtype=np.int64)[idx],
        t_arr[idx],
        np.asarray(segment, dtype=np.int64)[idx],
        None if pose_arr is None else pose_arr[idx],
    )


def _times(t_ns: object) -> tuple[np.ndarray, np.ndarray]:
    """int64 times and a validity mask; None or negative entries (the readers' "no time") are invalid."""
    import numpy as np

    if isinstance(t_ns, np.ndarray):
        t_arr = t_ns.astype(np.int64, copy=False)
    else:
        t_arr = np.array([-1 if t is None else t for t in t_ns], dtype=np.int64)  # type: ignore[union-attr]
    valid = t_arr >= 0
    return np.where(valid, t_arr, 0), valid


# ---------------------------------------------------------------------------
# 2. rate sampling


def sample_at_rate(t_ns: np.ndarray, period_ns: int) -> np.ndarray:
    """Indices (sorted, unique) of the images nearest to ticks ``t0 + k*period``.

    Each image belongs to its nearest tick; each tick keeps its nearest image
    (the earlier one on a tie). Ticks with no image within half a period keep
    nothing. Works on the images, never on a tick array, so a bogus far-future
    timestamp costs nothing.
    """
    import numpy as np

    n = len(t_ns)
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    rel = t_ns - t_ns[0]
    tick = (rel + period_ns // 2) // period_ns
    dist = np.abs(rel - tick * period_ns)
    order = np.lexsort((np.arange(n), dist, tick))
    first = np.ones(n, dtype=bool)
    first[1:] = tick[order][1:] != tick[order][:-1]
    return np.sort(order[first])


def sample_images(images: Images, rate_hz: float | None) -> Images:
    """Rate-sample each reader segment on its own grid."""
    import numpy as np

    if rate_hz is None or len(images) == 0:
        return images
    period = int(round(1e9 / rate_hz))
    order = np.lexsort((images.t_ns, images.segment))  # by segment, then time
    seg = images.segment[order]
    starts = np.flatnonzero(np.r_[True, seg[1:] != seg[:-1]])
    ends = np.r_[starts[1:], len(order)]
    parts = [order[s:e][sample_at_rate(images.t_ns[order[s:e]], period)] for s, e in zip(starts, ends)]
    return images.take(np.sort(np.concatenate(parts)))


# ---------------------------------------------------------------------------
# 3. pose pairing


def pair_poses(t_ns: np.ndarray, poses: Poses, mode: str, max_gap_ns: int) -> tuple[np.ndarray, np.ndarray]:
    """Poses ``[N, 3]`` for image times and a mask of images that got one."""
    import numpy as np

    n, m = len(t_ns), len(poses)
    out = np.full((n, 3), np.nan)
    if n == 0 or m == 0:
        return out, np.zeros(n, dtype=bool)
    right = np.searchsorted(poses.t_ns, t_ns, side="left")
    r = right.clip(0, m - 1)
    lft = (right - 1).clip(0, m - 1)
    d_r = np.abs(poses.t_ns[r] - t_ns)
    d_l = np.abs(t_ns - poses.t_ns[lft])
    nearest = np.where(d_l <= d_r, lft, r)
    d_near = np.minimum(d_l, d_r)
    ok = d_near <= max_gap_ns
    out[:, 0] = poses.x[nearest]
    out[:, 1] = poses.y[nearest]
    out[:, 2] = poses.yaw[nearest]
    if mode == "interpolate":
        inside = (right > 0) & (right < m) & (d_l <= max_gap_ns) & (d_r <= max_gap_ns)
        lo, hi = lft[inside], r[inside]
        span = (poses.t_ns[hi] - poses.t_ns[lo]).astype(np.float64)
        w = np.where(span > 0, (t_ns[inside] - poses.t_ns[lo]) / np.where(span > 0, span, 1.0), 0.0)
        out[inside, 0] = poses.x[lo] + w * (poses.x[hi] - poses.x[lo])
        out[inside, 1] = poses.y[lo] + w * (poses.y[hi] - poses.y[lo])
        dyaw = wrap_angle(poses.yaw[hi] - poses.yaw[lo])
        out[inside, 2] = wrap_angle(poses.yaw[lo] + w * dyaw)
        ok = ok | inside
    return out, ok


def nearest_gap_ns(t_ns: np.ndarray, pose_t: np.ndarray) -> np.ndarray:
    """Time from each image to its nearest pose (``pose_t`` sorted, not empty)."""
    import numpy as np

    if len(pose_t) == 1:
        return np.abs(t_ns - pose_t[0])
    right = np.searchsorted(pose_t, t_ns).clip(1, len(pose_t) - 1)
    return np.minimum(np.abs(t_ns - pose_t[right - 1]), np.abs(pose_t[right] - t_ns))


# ---------------------------------------------------------------------------
# 4. trajectories


#: steps on each side of a step that set the local pace a pose jump is judged against
JUMP_NEIGHBOURS = 4


def pose_jumps(x: np.ndarray, y: np.ndarray, min_m: float, factor: float) -> np.ndarray:
    """Per step between consecutive frames: longer than ``min_m`` and than ``factor`` times the median of the
    :data:`JUMP_NEIGHBOURS` steps on either side (the step itself left out).

    The local median, not the recording's: a robot that drives slowly and then fast has long steps that
    are motion; a jump is one step far longer than the steps just before and after it.
    """
    import numpy as np

    step = np.hypot(np.diff(x), np.diff(y))
    if len(step) < 2:
        return np.zeros(len(step), dtype=bool)
    k = JUMP_NEIGHBOURS
    padded = np.concatenate([np.full(k, np.nan), step, np.full(k, np.nan)])
    around = np.delete(np.lib.stride_tricks.sliding_window_view(padded, 2 * k + 1), k, axis=1)
    local = np.nanmedian(around, axis=1)  # never all NaN: every step has a neighbour
    return (step > min_m) & (step > factor * local)


def cut_trajectories(
    t_ns: np.ndarray,
    x: np.ndarray,
    y: np.ndarray,
    yaw: np.ndarray,
    segment: np.ndarray,
    *,
    motion: bool,
    stop_speed_mps: float,
    max_gap_ns: int,
    min_frames: int,
    report: StageReport,
    jump_m: float = float("inf"),
    jump_factor: float = 5.0,
) -> np.ndarray:
    """Trajectory id per frame (0-based, in time order), -1 for dropped frames."""
    import numpy as np

    n = len(t_ns)
    traj = np.full(n, -1, dtype=np.int64)
    if n == 0:
        return traj
    cut = np.zeros(n, dtype=bool)  # cut[i]: frames i-1 and i are not in one trajectory
    stop = np.zeros(n, dtype=bool)  # the cut is a stop/backwards step
    cut[0] = True
    if n > 1:
        dt = np.diff(t_ns)
        cut[1:] = (segment[1:] != segment[:-1]) | (dt > max_gap_ns)
        jumps = pose_jumps(x, y, jump_m, jump_factor) & ~cut[1:]
        if jumps.any():
            where = np.flatnonzero(jumps)
            longest = float(np.hypot(np.diff(x), np.diff(y))[where].max())
            report.count("pose_jumps", len(where))
            report.warn(
                f"{len(where)} pose jumps (a step longer than {jump_m:g} m and {jump_factor:g}x the steps around it, "
                f"up to {longest:.2f} m) cut their trajectories: a localiser that jumped or odometry that was reset "
                f"(decode.pose_jump_m / pose_jump_factor)"
            )
            cut[1:] |= jumps
        if motion:
            dx, dy = np.diff(x), np.diff(y)
            forward = dx * np.cos(yaw[:-1]) + dy * np.sin(yaw[:-1])
            threshold = np.maximum(stop_speed_mps * dt / 1e9, FORWARD_EPS_M)
            stop[1:] = (forward < threshold) & ~cut[1:]
            cut[1:] |= stop[1:]
    starts = np.flatnonzero(cut)
    ends = np.append(starts[1:], n)
    stationary = short = 0
    next_id = 0
    for s, e in zip(starts.tolist(), ends.tolist()):  # Python ints: the counts end up in JSON
        length = e - s
        if length == 1 and (stop[s] or (e < n and stop[e])):
            stationary += 1
            continue
        if length < min_frames:
            short += length
            continue
        traj[s:e] = next_id
        next_id += 1
    if stationary:
        report.count("stationary_frames_dropped", stationary)
    if short:
        report.count("short_trajectory_frames_dropped", short)
    return traj


# ---------------------------------------------------------------------------
# 4b. segments


def segment_trajectories(
    traj: np.ndarray, segment_frames: int | str, min_segment_frames: int, block: int, report: StageReport
) -> np.ndarray:
    """Trajectory ids after cutting long trajectories into segments (dropped frames stay -1).

    The split assigns whole trajectories, so a recording with one long
    trajectory would go wholly to train or to test. With ``segment_frames``
    every trajectory is cut into pieces of that many frames (the last piece
    takes the remainder). With ``"auto"``, recordings with fewer trajectories than one split ``block`` have their
    long trajectories cut into about ``block`` pieces overall, none shorter
    than ``min_segment_frames``. Segments keep time order, so ids stay
    non-decreasing.
    """
    import numpy as np

    kept = traj[traj >= 0]
    if len(kept) == 0 or segment_frames == "off":
        return traj
    lengths = np.bincount(kept)
    fixed = isinstance(segment_frames, int)
    if not fixed:
        if len(lengths) >= block:
            return traj
        size = max(min_segment_frames, int(lengths.sum()) // block)
    else:
        size = int(segment_frames)
    pieces = [max(1, n // size) if fixed or n >= 2 * size else 1 for n in lengths.tolist()]
    if sum(pieces) == len(lengths):
        return traj
    out = np.full(len(traj), -1, dtype=np.int64)
    next_id = 0
    start = 0
    order = np.flatnonzero(traj >= 0)
    for n, k in zip(lengths.tolist(), pieces):
        idx = order[start : start + n]
        start += n
        cuts = [round(i * n / k) for i in range(k + 1)]
        for a, b in zip(cuts[:-1], cuts[1:]):
            out[idx[a:b]] = next_id
            next_id += 1
    report.count("trajectory_segments_added", next_id - len(lengths))
    report.info["segment_frames"] = size
    return out


# ---------------------------------------------------------------------------
# all together


def plan_frames(
    images: Images,
    poses: Poses | None,
    *,
    rate_hz: float | None,
    pose_pairing: str,
    max_pose_gap_s: float,
    yaw_offset: float,
    motion_split: bool,
    stop_speed_mps: float,
    max_frame_gap_s: float | None,
    min_trajectory_frames: int,
    split_train_ratio: float,
    split_seed: int,
    report: StageReport,
    segment_frames: int | str = "auto",
    min_segment_frames: int = 32,
    pose_jump_m: float = float("inf"),
    pose_jump_factor: float = 5.0,
) -> FramePlan:
    import numpy as np

    sampled = sample_images(images, rate_hz)
    report.count("frames_sampled", len(sampled))
    uneven = uneven_rate_warning(images.t_ns, rate_hz)
    if uneven:
        report.count("uneven_sampling", 1)
        report.warn(uneven)
    if sampled.pose is not None:
        pose_xyz = sampled.pose
        has = np.ones(len(sampled), dtype=bool)
    else:
        assert poses is not None
        pose_xyz, has = pair_poses(sampled.t_ns, poses, pose_pairing, int(round(max_pose_gap_s * 1e9)))
        if has.any():  # how far in time the nearest pose is: the error nearest pairing would make, times speed
            gap_ms = nearest_gap_ns(sampled.t_ns[has], poses.t_ns) / 1e6
            report.info["nearest_pose_gap_ms"] = {"median": round(float(np.median(gap_ms)), 3), "max": round(float(gap_ms.max()), 3)}
        missing = int(np.count_nonzero(~has))
        if missing:
            report.count("images_without_pose", missing)
    kept = sampled.take(np.flatnonzero(has))
    pose_xyz = pose_xyz[has]
    yaw = wrap_angle(pose_xyz[:, 2] + yaw_offset) if len(kept) else pose_xyz[:, 2]
    # the gap is judged on the sampled images: frames dropped for want of a pose then cut the trajectory
    # (as a corrupt image does) instead of setting a slower median that would join across them
    gap_ns = _frame_gap_ns(sampled.t_ns, rate_hz, max_frame_gap_s)
    traj = cut_trajectories(
        kept.t_ns,
        pose_xyz[:, 0],
        pose_xyz[:, 1],
        yaw,
        kept.segment,
        motion=motion_split,
        stop_speed_mps=stop_speed_mps,
        max_gap_ns=gap_ns,
        min_frames=min_trajectory_frames,
        report=report,
        jump_m=pose_jump_m,
        jump_factor=pose_jump_factor,
    )
    traj = segment_trajectories(traj, segment_frames, min_segment_frames, ratio_fraction(split_train_ratio).denominator, report)
    sel = np.flatnonzero(traj >= 0)
    n_traj = int(traj.max()) + 1 if len(sel) else 0
    split_key = frames_digest(kept.t_ns[sel], traj[sel], pose_xyz[sel, 0], pose_xyz[sel, 1])
    report.info["split_key"] = split_key
    return FramePlan(
        key=kept.key[sel],
        t_ns=kept.t_ns[sel],
        x=pose_xyz[sel, 0],
        y=pose_xyz[sel, 1],
        yaw=np.asarray(yaw)[sel],
        trajectory=traj[sel],
        train=assign_splits(n_traj, split_train_ratio, split_seed, split_key),
    )


#: how far (a fraction of the period) the kept frames' spacing may stray before decode warns about it
UNEVEN_STEP_TOLERANCE = 0.1


def uneven_rate_warning(t_ns: np.ndarray, rate_hz: float | None) -> str | None:
    """A warning when the camera's rate is not a multiple of ``rate_hz`` (None otherwise).

    Each tick keeps its nearest image, so a 10 Hz camera sampled at 4 Hz keeps frames 0.2 and 0.3 s apart
    in turn: steps (and the waypoint labels and spacing made of them) are uneven, and with a 5 Hz camera
    every fourth gap (0.4 s) is longer than the default frame-gap limit (1.5 periods) and cuts the
    trajectory. A rate that divides the camera's keeps every step alike.
    """
    import numpy as np

    if rate_hz is None or len(t_ns) < 3:
        return None
    step = np.diff(np.asarray(t_ns, dtype=np.int64))
    step = step[step > 0]
    if not len(step):
        return None
    camera_hz = 1e9 / float(np.median(step))
    ratio = camera_hz / rate_hz
    if ratio < 1.0 or abs(ratio - round(ratio)) < 0.05:
        return None  # slower than rate_hz (every image kept), or a multiple: even steps
    lo, hi = int(np.floor(ratio)), int(np.ceil(ratio))
    period = 1.0 / rate_hz
    shortest, longest = lo / camera_hz, hi / camera_hz
    if max(period - shortest, longest - period) <= UNEVEN_STEP_TOLERANCE * period:
        return None  # a fast camera: the kept frames are within a few percent of the period (30 Hz at 4 Hz: 7 %)
    cuts = (
        ", and every gap of {:.3g} s is over the default max_frame_gap_s (1.5 periods) and cuts the trajectory".format(longest)
        if longest > 1.5 * period
        else ""
    )
    rates = " or ".join(f"{camera_hz / k:.4g}" for k in (lo, hi))
    return (
        f"decode: the camera runs at {camera_hz:.4g} Hz, which is not a multiple of rate_hz = {rate_hz:g}: the frames "
        f"kept are {shortest:.3g}-{longest:.3g} s apart instead of {period:.3g} s, so steps and waypoint labels are "
        f"uneven{cuts}; set decode.rate_hz to a divisor of the camera's rate ({rates})"
    )


def _frame_gap_ns(t_ns: np.ndarray, rate_hz: float | None, max_frame_gap_s: float | None) -> int:
    """Consecutive frames further apart than this are cut apart.

    Default: 1.5 times the larger of the sampling period and the median
    interval between sampled frames (images slower than ``rate_hz`` are not gaps).
    """
    import numpy as np

    if max_frame_gap_s is not None:
        return int(round(max_frame_gap_s * 1e9))
    period = 1e9 / rate_hz if rate_hz is not None else 0.0
    median = float(np.median(np.diff(t_ns))) if len(t_ns) >= 2 else 0.0
    base = max(period, median)
    return int(1.5 * base) if base > 0 else 2**62
