"""Simulate a whole sequence into a KITTI-layout folder (docs/sequence-format.md) plus ``world.json``.

Scans are ray-cast in a process pool (one Embree scene per worker and world epoch) and every worker
writes its scans straight to disk, so memory stays flat however long the sequence is. Each frame's
noise comes from its own generator seeded by (seed, robot, frame): the output is byte-identical
whatever the number of workers (findernet.sim.render). ``sequence_parameters`` (findernet.sim.plan) resolves a
call's arguments into everything that fixes its output (saved in world.json as "parameters"), so that a
folder can be checked against a request without generating it again.
"""

from __future__ import annotations

import json
import multiprocessing
import os
from pathlib import Path

from findernet.errors import ConfigError
from findernet.runtime import __version__
from findernet.sim.plan import ROBOT_NAMES, SimulationRequest, request_parameters, resolve_request, robot_trajectories
from findernet.sim.render import RenderJob, check_out_dir, init_worker, write_folder
from findernet.sim.sensors import on_platform
from findernet.sim.trajectories import (
    read_kitti_path,
)
from findernet.sim.worlds import build_world


def simulate_sequence(out_dir, workers: int = 2, progress: bool = False, **request) -> Path:
    """Simulate ``frames`` scans and write the KITTI-layout folder(s) under ``out_dir``; returns out_dir.

    ``request``: the keyword arguments of ``SimulationRequest`` (findernet.sim.plan), all optional:

    world: town | suburb | park | forest; sensor: hdl64 | hdl32 | vlp16 | os0-128 | os1-64 | livox (default: the
    preset's; os0-128 when only drones or handheld sensors move, vlp16 for legged robots); trajectory: ``loop`` (car
    on the street grid with revisits), ``kitti:NN`` / ``kitti:PATH`` (a car on a KITTI ground-truth path, every
    ``stride``-th pose, in a world laid out along it), ``drone`` (6-DOF flight), ``legged`` / ``handheld`` (walking,
    ``trajectories.GAITS``) or ``multi`` (``robots`` = 2-3 ``platforms``, default car, car, drone, in one world, one
    folder each: robot_a/, robot_b/, robot_c/, poses in the shared world frame; every later platform of robot_a's
    kind opens with part of its route, drones share one altitude field). ``world_options`` / ``sensor_options`` /
    ``trajectory_options`` override fields of WorldConfig / Sensor / the trajectory function (cars: lane, step,
    opening; drones: step, altitude, max_tilt_deg; walkers: step, sensor_height, max_tilt_deg, lane). ``terrain``: a
    ``TERRAINS`` name (rolling, flat, hilly) setting the ground's relief (world_options still override
    it). ``voxel`` > 0: every scan is written voxel-downsampled (one centroid per ``voxel``-metre voxel:
    sparse, keyframe-like clouds). ``imu_noise_deg``: also write gravity.txt, each scan's up direction as an
    IMU's attitude would give it, both tilt axes off by N(0, imu_noise_deg) degrees (seeded). Raises
    ConfigError on any bad parameter.
    """
    if workers < 1:
        raise ConfigError(f"workers must be >= 1, got {workers}")
    request = SimulationRequest(**request)
    r = resolve_request(request)
    parameters = request_parameters(r, request)
    world, trajectory, frames, seed, voxel = (
        request.world,
        request.trajectory,
        request.frames,
        request.seed,
        request.voxel,
    )
    kind, mounts, sensor_model = r.kind, r.mounts, r.sensor
    xy = read_kitti_path(r.pose_file, frames, request.stride)[0] if kind == "kitti" else None
    out_dir = Path(out_dir)
    check_out_dir(out_dir)

    world_model = build_world(r.world_config, xy)
    trajectories = robot_trajectories(r, request, world_model.grid, world_model.terrain)
    meta = {
        "findernet_version": __version__,
        "generator": "findernet.sim",
        "seed": int(seed),
        "preset": request.preset,
        "world_name": world,
        "trajectory_spec": trajectory,
        "voxel": float(voxel),
        "parameters": parameters,
        "world": world_model.summary(),
    }
    meshes = [world_model.mesh(e) for e in range(world_model.epochs)]
    mounted = [on_platform(sensor_model, platform) for platform in mounts]
    job = RenderJob(meshes, mounted, int(seed), float(voxel))
    total = sum(len(t) for t in trajectories)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=total, unit="scan", desc=f"simulate {world}/{sensor_model.name}/{trajectory}")
    pool = None
    try:
        if workers > 1:
            method = "fork" if "fork" in multiprocessing.get_all_start_methods() else "spawn"
            pool = multiprocessing.get_context(method).Pool(
                min(workers, os.cpu_count() or 1), initializer=init_worker, initargs=(job,)
            )
        else:
            init_worker(job)
        if kind == "multi":
            robots_info = []
            for r, traj in enumerate(trajectories):
                folder = out_dir / ROBOT_NAMES[r]
                info = write_folder(
                    folder, traj, world_model, mounted[r], {**meta, "robot": ROBOT_NAMES[r]}, r, pool, bar
                )
                robots_info.append(
                    {
                        "robot": ROBOT_NAMES[r],
                        "folder": folder.name,
                        "frames": info["frames"],
                        "trajectory": traj.params["kind"],
                    }
                )
            (out_dir / "world.json").write_text(
                json.dumps({**meta, "sensor": sensor_model.to_dict(), "robots": robots_info}, indent=1)
            )
        else:
            write_folder(out_dir, trajectories[0], world_model, mounted[0], meta, 0, pool, bar)
    except BaseException:
        if pool is not None:
            pool.terminate()
        raise
    finally:
        if pool is not None:
            pool.close()
            pool.join()
        if bar is not None:
            bar.close()
    return out_dir
