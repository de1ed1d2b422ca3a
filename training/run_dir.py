"""Run directories: where one training run keeps its checkpoints and results.

A run is named by a hash of everything that determines its results: the
method and the settings it reads, the scene order, preset, epochs, seed, the
fully resolved policy/train/method configs, the keys of every artifact it
reads, and the trainer's code version. Rerunning the same command therefore
finds the same directory and resumes it; changing anything -- a setting, a
scene's frames, the code version -- starts a new run instead of silently
mixing two.

Layout, in the artifact store's work area ``runs`` (``ArtifactStore.workdir``,
so a store moved or shared carries its runs along)::

    <store>/runs/<run-id>/run.json          the spec (inputs, configs) and the run id
    <store>/runs/<run-id>/checkpoints/      latest.pt (atomic) + stage-NN-<scene>.pt
    <store>/runs/<run-id>/results.parquet   one row per (stage, evaluated scene)
    <store>/runs/<run-id>/results.json      the same rows, for people and scripts

The artifact keys a run read are pinned (``ArtifactStore.pin("run-<id>")``),
so ``hyperdcm-pipe cache gc`` never deletes data a run's results depend on.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pipeline.errors import HyperdcmError
from pipeline.keys import content_key
from pipeline.locks import KeyLock, LockMode
from pipeline.plain import plain
from pipeline.store import ArtifactStore
from pipeline.temporaries import remove_dead_writers_temporaries, write_atomic

#: bump when the trainer would produce different results from the same spec (tests/test_run_identity.py
#: pins what a seed draws under each version: samples, goal masks, view shifts, replay)
TRAINER_VERSION = "2"  # 2: SI integrates the task gradient; cluster memories share an exact budget
RUNS_DIR = "runs"


@dataclass(frozen=True)
class RunSpec:
    """Everything that determines a run's results."""

    method: str
    scenes: tuple[str, ...]
    preset: str
    seed: int
    policy: dict[str, Any]
    train: dict[str, Any]
    method_config: dict[str, Any]
    inputs: dict[str, list[str]] = field(default_factory=dict)  # scene -> artifact keys read

    def to_dict(self) -> dict[str, Any]:
        return {
            "method": self.method,
            "scenes": list(self.scenes),
            "preset": self.preset,
            "seed": self.seed,
            "policy": self.policy,
            "train": self.train,
            "method_config": self.method_config,
            "inputs": self.inputs,
            "trainer_version": TRAINER_VERSION,
        }

    @property
    def run_id(self) -> str:
        return f"{self.method}-{content_key(self.to_dict())[:12]}"

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> RunSpec:
        # what tuple() and int() would quietly accept: "scenes": "AB" as A and B, "seed": true as 1
        if isinstance(d["scenes"], str) or isinstance(d["seed"], bool) or not isinstance(d["preset"], str):
            raise TypeError("scenes must be a list, seed a whole number and preset a name")
        return cls(
            method=d["method"],
            scenes=tuple(d["scenes"]),
            preset=d["preset"],
            seed=int(d["seed"]),
            policy=d["policy"],
            train=d["train"],
            method_config=d["method_config"],
            inputs={k: list(v) for k, v in d.get("inputs", {}).items()},
        )


def write_json_atomic(path: Path, data: Any) -> None:
    body = (json.dumps(plain(data), indent=2, sort_keys=True) + "\n").encode()
    write_atomic(path, lambda f: f.write(body))


class RunDir:
    """One run's directory (created on first use)."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)

    @property
    def checkpoints(self) -> Path:
        return self.path / "checkpoints"

    @property
    def results_parquet(self) -> Path:
        return self.path / "results.parquet"

    @property
    def results_json(self) -> Path:
        return self.path / "results.json"

    @property
    def predictions_parquet(self) -> Path:
        return self.path / "predictions.parquet"

    @property
    def spec_path(self) -> Path:
        return self.path / "run.json"

    @property
    def run_id(self) -> str:
        return self.path.name

    @property
    def training_lock_path(self) -> Path:
        return self.path / ".training.lock"

    def training_lock(self, mode: LockMode) -> KeyLock:
        """The lock whoever trains this run holds (`train`, a study's job): without it two processes would
        train the run at once, each resuming from the other's checkpoints. It waits as long as the other
        trains; whoever waited then finds the run as the other left it (usually complete)."""
        import math

        from pipeline.locks import make_lock

        return make_lock(mode, self.training_lock_path, timeout_s=math.inf)

    def spec(self) -> RunSpec:
        try:
            spec = RunSpec.from_dict(json.loads(self.spec_path.read_text())["spec"])
            spec.run_id  # noqa: B018 -- hashing every field refuses NaN and values no key can hold, here and not later
            return spec
        # TypeError, AttributeError, ValueError: valid JSON of the wrong shape (a list, "scenes": 3, "seed": "x");
        # OverflowError: "seed": 1e999; RecursionError: nesting no reader can follow
        except (OSError, KeyError, TypeError, AttributeError, ValueError, OverflowError, RecursionError) as exc:
            why = f"no field {exc.args[0]!r}" if isinstance(exc, KeyError) and exc.args else str(exc)
            raise HyperdcmError(
                f"{self.spec_path}: not a readable run spec ({why}); it was edited or written by another version: "
                "move the run folder out of the store's runs/ (a train command with the same arguments starts it again)"
            ) from None

    def initialise(self, spec: RunSpec, store: ArtifactStore) -> None:
        """Create the directory, write run.json (once), pin the artifact keys, drop a killed writer's temporaries."""
        self.checkpoints.mkdir(parents=True, exist_ok=True)
        for folder in (self.path, self.checkpoints):  # results and run.json beside, checkpoints below
            remove_dead_writers_temporaries(folder)
        if not self.spec_path.exists():
            write_json_atomic(self.spec_path, {"run_id": spec.run_id, "spec": spec.to_dict()})
        store.pin(f"run-{spec.run_id}", [k for keys in spec.inputs.values() for k in keys])


def runs_root(store: ArtifactStore) -> Path:
    """The store's work area of training runs (StoreError for an object store: runs need a directory)."""
    return store.workdir(RUNS_DIR)


def run_dir_for(store: ArtifactStore, spec: RunSpec) -> RunDir:
    return RunDir(runs_root(store) / spec.run_id)


def find_run(store: ArtifactStore, name: str) -> RunDir:
    """A run by directory path, full id or unique id prefix (``hyperdcm-pipe memory show RUN``)."""
    p = Path(name)
    if (p / "run.json").exists():
        return RunDir(p)
    root = runs_root(store)
    if root.exists() and not root.is_dir():  # listing it would end in a NotADirectoryError traceback
        raise HyperdcmError(f"run id {name!r} is looked up in {root}, which is a file, not the store's runs folder: move it away, or pass the run directory")
    if not name.strip():
        raise HyperdcmError(f"run id {name!r} names no run; pass a run id, a unique prefix of one, or a run directory")
    hits = sorted(d for d in root.iterdir() if d.is_dir() and d.name.startswith(name)) if root.exists() else []
    exact = [d for d in hits if d.name == name]
    hits = exact or hits  # a whole id is that run, even beside a copy named after it ("<id>.bak")
    if not hits:
        known = ", ".join(d.name for d in sorted(root.iterdir())[:8]) if root.exists() else "none"
        raise HyperdcmError(f"no training run {name!r} in {root} (runs: {known or 'none'}); pass a run id or a run directory")
    if len(hits) > 1:
        raise HyperdcmError(f"run prefix {name!r} is ambiguous: {', '.join(h.name for h in hits[:5])}; give more of the id")
    return RunDir(hits[0])
