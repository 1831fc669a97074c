"""A sweep's saved matches as one hloc-style ``matches.h5`` (``xres export --format hloc-h5``).

Layout (HDF5, read with h5py; hloc's nesting of pair names)::

    /<resolution>                      group, attrs: resolution, top, method, protocol
        /<name0>/<name1>               one group per pair (hloc's names_to_pair with "/"):
            keypoints0  (N, 2) float32     x y in image 1's native pixels
            keypoints1  (N, 2) float32     x y in image k's native pixels
            scores      (N,)   float32     best first
            attrs: pair (xres's name, e.g. ``v_wall/1-2``)

Image names are ``<sequence>/<index>`` (``v_wall/1``), ``/`` written as ``-`` in the keys as
hloc does, so pair ``v_wall/1-2`` is ``v_wall-1/v_wall-2``. Coordinates: pixel centres at
integers (x = 0 is the first column's centre), the convention of hloc's keypoints (COLMAP's
+0.5 is added by hloc on import), scaled back as the run's protocol does (what the sweep
scored). Only rows swept with ``--save-matches`` have matches; the others are counted in the
notes.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from xres.errors import XresError
from xres.eval.export import rows_by_resolution
from xres.store import PairRow


def image_names(pair: str) -> tuple[str, str]:
    """``'v_wall/1-2'`` -> ``('v_wall/1', 'v_wall/2')``."""
    seq, _, images = pair.rpartition("/")
    first, _, second = images.partition("-")
    return f"{seq}/{first}", f"{seq}/{second}"


def pair_key(pair: str) -> str:
    """hloc's key of a pair: the two image names, ``/`` in each as ``-``, joined by ``/``."""
    name0, name1 = image_names(pair)
    return f"{name0.replace('/', '-')}/{name1.replace('/', '-')}"


def write_hloc_h5(
    folder: Path,
    rows: list[PairRow],
    path: Path,
    manifest: dict,
    resolutions: list[int] | None = None,
) -> tuple[Path, list[str]]:
    """Write the saved matches of ``rows`` (a run in ``folder``) to ``path``; (path, notes).

    Raises:
        XresError: h5py is not installed, or no row has saved matches.
        ValueError: a resolution asked for is not in the run.
    """
    try:
        import h5py
    except ImportError:
        raise XresError("--format hloc-h5 needs h5py: pip install 'xres[h5]'") from None
    by_res, wanted = rows_by_resolution(rows, resolutions)
    saved = {
        res: [
            r
            for r in by_res[res]
            if r.status == "ok" and r.matches_path and (folder / r.matches_path).is_file()
        ]
        for res in wanted
    }
    if not any(saved.values()):
        raise XresError(
            f"run {folder.name} has no saved matches; sweep with --save-matches "
            f"(a new run: --run NEWNAME, since stored rows are not recomputed)"
        )
    notes = []
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with h5py.File(tmp, "w") as f:
            for res in wanted:
                left = len(by_res[res]) - len(saved[res])
                if left:
                    notes.append(
                        f"{res} px: {left} pair(s) without saved matches (not ok, or "
                        f"swept without --save-matches) left out"
                    )
                group = f.create_group(str(res))
                group.attrs.update(
                    {
                        "resolution": res,
                        "top": int(manifest.get("top", 0)),
                        "method": str(manifest.get("method")),
                        "protocol": str(manifest.get("protocol") or "xres"),
                    }
                )
                for r in saved[res]:
                    with np.load(folder / r.matches_path) as npz:
                        pair = group.create_group(pair_key(r.pair))
                        pair.create_dataset(
                            "keypoints0", data=npz["keypoints_A"].astype(np.float32)
                        )
                        pair.create_dataset(
                            "keypoints1", data=npz["keypoints_B"].astype(np.float32)
                        )
                        pair.create_dataset("scores", data=npz["scores"].astype(np.float32))
                    pair.attrs["pair"] = r.pair
        os.replace(tmp, path)
    except OSError as exc:
        raise PermissionError(f"cannot write {path}: {exc}") from None
    return path, notes
