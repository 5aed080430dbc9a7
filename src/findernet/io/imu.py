"""An IMU's up direction over time (``StampedGravity``), looked up at each scan's stamp: a bag's sensor_msgs/Imu
topic gives it at 100-400 Hz, a scan is levelled by the mean of the samples during its sweep."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

SWEEP_S = 0.1  # a scan takes the mean up direction of the samples within +-SWEEP_S / 2 of its stamp (10 Hz)
MAX_GAP_S = 0.5  # with none in the sweep, the nearest sample this close; farther, the scan has no IMU gravity


@dataclass
class StampedGravity:
    """Unit up directions in the LiDAR frame with their stamps (seconds, sorted), and how many lookups found none."""

    stamps: np.ndarray
    ups: np.ndarray
    sweep_s: float = SWEEP_S
    max_gap_s: float = MAX_GAP_S
    missed: int = field(default=0, init=False)

    def at(self, stamp: float) -> np.ndarray | None:
        """The up direction at ``stamp``: the normalized mean over the sweep, else the nearest sample within
        ``max_gap_s``, else None (counted in ``missed``: the scan is levelled without an IMU)."""
        first = np.searchsorted(self.stamps, stamp - self.sweep_s / 2, side="left")
        last = np.searchsorted(self.stamps, stamp + self.sweep_s / 2, side="right")
        if last > first:
            mean = self.ups[first:last].mean(axis=0)
            norm = np.linalg.norm(mean)
            if norm > 1e-6:
                return mean / norm
        nearest = int(np.argmin(np.abs(self.stamps - stamp)))
        if abs(self.stamps[nearest] - stamp) <= self.max_gap_s:
            return self.ups[nearest].copy()
        self.missed += 1
        return None
