"""A sweep from its settings to its store: dataset, method and manifest, the run's store
(new, resumed or refused), and one rank's part of a torchrun sweep.

Everything here is computed from a :class:`xres.config.SweepSettings`; the manifest (hence
the store's identity) comes from :func:`prepare` alone, so the same settings always give the
same identity values. Messages for the user go through a ``note(message)`` callback and
progress through a ``progress(total, label)`` context-manager factory (the CLI passes its
console's); nothing here prints.
"""

from __future__ import annotations

import uuid
from collections.abc import Callable, Sequence
from contextlib import nullcontext
from dataclasses import dataclass
from pathlib import Path

from xres.config import SweepSettings
from xres.data.base import Pair
from xres.devices import memory_budget_bytes
from xres.errors import XresError
from xres.eval import sweep as engine


def _quiet(message: str) -> None:
    pass


@dataclass
class RunTarget:
    """Where a sweep's rows go: a resumed store (``--resume``), or a run named ``run_name``
    (default: from the settings) under ``runs_dir``; ``retry``: statuses deleted first."""

    runs_dir: Path
    run_name: str | None = None
    resumed: object | None = None  # an open xres.store.RunStore
    retry: tuple[str, ...] = ()


@dataclass
class Prepared:
    """The dataset's pairs (empty for InLoc), the built method, the run's manifest, and the
    dataset files whose content the run fingerprints (None: not tracked)."""

    pairs: list[Pair]
    method: object
    manifest: dict
    content: tuple | None = None


@dataclass
class Finished:
    """What rank 0 of a torchrun sweep hands back: the run's store (open, complete) and, for
    InLoc, the collected result to print."""

    store: object
    inloc_result: object | None = None


class Interrupted(KeyboardInterrupt):
    """Ctrl-C during a sweep; ``folder`` keeps the rows stored so far."""

    def __init__(self, folder: Path):
        super().__init__(str(folder))
        self.folder = folder


def inloc_module():
    """:mod:`xres.eval.inloc_sweep` (imported on first use: InLoc needs scipy and poselib)."""
    from xres.eval import inloc_sweep

    return inloc_sweep


def inloc_pipeline(settings: SweepSettings):
    """The InLoc pipeline of the settings (dense SIFT backend resolved)."""
    return inloc_module().pipeline_from_options(settings.params())


def prepare(settings: SweepSettings, first=None, note: Callable[[str], None] = _quiet) -> Prepared:
    """The dataset, the method and the manifest of ``settings``; ``first``: a context
    manager the dataset is opened in (rank 0 first, under torchrun)."""
    from xres.methods.registry import build_method

    params = settings.params()
    content = None
    with first or nullcontext():
        if not settings.inloc:
            ds = engine.open_sweep_dataset(params)
            for message in ds.notes:
                note(message)
            pairs = ds.pairs()
            fingerprint, ds_info, ds_name = ds.fingerprint(), ds.info(), ds.name
            content = ds.content_files()
        else:
            fingerprint, ds_info, ds_name = engine.inloc_fingerprint(
                settings.root, settings.shortlist
            )
            from xres.data.inloc import read_shortlist

            read_shortlist(settings.shortlist)  # a bad one is refused before a run is made
            inloc_module().check_scan_folder(settings.root, inloc_pipeline(settings))
            pairs = []
    extra = {"devices": list(settings.rank_devices)} if settings.rank_devices else {}
    if settings.memory_budget_gb is not None:
        if settings.method != "xrcnet":
            raise XresError(
                f"--memory-budget is xrcnet's coarse-stage budget; method "
                f"{settings.method!r} does not take it"
            )
        extra["memory_budget"] = memory_budget_bytes(settings.memory_budget_gb)
    try:
        method = build_method(
            settings.method,
            checkpoint=settings.checkpoint,
            device=settings.compute_device,
            config=settings.config,
            **extra,
        )
    except TypeError as exc:
        if not extra or "devices" not in str(exc):
            raise
        raise XresError(
            f"method {settings.method!r} does not take several devices (--devices); use --device"
        ) from None
    manifest = engine.build_manifest(
        method,
        ds_name,
        fingerprint,
        ds_info,
        settings.resolutions,
        settings.top,
        settings.device_kind,
        settings.options(),
        settings.save_matches,
        pairs,
        settings.protocol,
    )
    if settings.inloc:  # the pipeline makes the numbers: part of the identity
        manifest["method_config"] = {
            **manifest["method_config"],
            "inloc_pipeline": inloc_pipeline(settings).describe(),
        }
    return Prepared(pairs, method, manifest, content)


def open_run(
    settings: SweepSettings,
    target: RunTarget,
    prepared: Prepared,
    note: Callable[[str], None] = _quiet,
):
    """The run's store (new, resumed, or refused), with the rows of shards left by a killed
    torchrun sweep merged into it and ``target.retry``'s rows deleted."""
    from xres import distributed
    from xres.store import RunStore

    manifest, resumed = prepared.manifest, target.resumed
    options = manifest["options"]
    if resumed is not None:
        store = resumed
        try:
            store.lock()
        except BaseException:
            store.close()
            raise
    else:
        name = target.run_name or engine.default_run_name(manifest)
        folder = Path(target.runs_dir) / name
        store, created = RunStore.open_for_writing(folder, manifest)
        if created:
            note(f"run: {folder} (new)")
    legacy = engine.legacy_identity(manifest["dataset"])
    try:
        store.check_compatible(manifest, legacy=legacy)
        if prepared.content is not None:
            store.check_files(*prepared.content)
        stored = store.manifest
        for key in legacy:  # a run of an older xres: record what it was made with
            if key not in stored:
                store.set_manifest(key, legacy[key])
        if stored.get("options") != options:
            store.set_manifest("options", options)
        if manifest.get("pairs") and not store.manifest.get("pairs"):
            store.set_manifest("pairs", manifest["pairs"])  # a run made before pairs were stored
        merged = distributed.merge_shards(store)
    except BaseException:
        store.close()
        raise
    if merged:
        note(f"run: merged {merged} row(s) from the shards of an interrupted torchrun sweep")
    if target.retry:
        table = "inloc_rows" if settings.inloc else "pair_rows"
        deleted = store.delete_rows(target.retry, table)
        detail = ", ".join(f"{n} {status}" for status, n in deleted.items())
        note(
            f"run: --retry {','.join(target.retry)}: {sum(deleted.values())} "
            f"row(s) deleted to be computed again ({detail})"
        )
    n_stored = len(done_keys(store, settings))
    if n_stored and resumed is None:
        note(f"run: {store.folder} (resuming: {n_stored} row(s) stored)")
    elif resumed is not None:
        note(f"run: {store.folder} (resuming with its stored settings: {n_stored} row(s) stored)")
    return store


def done_keys(store, settings: SweepSettings) -> set:
    """The (resolution, name) keys the run has rows for (InLoc: its queries)."""
    return inloc_module().done_keys(store) if settings.inloc else store.done_keys()


def job_names(settings: SweepSettings, pairs: Sequence[Pair]) -> list[str]:
    """The names of one resolution's jobs: the pairs, or InLoc's shortlisted queries."""
    if settings.inloc:
        from xres.data.inloc import read_shortlist

        module = inloc_module()
        return list(read_shortlist(settings.shortlist, top=module.SHORTLIST_TOP))
    return [p.name for p in pairs]


def sweep_into(
    store,
    settings: SweepSettings,
    matcher,
    pairs: Sequence[Pair],
    advance=None,
    progress=None,
    note: Callable[[str], None] = _quiet,
    only=None,
    matches_folder: Path | None = None,
    gt: Path | None = None,
    pipeline=None,
):
    """The sweep of ``settings`` into the open ``store`` (or a rank's shard): the pairs'
    rows (:func:`xres.eval.sweep.run_sweep`, progress through ``advance``; its counts), or
    for InLoc the queries' (``run_inloc`` with ``pipeline``, default the settings', and
    ``progress``; its result). ``only``: the jobs of a torchrun rank's share."""
    res_list = list(settings.resolutions)
    if settings.inloc:
        return engine.run_inloc(
            store=store,
            method=matcher,
            resolutions=res_list,
            root=settings.root,
            shortlist=settings.shortlist,
            gt=gt,
            top=settings.top,
            only=only,
            progress=progress,
            pipeline=pipeline or inloc_pipeline(settings),
            scan_cache_gb=settings.scan_cache_gb,
        )
    return engine.run_sweep(
        store,
        matcher,
        pairs,
        res_list,
        settings.top,
        settings.used_devices,
        settings.save_matches,
        advance=advance,
        note=note,
        only=only,
        matches_folder=matches_folder,
        protocol=settings.protocol,
    )


def run_distributed(
    group,
    settings: SweepSettings,
    target: RunTarget,
    note: Callable[[str], None] = _quiet,
    progress=None,
) -> Finished | None:
    """This rank's part of a torchrun sweep (see :mod:`xres.distributed`).

    Rank 0 opens the store, merges leftover shards and plans the jobs (balanced by expected
    cost), every rank runs its share into its shard, and rank 0 merges the shards and hands
    back the complete store (:class:`Finished`; the caller prints and closes it). Other
    ranks return None.

    Raises:
        XresError: a job is missing after the merge (no table from part of a run).
        Interrupted: Ctrl-C; the rows stored so far are kept (store closed).
    """
    from xres import distributed

    res_list = list(settings.resolutions)
    group.device = settings.used_devices  # for its log (the group itself needs no device)
    prepared = prepare(settings, first=group.main_first(), note=note)
    pairs, manifest = prepared.pairs, prepared.manifest
    matcher = distributed.with_test_hook(prepared.method, group.rank)
    table = inloc_module().TABLE if settings.inloc else "pair_rows"

    # rank 0: the store, leftover shards merged, and the plan; broadcast to every rank
    store = None

    def plan():
        nonlocal store
        store = open_run(settings, target, prepared, note)
        names = job_names(settings, pairs)
        done = done_keys(store, settings)
        keys = [(r, n) for r in res_list for n in names]
        jobs = [k for k in keys if k not in done]
        costs = distributed.expected_costs(
            res_list, distributed.measured_seconds(store.conn, table)
        )
        token = uuid.uuid4().hex[:12]
        distributed.write_marker(store.folder, token)  # every rank must see it (below)
        return {
            "folder": str(store.folder),
            "total": len(keys),
            "done": len(keys) - len(jobs),
            "names": names,
            "plan": distributed.assign_jobs(jobs, group.world_size, costs),
            "token": token,
        }

    payload = group.from_main(plan)
    group.token = payload["token"]
    folder = Path(payload["folder"])
    try:  # before any rank writes into the folder: is it the one rank 0 sees?
        distributed.check_shared_folder(group, folder, payload["token"])
    except XresError:
        if store is not None:
            store.close()
        raise
    log_path = group.open_log(folder)
    share = [tuple(k) for k in payload["plan"][group.rank]]

    def run(shard, only, advance):
        return sweep_into(
            shard,
            settings,
            matcher,
            pairs,
            advance=advance,
            progress=distributed.progress_factory(advance),
            note=lambda m: note(f"note: rank {group.rank}: {m}"),
            only=only,
            matches_folder=folder,
        )

    # every rank its share; rank 0 shows the group's progress, then merges the shards
    try:
        if not group.is_main:
            distributed.run_share(group, folder, manifest, share, run)
            return None
        label = f"{'InLoc' if settings.inloc else 'sweep'} ({group.world_size} ranks)"
        note(
            f"run: {group.world_size} ranks share {payload['total'] - payload['done']}"
            f" job(s); rank logs in {log_path.parent}"
        )
        progress = progress or distributed.progress_factory(lambda n=1, label=None: None)
        with progress(payload["total"], label) as bar:
            if payload["done"]:
                bar(payload["done"], f"resuming: {payload['done']} stored")
            poll = distributed.global_bar(group, bar, payload["done"], label)
            distributed.run_share(group, folder, manifest, share, run, on_progress=poll)
            group.wait_finished(poll)
    except KeyboardInterrupt:
        if store is not None:
            store.close()
        raise Interrupted(folder) from None
    merged = distributed.merge_shards(store)
    written = group.add("rows", 0)
    keys = [(r, n) for r in res_list for n in payload["names"]]
    missing = distributed.missing_rows(done_keys(store, settings), keys)
    if missing:  # no table and no X from a part of the run
        store.close()
        raise XresError(
            f"{len(missing)} of {len(keys)} job(s) are missing from {folder} "
            f"after the merge (the ranks stored {written} row(s), {merged} "
            f"reached it); rerun the same command to compute them"
        )
    if not settings.inloc:
        return Finished(store)
    from xres.data.inloc import read_ground_truth

    lists = dict.fromkeys(payload["names"])
    gt_map = read_ground_truth(settings.gt) if settings.gt is not None else None
    result = inloc_module().collect_result(
        store, res_list, lists, gt_map, computed=merged, skipped=payload["done"]
    )
    return Finished(store, result)


# -- what it will cost ------------------------------------------------------------------------
SPLIT_PROCESSES = (1, 2, 4, 8)


def estimate(settings: SweepSettings, prepared: Prepared, repeats: int = 1) -> dict:
    """The predicted cost of the sweep (:mod:`xres.eval.estimate`), calibrated on a few of
    its pairs (``calibration_pairs``, and ``level_pairs`` at the smaller resolution): the
    record a run stores (``estimate``), with ``split``: the seconds of the longest share on
    each of ``SPLIT_PROCESSES`` processes (GPUs).

    Raises:
        XresError: an InLoc sweep (not estimated), or every calibration pair failed.
    """
    from xres.eval import estimate as cost

    if settings.inloc or not prepared.pairs:
        raise XresError(
            "--estimate predicts sweeps of image pairs (--dataset hpatches or synthetic); "
            "InLoc sweeps are not estimated"
        )
    pairs = prepared.pairs
    method = prepared.method
    scaling = cost.calibration_pairs(pairs)
    cal = cost.calibrate(
        method,
        scaling,
        settings.resolutions,
        settings.used_devices,
        settings.top,
        repeats,
        level=cost.level_pairs(pairs, scaling),
    )
    reuse = bool(getattr(method, "reuses_features", False))
    shapes = cost.pair_shapes(pairs, fallback=(cal.shape_A, cal.shape_B))
    estimates = cost.predict(cal, settings.resolutions, shapes, reuse)
    record = cost.to_record(estimates, cal)
    record["reuse"] = reuse
    record["split"] = {str(n): cost.split_over(estimates, n) for n in SPLIT_PROCESSES}
    return record


def record_estimate(store, settings: SweepSettings, prepared: Prepared) -> dict | None:
    """Store the sweep's predicted cost in the run (``estimate``, shown by ``xres report``
    beside the actual one) when there is work left and the run has none for these
    resolutions; only for a method that times its stages (its cost model is known). A
    calibration that fails stores nothing and stops nothing (the pairs record their own
    errors). Returns what was stored, or None."""
    if settings.inloc or not prepared.pairs or not hasattr(prepared.method, "last_timings"):
        return None
    done = store.done_keys()
    if all((r, p.name) in done for r in settings.resolutions for p in prepared.pairs):
        return None
    stored = store.manifest.get("estimate") or {}
    if sorted(stored.get("resolutions", {})) == sorted(map(str, settings.resolutions)):
        return None
    try:
        record = estimate(settings, prepared)
    except Exception as exc:  # noqa: BLE001 - an estimate never stops a sweep
        if engine.is_oom(exc):
            engine._free_memory(settings.used_devices)
        return None
    store.set_manifest("estimate", record)
    return record
