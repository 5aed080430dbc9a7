"""Loop sources of the pipeline (``LoopProposer`` and ``PairCloser``): FinderNet (seed 7.3), and ground-truth oracles
that let the back-end be tested with known loops and planted false ones."""

from __future__ import annotations

import logging

import numpy as np

from findernet.errors import ConfigError
from findernet.geometry import relative_pose, rpy_matrix, se3
from findernet.slam.config import Closure, GraphKeyframe
from findernet.slam.sources import SlamSource

log = logging.getLogger(__name__)


class GroundTruthProposer:
    """Place distance = ground-truth distance in metres between the two scans (an oracle detector)."""

    threshold = 4.0  # m, the revisit radius of the detection ground truth

    def __init__(self, poses: np.ndarray):
        self.poses = np.asarray(poses)

    def add(self, keyframe: GraphKeyframe) -> None:
        """Nothing to describe: the oracle reads the ground truth."""

    def distances(self, query: GraphKeyframe, candidates: list[GraphKeyframe]) -> np.ndarray:
        frames = [k.frame for k in candidates]
        return np.linalg.norm(self.poses[frames, :3, 3] - self.poses[query.frame, :3, 3], axis=1)

    def similarities(self, query: GraphKeyframe, candidates: list[GraphKeyframe]) -> np.ndarray:
        """The oracle's descriptor: nearer in the ground truth is more similar."""
        return -self.distances(query, candidates)


class GroundTruthCloser:
    """T_ab from the ground truth, with seeded Gaussian noise (m and deg per axis) like a real closer."""

    def __init__(self, poses: np.ndarray, noise_m: float = 0.02, noise_deg: float = 0.1, seed: int = 0):
        self.poses = np.asarray(poses)
        self.noise_m, self.noise_deg = noise_m, noise_deg
        self._rng = np.random.default_rng(seed)

    def __call__(self, a: GraphKeyframe, b: GraphKeyframe, guess: np.ndarray) -> Closure:
        truth = relative_pose(self.poses[a.frame], self.poses[b.frame])
        noise = se3(
            rpy_matrix(*np.radians(self._rng.normal(0, self.noise_deg, 3))), self._rng.normal(0, self.noise_m, 3)
        )
        return Closure(truth @ noise, 1.0, "ground_truth")


class FinderNetLoops:
    """FinderNet as the pipeline's LoopProposer and LoopCloser (seed 7.3).

    Each keyframe is canonicalized, rasterized and encoded once (``closure.prepare_scan``); the place
    distance of a query to its candidates is the detector's re-ranking distance (``DetectionConfig.rerank``: the
    Difference-CNN distance after DYT alignment less half the DYT's correlation peak), batched; the
    closure (``closure.close_inputs``) registers the two DEMs around DYT's yaw (``dyt_yaw``; else a
    Fourier-Mellin search over all yaws), refines with GICP and verifies. ``closure_dem="decoded"``
    registers the autoencoder's reconstructions as the seed does (7.5.3), ``"raw"`` the rasterized
    DEMs. The similarity is the cosine of the model's global descriptors (``FinderNet.global_descriptor``,
    unit norm, the detector's FAISS key); a scan without a ground plane is never a candidate.
    """

    def __init__(
        self,
        model,
        threshold: float | None = None,
        closure_config=None,
        canonical_config=None,
        closure_dem: str = "raw",
        dyt_yaw: bool = True,
        batch_size: int = 16,
    ):
        from findernet.closure import ClosureConfig
        from findernet.config import CanonicalConfig
        from findernet.detect import DetectionConfig

        if closure_dem not in ("raw", "decoded"):
            raise ConfigError(f"FinderNetLoops: closure_dem must be 'raw' or 'decoded', got {closure_dem!r}")
        self.model = model.eval()
        self.threshold = DetectionConfig().threshold if threshold is None else float(threshold)
        self.rerank = DetectionConfig().rerank  # the distance that threshold was calibrated for
        self.closure_config = closure_config or ClosureConfig()
        self.canonical_config = canonical_config or CanonicalConfig()
        self.closure_dem = closure_dem
        self.dyt_yaw = dyt_yaw
        self.batch_size = batch_size
        self._places: dict = {}  # keyframe id -> closure.ClosureInput (with its latent)
        self._descriptors: dict[int, np.ndarray] = {}  # keyframe id -> global descriptor (D, unit norm)
        self.not_levelled: dict[int, str] = {}  # keyframe id -> why it takes no part in loop detection

    def add(self, keyframe: GraphKeyframe) -> None:
        import dataclasses

        import torch

        from findernet.closure import prepare_scan
        from findernet.errors import InvalidScanError, NoGroundPlaneError

        decoded = self.closure_dem == "decoded"
        try:
            place = prepare_scan(
                keyframe.points,
                self.model if decoded else None,
                self.closure_config,
                self.model.config.dem,
                self.canonical_config,
                name=f"keyframe {keyframe.id}",
                gravity=keyframe.gravity,
            )
        except (NoGroundPlaneError, InvalidScanError) as exc:
            self.not_levelled[keyframe.id] = f"{type(exc).__name__}: {exc}"
            log.warning("keyframe %d takes no part in loop detection: %s", keyframe.id, exc)
            return
        latent = place.latent
        if latent is None:
            with torch.inference_mode():
                heights = torch.from_numpy(np.ascontiguousarray(place.heights, dtype=np.float32))[None, None]
                latent = self.model.encode(heights.to(self.model.device))
        with torch.inference_mode():
            self._descriptors[keyframe.id] = self.model.global_descriptor(latent)[0].float().cpu().numpy()
        # Closure needs the canonicalization's transform and the prepared cloud, not the raw points.
        canonical = dataclasses.replace(place.canonical, points=place.canonical.points[:0])
        self._places[keyframe.id] = dataclasses.replace(place, canonical=canonical, latent=latent)

    def distances(self, query: GraphKeyframe, candidates: list[GraphKeyframe]) -> np.ndarray:
        import torch

        distances = np.full(len(candidates), np.inf)
        if query.id not in self._places:
            return distances
        known = [i for i, k in enumerate(candidates) if k.id in self._places]
        query_latent = self._places[query.id].latent
        with torch.inference_mode():
            for start in range(0, len(known), self.batch_size):
                chunk = known[start : start + self.batch_size]
                batch = torch.cat([self._places[candidates[i].id].latent for i in chunk])
                _, distance = self.model.rank_pairs(query_latent, batch, self.rerank)
                distances[chunk] = distance.float().cpu().numpy()
        return distances

    def similarities(self, query: GraphKeyframe, candidates: list[GraphKeyframe]) -> np.ndarray:
        similarity = np.full(len(candidates), -np.inf)
        known = [i for i, k in enumerate(candidates) if k.id in self._descriptors]
        if query.id in self._descriptors and known:
            rows = np.stack([self._descriptors[candidates[i].id] for i in known])
            similarity[known] = rows @ self._descriptors[query.id]
        return similarity

    def __call__(self, a: GraphKeyframe, b: GraphKeyframe, guess: np.ndarray) -> Closure | None:
        """Close candidate a with query b; ``guess`` is not needed (the DEM registration is global)."""
        from findernet.closure import close_inputs
        from findernet.errors import ClosureError, InvalidScanError

        try:
            closure = close_inputs(
                self._places[a.id], self._places[b.id], self.model if self.dyt_yaw else None, self.closure_config
            )
        except (ClosureError, InvalidScanError):
            return None
        return Closure(
            np.asarray(closure.T, dtype=np.float64), float(closure.fitness), closure.stage, bool(closure.accepted)
        )


def make_loops(
    kind: str,
    source: SlamSource,
    model=None,
    seed: int = 0,
    closure_dem: str = "raw",
    dyt_yaw: bool = True,
    threshold: float | None = None,
):
    """(proposer, closer): ``findernet`` (the loaded FinderNet ``model``), ``ground-truth`` (oracle), or ``none``."""
    if kind == "none":
        return None, None
    if kind == "ground-truth":
        if source.ground_truth is None:
            raise ConfigError(f"{source.name}: --loops ground-truth needs ground-truth poses (poses.txt)")
        return GroundTruthProposer(source.ground_truth), GroundTruthCloser(source.ground_truth, seed=seed)
    if kind == "findernet":
        if model is None:
            raise ConfigError("loops 'findernet' need a loaded FinderNet model")
        loops = FinderNetLoops(model, threshold, closure_dem=closure_dem, dyt_yaw=dyt_yaw)
        return loops, loops
    raise ConfigError(f"loops must be 'findernet', 'ground-truth' or 'none', got {kind!r}")
