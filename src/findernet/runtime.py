"""Process-wide facts every layer may use: the installed version and the thread limit."""

import os

# Small matrices dominate this pipeline; on a 2-core machine a threaded BLAS/OpenMP pool costs far more
# than it gains (measured: 231 -> 26 ms per FinderNet descriptor). These defaults take effect when
# findernet is imported before numpy/torch; limit_threads() applies the same limit at any time.
for _variable in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_variable, "1")

from importlib.metadata import PackageNotFoundError, version  # noqa: E402

try:
    __version__ = version("findernet")
except PackageNotFoundError:  # running from a source tree without installation
    __version__ = "0.1.0"


def limit_threads(threads: int | None = None) -> int:
    """Cap BLAS/OpenMP and torch intra-op threads (default: $FINDERNET_THREADS or 1); returns the cap. FAISS,
    imported later, runs on the OpenMP runtime torch loaded, so the cap holds for it too."""
    from threadpoolctl import threadpool_limits

    threads = int(threads or os.environ.get("FINDERNET_THREADS", "1"))
    threadpool_limits(limits=threads)
    import torch

    torch.set_num_threads(threads)
    return threads
