"""LiDAR simulator: seeded procedural worlds, sensor models and trajectories, written as KITTI-layout
sequences (docs/sequence-format.md) so that every findernet command - and any KITTI tool - can read them.

    from findernet.sim import simulate_sequence
    simulate_sequence("seq_town", world="town", sensor="hdl64", trajectory="loop", frames=500, seed=1)
"""

from findernet.sim.plan import PRESETS, TRAJECTORIES, plan_trajectories, sequence_parameters
from findernet.sim.postprocess import voxel_downsample
from findernet.sim.raycast import Raycaster
from findernet.sim.sensors import SENSORS, Sensor, get_sensor
from findernet.sim.sequence import simulate_sequence
from findernet.sim.terrain import TERRAINS, Terrain
from findernet.sim.trajectories import Trajectory, car_loop, car_on_path, drone_flight, read_kitti_path
from findernet.sim.worlds import WORLD_STYLES, World, WorldConfig, build_world

__all__ = [
    "PRESETS",
    "SENSORS",
    "TERRAINS",
    "TRAJECTORIES",
    "WORLD_STYLES",
    "Raycaster",
    "Sensor",
    "Terrain",
    "Trajectory",
    "World",
    "WorldConfig",
    "build_world",
    "car_loop",
    "car_on_path",
    "drone_flight",
    "get_sensor",
    "plan_trajectories",
    "read_kitti_path",
    "sequence_parameters",
    "simulate_sequence",
    "voxel_downsample",
]
