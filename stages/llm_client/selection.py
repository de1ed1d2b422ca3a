"""A stage config that picks one of several backends, each with its own sub-table."""

from __future__ import annotations

from typing import Any, ClassVar

from pydantic import model_serializer

from pipeline.stage import StageConfig


class BackendChoice(StageConfig):
    """Base of configs shaped ``backend = "<name>"`` plus a ``[<name>]`` table per backend.

    Every backend table is validated (a typo is an error even in a backend
    that is not selected), but only the selected one is part of the resolved
    config: it alone is dumped, enters the entry key and the manifest.
    """

    BACKENDS: ClassVar[tuple[str, ...]] = ()
    backend: str

    @model_serializer(mode="wrap")
    def _selected_backend_only(self, handler: Any) -> dict[str, Any]:
        data = handler(self)
        for name in self.BACKENDS:
            if name != self.backend:
                data.pop(name, None)
        return data

    def keyed_dump(self) -> dict[str, Any]:
        data = super().keyed_dump()
        for name in self.BACKENDS:
            if name != self.backend:
                data.pop(name, None)
        return data

    @property
    def active(self) -> Any:
        """The selected backend's settings."""
        return getattr(self, self.backend)
