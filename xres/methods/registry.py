"""Build a matcher by name. Adding one: a module with a class following
:mod:`xres.methods.base`, and one entry in ``FACTORIES`` (or :func:`register_method`).
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from xres.errors import XresError


def default_checkpoint() -> Path:
    """The checkpoint shipped with xres (``xres/assets/xres_demo.pt``); XresError if absent."""
    from xres.assets import demo_checkpoint

    return demo_checkpoint()


def _sift(checkpoint=None, device="cpu", config=None, **kw):
    from xres.methods.sift import SiftMethod

    return SiftMethod(**kw)


def _xrcnet(checkpoint=None, device="cpu", config=None, **kw):
    from xres.methods.xrcnet import XRCNetMethod

    ckpt = Path(checkpoint) if checkpoint is not None else default_checkpoint()
    if not ckpt.is_file():
        raise FileNotFoundError(f"checkpoint not found: {ckpt}")
    return XRCNetMethod(ckpt, device=device, config=config, **kw)


# name -> factory(checkpoint=None, device="cpu", config=None, **kw) -> method
FACTORIES: dict[str, Callable] = {"xrcnet": _xrcnet, "sift": _sift}
NEEDS_CHECKPOINT = {"xrcnet"}


def register_method(name: str, factory: Callable, needs_checkpoint: bool = False) -> None:
    FACTORIES[name] = factory
    if needs_checkpoint:
        NEEDS_CHECKPOINT.add(name)


def method_names() -> list[str]:
    return list(FACTORIES)


def build_method(name: str, checkpoint: str | Path | None = None, device: str = "cpu",
                 config: str | Path | None = None, **kw):
    """A method object (see :mod:`xres.methods.base`) by name.

    ``xrcnet`` needs a checkpoint (default: the shipped one); ``sift`` takes none.
    """
    if name not in FACTORIES:
        raise XresError(f"unknown method {name!r}; expected one of {', '.join(FACTORIES)}")
    return FACTORIES[name](checkpoint=checkpoint, device=device, config=config, **kw)
