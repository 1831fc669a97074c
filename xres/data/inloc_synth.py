"""A synthetic InLoc-like scene with exact geometry, written in the release layout.

Two floors, ``DUC1`` and ``DUC2``, each a room without a ceiling (so some pixels have no
depth) with four walls, a floor and a free-standing double-sided panel, all textured with
mosaics of scikit-image's shipped photographs (disjoint sets per floor). Each floor has a few
scan positions; each scan has its own frame (``P_after`` takes it to the floor's world frame)
and cutouts rendered every ``yaw_step`` degrees (pitch 0, 60 degrees horizontal field of
view), with their exact ``XYZcut`` in the scan frame. Queries are rendered from other poses
with the InLoc query camera (:func:`xres.data.inloc.query_intrinsics`).

Written under ``out_dir`` (the ``--root`` of the sweep)::

    query/iphone7/IMG_1000.JPG ...
    database/cutouts/DUC1/001/DUC_cutout_001_0_0.jpg (+ .jpg.mat with XYZcut, single)
    database/alignments/DUC1/transformations/DUC_trans_001.txt
    database/scans/DUC1/DUC_scan_001.ptx.mat   the scan's point cloud (variable A: X, Y, Z,
                          intensity, R, G, B on an azimuth x elevation grid, scan frame;
                          colours from the textures blurred like a scanner's spot)
    shortlist_top10.mat   ImgList: queryname, topNname (same-floor cutouts by overlap, with
                          other-floor distractors, one of them first), topNscore
    gt.mat                DUC1_RefList, DUC2_RefList (the official ground-truth format)
    scene.json            planes and cameras, for :class:`SceneMatcher`

Geometry conventions are those of :mod:`xres.data.inloc` and :mod:`xres.eval.pose`: world
z up, camera x right / y down / z forward, pixel centres at integer coordinates.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from xres.data.inloc import (
    CUTOUT_DIR,
    QUERY_DIR,
    GroundTruthPose,
    ImgListEntry,
    alignment_path,
    query_intrinsics,
    scan_path,
    write_alignment,
    write_ground_truth,
    write_imglist,
    write_scan,
)
from xres.errors import XresError
from xres.matches import Matches

FLOORS = ("DUC1", "DUC2")
BUILDING = "DUC"
PHOTOS = {  # disjoint per floor, so that the other floor's cutouts do not match
    "DUC1": ("astronaut", "coffee", "chelsea", "rocket", "camera", "coins", "gravel"),
    "DUC2": (
        "immunohistochemistry",
        "motorcycle",
        "retina",
        "hubble_deep_field",
        "moon",
        "cell",
        "brick",
    ),
}
ROOM = (8.0, 6.0, 3.0)  # x, y, height in metres
PIXELS_PER_METRE = 160
CUTOUT_HFOV_DEG = 60.0
SCENE_FILE = "scene.json"
SHORTLIST_FILE = "shortlist_top10.mat"
GT_FILE = "gt.mat"


@dataclass(frozen=True)
class Plane:
    """A textured rectangle: ``origin + a u + b v`` for a in [0, width], b in [0, height];
    ``u``, ``v`` orthonormal; the texture's top-left corner is at ``origin``."""

    origin: tuple[float, float, float]
    u: tuple[float, float, float]
    v: tuple[float, float, float]
    width: float
    height: float

    def to_dict(self) -> dict:
        return {
            "origin": list(self.origin),
            "u": list(self.u),
            "v": list(self.v),
            "width": self.width,
            "height": self.height,
        }

    @classmethod
    def from_dict(cls, d: dict) -> Plane:
        return cls(tuple(d["origin"]), tuple(d["u"]), tuple(d["v"]), d["width"], d["height"])


@dataclass
class View:
    """A camera: ``P`` (3, 4) world of ``floor`` to camera, ``K`` (3, 3), native size."""

    name: str
    kind: str  # "query" | "cutout"
    floor: str
    K: np.ndarray
    P: np.ndarray
    width: int
    height: int
    scan: str = ""

    def to_dict(self) -> dict:
        return {
            "name": self.name,
            "kind": self.kind,
            "floor": self.floor,
            "scan": self.scan,
            "K": self.K.tolist(),
            "P": self.P.tolist(),
            "width": self.width,
            "height": self.height,
        }

    @classmethod
    def from_dict(cls, d: dict) -> View:
        return cls(
            d["name"],
            d["kind"],
            d["floor"],
            np.array(d["K"]),
            np.array(d["P"]),
            int(d["width"]),
            int(d["height"]),
            d.get("scan", ""),
        )

    @property
    def centre(self) -> np.ndarray:
        return -self.P[:, :3].T @ self.P[:, 3]


@dataclass
class InLocScene:
    """What :func:`make_inloc_scene` wrote: paths and the exact answers."""

    root: Path
    shortlist: Path
    gt: Path
    queries: list[str]
    cutouts: list[str]
    poses: dict[str, np.ndarray] = field(default_factory=dict)  # query -> P (3, 4)
    floors: dict[str, str] = field(default_factory=dict)  # query -> floor
    shortlists: dict[str, list[str]] = field(default_factory=dict)


# -- geometry ----------------------------------------------------------------------------
def look(
    centre: np.ndarray, yaw_deg: float, pitch_deg: float = 0.0, roll_deg: float = 0.0
) -> np.ndarray:
    """Pose [R | t] (world z up) of a camera at ``centre`` looking along ``yaw``/``pitch``."""
    y, p, r = np.radians([yaw_deg, pitch_deg, roll_deg])
    forward = np.array([np.cos(p) * np.cos(y), np.cos(p) * np.sin(y), np.sin(p)])
    right = np.array([np.sin(y), -np.cos(y), 0.0])
    down = np.cross(forward, right)
    right, down = np.cos(r) * right + np.sin(r) * down, -np.sin(r) * right + np.cos(r) * down
    R = np.stack([right, down, forward])
    return np.hstack([R, (-R @ np.asarray(centre, dtype=float))[:, None]])


def _rays(view: View, points: np.ndarray) -> np.ndarray:
    """World directions (N, 3) through pixels (N, 2), scaled so camera z = 1."""
    hom = np.hstack([points, np.ones((points.shape[0], 1))])
    M = np.ascontiguousarray(np.linalg.inv(view.K).T @ view.P[:, :3])
    return hom @ M


def raycast(
    planes: list[Plane], centre: np.ndarray, dirs: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Nearest hit of rays ``centre + s dirs`` (s > 0): (s (N,), plane index (N,), -1 none)."""
    n = dirs.shape[0]
    best = np.full(n, np.inf)
    index = np.full(n, -1)
    for k, pl in enumerate(planes):
        o, u, v = (np.asarray(a, dtype=float) for a in (pl.origin, pl.u, pl.v))
        normal = np.cross(u, v)
        denom = dirs @ normal
        with np.errstate(divide="ignore", invalid="ignore"):
            s = ((o - centre) @ normal) / denom
        # a, b of the hit: (centre - o + s d) . u, without forming the points
        a = (centre - o) @ u + s * (dirs @ u)
        b = (centre - o) @ v + s * (dirs @ v)
        hit = (
            (np.abs(denom) > 1e-12)
            & (s > 1e-9)
            & (a >= 0)
            & (a <= pl.width)
            & (b >= 0)
            & (b <= pl.height)
            & (s < best)
        )
        best[hit] = s[hit]
        index[hit] = k
    return best, index


def view_xyz(planes: list[Plane], view: View, points: np.ndarray | None = None) -> np.ndarray:
    """World points seen at pixel centres: (H, W, 3) (or (N, 3) at ``points``), NaN = none."""
    if points is None:
        xs, ys = np.meshgrid(np.arange(view.width), np.arange(view.height))
        pts = np.stack([xs.ravel(), ys.ravel()], axis=1).astype(float)
    else:
        pts = np.asarray(points, dtype=float).reshape(-1, 2)
    dirs = _rays(view, pts)
    s, _ = raycast(planes, view.centre, dirs)
    xyz = view.centre[None] + s[:, None] * dirs
    xyz[~np.isfinite(s)] = np.nan
    return xyz.reshape(view.height, view.width, 3) if points is None else xyz


def render(
    planes: list[Plane],
    textures: list[np.ndarray],
    view: View,
    supersample: int = 2,
    background: int = 48,
) -> np.ndarray:
    """uint8 RGB (H, W, 3) of the textured planes seen by ``view`` (z-buffered)."""
    import cv2

    ss = supersample
    W, H = view.width * ss, view.height * ss
    K = view.K.copy()
    K[:2, :2] *= ss
    K[:2, 2] = K[:2, 2] * ss + (ss - 1) / 2.0
    R, t = view.P[:, :3], view.P[:, 3]
    Kinv = np.linalg.inv(K)
    xs, ys = np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64)
    image = np.full((H, W, 3), float(background), dtype=np.float32)
    zbuf = np.zeros((H, W), dtype=np.float64)  # inverse depth, 0 = nothing
    for pl, tex in zip(planes, textures):
        o, u, v = (np.asarray(a, dtype=float) for a in (pl.origin, pl.u, pl.v))
        th, tw = tex.shape[:2]
        du, dv = u * pl.width / tw, v * pl.height / th
        A = K @ np.stack([R @ du, R @ dv, R @ (o + 0.5 * du + 0.5 * dv) + t], axis=1)
        n_c, o_c = R @ np.cross(u, v), R @ o + t
        if abs(n_c @ o_c) < 1e-12:
            continue
        # 1/z is affine in pixels on a plane: (n_c . K^-1 [x, y, 1]) / (n_c . o_c)
        coef = (n_c @ Kinv) / (n_c @ o_c)
        inv_depth = coef[0] * xs[None, :] + coef[1] * ys[:, None] + coef[2]
        cover = cv2.warpPerspective(
            np.ones((th, tw), np.uint8), A, (W, H), flags=cv2.INTER_NEAREST, borderValue=0
        )
        use = (cover > 0) & (inv_depth > zbuf)
        if not use.any():
            continue
        colour = cv2.warpPerspective(
            tex, A, (W, H), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE
        )
        np.copyto(image, colour, where=use[:, :, None])
        np.copyto(zbuf, inv_depth, where=use)
    small = cv2.resize(image, (view.width, view.height), interpolation=cv2.INTER_AREA)
    return np.clip(np.rint(small), 0, 255).astype(np.uint8)


def scan_cloud(
    planes: list[Plane],
    textures: list[np.ndarray],
    centre: np.ndarray,
    step_deg: float = 0.5,
    blur_texels: float = 2.0,
) -> tuple[np.ndarray, np.ndarray]:
    """A laser scan from ``centre``: (rows, cols, 3) world points (NaN where a ray hits
    nothing) and (rows, cols, 3) uint8 colours, every ``step_deg`` in azimuth (columns) and
    elevation (rows, +90 to -90 degrees)."""
    import cv2

    az = np.radians(np.arange(0.0, 360.0, step_deg))
    el = np.radians(90.0 - np.arange(0.0, 180.0 + 1e-9, step_deg))
    A, E = np.meshgrid(az, el)
    dirs = np.stack([np.cos(E) * np.cos(A), np.cos(E) * np.sin(A), np.sin(E)], -1).reshape(-1, 3)
    with np.errstate(invalid="ignore"):  # rays that hit nothing: inf * 0
        s, index = raycast(planes, np.asarray(centre, float), dirs)
        xyz = np.asarray(centre, float)[None] + s[:, None] * dirs
    xyz[index < 0] = np.nan
    rgb = np.zeros((dirs.shape[0], 3), dtype=np.uint8)
    for k, (pl, tex) in enumerate(zip(planes, textures)):
        hit = np.flatnonzero(index == k)
        if hit.size == 0:
            continue
        soft = cv2.GaussianBlur(tex, (0, 0), blur_texels) if blur_texels > 0 else tex
        o, u, v = (np.asarray(a, dtype=float) for a in (pl.origin, pl.u, pl.v))
        th, tw = tex.shape[:2]
        a = (xyz[hit] - o) @ u * tw / pl.width
        b = (xyz[hit] - o) @ v * th / pl.height
        col = np.clip(np.floor(a).astype(int), 0, tw - 1)
        row = np.clip(np.floor(b).astype(int), 0, th - 1)
        rgb[hit] = soft[row, col]
    shape = (el.size, az.size, 3)
    return xyz.reshape(shape), rgb.reshape(shape)


# -- the room ----------------------------------------------------------------------------
def _photo(name: str) -> np.ndarray:
    import skimage.data

    from xres.data.images import to_rgb

    if name == "motorcycle":
        img = skimage.data.stereo_motorcycle()[0]
    else:
        img = getattr(skimage.data, name)()
    img = np.asarray(img)
    if img.dtype != np.uint8:
        img = (255 * (img.astype(float) / max(float(img.max()), 1e-9))).astype(np.uint8)
    if img.ndim == 3:  # to_rgb expects OpenCV's BGR order
        img = img[:, :, ::-1]
    return to_rgb(np.ascontiguousarray(img), source=f"skimage.data.{name}")


def _mosaic(
    width_px: int, height_px: int, photos: list[np.ndarray], rng: np.random.Generator
) -> np.ndarray:
    """Rows of randomly cropped, flipped and tinted photographs filling width x height."""
    import cv2

    rows, y = [], 0
    while y < height_px:
        row_h = int(rng.uniform(0.7, 1.3) * PIXELS_PER_METRE)
        row, x = [], 0
        while x < width_px:
            img = photos[int(rng.integers(len(photos)))]
            h, w = img.shape[:2]
            ch = int(rng.integers(int(0.6 * h), h + 1))
            cw = int(rng.integers(int(0.6 * w), w + 1))
            y0, x0 = int(rng.integers(0, h - ch + 1)), int(rng.integers(0, w - cw + 1))
            tile = img[y0 : y0 + ch, x0 : x0 + cw]
            if rng.random() < 0.5:
                tile = tile[:, ::-1]
            scale = row_h / ch
            tile = cv2.resize(
                np.ascontiguousarray(tile),
                (max(8, int(cw * scale)), row_h),
                interpolation=cv2.INTER_AREA,
            )
            tint = rng.uniform(0.75, 1.15, size=3)
            row.append(np.clip(tile * tint, 0, 255).astype(np.uint8))
            x += tile.shape[1]
        rows.append(np.concatenate(row, axis=1)[:, :width_px])
        y += row_h
    return np.ascontiguousarray(np.concatenate(rows, axis=0)[:height_px])


def room(floor: str, rng: np.random.Generator) -> tuple[list[Plane], list[np.ndarray]]:
    """The planes and textures of one floor's room."""
    Lx, Ly, Hz = ROOM
    photos = [_photo(n) for n in PHOTOS[floor]]
    planes = [
        Plane((0, 0, Hz), (1, 0, 0), (0, 0, -1), Lx, Hz),  # wall y = 0
        Plane((Lx, Ly, Hz), (-1, 0, 0), (0, 0, -1), Lx, Hz),  # wall y = Ly
        Plane((0, Ly, Hz), (0, -1, 0), (0, 0, -1), Ly, Hz),  # wall x = 0
        Plane((Lx, 0, Hz), (0, 1, 0), (0, 0, -1), Ly, Hz),  # wall x = Lx
        Plane((0, 0, 0), (1, 0, 0), (0, 1, 0), Lx, Ly),  # floor
    ]
    # a free-standing panel, off-centre, at an angle
    a = np.radians(rng.uniform(20, 70))
    cx, cy = rng.uniform(0.35 * Lx, 0.65 * Lx), rng.uniform(0.3 * Ly, 0.45 * Ly)
    u = (float(np.cos(a)), float(np.sin(a)), 0.0)
    planes.append(Plane((cx - 0.6 * u[0], cy - 0.6 * u[1], 1.8), u, (0, 0, -1), 1.2, 1.4))
    textures = [
        _mosaic(int(p.width * PIXELS_PER_METRE), int(p.height * PIXELS_PER_METRE), photos, rng)
        for p in planes
    ]
    return planes, textures


def _rigid(rng: np.random.Generator) -> np.ndarray:
    """A random 4 x 4 rigid transform (scan to world): any yaw, a small tilt, a shift."""
    from scipy.spatial.transform import Rotation

    R = Rotation.from_euler(
        "zyx", [rng.uniform(-180, 180), rng.uniform(-3, 3), rng.uniform(-3, 3)], degrees=True
    ).as_matrix()
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = rng.uniform(-20, 20, size=3)
    return T


def _overlap(planes: list[Plane], query_xyz: np.ndarray, view: View) -> float:
    """Fraction of query surface points (N, 3) that ``view`` sees (in frame, unoccluded)."""
    if query_xyz.shape[0] == 0:
        return 0.0
    cam = query_xyz @ view.P[:, :3].T + view.P[:, 3]
    z = cam[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = (cam @ view.K.T)[:, :2] / z[:, None]
    inside = (
        (z > 1e-6)
        & (uv[:, 0] >= 0)
        & (uv[:, 0] <= view.width - 1)
        & (uv[:, 1] >= 0)
        & (uv[:, 1] <= view.height - 1)
    )
    if not inside.any():
        return 0.0
    s, _ = raycast(planes, view.centre, _rays(view, uv[inside]))
    seen = np.abs(s - z[inside]) <= 1e-6 * z[inside] + 1e-9
    return float(seen.sum()) / query_xyz.shape[0]


# -- the scene ---------------------------------------------------------------------------
def make_inloc_scene(
    out_dir: str | Path,
    seed: int = 0,
    size: tuple[int, int] = (640, 480),
    queries_per_floor: int = 3,
    scans_per_floor: int = 2,
    yaw_step: int = 60,
    shortlist_size: int = 10,
    distractors: int = 2,
    jpeg_quality: int = 95,
    scan_step_deg: float | None = 0.5,
) -> InLocScene:
    """Write a synthetic InLoc-like scene under ``out_dir`` (see the module docstring).

    Args:
        size: (width, height) of queries and cutouts.
        yaw_step: degrees between a scan's cutouts (360 / yaw_step cutouts per scan).
        shortlist_size: cutouts per query in the shortlist (``distractors`` of them from the
            other floor, one of those first).
    """
    import scipy.io

    if 360 % yaw_step:
        raise XresError(f"yaw_step must divide 360, got {yaw_step}")
    out = Path(out_dir)
    rng = np.random.default_rng(seed)
    W, H = int(size[0]), int(size[1])
    f_cut = (W / 2.0) / np.tan(np.radians(CUTOUT_HFOV_DEG / 2.0))
    K_cut = np.array([[f_cut, 0, (W - 1) / 2.0], [0, f_cut, (H - 1) / 2.0], [0, 0, 1]])
    K_q = query_intrinsics(W, H)
    Lx, Ly, _ = ROOM

    scenes: dict[str, tuple[list[Plane], list[np.ndarray]]] = {}
    views: list[View] = []
    scans: dict[str, list[tuple[str, np.ndarray]]] = {}
    for fi, floor in enumerate(FLOORS):
        planes, textures = room(floor, rng)
        scenes[floor] = (planes, textures)
        scans[floor] = []
        for si in range(scans_per_floor):
            scan = f"{100 * fi + si + 1:03d}"
            cx = Lx * (si + 1) / (scans_per_floor + 1) + rng.uniform(-0.3, 0.3)
            centre = np.array([cx, rng.uniform(0.62, 0.72) * Ly, rng.uniform(1.4, 1.6)])
            P_after = _rigid(rng)
            scans[floor].append((scan, centre))
            before = P_after.copy()
            before[:3, 3] += 0.5  # a different pre-ICP matrix: reading it would be wrong
            path = alignment_path(out, f"{floor}/{scan}/{BUILDING}_cutout_{scan}_0_0.jpg")
            path.parent.mkdir(parents=True, exist_ok=True)
            write_alignment(path, P_after, before)
            to_scan = np.linalg.inv(P_after)
            if scan_step_deg is not None:
                xyz_w, rgb = scan_cloud(planes, textures, centre, scan_step_deg)
                xyz_s = xyz_w @ to_scan[:3, :3].T + to_scan[:3, 3]
                write_scan(
                    scan_path(out, f"{floor}/{scan}/{BUILDING}_cutout_{scan}_0_0.jpg"), xyz_s, rgb
                )
            for yaw in range(0, 360, yaw_step):
                name = f"{floor}/{scan}/{BUILDING}_cutout_{scan}_{yaw}_0.jpg"
                view = View(name, "cutout", floor, K_cut, look(centre, yaw), W, H, scan)
                views.append(view)
                xyz = view_xyz(planes, view)
                xyz_scan = xyz @ to_scan[:3, :3].T + to_scan[:3, 3]
                _write_jpeg(out / CUTOUT_DIR / name, render(planes, textures, view), jpeg_quality)
                scipy.io.savemat(
                    str(out / CUTOUT_DIR / (name + ".mat")), {"XYZcut": xyz_scan.astype(np.float32)}
                )

    cutout_views = {v.name: v for v in views}
    qi = 1000
    queries, poses, floors, gts, shortlists = [], {}, {}, [], {}
    step = max(4, W // 40)
    for floor in FLOORS:
        planes, textures = scenes[floor]
        for k in range(queries_per_floor):
            scan, centre = scans[floor][k % len(scans[floor])]
            view = _query_view(planes, rng, centre, yaw_step, K_q, W, H, floor, f"IMG_{qi}.JPG")
            qi += 1
            _write_jpeg(out / QUERY_DIR / view.name, render(planes, textures, view), jpeg_quality)
            xs, ys = np.meshgrid(np.arange(0, W, step), np.arange(0, H, step))
            q_xyz = view_xyz(planes, view, np.stack([xs.ravel(), ys.ravel()], 1))
            q_xyz = q_xyz[np.all(np.isfinite(q_xyz), axis=1)]
            same = [
                (n, _overlap(planes, q_xyz, v)) for n, v in cutout_views.items() if v.floor == floor
            ]
            same.sort(key=lambda item: -item[1])
            other = [n for n, v in cutout_views.items() if v.floor != floor]
            n_dis = min(distractors, len(other), shortlist_size)
            picked = [other[int(i)] for i in rng.choice(len(other), n_dis, replace=False)]
            ranked = same[: shortlist_size - n_dis]
            names = [n for n, _ in ranked]
            scores = [s for _, s in ranked]
            for j, name in enumerate(picked):  # first one on top, the others spread out
                pos = 0 if j == 0 else min(len(names), (j * len(names)) // max(n_dis, 1) + 1)
                names.insert(pos, name)
                scores.insert(pos, 1.0 if j == 0 else 0.0)
            queries.append(view.name)
            poses[view.name] = view.P
            floors[view.name] = floor
            shortlists[view.name] = names
            gts.append(
                GroundTruthPose(view.name, floor, view.P, f"{floor}/{BUILDING}_scan_{scan}.ptx")
            )
            views.append(view)

    shortlist = write_imglist(
        out / SHORTLIST_FILE,
        [
            ImgListEntry(
                q,
                shortlists[q],
                np.array([1.0 if i == 0 else 1.0 - i / 20 for i in range(len(shortlists[q]))]),
            )
            for q in queries
        ],
    )
    gt = write_ground_truth(out / GT_FILE, gts)
    meta = {
        "version": 1,
        "seed": seed,
        "floors": {f: [p.to_dict() for p in scenes[f][0]] for f in FLOORS},
        "views": [v.to_dict() for v in views],
    }
    (out / SCENE_FILE).write_text(json.dumps(meta, indent=1))
    return InLocScene(out, shortlist, gt, queries, list(cutout_views), poses, floors, shortlists)


def _query_view(planes, rng, centre, yaw_step, K, W, H, floor, name) -> View:
    """A query near a scan, looking roughly along one of its cutouts, seeing enough."""
    for _ in range(200):
        d = rng.uniform(0.3, 0.8)
        a = rng.uniform(0, 2 * np.pi)
        c = centre + np.array([d * np.cos(a), d * np.sin(a), rng.uniform(-0.15, 0.15)])
        yaw = int(rng.integers(0, 360 // yaw_step)) * yaw_step + rng.uniform(-12, 12)
        P = look(c, yaw, rng.uniform(-6, 6), rng.uniform(-3, 3))
        view = View(name, "query", floor, K, P, W, H)
        xs, ys = np.meshgrid(np.linspace(0, W - 1, 32), np.linspace(0, H - 1, 24))
        xyz = view_xyz(planes, view, np.stack([xs.ravel(), ys.ravel()], 1))
        ok = np.all(np.isfinite(xyz), axis=1)
        if ok.mean() < 0.8:
            continue
        depth = (xyz[ok] @ P[:, :3].T + P[:, 3])[:, 2]
        if np.median(depth) > 1.8:
            return view
    raise RuntimeError("could not place a query that sees enough of the room")


def _write_jpeg(path: Path, rgb: np.ndarray, quality: int) -> None:
    import cv2

    path.parent.mkdir(parents=True, exist_ok=True)
    ok, data = cv2.imencode(
        ".jpg", np.ascontiguousarray(rgb[:, :, ::-1]), [cv2.IMWRITE_JPEG_QUALITY, int(quality)]
    )
    if not ok:
        raise XresError(f"could not encode {path}")
    path.write_bytes(data.tobytes())


# -- the exact matcher -------------------------------------------------------------------
def _image_key(image: np.ndarray) -> str:
    a = np.ascontiguousarray(image)
    return hashlib.sha1(a.tobytes() + str(a.shape).encode()).hexdigest()


class SceneMatcher:
    """A Method returning exact correspondences from a synthetic scene's geometry.

    Images are recognised by their decoded pixels (read once from the scene folder).
    ``match(query, cutout, ...)``: a grid of cutout pixels (every ``step`` px) whose surface
    point the query sees unoccluded, with its exact projection in the query; no matches
    across floors. ``resolution`` is ignored (the answer is exact at every size).
    """

    name = "scene-oracle"

    def __init__(self, root: str | Path, step: int = 6):
        from xres.data.images import read_image

        self.root = Path(root)
        meta_path = self.root / SCENE_FILE
        if not meta_path.exists():
            raise FileNotFoundError(
                f"not a synthetic InLoc scene: {meta_path} is missing "
                f"(make one with make_inloc_scene)"
            )
        meta = json.loads(meta_path.read_text())
        self.planes = {f: [Plane.from_dict(p) for p in ps] for f, ps in meta["floors"].items()}
        self.step = int(step)
        self.views: dict[str, View] = {}
        for d in meta["views"]:
            view = View.from_dict(d)
            path = (
                self.root / QUERY_DIR / view.name
                if view.kind == "query"
                else self.root / CUTOUT_DIR / view.name
            )
            if path.exists():
                self.views[_image_key(read_image(path))] = view

    def describe(self) -> dict:
        return {"scene": str(self.root), "step": self.step}

    def _view(self, image: np.ndarray) -> View:
        view = self.views.get(_image_key(image))
        if view is None:
            raise XresError(f"image {image.shape} is not one of the scene's images ({self.root})")
        return view

    def match(self, image_A: np.ndarray, image_B: np.ndarray, resolution: int, top: int) -> Matches:
        a, b = self._view(image_A), self._view(image_B)
        empty = Matches(np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0))
        if a.floor != b.floor:
            return empty
        planes = self.planes[a.floor]
        xs, ys = np.meshgrid(np.arange(0, b.width, self.step), np.arange(0, b.height, self.step))
        kp_b = np.stack([xs.ravel(), ys.ravel()], axis=1).astype(float)
        X = view_xyz(planes, b, kp_b)
        ok = np.all(np.isfinite(X), axis=1)
        kp_b, X = kp_b[ok], X[ok]
        cam = X @ a.P[:, :3].T + a.P[:, 3]
        z = cam[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            kp_a = (cam @ a.K.T)[:, :2] / z[:, None]
        inside = (
            (z > 1e-6)
            & np.all(kp_a >= 0, axis=1)
            & (kp_a[:, 0] <= a.width - 1)
            & (kp_a[:, 1] <= a.height - 1)
        )
        kp_a, kp_b, z = kp_a[inside], kp_b[inside], z[inside]
        if len(z):
            s, _ = raycast(planes, a.centre, _rays(a, kp_a))
            seen = np.abs(s - z) <= 1e-6 * z + 1e-9
            kp_a, kp_b = kp_a[seen], kp_b[seen]
        if len(kp_a) > top:
            keep = np.linspace(0, len(kp_a) - 1, top).round().astype(int)
            kp_a, kp_b = kp_a[keep], kp_b[keep]
        return Matches(kp_a, kp_b, np.ones(len(kp_a)))
