"""Simulate a whole sequence into a KITTI-layout folder (docs/sequence-format.md) plus ``world.json``.

Scans are ray-cast in a process pool (one Embree scene per worker and world epoch) and every worker
writes its scans straight to disk, so memory stays flat however long the sequence is. Each frame's
noise comes from its own generator seeded by (seed, robot, frame): the output is byte-identical
whatever the number of workers. ``sequence_parameters`` resolves a call's arguments into everything
that fixes its output (saved in world.json as "parameters"), so that a folder can be checked against
a request without generating it again.
"""

from __future__ import annotations

import json
import multiprocessing
import os
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from findernet.errors import ConfigError
from findernet.io.kitti import write_kitti_bin
from findernet.io.sequence import write_poses
from findernet.runtime import __version__
from findernet.sim.postprocess import voxel_downsample
from findernet.sim.raycast import Raycaster
from findernet.sim.sensors import PLATFORM_BOXES, Sensor, get_sensor, on_platform
from findernet.sim.terrain import TERRAINS
from findernet.sim.trajectories import (
    OPENINGS,
    Trajectory,
    altitude_field_for,
    car_loop,
    car_on_path,
    drone_flight,
    find_kitti_poses,
    read_kitti_path,
)
from findernet.sim.worlds import WORLD_STYLES, World, WorldConfig, build_world, world_layout

TRAJECTORIES = ("loop", "kitti:NN", "drone", "multi")

# Presets: world options, default sensor and trajectory options. "hard" = look-alike streets of repeated
# house types, dense vegetation, parked cars changing between passes, other-lane revisits, sparse VLP-16.
PRESETS: dict[str, dict] = {
    "default": {"sensor": "hdl64", "world": {}, "trajectory": {}},
    "hard": {
        "sensor": "vlp16",
        "world": {"repeat_types": 3, "vegetation": 2.0, "scene_change": 0.4, "parked_cars": 1.3},
        "trajectory": {"lane": (0.0, 2.0)},
    },
}

ROBOT_NAMES = ("robot_a", "robot_b", "robot_c")
PLATFORMS = tuple(PLATFORM_BOXES)
DEFAULT_PLATFORMS = ("car", "car", "drone")
DRONE_SENSOR = "os0-128"  # +-45 deg vertical field of view: a drone sees the ground below it


@dataclass
class _Job:
    """What a worker needs: the world's meshes per epoch and each robot's mounted sensor."""

    meshes: list  # per epoch: (vertices, faces, materials)
    sensors: list  # per robot: the sensor as mounted on its platform
    seed: int
    voxel: float = 0.0  # > 0: voxel-downsample every scan to one point (centroid) per voxel of this size (m)


_WORKER: dict = {}


def _init_worker(job: _Job) -> None:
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


def _check_out_dir(out_dir: Path) -> None:
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
        probe = out_dir / ".findernet_write_test"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as exc:
        raise ConfigError(f"output folder {out_dir} is not writable ({exc.strerror or exc})") from exc


def _write_folder(
    folder: Path, trajectory: Trajectory, world: World, sensor: Sensor, meta: dict, robot: int, pool, progress
) -> dict:
    """Write one robot's sequence folder; scans go through the pool (or inline)."""
    (folder / "velodyne").mkdir(parents=True, exist_ok=True)
    write_poses(folder / "poses.txt", trajectory.poses)
    (folder / "calib.txt").write_text("Tr: 1 0 0 0 0 1 0 0 0 0 1 0\n")
    np.savetxt(folder / "times.txt", trajectory.times, fmt="%.6f")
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


def _shared_part(trajectory: Trajectory, rng: np.random.Generator) -> list[tuple]:
    """Robot B opens with the middle of robot A's route (either way round), then goes its own way:
    the two paths overlap for about half of B's drive, in the same or the opposite direction."""
    route = [tuple(n) for n in trajectory.params["route"]]
    middle = len(route) // 3
    part = route[middle : middle + max(2, (len(route) - middle) // 2)]
    return part[::-1] if rng.random() < 0.5 else part


def _multi_trajectories(
    platforms: tuple[str, ...], grid, terrain, frames: int, rng: np.random.Generator, car: dict, drone: dict
) -> list[Trajectory]:
    """One trajectory per platform; those of robot_a's kind open with part of its route."""
    drone = {**drone, "altitude_field": altitude_field_for(rng)}
    fly = {
        "car": lambda **extra: car_loop(grid, terrain, frames, rng, **car, **extra),
        "drone": lambda **extra: drone_flight(grid, terrain, frames, rng, **drone, **extra),
    }
    first = fly[platforms[0]]()
    return [first] + [
        fly[kind](prefix=_shared_part(first, rng)) if kind == platforms[0] else fly[kind]() for kind in platforms[1:]
    ]


def _parse_trajectory(trajectory: str) -> tuple[str, str | None]:
    if trajectory in ("loop", "drone", "multi"):
        return trajectory, None
    if trajectory.startswith("kitti:") and len(trajectory) > 6:
        return "kitti", trajectory[6:]
    raise ConfigError(f"unknown trajectory {trajectory!r}; choose loop, drone, multi or kitti:NN (kitti:PATH)")


def _resolve(
    world: str,
    sensor: str | None,
    trajectory: str,
    frames: int,
    seed: int,
    preset: str,
    world_options: dict | None,
    sensor_options: dict | None,
    trajectory_options: dict | None,
    kitti_poses,
    stride: int,
    robots: int,
    platforms: tuple[str, ...] | None,
    voxel: float,
    terrain: str | None,
) -> SimpleNamespace:
    """Check every argument and resolve it into the models simulate_sequence uses; ConfigError if bad."""
    if preset not in PRESETS:
        raise ConfigError(f"unknown preset {preset!r}; choose one of {', '.join(PRESETS)}")
    if world not in WORLD_STYLES:
        raise ConfigError(f"unknown world {world!r}; choose one of {', '.join(WORLD_STYLES)}")
    if not isinstance(frames, (int, np.integer)) or frames < 1:
        raise ConfigError(f"frames must be a positive integer, got {frames!r}")
    if terrain is not None and terrain not in TERRAINS:
        raise ConfigError(f"unknown terrain {terrain!r}; choose one of {', '.join(TERRAINS)}")
    if not voxel >= 0:
        raise ConfigError(f"voxel must be >= 0 (m; 0 = keep every point), got {voxel}")
    kind, kitti_spec = _parse_trajectory(trajectory)
    if kind == "multi" and robots not in (2, 3):
        raise ConfigError(f"multi needs 2 or 3 robots, got {robots}")
    platforms = tuple(platforms or DEFAULT_PLATFORMS[:robots])
    if kind == "multi" and (len(platforms) != robots or not set(platforms) <= set(PLATFORMS)):
        raise ConfigError(
            f"multi needs one platform per robot from {PLATFORMS}, got {list(platforms)} for {robots} robots"
        )
    mounts = platforms if kind == "multi" else ("drone",) if kind == "drone" else ("car",)  # one per robot
    settings = PRESETS[preset]
    flying = set(mounts) == {"drone"}
    sensor_model = get_sensor(sensor or (DRONE_SENSOR if flying else settings["sensor"]), **(sensor_options or {}))
    world_config = WorldConfig.from_dict(
        {
            **settings["world"],
            **TERRAINS[terrain or "rolling"],
            **(world_options or {}),
            "style": world,
            "seed": int(seed),
        }
    )
    traj_options = {**settings["trajectory"], **(trajectory_options or {})}
    unknown = sorted(set(traj_options) - {"lane", "step", "altitude", "max_tilt_deg", "opening"})
    if unknown:
        raise ConfigError(
            f"unknown trajectory options {unknown}; known: lane (car lane offsets, m), step (m/frame), "
            "altitude (drone min, max m), max_tilt_deg (drone roll/pitch), opening (car routes: "
            f"{' | '.join(OPENINGS)})"
        )
    if traj_options.get("opening", "loops") not in OPENINGS:
        raise ConfigError(f"unknown route opening {traj_options['opening']!r}; choose one of {', '.join(OPENINGS)}")
    pose_file = find_kitti_poses(kitti_spec, kitti_poses) if kind == "kitti" else None
    return SimpleNamespace(
        kind=kind,
        platforms=platforms,
        mounts=mounts,
        sensor=sensor_model,
        world_config=world_config,
        trajectory_options=traj_options,
        pose_file=pose_file,
    )


def _parameters(
    r: SimpleNamespace,
    world: str,
    trajectory: str,
    frames: int,
    seed: int,
    preset: str,
    stride: int,
    robots: int,
    voxel: float,
    terrain: str | None,
) -> dict:
    out = {
        "world": world,
        "trajectory": trajectory,
        "frames": int(frames),
        "seed": int(seed),
        "preset": preset,
        "terrain": terrain or "rolling",
        "voxel": float(voxel),
        "world_config": r.world_config.to_dict(),
        "sensor": r.sensor.to_dict(),
        "trajectory_options": r.trajectory_options,
    }
    if r.kind == "kitti":
        out.update(pose_file=str(r.pose_file), stride=int(stride))
    if r.kind == "multi":
        out.update(robots=int(robots), platforms=list(r.platforms))
    return json.loads(json.dumps(out))  # as world.json holds it: tuples become lists


def _trajectories(
    r: SimpleNamespace, grid, terrain, frames: int, seed: int, stride: int, robots: int
) -> list[Trajectory]:
    """The robots' trajectories in a world of this street grid (None on KITTI paths) and terrain."""
    world_config, traj_options, platforms = r.world_config, r.trajectory_options, r.platforms
    scene_change = world_config.scene_change > 0 or world_config.vegetation_change > 0
    rng = np.random.default_rng([int(seed), 0x7EA1])
    if r.kind == "kitti":
        xy, yaw = read_kitti_path(r.pose_file, frames, stride)
        return [
            car_on_path(
                xy,
                yaw,
                terrain,
                rate_hz=10.0 / stride,
                scene_change=scene_change,
                params={"pose_file": str(r.pose_file), "stride": stride},
            )
        ]
    car = {
        "lane": tuple(traj_options.get("lane", (0.5, 2.0))),
        "step": traj_options.get("step", 0.9),
        "scene_change": scene_change,
        **({"opening": traj_options["opening"]} if "opening" in traj_options else {}),
    }
    drone = {
        "step": traj_options.get("step", 1.0),
        "scene_change": scene_change,
        **{k: traj_options[k] for k in ("altitude", "max_tilt_deg") if k in traj_options},
    }
    if r.kind == "loop":
        return [car_loop(grid, terrain, frames, rng, **car)]
    if r.kind == "drone":
        return [drone_flight(grid, terrain, frames, rng, **drone)]
    if platforms == DEFAULT_PLATFORMS[:robots]:
        first = car_loop(grid, terrain, frames, rng, **car)
        return [
            first,
            car_loop(grid, terrain, frames, rng, prefix=_shared_part(first, rng), **car),
            drone_flight(grid, terrain, frames, rng, **drone),
        ][:robots]
    return _multi_trajectories(platforms, grid, terrain, frames, rng, car, drone)


def plan_trajectories(
    world: str = "town",
    sensor: str | None = None,
    trajectory: str = "loop",
    frames: int = 1000,
    seed: int = 0,
    preset: str = "default",
    world_options: dict | None = None,
    sensor_options: dict | None = None,
    trajectory_options: dict | None = None,
    kitti_poses=None,
    stride: int = 1,
    robots: int = 3,
    platforms: tuple[str, ...] | None = None,
    voxel: float = 0.0,
    terrain: str | None = None,
    workers: int = 1,
    progress: bool = False,
) -> list[Trajectory]:
    """The trajectories (one per robot) ``simulate_sequence`` with these arguments drives, without building
    the world's objects or ray-casting (milliseconds): poses, times and epochs, to check revisits.
    workers / progress are accepted (and ignored) so that the same keyword arguments fit both."""
    r = _resolve(
        world,
        sensor,
        trajectory,
        frames,
        seed,
        preset,
        world_options,
        sensor_options,
        trajectory_options,
        kitti_poses,
        stride,
        robots,
        platforms,
        voxel,
        terrain,
    )
    xy = read_kitti_path(r.pose_file, frames, stride)[0] if r.kind == "kitti" else None
    ground, grid = world_layout(r.world_config, xy)
    return _trajectories(r, grid, ground, frames, seed, stride, robots)


def sequence_parameters(
    world: str = "town",
    sensor: str | None = None,
    trajectory: str = "loop",
    frames: int = 1000,
    seed: int = 0,
    preset: str = "default",
    world_options: dict | None = None,
    sensor_options: dict | None = None,
    trajectory_options: dict | None = None,
    kitti_poses=None,
    stride: int = 1,
    robots: int = 3,
    platforms: tuple[str, ...] | None = None,
    voxel: float = 0.0,
    terrain: str | None = None,
    workers: int = 1,
    progress: bool = False,
) -> dict:
    """Everything that fixes what ``simulate_sequence`` (same arguments) writes, as world.json's
    "parameters" holds it: a folder whose world.json has equal parameters need not be generated again
    (same findernet version). Arguments that do not change the output (workers, progress) are ignored.
    """
    r = _resolve(
        world,
        sensor,
        trajectory,
        frames,
        seed,
        preset,
        world_options,
        sensor_options,
        trajectory_options,
        kitti_poses,
        stride,
        robots,
        platforms,
        voxel,
        terrain,
    )
    return _parameters(r, world, trajectory, frames, seed, preset, stride, robots, voxel, terrain)


def simulate_sequence(
    out_dir,
    world: str = "town",
    sensor: str | None = None,
    trajectory: str = "loop",
    frames: int = 1000,
    seed: int = 0,
    workers: int = 2,
    preset: str = "default",
    world_options: dict | None = None,
    sensor_options: dict | None = None,
    trajectory_options: dict | None = None,
    kitti_poses=None,
    stride: int = 1,
    robots: int = 3,
    platforms: tuple[str, ...] | None = None,
    progress: bool = False,
    voxel: float = 0.0,
    terrain: str | None = None,
) -> Path:
    """Simulate ``frames`` scans and write the KITTI-layout folder(s) under ``out_dir``; returns out_dir.

    world: town | suburb | park | forest; sensor: hdl64 | hdl32 | vlp16 | os0-128 | os1-64 | livox
    (default: the preset's; os0-128 when only drones fly);
    trajectory: ``loop`` (car on the street grid with revisits), ``kitti:NN`` / ``kitti:PATH`` (a car on
    a KITTI ground-truth path, every ``stride``-th pose, in a world laid out along it), ``drone`` (6-DOF
    flight) or ``multi`` (``robots`` = 2-3 ``platforms``, default car, car, drone, in one world, one
    folder each: robot_a/, robot_b/, robot_c/, poses in the shared world frame; every later platform
    of robot_a's kind opens with part of its route, drones share one altitude field). ``world_options`` /
    ``sensor_options`` / ``trajectory_options`` override fields of WorldConfig / Sensor / the
    trajectory function (cars: lane, step, opening; drones: step, altitude, max_tilt_deg). ``terrain``: a
    ``TERRAINS`` name (rolling, flat, hilly) setting the ground's relief (world_options still override
    it). ``voxel`` > 0: every scan is written voxel-downsampled (one centroid per ``voxel``-metre voxel:
    sparse, keyframe-like clouds). Raises ConfigError on any bad parameter.
    """
    if workers < 1:
        raise ConfigError(f"workers must be >= 1, got {workers}")
    r = _resolve(
        world,
        sensor,
        trajectory,
        frames,
        seed,
        preset,
        world_options,
        sensor_options,
        trajectory_options,
        kitti_poses,
        stride,
        robots,
        platforms,
        voxel,
        terrain,
    )
    parameters = _parameters(r, world, trajectory, frames, seed, preset, stride, robots, voxel, terrain)
    kind, mounts, sensor_model = r.kind, r.mounts, r.sensor
    xy = read_kitti_path(r.pose_file, frames, stride)[0] if kind == "kitti" else None
    out_dir = Path(out_dir)
    _check_out_dir(out_dir)

    world_model = build_world(r.world_config, xy)
    trajectories = _trajectories(r, world_model.grid, world_model.terrain, frames, seed, stride, robots)
    meta = {
        "findernet_version": __version__,
        "generator": "findernet.sim",
        "seed": int(seed),
        "preset": preset,
        "world_name": world,
        "trajectory_spec": trajectory,
        "voxel": float(voxel),
        "parameters": parameters,
        "world": world_model.summary(),
    }
    meshes = [world_model.mesh(e) for e in range(world_model.epochs)]
    mounted = [on_platform(sensor_model, platform) for platform in mounts]
    job = _Job(meshes, mounted, int(seed), float(voxel))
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
                min(workers, os.cpu_count() or 1), initializer=_init_worker, initargs=(job,)
            )
        else:
            _init_worker(job)
        if kind == "multi":
            robots_info = []
            for r, traj in enumerate(trajectories):
                folder = out_dir / ROBOT_NAMES[r]
                info = _write_folder(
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
            _write_folder(out_dir, trajectories[0], world_model, mounted[0], meta, 0, pool, bar)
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
