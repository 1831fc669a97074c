"""The job plan: each job's expected cost and each rank's share (greedy longest first)."""

from __future__ import annotations

import heapq
import sqlite3
from collections.abc import Callable, Iterable, Sequence

from xres.distributed.env import Key

COST_EXPONENT = 4.0  # a job's cost grows as resolution ** 4 (the 4D correlation)


def measured_seconds(conn: sqlite3.Connection, table: str = "pair_rows") -> dict[int, float]:
    """Median seconds of the stored ``ok`` rows per resolution (empty when none)."""
    import statistics

    try:
        rows = conn.execute(
            f"SELECT resolution, seconds FROM {table} WHERE status = 'ok' AND seconds > 0"
        ).fetchall()
    except sqlite3.OperationalError:  # no such table yet
        return {}
    by_res: dict[int, list[float]] = {}
    for r, s in rows:
        by_res.setdefault(int(r), []).append(float(s))
    return {r: statistics.median(v) for r, v in by_res.items()}


def expected_costs(
    resolutions: Iterable[int],
    measured: dict[int, float] | None = None,
    exponent: float = COST_EXPONENT,
) -> dict[int, float]:
    """Expected seconds (or relative cost) of one job per resolution.

    Measured medians are used where there are some; other resolutions follow a power law
    ``a * r ** b`` fitted to them (``b`` = ``exponent`` with fewer than two measured
    resolutions; clamped to 1..6), or ``r ** exponent`` when nothing is measured.
    """
    import math

    resolutions = [int(r) for r in resolutions]
    measured = {int(r): float(s) for r, s in (measured or {}).items() if s > 0}
    if not measured:
        return {r: float(r) ** exponent for r in resolutions}
    xs = [math.log(r) for r in measured]
    ys = [math.log(s) for s in measured.values()]
    b = exponent
    if len(measured) >= 2 and max(xs) > min(xs):
        mx, my = sum(xs) / len(xs), sum(ys) / len(ys)
        b = sum((x - mx) * (y - my) for x, y in zip(xs, ys)) / sum((x - mx) ** 2 for x in xs)
        b = min(6.0, max(1.0, b))
    a = sum(y - b * x for x, y in zip(xs, ys)) / len(xs)
    return {r: measured.get(r, math.exp(a + b * math.log(r))) for r in resolutions}


def assign_jobs(
    jobs: Sequence[Key],
    world_size: int,
    cost: dict[int, float] | Callable[[int], float] | None = None,
) -> list[list[Key]]:
    """Each rank's share of ``jobs`` (``(resolution, name)``), balanced by expected cost.

    Greedy longest-processing-time: jobs by decreasing cost (ties by key), each to the rank
    with the least cost so far (ties: the lowest rank); each share is returned sorted by key.
    Deterministic for the same jobs and world size.
    """
    if world_size < 1:
        raise ValueError(f"world_size must be >= 1, got {world_size}")
    if callable(cost):
        cost_of = cost
    else:
        table = cost

        def cost_of(r: int) -> float:
            return float(r) ** COST_EXPONENT if table is None else table[int(r)]

    order = sorted(set(jobs), key=lambda k: (-cost_of(k[0]), k))
    loads = [(0.0, rank) for rank in range(world_size)]
    shares: list[list[Key]] = [[] for _ in range(world_size)]
    for key in order:
        load, rank = heapq.heappop(loads)
        shares[rank].append(key)
        heapq.heappush(loads, (load + cost_of(key[0]), rank))
    return [sorted(s) for s in shares]


def missing_rows(done: Iterable[Key], keys: Iterable[Key]) -> list[Key]:
    """The jobs of the run (``keys``) that the store still lacks after the merge."""
    have = set(done)
    return [k for k in keys if k not in have]
