"""findernet: LiDAR loop detection and closure (FinderNet) on a CPU."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("findernet")
except PackageNotFoundError:  # running from a source tree without installation
    __version__ = "0.1.0"
