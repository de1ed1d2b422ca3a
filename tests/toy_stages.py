"""Small real stages for testing the framework: numbers -> squares -> total.

``numbers`` reads a text file of integers (a source stage, like decode reads
a recording); the others transform upstream tables. Every call of ``run`` is
appended to the file named by $TOY_CALLS_LOG, so tests can count stage work
across processes; $TOY_MARKER names a file touched halfway through
``numbers``, so a test can kill a writer mid-entry; $TOY_WARN=SCENE makes
``numbers`` warn on that scene.
"""

from __future__ import annotations

import os
import time
from collections.abc import Iterator
from pathlib import Path

from typing import TYPE_CHECKING

from pipeline.stage import Stage, StageConfig, StageContext, unkeyed
from schemas.table import Column, TableSchema

if TYPE_CHECKING:
    import pyarrow as pa


def _int64s(*names: str) -> list[Column]:
    # plain nullable columns without metadata, like pa.schema([(name, pa.int64())]): planning never builds them
    return [Column(n, "int64", nullable=True) for n in names]


NUMBERS = TableSchema("numbers", 1, _int64s("i", "value"))
SQUARES = TableSchema("squares", 1, _int64s("i", "sq"))
TOTAL = TableSchema("total", 1, _int64s("rows", "total"))


def _log_call(stage: str, ctx: StageContext) -> None:
    log = os.environ.get("TOY_CALLS_LOG")
    if log:
        with open(log, "a") as f:
            f.write(f"{stage} {ctx.unit.scene} {os.getpid()}\n")


class NumbersConfig(StageConfig):
    scale: int = 1
    batch_rows: int = unkeyed(1000)  # how the rows are chunked, not what they are
    sleep_per_batch_s: float = unkeyed(0.0)


class NumbersStage(Stage[NumbersConfig]):
    name = "numbers"
    version = "1"
    config_model = NumbersConfig
    output = NUMBERS

    def run(self, ctx: StageContext[NumbersConfig]) -> Iterator[pa.RecordBatch]:
        import pyarrow as pa

        _log_call(self.name, ctx)
        assert ctx.source is not None
        values = [int(x) * ctx.config.scale for x in Path(ctx.source.path).read_text().split()]
        ctx.progress.set_total(len(values))
        marker = os.environ.get("TOY_MARKER")
        if os.environ.get("TOY_BUG") == ctx.unit.scene:
            {}["a key nobody set"]  # a plain bug deep in a stage  # noqa: B018
        step = ctx.config.batch_rows
        for start in range(0, len(values), step):
            chunk = values[start : start + step]
            if marker and start >= len(values) // 2:
                Path(marker).touch()
            if ctx.config.sleep_per_batch_s:
                time.sleep(ctx.config.sleep_per_batch_s)
            yield pa.RecordBatch.from_pydict({"i": list(range(start, start + len(chunk))), "value": chunk}, schema=NUMBERS.arrow)
            ctx.progress.advance(len(chunk))
        ctx.report.count("values", len(values))
        if os.environ.get("TOY_WARN") == ctx.unit.scene:
            ctx.report.warn(f"numbers: {len(values)} values, a warning for the tests")


class SquaresConfig(StageConfig):
    offset: int = 0


class SquaresStage(Stage[SquaresConfig]):
    name = "squares"
    version = "1"
    config_model = SquaresConfig
    inputs = ("numbers",)
    output = SQUARES

    def run(self, ctx: StageContext[SquaresConfig]) -> Iterator[pa.RecordBatch]:
        import pyarrow as pa

        _log_call(self.name, ctx)
        for b in ctx.inputs["numbers"].iter_batches():
            v = [x + ctx.config.offset for x in b.column("value").to_pylist()]
            yield pa.RecordBatch.from_pydict({"i": b.column("i"), "sq": [x * x for x in v]}, schema=SQUARES.arrow)


class TotalConfig(StageConfig):
    pass


class TotalStage(Stage[TotalConfig]):
    name = "total"
    version = "1"
    config_model = TotalConfig
    inputs = ("squares",)
    output = TOTAL

    def run(self, ctx: StageContext[TotalConfig]) -> Iterator[pa.RecordBatch]:
        import pyarrow as pa

        _log_call(self.name, ctx)
        t = ctx.inputs["squares"].read(["sq"])
        yield pa.RecordBatch.from_pydict({"rows": [t.num_rows], "total": [sum(t.column("sq").to_pylist())]}, schema=TOTAL.arrow)


class ChunkedConfig(StageConfig):
    shard_rows: int = 10


class ChunkedStage(Stage[ChunkedConfig]):
    """Doubles values shard by shard through ctx.shards; $TOY_CRASH_AFTER kills the
    process after that many shards, $TOY_CALLS_LOG records each shard computed."""

    name = "chunked"
    version = "1"
    config_model = ChunkedConfig
    inputs = ("numbers",)
    output = NUMBERS

    def run(self, ctx: StageContext[ChunkedConfig]) -> Iterator[pa.RecordBatch]:
        import pyarrow as pa

        assert ctx.shards is not None
        table = ctx.inputs["numbers"].read()
        n = ctx.config.shard_rows
        shards = range((table.num_rows + n - 1) // n)
        done = ctx.shards.completed()
        crash_after = int(os.environ.get("TOY_CRASH_AFTER", "-1"))
        computed = 0
        for s in shards:
            if s in done:
                continue
            if computed == crash_after:
                os._exit(9)  # as abrupt as a SIGKILL: no cleanup runs
            part = table.slice(s * n, n)
            doubled = pa.table({"i": part.column("i"), "value": [2 * v for v in part.column("value").to_pylist()]})
            ctx.shards.write(s, doubled)
            computed += 1
            log = os.environ.get("TOY_CALLS_LOG")
            if log:
                with open(log, "a") as f:
                    f.write(f"chunked-shard {s}\n")
        for s in shards:
            yield from ctx.shards.read(s).to_batches()


STAGE_SPECS = {
    "chunked": "tests.toy_stages:ChunkedStage",
    "numbers": "tests.toy_stages:NumbersStage",
    "squares": "tests.toy_stages:SquaresStage",
    "total": "tests.toy_stages:TotalStage",
}
TARGETS = {"toy": ("total",)}
