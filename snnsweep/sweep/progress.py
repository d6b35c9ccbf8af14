"""Live progress of a sweep on the terminal (rich): done / running / failed and an ETA."""
from __future__ import annotations

import time

from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn


class RichReporter:
    """Implements snnsweep.sweep.driver.Reporter. The ETA uses the trials done in this run only,
    counting a running population's members by the fraction of their budget already trained."""

    def __init__(self, console: Console | None = None) -> None:
        self.console = console or Console(stderr=True)
        self.progress: Progress | None = None
        self.task = None
        self.t0 = 0.0
        self.base = 0

    def start(self, sweep: str, total: int, done: int, failed: int) -> None:
        self.t0, self.base = time.monotonic(), done + failed
        self.progress = Progress(
            TextColumn("[bold]{task.description}"), BarColumn(), TextColumn("{task.completed:.0f}/{task.total:.0f}"),
            TextColumn("{task.fields[status]}"), TimeElapsedColumn(), TextColumn("ETA {task.fields[eta]}"),
            console=self.console, transient=False, refresh_per_second=2,
        )
        self.progress.start()
        self.task = self.progress.add_task(sweep, total=total, completed=done + failed,
                                           status=f"done {done}  running 0  failed {failed}", eta="-")

    def update(self, done: int, failed: int, running: int, partial: float) -> None:
        if self.progress is None:
            return
        finished = done + failed
        progressed = finished - self.base + partial
        elapsed = time.monotonic() - self.t0
        total = self.progress.tasks[0].total or 0
        remaining = max(total - finished - partial, 0.0)
        eta = _fmt(elapsed / progressed * remaining) if progressed > 0 else "-"
        self.progress.update(self.task, completed=finished,
                             status=f"done {done}  running {running}  failed {failed}", eta=eta)

    def stop(self) -> None:
        if self.progress is not None:
            self.progress.stop()
            self.progress = None


def _fmt(seconds: float) -> str:
    s = int(seconds)
    return f"{s // 3600}:{s % 3600 // 60:02d}:{s % 60:02d}"
