"""Copy a training run's model into the package as the shipped demo checkpoint.

    python -m xres.train.ship RUN_DIR [--epoch N] [--assets xres/assets]

Writes ``xres_demo.pt`` (fp16 storage, loaded as fp32), ``xres_demo.json`` (training
settings, the command, the chosen epoch and its losses) and ``xres_demo_log.txt`` (the run's
``log.txt``). Default epoch: ``best.pt`` (lowest validation loss).
"""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

from xres.model.checkpoint import file_sha256, load_checkpoint, save_xres_checkpoint
from xres.train.loop import read_run_config

MAX_BYTES = 20 * 1024 * 1024
NOTE = (
    "small demo model trained on CPU by 'xres train' on synthetic homography pairs of "
    "scikit-image photographs; not the paper's weights"
)


def ship(run: str | Path, assets: str | Path, epoch: int | None = None) -> Path:
    run, assets = Path(run), Path(assets)
    source = run / (f"epoch_{epoch:03d}.pt" if epoch else "best.pt")
    loaded = load_checkpoint(source)
    cfg, command = read_run_config(run)
    meta = {**loaded.meta, "note": NOTE, "command": command, "source": source.name}
    assets.mkdir(parents=True, exist_ok=True)
    target = assets / "xres_demo.pt"
    save_xres_checkpoint(target, loaded.model, meta, half=True)
    if target.stat().st_size > MAX_BYTES:
        raise RuntimeError(f"{target} is {target.stat().st_size} bytes, over 20 MB")
    info = {
        "note": NOTE,
        "command": command,
        "train_config": cfg.to_dict(),
        "model_config": loaded.config.to_dict(),
        "epoch": meta.get("epoch"),
        "train_loss": meta.get("train_loss"),
        "val_loss": meta.get("val_loss"),
        "epochs_run": len(_epoch_lines(run)),
        "train_seconds": round(
            sum(float(line.split("seconds ")[1].split()[0]) for line in _epoch_lines(run)), 1
        ),
        "storage": "fp16",
        "sha256": file_sha256(target),
    }
    (assets / "xres_demo.json").write_text(json.dumps(info, indent=1) + "\n")
    shutil.copyfile(run / "log.txt", assets / "xres_demo_log.txt")
    return target


def _epoch_lines(run: Path) -> list[str]:
    return [
        line
        for line in (run / "log.txt").read_text().splitlines()
        if line.startswith("epoch ") and "seconds " in line
    ]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run")
    parser.add_argument("--epoch", type=int, default=None)
    parser.add_argument("--assets", default=str(Path(__file__).resolve().parents[1] / "assets"))
    args = parser.parse_args()
    target = ship(args.run, args.assets, args.epoch)
    print(f"{target} ({target.stat().st_size / 1e6:.1f} MB)")


if __name__ == "__main__":
    main()
