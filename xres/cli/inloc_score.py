"""``xres inloc-score``: score InLoc result files (official ImgList .mat) against a ground
truth, as in the published tables."""

from __future__ import annotations

import click

from xres.cli._errors import one_line_errors


@click.command("inloc-score")
@click.argument("files", nargs=-1, required=True, type=click.Path(dir_okay=False, path_type=str))
@click.option(
    "--gt",
    "gt",
    required=True,
    type=click.Path(dir_okay=False, path_type=str),
    help="Ground truth .mat with DUC1_RefList / DUC2_RefList (not shipped).",
)
@click.option(
    "--max-angle",
    default=10.0,
    show_default=True,
    type=click.FloatRange(min=0),
    help="Orientation error (degrees) above which a query counts as failed.",
)
@click.option(
    "--json",
    "as_json",
    is_flag=True,
    default=False,
    help="Print the scores as JSON instead of a table.",
)
@one_line_errors
def command(files: tuple[str, ...], gt: str, max_angle: float, as_json: bool) -> None:
    """Percentage of queries localised within 0.25 / 0.5 / 1 m (and --max-angle) per floor.

    FILES are ImgList .mat files (xres's own or the published ones); the best value of each
    column is marked with '*' when several files are given.
    """
    import json
    from pathlib import Path

    from xres.console import out
    from xres.data.inloc import read_ground_truth
    from xres.eval.inloc_score import THRESHOLDS_M, score_file

    gt_map = read_ground_truth(gt)
    scores = {f: score_file(f, gt_map, THRESHOLDS_M, max_angle) for f in files}
    if as_json:
        click.echo(json.dumps({f: s.to_dict() for f, s in scores.items()}, indent=1))
        return
    from rich.table import Table

    first = next(iter(scores.values()))
    table = Table(title=f"InLoc: % of queries localised within (m, {max_angle:g} deg)")
    table.add_column("result", overflow="fold")
    table.add_column("floor (queries)", no_wrap=True)
    for t in first.thresholds:
        table.add_column(f"{t:g} m", justify="right", no_wrap=True)
    best = {
        (fl, i): max(s.percent[fl][i] for s in scores.values())
        for fl in first.floors
        for i in range(len(first.thresholds))
    }
    for f, s in scores.items():
        for k, fl in enumerate(s.floors):
            cells = [
                f"{v:.1f}" + ("*" if len(scores) > 1 and v == best[(fl, i)] else "")
                for i, v in enumerate(s.percent[fl])
            ]
            table.add_row(
                Path(f).stem if k == 0 else "",
                f"{fl} ({s.counts[fl]})",
                *cells,
                end_section=k == len(s.floors) - 1,
            )
    out.print(table)
