"""``xres match`` and ``xres info`` through the CLI, bad inputs included."""

from __future__ import annotations

import subprocess
import sys

import cv2
import numpy as np
import pytest
from cli_helpers import one_line_error, run
from conftest import assert_matches_agree


@pytest.fixture
def ckpt(official_dir):
    return official_dir / "xrcnet_random.pth.tar"


def test_match_writes_official_export_and_plot(tmp_path, official_dir, ckpt):
    out, png = tmp_path / "m.npz", tmp_path / "m.png"
    r = run(
        "match",
        official_dir / "coffee_1.png",
        official_dir / "coffee_2.png",
        "--checkpoint",
        ckpt,
        "--resolution",
        400,
        "--out",
        out,
        "--plot",
        png,
    )
    assert r.exit_code == 0, r.output
    data = np.load(out)
    assert sorted(data.files) == ["keypoints_A", "keypoints_B", "scores"]
    golden = np.load(official_dir / "golden_coffee_400.npz")
    assert_matches_agree(  # to a near-tie: the goldens were made on another CPU
        np.hstack([data["keypoints_A"], data["keypoints_B"]]),
        data["scores"],
        np.hstack([golden["keypoints_A"], golden["keypoints_B"]]),
        golden["scores"],
    )
    assert png.stat().st_size > 1000


def test_grayscale_and_rgba_images_are_converted(tmp_path, official_dir, ckpt):
    img = cv2.imread(str(official_dir / "coffee_1.png"))
    cv2.imwrite(str(tmp_path / "g.png"), cv2.cvtColor(img, cv2.COLOR_BGR2GRAY))
    cv2.imwrite(str(tmp_path / "a.png"), cv2.cvtColor(img, cv2.COLOR_BGR2BGRA))
    r = run(
        "match",
        tmp_path / "g.png",
        tmp_path / "a.png",
        "-c",
        ckpt,
        "-r",
        128,
        "-o",
        tmp_path / "m.npz",
    )
    assert r.exit_code == 0, r.output
    assert np.load(tmp_path / "m.npz")["scores"].size > 0


def test_info(official_dir):
    r = run("info", official_dir / "xrcnet_nc_random.pth.tar")
    assert r.exit_code == 0, r.output
    assert "resnet18fpn_3_256_4" in r.output and "learned 4D" in r.output
    assert "4,081,009" in r.output and "DualRC-Net" in r.output


def test_bad_inputs(tmp_path, official_dir, ckpt):
    a, b = official_dir / "coffee_1.png", official_dir / "coffee_2.png"
    one_line_error(run("match", tmp_path / "none.png", b, "-c", ckpt), "image not found")
    (tmp_path / "text.png").write_text("not an image")
    one_line_error(run("match", a, tmp_path / "text.png", "-c", ckpt), "not a readable image")
    one_line_error(run("match", a, b, "-c", tmp_path / "none.pth"), "checkpoint not found")
    one_line_error(run("match", a, b, "-c", official_dir / "README.md"), "not a PyTorch checkpoint")
    one_line_error(run("match", a, b, "-c", ckpt, "-r", 16), "too small", "24")
    one_line_error(run("info", official_dir / "coffee_1.png"), "not a PyTorch checkpoint")
    one_line_error(run("match", a, b, "-c", ckpt, "--device", "tpu"), "device")


def test_console_script_one_line_error_no_traceback(tmp_path):
    p = subprocess.run(
        [sys.executable, "-m", "xres", "info", str(tmp_path / "missing.pth")],
        capture_output=True,
        text=True,
    )
    assert p.returncode == 2
    assert p.stderr.strip().startswith("error:") and len(p.stderr.strip().splitlines()) == 1


def test_checkpoint_that_does_not_fit_is_one_line(tmp_path, official_dir):
    import argparse

    import torch

    from xres.model.xrcnet import XRCNet

    a, b = official_dir / "coffee_1.png", official_dir / "coffee_2.png"
    sd = dict(XRCNet().state_dict())
    sd.pop("FeatureExtraction.fine_layer_block.weight")
    missing = tmp_path / "missing.pth"
    torch.save(
        {"state_dict": sd, "args": argparse.Namespace(config="configs/xrcnet.json")}, missing
    )
    one_line_error(
        run("match", a, b, "-c", missing),
        "missing 1 weights",
        "FeatureExtraction.fine_layer_block.weight",
    )
    unknown = tmp_path / "unknown.pth"
    torch.save(
        {
            "state_dict": {},
            "args": argparse.Namespace(
                backbone="vgg16", ncons_channels=[16, 1], ncons_kernel_sizes=[3, 3]
            ),
        },
        unknown,
    )
    one_line_error(run("info", unknown), "unknown backbone 'vgg16'")
