"""Checkpoint loading: official layouts as they are, xres's own format, strict keys, safety."""

from __future__ import annotations

import argparse
import json
import os

import pytest
import torch

from xres.config import ModelConfig
from xres.errors import XresError
from xres.model.checkpoint import load_checkpoint, read_checkpoint_file, save_xres_checkpoint
from xres.model.xrcnet import XRCNet


def test_official_xrcnet_layout_loads_every_weight(official_dir):
    ck = load_checkpoint(official_dir / "xrcnet_random.pth.tar")
    assert ck.config.backbone == "resnet18fpn_3_256_4" and not ck.config.nc_learned
    assert "args.config" in ck.source_format
    raw = read_checkpoint_file(official_dir / "xrcnet_random.pth.tar")["state_dict"]
    state = ck.model.state_dict()
    # every stored value, BatchNorm statistics included, is in the model
    for key, value in raw.items():
        assert torch.equal(state[key.removeprefix("module.")], value), key
    assert sum(v.numel() for v in raw.values()) == 4_082_895


def test_dualrc_layout_with_learned_consensus(official_dir):
    ck = load_checkpoint(official_dir / "xrcnet_nc_random.pth.tar")
    assert ck.config.nc_learned and ck.config.nc_channels == (16, 1)
    raw = read_checkpoint_file(official_dir / "xrcnet_nc_random.pth.tar")["state_dict"]
    w = ck.model.state_dict()["NeighConsensus.conv.0.weight"]
    assert w.shape == (3, 16, 1, 3, 3, 3) and torch.equal(w, raw["NeighConsensus.conv.0.weight"])


def _official_like(tmp_path, state_dict, args):
    path = tmp_path / "ckpt.pth.tar"
    torch.save({"epoch": 1, "state_dict": state_dict, "args": args, "optimizer": {}}, path)
    return path


def test_prefix_free_official_file_loads(tmp_path):
    model = XRCNet()
    sd = {k: v for k, v in model.state_dict().items() if "num_batches" not in k}
    path = _official_like(tmp_path, sd, argparse.Namespace(config="configs/xrcnet.json"))
    ck = load_checkpoint(path)
    assert torch.equal(
        ck.model.state_dict()["FeatureExtraction.fine_layer_block.weight"],
        sd["FeatureExtraction.fine_layer_block.weight"],
    )


def test_missing_and_unexpected_weights_are_named(tmp_path):
    sd = {"module." + k: v for k, v in XRCNet().state_dict().items()}
    sd.pop("module.FeatureExtraction.coarse_layer_block.bias")
    sd["module.extra.weight"] = torch.zeros(1)
    path = _official_like(tmp_path, sd, argparse.Namespace(config="configs/xrcnet.json"))
    with pytest.raises(XresError) as info:
        load_checkpoint(path)
    assert "FeatureExtraction.coarse_layer_block.bias" in str(info.value)
    assert "extra.weight" in str(info.value)


def test_wrong_shape_is_named(tmp_path):
    sd = dict(XRCNet().state_dict())
    sd["FeatureExtraction.fine_layer_block.bias"] = torch.zeros(3)
    path = _official_like(tmp_path, sd, argparse.Namespace(config="xrcnet.json"))
    with pytest.raises(XresError, match="fine_layer_block.bias has shape"):
        load_checkpoint(path)


def test_unknown_config_name_asks_for_config(tmp_path):
    path = _official_like(tmp_path, XRCNet().state_dict(), argparse.Namespace(config="mine.json"))
    with pytest.raises(XresError, match="--config"):
        load_checkpoint(path)


def test_config_override(tmp_path):
    model = XRCNet(ModelConfig(nc_learned=True))
    path = _official_like(tmp_path, model.state_dict(), argparse.Namespace(config="xrcnet.json"))
    with pytest.raises(XresError, match="unexpected 4 weights .NeighConsensus.conv.0.weight"):
        load_checkpoint(path)  # xrcnet.json says NC not learned: the NC weights are unexpected
    cfg = tmp_path / "nc.json"
    cfg.write_text(
        json.dumps(
            {
                "backbone": "resnet18fpn_3_256_4",
                "NCNet": {"kernel_sizes": [3, 3], "channels": [16, 1]},
            }
        )
    )
    assert load_checkpoint(path, cfg).config.nc_learned


def test_xres_format_roundtrip_fp16(tmp_path):
    torch.manual_seed(0)
    model = XRCNet()
    path = tmp_path / "mine.pt"
    save_xres_checkpoint(path, model, meta={"epochs": 3}, half=True)
    ck = load_checkpoint(path)
    assert ck.source_format == "xres" and ck.meta == {"epochs": 3}
    a = model.state_dict()["FeatureExtraction.coarse_layer_block.weight"]
    b = ck.model.state_dict()["FeatureExtraction.coarse_layer_block.weight"]
    assert b.dtype == torch.float32 and torch.allclose(a, b, atol=1e-3)


def test_pickled_code_is_never_executed(tmp_path):
    marker = tmp_path / "ran"

    class Evil:
        def __reduce__(self):
            return (os.system, (f"touch {marker}",))

    path = tmp_path / "evil.pth"
    torch.save({"state_dict": {}, "args": Evil()}, path)
    with pytest.raises(XresError, match="never executes"):
        load_checkpoint(path)
    assert not marker.exists()


@pytest.mark.parametrize("content", [b"", b"hello, not a checkpoint", b"PK\x03\x04broken zip"])
def test_not_a_checkpoint(tmp_path, content):
    path = tmp_path / "x.pth"
    path.write_bytes(content)
    with pytest.raises(XresError, match="not a PyTorch checkpoint"):
        load_checkpoint(path)


def test_unknown_backbone(tmp_path):
    args = argparse.Namespace(backbone="vgg16", ncons_channels=[16, 1], ncons_kernel_sizes=[3, 3])
    path = _official_like(tmp_path, {}, args)
    with pytest.raises(XresError, match="unknown backbone 'vgg16'"):
        load_checkpoint(path)


def test_missing_file():
    with pytest.raises(FileNotFoundError):
        load_checkpoint("/nonexistent/ckpt.pth")
