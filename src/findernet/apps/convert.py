"""``findernet convert``: a ROS bag written as a sequence folder (``io.convert.bag_to_sequence``), with what was
written and what was left out in a few lines."""

from __future__ import annotations

from pathlib import Path

from findernet.apps.output import RunResult
from findernet.io.convert import BAG_INFO, bag_to_sequence


def run(*, bag, topic: str, out, progress: bool = True, **options) -> RunResult:
    """Convert ``topic`` of ``bag`` into ``out``; ``options`` as ``bag_to_sequence`` takes them."""
    out = Path(out)
    info = bag_to_sequence(bag, topic, out, progress=progress, **options)
    written = ["velodyne/", "times.txt"]
    written += ["poses.txt"] if info["odometry_topic"] else []
    written += ["gravity.txt"] if info["imu"] else []
    lines = [f"{bag}:{topic}: {len(info['frames'])} frames written to {out}/ ({', '.join(written)}, {BAG_INFO})"]
    if info["skipped"]:
        first = info["skipped"][0]
        lines.append(
            f"{len(info['skipped'])} scans left out (listed in {BAG_INFO}); the first, message {first['message']}: "
            f"{first['reason']}"
        )
    files = [out / name for name in (*written[1:], BAG_INFO)]
    return RunResult(info, lines, files)
