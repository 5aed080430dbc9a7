"""findernet: LiDAR loop detection and closure (FinderNet) on a CPU."""

import os

# Small matrices dominate this pipeline; on a 2-core machine a threaded BLAS/OpenMP pool costs far more
# than it gains (measured: 231 -> 26 ms per FinderNet descriptor). Takes effect when findernet is
# imported before numpy/torch, as the CLI does; an explicit setting in the environment always wins.
for _variable in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_variable, "1")

from importlib.metadata import PackageNotFoundError, version  # noqa: E402

try:
    __version__ = version("findernet")
except PackageNotFoundError:  # running from a source tree without installation
    __version__ = "0.1.0"
