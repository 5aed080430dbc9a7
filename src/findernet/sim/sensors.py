"""LiDAR sensor models: beam layout, range limits and the return model (noise, dropout, intensity).

The return model decides per ray whether an echo is detected: received power ~ albedo * cos(incidence)
/ range^2 against a soft threshold. That reproduces what real scans show: dense near returns,
sparse far ones, few returns from dark surfaces and from the ground at grazing angles.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace
from functools import cached_property

import numpy as np

from findernet.errors import ConfigError


def _hdl64_elevations() -> np.ndarray:
    """Velodyne HDL-64E: upper block +2.0 .. -8.33 deg (1/3 deg), lower block -8.83 .. -24.8 deg."""
    return np.concatenate([np.linspace(2.0, -8.33, 32), np.linspace(-8.83, -24.8, 32)])


@dataclass(frozen=True)
class Sensor:
    """A spinning multi-beam LiDAR; every field is saved in world.json."""

    name: str
    elevations_deg: tuple[float, ...]
    azimuth_step_deg: float
    min_range: float
    max_range: float
    range_noise: float  # m, std of the Gaussian range error
    dropout: float  # probability that a ray returns nothing regardless of the target
    power_range: float  # m: a white (albedo 1) target at normal incidence is detected half the time here
    power_softness: float  # width of the soft detection threshold (in log power)
    incidence_exponent: float  # echo power ~ cos(incidence) ** exponent
    intensity_noise: float
    ego_box: tuple[float, float, float, float, float, float] | None  # sensor-frame box hiding the vehicle
    beam_bias: float = 0.0  # m, std of each laser's fixed range offset (imperfect intrinsic calibration)
    calibration_seed: int = 0  # fixes the per-beam offsets: one seed = one physical unit
    rate_hz: float = 10.0
    motion_distortion: bool = False

    def __post_init__(self):
        if not self.elevations_deg or self.azimuth_step_deg <= 0:
            raise ConfigError(f"sensor {self.name}: needs beams and a positive azimuth step")
        if not 0 <= self.min_range < self.max_range:
            raise ConfigError(f"sensor {self.name}: need 0 <= min_range < max_range")
        if not 0 <= self.dropout < 1:
            raise ConfigError(f"sensor {self.name}: dropout must be in [0, 1), got {self.dropout}")
        if self.range_noise < 0 or self.intensity_noise < 0 or self.beam_bias < 0:
            raise ConfigError(f"sensor {self.name}: noise must be >= 0")

    @property
    def beams(self) -> int:
        return len(self.elevations_deg)

    @property
    def columns(self) -> int:
        return int(round(360.0 / self.azimuth_step_deg))

    @cached_property
    def directions(self) -> np.ndarray:
        """Unit ray directions in the sensor frame (x forward, y left, z up), column-major: C*B x 3."""
        az = np.radians(np.arange(self.columns) * self.azimuth_step_deg)
        el = np.radians(np.asarray(self.elevations_deg))
        azg, elg = np.meshgrid(az, el, indexing="ij")
        d = np.stack([np.cos(elg) * np.cos(azg), np.cos(elg) * np.sin(azg), np.sin(elg)], axis=-1)
        return d.reshape(-1, 3).astype(np.float32)

    @cached_property
    def range_offsets(self) -> np.ndarray:
        """Per-ray range offset (m) from the per-beam calibration bias; rings sit at slightly wrong heights."""
        bias = np.random.default_rng([self.calibration_seed, 0xCA11B]).normal(0.0, self.beam_bias, self.beams)
        return np.tile(bias, self.columns).astype(np.float32)

    @cached_property
    def fired(self) -> np.ndarray:
        """Indices of the rays not blocked by the vehicle: the ones worth casting."""
        return np.flatnonzero(~self.ego_blocked)

    @cached_property
    def column_of_ray(self) -> np.ndarray:
        return np.repeat(np.arange(self.columns), self.beams)

    @cached_property
    def ego_blocked(self) -> np.ndarray:
        """Rays that hit the carrying vehicle itself (removed, as real drivers do): slab test."""
        if self.ego_box is None:
            return np.zeros(len(self.directions), dtype=bool)
        lo = np.array(self.ego_box[0::2])
        hi = np.array(self.ego_box[1::2])
        d = self.directions
        with np.errstate(divide="ignore", invalid="ignore"):
            t1 = np.where(d != 0, lo / d, -np.inf)
            t2 = np.where(d != 0, hi / d, np.inf)
        inside = (lo < 0) & (hi > 0)
        t_near = np.where(d != 0, np.minimum(t1, t2), np.where(inside, -np.inf, np.inf)).max(axis=1)
        t_far = np.where(d != 0, np.maximum(t1, t2), np.where(inside, np.inf, -np.inf)).min(axis=1)
        return (t_far >= np.maximum(t_near, 0.0)) & (t_far > 0)

    def with_options(self, **values) -> Sensor:
        return replace(self, **values)

    def to_dict(self) -> dict:
        out = asdict(self)
        out["elevations_deg"] = [float(e) for e in self.elevations_deg]
        out["beams"] = self.beams
        out["columns"] = self.columns
        return out


# What the carrying platform hides (sensor frame, m). A car's body below its roof-mounted sensor hides the
# ground close in front and behind (fitted to the azimuths of the lowest KITTI beams, kitti00_head); a
# mapping drone carries its LiDAR under its body, which hides the sky straight above.
PLATFORM_BOXES = {"car": (-2.4, 2.2, -1.0, 1.0, -1.8, -0.78), "drone": (-0.35, 0.35, -0.35, 0.35, 0.05, 0.25)}
_CAR_BOX = PLATFORM_BOXES["car"]

SENSORS = {
    "hdl64": Sensor("hdl64", tuple(_hdl64_elevations()), 0.2, 0.9, 120.0, 0.03, 0.01, 110.0, 0.6, 0.5, 0.04,
                    _CAR_BOX, beam_bias=0.03),
    "vlp16": Sensor("vlp16", tuple(np.linspace(-15.0, 15.0, 16)), 0.2, 0.5, 100.0, 0.03, 0.01, 95.0, 0.6, 0.5,
                    0.05, _CAR_BOX, beam_bias=0.02),
    "os0-128": Sensor("os0-128", tuple(np.linspace(-45.0, 45.0, 128)), 0.35, 0.3, 100.0, 0.03, 0.01, 115.0, 0.6,
                      0.5, 0.05, _CAR_BOX, beam_bias=0.015),
}


def on_platform(sensor: Sensor, platform: str) -> Sensor:
    """The sensor as mounted on a car or a drone: the platform's body hides part of its view."""
    if platform not in PLATFORM_BOXES:
        raise ConfigError(f"unknown platform {platform!r}; choose one of {', '.join(PLATFORM_BOXES)}")
    return sensor.with_options(ego_box=PLATFORM_BOXES[platform])


def get_sensor(name: str, **options) -> Sensor:
    """A sensor model by name (hdl64, vlp16, os0-128), optionally with fields overridden."""
    key = name.lower().replace("_", "-")
    if key == "os0":
        key = "os0-128"
    if key not in SENSORS:
        raise ConfigError(f"unknown sensor {name!r}; choose one of {', '.join(SENSORS)}")
    sensor = SENSORS[key]
    return sensor.with_options(**options) if options else sensor
