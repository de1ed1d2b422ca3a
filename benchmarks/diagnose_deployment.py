"""Where does a trained run fail in the closed loop? Its policy per scene under variants of the deployment transform.

    .venv/bin/python benchmarks/diagnose_deployment.py RUN_DIR [--scenes B,D] [--seed 0]

For each scene, the study's closed-loop protocol (:class:`study.plan.OnlineProtocol`)
on episode set ``--seed``, with the run's policy deployed four ways: as
:func:`evaluation.learned_policy.scene_setup` deploys it, with the odometry yaw
offset negated, with it zeroed, and with half the waypoint spacing. Printed:
SR and the blocked control steps (collisions) of each. A transform that is
right should not do worse than its variants; a big change in collisions
under a variant points at the frame or the scale the policy's waypoints are
read in. Writes nothing.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from evaluation.episodes import make_episodes  # noqa: E402
from evaluation.learned_policy import load_run_model, scene_setup  # noqa: E402
from evaluation.online import run_episode_set  # noqa: E402
from study.plan import OnlineProtocol  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", type=Path, help="a training run directory (<store>/runs/<method>-<hash>)")
    ap.add_argument("--scenes", default="A,B,C,D,E")
    ap.add_argument("--seed", type=int, default=0, help="episode set and diffusion-noise seed")
    args = ap.parse_args()
    import torch

    torch.set_num_threads(1)
    protocol = OnlineProtocol()
    loaded = load_run_model(args.run)
    for scene in args.scenes.split(","):
        base = scene_setup(loaded.run, loaded.spec, scene)
        episodes = make_episodes(scene, dataclasses.replace(protocol.episode_config(), episode_seed=args.seed))
        variants = {
            "as deployed": base,
            "offset negated": dataclasses.replace(base, odom_yaw_offset_deg=-base.odom_yaw_offset_deg),
            "offset zero": dataclasses.replace(base, odom_yaw_offset_deg=0.0),
            "half spacing": dataclasses.replace(base, spacing_m=base.spacing_m / 2),
        }
        for label, setup in variants.items():
            rows = run_episode_set(episodes, loaded.policy(setup, args.seed), protocol.engine_config(), loaded.spec.method).rows
            sr = 100.0 * sum(r["success"] for r in rows) / len(rows)
            print(
                f"{scene} {label:15s} offset {setup.odom_yaw_offset_deg:6.1f} deg  spacing {setup.spacing_m:.3f} m  "
                f"SR {sr:5.1f} %  collisions {sum(r['collisions'] for r in rows)}",
                flush=True,
            )


if __name__ == "__main__":
    main()
