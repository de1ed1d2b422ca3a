"""Durable partial results of one entry, so long stages resume after a crash.

A stage that works in shards (say 256 frames each) writes every finished
shard here; an interrupted run leaves them, and the rerun of the same key
skips the shards that are done. The runner clears the journal once the entry
commits. Only the holder of the entry's lock writes to it.
"""

from __future__ import annotations

import os
import shutil
import uuid
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import pyarrow as pa


class ShardJournal:
    def __init__(self, root: Path) -> None:
        self.root = root

    def _path(self, index: int) -> Path:
        return self.root / f"shard-{index:06d}.parquet"

    def completed(self) -> set[int]:
        if not self.root.exists():
            return set()
        return {int(p.stem.split("-")[1]) for p in self.root.glob("shard-*.parquet")}

    def write(self, index: int, table: pa.Table) -> None:
        import pyarrow.parquet as pq

        self.root.mkdir(parents=True, exist_ok=True)
        tmp = self.root / f".tmp-{uuid.uuid4().hex}"
        pq.write_table(table, tmp, compression="zstd")
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.replace(tmp, self._path(index))  # a shard is there whole or not at all

    def read(self, index: int) -> pa.Table:
        import pyarrow.parquet as pq

        return pq.read_table(self._path(index))

    def clear(self) -> None:
        shutil.rmtree(self.root, ignore_errors=True)
