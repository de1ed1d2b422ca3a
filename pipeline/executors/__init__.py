"""Executors: where a stage's work runs once the runner has decided to build an entry.

The runner plans (keys, HIT/MISS), holds the per-key lock, opens the entry's
writer and commits it; an executor only turns a stage and its context into
record batches. So every executor commits through the same store, under the
same locks, with the same keys, and skips the same HITs.

* :class:`LocalExecutor` (default): ``stage.run(ctx)`` in this process.
* :class:`~pipeline.executors.ray_executor.RayExecutor` (``--executor ray``):
  frame-wise stages (:class:`~pipeline.batch.BatchStage`: caption, triples,
  embed, visfeat) as Ray Data ``map_batches`` over an actor pool; the other
  stages as locally. Needs the ``ray`` extra; this package never imports ray
  until a stage actually runs on it.
"""

from __future__ import annotations

import importlib.util
from collections.abc import Iterator, Sequence
from typing import TYPE_CHECKING, Any, Protocol

from pipeline.errors import ConfigError
from pipeline.executors.settings import ExecutorSettings

if TYPE_CHECKING:  # kept out of the import: pipeline.config (hence --help) imports this package
    import pyarrow as pa

    from pipeline.config import LoadedConfig
    from pipeline.stage import Stage, StageContext

KINDS = ("local", "ray")
RAY_INSTALL_HINT = "pip install 'hyperdcm-pipe[ray]' (or pip install 'ray[data]>=2.40,<3')"


class Executor(Protocol):
    name: str

    def run_stage(self, stage: Stage[Any], ctx: StageContext[Any]) -> Iterator[pa.RecordBatch]: ...

    def close(self) -> None: ...

    def __enter__(self) -> Executor: ...

    def __exit__(self, *exc: object) -> None: ...


class LocalExecutor:
    name = "local"

    def run_stage(self, stage: Stage[Any], ctx: StageContext[Any]) -> Iterator[pa.RecordBatch]:
        return stage.run(ctx)

    def close(self) -> None:
        pass

    def __enter__(self) -> LocalExecutor:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def ray_available() -> bool:
    """Whether ``import ray`` can work, without importing it."""
    try:
        return importlib.util.find_spec("ray") is not None
    except (ImportError, ValueError):
        return False


def require_ray(what: str = "--executor ray") -> None:
    if not ray_available():
        raise ConfigError(f"{what} needs Ray, which is not installed here: {RAY_INSTALL_HINT}")


def make_executor(
    kind: str | None,
    settings: ExecutorSettings | None = None,
    stage_names: Sequence[str] = (),
    where: str = "hyperdcm.toml",
    address: str | None = None,
) -> Executor:
    """The executor ``kind`` names (None: ``settings.kind``); ``address`` overrides ``[executor.ray] address``."""
    settings = settings or ExecutorSettings()
    chosen = kind or settings.kind
    if chosen not in KINDS:
        raise ConfigError(f"--executor {chosen!r}: choose one of {', '.join(KINDS)}")
    if chosen == "local":
        if address is not None:
            raise ConfigError("--ray-address needs --executor ray")
        return LocalExecutor()
    require_ray()
    ray_settings = settings.ray
    unknown = [s for s in ray_settings.stages if stage_names and s not in stage_names]
    if unknown:
        raise ConfigError(f"{where}: unknown stage '[executor.ray.stages.{unknown[0]}]'; known stages: {', '.join(stage_names)}")
    if address is not None:
        ray_settings = ray_settings.model_copy(update={"address": address})
    from pipeline.executors.ray_executor import RayExecutor  # imports no ray at module level

    return RayExecutor(ray_settings)


def executor_for_run(loaded: LoadedConfig, stage_names: Sequence[str], kind: str | None, address: str | None) -> Executor:
    """What `hyperdcm-pipe run --executor KIND [--ray-address A]` runs on."""
    return make_executor(kind, loaded.config.executor, stage_names, loaded.where, address)
