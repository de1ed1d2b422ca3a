"""Draws a run on the terminal: one progress bar per running stage, one line per result."""

from __future__ import annotations

from types import TracebackType

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, SpinnerColumn, TextColumn, TimeElapsedColumn, TimeRemainingColumn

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
    def __init__(self, console: Console | None = None) -> None:
        self.console = console or Console(stderr=True)
        self._progress = Progress(
            SpinnerColumn(),
            TextColumn("{task.description}"),
            BarColumn(),
            MofNCompleteColumn(),
            TimeElapsedColumn(),
            TimeRemainingColumn(),
            console=self.console,
            transient=True,
        )
        self._tasks: dict[str, int] = {}

    def __enter__(self) -> RichEvents:
        self._progress.start()
        return self

    def __exit__(self, et: type[BaseException] | None, e: BaseException | None, tb: TracebackType | None) -> None:
        self._progress.stop()

    def stage_started(self, node: PlanNode) -> _Task:
        tid = self._progress.add_task(node.label, total=None)
        self._tasks[node.key] = tid
        return _Task(self._progress, tid)

    def stage_finished(self, node: PlanNode, entry: Entry, seconds: float, reused: bool) -> None:
        tid = self._tasks.pop(node.key, None)
        if tid is not None:
            self._progress.remove_task(tid)
        how = "reused (built by another process)" if reused else f"built in {seconds:.1f}s"
        self._progress.console.print(
            f"[green]✓[/] {node.label} {entry.num_rows} rows, {human_bytes(entry.size_bytes)}, {how}  [dim]{node.key[:12]}[/]"
        )

    def warning(self, node: PlanNode, message: str) -> None:
        self._progress.console.print(f"[yellow]warning[/] {node.label}: {message}")
