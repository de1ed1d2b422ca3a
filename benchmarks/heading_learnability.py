"""Can the policy learn to turn back from a heading error? The same batches under three objectives, on one scene.

    .venv/bin/python benchmarks/heading_learnability.py RUN_DIR [--scene B] [--steps 1600] [--shift 4] [--arms regress,diffusion,readout]

Every training sample's views are shifted up to ``--shift`` pixels sideways and
its labels turned back (``policy.yaw_augment_px``, :func:`training.data.shift_heading`),
so the batches hold a plain image -> action mapping: a robot turned 14 degrees
(4 px at 32 px and 90 degrees) must turn its waypoints 14 degrees back. A fresh
policy of the run's config (seed 0) is trained on the run's first scene-sized
draws of ``--scene`` for ``--steps`` steps of 32 samples by

* ``regress``: the vision encoder and a linear head, MSE onto the labels (no diffusion);
* ``diffusion``: NoMaD's loss (``NomadDiffusion.loss``);
* ``readout``: NoMaD's loss + ``policy.action_aux_weight`` 1 (a linear read-out of the context vector);

and every 400 steps prints how far the 4th waypoint turns when the test cases'
views are shifted +/- ``--shift`` px (sampled waypoints for the diffusion arms,
the same noise), against the labels' turn. The store is the run directory's
grandparent; nothing is written.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", type=Path, help="a training run directory (<store>/runs/<method>-<hash>): its config, inputs and store")
    ap.add_argument("--scene", default="B")
    ap.add_argument("--steps", type=int, default=1600)
    ap.add_argument("--shift", type=int, default=4, help="largest view shift in pixels (policy.yaw_augment_px)")
    ap.add_argument("--arms", default="regress,diffusion,readout")
    args = ap.parse_args()
    import torch

    from evaluation.learned_policy import load_run_model
    from pipeline.config import StoreSettings
    from pipeline.store import open_store
    from policies.nomad.diffusion import NomadDiffusion
    from policies.nomad.model import NomadPolicy
    from training.data import BatchAssembler, SceneInputs, load_scene
    from training.samples import draw_test_cases, draw_train_samples

    torch.set_num_threads(1)
    loaded = load_run_model(args.run)  # the checkpoint is read once; only its config and inputs are used
    spec, base = loaded.spec, loaded.cfg
    store = open_store(StoreSettings(), Path.cwd(), str(args.run.resolve().parent.parent))
    frames = [store.get("decode", key) for key in spec.inputs[args.scene]]
    scene, _ = load_scene(SceneInputs(args.scene, frames), 0, base, dict(spec.train.get("waypoint_spacing") or {}))
    asm = BatchAssembler(base)
    asm.add_scene(scene)
    cases = draw_test_cases(scene, base, 96, 0)
    asked = math.degrees(math.atan(args.shift / base.focal_px))
    print(f"scene {args.scene}: {len(cases)} test cases; a robot turned {asked:.1f} deg must turn its 4th waypoint {asked:.1f} deg back")
    for arm in args.arms.split(","):
        cfg = replace(base, yaw_augment_px=args.shift, action_aux_weight=1.0 if arm == "readout" else 0.0)
        torch.manual_seed(0)
        model = NomadPolicy(cfg)
        diffusion = NomadDiffusion(cfg)
        head = torch.nn.Linear(cfg.encoding_size, cfg.len_traj_pred * 2) if arm == "regress" else None
        params = [*(model.vision_encoder.parameters() if head is not None else model.parameters()), *(head.parameters() if head is not None else [])]
        opt = torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay)
        rng, gen = np.random.default_rng(0), torch.Generator().manual_seed(0)
        t0, step = time.perf_counter(), 0
        while step < args.steps:
            samples = draw_train_samples(scene, cfg, rng)
            order = rng.permutation(len(samples))
            for i in range(0, len(order) - 31, 32):
                s = samples[order[i : i + 32]]
                b = asm.assemble(s, rng.random(len(s)) < cfg.goal_mask_prob, shifts=rng.integers(-args.shift, args.shift + 1, len(s)))
                if head is not None:
                    pred = head(model.encode(b.obs, b.goal, b.goal_mask)).view(-1, cfg.len_traj_pred, 2)
                    per = ((pred - b.actions) ** 2).mean(dim=(1, 2))
                    loss = (per * b.action_mask).sum() / b.action_mask.sum().clamp_min(1.0)
                else:
                    loss = diffusion.loss(model, b, gen).total
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                step += 1
                if step % 400 == 0 or step == args.steps:
                    left, right = _turns(model, diffusion, head, asm, cases, args.shift)
                    print(f"{arm:>9} step {step:5d}: waypoint 4 turns {left:+.1f} / {right:+.1f} deg (labels {-asked:+.1f} / {asked:+.1f}), "
                          f"{time.perf_counter() - t0:.0f} s", flush=True)
                if step >= args.steps:
                    break


def _turns(model: Any, diffusion: Any, head: Any, asm: Any, cases: Any, shift: int) -> tuple[float, float]:
    """Median turn of the 4th waypoint with the views shifted +shift and -shift, against unshifted views."""
    import torch

    model.eval()
    out = []
    for k in (shift, 0, -shift):
        b = asm.assemble(cases, np.zeros(len(cases), bool), split="test", shifts=np.full(len(cases), k))
        with torch.no_grad():
            cond = model.encode(b.obs, b.goal, torch.zeros(len(cases), dtype=torch.bool))
            wp = head(cond).view(len(cases), -1, 2) if head is not None else diffusion.sample(model, cond, torch.Generator().manual_seed(0))
        out.append(torch.rad2deg(torch.atan2(wp[:, 3, 1], wp[:, 3, 0])))
    model.train()
    return float((out[0] - out[1]).median()), float((out[2] - out[1]).median())


if __name__ == "__main__":
    main()
