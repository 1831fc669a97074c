"""InLoc figures on a hand-made run whose position errors are known, with a published result
file overlaid (scored against a ground truth made from that file's own poses)."""

from __future__ import annotations

import numpy as np
import pytest
from click.testing import CliRunner

from xres.cli import cli
from xres.data.inloc import (
    GroundTruthPose,
    cutout_floor,
    read_imglist,
    write_ground_truth,
)
from xres.eval import inloc_sweep as sweep
from xres.eval.inloc_score import CURVE_THRESHOLDS_M
from xres.eval.pose import camera_centre
from xres.plot.data import load_inloc_baselines, load_inloc_run
from xres.plot.inloc import inloc_bands_figure, inloc_curve_figure
from xres.store import RunStore

# position error (m) of each of the 6 queries per resolution (between the 0.01 m steps of the
# curve); None = no pose
ERRORS = {
    1600: [0.125, 0.335, 0.615, 1.475, None, None],
    3000: [0.125, 0.215, 0.335, 0.615, 0.935, None],
}
BANDS = {1600: [100 / 6, 200 / 6, 300 / 6], 3000: [200 / 6, 300 / 6, 500 / 6]}
PUBLISHED = "xrcnet_shortlist_3k.mat"


def moved(P, metres):
    R = P[:, :3]
    return np.hstack([R, (-R @ (camera_centre(P) + [metres, 0, 0]))[:, None]])


@pytest.fixture
def inloc_run(tmp_path, reference_dir):
    """3 queries of each floor of the published file; the ground truth is the file's own pose
    (so the file scores 100 % on the queries with a pose), the run's poses are moved."""
    base = tmp_path / "inloc"
    mat = reference_dir / "inloc" / PUBLISHED
    entries = [e for e in read_imglist(mat) if np.all(np.isfinite(e.P1))]
    picked = [e for e in entries if e.floor == "DUC1"][:3] + [
        e for e in entries if e.floor == "DUC2"
    ][:3]
    gt = write_ground_truth(
        base / "gt.mat", [GroundTruthPose(e.queryname, e.floor, e.P1) for e in picked]
    )
    manifest = {
        "method": "xrcnet",
        "dataset": "inloc",
        "resolutions": [1600, 3000],
        "options": {"checkpoint": "/m/xrcnet.pth", "gt": None},
    }
    with RunStore.create(base / "inloc-run", manifest) as store:
        sweep.ensure_table(store)
        for res, errors in ERRORS.items():
            for e, err in zip(picked, errors):
                P = None if err is None else moved(e.P1, err)
                cut = sweep.CutoutResult(
                    e.top1,
                    100,
                    90,
                    50 if P is not None else 0,
                    P,
                    None if P is not None else "too few inliers",
                )
                sweep.add_row(
                    store,
                    sweep.InLocRow(
                        res,
                        e.queryname,
                        "ok" if P is not None else "failed",
                        top1=e.top1,
                        n_inliers=cut.n_inliers,
                        P=P,
                        cutouts=[cut],
                    ),
                )
    assert {cutout_floor(e.top1) for e in picked} == {"DUC1", "DUC2"}
    return base / "inloc-run", gt, mat


def test_curves_and_published_overlay(inloc_run):
    folder, gt, mat = inloc_run
    run = load_inloc_run(folder, gt)
    assert run.n_queries == 6 and run.resolutions == [1600, 3000]
    published = load_inloc_baselines([f"{mat}:XRCNet 3k"], gt)
    plotted = inloc_curve_figure([run], published)
    axes = plotted.figure.axes
    assert [ax.get_title() for ax in axes] == [
        "DUC1 (3 queries)",
        "DUC2 (3 queries)",
        "all floors (6 queries)",
    ]
    assert axes[0].get_xlabel() == "distance threshold (m)"
    assert "localised" in axes[0].get_ylabel()
    title = plotted.figure._suptitle.get_text()
    assert "inloc" in title and "xrcnet.pth" in title and "6 queries" in title
    both = axes[2]
    curves = {ln.get_gid(): ln for ln in both.get_lines() if ln.get_gid()}
    assert set(curves) == {
        "inloc:inloc-run:1600:both",
        "inloc:inloc-run:3000:both",
        "inloc-baseline:XRCNet 3k:both",
    }
    for res, errors in ERRORS.items():
        line = curves[f"inloc:inloc-run:{res}:both"]
        np.testing.assert_allclose(line.get_xdata(), CURVE_THRESHOLDS_M)
        expected = [
            100 * sum(e is not None and e < t for e in errors) / 6 for t in CURVE_THRESHOLDS_M
        ]
        np.testing.assert_allclose(line.get_ydata(), expected)
        assert line.get_xdata()[0] == 0 and line.get_xdata()[-1] == 2.0
    # the published file scored against its own poses: every query within any distance > 0
    np.testing.assert_allclose(curves["inloc-baseline:XRCNet 3k:both"].get_ydata()[1:], 100)


def test_bands_figure(inloc_run):
    folder, gt, _ = inloc_run
    run = load_inloc_run(folder, gt)
    axes = inloc_bands_figure([run]).figure.axes
    both = axes[-1]
    assert both.get_xlabel() == "test resolution (px)"
    for j, t in enumerate((0.25, 0.5, 1.0)):
        (line,) = [ln for ln in both.get_lines() if ln.get_gid() == f"band:inloc-run:{t:g}:both"]
        np.testing.assert_array_equal(line.get_xdata(), [1600, 3000])
        np.testing.assert_allclose(line.get_ydata(), [BANDS[1600][j], BANDS[3000][j]])
        (star,) = [
            ln for ln in both.get_lines() if ln.get_gid() == f"band-best:inloc-run:{t:g}:both"
        ]
        assert star.get_xdata()[0] == 3000


def test_cli(inloc_run, tmp_path):
    folder, gt, mat = inloc_run
    out = tmp_path / "figs"
    result = CliRunner().invoke(
        cli,
        [
            "plot",
            str(folder),
            "--inloc-gt",
            str(gt),
            "--out",
            str(out),
            "--csv",
            "--baseline-mat",
            f"{mat}:XRCNet",
        ],
    )
    assert result.exit_code == 0, result.output
    for stem in ("inloc_curves", "inloc_bands"):
        assert (out / f"{stem}.png").stat().st_size > 0
    bands = (out / "inloc_bands.csv").read_text().splitlines()
    assert "inloc-run,3000,both,1,83.3333,True" in bands
    # no ground truth: a one-line error that says how to give one
    result = CliRunner().invoke(cli, ["plot", str(folder), "--out", str(out)])
    assert result.exit_code == 2 and "--inloc-gt" in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1


@pytest.mark.parametrize(
    "pipeline, label",
    [
        (None, "xres pipeline"),
        ({"lifting": "bilinear", "pnp": "xres", "rank": "inliers"}, "xres pipeline"),
        (
            {"lifting": "official", "pnp": "official", "rank": "densepv", "dsift": "vlfeat"},
            "official pipeline, DensePV (vlfeat)",
        ),
        (
            {"lifting": "official", "pnp": "official", "rank": "inliers"},
            "lifting official, PnP official, ranked by inliers",
        ),
    ],
)
def test_curves_say_which_pipeline(inloc_run, pipeline, label):
    from xres.plot.inloc import pipeline_label

    manifest = {} if pipeline is None else {"method_config": {"inloc_pipeline": pipeline}}
    assert pipeline_label(manifest) == label
    folder, gt, _ = inloc_run
    run = load_inloc_run(folder, gt)
    run.manifest = {**run.manifest, **manifest}
    both = inloc_curve_figure([run]).figure.axes[-1]
    labels = [ln.get_label() for ln in both.get_lines() if ln.get_gid()]
    assert labels == [f"1600 px ({label})", f"3000 px ({label})"]
