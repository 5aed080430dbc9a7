"""The recipe of the shipped weights: its simulated data and training settings, the model card, and the decoder
offset measured on the validation sequence after training (``findernet recipe``, docs/models.md)."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np

from findernet.errors import ConfigError
from findernet.train.config import TrainConfig
from findernet.train.data import load_sequence

# The shipped weights' data: simulator sequences (name, simulate_sequence arguments); the last is validation.
RECIPE_SEQUENCES = [
    ("train_town_hdl64_loop", dict(world="town", sensor="hdl64", trajectory="loop", frames=500, seed=11)),
    ("train_suburb_vlp16_loop", dict(world="suburb", sensor="vlp16", trajectory="loop", frames=500, seed=12)),
    ("train_town_os0_drone", dict(world="town", sensor="os0-128", trajectory="drone", frames=200, seed=13)),
    ("val_town_hdl64_loop", dict(world="town", sensor="hdl64", trajectory="loop", frames=500, seed=14)),
]
RECIPE_TRAINING = {
    "cpu": TrainConfig(epochs=8, batch_size=8, triplets_per_epoch=384, val_max_frames=150, val_candidates=10, seed=0),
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
RECIPE_HALF = {"cpu": False, "paper": True}  # paper: the 64516 x 100 Linear alone is 26 MB in fp32
RECIPE_NOTES = {
    "cpu": "Trained to convergence on this data within a 35-minute CPU budget; the recommended model.",
    "paper": "A deliberately short CPU run (10 epochs x 32 triplets, batch 2: ~320 triplets, no hard negatives): "
    "the seed's shapes cost ~6 s per training step on one core. The distance head is far from "
    "converged; use it for the paper's shapes and timings, the cpu model for results. Stored as "
    "float16 (loaded as float32).",
}


def recipe_data(data_dir: Path, progress: bool = True) -> list[Path]:
    """Simulate the recipe's sequences into data_dir (skipping those already there)."""
    from findernet.sim import simulate_sequence

    folders = []
    for name, spec in RECIPE_SEQUENCES:
        folder = data_dir / name
        if not (folder / "poses.txt").is_file():
            simulate_sequence(folder, workers=2, progress=progress, **spec)
        folders.append(folder)
    return folders


def model_card(name: str, report: dict, half: bool, command: str, config: dict) -> dict:
    """The JSON card installed beside a configuration's weights: config, data recipe, training and validation."""
    import torch

    from findernet.runtime import __version__

    final = report["metrics"][-1]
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
            "train": [dict(name=n, **spec) for n, spec in RECIPE_SEQUENCES[:-1]],
            "validation": dict(name=RECIPE_SEQUENCES[-1][0], **RECIPE_SEQUENCES[-1][1]),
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
    }


def measure_decoder_offset(model, dems, batch_size: int = 32) -> tuple[float, float]:
    """Median shift (cells, row and col) from DEMs to their reconstructions: the decoded DEM holds the
    content of ``dem`` at p displaced by this offset. Registration as on decoded DEMs (low frequencies)."""
    from findernet.closure import ClosureConfig, phase_correlate
    from findernet.models import decode_latents, encode_dems

    limit = ClosureConfig().decoded_frequency_limit
    heights = [np.asarray(getattr(d, "heights", d), dtype=np.float32) for d in dems]
    if not heights:
        raise ConfigError("measure_decoder_offset needs at least one DEM")
    decoded = decode_latents(model, encode_dems(model, heights, batch_size))
    shifts = [phase_correlate(dec, raw, limit=limit)[0] for raw, dec in zip(heights, decoded, strict=True)]
    return tuple(float(v) for v in np.median(shifts, axis=0))


def calibrate_decoder(model, sequence_root: Path, cache_dir: Path | None = None, frames: int = 100):
    """The model's config with ``decoder_offset`` measured on (up to ``frames`` evenly spaced) DEMs of a
    sequence it was not trained on, so that closure on decoded DEMs can compensate it."""
    sequence = load_sequence(sequence_root, model.config.dem, cache_dir, progress=False)
    picks = np.linspace(0, len(sequence.dems) - 1, min(frames, len(sequence.dems))).round().astype(int)
    offset = measure_decoder_offset(model, sequence.dems[picks].astype(np.float32))
    return replace(model.config, decoder_offset=offset)
