"""``.npy`` streams and ``.npz`` members read with every declared size checked before any data is read.

An ``.npy`` header declares a dtype and a shape; a zip directory declares each member's decoded size. Both are
checked (object dtypes refused, the point limit, the decoded-bytes limit, and header size == data size exactly)
before one byte of array data is decompressed, and a member is then decoded in 16 MB pieces straight into its
array, so reading an archive needs about the size of the arrays it returns.
"""

from __future__ import annotations

import math
import zipfile
from collections.abc import Callable
from pathlib import Path
from typing import IO

import numpy as np

from ._common import check_decoded_bytes, check_points_limit
from .errors import CorruptFileError, ShapeError, TooLargeError

__all__ = ["npy_header", "check_npy", "NpzArchive"]

_PIECE = 1 << 24


def npy_header(path: Path, f: IO[bytes], what: str) -> tuple[tuple[int, ...], bool, np.dtype]:
    """The (shape, fortran_order, dtype) of the ``.npy`` stream at ``f``'s position; ``f`` is left at the data."""
    try:
        version = np.lib.format.read_magic(f)
        if version == (1, 0):
            shape, fortran, dtype = np.lib.format.read_array_header_1_0(f)
        else:
            shape, fortran, dtype = np.lib.format.read_array_header_2_0(f)
    except Exception as e:  # numpy raises ValueError, SyntaxError, EOFError... on a damaged header
        raise CorruptFileError(f"{path}: {what} is not a valid .npy array ({e})") from None
    return tuple(int(s) for s in shape), bool(fortran), dtype


def check_npy(
    path: Path,
    shape: tuple[int, ...],
    dtype: np.dtype,
    have: int,
    what: str,
    *,
    max_points: int | None,
    points: bool = True,
    unit: str = "points",
    setting: str = "datasets.max_points",
) -> int:
    """Check an ``.npy`` header before reading its data; returns the data size in bytes.

    Refuses Python objects (:class:`CorruptFileError`), more than ``max_points`` points (the first dimension, or
    H x W of an (H, W, C) array, when ``points``; :class:`TooLargeError`), and data of another length than
    ``have`` bytes (:class:`CorruptFileError`: truncated, or bytes beyond the declared shape).
    """
    if dtype.hasobject:
        raise CorruptFileError(f"{path}: {what} holds Python objects (pickled data is refused)")
    if points:
        n = shape[0] if shape else 1
        if len(shape) == 3:
            n = shape[0] * shape[1]
        check_points_limit(path, n, max_points, unit=unit, setting=setting)
    # Python integers: a product of declared dimensions must not wrap around as int64 would.
    need = math.prod(shape) * dtype.itemsize
    if have < need:
        raise CorruptFileError(f"{path}: {what} truncated: shape {shape} needs {need} bytes, found {have}")
    if have > need:
        raise CorruptFileError(
            f"{path}: {what} holds {have} bytes of data, but its header declares shape {shape} of {dtype} "
            f"({need} bytes)"
        )
    return need


class NpzArchive:
    """An ``.npz`` archive whose members are read one at a time, each checked before it is decompressed.

    ``names`` maps each array name (the member name without ``.npy``) to its zip entry. Use as a context manager.
    """

    def __init__(self, path: Path, *, max_decoded_mb: float | None = None) -> None:
        self.path = path
        self.max_decoded_mb = max_decoded_mb
        try:
            self._zf = zipfile.ZipFile(path)
            infos = self._zf.infolist()
        except Exception as e:  # zipfile raises BadZipFile, OSError, NotImplementedError, ... on damaged archives
            raise CorruptFileError(f"{path}: not a valid .npz archive ({e})") from None
        self.names = {m.filename[:-4] if m.filename.endswith(".npy") else m.filename: m for m in infos}
        # Several members may decode to one large total: the limit holds for their sum as for each one.
        try:
            check_decoded_bytes(path, sum(m.file_size for m in infos), "the archive", max_decoded_mb)
        except TooLargeError:
            self._zf.close()
            raise

    def __enter__(self) -> NpzArchive:
        return self

    def __exit__(self, *exc) -> None:
        self._zf.close()

    def load(
        self,
        name: str,
        *,
        max_points: int | None = None,
        points: bool = True,
        expect: Callable[[tuple[int, ...], np.dtype], None] | None = None,
        **limit_names: str,
    ) -> np.ndarray:
        """The array ``name``, after checking its zip entry's decoded size and its ``.npy`` header
        (``points``, ``max_points`` and ``limit_names`` (``unit``, ``setting``) as in :func:`check_npy`).
        ``expect(shape, dtype)`` may refuse the declared shape too, before any data is decompressed."""
        m = self.names[name]
        what = f"array '{name}'"
        check_decoded_bytes(self.path, m.file_size, what, self.max_decoded_mb)
        try:
            with self._zf.open(m) as fh:
                shape, fortran, dtype = npy_header(self.path, fh, what)
                if expect is not None:
                    expect(shape, dtype)
                need = check_npy(
                    self.path,
                    shape,
                    dtype,
                    m.file_size - fh.tell(),
                    what,
                    max_points=max_points,
                    points=points,
                    **limit_names,
                )
                out = np.empty(math.prod(shape), dtype=dtype)
                buf = out.view(np.uint8) if need else None
                off = 0
                while off < need:
                    piece = fh.read(min(_PIECE, need - off))
                    if not piece:
                        raise CorruptFileError(f"{self.path}: {what} truncated: {need} bytes declared, {off} found")
                    buf[off : off + len(piece)] = np.frombuffer(piece, np.uint8)  # type: ignore[index]
                    off += len(piece)
                fh.read(1)  # reaching the end makes zipfile compare the CRC
        except (CorruptFileError, ShapeError):
            raise
        except Exception as e:  # damaged members: BadZipFile, zlib.error, NotImplementedError, EOFError...
            raise CorruptFileError(f"{self.path}: {what} is corrupt ({type(e).__name__}: {e})") from None
        return out.reshape(shape[::-1]).transpose() if fortran else out.reshape(shape)
