"""Start-up time of the light CLI commands, in fresh processes as a user or a script meets them.

Prints figures, asserts nothing. Each command runs ``--repeat`` times
(interleaved, after one warm-up round, so disk caches are warm for all); the
median and the minimum wall time are printed, and the median CPU time (user +
system) of the process, which other jobs on the machine inflate far less, with ``python -c pass`` and
``python -c "import typer"`` as the floor. ``status --format json`` and a
cached ``run`` are timed in a throw-away project of the test suite's toy
stages (``tests.conftest.TOY_CONFIG``: two scenes, three stages), built once before timing,
and, unless ``--toy-only``, ``status`` and a fully cached ``run extract --scene B`` in a
throw-away demo project (``init --demo``, one simulated recording of scene B, all seven
stages built once before timing, about 15 s).

``status`` and a cached ``run`` are timed twice: as a user meets them when
they repeat a command (answered from the record of its last answer,
:mod:`pipeline.rerun_memo`; the warm-up round writes it) and planned in
full (``HYPERDCM_NO_RERUN_MEMO=1``), what the first cached rerun after any
change costs.

    .venv/bin/python benchmarks/bench_cli_startup.py [--repeat 5] [--toy-only]
"""

from __future__ import annotations

import argparse
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from tests.conftest import TOY_CONFIG  # noqa: E402  (the test suite's toy project: the same stages and scenes)

CLI = [sys.executable, "-m", "cli"]  # the console script's entry (cli.entry), without the script's shim
FULL = {"HYPERDCM_NO_RERUN_MEMO": "1"}  # plan in full every time (pipeline.rerun_memo off)
#: name -> (command, extra environment)
COMMANDS: dict[str, tuple[list[str], dict[str, str]]] = {
    "python -c pass (floor)": ([sys.executable, "-c", "pass"], {}),
    'python -c "import typer" (floor)': ([sys.executable, "-c", "import typer"], {}),
    "--version": ([*CLI, "--version"], {}),
    "--help": ([*CLI, "--help"], {}),
    "status --format json": ([*CLI, "status", "--format", "json"], {}),
    "status --format json (planned in full)": ([*CLI, "status", "--format", "json"], FULL),
    "run toy (all cached)": ([*CLI, "-q", "run", "toy"], {}),
    "run toy (all cached, planned in full)": ([*CLI, "-q", "run", "toy"], FULL),
}
DEMO_COMMANDS: dict[str, tuple[list[str], dict[str, str]]] = {
    "demo: status": ([*CLI, "status"], {}),
    "demo: status (planned in full)": ([*CLI, "status"], FULL),
    "demo: run extract --scene B (cached)": ([*CLI, "-q", "run", "extract", "--scene", "B"], {}),
    "demo: run extract --scene B (cached, planned in full)": ([*CLI, "-q", "run", "extract", "--scene", "B"], FULL),
    "demo: cache ls (into a pipe: aligned columns)": ([*CLI, "cache", "ls"], {}),
    "demo: cache ls (a terminal's width: rich table)": ([*CLI, "cache", "ls"], {"COLUMNS": "160"}),
}


def build_demo(root: Path, env: dict[str, str]) -> None:
    """A demo project with scene B's one short recording built through every stage of `extract`."""
    root.mkdir()
    for cmd in (
        ["init", "--demo"],
        ["sim", "generate", "--out", "data/sim", "--scenes", "B", "--trajectories", "2", "--recordings", "1"],
        ["-q", "run", "extract", "--scene", "B"],
    ):
        done = subprocess.run([*CLI, *cmd], cwd=root, env=env, capture_output=True, text=True)
        if done.returncode:
            raise SystemExit(f"building the demo project: `hyperdcm-pipe {' '.join(cmd)}` failed:\n{done.stderr}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--toy-only", action="store_true", help="skip the demo project (its build takes about 15 s)")
    args = ap.parse_args()
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    with tempfile.TemporaryDirectory() as tmp, tempfile.TemporaryDirectory() as demo_tmp:
        root = Path(tmp)
        (root / "data").mkdir()
        for name, n in (("a", 100), ("b1", 7), ("b2", 9)):
            (root / "data" / f"{name}.txt").write_text("\n".join(map(str, range(n))))
        (root / "hyperdcm.toml").write_text(TOY_CONFIG)
        env["HYPERDCM_STATE_DIR"] = str(root / "state")
        subprocess.run([*CLI, "-q", "run", "toy"], cwd=root, env=env, check=True, capture_output=True)
        where = {name: root for name in COMMANDS}
        if not args.toy_only:
            demo = Path(demo_tmp) / "demo"  # not below the toy project, whose config `init` would read
            build_demo(demo, env)
            where.update({name: demo for name in DEMO_COMMANDS})
        commands = {**COMMANDS, **(DEMO_COMMANDS if not args.toy_only else {})}
        times: dict[str, list[float]] = {name: [] for name in commands}
        cpu: dict[str, list[float]] = {name: [] for name in commands}
        # round 0 warms the disk caches and writes the rerun records; it is not counted
        for round_ in range(args.repeat + 1):
            for name, (cmd, extra) in commands.items():
                before = resource.getrusage(resource.RUSAGE_CHILDREN)
                t0 = time.perf_counter()
                subprocess.run(cmd, cwd=where[name], env={**env, **extra}, check=True, capture_output=True)
                wall = time.perf_counter() - t0
                after = resource.getrusage(resource.RUSAGE_CHILDREN)
                if round_:
                    times[name].append(wall)
                    cpu[name].append(after.ru_utime + after.ru_stime - before.ru_utime - before.ru_stime)
    load = os.getloadavg()[0]
    print(f"{args.repeat} runs each, load average {load:.1f}, {os.cpu_count()} cores")
    for name, ts in times.items():
        print(
            f"  {name:55s} median {statistics.median(ts) * 1000:6.0f} ms   min {min(ts) * 1000:6.0f} ms"
            f"   cpu {statistics.median(cpu[name]) * 1000:6.0f} ms"
        )


if __name__ == "__main__":
    main()
