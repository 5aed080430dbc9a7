"""The training loop: triplet margin + reconstruction loss with AdamW, per-epoch validation, resumable checkpoints.

After each epoch rank 0 writes what resuming needs (weights, optimizer state, state.json) and metrics.csv into the
output folder, then calls ``on_epoch`` (the runner draws curves.png there). Under ``torchrun`` the same call trains
data-parallel (findernet.distributed).
"""

from __future__ import annotations

import csv
import json
import math
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from findernet.errors import ConfigError
from findernet.train.config import TrainConfig
from findernet.train.data import TrainingSequence, TripletMiner, load_sequence

if TYPE_CHECKING:
    import torch

STATE_FORMAT = "findernet-train-1"
WEIGHTS_FILE, OPTIMIZER_FILE, STATE_FILE = "checkpoint.safetensors", "optimizer.safetensors", "state.json"


def validation_ap(model, sequence: TrainingSequence, config: TrainConfig, device) -> dict:
    """Protocol 1 (top-1, docs/evaluation.md) AP, max F1 and Recall@1 of the model on a sequence."""
    import torch

    from findernet.eval.metrics import Exclusion, evaluate_top1

    index = np.arange(len(sequence.dems))
    if len(index) > config.val_max_frames:
        index = np.linspace(0, len(index) - 1, config.val_max_frames).round().astype(np.int64)
    model.eval()
    with torch.no_grad():
        latents = torch.cat(
            [
                model.encode(torch.from_numpy(sequence.dems[index[k : k + 16]].astype(np.float32)).to(device)[:, None])
                for k in range(0, len(index), 16)
            ]
        )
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


# --------------------------------------------------------------------------------------- checkpoints


def save_optimizer(optimizer: torch.optim.Optimizer, path: Path) -> None:
    """The optimizer's state as safetensors: tensors as tensors, step counts and param groups as JSON metadata."""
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
    save_file(
        tensors, str(path), metadata={"param_groups": json.dumps(state["param_groups"]), "scalars": json.dumps(scalars)}
    )


def load_optimizer(optimizer: torch.optim.Optimizer, path: Path) -> None:
    """Restore what ``save_optimizer`` wrote; CheckpointError if it is unreadable or fits another model."""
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


def _training_settings(values: dict) -> dict:
    """What shapes the weights: every TrainConfig field but epochs and validation."""
    return {k: v for k, v in values.items() if k != "epochs" and not k.startswith("val_")}


def _resume(out_dir: Path, model, optimizer, config: TrainConfig, mconfig) -> tuple[list[dict], int, float]:
    """(metrics rows, next epoch, wall seconds so far) of the checkpoint in out_dir, loaded into model and optimizer."""
    from findernet.models import load_weights

    state_path = out_dir / STATE_FILE
    state = json.loads(state_path.read_text())
    # a field the checkpoint lacks came later, and its default is how that checkpoint was trained
    saved = _training_settings({**TrainConfig().to_dict(), **state.get("train_config", {})})
    wanted = _training_settings(config.to_dict())
    made = {**type(mconfig)().to_dict(), **state.get("model_config", {})}  # likewise a later ModelConfig field
    if state.get("format") != STATE_FORMAT or saved != wanted or made != mconfig.to_dict():
        raise ConfigError(
            f"{state_path}: the checkpoint was made with other settings (only --epochs and "
            "--val-* may change on --resume); use another --out"
        )
    load_weights(model, out_dir / WEIGHTS_FILE)
    load_optimizer(optimizer, out_dir / OPTIMIZER_FILE)
    return state["metrics"], state["epoch"], state["wall_s"]


def _write_epoch(out_dir: Path, model, optimizer, config: TrainConfig, mconfig, rows: list[dict]) -> None:
    """The resumable checkpoint (weights, optimizer, state.json) and metrics.csv after an epoch."""
    from findernet.models import save_weights

    row = rows[-1]
    save_weights(model, out_dir / WEIGHTS_FILE, extra={"epoch": row["epoch"]})
    save_optimizer(optimizer, out_dir / OPTIMIZER_FILE)
    (out_dir / STATE_FILE).write_text(
        json.dumps(
            {
                "format": STATE_FORMAT,
                "epoch": row["epoch"],
                "wall_s": row["wall_s"],
                "train_config": config.to_dict(),
                "model_config": mconfig.to_dict(),
                "metrics": rows,
            },
            indent=1,
        )
    )
    with open(out_dir / "metrics.csv", "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)


# ------------------------------------------------------------------------------------------ training


def _trained_parameters(model, config: TrainConfig) -> list:
    """The parameters the loss trains, the others frozen: FeatureNet and the distance CNN when ``distance_only``;
    else all but a learned descriptor head (its own stage trains it, findernet.train.descriptor)."""
    frozen = ("autoencoder.", "descriptor_head.") if config.distance_only else ("descriptor_head.",)
    trained = []
    for name, parameter in model.named_parameters():
        parameter.requires_grad_(not name.startswith(frozen))
        if parameter.requires_grad:
            trained.append(parameter)
    return trained


def _batch(sequences, items) -> torch.Tensor:
    import torch

    return torch.from_numpy(np.stack([sequences[s].dems[k] for s, k in items]).astype(np.float32))[:, None]


def train(
    sequences,
    val,
    out_dir,
    model_config="cpu",
    config: TrainConfig = TrainConfig(),
    device="cpu",
    resume: bool = False,
    progress: bool = True,
    init_weights=None,
    on_epoch: Callable[[list[dict]], None] | None = None,
) -> dict:
    """Train (or resume) and return the summary the runner writes as DIR/report.json.

    ``on_epoch(rows)`` runs in rank 0 after each epoch's checkpoint, with the metrics rows so far.
    Under torchrun (WORLD_SIZE > 1, see findernet.distributed) every process runs this with the same arguments:
    each takes its share of every global batch of ``config.batch_size``, and rank 0 alone writes the cache,
    checkpoints and metrics and validates (its returned report is the complete one).
    """
    from findernet.distributed import process_group

    with process_group(device) as (ranks, device):
        return _train(
            sequences, val, Path(out_dir), model_config, config, device, resume, progress, init_weights, ranks, on_epoch
        )


def _train(
    sequences,
    val,
    out_dir: Path,
    model_config,
    config: TrainConfig,
    device,
    resume: bool,
    progress: bool,
    init_weights,
    ranks,
    on_epoch,
) -> dict:
    import torch
    from tqdm import tqdm

    from findernet.distributed import TrainingObjective, barrier, main_first, mean_over_ranks, parallel
    from findernet.models import FinderNet, ModelConfig, load_weights, weights_config
    from findernet.models.dyt import rotate
    from findernet.train.augment import visibility_masks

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

    if init_weights is not None:  # the init file's DYT and descriptor, its architecture checked against mconfig
        mconfig = weights_config(init_weights, mconfig)
    elif config.distance_only:
        raise ConfigError("distance_only trains the distance head of trained weights: give init_weights (--init)")
    model = FinderNet(mconfig).to(device)
    optimizer = torch.optim.AdamW(_trained_parameters(model, config), lr=config.lr, weight_decay=config.weight_decay)
    rows, start_epoch, wall_before = [], 0, 0.0
    if resume and (out_dir / STATE_FILE).is_file():
        rows, start_epoch, wall_before = _resume(out_dir, model, optimizer, config, mconfig)
    elif init_weights is not None:
        load_weights(model, init_weights)
    objective = TrainingObjective(
        model,
        config.margin,
        config.recon_weight,
        config.descriptor_weight,
        config.descriptor_margin,
        config.distance_only,
    )
    objective = parallel(objective, ranks, device)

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
            chunk = triplets[step * config.batch_size : (step + 1) * config.batch_size][share]
            anchors = _batch(train_data, [(s, a) for s, a, _, _ in chunk]).to(device)
            positives = _batch(train_data, [(s, p) for s, _, p, _ in chunk]).to(device)
            if hard:
                model.eval()
                with torch.no_grad():
                    la = model.encode(anchors)
                    flat = [(s, int(n)) for s, _, _, ns in chunk for n in ns]
                    ln = model.encode(_batch(train_data, flat).to(device))
                    k = config.hard_candidates
                    # each anchor against its k candidates: the DYT turns the anchor once for all of them
                    d = torch.stack([model.distance(la[i : i + 1], ln[i * k : (i + 1) * k]) for i in range(len(chunk))])
                    pick = d.argmin(dim=1).cpu().numpy()
                negatives_idx = [(s, int(ns[pick[b]])) for b, (s, _, _, ns) in enumerate(chunk)]
            else:
                negatives_idx = [(s, int(ns[0])) for s, _, _, ns in chunk]
            negatives = _batch(train_data, negatives_idx).to(device)
            if config.augment_occlusion or config.augment_sparsity:  # drawn for the global batch, like the yaw
                size, occlusion, sparsity = anchors.shape[-1], config.augment_occlusion, config.augment_sparsity
                anchors, positives, negatives = (
                    dems * visibility_masks(config.batch_size, size, occlusion, sparsity)[share].to(device)
                    for dems in (anchors, positives, negatives)
                )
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
        rows.append(
            {
                "epoch": epoch + 1,
                "loss": totals[0] / steps,
                "triplet_loss": totals[1] / steps,
                "recon_loss": totals[2] / steps,
                "val_ap_p1": val_metrics.get("ap_p1", float("nan")),
                "val_max_f1_p1": val_metrics.get("max_f1_p1", float("nan")),
                "val_recall_at_1": val_metrics.get("recall_at_1", float("nan")),
                "hard_negatives": hard,
                "wall_s": wall_before + time.perf_counter() - started,
            }
        )
        if ranks.main:
            _write_epoch(out_dir, model, optimizer, config, mconfig, rows)
            if on_epoch is not None:
                on_epoch(rows)
        barrier(ranks)  # every checkpoint is complete before any process goes on
    final = rows[-1] if rows else {}
    return {
        "sequence": [str(s) for s in sequences],
        "validation_sequence": str(val) if val else None,
        "config": mconfig.name,
        "model_config": mconfig.to_dict(),
        "train_config": config.to_dict(),
        "processes": ranks.world_size,
        "epochs": len(rows),
        "wall_s": final.get("wall_s", 0.0),
        "triplet_anchors": len(miner.anchors),
        "revisit_anchors": len(miner.revisit_anchors),
        "train_frames": {d.name: len(d.dems) for d in train_data},
        "val_ap_p1": final.get("val_ap_p1"),
        "val_recall_at_1": final.get("val_recall_at_1"),
        "final_loss": final.get("loss"),
        "weights": str(out_dir / WEIGHTS_FILE),
        "metrics": rows,
    }
