"""Single objects of a world on its ground: trees, bushes, low plants, hedges, fences, cars and buildings."""

from __future__ import annotations

import numpy as np

from findernet.sim.meshes import MeshBuilder
from findernet.sim.terrain import Terrain
from findernet.sim.worlds.config import STYLES, WorldConfig
from findernet.sim.worlds.roads import RoadIndex


class ObjectMaker:
    """Draws objects into the static mesh (or, with vegetation change, one mesh per plant's foliage), standing
    on the terrain and the roads' cross profile; every draw comes from the world's one generator."""

    def __init__(self, config: WorldConfig, rng: np.random.Generator, terrain: Terrain, road_index: RoadIndex):
        self.config = config
        self.style = STYLES[config.style]
        self.rng = rng
        self.terrain = terrain
        self.road_index = road_index
        self.static = MeshBuilder()
        self.plants: list[MeshBuilder] = []  # with vegetation change: one mesh per plant's foliage
        self.half = config.half_width

    def ground_z(self, x, y) -> float:
        """Surface height at (x, y): terrain plus the road's cross profile."""
        dist = self.road_index.distance((x, y))
        return float(self.terrain.height(x, y) + self.cross_profile(dist)[0])

    def base_height(self, x, y, extent: float) -> float:
        """Ground height under an object's footprint, sunk so that slopes never show a gap below it."""
        gx, gy = self.terrain.gradient(x, y)
        return self.ground_z(x, y) - np.hypot(gx, gy) * extent / 2 - 0.2

    def cross_profile(self, dist: np.ndarray) -> np.ndarray:
        """Height offset by distance from the road centre: camber, a raised sidewalk, rising verges."""
        edge = self.half + self.style.sidewalk
        kerb = 0.14 if self.style.sidewalk > 0 else 0.0
        camber = -0.015 * np.minimum(dist, self.half)
        verge = np.where(dist > self.half, kerb, 0.0) + np.clip(0.03 * (dist - edge), 0.0, 0.4)
        return camber + verge

    def _foliage(self) -> MeshBuilder:
        """Where one plant's foliage goes: the static mesh, or with vegetation change its own mesh (so that
        it can change between epochs)."""
        if self.config.vegetation_change <= 0:
            return self.static
        builder = MeshBuilder()
        self.plants.append(builder)
        return builder

    def tree(self, xy, scale: float = 1.0, conifer: bool | None = None):
        rng = self.rng
        if conifer is None:
            conifer = self.config.style == "forest" and rng.random() < 0.6
        height = rng.uniform(4.0, 12.0) * scale
        trunk_r = rng.uniform(0.12, 0.35) * scale
        base = self.base_height(xy[0], xy[1], 1.0)
        if conifer:
            crown_r = rng.uniform(1.2, 2.5) * scale
            self.static.cylinder(xy, base, trunk_r, height * 0.5, "bark")
            self._foliage().blob(
                (xy[0], xy[1], base + height * 0.55), (crown_r, crown_r, height * 0.45), rng, roughness=0.35
            )
            return
        trunk_h = height * rng.uniform(0.3, 0.5)
        crown_r = rng.uniform(1.5, 4.0) * scale
        self.static.cylinder(xy, base, trunk_r, trunk_h + crown_r * 0.5, "bark")
        crown = self._foliage()
        for _ in range(rng.integers(1, 4)):
            offset = rng.normal(0.0, crown_r * 0.3, 3)
            radii = crown_r * rng.uniform(0.6, 1.0, 3) * (1.0, 1.0, 0.9)
            crown.blob(
                (xy[0] + offset[0], xy[1] + offset[1], base + trunk_h + crown_r * 0.8 + offset[2]),
                radii,
                rng,
                roughness=0.3,
            )

    def bush(self, xy):
        rng = self.rng
        r = rng.uniform(0.4, 1.4)
        base = self.base_height(xy[0], xy[1], r)
        self._foliage().blob(
            (xy[0], xy[1], base + r * 0.6), (r, r * rng.uniform(0.7, 1.3), r * 0.8), rng, roughness=0.35, subdivisions=1
        )

    def tuft(self, xy):
        """Low vegetation: a coarse, flattened blob 0.1-0.6 m high."""
        rng = self.rng
        r = rng.uniform(0.2, 0.7)
        height = rng.uniform(0.1, 0.6)
        self._foliage().blob(
            (xy[0], xy[1], self.ground_z(xy[0], xy[1]) - 0.05), (r, r, height), rng, roughness=0.4, subdivisions=0
        )

    def hedge(self, start, direction, length: float):
        """A hedge of short segments with varying height and width (irregular top)."""
        rng = self.rng
        yaw = float(np.arctan2(direction[1], direction[0]))
        height = rng.uniform(0.9, 1.8)
        s = 0.0
        while s < length:
            seg = min(rng.uniform(0.8, 1.6), length - s)
            xy = start + direction * (s + seg / 2)
            base = self.base_height(xy[0], xy[1], seg)
            self.static.box(
                xy, base, (seg, rng.uniform(0.7, 1.1), height + 0.2 + rng.uniform(-0.15, 0.15)), yaw, "foliage"
            )
            s += seg

    def fence(self, start, direction, length: float):
        rng = self.rng
        yaw = float(np.arctan2(direction[1], direction[0]))
        height = rng.uniform(1.0, 2.0)
        solid = rng.random() < 0.5
        s = 0.0
        while s < length:
            xy = start + direction * s
            base = self.base_height(xy[0], xy[1], 0.3)
            self.static.box(xy, base, (0.12, 0.12, height + 0.3), yaw, "metal")
            if solid:
                seg = min(2.5, length - s)
                mid = start + direction * (s + seg / 2)
                self.static.box(mid, self.base_height(mid[0], mid[1], seg), (seg, 0.05, height + 0.1), yaw, "concrete")
            s += 2.5

    def car(self, xy, yaw, builder: MeshBuilder):
        rng = self.rng
        length, width = rng.uniform(3.8, 4.9), rng.uniform(1.65, 1.9)
        base = self.base_height(xy[0], xy[1], length) + 0.2
        body_h = rng.uniform(0.75, 1.0)
        builder.box(xy, base + 0.25, (length, width, body_h), yaw, "car_paint")
        cabin_shift = rng.uniform(-0.4, 0.1) * length * 0.3
        cabin_xy = (xy[0] + np.cos(yaw) * cabin_shift, xy[1] + np.sin(yaw) * cabin_shift)
        builder.box(
            cabin_xy,
            base + 0.25 + body_h,
            (length * rng.uniform(0.45, 0.6), width * 0.92, rng.uniform(0.45, 0.65)),
            yaw,
            "glass",
        )

    def building_types(self) -> list[dict]:
        """Look-alike building types: the same footprint, height and details repeated along streets."""
        return [self.building_spec() for _ in range(self.config.repeat_types)]

    def building_spec(self) -> dict:
        rng = self.rng
        if self.style.building == "house":
            spec = {
                "length": rng.uniform(8.0, 14.0),
                "depth": rng.uniform(8.0, 12.0),
                "height": rng.uniform(3.0, 6.5),
                "roof": rng.uniform(1.5, 3.5),
            }
        else:
            spec = {
                "length": rng.uniform(10.0, 30.0),
                "depth": rng.uniform(10.0, 20.0),
                "height": rng.uniform(6.0, 22.0),
                "roof": 0.0,
            }
        spec["details"] = [
            (
                rng.uniform(-0.4, 0.4),
                rng.uniform(-0.4, 0.4),
                rng.uniform(0.8, 3.0),
                rng.uniform(0.8, 3.0),
                rng.uniform(0.4, 2.0),
            )
            for _ in range(rng.integers(0, 5))
        ]
        wing = (rng.uniform(0.3, 0.8), rng.uniform(0.3, 0.7), rng.uniform(0.4, 1.0))
        spec["wing"] = wing if rng.random() < 0.5 else None
        spec["balconies"] = rng.random() < 0.5
        spec["setback"] = rng.uniform(*self.style.frontage_setback)
        spec["gap"] = rng.uniform(*self.style.frontage_gap)
        return spec

    def building(self, xy, yaw: float, spec: dict):
        """Main volume + optional wing, roof details (plant, chimneys), balconies on the street side."""
        rng = self.rng
        length, depth, height = spec["length"], spec["depth"], spec["height"]
        base = self.base_height(xy[0], xy[1], max(length, depth))
        top = base + 0.2 + height
        self.static.box(xy, base, (length, depth, top - base), yaw, "facade")
        c, s = np.cos(yaw), np.sin(yaw)
        along, across = np.array([c, s]), np.array([-s, c])  # across points away from the road
        if spec["roof"] > 0:
            for frac in (0.25, 0.5, 0.75):  # a stepped gable: half height at the eaves, full at the ridge
                self.static.box(
                    xy + across * depth * (frac - 0.5) * 0.8,
                    top,
                    (length, depth * 0.3, spec["roof"] * (1 - 2 * abs(frac - 0.5))),
                    yaw,
                    "roof",
                )
        for du, dv, lu, lv, h in spec["details"]:
            self.static.box(xy + along * du * length + across * dv * depth, top, (lu, lv, h), yaw, "roof")
        if spec["wing"] is not None:
            fl, fd, fh = spec["wing"]
            wing_xy = xy + across * depth * (0.5 + fd / 2) + along * length * (0.5 - fl / 2) * rng.choice([-1, 1])
            self.static.box(wing_xy, base, (length * fl, depth * fd, (top - base) * fh), yaw, "facade")
        # windows on the street side: glass returns little, so the facade shows holes by floor
        for floor in np.arange(0.9, height - 1.0, 3.0):
            for u in np.arange(-length / 2 + 1.5, length / 2 - 1.0, 2.6):
                w_xy = xy + along * (u + 0.6) - across * (depth / 2 + 0.05)
                self.static.box(w_xy, base + 0.2 + floor, (1.2, 0.06, 1.4), yaw, "glass")
        if spec["balconies"] and height > 5:
            for floor in np.arange(3.0, height - 1.0, 3.0):
                for u in np.linspace(-0.35, 0.35, max(1, int(length / 6))):
                    if rng.random() < 0.6:
                        b_xy = xy + along * u * length - across * (depth / 2 + 0.6)
                        self.static.box(b_xy, base + 0.2 + floor, (2.4, 1.2, 0.2), yaw, "concrete")
                        self.static.box(b_xy - across * 0.55, base + 0.4 + floor, (2.4, 0.08, 1.0), yaw, "metal")
