"""HPatches loader on tiny trees the tests make: nesting, selection, notes, bad files."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from xres.data.base import open_dataset, read_homography
from xres.data.hpatches import EXCLUDED, HPatches, default_sequences
from xres.errors import XresError


def make_tree(root: Path, sequences=("i_tiny", "v_tiny"), size=(72, 96)) -> Path:
    """Sequences of textured images; v_: image k = image 1 shifted by (k, k/2) px."""
    rng = np.random.default_rng(0)
    h, w = size
    base = cv2.GaussianBlur(rng.integers(0, 255, (h, w, 3)).astype(np.uint8), (0, 0), 1.5)
    for seq in sequences:
        folder = root / seq
        folder.mkdir(parents=True)
        cv2.imwrite(str(folder / "1.ppm"), base)
        for k in range(2, 7):
            H = (
                np.eye(3)
                if seq.startswith("i_")
                else np.array([[1, 0, k], [0, 1, k / 2], [0, 0, 1.0]])
            )
            image = (
                cv2.warpPerspective(base, H, (w, h), borderMode=cv2.BORDER_REFLECT)
                if seq.startswith("v_")
                else cv2.convertScaleAbs(base, alpha=1 - k / 20)
            )
            cv2.imwrite(str(folder / f"{k}.ppm"), image)
            np.savetxt(folder / f"H_1_{k}", H)
    return root


def test_default_list_is_the_official_108():
    names = default_sequences()
    assert len(names) == 108 and len(set(names)) == 108
    assert sum(n.startswith("i_") for n in names) == 52
    assert not set(EXCLUDED) & set(names)


def test_default_list_matches_reference(reference_dir):
    lines = (reference_dir / "image_list_hpatches_sequences.txt").read_text().split()
    assert sorted({Path(line).parent.name for line in lines}) == sorted(default_sequences())


@pytest.mark.parametrize(
    "nesting", ["", "hpatches-sequences-release", "hpatches_sequences/hpatches-sequences-release"]
)
def test_root_nesting_and_pairs(tmp_path, nesting):
    make_tree(tmp_path / nesting if nesting else tmp_path)
    ds = HPatches(tmp_path, sequences=["*"])
    pairs = ds.pairs()
    assert [p.name for p in pairs[:2]] == ["i_tiny/1-2", "i_tiny/1-3"]
    assert len(pairs) == 10 and {p.split for p in pairs} == {"i", "v"}
    A, _, H = pairs[-1].load()
    assert A.shape == (72, 96, 3) and A.dtype == np.uint8
    np.testing.assert_allclose(H, [[1, 0, 6], [0, 1, 3], [0, 0, 1]])


def test_default_selection_reports_missing(tmp_path):
    make_tree(tmp_path, sequences=("i_ajuntament", "v_vitro", "v_talent"))
    ds = open_dataset("hpatches", root=tmp_path)
    assert ds.sequences == ["i_ajuntament", "v_vitro"]  # v_talent is one of the 8 excluded
    text = " ".join(ds.notes)
    assert "8 oversized" in text and "106 of the 108" in text


def test_globs_image_list_and_errors(tmp_path):
    make_tree(tmp_path, sequences=("i_a", "i_b", "v_a"))
    assert HPatches(tmp_path, sequences=["i_*"]).sequences == ["i_a", "i_b"]
    assert HPatches(tmp_path, sequences=["v_a", "i_a"]).sequences == ["i_a", "v_a"]
    listing = tmp_path / "list.txt"
    listing.write_text(
        "hpatches_sequences/hpatches-sequences-release/v_a/1.ppm\nx/v_a/2.ppm\ni_b\nv_gone\n"
    )
    ds = HPatches(tmp_path, image_list=listing)
    assert ds.sequences == ["i_b", "v_a"] and "v_gone" in ds.notes[0]
    with pytest.raises(XresError, match="no sequence matches 'q_\\*'"):
        HPatches(tmp_path, sequences=["q_*"])
    with pytest.raises(FileNotFoundError, match="dataset folder not found"):
        HPatches(tmp_path / "missing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(XresError, match="no HPatches sequences"):
        HPatches(tmp_path / "empty")


def test_corrupt_files_raise_on_load(tmp_path):
    make_tree(tmp_path)
    (tmp_path / "v_tiny" / "H_1_2").write_text("1 2 3\nnot numbers\n")
    (tmp_path / "v_tiny" / "H_1_3").write_text("1 0 0\n0 1 0\n")
    (tmp_path / "v_tiny" / "4.ppm").write_bytes(b"P6 garbage")
    (tmp_path / "v_tiny" / "5.ppm").unlink()
    pairs = {p.name: p for p in HPatches(tmp_path, sequences=["v_*"]).pairs()}
    with pytest.raises(XresError, match="corrupt homography"):
        pairs["v_tiny/1-2"].load()
    with pytest.raises(XresError, match="3x3"):
        pairs["v_tiny/1-3"].load()
    with pytest.raises(XresError, match="not a readable image"):
        pairs["v_tiny/1-4"].load()
    with pytest.raises(FileNotFoundError):
        pairs["v_tiny/1-5"].load()
    with pytest.raises(FileNotFoundError):
        read_homography(tmp_path / "nope")


def test_fingerprint_follows_files(tmp_path):
    make_tree(tmp_path)
    a = HPatches(tmp_path, sequences=["*"]).fingerprint()
    assert a == HPatches(tmp_path, sequences=["*"]).fingerprint()
    assert a != HPatches(tmp_path, sequences=["v_*"]).fingerprint()
    (tmp_path / "v_tiny" / "H_1_2").write_text("1 0 0\n0 1 0\n0 0 1\n")
    assert a != HPatches(tmp_path, sequences=["*"]).fingerprint()


KNOWN = (30, 50)  # the images the rows write: 30 rows, 50 columns


def _jpeg_with_exif_padding(image: np.ndarray, padding: int) -> bytes:
    """A JPEG with an APP1 segment of ``padding`` bytes before the frame header."""
    ok, encoded = cv2.imencode(".jpg", image)
    assert ok
    data = encoded.tobytes()
    segment = b"\xff\xe1" + (padding + 2).to_bytes(2, "big") + b"\x00" * padding
    return data[:2] + segment + data[2:]


@pytest.mark.parametrize(
    "name, write, expected",
    [
        ("a.ppm", lambda p, im: cv2.imwrite(str(p), im), KNOWN),
        ("a.pgm", lambda p, im: cv2.imwrite(str(p), im[:, :, 0]), KNOWN),
        ("a.png", lambda p, im: cv2.imwrite(str(p), im), KNOWN),
        ("a.jpg", lambda p, im: cv2.imwrite(str(p), im), KNOWN),
        ("big-exif.jpg", lambda p, im: p.write_bytes(_jpeg_with_exif_padding(im, 65000)), KNOWN),
        ("comment.ppm", lambda p, im: p.write_bytes(b"P6\n# made by hand\n50 30\n255\n"), KNOWN),
        ("a.tif", lambda p, im: p.write_bytes(b"II*\x00" + b"\x00" * 20), None),
        ("cut.ppm", lambda p, im: p.write_bytes(b"P6\n50"), None),
        ("cut.jpg", lambda p, im: p.write_bytes(b"\xff\xd8\xff\xe0\x00\x10JFIF"), None),
        ("empty.png", lambda p, im: p.write_bytes(b""), None),
        ("missing.png", lambda p, im: None, None),
    ],
)
def test_image_size_reads_headers_only(tmp_path, name, write, expected):
    """(rows, columns) from the header, as OpenCV decodes the file; None where it cannot
    tell (a sweep's estimate then uses the calibration pair's size)."""
    from xres.data.images import image_size

    image = np.random.default_rng(0).integers(0, 255, (30, 50, 3)).astype(np.uint8)
    path = tmp_path / name
    write(path, image)
    assert image_size(path) == expected
    if expected is not None and path.suffix == ".jpg":  # the decoder agrees
        decoded = cv2.imdecode(np.fromfile(str(path), np.uint8), cv2.IMREAD_COLOR)
        assert decoded.shape[:2] == expected
