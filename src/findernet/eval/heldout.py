"""Held-out simulated evaluation sets: a fixed, code-listed registry the training recipe never uses (issue #14).

Each ``HeldOutSet`` names one ``simulate_sequence`` call on a world and route the training recipe
(``findernet.train.RECIPE_SEQUENCES``: town, suburb, park and forest drives with HDL-64E, VLP-16 and
OS0-128 sensors, 0.3-0.8 m voxels, scene change, drones; seeds 301-322) never saw, and most hold out a
factor it never shows (``holds_out``): a new sensor, 1 m keyframes, 3-4 m lane changes, hilly ground, a
limited-field-of-view solid-state sensor. Every set has its own seed (100-299); ``assert_disjoint`` raises
when a set shares a seed (hence a street grid, terrain and route) or a name with the recipe. The sets are
small (300 frames in a 2 x 2-block world: about a minute on one core) but drive real revisits (>= 20
queries closer than 4 m to a scan > 50 frames earlier).
``SMALL_SETS`` are two 60-frame sets for the default test suite (seconds).

    from findernet.eval.heldout import HELD_OUT_SETS, materialise
    for held_out in HELD_OUT_SETS:
        folder = materialise(held_out, Path("data/heldout"))   # skipped when already generated

or ``findernet eval suite``, which generates them on first use.
"""

from __future__ import annotations

import copy
import json
import shutil
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from findernet.errors import ConfigError

# Small grid worlds: 2 x 2 blocks of 40-55 m (a block loop is ~190 m, ~210 frames at 0.9 m).
_WORLD = {"blocks": 2, "block_size": (40.0, 55.0)}
# Tiny worlds for the test suite: one 12 m block (a 60-frame drive closes its loop once).
_TINY_WORLD = {"blocks": 1, "block_size": (12.0, 12.0), "margin": 20.0, "terrain_cell": 2.0}
REVISIT_RADIUS = 4.0  # m: the revisit radius of docs/evaluation.md
REVISIT_EXCLUSION = 50  # frames
MIN_REVISIT_QUERIES = 20  # every full set drives at least this many


class HeldOutOverlapError(ConfigError):
    """A held-out set shares a seed (world layout and route) or a name with the training recipe."""


@dataclass(frozen=True)
class HeldOutSet:
    """One held-out sequence: ``simulate_sequence(**simulate_kwargs, **post)`` into ``root / name``.

    simulate_kwargs: world, sensor, trajectory, frames, seed and options (never workers / progress);
    post: what is done to every written scan (``voxel``: voxel size, m); holds_out: the one factor the
    training recipe never shows; small: a tiny set for the test suite.
    """

    name: str
    simulate_kwargs: dict = field(hash=False)
    post: dict = field(default_factory=dict, hash=False)
    description: str = ""
    holds_out: str = ""
    small: bool = False

    def __post_init__(self):
        unknown = sorted(set(self.post) - {"voxel"})
        if unknown:
            raise ConfigError(f"held-out set {self.name}: unknown post-processing {unknown}; known: voxel")
        clash = sorted(set(self.simulate_kwargs) & {"workers", "progress", "out_dir", *self.post})
        if clash:
            raise ConfigError(f"held-out set {self.name}: simulate_kwargs must not set {clash}")

    @property
    def seed(self) -> int:
        return int(self.simulate_kwargs.get("seed", 0))

    def kwargs(self) -> dict:
        """A fresh copy of the full ``simulate_sequence`` arguments (simulate_kwargs + post)."""
        return {**copy.deepcopy(self.simulate_kwargs), **copy.deepcopy(self.post)}


HELD_OUT_SETS: tuple[HeldOutSet, ...] = (
    HeldOutSet(
        "heldout_hdl32_town",
        dict(world="town", sensor="hdl32", trajectory="loop", frames=300, seed=101, world_options=_WORLD),
        description="Velodyne HDL-32E (32 beams +10.67 .. -30.67 deg, 2250 columns) on a town loop: same-direction "
        "revisits.",
        holds_out="sensor: HDL-32E (training: HDL-64E, VLP-16, OS0-128)",
    ),
    HeldOutSet(
        "heldout_os1_64_suburb",
        dict(world="suburb", sensor="os1-64", trajectory="loop", frames=300, seed=102, world_options=_WORLD),
        description="Ouster OS1-64 (64 beams over +-22.5 deg, 1024 columns) on a suburb loop: same-direction revisits.",
        holds_out="sensor: OS1-64 (training: HDL-64E, VLP-16, OS0-128)",
    ),
    HeldOutSet(
        "heldout_keyframes_town",
        dict(
            world="town",
            sensor="hdl64",
            trajectory="loop",
            frames=300,
            seed=103,
            world_options=_WORLD,
            trajectory_options={"step": 1.5},
        ),
        post={"voxel": 1.0},
        description="HDL-64E scans voxel-downsampled to one centroid per 1 m voxel (~2.5-4.5k points), one keyframe "
        "every 1.5 m: same- and opposite-direction revisits.",
        holds_out="1 m voxels, a keyframe every 1.5 m (training: 0.3-0.8 m voxels, at most 1.2 m apart)",
    ),
    HeldOutSet(
        "heldout_lane_change_town",
        dict(
            world="town",
            sensor="hdl64",
            trajectory="loop",
            frames=300,
            seed=104,
            world_options=_WORLD,
            trajectory_options={"lane": (1.5, 1.9), "opening": "reverse"},
        ),
        description="HDL-64E: a block loop, a U-turn and the loop driven backwards in the other lane; every "
        "revisit is opposite-direction and 3-3.8 m sideways.",
        holds_out="lane-change revisits: opposite direction, 3-4 m sideways (training: 0.5-2 m lane offsets)",
    ),
    HeldOutSet(
        "heldout_scene_change_suburb",
        dict(
            world="suburb",
            sensor="hdl64",
            trajectory="loop",
            frames=300,
            seed=105,
            world_options={**_WORLD, "parked_cars": 1.5, "scene_change": 0.6, "vegetation_change": 0.5},
        ),
        description="HDL-64E in a suburb whose second half (frames 150+) sees 60 % of parked cars removed / moved "
        "/ added and 50 % of bushes and tree crowns cut down, pruned or grown: every revisit crosses "
        "the change.",
        holds_out="its world and route only: scene and vegetation change are in the training recipe",
    ),
    HeldOutSet(
        "heldout_hilly_suburb",
        dict(
            world="suburb",
            sensor="hdl64",
            trajectory="loop",
            frames=300,
            seed=106,
            world_options=_WORLD,
            terrain="hilly",
        ),
        description="HDL-64E on hilly ground (terrain 'hilly': 6 m relief over 120-300 m wavelengths): the drive "
        "climbs 4 m, the car pitching and rolling up to ~5 deg (rolling ground: ~1 m, 2 deg).",
        holds_out="hilly ground (training: rolling ground, ~1.5 m relief, <= 2 % tilt)",
    ),
    HeldOutSet(
        "heldout_livox_town",
        dict(world="town", sensor="livox", trajectory="loop", frames=300, seed=107, world_options=_WORLD),
        description="Livox Avia-like solid-state sensor: a 70.4 deg forward cone, non-repetitive rosette (24000 "
        "rays per frame, different every frame); same-direction revisits.",
        holds_out="limited field of view, non-repetitive pattern (training: 360 deg spinning sensors)",
    ),
)

SMALL_SETS: tuple[HeldOutSet, ...] = (
    HeldOutSet(
        "heldout_tiny_livox_suburb",
        dict(world="suburb", sensor="livox", trajectory="loop", frames=60, seed=190, world_options=_TINY_WORLD),
        description="60 frames round one 12 m suburb block with the Livox-like sensor: the loop closes once.",
        holds_out="limited field of view (tiny test set)",
        small=True,
    ),
    HeldOutSet(
        "heldout_tiny_keyframes_hilly_suburb",
        dict(
            world="suburb",
            sensor="os1-64",
            trajectory="loop",
            frames=60,
            seed=191,
            terrain="hilly",
            world_options={**_TINY_WORLD, "vegetation_change": 0.5},
        ),
        post={"voxel": 0.8},
        description="60 frames round one 12 m suburb block, OS1-64 scans voxel-downsampled (0.8 m), hilly ground, "
        "vegetation changed in the second half.",
        holds_out="sensor + hills; sparse clouds and vegetation change are in training (tiny test set)",
        small=True,
    ),
)


# The platform evaluations of issue #16 (docs/evaluation.md), each ``findernet simulate --trajectory T --frames 400
# --seed S --imu 0.5``: drone flights at 2-30 m and +-60 deg (41-43) and low ones at 3-12 m and +-35 deg (44-46),
# walking robots and handheld sensors (41-43), all in the town world. Not in the suite (minutes per submap run), but
# kept out of training like its sets (``assert_disjoint``).
_LOW_FLIGHT = {"altitude": (3.0, 12.0), "max_tilt_deg": 35.0}
PLATFORM_SETS: tuple[HeldOutSet, ...] = tuple(
    HeldOutSet(
        f"platform_{name}{seed}",
        dict(trajectory=trajectory, frames=400, seed=seed, imu_noise_deg=0.5, **extra),
        description=f"{name} sequence of issue #16's targets",
        holds_out="the flight or walk itself (training: other seeds and worlds of the platform)",
    )
    for name, trajectory, seeds, extra in (
        ("drone", "drone", (41, 42, 43), {}),
        ("drone_low", "drone", (44, 45, 46), {"trajectory_options": _LOW_FLIGHT}),
        ("legged", "legged", (41, 42, 43), {}),
        ("handheld", "handheld", (41, 42, 43), {}),
    )
    for seed in seeds
)


def all_sets() -> tuple[HeldOutSet, ...]:
    return HELD_OUT_SETS + SMALL_SETS


def get_set(name: str) -> HeldOutSet:
    for held_out in all_sets():
        if held_out.name == name:
            return held_out
    raise ConfigError(f"unknown held-out set {name!r}; choose one of {', '.join(s.name for s in all_sets())}")


# --- disjointness from the training recipe -------------------------------------------------------------------
def _spec_key(name: str, spec: dict) -> dict:
    """(name, world, sensor, seed, trajectory) of a simulate_sequence spec, the default sensor resolved."""
    from findernet.sim.plan import PLATFORM_SENSORS, PRESETS
    from findernet.sim.sensors import get_sensor

    trajectory = spec.get("trajectory", "loop")
    sensor = spec.get("sensor") or PLATFORM_SENSORS.get(trajectory, PRESETS[spec.get("preset", "default")]["sensor"])
    return {
        "name": name,
        "world": spec.get("world", "town"),
        "sensor": get_sensor(sensor).name,
        "seed": int(spec.get("seed", 0)),
        "trajectory": trajectory,
    }


def training_specs(recipe=None) -> list[dict]:
    """The recipe's sequences as dicts (name, world, sensor, seed, trajectory); default: the training, platform,
    validation and calibration sequences (train.RECIPE_SEQUENCES + RECIPE_PLATFORM_SEQUENCES +
    RECIPE_CALIBRATION)."""
    if recipe is None:
        from findernet.train import RECIPE_CALIBRATION, RECIPE_PLATFORM_SEQUENCES, RECIPE_SEQUENCES

        recipe = RECIPE_SEQUENCES + RECIPE_PLATFORM_SEQUENCES + RECIPE_CALIBRATION
    return [_spec_key(name, spec) for name, spec in recipe]


def _as_pair(item) -> tuple[str, dict]:
    if isinstance(item, HeldOutSet):
        return item.name, item.simulate_kwargs
    name, spec = item
    return name, spec


def assert_disjoint(held_out=None, recipe=None) -> None:
    """Raise HeldOutOverlapError if any held-out set overlaps a training sequence.

    held_out: HeldOutSets or (name, simulate kwargs) pairs (default: HELD_OUT_SETS + SMALL_SETS + PLATFORM_SETS);
    recipe: (name, kwargs) pairs (default: ``training_specs``'s, the recipe's platform sequences included). Overlap =
    the same name, the same (world, sensor, seed), or the same world family and seed. Every grid world (town,
    suburb, park, forest) is one family: the street grid, the terrain and the route are drawn from the seed
    alone, so a suburb and a town of one seed share their streets and drive; any shared seed is therefore an
    overlap.
    """
    sets = [_as_pair(item) for item in (all_sets() + PLATFORM_SETS if held_out is None else held_out)]
    training = training_specs(recipe)
    problems = []
    for name, spec in sets:
        h = _spec_key(name, spec)
        for t in training:
            if h["name"] == t["name"]:
                problems.append(f"{name}: same name as the training sequence {t['name']}")
            elif (h["world"], h["sensor"], h["seed"]) == (t["world"], t["sensor"], t["seed"]):
                problems.append(
                    f"{name}: same (world, sensor, seed) = ({h['world']}, {h['sensor']}, {h['seed']}) "
                    f"as the training sequence {t['name']}"
                )
            elif h["seed"] == t["seed"]:
                problems.append(
                    f"{name}: same seed {h['seed']} as the training sequence {t['name']} "
                    f"({t['world']}/{t['sensor']}): grid worlds of one seed share streets, terrain "
                    "and route"
                )
    if problems:
        raise HeldOutOverlapError("held-out sets overlap the training recipe:\n  " + "\n  ".join(problems))


# --- revisits -------------------------------------------------------------------------------------------------
def revisit_queries(
    positions: np.ndarray, radius: float = REVISIT_RADIUS, exclusion: int = REVISIT_EXCLUSION
) -> np.ndarray:
    """Frames closer than ``radius`` m to a frame more than ``exclusion`` frames earlier (sorted indices)."""
    from findernet.geometry import revisit_pairs

    pairs = revisit_pairs(np.asarray(positions, dtype=np.float64), radius, exclusion)
    return np.unique(pairs[:, 0])


def planned_revisit_queries(held_out: HeldOutSet) -> int:
    """Revisit queries of the set's drive, from its planned trajectory (no ray casting; milliseconds)."""
    from findernet.sim import plan_trajectories

    trajectory = plan_trajectories(**held_out.kwargs())[0]
    return int(len(revisit_queries(trajectory.positions)))


def median_points(folder: Path) -> int:
    """Median points per scan of a generated sequence folder, from the scans' file sizes (16 bytes a point)."""
    scans = sorted((Path(folder) / "velodyne").glob("*.bin"))
    return int(np.median([scan.stat().st_size // 16 for scan in scans]))


def sequence_summary(folder: Path) -> dict:
    """frames, median / min / max points per scan, revisit queries (and the opposite-direction ones, heading
    difference > 150 deg to the nearest earlier match) of a generated sequence folder."""
    from findernet.geometry import revisit_pairs
    from findernet.io import Sequence

    folder = Path(folder)
    seq = Sequence.open(folder)
    points = np.array([(folder / "velodyne" / f"{k:06d}.bin").stat().st_size // 16 for k in range(len(seq))])
    positions = seq.positions
    pairs = revisit_pairs(positions, REVISIT_RADIUS, REVISIT_EXCLUSION)
    opposite = 0
    if len(pairs):
        gaps = np.linalg.norm(positions[pairs[:, 0]] - positions[pairs[:, 1]], axis=1)
        ordered = pairs[np.lexsort((gaps, pairs[:, 0]))]
        nearest = ordered[np.r_[True, ordered[1:, 0] != ordered[:-1, 0]]]  # each query's nearest earlier frame
        yaw = np.arctan2(seq.poses[:, 1, 0], seq.poses[:, 0, 0])
        turn = np.degrees(np.abs((yaw[nearest[:, 0]] - yaw[nearest[:, 1]] + np.pi) % (2 * np.pi) - np.pi))
        opposite = int(np.sum(turn > 150))
    return {
        "frames": int(len(seq)),
        "points_median": float(np.median(points)),
        "points_min": int(points.min()),
        "points_max": int(points.max()),
        "revisit_queries": int(len(np.unique(pairs[:, 0]))),
        "opposite_direction_queries": opposite,
    }


# --- generation -----------------------------------------------------------------------------------------------
_SEQUENCE_ENTRIES = {"velodyne", "poses.txt", "calib.txt", "times.txt", "world.json"}


def _is_current(folder: Path, expected: dict, frames: int) -> bool:
    try:
        info = json.loads((folder / "world.json").read_text())
    except (OSError, ValueError):
        return False
    if info.get("parameters") != expected:
        return False
    scans = folder / "velodyne"
    return scans.is_dir() and sum(1 for _ in scans.glob("*.bin")) == frames


def materialise(held_out: HeldOutSet | str, root: Path, workers: int = 1, progress: bool = False) -> Path:
    """Generate the set into ``root / name`` and return that folder.

    Skipped when the folder's world.json already holds the same "parameters" (``sim.sequence_parameters``:
    world config, sensor, trajectory options, frames, seed, voxel ...) and all its scans. A stale or
    partial folder is replaced; a folder holding anything but a simulated sequence is never touched
    (ConfigError).
    """
    from findernet.sim import sequence_parameters, simulate_sequence

    held_out = get_set(held_out) if isinstance(held_out, str) else held_out
    kwargs = held_out.kwargs()
    folder = Path(root) / held_out.name
    expected = sequence_parameters(**kwargs)
    if _is_current(folder, expected, int(kwargs["frames"])):
        return folder
    if folder.exists():
        foreign = sorted(p.name for p in folder.iterdir() if p.name not in _SEQUENCE_ENTRIES)
        if foreign or not folder.is_dir():
            raise ConfigError(
                f"{folder} holds more than a simulated sequence ({', '.join(foreign[:3])}); "
                "not overwriting it - move it away or pick another root"
            )
        shutil.rmtree(folder)
    simulate_sequence(folder, workers=workers, progress=progress, **kwargs)
    return folder
