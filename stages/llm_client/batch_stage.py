"""What the caption and triples stages share: deduplicated inputs, answered shard by shard by a backend
from the config's table, journalled as they come back.

Both follow the per-batch contract of :mod:`pipeline.batch`. The driver finds
the distinct inputs still to answer (a frame's image digest, a caption's
digest) and cuts them into shards; ``process`` answers one shard on whichever
executor runs it; ``finish`` journals each shard as it comes back
(:class:`~stages.llm_client.resumable.KeyedWork`, so a crash keeps it), stops
with an error when more than ``max_failed_fraction`` of the distinct inputs
failed, and writes the rows. A stage adds what it answers and how its rows
look; the backend table (:class:`~stages.llm_client.selection.BackendSpec`)
says which backend builds, whose model enters the key and which runs its own
cluster.
"""

from __future__ import annotations

import re
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar

from pipeline.batch import BatchResults, BatchStage
from pipeline.errors import BackendError
from pipeline.stage import ConfigT, StageContext
from stages.llm_client.prompt_echo import is_short
from stages.llm_client.quality_shares import QualityShares
from stages.llm_client.resumable import KeyedWork, configured_info

from stages.llm_client.selection import BackendSpec

if TYPE_CHECKING:
    import pyarrow as pa

#: what a local model folder's path reads as in the key; its files' fingerprint stands beside it
LOCAL_MODEL_IN_KEY = "<local model folder: see model_fingerprint>"
WRITE_BATCH = 4096
#: a hub revision that names one commit (a branch or tag can move)
_COMMIT = re.compile(r"[0-9a-f]{40}")


def served_model(info: dict[str, Any]) -> str | None:
    """The model a backend's server said it answered as (``describe_info()["served"]``); None without a server."""
    model = info.get("served", {}).get("model")
    return None if model is None else str(model)


class LLMBatchStage(BatchStage[ConfigT]):
    """Base of a stage whose config is an :class:`~stages.llm_client.batch_config.LLMBatchConfig`."""

    #: the journal rows' column naming the input they answer
    item_key: ClassVar[str]
    #: the entry's quality shares (one summary line per scene)
    shares: ClassVar[QualityShares]
    #: the counter of inputs this run answered
    computed_counter: ClassVar[str]
    #: placeholders of the prompt filled per request (not instructions a model could echo)
    prompt_slots: ClassVar[tuple[str, ...]] = ()

    @classmethod
    def scene_summary(cls, reports: list[dict[str, Any]]) -> str | None:
        return cls.shares.summary(reports)

    @classmethod
    def with_backends(cls, *backends: BackendSpec) -> type[LLMBatchStage[Any]]:
        """This stage with ``backends`` added to its config's table: what a project plugin registers
        (``STAGE_SPECS``) to bring its own backend without editing this package."""
        config = cls.config_model.with_backends(cls.config_model.__name__, cls.__module__, backends)
        return type(cls.__name__, (cls,), {"config_model": config, "__module__": cls.__module__})

    def at_project(self, config: Any, base_dir: Path) -> Any:
        """A relative local model folder, resolved against the project (a hub id stays as it is)."""
        model = getattr(config.active, "model", None)
        if not config.spec.keyed_model or not isinstance(model, str) or not model or Path(model).expanduser().is_absolute():
            return config
        folder = base_dir / model
        if not (folder / "config.json").is_file():
            return config
        active = config.active.model_copy(update={"model": str(folder)})
        return config.model_copy(update={config.backend: active})

    def keyed_config(self, config: Any, keyed: dict[str, Any]) -> dict[str, Any]:
        """A local model folder enters the key by its files' fingerprint (:meth:`key_extras`), not its path:
        the same weights at /home/a/vlm and /data/vlm are one entry in a store the machines share."""
        if not config.spec.keyed_model:
            return keyed
        from stages.llm_client.hf import is_model_folder

        if not is_model_folder(config.active.model):
            return keyed
        backend = dict(keyed[config.backend], model=LOCAL_MODEL_IN_KEY)
        return {**keyed, config.backend: backend}

    def key_extras(self, config: Any) -> dict[str, Any]:
        extras = self._echo_extras(config)
        if config.spec.version > 1:
            extras["backend_version"] = config.spec.version
        if not config.spec.keyed_model:
            return extras
        from stages.llm_client.hf import local_model_extras

        return {**local_model_extras(config.active.model), **extras}

    def _echo_extras(self, config: Any) -> dict[str, Any]:
        """A prompt shorter than the echo test's run was never tested before (its echoes were stored as
        answers); only its entries get a new key, so every other entry stays valid instead of a version bump."""
        prompt = getattr(config.active, "prompt", None)
        if isinstance(prompt, str) and is_short(prompt, self.prompt_slots):
            return {"short_prompt_echo_test": 1}
        return {}

    def make_backend(self, config: Any) -> Any:
        """The backend the config selects (tests override this to count calls)."""
        return config.spec.load()(*self.backend_args(config))

    def backend_args(self, config: Any) -> tuple[Any, ...]:
        """What the selected backend's class is called with: its table, and whatever the stage adds."""
        return (config.active,)

    # ---- driver side --------------------------------------------------------
    def chunk_rows(self, config: Any, requested: int | None) -> int:
        if not config.spec.distributed:  # one ray.data.llm job (one engine start) per shard
            return int(config.active.job_size)
        return requested or config.shard_size

    def distributed(self, config: Any) -> bool:
        return bool(config.spec.distributed)

    def journal(self, ctx: StageContext[Any], schema: pa.Schema) -> KeyedWork:
        """The entry's journal of rows of ``schema``: what earlier runs of this key answered."""
        return KeyedWork(ctx.shards, schema, key=self.item_key, ok="ok")

    def per_recording(self, ctx: StageContext[Any], input_info: dict[str, Any]) -> dict[str, Any]:
        """The selected backend's settings decided from its input's manifest info (the workers' batch params)."""
        spec = ctx.config.spec
        if spec.per_recording is None:
            return {}
        decided: dict[str, Any] = spec.load(spec.per_recording)(ctx.config.active, input_info, ctx.report)
        return decided

    def collect(self, ctx: StageContext[Any], work: KeyedWork, results: BatchResults) -> tuple[int, int]:
        """Journal the shards as they come back and count them; (failed, rejected) distinct inputs."""
        report = ctx.report
        for shard in results:
            work.commit(shard.to_pylist())  # journalled at once: a crash keeps it
            ctx.progress.advance(shard.num_rows)
        # backend, model and prompt from the workers; as configured when the journal held everything
        report.info.update(results.info or configured_info(ctx.config))
        if work.resumed:
            # http_attempts, retried, schema_dropped and the like were counted by this run's backend only
            report.info["backend_counts_cover"] = f"this run's {work.computed} answers; {work.resumed} came from the journal"
        report.count(self.computed_counter, work.computed)
        failed = len(work.failed)
        rejected = sum(1 for r in work.failed.values() if r.get("rejected"))
        report.count("failed", failed)
        report.count("rejected", rejected)
        self._served_changes(ctx)
        self._mixed_models(ctx, work)
        self._unpinned_hub_model(ctx)
        return failed, rejected

    def _unpinned_hub_model(self, ctx: StageContext[Any]) -> None:
        """Warn when a hub id is not pinned to a commit: the key holds the id and revision as written, so
        new weights pushed (or downloaded) under that name would be served from these entries."""
        config = ctx.config
        model = getattr(config.active, "model", None)
        if not config.spec.keyed_model or not isinstance(model, str) or not model:
            return
        from stages.llm_client.hf import is_model_folder

        revision = getattr(config.active, "revision", None)
        if is_model_folder(model) or (isinstance(revision, str) and _COMMIT.fullmatch(revision)):
            return
        resolved = ctx.report.info.get("resolved_revision")
        pin = f" = \"{resolved}\"" if resolved else " to the commit it should use"
        ctx.report.count("unpinned_hub_model", 1)
        ctx.report.warn(
            f"{self.name}: stages.{self.name}.{config.backend}.model '{model}' is a hub id at revision "
            f"'{revision or 'main'}', not a commit: the entry's key would not change if other weights came under "
            f"that name, and they would be served these answers; pin stages.{self.name}.{config.backend}.revision{pin}"
        )

    def _mixed_models(self, ctx: StageContext[Any], work: KeyedWork) -> None:
        """Warn (counted) when the journal's answers name more than one served model: a run resumed after the
        server was restarted with another model under the same configured name would otherwise store both
        models' answers under a key that names one."""
        models: dict[str, int] = {}
        for row in work.done.values():
            m = row.get("served_model")
            if m is not None:
                models[m] = models.get(m, 0) + 1
        if len(models) < 2:
            return
        ranked = sorted(models.items(), key=lambda kv: (-kv[1], kv[0]))
        ctx.report.count("mixed_model_answers", sum(n for _, n in ranked[1:]))
        listed = ", ".join(f"'{m}' ({n})" for m, n in ranked)
        ctx.report.warn(
            f"{self.name}: the entry's answers came from {len(ranked)} served models: {listed}; an interrupted run "
            f"was resumed against a server serving another model. Serve one model (stages.{self.name}."
            f"{ctx.config.backend}.model) and rebuild with `hyperdcm-pipe run {self.name} --force`"
        )

    def _served_changes(self, ctx: StageContext[Any]) -> None:
        """Warn (counted) when the server named another model part-way through: the entry's key names one
        model, its rows would hold two models' answers with nothing to tell them apart."""
        report = ctx.report
        changes = report.info.get("served_model_changes")
        if not changes:
            return
        report.count("served_model_changes", int(changes))
        first = report.info.get("served", {}).get("model", "?")
        report.warn(
            f"{self.name}: {changes} answers came from model '{report.info.get('served_other_model', '?')}' after the "
            f"server had answered as '{first}': it changed models mid-run, so this entry mixes two models' answers; "
            f"serve one model (stages.{self.name}.{ctx.config.backend}.model) and rebuild it with "
            f"`hyperdcm-pipe run {self.name} --force`"
        )

    def judge_failures(self, ctx: StageContext[Any], failed: int, distinct: int, msg: str, stored: str, hint: str = "") -> None:
        """Stop when more than ``max_failed_fraction`` of the ``distinct`` inputs failed, else warn with ``msg``."""
        limit = ctx.config.max_failed_fraction
        if failed / max(distinct, 1) > limit:
            raise BackendError(
                f"{msg}: more than stages.{self.name}.max_failed_fraction = {limit:g} of them failed{hint}; finished "
                "work is kept, so rerunning retries only the failures (or raise the limit to accept them)"
            )
        ctx.report.warn(f"{msg}; stored {stored}")

    @staticmethod
    def write_rows(n: int, schema: pa.Schema, columns: Callable[[int, int], dict[str, Any]]) -> Iterator[pa.RecordBatch]:
        """The entry's ``n`` rows in batches; ``columns(start, stop)`` gives one batch's columns."""
        import pyarrow as pa

        for start in range(0, n, WRITE_BATCH):
            yield pa.RecordBatch.from_pydict(columns(start, min(n, start + WRITE_BATCH)), schema=schema)

    # ---- worker side --------------------------------------------------------
    @staticmethod
    def decided(config: Any, params: dict[str, Any]) -> Any:
        """``config`` with the selected backend's settings that ``per_recording`` decided."""
        if not params:
            return config
        return config.model_copy(update={config.backend: config.active.model_copy(update=params)})
