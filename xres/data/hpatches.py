"""HPatches sequences: ``i_*`` (illumination) and ``v_*`` (viewpoint) folders with images
``1.ppm``..``6.ppm`` and homographies ``H_1_2``..``H_1_6``; image 1 against images 2..6.

``root`` may be the ``hpatches-sequences-release`` folder, its parent, or the parent of
``hpatches_sequences/hpatches-sequences-release`` (the nesting of the official image list).

By default the 108 sequences of the official evaluation (``hpatches_sequences.txt`` next to
this module, from its ``image_list_hpatches_sequences.txt``) are used: the 8 sequences larger
than 1600x1200 are excluded, as in the official and D2-Net evaluations. A default sequence
missing under ``root`` is reported in ``notes``. ``sequences`` (names or globs) or
``image_list`` (a file of image paths or sequence names, one a line) choose others.
Images may also be ``.png`` / ``.jpg`` (synthetic sets use the same layout).
"""

from __future__ import annotations

import fnmatch
from importlib import resources
from pathlib import Path

from xres.data.base import Dataset, Pair, fingerprint_files
from xres.errors import XresError

RELEASE = "hpatches-sequences-release"
EXCLUDED = (
    "i_contruction",
    "i_crownnight",
    "i_dc",
    "i_pencils",
    "i_whitebuilding",
    "v_artisans",
    "v_astronautis",
    "v_talent",
)
IMAGE_EXTS = (".ppm", ".png", ".jpg", ".jpeg")
N_IMAGES = 6


def default_sequences() -> list[str]:
    """The 108 sequences of the official evaluation."""
    text = resources.files("xres.data").joinpath("hpatches_sequences.txt").read_text()
    return [line.strip() for line in text.splitlines() if line.strip()]


def find_release(root: str | Path) -> Path:
    """The folder that holds the ``i_*`` / ``v_*`` sequence folders under ``root``."""
    root = Path(root).expanduser()
    if not root.is_dir():
        raise FileNotFoundError(
            f"dataset folder not found: {root} (pass --root with the "
            f"{RELEASE} folder or its parent)"
        )
    for cand in (root, root / RELEASE, root / "hpatches_sequences" / RELEASE):
        if cand.is_dir() and any(_is_sequence(p) for p in cand.iterdir()):
            return cand
    raise XresError(
        f"no HPatches sequences (i_*/ v_* folders) found in {root}, "
        f"{root / RELEASE} or {root / 'hpatches_sequences' / RELEASE}; pass "
        f"--root with the {RELEASE} folder or its parent"
    )


def _is_sequence(p: Path) -> bool:
    return p.is_dir() and p.name[:2] in ("i_", "v_")


def read_sequence_list(path: str | Path) -> list[str]:
    """Sequence names from a file of image paths (``.../v_vitro/5.ppm``) or names."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"image list not found: {path}")
    names: list[str] = []
    for line in path.read_text().splitlines():
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = Path(line).parts
        name = parts[-2] if len(parts) > 1 and Path(line).suffix else parts[-1]
        if name not in names:
            names.append(name)
    if not names:
        raise XresError(
            f"image list {path} names no sequence (expected lines like "
            f"'.../v_vitro/1.ppm' or 'v_vitro')"
        )
    return names


class HPatches(Dataset):
    """HPatches-layout folder. See the module docstring for ``root`` and the selection."""

    name = "hpatches"

    def __init__(
        self,
        root: str | Path,
        sequences: list[str] | tuple[str, ...] | None = None,
        image_list: str | Path | None = None,
        name: str | None = None,
    ):
        super().__init__()
        if name:
            self.name = name
        self.root = find_release(root)
        available = sorted(p.name for p in self.root.iterdir() if _is_sequence(p))
        if sequences and image_list:
            raise XresError("give either --sequences or --image-list, not both")
        if sequences:
            self.selection = "sequences"
            chosen: list[str] = []
            for pattern in sequences:
                hits = fnmatch.filter(available, pattern)
                if not hits:
                    raise XresError(
                        f"no sequence matches {pattern!r} in {self.root} "
                        f"(e.g. {', '.join(available[:3])})"
                    )
                chosen += [h for h in hits if h not in chosen]
        else:
            wanted = read_sequence_list(image_list) if image_list else default_sequences()
            self.selection = f"image list {image_list}" if image_list else "official 108"
            chosen = [s for s in wanted if s in available]
            missing = [s for s in wanted if s not in available]
            if not image_list:
                self.notes.append(
                    f"HPatches: the official {len(wanted)} sequences (the 8 "
                    f"oversized ones, {', '.join(EXCLUDED)}, are excluded as in "
                    f"the official and D2-Net evaluations)"
                )
            if missing:
                self.notes.append(
                    f"HPatches: {len(missing)} of the {len(wanted)} listed "
                    f"sequences are missing in {self.root}: "
                    f"{', '.join(missing[:10])}{' ...' if len(missing) > 10 else ''}"
                )
            if not chosen:
                raise XresError(
                    f"none of the {len(wanted)} listed sequences is in "
                    f"{self.root}; choose some with --sequences 'v_*'"
                )
        self.sequences = sorted(chosen)

    def _image(self, seq: str, k: int) -> Path:
        folder = self.root / seq
        for ext in IMAGE_EXTS:
            if (folder / f"{k}{ext}").exists():
                return folder / f"{k}{ext}"
        return folder / f"{k}.ppm"  # missing: the pair fails with "image not found"

    def pairs(self) -> list[Pair]:
        out = []
        for seq in self.sequences:
            image_1 = self._image(seq, 1)
            for k in range(2, N_IMAGES + 1):
                out.append(
                    Pair(
                        name=f"{seq}/1-{k}",
                        split=seq[0],
                        path_A=image_1,
                        path_B=self._image(seq, k),
                        homography=self.root / seq / f"H_1_{k}",
                    )
                )
        return out

    def _files(self) -> list[Path]:
        files = []
        for seq in self.sequences:
            files += [self._image(seq, k) for k in range(1, N_IMAGES + 1)]
            files += [self.root / seq / f"H_1_{k}" for k in range(2, N_IMAGES + 1)]
        return files

    def fingerprint(self) -> str:
        return fingerprint_files(self.root, self._files(), extra=self.name)

    def content_files(self) -> tuple[Path, list[Path]]:
        return self.root, self._files()

    def info(self) -> dict:
        return {
            "name": self.name,
            "root": str(self.root),
            "selection": self.selection,
            "sequences": self.sequences,
            "n_pairs": len(self.sequences) * (N_IMAGES - 1),
        }
