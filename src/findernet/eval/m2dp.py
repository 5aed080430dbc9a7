"""M2DP (He, Wang and Zhang, IROS 2016), vectorised with numpy, checked against the authors' released MATLAB code.

The reference is ``M2DP.m`` + ``CountVote2D.c`` of ``LiHeUA/M2DP`` (read for behaviour, no code copied).
Faithful to it:

- the cloud is centred on its mean and expressed on its principal axes (largest variance first);
- p = 4 azimuths in linspace(-90, 90) deg (numP) x q = 16 elevations in linspace(0, 90) deg (numQ) give
  64 plane normals (cos el cos az, cos el sin az, sin el), azimuth-major;
- each plane's x axis is the projection of the first principal axis, [1, 0, 0] - n_x n, and its y axis is
  n x (that); both keep the length sqrt(1 - n_x^2) as in the released code (not unit-normalized), so on
  planes whose normal is near the first axis the projected cloud is shrunk against the fixed rings;
- l = 8 rings (numR) with edges (k / l)^2 x max_rho, max_rho = the farthest point's 3-D distance from the
  centroid, and t = 16 sectors (numT) over [-180, 180) deg of the in-plane angle; counts are normalized by
  the number of points, bins ring-major / sector-minor (CountVote2D's idxR * numT + idxT);
- the 64 x 128 signature matrix is summarized by [first left singular vector; first right singular vector],
  a 192-value descriptor compared by Euclidean distance; no range filter or downsampling (the demo feeds the
  raw KITTI scan).

Not faithful, on purpose: MATLAB's ``pca`` makes the largest-magnitude component of each principal axis
positive and takes the third axis as is (the frame can be left-handed), which ties the axis signs to the
sensor frame's orientation -- a cloud yawed by 180 deg gets a different descriptor. By default
(``axis_signs="skewness"``) the first two axes point to their positive third moment and the third is their
cross product, which keeps the descriptor invariant to rotations; ``axis_signs="matlab"`` reproduces
MATLAB's convention. MATLAB's ``svd`` leaves the singular vectors' sign to LAPACK; here they are made
to sum positive (a non-negative matrix's leading pair shares one sign). The PyPI package ``m2dp`` 0.1.2
was not used: it needs scikit-learn (not a findernet dependency), loops over planes in Python and leaves
the principal-axis signs unfixed.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from findernet.config import Config
from findernet.errors import ConfigError, InvalidScanError

AXIS_SIGNS = ("skewness", "matlab")


@dataclass(frozen=True)
class M2DPConfig(Config):
    azimuths: int = 4  # p
    elevations: int = 16  # q
    rings: int = 8  # l
    sectors: int = 16  # t
    axis_signs: str = "skewness"  # principal-axis signs: "skewness" (rotation invariant) | "matlab" (released code)

    def __post_init__(self):
        if min(self.azimuths, self.elevations, self.rings, self.sectors) < 1:
            raise ConfigError(f"M2DPConfig: every count must be >= 1, got {self}")
        if self.axis_signs not in AXIS_SIGNS:
            raise ConfigError(f"M2DPConfig: axis_signs must be one of {AXIS_SIGNS}, got {self.axis_signs!r}")

    @property
    def length(self) -> int:
        return self.azimuths * self.elevations + self.rings * self.sectors


def principal_frame(xyz: np.ndarray, axis_signs: str = "skewness") -> np.ndarray:
    """The centred cloud expressed on its principal axes (largest variance first), with deterministic axis
    signs: "skewness" = positive third moment along the first two axes, third = their cross product;
    "matlab" = MATLAB ``pca``'s largest-magnitude component positive on every axis (released code)."""
    centred = xyz - xyz.mean(axis=0)
    _, vectors = np.linalg.eigh(centred.T @ centred)
    axes = vectors[:, ::-1].copy()  # columns: largest variance first
    if axis_signs == "matlab":
        largest = axes[np.argmax(np.abs(axes), axis=0), np.arange(3)]
        axes *= np.where(largest < 0, -1.0, 1.0)
        return centred @ axes
    for k in range(2):
        if np.sum((centred @ axes[:, k]) ** 3) < 0:
            axes[:, k] = -axes[:, k]
    axes[:, 2] = np.cross(axes[:, 0], axes[:, 1])
    return centred @ axes


def projection_planes(config: M2DPConfig) -> tuple[np.ndarray, np.ndarray]:
    """In-plane axes (3 x P each) of the p.q projection planes, azimuth-major, as the released code builds
    them: x = [1, 0, 0] - n_x n (the first principal axis projected on the plane), y = n x x. They are
    orthogonal, of length sqrt(1 - n_x^2) each, not unit-normalized (zero for a normal along x)."""
    azimuth = np.linspace(-np.pi / 2, np.pi / 2, config.azimuths)
    elevation = np.linspace(0.0, np.pi / 2, config.elevations)
    az, el = (a.ravel() for a in np.meshgrid(azimuth, elevation, indexing="ij"))
    normals = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    x_axis = np.array([1.0, 0.0, 0.0])[:, None] - normals[0] * normals
    y_axis = np.cross(normals.T, x_axis.T).T
    return x_axis, y_axis


def signature_matrix(points: np.ndarray, config: M2DPConfig = M2DPConfig()) -> np.ndarray:
    """The p.q x l.t matrix of normalized point counts per (plane, ring, sector)."""
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] < 3:
        raise InvalidScanError(f"M2DP: expected an N x 3 or N x 4 cloud, got shape {points.shape}")
    xyz = points[:, :3].astype(np.float64)
    xyz = xyz[np.all(np.isfinite(xyz), axis=1)]
    if len(xyz) < 4:
        raise InvalidScanError(f"M2DP: needs at least 4 finite points, got {len(xyz)}")
    cloud = principal_frame(xyz, config.axis_signs)
    max_rho = np.sqrt(np.max(np.sum(cloud**2, axis=1)))
    if max_rho <= 0:
        raise InvalidScanError("M2DP: all points coincide")
    x_axis, y_axis = (a.astype(np.float32) for a in projection_planes(config))
    cloud = cloud.astype(np.float32)  # float32 from here: binning needs no more, and it is twice as fast
    n_planes = x_axis.shape[1]
    cells = config.rings * config.sectors
    counts = np.zeros(n_planes * cells)
    plane_offset = (np.arange(n_planes, dtype=np.int32) * cells)[None, :]
    ring_scale = np.float32(config.rings**2 / max_rho)
    sector_scale = np.float32(config.sectors / (2 * np.pi))
    for start in range(0, len(cloud), 8192):  # small blocks stay in cache: points x planes at a time
        chunk = cloud[start : start + 8192]
        # broadcast multiply-adds instead of a tiny matmul: threaded BLAS costs more than it saves here
        u = chunk[:, 0:1] * x_axis[0] + chunk[:, 1:2] * x_axis[1] + chunk[:, 2:3] * x_axis[2]
        v = chunk[:, 0:1] * y_axis[0] + chunk[:, 1:2] * y_axis[1] + chunk[:, 2:3] * y_axis[2]
        # ring k holds rho in [(k / l)^2, ((k + 1) / l)^2) x max_rho, i.e. k = floor(sqrt(l^2 rho / max_rho))
        ring = np.sqrt(np.hypot(u, v) * ring_scale).astype(np.int32)
        np.minimum(ring, config.rings - 1, out=ring)
        sector = ((np.arctan2(v, u) + np.float32(np.pi)) * sector_scale).astype(np.int32)
        np.minimum(sector, config.sectors - 1, out=sector)
        flat = plane_offset + ring * config.sectors + sector
        counts += np.bincount(flat.ravel(), minlength=n_planes * cells)
    return counts.reshape(n_planes, cells) / len(cloud)


def m2dp(points: np.ndarray, config: M2DPConfig = M2DPConfig()) -> np.ndarray:
    """The M2DP descriptor: [first left singular vector, first right singular vector], signs positive."""
    signature = signature_matrix(points, config)
    # leading singular pair from the small Gram matrix (einsum + eigh: no threaded BLAS call)
    eigenvalues, eigenvectors = np.linalg.eigh(np.einsum("ik,jk->ij", signature, signature))
    left = eigenvectors[:, -1]
    right = np.einsum("ik,i->k", signature, left) / np.sqrt(max(eigenvalues[-1], 1e-30))
    if left.sum() < 0:  # the leading singular vectors of a non-negative matrix share one sign
        left, right = -left, -right
    return np.concatenate([left, right]).astype(np.float32)
