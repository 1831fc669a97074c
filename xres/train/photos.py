"""Training photographs: every suitable picture that ships with the installed packages, plus
procedural "dead leaves" images, never one the synthetic evaluation set shows.

- scikit-image: ``TRAIN_IMAGES`` of :mod:`xres.data.synthetic` and ``EXTRA_SKIMAGE`` (text,
  a page, a clock, a cell), read by its own loaders;
- matplotlib's sample data: Grace Hopper's portrait and the Jacksboro fault elevation map
  (rendered as a hill shade: a natural texture);
- ``dead_leaves_<k>``: occluding discs and quadrilaterals of random colour with sizes from a
  power law, a texture with the scale statistics of natural images (no flat background), made
  from a fixed seed so every run sees the same ones.

Every image is uint8 RGB (H, W, 3).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from xres.data import synthetic as synth
from xres.errors import XresError

EXTRA_SKIMAGE = ("text", "page", "clock", "cell")
MATPLOTLIB = ("grace_hopper", "jacksboro_dem")
DEAD_LEAVES = tuple(f"dead_leaves_{k}" for k in range(8))
DEAD_LEAVES_SIZE = 512


def available() -> tuple[str, ...]:
    """Every name :func:`load` knows (the evaluation photographs excluded)."""
    names = synth.TRAIN_IMAGES + EXTRA_SKIMAGE + MATPLOTLIB + DEAD_LEAVES
    return tuple(n for n in names if n not in synth.EVAL_IMAGES)


def load(name: str) -> np.ndarray:
    """The training image ``name`` as uint8 RGB."""
    if name in synth.EVAL_IMAGES or name not in available():
        raise XresError(
            f"unknown training photograph {name!r}; expected one of {', '.join(available())}"
        )
    if name in synth.TRAIN_IMAGES:
        return synth.load_photo(name)
    if name in EXTRA_SKIMAGE:
        from skimage import data

        return _rgb(getattr(data, name)())
    if name == "grace_hopper":
        import cv2

        bgr = cv2.imread(str(_matplotlib_sample("grace_hopper.jpg")), cv2.IMREAD_COLOR)
        return _rgb(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
    if name == "jacksboro_dem":
        with np.load(_matplotlib_sample("jacksboro_fault_dem.npz")) as dem:
            return hill_shade(np.asarray(dem["elevation"], dtype=np.float64))
    return dead_leaves(np.random.default_rng([20, int(name.rsplit("_", 1)[1])]))


def _matplotlib_sample(filename: str) -> Path:
    """A data file that ships with matplotlib (``mpl-data/sample_data``), found without
    importing matplotlib: only its files are used, never its drawing code (see the layers)."""
    import importlib.util

    spec = importlib.util.find_spec("matplotlib")
    if spec is None or not spec.submodule_search_locations:
        raise FileNotFoundError("matplotlib is not installed")
    return Path(spec.submodule_search_locations[0]) / "mpl-data" / "sample_data" / filename


def _rgb(image: np.ndarray) -> np.ndarray:
    image = np.asarray(image)
    if image.dtype != np.uint8:  # matplotlib reads some formats as floats in [0, 1]
        image = (np.clip(image, 0, 1) * 255 + 0.5).astype(np.uint8)
    if image.ndim == 2:
        image = np.repeat(image[:, :, None], 3, axis=2)
    return np.ascontiguousarray(image[:, :, :3])


def hill_shade(
    elevation: np.ndarray, azimuth_deg: float = 315, altitude_deg: float = 45
) -> np.ndarray:
    """An elevation map lit from ``azimuth_deg`` at ``altitude_deg``, as uint8 RGB."""
    gy, gx = np.gradient(elevation)
    # the mean slope made 4 (about 76 deg): relief shows whatever the elevation unit
    scale = 4.0 / max(float(np.mean(np.abs(gx) + np.abs(gy))), 1e-12)
    gx, gy = gx * scale, gy * scale
    az, alt = np.deg2rad(azimuth_deg), np.deg2rad(altitude_deg)
    light = np.array([np.cos(alt) * np.cos(az), np.cos(alt) * np.sin(az), np.sin(alt)])
    normal = np.stack([-gx, -gy, np.ones_like(gx)], axis=-1)
    normal /= np.linalg.norm(normal, axis=-1, keepdims=True)
    shade = np.clip(normal @ light, 0, 1)
    return _rgb(shade)


def dead_leaves(
    rng: np.random.Generator, size: int = DEAD_LEAVES_SIZE, shapes: int = 10000
) -> np.ndarray:
    """A dead-leaves image: shapes drawn over each other, radius density ~ r^-3 in
    [2, size / 4] px (the scale-invariant model), random colours, mild noise. uint8 RGB."""
    import cv2

    image = np.zeros((size, size, 3), np.uint8)
    image[:] = rng.integers(0, 256, size=3)
    r_min, r_max = 2.0, size / 4
    # inverse CDF of p(r) ~ r^-3 on [r_min, r_max]
    u = rng.random(shapes)
    radii = (r_min**-2 - u * (r_min**-2 - r_max**-2)) ** -0.5
    for r in radii.tolist():  # in random order: big leaves also cover small ones
        colour = tuple(int(c) for c in rng.integers(0, 256, size=3))
        cx, cy = rng.uniform(-r, size + r, size=2)
        if rng.random() < 0.5:
            cv2.circle(image, (int(cx), int(cy)), max(1, int(r)), colour, -1, cv2.LINE_AA)
        else:
            angles = np.sort(rng.uniform(0, 2 * np.pi, size=4))
            pts = np.stack([cx + r * np.cos(angles), cy + r * np.sin(angles)], axis=1)
            cv2.fillPoly(image, [pts.astype(np.int32)], colour, cv2.LINE_AA)
    noise = rng.normal(0, 6, size=image.shape)
    return np.clip(image + noise, 0, 255).astype(np.uint8)
