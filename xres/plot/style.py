"""What every figure shares: the Agg backend, colours, titles, saving, CSV tables.

Colours:

- a *resolution* gets a colour of a sequential colour map (viridis, its yellow end left out)
  keyed by the resolution's value on a log scale between the smallest and the largest
  resolution of the :class:`Palette`; one Palette is made per command from every resolution
  it shows, so a resolution has the same colour in all the figures of that command;
- a *method* (a run's name, a baseline's label) gets a distinct qualitative colour; labels
  of a known family (XRCNet, DualRC-Net, SuperPoint+SuperGlue, D2-Net, ...) get the family's
  colour first (the first such label in name order; others of the family take a spare
  colour), so a published method looks the same in every command.

Runs on one figure differ by line style (:data:`RUN_STYLES`, in the order given).
"""

from __future__ import annotations

import csv
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from xres.errors import XresError

FORMATS = ("png", "pdf", "svg")
DPI = 130
RUN_STYLES = ("-", "--", "-.", ":")
RESOLUTION_CMAP = "viridis"
CMAP_RANGE = (0.0, 0.85)  # viridis without its pale yellow end
# (substring of a lower-cased label, colour): the first that matches, most specific first
FAMILY_COLOURS = (
    ("xrcnet", "tab:red"),
    ("dualrc", "tab:blue"),
    ("sp_sg", "tab:green"),
    ("superglue", "tab:green"),
    ("d2-net", "tab:orange"),
    ("d2net", "tab:orange"),
    ("sparsencnet", "tab:purple"),
    ("ncnet", "tab:brown"),
    ("r2d2", "tab:pink"),
    ("superpoint", "tab:olive"),
    ("delf", "tab:cyan"),
    ("hesaffnet", "tab:gray"),
    ("hesaff", "black"),
    ("sift", "darkgoldenrod"),
)
# for other labels: colours no family uses first, then the families' own
SPARE_COLOURS = (
    "navy",
    "teal",
    "maroon",
    "indigo",
    "peru",
    "slategray",
    "deepskyblue",
    "yellowgreen",
    "tab:blue",
    "tab:green",
    "tab:orange",
    "tab:purple",
    "tab:brown",
    "tab:pink",
    "tab:olive",
    "tab:cyan",
    "tab:gray",
    "black",
    "darkgoldenrod",
    "tab:red",
)
SPLIT_TITLES = {"i": "Illumination", "v": "Viewpoint", "overall": "Overall"}


def pyplot():
    """matplotlib.pyplot on the Agg backend (no display needed)."""
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


class Palette:
    """Colours of resolutions and methods for every figure of one command."""

    def __init__(self, resolutions: Iterable[int] = (), labels: Iterable[str] = ()):
        res = sorted({int(r) for r in resolutions})
        self.low, self.high = (res[0], res[-1]) if res else (1, 1)
        self._labels: dict[str, str] = {}
        labels = sorted(set(labels))
        for label in sorted(labels, key=lambda lb: _family(lb) is None):  # families first
            self._assign(label)

    def resolution(self, resolution: int) -> tuple[float, float, float, float]:
        """RGBA of a resolution (sequential map, log scale between the Palette's extremes)."""
        from matplotlib import colormaps

        if self.high <= self.low:
            t = 0.5
        else:
            t = (math.log(resolution) - math.log(self.low)) / (
                math.log(self.high) - math.log(self.low)
            )
            t = min(1.0, max(0.0, t))
        lo, hi = CMAP_RANGE
        return tuple(float(c) for c in colormaps[RESOLUTION_CMAP](lo + (hi - lo) * t))

    def method(self, label: str) -> str:
        """Colour of a method / run label (assigned on first use if not given up front)."""
        return self._labels.get(label) or self._assign(label)

    def _assign(self, label: str) -> str:
        taken = set(self._labels.values())
        preferred = _family(label)
        if preferred is None or preferred in taken:
            free = [c for c in SPARE_COLOURS if c not in taken]
            preferred = free[0] if free else SPARE_COLOURS[len(taken) % len(SPARE_COLOURS)]
        self._labels[label] = preferred
        return preferred


def _family(label: str) -> str | None:
    low = label.lower()
    return next((c for key, c in FAMILY_COLOURS if key in low), None)


def run_style(index: int) -> str:
    return RUN_STYLES[index % len(RUN_STYLES)]


def parse_formats(spec: str) -> tuple[str, ...]:
    """``"png,pdf"`` -> ("png", "pdf"); XresError naming the allowed ones otherwise."""
    wanted = [f.strip().lower().lstrip(".") for f in str(spec).split(",") if f.strip()]
    bad = [f for f in wanted if f not in FORMATS]
    if not wanted or bad:
        raise XresError(
            f"--format {spec!r}: {', '.join(bad) or 'empty'} not in "
            f"{{{', '.join(FORMATS)}}}; e.g. --format png,pdf"
        )
    return tuple(dict.fromkeys(wanted))


@dataclass
class Table:
    """The numbers a figure shows, for ``--csv``: a header and rows."""

    header: Sequence[str]
    rows: list[list] = field(default_factory=list)

    def add(self, *values) -> None:
        self.rows.append(list(values))

    def write(self, path: str | Path) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        with open(path, "w", newline="") as f:
            writer = csv.writer(f)
            writer.writerow(self.header)
            for row in self.rows:
                writer.writerow([_cell(v) for v in row])
        return path


def _cell(value):
    if isinstance(value, float):
        return "" if not math.isfinite(value) else f"{value:.6g}"
    return "" if value is None else value


@dataclass
class Plotted:
    """A figure and the table of what it shows."""

    figure: object  # matplotlib.figure.Figure
    table: Table
    stem: str  # file name without suffix


def save(
    plotted: Plotted,
    out_dir: str | Path,
    formats: Sequence[str] = ("png",),
    csv: bool = False,
    close: bool = True,
) -> list[Path]:
    """Write ``out_dir/<stem>.<format>`` for each format (and ``<stem>.csv``)."""
    out_dir = Path(out_dir)
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise PermissionError(
            f"cannot write figures to {out_dir}: {exc}; choose another folder with --out DIR"
        ) from None
    paths = []
    for fmt in formats:
        path = out_dir / f"{plotted.stem}.{fmt}"
        plotted.figure.savefig(path, dpi=DPI)
        paths.append(path)
    if csv:
        paths.append(plotted.table.write(out_dir / f"{plotted.stem}.csv"))
    if close:
        pyplot().close(plotted.figure)
    return paths


def title_line(
    datasets: Iterable[str], checkpoints: Iterable[str], counts: Iterable[int], unit: str = "pairs"
) -> str:
    """``hpatches | xres_demo.pt | 540 pairs`` (values joined when the runs differ)."""

    def join(values):
        values = list(dict.fromkeys(str(v) for v in values))
        return " vs ".join(values) if values else "?"

    return f"{join(datasets)} | {join(checkpoints)} | {join(counts)} {unit}"
