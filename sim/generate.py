"""Dataset generation: scenes x recordings -> ``out_dir/<scene>/rec_NN.mcap``.

Each recording is a pure function of (seed, scene, recording index, the
content fields of :class:`~sim.config.SimConfig`, the theme, the simulator
version). Those go into a generation key stored in the file's metadata; a
rerun skips every file whose key matches, so generation is idempotent and an
interrupted run resumes where it stopped. Installed library versions are not
part of the key nor of the file: the same seed gives the same bytes whatever
opencv, numpy or mcap release is installed (decode's digest of the file names
its artifacts). They are recorded beside the files, in
:data:`GENERATION_REPORT`, for provenance. Files are written under a hidden
temporary name in the same directory and renamed into place, so a reader
(or a glob such as ``<scene>/*.mcap``) never sees a half-written recording.

Recordings are independent, so they are spread over worker processes; the
output does not depend on the number of workers.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import time
from collections.abc import Callable, Sequence
import multiprocessing
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass
from importlib.metadata import version
from pathlib import Path
from typing import Any, Literal

import cv2
import numpy

from pipeline.errors import ConfigError
from sim.catalog import CATEGORIES, ROOM_TYPES
from sim.config import SimConfig
from sim.layout import build_world, scene_rng
from sim.motion import MotionConfig, drive_recording
from sim.recorder import (
    FRAME_BASE,
    FRAME_CAMERA,
    FRAME_WORLD,
    TOPIC_GROUND_TRUTH,
    TOPIC_IMAGE,
    TOPIC_ODOM,
    RecorderConfig,
    read_metadata,
    write_recording,
)
from sim.themes import SAMPLE_RATE_HZ, SCENE_IDS, platform_of, theme
from pipeline.temporaries import remove_dead_writers_temporaries, temporary_beside, write_atomic

#: Bump when the same key would now produce different bytes.
SIM_VERSION = "4"
#: The MCAP header's writer name.
SIM_LIBRARY = f"hyperdcm-pipe sim {SIM_VERSION}"
#: Written beside the scene folders: seed, simulator version, library versions, files.
GENERATION_REPORT = "GENERATION.json"
#: Random streams of one scene (see :func:`sim.layout.scene_rng`).
_STREAM_TRAJECTORY = 2
_STREAM_NOISE = 3


@dataclass(frozen=True)
class GenerationEvent:
    """Progress of :func:`generate_dataset`, one per recording.

    ``status``: ``written`` (generated now), ``skipped`` (already up to date),
    or ``stale`` (a ``rec_*.mcap`` the current settings no longer produce;
    left in place, the caller may warn about it).
    """

    scene: str
    recording: str
    path: Path
    status: Literal["written", "skipped", "stale"]
    frames: int = 0
    seconds: float = 0.0
    done: int = 0
    total: int = 0


ProgressFn = Callable[[GenerationEvent], None]


def parse_scene_ids(scenes: str | Sequence[str]) -> list[str]:
    """Scene ids from "ABCDE", "A,B,C" or ["A", "C"]; ConfigError for unknown ones."""
    if isinstance(scenes, str):
        items = [s for s in scenes.replace(",", " ").split() if s]
        if len(items) == 1 and len(items[0]) > 1 and all(c.upper() in SCENE_IDS for c in items[0]):
            items = list(items[0])
    else:
        items = [str(s).strip() for s in scenes]
    out: list[str] = []
    for s in items:
        sid = s.upper()
        if sid not in SCENE_IDS:
            raise ConfigError(f"unknown scene {s!r}: the simulator has scenes {', '.join(SCENE_IDS)}")
        if sid not in out:
            out.append(sid)
    if not out:
        raise ConfigError(f"no scenes given: pick from {', '.join(SCENE_IDS)}")
    return out


def recording_name(index: int) -> str:
    return f"rec_{index:02d}"


def generation_params(scene: str, index: int, seed: int, config: SimConfig) -> dict[str, Any]:
    """Everything that determines a recording's bytes, as plain JSON data."""
    content = config.content_dict()
    content.pop("recordings_per_scene")
    content.pop("trajectories_per_scene")
    return {
        "sim_version": SIM_VERSION,
        "scene": scene,
        "recording": index,
        "seed": int(seed),
        "legs": config.legs_for(index),
        "config": content,
        "theme": theme(scene).describe(),
        "catalog": [asdict(c) for c in CATEGORIES],
        "room_types": [asdict(r) for r in ROOM_TYPES],
    }


def library_versions() -> dict[str, str]:
    """The libraries that render and write recordings (provenance only; see the module doc)."""

    def v(name: str) -> str:
        try:
            return version(name)
        except Exception:
            return "unknown"

    return {"opencv": cv2.__version__, "numpy": numpy.__version__, "mcap": v("mcap"), "mcap-ros2-support": v("mcap-ros2-support")}


def generation_key(params: dict[str, Any]) -> str:
    blob = json.dumps(params, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(blob.encode()).hexdigest()


def _metadata(scene: str, index: int, seed: int, config: SimConfig, key: str, extra: dict[str, str]) -> dict[str, str]:
    t = theme(scene)
    pl = platform_of(scene, config.yaw_offsets)  # the offsets the recording was made with
    md = {
        "generator": "hyperdcm-pipe sim",
        "sim_version": SIM_VERSION,
        "generation_key": key,
        "scene": scene,
        "theme": t.name,
        "indoor": str(t.indoor).lower(),
        "recording": recording_name(index),
        "recording_index": str(index),
        "seed": str(seed),
        "legs": str(config.legs_for(index)),
        "speed_mps": repr(pl.speed_mps),
        "metric_waypoint_spacing": repr(pl.metric_waypoint_spacing),
        "sample_rate_hz": repr(SAMPLE_RATE_HZ),
        "camera_rate_hz": repr(config.camera_rate_hz),
        "odom_rate_hz": repr(config.odom_rate_hz),
        "fov_deg": repr(pl.fov_deg),
        "camera_height_m": repr(pl.camera_height_m),
        "camera_pitch_deg": repr(pl.camera_pitch_deg),
        "camera_yaw_offset_deg": repr(pl.camera_yaw_offset_deg),
        "odom_yaw_offset_deg": repr(pl.odom_yaw_offset_deg),
        "image_width": str(config.image_width),
        "image_height": str(config.image_height),
        "jpeg_quality": str(config.jpeg_quality),
        "robot_radius_m": repr(pl.robot_radius_m),
        "max_yaw_rate_rps": repr(pl.max_yaw_rate_rps),
        "accel_mps2": repr(pl.accel_mps2),
        "stop_s": repr(config.stop_s),
        "odom_noise_xy_per_m": repr(config.odom_noise_xy_per_m),
        "odom_noise_yaw_per_m": repr(config.odom_noise_yaw_per_m),
        "world_size_m": f"{t.size_m[0]!r}x{t.size_m[1]!r}",
        "area": t.area,
        "scene_structure": config.scene_structure,
        "topic_image": TOPIC_IMAGE,
        "topic_odom": TOPIC_ODOM,
        "topic_ground_truth": TOPIC_GROUND_TRUTH,
        "frame_world": FRAME_WORLD,
        "frame_base": FRAME_BASE,
        "frame_camera": FRAME_CAMERA,
    }
    if config.detour_m:
        md["detour_m"] = repr(config.detour_m)
    md.update(extra)
    return md


def _generate_one(out_dir: str, scene: str, index: int, seed: int, config: SimConfig, key: str) -> tuple[str, int, float]:
    """Worker: build the world, drive, render, write atomically. Returns (path, frames, seconds)."""
    cv2.setNumThreads(1)
    t0 = time.perf_counter()
    world = build_world(scene, seed, config.image_width, config.image_height, config.scene_structure, yaw_offsets=config.yaw_offsets)
    motion = MotionConfig(
        legs=config.legs_for(index),
        leg_min_s=config.leg_min_s,
        leg_max_s=config.leg_max_s,
        stop_s=config.stop_s,
        odom_noise_xy_per_m=config.odom_noise_xy_per_m,
        odom_noise_yaw_per_m=config.odom_noise_yaw_per_m,
        odom_yaw_offset_rad=math.radians(platform_of(scene, config.yaw_offsets).odom_yaw_offset_deg),
        detour_m=config.detour_m,
    )
    timeline = drive_recording(world, scene_rng(seed, scene, _STREAM_TRAJECTORY, index), motion)
    rec = RecorderConfig(
        camera_rate_hz=config.camera_rate_hz,
        odom_rate_hz=config.odom_rate_hz,
        jpeg_quality=config.jpeg_quality,
        # recordings of one scene get disjoint clocks one hour apart
        start_time_ns=config.start_time_ns + index * 3600 * 10**9,
    )
    legs_ns = [
        [rec.start_time_ns + int(round(l.t_start * 1e9)), rec.start_time_ns + int(round(l.t_end * 1e9))]
        for l in timeline.legs
    ]
    extra = {
        "duration_s": repr(round(timeline.duration, 6)),
        "legs_ns_json": json.dumps(legs_ns),
        "start_time_ns": str(rec.start_time_ns),
    }
    md = _metadata(scene, index, seed, config, key, extra)
    final = Path(out_dir) / scene / f"{recording_name(index)}.mcap"
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = temporary_beside(final)
    try:
        with open(tmp, "wb") as f:
            stats = write_recording(
                f, world, timeline, rec, motion, md, scene_rng(seed, scene, _STREAM_NOISE, index), library=SIM_LIBRARY
            )
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, final)
    finally:
        if tmp.exists():
            tmp.unlink()
    return str(final), stats.frames, time.perf_counter() - t0


def _is_current(path: Path, key: str) -> bool:
    if not path.is_file():
        return False
    md = read_metadata(path)
    return md is not None and md.get("generation_key") == key


#: How many leading bytes of a file are searched for the simulator's MCAP header.
_HEADER_PROBE_BYTES = 4096


def _is_replaceable(path: Path) -> bool:
    """Whether generation may overwrite ``path``: absent, empty, or a recording (whole or torn) of this simulator.

    Anything else at ``<scene>/rec_NN.mcap`` -- a robot's own recording
    copied into the folder, another tool's MCAP -- is the user's data, and
    regenerating over it would destroy it without a word. A torn file of
    ours still starts with the MCAP header naming the simulator.
    """
    if path.is_dir():
        return False
    try:
        if path.stat().st_size == 0:
            return True
        with open(path, "rb") as f:
            head = f.read(_HEADER_PROBE_BYTES)
    except FileNotFoundError:
        return True
    if b"hyperdcm-pipe sim" in head:
        return True
    md = read_metadata(path)
    return md is not None and str(md.get("generator", "")).startswith("hyperdcm-pipe sim")


def _check_output(out_dir: Path, scene_ids: Sequence[str]) -> None:
    """ConfigError unless ``out_dir`` (and each scene folder in it) can hold recordings: checked before any work."""
    for d in [out_dir, *(out_dir / s for s in scene_ids)]:
        if d.is_symlink() and not d.exists():  # a dangling link: mkdir says "File exists" deep in the generator
            raise ConfigError(f"--out {out_dir}: {d} is a symbolic link to {os.readlink(d)!r}, which does not exist; create its target or pass another --out")
        if d.exists() and not d.is_dir():
            raise ConfigError(f"--out {out_dir}: {d} is a file, not a directory; remove it or pass another --out")
    for parent in out_dir.parents:
        if parent.exists():
            if not parent.is_dir():
                raise ConfigError(f"--out {out_dir}: {parent} is a file, not a directory; pass another --out")
            break
    report = out_dir / GENERATION_REPORT
    if report.exists() and not report.is_file():
        raise ConfigError(f"--out {out_dir}: {report} is not a file; remove it (the generator writes its report there)")


def generate_dataset(
    out_dir: Path,
    scenes: str | Sequence[str] = "ABCDE",
    seed: int = 0,
    config: SimConfig | None = None,
    progress: ProgressFn | None = None,
) -> dict[str, list[Path]]:
    """Write the simulated recordings of ``scenes`` under ``out_dir``.

    Returns {scene: [paths of its recordings, in index order]}. Up-to-date
    files are kept (status ``skipped``); missing or outdated ones are
    (re)generated. ``progress`` gets one :class:`GenerationEvent` per
    recording as it finishes (and one per stale file found).
    """
    cfg = config or SimConfig()
    scene_ids = parse_scene_ids(scenes)
    if not isinstance(seed, int) or seed < 0:
        raise ConfigError(f"seed must be a non-negative integer, got {seed!r}")
    out_dir = Path(out_dir)
    _check_output(out_dir, scene_ids)
    jobs: list[tuple[str, int, str, Path]] = []
    result: dict[str, list[Path]] = {}
    for s in scene_ids:
        paths = []
        for i in range(cfg.recordings_per_scene):
            key = generation_key(generation_params(s, i, seed, cfg))
            path = out_dir / s / f"{recording_name(i)}.mcap"
            paths.append(path)
            jobs.append((s, i, key, path))
        result[s] = paths
    total = len(jobs)
    done = 0
    # a generation killed outright (SIGKILL, power loss) leaves its half-written recordings under
    # hidden temporary names, one per worker, each up to a full recording's size
    for d in [out_dir, *(out_dir / s for s in scene_ids)]:
        if d.is_dir():
            remove_dead_writers_temporaries(d)

    def emit(ev: GenerationEvent) -> None:
        if progress is not None:
            progress(ev)

    todo = []
    for s, i, key, path in jobs:
        if _is_current(path, key):
            done += 1
            emit(GenerationEvent(s, recording_name(i), path, "skipped", done=done, total=total))
        else:
            todo.append((s, i, key, path))
    foreign = [path for _s, _i, _key, path in todo if not _is_replaceable(path)]
    if foreign:
        raise ConfigError(
            f"{', '.join(str(p) for p in foreign)}: not written by the simulator, and generation would overwrite "
            f"{'it' if len(foreign) == 1 else 'them'}; move {'it' if len(foreign) == 1 else 'them'} elsewhere "
            "or pass another --out (nothing was written)"
        )
    for s in scene_ids:
        expected = {p.name for p in result[s]}
        d = out_dir / s
        if d.is_dir():
            for extra in sorted(d.glob("rec_*.mcap")):
                if extra.name not in expected:
                    emit(GenerationEvent(s, extra.stem, extra, "stale", total=total))

    workers = cfg.workers or (os.cpu_count() or 1)
    workers = max(1, min(workers, len(todo)))
    pending = {(s, i) for s, i, _, _ in todo}
    written: set[tuple[str, int]] = set()
    try:
        if workers == 1:
            for s, i, key, path in todo:
                p, frames, secs = _generate_one(str(out_dir), s, i, seed, cfg, key)
                written.add((s, i))
                done += 1
                emit(GenerationEvent(s, recording_name(i), Path(p), "written", frames, secs, done, total))
        elif todo:
            # spawn, not fork: a parent that has loaded torch (tests, the demo) holds
            # OpenMP/allocator locks that a forked child can inherit locked and hang on
            with ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn")) as pool:
                futs = {pool.submit(_generate_one, str(out_dir), s, i, seed, cfg, key): (s, i) for s, i, key, _ in todo}
                for fut in as_completed(futs):
                    s, i = futs[fut]
                    p, frames, secs = fut.result()
                    written.add((s, i))
                    done += 1
                    emit(GenerationEvent(s, recording_name(i), Path(p), "written", frames, secs, done, total))
    finally:
        # also after a failed worker or Ctrl-C: the recordings already in place keep the versions that wrote them
        kept = [(s, i, key, path, (s, i) in written) for s, i, key, path in jobs if (s, i) not in pending or (s, i) in written]
        _write_report(out_dir, seed, kept)
    return result


def _write_report(out_dir: Path, seed: int, files: list[tuple[str, int, str, Path, bool]]) -> None:
    """Record (or update) :data:`GENERATION_REPORT`: which libraries wrote which file, for provenance."""
    report_path = out_dir / GENERATION_REPORT
    try:
        report = json.loads(report_path.read_text())
        recordings = dict(report["recordings"]) if isinstance(report, dict) and isinstance(report.get("recordings"), dict) else {}
    except (OSError, ValueError):
        recordings = {}
    libraries = library_versions()
    for scene, index, key, path, written in files:
        name = f"{scene}/{path.name}"
        entry = recordings.get(name)
        if written or not isinstance(entry, dict) or entry.get("generation_key") != key:
            # files kept from before keep the versions that wrote them, where known
            entry = {"generation_key": key, "seed": int(seed), "libraries": libraries if written else None}
        recordings[name] = entry
    body = {"generator": SIM_LIBRARY, "sim_version": SIM_VERSION, "recordings": dict(sorted(recordings.items()))}
    text = (json.dumps(body, indent=1, sort_keys=True) + "\n").encode()
    write_atomic(report_path, lambda f: f.write(text))
