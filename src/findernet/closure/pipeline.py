"""The whole closure: register the DEMs, compose the sensor-frame pose, optionally refine it by GICP;
and from raw scans (canonicalize, rasterize, optionally encode and decode with a model)."""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from findernet.closure.config import ClosureConfig, LoopClosure, decoded_config
from findernet.closure.icp import IcpCloud, prepare_cloud, refine_icp, structure_fitness
from findernet.closure.registration import register_dems, registration_verified
from findernet.config import CanonicalConfig, DEMConfig
from findernet.dem import dem_from_points
from findernet.errors import InvalidScanError
from findernet.geometry import se3_inverse


def compose(canonical_a, canonical_b, planar: np.ndarray) -> np.ndarray:
    """T_ab between the sensor frames: inv(C_a) . planar . C_b (C = sensor -> canonical)."""
    return se3_inverse(np.asarray(canonical_a.transform)) @ planar @ np.asarray(canonical_b.transform)


def close(
    canonical_a,
    canonical_b,
    dem_a,
    dem_b,
    yaw_prior: float | None = None,
    config: ClosureConfig = ClosureConfig(),
    resolution: float | None = None,
    clouds: tuple[IcpCloud, IcpCloud] | None = None,
    decoded: bool = False,
    decoder_offset=(0.0, 0.0),
) -> LoopClosure:
    """Relative pose T_ab (maps points of scan b into sensor frame a) of two canonicalized scans.

    ``dem_a``/``dem_b`` are their DEMs (raw or decoded; DEM objects, or arrays plus ``resolution``).
    ``yaw_prior`` (radians, the yaw of T_ab), e.g. from DYT, is the yaw (``yaw_window_deg`` > 0: the
    yaw is searched that far around it). With ``config.icp`` the pose is refined by GICP on the clouds
    (``clouds`` from ``prepare_cloud``, built here when not given) and verified by the structure
    inlier ratio; otherwise the DEM structure agreement and correlation peak verify it.
    ``decoded=True`` (DEMs reconstructed by the autoencoder) registers only frequencies below
    ``decoded_frequency_limit``: the decoder's up-sampling leaves a 4-cell pattern locked to the
    grid that would otherwise pull yaw and shift towards zero; ``decoder_offset`` (cells, the model's
    ``config.decoder_offset``) is the displacement the decoder leaves in both, compensated here.
    """
    if decoded:
        config = decoded_config(config)
    registration = register_dems(dem_a, dem_b, resolution, yaw_prior, config, decoder_offset if decoded else (0.0, 0.0))
    T_dem = compose(canonical_a, canonical_b, registration.matrix)
    closure = LoopClosure(
        T=T_dem,
        yaw=registration.yaw,
        fitness=registration.fitness,
        stage="dem",
        accepted=registration_verified(registration, config),
        T_dem=T_dem,
        dem_fitness=registration.fitness,
        peak=registration.peak,
        psr=registration.psr,
        translation_xy=(float(registration.translation[0]), float(registration.translation[1])),
        yaw_prior=None if yaw_prior is None else float(yaw_prior),
    )
    if not config.icp:
        return closure
    if clouds is None:
        clouds = (prepare_cloud(canonical_a, config, "scan a"), prepare_cloud(canonical_b, config, "scan b"))
    return refine_closure(closure, clouds[0], clouds[1], config)


def refine_closure(
    closure: LoopClosure, cloud_a: IcpCloud, cloud_b: IcpCloud, config: ClosureConfig = ClosureConfig()
) -> LoopClosure:
    """GICP-refine a DEM closure on the clouds and verify it by the structure inlier ratio."""
    result = refine_icp(cloud_a, cloud_b, closure.T_dem, config)
    T = np.asarray(result.T_target_source)
    fitness = structure_fitness(cloud_a, cloud_b, T, config)
    return replace(
        closure,
        T=T,
        fitness=fitness,
        stage="icp",
        accepted=fitness >= config.min_icp_fitness,
        icp_iterations=int(result.iterations),
    )


@dataclass(frozen=True)
class ClosureInput:
    """One scan ready for closure: canonicalization, the DEM to register (raw or decoded), latent, cloud."""

    canonical: object  # findernet.canonical.CanonicalScan
    heights: np.ndarray  # the DEM closure registers: raw, or decoded from the latent
    resolution: float
    latent: object = None  # torch tensor 1 x C x h x w when a model encoded the scan
    cloud: IcpCloud | None = None
    decoded: bool = False  # heights are the autoencoder's reconstruction


def default_dem_config(model=None):
    """The model's DEM grid, or the cpu configuration's 200 x 200 at 0.25 m when there is no model."""
    return model.config.dem if model is not None else DEMConfig(size=200, resolution=0.25)


def prepare_scan(
    points: np.ndarray,
    model=None,
    config: ClosureConfig = ClosureConfig(),
    dem_config=None,
    canonical_config=None,
    name: str = "scan",
    gravity=None,
) -> ClosureInput:
    """Canonicalize (by the IMU's up direction ``gravity``, if given) and rasterize a raw scan; with a model,
    encode it and keep the decoded DEM."""
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] < 3 or len(points) == 0:
        raise InvalidScanError(f"{name}: expected a non-empty N x 3 or N x 4 cloud, got shape {points.shape}")
    dem_config = dem_config or default_dem_config(model)
    canonical, dem = dem_from_points(points, dem_config, canonical_config or CanonicalConfig(), gravity)
    heights, latent = dem.heights, None
    if model is not None:
        import torch

        from findernet.models import decode_latents

        with torch.no_grad():
            batch = torch.from_numpy(np.ascontiguousarray(dem.heights, dtype=np.float32))[None, None]
            latent = model.encode(batch.to(model.device))
        heights = decode_latents(model, latent)[0]
    cloud = prepare_cloud(canonical, config, name) if config.icp else None
    return ClosureInput(canonical, heights, dem.resolution, latent, cloud, decoded=model is not None)


def close_inputs(a: ClosureInput, b: ClosureInput, model=None, config: ClosureConfig = ClosureConfig()) -> LoopClosure:
    """Close two prepared scans: DYT yaw prior when both carry latents and a model is given."""
    yaw_prior = None
    if model is not None and a.latent is not None and b.latent is not None:
        import torch

        with torch.no_grad():
            yaw_prior = float(model.align(a.latent, b.latent)[0][0])
    clouds = (a.cloud, b.cloud) if a.cloud is not None and b.cloud is not None else None
    both_decoded = model is not None and a.decoded and b.decoded
    return close(
        a.canonical,
        b.canonical,
        a.heights,
        b.heights,
        yaw_prior,
        config,
        a.resolution,
        clouds,
        decoded=a.decoded or b.decoded,
        decoder_offset=model.config.decoder_offset if both_decoded else (0.0, 0.0),
    )


def close_scans(
    points_a: np.ndarray, points_b: np.ndarray, model=None, config: ClosureConfig = ClosureConfig(), dem_config=None
) -> LoopClosure:
    """The whole closure from two raw clouds: T_ab maps points of scan b into scan a's sensor frame."""
    a = prepare_scan(points_a, model, config, dem_config, name="scan a")
    b = prepare_scan(points_b, model, config, dem_config, name="scan b")
    return close_inputs(a, b, model, config)
