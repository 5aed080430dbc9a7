"""LiDAR sensor models: beam layout, range limits and the return model (noise, dropout, intensity).

Two scan patterns: ``spin`` (a spinning multi-beam LiDAR: every sweep fires the same grid of beam
elevations x azimuth columns) and ``rosette`` (a Livox-like solid-state LiDAR behind two counter-rotating
Risley prisms: a few lasers trace a non-repetitive rosette inside a forward cone, so every frame fires a
different, deterministic set of directions). Either way ``Sensor.rays(frame)`` gives what one sweep fires.

The return model decides per ray whether an echo is detected: received power ~ albedo * cos(incidence)
/ range^2 against a soft threshold. That reproduces what real scans show: dense near returns,
sparse far ones, few returns from dark surfaces and from the ground at grazing angles.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from functools import cached_property
from typing import NamedTuple

import numpy as np

from findernet.config import Config
from findernet.errors import ConfigError

PATTERNS = ("spin", "rosette")


def _hdl64_elevations() -> np.ndarray:
    """Velodyne HDL-64E: upper block +2.0 .. -8.33 deg (1/3 deg), lower block -8.83 .. -24.8 deg."""
    return np.concatenate([np.linspace(2.0, -8.33, 32), np.linspace(-8.83, -24.8, 32)])


def _hdl32_elevations() -> np.ndarray:
    """Velodyne HDL-32E: 32 lasers from +10.67 to -30.67 deg, 1.33 deg apart (41.34 deg / 31)."""
    return np.linspace(10.67, -30.67, 32)


class Rays(NamedTuple):
    """What one sweep fires (rays hidden by the platform left out): sensor-frame unit directions (N x 3
    float32), firing time as a fraction of the sweep (N, in [0, 1)), the fixed per-laser range offset (N)
    and each ray's index in the sweep's full ray list (N)."""

    directions: np.ndarray
    fraction: np.ndarray
    offsets: np.ndarray
    index: np.ndarray


def box_blocked(directions: np.ndarray, box) -> np.ndarray:
    """Rays (from the sensor origin) that hit an axis-aligned sensor-frame box (xmin, xmax, ymin, ...)."""
    if box is None:
        return np.zeros(len(directions), dtype=bool)
    lo = np.array(box[0::2])
    hi = np.array(box[1::2])
    d = directions
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = np.where(d != 0, lo / d, -np.inf)
        t2 = np.where(d != 0, hi / d, np.inf)
    inside = (lo < 0) & (hi > 0)
    t_near = np.where(d != 0, np.minimum(t1, t2), np.where(inside, -np.inf, np.inf)).max(axis=1)
    t_far = np.where(d != 0, np.maximum(t1, t2), np.where(inside, np.inf, -np.inf)).min(axis=1)
    return (t_far >= np.maximum(t_near, 0.0)) & (t_far > 0)


@dataclass(frozen=True)
class Sensor(Config):
    """A LiDAR: its scan pattern, ranges and return model; every field is saved in world.json.

    ``spin``: ``elevations_deg`` are the beams, fired every ``azimuth_step_deg`` round the full circle.
    ``rosette``: ``elevations_deg`` are the lasers' fixed vertical offsets behind the prisms, the pattern
    fills a cone of ``fov_deg`` (full angle) round +x with ``rays_per_frame`` rays per sweep, the prisms
    turning at ``prism_hz`` (revolutions per second, opposite signs: counter-rotating; an irrational ratio
    makes the rosette never repeat); ``azimuth_step_deg`` is unused.
    """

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
    pattern: str = "spin"  # spin | rosette
    fov_deg: float = 360.0  # rosette: full cone angle round the sensor's +x axis
    rays_per_frame: int = 0  # rosette: rays fired per sweep (all lasers)
    prism_hz: tuple[float, float] = (0.0, 0.0)  # rosette: revolutions per second of the two prisms

    def __post_init__(self):
        if self.pattern not in PATTERNS:
            raise ConfigError(
                f"sensor {self.name}: unknown pattern {self.pattern!r}; choose one of {', '.join(PATTERNS)}"
            )
        if not self.elevations_deg:
            raise ConfigError(f"sensor {self.name}: needs beams")
        if self.pattern == "spin" and self.azimuth_step_deg <= 0:
            raise ConfigError(f"sensor {self.name}: needs beams and a positive azimuth step")
        if self.pattern == "rosette":
            if not 0 < self.fov_deg < 180:
                raise ConfigError(f"sensor {self.name}: rosette fov_deg must be in (0, 180), got {self.fov_deg}")
            if self.rays_per_frame < self.beams:
                raise ConfigError(f"sensor {self.name}: rays_per_frame must be >= the {self.beams} lasers")
            if self.prism_hz[0] == 0 or self.prism_hz[1] == 0 or self.rate_hz <= 0:
                raise ConfigError(f"sensor {self.name}: rosette needs two non-zero prism_hz and rate_hz > 0")
            if max(abs(e) for e in self.elevations_deg) >= self.fov_deg / 2:
                raise ConfigError(f"sensor {self.name}: laser offsets must stay inside the {self.fov_deg} deg cone")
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
        """Firing times per sweep: azimuth columns (spin) or samples per laser (rosette)."""
        if self.pattern == "rosette":
            return self.rays_per_frame // self.beams
        return int(round(360.0 / self.azimuth_step_deg))

    @cached_property
    def directions(self) -> np.ndarray:
        """Unit ray directions in the sensor frame (x forward, y left, z up), column-major: C*B x 3.

        A rosette sensor fires other directions every frame: this is frame 0's (``ray_directions``)."""
        if self.pattern == "rosette":
            return self.ray_directions(0)
        az = np.radians(np.arange(self.columns) * self.azimuth_step_deg)
        el = np.radians(np.asarray(self.elevations_deg))
        azg, elg = np.meshgrid(az, el, indexing="ij")
        d = np.stack([np.cos(elg) * np.cos(azg), np.cos(elg) * np.sin(azg), np.sin(elg)], axis=-1)
        return d.reshape(-1, 3).astype(np.float32)

    def ray_directions(self, frame: int = 0) -> np.ndarray:
        """All ray directions of sweep ``frame`` (C*B x 3 float32, column-major like ``directions``).

        Rosette: at time t the two prisms deflect the beam by (R/2) (e^{i w1 t} + e^{i w2 t}) in the
        angular plane (horizontal left, vertical up, degrees), each laser adding its vertical offset;
        R keeps every laser inside the cone. Sweep ``frame`` covers t in [frame, frame + 1) / rate_hz, so
        consecutive frames continue the rosette and (with an irrational prism ratio) never repeat.
        """
        if self.pattern == "spin":
            return self.directions
        t = (int(frame) + np.arange(self.columns) / self.columns) / self.rate_hz
        w1, w2 = 2 * np.pi * self.prism_hz[0], 2 * np.pi * self.prism_hz[1]
        radius = self.fov_deg / 2 - max(abs(e) for e in self.elevations_deg)
        u = radius / 2 * (np.cos(w1 * t) + np.cos(w2 * t))  # left, deg
        v = radius / 2 * (np.sin(w1 * t) + np.sin(w2 * t))  # up, deg
        u = np.repeat(u, self.beams)
        v = np.repeat(v, self.beams) + np.tile(np.asarray(self.elevations_deg), self.columns)
        theta = np.radians(np.hypot(u, v))  # angle from the optical axis (+x)
        phi = np.arctan2(v, u)
        d = np.stack([np.cos(theta), np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi)], axis=1)
        return d.astype(np.float32)

    def rays(self, frame: int = 0) -> Rays:
        """The rays sweep ``frame`` fires, those hidden by the platform left out (see ``Rays``)."""
        if self.pattern == "spin":
            return self._spin_rays
        d = self.ray_directions(frame)
        keep = np.flatnonzero(~box_blocked(d, self.ego_box))
        return Rays(d[keep], self.column_of_ray[keep] / self.columns, self.range_offsets[keep], keep)

    @cached_property
    def _spin_rays(self) -> Rays:
        fired = self.fired
        return Rays(self.directions[fired], self.column_of_ray[fired] / self.columns, self.range_offsets[fired], fired)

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
        """Rays of ``directions`` that hit the carrying vehicle itself (removed, as real drivers do)."""
        return box_blocked(self.directions, self.ego_box)

    def with_options(self, **values) -> Sensor:
        return replace(self, **values)

    def to_dict(self) -> dict:
        """The fields (angles as plain floats) plus the derived beam and column counts."""
        out = super().to_dict()
        out["elevations_deg"] = [float(e) for e in self.elevations_deg]
        out["prism_hz"] = [float(f) for f in self.prism_hz]
        out["beams"] = self.beams
        out["columns"] = self.columns
        return out


# What the carrying platform hides (sensor frame, m). A car's body below its roof-mounted sensor hides the
# ground close in front and behind (fitted to the azimuths of the lowest KITTI beams, kitti00_head); a
# mapping drone carries its LiDAR under its body, which hides the sky straight above; a quadruped carries it on
# the front of its back (the body behind and below it); a person holds it in front of the chest.
PLATFORM_BOXES = {
    "car": (-2.4, 2.2, -1.0, 1.0, -1.8, -0.78),
    "drone": (-0.35, 0.35, -0.35, 0.35, 0.05, 0.25),
    "legged": (-0.9, 0.15, -0.25, 0.25, -0.4, -0.05),
    "handheld": (-0.6, -0.15, -0.3, 0.3, -1.4, 0.35),
}
# A forward-looking (rosette) sensor sits at the front edge of the car's roof: only the bonnet, from ~1.2 m
# ahead and ~0.75 m below it, shows at the bottom of its cone.
FRONT_MOUNT_BOXES = {"car": (-3.4, 1.2, -1.0, 1.0, -1.8, -0.75)}
_CAR_BOX = PLATFORM_BOXES["car"]

# One sensor a row: the table reads better than one argument a line.
# fmt: off
SENSORS = {
    "hdl64": Sensor("hdl64", tuple(_hdl64_elevations()), 0.2, 0.9, 120.0, 0.03, 0.01, 110.0, 0.6, 0.5, 0.04,
                    _CAR_BOX, beam_bias=0.03),
    "vlp16": Sensor("vlp16", tuple(np.linspace(-15.0, 15.0, 16)), 0.2, 0.5, 100.0, 0.03, 0.01, 95.0, 0.6, 0.5,
                    0.05, _CAR_BOX, beam_bias=0.02),
    "os0-128": Sensor("os0-128", tuple(np.linspace(-45.0, 45.0, 128)), 0.35, 0.3, 100.0, 0.03, 0.01, 115.0, 0.6,
                      0.5, 0.05, _CAR_BOX, beam_bias=0.015),
    # Velodyne HDL-32E: 32 beams +10.67 .. -30.67 deg (1.33 deg apart), 0.16 deg at 10 Hz (2250 columns),
    # 100 m, +-2 cm; minimum range ~1 m.
    "hdl32": Sensor("hdl32", tuple(_hdl32_elevations()), 0.16, 1.0, 100.0, 0.02, 0.01, 95.0, 0.6, 0.5, 0.05,
                    _CAR_BOX, beam_bias=0.025),
    # Ouster OS1-64: 64 beams evenly over 45 deg (+-22.5), 1024 columns (0.35 deg), 120 m; minimum range 0.3 m.
    "os1-64": Sensor("os1-64", tuple(np.linspace(-22.5, 22.5, 64)), 360.0 / 1024, 0.3, 120.0, 0.03, 0.01, 110.0,
                     0.6, 0.5, 0.05, _CAR_BOX, beam_bias=0.015),
    # Livox Avia / Mid-70-like solid state (datasheets): a 70.4 deg circular field of view straight ahead,
    # non-repetitive scanning, 6 lasers (Avia), 240k points/s -> 24000 rays per 10 Hz frame, 190 m at 80 %
    # reflectivity (~70 m at 10 %), +-2 cm, minimum range 1 m. Approximations (not from a datasheet): the
    # prism rates (7294 rpm and -1/golden ratio of it: ~20 petal passes per frame, a pattern that never
    # repeats) and the lasers' vertical spread (6 offsets 0.6 deg apart).
    "livox": Sensor("livox", tuple(np.linspace(-1.5, 1.5, 6)), 0.0, 1.0, 190.0, 0.02, 0.01, 215.0, 0.6, 0.5,
                    0.05, FRONT_MOUNT_BOXES["car"], beam_bias=0.02, pattern="rosette", fov_deg=70.4,
                    rays_per_frame=24000, prism_hz=(7294.0 / 60, -7294.0 / 60 * (np.sqrt(5.0) - 1) / 2)),
}
# fmt: on


def on_platform(sensor: Sensor, platform: str) -> Sensor:
    """The sensor as mounted on a car or a drone: the platform's body hides part of its view (a rosette
    sensor looks forward from the front of a car's roof: ``FRONT_MOUNT_BOXES``)."""
    if platform not in PLATFORM_BOXES:
        raise ConfigError(f"unknown platform {platform!r}; choose one of {', '.join(PLATFORM_BOXES)}")
    front = FRONT_MOUNT_BOXES.get(platform) if sensor.pattern == "rosette" else None
    return sensor.with_options(ego_box=front or PLATFORM_BOXES[platform])


SENSOR_ALIASES = {"os0": "os0-128", "os1": "os1-64", "avia": "livox", "mid-70": "livox", "mid70": "livox"}


def get_sensor(name: str, **options) -> Sensor:
    """A sensor model by name (hdl64, hdl32, vlp16, os0-128, os1-64, livox), optionally with fields overridden."""
    key = name.lower().replace("_", "-")
    key = SENSOR_ALIASES.get(key, key)
    if key not in SENSORS:
        raise ConfigError(f"unknown sensor {name!r}; choose one of {', '.join(SENSORS)}")
    sensor = SENSORS[key]
    return sensor.with_options(**options) if options else sensor
