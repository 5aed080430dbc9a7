"""Stage (c) of detection: the best re-ranked candidates' decoded DEMs registered to the query's, and their order
by structure agreement less a penalty per metre of registered offset."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from findernet.closure import ClosureConfig, DemReference, registration_verified
from findernet.detect.config import DetectionConfig
from findernet.errors import (
    ClosureError,
)


@dataclass(frozen=True)
class Verification:
    """Stage (c) for one candidate: its decoded DEM's registration to the query's."""

    fitness: float  # structure agreement, 0 when the registration failed
    psr: float
    offset: float  # m, registered planar offset of the candidate's canonical frame, 0 when it failed
    accepted: bool  # the closure's DEM check passed

    def score(self, offset_weight: float) -> float:
        """Small = confident: 1 - fitness, plus ``offset_weight`` per metre of offset, plus 1 when the
        closure's check rejects the registration (so accepted ones come first)."""
        return 1.0 - self.fitness + offset_weight * self.offset + (0.0 if self.accepted else 1.0)


def verify_candidates(model, query_latent, candidate_latents, yaws, config: ClosureConfig) -> list[Verification]:
    """Decode the query's and the candidates' latents (C x h x w, B x C x h x w) and register each
    candidate DEM to the query's with its DYT yaw (of T_query,candidate) as prior; ``config`` should
    come from ``closure.decoded_config``."""
    from findernet.models import decode_latents

    dems = decode_latents(
        model,
        np.concatenate(
            [np.asarray(query_latent, dtype=np.float32)[None], np.asarray(candidate_latents, dtype=np.float32)]
        ),
    )
    return register_candidates(dems[0], dems[1:], yaws, model.config.dem.resolution, config)


def register_candidates(
    query_dem, candidate_dems, yaws, resolution: float, config: ClosureConfig
) -> list[Verification]:
    """``verify_candidates`` on DEMs already decoded (H x W, and one per yaw): each candidate's registration to the
    query's with its DYT yaw as prior."""
    try:
        reference = DemReference(query_dem, config)
    except ClosureError:  # an empty query DEM verifies nothing
        return [Verification(0.0, 0.0, 0.0, False) for _ in yaws]
    results = []
    for dem, yaw in zip(candidate_dems, yaws, strict=True):
        try:
            registration = reference.register(dem, resolution, float(yaw))
        except ClosureError:
            results.append(Verification(0.0, 0.0, 0.0, False))
            continue
        results.append(
            Verification(
                float(registration.fitness),
                float(registration.psr),
                float(np.hypot(*registration.translation)),
                registration_verified(registration, config),
            )
        )
    return results


def pick_verified(
    model,
    query_latent,
    candidate_latents,
    yaws,
    distances,
    verify: int,
    config: ClosureConfig,
    offset_weight: float = DetectionConfig.offset_weight,
) -> tuple[int, float]:
    """Stage (c) for a query of the evaluation code: of the ``verify`` candidates nearest by learned
    distance, the one whose decoded DEM verifies best; returns (its position, its Verification.score)."""
    head = np.argsort(distances, kind="stable")[:verify]
    checks = verify_candidates(model, query_latent, np.asarray(candidate_latents)[head], np.asarray(yaws)[head], config)
    scores = [c.score(offset_weight) for c in checks]
    best = int(np.argmin(scores))
    return int(head[best]), scores[best]
