"""``xres report [RUN]``: reprint a sweep's table (and optimal X) from its store; without RUN
the most recently changed run under ``--runs-dir`` (:func:`xres.runs.latest_run`)."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import click

from xres.cli._errors import one_line_errors
from xres.cli._options import results_options
from xres.runs import DEFAULT_RUNS_DIR

if TYPE_CHECKING:
    from xres.store import RunStore

# xres.report.FORMATS (not imported here: numpy would load for --help)
FORMATS = ("table", "csv", "json", "markdown", "latex")


@click.command("report")
@click.argument("run", required=False, type=click.Path(path_type=Path))
@click.option(
    "--runs-dir",
    type=click.Path(path_type=Path),
    default=DEFAULT_RUNS_DIR,
    show_default=True,
    help="Without RUN: the most recent run in this folder.",
)
@click.option(
    "--json",
    "json_path",
    type=click.Path(path_type=Path),
    default=None,
    help="Write the summary as JSON to this file ('-' for stdout, no table).",
)
@click.option(
    "--format",
    "fmt",
    type=click.Choice(FORMATS),
    default="table",
    show_default=True,
    help="stdout: table (rich), csv (one line per resolution and split), json "
    "(the summary), markdown or latex (areas with their 95% intervals and "
    "MMA, a table a paper pastes).",
)
@results_options(
    common_pairs_help=(
        "Areas over the pairs that are ok at every resolution (says how many), so "
        "resolutions with failures compare on equal terms."
    ),
    bootstrap_help=(
        "Paired bootstrap resamples of the pairs for the 95% intervals, X's "
        "distribution and the cheapest resolution as good as X (0: none)."
    ),
)
@one_line_errors
def command(
    run: Path | None,
    runs_dir: Path,
    json_path: Path | None,
    fmt: str,
    common_pairs: bool,
    bootstrap: int,
    bootstrap_seed: int,
) -> None:
    """Print the results of RUN (a run folder or its results.sqlite; default: the most
    recent run under --runs-dir, named on stderr).

    X and the best per split come only from complete resolutions (every selected pair ok);
    with --common-pairs from the pairs every resolution has ok.
    """
    from xres.cli.runs import most_recent
    from xres.errors import XresError
    from xres.eval.bootstrap import check_resamples
    from xres.report import print_table, render, run_summary, write_json
    from xres.store import RunStore

    bootstrap = check_resamples(bootstrap)
    if run is None:
        run = most_recent(runs_dir)
    with RunStore.open(run, readonly=True) as store:
        if store.manifest.get("dataset") == "inloc":
            if fmt not in ("table", "json"):
                raise XresError(
                    f"--format {fmt} is for HPatches runs; {store.folder} is an "
                    f"InLoc run (use --format table or json)"
                )
            _report_inloc(store, "-" if fmt == "json" else json_path)
            return
        summary = run_summary(store, common_pairs, bootstrap, bootstrap_seed)
    if fmt != "table":
        print(render(summary, fmt), end="")
    elif str(json_path) != "-":
        print_table(summary)
    if json_path is not None:
        write_json(summary, json_path)


def _report_inloc(store: RunStore, json_path: Path | str | None) -> None:
    """InLoc runs: rows per resolution (and scores when the run has a ground truth)."""
    from types import SimpleNamespace

    from xres.console import out
    from xres.eval import inloc_sweep as module
    from xres.report import print_inloc_result, write_json

    rows = {r: module.read_rows(store, r) for r in module.stored_resolutions(store)}
    gt = store.manifest.get("options", {}).get("gt")
    scores = module.score_store(store, gt) if gt and Path(gt).is_file() else None
    result = SimpleNamespace(
        rows=rows, scores=scores, note=None if scores else "no ground truth stored: not scored"
    )
    if str(json_path) != "-":
        print_inloc_result(result, out)
    if json_path is not None:
        write_json(
            {
                "run": str(store.folder),
                "manifest": store.manifest,
                "resolutions": [
                    {
                        "resolution": r,
                        "queries": len(v),
                        "ok": sum(x.status == "ok" for x in v),
                        "percent": (
                            {k: [float(p) for p in pv] for k, pv in scores[r].percent.items()}
                            if scores and r in scores
                            else None
                        ),
                        "thresholds_m": list(scores[r].thresholds)
                        if scores and r in scores
                        else None,
                    }
                    for r, v in sorted(rows.items())
                ],
            },
            json_path,
        )
