"""``xres.eval.estimate``: the extrapolation maths on synthetic stage timings (exact), the
split over processes, and ``xres sweep --estimate`` (prints, stores nothing)."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest
from click.testing import CliRunner

from xres.cli import cli
from xres.errors import XresError
from xres.eval import estimate as cost

sys.path.insert(0, str(Path(__file__).parent))
from cli_helpers import one_line_error
from test_hpatches import make_tree


@pytest.mark.parametrize(
    "p1, t1, p2, t2, k, expected",
    [
        (100, 3.0, 300, 7.0, 1.0, (1.0, 0.02)),  # a + b P through both points
        (10, 2.0 + 100 * 0.5, 20, 2.0 + 400 * 0.5, 2.0, (2.0, 0.5)),  # a + b P^2
        (100, 5.0, 200, 4.0, 1.0, (4.0, 0.0)),  # shrinking: a fixed cost (the larger point)
        (100, 1.0, 200, 4.0, 1.0, (0.0, 0.02)),  # a < 0: through 0 and the larger point
    ],
    ids=["linear", "quadratic", "no growth", "no fixed cost"],
)
def test_fit_stage(p1, t1, p2, t2, k, expected):
    fit = cost.fit_stage(p1, t1, p2, t2, k)
    assert (fit.a, fit.b) == pytest.approx(expected, rel=1e-12, abs=1e-12)
    assert fit.exponent == k


@pytest.mark.parametrize("p1, p2", [(0, 10), (10, 10), (20, 10)])
def test_fit_stage_needs_two_increasing_points(p1, p2):
    with pytest.raises(ValueError, match="0 < p1 < p2"):
        cost.fit_stage(p1, 1.0, p2, 2.0, 1.0)


@pytest.mark.parametrize(
    "t1, t2, floor, expected",
    [
        (1.0, 2.0, 1.0, 1.0),  # 4x the pixels, 2x the time: the floor (a fixed cost in it)
        (1.0, 8.0, 1.0, 1.5),  # 4x, 8x: measured P^1.5
        (1.0, 8.0, 2.0, 2.0),  # the coarse stage's floor holds
        (1.0, 64.0, 1.0, 2.0),  # P^3 measured: capped at MAX_EXPONENT
        (0.0, 1.0, 1.0, 1.0),  # no time at the smaller point: the floor
    ],
    ids=["floor", "measured", "coarse floor", "capped", "zero"],
)
def test_stage_exponent_is_the_measured_scaling_within_bounds(t1, t2, floor, expected):
    assert cost.stage_exponent(100, t1, 400, t2, floor) == pytest.approx(expected, rel=1e-12)


def test_a_stage_steeper_than_its_floor_is_extrapolated_with_its_measured_scaling():
    """fine = 1e-8 P^1.5 exactly at both points: k = 1.5 and a = 0, exact at 400 px."""
    cal = synthetic_calibration()
    for point in cal.points.values():
        point["stages"]["fine"] = 1e-8 * point["pixels"] ** 1.5
    stages, _ = cal.fits()
    assert stages["fine"].exponent == pytest.approx(1.5, rel=1e-12)
    p = cost.pair_pixels((100, 100), (100, 100), 400)
    assert stages["fine"].at(p) == pytest.approx(1e-8 * p**1.5, rel=1e-9)
    assert stages["coarse"].exponent == 2.0 and stages["backbone"].exponent == 1.0


def same_pairs(n: int, shape=(100, 100), image_A: str = "A") -> list[cost.PairShape]:
    return [cost.PairShape(shape, shape, image_A) for _ in range(n)]


def synthetic_calibration() -> cost.Calibration:
    """A 'pair' of two 100x100 images at 64 and 96 px whose stages follow exactly
    backbone 0.1 + 1e-5 P, coarse 1e-9 P^2, fine 2e-6 P, other 0.01, outside 0.005."""
    cal = cost.Calibration((100, 100), (100, 100))
    for r in (64, 96):
        p = cost.pair_pixels((100, 100), (100, 100), r)
        cal.points[r] = {
            "pixels": p,
            "stages": {
                "backbone": 0.1 + 1e-5 * p,
                "coarse": 1e-9 * p**2,
                "fine": 2e-6 * p,
                "other": 0.01,
            },
            "outside": 0.005,
            "peak_bytes": 1000 + 4 * p,
        }
    return cal


def test_predict_extrapolates_each_stage_with_its_scaling():
    (e,) = cost.predict(synthetic_calibration(), [400], same_pairs(5), reuse=False)
    p = 2 * 400 * 400
    assert cost.pair_pixels((100, 100), (100, 100), 400) == p
    stages = {
        "backbone": 5 * (0.1 + 1e-5 * p),
        "coarse": 5 * 1e-9 * p**2,
        "fine": 5 * 2e-6 * p,
        "other": 5 * 0.01,
        "outside": 5 * 0.005,
    }
    assert e.stages == pytest.approx(stages, rel=1e-9)
    assert e.match_s == pytest.approx(sum(stages.values()) - stages["outside"], rel=1e-9)
    assert e.seconds == pytest.approx(sum(stages.values()), rel=1e-9)
    assert e.peak_bytes == 1000 + 4 * p


def test_reuse_runs_the_backbone_once_per_image():
    """A sequence of 5 pairs of one image 1: 6 backbone passes instead of 10."""
    cal = synthetic_calibration()
    (without,) = cost.predict(cal, [400], same_pairs(5), reuse=False)
    (with_,) = cost.predict(cal, [400], same_pairs(5), reuse=True)
    assert with_.stages["backbone"] == pytest.approx(without.stages["backbone"] * 6 / 10)
    assert with_.stages["coarse"] == without.stages["coarse"]


def test_each_pair_is_predicted_at_its_own_size():
    """A 100x50 pair (image k 50x100) at 400 px, beside one of the calibration pair's size:
    each stage is the sum of the two pairs' own; the peak is the largest pair's."""
    cal = synthetic_calibration()
    stages, memory = cal.fits()
    small = cost.PairShape((100, 50), (50, 100), "B")
    (e,) = cost.predict(cal, [400], [*same_pairs(1), small], reuse=True)
    big_p = cost.pair_pixels((100, 100), (100, 100), 400)
    small_p = cost.pair_pixels((100, 50), (50, 100), 400)
    assert small_p < big_p
    for name in ("coarse", "fine", "other", "outside"):
        expected = stages[name].at(big_p) + stages[name].at(small_p)
        assert e.stages[name] == pytest.approx(expected, rel=1e-12), name
    assert e.stages["backbone"] == pytest.approx(
        stages["backbone"].at(big_p) + stages["backbone"].at(small_p), rel=1e-12
    )
    assert e.peak_bytes == int(memory.at(big_p))


def test_pair_shapes_come_from_the_headers_and_fall_back_to_the_calibration_pair(tmp_path):
    import cv2
    import numpy as np

    from xres.data.base import Pair, image_1_key

    cv2.imwrite(str(tmp_path / "a.ppm"), np.zeros((30, 50, 3), np.uint8))
    (tmp_path / "b.tif").write_bytes(b"II*\x00")  # a format the header reader does not know
    pair = Pair("s/1-2", "v", tmp_path / "a.ppm", tmp_path / "b.tif", np.eye(3))
    (shape,) = cost.pair_shapes([pair], fallback=((1, 2), (3, 4)))
    # image 1 is keyed as the sweep keys it for feature reuse (one backbone pass per key)
    assert shape == cost.PairShape((30, 50), (3, 4), image_1_key(pair))
    assert image_1_key(pair) == f"path:{tmp_path / 'a.ppm'}"


def test_split_over_processes_is_the_longest_share():
    estimates = [
        cost.ResolutionEstimate(64, 4, 4.0, 4.0, None, {}),  # 1 s per job
        cost.ResolutionEstimate(96, 2, 6.0, 6.0, None, {}),  # 3 s per job
    ]
    assert cost.split_over(estimates, 1) == pytest.approx(10.0)
    assert cost.split_over(estimates, 2) == pytest.approx(5.0)  # 3+1+1 | 3+1+1
    assert cost.split_over(estimates, 8) == pytest.approx(3.0)  # one 96 px job


@pytest.mark.parametrize(
    "resolutions, expected",
    [
        ([720, 3840], (720, 1440)),
        ([320, 960], (320, 640)),
        ([4000], (720, 1440)),  # at most 720 and twice it
        ([100], (96, 192)),  # multiples of 16
        ([16], (32, 64)),  # at least 32
    ],
)
def test_calibration_resolutions_are_small(resolutions, expected):
    assert cost.calibration_resolutions(resolutions) == expected


@pytest.mark.parametrize(
    "n_pairs, expected",
    [(20, [0, 6, 13, 19]), (4, [0, 1, 2, 3]), (2, [0, 1]), (7, [0, 2, 4, 6])],
)
def test_calibration_pairs_are_spread_over_the_dataset(n_pairs, expected):
    assert cost.calibration_pairs(list(range(n_pairs))) == expected


class _Named:
    def __init__(self, name):
        self.name = name


def test_level_pairs_are_the_others_spread_over_the_dataset():
    pairs = [_Named(f"p{i}") for i in range(40)]
    scaling = cost.calibration_pairs(pairs)
    level = cost.level_pairs(pairs, scaling, n=5)
    assert [p.name for p in scaling] == ["p0", "p13", "p26", "p39"]
    assert [p.name for p in level] == ["p1", "p10", "p20", "p29", "p38"]
    assert cost.level_pairs(scaling, scaling) == []  # no pair left over


def _point(pixels, fine, outside=0.5):
    return {"pixels": pixels, "stages": {"fine": fine}, "outside": outside, "peak_bytes": 10}


def test_level_pairs_set_the_level_and_keep_the_measured_scaling():
    # two scaling pairs cost 1 s at 1000 px and 4 s at 4000 (k = 1); two level pairs cost
    # 4 s at 1000: the level of all is 2.5 s there, and the larger point is scaled by 2.5
    low = [_point(1000, 1.0), _point(1000, 1.0)]
    high = cost._mean_point([_point(4000, 4.0), _point(4000, 4.0)])
    measured = cost._mean_point(low)
    level = cost._mean_point(low + [_point(1000, 4.0, 1.0), _point(1000, 4.0, 1.0)])
    cost._rescale(high, level, measured)
    assert level["stages"]["fine"] == pytest.approx(2.5) and level["outside"] == 0.75
    assert high["stages"]["fine"] == pytest.approx(10.0) and high["pixels"] == 4000
    assert high["outside"] == pytest.approx(0.75)
    cal = cost.Calibration((8, 8), (8, 8), points={64: level, 128: high})
    stages, _ = cal.fits()
    assert stages["fine"].exponent == pytest.approx(1.0)  # the scaling pairs' own
    assert stages["fine"].at(2000) == pytest.approx(5.0)


def test_a_calibration_pair_that_fails_is_left_out(tmp_path):
    """v_tiny/1-6 (the last pair, one of the four calibrated) has a corrupt image: the
    estimate is made from the other three; with every pair corrupt, one clear error."""
    from xres.config import SweepSettings
    from xres.eval import runner

    root = make_tree(tmp_path / "hp")
    (root / "v_tiny" / "6.ppm").write_bytes(b"not an image")
    settings = SweepSettings(
        dataset="hpatches", root=root, sequences=("*",), resolutions=(64,), top=50
    )
    prepared = runner.prepare(settings)
    record = runner.estimate(settings, prepared)
    assert record["calibration_pairs"] == ["i_tiny/1-2", "i_tiny/1-5", "v_tiny/1-3"]
    assert record["level_pairs"] == [  # the six others, at the smaller resolution
        "i_tiny/1-3",
        "i_tiny/1-4",
        "i_tiny/1-6",
        "v_tiny/1-2",
        "v_tiny/1-4",
        "v_tiny/1-5",
    ]
    assert record["resolutions"]["64"]["pairs"] == 10
    for k in range(1, 7):
        (root / "i_tiny" / f"{k}.ppm").write_bytes(b"")
        (root / "v_tiny" / f"{k}.ppm").write_bytes(b"")
    with pytest.raises(XresError, match="the calibration failed: i_tiny/1-2"):
        runner.estimate(settings, prepared)


def test_sweep_estimate_prints_and_stores_nothing(tmp_path):
    root = make_tree(tmp_path / "hp")
    runs = tmp_path / "runs"
    args = ["sweep", "--dataset", "hpatches", "--root", str(root), "--sequences", "v_tiny"]
    args += ["--resolutions", "64,96", "--top", "50", "--runs-dir", str(runs), "--device", "cpu"]
    result = CliRunner().invoke(cli, [*args, "--estimate"])
    assert result.exit_code == 0, result.output
    assert "estimate, cpu, calibrated at 64/128 px" in result.output
    said = " ".join(result.output.split())  # as wrapped to the terminal
    assert "(calibrated on 4 pair(s) and 1 more at the smaller resolution;" in said
    assert "over N processes" in result.output
    assert not runs.exists()


def test_sweep_help_states_the_calibrations_pair_counts():
    # the help text is built from the constants the calibration uses (it read "4 pairs" and
    # "12 more" as literals), without importing torch for ``--help``
    said = " ".join(CliRunner().invoke(cli, ["sweep", "--help"]).output.split())
    counts = f"calibrated on {cost.CALIBRATION_PAIRS} pairs at two small resolutions and"
    assert f"{counts} {cost.LEVEL_PAIRS} more at the smaller one" in said
    import subprocess

    loaded = "import sys, xres.cli.sweep; print('torch' in sys.modules)"
    assert (
        subprocess.run(
            [sys.executable, "-c", loaded], capture_output=True, text=True, check=True
        ).stdout.strip()
        == "False"
    )


@pytest.mark.parametrize(
    "extra, env, needle",
    [
        (["--dataset", "inloc", "--root", "{tmp}", "--shortlist", "{tmp}/list.mat"], {}, "InLoc"),
        ([], {"WORLD_SIZE": "2", "RANK": "0", "LOCAL_RANK": "0"}, "one process"),
    ],
    ids=["inloc", "torchrun"],
)
def test_sweep_estimate_refused_is_one_line(tmp_path, monkeypatch, extra, env, needle):
    (tmp_path / "list.mat").write_bytes(b"")
    for key, value in env.items():
        monkeypatch.setenv(key, value)
    args = [a.format(tmp=tmp_path) for a in extra]
    result = CliRunner().invoke(cli, ["sweep", *args, "--device", "cpu", "--estimate"])
    one_line_error(result, "--estimate", needle)


def test_a_sweep_stores_its_prediction_and_report_shows_it_beside_the_actual(tmp_path):
    import json

    from xres.store import RunStore

    root = make_tree(tmp_path / "hp")
    runs = tmp_path / "runs"
    args = ["sweep", "--dataset", "hpatches", "--root", str(root), "--sequences", "v_tiny"]
    args += ["--resolutions", "64", "--top", "50", "--runs-dir", str(runs), "--device", "cpu"]
    result = CliRunner().invoke(cli, args)
    assert result.exit_code == 0, result.output
    assert "cost per pair" in result.output
    (folder,) = runs.iterdir()
    with RunStore.open(folder) as store:
        stored = store.manifest["estimate"]
    assert stored["calibration_px"] == [64, 128] and stored["resolutions"]["64"]["pairs"] == 5
    report = CliRunner().invoke(cli, ["report", str(folder), "--json", "-"])
    (row,) = json.loads(report.stdout)["cost"]
    assert row["resolution"] == 64 and row["load_wait_s"] >= 0
    assert row["actual_over_predicted"] == pytest.approx(
        row["actual_s_per_pair"] / row["predicted_s_per_pair"]
    )
