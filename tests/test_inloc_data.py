"""The InLoc release readers and writers (xres.data.inloc) on tiny hand-made files."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.io
from conftest import require_shared

from xres.data import inloc
from xres.data.inloc import GroundTruthPose, ImgListEntry
from xres.errors import XresError

NAME = "DUC1/024/DUC_cutout_024_330_0.jpg"


def rigid(angle_deg: float, t) -> np.ndarray:
    a = np.radians(angle_deg)
    P = np.eye(4)
    P[:2, :2] = [[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]
    P[:3, 3] = t
    return P


def test_cutout_paths(tmp_path):
    c = inloc.parse_cutout_name(NAME)
    assert (c.floor, c.scan, c.building) == ("DUC1", "024", "DUC")
    assert inloc.cutout_floor(NAME) == "DUC1"
    assert inloc.cutout_path(tmp_path, NAME) == tmp_path / "database/cutouts" / NAME
    assert inloc.xyz_path(tmp_path, NAME).name == "DUC_cutout_024_330_0.jpg.mat"
    assert inloc.alignment_path(tmp_path, NAME) == (
        tmp_path / "database/alignments/DUC1/transformations/DUC_trans_024.txt"
    )
    with pytest.raises(XresError, match="cutout name"):
        inloc.parse_cutout_name("DUC_cutout_024_330_0.jpg")


def test_find_queries(tmp_path):
    with pytest.raises(XresError, match="no queries found"):
        inloc.find_queries(tmp_path)
    with pytest.raises(XresError, match="not a folder"):
        inloc.find_queries(tmp_path / "absent")
    q = tmp_path / "query/iphone7"
    q.mkdir(parents=True)
    for n in ("IMG_0732.JPG", "IMG_0731.JPG", "notes.txt"):
        (q / n).write_bytes(b"x")
    assert inloc.find_queries(tmp_path) == ["IMG_0731.JPG", "IMG_0732.JPG"]


def test_alignment_reads_p_after_not_p_before(tmp_path):
    after, before = rigid(30, [1, 2, 3]), rigid(-10, [5, 5, 5])
    path = tmp_path / "DUC_trans_024.txt"
    inloc.write_alignment(path, after, before)
    lines = path.read_text().splitlines()
    assert [float(v) for v in lines[7].split()] == pytest.approx(after[0])
    np.testing.assert_allclose(inloc.read_alignment(path), after, atol=1e-11)


@pytest.mark.parametrize(
    "text, match",
    [
        ("a\n" * 7 + "1 0 0 0\n0 1 0 0\n0 0 1 0\n", "line 11"),  # 3 rows
        ("a\n" * 7 + "1 0 0\n0 1 0\n0 0 1\n0 0 0\n", "line 8"),  # 3 columns
        ("a\n" * 7 + "1 0 0 0\n0 1 0 0\n0 0 1 0\n1 1 1 1\n", "last row"),  # not rigid
    ],
)
def test_alignment_wrong_shape(tmp_path, text, match):
    path = tmp_path / "t.txt"
    path.write_text(text)
    with pytest.raises(XresError, match=match):
        inloc.read_alignment(path)
    with pytest.raises(FileNotFoundError):
        inloc.read_alignment(tmp_path / "absent.txt")


def test_xyzcut(tmp_path):
    xyz = np.random.default_rng(0).normal(size=(4, 5, 3)).astype(np.float32)
    xyz[0, 0] = np.nan
    scipy.io.savemat(tmp_path / "a.jpg.mat", {"XYZcut": xyz, "RGBcut": np.zeros((4, 5, 3))})
    got = inloc.read_xyzcut(tmp_path / "a.jpg.mat")
    assert got.dtype == np.float64 and got.shape == (4, 5, 3)
    np.testing.assert_array_equal(np.isnan(got), np.isnan(xyz))
    scipy.io.savemat(tmp_path / "b.jpg.mat", {"XYZcut": np.zeros((4, 5))})
    with pytest.raises(XresError, match="expected numeric"):
        inloc.read_xyzcut(tmp_path / "b.jpg.mat")
    scipy.io.savemat(tmp_path / "c.jpg.mat", {"other": np.zeros(3)})
    with pytest.raises(XresError, match="no XYZcut"):
        inloc.read_xyzcut(tmp_path / "c.jpg.mat")
    (tmp_path / "d.jpg.mat").write_bytes(b"not a mat file at all")
    with pytest.raises(XresError, match="not a readable"):
        inloc.read_xyzcut(tmp_path / "d.jpg.mat")
    with pytest.raises(FileNotFoundError):
        inloc.read_xyzcut(tmp_path / "e.jpg.mat")


def entries() -> list[ImgListEntry]:
    P = np.hstack([np.eye(3), [[1.0], [2.0], [3.0]]])
    return [
        ImgListEntry(
            "IMG_0001.JPG",
            [NAME, "DUC2/027/DUC_cutout_027_0_0.jpg"],
            np.array([50.0, 3.0]),
            [P, np.full((3, 4), np.nan)],
        ),
        ImgListEntry(
            "IMG_0002.JPG",
            ["DUC2/027/DUC_cutout_027_30_0.jpg"],
            np.array([0.0]),
            [np.full((3, 4), np.nan)],
        ),
    ]


def test_imglist_roundtrip_and_format(tmp_path):
    path = inloc.write_imglist(tmp_path / "r.mat", entries())
    raw = scipy.io.loadmat(path)["ImgList"]
    assert raw.shape == (1, 2) and set(raw.dtype.names) == {
        "queryname",
        "topNname",
        "topNscore",
        "P",
    }
    assert raw[0, 0]["topNname"].shape == (1, 2) and raw[0, 0]["P"][0, 0].shape == (3, 4)
    back = inloc.read_imglist(path)
    assert [e.queryname for e in back] == ["IMG_0001.JPG", "IMG_0002.JPG"]
    assert back[0].topNname == entries()[0].topNname and back[0].floor == "DUC1"
    np.testing.assert_array_equal(back[0].P1, entries()[0].P1)
    assert np.isnan(back[1].P1).all()


def test_published_results_load_and_roundtrip(tmp_path):
    ref = require_shared("reference", "inloc")
    files = sorted(ref.glob("*.mat"))
    assert len(files) == 7
    for f in files:
        got = inloc.read_imglist(f)
        assert len(got) == 356 and all(len(e.topNname) == 10 and len(e.P) == 10 for e in got)
        assert got[0].queryname == "IMG_0731.JPG"
    got = inloc.read_imglist(ref / "xrcnet_shortlist_4k.mat")
    back = inloc.read_imglist(inloc.write_imglist(tmp_path / "x.mat", got))
    for a, b in zip(got, back):
        assert a.queryname == b.queryname and a.topNname == b.topNname
        np.testing.assert_array_equal(a.topNscore, b.topNscore)
        np.testing.assert_array_equal(np.stack(a.P), np.stack(b.P))
    short = inloc.read_shortlist(ref / "densePV_top10_shortlist_cvpr18.mat", top=3)
    assert len(short) == 356 and all(len(v) == 3 for v in short.values())


def test_imglist_errors(tmp_path):
    scipy.io.savemat(tmp_path / "a.mat", {"Other": np.zeros(2)})
    with pytest.raises(XresError, match="no ImgList"):
        inloc.read_imglist(tmp_path / "a.mat")
    scipy.io.savemat(tmp_path / "b.mat", {"ImgList": np.zeros((1, 2), dtype=[("x", "O")])})
    with pytest.raises(XresError, match="queryname and topNname"):
        inloc.read_imglist(tmp_path / "b.mat")
    with pytest.raises(FileNotFoundError):
        inloc.read_imglist(tmp_path / "absent.mat")


def test_benchmark_txt(tmp_path):
    from scipy.spatial.transform import Rotation

    R = Rotation.from_euler("zyx", [100, -20, 5], degrees=True).as_matrix()
    e = entries()
    e[0].P[0] = np.hstack([R, [[0.5], [-1.0], [2.0]]])
    path = inloc.write_benchmark_txt(tmp_path / "r.txt", e)
    lines = path.read_text().splitlines()
    assert len(lines) == 1  # the NaN pose is left out
    name, *values = lines[0].split()
    assert name == "IMG_0001.JPG" and len(values) == 7 and float(values[0]) >= 0
    np.testing.assert_allclose(inloc.read_benchmark_txt(path)["IMG_0001.JPG"], e[0].P[0], atol=1e-9)
    q = inloc.rotation_to_quaternion(R)
    q_ref = Rotation.from_matrix(R).as_quat()[[3, 0, 1, 2]]
    np.testing.assert_allclose(q, q_ref * np.sign(q_ref[0]), atol=1e-12)


def test_ground_truth(tmp_path):
    P = np.hstack([np.eye(3), np.zeros((3, 1))])
    path = inloc.write_ground_truth(
        tmp_path / "gt.mat",
        [
            GroundTruthPose("IMG_0001.JPG", "DUC1", P, "DUC1/DUC_scan_024.ptx"),
            GroundTruthPose("IMG_0002.JPG", "DUC2", P),
        ],
    )
    raw = scipy.io.loadmat(path)
    assert {"DUC1_RefList", "DUC2_RefList"} <= set(raw)
    assert set(raw["DUC1_RefList"].dtype.names) == {
        "queryname",
        "reldbname",
        "P",
        "label",
        "med_reproj_err",
    }
    gt = inloc.read_ground_truth(path)
    assert {q: g.floor for q, g in gt.items()} == {"IMG_0001.JPG": "DUC1", "IMG_0002.JPG": "DUC2"}
    assert gt["IMG_0001.JPG"].reldbname == "DUC1/DUC_scan_024.ptx"
    scipy.io.savemat(tmp_path / "bad.mat", {"ImgList": np.zeros(3)})
    with pytest.raises(XresError, match="RefList"):
        inloc.read_ground_truth(tmp_path / "bad.mat")
    (tmp_path / "junk.mat").write_text("junk")
    with pytest.raises(XresError, match="not a readable"):
        inloc.read_ground_truth(tmp_path / "junk.mat")
    with pytest.raises(XresError, match="not found"):
        inloc.read_ground_truth(tmp_path / "absent.mat")
