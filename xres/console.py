"""Consoles: results on stdout, progress and messages on stderr; one-line errors."""

from __future__ import annotations

import sys
from contextlib import contextmanager

from rich.console import Console

out = Console(highlight=False)
err = Console(stderr=True, highlight=False)


def note(message: str) -> None:
    """A message for the user (stderr)."""
    err.print(message, markup=False)


def fail(message: str, code: int = 2) -> None:
    """Print one line 'error: ...' on stderr and exit; never a traceback."""
    first = " ".join(str(message).split())
    err.print(f"error: {first}", markup=False, soft_wrap=True)
    sys.exit(code)


@contextmanager
def progress(total: int, description: str):
    """A rich progress bar with ETA on a terminal; plain lines otherwise.

    Yields ``advance(n=1, label=None)``.
    """
    if err.is_terminal:
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            TextColumn,
            TimeElapsedColumn,
            TimeRemainingColumn,
        )

        with Progress(
            TextColumn("{task.description}"),
            BarColumn(),
            MofNCompleteColumn(),
            TimeElapsedColumn(),
            TimeRemainingColumn(),
            console=err,
            transient=False,
        ) as bar:
            task = bar.add_task(description, total=total)

            def advance(n: int = 1, label: str | None = None) -> None:
                bar.update(task, advance=n, description=label or description)

            yield advance
    else:
        done = [0]
        step = max(1, total // 20)

        def advance(n: int = 1, label: str | None = None) -> None:
            done[0] += n
            if done[0] == total or done[0] % step == 0:
                print(f"{label or description}: {done[0]}/{total}", file=sys.stderr, flush=True)

        yield advance
