"""Pairs per second of a small sweep with and without feature reuse, side by side.

    python benchmarks/bench_sweep_cost.py                      # 2 synthetic sequences, 720 px
    python benchmarks/bench_sweep_cost.py --sequences 4 --resolutions 720 --repeat 3

Both variants sweep the same synthetic set (HPatches layout: image 1 of each sequence in
five pairs) with the shipped demo checkpoint (or ``--checkpoint``) on the CPU, in this one
process, each into a fresh run, interleaved (without, with, without, ...) and the fastest of
each kept (``--repeat``). Reuse computes each image's features once per resolution: six
backbone passes per sequence instead of ten. The stored rows of both are checked to be
identical (matches, correct counts, homography errors). Wall seconds include loading (the
loader thread) and scoring, as a sweep spends them. Target (issue 18): >= 1.4x at 720 px.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path


def stored(store) -> list[tuple]:
    return [
        (r.resolution, r.pair, r.status, r.n_matches, tuple(r.correct), r.h_error)
        for r in store.rows()
    ]


def sweep_once(method, pairs, resolutions, top, folder: Path, reuse: bool):
    from xres.eval import sweep as engine
    from xres.store import RunStore

    with RunStore.create(folder, {"method": method.name}) as store:
        start = time.perf_counter()
        engine.run_sweep(store, method, pairs, resolutions, top, reuse_features=reuse)
        wall = time.perf_counter() - start
        return wall, stored(store), sum(c["load_wait_s"] for c in store.costs().values())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sequences", type=int, default=2)
    parser.add_argument("--resolutions", default="720")
    parser.add_argument("--size", type=int, default=640, help="synthetic images, longer side")
    parser.add_argument("--top", type=int, default=2000)
    parser.add_argument("--repeat", type=int, default=1)
    parser.add_argument("--checkpoint", type=Path, default=None)
    args = parser.parse_args()

    from xres.data.synthetic import open_synthetic
    from xres.eval import sweep as engine
    from xres.methods.registry import default_checkpoint
    from xres.methods.xrcnet import XRCNetMethod

    resolutions = [int(r) for r in args.resolutions.split(",")]
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        pairs = open_synthetic(work / "data", sequences=args.sequences, size=args.size).pairs()
        method = XRCNetMethod(args.checkpoint or default_checkpoint())
        engine.warm_up(method)
        best: dict[bool, tuple] = {}
        for attempt in range(args.repeat):
            for reuse in (False, True):
                result = sweep_once(
                    method, pairs, resolutions, args.top, work / f"run-{reuse}-{attempt}", reuse
                )
                if reuse not in best or result[0] < best[reuse][0]:
                    best[reuse] = result
    jobs = len(pairs) * len(resolutions)
    identical = best[True][1] == best[False][1]
    print(f"{len(pairs)} pairs x {resolutions} px, {jobs} jobs, fastest of {args.repeat}")
    print("| reuse | wall s | pairs/s | loader wait s | identical rows |")
    print("|---|---:|---:|---:|---|")
    for reuse in (False, True):
        wall, _, wait = best[reuse]
        print(
            f"| {'yes' if reuse else 'no'} | {wall:.2f} | {jobs / wall:.3f} | {wait:.3f} | "
            f"{'yes' if identical else 'NO'} |"
        )
    print(f"speed-up with reuse: {best[False][0] / best[True][0]:.2f}x (target >= 1.4x)")
    if not identical:
        raise SystemExit("the rows differ with and without reuse")


if __name__ == "__main__":
    main()
