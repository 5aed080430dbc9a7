"""Training FinderNet from sequences with ground-truth poses (triplet margin + reconstruction loss).

    findernet train --sequences SEQ [SEQ ...] --model cpu --val SEQ --out DIR [--epochs N] [--resume]

Triplets come from the poses: anchor, positive < 3 m away and at least ``positive_gap`` frames apart (so
it is not just the next scan), negative > 20 m away; after ``hard_after`` epochs the negative is the
hardest (smallest current distance) of ``hard_candidates`` random ones. DEMs are rasterized once per
sequence and cached as .npy in DIR/cache. Each epoch ends with protocol-1 AP (docs/evaluation.md) on the
validation sequence, a resumable checkpoint (safetensors + state.json) and metrics.csv.
Under ``torchrun`` the same command trains data-parallel (findernet.distributed).

The package front: ``config`` (TrainConfig), ``data`` (cached DEM stacks, triplet mining), ``loop`` (training,
validation, checkpoints) and ``recipe`` (the shipped weights' data and settings, from ``findernet recipe --out
DIR``; docs/models.md).
"""

from findernet.train.config import TrainConfig
from findernet.train.data import TrainingSequence, TrainingSource, TripletMiner, load_sequence
from findernet.train.descriptor import DescriptorTrainConfig, train_descriptor
from findernet.train.loop import OPTIMIZER_FILE, STATE_FILE, STATE_FORMAT, WEIGHTS_FILE, train, validation_ap
from findernet.train.recipe import (
    RECIPE_CALIBRATION,
    RECIPE_DESCRIPTOR,
    RECIPE_HALF,
    RECIPE_NOTES,
    RECIPE_PLATFORM_SEQUENCES,
    RECIPE_SEQUENCES,
    RECIPE_TRAINING,
    calibrate_decoder,
    calibrate_threshold,
    measure_decoder_offset,
    model_card,
    recipe_data,
)

__all__ = [
    "TrainConfig",
    "DescriptorTrainConfig",
    "train_descriptor",
    "TrainingSequence",
    "TripletMiner",
    "load_sequence",
    "TrainingSource",
    "train",
    "validation_ap",
    "STATE_FORMAT",
    "WEIGHTS_FILE",
    "OPTIMIZER_FILE",
    "STATE_FILE",
    "RECIPE_SEQUENCES",
    "RECIPE_PLATFORM_SEQUENCES",
    "RECIPE_CALIBRATION",
    "RECIPE_DESCRIPTOR",
    "RECIPE_TRAINING",
    "RECIPE_HALF",
    "RECIPE_NOTES",
    "recipe_data",
    "model_card",
    "measure_decoder_offset",
    "calibrate_decoder",
    "calibrate_threshold",
]
