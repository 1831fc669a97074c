"""How close ``xres sweep --estimate`` comes to the actual sweep, in one run.

    python benchmarks/bench_estimate.py          # 4 synthetic sequences, 320..960 px by 160
    python benchmarks/bench_estimate.py --sequences 1 --resolutions 160,240 --size 320

The prediction is made as ``--estimate`` makes it (:func:`xres.eval.runner.estimate`: one
pair at two small resolutions, each stage extrapolated with its scaling), then the same
sweep runs into a fresh run in this process (demo checkpoint or ``--checkpoint``, CPU), and
per resolution the predicted seconds are printed beside the actual ones: the sum of the
rows' match seconds (what ``xres report`` compares) and the wall time of the resolution
(loading and scoring included, the loader thread overlapping). Target (issue 18): the total
within 30% of the actual time on this CPU for 4 synthetic sequences at 320..960 px.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sequences", type=int, default=4)
    parser.add_argument("--resolutions", default="320,480,640,800,960")
    parser.add_argument("--size", type=int, default=640, help="synthetic images, longer side")
    parser.add_argument("--top", type=int, default=2000)
    parser.add_argument("--checkpoint", type=Path, default=None)
    args = parser.parse_args()

    from xres.config import SweepSettings
    from xres.eval import runner
    from xres.eval import sweep as engine
    from xres.methods.registry import default_checkpoint
    from xres.store import RunStore

    resolutions = tuple(int(r) for r in args.resolutions.split(","))
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        settings = SweepSettings(
            dataset="synthetic",
            root=work / "data",
            synth_sequences=args.sequences,
            synth_size=args.size,
            checkpoint=args.checkpoint or default_checkpoint(),
            top=args.top,
            device="cpu",
            resolutions=resolutions,
        )
        prepared = runner.prepare(settings)
        start = time.perf_counter()
        record = runner.estimate(settings, prepared)
        calibration_s = time.perf_counter() - start
        walls = {}
        with RunStore.create(work / "run", prepared.manifest) as store:
            for r in resolutions:  # one call per resolution, for its wall time
                t0 = time.perf_counter()
                engine.run_sweep(store, prepared.method, prepared.pairs, [r], settings.top)
                walls[r] = time.perf_counter() - t0
            rows = store.rows()
        after = runner.estimate(settings, prepared)  # the same calibration, after the sweep
    print(
        f"{len(prepared.pairs)} pairs x {list(resolutions)} px; calibration "
        f"{calibration_s:.1f} s at {record['calibration_px']} px"
    )
    print("| px | predicted s | actual match s | match ratio | actual wall s | wall ratio |")
    print("|---:|---:|---:|---:|---:|---:|")
    totals = [0.0, 0.0, 0.0]
    for r in resolutions:
        e = record["resolutions"][str(r)]
        match = sum(row.seconds for row in rows if row.resolution == r)
        totals[0] += e["seconds"]
        totals[1] += match
        totals[2] += walls[r]
        print(
            f"| {r} | {e['seconds']:.2f} | {match:.2f} | {match / e['seconds']:.2f} | "
            f"{walls[r]:.2f} | {walls[r] / e['seconds']:.2f} |"
        )
    p, m, w = totals
    print(f"| all | {p:.2f} | {m:.2f} | {m / p:.2f} | {w:.2f} | {w / p:.2f} |")
    # the machine's speed drift during the sweep: the prediction made again after it
    p_after = sum(e["seconds"] for e in after["resolutions"].values())
    print(
        f"drift check: the calibration repeated after the sweep predicts {p_after:.1f} s "
        f"(before: {p:.1f} s); actual/predicted-after {w / p_after:.2f}"
    )
    off = abs(w / p - 1)
    print(
        f"total: predicted {p:.1f} s, actual {w:.1f} s, actual/predicted {w / p:.2f} "
        f"({'within' if off <= 0.30 else 'NOT within'} 30%)"
    )


if __name__ == "__main__":
    main()
