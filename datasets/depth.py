"""Depth images to clouds (pinhole back-projection, OpenCV camera frame: x right, y down, z forward).

``depth_scale`` is **depth units per metre** (as Open3D's): TUM RGB-D PNGs use 5000 (a value of 5000 is 1 m);
millimetre PNGs use 1000. BOP stores ``depth_mm = value * bop_depth_scale``, so its units per metre are
``1000 / bop_depth_scale`` (see :mod:`datasets.bop`). A depth of 0 means "no reading": such pixels are left out
(not counted as NaN). NaN/inf depths (float images) are dropped and counted with a NonFiniteWarning.
"""

from __future__ import annotations

import os
import struct
from pathlib import Path

import numpy as np

from ._common import check_decoded_bytes, check_input_file, check_points_limit, drop_nonfinite
from .errors import CorruptFileError, EmptyCloudError, ShapeError
from .types import Cloud, Intrinsics

__all__ = ["depth_to_cloud", "read_depth_png", "read_rgb_png", "TUM_DEPTH_SCALE"]

#: TUM RGB-D depth PNG units per metre.
TUM_DEPTH_SCALE = 5000.0


_PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
#: Samples per pixel of each PNG colour type (grey, RGB, palette, grey + alpha, RGBA).
_PNG_CHANNELS = {0: 1, 2: 3, 3: 1, 4: 2, 6: 4}


def _png_header(p: Path) -> tuple[int, int, int, int] | None:
    """(width, height, bit depth, samples per pixel) from a PNG's IHDR chunk; None when the file is not a PNG."""
    with open(p, "rb") as f:
        head = f.read(29)
    if head[:8] != _PNG_MAGIC:
        return None
    if len(head) < 29 or head[12:16] != b"IHDR":
        raise CorruptFileError(f"{p}: PNG without an IHDR header chunk (truncated or damaged)")
    w, h, depth, colour = struct.unpack(">IIBB", head[16:26])
    if colour not in _PNG_CHANNELS or depth not in (1, 2, 4, 8, 16):
        raise CorruptFileError(f"{p}: PNG header has colour type {colour} and bit depth {depth}, not a valid pair")
    return int(w), int(h), int(depth), _PNG_CHANNELS[colour]


def _check_png_size(
    p: Path, max_pixels: int | None, max_decoded_mb: float | None, *, channels_out: int | None = None
) -> bool:
    """Refuse a PNG whose header declares more pixels than the point limit or more decoded bytes than the
    decoded-bytes limit, before decoding it (no decompression bomb). ``channels_out`` is the number of
    channels the decoder will produce (3 for colour), else the PNG's own. Returns whether ``p`` is a PNG."""
    hdr = _png_header(p)
    if hdr is None:
        return False
    w, h, depth, channels = hdr
    check_points_limit(p, w * h, max_pixels)
    nbytes = w * h * (channels_out or channels) * (2 if depth == 16 else 1)
    check_decoded_bytes(p, nbytes, f"PNG image of {w}x{h} pixels", max_decoded_mb)
    return True


def read_depth_png(
    path: str | os.PathLike, *, max_pixels: int | None = None, max_decoded_mb: float | None = None
) -> np.ndarray:
    """A single-channel 16-bit (or 8-bit) depth PNG as an (H, W) array of its raw values (uint16/uint8).

    ``max_pixels`` (default: the 50 million point limit) and ``max_decoded_mb`` (default 4096 MB,
    ``datasets.max_decoded_mb``) refuse absurd image sizes from the PNG header, before decoding.
    """
    import cv2

    p = check_input_file(path)
    if not _check_png_size(p, max_pixels, max_decoded_mb):
        # Only a PNG's header can be checked before decoding; other image formats are not depth PNGs.
        raise CorruptFileError(f"{p}: not a PNG file (no PNG signature); depth images are 16-bit PNGs")
    img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise CorruptFileError(f"{p}: not a readable image (truncated or not a PNG)")
    if img.ndim != 2:
        raise ShapeError(f"{p}: a depth image must have one channel, got shape {img.shape} (is this the colour image?)")
    if img.dtype not in (np.uint16, np.uint8):
        raise ShapeError(f"{p}: unexpected depth dtype {img.dtype}")
    return img


def read_rgb_png(path: str | os.PathLike, *, max_decoded_mb: float | None = None) -> np.ndarray:
    """A colour image as (H, W, 3) uint8 RGB (OpenCV reads BGR; we convert).

    A PNG's declared size is checked before decoding; other formats (BOP ships JPEG colour images in some
    datasets) rely on OpenCV's own limit of 2^30 pixels.
    """
    import cv2

    p = check_input_file(path)
    _check_png_size(p, None, max_decoded_mb, channels_out=3)
    img = cv2.imread(str(p), cv2.IMREAD_COLOR)
    if img is None:
        raise CorruptFileError(f"{p}: not a readable image (truncated or not an image file)")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def depth_to_cloud(
    depth: np.ndarray | str | os.PathLike,
    intrinsics: Intrinsics,
    depth_scale: float = TUM_DEPTH_SCALE,
    *,
    rgb: np.ndarray | str | os.PathLike | None = None,
    max_depth_m: float | None = None,
    frame: str = "cam",
    source: str | None = None,
    allow_empty: bool = False,
) -> Cloud:
    """Back-project a depth image into a cloud in the camera frame.

    Parameters
    ----------
    depth : (H, W) array of raw depth values (any numeric dtype) or the path of a single-channel PNG.
    intrinsics : the camera (:class:`datasets.Camera`, pixels); width/height must match the image. With distortion,
        each pixel's ray goes through its undistorted image point. It becomes the cloud's ``camera``.
    depth_scale : depth units per metre (TUM 5000, millimetres 1000, metres 1).
    rgb : optional (H, W, 3) uint8 RGB image (or its path) giving the ``rgb`` field.
    max_depth_m : leave out points farther than this (metres).

    Returns
    -------
    Cloud: points (M, 3) float64 metres in ``frame`` for the M pixels with a valid depth, ``organized_shape``
    (H, W) and ``organized_index`` (M,) = v * W + u, ``rgb`` (M, 3) uint8 when given.
    """
    src = source or (str(depth) if isinstance(depth, (str, os.PathLike)) else "depth image")
    d = read_depth_png(depth) if isinstance(depth, (str, os.PathLike)) else np.asarray(depth)
    if d.ndim != 2:
        raise ShapeError(f"{src}: depth must have shape (H, W), got {d.shape}")
    if d.dtype.kind not in "fiu":
        raise ShapeError(f"{src}: depth must be numeric, got dtype {d.dtype}")
    h, w = d.shape
    if (intrinsics.width, intrinsics.height) != (w, h):
        raise ShapeError(
            f"{src}: depth image is {w}x{h} but the intrinsics are for {intrinsics.width}x{intrinsics.height}"
        )
    if not (np.isfinite(depth_scale) and depth_scale > 0):
        raise ShapeError(f"{src}: depth_scale must be a positive number of units per metre, got {depth_scale}")
    if not all(np.isfinite(v) and v > 0 for v in (intrinsics.fx, intrinsics.fy)):
        raise ShapeError(f"{src}: focal lengths must be positive, got fx={intrinsics.fx}, fy={intrinsics.fy}")
    colour = None
    if rgb is not None:
        colour = read_rgb_png(rgb) if isinstance(rgb, (str, os.PathLike)) else np.asarray(rgb)
        if colour.shape != (h, w, 3):
            raise ShapeError(f"{src}: rgb image has shape {colour.shape}, expected ({h}, {w}, 3)")
        colour = colour.astype(np.uint8, copy=False)

    z = d.astype(np.float64).reshape(-1) / float(depth_scale)
    # Zero / negative depth is "no reading"; NaN/inf go through the non-finite path so they are counted.
    valid = ~(z <= 0)
    if max_depth_m is not None:
        valid &= ~(z > max_depth_m)
    idx = np.flatnonzero(valid)
    u = (idx % w).astype(np.float64)
    v = (idx // w).astype(np.float64)
    zz = z[idx]
    if intrinsics.has_distortion:  # each pixel's ray through the undistorted image point
        xy = intrinsics.normalize(np.stack([u, v], axis=1))
        pts = np.stack([xy[:, 0] * zz, xy[:, 1] * zz, zz], axis=1)
    else:
        pts = np.stack([(u - intrinsics.cx) * zz / intrinsics.fx, (v - intrinsics.cy) * zz / intrinsics.fy, zz], axis=1)
    fields: dict[str, np.ndarray] = {"organized_index__": idx.astype(np.int64)}
    if colour is not None:
        fields["rgb"] = colour.reshape(-1, 3)[idx]
    pts, fields, _, n_bad = drop_nonfinite(pts, fields, source=src)
    org_index = fields.pop("organized_index__")
    if len(pts) == 0 and not allow_empty:
        raise EmptyCloudError(f"{src}: no pixel has a valid depth")
    return Cloud(pts, fields, frame, src, n_bad, (h, w), org_index, intrinsics)
