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

from pipeline.errors import StoreError

if TYPE_CHECKING:
    import pyarrow as pa


class ShardJournal:
    def __init__(self, root: Path) -> None:
        self.root = root

    def _path(self, index: int) -> Path:
        return self.root / f"shard-{index:06d}.parquet"

    def completed(self) -> set[int]:
        """The shards on disk that can be read back; a damaged one is removed, so it is computed again.

        A shard is written whole (fsync, then rename), but a lost mount, a full disk on NFS or a
        hand edit can still leave one that is not Parquet; kept, it would fail every rerun of the
        entry the same way, and the work would never resume.
        """
        import pyarrow as pa
        import pyarrow.parquet as pq

        if not self.root.exists():
            return set()
        done = set()
        for p in self.root.glob("shard-*.parquet"):
            try:
                index = int(p.stem.split("-")[1])
                with open(p, "rb") as f:  # file objects: pyarrow takes names as UTF-8 only, a store's folders need not be
                    pq.read_metadata(f)
            except (ValueError, OSError, pa.ArrowException):  # ArrowInvalid is a ValueError too
                p.unlink(missing_ok=True)
                continue
            done.add(index)
        return done

    def write(self, index: int, table: pa.Table) -> None:
        import pyarrow.parquet as pq

        self.root.mkdir(parents=True, exist_ok=True)
        tmp = self.root / f".tmp-{uuid.uuid4().hex}"
        with open(tmp, "wb") as f:
            pq.write_table(table, f, compression="zstd")
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, self._path(index))  # a shard is there whole or not at all

    def read(self, index: int) -> pa.Table:
        import pyarrow as pa
        import pyarrow.parquet as pq

        path = self._path(index)
        try:
            with open(path, "rb") as f:
                return pq.read_table(f)
        except (OSError, pa.ArrowException) as exc:  # a footer that reads but pages that do not
            path.unlink(missing_ok=True)  # so the rerun computes this shard again instead of failing here forever
            why = " ".join(str(exc).split())  # pyarrow's messages span lines; ours is one
            raise StoreError(
                f"{path}: a finished shard of an interrupted entry is damaged ({why}); it was removed, "
                "rerun to compute it again (the other shards are kept)"
            ) from None

    def clear(self) -> None:
        shutil.rmtree(self.root, ignore_errors=True)
