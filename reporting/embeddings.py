"""The scene embeddings behind the Fig. 2 analog, read from the artifact store.

Which entries: the ``project`` entries a run actually trained on, named in
its ``run.json`` input keys (the hyp run's first, then euc's, then any other
run's). When no run read ``project`` entries for a scene (a study of
``none``/``joint`` runs only), the store's ``project`` entries built on that
scene's ``decode`` entries -- the frames the runs trained on -- are found by
following each entry's input keys down to ``decode``; if several
configurations exist for one recording the newest is taken and the figure
says so.

What is drawn: the Euclidean vectors z of the ``embed`` entry each
``project`` entry was built from (joined on the frame reference), and the
``project`` entry's Poincaré points. Frames with an empty scene graph are
left out. At most ``max_points`` frames per scene, drawn with a seeded
generator, so the figure is the same on every rerun.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from pipeline.errors import HyperdcmError
from pipeline.store import ArtifactStore, Entry
from reporting.collect import Study
from schemas.embeddings import vectors
from schemas.frame_ref import FRAME_REF_COLUMNS

PROJECT = "project"
EMBED = "embed"
DECODE = "decode"


@dataclass
class ScenePoints:
    scene: str
    z: np.ndarray  #: (N, D) Euclidean R-GCN embeddings
    ball: np.ndarray  #: (N, D) Poincaré-ball points
    empty: int  #: frames left out for an empty scene graph
    keys: list[str] = field(default_factory=list)  #: the project entries read


@dataclass
class EmbeddingSet:
    scenes: dict[str, ScenePoints]
    curvature: float
    notes: list[str]


def _get(store: ArtifactStore, stage: str, key: str) -> Entry | None:
    try:
        return store.get(stage, key)
    except HyperdcmError:
        return None


def _run_project_keys(store: ArtifactStore, study: Study) -> dict[str, list[str]]:
    prefer = {"hyp": 0, "euc": 1}
    runs = sorted(study.runs, key=lambda r: (prefer.get(r.method, 2), r.seed, r.run_id))
    out: dict[str, list[str]] = {}
    for scene in study.scenes:
        for r in runs:
            keys = [k for k in r.spec.inputs.get(scene, []) if _get(store, PROJECT, k) is not None]
            if keys:
                out[scene] = keys
                break
    return out


def _decode_ancestor(store: ArtifactStore, entry: Entry, depth: int = 8) -> str | None:
    """Follow input keys down to the decode entry (each stage here has one input)."""
    e: Entry | None = entry
    for _ in range(depth):
        if e is None:
            return None
        inputs: dict[str, Any] = e.manifest.get("inputs", {}) or {}
        if DECODE in inputs:
            v = inputs[DECODE]
            return v if isinstance(v, str) else (v[0] if v else None)
        if not inputs:
            return None
        stage, key = next(iter(inputs.items()))
        e = _get(store, stage, key if isinstance(key, str) else key[0])
    return None


def _store_project_keys(store: ArtifactStore, study: Study, scenes: list[str]) -> tuple[dict[str, list[str]], list[str]]:
    decode_scene: dict[str, str] = {}
    for r in study.runs:
        for scene in scenes:
            for k in r.spec.inputs.get(scene, []):
                if _get(store, DECODE, k) is not None:
                    decode_scene[k] = scene
    best: dict[str, Entry] = {}  # decode key -> newest project entry built on it
    multiple: set[str] = set()
    for e in store.iter_entries(PROJECT):
        if not isinstance(e, Entry):
            continue
        d = _decode_ancestor(store, e)
        if d in decode_scene:
            if d in best:
                multiple.add(decode_scene[d])
                if str(e.manifest.get("created", "")) <= str(best[d].manifest.get("created", "")):
                    continue
            best[d] = e
    out: dict[str, list[str]] = {}
    for d, e in best.items():
        out.setdefault(decode_scene[d], []).append(e.key)
    notes = []
    if out:
        notes.append(f"no run read project entries for scene(s) {', '.join(sorted(out))}; the store's project entries built on their frames are shown")
    if multiple:
        notes.append(f"several project configurations exist for scene(s) {', '.join(sorted(multiple))}; the newest is shown")
    return out, notes


def _euclidean_z(store: ArtifactStore, project: Entry, table: Any) -> np.ndarray:
    """z from the embed entry this project entry was built from, aligned on the frame reference."""
    key = (project.manifest.get("inputs") or {}).get(EMBED)
    emb = _get(store, EMBED, key) if isinstance(key, str) else None
    if emb is None:
        return vectors(table, "z")  # project keeps the unscaled z of its input
    et = emb.read([*FRAME_REF_COLUMNS, "z"])
    ez = vectors(et, "z")
    index = {ref: i for i, ref in enumerate(zip(*(et.column(c).to_pylist() for c in FRAME_REF_COLUMNS)))}
    refs = list(zip(*(table.column(c).to_pylist() for c in FRAME_REF_COLUMNS)))
    if not all(r in index for r in refs):
        return vectors(table, "z")
    return ez[[index[r] for r in refs]] if refs else np.zeros((0, ez.shape[1] if ez.ndim == 2 else 0), np.float32)


def load_embeddings(store: ArtifactStore, study: Study, max_points: int = 300, seed: int = 0) -> EmbeddingSet:
    """Per scene: z and ball points of non-empty frames (subsampled); raises HyperdcmError when none are found."""
    keys = _run_project_keys(store, study)
    notes: list[str] = []
    missing = [s for s in study.scenes if s not in keys]
    if missing:
        extra, extra_notes = _store_project_keys(store, study, missing)
        keys.update(extra)
        notes += extra_notes
    if not keys:
        raise HyperdcmError(
            f"the store {store.location} has no project entries for the runs' scenes; build them with "
            f"`hyperdcm-pipe run project --scene {','.join(study.scenes)}`"
        )
    rng = np.random.default_rng(seed)
    curvature = 1.0
    out: dict[str, ScenePoints] = {}
    for scene in study.scenes:
        if scene not in keys:
            notes.append(f"scene {scene}: no project entry found")
            continue
        zs, balls, empty = [], [], 0
        for k in keys[scene]:
            e = _get(store, PROJECT, k)
            assert e is not None
            curvature = float((e.manifest.get("config") or {}).get("curvature", curvature))
            t = e.read([*FRAME_REF_COLUMNS, "z", "ball", "empty"])
            if t.num_rows == 0:
                continue
            keep = ~np.asarray(t.column("empty").to_pylist(), dtype=bool)
            empty += int((~keep).sum())
            zs.append(_euclidean_z(store, e, t)[keep])
            balls.append(vectors(t, "ball")[keep])
        if not zs or not sum(len(a) for a in zs):
            notes.append(f"scene {scene}: every frame has an empty scene graph")
            continue
        z, ball = np.concatenate(zs), np.concatenate(balls)
        idx = np.sort(rng.choice(len(z), size=min(len(z), max_points), replace=False))
        out[scene] = ScenePoints(scene, z[idx].astype(np.float64), ball[idx].astype(np.float64), empty, list(keys[scene]))
    if not out:
        raise HyperdcmError("every frame of the runs' scenes has an empty scene-graph embedding; nothing to draw")
    return EmbeddingSet(out, curvature, notes)
