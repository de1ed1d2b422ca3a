"""The report's "Offline floor: input-free paths" section, right after Table I.

Why: a path that sees no image at all, each scene's mean training path,
scores about as much offline SR on the runs' own test cases as the trained
``joint`` upper bound (:mod:`evaluation.offline_references`), so Table I
measures little beyond each scene's average heading unless a run clears that
floor. The report has to say so next to the table, every time, from the
numbers of this study.

The references are computed once per study, on the first seed's ``joint``
run (the first Table I run when there is no joint run), from the artifact
store, and kept in ``<report dir>/offline_references.json``: a rerun of the
report reads them back unless the reference run or what its cases depend on
changed (:func:`evaluation.offline_references.fingerprint`). When they cannot
be computed (no store at hand, an entry missing) the section says why
instead of failing the report.
"""

from __future__ import annotations

import json
import math
import statistics
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from evaluation.offline_references import OfflineReferences, compute_references, fingerprint
from pipeline.store import ArtifactStore
from reporting.collect import MethodGroup, RunRecord, Study
from reporting.document import Heading, Paragraph, Table
from reporting.render import write_atomic
from reporting.statistics import binomial_std

#: the cached references, in the report directory
REFERENCES_JSON = "offline_references.json"


def reference_run(study: Study) -> RunRecord | None:
    """The first seed's ``joint`` run, else the first Table I run."""
    joints = sorted((r for g in study.groups_of("joint") for r in g.runs), key=lambda r: (r.seed, r.run_id))
    if joints:
        return joints[0]
    return study.runs[0] if study.runs else None


def _open_run_store(run: RunRecord) -> ArtifactStore:
    """The store the run directory was written into."""
    from pipeline.store import store_holding
    from training.run_dir import RUNS_DIR

    store = store_holding(run.path, RUNS_DIR)
    if store is None:
        raise LookupError(f"{run.path} lies in no artifact store's runs area and no store was given")
    return store


def offline_references(study: Study, out_dir: Path, store: ArtifactStore | None) -> OfflineReferences | str:
    """The reference run's references, from ``out_dir``'s cache when still valid, else computed and cached; or why not."""
    run = reference_run(study)
    if run is None:
        return "no complete run"
    want = fingerprint(run.spec)
    cache = Path(out_dir) / REFERENCES_JSON
    if cache.is_file():
        try:
            cached = OfflineReferences.from_json(json.loads(cache.read_text()))
            if cached.run_id == run.run_id and cached.fingerprint == want:
                return cached
        except (ValueError, KeyError, TypeError):
            pass  # a damaged or older cache: compute again
    try:
        import torch

        threads = torch.get_num_threads()
        torch.set_num_threads(1)
        try:
            refs = compute_references(store if store is not None else _open_run_store(run), run.spec, run.run_id)
        finally:
            torch.set_num_threads(threads)
    except Exception as exc:  # noqa: BLE001 - the report must not fail for its floor
        return f"{type(exc).__name__}: {exc}"
    write_atomic(cache, json.dumps(refs.to_json(), indent=1))
    return refs


def final_sr(run: RunRecord) -> dict[str, float]:
    """Scene -> the run's SR after its last stage (scenes without an SR left out)."""
    last = len(run.spec.scenes)
    return {str(r["eval_scene"]): float(r["sr"]) for r in run.rows if int(r["stage"]) == last and r.get("sr") is not None}


@dataclass(frozen=True)
class GroupFinal:
    """A method group's final SR: per scene mean over seeds, and the mean over scenes with its spread."""

    group: MethodGroup
    per_scene: dict[str, float]
    mean: float
    spread: float
    spread_kind: str


def group_final(group: MethodGroup, scenes: Sequence[str], case_counts: Sequence[int]) -> GroupFinal | None:
    """Spread: the sample std over seeds of the scene-mean final SR; with one seed, the binomial std of that mean at SR 50 %.

    ``case_counts``: the test cases of each of ``scenes``. The mean of k scene SRs has the std
    sqrt(sum_i std_i^2) / k; with unequal counts the largest count's std over sqrt(k) understated it
    (96 and 24 cases: 3.6 points against 5.7).
    """
    per_run = [final_sr(r) for r in group.runs]
    per_run = [f for f in per_run if all(s in f for s in scenes)]
    if not per_run:
        return None
    per_scene = {s: statistics.fmean(f[s] for f in per_run) for s in scenes}
    means = [statistics.fmean(f[s] for s in scenes) for f in per_run]
    if len(means) >= 2:
        spread, kind = statistics.stdev(means), f"sample std over {len(means)} seeds"
    else:
        spread = math.sqrt(sum(binomial_std(n) ** 2 for n in case_counts)) / len(case_counts)
        lo, hi = min(case_counts), max(case_counts)
        per_scene_cases = f"{lo}" if lo == hi else f"{lo}–{hi}"
        kind = f"binomial std at SR 50 % with {per_scene_cases} cases per scene, one seed"
    if len(per_run) < len(group.runs):  # said, not silently fewer: a seed without a scene's final SR is left out
        kind += f"; {len(group.runs) - len(per_run)} of {len(group.runs)} seeds left out (a scene without a final SR)"
    return GroupFinal(group, per_scene, statistics.fmean(means), spread, kind)


def floor_sentence(floor: float, pooled: float, ref: GroupFinal, others: Sequence[GroupFinal], n_scenes: int) -> str:
    """The section's reading, generated from the numbers only."""
    name = f"`{ref.group.key}`"
    gap = ref.mean - floor
    head = (
        f"The scene mean path (no images) gets {floor:.1f} % on average over the {n_scenes} scenes, the pooled mean path "
        f"{pooled:.1f} %; {name}'s final SR is {ref.mean:.1f} % ({gap:+.1f} points; spread {ref.spread:.1f}, {ref.spread_kind})"
    )
    if gap > ref.spread:
        return (
            f"{head}: {name} clears the floor by more than its spread, so offline SR here does measure more than each "
            f"scene's average motion, but only by the {gap:.1f} points above the floor; read Table I against {floor:.1f} %, not 0."
        )
    clear = [g for g in others if g.mean - floor > g.spread]
    tail = (
        "no run's final SR clears it by more than its spread"
        if not clear
        else "only " + ", ".join(f"`{g.group.key}` ({g.mean:.1f} %)" for g in clear) + " clear it by more than their spread"
    )
    return (
        f"{head}: it does not clear the floor by more than its spread, and {tail}; offline SR here measures little beyond "
        "each scene's average motion, and Table I's differences should be read as differences around that floor."
    )


def floor_blocks(study: Study, refs: OfflineReferences | str) -> list[Any]:
    """The section: heading, the per-scene table and the sentence; or the note why there is none."""
    blocks: list[Any] = [Heading("Offline floor: input-free paths")]
    if isinstance(refs, str):
        return [*blocks, Paragraph(f"offline floor not computed: {refs}")]
    # floor and runs are averaged over the same scenes: those with test cases (a scene without any has no SR)
    scenes = [s.scene for s in refs.scenes if s.sr("scene", refs.delta) is not None]
    if not scenes:
        return [*blocks, Paragraph("offline floor not computed: no scene of the reference run has test cases")]
    counts = {s.scene: s.n_cases for s in refs.scenes}
    d = refs.delta
    finals = [f for g in study.groups if (f := group_final(g, scenes, [counts[s] for s in scenes])) is not None]
    ref_group = next((f for f in finals if any(r.run_id == refs.run_id for r in f.group.runs)), None)
    label = f"`{ref_group.group.key}` final SR" if ref_group else "final SR"
    fmt = lambda v: "n/a" if v is None else f"{v:.1f}"  # noqa: E731
    rows = []
    for s in refs.scenes:
        rows.append([s.scene, str(s.n_cases), fmt(s.sr("scene", d)), fmt(s.sr("all", d)), fmt(ref_group.per_scene.get(s.scene) if ref_group else None)])
    scene_srs = [v for s in refs.scenes if (v := s.sr("scene", d)) is not None]
    pooled_srs = [v for s in refs.scenes if (v := s.sr("all", d)) is not None]
    floor = statistics.fmean(scene_srs)
    pooled = statistics.fmean(pooled_srs) if pooled_srs else float("nan")
    rows.append(["mean", "", fmt(floor), fmt(pooled), fmt(ref_group.mean if ref_group else None)])
    explain = Paragraph(
        f"Offline SR % of paths that see no image, on the test cases of `{refs.run_id}` ({refs.eval_cases} cases per scene drawn "
        f"with eval seed {refs.eval_seed}, as its trainer draws them; a run with the same scenes, decode entries and eval settings "
        f"is evaluated on the same cases), at its success radius {d:g} spacings: the scene's mean "
        f"training path, and one mean path over all scenes' training labels. The last column is the mean over seeds of "
        f"the {'reference method' if ref_group is None else '`' + ref_group.group.key + '`'} runs' SR after the last stage "
        f"(`evaluation.offline_references`; cached in `{REFERENCES_JSON}`)."
    )
    table = Table(["Scene", "Cases", "Scene mean path", "Pooled mean path", label], rows, caption="Offline floor: SR % of input-free paths.", align=["l", "r", "r", "r", "r"])
    blocks += [explain, table]
    if ref_group is None:
        return [*blocks, Paragraph(f"The scene mean path (no images) gets {floor:.1f} % on average over the {len(scenes)} scenes; the reference run has no final SR to set against it.")]
    others = [f for f in finals if f is not ref_group]
    return [*blocks, Paragraph(floor_sentence(floor, pooled, ref_group, others, len(scenes)))]
