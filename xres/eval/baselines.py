"""Published HPatches MMA curves (``cache-top`` files) for comparison with a sweep.

Two accepted formats:

- ``.txt`` (XRCNet / DualRC-Net / SuperPoint+SuperGlue releases): three lines
  ``MMA_i v1 .. v10``, ``MMA_v ...``, ``MMA ...`` (thresholds 1..10 px).
- ``.npy`` (D2-Net benchmark cache): a pickled 3-tuple ``(i_err, v_err, stats)`` where
  ``i_err`` / ``v_err`` map threshold 1..15 to the SUM over pairs of the per-pair fraction
  of correct matches, and ``stats[0]`` lists each pair's split. The sums are divided by the
  number of pairs of the split (260 / 280 on the official 540 pairs). The pickle is read by
  :func:`xres.safeload.load_npy`, which allows only numpy arrays and builtin containers, so a
  crafted file cannot run code.

Every MMA value must be finite and in [0, 1]; a file that breaks this is refused by name.

:func:`read_baseline` returns ``{"i", "v", "overall"}`` -> (10,) MMA at thresholds 1..10.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from xres.errors import XresError

FORMATS = (
    "a .txt with lines 'MMA_i ...', 'MMA_v ...', 'MMA ...' (10 values each)",
    "a D2-Net .npy cache (i_err, v_err, stats) with thresholds 1..15",
)
N_PAIRS = {"i": 260, "v": 280}  # official 540 HPatches pairs


def _bad(path: Path, why: str) -> XresError:
    return XresError(f"{path}: {why}; expected {FORMATS[0]}, or {FORMATS[1]}")


def read_baseline(path: str | Path) -> dict[str, np.ndarray]:
    """Read a ``cache-top`` file: MMA curves (10 thresholds) for i, v and overall."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"baseline file not found: {path}")
    curves = _read_npy(path) if path.suffix == ".npy" else _read_txt(path)
    for split, values in curves.items():
        bad = [f"{v:g}" for v in values if not (np.isfinite(v) and 0.0 <= v <= 1.0)]
        if bad:
            raise _bad(path, f"MMA {split} has value(s) {', '.join(bad[:3])} outside [0, 1]")
    return curves


def _read_txt(path: Path) -> dict[str, np.ndarray]:
    try:
        text = path.read_text()
    except UnicodeDecodeError:
        raise _bad(path, "not a text file") from None
    keys = {"MMA_i": "i", "MMA_v": "v", "MMA": "overall"}
    out: dict[str, np.ndarray] = {}
    for line in text.splitlines():
        parts = line.split()
        if not parts:
            continue
        if parts[0] not in keys:
            raise _bad(path, f"unexpected line starting {parts[0][:20]!r}")
        try:
            values = np.array([float(x) for x in parts[1:]])
        except ValueError:
            raise _bad(path, f"non-numeric value in line {parts[0]}") from None
        if values.size < 10:
            raise _bad(path, f"line {parts[0]} has {values.size} values, expected 10")
        out[keys[parts[0]]] = values[:10]
    if set(out) != {"i", "v", "overall"}:
        missing = [k for k, v in keys.items() if v not in out]
        raise _bad(path, f"missing line(s) {', '.join(missing)}")
    return out


def _read_npy(path: Path) -> dict[str, np.ndarray]:
    from xres.safeload import load_npy

    data = load_npy(path)
    try:
        i_err, v_err, stats = data
        seq_type = [str(s) for s in stats[0]]
        n_i = seq_type.count("i") or N_PAIRS["i"]
        n_v = seq_type.count("v") or N_PAIRS["v"]
        i_sum = np.array([float(i_err[t]) for t in range(1, 11)])
        v_sum = np.array([float(v_err[t]) for t in range(1, 11)])
    except (ValueError, TypeError, KeyError, IndexError, AttributeError) as exc:
        # any malformed content: one clear message
        raise _bad(path, f"cannot read it as a D2-Net cache ({type(exc).__name__})") from None
    return {"i": i_sum / n_i, "v": v_sum / n_v, "overall": (i_sum + v_sum) / (n_i + n_v)}
