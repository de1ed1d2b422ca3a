"""``export --format lerobot``: a LeRobot dataset in the v3.0 layout, camera frames inside the Parquet.

::

    OUT/meta/info.json                          codebase_version "v3.0", fps, features, totals, path templates
    OUT/meta/tasks.parquet                      one task per scene ("navigate scene <id>"), index = task text
    OUT/meta/stats.json                         min / max / mean / std / count of state and action
    OUT/meta/episodes/chunk-000/file-000.parquet  one row per episode: length, tasks, row range, data file
    OUT/data/chunk-000/file-000.parquet         one row per frame

Episodes are the decode stage's trajectories (every recording's, in order);
``observation.state`` is the pose (x, y, yaw) in the recording's world frame;
``action`` holds the next ``waypoints`` poses relative to the current one, in
the robot's frame (dx, dy, dyaw per waypoint; past the episode's end the last
pose repeats, so the action says "stay"). Frames are an ``image`` feature:
the HF ``Image`` struct {bytes, path} with the JPEG bytes, declared
``"dtype": "image"`` in info.json (no videos).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from pipeline.current import SceneEntries
from exporting.frame_table import require_frames
from exporting.hf import with_image_struct
from pipeline.errors import StageError

CODEBASE_VERSION = "v3.0"
CHUNKS_SIZE = 1000
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
CAMERA_KEY = "observation.images.front"
#: the columns of a decode entry that the export reads
EXPORTED_FRAME_COLUMNS = ["scene", "recording", "trajectory", "frame", "timestamp_ns", "image", "width", "height", "x", "y", "yaw"]


def relative_waypoints(x: np.ndarray, y: np.ndarray, yaw: np.ndarray, k: int) -> np.ndarray:
    """(n, 3k): poses i+1..i+k of one episode in the frame of pose i (last pose repeated past the end)."""
    n = len(x)
    out = np.zeros((n, 3 * k), dtype=np.float32)
    idx = np.arange(n)
    cos, sin = np.cos(yaw), np.sin(yaw)
    for j in range(1, k + 1):
        nxt = np.minimum(idx + j, n - 1)
        dx, dy = x[nxt] - x, y[nxt] - y
        out[:, 3 * (j - 1)] = cos * dx + sin * dy
        out[:, 3 * (j - 1) + 1] = -sin * dx + cos * dy
        out[:, 3 * (j - 1) + 2] = np.arctan2(np.sin(yaw[nxt] - yaw), np.cos(yaw[nxt] - yaw))
    return out


def _fps(entries: SceneEntries, times_s: list[np.ndarray]) -> float | int:
    rate = (entries.built["decode"][0].manifest.get("settings") or {}).get("rate_hz")
    if rate is None:  # every image kept: the recording's own rate
        gaps = np.concatenate([np.diff(t) for t in times_s if len(t) > 1])
        rate = 1.0 / float(np.median(gaps)) if len(gaps) else 1.0
    return int(rate) if float(rate).is_integer() else float(rate)


def _fixed(values: np.ndarray) -> pa.Array:
    return pa.FixedSizeListArray.from_arrays(pa.array(values.reshape(-1).astype(np.float32)), values.shape[1])


def _stats(values: np.ndarray) -> dict[str, Any]:
    return {
        "min": values.min(axis=0).tolist(),
        "max": values.max(axis=0).tolist(),
        "mean": values.mean(axis=0).tolist(),
        "std": values.std(axis=0).tolist(),
        "count": [int(len(values))],
    }


def write_lerobot(entries: SceneEntries, out: Path, waypoints: int = 1) -> dict[str, Any]:
    """Write the dataset; returns its info.json."""
    import datasets

    frames = pa.concat_tables([e.read(EXPORTED_FRAME_COLUMNS) for e in require_frames(entries)])
    if frames.num_rows == 0:
        raise StageError(f"scene {entries.scene}: the current decode entries hold no frames; nothing to export")
    sizes = set(zip(frames.column("height").to_pylist(), frames.column("width").to_pylist()))
    if len(sizes) != 1:
        raise StageError(f"scene {entries.scene}: frames have several sizes {sorted(sizes)}; set decode's resize so one camera shape results")
    (height, width), = sizes
    rec = frames.column("recording").to_pylist()
    traj = np.asarray(frames.column("trajectory").to_numpy())
    t_ns = np.asarray(frames.column("timestamp_ns").to_numpy())
    x, y, yaw = (np.asarray(frames.column(c).to_numpy(), dtype=np.float64) for c in ("x", "y", "yaw"))
    # an episode = one (recording, trajectory), rows in the order decode wrote them
    bounds: list[tuple[int, int]] = []
    start = 0
    for i in range(1, frames.num_rows + 1):
        if i == frames.num_rows or rec[i] != rec[start] or traj[i] != traj[start]:
            bounds.append((start, i))
            start = i
    episode = np.zeros(frames.num_rows, np.int64)
    frame_index = np.zeros(frames.num_rows, np.int64)
    timestamp = np.zeros(frames.num_rows, np.float32)
    action = np.zeros((frames.num_rows, 3 * waypoints), np.float32)
    times_s = []
    for ep, (a, b) in enumerate(bounds):
        episode[a:b] = ep
        frame_index[a:b] = np.arange(b - a)
        t = (t_ns[a:b] - t_ns[a]) / 1e9
        times_s.append(t)
        timestamp[a:b] = t
        action[a:b] = relative_waypoints(x[a:b], y[a:b], yaw[a:b], waypoints)
    state = np.stack([x, y, yaw], axis=1).astype(np.float32)
    fps = _fps(entries, times_s)
    task = f"navigate scene {entries.scene}"

    data = pa.table(
        {
            CAMERA_KEY: frames.column("image"),
            "observation.state": _fixed(state),
            "action": _fixed(action),
            "timestamp": pa.array(timestamp, pa.float32()),
            "frame_index": pa.array(frame_index),
            "episode_index": pa.array(episode),
            "index": pa.array(np.arange(frames.num_rows, dtype=np.int64)),
            "task_index": pa.array(np.zeros(frames.num_rows, np.int64)),
        }
    )
    data = with_image_struct(data, CAMERA_KEY)
    hf_features = datasets.Features.from_arrow_schema(data.schema)
    hf_features[CAMERA_KEY] = datasets.Image()
    data = data.replace_schema_metadata({"huggingface": json.dumps({"info": {"features": hf_features.to_dict()}})})
    (out / "data" / "chunk-000").mkdir(parents=True)
    pq.write_table(data, out / DATA_PATH.format(chunk_index=0, file_index=0))

    meta = out / "meta"
    (meta / "episodes" / "chunk-000").mkdir(parents=True)
    # pandas reads it with the task text as the index, which is how LeRobot looks tasks up
    import pandas as pd

    pd.DataFrame({"task_index": [0]}, index=pd.Index([task], name="task")).to_parquet(meta / "tasks.parquet")
    pq.write_table(
        pa.table(
            {
                "episode_index": pa.array(np.arange(len(bounds), dtype=np.int64)),
                "tasks": pa.array([[task]] * len(bounds), pa.list_(pa.string())),
                "length": pa.array([b - a for a, b in bounds], pa.int64()),
                "data/chunk_index": pa.array([0] * len(bounds), pa.int64()),
                "data/file_index": pa.array([0] * len(bounds), pa.int64()),
                "dataset_from_index": pa.array([a for a, _ in bounds], pa.int64()),
                "dataset_to_index": pa.array([b for _, b in bounds], pa.int64()),
                "meta/episodes/chunk_index": pa.array([0] * len(bounds), pa.int64()),
                "meta/episodes/file_index": pa.array([0] * len(bounds), pa.int64()),
            }
        ),
        meta / "episodes" / "chunk-000" / "file-000.parquet",
    )
    (meta / "stats.json").write_text(json.dumps({"observation.state": _stats(state), "action": _stats(action)}, indent=2) + "\n")
    scalar = {"shape": [1], "names": None}
    info: dict[str, Any] = {
        "codebase_version": CODEBASE_VERSION,
        "robot_type": "mobile_base",
        "total_episodes": len(bounds),
        "total_frames": frames.num_rows,
        "total_tasks": 1,
        "chunks_size": CHUNKS_SIZE,
        "data_files_size_in_mb": 100,
        "video_files_size_in_mb": 500,
        "fps": fps,
        "splits": {"train": f"0:{len(bounds)}"},
        "data_path": DATA_PATH,
        "video_path": None,  # frames are images inside the data files
        "features": {
            CAMERA_KEY: {"dtype": "image", "shape": [int(height), int(width), 3], "names": ["height", "width", "channel"]},
            "observation.state": {"dtype": "float32", "shape": [3], "names": ["x", "y", "yaw"]},
            "action": {
                "dtype": "float32",
                "shape": [3 * waypoints],
                "names": [f"{n}_{j}" for j in range(1, waypoints + 1) for n in ("dx", "dy", "dyaw")],
            },
            "timestamp": {"dtype": "float32", **scalar},
            "frame_index": {"dtype": "int64", **scalar},
            "episode_index": {"dtype": "int64", **scalar},
            "index": {"dtype": "int64", **scalar},
            "task_index": {"dtype": "int64", **scalar},
        },
    }
    (meta / "info.json").write_text(json.dumps(info, indent=4) + "\n")
    return info
