"""``xres train``: target construction, the loss, determinism, resume, data, backbone weights."""

from __future__ import annotations

import json
import sys

import cv2
import numpy as np
import pytest
import torch
from cli_helpers import one_line_error, run

from xres.model.checkpoint import load_checkpoint
from xres.train import data as tdata
from xres.train.loop import (
    TrainConfig,
    batch_loss,
    build_model,
    build_optimiser,
    load_backbone_weights,
    map_torchvision_resnet,
    set_train_mode,
    train,
)
from xres.train.loss import bilinear_target, query_cells, target_distribution

TINY = {
    "image_size": 64,
    "batch_size": 2,
    "iterations": 2,
    "epochs": 1,
    "val_pairs": 2,
    "num_key": 16,
    "optimizer": "adam",
    "lr": 1e-3,
    "train_backbone": True,
    "seed": 3,
}


# -- target ------------------------------------------------------------------------------
def test_target_at_a_cell_centre_is_the_gaussian_kernel():
    # pixel (22, 14) is the centre of fine cell (5, 3): u = p / 4 - 0.5
    t = target_distribution(torch.tensor([[22.0, 14.0]]), 8, 10)[0]
    expected = torch.zeros(8, 10)
    expected[2:5, 4:7] = torch.tensor([[1, 2, 1], [2, 4, 2], [1, 2, 1]]) / 16
    assert torch.allclose(t, expected)
    assert t.sum().item() == pytest.approx(1.0)


def test_target_between_cells_is_bilinear_then_blurred():
    # u = (24 / 4 - 0.5, 15 / 4 - 0.5) = (5.5, 3.25): cells x 5, 6 and y 3, 4
    b = bilinear_target(torch.tensor([[24.0, 15.0]]), 8, 10)[0]
    expected = torch.zeros(8, 10)
    expected[3, 5] = expected[3, 6] = 0.5 * 0.75
    expected[4, 5] = expected[4, 6] = 0.5 * 0.25
    assert torch.allclose(b, expected)
    t = target_distribution(torch.tensor([[24.0, 15.0]]), 8, 10)[0]
    assert t.sum().item() == pytest.approx(1.0)
    assert t[3, 5].item() == pytest.approx((4 * 0.375 + 2 * 0.375 + 2 * 0.125 + 1 * 0.125) / 16)
    assert (t[:1] == 0).all() and (t[:, :3] == 0).all()


def test_target_at_the_border_keeps_its_mass_before_the_blur():
    b = bilinear_target(torch.tensor([[0.0, 0.0], [39.9, 31.9]]), 8, 10)
    assert b[0, 0, 0].item() == pytest.approx(1.0)
    assert b[1, 7, 9].item() == pytest.approx(1.0)
    assert torch.allclose(b.sum(dim=(1, 2)), torch.ones(2))


def test_query_cells_contain_the_pixel():
    cells = query_cells(torch.tensor([[0.0, 3.9], [22.0, 14.0], [100.0, -1.0]]), 8, 10)
    assert cells.tolist() == [[0, 0], [5, 3], [9, 0]]


# -- synthetic pairs ---------------------------------------------------------------------
def test_synthetic_pairs_are_exact_and_disjoint_from_the_eval_images():
    from xres.data.synthetic import EVAL_IMAGES

    train_photos, val_photos = tdata.photo_split()
    assert not set(train_photos) & set(EVAL_IMAGES)
    assert not set(val_photos) & set(EVAL_IMAGES)
    assert not set(train_photos) & set(val_photos)
    source = tdata.SyntheticPairs(train_photos[:1], 64, num_key=16)
    p = source.sample(np.random.default_rng(0))
    assert p.image_A.shape == p.image_B.shape == (64, 64, 3)
    assert len(p.queries_A) == len(p.targets_B) == 16
    assert np.allclose((p.queries_A - 2) % 4, 0)  # fine-cell centres
    assert ((p.targets_B >= 0) & (p.targets_B < 64)).all()
    again = source.sample(np.random.default_rng(0))
    assert np.array_equal(p.image_B, again.image_B)
    assert np.array_equal(p.targets_A, again.targets_A)


@pytest.mark.parametrize("share, identity", [(1.0, 8), (0.0, 0)])
def test_illumination_share_sets_the_pairs_of_identity_geometry(share, identity):
    # an illumination pair maps every query onto itself; a view pair moves them
    source = tdata.SyntheticPairs(tdata.photo_split()[0][:1], 64, 16, illumination_share=share)
    rng = np.random.default_rng(2)
    pairs = [source.sample(rng) for _ in range(8)]
    assert sum(np.allclose(p.queries_A, p.targets_B) for p in pairs) == identity


@pytest.mark.parametrize(
    "H, query, target",
    [
        (np.eye(3), (2.0, 6.0), (2.0, 6.0)),
        # x' = 2x in OpenCV's convention (centres at integers): 2 -> 1.5 -> 3 -> 3.5
        (np.diag([2.0, 2.0, 1.0]), (2.0, 6.0), (3.5, 11.5)),
        # a shift by one pixel is one pixel in either convention
        (np.array([[1.0, 0, 1], [0, 1, -1], [0, 0, 1]]), (2.0, 6.0), (3.0, 5.0)),
    ],
    ids=["identity", "scale-2", "shift"],
)
def test_correspondences_map_pixel_centres(H, query, target):
    src, dst = tdata.exact_correspondences(H, 32, 10**6, np.random.default_rng(0))
    i = np.flatnonzero((src == query).all(axis=1))
    assert len(i) == 1 and np.allclose(dst[i[0]], target)
    assert ((dst >= 0) & (dst < 32)).all()


def test_view_pairs_show_the_same_content_at_correspondences():
    # on a smooth image, the colour at a query in A is the colour at its target in B
    source = tdata.SyntheticPairs(("jacksboro_dem",), 128, num_key=64)
    rng = np.random.default_rng(4)
    views = 0
    for _ in range(6):
        p = source.sample(rng)
        a = p.image_A.astype(np.float64).mean(axis=2)
        b = cv2.GaussianBlur(p.image_B.astype(np.float64).mean(axis=2), (0, 0), 1.0)
        a = cv2.GaussianBlur(a, (0, 0), 1.0)
        sample_a = a[p.queries_A[:, 1].astype(int), p.queries_A[:, 0].astype(int)]
        t = np.clip(np.round(p.targets_B - 0.5).astype(int), 0, 127)
        sample_b = b[t[:, 1], t[:, 0]]
        if np.abs(p.targets_B - p.queries_A).max() > 1:  # a view, not an illumination pair
            views += 1
            assert np.corrcoef(sample_a, sample_b)[0, 1] > 0.8
    assert views >= 2


def test_sequence_views_are_made_as_the_evaluation_makes_a_v_pair():
    """Every pair is a view (points move), its content agrees at the correspondences, and
    the same generator state gives the same pair."""
    photo = tdata.SyntheticPairs(("jacksboro_dem",), 128).photos[0]
    rng = np.random.default_rng(5)
    for _ in range(4):
        p = tdata.sequence_pair(photo, rng, 128, 64)
        assert p is not None and p.image_A.shape == p.image_B.shape == (128, 128, 3)
        assert len(p.queries_A) == len(p.targets_B) == 64
        assert np.abs(p.targets_B - p.queries_A).max() > 1  # a view: points move
        a = cv2.GaussianBlur(p.image_A.astype(np.float64).mean(axis=2), (0, 0), 1.0)
        b = cv2.GaussianBlur(p.image_B.astype(np.float64).mean(axis=2), (0, 0), 1.0)
        sample_a = a[p.queries_A[:, 1].astype(int), p.queries_A[:, 0].astype(int)]
        t = np.clip(np.round(p.targets_B - 0.5).astype(int), 0, 127)
        assert np.corrcoef(sample_a, b[t[:, 1], t[:, 0]])[0, 1] > 0.8
    again = tdata.sequence_pair(photo, np.random.default_rng(5), 128, 64)
    first = tdata.sequence_pair(photo, np.random.default_rng(5), 128, 64)
    assert np.array_equal(again.image_B, first.image_B)


@pytest.mark.parametrize("share, identity", [(1.0, 8), (0.0, 0)])
def test_sequence_views_keep_the_illumination_share(share, identity):
    source = tdata.SyntheticPairs(
        tdata.photo_split()[0][:1], 64, 16, illumination_share=share, views="sequence"
    )
    rng = np.random.default_rng(2)
    pairs = [source.sample(rng) for _ in range(8)]
    assert sum(np.allclose(p.queries_A, p.targets_B) for p in pairs) == identity


def test_unknown_views_are_refused():
    from xres.errors import XresError

    with pytest.raises(XresError, match="unknown views 'tilted'"):
        tdata.SyntheticPairs(tdata.photo_split()[0][:1], 64, views="tilted")


@pytest.mark.parametrize("name", ["astronaut", "coffee", "chelsea", "rocket", "lena"])
def test_training_photographs_never_include_the_evaluation_ones(name):
    from xres.errors import XresError
    from xres.train import photos

    assert name not in photos.available()
    with pytest.raises(XresError, match="unknown training photograph"):
        photos.load(name)


def test_training_photographs_load_as_rgb_and_dead_leaves_are_fixed():
    from xres.train import photos

    for name in photos.EXTRA_SKIMAGE + photos.MATPLOTLIB + photos.DEAD_LEAVES[:1]:
        image = photos.load(name)
        assert image.dtype == np.uint8 and image.ndim == 3 and image.shape[2] == 3
        assert image.std() > 10, name  # not blank
    assert np.array_equal(photos.load("dead_leaves_0"), photos.load("dead_leaves_0"))
    assert not np.array_equal(photos.load("dead_leaves_0"), photos.load("dead_leaves_1"))


def test_hill_shade_of_planes():
    from xres.train.photos import hill_shade

    xs = np.mgrid[0:8, 0:8][1].astype(np.float64)
    # light from azimuth 315 deg at 45 deg: (0.5, -0.5, sin 45); the slope is scaled to 4
    expected = {
        "flat": (np.zeros((8, 8)), np.sin(np.pi / 4)),
        "facing": (-xs, (4 * 0.5 + np.sin(np.pi / 4)) / np.sqrt(17)),
        "away": (xs, 0.0),  # (-2 + sin 45) / sqrt(17) < 0: in shadow
    }
    for name, (elevation, light) in expected.items():
        shade = hill_shade(elevation)
        assert shade.shape == (8, 8, 3)
        assert (shade == np.floor(255 * light + 0.5)).all(), name


# -- loss and training -------------------------------------------------------------------
def test_loss_decreases_on_one_fixed_pair():
    torch.manual_seed(0)
    cfg = TrainConfig(**TINY)
    pair = tdata.SyntheticPairs(tdata.photo_split()[0][:1], 64, 32).sample(np.random.default_rng(1))
    model = build_model(cfg)
    opt, _ = build_optimiser(model, cfg)
    set_train_mode(model, cfg)
    losses = []
    for _ in range(6):
        opt.zero_grad()
        loss = batch_loss(model, [pair], torch.device("cpu"))
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert losses[-1] < losses[0] * 0.9, losses


def test_frozen_backbone_trains_only_the_fpn():
    cfg = TrainConfig(**{**TINY, "train_backbone": False})
    model = build_model(cfg)
    trainable = {n for n, p in model.named_parameters() if p.requires_grad}
    assert trainable and all("extractor_list" not in n for n in trainable)
    assert any("fine_layer_block" in n for n in trainable)


def _state(path):
    return load_checkpoint(path).model.state_dict()


def test_training_is_deterministic_and_resume_continues(tmp_path):
    cfg = TrainConfig(**{**TINY, "epochs": 2})
    train(cfg, tmp_path / "a")
    train(cfg, tmp_path / "b")
    sa, sb = _state(tmp_path / "a" / "epoch_002.pt"), _state(tmp_path / "b" / "epoch_002.pt")
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    # interrupted after epoch 1, then resumed: the same epoch-2 model
    first = train(cfg, tmp_path / "c", epochs=1)
    assert first.epoch == 1 and not (tmp_path / "c" / "epoch_002.pt").exists()
    one_line_error(run("train", "--resume", tmp_path / "c", "--lr", 0.1), "drop --lr")
    r = run("train", "--resume", tmp_path / "c")
    assert r.exit_code == 0, r.output
    sc = _state(tmp_path / "c" / "epoch_002.pt")
    assert all(torch.allclose(sa[k].float(), sc[k].float(), atol=1e-6) for k in sa)
    log = (tmp_path / "c" / "log.txt").read_text()
    assert "epoch 1 train_loss" in log and "epoch 2 train_loss" in log
    assert (tmp_path / "c" / "best.pt").is_file()
    meta = load_checkpoint(tmp_path / "c" / "epoch_002.pt").meta
    assert meta["epoch"] == 2 and meta["val_loss"] > 0


def test_cli_train_synthetic_writes_a_run(tmp_path):
    out = tmp_path / "run"
    r = run(
        "train",
        "--out",
        out,
        "--image-size",
        64,
        "--batch-size",
        1,
        "--iterations",
        1,
        "--epochs",
        1,
        "--val-count",
        1,
        "--num-key",
        8,
        "--seed",
        5,
    )
    assert r.exit_code == 0, r.output
    assert {"train.json", "log.txt", "epoch_001.pt", "best.pt", "state.pt"} <= {
        p.name for p in out.iterdir()
    }
    saved = json.loads((out / "train.json").read_text())
    assert saved["config"]["seed"] == 5 and saved["config"]["image_size"] == 64
    one_line_error(run("train", "--out", out), "not empty")
    one_line_error(run("train", "--resume", tmp_path / "nowhere"), "not found")


def test_config_file_in_the_official_layout(tmp_path, reference_dir):
    from xres.train.loop import config_from_file

    settings = config_from_file(reference_dir / "xrcnet.json")
    cfg = TrainConfig.from_dict(settings)
    assert (cfg.image_size, cfg.num_key, cfg.batch_size, cfg.epochs) == (400, 128, 64, 40)
    assert (cfg.optimizer, cfg.lr, cfg.milestones) == ("sgd", 0.01, (5, 10, 15))
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"image_size": 64, "colour": 1}))
    one_line_error(run("train", "--out", tmp_path / "x", "--config-file", bad), "colour")


# -- MegaDepth format --------------------------------------------------------------------
@pytest.fixture
def megadepth(tmp_path):
    images = tmp_path / "images"
    (images / "scene").mkdir(parents=True)
    rng = np.random.default_rng(0)
    for name, (h, w) in {"a.png": (48, 96), "b.png": (64, 64)}.items():
        cv2.imwrite(str(images / "scene" / name), rng.integers(0, 255, (h, w, 3), np.uint8))
    pairs = tmp_path / "pairs.txt"
    lines = [
        "scene/a.png scene/b.png 48 24 32 32 0 0 10 10 95 47 63 63",
        "scene/b.png scene/a.png 32 32 48 24 200 5 1 1",
    ]
    pairs.write_text("\n".join(lines) + "\n")
    return pairs, images


def test_megadepth_pairs_are_parsed_and_scaled(megadepth):
    pairs, images = megadepth
    lines = tdata.read_pairs_file(pairs)
    assert [(p.line, p.image_1, len(p.points)) for p in lines] == [
        (1, "scene/a.png", 3),
        (2, "scene/b.png", 2),
    ]
    source = tdata.MegaDepthPairs(pairs, images, 32, num_key=8)
    p = source.get(0, np.random.default_rng(0))
    assert p.image_A.shape == p.image_B.shape == (32, 32, 3)
    order = np.argsort(p.queries_A[:, 0])
    # a.png is 96x48 -> x / 3, y * 2 / 3; b.png is 64x64 -> / 2
    assert np.allclose(p.queries_A[order], [[0, 0], [16, 16], [95 / 3, 47 * 32 / 48]])
    assert np.allclose(p.targets_B[order], [[5, 5], [16, 16], [31.5, 31.5]])
    assert np.array_equal(p.queries_B, p.targets_B)
    q = source.get(1, np.random.default_rng(0))  # x = 200 lies outside b.png: dropped
    assert len(q.queries_A) == 1


def test_cli_train_on_a_pairs_file(tmp_path, megadepth):
    pairs, images = megadepth
    r = run(
        "train",
        "--out",
        tmp_path / "run",
        "--pairs",
        pairs,
        "--images",
        images,
        "--image-size",
        32,
        "--epochs",
        1,
        "--num-key",
        4,
        "--batch-size",
        1,
    )
    assert r.exit_code == 0, r.output
    assert "1 training / 1 validation pairs" in (tmp_path / "run" / "log.txt").read_text()


@pytest.mark.parametrize(
    "content, needles",
    [
        ("a.png b.png 1 2 3\n", [":1:", "5 field"]),
        ("# comment\na.png b.png 1 2 3 4\na.png b.png 1 2 3 x\n", [":3:", "'x' is not a number"]),
        ("a.png b.png 1 2 3 4 5 6\n", [":1:", "multiple of 4"]),
        ("\n", ["has no pairs"]),
    ],
)
def test_bad_pairs_lines_name_the_line(tmp_path, megadepth, content, needles):
    _, images = megadepth
    bad = tmp_path / "bad.txt"
    bad.write_text(content)
    one_line_error(
        run("train", "--out", tmp_path / "r", "--pairs", bad, "--images", images), *needles
    )


def test_missing_pairs_file_images_dir_and_image(tmp_path, megadepth):
    pairs, images = megadepth
    one_line_error(
        run("train", "--out", tmp_path / "r", "--pairs", tmp_path / "none.txt", "--images", images),
        "pairs file not found",
    )
    one_line_error(
        run("train", "--out", tmp_path / "r", "--pairs", pairs, "--images", tmp_path / "noimg"),
        "images folder not found",
    )
    one_line_error(run("train", "--out", tmp_path / "r", "--pairs", pairs), "--images")
    missing = tmp_path / "missing.txt"
    missing.write_text("scene/a.png scene/zzz.png 1 1 2 2\n")
    one_line_error(
        run("train", "--out", tmp_path / "r", "--pairs", missing, "--images", images),
        "missing.txt:1",
        "scene/zzz.png",
    )


# -- backbone weights --------------------------------------------------------------------
def _torchvision_layout(model) -> dict:
    names = {
        "0.0.": "conv1.",
        "0.1.": "bn1.",
        "0.4.": "layer1.",
        "1.0.": "layer2.",
        "2.0.": "layer3.",
    }
    out = {}
    for key, value in model.state_dict().items():
        if key.startswith("FeatureExtraction.extractor_list."):
            rest = key[len("FeatureExtraction.extractor_list.") :]
            src = next(s for s in names if rest.startswith(s))
            out[names[src] + rest[len(src) :]] = value.clone()
    return out


def test_backbone_weights_map_from_torchvision_layout(tmp_path):
    torch.manual_seed(1)
    donor = build_model(TrainConfig(**TINY))
    state = _torchvision_layout(donor)
    assert "conv1.weight" in state and "layer1.0.conv1.weight" in state
    assert "layer3.1.bn2.running_var" in state
    state["layer4.0.conv1.weight"] = torch.zeros(512, 256, 3, 3)  # ignored
    state["fc.weight"] = torch.zeros(1000, 512)
    path = tmp_path / "resnet18.pth"
    torch.save(state, path)
    assert set(map_torchvision_resnet(state)) <= set(donor.state_dict())
    torch.manual_seed(2)
    model = build_model(TrainConfig(**{**TINY, "backbone_weights": str(path)}))
    mine, theirs = model.state_dict(), donor.state_dict()
    for key in theirs:
        if "extractor_list" in key:
            assert torch.equal(mine[key], theirs[key]), key
    assert not torch.equal(
        mine["FeatureExtraction.fine_layer_block.weight"],
        theirs["FeatureExtraction.fine_layer_block.weight"],
    )
    del state["layer2.0.conv1.weight"]
    torch.save(state, path)
    with pytest.raises(ValueError, match="missing 1 weights.*layer2.0.conv1.weight"):
        load_backbone_weights(build_model(TrainConfig(**TINY)), path)
    one_line_error(
        run("train", "--out", tmp_path / "r", "--backbone-weights", tmp_path / "none.pth"),
        "backbone weights not found",
    )


def test_ship_writes_an_fp16_checkpoint_with_config_and_log(tmp_path):
    from xres.model.checkpoint import read_checkpoint_file
    from xres.train.ship import ship

    cfg = TrainConfig(**{**TINY, "val_resolutions": (64,)})
    train(cfg, tmp_path / "run", command="xres train --test")
    target = ship(tmp_path / "run", tmp_path / "assets")
    raw = read_checkpoint_file(target)
    assert raw["state_dict"]["FeatureExtraction.fine_layer_block.weight"].dtype == torch.float16
    loaded = load_checkpoint(target)
    assert loaded.meta["epoch"] == 1 and "not the paper's weights" in loaded.meta["note"]
    info = json.loads((tmp_path / "assets" / "xres_demo.json").read_text())
    assert info["command"] == "xres train --test" and info["train_config"]["image_size"] == 64
    assert "epoch 1 train_loss" in (tmp_path / "assets" / "xres_demo_log.txt").read_text()
    assert set(info["val_mma"]["64"]["area"]) == {"i", "v", "overall"}
    curves = (tmp_path / "assets" / "xres_demo_val_mma.jsonl").read_text().splitlines()
    assert json.loads(curves[0])["epoch"] == 1
    card = (tmp_path / "assets" / "xres_demo_card.md").read_text()
    for needle in (
        "xres train --test",
        "not the paper's weights",
        "astronaut, coffee",
        "1 epochs of 2 batches of 2 pairs at 64 px",
        "64px area i",
        "What it is not",
    ):
        assert needle in card, needle


# -- validation by the evaluation's MMA --------------------------------------------------
@pytest.mark.parametrize(
    "record, score",
    [
        ({"val_loss": 0.5}, 0.5),
        ({"val_loss": 0.5, "val_mma": {}}, 0.5),
        (
            {"val_loss": 0.5, "val_mma": {"320": {"area": {"overall": 2.0}}}},
            -2.0,
        ),
        (
            {
                "val_loss": 0.5,
                "val_mma": {"320": {"area": {"overall": 2.0}}, "640": {"area": {"overall": 3.0}}},
            },
            -2.5,
        ),
    ],
    ids=["loss", "empty-mma", "one-resolution", "mean-of-two"],
)
def test_best_epoch_score(record, score):
    from xres.train.loop import validation_score

    assert validation_score(record) == score


def test_validation_sequences_are_the_evaluations_generator_on_validation_photos():
    from xres.data.synthetic import sequence_images
    from xres.train import validate
    from xres.train.photos import load

    pairs = validate.validation_pairs(("coins",), size=96)
    assert [p.split for p in pairs] == ["i"] * 5 + ["v"] * 5
    rng = np.random.default_rng([validate.VAL_SEED, 0, ord("v")])
    images, Hs = sequence_images("v", load("coins"), rng, 96)
    assert np.array_equal(pairs[5].image_A, images[0])
    assert np.array_equal(pairs[9].image_B, images[5]) and np.array_equal(pairs[9].H, Hs[4])
    assert all(np.array_equal(p.H, np.eye(3)) for p in pairs[:5])


def test_training_logs_per_split_validation_mma_and_keeps_the_best_area(tmp_path):
    cfg = TrainConfig(**{**TINY, "epochs": 2, "val_resolutions": (64, 96)})
    state = train(cfg, tmp_path / "r")
    lines = [json.loads(x) for x in (tmp_path / "r" / "val_mma.jsonl").read_text().splitlines()]
    assert [x["epoch"] for x in lines] == [1, 2]
    for x in lines:
        for res in ("64", "96"):
            assert set(x[res]["area"]) == set(x[res]["mma3"]) == {"i", "v", "overall"}
            assert 0 <= x[res]["area"]["v"] <= 5
    means = [(x["64"]["area"]["overall"] + x["96"]["area"]["overall"]) / 2 for x in lines]
    best = int(np.argmax(means)) + 1
    assert load_checkpoint(tmp_path / "r" / "best.pt").meta["epoch"] == best
    assert state.best == pytest.approx(-max(means))
    log = (tmp_path / "r" / "log.txt").read_text()
    assert "64px area i" in log and "96px area i" in log


# -- the coarse head: its own learning rate, and epochs that train it alone ---------------
def test_coarse_head_epochs_train_only_the_coarse_head_then_everything(tmp_path):
    cfg = TrainConfig(**{**TINY, "epochs": 2, "coarse_head_lr": 1e-2, "coarse_head_epochs": 1})
    torch.manual_seed(cfg.seed)
    init = build_model(cfg).state_dict()
    train(cfg, tmp_path / "r")
    e1 = _state(tmp_path / "r" / "epoch_001.pt")
    e2 = _state(tmp_path / "r" / "epoch_002.pt")
    changed = {k for k in init if not torch.equal(init[k].float(), e1[k].float())}
    assert changed == {
        "FeatureExtraction.coarse_layer_block.weight",
        "FeatureExtraction.coarse_layer_block.bias",
    }  # BatchNorm statistics included: the frozen parts ran in eval mode
    assert not torch.equal(
        e1["FeatureExtraction.fine_layer_block.weight"].float(),
        e2["FeatureExtraction.fine_layer_block.weight"].float(),
    )


@pytest.mark.parametrize(
    "settings, lrs",
    [({}, [1e-3]), ({"coarse_head_lr": 1e-2}, [1e-2, 1e-3])],
    ids=["one-group", "coarse-head-group"],
)
def test_parameter_groups(settings, lrs):
    from xres.train.loop import parameter_groups

    cfg = TrainConfig(**{**TINY, **settings})
    model = build_model(cfg)
    groups = parameter_groups(model, cfg)
    assert [g["lr"] for g in groups] == lrs
    assert sum(len(g["params"]) for g in groups) == len(list(model.parameters()))
    if len(groups) == 2:
        head = dict(model.named_parameters())
        assert [id(p) for p in groups[0]["params"]] == [
            id(head["FeatureExtraction.coarse_layer_block.weight"]),
            id(head["FeatureExtraction.coarse_layer_block.bias"]),
        ]


def _one_epoch(tmp_path, **settings) -> tuple[dict, dict]:
    """The state dicts before and after one tiny epoch with ``settings``."""
    cfg = TrainConfig(**{**TINY, **settings})
    torch.manual_seed(cfg.seed)
    init = build_model(cfg).state_dict()
    train(cfg, tmp_path / "r")
    return init, _state(tmp_path / "r" / "epoch_001.pt")


def _changed(init: dict, after: dict) -> set[str]:
    return {k for k in init if not torch.equal(init[k].float(), after[k].float())}


def test_heads_only_trains_the_two_heads_and_keeps_batchnorm_statistics(tmp_path):
    changed = _changed(*_one_epoch(tmp_path, heads_only=True))
    assert changed == {
        f"FeatureExtraction.{h}_layer_block.{w}"
        for h in ("fine", "coarse")
        for w in ("weight", "bias")
    }


def test_fine_only_trains_the_fine_path_alone(tmp_path):
    changed = _changed(*_one_epoch(tmp_path, fine_only=True, fine_contrast=1.0))
    assert changed == {
        f"FeatureExtraction.{layer}.{w}"
        for layer in ("inner_block_list.1", "inner_block_list.2", "fine_layer_block")
        for w in ("weight", "bias")
    }


def test_freeze_batchnorm_keeps_the_statistics_while_the_resnet_trains(tmp_path):
    init, e1 = _one_epoch(tmp_path, train_backbone=True, freeze_batchnorm=True)
    stats = [k for k in init if k.endswith(("running_mean", "running_var"))]
    assert stats and all(torch.equal(init[k].float(), e1[k].float()) for k in stats)
    conv = "FeatureExtraction.extractor_list.0.0.weight"  # the stem trains
    assert not torch.equal(init[conv].float(), e1[conv].float())


def test_contrast_term_is_the_cross_entropy_of_the_cosine_softmax():
    """Exact on a 1 x 2 target grid: query feature e0, targets e0 and e1 (cos 1 and 0)."""
    from xres.train.loss import CONTRAST_TEMPERATURE, contrast_loss

    fine_S = torch.zeros(1, 2, 1, 1)
    fine_S[0, 0] = 1.0
    fine_T = torch.zeros(1, 2, 1, 2)
    fine_T[0, 0, 0, 0] = 1.0
    fine_T[0, 1, 0, 1] = 1.0
    cells = torch.zeros(1, 2, dtype=torch.long)
    z = 1 / CONTRAST_TEMPERATURE
    for weights, expected in (
        ((1.0, 0.0), -z + np.log(np.exp(z) + 1)),  # all mass on the matching position
        ((0.0, 1.0), np.log(np.exp(z) + 1)),  # all on the other one
        ((0.5, 0.5), -z / 2 + np.log(np.exp(z) + 1)),
    ):
        target = torch.tensor(weights).view(1, 1, 2)
        assert contrast_loss(fine_S, fine_T, cells, target).item() == pytest.approx(
            expected, abs=1e-5
        )


@pytest.mark.parametrize(
    "maps, in_first, expected",
    [
        ((0.75, 0.25), 1.0, -np.log(0.75)),  # all target mass in the first coarse cell
        ((0.75, 0.25), 0.5, -(np.log(0.75) + np.log(0.25)) / 2),  # split over both
        ((1.5, -0.5), 0.0, -np.log(1e-8)),  # a negative map value is clamped for the log
    ],
    ids=["first-cell", "split", "negative-clamped"],
)
def test_coarse_contrast_term_pools_the_target_per_coarse_cell(maps, in_first, expected):
    from xres.train.loss import coarse_contrast_loss

    target = torch.zeros(1, 4, 8)  # fine grid of a 1 x 2 coarse grid, ratio 4
    target[0, 1, 2] = in_first  # inside coarse cell 0
    target[0, 3, 5] = 1 - in_first  # inside coarse cell 1
    loss = coarse_contrast_loss(torch.tensor(maps).view(1, 1, 2), target, 4)
    assert loss.item() == pytest.approx(expected, rel=1e-5)


def test_init_checkpoint_starts_from_its_weights(tmp_path):
    train(TrainConfig(**TINY), tmp_path / "a")
    start = tmp_path / "a" / "epoch_001.pt"
    model = build_model(TrainConfig(**{**TINY, "seed": 9, "init_checkpoint": str(start)}))
    saved = _state(start)
    assert all(torch.equal(saved[k].float(), v.float()) for k, v in model.state_dict().items())
    one_line_error(
        run("train", "--out", tmp_path / "b", "--init-checkpoint", tmp_path / "none.pt"),
        "none.pt",
    )
    # shipped, the model names the run it started from and that run's seed (its random start)
    from xres.train.ship import ship

    train(TrainConfig(**{**TINY, "seed": 9, "init_checkpoint": str(start)}), tmp_path / "c")
    ship(tmp_path / "c", tmp_path / "assets")
    info = json.loads((tmp_path / "assets" / "xres_demo.json").read_text())
    assert info["random_start_seed"] == TINY["seed"] and info["train_config"]["seed"] == 9
    assert info["started_from"][0]["checkpoint"] == str(start)
    assert info["started_from"][0]["epochs"] == 1
    card = (tmp_path / "assets" / "xres_demo_card.md").read_text()
    assert f"It started from `{start}` (its run finished 1 epochs in " in card


def test_lineage_of_a_start_whose_run_folder_has_no_log(tmp_path):
    # a start whose run folder lost its log (or never finished an epoch) counts 0 epochs
    # and 0 minutes; before, the minutes read the missing log and the ship failed
    from xres.train.ship import started_from

    train(TrainConfig(**TINY), tmp_path / "a")
    (tmp_path / "a" / "log.txt").unlink()
    start = tmp_path / "a" / "epoch_001.pt"
    [entry] = started_from(str(start))
    assert (entry["epochs"], entry["minutes"]) == (0, 0.0)
    assert entry["checkpoint"] == str(start)


def test_loss_terms_add_their_weights_times_each_term():
    """direction_loss with ``LossTerms`` = the official loss + weight x each term, exactly."""
    from xres.model.reweight import coarse_maps
    from xres.train.loss import (
        OFFICIAL,
        LossTerms,
        coarse_contrast_loss,
        contrast_loss,
        direction_loss,
        query_cells,
        target_distribution,
    )

    g = torch.Generator().manual_seed(0)
    fine_S = torch.nn.functional.normalize(torch.randn(1, 8, 8, 8, generator=g), dim=1)
    fine_T = torch.nn.functional.normalize(torch.randn(1, 8, 8, 8, generator=g), dim=1)
    corr = torch.rand(1, 1, 2, 2, 2, 2, generator=g)
    queries = torch.tensor([[5.0, 9.0], [20.0, 14.0]])
    targets = torch.tensor([[6.0, 10.0], [18.0, 22.0]])
    args = (corr, fine_S, fine_T, queries, targets, 4, 4, True)
    cells = query_cells(queries, 8, 8, 4)
    target = target_distribution(targets, 8, 8, 4)
    fine = contrast_loss(fine_S, fine_T, cells, target, 0.1)
    coarse = coarse_contrast_loss(coarse_maps(corr, cells, 4, True), target, 4)
    official = direction_loss(*args, OFFICIAL)
    both = direction_loss(*args, LossTerms(fine_contrast=2.0, temperature=0.1, coarse_contrast=0.5))
    assert fine.item() > 0 and coarse.item() > 0
    assert both.item() == pytest.approx((official + 2.0 * fine + 0.5 * coarse).item(), rel=1e-6)


def test_ship_blend_averages_the_weights_and_names_both_models(tmp_path):
    from xres.model.checkpoint import file_sha256
    from xres.train.ship import ship

    assets = tmp_path / "assets"
    train(TrainConfig(**TINY), tmp_path / "a", command="xres train --first")
    partner = ship(tmp_path / "a", assets)
    before, partner_sha = load_checkpoint(partner).model.state_dict(), file_sha256(partner)
    cfg = TrainConfig(**{**TINY, "seed": 3, "init_checkpoint": str(partner)})
    train(cfg, tmp_path / "b", command="xres train --second")
    run = load_checkpoint(tmp_path / "b" / "best.pt").model.state_dict()
    # the partner is the file being replaced, as when the shipped model is blended
    target = ship(tmp_path / "b", assets, blend_with=partner, blend_weight=0.25)
    shipped = load_checkpoint(target).model.state_dict()
    for key, value in shipped.items():
        if value.is_floating_point():
            expected = 0.25 * run[key] + 0.75 * before[key]
            assert torch.allclose(value, expected, rtol=2e-3, atol=1e-4), key  # fp16 storage
    conv = "FeatureExtraction.fine_layer_block.weight"
    assert not torch.allclose(run[conv], before[conv])  # the test can tell the two apart
    info = json.loads((assets / "xres_demo.json").read_text())
    assert info["blend"]["sha256"] == partner_sha and info["blend"]["weight_of_run"] == 0.25
    assert info["blend"]["command"] == "xres train --first"
    assert info["started_from"][0]["sha256"] == partner_sha
    assert info["random_start_seed"] == TINY["seed"]  # the partner trained from it
    card = (assets / "xres_demo_card.md").read_text()
    assert "0.25 x that epoch + 0.75 x" in card and partner_sha[:12] in card
    assert "xres train --first" in card and "xres train --second" in card
    assert f"ship RUN --blend-with {partner} --blend-weight 0.25`" in card
    assert f"It started from `{partner}` (sha256 {partner_sha[:12]}...)" in card


@pytest.mark.parametrize(
    "kwargs, needle",
    [
        ({"blend_weight": 0.0}, "blend-weight must be in"),
        ({"blend_weight": 1.5}, "blend-weight must be in"),
        ({"blend_weight": None}, "go together"),
    ],
    ids=["weight-0", "weight-above-1", "no-weight"],
)
def test_ship_blend_bad_settings(tmp_path, kwargs, needle):
    from xres.errors import XresError
    from xres.train.ship import ship

    train(TrainConfig(**TINY), tmp_path / "a")
    with pytest.raises(XresError, match=needle):
        ship(tmp_path / "a", tmp_path / "assets", blend_with=tmp_path / "a" / "best.pt", **kwargs)


@pytest.mark.parametrize(
    "extra, needle",
    [
        (["--blend-with", "missing.pt", "--blend-weight", "0.5"], "checkpoint not found"),
        (["--blend-with", "missing.pt", "--blend-weight", "2"], "blend-weight must be in"),
        (["--blend-weight", "0.5"], "go together"),
    ],
    ids=["missing-partner", "weight-above-1", "weight-alone"],
)
def test_ship_command_bad_input_is_one_line(tmp_path, monkeypatch, capsys, extra, needle):
    from xres.train import ship as ship_module

    train(TrainConfig(**TINY), tmp_path / "a")
    argv = ["ship", str(tmp_path / "a"), "--assets", str(tmp_path / "assets"), *extra]
    monkeypatch.setattr(sys, "argv", argv)
    with pytest.raises(SystemExit) as exited:
        ship_module.main()
    err = capsys.readouterr().err
    assert exited.value.code == 2 and err.startswith("error: ") and needle in err
    assert len(err.strip().splitlines()) == 1 and not (tmp_path / "assets").exists()
