"""Loading checkpoints: the official files as they are, and xres's own format.

Official (``torch.save`` of a dict with ``state_dict`` and ``args``):
- ``args`` is an ``argparse.Namespace``. Newer files (XRCNet) name a config by base name in
  ``args.config`` (``configs/xrcnet.json``), resolved to xres's built-in copy; older files
  (DualRC-Net) carry ``args.backbone``, ``args.ncons_channels``, ``args.ncons_kernel_sizes``
  and always have learned consensus.
- ``state_dict`` keys with or without the ``module.`` prefix of ``DataParallel``.

xres (``save_xres_checkpoint``): ``{"xres_format": 1, "config": {...}, "state_dict": {...},
"meta": {...}}``; tensors may be stored in fp16 and are loaded as fp32.

Loading never executes pickled code: ``torch.load(weights_only=True)`` with exactly
``argparse.Namespace`` allow-listed. The key check is strict: missing or unexpected weights are
an error that names them (BatchNorm's ``num_batches_tracked`` counters are optional).
"""

from __future__ import annotations

import argparse
import hashlib
import zipfile
from dataclasses import dataclass
from pathlib import Path

import torch

from xres.config import (
    ModelConfig,
    as_int,
    as_int_tuple,
    from_official_json,
    known_config,
    read_config_file,
)
from xres.errors import XresError
from xres.model.backbone import BACKBONES
from xres.model.xrcnet import XRCNet
from xres.safeload import torch_load

XRES_FORMAT = 1


@dataclass
class LoadedCheckpoint:
    model: XRCNet
    config: ModelConfig
    source_format: str  # "official (args.config)", "official (args.backbone)", "xres", ...
    sha256: str
    path: Path
    meta: dict

    @property
    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.model.parameters())


def file_sha256(path: str | Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def read_checkpoint_file(path: str | Path) -> dict:
    """``torch.load`` a checkpoint safely (weights only, ``argparse.Namespace`` allowed)."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"checkpoint not found: {path}")
    if path.is_dir():
        raise XresError(f"expected a checkpoint file, got a folder: {path}")
    if not _looks_like_torch_file(path):
        raise XresError(
            f"{path} is not a PyTorch checkpoint (neither a torch zip archive nor a "
            f"pickle); expected an official .pth/.pth.tar or an xres checkpoint"
        )
    obj = torch_load(path, "a PyTorch checkpoint", allowed=(argparse.Namespace,))
    if not isinstance(obj, dict):
        raise XresError(
            f"{path} is not a checkpoint: it holds a {type(obj).__name__}, "
            f"expected a dict with 'state_dict'"
        )
    return obj


def _looks_like_torch_file(path: Path) -> bool:
    """torch.save writes a zip archive (new) or a pickle starting with byte 0x80 (legacy)."""
    if zipfile.is_zipfile(path):
        return True
    with open(path, "rb") as f:
        return f.read(1) == b"\x80"


def load_checkpoint(path: str | Path, config_file: str | Path | None = None) -> LoadedCheckpoint:
    """Build the model a checkpoint describes and load its weights (eval mode, fp32, CPU).

    Args:
        path: official ``.pth``/``.pth.tar`` or an xres checkpoint.
        config_file: an official-layout JSON config that overrides what the file names.
    """
    path = Path(path)
    obj = read_checkpoint_file(path)
    meta: dict = {}
    if obj.get("xres_format") is not None:
        config = _xres_config(obj.get("config"), path)
        source = "xres"
        meta = dict(obj.get("meta") or {})
    elif "state_dict" in obj:
        config, source = _official_config(obj.get("args"), path)
    elif obj and all(isinstance(v, torch.Tensor) for v in obj.values()):
        config, source = ModelConfig(), "bare state_dict (config assumed xrcnet.json)"
        obj = {"state_dict": obj}
    else:
        raise XresError(
            f"{path} is not a checkpoint: no 'state_dict' among its keys "
            f"({', '.join(map(str, list(obj)[:6]))})"
        )
    if config_file is not None:
        config = from_official_json(read_config_file(config_file), source=str(config_file))
        source += f", config overridden by {Path(config_file).name}"
    if config.backbone not in BACKBONES:
        raise XresError(
            f"{path}: unknown backbone {config.backbone!r}, not in {{{', '.join(BACKBONES)}}}"
        )
    if not isinstance(obj["state_dict"], dict):
        raise XresError(
            f"{path}: 'state_dict' is a {type(obj['state_dict']).__name__}, "
            f"expected a dict of weight name -> tensor"
        )
    try:
        model = XRCNet(config)
    except (ValueError, TypeError, RuntimeError) as exc:
        raise XresError(f"{path}: its config cannot build a model ({exc})") from None
    load_state_dict_strict(model, obj["state_dict"], path)
    model.eval()
    return LoadedCheckpoint(model, config, source, file_sha256(path), path, meta)


def _xres_config(raw, path: Path) -> ModelConfig:
    """The config stored in an xres-format checkpoint, checked."""
    if not isinstance(raw, dict):
        raise XresError(
            f"{path}: xres checkpoint whose 'config' is "
            f"{'missing' if raw is None else 'a ' + type(raw).__name__}; expected "
            f"the dict 'xres train' writes (backbone, nc_learned, ...)"
        )
    missing = [
        k for k in ("backbone", "nc_learned", "nc_kernel_sizes", "nc_channels") if k not in raw
    ]
    if missing:
        raise XresError(f"{path}: xres checkpoint config lacks {', '.join(missing)}")
    try:
        return ModelConfig.from_dict(raw).validate(str(path))
    except (TypeError, ValueError) as exc:
        raise XresError(f"{path}: xres checkpoint config is invalid ({exc})") from None


def _official_config(args, path: Path) -> tuple[ModelConfig, str]:
    if args is None:
        return ModelConfig(), "state_dict without args (config assumed xrcnet.json)"
    if getattr(args, "config", None):
        return from_official_json(
            known_config(args.config), source=str(path)
        ), f"official (args.config={Path(args.config).name})"
    if getattr(args, "backbone", None):
        try:
            config = ModelConfig(
                backbone=args.backbone,
                nc_learned=True,
                nc_kernel_sizes=as_int_tuple(
                    getattr(args, "ncons_kernel_sizes", (3, 3)), "args.ncons_kernel_sizes"
                ),
                nc_channels=as_int_tuple(
                    getattr(args, "ncons_channels", (16, 1)), "args.ncons_channels"
                ),
                fine_coarse_ratio=as_int(
                    getattr(args, "fine_coarse_ratio", 4), "args.fine_coarse_ratio"
                ),
            ).validate(str(path))
        except (TypeError, ValueError) as exc:
            raise XresError(
                f"{path}: its args do not describe a model ({exc}); pass --config FILE"
            ) from None
        return config, "official (args.backbone, DualRC-Net layout)"
    raise XresError(f"{path}: args has neither 'config' nor 'backbone'; pass --config FILE")


def load_state_dict_strict(model: torch.nn.Module, state_dict: dict, path: Path) -> None:
    """Copy weights by name; any missing or unexpected weight is an error naming it, and so
    is a weight that is not finite (NaN or infinite)."""
    odd = [k for k in state_dict if not isinstance(k, str)]
    if odd:
        raise XresError(
            f"{path}: state_dict has non-text key(s) ({_names(list(map(repr, odd)))}); "
            f"expected weight names like 'module.FeatureExtraction...'"
        )
    state = {k.removeprefix("module."): v for k, v in state_dict.items()}
    expected = model.state_dict()
    optional = {k for k in expected if k.endswith("num_batches_tracked")}
    missing = [k for k in expected if k not in state and k not in optional]
    unexpected = [k for k in state if k not in expected]
    if missing or unexpected:
        parts = []
        if missing:
            parts.append(f"missing {len(missing)} weights ({_names(missing)})")
        if unexpected:
            parts.append(f"unexpected {len(unexpected)} weights ({_names(unexpected)})")
        raise XresError(
            f"{path} does not fit the {model.config.backbone} model "
            f"(consensus {'learned' if model.config.nc_learned else 'identity'}): "
            + "; ".join(parts)
        )
    for name, target in expected.items():
        if name not in state:
            continue
        value = state[name]
        if not isinstance(value, torch.Tensor) or value.shape != target.shape:
            shape = tuple(value.shape) if isinstance(value, torch.Tensor) else type(value).__name__
            raise XresError(
                f"{path}: weight {name} has shape {shape}, expected {tuple(target.shape)}"
            )
        if value.is_floating_point() and not bool(torch.isfinite(value).all()):
            raise XresError(
                f"{path}: weight {name} holds NaN or infinite values; the "
                f"checkpoint is damaged (retrain, or use an earlier checkpoint)"
            )
        with torch.no_grad():
            target.copy_(value.to(target.dtype))


def _names(keys: list[str], limit: int = 4) -> str:
    shown = ", ".join(keys[:limit])
    return shown + (f", ... {len(keys) - limit} more" if len(keys) > limit else "")


def save_xres_checkpoint(
    path: str | Path, model: XRCNet, meta: dict | None = None, half: bool = False
) -> None:
    """Write xres's own format: the weights and the config that built them."""
    state = {
        k: (v.half() if half and v.is_floating_point() else v).clone()
        for k, v in model.state_dict().items()
    }
    torch.save(
        {
            "xres_format": XRES_FORMAT,
            "config": model.config.to_dict(),
            "state_dict": state,
            "meta": meta or {},
        },
        path,
    )
