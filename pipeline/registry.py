"""Which stages exist and which names run them, imported only when used.

Stage classes are named by "module:Class" strings so that listing stages,
validating configs and answering cache queries never imports a model
library; a stage's heavy imports happen when its class (or its ``run``) is
first needed.
"""

from __future__ import annotations

import importlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from pipeline.errors import UnknownStageError
from pipeline.stage import Stage


@dataclass
class StageRegistry:
    # stage name -> "package.module:ClassName" (or the class itself, for tests)
    specs: Mapping[str, str | type[Stage]]
    # target name -> the stages it means, e.g. "extract" -> ("project", "visfeat")
    targets: Mapping[str, Sequence[str]] = field(default_factory=dict)
    _loaded: dict[str, Stage] = field(default_factory=dict, repr=False)

    @property
    def names(self) -> list[str]:
        return list(self.specs)

    def stage(self, name: str) -> Stage:
        if name not in self._loaded:
            spec = self.specs.get(name)
            if spec is None:
                raise UnknownStageError(f"unknown stage '{name}'; known: {', '.join(self.targets_and_stages())}")
            if isinstance(spec, str):
                cls = _stage_class(name, spec)
            else:
                cls = spec
            self._loaded[name] = cls()
        return self._loaded[name]

    def targets_and_stages(self) -> list[str]:
        return [*self.targets, *self.specs]

    def resolve_target(self, name: str) -> list[str]:
        if name in self.targets:
            return list(self.targets[name])
        if name in self.specs:
            return [name]
        raise UnknownStageError(f"unknown stage or target '{name}'; choose one of: {', '.join(self.targets_and_stages())}")

    def upstream_order(self, names: Sequence[str]) -> list[str]:
        """``names`` and everything they read, each after its inputs."""
        order: list[str] = []
        visiting: set[str] = set()

        def visit(n: str) -> None:
            if n in order:
                return
            if n in visiting:
                raise UnknownStageError(f"stage '{n}' depends on itself")
            visiting.add(n)
            for dep in self.stage(n).inputs:
                visit(dep)
            visiting.discard(n)
            order.append(n)

        for n in names:
            visit(n)
        return order


def load_registry(base: StageRegistry, plugins: Sequence[str]) -> StageRegistry:
    """``base`` plus the stages and targets of each plugin module."""
    from pipeline.errors import ConfigError

    specs = dict(base.specs)
    targets = dict(base.targets)
    for name in plugins:
        try:
            module = importlib.import_module(name)
        except ImportError as exc:
            raise ConfigError(f"project.plugins: cannot import '{name}' ({exc}); install it or fix the name") from None
        except Exception as exc:  # the plugin's own code failed at import (a SyntaxError, its own raise): for its author to fix, not a bug of ours
            where = f" at {Path(exc.filename).name} line {exc.lineno}" if isinstance(exc, SyntaxError) and exc.filename else ""
            raise ConfigError(f"project.plugins: importing '{name}' failed ({type(exc).__name__}{where}: {exc}); fix the plugin") from None
        extra = getattr(module, "STAGE_SPECS", None)
        if not isinstance(extra, Mapping):
            raise ConfigError(f"project.plugins: module '{name}' defines no STAGE_SPECS mapping")
        specs.update(extra)
        targets.update(getattr(module, "TARGETS", {}))
    return StageRegistry(specs=specs, targets=targets)


def _stage_class(name: str, spec: str) -> type[Stage]:
    """The class a ``"module:Class"`` spec names, or a ConfigError saying which part of the spec is wrong."""
    from pipeline.errors import ConfigError

    module_name, _, cls_name = spec.partition(":")
    try:
        module = importlib.import_module(module_name)
    except Exception as exc:  # whatever the import raised, the spec (or its module) is what the user fixes
        raise ConfigError(f"stage '{name}' = '{spec}': importing {module_name} failed ({type(exc).__name__}: {exc}); fix the STAGE_SPECS entry or the module") from None
    cls = getattr(module, cls_name, None)
    if cls is None:
        raise ConfigError(f"stage '{name}' = '{spec}': module {module_name} has no attribute {cls_name!r}; fix the STAGE_SPECS entry")
    return cls
