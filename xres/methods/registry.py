"""Build a matcher by name. Adding one: a module with a class following
:mod:`xres.methods.base`, and one entry in ``FACTORIES`` (or :func:`register_method`).

Plugins, without editing xres (the contract is in :mod:`xres.methods.base`):

- ``--method package.module:Class``: the attribute after ``:`` of the imported module;
- ``--method NAME`` where an installed distribution declares NAME in the entry point group
  ``xres.methods`` (``[project.entry-points."xres.methods"] NAME = "package.module:Class"``).

Built-in names win over entry points of the same name.
"""

from __future__ import annotations

import importlib
import re
from collections.abc import Callable
from importlib import metadata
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


def _loftr(checkpoint=None, device="cpu", config=None, **kw):
    from xres.methods.loftr import LoFTRMethod

    return LoFTRMethod(checkpoint, device=device, **kw)


def _disk_lightglue(checkpoint=None, device="cpu", config=None, **kw):
    from xres.methods.disk_lightglue import DiskLightGlueMethod

    return DiskLightGlueMethod(checkpoint, device=device, **kw)


# name -> factory(checkpoint=None, device="cpu", config=None, **kw) -> method
# (loftr, disk-lightglue: kornia, pip install 'xres[kornia]'; checkpoint = --weights FILE)
FACTORIES: dict[str, Callable] = {
    "xrcnet": _xrcnet,
    "sift": _sift,
    "loftr": _loftr,
    "disk-lightglue": _disk_lightglue,
}
NEEDS_CHECKPOINT = {"xrcnet"}


def register_method(name: str, factory: Callable, needs_checkpoint: bool = False) -> None:
    FACTORIES[name] = factory
    if needs_checkpoint:
        NEEDS_CHECKPOINT.add(name)


ENTRY_POINT_GROUP = "xres.methods"
NAME_PATTERN = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]*")  # a run folder's name starts with it


def entry_points() -> dict:
    """Installed plugins: name -> importlib.metadata.EntryPoint of group ``xres.methods``."""
    return {ep.name: ep for ep in metadata.entry_points(group=ENTRY_POINT_GROUP)}


def method_names() -> list[str]:
    """Built-in methods, then the installed plugins."""
    return [*FACTORIES, *(n for n in entry_points() if n not in FACTORIES)]


def is_plugin_path(name: str) -> bool:
    """``module:attr`` (``--method mypkg.matchers:MyMatcher``)."""
    return ":" in name


def check_method_name(name: str) -> None:
    """XresError unless ``name`` is a built-in method, or a plugin (``module:attr`` or an
    entry point) that loads: import errors show before the dataset is read."""
    if name in FACTORIES:
        return
    if is_plugin_path(name) or name in entry_points():
        load_plugin(name)
        return
    raise XresError(
        f"unknown method {name!r}; expected one of {', '.join(method_names())}, "
        f"or module:Class (a plugin, see 'Method plugins' in the README)"
    )


def load_plugin(name: str) -> Callable:
    """The factory (usually a class) of a plugin: ``module:attr`` or an entry point name."""
    if is_plugin_path(name):
        module_name, _, attr = name.partition(":")
        try:
            module = importlib.import_module(module_name)
        except ImportError as exc:
            raise XresError(
                f"--method {name}: cannot import {module_name!r} ({exc}); is it "
                f"installed or on PYTHONPATH?"
            ) from None
        target = module
        for part in attr.split("."):
            target = getattr(target, part, None)
            if target is None:
                raise XresError(f"--method {name}: module {module_name!r} has no {attr!r}")
        return target
    point = entry_points().get(name)
    if point is None:
        raise XresError(f"unknown method {name!r}; expected one of {', '.join(method_names())}")
    try:
        return point.load()
    except (ImportError, AttributeError) as exc:
        raise XresError(
            f"method {name!r}: its entry point {point.value!r} (group "
            f"{ENTRY_POINT_GROUP}) does not load: {exc}"
        ) from None


def check_method(method, source: str):
    """The plugin's object if it follows :mod:`xres.methods.base`; else XresError."""
    name = getattr(method, "name", None)
    if not isinstance(name, str) or not NAME_PATTERN.fullmatch(name):
        raise XresError(
            f"method {source}: 'name' must be a short identifier (letters, digits, "
            f". _ -), got {name!r}"
        )
    for attr in ("describe", "match"):
        if not callable(getattr(method, attr, None)):
            raise XresError(
                f"method {source}: it has no {attr}() (see the plugin contract "
                f"in xres/methods/base.py)"
            )
    described = method.describe()
    if not isinstance(described, dict):
        raise XresError(
            f"method {source}: describe() must return a dict, got {type(described).__name__}"
        )
    import json

    try:
        json.dumps(described)
    except (TypeError, ValueError) as exc:
        raise XresError(f"method {source}: describe() must be JSON-serialisable ({exc})") from None
    return method


def build_method(
    name: str,
    checkpoint: str | Path | None = None,
    device: str = "cpu",
    config: str | Path | None = None,
    **kw,
):
    """A method object (see :mod:`xres.methods.base`) by name, entry point or module:Class.

    ``xrcnet`` needs a checkpoint (default: the shipped one); ``sift`` takes none. A plugin is
    called with ``device`` and, when given, ``checkpoint``, ``config`` and ``kw``.
    """
    if name in FACTORIES:
        return FACTORIES[name](checkpoint=checkpoint, device=device, config=config, **kw)
    factory = load_plugin(name)
    given = {"checkpoint": checkpoint, "config": config}
    args = {"device": device, **{k: v for k, v in given.items() if v is not None}, **kw}
    try:
        method = factory(**args)
    except TypeError as exc:
        if "devices" in kw and "devices" in str(exc):
            raise  # the sweep turns this into its --devices message
        raise XresError(
            f"method {name}: cannot be built with {', '.join(args)} ({exc}); "
            f"a plugin takes device= and, when given, checkpoint= and config= "
            f"(accept **kwargs to ignore them)"
        ) from None
    return check_method(method, name)
