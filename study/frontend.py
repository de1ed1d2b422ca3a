"""What a study needs from the program that runs it, passed in so that ``study`` never imports the CLI.

:class:`StudySession` is the part of the caller's session the study uses;
:class:`SessionFactory` rebuilds one in each worker process from
:class:`study.jobs.SessionArgs`; :class:`StudyFrontend` bundles the factory
with the caller's progress displays. ``cli.session.Session`` is both a
session and its factory; the ``study`` and ``demo`` commands build the
front end (:func:`cli.study.study_frontend`).
"""

from __future__ import annotations

from collections.abc import Callable
from contextlib import AbstractContextManager
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Protocol

if TYPE_CHECKING:
    from pipeline.config import LoadedConfig
    from pipeline.runner import Runner, RunEvents
    from pipeline.store import ArtifactStore
    from sim.generate import ProgressFn

Echo = Callable[[str], None]


class StudySession(Protocol):
    """The config, store and runner of the project the study runs in."""

    config_path: Path | None
    overrides: list[str]

    def load(self) -> LoadedConfig: ...

    def artifacts_root(self, loaded: LoadedConfig | None) -> Path | str | None: ...

    def runner(self) -> Runner: ...

    def store(self) -> ArtifactStore: ...


class SessionFactory(Protocol):
    """Builds a session in a worker process; it travels to the worker pickled, so it must be a module-level
    class or function."""

    def __call__(self, *, config_path: Path, artifacts: Path | None, overrides: list[str]) -> StudySession: ...


@dataclass(frozen=True)
class StudyFrontend:
    """The caller's session factory and the displays the study reports through."""

    make_session: SessionFactory
    #: given the recordings folder, the callback that shows the simulator's per-file events
    sim_progress: Callable[[Path], ProgressFn]
    #: a fresh display of the extraction's stages (the runner's events), entered around the run
    extraction_events: Callable[[], AbstractContextManager[RunEvents]]
    echo: Echo = print
