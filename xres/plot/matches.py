"""Matches drawn on the two images side by side.

:func:`matches_figure` draws given matches (green / red when ``correct`` is given; each line
has ``gid`` ``match:<index>:ok`` / ``match:<index>:wrong``); :func:`pair_figure` scores them
against the ground-truth homography first (correct: reprojection error <= 3 px, native
pixels of image k) and puts the ratio in the title.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np


def matches_figure(
    image_A: np.ndarray,
    image_B: np.ndarray,
    keypoints_A: np.ndarray,
    keypoints_B: np.ndarray,
    correct: np.ndarray | None = None,
    title: str | None = None,
    max_lines: int = 300,
):
    """A matplotlib Figure: A left, B right, one line per match (a spread subset if many).

    ``correct`` (N,) bool colours lines green (correct) / red (wrong); else one colour.
    """
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    ha, wa = image_A.shape[:2]
    hb, wb = image_B.shape[:2]
    height = max(ha, hb)
    canvas = np.full((height, wa + wb, 3), 255, np.uint8)
    canvas[:ha, :wa] = image_A
    canvas[:hb, wa:] = image_B
    fig, ax = plt.subplots(figsize=(10, 10 * height / (wa + wb) + 0.6))
    ax.imshow(canvas)
    ax.set_axis_off()
    n = len(keypoints_A)
    shown = np.linspace(0, n - 1, min(n, max_lines)).astype(int) if n else np.zeros(0, int)
    for i in shown:
        colour = "tab:cyan" if correct is None else ("lime" if correct[i] else "red")
        state = "" if correct is None else (":ok" if correct[i] else ":wrong")
        ax.plot(
            [keypoints_A[i, 0], keypoints_B[i, 0] + wa],
            [keypoints_A[i, 1], keypoints_B[i, 1]],
            "-",
            color=colour,
            linewidth=0.6,
            alpha=0.8,
            gid=f"match:{i}{state}",
        )
    if title:
        ax.set_title(title, fontsize=10)
    fig.tight_layout()
    return fig


def draw_matches(image_A, image_B, keypoints_A, keypoints_B, out: str | Path, **kwargs) -> Path:
    """Save ``matches_figure`` to ``out`` (format from the suffix)."""
    import matplotlib.pyplot as plt

    fig = matches_figure(image_A, image_B, keypoints_A, keypoints_B, **kwargs)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return out


CORRECT_PX = 3.0


def correct_mask(
    keypoints_A: np.ndarray, keypoints_B: np.ndarray, H: np.ndarray, threshold: float = CORRECT_PX
) -> tuple[np.ndarray, np.ndarray]:
    """(errors (N,), correct (N,) bool): reprojection error through ``H`` and error <= t
    (a projection that is not finite is wrong)."""
    from xres.eval.metrics import reprojection_errors

    err = reprojection_errors(keypoints_A, keypoints_B, H)
    return err, np.isfinite(err) & (err <= threshold)


def pair_figure(
    image_A: np.ndarray,
    image_B: np.ndarray,
    keypoints_A: np.ndarray,
    keypoints_B: np.ndarray,
    H: np.ndarray,
    heading: str = "",
    threshold: float = CORRECT_PX,
    max_lines: int = 300,
    stem: str = "matches",
):
    """A pair's matches, correct ones (<= ``threshold`` px) green, wrong ones red; the
    ratio of correct matches in the title. Returns a :class:`xres.plot.style.Plotted`
    whose table lists every match with its error."""
    from xres.plot.style import Plotted, Table

    kA = np.asarray(keypoints_A, dtype=np.float64).reshape(-1, 2)
    kB = np.asarray(keypoints_B, dtype=np.float64).reshape(-1, 2)
    err, ok = correct_mask(kA, kB, H, threshold)
    n, n_ok = len(kA), int(ok.sum())
    ratio = n_ok / n if n else 0.0
    shown = f" ({min(n, max_lines)} drawn)" if n > max_lines else ""
    title = (f"{heading}\n" if heading else "") + (
        f"{n_ok}/{n} correct (<= {threshold:g} px): {100 * ratio:.1f}%{shown}"
    )
    fig = matches_figure(image_A, image_B, kA, kB, correct=ok, title=title, max_lines=max_lines)
    table = Table(["index", "xA", "yA", "xB", "yB", "error_px", "correct"])
    for i in range(n):
        table.add(i, kA[i, 0], kA[i, 1], kB[i, 0], kB[i, 1], float(err[i]), bool(ok[i]))
    return Plotted(fig, table, stem)
