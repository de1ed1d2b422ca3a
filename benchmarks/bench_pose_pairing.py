"""Pose error of nearest vs interpolated pose pairing, against the true motion.

A robot drives a circle (0.5 m/s, 0.3 rad/s) for 20 s; its odometry is an
exact sample of that motion at each pose rate, the camera runs at 15 Hz
(timestamps offset by 13 ms, so images fall between poses). Each recording is
decoded at the default 4 Hz with pose_pairing = nearest and = interpolate, and
every kept frame's position is compared with the true position at its image
time. Prints one line per pose rate: median and max error in mm, and what
pose_pairing = "auto" picks.

    python benchmarks/bench_pose_pairing.py [--rates 10 20 30 50 100]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))


def main() -> None:
    from tests.fixtures.decode_run import decode
    from tests.fixtures.recordings import circle_position, circle_scene, write_mcap

    ap = argparse.ArgumentParser()
    ap.add_argument("--rates", type=float, nargs="+", default=[10.0, 20.0, 30.0, 50.0, 100.0])
    args = ap.parse_args()
    print(f"{'pose Hz':>8} {'nearest p50/max mm':>20} {'interpolated p50/max mm':>25}  auto picks")
    with tempfile.TemporaryDirectory() as tmp:
        for hz in args.rates:
            sc = circle_scene(image_hz=15.0, pose_hz=hz)
            path = write_mcap(Path(tmp) / f"circle_{hz:g}.mcap", sc)
            row = []
            for mode in ("nearest", "interpolate"):
                out = decode(path, pose_pairing=mode)
                x, y, _ = circle_position((np.array(out.col("timestamp_ns")) - sc.pose_t[0]) / 1e9)
                err = 1e3 * np.hypot(np.array(out.col("x")) - x, np.array(out.col("y")) - y)
                row.append(f"{np.median(err):.2f} / {err.max():.2f}")
            auto = decode(path).report.info["pose_pairing"]
            print(f"{hz:>8g} {row[0]:>20} {row[1]:>25}  {auto}")


if __name__ == "__main__":
    main()
