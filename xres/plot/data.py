"""The data the figures take, read from run stores and result files (no model, no plotting).

- :func:`load_run`: an HPatches-style run (``pair_rows``) -> :class:`RunData` (manifest,
  rows, per-resolution summary with completeness and the paired bootstrap, optimal X; see
  :func:`xres.eval.results.run_results`); refuses a run with no finished pair.
- :func:`load_inloc_run`: a run with ``inloc_rows`` -> :class:`InLocRunData` (scores per
  resolution against a ground truth).
- :func:`load_baselines`: published HPatches MMA files (``FILE[:LABEL]``, folders).
- :func:`load_inloc_baselines`: published InLoc ``ImgList`` .mat files, scored.

Every error is an :class:`XresError` whose message lists what is available.
"""

from __future__ import annotations

import sqlite3
import zipfile
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from xres.errors import XresError
from xres.eval.bootstrap import DEFAULT_RESAMPLES, DEFAULT_SEED
from xres.eval.results import run_results
from xres.store import PairRow, RunStore, resolve_run

INLOC_TABLE = "inloc_rows"
BASELINE_SUFFIXES = (".txt", ".npy")


def checkpoint_label(manifest: dict) -> str:
    """The checkpoint's base name (from the run's options), or ``<method> (no checkpoint)``."""
    options = manifest.get("options") or {}
    config = manifest.get("method_config") or {}
    path = options.get("checkpoint") or config.get("checkpoint")
    if path:
        return Path(str(path)).name
    return f"{manifest.get('method', '?')} (no checkpoint)"


def _listing(values: Sequence, limit: int = 12) -> str:
    values = [str(v) for v in values]
    shown = ", ".join(values[:limit])
    return shown + (f", ... ({len(values) - limit} more)" if len(values) > limit else "")


@dataclass
class RunData:
    """One run's rows and summary (see :func:`xres.eval.metrics.summarise`)."""

    name: str
    folder: Path
    manifest: dict
    rows: list[PairRow]
    summary: list[dict]
    optimal: dict[str, int | None]
    results: dict = field(default_factory=dict)  # pairs, common_pairs, bootstrap, ...

    @property
    def dataset(self) -> str:
        return str(self.manifest.get("dataset", "?"))

    @property
    def bootstrap(self) -> dict | None:
        return self.results.get("bootstrap")

    @property
    def common_pairs(self) -> dict | None:
        return self.results.get("common_pairs")

    @property
    def checkpoint(self) -> str:
        return checkpoint_label(self.manifest)

    @property
    def protocol(self) -> str:
        """``xres`` or ``official`` (runs made before xres stored it: ``xres``)."""
        return str(self.manifest.get("protocol") or "xres")

    @property
    def pairs(self) -> list[str]:
        return sorted({r.pair for r in self.rows})

    @property
    def n_pairs(self) -> int:
        return len(self.pairs)

    @property
    def resolutions(self) -> list[int]:
        return [s["resolution"] for s in self.summary]

    def at(self, resolution: int) -> dict:
        """The summary of one resolution (XresError listing the run's resolutions)."""
        if resolution is None:  # the run's X was asked for, and it has none
            raise XresError(
                f"run {self.name} has no optimal X: no resolution has every "
                f"selected pair ok; name a resolution (one of "
                f"{_listing(self.finished())}); 'xres report {self.folder} "
                f"--common-pairs' gives the X of the pairs every resolution has"
            )
        for s in self.summary:
            if s["resolution"] == int(resolution):
                return s
        raise XresError(
            f"resolution {resolution} is not in run {self.name}; it has "
            f"{_listing(self.resolutions)}"
        )

    def finished(self) -> list[int]:
        """Resolutions with at least one ok pair."""
        return [s["resolution"] for s in self.summary if s["n_ok"]]

    def row(self, resolution: int, pair: str) -> PairRow:
        self.at(resolution)
        for r in self.rows:
            if r.resolution == int(resolution) and r.pair == pair:
                return r
        raise XresError(
            f"pair {pair!r} is not in run {self.name} at {resolution} px; it has "
            f"{_listing(sorted({r.pair for r in self.rows if r.resolution == int(resolution)}))}"
        )


def has_inloc_rows(store: RunStore) -> bool:
    try:
        found = store.conn.execute(
            "SELECT name FROM sqlite_master WHERE type='table' AND name=?", (INLOC_TABLE,)
        ).fetchone()
        return (
            bool(found)
            and store.conn.execute(f"SELECT COUNT(*) FROM {INLOC_TABLE}").fetchone()[0] > 0
        )
    except sqlite3.Error:
        return False


def run_from_store(
    store: RunStore,
    common_pairs: bool = False,
    bootstrap: int = DEFAULT_RESAMPLES,
    seed: int = DEFAULT_SEED,
) -> RunData:
    """The RunData of an open store (XresError when it has no finished pair); areas over
    the common pairs with ``common_pairs``, ``bootstrap`` resamples (0: none)."""
    rows = store.rows()
    name = store.folder.name
    ok = [r for r in rows if r.status == "ok"]
    if not ok:
        counts = {s: sum(r.status == s for r in rows) for s in ("failed", "oom")}
        if rows:
            reasons = sorted({(r.reason or r.status)[:60] for r in rows})
            detail = (
                f"{len(rows)} row(s): {counts['failed']} failed, {counts['oom']} out of "
                f"memory (e.g. {reasons[0]!r})"
            )
            statuses = ",".join(s for s in ("oom", "failed") if counts[s])
            how = (
                f"a plain resume keeps these rows: compute them again with 'xres sweep "
                f"--resume {store.folder} --retry {statuses}'"
            )
        else:
            detail = "no rows at all"
            how = f"resume it with 'xres sweep --resume {store.folder}'"
        raise XresError(f"run {name} ({store.folder}) has no finished pair: {detail}; {how}")
    manifest = store.manifest
    results = run_results(rows, manifest, common_pairs, bootstrap, seed)
    return RunData(
        name, store.folder, manifest, rows, results["resolutions"], results["optimal"], results
    )


def load_run(
    path: str | Path,
    common_pairs: bool = False,
    bootstrap: int = DEFAULT_RESAMPLES,
    seed: int = DEFAULT_SEED,
) -> RunData:
    """Read a run (folder or results.sqlite) for the HPatches figures."""
    with RunStore.open(path, readonly=True) as store:
        return run_from_store(store, common_pairs, bootstrap, seed)


# -- InLoc -------------------------------------------------------------------------------
@dataclass
class InLocRunData:
    """One InLoc run scored per resolution (:class:`xres.eval.inloc_score.InLocScore`)."""

    name: str
    folder: Path
    manifest: dict
    scores: dict[int, object]
    gt: Path
    n_stored: dict[int, int] = field(default_factory=dict)

    @property
    def dataset(self) -> str:
        return str(self.manifest.get("dataset", "inloc"))

    @property
    def checkpoint(self) -> str:
        return checkpoint_label(self.manifest)

    @property
    def n_queries(self) -> int:
        """Ground-truth queries the percentages are over."""
        first = next(iter(self.scores.values()))
        return int(first.counts.get("both", sum(first.counts.values())))

    @property
    def resolutions(self) -> list[int]:
        return sorted(self.scores)


def inloc_gt_path(store: RunStore, gt: str | Path | None) -> Path:
    """The ground truth to score a run with: ``gt`` or the one its sweep was given."""
    if gt is not None:
        path = Path(gt).expanduser()
        if not path.is_file():
            raise FileNotFoundError(f"InLoc ground truth not found: {path}")
        return path
    stored = (store.manifest.get("options") or {}).get("gt")
    if stored and Path(stored).is_file():
        return Path(stored)
    where = f" (its sweep named {stored}, which is not there)" if stored else ""
    raise XresError(
        f"InLoc run {store.folder.name} cannot be scored without a ground "
        f"truth{where}; pass --inloc-gt GT.mat (DUC1_RefList / DUC2_RefList)"
    )


def inloc_from_store(store: RunStore, gt: str | Path | None) -> InLocRunData:
    """Score an open store's ``inloc_rows`` (XresError when no query was localised)."""
    from xres.eval import inloc_sweep

    rows = inloc_sweep.read_rows(store)
    if not any(r.status == "ok" for r in rows):
        counts = {s: sum(r.status == s for r in rows) for s in ("failed", "oom")}
        raise XresError(
            f"InLoc run {store.folder.name} has no finished query: {len(rows)} "
            f"row(s), {counts['failed']} failed, {counts['oom']} out of memory; "
            + (
                f"a plain resume keeps these rows: compute them again with 'xres "
                f"sweep --resume {store.folder} --retry oom,failed'"
                if rows
                else f"resume it with 'xres sweep --resume {store.folder}'"
            )
        )
    gt_path = inloc_gt_path(store, gt)
    scores = inloc_sweep.score_store(store, gt_path)
    n_stored = {r: sum(x.resolution == r for x in rows) for r in scores}
    return InLocRunData(store.folder.name, store.folder, store.manifest, scores, gt_path, n_stored)


def load_inloc_run(path: str | Path, gt: str | Path | None = None) -> InLocRunData:
    with RunStore.open(path, readonly=True) as store:
        return inloc_from_store(store, gt)


@dataclass
class Baseline:
    """A published result: its label, file, and data (MMA curves or an InLoc score)."""

    label: str
    path: Path
    data: object


def parse_labelled(spec: str) -> tuple[Path, str]:
    """``FILE[:LABEL]`` -> (path, label); the label defaults to the file's stem."""
    spec = str(spec)
    if not Path(spec).expanduser().exists() and ":" in spec:
        head, _, label = spec.rpartition(":")
        if head and label:
            return Path(head).expanduser(), label
    path = Path(spec).expanduser()
    return path, path.stem


def baseline_files(
    specs: Iterable[str],
    dirs: Iterable[str | Path] = (),
    suffixes: Sequence[str] = BASELINE_SUFFIXES,
) -> tuple[list[tuple[Path, str]], list[Path]]:
    """The (path, label) of every ``--baseline`` and of every file of each folder with one
    of ``suffixes``; also the folder files left out (other suffixes)."""
    chosen = [parse_labelled(s) for s in specs]
    skipped: list[Path] = []
    for d in dirs:
        d = Path(d).expanduser()
        if not d.is_dir():
            raise NotADirectoryError(f"baseline folder not found: {d}")
        files = sorted(p for p in d.iterdir() if p.is_file() and not p.name.startswith("."))
        found = [(p, p.stem) for p in files if p.suffix in suffixes]
        if not found:
            raise XresError(
                f"baseline folder {d} has no {' or '.join(suffixes)} file; give "
                f"the cache-top folder of the official release"
            )
        chosen += found
        skipped += [p for p in files if p.suffix not in suffixes]
    labels = [label for _, label in chosen]
    twice = sorted({lb for lb in labels if labels.count(lb) > 1})
    if twice:
        raise XresError(
            f"baseline label(s) {', '.join(twice)} given twice; name them with FILE:LABEL"
        )
    return chosen, skipped


def load_baselines(
    specs: Iterable[str], dirs: Iterable[str | Path] = ()
) -> tuple[list[Baseline], list[Path]]:
    """Published HPatches MMA curves (``xres.eval.baselines.read_baseline``), and the
    folder files that were left out."""
    from xres.eval.baselines import read_baseline

    files, skipped = baseline_files(specs, dirs)
    return [Baseline(label, path, read_baseline(path)) for path, label in files], skipped


def load_inloc_baselines(specs: Iterable[str], gt: str | Path) -> list[Baseline]:
    """Published InLoc ImgList .mat files scored against ``gt`` (InLocScore each)."""
    from xres.data.inloc import read_ground_truth
    from xres.eval.inloc_score import score_file

    gt_map = read_ground_truth(gt)
    files, _ = baseline_files(specs)
    return [Baseline(label, path, score_file(path, gt_map)) for path, label in files]


def pick_resolutions(run: RunData, wanted: Sequence[int] | None) -> list[int]:
    """``wanted`` (each must be in the run) or the default: the optimal X and the lowest."""
    if wanted:
        for r in wanted:
            if not run.at(r)["n_ok"]:
                raise XresError(
                    f"resolution {r} of run {run.name} has no finished pair; "
                    f"finished: {_listing(run.finished())}"
                )
        return [int(r) for r in wanted]
    finished = run.finished()
    chosen = [finished[0]]
    x = run.optimal.get("overall")
    if x is not None and x not in chosen:
        chosen.append(x)
    return sorted(chosen)


def parse_ints(spec: str, option: str = "--resolutions") -> list[int]:
    """``"1600,3000"`` -> [1600, 3000] (XresError otherwise)."""
    try:
        values = [int(v) for v in str(spec).replace(" ", "").split(",") if v]
    except ValueError:
        raise XresError(
            f"{option} must be integers separated by commas, like 1600,3000; got {spec!r}"
        ) from None
    if not values:
        raise XresError(f"{option} is empty; give e.g. {option} 1600,3000")
    return values


def parse_pairs(spec: str | Iterable[str]) -> list[str]:
    items = [spec] if isinstance(spec, str) else list(spec)
    return [p.strip() for item in items for p in str(item).split(",") if p.strip()]


def pair_images(run: RunData, pair: str):
    """(image_A, image_B, H) of a run's pair, from the dataset folder in its manifest."""
    from xres.data.hpatches import HPatches

    info = run.manifest.get("dataset_info") or {}
    root = info.get("root") or (run.manifest.get("options") or {}).get("root")
    if not root:
        raise XresError(f"run {run.name} does not record its dataset folder; cannot draw {pair}")
    seq = pair.split("/")[0]
    try:
        found = [p for p in HPatches(root, sequences=[seq]).pairs() if p.name == pair]
    except (XresError, FileNotFoundError) as exc:
        raise XresError(f"the images of {pair} are not readable under {root} ({exc})") from None
    if not found:
        raise XresError(f"the images of {pair} are not under {root}")
    return found[0].load()


def load_matches(run: RunData, row: PairRow) -> tuple[np.ndarray, np.ndarray]:
    """(keypoints_A, keypoints_B) a sweep saved with ``--save-matches``."""
    if not row.matches_path:
        raise XresError(
            f"run {run.name} has no saved matches for {row.pair} at "
            f"{row.resolution} px (status {row.status}); rerun the sweep with "
            f"--save-matches to draw them"
        )
    path = resolve_run(run.folder) / row.matches_path
    if not path.is_file():
        raise FileNotFoundError(f"saved matches not found: {path}")
    try:
        with np.load(path, allow_pickle=False) as data:
            kA = np.asarray(data["keypoints_A"], float).reshape(-1, 2)
            kB = np.asarray(data["keypoints_B"], float).reshape(-1, 2)
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as exc:
        raise XresError(
            f"saved matches {path} are damaged ({type(exc).__name__}); rerun the "
            f"sweep with --save-matches into a new run"
        ) from None
    if len(kA) != len(kB) or not (np.isfinite(kA).all() and np.isfinite(kB).all()):
        raise XresError(
            f"saved matches {path} are damaged (unequal lengths or non-finite coordinates)"
        )
    return kA, kB
