"""Training pairs with exact correspondences: synthetic (homographies) or MegaDepth-format files.

Conventions (as the rest of xres): points are (x, y) pixels of the *network input* image
(square ``size`` x ``size``, as the official training resizes to ``image_size`` squared); a
fine cell ``k`` covers pixels ``[4k, 4k + 4)`` and its centre is ``4k + 2``.

Each :class:`TrainPair` holds two correspondence sets, one per loss direction:
``queries_A`` -> ``targets_B`` (A to B) and ``queries_B`` -> ``targets_A`` (B to A).

- synthetic: queries are fine-cell centres of the source image, mapped exactly through the
  pair's homography; a query whose image falls outside the target (or the photograph the
  target shows) is dropped. The views and illumination changes are those of the
  evaluation set (:mod:`xres.data.synthetic`); the photographs are
  :func:`xres.train.photos.available` (never the evaluation's ``EVAL_IMAGES``), split into
  training and validation photographs.
- MegaDepth (official ``training_pairs.txt`` layout): ``image1 image2 x1 y1 x2 y2 ...`` in
  native pixels, scaled to the resized images; the same list serves both directions.

Sampling is a pure function of a ``numpy.random.Generator``; the loop seeds one per batch from
``(seed, epoch, iteration)``, so a resumed run draws the same pairs.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from xres.data import synthetic as synth
from xres.errors import XresError
from xres.eval.metrics import project
from xres.model.resize import IMAGENET_MEAN, IMAGENET_STD

FINE_STRIDE = 4
# TRAIN_IMAGES of xres.data.synthetic split into training and validation photographs
VAL_PHOTOS = ("coins", "motorcycle_right")
MIN_POINTS = 16
ILLUMINATION_SHARE = 0.3  # pairs with identity geometry (the evaluation: half are i_ pairs)
VIEW_STRENGTH = (0.3, 1.15)  # the evaluation's views have strength 0.6 .. 1.0
ZOOM = (0.7, 2.6)  # output px per photograph px of image A
VIEWS = ("crop", "sequence")  # how viewpoint pairs are made (synthetic_pair, sequence_pair)
SEQUENCE_STRENGTH = (0.5, 1.0)  # the evaluation's view strengths (images 2..6)


@dataclass
class TrainPair:
    image_A: np.ndarray  # (S, S, 3) uint8 RGB
    image_B: np.ndarray
    queries_A: np.ndarray  # (N, 2) float x y pixels in A
    targets_B: np.ndarray  # (N, 2) their correspondences in B
    queries_B: np.ndarray  # (M, 2) pixels in B
    targets_A: np.ndarray  # (M, 2) in A


def photo_split() -> tuple[tuple[str, ...], tuple[str, ...]]:
    """(training photographs, validation photographs), both disjoint from the eval images."""
    from xres.data.synthetic import EVAL_IMAGES
    from xres.train.photos import available

    train = tuple(n for n in available() if n not in VAL_PHOTOS and n not in EVAL_IMAGES)
    val = tuple(n for n in VAL_PHOTOS if n in available() and n not in EVAL_IMAGES)
    return train, val


def to_batch(images: list[np.ndarray], device: torch.device | str = "cpu") -> torch.Tensor:
    """uint8 RGB (S, S, 3) list -> ImageNet-normalised float32 (B, 3, S, S)."""
    x = torch.from_numpy(np.stack(images)).to(device).permute(0, 3, 1, 2).float() / 255.0
    mean = torch.tensor(IMAGENET_MEAN, device=x.device).view(1, 3, 1, 1)
    std = torch.tensor(IMAGENET_STD, device=x.device).view(1, 3, 1, 1)
    return (x - mean) / std


def check_size(size: int) -> int:
    if size < 32 or size % 16:
        raise XresError(f"image size must be a multiple of 16 and at least 32, got {size}")
    return int(size)


# -- synthetic ---------------------------------------------------------------------------
class SyntheticPairs:
    """Random homography + photometric pairs from package-shipped photographs."""

    def __init__(
        self,
        photos: tuple[str, ...],
        size: int,
        num_key: int = 128,
        illumination_share: float = ILLUMINATION_SHARE,
        views: str = "crop",
    ):
        from xres.train.photos import load

        if not photos:
            raise XresError("no photographs to sample synthetic training pairs from")
        self.names = tuple(photos)
        self.photos = [load(n) for n in photos]
        self.size = check_size(size)
        self.num_key = int(num_key)
        self.illumination_share = float(illumination_share)
        if views not in VIEWS:
            raise XresError(f"unknown views {views!r}: not in {{{', '.join(VIEWS)}}}")
        self.views = views

    def sample(self, rng: np.random.Generator) -> TrainPair:
        share = self.illumination_share
        for _ in range(100):
            photo = self.photos[int(rng.integers(len(self.photos)))]
            if self.views == "crop":
                pair = synthetic_pair(photo, rng, self.size, self.num_key, share)
            elif rng.random() >= share:
                pair = sequence_pair(photo, rng, self.size, self.num_key)
            else:  # a share of 1: synthetic_pair's illumination pair
                pair = synthetic_pair(photo, rng, self.size, self.num_key, 1.0)
            if pair is not None:
                return pair
        raise RuntimeError("could not sample a synthetic pair with enough correspondences")


def _crop_half(rng: np.random.Generator, ws: int, hs: int, size: int) -> float:
    """Half the side (photograph pixels) of image A's square crop: shown at a zoom (output px
    per photograph px) log-uniform in ``ZOOM``, as the evaluation set shows its photographs
    (about 1x at 320 px up to 2.4x at 640 px), within the photograph."""
    zoom = np.exp(rng.uniform(np.log(ZOOM[0]), np.log(ZOOM[1])))
    return float(min(size / zoom / 2, 0.45 * min(ws, hs)))


def synthetic_pair(
    photo: np.ndarray,
    rng: np.random.Generator,
    size: int,
    num_key: int,
    illumination_share: float = ILLUMINATION_SHARE,
) -> TrainPair | None:
    """One pair from a photograph, or None when too few correspondences survive.

    The views and illumination changes are the evaluation set's own generators
    (:mod:`xres.data.synthetic`): A is a frontal square crop anywhere in the photograph; B is
    either (``illumination_share`` of the pairs) the same crop under an illumination change, like an
    ``i_`` pair, or a view of it with a random strength, like a ``v_`` pair, with at most a
    mild illumination change (the ``v_`` pairs have none).
    """
    hs, ws = photo.shape[:2]
    half = _crop_half(rng, ws, hs, size)
    cx = rng.uniform(half, ws - 1 - half)
    cy = rng.uniform(half, hs - 1 - half)
    frame = synth.frame_corners(size, size)
    quad_A = synth.rect(cx, cy, half, half)
    to_photo_A = synth.homography(frame, quad_A)
    image_A = synth.warp(photo, to_photo_A, size, size)
    if rng.random() < illumination_share:
        to_photo_B = to_photo_A
        night = bool(rng.random() < 0.2)
        image_B = synth.photometric(image_A, rng, rng.uniform(0.4, 1.0), night)
    else:
        strength = rng.uniform(*VIEW_STRENGTH)
        # shifts relative to the crop as the evaluation's relative to its 0.6 crop
        span = (2 * half / 0.6, 2 * half / 0.6)
        quad_B = synth.view_quad(rng, ws, hs, (half, half), strength, (cx, cy), span)
        to_photo_B = synth.homography(frame, quad_B)
        image_B = synth.warp(photo, to_photo_B, size, size)
        if rng.random() < 0.5:
            image_B = synth.photometric(image_B, rng, 0.2, night=False)
    H_AB = np.linalg.inv(to_photo_B) @ to_photo_A
    if rng.random() < 0.5:  # either image may be the changed one
        image_A, image_B, H_AB = image_B, image_A, np.linalg.inv(H_AB)
    return pair_with_correspondences(image_A, image_B, H_AB, size, num_key, rng)


def sequence_pair(
    photo: np.ndarray, rng: np.random.Generator, size: int, num_key: int
) -> TrainPair | None:
    """A viewpoint pair made as the evaluation makes a ``v_`` sequence's pair 1 -> k
    (:func:`xres.data.synthetic.sequence_images`), of a square region of the photograph
    standing in for the whole photograph: A is the frontal central crop of 0.55-0.65 of the
    region, B a view of strength ``SEQUENCE_STRENGTH`` whose quadrilateral stays inside the
    region (as the evaluation's stays inside its photograph), no illumination change, A is
    always the frontal image. The region's side is chosen so that A shows the photograph at a
    zoom log-uniform in ``ZOOM``, within the photograph."""
    hs, ws = photo.shape[:2]
    f1 = rng.uniform(0.55, 0.65)
    zoom = np.exp(rng.uniform(np.log(ZOOM[0]), np.log(ZOOM[1])))
    side = int(min(size / zoom / f1, hs, ws))
    x0 = int(rng.integers(0, ws - side + 1))
    y0 = int(rng.integers(0, hs - side + 1))
    region = photo[y0 : y0 + side, x0 : x0 + side]
    frame = synth.frame_corners(size, size)
    half = f1 * (side - 1) / 2
    to_photo_A = synth.homography(frame, synth.rect((side - 1) / 2, (side - 1) / 2, half, half))
    strength = rng.uniform(*SEQUENCE_STRENGTH)
    quad_B = synth.view_quad(rng, side, side, (half, half), strength)
    to_photo_B = synth.homography(frame, quad_B)
    image_A = synth.warp(region, to_photo_A, size, size)
    image_B = synth.warp(region, to_photo_B, size, size)
    H_AB = np.linalg.inv(to_photo_B) @ to_photo_A
    return pair_with_correspondences(image_A, image_B, H_AB, size, num_key, rng)


def pair_with_correspondences(
    image_A: np.ndarray,
    image_B: np.ndarray,
    H_AB: np.ndarray,
    size: int,
    num_key: int,
    rng: np.random.Generator,
) -> TrainPair | None:
    """The pair with its exact correspondences both ways, or None when fewer than
    ``MIN_POINTS`` (or ``num_key``) survive in either direction."""
    qA, tB = exact_correspondences(H_AB, size, num_key, rng)
    qB, tA = exact_correspondences(np.linalg.inv(H_AB), size, num_key, rng)
    need = min(MIN_POINTS, num_key)
    if len(qA) < need or len(qB) < need:
        return None
    return TrainPair(image_A, image_B, qA, tB, qB, tA)


def cell_centres(size: int) -> np.ndarray:
    """(n*n, 2) pixel centres of the fine cells of a size x size image."""
    c = np.arange(size // FINE_STRIDE) * FINE_STRIDE + FINE_STRIDE / 2
    xs, ys = np.meshgrid(c, c)
    return np.stack([xs.ravel(), ys.ravel()], axis=1)


def exact_correspondences(
    H_ST: np.ndarray, size: int, num_key: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """Up to ``num_key`` source fine-cell centres and their images under ``H_ST`` that fall
    inside the target image."""
    src = cell_centres(size)
    # H_ST maps OpenCV pixel coordinates (centres at integers, as the warps use them); the
    # cell centres are in xres's (pixel i covers [i, i + 1)): half a pixel either side
    dst = project(src - 0.5, H_ST) + 0.5
    ok = np.isfinite(dst).all(axis=1) & (dst >= 0).all(axis=1) & (dst < size).all(axis=1)
    idx = np.flatnonzero(ok)
    idx = rng.permutation(idx)[:num_key]
    return src[idx], dst[idx]


# -- MegaDepth format --------------------------------------------------------------------
@dataclass
class PairLine:
    line: int  # 1-based line number in the file
    image_1: str
    image_2: str
    points: np.ndarray  # (K, 4) x1 y1 x2 y2, native pixels


def read_pairs_file(path: str | Path) -> list[PairLine]:
    """Parse an official MegaDepth training-pairs file; errors name the line."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"pairs file not found: {path}")
    if path.is_dir():
        raise XresError(f"--pairs expects a text file, got a folder: {path}")
    try:
        text = path.read_text()
    except UnicodeDecodeError:
        raise XresError(
            f"pairs file {path} is not text (expected lines 'image1 image2 x1 y1 x2 y2 ...')"
        ) from None
    pairs = []
    for number, raw in enumerate(text.splitlines(), start=1):
        fields = raw.split()
        if not fields or fields[0].startswith("#"):
            continue
        where = f"{path}:{number}"
        if len(fields) < 6:
            raise XresError(
                f"{where}: expected 'image1 image2' then x1 y1 x2 y2 quadruples, "
                f"got {len(fields)} field(s)"
            )
        values = fields[2:]
        if len(values) % 4:
            raise XresError(
                f"{where}: {len(values)} numbers after the image names, expected "
                f"a multiple of 4 (x1 y1 x2 y2 per correspondence)"
            )
        try:
            points = np.array(values, dtype=np.float64).reshape(-1, 4)
        except ValueError:
            bad = next(v for v in values if not _is_number(v))
            raise XresError(
                f"{where}: {bad!r} is not a number (expected x1 y1 x2 y2 quadruples in pixels)"
            ) from None
        if not np.isfinite(points).all():
            raise XresError(f"{where}: coordinates must be finite numbers")
        pairs.append(PairLine(number, fields[0], fields[1], points))
    if not pairs:
        raise XresError(
            f"pairs file {path} has no pairs (expected lines 'image1 image2 x1 y1 x2 y2 ...')"
        )
    return pairs


def _is_number(text: str) -> bool:
    try:
        float(text)
        return True
    except ValueError:
        return False


class MegaDepthPairs:
    """Pairs from a MegaDepth-format file, images under ``images`` resized to ``size``^2."""

    def __init__(
        self,
        pairs_file: str | Path,
        images: str | Path,
        size: int,
        num_key: int = 128,
        lines: list[PairLine] | None = None,
    ):
        images = Path(images)
        if not images.exists():
            raise FileNotFoundError(
                f"images folder not found: {images} (pass --images DIR, "
                f"the folder the pairs file's image paths are relative to)"
            )
        if not images.is_dir():
            raise NotADirectoryError(f"--images expects a folder, got a file: {images}")
        self.lines = lines if lines is not None else read_pairs_file(pairs_file)
        self.pairs_file = Path(pairs_file)
        self.images = images
        self.size = check_size(size)
        self.num_key = int(num_key)
        missing = [
            (p.line, name)
            for p in self.lines
            for name in (p.image_1, p.image_2)
            if not (images / name).is_file()
        ]
        if missing:
            line, name = missing[0]
            more = f" ({len(missing) - 1} more missing)" if len(missing) > 1 else ""
            raise FileNotFoundError(
                f"{self.pairs_file}:{line}: image {name} not found under {images}{more}"
            )

    def __len__(self) -> int:
        return len(self.lines)

    def _load(self, name: str) -> tuple[np.ndarray, tuple[int, int]]:
        import cv2

        from xres.data.images import read_image

        image = read_image(self.images / name)
        h, w = image.shape[:2]
        resized = cv2.resize(
            image,
            (self.size, self.size),
            interpolation=cv2.INTER_AREA if max(h, w) > self.size else cv2.INTER_LINEAR,
        )
        return resized, (h, w)

    def get(self, index: int, rng: np.random.Generator) -> TrainPair:
        p = self.lines[index]
        image_A, (ha, wa) = self._load(p.image_1)
        image_B, (hb, wb) = self._load(p.image_2)
        s = self.size
        pts = p.points * np.array([s / wa, s / ha, s / wb, s / hb])
        ok = ((pts >= 0) & (pts < s)).all(axis=1)
        pts = pts[ok]
        if len(pts) == 0:
            raise XresError(
                f"{self.pairs_file}:{p.line}: no correspondence inside both images "
                f"({p.image_1} is {wa}x{ha}, {p.image_2} is {wb}x{hb})"
            )
        pts = pts[rng.permutation(len(pts))[: self.num_key]]
        return TrainPair(image_A, image_B, pts[:, :2], pts[:, 2:], pts[:, 2:], pts[:, :2])

    def sample(self, rng: np.random.Generator) -> TrainPair:
        return self.get(int(rng.integers(len(self.lines))), rng)
