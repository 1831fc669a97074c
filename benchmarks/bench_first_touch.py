"""How fast this machine gives a process fresh memory: the first write of a new tensor, against
a write of memory already touched, and after pauses.

    python benchmarks/bench_first_touch.py                       # 7.46 GB (C at 3840 px)
    python benchmarks/bench_first_touch.py --gigabytes 1.13 --pauses 0,5,20

A match writes its largest tensors into fresh memory: the coarse correlation C (43200^2
floats, 7.46 GB, at 3840 px), the backbone's activations. ``bench_matcher``'s floor writes
into a tensor it has touched before, so where fresh memory is slow, a match's coarse stage
is further from that floor than the coarse passes alone (``bench_coarse``). In one process,
``import xres`` first (huge pages as a match has them), this prints seconds and GB/s for:

- ``first``: filling a new tensor of ``--gigabytes``, the process's first that large;
- ``touched``: filling it again;
- ``after a pause of P s``: freeing it, waiting P seconds, filling a new one.

On a machine whose hypervisor takes freed memory back (a balloon's free page reporting),
``first`` and the paused rows are slow and the 0 s row fast (the pages freed just before are
reused); elsewhere all rows are near ``touched``.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

C_3840 = 43200**2 * 4 / 1e9  # GB of the coarse correlation at 3840 px (4:3)


def fill_seconds(count: int, tensor=None):
    """Seconds to fill ``tensor`` (a new one of ``count`` floats when None) with zeros."""
    import torch

    start = time.perf_counter()
    if tensor is None:
        tensor = torch.empty(count)
    tensor.fill_(0)
    return time.perf_counter() - start, tensor


def measure(gigabytes: float, pauses: list[float]):
    """Yields (row, seconds) in the order of the module docstring, each as it is measured."""
    count = max(1, int(gigabytes * 1e9 / 4))
    first, tensor = fill_seconds(count)
    yield "first", first
    touched, tensor = fill_seconds(count, tensor)
    yield "touched", touched
    del tensor
    for pause in pauses:
        time.sleep(pause)
        seconds, tensor = fill_seconds(count)
        del tensor
        yield f"after a pause of {pause:g} s", seconds


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--gigabytes", type=float, default=round(C_3840, 2))
    parser.add_argument("--pauses", default="0,5,20", help="seconds, comma-separated")
    args = parser.parse_args(argv)
    try:
        pauses = [float(p) for p in args.pauses.split(",") if p.strip()]
    except ValueError:
        raise SystemExit(
            f"error: --pauses takes seconds such as 0,5,20, not {args.pauses!r}"
        ) from None
    if args.gigabytes <= 0 or any(p < 0 for p in pauses):
        raise SystemExit("error: --gigabytes must be > 0 and every pause >= 0")

    import xres  # noqa: F401  (huge pages, as in a match)

    print(
        f"{'fill of ' + format(args.gigabytes, 'g') + ' GB':<28} {'s':>8} {'GB/s':>8}", flush=True
    )
    try:
        for row, seconds in measure(args.gigabytes, pauses):
            rate = args.gigabytes / max(seconds, 1e-9)
            print(f"{row:<28} {seconds:>8.3f} {rate:>8.2f}", flush=True)
    except (RuntimeError, MemoryError) as err:  # the rows printed so far stay
        reason = str(err).strip().splitlines()[-1] if str(err).strip() else type(err).__name__
        raise SystemExit(f"error: {args.gigabytes:g} GB could not be filled: {reason}") from None


if __name__ == "__main__":
    main()
