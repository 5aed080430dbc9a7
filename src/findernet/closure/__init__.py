"""Loop closure (seed 7.3, 7.5.3): the 6-DOF relative pose of two scans from their (decoded) DEMs.

* yaw: Fourier-Mellin on the DEMs -- the magnitude spectrum is translation-invariant, so correlating
  the two spectra in polar coordinates gives the yaw modulo 180 deg (sub-bin by a parabola), and the
  higher phase-correlation peak picks theta or theta + 180 deg. With DYT's yaw (a model's latents)
  the search is confined to a window around it: DYT gives the coarse yaw, the DEM refines it.
* x, y: windowed phase correlation of the yaw-aligned DEMs, sub-cell by an upsampled DFT around the peak
  (band-limited on decoded DEMs, whose up-sampling leaves a grid-locked pattern).
* z, roll, pitch: from the two canonicalizations (both ground planes are z = 0 of their canonical frame).

The result maps points of scan b into the sensor frame of scan a, i.e. ``relative_pose(pose_a, pose_b)``.
Optionally GICP (``small_gicp``) refines it on the raw clouds; a fitness on the non-ground structure
verifies the loop, so that two unrelated scans are rejected rather than "registered".

Modules: ``config`` (ClosureConfig and the result types), ``registration`` (DEM side), ``icp`` (point
side) and ``pipeline`` (the whole closure, from DEMs or raw scans).
"""

from findernet.closure.config import ClosureConfig, DemRegistration, LoopClosure, decoded_config
from findernet.closure.icp import IcpCloud, prepare_cloud, refine_icp, structure_fitness
from findernet.closure.pipeline import (
    ClosureInput,
    close,
    close_inputs,
    close_scans,
    compose,
    default_dem_config,
    prepare_scan,
    refine_closure,
)
from findernet.closure.registration import (
    DemReference,
    dem_fitness,
    fourier_mellin_yaw,
    phase_correlate,
    register_dems,
    registration_verified,
    rotate_dem,
    undo_decoder_offset,
)

__all__ = [
    "ClosureConfig",
    "ClosureInput",
    "DemReference",
    "DemRegistration",
    "IcpCloud",
    "LoopClosure",
    "close",
    "close_inputs",
    "close_scans",
    "compose",
    "decoded_config",
    "default_dem_config",
    "dem_fitness",
    "fourier_mellin_yaw",
    "phase_correlate",
    "prepare_cloud",
    "prepare_scan",
    "refine_closure",
    "refine_icp",
    "register_dems",
    "registration_verified",
    "rotate_dem",
    "structure_fitness",
    "undo_decoder_offset",
]
