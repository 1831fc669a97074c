"""``xres match A B --checkpoint CKPT --resolution R``: match two images, write npz."""

from __future__ import annotations

from pathlib import Path

import click

from xres.cli._errors import one_line_errors
from xres.cli._options import memory_budget_option


@click.command("match")
@click.argument("image_a", type=click.Path(path_type=Path))
@click.argument("image_b", type=click.Path(path_type=Path))
@click.option(
    "--checkpoint",
    "-c",
    type=click.Path(path_type=Path),
    default=None,
    help="Official .pth/.pth.tar or xres checkpoint [default: the shipped demo model].",
)
@click.option(
    "--config",
    type=click.Path(path_type=Path),
    default=None,
    help="Official-layout JSON config overriding the one the checkpoint names.",
)
@click.option(
    "--resolution",
    "-r",
    type=int,
    default=1600,
    show_default=True,
    help="Longer side of the resized images, px (floored to a multiple of 16).",
)
@click.option(
    "--top",
    type=click.IntRange(min=1),
    default=2000,
    show_default=True,
    help="Keep the N best mutual matches.",
)
@click.option(
    "--selection",
    type=click.Choice(["partial", "full"]),
    default="partial",
    show_default=True,
    help="Queries: top-50% coarse cells (partial) or all cells.",
)
@click.option("--device", default="cpu", show_default=True, help="cpu, cuda, cuda:N or auto.")
@click.option(
    "--devices",
    default=None,
    help="Split the stages over devices, e.g. cuda:0,cuda:1 (automatic plan).",
)
@memory_budget_option("GB of 4D correlation the coarse stage may hold [default: 40% of free].")
@click.option(
    "--reference", is_flag=True, help="Use the straightforward dense path (slow; the same matches)."
)
@click.option(
    "--out",
    "-o",
    type=click.Path(path_type=Path),
    default=Path("matches.npz"),
    show_default=True,
    help="npz with keypoints_A, keypoints_B, scores (native px).",
)
@click.option(
    "--plot",
    type=click.Path(path_type=Path),
    default=None,
    help="Also draw the matches into this image file (PNG/PDF).",
)
@one_line_errors
def command(
    image_a,
    image_b,
    checkpoint,
    config,
    resolution,
    top,
    selection,
    device,
    devices,
    memory_budget,
    reference,
    out,
    plot,
):
    """Match IMAGE_A with IMAGE_B and write the matches in native pixels."""
    import time

    from xres.console import note
    from xres.console import out as stdout
    from xres.data.images import read_image
    from xres.devices import parse_device
    from xres.errors import XresError
    from xres.eval.sweep import is_oom
    from xres.methods.xrcnet import XRCNetMethod
    from xres.model.resize import resized_shape

    dev = parse_device(device)
    check_output_path(out, "--out")
    if plot is not None:
        check_output_path(plot, "--plot")
        check_plot_format(plot)
    img_a, img_b = read_image(image_a), read_image(image_b)
    for img in (img_a, img_b):  # a too-small resolution fails here, before the model loads
        resized_shape(img.shape[0], img.shape[1], resolution)
    checkpoint = checkpoint or _default_checkpoint()
    from xres.devices import memory_budget_bytes

    budget = memory_budget_bytes(memory_budget)
    method = XRCNetMethod(
        checkpoint,
        dev,
        config,
        selection,
        devices=devices,
        memory_budget=budget,
        path="dense" if reference else "fast",
    )
    start = time.perf_counter()
    try:
        matches = method.match(img_a, img_b, resolution, top)
    except Exception as exc:
        if not is_oom(exc):
            raise
        raise XresError(
            f"out of memory matching at {resolution} px; try a smaller "
            f"--resolution or --memory-budget"
        ) from None
    seconds = time.perf_counter() - start
    out.parent.mkdir(parents=True, exist_ok=True)
    matches.save_npz(out)
    stdout.print(f"{len(matches)} matches at {resolution} px in {seconds:.1f} s -> {out}")
    if method.last_placement is not None:
        note(f"stages: {method.last_placement.describe()}")
    if plot is not None:
        from xres.plot.matches import draw_matches

        draw_matches(
            img_a,
            img_b,
            matches.keypoints_A,
            matches.keypoints_B,
            plot,
            title=f"{image_a.name} - {image_b.name}: {len(matches)} matches at {resolution} px",
        )
        note(f"plot -> {plot}")


def check_output_path(path: Path, option: str) -> None:
    """Refuse, before any work, an output whose folder cannot exist (a file on the way) or
    that is a folder."""
    from xres.errors import XresError

    if path.is_dir():
        raise XresError(f"{option} {path} is a folder; give a file name")
    for parent in path.parents:
        if parent.exists():
            if not parent.is_dir():
                raise XresError(
                    f"{option} {path}: {parent} is a file, not a folder; choose another path"
                )
            break


def check_plot_format(path: Path) -> None:
    """The figure's format comes from its suffix: one matplotlib can write."""
    from xres.errors import XresError
    from xres.plot.style import FORMATS

    suffix = path.suffix.lower().lstrip(".")
    if suffix not in FORMATS:
        raise XresError(
            f"--plot {path}: unknown figure format {suffix or '(none)'!r}; end "
            f"the name with one of {', '.join('.' + f for f in FORMATS)}"
        )


def _default_checkpoint() -> Path:
    from xres.assets import demo_checkpoint

    return demo_checkpoint()
