"""The levelling confidence's development sets: how far each scan's levelling is off gravity, against the three
numbers the canonicalizer refuses an ambiguous ground on (``CanonicalConfig.min_ground_share`` /
``max_rival_support`` / ``max_scene_spread``, what their defaults were chosen on).

    python benchmarks/levelling_dev.py [--work DIR] [--scans 300] [--kitti-poses DIR]

Sets (simulated, generated under --work once): the six NCLT-like drives of ``dyt_dev.py`` (seeds 330-335) and the
recipe's validation and calibration drives (320-322), each scan turned by a random roll / pitch up to +-60 deg (the
``experiment canonicalizer`` protocol); drone flights 21-24 (2-30 m, +-60 deg of their own) and the two flights of
the inter-robot development pair 10 as they fly; a Livox-like town (340) and an HDL-64E suburb (341) turned up to
+-60 deg. None of them is trained on (the recipe's validation and calibration drives only choose and calibrate) or
in the suite (``findernet.eval.heldout``). Every scan is levelled without an IMU and without refusal; printed per
set: mean error against the true up direction, scans more than 5 and 30 deg off (a wall), and how many the default
thresholds refuse: of those off by more than 5 and 30 deg, and of the rest.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

import dyt_dev
from findernet.canonical import ambiguity, canonicalize
from findernet.config import CanonicalConfig
from findernet.errors import InvalidScanError, NoGroundPlaneError
from findernet.geometry import rpy_matrix, se3, transform_points
from findernet.io import Sequence
from findernet.sim import simulate_sequence
from findernet.train.recipe import RECIPE_CALIBRATION, RECIPE_SEQUENCES

OTHER_SETS = {  # name: (simulate_sequence keywords, random tilt of each scan, deg)
    **{f"drone{seed}": (dict(trajectory="drone", frames=400, seed=seed), 0.0) for seed in (21, 22, 23, 24)},
    "livox_town340": (dict(world="town", sensor="livox", frames=300, seed=340), 60.0),
    "hdl64_suburb341": (dict(world="suburb", sensor="hdl64", frames=300, seed=341), 60.0),
}
RECIPE_DEV = ("val_suburb_vlp16_voxel_reverse", "dev_town_os0_keyframes_low", "dev_park_vlp16_change")


def development_sets(work: Path, kitti_poses) -> list[tuple[str, Path, float]]:
    """(name, sequence folder, tilt) of every set, simulated under ``work`` when not there yet."""
    sets = [
        (path.name, path, 60.0)
        for path in (dyt_dev.make_drive(work / "nclt_like", *drive, kitti_poses) for drive in dyt_dev.DRIVES)
    ]
    recipe = dict(RECIPE_SEQUENCES + RECIPE_CALIBRATION)
    requests = {name: (recipe[name], 60.0) for name in RECIPE_DEV} | OTHER_SETS
    for name, (request, tilt) in requests.items():
        out = work / name
        if not (out / "poses.txt").is_file():
            simulate_sequence(out, **request)
        sets.append((name, out, tilt))
    pair = work / "drone_pair10"  # the inter-robot development pair's two flights, scan by scan
    if not (pair / "robot_b" / "poses.txt").is_file():
        simulate_sequence(pair, trajectory="multi", robots=2, platforms=("drone", "drone"), frames=300, seed=10)
    return sets + [(f"drone_pair10_{robot}", pair / robot, 0.0) for robot in ("robot_a", "robot_b")]


def level_scans(path: Path, tilt_deg: float, scans: int, seed: int = 0) -> np.ndarray:
    """Rows of (error deg against the true up, ground share, rival support, scene spread, refused by the default
    limits: 0 / 1) of ``scans`` random scans, each turned by a random roll / pitch within +-tilt_deg and yaw; scans
    that cannot be levelled at all are left out."""
    sequence = Sequence.open(path)
    rng = np.random.default_rng(seed)
    limits = CanonicalConfig()
    config = replace(limits, refuse_ambiguous=False)
    rows = []
    for k in rng.choice(len(sequence), size=min(scans, len(sequence)), replace=False):
        turn = rpy_matrix(*np.radians(rng.uniform(-tilt_deg, tilt_deg, 2)), rng.uniform(-np.pi, np.pi))
        up = turn @ sequence.poses[k][:3, :3].T @ np.array([0.0, 0.0, 1.0])
        try:
            levelled = canonicalize(transform_points(se3(turn), sequence.scan(int(k))), config)
        except (NoGroundPlaneError, InvalidScanError):
            continue
        error = np.degrees(np.arccos(np.clip(levelled.plane[:3] @ up, -1.0, 1.0)))
        numbers = (levelled.ground_share, levelled.rival_support, levelled.scene_spread)
        rows.append((error, *numbers, ambiguity(*numbers, limits) is not None))
    return np.array(rows, dtype=np.float64).reshape(-1, 5)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--work", type=Path, default=Path("levelling-dev"))
    parser.add_argument("--scans", type=int, default=300, help="scans levelled per set")
    parser.add_argument("--kitti-poses", type=Path, default=dyt_dev.DEFAULT_KITTI_POSES)
    args = parser.parse_args(argv)
    config = CanonicalConfig()
    print(
        f"refused: ground share < {config.min_ground_share}, rival support > {config.max_rival_support} or scene "
        f"spread > {config.max_scene_spread} m"
    )
    columns = ("scans", "mean°", ">5°", ">30°", "refused", "of >5°", "of >30°", "others")
    print(f"{'set':36s}" + "".join(f"{c:>8s}" for c in columns))
    total = np.zeros(7, dtype=int)
    for name, path, tilt in development_sets(args.work, args.kitti_poses):
        error, _, _, _, refused = level_scans(path, tilt, args.scans).T
        refused = refused.astype(bool)
        off, wall = error > 5.0, error > 30.0
        counts = [len(error), off.sum(), wall.sum(), refused.sum(), (refused & off).sum(), (refused & wall).sum()]
        counts.append(counts[3] - counts[4])
        total += counts
        print(f"{name:36s}{counts[0]:8d}{error.mean():8.2f}" + "".join(f"{c:8d}" for c in counts[1:]))
    print(f"{'all':36s}{total[0]:8d}{'':8s}" + "".join(f"{c:8d}" for c in total[1:]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
