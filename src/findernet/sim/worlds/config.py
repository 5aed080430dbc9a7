"""World parameters: ``WorldConfig`` (saved in world.json) and the densities and sizes of each style."""

from __future__ import annotations

from dataclasses import dataclass

from findernet.config import Config
from findernet.errors import ConfigError

WORLD_STYLES = ("town", "suburb", "park", "forest")


@dataclass(frozen=True)
class WorldConfig(Config):
    """Every parameter of a world; with the seed it fixes the world exactly (saved in world.json)."""

    style: str = "town"
    seed: int = 0
    blocks: int = 4  # street-grid blocks per side (grid worlds)
    block_size: tuple[float, float] = (55.0, 85.0)  # m, range of block side lengths
    road_half_width: float = 0.0  # m; 0 = the style's default
    margin: float = 60.0  # m of world beyond the outermost road
    relief: float = 1.5  # m, amplitude of the terrain undulation
    max_slope: float = 0.02  # steepest global tilt, m per m
    hill_wavelength: tuple[float, float] = (60.0, 300.0)  # m, range of the undulation's wavelengths
    ground_roughness: float = 0.12  # m, off-road ground jitter (grass, soil)
    vegetation: float = 1.0  # multiplier on the style's tree / bush density
    clutter: float = 1.0  # multiplier on street furniture (lamps, bins, bollards, walls)
    repeat_types: int = 0  # > 0: buildings drawn from this many look-alike types (hard preset)
    parked_cars: float = 1.0  # multiplier on the parked-car density
    scene_change: float = 0.0  # share of parked cars removed / moved / added in epoch 1
    vegetation_change: float = 0.0  # share of bushes / low plants / tree crowns removed or resized in epoch 1
    terrain_cell: float = 1.0  # m, terrain mesh resolution

    def __post_init__(self):
        if self.style not in WORLD_STYLES:
            raise ConfigError(f"unknown world {self.style!r}; choose one of {', '.join(WORLD_STYLES)}")
        if self.blocks < 1:
            raise ConfigError(f"world blocks must be >= 1, got {self.blocks}")
        lo, hi = self.block_size
        if not 10.0 <= lo <= hi:
            raise ConfigError(f"world block_size must satisfy 10 <= min <= max, got {self.block_size}")
        for name in ("vegetation", "clutter", "parked_cars", "relief", "max_slope", "ground_roughness"):
            if getattr(self, name) < 0:
                raise ConfigError(f"world {name} must be >= 0, got {getattr(self, name)}")
        for name in ("scene_change", "vegetation_change"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ConfigError(f"world {name} must be in [0, 1], got {getattr(self, name)}")
        if self.terrain_cell <= 0:
            raise ConfigError(f"world terrain_cell must be positive, got {self.terrain_cell}")
        if not 0 < self.hill_wavelength[0] <= self.hill_wavelength[1]:
            raise ConfigError(f"world hill_wavelength must satisfy 0 < min <= max, got {self.hill_wavelength}")

    @property
    def half_width(self) -> float:
        if self.road_half_width > 0:
            return self.road_half_width
        return {"town": 6.5, "suburb": 5.5, "park": 2.5, "forest": 2.5}[self.style]

    def to_dict(self) -> dict:
        """The fields, with road_half_width resolved to the style's default when it is 0."""
        out = super().to_dict()
        out["road_half_width"] = self.half_width
        return out


@dataclass(frozen=True)
class WorldStyle:
    """Densities and sizes of one world style."""

    building: str  # "block" (town), "house" (suburb), "none"
    frontage_setback: tuple[float, float]
    frontage_gap: tuple[float, float]
    street_tree_spacing: float  # 0 = none
    lamp_spacing: float
    car_spacing: float
    scatter_trees: float  # per 100 m^2
    scatter_bushes: float
    scatter_tufts: float  # low vegetation (weeds, grass clumps, shrubs below knee height)
    hedges: bool
    sidewalk: float  # m of concrete beside the road (0 = grass verge)


STYLES = {
    "town": WorldStyle("block", (3.0, 7.0), (0.0, 6.0), 9.0, 28.0, 10.0, 0.08, 0.6, 3.0, True, 3.0),
    "suburb": WorldStyle("house", (6.0, 10.0), (7.0, 14.0), 18.0, 35.0, 12.0, 0.10, 0.25, 2.0, True, 1.5),
    "park": WorldStyle("none", (0, 0), (0, 0), 10.0, 30.0, 0.0, 0.6, 0.8, 4.0, True, 0.0),
    "forest": WorldStyle("none", (0, 0), (0, 0), 0.0, 0.0, 0.0, 2.2, 1.2, 5.0, False, 0.0),
}
