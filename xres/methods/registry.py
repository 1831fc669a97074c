"""Build a matcher by name. Adding one: a module with a class following
:mod:`xres.methods.base`, and one entry in ``METHODS``.
"""

from __future__ import annotations

from pathlib import Path

from xres.errors import XresError

METHODS = ("xrcnet", "sift")
DEFAULT_CHECKPOINT = Path(__file__).resolve().parents[1] / "assets" / "xres_demo.pt"


def default_checkpoint() -> Path:
    """The checkpoint shipped with xres (``xres/assets/xres_demo.pt``)."""
    if not DEFAULT_CHECKPOINT.is_file():
        raise XresError(f"no checkpoint given and the shipped one ({DEFAULT_CHECKPOINT}) is "
                        f"not installed; pass --checkpoint FILE (or use --method sift)")
    return DEFAULT_CHECKPOINT


def build_method(name: str, checkpoint: str | Path | None = None, device: str = "cpu",
                 config: str | Path | None = None, **kw):
    """A method object (see :mod:`xres.methods.base`) by name.

    ``xrcnet`` needs a checkpoint (default: the shipped one); ``sift`` takes none.
    """
    if name == "sift":
        from xres.methods.sift import SiftMethod

        return SiftMethod(**kw)
    if name == "xrcnet":
        from xres.methods.xrcnet import XRCNetMethod

        ckpt = Path(checkpoint) if checkpoint is not None else default_checkpoint()
        if not ckpt.is_file():
            raise FileNotFoundError(f"checkpoint not found: {ckpt}")
        return XRCNetMethod(ckpt, device=device, config=config, **kw)
    raise XresError(f"unknown method {name!r}; expected one of {', '.join(METHODS)}")
