"""Training the learned global descriptor (issue #20): a ``DescriptorHead`` on the latents of trained FinderNet
weights, the backbone frozen, so the learned distance and everything downstream of the candidates stay as they were.

Every training DEM is encoded once, clean and in ``augmented_copies`` occluded / sparsified copies (train.augment).
Each step draws ``batch_size`` anchors with a positive (a revisit for half of them, as the triplet training does) and
``negatives`` far scans of the anchor's own sequence, turns every polar sampling by a random yaw, and minimizes an
InfoNCE loss: the positive against those negatives and the batch's other positives (those of another sequence or
farther than ``negative_m``). Every ``val_every`` steps: candidate recall@k on the validation sequence and a resumable
checkpoint (head, optimizer, schedule, state.json); each step's draws come from (seed, step), so a resumed run
continues exactly as an uninterrupted one.
"""

from __future__ import annotations

import hashlib
import json
import math
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from findernet.config import Config
from findernet.errors import ConfigError
from findernet.train.config import TrainConfig
from findernet.train.data import TripletMiner, load_sequence

STATE_FORMAT = "findernet-descriptor-train-1"
HEAD_FILE, STATE_FILE, WEIGHTS_FILE = "descriptor_head.safetensors", "descriptor_state.json", "weights.safetensors"
OPTIMIZER_FILE = "descriptor_optimizer.safetensors"


@dataclass(frozen=True)
class DescriptorTrainConfig(Config):
    """Settings of the descriptor stage; positives and negatives are mined as by TrainConfig (with its gaps)."""

    steps: int = 1500
    batch_size: int = 32
    negatives: int = 8  # far scans of the anchor's own sequence per anchor, beside the batch's other positives
    temperature: float = 0.07
    lr: float = 1e-3
    weight_decay: float = 1e-4
    sectors: int = 60
    rings: int = 20
    width: int = 16
    dim: int = 256
    augmented_copies: int = 2  # occluded / sparsified copies of every training DEM, encoded once
    augment_occlusion: float = 0.5
    augment_sparsity: float = 0.5
    val_every: int = 250
    val_exclusion: int = 50  # frames: the candidate recall's temporal exclusion (earlier scans only)
    positive_m: float = 3.0
    negative_m: float = 20.0
    seed: int = 0

    def __post_init__(self):
        if min(self.steps, self.val_every) < 1 or self.batch_size < 2 or min(self.negatives, self.val_exclusion) < 0:
            raise ConfigError(
                "DescriptorTrainConfig: steps, val_every >= 1, batch_size >= 2, negatives, val_exclusion >= 0 required"
            )
        if self.temperature <= 0 or self.lr <= 0 or self.weight_decay < 0 or self.augmented_copies < 0:
            raise ConfigError(
                "DescriptorTrainConfig: temperature > 0, lr > 0, weight_decay >= 0, augmented_copies >= 0 required"
            )
        if not (0 <= self.augment_occlusion <= 1 and 0 <= self.augment_sparsity < 1):
            raise ConfigError("DescriptorTrainConfig: augment_occlusion in [0, 1] and augment_sparsity in [0, 1)")
        if not 0 < self.positive_m < self.negative_m:
            raise ConfigError(
                f"DescriptorTrainConfig: need 0 < positive_m < negative_m, got {self.positive_m}, {self.negative_m}"
            )


def validation_recall(descriptors: np.ndarray, sequence, exclusion_frames: int) -> dict:
    """Candidate recall@k of ``descriptors`` over one sequence, earlier scans more than ``exclusion_frames`` away
    only: the candidate stage of ``eval detection --past-only`` (docs/evaluation.md)."""
    from findernet.eval.metrics import Exclusion, descriptor_recall

    allowed = Exclusion(frames=exclusion_frames, past_only=True).allowed(sequence.frame_ids)
    return descriptor_recall(descriptors, sequence.positions, allowed)


def encode_sequences(model, sequences, config: DescriptorTrainConfig):
    """float16 latents (copies x K x C x n x n) of each sequence's DEMs: clean, then the augmented copies."""
    import torch

    from findernet.models import encode_dems
    from findernet.train.augment import visibility_masks

    torch.manual_seed(config.seed)
    out = []
    for sequence in sequences:
        dems = torch.from_numpy(sequence.dems.astype(np.float32))
        copies = [dems]
        for _ in range(config.augmented_copies):
            masks = visibility_masks(len(dems), dems.shape[-1], config.augment_occlusion, config.augment_sparsity)
            copies.append(dems * masks[:, 0])
        out.append(np.stack([encode_dems(model, c.numpy()).astype(np.float16) for c in copies]))
    return out


def _step_loss(head, miner: TripletMiner, latents, config: DescriptorTrainConfig, mining: TrainConfig, step: int):
    """The InfoNCE loss of step ``step`` (its draws from (seed, step))."""
    import torch
    from torch.nn import functional as F

    rng = np.random.default_rng([config.seed, step])
    draws = miner.sample(config.batch_size, rng, max(config.negatives, 1))
    copies = len(latents[0])

    def pick(s, k):
        return latents[s][rng.integers(copies), k]

    anchors = np.stack([pick(s, i) for s, i, _, _ in draws])
    positives = np.stack([pick(s, j) for s, _, j, _ in draws])
    batch = [anchors, positives]
    if config.negatives:
        batch.append(np.stack([pick(s, n) for s, _, _, negs in draws for n in negs]))
    stacked = torch.from_numpy(np.concatenate(batch).astype(np.float32))
    generator = torch.Generator().manual_seed(config.seed * 1_000_003 + step)
    out = head(stacked, torch.rand(len(stacked), generator=generator) * (2 * math.pi))
    b = config.batch_size
    anchor, positive = out[:b], out[b : 2 * b]
    # another anchor's positive is a negative unless it lies within negative_m of this anchor in the same sequence
    where = np.array([miner.sequences[s].positions[i, :2] for s, i, _, _ in draws])
    seq = np.array([s for s, *_ in draws])
    near = (seq[:, None] == seq[None, :]) & (
        np.linalg.norm(where[:, None] - where[None, :], axis=-1) < mining.negative_m
    )
    in_batch = (anchor @ positive.T).masked_fill(torch.from_numpy(near), -1e4)
    logits = [(anchor * positive).sum(1, keepdim=True), in_batch]
    if config.negatives:
        logits.insert(1, torch.einsum("bd,bnd->bn", anchor, out[2 * b :].view(b, config.negatives, -1)))
    return F.cross_entropy(torch.cat(logits, 1) / config.temperature, torch.zeros(b, dtype=torch.long))


def backbone_digest(path) -> str:
    """SHA-256 of a weights file's content, its config and every tensor by name: what the head was trained on
    (the file's bytes are not stable, safetensors may write its metadata in another order)."""
    from findernet.models import read_weights

    tensors, metadata = read_weights(path)
    digest = hashlib.sha256(json.dumps(json.loads(metadata.get("config", "null")), sort_keys=True).encode())
    for name in sorted(tensors):
        digest.update(name.encode())
        digest.update(tensors[name].contiguous().numpy().tobytes())
    return digest.hexdigest()


def _checkpoint(out_dir: Path, head, optimizer, schedule, config, digest: str, rows: list[dict], step: int) -> None:
    """What resuming needs: the head, the optimizer, the schedule and the metrics so far (state.json last)."""
    from safetensors.torch import save_file

    from findernet.train.loop import save_optimizer

    save_file({k: v.detach().contiguous() for k, v in head.state_dict().items()}, str(out_dir / HEAD_FILE))
    save_optimizer(optimizer, out_dir / OPTIMIZER_FILE)
    state = {
        "format": STATE_FORMAT,
        "step": step,
        "wall_s": rows[-1]["wall_s"],
        "config": config.to_dict(),
        "backbone_digest": digest,
        "schedule": schedule.state_dict(),
        "metrics": rows,
    }
    (out_dir / STATE_FILE).write_text(json.dumps(state, indent=1))


def _models(weights, model_name: str, config: DescriptorTrainConfig):
    """(the weights' backbone with the hand-made descriptor, the same backbone with a new head from the seed); a
    head the weights carry already is dropped, so a learned descriptor can be trained again on other data."""
    import torch

    from findernet.models import FinderNet, load_model

    source = load_model(model_name, weights=weights)
    backbone = {k: v for k, v in source.state_dict().items() if not k.startswith("descriptor_head.")}
    spectrum = FinderNet(replace(source.config, descriptor="spectrum"))
    spectrum.load_state_dict(backbone)
    learned = replace(
        source.config,
        descriptor="learned",
        descriptor_sectors=config.sectors,
        descriptor_rings=config.rings,
        descriptor_width=config.width,
        descriptor_dim=config.dim,
    )
    torch.manual_seed(config.seed)
    model = FinderNet(learned)
    model.load_state_dict(backbone, strict=False)  # all but the head's tensors
    return spectrum.eval(), model.eval()


def _resume(out_dir: Path, config: DescriptorTrainConfig, digest: str) -> dict | None:
    """The state of an earlier run in out_dir (ConfigError if made with other settings or weights), or None."""
    path = out_dir / STATE_FILE
    if not path.is_file():
        return None
    state = json.loads(path.read_text())
    made = {**DescriptorTrainConfig().to_dict(), **state.get("config", {})}  # a later field: its default then
    if (state.get("format"), made, state.get("backbone_digest")) != (STATE_FORMAT, config.to_dict(), digest):
        raise ConfigError(f"{path}: made with other settings or other weights; use another --out")
    return state


def train_descriptor(
    weights,
    sequences,
    val,
    out_dir,
    model_name: str = "cpu",
    config=DescriptorTrainConfig(),
    cache_dir=None,
    resume: bool = False,
    progress: bool = True,
) -> dict:
    """Train a descriptor head on the backbone of ``weights`` (a trained model file; a head it has is replaced) and
    write OUT/weights.safetensors: the same backbone with the new head, its config's ``descriptor`` "learned".
    Returns the report (recall on ``val`` of the hand-made descriptor and of the head at each validation)."""
    import torch
    from safetensors.torch import load_file
    from tqdm import tqdm

    from findernet.models import save_weights
    from findernet.retrieval import descriptors
    from findernet.train.loop import load_optimizer

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    frozen, model = _models(weights, model_name, config)
    head, digest = model.descriptor_head, backbone_digest(weights)
    state = _resume(out_dir, config, digest) if resume else None
    cache_dir = Path(cache_dir) if cache_dir else out_dir / "cache"
    train_seqs = [load_sequence(s, frozen.config.dem, cache_dir, progress) for s in sequences]
    val_seq = load_sequence(val, frozen.config.dem, cache_dir, progress)
    mining = TrainConfig(positive_m=config.positive_m, negative_m=config.negative_m)
    miner = TripletMiner(train_seqs, mining)
    latents = encode_sequences(frozen, train_seqs, config)
    # stored like the training latents (float16), so the validation sees what training does
    val_latents = encode_sequences(frozen, [val_seq], replace(config, augmented_copies=0))[0][0].astype(np.float32)
    baseline = validation_recall(descriptors(frozen, val_latents), val_seq, config.val_exclusion)

    optimizer = torch.optim.AdamW(head.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    schedule = torch.optim.lr_scheduler.OneCycleLR(optimizer, max_lr=config.lr, total_steps=config.steps, pct_start=0.1)
    rows, step, wall = [], 0, 0.0
    if state is not None:
        head.load_state_dict(load_file(str(out_dir / HEAD_FILE)))
        load_optimizer(optimizer, out_dir / OPTIMIZER_FILE)
        schedule.load_state_dict(state["schedule"])
        rows, step, wall = state["metrics"], state["step"], state["wall_s"]
    started = time.perf_counter() - wall
    bar = tqdm(total=config.steps, initial=step, desc="descriptor", unit="step", disable=not progress)
    while step < config.steps:
        head.train()
        loss = _step_loss(head, miner, latents, config, mining, step)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        schedule.step()
        step += 1
        bar.update(1)
        if step % config.val_every == 0 or step == config.steps:
            head.eval()
            recall = validation_recall(descriptors(model, val_latents), val_seq, config.val_exclusion)
            rows.append({"step": step, "loss": loss.item(), "wall_s": time.perf_counter() - started, **recall})
            at1, at10 = recall["recall_at_1"], recall["recall_at_10"]
            bar.write(f"step {step}: loss {loss.item():.4f}, val candidate recall@1 {at1}, @10 {at10}")
            _checkpoint(out_dir, head, optimizer, schedule, config, digest, rows, step)
    bar.close()
    save_weights(model, out_dir / WEIGHTS_FILE)
    return {
        "weights": str(out_dir / WEIGHTS_FILE),
        "backbone": str(weights),
        "backbone_digest": digest,
        "descriptor_config": config.to_dict(),
        "sequences": [str(s) for s in sequences],
        "val": str(val),
        "train_frames": int(sum(len(s.dems) for s in train_seqs)),
        "val_spectrum_descriptor": baseline,
        "metrics": rows,
        "wall_s": rows[-1]["wall_s"],
    }
