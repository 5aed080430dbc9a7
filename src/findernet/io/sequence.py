"""A KITTI-layout sequence folder (docs/sequence-format.md) with lazy scans and ground-truth sensor poses."""

from __future__ import annotations

import re
import warnings
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np

from findernet.errors import SequenceError
from findernet.io.registry import read_scan, supported_extensions

SCAN_DIRS = ("velodyne",)
GRAVITY_FILE = "gravity.txt"  # optional: per scan, the IMU's up direction in the sensor frame
FRAME_NUMBER = re.compile(r"[0-9]{1,18}")  # a scan's file stem: its frame number (fits an int64)
ROTATION_TOLERANCE = 1e-3  # max |R^T R - I| of a rotation: KITTI's 6-digit poses are within 3e-7, 4 decimals pass
LISTED = 6  # offending file names quoted in an error


def _some(names: list[str]) -> str:
    """The first LISTED names, comma-separated, with how many more there are."""
    more = f" and {len(names) - LISTED} more" if len(names) > LISTED else ""
    return ", ".join(names[:LISTED]) + more


def _read_numbers(path: Path, ndmin: int, what: str) -> np.ndarray:
    """np.loadtxt that reports an empty or non-numeric file as a SequenceError."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # loadtxt warns on an empty file; reported below
            rows = np.loadtxt(path, dtype=np.float64, ndmin=ndmin)
    except (ValueError, UnicodeDecodeError) as exc:
        raise SequenceError(f"{path}: not {what} ({exc})") from exc
    if rows.size == 0:
        raise SequenceError(f"{path}: empty; expected {what}")
    return rows


def _rotation_fault(rotations: np.ndarray) -> tuple[int, str] | None:
    """Index and problem of the first of K x 3 x 3 finite rotations that is not orthonormal (det +1)."""
    errors = np.abs(np.einsum("kji,kjl->kil", rotations, rotations) - np.eye(3)).max(axis=(1, 2))
    determinants = np.linalg.det(rotations)
    bad = np.flatnonzero((errors > ROTATION_TOLERANCE) | (determinants < 0))
    if not bad.size:
        return None
    k = int(bad[0])
    if errors[k] > ROTATION_TOLERANCE:
        return k, f"rotation is not orthonormal (max |R^T R - I| = {errors[k]:.3g}, tolerance {ROTATION_TOLERANCE:g})"
    return k, f"rotation is a reflection (determinant {determinants[k]:.3f})"


def _read_matrices(path: Path) -> np.ndarray:
    """Read lines of 12 floats (3 x 4 row-major [R|t]) into K x 4 x 4 matrices, each a rigid motion."""
    rows = _read_numbers(path, ndmin=2, what="a pose file of 12 numbers per line")
    if rows.shape[1] != 12:
        raise SequenceError(f"{path}: expected 12 numbers per line, got {rows.shape[1]}")
    finite = np.isfinite(rows).all(axis=1)
    if not finite.all():
        raise SequenceError(f"{path} line {np.argmin(finite) + 1}: contains NaN or Inf")
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    poses[:, :3, :4] = rows.reshape(-1, 3, 4)
    fault = _rotation_fault(poses[:, :3, :3])
    if fault is not None:
        raise SequenceError(f"{path} line {fault[0] + 1}: {fault[1]}")
    return poses


def _read_times(path: Path) -> np.ndarray:
    """One finite time per line, strictly increasing (scan order is time order)."""
    times = _read_numbers(path, ndmin=1, what="one time in seconds per line")
    if times.ndim != 1:
        raise SequenceError(f"{path}: expected one number per line, got {times.shape[1]}")
    finite = np.isfinite(times)
    if not finite.all():
        raise SequenceError(f"{path} line {np.argmin(finite) + 1}: not a finite time ({times[np.argmin(finite)]})")
    steps = np.diff(times)
    if np.any(steps <= 0):
        line = int(np.argmax(steps <= 0)) + 2
        raise SequenceError(
            f"{path} line {line}: {float(times[line - 1])!r} s is not later than line {line - 1} "
            f"({float(times[line - 2])!r} s); times must increase strictly"
        )
    return times


def _read_gravity(path: Path) -> np.ndarray:
    """One up direction per line (3 finite numbers, not all zero: e.g. an accelerometer at rest), as unit rows."""
    rows = _read_numbers(path, ndmin=2, what="3 numbers per line (the up direction in the sensor frame)")
    if rows.shape[1] != 3:
        raise SequenceError(f"{path}: expected 3 numbers per line (gx gy gz), got {rows.shape[1]}")
    norms = np.linalg.norm(rows, axis=1)
    bad = ~(np.isfinite(rows).all(axis=1) & (norms > 1e-9))
    if bad.any():
        raise SequenceError(f"{path} line {np.argmax(bad) + 1}: not a finite, non-zero vector")
    return rows / norms[:, None]


def _lines_for(path: Path, rows: np.ndarray, scan_paths: list[Path], frame_ids: np.ndarray) -> np.ndarray:
    """The rows of a poses or times file for the scans: line k + 1 holds frame number k (docs/sequence-format.md)."""
    last = int(frame_ids[-1])
    if last >= len(rows):
        hint = (
            f"; {len(rows)} is the number of scans, but lines go by frame number, not by file"
            if len(rows) == len(scan_paths)
            else ""
        )
        lines = f"{len(rows)} line{'' if len(rows) == 1 else 's'}"
        raise SequenceError(
            f"{path}: {lines} but scan {scan_paths[-1].name} is frame {last}, which needs line {last + 1}{hint}"
        )
    return rows[frame_ids]


def scan_files(scan_dir: Path) -> tuple[np.ndarray, list[Path]]:
    """The scans of ``scan_dir`` sorted by frame number, with the numbers; ambiguous names are a SequenceError.

    Every file in a supported format (hidden files aside) must be named by its frame number, all
    zero-padded to one width w (w = 1: unpadded); a number longer than w is written in full.
    Non-numeric names, two files of one number (``7.bin`` and ``007.pcd``) and mixed widths
    (``9.bin``, ``10.bin``, ``011.bin``) are errors naming the files: name order and number order
    would otherwise disagree silently.
    """
    exts = set(supported_extensions())
    candidates = [p for p in scan_dir.iterdir() if p.suffix.lower() in exts and not p.name.startswith(".")]
    if not candidates:
        raise SequenceError(f"{scan_dir}: no scans ({', '.join(sorted(exts))} files named 000000.bin ...)")
    unnamed = sorted(p.name for p in candidates if not FRAME_NUMBER.fullmatch(p.stem))
    if unnamed:
        raise SequenceError(f"{scan_dir}: scan names must be frame numbers (000123.bin); not numbers: {_some(unnamed)}")
    scans = sorted(candidates, key=lambda p: (int(p.stem), p.name))
    frame_ids = np.array([int(p.stem) for p in scans], dtype=np.int64)
    repeated = np.flatnonzero(np.diff(frame_ids) == 0)
    if repeated.size:
        shared = sorted({scans[k].name for k in repeated} | {scans[k + 1].name for k in repeated})
        raise SequenceError(f"{scan_dir}: several scans share a frame number: {_some(shared)}")
    width = max([len(p.stem) for p in scans if p.stem.startswith("0")] or [1])
    misfits = [p.name for p in scans if p.stem != f"{int(p.stem):0{width}d}"]
    if misfits:
        padded = next(p.name for p in scans if len(p.stem) == width and p.stem.startswith("0"))
        raise SequenceError(
            f"{scan_dir}: scan names mix zero-padding widths: {_some(misfits)} not padded to "
            f"{width} digits like {padded}; name every scan by its frame number at one width"
        )
    return frame_ids, scans


def read_calib_tr(path: Path) -> np.ndarray:
    """The ``Tr:`` line of a KITTI calib.txt as a 4 x 4 matrix (sensor -> pose frame)."""
    for line in path.read_text(errors="replace").splitlines():
        if line.startswith("Tr:"):
            values = line[3:].split()
            try:
                numbers = np.array([float(v) for v in values])
            except ValueError as exc:
                raise SequenceError(f"{path}: Tr line is not numeric") from exc
            if numbers.size != 12:
                raise SequenceError(f"{path}: Tr line has {numbers.size} numbers, expected 12")
            if not np.all(np.isfinite(numbers)):
                raise SequenceError(f"{path}: Tr line contains NaN or Inf")
            tr = np.eye(4)
            tr[:3, :4] = numbers.reshape(3, 4)
            fault = _rotation_fault(tr[None, :3, :3])
            if fault is not None:
                raise SequenceError(f"{path}: Tr line: {fault[1]}")
            return tr
    raise SequenceError(f"{path}: no 'Tr:' line")


def write_poses(path, poses: np.ndarray) -> None:
    """Write K x 4 x 4 poses as KITTI lines of 12 floats."""
    np.savetxt(path, np.asarray(poses)[:, :3, :4].reshape(-1, 12), fmt="%.9e")


@dataclass
class Sequence:
    """A KITTI-layout folder; scans are read on access, ``poses[k]`` is the sensor pose of ``scan(k)`` (P_i . Tr).

    Scans are in frame-number order: each is named by its frame number, zero-padded to one width
    (``000123.bin``; unpadded ``0.bin … 119.bin`` too), gaps allowed (see ``scan_files``). Line k + 1
    of poses.txt and times.txt holds frame number k, so those files need a line for the highest
    frame number; more lines are fine (a part of a longer drive). The optional gravity.txt goes by the same
    lines: an IMU's up direction in the scan's sensor frame, which levelling then trusts over walls (see
    ``findernet.canonical``). Poses must be rigid motions: finite,
    rotation orthonormal within ROTATION_TOLERANCE (max |R^T R - I|) with determinant +1, as must
    calib.txt's Tr; times finite and strictly increasing. Every violation is a SequenceError naming
    the file and its line.
    """

    root: Path
    frame_ids: np.ndarray  # file number of each scan = its line in poses.txt / times.txt
    scan_paths: list[Path]
    poses: np.ndarray | None  # K x 4 x 4 sensor poses, or None when the folder has no poses
    times: np.ndarray | None
    tr: np.ndarray = field(default_factory=lambda: np.eye(4))
    gravity: np.ndarray | None = None  # K x 3 unit up directions in each scan's sensor frame (gravity.txt)

    @classmethod
    def open(cls, root, poses_file=None) -> Sequence:
        root = Path(root)
        if not root.is_dir():
            raise SequenceError(f"{root}: not a folder")
        scan_dir = root / "velodyne"
        if not scan_dir.is_dir():
            raise SequenceError(f"{root}: no velodyne/ folder of scans (KITTI layout, docs/sequence-format.md)")
        frame_ids, scan_paths = scan_files(scan_dir)
        tr = read_calib_tr(root / "calib.txt") if (root / "calib.txt").is_file() else np.eye(4)
        pose_path = Path(poses_file) if poses_file else cls._find_poses(root)
        poses = None
        if pose_path is not None:
            poses = _lines_for(pose_path, _read_matrices(pose_path), scan_paths, frame_ids) @ tr
        times = None
        if (root / "times.txt").is_file():
            times = _lines_for(root / "times.txt", _read_times(root / "times.txt"), scan_paths, frame_ids)
        gravity = None
        if (root / GRAVITY_FILE).is_file():
            gravity = _lines_for(root / GRAVITY_FILE, _read_gravity(root / GRAVITY_FILE), scan_paths, frame_ids)
        return cls(root, frame_ids, scan_paths, poses, times, tr, gravity)

    @staticmethod
    def _find_poses(root: Path) -> Path | None:
        if (root / "poses.txt").is_file():
            return root / "poses.txt"
        pose_dir = root / "poses"
        if pose_dir.is_dir():
            candidates = sorted(pose_dir.glob("*.txt"))
            name = root.name[-2:] if root.name[-2:].isdigit() else "00"
            preferred = pose_dir / f"{name}.txt"
            if preferred.is_file():
                return preferred
            if candidates:
                return candidates[0]
        return None

    def __len__(self) -> int:
        return len(self.scan_paths)

    def scan(self, k: int) -> np.ndarray:
        return read_scan(self.scan_paths[k])

    def __iter__(self):
        return (self.scan(k) for k in range(len(self)))

    def require_poses(self) -> np.ndarray:
        """The K x 4 x 4 sensor poses, or a SequenceError when the folder has none."""
        if self.poses is None:
            raise SequenceError(f"{self.root}: no poses.txt (or poses/NN.txt); ground truth is needed here")
        return self.poses

    @cached_property
    def positions(self) -> np.ndarray:
        return self.require_poses()[:, :3, 3]
