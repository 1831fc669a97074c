"""``xres export RUN --format official-txt|d2net-npy|hloc-h5 --out DIR``: a sweep's MMA curves
in the formats of the official XRCNet script and of the D2-Net benchmark (one file per
resolution), so existing plotting scripts, and ``xres plot --baseline``, read them unchanged;
or its saved matches as one hloc-style ``<prefix>_matches.h5`` (:mod:`xres.eval.hloc_export`)."""

from __future__ import annotations

from pathlib import Path

import click

from xres.cli._errors import one_line_errors


@click.command("export")
@click.argument("run", type=click.Path(path_type=Path))
@click.option(
    "--format",
    "fmt",
    type=click.Choice(["official-txt", "d2net-npy", "hloc-h5"]),
    required=True,
    help="official-txt: lines MMA_i / MMA_v / MMA (1..10 px), as the official "
    "XRCNet script; d2net-npy: the D2-Net benchmark cache (a pickle, as the "
    "official caches); hloc-h5: the matches of a run swept with "
    "--save-matches, one <prefix>_matches.h5 (a group per resolution, "
    "pair -> keypoints0, keypoints1, scores; needs xres[h5]).",
)
@click.option(
    "--out",
    "out_dir",
    type=click.Path(path_type=Path),
    required=True,
    help="Folder for the files <prefix>_<resolution>_<top>.txt|.npy (made if "
    "missing; files of the same name are replaced).",
)
@click.option("--prefix", default=None, help="File name prefix [default: the run's folder name].")
@click.option(
    "--resolutions",
    default=None,
    help="Comma-separated resolutions to export [default: every resolution].",
)
@one_line_errors
def command(run, fmt, out_dir, prefix, resolutions):
    """Write the MMA curves of RUN, one file per resolution."""
    from xres import console
    from xres.errors import XresError
    from xres.eval.export import export_rows
    from xres.plot.data import parse_ints
    from xres.report import run_protocol
    from xres.store import RunStore

    wanted = parse_ints(resolutions) if resolutions else None
    with RunStore.open(run) as store:
        manifest = store.manifest
        if manifest.get("dataset") == "inloc":
            raise XresError(
                f"run {store.folder} is an InLoc run; its ImgList .mat and "
                f"benchmark .txt files are in {store.folder / 'inloc'}"
            )
        rows = store.rows()
        name = store.folder.name
    if not rows:
        raise XresError(
            f"run {name} has no rows to export; run or resume it with 'xres sweep --resume {run}'"
        )
    try:
        if fmt == "hloc-h5":
            from xres.eval.hloc_export import write_hloc_h5

            path, notes = write_hloc_h5(
                store.folder, rows, Path(out_dir) / f"{prefix or name}_matches.h5", manifest, wanted
            )
            paths = [path]
        else:
            paths, notes = export_rows(
                rows,
                fmt,
                out_dir,
                prefix or name,
                int(manifest.get("top", 0)),
                run_protocol(manifest),
                wanted,
            )
    except ValueError as exc:
        raise XresError(str(exc)) from None
    for message in notes:
        console.note(f"note: {message}")
    for path in paths:
        console.out.print(str(path), markup=False, soft_wrap=True)
