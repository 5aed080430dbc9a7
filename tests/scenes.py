"""Tiny synthetic scenes the tests build in memory (no files, no simulator)."""

import numpy as np


def synthetic_scene(seed: int = 0, n_ground: int = 20000, slope: float = 0.0, bowl: float = 0.0) -> np.ndarray:
    """A sensor 1.7 m above a sloped (slope * x) or bowl-shaped (bowl * r^2) ground with three boxes."""
    rng = np.random.default_rng(seed)
    xy = rng.uniform(-30, 30, size=(n_ground, 2))
    ground = np.column_stack([xy, -1.7 + slope * xy[:, 0] + bowl * (xy**2).sum(1) + rng.normal(0, 0.01, n_ground)])
    boxes = []
    for cx, cy, h in [(8.0, 3.0, 2.5), (-6.0, -9.0, 4.0), (2.0, -14.0, 1.2)]:
        faces = rng.uniform(-1, 1, size=(1500, 3)) * [1.5, 1.5, 0.5] + [cx, cy, 0.5]
        faces[:, 2] = -1.7 + slope * cx + bowl * (cx**2 + cy**2) + rng.uniform(0, h, 1500)
        boxes.append(faces)
    xyz = np.concatenate([ground, *boxes])
    return np.column_stack([xyz, rng.uniform(0, 1, len(xyz))]).astype(np.float32)
