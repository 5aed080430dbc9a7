"""The training settings: optimization, triplet mining and validation (every field is a ``findernet train`` flag)."""

from __future__ import annotations

from dataclasses import dataclass

from findernet.config import Config
from findernet.errors import ConfigError


@dataclass(frozen=True)
class TrainConfig(Config):
    """Optimization and mining settings; every field is a CLI flag of ``findernet train``."""

    epochs: int = 10
    batch_size: int = 8
    triplets_per_epoch: int = 512
    lr: float = 1e-3
    weight_decay: float = 1e-4
    margin: float = 1.0
    recon_weight: float = 1.0
    descriptor_weight: float = 0.0  # weight of the global descriptor's triplet term (0: not trained directly)
    descriptor_margin: float = 0.02  # its margin, on squared distances of unit descriptors (0-4)
    positive_m: float = 3.0
    negative_m: float = 20.0
    positive_gap: int = 2  # frames: a positive is never the anchor's immediate neighbour
    revisit_gap: int = 50  # frames: positives this far apart in time are revisits, sampled preferentially
    revisit_share: float = 0.5
    hard_after: int = 2  # epochs of random negatives before hard-negative mining
    hard_candidates: int = 8
    augment_rotation: bool = False
    augment_occlusion: float = 0.0  # probability that a training DEM loses a random 30-120 deg sector
    augment_sparsity: float = 0.0  # each training DEM loses a uniform random share below this of its cells
    # train only the distance head (FeatureNet + distance CNN) of the --init weights, on their frozen autoencoder's
    # latents: the latents, and so the descriptor head, decoder offset and closure, stay the init weights'
    distance_only: bool = False
    val_exclusion: int = 50
    val_max_frames: int = 200
    val_candidates: int = 0  # 0: score every allowed pair; k > 0: re-rank the descriptor's top k
    val_every: int = 1  # validate every n-th epoch (and always after the last)
    seed: int = 0

    def __post_init__(self):
        if self.descriptor_weight < 0 or self.descriptor_margin <= 0:
            raise ConfigError(
                "TrainConfig: descriptor_weight >= 0 and descriptor_margin > 0 required, got "
                f"{self.descriptor_weight}, {self.descriptor_margin}"
            )
        if self.distance_only and self.descriptor_weight:
            raise ConfigError("TrainConfig: distance_only trains the distance head alone; descriptor_weight must be 0")
        if not (0 <= self.augment_occlusion <= 1 and 0 <= self.augment_sparsity < 1):
            raise ConfigError(
                "TrainConfig: augment_occlusion must be in [0, 1] and augment_sparsity in [0, 1), got "
                f"{self.augment_occlusion}, {self.augment_sparsity}"
            )
        if self.epochs < 1 or self.batch_size < 1 or self.triplets_per_epoch < self.batch_size or self.val_every < 1:
            raise ConfigError(
                "TrainConfig: epochs >= 1, batch_size >= 1, val_every >= 1 and "
                "triplets_per_epoch >= batch_size required"
            )
        if not 0 < self.positive_m < self.negative_m:
            raise ConfigError(
                f"TrainConfig: need 0 < positive_m < negative_m, got {self.positive_m}, {self.negative_m}"
            )
