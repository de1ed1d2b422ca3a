"""The ``caption`` stage: decode's frames -> one caption per frame.

* Identical frames (same JPEG bytes, by sha256) are captioned once.
* Distinct frames are captioned ``shard_size`` at a time and every finished
  shard is written to the entry's shard journal at once, so a run killed
  after N of M frames keeps its work and the rerun captions only the rest.
* A frame the backend gives up on is stored with ``ok = False`` and an
  empty caption. When more than ``max_failed_fraction`` of the distinct
  frames failed, the stage stops with an error instead of committing; the
  journal keeps everything, and a rerun retries only the failed frames.

The stage follows the per-batch contract of :mod:`pipeline.batch`: the
driver finds the distinct frames still to caption and cuts them into shards;
``process`` captions one shard (on whichever executor runs it); ``finish``
journals each shard as it comes back and writes the rows.

The manifest records the backend, model id/revision (resolved commit for a
hub model, a fingerprint for a local folder) and prompt, plus counters:
``frames``, ``distinct_images``, ``duplicate_frames``, ``resumed`` (distinct
frames found in the journal), ``captioned`` (computed by this run),
``failed``, ``rejected`` (answers that repeated the prompt: failures), and
the quality counters of :mod:`stages.caption.quality`.
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterator
from dataclasses import dataclass
from functools import cache
from typing import TYPE_CHECKING, Any

from pipeline.batch import BatchJob, BatchResults, BatchStage
from pipeline.errors import BackendError
from pipeline.stage import InputTable, StageContext
from schemas.captions import CAPTIONS
from schemas.frame_ref import FRAME_REF_COLUMNS
from stages.caption.backends.base import CaptionBackend
from stages.caption.config import CaptionConfig
from stages.caption.quality import SHARES, caption_quality
from stages.llm_client.prompt_echo import PromptEcho
from stages.llm_client.resumable import KeyedWork, configured_info

if TYPE_CHECKING:
    import pyarrow as pa


@cache
def shard_schema() -> pa.Schema:
    """What one journal row holds."""
    import pyarrow as pa

    return pa.schema(
        [
            pa.field("image_sha256", pa.string(), nullable=False),
            pa.field("caption", pa.string(), nullable=False),
            pa.field("ok", pa.bool_(), nullable=False),
            # the model answered with its own prompt: a failure (ok = False), retried by a rerun
            pa.field("rejected", pa.bool_(), nullable=False),
        ]
    )


@cache
def work_schema() -> pa.Schema:
    """What the driver sends a worker: the distinct frames of one shard."""
    import pyarrow as pa

    return pa.schema([pa.field("image_sha256", pa.string(), nullable=False), pa.field("image", pa.binary(), nullable=False)])

READ_BATCH = 256
WRITE_BATCH = 4096


@dataclass
class _Worker:
    """A backend and the echo test of its prompt (None for a backend without one)."""

    backend: CaptionBackend
    echoes: PromptEcho | None
    rejected: int = 0


@dataclass
class _Plan:
    refs: dict[str, list[Any]]
    digests: list[str]
    distinct: int
    work: KeyedWork


class CaptionStage(BatchStage[CaptionConfig]):
    name = "caption"
    version = "2"
    config_model = CaptionConfig
    inputs = ("decode",)
    output = CAPTIONS
    packages = ("opencv-python-headless", "numpy", "torch", "transformers")

    @classmethod
    def scene_summary(cls, reports: list[dict[str, Any]]) -> str | None:
        return SHARES.summary(reports)

    def key_extras(self, config: CaptionConfig) -> dict[str, Any]:
        if config.backend not in ("transformers", "vllm"):
            return {}
        from stages.llm_client.hf import local_model_extras

        return local_model_extras(config.active.model)

    def make_backend(self, config: CaptionConfig) -> CaptionBackend:
        """The backend the config selects (tests override this to count calls)."""
        from stages.caption.backends import make_backend

        return make_backend(config)

    # ---- driver side --------------------------------------------------------
    def chunk_rows(self, config: CaptionConfig, requested: int | None) -> int:
        if config.backend == "vllm":  # one ray.data.llm job (one engine start) per shard
            return config.vllm.job_size
        return requested or config.shard_size

    def distributed(self, config: CaptionConfig) -> bool:
        return config.backend != "vllm"

    def prepare(self, ctx: StageContext[CaptionConfig], chunk_rows: int) -> BatchJob:
        frames = ctx.inputs["decode"]
        report = ctx.report
        # pass 1: frame refs and image digests (images are not kept)
        refs: dict[str, list[Any]] = {c: [] for c in FRAME_REF_COLUMNS}
        digests: list[str] = []
        for batch in frames.iter_batches(columns=[*FRAME_REF_COLUMNS, "image"], batch_size=READ_BATCH):
            for c in FRAME_REF_COLUMNS:
                refs[c].extend(batch.column(c).to_pylist())
            digests.extend(hashlib.sha256(b).hexdigest() for b in batch.column("image").to_pylist())
        distinct = len(set(digests))
        work = KeyedWork(ctx.shards, shard_schema(), key="image_sha256", ok="ok")
        todo = {d for d in digests if work.needs(d)}
        report.count("frames", len(digests))
        report.count("distinct_images", distinct)
        report.count("duplicate_frames", len(digests) - distinct)
        report.count("resumed", distinct - len(todo))
        ctx.progress.set_total(len(todo))
        params: dict[str, Any] = {}
        if ctx.config.backend == "heuristic":
            platform = frames.stats.get("info", {}).get("platform") or {}
            decided = ctx.config.heuristic.for_footage(bool(platform), platform.get("scene_structure"))
            footage = decided.footage
            params["footage"] = footage
            params["scene_structure"] = decided.scene_structure
            report.info["footage"] = footage
            report.info["scene_structure"] = decided.scene_structure
            if footage == "other":
                report.warn(
                    "caption: the heuristic backend describes colour regions only on footage that is not the "
                    "simulator's (no platform metadata): no object names, no depth. For scene graphs of real objects "
                    "set caption.backend = \"transformers\" or \"openai\" (a vision-language model)"
                )
        return BatchJob(
            chunks=self._chunks(self._pending(frames, digests, todo), chunk_rows),
            result_schema=shard_schema(),
            params=params,
            state=_Plan(refs, digests, distinct, work),
        )

    @staticmethod
    def _chunks(pending: Iterator[tuple[str, bytes]], rows: int) -> Iterator[pa.RecordBatch]:
        import pyarrow as pa

        keys: list[str] = []
        images: list[bytes] = []
        for k, image in pending:
            keys.append(k)
            images.append(image)
            if len(keys) >= rows:
                yield pa.RecordBatch.from_pydict({"image_sha256": keys, "image": images}, schema=work_schema())
                keys, images = [], []
        if keys:
            yield pa.RecordBatch.from_pydict({"image_sha256": keys, "image": images}, schema=work_schema())

    def finish(self, ctx: StageContext[CaptionConfig], job: BatchJob, results: BatchResults) -> Iterator[pa.RecordBatch]:
        import pyarrow as pa

        cfg = ctx.config
        report = ctx.report
        plan: _Plan = job.state
        work, digests, distinct = plan.work, plan.digests, plan.distinct
        for shard in results:
            work.commit(shard.to_pylist())  # journalled at once: a crash keeps it
            ctx.progress.advance(shard.num_rows)
        # backend, model and prompt from the workers; as configured when the journal held everything
        report.info.update(results.info or configured_info(cfg))
        report.count("captioned", work.computed)
        failed = len(work.failed)
        rejected = sum(1 for r in work.failed.values() if r.get("rejected"))
        report.count("failed", failed)
        report.count("rejected", rejected)
        if failed:
            share = failed / max(distinct, 1)
            last = report.info.get("last_error", "")
            msg = f"caption: {failed} of {distinct} distinct frames failed" + (f" (last error: {last})" if last else "")
            if rejected:
                msg += f"; {rejected} of them because the model answered with its own prompt"
            if share > cfg.max_failed_fraction:
                raise BackendError(
                    f"{msg}, more than stages.caption.max_failed_fraction = {cfg.max_failed_fraction:g}; finished "
                    "captions are kept, so rerunning retries only the failed frames (or raise the limit to accept them)"
                )
            report.warn(f"{msg}; stored with ok = false and an empty caption")

        for warning in caption_quality(digests, work, report, cfg.quality_warn_above):
            report.warn(warning)
        refs = plan.refs
        n = len(digests)
        for start in range(0, n, WRITE_BATCH):
            stop = min(n, start + WRITE_BATCH)
            rows = [work.done.get(d) or work.failed[d] for d in digests[start:stop]]
            yield pa.RecordBatch.from_pydict(
                {
                    **{c: refs[c][start:stop] for c in FRAME_REF_COLUMNS},
                    "image_sha256": digests[start:stop],
                    "caption": [r["caption"] for r in rows],
                    "ok": [r["ok"] for r in rows],
                },
                schema=CAPTIONS.arrow,
            )

    @staticmethod
    def _pending(frames: InputTable, digests: list[str], todo: set[str]) -> Iterator[tuple[str, bytes]]:
        """(digest, JPEG bytes) of the distinct frames still to caption, in first-seen order,
        reading only image batches that hold one."""
        row = 0
        seen: set[str] = set()
        for batch in frames.iter_batches(columns=["image"], batch_size=READ_BATCH):
            n = batch.num_rows
            if any(d in todo for d in digests[row : row + n]):
                images = batch.column("image")
                for i in range(n):
                    d = digests[row + i]
                    if d in todo and d not in seen:
                        seen.add(d)
                        yield d, images[i].as_py()
            row += n

    # ---- worker side --------------------------------------------------------
    def setup(self, config: CaptionConfig, params: dict[str, Any]) -> _Worker:
        decided = {k: params[k] for k in ("footage", "scene_structure") if k in params}
        if decided:  # 'auto' decided per recording in prepare
            heuristic = config.heuristic.model_copy(update=decided)
            config = config.model_copy(update={"heuristic": heuristic})
        prompt = getattr(config.active, "prompt", None)
        return _Worker(self.make_backend(config), PromptEcho(prompt) if prompt else None)

    def process(self, state: _Worker, batch: pa.RecordBatch) -> pa.RecordBatch:
        import pyarrow as pa

        images = batch.column("image").to_pylist()
        backend = state.backend
        captions = backend.caption_batch(images)
        if len(captions) != len(images):
            raise BackendError(f"caption backend {backend.name} returned {len(captions)} captions for {len(images)} images")
        echoed = [c is not None and state.echoes is not None and state.echoes(c) for c in captions]
        state.rejected += sum(echoed)
        return pa.RecordBatch.from_pydict(
            {
                "image_sha256": batch.column("image_sha256"),
                "caption": ["" if e else (c or "") for c, e in zip(captions, echoed)],
                "ok": [c is not None and not e for c, e in zip(captions, echoed)],
                "rejected": echoed,
            },
            schema=shard_schema(),
        )

    def batch_info(self, state: _Worker) -> dict[str, Any]:
        return {**state.backend.describe_info(), "echoed_captions": state.rejected}

    def teardown(self, state: _Worker) -> None:
        state.backend.close()
