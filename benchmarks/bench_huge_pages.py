"""Transparent huge pages on and off: the same matches, one process each, side by side.

    python benchmarks/bench_huge_pages.py                      # 1200 px, 3 matches, 2 rounds
    python benchmarks/bench_huge_pages.py --resolution 2400 --matches 2

``import xres`` sets PyTorch's ``THP_MEM_ALLOC_ENABLE=1`` (CPU tensors of 2 MB and more in
transparent huge pages) unless the environment sets it. Each child process runs with it
``1`` or ``0``, first one untimed 256 px match, then ``--matches`` matches of the benchmark's
pair (``bench_matcher.py``'s: 1024x768, the official-format random checkpoint) at
``--resolution``, and prints each match's stage seconds. The order of the two settings
alternates between rounds (on, off, then off, on: on this machine whichever of two
back-to-back runs comes second is often slower). Printed: every match, then per setting the
median over rounds of the first match and of the later ones (a sweep's pairs after its first),
and the ratios off / on. The Linux kernel must allow it (``madvise`` or ``always`` in
``/sys/kernel/mm/transparent_hugepage/enabled``); elsewhere both settings are the same.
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

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "benchmarks"))
sys.path.insert(0, str(REPO))

from bench_matcher import WARM_UP, default_checkpoint, make_pair  # noqa: E402

THP_FILE = Path("/sys/kernel/mm/transparent_hugepage/enabled")


def child(args) -> None:
    import torch

    import xres  # noqa: F401  (sets THP_MEM_ALLOC_ENABLE unless the parent did)
    from xres.data.images import read_image
    from xres.model.checkpoint import load_checkpoint
    from xres.model.matcher import match_pair

    torch.set_num_threads(args.threads or torch.get_num_threads())
    model = load_checkpoint(args.checkpoint).model
    a, b = read_image(args.image_a), read_image(args.image_b)
    match_pair(model, a, b, WARM_UP, device="cpu")
    matches = []
    for _ in range(args.matches):
        timings: dict = {}
        start = time.perf_counter()
        match_pair(model, a, b, args.resolution, device="cpu", timings=timings)
        matches.append({"total": time.perf_counter() - start, **timings})
    maxrss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    print(json.dumps({"matches": matches, "maxrss": maxrss}))


def run_child(args, setting: str) -> dict:
    cmd = [sys.executable, __file__, "--child", "--resolution", str(args.resolution)]
    cmd += ["--matches", str(args.matches), "--checkpoint", str(args.checkpoint)]
    cmd += ["--image-a", str(args.image_a), "--image-b", str(args.image_b)]
    if args.threads:
        cmd += ["--threads", str(args.threads)]
    env = {**os.environ, "THP_MEM_ALLOC_ENABLE": setting}
    p = subprocess.run(cmd, env=env, capture_output=True, text=True)
    if p.returncode != 0:  # the child's own last line, not a traceback of this process
        last = (p.stderr.strip().splitlines() or ["(no output)"])[-1]
        sys.exit(f"bench_huge_pages: a match with THP_MEM_ALLOC_ENABLE={setting} failed: {last}")
    return json.loads(p.stdout.strip().splitlines()[-1])


def _stages(m: dict) -> str:
    return " ".join(f"{k} {m.get(k, 0):6.2f}" for k in ("total", "backbone", "coarse", "fine"))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--resolution", type=int, default=1200)
    parser.add_argument("--matches", type=int, default=3, help="timed matches per process")
    parser.add_argument("--rounds", type=int, default=2, help="processes per setting")
    parser.add_argument("--checkpoint", type=Path, default=None)
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--image-a", type=Path, help=argparse.SUPPRESS)
    parser.add_argument("--image-b", type=Path, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        return child(args)
    if args.matches < 2 or args.rounds < 1:
        parser.error("--matches must be at least 2 and --rounds at least 1")
    if args.resolution < 1:
        parser.error("--resolution must be positive (px)")
    if args.checkpoint is not None and not args.checkpoint.is_file():
        parser.error(f"--checkpoint {args.checkpoint}: no such file")
    tmp = Path(tempfile.mkdtemp(prefix="xres-thp-"))
    args.image_a, args.image_b = make_pair(tmp)
    args.checkpoint = args.checkpoint or default_checkpoint(tmp)
    kernel = THP_FILE.read_text().strip() if THP_FILE.exists() else "(no THP on this system)"
    print(f"{args.resolution} px, {args.matches} matches per process; kernel THP: {kernel}")
    runs: dict[str, list[dict]] = {"1": [], "0": []}
    for r in range(args.rounds):
        for setting in ("1", "0") if r % 2 == 0 else ("0", "1"):
            result = run_child(args, setting)
            runs[setting].append(result)
            name = "on " if setting == "1" else "off"
            for i, m in enumerate(result["matches"]):
                print(f"round {r + 1} {name} match {i + 1}: {_stages(m)}", flush=True)
            print(f"round {r + 1} {name} max RSS {result['maxrss'] / 2**20:.0f} MB")
    summary = {}
    for setting, results in runs.items():
        first = statistics.median(res["matches"][0]["total"] for res in results)
        later = statistics.median(m["total"] for res in results for m in res["matches"][1:])
        backbone = statistics.median(m["backbone"] for res in results for m in res["matches"][1:])
        summary[setting] = (first, later, backbone)
    for setting, name in (("1", "on"), ("0", "off")):
        first, later, backbone = summary[setting]
        print(
            f"huge pages {name:>3}: first match {first:.2f} s, later matches {later:.2f} s"
            f" (backbone {backbone:.2f} s), medians"
        )
    on, off = summary["1"], summary["0"]
    print(
        f"off / on: first match {off[0] / on[0]:.2f}x, later matches {off[1] / on[1]:.2f}x,"
        f" their backbone {off[2] / on[2]:.2f}x"
    )


if __name__ == "__main__":
    main()
