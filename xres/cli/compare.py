"""``xres compare RUN_A RUN_B --resolution R``: the pairwise criterion N(tau-; tau+, A, B)
(pairs where A's ratio of correct matches, <= 3 px, exceeds tau+ while B's is below tau-),
both ways, as a table and a figure, and the pairs where the runs disagree most.
RUN_A and RUN_B may be the same run at two resolutions (``--resolution-b``).
"""

from __future__ import annotations

from pathlib import Path

import click

from xres.cli._errors import one_line_errors


@click.command("compare")
@click.argument("run_a", type=click.Path(path_type=Path))
@click.argument("run_b", type=click.Path(path_type=Path))
@click.option(
    "--resolution",
    "-r",
    type=int,
    default=None,
    help="Resolution of RUN_A (and of RUN_B unless --resolution-b) [default: RUN_A's optimal X].",
)
@click.option(
    "--resolution-b", type=int, default=None, help="Resolution of RUN_B [default: --resolution]."
)
@click.option(
    "--out",
    "out_dir",
    type=click.Path(path_type=Path),
    default=None,
    help="Folder for the figure [default: figures/ in RUN_A].",
)
@click.option(
    "--format",
    "formats",
    default="png",
    show_default=True,
    help="Comma-separated file formats: png, pdf, svg.",
)
@click.option("--csv", "write_csv", is_flag=True, help="Also write the table as compare.csv.")
@click.option(
    "--top-pairs",
    type=click.IntRange(min=0),
    default=10,
    show_default=True,
    help="How many of the pairs where the runs disagree most to list.",
)
@one_line_errors
def command(run_a, run_b, resolution, resolution_b, out_dir, formats, write_csv, top_pairs):
    """Compare two runs (or resolutions) pair by pair."""
    from rich import box
    from rich.table import Table

    from xres.cli.plot import _note as note
    from xres.console import out
    from xres.eval.compare import compare_ratios, correct_ratios
    from xres.plot.compare import comparison_figure
    from xres.plot.data import load_run
    from xres.plot.style import parse_formats, save, title_line

    fmts = parse_formats(formats)
    A, B = load_run(run_a), load_run(run_b)
    res_a = resolution if resolution is not None else A.optimal["overall"]
    res_b = resolution_b if resolution_b is not None else res_a
    A.at(res_a)
    B.at(res_b)
    same = A.folder.resolve() == B.folder.resolve()
    label_a = f"{A.name} {res_a} px" if same or res_a != res_b else A.name
    label_b = f"{B.name} {res_b} px" if same or res_a != res_b else B.name
    if label_a == label_b:
        label_a, label_b = f"A: {label_a}", f"B: {label_b}"
    comp = compare_ratios(
        correct_ratios(r for r in A.rows if r.resolution == res_a),
        correct_ratios(r for r in B.rows if r.resolution == res_b),
        label_a,
        label_b,
    )
    heading = f"{label_a} vs {label_b} | " + title_line(
        [A.dataset, B.dataset], [A.checkpoint, B.checkpoint], [len(comp.pairs)]
    )

    table = Table(
        title=f"N(tau-; tau+): {label_a} over {label_b} / {label_b} over {label_a}"
        f" ({len(comp.pairs)} pairs)",
        box=box.SIMPLE_HEAD,
    )
    longest = max(comp.tau_plus, key=lambda t: len(comp.tau_minus[t]))
    table.add_column("tau+ \\ tau-", justify="right")
    for m in comp.tau_minus[longest]:
        table.add_column(f"{m:.1f}", justify="right")
    for tau in comp.tau_plus:
        cells = [f"{ab}/{ba}" for ab, ba in zip(comp.a_over_b[tau], comp.b_over_a[tau])]
        table.add_row(f"{tau:g}", *cells, *[""] * (len(comp.tau_minus[longest]) - len(cells)))
    out.print(table)
    if top_pairs:
        worst = Table(
            title="pairs where they disagree most (ratio correct <= 3 px)", box=box.SIMPLE_HEAD
        )
        for name, justify in (
            ("pair", "left"),
            (label_a, "right"),
            (label_b, "right"),
            ("difference", "right"),
        ):
            worst.add_column(name, justify=justify)
        for pair, a, b in comp.disagreements(top_pairs):
            worst.add_row(pair, f"{a:.3f}", f"{b:.3f}", f"{a - b:+.3f}")
        out.print(worst)
    for label, left in comp.left_out.items():
        if left:
            note(
                f"note: {len(left)} pair(s) finished only in {label} are left out (e.g. {left[0]})"
            )
    plotted = comparison_figure(comp, heading)
    plotted.stem = "compare_" + "_vs_".join(
        f"{run.name}_{res}" for run, res in ((A, res_a), (B, res_b))
    ).replace("/", "_")
    for path in save(plotted, out_dir or A.folder / "figures", fmts, write_csv):
        out.print(str(path), markup=False, highlight=False, soft_wrap=True)
