"""Procedural, seeded worlds: roads, buildings, vegetation and street clutter on non-flat terrain.

A world is laid out around road centre lines: a street grid (``town``, ``suburb``, ``park``,
``forest``) or any driven path (``kitti:NN`` trajectories). Objects are placed along both sides of
each road (frontage) and scattered in between, never on a road and never overlapping each other.
Parked cars are kept apart from the static mesh so that they can change between two passes
(``epoch`` 0 and 1): some are removed, moved or added. With ``vegetation_change`` the foliage of
bushes, low plants and tree crowns is kept apart too: in epoch 1 some are cut down, some pruned or grown.

Modules: ``config`` (WorldConfig and the styles), ``roads`` (street grid and centre lines), ``objects``
(single objects on the ground) and ``builder`` (the layout of a whole world).
"""

from findernet.sim.worlds.builder import World, build_world, world_layout
from findernet.sim.worlds.config import STYLES, WORLD_STYLES, WorldConfig, WorldStyle
from findernet.sim.worlds.roads import StreetGrid, new_road_runs

__all__ = [
    "STYLES",
    "WORLD_STYLES",
    "StreetGrid",
    "World",
    "WorldConfig",
    "WorldStyle",
    "build_world",
    "new_road_runs",
    "world_layout",
]
