"""Synthetic HPatches-layout sets from the photographs shipped with scikit-image (no download).

Layout (read by :class:`xres.data.hpatches.HPatches`)::

    OUT/synth.json                 the parameters (seed, sequences, size, images, generator)
    OUT/v_<photo>/1.ppm .. 6.ppm   viewpoint: image k = a random perspective view
    OUT/v_<photo>/H_1_2 .. H_1_6   homographies image 1 -> image k (HPatches text format)
    OUT/i_<photo>/...              illumination: identity geometry, photometric changes

- ``v_`` sequences: image 1 is a frontal crop of the photograph; images 2..6 are views with
  scale change (up to about 1.6x either way), in-plane rotation (up to about 35 deg) and
  perspective (corner jitter and a tilt), growing from image 2 to 6 like HPatches.
- ``i_`` sequences: identity homographies; gamma, brightness, contrast, colour cast, noise,
  blur, and in one image or more a night-like darkening.
- Valid pixels only: every image pixel samples the photograph inside its bounds (the views
  are chosen so the output frame maps into the photograph), so no black border is content.
- Deterministic for a seed: sequence j uses ``np.random.default_rng([seed, j])``.

``EVAL_IMAGES`` are the photographs used for evaluation sets; ``TRAIN_IMAGES`` are disjoint
ones that a training module may use (``make_synthetic(..., images=TRAIN_IMAGES)``).
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np

from xres.data.hpatches import HPatches
from xres.errors import XresError

GENERATOR_VERSION = 1
EVAL_IMAGES = ("astronaut", "coffee", "chelsea", "rocket")
TRAIN_IMAGES = (
    "camera",
    "brick",
    "grass",
    "gravel",
    "coins",
    "moon",
    "hubble_deep_field",
    "immunohistochemistry",
    "retina",
    "motorcycle_left",
    "motorcycle_right",
)
DEFAULT_SIZE = 640
N_IMAGES = 6


def load_photo(name: str) -> np.ndarray:
    """A photograph shipped with scikit-image as uint8 RGB (H, W, 3)."""
    from skimage import data

    if name not in EVAL_IMAGES + TRAIN_IMAGES:
        raise XresError(
            f"unknown photograph {name!r}; expected one of {', '.join(EVAL_IMAGES + TRAIN_IMAGES)}"
        )
    if name.startswith("motorcycle_"):
        left, right, _ = data.stereo_motorcycle()
        image = left if name.endswith("left") else right
    else:
        image = getattr(data, name)()
    image = np.asarray(image)
    if image.ndim == 2:
        image = np.repeat(image[:, :, None], 3, axis=2)
    return np.ascontiguousarray(image[:, :, :3].astype(np.uint8))


def cache_root() -> Path:
    """``$XRES_CACHE`` or ``~/.cache/xres``."""
    return Path(os.environ.get("XRES_CACHE", "~/.cache/xres")).expanduser()


# -- geometry (also the views of the training pairs, ``xres.train.data``) ------------------
def frame_corners(h: int, w: int) -> np.ndarray:
    """The corners of an h x w image, clockwise from the top-left, in OpenCV's convention
    (pixel centres at integer coordinates), as ``cv2.warpPerspective`` maps them."""
    return np.array([[0, 0], [w - 1, 0], [w - 1, h - 1], [0, h - 1]], dtype=np.float64)


def rect(cx: float, cy: float, half_w: float, half_h: float) -> np.ndarray:
    """An axis-aligned rectangle's corners in the order of :func:`frame_corners`."""
    return np.array(
        [
            [cx - half_w, cy - half_h],
            [cx + half_w, cy - half_h],
            [cx + half_w, cy + half_h],
            [cx - half_w, cy + half_h],
        ]
    )


def convex_same_orientation(quad: np.ndarray) -> bool:
    """Whether ``quad`` is convex and ordered like :func:`frame_corners` (clockwise, y down)."""
    d = np.roll(quad, -1, axis=0) - quad
    cross = d[:, 0] * np.roll(d, -1, axis=0)[:, 1] - d[:, 1] * np.roll(d, -1, axis=0)[:, 0]
    return bool(np.all(cross > 0))


def homography(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """The homography mapping the 4 corners ``src`` to ``dst`` (float64, 3 x 3)."""
    import cv2

    return cv2.getPerspectiveTransform(src.astype(np.float32), dst.astype(np.float32)).astype(
        np.float64
    )


def view_quad(
    rng: np.random.Generator,
    ws: int,
    hs: int,
    base_half: tuple[float, float],
    strength: float,
    centre: tuple[float, float] | None = None,
    shift_span: tuple[float, float] | None = None,
) -> np.ndarray:
    """A convex quadrilateral inside the photograph (ws x hs): where a view samples from.

    A rectangle of half-size ``base_half`` around ``centre`` (default: the photograph's
    centre) with scale (up to 1.6x either way), in-plane rotation (up to 35 deg), a tilt (one
    side up to 55% shorter), corner jitter and a shift of up to 12% of ``shift_span``
    (default: the photograph's size), each times ``strength``.
    """
    cx0, cy0 = (ws / 2, hs / 2) if centre is None else centre
    span_x, span_y = (ws, hs) if shift_span is None else shift_span
    for attempt in range(400):
        s = strength * (0.985**attempt)  # relax slowly when the view does not fit
        scale = np.exp(rng.uniform(-1, 1) * np.log(1.6) * s)
        theta = np.deg2rad(rng.uniform(-35, 35) * s)
        hw, hh = base_half[0] * scale, base_half[1] * scale
        cx = cx0 + rng.uniform(-0.12, 0.12) * span_x * s
        cy = cy0 + rng.uniform(-0.12, 0.12) * span_y * s
        quad = rect(0, 0, hw, hh)
        # tilt: one side shorter (out-of-plane rotation), then corner jitter
        tilt = rng.uniform(0, 0.55) * s
        side = rng.integers(4)
        if side == 0:
            quad[[0, 1], 0] *= 1 - tilt  # top shorter
        elif side == 1:
            quad[[2, 3], 0] *= 1 - tilt  # bottom shorter
        elif side == 2:
            quad[[0, 3], 1] *= 1 - tilt  # left shorter
        else:
            quad[[1, 2], 1] *= 1 - tilt  # right shorter
        quad += rng.uniform(-0.15, 0.15, size=(4, 2)) * np.array([hw, hh]) * s
        c, si = np.cos(theta), np.sin(theta)
        quad = quad @ np.array([[c, si], [-si, c]]) + np.array([cx, cy])
        inside = (
            quad[:, 0].min() >= 0
            and quad[:, 1].min() >= 0
            and quad[:, 0].max() <= ws - 1
            and quad[:, 1].max() <= hs - 1
        )
        if inside and convex_same_orientation(quad):
            return quad
    raise RuntimeError("could not place a view inside the photograph")  # not reached


def warp(photo: np.ndarray, frame_to_photo: np.ndarray, h: int, w: int) -> np.ndarray:
    """The h x w image whose pixel p shows the photograph at ``frame_to_photo(p)`` (cubic)."""
    import cv2

    return cv2.warpPerspective(
        photo,
        frame_to_photo,
        (w, h),
        flags=cv2.INTER_CUBIC | cv2.WARP_INVERSE_MAP,
        borderMode=cv2.BORDER_REFLECT,
    )


# -- photometry --------------------------------------------------------------------------
def photometric(
    image: np.ndarray, rng: np.random.Generator, strength: float, night: bool
) -> np.ndarray:
    """An illumination change of uint8 RGB ``image``: optional blur, then either a night-like
    darkening with a colour cast, or gamma, contrast, brightness and colour cast (each
    growing with ``strength``); then sensor noise."""
    import cv2

    x = image.astype(np.float32) / 255.0
    if rng.random() < 0.5:
        sigma = rng.uniform(0.3, 1.5) * strength
        x = cv2.GaussianBlur(x, (0, 0), sigmaX=max(sigma, 0.1))
    if night:
        x = np.power(x, rng.uniform(1.4, 2.4)) * rng.uniform(0.15, 0.4)
        cast = rng.choice([np.array([1.15, 0.95, 0.6]), np.array([0.7, 0.85, 1.2])])
        x = x * cast
        noise = rng.uniform(0.01, 0.03)
    else:
        x = np.power(x, np.exp(rng.uniform(-1, 1) * np.log(2.2) * strength))
        mean = x.mean()
        x = (x - mean) * np.exp(rng.uniform(-1, 1) * np.log(1.5) * strength) + mean
        x = x + rng.uniform(-0.15, 0.15) * strength
        x = x * rng.uniform(1 - 0.25 * strength, 1 + 0.25 * strength, size=3)
        noise = rng.uniform(0, 0.03) * strength
    x = x + rng.normal(0, noise, size=x.shape).astype(np.float32)
    return (np.clip(x, 0, 1) * 255 + 0.5).astype(np.uint8)


# -- sequences ---------------------------------------------------------------------------
def _out_size(hs: int, ws: int, size: int) -> tuple[int, int]:
    scale = size / max(hs, ws)
    return max(16, round(hs * scale)), max(16, round(ws * scale))


def sequence_images(
    split: str, photo: np.ndarray, rng: np.random.Generator, size: int = DEFAULT_SIZE
) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """One sequence in memory: 6 uint8 RGB images and the 5 homographies image 1 -> k."""
    import cv2

    hs, ws = photo.shape[:2]
    h, w = _out_size(hs, ws, size)
    frame = frame_corners(h, w)
    images, Hs = [], []
    if split == "v":
        f1 = rng.uniform(0.55, 0.65)
        base_half = (f1 * (ws - 1) / 2, f1 * (hs - 1) / 2)
        to_photo_1 = homography(frame, rect((ws - 1) / 2, (hs - 1) / 2, *base_half))
        images.append(warp(photo, to_photo_1, h, w))
        for k in range(2, N_IMAGES + 1):
            strength = 0.5 + 0.5 * (k - 1) / (N_IMAGES - 1)
            to_photo_k = homography(frame, view_quad(rng, ws, hs, base_half, strength))
            images.append(warp(photo, to_photo_k, h, w))
            H = np.linalg.inv(to_photo_k) @ to_photo_1
            Hs.append(H / H[2, 2])
    else:
        base = cv2.resize(
            photo, (w, h), interpolation=cv2.INTER_AREA if max(hs, ws) > size else cv2.INTER_CUBIC
        )
        images.append(base)
        night_k = int(rng.integers(4, N_IMAGES + 1))  # at least one night-like image
        for k in range(2, N_IMAGES + 1):
            strength = 0.4 + 0.6 * (k - 1) / (N_IMAGES - 1)
            night = k == night_k or rng.random() < 0.15
            images.append(photometric(base, rng, strength, night))
            Hs.append(np.eye(3))
    return images, Hs


def make_sequence(
    folder: Path, split: str, photo: np.ndarray, rng: np.random.Generator, size: int = DEFAULT_SIZE
) -> None:
    """Write one sequence (6 images, 5 homographies) into ``folder``."""
    import cv2

    images, Hs = sequence_images(split, photo, rng, size)
    folder.mkdir(parents=True, exist_ok=True)
    for k, image in enumerate(images, start=1):
        if not cv2.imwrite(str(folder / f"{k}.ppm"), image[:, :, ::-1]):
            raise XresError(f"cannot write {folder / f'{k}.ppm'}")
    for k, H in enumerate(Hs, start=2):
        np.savetxt(folder / f"H_1_{k}", H, fmt="%.12g")


def sequence_plan(sequences: int, images: tuple[str, ...]) -> list[tuple[str, str]]:
    """(sequence name, photograph) for each sequence: i and v alternate, photos cycle."""
    plan = []
    for j in range(sequences):
        split = "iv"[j % 2]
        photo = images[(j // 2 + j % 2) % len(images)]
        cycle = (j // 2) // len(images)
        plan.append((f"{split}_{photo}" + (f"{cycle + 1}" if cycle else ""), photo))
    return plan


def make_synthetic(
    out: str | Path,
    sequences: int = 8,
    seed: int = 0,
    size: int = DEFAULT_SIZE,
    images: tuple[str, ...] = EVAL_IMAGES,
    progress=None,
) -> Path:
    """Write a synthetic HPatches-layout set into ``out``; returns ``out``.

    ``progress`` is an optional ``advance()`` callable called once per sequence.
    """
    if sequences < 1:
        raise XresError(f"--sequences must be at least 1, got {sequences}")
    if size < 64:
        raise XresError(f"--size must be at least 64 px, got {size}")
    out = Path(out).expanduser()
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise XresError(f"{out} exists and is not empty; choose a new folder")
    # written beside ``out`` and renamed into place when complete: a kill or a full disk
    # leaves only the partial folder, which the next call replaces
    partial = out.with_name(f".{out.name}.partial")
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        shutil.rmtree(partial, ignore_errors=True)
        partial.mkdir()
    except OSError as exc:
        raise XresError(f"cannot create {out}: {exc}") from None
    try:
        photos = {}
        for j, (name, photo_name) in enumerate(sequence_plan(sequences, tuple(images))):
            if photo_name not in photos:
                photos[photo_name] = load_photo(photo_name)
            make_sequence(
                partial / name,
                name[0],
                photos[photo_name],
                np.random.default_rng([seed, j]),
                size=size,
            )
            if progress:
                progress()
        params = synth_params(sequences, seed, size, images)
        (partial / "synth.json").write_text(json.dumps(params, indent=1))
        if out.exists():
            out.rmdir()  # empty (checked above)
        os.replace(partial, out)
    except OSError as exc:
        shutil.rmtree(partial, ignore_errors=True)
        raise XresError(
            f"cannot write the synthetic set {out}: {exc}; free some space or choose another folder"
        ) from None
    return out


def synth_params(sequences: int, seed: int, size: int, images) -> dict:
    return {
        "generator": GENERATOR_VERSION,
        "sequences": int(sequences),
        "seed": int(seed),
        "size": int(size),
        "images": list(images),
    }


class SyntheticSet(HPatches):
    """A folder written by :func:`make_synthetic`; its fingerprint is its parameters."""

    name = "synthetic"

    def __init__(self, root: str | Path):
        root = Path(root)
        try:
            self.params = json.loads((root / "synth.json").read_text())
        except (OSError, ValueError):
            raise XresError(
                f"{root} is not a synthetic set (no readable synth.json): give "
                f"a new or empty folder to make one there, or one made by 'xres "
                f"synth'"
            ) from None
        super().__init__(root, sequences=["[iv]_*"])

    def fingerprint(self) -> str:
        import hashlib

        return hashlib.sha256(json.dumps(self.params, sort_keys=True).encode()).hexdigest()[:16]

    def info(self) -> dict:
        return {**super().info(), "params": self.params}


def open_synthetic(
    root: str | Path | None = None,
    sequences: int = 6,
    seed: int = 0,
    size: int = DEFAULT_SIZE,
    **_ignored,
) -> SyntheticSet:
    """The synthetic set at ``root``, made there first when it does not exist; without
    ``root``, the one cached for these parameters (made on first use) under
    :func:`cache_root`."""
    if root is not None:
        root = Path(root).expanduser()
        if not root.exists() or not any(root.iterdir()):
            make_synthetic(root, sequences=sequences, seed=seed, size=size)
        return SyntheticSet(root)
    target = cache_root() / f"synthetic-n{sequences}-s{seed}-{size}px-g{GENERATOR_VERSION}"
    if not (target / "synth.json").exists():
        tmp = target.with_name(f"{target.name}.tmp-{os.getpid()}")
        shutil.rmtree(tmp, ignore_errors=True)
        try:
            make_synthetic(tmp, sequences=sequences, seed=seed, size=size)
            os.replace(tmp, target)
        except OSError:
            shutil.rmtree(tmp, ignore_errors=True)
            if not (target / "synth.json").exists():
                raise
    return SyntheticSet(target)
