"""Online evaluation benchmark: episode drawing, and engine throughput with and without rendering.

    .venv/bin/python benchmarks/bench_online.py                 # 4 episodes per scene, A..E
    .venv/bin/python benchmarks/bench_online.py --episodes 10 --scenes A,E

Reports, per scene and over all scenes:

* drawing: episodes/s of :func:`evaluation.episodes.make_episodes` (planner
  paths, shortest paths, goal renders; the world build included);
* ``oracle``: the engine alone (a scripted policy, no context renders);
* ``oracle+img``: the same episodes with the 4-frame context rendered every
  control step, as a learned policy gets it (policy cost excluded);
* ``still``: the worst case, every episode runs to its step limit.

Env steps are control steps of one robot (4 Hz of simulated time each).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from evaluation.episodes import EpisodeConfig, make_episodes  # noqa: E402
from evaluation.online import OnlineConfig, run_episode_set  # noqa: E402
from evaluation.policy_api import OraclePolicy, StandStillPolicy  # noqa: E402
from sim.generate import parse_scenes  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=4, help="episodes per scene")
    ap.add_argument("--scenes", default="A,B,C,D,E")
    args = ap.parse_args()
    scenes = parse_scenes(args.scenes)
    ecfg = EpisodeConfig(episodes_per_scene=args.episodes)
    cfg = OnlineConfig()
    runs = {
        "oracle": lambda: OraclePolicy(),
        "oracle+img": lambda: OraclePolicy(uses_images=True),
        "still": lambda: StandStillPolicy(),
    }
    totals = {k: [0, 0, 0.0] for k in ["draw", *runs]}  # episodes, steps, seconds
    print(f"online evaluation, {args.episodes} episodes per scene, {ecfg.image_width}x{ecfg.image_height} images")
    for s in scenes:
        t0 = time.perf_counter()
        es = make_episodes(s, ecfg)
        dt = time.perf_counter() - t0
        totals["draw"][0] += len(es)
        totals["draw"][2] += dt
        line = f"  {s}  draw {len(es) / dt:6.1f} ep/s"
        for name, make in runs.items():
            res = run_episode_set(es, make(), cfg)
            tot = totals[name]
            tot[0] += len(res.rows)
            tot[1] += res.env_steps
            tot[2] += res.seconds
            line += f" | {name} {res.episodes_per_second:7.1f} ep/s {res.steps_per_second:8.0f} steps/s"
        print(line)
    d = totals["draw"]
    print(f"  all  draw {d[0] / d[2]:6.1f} ep/s")
    for name in runs:
        n, st, sec = totals[name]
        print(f"  all  {name:10s} {n / sec:7.1f} episodes/s  {st / sec:8.0f} env steps/s  ({n} episodes, {st} steps, {sec:.2f} s)")


if __name__ == "__main__":
    main()
