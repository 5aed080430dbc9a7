"""Training FinderNet from sequences with ground-truth poses (triplet margin + reconstruction loss).

    findernet train --sequences SEQ [SEQ ...] --config cpu --val SEQ --out DIR [--epochs N] [--resume]

Triplets come from the poses: anchor, positive < 3 m away and at least ``positive_gap`` frames apart (so
it is not just the next scan), negative > 20 m away; after ``hard_after`` epochs the negative is the
hardest (smallest current distance) of ``hard_candidates`` random ones. DEMs are rasterised once per
sequence and cached as .npy in DIR/cache. Each epoch ends with protocol-1 AP (SPEC section 3) on the
validation sequence, a resumable checkpoint (safetensors + state.json), metrics.csv and curves.png.
Under ``torchrun`` the same command trains data-parallel (findernet.distributed).

The shipped weights come from ``python -m findernet.train recipe --out DIR`` (see docs/models.md).
"""

from __future__ import annotations

import argparse
import csv
import hashlib
import json
import math
import time
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from findernet.cli.options import number
from findernet.errors import ConfigError, FinderNetError, SequenceError

if TYPE_CHECKING:
    import torch

STATE_FORMAT = "findernet-train-1"
WEIGHTS_FILE, OPTIMIZER_FILE, STATE_FILE = "checkpoint.safetensors", "optimizer.safetensors", "state.json"


@dataclass(frozen=True)
class TrainConfig:
    """Optimisation and mining settings; every field is a CLI flag of ``findernet train``."""

    epochs: int = 10
    batch_size: int = 8
    triplets_per_epoch: int = 512
    lr: float = 1e-3
    weight_decay: float = 1e-4
    margin: float = 1.0
    recon_weight: float = 1.0
    positive_m: float = 3.0
    negative_m: float = 20.0
    positive_gap: int = 2  # frames: a positive is never the anchor's immediate neighbour
    revisit_gap: int = 50  # frames: positives this far apart in time are revisits, sampled preferentially
    revisit_share: float = 0.5
    hard_after: int = 2  # epochs of random negatives before hard-negative mining
    hard_candidates: int = 8
    augment_rotation: bool = False
    val_exclusion: int = 50
    val_max_frames: int = 200
    val_candidates: int = 0  # 0: score every allowed pair; k > 0: re-rank the descriptor's top k
    val_every: int = 1  # validate every n-th epoch (and always after the last)
    seed: int = 0

    def __post_init__(self):
        if self.epochs < 1 or self.batch_size < 1 or self.triplets_per_epoch < self.batch_size or self.val_every < 1:
            raise ConfigError("TrainConfig: epochs >= 1, batch_size >= 1, val_every >= 1 and "
                              "triplets_per_epoch >= batch_size required")
        if not 0 < self.positive_m < self.negative_m:
            raise ConfigError(f"TrainConfig: need 0 < positive_m < negative_m, got {self.positive_m}, "
                              f"{self.negative_m}")


# ---------------------------------------------------------------------------------------------- data


@dataclass
class TrainingSequence:
    """One sequence's cached DEMs (float16, K x H x W), the frames that produced one, and their positions."""

    name: str
    dems: np.ndarray
    positions: np.ndarray
    frame_ids: np.ndarray
    times: np.ndarray | None


def _cache_key(root: Path, dem_config) -> str:
    """Hash of what determines the cached DEMs: the folder, the DEM and the canonicalisation settings."""
    from findernet.config import CanonicalConfig

    text = json.dumps({"root": str(root.resolve()), "dem": dem_config.to_dict(),
                       "canonical": CanonicalConfig().to_dict()}, sort_keys=True)
    return hashlib.sha1(text.encode()).hexdigest()[:12]


def load_sequence(root, dem_config, cache_dir: Path | None = None, progress: bool = True) -> TrainingSequence:
    """Rasterise every scan of a sequence (or read the cache); scans without a ground plane are dropped."""
    from tqdm import tqdm

    from findernet.dem import dem_from_points
    from findernet.errors import InvalidScanError, NoGroundPlaneError
    from findernet.io import Sequence

    root = Path(root)
    sequence = Sequence.open(root)
    poses = sequence.require_poses()
    cache = None
    if cache_dir is not None:
        cache = Path(cache_dir) / f"{root.name}_{_cache_key(root, dem_config)}"
    if cache is not None and (cache.with_suffix(".dems.npy")).is_file():
        dems = np.load(cache.with_suffix(".dems.npy"))
        keep = np.load(cache.with_suffix(".keep.npy"))
        if len(keep) != len(sequence):
            raise SequenceError(f"{cache}: cache holds {len(keep)} frames, {root} has {len(sequence)}; delete it")
    else:
        heights, keep = [], np.zeros(len(sequence), dtype=bool)
        for k in tqdm(range(len(sequence)), desc=f"DEMs {root.name}", unit="scan", disable=not progress):
            try:
                _, dem = dem_from_points(sequence.scan(k), dem_config)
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
            pos = [np.array([j for j in js if gap[i, j] >= config.positive_gap
                             and np.linalg.norm(seq.positions[i] - seq.positions[j]) < config.positive_m],
                            dtype=np.int64) for i, js in enumerate(near)]
            self.positives.append(pos)
            self.revisits.append([p[gap[i, p] > config.revisit_gap] for i, p in enumerate(pos)])
            distances = np.linalg.norm(seq.positions[:, None, :2] - seq.positions[None, :, :2], axis=-1)
            self.far.append(distances > config.negative_m)
        self.anchors = [(s, i) for s, pos in enumerate(self.positives) for i in range(len(pos))
                        if len(pos[i]) and self.far[s][i].any()]
        self.revisit_anchors = [(s, i) for s, i in self.anchors if len(self.revisits[s][i])]
        if not self.anchors:
            raise SequenceError("no triplet found: no scan has a positive (< positive_m, >= positive_gap frames "
                                "away) and a negative (> negative_m); use longer sequences")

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


# ------------------------------------------------------------------------------------------ metrics


def validation_ap(model, sequence: TrainingSequence, config: TrainConfig, device) -> dict:
    """Protocol 1 (top-1, SPEC section 3) AP, max F1 and Recall@1 of the model on a sequence."""
    import torch

    from findernet.eval.metrics import Exclusion, evaluate_top1

    index = np.arange(len(sequence.dems))
    if len(index) > config.val_max_frames:
        index = np.linspace(0, len(index) - 1, config.val_max_frames).round().astype(np.int64)
    model.eval()
    with torch.no_grad():
        latents = torch.cat([model.encode(torch.from_numpy(sequence.dems[index[k:k + 16]].astype(np.float32))
                                          .to(device)[:, None]) for k in range(0, len(index), 16)])
        descriptors = model.global_descriptor(latents) if config.val_candidates else None
        features = model.features(latents)
        allowed = Exclusion(frames=config.val_exclusion).allowed(sequence.frame_ids[index])
        best_index = np.full(len(index), -1)
        best_distance = np.full(len(index), np.inf)
        for q in range(len(index)):
            cands = np.flatnonzero(allowed[q])
            if not len(cands):
                continue
            if config.val_candidates and len(cands) > config.val_candidates:
                similarity = (descriptors[cands] @ descriptors[q]).cpu().numpy()
                cands = cands[np.argsort(-similarity)[: config.val_candidates]]
            distances = []
            for c in np.array_split(cands, max(1, len(cands) // 64)):
                _, rotated = model.align(latents[[q]], latents[c])
                distances.append(model.distance_aligned(rotated, latents[c], features[c]))
            distances = torch.cat(distances).cpu().numpy()
            best_index[q] = cands[distances.argmin()]
            best_distance[q] = distances.min()
    result = evaluate_top1(best_index, best_distance, sequence.positions[index], allowed)
    summary = {k: float(v) for k, v in result.summary().items()}
    summary.update(n_queries=result.n_queries, n_revisits=result.n_revisits)
    return summary


def plot_curves(rows: list[dict], path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    epochs = [r["epoch"] for r in rows]
    fig, (left, right) = plt.subplots(1, 2, figsize=(10, 4))
    for key in ("loss", "triplet_loss", "recon_loss"):
        left.plot(epochs, [r[key] for r in rows], marker="o", label=key)
    left.set_xlabel("epoch")
    left.set_ylabel("training loss")
    left.legend()
    right.plot(epochs, [r["val_ap_p1"] for r in rows], marker="o", label="AP (P1)")
    right.plot(epochs, [r["val_recall_at_1"] for r in rows], marker="s", label="Recall@1")
    right.set_xlabel("epoch")
    right.set_ylim(0, 1)
    right.set_title("validation")
    right.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


# --------------------------------------------------------------------------------------- checkpoints


def _save_optimizer(optimizer: torch.optim.Optimizer, path: Path) -> None:
    import torch
    from safetensors.torch import save_file

    state = optimizer.state_dict()
    tensors, scalars = {}, {}
    for index, values in state["state"].items():
        for name, value in values.items():
            if torch.is_tensor(value):
                tensors[f"{index}.{name}"] = value.detach().cpu().contiguous()
            else:
                scalars[f"{index}.{name}"] = value
    save_file(tensors, str(path), metadata={"param_groups": json.dumps(state["param_groups"]),
                                            "scalars": json.dumps(scalars)})


def _load_optimizer(optimizer: torch.optim.Optimizer, path: Path) -> None:
    from safetensors import safe_open

    from findernet.errors import CheckpointError

    try:
        with safe_open(str(path), framework="pt") as handle:
            metadata = handle.metadata()
            tensors = {key: handle.get_tensor(key) for key in handle.keys()}
        groups = json.loads(metadata["param_groups"])
        scalars = json.loads(metadata["scalars"])
    except Exception as exc:
        raise CheckpointError(f"{path}: unreadable optimizer state: {exc}") from exc
    state: dict = {}
    for key, value in list(tensors.items()) + list(scalars.items()):
        index, name = key.split(".", 1)
        state.setdefault(int(index), {})[name] = value
    try:
        optimizer.load_state_dict({"state": state, "param_groups": groups})
    except (ValueError, KeyError) as exc:
        raise CheckpointError(f"{path}: optimizer state does not fit this model: {exc}") from exc


# ------------------------------------------------------------------------------------------ training


def _batch(sequences, items, dems_of) -> torch.Tensor:
    import torch

    return torch.from_numpy(np.stack([dems_of(sequences[s], k) for s, k in items]).astype(np.float32))[:, None]


def train(sequences, val, out_dir, model_config="cpu", config: TrainConfig = TrainConfig(), device="cpu",
          resume: bool = False, progress: bool = True, init_weights=None) -> dict:
    """Train (or resume) and return the summary also written to DIR/report.json.

    Under torchrun (WORLD_SIZE > 1, see findernet.distributed) every process runs this with the same arguments:
    each takes its share of every global batch of ``config.batch_size``, and rank 0 alone writes the cache,
    checkpoints, metrics and report and validates (its returned report is the complete one).
    """
    from findernet.distributed import process_group

    with process_group(device) as (ranks, device):
        return _train(sequences, val, Path(out_dir), model_config, config, device, resume, progress, init_weights,
                      ranks)


def _train(sequences, val, out_dir: Path, model_config, config: TrainConfig, device, resume: bool, progress: bool,
           init_weights, ranks) -> dict:
    import torch
    from tqdm import tqdm

    from findernet.distributed import TrainingObjective, barrier, main_first, mean_over_ranks, parallel
    from findernet.models import FinderNet, ModelConfig, load_weights
    from findernet.models.dyt import rotate
    from findernet.runtime import __version__

    share = ranks.share(config.batch_size)
    progress = progress and ranks.main
    out_dir.mkdir(parents=True, exist_ok=True)
    mconfig = model_config if isinstance(model_config, ModelConfig) else ModelConfig.named(model_config)
    torch.manual_seed(config.seed)
    np.random.seed(config.seed)
    cache = out_dir / "cache"
    with main_first(ranks):
        train_data = [load_sequence(s, mconfig.dem, cache, progress) for s in sequences]
        val_data = load_sequence(val, mconfig.dem, cache, progress) if val is not None and ranks.main else None
    miner = TripletMiner(train_data, config)

    model = FinderNet(mconfig).to(device)
    optimizer = torch.optim.AdamW(model.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    state_path, weights_file, optimizer_file = out_dir / STATE_FILE, out_dir / WEIGHTS_FILE, out_dir / OPTIMIZER_FILE
    rows, start_epoch, wall_before = [], 0, 0.0
    if resume and state_path.is_file():
        state = json.loads(state_path.read_text())
        def training_settings(values: dict) -> dict:  # what shapes the weights: not epochs or validation
            return {k: v for k, v in values.items() if k != "epochs" and not k.startswith("val_")}

        saved, wanted = training_settings(state.get("train_config", {})), training_settings(asdict(config))
        if state.get("format") != STATE_FORMAT or saved != wanted or state.get("model_config") != mconfig.to_dict():
            raise ConfigError(f"{state_path}: the checkpoint was made with other settings (only --epochs and "
                              "--val-* may change on --resume); use another --out")
        load_weights(model, weights_file)
        _load_optimizer(optimizer, optimizer_file)
        rows, start_epoch, wall_before = state["metrics"], state["epoch"], state["wall_s"]
    elif init_weights is not None:
        load_weights(model, init_weights)
    objective = parallel(TrainingObjective(model, config.margin, config.recon_weight), ranks, device)

    def dem_of(seq, k):
        return seq.dems[k]

    started = time.perf_counter()
    for epoch in range(start_epoch, config.epochs):
        rng = np.random.default_rng([config.seed, epoch])
        torch.manual_seed(config.seed * 100003 + epoch)
        hard = epoch >= config.hard_after and config.hard_candidates > 1
        triplets = miner.sample(config.triplets_per_epoch, rng, config.hard_candidates if hard else 1)
        steps = len(triplets) // config.batch_size
        totals = np.zeros(3)
        bar = tqdm(range(steps), desc=f"epoch {epoch + 1}/{config.epochs}", unit="batch", disable=not progress)
        for step in bar:
            chunk = triplets[step * config.batch_size:(step + 1) * config.batch_size][share]
            anchors = _batch(train_data, [(s, a) for s, a, _, _ in chunk], dem_of).to(device)
            positives = _batch(train_data, [(s, p) for s, _, p, _ in chunk], dem_of).to(device)
            if hard:
                model.eval()
                with torch.no_grad():
                    la = model.encode(anchors)
                    flat = [(s, int(n)) for s, _, _, ns in chunk for n in ns]
                    ln = model.encode(_batch(train_data, flat, dem_of).to(device))
                    k = config.hard_candidates
                    d = model.distance(la.repeat_interleave(k, 0), ln).reshape(len(chunk), k)
                    pick = d.argmin(dim=1).cpu().numpy()
                negatives_idx = [(s, int(ns[pick[b]])) for b, (s, _, _, ns) in enumerate(chunk)]
            else:
                negatives_idx = [(s, int(ns[0])) for s, _, _, ns in chunk]
            negatives = _batch(train_data, negatives_idx, dem_of).to(device)
            if config.augment_rotation:  # drawn for the global batch, so every process count turns alike
                yaw = torch.rand(config.batch_size, device=device)[share] * (2 * math.pi) - math.pi
                anchors = rotate(anchors, yaw)
            model.train()
            loss, triplet, recon = objective(anchors, positives, negatives)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            totals += [loss.item(), triplet.item(), recon.item()]
            bar.set_postfix(loss=f"{totals[0] / (step + 1):.4f}", triplet=f"{totals[1] / (step + 1):.3f}")
        bar.close()
        totals = mean_over_ranks(totals, ranks)
        validate = val_data is not None and ((epoch + 1) % config.val_every == 0 or epoch + 1 == config.epochs)
        val_metrics = validation_ap(model, val_data, config, device) if validate else {}
        row = {"epoch": epoch + 1, "loss": totals[0] / steps, "triplet_loss": totals[1] / steps,
               "recon_loss": totals[2] / steps, "val_ap_p1": val_metrics.get("ap_p1", float("nan")),
               "val_max_f1_p1": val_metrics.get("max_f1_p1", float("nan")),
               "val_recall_at_1": val_metrics.get("recall_at_1", float("nan")),
               "hard_negatives": hard, "wall_s": wall_before + time.perf_counter() - started}
        rows.append(row)
        if ranks.main:
            _write_epoch(out_dir, model, optimizer, config, mconfig, rows, progress)
        barrier(ranks)  # every checkpoint is complete before any process goes on
    final = rows[-1] if rows else {}
    report = {"sequence": [str(s) for s in sequences], "validation_sequence": str(val) if val else None,
              "config": mconfig.name, "findernet_version": __version__, "model_config": mconfig.to_dict(),
              "train_config": asdict(config), "processes": ranks.world_size, "epochs": len(rows),
              "wall_s": final.get("wall_s", 0.0),
              "triplet_anchors": len(miner.anchors), "revisit_anchors": len(miner.revisit_anchors),
              "train_frames": {d.name: len(d.dems) for d in train_data},
              "val_ap_p1": final.get("val_ap_p1"), "val_recall_at_1": final.get("val_recall_at_1"),
              "final_loss": final.get("loss"), "weights": str(weights_file), "metrics": rows}
    if ranks.main:
        (out_dir / "report.json").write_text(json.dumps(report, indent=1))
    return report


def _write_epoch(out_dir: Path, model, optimizer, config: TrainConfig, mconfig, rows: list[dict],
                 progress: bool) -> None:
    """The resumable checkpoint (weights, optimizer, state.json), metrics.csv and curves.png after an epoch."""
    from findernet.models import save_weights

    row = rows[-1]
    if progress:
        print(f"epoch {row['epoch']}: loss {row['loss']:.4f} (triplet {row['triplet_loss']:.4f}, recon "
              f"{row['recon_loss']:.5f}), val AP(P1) {row['val_ap_p1']:.3f}, R@1 {row['val_recall_at_1']:.3f}")
    save_weights(model, out_dir / WEIGHTS_FILE, extra={"epoch": row["epoch"]})
    _save_optimizer(optimizer, out_dir / OPTIMIZER_FILE)
    (out_dir / STATE_FILE).write_text(json.dumps({"format": STATE_FORMAT, "epoch": row["epoch"],
                                                    "wall_s": row["wall_s"], "train_config": asdict(config),
                                                    "model_config": mconfig.to_dict(), "metrics": rows}, indent=1))
    with open(out_dir / "metrics.csv", "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    plot_curves(rows, out_dir / "curves.png")


def train_config_from_args(args) -> TrainConfig:
    values = {f.name: getattr(args, f.name) for f in fields(TrainConfig) if getattr(args, f.name, None) is not None}
    return TrainConfig(**values)


def add_train_arguments(parser: argparse.ArgumentParser) -> None:
    """The ``findernet train`` flags (shared by the CLI and ``python -m findernet.train``)."""
    parser.add_argument("--sequences", nargs="+", type=Path, required=True, help="training sequence folders")
    parser.add_argument("--val", type=Path, help="held-out sequence for the per-epoch protocol-1 AP")
    parser.add_argument("--model", choices=["cpu", "paper"], default="cpu", help="model configuration")
    parser.add_argument("--out", type=Path, required=True, help="output folder (checkpoints, metrics, cache)")
    parser.add_argument("--resume", action="store_true", help="continue from DIR/state.json")
    parser.add_argument("--device", default="cpu", help="torch device (cpu, cuda)")
    parser.add_argument("--init", type=Path, help="start from these weights (safetensors) instead of random")
    parser.add_argument("--augment-rotation", dest="augment_rotation", action="store_true", default=None,
                        help="rotate anchors by a random yaw (ablation: the method claims it is not needed)")
    defaults = TrainConfig()
    for f in fields(TrainConfig):
        if f.name in ("augment_rotation",):
            continue
        default = getattr(defaults, f.name)
        parser.add_argument("--" + f.name.replace("_", "-"), dest=f.name,
                            type=number() if isinstance(default, float) else type(default), default=None,
                            help=f"default {default}")


def run_train(args) -> dict:
    from findernet.distributed import ranks_from_env

    config = train_config_from_args(args)
    report = train(args.sequences, args.val, args.out, args.model, config, device=args.device, resume=args.resume,
                   init_weights=args.init)
    if ranks_from_env().main:
        print(f"wrote {args.out}/{WEIGHTS_FILE}, metrics.csv, curves.png, report.json "
              f"(val AP(P1) {report['val_ap_p1']})")
    return report


# -------------------------------------------------------------------------------------------- recipe

# The shipped weights' data: simulator sequences (name, simulate_sequence arguments); the last is validation.
RECIPE_SEQUENCES = [
    ("train_town_hdl64_loop", dict(world="town", sensor="hdl64", trajectory="loop", frames=500, seed=11)),
    ("train_suburb_vlp16_loop", dict(world="suburb", sensor="vlp16", trajectory="loop", frames=500, seed=12)),
    ("train_town_os0_drone", dict(world="town", sensor="os0-128", trajectory="drone", frames=200, seed=13)),
    ("val_town_hdl64_loop", dict(world="town", sensor="hdl64", trajectory="loop", frames=500, seed=14)),
]
RECIPE_TRAINING = {
    "cpu": TrainConfig(epochs=8, batch_size=8, triplets_per_epoch=384, val_max_frames=150, val_candidates=10,
                       seed=0),
    "paper": TrainConfig(epochs=10, batch_size=2, triplets_per_epoch=32, lr=3e-4, hard_after=99,
                         val_max_frames=150, val_candidates=3, val_every=10, seed=0),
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
    import torch

    final = report["metrics"][-1]
    return {
        "name": name, "format": "safetensors", "dtype": "float16" if half else "float32",
        "findernet_version": report["findernet_version"], "config": config,
        "training": {"command": command, "train_config": report["train_config"], "epochs": report["epochs"],
                     "wall_s": round(report["wall_s"], 1), "threads": torch.get_num_threads(),
                     "triplet_anchors": report["triplet_anchors"], "revisit_anchors": report["revisit_anchors"],
                     "frames": report["train_frames"]},
        "data": {"generator": "findernet.sim.simulate_sequence",
                 "train": [dict(name=n, **spec) for n, spec in RECIPE_SEQUENCES[:-1]],
                 "validation": dict(name=RECIPE_SEQUENCES[-1][0], **RECIPE_SEQUENCES[-1][1])},
        "validation": {"protocol": "P1 top-1, positive < 4 m, exclusion 50 frames (SPEC section 3); "
                       f"{report['train_config']['val_max_frames']} evenly spaced frames, top-"
                       f"{report['train_config']['val_candidates'] or 'all'} descriptor candidates re-ranked",
                       "ap_p1": final["val_ap_p1"], "max_f1_p1": final["val_max_f1_p1"],
                       "recall_at_1": final["val_recall_at_1"]},
        "loss": {"first_epoch": report["metrics"][0]["loss"], "last_epoch": final["loss"]},
        "notes": RECIPE_NOTES[name],
    }


def calibrate_decoder(model, sequence_root: Path, cache_dir: Path | None = None, frames: int = 100):
    """The model's config with ``decoder_offset`` measured on (up to ``frames`` evenly spaced) DEMs of a
    sequence it was not trained on, so that closure on decoded DEMs can compensate it."""
    from findernet.models import measure_decoder_offset

    sequence = load_sequence(sequence_root, model.config.dem, cache_dir, progress=False)
    picks = np.linspace(0, len(sequence.dems) - 1, min(frames, len(sequence.dems))).round().astype(int)
    offset = measure_decoder_offset(model, sequence.dems[picks].astype(np.float32))
    return replace(model.config, decoder_offset=offset)


def run_recipe(args) -> dict:
    """Simulate, train each configuration, and install weights + model cards into findernet/weights."""
    import shutil

    import torch

    from findernet.models import WEIGHTS_DIR, load_weights, save_weights

    if args.threads:
        torch.set_num_threads(args.threads)
    out = Path(args.out)
    folders = recipe_data(Path(args.data) if args.data else out / "data")
    train_folders, val_folder = folders[:-1], folders[-1]
    cards = {}
    for name in args.configs:
        config = RECIPE_TRAINING[name]
        if args.epochs:
            config = TrainConfig(**{**asdict(config), "epochs": args.epochs})
        report = train(train_folders, val_folder, out / name, name, config, device=args.device, resume=True)
        from findernet.models import FinderNet, ModelConfig

        model = load_weights(FinderNet(ModelConfig.named(name)), out / name / "checkpoint.safetensors")
        model.config = calibrate_decoder(model, val_folder, out / name / "cache")
        install = Path(args.install) if args.install else WEIGHTS_DIR
        weights = save_weights(model, install / f"{name}.safetensors", half=RECIPE_HALF[name])
        weights.chmod(0o644)  # safetensors writes owner-only files; the package's data must be readable
        command = f"python -m findernet.train recipe --out {args.out} --threads {torch.get_num_threads()}"
        cards[name] = model_card(name, report, RECIPE_HALF[name], command, model.config.to_dict())
        (install / f"{name}.json").write_text(json.dumps(cards[name], indent=1))
        shutil.copy(out / name / "curves.png", out / f"{name}_curves.png")
        print(f"installed {weights} ({weights.stat().st_size / 1e6:.1f} MB) and {name}.json")
    return cards


def add_recipe_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=Path, required=True, help="work folder (data, checkpoints, metrics)")
    parser.add_argument("--data", type=Path, help="where the simulated sequences live (default OUT/data)")
    parser.add_argument("--configs", nargs="+", choices=["cpu", "paper"], default=["cpu", "paper"])
    parser.add_argument("--epochs", type=int, help="override the recipe's epochs")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--threads", type=int, help="torch CPU threads (1 is fastest on a busy machine)")
    parser.add_argument("--install", type=Path, help="where to write the weights (default: the package)")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m findernet.train", description=__doc__.split("\n")[0])
    commands = parser.add_subparsers(dest="command", required=True)
    add_train_arguments(commands.add_parser("train", help="same as 'findernet train'"))
    add_recipe_arguments(commands.add_parser("recipe", help="regenerate the shipped weights (simulate, train)"))
    args = parser.parse_args(argv)
    try:
        run_train(args) if args.command == "train" else run_recipe(args)
    except FinderNetError as exc:
        print(f"findernet: error: {exc}")
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
