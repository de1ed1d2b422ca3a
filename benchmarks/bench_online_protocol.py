"""Does a closed-loop protocol discriminate? Trained runs and the scripted references on one protocol.

    .venv/bin/python benchmarks/bench_online_protocol.py RUN_DIR... [--episodes 8] [--scenes A,B,C,D,E]
    .venv/bin/python benchmarks/bench_online_protocol.py RUN_DIR... --single-goal   # the goal image alone

The protocol is the study's (:class:`study.plan.OnlineProtocol`) unless the
options change it. Every run and the scripted ``oracle`` and ``still``
drive the same episodes (episode set ``--seed``, diffusion noise
``--seed``), so per-episode outcomes are paired across methods. Printed:
SR and SPL per method (and per scene with ``--per-scene``), then for the
best and the worst run that is not ``joint`` the paired SR difference with
a 95 % (expanded) percentile bootstrap CI over episodes
(:func:`reporting.statistics.bootstrap_ci`). Nothing is written into the
runs' ``online/`` directories.
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from evaluation.episodes import make_episodes  # noqa: E402
from evaluation.online import OnlineResults, run_episode_set  # noqa: E402
from evaluation.policy_api import scripted_policy  # noqa: E402
from study.plan import OnlineProtocol  # noqa: E402


def protocol_from(args: argparse.Namespace) -> OnlineProtocol:
    p = OnlineProtocol(episodes_per_scene=args.episodes)
    changes = {k: getattr(args, k) for k in ("leg_min_s", "leg_max_s", "subgoal_spacing_s", "subgoal_radius_m", "success_radius_m") if getattr(args, k) is not None}
    if args.single_goal:
        changes["subgoal_spacing_s"] = 0.0
    return replace(p, **changes)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="*", type=Path, help="training run directories (<store>/runs/<method>-<hash>)")
    ap.add_argument("--episodes", type=int, default=8, help="episodes per scene")
    ap.add_argument("--scenes", default="A,B,C,D,E")
    ap.add_argument("--seed", type=int, default=0, help="episode set and diffusion-noise seed")
    ap.add_argument("--sim-seed", type=int, default=0, help="simulator seed of the worlds (the recordings')")
    ap.add_argument("--single-goal", action="store_true", help="no subgoal chain: the goal image alone")
    for name in ("leg_min_s", "leg_max_s", "subgoal_spacing_s", "subgoal_radius_m", "success_radius_m"):
        ap.add_argument("--" + name.replace("_", "-"), dest=name, type=float, default=None)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--per-scene", action="store_true")
    args = ap.parse_args()
    protocol = protocol_from(args)
    scenes = [s.strip() for s in args.scenes.split(",") if s.strip()]
    ecfg = replace(protocol.episode_config(), seed=args.sim_seed, episode_seed=args.seed)
    cfg = protocol.engine_config()
    print(f"protocol: {protocol}")
    t0 = time.perf_counter()
    sets = {s: make_episodes(s, ecfg) for s in scenes}
    n_sub = [len(ep.subgoals) for es in sets.values() for ep in es]
    print(f"episodes: {sum(len(es) for es in sets.values())} in {time.perf_counter() - t0:.1f} s; subgoals per episode {min(n_sub)}-{max(n_sub)} (mean {np.mean(n_sub):.1f})")
    results = OnlineResults()
    for name in ("oracle", "still"):
        for s in scenes:
            results.extend(run_episode_set(sets[s], scripted_policy(name), cfg, name))
    if args.runs:
        import torch

        from evaluation.learned_policy import load_run_model, scene_setup

        torch.set_num_threads(args.threads)
        for run_dir in args.runs:
            loaded = load_run_model(run_dir)
            t1 = time.perf_counter()
            for s in scenes:
                pol = loaded.policy(scene_setup(loaded.run, loaded.spec, s), args.seed)
                results.extend(run_episode_set(sets[s], pol, cfg, loaded.spec.method))
            print(f"  {loaded.spec.method}: {time.perf_counter() - t1:.0f} s", flush=True)
    for r in results.table():
        print(f"{r['method']:>10}  SR {r['sr']:5.1f} %  SPL {r['spl']:5.1f} %  collisions/m {'n/a' if r['collisions_per_m'] is None else format(r['collisions_per_m'], '.2f')}  ({r['episodes']} episodes)")
    if args.per_scene:
        for r in results.per_scene():
            print(f"{r['method']:>10} {r['scene']}  SR {r['sr']:5.1f} %  SPL {r['spl']:5.1f} %")
    report_spread(results)


def report_spread(results: OnlineResults) -> None:
    """Paired SR difference (95 % bootstrap CI over episodes) of the best and worst learned run that is not joint."""
    from reporting.statistics import bootstrap_ci

    outcome: dict[str, dict[tuple[str, int], float]] = {}
    for r in results.rows:
        outcome.setdefault(r["method"], {})[(r["scene"], r["episode"])] = 100.0 * r["success"]
    cl = {m: o for m, o in outcome.items() if m not in ("oracle", "still", "joint")}
    if len(cl) < 2:
        return
    sr = {m: float(np.mean(list(o.values()))) for m, o in cl.items()}
    best, worst = max(sr, key=sr.get), min(sr, key=sr.get)
    keys = sorted(cl[best])
    diffs = np.array([cl[best][k] - cl[worst][k] for k in keys])
    lo, hi = bootstrap_ci(diffs)
    verdict = "separated" if lo > 0 else "not separated"
    print(f"best {best} - worst {worst}: {diffs.mean():+.1f} points, 95 % CI [{lo:+.1f}, {hi:+.1f}] over {len(keys)} paired episodes ({verdict})")


if __name__ == "__main__":
    main()
