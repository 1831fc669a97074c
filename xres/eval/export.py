"""A sweep's HPatches results in the formats other tools read, one file per resolution.

- ``official-txt``: what the official XRCNet / DualRC-Net script writes
  (``HPatches/cache-top/xrcnet_3000_2000.txt``): three lines ``MMA_i``, ``MMA_v``, ``MMA``,
  each with the 10 MMA values at 1..10 px as Python prints floats, separated by spaces, no
  newline after the last line.
- ``d2net-npy``: the D2-Net benchmark cache (``cache-top/d2-net.npy``): ``np.save`` of a
  3-element object array ``(i_err, v_err, [seq_type, n_feats, n_matches])``. ``i_err`` /
  ``v_err`` map the threshold (``np.int64``) to the SUM over illumination / viewpoint pairs of
  each pair's fraction of correct matches (``np.float64``); ``seq_type`` is ``'i'``/``'v'`` per
  pair (``<U1``), ``n_matches`` the matches per pair and ``n_feats`` the matched keypoints per
  image (image 1 of a sequence: the most over its pairs; image k: pair 1-k's), ``int64``.
  The format holds dicts, so the file is a pickle (``allow_pickle=True`` to read it), exactly
  as the official caches are; no other layout would be read by D2-Net's plotting code. Only
  thresholds 1..10 are written (the store counts correct matches up to 10 px; the official
  D2-Net caches go to 15, their plots read 1..10).

Pairs: the ``ok`` rows of each resolution, each pair's MMA as the run's protocol counts it
(:func:`xres.eval.metrics.pair_mma`); failed and out-of-memory rows are left out, as in the
table (the returned notes count them).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from xres.eval.metrics import THRESHOLDS, mma_curves, pair_mma
from xres.store import PairRow

FORMATS = ("official-txt", "d2net-npy")
SUFFIX = {"official-txt": ".txt", "d2net-npy": ".npy"}


def official_txt(rows: list[PairRow], protocol: str = "xres") -> str:
    """The official ``.txt`` of one resolution's ok rows."""
    curves = mma_curves(((r.split, r.correct, r.n_matches) for r in rows), protocol)
    return "\n".join(
        f"{name} " + " ".join(str(float(v)) for v in curves[key])
        for name, key in (("MMA_i", "i"), ("MMA_v", "v"), ("MMA", "overall"))
    )


def d2net_cache(rows: list[PairRow], protocol: str = "xres") -> np.ndarray:
    """The D2-Net cache (3-element object array) of one resolution's ok rows."""
    rows = sorted(rows, key=lambda r: _pair_order(r.pair))
    sums = {s: np.zeros(len(THRESHOLDS)) for s in ("i", "v")}
    for r in rows:
        sums[r.split] += pair_mma(r.correct, r.n_matches, protocol)
    i_err = {np.int64(t): np.float64(sums["i"][k]) for k, t in enumerate(THRESHOLDS)}
    v_err = {np.int64(t): np.float64(sums["v"][k]) for k, t in enumerate(THRESHOLDS)}
    seq_type = np.array([r.split for r in rows], dtype="<U1")
    n_matches = np.array([r.n_matches for r in rows], dtype=np.int64)
    feats: dict[str, dict[int, int]] = {}
    for r in rows:
        seq, k = _pair_order(r.pair)
        images = feats.setdefault(seq, {})
        images[1] = max(images.get(1, 0), int(r.n_matches))
        images[k] = int(r.n_matches)
    n_feats = np.array([n for seq in feats for _, n in sorted(feats[seq].items())], dtype=np.int64)
    cache = np.empty(3, dtype=object)
    cache[0], cache[1], cache[2] = i_err, v_err, [seq_type, n_feats, n_matches]
    return cache


def _pair_order(pair: str) -> tuple[str, int]:
    """``'v_abc/1-4'`` -> ``('v_abc', 4)``."""
    seq, _, images = pair.rpartition("/")
    try:
        return seq, int(images.split("-")[-1])
    except ValueError:
        return pair, 0


def rows_by_resolution(
    rows: list[PairRow], resolutions: list[int] | None = None
) -> tuple[dict[int, list[PairRow]], list[int]]:
    """(rows per resolution, the resolutions asked for: all the run has by default).

    Raises:
        ValueError: a resolution asked for is not in the run.
    """
    by_res: dict[int, list[PairRow]] = {}
    for r in rows:
        by_res.setdefault(int(r.resolution), []).append(r)
    wanted = sorted(by_res) if resolutions is None else [int(r) for r in resolutions]
    missing = [r for r in wanted if r not in by_res]
    if missing:
        raise ValueError(
            f"resolution(s) {', '.join(map(str, missing))} not in the run; it "
            f"has {', '.join(map(str, sorted(by_res))) or 'no rows'}"
        )
    return by_res, wanted


def export_rows(
    rows: list[PairRow],
    fmt: str,
    out_dir: str | Path,
    prefix: str,
    top: int,
    protocol: str = "xres",
    resolutions: list[int] | None = None,
) -> tuple[list[Path], list[str]]:
    """Write one file per resolution, ``<prefix>_<resolution>_<top><suffix>`` (the official
    naming, e.g. ``xrcnet_3000_2000.txt``). Returns (paths, notes)."""
    if fmt not in FORMATS:
        raise ValueError(f"unknown export format {fmt!r}; expected one of {', '.join(FORMATS)}")
    by_res, wanted = rows_by_resolution(rows, resolutions)
    out_dir = Path(out_dir)
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise PermissionError(f"cannot write {out_dir}: {exc}") from None
    paths, notes = [], []
    for res in wanted:
        ok = [r for r in by_res[res] if r.status == "ok"]
        left = len(by_res[res]) - len(ok)
        if not ok:
            notes.append(f"{res} px: no ok pair, nothing written")
            continue
        if left:
            notes.append(
                f"{res} px: {left} failed or out-of-memory pair(s) left out "
                f"({len(ok)} pairs written)"
            )
        path = out_dir / f"{prefix}_{res}_{top}{SUFFIX[fmt]}"
        tmp = path.with_name(path.name + ".tmp")
        try:
            if fmt == "official-txt":
                tmp.write_text(official_txt(ok, protocol))
            else:
                with open(tmp, "wb") as f:
                    np.save(f, d2net_cache(ok, protocol), allow_pickle=True)
            os.replace(tmp, path)
        except OSError as exc:
            raise PermissionError(f"cannot write {path}: {exc}") from None
        paths.append(path)
    return paths, notes
