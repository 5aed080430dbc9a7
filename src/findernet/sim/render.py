"""Ray-casting a sequence's scans in a process pool and writing its KITTI-layout folder(s).

One Embree scene per worker and world epoch; every worker writes its scans straight to disk, so memory stays
flat however long the sequence is, and each frame's noise comes from its own generator seeded by (seed,
robot, frame), so the output is byte-identical whatever the number of workers.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from findernet.errors import ConfigError
from findernet.io.kitti import write_kitti_bin
from findernet.io.sequence import GRAVITY_FILE, write_poses
from findernet.sim.postprocess import voxel_downsample
from findernet.sim.raycast import Raycaster
from findernet.sim.sensors import Sensor
from findernet.sim.trajectories import (
    Trajectory,
)
from findernet.sim.worlds import World


@dataclass
class RenderJob:
    """What a worker needs: the world's meshes per epoch and each robot's mounted sensor."""

    meshes: list  # per epoch: (vertices, faces, materials)
    sensors: list  # per robot: the sensor as mounted on its platform
    seed: int
    voxel: float = 0.0  # > 0: voxel-downsample every scan to one point (centroid) per voxel of this size (m)


_WORKER: dict = {}


def init_worker(job: RenderJob) -> None:
    _WORKER["job"] = job
    _WORKER["casters"] = {}


def _caster(epoch: int) -> Raycaster:
    casters = _WORKER["casters"]
    if epoch not in casters:
        job = _WORKER["job"]
        casters[epoch] = Raycaster(*job.meshes[epoch], albedo_seed=job.seed)
    return casters[epoch]


def _render(task) -> tuple[int, int]:
    """Ray-cast frame ``index`` and write it; returns (index, points)."""
    robot, index, pose, previous, epoch, path = task
    job = _WORKER["job"]
    rng = np.random.default_rng([job.seed, robot, index])
    points = _caster(epoch).scan(job.sensors[robot], pose, rng, previous, frame=index)
    if job.voxel > 0:
        points = voxel_downsample(points, job.voxel)
    write_kitti_bin(path, points)
    return index, len(points)


def check_out_dir(out_dir: Path) -> None:
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
        probe = out_dir / ".findernet_write_test"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as exc:
        raise ConfigError(f"output folder {out_dir} is not writable ({exc.strerror or exc})") from exc


def imu_up_directions(poses: np.ndarray, noise_deg: float, rng: np.random.Generator) -> np.ndarray:
    """Each sensor pose's up direction (world +z) in the sensor frame, tilted about the two axes across it by
    N(0, noise_deg) degrees each: what an IMU's attitude estimate gives (gravity.txt)."""
    up = poses[:, 2, :3]  # R^T e_z: the world's z axis in the sensor frame
    across = np.cross(up, rng.normal(size=up.shape))
    across /= np.linalg.norm(across, axis=1, keepdims=True)
    angle = np.radians(noise_deg) * np.hypot(*rng.normal(size=(2, len(up))))  # Rayleigh: N(0, sigma) per axis
    return up * np.cos(angle)[:, None] + across * np.sin(angle)[:, None]


def write_folder(
    folder: Path, trajectory: Trajectory, world: World, sensor: Sensor, meta: dict, robot: int, pool, progress
) -> dict:
    """Write one robot's sequence folder; scans go through the pool (or inline)."""
    (folder / "velodyne").mkdir(parents=True, exist_ok=True)
    write_poses(folder / "poses.txt", trajectory.poses)
    (folder / "calib.txt").write_text("Tr: 1 0 0 0 0 1 0 0 0 0 1 0\n")
    np.savetxt(folder / "times.txt", trajectory.times, fmt="%.6f")
    noise = meta["parameters"].get("imu_noise_deg")
    if noise is not None:
        rng = np.random.default_rng([meta["seed"], robot, 0x1A0])
        np.savetxt(folder / GRAVITY_FILE, imu_up_directions(trajectory.poses, noise, rng), fmt="%.9f")
    tasks = [
        (
            robot,
            k,
            trajectory.poses[k],
            trajectory.poses[k - 1] if k else None,
            int(trajectory.epochs[k]),
            folder / "velodyne" / f"{k:06d}.bin",
        )
        for k in range(len(trajectory))
    ]
    counts = np.zeros(len(trajectory), dtype=np.int64)
    results = pool.imap_unordered(_render, tasks, chunksize=2) if pool else map(_render, tasks)
    for index, n in results:
        counts[index] = n
        if progress is not None:
            progress.update(1)
    info = {
        **meta,
        "sensor": sensor.to_dict(),
        "trajectory": trajectory.params,
        "frames": len(trajectory),
        "scene_change_frame": int(np.argmax(trajectory.epochs > 0)) if trajectory.epochs.any() else None,
        "points_per_scan_mean": float(counts.mean()),
    }
    (folder / "world.json").write_text(json.dumps(info, indent=1))
    return info
