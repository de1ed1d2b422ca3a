"""A stage config that picks one of several backends, each with its own sub-table, from one table of backends."""

from __future__ import annotations

import importlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, ClassVar, Literal

from pydantic import Field, create_model, model_serializer

from pipeline.stage import StageConfig


@dataclass(frozen=True)
class BackendSpec:
    """One backend of a stage family: everything the config and the stage need to know about it.

    Callables are named by "module:attribute" strings and imported only when
    the backend is selected, so the offline defaults never import torch or
    open a socket.
    """

    #: the ``backend`` value, and the name of its ``[stages.<stage>.<name>]`` table
    name: str
    #: that table's settings
    config: type[StageConfig]
    #: "module:attribute" of the backend class, called with the selected table (and the stage's own arguments)
    factory: str
    #: its ``model`` setting names a model folder or hub id whose fingerprint enters the key
    #: (:func:`stages.llm_client.hf.local_model_extras`)
    keyed_model: bool = False
    #: False for a backend that runs its own cluster (vLLM inside ``ray.data.llm``): the pipeline's executor
    #: must not spread it, and each shard is one such job of its table's ``job_size`` rows
    distributed: bool = True
    #: "module:attribute" of ``(settings, input_info, report) -> {field: value}``: the settings the backend
    #: decides per recording from its input's manifest info (sent to the workers as batch params); None: none
    per_recording: str | None = None
    #: a few words for the ``backend`` setting's help, e.g. "offline default"
    note: str = ""
    #: bump when this backend's rows change for an unchanged config (how its answers are read, say); above 1 it
    #: enters the key, so only the entries of this backend rebuild, not those of the stage's other backends
    version: int = 1

    def load(self, attribute: str | None = None) -> Callable[..., Any]:
        module, _, name = (attribute or self.factory).partition(":")
        return getattr(importlib.import_module(module), name)


def _choices(specs: Sequence[BackendSpec] | Any) -> str:
    """The ``backend`` setting's help, from the table: "a (its note), b, or c."."""
    names = [f"{s.name} ({s.note})" if s.note else s.name for s in specs]
    return (", ".join(names[:-1]) + ", or " + names[-1] if len(names) > 1 else "".join(names)) + "."


class BackendChoice(StageConfig):
    """Base of configs shaped ``backend = "<name>"`` plus a ``[<name>]`` table per backend.

    Every backend table is validated (a typo is an error even in a backend
    that is not selected), but only the selected one is part of the resolved
    config: it alone is dumped, enters the entry key and the manifest.
    Concrete configs are made by :meth:`with_backends` from their table.
    """

    BACKEND_SPECS: ClassVar[dict[str, BackendSpec]] = {}
    backend: str

    @classmethod
    def with_backends(cls, name: str, module: str, backends: Sequence[BackendSpec], default: str | None = None) -> type[BackendChoice]:
        """This config with ``backends`` added: a ``backend`` choice among all of them and one table field each."""
        table = {**cls.BACKEND_SPECS, **{b.name: b for b in backends}}
        previous = cls.model_fields.get("backend")
        default = default if default is not None else previous.default if previous is not None else None
        model = create_model(  # type: ignore[call-overload]
            name,
            __base__=cls,
            __module__=module,
            backend=(Literal[tuple(table)], Field(default, description=_choices(table.values()))),
            **{b.name: (b.config, Field(default_factory=b.config)) for b in backends},
        )
        model.BACKEND_SPECS = table
        return model  # type: ignore[no-any-return]

    @model_serializer(mode="wrap")
    def _selected_backend_only(self, handler: Any) -> dict[str, Any]:
        data = handler(self)
        for name in self.BACKEND_SPECS:
            if name != self.backend:
                data.pop(name, None)
        return data

    def keyed_dump(self) -> dict[str, Any]:
        data = super().keyed_dump()
        for name in self.BACKEND_SPECS:
            if name != self.backend:
                data.pop(name, None)
        return data

    @property
    def active(self) -> Any:
        """The selected backend's settings."""
        return getattr(self, self.backend)

    @property
    def spec(self) -> BackendSpec:
        """The selected backend's table row."""
        return self.BACKEND_SPECS[self.backend]
