"""The ``caption`` stage: decode's frames -> one caption per frame.

* Identical frames (same JPEG bytes, by sha256) are captioned once.
* Distinct frames are captioned ``shard_size`` at a time and every finished
  shard is written to the entry's shard journal at once, so a run killed
  after N of M frames keeps its work and the rerun captions only the rest.
* A frame the backend gives up on is stored with ``ok = False`` and an
  empty caption. When more than ``max_failed_fraction`` of the distinct
  frames failed, the stage stops with an error instead of committing; the
  journal keeps everything, and a rerun retries only the failed frames.

The per-batch contract and the journal are those of every LLM-batch stage
(:mod:`stages.llm_client.batch_stage`); the items here are distinct frames.

The manifest records the backend, model id/revision (resolved commit for a
hub model, a fingerprint for a local folder) and prompt, plus counters:
``frames``, ``distinct_images``, ``duplicate_frames``, ``resumed`` (distinct
frames found in the journal), ``captioned`` (computed by this run),
``failed``, ``rejected`` (answers that repeated the prompt: failures), and
the quality counters of :mod:`stages.caption.quality`; with a model backend
also ``same_answer`` (distinct frames given the most common caption: a stuck
server gives them all one, :mod:`stages.llm_client.same_answer`) and
``served_model_changes``; ``mixed_model_answers`` when a resumed entry's journal holds
answers of more than one served model (the count outside the most common one).
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterator
from dataclasses import dataclass
from functools import cache
from typing import TYPE_CHECKING, Any

from pipeline.batch import BatchJob, BatchResults
from pipeline.errors import BackendError
from pipeline.stage import InputTable, StageContext
from schemas.captions import CAPTIONS
from schemas.frame_ref import FRAME_REF_COLUMNS
from stages.caption.backends.base import CaptionBackend
from stages.caption.config import CaptionConfig
from stages.caption.quality import SHARES, caption_quality
from stages.llm_client.batch_stage import LLMBatchStage, served_model
from stages.llm_client.prompt_echo import PromptEcho
from stages.llm_client.resumable import KeyedWork
from stages.llm_client.same_answer import same_answer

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
            # the model the server said answered (null: a backend without a server, or a journal from before
            # this column): a rerun that resumes against another model is then told apart
            pa.field("served_model", pa.string(), nullable=True),
        ]
    )


@cache
def work_schema() -> pa.Schema:
    """What the driver sends a worker: the distinct frames of one shard."""
    import pyarrow as pa

    return pa.schema([pa.field("image_sha256", pa.string(), nullable=False), pa.field("image", pa.binary(), nullable=False)])

READ_BATCH = 256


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


class CaptionStage(LLMBatchStage[CaptionConfig]):
    name = "caption"
    version = "2"
    config_model = CaptionConfig
    inputs = ("decode",)
    output = CAPTIONS
    packages = ("opencv-python-headless", "numpy", "torch", "transformers")
    item_key = "image_sha256"
    shares = SHARES
    computed_counter = "captioned"

    # ---- driver side --------------------------------------------------------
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
        work = self.journal(ctx, shard_schema())
        todo = {d for d in digests if work.needs(d)}
        report.count("frames", len(digests))
        report.count("distinct_images", distinct)
        report.count("duplicate_frames", len(digests) - distinct)
        report.count("resumed", distinct - len(todo))
        ctx.progress.set_total(len(todo))
        params = self.per_recording(ctx, frames.stats.get("info", {}))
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
        report = ctx.report
        plan: _Plan = job.state
        work, digests, distinct = plan.work, plan.digests, plan.distinct
        failed, rejected = self.collect(ctx, work, results)
        if failed:
            last = report.info.get("last_error", "")
            msg = f"caption: {failed} of {distinct} distinct frames failed" + (f" (last error: {last})" if last else "")
            if rejected:
                msg += f"; {rejected} of them because the model answered with its own prompt"
            self.judge_failures(ctx, failed, distinct, msg, "with ok = false and an empty caption")

        for warning in caption_quality(digests, work, report, ctx.config.quality_warn_above):
            report.warn(warning)
        if getattr(ctx.config.active, "prompt", None) is not None:  # a model answered; the heuristic repeats by design
            answers = [work.done[d]["caption"] for d in dict.fromkeys(digests) if d in work.done]
            fix = (
                f"check the server or model (stages.caption.{ctx.config.backend}) and rebuild with "
                "`hyperdcm-pipe run caption --force`"
            )
            stuck = same_answer("caption", answers, "frames", fix, report)
            if stuck:
                report.warn(stuck)
        refs = plan.refs

        def columns(start: int, stop: int) -> dict[str, Any]:
            rows = [work.done.get(d) or work.failed[d] for d in digests[start:stop]]
            return {
                **{c: refs[c][start:stop] for c in FRAME_REF_COLUMNS},
                "image_sha256": digests[start:stop],
                "caption": [r["caption"] for r in rows],
                "ok": [r["ok"] for r in rows],
            }

        yield from self.write_rows(len(digests), CAPTIONS.arrow, columns)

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
        config = self.decided(config, params)  # e.g. the heuristic's 'auto' footage, decided per recording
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
                "served_model": [served_model(backend.describe_info())] * len(images),
            },
            schema=shard_schema(),
        )

    def batch_info(self, state: _Worker) -> dict[str, Any]:
        return {**state.backend.describe_info(), "echoed_captions": state.rejected}

    def teardown(self, state: _Worker) -> None:
        state.backend.close()
