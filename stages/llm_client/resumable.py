"""Deduplicated, sharded, resumable work for model-backed stages.

A stage hands :class:`KeyedWork` the distinct work items of its entry (an
image digest, a caption digest) in a stable order; items are computed
``shard_size`` at a time and each finished shard is written to the entry's
shard journal at once. After a crash the rerun of the same key loads every
shard that made it to disk and computes only what is missing.

Shard files are self-describing (each row carries its item key), so
resuming works whatever ``shard_size`` the interrupted run used. Rows whose
``ok`` column is false are failures: they are kept for the record but not
counted as done, so a rerun retries exactly those.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence
from typing import TYPE_CHECKING, Any, TypeVar

from pipeline.shards import ShardJournal
from pipeline.stage import Progress

if TYPE_CHECKING:
    import pyarrow as pa

P = TypeVar("P")


class KeyedWork:
    """Results by item key, persisted shard by shard."""

    def __init__(self, journal: ShardJournal | None, schema: pa.Schema, key: str, ok: str) -> None:
        self.journal = journal
        self.schema = schema
        self.key = key
        self.ok = ok
        self.done: dict[str, dict[str, Any]] = {}
        self.failed: dict[str, dict[str, Any]] = {}
        self.next_index = 0
        self.resumed_shards = 0
        if journal is not None:
            for index in sorted(journal.completed()):
                self.next_index = index + 1
                table = _as_schema(journal.read(index), schema)
                if table is None:
                    continue  # written by other code under the same key: recompute those items
                self.resumed_shards += 1
                for row in table.to_pylist():
                    self._record(row)
        self.resumed = len(self.done)
        #: items computed by this run (successes and failures)
        self.computed = 0

    def _record(self, row: dict[str, Any]) -> None:
        k = row[self.key]
        if row[self.ok]:
            self.done[k] = row
            self.failed.pop(k, None)
        elif k not in self.done:
            self.failed[k] = row

    def needs(self, key: str) -> bool:
        return key not in self.done

    def commit(self, rows: Sequence[dict[str, Any]]) -> None:
        import pyarrow as pa

        if not rows:
            return
        if self.journal is not None:
            self.journal.write(self.next_index, pa.Table.from_pylist(list(rows), schema=self.schema))
        self.next_index += 1
        self.computed += len(rows)
        for row in rows:
            self._record(row)

    def run(
        self,
        items: Iterable[tuple[str, P]],
        compute: Callable[[list[P]], list[dict[str, Any]]],
        shard_size: int,
        progress: Progress | None = None,
    ) -> None:
        """Compute ``compute(payloads)`` -> rows (key filled in here) shard by
        shard for the items not done yet; each key is computed once."""
        keys: list[str] = []
        payloads: list[P] = []
        seen: set[str] = set()

        def flush() -> None:
            rows = compute(payloads)
            if len(rows) != len(payloads):
                raise RuntimeError(f"backend returned {len(rows)} results for {len(payloads)} inputs")
            for k, row in zip(keys, rows):
                row[self.key] = k
            self.commit(rows)
            if progress is not None:
                progress.advance(len(rows))
            keys.clear()
            payloads.clear()

        for k, payload in items:
            if k in seen or not self.needs(k):
                continue
            seen.add(k)
            keys.append(k)
            payloads.append(payload)
            if len(keys) >= shard_size:
                flush()
        if keys:
            flush()


def _as_schema(table: pa.Table, schema: pa.Schema) -> pa.Table | None:
    """``table`` with ``schema``'s columns, the nullable ones it lacks as nulls; None when it differs otherwise.

    A journal written before a nullable column was added (e.g. ``served_model``) stays usable: its answers
    are the same answers, only that record is unknown for them.
    """
    import pyarrow as pa

    names = table.schema.names
    if names == schema.names:
        return table
    if [n for n in names if n in schema.names] != names:
        return None
    missing = [f for f in schema if f.name not in names]
    if not all(f.nullable for f in missing):
        return None
    columns = {f.name: table.column(f.name) if f.name in names else pa.nulls(table.num_rows, f.type) for f in schema}
    return pa.table(columns)


def configured_info(config: Any) -> dict[str, Any]:
    """Backend, model, revision and prompt as configured (for a manifest when no
    backend had to run because the journal held every result)."""
    info: dict[str, Any] = {"backend": config.backend}
    active = config.active
    for name in ("model", "revision", "prompt", "base_url"):
        if getattr(active, name, None) is not None:
            info[name] = getattr(active, name)
    return info
