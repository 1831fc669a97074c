"""``xres train --out DIR``: train XRCNet with strong supervision (synthetic or MegaDepth)."""

from __future__ import annotations

import shlex
import sys
from pathlib import Path

import click

from xres.cli._errors import one_line_errors

_OPTION = {"val_pairs": "--val-count", "train_backbone": "--train-backbone/--freeze-backbone"}


def _int_list(example: str):
    def parse(ctx, param, value):
        if value is None:
            return None
        try:
            return tuple(int(v) for v in value.split(",") if v.strip())
        except ValueError:
            raise click.BadParameter(f"expected comma-separated {example}, got {value!r}") from None

    return parse


_milestones = _int_list("epoch numbers like 5,10,15")


def _best_note(state, folder: Path) -> str:
    last = state.history[-1] if state.history else {}
    if last.get("val_mma"):  # best.pt by the validation area (RunState.best is minus it)
        return f"best mean validation area {-state.best:.3f} -> {folder / 'best.pt'}"
    return f"best validation loss {state.best:.6f} -> {folder / 'best.pt'}"


@click.command("train")
@click.option(
    "--out",
    "-o",
    type=click.Path(path_type=Path),
    default=None,
    help="Run folder for checkpoints, log.txt and train.json (new or empty).",
)
@click.option(
    "--resume",
    type=click.Path(path_type=Path),
    default=None,
    help="Continue the run in this folder from its last finished epoch.",
)
@click.option(
    "--dataset",
    type=click.Choice(["synthetic"]),
    default=None,
    help="Synthetic pairs from the shipped photographs [default when no --pairs].",
)
@click.option(
    "--pairs",
    type=click.Path(path_type=Path),
    default=None,
    help="MegaDepth-format pairs file: 'image1 image2 x1 y1 x2 y2 ...' per line.",
)
@click.option(
    "--images",
    type=click.Path(path_type=Path),
    default=None,
    help="Folder the pairs file's image paths are relative to.",
)
@click.option(
    "--val-pairs",
    "val_pairs_file",
    type=click.Path(path_type=Path),
    default=None,
    help="Validation pairs file (MegaDepth format) [default: last tenth of --pairs].",
)
@click.option(
    "--config-file",
    type=click.Path(path_type=Path),
    default=None,
    help="JSON settings (official configs/xrcnet.json layout or xres keys); flags override it.",
)
@click.option("--backbone", default=None, help="Backbone [default: resnet18fpn_3_256_4].")
@click.option(
    "--image-size",
    type=int,
    default=None,
    help="Square training image side, px, multiple of 16 [default: 400].",
)
@click.option("--batch-size", type=int, default=None, help="Pairs per batch [default: 4].")
@click.option(
    "--num-key",
    type=int,
    default=None,
    help="Correspondences per pair and direction [default: 128].",
)
@click.option(
    "--optimizer",
    type=click.Choice(["sgd", "adam"]),
    default=None,
    help="Optimiser [default: sgd, momentum 0.9].",
)
@click.option("--lr", type=float, default=None, help="Learning rate [default: 0.01].")
@click.option(
    "--coarse-head-lr",
    type=float,
    default=None,
    help="Learning rate of the coarse head (last 1/16 convolution) [default: --lr].",
)
@click.option(
    "--coarse-head-epochs",
    type=int,
    default=None,
    help="First epochs that train the coarse head alone [default: 0].",
)
@click.option(
    "--illumination-share",
    type=float,
    default=None,
    help="Share of synthetic training pairs with identity geometry and an illumination "
    "change [default: 0.3].",
)
@click.option(
    "--views",
    type=click.Choice(["crop", "sequence"]),
    default=None,
    help="How synthetic viewpoint pairs are made: 'crop' (a square crop and a view around it) "
    "or 'sequence' (as the evaluation makes a v_ sequence's pair 1-k) [default: crop].",
)
@click.option(
    "--milestones",
    callback=_milestones,
    default=None,
    help="Epochs at which the lr is multiplied by --gamma [default: 5,10,15].",
)
@click.option("--gamma", type=float, default=None, help="lr factor at milestones [default: 0.5].")
@click.option("--epochs", type=int, default=None, help="Number of epochs [default: 40].")
@click.option(
    "--iterations",
    type=int,
    default=None,
    help="Batches per epoch with synthetic data [default: 100].",
)
@click.option(
    "--val-count",
    "val_pairs",
    type=int,
    default=None,
    help="Synthetic validation pairs [default: 32].",
)
@click.option(
    "--val-resolutions",
    callback=_int_list("resolutions like 320,640"),
    default=None,
    help="Per-split validation MMA at these resolutions each epoch (synthetic data; "
    "best.pt by its area) [default: none].",
)
@click.option(
    "--train-backbone/--freeze-backbone",
    default=None,
    help="Train the ResNet too, or only the FPN layers [default: frozen].",
)
@click.option(
    "--backbone-weights",
    type=click.Path(path_type=Path),
    default=None,
    help="ImageNet ResNet state dict in torchvision's key layout (layer4/fc ignored).",
)
@click.option(
    "--init-checkpoint",
    default=None,
    help="Start from this checkpoint's weights (same backbone, no learned consensus).",
)
@click.option(
    "--heads-only/--no-heads-only",
    default=None,
    help="Train only the fine and coarse 3x3 heads, everything else frozen [default: off].",
)
@click.option(
    "--fine-only/--no-fine-only",
    default=None,
    help="Train only the layers that the fine features alone read (the laterals of layer2 "
    "and layer1, the fine head) [default: off].",
)
@click.option(
    "--fine-contrast",
    type=float,
    default=None,
    help="Weight of a contrastive term on the fine features (softmax of cosines / 0.05 "
    "against the target); not the official loss [default: 0, off].",
)
@click.option(
    "--contrast-temperature",
    type=float,
    default=None,
    help="Temperature of that term's softmax [default: 0.05].",
)
@click.option(
    "--coarse-contrast",
    type=float,
    default=None,
    help="Weight of a cross-entropy term on the queries' coarse maps against the target; "
    "not the official loss [default: 0, off].",
)
@click.option(
    "--freeze-batchnorm/--no-freeze-batchnorm",
    default=None,
    help="BatchNorm layers keep their running statistics while the layers around them "
    "train [default: off].",
)
@click.option("--seed", type=int, default=None, help="Random seed [default: 1].")
@click.option("--threads", type=int, default=None, help="torch CPU threads [default: torch's].")
@click.option("--device", default="cpu", show_default=True, help="cpu, cuda, cuda:N or auto.")
@one_line_errors
def command(
    out, resume, dataset, pairs, images, val_pairs_file, config_file, threads, device, **flags
):
    """Train XRCNet with the strong (ground-truth correspondence) loss."""
    import torch

    from xres.console import note, progress
    from xres.devices import parse_device
    from xres.errors import XresError
    from xres.train.loop import TrainConfig, config_from_file, resume_config, train

    if threads:
        torch.set_num_threads(threads)
    dev = parse_device(device)
    command_line = (
        "xres train " + " ".join(shlex.quote(a) for a in sys.argv[2:])
        if len(sys.argv) > 1 and sys.argv[1] == "train"
        else "xres train (from Python)"
    )
    if resume is not None:
        given = [k for k, v in flags.items() if v is not None and k != "epochs"]
        if out is not None or pairs or images or config_file or dataset or given:
            extra = (
                ", ".join(_OPTION.get(k, "--" + k.replace("_", "-")) for k in given)
                or "--out/--pairs"
            )
            raise XresError(
                f"--resume continues a run with its own settings; drop {extra} "
                f"(only --epochs may change)"
            )
        cfg, _ = resume_config(resume, flags.get("epochs"))
        state = train(
            cfg, resume, resume=True, command=command_line, device=dev, progress=progress, log=note
        )
        note(f"finished epoch {state.epoch}; {_best_note(state, resume)}")
        return
    if out is None:
        raise XresError("missing --out DIR (the run folder), or --resume DIR")
    if out.exists() and not out.is_dir():
        raise XresError(f"--out {out} is a file; expected a new or empty folder")
    if out.is_dir() and any(out.iterdir()):
        raise XresError(f"--out {out} is not empty; choose a new folder or --resume {out}")
    settings = config_from_file(config_file) if config_file else {}
    if pairs is not None or images is not None:
        if dataset == "synthetic":
            raise XresError("--dataset synthetic and --pairs/--images exclude each other")
        if pairs is None or images is None:
            raise XresError("a pairs file needs both --pairs FILE and --images DIR")
        settings.update(
            dataset="megadepth",
            pairs=str(pairs),
            images=str(images),
            val_pairs_file=str(val_pairs_file) if val_pairs_file else None,
        )
    for key, value in flags.items():
        if value is not None:
            settings[key] = str(value) if isinstance(value, Path) else value
    cfg = TrainConfig.from_dict(settings).validate()
    state = train(cfg, out, command=command_line, device=dev, progress=progress, log=note)
    note(f"finished epoch {state.epoch}; {_best_note(state, out)}")
