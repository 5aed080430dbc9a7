"""Point-cloud readers behind one registry: every reader returns float32 N x 4 (x, y, z, intensity).

The package front: the registry (``registry``), the readers it imports so that they register themselves, and
``Sequence`` (a folder of scans with poses), and the bundled sample sequence.
"""

from findernet.io import kitti as _kitti  # noqa: F401  (registers its reader)
from findernet.io import las as _las  # noqa: F401
from findernet.io import numpy_io as _numpy_io  # noqa: F401
from findernet.io import pcd as _pcd  # noqa: F401
from findernet.io import ply as _ply  # noqa: F401
from findernet.io.registry import ScanReadResult, as_xyzi, read_scan, register_reader, supported_extensions
from findernet.io.samples import sample_sequence_path
from findernet.io.sequence import Sequence

__all__ = [
    "ScanReadResult",
    "Sequence",
    "as_xyzi",
    "read_scan",
    "register_reader",
    "sample_sequence_path",
    "supported_extensions",
]
