"""How far ``--protocol official`` moves x from xres's per-axis scaling, per resolution, for a
4:3 HPatches-sized image (1200 x 900 native by default). Prints the README's table.

    python benchmarks/protocol_table.py [--width 1200 --height 900]
"""

from __future__ import annotations

import argparse

from xres.eval.protocol import max_x_shift
from xres.eval.sweep import GPU_RANGE
from xres.model.resize import resized_shape


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--width", type=int, default=1200)
    parser.add_argument("--height", type=int, default=900)
    args = parser.parse_args()
    W, H = args.width, args.height
    lo, hi, step = GPU_RANGE
    print(f"native {W} x {H}; x shift = x_resized * (H/h - W/w), largest at the right edge")
    print()
    print("| px | resized w x h | W/w | H/h | x shift at x = W, px | x shift, % |")
    print("|---:|---:|---:|---:|---:|---:|")
    # the default GPU sweep and the resolutions the papers report (1600, 2000, 3000, 3200)
    for res in sorted(set(range(lo, hi + 1, step)) | {1200, 1600, 2000, 3000, 3200, 3840}):
        h, w = resized_shape(H, W, res)
        px, pct = max_x_shift((H, W), res)
        print(f"| {res} | {w} x {h} | {W / w:.4f} | {H / h:.4f} | {px:.1f} | {pct:.2f} |")


if __name__ == "__main__":
    main()
