"""The reader registry: one reader per file extension, each returning float32 N x 4 (x, y, z, intensity).

``read_scan`` picks the reader by extension and checks what it returns; reader modules register themselves with
``register_reader`` when ``findernet.io`` imports them.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from pathlib import Path
from typing import NamedTuple

import numpy as np

from findernet.errors import ScanReadError, UnsupportedFormatError

logger = logging.getLogger(__name__)
Reader = Callable[[Path], np.ndarray]
_READERS: dict[str, Reader] = {}


def register_reader(*extensions: str):
    """Decorator: register ``fn(path) -> N x 4 float32`` for the given lower-case extensions."""

    def wrap(fn: Reader) -> Reader:
        for ext in extensions:
            _READERS[ext.lower()] = fn
        return fn

    return wrap


def supported_extensions() -> list[str]:
    return sorted(_READERS)


class ScanReadResult(NamedTuple):
    """A scan with the number of NaN/Inf rows that were dropped from it."""

    points: np.ndarray
    dropped: int


def read_scan(path, *, return_dropped: bool = False):
    """Read one scan by extension as float32 N x 4, dropping (and logging) rows with NaN or Inf.

    With ``return_dropped=True`` returns ``ScanReadResult(points, dropped)``.  Any problem with the
    file raises ScanReadError naming the file and the problem.
    """
    path = Path(path)
    reader = _READERS.get(path.suffix.lower())
    if reader is None:
        raise UnsupportedFormatError(
            path, f"unknown extension {path.suffix!r}; supported: {', '.join(supported_extensions())}"
        )
    if not path.is_file():
        raise ScanReadError(path, "no such file" if not path.exists() else "not a regular file")
    if path.stat().st_size == 0:
        raise ScanReadError(path, "empty file (0 bytes)")
    try:
        points = reader(path)
    except ScanReadError:
        raise
    except (ValueError, OSError, EOFError, KeyError, IndexError, TypeError, OverflowError, MemoryError) as exc:
        raise ScanReadError(path, f"malformed file ({type(exc).__name__}: {exc})") from exc
    points = as_xyzi(points, path)
    dropped = 0
    if not np.isfinite(points).all():  # one flat pass; the per-row mask only when something is wrong
        finite = np.isfinite(points).all(axis=1)
        dropped = int(len(points) - np.count_nonzero(finite))
        points = points[finite]
        logger.warning("%s: dropped %d of %d points with NaN or Inf values", path, dropped, len(finite))
    return ScanReadResult(points, dropped) if return_dropped else points


def as_xyzi(points, source="array") -> np.ndarray:
    """Validate and convert an array to contiguous float32 N x 4, adding zero intensity to N x 3."""
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] not in (3, 4):
        raise ScanReadError(source, f"expected an N x 3 or N x 4 array, got shape {points.shape}")
    if points.shape[1] == 3:
        points = np.concatenate([points, np.zeros((len(points), 1), points.dtype)], axis=1)
    with np.errstate(over="ignore", invalid="ignore"):  # out-of-range values become Inf, then dropped
        return np.ascontiguousarray(points, dtype=np.float32)
