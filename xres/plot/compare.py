"""The figure of ``xres compare``: one panel per tau+, N(tau-; tau+) against tau- both ways.

Takes a :class:`xres.eval.compare.Comparison`. ``gid`` of the bars (each Rectangle):
``criterion:<tau+>:AB`` (A over B, A's colour) and ``criterion:<tau+>:BA``.
"""

from __future__ import annotations

import numpy as np

from xres.eval.compare import Comparison
from xres.plot.style import Palette, Plotted, Table, pyplot


def comparison_figure(
    comp: Comparison, heading: str = "", palette: Palette | None = None
) -> Plotted:
    plt = pyplot()
    palette = palette or Palette(labels=[comp.label_A, comp.label_B])
    n = len(comp.tau_plus)
    fig, axes = plt.subplots(1, n, figsize=(4.4 * n, 4.0), sharey=True)
    axes = np.atleast_1d(axes)
    table = Table(
        [
            "tau_plus",
            "tau_minus",
            f"N({comp.label_A} over {comp.label_B})",
            f"N({comp.label_B} over {comp.label_A})",
        ]
    )
    from matplotlib.ticker import MaxNLocator

    width = 0.04
    for ax, tau in zip(axes, comp.tau_plus):
        x = comp.tau_minus[tau]
        for key, values, better, worse, shift in (
            ("AB", comp.a_over_b[tau], comp.label_A, comp.label_B, -width / 2),
            ("BA", comp.b_over_a[tau], comp.label_B, comp.label_A, width / 2),
        ):
            ax.bar(
                x + shift,
                values,
                width,
                color=palette.method(better),
                edgecolor="black",
                linewidth=0.4,
                label=f"{better} > tau+ while {worse} < tau-",
                gid=f"criterion:{tau:g}:{key}",
            )
        for m, ab, ba in zip(x, comp.a_over_b[tau], comp.b_over_a[tau]):
            table.add(tau, float(m), int(ab), int(ba))
        ax.set_title(f"tau+ = {tau:g}")
        ax.set_xlabel("tau- (ratio of correct matches, <= 3 px)")
        ax.set_xticks(x)
        ax.tick_params(axis="x", labelsize=7)
        ax.yaxis.set_major_locator(MaxNLocator(integer=True))
        ax.grid(axis="y", alpha=0.3)
    axes[0].set_ylabel(f"number of pairs (of {len(comp.pairs)})")
    fig.legend(*axes[0].get_legend_handles_labels(), loc="lower center", ncol=2, fontsize=8)
    fig.suptitle(
        (heading + "\n" if heading else "") + "N(tau-; tau+): pairs where one is above "
        "tau+ while the other is below tau-",
        fontsize=10,
    )
    fig.tight_layout(rect=(0, 0.08, 1, 1))
    return Plotted(fig, table, "compare")
