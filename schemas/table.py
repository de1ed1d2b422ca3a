"""A versioned Arrow schema: what a stage promises to write.

The version is part of every artifact key, so bumping it (a column added,
renamed or re-typed) invalidates exactly the entries written under the old
layout.

Every column carries a ``description`` (and a ``unit`` where it has one) in
its Arrow field metadata, so a part file explains itself to pyarrow, polars or
HF datasets without this code. Vector columns (:func:`vector_column`) are
declared as ``list<float32>`` and written as ``fixed_size_list<float32, D>``,
D being fixed per entry by the producer's config (see :meth:`TableSchema.resolved`).

Columns are declared by name and type name (:class:`Column`) and become Arrow
fields only when a schema's :attr:`~TableSchema.arrow` is first read: planning
reads names and versions only, so it runs without importing pyarrow.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from functools import cached_property
from typing import TYPE_CHECKING, Union

if TYPE_CHECKING:
    import pyarrow as pa

#: field-metadata key marking a vector column whose width D each entry fixes
FIXED_WIDTH = b"fixed_width"

#: an Arrow type by its pyarrow alias ("int32", "string", "list<float32>"), or a function that builds it
TypeSpec = Union[str, Callable[[], "pa.DataType"]]


def arrow_type(spec: TypeSpec) -> pa.DataType:
    """The Arrow type ``spec`` names; ``list<T>`` nests."""
    import pyarrow as pa

    if callable(spec):
        return spec()
    if spec.startswith("list<") and spec.endswith(">"):
        return pa.list_(arrow_type(spec[len("list<") : -1]))
    return pa.type_for_alias(spec)


@dataclass(frozen=True)
class Column:
    """A column whose metadata says what it holds (and in which unit); artifact columns are never null."""

    name: str
    type: TypeSpec
    description: str = ""
    unit: str | None = None
    extra: tuple[tuple[str, str], ...] = ()
    nullable: bool = False

    def field(self) -> pa.Field:
        import pyarrow as pa

        meta = {"description": self.description, "unit": self.unit or "", **dict(self.extra)}
        return pa.field(self.name, arrow_type(self.type), nullable=self.nullable, metadata={k: v for k, v in meta.items() if v} or None)


def column(name: str, type_: TypeSpec, description: str, unit: str | None = None, **extra: str) -> Column:
    return Column(name, type_, description, unit, tuple(extra.items()))


def vector_column(name: str, description: str, unit: str = "1") -> Column:
    """A float32 vector column of width D, the same D for every row of an entry."""
    return column(name, "list<float32>", description, unit, fixed_width="per entry (the producing stage's dim)")


def with_field_metadata(schema: pa.Schema, name: str, extra: Mapping[str, str]) -> pa.Schema:
    """``schema`` with ``extra`` merged into the metadata of field ``name``."""
    i = schema.get_field_index(name)
    f = schema.field(i)
    meta = {k.decode(): v.decode() for k, v in (f.metadata or {}).items()}
    return schema.set(i, f.with_metadata({**meta, **extra}))


@dataclass(frozen=True)
class TableSchema:
    name: str
    version: int
    #: the declared columns, or an Arrow schema as it is (ad-hoc stages, tests)
    columns: Sequence[Column] | pa.Schema = field(default=())
    doc: str = ""

    def __post_init__(self) -> None:
        if isinstance(self.columns, list):  # frozen and hashable like the rest
            object.__setattr__(self, "columns", tuple(self.columns))

    @cached_property
    def arrow(self) -> pa.Schema:
        if isinstance(self.columns, tuple):
            import pyarrow as pa

            return pa.schema([c.field() for c in self.columns])
        return self.columns

    @property
    def column_names(self) -> list[str]:
        if isinstance(self.columns, tuple):
            return [c.name for c in self.columns]
        return self.arrow.names

    @property
    def vector_columns(self) -> list[str]:
        return [f.name for f in self.arrow if f.metadata and FIXED_WIDTH in f.metadata]

    def resolved(self, table: pa.Table) -> pa.Schema:
        """The schema an entry is written with: each vector column as ``fixed_size_list<float32, D>``.

        D is read from ``table`` (the entry's first rows); a later batch with
        another width then fails the writer's cast, naming the schema.
        """
        import pyarrow as pa

        out = self.arrow
        for name in self.vector_columns:
            col = table.column(name)
            if pa.types.is_fixed_size_list(col.type):
                width = col.type.list_size
            else:
                chunk = next((c for c in col.chunks if len(c)), None)
                if chunk is None:
                    continue
                width = len(chunk[0])
            i = out.get_field_index(name)
            f = out.field(i)
            out = out.set(i, pa.field(name, pa.list_(pa.float32(), width), nullable=f.nullable, metadata=f.metadata))
        return out

    def with_metadata(self, name: str, extra: Mapping[str, str]) -> TableSchema:
        """This schema (same name and version) with ``extra`` in column ``name``'s field metadata."""
        return TableSchema(self.name, self.version, with_field_metadata(self.arrow, name, extra), self.doc)

    def describe(self) -> dict[str, object]:
        return {
            "name": self.name,
            "version": self.version,
            "columns": {f.name: str(f.type) for f in self.arrow},
        }

    def descriptions(self) -> dict[str, dict[str, str]]:
        """Column -> its field metadata (description, unit, ...), for documentation and checks."""
        return {f.name: {k.decode(): v.decode() for k, v in (f.metadata or {}).items()} for f in self.arrow}
