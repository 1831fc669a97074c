"""The InLoc pipelines side by side on a synthetic scene: what each official rule changes.

    python benchmarks/inloc_pipeline.py                       # 320 x 240, 2 queries/floor
    python benchmarks/inloc_pipeline.py --size 640 --queries 3

For each matcher (the scene's exact matches, and SIFT through ``--method sift``) and each
pipeline (official; official with OpenCV dense SIFT; official lifting + PnP ranked by inliers;
xres's own; xres lifting + official PnP + DensePV), one sweep at the scene's size: percent of
queries within 0.25 / 0.5 / 1 m (10 deg), median position / orientation error of ``P{1}``,
and the DensePV seconds per query (render + dense SIFT of its up to 10 poses, scans read
once). Then the two dense SIFT backends' DensePV scores of the same poses: rank correlation
and top-1 agreement.
"""

from __future__ import annotations

import argparse
import dataclasses
import sqlite3
import tempfile
from pathlib import Path

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--size", type=int, default=320, help="scene width (4:3), px")
    ap.add_argument("--queries", type=int, default=2, help="queries per floor")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()

    from scipy.stats import spearmanr

    from xres.data.inloc_synth import SceneMatcher, make_inloc_scene
    from xres.eval import inloc_sweep as S
    from xres.eval.inloc_score import pose_error
    from xres.methods.registry import build_method

    W, H = args.size, args.size * 3 // 4
    off = S.OFFICIAL_PIPELINE
    pipelines = {
        "official (vlfeat)": dataclasses.replace(off, dsift="vlfeat"),
        "official (opencv dsift)": dataclasses.replace(off, dsift="opencv"),
        "official, ranked by inliers": dataclasses.replace(off, rank="inliers"),
        "xres lifting+PnP, DensePV": dataclasses.replace(
            S.XRES_PIPELINE, rank="densepv", dsift="vlfeat"
        ),
        "xres (bilinear, xres PnP, inliers)": S.XRES_PIPELINE,
    }
    with tempfile.TemporaryDirectory() as tmp:
        scene = make_inloc_scene(
            Path(tmp) / "scene", seed=args.seed, size=(W, H), queries_per_floor=args.queries
        )
        print(
            f"scene: {W} x {H}, {len(scene.queries)} queries, {len(scene.cutouts)} cutouts;"
            f" DensePV at {-(-W // 8)} x {-(-H // 8)}"
        )
        matchers = {"exact": SceneMatcher(scene.root), "sift": build_method("sift")}
        rows = {}
        print(
            "| matcher | pipeline | % <= 0.25 / 0.5 / 1 m | median pos (m) | median ori "
            "(deg) | DensePV s / query |"
        )
        print("|---|---|---|---:|---:|---:|")
        for mname, matcher in matchers.items():
            for pname, pipe in pipelines.items():
                result = S.run_inloc_sweep(
                    sqlite3.connect(":memory:"),
                    matcher,
                    [W],
                    scene.root,
                    scene.shortlist,
                    gt=scene.gt,
                    top=2000,
                    pipeline=pipe,
                )
                rr = result.rows[W]
                rows[mname, pname] = rr
                errs = np.array(
                    [
                        pose_error(r.P, scene.poses[r.query])
                        if r.P is not None
                        else (np.inf, np.inf)
                        for r in rr
                    ]
                )
                pv = np.mean([sum(c.pv_seconds for c in r.cutouts) for r in rr])
                pct = " / ".join(f"{p:.0f}" for p in result.scores[W].percent["both"])
                print(
                    f"| {mname} | {pname} | {pct} | {np.median(errs[:, 0]):.4f} | "
                    f"{np.median(errs[:, 1]):.3f} | "
                    f"{pv:.3f} |"
                    if pipe.rank == "densepv"
                    else f"| {mname} | {pname} | {pct} | {np.median(errs[:, 0]):.4f} | "
                    f"{np.median(errs[:, 1]):.3f} | - |"
                )
        for mname in matchers:
            a = rows[mname, "official (vlfeat)"]
            b = rows[mname, "official (opencv dsift)"]
            sa = [c.score for r in a for c in r.cutouts if c.P is not None]
            sb = [c.score for r in b for c in r.cutouts if c.P is not None]
            same = sum(x.top1 == y.top1 for x, y in zip(a, b))
            print(
                f"{mname}: DensePV scores vlfeat vs opencv over {len(sa)} poses: Spearman "
                f"{spearmanr(sa, sb).statistic:.3f}; same top-1 in {same} of {len(a)} "
                f"queries"
            )


if __name__ == "__main__":
    main()
