"""The ``triples`` stage: captions -> (subject, predicate, object) triples per frame.

Identical captions are read once (heuristic captions repeat a lot; LLM
calls cost). Work goes in journal shards like the caption stage, so an LLM
backend resumes after a crash. Per frame:

* a caption that failed upstream (``ok = False``): no triples, ``parsed = False``
  (counted as ``caption_failed``);
* an answer that cannot be read even after the retry: no triples,
  ``parsed = False`` (counted as ``unparsed``);
* otherwise the triples (possibly none), ``parsed = True``.

* an answer that only echoes the prompt or its placeholders, twice: a
  failure like no answer (``rejected``, see :mod:`stages.triples.answer_checks`);

Counters: ``frames``, ``distinct_captions``, ``resumed``, ``computed``,
``unparsed``, ``caption_failed``, ``failed`` (no usable answer from the
backend), ``rejected`` (of those, echoes), ``triples`` (total rows'
triples), and the quality counters of :mod:`stages.triples.quality`
(``unknown_predicates``: stored triples outside the vocabulary, kept as
written; ``unfounded_answers``: answers naming nothing their caption says),
and ``served_model_changes`` (answers a server gave as another model than
its first, see :class:`~stages.llm_client.batch_stage.LLMBatchStage`), and
``mixed_model_answers`` (a resumed entry's answers outside its most common served model).

The per-batch contract and the journal are those of every LLM-batch stage
(:mod:`stages.llm_client.batch_stage`); the items here are distinct captions.
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterator
from dataclasses import dataclass
from functools import cache
from typing import TYPE_CHECKING, Any

from pipeline.batch import BatchJob, BatchResults
from pipeline.errors import BackendError
from pipeline.stage import StageContext
from schemas.frame_ref import FRAME_REF_COLUMNS
from schemas.triples import TRIPLES, triple_list_type
from stages.llm_client.batch_stage import LLMBatchStage, served_model
from stages.llm_client.resumable import KeyedWork
from stages.triples.backends.base import TripleBackend
from stages.triples.config import CAPTION_SLOT, TriplesConfig
from stages.triples.quality import SHARES, answer_quality

if TYPE_CHECKING:
    import pyarrow as pa


@cache
def shard_schema() -> pa.Schema:
    """What one journal row holds."""
    import pyarrow as pa

    return pa.schema(
        [
            pa.field("caption_sha256", pa.string(), nullable=False),
            pa.field("triples", triple_list_type(), nullable=False),
            pa.field("parsed", pa.bool_(), nullable=False),
            pa.field("ok", pa.bool_(), nullable=False),
            # the answers only echoed the prompt or its placeholders: a failure like no answer (ok = False)
            pa.field("rejected", pa.bool_(), nullable=False),
            # triples dropped beyond max_triples (null: some, uncounted): kept with the row so that a resumed
            # entry counts and warns about the answers capped before the interruption, not only after it
            pa.field("capped", pa.int32(), nullable=True),
            # the model the server said answered (null: no server, or a journal from before this column)
            pa.field("served_model", pa.string(), nullable=True),
        ]
    )


@cache
def work_schema() -> pa.Schema:
    """What the driver sends a worker: the distinct captions of one shard."""
    import pyarrow as pa

    return pa.schema([pa.field("caption_sha256", pa.string(), nullable=False), pa.field("caption", pa.string(), nullable=False)])


_NO_CAPTION = ""  # key of frames whose caption failed upstream


@dataclass
class _Plan:
    ref_arrays: dict[str, pa.Array]
    keys: list[str]
    distinct: int
    work: KeyedWork
    #: each caption key's text, for the quality counters that compare an answer with its caption
    texts: dict[str, str]


class TriplesStage(LLMBatchStage[TriplesConfig]):
    name = "triples"
    # 3: the rules parser and LLM answers fold accents ("façade" was "ade") and keep words of other scripts
    # (how LLM answers are read is versioned per backend: BackendSpec.version in stages/triples/config.py)
    version = "3"
    config_model = TriplesConfig
    inputs = ("caption",)
    output = TRIPLES
    packages = ("torch", "transformers")
    item_key = "caption_sha256"
    shares = SHARES
    computed_counter = "computed"
    prompt_slots = (CAPTION_SLOT,)

    def backend_args(self, config: TriplesConfig) -> tuple[Any, ...]:
        return (config.active, config.max_triples)

    # ---- driver side --------------------------------------------------------
    def prepare(self, ctx: StageContext[TriplesConfig], chunk_rows: int) -> BatchJob:
        import pyarrow as pa

        report = ctx.report
        table = ctx.inputs["caption"].read([*FRAME_REF_COLUMNS, "caption", "ok"])
        ref_arrays = {c: table.column(c).combine_chunks() for c in FRAME_REF_COLUMNS}
        captions = table.column("caption").to_pylist()
        oks = table.column("ok").to_pylist()
        keys = [hashlib.sha256(c.encode()).hexdigest() if ok else _NO_CAPTION for c, ok in zip(captions, oks)]
        text_of = {k: c for k, c in zip(keys, captions) if k}
        work = self.journal(ctx, shard_schema())
        todo = [k for k in text_of if work.needs(k)]
        report.count("frames", len(keys))
        report.count("distinct_captions", len(text_of))
        report.count("resumed", len(text_of) - len(todo))
        report.count("caption_failed", sum(1 for k in keys if not k))
        ctx.progress.set_total(len(todo))
        chunks = (
            pa.RecordBatch.from_pydict(
                {"caption_sha256": todo[i : i + chunk_rows], "caption": [text_of[k] for k in todo[i : i + chunk_rows]]},
                schema=work_schema(),
            )
            for i in range(0, len(todo), chunk_rows)
        )
        return BatchJob(chunks=chunks, result_schema=shard_schema(), state=_Plan(ref_arrays, keys, len(text_of), work, text_of))

    def finish(self, ctx: StageContext[TriplesConfig], job: BatchJob, results: BatchResults) -> Iterator[pa.RecordBatch]:
        import pyarrow as pa

        cfg = ctx.config
        report = ctx.report
        plan: _Plan = job.state
        work, keys = plan.work, plan.keys
        failed, rejected = self.collect(ctx, work, results)
        if failed:
            what = f"{failed - rejected} got no answer from the backend" if failed > rejected else ""
            if rejected:
                what += (", " if what else "") + f"{rejected} got only echoes of the prompt or placeholder triples"
            msg = f"triples: of {plan.distinct} distinct captions, {what}"
            last = report.info.get("last_error")
            msg += f" (last error: {last})" if last and failed > rejected else ""
            hint = (
                "; the model repeats the prompt: use an instruction-tuned model, a chat template, or a structured "
                "request (stages.triples.openai.structured)"
                if rejected
                else ""
            )
            self.judge_failures(ctx, failed, plan.distinct, msg, "with no triples and parsed = false", hint)
        dropped = report.info.get("schema_dropped")
        if dropped:
            report.warn(
                f"triples: the server refused the answer schema ({report.info.get('schema_error', '?')}); "
                f"{dropped} requests were sent again without it, and the rest of the run went without. Set "
                "stages.triples.openai.structured = \"guided\" for vLLM, or \"off\" to stop sending it"
            )

        capped, dropped = _capped(work, keys)
        if not capped and report.info.get("capped_answers"):  # a plugin backend that counts only in its info
            capped, dropped = int(report.info["capped_answers"]), report.info.get("capped_triples")
        if capped:
            # the graph would silently miss these relations: say so, with the setting that keeps them
            report.info["capped_answers"] = capped
            if dropped is not None:
                report.info["capped_triples"] = dropped
            report.count("capped_answers", capped)
            report.warn(
                f"triples: {capped} answers held more than stages.triples.max_triples = {cfg.max_triples} triples"
                + (f"; {dropped} triples beyond it were dropped" if dropped else "; the rest were dropped")
                + " (raise max_triples to keep them)"
            )
        empty = {"triples": [], "parsed": False}
        rows = [(work.done.get(k) or work.failed.get(k) or empty) if k else empty for k in keys]
        report.count("unparsed", sum(1 for k, r in zip(keys, rows) if k and not r["parsed"] and r.get("ok", True)))
        report.count("triples", sum(len(r["triples"]) for r in rows))
        for warning in answer_quality(keys, rows, report, cfg.quality_warn_above, plan.texts):
            report.warn(warning)

        def columns(start: int, stop: int) -> dict[str, Any]:
            part = rows[start:stop]
            return {
                **{c: plan.ref_arrays[c].slice(start, stop - start) for c in FRAME_REF_COLUMNS},
                "triples": [r["triples"] for r in part],
                "parsed": [r["parsed"] for r in part],
            }

        yield from self.write_rows(len(keys), TRIPLES.arrow, columns)

    # ---- worker side --------------------------------------------------------
    def setup(self, config: TriplesConfig, params: dict[str, Any]) -> TripleBackend:
        return self.make_backend(config)

    def process(self, state: TripleBackend, batch: pa.RecordBatch) -> pa.RecordBatch:
        import pyarrow as pa

        texts = batch.column("caption").to_pylist()
        results = state.triples_batch(texts)
        if len(results) != len(texts):
            raise BackendError(f"triples backend {state.name} returned {len(results)} results for {len(texts)} captions")
        return pa.RecordBatch.from_pydict(
            {
                "caption_sha256": batch.column("caption_sha256"),
                "triples": [[{"subject": s, "predicate": p, "object": o} for s, p, o in r.triples] for r in results],
                "parsed": [r.parsed for r in results],
                "ok": [r.ok for r in results],
                "rejected": [r.rejected for r in results],
                "capped": [r.capped for r in results],
                "served_model": [served_model(state.describe_info())] * len(texts),
            },
            schema=shard_schema(),
        )

    def batch_info(self, state: TripleBackend) -> dict[str, Any]:
        return state.describe_info()

    def teardown(self, state: TripleBackend) -> None:
        state.close()


def _capped(work: KeyedWork, keys: list[str]) -> tuple[int, int | None]:
    """(distinct captions whose answer was cut at max_triples, triples dropped from them; None when a backend
    did not count them), from the journal rows: the same whether the entry was built in one run or resumed."""
    answers, dropped, counted = 0, 0, True
    for k in dict.fromkeys(keys):
        row = work.done.get(k) if k else None
        if row is None:
            continue
        n = row.get("capped", 0)
        if n is None:
            answers, counted = answers + 1, False
        elif n > 0:
            answers, dropped = answers + 1, dropped + n
    return answers, dropped if counted else None
