"""``python crash_rank.py RANK N ARGS...`` (a torchrun worker): ``xres ARGS`` whose rank RANK
leaves the process with ``os._exit(3)`` when it starts its N-th match, as a rank killed in the
middle of its share. It sets ``xres.distributed.share.method_hook`` before the CLI runs: the
crash lives here, production code has no switch for it."""

from __future__ import annotations

import os
import sys

EXIT_CODE = 3


class CrashAt:
    """``method`` that leaves the process at its ``at``-th match (a warm-up is no match)."""

    def __init__(self, method, at: int):
        self._method, self._at, self._calls = method, at, 0
        self.name = method.name

    def describe(self):
        return self._method.describe()

    def warm_up(self):
        if hasattr(self._method, "warm_up"):
            self._method.warm_up()

    def match(self, *args, **kwargs):
        self._calls += 1
        if self._calls == self._at:
            os._exit(EXIT_CODE)
        return self._method.match(*args, **kwargs)


def crash_hook(rank: int, at: int):
    """A ``method_hook`` under which rank ``rank`` leaves at its ``at``-th match."""

    def hook(method, this_rank: int):
        return CrashAt(method, at) if this_rank == rank else method

    return hook


if __name__ == "__main__":
    from xres.cli import main
    from xres.distributed import share

    rank, at, *args = sys.argv[1:]
    share.method_hook = crash_hook(int(rank), int(at))
    sys.argv = ["xres", *args]
    main()
