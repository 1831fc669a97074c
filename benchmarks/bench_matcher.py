"""Speed and memory of the fast matcher against the dense reference, measured side by side.

    python benchmarks/bench_matcher.py                       # CPU: 400 720 1200 1600 px
    python benchmarks/bench_matcher.py --device cuda         # GPU: 720 .. 3840 px
    python benchmarks/bench_matcher.py --resolutions 3840 --reference-max 0
    python benchmarks/bench_matcher.py --repeat 3             # medians of 3 runs each
    python benchmarks/bench_matcher.py --resolutions 2400,3840 --reference-max 0 --memory-budget 2

Each (resolution, path) runs in a fresh process so that its peak memory is its own; the
process first runs one untimed 256 px match with the same path (inside the peak memory
measurement, which the larger match then sets). Printed
per resolution: seconds per stage (backbone, coarse = correlation + mutual matching, fine =
re-weighting + extraction), total, peak memory (CPU: resident-set growth during the match, and
the process's peak RSS; CUDA: max allocated), the speed and memory ratios of the fast path
against the reference, whether the matches were identical (same set, same scores to 1e-5;
when not, the share of matches both hold, in the JSON rows as ``agreement``), and the fine
stage's share of the fast path's time. With ``--repeat N`` each (resolution, path) runs N
times, each in a fresh process, and the medians are printed (the fine share: the median of the
runs' shares, with their range in the JSON rows); on a shared machine single runs vary by tens
of percent. With ``--memory-budget`` too, the in-memory and the budget runs alternate round by
round, and each round's ratio of the two is printed beside the ratio of the medians.
With ``--pairs N`` each process matches the pair N times in a row, keeping the
coarse correlation's buffer between them as a sweep's method does
(``xres.model.workspace``), and the last match is reported: a sweep's later pairs, whose C0
is written into memory the first pair already touched (the JSON rows keep the first match's
total as ``first_total``).

The pair is HPatches-sized (1024 x 768, 4:3): a photograph shipped with scikit-image and its
warp by a homography. The checkpoint defaults to the official-format random checkpoint of
``$XRES_SHARED/fixtures/official`` when present, else a randomly initialised XRCNet.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
WARM_UP = 256  # px of the untimed match each child runs first
sys.path.insert(0, str(REPO))


def make_pair(folder: Path) -> tuple[Path, Path]:
    import cv2
    from skimage import data

    image = cv2.resize(data.astronaut(), (1024, 768), interpolation=cv2.INTER_AREA)
    h = np.array([[0.9, 0.05, 40.0], [-0.04, 0.92, 30.0], [2e-5, 1e-5, 1.0]])
    warped = cv2.warpPerspective(image, h, (1024, 768), borderMode=cv2.BORDER_REFLECT)
    a, b = folder / "a.png", folder / "b.png"
    cv2.imwrite(str(a), cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
    cv2.imwrite(str(b), cv2.cvtColor(warped, cv2.COLOR_RGB2BGR))
    return a, b


def default_checkpoint(folder: Path) -> Path:
    shared = Path(os.environ.get("XRES_SHARED", REPO.parent / "shared"))
    official = shared / "fixtures" / "official" / "xrcnet_random.pth.tar"
    if official.exists():
        return official
    import torch

    from xres.model.checkpoint import save_xres_checkpoint
    from xres.model.xrcnet import XRCNet

    torch.manual_seed(0)
    path = folder / "random.pt"
    save_xres_checkpoint(path, XRCNet().eval())
    return path


def child(args) -> None:
    """One match in this process; prints a JSON line."""
    import torch

    from xres.data.images import read_image
    from xres.eval.sweep import measure_peak
    from xres.model.checkpoint import load_checkpoint
    from xres.model.matcher import match_pair
    from xres.model.workspace import Workspace

    torch.set_num_threads(args.threads or torch.get_num_threads())
    model = load_checkpoint(args.checkpoint).model.to(args.device)
    a, b = read_image(args.image_a), read_image(args.image_b)
    budget = None if args.budget_bytes is None else int(args.budget_bytes)
    workspace = Workspace()  # kept from one match to the next, as a sweep's method keeps it
    totals = []
    with measure_peak(args.device) as peak:
        # one small match first, untimed, so that the measured one does not pay one-off
        # start-up costs (kernel selection, first allocations), the same for both paths; it
        # is inside the peak measurement, so that its freed memory, which the allocator
        # keeps, is not taken off the measured match's peak
        match_pair(model, a, b, WARM_UP, path=args.path, device=args.device)
        for _ in range(args.pairs):  # the last one is reported
            timings: dict = {}
            start = time.perf_counter()
            result = match_pair(
                model,
                a,
                b,
                args.resolution,
                path=args.path,
                device=args.device,
                timings=timings,
                memory_budget=budget,
                workspace=workspace,
            )
            totals.append(time.perf_counter() - start)
    total = totals[-1]
    maxrss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024  # before the floor's
    np.savez(args.out, matches=result.matches_resized, scores=result.scores)
    floor = measure_floor(model, a, b, args.resolution, args.device) if args.floor else None
    print(
        json.dumps(
            {
                "timings": timings,
                "total": total,
                "totals": totals,
                "peak": peak[0],
                "maxrss": maxrss,
                "n": len(result.scores),
                "floor": floor,
            }
        )
    )


def measure_floor(model, image_a, image_b, resolution: int, device: str) -> dict:
    """What the hardware allows for one pair at ``resolution``, in this process: the
    backbone + FPN of both images with the official network's operations (torch's own max
    pooling, not xres's faster CPU pass: ``xres.model.pooling``), and for the coarse stage
    one GEMM of the coarse correlation into a preallocated (already touched) tensor plus one
    row-max read pass. Seconds per part."""
    import torch

    from xres.model import pooling
    from xres.model.resize import to_network_input

    def synced():
        if device.startswith("cuda"):
            torch.cuda.synchronize(device)
        return time.perf_counter()

    with torch.no_grad():
        x_a = to_network_input(image_a, resolution, device)
        x_b = to_network_input(image_b, resolution, device)
        kernel, pooling.KERNEL = pooling.KERNEL, False
        try:
            start = synced()
            _, coarse_a = model.features(x_a)
            _, coarse_b = model.features(x_b)
            backbone = synced() - start
        finally:
            pooling.KERNEL = kernel
        gemm, read = measure_coarse_floor(coarse_a, coarse_b, synced)
    return {"backbone": backbone, "gemm": gemm, "read": read}


def measure_coarse_floor(coarse_a, coarse_b, synced=time.perf_counter) -> tuple[float, float]:
    """The coarse stage's floor: seconds of one GEMM of the coarse correlation into a
    preallocated (already touched) tensor, and of one row-max read pass over it. ``synced``:
    a clock that waits for the device first."""
    import torch

    fa = coarse_a[0].flatten(1).t().contiguous()
    fb = coarse_b[0].flatten(1).t().contiguous()
    corr = torch.zeros(fa.shape[0], fb.shape[0], dtype=fa.dtype, device=fa.device)
    start = synced()
    torch.mm(fa, fb.t(), out=corr)
    gemm = synced() - start
    corr.amax(dim=1)
    return gemm, synced() - start - gemm


def run_child(
    args, path: str, resolution: int, out: Path, budget: int | None = None, floor: bool = False
) -> dict | None:
    cmd = [
        sys.executable,
        __file__,
        "--child",
        "--path",
        path,
        "--resolution",
        str(resolution),
        "--checkpoint",
        str(args.checkpoint),
        "--image-a",
        str(args.image_a),
        "--image-b",
        str(args.image_b),
        "--device",
        args.device,
        "--out",
        str(out),
        "--pairs",
        str(args.pairs),
    ]
    if args.threads:
        cmd += ["--threads", str(args.threads)]
    if budget is not None:
        cmd += ["--budget-bytes", str(budget)]
    if floor:
        cmd += ["--floor"]
    p = subprocess.run(cmd, capture_output=True, text=True)
    if p.returncode != 0:
        tail = (p.stderr.strip().splitlines() or ["?"])[-1]
        print(f"  {path} at {resolution} px failed: {tail}", file=sys.stderr)
        return None
    return json.loads(p.stdout.strip().splitlines()[-1])


def run_repeated(
    args, path: str, resolution: int, out: Path, budget: int | None = None, floor: bool = False
) -> list[dict] | None:
    """``args.repeat`` runs in fresh processes; run k writes its matches to out (k = 0) or
    out_k.npz. None if one failed. ``budget``: the fast path's memory budget in bytes;
    ``floor``: each run also measures the floor (``measure_floor``)."""
    runs = []
    for k in range(args.repeat):
        path_k = out if k == 0 else out.with_name(f"{out.stem}_{k}.npz")
        r = run_child(args, path, resolution, path_k, budget, floor)
        if r is None:
            return None
        runs.append({**r, "out": path_k})
    return runs


def run_alternated(
    args, resolution: int, tmp: Path, budget: int
) -> tuple[list[dict] | None, list[dict] | None]:
    """With ``--memory-budget``: the in-memory and the budget runs alternated (in memory,
    budget, in memory, budget, ...), so that the machine's drift falls on both modes alike
    and each round gives one ratio measured side by side. Each list as ``run_repeated``'s
    (files ``fast_{res}[_k].npz`` and ``fast_budget_{res}[_k].npz``); a list stops at its
    first failed run (None)."""
    lists = {"fast": [], "fast_budget": []}
    for k in range(args.repeat):
        for name, limit, floor in (
            ("fast", None, not args.no_floor),
            ("fast_budget", budget, False),
        ):
            if lists[name] is None:
                continue
            out = tmp / (f"{name}_{resolution}.npz" if k == 0 else f"{name}_{resolution}_{k}.npz")
            r = run_child(args, "fast", resolution, out, limit, floor)
            lists[name] = None if r is None else lists[name] + [{**r, "out": out}]
    return lists["fast"], lists["fast_budget"]


def summarise(runs: list[dict]) -> dict:
    """Medians of the runs' stage times and totals, the largest peaks, the runs' fine shares."""
    median = statistics.median
    shares = [r["timings"].get("fine", 0) / max(r["total"], 1e-9) for r in runs]
    peaks = [r["peak"] for r in runs if r["peak"] is not None]
    floors = [r["floor"] for r in runs if r.get("floor")]
    return {
        "floor": {k: median([f[k] for f in floors]) for k in floors[0]} if floors else None,
        "timings": {k: median([r["timings"][k] for r in runs]) for k in runs[0]["timings"]},
        "total": median([r["total"] for r in runs]),
        "first_total": median([r["totals"][0] for r in runs]),
        "peak": max(peaks) if peaks else None,
        "maxrss": max(r["maxrss"] for r in runs),
        "n": runs[0]["n"],
        "shares": shares,
    }


def _scored(f: Path) -> dict:
    a = np.load(f)
    return {tuple(m): s for m, s in zip(a["matches"].tolist(), a["scores"].tolist())}


def _same_score(a: float, b: float) -> bool:
    return abs(a - b) <= 1e-5 * abs(b) + 1e-12


def agreement(f: Path, d: Path) -> float:
    """The share of matches both files hold with the same score (to 1e-5), of the larger
    set (two empty sets agree): 1.0 exactly when they are the same; below it, how far
    near-ties moved them."""
    ka, kb = _scored(f), _scored(d)
    if not ka and not kb:
        return 1.0
    both = sum(1 for k in ka.keys() & kb.keys() if _same_score(ka[k], kb[k]))
    return both / max(len(ka), len(kb))


def same_matches(f: Path, d: Path) -> bool:
    """The same set of matches with the same scores (to 1e-5)."""
    return agreement(f, d) == 1.0


def _identity(row: dict) -> str:
    """The table's identity column: True, or the agreement when the sets differ."""
    if "identical" not in row:
        return "-"
    return "True" if row["identical"] else f"{100 * row['agreement']:.2f}%"


def floor_rows(
    args, res: int, fast: dict, fast_runs: list[dict], budget_runs, rows: list[dict]
) -> list[dict]:
    """The floor beside the fast path's stages (their ratios to it), and with
    ``--memory-budget`` the memory-limited fast path's row from ``budget_runs``; printed,
    returned as JSON rows (the floor's ratios are added to the fast row already in
    ``rows``)."""
    out = []
    floor, t = fast["floor"], fast["timings"]
    if floor is not None:
        coarse_floor = floor["gemm"] + floor["read"]
        whole_floor = floor["backbone"] + coarse_floor
        ratios = {
            "floor_backbone": floor["backbone"],
            "floor_coarse": coarse_floor,
            "floor_total": whole_floor,
            "backbone_vs_floor": t.get("backbone", 0) / max(floor["backbone"], 1e-9),
            "coarse_vs_floor": t.get("coarse", 0) / max(coarse_floor, 1e-9),
            "total_vs_floor": fast["total"] / max(whole_floor, 1e-9),
        }
        for row in rows:
            if (row["resolution"], row["path"]) == (res, "fast"):
                row.update(ratios)
        print(
            f"{'':>6} {'floor':>6} {floor['backbone']:>9.2f} {coarse_floor:>8.2f} {'':>8}"
            f" {whole_floor:>8.2f}   (coarse floor: GEMM {floor['gemm']:.2f} s"
            f" + row-max read {floor['read']:.2f} s)"
        )
        print(
            f"{'':>6} {'x':>6} {ratios['backbone_vs_floor']:>9.2f}"
            f" {ratios['coarse_vs_floor']:>8.2f} {'':>8} {ratios['total_vs_floor']:>8.2f}"
            "   (fast path / floor; targets: coarse <= 2, total <= 1.5)",
            flush=True,
        )
    if args.memory_budget is not None:
        runs = budget_runs
        if runs:
            limited = summarise(runs)
            agree = min(agreement(r["out"], fast_runs[0]["out"]) for r in runs)
            same = agree == 1.0
            # each round's budget run against the in-memory run just before it
            per_round = [b["total"] / f["total"] for f, b in zip(fast_runs, runs)]
            row = {
                "resolution": res,
                "path": "fast-budget",
                "budget_gb": args.memory_budget,
                **{k: round(v, 3) for k, v in limited["timings"].items()},
                "total": round(limited["total"], 3),
                "peak_mb": (limited["peak"] or 0) / 2**20,
                "rss_mb": limited["maxrss"] / 2**20,
                "matches": limited["n"],
                "runs": args.repeat,
                "time_vs_in_memory": limited["total"] / max(fast["total"], 1e-9),
                "time_vs_in_memory_per_round": per_round,
                "identical_to_in_memory": same,
                "agreement_with_in_memory": agree,
            }
            out.append(row)
            lt = limited["timings"]
            print(
                f"{res:>6} {'budget':>6} {lt.get('backbone', 0):>9.2f} {lt.get('coarse', 0):>8.2f}"
                f" {lt.get('fine', 0):>8.2f} {limited['total']:>8.2f} {row['peak_mb']:>8.0f}"
                f" {row['rss_mb']:>8.0f}   ({args.memory_budget:g} GB budget:"
                f" {row['time_vs_in_memory']:.2f}x the in-memory time; targets <= 1.5x and"
                f" RSS <= 4096 MB; identical: {same}, agreement {100 * agree:.3f}%)",
                flush=True,
            )
            if len(per_round) > 1:
                print(
                    f"{'':>6} {'':>6} rounds alternated, budget / in memory each round:"
                    f" median {statistics.median(per_round):.2f}x"
                    f" ({', '.join(f'{x:.2f}' for x in per_round)})",
                    flush=True,
                )
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--resolutions", default=None, help="comma-separated px")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--checkpoint", type=Path, default=None)
    parser.add_argument(
        "--reference-max",
        type=int,
        default=1600,
        help="run the dense reference up to this resolution (0: never)",
    )
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument(
        "--repeat",
        type=int,
        default=1,
        help="runs of each (resolution, path), each in a fresh process; medians are printed",
    )
    parser.add_argument(
        "--memory-budget",
        type=float,
        default=None,
        metavar="GB",
        help="also run the fast path with this memory budget (GB), e.g. 2: its time against "
        "the in-memory fast path's and its peak RSS",
    )
    parser.add_argument(
        "--pairs",
        type=int,
        default=1,
        help="matches of the pair in a row per process, as a sweep matches its pairs (the "
        "buffer of the coarse correlation kept between them, xres.model.workspace); the "
        "last is reported: 1 gives a process's first match, 2 a sweep's later pairs",
    )
    parser.add_argument(
        "--no-floor", action="store_true", help="do not measure the floor (see the docstring)"
    )
    parser.add_argument("--json", type=Path, default=None, help="also write the rows here")
    # child mode
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--path", default="fast", help=argparse.SUPPRESS)
    parser.add_argument("--resolution", type=int, default=0, help=argparse.SUPPRESS)
    parser.add_argument("--image-a", type=Path, help=argparse.SUPPRESS)
    parser.add_argument("--image-b", type=Path, help=argparse.SUPPRESS)
    parser.add_argument("--out", type=Path, help=argparse.SUPPRESS)
    parser.add_argument("--budget-bytes", type=int, default=None, help=argparse.SUPPRESS)
    parser.add_argument("--floor", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        return child(args)
    if args.repeat < 1:
        parser.error("--repeat must be at least 1")
    if args.pairs < 1:
        parser.error("--pairs must be at least 1")
    if args.memory_budget is not None and args.memory_budget <= 0:
        parser.error("--memory-budget must be positive (GB)")

    gpu = args.device.startswith("cuda")
    default = "720,1200,1600,2400,3200,3840" if gpu else "400,720,1200,1600"
    resolutions = [int(r) for r in (args.resolutions or default).split(",")]
    tmp = Path(tempfile.mkdtemp(prefix="xres-bench-"))
    args.image_a, args.image_b = make_pair(tmp)
    args.checkpoint = args.checkpoint or default_checkpoint(tmp)
    if args.checkpoint.parent == tmp:  # a run from a worktree without ../shared lands here
        print(
            "note: the official-format random checkpoint was not found (set XRES_SHARED);"
            " these timings use the bench's own random weights, not comparable with runs"
            " on xrcnet_random.pth.tar"
        )
    print(
        f"pair 1024x768, checkpoint {args.checkpoint.name}, device {args.device}"
        + (f", medians of {args.repeat} runs" if args.repeat > 1 else "")
        + (
            f", the last of {args.pairs} matches in a row per process (a sweep's later pairs)"
            if args.pairs > 1
            else ""
        )
    )
    header = (
        "res",
        "path",
        "backbone",
        "coarse",
        "fine",
        "total s",
        "peak MB",
        "RSS MB",
        "speed x",
        "memory x",
        "identical",
        "fine %",
    )
    print(
        ("{:>6} {:>6} {:>9} {:>8} {:>8} {:>8} {:>8} {:>8} {:>8} {:>9} {:>9} {:>7}").format(*header)
    )
    rows = []
    for res in resolutions:
        if args.memory_budget is None:
            fast_runs = run_repeated(
                args, "fast", res, tmp / f"fast_{res}.npz", floor=not args.no_floor
            )
            budget_runs = None
        else:  # alternated, round by round
            fast_runs, budget_runs = run_alternated(args, res, tmp, int(args.memory_budget * 2**30))
        dense_runs = (
            run_repeated(args, "dense", res, tmp / f"dense_{res}.npz")
            if res <= args.reference_max
            else None
        )
        fast = summarise(fast_runs) if fast_runs else None
        dense = summarise(dense_runs) if dense_runs else None
        for path, r in (("fast", fast), ("dense", dense)):
            if r is None:
                continue
            t = r["timings"]
            row = {
                "resolution": res,
                "path": path,
                **{k: round(v, 3) for k, v in t.items()},
                "total": round(r["total"], 3),
                "first_total": round(r["first_total"], 3),
                "pairs": args.pairs,
                "peak_mb": (r["peak"] or 0) / 2**20,
                "rss_mb": r["maxrss"] / 2**20,
                "matches": r["n"],
                "runs": args.repeat,
            }
            if path == "fast" and dense is not None:
                row["speed_ratio"] = dense["total"] / r["total"]
                row["memory_ratio"] = (dense["peak"] or 0) / max(r["peak"] or 1, 1)
                # every fast run against the first reference run
                row["agreement"] = min(agreement(f["out"], dense_runs[0]["out"]) for f in fast_runs)
                row["identical"] = row["agreement"] == 1.0
            row["fine_share"] = statistics.median(r["shares"])
            row["fine_share_range"] = [min(r["shares"]), max(r["shares"])]
            rows.append(row)
            print(
                (
                    "{:>6} {:>6} {:>9.2f} {:>8.2f} {:>8.2f} {:>8.2f} {:>8.0f} {:>8.0f}"
                    " {:>8} {:>9} {:>9} {:>6.0f}%"
                ).format(
                    res,
                    path,
                    t.get("backbone", 0),
                    t.get("coarse", 0),
                    t.get("fine", 0),
                    r["total"],
                    row["peak_mb"],
                    row["rss_mb"],
                    f"{row['speed_ratio']:.1f}" if "speed_ratio" in row else "-",
                    f"{1 / row['memory_ratio']:.2f}" if row.get("memory_ratio") else "-",
                    _identity(row),
                    100 * row["fine_share"],
                ),
                flush=True,
            )
        if fast is not None:
            rows += floor_rows(args, res, fast, fast_runs, budget_runs, rows)
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
