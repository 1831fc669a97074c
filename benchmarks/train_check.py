"""Quick check of trained checkpoints against their random initialisation on the synthetic
evaluation set: MMA at 1..10 px (i / v / overall) and the area over 1..6 px.

    python benchmarks/train_check.py runs/xres_demo/epoch_001.pt [more.pt ...] \
        --random-seed 1 --resolution 320 --sequences 4 --top 500

Each checkpoint line prints MMA@3 and area per split; ``--random-seed`` adds the untrained
model built with that seed (what ``xres train --seed`` starts from).

    python benchmarks/train_check.py --curves runs/xres_demo --out docs/training_curves.png

draws a run's per-split validation areas per epoch (its ``val_mma.jsonl``, written by
``xres train --val-resolutions``) and prints them as a markdown table.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch


def evaluate(model, dataset, resolution: int, top: int) -> dict:
    from xres.eval.metrics import areas, correct_counts, mma_curves
    from xres.model.matcher import match_pair

    rows = []
    for pair in dataset.pairs():
        image_A, image_B, H = pair.load()
        m = match_pair(model, image_A, image_B, resolution, top=top).to_native()
        rows.append((pair.split, correct_counts(m.keypoints_A, m.keypoints_B, H), len(m)))
    curves = mma_curves(rows)
    return {"mma3": {k: float(v[2]) for k, v in curves.items()}, "area": areas(curves)}


def curves(run: Path, out: Path | None, baseline: dict | None = None) -> None:
    """The validation areas of ``run/val_mma.jsonl`` per epoch: a table, and a figure."""
    lines = [json.loads(x) for x in (run / "val_mma.jsonl").read_text().splitlines() if x]
    resolutions = sorted({k for x in lines for k in x if k != "epoch"}, key=int)
    head = " | ".join(f"{r} px {s}" for r in resolutions for s in ("i", "v", "all"))
    print(f"| epoch | {head} |")
    print("|---:|" + "---:|" * (3 * len(resolutions)))
    for x in lines:
        cells = [
            f"{x[r]['area'][s]:.2f}" for r in resolutions for s in ("i", "v", "overall") if r in x
        ]
        print(f"| {x['epoch']} | " + " | ".join(cells) + " |")
    if out is None:
        return
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(resolutions), figsize=(5 * len(resolutions), 3.6))
    axes = np.atleast_1d(axes)
    for ax, r in zip(axes, resolutions):
        epochs = [x["epoch"] for x in lines if r in x]
        for split, name in (("i", "illumination"), ("v", "viewpoint"), ("overall", "overall")):
            ax.plot(epochs, [x[r]["area"][split] for x in lines if r in x], "o-", label=name)
            if baseline and r in baseline:
                ax.axhline(baseline[r][split], ls=":", color=ax.lines[-1].get_color())
        ax.set(title=f"validation, {r} px", xlabel="epoch", ylabel="area (1..6 px, max 5)")
        ax.set_ylim(0, 5)
        ax.grid(alpha=0.3)
    axes[0].legend(title="dotted: random start" if baseline else None, fontsize=8)
    fig.tight_layout()
    fig.savefig(out, dpi=90)
    print(f"figure -> {out}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoints", nargs="*")
    parser.add_argument("--curves", type=Path, default=None, help="a run folder to draw")
    parser.add_argument("--out", type=Path, default=None, help="--curves: the figure file")
    parser.add_argument(
        "--baseline", type=Path, default=None, help="--curves: JSON {res: {split: area}}"
    )
    parser.add_argument("--random-seed", type=int, default=None)
    parser.add_argument("--backbone", default="resnet18fpn_3_256_4")
    parser.add_argument("--resolution", type=int, default=320)
    parser.add_argument("--sequences", type=int, default=4)
    parser.add_argument("--size", type=int, default=640)
    parser.add_argument("--top", type=int, default=500)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    if args.curves:
        base = json.loads(args.baseline.read_text()) if args.baseline else None
        curves(args.curves, args.out, base)
        return
    torch.set_num_threads(args.threads)
    torch.set_flush_denormal(True)

    from xres.config import ModelConfig
    from xres.data.synthetic import open_synthetic
    from xres.model.checkpoint import load_checkpoint
    from xres.model.xrcnet import XRCNet

    dataset = open_synthetic(sequences=args.sequences, size=args.size)
    models = []
    if args.random_seed is not None:
        torch.manual_seed(args.random_seed)
        models.append(
            (
                f"random init (seed {args.random_seed})",
                XRCNet(ModelConfig(backbone=args.backbone)).eval(),
            )
        )
    for path in args.checkpoints:
        models.append((path, load_checkpoint(path).model))
    for name, model in models:
        start = time.perf_counter()
        r = evaluate(model, dataset, args.resolution, args.top)
        fmt = " ".join(f"{k} {r['mma3'][k]:.3f}/{r['area'][k]:.2f}" for k in ("i", "v", "overall"))
        print(f"{name}: MMA@3/area {fmt} ({time.perf_counter() - start:.0f} s)", flush=True)


if __name__ == "__main__":
    np.set_printoptions(precision=3)
    main()
