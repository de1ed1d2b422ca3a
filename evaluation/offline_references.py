"""Offline SR of input-free paths on a run's own test cases: the floor Table I has to be read against.

Why: offline SR (:mod:`training.evaluate`) counts a test case when more than
``success_fraction`` of the 8 predicted waypoints lie within ``success_delta``
spacings of the true ones. A predictor that sees no image at all and only
knows a scene's average motion already passes many cases (on the
hierarchical study about as many as the trained ``joint`` upper bound), so a
run's SR means little without that floor beside it. This module draws
exactly the trainer's test cases (:func:`training.samples.draw_test_cases`
with the run's ``eval_cases`` and ``eval_seed``, labels in the scene's
waypoint-spacing units as training cuts them) and scores three constant
predictors on them with :func:`training.evaluate.constant_path_scores`:

* ``scene``: the scene's mean training path (mean over its train-split
  anchors' labels, the labels the trainer fits);
* ``all``: one mean path over the labels of all the run's scenes pooled
  (roughly the best a model that ignores which scene it is in can do);
* ``straight``: straight ahead (+x in the robot frame) at the scene's mean
  label step length.

``benchmarks/offline_references.py`` is the command line over it; the study
report (:mod:`reporting.report`) shows the floor right after Table I.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from pipeline.store import ArtifactStore
    from policies.nomad.config import NomadConfig
    from training.run_dir import RunSpec
    from training.samples import SceneFrames

#: the constant predictors, in the order they are shown
REFERENCES: tuple[str, ...] = ("scene", "all", "straight")


@dataclass(frozen=True)
class ReferenceScore:
    """SR (%) and action MSE of one constant path on one scene's cases at one delta (None: no case)."""

    sr: float | None
    mse: float | None


@dataclass(frozen=True)
class SceneReferences:
    """One scene's test cases and the references' scores on them; ``scores[delta][ref]``.

    ``paths[ref]`` is the constant (T, 2) path as nested lists; ``end_heading_deg``
    the heading of the scene mean path's last waypoint; ``weighted_gap`` the
    largest waypoint distance (spacings) of the loss-weighted mean path from
    the scene mean path; ``spacing`` the scene's waypoint spacing in metres.
    """

    scene: str
    n_cases: int
    scores: dict[float, dict[str, ReferenceScore]]
    paths: dict[str, list[list[float]]] = field(default_factory=dict)
    end_heading_deg: float = 0.0
    weighted_gap: float = 0.0
    spacing: float = 0.0

    def sr(self, ref: str, delta: float) -> float | None:
        return self.scores[delta][ref].sr


@dataclass(frozen=True)
class OfflineReferences:
    """Per scene (in the run's order), the references at each delta; ``delta`` is the run's own success_delta."""

    run_id: str
    fingerprint: str
    delta: float
    success_fraction: float
    eval_cases: int
    eval_seed: int
    scenes: list[SceneReferences]

    def scene(self, name: str) -> SceneReferences:
        return next(s for s in self.scenes if s.scene == name)

    def to_json(self) -> dict[str, Any]:
        d = asdict(self)
        for s in d["scenes"]:
            s["scores"] = {format(k, "g"): v for k, v in s["scores"].items()}
        return d

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> OfflineReferences:
        scenes = [
            SceneReferences(
                scene=s["scene"],
                n_cases=int(s["n_cases"]),
                scores={float(k): {r: ReferenceScore(**v) for r, v in refs.items()} for k, refs in s["scores"].items()},
                paths=s.get("paths", {}),
                end_heading_deg=float(s.get("end_heading_deg", 0.0)),
                weighted_gap=float(s.get("weighted_gap", 0.0)),
                spacing=float(s.get("spacing", 0.0)),
            )
            for s in d["scenes"]
        ]
        return cls(d["run_id"], d["fingerprint"], float(d["delta"]), float(d["success_fraction"]), int(d["eval_cases"]), int(d["eval_seed"]), scenes)


def decode_keys(store: ArtifactStore, spec: RunSpec, scene: str) -> list[str]:
    """The run's decode entries of ``scene`` (its inputs also list embedding entries)."""
    return [k for k in spec.inputs.get(scene, []) if store.get("decode", k) is not None]


def case_settings(spec: RunSpec, store: ArtifactStore | None = None) -> dict[str, Any]:
    """What the test cases and their labels depend on: two runs alike here evaluate the same cases.

    Without ``store`` the scenes' input keys stand in for their decode entries
    (a superset: the keys are content hashes, so equal keys mean equal data).
    """
    t = spec.train
    return {
        "scenes": tuple(spec.scenes),
        "policy": spec.policy,
        "eval": (t.get("eval_cases"), t.get("eval_seed"), t.get("success_fraction"), t.get("waypoint_spacing")),
        "decode": {s: (decode_keys(store, spec, s) if store is not None else list(spec.inputs.get(s, []))) for s in spec.scenes},
    }


def fingerprint(spec: RunSpec, deltas: Sequence[float] = ()) -> str:
    """A hash of what the references of ``spec``'s run depend on (store-free), to know when cached ones are stale."""
    payload = {**case_settings(spec), "success_delta": spec.train.get("success_delta"), "deltas": sorted(float(d) for d in deltas)}
    return hashlib.sha256(json.dumps(payload, sort_keys=True, default=str).encode()).hexdigest()[:16]


def loss_weights(max_offset: np.ndarray, cfg: NomadConfig) -> np.ndarray:
    """Per train anchor, the chance that a drawn goal offset supervises its action (see draw_train_samples)."""
    lo, hi = cfg.min_action_distance + 1, cfg.max_action_distance - 1
    k = np.arange(cfg.min_dist_cat, int(max_offset.max(initial=0)) + 1)
    supervised = ((k >= lo) & (k <= hi) & (k != 0))[None, :] & (k[None, :] <= max_offset[:, None])
    return supervised.sum(1) / (max_offset - cfg.min_dist_cat + 1)


def reference_paths(scenes: dict[str, SceneFrames]) -> dict[str, dict[str, np.ndarray]]:
    """Per scene, the constant (T, 2) paths of the three references."""
    labels = {name: sc.anchors["train"].actions.astype(np.float64) for name, sc in scenes.items()}  # type: ignore[index]
    pooled = np.concatenate(list(labels.values())).mean(0)
    out = {}
    for name, a in labels.items():
        t = a.shape[1]
        steps = np.linalg.norm(np.diff(np.concatenate([np.zeros_like(a[:, :1]), a], axis=1), axis=1), axis=-1)
        speed = float(steps.mean())
        straight = np.stack([speed * np.arange(1, t + 1), np.zeros(t)], axis=1)
        out[name] = {"scene": a.mean(0), "all": pooled, "straight": straight}
    return out


def load_run_scenes(store: ArtifactStore, spec: RunSpec) -> dict[str, SceneFrames]:
    """All of the run's scenes as the trainer loads them (the pooled mean path needs every scene's labels)."""
    from policies.nomad.config import NomadConfig
    from training.config import TrainConfig
    from training.data import SceneInputs, load_scene

    cfg = NomadConfig.from_dict(spec.policy)
    tc = TrainConfig().replace(**spec.train)
    scenes: dict[str, SceneFrames] = {}
    for index, name in enumerate(spec.scenes):
        frames = [e for e in (store.get("decode", k) for k in spec.inputs.get(name, [])) if e is not None]
        if not frames:
            raise LookupError(f"scene {name}: none of the run's input entries is a decode entry in the artifact store")
        scenes[name], _ = load_scene(SceneInputs(name, frames), index, cfg, tc.waypoint_spacing)
    return scenes


def draw_run_cases(scene: SceneFrames, spec: RunSpec) -> tuple[np.ndarray, np.ndarray]:
    """The trainer's test cases of ``scene`` and their true (B, T, 2) waypoints (= BatchAssembler's labels)."""
    from policies.nomad.config import NomadConfig
    from training.config import TrainConfig
    from training.samples import draw_test_cases

    cfg = NomadConfig.from_dict(spec.policy)
    tc = TrainConfig().replace(**spec.train)
    cases = draw_test_cases(scene, cfg, tc.eval_cases, tc.eval_seed)
    return cases, scene.anchors["test"].actions[cases["anchor"]]  # type: ignore[index]


def compute_references(
    store: ArtifactStore, spec: RunSpec, run_id: str, deltas: Sequence[float] = (), scenes: dict[str, SceneFrames] | None = None
) -> OfflineReferences:
    """The references of ``spec``'s run on its own test cases, at its success_delta and at each of ``deltas``.

    ``scenes``: the run's scenes already loaded (:func:`load_run_scenes`), else
    they are loaded from ``store``. Raises what loading raises (a missing
    entry, an unreadable store).
    """
    import torch

    from policies.nomad.config import NomadConfig
    from training.config import TrainConfig
    from training.evaluate import constant_path_scores

    cfg = NomadConfig.from_dict(spec.policy)
    tc = TrainConfig().replace(**spec.train)
    loaded = scenes if scenes is not None else load_run_scenes(store, spec)
    paths = reference_paths(loaded)
    all_deltas = list(dict.fromkeys([float(tc.success_delta), *(float(d) for d in deltas)]))
    out = []
    for name in spec.scenes:
        sc = loaded[name]
        cases, truth_np = draw_run_cases(sc, spec)
        truth = torch.from_numpy(truth_np)
        scores = {
            d: {r: ReferenceScore(*constant_path_scores(torch.from_numpy(paths[name][r]), truth, d, tc.success_fraction)) for r in REFERENCES}
            for d in all_deltas
        }
        train = sc.anchors["train"]  # type: ignore[index]
        w = loss_weights(train.max_offset, cfg)
        weighted = (train.actions.astype(np.float64) * w[:, None, None]).sum(0) / w.sum() if w.sum() > 0 else paths[name]["scene"]
        end = paths[name]["scene"][-1]
        out.append(
            SceneReferences(
                scene=name,
                n_cases=len(cases),
                scores=scores,
                paths={r: np.asarray(p).tolist() for r, p in paths[name].items()},
                end_heading_deg=float(np.degrees(np.arctan2(end[1], end[0]))),
                weighted_gap=float(np.linalg.norm(weighted - paths[name]["scene"], axis=1).max()),
                spacing=float(sc.spacing),
            )
        )
    return OfflineReferences(run_id, fingerprint(spec, deltas), float(tc.success_delta), float(tc.success_fraction), int(tc.eval_cases), int(tc.eval_seed), out)
