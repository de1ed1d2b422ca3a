"""A run's closed-loop SR under the study's protocol, on several episode sets, for runs trained outside a study.

    .venv/bin/python benchmarks/closed_loop_protocol.py RUN_DIR [RUN_DIR ...] [--scenes B] [--episodes 16] [--episode-sets 0,1]
        [--protocol FIELD=VALUE ...] [--engine FIELD=VALUE ...] [--slide] [--versus FIELD=VALUE ...]

``hyperdcm-pipe eval online`` draws its routes with :class:`evaluation.episodes.EpisodeConfig`'s
defaults (10-25 s legs); the study drives 6-10 s routes through a chain of subgoal
images (:class:`study.plan.OnlineProtocol`). This evaluates each run with exactly
that protocol, on episode set s with diffusion-noise seed s for each ``--episode-sets``
value, and prints SR, SPL and collisions per metre per scene. ``--protocol FIELD=VALUE`` changes
one of the protocol's settings (e.g. ``success_radius_m=1.0``) to ask what a looser one would give; ``--engine FIELD=VALUE``
one of the closed-loop engine's (:class:`evaluation.online.OnlineConfig`, e.g. ``target_waypoint=2``). ``--versus FIELD=VALUE`` also
drives every episode with those engine settings changed and prints the paired difference in SR (per episode,
the same episodes and noise seeds: the mean with its 95 % bootstrap interval, and the sign test over the
episodes only one of the two solves). Results are cached in
the run's ``online/`` like any closed-loop evaluation: each setting's under
``online/by_settings/<key>/``, so a rerun reads all of them back. The
README's detour pilot was measured with it.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", type=Path, nargs="+", help="training run directories (<store>/runs/<method>-<hash>)")
    ap.add_argument("--scenes", default=None, help="comma-separated (default: each run's training scenes)")
    ap.add_argument("--episodes", type=int, default=16, help="episodes per scene and episode set")
    ap.add_argument("--episode-sets", default="0,1", help="comma-separated episode-set (and policy-noise) seeds")
    ap.add_argument("--protocol", action="append", default=[], metavar="FIELD=VALUE",
                    help="change one of the study protocol's settings (study.plan.OnlineProtocol), e.g. success_radius_m=1.0; repeatable")
    ap.add_argument("--engine", action="append", default=[], metavar="FIELD=VALUE",
                    help="change one of the closed-loop engine's settings (evaluation.online.OnlineConfig), e.g. target_waypoint=2; repeatable")
    ap.add_argument("--slide", action="store_true", help="a robot that meets an obstacle slides along it (--engine slide_on_collision=true)")
    ap.add_argument("--versus", action="append", default=[], metavar="FIELD=VALUE",
                    help="also drive the same episodes with these engine settings changed and print the paired SR difference; repeatable")
    args = ap.parse_args()
    import numpy as np
    import torch

    from evaluation.learned_policy import evaluate_run_online
    from reporting.statistics import bootstrap_ci, sign_test_p
    from study.plan import OnlineProtocol

    torch.set_num_threads(1)
    protocol = OnlineProtocol().with_settings([f"episodes_per_scene={args.episodes}", *args.protocol])
    scenes = args.scenes.split(",") if args.scenes else None
    base_settings = [*args.engine, *(["slide_on_collision=true"] if args.slide else [])]
    engines = {"": protocol.engine_config(base_settings)}
    if args.versus:
        engines[" ".join(args.versus)] = protocol.engine_config([*base_settings, *args.versus])
    print(f"protocol: {protocol}")
    for label, engine in engines.items():
        print(f"engine{' (versus ' + label + ')' if label else ''}: {engine}")
    for run in args.runs:
        success: dict[str, list[bool]] = {label: [] for label in engines}
        for s in (int(v) for v in args.episode_sets.split(",")):
            for label, engine in engines.items():
                results = evaluate_run_online(
                    run, scenes=scenes, config=engine, episode_config=protocol.episode_config(), episode_seed=s, policy_seed=s
                )
                success[label] += [bool(r["success"]) for r in sorted(results.rows, key=lambda r: (r["scene"], r["episode"]))]
                for row in results.per_scene():
                    print(f"{run.name}{' versus ' + label if label else ''} episode set {s} scene {row['scene']}: {row['episodes']} episodes, "
                          f"SR {row['sr']:.1f} %, SPL {row['spl']:.1f}, collisions {row['collisions_per_m']:.2f}/m", flush=True)
        if args.versus:
            base, other = (np.array(v, dtype=float) for v in success.values())
            diffs = 100.0 * (other - base)
            lo, hi = bootstrap_ci(diffs)
            print(f"{run.name}: SR {100 * base.mean():.1f} % -> {100 * other.mean():.1f} % with {' '.join(args.versus)} over {len(diffs)} paired "
                  f"episodes; difference {diffs.mean():+.1f} points, 95 % bootstrap CI [{lo:+.1f}, {hi:+.1f}]; solved by one only: "
                  f"{int((diffs > 0).sum())} by the change, {int((diffs < 0).sum())} without it, sign test p = {sign_test_p(diffs):.3f}")

if __name__ == "__main__":
    main()
