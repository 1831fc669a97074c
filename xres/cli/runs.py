"""``xres runs``: the runs under ``--runs-dir``, most recently changed first."""

from __future__ import annotations

from pathlib import Path

import click

from xres.cli._errors import one_line_errors
from xres.runs import DEFAULT_RUNS_DIR


@click.command("runs")
@click.option(
    "--runs-dir",
    type=click.Path(path_type=Path),
    default=DEFAULT_RUNS_DIR,
    show_default=True,
    help="Folder that holds the runs (as 'xres sweep').",
)
@click.option("--json", "as_json", is_flag=True, help="One JSON list on stdout, no table.")
@one_line_errors
def command(runs_dir, as_json):
    """List the runs: name, method, checkpoint, dataset, resolutions, rows done/total, X and
    the last change. The first is what 'xres plot' and 'xres report' take without RUN."""
    import json

    from rich import box
    from rich.table import Table

    from xres import console
    from xres.runs import find_runs, format_resolutions, run_info

    infos = [run_info(folder) for folder in find_runs(runs_dir)]
    if as_json:
        print(json.dumps(infos, indent=1))
        return
    if not infos:
        console.note(f"no run under {runs_dir}; start one with 'xres sweep'")
        return
    table = Table(box=box.SIMPLE_HEAD, pad_edge=False, padding=(0, 1))
    for name, justify in (
        ("run", "left"),
        ("method", "left"),
        ("checkpoint", "left"),
        ("dataset", "left"),
        ("resolutions", "left"),
        ("rows", "right"),
        ("X", "right"),
        ("last change", "left"),
    ):
        table.add_column(name, justify=justify, no_wrap=True)
    for info in infos:
        rows = f"{info['done']}/{info['total'] if info['total'] is not None else '?'}"
        table.add_row(
            info["name"],
            str(info["method"]),
            info["checkpoint"] or "-",
            str(info["dataset"]),
            format_resolutions(info["resolutions"]),
            rows,
            "-" if info["x"] is None else str(info["x"]),
            info["last_change"],
        )
    # piped: whole lines (a file or grep reads them), not cut to an 80-column guess
    if console.out.is_terminal:
        console.out.print(table)
    else:
        from rich.console import Console

        Console(width=400, highlight=False).print(table)


def most_recent(runs_dir: Path) -> Path:
    """The most recent run under ``runs_dir`` (XresError if none), named on stderr."""
    from xres import console
    from xres.runs import latest_run

    folder = latest_run(runs_dir)
    console.err.print(
        f"run: {folder} (the most recent under {runs_dir}; 'xres runs' lists them)",
        markup=False,
        highlight=False,
        soft_wrap=True,
    )
    return folder
