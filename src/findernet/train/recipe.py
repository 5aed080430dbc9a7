"""The recipe of the shipped weights: its simulated data and training settings, the model card, and the decoder
offset measured on the validation sequence after training (``findernet recipe``, docs/models.md)."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np

from findernet.config import SubmapConfig
from findernet.errors import ConfigError
from findernet.train.config import TrainConfig
from findernet.train.data import TrainingSource, load_sequence
from findernet.train.descriptor import DescriptorTrainConfig

# The shipped weights' data (issue #15): simulated sequences randomized across world styles, sensors, mounting
# heights, voxel sizes, ray dropout, range noise, scene and vegetation change, route openings and drones; the last
# is validation. Kept out on purpose, so that the held-out sets (findernet.eval.heldout) still test them: the
# HDL-32E, OS1-64 and Livox-like sensors, 1 m voxels, 3-4 m lane changes and hilly ground; every seed (301-322,
# with the calibration sets below) differs from theirs (a test).
_BLOCKS = {"blocks": 3, "block_size": (40.0, 70.0)}
_DRONE_BLOCKS = {"blocks": 3, "block_size": (45.0, 60.0)}
_LOW_FLIGHT = {"altitude": (3.0, 12.0), "max_tilt_deg": 35.0}  # 3-12 m at +-35 deg
_DRONE_SUBMAP = dict(scans=20, step=2, centred=True, drift=0.01, yaw_drift_deg_per_m=0.02, scale_drift=0.01)
RECIPE_SEQUENCES = [
    ("corpus_town_hdl64", dict(world="town", sensor="hdl64", frames=400, seed=301, world_options=_BLOCKS)),
    (
        "corpus_suburb_vlp16_change",
        dict(
            world="suburb",
            sensor="vlp16",
            frames=400,
            seed=302,
            world_options={**_BLOCKS, "scene_change": 0.4, "vegetation_change": 0.3},
        ),
    ),
    (
        "corpus_park_vlp16_voxel",
        dict(world="park", sensor="vlp16", frames=400, seed=303, voxel=0.5, world_options=_BLOCKS),
    ),
    (
        "corpus_forest_hdl64_voxel",
        dict(world="forest", sensor="hdl64", frames=400, seed=304, voxel=0.3, world_options=_BLOCKS),
    ),
    (
        "corpus_town_os0_low_reverse",
        dict(
            world="town",
            sensor="os0-128",
            frames=400,
            seed=305,
            voxel=0.6,
            world_options=_BLOCKS,
            trajectory_options={"sensor_height": 1.0, "opening": "reverse"},
        ),
    ),
    (
        "corpus_suburb_hard_voxel",
        dict(world="suburb", sensor="hdl64", preset="hard", frames=400, seed=306, voxel=0.4, world_options=_BLOCKS),
    ),
    (
        "corpus_town_vlp16_noisy_low",
        dict(
            world="town",
            sensor="vlp16",
            frames=400,
            seed=307,
            world_options=_BLOCKS,
            sensor_options={"dropout": 0.15, "range_noise": 0.05},
            trajectory_options={"sensor_height": 0.8},
        ),
    ),
    (
        "corpus_suburb_os0_keyframes",
        dict(
            world="suburb",
            sensor="os0-128",
            frames=400,
            seed=308,
            voxel=0.8,
            world_options=_BLOCKS,
            trajectory_options={"step": 1.2},
        ),
    ),
    (
        "corpus_park_hdl64_high_reverse",
        dict(
            world="park",
            sensor="hdl64",
            frames=400,
            seed=309,
            world_options={**_BLOCKS, "vegetation_change": 0.5},
            trajectory_options={"sensor_height": 2.2, "opening": "reverse"},
        ),
    ),
    (
        "corpus_town_hdl64_parked_voxel",
        dict(
            world="town",
            sensor="hdl64",
            frames=400,
            seed=310,
            voxel=0.5,
            world_options={**_BLOCKS, "parked_cars": 1.5, "scene_change": 0.6},
        ),
    ),
    ("corpus_town_drone", dict(world="town", trajectory="drone", frames=250, seed=311, world_options=_DRONE_BLOCKS)),
    (
        "corpus_suburb_drone_low",
        dict(
            world="suburb",
            trajectory="drone",
            frames=250,
            seed=312,
            world_options=_DRONE_BLOCKS,
            trajectory_options=_LOW_FLIGHT,
        ),
    ),
    (
        "val_suburb_vlp16_voxel_reverse",
        dict(
            world="suburb",
            sensor="vlp16",
            frames=400,
            seed=320,
            voxel=0.6,
            world_options=_BLOCKS,
            trajectory_options={"sensor_height": 1.2, "opening": "reverse"},
        ),
    ),
]
# Issue #16's platforms, added to the corpus by ``findernet recipe --platforms`` (a candidate measured in
# docs/models.md, not the shipped weights): walking robots and handheld sensors, and
# drones as the centred submap keyframes they are detected by (merged by odometry with 1 % scale and 0.02 deg/m
# yaw drift), each with an IMU's up direction (gravity.txt); seeds 313-316, none of the platform evaluations'
# (findernet.eval.heldout.PLATFORM_SETS, a test).
RECIPE_PLATFORM_SEQUENCES = [
    ("corpus_park_legged", dict(world="park", trajectory="legged", frames=300, seed=313, imu_noise_deg=0.5)),
    ("corpus_suburb_handheld", dict(world="suburb", trajectory="handheld", frames=300, seed=314, imu_noise_deg=0.5)),
    (
        "corpus_town_drone_submaps",
        dict(
            world="town",
            trajectory="drone",
            frames=250,
            seed=315,
            imu_noise_deg=0.5,
            world_options=_DRONE_BLOCKS,
            submap=_DRONE_SUBMAP,
        ),
    ),
    (
        "corpus_suburb_drone_low_submaps",
        dict(
            world="suburb",
            trajectory="drone",
            frames=250,
            seed=316,
            imu_noise_deg=0.5,
            world_options=_DRONE_BLOCKS,
            trajectory_options=_LOW_FLIGHT,
            submap=_DRONE_SUBMAP,
        ),
    ),
]
# Development sets beside the validation sequence: the detector's threshold is calibrated on the three (and
# training variants were compared on them), never on real scans or the held-out sets.
RECIPE_CALIBRATION = [
    (
        "dev_town_os0_keyframes_low",
        dict(
            world="town",
            sensor="os0-128",
            frames=400,
            seed=321,
            voxel=0.7,
            world_options=_BLOCKS,
            trajectory_options={"sensor_height": 0.9, "opening": "reverse"},
        ),
    ),
    (
        "dev_park_vlp16_change",
        dict(
            world="park",
            sensor="vlp16",
            frames=400,
            seed=322,
            voxel=0.4,
            world_options={**_BLOCKS, "vegetation_change": 0.4, "scene_change": 0.4},
        ),
    ),
]
RECIPE_TRAINING = {
    "cpu": TrainConfig(
        epochs=24,
        batch_size=8,
        triplets_per_epoch=512,
        augment_occlusion=0.5,
        augment_sparsity=0.5,
        val_max_frames=150,
        val_candidates=10,
        seed=0,
    ),
    "paper": TrainConfig(
        epochs=10,
        batch_size=2,
        triplets_per_epoch=32,
        lr=3e-4,
        hard_after=99,
        val_max_frames=150,
        val_candidates=3,
        val_every=10,
        seed=0,
    ),
}
# The learned global descriptor's stage, on the trained weights with their backbone frozen (issue #20); its
# settings were chosen by candidate recall on the validation and calibration sets. paper keeps the hand-made one.
RECIPE_DESCRIPTOR = {"cpu": DescriptorTrainConfig()}
RECIPE_HALF = {"cpu": False, "paper": True}  # paper: the 64516 x 100 Linear alone is 26 MB in fp32
RECIPE_NOTES = {
    "cpu": "The recommended model. Trained from scratch on the domain-randomized corpus with occlusion and "
    "sparsity augmentation, as 2 torchrun processes x 1 thread (the same settings as one process, up to float "
    "rounding; docs/models.md), 12 epochs and then resumed to 24: the 24-epoch weights were chosen over the "
    "12-epoch ones, over rotation augmentation and over a descriptor loss term by P1 AP on the validation and "
    "calibration sets (simulated, never trained on), not on real scans or the held-out sets.",
    "paper": "A deliberately short CPU run (10 epochs x 32 triplets, batch 2: ~320 triplets, no hard negatives): "
    "the seed's shapes cost ~6 s per training step on one core. The distance head is far from "
    "converged; use it for the paper's shapes and timings, the cpu model for results. Stored as "
    "float16 (loaded as float32). Trained on the recipe's earlier data (the three sequences this card lists); "
    "rerunning the recipe now trains it on the domain-randomized corpus.",
}


def recipe_split(platforms: bool = False) -> tuple[list[tuple[str, dict]], tuple[str, dict]]:
    """(the training sequences, the validation one) as (name, spec) pairs: RECIPE_SEQUENCES without its last, which
    validates, and with ``platforms`` RECIPE_PLATFORM_SEQUENCES added."""
    return RECIPE_SEQUENCES[:-1] + (RECIPE_PLATFORM_SEQUENCES if platforms else []), RECIPE_SEQUENCES[-1]


def recipe_data(
    data_dir: Path, platforms: bool = False, progress: bool = True
) -> tuple[list[TrainingSource], Path, list[Path]]:
    """Simulate the recipe's sequences (with ``platforms``, RECIPE_PLATFORM_SEQUENCES too) and calibration sets into
    data_dir (skipping those already there): (training sources, validation folder, calibration folders)."""
    from findernet.sim import simulate_sequence

    def source(name: str, spec: dict) -> TrainingSource:
        spec = dict(spec)
        submap = SubmapConfig.from_dict(spec.pop("submap", {}))
        if not (data_dir / name / "poses.txt").is_file():
            simulate_sequence(data_dir / name, workers=2, progress=progress, **spec)
        return TrainingSource(data_dir / name, submap)

    train, validation = recipe_split(platforms)
    sources = [source(name, spec) for name, spec in train]
    calibration = [source(name, spec).root for name, spec in RECIPE_CALIBRATION]
    return sources, source(*validation).root, calibration


def model_card(
    name: str,
    report: dict,
    half: bool,
    command: str,
    config: dict,
    threshold: dict,
    descriptor: dict | None,
    platforms: bool = False,
) -> dict:
    """The JSON card installed beside a configuration's weights: config, data recipe (``platforms``: with
    RECIPE_PLATFORM_SEQUENCES), training, validation, the decoder offset (in ``config``), the descriptor stage's
    report (``train_descriptor``; None: hand-made) and the detector threshold ``calibrate_threshold`` measured."""
    import torch

    from findernet.runtime import __version__

    final = report["metrics"][-1]
    train, (validation, validation_spec) = recipe_split(platforms)
    return {
        "name": name,
        "format": "safetensors",
        "dtype": "float16" if half else "float32",
        "findernet_version": __version__,
        "config": config,
        "training": {
            "command": command,
            "train_config": report["train_config"],
            "epochs": report["epochs"],
            "wall_s": round(report["wall_s"], 1),
            "threads": torch.get_num_threads(),
            "triplet_anchors": report["triplet_anchors"],
            "revisit_anchors": report["revisit_anchors"],
            "frames": report["train_frames"],
        },
        "data": {
            "generator": "findernet.sim.simulate_sequence",
            "train": [dict(name=n, **spec) for n, spec in train],
            "validation": dict(name=validation, **validation_spec),
            "calibration": [dict(name=n, **spec) for n, spec in RECIPE_CALIBRATION],
            "augmentation": {k: v for k, v in report["train_config"].items() if k.startswith("augment_") and v},
        },
        "validation": {
            "protocol": "P1 top-1, positive < 4 m, exclusion 50 frames (docs/evaluation.md); "
            f"{report['train_config']['val_max_frames']} evenly spaced frames, top-"
            f"{report['train_config']['val_candidates'] or 'all'} descriptor candidates re-ranked",
            "ap_p1": final["val_ap_p1"],
            "max_f1_p1": final["val_max_f1_p1"],
            "recall_at_1": final["val_recall_at_1"],
        },
        "loss": {"first_epoch": report["metrics"][0]["loss"], "last_epoch": final["loss"]},
        "notes": RECIPE_NOTES[name],
        "decoder_offset": {
            "cells": list(config["decoder_offset"]),
            "measured_on": f"{validation} (the recipe's validation sequence), 100 evenly spaced DEMs",
            "command": "findernet.train.calibrate_decoder (run by the recipe after training)",
        },
        "global_descriptor": _descriptor_card(descriptor, validation),
        "detection_threshold": {
            **threshold,
            "measured_on": "the validation sequence and RECIPE_CALIBRATION (simulated, never trained on)",
            "command": "findernet.train.calibrate_threshold (run by the recipe after training)",
        },
    }


def _descriptor_card(report: dict | None, validation: str) -> dict:
    if report is None:
        return {"kind": "spectrum", "trained": False}
    final = report["metrics"][-1]
    return {
        "kind": "learned",
        "command": "findernet.train.train_descriptor (run by the recipe after the decoder offset; backbone frozen)",
        "descriptor_config": report["descriptor_config"],
        "train_frames": report["train_frames"],
        "wall_s": round(report["wall_s"], 1),
        "validation": {
            "sequence": validation,
            "protocol": "candidate recall@k: a true place < 4 m among the k most similar earlier scans "
            f"more than {report['descriptor_config']['val_exclusion']} frames away",
            "learned": {k: v for k, v in final.items() if k.startswith("recall_at_") or k == "n_revisits"},
            "spectrum_same_run": report["val_spectrum_descriptor"],
        },
    }


def measure_decoder_offset(model, dems) -> tuple[float, float]:
    """Median shift (cells, row and col) from DEMs to their reconstructions: the decoded DEM holds the
    content of ``dem`` at p displaced by this offset. Registration as on decoded DEMs (low frequencies)."""
    from findernet.closure import ClosureConfig, phase_correlate
    from findernet.models import decode_latents, encode_dems

    limit = ClosureConfig().decoded_frequency_limit
    heights = [np.asarray(getattr(d, "heights", d), dtype=np.float32) for d in dems]
    if not heights:
        raise ConfigError("measure_decoder_offset needs at least one DEM")
    decoded = decode_latents(model, encode_dems(model, heights))
    shifts = [phase_correlate(dec, raw, limit=limit)[0] for raw, dec in zip(heights, decoded, strict=True)]
    return tuple(float(v) for v in np.median(shifts, axis=0))


def calibrate_decoder(model, sequence_root: Path, cache_dir: Path | None = None, frames: int = 100):
    """The model's config with ``decoder_offset`` measured on (up to ``frames`` evenly spaced) DEMs of a
    sequence it was not trained on, so that closure on decoded DEMs can compensate it."""
    sequence = load_sequence(sequence_root, model.config.dem, cache_dir, progress=False)
    picks = np.linspace(0, len(sequence.dems) - 1, min(frames, len(sequence.dems))).round().astype(int)
    offset = measure_decoder_offset(model, sequence.dems[picks].astype(np.float32))
    return replace(model.config, decoder_offset=offset)


def calibrate_threshold(weights: Path, sequences, model: str = "cpu", precision: float = 0.99) -> dict:
    """The re-ranking distance (``DetectionConfig.rerank``) at or below which the detector calls a match a loop: the
    largest top-1 distance of the network alone at which P1 precision (past-only, 50-frame exclusion) over the queries
    of all
    ``sequences`` (simulated, never trained on) pooled is still >= ``precision``, and each sequence's recall
    there (threshold None, with the reason, when the pooled queries never reach that precision)."""
    from scipy.linalg import block_diag

    from findernet.detect import DetectionConfig
    from findernet.eval.detection import describe_frames, prepare_run, top1_matches
    from findernet.eval.methods import MethodOptions
    from findernet.eval.metrics import Exclusion, evaluate_top1

    options = MethodOptions(model=model, weights=Path(weights))
    runs = []  # per sequence: (name, best index, best distance, positions, allowed)
    for sequence in sequences:
        frames, indices, methods, allowed, positions = prepare_run(
            sequence, "findernet-network", Exclusion(past_only=True), 1, None, options
        )
        described = describe_frames(frames, indices, methods, progress=False)[0]
        best, distance, _ = top1_matches(described, allowed, positions, progress=False)
        runs.append((Path(sequence).name, best, distance, np.asarray(positions, dtype=np.float64), allowed))
    # one block-diagonal problem: every sequence's queries pooled, none matching into another sequence
    starts = np.cumsum([0] + [len(r[1]) for r in runs[:-1]])
    pooled = evaluate_top1(
        np.concatenate(
            [np.where(best >= 0, best + start, -1) for (_, best, *_), start in zip(runs, starts, strict=True)]
        ),
        np.concatenate([r[2] for r in runs]),
        np.concatenate([r[3] + [1e6 * k, 0.0, 0.0] for k, r in enumerate(runs)]),
        block_diag(*[r[4] for r in runs]).astype(bool),
    ).p1
    try:
        threshold = threshold_at_precision(pooled, precision, "the calibration sequences")
    except ConfigError as exc:  # the weights are kept: the card says why they have no calibrated threshold
        return {"threshold": None, "precision": precision, "rerank": DetectionConfig().rerank, "error": str(exc)}
    threshold = math.floor(threshold * 1000) / 1000  # rounded down: the precision still holds there
    recall = {}
    for name, best, distance, positions, allowed in runs:
        curve = evaluate_top1(best, distance, positions, allowed).p1
        recall[name] = float(curve.recall[curve.thresholds <= threshold].max(initial=0.0))
    return {"threshold": threshold, "precision": precision, "rerank": DetectionConfig().rerank, "recall": recall}


def threshold_at_precision(curve, precision: float, source: str = "the curve") -> float:
    """The largest threshold of a PR curve at which precision is still >= ``precision`` (ConfigError if none)."""
    precise = np.flatnonzero(np.asarray(curve.precision) >= precision)
    if not len(precise):
        raise ConfigError(f"no threshold reaches precision {precision} on {source}")
    return float(np.asarray(curve.thresholds)[precise[-1]])
