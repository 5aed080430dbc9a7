"""NumPy ``.npy`` / ``.npz`` clouds, loaded without pickle.

The array is N x 3 or N x 4 (any real dtype), or a structured array with fields x, y, z and
optionally intensity / i / reflectance.  An ``.npz`` must hold a ``points`` array or exactly one
array.  Each array's header is checked against the bytes actually present before anything is
allocated, so a corrupt shape cannot ask for terabytes.
"""

from __future__ import annotations

import lzma
import tokenize
import warnings
import zipfile
import zlib
from pathlib import Path

import numpy as np

from findernet.errors import ScanReadError
from findernet.io.registry import register_reader

INTENSITY_NAMES = ("intensity", "i", "reflectance")


def _read_npy_stream(path, stream, available: int, what: str) -> np.ndarray:
    """Read one .npy array from ``stream`` holding ``available`` bytes; ScanReadError if inconsistent."""
    fmt = np.lib.format
    try:
        version = fmt.read_magic(stream)
        if version not in ((1, 0), (2, 0), (3, 0)):
            raise ScanReadError(path, f"{what}: unsupported .npy format version {version}")
        with warnings.catch_warnings():  # numpy warns while it repairs old or odd header literals
            warnings.simplefilter("ignore", (UserWarning, DeprecationWarning, SyntaxWarning))
            if version == (1, 0):
                shape, fortran, dtype = fmt.read_array_header_1_0(stream)
            else:
                shape, fortran, dtype = fmt.read_array_header_2_0(stream)
    except (ValueError, SyntaxError, TypeError, RecursionError, tokenize.TokenError) as exc:
        # numpy parses the header as a Python literal, so a corrupt one can fail in any of these ways
        raise ScanReadError(path, f"{what}: not a valid .npy array header ({type(exc).__name__})") from None
    if dtype.hasobject:
        raise ScanReadError(path, f"{what}: holds Python objects, which are never unpickled")
    count = int(np.prod(shape, dtype=object))
    needed = count * dtype.itemsize
    have = available - stream.tell()
    if needed != have:
        raise ScanReadError(
            path, f"{what}: header declares shape {shape} of {dtype} = {needed} bytes, file holds {have}"
        )
    array = np.frombuffer(stream.read(needed), dtype=dtype, count=count)
    return array.reshape(shape, order="F" if fortran else "C")


def _to_points(path, array: np.ndarray, what: str) -> np.ndarray:
    if array.dtype.names:
        lowered = {name.lower(): name for name in array.dtype.names}
        missing = [axis for axis in "xyz" if axis not in lowered]
        if missing:
            raise ScanReadError(
                path,
                f"{what}: structured array lacks field {', '.join(missing)} (fields {', '.join(array.dtype.names)})",
            )
        names = [lowered[axis] for axis in "xyz"]
        names += [lowered[n] for n in INTENSITY_NAMES if n in lowered][:1]
        columns = []
        for name in names:
            column = array[name]
            if column.shape != array.shape or column.dtype.kind not in "biuf":
                raise ScanReadError(path, f"{what}: field {name!r} is not a real scalar")
            columns.append(column.reshape(-1))
        array = np.stack(columns, axis=1)
    if array.dtype.kind not in "biuf":
        raise ScanReadError(path, f"{what}: dtype {array.dtype} is not a real number type")
    if array.ndim != 2 or array.shape[1] not in (3, 4):
        raise ScanReadError(path, f"{what}: expected an N x 3 or N x 4 array, got shape {array.shape}")
    with np.errstate(over="ignore", invalid="ignore"):
        return array.astype(np.float32)


@register_reader(".npy")
def read_npy(path: Path) -> np.ndarray:
    with open(path, "rb") as stream:
        array = _read_npy_stream(path, stream, Path(path).stat().st_size, ".npy")
    return _to_points(path, array, ".npy")


@register_reader(".npz")
def read_npz(path: Path) -> np.ndarray:
    try:
        with zipfile.ZipFile(path) as archive:
            members = {info.filename.removesuffix(".npy"): info for info in archive.infolist()}
            if "points" in members:
                key = "points"
            elif len(members) == 1:
                key = next(iter(members))
            else:
                raise ScanReadError(
                    path,
                    f".npz has no 'points' array and {len(members)} arrays "
                    f"({', '.join(sorted(members)) or 'none'}); which one is the cloud?",
                )
            info = members[key]
            with archive.open(info) as stream:
                array = _read_npy_stream(path, stream, info.file_size, f".npz array {key!r}")
    except (
        zipfile.BadZipFile,
        zipfile.LargeZipFile,
        zlib.error,
        lzma.LZMAError,
        EOFError,
        OSError,
        NotImplementedError,
        RuntimeError,
    ) as exc:
        raise ScanReadError(path, f"not a readable .npz archive ({type(exc).__name__}: {exc})") from None
    return _to_points(path, array, f".npz array {key!r}")
