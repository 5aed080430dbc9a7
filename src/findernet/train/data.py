"""Training data: every scan of a sequence rasterized once into a cached DEM stack, and triplets mined from the
ground-truth positions (anchor, positive < ``positive_m``, negatives > ``negative_m``)."""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from findernet.config import SubmapConfig
from findernet.errors import SequenceError
from findernet.train.config import TrainConfig


@dataclass(frozen=True)
class TrainingSource:
    """A training sequence's folder and what its DEMs are made of: each scan alone, or ``submap`` keyframes
    (``findernet.submap``, merged by the poses with the config's drift), as detection describes that platform."""

    root: Path
    submap: SubmapConfig = SubmapConfig()

    @classmethod
    def of(cls, item) -> TrainingSource:
        """A source as given, or a folder's single scans."""
        return item if isinstance(item, TrainingSource) else cls(Path(item))


@dataclass
class TrainingSequence:
    """One sequence's cached DEMs (float16, K x H x W), the frames that produced one, and their positions."""

    name: str
    dems: np.ndarray
    positions: np.ndarray
    frame_ids: np.ndarray
    times: np.ndarray | None


def _cache_key(source: TrainingSource, dem_config, gravity: bool) -> str:
    """Hash of what determines the cached DEMs: the folder, the DEM and canonicalization settings, and (only when
    used, so that earlier caches stay valid) the submap and the IMU's up direction."""
    from findernet.config import CanonicalConfig

    settings = {
        "root": str(source.root.resolve()),
        "dem": dem_config.to_dict(),
        "canonical": CanonicalConfig().to_dict(),
    }
    if source.submap.scans > 1:
        settings["submap"] = source.submap.to_dict()
    if gravity:
        settings["gravity"] = True
    return hashlib.sha1(json.dumps(settings, sort_keys=True).encode()).hexdigest()[:12]


def load_sequence(source, dem_config, cache_dir: Path | None = None, progress: bool = True) -> TrainingSequence:
    """Rasterize every keyframe of a sequence (a folder or a TrainingSource; levelled by its gravity.txt when it
    has one, as detection does) or read the cache; keyframes without a ground plane are dropped."""
    from tqdm import tqdm

    from findernet.dem import dem_from_points
    from findernet.errors import InvalidScanError, NoGroundPlaneError
    from findernet.io import Sequence
    from findernet.odometry import merge_poses
    from findernet.submap import submap_scan

    source = TrainingSource.of(source)
    root = source.root
    sequence = Sequence.open(root)
    poses = sequence.require_poses()
    gravity = sequence.gravity
    cache = None
    if cache_dir is not None:
        cache = Path(cache_dir) / f"{root.name}_{_cache_key(source, dem_config, gravity is not None)}"
    if cache is not None and (cache.with_suffix(".dems.npy")).is_file():
        dems = np.load(cache.with_suffix(".dems.npy"))
        keep = np.load(cache.with_suffix(".keep.npy"))
        if len(keep) != len(sequence):
            raise SequenceError(f"{cache}: cache holds {len(keep)} frames, {root} has {len(sequence)}; delete it")
    else:
        merged_by = merge_poses(sequence, source.submap)
        heights, keep = [], np.zeros(len(sequence), dtype=bool)
        for k in tqdm(range(len(sequence)), desc=f"DEMs {root.name}", unit="scan", disable=not progress):
            points = submap_scan(sequence, k, source.submap, merged_by)
            try:
                _, dem = dem_from_points(points, dem_config, gravity=None if gravity is None else gravity[k])
            except (NoGroundPlaneError, InvalidScanError):
                continue
            heights.append(dem.heights.astype(np.float16))
            keep[k] = True
        if not heights:
            raise SequenceError(f"{root}: no scan gave a DEM (no ground plane found in any)")
        dems = np.stack(heights)
        if cache is not None:
            cache.parent.mkdir(parents=True, exist_ok=True)
            np.save(cache.with_suffix(".dems.npy"), dems)
            np.save(cache.with_suffix(".keep.npy"), keep)
    times = sequence.times[keep] if sequence.times is not None else None
    return TrainingSequence(root.name, dems, poses[keep, :3, 3], sequence.frame_ids[keep], times)


class TripletMiner:
    """Samples (sequence, anchor, positive, negative candidates) from ground-truth positions."""

    def __init__(self, sequences: list[TrainingSequence], config: TrainConfig):
        from scipy.spatial import cKDTree

        self.sequences = sequences
        self.config = config
        self.positives, self.revisits, self.far = [], [], []
        for seq in sequences:
            tree = cKDTree(seq.positions)
            near = tree.query_ball_point(seq.positions, config.positive_m)
            gap = np.abs(seq.frame_ids[:, None] - seq.frame_ids[None, :])
            pos = [
                np.array(
                    [
                        j
                        for j in js
                        if gap[i, j] >= config.positive_gap
                        and np.linalg.norm(seq.positions[i] - seq.positions[j]) < config.positive_m
                    ],
                    dtype=np.int64,
                )
                for i, js in enumerate(near)
            ]
            self.positives.append(pos)
            self.revisits.append([p[gap[i, p] > config.revisit_gap] for i, p in enumerate(pos)])
            distances = np.linalg.norm(seq.positions[:, None, :2] - seq.positions[None, :, :2], axis=-1)
            self.far.append(distances > config.negative_m)
        self.anchors = [
            (s, i)
            for s, pos in enumerate(self.positives)
            for i in range(len(pos))
            if len(pos[i]) and self.far[s][i].any()
        ]
        self.revisit_anchors = [(s, i) for s, i in self.anchors if len(self.revisits[s][i])]
        if not self.anchors:
            raise SequenceError(
                "no triplet found: no scan has a positive (< positive_m, >= positive_gap frames "
                "away) and a negative (> negative_m); use longer sequences"
            )

    def sample(self, count: int, rng: np.random.Generator, candidates: int = 1) -> list[tuple]:
        """``count`` tuples (sequence, anchor, positive, negative candidate indices)."""
        out = []
        for _ in range(count):
            use_revisit = self.revisit_anchors and rng.random() < self.config.revisit_share
            pool = self.revisit_anchors if use_revisit else self.anchors
            s, i = pool[rng.integers(len(pool))]
            positives = self.revisits[s][i] if use_revisit else self.positives[s][i]
            negatives = np.flatnonzero(self.far[s][i])
            out.append((s, i, int(rng.choice(positives)), rng.choice(negatives, size=candidates)))
        return out
