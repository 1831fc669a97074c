"""The coarse stage alone: the fused CPU passes, the torch passes and the floor, side by side.

    python benchmarks/bench_coarse.py                              # 2400 and 3840 px
    python benchmarks/bench_coarse.py --resolutions 1200 --rounds 3
    python benchmarks/bench_coarse.py --memory-budget 2            # the tiled mode (GB)

One process. The coarse features of the benchmark pair (``bench_matcher``'s: a photograph
and its warp, 1024 x 768, the official-format random checkpoint where ``$XRES_SHARED`` has
it) are computed once per resolution; then, round by round in alternated order, the floor
(one GEMM of the coarse correlation into a touched tensor, plus one row-max read), the torch
passes (``CPU_KERNELS = False``, what a GPU runs) and the fused passes (``kernels.py``) each
run once. Printed per resolution: the fastest time of each, the ratios to the floor and
between the two paths, and whether their statistics agree (float32 ones bit for bit, the top
lists up to which of two equal |C2| values is listed, the float64 sums to 1e-12). Each
``coarse_stats`` allocates its own C2, as in a match, where the floor's tensor is already
touched.
"""

from __future__ import annotations

import argparse
import gc
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from benchmarks.bench_matcher import default_checkpoint, make_pair, measure_coarse_floor  # noqa: E402

STATISTICS = ("max0_row", "max0_col", "max1_row", "max1_col", "max2_row", "row_bound")
STATISTICS += ("col_bound", "row_strip", "col_strip")


def coarse_features(model, image_a, image_b, resolution: int):
    import torch

    from xres.model.resize import to_network_input

    with torch.no_grad():
        _, coarse_a = model.features(to_network_input(image_a, resolution, "cpu"))
        _, coarse_b = model.features(to_network_input(image_b, resolution, "cpu"))
    return coarse_a, coarse_b


def timed_stats(coarse_a, coarse_b, budget: int, fused: bool):
    """(seconds, the statistics without C2) of one ``coarse_stats`` on one path."""
    from xres.model import fast

    fast.CPU_KERNELS = fused
    start = time.perf_counter()
    stats = fast.coarse_stats(coarse_a, coarse_b, budget)
    seconds = time.perf_counter() - start
    stats.full = None  # C2 freed before the next run
    return seconds, stats


def _same_tops(a, b, name: str) -> bool:
    """The top lists hold the same |C2| values: where two cells tie, either may be listed
    (``kernels``: the lowest; torch's ``topk``: either), so rows that differ are rebuilt
    (``rows_block``, the whole tensor's bits) and their listed values compared."""
    import torch

    from xres.model import fast

    mine, other = getattr(a, name), getattr(b, name)
    side = a if name == "row_top" else a.transposed()
    for r in (mine != other).any(dim=1).nonzero().flatten().tolist():
        row = fast.rows_block(side, r, r + 1).abs()[0]
        if not torch.equal(row[mine[r]], row[other[r]]):
            return False
    return True


def agree(a, b) -> bool:
    """Float32 statistics bit for bit, top lists up to ties, float64 sums to 1e-12."""
    import torch

    same = all(torch.equal(getattr(a, n), getattr(b, n)) for n in STATISTICS)
    same = same and all(_same_tops(a, b, n) for n in ("row_top", "col_top"))
    return same and all(
        torch.allclose(getattr(a, n), getattr(b, n), rtol=1e-12, atol=1e-12)
        for n in ("row_sum", "col_sum")
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--resolutions", default="2400,3840", help="comma-separated px")
    parser.add_argument("--rounds", type=int, default=2, help="the fastest of N is printed")
    parser.add_argument("--memory-budget", type=float, default=None, help="GB (default: whole)")
    parser.add_argument("--checkpoint", type=Path, default=None)
    parser.add_argument("--threads", type=int, default=None)
    args = parser.parse_args()
    try:
        resolutions = [int(r) for r in args.resolutions.split(",") if r.strip()]
    except ValueError:
        sys.exit(f"error: --resolutions takes comma-separated integers, not {args.resolutions!r}")
    if not resolutions or min(resolutions) <= 0 or args.rounds < 1:
        sys.exit("error: --resolutions must be positive and --rounds at least 1")
    if args.checkpoint is not None and not args.checkpoint.is_file():
        sys.exit(f"error: checkpoint not found: {args.checkpoint}")

    import torch

    from xres.data.images import read_image
    from xres.model.checkpoint import load_checkpoint
    from xres.model.fast import knobs

    if args.threads:
        torch.set_num_threads(args.threads)
    budget = 1 << 50 if args.memory_budget is None else int(args.memory_budget * (1 << 30))
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        path_a, path_b = make_pair(folder)
        model = load_checkpoint(args.checkpoint or default_checkpoint(folder)).model.eval()
        image_a, image_b = read_image(path_a), read_image(path_b)
    small_a, small_b = coarse_features(model, image_a, image_b, 256)
    for fused in (False, True):  # untimed: kernels loaded, first allocations made
        timed_stats(small_a, small_b, budget, fused)
    print(f"coarse stage, {torch.get_num_threads()} threads, fastest of {args.rounds} rounds")
    print(
        f"{'px':>6} {'mode':>9} {'floor s':>8} {'torch s':>8} {'fused s':>8} {'torch x':>8}"
        f" {'fused x':>8} {'speed-up':>8} identical"
    )
    before = knobs.CPU_KERNELS
    px = resolutions[0]
    try:
        for px in resolutions:
            coarse_a, coarse_b = coarse_features(model, image_a, image_b, px)
            best = {"floor": float("inf"), False: float("inf"), True: float("inf")}
            kept = {}
            for r in range(args.rounds):
                order = (False, True) if r % 2 == 0 else (True, False)
                best["floor"] = min(best["floor"], sum(measure_coarse_floor(coarse_a, coarse_b)))
                gc.collect()
                for fused in order:
                    seconds, stats = timed_stats(coarse_a, coarse_b, budget, fused)
                    best[fused] = min(best[fused], seconds)
                    kept[fused] = stats
                    del stats
                    gc.collect()
            floor = best["floor"]
            same = "yes" if agree(kept[False], kept[True]) else "NO"
            print(
                f"{px:>6} {kept[True].mode.name.lower():>9} {floor:>8.3f} {best[False]:>8.3f}"
                f" {best[True]:>8.3f} {best[False] / floor:>8.2f} {best[True] / floor:>8.2f}"
                f" {best[False] / best[True]:>7.2f}x {same}",
                flush=True,
            )
            del kept
            gc.collect()
    except (RuntimeError, MemoryError) as error:  # e.g. C2 does not fit: the rows above stand
        reason = (str(error).strip().splitlines() or [type(error).__name__])[0]
        sys.exit(f"error: at {px} px: {reason} (the rows above are complete)")
    finally:
        knobs.CPU_KERNELS = before


if __name__ == "__main__":
    main()
