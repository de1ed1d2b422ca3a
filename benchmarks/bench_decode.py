"""Decode throughput next to this machine's floor, and peak memory vs recording length.

    python benchmarks/bench_decode.py                 # 60 s and 240 s recordings
    python benchmarks/bench_decode.py --seconds 30 120 --width 1280 --height 720

For each length it writes a synthetic ROS 2 MCAP (``sensor_msgs/CompressedImage``
JPEGs at ``--image-hz`` + ``nav_msgs/Odometry`` at ``--pose-hz``, zstd chunks)
and measures, each in a fresh subprocess (so peak RSS is per run):

* floor: read every message with ``mcap_ros2``'s reader and ``cv2.imdecode``
  every image, in a bare loop;
* decode, keep-all (``rate_hz=None``): every image goes through the stage,
  so frames/s compares directly with the floor;
* decode, default config (4 Hz): the stage's real workload; reported as
  output frames/s and as recording images/s (sampling skips decoding most
  images, so it runs far above the floor).

Also with ``fast_jpeg_downscale=False`` (full-size JPEG decode + area resize),
to show what the libjpeg DCT-scaling path buys.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))


def _images(n: int, width: int, height: int, quality: int = 90) -> list[bytes]:
    """``n`` distinct camera-like JPEGs (smooth shapes + sensor noise, ~realistic sizes)."""
    import cv2
    import numpy as np

    rng = np.random.default_rng(0)
    out = []
    for i in range(n):
        base = rng.integers(0, 255, (height // 16 + 1, width // 16 + 1, 3), dtype=np.uint8)
        img = cv2.resize(base, (width, height), interpolation=cv2.INTER_CUBIC)
        for _ in range(12):
            c = tuple(int(v) for v in rng.integers(0, 255, 3))
            p1 = (int(rng.integers(0, width)), int(rng.integers(0, height)))
            p2 = (int(rng.integers(0, width)), int(rng.integers(0, height)))
            cv2.rectangle(img, p1, p2, c, -1) if i % 2 else cv2.line(img, p1, p2, c, 5)
        noise = rng.normal(0, 6, img.shape)
        img = np.clip(img.astype(np.float32) + noise, 0, 255).astype(np.uint8)
        ok, buf = cv2.imencode(".jpg", img, [int(cv2.IMWRITE_JPEG_QUALITY), quality])
        assert ok
        out.append(buf.tobytes())
    return out


def write_recording(path: Path, seconds: float, width: int, height: int, image_hz: float, pose_hz: float) -> dict:
    from mcap_ros2.writer import Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    jpegs = _images(48, width, height)
    t0 = 1_700_000_000 * 10**9
    n_img = int(seconds * image_hz)
    n_pose = int(seconds * pose_hz)
    events = [(t0 + int(i * 1e9 / image_hz) + 7_000_000, 0, i) for i in range(n_img)]
    events += [(t0 + int(k * 1e9 / pose_hz), 1, k) for k in range(n_pose)]
    events.sort()
    zero3 = {"x": 0.0, "y": 0.0, "z": 0.0}
    with open(path, "wb") as f:
        w = Writer(f)
        img_schema = w.register_msgdef("sensor_msgs/msg/CompressedImage", ts.generate_msgdef("sensor_msgs/msg/CompressedImage", ros_version=2)[0])
        odo_schema = w.register_msgdef("nav_msgs/msg/Odometry", ts.generate_msgdef("nav_msgs/msg/Odometry", ros_version=2)[0])
        for t, kind, i in events:
            stamp = {"sec": t // 10**9, "nanosec": t % 10**9}
            if kind == 0:
                msg = {"header": {"stamp": stamp, "frame_id": "cam"}, "format": "jpeg", "data": jpegs[i % len(jpegs)]}
                w.write_message("/camera/image/compressed", img_schema, msg, log_time=t, publish_time=t)
            else:
                s = (t - t0) / 1e9
                msg = {
                    "header": {"stamp": stamp, "frame_id": "odom"},
                    "child_frame_id": "base_link",
                    "pose": {"pose": {"position": {"x": 0.5 * s, "y": 0.0, "z": 0.0}, "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}, "covariance": [0.0] * 36},
                    "twist": {"twist": {"linear": zero3, "angular": zero3}, "covariance": [0.0] * 36},
                }
                w.write_message("/odom", odo_schema, msg, log_time=t, publish_time=t)
        w.finish()
    return {"images": n_img, "poses": n_pose, "bytes": path.stat().st_size}


# ---------------------------------------------------------------------------
# child runs


def child_floor(path: Path) -> dict:
    import cv2
    import numpy as np
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    t = time.perf_counter()
    n = 0
    with open(path, "rb") as f:
        for _schema, channel, _message, msg in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages():
            if channel.topic == "/camera/image/compressed":
                img = cv2.imdecode(np.frombuffer(msg.data, np.uint8), cv2.IMREAD_COLOR)
                assert img is not None
                n += 1
    return {"seconds": time.perf_counter() - t, "frames": n}


def child_decode(path: Path, config: dict) -> dict:
    from pipeline.stage import SourceFile, StageContext, Unit
    from stages.decode import DecodeConfig, DecodeStage

    ctx = StageContext(config=DecodeConfig(**config), unit=Unit("bench", str(path)), inputs={}, source=SourceFile(path, "0" * 64, path.stat().st_size))
    t = time.perf_counter()
    rows = 0
    for batch in DecodeStage().run(ctx):
        rows += batch.num_rows
    return {"seconds": time.perf_counter() - t, "frames": rows, "images_read": ctx.report.counters.get("images_read", 0)}


def _child(args: argparse.Namespace) -> None:
    path = Path(args.path)
    out = child_floor(path) if args.child == "floor" else child_decode(path, json.loads(args.config))
    out["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(json.dumps(out))


def _spawn(kind: str, path: Path, config: dict | None = None) -> dict:
    cmd = [sys.executable, __file__, "--child", kind, "--path", str(path), "--config", json.dumps(config or {})]
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, check=True)
    return json.loads(proc.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, nargs="+", default=[60.0, 240.0])
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=480)
    ap.add_argument("--image-hz", type=float, default=15.0)
    ap.add_argument("--pose-hz", type=float, default=50.0)
    ap.add_argument("--repeat", type=int, default=3, help="rounds of runs; the fastest run of each kind is reported")
    ap.add_argument("--child", choices=["floor", "decode"], help=argparse.SUPPRESS)
    ap.add_argument("--path", help=argparse.SUPPRESS)
    ap.add_argument("--config", default="{}", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        _child(args)
        return
    configs = {
        "decode keep-all": {"rate_hz": None},
        "decode keep-all, full-size JPEG decode": {"rate_hz": None, "fast_jpeg_downscale": False},
        "decode default (4 Hz)": {},
    }
    print(f"machine: {os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.2f}; images {args.width}x{args.height} JPEG @ {args.image_hz} Hz, odometry @ {args.pose_hz} Hz")
    with tempfile.TemporaryDirectory() as tmp:
        for seconds in args.seconds:
            path = Path(tmp) / f"bench_{int(seconds)}s.mcap"
            meta = write_recording(path, seconds, args.width, args.height, args.image_hz, args.pose_hz)
            print(f"\nrecording {seconds:.0f} s: {meta['images']} images, {meta['poses']} poses, {meta['bytes'] / 2**20:.1f} MiB")
            # rounds interleave floor and decode runs, so load from other processes hits both alike
            runs: dict[str, list[dict]] = {"floor": [], **{name: [] for name in configs}}
            for _ in range(args.repeat):
                runs["floor"].append(_spawn("floor", path))
                for name, cfg in configs.items():
                    runs[name].append(_spawn("decode", path, cfg))
            best = {name: min(rs, key=lambda r: r["seconds"]) for name, rs in runs.items()}
            floor = best["floor"]
            floor_fps = floor["frames"] / floor["seconds"]
            print(f"  {'floor (read + cv2.imdecode)':40s} {floor_fps:8.1f} frames/s  peak RSS {floor['peak_rss_mb']:.0f} MiB")
            for name in configs:
                r = best[name]
                out_fps = r["frames"] / r["seconds"]
                in_fps = r["images_read"] / r["seconds"]
                ratio = (in_fps / floor_fps) if floor_fps else float("nan")
                print(
                    f"  {name:40s} {out_fps:8.1f} frames/s out, {in_fps:8.1f} images/s in "
                    f"({ratio:5.0%} of floor)  peak RSS {r['peak_rss_mb']:.0f} MiB"
                )
        print(f"\nload average after the runs: {os.getloadavg()[0]:.2f} (numbers are noisy when it exceeds the CPU count)")

if __name__ == "__main__":
    main()
