"""A rank's console messages (stderr) held in memory until its log file is open: ranks other
than 0 stay silent on the terminal, and what they said goes to their log
(:meth:`xres.distributed.group.Group.open_log`)."""

from __future__ import annotations

import io

_HELD: list = []


def hold_messages() -> None:
    """Keep this process's console messages (stderr) in memory until :meth:`Group.open_log`
    writes them to its log file: what ranks other than 0 do, so only rank 0 talks."""
    from xres import console

    _HELD.append(console.err.file)
    console.err.file = io.StringIO()


def release_messages() -> None:
    """Give the console its stderr back (after :func:`hold_messages`)."""
    from xres import console

    while _HELD:
        console.err.file = _HELD.pop()
