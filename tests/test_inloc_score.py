"""InLoc scoring (xres.eval.inloc_score, ``xres inloc-score``) on hand-made files whose
percentages are known, and on the published result files against a hand-made ground truth."""

from __future__ import annotations

import json

import numpy as np
import pytest
from click.testing import CliRunner
from conftest import require_shared

from xres.cli import cli
from xres.data.inloc import (
    GroundTruthPose,
    ImgListEntry,
    read_imglist,
    write_ground_truth,
    write_imglist,
)
from xres.eval import inloc_score as score
from xres.eval.pose import camera_centre


def rot_z(deg: float) -> np.ndarray:
    a = np.radians(deg)
    return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])


def pose(R: np.ndarray, C) -> np.ndarray:
    """[R | t] of a camera with centre C."""
    return np.hstack([R, (-R @ np.asarray(C, float))[:, None]])


def moved(P: np.ndarray, metres: float) -> np.ndarray:
    """P with its camera centre moved by ``metres`` along x."""
    return pose(P[:, :3], camera_centre(P) + [metres, 0, 0])


BASE = pose(rot_z(30), [1.0, 2.0, 1.5])
C1, C2 = "DUC1/024/DUC_cutout_024_0_0.jpg", "DUC2/027/DUC_cutout_027_30_0.jpg"
NAN = np.full((3, 4), np.nan)


def handmade():
    """8 GT queries (4 per floor); expected: DUC1 25/50/75, DUC2 25/25/25, both 25/37.5/50."""
    gt = {
        f"IMG_{i}.JPG": GroundTruthPose(f"IMG_{i}.JPG", "DUC1" if i < 5 else "DUC2", BASE)
        for i in range(1, 9)
    }
    res = [
        ImgListEntry("IMG_1.JPG", [C1, C2], np.ones(2), [BASE, NAN]),  # exact
        ImgListEntry("IMG_2.JPG", [C1], np.ones(1), [moved(BASE, 0.3)]),  # 0.5, 1
        ImgListEntry("IMG_3.JPG", [C1], np.ones(1), [moved(BASE, 0.7)]),  # 1
        ImgListEntry(
            "IMG_4.JPG",
            [C1],
            np.ones(1),  # 15 deg off
            [pose(rot_z(45), camera_centre(BASE))],
        ),
        ImgListEntry("IMG_5.JPG", [C2, C1], np.ones(2), [NAN, BASE]),  # NaN P{1}
        ImgListEntry("IMG_6.JPG", [C1, C2], np.ones(2), [BASE, BASE]),  # wrong floor
        ImgListEntry("IMG_7.JPG", [C2], np.ones(1), [pose(rot_z(39), camera_centre(BASE))]),
        # IMG_8 missing from the result; IMG_9 not in the ground truth
        ImgListEntry("IMG_9.JPG", [C1], np.ones(1), [BASE]),
    ]
    return gt, res


def test_pose_error():
    pos, ori = score.pose_error(moved(BASE, 0.3), BASE)
    assert pos == pytest.approx(0.3) and ori == pytest.approx(0, abs=1e-6)
    pos, ori = score.pose_error(pose(rot_z(45), [1, 2, 1.5]), BASE)
    assert pos == pytest.approx(0, abs=1e-12) and ori == pytest.approx(15)


def test_known_percentages():
    gt, res = handmade()
    s = score.score_entries(res, gt)
    assert s.floors == ["DUC1", "DUC2", "both"]
    assert s.counts == {"DUC1": 4, "DUC2": 4, "both": 8}
    np.testing.assert_allclose(s.percent["DUC1"], [25, 50, 75])
    np.testing.assert_allclose(s.percent["DUC2"], [25, 25, 25])  # 9 deg: still localised
    np.testing.assert_allclose(s.percent["both"], [25, 37.5, 50])
    status = {e.queryname: e.status for e in s.errors}
    assert status == {
        "IMG_1.JPG": "ok",
        "IMG_2.JPG": "ok",
        "IMG_3.JPG": "ok",
        "IMG_4.JPG": "ok",
        "IMG_5.JPG": "no pose",
        "IMG_6.JPG": "wrong floor",
        "IMG_7.JPG": "ok",
        "IMG_8.JPG": "missing",
    }
    # a tighter angle fails IMG_7 (9 deg); a looser one admits IMG_4 (15 deg)
    np.testing.assert_allclose(
        score.score_entries(res, gt, max_angle_deg=5).percent["DUC2"], [0, 0, 0]
    )
    np.testing.assert_allclose(
        score.score_entries(res, gt, max_angle_deg=20).percent["DUC1"], [50, 75, 100]
    )


def test_curve_and_bands():
    gt, res = handmade()
    s = score.score_entries(res, gt)
    t, pct = s.curve("DUC1")
    assert t[0] == 0 and t[-1] == 2 and len(t) == 201
    assert pct[0] == 0  # "below" the threshold: an exact pose is not below 0 m
    assert pct[np.searchsorted(t, 0.2)] == 25 and pct[np.searchsorted(t, 0.31)] == 50
    assert pct[-1] == 75
    _, pct2 = score.localisation_curve(np.array([0.1, 0.6, np.inf, np.inf]), [0.5, 1.0])
    np.testing.assert_allclose(pct2, [25, 50])
    worse = score.score_entries(res[:1], gt)
    res_, bands = score.bands_by_resolution({1600: worse, 3200: s})
    assert res_.tolist() == [1600, 3200]
    np.testing.assert_allclose(bands[0.5], [12.5, 37.5])
    best = score.best_resolutions({1600: worse, 3200: s})
    assert best[("both", 1.0)] == 3200 and best[("DUC1", 0.25)] == 1600  # tie: lowest


def test_cli_handmade(tmp_path):
    gt, res = handmade()
    gt_path = write_ground_truth(tmp_path / "gt.mat", list(gt.values()))
    r_path = write_imglist(tmp_path / "result.mat", res)
    run = CliRunner().invoke(cli, ["inloc-score", str(r_path), "--gt", str(gt_path), "--json"])
    assert run.exit_code == 0, run.output
    got = json.loads(run.output)[str(r_path)]
    assert got["percent"] == {"DUC1": [25, 50, 75], "DUC2": [25, 25, 25], "both": [25, 37.5, 50]}
    run = CliRunner().invoke(cli, ["inloc-score", str(r_path), "--gt", str(gt_path)])
    assert run.exit_code == 0 and "37.5" in run.output and "both (8)" in run.output


def test_cli_errors(tmp_path):
    _, res = handmade()
    r_path = write_imglist(tmp_path / "result.mat", res)
    run = CliRunner().invoke(cli, ["inloc-score", str(r_path), "--gt", str(tmp_path / "no")])
    assert run.exit_code == 2 and "error: ground-truth file not found" in run.output
    (tmp_path / "bad.mat").write_text("not a mat")
    run = CliRunner().invoke(cli, ["inloc-score", str(r_path), "--gt", str(tmp_path / "bad.mat")])
    assert run.exit_code == 2 and "not a readable .mat" in run.output
    assert len(run.output.strip().splitlines()) == 1


def test_published_results_scored_against_handmade_gt(tmp_path):
    """A GT made from xrcnet_shortlist_4k.mat's own P{1}: 10 DUC1 queries exact, 5 DUC2
    queries 0.4 m off, 3 DUC1-top-1 queries listed under DUC2 (wrong floor)."""
    ref = require_shared("reference", "inloc")
    entries = read_imglist(ref / "xrcnet_shortlist_4k.mat")
    duc1 = [e for e in entries if e.floor == "DUC1"]
    duc2 = [e for e in entries if e.floor == "DUC2"]
    gt = (
        [GroundTruthPose(e.queryname, "DUC1", e.P1) for e in duc1[:10]]
        + [GroundTruthPose(e.queryname, "DUC2", moved(e.P1, 0.4)) for e in duc2[:5]]
        + [GroundTruthPose(e.queryname, "DUC2", e.P1) for e in duc1[10:13]]
    )
    gt_path = write_ground_truth(tmp_path / "gt.mat", gt)
    s = score.score_file(ref / "xrcnet_shortlist_4k.mat", gt_path)
    assert s.counts == {"DUC1": 10, "DUC2": 8, "both": 18}
    np.testing.assert_allclose(s.percent["DUC1"], [100, 100, 100])
    np.testing.assert_allclose(s.percent["DUC2"], [0, 62.5, 62.5])
    np.testing.assert_allclose(s.percent["both"], [1000 / 18, 1500 / 18, 1500 / 18])
    files = sorted(ref.glob("*.mat"))
    run = CliRunner().invoke(cli, ["inloc-score", *map(str, files), "--gt", str(gt_path), "--json"])
    assert run.exit_code == 0, run.output
    got = json.loads(run.output)
    assert len(got) == 7
    assert all(0 <= v <= 100 for r in got.values() for p in r["percent"].values() for v in p)
    assert got[str(ref / "xrcnet_shortlist_4k.mat")]["percent"]["DUC1"] == [100, 100, 100]
