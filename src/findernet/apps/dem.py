"""``findernet dem``: the front-end on one scan, written as a picture and the raw heights."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from findernet.apps.output import RunResult, figure
from findernet.config import DEMConfig
from findernet.dem import DEM, dem_from_points
from findernet.errors import ConfigError
from findernet.io import read_scan


def save_dem_png(dem: DEM, path) -> Path:
    """Write the DEM as a viridis image (x up, y left, as seen from above) and the raw heights as .npy."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    np.save(path.with_suffix(".npy"), dem.heights)
    with figure(path, figsize=(6, 5.2), dpi=110) as (fig, ax):
        r = dem.radius
        image = ax.imshow(dem.heights[::-1, ::-1], cmap="viridis", extent=[r, -r, -r, r], interpolation="nearest")
        ax.set_xlabel("y (m, left is +)")
        ax.set_ylabel("x (m, forward)")
        ax.set_title(f"DEM {dem.size}x{dem.size} @ {dem.resolution} m, {dem.occupancy:.1%} occupied")
        fig.colorbar(image, ax=ax, label="height above ground (m)")
        fig.tight_layout()
    return path


def run(*, scan: Path, out: Path, config: DEMConfig = DEMConfig()) -> RunResult:
    """Canonicalize ``scan`` and write its DEM to ``out`` (a .png path, or a folder for SCAN-NAME.png)."""
    png = out / f"{scan.stem}.png" if out.is_dir() else out
    if png.suffix.lower() != ".png":
        raise ConfigError(f"--out {out}: give a .png path or an existing folder")
    points = read_scan(scan)
    canonical, dem = dem_from_points(points, config)
    save_dem_png(dem, png)
    report = {
        "scan": str(scan),
        "points": len(points),
        "roll_deg": canonical.roll_deg,
        "pitch_deg": canonical.pitch_deg,
        "sensor_height_m": canonical.sensor_height,
        "occupancy": dem.occupancy,
    }
    lines = [
        f"{scan}: {len(points)} points, roll {canonical.roll_deg:+.2f} deg, "
        f"pitch {canonical.pitch_deg:+.2f} deg, sensor {canonical.sensor_height:.2f} m above ground, "
        f"{dem.occupancy:.1%} cells occupied",
        f"wrote {png} and {png.with_suffix('.npy')}",
    ]
    return RunResult(report, lines, [png, png.with_suffix(".npy")])
