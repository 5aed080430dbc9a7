"""A KITTI-layout sequence folder (SPEC section 2) with lazy scans and ground-truth sensor poses."""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np

from findernet.errors import SequenceError

SCAN_DIRS = ("velodyne",)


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


def _read_matrices(path: Path) -> np.ndarray:
    """Read lines of 12 floats (3 x 4 row-major) into K x 4 x 4 homogeneous matrices."""
    rows = _read_numbers(path, ndmin=2, what="a pose file of 12 numbers per line")
    if rows.shape[1] != 12:
        raise SequenceError(f"{path}: expected 12 numbers per line, got {rows.shape[1]}")
    if not np.all(np.isfinite(rows)):
        raise SequenceError(f"{path}: contains NaN or Inf")
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    poses[:, :3, :4] = rows.reshape(-1, 3, 4)
    return poses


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
            tr = np.eye(4)
            tr[:3, :4] = numbers.reshape(3, 4)
            return tr
    raise SequenceError(f"{path}: no 'Tr:' line")


def write_poses(path, poses: np.ndarray) -> None:
    """Write K x 4 x 4 poses as KITTI lines of 12 floats."""
    np.savetxt(path, np.asarray(poses)[:, :3, :4].reshape(-1, 12), fmt="%.9e")


@dataclass
class Sequence:
    """Scans are read on access; ``poses[k]`` is the sensor pose of ``scan(k)`` (P_i . Tr)."""

    root: Path
    frame_ids: np.ndarray  # file number of each scan = its line in poses.txt / times.txt
    scan_paths: list[Path]
    poses: np.ndarray | None  # K x 4 x 4 sensor poses, or None when the folder has no poses
    times: np.ndarray | None
    tr: np.ndarray = field(default_factory=lambda: np.eye(4))

    @classmethod
    def open(cls, root, poses_file=None) -> Sequence:
        root = Path(root)
        if not root.is_dir():
            raise SequenceError(f"{root}: not a folder")
        scan_dir = root / "velodyne"
        if not scan_dir.is_dir():
            raise SequenceError(f"{root}: no velodyne/ folder of scans (KITTI layout, SPEC section 2)")
        from findernet.io import supported_extensions

        exts = set(supported_extensions())
        scan_paths = sorted(p for p in scan_dir.iterdir() if p.suffix.lower() in exts and p.stem.isdigit())
        if not scan_paths:
            raise SequenceError(f"{scan_dir}: no scans with numeric names (000000.bin ...)")
        frame_ids = np.array([int(p.stem) for p in scan_paths])
        if len(np.unique(frame_ids)) != len(frame_ids):
            names = [p.name for p in scan_paths if np.count_nonzero(frame_ids == int(p.stem)) > 1]
            raise SequenceError(f"{scan_dir}: several scans share a frame number: {', '.join(names[:6])}")
        tr = read_calib_tr(root / "calib.txt") if (root / "calib.txt").is_file() else np.eye(4)
        pose_path = Path(poses_file) if poses_file else cls._find_poses(root)
        poses = None
        if pose_path is not None:
            all_poses = _read_matrices(pose_path)
            if frame_ids.max() >= len(all_poses):
                raise SequenceError(f"{pose_path}: {len(all_poses)} poses but scan {frame_ids.max():06d} "
                                    f"needs line {frame_ids.max()}")
            poses = all_poses[frame_ids] @ tr
        times = None
        if (root / "times.txt").is_file():
            all_times = _read_numbers(root / "times.txt", ndmin=1, what="one time in seconds per line")
            if all_times.ndim != 1 or not np.all(np.isfinite(all_times)):
                raise SequenceError(f"{root / 'times.txt'}: expected one finite number per line")
            if frame_ids.max() >= len(all_times):
                raise SequenceError(f"{root / 'times.txt'}: too few lines for scan {frame_ids.max():06d}")
            times = all_times[frame_ids]
        return cls(root, frame_ids, scan_paths, poses, times, tr)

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
        from findernet.io import read_scan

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
