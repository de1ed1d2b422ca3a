"""Do the policy's images carry what driving needs? A nearest-neighbour policy over a run's own training frames, driven closed loop.

    .venv/bin/python benchmarks/retrieval_policy.py RUN_DIR [--scenes A,B] [--episodes 16] [--episode-sets 0,1] [--image-size 64] [--probe]
        [--protocol success_radius_m=1.0 ...] [--engine target_waypoint=2 ...]

The learned policies reach the goal in the study's closed loop far less
often than their offline SR suggests, and their waypoints hardly depend on
the goal image (``benchmarks/diagnose_deployment.py``,
``benchmarks/probe_conditioning.py``). That leaves two explanations: the
images at the policy's size (32x32 in the ``cpu`` preset) do not tell one
state of a route from another, or the learning does not use what they
tell. This tells them apart without learning anything. On the study's
protocol (:class:`study.plan.OnlineProtocol`, episode set s with the
run's policy-noise seed s), per scene, it drives:

* ``retrieval view+goal``: the training label of the anchor a and goal
  offset o (1 <= o <= the anchor's largest, as training draws goals) that
  minimise |view - image(a)|^2 + |goal - image(a + o)|^2, pixels at the
  policy's image size through the training preprocessing
  (:class:`evaluation.learned_policy.FramePreprocessor`), over the scene's
  train-split anchors of the run's recordings (``--image-size N``: retrieval
  compares N x N images instead, from the same recordings, to ask whether
  resolution is what limits it; the run's policy keeps its own size);
* ``retrieval view``: the label of the anchor whose image is nearest the
  current view (the goal ignored);
* the run's own policy, as the study deploys it.

Labels are training's (:func:`training.samples.future_waypoints`: spacing
units, recorded-odometry frame), deployed through the same transform as the
policy's waypoints (:class:`evaluation.policy_api.SpacingUnitsPolicy`). If
retrieval drives well where the policy does not, the images suffice and the
learning is what fails; if retrieval fails too, the benchmark's images are
what must change.

``--probe`` then asks where each reads the route right: with the scripted
oracle driving (on the route), the median angle and distance of retrieval's
and the policy's target waypoint to the route's labels, and how far it moves
when the goal is replaced by the current view
(``benchmarks/diagnose_deployment.py``'s probe). Small angles on the route
with failure when driving mean the views are read right on the route and
nothing brings a robot back once off it. ``--protocol FIELD=VALUE`` changes one of the
protocol's settings (e.g. ``success_radius_m=1.0``), ``--engine FIELD=VALUE`` one of the closed-loop
engine's (:class:`evaluation.online.OnlineConfig`, e.g. ``target_waypoint=2``). Writes nothing.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))  # the sibling diagnose_deployment.py, for --probe

from evaluation.episodes import make_episodes  # noqa: E402
from evaluation.learned_policy import FramePreprocessor, load_run_model, scene_setup, world_settings  # noqa: E402
from evaluation.metrics import episodes_line  # noqa: E402
from evaluation.online import run_episode_set  # noqa: E402
from evaluation.policy_api import SpacingUnitsPolicy  # noqa: E402
from study.plan import OnlineProtocol  # noqa: E402
from training.samples import SceneFrames  # noqa: E402


class RetrievalSampler:
    """(context, goals) -> the (n, T, 2) training label of the nearest training (view, goal) pair, spacing units."""

    def __init__(self, scene: SceneFrames, pre: FramePreprocessor, use_goal: bool) -> None:
        assert scene.anchors is not None
        train = scene.anchors["train"]
        if len(train) == 0:
            raise SystemExit(f"scene {scene.name}: no train-split anchor to retrieve from (every trajectory is too short or in the test split)")
        self.pre, self.use_goal, self.actions = pre, use_goal, train.actions
        self.frames = scene.images.reshape(scene.num_frames, -1).astype(np.float32)
        self.views = self.frames[train.rows]
        offsets = np.arange(1, int(train.max_offset.max()) + 1)
        self.valid = offsets[None, :] <= train.max_offset[:, None]  # (A, O): the goal offsets training draws
        # offsets past an anchor's largest point at the anchor itself: never chosen (scored inf), always in range
        self.goal_rows = train.rows[:, None] + np.where(self.valid, offsets[None, :], 0)

    @staticmethod
    def _sq_dist(q: np.ndarray, x: np.ndarray) -> np.ndarray:
        return (q * q).sum(1)[:, None] + (x * x).sum(1)[None, :] - 2.0 * q @ x.T

    def __call__(self, context: np.ndarray, goals: np.ndarray) -> np.ndarray:
        n = context.shape[0]
        view = self.pre.to_uint8(context[:, -1]).reshape(n, -1).astype(np.float32)
        d_view = self._sq_dist(view, self.views)  # (n, A)
        if not self.use_goal:
            return self.actions[np.argmin(d_view, axis=1)]
        goal = self.pre.to_uint8(goals).reshape(n, -1).astype(np.float32)
        d_goal = self._sq_dist(goal, self.frames)[:, self.goal_rows]  # (n, A, O)
        score = np.where(self.valid[None], d_view[:, :, None] + d_goal, np.inf)
        best = np.argmin(score.reshape(n, -1), axis=1) // score.shape[2]
        return self.actions[best]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", type=Path, help="a training run directory (<store>/runs/<method>-<hash>)")
    ap.add_argument("--scenes", default=None, help="comma-separated (default: the run's scenes)")
    ap.add_argument("--episodes", type=int, default=16, help="episodes per scene and episode set")
    ap.add_argument("--episode-sets", default="0,1", help="comma-separated episode-set (and policy-noise) seeds")
    ap.add_argument("--protocol", action="append", default=[], metavar="FIELD=VALUE",
                    help="change one of the study protocol's settings (study.plan.OnlineProtocol), e.g. success_radius_m=1.0; repeatable")
    ap.add_argument("--engine", action="append", default=[], metavar="FIELD=VALUE",
                    help="change one of the closed-loop engine's settings (evaluation.online.OnlineConfig), e.g. target_waypoint=2; repeatable")
    ap.add_argument("--slide", action="store_true", help="a robot that meets an obstacle slides along it (--engine slide_on_collision=true)")
    ap.add_argument("--image-size", type=int, default=None, help="retrieval compares N x N images (default: the policy's size)")
    ap.add_argument("--probe", action="store_true", help="also: waypoints against the labels with the scripted oracle driving")
    args = ap.parse_args()
    import torch

    from evaluation.offline_references import load_run_scenes
    from pipeline.config import StoreSettings
    from pipeline.store import open_store

    torch.set_num_threads(1)
    protocol = OnlineProtocol().with_settings([f"episodes_per_scene={args.episodes}", *args.protocol])
    cfg = protocol.engine_config([*args.engine, *(["slide_on_collision=true"] if args.slide else [])])
    loaded = load_run_model(args.run)
    store = open_store(StoreSettings(), Path.cwd(), str(args.run.resolve().parent.parent))
    retrieval_cfg, spec = loaded.cfg, loaded.spec
    if args.image_size:
        retrieval_cfg = loaded.cfg.replace(image_size=(args.image_size, args.image_size))
        spec = dataclasses.replace(spec, policy={**spec.policy, "image_size": [args.image_size, args.image_size]})
    frames = load_run_scenes(store, spec)
    scenes = args.scenes.split(",") if args.scenes else list(loaded.spec.scenes)
    for scene in scenes:
        setup = scene_setup(loaded.run, loaded.spec, scene)
        prov = setup.provenance
        w, h = prov.camera_size or (160, 120)
        offset = math.radians(setup.odom_yaw_offset_deg)
        print(f"{scene}: {len(frames[scene].anchors['train'])} train anchors, retrieval images {retrieval_cfg.image_size}", flush=True)  # type: ignore[index]
        for s in (int(v) for v in args.episode_sets.split(",")):
            ecfg = dataclasses.replace(
                protocol.episode_config(), seed=prov.sim_seed or 0, episode_seed=s, image_width=w, image_height=h, **world_settings(scene, prov)
            )
            episodes = make_episodes(scene, ecfg)
            pre = FramePreprocessor(retrieval_cfg, prov.decode_config(), prov.camera_jpeg_quality)
            policies = {
                "retrieval view+goal": SpacingUnitsPolicy(RetrievalSampler(frames[scene], pre, True), setup.spacing_m, "retrieval", offset),
                "retrieval view": SpacingUnitsPolicy(RetrievalSampler(frames[scene], pre, False), setup.spacing_m, "retrieval", offset),
                f"policy ({loaded.spec.method})": loaded.policy(setup, s),
            }
            for label, policy in policies.items():
                rows = run_episode_set(episodes, policy, cfg, loaded.spec.method).rows
                print(f"{scene} episode set {s} {label:22s} {episodes_line(rows)}", flush=True)
            if args.probe:
                from diagnose_deployment import on_route

                def retrieval() -> SpacingUnitsPolicy:
                    return SpacingUnitsPolicy(RetrievalSampler(frames[scene], pre, True), setup.spacing_m, "retrieval", offset)

                for label, pair in (("retrieval view+goal", (retrieval(), retrieval())), ("policy", (loaded.policy(setup, s), loaded.policy(setup, s)))):
                    o = on_route(*pair, setup, episodes, cfg)
                    print(
                        f"{scene} episode set {s} {label:22s} oracle drives: |angle to labels| median {o.abs_angle_median_deg:.1f} deg "
                        f"(90th percentile {o.abs_angle_p90_deg:.1f}), {o.distance_spacings:.2f} spacings; goal -> current view "
                        f"moves it {o.goal_swap_spacings:.2f}",
                        flush=True,
                    )


if __name__ == "__main__":
    main()
