"""Where does a trained run fail in the closed loop? Its policy per scene under variants of the deployment transform.

    .venv/bin/python benchmarks/diagnose_deployment.py RUN_DIR [--scenes B,D] [--seed 0] [--no-probe]

For each scene, the study's closed-loop protocol (:class:`study.plan.OnlineProtocol`)
on episode set ``--seed``:

* the **label oracle** (:class:`evaluation.policy_api.LabelOraclePolicy`):
  the reference route's training labels (recorded-odometry frame, spacing
  units) read through the deployment transform with the scene's deployed
  spacing and offset. It must reach ~100 %; if it does not, the transform or
  the engine is wrong, not the policy;
* the run's policy deployed four ways: as
  :func:`evaluation.learned_policy.scene_setup` deploys it, with the odometry
  yaw offset negated, with it zeroed, and with half the waypoint spacing.

Printed: SR, blocked control steps (collisions) and metres driven of each.
Fewer collisions under a variant is no evidence for its frame on its own: a
target turned past ``turn_in_place_deg`` makes the robot turn on the spot
(few metres, few collisions); compare the label oracle's rows.

The probe (default on) then asks what the policy does where it fails: with
the scripted oracle driving (contexts on the route), the policy's waypoint
(``target_waypoint``) against the label oracle's (median angle and distance
in spacings: small means the deployed transform reads the policy right), and
how far that waypoint moves when the goal image is replaced by the current
view (near zero: the policy ignores its goal and extrapolates the motion its
context shows); with the policy driving, the same angle over the first
steps (its drift). Writes nothing.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from evaluation.episodes import make_episodes  # noqa: E402
from evaluation.learned_policy import load_run_model, scene_setup, world_settings  # noqa: E402
from evaluation.metrics import episodes_line  # noqa: E402
from evaluation.online import run_episode_set  # noqa: E402
from evaluation.policy_api import LabelOraclePolicy, OraclePolicy  # noqa: E402
from study.plan import OnlineProtocol  # noqa: E402

if TYPE_CHECKING:
    from collections.abc import Sequence

    from evaluation.episodes import Episode, EpisodeSet
    from evaluation.learned_policy import LoadedRun, SceneSetup
    from evaluation.online import OnlineConfig
    from evaluation.policy_api import SpacingUnitsPolicy
    from sim.world import World


class WaypointProbe(OraclePolicy):
    """Logs the label oracle's, the policy's and the goal-blinded policy's waypoints; drives with the oracle or the policy."""

    name = "probe"

    def __init__(self, policy: SpacingUnitsPolicy, blind: SpacingUnitsPolicy, setup: SceneSetup, drive_policy: bool) -> None:
        super().__init__(uses_images=True)
        self.policy, self.blind, self.drive_policy = policy, blind, drive_policy
        self.labels = LabelOraclePolicy(setup.spacing_m, math.radians(setup.odom_yaw_offset_deg))
        self.log: list[tuple[int, np.ndarray, np.ndarray, np.ndarray]] = []

    def begin(self, world: World, episodes: Sequence[Episode]) -> None:
        super().begin(world, episodes)
        self.labels.begin(world, episodes)

    def reset(self, goal_images: np.ndarray) -> None:
        self.policy.reset(goal_images)
        self.blind.reset(goal_images)

    def set_goals(self, goal_images: np.ndarray, index: np.ndarray) -> None:
        self.policy.set_goals(goal_images, index)

    def act(self, context: np.ndarray | None, index: np.ndarray) -> np.ndarray:
        self.labels.observe_poses(self.poses, index)
        ref = self.labels.act(context, index)
        wp = self.policy.act(context, index)
        assert context is not None and self.blind._goals is not None
        self.blind._goals[index] = context[:, -1]  # the goal: what the robot sees now
        blind = self.blind.act(context, index)
        self.log.append((len(self.log), ref, wp, blind))
        return wp if self.drive_policy else ref


def angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    d = np.degrees(np.arctan2(a[:, 1], a[:, 0]) - np.arctan2(b[:, 1], b[:, 0]))
    return (d + 180.0) % 360.0 - 180.0


@dataclass(frozen=True)
class OnRoute:
    """The policy's target waypoint against the route's labels while the scripted oracle drives."""

    angle_median_deg: float  #: signed
    abs_angle_median_deg: float
    abs_angle_p90_deg: float
    distance_spacings: float  #: median
    goal_swap_spacings: float  #: median move when the goal is replaced by the current view


def on_route(policy: SpacingUnitsPolicy, blind: SpacingUnitsPolicy, setup: SceneSetup, episodes: EpisodeSet, cfg: OnlineConfig) -> OnRoute:
    """Drive ``episodes`` with the oracle, logging ``policy``'s waypoints and ``blind``'s (its goal: the current view)."""
    k, sp = cfg.target_waypoint, setup.spacing_m
    pr = WaypointProbe(policy, blind, setup, drive_policy=False)
    run_episode_set(episodes, pr, cfg)
    ref = np.concatenate([r[:, k] for _t, r, _w, _b in pr.log])
    wp = np.concatenate([w[:, k] for _t, _r, w, _b in pr.log])
    blind_wp = np.concatenate([b[:, k] for _t, _r, _w, b in pr.log])
    ang = angle_deg(wp, ref)
    return OnRoute(
        float(np.median(ang)), float(np.median(np.abs(ang))), float(np.percentile(np.abs(ang), 90)),
        float(np.median(np.hypot(*(wp - ref).T)) / sp), float(np.median(np.hypot(*(wp - blind_wp).T)) / sp),
    )  # fmt: skip


def _probe(loaded: LoadedRun, setup: SceneSetup, episodes: EpisodeSet, cfg: OnlineConfig, seed: int) -> None:
    o = on_route(loaded.policy(setup, seed), loaded.policy(setup, seed), setup, episodes, cfg)
    print(
        f"{setup.scene} probe, oracle drives: policy vs labels {o.angle_median_deg:+.1f} deg median "
        f"(|.| {o.abs_angle_median_deg:.1f}), {o.distance_spacings:.2f} spacings; goal -> current view moves it {o.goal_swap_spacings:.2f} spacings",
        flush=True,
    )
    k = cfg.target_waypoint
    pr = WaypointProbe(loaded.policy(setup, seed), loaded.policy(setup, seed), setup, drive_policy=True)
    run_episode_set(episodes, pr, cfg)
    early = [np.median(np.abs(angle_deg(w[:, k], r[:, k]))) for _t, r, w, _b in pr.log[:12:3]]
    print(f"{setup.scene} probe, policy drives: |angle to the route's labels| at steps 0,3,6,9: " + ", ".join(f"{a:.0f}" for a in early) + " deg", flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", type=Path, help="a training run directory (<store>/runs/<method>-<hash>)")
    ap.add_argument("--scenes", default="A,B,C,D,E")
    ap.add_argument("--seed", type=int, default=0, help="episode set and diffusion-noise seed")
    ap.add_argument("--no-probe", action="store_true", help="skip the probe of the policy's waypoints")
    args = ap.parse_args()
    import torch

    torch.set_num_threads(1)
    protocol = OnlineProtocol()
    cfg = protocol.engine_config()
    loaded = load_run_model(args.run)
    for scene in args.scenes.split(","):
        base = scene_setup(loaded.run, loaded.spec, scene)
        prov = base.provenance  # the recordings' world: seed, camera size, camera mount, structure
        w, h = prov.camera_size or (160, 120)
        ecfg = dataclasses.replace(
            protocol.episode_config(), seed=prov.sim_seed or 0, episode_seed=args.seed, image_width=w, image_height=h,
            **world_settings(scene, prov),
        )
        episodes = make_episodes(scene, ecfg)
        variants = {
            "as deployed": base,
            "offset negated": dataclasses.replace(base, odom_yaw_offset_deg=-base.odom_yaw_offset_deg),
            "offset zero": dataclasses.replace(base, odom_yaw_offset_deg=0.0),
            "half spacing": dataclasses.replace(base, spacing_m=base.spacing_m / 2),
        }
        recorded = None if prov.odom_yaw_offset_deg is None else math.radians(prov.odom_yaw_offset_deg)
        runs = {"label oracle": (base, LabelOraclePolicy(base.spacing_m, math.radians(base.odom_yaw_offset_deg), recorded))}
        runs.update({label: (setup, loaded.policy(setup, args.seed)) for label, setup in variants.items()})
        for label, (setup, policy) in runs.items():
            rows = run_episode_set(episodes, policy, cfg, loaded.spec.method).rows
            print(
                f"{scene} {label:15s} offset {setup.odom_yaw_offset_deg:6.1f} deg  spacing {setup.spacing_m:.3f} m  {episodes_line(rows)}",
                flush=True,
            )
        if not args.no_probe:
            _probe(loaded, base, episodes, cfg, args.seed)


if __name__ == "__main__":
    main()
