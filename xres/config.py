"""Model settings as a frozen dataclass, and the known official configs by base name."""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from importlib import resources
from pathlib import Path

from xres.errors import XresError

KNOWN_CONFIGS = ("xrcnet.json", "dualrcnet.json")
# the backbones' strides: coarse features at 1/16 of the image, fine ones at 1/4
BACKBONE_STRIDES = {"im_fe_ratio": 16, "fine_coarse_ratio": 4}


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

    def validate(self, source: str = "config") -> ModelConfig:
        """Self, checked: XresError naming ``source`` and the value that cannot work."""

        def bad(what: str) -> XresError:
            return XresError(f"{source}: {what}")

        if not isinstance(self.backbone, str):
            raise bad(f"backbone must be a name, got {self.backbone!r}")
        for name, values in (
            ("kernel_sizes", self.nc_kernel_sizes),
            ("channels", self.nc_channels),
        ):
            if not values or not all(_is_int(v) and v >= 1 for v in values):
                raise bad(f"NCNet {name} must be a list of positive integers, got {list(values)!r}")
        if not all(k % 2 == 1 for k in self.nc_kernel_sizes):
            raise bad(f"NCNet kernel_sizes must be odd, got {list(self.nc_kernel_sizes)}")
        if len(self.nc_kernel_sizes) != len(self.nc_channels):
            raise bad(
                f"NCNet kernel_sizes {list(self.nc_kernel_sizes)} and channels "
                f"{list(self.nc_channels)} must have the same length"
            )
        if self.nc_learned and self.nc_channels[-1] != 1:
            raise bad(f"NCNet channels must end with 1, got {list(self.nc_channels)}")
        for name, expected in BACKBONE_STRIDES.items():
            value = getattr(self, name)
            if value != expected:
                raise bad(
                    f"{name} must be {expected} (the backbones give coarse features "
                    f"at 1/16 and fine ones at 1/4), got {value!r}"
                )
        return self

    def to_dict(self) -> dict:
        d = asdict(self)
        d.pop("extra")
        d["nc_kernel_sizes"] = list(self.nc_kernel_sizes)
        d["nc_channels"] = list(self.nc_channels)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> ModelConfig:
        return cls(
            backbone=d["backbone"],
            nc_learned=bool(d["nc_learned"]),
            nc_kernel_sizes=as_int_tuple(d["nc_kernel_sizes"], "nc_kernel_sizes"),
            nc_channels=as_int_tuple(d["nc_channels"], "nc_channels"),
            im_fe_ratio=as_int(d.get("im_fe_ratio", 16), "im_fe_ratio"),
            fine_coarse_ratio=as_int(d.get("fine_coarse_ratio", 4), "fine_coarse_ratio"),
        )


def _is_int(value) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def as_int(value, name: str) -> int:
    if _is_int(value) or (isinstance(value, float) and value.is_integer()):
        return int(value)
    raise ValueError(f"{name} must be an integer, got {value!r}")


def as_int_tuple(value, name: str) -> tuple[int, ...]:
    if _is_int(value):  # ``5`` for ``[5]``: an easy slip, refused rather than guessed
        raise ValueError(f"{name} must be a list of integers like [3, 3], got {value!r}")
    if not isinstance(value, (list, tuple)):
        raise ValueError(f"{name} must be a list of integers like [3, 3], got {value!r}")
    return tuple(as_int(v, name) for v in value)


def from_official_json(config: dict, source: str = "config") -> ModelConfig:
    """Settings from an official training config (``configs/xrcnet.json`` layout), checked
    (:meth:`ModelConfig.validate`); errors name ``source``.

    Defaults are the official loader's: NC learned unless ``NCNet.learned`` is false.
    """
    if not isinstance(config, dict):
        raise XresError(
            f"{source}: expected a JSON object like the official "
            f"configs/xrcnet.json, got a {type(config).__name__}"
        )
    nc = config.get("NCNet", {})
    if not isinstance(nc, dict):
        raise XresError(
            f"{source}: NCNet must be an object with kernel_sizes, channels and learned, got {nc!r}"
        )
    try:
        model = ModelConfig(
            backbone=config.get("backbone", "resnet101fpn_3_1024_4"),
            nc_learned=bool(nc.get("learned", True)),
            nc_kernel_sizes=as_int_tuple(nc.get("kernel_sizes", (3, 3)), "NCNet.kernel_sizes"),
            nc_channels=as_int_tuple(nc.get("channels", (16, 1)), "NCNet.channels"),
            im_fe_ratio=as_int(config.get("im_fe_ratio", 16), "im_fe_ratio"),
            fine_coarse_ratio=as_int(config.get("fine_coarse_ratio", 4), "fine_coarse_ratio"),
            extra={"training": config.get("training", {})},
        )
    except ValueError as exc:
        raise XresError(f"{source}: {exc}") from None
    return model.validate(source)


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
        raise XresError(
            f"checkpoint names config {name!r}, not a known one "
            f"({', '.join(KNOWN_CONFIGS)}); pass --config FILE"
        )
    return json.loads(resources.files("xres").joinpath("configs", base).read_text())


# the options of xres sweep that only an InLoc run records (they change nothing elsewhere)
INLOC_OPTIONS = ("inloc_lifting", "inloc_pnp", "inloc_rank", "dsift")


@dataclass(frozen=True)
class SweepSettings:
    """What a sweep runs: the user's options (resolved: absolute paths, the checkpoint
    found) and what follows from them (resolutions, devices). The run's manifest, and with
    it the store's identity, is computed from these (:func:`xres.eval.runner.prepare`), so
    identical settings give identical identity values and a run resumes.

    Attributes:
        dataset .. protocol: the ``xres sweep`` options of the same names.
        devices: the ``--devices`` spec (None: ``--device``).
        preset: what ``--preset`` set and what was given beside it (None: no preset).
        resolutions: the sorted resolutions to sweep (multiples of 16).
        compute_device: the device the method is built on (the first of a split).
        used_devices: the devices this process matches on, comma-separated (peak memory).
        device_kind: what the run records as its device (an identity key: ``cpu``,
            ``cuda``, ``cpu+cuda``), not its spelling.
        rank_devices: this process's devices of a model split (``--devices``), or ().
        save_matches: write each pair's matches as npz.
        scan_cache_gb: InLoc DensePV's scan cache (changes no number).
        memory_budget_gb: xrcnet's coarse-stage memory budget (None: 40% of free memory;
            changes no number, so not part of the identity).
    """

    dataset: str = "synthetic"
    root: Path | None = None
    sequences: tuple[str, ...] = ()
    image_list: Path | None = None
    synth_sequences: int = 6
    seed: int = 0
    synth_size: int = 640
    shortlist: Path | None = None
    gt: Path | None = None
    method: str = "xrcnet"
    checkpoint: Path | None = None
    config: Path | None = None
    top: int = 2000
    device: str = "auto"
    inloc_lifting: str = "official"
    inloc_pnp: str = "official"
    inloc_rank: str = "densepv"
    dsift: str = "auto"
    protocol: str = "xres"
    devices: str | None = None
    preset: dict | None = field(default=None, hash=False)
    resolutions: tuple[int, ...] = ()
    compute_device: str = "cpu"
    used_devices: str = "cpu"
    device_kind: str = "cpu"
    rank_devices: tuple[str, ...] = ()
    save_matches: bool = False
    scan_cache_gb: float = 4.0
    memory_budget_gb: float | None = None

    # the options a run stores (its manifest's ``options``), in the order xres sweep has them
    OPTION_KEYS = (
        "dataset",
        "root",
        "sequences",
        "image_list",
        "synth_sequences",
        "seed",
        "synth_size",
        "shortlist",
        "gt",
        "method",
        "checkpoint",
        "config",
        "top",
        "device",
        *INLOC_OPTIONS,
        "protocol",
    )

    @property
    def inloc(self) -> bool:
        return self.dataset == "inloc"

    def params(self) -> dict:
        """The options as a dict (paths as ``Path``): what datasets and pipelines read."""
        out = {k: getattr(self, k) for k in self.OPTION_KEYS}
        out["sequences"] = list(self.sequences)
        out["devices"] = self.devices
        if self.preset is not None:
            out["preset"] = self.preset
        return out

    def options(self) -> dict:
        """The manifest's ``options`` (JSON: paths as text; InLoc's own options only in an
        InLoc run; ``devices`` only when given)."""
        return {
            k: (str(v) if isinstance(v, Path) else v)
            for k, v in self.params().items()
            if (k != "devices" or v is not None) and (k not in INLOC_OPTIONS or self.inloc)
        }
