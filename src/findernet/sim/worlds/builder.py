"""Laying out a whole world: buildings along the roads' frontage, kerbs, lamps, street trees, clutter and
parked-car slots along their sides, vegetation scattered in between, the ground mesh, and the epochs of
parked cars and plants."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from findernet.errors import ConfigError
from findernet.sim.meshes import MeshBuilder, concat_meshes
from findernet.sim.terrain import Terrain
from findernet.sim.worlds.config import WorldConfig
from findernet.sim.worlds.objects import ObjectMaker
from findernet.sim.worlds.roads import RoadIndex, StreetGrid, grid_roads, new_road_runs, resample


@dataclass
class World:
    """Static triangles + parked cars (and changeable plants) per epoch; ``mesh(epoch)`` gives what the
    LiDAR sees."""

    config: WorldConfig
    terrain: Terrain
    bounds: tuple[float, float, float, float]
    roads: list[np.ndarray]  # centre lines, each M x 2, sampled every ~0.5 m
    grid: StreetGrid | None
    static: tuple[np.ndarray, np.ndarray, np.ndarray]
    cars: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = field(default_factory=list)  # per epoch
    plants: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = field(default_factory=list)  # per epoch (or none)

    @property
    def epochs(self) -> int:
        return max(len(self.cars), len(self.plants))

    def mesh(self, epoch: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(vertices, faces, materials) of the static world plus the parked cars (and plants) of one epoch."""
        parts = [self.static, self.cars[min(epoch, len(self.cars) - 1)]]
        if self.plants:
            parts.append(self.plants[min(epoch, len(self.plants) - 1)])
        return concat_meshes(parts)

    def summary(self) -> dict:
        return {
            "config": self.config.to_dict(),
            "bounds": list(self.bounds),
            "terrain": self.terrain.to_dict(),
            "grid": self.grid.to_dict() if self.grid else None,
            "static_faces": int(len(self.static[1])),
            "car_faces_per_epoch": [int(len(c[1])) for c in self.cars],
            "plant_faces_per_epoch": [int(len(p[1])) for p in self.plants],
        }


class _Occupancy:
    """Coarse boolean grid of used ground, so that placed objects never overlap."""

    def __init__(self, bounds, cell: float = 0.5):
        self.x0, self.y0 = bounds[0], bounds[1]
        self.cell = cell
        self.grid = np.zeros(
            (int((bounds[2] - bounds[0]) / cell) + 1, int((bounds[3] - bounds[1]) / cell) + 1), dtype=bool
        )

    def _cells(self, center, length, width, yaw):
        u = np.arange(-length / 2, length / 2 + 1e-9, self.cell * 0.8)
        v = np.arange(-width / 2, width / 2 + 1e-9, self.cell * 0.8)
        uu, vv = np.meshgrid(u, v, indexing="ij")
        c, s = np.cos(yaw), np.sin(yaw)
        x = center[0] + c * uu - s * vv
        y = center[1] + s * uu + c * vv
        i = ((x - self.x0) / self.cell).astype(int).ravel()
        j = ((y - self.y0) / self.cell).astype(int).ravel()
        inside = (i >= 0) & (j >= 0) & (i < self.grid.shape[0]) & (j < self.grid.shape[1])
        return i[inside], j[inside], inside.all()

    def try_claim(self, center, length, width, yaw) -> bool:
        i, j, inside = self._cells(center, length, width, yaw)
        if not inside or self.grid[i, j].any():
            return False
        self.grid[i, j] = True
        return True


class _Builder(ObjectMaker):
    """Lays out one world; every random draw comes from one seeded generator, in a fixed order."""

    def __init__(
        self, config: WorldConfig, roads: list[np.ndarray], bounds, rng: np.random.Generator, terrain: Terrain
    ):
        self.roads = [resample(r, 0.5) for r in roads]
        super().__init__(config, rng, terrain, RoadIndex(self.roads))
        self.bounds = bounds
        self.occupancy = _Occupancy(bounds)
        self.car_slots: list[tuple[float, float, float]] = []
        self.catalogue = self.building_types() if config.repeat_types > 0 else None

    def _free_of_roads(self, center, length, width, yaw, clearance: float) -> bool:
        c, s = np.cos(yaw), np.sin(yaw)
        corners = np.array([[u, v] for u in (-length / 2, 0, length / 2) for v in (-width / 2, 0, width / 2)])
        pts = center + corners @ np.array([[c, s], [-s, c]])
        return bool(self.road_index.distance(pts).min() > clearance)

    def _on_own_road(self, xy, offset: float) -> bool:
        """True when the nearest road is the one the item was laid out along (not a crossing street)."""
        return bool(self.road_index.distance(xy)[0] > offset - 0.3)

    @staticmethod
    def _frame(road: np.ndarray):
        """Unit tangents, left normals and headings along a resampled centre line."""
        tangent = np.gradient(road, axis=0)
        tangent /= np.linalg.norm(tangent, axis=1, keepdims=True) + 1e-12
        normal = np.stack([-tangent[:, 1], tangent[:, 0]], axis=1)
        return tangent, normal, np.arctan2(tangent[:, 1], tangent[:, 0])

    def road_side(self, road: np.ndarray):
        """Kerbs, lamps, street trees, clutter and parked-car slots along both sides of one road."""
        rng, style, cfg = self.rng, self.style, self.config
        tangent, normal, yaw = self._frame(road)
        step = 0.5
        for side in (-1.0, 1.0):
            # kerb segments of 3 m (a 12-15 cm step: a line in the DEM)
            if style.sidewalk > 0:
                for k in range(3, len(road) - 3, 6):
                    xy = road[k] + side * normal[k] * (self.half + 0.15)
                    if self._on_own_road(xy, self.half + 0.15):
                        top = float(self.terrain.height(xy[0], xy[1])) + rng.uniform(0.12, 0.16) - 0.015 * self.half
                        self.static.box(xy, top - 0.45, (3.05, 0.3, 0.45), yaw[k], "concrete")
            for spacing, offset, kind in (
                (style.lamp_spacing / max(cfg.clutter, 1e-6), self.half + 0.7, "lamp"),
                (style.street_tree_spacing / max(cfg.vegetation, 1e-6), self.half + 1.6, "tree"),
                (5.0 / max(cfg.clutter, 1e-6), self.half + 1.0, "clutter"),
                (style.car_spacing / max(cfg.parked_cars, 1e-6), self.half - 1.2, "car"),
            ):
                if spacing <= 0 or not np.isfinite(spacing) or (kind == "clutter" and style.sidewalk == 0):
                    continue
                s = rng.uniform(0, spacing)
                while s < len(road) * step:
                    k = min(int(s / step), len(road) - 1)
                    xy = road[k] + side * normal[k] * offset
                    if self._on_own_road(xy, offset) or kind == "car":
                        self._road_item(kind, xy, yaw[k], offset)
                    s += spacing * rng.uniform(0.6, 1.4) if kind != "lamp" else spacing

    def _road_item(self, kind: str, xy, yaw: float, offset: float):
        rng = self.rng
        if kind == "lamp":
            if self.occupancy.try_claim(xy, 0.6, 0.6, yaw):
                base = self.base_height(xy[0], xy[1], 0.3)
                height = rng.uniform(5.0, 8.0)
                self.static.cylinder(xy, base, 0.09, height, "metal")
                self.static.box(xy, base + height, (1.2, 0.3, 0.15), yaw + np.pi / 2, "metal")
        elif kind == "tree":
            if self.occupancy.try_claim(xy, 1.0, 1.0, yaw):
                self.tree(xy, scale=0.8)
        elif kind == "clutter":
            if self.occupancy.try_claim(xy, 1.0, 1.0, yaw) and rng.random() < 0.5:
                base = self.base_height(xy[0], xy[1], 1.0)
                choice = rng.integers(0, 4)
                if choice == 0:  # bollard
                    self.static.cylinder(xy, base, 0.1, 1.1, "metal")
                elif choice == 1:  # bin
                    self.static.box(xy, base, (0.7, 0.7, 1.3), yaw, "car_paint")
                elif choice == 2:  # bench
                    self.static.box(xy, base, (1.8, 0.6, 0.9), yaw, "concrete")
                else:  # sign post
                    self.static.cylinder(xy, base, 0.05, 2.6, "metal")
                    self.static.box(xy, base + 2.2, (0.1, 0.7, 0.6), yaw, "metal")
        elif kind == "car":
            # only where no other road is closer than this one's edge (not inside junctions)
            if self.road_index.distance(xy)[0] > offset - 0.3 and self.occupancy.try_claim(xy, 5.5, 2.2, yaw):
                self.car_slots.append((float(xy[0]), float(xy[1]), float(yaw)))

    def frontage(self, road: np.ndarray, side: float):
        """Buildings (town / suburb) facing the road, with hedges and fences between garden plots."""
        style = self.style
        if style.building == "none":
            return
        rng = self.rng
        tangent, normal, _ = self._frame(road)
        arc = 0.5 * np.arange(len(road))
        s = rng.uniform(0.0, 10.0)
        slot = 0
        while s < arc[-1] - 8.0:
            spec = self.catalogue[slot % len(self.catalogue)] if self.catalogue else self.building_spec()
            slot += 1
            length = spec["length"]
            k = min(int((s + length / 2) / 0.5), len(road) - 1)
            yaw = float(np.arctan2(tangent[k, 1], tangent[k, 0])) + (np.pi if side < 0 else 0.0)
            if not self.catalogue:
                yaw += rng.normal(0.0, np.radians(3.0))
            gap = spec["gap"]
            placed = False
            # a plot too shallow for this building (the block's far side is built up) gets a shallower one
            for shrink in (1.0,) if self.catalogue else (1.0, 0.7, 0.5):
                depth = spec["depth"] * shrink
                xy = road[k] + side * normal[k] * (self.half + spec["setback"] + depth / 2)
                if self._free_of_roads(xy, length, depth, yaw, self.half + 1.5) and self.occupancy.try_claim(
                    xy, length + 0.5, depth + 0.5, yaw
                ):
                    placed = True
                    break
            if placed:
                self.building(xy, yaw, {**spec, "depth": depth})
                inner, outer = self.half + style.sidewalk + 0.4, self.half + spec["setback"] - 0.4
                boundary = rng.random()  # the plot's front boundary: hedge, fence / low wall, or open
                if style.hedges and outer - inner > 1.0 and boundary < 0.8:
                    start = road[k] + side * normal[k] * inner - tangent[k] * (length / 2 + gap / 2)
                    if self._free_of_roads(start, 0.5, 0.5, 0.0, self.half + style.sidewalk):
                        if boundary < 0.45:
                            self.hedge(start, tangent[k], length + gap * 0.8)
                        else:
                            self.fence(start, tangent[k], length + gap * 0.8)
                if outer - inner > 0.5:  # front garden: shrubs and low vegetation
                    for _ in range(rng.poisson(length * 0.8 * self.config.vegetation)):
                        u, v = rng.uniform(-length / 2, length / 2), rng.uniform(inner, outer)
                        p = road[k] + side * normal[k] * v + tangent[k] * u
                        if self._free_of_roads(p, 0.5, 0.5, 0.0, self.half + style.sidewalk):
                            self.bush(p) if rng.random() < 0.4 else self.tuft(p)
                if style.building == "house" and gap > 3.0 and rng.random() < 0.6:
                    start = xy - tangent[k] * (length / 2 + gap / 2) - side * normal[k] * (depth / 2)
                    self.fence(start, side * normal[k], depth + spec["setback"] - 1.5)
                if style.building == "house" and rng.random() < 0.5:
                    drive = road[k] + side * normal[k] * (self.half + 3.0) + tangent[k] * (length / 2 + gap / 2)
                    if self.occupancy.try_claim(drive, 2.2, 5.0, yaw):
                        self.car_slots.append((float(drive[0]), float(drive[1]), yaw + np.pi / 2))
            elif self.config.style == "town" and self.config.clutter > 0 and rng.random() < 0.5:
                wall_start = road[k] + side * normal[k] * (self.half + spec["setback"]) - tangent[k] * length / 2
                if self._free_of_roads(wall_start, 0.5, 0.5, 0.0, self.half + 1.0):
                    self.fence(wall_start, tangent[k], length)
            s += length + gap

    def scatter(self):
        """Trees, bushes and the odd shed in the space left between roads and buildings."""
        rng, style, cfg = self.rng, self.style, self.config
        xmin, ymin, xmax, ymax = self.bounds
        area = (xmax - xmin) * (ymax - ymin)
        for kind, density in (
            ("tree", style.scatter_trees),
            ("bush", style.scatter_bushes),
            ("tuft", style.scatter_tufts),
        ):
            count = rng.poisson(density * cfg.vegetation * area / 100.0)
            xy = np.stack([rng.uniform(xmin + 2, xmax - 2, count), rng.uniform(ymin + 2, ymax - 2, count)], 1)
            clear = self.road_index.distance(xy) > self.half + style.sidewalk + 0.5
            place = {"tree": self.tree, "bush": self.bush, "tuft": self.tuft}[kind]
            size = {"tree": 1.6, "bush": 1.0, "tuft": 0.5}[kind]
            for p in xy[clear]:
                if self.occupancy.try_claim(p, size, size, 0.0):
                    place(p)
        if style.building == "none" and cfg.clutter > 0:
            for _ in range(rng.poisson(area / 20000.0 * cfg.clutter)):
                p = np.array([rng.uniform(xmin, xmax), rng.uniform(ymin, ymax)])
                yaw = rng.uniform(0, np.pi)
                size = rng.uniform(3.0, 8.0, 2)
                if self.road_index.distance(p)[0] > self.half + size.max() and self.occupancy.try_claim(
                    p, size[0] + 1, size[1] + 1, yaw
                ):
                    self.static.box(
                        p,
                        self.base_height(p[0], p[1], size.max()),
                        (size[0], size[1], rng.uniform(2.5, 4.0)),
                        yaw,
                        "facade",
                    )

    def ground(self):
        """Terrain mesh: asphalt on the roads, concrete sidewalks, rough grass elsewhere."""
        cfg = self.config
        vertices, faces = self.terrain.mesh(self.bounds, cfg.terrain_cell)
        dist = self.road_index.distance(vertices[:, :2])
        vertices[:, 2] += self.cross_profile(dist)
        off_road = dist > self.half + self.style.sidewalk
        vertices[off_road, 2] += self.rng.uniform(-cfg.ground_roughness, cfg.ground_roughness, off_road.sum())
        paved = ~off_road  # patches and wear: a few centimetres
        vertices[paved, 2] += self.rng.uniform(-0.02, 0.02, paved.sum())
        face_dist = dist[faces].mean(axis=1)
        for material, mask in (
            ("asphalt", face_dist <= self.half),
            ("concrete", (face_dist > self.half) & (face_dist <= self.half + self.style.sidewalk)),
            ("grass", face_dist > self.half + self.style.sidewalk),
        ):
            if mask.any():
                self.static.add(vertices, faces[mask], material)

    def plant_epochs(self) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
        """Foliage meshes for epoch 0 and a changed epoch 1 (none without vegetation change): of each plant,
        with probability vegetation_change / 2 cut down, as likely pruned or grown (x 0.5-1.5 about its
        foot), else unchanged. Drawn from its own generator: the rest of the world stays as it is."""
        if not self.plants:
            return []
        rng = np.random.default_rng([self.config.seed, 0x7EE5])
        share = self.config.vegetation_change
        before = [plant.build() for plant in self.plants]
        after = []
        for (v, f, m), u, scale in zip(
            before, rng.random(len(before)), rng.uniform(0.5, 1.5, len(before)), strict=True
        ):
            if u < share / 2:
                continue  # cut down
            if u < share:
                foot = np.array([v[:, 0].mean(), v[:, 1].mean(), v[:, 2].min()])
                v = foot + (v - foot) * scale
            after.append((v, f, m))
        return [concat_meshes(before), concat_meshes(after)]

    def parked_cars(self) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
        """Car meshes for epoch 0 and, with scene change, a changed epoch 1."""
        rng, cfg = self.rng, self.config
        slots = list(self.car_slots)
        rng.shuffle(slots)
        keep = rng.random(len(slots)) < 0.75  # not every slot is taken
        epoch0 = [s for s, k in zip(slots, keep, strict=True) if k]
        epochs = [epoch0]
        if cfg.scene_change > 0:
            changed = []
            for (x, y, yaw), taken in zip(slots, keep, strict=True):
                u = rng.random()
                if taken and u < cfg.scene_change / 2:
                    continue  # removed
                if taken and u < cfg.scene_change:
                    shift = rng.uniform(-1.5, 1.5)  # moved along the kerb
                    changed.append((x + np.cos(yaw) * shift, y + np.sin(yaw) * shift, yaw))
                elif taken or u < cfg.scene_change:  # kept, or newly parked in a free slot
                    changed.append((x, y, yaw))
            epochs.append(changed)
        meshes = []
        for cars in epochs:
            builder = MeshBuilder()
            for x, y, yaw in cars:
                self.car(np.array([x, y]), yaw, builder)
            meshes.append(builder.build())
        return meshes


def _layout(config: WorldConfig, rng: np.random.Generator, path_xy: np.ndarray | None):
    """The world's first draws: terrain, then the street grid and its roads (None and [] on a path)."""
    terrain = Terrain.random(rng, config.relief, config.max_slope, wavelength=config.hill_wavelength)
    grid, roads = grid_roads(config, rng) if path_xy is None else (None, [])
    return terrain, grid, roads


def world_layout(config: WorldConfig, path_xy: np.ndarray | None = None) -> tuple[Terrain, StreetGrid | None]:
    """(terrain, street grid) of ``build_world(config, path_xy)`` without building its objects (fast)."""
    terrain, grid, _ = _layout(config, np.random.default_rng([config.seed, 0x5EED]), path_xy)
    return terrain, grid


def build_world(config: WorldConfig, path_xy: np.ndarray | None = None) -> World:
    """Generate a world. With ``path_xy`` (a driven path, K x 2) the roads follow that path."""
    rng = np.random.default_rng([config.seed, 0x5EED])
    terrain, grid, roads = _layout(config, rng, path_xy)
    if path_xy is None:
        layout_roads = roads
    else:
        path_xy = np.asarray(path_xy, dtype=np.float64)
        if path_xy.ndim != 2 or path_xy.shape[1] != 2 or len(path_xy) < 2:
            raise ConfigError(f"world path must be K x 2 with K >= 2, got shape {path_xy.shape}")
        grid, roads = None, [path_xy]
        layout_roads = new_road_runs(path_xy, radius=config.half_width + 2.0) or [path_xy]
    all_pts = np.concatenate(roads)
    m = config.margin
    bounds = (
        float(np.floor(all_pts[:, 0].min() - m)),
        float(np.floor(all_pts[:, 1].min() - m)),
        float(np.ceil(all_pts[:, 0].max() + m)),
        float(np.ceil(all_pts[:, 1].max() + m)),
    )
    builder = _Builder(config, roads, bounds, rng, terrain)
    layout_roads = [resample(road, 0.5) for road in layout_roads]
    for road in layout_roads:
        for side in (-1.0, 1.0):
            builder.frontage(road, side)
    for road in layout_roads:
        builder.road_side(road)
    builder.scatter()
    builder.ground()
    return World(
        config,
        terrain,
        bounds,
        builder.roads,
        grid,
        builder.static.build(),
        builder.parked_cars(),
        builder.plant_epochs(),
    )
