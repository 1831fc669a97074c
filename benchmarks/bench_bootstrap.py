"""Time of the paired bootstrap of a full HPatches sweep (target: under 2 s on this CPU).

    python benchmarks/bench_bootstrap.py                  # 540 pairs x 17 resolutions x 1000
    python benchmarks/bench_bootstrap.py --pairs 60 --resolutions 4 --resamples 200 --repeat 1

Synthetic per-pair MMA curves (260 illumination and 280 viewpoint pairs by default, as the
official 108 sequences give; a curve rises with the threshold, its level depends on the pair
and, a little, on the resolution) go through :func:`xres.eval.bootstrap.paired_bootstrap`,
the function ``xres report`` calls. The time is the whole call (resampling, the matrix
products, the quantiles, X's distribution and the test against X), the fastest of
``--repeat`` calls, each with the same seed; every call must give the same numbers.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from xres.eval.bootstrap import paired_bootstrap
from xres.eval.metrics import THRESHOLDS

TARGET_S = 2.0


def synthetic_curves(
    n_pairs: int, n_resolutions: int, seed: int = 0
) -> tuple[np.ndarray, list[str]]:
    """(pairs, resolutions, 10) curves in [0, 1] and the split of each pair (i first)."""
    rng = np.random.default_rng(seed)
    n_i = round(n_pairs * 260 / 540)
    splits = ["i"] * n_i + ["v"] * (n_pairs - n_i)
    level = rng.beta(4, 2, size=(n_pairs, 1))
    trend = 0.05 * np.sin(np.linspace(0, np.pi, n_resolutions))[None, :]
    noise = rng.normal(0, 0.03, size=(n_pairs, n_resolutions))
    top = np.clip(level + trend + noise, 0, 1)
    rise = 1 - np.exp(-np.asarray(THRESHOLDS, dtype=float) / 2.5)
    return top[:, :, None] * rise[None, None, :], splits


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--pairs", type=int, default=540)
    parser.add_argument("--resolutions", type=int, default=17)
    parser.add_argument("--resamples", type=int, default=1000)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    curves, splits = synthetic_curves(args.pairs, args.resolutions, args.seed)
    resolutions = list(range(720, 720 + 200 * args.resolutions, 200))
    times, first = [], None
    for _ in range(max(1, args.repeat)):
        start = time.perf_counter()
        boot = paired_bootstrap(curves, splits, resolutions, args.resamples, args.seed)
        times.append(time.perf_counter() - start)
        if first is None:
            first = boot
        elif not (
            np.array_equal(first.interval["overall"], boot.interval["overall"])
            and np.array_equal(first.p_best, boot.p_best)
        ):
            raise SystemExit("error: the same seed gave other numbers")
    best = min(times)
    print(
        f"paired bootstrap: {args.pairs} pairs x {args.resolutions} resolutions x "
        f"{args.resamples} resamples: {best:.3f} s (fastest of {len(times)}; "
        f"{', '.join(f'{t:.3f}' for t in times)})"
    )
    print(
        f"X = {first.x} px, P(X) = {first.p_best[first.at(first.x)]:.3f}, cheapest as good "
        f"as X = {first.cheapest} px"
    )
    print(f"under {TARGET_S:g} s: {'yes' if best < TARGET_S else 'no'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
