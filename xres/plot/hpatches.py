"""HPatches figures of one or more runs: MMA curves, area per resolution (with the 95%
bootstrap intervals as error bars), how often each resolution is X over the bootstrap
resamples, against published methods, cost per resolution.

Each function takes :class:`xres.plot.data.RunData` (rows and summaries read from the store)
and returns a :class:`xres.plot.style.Plotted`: the figure and the table of the numbers it
shows (``--csv``). Curves of a resolution have the resolution's colour; several runs differ by
line style and are labelled by run name. Artists the tests look for carry a ``gid``:
``mma:<run>:<res>:<split>``, ``bar:<run>:<res>:<split>``, ``best:<run>:<split>``,
``run:<run>:<res>:<split>``, ``baseline:<label>:<split>``, ``cost:<run>:<what>``,
``ci:<run>:<res>:<split>`` (error bar), ``incomplete:<run>:<res>:<split>`` (label of an
incomplete resolution), ``pbest:<run>:<res>``, ``cheapest:<run>``.

An incomplete resolution (not every selected pair ok; never X or a best) is drawn faded and
labelled ``incomplete``, with its counts.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from xres.eval.metrics import AREA_THRESHOLDS, SPLITS, THRESHOLDS, area
from xres.plot.data import Baseline, RunData
from xres.plot.style import (
    SPLIT_TITLES,
    Palette,
    Plotted,
    Table,
    pyplot,
    run_style,
    title_line,
)

MIB = 2**20


def _title(runs: Sequence[RunData], what: str) -> str:
    line = title_line(
        [r.dataset for r in runs], [r.checkpoint for r in runs], [r.n_pairs for r in runs]
    )
    common = [
        f"{r.name}: {r.common_pairs['n']}" if len(runs) > 1 else str(r.common_pairs["n"])
        for r in runs
        if r.common_pairs is not None
    ]
    if common:
        line += f" | areas over the common pairs ({', '.join(common)})"
    protocols = " vs ".join(dict.fromkeys(r.protocol for r in runs))
    return f"{what}\n{line} | protocol {protocols}"


def _resolution_mark(run: RunData, s: dict) -> str:
    if run.optimal.get("overall") == s["resolution"]:
        return " (X)"
    return "" if s.get("complete", True) else " (incomplete)"


def _run_label(run: RunData, runs: Sequence[RunData], text: str) -> str:
    return f"{run.name}: {text}" if len(runs) > 1 else text


def _with_areas(name: str, curves: dict, upto: int) -> str:
    values = " / ".join(f"{area(np.asarray(curves[k], dtype=float), upto):.3f}" for k in SPLITS)
    return f"{name}  {values}"


def mma_figure(runs: Sequence[RunData], palette: Palette | None = None) -> Plotted:
    """Three panels (illumination, viewpoint, overall): MMA vs threshold 1..10 px, one curve
    per resolution (and run)."""
    plt = pyplot()
    palette = palette or Palette([r for run in runs for r in run.resolutions])
    fig, axes = plt.subplots(1, 3, figsize=(13, 4.3), sharey=True)
    table = Table(["run", "resolution", "split", "threshold_px", "mma"])
    for k, run in enumerate(runs):
        for s in run.summary:
            if not s["n_ok"]:
                continue
            res = s["resolution"]
            mark = _resolution_mark(run, s)
            for ax, split in zip(axes, SPLITS):
                y = np.asarray(s["mma"][split], dtype=float)
                ax.plot(
                    THRESHOLDS,
                    y,
                    run_style(k),
                    color=palette.resolution(res),
                    lw=1.8,
                    marker="o",
                    ms=3,
                    label=_run_label(run, runs, f"{res} px{mark}"),
                    gid=f"mma:{run.name}:{res}:{split}",
                )
                for t, v in zip(THRESHOLDS, y):
                    table.add(run.name, res, split, int(t), float(v))
    for ax, split in zip(axes, SPLITS):
        ax.set_title(SPLIT_TITLES[split])
        ax.set_xlabel("threshold (px)")
        ax.set_xlim(1, 10)
        ax.set_xticks(THRESHOLDS)
        ax.set_ylim(0, 1)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("MMA")
    axes[-1].legend(title="resolution", fontsize=8, loc="lower right")
    fig.suptitle(_title(runs, "Mean matching accuracy per test resolution"), fontsize=10)
    fig.tight_layout()
    return Plotted(fig, table, "mma")


def area_figure(runs: Sequence[RunData], palette: Palette | None = None) -> Plotted:
    """A bar per resolution of the area under the MMA curve (1..6 px), one panel per split,
    with the 95% paired-bootstrap interval as an error bar where the run has one; the best
    resolution of each panel is starred and labelled (the optimal X on the overall one; with
    several runs one legend entry explains the stars instead, whose labels would overlap);
    an incomplete resolution is faded and labelled."""
    plt = pyplot()
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    palette = palette or Palette([r for run in runs for r in run.resolutions])
    resolutions = sorted({s["resolution"] for run in runs for s in run.summary if s["n_ok"]})
    slot = {r: i for i, r in enumerate(resolutions)}
    width = 0.8 / len(runs)
    hatches = ("", "//", "..", "xx")
    fig, axes = plt.subplots(1, 3, figsize=(max(10, 1.1 * len(resolutions) * 3), 4.3), sharey=True)
    table = Table(["run", "resolution", "split", "area", "best", "complete", "ci_low", "ci_high"])
    top = 0.0
    for k, run in enumerate(runs):
        offset = (k - (len(runs) - 1) / 2) * width
        for ax, split in zip(axes, SPLITS):
            best = run.optimal.get(split)
            for s in run.summary:
                if not s["n_ok"]:
                    continue
                res, value = s["resolution"], float(s["area"][split])
                if not np.isfinite(value):
                    continue
                complete = s.get("complete", True)
                lo, hi = (s.get("area_ci") or {}).get(split) or (None, None)
                top = max(top, value, hi if hi is not None else 0.0)
                x = slot[res] + offset
                ax.bar(
                    x,
                    value,
                    width * 0.95,
                    color=palette.resolution(res),
                    alpha=1.0 if complete else 0.35,
                    edgecolor="black",
                    linewidth=0.5,
                    hatch=hatches[k % len(hatches)],
                    gid=f"bar:{run.name}:{res}:{split}",
                )
                if lo is not None:
                    ax.errorbar(
                        [x],
                        [value],
                        yerr=[[max(0.0, value - lo)], [max(0.0, hi - value)]],
                        fmt="none",
                        ecolor="black",
                        elinewidth=1,
                        capsize=3,
                        gid=f"ci:{run.name}:{res}:{split}",
                    )
                table.add(
                    run.name,
                    res,
                    split,
                    value,
                    res == best,
                    complete,
                    "" if lo is None else lo,
                    "" if hi is None else hi,
                )
                if not complete:
                    ax.annotate(
                        f"incomplete\n{s['n_ok']}/{s['n_expected']} ok",
                        (x, value / 2),
                        ha="center",
                        va="center",
                        fontsize=7,
                        rotation=90,
                        gid=f"incomplete:{run.name}:{res}:{split}",
                    )
                if res == best:
                    tip = max(value, hi if hi is not None else value)
                    lift = 0.08 if hi is None else 0.18  # clear of the error bar's cap
                    ax.plot(
                        [x],
                        [tip + lift],
                        marker="*",
                        ms=13,
                        color="crimson",
                        markeredgecolor="black",
                        ls="none",
                        gid=f"best:{run.name}:{split}",
                    )
                    if len(runs) == 1:  # several runs' labels would overlap: the legend says
                        text = f"X = {res}" if split == "overall" else f"best {res}"
                        ax.annotate(
                            text, (x, tip + lift + 0.17), ha="center", fontsize=8, color="crimson"
                        )
    for ax, split in zip(axes, SPLITS):
        ax.set_title(SPLIT_TITLES[split])
        ax.set_xticks(
            range(len(resolutions)),
            [str(r) for r in resolutions],
            rotation=45 if len(resolutions) > 8 else 0,
        )
        ax.set_xlabel("test resolution (px)")
        ax.set_ylim(0, top + 0.6)
        ax.grid(axis="y", alpha=0.3)
    axes[0].set_ylabel(f"area under MMA, 1..{AREA_THRESHOLDS} px (max {AREA_THRESHOLDS - 1})")
    if len(runs) > 1:
        axes[-1].legend(
            handles=[
                Patch(
                    facecolor="white",
                    edgecolor="black",
                    hatch=hatches[k % len(hatches)],
                    label=run.name,
                )
                for k, run in enumerate(runs)
            ]
            + [
                Line2D(
                    [],
                    [],
                    marker="*",
                    ms=11,
                    color="crimson",
                    markeredgecolor="black",
                    ls="none",
                    label="best resolution (Overall: X)",
                )
            ],
            fontsize=8,
            loc="upper left",
            bbox_to_anchor=(1.02, 1.0),  # beside the panel: inside, it hid the bars
        )
    what = "Area under the MMA curve per test resolution (optimal X: largest overall area"
    booted = [run.bootstrap for run in runs if run.bootstrap]
    if booted:
        what += f"; bars: 95% paired bootstrap interval, {booted[0]['resamples']} resamples"
    fig.suptitle(_title(runs, what + ")"), fontsize=10)
    fig.tight_layout()
    return Plotted(fig, table, "area")


def x_distribution_figure(runs: Sequence[RunData], palette: Palette | None = None) -> Plotted:
    """How often each resolution is X over the paired bootstrap resamples (one bar per
    bootstrapped resolution and run); the cheapest resolution as good as X is marked."""
    plt = pyplot()
    runs = [run for run in runs if run.bootstrap]
    palette = palette or Palette([r for run in runs for r in run.resolutions])
    resolutions = sorted(
        {s["resolution"] for run in runs for s in run.summary if s.get("p_best") is not None}
    )
    slot = {r: i for i, r in enumerate(resolutions)}
    width = 0.8 / max(1, len(runs))
    fig, ax = plt.subplots(figsize=(max(5.0, 0.6 * len(resolutions) + 2), 3.4))
    table = Table(["run", "resolution", "p_best", "as_good_as_x", "p_not_below"])
    for k, run in enumerate(runs):
        offset = (k - (len(runs) - 1) / 2) * width
        boot = run.bootstrap
        for s in run.summary:
            if s.get("p_best") is None:
                continue
            res = s["resolution"]
            x = slot[res] + offset
            ax.bar(
                x,
                s["p_best"],
                width * 0.95,
                color=palette.resolution(res),
                edgecolor="black",
                linewidth=0.5,
                gid=f"pbest:{run.name}:{res}",
            )
            ax.annotate(
                f"{s['p_best']:.3f}", (x, s["p_best"] + 0.01), ha="center", va="bottom", fontsize=7
            )
            table.add(run.name, res, s["p_best"], s["vs_x"]["as_good"], s["vs_x"]["p_not_below"])
            if res == boot["cheapest_as_good"]:
                ax.plot(
                    [x],
                    [s["p_best"] + 0.12],
                    marker="v",
                    ms=9,
                    color="tab:green",
                    markeredgecolor="black",
                    ls="none",
                    gid=f"cheapest:{run.name}",
                )
    ax.set_xticks(
        range(len(resolutions)),
        [str(r) for r in resolutions],
        rotation=45 if len(resolutions) > 8 else 0,
    )
    ax.set_xlabel("test resolution (px)")
    ax.set_ylabel("share of resamples where it is X")
    ax.set_ylim(0, 1.22)
    ax.grid(axis="y", alpha=0.3)
    first = runs[0].bootstrap
    fig.suptitle(
        _title(
            runs,
            f"X over {first['resamples']} paired bootstrap resamples "
            f"(seed {first['seed']})\ngreen: the cheapest resolution as "
            f"good as X",
        ),
        fontsize=9,
    )
    fig.tight_layout()
    return Plotted(fig, table, "xdist")


def baseline_figure(
    runs: Sequence[RunData],
    chosen: dict[str, Sequence[int]],
    baselines: Sequence[Baseline],
    palette: Palette | None = None,
    upto: int = AREA_THRESHOLDS,
) -> Plotted:
    """The official comparison figure: MMA at thresholds 1..``upto`` px of the chosen
    resolutions of each run (``chosen[run.name]``) against published curves; legend with
    each curve's area (trapezoid over 1..``upto``)."""
    plt = pyplot()
    palette = palette or Palette(
        [r for run in runs for r in run.resolutions], [b.label for b in baselines]
    )
    fig, axes = plt.subplots(1, 3, figsize=(16, 4.8), sharey=True)
    t = THRESHOLDS[:upto]
    table = Table(["curve", "source", "split", "threshold_px", "mma"])
    for b in baselines:
        for ax, split in zip(axes, SPLITS):
            y = np.asarray(b.data[split], dtype=float)[:upto]
            ax.plot(
                t,
                y,
                "-",
                color=palette.method(b.label),
                lw=1.5,
                marker=".",
                label=_with_areas(b.label, b.data, upto),
                gid=f"baseline:{b.label}:{split}",
            )
            for ti, v in zip(t, y):
                table.add(b.label, str(b.path), split, int(ti), float(v))
    for k, run in enumerate(runs):
        for res in chosen.get(run.name, ()):
            s = run.at(res)
            for ax, split in zip(axes, SPLITS):
                y = np.asarray(s["mma"][split], dtype=float)[:upto]
                name = f"{run.name} {res} px" if len(runs) > 1 else f"{run.checkpoint} {res} px"
                ax.plot(
                    t,
                    y,
                    run_style(k),
                    color=palette.resolution(res),
                    lw=2.4,
                    marker="o",
                    ms=4,
                    label=_with_areas(name, s["mma"], upto),
                    gid=f"run:{run.name}:{res}:{split}",
                )
                for ti, v in zip(t, y):
                    table.add(name, str(run.folder), split, int(ti), float(v))
    for ax, split in zip(axes, SPLITS):
        ax.set_title(SPLIT_TITLES[split])
        ax.set_xlabel("threshold (px)")
        ax.set_xlim(1, upto)
        ax.set_xticks(t)
        ax.set_ylim(0, 1)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("MMA")
    fig.legend(
        *axes[-1].get_legend_handles_labels(),
        loc="center right",
        fontsize=7,
        title=f"area 1..{upto} px: illum / view / all",
        title_fontsize=7,
    )
    fig.suptitle(
        _title(runs, "Against published methods (top matches per pair as stored)"), fontsize=10
    )
    fig.tight_layout(rect=(0, 0, 0.72, 1))
    return Plotted(fig, table, "baselines")


def cost_figure(runs: Sequence[RunData], palette: Palette | None = None) -> Plotted:
    """Seconds per pair and peak memory against resolution, one line per run; markers in
    the resolution's colour. Resolutions without a measurement are left out."""
    plt = pyplot()
    palette = palette or Palette(
        [r for run in runs for r in run.resolutions], [run.name for run in runs]
    )
    fig, (ax_t, ax_m) = plt.subplots(1, 2, figsize=(11, 4.3))
    table = Table(["run", "resolution", "seconds_per_pair", "peak_mem_bytes", "n_ok"])
    notes = []
    for k, run in enumerate(runs):
        done = [s for s in run.summary if s["n_ok"]]
        res = np.array([s["resolution"] for s in done], dtype=float)
        secs = np.array([s["seconds_per_pair"] for s in done], dtype=float)
        mem = np.array(
            [np.nan if s["peak_mem_bytes"] is None else s["peak_mem_bytes"] / MIB for s in done],
            dtype=float,
        )
        colours = [palette.resolution(int(r)) for r in res]
        for ax, y, what in ((ax_t, secs, "seconds"), (ax_m, mem, "memory")):
            keep = np.isfinite(y)
            ax.plot(
                res[keep],
                y[keep],
                run_style(k),
                color=palette.method(run.name),
                lw=1.5,
                label=run.name,
                gid=f"cost:{run.name}:{what}",
            )
            ax.scatter(
                res[keep],
                y[keep],
                c=[c for c, m in zip(colours, keep) if m],
                s=40,
                zorder=3,
                edgecolors="black",
                linewidths=0.5,
            )
        for s in done:
            table.add(
                run.name, s["resolution"], s["seconds_per_pair"], s["peak_mem_bytes"], s["n_ok"]
            )
        device = run.manifest.get("device", "?")
        notes.append(f"{run.name}: {device}, memory = {run.manifest.get('peak_memory', '?')}")
    ax_t.set_ylabel("seconds per pair (match only)")
    ax_m.set_ylabel("peak memory per pair (MiB)")
    for ax in (ax_t, ax_m):
        ax.set_xlabel("test resolution (px)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle(_title(runs, "Cost per test resolution"), fontsize=10)
    fig.text(0.01, 0.01, "\n".join(notes), fontsize=6, va="bottom", wrap=True)
    fig.tight_layout(rect=(0, 0.04 * len(notes), 1, 1))
    return Plotted(fig, table, "cost")
