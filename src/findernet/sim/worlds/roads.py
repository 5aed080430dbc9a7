"""Road centre lines: the street grid, resampling, a distance index and the new runs of a driven path."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from findernet.sim.worlds.config import WorldConfig


@dataclass
class StreetGrid:
    """Intersections of a street grid: node (i, j) is at (xs[i], ys[j]); every neighbour is linked."""

    xs: np.ndarray
    ys: np.ndarray

    def node(self, i: int, j: int) -> np.ndarray:
        return np.array([self.xs[i], self.ys[j]])

    def to_dict(self) -> dict:
        return {"xs": self.xs.tolist(), "ys": self.ys.tolist()}


class RoadIndex:
    """Centre-line samples with a KD-tree: distance of any point to the nearest road."""

    def __init__(self, roads: list[np.ndarray]):
        self.points = np.concatenate(roads)
        self.tree = cKDTree(self.points)

    def distance(self, xy) -> np.ndarray:
        return self.tree.query(np.atleast_2d(xy))[0]


def resample(polyline: np.ndarray, step: float = 0.5) -> np.ndarray:
    """Points every ``step`` metres of arc along a polyline (K x 2), its first point included."""
    seg = np.linalg.norm(np.diff(polyline, axis=0), axis=1)
    arc = np.concatenate([[0.0], np.cumsum(seg)])
    s = np.arange(0.0, arc[-1] + 1e-9, step)
    return np.stack([np.interp(s, arc, polyline[:, 0]), np.interp(s, arc, polyline[:, 1])], axis=1)


def new_road_runs(path_xy: np.ndarray, radius: float = 4.0, min_gap: float = 30.0) -> list[np.ndarray]:
    """Split a driven path into the runs that do not retrace earlier road (loops drive it twice).

    A sample is "old" when an earlier sample more than min_gap metres of arc before lies within
    radius; road-side objects are only laid out along the new runs, once per physical street.
    """
    path = resample(path_xy, 0.5)
    tree = cKDTree(path)
    old = np.zeros(len(path), dtype=bool)
    gap = int(min_gap / 0.5)
    for k, neighbours in enumerate(tree.query_ball_point(path, radius)):
        old[k] = any(n < k - gap for n in neighbours)
    runs, start = [], None
    for k, is_old in enumerate(np.append(old, True)):
        if not is_old and start is None:
            start = k
        elif is_old and start is not None:
            if k - start >= 4:
                runs.append(path[start:k])
            start = None
    return runs


def grid_roads(config: WorldConfig, rng: np.random.Generator) -> tuple[StreetGrid, list[np.ndarray]]:
    """A street grid of ``config.blocks`` random-sized blocks per side, centred on the origin, and its straight
    roads (one centre line per grid line, running on past the outermost junctions)."""
    lo, hi = config.block_size
    xs = np.concatenate([[0.0], np.cumsum(rng.uniform(lo, hi, config.blocks))])
    ys = np.concatenate([[0.0], np.cumsum(rng.uniform(lo, hi, config.blocks))])
    xs -= xs[-1] / 2
    ys -= ys[-1] / 2
    ext = 25.0  # streets run on past the outermost junctions
    roads = [np.array([[x, ys[0] - ext], [x, ys[-1] + ext]]) for x in xs]
    roads += [np.array([[xs[0] - ext, y], [xs[-1] + ext, y]]) for y in ys]
    return StreetGrid(xs, ys), roads
