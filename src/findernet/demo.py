"""``findernet demo``: the pipeline end to end on data that ships inside the package (no network)."""

from __future__ import annotations

import json
import time
from importlib.resources import files
from pathlib import Path

from findernet import __version__
from findernet.config import DEMConfig
from findernet.dem import dem_from_points, save_dem_png
from findernet.io import Sequence


def sample_sequence_path() -> Path:
    """The bundled KITTI sample (sequence 00, frames 0-1; CC BY-NC-SA 3.0, see its LICENSE.md)."""
    return Path(str(files("findernet") / "data" / "kitti00_sample"))


def run_frontend(out_dir: Path) -> list[dict]:
    """Canonicalise and rasterise each bundled real KITTI frame, writing its DEM picture."""
    sequence = Sequence.open(sample_sequence_path())
    rows = []
    for k in range(len(sequence)):
        points = sequence.scan(k)
        start = time.perf_counter()
        canonical, dem = dem_from_points(points, DEMConfig())
        elapsed_ms = (time.perf_counter() - start) * 1000
        png = save_dem_png(dem, out_dir / f"dem_kitti_{sequence.frame_ids[k]:06d}.png")
        rows.append({
            "frame": int(sequence.frame_ids[k]),
            "points": int(len(points)),
            "roll_deg": round(canonical.roll_deg, 3),
            "pitch_deg": round(canonical.pitch_deg, 3),
            "sensor_height_m": round(canonical.sensor_height, 3),
            "dem_occupancy": round(dem.occupancy, 4),
            "frontend_ms": round(elapsed_ms, 1),
            "png": png.name,
        })
    return rows


def run_demo(out_dir: Path) -> dict:
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    frontend = run_frontend(out_dir)
    report = {"sequence": str(sample_sequence_path()), "config": "default", "findernet_version": __version__,
              "frontend": frontend}
    (out_dir / "report.json").write_text(json.dumps(report, indent=2))
    print("front-end on the bundled real KITTI frames (sequence 00):")
    print(f"{'frame':>6} {'points':>8} {'roll':>7} {'pitch':>7} {'height':>7} {'DEM occ':>8} {'ms':>6}")
    for r in frontend:
        print(f"{r['frame']:>6} {r['points']:>8} {r['roll_deg']:>+7.2f} {r['pitch_deg']:>+7.2f} "
              f"{r['sensor_height_m']:>7.2f} {r['dem_occupancy']:>8.1%} {r['frontend_ms']:>6.1f}")
    print(f"wrote {out_dir}/report.json and the DEM pictures")
    return report
