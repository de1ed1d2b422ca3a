"""The ``[executor]`` table of ``hyperdcm.toml``.

.. code-block:: toml

    [executor]
    kind = "local"              # or "ray"; `run --executor` overrides it

    [executor.ray]
    address = "auto"            # join a running cluster; unset: start a local instance
    num_cpus = 8                # local instance only

    [executor.ray.stages.caption]
    num_gpus = 1                # per actor (GPU stages run on an actor pool)
    concurrency = [1, 4]        # actor pool: fixed size, or [min, max] to autoscale
    batch_size = 64             # distinct frames per map_batches call (= journal shard)

No setting here can change an entry's rows, so none of them is part of a key.
"""

from __future__ import annotations

from typing import Any, Literal

from pydantic import Field, field_validator

from pipeline.strict import StrictModel


class RayStageSettings(StrictModel):
    """How one frame-wise stage runs on Ray Data."""

    batch_size: int | None = Field(
        None,
        ge=1,
        description="Rows per map_batches call. caption/triples: distinct items, each call's result is one journal "
        "shard (default: the stage's shard_size). embed/visfeat batch by their keyed batch_graphs/batch_size and "
        "take no other value.",
    )
    compute: Literal["auto", "actors", "tasks"] = Field(
        "auto",
        description="actors: a pool of callable-class actors, setup() (the model load) once per actor; Ray Data "
        "starts a fresh pool for every entry. tasks: Ray tasks on Ray's long-lived worker processes, setup() "
        "once per process and stage config (kept there for the next entries), so no start-up per entry; CPU "
        "only (a cached model cannot follow a task to another GPU). auto: actors when num_gpus > 0, else tasks.",
    )
    concurrency: int | tuple[int, int] | None = Field(
        None,
        description="Actor pool size (model loaded once per actor): n, or [min, max] to autoscale; with "
        "compute = 'tasks', the most tasks at once. Default: as many as the cluster's CPUs (GPUs with "
        "num_gpus > 0) hold, at most one per batch.",
    )
    num_cpus: float = Field(1.0, gt=0, description="CPUs reserved per actor (also its torch threads).")
    num_gpus: float = Field(0.0, ge=0, description="GPUs per actor; fractions share a GPU.")
    memory_mb: int | None = Field(None, ge=1, description="Heap memory reserved per actor.")
    max_tasks_in_flight_per_actor: int | None = Field(None, ge=1, description="Batches queued per actor.")
    max_retries: int = Field(
        3,
        ge=0,
        description="Times a batch is run again after its worker died (killed for memory, a crash) before the stage "
        "fails; Ray Data's default retries forever, so a batch that kills every worker would hang the run.",
    )

    @field_validator("concurrency")
    @classmethod
    def _pool(cls, v: int | tuple[int, int] | None) -> int | tuple[int, int] | None:
        if isinstance(v, int) and v < 1:
            raise ValueError("must be at least 1")
        if isinstance(v, tuple) and not (1 <= v[0] <= v[1]):
            raise ValueError("[min, max] needs 1 <= min <= max")
        return v


class RaySettings(StrictModel):
    address: str | None = Field(
        None,
        description="Cluster to join: 'auto' (the running one, e.g. after `ray start --head`), 'ray://host:10001'. "
        "Unset: start a local Ray instance for the run and stop it after.",
    )
    num_cpus: int | None = Field(None, ge=1, description="CPUs of the local instance (default: all).")
    num_gpus: int | None = Field(None, ge=0, description="GPUs of the local instance (default: all).")
    object_store_memory_mb: int | None = Field(None, ge=64, description="Object store of the local instance.")
    runtime_env: dict[str, Any] = Field(
        default_factory=dict,
        description="Ray runtime_env for the workers (a remote cluster needs this project importable there, "
        "e.g. {pip = ['hyperdcm-pipe']} or {working_dir = '.'}).",
    )
    progress_bars: bool = Field(False, description="Show Ray Data's own progress bars and logs.")
    stages: dict[str, RayStageSettings] = Field(default_factory=dict, description="Per-stage settings by stage name.")

    def for_stage(self, name: str) -> RayStageSettings:
        """The settings of stage ``name`` (defaults where it has no table)."""
        return self.stages.get(name) or RayStageSettings()


class ExecutorSettings(StrictModel):
    kind: Literal["local", "ray"] = Field("local", description="Default executor of `run` (`--executor` overrides).")
    ray: RaySettings = Field(default_factory=RaySettings)
