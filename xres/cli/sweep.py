"""``xres sweep``: MMA across test resolutions, stored per pair, and the optimal X.

Rerunning the same command resumes the run (default name: dataset, method and a hash of the
settings); ``--resume RUN`` continues a run with its stored settings. A run reused with a
different checkpoint, dataset or settings is refused (start a new one with ``--run NEWNAME``).
Rows that failed or ran out of memory count as done; ``--retry oom,failed`` deletes them first
so that the resume computes them again. The closing table is :func:`xres.report.print_table`
(``--common-pairs``, ``--bootstrap N``, ``--bootstrap-seed``).

Under ``torchrun`` (``WORLD_SIZE`` > 1) the same command runs as one rank of a group that shares
the jobs and the run (:func:`xres.eval.runner.run_distributed`); ``--launcher torchrun`` prints
that command. This module only parses the options into a :class:`xres.config.SweepSettings`
and prints; the engine (:mod:`xres.eval.runner`, :mod:`xres.eval.sweep`) does the rest.
"""

from __future__ import annotations

from pathlib import Path

import click

from xres.cli._errors import one_line_errors
from xres.cli._options import memory_budget_option, results_options
from xres.config import SweepSettings
from xres.eval.estimate import CALIBRATION_PAIRS, LEVEL_PAIRS
from xres.presets import PRESETS
from xres.presets import help_text as preset_help

DATASETS = ("synthetic", "hpatches", "inloc")
# options restored from the manifest by --resume when not given on the command line
RESUMABLE = SweepSettings.OPTION_KEYS
# options of --launcher torchrun, left out of the command it prints
LAUNCH_OPTIONS = ("launcher", "nproc_per_node", "nnodes", "rdzv_endpoint", "max_restarts")
NPROC_WORDS = ("gpu", "cpu", "auto")


@click.command("sweep")
@click.option(
    "--preset",
    "preset_name",
    type=click.Choice(list(PRESETS)),
    default=None,
    is_eager=True,
    callback=lambda ctx, _, value: _apply_preset(ctx, value),
    help=f"Named settings; options given beside it override them (a resolution "
    f"option replaces its range). {preset_help()}.",
)
@click.option(
    "--dataset",
    type=click.Choice(DATASETS),
    default="synthetic",
    show_default=True,
    help="synthetic: made from scikit-image photographs and cached (no download).",
)
@click.option(
    "--root",
    type=click.Path(path_type=Path),
    default=None,
    help="Dataset folder (hpatches: hpatches-sequences-release or its parent; "
    "synthetic: a folder from 'xres synth' [default: cached set]).",
)
@click.option(
    "--sequences",
    "sequences",
    multiple=True,
    help="HPatches sequences, names or globs, repeatable or comma-separated "
    "[default: the official 108].",
)
@click.option(
    "--image-list",
    type=click.Path(path_type=Path),
    default=None,
    help="HPatches: file of image paths or sequence names to use.",
)
@click.option(
    "--synth-sequences",
    type=click.IntRange(min=1),
    default=6,
    show_default=True,
    help="Synthetic: number of sequences (i and v alternate).",
)
@click.option("--seed", type=int, default=0, show_default=True, help="Synthetic: seed.")
@click.option(
    "--synth-size",
    type=click.IntRange(min=64),
    default=640,
    show_default=True,
    help="Synthetic: longer side of the images, px.",
)
@click.option(
    "--shortlist",
    type=click.Path(path_type=Path),
    default=None,
    help="InLoc: ImgList .mat with each query's shortlisted cutouts.",
)
@click.option(
    "--gt",
    type=click.Path(path_type=Path),
    default=None,
    help="InLoc: ground-truth .mat to score the poses (optional).",
)
@click.option(
    "--inloc-lifting",
    type=click.Choice(["official", "bilinear"]),
    default="official",
    show_default=True,
    help="InLoc: cutout keypoints to 3D: official (nearest XYZcut pixel, the "
    "official coordinates) or bilinear (xres's own).",
)
@click.option(
    "--inloc-pnp",
    type=click.Choice(["official", "xres"]),
    default="official",
    show_default=True,
    help="InLoc: PnP settings: official (LO-RANSAC P3P, 0.2 deg, <= 10000 "
    "iterations, 95%) or xres (12 px at 4032, >= 12 inliers).",
)
@click.option(
    "--inloc-rank",
    type=click.Choice(["densepv", "inliers"]),
    default="densepv",
    show_default=True,
    help="InLoc: rank the cutouts by dense pose verification (official; needs "
    "database/scans) or by PnP inliers (xres's own).",
)
@click.option(
    "--dsift",
    type=click.Choice(["auto", "vlfeat", "opencv"]),
    default="auto",
    show_default=True,
    help="InLoc DensePV dense SIFT: vlfeat (libvlfeat1, as vl_phow), opencv "
    "(SIFT on a grid), auto (vlfeat where installed).",
)
@click.option(
    "--scan-cache-gb",
    type=click.FloatRange(min=0),
    default=4.0,
    show_default=True,
    help="InLoc DensePV: memory for the scans kept once read (the least recently "
    "used go first; the numbers do not depend on it).",
)
@memory_budget_option(
    "xrcnet: GB of 4D correlation the coarse stage may hold [default: 40% of free "
    "memory]; lower it on a small machine (the matches do not depend on it)."
)
@click.option(
    "--method",
    default="xrcnet",
    show_default=True,
    help="Matcher: xrcnet, sift (SIFT + mutual nearest neighbours, no checkpoint), "
    "loftr or disk-lightglue (kornia: pip install 'xres[kornia]'; --weights "
    "FILE), a plugin of entry point group xres.methods, or module:Class.",
)
@click.option(
    "--checkpoint",
    "--weights",
    "-c",
    type=click.Path(path_type=Path),
    default=None,
    help="xrcnet checkpoint [default: the shipped demo model]; for loftr and "
    "disk-lightglue the weights file (--weights) [default: random weights].",
)
@click.option(
    "--config",
    type=click.Path(path_type=Path),
    default=None,
    help="Official-layout JSON config overriding the one the checkpoint names.",
)
@click.option(
    "--min",
    "--min-resolution",
    "minimum",
    type=int,
    default=None,
    help="Smallest resolution, px [default: 720 with --max/--step].",
)
@click.option(
    "--max",
    "--max-resolution",
    "maximum",
    type=int,
    default=None,
    help="Largest resolution, px [default: 3840 with --min/--step]. Under torchrun "
    "write --max-resolution (torchrun takes --max for --max-restarts).",
)
@click.option("--step", type=int, default=None, help="Resolution step, px [default: 200].")
@click.option(
    "--resolutions",
    default=None,
    help="Comma-separated resolutions, e.g. 1600,3000 [default: 320,480,640 on CPU, "
    "720..3840 by 200 on CUDA].",
)
@click.option(
    "--top",
    type=click.IntRange(min=1),
    default=2000,
    show_default=True,
    help="Matches kept per pair (top-N by score).",
)
@click.option(
    "--protocol",
    type=click.Choice(["xres", "official"]),
    default="xres",
    show_default=True,
    help="How matches return to native pixels: xres (x by the width ratio, y by the "
    "height ratio) or official (both by the height ratio, as the official "
    "HPatches script; a pair without matches makes its split's MMA NaN). Part "
    "of the run's identity.",
)
@click.option(
    "--device",
    default="auto",
    show_default=True,
    help="cpu, cuda, cuda:N or auto (the first GPU if there is one, else the CPU).",
)
@click.option(
    "--run",
    "--run-name",
    "run_name",
    default=None,
    help="Run name under --runs-dir [default: <dataset>-<method>-<settings hash>]. "
    "Under torchrun write --run-name (torchrun takes --run for --run-path).",
)
@click.option(
    "--runs-dir",
    type=click.Path(path_type=Path),
    default=Path("xres-runs"),
    show_default=True,
    help="Folder that holds the runs.",
)
@click.option(
    "--resume",
    "resume",
    default=None,
    help="Continue RUN (folder, results.sqlite, or name under --runs-dir) with its "
    "stored settings.",
)
@click.option(
    "--retry",
    "retry",
    default=None,
    metavar="oom,failed",
    help="With a run that exists: delete its rows of these statuses first, so they "
    "are computed again (e.g. after freeing memory); a plain resume keeps them.",
)
@results_options(
    common_pairs_help=(
        "Table: areas over the pairs that are ok at every resolution (says how "
        "many), so resolutions with failures compare on equal terms."
    ),
    bootstrap_help=(
        "Table: paired bootstrap resamples of the pairs for the 95% intervals, "
        "X's distribution and the cheapest resolution as good as X (0: none)."
    ),
)
@click.option("--save-matches", is_flag=True, help="Write each pair's matches as npz.")
@click.option(
    "--estimate",
    is_flag=True,
    help="Print the predicted seconds and peak memory per resolution and in all, and over "
    f"N processes, calibrated on {CALIBRATION_PAIRS} pairs at two small resolutions and "
    f"{LEVEL_PAIRS} more at the smaller one; compute and store nothing else.",
)
@click.option(
    "--json",
    "json_path",
    type=click.Path(path_type=Path),
    default=None,
    help="Also write the summary as JSON to this file ('-' for stdout).",
)
@click.option(
    "--devices",
    default=None,
    help="Devices of one process for a model split, e.g. cuda:0,cuda:1; under "
    "torchrun one group per process, split by ';' (cuda:0,cuda:1;cuda:2,"
    "cuda:3). Passed to the method [default: --device].",
)
@click.option(
    "--launcher",
    type=click.Choice(["none", "torchrun"]),
    default="none",
    show_default=True,
    help="torchrun: print the torchrun command that runs this sweep over several "
    "processes (GPUs, nodes) and exit.",
)
@click.option(
    "--nproc-per-node",
    default=None,
    help="--launcher torchrun: processes per node: N, gpu, cpu or auto "
    "[default: gpu with --device cuda/auto].",
)
@click.option(
    "--nnodes", default="1", show_default=True, help="--launcher torchrun: nodes (N or MIN:MAX)."
)
@click.option(
    "--rdzv-endpoint",
    default=None,
    help="--launcher torchrun with several nodes: HOST:PORT of the rendezvous "
    '[default: "$MASTER_ADDR:29500"].',
)
@click.option(
    "--max-restarts",
    type=click.IntRange(min=0),
    default=None,
    help="--launcher torchrun: restarts of the worker group after a failure (each "
    "resumes the run) [default: torchrun's, 0].",
)
@click.pass_context
@one_line_errors
def command(
    ctx,
    preset_name,
    dataset,
    root,
    sequences,
    image_list,
    synth_sequences,
    seed,
    synth_size,
    shortlist,
    gt,
    inloc_lifting,
    inloc_pnp,
    inloc_rank,
    dsift,
    scan_cache_gb,
    memory_budget,
    method,
    checkpoint,
    config,
    minimum,
    maximum,
    step,
    resolutions,
    top,
    protocol,
    device,
    run_name,
    runs_dir,
    resume,
    retry,
    common_pairs,
    bootstrap,
    bootstrap_seed,
    save_matches,
    estimate,
    json_path,
    devices,
    launcher,
    nproc_per_node,
    nnodes,
    rdzv_endpoint,
    max_restarts,
):
    """Evaluate a matcher at several test resolutions; print MMA, areas and the optimal X."""
    from xres import console, distributed
    from xres.errors import XresError

    if launcher == "torchrun":
        console.out.print(
            _torchrun_line(ctx, device, nproc_per_node, nnodes, rdzv_endpoint, max_restarts),
            markup=False,
            soft_wrap=True,
        )
        return
    stray = [f"--{k.replace('_', '-')}" for k in LAUNCH_OPTIONS[1:] if _given(ctx, k)]
    if stray:
        raise XresError(
            f"{', '.join(stray)} only go with --launcher torchrun (which prints "
            f"the command); add --launcher torchrun or leave them out"
        )
    info = distributed.env_info()
    if info is None:
        return _sweep(ctx, None)
    if estimate:
        raise XresError("--estimate runs in one process: leave out torchrun")
    if not info.is_main:
        distributed.hold_messages()  # rank > 0: messages go to its log file
    # the group first (gloo: no device needed), so that rank 0 alone opens the run's store
    with distributed.session(info) as group:
        _sweep(ctx, group)


def _sweep(ctx: click.Context, group) -> None:
    """The sweep of ``ctx``'s options: one process (``group`` None), or one rank of a
    torchrun group."""
    from xres import console, distributed
    from xres.errors import XresError
    from xres.eval import runner
    from xres.eval import sweep as engine
    from xres.eval.bootstrap import check_resamples
    from xres.eval.runner import RunTarget
    from xres.store import RunStore

    o = ctx.params
    info = None if group is None else group.info
    main = group is None or group.is_main
    params = {k: o[k] for k in SweepSettings.OPTION_KEYS}
    given = {k for k in params if _given(ctx, k)}
    range_given = any(_given(ctx, k) for k in ("minimum", "maximum", "step", "resolutions"))
    minimum, maximum, step, resolutions = (o["minimum"], o["maximum"], o["step"], o["resolutions"])
    resume, run_name, runs_dir, devices = o["resume"], o["run_name"], o["runs_dir"], o["devices"]
    if o["preset_name"] is not None:
        params["preset"] = _preset_used(ctx, o["preset_name"])
        if params["preset"]["range_replaced"]:  # the preset's range gives way to the user's
            minimum, maximum, step, resolutions = (
                v if _source(ctx, k) != click.core.ParameterSource.DEFAULT_MAP else None
                for k, v in (
                    ("minimum", minimum),
                    ("maximum", maximum),
                    ("step", step),
                    ("resolutions", resolutions),
                )
            )

    retry_statuses = engine.parse_retry(o["retry"])
    bootstrap = check_resamples(o["bootstrap"])
    resumed = None
    if resume is not None:
        if run_name is not None:
            raise XresError("give either --resume RUN or --run NAME, not both")
        path = Path(resume)
        if not path.exists() and (runs_dir / resume).exists():
            path = runs_dir / resume

        def open_resumed():
            nonlocal resumed
            if RunStore.is_blank(path):
                raise XresError(
                    f"run {path} holds no settings yet (its creation was "
                    f"interrupted); rerun the sweep command that made it (not "
                    f"--resume): it makes the run again"
                )
            resumed = RunStore.open(path)
            return resumed.manifest

        # under torchrun rank 0 alone opens the store (WAL is not for several hosts)
        resumed_manifest = open_resumed() if group is None else group.from_main(open_resumed)
        stored = resumed_manifest.get("options", {})
        for key in RESUMABLE:
            if key not in given and key in stored:
                params[key] = stored[key]
        if not range_given and "resolutions" in resumed_manifest:
            resolutions = ",".join(map(str, resumed_manifest["resolutions"]))
    for key in ("root", "image_list", "shortlist", "gt", "checkpoint", "config"):
        if params[key] is not None:
            params[key] = Path(params[key]).expanduser().resolve()
    params["sequences"] = [
        s for item in params["sequences"] or () for s in str(item).split(",") if s.strip()
    ]

    params["protocol"] = params.get("protocol") or "xres"  # runs of an older xres: xres
    if params["dataset"] == "inloc" and params["protocol"] != "xres":
        raise XresError(
            "--protocol official reproduces the official HPatches script; InLoc "
            "runs use --protocol xres"
        )

    # 1. cheap checks first: device, resolutions, checkpoint (every rank: all stop or none)
    def checks():
        if info is None:
            dev = engine.resolve_device(params["device"], params["method"])
        else:
            dev = distributed.rank_device(params["device"], params["method"], info)[0]
        rank_devs = distributed.rank_devices(devices, info)
        used = [dev]
        if rank_devs and params["method"] != "sift":
            dev, used = rank_devs[0], rank_devs
        res_list, notes = engine.parse_resolutions(minimum, maximum, step, resolutions, device=dev)
        if main:
            for message in notes:
                console.note(f"note: {message}")
        from xres.methods.registry import (
            NEEDS_CHECKPOINT,
            check_method_name,
            default_checkpoint,
        )

        check_method_name(params["method"])
        if params["method"] in NEEDS_CHECKPOINT:
            ckpt = params["checkpoint"]
            if ckpt is None:
                params["checkpoint"] = default_checkpoint()
            elif not Path(ckpt).is_file():
                raise FileNotFoundError(f"checkpoint not found: {ckpt}")
        # the device kind, not its spelling: auto, cuda, cuda:0 and torchrun's cuda:N agree
        return dev, engine.recorded_device(used), rank_devs, res_list, ",".join(used)

    dev, manifest_dev, rank_devs, res_list, used = (
        checks() if group is None else group.agree(checks)
    )
    settings = SweepSettings(
        **{k: params[k] for k in SweepSettings.OPTION_KEYS if k != "sequences"},
        sequences=tuple(params["sequences"]),
        devices=devices,
        preset=params.get("preset"),
        resolutions=tuple(res_list),
        compute_device=dev,
        used_devices=used,
        device_kind=manifest_dev,
        rank_devices=tuple(rank_devs or ()),
        save_matches=o["save_matches"],
        scan_cache_gb=o["scan_cache_gb"],
        memory_budget_gb=o["memory_budget"],
    )
    if o["estimate"] and settings.inloc:
        raise XresError(
            "--estimate predicts sweeps of image pairs (--dataset hpatches or synthetic); "
            "InLoc sweeps are not estimated"
        )
    setup = {
        "settings": settings,
        "target": RunTarget(runs_dir, run_name, resumed, retry_statuses),
        "json_path": o["json_path"],
        "table": {
            "common_pairs": o["common_pairs"],
            "bootstrap": bootstrap,
            "seed": o["bootstrap_seed"],
        },
        # what the run will record as its options and device (for messages)
        "params": settings.params(),
        "manifest_dev": settings.device_kind,
    }
    if group is not None:
        _run_distributed(group, setup)
        return

    # 2. dataset and method
    prepared = _dataset_and_method(setup)
    if o["estimate"]:  # the prediction alone: no store, no run
        from xres.report import print_estimate

        print_estimate(runner.estimate(settings, prepared))
        return

    # 3. the store: new, resumed, or refused
    store = runner.open_run(settings, setup["target"], prepared, console.note)

    # 4. the sweep (the store, and with it the run's lock, closed on every way out)
    try:
        runner.record_estimate(store, settings, prepared)
        _sweep_and_summarise(store, setup, prepared.pairs, prepared.method)
    finally:
        store.close()


def _sweep_and_summarise(store, setup: dict, pairs, matcher) -> None:
    """Run the sweep into the open ``store``, then print the summary."""
    from xres import console
    from xres.eval import runner
    from xres.report import print_inloc_result

    settings = setup["settings"]
    res_list = list(settings.resolutions)
    try:
        if settings.inloc:
            pipe = runner.inloc_pipeline(settings)
            console.note(
                f"InLoc pipeline: {pipe.name} (lifting {pipe.lifting}, PnP "
                f"{pipe.pnp}, ranked by {pipe.rank}"
                + (f", dense SIFT {pipe.dsift})" if pipe.rank == "densepv" else ")")
            )
            result = runner.sweep_into(
                store,
                settings,
                matcher,
                pairs,
                progress=console.progress,
                gt=settings.gt,
                pipeline=pipe,
            )
            print_inloc_result(result, console.out, store)
            return
        total = len(res_list) * len(pairs)
        with console.progress(total, "sweep") as advance:
            counts = runner.sweep_into(
                store,
                settings,
                matcher,
                pairs,
                advance=advance,
                note=lambda m: console.note(f"note: {m}"),
            )
    except KeyboardInterrupt:
        kept = len(store.done_keys())
        store.close()
        console.fail(
            f"interrupted; {kept} row(s) are stored in {store.folder}; rerun the same "
            f"command or 'xres sweep --resume {store.folder}' to continue",
            code=130,
        )
    if counts["failed"] or counts["oom"]:
        console.note(
            f"note: {counts['failed']} pair(s) failed and {counts['oom']} ran out of "
            f"memory in this call (reasons in 'xres report {store.folder} --json -'); "
            f"a plain resume keeps them, 'xres sweep --resume {store.folder} --retry "
            f"oom,failed' computes them again"
        )
    _print_summary(store, setup["json_path"], setup["table"])
    if settings.dataset == "synthetic":
        console.note(HPATCHES_HINT)


HPATCHES_HINT = (
    "This was the synthetic set. On HPatches (hpatches-sequences-release) with the official "
    "weights: xres sweep --dataset hpatches --root DIR --checkpoint xrcnet.pth --min 720 "
    "--max 3840 --step 200 --device cuda   (then: xres plot RUN --baseline-dir cache-top)"
)


def _dataset_and_method(setup: dict):
    """The engine's dataset, method and manifest of the settings, its notes on stderr."""
    from xres import console
    from xres.eval import runner

    return runner.prepare(setup["settings"], note=console.note)


def _print_summary(store, json_path, table: dict) -> None:
    """The table (``table``: common_pairs, bootstrap resamples and seed) and the JSON."""
    from xres.report import print_table, run_summary, write_json

    summary = run_summary(store, table["common_pairs"], table["bootstrap"], table["seed"])
    print_table(summary)
    if json_path is not None:
        write_json(summary, json_path)


def _run_distributed(group, setup: dict) -> None:
    """This rank's part of a torchrun sweep (:func:`xres.eval.runner.run_distributed`);
    rank 0 then prints the table."""
    from xres import console
    from xres.eval import runner
    from xres.report import print_inloc_result

    try:
        finished = runner.run_distributed(
            group, setup["settings"], setup["target"], console.note, console.progress
        )
    except runner.Interrupted as stop:
        if group.is_main:
            console.fail(
                f"interrupted; the rows stored so far are kept in {stop.folder} (and its "
                f"shards); rerun the same command to continue",
                code=130,
            )
        raise SystemExit(130) from None
    if finished is None:  # not rank 0
        return
    try:
        if finished.inloc_result is not None:
            print_inloc_result(finished.inloc_result, console.out, finished.store)
        else:
            _print_summary(finished.store, setup["json_path"], setup["table"])
    finally:
        finished.store.close()


def _torchrun_line(
    ctx: click.Context, device, nproc_per_node, nnodes, rdzv_endpoint, max_restarts
) -> str:
    """The torchrun command for this invocation's options (less the launcher's own)."""
    from xres import distributed
    from xres.errors import XresError

    if nproc_per_node is None:
        spec = str(device).strip().lower()
        if spec == "auto":
            import torch

            spec = "cuda" if torch.cuda.is_available() else "cpu"
        if spec != "cuda":
            raise XresError(
                "--launcher torchrun needs --nproc-per-node N (processes per node; "
                "'gpu' with --device cuda)"
            )
        nproc_per_node = "gpu"
    nproc = str(nproc_per_node).strip().lower()
    if nproc not in NPROC_WORDS and not (nproc.isdigit() and int(nproc) >= 1):
        raise click.BadParameter(
            f"expected a number >= 1 or one of {', '.join(NPROC_WORDS)}, got {nproc_per_node!r}",
            param_hint="--nproc-per-node",
        )
    args: list[str] = []
    for param in ctx.command.params:
        if (
            not isinstance(param, click.Option)
            or param.name in LAUNCH_OPTIONS
            or not _given(ctx, param.name)
        ):
            continue
        flag = max((o for o in param.opts if o.startswith("--")), key=len)
        value = ctx.params[param.name]
        if param.is_flag:
            args += [flag] if value else []
            continue
        for item in value if param.multiple else [value]:
            args += [flag, str(item)]
    return distributed.torchrun_command(args, nproc, str(nnodes), rdzv_endpoint, max_restarts)


def _given(ctx: click.Context, name: str) -> bool:
    """Given on the command line, in the environment or by --preset (not click's default)."""
    source = ctx.get_parameter_source(name)
    return source not in (None, click.core.ParameterSource.DEFAULT)


def _source(ctx: click.Context, name: str):
    return ctx.get_parameter_source(name)


def _apply_preset(ctx: click.Context, name: str | None) -> str | None:
    """--preset (eager): its settings become the defaults of the options parsed after it."""
    if name is not None:
        from xres.presets import preset

        ctx.default_map = {**(ctx.default_map or {}), **preset(name)}
    return name


def _preset_used(ctx: click.Context, name: str) -> dict:
    """What the preset set and what the command line overrode, stated on stderr and kept in
    the run's options (``preset``)."""
    from xres import console
    from xres.presets import RANGE_KEYS, expand, flag, preset

    settings = preset(name)
    from_map = click.core.ParameterSource.DEFAULT_MAP
    overridden = [k for k in settings if _source(ctx, k) != from_map]
    # --resolutions beside a --min/--max/--step preset (or the reverse) replaces its range;
    # --max beside a --min/--max/--step preset changes only the maximum
    family = {"resolutions"} if "resolutions" in settings else {"minimum", "maximum", "step"}
    user_range = [
        k
        for k in RANGE_KEYS
        if k not in settings and _given(ctx, k) and _source(ctx, k) != from_map
    ]
    range_replaced = any(k not in family for k in user_range)
    used = {
        k: v
        for k, v in settings.items()
        if k not in overridden and not (range_replaced and k in RANGE_KEYS)
    }
    beside = [flag(k) for k in overridden + user_range]
    extra = f"; given beside it: {', '.join(beside)}" if beside else ""
    console.err.print(
        f"preset {name}: {expand(used)}{extra}", markup=False, highlight=False, soft_wrap=True
    )
    return {"name": name, "settings": used, "overridden": beside, "range_replaced": range_replaced}
