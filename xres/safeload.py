"""Reading files that may come from anyone, without executing anything they contain.

- :func:`load_npy`: a ``.npy`` file. Plain arrays load with ``allow_pickle=False``; object
  arrays (the D2-Net ``cache-top`` files are pickled ``(dict, dict, list)`` tuples) go through
  :class:`RestrictedUnpickler`, which allows only numpy's array and scalar reconstruction and
  ``_codecs.encode`` (how protocol-2 pickles write bytes); every other global, such as
  ``os.system``, is refused before anything is called.
- :func:`torch_load`: ``torch.load(weights_only=True)`` with an explicit allow-list and
  messages that never suggest loading untrusted pickles.
"""

from __future__ import annotations

import builtins
import io
import pickle
import re
import zipfile
from pathlib import Path

import numpy as np

from xres.errors import XresError


def _encode_latin1(text: str, encoding: str = "latin1") -> bytes:
    """``_codecs.encode`` as protocol-2 pickles use it: str -> bytes, nothing else."""
    if not isinstance(text, str) or encoding not in ("latin1", "latin-1"):
        raise pickle.UnpicklingError("_codecs.encode is allowed only as str -> latin1 bytes")
    return text.encode("latin1")


def _allowed_globals() -> dict[tuple[str, str], object]:
    reconstruct, _ = np.ndarray((0,)).__reduce__()[:2]
    scalar = np.float64(0).__reduce__()[0]
    allowed: dict[tuple[str, str], object] = {}
    for module in ("numpy.core.multiarray", "numpy._core.multiarray"):
        allowed[(module, "_reconstruct")] = reconstruct
        allowed[(module, "scalar")] = scalar
    allowed[("numpy", "ndarray")] = np.ndarray
    allowed[("numpy", "dtype")] = np.dtype
    allowed[("_codecs", "encode")] = _encode_latin1
    for name in ("set", "frozenset", "complex", "slice"):
        allowed[("builtins", name)] = allowed[("__builtin__", name)] = getattr(builtins, name)
    return allowed


class RestrictedUnpickler(pickle.Unpickler):
    """An unpickler that resolves only numpy's array reconstruction and builtin containers."""

    _ALLOWED = _allowed_globals()

    def find_class(self, module: str, name: str):
        try:
            return self._ALLOWED[(module, name)]
        except KeyError:
            raise pickle.UnpicklingError(f"refused global {module}.{name}") from None


def load_npy(path: str | Path) -> np.ndarray:
    """The content of a ``.npy`` file: an array, or the objects of an object array.

    Raises:
        XresError: not a .npy file, truncated, or a pickle that needs anything beyond numpy
            arrays and builtin containers (its code is never run).
    """
    path = Path(path)
    raw = path.read_bytes()
    stream = io.BytesIO(raw)
    try:
        version = np.lib.format.read_magic(stream)
        if version == (1, 0):
            shape, fortran, dtype = np.lib.format.read_array_header_1_0(stream)
        else:
            shape, fortran, dtype = np.lib.format.read_array_header_2_0(stream)
    except (ValueError, OSError, SyntaxError, TypeError) as exc:
        raise XresError(f"{path} is not a .npy file ({_first_line(exc)})") from None
    if not dtype.hasobject:
        try:
            return np.load(path, allow_pickle=False)
        except (ValueError, OSError, EOFError) as exc:
            raise XresError(f"{path} is a damaged .npy file ({_first_line(exc)})") from None
    try:
        array = RestrictedUnpickler(stream).load()
    except pickle.UnpicklingError as exc:
        raise XresError(
            f"{path} holds a pickle that needs code beyond numpy arrays "
            f"({_first_line(exc)}); xres never runs it"
        ) from None
    except Exception as exc:  # noqa: BLE001 - any malformed pickle is bad input here
        raise XresError(f"{path} is a damaged .npy file ({type(exc).__name__})") from None
    if not isinstance(array, np.ndarray) or array.shape != tuple(shape):
        raise XresError(f"{path}: its pickle does not hold the {shape} array its header announces")
    return array


def torch_load(
    path: str | Path, what: str, allowed: tuple = (), map_location: str | object = "cpu"
) -> object:
    """``torch.load(path, weights_only=True)`` with ``allowed`` globals; bad files raise an
    XresError naming ``what`` the file should be. Nothing in the file is executed."""
    import torch

    path = Path(path)
    try:
        with torch.serialization.safe_globals(list(allowed)):
            return torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as exc:
        found = re.search(r"GLOBAL ([\w.]+)", str(exc))
        needs = f" ({found.group(1)})" if found else ""
        raise XresError(
            f"{path} is not {what}: it needs code beyond tensors{needs}, which xres never executes"
        ) from None
    except (
        RuntimeError,
        EOFError,
        zipfile.BadZipFile,
        ValueError,
        OSError,
        TypeError,
        KeyError,
        AttributeError,
        IndexError,
    ) as exc:
        raise XresError(
            f"{path} is not {what} (damaged or truncated: {_first_line(exc)})"
        ) from None


_UNSAFE_ADVICE = re.compile(r"weights_only", re.IGNORECASE)


def _first_line(exc: BaseException) -> str:
    """The first line of an error, or its type; never torch's advice to drop weights_only."""
    lines = [line.strip() for line in str(exc).strip().splitlines() if line.strip()]
    first = lines[0] if lines else type(exc).__name__
    if _UNSAFE_ADVICE.search(first) or "can still be loaded" in first:
        return type(exc).__name__
    return first[:200]
