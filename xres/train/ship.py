"""Copy a training run's model into the package as the shipped demo checkpoint.

    python -m xres.train.ship RUN_DIR [--epoch N] [--assets xres/assets]
        [--blend-with CHECKPOINT --blend-weight W]

Writes ``xres_demo.pt`` (fp16 storage, loaded as fp32), ``xres_demo.json`` (training
settings, the command, the chosen epoch, its losses and validation MMA),
``xres_demo_log.txt`` (the run's ``log.txt``), ``xres_demo_val_mma.jsonl`` (the per-split
validation curves, when measured) and ``xres_demo_card.md``, the model card (data, command,
budget, what it is not). Default epoch: ``best.pt`` (highest validation area when measured,
else lowest validation loss). With ``--blend-with``, the shipped weights are the average
``W * run + (1 - W) * CHECKPOINT`` of two models of the same architecture (a weight average
of a fine-tuned model and the model it started from, as WiSE-FT does: it can keep what
each is good at); the card names both and the weight.
"""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

import torch

from xres.errors import XresError
from xres.model.checkpoint import file_sha256, load_checkpoint, save_xres_checkpoint
from xres.train.loop import read_run_config

MAX_BYTES = 20 * 1024 * 1024
NOTE = (
    "small demo model trained on CPU by 'xres train' on synthetic homography pairs of "
    "photographs shipped with scikit-image and matplotlib and procedural textures; not the "
    "paper's weights"
)
CARD = """# Model card: xres_demo.pt (the demo model, not the paper's weights)

**What it is.** XRCNet's architecture (`{backbone}`, learned consensus off) trained by
`xres train` from its random initialisation (seed {seed}) on this project's shared 2-core CPU,
to show `xres sweep` with no arguments doing something meaningful without a download.
{params} parameters, stored in fp16 ({size_mb:.1f} MB), loaded as fp32.

**Data.** Synthetic pairs with exact correspondences (random homographies and illumination
changes made by the evaluation set's own generators, `xres.data.synthetic`) from {data}.
Never the photographs of the synthetic evaluation set ({eval_images}).

**Command.**

    {command}

then `python -m xres.train.ship RUN{ship_flags}` (epoch {epoch} of {epochs_run}, `{source}`).
{lineage}{blend}
**Budget.** {epochs_run} epochs of {iterations} batches of {batch_size} pairs at {image_size} px
({steps} batches), {minutes:.0f} minutes of one CPU thread shared with other jobs{phase}.
Validation per epoch: the evaluation's
generator on {val_photos}, MMA and area per split ({val_resolutions} px), in
`xres_demo_val_mma.jsonl` and `xres_demo_log.txt`; this epoch: {val_line}.

**What it is not.** Not the paper's model (that is the official `xrcnet.pth`, trained on
MegaDepth with an ImageNet backbone); not trained on real scenes or real viewpoint changes;
its numbers are not comparable with published ones and say nothing about HPatches or InLoc.
How it compares with its own random start and with SIFT on the synthetic evaluation set is
the README's table ("The embedded demo model", `python benchmarks/demo_table.py`). For real
results use `--checkpoint xrcnet.pth`.
"""


def blend(model, partner, weight: float) -> None:
    """Set ``model``'s floating-point weights (BatchNorm statistics included) to
    ``weight * model + (1 - weight) * partner``, in place."""
    _check_weight(weight)
    if partner.config.to_dict() != model.config.to_dict():
        raise XresError("the blend's checkpoints have different architectures")
    mine, theirs = model.state_dict(), partner.state_dict()
    with torch.no_grad():
        for key, value in mine.items():
            if value.is_floating_point():
                value.mul_(weight).add_(theirs[key].to(value.dtype), alpha=1 - weight)


def _check_weight(weight: float) -> None:
    if not 0 < weight <= 1:
        raise XresError(f"blend-weight must be in (0, 1], got {weight}")


def _describe(path: Path, meta: dict | None = None) -> dict:
    """A checkpoint outside a run folder: its hash and the command stored in it, read now
    (before shipping may overwrite it); ``meta``: its metadata when already loaded."""
    about = {"checkpoint": str(path)}
    if path.is_file():
        about["sha256"] = file_sha256(path)
        meta = load_checkpoint(path).meta if meta is None else meta
        if meta.get("command"):
            about["command"] = meta["command"]
        trained = meta.get("train_config")
        if isinstance(trained, dict) and not trained.get("init_checkpoint"):
            about["seed"] = trained.get("seed")  # it trained from its random start
    return about


def ship(
    run: str | Path,
    assets: str | Path,
    epoch: int | None = None,
    blend_with: str | Path | None = None,
    blend_weight: float | None = None,
) -> Path:
    run, assets = Path(run), Path(assets)
    if (blend_with is None) != (blend_weight is None):
        raise XresError("--blend-with and --blend-weight go together")
    if blend_weight is not None:  # before anything is loaded
        _check_weight(blend_weight)
    source = run / (f"epoch_{epoch:03d}.pt" if epoch else "best.pt")
    loaded = load_checkpoint(source)
    cfg, command = read_run_config(run)
    lineage = started_from(cfg.init_checkpoint)  # before the target may be overwritten
    meta = {**loaded.meta, "note": NOTE, "command": command, "source": source.name}
    if blend_with is not None:
        partner = load_checkpoint(blend_with)
        blend(loaded.model, partner.model, float(blend_weight))
        about = _describe(Path(blend_with), partner.meta)
        meta["blend"] = {**about, "weight_of_run": float(blend_weight)}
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
        "train_seconds": round(_seconds(run), 1),
        "storage": "fp16",
        "source": source.name,
        "sha256": file_sha256(target),
    }
    if meta.get("val_mma"):
        info["val_mma"] = meta["val_mma"]  # of the run's epoch, not of a blend
    if "blend" in meta:
        info["blend"] = meta["blend"]
    if lineage:
        info["started_from"] = lineage
    info["random_start_seed"] = lineage[-1].get("seed", "unknown") if lineage else cfg.seed
    (assets / "xres_demo.json").write_text(json.dumps(info, indent=1) + "\n")
    shutil.copyfile(run / "log.txt", assets / "xres_demo_log.txt")
    if (run / "val_mma.jsonl").is_file():
        shutil.copyfile(run / "val_mma.jsonl", assets / "xres_demo_val_mma.jsonl")
    (assets / "xres_demo_card.md").write_text(card(info, run, loaded.model, target))
    return target


def started_from(init: str | None) -> list[dict]:
    """The runs an ``--init-checkpoint`` chain went through, latest first: each one's
    command, checkpoint, seed and epochs (read from the run folder holding the checkpoint)."""
    chain = []
    while init:
        folder = Path(init).parent
        try:
            cfg, command = read_run_config(folder)
        except (OSError, ValueError):  # not an xres run folder: the chain ends here
            chain.append(_describe(Path(init)))
            break
        chain.append(
            {
                "checkpoint": str(init),
                "command": command,
                "seed": cfg.seed,
                "epochs": _epochs(folder),
                "minutes": round(_seconds(folder) / 60, 1),
            }
        )
        init = cfg.init_checkpoint
    return chain


def _seconds(run: Path) -> float:
    """Training seconds of a run folder, from its log's epoch lines."""
    return sum(float(line.split("seconds ")[1].split()[0]) for line in _epoch_lines(run))


def _epochs(run: Path) -> int:
    return len(_epoch_lines(run))


def card(info: dict, run: Path, model, target: Path) -> str:
    """The model card's text from the shipped run's settings and log."""
    from xres.data.synthetic import EVAL_IMAGES
    from xres.train.validate import format_mma

    cfg = info["train_config"]
    data = next(
        (
            line.removeprefix("# data: ").removeprefix("synthetic pairs from ")
            for line in (run / "log.txt").read_text().splitlines()
            if line.startswith("# data: ")
        ),
        cfg["dataset"],
    )
    val_mma = info.get("val_mma") or {}
    lineage = "".join(
        f"\nIt started from `{x['checkpoint']}` ({_provenance(x)})"
        + (f", made by:\n\n    {x['command']}\n" if "command" in x else ".\n")
        for x in info.get("started_from", [])
    )
    mix = info.get("blend")
    blend_text = (
        f"\n**Blend.** The shipped weights are {mix['weight_of_run']:g} x that epoch + "
        f"{1 - mix['weight_of_run']:g} x `{mix['checkpoint']}` (sha256 "
        f"{mix.get('sha256', '?')[:12]}...), every weight and BatchNorm statistic"
        + (
            f"; that checkpoint was made by:\n\n    {mix['command']}\n"
            if mix.get("command")
            else ".\n"
        )
        + "\nThe validation line below is the run's epoch alone, not the blend.\n"
        if mix
        else ""
    )
    ship_flags = f" --epoch {info['epoch']}" if info.get("source", "best.pt") != "best.pt" else ""
    if mix:
        ship_flags += f" --blend-with {mix['checkpoint']} --blend-weight {mix['weight_of_run']:g}"
    return CARD.format(
        ship_flags=ship_flags,
        lineage=lineage,
        blend=blend_text,
        backbone=cfg["backbone"],
        seed=info["random_start_seed"],
        params=sum(p.numel() for p in model.parameters()),
        size_mb=target.stat().st_size / 1e6,
        data=data,
        eval_images=", ".join(EVAL_IMAGES),
        command=info["command"],
        epoch=info["epoch"],
        epochs_run=info["epochs_run"],
        source=info.get("source", "best.pt"),
        iterations=cfg["iterations"],
        batch_size=cfg["batch_size"],
        image_size=cfg["image_size"],
        steps=info["epochs_run"] * cfg["iterations"],
        minutes=info["train_seconds"] / 60,
        phase=(
            f"; the first {cfg['coarse_head_epochs']} epochs trained the coarse head alone"
            if cfg.get("coarse_head_epochs")
            else ""
        ),
        val_photos=data.split("(validation: ")[-1].rstrip(")") if "validation" in data else "-",
        val_resolutions=", ".join(map(str, cfg.get("val_resolutions", []))) or "none",
        val_line=format_mma({int(k): v for k, v in val_mma.items()}) if val_mma else "-",
    )


def _provenance(start: dict) -> str:
    """How a start of the lineage is known: its run folder's epochs and minutes, or the
    file's hash (a checkpoint outside a run folder, e.g. the model shipped before)."""
    if "epochs" in start:
        return f"its run finished {start['epochs']} epochs in {start.get('minutes', '?')} minutes"
    return f"sha256 {start['sha256'][:12]}..." if "sha256" in start else "not a run folder"


def _epoch_lines(run: Path) -> list[str]:
    """The log's finished-epoch lines (none where the run has no log yet)."""
    if not (run / "log.txt").is_file():
        return []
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
    parser.add_argument("--blend-with", default=None, help="a checkpoint to average with")
    parser.add_argument("--blend-weight", type=float, default=None, help="the run's weight")
    args = parser.parse_args()
    try:
        target = ship(args.run, args.assets, args.epoch, args.blend_with, args.blend_weight)
    except (XresError, OSError) as error:  # a bad setting or a missing file: one line
        parser.exit(2, f"error: {error}\n")
    print(f"{target} ({target.stat().st_size / 1e6:.1f} MB)")


if __name__ == "__main__":
    main()
