"""``xres plot RUN [RUN ...]``: the figures of a sweep, straight from its store.

HPatches runs: MMA curves (``mma``), area per resolution with the optimal X and the 95%
bootstrap intervals (``area``), how often each resolution is X over the bootstrap resamples
(``xdist``), cost per resolution (``cost``), against published methods (``baselines``, with
``--baseline`` / ``--baseline-dir``), matches of chosen pairs (``matches``, with ``--pairs``,
when the sweep saved them). InLoc runs (``inloc_rows``): localised vs distance and the
accuracy bands against resolution (``inloc``), scored with ``--inloc-gt`` or the ground truth
the sweep was given, published ``.mat`` results overlaid with ``--baseline-mat``.
Several RUNs share each figure, labelled by run name. Without RUN: the most recently changed
run under ``--runs-dir`` (:func:`xres.runs.latest_run`), named on stderr.
"""

from __future__ import annotations

from pathlib import Path

import click

from xres.cli._errors import one_line_errors
from xres.cli._options import results_options
from xres.runs import DEFAULT_RUNS_DIR

FIGURES = ("mma", "area", "cost", "baselines", "matches", "inloc", "xdist")


@click.command("plot")
@click.argument("runs", nargs=-1, type=click.Path(path_type=Path))
@click.option(
    "--runs-dir",
    type=click.Path(path_type=Path),
    default=DEFAULT_RUNS_DIR,
    show_default=True,
    help="Without RUN: the most recent run in this folder.",
)
@click.option(
    "--out",
    "out_dir",
    type=click.Path(path_type=Path),
    default=None,
    help="Folder for the figures [default: figures/ in the first RUN].",
)
@click.option(
    "--format",
    "formats",
    default="png",
    show_default=True,
    help="Comma-separated file formats: png, pdf, svg.",
)
@click.option(
    "--csv", "write_csv", is_flag=True, help="Also write each figure's curves as <figure>.csv."
)
@click.option(
    "--figures",
    default=None,
    help=f"Comma-separated subset of {', '.join(FIGURES)} [default: every one the "
    f"runs and options allow].",
)
@click.option(
    "--resolutions",
    default=None,
    help="Resolutions drawn against the baselines and for --pairs, e.g. 1600,3000 "
    "[default: the optimal X and the lowest; X for --pairs].",
)
@click.option(
    "--baseline",
    "baselines",
    multiple=True,
    metavar="FILE[:LABEL]",
    help="Published HPatches result (.txt MMA_i/MMA_v/MMA or D2-Net .npy); "
    "repeatable; label defaults to the file name.",
)
@click.option(
    "--baseline-dir",
    "baseline_dirs",
    multiple=True,
    type=click.Path(path_type=Path),
    help="Every .txt / .npy file in DIR as a baseline (repeatable).",
)
@click.option(
    "--pairs",
    "pairs",
    multiple=True,
    help="Pairs whose matches to draw, e.g. v_wall/1-2,i_dome/1-4 (the run must "
    "have been swept with --save-matches).",
)
@click.option(
    "--inloc-gt",
    type=click.Path(path_type=Path),
    default=None,
    help="InLoc ground truth .mat [default: the one the sweep was given].",
)
@click.option(
    "--baseline-mat",
    "baseline_mats",
    multiple=True,
    metavar="FILE[:LABEL]",
    help="Published InLoc ImgList .mat to overlay (repeatable).",
)
@results_options(
    common_pairs_help=("Areas over the pairs that are ok at every resolution of a run."),
    bootstrap_help=(
        "Paired bootstrap resamples for the error bars and the xdist figure (0: none)."
    ),
)
@one_line_errors
def command(
    runs,
    runs_dir,
    out_dir,
    formats,
    write_csv,
    figures,
    resolutions,
    baselines,
    baseline_dirs,
    pairs,
    inloc_gt,
    baseline_mats,
    common_pairs,
    bootstrap,
    bootstrap_seed,
):
    """Figures of RUN(s) (run folders or their results.sqlite; default: the most recent run
    under --runs-dir) as PNG / PDF."""
    from xres import console
    from xres.errors import XresError
    from xres.eval.bootstrap import check_resamples
    from xres.plot import data as D
    from xres.plot.style import Palette, parse_formats, save
    from xres.store import RunStore

    fmts = parse_formats(formats)
    if not runs:
        from xres.cli.runs import most_recent

        runs = (most_recent(runs_dir),)
    bootstrap = check_resamples(bootstrap)
    wanted = None
    if figures is not None:
        wanted = [f.strip() for f in figures.split(",") if f.strip()]
        bad = [f for f in wanted if f not in FIGURES]
        if bad or not wanted:
            raise XresError(
                f"--figures {figures!r}: {', '.join(bad) or 'empty'} not in "
                f"{{{', '.join(FIGURES)}}}"
            )
    chosen_res = D.parse_ints(resolutions, "--resolutions") if resolutions else None
    pair_names = D.parse_pairs(pairs)

    # 1. read every run (HPatches rows or InLoc rows)
    hp_runs, inloc_runs = [], []
    for path in runs:
        with RunStore.open(path, readonly=True) as store:
            if not store.rows() and D.has_inloc_rows(store):
                inloc_runs.append(D.inloc_from_store(store, inloc_gt))
            else:
                hp_runs.append(D.run_from_store(store, common_pairs, bootstrap, bootstrap_seed))
    names = [r.name for r in hp_runs + inloc_runs]
    twice = sorted({n for n in names if names.count(n) > 1})
    if twice:
        raise XresError(
            f"runs share the folder name {', '.join(twice)}; figures label runs "
            f"by folder name, so rename or copy one"
        )

    def want(name: str, default: bool) -> bool:
        return default if wanted is None else name in wanted

    # 2. published results, chosen resolutions and pairs: checked before drawing anything
    base_list, skipped = D.load_baselines(baselines, baseline_dirs)
    for p in skipped:
        _note(f"note: {p} left out (baselines are .txt or .npy files)")
    if want("baselines", bool(base_list)) and not base_list:
        raise XresError("the baselines figure needs --baseline FILE or --baseline-dir DIR")
    booted = [run for run in hp_runs if run.bootstrap]
    if want("xdist", bool(booted)) and not booted:
        raise XresError(
            "the xdist figure needs the bootstrap (--bootstrap N > 0) of an "
            "HPatches run with a complete resolution (or --common-pairs)"
        )
    if want("matches", bool(pair_names)) and not pair_names:
        raise XresError("the matches figure needs --pairs, e.g. --pairs v_wall/1-2")
    if (base_list or pair_names or chosen_res) and not hp_runs:
        raise XresError(
            "--baseline, --pairs and --resolutions need an HPatches run; the runs "
            f"given are InLoc runs ({', '.join(r.name for r in inloc_runs)})"
        )
    if baseline_mats and not inloc_runs:
        raise XresError(
            "--baseline-mat needs an InLoc run (one whose store has inloc_rows); "
            f"the runs given are HPatches runs ({', '.join(names)})"
        )
    picks = {run.name: D.pick_resolutions(run, chosen_res) for run in hp_runs}
    jobs = []  # (run, resolution, pair, (keypoints_A, keypoints_B))
    if pair_names and want("matches", True):
        for run in hp_runs:
            x = run.optimal.get("overall")
            for res in chosen_res or [x]:
                for pair in pair_names:
                    jobs.append((run, res, pair, D.load_matches(run, run.row(res, pair))))
    mat_list = []
    if inloc_runs and want("inloc", True) and baseline_mats:
        mat_list = D.load_inloc_baselines(baseline_mats, inloc_runs[0].gt)

    # 3. the figures
    out_dir = out_dir or (hp_runs + inloc_runs)[0].folder / "figures"
    palette = Palette(
        [r for run in hp_runs + inloc_runs for r in run.resolutions],
        [*names, *(b.label for b in base_list), *(b.label for b in mat_list)],
    )
    written: list[Path] = []
    if hp_runs:
        from xres.plot import hpatches as F

        if want("mma", True):
            written += save(F.mma_figure(hp_runs, palette), out_dir, fmts, write_csv)
        if want("area", True):
            written += save(F.area_figure(hp_runs, palette), out_dir, fmts, write_csv)
        if booted and want("xdist", True):
            written += save(F.x_distribution_figure(booted, palette), out_dir, fmts, write_csv)
        if want("cost", True):
            written += save(F.cost_figure(hp_runs, palette), out_dir, fmts, write_csv)
        if base_list and want("baselines", True):
            written += save(
                F.baseline_figure(hp_runs, picks, base_list, palette), out_dir, fmts, write_csv
            )
    if jobs:
        from xres.plot.matches import pair_figure

        for run, res, pair, (kA, kB) in jobs:
            image_A, image_B, H = D.pair_images(run, pair)
            prefix = f"{run.name}_" if len(hp_runs) > 1 else ""
            stem = f"matches_{prefix}{res}_{pair.replace('/', '_')}"
            heading = (
                f"{pair} at {res} px | {run.name} | {run.dataset} | {run.checkpoint} | "
                f"{run.n_pairs} pairs"
            )
            written += save(
                pair_figure(image_A, image_B, kA, kB, H, heading, stem=stem),
                out_dir,
                fmts,
                write_csv,
            )
    if inloc_runs and want("inloc", True):
        from xres.plot import inloc as I

        written += save(
            I.inloc_curve_figure(inloc_runs, mat_list, palette), out_dir, fmts, write_csv
        )
        written += save(I.inloc_bands_figure(inloc_runs, palette), out_dir, fmts, write_csv)
    for path in written:
        console.out.print(str(path), markup=False, highlight=False, soft_wrap=True)
    if not written:
        _note("note: no figure asked for applies to these runs")


def _note(message: str) -> None:
    """A message on stderr, not wrapped (paths stay whole)."""
    from xres.console import err

    err.print(message, markup=False, highlight=False, soft_wrap=True)
