"""NoMaD sample construction from a scene's frames.

A *sample* is (context frames, goal frame, future waypoints, distance label,
action mask), cut from one trajectory as NoMaD's ViNT_Dataset cuts it
(NoMaD's reference training code, ``vint_train/data/vint_dataset.py``):

* context: ``context_size + 1`` consecutive frames ending at the current one,
  oldest first (waypoint_spacing 1: consecutive 4 Hz frames);
* actions: the next ``len_traj_pred + 1`` positions, rotated into the current
  robot frame, ``(p - p0) @ R(yaw0)``, the first (zero) one dropped, divided by
  the scene's metric waypoint spacing -> (8, 2), one nominal step ~ 1.0;
* goal offset k uniform in ``min_dist_cat..min(max_dist_cat, frames left)``;
  k == 0 makes a *negative*: the goal is a random training frame of another
  trajectory of the scene, distance label ``max_dist_cat``, action mask 0;
* action_mask = ``min_action_distance < k < max_action_distance`` and not negative.

A current frame needs all 8 future frames in its trajectory, so no label is
ever an artificial stop. NoMaD's index does the same (``_build_index`` stops
``len_traj_pred * waypoint_spacing`` frames before a trajectory's end), so its
code that pads a short future with the last position never runs there.
(Trajectories of the demo are 44-83 frames long; this drops 8 of them per
trajectory.) Negative goals differ slightly: NoMaD draws them from any frame
of any trajectory, the current one included; here from another training
trajectory of the same scene.

Goal offsets are redrawn every epoch, as NoMaD's ``__getitem__`` does, from a
generator seeded by (run seed, stage, epoch), so an epoch's samples are a
pure function of its seed: a resumed run sees the same samples. A drawn
sample is a :data:`training.sample_records.SAMPLE_DTYPE` record: frame
*references* (rows of the scene's frame table), never pixels, which is what
replay memories store.

The waypoint spacing of a scene is the median step length over its
trajectories (robust to the slow frames at the start and end of a leg) unless
the run config gives one per scene.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from policies.nomad.config import NomadConfig
from training.sample_records import SAMPLE_DTYPE

@dataclass
class SceneFrames:
    """One scene's frames as arrays (rows sorted by recording, trajectory, frame)."""

    name: str
    index: int  # position in the run's scene order
    images: np.ndarray  # (N, 3, H, W) uint8, resized to the policy's image size
    traj: np.ndarray  # (N,) int32, unique per (recording, trajectory) within the scene
    frame: np.ndarray  # (N,) int32, 0-based within the trajectory
    xy: np.ndarray  # (N, 2) float64, world frame, metres
    yaw: np.ndarray  # (N,) float64, radians
    train: np.ndarray  # (N,) bool, split == "train"
    recording: np.ndarray  # (N,) object: the recording column (content-digest prefix)
    spacing: float  # metres per waypoint step used to normalise actions
    # filled by build_anchors
    anchors: dict[str, AnchorSet] | None = None

    @property
    def num_frames(self) -> int:
        return int(self.traj.shape[0])


@dataclass
class AnchorSet:
    """The current frames of one split that can start a sample, and their labels."""

    rows: np.ndarray  # (A,) int32 row of the current frame
    context: np.ndarray  # (A, K) int32 rows of the context frames, oldest first
    actions: np.ndarray  # (A, T, 2) float32 future waypoints in spacing units
    max_offset: np.ndarray  # (A,) int32 largest goal offset inside the trajectory (<= max_dist_cat)

    def __len__(self) -> int:
        return int(self.rows.shape[0])


def median_step_length(xy: np.ndarray, traj: np.ndarray) -> float:
    """Median distance between consecutive frames of the same trajectory (metres)."""
    same = traj[1:] == traj[:-1]
    steps = np.linalg.norm(np.diff(xy, axis=0), axis=1)[same]
    if steps.size == 0:
        raise ValueError("no trajectory has two frames: cannot measure the waypoint spacing")
    return float(np.median(steps))


def future_waypoints(xy: np.ndarray, yaw: np.ndarray, row: int, horizon: int, spacing: float) -> np.ndarray:
    """Waypoints row+1..row+horizon in the frame of ``row``, divided by ``spacing``: (horizon, 2)."""
    p0 = xy[row]
    c, s = np.cos(yaw[row]), np.sin(yaw[row])
    rot = np.array([[c, -s], [s, c]])
    local = (xy[row + 1 : row + 1 + horizon] - p0) @ rot
    return (local / spacing).astype(np.float32)


def build_anchors(scene: SceneFrames, cfg: NomadConfig) -> dict[str, AnchorSet]:
    """Anchors of the train and test splits; a trajectory's frames all share its split."""
    k, horizon = cfg.context_size, cfg.len_traj_pred
    n = scene.num_frames
    # trajectory bounds for every row: rows are contiguous per trajectory
    starts = np.zeros(n, dtype=np.int64)
    ends = np.zeros(n, dtype=np.int64)  # index of the trajectory's last row
    boundaries = np.flatnonzero(np.diff(scene.traj) != 0) + 1
    seg_starts = np.concatenate([[0], boundaries])
    seg_ends = np.concatenate([boundaries, [n]]) - 1
    for a, b in zip(seg_starts, seg_ends):
        starts[a : b + 1] = a
        ends[a : b + 1] = b
    rows = np.arange(n)
    ok = (rows - starts >= k) & (ends - rows >= horizon)
    out = {}
    for split, flag in (("train", True), ("test", False)):
        sel = np.flatnonzero(ok & (scene.train == flag)).astype(np.int32)
        context = sel[:, None] + np.arange(-k, 1, dtype=np.int32)[None, :]
        actions = np.stack([future_waypoints(scene.xy, scene.yaw, int(r), horizon, scene.spacing) for r in sel]) if len(sel) else np.zeros((0, horizon, 2), np.float32)
        max_off = np.minimum(ends[sel] - sel, cfg.max_dist_cat).astype(np.int32)
        out[split] = AnchorSet(sel, context.astype(np.int32), actions, max_off)
    scene.anchors = out
    return out


def _split_lengths(scene: SceneFrames, train: bool) -> list[int]:
    """Frame counts of the scene's trajectories in one split."""
    ids = scene.traj[scene.train == train]
    return np.unique(ids, return_counts=True)[1].tolist() if len(ids) else []


def _cause(scene: SceneFrames, cfg: NomadConfig, split: str, need: int) -> str:
    return short_trajectories_cause(_split_lengths(scene, split == "train"), len(_split_lengths(scene, split != "train")), split, need)


def short_trajectories_cause(lengths: list[int], others: int, split: str, need: int) -> str:
    """Why trajectories of these ``lengths`` (frames; ``others`` in the other split) hold no sample of ``need`` frames."""
    if not lengths:
        return (
            f"no trajectory is in the {split} split (all {others} are in the other one); cut long trajectories into "
            f"segments (decode.segment_frames, decode.min_segment_frames) or add recordings"
        )
    return (
        f"all {len(lengths)} {split} trajectories are shorter than the {need} frames a sample needs "
        f"(longest {max(lengths)}); if decode cut them into segments, raise decode.segment_frames / "
        "decode.min_segment_frames (or set segment_frames = \"off\"); raise decode.rate_hz; a gap between frames longer "
        "than decode.max_frame_gap_s cuts a trajectory too (the decode entries count trajectories); or add recordings"
    )


def train_sample_frames(cfg: NomadConfig) -> int:
    """The frames one training sample spans: its context, the current frame and the predicted waypoints."""
    return cfg.context_size + cfg.len_traj_pred + 1


def no_train_cause(scene: SceneFrames, cfg: NomadConfig) -> str:
    """Why a scene has no train anchor, in words that point at the setting."""
    return _cause(scene, cfg, "train", train_sample_frames(cfg))


def no_test_cause(scene: SceneFrames, cfg: NomadConfig) -> str:
    """Why a scene has no test case: an anchor needs its context before it, and after it both the
    prediction horizon and a goal more than min_action_distance frames on."""
    return _cause(scene, cfg, "test", cfg.context_size + 1 + max(cfg.len_traj_pred, cfg.min_action_distance + 1))


def draw_train_samples(scene: SceneFrames, cfg: NomadConfig, rng: np.random.Generator) -> np.ndarray:
    """One epoch of training samples of ``scene``: one per train anchor, fresh goal offsets."""
    assert scene.anchors is not None, "build_anchors first"
    anchors = scene.anchors["train"]
    a = len(anchors)
    out = np.zeros(a, dtype=SAMPLE_DTYPE)
    if a == 0:
        return out
    offsets = rng.integers(cfg.min_dist_cat, anchors.max_offset + 1)  # inclusive upper bound, per anchor
    negative = offsets == 0
    goal = anchors.rows + offsets
    if negative.any():
        goal[negative] = _negative_goals(scene, anchors.rows[negative], rng)
    distance = np.where(negative, cfg.max_dist_cat, offsets)
    out["scene"] = scene.index
    out["anchor"] = np.arange(a)
    out["goal"] = goal
    out["distance"] = distance
    out["negative"] = negative
    out["action_mask"] = (distance > cfg.min_action_distance) & (distance < cfg.max_action_distance) & ~negative
    return out


def _negative_goals(scene: SceneFrames, rows: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A random training frame from another trajectory than each row's (any frame if there is none)."""
    train_rows = np.flatnonzero(scene.train)
    pool = train_rows if len(train_rows) else np.arange(scene.num_frames)
    goals = pool[rng.integers(0, len(pool), size=len(rows))]
    for i, r in enumerate(rows):  # redraw the rare same-trajectory picks (bounded: give up after 16)
        for _ in range(16):
            if scene.traj[goals[i]] != scene.traj[r]:
                break
            goals[i] = pool[rng.integers(0, len(pool))]
    return goals


def draw_test_cases(scene: SceneFrames, cfg: NomadConfig, n_cases: int, seed: int) -> np.ndarray:
    """A fixed, seeded subset of goal-conditioned test cases of ``scene``.

    The goal is a later frame of the same test trajectory, at an offset drawn
    uniformly from the range whose actions training supervises
    (``min_action_distance < k < max_action_distance``, capped by the frames
    left). The seed combines ``seed`` and the scene *name*, so every method,
    run seed and stage evaluates a scene on the same cases.
    """
    assert scene.anchors is not None, "build_anchors first"
    anchors = scene.anchors["test"]
    lo = cfg.min_action_distance + 1
    hi = np.minimum(anchors.max_offset, cfg.max_action_distance - 1)
    eligible = np.flatnonzero(hi >= lo)
    rng = np.random.default_rng([seed, *scene.name.encode()])
    pick = np.sort(rng.permutation(eligible)[: min(n_cases, len(eligible))])
    out = np.zeros(len(pick), dtype=SAMPLE_DTYPE)
    if len(pick) == 0:
        return out
    offsets = rng.integers(lo, hi[pick] + 1)
    out["scene"] = scene.index
    out["anchor"] = pick
    out["goal"] = anchors.rows[pick] + offsets
    out["distance"] = offsets
    out["negative"] = False
    out["action_mask"] = True
    return out


#: per-trajectory step lengths this far apart (90th over 10th percentile) read as several robots or data sets in one scene
MIXED_SPACING_RATIO = 2.0


def mixed_spacing_warning(name: str, xy: np.ndarray, traj: np.ndarray, spacing: float) -> str | None:
    """A warning when the scene's trajectories move at very different distances per frame; else None.

    Why: one waypoint spacing scales every trajectory's labels, so trajectories recorded at 0.12 m and
    0.38 m a frame (two of NoMaD's data sets) get labels a factor 3 apart in length, and the success
    tolerance in metres with them. NoMaD fixes one spacing per data set, which a scene that mixes data
    sets cannot have. Only moving steps count (a robot standing still is not another spacing), and only
    trajectories with at least 5 of them.
    """
    # rows are contiguous per trajectory (build_anchors relies on it too): one pass over the steps, cut at
    # the boundaries, instead of a search of every row per trajectory (hours of recordings hold thousands)
    steps = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    bounds = np.concatenate([[0], np.flatnonzero(np.diff(traj) != 0) + 1, [len(traj)]])
    medians = []
    for a, b in zip(bounds[:-1].tolist(), bounds[1:].tolist()):
        seg = steps[a : b - 1]  # the steps between this trajectory's own frames
        moving = seg[seg > 1e-3]
        if moving.size >= 5:
            medians.append(float(np.median(moving)))
    if len(medians) < 2:
        return None
    lo, hi = (float(v) for v in np.percentile(medians, [10, 90]))
    if lo <= 0 or hi / lo <= MIXED_SPACING_RATIO:
        return None
    return (
        f"WARNING scene {name}: its trajectories move {lo:.3f}-{hi:.3f} m a frame (10th-90th percentile of their "
        f"median steps, {len(medians)} trajectories), as if recorded by several robots or data sets, but one waypoint "
        f"spacing ({spacing:.3f} m) scales all their labels: give each robot or data set its own scene (NoMaD fixes "
        "one spacing per data set), each with train.waypoint_spacing={SCENE=metres} where known"
    )


def resolve_spacing(name: str, xy: np.ndarray, traj: np.ndarray, overrides: Mapping[str, float]) -> float:
    """The scene's waypoint spacing: the configured value, else the median step length."""
    if name in overrides:
        return float(overrides[name])
    return median_step_length(xy, traj)
