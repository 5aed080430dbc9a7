"""Synthetic keyframes for fleet-scale tests and benchmarks: a robot's state folder filled without scans.

Each robot gets a random box world (one height map per latent channel: the same boxes, heights drawn
per channel); keyframe k's latent is a window of it at a random place, so the latents are sparse and
compressible like real ones (about 1-1.5 kB on the wire at 8 bits, cpu model) and no two are alike.
Only the model's global descriptor runs (no front-end, no encoder): 1,000 keyframes take a few seconds.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from findernet.database import PlaceDatabase
from findernet.models import FinderNet
from findernet.multirobot import wire
from findernet.multirobot.keyframes import model_fingerprint, to_database

BOXES_PER_CELL = 5000 / 400**2  # box density of the world: a third of it covered, like a town's DEM


def synthetic_latents(shape: tuple[int, int, int], count: int, seed: int) -> np.ndarray:
    """``count`` latents (count x C x h x w float32) cut from one seeded box world."""
    channels, height, width = shape
    rng = np.random.default_rng(seed)
    size = 8 * max(height, width)
    world = np.zeros((channels, size + 8, size + 8), np.float32)
    for _ in range(int(BOXES_PER_CELL * size * size)):
        x, y = rng.integers(0, size, 2)
        dx, dy = rng.integers(1, 7, 2)
        box = world[:, x : x + dx, y : y + dy]
        box[:] = np.maximum(box, np.round(rng.uniform(0.5, 7.0, (channels, 1, 1)) * 4) / 4)
    corners = rng.integers(0, size - max(height, width), (count, 2))
    return np.stack([world[:, x : x + height, y : y + width] for x, y in corners])


def fill_state(model: FinderNet, state_dir, robot: str, count: int, seed: int = 0) -> Path:
    """Write ``count`` synthetic keyframes (ids 0 .. count-1) as ``robot``'s own store in ``state_dir``, in one
    transaction; an agent started with ``--robot ROBOT --publish --state STATE_DIR`` serves them."""
    config = model.config
    latents = synthetic_latents((config.latent_channels, config.latent_size, config.latent_size), count, seed)
    tag = model_fingerprint(model)
    path = Path(state_dir) / f"{wire.check_robot_id(robot)}.sqlite"
    path.parent.mkdir(parents=True, exist_ok=True)
    with PlaceDatabase(path) as database:
        database.add_many(
            [
                to_database(model, wire.KeyframeMessage(robot, k, float(k), latent, model_tag=tag))
                for k, latent in enumerate(latents)
            ]
        )
    return path
