"""Speed-up of a sweep on 1 vs 2 vs 3 processes of this machine (torchrun, gloo, CPU).

    python benchmarks/bench_distributed.py                       # SIFT, synthetic set
    python benchmarks/bench_distributed.py --method xrcnet --checkpoint xrcnet.pth \\
        --resolutions 160,240,320 --sequences 2

Each process count sweeps the same synthetic set into a fresh run: 1 process is a plain
``xres sweep``, N > 1 is ``torchrun --standalone --nproc-per-node N -m xres sweep``. Every
run gets ``OMP_NUM_THREADS`` and ``OPENCV_FOR_THREADS_NUM`` = cores // N (the same threads in
all). Wall seconds include process start-up (import, dataset, model) as a user sees them;
with ``--repeat K`` the counts are run K times interleaved (1, 2, 3, 1, 2, 3, ...) and the
fastest of each is kept, against a machine whose other load drifts. The speed-up is t1 / tN,
all measured in this one call. The rows of every run are checked to be identical.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def sweep_args(args, data: Path, runs: Path) -> list[str]:
    out = [
        "sweep",
        "--dataset",
        "synthetic",
        "--root",
        str(data),
        "--method",
        args.method,
        "--resolutions",
        args.resolutions,
        "--top",
        str(args.top),
        "--runs-dir",
        str(runs),
        "--run-name",
        "bench",
        "--device",
        "cpu",
    ]
    if args.checkpoint:
        out += ["--checkpoint", str(args.checkpoint)]
    return out


def run(nproc: int, args, data: Path, work: Path, attempt: int = 0) -> float:
    runs = work / f"runs-{nproc}-{attempt}"
    cores = os.cpu_count() or 1
    env = {k: v for k, v in os.environ.items() if k not in ("WORLD_SIZE", "RANK", "LOCAL_RANK")}
    env["OMP_NUM_THREADS"] = env["OPENCV_FOR_THREADS_NUM"] = str(max(1, cores // nproc))
    cmd = [sys.executable, "-m", "xres", *sweep_args(args, data, runs)]
    if nproc > 1:
        cmd = [
            sys.executable,
            "-m",
            "torch.distributed.run",
            "--standalone",
            "--nproc-per-node",
            str(nproc),
            "-m",
            "xres",
            *sweep_args(args, data, runs),
        ]
    start = time.perf_counter()
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, check=False)
    seconds = time.perf_counter() - start
    if proc.returncode != 0:
        sys.exit(f"{nproc} process(es) failed:\n{proc.stderr[-3000:]}")
    return seconds


def rows(folder: Path) -> list[tuple]:
    from xres.store import RunStore

    with RunStore.open(folder) as store:
        return [
            (r.resolution, r.pair, r.status, r.n_matches, tuple(r.correct)) for r in store.rows()
        ]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--procs", default="1,2,3", help="process counts, e.g. 1,2,3")
    parser.add_argument("--method", default="sift", choices=["sift", "xrcnet"])
    parser.add_argument(
        "--checkpoint",
        type=Path,
        default=None,
        help="xrcnet checkpoint [default: the shipped demo model]",
    )
    parser.add_argument("--sequences", type=int, default=6, help="synthetic sequences")
    parser.add_argument("--size", type=int, default=640, help="synthetic image size, px")
    parser.add_argument("--resolutions", default="320,480,640,800,960")
    parser.add_argument("--top", type=int, default=2000)
    parser.add_argument(
        "--repeat",
        type=int,
        default=1,
        help="runs per process count, interleaved; the fastest is kept",
    )
    parser.add_argument("--work", type=Path, default=None, help="scratch folder [default: tmp]")
    args = parser.parse_args()
    procs = [int(p) for p in args.procs.split(",") if p.strip()]

    from xres.data.synthetic import make_synthetic

    with tempfile.TemporaryDirectory(dir=args.work) as tmp:
        work = Path(tmp)
        make_synthetic(work / "syn", sequences=args.sequences, seed=0, size=args.size)
        n_res = len(args.resolutions.split(","))
        load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
        print(
            f"{args.method}: {args.sequences * 5} pairs x {n_res} resolutions "
            f"({args.resolutions}), {args.size} px images; {os.cpu_count()} cores, "
            f"load average {load:.1f} before the runs"
        )
        times: dict[int, list[float]] = {n: [] for n in procs}
        for attempt in range(max(1, args.repeat)):
            for n in procs:
                times[n].append(run(n, args, work / "syn", work, attempt))
        reference = rows(work / f"runs-{procs[0]}-0" / "bench")
        same = all(
            rows(work / f"runs-{n}-{a}" / "bench") == reference
            for n in procs
            for a in range(len(times[n]))
        )
        base = min(times[procs[0]])
        print(f"{'processes':>9} {'seconds':>8} {'speed-up':>8}   all runs, s")
        for n in procs:
            best = min(times[n])
            print(
                f"{n:>9} {best:>8.1f} {base / best:>7.2f}x   "
                f"{', '.join(f'{t:.1f}' for t in times[n])}"
            )
        print(
            f"rows identical across process counts: {'yes' if same else 'NO'} "
            f"({len(reference)} rows)"
        )


if __name__ == "__main__":
    main()
