"""The resolution sweep: every (resolution, pair) is matched, scored and stored at once.

:func:`run_sweep` loops resolutions (outer) x pairs (inner). For each key not yet in the
store it loads the pair, runs ``method.match`` (timed: ``seconds`` is the match alone, without
image loading), counts correct matches at 1..10 px (:mod:`xres.eval.metrics`), optionally
writes the matches as npz, and commits the row before the next pair. Hence a sweep killed at
any moment resumes with the same call and ends with exactly one row per key.

- A pair whose image or homography is missing/corrupt, or whose loading or matching raises
  any other error (OpenCV's included), is stored as ``failed`` with the reason; the sweep
  goes on, and a resume does not retry it.
- Out of memory (MemoryError, torch.cuda.OutOfMemoryError, a RuntimeError saying "out of
  memory" / "can't allocate memory", OpenCV's "Insufficient memory") stores that pair and
  the remaining pairs of that resolution as ``oom`` (without trying them) and goes on with
  the next resolution.
- The matches are scaled by the run's ``protocol`` (:mod:`xres.eval.protocol`) before they
  are scored and saved; each ok row also gets the corner error of the RANSAC homography
  estimated from them (``h_error``, :mod:`xres.eval.homography`).
- Before the first timed pair a method with ``warm_up()`` runs it once, untimed
  (:func:`warm_up`): the first call in a process pays for the device's start-up.
- Peak memory per pair (``peak_mem_bytes``): on CUDA, ``torch.cuda.max_memory_allocated``
  during the pair (absolute: it includes the model's weights), summed over the CUDA
  devices of a split (``--devices``); on CPU, the growth of the
  process resident set (RSS sampled every 2 ms from ``/proc/self/statm``) over its value
  just before the pair, plus what the method held for the pair from the one before (its
  ``held_bytes``: XRCNet's coarse correlation buffer, ``xres.model.workspace``); None where
  neither can be measured.
"""

from __future__ import annotations

import os
import threading
import time
from collections.abc import Callable, Collection, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from xres.data.base import Pair, image_1_key
from xres.errors import XresError
from xres.eval.homography import homography_error
from xres.eval.metrics import correct_counts
from xres.eval.prefetch import Loaded, Prefetcher
from xres.eval.protocol import DEFAULT_PROTOCOL, apply_protocol
from xres.store import PairRow, RunStore

if TYPE_CHECKING:
    from xres.data.base import Dataset
    from xres.eval.inloc_sweep import InLocSweepResult
    from xres.methods.base import Method

STRIDE = 16
CPU_RESOLUTIONS = (320, 480, 640)
GPU_RANGE = (720, 3840, 200)
PEAK_MEMORY_DOC = {
    "cuda": "torch.cuda.max_memory_allocated during the pair (includes the model), summed "
    "over the process's CUDA devices",
    "cpu": "growth of the process RSS during the pair over its value before it "
    "(sampled every 2 ms from /proc/self/statm), plus the bytes the method held for it "
    "from the pair before (the coarse correlation's buffer)",
}


# -- resolutions -------------------------------------------------------------------------
def parse_resolutions(
    minimum: int | None = None,
    maximum: int | None = None,
    step: int | None = None,
    resolutions: str | Sequence[int] | None = None,
    device: str = "cpu",
) -> tuple[list[int], list[str]]:
    """The sorted, de-duplicated resolutions (multiples of 16) to sweep, and notes.

    ``resolutions`` (``"1600,3000"`` or a list) or a ``minimum..maximum`` range by ``step``.
    With none given: 320, 480, 640 on CPU, and 720..3840 by 200 on CUDA.
    """
    ranged = any(v is not None for v in (minimum, maximum, step))
    if resolutions is not None and ranged:
        raise XresError("give either --resolutions or --min/--max/--step, not both")
    if resolutions is not None:
        if isinstance(resolutions, str):
            try:
                wanted = [int(r) for r in resolutions.replace(" ", "").split(",") if r]
            except ValueError:
                raise XresError(
                    f"--resolutions must be integers separated by commas, like "
                    f"1600,3000; got {resolutions!r}"
                ) from None
        else:
            wanted = [int(r) for r in resolutions]
        if not wanted:
            raise XresError("--resolutions is empty; give e.g. --resolutions 1600,3000")
    elif ranged or not device.startswith("cpu"):
        lo = GPU_RANGE[0] if minimum is None else int(minimum)
        hi = GPU_RANGE[1] if maximum is None else int(maximum)
        st = GPU_RANGE[2] if step is None else int(step)
        if st <= 0:
            raise XresError(f"--step must be positive, got {st}")
        if lo > hi:
            raise XresError(f"--min ({lo}) is larger than --max ({hi}); swap them")
        wanted = list(range(lo, hi + 1, st))
    else:
        wanted = list(CPU_RESOLUTIONS)
    too_small = [r for r in wanted if r < STRIDE]
    if too_small:
        raise XresError(f"resolutions must be at least {STRIDE} px, got {too_small[0]}")
    notes = []
    rounded = [r // STRIDE * STRIDE for r in wanted]
    changed = [f"{a}->{b}" for a, b in zip(wanted, rounded) if a != b]
    if changed:
        notes.append(
            f"resolutions are multiples of {STRIDE} (the resize floors each side): "
            f"{', '.join(changed)}"
        )
    out = sorted(set(rounded))
    if len(out) < len(rounded):
        notes.append(
            f"duplicate resolutions after rounding were dropped: sweeping "
            f"{', '.join(map(str, out))}"
        )
    return out, notes


RETRY_STATUSES = ("oom", "failed")


def parse_retry(spec: str | None) -> tuple[str, ...]:
    """``--retry oom,failed`` -> ("oom", "failed"); ``None`` -> ()."""
    if spec is None:
        return ()
    wanted = [s.strip().lower() for s in str(spec).split(",") if s.strip()]
    if "ok" in wanted:
        raise XresError(
            "--retry recomputes rows that have no result (oom, failed); ok rows "
            "are results: to recompute them start a new run with --run NEWNAME"
        )
    bad = [s for s in wanted if s not in RETRY_STATUSES]
    if bad or not wanted:
        raise XresError(
            f"--retry takes oom and/or failed separated by commas, like "
            f"--retry oom,failed; got {spec!r}"
        )
    return tuple(dict.fromkeys(wanted))


# -- memory ------------------------------------------------------------------------------
class _RssSampler:
    """Peak RSS growth of this process while the context is open (Linux /proc)."""

    def __init__(self, interval: float = 0.002):
        self.interval = interval
        self.page = os.sysconf("SC_PAGE_SIZE") if hasattr(os, "sysconf") else 4096
        self.available = os.path.exists("/proc/self/statm")
        self.peak_growth: int | None = None

    def _rss(self) -> int:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * self.page

    def __enter__(self):
        if not self.available:
            return self
        self._stop = threading.Event()
        self._base = self._rss()
        self._peak = self._base
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()
        return self

    def _run(self):
        while not self._stop.wait(self.interval):
            self._peak = max(self._peak, self._rss())

    def __exit__(self, *exc):
        if self.available:
            self._stop.set()
            self._thread.join()
            self._peak = max(self._peak, self._rss())
            self.peak_growth = self._peak - self._base
        return False


def _cuda_devices(device: str | Sequence[str]) -> list[str]:
    items = device.split(",") if isinstance(device, str) else [str(d) for d in device]
    cuda = [item.strip().split("#")[0] for item in items if item.strip().startswith("cuda")]
    return list(dict.fromkeys(cuda))


@contextmanager
def measure_peak(device: str | Sequence[str], held: int = 0) -> Iterator[list[int | None]]:
    """Yields a one-item list that holds the peak memory in bytes (or None) afterwards.

    ``device``: one device or several (``cuda:0,cuda:1``, a model split): with CUDA devices,
    the sum over them of each one's peak allocated memory; without, the RSS growth, plus
    ``held``: bytes already resident that the work reuses (a method's ``held_bytes``, the
    buffer kept from the last pair), so that a pair's peak does not depend on whether a
    pair before it left its buffer behind."""
    result: list[int | None] = [None]
    cuda = _cuda_devices(device)
    if cuda:
        import torch

        for name in cuda:
            torch.cuda.reset_peak_memory_stats(name)
        try:
            yield result
        finally:
            result[0] = sum(int(torch.cuda.max_memory_allocated(name)) for name in cuda)
    else:
        with _RssSampler() as sampler:
            yield result
        result[0] = None if sampler.peak_growth is None else sampler.peak_growth + held


def is_oom(exc: BaseException) -> bool:
    """Whether ``exc`` is an out-of-memory error (CPU or CUDA)."""
    if isinstance(exc, MemoryError):
        return True
    import torch

    if isinstance(exc, torch.cuda.OutOfMemoryError):
        return True
    text = str(exc).lower()
    if type(exc).__name__ == "error" and "insufficient memory" in text:  # cv2.error
        return True
    return isinstance(exc, RuntimeError) and (
        "out of memory" in text or "can't allocate memory" in text
    )


def _free_memory(device: str) -> None:
    import gc

    gc.collect()
    if _cuda_devices(device):
        import torch

        torch.cuda.empty_cache()


# -- the sweep ---------------------------------------------------------------------------
def matches_relpath(resolution: int, pair_name: str) -> str:
    """Where ``--save-matches`` writes a pair's npz, relative to the run folder."""
    return f"matches/{resolution}/{pair_name}.npz"


def evaluate_pair(
    method: Method,
    pair: Pair,
    resolution: int,
    top: int,
    device: str,
    run_folder: Path | None = None,
    protocol: str = DEFAULT_PROTOCOL,
) -> PairRow:
    """Match and score one pair at one resolution; load/method errors become ``failed``.

    Out-of-memory errors propagate (the caller decides for the whole resolution).
    """
    try:
        loaded = Loaded(value=load_pair(method, pair, resolution))
    except Exception as exc:  # noqa: BLE001 - any error of one pair is that pair's row
        loaded = Loaded(error=exc)
    return score_pair(method, pair, loaded, resolution, top, device, run_folder, protocol)


def load_pair(method, pair: Pair, resolution: int) -> tuple:
    """What the loader thread does for a pair: read it (images and homography) and, for a
    method with ``prepare_inputs``, make its network inputs (the resize)."""
    image_A, image_B, H = pair.load()
    prepare = getattr(method, "prepare_inputs", None)
    prepared = prepare(image_A, image_B, resolution) if prepare is not None else None
    return image_A, image_B, H, prepared


def score_pair(
    method,
    pair: Pair,
    loaded: Loaded,
    resolution: int,
    top: int,
    device: str,
    run_folder: Path | None = None,
    protocol: str = DEFAULT_PROTOCOL,
    reuse: bool = False,
) -> PairRow:
    """Match and score one loaded pair (:func:`load_pair`'s outcome: an error in loading is
    the pair's ``failed`` row). ``reuse``: image A's features are kept for the next pair
    of the same image 1, for a method that ``reuses_features``.

    Out-of-memory errors propagate (the caller decides for the whole resolution).
    """
    base = {"resolution": resolution, "pair": pair.name, "split": pair.split}
    if loaded.error is not None:
        if is_oom(loaded.error) or not isinstance(loaded.error, Exception):
            raise loaded.error
        return PairRow(**base, status="failed", reason=_reason(loaded.error))
    image_A, image_B, H, prepared = loaded.value
    extra = {}
    if prepared is not None:
        extra["prepared"] = prepared
    if reuse and getattr(method, "reuses_features", False):
        extra["reuse_A"] = image_1_key(pair)
    try:
        with measure_peak(device, getattr(method, "held_bytes", 0)) as peak:
            start = time.perf_counter()
            matches = method.match(image_A, image_B, resolution, top, **extra)
            seconds = time.perf_counter() - start
    except Exception as exc:  # noqa: BLE001 - any error of one pair is that pair's row
        if is_oom(exc):
            raise
        return PairRow(**base, status="failed", reason=_reason(exc))
    kA = np.asarray(matches.keypoints_A, dtype=np.float64).reshape(-1, 2)[:top]
    kB = np.asarray(matches.keypoints_B, dtype=np.float64).reshape(-1, 2)[:top]
    kA = apply_protocol(protocol, kA, image_A.shape[:2], resolution)
    kB = apply_protocol(protocol, kB, image_B.shape[:2], resolution)
    h_error = homography_error(kA, kB, H, width=image_A.shape[1], height=image_A.shape[0])
    rel = None
    if run_folder is not None:
        rel = matches_relpath(resolution, pair.name)
        path = run_folder / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.stem + ".tmp.npz")
        np.savez(
            tmp,
            keypoints_A=kA,
            keypoints_B=kB,
            scores=np.asarray(matches.scores, dtype=np.float64)[:top],
        )
        os.replace(tmp, path)
    return PairRow(
        **base,
        status="ok",
        n_matches=len(kA),
        correct=correct_counts(kA, kB, H),
        seconds=seconds,
        peak_mem_bytes=peak[0],
        matches_path=rel,
        h_error=h_error,
    )


def by_reference(pairs: Sequence[Pair]) -> list[Pair]:
    """The pairs grouped by image 1 (in the order each image 1 first comes), each group in
    its own order: consecutive pairs share image 1, so its features are computed once. The
    rows stored do not depend on the order (one row per key)."""
    groups: dict[str, list[Pair]] = {}
    for pair in pairs:
        groups.setdefault(image_1_key(pair), []).append(pair)
    return [pair for group in groups.values() for pair in group]


def _reason(exc: BaseException) -> str:
    return " ".join(f"{type(exc).__name__}: {exc}".split())[:500]


def warm_up(method: Method, note: Callable[[str], None] | None = None) -> None:
    """One untimed match of the method's own small pair (``method.warm_up()``, where it has
    one), so that no stored time includes the process's start-up on a device (CUDA context,
    cuBLAS/cuDNN handles, first-use kernel choice); once per process and method.

    A warm-up that fails (damaged weights, out of memory) stops nothing: the pairs then fail
    and are recorded with their own reason, as without a warm-up."""
    if getattr(method, "_xres_warmed", False) or not hasattr(method, "warm_up"):
        return
    try:
        method.warm_up()
    except Exception as exc:  # noqa: BLE001 - the pairs record the error as theirs
        if note is not None:
            note(
                f"the untimed warm-up match failed ({_reason(exc)}); the first pair's time "
                f"includes the start-up"
            )
        return
    try:
        method._xres_warmed = True
    except AttributeError:  # a method that takes no attributes warms up again next call
        pass


def run_sweep(
    store: RunStore,
    method: Method,
    pairs: Sequence[Pair],
    resolutions: Sequence[int],
    top: int,
    device: str = "cpu",
    save_matches: bool = False,
    advance: Callable[..., None] | None = None,
    note: Callable[[str], None] | None = None,
    only: Collection[tuple[int, str]] | None = None,
    matches_folder: Path | None = None,
    protocol: str = DEFAULT_PROTOCOL,
    reuse_features: bool = True,
) -> dict:
    """Run the missing (resolution, pair) keys into ``store``.

    Each resolution's pairs are grouped by image 1 (:func:`by_reference`) and loaded one
    ahead by a thread (:class:`xres.eval.prefetch.Prefetcher`); the seconds spent waiting for
    it are added to the store's costs (``store.add_cost``). ``reuse_features`` (default):
    image 1's features are computed once per group, for a method that ``reuses_features``
    (the same rows as without).

    Args:
        protocol: ``xres`` or ``official`` (:mod:`xres.eval.protocol`).
        advance: progress callback ``advance(n=1, label=None)`` (``xres.console.progress``).
        note: called with a message for the user (e.g. an out-of-memory resolution).
        only: just these ``(resolution, pair name)`` keys (a rank's share, see
            :mod:`xres.distributed`); None: every key.
        matches_folder: the run folder ``--save-matches`` writes into (default: the
            store's; a rank's shard store gives the run's).

    Returns:
        counts: ``{"skipped": already stored, "ok", "failed", "oom"}`` for this call.
    """
    advance = advance or (lambda n=1, label=None: None)
    note = note or (lambda message: None)
    done = store.done_keys()
    counts = {"skipped": 0, "ok": 0, "failed": 0, "oom": 0}
    wanted = {r: [p for p in pairs if only is None or (r, p.name) in only] for r in resolutions}
    skipped = sum((r, p.name) in done for r in resolutions for p in wanted[r])
    if skipped:
        counts["skipped"] = skipped
        advance(skipped, f"resuming: {skipped} stored")
    folder = (Path(matches_folder or store.folder)) if save_matches else None
    if any((r, p.name) not in done for r in resolutions for p in wanted[r]):
        warm_up(method, note)
    for resolution in resolutions:
        todo = [p for p in wanted[resolution] if (resolution, p.name) not in done]
        if reuse_features:
            todo = by_reference(todo)
        if not todo:
            continue
        loader = Prefetcher(todo, lambda pair, r=resolution: load_pair(method, pair, r))
        try:
            with loader:
                _run_resolution(
                    _Sweep(store, method, top, device, folder, protocol, reuse_features),
                    loader,
                    todo,
                    resolution,
                    counts,
                    advance,
                    note,
                )
        finally:
            forget = getattr(method, "forget_features", None)
            if forget is not None:
                forget()
        store.add_cost(resolution, load_wait_s=loader.waited)
    return counts


@dataclass(frozen=True)
class _Sweep:
    """What every pair of a :func:`run_sweep` call is scored with, and where it goes."""

    store: RunStore
    method: Method
    top: int
    device: str
    folder: Path | None  # where matches are saved (None: not saved)
    protocol: str
    reuse: bool


def _run_resolution(
    sweep: _Sweep,
    loader: Prefetcher,
    todo: Sequence[Pair],
    resolution: int,
    counts: dict,
    advance: Callable[..., None],
    note: Callable[[str], None],
) -> None:
    """The pairs ``todo`` of one resolution, loaded one ahead by ``loader``, into the
    sweep's store."""
    store, device = sweep.store, sweep.device
    for index, (pair, loaded, _) in enumerate(loader):
        label = f"{resolution} px {pair.name}"
        try:
            row = score_pair(
                sweep.method,
                pair,
                loaded,
                resolution,
                sweep.top,
                device,
                sweep.folder,
                sweep.protocol,
                sweep.reuse,
            )
        except Exception as exc:  # only out-of-memory is handled here; others re-raised
            if not is_oom(exc):
                raise
            _free_memory(device)
            reason = _reason(exc)
            note(
                f"{resolution} px: out of memory at {pair.name}; the remaining "
                f"{len(todo) - index - 1} pair(s) of this resolution are recorded as "
                f"'oom' and the sweep goes on"
            )
            store.add_row(
                PairRow(
                    resolution=resolution,
                    pair=pair.name,
                    split=pair.split,
                    status="oom",
                    reason=reason,
                )
            )
            for rest in todo[index + 1 :]:
                store.add_row(
                    PairRow(
                        resolution=resolution,
                        pair=rest.name,
                        split=rest.split,
                        status="oom",
                        reason=f"not tried: out of memory at {pair.name}",
                    )
                )
            counts["oom"] += len(todo) - index
            advance(len(todo) - index, label)
            return
        store.add_row(row)
        counts[row.status] += 1
        advance(1, label)


# -- setting a sweep up (used by ``xres sweep``) ----------------------------------------------
def resolve_device(spec: str | None, method: str = "xrcnet") -> str:
    """``cpu`` stays ``cpu`` (torch is not imported); others via :func:`xres.devices.parse_device`.

    SIFT always runs on the CPU.
    """
    spec = (spec or "cpu").strip().lower()
    if spec == "cpu" or method == "sift":
        return "cpu"
    from xres.devices import parse_device

    return str(parse_device(spec))


def recorded_device(devices: str | Sequence[str]) -> str:
    """What a run records as its device (an identity key): the kind of the devices it runs
    on, not their spelling or number. ``cuda``, ``cuda:0``, ``cuda:3`` -> ``cuda``; ``cpu``
    -> ``cpu``; a model split over both kinds (``cpu,cuda:0``) -> ``cpu+cuda``. So a
    default single-GPU run resumes under torchrun, with ``--devices``, or on another GPU."""
    items = devices.split(",") if isinstance(devices, str) else [str(d) for d in devices]
    kinds = sorted(
        {item.strip().lower().split(":")[0].split("#")[0] for item in items if item.strip()}
    )
    return "+".join(kinds) or "cpu"


def open_sweep_dataset(params: dict) -> Dataset:
    """The dataset of the sweep options (``dataset``, ``root``, ``sequences``, ...)."""
    from xres.data.base import open_dataset

    name = params["dataset"]
    if name == "hpatches":
        if params.get("root") is None:
            raise XresError(
                "--dataset hpatches needs --root (the hpatches-sequences-release "
                "folder or its parent)"
            )
        return open_dataset(
            "hpatches",
            root=params["root"],
            sequences=params.get("sequences") or None,
            image_list=params.get("image_list"),
        )
    if name == "synthetic":
        return open_dataset(
            "synthetic",
            root=params.get("root"),
            sequences=params.get("synth_sequences", 6),
            seed=params.get("seed", 0),
            size=params.get("synth_size", 640),
        )
    return open_dataset(name, root=params.get("root"))


def evaluation_settings(dataset: str) -> dict:
    """The fixed settings of the evaluation code that change a run's numbers (the manifest's
    ``evaluation``): InLoc's shortlist and query camera (the lifting, PnP and ranking the user
    chose are ``method_config["inloc_pipeline"]``), or the homography RANSAC of the others."""
    if dataset == "inloc":
        from xres.eval.inloc_sweep import SHORTLIST_TOP
        from xres.eval.pose import FOCAL_FULL, FULL_WIDTH

        return {
            "inloc": {
                "cutouts_per_query": SHORTLIST_TOP,
                "query_focal_px": FOCAL_FULL,
                "query_full_width_px": FULL_WIDTH,
            }
        }
    from xres.eval.homography import RANSAC

    return {"homography": dict(RANSAC)}


# What runs made before these identity keys existed were made with (the settings of that
# time, written out: a later change of the settings must not make old runs look alike).
_LEGACY_EVALUATION = {
    "inloc": {
        "inloc": {
            "pnp": {
                "max_error_full": 12.0,
                "min_inliers": 12,
                "seed": 0,
                "min_iterations": 1000,
                "max_iterations": 100000,
            },
            "cutouts_per_query": 10,
            "query_focal_px": 3136.0,
            "query_full_width_px": 4032,
            "lift": "XYZcut bilinear, points without depth dropped",
        }
    },
    # homography errors were not computed then; the rows it adds to such a run are computed
    # with these settings (the resolutions whose old rows lack them show no homography metric)
    "other": {
        "homography": {
            "estimator": "cv2.findHomography RANSAC",
            "reproj_threshold_px": 3.0,
            "max_iters": 10000,
            "confidence": 0.999,
            "corners": "(0,0) (W,0) (W,H) (0,H) of image 1, mean distance in image k",
        }
    },
}


def legacy_identity(dataset: str) -> dict:
    """The identity values a manifest of an older xres lacks (see ``xres.store``)."""
    evaluation = _LEGACY_EVALUATION["inloc" if dataset == "inloc" else "other"]
    return {"protocol": DEFAULT_PROTOCOL, "evaluation": evaluation}


def build_manifest(
    method: Method,
    dataset: str,
    fingerprint: str,
    dataset_info: dict,
    resolutions: Sequence[int],
    top: int,
    device: str,
    options: dict,
    save_matches: bool = False,
    pairs: Sequence[Pair] = (),
    protocol: str = DEFAULT_PROTOCOL,
) -> dict:
    """The run manifest (see :mod:`xres.store`). The checkpoint's path is left out of
    ``method_config`` when its sha256 is there (the same file elsewhere is the same run).
    ``pairs``: the selected pairs, stored as ``[[name, split], ...]`` (what a complete
    resolution has, :mod:`xres.eval.completeness`).
    ``device`` is the recorded kind (:func:`recorded_device`); a method with a precision
    rule (``half``) also gets its precision settings recorded (``precision``: fp16 or fp32
    correlation, TF32 off), beside ``method_config``'s ``precision``, which is an identity."""
    import datetime
    from importlib import metadata

    import xres

    config = dict(method.describe())
    if "checkpoint_sha256" in config:
        config.pop("checkpoint", None)
    try:
        torch_version = metadata.version("torch")
    except metadata.PackageNotFoundError:
        torch_version = None
    manifest = {
        "method": method.name,
        "method_config": config,
        "dataset": dataset,
        "dataset_fingerprint": fingerprint,
        "dataset_info": dataset_info,
        "resolutions": [int(r) for r in resolutions],
        "top": int(top),
        "device": device,
        "xres_version": xres.__version__,
        "torch_version": torch_version,
        "created": datetime.datetime.now().isoformat(timespec="seconds"),
        "peak_memory": PEAK_MEMORY_DOC["cuda" if "cuda" in device else "cpu"],
        "save_matches": bool(save_matches),
        "options": options,
        "pairs": [[p.name, p.split] for p in pairs],
        "protocol": protocol,
        "evaluation": evaluation_settings(dataset),
    }
    if hasattr(method, "half"):
        from xres.devices import precision_settings

        manifest["precision"] = precision_settings(bool(method.half))
    return manifest


def default_run_name(manifest: dict) -> str:
    """``<dataset>-<method>-<6 hex of the identity keys>``: same settings, same run.

    Identity keys added later enter the hash only where they differ from their legacy value,
    so an older run keeps its name (and is resumed by the same command)."""
    import hashlib
    import json

    from xres.store import IDENTITY_KEYS

    legacy = legacy_identity(str(manifest.get("dataset")))
    key = json.dumps(
        {
            k: manifest.get(k)
            for k in IDENTITY_KEYS
            if k not in legacy or manifest.get(k, legacy[k]) != legacy[k]
        },
        sort_keys=True,
    )
    return (
        f"{manifest['dataset']}-{manifest['method']}-{hashlib.sha256(key.encode()).hexdigest()[:6]}"
    )


def _inloc_module():
    """:mod:`xres.eval.inloc_sweep`, which always ships (``xres sweep`` still reaches it
    through this name)."""
    from xres.eval import inloc_sweep

    return inloc_sweep


def inloc_fingerprint(
    root: str | Path | None, shortlist: str | Path | None = None
) -> tuple[str, dict, str]:
    """(fingerprint, info, name) of an InLoc root and shortlist: a hash of the file names and
    sizes (:func:`xres.eval.inloc_sweep.dataset_fingerprint` of the root, then the
    shortlist's)."""
    from xres.data.base import fingerprint_files
    from xres.eval import inloc_sweep

    if root is None:
        raise XresError("--dataset inloc needs --root (the InLoc folder with query/ and database/)")
    if shortlist is None:
        raise XresError(
            "--dataset inloc needs --shortlist FILE (the ImgList .mat of each query's cutouts)"
        )
    root, shortlist = Path(root).expanduser(), Path(shortlist).expanduser()
    if not root.is_dir():
        raise FileNotFoundError(f"dataset folder not found: {root}")
    if not shortlist.is_file():
        raise FileNotFoundError(f"shortlist not found: {shortlist}")
    extra = f"inloc\t{shortlist.name}\t{shortlist.stat().st_size}"
    fingerprint = (
        inloc_sweep.dataset_fingerprint(root)
        + "-"
        + fingerprint_files(shortlist.parent, [shortlist], extra=extra)
    )
    return fingerprint, {"name": "inloc", "root": str(root), "shortlist": str(shortlist)}, "inloc"


def run_inloc(**kwargs: Any) -> InLocSweepResult:
    """Hand an InLoc sweep to ``xres.eval.inloc_sweep.run_inloc_sweep(**kwargs)`` (store,
    method, resolutions, root, shortlist, gt, top, progress)."""
    from xres.eval import inloc_sweep

    return inloc_sweep.run_inloc_sweep(**kwargs)
