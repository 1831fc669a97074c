"""HPatches figures of one or more runs: MMA curves, area per resolution, against published
methods, cost per resolution.

Each function takes :class:`xres.plot.data.RunData` (rows and summaries read from the store)
and returns a :class:`xres.plot.style.Plotted`: the figure and the table of the numbers it
shows (``--csv``). Curves of a resolution have the resolution's colour; several runs differ by
line style and are labelled by run name. Artists the tests look for carry a ``gid``:
``mma:<run>:<res>:<split>``, ``bar:<run>:<res>:<split>``, ``best:<run>:<split>``,
``run:<run>:<res>:<split>``, ``baseline:<label>:<split>``, ``cost:<run>:<what>``.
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
    protocols = " vs ".join(dict.fromkeys(r.protocol for r in runs))
    return (f"{what}\n" + title_line([r.dataset for r in runs], [r.checkpoint for r in runs],
                                     [r.n_pairs for r in runs]) + f" | protocol {protocols}")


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
            mark = " (X)" if run.optimal.get("overall") == res else ""
            for ax, split in zip(axes, SPLITS):
                y = np.asarray(s["mma"][split], dtype=float)
                ax.plot(THRESHOLDS, y, run_style(k), color=palette.resolution(res), lw=1.8,
                        marker="o", ms=3, label=_run_label(run, runs, f"{res} px{mark}"),
                        gid=f"mma:{run.name}:{res}:{split}")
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
    """A bar per resolution of the area under the MMA curve (1..6 px), one panel per split;
    the best resolution of each panel is starred, the optimal X labelled on the overall one."""
    plt = pyplot()
    from matplotlib.patches import Patch

    palette = palette or Palette([r for run in runs for r in run.resolutions])
    resolutions = sorted({s["resolution"] for run in runs for s in run.summary if s["n_ok"]})
    slot = {r: i for i, r in enumerate(resolutions)}
    width = 0.8 / len(runs)
    hatches = ("", "//", "..", "xx")
    fig, axes = plt.subplots(1, 3, figsize=(max(10, 1.1 * len(resolutions) * 3), 4.3),
                             sharey=True)
    table = Table(["run", "resolution", "split", "area", "best"])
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
                top = max(top, value)
                x = slot[res] + offset
                ax.bar(x, value, width * 0.95, color=palette.resolution(res),
                       edgecolor="black", linewidth=0.5, hatch=hatches[k % len(hatches)],
                       gid=f"bar:{run.name}:{res}:{split}")
                table.add(run.name, res, split, value, res == best)
                if res == best:
                    ax.plot([x], [value + 0.08], marker="*", ms=13, color="crimson",
                            markeredgecolor="black", ls="none", gid=f"best:{run.name}:{split}")
                    text = f"X = {res}" if split == "overall" else f"best {res}"
                    ax.annotate(text, (x, value + 0.25), ha="center", fontsize=8,
                                color="crimson")
    for ax, split in zip(axes, SPLITS):
        ax.set_title(SPLIT_TITLES[split])
        ax.set_xticks(range(len(resolutions)), [str(r) for r in resolutions],
                      rotation=45 if len(resolutions) > 8 else 0)
        ax.set_xlabel("test resolution (px)")
        ax.set_ylim(0, top + 0.6)
        ax.grid(axis="y", alpha=0.3)
    axes[0].set_ylabel(f"area under MMA, 1..{AREA_THRESHOLDS} px (max {AREA_THRESHOLDS - 1})")
    if len(runs) > 1:
        axes[-1].legend(handles=[Patch(facecolor="white", edgecolor="black",
                                       hatch=hatches[k % len(hatches)], label=run.name)
                                 for k, run in enumerate(runs)], fontsize=8, loc="lower right")
    fig.suptitle(_title(runs, "Area under the MMA curve per test resolution "
                              "(optimal X: largest overall area)"), fontsize=10)
    fig.tight_layout()
    return Plotted(fig, table, "area")


def baseline_figure(runs: Sequence[RunData], chosen: dict[str, Sequence[int]],
                    baselines: Sequence[Baseline], palette: Palette | None = None,
                    upto: int = AREA_THRESHOLDS) -> Plotted:
    """The official comparison figure: MMA at thresholds 1..``upto`` px of the chosen
    resolutions of each run (``chosen[run.name]``) against published curves; legend with
    each curve's area (trapezoid over 1..``upto``)."""
    plt = pyplot()
    palette = palette or Palette([r for run in runs for r in run.resolutions],
                                 [b.label for b in baselines])
    fig, axes = plt.subplots(1, 3, figsize=(16, 4.8), sharey=True)
    t = THRESHOLDS[:upto]
    table = Table(["curve", "source", "split", "threshold_px", "mma"])
    for b in baselines:
        for ax, split in zip(axes, SPLITS):
            y = np.asarray(b.data[split], dtype=float)[:upto]
            ax.plot(t, y, "-", color=palette.method(b.label), lw=1.5, marker=".",
                    label=_with_areas(b.label, b.data, upto), gid=f"baseline:{b.label}:{split}")
            for ti, v in zip(t, y):
                table.add(b.label, str(b.path), split, int(ti), float(v))
    for k, run in enumerate(runs):
        for res in chosen.get(run.name, ()):
            s = run.at(res)
            for ax, split in zip(axes, SPLITS):
                y = np.asarray(s["mma"][split], dtype=float)[:upto]
                name = f"{run.name} {res} px" if len(runs) > 1 else f"{run.checkpoint} {res} px"
                ax.plot(t, y, run_style(k), color=palette.resolution(res), lw=2.4, marker="o",
                        ms=4, label=_with_areas(name, s["mma"], upto),
                        gid=f"run:{run.name}:{res}:{split}")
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
    fig.legend(*axes[-1].get_legend_handles_labels(), loc="center right", fontsize=7,
               title=f"area 1..{upto} px: illum / view / all", title_fontsize=7)
    fig.suptitle(_title(runs, "Against published methods (top matches per pair as stored)"),
                 fontsize=10)
    fig.tight_layout(rect=(0, 0, 0.72, 1))
    return Plotted(fig, table, "baselines")


def cost_figure(runs: Sequence[RunData], palette: Palette | None = None) -> Plotted:
    """Seconds per pair and peak memory against resolution, one line per run; markers in
    the resolution's colour. Resolutions without a measurement are left out."""
    plt = pyplot()
    palette = palette or Palette([r for run in runs for r in run.resolutions],
                                 [run.name for run in runs])
    fig, (ax_t, ax_m) = plt.subplots(1, 2, figsize=(11, 4.3))
    table = Table(["run", "resolution", "seconds_per_pair", "peak_mem_bytes", "n_ok"])
    notes = []
    for k, run in enumerate(runs):
        done = [s for s in run.summary if s["n_ok"]]
        res = np.array([s["resolution"] for s in done], dtype=float)
        secs = np.array([s["seconds_per_pair"] for s in done], dtype=float)
        mem = np.array([np.nan if s["peak_mem_bytes"] is None else s["peak_mem_bytes"] / MIB
                        for s in done], dtype=float)
        colours = [palette.resolution(int(r)) for r in res]
        for ax, y, what in ((ax_t, secs, "seconds"), (ax_m, mem, "memory")):
            keep = np.isfinite(y)
            ax.plot(res[keep], y[keep], run_style(k), color=palette.method(run.name), lw=1.5,
                    label=run.name, gid=f"cost:{run.name}:{what}")
            ax.scatter(res[keep], y[keep], c=[c for c, m in zip(colours, keep) if m], s=40,
                       zorder=3, edgecolors="black", linewidths=0.5)
        for s in done:
            table.add(run.name, s["resolution"], s["seconds_per_pair"], s["peak_mem_bytes"],
                      s["n_ok"])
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
