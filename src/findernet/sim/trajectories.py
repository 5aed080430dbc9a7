"""Sensor trajectories: cars on the street grid, cars along a KITTI ground-truth path, 6-DOF drones, legged robots
and handheld sensors.

Every trajectory is a ``Trajectory``: K sensor poses (4 x 4, sensor -> world, z up), timestamps and
the world epoch each frame sees (scene change between passes). Cars stand on the terrain, so their
roll and pitch follow its slope.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.ndimage import gaussian_filter1d

from findernet.errors import ConfigError
from findernet.geometry import rpy_matrix
from findernet.sim.terrain import Terrain
from findernet.sim.worlds import StreetGrid

# KITTI cam0 axes (x right, y down, z forward) -> a z-up vehicle/world frame (x forward, y left, z up).
CAM_TO_ZUP = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


@dataclass
class Trajectory:
    poses: np.ndarray  # K x 4 x 4 sensor -> world
    times: np.ndarray  # K seconds
    epochs: np.ndarray  # K ints: which state of the world (parked cars) each frame sees
    params: dict

    def __len__(self) -> int:
        return len(self.poses)

    @property
    def positions(self) -> np.ndarray:
        return self.poses[:, :3, 3]


def _resample_by_arc(points: np.ndarray, step: float, count: int) -> np.ndarray:
    """count points spaced ``step`` metres apart along a polyline (M x 2)."""
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    arc = np.concatenate([[0.0], np.cumsum(seg)])
    s = np.arange(count) * step
    if s[-1] > arc[-1]:
        raise ConfigError(f"route of {arc[-1]:.0f} m is too short for {count} frames of {step} m")
    return np.stack([np.interp(s, arc, points[:, 0]), np.interp(s, arc, points[:, 1])], axis=1)


def _headings(xy: np.ndarray) -> np.ndarray:
    if len(xy) < 2:  # a single frame has no direction of travel: face +x
        return np.zeros(len(xy))
    d = np.gradient(xy, axis=0)
    return np.unwrap(np.arctan2(d[:, 1], d[:, 0]))


def ground_poses(xy: np.ndarray, yaw: np.ndarray, terrain: Terrain, height: float) -> np.ndarray:
    """Poses of a sensor ``height`` m above the terrain, the vehicle's up axis along the ground normal."""
    gx, gy = terrain.gradient(xy[:, 0], xy[:, 1])
    up = np.stack([-gx, -gy, np.ones_like(gx)], axis=1)
    up /= np.linalg.norm(up, axis=1, keepdims=True)
    forward = np.stack([np.cos(yaw), np.sin(yaw), np.zeros_like(yaw)], axis=1)
    forward -= np.einsum("ij,ij->i", forward, up)[:, None] * up
    forward /= np.linalg.norm(forward, axis=1, keepdims=True)
    left = np.cross(up, forward)
    poses = np.tile(np.eye(4), (len(xy), 1, 1))
    poses[:, :3, 0], poses[:, :3, 1], poses[:, :3, 2] = forward, left, up
    ground = terrain.height(xy[:, 0], xy[:, 1])
    poses[:, :3, 3] = np.stack([xy[:, 0], xy[:, 1], ground], axis=1) + up * height
    return poses


def _epochs(count: int, scene_change: bool) -> np.ndarray:
    """World state per frame: with scene change the second half of the drive sees the changed world."""
    epochs = np.zeros(count, dtype=np.int64)
    if scene_change:
        epochs[count // 2 :] = 1
    return epochs


OPENINGS = ("loops", "reverse")


def grid_route(
    grid: StreetGrid,
    length: float,
    rng: np.random.Generator,
    start_block=None,
    prefix: list[tuple] | None = None,
    opening: str = "loops",
) -> list[tuple]:
    """Node sequence of a drive over the street grid, at least ``length`` metres long.

    It opens with the revisits that matter (``opening="loops"``): a loop around one block, its first
    street again in the same direction (after ~4 blocks of driving), a turn round the block below, then
    the first loop driven backwards (opposite direction, other lane, after ~8 blocks) - passing its start
    at 90 deg to the first pass. ``opening="reverse"``: the loop round the block, a U-turn, and the same
    loop driven backwards straight away (opposite-direction, other-lane revisits after ~4 blocks). A random
    walk without U-turns follows. With ``prefix`` (a node sequence, e.g. part of another robot's route)
    the drive opens with that instead.
    """
    if opening not in OPENINGS:
        raise ConfigError(f"unknown route opening {opening!r}; choose one of {', '.join(OPENINGS)}")
    nx, ny = len(grid.xs), len(grid.ys)
    if start_block is None:
        start_block = (int(rng.integers(0, nx - 1)), int(rng.integers(1 if ny > 2 else 0, ny - 1)))
    i, j = start_block
    a, b, c, d = (i, j), (i + 1, j), (i + 1, j + 1), (i, j + 1)
    if opening == "reverse":
        route = [a, b, c, d, a, d, c, b, a]
    else:
        route = [a, b, c, d, a, b]
        if j >= 1:
            route += [(i + 1, j - 1), (i, j - 1), a, d, c, b]
    if prefix is not None:
        if len(prefix) < 2:
            raise ConfigError("a route prefix needs at least two nodes")
        route = [tuple(n) for n in prefix]

    def route_length(r):
        return sum(np.linalg.norm(grid.node(*a) - grid.node(*b)) for a, b in zip(r[:-1], r[1:], strict=True))

    total = route_length(route)
    while total < length:
        here, before = route[-1], route[-2]
        options = [(here[0] + di, here[1] + dj) for di, dj in ((1, 0), (-1, 0), (0, 1), (0, -1))]
        options = [o for o in options if 0 <= o[0] < nx and 0 <= o[1] < ny]
        forward = [o for o in options if o != before] or options
        nxt = forward[int(rng.integers(0, len(forward)))]
        total += np.linalg.norm(grid.node(*nxt) - grid.node(*here))
        route.append(nxt)
    return route


def _lane_polyline(
    grid: StreetGrid, route: list[tuple], lane: tuple[float, float], rng: np.random.Generator, smoothing: float
) -> np.ndarray:
    """Dense centre-of-lane path: each street pass keeps to the right at its own offset, corners rounded."""
    parts = []
    for a, b in zip(route[:-1], route[1:], strict=True):
        pa, pb = grid.node(*a), grid.node(*b)
        direction = (pb - pa) / np.linalg.norm(pb - pa)
        right = np.array([direction[1], -direction[0]])
        offset = rng.uniform(*lane)
        n = max(int(np.linalg.norm(pb - pa) / 0.5), 2)
        t = np.linspace(0.0, 1.0, n, endpoint=False)[:, None]
        parts.append(pa + t * (pb - pa) + right * offset)
    dense = np.concatenate(parts + [grid.node(*route[-1])[None]])
    sigma = smoothing / 0.5
    return np.stack(
        [gaussian_filter1d(dense[:, 0], sigma, mode="nearest"), gaussian_filter1d(dense[:, 1], sigma, mode="nearest")],
        axis=1,
    )


def car_loop(
    grid: StreetGrid,
    terrain: Terrain,
    frames: int,
    rng: np.random.Generator,
    step: float = 0.9,
    sensor_height: float = 1.73,
    lane: tuple[float, float] = (0.5, 2.0),
    rate_hz: float = 10.0,
    scene_change: bool = False,
    start_block=None,
    prefix=None,
    altitude_field: Terrain | None = None,
    opening: str = "loops",
) -> Trajectory:
    """A car driving the street grid (``grid_route`` with its ``opening``, or opening with ``prefix``) at
    ``step`` m/frame.

    Lane offsets of 0.5-2 m right of the centre line make same-direction revisits 0-1.5 m apart and
    opposite-direction ones 1-4 m apart (the other lane); lane (1.5, 1.9) makes every opposite-direction
    revisit a 3-3.8 m lane change.
    """
    if frames < 1:
        raise ConfigError(f"frames must be >= 1, got {frames}")
    if step <= 0:
        raise ConfigError(f"step must be positive (m per frame), got {step}")
    if not 0.2 <= sensor_height <= 5.0:
        raise ConfigError(f"sensor_height must be 0.2-5 m above the ground, got {sensor_height}")
    if not 0 <= lane[0] <= lane[1]:
        raise ConfigError(f"lane offsets must satisfy 0 <= min <= max, got {lane}")
    route = grid_route(grid, frames * step + 50.0, rng, start_block, prefix, opening)
    path = _lane_polyline(grid, route, lane, rng, smoothing=3.0)
    xy = _resample_by_arc(path, step, frames)
    poses = ground_poses(xy, _headings(xy), terrain, sensor_height)
    params = {
        "kind": "loop",
        "step": step,
        "sensor_height": sensor_height,
        "lane": list(lane),
        "route": [list(map(int, n)) for n in route],
        "rate_hz": rate_hz,
    }
    if opening != "loops":
        params["opening"] = opening
    return Trajectory(poses, np.arange(frames) / rate_hz, _epochs(frames, scene_change), params)


def find_kitti_poses(spec: str, poses_dir=None) -> Path:
    """Resolve ``NN`` (a KITTI sequence number) or a path to a KITTI pose file.

    ``NN`` is looked up in poses_dir, else $FINDERNET_KITTI_POSES, else ``shared/data/kitti00_head/poses``
    under the current folder or one of its parents.
    """
    if not spec.isdigit():
        path = Path(spec)
        if not path.is_file():
            raise ConfigError(f"KITTI pose file {path} does not exist")
        return path
    name = f"{int(spec):02d}.txt"
    candidates = []
    if poses_dir is not None:
        candidates.append(Path(poses_dir))
    if os.environ.get("FINDERNET_KITTI_POSES"):
        candidates.append(Path(os.environ["FINDERNET_KITTI_POSES"]))
    here = Path.cwd().resolve()
    candidates += [p / "shared" / "data" / "kitti00_head" / "poses" for p in (here, *here.parents)]
    for folder in candidates:
        if (folder / name).is_file():
            return folder / name
    raise ConfigError(
        f"KITTI pose file {name} not found (looked in {', '.join(map(str, candidates[:3]))} ...); "
        "pass kitti:PATH, --kitti-poses DIR or set FINDERNET_KITTI_POSES"
    )


def read_kitti_path(path: Path, frames: int | None = None, stride: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """(xy K x 2, yaw K) of a KITTI cam0 pose file in a z-up frame, every ``stride``-th pose."""
    if stride < 1:
        raise ConfigError(f"stride must be >= 1, got {stride}")
    try:
        rows = np.loadtxt(path, ndmin=2)
    except ValueError as exc:
        raise ConfigError(f"{path}: not a KITTI pose file ({exc})") from exc
    if rows.shape[1] != 12 or len(rows) < 2:
        raise ConfigError(f"{path}: expected lines of 12 numbers, got shape {rows.shape}")
    cam = rows.reshape(-1, 3, 4)[::stride]
    if frames is not None:
        if frames < 1:
            raise ConfigError(f"frames must be >= 1, got {frames}")
        cam = cam[:frames]
    position = cam[:, :, 3] @ CAM_TO_ZUP.T
    forward = (cam[:, :, :3] @ np.array([0.0, 0.0, 1.0])) @ CAM_TO_ZUP.T
    return position[:, :2], np.unwrap(np.arctan2(forward[:, 1], forward[:, 0]))


def car_on_path(
    xy: np.ndarray,
    yaw: np.ndarray,
    terrain: Terrain,
    sensor_height: float = 1.73,
    rate_hz: float = 10.0,
    scene_change: bool = False,
    params: dict | None = None,
) -> Trajectory:
    """A car following given positions and headings (a KITTI drive) on this world's terrain."""
    poses = ground_poses(xy, yaw, terrain, sensor_height)
    return Trajectory(
        poses,
        np.arange(len(xy)) / rate_hz,
        _epochs(len(xy), scene_change),
        {"kind": "path", "sensor_height": sensor_height, "rate_hz": rate_hz, **(params or {})},
    )


def _smooth_noise(count: int, rng: np.random.Generator, periods: tuple[float, float], modes: int = 4) -> np.ndarray:
    """Sum of random sinusoids in [-1, 1] over frame index, periods in frames."""
    t = np.arange(count)
    signal = np.zeros(count)
    for _ in range(modes):
        signal += np.sin(2 * np.pi * t / rng.uniform(*periods) + rng.uniform(0, 2 * np.pi))
    return signal / modes


def altitude_field_for(rng: np.random.Generator) -> Terrain:
    """A smooth field in [-1, 1] over the plane: where in its altitude range a drone flies at each place."""
    return Terrain.random(rng, relief=1.0, max_slope=0.0, modes=3)


def drone_flight(
    grid: StreetGrid,
    terrain: Terrain,
    frames: int,
    rng: np.random.Generator,
    step: float = 1.0,
    altitude: tuple[float, float] = (2.0, 30.0),
    max_tilt_deg: float = 60.0,
    rate_hz: float = 10.0,
    scene_change: bool = False,
    start_block=None,
    prefix=None,
    altitude_field: Terrain | None = None,
) -> Trajectory:
    """A 6-DOF flight over the streets: altitude 2-30 m, roll/pitch up to +-max_tilt, any yaw.

    Altitude is a smooth function of the place (plus +-1 m over time), so revisits of a place come
    back near the same height; attitude varies smoothly in time and is independent of the place.
    The route is ``grid_route``'s (opening with ``prefix`` when given); drones sharing one
    ``altitude_field`` (``altitude_field(rng)``) fly the same place at the same height.
    """
    if frames < 1:
        raise ConfigError(f"frames must be >= 1, got {frames}")
    if step <= 0:
        raise ConfigError(f"step must be positive (m per frame), got {step}")
    if not 0 < altitude[0] <= altitude[1]:
        raise ConfigError(f"drone altitude range must satisfy 0 < min <= max, got {altitude}")
    if not 0 <= max_tilt_deg <= 89:
        raise ConfigError(f"drone max_tilt_deg must be in [0, 89], got {max_tilt_deg}")
    route = grid_route(grid, frames * step + 50.0, rng, start_block, prefix)
    path = _lane_polyline(grid, route, (-3.0, 3.0), rng, smoothing=8.0)
    xy = _resample_by_arc(path, step, frames)
    field = altitude_field or altitude_field_for(rng)
    level = (field.height(xy[:, 0], xy[:, 1]) + 1.0) / 2.0
    alt = altitude[0] + (altitude[1] - altitude[0]) * np.clip(level, 0, 1) + _smooth_noise(frames, rng, (40, 120))
    alt = np.clip(alt, altitude[0], altitude[1])
    tilt = np.radians(max_tilt_deg)
    roll = tilt * _smooth_noise(frames, rng, (30, 150))
    pitch = tilt * _smooth_noise(frames, rng, (30, 150))
    yaw = _headings(xy) + np.pi * _smooth_noise(frames, rng, (60, 300))
    poses = np.tile(np.eye(4), (frames, 1, 1))
    for k in range(frames):
        poses[k, :3, :3] = rpy_matrix(roll[k], pitch[k], yaw[k])
    poses[:, :3, 3] = np.stack([xy[:, 0], xy[:, 1], terrain.height(xy[:, 0], xy[:, 1]) + alt], axis=1)
    params = {
        "kind": "drone",
        "step": step,
        "altitude": list(altitude),
        "max_tilt_deg": max_tilt_deg,
        "route": [list(map(int, n)) for n in route],
        "rate_hz": rate_hz,
    }
    return Trajectory(poses, np.arange(frames) / rate_hz, _epochs(frames, scene_change), params)


@dataclass(frozen=True)
class Gait:
    """How a walking platform carries its sensor: mount height and its bob, tilt amplitudes (the fraction of
    ``max_tilt_deg`` each axis reaches), yaw sway about the heading, and the periods (frames) of the motion."""

    sensor_height: float
    bob: float  # m, +- about the mount height
    max_tilt_deg: float
    roll_share: float  # roll reaches roll_share * max_tilt_deg, pitch max_tilt_deg
    yaw_sway_deg: float
    periods: tuple[float, float]  # frames: short for a trotting body, long for a swaying hand


# A quadruped (e.g. Spot) trots with its sensor ~0.5 m up: +-15 deg of pitch bouncing from frame to frame; a
# person walks holding the sensor ~1.4 m up, tilting it by up to +-30 deg and looking around.
GAITS = {
    "legged": Gait(0.5, 0.04, 15.0, 0.5, 10.0, (2.0, 8.0)),
    "handheld": Gait(1.4, 0.1, 30.0, 0.7, 45.0, (15.0, 80.0)),
}


def walk(
    grid: StreetGrid,
    terrain: Terrain,
    frames: int,
    rng: np.random.Generator,
    platform: str = "legged",
    step: float = 1.0,
    sensor_height: float | None = None,
    max_tilt_deg: float | None = None,
    lane: tuple[float, float] = (-1.5, 1.5),
    rate_hz: float = 10.0,
    scene_change: bool = False,
    start_block=None,
    prefix=None,
) -> Trajectory:
    """A legged robot or a person with a handheld sensor walking the streets (``grid_route``) at ``step`` m a frame,
    the sensor at ``GAITS[platform]``'s height above the terrain and tilted on top of its slope by the gait
    (``sensor_height`` / ``max_tilt_deg`` override it). ``lane``: offsets right of the centre line, either side,
    so opposite-direction revisits are 0-3 m apart."""
    if platform not in GAITS:
        raise ConfigError(f"unknown walking platform {platform!r}; choose one of {', '.join(GAITS)}")
    if frames < 1:
        raise ConfigError(f"frames must be >= 1, got {frames}")
    if step <= 0:
        raise ConfigError(f"step must be positive (m per frame), got {step}")
    gait = GAITS[platform]
    height = gait.sensor_height if sensor_height is None else sensor_height
    tilt_deg = gait.max_tilt_deg if max_tilt_deg is None else max_tilt_deg
    if not 0.2 <= height <= 5.0:
        raise ConfigError(f"sensor_height must be 0.2-5 m above the ground, got {height}")
    if not 0 <= tilt_deg <= 89:
        raise ConfigError(f"max_tilt_deg must be in [0, 89], got {tilt_deg}")
    route = grid_route(grid, frames * step + 50.0, rng, start_block, prefix)
    xy = _resample_by_arc(_lane_polyline(grid, route, lane, rng, smoothing=3.0), step, frames)
    heights = height + gait.bob * _smooth_noise(frames, rng, gait.periods)
    poses = ground_poses(xy, _headings(xy), terrain, 0.0)  # on the ground, its up axis along the normal
    tilt = np.radians(tilt_deg)
    roll = gait.roll_share * tilt * _smooth_noise(frames, rng, gait.periods)
    pitch = tilt * _smooth_noise(frames, rng, gait.periods)
    sway = np.radians(gait.yaw_sway_deg) * _smooth_noise(frames, rng, gait.periods)
    for k in range(frames):
        poses[k, :3, 3] += poses[k, :3, 2] * heights[k]  # up the ground normal, then the body's attitude on it
        poses[k, :3, :3] = poses[k, :3, :3] @ rpy_matrix(roll[k], pitch[k], sway[k])
    params = {
        "kind": platform,
        "step": step,
        "sensor_height": height,
        "max_tilt_deg": tilt_deg,
        "lane": list(lane),
        "route": [list(map(int, n)) for n in route],
        "rate_hz": rate_hz,
    }
    return Trajectory(poses, np.arange(frames) / rate_hz, _epochs(frames, scene_change), params)
