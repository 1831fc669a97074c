"""Tables and JSON from a run store (used by ``xres sweep`` at the end and ``xres report``).

:func:`run_summary` reads a store into a JSON-able dict::

    {"run": folder, "manifest": {...}, "resolutions": [per-resolution summary, see
     xres.eval.metrics.summarise], "optimal": {"overall": X, "i": Xi, "v": Xv},
     "optimal_homography": {"overall", "i", "v"} (largest homography AUC@3 px),
     "protocol": "xres" | "official",
     "failures": [{"resolution", "pair", "status", "reason"}, ...]}

:func:`print_table` prints it as a rich table (stdout): per resolution three lines (i, v,
all) with MMA@1/3/5/10 px, the area over 1..6 px (max 5), seconds per pair, peak memory and
the pairs that failed; the optimal X (largest overall area) and the best per split are marked
with ``*``. Beside MMA, the homography accuracy (:mod:`xres.eval.homography`): the fraction of
pairs whose corner error is within 1/3/5 px and the AUC up to 1/3/5 px, with its own X (largest
overall AUC@3 px, marked ``H``), which can differ from MMA's.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

from xres.eval.metrics import optimal_homography, optimal_resolution, summarise
from xres.store import RunStore

SPLIT_NAMES = {"i": "illum", "v": "view", "overall": "all"}
MMA_AT = (1, 3, 5, 10)


def run_summary(store: RunStore) -> dict:
    rows = store.rows()
    manifest = store.manifest
    protocol = run_protocol(manifest)
    summary = summarise(rows, protocol)
    return _clean({
        "run": str(store.folder),
        "manifest": manifest,
        "resolutions": summary,
        "optimal": optimal_resolution(summary),
        "optimal_homography": optimal_homography(summary),
        "protocol": protocol,
        "failures": [{"resolution": r.resolution, "pair": r.pair, "status": r.status,
                      "reason": r.reason} for r in rows if r.status != "ok"],
    })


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


def _homography_cells(s: dict, split: str, optimal_h: dict) -> tuple[str, str]:
    """The two homography cells of one (resolution, split) line; ``-`` when not computed."""
    h = s.get("homography")
    if not h:
        return "-", "-"
    mark = "*" if optimal_h.get(split) == s["resolution"] else " "
    if split == "overall" and optimal_h.get("overall") == s["resolution"]:
        mark = "H"
    return ("/".join(_fmt(v, 2) for v in h["within"][split]),
            "/".join(_fmt(v, 2) for v in h["auc"][split]) + mark)


def _print_no_match_note(summary: dict, console) -> None:
    """Under the official protocol a pair without matches makes its split's MMA NaN."""
    if summary.get("protocol") != "official":
        return
    hit = [f"{s['resolution']} px: {s['n_no_match']}" for s in summary["resolutions"]
           if s.get("n_no_match")]
    if hit:
        console.print(f"protocol official: pair(s) without matches ({', '.join(hit)}) make "
                      f"the MMA of their split and the overall MMA NaN there, as the official "
                      f"script's 0 / 0 (protocol xres counts them as 0)")


def _print_homography_x(summary: dict, console) -> None:
    optimal_h = summary.get("optimal_homography") or {}
    x = optimal_h.get("overall")
    if x is None:
        console.print("homography X: none (no resolution has homography errors for all its "
                      "ok pairs; runs of an older xres did not compute them)")
        return
    s = next(r for r in summary["resolutions"] if r["resolution"] == x)
    h = s["homography"]
    console.print(f"homography X = {x} px (AUC@3 px {h['auc']['overall'][1]:.3f}; "
                  f"{h['n_failed']} of {h['n_pairs']} pairs without a homography); MMA's X "
                  f"= {summary['optimal'].get('overall')} px")
    console.print("(H: RANSAC homography from the matches, mean error of image 1's corners, "
                  "native px; fraction of pairs within 1/3/5 px and AUC of the error curve up "
                  "to 1/3/5 px; H marks the largest overall AUC@3)")


def print_table(summary: dict, console=None) -> None:
    """Print the per-resolution table and the optimal X (stdout by default)."""
    from rich import box
    from rich.table import Table

    if console is None:
        from xres.console import out as console
    manifest = summary.get("manifest", {})
    optimal = summary["optimal"]
    title = (f"{manifest.get('method', '?')} on {manifest.get('dataset', '?')}, top "
             f"{manifest.get('top', '?')}, {manifest.get('device', '?')}, protocol "
             f"{run_protocol(manifest)}")
    optimal_h = summary.get("optimal_homography") or {}
    table = Table(title=title, box=box.SIMPLE_HEAD, pad_edge=False, padding=(0, 0))
    for name, justify in (("X px", "right"), ("split", "left"),
                          *((f"@{t}", "right") for t in MMA_AT), ("area", "left"),
                          ("H <=1/3/5 px", "right"), ("H AUC@1/3/5", "left"),
                          ("s/pair", "right"), ("peak mem", "right"), ("ok/fail/oom", "right")):
        table.add_column(name, justify=justify, no_wrap=True)
    for s in summary["resolutions"]:
        res = s["resolution"]
        for j, split in enumerate(("i", "v", "overall")):
            mma = s["mma"][split]
            mark = "*" if optimal.get(split) == res else " "
            first = j == 0
            table.add_row(
                (f"{res}" + (" X" if optimal.get("overall") == res else "")) if first else "",
                SPLIT_NAMES[split],
                *[_fmt(mma[t - 1]) for t in MMA_AT],
                _fmt(s["area"][split]) + mark,
                *_homography_cells(s, split, optimal_h),
                _fmt(s["seconds_per_pair"], 2) if first else "",
                format_bytes(s["peak_mem_bytes"]) if first else "",
                f"{s['n_ok']}/{s['n_failed']}/{s['n_oom']}" if first else "",
                end_section=split == "overall",
            )
    console.print(table)
    _print_no_match_note(summary, console)
    if optimal.get("overall") is None:
        console.print("optimal X: none (no resolution has a successful pair)")
        return
    by_res = {s["resolution"]: s for s in summary["resolutions"]}

    def describe(split: str) -> str:
        x = optimal.get(split)
        return "-" if x is None else f"{x} px (area {by_res[x]['area'][split]:.3f})"

    console.print(f"optimal X = {describe('overall')}; best illumination: {describe('i')}; "
                  f"best viewpoint: {describe('v')}")
    _print_homography_x(summary, console)
    console.print("(MMA at 1/3/5/10 px; area under the MMA curve over 1..6 px, max 5; "
                  "* best per split, X = optimal: largest overall area)")
    n_bad = len(summary.get("failures", []))
    if n_bad:
        console.print(f"{n_bad} (resolution, pair) row(s) failed or ran out of memory and are "
                      f"left out of the MMA; see 'failures' in --json")
