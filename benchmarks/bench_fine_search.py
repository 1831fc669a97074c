"""The fine stage with and without a projection (stage f, or stage e's), side by side, per pair.

    python benchmarks/bench_fine_search.py                     # 2 synthetic sequences, 720 px
    python benchmarks/bench_fine_search.py --resolutions 640,720 --repeat 3
    python benchmarks/bench_fine_search.py --knob MEAN_PROJECTION_DIMS

With the shipped demo checkpoint (or ``--checkpoint``) on the CPU, in this one process: each
pair's features are computed once per resolution, then the match runs with the knob off
(``knobs.PROJECTION_DIMS = 0``, stage f's projection; or ``MEAN_PROJECTION_DIMS``, the
means' projection of stage e and the probe) and on (its default), interleaved, the fastest
of ``--repeat`` kept. The matches and scores of both are checked to be identical. The demo
model's coarse maps are flat, so its fine stage is mostly the full search: what both
prune.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

KNOBS = ("PROJECTION_DIMS", "MEAN_PROJECTION_DIMS")


def timed_match(model, images, resolution, top, features, knob, dims):
    from xres.model import fast
    from xres.model.matcher import match_pair

    default = getattr(fast, knob)
    setattr(fast, knob, dims)
    try:
        timings = {}
        start = time.perf_counter()
        result = match_pair(model, *images, resolution, top, timings=timings, **features)
        wall = time.perf_counter() - start
    finally:
        setattr(fast, knob, default)
    answer = (result.matches_resized.tobytes(), result.scores.tobytes())
    return wall, timings.get("fine", float("nan")), answer


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sequences", type=int, default=2)
    parser.add_argument("--resolutions", default="720")
    parser.add_argument("--size", type=int, default=640, help="synthetic images, longer side")
    parser.add_argument("--top", type=int, default=2000)
    parser.add_argument("--repeat", type=int, default=1)
    parser.add_argument("--checkpoint", type=Path, default=None)
    parser.add_argument("--knob", choices=KNOBS, default=KNOBS[0], help="the projection off / on")
    args = parser.parse_args()

    from xres.data.images import read_image
    from xres.data.synthetic import open_synthetic
    from xres.methods.registry import default_checkpoint
    from xres.model import fast
    from xres.model.checkpoint import load_checkpoint
    from xres.model.matcher import extract_features

    model = load_checkpoint(args.checkpoint or default_checkpoint()).model
    variants = {"off": 0, "on": getattr(fast, args.knob)}
    totals = {name: 0.0 for name in variants}
    identical = True
    print(f"{args.knob}: {variants['on']} principal directions; fastest of {args.repeat}")
    print("| px | pair | fine s, off | fine s, on | match s, off | match s, on | ratio | same |")
    print("|---:|---|---:|---:|---:|---:|---:|---|")
    with tempfile.TemporaryDirectory() as tmp:
        pairs = open_synthetic(Path(tmp), sequences=args.sequences, size=args.size).pairs()
        for resolution in (int(r) for r in args.resolutions.split(",")):
            for pair in pairs:
                images = (read_image(pair.path_A), read_image(pair.path_B))
                features = {
                    "features_A": extract_features(model, images[0], resolution),
                    "features_B": extract_features(model, images[1], resolution),
                }
                best, answers = {}, set()
                for _ in range(args.repeat):
                    for name, dims in variants.items():
                        wall, fine, answer = timed_match(
                            model, images, resolution, args.top, features, args.knob, dims
                        )
                        answers.add(answer)
                        if name not in best or wall < best[name][0]:
                            best[name] = (wall, fine)
                same = len(answers) == 1
                identical &= same
                for name in variants:
                    totals[name] += best[name][0]
                (off, fine_off), (on, fine_on) = best["off"], best["on"]
                print(
                    f"| {resolution} | {pair.name} | {fine_off:.2f} | {fine_on:.2f} | {off:.2f} "
                    f"| {on:.2f} | {off / on:.2f}x | {'yes' if same else 'NO'} |"
                )
    print(
        f"all pairs: {totals['off']:.2f} s off, {totals['on']:.2f} s on: "
        f"{totals['off'] / totals['on']:.2f}x; identical: {'yes' if identical else 'NO'}"
    )


if __name__ == "__main__":
    main()
