"""GICP on the raw clouds (``small_gicp``) and its verification by the agreement of the non-ground structure."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from findernet.closure.config import ClosureConfig
from findernet.errors import InvalidScanError
from findernet.geometry import se3_inverse, transform_points


@dataclass(frozen=True)
class IcpCloud:
    """One scan prepared for GICP and verification (build once per scan, reuse across pairs)."""

    cloud: object  # small_gicp.PointCloud, sensor frame, downsampled, with covariances
    tree: object  # small_gicp.KdTree over it
    transform: np.ndarray  # sensor -> canonical
    structure: np.ndarray  # K x 3 non-ground points (canonical frame) within fitness_range
    structure_tree: cKDTree


def prepare_cloud(canonical, config: ClosureConfig = ClosureConfig(), name: str = "cloud") -> IcpCloud:
    """Downsample a canonicalized scan in its sensor frame, estimate covariances, index its structure."""
    import small_gicp

    points = np.asarray(canonical.points)
    if points.ndim != 2 or points.shape[1] < 3:
        raise InvalidScanError(f"{name}: expected an N x 3 or N x 4 cloud, got shape {points.shape}")
    transform = np.asarray(canonical.transform, dtype=np.float64)
    xyz = transform_points(se3_inverse(transform), points)[:, :3].astype(np.float64)
    xyz = xyz[np.all(np.isfinite(xyz), axis=1)]
    xyz = xyz[np.einsum("ij,ij->i", xyz, xyz) < config.icp_max_range**2]
    if len(xyz) < 10:
        raise InvalidScanError(f"{name}: {len(xyz)} usable points within {config.icp_max_range} m; ICP needs 10")
    cloud, tree = small_gicp.preprocess_points(
        xyz, downsampling_resolution=config.icp_voxel, num_threads=config.num_threads
    )
    sampled = cloud.points()[:, :3] @ transform[:3, :3].T + transform[:3, 3]
    keep = (sampled[:, 2] > config.structure_height) & (np.hypot(sampled[:, 0], sampled[:, 1]) < config.fitness_range)
    structure = np.ascontiguousarray(sampled[keep])
    return IcpCloud(cloud, tree, transform, structure, cKDTree(structure if len(structure) else np.zeros((1, 3))))


def structure_fitness(cloud_a: IcpCloud, cloud_b: IcpCloud, T: np.ndarray, config: ClosureConfig) -> float:
    """Share of b's structure points (those inside a's scored range) within fitness_distance of a's.

    Ground is left out on purpose: any two flat streets agree on it, so it cannot verify a loop.
    """
    if len(cloud_a.structure) == 0 or len(cloud_b.structure) == 0:
        return 0.0
    planar = cloud_a.transform @ T @ se3_inverse(cloud_b.transform)
    moved = cloud_b.structure @ planar[:3, :3].T + planar[:3, 3]
    moved = moved[np.hypot(moved[:, 0], moved[:, 1]) < config.fitness_range]
    if len(moved) == 0:
        return 0.0
    distance, _ = cloud_a.structure_tree.query(moved, distance_upper_bound=config.fitness_distance)
    return float(np.mean(np.isfinite(distance)))


def refine_icp(cloud_a: IcpCloud, cloud_b: IcpCloud, T_init: np.ndarray, config: ClosureConfig = ClosureConfig()):
    """GICP of cloud b (source) onto cloud a (target) seeded with T_init; small_gicp's RegistrationResult."""
    import small_gicp

    return small_gicp.align(
        cloud_a.cloud,
        cloud_b.cloud,
        cloud_a.tree,
        init_T_target_source=np.asarray(T_init, dtype=np.float64),
        registration_type=config.icp_method,
        max_correspondence_distance=config.icp_max_correspondence,
        num_threads=config.num_threads,
        max_iterations=config.icp_max_iterations,
    )
