"""Model settings as a frozen dataclass, and the known official configs by base name."""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from importlib import resources
from pathlib import Path

from xres.errors import XresError

KNOWN_CONFIGS = ("xrcnet.json", "dualrcnet.json")


@dataclass(frozen=True)
class ModelConfig:
    """What builds an XRCNet-family model.

    Attributes:
        backbone: official backbone name (see ``xres.model.backbone.BACKBONES``).
        nc_learned: learned 4D neighbourhood consensus (DualRC-Net) or identity (XRCNet).
        nc_kernel_sizes, nc_channels: the consensus stack when learned.
        im_fe_ratio: image pixels per coarse cell (16).
        fine_coarse_ratio: fine cells per coarse cell along each axis (4).
    """

    backbone: str = "resnet18fpn_3_256_4"
    nc_learned: bool = False
    nc_kernel_sizes: tuple[int, ...] = (3, 3)
    nc_channels: tuple[int, ...] = (16, 1)
    im_fe_ratio: int = 16
    fine_coarse_ratio: int = 4
    extra: dict = field(default_factory=dict, compare=False, hash=False)

    @property
    def fine_stride(self) -> int:
        """Image pixels per fine cell (4)."""
        return self.im_fe_ratio // self.fine_coarse_ratio

    def to_dict(self) -> dict:
        d = asdict(self)
        d.pop("extra")
        d["nc_kernel_sizes"] = list(self.nc_kernel_sizes)
        d["nc_channels"] = list(self.nc_channels)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> ModelConfig:
        return cls(backbone=d["backbone"], nc_learned=bool(d["nc_learned"]),
                   nc_kernel_sizes=tuple(d["nc_kernel_sizes"]), nc_channels=tuple(d["nc_channels"]),
                   im_fe_ratio=int(d.get("im_fe_ratio", 16)),
                   fine_coarse_ratio=int(d.get("fine_coarse_ratio", 4)))


def from_official_json(config: dict) -> ModelConfig:
    """Settings from an official training config (``configs/xrcnet.json`` layout).

    Defaults are the official loader's: NC learned unless ``NCNet.learned`` is false.
    """
    nc = config.get("NCNet", {})
    return ModelConfig(
        backbone=config.get("backbone", "resnet101fpn_3_1024_4"),
        nc_learned=bool(nc.get("learned", True)),
        nc_kernel_sizes=tuple(nc.get("kernel_sizes", (3, 3))),
        nc_channels=tuple(nc.get("channels", (16, 1))),
        im_fe_ratio=int(config.get("im_fe_ratio", 16)),
        fine_coarse_ratio=int(config.get("fine_coarse_ratio", 4)),
        extra={"training": config.get("training", {})},
    )


def read_config_file(path: str | Path) -> dict:
    """An official-layout JSON config from a file."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"config file not found: {path}")
    try:
        return json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise XresError(f"config {path} is not valid JSON: {exc}") from None


def known_config(name: str) -> dict:
    """The built-in copy of an official config, found by base name (``xrcnet.json``)."""
    base = Path(str(name)).name
    if base not in KNOWN_CONFIGS:
        raise XresError(f"checkpoint names config {name!r}, not a known one "
                        f"({', '.join(KNOWN_CONFIGS)}); pass --config FILE")
    return json.loads(resources.files("xres").joinpath("configs", base).read_text())
