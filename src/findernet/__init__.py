"""findernet: LiDAR loop detection and closure (FinderNet) on a CPU.

The package front: ``__version__``, ``limit_threads`` and ``findernet.LoopCloser`` (imported on first use so
``import findernet`` stays light). Modules inside the package import from ``findernet.runtime``, never from here.
"""

from findernet.runtime import __version__, limit_threads


def __getattr__(name: str):
    """``findernet.LoopCloser`` (and its ``Loop``), imported on first use."""
    if name in ("LoopCloser", "Loop"):
        from findernet import loop_closer

        return getattr(loop_closer, name)
    raise AttributeError(f"module 'findernet' has no attribute {name!r}")


__all__ = ["__version__", "limit_threads"]
