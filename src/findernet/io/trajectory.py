"""The user's trajectory files: KITTI (12 numbers per line, 3 x 4 row-major [R|t]) or TUM (``t x y z qx qy qz qw``),
read and checked as a sequence's poses are (the writers, for results, are in ``eval.trajectory``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from findernet.errors import SequenceError
from findernet.geometry import Trajectory, poses_from_quaternions
from findernet.io.sequence import _read_matrices, _read_numbers

TRAJECTORY_FORMATS = {12: "kitti", 8: "tum"}  # numbers per line -> format
QUATERNION_TOLERANCE = 1e-3  # max | |q| - 1 | of a TUM quaternion, the rotation tolerance of io.sequence


def read_trajectory(path) -> Trajectory:
    """A KITTI or TUM trajectory file, told apart by its numbers per line; '#' lines are comments.

    Poses are checked as a sequence's are (finite, rotation orthonormal within io.sequence's tolerance,
    determinant +1; TUM: unit quaternions, strictly increasing times) and their rotations are then
    re-orthonormalized, so 6-digit files give exact rotations. A bad line is a SequenceError naming it.
    """
    path = Path(path)
    if not path.is_file():
        raise SequenceError(f"{path}: no such trajectory file")
    rows = _read_numbers(path, ndmin=2, what="a KITTI (12 numbers per line) or TUM (8 numbers per line) trajectory")
    kind = TRAJECTORY_FORMATS.get(rows.shape[1])
    if kind is None:
        raise SequenceError(
            f"{path}: {rows.shape[1]} numbers per line; a trajectory is KITTI (12: a 3 x 4 [R|t]) "
            "or TUM (8: t x y z qx qy qz qw)"
        )
    if kind == "kitti":
        poses, times = _read_matrices(path), None
    else:
        finite = np.isfinite(rows).all(axis=1)
        if not finite.all():
            raise SequenceError(f"{path} line {np.argmin(finite) + 1}: contains NaN or Inf")
        norms = np.linalg.norm(rows[:, 4:], axis=1)
        bad = np.flatnonzero(np.abs(norms - 1.0) > QUATERNION_TOLERANCE)
        if bad.size:
            raise SequenceError(
                f"{path} line {bad[0] + 1}: quaternion norm {norms[bad[0]]:.6g} is not 1 "
                f"(tolerance {QUATERNION_TOLERANCE:g})"
            )
        times = rows[:, 0]
        late = np.flatnonzero(np.diff(times) <= 0)
        if late.size:
            raise SequenceError(
                f"{path} line {late[0] + 2}: t = {float(times[late[0] + 1])!r} s is not later "
                f"than line {late[0] + 1}; times must increase strictly"
            )
        poses = poses_from_quaternions(rows[:, 1:])
    poses[:, :3, :3] = Rotation.from_matrix(poses[:, :3, :3]).as_matrix()
    return Trajectory(path, kind, poses, times)
