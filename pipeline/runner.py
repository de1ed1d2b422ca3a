"""Plan and run stages over the units (recordings) of scenes.

Planning computes every key bottom-up without running anything: a node is a
HIT when its entry is committed, otherwise a MISS with the reason found by
comparing with the latest entry built for the same stage and unit. Running
executes the MISS nodes in dependency order under the store's per-key locks.
"""

from __future__ import annotations

import hashlib
import shutil
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, Protocol

from pydantic import ValidationError

from pipeline.config import LoadedConfig, format_validation_error
from pipeline.errors import ConfigError, CorruptEntryError, SourceError, StoreError
from pipeline.executors import Executor, LocalExecutor
from pipeline.filehash import FileDigests
from pipeline.keys import entry_key
from pipeline.registry import StageRegistry
from pipeline.stage import NullProgress, Progress, SourceFile, StageConfig, StageContext, StageReport, Unit
from pipeline.store import ArtifactStore, Entry, RebuildMark, open_store

Status = Literal["HIT", "MISS"]
#: why a planned entry that has no earlier version is built
NOT_BUILT = "not built yet"


@dataclass
class PlanNode:
    stage: str
    unit: Unit
    config: StageConfig
    config_dict: dict[str, Any]  # the keyed part of the resolved config
    inputs: dict[str, PlanNode]
    source: SourceFile | None
    key: str
    extras: dict[str, Any] = field(default_factory=dict)
    status: Status = "MISS"
    reason: str = ""
    entry: Entry | None = None
    #: build over the committed entry (--force, or marked by ``cache verify``) instead of reusing it
    replace: bool = False
    #: ``cache verify`` marked the key: it was built from a damaged entry; cleared once rebuilt
    marked: bool = False

    @property
    def label(self) -> str:
        return f"{self.stage}[{self.unit.scene}:{self.unit.recording}]"


@dataclass
class Plan:
    nodes: list[PlanNode]  # dependency order
    targets: list[str]

    def misses(self) -> list[PlanNode]:
        return [n for n in self.nodes if n.status == "MISS"]


class RunEvents(Protocol):
    """What the runner tells its caller; the CLI draws it, tests record it."""

    def stage_started(self, node: PlanNode) -> Progress: ...

    def stage_finished(self, node: PlanNode, entry: Entry, seconds: float, reused: bool) -> None: ...

    def warning(self, node: PlanNode, message: str) -> None: ...


class QuietEvents:
    def stage_started(self, node: PlanNode) -> Progress:
        return NullProgress()

    def stage_finished(self, node: PlanNode, entry: Entry, seconds: float, reused: bool) -> None:
        pass

    def warning(self, node: PlanNode, message: str) -> None:
        pass


@dataclass
class RunSummary:
    computed: list[PlanNode] = field(default_factory=list)
    reused: list[PlanNode] = field(default_factory=list)  # committed meanwhile by another process
    hits: list[PlanNode] = field(default_factory=list)


def _diff(old: Any, new: Any, path: str = "") -> list[str]:
    if isinstance(old, dict) and isinstance(new, dict):
        out = []
        for k in sorted(set(old) | set(new)):
            out += _diff(old.get(k, "<unset>"), new.get(k, "<unset>"), f"{path}.{k}" if path else k)
        return out
    return [] if old == new else [f"{path}: {_shown(old)} -> {_shown(new)}"]


def _shown(value: Any, limit: int = 60) -> str:
    """A setting's value for the plan's one-line reason: a whole settings table (a backend's, say) is counted, not printed."""
    if isinstance(value, dict):
        return f"{{{len(value)} settings}}"
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 1] + "…"


class Runner:
    def __init__(
        self,
        config: LoadedConfig,
        store: ArtifactStore,
        registry: StageRegistry,
        digests: FileDigests | None = None,
        executor: Executor | None = None,
    ) -> None:
        self.config = config
        self.store = store
        self.registry = registry
        self.digests = digests or FileDigests()
        # where MISS entries are computed; keys, locks and commits stay here
        self.executor: Executor = executor or LocalExecutor()
        self._configs: dict[tuple[str, str], tuple[StageConfig, dict[str, Any]]] = {}
        self._latest_cache: dict[str, list[Entry]] = {}

    # ---- configs --------------------------------------------------------
    def stage_config(
        self, name: str, scene: str | None = None, recording: str | None = None
    ) -> tuple[StageConfig, dict[str, Any]]:
        """A stage's validated config: the project's, or one unit's with its scene/recording tables on top."""
        stage = self.registry.stage(name)
        settings = self.config.stage_settings(name, scene, recording, stage.config_model)
        cache_key = (name, repr(sorted(settings.items())))
        if cache_key not in self._configs:
            try:
                cfg = stage.config_model.model_validate(settings)
            except ValidationError as exc:
                field = str(exc.errors()[0]["loc"][0]) if exc.errors() and exc.errors()[0]["loc"] else None
                where = f"stages.{name}" if scene is None else self.config.settings_origin(name, scene, recording, field)
                raise ConfigError(format_validation_error(exc, self.config.where, where, origin=self.config.override_of)) from None
            resolved = stage.at_project(cfg, self.config.base_dir)
            self._configs[cache_key] = (resolved, stage.keyed_config(resolved, cfg.keyed_dump()))
        return self._configs[cache_key]

    def resolved_configs(self) -> dict[str, dict[str, Any]]:
        return {name: self.stage_config(name)[0].model_dump(mode="json") for name in self.registry.names}

    # ---- planning -------------------------------------------------------
    def _source(self, path: Path) -> SourceFile:
        try:
            digest, size = self.digests.tree_digest(path) if path.is_dir() else self.digests.digest(path)
        except OSError as exc:  # an unreadable recording is the input's fault (exit 3), not the store's
            raise SourceError(
                f"{exc.filename or path}: cannot read the recording ({exc.strerror or exc}); "
                "give this user read access or drop it from the scene's recordings"
            ) from None
        return SourceFile(path=path, digest=digest, size=size)

    def plan(self, target: str | Sequence[str], scenes: Sequence[str] | None = None, force: bool = False) -> Plan:
        names = [target] if isinstance(target, str) else list(target)
        wanted = [s for name in names for s in self.registry.resolve_target(name)]
        order = self.registry.upstream_order(wanted)
        nodes: list[PlanNode] = []
        marks = self.store.rebuild_marks()
        for scene in self.config.scene_ids(scenes):
            for label, path in self.config.recordings(scene):
                unit = Unit(scene=scene, recording=label)
                built: dict[str, PlanNode] = {}
                source: SourceFile | None = None
                for name in order:
                    stage = self.registry.stage(name)
                    cfg, cfg_dict = self.stage_config(name, scene, label)
                    inputs = {dep: built[dep] for dep in stage.inputs}
                    if stage.reads_source and source is None:
                        source = self._source(path)
                    src = source if stage.reads_source else None
                    extras = stage.key_extras(cfg)
                    if "scene" in stage.output.column_names:  # its rows name the scene: one entry per scene
                        extras = {**extras, "scene": scene}
                    key = entry_key(
                        stage=name,
                        code_version=stage.version,
                        config=cfg_dict,
                        schema_version=stage.output.version,
                        input_keys={d: n.key for d, n in inputs.items()},
                        source_digest=src.digest if src else None,
                        extras=extras,
                    )
                    node = PlanNode(name, unit, cfg, cfg_dict, inputs, src, key, extras=extras)
                    self._classify(node, force=force and name in wanted, mark=marks.get(key))
                    built[name] = node
                    nodes.append(node)
        return Plan(nodes=nodes, targets=wanted)

    def _classify(self, node: PlanNode, force: bool, mark: RebuildMark | None = None) -> None:
        node.marked = mark is not None
        try:
            node.entry = self.store.get(node.stage, node.key)
        except CorruptEntryError as exc:  # quarantined when rebuilt, not while only planning
            node.status, node.reason = "MISS", f"damaged entry ({exc})"
            return
        if force:
            node.status, node.reason, node.replace = "MISS", "forced (--force)", True
            return
        if node.entry is not None and mark is not None:  # sound bytes, possibly computed from damage
            node.status, node.replace = "MISS", True
            node.reason = f"built from damaged {mark.source[:12]} (marked by `cache verify`)"
            return
        if node.entry is not None:
            node.status, node.reason = "HIT", ""
            return
        node.status, node.reason = "MISS", self._why_new(node)

    def _why_new(self, node: PlanNode) -> str:
        # an input that was never built either has not "changed": on a fresh store every stage is just new
        upstream_new = [n.stage for n in node.inputs.values() if n.status == "MISS" and n.reason != NOT_BUILT]
        previous = self._latest_for(node)
        if previous is None:
            return f"new input ({', '.join(upstream_new)} changed)" if upstream_new else NOT_BUILT
        m = previous.manifest
        reasons = []
        stage = self.registry.stage(node.stage)
        if m.get("code_version") != stage.version:
            reasons.append(f"new code version ({m.get('code_version')} -> {stage.version})")
        if m.get("schema", {}).get("version") != stage.output.version:
            reasons.append(f"new schema version ({m.get('schema', {}).get('version')} -> {stage.output.version})")
        changes = _diff(m.get("config", {}), node.config_dict) + _diff(m.get("extras", {}), node.extras)
        if changes:
            reasons.append("new config (" + "; ".join(changes) + ")")
        old_inputs = m.get("inputs", {})
        changed_inputs = [d for d, n in node.inputs.items() if old_inputs.get(d) != n.key]
        if changed_inputs:
            reasons.append(f"new input ({', '.join(changed_inputs)})")
        if node.source and (m.get("source") or {}).get("digest") != node.source.digest:
            reasons.append("new recording content")
        return "; ".join(reasons) or NOT_BUILT

    def _latest_for(self, node: PlanNode) -> Entry | None:
        if node.stage not in self._latest_cache:
            self._latest_cache[node.stage] = [
                e for e in self.store.iter_entries(node.stage) if isinstance(e, Entry)
            ]
        same = [
            e
            for e in self._latest_cache[node.stage]
            if e.manifest.get("unit") == {"scene": node.unit.scene, "recording": node.unit.recording}
        ]
        return max(same, key=lambda e: e.manifest.get("created", "")) if same else None

    def scene_summaries(self, plan: Plan) -> list[str]:
        """Each stage's :meth:`Stage.scene_summary` over the plan's built entries, per scene."""
        by: dict[tuple[str, str], list[dict[str, Any]]] = {}
        for node in plan.nodes:
            if node.entry is not None:
                by.setdefault((node.unit.scene, node.stage), []).append(dict(node.entry.stats))
        lines = []
        for (scene, stage), reports in by.items():
            line = self.registry.stage(stage).scene_summary(reports)
            if line:
                lines.append(f"scene {scene}: {stage}: {line}")
        return self._same_content(plan) + lines

    @staticmethod
    def _same_content(plan: Plan) -> list[str]:
        """A line per recording whose bytes another recording of its scene already has: one recording under two names."""
        first: dict[tuple[str, str], str] = {}
        lines = []
        for node in plan.nodes:
            if node.source is None:
                continue
            twin = first.setdefault((node.unit.scene, node.source.digest), node.unit.recording)
            if twin != node.unit.recording:
                lines.append(
                    f"scene {node.unit.scene}: recordings {twin} and {node.unit.recording} hold the same content: "
                    f"their entries are one, and `train` refuses the scene; remove one from scenes.{node.unit.scene}.recordings"
                )
        return lines

    # ---- running --------------------------------------------------------
    def run(self, plan: Plan, events: RunEvents | None = None, executor: Executor | None = None) -> RunSummary:
        """Build the plan's MISS nodes on ``executor`` (default: the runner's)."""
        events = events or QuietEvents()
        executor = executor or self.executor
        summary = RunSummary()
        self._pin_project(plan)
        if not plan.misses():  # nothing will be read: no lease (and a read-only store serves a cached run)
            summary.hits.extend(plan.nodes)
            return summary
        # The lease keeps a concurrent `cache gc` (another config, --grace 0) off every entry this run
        # reads or writes; entries planned as HIT are looked up again once it names them.
        with self.store.lease([n.key for n in plan.nodes], holder=f"run {','.join(plan.targets)}", kind="write"):
            done: dict[str, PlanNode] = {}  # two recordings of one content share their keys: built once here
            for node in plan.nodes:
                if node.status == "HIT" and self._gone(node):
                    node.status, node.reason, node.entry = "MISS", "removed while planning (cache gc)", None
                twin = done.get(node.key)
                if node.status != "HIT" and twin is not None and twin.entry is not None and not node.replace:
                    node.entry, node.status, node.reason = twin.entry, "HIT", f"same content as {twin.label}"
                if node.status == "HIT":
                    summary.hits.append(node)
                else:
                    self._build(node, events, summary, executor)
                done.setdefault(node.key, node)
        return summary

    @property
    def project_pin_prefix(self) -> str:
        """What the names of the pins this project's runs write start with (one project: one config file).

        Two projects may share a store: each `run` pins its plan's keys under the project's name, so
        that `cache gc` from another project keeps them; gc from this project leaves these pins out and
        keeps what its current config reaches.
        """
        where = str(self.config.project_file.absolute())
        return f"project-{hashlib.sha256(where.encode('utf-8', 'surrogateescape')).hexdigest()[:16]}-"

    def _pin_project(self, plan: Plan) -> None:
        """Pin the plan's keys per scene, targets and ``--set`` overrides (each keeps its own entries)."""
        # one pin per target too: `run numbers` after `run total` must not release what only total reads
        what = "\n".join([*self.config.stage_overrides, "--", *sorted(plan.targets)])
        variant = hashlib.sha256(what.encode("utf-8", "surrogateescape")).hexdigest()[:8]
        by_scene: dict[str, set[str]] = {}
        for node in plan.nodes:
            by_scene.setdefault(node.unit.scene or "project", set()).add(node.key)
        for scene, keys in by_scene.items():
            try:
                self.store.pin(f"{self.project_pin_prefix}{variant}-{scene}", keys)
            except (OSError, StoreError):
                pass  # a reader without write access: it builds nothing and cannot collect either

    def _gone(self, node: PlanNode) -> bool:
        try:
            return self.store.get(node.stage, node.key) is None
        except CorruptEntryError:
            return True

    def _build(self, node: PlanNode, events: RunEvents, summary: RunSummary, executor: Executor) -> None:
        forced = node.replace
        with self.store.lock(node.key):
            try:
                existing = self.store.get(node.stage, node.key)
            except CorruptEntryError:
                self.store.quarantine(node.stage, node.key)
                existing = None
            if not forced:
                if existing is not None:  # another process committed it while we waited
                    node.entry, node.status = existing, "HIT"
                    summary.reused.append(node)
                    events.stage_finished(node, existing, 0.0, reused=True)
                    return
            self.store.clean_staging(node.key)
            staging = self.store.new_staging(node.key)
            try:
                entry, seconds = self._compute(node, staging, events, executor, replace=forced)
            except BaseException:
                shutil.rmtree(staging, ignore_errors=True)
                raise
            if node.marked:  # rebuilt from the inputs of this plan, which were read and checked
                self.store.clear_rebuild_mark(node.key)
        node.entry, node.status = entry, "HIT"
        summary.computed.append(node)
        events.stage_finished(node, entry, seconds, reused=False)

    def _compute(
        self, node: PlanNode, staging: Path, events: RunEvents, executor: Executor, replace: bool
    ) -> tuple[Entry, float]:
        stage = self.registry.stage(node.stage)
        inputs = {}
        for dep, dep_node in node.inputs.items():
            assert dep_node.entry is not None, f"{dep_node.label} must be built before {node.label}"
            inputs[dep] = dep_node.entry
        provenance = {
            "stage": node.stage,
            "key": node.key,
            "code_version": stage.version,
            "config": node.config_dict,
            "inputs": {d: n.key for d, n in node.inputs.items()},
            "extras": node.extras,
        }
        writer = self.store.open_writer(staging, stage.output_schema(node.config), provenance)
        report = StageReport()
        ctx = StageContext(
            config=node.config,
            unit=node.unit,
            inputs=inputs,
            source=node.source,
            report=report,
            progress=events.stage_started(node),
            shards=self.store.journal(node.key),
        )
        t0 = time.perf_counter()
        for batch in executor.run_stage(stage, ctx):
            writer.write(batch, node.stage)
        seconds = time.perf_counter() - t0
        for w in report.warnings:
            events.warning(node, w)
        manifest = {
            **provenance,
            "unit": {"scene": node.unit.scene, "recording": node.unit.recording},
            "source": (
                {"digest": node.source.digest, "size": node.source.size, "path": str(node.source.path)}
                if node.source
                else None
            ),
            "settings": node.config.model_dump(mode="json"),  # keyed and unkeyed, for provenance
            "report": report.as_dict(),
            "seconds": round(seconds, 3),
        }
        entry = self.store.commit(staging, writer, manifest, replace=replace, packages=stage.packages)
        assert ctx.shards is not None
        ctx.shards.clear()
        return entry, seconds


def make_runner(
    config: LoadedConfig,
    registry: StageRegistry,
    store: ArtifactStore | None = None,
    digests: FileDigests | None = None,
    executor: Executor | None = None,
) -> Runner:
    """A runner over ``store`` (opened with :func:`pipeline.store.open_store`); default: the store the config names."""
    if store is None:
        store = open_store(config.config.store, config.base_dir)
    return Runner(config, store, registry, digests, executor=executor)


EventsFactory = Callable[[], RunEvents]
