"""What a ``simulate`` call resolves to: the world, sensors and trajectories of every robot, and the parameters
that fix its output (saved in world.json), so that a folder can be checked against a request without
generating it again."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from findernet.config import Config
from findernet.errors import ConfigError
from findernet.sim.sensors import PLATFORM_BOXES, get_sensor
from findernet.sim.terrain import TERRAINS
from findernet.sim.trajectories import (
    GAITS,
    OPENINGS,
    Trajectory,
    altitude_field_for,
    car_loop,
    car_on_path,
    drone_flight,
    find_kitti_poses,
    read_kitti_path,
    walk,
)
from findernet.sim.worlds import WORLD_STYLES, WorldConfig, world_layout

TRAJECTORIES = ("loop", "kitti:NN", "drone", "legged", "handheld", "multi")
SINGLE_PLATFORMS = ("drone", "legged", "handheld")  # trajectories named after the one platform they carry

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
# The default sensor when every robot is one of these: an OS0-128's +-45 deg vertical field of view lets a drone see
# the ground below it and a tilted handheld sensor keep it in view; a quadruped's is often a VLP-16.
PLATFORM_SENSORS = {"drone": "os0-128", "legged": "vlp16", "handheld": "os0-128"}


def _shared_part(trajectory: Trajectory, rng: np.random.Generator) -> list[tuple]:
    """Robot B opens with the middle of robot A's route (either way round), then goes its own way:
    the two paths overlap for about half of B's drive, in the same or the opposite direction."""
    route = [tuple(n) for n in trajectory.params["route"]]
    middle = len(route) // 3
    part = route[middle : middle + max(2, (len(route) - middle) // 2)]
    return part[::-1] if rng.random() < 0.5 else part


def _multi_trajectories(
    platforms: tuple[str, ...], grid, terrain, frames: int, rng: np.random.Generator, car: dict, drone: dict, walker
) -> list[Trajectory]:
    """One trajectory per platform; those of robot_a's kind open with part of its route."""
    drone = {**drone, "altitude_field": altitude_field_for(rng)}
    fly = {
        "car": lambda **extra: car_loop(grid, terrain, frames, rng, **car, **extra),
        "drone": lambda **extra: drone_flight(grid, terrain, frames, rng, **drone, **extra),
        "legged": lambda **extra: walk(grid, terrain, frames, rng, "legged", **walker, **extra),
        "handheld": lambda **extra: walk(grid, terrain, frames, rng, "handheld", **walker, **extra),
    }
    first = fly[platforms[0]]()
    return [first] + [
        fly[kind](prefix=_shared_part(first, rng)) if kind == platforms[0] else fly[kind]() for kind in platforms[1:]
    ]


def _parse_trajectory(trajectory: str) -> tuple[str, str | None]:
    if trajectory in ("loop", "multi", *SINGLE_PLATFORMS):
        return trajectory, None
    if trajectory.startswith("kitti:") and len(trajectory) > 6:
        return "kitti", trajectory[6:]
    raise ConfigError(
        f"unknown trajectory {trajectory!r}; choose loop, {', '.join(SINGLE_PLATFORMS)}, multi or kitti:NN (kitti:PATH)"
    )


@dataclass(frozen=True)
class SimulationRequest(Config):
    """What a simulate call asks for: every argument of ``simulate_sequence`` (which says what each means) but
    the folder, the worker count and the progress bar, none of which changes what is written."""

    world: str = "town"
    sensor: str | None = None
    trajectory: str = "loop"
    frames: int = 1000
    seed: int = 0
    preset: str = "default"
    world_options: dict | None = None
    sensor_options: dict | None = None
    trajectory_options: dict | None = None
    kitti_poses: Path | str | None = None
    stride: int = 1
    robots: int = 3
    platforms: tuple[str, ...] | None = None
    voxel: float = 0.0
    terrain: str | None = None
    imu_noise_deg: float | None = None


def resolve_request(request: SimulationRequest) -> SimpleNamespace:
    """Check every argument and resolve it into the models simulate_sequence uses; ConfigError if bad."""
    world, frames, preset, terrain, voxel, robots = (
        request.world,
        request.frames,
        request.preset,
        request.terrain,
        request.voxel,
        request.robots,
    )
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
    if request.imu_noise_deg is not None and not 0 <= request.imu_noise_deg <= 10:
        raise ConfigError(f"imu_noise_deg must be in [0, 10] degrees, got {request.imu_noise_deg}")
    kind, kitti_spec = _parse_trajectory(request.trajectory)
    if kind == "multi" and robots not in (2, 3):
        raise ConfigError(f"multi needs 2 or 3 robots, got {robots}")
    platforms = tuple(request.platforms or DEFAULT_PLATFORMS[:robots])
    if kind == "multi" and (len(platforms) != robots or not set(platforms) <= set(PLATFORMS)):
        raise ConfigError(
            f"multi needs one platform per robot from {PLATFORMS}, got {list(platforms)} for {robots} robots"
        )
    mounts = platforms if kind == "multi" else (kind,) if kind in SINGLE_PLATFORMS else ("car",)  # one per robot
    settings = PRESETS[preset]
    only = set(mounts).pop() if len(set(mounts)) == 1 else None
    sensor_model = get_sensor(
        request.sensor or PLATFORM_SENSORS.get(only, settings["sensor"]), **(request.sensor_options or {})
    )
    world_config = WorldConfig.from_dict(
        {
            **settings["world"],
            **TERRAINS[terrain or "rolling"],
            **(request.world_options or {}),
            "style": world,
            "seed": int(request.seed),
        }
    )
    traj_options = {**settings["trajectory"], **(request.trajectory_options or {})}
    unknown = sorted(set(traj_options) - {"lane", "step", "sensor_height", "altitude", "max_tilt_deg", "opening"})
    if unknown:
        raise ConfigError(
            f"unknown trajectory options {unknown}; known: lane (car lane offsets, m), step (m/frame), "
            "sensor_height (car, legged or handheld mount above the ground, m), altitude (drone min, max m), "
            f"max_tilt_deg (drone, legged, handheld roll/pitch), opening (car routes: {' | '.join(OPENINGS)})"
        )
    if traj_options.get("opening", "loops") not in OPENINGS:
        raise ConfigError(f"unknown route opening {traj_options['opening']!r}; choose one of {', '.join(OPENINGS)}")
    pose_file = find_kitti_poses(kitti_spec, request.kitti_poses) if kind == "kitti" else None
    return SimpleNamespace(
        kind=kind,
        platforms=platforms,
        mounts=mounts,
        sensor=sensor_model,
        world_config=world_config,
        trajectory_options=traj_options,
        pose_file=pose_file,
    )


def request_parameters(r: SimpleNamespace, request: SimulationRequest) -> dict:
    """What world.json's "parameters" holds for a request (resolved into ``r``)."""
    out = {
        "world": request.world,
        "trajectory": request.trajectory,
        "frames": int(request.frames),
        "seed": int(request.seed),
        "preset": request.preset,
        "terrain": request.terrain or "rolling",
        "voxel": float(request.voxel),
        "world_config": r.world_config.to_dict(),
        "sensor": r.sensor.to_dict(),
        "trajectory_options": r.trajectory_options,
    }
    if r.kind == "kitti":
        out.update(pose_file=str(r.pose_file), stride=int(request.stride))
    if r.kind == "multi":
        out.update(robots=int(request.robots), platforms=list(r.platforms))
    if request.imu_noise_deg is not None:
        out.update(imu_noise_deg=float(request.imu_noise_deg))
    return json.loads(json.dumps(out))  # as world.json holds it: tuples become lists


def robot_trajectories(r: SimpleNamespace, request: SimulationRequest, grid, terrain) -> list[Trajectory]:
    """The robots' trajectories in a world of this street grid (None on KITTI paths) and terrain."""
    frames, seed, stride, robots = request.frames, request.seed, request.stride, request.robots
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
        **({"sensor_height": traj_options["sensor_height"]} if "sensor_height" in traj_options else {}),
        **({"opening": traj_options["opening"]} if "opening" in traj_options else {}),
    }
    drone = {
        "step": traj_options.get("step", 1.0),
        "scene_change": scene_change,
        **{k: traj_options[k] for k in ("altitude", "max_tilt_deg") if k in traj_options},
    }
    walker = {
        "step": traj_options.get("step", 1.0),
        "scene_change": scene_change,
        **{k: traj_options[k] for k in ("sensor_height", "max_tilt_deg") if k in traj_options},
        **({"lane": tuple(traj_options["lane"])} if "lane" in traj_options else {}),
    }
    if r.kind == "loop":
        return [car_loop(grid, terrain, frames, rng, **car)]
    if r.kind == "drone":
        return [drone_flight(grid, terrain, frames, rng, **drone)]
    if r.kind in GAITS:
        return [walk(grid, terrain, frames, rng, r.kind, **walker)]
    if platforms == DEFAULT_PLATFORMS[:robots]:
        first = car_loop(grid, terrain, frames, rng, **car)
        return [
            first,
            car_loop(grid, terrain, frames, rng, prefix=_shared_part(first, rng), **car),
            drone_flight(grid, terrain, frames, rng, **drone),
        ][:robots]
    return _multi_trajectories(platforms, grid, terrain, frames, rng, car, drone, walker)


def plan_trajectories(workers: int = 1, progress: bool = False, **request) -> list[Trajectory]:
    """The trajectories (one per robot) ``simulate_sequence`` with these keyword arguments drives, without
    building the world's objects or ray-casting (milliseconds): poses, times and epochs, to check revisits.
    workers / progress are accepted (and ignored) so that the same keyword arguments fit both."""
    request = SimulationRequest(**request)
    r = resolve_request(request)
    xy = read_kitti_path(r.pose_file, request.frames, request.stride)[0] if r.kind == "kitti" else None
    ground, grid = world_layout(r.world_config, xy)
    return robot_trajectories(r, request, grid, ground)


def sequence_parameters(workers: int = 1, progress: bool = False, **request) -> dict:
    """Everything that fixes what ``simulate_sequence`` (same keyword arguments) writes, as world.json's
    "parameters" holds it: a folder whose world.json has equal parameters need not be generated again
    (same findernet version). Arguments that do not change the output (workers, progress) are ignored.
    """
    request = SimulationRequest(**request)
    return request_parameters(resolve_request(request), request)
