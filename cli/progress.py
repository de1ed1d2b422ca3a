"""Draws a run on the terminal: one progress bar per running stage, one line per result."""

from __future__ import annotations

from types import TracebackType

from rich.console import Console
from rich.markup import escape
from rich.progress import BarColumn, MofNCompleteColumn, Progress, SpinnerColumn, TextColumn, TimeElapsedColumn, TimeRemainingColumn

from cli.verbosity import Verbosity
from pipeline.runner import PlanNode
from pipeline.store import Entry


def human_bytes(n: float) -> str:
    for unit in ("B", "KiB", "MiB", "GiB", "TiB"):
        if abs(n) < 1024 or unit == "TiB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    return f"{n:.1f} TiB"


class _Task:
    def __init__(self, progress: Progress, task_id: int) -> None:
        self._p = progress
        self._id = task_id

    def set_total(self, total: int | None) -> None:
        self._p.update(self._id, total=total)

    def advance(self, n: int = 1) -> None:
        self._p.advance(self._id, n)


class RichEvents:
    """Progress bars, a line per built entry and every warning, on stderr; with
    ``Verbosity.QUIET`` none of them, the warnings counted for the summary instead."""

    def __init__(self, console: Console | None = None, verbosity: Verbosity = Verbosity.NORMAL) -> None:
        self.console = console or Console(stderr=True)
        self.quiet = verbosity <= Verbosity.QUIET
        self.hidden: dict[str, int] = {}  #: entry key -> warnings not printed (quiet)
        self._progress = Progress(
            SpinnerColumn(),
            TextColumn("{task.description}"),
            BarColumn(),
            MofNCompleteColumn(),
            TimeElapsedColumn(),
            TimeRemainingColumn(),
            console=self.console,
            transient=True,
            disable=self.quiet,
        )
        self._tasks: dict[str, int] = {}

    def __enter__(self) -> RichEvents:
        self._progress.start()
        return self

    def __exit__(self, et: type[BaseException] | None, e: BaseException | None, tb: TracebackType | None) -> None:
        self._progress.stop()

    def stage_started(self, node: PlanNode) -> _Task:
        tid = self._progress.add_task(escape(node.label), total=None)  # the description is markup too
        self._tasks[node.key] = tid
        return _Task(self._progress, tid)

    def stage_finished(self, node: PlanNode, entry: Entry, seconds: float, reused: bool) -> None:
        tid = self._tasks.pop(node.key, None)
        if tid is not None:
            self._progress.remove_task(tid)
        if self.quiet:
            return
        how = "reused (built by another process)" if reused else f"built in {seconds:.1f}s"
        self._progress.console.print(
            f"[green]✓[/] {escape(node.label)} {entry.num_rows} rows, {human_bytes(entry.size_bytes)}, {how}  [dim]{node.key[:12]}[/]"
        )

    def warning(self, node: PlanNode, message: str) -> None:
        if self.quiet:
            self.hidden[node.key] = self.hidden.get(node.key, 0) + 1
            return
        self._progress.console.print(f"[yellow]warning[/] {escape(node.label)}: {escape(message)}")  # text, not markup

    def hidden_warnings_note(self) -> str:
        """One line for the warnings -q kept off the terminal ('' when none): never silently dropped."""
        if not self.hidden:
            return ""
        n = sum(self.hidden.values())
        keys = ", ".join(k[:12] for k in self.hidden)
        return (
            f"{n} warning{'s' if n > 1 else ''} not shown (-q); the entries' manifests keep them: "
            f"hyperdcm-pipe cache show KEY for {keys}"
        )
