"""Matches drawn on the two images side by side."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def matches_figure(image_A: np.ndarray, image_B: np.ndarray, keypoints_A: np.ndarray,
                   keypoints_B: np.ndarray, correct: np.ndarray | None = None,
                   title: str | None = None, max_lines: int = 300):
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
        ax.plot([keypoints_A[i, 0], keypoints_B[i, 0] + wa], [keypoints_A[i, 1], keypoints_B[i, 1]],
                "-", color=colour, linewidth=0.6, alpha=0.8)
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
