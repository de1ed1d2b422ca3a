"""The stage contract.

A stage is a small typed unit: it declares a name, a code version, a config
model, the upstream stages it reads and the schema it writes. The runner
resolves its config, computes its key, hands it readers over its inputs and
streams the record batches it yields into the store. A stage never sees a
store path, so the same stage runs unchanged on a local disk, a shared
filesystem or a distributed executor.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar, Generic, Protocol, TypeVar

from pydantic import BaseModel, ConfigDict, Field

from pipeline.plain import count_value, plain
from pipeline.strict import StrictModel
from schemas.table import TableSchema

if TYPE_CHECKING:
    import pyarrow as pa

    from pipeline.shards import ShardJournal


class StageConfig(StrictModel):
    """Base of every stage config: unknown keys are errors, values immutable.

    Every field enters the entry key unless declared with :func:`unkeyed`
    (for settings that cannot change the rows: device, batch size, timeouts).
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    def keyed_dump(self) -> dict[str, Any]:
        """The resolved config as it enters the key: unkeyed fields left out."""
        return _keyed(self)


def unkeyed(default: Any = ..., **kwargs: Any) -> Any:
    """A config field that does not enter the key: it must not change the output rows."""
    extra = dict(kwargs.pop("json_schema_extra", None) or {})
    extra["keyed"] = False
    return Field(default, json_schema_extra=extra, **kwargs)


def _keyed(model: BaseModel) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for name, info in type(model).model_fields.items():
        extra = info.json_schema_extra
        if isinstance(extra, dict) and extra.get("keyed") is False:
            continue
        value = getattr(model, name)
        if isinstance(value, BaseModel):
            out[name] = _keyed(value)
        else:
            out[name] = model.__pydantic_serializer__.to_python(model, mode="json", include={name})[name]
    return out


ConfigT = TypeVar("ConfigT", bound=StageConfig)


@dataclass(frozen=True)
class SourceFile:
    """A recording on disk, identified by its content, not its path."""

    path: Path
    digest: str  # sha256 hex of the file's bytes
    size: int


@dataclass(frozen=True)
class Unit:
    """What one entry is about: labels for people, never part of a key."""

    scene: str
    recording: str  # the recording's path as written in the project config


class InputTable(Protocol):
    """Read access to one committed upstream entry."""

    @property
    def key(self) -> str: ...

    @property
    def num_rows(self) -> int: ...

    @property
    def stats(self) -> Mapping[str, Any]: ...

    def iter_batches(
        self, columns: list[str] | None = None, batch_size: int = 1024
    ) -> Iterator[pa.RecordBatch]: ...

    def read(self, columns: list[str] | None = None) -> pa.Table: ...


@dataclass
class StageReport:
    """Counters and warnings a stage wants recorded in its entry's manifest."""

    counters: dict[str, int] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)
    info: dict[str, Any] = field(default_factory=dict)

    def count(self, name: str, n: int = 1) -> None:
        self.counters[name] = self.counters.get(name, 0) + count_value(n)

    def warn(self, message: str) -> None:
        self.warnings.append(message)

    def as_dict(self) -> dict[str, Any]:
        return plain({"counters": self.counters, "warnings": self.warnings, "info": self.info})


class Progress(Protocol):
    """Progress of one stage run; the runner decides how (and whether) to show it."""

    def set_total(self, total: int | None) -> None: ...

    def advance(self, n: int = 1) -> None: ...


class NullProgress:
    def set_total(self, total: int | None) -> None:
        pass

    def advance(self, n: int = 1) -> None:
        pass


@dataclass
class StageContext(Generic[ConfigT]):
    config: ConfigT
    unit: Unit
    inputs: Mapping[str, InputTable]
    source: SourceFile | None = None
    report: StageReport = field(default_factory=StageReport)
    progress: Progress = field(default_factory=NullProgress)
    # Survives a crash of this run; see pipeline.shards. None outside the runner.
    shards: ShardJournal | None = None


class Stage(ABC, Generic[ConfigT]):
    """Subclass, set the class attributes, implement :meth:`run`."""

    name: ClassVar[str]
    # Bump when the same inputs and config would now give different rows.
    version: ClassVar[str]
    config_model: ClassVar[type[StageConfig]]
    # Upstream stage names. A stage without inputs reads the unit's recording.
    inputs: ClassVar[tuple[str, ...]] = ()
    output: ClassVar[TableSchema]
    # Distributions whose versions go into each entry's manifest.
    packages: ClassVar[tuple[str, ...]] = ()

    @property
    def reads_source(self) -> bool:
        return not self.inputs

    def key_extras(self, config: ConfigT) -> dict[str, Any]:
        """Facts outside the config that the output depends on, e.g. the
        fingerprint of a local model folder named in it. They enter the key;
        keep them cheap, they are computed at every plan."""
        return {}

    def at_project(self, config: ConfigT, base_dir: Path) -> ConfigT:
        """``config`` as this project's machine reads it, e.g. a relative model folder resolved
        against ``base_dir`` (the config file's folder), as recordings are. Called after the key
        is computed: the key keeps the path as written, so it is the same from any working
        directory and on any machine that holds the project."""
        return config

    def keyed_config(self, config: ConfigT, keyed: dict[str, Any]) -> dict[str, Any]:
        """``keyed`` (the config's :meth:`StageConfig.keyed_dump`) as it enters the key, given ``config`` as
        :meth:`at_project` resolved it. Override to drop a value the key already holds in another form, as a
        local model folder's path, which differs from machine to machine while its files'
        fingerprint (:meth:`key_extras`) says what it computes."""
        return keyed

    def output_schema(self, config: ConfigT) -> TableSchema:
        """:attr:`output` as this config writes it; override to put config facts into field metadata
        (e.g. what the values of a coded column mean), which then travel with every part file."""
        return self.output

    @classmethod
    def scene_summary(cls, reports: list[dict[str, Any]]) -> str | None:
        """One line about a whole scene from its entries' reports (counters, warnings, info), when something needs attention
        (most frames lost, most graphs empty); None when all is well. ``run`` prints it after the counts."""
        return None

    @abstractmethod
    def run(self, ctx: StageContext[ConfigT]) -> Iterator[pa.RecordBatch]:
        """Yield record batches matching :attr:`output`; they may be any size."""
