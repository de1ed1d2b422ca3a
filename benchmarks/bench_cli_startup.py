"""Start-up time of the light CLI commands, in fresh processes as a user or a script meets them.

Prints figures, asserts nothing. Each command runs ``--repeat`` times
(interleaved, after one warm-up round, so disk caches are warm for all); the
median and the minimum wall time are printed, with ``python -c pass`` and
``python -c "import typer"`` as the floor. ``status --format json`` and a
cached ``run`` are timed in a throw-away project of the test suite's toy
stages (``tests.conftest.TOY_CONFIG``: two scenes, three stages), built once before timing.

    .venv/bin/python benchmarks/bench_cli_startup.py [--repeat 5]
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from tests.conftest import TOY_CONFIG  # noqa: E402  (the test suite's toy project: the same stages and scenes)

COMMANDS: dict[str, list[str]] = {
    "python -c pass (floor)": [sys.executable, "-c", "pass"],
    'python -c "import typer" (floor)': [sys.executable, "-c", "import typer"],
    "--version": [sys.executable, "-m", "cli.app", "--version"],
    "--help": [sys.executable, "-m", "cli.app", "--help"],
    "status --format json": [sys.executable, "-m", "cli.app", "status", "--format", "json"],
    "run toy (all cached)": [sys.executable, "-m", "cli.app", "-q", "run", "toy"],
}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        (root / "data").mkdir()
        for name, n in (("a", 100), ("b1", 7), ("b2", 9)):
            (root / "data" / f"{name}.txt").write_text("\n".join(map(str, range(n))))
        (root / "hyperdcm.toml").write_text(TOY_CONFIG)
        env["HYPERDCM_STATE_DIR"] = str(root / "state")
        subprocess.run([sys.executable, "-m", "cli.app", "-q", "run", "toy"], cwd=root, env=env, check=True, capture_output=True)
        times: dict[str, list[float]] = {name: [] for name in COMMANDS}
        for round_ in range(args.repeat + 1):  # round 0 warms the caches and is not counted
            for name, cmd in COMMANDS.items():
                t0 = time.perf_counter()
                subprocess.run(cmd, cwd=root, env=env, check=True, capture_output=True)
                if round_:
                    times[name].append(time.perf_counter() - t0)
    load = os.getloadavg()[0]
    print(f"{args.repeat} runs each, load average {load:.1f}, {os.cpu_count()} cores")
    for name, ts in times.items():
        print(f"  {name:34s} median {statistics.median(ts) * 1000:6.0f} ms   min {min(ts) * 1000:6.0f} ms")


if __name__ == "__main__":
    main()
