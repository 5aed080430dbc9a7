"""What every runner writes: report.json stamped with the version, config.yaml, and figures."""

from __future__ import annotations

import json
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

from findernet.runtime import __version__

REPORT_FILE = "report.json"
CONFIG_FILE = "config.yaml"


def write_report(out_dir, report: dict, name: str = REPORT_FILE, indent: int = 2) -> Path:
    """Write ``report`` as ``out_dir/name`` with ``findernet_version`` stamped in; returns the path."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / name
    path.write_text(json.dumps({**report, "findernet_version": __version__}, indent=indent) + "\n")
    return path


def write_config(out_dir, config: dict) -> Path:
    """Write the effective options of a run as ``out_dir/config.yaml``: ``--config`` of that file repeats it."""
    import yaml

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / CONFIG_FILE
    path.write_text(yaml.safe_dump(config, sort_keys=False))
    return path


@contextmanager
def figure(path, rows: int = 1, columns: int = 1, dpi: int | None = None, **subplots) -> Iterator[tuple]:
    """``with figure(path, 1, 2, figsize=...) as (fig, axes):`` draw; saved to ``path`` on exit, always closed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(rows, columns, dpi=dpi, **subplots)
    try:
        yield fig, axes
        fig.savefig(path, dpi=dpi)
    finally:
        plt.close(fig)


@dataclass
class RunResult:
    """A runner's outcome: the report tree, the lines it prints and the files it wrote."""

    report: dict
    lines: list[str] = field(default_factory=list)
    files: list[Path] = field(default_factory=list)

    def summary(self) -> str:
        """The run's outcome as markdown-friendly lines, as the command prints them."""
        return "\n".join(self.lines)

    def write(self, out_dir) -> Path:
        """(Re)write report.json into ``out_dir``."""
        return write_report(out_dir, self.report)
