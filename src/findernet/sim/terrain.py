"""Non-flat ground: a smooth seeded height field (tilt + long-wave undulation) and its mesh.

Slopes and undulation of a few metres over 100 m make the ground plane only locally dominant,
which is what the canonicalizer has to cope with on real drives. ``TERRAINS`` names WorldConfig
settings: ``rolling`` (the default), ``flat`` and ``hilly`` (~9 m of relief over 250 m, grades ~10 %, up to ~15 %).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# Named ground shapes: WorldConfig overrides (relief m, max_slope m/m, hill_wavelength m).
TERRAINS: dict[str, dict] = {
    "rolling": {},
    "flat": {"relief": 0.0, "max_slope": 0.0},
    "hilly": {"relief": 6.0, "max_slope": 0.03, "hill_wavelength": (120.0, 300.0)},
}


@dataclass(frozen=True)
class Terrain:
    """h(x, y) = tilt . (x, y) + sum_k a_k sin(2 pi f_k . (x, y) + phase_k)."""

    tilt: tuple[float, float]
    frequencies: np.ndarray  # K x 2, cycles per metre
    amplitudes: np.ndarray  # K
    phases: np.ndarray  # K

    @classmethod
    def random(
        cls,
        rng: np.random.Generator,
        relief: float = 1.5,
        max_slope: float = 0.02,
        modes: int = 6,
        wavelength: tuple[float, float] = (60.0, 300.0),
    ) -> Terrain:
        """relief: total amplitude of the undulation (m); max_slope: steepest global tilt (m per m);
        wavelength: range of the undulation's wavelengths (m) - short ones with a large relief make hills."""
        slope = rng.uniform(0.0, max_slope)
        heading = rng.uniform(0.0, 2 * np.pi)
        wavelengths = rng.uniform(wavelength[0], wavelength[1], modes)
        angles = rng.uniform(0.0, 2 * np.pi, modes)
        frequencies = np.stack([np.cos(angles), np.sin(angles)], axis=1) / wavelengths[:, None]
        weights = rng.uniform(0.5, 1.0, modes)
        amplitudes = relief * weights / weights.sum()
        return cls(
            (slope * np.cos(heading), slope * np.sin(heading)),
            frequencies,
            amplitudes,
            rng.uniform(0.0, 2 * np.pi, modes),
        )

    @classmethod
    def flat(cls) -> Terrain:
        return cls((0.0, 0.0), np.zeros((0, 2)), np.zeros(0), np.zeros(0))

    def height(self, x, y) -> np.ndarray:
        x = np.asarray(x, dtype=np.float64)
        y = np.asarray(y, dtype=np.float64)
        h = self.tilt[0] * x + self.tilt[1] * y
        for (fx, fy), a, p in zip(self.frequencies, self.amplitudes, self.phases, strict=True):
            h = h + a * np.sin(2 * np.pi * (fx * x + fy * y) + p)
        return h

    def gradient(self, x, y) -> tuple[np.ndarray, np.ndarray]:
        """(dh/dx, dh/dy), for the roll and pitch of vehicles standing on the ground."""
        x = np.asarray(x, dtype=np.float64)
        y = np.asarray(y, dtype=np.float64)
        gx = np.full_like(x, self.tilt[0])
        gy = np.full_like(y, self.tilt[1])
        for (fx, fy), a, p in zip(self.frequencies, self.amplitudes, self.phases, strict=True):
            c = a * 2 * np.pi * np.cos(2 * np.pi * (fx * x + fy * y) + p)
            gx = gx + c * fx
            gy = gy + c * fy
        return gx, gy

    def to_dict(self) -> dict:
        return {
            "tilt": list(self.tilt),
            "frequencies": self.frequencies.tolist(),
            "amplitudes": self.amplitudes.tolist(),
            "phases": self.phases.tolist(),
        }

    def mesh(
        self,
        bounds: tuple[float, float, float, float],
        cell: float = 1.0,
        roughness: float = 0.0,
        rng: np.random.Generator | None = None,
    ):
        """Grid mesh over (xmin, ymin, xmax, ymax): vertices V x 3, faces F x 3.

        roughness adds uniform per-vertex jitter (m), e.g. for grass and soil off the road.
        """
        xmin, ymin, xmax, ymax = bounds
        xs = np.arange(xmin, xmax + cell, cell)
        ys = np.arange(ymin, ymax + cell, cell)
        gx, gy = np.meshgrid(xs, ys, indexing="ij")
        gz = self.height(gx, gy)
        if roughness > 0 and rng is not None:
            gz = gz + rng.uniform(-roughness, roughness, gz.shape)
        vertices = np.stack([gx.ravel(), gy.ravel(), gz.ravel()], axis=1)
        nx, ny = gx.shape
        idx = np.arange(nx * ny).reshape(nx, ny)
        a, b = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel()
        c, d = idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
        faces = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
        return vertices, faces
