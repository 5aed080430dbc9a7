"""Loop-detection methods behind one interface, and the registry ``eval detection`` picks them from.

A method turns one scan (N x 4, sensor frame) into a descriptor, stacks descriptors into a bank,
pre-selects candidates for a query (or keeps every allowed scan) and computes exact distances
(small = same place) between bank entries. P1 re-ranks each query's candidates by the exact distance;
P2 needs the full matrix, computed only while the number of pairs stays under ``max_p2_pairs``.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from findernet.config import Config
from findernet.errors import ConfigError
from findernet.eval import m2dp as m2dp_lib
from findernet.eval import scancontext as sc


@dataclass(frozen=True)
class MethodOptions(Config):
    """Settings shared by the method factories (only FinderNet uses the model ones)."""

    model: str = "cpu"  # findernet model configuration: cpu | paper
    weights: Path | None = None  # safetensors file; None = the weights shipped in the package
    device: str = "cpu"
    precision: str = "float32"  # the network's re-ranking arithmetic (FinderNet.set_precision)
    candidates: int = 10  # pre-selected candidates per query (ring key / global descriptor)
    screen: int | None = None  # FinderNet's descriptor candidates screened by the coarse DYT (DetectionConfig's)
    max_p2_pairs: int = 5_000_000  # P2 budget for cheap distances
    max_p2_model_pairs: int = 20_000  # P2 budget for the learned distance (one network pass per pair)

    def __post_init__(self):
        if self.candidates < 1:
            raise ConfigError(f"--candidates must be >= 1, got {self.candidates}")
        if self.screen is not None and self.screen < 0:
            raise ConfigError(f"--screen must be >= 0, got {self.screen}")
        if self.max_p2_pairs < 0 or self.max_p2_model_pairs < 0:
            raise ConfigError("P2 pair budgets must be >= 0")


class DetectionMethod(ABC):
    """One loop-detection method; descriptors may be any object, the bank whatever ``collate`` builds."""

    name: str = ""
    max_p2_pairs: int = 5_000_000

    @abstractmethod
    def describe(self, points: np.ndarray, gravity=None):
        """Descriptor of one scan (``gravity``: the IMU's up direction in its frame, for methods that level);
        raises a FinderNetError when the scan is unusable for this method."""

    @abstractmethod
    def collate(self, descriptors: list):
        """Stack descriptors (all valid) into a bank indexed 0..len-1."""

    @abstractmethod
    def distances(self, bank, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
        """len(rows) x len(cols) exact distances between bank entries (query rows, database cols)."""

    def candidates(self, bank, query: int, allowed: np.ndarray) -> np.ndarray:
        """Bank indices to re-rank for ``query`` among the ``allowed`` mask; default: all of them."""
        return np.nonzero(allowed)[0]

    def choose(self, bank, query: int, candidates: np.ndarray, distances: np.ndarray) -> tuple[int, float]:
        """P1's pick among a query's candidates: (position in ``candidates``, score, small = confident);
        default: the smallest distance."""
        best = int(np.argmin(distances))
        return best, float(distances[best])

    def pair_distances(self, bank, a: np.ndarray, b: np.ndarray, progress: bool = False) -> np.ndarray:
        """Distances of the pairs (a[k], b[k]) of bank indices; default: one ``distances`` row per query."""
        out = np.empty(len(a))
        for query in np.unique(a):
            selected = a == query
            out[selected] = self.distances(bank, np.array([query]), b[selected])[0]
        return out

    def summary(self) -> dict:
        """How the method searches, for the report."""
        return {"preselection": "none (exhaustive)"}

    def ranking_descriptors(self, bank) -> np.ndarray | None:
        """The unit vectors whose cosine similarity pre-selects candidates, or None (another pre-selection)."""
        return None


class ScanContextMethod(DetectionMethod):
    """Scan Context on the raw cloud as the authors' released C++ code does it: ring key = row mean height,
    its nearest neighbours re-ranked by the column-cosine distance searched around the sector-key shift."""

    name = "scancontext"

    def __init__(self, options: MethodOptions, config: sc.ScanContextConfig | None = None):
        self.config = config or sc.ScanContextConfig(candidates=options.candidates)
        self.max_p2_pairs = options.max_p2_pairs

    def describe(self, points, gravity=None):
        return sc.scan_context(points, self.config)

    def collate(self, descriptors):
        return (np.stack([d.matrix for d in descriptors]), np.stack([d.ring_key for d in descriptors]))

    def distances(self, bank, rows, cols):
        matrices, _ = bank
        return sc.distance_matrix(matrices[rows], matrices[cols], self.config)

    def candidates(self, bank, query, allowed):
        return sc.ring_key_candidates(bank[1], query, allowed, self.config.candidates)

    def summary(self):
        return self.config.describe()


class PaperScanContextMethod(ScanContextMethod):
    """Scan Context as the paper (and the authors' MATLAB release) describes it: ring key = share of occupied
    bins per ring, distance minimized over every column shift."""

    name = "scancontext-paper"

    def __init__(self, options: MethodOptions):
        super().__init__(
            options, sc.ScanContextConfig(candidates=options.candidates, ring_key="occupancy", search_ratio=None)
        )


class LevelledScanContextMethod(ScanContextMethod):
    """The released-code Scan Context on the cloud levelled by findernet's canonicalizer (heights above the
    ground plane, so no LIDAR_HEIGHT offset)."""

    name = "scancontext-levelled"

    def __init__(self, options: MethodOptions):
        super().__init__(options, sc.ScanContextConfig(candidates=options.candidates, height_offset=0.0))

    def describe(self, points, gravity=None):
        from findernet.canonical import canonicalize

        return sc.scan_context(canonicalize(points, gravity=gravity).points, self.config)

    def summary(self):
        return {**super().summary(), "levelling": "findernet.canonical.canonicalize"}


class M2DPMethod(DetectionMethod):
    """M2DP global descriptor, Euclidean distance, exhaustive search."""

    name = "m2dp"

    def __init__(self, options: MethodOptions):
        self.config = m2dp_lib.M2DPConfig()
        self.max_p2_pairs = options.max_p2_pairs

    def describe(self, points, gravity=None):
        return m2dp_lib.m2dp(points, self.config)

    def collate(self, descriptors):
        return np.stack(descriptors).astype(np.float64)

    def distances(self, bank, rows, cols):
        from scipy.spatial.distance import cdist

        return cdist(bank[rows], bank[cols])

    def summary(self):
        c = self.config
        signs = (
            "MATLAB pca's (released code)"
            if c.axis_signs == "matlab"
            else "positive third moment (not the released code's: keeps rotation invariance)"
        )
        return {
            **super().summary(),
            "variant": "authors' released MATLAB code (M2DP.m)",
            "principal_axis_signs": signs,
            "descriptor": f"{c.length} values (p {c.azimuths}, q {c.elevations}, l {c.rings}, t {c.sectors})",
        }


class FinderNetMethod(DetectionMethod):
    """FinderNet: canonicalize -> DEM -> latent; candidates by the global descriptor (top-k, L2), then the detector's
    re-ranking distance (``DetectionConfig.rerank``: DYT alignment + Difference Layer CNN less half the DYT's
    correlation peak) on each candidate pair, then, as
    ``LoopDetector`` does, the ``verify`` nearest by that distance re-ordered by their decoded DEMs'
    registration (``Verification.score``). ``findernet-network`` is the network alone."""

    name = "findernet"
    batch_pairs = 16  # pairs per network pass: 2.5 ms a pair on one CPU thread, 3.4-5.3 ms in passes of 64

    def __init__(self, options: MethodOptions, verify: int | None = None):
        from findernet.closure import ClosureConfig, decoded_config
        from findernet.detect import DetectionConfig
        from findernet.errors import CheckpointError
        from findernet.models import load_model

        try:
            self.model = load_model(options.model, options.device, options.weights, options.precision)
        except CheckpointError as exc:
            raise CheckpointError(
                f"{exc} (method 'findernet': pass --weights PATH, or leave findernet out of --methods)"
            ) from exc
        self.weights = str(options.weights) if options.weights else f"shipped ({options.model})"
        self.k = options.candidates
        self.screen = DetectionConfig().screen if options.screen is None else options.screen
        self.screen_grid = DetectionConfig().screen_grid  # the detector's screen, on its grid
        self.max_p2_pairs = options.max_p2_model_pairs
        self.verify = DetectionConfig().verify if verify is None else verify
        self.offset_weight = DetectionConfig().offset_weight
        self.rerank = DetectionConfig().rerank  # the re-ranking distance, as the detector's
        self.registration = decoded_config(ClosureConfig(icp=False))

    def describe(self, points, gravity=None):
        import torch

        from findernet.dem import dem_from_points

        _, dem = dem_from_points(points, self.model.config.dem, gravity=gravity)
        with torch.no_grad():
            heights = torch.from_numpy(np.ascontiguousarray(dem.heights, dtype=np.float32))[None, None]
            latent = self.model.encode(heights.to(self.model.device))
            descriptor = self.model.global_descriptor(latent)
        return latent[0].cpu(), descriptor[0].cpu().numpy()

    def collate(self, descriptors):
        import torch

        return torch.stack([d[0] for d in descriptors]), np.stack([d[1] for d in descriptors])

    def distances(self, bank, rows, cols):
        rows, cols = np.asarray(rows), np.asarray(cols)
        a, b = (m.ravel() for m in np.meshgrid(rows, cols, indexing="ij"))
        return self.pair_distances(bank, a, b).reshape(len(rows), len(cols))

    def pair_distances(self, bank, a, b, progress=False):
        """The learned distance of each pair, in batches of at most ``batch_pairs`` pairs of one ``a`` each (one
        network pass each, the DYT's work on that latent done once for its batch, as a query's is in detection)."""
        import torch
        from tqdm import tqdm

        latents, _ = bank
        a, b = np.asarray(a), np.asarray(b)
        out = np.empty(len(a))
        if len(a) == 0:
            return out
        device = self.model.device
        runs = np.flatnonzero(np.r_[True, a[1:] != a[:-1], True])  # boundaries of runs of one a
        batches = [
            (start, min(start + self.batch_pairs, end))
            for first, end in zip(runs[:-1], runs[1:], strict=True)
            for start in range(first, end, self.batch_pairs)
        ]
        with torch.no_grad():
            for start, stop in tqdm(
                batches, desc="findernet pairs", unit="batch", disable=not progress or len(batches) < 2
            ):
                one = latents[a[start : start + 1]].to(device)
                _, distance = self.model.rank_pairs(one, latents[b[start:stop]].to(device), self.rerank)
                out[start:stop] = distance.reshape(-1).cpu().numpy()
        return out

    def choose(self, bank, query, candidates, distances):
        """The network's order, then the ``verify`` best re-ordered by their DEM registration."""
        if not self.verify:
            return super().choose(bank, query, candidates, distances)
        import torch

        from findernet.detect import pick_verified

        head = np.argsort(distances, kind="stable")[: self.verify]  # only these need DYT's yaw
        latents, device = bank[0], self.model.device
        chosen = latents[candidates[head]]
        with torch.no_grad():
            yaws = self.model.align(latents[[query]].to(device), chosen.to(device))[0].cpu().numpy()
        best, score = pick_verified(
            self.model,
            latents[query],
            chosen.numpy(),
            yaws,
            distances[head],
            self.verify,
            self.registration,
            self.offset_weight,
        )
        return int(head[best]), score

    def ranking_descriptors(self, bank) -> np.ndarray:
        return bank[1]

    def candidates(self, bank, query, allowed):
        """The ``screen`` nearest by the global descriptor, of which the ``k`` most alike by the coarse DYT
        (``LoopDetector``'s candidate stage), or the ``k`` nearest without screening."""
        import torch

        found = np.nonzero(allowed)[0]
        depth = max(self.k, self.screen)
        if len(found) > depth:
            gaps = np.linalg.norm(bank[1][found] - bank[1][query], axis=1)
            found = found[np.sort(np.argpartition(gaps, depth - 1)[:depth])]
        if len(found) <= self.k:
            return found
        latents, device = bank[0], self.model.device
        with torch.no_grad():
            keep, _ = self.model.screen(
                latents[[query]].to(device), latents[found].to(device), self.k, self.screen_grid
            )
        return found[keep.cpu().numpy()]

    def summary(self):
        verify = (
            (
                f", then DEM registration of the best {min(self.verify, self.k)} "
                f"(fitness - {self.offset_weight} per m of offset)"
            )
            if self.verify
            else ""
        )
        preselection = f"global descriptor, {self.k} nearest (L2)"
        if self.screen > self.k:
            preselection = f"global descriptor, {self.screen} nearest (L2), the {self.k} most alike by the coarse DYT"
        return {
            "preselection": preselection,
            "rerank": f"model.rank_pairs {self.rerank!r} (DYT){verify}",
            "model_config": self.model.config.name,
            "weights": self.weights,
        }


METHODS: dict[str, Callable[[MethodOptions], DetectionMethod]] = {
    cls.name: cls
    for cls in (FinderNetMethod, ScanContextMethod, PaperScanContextMethod, LevelledScanContextMethod, M2DPMethod)
}
METHODS["findernet-network"] = lambda options: FinderNetMethod(options, verify=0)


def register_method(name: str, factory: Callable[[MethodOptions], DetectionMethod]) -> None:
    """Make a method available to ``eval detection`` and ``experiment six-dof`` under ``name``."""
    METHODS[name] = factory


def build_methods(names, options: MethodOptions = MethodOptions()) -> list[DetectionMethod]:
    """Instantiate methods by name; ConfigError on an unknown name."""
    names = [n.strip() for n in (names.split(",") if isinstance(names, str) else names) if n.strip()]
    unknown = [n for n in names if n not in METHODS]
    if unknown or not names:
        raise ConfigError(f"unknown detection method(s) {unknown or names}; known: {', '.join(sorted(METHODS))}")
    if len(set(names)) != len(names):
        raise ConfigError(f"detection methods listed twice: {names}")
    methods = []
    for name in names:
        method = METHODS[name](options)
        method.name = name
        methods.append(method)
    return methods
