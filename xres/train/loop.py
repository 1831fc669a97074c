"""The training loop: settings, optimiser and schedule, per-epoch checkpoints, resume.

Run folder ``OUT``:

- ``train.json``: the settings and the command line (read back by ``--resume``);
- ``epoch_NNN.pt``: xres checkpoints (fp32) after each epoch, ``meta`` holds the losses;
- ``best.pt``: the best epoch so far: with ``val_resolutions`` (synthetic data) the highest
  validation area (overall, mean over those resolutions), else the lowest validation loss;
- ``state.pt``: model, optimiser and schedule after the last finished epoch (for resume);
- ``log.txt``: one plain-text line per epoch (train and validation loss, lr, seconds, and the
  per-split validation areas when measured); the train loss includes the optional contrast
  terms (``fine_contrast``, ``coarse_contrast``), the validation loss is the official term
  alone, so that runs with and without them compare;
- ``val_mma.jsonl``: with ``val_resolutions``, one JSON line per epoch: MMA@3 and area per
  split (``i``, ``v``, ``overall``) at each resolution (:mod:`xres.train.validate`).

Determinism: ``torch.manual_seed(seed)`` before the model is built, deterministic algorithms,
and every batch drawn from ``numpy.random.default_rng([seed, epoch, iteration])`` (validation
pairs from ``[seed, 10**6, i]``, the same every epoch), so a run, and a resumed run, is
reproducible on the same machine and thread count.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path

import numpy as np
import torch

from xres.config import ModelConfig
from xres.errors import XresError
from xres.model.backbone import BACKBONES
from xres.model.checkpoint import save_xres_checkpoint
from xres.model.xrcnet import XRCNet
from xres.safeload import torch_load
from xres.train import data as tdata
from xres.train.loss import CONTRAST_TEMPERATURE, OFFICIAL, LossTerms, strong_loss

OPTIMISERS = ("sgd", "adam")
VAL_SEED = 10**6


@dataclass(frozen=True)
class TrainConfig:
    """Training settings (defaults: the official XRCNet config, except the CPU-sized ones)."""

    backbone: str = "resnet18fpn_3_256_4"
    image_size: int = 400
    num_key: int = 128
    batch_size: int = 4
    optimizer: str = "sgd"
    lr: float = 0.01
    coarse_head_lr: float | None = None  # lr of the coarse head (default: lr); see below
    coarse_head_epochs: int = 0  # first epochs that train the coarse head alone
    momentum: float = 0.9
    milestones: tuple[int, ...] = (5, 10, 15)
    gamma: float = 0.5
    epochs: int = 40
    iterations: int = 100  # batches per epoch (synthetic; a pairs file: all its pairs)
    val_pairs: int = 32
    val_resolutions: tuple[int, ...] = ()  # per-split validation MMA at these (synthetic)
    train_backbone: bool = False
    seed: int = 1
    dataset: str = "synthetic"
    pairs: str | None = None
    images: str | None = None
    val_pairs_file: str | None = None
    backbone_weights: str | None = None
    init_checkpoint: str | None = None  # start from these weights (an xres or official file)
    heads_only: bool = False  # train only the two 3x3 heads (fine and coarse), all else frozen
    fine_only: bool = False  # train only what the fine features alone read (FINE_PATH)
    fine_contrast: float = 0.0  # weight of the fine contrast term (loss.contrast_loss); 0: off
    contrast_temperature: float = CONTRAST_TEMPERATURE  # of that term's softmax
    coarse_contrast: float = 0.0  # weight of the coarse contrast term (loss.coarse_contrast_loss)
    freeze_batchnorm: bool = False  # BatchNorm layers keep their statistics while others train
    illumination_share: float = tdata.ILLUMINATION_SHARE  # synthetic pairs of identity geometry
    views: str = "crop"  # synthetic viewpoint pairs: "crop" (synthetic_pair) or "sequence"
    extra: dict = field(default_factory=dict, compare=False)

    def validate(self) -> TrainConfig:
        if self.backbone not in BACKBONES:
            raise XresError(
                f"unknown backbone {self.backbone!r}: not in {{{', '.join(BACKBONES)}}}"
            )
        tdata.check_size(self.image_size)
        if self.optimizer not in OPTIMISERS:
            raise XresError(f"unknown optimiser {self.optimizer!r}: not in {{sgd, adam}}")
        if self.coarse_head_epochs < 0:
            raise XresError(f"coarse-head-epochs must be 0 or more, got {self.coarse_head_epochs}")
        for name in ("num_key", "batch_size", "epochs", "iterations", "val_pairs"):
            if getattr(self, name) < 1:
                raise XresError(
                    f"{name.replace('_', '-')} must be at least 1, got {getattr(self, name)}"
                )
        if not self.lr > 0:
            raise XresError(f"lr must be positive, got {self.lr}")
        if self.coarse_head_lr is not None and not self.coarse_head_lr > 0:
            raise XresError(f"coarse-head-lr must be positive, got {self.coarse_head_lr}")
        for name in ("fine_contrast", "coarse_contrast"):
            if not getattr(self, name) >= 0:
                raise XresError(
                    f"{name.replace('_', '-')} must be 0 or more, got {getattr(self, name)}"
                )
        if not self.contrast_temperature > 0:
            raise XresError(
                f"contrast-temperature must be positive, got {self.contrast_temperature}"
            )
        if self.heads_only and self.fine_only:
            raise XresError("--heads-only and --fine-only exclude each other: pick one")
        if not 0 <= self.illumination_share <= 1:
            raise XresError(
                f"illumination-share must be between 0 and 1, got {self.illumination_share}"
            )
        if self.views not in tdata.VIEWS:
            raise XresError(f"unknown views {self.views!r}: not in {{{', '.join(tdata.VIEWS)}}}")
        if self.dataset not in ("synthetic", "megadepth"):
            raise XresError(f"unknown dataset {self.dataset!r}: not in {{synthetic, megadepth}}")
        if self.dataset == "megadepth" and not (self.pairs and self.images):
            raise XresError("a pairs file needs both --pairs FILE and --images DIR")
        if any(r < 64 or r % 16 for r in self.val_resolutions):
            raise XresError(
                f"val-resolutions must be multiples of 16 of at least 64 px, got "
                f"{','.join(map(str, self.val_resolutions))}"
            )
        return self

    def to_dict(self) -> dict:
        d = asdict(self)
        d.pop("extra")
        d["milestones"] = list(self.milestones)
        d["val_resolutions"] = list(self.val_resolutions)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> TrainConfig:
        known = {f.name for f in fields(cls)} - {"extra"}
        unknown = sorted(set(d) - known)
        if unknown:
            raise XresError(
                f"unknown training setting(s) {', '.join(unknown)}; known: "
                f"{', '.join(sorted(known))}"
            )
        d = dict(d)
        for name, example in (
            ("milestones", "epoch numbers like [5, 10, 15]"),
            ("val_resolutions", "resolutions like [320, 640]"),
        ):
            if name not in d:
                continue
            values = d[name]
            if not isinstance(values, (list, tuple)) or not all(_is_type(m, int) for m in values):
                raise XresError(
                    f"training setting {name} must be a list of {example}, got {values!r}"
                )
            d[name] = tuple(int(m) for m in values)
        lists = ("milestones", "val_resolutions")
        for f in fields(cls):
            if f.name in d and f.name not in lists and not _is_type(d[f.name], f.type):
                raise XresError(
                    f"training setting {f.name} must be {_TYPE_WORDS[f.type]}, got {d[f.name]!r}"
                )
        return cls(**d)


_TYPE_WORDS = {
    "int": "an integer",
    "float": "a number",
    "bool": "true or false",
    "str": "a text",
    "str | None": "a text or null",
    "float | None": "a number or null",
}


def _is_type(value, kind) -> bool:
    """Whether a JSON value fits a field annotation (``int``, ``float``, ``str | None``, ...)."""
    kind = kind if isinstance(kind, str) else getattr(kind, "__name__", str(kind))
    if kind in ("int", int):
        return isinstance(value, int) and not isinstance(value, bool)
    if kind == "float":
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    if kind == "bool":
        return isinstance(value, bool)
    if kind == "str":
        return isinstance(value, str)
    if kind == "str | None":
        return value is None or isinstance(value, str)
    if kind == "float | None":
        return value is None or _is_type(value, "float")
    return True


def config_from_file(path: str | Path) -> dict:
    """Settings from a JSON file: xres's flat keys, or the official layout
    (``image_size``, ``numKey``, ``backbone``, ``training.*``, ``optimizer.*``)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"config file not found: {path}")
    try:
        raw = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise XresError(f"config {path} is not valid JSON: {exc}") from None
    if not isinstance(raw, dict):
        raise XresError(f"config {path} must hold a JSON object")
    if not any(k in raw for k in ("training", "optimizer", "numKey", "NCNet")):
        TrainConfig.from_dict(raw)  # names unknown keys
        return raw
    for section in ("training", "optimizer", "NCNet"):
        if section in raw and not isinstance(raw[section], dict):
            raise XresError(f"config {path}: {section} must be a JSON object, got {raw[section]!r}")
    out: dict = {}
    for src, dst in (("backbone", "backbone"), ("image_size", "image_size"), ("numKey", "num_key")):
        if src in raw:
            out[dst] = raw[src]
    training = raw.get("training", {})
    for src, dst in (
        ("num_epochs", "epochs"),
        ("batch_size", "batch_size"),
        ("iterations", "iterations"),
    ):
        if src in training:
            out[dst] = training[src]
    opt = raw.get("optimizer", {})
    if "type" in opt:
        out["optimizer"] = str(opt["type"]).lower()
    for src, dst in (("lr", "lr"), ("momentum", "momentum"), ("gamma", "gamma")):
        if src in opt:
            out[dst] = opt[src]
    if opt.get("use_scheduler", True) is False:
        out["milestones"] = []
    elif "scheduler_milestone" in opt:
        out["milestones"] = opt["scheduler_milestone"]
    if raw.get("NCNet", {}).get("learned", False):
        raise XresError(
            f"{path}: learned neighbourhood consensus (NCNet.learned) is not "
            f"trained by xres; set it to false (the XRCNet setting)"
        )
    if raw.get("gauss_size", 3) != 3:
        raise XresError(f"{path}: gauss_size {raw['gauss_size']!r} not supported (only 3)")
    try:
        TrainConfig.from_dict(out)  # wrong value types, named by the xres key
    except XresError as exc:
        raise XresError(f"config {path}: {exc}") from None
    return out


# -- backbone weights --------------------------------------------------------------------
def map_torchvision_resnet(state: dict) -> dict:
    """torchvision ResNet keys -> ``FeatureExtraction.extractor_list`` keys (layer4 and fc
    dropped). ``conv1``/``bn1`` -> ``0.0``/``0.1``, ``layer1`` -> ``0.4``, ``layer2`` ->
    ``1.0``, ``layer3`` -> ``2.0``."""
    prefixes = {
        "conv1.": "0.0.",
        "bn1.": "0.1.",
        "layer1.": "0.4.",
        "layer2.": "1.0.",
        "layer3.": "2.0.",
    }
    out = {}
    for key, value in state.items():
        key = key.removeprefix("module.")
        for src, dst in prefixes.items():
            if key.startswith(src):
                out["FeatureExtraction.extractor_list." + dst + key[len(src) :]] = value
                break
    return out


def load_backbone_weights(model: XRCNet, path: str | Path) -> int:
    """Load an ImageNet ResNet state dict (torchvision layout) into the backbone.

    Returns the number of tensors loaded. Every backbone weight must be present with the
    right shape (``num_batches_tracked`` optional).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"backbone weights not found: {path}")
    obj = torch_load(path, "a readable PyTorch state dict of tensors")
    if isinstance(obj, dict) and isinstance(obj.get("state_dict"), dict):
        obj = obj["state_dict"]
    if not isinstance(obj, dict) or not all(isinstance(v, torch.Tensor) for v in obj.values()):
        raise XresError(
            f"{path} does not hold a state dict of tensors (torchvision ResNet "
            f"layout: conv1.weight, bn1.*, layer1.0.conv1.weight, ...)"
        )
    mapped = map_torchvision_resnet(obj)
    expected = {
        k: v
        for k, v in model.state_dict().items()
        if k.startswith("FeatureExtraction.extractor_list.")
    }
    missing = [k for k in expected if k not in mapped and not k.endswith("num_batches_tracked")]
    if missing:
        raise XresError(
            f"{path} does not fit the {model.config.backbone} backbone: missing "
            f"{len(missing)} weights (e.g. {_torchvision_name(missing[0])})"
        )
    for key, value in mapped.items():
        if key not in expected:
            raise XresError(
                f"{path}: {_torchvision_name(key)} has no place in the "
                f"{model.config.backbone} backbone"
            )
        if tuple(value.shape) != tuple(expected[key].shape):
            raise XresError(
                f"{path}: {_torchvision_name(key)} has shape {tuple(value.shape)}, "
                f"the {model.config.backbone} backbone expects "
                f"{tuple(expected[key].shape)}"
            )
    with torch.no_grad():
        state = model.state_dict()
        for key, value in mapped.items():
            state[key].copy_(value.to(state[key].dtype))
    return len(mapped)


def _torchvision_name(key: str) -> str:
    rest = key[len("FeatureExtraction.extractor_list.") :]
    for src, dst in {
        "0.0.": "conv1.",
        "0.1.": "bn1.",
        "0.4.": "layer1.",
        "1.0.": "layer2.",
        "2.0.": "layer3.",
    }.items():
        if rest.startswith(src):
            return dst + rest[len(src) :]
    return key


# -- the loop ----------------------------------------------------------------------------
def set_determinism(seed: int) -> None:
    torch.manual_seed(seed)
    torch.use_deterministic_algorithms(True, warn_only=True)


def backbone_parameters(model: XRCNet) -> list[torch.nn.Parameter]:
    return list(model.FeatureExtraction.extractor_list.parameters())


HEADS = ("FeatureExtraction.coarse_layer_block.", "FeatureExtraction.fine_layer_block.")
# the layers that only the fine (1/4) features read: the laterals of layer2 and layer1 and the
# fine head (the lateral of layer3 also feeds the coarse head)
FINE_PATH = (
    "FeatureExtraction.inner_block_list.1.",
    "FeatureExtraction.inner_block_list.2.",
    "FeatureExtraction.fine_layer_block.",
)


def build_model(cfg: TrainConfig) -> XRCNet:
    model = XRCNet(ModelConfig(backbone=cfg.backbone, nc_learned=False))
    if cfg.backbone_weights:
        load_backbone_weights(model, cfg.backbone_weights)
    if cfg.init_checkpoint:
        load_init_checkpoint(model, cfg.init_checkpoint)
    for name, p in model.named_parameters():
        p.requires_grad_(_trains(name, cfg))
    return model


def _trains(name: str, cfg: TrainConfig) -> bool:
    if cfg.heads_only:
        return name.startswith(HEADS)
    if cfg.fine_only:
        return name.startswith(FINE_PATH)
    return cfg.train_backbone or not _in_backbone(name)


def load_init_checkpoint(model: XRCNet, path: str | Path) -> None:
    """Start from the weights of a checkpoint of the same architecture (learned consensus
    off)."""
    from xres.model.checkpoint import load_checkpoint

    loaded = load_checkpoint(path)
    if loaded.model.NeighConsensus is not None or loaded.config.backbone != model.config.backbone:
        raise XresError(
            f"--init-checkpoint {path} is a {loaded.config.backbone} "
            f"{'with' if loaded.model.NeighConsensus is not None else 'without'} learned "
            f"consensus; training needs a {model.config.backbone} without"
        )
    model.load_state_dict(loaded.model.state_dict())


def set_train_mode(model: XRCNet, cfg: TrainConfig, epoch: int | None = None) -> None:
    """Trainable parts in train mode; a frozen backbone keeps its BatchNorm statistics (the
    official ``FeatureExtraction.eval()``). During the first ``coarse_head_epochs`` epochs
    only the coarse head trains (everything else frozen, BatchNorm statistics kept)."""
    if epoch is not None and epoch <= cfg.coarse_head_epochs:
        model.eval()
        for name, p in model.named_parameters():
            p.requires_grad_(name.startswith(COARSE_HEAD))
        return
    if epoch is not None:
        for name, p in model.named_parameters():
            p.requires_grad_(_trains(name, cfg))
    if cfg.heads_only or cfg.fine_only:  # nothing with BatchNorm trains: keep its statistics
        model.eval()
        return
    model.train()
    if not cfg.train_backbone:
        model.FeatureExtraction.extractor_list.eval()
    if cfg.freeze_batchnorm:  # a random start's statistics are the identity: keep them
        for module in model.modules():
            if isinstance(module, torch.nn.BatchNorm2d):
                module.eval()


def _in_backbone(name: str) -> bool:
    return name.startswith("FeatureExtraction.extractor_list.")


COARSE_HEAD = "FeatureExtraction.coarse_layer_block."


def parameter_groups(model: XRCNet, cfg: TrainConfig) -> list[dict]:
    """The trainable parameters, the coarse head (the last convolution of the 1/16 features,
    which nothing else reads) in its own group when ``coarse_head_lr`` is set: the coarse
    stage limits the viewpoint pairs, and this layer alone can learn it fast without
    disturbing the fine features (docs/training.md)."""
    named = [(n, p) for n, p in model.named_parameters() if p.requires_grad]
    if cfg.coarse_head_lr is None:
        return [{"params": [p for _, p in named], "lr": cfg.lr}]
    head = [p for n, p in named if n.startswith(COARSE_HEAD)]
    rest = [p for n, p in named if not n.startswith(COARSE_HEAD)]
    return [{"params": head, "lr": cfg.coarse_head_lr}, {"params": rest, "lr": cfg.lr}]


def build_optimiser(
    model: XRCNet, cfg: TrainConfig
) -> tuple[torch.optim.Optimizer, torch.optim.lr_scheduler.MultiStepLR]:
    params = parameter_groups(model, cfg)
    if cfg.optimizer == "adam":
        opt = torch.optim.Adam(params, lr=cfg.lr)
    else:
        opt = torch.optim.SGD(params, lr=cfg.lr, momentum=cfg.momentum)
    sched = torch.optim.lr_scheduler.MultiStepLR(
        opt, milestones=list(cfg.milestones), gamma=cfg.gamma
    )
    return opt, sched


class Sources:
    """Where training and validation pairs come from."""

    def __init__(self, cfg: TrainConfig):
        if cfg.dataset == "synthetic":
            train_photos, val_photos = tdata.photo_split()
            share = cfg.illumination_share
            size, key, views = cfg.image_size, cfg.num_key, cfg.views
            self.train = tdata.SyntheticPairs(train_photos, size, key, share, views)
            # the validation loss's pairs stay the crop views: comparable between runs
            self.val = tdata.SyntheticPairs(val_photos, size, key, share)
            self.iterations = cfg.iterations
            self.val_count = cfg.val_pairs
            self.describe = (
                f"synthetic pairs from {', '.join(train_photos)} (validation: "
                f"{', '.join(val_photos)})"
            )
            return
        lines = tdata.read_pairs_file(cfg.pairs)
        if cfg.val_pairs_file:
            val_lines = tdata.read_pairs_file(cfg.val_pairs_file)
        else:  # hold out the last tenth (at least one pair) when no validation file is given
            n_val = max(1, len(lines) // 10) if len(lines) > 1 else 0
            val_lines = lines[len(lines) - n_val :] if n_val else lines
            lines = lines[: len(lines) - n_val] if n_val else lines
        self.train = tdata.MegaDepthPairs(cfg.pairs, cfg.images, cfg.image_size, cfg.num_key, lines)
        self.val = tdata.MegaDepthPairs(
            cfg.val_pairs_file or cfg.pairs, cfg.images, cfg.image_size, cfg.num_key, val_lines
        )
        self.iterations = max(1, math.ceil(len(self.train) / cfg.batch_size))
        self.val_count = len(self.val)
        self.describe = f"{len(self.train)} training / {len(self.val)} validation pairs"

    def train_batch(self, cfg: TrainConfig, epoch: int, iteration: int) -> list[tdata.TrainPair]:
        rng = np.random.default_rng([cfg.seed, epoch, iteration])
        if isinstance(self.train, tdata.MegaDepthPairs):  # each pair once per epoch
            order = np.random.default_rng([cfg.seed, epoch]).permutation(len(self.train))
            idx = order[iteration * cfg.batch_size : (iteration + 1) * cfg.batch_size]
            return [self.train.get(int(i), rng) for i in idx]
        return [self.train.sample(rng) for _ in range(cfg.batch_size)]

    def val_pair(self, cfg: TrainConfig, i: int) -> tdata.TrainPair:
        rng = np.random.default_rng([cfg.seed, VAL_SEED, i])
        if isinstance(self.val, tdata.MegaDepthPairs):
            return self.val.get(i, rng)
        return self.val.sample(rng)


def batch_loss(
    model: XRCNet,
    pairs: list[tdata.TrainPair],
    device: torch.device,
    terms: LossTerms = OFFICIAL,
) -> torch.Tensor:
    image_A = tdata.to_batch([p.image_A for p in pairs], device)
    image_B = tdata.to_batch([p.image_B for p in pairs], device)
    corr, fine_A, fine_B = model(image_A, image_B)

    def t(a):
        return torch.as_tensor(a, dtype=torch.float32, device=device)

    corrs = [(t(p.queries_A), t(p.targets_B), t(p.queries_B), t(p.targets_A)) for p in pairs]
    cfg = model.config
    ratio, stride = cfg.fine_coarse_ratio, cfg.fine_stride
    return strong_loss(corr, fine_A, fine_B, corrs, ratio, stride, terms)


@torch.no_grad()
def validation_loss(
    model: XRCNet, sources: Sources, cfg: TrainConfig, device: torch.device
) -> float:
    model.eval()
    total, n = 0.0, 0
    for start in range(0, sources.val_count, cfg.batch_size):
        pairs = [
            sources.val_pair(cfg, i)
            for i in range(start, min(start + cfg.batch_size, sources.val_count))
        ]
        total += float(batch_loss(model, pairs, device)) * len(pairs)
        n += len(pairs)
    return total / max(n, 1)


@dataclass
class RunState:
    epoch: int = 0  # epochs finished
    best: float = math.inf  # the lowest validation loss, or minus the highest area
    history: list = field(default_factory=list)


def validation_score(record: dict) -> float:
    """What ``best.pt`` minimises: minus the mean overall validation area when measured
    (what the evaluation reports), else the validation loss."""
    mma = record.get("val_mma")
    if mma:
        return -sum(r["area"]["overall"] for r in mma.values()) / len(mma)
    return record["val_loss"]


def write_run_config(out: Path, cfg: TrainConfig, command: str) -> None:
    (out / "train.json").write_text(
        json.dumps({"config": cfg.to_dict(), "command": command}, indent=1)
    )


def read_run_config(out: Path) -> tuple[TrainConfig, str]:
    path = out / "train.json"
    if not path.is_file():
        raise FileNotFoundError(
            f"{out} is not an xres training run (no train.json); "
            f"--resume takes the --out folder of an earlier 'xres train'"
        )
    try:
        raw = json.loads(path.read_text())
        return TrainConfig.from_dict(raw["config"]), raw.get("command", "")
    except (KeyError, TypeError, json.JSONDecodeError) as exc:
        raise XresError(f"{path} is damaged ({exc}); start a new run with --out") from None


def _load_state(path: Path, model, opt, sched, device) -> RunState:
    """The model, optimiser and schedule of ``state.pt`` (read without running anything);
    a truncated or foreign file is one XresError."""
    if not path.is_file():
        raise FileNotFoundError(
            f"{path} not found: the run has no finished epoch to resume; start a new run with --out"
        )
    saved = torch_load(path, "a training state written by 'xres train'", map_location=device)
    try:
        model.load_state_dict(saved["model"])
        opt.load_state_dict(saved["optimizer"])
        sched.load_state_dict(saved["scheduler"])
        return RunState(int(saved["epoch"]), float(saved["best"]), list(saved["history"]))
    except (KeyError, TypeError, ValueError, RuntimeError, AttributeError, IndexError) as exc:
        first = (str(exc).strip().splitlines() or [type(exc).__name__])[0][:200]
        raise XresError(
            f"{path} is not a training state written by 'xres train' ({first}); "
            f"start a new run with --out"
        ) from None


def train(
    cfg: TrainConfig,
    out: str | Path,
    *,
    resume: bool = False,
    command: str = "",
    device: torch.device | str = "cpu",
    progress=None,
    log=None,
    epochs: int | None = None,
) -> RunState:
    """Train (or continue training) into ``out``; returns the run's state.

    Args:
        progress: optional ``progress(total, description)`` context manager factory
            (:func:`xres.console.progress`).
        log: optional callable for one line per epoch (besides ``log.txt``).
        epochs: stop after this epoch number (default ``cfg.epochs``).
    """
    cfg = cfg.validate()
    device = torch.device(device)
    out = Path(out)
    set_determinism(cfg.seed)
    sources = Sources(cfg)
    val_mma_pairs = None
    if cfg.val_resolutions and cfg.dataset == "synthetic":
        from xres.train.data import photo_split
        from xres.train.validate import validation_pairs

        val_mma_pairs = validation_pairs(photo_split()[1])
    model = build_model(cfg).to(device)
    opt, sched = build_optimiser(model, cfg)
    state = RunState()
    if resume:
        state = _load_state(out / "state.pt", model, opt, sched, device)
    else:
        out.mkdir(parents=True, exist_ok=True)
        write_run_config(out, cfg, command)
        trainable = sum(p.numel() for p in model.parameters() if p.requires_grad)
        _append(
            out / "log.txt",
            f"# xres train: {command}\n# data: {sources.describe}\n"
            f"# trainable parameters: {trainable}\n",
        )
    last = cfg.epochs if epochs is None else min(epochs, cfg.epochs)
    terms = LossTerms(cfg.fine_contrast, cfg.contrast_temperature, cfg.coarse_contrast)
    for epoch in range(state.epoch + 1, last + 1):
        start = time.perf_counter()
        set_train_mode(model, cfg, epoch)
        running = 0.0
        lr = opt.param_groups[-1]["lr"]  # the main group's (the coarse head's is first)
        with _bar(progress, sources.iterations, f"epoch {epoch}/{cfg.epochs}") as advance:
            for it in range(sources.iterations):
                pairs = sources.train_batch(cfg, epoch, it)
                opt.zero_grad(set_to_none=True)
                loss = batch_loss(model, pairs, device, terms)
                loss.backward()
                opt.step()
                running += loss.item()
                advance(1, f"epoch {epoch}/{cfg.epochs} loss {running / (it + 1):.4f}")
        train_loss = running / sources.iterations
        val_loss = validation_loss(model, sources, cfg, device)
        record = {"epoch": epoch, "train_loss": train_loss, "val_loss": val_loss, "lr": lr}
        if val_mma_pairs is not None:
            from xres.train.validate import validation_mma

            mma = validation_mma(model, val_mma_pairs, cfg.val_resolutions, device=device)
            record["val_mma"] = {str(k): v for k, v in mma.items()}
            _append(out / "val_mma.jsonl", json.dumps({"epoch": epoch, **mma}) + "\n")
        sched.step()
        seconds = time.perf_counter() - start
        record["seconds"] = round(seconds, 1)
        score = validation_score(record)
        is_best = score < state.best
        state.best = min(state.best, score)
        state.epoch = epoch
        state.history.append(record)
        meta = {"trained_by": "xres train", **record, "train_config": cfg.to_dict()}
        save_xres_checkpoint(out / f"epoch_{epoch:03d}.pt", model, meta)
        if is_best:
            save_xres_checkpoint(out / "best.pt", model, meta)
        torch.save(
            {
                "epoch": epoch,
                "best": state.best,
                "history": state.history,
                "model": model.state_dict(),
                "optimizer": opt.state_dict(),
                "scheduler": sched.state_dict(),
            },
            out / "state.pt.tmp",
        )
        (out / "state.pt.tmp").replace(out / "state.pt")
        line = f"epoch {epoch} train_loss {train_loss:.6f} val_loss {val_loss:.6f} lr {lr:.3g} "
        if val_mma_pairs is not None:
            from xres.train.validate import format_mma

            line += format_mma(mma) + " "
        line += f"seconds {seconds:.1f}{' best' if is_best else ''}"
        _append(out / "log.txt", line + "\n")
        if log:
            log(line)
    return state


def _append(path: Path, text: str) -> None:
    with open(path, "a") as f:
        f.write(text)


class _NoBar:
    def __enter__(self):
        return lambda n=1, label=None: None

    def __exit__(self, *exc):
        return False


def _bar(progress, total: int, description: str):
    return progress(total, description) if progress else _NoBar()


def resume_config(out: str | Path, epochs: int | None = None) -> tuple[TrainConfig, str]:
    """The settings of the run in ``out``, with ``epochs`` raised when given."""
    out = Path(out)
    if not out.is_dir():
        raise FileNotFoundError(f"run folder not found: {out}")
    cfg, command = read_run_config(out)
    if not (out / "state.pt").is_file():
        raise XresError(
            f"{out} has no finished epoch to resume from (no state.pt); start it again with --out"
        )
    if epochs is not None:
        cfg = replace(cfg, epochs=epochs)
    return cfg, command
