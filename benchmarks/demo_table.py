"""The README table and figure of the shipped demo model: it against its own random
initialisation and SIFT on the synthetic evaluation set, per resolution (MMA@3 and area,
i / v / overall).

    python benchmarks/demo_table.py [--resolutions 320,480,640] [--sequences 6] \
        [--table docs/demo_table.md] [--figures docs/figures]

Runs three ``xres sweep`` runs on the default synthetic set (the one ``xres sweep`` with no
arguments uses), prints a markdown table (and writes it to ``--table``), then draws the three
runs in one figure with ``xres plot`` (MMA curves and area per resolution, ``--figures``).
"""

from __future__ import annotations

import argparse
import json
import shutil
import tempfile
from pathlib import Path

# run names are the figure's labels
RUNS = ("demo_model", "random_init", "SIFT")


def xres(args: list[str]) -> None:
    from click.testing import CliRunner

    from xres.cli import cli

    result = CliRunner().invoke(cli, [str(a) for a in args])
    if result.exit_code != 0:
        raise SystemExit(f"xres {' '.join(map(str, args))} failed: {result.output.strip()}")


def random_start(checkpoint: Path, seed: int, out: Path) -> Path:
    """The untrained network ``xres train --seed`` starts from, as a checkpoint."""
    import torch

    from xres.config import ModelConfig
    from xres.model.checkpoint import load_checkpoint, save_xres_checkpoint
    from xres.model.xrcnet import XRCNet

    config = ModelConfig.from_dict(load_checkpoint(checkpoint).config.to_dict())
    torch.manual_seed(seed)
    save_xres_checkpoint(out, XRCNet(config).eval())
    return out


def table(rows: dict[str, dict], sequences: int) -> str:
    first = next(iter(rows.values()))
    n = first["resolutions"][0].get("n_pairs")
    lines = [
        f"synthetic evaluation set: {sequences} sequences, {n} pairs, top 2000",
        "",
        "| method | px | MMA@3 i | MMA@3 v | MMA@3 all | area i | area v | area all |",
        "|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for label, summary in rows.items():
        best = summary["optimal"]["overall"]
        for r in summary["resolutions"]:
            m, a = r["mma"], r["area"]
            mark = " (X)" if r["resolution"] == best else ""
            mma3 = [_fmt(m[k][2] if m.get(k) else None, 3) for k in ("i", "v", "overall")]
            area = [_fmt(a.get(k), 2) for k in ("i", "v", "overall")]
            lines.append(f"| {label} | {r['resolution']}{mark} | " + " | ".join(mma3 + area) + " |")
    return "\n".join(lines)


def main() -> None:
    from xres.assets import demo_checkpoint

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--resolutions", default="320,480,640")
    parser.add_argument("--sequences", type=int, default=6)
    parser.add_argument("--checkpoint", type=Path, default=None, help="[default: the demo]")
    parser.add_argument(
        "--seed", type=int, default=None, help="random initialisation [default: the demo's]"
    )
    parser.add_argument("--table", type=Path, default=None, help="also write the table here")
    parser.add_argument("--figures", type=Path, default=None, help="folder for the figures")
    parser.add_argument("--runs-dir", type=Path, default=None, help="[default: a temp folder]")
    args = parser.parse_args()
    demo = args.checkpoint or demo_checkpoint()
    seed = args.seed
    if seed is None:
        meta = json.loads((demo_checkpoint().parent / "xres_demo.json").read_text())
        seed = meta.get("random_start_seed", meta["train_config"]["seed"])
    tmp = Path(tempfile.mkdtemp(prefix="xres-demo-table-"))
    runs_dir = args.runs_dir or tmp / "runs"
    init = random_start(demo, seed, tmp / "random_init.pt")
    common = ["sweep", "--dataset", "synthetic", "--synth-sequences", args.sequences]
    common += ["--resolutions", args.resolutions, "--runs-dir", runs_dir]
    methods = {
        "demo model": ["--checkpoint", demo],
        f"random init (seed {seed})": ["--checkpoint", init],
        "SIFT": ["--method", "sift"],
    }
    rows = {}
    for run, (label, extra) in zip(RUNS, methods.items()):
        out = tmp / f"{run}.json"
        xres(common + extra + ["--run-name", run, "--json", out])
        rows[label] = json.loads(out.read_text())
    text = table(rows, args.sequences)
    print(text)
    if args.table:
        args.table.write_text(text + "\n")
    if args.figures:
        drawn = tmp / "figures"
        xres(["plot", *(runs_dir / r for r in RUNS), "--figures", "mma,area", "--out", drawn])
        args.figures.mkdir(parents=True, exist_ok=True)
        for png in sorted(drawn.glob("*.png")):
            shutil.copyfile(png, args.figures / f"demo_{png.name}")
            print(f"figure -> {args.figures / f'demo_{png.name}'}")


def _fmt(value, digits: int) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


if __name__ == "__main__":
    main()
