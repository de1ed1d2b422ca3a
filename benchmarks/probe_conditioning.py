"""Does a trained run's policy use its inputs? Offline, on the run's own test cases, same diffusion noise.

    .venv/bin/python benchmarks/probe_conditioning.py RUN_DIR [--scenes B] [--stage N]

For each scene, the run's EMA policy samples the waypoints of the trainer's
test cases (``draw_test_cases``, the run's eval seed) with the goal visible,
then again with one input changed and the *same* noise, and prints the median
move of waypoints 1, 3 and 7 (spacing units) when

* the noise seed changes (sampling spread: what the policy does not decide),
* the goal is another case's goal / the current view / masked,
* the context is another case's context,
* the condition vector is zero (what the noise network takes from it at all),

next to the goal-conditioned and goal-masked errors and the spread of the
labels around their mean (the error of a policy that always predicts the
mean path). It also prints how much the condition vector varies across
cases relative to its mean (``cond spread``): near zero means the encoder
collapsed to a constant and the policy drives the scene's mean path whatever
its goal. Whether training did that is the last line per scene: the spread
of the image encoders' features across the cases (std over cases / RMS,
current view and goal pair) for the trained weights and for a fresh
initialisation of the same config (seed 0). A heading-error line follows: the
views shifted 4 pixels sideways (:func:`training.data.shift_heading`, the view
of a robot turned by atan(4 / f)), and how far the policy turns its 4th
waypoint back, against the turn the labels of that state ask for. The store is
the run directory's grandparent; nothing is written.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from evaluation.learned_policy import load_run_model  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", type=Path, help="a training run directory (<store>/runs/<method>-<hash>)")
    ap.add_argument("--scenes", default=None, help="comma-separated (default: the run's scenes)")
    ap.add_argument("--stage", type=int, default=None, help="1-based stage (default: the last checkpoint)")
    args = ap.parse_args()
    import torch

    from pipeline.config import StoreSettings
    from pipeline.store import open_store
    from training.data import BatchAssembler, SceneInputs, load_scene
    from policies.nomad.model import NomadPolicy
    from training.samples import draw_test_cases

    torch.set_num_threads(1)
    loaded = load_run_model(args.run, args.stage)
    model, cfg, diffusion, spec = loaded.model.eval(), loaded.cfg, loaded.diffusion, loaded.spec
    torch.manual_seed(0)
    fresh = NomadPolicy(cfg).eval()
    store = open_store(StoreSettings(), Path.cwd(), str(args.run.resolve().parent.parent))
    spacing = dict(spec.train.get("waypoint_spacing") or {})
    scenes = args.scenes.split(",") if args.scenes else list(spec.scenes)
    for index, name in enumerate(scenes):
        entries = [store.get("decode", key) for key in spec.inputs[name]]
        frames = [e for e in entries if e is not None]
        scene, _ = load_scene(SceneInputs(name, frames), index, cfg, spacing)
        cases = draw_test_cases(scene, cfg, int(spec.train.get("eval_cases", 288)), int(spec.train.get("eval_seed", 0)))
        assembler = BatchAssembler(cfg)
        assembler.add_scene(scene)
        b = assembler.assemble(cases, np.zeros(len(cases), bool), split="test")
        n, shift = len(cases), max(1, len(cases) // 7)
        visible = torch.zeros(n, dtype=torch.bool)

        def sample(cond: torch.Tensor, seed: int = 0) -> torch.Tensor:
            return diffusion.sample(model, cond, torch.Generator().manual_seed(seed))

        with torch.no_grad():
            cond = model.encode(b.obs, b.goal, visible)
            base = sample(cond)
            moved = {
                "noise seed": sample(cond, 1),
                "goal->other's": sample(model.encode(b.obs, b.goal.roll(shift, 0), visible)),
                "goal->current view": sample(model.encode(b.obs, b.obs[:, -1], visible)),
                "goal masked": sample(model.encode(b.obs, b.goal, ~visible)),
                "context->other's": sample(model.encode(b.obs.roll(shift, 0), b.goal, visible)),
                "cond=0": sample(torch.zeros_like(cond)),
            }
        truth = b.actions
        spread = (cond - cond.mean(0)).norm(dim=1).mean() / cond.mean(0).norm()
        print(f"{name}: {n} test cases, cond spread/|mean| {spread:.4f}")
        for k in (1, 3, 7):
            med = lambda a, c: float((a[:, k] - c[:, k]).norm(dim=1).median())  # noqa: E731
            parts = " | ".join(f"{label} {med(base, w):.3f}" for label, w in moved.items())
            label_spread = float((truth[:, k] - truth[:, k].mean(0)).norm(dim=1).median())
            print(
                f"  wp[{k}] move: {parts} || error gc {med(base, truth):.3f} uc {med(moved['goal masked'], truth):.3f}, "
                f"label spread {label_spread:.3f}",
                flush=True,
            )
        print(f"  encoder features' spread across cases, trained vs fresh init: {_feature_spreads(model, b)} vs {_feature_spreads(fresh, b)}")
        print(f"  {_heading_response(model, diffusion, assembler, cases, base, cfg.focal_px)}", flush=True)


def _heading_response(model: Any, diffusion: Any, assembler: Any, cases: Any, base: Any, focal_px: float, shift: int = 4) -> str:
    """Median turn of waypoint 4 when the views show a robot turned left / right by atan(shift / f), same noise."""
    import math

    import torch

    def angle(w: Any) -> Any:
        return torch.rad2deg(torch.atan2(w[:, 3, 1], w[:, 3, 0]))

    turns = []
    for k in (shift, -shift):
        b = assembler.assemble(cases, np.zeros(len(cases), bool), split="test", shifts=np.full(len(cases), k))
        with torch.no_grad():
            wp = diffusion.sample(model, model.encode(b.obs, b.goal, torch.zeros(len(cases), dtype=torch.bool)), torch.Generator().manual_seed(0))
        turns.append(float((angle(wp) - angle(base)).median()))
    asked = math.degrees(math.atan(shift / focal_px))
    return (f"robot turned {asked:.1f} deg left / right (views shifted {shift} px): waypoint 4 turns {turns[0]:+.1f} / {turns[1]:+.1f} deg "
            f"(labels of that state: {-asked:+.1f} / {asked:+.1f})")


def _relative_spread(x: Any) -> float:
    """Mean over features of their std across rows, over the RMS of all values."""
    x = x.reshape(len(x), -1)
    return float(x.std(0).mean() / x.pow(2).mean().sqrt())


def _feature_spreads(model: Any, b: Any) -> str:
    import torch

    enc = model.vision_encoder
    with torch.no_grad():
        obs = _relative_spread(enc.obs_encoder(b.obs[:, -1]))
        goal = _relative_spread(enc.goal_encoder(torch.cat([b.obs[:, -1], b.goal], dim=1)))
    return f"view {100 * obs:.1f} %, goal {100 * goal:.1f} %"


if __name__ == "__main__":
    main()
