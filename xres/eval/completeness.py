"""Which pairs a run should have at each resolution, and which pairs every resolution has.

X is only meaningful between resolutions evaluated on the same pairs. A resolution is
*complete* when every selected pair (the pairs the run's dataset selection names) has an
``ok`` row there; a sweep killed during a resolution, or one whose pairs partly failed or ran
out of memory, leaves it incomplete.

- :func:`expected_pairs`: the selected pairs (name -> split) of a run, from its manifest:
  ``pairs`` (written by ``xres sweep``), else the HPatches-layout sequence list of
  ``dataset_info`` (``<seq>/1-2`` .. ``<seq>/1-6``; runs made before ``pairs`` was stored),
  else the pairs of the stored rows (a store written by hand).
- :func:`common_pairs`: the selected pairs that are ``ok`` at every resolution that has at
  least one ``ok`` pair (``--common-pairs``: resolutions compared on equal terms).

Pure functions of the manifest dict and :class:`xres.store.PairRow` lists.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping

from xres.store import PairRow

HPATCHES_IMAGES = 6  # images per HPatches sequence: pairs 1-2 .. 1-6


def pair_list(pairs: Iterable) -> dict[str, str]:
    """``[(name, split), ...]`` (or a pair-like with ``.name`` / ``.split``) -> {name: split}."""
    out = {}
    for p in pairs:
        name, split = (p.name, p.split) if hasattr(p, "name") else (p[0], p[1])
        out[str(name)] = str(split)
    return out


def expected_pairs(manifest: Mapping, rows: Iterable[PairRow]) -> tuple[dict[str, str], str]:
    """The pairs (name -> split, sorted by name) each resolution of the run should have, and
    where that came from: ``"manifest"``, ``"dataset_info"`` or ``"stored rows"``."""
    stored = manifest.get("pairs")
    if stored:
        return dict(sorted(pair_list(stored).items())), "manifest"
    sequences = (manifest.get("dataset_info") or {}).get("sequences")
    if sequences:
        pairs = {
            f"{seq}/1-{k}": str(seq)[0] for seq in sequences for k in range(2, HPATCHES_IMAGES + 1)
        }
        return dict(sorted(pairs.items())), "dataset_info"
    return dict(sorted({r.pair: r.split for r in rows}.items())), "stored rows"


def common_pairs(
    rows: Iterable[PairRow], expected: Mapping[str, str], resolutions: Iterable[int] = ()
) -> tuple[dict[str, str], list[int], list[int]]:
    """The expected pairs that are ``ok`` at every resolution with at least one ``ok`` pair.

    Returns:
        (pairs name -> split, the resolutions that constrain them, the resolutions left out
        because they have no ``ok`` pair at all, ``resolutions`` without rows included).
    """
    ok: dict[int, set[str]] = {}
    seen: set[int] = {int(r) for r in resolutions}
    for r in rows:
        seen.add(int(r.resolution))
        if r.status == "ok":
            ok.setdefault(int(r.resolution), set()).add(r.pair)
    constraining = sorted(ok)
    left_out = sorted(seen - set(ok))
    keep = {p: s for p, s in expected.items() if all(p in ok[res] for res in constraining)}
    return (keep if constraining else {}), constraining, left_out
