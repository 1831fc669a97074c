"""The README table of the shipped demo model: it against its own random initialisation and
SIFT on the synthetic evaluation set, per resolution (MMA@3 and area, i / v / overall).

    python benchmarks/demo_table.py [--resolutions 320,480,640] [--sequences 6]

Runs three ``xres sweep`` runs on the default synthetic set (the one ``xres sweep`` with no
arguments uses) and prints a markdown table.
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path


def sweep(args: list[str]) -> dict:
    from click.testing import CliRunner

    from xres.cli import cli

    result = CliRunner().invoke(cli, args)
    if result.exit_code != 0:
        raise SystemExit(f"xres {' '.join(args)} failed: {result.output.strip()}")


def main() -> None:
    import torch

    from xres.assets import demo_checkpoint
    from xres.config import ModelConfig
    from xres.model.checkpoint import load_checkpoint, save_xres_checkpoint
    from xres.model.xrcnet import XRCNet

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--resolutions", default="320,480,640")
    parser.add_argument("--sequences", type=int, default=6)
    parser.add_argument(
        "--seed",
        type=int,
        default=None,
        help="seed of the random initialisation [default: the demo's --seed]",
    )
    args = parser.parse_args()
    demo = demo_checkpoint()
    meta = json.loads((demo.parent / "xres_demo.json").read_text())
    seed = args.seed if args.seed is not None else meta["train_config"]["seed"]
    tmp = Path(tempfile.mkdtemp(prefix="xres-demo-table-"))
    torch.manual_seed(seed)  # what `xres train --seed` starts from
    random_init = tmp / "random_init.pt"
    save_xres_checkpoint(
        random_init, XRCNet(ModelConfig.from_dict(load_checkpoint(demo).config.to_dict())).eval()
    )
    common = [
        "sweep",
        "--dataset",
        "synthetic",
        "--synth-sequences",
        str(args.sequences),
        "--resolutions",
        args.resolutions,
        "--runs-dir",
        str(tmp / "runs"),
    ]
    rows = {}
    for label, extra in (
        ("demo model", ["--checkpoint", str(demo)]),
        (f"random init (seed {seed})", ["--checkpoint", str(random_init)]),
        ("SIFT", ["--method", "sift"]),
    ):
        out = tmp / f"{len(rows)}.json"
        sweep(common + extra + ["--json", str(out)])
        rows[label] = json.loads(out.read_text())
    first = next(iter(rows.values()))
    n = first["resolutions"][0].get("n_pairs")
    print(f"synthetic evaluation set: {args.sequences} sequences, {n} pairs, top 2000\n")
    print("| method | px | MMA@3 i | MMA@3 v | MMA@3 all | area i | area v | area all |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|")
    for label, summary in rows.items():
        best = summary["optimal"]["overall"]
        for r in summary["resolutions"]:
            m, a = r["mma"], r["area"]
            mark = " (X)" if r["resolution"] == best else ""
            mma3 = [_fmt(m[k][2] if m.get(k) else None, 3) for k in ("i", "v", "overall")]
            area = [_fmt(a.get(k), 2) for k in ("i", "v", "overall")]
            print(f"| {label} | {r['resolution']}{mark} | " + " | ".join(mma3 + area) + " |")


def _fmt(value, digits: int) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


if __name__ == "__main__":
    main()
