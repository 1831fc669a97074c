"""Pairwise comparison of two runs (or two resolutions of one run) pair by pair.

Per pair, the ratio of correct matches is ``correct at 3 px / n_matches`` (0 for a pair with
no match). The criterion of the paper:

    N(tau-; tau+, A, B) = number of pairs where A's ratio > tau+ and B's ratio < tau-

for tau+ in {0.75, 0.85, 0.95} and tau- = 0, 0.1, ... up to tau+, in both directions (A over
B and B over A). Only the pairs that are ``ok`` in both are compared; the others are counted
in ``left_out``. All functions are pure (rows / dicts in, dataclasses out).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from xres.errors import XresError

TAU_PLUS = (0.75, 0.85, 0.95)
TAU_STEP = 0.1
CORRECT_PX = 3


def correct_ratios(rows: Iterable, threshold_px: int = CORRECT_PX) -> dict[str, float]:
    """{pair: ratio of its matches correct at ``threshold_px``} over the ``ok`` rows
    (:class:`xres.store.PairRow`, all of one resolution)."""
    out = {}
    for r in rows:
        if r.status != "ok":
            continue
        out[r.pair] = r.correct[threshold_px - 1] / r.n_matches if r.n_matches else 0.0
    return out


def tau_minus_values(tau_plus: float, step: float = TAU_STEP) -> np.ndarray:
    """0, step, 2 step, ... while <= tau_plus (0.75 -> 0, 0.1, ..., 0.7)."""
    n = int(np.floor(tau_plus / step + 1e-9))
    return np.round(np.arange(n + 1) * step, 10)


def criterion(ratios_A: np.ndarray, ratios_B: np.ndarray, tau_minus: float, tau_plus: float) -> int:
    """N(tau-; tau+, A, B): pairs with A > tau+ and B < tau- (aligned arrays)."""
    return int(
        np.count_nonzero((np.asarray(ratios_A) > tau_plus) & (np.asarray(ratios_B) < tau_minus))
    )


@dataclass
class Comparison:
    """The criterion both ways for each tau+, on the pairs ok in both runs."""

    label_A: str
    label_B: str
    pairs: list[str]
    ratios_A: np.ndarray
    ratios_B: np.ndarray
    tau_plus: tuple[float, ...]
    tau_minus: dict[float, np.ndarray]
    a_over_b: dict[float, np.ndarray]  # N(tau-; tau+, A, B) per tau-
    b_over_a: dict[float, np.ndarray]  # N(tau-; tau+, B, A)
    left_out: dict[str, list[str]] = field(default_factory=dict)  # pairs not ok in both

    def disagreements(self, n: int = 10) -> list[tuple[str, float, float]]:
        """The ``n`` pairs whose ratios differ most (pair, ratio A, ratio B), largest first
        (ties by pair name)."""
        diff = np.abs(self.ratios_A - self.ratios_B)
        order = sorted(range(len(self.pairs)), key=lambda i: (-diff[i], self.pairs[i]))
        return [
            (self.pairs[i], float(self.ratios_A[i]), float(self.ratios_B[i])) for i in order[:n]
        ]


def compare_ratios(
    ratios_A: Mapping[str, float],
    ratios_B: Mapping[str, float],
    label_A: str = "A",
    label_B: str = "B",
    tau_plus: Sequence[float] = TAU_PLUS,
    step: float = TAU_STEP,
) -> Comparison:
    """The criterion both ways on the pairs present in both ``ratios`` dicts.

    Raises:
        XresError: no pair in common.
    """
    common = sorted(set(ratios_A) & set(ratios_B))
    if not common:
        raise XresError(
            f"{label_A} and {label_B} have no finished pair in common ({label_A}: "
            f"{len(ratios_A)} ok pair(s), e.g. {_first(ratios_A)}; {label_B}: "
            f"{len(ratios_B)}, e.g. {_first(ratios_B)}); compare runs of the "
            f"same dataset"
        )
    a = np.array([ratios_A[p] for p in common], dtype=np.float64)
    b = np.array([ratios_B[p] for p in common], dtype=np.float64)
    taus = tuple(float(t) for t in tau_plus)
    minus = {t: tau_minus_values(t, step) for t in taus}
    ab = {t: np.array([criterion(a, b, m, t) for m in minus[t]]) for t in taus}
    ba = {t: np.array([criterion(b, a, m, t) for m in minus[t]]) for t in taus}
    left = {
        label_A: sorted(set(ratios_A) - set(common)),
        label_B: sorted(set(ratios_B) - set(common)),
    }
    return Comparison(label_A, label_B, common, a, b, taus, minus, ab, ba, left)


def _first(d: Mapping) -> str:
    return next(iter(sorted(d)), "none")
