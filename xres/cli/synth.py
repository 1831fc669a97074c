"""``xres synth OUT``: write a synthetic HPatches-layout set (or an InLoc-like scene)."""

from __future__ import annotations

from pathlib import Path

import click

from xres.cli._errors import one_line_errors


@click.command("synth")
@click.argument("out", type=click.Path(path_type=Path))
@click.option(
    "--kind",
    type=click.Choice(["hpatches", "inloc"]),
    default="hpatches",
    show_default=True,
    help="hpatches: i_/v_ sequences; inloc: an InLoc-like scene (with scan point "
    "clouds, so DensePV runs on it).",
)
@click.option(
    "--sequences",
    type=click.IntRange(min=1),
    default=8,
    show_default=True,
    help="Number of sequences (hpatches kind; i and v alternate).",
)
@click.option("--seed", type=int, default=0, show_default=True, help="Random seed.")
@click.option(
    "--size",
    type=click.IntRange(min=64),
    default=640,
    show_default=True,
    help="Longer side of the images, px (hpatches kind).",
)
@click.option(
    "--images",
    type=click.Choice(["eval", "train"]),
    default="eval",
    show_default=True,
    help="Which photographs: eval or the disjoint training ones (hpatches kind).",
)
@one_line_errors
def command(out, kind, sequences, seed, size, images):
    """Write a synthetic dataset into OUT (made from photographs shipped with scikit-image)."""
    from xres import console

    if kind == "inloc":
        try:
            from xres.data.inloc_synth import make_inloc_scene
        except ImportError as exc:
            if getattr(exc, "name", "") != "xres.data.inloc_synth":
                raise
            from xres.errors import XresError

            raise XresError(
                "--kind inloc is not available in this installation "
                "(xres.data.inloc_synth is missing); use --kind hpatches"
            ) from None
        scene = make_inloc_scene(out, seed=seed)
        root = getattr(scene, "root", out)
        console.out.print(f"InLoc-like scene -> {root}")
        if hasattr(scene, "shortlist"):
            console.out.print(
                f"sweep it: xres sweep --dataset inloc --root {root} "
                f"--shortlist {scene.shortlist} --gt {scene.gt}"
            )
        return
    from xres.data.synthetic import EVAL_IMAGES, TRAIN_IMAGES, make_synthetic

    photos = EVAL_IMAGES if images == "eval" else TRAIN_IMAGES
    with console.progress(sequences, "synth") as advance:
        make_synthetic(
            out, sequences=sequences, seed=seed, size=size, images=photos, progress=advance
        )
    console.out.print(
        f"{sequences} sequences ({(sequences + 1) // 2} i_, {sequences // 2} v_), "
        f"{size} px, seed {seed} -> {out}"
    )
