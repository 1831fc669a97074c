"""Validation by what the evaluation measures: per-split MMA and area during training.

The validation loss says little about the evaluation (the demo model of xres 0.x lowered it
while its viewpoint MMA fell below its random start's). So each validation also matches
sequences of the evaluation's own generator (:func:`xres.data.synthetic.sequence_images`:
``i_`` and ``v_`` sequences of the validation photographs, never the evaluation's) with the
evaluation's matcher (:func:`xres.model.matcher.match_pair`, ``partial``, top-N) and scores
them with its metrics (:mod:`xres.eval.metrics`) at each of a few resolutions.

The sequences are a pure function of ``(seed, photograph index, split)``, the same every
validation, so the numbers of two epochs (or two runs) compare.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

SPLIT_NAMES = {"i": "illumination", "v": "viewpoint"}
VAL_SIZE = 640  # native size of the validation sequences, as the evaluation set's
VAL_RESOLUTIONS = (320, 640)
VAL_TOP = 2000
VAL_SEED = 7


@dataclass(frozen=True)
class ValPair:
    split: str
    image_A: np.ndarray
    image_B: np.ndarray
    H: np.ndarray  # image A -> image B


def validation_pairs(photos: tuple[str, ...], size: int = VAL_SIZE) -> list[ValPair]:
    """Pairs (1, k) of one ``i_`` and one ``v_`` sequence per validation photograph."""
    from xres.data.synthetic import sequence_images
    from xres.train.photos import load

    pairs = []
    for j, name in enumerate(photos):
        photo = load(name)
        for split in ("i", "v"):
            rng = np.random.default_rng([VAL_SEED, j, ord(split)])
            images, Hs = sequence_images(split, photo, rng, size)
            pairs += [ValPair(split, images[0], im, H) for im, H in zip(images[1:], Hs)]
    return pairs


def validation_mma(
    model,
    pairs: list[ValPair],
    resolutions: tuple[int, ...] = VAL_RESOLUTIONS,
    top: int = VAL_TOP,
    device="cpu",
) -> dict[int, dict]:
    """``{resolution: {"mma3": {split: MMA@3}, "area": {split: area}}}``, splits ``i``,
    ``v``, ``overall``, as the evaluation computes them."""
    from xres.eval.metrics import areas, correct_counts, mma_curves
    from xres.model.matcher import match_pair

    was_training = model.training
    model.eval()
    out = {}
    try:
        for resolution in resolutions:
            rows = []
            for p in pairs:
                m = match_pair(model, p.image_A, p.image_B, resolution, top=top, device=device)
                m = m.to_native()
                rows.append((p.split, correct_counts(m.keypoints_A, m.keypoints_B, p.H), len(m)))
            curves = mma_curves(rows)
            out[int(resolution)] = {
                "mma3": {k: float(v[2]) for k, v in curves.items()},
                "area": {k: float(v) for k, v in areas(curves).items()},
            }
    finally:
        model.train(was_training)
    return out


def format_mma(result: dict[int, dict]) -> str:
    """One line: ``320px i 4.10 v 1.20 all 2.65 | 640px ...`` (areas)."""
    parts = []
    for res, r in sorted(result.items()):
        a = r["area"]
        parts.append(f"{res}px area i {a['i']:.2f} v {a['v']:.2f} all {a['overall']:.2f}")
    return " | ".join(parts)
