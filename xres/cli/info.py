"""``xres info CKPT``: what a checkpoint holds."""

from __future__ import annotations

from pathlib import Path

import click

from xres.cli._errors import one_line_errors


@click.command("info")
@click.argument("checkpoint", type=click.Path(path_type=Path))
@click.option(
    "--config",
    type=click.Path(path_type=Path),
    default=None,
    help="Official-layout JSON config overriding the one the checkpoint names.",
)
@one_line_errors
def command(checkpoint, config):
    """Print the backbone, consensus, parameter count and source format of CHECKPOINT."""
    from xres.console import out
    from xres.model.checkpoint import load_checkpoint

    ck = load_checkpoint(checkpoint, config)
    cfg = ck.config
    consensus = (
        f"learned 4D (kernels {list(cfg.nc_kernel_sizes)}, channels {list(cfg.nc_channels)})"
        if cfg.nc_learned
        else "identity (parameter-free mutual matching only)"
    )
    lines = [
        ("file", str(ck.path)),
        ("format", ck.source_format),
        ("backbone", cfg.backbone),
        ("consensus", consensus),
        ("strides", f"coarse 1/{cfg.im_fe_ratio}, fine 1/{cfg.fine_stride}"),
        ("parameters", f"{ck.num_parameters:,}"),
        ("sha256", ck.sha256),
    ]
    lines += [(f"meta.{k}", str(v)) for k, v in ck.meta.items() if not isinstance(v, (dict, list))]
    width = max(len(k) for k, _ in lines)
    for key, value in lines:
        out.print(f"{key:<{width}}  {value}", markup=False)
