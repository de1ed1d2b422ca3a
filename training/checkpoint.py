"""Full, atomic training checkpoints.

A checkpoint holds everything the next step depends on -- model, EMA,
optimizer, LR scheduler, the method's state (memories, Fisher, importance,
teacher), RNG states, and the position in the run (stage, next epoch, global
and stage step counts, accumulated stage seconds, per-epoch losses) -- unlike
NoMaD's bare ``state_dict`` files, which cannot resume an optimizer or a
schedule.

Writes go to a temporary file in the same directory, are fsynced, and are
renamed over ``latest.pt`` in one step, so a kill at any moment leaves the
previous checkpoint intact. At each stage end the same file is also kept as
``stage-NN-<scene>.pt`` (the "1~X" model the paper evaluates).

Everything stored is tensors, numbers, strings, lists and dicts, so loading
uses ``torch.load(weights_only=True)``: a checkpoint cannot run code.
"""

from __future__ import annotations

import os
import shutil
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from pipeline.errors import StoreError
from pipeline.temporaries import temporary_beside, write_atomic

CHECKPOINT_FORMAT = 1
LATEST = "latest.pt"


@dataclass
class Position:
    """Where a run stands: ``epoch`` is the next epoch to train in ``stage``."""

    stage: int = 0
    epoch: int = 0
    stage_done: bool = False
    global_step: int = 0
    stage_steps: int = 0
    stage_seconds: float = 0.0
    #: seconds of stage_seconds spent in the method's per-step hooks (replay draws, memory insertion, SI)
    hook_seconds: float = 0.0
    epoch_losses: list[dict[str, float]] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        return {
            "stage": self.stage,
            "epoch": self.epoch,
            "stage_done": self.stage_done,
            "global_step": self.global_step,
            "stage_steps": self.stage_steps,
            "stage_seconds": self.stage_seconds,
            "hook_seconds": self.hook_seconds,
            "epoch_losses": list(self.epoch_losses),
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Position:
        """The position in ``d``; TypeError when a field has the wrong kind (a foreign or damaged checkpoint).

        Checked here so that bad contents fail while the checkpoint is being read, not
        later in the training loop, where they would look like a bug.
        """
        pos = cls(**d)
        kinds: dict[str, tuple[type, ...]] = {"stage_done": (bool,), "stage_seconds": (int, float), "hook_seconds": (int, float)}
        for name in ("stage", "epoch", "global_step", "stage_steps", "stage_done", "stage_seconds", "hook_seconds"):
            value = getattr(pos, name)
            allowed = kinds.get(name, (int,))
            if not isinstance(value, allowed) or (isinstance(value, bool) and bool not in allowed):
                raise TypeError(f"position.{name} is {value!r}, not {' or '.join(k.__name__ for k in allowed)}")
        if not isinstance(pos.epoch_losses, list):
            raise TypeError(f"position.epoch_losses is a {type(pos.epoch_losses).__name__}, not a list")
        return pos


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def save_atomic(obj: dict[str, Any], path: Path) -> None:
    write_atomic(path, lambda f: torch.save(obj, f))
    _fsync_dir(path.parent)


def save_checkpoint(directory: Path, payload: dict[str, Any], stage_name: str | None = None) -> Path:
    """Write ``latest.pt``; with ``stage_name`` also keep a copy as the stage's checkpoint."""
    payload = {"format": CHECKPOINT_FORMAT, **payload}
    latest = directory / LATEST
    save_atomic(payload, latest)
    if stage_name is not None:
        keep_stage_copy(directory, int(payload["position"]["stage"]), stage_name)
    return latest


def stage_checkpoint_path(directory: Path, stage: int, stage_name: str) -> Path:
    return directory / f"stage-{stage + 1:02d}-{stage_name}.pt"


def keep_stage_copy(directory: Path, stage: int, stage_name: str) -> Path:
    """Copy ``latest.pt`` (a finished stage) to ``stage-NN-<scene>.pt``, atomically."""
    dest = stage_checkpoint_path(directory, stage, stage_name)
    tmp = temporary_beside(dest)
    shutil.copyfile(directory / LATEST, tmp)
    os.replace(tmp, dest)
    _fsync_dir(directory)
    return dest


class CheckpointError(StoreError):
    """A checkpoint in a run directory cannot be read, or does not hold what this version writes."""


#: what reading a torn, foreign or hostile checkpoint's contents raises (torch raises many kinds)
CHECKPOINT_CONTENT_ERRORS = (KeyError, IndexError, TypeError, ValueError, AttributeError, RuntimeError)


def unusable_checkpoint(path: Path, exc: BaseException) -> CheckpointError:
    return CheckpointError(
        f"{path}: not a checkpoint this version can use ({type(exc).__name__}: {str(exc)[:200]}); "
        "move it out of the run's checkpoints/ (the run then resumes from the one before, or starts over)"
    )


@contextmanager
def reading_checkpoint(path: Path) -> Iterator[None]:
    """Report what reading a loaded checkpoint's contents raises as :class:`CheckpointError` naming ``path``.

    Wrap only the code that takes values out of the checkpoint: the errors it
    converts (KeyError, ValueError, ...) are also what a bug or a bad config
    raises, and those must surface as themselves, not as a damaged checkpoint.
    """
    try:
        yield
    except CHECKPOINT_CONTENT_ERRORS as exc:
        raise unusable_checkpoint(path, exc) from None


def load_checkpoint(path: Path) -> dict[str, Any]:
    try:
        with warnings.catch_warnings():
            # a bare pickle makes torch warn about its protocol before refusing it; the refusal below says it all
            warnings.filterwarnings("ignore", message="Detected pickle protocol", category=UserWarning)
            data = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - pickle, zip and torch errors of every kind: never trusted
        raise unusable_checkpoint(path, exc) from None
    if not isinstance(data, dict):
        raise unusable_checkpoint(path, TypeError(f"it holds a {type(data).__name__}, not a dict"))
    if data.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{path}: checkpoint format {data.get('format')!r}, this version reads {CHECKPOINT_FORMAT}")
    return data


def latest_checkpoint(directory: Path) -> Path | None:
    p = directory / LATEST
    return p if p.exists() else None


def stage_checkpoints(directory: Path) -> list[Path]:
    return sorted(directory.glob("stage-*.pt"))


def resume_checkpoint(directory: Path) -> Path | None:
    """``latest.pt``, else the last stage's checkpoint: what a run resumes from.

    Why the fallback: a damaged ``latest.pt`` is refused with the advice to move it away, and the
    run should then go on from the last finished stage rather than train every stage again.
    """
    latest = latest_checkpoint(directory)
    if latest is not None:
        return latest
    numbered = [(int(n), p) for p in stage_checkpoints(directory) if (n := p.name.split("-")[1]).isdigit()]
    return max(numbered)[1] if numbered else None


def rng_state(generator: torch.Generator) -> dict[str, Any]:
    return {"torch": torch.get_rng_state(), "generator": generator.get_state()}


def restore_rng(state: dict[str, Any], generator: torch.Generator) -> None:
    torch.set_rng_state(state["torch"])
    generator.set_state(state["generator"])
