"""The InLoc pipeline end to end on synthetic scenes (xres.data.inloc_synth) whose poses are
known exactly: exact matches, OpenCV SIFT through the Method interface, resume, bad input."""

from __future__ import annotations

import dataclasses
import json
import shutil

import numpy as np
import pytest
from click.testing import CliRunner

from xres.cli import cli
from xres.data import inloc
from xres.data.inloc_synth import SceneMatcher, make_inloc_scene
from xres.errors import XresError
from xres.eval import inloc_sweep as sweep
from xres.eval.inloc_score import pose_error
from xres.methods.base import Matches
from xres.store import RunStore

RES = 320
XRES = sweep.XRES_PIPELINE  # xres's own pipeline: exact on exact matches


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    """2 floors x 2 scans x 6 cutouts (320 x 240), 2 queries per floor, top-10 shortlists
    whose first cutout is on the other floor."""
    return make_inloc_scene(
        tmp_path_factory.mktemp("inloc") / "scene", seed=0, size=(320, 240), queries_per_floor=2
    )


@pytest.fixture(scope="module")
def tiny_scene(tmp_path_factory):
    return make_inloc_scene(
        tmp_path_factory.mktemp("inloc") / "tiny",
        seed=1,
        size=(160, 120),
        yaw_step=90,
        queries_per_floor=2,
        shortlist_size=6,
        distractors=1,
    )


@pytest.fixture
def tiny(tiny_scene, tmp_path):
    """A copy of a smaller scene, to damage: 160 x 120, 4 cutouts per scan, 6 per query."""
    root = tmp_path / "tiny"
    shutil.copytree(tiny_scene.root, root)
    return dataclasses.replace(
        tiny_scene,
        root=root,
        shortlist=root / tiny_scene.shortlist.name,
        gt=root / tiny_scene.gt.name,
    )


def new_store(path):
    return RunStore.create(path, {"method": "test", "dataset": "inloc"})


class Counting:
    """Wraps a method and counts match calls."""

    def __init__(self, method):
        self.method, self.calls = method, 0
        self.name = method.name

    def describe(self):
        return self.method.describe()

    def match(self, a, b, resolution, top):
        self.calls += 1
        return self.method.match(a, b, resolution, top)


class Empty:
    name = "empty"

    def describe(self):
        return {}

    def match(self, a, b, resolution, top):
        return Matches(np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0))


class Sift:
    """OpenCV SIFT + ratio test behind the Method interface (native-pixel keypoints)."""

    name = "sift-test"

    def describe(self):
        return {}

    def _features(self, image, resolution):
        import cv2

        h, w = image.shape[:2]
        s = resolution / max(h, w)
        gray = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
        if s != 1:
            gray = cv2.resize(gray, (round(w * s), round(h * s)), interpolation=cv2.INTER_AREA)
        kp, desc = cv2.SIFT_create(nfeatures=2000).detectAndCompute(gray, None)
        pts = np.array([k.pt for k in kp], dtype=float).reshape(-1, 2)
        return (pts + 0.5) / s - 0.5, desc

    def match(self, a, b, resolution, top):
        import cv2

        pa, da = self._features(a, resolution)
        pb, db = self._features(b, resolution)
        if da is None or db is None or len(da) < 2 or len(db) < 2:
            return Empty().match(a, b, resolution, top)
        pairs = [
            (m.queryIdx, m.trainIdx, 1 - m.distance / n.distance)
            for m, n in cv2.BFMatcher().knnMatch(da, db, k=2)
            if m.distance < 0.8 * n.distance
        ]
        pairs = sorted(pairs, key=lambda p: -p[2])[:top]
        ia = np.array([p[0] for p in pairs], dtype=int)
        ib = np.array([p[1] for p in pairs], dtype=int)
        return Matches(
            pa[ia].reshape(-1, 2), pb[ib].reshape(-1, 2), np.array([p[2] for p in pairs])
        )


def check_localised(result, scene, resolution, max_m, max_deg, n_cutouts=10):
    rows = {r.query: r for r in result.rows[resolution]}
    assert sorted(rows) == sorted(scene.queries)
    for q, row in rows.items():
        assert row.status == "ok", row.reason
        assert inloc.cutout_floor(row.top1) == scene.floors[q]
        pos, ori = pose_error(row.P, scene.poses[q])
        assert pos < max_m and ori < max_deg, (q, pos, ori)
        entry = row.to_imglist_entry()
        assert entry.top1 == row.top1 and np.array_equal(entry.P1, row.P)
        assert entry.topNscore[0] == max(entry.topNscore) == row.n_inliers
        assert sorted(entry.topNname) == sorted(scene.shortlists[q][:n_cutouts])
        assert scene.shortlists[q][0] != row.top1  # the other-floor first cutout was beaten


def test_scene_layout(scene):
    assert inloc.find_queries(scene.root) == scene.queries
    short = inloc.read_shortlist(scene.shortlist)
    assert list(short) == scene.queries and all(len(v) == 10 for v in short.values())
    name = scene.cutouts[0]
    xyz = inloc.read_xyzcut(inloc.xyz_path(scene.root, name))
    assert xyz.shape == (240, 320, 3) and np.isnan(xyz).any() and np.isfinite(xyz).mean() > 0.5
    P = inloc.read_alignment(inloc.alignment_path(scene.root, name))
    assert np.allclose(P[:3, :3] @ P[:3, :3].T, np.eye(3))
    gt = inloc.read_ground_truth(scene.gt)
    assert {q: g.floor for q, g in gt.items()} == scene.floors
    # the scan of the cutout: its points, moved by P_after, lie on the room's surfaces
    scan = inloc.read_scan(inloc.scan_path(scene.root, name))
    world = scan.xyz @ P[:3, :3].T + P[:3, 3]
    assert scan.xyz.shape[0] > 100_000 and scan.rgb.dtype == np.uint8 and scan.rgb.any()
    assert world.min(axis=0) == pytest.approx([0, 0, 0], abs=1e-4)
    assert world.max(axis=0) == pytest.approx([8, 6, 3], abs=1e-4)
    on_a_wall = np.min(np.abs(np.concatenate([world, world - [8, 6, 3]], 1)), axis=1) < 1e-4
    assert on_a_wall.mean() > 0.8  # the rest: the free-standing panel


def test_exact_matches_localise_exactly(scene, tmp_path):
    store = new_store(tmp_path / "run")
    result = sweep.run_inloc_sweep(
        store,
        SceneMatcher(scene.root),
        [RES],
        scene.root,
        scene.shortlist,
        gt=scene.gt,
        top=2000,
        pipeline=XRES,
    )
    check_localised(result, scene, RES, max_m=1e-4, max_deg=0.01)
    assert result.computed == 4 and result.note is None
    s = result.scores[RES]
    assert s.counts == {"DUC1": 2, "DUC2": 2, "both": 4}
    assert all(np.all(p == 100) for p in s.percent.values())


def test_resume_and_exports(scene, tmp_path):
    store = new_store(tmp_path / "run")
    method = Counting(SceneMatcher(scene.root))
    first = sweep.run_inloc_sweep(store, method, [RES], scene.root, scene.shortlist, pipeline=XRES)
    assert first.scores is None and "scoring skipped" in first.note
    assert method.calls == 40
    store.close()
    store = RunStore.open(tmp_path / "run")
    again = sweep.run_inloc_sweep(
        store, method, [RES, 200], scene.root, scene.shortlist, gt=scene.gt, pipeline=XRES
    )
    assert method.calls == 80 and again.computed == 4 and again.skipped == 4
    assert sorted(again.scores) == [200, RES]
    assert sweep.stored_resolutions(store) == [200, RES]
    paths = sweep.export_results(store, tmp_path / "out")
    assert sorted(p.name for p in paths) == [
        "inloc_200.mat",
        "inloc_200.txt",
        "inloc_320.mat",
        "inloc_320.txt",
    ]
    assert len((tmp_path / "out/inloc_320.txt").read_text().splitlines()) == 4
    txt = inloc.read_benchmark_txt(tmp_path / "out/inloc_320.txt")
    for q, P in txt.items():
        assert pose_error(P, scene.poses[q])[0] < 1e-4
    run = CliRunner().invoke(
        cli, ["inloc-score", str(tmp_path / "out/inloc_320.mat"), "--gt", str(scene.gt), "--json"]
    )
    assert run.exit_code == 0, run.output
    assert json.loads(run.output)[str(tmp_path / "out/inloc_320.mat")]["percent"] == {
        f: [100, 100, 100] for f in ("DUC1", "DUC2", "both")
    }
    assert all(
        s.percent["both"].tolist() == [100, 100, 100]
        for s in sweep.score_store(store, scene.gt).values()
    )


def test_sift_localises(scene, tmp_path):
    store = new_store(tmp_path / "run")
    result = sweep.run_inloc_sweep(
        store, Sift(), [RES], scene.root, scene.shortlist, gt=scene.gt, n_cutouts=4, pipeline=XRES
    )
    check_localised(result, scene, RES, max_m=0.02, max_deg=0.5, n_cutouts=4)
    assert result.scores[RES].percent["both"].tolist() == [100, 100, 100]


def test_bad_input_recorded_per_query(tiny, tmp_path):
    """Broken cutouts put first in the shortlists: each is recorded with its reason and
    the query is still localised from its intact cutouts; a missing query fails alone."""
    root = tiny.root
    good = tiny.shortlists[tiny.queries[0]]
    src = next(n for n in good if inloc.cutout_floor(n) == tiny.floors[tiny.queries[0]])
    floor = inloc.cutout_floor(src)

    def add(scan, yaw, jpg=True, mat=True, data=None):
        name = f"{floor}/{scan}/DUC_cutout_{scan}_{yaw}_0.jpg"
        path = inloc.cutout_path(root, name)
        path.parent.mkdir(parents=True, exist_ok=True)
        if jpg:
            path.write_bytes(data or inloc.cutout_path(root, src).read_bytes())
        if mat:
            shutil.copy(inloc.xyz_path(root, src), inloc.xyz_path(root, name))
        return name

    scan = inloc.parse_cutout_name(src).scan
    broken = {
        add(scan, 15, jpg=False): "image not found",
        add(scan, 25, mat=False): "XYZcut file not found",
        add(scan, 35, data=b"not a jpeg"): "not a readable image",
        add("777", 0): "line 11",  # alignment with 3 rows
        add("888", 0): "alignment file not found",
        f"{floor}/999/DUC_cutout_999_0_0.jpg": "image not found",  # nothing at all
    }
    (tmp_path / "x.mat").write_text("junk")
    shutil.copy(tmp_path / "x.mat", inloc.xyz_path(root, add(scan, 45, mat=False)))
    broken[f"{floor}/{scan}/DUC_cutout_{scan}_45_0.jpg"] = "not a readable .mat"
    bad_align = inloc.alignment_path(root, f"{floor}/777/DUC_cutout_777_0_0.jpg")
    bad_align.parent.mkdir(parents=True, exist_ok=True)
    bad_align.write_text("\n" * 7 + "1 0 0 0\n0 1 0 0\n0 0 1 0\n")
    entries = inloc.read_imglist(tiny.shortlist)
    for e in entries:
        e.topNname[:0] = list(broken)
    entries.append(inloc.ImgListEntry("IMG_9999.JPG", list(good)))
    shortlist = inloc.write_imglist(tmp_path / "short.mat", entries)

    store = new_store(tmp_path / "run")
    result = sweep.run_inloc_sweep(
        store,
        SceneMatcher(root),
        [160],
        root,
        shortlist,
        gt=tiny.gt,
        n_cutouts=len(broken) + 6,
        pipeline=XRES,
    )
    rows = {r.query: r for r in result.rows[160]}
    for q in tiny.queries:  # every real query is still localised from its other cutouts
        reasons = {c.name: c.reason for c in rows[q].cutouts}
        for name, why in broken.items():
            assert why in reasons[name], (name, reasons[name])
        assert rows[q].status == "ok", rows[q].reason
        assert pose_error(rows[q].P, tiny.poses[q])[0] < 1e-4
    assert rows["IMG_9999.JPG"].status == "failed"
    assert "query: image not found" in rows["IMG_9999.JPG"].reason
    assert result.scores[160].percent["both"].tolist() == [100, 100, 100]


def test_no_usable_matches(tiny, tmp_path):
    store = new_store(tmp_path / "run")
    result = sweep.run_inloc_sweep(store, Empty(), [160], tiny.root, tiny.shortlist, gt=tiny.gt)
    for row in result.rows[160]:
        assert row.status == "failed" and row.P is None
        assert row.reason.startswith("no usable matches") and "no matches" in row.reason
        entry = row.to_imglist_entry()
        assert np.isnan(entry.P1).all() and entry.topNname == tiny.shortlists[row.query]
    assert result.scores[160].percent["both"].tolist() == [0, 0, 0]


def test_out_of_memory_recorded(tiny, tmp_path):
    class OOM(Empty):
        forgotten = 0

        def match(self, a, b, resolution, top):
            raise RuntimeError("CUDA out of memory. Tried to allocate 20 GiB")

        def forget_features(self):  # what the method keeps is dropped after each oom
            self.forgotten += 1

    store = new_store(tmp_path / "run")
    oom = OOM()
    result = sweep.run_inloc_sweep(store, oom, [160], tiny.root, tiny.shortlist)
    assert {r.status for r in result.rows[160]} == {"oom"}
    assert oom.forgotten == len(result.rows[160])
    # --retry oom deletes them (what 'xres sweep --resume RUN --retry oom' does first) and
    # the resume computes them again; a plain resume would have kept them
    plain = Counting(SceneMatcher(tiny.root))
    kept = sweep.run_inloc_sweep(store, plain, [160], tiny.root, tiny.shortlist)
    assert {r.status for r in kept.rows[160]} == {"oom"} and plain.calls == 0
    n = len(result.rows[160])
    assert store.delete_rows(("oom",), table=sweep.TABLE) == {"oom": n}
    method = Counting(SceneMatcher(tiny.root))
    # xres's pipeline: at 160 px DensePV scores every cutout 0 and the official rule then
    # keeps the shortlist's first (wrong-floor) cutout, a failed query, not an oom
    again = sweep.run_inloc_sweep(store, method, [160], tiny.root, tiny.shortlist, pipeline=XRES)
    assert {r.status for r in again.rows[160]} == {"ok"} and method.calls > 0


def test_structural_errors(tiny, tmp_path):
    class Never(Empty):
        def match(self, *args):
            raise AssertionError("no matching may start")

    store = new_store(tmp_path / "run")
    empty_root = tmp_path / "empty"
    empty_root.mkdir()
    with pytest.raises(XresError, match="no queries found"):
        sweep.run_inloc_sweep(store, Never(), [160], empty_root, tiny.shortlist)
    (tmp_path / "gt.mat").write_text("garbage")
    with pytest.raises(XresError, match="not a readable"):
        sweep.run_inloc_sweep(
            store, Never(), [160], tiny.root, tiny.shortlist, gt=tmp_path / "gt.mat"
        )
    inloc.write_imglist(tmp_path / "none.mat", [])
    with pytest.raises(XresError, match="lists no query"):
        sweep.run_inloc_sweep(store, Never(), [160], tiny.root, tmp_path / "none.mat")
    assert sweep.read_rows(store) == []
    shutil.rmtree(tiny.root / "query")
    with pytest.raises(XresError, match="no queries found"):
        sweep.run_inloc_sweep(store, Never(), [160], tiny.root, tiny.shortlist)


# -- the official pipeline: official lifting and PnP, DensePV re-ranking -----------------
def check_densepv_entry(row):
    entry = row.to_imglist_entry()
    scores = {c.name: c.score for c in row.cutouts}
    assert entry.topNscore.tolist() == sorted(entry.topNscore.tolist(), reverse=True)
    assert entry.topNscore.tolist() == [scores[n] for n in entry.topNname]
    assert all(c.score == 0 for c in row.cutouts if c.P is None)  # no pose: 0
    assert entry.top1 == row.top1 and np.array_equal(entry.P1, row.P)
    return entry


def test_official_pipeline_localises(scene, tmp_path):
    store = new_store(tmp_path / "run")
    result = sweep.run_inloc_sweep(
        store, SceneMatcher(scene.root), [RES], scene.root, scene.shortlist, gt=scene.gt
    )
    for row in result.rows[RES]:
        assert row.status == "ok", row.reason
        assert inloc.cutout_floor(row.top1) == scene.floors[row.query]
        pos, ori = pose_error(row.P, scene.poses[row.query])
        # the official coordinates are half a pixel (query) and up to one pixel (cutout)
        # from the scene's pixel-centre ones: centimetres, not the exact pose
        assert pos < 0.3 and ori < 5, (row.query, pos, ori)
        entry = check_densepv_entry(row)
        assert entry.topNscore[0] > 1 and scene.shortlists[row.query][0] != row.top1
    stored = sweep.read_rows(store, RES)  # the scores survive the store
    assert [[c.score for c in r.cutouts] for r in stored] == [
        [c.score for c in r.cutouts] for r in result.rows[RES]
    ]
    assert result.scores[RES].percent["both"].tolist() == [100, 100, 100]


class Planted:
    """Exact matches (SceneMatcher, sparse) except for one wrong cutout per query, which
    gets ``n`` matches consistent with a wrong pose (the wrong cutout's own camera): more
    PnP inliers than any right cutout, but a rendering that does not look like the query."""

    name = "planted"

    def __init__(self, scene, wrong: dict[str, str], n: int = 1500):
        self.inner = SceneMatcher(scene.root, step=12)
        self.root, self.wrong, self.n = scene.root, wrong, n

    def describe(self):
        return {}

    def match(self, a, b, resolution, top):
        from xres.eval import pose

        va, vb = self.inner._view(a), self.inner._view(b)
        if self.wrong.get(va.name) != vb.name:
            return self.inner.match(a, b, resolution, top)
        xyz = inloc.read_xyzcut(inloc.xyz_path(self.root, vb.name))
        P_after = inloc.read_alignment(inloc.alignment_path(self.root, vb.name))
        xs, ys = np.meshgrid(np.arange(1, vb.width, 3), np.arange(1, vb.height, 3))
        kp_b = np.stack([xs.ravel(), ys.ravel()], 1).astype(float)
        world, idx = pose.lift_keypoints_nearest(kp_b, xyz, P_after)
        K = pose.official_query_intrinsics(va.width, va.height)
        kp_a = pose.project(vb.P, K, world)
        inside = np.all((kp_a >= 0) & (kp_a < [va.width, va.height]), axis=1)
        keep = np.flatnonzero(inside)[: self.n]
        return Matches(kp_a[keep], kp_b[idx[keep]], np.ones(keep.size))


def test_densepv_picks_the_right_cutout_over_more_inliers(scene, tmp_path):
    """The reason DensePV exists: a wrong cutout (the other floor's, first in every
    shortlist) with far more PnP inliers; ranked by inliers it wins, DensePV beats it."""
    wrong = {q: scene.shortlists[q][0] for q in scene.queries}
    assert all(inloc.cutout_floor(wrong[q]) != scene.floors[q] for q in scene.queries)
    method = Planted(scene, wrong)
    by = {}
    for name, pipe in (
        ("densepv", sweep.OFFICIAL_PIPELINE),
        ("inliers", dataclasses.replace(sweep.OFFICIAL_PIPELINE, rank="inliers")),
    ):
        result = sweep.run_inloc_sweep(
            new_store(tmp_path / name),
            method,
            [RES],
            scene.root,
            scene.shortlist,
            gt=scene.gt,
            pipeline=pipe,
        )
        by[name] = {r.query: r for r in result.rows[RES]}
    for q in scene.queries:
        planted = next(c for c in by["densepv"][q].cutouts if c.name == wrong[q])
        right = [
            c for c in by["densepv"][q].cutouts if inloc.cutout_floor(c.name) == scene.floors[q]
        ]
        assert planted.n_inliers > 1000 > max(c.n_inliers for c in right)
        assert by["inliers"][q].top1 == wrong[q]  # fooled by the inliers
        row = by["densepv"][q]
        assert row.top1 != wrong[q] and row.top1 in {c.name for c in right}
        assert planted.score < max(c.score for c in right)
        assert pose_error(row.P, scene.poses[q])[0] < 0.3
        check_densepv_entry(row)


def test_densepv_needs_the_scans(tiny, tmp_path):
    q = tiny.queries[0]
    scan = inloc.scan_path(
        tiny.root, next(n for n in tiny.shortlists[q] if inloc.cutout_floor(n) == tiny.floors[q])
    )
    scan.unlink()  # one scan missing: its cutouts score 0, the reason names the file
    result = sweep.run_inloc_sweep(
        new_store(tmp_path / "a"), SceneMatcher(tiny.root), [160], tiny.root, tiny.shortlist
    )
    reasons = [c.reason for r in result.rows[160] for c in r.cutouts if c.reason]
    assert any(f"DensePV: scan file not found: {scan}" in why for why in reasons)
    shutil.rmtree(tiny.root / inloc.SCAN_DIR)  # no scan folder: nothing starts
    with pytest.raises(
        XresError,
        match=r"scan folder not found: .*database/scans.*"
        r"--inloc-rank inliers",
    ):
        sweep.run_inloc_sweep(
            new_store(tmp_path / "b"), SceneMatcher(tiny.root), [160], tiny.root, tiny.shortlist
        )
    # ranked by inliers, no scan is needed
    result = sweep.run_inloc_sweep(
        new_store(tmp_path / "c"),
        SceneMatcher(tiny.root),
        [160],
        tiny.root,
        tiny.shortlist,
        pipeline=XRES,
    )
    assert {r.status for r in result.rows[160]} == {"ok"}


def test_densepv_reads_each_scan_once_and_keeps_renders(scene, tiny):
    from xres.data.images import read_image

    q = scene.queries[0]
    image = read_image(inloc.query_path(scene.root, q))
    name = next(n for n in scene.shortlists[q] if inloc.cutout_floor(n) == scene.floors[q])
    scan = inloc.parse_cutout_name(name).scan
    same_scan = [n for n in scene.cutouts if inloc.parse_cutout_name(n).scan == scan]
    ctx = sweep._DensePV(scene.root, "auto")
    first = ctx.score(q, image, name, scene.poses[q])
    for other in same_scan:
        assert ctx.score(q, image, other, scene.poses[q]) == first  # one scan, one render
    assert len(same_scan) == 6 and ctx.scan_reads == 1 and len(ctx.renders) == 1
    assert first > 1
    # 160 x 120 queries are 20 x 15 at 1/8: smaller than one 25-px descriptor, score 0
    q = tiny.queries[0]
    small = sweep._DensePV(tiny.root, "auto")
    name = next(n for n in tiny.shortlists[q] if inloc.cutout_floor(n) == tiny.floors[q])
    assert small.score(q, read_image(inloc.query_path(tiny.root, q)), name, tiny.poses[q]) == 0


# -- the command line --------------------------------------------------------------------
def sweep_args(scene, runs, *extra):
    return [
        "sweep",
        "--dataset",
        "inloc",
        "--root",
        str(scene.root),
        "--shortlist",
        str(scene.shortlist),
        "--gt",
        str(scene.gt),
        "--method",
        "sift",
        "--top",
        "300",
        "--resolutions",
        str(RES),
        "--runs-dir",
        str(runs),
        *extra,
    ]


@pytest.mark.slow
def test_cli_runs_the_official_pipeline_and_keeps_it_in_the_identity(scene, tmp_path):
    from cli_helpers import one_line_error

    from xres.eval import dsift

    runner = CliRunner()
    run = runner.invoke(cli, sweep_args(scene, tmp_path, "--run", "a"))
    assert run.exit_code == 0, run.output
    with RunStore.open(tmp_path / "a") as store:
        manifest = store.manifest
        rows = sweep.read_rows(store)
    pipe = manifest["method_config"]["inloc_pipeline"]
    assert {k: pipe[k] for k in ("lifting", "pnp", "rank")} == {
        "lifting": "official",
        "pnp": "official",
        "rank": "densepv",
    }
    assert pipe["dsift"] == dsift.resolve_backend("auto")
    assert pipe["pnp_settings"]["angle_deg"] == 0.2
    assert manifest["options"]["inloc_rank"] == "densepv"
    assert len(rows) == 4 and all(r.ranked_by_densepv for r in rows)
    assert (
        "InLoc pipeline: official (lifting official, PnP official, ranked by densepv" in run.stderr
    )
    # another pipeline is another run: the same run name is refused, nothing is touched
    for extra in (
        ["--inloc-rank", "inliers"],
        ["--inloc-lifting", "bilinear"],
        ["--inloc-pnp", "xres"],
        ["--dsift", "opencv"],
    ):
        if extra == ["--dsift", "opencv"] and pipe["dsift"] == "opencv":
            continue
        again = runner.invoke(cli, sweep_args(scene, tmp_path, "--run", "a", *extra))
        one_line_error(again, "method_config")
    # the default names differ per pipeline
    xres = runner.invoke(
        cli,
        sweep_args(
            scene,
            tmp_path,
            "--inloc-rank",
            "inliers",
            "--inloc-lifting",
            "bilinear",
            "--inloc-pnp",
            "xres",
        ),
    )
    assert xres.exit_code == 0, xres.output
    named = sorted(p.name for p in tmp_path.iterdir() if p.name.startswith("inloc-"))
    assert len(named) == 1
    with RunStore.open(tmp_path / named[0]) as store:
        assert store.manifest["method_config"]["inloc_pipeline"]["rank"] == "inliers"
        assert not any(r.ranked_by_densepv for r in sweep.read_rows(store))


@pytest.mark.parametrize(
    "extra, error",
    [
        (["--dsift", "vlfeat"], "needs VLFeat's library"),
        (["--dsift", "vlfeat", "--inloc-rank", "inliers", "--run", "b"], None),  # moot: no DensePV
    ],
)
def test_cli_bad_pipeline_options(scene, tmp_path, monkeypatch, extra, error):
    from cli_helpers import one_line_error

    from xres.eval import dsift

    monkeypatch.setattr(dsift, "_libvl", lambda: None)
    run = CliRunner().invoke(cli, sweep_args(scene, tmp_path, *extra))
    if error is None:
        assert run.exit_code == 0, run.output
        return
    one_line_error(run, error)
    assert not any(tmp_path.iterdir())  # refused before any run was made


def test_cli_missing_scan_folder(tiny, tmp_path):
    from cli_helpers import one_line_error

    shutil.rmtree(tiny.root / inloc.SCAN_DIR)
    run = CliRunner().invoke(cli, sweep_args(tiny, tmp_path, "--resolutions", "160"))
    one_line_error(run, f"scan folder not found: {tiny.root / inloc.SCAN_DIR}")
    assert not any(p.name.startswith("inloc-") for p in tmp_path.iterdir())  # no run made


def test_scan_cache_budget(scene):
    """Scans stay once read while they fit the budget; beyond it the least recently used
    go (the one just read always stays); the scores do not change."""
    from xres.data.images import read_image

    q = scene.queries[0]
    image = read_image(inloc.query_path(scene.root, q))
    by_scan = {}
    for n in scene.cutouts:
        by_scan.setdefault(inloc.scan_path(scene.root, n), n)
    names = list(by_scan.values())  # one cutout of each of the 4 scans
    big = sweep._DensePV(scene.root, "auto")
    none = sweep._DensePV(scene.root, "auto", scan_cache_gb=0)
    for _ in range(2):
        for n in names:
            assert big.score(q, image, n, scene.poses[q]) == none.score(q, image, n, scene.poses[q])
    assert big.scan_reads == 4 and len(big.scans) == 4
    assert none.scan_reads == 8 and len(none.scans) == 1
