"""Ground-plane canonicalization (seed 7.5.1): remove roll and pitch, put the ground at z = 0.

Coarse stage: seeded, vectorised RANSAC over plane hypotheses that lie below the sensor.
Fine stage: least-squares refit on the inliers near the sensor's foot, so that on sloped or
undulating terrain the plane describes the ground where the robot stands, not far away.
With an IMU's gravity (the up direction in the sensor frame), only planes within
``gravity_tolerance_deg`` of it can be the ground: a drone cannot level on a wall, and a scan whose
ground disagrees with its IMU is refused (NoGroundPlaneError) instead of levelled wrong.
Without one, a scan whose ground is ambiguous is refused (AmbiguousGroundError): too little of the cloud lies on
the plane found (a tilted or blinded sensor that sees the ground on one side only), a plane across it (> 30 deg
off: a wall) has more support than the ground itself, or the scene spreads tens of metres from it (a wall, with
the street running away from it).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from findernet.config import CanonicalConfig
from findernet.errors import AmbiguousGroundError, InvalidScanError, NoGroundPlaneError
from findernet.geometry import matrix_rpy, se3


@dataclass(frozen=True)
class PlaneEstimate:
    """A ground plane n.p + d = 0 in the sensor frame (unit n pointing to the sensor's side, d = height)."""

    plane: np.ndarray
    rotation: np.ndarray  # sensor -> levelled frame, yaw-free (Ry(pitch) . Rx(roll))
    inliers: int

    @property
    def roll_deg(self) -> float:
        return float(np.degrees(matrix_rpy(self.rotation)[0]))

    @property
    def pitch_deg(self) -> float:
        return float(np.degrees(matrix_rpy(self.rotation)[1]))

    @property
    def height(self) -> float:
        return float(self.plane[3])


@dataclass(frozen=True)
class CanonicalScan:
    """A scan in the canonical frame: ground plane z = 0, its normal +z, sensor at (0, 0, height)."""

    points: np.ndarray  # N x 4 float32, canonical frame
    fine: PlaneEstimate
    coarse: PlaneEstimate
    dropped: int  # non-finite input rows removed
    gravity_offset_deg: float | None = None  # angle between the ground's normal and the IMU's up, if one was given
    # The levelling's confidence (CanonicalConfig.min_ground_share / max_rival_support / max_scene_spread): the share
    # of the fitted points on the ground plane, the support of the best plane across it (> 30 deg off) over the
    # ground's, and how far from the ground the scene spreads.
    ground_share: float = 1.0
    rival_support: float = 0.0
    scene_spread: float = 0.0  # m, the 90th percentile of the cloud's distance from the ground (coarse plane)

    @property
    def rotation(self) -> np.ndarray:
        return self.fine.rotation

    @property
    def transform(self) -> np.ndarray:
        """4 x 4 sensor -> canonical transform."""
        return se3(self.fine.rotation, [0.0, 0.0, self.fine.height])

    @property
    def plane(self) -> np.ndarray:
        return self.fine.plane

    @property
    def roll_deg(self) -> float:
        return self.fine.roll_deg

    @property
    def pitch_deg(self) -> float:
        return self.fine.pitch_deg

    @property
    def sensor_height(self) -> float:
        return self.fine.height

    @property
    def inliers(self) -> int:
        return self.fine.inliers


def levelling_rotation(normal: np.ndarray) -> np.ndarray:
    """The yaw-free rotation Ry(pitch) . Rx(roll) that maps the unit normal onto +z."""
    nx, ny, nz = normal
    roll = np.arctan2(ny, nz)
    pitch = np.arctan2(-nx, np.hypot(ny, nz))
    cr, sr, cp, sp = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch)
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    return ry @ rx


def _finite_points(points: np.ndarray, config: CanonicalConfig) -> tuple[np.ndarray, int]:
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] < 3:
        raise InvalidScanError(f"expected an N x 3 or N x 4 cloud, got shape {points.shape}")
    if np.isfinite(points[:, :3].sum()):  # one pass over the coordinates; the per-row mask only when needed
        clean = points
    else:
        clean = points[np.isfinite(points[:, :3]).all(axis=1)]
    if len(clean) < config.min_points:
        raise InvalidScanError(
            f"cloud has {len(clean)} finite points ({len(points) - len(clean)} non-finite dropped); "
            f"at least {config.min_points} are needed"
        )
    return clean, int(len(points) - len(clean))


def levelling_summary(uses_gravity: bool, imu: str = "gravity.txt") -> str:
    """How scans were levelled, in words, for reports (``imu``: where the gravity came from)."""
    return f"ground plane within the IMU's gravity ({imu})" if uses_gravity else "ground plane"


def up_direction(gravity) -> np.ndarray:
    """The unit up vector of an IMU reading (the specific force at rest: any length, pointing up)."""
    up = np.asarray(gravity, dtype=np.float64).reshape(-1)
    norm = float(np.linalg.norm(up)) if up.shape == (3,) else 0.0
    if not (np.isfinite(up).all() and norm > 1e-9):
        raise InvalidScanError(f"gravity must be a finite, non-zero 3-vector (the up direction), got {gravity!r}")
    return up / norm


def _ransac(
    xyz: np.ndarray, config: CanonicalConfig, rng: np.random.Generator, up: np.ndarray | None = None
) -> tuple[np.ndarray, float, float] | None:
    """The ground among random 3-point plane hypotheses below the sensor, scored on a subsample; the support of
    the best hypothesis across it (> 30 deg off) over its own (``rival_support``), and the 90th percentile of the
    subsample's distance from it (m, the scene's spread).

    Inliers within 10 m are weighted by range, undoing the LiDAR's density fall-off, so that a car
    roof or hedge top right beside the sensor does not outscore the ground. The ground supports the
    scene, so points more than below_margin beneath a hypothesis count against it: a roof or wall
    seen from a drone has the streets beyond it. Among the well-supported
    hypotheses parallel to the best one (score >= lowest_plane_support x best, within 5 deg) the
    lowest layer is the ground; its best-scored plane wins. A wall across the flattest well-supported
    hypothesis is never the ground (see ``flat_ratio``). ``up`` (unit, sensor frame) replaces the
    sensor's z axis and ``max_tilt_deg`` by itself and ``gravity_tolerance_deg``.
    """
    sample = xyz[rng.choice(len(xyz), size=min(config.ransac_sample, len(xyz)), replace=False)]
    weights = np.clip(np.linalg.norm(sample, axis=1), 1.0, 10.0)
    triplets = sample[rng.integers(0, len(sample), size=(config.ransac_hypotheses, 3))]
    normals = np.cross(triplets[:, 1] - triplets[:, 0], triplets[:, 2] - triplets[:, 0])
    norms = np.linalg.norm(normals, axis=1)
    ok = norms > 1e-6
    normals = normals[ok] / norms[ok, None]
    d = -np.einsum("ij,ij->i", normals, triplets[ok, 0])
    flip = d < 0  # orient every normal towards the sensor at the origin
    normals[flip] *= -1
    d[flip] *= -1
    axis, tilt = (np.array([0.0, 0.0, 1.0]), config.max_tilt_deg) if up is None else (up, config.gravity_tolerance_deg)
    plausible = (normals @ axis >= np.cos(np.radians(tilt))) & (d >= config.min_height)
    if not plausible.any():
        return None
    support = _support(sample, weights, normals, d, config)  # the implausible too: the rivals of a confidence
    everything = (sample, normals, d, support)
    normals, d, scores = normals[plausible], d[plausible], support[plausible]
    # The scene is flat over its ground: 90 % of it lies within the height of what stands on it, while from
    # a wall it spreads over the street and beyond (a median would follow a wall holding half the returns).
    # Walls across the flattest well-supported plane are not ground (parallel layers, a roof above the
    # street, are left to the lowest-layer rule).
    # Only contenders can win: the flattest one is never dropped and outscores every other hypothesis.
    contenders = np.nonzero(scores >= min(config.flat_contender_support * scores.max(), scores.max()))[0]
    spread = _spread(sample, normals[contenders], d[contenders])
    flattest = contenders[np.argmin(spread)]
    across = normals[contenders] @ normals[flattest] < np.cos(np.radians(30.0))
    wall = across & (spread > config.flat_ratio * spread.min() + config.flat_margin)
    scores[contenders[wall]] = -np.inf
    top = int(np.argmax(scores))
    parallel = normals @ normals[top] >= np.cos(np.radians(5.0))
    supported = parallel & (scores >= config.lowest_plane_support * scores[top])
    supported[top] = True
    lowest_layer = supported & (d >= d[supported].max() - 2 * config.inlier_threshold)
    best = int(np.argmax(np.where(lowest_layer, scores, -np.inf)))
    ground_spread = float(_spread(sample, normals[best : best + 1], d[best : best + 1])[0])
    rival = _rival_support(*everything, normals[best], scores[best], ground_spread)
    return np.append(normals[best], d[best]), rival, ground_spread


def _support(sample: np.ndarray, weights: np.ndarray, normals: np.ndarray, d: np.ndarray, config, chunk: int = 64):
    """Each hypothesis's RANSAC score: the weights of its inliers less those of points more than below_margin
    beneath it (in chunks of hypotheses: the whole distance matrix falls out of cache and costs 4x as much)."""
    support = np.empty(len(normals))
    for start in range(0, len(normals), chunk):
        signed = sample @ normals[start : start + chunk].T + d[start : start + chunk]
        votes = (np.abs(signed) < config.inlier_threshold).view(np.int8) - (signed < -config.below_margin).view(np.int8)
        support[start : start + chunk] = weights @ votes
    return support


def _spread(sample: np.ndarray, normals: np.ndarray, d: np.ndarray) -> np.ndarray:
    """The 90th percentile of the sample's distance from each plane (m)."""
    return np.percentile(np.abs(sample @ normals.T + d), 90, axis=0)


def _rival_support(
    sample: np.ndarray,
    normals: np.ndarray,
    d: np.ndarray,
    support: np.ndarray,
    ground: np.ndarray,
    ground_support: float,
    ground_spread: float,
) -> float:
    """The best support among hypotheses more than 30 deg across the ground over which the scene is at least as flat
    (90th percentile distance), over the ground's own support (inf when the ground has none and a rival has some).

    A wall beside the sensor can hold more returns than the ground (sparse keyframes), but the scene spreads far
    from it; a wall taken for ground has the ground as such a rival. Only the 32 best-supported hypotheses across
    with some support are measured (most of 256 hypotheses are the same few planes)."""
    across = np.nonzero((normals @ ground < np.cos(np.radians(30.0))) & (support > 0))[0]
    across = across[np.argsort(support[across])[::-1][:32]]
    flat = across[_spread(sample, normals[across], d[across]) <= ground_spread] if len(across) else across
    rival = float(support[flat].max()) if len(flat) else 0.0
    if ground_support > 0:
        return rival / float(ground_support)
    return np.inf if rival > 0 else 0.0


def _least_squares_plane(xyz: np.ndarray) -> np.ndarray:
    centroid = xyz.mean(axis=0)
    _, _, vt = np.linalg.svd(xyz - centroid, full_matrices=False)
    normal = vt[2]
    d = -normal @ centroid
    if d < 0:
        normal, d = -normal, -d
    return np.append(normal, d)


def _required_inliers(points: int, config: CanonicalConfig) -> int:
    """Ground inliers a fit needs: min_inliers, or min_inlier_share of a sparse (keyframe-like) cloud."""
    return max(3, min(config.min_inliers, int(config.min_inlier_share * points)))


def _refine_near_foot(
    xyz: np.ndarray, plane: np.ndarray, config: CanonicalConfig, required: int
) -> tuple[np.ndarray, int]:
    """Least-squares refit on inliers within fit_radius of the sensor's foot (widened when fewer than required)."""
    radius = config.fit_radius
    threshold = 2.0 * config.inlier_threshold
    count = 0
    for _ in range(3):
        normal, d = plane[:3], plane[3]
        distance = xyz @ normal + d
        from_foot = xyz + d * normal
        lateral_sq = np.einsum("ij,ij->i", from_foot, from_foot) - distance**2  # squared distance along the plane
        inliers = (lateral_sq < radius**2) & (np.abs(distance) < threshold)
        while inliers.sum() < required and radius < config.max_range:
            radius *= 1.5
            inliers = (lateral_sq < radius**2) & (np.abs(distance) < threshold)
        count = int(inliers.sum())
        if count < 3:
            break
        plane = _least_squares_plane(xyz[inliers])
        threshold = config.fine_threshold
    return plane, count


def ambiguity(share: float, rival: float, spread: float, config: CanonicalConfig) -> str | None:
    """Why a ground with these confidence numbers (``CanonicalScan.ground_share`` / ``rival_support`` /
    ``scene_spread``) is not the ground for sure under ``config``'s limits, or None when it is (the module
    docstring)."""
    if share < config.min_ground_share:
        return (
            f"ground ambiguous: {share:.1%} of the points lie on the plane found, fewer than "
            f"min_ground_share={config.min_ground_share:.1%} (the ground is seen on one side only, or not at all; an "
            "IMU's gravity, gravity.txt, would level it)"
        )
    if rival > config.max_rival_support:
        return (
            f"ground ambiguous: a plane across the one found (> 30 deg off, a wall?) has {rival:.2f}x its support "
            f"(max_rival_support={config.max_rival_support}; an IMU's gravity, gravity.txt, would decide)"
        )
    if spread > config.max_scene_spread:
        return (
            f"ground ambiguous: a tenth of the scene lies more than {spread:.1f} m from the plane found, farther than "
            f"max_scene_spread={config.max_scene_spread} m (a wall, with the street running away from it? an IMU's "
            "gravity, gravity.txt, would decide)"
        )
    return None


def canonicalize(points: np.ndarray, config: CanonicalConfig = CanonicalConfig(), gravity=None) -> CanonicalScan:
    """Level a scan on its dominant ground plane near the sensor; yaw is left unchanged.

    ``gravity``: the up direction in the sensor frame from an IMU (e.g. the accelerometer at rest), or None.
    Raises InvalidScanError (too few points), NoGroundPlaneError (no ground; AmbiguousGroundError: no certain
    ground, without ``gravity`` and with ``config.refuse_ambiguous``).
    """
    points, dropped = _finite_points(points, config)
    up = None if gravity is None else up_direction(gravity)
    xyz = points[:, :3]
    rng = np.random.default_rng(config.seed)
    rows = rng.integers(0, len(xyz), size=min(config.fit_points, len(xyz)))
    subset = np.take(points, rows, axis=0)[:, :3].astype(np.float64)  # take: whole rows, ~10x faster than xyz[rows]
    ranges_sq = np.einsum("ij,ij->i", subset, subset)
    candidates = subset[(ranges_sq > 1.0) & (ranges_sq < config.max_range**2)]
    if len(candidates) < config.min_points:
        raise NoGroundPlaneError(f"only {len(candidates)} points between 1 m and {config.max_range} m of the sensor")
    found = _ransac(candidates, config, rng, up)
    if found is None:
        raise NoGroundPlaneError(
            f"no plane within {config.max_tilt_deg} deg of the sensor's z axis and at least "
            f"{config.min_height} m below it"
            if up is None
            else f"no plane within {config.gravity_tolerance_deg} deg of the IMU's gravity and at least "
            f"{config.min_height} m below the sensor: the ground disagrees with the IMU"
        )
    coarse_plane, rival, spread = found
    coarse_inliers = int((np.abs(candidates @ coarse_plane[:3] + coarse_plane[3]) < config.inlier_threshold).sum())
    required = _required_inliers(len(candidates), config)
    if coarse_inliers < required:
        within = "" if up is None else f" within {config.gravity_tolerance_deg} deg of the IMU's gravity"
        raise NoGroundPlaneError(
            f"best ground plane{within} has {coarse_inliers} inliers of {len(candidates)} points, fewer than "
            f"{required} (min_inliers={config.min_inliers}, or min_inlier_share={config.min_inlier_share} of a "
            "sparse cloud)" + ("" if up is None else ": the ground disagrees with the IMU, or too little of it is seen")
        )
    fine_plane, fine_inliers = _refine_near_foot(candidates, coarse_plane, config, required)
    off_gravity = up is not None and fine_plane[:3] @ up < np.cos(np.radians(config.gravity_tolerance_deg))
    if fine_inliers < 3 or off_gravity or fine_plane[:3] @ coarse_plane[:3] < np.cos(np.radians(10.0)):
        fine_plane, fine_inliers = coarse_plane, coarse_inliers  # the refit had too few points or drifted
    share = float((np.abs(candidates @ fine_plane[:3] + fine_plane[3]) < config.inlier_threshold).mean())
    reason = ambiguity(share, rival, spread, config) if up is None and config.refuse_ambiguous else None
    if reason is not None:
        raise AmbiguousGroundError(reason)
    coarse = PlaneEstimate(coarse_plane, levelling_rotation(coarse_plane[:3]), coarse_inliers)
    fine = PlaneEstimate(fine_plane, levelling_rotation(fine_plane[:3]), fine_inliers)
    out = np.empty((len(points), 4), dtype=np.float32)
    np.matmul(xyz, fine.rotation.T.astype(np.float32), out=out[:, :3])  # written in place: 2.5x faster than a copy
    out[:, 2] += fine.height
    out[:, 3] = points[:, 3] if points.shape[1] > 3 else 0.0
    offset = None if up is None else float(np.degrees(np.arccos(np.clip(fine_plane[:3] @ up, -1.0, 1.0))))
    return CanonicalScan(out, fine, coarse, dropped, offset, share, rival, spread)
