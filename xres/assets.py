"""Files shipped inside the package (the demo checkpoint)."""

from __future__ import annotations

from importlib import resources
from pathlib import Path

from xres.errors import XresError

DEMO_CHECKPOINT = "xres_demo.pt"


def asset_path(name: str) -> Path:
    return Path(str(resources.files("xres").joinpath("assets", name)))


def demo_checkpoint() -> Path:
    """The small demo model trained by xres on synthetic data (not the paper's weights)."""
    path = asset_path(DEMO_CHECKPOINT)
    if not path.is_file():
        raise XresError(
            "no shipped demo checkpoint in this installation; pass --checkpoint "
            "FILE (e.g. the official xrcnet.pth)"
        )
    return path
