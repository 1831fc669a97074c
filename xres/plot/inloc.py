"""InLoc figures: percentage of queries localised against the distance threshold (0..2 m)
per resolution, published results overlaid; and the three accuracy bands (0.25 / 0.5 / 1 m)
against resolution.

Functions take :class:`xres.plot.data.InLocRunData` (scores per resolution, see
:class:`xres.eval.inloc_score.InLocScore`) and :class:`xres.plot.data.Baseline` whose ``data``
is an ``InLocScore`` of a published ImgList file. One panel per floor and one for all floors
(``both``). ``gid`` of the curves: ``inloc:<run>:<res>:<floor>``,
``inloc-baseline:<label>:<floor>``, ``band:<run>:<threshold>:<floor>``,
``band-best:<run>:<threshold>:<floor>``.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from xres.eval.inloc_score import ALL_FLOORS, CURVE_THRESHOLDS_M, bands_by_resolution
from xres.plot.data import Baseline, InLocRunData
from xres.plot.style import Palette, Plotted, Table, pyplot, run_style, title_line

BAND_COLOURS = ("tab:red", "tab:orange", "tab:green")


def pipeline_label(manifest: dict) -> str:
    """Which localisation pipeline made a run's poses (its manifest's
    ``method_config.inloc_pipeline``; runs without one were made by xres's own, before the
    official one was the default)."""
    pipe = (manifest.get("method_config") or {}).get("inloc_pipeline")
    if not pipe:
        return "xres pipeline"
    choice = (pipe.get("lifting"), pipe.get("pnp"), pipe.get("rank"))
    if choice == ("official", "official", "densepv"):
        return f"official pipeline, DensePV ({pipe.get('dsift')})"
    if choice == ("bilinear", "xres", "inliers"):
        return "xres pipeline"
    return f"lifting {choice[0]}, PnP {choice[1]}, ranked by {choice[2]}"


def _floors(runs: Sequence[InLocRunData]) -> list[str]:
    first = next(iter(runs[0].scores.values()))
    floors = [f for f in first.floors if f != ALL_FLOORS]
    return [*floors, ALL_FLOORS]


def _floor_title(floor: str, run: InLocRunData) -> str:
    first = next(iter(run.scores.values()))
    name = "all floors" if floor == ALL_FLOORS else floor
    return f"{name} ({first.counts.get(floor, 0)} queries)"


def _title(runs: Sequence[InLocRunData], what: str) -> str:
    return f"{what}\n" + title_line(
        [r.dataset for r in runs],
        [r.checkpoint for r in runs],
        [r.n_queries for r in runs],
        unit="queries",
    )


def inloc_curve_figure(
    runs: Sequence[InLocRunData],
    baselines: Sequence[Baseline] = (),
    palette: Palette | None = None,
    thresholds: np.ndarray = CURVE_THRESHOLDS_M,
) -> Plotted:
    """Percentage localised (orientation within the score's angle) vs distance threshold."""
    plt = pyplot()
    palette = palette or Palette(
        [r for run in runs for r in run.resolutions], [b.label for b in baselines]
    )
    floors = _floors(runs)
    fig, axes = plt.subplots(1, len(floors), figsize=(4.6 * len(floors), 4.3), sharey=True)
    axes = np.atleast_1d(axes)
    table = Table(["curve", "resolution", "floor", "threshold_m", "percent"])
    for b in baselines:
        for ax, floor in zip(axes, floors):
            t, y = b.data.curve(floor, thresholds)
            ax.plot(
                t,
                y,
                "-",
                color=palette.method(b.label),
                lw=1.4,
                label=f"{b.label}",
                gid=f"inloc-baseline:{b.label}:{floor}",
            )
            for ti, v in zip(t, y):
                table.add(b.label, "", floor, float(ti), float(v))
    for k, run in enumerate(runs):
        for res in run.resolutions:
            score = run.scores[res]
            for ax, floor in zip(axes, floors):
                t, y = score.curve(floor, thresholds)
                name = f"{run.name} {res} px" if len(runs) > 1 else f"{res} px"
                name += f" ({pipeline_label(run.manifest)})"
                ax.plot(
                    t,
                    y,
                    run_style(k),
                    color=palette.resolution(res),
                    lw=2.2,
                    label=name,
                    gid=f"inloc:{run.name}:{res}:{floor}",
                )
                for ti, v in zip(t, y):
                    table.add(run.name, res, floor, float(ti), float(v))
    for ax, floor in zip(axes, floors):
        ax.set_title(_floor_title(floor, runs[0]))
        ax.set_xlabel("distance threshold (m)")
        ax.set_xlim(float(thresholds[0]), float(thresholds[-1]))
        ax.set_ylim(0, 100)
        for band in next(iter(runs[0].scores.values())).thresholds:
            ax.axvline(band, color="gray", lw=0.6, ls=":")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("correctly localised queries (%)")
    axes[-1].legend(fontsize=7, loc="lower right")
    angle = next(iter(runs[0].scores.values())).max_angle_deg
    fig.suptitle(
        _title(runs, f"InLoc: queries localised within the distance (and {angle:g} deg)"),
        fontsize=10,
    )
    fig.tight_layout()
    return Plotted(fig, table, "inloc_curves")


def inloc_bands_figure(runs: Sequence[InLocRunData], palette: Palette | None = None) -> Plotted:
    """The three accuracy bands (percent below 0.25 / 0.5 / 1 m) against resolution; the
    best resolution of each band starred."""
    plt = pyplot()
    floors = _floors(runs)
    fig, axes = plt.subplots(1, len(floors), figsize=(4.6 * len(floors), 4.3), sharey=True)
    axes = np.atleast_1d(axes)
    table = Table(["run", "resolution", "floor", "threshold_m", "percent", "best"])
    all_res = sorted({r for run in runs for r in run.resolutions})
    for k, run in enumerate(runs):
        for ax, floor in zip(axes, floors):
            res, bands = bands_by_resolution(run.scores, floor)
            for j, (t, values) in enumerate(bands.items()):
                prefix = f"{run.name}: " if len(runs) > 1 else ""
                ax.plot(
                    res,
                    values,
                    run_style(k),
                    marker="o",
                    color=BAND_COLOURS[j % len(BAND_COLOURS)],
                    lw=1.8,
                    label=f"{prefix}< {t:g} m",
                    gid=f"band:{run.name}:{t:g}:{floor}",
                )
                best = int(np.argmax(values))
                ax.plot(
                    [res[best]],
                    [values[best]],
                    marker="*",
                    ms=12,
                    ls="none",
                    color=BAND_COLOURS[j % len(BAND_COLOURS)],
                    markeredgecolor="black",
                    gid=f"band-best:{run.name}:{t:g}:{floor}",
                )
                for i, (r, v) in enumerate(zip(res, values)):
                    table.add(run.name, int(r), floor, float(t), float(v), i == best)
    for ax, floor in zip(axes, floors):
        ax.set_title(_floor_title(floor, runs[0]))
        ax.set_xlabel("test resolution (px)")
        ax.set_xticks(all_res, [str(r) for r in all_res], rotation=45 if len(all_res) > 8 else 0)
        ax.set_ylim(0, 100)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("correctly localised queries (%)")
    axes[-1].legend(fontsize=7, loc="lower right")
    fig.suptitle(_title(runs, "InLoc accuracy bands per test resolution"), fontsize=10)
    fig.tight_layout()
    return Plotted(fig, table, "inloc_bands")
