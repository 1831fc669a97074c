"""The public InLoc release, read (and written) in its own layout and MATLAB formats.

Layout under ``root``::

    query/iphone7/IMG_*.JPG                                    queries (4032 x 3024)
    database/cutouts/<floor>/<scan>/<name>.jpg                 database cutouts
    database/cutouts/<floor>/<scan>/<name>.jpg.mat             XYZcut (H, W, 3), NaN = no depth
    database/alignments/<floor>/transformations/<building>_trans_<scan>.txt
    database/scans/<floor>/<building>_scan_<scan>.ptx.mat      the scan: variable A, a cell
                                                               with A{1..3} XYZ, A{5..7} RGB

Conventions (stated once):
- A cutout is named by its path under ``database/cutouts``, e.g.
  ``DUC1/024/DUC_cutout_024_330_0.jpg``: floor ``DUC1``, scan ``024``, building ``DUC`` (the
  file name up to its first ``_``).
- ``XYZcut[y, x]`` is the point, in the scan's own frame, seen at the pixel centre (x, y);
  pixel centres sit at integer coordinates, (0, 0) being the top-left pixel.
- ``P_after`` (4 x 4) takes scan coordinates to the floor's world frame. In the release's
  alignment files it is on the lines with zero-based numbers 7..10 (the 8th to 11th lines);
  lines 1..4 hold the pre-ICP matrix, which is not used.
- Poses ``P`` are 3 x 4 ``[R | t]``, world (of the floor) to camera, no intrinsics; a pose
  that was not found is all NaN.
- ``ImgList`` (result and shortlist files) is a 1 x N struct array with ``queryname``,
  ``topNname`` (1 x k cell of cutout names, best first), ``topNscore`` (1 x k) and ``P``
  (1 x k cell of poses; ``P{1}`` is the one that counts). A shortlist may lack the last two.
- The ground truth holds one ``<floor>_RefList`` struct array per floor (``DUC1_RefList``,
  ``DUC2_RefList``) with ``queryname``, ``reldbname``, ``P``, ``label``, ``med_reproj_err``.
- The query camera (iPhone 7): a pinhole with focal length ``4032 * 28 / 36`` px at the full
  4032-px size, scaled with the image (``max(W, H) * 28 / 36``), square pixels, principal
  point at the image centre ``((W - 1) / 2, (H - 1) / 2)`` (:func:`query_intrinsics`).
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from xres.errors import XresError

QUERY_DIR = Path("query", "iphone7")
CUTOUT_DIR = Path("database", "cutouts")
ALIGNMENT_DIR = Path("database", "alignments")
SCAN_DIR = Path("database", "scans")
P_AFTER_LINES = (7, 8, 9, 10)  # zero-based line numbers of P_after in an alignment file
NAN_POSE = np.full((3, 4), np.nan)
_QUERY_GLOB = ("IMG_*.JPG", "IMG_*.jpg")
_REFLIST = re.compile(r"^(?P<floor>.+)_RefList$")
FULL_WIDTH = 4032  # the queries' native width
FOCAL_FULL = FULL_WIDTH * 28.0 / 36.0  # 3136 px at 4032 x 3024


# -- the query camera ----------------------------------------------------------------------
def query_intrinsics(width: int, height: int) -> np.ndarray:
    """K (3, 3) of an InLoc query image of ``width`` x ``height`` native pixels."""
    f = FOCAL_FULL * max(width, height) / FULL_WIDTH
    return np.array([[f, 0.0, (width - 1) / 2.0], [0.0, f, (height - 1) / 2.0], [0.0, 0.0, 1.0]])


def official_query_intrinsics(width: int, height: int) -> np.ndarray:
    """K (3, 3) of the official pipeline: the same f, principal point ``(W / 2, H / 2)``."""
    K = query_intrinsics(width, height)
    K[:2, 2] = [width / 2.0, height / 2.0]
    return K


# -- names and paths ---------------------------------------------------------------------
@dataclass(frozen=True)
class CutoutName:
    """The parts of a cutout name ``<floor>/<scan>/<building>_cutout_....jpg``."""

    name: str
    floor: str
    scan: str
    building: str


def parse_cutout_name(name: str) -> CutoutName:
    """Split a cutout name into floor, scan and building.

    Raises:
        XresError: the name is not ``<floor>/<scan>/<file>.jpg``.
    """
    parts = str(name).replace("\\", "/").strip("/").split("/")
    if len(parts) < 3 or not all(parts[-3:]) or "_" not in parts[-1]:
        raise XresError(
            f"cutout name {name!r} is not <floor>/<scan>/<building>_cutout_...jpg "
            f"(e.g. DUC1/024/DUC_cutout_024_330_0.jpg)"
        )
    floor, scan, file = parts[-3:]
    return CutoutName(
        name="/".join(parts[-3:]), floor=floor, scan=scan, building=file.split("_", 1)[0]
    )


def cutout_floor(name: str) -> str:
    """The floor of a cutout name: its first path component (``DUC1``)."""
    return str(name).replace("\\", "/").strip("/").split("/", 1)[0]


def query_path(root: str | Path, queryname: str) -> Path:
    return Path(root) / QUERY_DIR / queryname


def cutout_path(root: str | Path, name: str) -> Path:
    return Path(root) / CUTOUT_DIR / parse_cutout_name(name).name


def xyz_path(root: str | Path, name: str) -> Path:
    """``<cutout>.jpg.mat``, the file holding ``XYZcut``."""
    path = cutout_path(root, name)
    return path.with_name(path.name + ".mat")


def alignment_path(root: str | Path, name: str) -> Path:
    """The alignment file of the scan a cutout comes from."""
    c = parse_cutout_name(name)
    return (
        Path(root)
        / ALIGNMENT_DIR
        / c.floor
        / "transformations"
        / f"{c.building}_trans_{c.scan}.txt"
    )


def scan_path(root: str | Path, name: str) -> Path:
    """The scan (``.ptx.mat``) a cutout comes from."""
    c = parse_cutout_name(name)
    return Path(root) / SCAN_DIR / c.floor / f"{c.building}_scan_{c.scan}.ptx.mat"


def find_queries(root: str | Path) -> list[str]:
    """Names of the query images (``IMG_0731.JPG``, ...), sorted.

    Raises:
        XresError: ``root`` is not a folder, or it holds no queries.
    """
    root = Path(root)
    if not root.is_dir():
        raise XresError(
            f"InLoc root {root} is not a folder; pass the folder holding query/ "
            f"and database/ with --root DIR"
        )
    folder = root / QUERY_DIR
    names = sorted({p.name for g in _QUERY_GLOB for p in folder.glob(g) if p.is_file()})
    if not names:
        raise XresError(
            f"no queries found: expected {folder}/IMG_*.JPG (the InLoc release "
            f"layout); check --root"
        )
    return names


# -- cutout geometry ---------------------------------------------------------------------
def _loadmat(path: Path, what: str) -> dict:
    import scipy.io

    if not path.exists():
        raise FileNotFoundError(f"{what} not found: {path}")
    try:
        return scipy.io.loadmat(str(path))
    except NotImplementedError:
        raise XresError(
            f"{path} is a MATLAB v7.3 (HDF5) file; save it with -v7 (scipy reads v5/v7 only)"
        ) from None
    except Exception as exc:  # noqa: BLE001 - scipy raises a zoo of types on corrupt files
        raise XresError(
            f"{path} is not a readable .mat file ({type(exc).__name__}: {exc})"
        ) from None


def read_xyzcut(path: str | Path) -> np.ndarray:
    """``XYZcut`` of a cutout's ``.jpg.mat`` as float64 (H, W, 3), NaN where no depth.

    Raises:
        FileNotFoundError: no such file.
        XresError: unreadable, no ``XYZcut``, or not (H, W, 3).
    """
    path = Path(path)
    mat = _loadmat(path, "XYZcut file")
    if "XYZcut" not in mat:
        keys = sorted(k for k in mat if not k.startswith("__"))
        raise XresError(f"{path} has no XYZcut (variables: {keys})")
    xyz = np.asarray(mat["XYZcut"])
    if xyz.ndim != 3 or xyz.shape[2] != 3 or not np.issubdtype(xyz.dtype, np.number):
        raise XresError(
            f"XYZcut in {path} has shape {xyz.shape} ({xyz.dtype}); expected numeric (H, W, 3)"
        )
    return xyz.astype(np.float64, copy=False)


@dataclass
class Scan:
    """A scan's point cloud: ``xyz`` (N, 3) in the scan's frame, ``rgb`` (N, 3) as stored
    (uint8 or float 0..255). Points without a finite XYZ are left out."""

    xyz: np.ndarray
    rgb: np.ndarray


def read_scan(path: str | Path) -> Scan:
    """A scan ``.ptx.mat``: variable ``A``, a cell of at least 7 equally sized arrays,
    ``A{1..3}`` X, Y, Z and ``A{5..7}`` R, G, B (``A{4}``, the intensity, is not used).

    Raises:
        FileNotFoundError: no such file (the message names it).
        XresError: unreadable, no ``A``, or not that cell.
    """
    path = Path(path)
    mat = _loadmat(path, "scan file")
    if "A" not in mat:
        keys = sorted(k for k in mat if not k.startswith("__"))
        raise XresError(
            f"{path} has no A (variables: {keys}); expected the InLoc scan cell "
            f"A with A{{1..3}} XYZ and A{{5..7}} RGB"
        )
    cell = np.asarray(mat["A"])
    items = list(cell.ravel()) if cell.dtype == object else []
    sizes = {np.asarray(a).size for a in items[:7]}
    if len(items) < 7 or len(sizes) != 1:
        raise XresError(
            f"A in {path} is {cell.dtype} {cell.shape} with element sizes "
            f"{sorted(sizes)}; expected a cell of 7 equally sized arrays "
            f"(X, Y, Z, intensity, R, G, B)"
        )
    xyz = np.stack(
        [np.asarray(items[i], dtype=np.float64).ravel(order="F") for i in range(3)], axis=1
    )
    rgb_items = [np.asarray(items[i]).ravel(order="F") for i in range(4, 7)]
    rgb = np.stack(rgb_items, axis=1)
    if rgb.dtype != np.uint8:
        rgb = rgb.astype(np.float64)
    ok = np.all(np.isfinite(xyz), axis=1)
    return Scan(xyz[ok], rgb[ok])


def write_scan(path: str | Path, xyz: np.ndarray, rgb: np.ndarray) -> Path:
    """Write a scan ``.ptx.mat`` in the release's format (``A``: X, Y, Z, intensity, R, G,
    B, each (rows, cols) like a PTX grid; the intensity is the grey level / 255)."""
    import scipy.io

    xyz, rgb = np.asarray(xyz), np.asarray(rgb)
    shape = xyz.shape[:-1] if xyz.ndim == 3 else (xyz.shape[0], 1)
    cell = np.empty((1, 7), dtype=object)
    for i in range(3):
        cell[0, i] = xyz[..., i].reshape(shape).astype(np.float32)
    cell[0, 3] = (
        rgb.astype(np.float32) @ np.array([0.299, 0.587, 0.114], np.float32) / 255.0
    ).reshape(shape)
    for i in range(3):
        cell[0, 4 + i] = rgb[..., i].reshape(shape).astype(np.uint8)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    scipy.io.savemat(str(path), {"A": cell})
    return path


def read_alignment(path: str | Path) -> np.ndarray:
    """``P_after`` (4, 4), scan to floor world, from an alignment file.

    Raises:
        FileNotFoundError: no such file.
        XresError: lines 7..10 (zero-based) are not four rows of four numbers ending in
            ``0 0 0 1``.
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"alignment file not found: {path}")
    lines = path.read_text(errors="replace").splitlines()
    rows = []
    for i in P_AFTER_LINES:
        text = lines[i] if i < len(lines) else ""
        try:
            row = [float(v) for v in text.replace(",", " ").split()]
        except ValueError:
            row = []
        if len(row) != 4:
            raise XresError(
                f"alignment file {path} line {i + 1} is {text.strip()!r}; "
                f"expected 4 numbers (P_after on lines {P_AFTER_LINES[0] + 1}.."
                f"{P_AFTER_LINES[-1] + 1}, a 4 x 4 matrix)"
            )
        rows.append(row)
    P = np.array(rows)
    if not np.all(np.isfinite(P)) or not np.allclose(P[3], [0, 0, 0, 1], atol=1e-6):
        raise XresError(
            f"P_after in {path} has last row {P[3].tolist()}; expected a rigid "
            f"4 x 4 transform ending in 0 0 0 1"
        )
    return P


def write_alignment(
    path: str | Path, P_after: np.ndarray, P_before: np.ndarray | None = None
) -> None:
    """Write an alignment file in the release layout (P_after on zero-based lines 7..10)."""
    P_before = np.eye(4) if P_before is None else np.asarray(P_before)

    def rows(P):
        return [" ".join(f"{v:.12g}" for v in r) for r in np.asarray(P, dtype=float)]

    text = ["Before general icp:", *rows(P_before), "", "After general icp:", *rows(P_after)]
    Path(path).write_text("\n".join(text) + "\n")


# -- ImgList files -----------------------------------------------------------------------
@dataclass
class ImgListEntry:
    """One query of an ``ImgList``: its cutouts best first and a pose per cutout.

    Attributes:
        queryname: ``IMG_0731.JPG``.
        topNname: cutout names, best first (``topNname[0]`` is the top-1).
        topNscore: (k,) float64.
        P: k poses (3, 4), NaN where none was found; ``P[0]`` is the one that counts.
    """

    queryname: str
    topNname: list[str]
    topNscore: np.ndarray = field(default_factory=lambda: np.zeros(0))
    P: list[np.ndarray] = field(default_factory=list)

    @property
    def top1(self) -> str | None:
        return self.topNname[0] if self.topNname else None

    @property
    def floor(self) -> str | None:
        """The floor of the top-1 cutout."""
        return cutout_floor(self.topNname[0]) if self.topNname else None

    @property
    def P1(self) -> np.ndarray:
        """The pose that counts (all NaN when there is none)."""
        return np.asarray(self.P[0], dtype=float) if self.P else NAN_POSE.copy()


def _mat_text(value) -> str:
    """A MATLAB char array / cell as loaded by scipy -> str."""
    a = np.asarray(value)
    if a.dtype == object:
        a = a.ravel()
        return _mat_text(a[0]) if a.size else ""
    if a.dtype.kind in "US":
        return "".join(str(s) for s in a.ravel()).strip()
    raise ValueError(f"expected text, got {a.dtype}")


def _mat_cell(value) -> list:
    a = np.asarray(value)
    return list(a.ravel()) if a.dtype == object else [a]


def _mat_pose(value) -> np.ndarray:
    a = np.asarray(value, dtype=float)
    if a.size == 0:
        return NAN_POSE.copy()
    if a.shape != (3, 4):
        raise ValueError(f"a pose has shape {a.shape}, expected (3, 4)")
    return a


def read_imglist(path: str | Path, variable: str = "ImgList") -> list[ImgListEntry]:
    """Read an ``ImgList`` result or shortlist file.

    Raises:
        FileNotFoundError: no such file.
        XresError: unreadable, no ``ImgList``, or an entry that is not queryname/topNname.
    """
    path = Path(path)
    mat = _loadmat(path, "ImgList file")
    if variable not in mat:
        keys = sorted(k for k in mat if not k.startswith("__"))
        raise XresError(
            f"{path} has no {variable} (variables: {keys}); expected an InLoc "
            f"result or shortlist file"
        )
    data = mat[variable]
    names = data.dtype.names or ()
    if not {"queryname", "topNname"} <= set(names):
        raise XresError(
            f"{variable} in {path} has fields {list(names)}; expected at least "
            f"queryname and topNname"
        )
    entries = []
    for i, rec in enumerate(data.ravel()):
        try:
            top = [_mat_text(n) for n in _mat_cell(rec["topNname"])]
            top = [n for n in top if n]
            scores = (
                np.asarray(rec["topNscore"], dtype=float).ravel()
                if "topNscore" in names
                else np.zeros(len(top))
            )
            poses = [_mat_pose(p) for p in _mat_cell(rec["P"])] if "P" in names else []
            entries.append(ImgListEntry(_mat_text(rec["queryname"]), top, scores, poses))
        except (ValueError, TypeError, IndexError) as exc:
            raise XresError(f"{variable}({i + 1}) in {path} is malformed: {exc}") from None
    return entries


def write_imglist(path: str | Path, entries: list[ImgListEntry]) -> Path:
    """Write ``entries`` as an official ``ImgList`` .mat (MATLAB v5, readable by InLoc)."""
    import scipy.io

    dtype = [("queryname", "O"), ("topNname", "O"), ("topNscore", "O"), ("P", "O")]
    data = np.zeros((1, len(entries)), dtype=dtype)
    for i, e in enumerate(entries):
        k = len(e.topNname)
        names = np.empty((1, k), dtype=object)
        poses = np.empty((1, k), dtype=object)
        for j in range(k):
            names[0, j] = str(e.topNname[j])
            poses[0, j] = np.asarray(e.P[j], dtype=float) if j < len(e.P) else NAN_POSE.copy()
        scores = np.zeros(k) if len(e.topNscore) != k else np.asarray(e.topNscore, float)
        data[0, i] = (str(e.queryname), names, scores.reshape(1, k), poses)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    scipy.io.savemat(str(path), {"ImgList": data})
    return path


def write_benchmark_txt(path: str | Path, entries: list[ImgListEntry]) -> Path:
    """Write the online benchmark's text format: ``name qw qx qy qz tx ty tz`` per line.

    The quaternion (scalar first, ``qw >= 0``) and ``t`` are those of ``P{1}`` (world to
    camera). Queries without a pose are left out, as the benchmark expects.
    """
    lines = []
    for e in entries:
        P = e.P1
        if not np.all(np.isfinite(P)):
            continue
        q = rotation_to_quaternion(P[:, :3])
        lines.append(" ".join([e.queryname, *(f"{v:.10g}" for v in (*q, *P[:, 3]))]))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("".join(line + "\n" for line in lines))
    return path


def rotation_to_quaternion(R: np.ndarray) -> np.ndarray:
    """(qw, qx, qy, qz), ``qw >= 0``, of the rotation nearest to ``R`` (3, 3)."""
    U, _, Vt = np.linalg.svd(np.asarray(R, dtype=np.float64))
    R = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
    # the eigenvector of the symmetric 4 x 4 matrix K3 (Bar-Itzhack), robust for any R
    m = R
    K = (
        np.array(
            [
                [
                    m[0, 0] - m[1, 1] - m[2, 2],
                    m[1, 0] + m[0, 1],
                    m[2, 0] + m[0, 2],
                    m[2, 1] - m[1, 2],
                ],
                [
                    m[1, 0] + m[0, 1],
                    m[1, 1] - m[0, 0] - m[2, 2],
                    m[2, 1] + m[1, 2],
                    m[0, 2] - m[2, 0],
                ],
                [
                    m[2, 0] + m[0, 2],
                    m[2, 1] + m[1, 2],
                    m[2, 2] - m[0, 0] - m[1, 1],
                    m[1, 0] - m[0, 1],
                ],
                [
                    m[2, 1] - m[1, 2],
                    m[0, 2] - m[2, 0],
                    m[1, 0] - m[0, 1],
                    m[0, 0] + m[1, 1] + m[2, 2],
                ],
            ]
        )
        / 3.0
    )
    w, V = np.linalg.eigh(K)
    x, y, z, qw = V[:, np.argmax(w)]
    q = np.array([qw, x, y, z])
    return -q if q[0] < 0 else q


def quaternion_to_rotation(q: np.ndarray) -> np.ndarray:
    """R (3, 3) of a quaternion (qw, qx, qy, qz) (normalised first)."""
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def read_benchmark_txt(path: str | Path) -> dict[str, np.ndarray]:
    """Read ``name qw qx qy qz tx ty tz`` lines back as {name: P (3, 4)}."""
    poses = {}
    for n, line in enumerate(Path(path).read_text().splitlines(), 1):
        if not line.strip():
            continue
        parts = line.split()
        if len(parts) != 8:
            raise XresError(
                f"{path} line {n} has {len(parts)} fields; expected 8 (name qw qx qy qz tx ty tz)"
            )
        v = np.array([float(x) for x in parts[1:]])
        R = quaternion_to_rotation(v[:4])
        poses[parts[0]] = np.hstack([R, v[4:, None]])
    return poses


# -- ground truth ------------------------------------------------------------------------
@dataclass
class GroundTruthPose:
    """One ground-truth query: its floor and pose (3, 4) world to camera."""

    queryname: str
    floor: str
    P: np.ndarray
    reldbname: str = ""


def read_ground_truth(path: str | Path) -> dict[str, GroundTruthPose]:
    """Read a ground-truth file (``DUC1_RefList``, ``DUC2_RefList``, ...) as {queryname: gt}.

    Raises:
        XresError: missing, unreadable, no ``<floor>_RefList``, or malformed entries
            (the ground truth is structural: nothing can be scored without it).
    """
    path = Path(path)
    try:
        mat = _loadmat(path, "ground-truth file")
    except FileNotFoundError as exc:
        raise XresError(f"{exc}; pass the InLoc ground truth with --gt FILE") from None
    floors = {m["floor"]: k for k in mat if (m := _REFLIST.match(k))}
    if not floors:
        keys = sorted(k for k in mat if not k.startswith("__"))
        raise XresError(
            f"ground truth {path} has no <floor>_RefList variable (found "
            f"{keys}); expected DUC1_RefList and DUC2_RefList"
        )
    gt: dict[str, GroundTruthPose] = {}
    for floor, key in sorted(floors.items()):
        data = mat[key]
        names = data.dtype.names or ()
        if not {"queryname", "P"} <= set(names):
            raise XresError(f"{key} in {path} has fields {list(names)}; expected queryname and P")
        for i, rec in enumerate(data.ravel()):
            try:
                q = _mat_text(rec["queryname"])
                P = np.asarray(rec["P"], dtype=float)
                db = _mat_text(rec["reldbname"]) if "reldbname" in names else ""
            except (ValueError, TypeError, IndexError) as exc:
                raise XresError(f"{key}({i + 1}) in {path} is malformed: {exc}") from None
            if P.shape != (3, 4) or not np.all(np.isfinite(P)):
                raise XresError(
                    f"{key}({i + 1}) ({q}) in {path} has pose of shape "
                    f"{P.shape}; expected a finite 3 x 4 [R | t]"
                )
            if q in gt:
                raise XresError(f"ground truth {path} lists {q} twice ({gt[q].floor} and {floor})")
            gt[q] = GroundTruthPose(q, floor, P, db)
    return gt


def write_ground_truth(path: str | Path, poses: list[GroundTruthPose]) -> Path:
    """Write ground truth in the official format: one ``<floor>_RefList`` per floor."""
    import scipy.io

    dtype = [
        ("queryname", "O"),
        ("reldbname", "O"),
        ("P", "O"),
        ("label", "O"),
        ("med_reproj_err", "O"),
    ]
    out = {}
    for floor in sorted({p.floor for p in poses}):
        items = [p for p in poses if p.floor == floor]
        data = np.zeros((1, len(items)), dtype=dtype)
        for i, p in enumerate(items):
            data[0, i] = (
                p.queryname,
                p.reldbname or f"{floor}/unknown.ptx",
                np.asarray(p.P, dtype=float),
                np.array([[1.0]]),
                np.array([[0.0]]),
            )
        out[f"{floor}_RefList"] = data
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    scipy.io.savemat(str(path), out)
    return path


def read_shortlist(path: str | Path, top: int = 10) -> dict[str, list[str]]:
    """{queryname: its first ``top`` cutout names}, in the file's query order.

    Raises:
        XresError: unreadable, or it lists no query.
    """
    entries = read_imglist(path)
    if not entries:
        raise XresError(
            f"shortlist {path} lists no query; expected an ImgList with one entry per query"
        )
    return {e.queryname: list(e.topNname[:top]) for e in entries}
