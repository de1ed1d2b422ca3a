"""Load training run directories into one study: runs grouped by method (and variant) and seed.

Only result files are read: ``run.json`` (the spec), ``results.parquet``,
``predictions.parquet``, ``online/online_episodes.parquet`` (or
``online_summary.json``) and, for the memory figure only, the final
checkpoint. Nothing is recomputed, so a report is as cheap to rerun as it is
to read.

Rules, checked here so every later step can rely on them:

* every path is a run directory (has ``run.json``) or a folder of them such
  as ``<store>/runs`` (expanded; a folder in it that holds results but no
  ``run.json`` is an error, not skipped);
* all runs share one scene order: Table I's columns are 1~first .. 1~last,
  and runs trained in another order cannot share them;
* all runs were written by one trainer version (run.json's ``trainer_version``):
  it changes when one spec would give other results;
* all complete runs were trained on one set of recordings: in every scene their
  input entries (run.json's ``inputs``) overlap;
* run.json is a spec and results.parquet's stage, scene and metric columns hold
  scene ids and numbers (else an error naming the file, row and column);
* results.parquet holds, for each stage t it has, one row per scene seen by
  then (scenes 1..t), each with stage t's scene, as the trainer writes them
  (else an error naming the stage and scene: a row given twice or of another
  scene would be averaged into SR(1~X));
* a run is *complete* when its results hold every stage 1..len(scenes);
  only complete runs enter tables and figures, the others are listed;
  with no complete run at all there is nothing to report (an error);
* an evaluation metric that has no value (NaN, or any number beside
  ``n_cases`` = 0) is None, as the trainer writes it, so every average skips
  it the same way (:func:`undefined_as_none`);
* runs of one method with different settings (say two EWC lambdas) are
  separate *variants*, labelled by the settings that differ, never averaged
  together; two runs of one variant with the same seed are an error.
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from evaluation.online_files import EPISODES_DIGEST_KEY, EPISODES_FILE, ONLINE_DIR, SUMMARY_FILE
from pipeline.keys import content_key
from reporting.errors import ReportError
from reporting.paper import method_rank, paper_method
from training.machine import machine_kind, read_machines
from training.results import REEVALUATE
from training.run_dir import TRAINER_VERSION, RunDir, RunSpec

#: the trainer version of a run.json written before specs recorded it
UNKNOWN_VERSION = "?"
#: results.parquet columns the report needs
RESULT_COLUMNS = ("stage", "stage_scene", "eval_scene", "sr", "gc_waypoint_cos", "gc_action_mse", "train_loss", "stage_seconds", "stage_steps")
#: the per-case evaluation metrics of a results row: undefined (None) for an evaluation over zero test cases
EVAL_METRICS = ("sr", "gc_waypoint_cos", "gc_trajectory_cos", "gc_action_mse", "uc_waypoint_cos", "uc_action_mse", "dist_mse")


def undefined_as_none(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The rows with every evaluation metric that has no value spelled None, the one way the report skips it.

    Why: the trainer stores an evaluation over zero test cases as null, and every
    average downstream (``training.results.summarise``, :mod:`reporting.metrics`)
    skips None. A NaN (a table written by other code) would instead make a
    seed's whole SR(1~X) and Drop NaN, which the tables then drop with the seed
    (averaged over fewer seeds, while the † note says fewer scenes), and a
    number beside ``n_cases`` = 0 (say SR 0.0) would be averaged in as if
    measured. Both become None here, so they are skipped, marked † and listed.
    """
    out = []
    for r in rows:
        no_cases = r.get("n_cases") is not None and int(r["n_cases"]) == 0
        fixed = dict(r)
        for key in EVAL_METRICS:
            v = fixed.get(key)
            if v is not None and (no_cases or not math.isfinite(float(v))):
                fixed[key] = None
        out.append(fixed)
    return out


def _check_types(rows: list[dict[str, Any]], path: Path) -> None:
    """A :class:`ReportError` for a column whose values are not numbers where the report computes with them.

    Why: a table written by other code (a spreadsheet round trip, a hand edit) may hold text or nulls
    there, and the first ``float()`` deep in the metrics would end the report with a traceback.
    """
    integral = ("stage", "n_cases", "stage_steps")
    for i, r in enumerate(rows):
        for key in ("stage", *EVAL_METRICS, "n_cases", "stage_seconds", "eval_seconds", "stage_steps"):
            v = r.get(key)
            if v is None and key != "stage":
                continue
            ok = isinstance(v, (int, float)) and not isinstance(v, bool)
            if ok and key in integral:
                ok = math.isfinite(float(v)) and float(v) == int(v) and (key != "stage" or int(v) >= 1)
            if not ok:
                raise ReportError(
                    f"{path}: row {i} has {key} = {v!r}, not {'a whole number' if key in integral else 'a number'}; "
                    f"the table was not written by this trainer or was edited: {REEVALUATE}, or leave this run out"
                )
        for key in ("stage_scene", "eval_scene"):
            if not isinstance(r.get(key), str):
                raise ReportError(f"{path}: row {i} has {key} = {r.get(key)!r}, not a scene id; {REEVALUATE}, or leave this run out")


def _check_layout(rows: list[dict[str, Any]], scenes: Sequence[str], path: Path) -> None:
    """A :class:`ReportError` for rows that the trainer cannot have written for a run of ``scenes``.

    It writes, for each stage t it finished, one row per scene seen by then (``scenes[:t]``), each with the
    stage's scene ``scenes[t - 1]``. Why checked: SR(1~X) averages a stage's rows, so a row given twice (two
    tables merged) weighs its scene twice, a row of a scene not trained yet or of another run's scene is
    averaged in, and a lost row made the cell † as if its scene had no test case; each read as measured.
    """
    seen: dict[tuple[int, str], int] = {}
    for r in rows:
        t, scene = int(r["stage"]), str(r["eval_scene"])
        problem = None
        if t > len(scenes):
            problem = f"a row for stage {t}, but the run trains {len(scenes)} scenes"
        elif r["stage_scene"] != scenes[t - 1]:
            problem = f"stage {t} has stage_scene {r['stage_scene']}, but the run's stage {t} trains {scenes[t - 1]}"
        elif scene not in scenes[:t]:
            problem = f"stage {t} has a row for scene {scene}, which the run had not trained by then ({', '.join(scenes[:t])})"
        if problem:
            raise ReportError(f"{path}: {problem}; the table was not written by this trainer or was edited: {REEVALUATE}, or leave this run out")
        seen[t, scene] = seen.get((t, scene), 0) + 1
    for (t, scene), n in sorted(seen.items()):
        if n > 1:
            raise ReportError(f"{path}: stage {t} has {n} rows for scene {scene} (tables merged?); {REEVALUATE}, or leave this run out")
    for t in sorted({t for t, _ in seen}):
        lost = [s for s in scenes[:t] if (t, s) not in seen]
        if lost:
            raise ReportError(
                f"{path}: stage {t} has no row for scene{'s' if len(lost) > 1 else ''} {', '.join(lost)} (the trainer writes one per "
                f"scene seen, null SR where a scene has no test case); {REEVALUATE}, or leave this run out"
            )


@dataclass
class OnlineRecord:
    """A run's closed-loop episodes (the rows of ``online_episodes.parquet``)."""

    rows: list[dict[str, Any]]
    source: Path
    #: the engine and episode settings (``online_summary.json``'s config), empty when unknown
    protocol: dict[str, Any] = field(default_factory=dict)
    #: the closed-loop engine's version that drove the episodes (``online_summary.json``'s), None when unknown
    engine_version: str | None = None

    def protocol_settings(self) -> dict[str, Any] | None:
        """Every recorded setting that makes two runs' closed-loop numbers one measure (None: not recorded).

        The engine version, all engine settings and all episode settings but ``episode_seed``: each study
        seed drives its own episode set, which is the pairing, not another protocol. Why all of them and
        not :meth:`protocol_text`'s: that sentence names a few (radii, route lengths), so runs driven with
        another ``target_waypoint`` or control rate read as one protocol and were ranked and paired.
        """
        engine = self.protocol.get("engine") or {}
        if "success_radius_m" not in engine:
            return None
        episodes = {k: v for k, v in (self.protocol.get("episodes") or {}).items() if k != "episode_seed"}
        return {"engine_version": self.engine_version, "engine": engine, "episodes": episodes}

    def pairing(self) -> dict[str, int]:
        """What pairs this run's episodes with another method's of the same seed, as recorded: the episode set
        (``episodes.episode_seed``) and the policy's noise seed (``learned.policy_seed``); absent ones left out."""
        episodes, learned = self.protocol.get("episodes") or {}, self.protocol.get("learned") or {}
        found = {"episode set": episodes.get("episode_seed"), "noise seed": learned.get("policy_seed")}
        return {k: v for k, v in found.items() if isinstance(v, int) and not isinstance(v, bool)}

    def protocol_text(self) -> str | None:
        """E.g. "start-goal routes of 6-10 s ...; a subgoal image every 2 s ...; success within 0.5 m of the goal ..."."""
        engine = self.protocol.get("engine") or {}
        episodes = self.protocol.get("episodes") or {}
        if "success_radius_m" not in engine:
            return None
        parts = []
        if "leg_min_s" in episodes:
            parts.append(
                f"start-goal routes of {episodes['leg_min_s']:g}-{episodes['leg_max_s']:g} s at the platform's top speed, "
                f"at least {episodes.get('min_goal_distance_m', 0):g} m apart"
            )
        spacing = float(episodes.get("subgoal_spacing_s", 0) or 0)
        if spacing > 0:
            parts.append(
                f"the policy is conditioned on a chain of subgoal images along the route (a topological map, as NoMaD "
                f"deploys): the camera view every {spacing:g} s of driving, the goal's last, the next one handed over once "
                f"the robot is within {engine.get('subgoal_radius_m', '?')} m of the current one"
            )
        else:
            parts.append("the policy sees the goal image alone")
        if "episodes_per_scene" in episodes:  # runs driven with other counts are then told apart as mixed protocols
            parts.insert(0, f"{episodes['episodes_per_scene']} episodes per scene")
        goal = f"success within {engine['success_radius_m']:g} m of the goal"
        if "step_limit_factor" in engine:
            goal += f" within {engine['step_limit_factor']:g}x the shortest path's time at top speed"
        parts.append(goal)
        return "; ".join(parts)


@dataclass
class RunRecord:
    """One training run as the report sees it."""

    path: Path
    run_id: str
    spec: RunSpec
    rows: list[dict[str, Any]]
    predictions: list[dict[str, Any]] = field(default_factory=list)
    online: OnlineRecord | None = None
    online_note: str | None = None
    #: run.json's trainer_version: results of two versions differ for one spec, so they never share a table
    trainer_version: str = TRAINER_VERSION
    #: {stage: [machine descriptions]} from the run's machine.json (empty: not recorded)
    machines: dict[int, list[dict[str, str]]] = field(default_factory=dict)

    @property
    def machine_kinds(self) -> list[str]:
        """The kinds of machine that trained or evaluated the run, in order of first use (empty: not recorded)."""
        kinds: list[str] = []
        for stage in sorted(self.machines):
            for desc in self.machines[stage]:
                if (kind := machine_kind(desc)) not in kinds:
                    kinds.append(kind)
        return kinds

    @property
    def method(self) -> str:
        return self.spec.method

    @property
    def seed(self) -> int:
        return self.spec.seed

    @property
    def stages_done(self) -> list[int]:
        return sorted({int(r["stage"]) for r in self.rows})

    @property
    def complete(self) -> bool:
        return self.stages_done == list(range(1, len(self.spec.scenes) + 1))

    @property
    def wall_seconds(self) -> float:
        """Training plus evaluation time: stage_seconds + eval_seconds, once per stage."""
        per_stage: dict[int, float] = {}
        for r in self.rows:
            per_stage[int(r["stage"])] = float(r.get("stage_seconds") or 0.0) + float(r.get("eval_seconds") or 0.0)
        return sum(per_stage.values())

    def stage_rows(self, stage: int) -> list[dict[str, Any]]:
        return [r for r in self.rows if int(r["stage"]) == stage]

    def final_checkpoint(self) -> Path | None:
        """The checkpoint after the last stage (``stage-NN-<scene>.pt``), or ``latest.pt`` when that is missing."""
        n = len(self.spec.scenes)
        ck = RunDir(self.path).checkpoints
        stage_file = ck / f"stage-{n:02d}-{self.spec.scenes[-1]}.pt"
        if stage_file.exists():
            return stage_file
        latest = ck / "latest.pt"
        return latest if latest.exists() and self.complete else None


@dataclass
class MethodGroup:
    """The runs of one method and one set of settings, one per seed."""

    method: str
    variant: str  #: "" or the settings that tell this variant apart from the method's others
    runs: list[RunRecord]

    @property
    def label(self) -> str:
        """The paper's row label, plus the variant's settings when the method has several."""
        base = paper_method(self.method).label
        return f"{base} [{self.variant}]" if self.variant else base

    @property
    def short(self) -> str:
        base = paper_method(self.method).short
        return f"{base} [{self.variant}]" if self.variant else base

    @property
    def key(self) -> str:
        """A unique id: the method id, with the variant when there is one."""
        return f"{self.method}[{self.variant}]" if self.variant else self.method

    @property
    def reference(self) -> bool:
        return paper_method(self.method).reference

    @property
    def seeds(self) -> list[int]:
        return [r.seed for r in self.runs]

    @property
    def settings_key(self) -> str:
        """The training settings shared across methods (preset, policy, train): equal keys make two methods comparable."""
        s = self.runs[0].spec
        return content_key({"preset": s.preset, "policy": s.policy, "train": s.train})


@dataclass
class Study:
    """Everything the report shows, grouped and validated."""

    scenes: tuple[str, ...]
    groups: list[MethodGroup]
    incomplete: list[RunRecord]

    @property
    def runs(self) -> list[RunRecord]:
        return [r for g in self.groups for r in g.runs]

    @property
    def all_runs(self) -> list[RunRecord]:
        return sorted(self.runs + self.incomplete, key=lambda r: (method_rank(r.method), r.method, r.seed, r.run_id))

    def groups_of(self, method: str) -> list[MethodGroup]:
        return [g for g in self.groups if g.method == method]

    def first_group(self, method: str) -> MethodGroup | None:
        gs = self.groups_of(method)
        return gs[0] if gs else None

    def counterpart(self, method: str, like: MethodGroup) -> MethodGroup | None:
        """``method``'s variant trained with ``like``'s preset/policy/train settings; its only variant when
        both methods have one; else None (so a learning-rate sweep never pairs one lr with another's)."""
        groups = self.groups_of(method)
        same = [g for g in groups if g.settings_key == like.settings_key]
        if same:
            return same[0]
        return groups[0] if len(groups) == 1 and len(self.groups_of(like.method)) == 1 else None

    @property
    def stage_labels(self) -> list[str]:
        return [f"1~{s}" for s in self.scenes]

    @property
    def seeds(self) -> list[int]:
        """Every seed some complete run has."""
        return sorted({s for g in self.groups for s in g.seeds})

    def missing_seeds(self) -> list[tuple[MethodGroup, list[int]]]:
        """(variant, the study's seeds it has no complete run of), for every variant that lacks one.

        Why: a row's mean is over its own seeds, so two rows with different seed sets differ in
        more than the method, and the report has to say so beside the numbers.
        """
        every = self.seeds
        gaps = [(g, [s for s in every if s not in g.seeds]) for g in self.groups]
        return [(g, lacking) for g, lacking in gaps if lacking]

    def missing_seeds_text(self) -> str:
        """One sentence naming the variants without every seed ("" when all have all)."""
        gaps = self.missing_seeds()
        if not gaps:
            return ""
        listed = "; ".join(f"`{g.key}` lacks seed{'s' if len(m) > 1 else ''} {', '.join(map(str, m))}" for g, m in gaps)
        return (
            f"Caution: not every method has a complete run of every seed ({', '.join(map(str, self.seeds))}): {listed}. "
            "Those rows' means are over other seeds than the rest, so they differ in more than the method; paired "
            "comparisons use only the seeds both sides have (their n). Train or finish the missing seeds, or report "
            "runs of the same seeds only."
        )


def expand_paths(paths: Sequence[Path]) -> list[Path]:
    """Run directories from the arguments: a run dir itself, or every run dir directly inside a folder."""
    out: list[Path] = []
    for p in paths:
        p = Path(p)
        if (p / "run.json").is_file():
            out.append(p)
            continue
        if p.is_dir():
            children = sorted(c for c in p.iterdir() if (c / "run.json").is_file())
            # a folder with results but no spec is a run that lost its run.json: skipping it would drop its seed
            # from every table without a word
            lost = sorted(c.name for c in p.iterdir() if c.is_dir() and not (c / "run.json").is_file() and any((c / f).is_file() for f in ("results.parquet", "results.json")))
            if lost:
                raise ReportError(
                    f"{p}: {', '.join(lost[:4])}{f' and {len(lost) - 4} more' if len(lost) > 4 else ''} hold training results but "
                    "no run.json, so the report cannot tell their method and settings; restore run.json (or rerun the run's "
                    "`hyperdcm-pipe train` command, which writes it), or move those folders out"
                )
            if children:
                out += children
                continue
            raise ReportError(
                f"{p}: not a training run directory (no run.json) and holds none; pass run directories under "
                "<store>/runs/ (the path `hyperdcm-pipe train` printed) or <store>/runs itself"
            )
        raise ReportError(f"{p}: no such directory; pass run directories under <store>/runs/ or <store>/runs itself")
    seen: set[Path] = set()
    unique = []
    for p in out:
        rp = p.resolve()
        if rp not in seen:
            seen.add(rp)
            unique.append(p)
    return unique


def _read_parquet_rows(path: Path, what: str, fix: str = REEVALUATE) -> list[dict[str, Any]]:
    return _read_parquet_file(path, what, fix)[0]


def _read_parquet_file(path: Path, what: str, fix: str) -> tuple[list[dict[str, Any]], bytes]:
    """The rows of ``path`` and the bytes they were parsed from (read once, so a digest of them is of these rows)."""
    try:
        data = path.read_bytes()
        return pq.read_table(pa.BufferReader(data)).to_pylist(), data
    except Exception as exc:  # pyarrow raises several types for damaged files
        raise ReportError(f"{path}: unreadable {what} ({exc}); {fix}, or leave this run out") from None


def _load_online(path: Path, spec: RunSpec, run_id: str) -> tuple[OnlineRecord | None, str | None]:
    """A run's online episodes, with a note when absent or ambiguous."""
    folder = path / ONLINE_DIR
    pq_path = folder / EPISODES_FILE
    js_path = folder / SUMMARY_FILE
    rows: list[dict[str, Any]] | None = None
    source = pq_path
    data = b""
    if pq_path.is_file() and not js_path.is_file():
        # the summary is written last (after the digest of these rows): without it the evaluation was interrupted,
        # and the rows may be the ones it was replacing
        return None, (f"{pq_path} has no {SUMMARY_FILE} beside it (an evaluation was interrupted): "
                      f"rerun `hyperdcm-pipe eval online {path}` with the run's settings")
    if pq_path.is_file():
        rows, data = _read_parquet_file(pq_path, "online episodes table", f"rerun `hyperdcm-pipe eval online {path} --force` with the run's settings")
    elif js_path.is_file():
        return None, f"{js_path} has aggregates only; {EPISODES_FILE} is needed to average per run"
    if rows is None:
        return None, "no online results"
    summary: dict[str, Any] = {}
    if js_path.is_file():
        try:
            loaded = json.loads(js_path.read_text())
        except (OSError, ValueError, RecursionError):
            loaded = None
        if not isinstance(loaded, dict):  # damaged: neither its digest nor its settings can vouch for the rows
            return None, f"{js_path}: unreadable (damaged): rerun `hyperdcm-pipe eval online {path} --force` with the run's settings"
        summary = loaded
    labels = sorted({str(r.get("method")) for r in rows})
    if len(labels) > 1:
        mine = {run_id, spec.method, path.name, str(path)}
        picked = [r for r in rows if str(r.get("method")) in mine]
        if not picked:
            return None, f"{pq_path} holds methods {', '.join(labels)}, none of them this run ({run_id})"
        rows = picked
    if not rows:
        return None, f"{pq_path} has no episodes"
    _check_episodes(rows, pq_path, path)  # first: a damaged row is named
    digest = summary.get(EPISODES_DIGEST_KEY)  # absent in summaries written before it was kept
    if digest is not None and digest != hashlib.sha256(data).hexdigest():
        # rows edited or replaced after the evaluation keep the table's settings stamp; only the bytes tell
        return None, (f"{pq_path} does not match the digest its evaluation wrote into {js_path} (edited or replaced since): "
                      f"rerun `hyperdcm-pipe eval online {path} --force` with the run's settings")
    config = summary.get("config")
    protocol: dict[str, Any] = dict(config) if isinstance(config, dict) else {}
    damaged = [k for k in ("engine", "episodes", "learned") if k in protocol and not isinstance(protocol[k], dict)]
    damaged += [f"learned.{k}" for k in ("checkpoint",) if isinstance(protocol.get("learned"), dict) and not isinstance(protocol["learned"].get(k, {}), dict)]
    if damaged:
        return None, f"{js_path}: config.{', config.'.join(damaged)} is not an object (damaged): rerun `hyperdcm-pipe eval online {path} --force` with the run's settings"
    mismatch = _not_the_runs_closed_loop(protocol, rows, spec)
    if mismatch:
        # a quick check (`eval online RUN --scenes A`, `--stage 1`, `--episodes 2`) replaces online/; averaged into
        # Table II it would read as the run's result
        return None, (f"{pq_path} {mismatch}, not the run's closed loop: rerun `hyperdcm-pipe eval online {path} --force` "
                      "with the study's settings (`--protocol study`), or go back to them (kept under online/by_settings/)")
    version = summary.get("engine_version")
    return OnlineRecord(rows, source, protocol, None if version is None else str(version)), None


def _not_the_runs_closed_loop(protocol: dict[str, Any], rows: list[dict[str, Any]], spec: RunSpec) -> str | None:
    """Why these episodes are not the final checkpoint's on the run's own scenes, as many per scene as the
    protocol draws (None: they are). What a summary does not record is not checked (older results)."""
    learned = protocol.get("learned")
    if isinstance(learned, dict):
        stage = (learned.get("checkpoint") or {}).get("stage")
        if isinstance(stage, int) and stage != len(spec.scenes):
            return f"holds the checkpoint after stage {stage} of {len(spec.scenes)}"
        scenes = learned.get("scenes")
        if isinstance(scenes, list) and sorted(map(str, scenes)) != sorted(spec.scenes):
            return f"was driven on scenes {','.join(map(str, scenes))} while the run trained on {','.join(spec.scenes)}"
    wanted = (protocol.get("episodes") or {}).get("episodes_per_scene")
    if isinstance(wanted, int):
        driven = learned.get("scenes") if isinstance(learned, dict) else None
        # a scene the engine drove no episode of counts as 0: left out, the run's SR would cover fewer scenes
        per_scene: dict[str, int] = {str(s): 0 for s in (driven if isinstance(driven, list) else spec.scenes)}
        for r in rows:
            per_scene[str(r.get("scene"))] = per_scene.get(str(r.get("scene")), 0) + 1
        if any(n != wanted for n in per_scene.values()):
            counts = ", ".join(f"{k} {v}" for k, v in sorted(per_scene.items()))
            return f"holds {counts} episodes per scene where its protocol draws {wanted} each"
    return None


#: episode columns Table II computes with, and what each must hold
_EPISODE_NUMBERS = ("shortest_path", "path_length", "collisions", "steps")


def _check_episodes(rows: list[dict[str, Any]], pq_path: Path, run: Path) -> None:
    """A :class:`ReportError` for an episode row that the closed-loop engine cannot have written.

    Why: Table II reads ``success`` as a truth value and divides by path lengths, so a null success
    would count as a failure, a NaN length would make the run's SPL NaN, and a missing column would end
    the report in a KeyError; each would look like a measured number or a bug, not damaged input.
    """
    fix = f"rerun `hyperdcm-pipe eval online {run} --force` with the run's settings, or leave this run out"
    missing = [c for c in ("success", *_EPISODE_NUMBERS) if c not in rows[0]]
    if missing:
        raise ReportError(f"{pq_path}: columns {', '.join(missing)} missing; {fix}")
    for i, r in enumerate(rows):
        bad = [] if isinstance(r["success"], bool) else ["success"]
        for c in _EPISODE_NUMBERS:
            v = r[c]
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
                bad.append(c)
        if not bad and r["shortest_path"] <= 0:
            bad.append("shortest_path")
        if bad:
            shown = ", ".join(f"{c} = {r[c]!r}" for c in bad)
            raise ReportError(f"{pq_path}: episode row {i} has {shown}, which the closed-loop engine never writes; {fix}")


def load_run(path: Path) -> RunRecord:
    """One run directory: its spec, result rows, predictions and online episodes (whichever exist)."""
    run_dir = RunDir(path)
    if not run_dir.spec_path.is_file():
        raise ReportError(f"{path}: not a training run directory (no run.json); pass directories under <store>/runs/")
    spec, version = _read_spec(run_dir)
    rows = _read_parquet_rows(run_dir.results_parquet, "results table") if run_dir.results_parquet.is_file() else []
    if rows:
        missing = [c for c in RESULT_COLUMNS if c not in rows[0]]
        if missing:
            raise ReportError(f"{run_dir.results_parquet}: columns {', '.join(missing)} missing; was it written by this version's trainer?")
        _check_types(rows, run_dir.results_parquet)
        _check_layout(rows, spec.scenes, run_dir.results_parquet)
        rows = undefined_as_none(rows)
    preds = _read_parquet_rows(run_dir.predictions_parquet, "predictions table") if run_dir.predictions_parquet.is_file() else []
    online, note = _load_online(run_dir.path, spec, run_dir.run_id)
    return RunRecord(
        path=run_dir.path, run_id=run_dir.run_id, spec=spec, rows=rows, predictions=preds, online=online, online_note=note,
        trainer_version=version, machines=read_machines(run_dir.path),
    )


def _read_spec(run_dir: RunDir) -> tuple[RunSpec, str]:
    """The run's spec and the trainer version that wrote it (``?`` when run.json predates the field)."""
    try:
        spec = run_dir.spec()  # its own error for a file that is no JSON or lacks a key
        raw = json.loads(run_dir.spec_path.read_text())
        version = raw["spec"].get("trainer_version", UNKNOWN_VERSION)
    except (AttributeError, TypeError, KeyError, ValueError, OverflowError, RecursionError) as exc:
        raise ReportError(f"{run_dir.spec_path}: not a run spec ({type(exc).__name__}: {exc}); leave this run out, or retrain it") from None
    if not isinstance(spec.scenes, tuple) or not spec.scenes or not all(isinstance(x, str) for x in spec.scenes):
        raise ReportError(f"{run_dir.spec_path}: spec.scenes is {list(spec.scenes)!r}, not a list of scene ids; leave this run out, or retrain it")
    if not isinstance(spec.method, str) or not all(isinstance(x, dict) for x in (spec.policy, spec.train, spec.method_config)):
        raise ReportError(f"{run_dir.spec_path}: spec.method, policy, train or method_config has the wrong type; leave this run out, or retrain it")
    return spec, str(version)


def _config_signature(spec: RunSpec) -> dict[str, Any]:
    """What must agree for two runs to be seeds of one variant: everything but the seed."""
    return {
        "preset": spec.preset,
        "policy": spec.policy,
        "train": spec.train,
        "method": spec.method_config,
        "inputs": spec.inputs,
    }


def flatten_settings(d: Any, prefix: str = "") -> dict[str, Any]:
    """Nested settings as {dotted name: value}, e.g. {"engine.target_waypoint": 1}."""
    if isinstance(d, dict):
        out: dict[str, Any] = {}
        for k, v in d.items():
            out.update(flatten_settings(v, f"{prefix}.{k}" if prefix else str(k)))
        return out
    return {prefix: d}


def _variant_labels(signatures: list[dict[str, Any]]) -> list[str]:
    """For several variants of one method: the settings that differ, ``key=value`` (inputs by a short hash)."""
    flats = []
    for sig in signatures:
        flat = flatten_settings({k: v for k, v in sig.items() if k != "inputs"})
        flat["inputs"] = content_key(sig["inputs"])[:8]
        flats.append(flat)
    keys = sorted({k for f in flats for k in f})
    differ = [k for k in keys if len({json.dumps(f.get(k), sort_keys=True) for f in flats}) > 1]
    labels = []
    for f in flats:
        parts = [f"{k}={json.dumps(f.get(k)) if not isinstance(f.get(k), str) else f.get(k)}" for k in differ[:3]]
        if len(differ) > 3:
            parts.append(f"+{len(differ) - 3} more")
        labels.append(", ".join(parts))
    return labels


def how_runs_differ(a: RunSpec, b: RunSpec, ignore_method: Sequence[str] = ()) -> tuple[str, str]:
    """The settings that tell two runs of one method apart, as the report labels its variants.

    ``ignore_method``: method settings left out (the capacity sweep's ``memory_size``, which it varies);
    with any, the inputs are left out too (:func:`check_one_data_set` is the rule for those).
    """
    sigs = [_config_signature(a), _config_signature(b)]
    if ignore_method:
        sigs = [{**sig, "method": {k: v for k, v in sig["method"].items() if k not in ignore_method}, "inputs": {}} for sig in sigs]
    la, lb = _variant_labels(sigs)
    return la, lb


def settings_diff(groups: Sequence[MethodGroup]) -> list[str]:
    """The preset/policy/train fields whose values differ between ``groups`` (dotted names, sorted)."""
    return fields_that_differ([{"preset": g.runs[0].spec.preset, "policy": g.runs[0].spec.policy, "train": g.runs[0].spec.train} for g in groups])


def fields_that_differ(settings: Sequence[dict[str, Any]]) -> list[str]:
    """The fields of nested ``settings`` whose values differ between them (dotted names, sorted; absent counts as null)."""
    flats = [flatten_settings(s) for s in settings]
    keys = sorted({k for f in flats for k in f})
    return [k for k in keys if len({json.dumps(f.get(k), sort_keys=True, default=str) for f in flats}) > 1]


def check_one_trainer_version(records: Sequence[RunRecord]) -> None:
    """A :class:`ReportError` when ``records`` were written by more than one trainer version.

    Why: TRAINER_VERSION is bumped when the same spec would give other results, so averaging or pairing
    runs across it compares code versions, not methods.
    """
    versions: dict[str, list[str]] = {}
    for r in records:
        versions.setdefault(r.trainer_version, []).append(r.run_id)
    if len(versions) > 1:
        desc = "; ".join(f"version {v}: {', '.join(ids[:4])}{f' and {len(ids) - 4} more' if len(ids) > 4 else ''}" for v, ids in sorted(versions.items()))
        raise ReportError(
            f"runs were written by different trainer versions, whose numbers are not comparable ({desc}); pass the run "
            f"directories of one version only (this code writes version {TRAINER_VERSION}: rerun the older runs' "
            "`hyperdcm-pipe train` commands to train them with it)"
        )


def _same_data(a: RunRecord, b: RunRecord) -> bool:
    """Whether two runs read the same recordings: in every scene their input entries overlap.

    Every run reads its scenes' frames entries (content keys of the recordings under the decode settings);
    a method with embeddings reads those entries too, and more. A scene a run recorded no inputs for
    (a run.json older than the field) is taken to agree.
    """
    for scene in a.spec.scenes:
        mine, theirs = set(a.spec.inputs.get(scene, ())), set(b.spec.inputs.get(scene, ()))
        if mine and theirs and not mine & theirs:
            return False
    return True


def check_one_data_set(records: Sequence[RunRecord]) -> None:
    """A :class:`ReportError` when ``records`` were trained on different recordings (or decode settings).

    Why: two study variants (say hierarchical and flat scenes) share one store and one set of scene names,
    so a report of the whole store would rank and pair a method on one set of worlds against another
    method on the other, each row labelled by nothing but a hash.
    """
    sets: list[list[RunRecord]] = []
    for r in records:
        joined = [g for g in sets if any(_same_data(r, o) for o in g)]
        sets = [g for g in sets if all(g is not j for j in joined)] + [[r, *(x for g in joined for x in g)]]
    if len(sets) > 1:
        desc = "; ".join(
            f"set {i}: {', '.join(r.run_id for r in g[:3])}{f' and {len(g) - 3} more' if len(g) > 3 else ''}" for i, g in enumerate(sets, 1)
        )
        raise ReportError(
            f"runs were trained on different recordings (in some scene their input entries share nothing), so their "
            f"numbers are not comparable ({desc}); report each set separately by passing its run directories"
        )


def build_study(records: Sequence[RunRecord]) -> Study:
    """Check the rules of the module docstring and group the complete runs."""
    if not records:
        raise ReportError("no runs given; pass run directories under <store>/runs/ (or <store>/runs itself)")
    orders: dict[tuple[str, ...], list[str]] = {}
    # a run that stopped before finishing (e.g. refused before its first stage) goes to the list of
    # incomplete runs whatever its order: only runs whose numbers share a table must share an order
    finished = [r for r in records if r.complete] or list(records)
    for r in finished:
        orders.setdefault(tuple(r.spec.scenes), []).append(r.run_id)
    if len(orders) > 1:
        desc = "; ".join(f"{','.join(o)}: {', '.join(ids)}" for o, ids in orders.items())
        raise ReportError(f"runs were trained in different scene orders and cannot share a table ({desc}); report each order separately")
    scenes = next(iter(orders))
    check_one_trainer_version(records)
    complete = [r for r in records if r.complete]
    incomplete = [r for r in records if not r.complete]
    check_one_data_set(complete)  # an unfinished run of other data only lands in the list of incomplete runs
    if not complete:
        desc = ", ".join(f"{r.run_id} ({len(r.stages_done)}/{len(scenes)} stages)" for r in records)
        raise ReportError(
            f"no run has finished all {len(scenes)} stages yet: {desc}; rerun each run's `hyperdcm-pipe train` command "
            "to resume it, then report again"
        )
    by_method: dict[str, dict[str, list[RunRecord]]] = {}
    sigs: dict[str, dict[str, dict[str, Any]]] = {}
    for r in complete:
        sig = _config_signature(r.spec)
        key = content_key(sig)
        by_method.setdefault(r.method, {}).setdefault(key, []).append(r)
        sigs.setdefault(r.method, {})[key] = sig
    groups: list[MethodGroup] = []
    for method, variants in by_method.items():
        keys = list(variants)
        labels = _variant_labels([sigs[method][k] for k in keys]) if len(keys) > 1 else [""]
        for k, label in zip(keys, labels):
            runs = sorted(variants[k], key=lambda r: r.seed)
            for a, b in zip(runs, runs[1:]):
                if a.seed == b.seed:
                    raise ReportError(
                        f"runs {a.run_id} and {b.run_id} are the same method, settings and seed {a.seed}; pass only one of them"
                    )
            groups.append(MethodGroup(method, label, runs))
    groups.sort(key=lambda g: (method_rank(g.method), g.method, g.variant))
    return Study(scenes=tuple(scenes), groups=groups, incomplete=incomplete)


def load_study(paths: Sequence[Path]) -> Study:
    """Expand, load and group: the single entry point of this module."""
    return build_study([load_run(p) for p in expand_paths(paths)])


def memory_summary(run: RunRecord) -> tuple[dict[str, Any] | None, str | None]:
    """The replay memory after the last stage (``training.memory_view``), or why there is none.

    Needs torch to read the checkpoint; without it the figure is skipped with a note.
    """
    path = run.final_checkpoint()
    if path is None:
        return None, f"{run.run_id}: no final checkpoint in {RunDir(run.path).checkpoints}"
    try:
        from training.checkpoint import load_checkpoint
        from training.memory_view import memory_from_checkpoint
    except ImportError as exc:
        return None, f"{run.run_id}: reading checkpoints needs torch ({exc})"
    try:
        return memory_from_checkpoint(load_checkpoint(path), run.spec, path), None
    except Exception as exc:  # a damaged or foreign checkpoint must not stop the report
        return None, f"{run.run_id}: {path.name} unreadable ({type(exc).__name__}: {exc})"
