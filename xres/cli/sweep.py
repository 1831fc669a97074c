"""``xres sweep``: MMA across test resolutions, stored per pair, and the optimal X.

Rerunning the same command resumes the run (default name: dataset, method and a hash of the
settings); ``--resume RUN`` continues a run with its stored settings. A run reused with a
different checkpoint, dataset or settings is refused (start a new one with ``--run NEWNAME``).
"""

from __future__ import annotations

from pathlib import Path

import click

from xres.cli._errors import one_line_errors

DATASETS = ("synthetic", "hpatches", "inloc")
# options restored from the manifest by --resume when not given on the command line
RESUMABLE = ("dataset", "root", "sequences", "image_list", "synth_sequences", "seed",
             "synth_size", "shortlist", "gt", "method", "checkpoint", "config", "top", "device")


@click.command("sweep")
@click.option("--dataset", type=click.Choice(DATASETS), default="synthetic", show_default=True,
              help="synthetic: made from scikit-image photographs and cached (no download).")
@click.option("--root", type=click.Path(path_type=Path), default=None,
              help="Dataset folder (hpatches: hpatches-sequences-release or its parent; "
                   "synthetic: a folder from 'xres synth' [default: cached set]).")
@click.option("--sequences", "sequences", multiple=True,
              help="HPatches sequences, names or globs, repeatable or comma-separated "
                   "[default: the official 108].")
@click.option("--image-list", type=click.Path(path_type=Path), default=None,
              help="HPatches: file of image paths or sequence names to use.")
@click.option("--synth-sequences", type=click.IntRange(min=1), default=6, show_default=True,
              help="Synthetic: number of sequences (i and v alternate).")
@click.option("--seed", type=int, default=0, show_default=True, help="Synthetic: seed.")
@click.option("--synth-size", type=click.IntRange(min=64), default=640, show_default=True,
              help="Synthetic: longer side of the images, px.")
@click.option("--shortlist", type=click.Path(path_type=Path), default=None,
              help="InLoc: ImgList .mat with each query's shortlisted cutouts.")
@click.option("--gt", type=click.Path(path_type=Path), default=None,
              help="InLoc: ground-truth .mat to score the poses (optional).")
@click.option("--method", default="xrcnet", show_default=True,
              help="Matcher: xrcnet or sift (SIFT + mutual nearest neighbours, no checkpoint).")
@click.option("--checkpoint", "-c", type=click.Path(path_type=Path), default=None,
              help="xrcnet checkpoint [default: the shipped demo model].")
@click.option("--config", type=click.Path(path_type=Path), default=None,
              help="Official-layout JSON config overriding the one the checkpoint names.")
@click.option("--min", "minimum", type=int, default=None,
              help="Smallest resolution, px [default: 720 with --max/--step].")
@click.option("--max", "maximum", type=int, default=None,
              help="Largest resolution, px [default: 3840 with --min/--step].")
@click.option("--step", type=int, default=None, help="Resolution step, px [default: 200].")
@click.option("--resolutions", default=None,
              help="Comma-separated resolutions, e.g. 1600,3000 [default: 320,480,640 on CPU, "
                   "720..3840 by 200 on CUDA].")
@click.option("--top", type=click.IntRange(min=1), default=2000, show_default=True,
              help="Matches kept per pair (top-N by score).")
@click.option("--device", default="cpu", show_default=True, help="cpu, cuda, cuda:N or auto.")
@click.option("--run", "run_name", default=None,
              help="Run name under --runs-dir [default: <dataset>-<method>-<settings hash>].")
@click.option("--runs-dir", type=click.Path(path_type=Path), default=Path("xres-runs"),
              show_default=True, help="Folder that holds the runs.")
@click.option("--resume", "resume", default=None,
              help="Continue RUN (folder, results.sqlite, or name under --runs-dir) with its "
                   "stored settings.")
@click.option("--save-matches", is_flag=True, help="Write each pair's matches as npz.")
@click.option("--json", "json_path", type=click.Path(path_type=Path), default=None,
              help="Also write the summary as JSON to this file ('-' for stdout).")
@click.pass_context
@one_line_errors
def command(ctx, dataset, root, sequences, image_list, synth_sequences, seed, synth_size,
            shortlist, gt, method, checkpoint, config, minimum, maximum, step, resolutions, top,
            device, run_name, runs_dir, resume, save_matches, json_path):
    """Evaluate a matcher at several test resolutions; print MMA, areas and the optimal X."""
    from xres import console
    from xres.errors import XresError
    from xres.eval import sweep as engine
    from xres.store import RunStore

    params = {"dataset": dataset, "root": root, "sequences": sequences,
              "image_list": image_list, "synth_sequences": synth_sequences, "seed": seed,
              "synth_size": synth_size, "shortlist": shortlist, "gt": gt, "method": method,
              "checkpoint": checkpoint, "config": config, "top": top, "device": device}
    given = {k for k in params if _given(ctx, k)}
    range_given = any(_given(ctx, k) for k in ("minimum", "maximum", "step", "resolutions"))

    resumed = None
    if resume is not None:
        if run_name is not None:
            raise XresError("give either --resume RUN or --run NAME, not both")
        path = Path(resume)
        if not path.exists() and (runs_dir / resume).exists():
            path = runs_dir / resume
        resumed = RunStore.open(path)
        stored = resumed.manifest.get("options", {})
        for key in RESUMABLE:
            if key not in given and key in stored:
                params[key] = stored[key]
        if not range_given and "resolutions" in resumed.manifest:
            resolutions = ",".join(map(str, resumed.manifest["resolutions"]))
    for key in ("root", "image_list", "shortlist", "gt", "checkpoint", "config"):
        if params[key] is not None:
            params[key] = Path(params[key]).expanduser().resolve()
    params["sequences"] = [s for item in params["sequences"] or () for s in
                           str(item).split(",") if s.strip()]

    # 1. cheap checks first: device, resolutions, checkpoint
    dev = engine.resolve_device(params["device"], params["method"])
    res_list, notes = engine.parse_resolutions(minimum, maximum, step, resolutions, device=dev)
    for message in notes:
        console.note(f"note: {message}")
    from xres.methods.registry import (FACTORIES, NEEDS_CHECKPOINT, build_method,
                                       default_checkpoint)

    if params["method"] not in FACTORIES:
        raise XresError(f"unknown method {params['method']!r}; expected one of "
                        f"{', '.join(FACTORIES)}")
    if params["method"] in NEEDS_CHECKPOINT:
        ckpt = params["checkpoint"]
        if ckpt is None:
            params["checkpoint"] = default_checkpoint()
        elif not Path(ckpt).is_file():
            raise FileNotFoundError(f"checkpoint not found: {ckpt}")

    # 2. dataset and method
    ds = None
    if params["dataset"] != "inloc":
        ds = engine.open_sweep_dataset(params)
        for message in ds.notes:
            console.note(message)
        pairs = ds.pairs()
        fingerprint, ds_info, ds_name = ds.fingerprint(), ds.info(), ds.name
    else:
        fingerprint, ds_info, ds_name = engine.inloc_fingerprint(params["root"],
                                                                 params["shortlist"])
        pairs = []
    matcher = build_method(params["method"], checkpoint=params["checkpoint"], device=dev,
                           config=params["config"])
    options = {k: (str(v) if isinstance(v, Path) else v) for k, v in params.items()}
    manifest = engine.build_manifest(matcher, ds_name, fingerprint, ds_info, res_list,
                                     params["top"], dev, options, save_matches)

    # 3. the store: new, resumed, or refused
    if resumed is not None:
        store = resumed
    else:
        name = run_name or engine.default_run_name(manifest)
        folder = runs_dir / name
        store = RunStore.open(folder) if RunStore.exists(folder) else None
        if store is None:
            store = RunStore.create(folder, manifest)
            console.note(f"run: {folder} (new)")
    store.check_compatible(manifest)
    if store.manifest.get("options") != options:
        store.set_manifest("options", options)
    n_stored = len(store.done_keys())
    if n_stored and resumed is None:
        console.note(f"run: {store.folder} (resuming: {n_stored} row(s) stored)")
    elif resumed is not None:
        console.note(f"run: {store.folder} (resuming with its stored settings: "
                     f"{n_stored} row(s) stored)")

    # 4. the sweep
    try:
        if params["dataset"] == "inloc":
            result = engine.run_inloc(store=store, method=matcher, resolutions=res_list,
                                      root=params["root"], shortlist=params["shortlist"],
                                      gt=params["gt"], top=params["top"],
                                      progress=console.progress)
            engine.print_inloc_result(result, console.out)
            store.close()
            return
        total = len(res_list) * len(pairs)
        with console.progress(total, "sweep") as advance:
            counts = engine.run_sweep(store, matcher, pairs, res_list, params["top"], dev,
                                      save_matches, advance=advance,
                                      note=lambda m: console.note(f"note: {m}"))
    except KeyboardInterrupt:
        kept = len(store.done_keys())
        store.close()
        console.fail(f"interrupted; {kept} row(s) are stored in {store.folder}; rerun the same "
                     f"command or 'xres sweep --resume {store.folder}' to continue", code=130)
    if counts["failed"] or counts["oom"]:
        console.note(f"note: {counts['failed']} pair(s) failed and {counts['oom']} ran out of "
                     f"memory in this call (reasons in 'xres report {store.folder} --json -')")
    from xres.report import print_table, run_summary, write_json

    summary = run_summary(store)
    print_table(summary)
    if json_path is not None:
        write_json(summary, json_path)
    store.close()


def _given(ctx: click.Context, name: str) -> bool:
    source = ctx.get_parameter_source(name)
    return source not in (None, click.core.ParameterSource.DEFAULT)
