"""Data bundled in the package, so that a fresh clone runs on real scans with no download."""

from importlib.resources import files
from pathlib import Path


def sample_sequence_path() -> Path:
    """The bundled KITTI sample (sequence 00, frames 0-1; CC BY-NC-SA 3.0, see its LICENSE.md)."""
    return Path(str(files("findernet") / "data" / "kitti00_sample"))
