"""A versioned Arrow schema: what a stage promises to write.

The version is part of every artifact key, so bumping it (a column added,
renamed or re-typed) invalidates exactly the entries written under the old
layout.
"""

from __future__ import annotations

from dataclasses import dataclass

import pyarrow as pa


@dataclass(frozen=True)
class TableSchema:
    name: str
    version: int
    arrow: pa.Schema
    doc: str = ""

    @property
    def column_names(self) -> list[str]:
        return self.arrow.names

    def describe(self) -> dict[str, object]:
        return {
            "name": self.name,
            "version": self.version,
            "columns": {f.name: str(f.type) for f in self.arrow},
        }
