"""Tables and JSON from a run store (used by ``xres sweep`` at the end and ``xres report``).

:func:`run_summary` reads a store into a JSON-able dict::

    {"run": folder, "manifest": {...}, "resolutions": [per-resolution summary],
     "optimal": {"overall": X, "i": Xi, "v": Xv},
     "optimal_homography": {"overall", "i", "v"} (largest homography AUC@3 px),
     "protocol": "xres" | "official", "pairs", "complete", "incomplete",
     "common_pairs", "bootstrap" (see xres.eval.results.run_results),
     "failures": [{"resolution", "pair", "status", "reason"}, ...]}

:func:`print_table` prints it as a rich table (stdout): per resolution three lines (i, v,
all) with MMA@1/3/5/10 px, the area over 1..6 px (max 5) and its 95% bootstrap interval,
on the overall line how often the resolution is X over the resamples and whether it is as
good as X, then seconds per pair, peak memory and the pair counts (ok/failed/oom of the
selected pairs). The optimal X (largest overall area) and the best per split are marked
with ``*``; an incomplete resolution is marked as such and is never X or a best.
Beside MMA, the homography accuracy (:mod:`xres.eval.homography`): the fraction of pairs
whose corner error is within 1/3/5 px and the AUC up to 1/3/5 px, with its own X (largest
overall AUC@3 px, marked ``H``), which can differ from MMA's.

:func:`print_inloc_result` prints an InLoc sweep's table (and writes its official files).
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import TYPE_CHECKING

from xres.eval.bootstrap import DEFAULT_RESAMPLES, DEFAULT_SEED
from xres.eval.results import run_results
from xres.store import RunStore

if TYPE_CHECKING:
    from rich.console import Console

    from xres.eval.inloc_sweep import InLocSweepResult

SPLIT_NAMES = {"i": "illum", "v": "view", "overall": "all"}
MMA_AT = (1, 3, 5, 10)


def run_summary(
    store: RunStore,
    common_pairs: bool = False,
    bootstrap: int = DEFAULT_RESAMPLES,
    seed: int = DEFAULT_SEED,
) -> dict:
    """The run's summary (see the module docstring); ``bootstrap`` resamples (0: none)."""
    rows = store.rows()
    manifest = store.manifest
    return _clean(
        {
            "run": str(store.folder),
            "manifest": manifest,
            **run_results(rows, manifest, common_pairs, bootstrap, seed),
            "failures": [
                {"resolution": r.resolution, "pair": r.pair, "status": r.status, "reason": r.reason}
                for r in rows
                if r.status != "ok"
            ],
            "cost": cost_summary(store, rows),
        }
    )


def cost_summary(store: RunStore, rows) -> list[dict] | None:
    """Per resolution, the predicted cost stored by the sweep (``estimate``) beside the
    actual one (seconds per ok pair of ``method.match``, the largest peak memory), and the
    seconds the sweep waited for its loader; None for a run that has neither."""
    predicted = (store.manifest.get("estimate") or {}).get("resolutions") or {}
    waits = store.costs()
    if not predicted and not waits:
        return None
    out = []
    for res in sorted({r.resolution for r in rows} | {int(k) for k in predicted} | set(waits)):
        ok = [r for r in rows if r.resolution == res and r.status == "ok"]
        est = predicted.get(str(res)) or {}
        actual = sum(r.seconds for r in ok) / len(ok) if ok else None
        guess = est["match_s"] / est["pairs"] if est.get("pairs") else None
        peaks = [r.peak_mem_bytes for r in ok if r.peak_mem_bytes is not None]
        out.append(
            {
                "resolution": res,
                "predicted_s_per_pair": guess,
                "actual_s_per_pair": actual,
                "actual_over_predicted": actual / guess if actual and guess else None,
                "predicted_peak_bytes": est.get("peak_bytes"),
                "actual_peak_bytes": max(peaks) if peaks else None,
                "load_wait_s": (waits.get(res) or {}).get("load_wait_s"),
            }
        )
    return out


def print_cost(cost: list[dict], console) -> None:
    """The cost table: predicted against actual seconds per pair and peak memory, and the
    seconds the sweep waited for its loader (``wait s``, all pairs), per resolution."""
    from rich import box
    from rich.table import Table

    table = Table(
        title="cost per pair (predicted before the sweep; actual: ok pairs)",
        box=box.SIMPLE_HEAD,
        pad_edge=False,
        padding=(0, 1),
    )
    for name in ("px", "s pred", "s actual", "actual/pred", "mem pred", "mem actual", "wait s"):
        table.add_column(name, justify="right", no_wrap=True)
    for c in cost:
        table.add_row(
            str(c["resolution"]),
            _fmt(c["predicted_s_per_pair"], 2),
            _fmt(c["actual_s_per_pair"], 2),
            _fmt(c["actual_over_predicted"], 2),
            format_bytes(c["predicted_peak_bytes"]),
            format_bytes(c["actual_peak_bytes"]),
            _fmt(c["load_wait_s"], 2),
        )
    console.print(table)


def print_estimate(record: dict, console=None) -> None:
    """``xres sweep --estimate``: predicted seconds and peak memory per resolution and in
    all, and the time on N processes (GPUs) sharing the jobs."""
    from rich import box
    from rich.table import Table

    if console is None:
        from xres.console import out as console
    per = record["resolutions"]
    table = Table(
        title=f"estimate, {record['device']}, calibrated at "
        f"{'/'.join(map(str, record['calibration_px']))} px",
        box=box.SIMPLE_HEAD,
        pad_edge=False,
        padding=(0, 1),
    )
    for name in ("px", "pairs", "s/pair", "seconds", "peak mem"):
        table.add_column(name, justify="right", no_wrap=True)
    total = 0.0
    for key in sorted(per, key=int):
        e = per[key]
        total += e["seconds"]
        table.add_row(
            key,
            str(e["pairs"]),
            _fmt(e["seconds"] / max(e["pairs"], 1), 2),
            _fmt(e["seconds"], 1),
            format_bytes(e["peak_bytes"]),
        )
    table.add_row("all", str(sum(e["pairs"] for e in per.values())), "", _fmt(total, 1), "")
    console.print(table)
    split = ", ".join(
        f"{n}: {format_duration(s)}"
        for n, s in sorted(record["split"].items(), key=lambda x: int(x[0]))
    )
    console.print(f"in all: {format_duration(total)}; over N processes (GPUs alike) {split}")
    level = len(record.get("level_pairs", []))  # runs from before level pairs have none
    more = f" and {level} more at the smaller resolution" if level else ""
    console.print(
        f"(calibrated on {len(record.get('calibration_pairs', [])) or 1} pair(s){more}; "
        "extrapolated per stage with the scaling measured between the two calibration "
        "resolutions, at least ~ pixels, the coarse stage ~ pixels^2; each pair at its size; "
        "feature reuse " + ("on" if record.get("reuse") else "off") + "; nothing was stored)"
    )


def format_duration(seconds: float) -> str:
    """``42 s``, ``12.5 min``, ``3.1 h``."""
    if seconds < 120:
        return f"{seconds:.0f} s"
    if seconds < 7200:
        return f"{seconds / 60:.1f} min"
    return f"{seconds / 3600:.1f} h"


def run_protocol(manifest: dict) -> str:
    """The run's protocol (``xres`` for runs made before xres stored it)."""
    return str(manifest.get("protocol") or "xres")


def _clean(obj):
    """NaN -> None so the JSON is standard."""
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, dict):
        return {k: _clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_clean(v) for v in obj]
    return obj


def write_json(summary: dict, path: str | Path) -> None:
    """Write the summary; ``-`` writes it to stdout."""
    text = json.dumps(summary, indent=1)
    if str(path) == "-":
        print(text)
        return
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text + "\n")
    except OSError as exc:
        raise PermissionError(f"cannot write {path}: {exc}") from None


def format_bytes(n: int | None) -> str:
    if n is None:
        return "-"
    for unit, size in (("GiB", 2**30), ("MiB", 2**20), ("KiB", 2**10)):
        if n >= size:
            return f"{n / size:.1f} {unit}"
    return f"{n} B"


def _fmt(x, digits: int = 3) -> str:
    return "-" if x is None else f"{x:.{digits}f}"


def _interval(ci) -> str:
    if not ci or ci[0] is None:
        return "-"
    return f"[{ci[0]:.3f}, {ci[1]:.3f}]"


def _half_width(ci) -> str:
    if not ci or ci[0] is None:
        return ""
    return f"±{(ci[1] - ci[0]) / 2:.3f}"


def _homography_table(summary: dict, Table, box):
    """The homography accuracy, one line per (resolution, split) that has it (a table of its
    own, so the MMA table fits a terminal); None when no resolution has it."""
    rows = [s for s in summary["resolutions"] if s.get("homography")]
    if not rows:
        return None
    optimal_h = summary.get("optimal_homography") or {}
    table = Table(
        title="homography accuracy (RANSAC H, corner error)",
        box=box.SIMPLE_HEAD,
        pad_edge=False,
        padding=(0, 1),
    )
    for name, justify in (
        ("px", "right"),
        ("split", "left"),
        ("<=1/3/5 px", "right"),
        ("AUC@1/3/5", "left"),
        ("no H", "right"),
    ):
        table.add_column(name, justify=justify, no_wrap=True)
    for s in rows:
        h, res = s["homography"], s["resolution"]
        for j, split in enumerate(("i", "v", "overall")):
            mark = "*" if optimal_h.get(split) == res else " "
            if split == "overall" and optimal_h.get("overall") == res:
                mark = "H"
            table.add_row(
                f"{res}" if j == 0 else "",
                SPLIT_NAMES[split],
                "/".join(_fmt(v, 2) for v in h["within"][split]),
                "/".join(_fmt(v, 2) for v in h["auc"][split]) + mark,
                f"{h['n_failed']}/{h['n_pairs']}" if j == 0 else "",
                end_section=split == "overall",
            )
    return table


def _print_no_match_note(summary: dict, console) -> None:
    """Under the official protocol a pair without matches makes its split's MMA NaN."""
    if summary.get("protocol") != "official":
        return
    hit = [
        f"{s['resolution']} px: {s['n_no_match']}"
        for s in summary["resolutions"]
        if s.get("n_no_match")
    ]
    if hit:
        console.print(
            f"protocol official: pair(s) without matches ({', '.join(hit)}) make "
            f"the MMA of their split and the overall MMA NaN there, as the official "
            f"script's 0 / 0 (protocol xres counts them as 0)"
        )


def _print_homography_x(summary: dict, console) -> None:
    optimal_h = summary.get("optimal_homography") or {}
    x = optimal_h.get("overall")
    if x is None:
        console.print(
            "homography X: none (no resolution has homography errors for all its "
            "ok pairs; runs of an older xres did not compute them)"
        )
        return
    s = next(r for r in summary["resolutions"] if r["resolution"] == x)
    h = s["homography"]
    console.print(
        f"homography X = {x} px (AUC@3 px {h['auc']['overall'][1]:.3f}; "
        f"{h['n_failed']} of {h['n_pairs']} pairs without a homography); MMA's X "
        f"= {summary['optimal'].get('overall')} px"
    )
    console.print(
        "(H: RANSAC homography from the matches, mean error of image 1's corners, "
        "native px; fraction of pairs within 1/3/5 px and AUC of the error curve up "
        "to 1/3/5 px; H marks the largest overall AUC@3)"
    )


def print_table(summary: dict, console: Console | None = None) -> None:
    """Print the per-resolution table, the bootstrap table and the optimal X (stdout by
    default)."""
    from rich import box
    from rich.table import Table

    if console is None:
        from xres.console import out as console
    manifest = summary.get("manifest", {})
    optimal = summary["optimal"]
    boot = summary.get("bootstrap")
    common = summary.get("common_pairs")
    title = (
        f"{manifest.get('method', '?')} on {manifest.get('dataset', '?')}, top "
        f"{manifest.get('top', '?')}, {manifest.get('device', '?')}, protocol "
        f"{run_protocol(manifest)}"
    )
    if common is not None:
        title += f"; areas over the {common['n']} common pairs"
    table = Table(title=title, box=box.SIMPLE_HEAD, pad_edge=False, padding=(0, 0))
    columns = [
        ("X px", "right"),
        ("split", "left"),
        *((f"@{t}", "right") for t in MMA_AT),
        ("area", "left"),
    ]
    if boot:
        columns.append(("95%", "left"))
    columns += [("s/pair", "right"), ("peak mem", "right"), ("ok/fail/oom", "right")]
    for name, justify in columns:
        table.add_column(name, justify=justify, no_wrap=True)
    for s in summary["resolutions"]:
        res = s["resolution"]
        for j, split in enumerate(("i", "v", "overall")):
            mma = s["mma"][split]
            mark = "*" if optimal.get(split) == res else " "
            first = j == 0
            head = f"{res}" + (" X" if optimal.get("overall") == res else "")
            head += "" if s.get("complete", True) else " !"
            cells = [
                head if first else "",
                SPLIT_NAMES[split],
                *[_fmt(mma[t - 1]) for t in MMA_AT],
                _fmt(s["area"][split]) + mark,
            ]
            if boot:
                cells.append(_half_width((s.get("area_ci") or {}).get(split)))
            cells += [
                _fmt(s["seconds_per_pair"], 2) if first else "",
                format_bytes(s["peak_mem_bytes"]) if first else "",
                f"{s['n_ok']}/{s['n_failed']}/{s['n_oom']}" if first else "",
            ]
            table.add_row(*cells, end_section=split == "overall")
    console.print(table)
    _print_no_match_note(summary, console)
    if boot:
        console.print(_bootstrap_table(summary, Table, box))
    h_table = _homography_table(summary, Table, box)
    if h_table is not None:
        console.print(h_table)
    by_res = {s["resolution"]: s for s in summary["resolutions"]}
    if common is not None:
        left = (
            f"; left out (no ok pair): {', '.join(f'{r} px' for r in common['left_out'])}"
            if common["left_out"]
            else ""
        )
        console.print(
            f"--common-pairs: areas over the {common['n']} of the {common['of']} "
            f"selected pairs that are ok at every resolution (i {common['i']}, "
            f"v {common['v']}){left}"
        )
    if optimal.get("overall") is None:
        console.print(
            "optimal X: none (no resolution has every selected pair ok; see the "
            "incomplete ones below)"
            if common is None
            else "optimal X: none (no pair is ok at every resolution)"
        )
    else:

        def describe(split: str) -> str:
            x = optimal.get(split)
            if x is None:
                return "-"
            ci = (by_res[x].get("area_ci") or {}).get(split)
            extra = f", 95% CI {_interval(ci)}" if ci else ""
            return f"{x} px (area {by_res[x]['area'][split]:.3f}{extra})"

        console.print(
            f"optimal X = {describe('overall')}; best illumination: "
            f"{describe('i')}; best viewpoint: {describe('v')}"
        )
        if boot:
            cheap = boot["cheapest_as_good"]
            vs = by_res[cheap]["vs_x"]
            why = (
                "X itself: every smaller resolution is significantly below X"
                if cheap == optimal["overall"]
                else f"area(X) - area({cheap}) <= 0 in {vs['p_not_below']:.1%} of the "
                f"resamples, >= 5%"
            )
            console.print(f"cheapest resolution as good as X: {cheap} px ({why})")
            console.print(
                f"bootstrap: {boot['resamples']} paired resamples of the "
                f"{boot['pairs']['i'] + boot['pairs']['v']} pairs (the same pairs at every "
                f"resolution, stratified by split: i {boot['pairs']['i']}, v "
                f"{boot['pairs']['v']}; seed {boot['seed']}). 95%: half-width of the "
                f"2.5%..97.5% quantile interval of the resample areas. P(X): share of the "
                f"resamples in which the resolution has the largest overall area. As good as "
                f"X: the 5% quantile of area(X) - area(r) over the resamples is <= 0 "
                f"(one-sided paired bootstrap test at 5%; in brackets the share of resamples "
                f"with area(X) - area(r) <= 0)"
            )
        _print_homography_x(summary, console)
        console.print(
            "(MMA at 1/3/5/10 px; area under the MMA curve over 1..6 px, max 5; "
            "* best per split, X = optimal: largest overall area)"
        )
    incomplete = [s for s in summary["resolutions"] if not s.get("complete", True)]
    if incomplete:
        listed = "; ".join(
            f"{s['resolution']} px: {s['n_ok']} of {s['n_expected']} ok ({s['n_failed']} "
            f"failed, {s['n_oom']} oom, {s['n_missing']} not computed)"
            for s in incomplete
        )
        if common is None:
            why = "(not every selected pair ok), never X or a best"
            hint = ", or compare on the pairs every resolution has with --common-pairs"
        else:
            why, hint = "(not every selected pair ok; ranked here on the common pairs)", ""
        run = summary.get("run", "RUN")
        console.print(
            f"! incomplete {why}: {listed}; finish with 'xres sweep --resume {run}', "
            f"recompute failed and oom pairs with --retry oom,failed{hint}"
        )
    if summary.get("cost"):
        print_cost(summary["cost"], console)
    n_bad = len(summary.get("failures", []))
    if n_bad:
        console.print(
            f"{n_bad} (resolution, pair) row(s) failed or ran out of memory and are "
            f"left out of the MMA; see 'failures' in --json"
        )


def _bootstrap_table(summary: dict, Table, box):
    """One line per bootstrapped resolution: overall area and its interval, the split
    intervals, how often it is X, and whether it is as good as X."""
    boot = summary["bootstrap"]
    table = Table(
        title=f"paired bootstrap, {boot['resamples']} resamples, seed {boot['seed']}",
        box=box.SIMPLE_HEAD,
        pad_edge=False,
        padding=(0, 0),
    )
    for name, justify in (
        ("px", "right"),
        ("area", "right"),
        ("95% CI", "left"),
        ("illum 95% CI", "left"),
        ("view 95% CI", "left"),
        ("P(X)", "right"),
        ("as good as X", "left"),
    ):
        table.add_column(name, justify=justify, no_wrap=True)
    for s in summary["resolutions"]:
        if s.get("p_best") is None:
            continue
        ci = s["area_ci"]
        vs = s["vs_x"]
        table.add_row(
            str(s["resolution"]),
            _fmt(s["area"]["overall"]),
            _interval(ci["overall"]),
            _interval(ci["i"]),
            _interval(ci["v"]),
            _fmt(s["p_best"]),
            f"{'yes' if vs['as_good'] else 'no'} ({vs['p_not_below']:.3f})",
        )
    return table


# -- the summary as files a paper or a spreadsheet reads (xres report --format) ------------
# -- InLoc --------------------------------------------------------------------------------
def print_inloc_result(
    result: InLocSweepResult, console: Console, store: RunStore | None = None
) -> None:
    """The InLoc table of ``result`` (an ``InLocSweepResult``, or any object with its
    ``rows``, ``scores`` and ``note``): per resolution, queries ok/failed and, with a ground
    truth, the percentage localised within each threshold (10 deg) for every floor and both,
    the best resolution of each column marked ``*``. With ``store``, also writes the official
    ImgList ``.mat`` and the online-benchmark ``.txt`` of every resolution into
    ``<run>/inloc/``."""
    from rich import box
    from rich.table import Table

    scores = getattr(result, "scores", None) or {}
    first = next(iter(scores.values()), None)
    floors = list(first.percent) if first is not None else []
    floors = [f for f in floors if f != "both"] + (["both"] if "both" in floors else [])
    best = {}
    if scores:
        from xres.eval.inloc_score import best_resolutions

        best = best_resolutions(scores)
    table = Table(title="InLoc", box=box.SIMPLE_HEAD, pad_edge=False, padding=(0, 1))
    table.add_column("px", justify="right")
    table.add_column("ok/failed", justify="right")
    if first is not None:
        table.add_column("floor")
        for t in first.thresholds:
            table.add_column(f"<= {t:g} m %", justify="right")
    for res, rows in sorted(result.rows.items()):
        ok = sum(r.status == "ok" for r in rows)
        head = [str(res), f"{ok}/{len(rows) - ok}"]
        if res not in scores:
            table.add_row(*head, *([""] * (1 + len(first.thresholds) if first else 0)))
            continue
        for k, floor in enumerate(floors):
            cells = [
                f"{p:.1f}{'*' if best.get((floor, t)) == res else ''}"
                for t, p in zip(first.thresholds, scores[res].percent[floor])
            ]
            table.add_row(
                *(head if k == 0 else ["", ""]), floor, *cells, end_section=k == len(floors) - 1
            )
    console.print(table)
    if scores:
        console.print(
            "(% of queries within the distance and 10 deg; * best resolution per "
            "floor and distance)"
        )
    if getattr(result, "note", None):
        console.print(result.note)
    if store is not None and result.rows:
        from xres.eval.inloc_sweep import export_results

        paths = export_results(store, Path(store.folder) / "inloc")
        console.print(
            f"results in the official ImgList .mat and benchmark .txt formats: "
            f"{Path(store.folder) / 'inloc'} ({len(paths)} files)"
        )


FORMATS = ("table", "csv", "json", "markdown", "latex")
CSV_COLUMNS = (
    "resolution",
    "split",
    "complete",
    "optimal",
    "best",
    "n_ok",
    "n_failed",
    "n_oom",
    "n_expected",
    *(f"mma_{t}" for t in range(1, 11)),
    "area",
    "area_lo",
    "area_hi",
    "p_best",
    "seconds_per_pair",
    "peak_mem_bytes",
)


def summary_records(summary: dict) -> list[dict]:
    """One flat record per (resolution, split), columns :data:`CSV_COLUMNS`; ``optimal``:
    this resolution is X (overall line only), ``best``: the best of its split; ``area_lo``,
    ``area_hi``: the 95% bootstrap interval (None without the bootstrap)."""
    optimal = summary["optimal"]
    records = []
    for s in summary["resolutions"]:
        for split in ("i", "v", "overall"):
            ci = (s.get("area_ci") or {}).get(split) or (None, None)
            mma = list(s["mma"][split]) + [None] * (10 - len(s["mma"][split]))
            records.append(
                {
                    "resolution": s["resolution"],
                    "split": split,
                    "complete": bool(s.get("complete", True)),
                    "optimal": split == "overall" and optimal.get("overall") == s["resolution"],
                    "best": optimal.get(split) == s["resolution"],
                    "n_ok": s["n_ok"],
                    "n_failed": s["n_failed"],
                    "n_oom": s["n_oom"],
                    "n_expected": s.get("n_expected"),
                    **{f"mma_{t}": mma[t - 1] for t in range(1, 11)},
                    "area": s["area"][split],
                    "area_lo": ci[0],
                    "area_hi": ci[1],
                    "p_best": s.get("p_best") if split == "overall" else None,
                    "seconds_per_pair": s.get("seconds_per_pair"),
                    "peak_mem_bytes": s.get("peak_mem_bytes"),
                }
            )
    return records


def to_csv(summary: dict) -> str:
    """:func:`summary_records` as CSV (header line, empty cells for None)."""
    import csv
    import io

    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=CSV_COLUMNS, lineterminator="\n")
    writer.writeheader()
    for record in summary_records(summary):
        writer.writerow({k: "" if v is None else v for k, v in record.items()})
    return buffer.getvalue()


def _paper_rows(summary: dict) -> tuple[list[str], list[list[tuple[str, bool]]], list[str]]:
    """(header, rows of (cell, bold), notes) of the table a paper pastes: per resolution the
    area of each split (with its 95% interval when bootstrapped) and the overall MMA at
    1/3/5/10 px; the best of each column of areas (X for the overall one) in bold."""
    optimal = summary["optimal"]
    header = ["px", "illum area", "view area", "overall area", *(f"MMA@{t}" for t in MMA_AT)]
    rows, notes = [], []
    for s in summary["resolutions"]:
        res = s["resolution"]
        mark = " (X)" if optimal.get("overall") == res else ""
        mark += "" if s.get("complete", True) else " !"
        row = [(f"{res}{mark}", False)]
        for split in ("i", "v", "overall"):
            ci = (s.get("area_ci") or {}).get(split)
            cell = _fmt(s["area"][split]) + (
                f" {_interval(ci)}" if ci and ci[0] is not None else ""
            )
            row.append((cell, optimal.get(split) == res))
        row += [(_fmt(s["mma"]["overall"][t - 1]), False) for t in MMA_AT]
        rows.append(row)
    manifest = summary.get("manifest", {})
    notes.append(
        f"{manifest.get('method', '?')} on {manifest.get('dataset', '?')}, top "
        f"{manifest.get('top', '?')}, protocol {run_protocol(manifest)}. Area under "
        f"the MMA curve over 1..6 px (max 5)"
        + ("; in brackets the 95% paired bootstrap interval" if summary.get("bootstrap") else "")
        + "; bold: best per split, X: optimal resolution."
    )
    if any(not s.get("complete", True) for s in summary["resolutions"]):
        notes.append("!: incomplete resolution (not every selected pair ok), never X or a best.")
    return header, rows, notes


def to_markdown(summary: dict) -> str:
    """The paper table (:func:`_paper_rows`) as a GitHub Markdown table and its caption."""
    header, rows, notes = _paper_rows(summary)
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---:" for _ in header) + "|"]
    for row in rows:
        lines.append("| " + " | ".join(f"**{c}**" if bold else c for c, bold in row) + " |")
    return "\n".join(lines) + "\n\n" + " ".join(notes) + "\n"


LATEX_SPECIAL = {
    "\\": r"\textbackslash{}",
    "&": r"\&",
    "%": r"\%",
    "$": r"\$",
    "#": r"\#",
    "_": r"\_",
    "{": r"\{",
    "}": r"\}",
    "~": r"\textasciitilde{}",
    "^": r"\textasciicircum{}",
}


def latex_escape(text: str) -> str:
    """``text`` with LaTeX's special characters escaped."""
    return "".join(LATEX_SPECIAL.get(c, c) for c in str(text))


def to_latex(summary: dict) -> str:
    """The paper table (:func:`_paper_rows`) as a LaTeX ``table`` with a ``tabular`` (plain
    ``\\hline`` rules: no package needed), the caption from the run's settings."""
    header, rows, notes = _paper_rows(summary)
    spec = "r" * len(header)
    body = [" & ".join(latex_escape(h) for h in header) + r" \\", r"\hline"]
    for row in rows:
        body.append(
            " & ".join(
                rf"\textbf{{{latex_escape(c)}}}" if bold else latex_escape(c) for c, bold in row
            )
            + r" \\"
        )
    return (
        "\n".join(
            [
                r"\begin{table}",
                r"\centering",
                rf"\caption{{{latex_escape(' '.join(notes))}}}",
                rf"\begin{{tabular}}{{{spec}}}",
                r"\hline",
                *body,
                r"\hline",
                r"\end{tabular}",
                r"\end{table}",
            ]
        )
        + "\n"
    )


def render(summary: dict, fmt: str) -> str:
    """The summary as ``csv``, ``json``, ``markdown`` or ``latex`` text."""
    if fmt == "csv":
        return to_csv(summary)
    if fmt == "json":
        return json.dumps(summary, indent=1) + "\n"
    if fmt == "markdown":
        return to_markdown(summary)
    if fmt == "latex":
        return to_latex(summary)
    raise ValueError(f"unknown format {fmt!r}; expected one of {', '.join(FORMATS[1:])}")
