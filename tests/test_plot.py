"""``xres plot`` on a hand-made run whose areas and optimal X are known: what each figure
contains (curves, values, labels, the X marker, published curves = the files' numbers), the
files written, and the one-line errors for bad input."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from test_hpatches import make_tree

from xres.cli import cli
from xres.eval.metrics import SPLITS, THRESHOLDS, area, optimal_resolution, summarise
from xres.plot import hpatches as F
from xres.plot.data import load_baselines, load_run
from xres.plot.matches import pair_figure
from xres.plot.style import Palette
from xres.store import PairRow, RunStore

# correct counts out of 10 matches, thresholds 1..6 (then 10 up to 10 px), every pair alike.
# areas (1..6 px): i 4.95 / 4.80 / 4.35, v 2.55 / 3.95 / 4.35 -> overall 3.75 / 4.375 / 4.35:
# X = 480, best illumination 320; 640 px has a failed pair, so it is incomplete and never a
# best: best viewpoint 480 (640's 4.35 is larger but not comparable)
COUNTS = {
    ("i", 320): [9, 10, 10, 10, 10, 10],
    ("i", 480): [8, 9, 10, 10, 10, 10],
    ("i", 640): [5, 7, 9, 10, 10, 10],
    ("v", 320): [1, 3, 5, 6, 7, 8],
    ("v", 480): [4, 7, 8, 9, 9, 9],
    ("v", 640): [5, 8, 9, 9, 10, 10],
}
AREAS = {320: 3.75, 480: 4.375, 640: 4.35}
PAIRS = [f"{s}_tiny/1-{k}" for s in "iv" for k in range(2, 7)]
MATCHED = "v_tiny/1-3"  # has saved matches at 480 px: 8 of 10 correct at 3 px


def manifest(
    root: Path | None = None,
    checkpoint: str | None = "/models/my_xrcnet.pth",
    dataset: str = "hpatches",
) -> dict:
    return {
        "method": "xrcnet",
        "method_config": {"k": 1},
        "dataset": dataset,
        "dataset_fingerprint": "f",
        "dataset_info": {"root": str(root) if root else None},
        "resolutions": [320, 480, 640],
        "top": 10,
        "device": "cpu",
        "peak_memory": "RSS growth",
        "options": {"checkpoint": checkpoint},
    }


def make_run(folder: Path, root: Path | None = None, rows=None, **kw) -> Path:
    """A run with COUNTS for every pair, one failed pair at 640 px and saved matches."""
    with RunStore.create(folder, manifest(root, **kw)) as store:
        for res in (320, 480, 640):
            for pair in PAIRS:
                if res == 640 and pair == "i_tiny/1-2":
                    store.add_row(PairRow(res, pair, "i", status="failed", reason="corrupt"))
                    continue
                counts = COUNTS[(pair[0], res)] + [10] * 4
                path = f"matches/{res}/{pair}.npz" if (res, pair) == (480, MATCHED) else None
                store.add_row(
                    PairRow(
                        res,
                        pair,
                        pair[0],
                        n_matches=10,
                        correct=counts,
                        seconds=res / 1000,
                        peak_mem_bytes=res * 2**20,
                        matches_path=path,
                    )
                )
        for row in rows or ():
            store.add_row(row)
    kA = np.array(
        [
            [10, 10],
            [20, 15],
            [30, 40],
            [40, 22],
            [50, 50],
            [60, 30],
            [70, 12],
            [80, 60],
            [15, 55],
            [25, 33],
        ],
        dtype=float,
    )
    kB = kA + [3, 1.5]  # H_1_3 of v_tiny: shift (3, 1.5)
    kB[7] += [0, 3.0]  # error exactly 3 px: still correct
    kB[8] += [5, 0]  # wrong
    kB[9] += [0, -4]  # wrong
    out = folder / "matches" / "480" / "v_tiny"
    out.mkdir(parents=True)
    np.savez(out / "1-3.npz", keypoints_A=kA, keypoints_B=kB, scores=np.ones(10))
    return folder


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> Path:
    base = tmp_path_factory.mktemp("plot")
    return make_run(base / "runA", make_tree(base / "hp"))


@pytest.fixture(scope="module")
def run(run_dir):
    return load_run(run_dir)


def lines(ax, prefix: str) -> list:
    return [ln for ln in ax.get_lines() if (ln.get_gid() or "").startswith(prefix)]


def invoke(*args):
    result = CliRunner().invoke(cli, [str(a) for a in args])
    if result.exception and not isinstance(result.exception, SystemExit):
        raise result.exception
    return result


def assert_one_line_error(result, *fragments):
    assert result.exit_code == 2, result.output
    err = result.stderr.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: "), result.stderr
    for fragment in fragments:
        assert fragment in err[0], err[0]


def test_summary_is_the_hand_computed_one(run):
    assert run.optimal == {"overall": 480, "i": 320, "v": 480}
    assert [s["complete"] for s in run.summary] == [True, True, False]
    for s in run.summary:
        assert s["area"]["overall"] == pytest.approx(AREAS[s["resolution"]])
    assert run.checkpoint == "my_xrcnet.pth" and run.n_pairs == 10


def test_mma_figure(run):
    plotted = F.mma_figure([run])
    axes = plotted.figure.axes
    assert [ax.get_title() for ax in axes] == ["Illumination", "Viewpoint", "Overall"]
    assert axes[0].get_ylabel() == "MMA" and axes[0].get_xlabel() == "threshold (px)"
    title = plotted.figure._suptitle.get_text()
    assert "hpatches" in title and "my_xrcnet.pth" in title and "10 pairs" in title
    by_res = {s["resolution"]: s for s in summarise(RunStore.open(run.folder).rows())}
    for ax, split in zip(axes, SPLITS):
        curves = lines(ax, "mma:")
        assert len(curves) == 3  # one per resolution
        for line in curves:
            res = int(line.get_gid().split(":")[2])
            np.testing.assert_array_equal(line.get_xdata(), THRESHOLDS)
            np.testing.assert_allclose(line.get_ydata(), by_res[res]["mma"][split])
    np.testing.assert_allclose(
        lines(axes[0], "mma:runA:320")[0].get_ydata()[:6], np.array(COUNTS[("i", 320)]) / 10
    )
    legend = [t.get_text() for t in axes[2].get_legend().get_texts()]
    assert legend == ["320 px", "480 px (X)", "640 px (incomplete)"]
    assert len(plotted.table.rows) == 3 * 3 * 10


def test_area_figure_marks_x_at_its_bar(run):
    plotted = F.area_figure([run])
    axes = plotted.figure.axes
    for ax, split in zip(axes, SPLITS):
        bars = {
            int(p.get_gid().split(":")[2]): p
            for p in ax.patches
            if (p.get_gid() or "").startswith("bar:")
        }
        assert sorted(bars) == [320, 480, 640]
        for res, bar in bars.items():
            assert bar.get_height() == pytest.approx(run.at(res)["area"][split])
        (star,) = lines(ax, f"best:runA:{split}")
        best = run.optimal[split]
        bar = bars[best]
        assert star.get_xdata()[0] == pytest.approx(bar.get_x() + bar.get_width() / 2)
        assert star.get_ydata()[0] > bar.get_height()
    assert {"X = 480"} <= {t.get_text() for t in axes[2].texts}
    assert bars[480].get_height() == pytest.approx(4.375)
    assert axes[0].get_xlabel() == "test resolution (px)"
    assert [t.get_text() for t in axes[0].get_xticklabels()] == ["320", "480", "640"]
    # a resolution has the same colour here as in the MMA figure
    palette = Palette([320, 480, 640])
    mma = F.mma_figure([run], palette).figure.axes[0]
    area_fig = F.area_figure([run], palette).figure.axes[0]
    for res in (320, 480, 640):
        bar = next(p for p in area_fig.patches if p.get_gid() == f"bar:runA:{res}:i")
        (line,) = lines(mma, f"mma:runA:{res}:i")
        assert tuple(bar.get_facecolor()[:3]) == pytest.approx(tuple(line.get_color()[:3]))


def test_baseline_figure_curves_are_the_files_numbers(run, reference_dir):
    top = reference_dir / "cache-top"
    txt, npy = top / "xrcnet_3000_2000.txt", top / "d2-net.npy"
    baselines, _ = load_baselines([f"{txt}:XRCNet 3000", str(npy)])
    plotted = F.baseline_figure([run], {"runA": [320, 480]}, baselines)
    axes = plotted.figure.axes[:3]
    # the .txt read directly: lines MMA_i / MMA_v / MMA, thresholds 1..10
    text = {
        ln.split()[0]: [float(v) for v in ln.split()[1:]]
        for ln in txt.read_text().splitlines()
        if ln.strip()
    }
    i_err, v_err, stats = np.load(npy, allow_pickle=True)
    assert list(stats[0]).count("i") == 260
    d2 = {
        "i": [i_err[t] / 260 for t in range(1, 7)],
        "v": [v_err[t] / 280 for t in range(1, 7)],
        "overall": [(i_err[t] + v_err[t]) / 540 for t in range(1, 7)],
    }
    for ax, split, key in zip(axes, SPLITS, ("MMA_i", "MMA_v", "MMA")):
        assert len(lines(ax, "baseline:")) == 2 and len(lines(ax, "run:")) == 2
        (xr,) = lines(ax, "baseline:XRCNet 3000:")
        np.testing.assert_array_equal(xr.get_xdata(), [1, 2, 3, 4, 5, 6])
        np.testing.assert_allclose(xr.get_ydata(), text[key][:6])
        (d,) = lines(ax, "baseline:d2-net:")
        np.testing.assert_allclose(d.get_ydata(), d2[split])
        (mine,) = lines(ax, "run:runA:480:")
        np.testing.assert_allclose(mine.get_ydata(), run.at(480)["mma"][split][:6])
        assert ax.get_xlim() == (1, 6)
    labels = [t.get_text() for t in plotted.figure.legends[0].get_texts()]
    assert any(lb.startswith("XRCNet 3000") and lb.endswith("4.068") for lb in labels)
    assert any(lb.startswith("d2-net") and lb.endswith("2.399") for lb in labels)
    assert area(text["MMA"]) == pytest.approx(4.068, abs=5e-4)


def test_cost_figure(run):
    plotted = F.cost_figure([run])
    ax_t, ax_m = plotted.figure.axes
    (secs,) = lines(ax_t, "cost:runA:seconds")
    (mem,) = lines(ax_m, "cost:runA:memory")
    np.testing.assert_array_equal(secs.get_xdata(), [320, 480, 640])
    np.testing.assert_allclose(secs.get_ydata(), [0.32, 0.48, 0.64])
    np.testing.assert_allclose(mem.get_ydata(), [320, 480, 640])  # MiB
    assert "seconds per pair" in ax_t.get_ylabel() and "MiB" in ax_m.get_ylabel()


def test_two_runs_on_one_figure(run, tmp_path):
    other = load_run(make_run(tmp_path / "runB", checkpoint=None))
    axes = F.mma_figure([run, other]).figure.axes
    assert len(lines(axes[2], "mma:")) == 6
    styles = {ln.get_gid().split(":")[1]: ln.get_linestyle() for ln in lines(axes[2], "mma:")}
    assert styles["runA"] != styles["runB"]
    title = F.mma_figure([run, other]).figure._suptitle.get_text()
    assert "my_xrcnet.pth vs xrcnet (no checkpoint)" in title
    legend = [t.get_text() for t in axes[2].get_legend().get_texts()]
    assert "runB: 480 px (X)" in legend


def test_matches_figure(run_dir):
    run = load_run(run_dir)
    from xres.plot.data import load_matches, pair_images

    kA, kB = load_matches(run, run.row(480, MATCHED))
    image_A, image_B, H = pair_images(run, MATCHED)
    plotted = pair_figure(image_A, image_B, kA, kB, H, heading=MATCHED)
    ax = plotted.figure.axes[0]
    good = [ln for ln in ax.get_lines() if ln.get_gid().endswith(":ok")]
    bad = [ln for ln in ax.get_lines() if ln.get_gid().endswith(":wrong")]
    assert (len(good), len(bad)) == (8, 2)
    assert {ln.get_gid() for ln in bad} == {"match:8:wrong", "match:9:wrong"}
    assert all(ln.get_color() == "lime" for ln in good) and bad[0].get_color() == "red"
    assert "8/10 correct (<= 3 px): 80.0%" in ax.get_title()
    # the stored row agrees: 8 of 10 at 3 px
    assert run.row(480, MATCHED).correct[2] == 8


def test_cli_writes_every_figure(run_dir, reference_dir, tmp_path):
    out = tmp_path / "figs"
    result = invoke(
        "plot",
        run_dir,
        "--out",
        out,
        "--format",
        "png,pdf",
        "--csv",
        "--baseline",
        reference_dir / "cache-top" / "xrcnet_1600_2000.txt",
        "--pairs",
        MATCHED,
    )
    assert result.exit_code == 0, result.output
    for stem in ("mma", "area", "cost", "baselines", "matches_480_v_tiny_1-3"):
        for ext in ("png", "pdf", "csv"):
            assert (out / f"{stem}.{ext}").stat().st_size > 0, stem
    rows = (out / "area.csv").read_text().splitlines()
    assert rows[0] == "run,resolution,split,area,best,complete,ci_low,ci_high"
    # every pair of a split alike: the stratified resamples all give the same areas
    assert "runA,480,overall,4.375,True,True,4.375,4.375" in rows
    assert "runA,640,overall,4.35,False,False,," in rows
    mma = (out / "mma.csv").read_text().splitlines()
    assert len(mma) == 1 + 90 and "runA,320,i,1,0.9" in mma


def test_cli_bad_input(run_dir, tmp_path):
    empty = tmp_path / "empty"
    with RunStore.create(empty, manifest()) as store:
        store.add_row(PairRow(320, "v_a/1-2", "v", status="oom", reason="out of memory"))
    assert_one_line_error(
        invoke("plot", empty),
        "no finished pair",
        "1 out of memory",
        "a plain resume keeps these rows",
        f"'xres sweep --resume {empty} --retry oom'",
    )
    junk = tmp_path / "junk.txt"
    junk.write_text("hello world\n")
    assert_one_line_error(
        invoke("plot", run_dir, "--out", tmp_path, "--baseline", junk),
        "junk.txt",
        "MMA_i",
        "D2-Net .npy",
    )
    np.save(tmp_path / "bad.npy", np.arange(3))
    assert_one_line_error(
        invoke("plot", run_dir, "--out", tmp_path, "--baseline", tmp_path / "bad.npy"),
        "bad.npy",
        "D2-Net",
    )
    assert_one_line_error(
        invoke("plot", run_dir, "--out", tmp_path, "--pairs", "v_nope/1-2"),
        "v_nope/1-2",
        "v_tiny/1-3",
        "i_tiny/1-2",
    )
    assert_one_line_error(
        invoke("plot", run_dir, "--out", tmp_path, "--pairs", MATCHED, "--resolutions", "999"),
        "999",
        "320, 480, 640",
    )
    assert_one_line_error(
        invoke("plot", run_dir, "--out", tmp_path, "--pairs", "i_tiny/1-2"),
        "no saved matches",
        "--save-matches",
    )
    assert_one_line_error(invoke("plot", run_dir, "--format", "gif"), "gif", "png, pdf")
    assert not list(tmp_path.glob("*.png"))  # nothing drawn before the input was checked


def test_optimal_resolution_agrees(run):
    assert optimal_resolution(run.summary) == run.optimal


def test_cli_baseline_dir_and_two_runs(run_dir, reference_dir, tmp_path):
    other = make_run(tmp_path / "runB", checkpoint="/models/other.pth")
    (tmp_path / "pub").mkdir()
    for name in ("xrcnet_3000_2000.txt", "d2-net.npy"):
        (tmp_path / "pub" / name).write_bytes((reference_dir / "cache-top" / name).read_bytes())
    (tmp_path / "pub" / "README.md").write_text("not a baseline")
    out = tmp_path / "figs"
    result = invoke(
        "plot",
        run_dir,
        other,
        "--out",
        out,
        "--csv",
        "--figures",
        "mma,baselines",
        "--baseline-dir",
        tmp_path / "pub",
        "--resolutions",
        "640",
    )
    assert result.exit_code == 0, result.output
    assert "README.md left out" in result.stderr
    assert sorted(p.name for p in out.iterdir()) == [
        "baselines.csv",
        "baselines.png",
        "mma.csv",
        "mma.png",
    ]
    curves = {line.split(",")[0] for line in (out / "baselines.csv").read_text().splitlines()[1:]}
    assert curves == {"xrcnet_3000_2000", "d2-net", "runA 640 px", "runB 640 px"}
    assert len((out / "mma.csv").read_text().splitlines()) == 1 + 2 * 90
    result = invoke("plot", run_dir, "--figures", "mma,histogram")
    assert_one_line_error(result, "histogram", "mma, area, cost")


def test_palette():
    palette = Palette([320, 640, 3000], ["d2-net", "my run", "xrcnet_3000_2000", "xrcnet 1600"])
    assert palette.method("xrcnet 1600") == "tab:red"  # first of the family by name
    assert palette.method("xrcnet_3000_2000") not in ("tab:red", palette.method("d2-net"))
    assert palette.method("d2-net") == "tab:orange"
    assert len({palette.method(lb) for lb in ("d2-net", "my run", "xrcnet 1600")}) == 3
    low, high = palette.resolution(320), palette.resolution(3000)
    assert low != high and palette.resolution(640) == Palette([3000, 640, 320]).resolution(640)


def test_area_error_bars_and_x_distribution(run, tmp_path):
    axes = F.area_figure([run]).figure.axes
    for ax, split in zip(axes, SPLITS):
        bars = {c.get_gid() for c in ax.collections if (c.get_gid() or "").startswith("ci:")}
        assert bars == {f"ci:runA:320:{split}", f"ci:runA:480:{split}"}  # not 640: incomplete
    assert run.bootstrap["resamples"] == 1000 and run.bootstrap["resolutions"] == [320, 480]
    plotted = F.x_distribution_figure([run])
    ax = plotted.figure.axes[0]
    heights = {p.get_gid(): p.get_height() for p in ax.patches}
    assert heights == {"pbest:runA:320": 0.0, "pbest:runA:480": 1.0}  # 480 on every resample
    (cheap,) = lines(ax, "cheapest:runA")
    assert cheap.get_xdata()[0] == pytest.approx(1.0)  # 480's slot
    assert [r[:3] for r in plotted.table.rows] == [["runA", 320, 0.0], ["runA", 480, 1.0]]


def test_cli_bootstrap_options(run_dir, tmp_path):
    out = tmp_path / "figs"
    result = invoke("plot", run_dir, "--out", out, "--bootstrap", "0")
    assert result.exit_code == 0, result.output
    assert sorted(p.name for p in out.iterdir()) == ["area.png", "cost.png", "mma.png"]
    assert_one_line_error(
        invoke("plot", run_dir, "--out", out, "--figures", "xdist", "--bootstrap", "0"),
        "xdist",
        "--bootstrap",
    )
    result = invoke(
        "plot", run_dir, "--out", out, "--figures", "xdist,area", "--common-pairs", "--csv"
    )
    assert result.exit_code == 0, result.output
    rows = (out / "area.csv").read_text().splitlines()
    # on the 9 pairs ok everywhere (4 i, 5 v) 640 px is comparable, and X: overall areas
    # (4 x 4.95 + 5 x 2.55) / 9, (4 x 4.8 + 5 x 3.95) / 9, 4.35
    overall = {int(r.split(",")[1]): r.split(",")[3:] for r in rows if ",overall," in r}
    assert float(overall[320][0]) == pytest.approx((4 * 4.95 + 5 * 2.55) / 9)
    assert float(overall[480][0]) == pytest.approx((4 * 4.8 + 5 * 3.95) / 9)
    assert overall[640][:2] == ["4.35", "True"] and overall[640][2] == "False"
    assert (out / "xdist.png").stat().st_size > 0


def test_area_figure_of_two_runs_marks_the_best_in_the_legend_not_in_text(run, tmp_path):
    """Adjacent bars' labels overlapped: with several runs each best bar keeps its star, and
    one legend entry explains the stars."""
    other = load_run(make_run(tmp_path / "runB", checkpoint=None))
    axes = F.area_figure([run, other]).figure.axes
    for ax, split in zip(axes, SPLITS):
        assert len(lines(ax, f"best:runA:{split}")) == len(lines(ax, f"best:runB:{split}")) == 1
        assert not [t for t in ax.texts if t.get_text().startswith(("best", "X ="))]
    legend = [t.get_text() for t in axes[2].get_legend().get_texts()]
    assert legend == ["runA", "runB", "best resolution (Overall: X)"]
