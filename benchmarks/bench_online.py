"""Online evaluation benchmark: episode drawing, engine throughput, and the cost of a learned policy.

    .venv/bin/python benchmarks/bench_online.py                 # 4 episodes per scene, A..E
    .venv/bin/python benchmarks/bench_online.py --episodes 10 --scenes A,E
    .venv/bin/python benchmarks/bench_online.py --learned --episodes 8 --scenes A,B   # cpu-preset policy

Reports, per scene and over all scenes:

* drawing: episodes/s of :func:`evaluation.episodes.make_episodes` (planner
  paths, shortest paths, goal renders; the world build included);
* ``oracle``: the engine alone (a scripted policy, no context renders);
* ``oracle+img``: the same episodes with the 4-frame context rendered every
  control step, as a learned policy gets it (policy cost excluded);
* ``still``: the worst case, every episode runs to its step limit.

Env steps are control steps of one robot (4 Hz of simulated time each).

``--learned`` instead drives a random-init ``--preset`` (default ``cpu``)
NoMaD policy through the same adapter a trained run gets
(:mod:`evaluation.learned_policy`: training's preprocessing, the 10-step
DDPM sampler, spacing and odometry rotation); nothing is trained. It
reports seconds per episode, per env step and per policy call (one call
steers every running episode of the scene), and how the time splits into
preprocessing, sampling and the rest (engine + rendering); then the same
episodes with all scenes in one lockstep batch (one
:class:`~evaluation.learned_policy.MultiScenePolicy`, one model forward per
control step for all scenes, as ``evaluate_run_online`` runs them). An untrained
policy rarely reaches a goal, so most episodes run to their step limit:
the per-episode figure is the pessimistic one to size a demo with.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from evaluation.episodes import EpisodeConfig, make_episodes  # noqa: E402
from evaluation.online import OnlineConfig, run_episode_set, run_scenes  # noqa: E402
from evaluation.policy_api import OraclePolicy, StandStillPolicy  # noqa: E402
from sim.generate import parse_scene_ids  # noqa: E402


def bench_learned(scenes: list[str], episodes: int, preset: str, threads: int) -> None:
    """Seconds per episode / env step / policy call of a random-init learned policy (see the module docstring)."""
    import math

    import torch

    from evaluation.learned_policy import FramePreprocessor, MultiScenePolicy, NomadSampler, SceneSampling, noise_seed
    from policies.nomad.diffusion import NomadDiffusion
    from evaluation.policy_api import SpacingUnitsPolicy
    from policies.nomad.config import preset as make_preset
    from policies.nomad.model import NomadPolicy, count_parameters

    torch.set_num_threads(threads)
    torch.manual_seed(0)
    cfg = make_preset(preset)
    model = NomadPolicy(cfg).eval()
    print(
        f"learned policy: random-init {preset} preset ({count_parameters(model) / 1e6:.2f} M parameters, "
        f"{cfg.image_size[0]}x{cfg.image_size[1]} input, {cfg.num_diffusion_iters} DDPM steps), {episodes} episodes per scene, "
        f"{threads} torch thread(s)"
    )
    ecfg = EpisodeConfig(episodes_per_scene=episodes)
    cfg_online = OnlineConfig()
    tot = {"episodes": 0, "steps": 0, "calls": 0, "seconds": 0.0, "pre": 0.0, "sample": 0.0}
    for s in scenes:
        es = make_episodes(s, ecfg)
        pl = es.world.theme.platform
        sampler = NomadSampler(model, cfg, FramePreprocessor(cfg), noise_seed(0, s))
        pol = SpacingUnitsPolicy(sampler, pl.metric_waypoint_spacing, "random", math.radians(pl.odom_yaw_offset_deg))
        res = run_episode_set(es, pol, cfg_online)
        n, st, sec = len(res.rows), res.env_steps, res.seconds
        pre, smp = sampler.seconds["preprocess"], sampler.seconds["sample"]
        for k, v in (("episodes", n), ("steps", st), ("calls", sampler.calls), ("seconds", sec), ("pre", pre), ("sample", smp)):
            tot[k] += v
        print(
            f"  {s}  {sec / n:6.2f} s/episode  {1e3 * sec / st:6.1f} ms/env step  {1e3 * sec / sampler.calls:6.1f} ms/call "
            f"(mean {st / sampler.calls:4.1f} robots)  sampling {100 * smp / sec:4.1f} %  preprocessing {100 * pre / sec:4.1f} %  "
            f"SR {100 * sum(r['success'] for r in res.rows) / n:5.1f} %  ({n} episodes, {st} steps, {sec:.1f} s)"
        )
    n, st, calls, sec = tot["episodes"], tot["steps"], tot["calls"], tot["seconds"]
    print(
        f"  all {sec / n:6.2f} s/episode  {1e3 * sec / st:6.1f} ms/env step  {1e3 * sec / calls:6.1f} ms/call  "
        f"sampling {100 * tot['sample'] / sec:4.1f} %  preprocessing {100 * tot['pre'] / sec:4.1f} %  "
        f"rest (engine, rendering) {100 * (sec - tot['sample'] - tot['pre']) / sec:4.1f} %  ({n} episodes, {st} steps, {sec:.1f} s)"
    )
    # the same episodes, all scenes in one lockstep batch: one model forward per control step
    gens = {}
    for s in scenes:
        gens[s] = torch.Generator()
        gens[s].manual_seed(noise_seed(0, s))
    sets = [make_episodes(s, ecfg) for s in scenes]
    parts = {
        es.scene: SceneSampling(FramePreprocessor(cfg), es.world.theme.platform.metric_waypoint_spacing, math.radians(es.world.theme.platform.odom_yaw_offset_deg), gens[es.scene])
        for es in sets
    }
    multi = MultiScenePolicy(model, cfg, NomadDiffusion(cfg), parts, "random")
    per_scene = run_scenes(sets, dict.fromkeys(parts, multi), cfg_online)
    st, sec = sum(r.env_steps for r in per_scene.values()), sum(r.seconds for r in per_scene.values())
    print(
        f"  one batch over {','.join(scenes)}: {sec / n:6.2f} s/episode  {1e3 * sec / st:6.1f} ms/env step  {1e3 * sec / multi.calls:6.1f} ms/call "
        f"(mean {st / multi.calls:4.1f} robots)  sampling {100 * multi.seconds['sample'] / sec:4.1f} %  ({multi.calls} calls, {sec:.1f} s, "
        f"{tot['seconds'] / sec:.2f}x the per-scene batches)"
    )
    # the sampler alone against the batch size: what lockstep batching buys
    es = make_episodes(scenes[0], EpisodeConfig(episodes_per_scene=1))
    img = es.episodes[0].goal_image
    for b in (1, 4, 16):
        sampler = NomadSampler(model, cfg, FramePreprocessor(cfg), 0)
        ctx, goals = np.repeat(img[None, None], b, 0).repeat(4, 1), np.repeat(img[None], b, 0)
        sampler(ctx, goals)  # warm-up
        t0 = time.perf_counter()
        reps = 5
        for _ in range(reps):
            sampler(ctx, goals)
        dt = (time.perf_counter() - t0) / reps
        print(f"  sampler alone, batch {b:2d}: {1e3 * dt:6.1f} ms/call, {1e3 * dt / b:6.1f} ms/robot")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=4, help="episodes per scene")
    ap.add_argument("--scenes", default="A,B,C,D,E")
    ap.add_argument("--learned", action="store_true", help="time a random-init learned policy instead of the scripted ones")
    ap.add_argument("--preset", default="cpu", help="policy preset of --learned")
    ap.add_argument("--threads", type=int, default=1, help="torch threads of --learned")
    args = ap.parse_args()
    scenes = parse_scene_ids(args.scenes)
    if args.learned:
        bench_learned(scenes, args.episodes, args.preset, args.threads)
        return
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
